//! The job queue: which waiting job gets idle workers first, and why the others wait.
//!
//! - Order: higher `[workers] priority` first, then first submitted first (FIFO), then id.
//! - Gang scheduling: a job that has not started yet starts with all of its `count` workers
//!   or not at all; a job already under way (a later stage, a re-form) keeps the elastic
//!   rules (after the replacement grace, any size from `min_count` that every remaining
//!   stage can run with one worker's bits: `micro_batches = W·2^k`, see `spec::world_fits`).
//! - No job jumps the queue over an earlier one that could be placed once workers free up
//!   (no starvation); an earlier job that wants more workers than are alive for it blocks
//!   no one, since it cannot start until more join.
//! - A job not started within `[workers] queue_timeout_ms` of its submission fails, saying
//!   what it waited for.
//!
//! Several jobs run at once on disjoint workers: a worker in a group is never idle.
//! Why a job waits is its status message (`joyra job status`), kept in memory, not journalled.

use joyra_wire::{JobId, JobState, Peer};

use super::{reforming_line, Service, ServiceError};
use crate::journal::unix_ms;

/// One waiting job's place in the queue.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct Place {
    /// The job.
    pub id: JobId,
    /// Its priority (higher first).
    pub priority: i32,
    /// When it was submitted (ms since the Unix epoch).
    pub submitted_unix_ms: u64,
}

/// The queue's order: priority descending, then submission time, then id.
pub(crate) fn order(places: &mut [Place]) {
    places.sort_by(|a, b| {
        (b.priority, a.submitted_unix_ms, &a.id).cmp(&(a.priority, b.submitted_unix_ms, &b.id))
    });
}

/// English ordinals for queue positions (1st, 2nd, 3rd, 4th …).
fn ordinal(n: usize) -> String {
    let suffix = match (n % 10, n % 100) {
        (1, 11) | (2, 12) | (3, 13) => "th",
        (1, _) => "st",
        (2, _) => "nd",
        (3, _) => "rd",
        _ => "th",
    };
    format!("{n}{suffix}")
}

impl Service {
    /// Gives idle workers to waiting jobs in queue order, fails those past their queue
    /// timeout and notes why the others wait.
    pub(super) fn schedule(&mut self) -> Result<(), ServiceError> {
        let mut places: Vec<Place> = self
            .jobs
            .values()
            .filter(|l| matches!(l.rec.state, JobState::Queued | JobState::Reforming))
            .map(|l| Place {
                id: l.rec.id.clone(),
                priority: l.rec.job.spec.workers.priority,
                submitted_unix_ms: l.rec.submitted_unix_ms,
            })
            .collect();
        order(&mut places);
        let total = places.len();
        let mut blocker: Option<JobId> = None;
        for (pos, place) in places.iter().enumerate() {
            let id = &place.id;
            let (want, min, hosts, grace_over, micro, fresh, timeout) = {
                let l = &self.jobs[id];
                let from = usize::from(l.rec.stage - 1);
                (
                    l.rec.job.workers as usize,
                    l.rec.job.min_workers as usize,
                    l.rec.job.hosts.clone(),
                    l.waiting_since.elapsed() >= self.cfg.replacement_grace,
                    l.rec.job.stages[from..]
                        .iter()
                        .map(|s| s.micro_batches)
                        .collect::<Vec<u32>>(),
                    l.rec.generation == 0,
                    l.rec.job.spec.workers.queue_timeout_ms,
                )
            };
            let idle = self.idle_workers(&hosts);
            let alive = self
                .members
                .alive()
                .filter(|w| self.members.usable(w, &hosts))
                .count();
            let head = format!(
                "queued ({} of {total}, priority {})",
                ordinal(pos + 1),
                place.priority
            );
            let waited = unix_ms().saturating_sub(place.submitted_unix_ms);
            if let (true, Some(limit)) = (fresh, timeout) {
                if waited > limit {
                    let why = format!(
                        "queue timeout: waited {waited} ms (limit {limit} ms) for {want} \
                         worker(s){}; {alive} alive for it, {} idle",
                        if hosts.is_empty() {
                            String::new()
                        } else {
                            format!(" on hosts {hosts:?}")
                        },
                        idle.len()
                    );
                    self.fail(id, &why)?;
                    continue;
                }
            }
            if let (true, Some(b)) = (fresh, &blocker) {
                let note = format!("{head}: behind {b}, which waits for workers");
                self.note(id, note);
                continue;
            }
            let n = if fresh {
                // Gang: all of its workers or none.
                if idle.len() >= want {
                    want
                } else {
                    0
                }
            } else {
                let mut n = idle.len().min(want);
                if n < want && !grace_over {
                    0
                } else {
                    // Only a world size every remaining stage can run with one rank's bits
                    // (`micro_batches = W·2^k`, or W = 1), even below `min` (then the job
                    // waits).
                    while n > 0 && !micro.iter().all(|&m| crate::spec::world_fits(m, n as u32)) {
                        n -= 1;
                    }
                    if n < min.max(1) {
                        0
                    } else {
                        n
                    }
                }
            };
            if n == 0 {
                let need = if fresh { want } else { min.max(1) };
                self.note(
                    id,
                    format!(
                        "{head}: needs {need} worker(s){}, {} idle of {alive} alive",
                        if fresh { " at once" } else { "" },
                        idle.len()
                    ),
                );
                if fresh && alive >= want && blocker.is_none() {
                    blocker = Some(id.clone());
                }
                continue;
            }
            let mut peers: Vec<Peer> = idle.into_iter().take(n).collect();
            for (r, p) in peers.iter_mut().enumerate() {
                p.rank = r as u32;
            }
            self.form(id, peers)?;
        }
        Ok(())
    }

    /// At a checkpoint of a running group smaller than the job wants: when idle workers make
    /// a larger group that every remaining stage can run (`spec::world_fits`), stops the group
    /// and sends the job back to the queue, to resume from that checkpoint with them (the
    /// bits do not depend on W). Spends no restart. Not at a stage's last step: the stage's
    /// end is a boundary of its own.
    pub(super) fn grow_at_checkpoint(&mut self, id: &JobId) -> Result<(), ServiceError> {
        let Some(live) = self.jobs.get(id) else {
            return Ok(());
        };
        let (have, want) = (live.rec.group.len(), live.rec.job.workers as usize);
        let from = usize::from(live.rec.stage - 1);
        let last_step = live.rec.job.stages[from].steps;
        if live.rec.state != JobState::Running || have >= want || live.rec.step >= last_step {
            return Ok(());
        }
        let idle = self.idle_workers(&live.rec.job.hosts).len();
        let fits = |n: usize| {
            live.rec.job.stages[from..]
                .iter()
                .all(|s| crate::spec::world_fits(s.micro_batches, n as u32))
        };
        let Some(target) = (have + 1..=want.min(have + idle)).rev().find(|&n| fits(n)) else {
            return Ok(());
        };
        let reason = format!(
            "scaling up from {have} to {target} workers at the checkpoint of step {}",
            live.rec.step
        );
        let live = self.jobs.get_mut(id).expect("looked up above");
        live.rec.state = JobState::Reforming;
        live.rec.message = reason.clone();
        // The replacement grace lets the stopped ranks report free before the group forms.
        live.waiting_since = std::time::Instant::now();
        let group = std::mem::take(&mut live.rec.group);
        let generation = live.rec.generation;
        self.journal
            .record(&live.rec, &reforming_line(&live.rec, &reason))?;
        tracing::info!(job = %id, reason, "re-forming");
        self.stop_group(id, generation, &group, &reason);
        Ok(())
    }

    /// Sets a waiting job's status message (in memory: it changes every round).
    fn note(&mut self, id: &JobId, message: String) {
        if let Some(l) = self.jobs.get_mut(id) {
            if l.rec.message != message {
                tracing::debug!(job = %id, message, "waits");
                l.rec.message = message;
            }
        }
    }

    /// The in-memory status messages of unfinished jobs (why each waits).
    pub(super) fn live_messages(&self) -> impl Iterator<Item = (&JobId, &str)> {
        self.jobs
            .values()
            .map(|l| (&l.rec.id, l.rec.message.as_str()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p(id: &str, priority: i32, t: u64) -> Place {
        Place {
            id: JobId(id.into()),
            priority,
            submitted_unix_ms: t,
        }
    }

    #[test]
    fn the_queue_is_fifo_within_a_priority_and_higher_first() {
        let mut q = vec![
            p("b-1", 0, 20),
            p("a-1", 0, 30),
            p("c-1", 5, 40),
            p("d-1", 0, 20),
        ];
        order(&mut q);
        let ids: Vec<&str> = q.iter().map(|p| p.id.0.as_str()).collect();
        assert_eq!(ids, ["c-1", "b-1", "d-1", "a-1"]);
        assert_eq!(
            [1, 2, 3, 4, 11, 12, 13, 21, 22].map(ordinal),
            ["1st", "2nd", "3rd", "4th", "11th", "12th", "13th", "21st", "22nd"]
        );
    }
}
