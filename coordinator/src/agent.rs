//! The worker agent: the zenoh side of one `joyra worker` process. It answers the
//! coordinator's [`WorkerCommand`]s on [`Keys::worker_control`], holds the worker's liveliness
//! token, runs each ordered stage on a [`StageRunner`] (the worker crate's training loop,
//! [`model_runner`], or
//! [`crate::synthetic::SyntheticRunner`]) on its own thread, and `put`s every event the
//! runner reports on [`Keys::events`], followed by how the run ended.
//!
//! A [`WorkerCommand::Stop`] (a cancel, a re-form, or the coordinator finding the worker
//! still on a run that has ended or been superseded) raises the stop flag handed to
//! [`StageRunner::run_stage`], for the run's job and any generation up to the one named. The
//! control loop answers on its own thread, so a stop is heard while the stage is inside a
//! collective; a runner must look at the flag before every step and pass it to every
//! collective that can wait on a peer, return [`RunError::Stopped`] when it is raised, and
//! commit no checkpoint after it (the group is out of step).
//!
//! It must not train, schedule or retry: a runner trains, the coordinator decides.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use joyra_wire::{
    decode, encode, EventKind, JobId, Keys, RunError, StageRunner, WorkerCommand, WorkerEvent,
    WorkerId, WorkerInfo, WorkerReply, PROTOCOL_VERSION,
};
use zenoh::qos::CongestionControl;
use zenoh::{Session, Wait};

/// An error of the agent; names the key expression.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum AgentError {
    /// zenoh refused a declaration.
    #[error("zenoh on {key}: {message}")]
    Zenoh {
        /// The key expression.
        key: String,
        /// What zenoh said.
        message: String,
    },
    /// The worker id cannot be a zenoh key chunk.
    #[error("worker id {0:?} must be non-empty and free of '/', '*', '$', '?', '#'")]
    BadWorkerId(String),
}

/// What the agent runs now.
struct Current {
    job: JobId,
    generation: u64,
    stop: Arc<AtomicBool>,
}

/// The worker crate's model runner for an agent on `session`: the VLA trained on the job's
/// MCAP data; a group spread over several hosts all-reduces over this same session under
/// `keys.collective(job, generation)`, ranks of one host over iceoryx2.
pub fn model_runner(session: &Session, keys: &Keys) -> Box<dyn StageRunner> {
    model_runner_preemptible(session, keys, Arc::new(AtomicBool::new(false)))
}

/// [`model_runner`] that, once `preempt` is set (SIGTERM), finishes its step, commits a
/// checkpoint there and stops (`joyra_worker::runner::ModelRunner::preempt`).
pub fn model_runner_preemptible(
    session: &Session,
    keys: &Keys,
    preempt: Arc<AtomicBool>,
) -> Box<dyn StageRunner> {
    let mut r = joyra_worker::runner::ModelRunner::with_session(session.clone(), keys.clone());
    r.preempt = preempt;
    Box::new(r)
}

/// Exits the process with status 1 if it is still running `grace` after `term` was set: the
/// bound on a preempted worker's last step and checkpoint. Returns at once; a named thread
/// waits.
pub fn exit_after_grace(term: Arc<AtomicBool>, grace: Duration) -> std::io::Result<()> {
    std::thread::Builder::new()
        .name("term-grace".into())
        .spawn(move || {
            while !term.load(Ordering::Relaxed) {
                std::thread::sleep(Duration::from_millis(50));
            }
            tracing::info!(
                grace_secs = grace.as_secs_f64(),
                "SIGTERM: finishing the step"
            );
            std::thread::sleep(grace);
            tracing::error!(
                grace_secs = grace.as_secs_f64(),
                "the grace period after SIGTERM is over before the stage stopped; exiting"
            );
            std::process::exit(1);
        })
        .map(|_| ())
}

/// Serves the worker protocol for `worker` on `session` until `shutdown` is set, running
/// stages on `runner`. Blocks; returns after the running stage (if any) has been stopped.
pub fn serve(
    session: &Session,
    keys: &Keys,
    worker: WorkerId,
    host: String,
    runner: Box<dyn StageRunner>,
    shutdown: &AtomicBool,
) -> Result<(), AgentError> {
    serve_draining(
        session,
        keys,
        worker,
        host,
        runner,
        shutdown,
        Arc::new(AtomicBool::new(false)),
    )
}

/// [`serve`] that also ends once `drain` is set (SIGTERM) and no stage runs: from then on it
/// refuses new runs, and lets the running one end by itself (a preemptible runner stops at
/// its next step boundary with a checkpoint). A run that stops because of the drain sends
/// no `Stopped`: the coordinator learns of the leave from the liveliness token, which goes
/// with the process, so it never counts the leaving worker as idle. A drained agent closes
/// `session` before it returns, flushing its last reports (the preemption's log line).
pub fn serve_draining(
    session: &Session,
    keys: &Keys,
    worker: WorkerId,
    host: String,
    runner: Box<dyn StageRunner>,
    shutdown: &AtomicBool,
    drain: Arc<AtomicBool>,
) -> Result<(), AgentError> {
    if worker.is_empty() || worker.contains(['/', '*', '$', '?', '#']) {
        return Err(AgentError::BadWorkerId(worker));
    }
    let zerr = |key: &str| {
        let key = key.to_string();
        move |e: zenoh::Error| AgentError::Zenoh {
            key,
            message: e.to_string(),
        }
    };
    let control_key = keys.worker_control(&worker);
    let queryable = session
        .declare_queryable(&control_key)
        .wait()
        .map_err(zerr(&control_key))?;
    let live_key = keys.worker_liveliness(&worker);
    let _token = session
        .liveliness()
        .declare_token(&live_key)
        .wait()
        .map_err(zerr(&live_key))?;
    tracing::info!(%worker, %host, "worker agent up");
    let runner = Arc::new(Mutex::new(runner));
    let current: Arc<Mutex<Option<Current>>> = Arc::new(Mutex::new(None));
    let mut threads: Vec<std::thread::JoinHandle<()>> = Vec::new();
    while !shutdown.load(Ordering::Relaxed) {
        let draining = drain.load(Ordering::Relaxed);
        if draining && lock(&current).is_none() {
            tracing::info!(%worker, "drained: no stage runs; leaving");
            break;
        }
        let query = match queryable.recv_timeout(Duration::from_millis(50)) {
            Ok(Some(q)) => q,
            Ok(None) => continue,
            Err(e) => {
                tracing::warn!(error = %e, "control queryable closed");
                break;
            }
        };
        let bytes = query.payload().map(|p| p.to_bytes().into_owned());
        let cmd: Result<WorkerCommand, String> = match bytes {
            Some(b) => decode(&b).map_err(|e| e.to_string()),
            None => Err("empty control query".to_string()),
        };
        let reply = match cmd {
            Err(reason) => WorkerReply::Refused { reason },
            Ok(WorkerCommand::Describe) => WorkerReply::Info(WorkerInfo {
                worker: worker.clone(),
                host: host.clone(),
                pid: std::process::id(),
                protocol: PROTOCOL_VERSION,
                busy: lock(&current)
                    .as_ref()
                    .map(|c| (c.job.clone(), c.generation)),
            }),
            Ok(WorkerCommand::Stop {
                job,
                generation,
                reason,
            }) => {
                if let Some(c) = lock(&current).as_ref() {
                    if c.job == job && c.generation <= generation {
                        tracing::info!(%job, generation, %reason, "stopping");
                        c.stop.store(true, Ordering::Relaxed);
                    }
                }
                WorkerReply::Accepted
            }
            Ok(WorkerCommand::Run(order)) => {
                let mut cur = lock(&current);
                if drain.load(Ordering::Relaxed) {
                    WorkerReply::Refused {
                        reason: "leaving (SIGTERM)".to_string(),
                    }
                } else if let Some(c) = cur.as_ref() {
                    WorkerReply::Refused {
                        reason: format!("busy with {} generation {}", c.job, c.generation),
                    }
                } else if order.rank as usize >= order.peers.len()
                    || order.peers[order.rank as usize].worker != worker
                {
                    WorkerReply::Refused {
                        reason: format!(
                            "rank {} of {} is not {worker}",
                            order.rank,
                            order.peers.len()
                        ),
                    }
                } else {
                    let stop = Arc::new(AtomicBool::new(false));
                    *cur = Some(Current {
                        job: order.job.clone(),
                        generation: order.generation,
                        stop: stop.clone(),
                    });
                    drop(cur);
                    let (session, keys, worker, runner, slot, leaving) = (
                        session.clone(),
                        keys.clone(),
                        worker.clone(),
                        runner.clone(),
                        current.clone(),
                        drain.clone(),
                    );
                    let spawned = std::thread::Builder::new()
                        .name(format!("stage-{}-{}", order.job, order.generation))
                        .spawn(move || {
                            let publish = |kind: EventKind| {
                                put_event(
                                    &session,
                                    &keys,
                                    &WorkerEvent {
                                        worker: worker.clone(),
                                        rank: order.rank,
                                        job: order.job.clone(),
                                        generation: order.generation,
                                        kind,
                                    },
                                )
                            };
                            let result = {
                                let mut r = lock(&runner);
                                let mut report = |k: EventKind| publish(k);
                                r.run_stage(&order, &stop, &mut report)
                            };
                            let stage = order.plan.stage;
                            // Free the worker before saying so: the coordinator may re-use it
                            // the instant it hears.
                            *lock(&slot) = None;
                            let drained = leaving.load(Ordering::Relaxed)
                                && matches!(result, Err(RunError::Stopped));
                            if !drained {
                                publish(end_event(stage, result));
                            }
                        });
                    match spawned {
                        Ok(h) => {
                            threads.push(h);
                            WorkerReply::Accepted
                        }
                        Err(e) => {
                            *lock(&current) = None;
                            WorkerReply::Refused {
                                reason: format!("cannot start the stage thread: {e}"),
                            }
                        }
                    }
                }
            }
        };
        match encode(&reply) {
            Ok(b) => {
                if let Err(e) = query.reply(query.key_expr().clone(), b).wait() {
                    tracing::warn!(error = %e, "cannot reply to the coordinator");
                }
            }
            Err(e) => tracing::warn!(error = %e, "cannot encode a reply"),
        }
        threads.retain(|h| !h.is_finished());
    }
    if let Some(c) = lock(&current).as_ref() {
        c.stop.store(true, Ordering::Relaxed);
    }
    for h in threads {
        let _ = h.join();
    }
    if drain.load(Ordering::Relaxed) {
        // Leaving for good: a graceful close writes what is still queued on the wire (the
        // preempted run's last reports, its "preempted" line among them) before the
        // liveliness token goes, so the coordinator journals them before it sees the leave.
        if let Err(e) = session.close().wait() {
            tracing::warn!(error = %e, "closing the session after the drain");
        }
    }
    Ok(())
}

fn end_event(stage: u8, result: Result<PathBuf, RunError>) -> EventKind {
    match result {
        Ok(checkpoint) => EventKind::StageDone { stage, checkpoint },
        Err(RunError::Stopped) => EventKind::Stopped { stage },
        Err(RunError::Retryable(error)) => EventKind::Failed {
            stage,
            error,
            retryable: true,
        },
        Err(RunError::Fatal(error)) => EventKind::Failed {
            stage,
            error,
            retryable: false,
        },
    }
}

/// Publishes one event reliably (blocking congestion control: events are never dropped).
pub fn put_event(session: &Session, keys: &Keys, event: &WorkerEvent) {
    match encode(event) {
        Ok(b) => {
            if let Err(e) = session
                .put(keys.events(), b)
                .congestion_control(CongestionControl::Block)
                .wait()
            {
                tracing::warn!(error = %e, "cannot publish a worker event");
            }
        }
        Err(e) => tracing::warn!(error = %e, "cannot encode a worker event"),
    }
}

/// Locks a mutex, taking the data even if a panicking thread poisoned it (the state here is
/// always consistent between statements).
fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}
