//! The end of a cluster job, as of a local one: when a job with an `[evaluation]` succeeds,
//! the coordinator itself exports its final checkpoint, evaluates it and (with a robot
//! named, `joyra coordinator --robot`) runs the `[promotion]` gate ([`crate::job_end::run`]),
//! in a thread of its own so that the service loop goes on; the outcome is journalled in the
//! job's log. It runs on the coordinator, not a worker: it needs the signing key, the
//! promotions log and the deploy crate, which the coordinator has and workers do not need.

use std::path::PathBuf;
use std::thread::JoinHandle;

use joyra_wire::JobId;

use super::{Service, ServiceError};
use crate::job_end::{JobEndError, JobEndSummary};
use crate::journal::JobRecord;

/// A job end under way.
pub(super) type Running = (
    JobId,
    JoinHandle<Result<Option<JobEndSummary>, JobEndError>>,
);

impl Service {
    /// Starts the end of a just-succeeded job, when it asks for one and the service runs them.
    pub(super) fn start_job_end(&mut self, rec: &JobRecord) -> Result<(), ServiceError> {
        let (Some(opts), Some(_), Some(ckpt)) = (
            self.cfg.job_end.clone(),
            rec.job.evaluation.as_ref(),
            rec.stage_finals.last().cloned(),
        ) else {
            return Ok(());
        };
        let job = rec.job.clone();
        let id = rec.id.clone();
        self.journal.log(
            &id,
            &format!(
                "evaluating the final checkpoint on the coordinator{}",
                opts.robot
                    .as_ref()
                    .map(|r| format!(", then the promotion gate for robot {r}"))
                    .unwrap_or_default()
            ),
        )?;
        let spawned = std::thread::Builder::new()
            .name(format!("job-end-{id}"))
            .spawn(move || crate::job_end::run(&job, &PathBuf::from(&ckpt), &opts));
        match spawned {
            Ok(h) => self.job_ends.push((id, h)),
            Err(e) => self
                .journal
                .log(&id, &format!("job end: cannot start its thread: {e}"))?,
        }
        Ok(())
    }

    /// Journals the job ends that have finished.
    pub(super) fn poll_job_ends(&mut self) -> Result<(), ServiceError> {
        let mut i = 0;
        while i < self.job_ends.len() {
            if !self.job_ends[i].1.is_finished() {
                i += 1;
                continue;
            }
            let (id, h) = self.job_ends.swap_remove(i);
            let line = match h.join() {
                Ok(Ok(Some(s))) => format!(
                    "evaluation: {:.1}% average success; report {}; policy {}{}",
                    100.0 * s.average_success,
                    s.report_dir.display(),
                    s.policy_dir.display(),
                    match s.promoted {
                        Some(true) => "; promotion: passed the gate, promoted",
                        Some(false) => "; promotion: did not pass the gate",
                        None => "",
                    }
                ),
                Ok(Ok(None)) => "no evaluation asked for".to_string(),
                Ok(Err(e)) => format!("evaluation failed: {e}"),
                Err(_) => "evaluation failed: its thread panicked".to_string(),
            };
            tracing::info!(job = %id, line, "job end");
            self.journal.log(&id, &line)?;
        }
        Ok(())
    }
}
