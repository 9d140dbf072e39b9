//! Gated promotion (`joyra robot promote CKPT --robot NAME`): a policy's evaluation against the
//! job's gate (an absolute success threshold, and beating the promoted policy's average by a
//! margin); on a pass the checkpoint crate's [`Promotions`] pointer moves and a running robot
//! is told over zenoh. Every decision, pass or fail, is appended with its evaluation to
//! `<robot>.decisions.jsonl`. [`rollback`] undoes one promotion.
//!
//! It must not run a policy itself (evaluation does) nor move a pointer for a policy that
//! failed its gate.

use std::io::Write;
use std::path::{Path, PathBuf};

use joyra_checkpoint::{PromotionRecord, Promotions};
use serde::{Deserialize, Serialize};

use crate::eval::EvalResults;

/// Errors of a promotion.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum PromoteError {
    /// The pointers or history refused.
    #[error("promotions: {0}")]
    Promotions(#[from] joyra_checkpoint::Error),
    /// The decision log could not be read or written.
    #[error("{path}: {why}")]
    Log {
        /// The file.
        path: PathBuf,
        /// Why.
        why: String,
    },
    /// The policy path has no usable name.
    #[error("policy path {0} has no UTF-8 final component")]
    Name(PathBuf),
}

/// The gate (the job spec's `[promotion]`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Gate {
    /// Minimum average success, 0–1.
    pub min_success: f64,
    /// Must beat the promoted policy's average success by at least this, 0–1.
    pub beat_promoted_by: f64,
}

/// One decision, as logged.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Decision {
    /// Seconds since the Unix epoch.
    pub unix: u64,
    /// The robot target.
    pub robot: String,
    /// The candidate policy directory.
    pub policy_dir: PathBuf,
    /// Its manifest digest.
    pub digest: String,
    /// The gate applied.
    pub gate: Gate,
    /// The candidate's average success.
    pub candidate_success: f64,
    /// The promoted policy's average success, when one is promoted and was evaluated.
    pub promoted_success: Option<f64>,
    /// Whether it passed.
    pub passed: bool,
    /// Why.
    pub reason: String,
    /// The full evaluation.
    pub evaluation: EvalResults,
}

/// The gate's verdict: (passed, reason).
pub fn judge(gate: &Gate, candidate: f64, promoted: Option<f64>) -> (bool, String) {
    if candidate < gate.min_success {
        return (
            false,
            format!(
                "average success {:.3} below the threshold {:.3}",
                candidate, gate.min_success
            ),
        );
    }
    match promoted {
        Some(p) if candidate < p + gate.beat_promoted_by => (
            false,
            format!(
                "average success {candidate:.3} does not beat the promoted {p:.3} by {:.3}",
                gate.beat_promoted_by
            ),
        ),
        Some(p) => (
            true,
            format!(
                "average success {candidate:.3} ≥ threshold {:.3} and beats the promoted {p:.3} by ≥ {:.3}",
                gate.min_success, gate.beat_promoted_by
            ),
        ),
        None => (
            true,
            format!(
                "average success {candidate:.3} ≥ threshold {:.3}; nothing promoted before",
                gate.min_success
            ),
        ),
    }
}

/// The decision log of `robot` under `dir`.
pub fn decisions_path(dir: &Path, robot: &str) -> PathBuf {
    dir.join(format!("{robot}.decisions.jsonl"))
}

/// Every logged decision of `robot`, oldest first.
pub fn decisions(dir: &Path, robot: &str) -> Result<Vec<Decision>, PromoteError> {
    let path = decisions_path(dir, robot);
    let text = match std::fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => {
            return Err(PromoteError::Log {
                path,
                why: e.to_string(),
            })
        }
    };
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            serde_json::from_str(l).map_err(|e| PromoteError::Log {
                path: path.clone(),
                why: format!("line {}: {e}", i + 1),
            })
        })
        .collect()
}

/// Runs the gate for `results` (the evaluation of the policy at `policy_dir`) and, on a pass,
/// promotes it to `robot` in the promotions directory `dir`. Returns the decision (logged
/// either way) and the promotion record on a pass.
pub fn promote(
    dir: &Path,
    robot: &str,
    policy_dir: &Path,
    results: &EvalResults,
    gate: &Gate,
) -> Result<(Decision, Option<PromotionRecord>), PromoteError> {
    let promotions = Promotions::open(dir)?;
    let current = promotions.current(robot)?;
    let promoted_success = match &current {
        Some(ptr) => decisions(dir, robot)?
            .iter()
            .rev()
            .find(|d| d.passed && d.digest.eq_ignore_ascii_case(&ptr.manifest_sha256))
            .map(|d| d.candidate_success),
        None => None,
    };
    let verdict = judge(gate, results.average_success, promoted_success);
    record_decision(
        dir,
        robot,
        policy_dir,
        results,
        gate,
        promoted_success,
        verdict,
    )
}

/// The gate of a candidate against baselines evaluated on the same seeds (the quickstart's:
/// the validation split): it must clear `gate.min_success`, beat the untrained policy's
/// success strictly, and beat the promoted policy's (re-evaluated there, if any) by
/// `gate.beat_promoted_by`.
pub fn judge_against(
    gate: &Gate,
    candidate: &EvalResults,
    untrained: &EvalResults,
    promoted: Option<&EvalResults>,
) -> (bool, String) {
    let (c, u) = (candidate.average_success, untrained.average_success);
    if c <= u {
        return (
            false,
            format!(
                "average success {c:.3} does not beat the untrained policy's {u:.3} on the same \
                 seeds{}",
                candidate
                    .split
                    .as_deref()
                    .map(|s| format!(" (the {s} split)"))
                    .unwrap_or_default()
            ),
        );
    }
    let (passed, reason) = judge(gate, c, promoted.map(|p| p.average_success));
    (
        passed,
        format!("{reason}; beats the untrained policy's {u:.3}"),
    )
}

/// Logs the decision `verdict` on `results` and, on a pass, moves `robot`'s pointer.
pub fn record_decision(
    dir: &Path,
    robot: &str,
    policy_dir: &Path,
    results: &EvalResults,
    gate: &Gate,
    promoted_success: Option<f64>,
    verdict: (bool, String),
) -> Result<(Decision, Option<PromotionRecord>), PromoteError> {
    let (passed, reason) = verdict;
    let promotions = Promotions::open(dir)?;
    let name = policy_dir
        .file_name()
        .and_then(|n| n.to_str())
        .ok_or_else(|| PromoteError::Name(policy_dir.to_path_buf()))?;
    let record = if passed {
        Some(promotions.promote(robot, name, &results.policy_digest, &reason)?)
    } else {
        None
    };
    let decision = Decision {
        unix: std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs())
            .unwrap_or(0),
        robot: robot.to_string(),
        policy_dir: policy_dir.to_path_buf(),
        digest: results.policy_digest.clone(),
        gate: *gate,
        candidate_success: results.average_success,
        promoted_success,
        passed,
        reason,
        evaluation: results.clone(),
    };
    let path = decisions_path(dir, robot);
    let log_err = |why: String| PromoteError::Log {
        path: path.clone(),
        why,
    };
    let mut line = serde_json::to_string(&decision).map_err(|e| log_err(e.to_string()))?;
    line.push('\n');
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&path)
        .map_err(|e| log_err(e.to_string()))?;
    f.write_all(line.as_bytes())
        .and_then(|_| f.sync_all())
        .map_err(|e| log_err(e.to_string()))?;
    tracing::info!(robot, passed, reason = %decision.reason, "promotion decision");
    Ok((decision, record))
}

/// Undoes the last promotion of `robot`.
pub fn rollback(dir: &Path, robot: &str, reason: &str) -> Result<PromotionRecord, PromoteError> {
    Ok(Promotions::open(dir)?.rollback(robot, reason)?)
}

/// The policy directory of the checkpoint `robot` runs now (from the logged decisions).
pub fn current_policy_dir(dir: &Path, robot: &str) -> Result<Option<PathBuf>, PromoteError> {
    let Some(ptr) = Promotions::open(dir)?.current(robot)? else {
        return Ok(None);
    };
    Ok(decisions(dir, robot)?
        .into_iter()
        .rev()
        .find(|d| d.passed && d.digest.eq_ignore_ascii_case(&ptr.manifest_sha256))
        .map(|d| d.policy_dir))
}

/// What a job's automatic evaluation and promotion ended with.
#[derive(Debug, Clone, PartialEq)]
pub struct AutoPromotion {
    /// The logged decision (with its evaluation).
    pub decision: Decision,
    /// Whether a running robot was told.
    pub notified: bool,
}

/// The end of a job (`[evaluation]` + `[promotion]` of its spec): evaluate the policy at
/// `policy_dir`, run the gate, promote on a pass, and tell the robot `notify` links to (a
/// signed notice) if given. The report goes to `report_dir`.
#[allow(clippy::too_many_arguments)]
pub fn evaluate_and_promote(
    policy_dir: &Path,
    key: &ed25519_dalek::VerifyingKey,
    eval_opts: &crate::eval::EvalOptions,
    report_dir: &Path,
    promotions_dir: &Path,
    robot: &str,
    gate: &Gate,
    notify: Option<&crate::runtime::robot::RobotLink>,
) -> Result<AutoPromotion, PromoteError> {
    let fail = |why: String| PromoteError::Log {
        path: report_dir.to_path_buf(),
        why,
    };
    let (results, timing) =
        crate::eval::evaluate(policy_dir, key, eval_opts).map_err(|e| fail(e.to_string()))?;
    crate::eval::report::write_report(report_dir, &results, &timing)
        .map_err(|e| fail(e.to_string()))?;
    let (decision, record) = promote(promotions_dir, robot, policy_dir, &results, gate)?;
    let mut notified = false;
    if let (Some(_), Some(link)) = (record, notify) {
        let bytes = std::fs::read(policy_dir.join(joyra_checkpoint::policy::POLICY_MANIFEST_FILE))
            .map_err(|e| fail(e.to_string()))?;
        use sha2::Digest;
        let notice = crate::runtime::robot::PromotionNotice::Promote {
            digest: hex::encode(sha2::Sha256::digest(&bytes)),
            manifest_bytes: bytes.len() as u64,
            path: std::fs::canonicalize(policy_dir).unwrap_or_else(|_| policy_dir.to_path_buf()),
        };
        crate::runtime::robot::send_notice(link, &notice).map_err(fail)?;
        notified = true;
    }
    Ok(AutoPromotion { decision, notified })
}
