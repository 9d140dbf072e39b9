//! The coordinator ↔ worker protocol: groups, commands, replies, events, and the [`StageRunner`] a worker drives.

use crate::*;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::PathBuf;

/// One member of a group, in rank order.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Peer {
    /// Its rank.
    pub rank: u32,
    /// Its worker id.
    pub worker: WorkerId,
    /// Its host name (same-host ranks reduce through iceoryx2, others through zenoh).
    pub host: String,
}

/// The coordinator's order to one worker: run a stage as rank `rank` of `peers`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunStage {
    /// The job.
    pub job: JobId,
    /// The group's generation.
    pub generation: u64,
    /// This worker's rank.
    pub rank: u32,
    /// The group, in rank order (host-major), `peers.len()` = the world size.
    pub peers: Vec<Peer>,
    /// What to run.
    pub plan: StagePlan,
    /// The checkpoint to start from: the last one of this stage when resuming, the previous
    /// stage's final one when starting stages 2 and 3, none for a fresh stage 1. The worker
    /// takes the step, sampler and optimiser state from its manifest. It is the newest
    /// checkpoint the coordinator has *heard of*: a runner must prefer a newer verified
    /// checkpoint of the same job and stage under `plan.checkpoint.dir` (reports may have
    /// been lost while the coordinator was down, and retention may have removed this one).
    pub resume_from: Option<PathBuf>,
    /// The job's run directory (the coordinator writes `metrics.jsonl` and plots there from
    /// the [`EventKind::Step`] reports; a worker may put its own files under it).
    pub run_dir: PathBuf,
    /// No collective may wait longer than this for a peer before failing the step.
    pub collective_deadline_ms: u64,
}

impl RunStage {
    /// The world size.
    pub fn world_size(&self) -> u32 {
        self.peers.len() as u32
    }
}

/// A command from the coordinator, sent as a `get` on [`Keys::worker_control`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "cmd", rename_all = "snake_case")]
pub enum WorkerCommand {
    /// Ask who the worker is (answered with [`WorkerReply::Info`]).
    Describe,
    /// Run a stage (answered with [`WorkerReply::Accepted`] once it has started, or
    /// [`WorkerReply::Refused`]). Boxed: the order is far larger than the other commands.
    Run(Box<RunStage>),
    /// Stop whatever runs for (job, generation) at the next step boundary or deadline,
    /// without committing a checkpoint (answered with [`WorkerReply::Accepted`]).
    Stop {
        /// The job.
        job: JobId,
        /// The generation to stop (older ones are already stopped).
        generation: u64,
        /// Why (logged by the worker).
        reason: String,
    },
}

/// Who a worker is.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct WorkerInfo {
    /// Its id.
    pub worker: WorkerId,
    /// Its host name.
    pub host: String,
    /// Its process id.
    pub pid: u32,
    /// Its [`PROTOCOL_VERSION`].
    pub protocol: u32,
    /// The (job, generation) it runs now, if any.
    pub busy: Option<(JobId, u64)>,
}

/// A worker's answer to a [`WorkerCommand`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "reply", rename_all = "snake_case")]
pub enum WorkerReply {
    /// Who it is.
    Info(WorkerInfo),
    /// The command was taken.
    Accepted,
    /// The command was refused (busy with another job, a plan it cannot run...).
    Refused {
        /// Why, naming what.
        reason: String,
    },
}

/// Metrics of one completed step, as rank 0 reports them; the coordinator appends them to
/// `<run_dir>/metrics.jsonl`, one object per line.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepMetrics {
    /// The stage.
    pub stage: u8,
    /// The step within the stage, 0-based (this step is done).
    pub step: u64,
    /// Each loss term by name (`nll`, `flow`, ...) and `total`.
    pub losses: BTreeMap<String, f64>,
    /// Samples consumed per source in this stage so far (cumulative, actual).
    pub samples_actual: BTreeMap<String, u64>,
    /// The mixture's cumulative target per source at this step.
    pub samples_target: BTreeMap<String, f64>,
    /// The global gradient norm before clipping.
    pub grad_norm: f64,
    /// The learning rate used.
    pub lr: f64,
    /// Global samples per second over this step.
    pub samples_per_sec: f64,
    /// The fraction of the step's wall time spent in communication, 0–1.
    pub comm_fraction: f64,
    /// The world size that ran it.
    pub world_size: u32,
    /// Each rank's busy time of its previous step, in ms (wall time less the wait for
    /// peers), in rank order: the coordinator's straggler report reads it.
    #[serde(default)]
    pub rank_busy_ms: Vec<f64>,
    /// Each rank's mean delay as a sender in its previous step, in ms (how long its
    /// cross-host messages took to arrive; 0 where none was measured), in rank order.
    #[serde(default)]
    pub rank_delay_ms: Vec<f64>,
}

/// What a worker reports, `put` on [`Keys::events`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WorkerEvent {
    /// The worker that reports.
    pub worker: WorkerId,
    /// Its rank in the group.
    pub rank: u32,
    /// The job.
    pub job: JobId,
    /// The group's generation.
    pub generation: u64,
    /// What happened.
    pub kind: EventKind,
}

/// The things a worker reports.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "event", rename_all = "snake_case")]
pub enum EventKind {
    /// The stage began at `start_step` (after loading its checkpoint, if any).
    Started {
        /// The stage.
        stage: u8,
        /// The first step it will run.
        start_step: u64,
    },
    /// A step finished (rank 0 only).
    Step(StepMetrics),
    /// Rank 0 committed a checkpoint after `step` steps of `stage` were done.
    Checkpoint {
        /// The stage.
        stage: u8,
        /// Steps done in the stage when it was taken (resume continues at this step).
        step: u64,
        /// The committed checkpoint directory.
        path: PathBuf,
    },
    /// The stage's last step is done and its final checkpoint committed (every rank reports
    /// it when its run ends; the coordinator acts on rank 0's).
    StageDone {
        /// The stage.
        stage: u8,
        /// The final checkpoint, which the next stage starts from.
        checkpoint: PathBuf,
    },
    /// The stage failed on this worker (a peer lost, a collective past its deadline, bad
    /// data...). `retryable` is false for errors a re-formed group would hit again.
    Failed {
        /// The stage.
        stage: u8,
        /// What went wrong, naming what and where.
        error: String,
        /// Whether re-forming and resuming can help.
        retryable: bool,
    },
    /// The worker stopped on a [`WorkerCommand::Stop`] and is idle again.
    Stopped {
        /// The stage it was running.
        stage: u8,
    },
    /// A line for the job's log.
    Log {
        /// The text.
        text: String,
    },
}

/// Why a stage run ended without finishing (exhaustive: the agent maps each to an event).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum RunError {
    /// It was asked to stop ([`WorkerCommand::Stop`]) and did, without a checkpoint.
    #[error("stopped")]
    Stopped,
    /// It failed in a way a re-formed group may not (a peer lost, a collective deadline).
    #[error("{0}")]
    Retryable(String),
    /// It failed in a way a retry would repeat (bad data, a plan it cannot run).
    #[error("{0}")]
    Fatal(String),
}

/// One rank's training of one stage, as the worker crate implements it and the worker agent
/// (the process that speaks this protocol) drives it. Pure interface: no I/O here.
pub trait StageRunner: Send {
    /// Runs `order` from its resume point (`order.resume_from`'s step, or 0) to the stage's
    /// last step. Calls `report` with [`EventKind::Started`], then (rank 0) each
    /// [`EventKind::Step`] and [`EventKind::Checkpoint`]; returns the stage's final
    /// checkpoint (rank 0; other ranks return the path rank 0 commits to). Must look at
    /// `stop` at least once per step and between collective waits, and return
    /// [`RunError::Stopped`] soon after it is set.
    fn run_stage(
        &mut self,
        order: &RunStage,
        stop: &std::sync::atomic::AtomicBool,
        report: &mut dyn FnMut(EventKind),
    ) -> Result<PathBuf, RunError>;
}
