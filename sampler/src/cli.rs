//! `joyra data index DIR [--skip-bad]` and `joyra data stats DIR [--out FILE]`: clap argument
//! types and their `run`. The binary (`coordinator/src/main.rs`) only parses and calls [`run`].
//!
//! This module must not hold logic of its own beyond printing: it calls [`crate::index`].

use crate::index::{compute_stats, DatasetIndex, IndexError};
use std::path::{Path, PathBuf};

/// The directories `data index DIR` indexes: DIR itself when it holds `.mcap` files, else each
/// subdirectory that does (a job's data root of per-source directories); an error if none does.
pub fn data_dirs(dir: &Path) -> Result<Vec<PathBuf>, IndexError> {
    let io = |source| IndexError::Io {
        path: dir.to_path_buf(),
        source,
    };
    let has_mcap = |d: &Path| -> Result<bool, IndexError> {
        Ok(std::fs::read_dir(d)
            .map_err(io)?
            .flatten()
            .any(|e| e.path().extension().is_some_and(|x| x == "mcap")))
    };
    if has_mcap(dir)? {
        return Ok(vec![dir.to_path_buf()]);
    }
    let mut subs: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(io)?
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.is_dir())
        .collect();
    subs.sort();
    let mut out = Vec::new();
    for sub in subs {
        if has_mcap(&sub)? {
            out.push(sub);
        }
    }
    if out.is_empty() {
        return Err(IndexError::NoFiles(dir.to_path_buf()));
    }
    Ok(out)
}

/// `joyra data ...`
#[derive(Debug, clap::Args)]
pub struct DataArgs {
    /// What to do.
    #[command(subcommand)]
    pub command: DataCommand,
}

/// The `data` subcommands of this crate.
#[derive(Debug, clap::Subcommand)]
pub enum DataCommand {
    /// Index DIR/*.mcap (cached in DIR/.joyra-index.json) and print samples per source; a DIR
    /// of per-source directories (`data/tiny` with `web/`, `sim/`, …) indexes each of them.
    Index {
        /// The data directory.
        dir: PathBuf,
        /// Record and skip bad files instead of failing.
        #[arg(long)]
        skip_bad: bool,
    },
    /// Compute per-embodiment normalisation statistics (q01/q99/mean/std) as JSON.
    Stats {
        /// The data directory.
        dir: PathBuf,
        /// Where to write the JSON (default DIR/norm_stats.json).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Record and skip bad files instead of failing.
        #[arg(long)]
        skip_bad: bool,
    },
}

/// Run a `data` subcommand; the report goes to stdout.
pub fn run(args: DataArgs) -> Result<(), IndexError> {
    match args.command {
        DataCommand::Index { dir, skip_bad } => {
            for dir in data_dirs(&dir)? {
                let t0 = std::time::Instant::now();
                let index = DatasetIndex::build(&dir, skip_bad)?;
                let secs = t0.elapsed().as_secs_f64();
                println!(
                    "{}: {} files, {} samples ({} files read, {:.1} MB in {:.2} s)",
                    dir.display(),
                    index.files.len(),
                    index.len(),
                    index.files_read,
                    index.bytes_read as f64 / 1e6,
                    secs
                );
                for ((source, emb, task), n) in index.summary() {
                    println!("  {:<6} {:<20} {:<12} {n}", source.name(), emb.name(), task);
                }
                for b in &index.bad {
                    println!("  skipped bad file {}: {}", b.name, b.reason);
                }
            }
            Ok(())
        }
        DataCommand::Stats { dir, out, skip_bad } => {
            let index = DatasetIndex::build(&dir, skip_bad)?;
            let stats = compute_stats(&index)?;
            let out = out.unwrap_or_else(|| dir.join("norm_stats.json"));
            stats
                .save(&out)
                .map_err(|e| IndexError::Stats(e.to_string()))?;
            println!(
                "{}: statistics of {} embodiments written to {}",
                dir.display(),
                stats.embodiments.len(),
                out.display()
            );
            for b in &index.bad {
                println!("  skipped bad file {}: {}", b.name, b.reason);
            }
            Ok(())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_data_root_indexes_its_source_directories_and_an_empty_one_is_an_error() {
        let t = tempfile::tempdir().expect("tempdir");
        let e = data_dirs(t.path()).expect_err("empty");
        assert!(e.to_string().contains("no .mcap files"), "{e}");
        for s in ["sim", "web"] {
            std::fs::create_dir(t.path().join(s)).expect("mkdir");
            std::fs::write(t.path().join(s).join("a.mcap"), b"").expect("write");
        }
        std::fs::create_dir(t.path().join("empty")).expect("mkdir");
        let dirs = data_dirs(t.path()).expect("dirs");
        assert_eq!(dirs, vec![t.path().join("sim"), t.path().join("web")]);
        assert_eq!(
            data_dirs(&t.path().join("sim")).expect("one"),
            vec![t.path().join("sim")]
        );
    }
}
