//! The coordinator's subcommands of `joyra`: the processes (`coordinator`, `worker`, `train
//! --local`; [`run`]) and `job submit|status|cancel|logs|validate` ([`run_job`]), as clap
//! derive structs.
//!
//! It must not hold logic of its own: it parses, calls the library and prints.

use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Duration;

use clap::{Args, Subcommand, ValueEnum};
use joyra_wire::{
    ClientRequest, ClientResponse, JobId, JobStatus, Keys, StageRunner, ZenohMode, ZenohSettings,
};

use crate::client::{open_session, request_as, submit};
use crate::local::{host_name, train_local, LocalOptions};
use crate::service::{default_submission_key, spec_digest, Service, ServiceConfig};
use crate::spec::Job;
use crate::synthetic::SyntheticRunner;

/// How a process reaches the zenoh network.
#[derive(Debug, Clone, Args)]
pub struct ZenohArgs {
    /// zenoh mode.
    #[arg(long, value_enum, default_value_t = ModeArg::Peer)]
    pub mode: ModeArg,
    /// Endpoints to listen on (repeatable), e.g. tcp/0.0.0.0:7447.
    #[arg(long)]
    pub listen: Vec<String>,
    /// Endpoints to connect to (repeatable), e.g. tcp/127.0.0.1:7447.
    #[arg(long)]
    pub connect: Vec<String>,
    /// Enable multicast (and gossip) scouting; off by default.
    #[arg(long)]
    pub multicast_scouting: bool,
    /// Transport lease in ms (how fast a hung peer is declared lost).
    #[arg(long, default_value_t = 2000)]
    pub lease_ms: u64,
    /// Key namespace (several deployments can share one zenoh network).
    #[arg(long, default_value = "joyra")]
    pub namespace: String,
    /// A zenoh JSON5 configuration to start from: TLS certificates and access control
    /// (`joyra keys cluster` writes one per identity; docs/security.md). The flags above
    /// are laid over it. Without it zenoh is plain, for a single machine only.
    #[arg(long, value_name = "FILE")]
    pub zenoh_config: Option<PathBuf>,
}

/// `--mode` values.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ModeArg {
    /// Peer.
    Peer,
    /// Router.
    Router,
    /// Client of a router.
    Client,
}

impl ZenohArgs {
    /// The settings these arguments describe.
    pub fn settings(&self) -> ZenohSettings {
        ZenohSettings {
            mode: match self.mode {
                ModeArg::Peer => ZenohMode::Peer,
                ModeArg::Router => ZenohMode::Router,
                ModeArg::Client => ZenohMode::Client,
            },
            listen: self.listen.clone(),
            connect: self.connect.clone(),
            multicast_scouting: self.multicast_scouting,
            lease_ms: self.lease_ms,
            config_file: self.zenoh_config.clone(),
        }
    }

    /// The keys of the namespace.
    pub fn keys(&self) -> Keys {
        Keys::new(self.namespace.clone())
    }
}

/// Client arguments: where the coordinator is, how long to wait.
#[derive(Debug, Clone, Args)]
pub struct ClientArgs {
    /// zenoh settings (use --connect tcp/HOST:7447).
    #[command(flatten)]
    pub zenoh: ZenohArgs,
    /// How long to wait for the coordinator, in ms.
    #[arg(long, default_value_t = 10_000)]
    pub timeout_ms: u64,
    /// Print the raw JSON answer.
    #[arg(long)]
    pub json: bool,
    /// The user to act as (default $JOYRA_USER, else $USER); with TLS, the name in the
    /// client certificate.
    #[arg(long)]
    pub user: Option<String>,
}

impl ClientArgs {
    /// The user the client acts as.
    pub fn user(&self) -> String {
        self.user
            .clone()
            .unwrap_or_else(crate::client::default_user)
    }
}

/// Which training loop a worker runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum RunnerArg {
    /// The VLA model on the job's MCAP data (`joyra_worker::runner::ModelRunner`).
    Model,
    /// The synthetic objective (control-plane rehearsal; see `joyra_coordinator::synthetic`).
    Synthetic,
}

/// The processes of a cluster and local training: `coordinator`, `worker`, `train --local`.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Run the coordinator service.
    Coordinator {
        /// zenoh settings (default: peer, listen tcp/127.0.0.1:7447).
        #[command(flatten)]
        zenoh: ZenohArgs,
        /// Journal directory.
        #[arg(long, default_value = "joyra-state")]
        state_dir: PathBuf,
        /// Wait this long for a replacement before re-forming with fewer workers (ms).
        #[arg(long, default_value_t = 3000)]
        replacement_grace_ms: u64,
        /// Every path a submitted job names must resolve inside this directory; a relative
        /// submission directory is taken inside it.
        #[arg(long, default_value = ".")]
        storage_root: PathBuf,
        /// A user who may cancel and read every job (repeatable); others only their own.
        #[arg(long = "admin", value_name = "USER")]
        admins: Vec<String>,
        /// Do not run a succeeded job's `[evaluation]` here (by default the coordinator
        /// evaluates the final checkpoint itself and journals the result).
        #[arg(long)]
        no_evaluate: bool,
        /// After evaluating, run the job's `[promotion]` gate and promote to this robot.
        #[arg(long)]
        robot: Option<String>,
        /// Secret key to sign policy exports with (default <run_dir>/keys, generated).
        #[arg(long)]
        signing_key: Option<PathBuf>,
    },
    /// Run a worker process (one rank at a time).
    Worker {
        /// zenoh settings (use --connect tcp/COORDINATOR:7447).
        #[command(flatten)]
        zenoh: ZenohArgs,
        /// The worker id (default HOST-PID).
        #[arg(long)]
        id: Option<String>,
        /// The host name reported for rank ordering (default $HOSTNAME).
        #[arg(long)]
        host: Option<String>,
        /// The training loop.
        #[arg(long, value_enum, default_value_t = RunnerArg::Model)]
        runner: RunnerArg,
        /// Synthetic runner: sleep this long per step (ms).
        #[arg(long, default_value_t = 0)]
        step_delay_ms: u64,
        /// On SIGTERM: finish the step, commit a checkpoint, exit 0; exit 1 if that takes
        /// longer than this (seconds).
        #[arg(long, default_value_t = 30)]
        term_grace_secs: u64,
        /// Run N ranks of this host as child processes with ids `<id>-0` … `<id>-<N-1>`
        /// (each `--listen` port raised by the rank's index); forwards SIGTERM to them and
        /// exits with their worst status (`crate::ranks`).
        #[arg(long, value_name = "N")]
        ranks: Option<u32>,
    },
    /// Ask running processes for their health over zenoh (exit 0 when each answered, 1
    /// naming those that did not): a probe for Kubernetes.
    Health {
        /// zenoh settings (use --connect ENDPOINT: the process's own listener, or the
        /// coordinator's).
        #[command(flatten)]
        zenoh: ZenohArgs,
        /// The process to ask (repeatable): `coordinator` or a worker id.
        #[arg(long, required = true)]
        id: Vec<String>,
        /// How long to wait for every answer, in ms.
        #[arg(long, default_value_t = 5_000)]
        timeout_ms: u64,
    },
    /// Train a job on this machine.
    Train {
        /// Run coordinator and one worker in this process (the only mode so far).
        #[arg(long, required = true)]
        local: bool,
        /// The job spec (TOML).
        spec: PathBuf,
        /// Journal directory (default <run_dir>/coordinator).
        #[arg(long)]
        state_dir: Option<PathBuf>,
        /// The training loop.
        #[arg(long, value_enum, default_value_t = RunnerArg::Model)]
        runner: RunnerArg,
        /// Synthetic runner: sleep this long per step (ms).
        #[arg(long, default_value_t = 0)]
        step_delay_ms: u64,
        /// Skip the spec's `[evaluation]` of the final checkpoint.
        #[arg(long)]
        no_evaluate: bool,
        /// After evaluating, run the spec's `[promotion]` gate and promote to this robot.
        #[arg(long)]
        robot: Option<String>,
        /// Secret key to sign the policy export with (default <run_dir>/keys, generated).
        #[arg(long)]
        signing_key: Option<PathBuf>,
        /// The promotion log directory (default <run_dir>/promotions).
        #[arg(long)]
        promotions: Option<PathBuf>,
        /// Tell the robot runtime listening at this zenoh endpoint about a promotion.
        #[arg(long)]
        robot_endpoint: Option<String>,
        /// Evaluation: actions executed per chunk before re-planning. Default: the policy's
        /// `n_action_steps` (a job sets it in `[policy]`), else 4.
        #[arg(long, value_name = "N")]
        replan_every: Option<usize>,
        /// Evaluation threads (results do not depend on it).
        #[arg(long, default_value_t = 2)]
        eval_jobs: usize,
    },
}

/// `joyra job …`: what a client asks a coordinator, and the spec check.
#[derive(Debug, Subcommand)]
pub enum JobCommand {
    /// Submit a job spec to the coordinator. Idempotent: submitting the same spec again
    /// (a retry after a timeout) answers with the job the first submit created.
    Submit {
        /// The job spec (TOML).
        spec: PathBuf,
        /// The submission's idempotency key: every submit under one key gets the one job it
        /// first created. Default: the job name and the SHA-256 of the spec text and its
        /// directory. Pass a new key to run a finished job's spec again.
        #[arg(long)]
        idempotency_key: Option<String>,
        /// Client settings.
        #[command(flatten)]
        client: ClientArgs,
    },
    /// Show the status of one job or all.
    Status {
        /// The job (all when absent).
        job: Option<String>,
        /// Client settings.
        #[command(flatten)]
        client: ClientArgs,
    },
    /// Cancel a job.
    Cancel {
        /// The job.
        job: String,
        /// Client settings.
        #[command(flatten)]
        client: ClientArgs,
    },
    /// Print a job's log.
    Logs {
        /// The job.
        job: String,
        /// Keep printing lines as they come (workers' own tagged by worker and rank) until
        /// the job ends.
        #[arg(long)]
        follow: bool,
        /// Client settings.
        #[command(flatten)]
        client: ClientArgs,
    },
    /// Validate a job spec and print its stage plans.
    Validate {
        /// The job spec (TOML).
        spec: PathBuf,
    },
}

/// The worker's training loop; `session` and `keys` are the worker's own (None: local mode).
fn runner(
    kind: RunnerArg,
    step_delay_ms: u64,
    session: Option<(&zenoh::Session, &joyra_wire::Keys)>,
) -> Box<dyn StageRunner> {
    match kind {
        RunnerArg::Model => match session {
            Some((session, keys)) => crate::agent::model_runner(session, keys),
            None => crate::quickstart::local_runner(),
        },
        RunnerArg::Synthetic => Box::new(SyntheticRunner {
            step_delay: Duration::from_millis(step_delay_ms),
        }),
    }
}

/// A flag that SIGTERM and SIGINT set; a second one of them exits at once (status 1).
fn term_flag() -> std::io::Result<Arc<AtomicBool>> {
    let flag = Arc::new(AtomicBool::new(false));
    for signal in [signal_hook::consts::SIGTERM, signal_hook::consts::SIGINT] {
        // Registered first, so it sees the flag as the previous signal left it.
        signal_hook::flag::register_conditional_shutdown(signal, 1, flag.clone())?;
        signal_hook::flag::register(signal, flag.clone())?;
    }
    Ok(flag)
}

/// A worker's zenoh session. A client of a router that is not listening yet retries every
/// 2 s until it is (a peer's connection retries by itself), so worker pods may start before
/// the coordinator's; `None` when SIGTERM came first.
fn worker_session(zenoh: &ZenohArgs, term: &AtomicBool) -> anyhow::Result<Option<zenoh::Session>> {
    loop {
        match open_session(&zenoh.settings()) {
            Ok(s) => return Ok(Some(s)),
            Err(e) if zenoh.mode == ModeArg::Client => {
                tracing::warn!(error = %e, "the router is not reachable yet; retrying in 2 s");
            }
            Err(e) => return Err(e.into()),
        }
        for _ in 0..40 {
            if term.load(std::sync::atomic::Ordering::Relaxed) {
                tracing::info!("SIGTERM before the router was reachable; exiting");
                return Ok(None);
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

fn print_status(jobs: &[JobStatus]) {
    println!(
        "{:<24} {:<10} {:>5} {:>13} {:>4}  workers / message",
        "JOB", "STATE", "STAGE", "STEP", "GEN"
    );
    for s in jobs {
        println!(
            "{:<24} {:<10} {:>5} {:>13} {:>4}  [{}] {}",
            s.job.0,
            format!("{:?}", s.state).to_lowercase(),
            s.stage,
            format!("{}/{}", s.step, s.stage_steps),
            s.generation,
            s.workers.join(","),
            s.message
        );
    }
}

fn client_call(client: &ClientArgs, req: ClientRequest) -> anyhow::Result<ClientResponse> {
    let session = open_session(&client.zenoh.settings())?;
    let resp = request_as(
        &session,
        &client.zenoh.keys(),
        &client.user(),
        &req,
        Duration::from_millis(client.timeout_ms),
    )?;
    if client.json {
        println!("{}", serde_json::to_string_pretty(&resp)?);
    }
    if let ClientResponse::Error { message } = &resp {
        anyhow::bail!("{message}");
    }
    Ok(resp)
}

/// Runs one of the coordinator's subcommands.
pub fn run(cmd: Command) -> anyhow::Result<()> {
    match cmd {
        Command::Coordinator {
            mut zenoh,
            state_dir,
            replacement_grace_ms,
            storage_root,
            admins,
            no_evaluate,
            robot,
            signing_key,
        } => {
            if zenoh.listen.is_empty() {
                zenoh.listen.push("tcp/127.0.0.1:7447".into());
            }
            let session = open_session(&zenoh.settings())?;
            crate::health::serve(
                &session,
                &zenoh.keys(),
                crate::health::COORDINATOR_ID,
                "coordinator",
                &host_name(),
            )
            .map_err(anyhow::Error::msg)?;
            let mut cfg = ServiceConfig::new(zenoh.keys(), state_dir);
            cfg.replacement_grace = Duration::from_millis(replacement_grace_ms);
            let root = crate::storage::StorageRoot::new(&storage_root)
                .map_err(|e| anyhow::anyhow!("--storage-root {}: {e}", storage_root.display()))?;
            tracing::info!(root = %root.path().display(), "storage root: job paths must stay inside it");
            cfg.storage_root = Some(root);
            cfg.access = crate::security::Access { admins };
            cfg.job_end = (!no_evaluate).then(|| crate::job_end::JobEndOptions {
                signing_key,
                robot,
                jobs: 1,
                ..Default::default()
            });
            let mut service = Service::new(session, cfg)?;
            tracing::info!(listen = ?zenoh.listen, "coordinator up");
            // SIGTERM/SIGINT end the service loop between two ticks: every transition is
            // journalled already, so a restarted coordinator carries on.
            let stop = term_flag()?;
            service.run(&stop)?;
            tracing::info!("coordinator stopped by a signal; the journal is committed");
        }
        Command::Worker {
            zenoh,
            id,
            host,
            runner: kind,
            step_delay_ms,
            term_grace_secs,
            ranks,
        } => {
            let host = host.unwrap_or_else(host_name);
            if let Some(n) = ranks {
                let base = id.unwrap_or_else(|| host.clone());
                let worst = crate::ranks::run(n, &base)?;
                if worst != 0 {
                    anyhow::bail!("--ranks {n}: the worst rank exited with status {worst}");
                }
                return Ok(());
            }
            crate::ranks::die_with_parent();
            let id = id.unwrap_or_else(|| format!("{host}-{}", std::process::id()));
            let term = term_flag()?;
            let Some(session) = worker_session(&zenoh, &term)? else {
                return Ok(());
            };
            crate::health::serve(&session, &zenoh.keys(), &id, "worker", &host)
                .map_err(anyhow::Error::msg)?;
            let shutdown = Arc::new(AtomicBool::new(false));
            crate::agent::exit_after_grace(term.clone(), Duration::from_secs(term_grace_secs))?;
            // The model runner stops itself at its next step boundary on SIGTERM.
            let runner = match kind {
                RunnerArg::Model => {
                    crate::agent::model_runner_preemptible(&session, &zenoh.keys(), term.clone())
                }
                RunnerArg::Synthetic => {
                    runner(kind, step_delay_ms, Some((&session, &zenoh.keys())))
                }
            };
            crate::agent::serve_draining(
                &session,
                &zenoh.keys(),
                id,
                host,
                runner,
                &shutdown,
                term,
            )?;
        }
        Command::Health {
            zenoh,
            id,
            timeout_ms,
        } => {
            let session = open_session(&zenoh.settings())?;
            let asked = format!("{:?}", zenoh.connect);
            let got = crate::health::check(
                &session,
                &zenoh.keys(),
                &id,
                Duration::from_millis(timeout_ms),
                &asked,
            )
            .map_err(anyhow::Error::msg)?;
            for h in got {
                println!(
                    "{} healthy: {} on {}, pid {}, up {:.1} s",
                    h.id,
                    h.role,
                    h.host,
                    h.pid,
                    h.uptime_ms as f64 / 1000.0
                );
            }
        }
        Command::Train {
            local: _,
            spec,
            state_dir,
            runner: kind,
            step_delay_ms,
            no_evaluate,
            robot,
            signing_key,
            promotions,
            robot_endpoint,
            replan_every,
            eval_jobs,
        } => {
            let started = std::time::Instant::now();
            let status = train_local(
                &spec,
                LocalOptions {
                    state_dir,
                    runner: runner(kind, step_delay_ms, None),
                    progress: true,
                },
            )?;
            print_status(std::slice::from_ref(&status));
            let job = crate::spec::Job::load(&spec)?;
            match (
                &status.last_checkpoint,
                no_evaluate || job.evaluation.is_none(),
            ) {
                (_, true) => {}
                (None, false) => tracing::warn!("no final checkpoint: nothing to evaluate"),
                (Some(_), false) if kind == RunnerArg::Synthetic => {
                    tracing::info!("synthetic runner: no model checkpoint to evaluate")
                }
                (Some(ckpt), false) => {
                    let opts = crate::job_end::JobEndOptions {
                        signing_key,
                        robot,
                        promotions_dir: promotions,
                        robot_endpoint,
                        replan_every,
                        jobs: eval_jobs,
                    };
                    if let Some(s) = crate::job_end::run(&job, ckpt, &opts)? {
                        println!(
                            "evaluation: {:.1}% average success; report {}; policy {}",
                            100.0 * s.average_success,
                            s.report_dir.display(),
                            s.policy_dir.display()
                        );
                        match s.promoted {
                            Some(true) => println!("promotion: passed the gate, promoted"),
                            Some(false) => println!("promotion: did not pass the gate"),
                            None => {}
                        }
                    }
                }
            }
            println!(
                "wall time: {:.1} min (data, training{})",
                started.elapsed().as_secs_f64() / 60.0,
                if no_evaluate || job.evaluation.is_none() {
                    ""
                } else {
                    ", evaluation"
                }
            );
        }
    }
    Ok(())
}

/// Runs one of the `joyra job` subcommands.
pub fn run_job(cmd: JobCommand) -> anyhow::Result<()> {
    match cmd {
        JobCommand::Submit {
            spec,
            idempotency_key,
            client,
        } => {
            // Validate here first: the error names the user's file, not "<submitted>".
            let job = Job::load(&spec)?;
            let text = std::fs::read_to_string(&spec)?;
            let key = idempotency_key.unwrap_or_else(|| {
                default_submission_key(&job.name, &spec_digest(&text, &job.base_dir))
            });
            let session = open_session(&client.zenoh.settings())?;
            let (resp, receipt) = submit(
                &session,
                &client.zenoh.keys(),
                &client.user(),
                text,
                job.base_dir.clone(),
                &key,
                Duration::from_millis(client.timeout_ms),
            )?;
            if client.json {
                println!("{}", serde_json::to_string_pretty(&resp)?);
            }
            match (&resp, &receipt) {
                (ClientResponse::Error { message }, _) => anyhow::bail!("{message}"),
                (ClientResponse::Submitted { job }, Some(r)) if r.existing => eprintln!(
                    "{job} was already submitted under idempotency key {:?} ({}): \
                     answered with it, nothing new started",
                    r.idempotency_key,
                    format!("{:?}", r.state).to_lowercase()
                ),
                _ => {}
            }
            if let (ClientResponse::Submitted { job }, false) = (&resp, client.json) {
                println!("{job}");
            }
        }
        JobCommand::Status { job, client } => {
            let resp = client_call(
                &client,
                ClientRequest::Status {
                    job: job.map(JobId),
                },
            )?;
            if let (ClientResponse::Status { jobs }, false) = (&resp, client.json) {
                print_status(jobs);
            }
        }
        JobCommand::Cancel { job, client } => {
            let resp = client_call(&client, ClientRequest::Cancel { job: JobId(job) })?;
            if let (ClientResponse::Cancelled { job, state }, false) = (&resp, client.json) {
                println!("{job} {}", format!("{state:?}").to_lowercase());
            }
        }
        JobCommand::Logs {
            job,
            follow: true,
            client,
        } => {
            let session = open_session(&client.zenoh.settings())?;
            let state = crate::client::follow_logs(
                &session,
                &client.zenoh.keys(),
                &client.user(),
                &JobId(job.clone()),
                Duration::from_millis(500),
                Duration::from_millis(client.timeout_ms),
                &mut |l| println!("{} {}", l.unix_ms, l.text),
            )?;
            eprintln!("{job} {}", format!("{state:?}").to_lowercase());
        }
        JobCommand::Logs {
            job,
            follow: false,
            client,
        } => {
            let resp = client_call(
                &client,
                ClientRequest::Logs {
                    job: JobId(job),
                    since: 0,
                },
            )?;
            if let (ClientResponse::Logs { lines, .. }, false) = (&resp, client.json) {
                for l in lines {
                    println!("{} {}", l.unix_ms, l.text);
                }
            }
        }
        JobCommand::Validate { spec } => {
            let job = Job::load(&spec)?;
            println!("{}", serde_json::to_string_pretty(&job.stages)?);
            eprintln!(
                "{}: valid; {} stage(s), {} steps, {} worker(s)",
                spec.display(),
                job.stages.len(),
                job.total_steps(),
                job.workers
            );
        }
    }
    Ok(())
}
