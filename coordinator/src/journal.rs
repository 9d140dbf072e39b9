//! The durable job journal: every job's record and every transition of its life, in one
//! embedded redb database, each transition committed (fsynced) in one transaction together
//! with the record it produces — so a coordinator killed at any instant and restarted finds
//! each job exactly as the last committed transition left it, and carries on.
//!
//! It must not decide anything: the service decides, the journal remembers.

// The transaction closures return redb's own (large) error so that `?` converts every redb
// error type; `Journal::write` boxes it into the small `JournalError` at once.
#![allow(clippy::result_large_err)]

use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use joyra_wire::{JobId, JobState, JobStatus, LogLine, Peer};
use redb::{Database, ReadableTable, TableDefinition};
use serde::{Deserialize, Serialize};

use crate::spec::Job;

/// Job id → JSON [`JobRecord`].
const JOBS: TableDefinition<&str, &[u8]> = TableDefinition::new("jobs");
/// (job id, line index) → JSON [`LogLine`].
const LOG: TableDefinition<(&str, u64), &[u8]> = TableDefinition::new("log");
/// Counters (`next_job`).
const META: TableDefinition<&str, u64> = TableDefinition::new("meta");
/// Idempotency key → JSON [`Submission`]: which job a submission created, so that a repeated
/// submit (a client retrying after a lost reply) is answered with it instead of a second job.
const SUBMISSIONS: TableDefinition<&str, &[u8]> = TableDefinition::new("submissions");

/// An error of the journal; names the database file.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum JournalError {
    /// redb refused (the file is corrupt, locked by another coordinator, the disk full...).
    #[error("journal {path}: {source}")]
    Db {
        /// The database file.
        path: PathBuf,
        /// What redb said (boxed: redb's error is large).
        source: Box<redb::Error>,
    },
    /// A stored record did not decode (written by an incompatible version).
    #[error("journal {path}: record {key:?} does not decode: {source}")]
    Decode {
        /// The database file.
        path: PathBuf,
        /// The key of the record.
        key: String,
        /// What serde said.
        source: serde_json::Error,
    },
    /// The directory for the database could not be created.
    #[error("journal {path}: {source}")]
    Io {
        /// The directory or file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
}

/// A checkpoint the job knows about.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct CheckpointRef {
    /// Its stage.
    pub stage: u8,
    /// Steps of that stage done when it was taken.
    pub step: u64,
    /// Its directory.
    pub path: PathBuf,
}

/// What one accepted submission created, under its idempotency key.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Submission {
    /// The job it created.
    pub job: JobId,
    /// The SHA-256 (hex) of the submitted spec text and base directory
    /// ([`crate::service::spec_digest`]): a key re-used with another spec is refused.
    pub spec_sha256: String,
    /// When it was accepted (ms since the Unix epoch).
    pub unix_ms: u64,
}

/// Everything the coordinator knows about one job, as of its last transition.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JobRecord {
    /// Its id.
    pub id: JobId,
    /// The validated job.
    pub job: Job,
    /// When it was submitted (ms since the Unix epoch).
    pub submitted_unix_ms: u64,
    /// Its state.
    pub state: JobState,
    /// The current stage, 1-based (the last one once it has ended).
    pub stage: u8,
    /// Steps of the current stage reported done.
    pub step: u64,
    /// The current group's generation (0: none formed yet).
    pub generation: u64,
    /// The current group, in rank order (empty while queued or re-forming).
    pub group: Vec<Peer>,
    /// How many times the group has re-formed after a failure.
    pub restarts: u32,
    /// The checkpoint the current stage starts from (the previous stage's final one).
    pub stage_start: Option<PathBuf>,
    /// The last checkpoint committed in the current stage.
    pub last_checkpoint: Option<CheckpointRef>,
    /// The final checkpoint of each finished stage, in order.
    pub stage_finals: Vec<PathBuf>,
    /// A note for people: why it waits, why it failed.
    pub message: String,
    /// The idempotency key it was submitted under (none for local mode's direct submission
    /// and for records written before keys existed).
    #[serde(default)]
    pub submission_key: Option<String>,
    /// The authenticated user who submitted it (none in local mode).
    #[serde(default)]
    pub submitter: Option<String>,
}

impl JobRecord {
    /// A fresh record for a just-submitted job.
    pub fn new(id: JobId, job: Job) -> Self {
        JobRecord {
            id,
            job,
            submitted_unix_ms: unix_ms(),
            state: JobState::Queued,
            stage: 1,
            step: 0,
            generation: 0,
            group: Vec::new(),
            restarts: 0,
            stage_start: None,
            last_checkpoint: None,
            stage_finals: Vec::new(),
            message: "waiting for workers".into(),
            submission_key: None,
            submitter: None,
        }
    }

    /// The checkpoint a (re-)formed group of the current stage starts from: the stage's last
    /// checkpoint, else the previous stage's final one, else none (fresh stage 1).
    pub fn resume_point(&self) -> Option<PathBuf> {
        match &self.last_checkpoint {
            Some(c) if c.stage == self.stage => Some(c.path.clone()),
            _ => self.stage_start.clone(),
        }
    }

    /// Where a (re-)formed group of the current stage really starts, in words for the job's
    /// log ("resumes at step 4 from its checkpoint …", "starts at step 0 from stage 1's final
    /// checkpoint …"): what [`JobRecord::resume_point`] orders, and what the runners make of
    /// it. They prefer a newer verified checkpoint of the stage in the stage's store (one the
    /// coordinator may not have heard of); with no checkpoint of this stage they load the
    /// previous stage's final weights at step 0; only stage 1 starts from initialisation.
    pub fn resume_description(&self) -> String {
        let stage = self.stage;
        match (&self.last_checkpoint, &self.stage_start) {
            (Some(c), _) if c.stage == stage => format!(
                "resumes at step {} from its checkpoint {} (or from a newer verified \
                 stage-{stage} checkpoint the workers wrote unreported)",
                c.step,
                c.path.display()
            ),
            (_, Some(start)) => format!(
                "starts at step 0 from stage {}'s final checkpoint {} (stage {stage} has no \
                 checkpoint yet, unless the workers wrote one unreported)",
                stage.saturating_sub(1),
                start.display()
            ),
            _ if stage <= 1 => format!(
                "starts at step 0 from a fresh initialisation (seed {}; stage {stage} has no \
                 checkpoint yet, unless the workers wrote one unreported)",
                self.job.spec.seed
            ),
            _ => format!(
                "starts at step 0 from stage {}'s newest verified checkpoint in its store (the \
                 journal names none), else from a fresh initialisation",
                stage - 1
            ),
        }
    }

    /// The status `joyra job status` shows.
    pub fn status(&self) -> JobStatus {
        JobStatus {
            job: self.id.clone(),
            name: self.job.name.clone(),
            state: self.state,
            stage: self.stage,
            step: self.step,
            stage_steps: self
                .job
                .stages
                .get(usize::from(self.stage.saturating_sub(1)))
                .map(|s| s.steps)
                .unwrap_or(0),
            generation: self.generation,
            workers: self.group.iter().map(|p| p.worker.clone()).collect(),
            last_checkpoint: self
                .last_checkpoint
                .as_ref()
                .map(|c| c.path.clone())
                .or_else(|| self.stage_finals.last().cloned()),
            run_dir: self.job.run_dir.clone(),
            message: self.message.clone(),
            submitter: self.submitter.clone(),
        }
    }
}

/// Writes a job's record and appends its log line, inside `tx`.
fn put_record(
    tx: &redb::WriteTransaction,
    rec: &JobRecord,
    bytes: &[u8],
    log_bytes: &[u8],
) -> Result<(), redb::Error> {
    tx.open_table(JOBS)?.insert(rec.id.0.as_str(), bytes)?;
    append_log(tx, &rec.id.0, log_bytes)
}

/// Appends one JSON log line to `job`'s log, inside `tx`.
fn append_log(tx: &redb::WriteTransaction, job: &str, log_bytes: &[u8]) -> Result<(), redb::Error> {
    let mut t = tx.open_table(LOG)?;
    let next = t
        .range((job, 0)..=(job, u64::MAX))?
        .next_back()
        .transpose()?
        .map(|(k, _)| k.value().1 + 1)
        .unwrap_or(0);
    t.insert((job, next), log_bytes)?;
    Ok(())
}

/// Milliseconds since the Unix epoch (0 if the clock is before it).
pub fn unix_ms() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_millis() as u64)
        .unwrap_or(0)
}

/// The journal: one redb file.
pub struct Journal {
    db: Database,
    path: PathBuf,
}

impl Journal {
    /// Opens (or creates) the journal at `path`. A second coordinator on the same file is
    /// refused (redb locks it).
    pub fn open(path: &Path) -> Result<Journal, JournalError> {
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).map_err(|source| JournalError::Io {
                path: dir.to_path_buf(),
                source,
            })?;
        }
        let db = Database::create(path).map_err(|e| JournalError::Db {
            path: path.to_path_buf(),
            source: Box::new(e.into()),
        })?;
        let j = Journal {
            db,
            path: path.to_path_buf(),
        };
        j.write(|tx| {
            tx.open_table(JOBS)?;
            tx.open_table(LOG)?;
            tx.open_table(META)?;
            tx.open_table(SUBMISSIONS)?;
            Ok(())
        })?;
        Ok(j)
    }

    /// The database file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    fn db_err(&self, e: impl Into<redb::Error>) -> JournalError {
        JournalError::Db {
            path: self.path.clone(),
            source: Box::new(e.into()),
        }
    }

    fn write<T>(
        &self,
        f: impl FnOnce(&redb::WriteTransaction) -> Result<T, redb::Error>,
    ) -> Result<T, JournalError> {
        let tx = self.db.begin_write().map_err(|e| self.db_err(e))?;
        let out = f(&tx).map_err(|e| self.db_err(e))?;
        tx.commit().map_err(|e| self.db_err(e))?;
        Ok(out)
    }

    /// Allocates the next job id, `<name>-<n>`, durably (ids are never reused).
    pub fn next_job_id(&self, name: &str) -> Result<JobId, JournalError> {
        let n = self.write(|tx| {
            let mut t = tx.open_table(META)?;
            let n = t.get("next_job")?.map(|v| v.value()).unwrap_or(1);
            t.insert("next_job", n + 1)?;
            Ok(n)
        })?;
        Ok(JobId(format!("{name}-{n}")))
    }

    /// Commits one transition: the job's new record and one log line saying what happened,
    /// in one transaction.
    pub fn record(&self, rec: &JobRecord, line: &str) -> Result<(), JournalError> {
        let (bytes, log_bytes) = self.encode_record(rec, line)?;
        self.write(|tx| put_record(tx, rec, &bytes, &log_bytes))
    }

    /// Commits a new job's first record, its first log line and its idempotency key in one
    /// transaction: a submission is either wholly remembered or not at all.
    pub fn submit(
        &self,
        rec: &JobRecord,
        key: &str,
        submission: &Submission,
        line: &str,
    ) -> Result<(), JournalError> {
        let (bytes, log_bytes) = self.encode_record(rec, line)?;
        let sub_bytes = serde_json::to_vec(submission).map_err(|source| JournalError::Decode {
            path: self.path.clone(),
            key: key.to_string(),
            source,
        })?;
        self.write(|tx| {
            put_record(tx, rec, &bytes, &log_bytes)?;
            tx.open_table(SUBMISSIONS)?
                .insert(key, sub_bytes.as_slice())?;
            Ok(())
        })
    }

    /// The submission made under idempotency key `key`, if any.
    pub fn submission(&self, key: &str) -> Result<Option<Submission>, JournalError> {
        let tx = self.db.begin_read().map_err(|e| self.db_err(e))?;
        let t = tx.open_table(SUBMISSIONS).map_err(|e| self.db_err(e))?;
        let Some(v) = t.get(key).map_err(|e| self.db_err(e))? else {
            return Ok(None);
        };
        serde_json::from_slice(v.value())
            .map(Some)
            .map_err(|source| JournalError::Decode {
                path: self.path.clone(),
                key: key.to_string(),
                source,
            })
    }

    /// A record and its log line as JSON.
    fn encode_record(
        &self,
        rec: &JobRecord,
        line: &str,
    ) -> Result<(Vec<u8>, Vec<u8>), JournalError> {
        let bytes = serde_json::to_vec(rec).map_err(|source| JournalError::Decode {
            path: self.path.clone(),
            key: rec.id.0.clone(),
            source,
        })?;
        let log = LogLine {
            unix_ms: unix_ms(),
            text: line.to_string(),
        };
        let log_bytes = serde_json::to_vec(&log).map_err(|source| JournalError::Decode {
            path: self.path.clone(),
            key: rec.id.0.clone(),
            source,
        })?;
        Ok((bytes, log_bytes))
    }

    /// Appends a log line without changing the record (worker log lines).
    pub fn log(&self, job: &JobId, line: &str) -> Result<(), JournalError> {
        let log = LogLine {
            unix_ms: unix_ms(),
            text: line.to_string(),
        };
        let log_bytes = serde_json::to_vec(&log).map_err(|source| JournalError::Decode {
            path: self.path.clone(),
            key: job.0.clone(),
            source,
        })?;
        self.write(|tx| append_log(tx, &job.0, &log_bytes))
    }

    /// Every job, oldest id first.
    pub fn jobs(&self) -> Result<Vec<JobRecord>, JournalError> {
        let tx = self.db.begin_read().map_err(|e| self.db_err(e))?;
        let t = tx.open_table(JOBS).map_err(|e| self.db_err(e))?;
        let mut out = Vec::new();
        for row in t.iter().map_err(|e| self.db_err(e))? {
            let (k, v) = row.map_err(|e| self.db_err(e))?;
            let rec: JobRecord =
                serde_json::from_slice(v.value()).map_err(|source| JournalError::Decode {
                    path: self.path.clone(),
                    key: k.value().to_string(),
                    source,
                })?;
            out.push(rec);
        }
        out.sort_by_key(|r| (r.submitted_unix_ms, r.id.clone()));
        Ok(out)
    }

    /// A job's log lines from index `since`, and the index after the last.
    pub fn logs(&self, job: &JobId, since: u64) -> Result<(Vec<LogLine>, u64), JournalError> {
        let tx = self.db.begin_read().map_err(|e| self.db_err(e))?;
        let t = tx.open_table(LOG).map_err(|e| self.db_err(e))?;
        let mut lines = Vec::new();
        let mut next = since;
        for row in t
            .range((job.0.as_str(), since)..=(job.0.as_str(), u64::MAX))
            .map_err(|e| self.db_err(e))?
        {
            let (k, v) = row.map_err(|e| self.db_err(e))?;
            let line: LogLine =
                serde_json::from_slice(v.value()).map_err(|source| JournalError::Decode {
                    path: self.path.clone(),
                    key: format!("{}#{}", job.0, k.value().1),
                    source,
                })?;
            lines.push(line);
            next = k.value().1 + 1;
        }
        Ok((lines, next))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    fn tiny_job() -> Job {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../examples/tiny_local.toml");
        Job::load(&dir).expect("the tiny example is valid")
    }

    #[test]
    fn records_survive_reopening_and_logs_page() {
        let tmp = tempfile::tempdir().expect("tempdir");
        let path = tmp.path().join("j/journal.redb");
        let id;
        {
            let j = Journal::open(&path).expect("open");
            id = j.next_job_id("tiny").expect("id");
            assert_eq!(id.0, "tiny-1");
            let mut rec = JobRecord::new(id.clone(), tiny_job());
            j.record(&rec, "submitted").expect("record");
            rec.state = JobState::Running;
            rec.stage = 2;
            rec.last_checkpoint = Some(CheckpointRef {
                stage: 2,
                step: 4,
                path: "/ck/4".into(),
            });
            j.record(&rec, "checkpoint").expect("record");
            j.log(&id, "a worker line").expect("log");
        }
        let j = Journal::open(&path).expect("reopen");
        let jobs = j.jobs().expect("jobs");
        assert_eq!(jobs.len(), 1);
        assert_eq!(jobs[0].state, JobState::Running);
        assert_eq!(jobs[0].resume_point(), Some(PathBuf::from("/ck/4")));
        let (lines, next) = j.logs(&id, 0).expect("logs");
        let texts: Vec<_> = lines.iter().map(|l| l.text.as_str()).collect();
        assert_eq!(texts, ["submitted", "checkpoint", "a worker line"]);
        assert_eq!(next, 3);
        let (lines, _) = j.logs(&id, 2).expect("logs");
        assert_eq!(lines.len(), 1);
        assert_eq!(j.next_job_id("tiny").expect("id").0, "tiny-2");
    }

    #[test]
    fn a_submission_is_remembered_with_its_job_across_reopening() {
        let tmp = tempfile::tempdir().expect("tempdir");
        let path = tmp.path().join("journal.redb");
        let id;
        {
            let j = Journal::open(&path).expect("open");
            assert_eq!(j.submission("k1").expect("read"), None);
            id = j.next_job_id("tiny").expect("id");
            let mut rec = JobRecord::new(id.clone(), tiny_job());
            rec.submission_key = Some("k1".into());
            let sub = Submission {
                job: id.clone(),
                spec_sha256: "ab".into(),
                unix_ms: 7,
            };
            j.submit(&rec, "k1", &sub, "submitted").expect("submit");
        }
        let j = Journal::open(&path).expect("reopen");
        let sub = j.submission("k1").expect("read").expect("remembered");
        assert_eq!((sub.job, sub.spec_sha256.as_str()), (id.clone(), "ab"));
        assert_eq!(j.submission("k2").expect("read"), None);
        let jobs = j.jobs().expect("jobs");
        assert_eq!(jobs[0].submission_key.as_deref(), Some("k1"));
        let (lines, _) = j.logs(&id, 0).expect("logs");
        assert_eq!(lines.len(), 1);
        assert_eq!(lines[0].text, "submitted");
    }

    #[test]
    fn a_record_without_a_submission_key_still_decodes() {
        let rec = JobRecord::new(JobId("tiny-1".into()), tiny_job());
        let mut v = serde_json::to_value(&rec).expect("to json");
        v.as_object_mut()
            .expect("an object")
            .remove("submission_key");
        let back: JobRecord = serde_json::from_value(v).expect("an older record decodes");
        assert_eq!(back.submission_key, None);
    }

    /// Regression: the re-forming line said "will resume stage N from the start" for a stage
    /// with no checkpoint of its own, though stages 2 and 3 start from the previous stage's
    /// final checkpoint.
    #[test]
    fn the_resume_description_names_what_the_stage_really_starts_from() {
        let mut rec = JobRecord::new(JobId("tiny-1".into()), tiny_job());
        let seed = rec.job.spec.seed;
        assert_eq!(
            rec.resume_description(),
            format!(
                "starts at step 0 from a fresh initialisation (seed {seed}; stage 1 has no \
                 checkpoint yet, unless the workers wrote one unreported)"
            )
        );
        rec.stage = 2;
        rec.stage_start = Some("/ck/stage1/s1-final".into());
        // A checkpoint of the previous stage is not this stage's resume point.
        rec.last_checkpoint = Some(CheckpointRef {
            stage: 1,
            step: 6,
            path: "/ck/stage1/s1-000006".into(),
        });
        assert_eq!(
            rec.resume_point(),
            Some(PathBuf::from("/ck/stage1/s1-final"))
        );
        assert_eq!(
            rec.resume_description(),
            "starts at step 0 from stage 1's final checkpoint /ck/stage1/s1-final (stage 2 \
             has no checkpoint yet, unless the workers wrote one unreported)"
        );
        assert!(!rec.resume_description().contains("the start"));
        rec.last_checkpoint = Some(CheckpointRef {
            stage: 2,
            step: 4,
            path: "/ck/stage2/s2-000004".into(),
        });
        assert_eq!(
            rec.resume_point(),
            Some(PathBuf::from("/ck/stage2/s2-000004"))
        );
        assert_eq!(
            rec.resume_description(),
            "resumes at step 4 from its checkpoint /ck/stage2/s2-000004 (or from a newer \
             verified stage-2 checkpoint the workers wrote unreported)"
        );
        rec.stage = 3;
        rec.stage_start = None;
        assert_eq!(
            rec.resume_description(),
            "starts at step 0 from stage 2's newest verified checkpoint in its store (the \
             journal names none), else from a fresh initialisation"
        );
    }
}
