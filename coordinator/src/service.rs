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

use crate::journal::{unix_ms, CheckpointRef, JobRecord, Journal, JournalError};
use crate::membership::{command, Change, Membership, MembershipError};
use crate::metrics::{self, MetricsRecord};
use crate::spec::Job;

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
        let api_key = keys.api();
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
        self.release_idle_workers();
        self.schedule()?;
        Ok(())
    }

    /// The status of every job the service knows (finished ones from the journal).
    pub fn statuses(&self) -> Result<Vec<joyra_wire::JobStatus>, ServiceError> {
        Ok(self.journal.jobs()?.iter().map(JobRecord::status).collect())
    }

    /// Validates and queues a job from spec text (the same path as a client's submit).
    pub fn submit(&mut self, spec_toml: &str, base_dir: &Path) -> ClientResponse {
        match Job::from_toml(spec_toml, Path::new("<submitted>"), base_dir) {
            Ok(job) => self.submit_job(job),
            Err(e) => ClientResponse::Error {
                message: e.to_string(),
            },
        }
    }

    /// Queues an already validated job.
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
            let now = Instant::now();
            self.jobs.insert(
                id.clone(),
                Live {
                    rec,
                    last_progress: now,
                    waiting_since: now,
                    verify_at: None,
                },
            );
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

    fn answer(&mut self, q: Query) -> Result<(), ServiceError> {
        let req = match q.payload().map(|p| p.to_bytes().into_owned()) {
            Some(b) => decode::<ClientRequest>(&b).map_err(|e| e.to_string()),
            None => Err("empty request".to_string()),
        };
        let resp = match req {
            Err(message) => ClientResponse::Error { message },
            Ok(ClientRequest::Submit {
                spec_toml,
                base_dir,
            }) => self.submit(&spec_toml, &base_dir),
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
            Ok(ClientRequest::Cancel { job }) => self.cancel(&job)?,
            Ok(ClientRequest::Logs { job, since }) => {
                if self.journal.jobs()?.iter().any(|r| r.id == job) {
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
                if let Err(e) = q.reply(q.key_expr().clone(), b).wait() {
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
        let group = std::mem::take(&mut live.rec.group);
        let generation = live.rec.generation;
        self.journal.record(&live.rec, "cancelled")?;
        self.stop_group(id, generation, &group, "job cancelled");
        self.jobs.remove(id);
        Ok(ClientResponse::Cancelled {
            job: id.clone(),
            state: JobState::Cancelled,
        })
    }

    fn stop_group(&mut self, job: &JobId, generation: u64, group: &[Peer], reason: &str) {
        for p in group {
            if !self.members.is_alive(&p.worker) {
                self.busy.remove(&p.worker);
                continue;
            }
            let cmd = WorkerCommand::Stop {
                job: job.clone(),
                generation,
                reason: reason.to_string(),
            };
            if let Err(e) = command(
                &self.session,
                &self.cfg.keys,
                &p.worker,
                &cmd,
                self.cfg.control_timeout,
            ) {
                tracing::warn!(worker = %p.worker, error = %e, "stop not acknowledged");
            }
        }
    }

    fn on_membership(&mut self, change: Change) -> Result<(), ServiceError> {
        match change {
            Change::Joined(w) => {
                match self
                    .members
                    .describe(&self.session, &w, self.cfg.control_timeout)
                {
                    Ok(info) => {
                        tracing::info!(worker = %w, host = %info.host, "worker joined");
                        match info.busy {
                            Some(b) => {
                                self.busy.insert(w, b);
                            }
                            None => {
                                self.busy.remove(&w);
                            }
                        }
                    }
                    Err(e) => {
                        tracing::warn!(worker = %w, error = %e, "a joining worker did not describe itself");
                        self.suspect
                            .insert(w, Instant::now() + Duration::from_secs(1));
                    }
                }
            }
            Change::Lost(w) => {
                tracing::warn!(worker = %w, "worker lost");
                self.busy.remove(&w);
                let hit: Vec<JobId> = self
                    .jobs
                    .iter()
                    .filter(|(_, l)| {
                        l.rec.state == JobState::Running
                            && l.rec.group.iter().any(|p| p.worker == w)
                    })
                    .map(|(id, _)| id.clone())
                    .collect();
                for id in hit {
                    self.reform(&id, &format!("worker {w} lost"))?;
                }
            }
        }
        Ok(())
    }

    fn on_event(&mut self, ev: WorkerEvent) -> Result<(), ServiceError> {
        // Whatever its generation, a run's end frees its worker.
        if matches!(
            ev.kind,
            EventKind::StageDone { .. } | EventKind::Failed { .. } | EventKind::Stopped { .. }
        ) && self.busy.get(&ev.worker) == Some(&(ev.job.clone(), ev.generation))
        {
            self.busy.remove(&ev.worker);
        }
        let Some(live) = self.jobs.get_mut(&ev.job) else {
            return Ok(());
        };
        if ev.generation != live.rec.generation || live.rec.state != JobState::Running {
            tracing::debug!(job = %ev.job, generation = ev.generation, "stale event ignored");
            return Ok(());
        }
        match ev.kind {
            EventKind::Started { stage, start_step } => {
                live.last_progress = Instant::now();
                live.rec.step = start_step;
                if ev.rank == 0 {
                    self.journal.log(
                        &ev.job,
                        &format!(
                            "stage {stage} running at step {start_step} (generation {})",
                            ev.generation
                        ),
                    )?;
                }
            }
            EventKind::Step(m) => {
                live.last_progress = Instant::now();
                live.rec.step = m.step + 1;
                let record = MetricsRecord {
                    unix_ms: unix_ms(),
                    generation: ev.generation,
                    metrics: m,
                };
                if let Err(e) = metrics::append(&live.rec.job.run_dir, &record) {
                    tracing::warn!(error = %e, "cannot write metrics");
                }
            }
            EventKind::Checkpoint { stage, step, path } => {
                live.last_progress = Instant::now();
                live.rec.last_checkpoint = Some(CheckpointRef {
                    stage,
                    step,
                    path: path.clone(),
                });
                live.rec.step = step;
                self.journal.record(
                    &live.rec,
                    &format!(
                        "checkpoint: stage {stage} step {step} at {}",
                        path.display()
                    ),
                )?;
            }
            EventKind::StageDone { stage, checkpoint } if ev.rank == 0 => {
                self.stage_done(&ev.job, stage, checkpoint)?;
            }
            EventKind::StageDone { .. } => {}
            EventKind::Failed {
                stage,
                error,
                retryable,
            } => {
                let reason = format!(
                    "rank {} ({}) failed in stage {stage}: {error}",
                    ev.rank, ev.worker
                );
                if retryable {
                    self.reform(&ev.job, &reason)?;
                } else {
                    self.fail(&ev.job, &reason)?;
                }
            }
            EventKind::Stopped { .. } => {
                // A stop the coordinator did not ask of this generation: treat as a failure.
                self.reform(&ev.job, &format!("worker {} stopped unasked", ev.worker))?;
            }
            EventKind::Log { text } => {
                self.journal
                    .log(&ev.job, &format!("[{} rank {}] {text}", ev.worker, ev.rank))?;
            }
        }
        Ok(())
    }

    fn stage_done(
        &mut self,
        id: &JobId,
        stage: u8,
        checkpoint: PathBuf,
    ) -> Result<(), ServiceError> {
        let Some(live) = self.jobs.get_mut(id) else {
            return Ok(());
        };
        if stage != live.rec.stage {
            return Ok(());
        }
        let run_dir = live.rec.job.run_dir.clone();
        match metrics::plot_stage(&run_dir, stage) {
            Ok(paths) => tracing::info!(?paths, "stage {stage} plots"),
            Err(e) => tracing::warn!(error = %e, "cannot plot stage {stage}"),
        }
        live.rec.stage_finals.push(checkpoint.clone());
        // The stage's final checkpoint supersedes its step checkpoints.
        live.rec.last_checkpoint = None;
        live.rec.step = live.rec.job.stages[usize::from(stage - 1)].steps;
        let done_group = std::mem::take(&mut live.rec.group);
        if usize::from(stage) >= live.rec.job.stages.len() {
            live.rec.state = JobState::Succeeded;
            live.rec.message = format!("done; final checkpoint {}", checkpoint.display());
            self.journal.record(
                &live.rec,
                &format!(
                    "stage {stage} done: {}; job succeeded",
                    checkpoint.display()
                ),
            )?;
            tracing::info!(job = %id, "succeeded");
            self.jobs.remove(id);
        } else {
            live.rec.stage = stage + 1;
            live.rec.step = 0;
            live.rec.stage_start = Some(checkpoint.clone());
            live.rec.last_checkpoint = None;
            live.rec.state = JobState::Queued;
            live.rec.message = format!("stage {} waiting for workers", stage + 1);
            live.waiting_since = Instant::now();
            self.journal.record(
                &live.rec,
                &format!(
                    "stage {stage} done: {}; stage {} starts from it",
                    checkpoint.display(),
                    stage + 1
                ),
            )?;
        }
        // The other ranks end too; their StageDone frees them. Rank 0 is free already.
        let _ = done_group;
        Ok(())
    }

    fn fail(&mut self, id: &JobId, reason: &str) -> Result<(), ServiceError> {
        let Some(live) = self.jobs.get_mut(id) else {
            return Ok(());
        };
        live.rec.state = JobState::Failed;
        live.rec.message = reason.to_string();
        let group = std::mem::take(&mut live.rec.group);
        let generation = live.rec.generation;
        self.journal
            .record(&live.rec, &format!("failed: {reason}"))?;
        tracing::error!(job = %id, reason, "job failed");
        self.stop_group(id, generation, &group, reason);
        self.jobs.remove(id);
        Ok(())
    }

    /// Stops the job's group and sends it back to waiting for workers, resuming from the
    /// last checkpoint — or fails it, past `max_restarts`.
    fn reform(&mut self, id: &JobId, reason: &str) -> Result<(), ServiceError> {
        let Some(live) = self.jobs.get_mut(id) else {
            return Ok(());
        };
        if live.rec.state != JobState::Running {
            return Ok(());
        }
        if live.rec.restarts >= live.rec.job.max_restarts {
            let why = format!("{reason}; {} restarts used", live.rec.restarts);
            return self.fail(id, &why);
        }
        live.rec.restarts += 1;
        live.rec.state = JobState::Reforming;
        live.rec.message = format!("re-forming: {reason}");
        live.waiting_since = Instant::now();
        let group = std::mem::take(&mut live.rec.group);
        let generation = live.rec.generation;
        let from = live.rec.resume_point();
        self.journal.record(
            &live.rec,
            &format!(
                "re-forming after {reason}; will resume stage {} from {}",
                live.rec.stage,
                from.as_deref()
                    .map(|p| p.display().to_string())
                    .unwrap_or_else(|| "the start".into())
            ),
        )?;
        tracing::warn!(job = %id, reason, "re-forming");
        self.stop_group(id, generation, &group, reason);
        Ok(())
    }

    fn check_deadlines(&mut self) -> Result<(), ServiceError> {
        let now = Instant::now();
        let mut to_reform = Vec::new();
        for (id, live) in self.jobs.iter_mut() {
            if live.rec.state != JobState::Running {
                continue;
            }
            if let Some(at) = live.verify_at {
                if now >= at {
                    live.verify_at = None;
                    for p in &live.rec.group {
                        let ok = self.members.is_alive(&p.worker)
                            && self
                                .members
                                .info(&p.worker)
                                .map(|i| i.busy == Some((id.clone(), live.rec.generation)))
                                .unwrap_or(false);
                        if !ok {
                            to_reform.push((
                                id.clone(),
                                format!(
                                    "after a coordinator restart, {} no longer runs the group",
                                    p.worker
                                ),
                            ));
                            break;
                        }
                    }
                }
                continue;
            }
            let quiet = now.duration_since(live.last_progress);
            if quiet > Duration::from_millis(live.rec.job.step_timeout_ms) {
                to_reform.push((
                    id.clone(),
                    format!("no progress for {} ms", quiet.as_millis()),
                ));
            }
        }
        for (id, why) in to_reform {
            self.reform(&id, &why)?;
        }
        Ok(())
    }

    /// Asks busy workers that belong to no running group whether they have stopped (their
    /// own report may have been lost), once a second.
    fn release_idle_workers(&mut self) {
        if self.last_busy_check.elapsed() < Duration::from_secs(1) {
            return;
        }
        self.last_busy_check = Instant::now();
        let in_groups: Vec<WorkerId> = self
            .jobs
            .values()
            .filter(|l| l.rec.state == JobState::Running)
            .flat_map(|l| l.rec.group.iter().map(|p| p.worker.clone()))
            .collect();
        let draining: Vec<WorkerId> = self
            .busy
            .keys()
            .filter(|w| !in_groups.contains(w))
            .cloned()
            .collect();
        for w in draining {
            if !self.members.is_alive(&w) {
                self.busy.remove(&w);
                continue;
            }
            if let Ok(info) = self
                .members
                .describe(&self.session, &w, self.cfg.control_timeout)
            {
                if info.busy.is_none() {
                    self.busy.remove(&w);
                }
            }
        }
        // Also refresh what running-group members say, for the restart check.
        let now = Instant::now();
        self.suspect.retain(|_, until| *until > now);
    }

    fn idle_workers(&self, hosts: &[String]) -> Vec<Peer> {
        let in_groups: Vec<&WorkerId> = self
            .jobs
            .values()
            .filter(|l| l.rec.state == JobState::Running)
            .flat_map(|l| l.rec.group.iter().map(|p| &p.worker))
            .collect();
        let mut out: Vec<Peer> = self
            .members
            .alive()
            .filter(|w| {
                !self.busy.contains_key(*w)
                    && !self.suspect.contains_key(*w)
                    && !in_groups.contains(w)
                    && self.members.usable(w, hosts)
            })
            .filter_map(|w| {
                self.members.info(w).map(|i| Peer {
                    rank: 0,
                    worker: w.clone(),
                    host: i.host.clone(),
                })
            })
            .collect();
        // Host-major order: same-host ranks are neighbours (iceoryx2 levels first).
        out.sort_by(|a, b| (&a.host, &a.worker).cmp(&(&b.host, &b.worker)));
        out
    }

    fn schedule(&mut self) -> Result<(), ServiceError> {
        let waiting: Vec<JobId> = self
            .jobs
            .iter()
            .filter(|(_, l)| matches!(l.rec.state, JobState::Queued | JobState::Reforming))
            .map(|(id, _)| id.clone())
            .collect();
        for id in waiting {
            let (want, min, hosts, grace_over, micro) = {
                let l = &self.jobs[&id];
                let stage = &l.rec.job.stages[usize::from(l.rec.stage - 1)];
                (
                    l.rec.job.workers as usize,
                    l.rec.job.min_workers as usize,
                    l.rec.job.hosts.clone(),
                    l.waiting_since.elapsed() >= self.cfg.replacement_grace,
                    stage.micro_batches as usize,
                )
            };
            let idle = self.idle_workers(&hosts);
            let mut n = idle.len().min(want);
            if n < want && !grace_over {
                continue;
            }
            // A world size must divide the fixed micro-batches (bit-identical results).
            while n > min && micro % n != 0 {
                n -= 1;
            }
            if n < min || n == 0 {
                continue;
            }
            let mut peers: Vec<Peer> = idle.into_iter().take(n).collect();
            for (r, p) in peers.iter_mut().enumerate() {
                p.rank = r as u32;
            }
            self.form(&id, peers)?;
        }
        Ok(())
    }

    fn form(&mut self, id: &JobId, peers: Vec<Peer>) -> Result<(), ServiceError> {
        let Some(live) = self.jobs.get_mut(id) else {
            return Ok(());
        };
        let generation = live.rec.generation + 1;
        let stage_ix = usize::from(live.rec.stage - 1);
        let plan = live.rec.job.stages[stage_ix].clone();
        let resume_from = live.rec.resume_point();
        // Journal first: a coordinator that dies between this and the orders finds a group
        // that does not run, and re-forms it.
        live.rec.generation = generation;
        live.rec.group = peers.clone();
        live.rec.state = JobState::Running;
        live.rec.message = format!("stage {} running", live.rec.stage);
        live.last_progress = Instant::now();
        live.verify_at = None;
        let names: Vec<&str> = peers.iter().map(|p| p.worker.as_str()).collect();
        self.journal.record(
            &live.rec,
            &format!(
                "stage {} generation {generation}: ranks {names:?} from {}",
                live.rec.stage,
                resume_from
                    .as_deref()
                    .map(|p| p.display().to_string())
                    .unwrap_or_else(|| "the start".into())
            ),
        )?;
        let run_dir = live.rec.job.run_dir.clone();
        let deadline = live.rec.job.collective_deadline_ms;
        let mut refused = None;
        let mut started = Vec::new();
        for p in &peers {
            let order = RunStage {
                job: id.clone(),
                generation,
                rank: p.rank,
                peers: peers.clone(),
                plan: plan.clone(),
                resume_from: resume_from.clone(),
                run_dir: run_dir.clone(),
                collective_deadline_ms: deadline,
            };
            match command(
                &self.session,
                &self.cfg.keys,
                &p.worker,
                &WorkerCommand::Run(Box::new(order)),
                self.cfg.control_timeout,
            ) {
                Ok(WorkerReply::Accepted) => {
                    self.busy.insert(p.worker.clone(), (id.clone(), generation));
                    started.push(p.clone());
                }
                Ok(other) => {
                    refused = Some((p.worker.clone(), format!("{other:?}")));
                    break;
                }
                Err(e) => {
                    refused = Some((p.worker.clone(), e.to_string()));
                    break;
                }
            }
        }
        if let Some((w, why)) = refused {
            tracing::warn!(worker = %w, why, "a worker refused its rank; re-forming");
            self.suspect
                .insert(w.clone(), Instant::now() + Duration::from_secs(5));
            // Not a failure of the job: undo the group without spending a restart.
            if let Some(live) = self.jobs.get_mut(id) {
                live.rec.state = JobState::Reforming;
                live.rec.group.clear();
                live.rec.message = format!("worker {w} refused: {why}");
                self.journal
                    .record(&live.rec, &format!("worker {w} refused its rank: {why}"))?;
            }
            self.stop_group(id, generation, &started, "group abandoned");
        }
        Ok(())
    }
}
