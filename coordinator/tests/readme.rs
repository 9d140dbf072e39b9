//! README's "The commands, one at a time" block runs, in order, in a fresh directory: what a
//! new user types works as written. Lines that name placeholders (`...`) or start a
//! background process (`&`) are left out; everything else runs under `bash -e` with the
//! freshly built `joyra` first on PATH.

use std::path::Path;
use std::process::Command;

/// The shell block right after the heading `## The commands, one at a time`.
fn commands_block(readme: &str) -> String {
    let after = readme
        .split("## The commands, one at a time")
        .nth(1)
        .expect("README has the commands section");
    let start = after.find("```sh\n").expect("a sh block") + "```sh\n".len();
    let end = after[start..].find("```").expect("the block ends") + start;
    after[start..end].to_string()
}

/// The block without the lines a test cannot run: placeholders, background processes, and
/// continuation lines of those.
fn runnable(block: &str) -> String {
    let mut out = Vec::new();
    let mut skipping = false;
    for line in block.lines() {
        let code = line.split(" #").next().unwrap_or("").trim_end();
        let skip = skipping || code.contains("...") || code.ends_with('&') || code.contains(" & ");
        skipping = skip && code.ends_with('\\');
        if !skip {
            out.push(line);
        }
    }
    out.join("\n")
}

#[test]
fn readmes_commands_run_in_order_in_a_fresh_directory() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let readme = std::fs::read_to_string(root.join("README.md")).expect("README.md");
    let script = runnable(&commands_block(&readme));
    assert!(script.contains("joyra train --local"), "{script}");
    let dir = tempfile::tempdir().expect("tempdir");
    std::fs::create_dir_all(dir.path().join("examples")).expect("mkdir");
    std::fs::copy(
        root.join("examples/tiny_local.toml"),
        dir.path().join("examples/tiny_local.toml"),
    )
    .expect("copy the example");
    let bin = Path::new(env!("CARGO_BIN_EXE_joyra"))
        .parent()
        .expect("bin dir")
        .to_path_buf();
    let path = format!(
        "{}:{}",
        bin.display(),
        std::env::var("PATH").unwrap_or_default()
    );
    let out = Command::new("bash")
        .args(["-e", "-x", "-c", &script])
        .current_dir(dir.path())
        .env("PATH", path)
        .env("RUST_LOG", "warn")
        .output()
        .expect("bash runs");
    assert!(
        out.status.success(),
        "README's commands failed:\n{script}\n--- stderr ---\n{}\n--- stdout ---\n{}",
        String::from_utf8_lossy(&out.stderr),
        String::from_utf8_lossy(&out.stdout)
    );
}
