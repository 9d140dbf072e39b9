//! joyra-wire: the messages the coordinator, its clients (`joyra job submit/status/cancel/logs`)
//! and its workers exchange over zenoh — key expressions, the client API, the stage plan a
//! worker runs, and the events a worker reports — all as serde types encoded as JSON.
//!
//! It must not open sessions, touch files or depend on any other joyra crate: it is the
//! vocabulary both sides share, nothing more. Bulk data (gradients) never travels in these
//! types; the collectives carry their own buffers.
//!
//! # Overview
//!
//! - [`Keys`] names every key expression under one namespace prefix (default `joyra`).
//! - Clients send a [`ClientRequest`] as the payload of a zenoh `get` on [`Keys::api`]; the
//!   coordinator answers with one [`ClientResponse`].
//! - A worker declares a liveliness token on [`Keys::worker_liveliness`] and a queryable on
//!   [`Keys::worker_control`]; the coordinator sends it a [`WorkerCommand`] as a `get` payload
//!   and the worker answers one [`WorkerReply`].
//! - A worker `put`s [`WorkerEvent`]s on [`Keys::events`]: step metrics, checkpoints, the end
//!   of a stage, failures.
//! - [`ZenohSettings`] renders the one zenoh configuration both sides use (peer mode,
//!   explicit endpoints, multicast scouting off by default).
//!
//! Every message carries the job and the **generation**: the coordinator bumps the generation
//! each time a group (re-)forms, and a worker or coordinator ignores a message from an older
//! generation, so a stopped group can never disturb its replacement.
//!
//! ```
//! use joyra_wire::{decode, encode, ClientRequest, Keys};
//! let keys = Keys::new("joyra");
//! assert_eq!(keys.api(), "joyra/coordinator/api");
//! let bytes = encode(&ClientRequest::Status { job: None }).unwrap();
//! let back: ClientRequest = decode(&bytes).unwrap();
//! assert_eq!(back, ClientRequest::Status { job: None });
//! ```
#![deny(missing_docs)]

use std::collections::BTreeMap;
use std::fmt;
use std::path::PathBuf;

use serde::{de::DeserializeOwned, Deserialize, Serialize};

/// The protocol version; a worker whose [`WorkerInfo::protocol`] differs is refused.
pub const PROTOCOL_VERSION: u32 = 1;

/// An error encoding or decoding a wire message.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum WireError {
    /// The bytes were not a valid message of the expected type.
    #[error("cannot decode {what} from {len} bytes: {source}")]
    Decode {
        /// The Rust type that was expected.
        what: &'static str,
        /// How many bytes arrived.
        len: usize,
        /// What serde_json said, with line and column.
        source: serde_json::Error,
    },
    /// A message could not be encoded (a map with non-string keys, a non-finite float...).
    #[error("cannot encode {what}: {source}")]
    Encode {
        /// The Rust type being encoded.
        what: &'static str,
        /// What serde_json said.
        source: serde_json::Error,
    },
}

/// Encodes a message as JSON bytes.
pub fn encode<T: Serialize>(msg: &T) -> Result<Vec<u8>, WireError> {
    serde_json::to_vec(msg).map_err(|source| WireError::Encode {
        what: std::any::type_name::<T>(),
        source,
    })
}

/// Decodes a message from JSON bytes; malformed input is an error, never a panic.
pub fn decode<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, WireError> {
    serde_json::from_slice(bytes).map_err(|source| WireError::Decode {
        what: std::any::type_name::<T>(),
        len: bytes.len(),
        source,
    })
}

/// A job's identifier, assigned by the coordinator at submission (`<name>-<n>`).
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(transparent)]
pub struct JobId(pub String);

impl fmt::Display for JobId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

/// A worker's identifier: unique in the fleet, stable across its lifetime, a single zenoh key
/// chunk (no `/`, `*`, `$`, `?`, `#`); by default `<host>-<pid>`.
pub type WorkerId = String;

/// The key expressions of one joyra deployment, all under one namespace prefix.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Keys {
    prefix: String,
}

impl Keys {
    /// Keys under `prefix` (e.g. `joyra`, or `joyra/test-1234` to isolate a test).
    pub fn new(prefix: impl Into<String>) -> Self {
        let prefix: String = prefix.into();
        Keys {
            prefix: prefix.trim_end_matches('/').to_string(),
        }
    }

    /// The namespace prefix.
    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    /// The coordinator's queryable for [`ClientRequest`]s.
    pub fn api(&self) -> String {
        format!("{}/coordinator/api", self.prefix)
    }

    /// Where user `user` sends its [`ClientRequest`]s (`<api>/<user>`): access control lets
    /// a client certificate query only its own name's key, so the name is authenticated.
    pub fn api_as(&self, user: &str) -> String {
        format!("{}/coordinator/api/{user}", self.prefix)
    }

    /// The selector the coordinator's queryable answers: every user's key.
    pub fn api_all(&self) -> String {
        format!("{}/coordinator/api/*", self.prefix)
    }

    /// The user a request on `key` comes from (`None` unless it is `<api>/<user>`).
    pub fn user_from_api(&self, key: &str) -> Option<String> {
        let rest = key.strip_prefix(&self.api())?.strip_prefix('/')?;
        let plain = !rest.is_empty()
            && rest
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.' | '@'));
        plain.then(|| rest.to_string())
    }

    /// The coordinator's liveliness token (workers and clients can see it come and go).
    pub fn coordinator_liveliness(&self) -> String {
        format!("{}/live/coordinator", self.prefix)
    }

    /// Worker `worker`'s liveliness token: present exactly while the worker process lives.
    pub fn worker_liveliness(&self, worker: &str) -> String {
        format!("{}/live/worker/{worker}", self.prefix)
    }

    /// The selector matching every worker's liveliness token.
    pub fn worker_liveliness_all(&self) -> String {
        format!("{}/live/worker/*", self.prefix)
    }

    /// Recovers the worker id from a liveliness token's key expression, if it is one.
    pub fn worker_from_liveliness(&self, key: &str) -> Option<WorkerId> {
        let rest = key
            .strip_prefix(&self.prefix)?
            .strip_prefix("/live/worker/")?;
        (!rest.is_empty() && !rest.contains('/')).then(|| rest.to_string())
    }

    /// Worker `worker`'s queryable for [`WorkerCommand`]s.
    pub fn worker_control(&self, worker: &str) -> String {
        format!("{}/worker/{worker}/control", self.prefix)
    }

    /// Where workers `put` their [`WorkerEvent`]s for the coordinator.
    pub fn events(&self) -> String {
        format!("{}/coordinator/events", self.prefix)
    }

    /// The key prefix a group's zenoh collectives may use for their own traffic
    /// (`<prefix>/collective/<job>/<generation>/...`): one per generation, so a stopped
    /// group's late messages never reach its successor.
    pub fn collective(&self, job: &JobId, generation: u64) -> String {
        format!("{}/collective/{job}/{generation}", self.prefix)
    }
}

impl Default for Keys {
    fn default() -> Self {
        Keys::new("joyra")
    }
}

/// Whether a zenoh session is a peer or a router (or a client of one).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum ZenohMode {
    /// Peer to peer over the explicit endpoints (the default; local mode and small clusters).
    #[default]
    Peer,
    /// A router other sessions connect to (a cluster's coordinator may be one).
    Router,
    /// A client of a router (workers in a routed cluster).
    Client,
}

/// The zenoh settings every joyra process renders into a zenoh JSON5 configuration.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ZenohSettings {
    /// Peer, router or client.
    #[serde(default)]
    pub mode: ZenohMode,
    /// Endpoints to listen on, e.g. `tcp/127.0.0.1:7447`.
    #[serde(default)]
    pub listen: Vec<String>,
    /// Endpoints to connect to, e.g. `tcp/coordinator:7447`.
    #[serde(default)]
    pub connect: Vec<String>,
    /// Multicast scouting (off by default: explicit endpoints only).
    #[serde(default)]
    pub multicast_scouting: bool,
    /// The transport lease in milliseconds: a hung peer is declared lost after about this
    /// long (zenoh's default is 10 000; joyra's 2 000).
    #[serde(default = "default_lease_ms")]
    pub lease_ms: u64,
    /// A zenoh JSON5 configuration file the settings above are laid over (TLS
    /// certificates, access control); `None`: plain zenoh, for a single machine.
    #[serde(default)]
    pub config_file: Option<PathBuf>,
}

fn default_lease_ms() -> u64 {
    2000
}

impl Default for ZenohSettings {
    fn default() -> Self {
        ZenohSettings {
            mode: ZenohMode::Peer,
            listen: Vec::new(),
            connect: Vec::new(),
            multicast_scouting: false,
            lease_ms: default_lease_ms(),
            config_file: None,
        }
    }
}

impl ZenohSettings {
    /// Renders the settings as a zenoh JSON5 configuration (`zenoh::Config::from_json5`).
    /// Multicast scouting is off unless asked for. Gossip is on with multicast, and for a
    /// peer that listens ([`ZenohSettings::gossips`]): peers that connect to one coordinator
    /// learn each other's listeners from it and connect directly, so a group spread over hosts
    /// meets without a router and its gradients are not relayed. An empty `listen` means no
    /// listener at all (an embedded, local-only session, or one that only connects out).
    pub fn to_json5(&self) -> String {
        let mode = match self.mode {
            ZenohMode::Peer => "peer",
            ZenohMode::Router => "router",
            ZenohMode::Client => "client",
        };
        let list = |v: &[String]| serde_json::Value::from(v.to_vec()).to_string();
        let mut cfg = format!(
            "{{ mode: \"{mode}\", connect: {{ endpoints: {} }}, scouting: {{ multicast: {{ enabled: {} }}, gossip: {{ enabled: {} }} }}, transport: {{ link: {{ tx: {{ lease: {} }} }} }}",
            list(&self.connect),
            self.multicast_scouting,
            self.gossips(),
            self.lease_ms.max(100),
        );
        cfg.push_str(&format!(
            ", listen: {{ endpoints: {} }} }}",
            list(&self.listen)
        ));
        cfg
    }

    /// Whether the session gossips: with multicast scouting, or as a listening peer (only a
    /// session others can reach is worth telling about; one that only connects out stays
    /// on its listed endpoints).
    pub fn gossips(&self) -> bool {
        self.multicast_scouting || (self.mode == ZenohMode::Peer && !self.listen.is_empty())
    }
}

// ---------------------------------------------------------------------------------------
// Client API: joyra job submit / status / cancel / logs.
// ---------------------------------------------------------------------------------------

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

// ---------------------------------------------------------------------------------------
// The stage plan: everything a worker needs to run one stage of a job.
// ---------------------------------------------------------------------------------------

/// The loss a stage optimises (paper §Training Recipe).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LossKind {
    /// Stage 1: next-token NLL over text and FAST action tokens.
    Nll,
    /// Stage 2: α·NLL + flow matching.
    NllFlow,
    /// Stage 3: flow matching only.
    Flow,
}

/// A learning-rate schedule: linear warmup to `peak`, then cosine decay to `floor` at the
/// stage's last step.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LrSchedule {
    /// The peak learning rate.
    pub peak: f64,
    /// Linear warmup steps from 0 to `peak`.
    pub warmup_steps: u64,
    /// The cosine floor reached at the stage's last step.
    pub floor: f64,
}

impl LrSchedule {
    /// The learning rate at `step` (0-based) of a stage of `total_steps`: warmup
    /// `peak·(step+1)/warmup`, then `floor + (peak−floor)·(1+cos(π·p))/2` with
    /// `p = (step−warmup)/(total−warmup)` clamped to [0, 1].
    pub fn at(&self, step: u64, total_steps: u64) -> f64 {
        if step < self.warmup_steps {
            return self.peak * (step + 1) as f64 / self.warmup_steps as f64;
        }
        let span = total_steps.saturating_sub(self.warmup_steps).max(1) as f64;
        let p = ((step - self.warmup_steps) as f64 / span).clamp(0.0, 1.0);
        self.floor + (self.peak - self.floor) * 0.5 * (1.0 + (std::f64::consts::PI * p).cos())
    }
}

/// One data source the job reads: a name (`web`, `human`, `sim`, `real`, or any) and
/// the directory of its MCAP files.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct SourcePlan {
    /// The source's name, as mixtures refer to it.
    pub name: String,
    /// The directory holding its MCAP files (absolute).
    pub dir: PathBuf,
    /// Whether its episodes count toward the normalisation statistics (`[data] stats_from`;
    /// when every source does, the statistics are those of all the data).
    #[serde(default = "stats_default")]
    pub stats: bool,
}

fn stats_default() -> bool {
    true
}

/// One source's share of a stage's mixture: a constant weight, or a piecewise-linear
/// schedule over the stage's steps.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MixtureEntry {
    /// The source's name (one of [`StagePlan::sources`]).
    pub source: String,
    /// The weight before any schedule applies (and always, without one).
    pub weight: f64,
    /// `(step, weight)` knots, steps strictly increasing: the weight is interpolated
    /// linearly between knots and held constant outside them. Empty: constant `weight`.
    pub schedule: Vec<(u64, f64)>,
}

impl MixtureEntry {
    /// This source's (unnormalised) weight at `step`.
    pub fn weight_at(&self, step: u64) -> f64 {
        let knots = &self.schedule;
        match (knots.first(), knots.last()) {
            (Some(&(s0, w0)), Some(&(sn, wn))) => {
                if step <= s0 {
                    return w0;
                }
                if step >= sn {
                    return wn;
                }
                for pair in knots.windows(2) {
                    let ((a, wa), (b, wb)) = (pair[0], pair[1]);
                    if step >= a && step <= b {
                        let t = (step - a) as f64 / (b - a).max(1) as f64;
                        return wa + (wb - wa) * t;
                    }
                }
                wn
            }
            _ => self.weight,
        }
    }
}

/// Checkpoint cadence and retention for a job.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckpointPlan {
    /// The directory checkpoints are committed under (absolute).
    pub dir: PathBuf,
    /// Rank 0 commits a checkpoint every this many steps (and at each stage's end).
    pub every_steps: u64,
    /// Keep the last K checkpoints.
    pub keep_last: u32,
    /// Also keep the best N by `best_metric`.
    pub keep_best: u32,
    /// The metric "best" ranks by (lower is better), e.g. `loss`.
    pub best_metric: String,
}

/// The model a job trains: a named config (`tiny`, `small`, `base`) and overrides of its
/// fields by name.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelPlan {
    /// The named config.
    pub config: String,
    /// Field overrides (`d_model = 96`, ...), applied by the model crate's config.
    pub overrides: BTreeMap<String, serde_json::Value>,
    /// Fine-tuning: a checkpoint directory (absolute) whose weights (its moving average where
    /// it has one: what its policy export carries), normalisation statistics and tokenizers
    /// the job's first stage starts from, instead of a fresh initialisation and statistics of
    /// the job's own data. The model must have the checkpoint's shapes.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init_from: Option<PathBuf>,
    /// With `init_from`: leave the checkpoint's keyframes' read-out out, so the worker fits it
    /// again before the first step (its labels changed; the rest of the model did not).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub refit_keyframes: bool,
}

/// Everything one stage needs, identical for every rank of the group.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StagePlan {
    /// The stage, 1–3.
    pub stage: u8,
    /// The model.
    pub model: ModelPlan,
    /// The job's seed: the sampler's global batch is fixed by (seed, stage, step).
    pub seed: u64,
    /// Every source the job knows.
    pub sources: Vec<SourcePlan>,
    /// This stage's mixture.
    pub mixture: Vec<MixtureEntry>,
    /// The stage's steps.
    pub steps: u64,
    /// Samples per global batch (summed over ranks).
    pub global_batch: u32,
    /// Fixed micro-batches per global batch (a power of two ≥ the largest world size);
    /// rank r of W takes micro-batches `[r·M/W, (r+1)·M/W)`.
    pub micro_batches: u32,
    /// The learning-rate schedule.
    pub lr: LrSchedule,
    /// AdamW weight decay.
    pub weight_decay: f64,
    /// Global gradient-norm clip (0 = none).
    pub clip_grad_norm: f64,
    /// Decay of the moving average of the weights that checkpoints carry and policies are
    /// exported with (0 = none; `joyra_model::ema`).
    #[serde(default)]
    pub ema_decay: f64,
    /// The weight α of the NLL term in stage 2 (ignored by other losses).
    pub alpha: f64,
    /// Oversampling of each episode's first ticks (none: every frame as often as any other).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub early_frames: Option<EarlyFrames>,
    /// The loss.
    pub loss: LossKind,
    /// Checkpoint cadence and retention.
    pub checkpoint: CheckpointPlan,
}

/// A stage's oversampling of the first ticks of every episode: a fixed, seeded `fraction` of
/// the sample indices are read at frame `t mod ticks` in place of their own frame `t`
/// (`joyra_sampler::loader::SampleReader::with_early_frames`). At an episode's first ticks the
/// hand has not moved yet, so only the cameras say where the task's object is: these are the
/// frames that teach a policy to look, and uniform sampling gives them about `ticks / frames`
/// of the batch (a twentieth for 10 of ~200 ticks).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EarlyFrames {
    /// The window: frames `0..ticks` of each episode (≥ 1).
    pub ticks: u32,
    /// The share of samples moved into the window, in [0, 1].
    pub fraction: f64,
}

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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_and_liveliness_roundtrip() {
        let k = Keys::new("joyra/t1/");
        assert_eq!(k.worker_liveliness("h-1"), "joyra/t1/live/worker/h-1");
        assert_eq!(
            k.worker_from_liveliness("joyra/t1/live/worker/h-1"),
            Some("h-1".to_string())
        );
        assert_eq!(k.worker_from_liveliness("joyra/t2/live/worker/h-1"), None);
        assert_eq!(k.worker_from_liveliness("joyra/t1/live/worker/a/b"), None);
        assert_eq!(
            k.collective(&JobId("j-1".into()), 3),
            "joyra/t1/collective/j-1/3"
        );
    }

    #[test]
    fn garbage_is_an_error_not_a_panic() {
        let r: Result<WorkerCommand, _> = decode(b"{\"cmd\":\"fly\"}");
        assert!(matches!(r, Err(WireError::Decode { len: 13, .. })));
        let r: Result<ClientRequest, _> = decode(&[0xff, 0x00]);
        assert!(r.is_err());
    }

    #[test]
    fn lr_schedule_warms_up_and_decays_to_floor() {
        let lr = LrSchedule {
            peak: 1e-3,
            warmup_steps: 10,
            floor: 1e-4,
        };
        assert!((lr.at(0, 100) - 1e-4).abs() < 1e-12);
        assert!((lr.at(9, 100) - 1e-3).abs() < 1e-12);
        assert!((lr.at(10, 100) - 1e-3).abs() < 1e-12);
        assert!((lr.at(100, 100) - 1e-4).abs() < 1e-12);
        assert!(lr.at(50, 100) < 1e-3 && lr.at(50, 100) > 1e-4);
    }

    #[test]
    fn mixture_schedule_interpolates_and_holds() {
        let e = MixtureEntry {
            source: "web_vqa".into(),
            weight: 0.0,
            schedule: vec![(10, 0.0), (20, 0.5)],
        };
        assert_eq!(e.weight_at(0), 0.0);
        assert!((e.weight_at(15) - 0.25).abs() < 1e-12);
        assert_eq!(e.weight_at(99), 0.5);
        let c = MixtureEntry {
            schedule: vec![],
            weight: 0.7,
            ..e
        };
        assert_eq!(c.weight_at(5), 0.7);
    }

    #[test]
    fn zenoh_settings_render_explicit_endpoints_without_scouting() {
        let s = ZenohSettings {
            listen: vec!["tcp/127.0.0.1:7447".into()],
            ..Default::default()
        };
        let j = s.to_json5();
        assert!(j.contains("mode: \"peer\""));
        assert!(j.contains("multicast: { enabled: false }"));
        assert!(j.contains("[\"tcp/127.0.0.1:7447\"]"));
        assert!(
            j.contains("gossip: { enabled: true }"),
            "a listening peer gossips"
        );
        let out_only = ZenohSettings {
            connect: vec!["tcp/127.0.0.1:7447".into()],
            ..Default::default()
        };
        assert!(out_only.to_json5().contains("gossip: { enabled: false }"));
        let client = ZenohSettings {
            mode: ZenohMode::Client,
            listen: vec!["tcp/127.0.0.1:7448".into()],
            ..Default::default()
        };
        assert!(!client.gossips());
    }
}
