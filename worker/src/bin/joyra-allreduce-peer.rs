//! `joyra-allreduce-peer`: one rank of a collective test or benchmark (see
//! `joyra_worker::peer`). Not a user command: tests and benchmarks start it.

use clap::Parser;

fn main() {
    let args = joyra_worker::peer::PeerArgs::parse();
    if let Err(e) = joyra_worker::peer::run(&args) {
        eprintln!("joyra-allreduce-peer rank {}: {e}", args.group_args.rank);
        std::process::exit(e.exit_code());
    }
}
