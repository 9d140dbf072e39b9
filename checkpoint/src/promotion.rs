//! Promotion pointers: for each robot target, which checkpoint it runs, with an append-only
//! JSONL history of every promote and rollback.
//!
//! It must not evaluate checkpoints (the deploy crate's gated `joyra robot promote` decides whether
//! to promote) nor touch checkpoint files.

use std::collections::BTreeSet;
use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::fsio;

/// What a history record did.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PromotionAction {
    /// A checkpoint became the target's policy.
    Promote,
    /// The target went back to the checkpoint promoted before the current one.
    Rollback,
}

/// One line of a target's history file.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct PromotionRecord {
    /// 1-based sequence number within the target's history.
    pub seq: u64,
    /// The robot target.
    pub target: String,
    /// What happened.
    pub action: PromotionAction,
    /// The checkpoint the target runs after this record.
    pub checkpoint: String,
    /// Manifest sha256 of that checkpoint, as recorded at promotion.
    pub manifest_sha256: String,
    /// The checkpoint it ran before (None for the first promotion).
    pub previous: Option<String>,
    /// Seconds since the Unix epoch.
    pub unix: u64,
    /// Why (gate result, operator note).
    pub reason: String,
}

/// A target's current pointer (`<target>.json`).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Pointer {
    /// The robot target.
    pub target: String,
    /// The checkpoint it runs.
    pub checkpoint: String,
    /// That checkpoint's manifest sha256; the runtime must see the same digest.
    pub manifest_sha256: String,
    /// Sequence number of the history record that set it.
    pub seq: u64,
}

/// Promotion pointers and histories in one directory: `<target>.jsonl` (append-only history,
/// the source of truth) and `<target>.json` (the current pointer, replaced atomically after
/// each append). One writer at a time.
#[derive(Clone, Debug)]
pub struct Promotions {
    dir: PathBuf,
}

impl Promotions {
    /// Opens (creating if needed) a promotions directory.
    pub fn open(dir: impl AsRef<Path>) -> Result<Promotions> {
        let dir = dir.as_ref().to_path_buf();
        std::fs::create_dir_all(&dir).map_err(Error::io("create directory", &dir))?;
        Ok(Promotions { dir })
    }

    fn history_path(&self, target: &str) -> PathBuf {
        self.dir.join(format!("{target}.jsonl"))
    }

    /// A target's full history, oldest first. A final line cut short by a crash is ignored.
    pub fn history(&self, target: &str) -> Result<Vec<PromotionRecord>> {
        fsio::check_name(target)?;
        let path = self.history_path(target);
        let text = match std::fs::read_to_string(&path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
            Err(e) => {
                return Err(Error::Io {
                    op: "read",
                    path,
                    source: e,
                })
            }
        };
        let complete = text.ends_with('\n');
        let lines: Vec<&str> = text.lines().collect();
        let mut out = Vec::new();
        for (i, line) in lines.iter().enumerate() {
            if line.trim().is_empty() {
                continue;
            }
            match serde_json::from_str::<PromotionRecord>(line) {
                Ok(r) => out.push(r),
                Err(_) if !complete && i + 1 == lines.len() => {
                    tracing::warn!(path = %path.display(), "ignoring a torn final history line");
                }
                Err(e) => {
                    return Err(Error::BadHistory {
                        path,
                        line: i + 1,
                        why: e.to_string(),
                    });
                }
            }
        }
        Ok(out)
    }

    /// Replays the history into the stack of promoted checkpoints (top = current).
    fn stack(history: &[PromotionRecord]) -> Vec<(String, String)> {
        let mut stack: Vec<(String, String)> = Vec::new();
        for r in history {
            match r.action {
                PromotionAction::Promote => {
                    stack.push((r.checkpoint.clone(), r.manifest_sha256.clone()))
                }
                PromotionAction::Rollback => {
                    stack.pop();
                }
            }
        }
        stack
    }

    /// What the target runs now, from the history (None if never promoted or rolled back to
    /// nothing).
    pub fn current(&self, target: &str) -> Result<Option<Pointer>> {
        let history = self.history(target)?;
        let seq = history.last().map(|r| r.seq).unwrap_or(0);
        Ok(Self::stack(&history)
            .pop()
            .map(|(checkpoint, manifest_sha256)| Pointer {
                target: target.to_string(),
                checkpoint,
                manifest_sha256,
                seq,
            }))
    }

    /// Every target with a history.
    pub fn targets(&self) -> Result<Vec<String>> {
        let rd = std::fs::read_dir(&self.dir).map_err(Error::io("read directory", &self.dir))?;
        let mut out: Vec<String> = rd
            .flatten()
            .filter_map(|e| {
                e.file_name()
                    .to_str()?
                    .strip_suffix(".jsonl")
                    .map(str::to_string)
            })
            .filter(|t| fsio::check_name(t).is_ok())
            .collect();
        out.sort();
        Ok(out)
    }

    /// Every checkpoint id that any target's history names (retention keeps these, so that
    /// every rollback stays possible).
    pub fn referenced(&self) -> Result<BTreeSet<String>> {
        let mut out = BTreeSet::new();
        for t in self.targets()? {
            for r in self.history(&t)? {
                out.insert(r.checkpoint);
                out.extend(r.previous);
            }
        }
        Ok(out)
    }

    fn append(&self, record: &PromotionRecord) -> Result<()> {
        let path = self.history_path(&record.target);
        // Drop a torn final line (a crash mid-append) so that the file stays line-aligned.
        if let Ok(text) = std::fs::read(&path) {
            if !text.is_empty() && !text.ends_with(b"\n") {
                let keep = text
                    .iter()
                    .rposition(|&b| b == b'\n')
                    .map(|p| p + 1)
                    .unwrap_or(0);
                let f = std::fs::OpenOptions::new()
                    .write(true)
                    .open(&path)
                    .map_err(Error::io("open", &path))?;
                f.set_len(keep as u64)
                    .map_err(Error::io("truncate torn line", &path))?;
            }
        }
        let mut line = serde_json::to_vec(record).map_err(|e| Error::Promotion {
            target: record.target.clone(),
            why: e.to_string(),
        })?;
        line.push(b'\n');
        let mut f = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .map_err(Error::io("open", &path))?;
        f.write_all(&line).map_err(Error::io("append", &path))?;
        f.sync_all().map_err(Error::io("fsync", &path))?;
        fsio::fsync_dir(&self.dir)?;
        let pointer = Pointer {
            target: record.target.clone(),
            checkpoint: record.checkpoint.clone(),
            manifest_sha256: record.manifest_sha256.clone(),
            seq: record.seq,
        };
        let json = serde_json::to_vec_pretty(&pointer).map_err(|e| Error::Promotion {
            target: record.target.clone(),
            why: e.to_string(),
        })?;
        fsio::atomic_replace(&self.dir.join(format!("{}.json", record.target)), &json)
    }

    /// Makes `checkpoint` (whose manifest digest is `manifest_sha256`) the target's policy.
    pub fn promote(
        &self,
        target: &str,
        checkpoint: &str,
        manifest_sha256: &str,
        reason: &str,
    ) -> Result<PromotionRecord> {
        fsio::check_name(target)?;
        fsio::check_name(checkpoint)?;
        if manifest_sha256.len() != 64 || !manifest_sha256.bytes().all(|b| b.is_ascii_hexdigit()) {
            return Err(Error::Promotion {
                target: target.to_string(),
                why: format!("manifest sha256 {manifest_sha256:?} is not 64 hex digits"),
            });
        }
        let history = self.history(target)?;
        let previous = Self::stack(&history).pop().map(|(c, _)| c);
        let record = PromotionRecord {
            seq: history.last().map(|r| r.seq + 1).unwrap_or(1),
            target: target.to_string(),
            action: PromotionAction::Promote,
            checkpoint: checkpoint.to_string(),
            manifest_sha256: manifest_sha256.to_ascii_lowercase(),
            previous,
            unix: fsio::unix_now(),
            reason: reason.to_string(),
        };
        self.append(&record)?;
        tracing::info!(target, checkpoint, seq = record.seq, "promoted");
        Ok(record)
    }

    /// Returns the target to the checkpoint promoted before the current one.
    pub fn rollback(&self, target: &str, reason: &str) -> Result<PromotionRecord> {
        let history = self.history(target)?;
        let mut stack = Self::stack(&history);
        let Some((current, _)) = stack.pop() else {
            return Err(Error::Promotion {
                target: target.to_string(),
                why: "nothing is promoted".into(),
            });
        };
        let Some((back_to, sha)) = stack.pop() else {
            return Err(Error::Promotion {
                target: target.to_string(),
                why: format!(
                    "{current} is the only checkpoint ever promoted; nothing to roll back to"
                ),
            });
        };
        let record = PromotionRecord {
            seq: history.last().map(|r| r.seq + 1).unwrap_or(1),
            target: target.to_string(),
            action: PromotionAction::Rollback,
            checkpoint: back_to,
            manifest_sha256: sha,
            previous: Some(current),
            unix: fsio::unix_now(),
            reason: reason.to_string(),
        };
        self.append(&record)?;
        tracing::info!(target, checkpoint = %record.checkpoint, seq = record.seq, "rolled back");
        Ok(record)
    }
}
