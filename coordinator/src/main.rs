//! `joyra`: the command line. Parse → run → map errors to an exit code, once, here.
//! Each subcommand's arguments and behaviour live in the crate that owns the work; this file
//! only composes them.

use clap::{Parser, Subcommand};

/// joyra: train and ship a JoyAI-RA-style vision-language-action policy.
#[derive(Parser)]
#[command(name = "joyra", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Print the parameter counts of the named model configs.
    Model,
    /// Jobs: coordinator, submit, status, cancel, logs, worker, train --local, validate.
    #[command(flatten)]
    Jobs(joyra_coordinator::cli::Command),
    /// The simulated world: `sim render`, `sim contact-sheet`.
    Sim(joyra_deploy::cli::SimArgs),
    /// Training data: `data generate --source {web,human,sim,real}`.
    Data(joyra_deploy::cli::DataArgs),
    /// Evaluate a policy on the sim G1: report (JSON, table, chart) and MCAP recordings.
    Eval(joyra_deploy::runtime::cli::EvalArgs),
    /// Evaluate, gate and promote a policy to a robot; notify a running robot runtime.
    Promote(joyra_deploy::runtime::cli::PromoteArgs),
    /// Undo a robot's last promotion.
    Rollback(joyra_deploy::runtime::cli::RollbackArgs),
    /// The robot runtime: a simulated G1 on zenoh that receives promotions.
    Robot(joyra_deploy::runtime::cli::RobotArgs),
    /// Write a signed export of a freshly initialised policy.
    PolicyInit(joyra_deploy::runtime::cli::PolicyInitArgs),
    /// Data → train stages 1–3 locally → evaluate → promote, in one command.
    Quickstart(joyra_coordinator::quickstart::QuickstartArgs),
}

fn main() -> std::process::ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| "info,zenoh=error".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    let result: anyhow::Result<()> = match cli.command {
        Command::Model => Ok(()),
        Command::Jobs(cmd) => joyra_coordinator::cli::run(cmd),
        Command::Sim(a) => joyra_deploy::cli::run_sim(&a).map_err(Into::into),
        Command::Data(a) => joyra_deploy::cli::run_data(&a)
            .map(|_| ())
            .map_err(Into::into),
        Command::Eval(a) => joyra_deploy::runtime::cli::run_eval(&a)
            .map(|_| ())
            .map_err(Into::into),
        Command::Promote(a) => joyra_deploy::runtime::cli::run_promote(&a)
            .map(|_| ())
            .map_err(Into::into),
        Command::Rollback(a) => joyra_deploy::runtime::cli::run_rollback(&a).map_err(Into::into),
        Command::Robot(a) => joyra_deploy::runtime::cli::run_robot(&a).map_err(Into::into),
        Command::PolicyInit(a) => joyra_deploy::runtime::cli::run_policy_init(&a)
            .map(|_| ())
            .map_err(Into::into),
        Command::Quickstart(a) => joyra_coordinator::quickstart::run(&a).map(|_| ()),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
