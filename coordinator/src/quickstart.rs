//! `joyra quickstart [--tiny]`, README's main command: the deploy crate's quickstart
//! ([`joyra_deploy::quickstart`]: data → train → evaluate → promote) with training done by
//! this crate's local mode ([`crate::local::train_local`]: the coordinator service and one
//! worker in this process) on the worker crate's real model runner
//! ([`joyra_worker::runner::ModelRunner`]).
//!
//! It must not add steps of its own: it only wires local training into the deploy side.

use std::path::PathBuf;

use joyra_deploy::quickstart::{self, QuickstartOptions, QuickstartSummary};
use joyra_wire::StageRunner;

use crate::local::{train_local, LocalOptions};

/// `joyra quickstart [--tiny] [--out DIR]`.
#[derive(Debug, Clone, clap::Args)]
pub struct QuickstartArgs {
    /// The CI variant (a minute at most): one Easy Mouse episode of each of the four
    /// sources, stages 1 → 2 → 3 of the `tiny` model at 4 steps each, two short trials of two
    /// tasks. Without it: the recipe's stage 3 at a quickstart's budget (about 30 minutes on
    /// 2 cores, half of them evaluation): the G1's demonstrations of Mouse, Cup and Headphones, the fitted read-outs,
    /// 400 flow steps of the `small` model.
    #[arg(long)]
    pub tiny: bool,
    /// Output directory (data, run, policies, report, promotions).
    #[arg(long, default_value = "quickstart")]
    pub out: PathBuf,
    /// Seed of data (train split: scene seeds from 10,000 + SEED), training, and evaluation
    /// (val and test splits: from their first seed + SEED).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Endpoint the local robot runtime listens on.
    #[arg(long, default_value = "tcp/127.0.0.1:7461")]
    pub robot_endpoint: String,
}

/// The stage runner local training uses: the worker crate's model runner (the VLA trained
/// on the job's MCAP data; W = 1, so it needs no zenoh session of its own).
pub fn local_runner() -> Box<dyn StageRunner> {
    Box::new(joyra_worker::runner::ModelRunner::local())
}

/// Runs the quickstart and prints its summary.
pub fn run(args: &QuickstartArgs) -> anyhow::Result<QuickstartSummary> {
    let opts = QuickstartOptions {
        out_dir: args.out.clone(),
        tiny: args.tiny,
        seed: args.seed,
        robot_endpoint: args.robot_endpoint.clone(),
    };
    let mut train = |spec: &std::path::Path| -> Result<Option<PathBuf>, String> {
        let status = train_local(
            spec,
            LocalOptions {
                state_dir: None,
                runner: local_runner(),
                progress: true,
            },
        )
        .map_err(|e| e.to_string())?;
        Ok(status.last_checkpoint)
    };
    let summary = quickstart::run(&opts, &mut train)?;
    quickstart::print_summary(&summary);
    Ok(summary)
}
