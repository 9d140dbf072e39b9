//! The service's side of a job's workers: membership changes, worker events, a stage's end,
//! failures and re-forms, deadlines, idle workers, and forming a group.

use super::*;

impl Service {
    pub(super) fn stop_group(
        &mut self,
        job: &JobId,
        generation: u64,
        group: &[Peer],
        reason: &str,
    ) {
        for p in group {
            if !self.members.is_alive(&p.worker) {
                self.busy.remove(&p.worker);
                continue;
            }
            self.send_stop(&p.worker, job, generation, reason);
        }
    }

    /// Orders `worker` to stop its run of `job` (any generation up to `generation`); the
    /// worker's agent raises the stop flag its runner polls. An unacknowledged stop is said
    /// again by [`Service::release_idle_workers`] while the worker reports the run.
    pub(super) fn send_stop(&self, worker: &WorkerId, job: &JobId, generation: u64, reason: &str) {
        let cmd = WorkerCommand::Stop {
            job: job.clone(),
            generation,
            reason: reason.to_string(),
        };
        if let Err(e) = command(
            &self.session,
            &self.cfg.keys,
            worker,
            &cmd,
            self.cfg.control_timeout,
        ) {
            tracing::warn!(%worker, error = %e, "stop not acknowledged");
        }
    }

    /// Why a worker's run of `job` generation `generation` outside every running group must
    /// stop, or `None` when it may finish (a stage's other ranks ending after rank 0).
    pub(super) fn stale_run(&self, job: &JobId, generation: u64) -> Option<String> {
        match self.jobs.get(job) {
            None => Some(format!("job {job} has ended")),
            Some(l) if l.rec.state == JobState::Reforming => {
                Some(format!("job {job} is re-forming"))
            }
            Some(l) if generation < l.rec.generation => Some(format!(
                "generation {generation} of job {job} is superseded by {}",
                l.rec.generation
            )),
            Some(_) => None,
        }
    }

    pub(super) fn on_membership(&mut self, change: Change) -> Result<(), ServiceError> {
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

    pub(super) fn on_event(&mut self, ev: WorkerEvent) -> Result<(), ServiceError> {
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
            // A log line is history whatever the group: a preempted worker's last words may
            // arrive after the coordinator saw its token go and re-formed.
            if let EventKind::Log { text } = &ev.kind {
                let line = format!(
                    "[{} rank {}, generation {}] {text}",
                    ev.worker, ev.rank, ev.generation
                );
                self.journal.log(&ev.job, &line)?;
                return Ok(());
            }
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
                let (slow, fresh) = live.busy.observe(&m.rank_busy_ms, &m.rank_delay_ms);
                let running = format!("stage {} running", live.rec.stage);
                match slow.and_then(|s| Some((live.rec.group.get(s.rank)?.worker.clone(), s))) {
                    Some((worker, s)) => {
                        let host = self
                            .members
                            .info(&worker)
                            .map_or_else(|| "an unknown host".to_string(), |i| i.host.clone());
                        let note = s.describe(&format!("{worker} (rank {}, host {host})", s.rank));
                        live.rec.message = format!("{running}; {note}");
                        if fresh {
                            tracing::warn!(job = %ev.job, %worker, "{note}");
                            self.journal.log(&ev.job, &note)?;
                        }
                    }
                    None if live.rec.message.contains("straggler") => live.rec.message = running,
                    None => {}
                }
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
                // A boundary: workers that came back (a host's link up again) join here.
                self.grow_at_checkpoint(&ev.job)?;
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
                // A worker logs as it works through a long phase that is not a step (the fit
                // of a fixed read-out): a sign of life, as a step is.
                live.last_progress = Instant::now();
                self.journal
                    .log(&ev.job, &format!("[{} rank {}] {text}", ev.worker, ev.rank))?;
            }
        }
        Ok(())
    }

    pub(super) fn stage_done(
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
            if let Some(done) = self.jobs.remove(id) {
                self.start_job_end(&done.rec)?;
            }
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

    pub(super) fn fail(&mut self, id: &JobId, reason: &str) -> Result<(), ServiceError> {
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
    pub(super) fn reform(&mut self, id: &JobId, reason: &str) -> Result<(), ServiceError> {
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
        self.journal
            .record(&live.rec, &reforming_line(&live.rec, reason))?;
        tracing::warn!(job = %id, reason, "re-forming");
        self.stop_group(id, generation, &group, reason);
        Ok(())
    }

    pub(super) fn check_deadlines(&mut self) -> Result<(), ServiceError> {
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
    pub(super) fn release_idle_workers(&mut self) {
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
                match info.busy {
                    None => {
                        self.busy.remove(&w);
                    }
                    Some((job, generation)) => {
                        if let Some(why) = self.stale_run(&job, generation) {
                            // Its stop was lost (or sent by a coordinator that died before
                            // it could): say it again until the worker is free.
                            self.send_stop(&w, &job, generation, &why);
                        }
                    }
                }
            }
        }
        // Also refresh what running-group members say, for the restart check.
        let now = Instant::now();
        self.suspect.retain(|_, until| *until > now);
    }

    pub(super) fn idle_workers(&self, hosts: &[String]) -> Vec<Peer> {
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

    pub(super) fn form(&mut self, id: &JobId, peers: Vec<Peer>) -> Result<(), ServiceError> {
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
        live.busy.reset();
        live.last_progress = Instant::now();
        live.verify_at = None;
        let names: Vec<&str> = peers.iter().map(|p| p.worker.as_str()).collect();
        self.journal.record(
            &live.rec,
            &format!(
                "stage {} generation {generation}: ranks {names:?}; it {}",
                live.rec.stage,
                live.rec.resume_description()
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
