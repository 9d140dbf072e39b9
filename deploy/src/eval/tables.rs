//! Results tables rendered from committed results: each table is a directory of
//! `results.json` files (one per row) and a `table.toml` that names the rows; `joyra policy
//! tables` renders every table of a directory into the marked sections of a Markdown page
//! (`<!-- table: NAME -->` … `<!-- end table -->`), or checks that the page already holds what
//! the JSON says. Every table gets the scripted expert's row (from the candidate seeds the
//! evaluation tried) and Wilson 95 % intervals on success.
//!
//! It must not run trials: it reads what [`super::evaluate`] wrote.

use std::path::{Path, PathBuf};

use serde::Deserialize;

use super::interval::wilson;
use super::report::display_name;
use super::{EvalError, EvalResults};

/// `a table.toml`: the table's title, a caption, and its rows in order.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TableSpec {
    /// The heading line above the table.
    pub title: String,
    /// A paragraph under it (what was run, how to read it).
    #[serde(default)]
    pub caption: String,
    /// The rows, in display order.
    pub rows: Vec<RowSpec>,
    /// Add the scripted expert's row (its success on the candidate seeds), from the first
    /// row's results. Default: on.
    #[serde(default = "yes")]
    pub expert_row: bool,
}

fn yes() -> bool {
    true
}

/// One row: a label and the results file (relative to the table's directory).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RowSpec {
    /// What the row is (`policy`, `untrained policy`, `flow output zeroed`, …).
    pub label: String,
    /// Its `results.json`, relative to the table's directory.
    pub results: PathBuf,
}

fn read_err(path: &Path) -> impl Fn(String) -> EvalError + '_ {
    move |why| EvalError::Output {
        path: path.to_path_buf(),
        why,
    }
}

/// Reads one table directory: its spec and every row's results.
pub fn read_table(dir: &Path) -> Result<(TableSpec, Vec<EvalResults>), EvalError> {
    let spec_path = dir.join("table.toml");
    let text =
        std::fs::read_to_string(&spec_path).map_err(|e| read_err(&spec_path)(e.to_string()))?;
    let spec: TableSpec = toml::from_str(&text).map_err(|e| read_err(&spec_path)(e.to_string()))?;
    if spec.rows.is_empty() {
        return Err(read_err(&spec_path)(
            "a table needs at least one row".into(),
        ));
    }
    let mut rows = Vec::new();
    for r in &spec.rows {
        let p = dir.join(&r.results);
        let bytes = std::fs::read(&p).map_err(|e| read_err(&p)(e.to_string()))?;
        let res: EvalResults =
            serde_json::from_slice(&bytes).map_err(|e| read_err(&p)(e.to_string()))?;
        if let Some(first) = rows.first() {
            let first: &EvalResults = first;
            let tasks =
                |r: &EvalResults| r.tasks.iter().map(|t| t.task.clone()).collect::<Vec<_>>();
            if tasks(first) != tasks(&res) || first.setting != res.setting {
                return Err(read_err(&p)(format!(
                    "row `{}` has tasks {:?} ({}), the first row {:?} ({}); a table compares \
                     the same tasks and setting",
                    r.label,
                    tasks(&res),
                    res.setting,
                    tasks(first),
                    first.setting
                )));
            }
        }
        rows.push(res);
    }
    Ok((spec, rows))
}

/// `12.5 [4.1, 32.0]`: a success rate in % with its Wilson interval.
fn rate_cell(k: usize, n: usize) -> String {
    let (lo, hi) = wilson(k, n);
    let p = if n == 0 { 0.0 } else { k as f64 / n as f64 };
    format!("{:.0} [{:.0}, {:.0}]", 100.0 * p, 100.0 * lo, 100.0 * hi)
}

/// The Markdown of one table.
pub fn render_table(spec: &TableSpec, rows: &[EvalResults]) -> String {
    let Some(first) = rows.first() else {
        return String::new();
    };
    let mut s = format!("**{}**\n\n", spec.title);
    if !spec.caption.trim().is_empty() {
        s.push_str(spec.caption.trim());
        s.push_str("\n\n");
    }
    s.push_str("| Row |");
    for t in &first.tasks {
        s.push_str(&format!(" {} |", display_name(&t.task)));
    }
    s.push_str(" Success, all tasks | Avg. score |\n|---|");
    for _ in &first.tasks {
        s.push_str("---:|");
    }
    s.push_str("---:|---:|\n");
    if spec.expert_row {
        s.push_str("| scripted expert (every candidate seed) |");
        let (mut ks, mut ns) = (0, 0);
        for t in &first.tasks {
            let (k, n) = (t.trials.len(), t.trials.len() + t.skipped_seeds.len());
            ks += k;
            ns += n;
            s.push_str(&format!(" {} |", rate_cell(k, n)));
        }
        s.push_str(&format!(" {} | – |\n", rate_cell(ks, ns)));
    }
    for (row, r) in spec.rows.iter().zip(rows) {
        s.push_str(&format!("| {} |", row.label));
        let (mut ks, mut ns) = (0, 0);
        for t in &r.tasks {
            let k = t.trials.iter().filter(|x| x.success).count();
            ks += k;
            ns += t.trials.len();
            s.push_str(&format!(" {} |", rate_cell(k, t.trials.len())));
        }
        s.push_str(&format!(
            " {} | {:.1} |\n",
            rate_cell(ks, ns),
            100.0 * r.average_score
        ));
    }
    s.push_str(&format!(
        "\nSuccess % per task with its Wilson 95 % interval; setting {}, {} trials per task \
         (seeds the scripted expert solves, from seed {}{}). The expert's row is its success on \
         every candidate seed tried, the seeds it failed being skipped for the other rows.\n",
        first.setting,
        first.trials,
        first.seed,
        first
            .split
            .as_deref()
            .map(|s| format!(", the {s} split"))
            .unwrap_or_default()
    ));
    let mut cmds = String::new();
    for (row, r) in spec.rows.iter().zip(rows) {
        if let Some(c) = &r.command {
            cmds.push_str(&format!("# {}\n{c}\n", row.label));
        }
    }
    if !cmds.is_empty() {
        s.push_str(&format!("\n```sh\n{cmds}```\n"));
    }
    s
}

/// The table directories under `root` (those with a `table.toml`), sorted by name.
pub fn table_dirs(root: &Path) -> Result<Vec<(String, PathBuf)>, EvalError> {
    let mut out = Vec::new();
    let rd = std::fs::read_dir(root).map_err(|e| read_err(root)(e.to_string()))?;
    for e in rd.flatten() {
        let p = e.path();
        if p.join("table.toml").is_file() {
            if let Some(name) = p.file_name().and_then(|n| n.to_str()) {
                out.push((name.to_string(), p.clone()));
            }
        }
    }
    out.sort();
    Ok(out)
}

/// `page` with every `<!-- table: NAME -->` … `<!-- end table -->` section replaced by the
/// rendering of `root/NAME`. A marker naming no table under `root`, or a table no marker
/// names, is refused.
pub fn render_page(page: &str, root: &Path) -> Result<String, EvalError> {
    let tables = table_dirs(root)?;
    let mut out = String::with_capacity(page.len());
    let mut rest = page;
    let mut used = Vec::new();
    const OPEN: &str = "<!-- table: ";
    const END: &str = "<!-- end table -->";
    while let Some(i) = rest.find(OPEN) {
        let after = &rest[i + OPEN.len()..];
        let close = after.find("-->").ok_or_else(|| {
            read_err(root)("a `<!-- table: NAME` marker is not closed by `-->`".into())
        })?;
        let name = after[..close].trim().to_string();
        let body_start = i + OPEN.len() + close + 3;
        let end = rest[body_start..].find(END).ok_or_else(|| {
            read_err(root)(format!("table `{name}`: no `{END}` after its marker"))
        })?;
        let dir = tables
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(_, d)| d.clone())
            .ok_or_else(|| {
                read_err(root)(format!(
                    "the page names table `{name}`, which has no `{name}/table.toml` here"
                ))
            })?;
        let (spec, rows) = read_table(&dir)?;
        out.push_str(&rest[..body_start]);
        out.push('\n');
        out.push_str(&render_table(&spec, &rows));
        out.push_str(END);
        used.push(name);
        rest = &rest[body_start + end + END.len()..];
    }
    out.push_str(rest);
    if let Some((n, _)) = tables.iter().find(|(n, _)| !used.contains(n)) {
        return Err(read_err(root)(format!(
            "table `{n}` is not on the page: add `<!-- table: {n} -->` and `{END}` where it goes"
        )));
    }
    Ok(out)
}
