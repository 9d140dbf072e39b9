//! docs/results.md holds what the committed results JSON (docs/results/) renders to: every
//! table of the page's marked sections, and no table the page leaves out
//! (`joyra policy tables --check`).

use std::path::Path;

#[test]
fn the_results_page_holds_the_tables_the_committed_json_renders_to() {
    let docs = Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs");
    let page = std::fs::read_to_string(docs.join("results.md")).expect("docs/results.md");
    let rendered = joyra_deploy::eval::tables::render_page(&page, &docs.join("results"))
        .expect("render docs/results");
    assert!(
        rendered == page,
        "docs/results.md differs from what docs/results/ renders to; run \
         `joyra policy tables --results docs/results --page docs/results.md`"
    );
    // Every reported row came from a split the policy never saw, and names its command.
    for (name, dir) in joyra_deploy::eval::tables::table_dirs(&docs.join("results")).expect("dirs")
    {
        let (_, rows) = joyra_deploy::eval::tables::read_table(&dir).expect("table");
        for r in rows {
            assert_eq!(
                r.split.as_deref(),
                Some("test"),
                "table {name}: a row not on the test split"
            );
            assert!(
                r.command.is_some(),
                "table {name}: a row without its command"
            );
        }
    }
}
