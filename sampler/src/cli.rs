//! `joyra data index DIR [--skip-bad]` and `joyra data stats DIR [--out FILE]`: clap argument
//! types and their `run`. The binary (`coordinator/src/main.rs`) only parses and calls [`run`].
//!
//! This module must not hold logic of its own beyond printing: it calls [`crate::index`].

use crate::index::{compute_stats, DatasetIndex, IndexError};
use std::path::PathBuf;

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
    /// Index DIR/*.mcap (cached in DIR/.joyra-index.json) and print samples per source.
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
