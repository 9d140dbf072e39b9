//! `joyra-train-peer`: one rank of the tiny training job (see `joyra_worker::train`). Not a
//! user command: the W-invariance tests start it.

use clap::Parser;

fn main() {
    let args = joyra_worker::train::TrainPeerArgs::parse();
    if let Err(e) = joyra_worker::train::run_train_peer(&args) {
        eprintln!("joyra-train-peer rank {}: {e}", args.group_args.rank);
        std::process::exit(e.exit_code());
    }
}
