//! `joyra collective …`: the worker crate's commands. `peer` runs one rank of a collective
//! test or benchmark (one process per rank, on one host or many); `train-tiny` runs one rank
//! of the tiny training job (the W-invariance check by hand). Training itself is driven by
//! the coordinator's worker agent, not from here.

/// The worker crate's subcommands.
#[derive(Debug, Clone, clap::Subcommand)]
pub enum Command {
    /// One rank of an all-reduce check or benchmark (`--bench-mib 1,16,64,256` to time).
    Peer(crate::peer::PeerArgs),
    /// One rank of the tiny training job; writes its final parameters.
    TrainTiny(crate::train::TrainPeerArgs),
}

/// The `joyra collective` arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct Args {
    /// What to run.
    #[command(subcommand)]
    pub command: Command,
}

/// Runs a worker subcommand.
pub fn run(args: &Args) -> Result<(), crate::peer::PeerError> {
    match &args.command {
        Command::Peer(a) => crate::peer::run(a),
        Command::TrainTiny(a) => crate::train::run_train_peer(a),
    }
}
