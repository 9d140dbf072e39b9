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

/// The commands, grouped by noun.
#[derive(Subcommand)]
enum Command {
    /// Print the parameter counts of the named model configs (tiny, small, base).
    Model,
    /// The processes: coordinator, worker, train --local.
    #[command(flatten)]
    Processes(joyra_coordinator::cli::Command),
    /// Jobs on a coordinator: `job submit|status|cancel|logs|validate`.
    Job(JobArgs),
    /// The simulated world: `sim render`, `sim contact-sheet`.
    Sim(joyra_deploy::cli::SimArgs),
    /// Training data: `data generate`, `data index`, `data stats`.
    Data(DataArgs),
    /// Policies: `policy init|export|eval|dagger`.
    Policy(PolicyArgs),
    /// The robot: `robot run|promote|rollback`.
    Robot(RobotArgs),
    /// Checkpoints: `ckpt list|show|verify|diff|sign|pin|unpin|history`.
    Ckpt(joyra_checkpoint::cli::CkptArgs),
    /// Keys: `keys generate --out DIR` (policy signing), `keys cluster --out DIR` (TLS).
    Keys(KeysArgs),
    /// Data → train stages 1–3 locally → evaluate → promote, in one command.
    Quickstart(joyra_coordinator::quickstart::QuickstartArgs),
}

/// `joyra job`: what a client asks a coordinator.
#[derive(clap::Args)]
struct JobArgs {
    #[command(subcommand)]
    command: joyra_coordinator::cli::JobCommand,
}

/// `joyra policy`: a signed policy's life before the robot.
#[derive(clap::Args)]
struct PolicyArgs {
    #[command(subcommand)]
    command: PolicyCommand,
}

#[derive(Subcommand)]
enum PolicyCommand {
    /// Write a signed export of a freshly initialised policy.
    Init(joyra_deploy::runtime::cli::PolicyInitArgs),
    /// Export a trained checkpoint as a signed policy (for eval, promote and the robot).
    Export(joyra_deploy::runtime::cli::PolicyExportArgs),
    /// Evaluate a policy on the sim G1: report (JSON, table, chart) and MCAP recordings.
    Eval(joyra_deploy::runtime::cli::EvalArgs),
    /// DAgger: a policy drives the sim G1, the scripted expert takes over; writes the
    /// takeovers as `sim` episodes (recovery demonstrations to train on).
    Dagger(joyra_deploy::runtime::cli::DaggerArgs),
    /// Render the results tables of a page (`docs/results.md`) from the committed results
    /// JSON (`docs/results/<table>/`), or check that it holds them (`--check`).
    Tables(joyra_deploy::runtime::cli::TablesArgs),
}

/// `joyra robot`: the robot runtime and what it runs.
#[derive(clap::Args)]
struct RobotArgs {
    #[command(subcommand)]
    command: RobotCommand,
}

#[derive(Subcommand)]
enum RobotCommand {
    /// The robot runtime: a simulated G1 on zenoh that receives promotions.
    Run(joyra_deploy::runtime::cli::RobotArgs),
    /// Evaluate, gate and promote a policy to a robot; notify a running robot runtime.
    Promote(joyra_deploy::runtime::cli::PromoteArgs),
    /// Undo a robot's last promotion.
    Rollback(joyra_deploy::runtime::cli::RollbackArgs),
}

/// Old spellings, kept for one release: the first arguments they start with and what they
/// now are. `joyra robot --sim …` (a flag right after `robot`) is `joyra robot run --sim …`.
const LEGACY: [(&str, &[&str]); 11] = [
    ("submit", &["job", "submit"]),
    ("status", &["job", "status"]),
    ("cancel", &["job", "cancel"]),
    ("logs", &["job", "logs"]),
    ("validate", &["job", "validate"]),
    ("eval", &["policy", "eval"]),
    ("dagger", &["policy", "dagger"]),
    ("policy-init", &["policy", "init"]),
    ("policy-export", &["policy", "export"]),
    ("promote", &["robot", "promote"]),
    ("rollback", &["robot", "rollback"]),
];

/// The arguments with an old spelling rewritten to its new one.
fn modern(mut args: Vec<std::ffi::OsString>) -> Vec<std::ffi::OsString> {
    let Some(first) = args.get(1).and_then(|a| a.to_str()).map(str::to_string) else {
        return args;
    };
    if let Some((_, new)) = LEGACY.iter().find(|(old, _)| *old == first) {
        args.splice(1..2, new.iter().map(std::ffi::OsString::from));
    } else if first == "robot"
        && args
            .get(2)
            .and_then(|a| a.to_str())
            .is_some_and(|a| a.starts_with('-') && a != "-h" && a != "--help")
    {
        args.insert(2, "run".into());
    }
    args
}

/// `joyra keys`: policy signing keys live in the checkpoint crate, the cluster's TLS
/// certificates in the coordinator.
#[derive(clap::Args)]
struct KeysArgs {
    #[command(subcommand)]
    command: KeysCommand,
}

#[derive(Subcommand)]
enum KeysCommand {
    #[command(flatten)]
    Signing(joyra_checkpoint::cli::KeysCommand),
    /// A cluster CA, a certificate per identity and a zenoh config (mutual TLS, access
    /// control) per identity, for `--zenoh-config` (docs/security.md).
    Cluster(joyra_coordinator::keys::ClusterArgs),
}

/// `joyra data`: generation lives in the deploy crate, the index and stats in the sampler.
#[derive(clap::Args)]
struct DataArgs {
    #[command(subcommand)]
    command: DataCommand,
}

#[derive(Subcommand)]
enum DataCommand {
    #[command(flatten)]
    Generate(joyra_deploy::cli::DataCommand),
    #[command(flatten)]
    Dataset(joyra_sampler::cli::DataCommand),
}

/// `joyra model`: the parameter count of every named config.
fn print_model_configs() -> anyhow::Result<()> {
    for name in ["tiny", "small", "base"] {
        let cfg = joyra_model::config::ModelConfig::named(name)?;
        let n = joyra_model::vla::param_count(&cfg)?;
        println!(
            "{name:>5}: {n:>12} parameters (d_model {}, {} layers)",
            cfg.backbone.d_model, cfg.backbone.n_layers
        );
    }
    Ok(())
}

fn main() -> std::process::ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| "info,zenoh=error".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse_from(modern(std::env::args_os().collect()));
    let result: anyhow::Result<()> = match cli.command {
        Command::Model => print_model_configs(),
        Command::Processes(cmd) => joyra_coordinator::cli::run(cmd),
        Command::Job(a) => joyra_coordinator::cli::run_job(a.command),
        Command::Sim(a) => joyra_deploy::cli::run_sim(&a).map_err(Into::into),
        Command::Data(a) => match a.command {
            DataCommand::Generate(command) => {
                joyra_deploy::cli::run_data(&joyra_deploy::cli::DataArgs { command })
                    .map(|_| ())
                    .map_err(Into::into)
            }
            DataCommand::Dataset(command) => {
                joyra_sampler::cli::run(joyra_sampler::cli::DataArgs { command })
                    .map_err(Into::into)
            }
        },
        Command::Ckpt(a) => {
            joyra_checkpoint::cli::run_ckpt(&a, &mut std::io::stdout()).map_err(Into::into)
        }
        Command::Keys(a) => match a.command {
            KeysCommand::Signing(command) => joyra_checkpoint::cli::run_keys(
                &joyra_checkpoint::cli::KeysArgs { command },
                &mut std::io::stdout(),
            )
            .map_err(Into::into),
            KeysCommand::Cluster(args) => joyra_coordinator::keys::run(&args)
                .map(|f| {
                    println!("CA: {}", f.ca.display());
                    for (name, cfg) in f.configs {
                        println!("{name}: --zenoh-config {}", cfg.display());
                    }
                })
                .map_err(anyhow::Error::msg),
        },
        Command::Policy(a) => match a.command {
            PolicyCommand::Init(a) => joyra_deploy::runtime::cli::run_policy_init(&a)
                .map(|_| ())
                .map_err(Into::into),
            PolicyCommand::Export(a) => joyra_deploy::runtime::cli::run_policy_export(&a)
                .map(|_| ())
                .map_err(Into::into),
            PolicyCommand::Eval(a) => joyra_deploy::runtime::cli::run_eval(&a)
                .map(|_| ())
                .map_err(Into::into),
            PolicyCommand::Dagger(a) => joyra_deploy::runtime::cli::run_dagger(&a)
                .map(|_| ())
                .map_err(Into::into),
            PolicyCommand::Tables(a) => {
                joyra_deploy::runtime::cli::run_tables(&a).map_err(Into::into)
            }
        },
        Command::Robot(a) => match a.command {
            RobotCommand::Run(a) => joyra_deploy::runtime::cli::run_robot(&a).map_err(Into::into),
            RobotCommand::Promote(a) => joyra_deploy::runtime::cli::run_promote(&a)
                .map(|_| ())
                .map_err(Into::into),
            RobotCommand::Rollback(a) => {
                joyra_deploy::runtime::cli::run_rollback(&a).map_err(Into::into)
            }
        },
        Command::Quickstart(a) => joyra_coordinator::quickstart::run(&a).map(|_| ()),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", describe(&e));
            std::process::ExitCode::FAILURE
        }
    }
}

/// The error and each of its causes once. Many of the crates' messages embed their source
/// already (`"policy {dir}: {source}"`), so a plain `{:#}` chain would say it twice.
fn describe(e: &anyhow::Error) -> String {
    let mut out = e.to_string();
    for cause in e.chain().skip(1) {
        let c = cause.to_string();
        if !out.contains(&c) {
            out.push_str(": ");
            out.push_str(&c);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::{describe, modern};

    fn args(a: &[&str]) -> Vec<String> {
        let v = a.iter().map(std::ffi::OsString::from).collect();
        modern(v)
            .into_iter()
            .map(|s| s.into_string().expect("utf-8"))
            .collect()
    }

    #[test]
    fn old_spellings_become_the_new_ones() {
        assert_eq!(
            args(&["joyra", "eval", "P"]),
            ["joyra", "policy", "eval", "P"]
        );
        assert_eq!(
            args(&["joyra", "policy-export", "C", "P"]),
            ["joyra", "policy", "export", "C", "P"]
        );
        assert_eq!(
            args(&["joyra", "robot", "--sim", "g1"]),
            ["joyra", "robot", "run", "--sim", "g1"]
        );
        assert_eq!(
            args(&["joyra", "robot", "promote", "P"]),
            ["joyra", "robot", "promote", "P"]
        );
        assert_eq!(
            args(&["joyra", "robot", "--help"]),
            ["joyra", "robot", "--help"]
        );
        assert_eq!(args(&["joyra", "model"]), ["joyra", "model"]);
        assert_eq!(
            args(&["joyra", "submit", "job.toml", "--connect", "tcp/h:7447"]),
            [
                "joyra",
                "job",
                "submit",
                "job.toml",
                "--connect",
                "tcp/h:7447"
            ]
        );
    }

    #[derive(Debug, thiserror::Error)]
    enum Inner {
        #[error("x.json: listed in the manifest but missing")]
        Missing,
    }

    #[derive(Debug, thiserror::Error)]
    enum Outer {
        #[error("policy p: {source}")]
        Says {
            #[source]
            source: Inner,
        },
        #[error("cannot write p")]
        Quiet {
            #[source]
            source: Inner,
        },
    }

    #[test]
    fn each_cause_is_said_once() {
        let e = anyhow::Error::from(Outer::Says {
            source: Inner::Missing,
        });
        assert_eq!(
            describe(&e),
            "policy p: x.json: listed in the manifest but missing"
        );
        let e = anyhow::Error::from(Outer::Quiet {
            source: Inner::Missing,
        });
        assert_eq!(
            describe(&e),
            "cannot write p: x.json: listed in the manifest but missing"
        );
    }
}
