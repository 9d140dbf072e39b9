//! The client API: what `joyra job submit|status|cancel|logs` ask the coordinator and its answers.

use crate::*;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// A request from a client (`joyra job submit|status|cancel|logs`) to the coordinator.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "op", rename_all = "snake_case")]
pub enum ClientRequest {
    /// Submit a job: the spec's TOML text and the directory relative paths in it resolve
    /// against (the client's directory of the spec file).
    Submit {
        /// The job spec as TOML text.
        spec_toml: String,
        /// Where the spec file lives; relative paths in the spec resolve against it.
        base_dir: PathBuf,
    },
    /// The status of one job, or of every job when `job` is `None`.
    Status {
        /// The job, or all.
        job: Option<JobId>,
    },
    /// Cancel a job: its workers are stopped and it ends `Cancelled`.
    Cancel {
        /// The job.
        job: JobId,
    },
    /// A job's log lines from index `since` on.
    Logs {
        /// The job.
        job: JobId,
        /// The first line index wanted (0 for all).
        since: u64,
    },
}

/// The coordinator's answer to a [`ClientRequest`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "reply", rename_all = "snake_case")]
pub enum ClientResponse {
    /// The job was validated and queued.
    Submitted {
        /// Its identifier.
        job: JobId,
    },
    /// The jobs asked about, oldest first.
    Status {
        /// One entry per job.
        jobs: Vec<JobStatus>,
    },
    /// The job is cancelled (or already ended; `state` says which).
    Cancelled {
        /// The job.
        job: JobId,
        /// Its state after the request.
        state: JobState,
    },
    /// Log lines from `since` on; ask again with `next` for more.
    Logs {
        /// The lines.
        lines: Vec<LogLine>,
        /// The index to ask from next time.
        next: u64,
    },
    /// The request was refused: a bad spec, an unknown job. `message` names what and where.
    Error {
        /// What went wrong.
        message: String,
    },
}

/// Where a job is in its life.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum JobState {
    /// Accepted, waiting for enough workers.
    Queued,
    /// A group is running one of its stages.
    Running,
    /// A worker was lost; the group is being stopped and re-formed.
    Reforming,
    /// Every stage finished.
    Succeeded,
    /// A stage failed in a way retrying cannot mend (the message says why).
    Failed,
    /// Cancelled by a client.
    Cancelled,
}

impl JobState {
    /// Whether the job has ended (succeeded, failed or cancelled).
    pub fn is_terminal(self) -> bool {
        matches!(
            self,
            JobState::Succeeded | JobState::Failed | JobState::Cancelled
        )
    }
}

/// One job's status as `joyra job status` shows it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JobStatus {
    /// The job.
    pub job: JobId,
    /// The spec's name.
    pub name: String,
    /// Its state.
    pub state: JobState,
    /// The current (or last) stage, 1–3.
    pub stage: u8,
    /// The last step reported done within that stage.
    pub step: u64,
    /// That stage's total steps.
    pub stage_steps: u64,
    /// The group's generation (bumped at each re-form).
    pub generation: u64,
    /// The workers of the current group, in rank order.
    pub workers: Vec<WorkerId>,
    /// The last committed checkpoint of the job, if any.
    pub last_checkpoint: Option<PathBuf>,
    /// The run directory (metrics, plots, checkpoints).
    pub run_dir: PathBuf,
    /// A human-readable note: why it failed, what it waits for.
    pub message: String,
    /// The user who submitted it (none in local mode).
    #[serde(default)]
    pub submitter: Option<String>,
}

/// One line of a job's log.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LogLine {
    /// Milliseconds since the Unix epoch.
    pub unix_ms: u64,
    /// The text.
    pub text: String,
}
