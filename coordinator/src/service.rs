//! The coordinator service (`joyra coordinator`): answers clients on [`Keys::api`] (submit,
//! status, cancel, logs), follows worker membership, forms a group for each job (ranks
//! host-major), runs its stages 1→2→3 in order — each stage starting from the previous
//! stage's final checkpoint — and, when a worker is lost, a collective fails or a group stops
//! reporting, stops the group and re-forms it (the remaining workers, or a replacement when
//! one joins) from the last checkpoint. Every transition is committed to the [`Journal`]
//! before it is acted on, so a restarted coordinator carries each job on from where it was.
//!
//! The service is one loop ([`Service::tick`]) over zenoh channels; it must not train or
//! touch parameters, and it never waits on a worker longer than the control timeout.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use joyra_wire::{
    decode, encode, ClientRequest, ClientResponse, EventKind, JobId, JobState, Keys, Peer,
    RunStage, WorkerCommand, WorkerEvent, WorkerId, WorkerReply,
};
use zenoh::handlers::FifoChannelHandler;
use zenoh::liveliness::LivelinessToken;
use zenoh::pubsub::Subscriber;
use zenoh::query::{Query, Queryable};
use zenoh::sample::Sample;
use zenoh::{Session, Wait};

use crate::client::{SubmitReceipt, SubmitTicket};
use crate::journal::{unix_ms, CheckpointRef, JobRecord, Journal, JournalError, Submission};
use crate::membership::{command, Change, Membership, MembershipError};
use crate::metrics::{self, MetricsRecord};
use crate::spec::Job;

mod group;
mod job_end;
mod queue;
mod straggler;

/// An error that stops the service; names what failed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ServiceError {
    /// The journal failed: the service stops rather than act on unrecorded transitions.
    #[error(transparent)]
    Journal(#[from] JournalError),
    /// Membership could not be followed.
    #[error(transparent)]
    Membership(#[from] MembershipError),
    /// zenoh refused a declaration.
    #[error("zenoh on {key}: {message}")]
    Zenoh {
        /// The key expression.
        key: String,
        /// What zenoh said.
        message: String,
    },
}

/// How the service behaves.
#[derive(Debug, Clone)]
pub struct ServiceConfig {
    /// The key namespace.
    pub keys: Keys,
    /// Where the journal lives (`<state_dir>/journal.redb`).
    pub state_dir: PathBuf,
    /// How long to wait for a worker's answer to a control command.
    pub control_timeout: Duration,
    /// After a loss, how long to wait for a replacement before re-forming with fewer
    /// workers (if the job's `min_count` allows).
    pub replacement_grace: Duration,
    /// After a restart, how long to let membership settle before judging restored groups.
    pub settle: Duration,
    /// Where a submitted job's paths must stay (`None`: anywhere, for local mode).
    pub storage_root: Option<crate::storage::StorageRoot>,
    /// Who may cancel and read which jobs.
    pub access: crate::security::Access,
    /// Run a succeeded job's `[evaluation]` and `[promotion]` on the coordinator with these
    /// options (`None`: not here; local mode runs them after the service).
    pub job_end: Option<crate::job_end::JobEndOptions>,
}

impl ServiceConfig {
    /// Defaults under `state_dir`: 2 s control timeout, 3 s replacement grace, 1.5 s settle.
    pub fn new(keys: Keys, state_dir: PathBuf) -> Self {
        ServiceConfig {
            keys,
            state_dir,
            control_timeout: Duration::from_secs(2),
            replacement_grace: Duration::from_secs(3),
            settle: Duration::from_millis(1500),
            storage_root: None,
            access: Default::default(),
            job_end: None,
        }
    }
}

/// The in-memory side of one job.
struct Live {
    rec: JobRecord,
    /// The last sign of progress from the group (a started/step/checkpoint event).
    last_progress: Instant,
    /// Since when it waits for workers.
    waiting_since: Instant,
    /// After a restart: the group must be checked once membership has settled.
    verify_at: Option<Instant>,
    /// The running group's busy times per rank, for the straggler report.
    busy: straggler::BusyTimes,
}

/// The coordinator service.
pub struct Service {
    session: Session,
    cfg: ServiceConfig,
    journal: Journal,
    members: Membership,
    api: Queryable<FifoChannelHandler<Query>>,
    events: Subscriber<FifoChannelHandler<Sample>>,
    _token: LivelinessToken,
    jobs: BTreeMap<JobId, Live>,
    /// Workers running (or stopping) a group: worker → (job, generation).
    busy: BTreeMap<WorkerId, (JobId, u64)>,
    /// Workers that failed a command recently, skipped until the instant.
    suspect: BTreeMap<WorkerId, Instant>,
    last_busy_check: Instant,
    /// Evaluations of finished jobs under way ([`job_end`]).
    job_ends: Vec<job_end::Running>,
}

/// The SHA-256 (hex) of a submission: the spec text, a NUL, and the base directory its
/// relative paths resolve against (the same text elsewhere is another job).
pub fn spec_digest(spec_toml: &str, base_dir: &Path) -> String {
    use sha2::{Digest, Sha256};
    let mut h = Sha256::new();
    h.update(spec_toml.as_bytes());
    h.update([0u8]);
    h.update(base_dir.as_os_str().as_encoded_bytes());
    h.finalize().iter().map(|b| format!("{b:02x}")).collect()
}

/// The idempotency key of a submit that names none: `<job name>@sha256:<spec digest>`, so
/// re-running `joyra job submit` on the same file (a retry after a lost reply) finds the job the
/// first run created.
pub fn default_submission_key(job_name: &str, spec_digest: &str) -> String {
    format!("{job_name}@sha256:{spec_digest}")
}

/// The longest idempotency key accepted, in bytes.
pub const MAX_KEY_BYTES: usize = 256;

/// An idempotency key must be 1 to [`MAX_KEY_BYTES`] bytes without control characters.
fn check_key(key: &str) -> Result<(), String> {
    if key.is_empty() || key.len() > MAX_KEY_BYTES || key.chars().any(char::is_control) {
        return Err(format!(
            "idempotency key {key:?}: must be 1 to {MAX_KEY_BYTES} bytes without control characters"
        ));
    }
    Ok(())
}

/// The journal line of a re-forming job: why, and where its stage will start again
/// ([`JobRecord::resume_description`]).
fn reforming_line(rec: &JobRecord, reason: &str) -> String {
    format!(
        "re-forming after {reason}; stage {} {}",
        rec.stage,
        rec.resume_description()
    )
}

/// A job state as `joyra job status` prints it.
fn state_name(state: JobState) -> String {
    format!("{state:?}").to_lowercase()
}

fn zerr(key: &str) -> impl FnOnce(zenoh::Error) -> ServiceError + '_ {
    move |e| ServiceError::Zenoh {
        key: key.to_string(),
        message: e.to_string(),
    }
}

impl Service {
    /// Opens the journal, declares the API queryable, the events subscriber and the
    /// coordinator's liveliness token, and restores every unfinished job from the journal.
    pub fn new(session: Session, cfg: ServiceConfig) -> Result<Service, ServiceError> {
        let journal = Journal::open(&cfg.state_dir.join("journal.redb"))?;
        let keys = cfg.keys.clone();
        let members = Membership::new(&session, keys.clone())?;
        let api_key = keys.api_all();
        let api = session
            .declare_queryable(&api_key)
            .wait()
            .map_err(zerr(&api_key))?;
        let ev_key = keys.events();
        let events = session
            .declare_subscriber(&ev_key)
            .wait()
            .map_err(zerr(&ev_key))?;
        let live_key = keys.coordinator_liveliness();
        let token = session
            .liveliness()
            .declare_token(&live_key)
            .wait()
            .map_err(zerr(&live_key))?;
        let now = Instant::now();
        let mut jobs = BTreeMap::new();
        let mut busy = BTreeMap::new();
        for rec in journal.jobs()? {
            if rec.state.is_terminal() {
                continue;
            }
            tracing::info!(job = %rec.id, state = ?rec.state, stage = rec.stage, "restored from the journal");
            let verify_at = (rec.state == JobState::Running).then(|| now + cfg.settle);
            for p in &rec.group {
                busy.insert(p.worker.clone(), (rec.id.clone(), rec.generation));
            }
            jobs.insert(
                rec.id.clone(),
                Live {
                    rec,
                    last_progress: now,
                    waiting_since: now,
                    verify_at,
                    busy: Default::default(),
                },
            );
        }
        Ok(Service {
            session,
            cfg,
            journal,
            members,
            api,
            events,
            _token: token,
            jobs,
            busy,
            suspect: BTreeMap::new(),
            last_busy_check: now,
            job_ends: Vec::new(),
        })
    }

    /// Runs [`Service::tick`] until `stop` is set.
    pub fn run(&mut self, stop: &AtomicBool) -> Result<(), ServiceError> {
        while !stop.load(Ordering::Relaxed) {
            self.tick(Duration::from_millis(20))?;
        }
        Ok(())
    }

    /// One round: answer clients, follow membership, handle worker events, check deadlines,
    /// form groups. Waits up to `wait` for the first client request.
    pub fn tick(&mut self, wait: Duration) -> Result<(), ServiceError> {
        if let Ok(Some(q)) = self.api.recv_timeout(wait) {
            self.answer(q)?;
        }
        while let Ok(Some(q)) = self.api.try_recv() {
            self.answer(q)?;
        }
        for change in self.members.poll() {
            self.on_membership(change)?;
        }
        while let Ok(Some(sample)) = self.events.try_recv() {
            match decode::<WorkerEvent>(&sample.payload().to_bytes()) {
                Ok(ev) => self.on_event(ev)?,
                Err(e) => tracing::warn!(error = %e, "a worker event that does not decode"),
            }
        }
        self.check_deadlines()?;
        self.poll_job_ends()?;
        self.release_idle_workers();
        self.schedule()?;
        Ok(())
    }

    /// The status of every job the service knows (finished ones from the journal).
    pub fn statuses(&self) -> Result<Vec<joyra_wire::JobStatus>, ServiceError> {
        let mut all: Vec<_> = self.journal.jobs()?.iter().map(JobRecord::status).collect();
        for (id, message) in self.live_messages() {
            if let Some(s) = all.iter_mut().find(|s| &s.job == id) {
                s.message = message.to_string();
            }
        }
        Ok(all)
    }

    /// Validates and queues a job from spec text, idempotently under the default key
    /// ([`default_submission_key`]): the same path as a client's submit without a key.
    pub fn submit(&mut self, spec_toml: &str, base_dir: &Path) -> ClientResponse {
        self.submit_keyed(spec_toml, base_dir, None).0
    }

    /// Validates and queues a job from spec text under an idempotency key (`None`: the
    /// default, the job name and the spec's digest), and says whether it is new:
    /// - a key seen before, with the same spec, is answered with the job it created (in
    ///   whatever state it is now) and nothing starts; with another spec it is refused;
    /// - a new key for a job name that is still queued, running or re-forming is refused
    ///   (two runs of one job would share its run directory), naming the job and whether
    ///   the spec differs;
    /// - otherwise the job is created, and its record, first log line and key are journalled
    ///   in one transaction (so the key survives a coordinator restart).
    pub fn submit_keyed(
        &mut self,
        spec_toml: &str,
        base_dir: &Path,
        key: Option<&str>,
    ) -> (ClientResponse, Option<SubmitReceipt>) {
        self.submit_as(spec_toml, base_dir, key, None)
    }

    /// [`Service::submit_keyed`] on behalf of `submitter`, who is recorded with the job.
    pub fn submit_as(
        &mut self,
        spec_toml: &str,
        base_dir: &Path,
        key: Option<&str>,
        submitter: Option<&str>,
    ) -> (ClientResponse, Option<SubmitReceipt>) {
        let refuse = |message: String| (ClientResponse::Error { message }, None);
        let job =
            match crate::storage::validate(self.cfg.storage_root.as_ref(), spec_toml, base_dir) {
                Ok(job) => job,
                Err(e) => return refuse(e),
            };
        let digest = spec_digest(spec_toml, base_dir);
        let key = match key {
            Some(k) => k.to_string(),
            None => default_submission_key(&job.name, &digest),
        };
        if let Err(why) = check_key(&key) {
            return refuse(why);
        }
        match self.submit_checked(job, &key, &digest, submitter) {
            Ok(Ok((id, existing, state))) => {
                if existing {
                    tracing::info!(job = %id, key, "a repeated submit: answered with the existing job");
                } else {
                    tracing::info!(job = %id, key, "submitted");
                }
                let receipt = SubmitReceipt {
                    idempotency_key: key,
                    existing,
                    state,
                };
                (ClientResponse::Submitted { job: id }, Some(receipt))
            }
            Ok(Err(why)) => refuse(why),
            Err(e) => refuse(e.to_string()),
        }
    }

    /// The decisions of [`Service::submit_keyed`] for a validated job: `Ok(Ok((job,
    /// existing, state)))`, `Ok(Err(why))` when refused, `Err` when the journal fails.
    #[allow(clippy::type_complexity)]
    fn submit_checked(
        &mut self,
        job: Job,
        key: &str,
        digest: &str,
        submitter: Option<&str>,
    ) -> Result<Result<(JobId, bool, JobState), String>, JournalError> {
        if let Some(prior) = self.journal.submission(key)? {
            if prior.spec_sha256 != digest {
                return Ok(Err(format!(
                    "idempotency key {key:?} was used for job {} with another spec (sha256 {}); \
                     this spec has sha256 {digest}: submit it under another key",
                    prior.job, prior.spec_sha256
                )));
            }
            let state = match self.jobs.get(&prior.job) {
                Some(live) => Some(live.rec.state),
                None => self
                    .journal
                    .jobs()?
                    .into_iter()
                    .find(|r| r.id == prior.job)
                    .map(|r| r.state),
            };
            // The key and the record are committed together, so this is a damaged journal.
            let Some(state) = state else {
                return Ok(Err(format!(
                    "idempotency key {key:?} names job {}, which the journal {} has no record \
                     of",
                    prior.job,
                    self.journal.path().display()
                )));
            };
            self.journal.log(
                &prior.job,
                &format!(
                    "a repeated submit (idempotency key {key:?}) was answered with this job \
                     ({}); nothing new started",
                    state_name(state)
                ),
            )?;
            return Ok(Ok((prior.job, true, state)));
        }
        // `jobs` holds the unfinished jobs only.
        if let Some(active) = self.jobs.values().find(|l| l.rec.job.name == job.name) {
            let (id, state) = (&active.rec.id, state_name(active.rec.state));
            // The digests when both are known (exact), else the validated jobs.
            let prior_digest = match &active.rec.submission_key {
                Some(k) => self.journal.submission(k)?.map(|p| p.spec_sha256),
                None => None,
            };
            let same_spec = match prior_digest {
                Some(d) => d == digest,
                None => active.rec.job == job,
            };
            let why = if !same_spec {
                format!(
                    "a different spec under job name {:?}, which is already {state} as {id} \
                     (stage {}): refused; cancel {id} first, or give the new job another name",
                    job.name, active.rec.stage
                )
            } else {
                format!(
                    "job name {:?} is already {state} as {id}, submitted under idempotency key \
                     {:?}, not {key:?}: refused (two runs of one job would share {}); cancel \
                     {id} first, or give the new job another name",
                    job.name,
                    active.rec.submission_key.as_deref().unwrap_or("(none)"),
                    active.rec.job.run_dir.display()
                )
            };
            return Ok(Err(why));
        }
        let id = self.journal.next_job_id(&job.name)?;
        let mut rec = JobRecord::new(id.clone(), job);
        rec.submission_key = Some(key.to_string());
        rec.submitter = submitter.map(str::to_string);
        let submission = Submission {
            job: id.clone(),
            spec_sha256: digest.to_string(),
            unix_ms: unix_ms(),
        };
        let line = format!(
            "submitted by {}: {} stage(s), {} worker(s); idempotency key {key:?}",
            submitter.unwrap_or("(local)"),
            rec.job.stages.len(),
            rec.job.workers
        );
        self.journal.submit(&rec, key, &submission, &line)?;
        self.queue(rec);
        Ok(Ok((id, false, JobState::Queued)))
    }

    /// Starts following a just-journalled job.
    fn queue(&mut self, rec: JobRecord) {
        let now = Instant::now();
        self.jobs.insert(
            rec.id.clone(),
            Live {
                rec,
                last_progress: now,
                waiting_since: now,
                verify_at: None,
                busy: Default::default(),
            },
        );
    }

    /// Queues an already validated job, without an idempotency key (local mode: its caller
    /// looks for an unfinished run of the job itself).
    pub fn submit_job(&mut self, job: Job) -> ClientResponse {
        let result = (|| -> Result<JobId, JournalError> {
            let id = self.journal.next_job_id(&job.name)?;
            let rec = JobRecord::new(id.clone(), job);
            self.journal.record(
                &rec,
                &format!(
                    "submitted: {} stage(s), {} worker(s)",
                    rec.job.stages.len(),
                    rec.job.workers
                ),
            )?;
            self.queue(rec);
            Ok(id)
        })();
        match result {
            Ok(job) => {
                tracing::info!(%job, "submitted");
                ClientResponse::Submitted { job }
            }
            Err(e) => ClientResponse::Error {
                message: e.to_string(),
            },
        }
    }

    /// Why `caller` may not `what` (cancel, logs) `job`; `None` when it may or the job is
    /// unknown (the request then says so itself).
    fn refusal(
        &self,
        what: &str,
        job: &JobId,
        caller: &Option<String>,
    ) -> Result<Option<String>, ServiceError> {
        let Some(rec) = self.journal.jobs()?.into_iter().find(|r| &r.id == job) else {
            return Ok(None);
        };
        let verdict =
            self.cfg
                .access
                .may_manage(what, &job.0, caller.as_deref(), rec.submitter.as_deref());
        if let Err(why) = &verdict {
            tracing::warn!(job = %job, why, "refused");
        }
        Ok(verdict.err())
    }

    fn answer(&mut self, q: Query) -> Result<(), ServiceError> {
        let req = match q.payload().map(|p| p.to_bytes().into_owned()) {
            Some(b) => decode::<ClientRequest>(&b).map_err(|e| e.to_string()),
            None => Err("empty request".to_string()),
        };
        let mut attachment = None;
        let caller = self.cfg.keys.user_from_api(q.key_expr().as_str());
        let resp = match req {
            Err(message) => ClientResponse::Error { message },
            Ok(ClientRequest::Submit {
                spec_toml,
                base_dir,
            }) => {
                let ticket = q
                    .attachment()
                    .map(|a| decode::<SubmitTicket>(&a.to_bytes()))
                    .transpose();
                match ticket {
                    Err(e) => ClientResponse::Error {
                        message: format!("the submit's ticket (its attachment): {e}"),
                    },
                    Ok(ticket) => {
                        let key = ticket.as_ref().map(|t| t.idempotency_key.as_str());
                        let (resp, receipt) =
                            self.submit_as(&spec_toml, &base_dir, key, caller.as_deref());
                        attachment = receipt.and_then(|r| match encode(&r) {
                            Ok(b) => Some(b),
                            Err(e) => {
                                tracing::warn!(error = %e, "cannot encode a submit receipt");
                                None
                            }
                        });
                        resp
                    }
                }
            }
            Ok(ClientRequest::Status { job }) => {
                let all = self.statuses()?;
                match job {
                    None => ClientResponse::Status { jobs: all },
                    Some(id) => {
                        let jobs: Vec<_> = all.into_iter().filter(|s| s.job == id).collect();
                        if jobs.is_empty() {
                            ClientResponse::Error {
                                message: format!("no job {id}"),
                            }
                        } else {
                            ClientResponse::Status { jobs }
                        }
                    }
                }
            }
            Ok(ClientRequest::Cancel { job }) => match self.refusal("cancel", &job, &caller)? {
                Some(message) => ClientResponse::Error { message },
                None => self.cancel(&job)?,
            },
            Ok(ClientRequest::Logs { job, since }) => {
                if let Some(message) = self.refusal("logs", &job, &caller)? {
                    ClientResponse::Error { message }
                } else if self.journal.jobs()?.iter().any(|r| r.id == job) {
                    let (lines, next) = self.journal.logs(&job, since)?;
                    ClientResponse::Logs { lines, next }
                } else {
                    ClientResponse::Error {
                        message: format!("no job {job}"),
                    }
                }
            }
        };
        match encode(&resp) {
            Ok(b) => {
                if let Err(e) = q
                    .reply(q.key_expr().clone(), b)
                    .attachment(attachment)
                    .wait()
                {
                    tracing::warn!(error = %e, "cannot reply to a client");
                }
            }
            Err(e) => tracing::warn!(error = %e, "cannot encode a reply"),
        }
        Ok(())
    }

    fn cancel(&mut self, id: &JobId) -> Result<ClientResponse, ServiceError> {
        let Some(live) = self.jobs.get_mut(id) else {
            return Ok(
                match self.journal.jobs()?.into_iter().find(|r| &r.id == id) {
                    Some(r) => ClientResponse::Cancelled {
                        job: id.clone(),
                        state: r.state,
                    },
                    None => ClientResponse::Error {
                        message: format!("no job {id}"),
                    },
                },
            );
        };
        live.rec.state = JobState::Cancelled;
        live.rec.message = "cancelled by a client".into();
        let mut group = std::mem::take(&mut live.rec.group);
        let generation = live.rec.generation;
        self.journal.record(&live.rec, "cancelled")?;
        // Also the workers of an earlier generation still busy with the job (a re-forming
        // job's old group, whose stop may not have been acknowledged). A worker stops any
        // generation up to the one named.
        for (w, (job, _)) in &self.busy {
            if job == id && !group.iter().any(|p| &p.worker == w) {
                group.push(Peer {
                    rank: 0,
                    worker: w.clone(),
                    host: String::new(),
                });
            }
        }
        self.stop_group(id, generation, &group, "job cancelled");
        self.jobs.remove(id);
        Ok(ClientResponse::Cancelled {
            job: id.clone(),
            state: JobState::Cancelled,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::journal::CheckpointRef;

    fn tiny_record() -> JobRecord {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../examples/tiny_local.toml");
        let job = Job::load(&path).expect("the tiny example is valid");
        JobRecord::new(JobId("tiny-local-1".into()), job)
    }

    /// Regression: a re-forming job whose stage had no checkpoint of its own was logged as
    /// "will resume stage 2 from the start", though stage 2 restarts from stage 1's final
    /// checkpoint (only stage 1 starts from initialisation).
    #[test]
    fn the_reforming_line_says_where_the_stage_starts_again() {
        let mut rec = tiny_record();
        assert_eq!(
            reforming_line(&rec, "worker w0 lost"),
            "re-forming after worker w0 lost; stage 1 starts at step 0 from a fresh \
             initialisation (seed 7; stage 1 has no checkpoint yet, unless the workers wrote \
             one unreported)"
        );
        rec.stage = 2;
        rec.stage_start = Some("/run/checkpoints/tiny-local-1/stage1/s1-final".into());
        let line = reforming_line(&rec, "worker w0 lost");
        assert_eq!(
            line,
            "re-forming after worker w0 lost; stage 2 starts at step 0 from stage 1's final \
             checkpoint /run/checkpoints/tiny-local-1/stage1/s1-final (stage 2 has no \
             checkpoint yet, unless the workers wrote one unreported)"
        );
        assert!(!line.contains("from the start"), "{line}");
        rec.last_checkpoint = Some(CheckpointRef {
            stage: 2,
            step: 4,
            path: "/run/checkpoints/tiny-local-1/stage2/s2-000004".into(),
        });
        assert_eq!(
            reforming_line(&rec, "no progress for 9000 ms"),
            "re-forming after no progress for 9000 ms; stage 2 resumes at step 4 from its \
             checkpoint /run/checkpoints/tiny-local-1/stage2/s2-000004 (or from a newer \
             verified stage-2 checkpoint the workers wrote unreported)"
        );
    }

    #[test]
    fn the_default_key_follows_the_name_the_text_and_the_directory() {
        let a = spec_digest("name = \"x\"", Path::new("/a"));
        assert_eq!(a.len(), 64);
        assert_eq!(a, spec_digest("name = \"x\"", Path::new("/a")));
        assert_ne!(a, spec_digest("name = \"x\" ", Path::new("/a")));
        assert_ne!(a, spec_digest("name = \"x\"", Path::new("/b")));
        assert_eq!(default_submission_key("x", &a), format!("x@sha256:{a}"));
        assert!(check_key(&default_submission_key("x", &a)).is_ok());
        assert!(check_key("").is_err());
        assert!(check_key("a\nb").is_err());
        assert!(check_key(&"k".repeat(MAX_KEY_BYTES + 1)).is_err());
    }

    /// A service on a zenoh session of its own (no endpoints, no scouting) over `state_dir`.
    fn service(state_dir: &Path, n: u32) -> Service {
        let settings = joyra_wire::ZenohSettings {
            mode: joyra_wire::ZenohMode::Peer,
            listen: Vec::new(),
            connect: Vec::new(),
            multicast_scouting: false,
            lease_ms: 2000,
            config_file: None,
        };
        let session = crate::client::open_session(&settings).expect("a local zenoh session");
        let keys = Keys::new(format!("joyra/unit-{}-{n}", std::process::id()));
        Service::new(session, ServiceConfig::new(keys, state_dir.to_path_buf()))
            .expect("the service opens its journal")
    }

    fn submitted(r: (ClientResponse, Option<SubmitReceipt>)) -> (String, SubmitReceipt) {
        match r {
            (ClientResponse::Submitted { job }, Some(receipt)) => (job.0, receipt),
            other => panic!("not submitted: {other:?}"),
        }
    }

    fn refused(r: (ClientResponse, Option<SubmitReceipt>)) -> String {
        match r {
            (ClientResponse::Error { message }, None) => message,
            other => panic!("not refused: {other:?}"),
        }
    }

    #[test]
    fn a_repeated_submit_gets_the_first_job_also_after_a_restart() {
        let tmp = tempfile::tempdir().expect("tempdir");
        let base = Path::new(env!("CARGO_MANIFEST_DIR")).join("../examples");
        let text = std::fs::read_to_string(base.join("tiny_local.toml")).expect("the example");
        let other_text = text.replacen("steps = 8", "steps = 9", 1);
        assert_ne!(text, other_text);
        {
            let mut s = service(tmp.path(), 0);
            let (id, r) = submitted(s.submit_keyed(&text, &base, None));
            assert_eq!(id, "tiny-local-1");
            assert!(!r.existing);
            assert_eq!(r.state, JobState::Queued);
            // The retry after a lost reply.
            let (again, r) = submitted(s.submit_keyed(&text, &base, None));
            assert_eq!(again, id);
            assert!(r.existing, "{r:?}");
            assert_eq!(s.statuses().expect("statuses").len(), 1);
            // Another spec under the running name, under its own (default) key.
            let why = refused(s.submit_keyed(&other_text, &base, None));
            assert!(
                why.contains("a different spec under job name \"tiny-local\"")
                    && why.contains("already queued as tiny-local-1"),
                "{why}"
            );
            // The same spec under another key while the first run is unfinished.
            let why = refused(s.submit_keyed(&text, &base, Some("again")));
            assert!(
                why.contains("already queued as tiny-local-1") && why.contains("\"again\""),
                "{why}"
            );
            // A key re-used with another spec.
            let why = refused(s.submit_keyed(&other_text, &base, Some(&r.idempotency_key)));
            assert!(
                why.contains("was used for job tiny-local-1 with another spec"),
                "{why}"
            );
        }
        // A restarted coordinator remembers the key.
        let mut s = service(tmp.path(), 1);
        let (id, r) = submitted(s.submit_keyed(&text, &base, None));
        assert_eq!((id.as_str(), r.existing), ("tiny-local-1", true));
        let job = JobId(id.clone());
        assert!(matches!(
            s.cancel(&job).expect("cancel"),
            ClientResponse::Cancelled { .. }
        ));
        // The name is free again: a new key makes a new job, the old key the old one.
        let (second, r) = submitted(s.submit_keyed(&text, &base, Some("again")));
        assert_eq!((second.as_str(), r.existing), ("tiny-local-2", false));
        let (first, r) = submitted(s.submit_keyed(&text, &base, None));
        assert_eq!(first, "tiny-local-1");
        assert_eq!((r.existing, r.state), (true, JobState::Cancelled));
        assert_eq!(s.statuses().expect("statuses").len(), 2);
        let (lines, _) = s.journal.logs(&job, 0).expect("logs");
        let repeats = lines
            .iter()
            .filter(|l| l.text.starts_with("a repeated submit"))
            .count();
        assert_eq!(repeats, 3, "{lines:?}");
    }
}
