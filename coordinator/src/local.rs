//! Local mode (`joyra train --local job.toml`): the coordinator service and one worker agent
//! in one process, on one embedded zenoh session that listens on nothing and scouts nothing —
//! no router, nothing to install. The same service code runs as in a cluster (journal,
//! stages, checkpoints, metrics, plots), so a local run interrupted and started again carries
//! on from its journal.
//!
//! It must not add behaviour of its own beyond wiring and showing progress.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use indicatif::{ProgressBar, ProgressStyle};
use joyra_wire::{JobId, JobState, JobStatus, Keys, StageRunner, ZenohMode, ZenohSettings};

use crate::agent;
use crate::client::{open_session, ClientError};
use crate::journal::Journal;
use crate::service::{Service, ServiceConfig, ServiceError};
use crate::spec::{Job, SpecError};

/// An error of a local run.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum LocalError {
    /// The job spec is bad.
    #[error(transparent)]
    Spec(#[from] SpecError),
    /// The embedded session could not be opened.
    #[error(transparent)]
    Session(#[from] ClientError),
    /// The service failed.
    #[error(transparent)]
    Service(#[from] ServiceError),
    /// The spec file could not be read.
    #[error("cannot read {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// A `[[data.generate]]` entry failed.
    #[error("{0}")]
    Generate(String),
    /// The job was refused at submission.
    #[error("job refused: {0}")]
    Refused(String),
    /// The job ended failed or cancelled.
    #[error("job {job} ended {state:?}: {message}")]
    Ended {
        /// The job.
        job: JobId,
        /// Its final state.
        state: JobState,
        /// Why.
        message: String,
    },
}

/// How a local run is set up.
pub struct LocalOptions {
    /// Where the journal goes (default `<run_dir>/coordinator`).
    pub state_dir: Option<PathBuf>,
    /// The training loop of the one worker.
    pub runner: Box<dyn StageRunner>,
    /// Draw a progress bar on stderr.
    pub progress: bool,
}

/// The host name (`$HOSTNAME`, `/etc/hostname`, or `localhost`).
pub fn host_name() -> String {
    std::env::var("HOSTNAME")
        .ok()
        .filter(|h| !h.is_empty())
        .or_else(|| {
            std::fs::read_to_string("/etc/hostname")
                .ok()
                .map(|h| h.trim().to_string())
                .filter(|h| !h.is_empty())
        })
        .unwrap_or_else(|| "localhost".to_string())
}

/// Runs the job at `spec_path` to its end in this process, on one worker, and returns its
/// final status.
/// If the journal holds an unfinished job of the same name (an interrupted earlier run),
/// that job is carried on instead of submitting a new one.
pub fn train_local(spec_path: &Path, opts: LocalOptions) -> Result<JobStatus, LocalError> {
    let job = Job::load(spec_path)?;
    for g in crate::datagen::ensure_data(&job).map_err(LocalError::Generate)? {
        if g.skipped {
            tracing::info!(source = %g.source, dir = %g.dir.display(), "data.generate: already generated");
        } else {
            tracing::info!(source = %g.source, dir = %g.dir.display(), episodes = g.episodes, seconds = g.seconds, "data.generate: generated");
        }
    }
    let state_dir = opts
        .state_dir
        .clone()
        .unwrap_or_else(|| job.run_dir.join("coordinator"));
    let settings = ZenohSettings {
        mode: ZenohMode::Peer,
        listen: Vec::new(),
        connect: Vec::new(),
        multicast_scouting: false,
        lease_ms: 2000,
        config_file: None,
    };
    let session = open_session(&settings)?;
    let keys = Keys::new(format!("joyra/local-{}", std::process::id()));
    let mut cfg = ServiceConfig::new(keys.clone(), state_dir.clone());
    cfg.replacement_grace = Duration::from_millis(200);
    cfg.settle = Duration::from_millis(300);
    // Find an interrupted run of this job before the service (which locks the journal).
    let unfinished = Journal::open(&state_dir.join("journal.redb"))
        .and_then(|j| j.jobs())
        .ok()
        .and_then(|jobs| {
            jobs.into_iter()
                .rev()
                .find(|r| r.job.name == job.name && !r.state.is_terminal())
                .map(|r| r.id)
        });
    let mut service = Service::new(session.clone(), cfg)?;
    let id = match unfinished {
        Some(id) => {
            tracing::info!(job = %id, "carrying on an interrupted local run");
            id
        }
        None => {
            // One worker, whatever the spec asks for a cluster: the fixed micro-batches make
            // its parameters the same as a group's.
            let mut local_job = job.clone();
            local_job.workers = 1;
            local_job.min_workers = 1;
            match service.submit_job(local_job) {
                joyra_wire::ClientResponse::Submitted { job } => job,
                joyra_wire::ClientResponse::Error { message } => {
                    return Err(LocalError::Refused(message))
                }
                other => return Err(LocalError::Refused(format!("{other:?}"))),
            }
        }
    };
    let shutdown = Arc::new(AtomicBool::new(false));
    let agent_thread = {
        let (session, keys, shutdown) = (session.clone(), keys.clone(), shutdown.clone());
        let runner = opts.runner;
        std::thread::Builder::new()
            .name("local-worker".into())
            .spawn(move || {
                agent::serve(
                    &session,
                    &keys,
                    "local-0".to_string(),
                    host_name(),
                    runner,
                    &shutdown,
                )
            })
            .map_err(|source| LocalError::Io {
                path: PathBuf::from("<thread>"),
                source,
            })?
    };
    let total = job.total_steps();
    let bar = if opts.progress {
        let b = ProgressBar::new(total);
        b.set_style(
            ProgressStyle::with_template(
                "{spinner} [{elapsed_precise}] {bar:40} {pos}/{len} steps  {msg}",
            )
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
        );
        b
    } else {
        ProgressBar::hidden()
    };
    let result = loop {
        if let Err(e) = service.tick(Duration::from_millis(20)) {
            break Err(LocalError::from(e));
        }
        let status = match service.statuses() {
            Ok(s) => s.into_iter().find(|s| s.job == id),
            Err(e) => break Err(e.into()),
        };
        let Some(status) = status else { continue };
        let before: u64 = job
            .stages
            .iter()
            .take(usize::from(status.stage.saturating_sub(1)))
            .map(|s| s.steps)
            .sum();
        bar.set_position((before + status.step).min(total));
        bar.set_message(format!("stage {} {:?}", status.stage, status.state));
        if status.state.is_terminal() {
            break Ok(status);
        }
    };
    bar.finish_and_clear();
    shutdown.store(true, Ordering::Relaxed);
    match agent_thread.join() {
        Ok(Err(e)) => tracing::warn!(error = %e, "local worker agent"),
        Err(_) => tracing::warn!("local worker agent panicked"),
        Ok(Ok(())) => {}
    }
    let status = result?;
    if status.state != JobState::Succeeded {
        return Err(LocalError::Ended {
            job: status.job,
            state: status.state,
            message: status.message,
        });
    }
    Ok(status)
}
