//! Signed, sequenced robot notices: a [`PromotionNotice`] travels inside a [`SignedNotice`]
//! that names the namespace and robot it is for and a sequence number, all signed with the
//! ed25519 key that signs policies. The robot runtime refuses a notice that is unsigned,
//! signed by another key, meant for another robot or namespace, or whose sequence number is
//! not above the last one it accepted ([`SeqGuard`], kept on disk so a restart does not
//! reopen the door to a replay).
//!
//! Sequence numbers are the sender's clock in microseconds since the Unix epoch
//! ([`next_seq`]): no shared counter is needed, and a captured notice can never be replayed
//! after a newer one was accepted.

use std::path::{Path, PathBuf};

use ed25519_dalek::{Signature, Signer, SigningKey, Verifier, VerifyingKey};
use serde::{Deserialize, Serialize};

/// What a promotion tells the robot.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "action", rename_all = "snake_case")]
pub enum PromotionNotice {
    /// Run the policy export at `path` (a shared path).
    Promote {
        /// sha256 of its `policy.json` (hex).
        digest: String,
        /// Size of its `policy.json`, bytes.
        manifest_bytes: u64,
        /// The policy directory.
        path: PathBuf,
    },
    /// Fetch the policy with this digest in chunks from the zenoh queryable a
    /// `robot::PolicyServer` declares (for a robot with no shared disk), then run it.
    PromoteStreamed {
        /// sha256 of its `policy.json` (hex).
        digest: String,
        /// Size of its `policy.json`, bytes.
        manifest_bytes: u64,
    },
    /// Go back to the previous policy.
    Rollback,
}

/// What a robot runtime receives on its promote key.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SignedNotice {
    /// The key namespace the notice is for (`joyra` by default).
    pub namespace: String,
    /// The robot the notice is for.
    pub robot: String,
    /// Strictly increasing per robot: a notice at or below the last accepted one is refused.
    pub seq: u64,
    /// The notice itself.
    pub notice: PromotionNotice,
    /// ed25519 signature (hex) over [`SignedNotice::signed_bytes`].
    pub signature: String,
}

/// Why a notice was refused before anything was loaded.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum NoticeRefusal {
    /// The bytes are not a signed notice (an unsigned or malformed one).
    #[error("notice refused: not a signed notice ({0})")]
    Unsigned(String),
    /// The signature does not verify with the robot's key.
    #[error("notice refused: the signature does not verify with the robot's key ({0})")]
    BadSignature(String),
    /// Meant for another robot or namespace.
    #[error(
        "notice refused: it is for robot {robot:?} in namespace {namespace:?}, this is {ours}"
    )]
    NotOurs {
        /// The robot named.
        robot: String,
        /// The namespace named.
        namespace: String,
        /// This robot, `namespace/name`.
        ours: String,
    },
    /// A replayed or older notice.
    #[error("notice refused: sequence number {seq} is not above the last accepted {last} (a replayed or older notice)")]
    Replayed {
        /// The notice's.
        seq: u64,
        /// The last accepted.
        last: u64,
    },
    /// The sequence file could not be written (the notice is not accepted unrecorded).
    #[error("notice refused: cannot record sequence number in {path}: {why}")]
    Record {
        /// The file.
        path: PathBuf,
        /// Why.
        why: String,
    },
}

/// The sender's clock in µs since the Unix epoch, the next sequence number to send.
pub fn next_seq() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_micros() as u64)
        .unwrap_or(0)
}

impl SignedNotice {
    /// The bytes the signature covers: a domain tag, the namespace, robot, sequence and
    /// notice, as JSON.
    pub fn signed_bytes(
        namespace: &str,
        robot: &str,
        seq: u64,
        notice: &PromotionNotice,
    ) -> Vec<u8> {
        // A tuple of strings, an integer and a derived enum: encoding cannot fail.
        serde_json::to_vec(&("joyra-robot-notice/1", namespace, robot, seq, notice))
            .unwrap_or_default()
    }

    /// Signs `notice` for `namespace/robot` at `seq`.
    pub fn sign(
        key: &SigningKey,
        namespace: &str,
        robot: &str,
        seq: u64,
        notice: PromotionNotice,
    ) -> SignedNotice {
        let sig = key.sign(&Self::signed_bytes(namespace, robot, seq, &notice));
        SignedNotice {
            namespace: namespace.to_string(),
            robot: robot.to_string(),
            seq,
            notice,
            signature: hex::encode(sig.to_bytes()),
        }
    }

    /// Decodes and checks a notice's bytes for `namespace/robot`: signature and addressee
    /// (the sequence is [`SeqGuard`]'s).
    pub fn open(
        bytes: &[u8],
        key: &VerifyingKey,
        namespace: &str,
        robot: &str,
    ) -> Result<SignedNotice, NoticeRefusal> {
        let n: SignedNotice =
            serde_json::from_slice(bytes).map_err(|e| NoticeRefusal::Unsigned(e.to_string()))?;
        let raw = hex::decode(&n.signature)
            .map_err(|e| NoticeRefusal::BadSignature(format!("signature: {e}")))?;
        let sig = Signature::from_slice(&raw)
            .map_err(|e| NoticeRefusal::BadSignature(format!("signature: {e}")))?;
        key.verify(
            &Self::signed_bytes(&n.namespace, &n.robot, n.seq, &n.notice),
            &sig,
        )
        .map_err(|e| NoticeRefusal::BadSignature(e.to_string()))?;
        if n.robot != robot || n.namespace != namespace {
            return Err(NoticeRefusal::NotOurs {
                robot: n.robot,
                namespace: n.namespace,
                ours: format!("{namespace}/{robot}"),
            });
        }
        Ok(n)
    }
}

/// The last accepted sequence number, in memory and (optionally) in a file.
#[derive(Debug)]
pub struct SeqGuard {
    path: Option<PathBuf>,
    last: u64,
}

impl SeqGuard {
    /// A guard that remembers in `path` (read now if it exists; `None`: memory only).
    pub fn new(path: Option<&Path>) -> Result<SeqGuard, String> {
        let last = match path {
            Some(p) if p.exists() => {
                let text =
                    std::fs::read_to_string(p).map_err(|e| format!("{}: {e}", p.display()))?;
                text.trim()
                    .parse()
                    .map_err(|e| format!("{}: not a sequence number: {e}", p.display()))?
            }
            _ => 0,
        };
        Ok(SeqGuard {
            path: path.map(Path::to_path_buf),
            last,
        })
    }

    /// The last accepted sequence number (0: none yet).
    pub fn last(&self) -> u64 {
        self.last
    }

    /// Accepts `seq` if it is above the last one, recording it first.
    pub fn accept(&mut self, seq: u64) -> Result<(), NoticeRefusal> {
        if seq <= self.last {
            return Err(NoticeRefusal::Replayed {
                seq,
                last: self.last,
            });
        }
        if let Some(p) = &self.path {
            let tmp = p.with_extension("tmp");
            std::fs::write(&tmp, seq.to_string())
                .and_then(|_| std::fs::rename(&tmp, p))
                .map_err(|e| NoticeRefusal::Record {
                    path: p.clone(),
                    why: e.to_string(),
                })?;
        }
        self.last = seq;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn key(seed: u8) -> SigningKey {
        SigningKey::from_bytes(&[seed; 32])
    }

    #[test]
    fn signed_notices_open_and_tampered_unsigned_or_foreign_ones_do_not() {
        let k = key(1);
        let n = SignedNotice::sign(&k, "joyra", "r1", 5, PromotionNotice::Rollback);
        let bytes = serde_json::to_vec(&n).expect("encode");
        let vk = k.verifying_key();
        assert_eq!(
            SignedNotice::open(&bytes, &vk, "joyra", "r1"),
            Ok(n.clone())
        );
        let unsigned = serde_json::to_vec(&PromotionNotice::Rollback).expect("encode");
        assert!(matches!(
            SignedNotice::open(&unsigned, &vk, "joyra", "r1"),
            Err(NoticeRefusal::Unsigned(_))
        ));
        let mut later = n.clone();
        later.seq = 6;
        let bytes = serde_json::to_vec(&later).expect("encode");
        assert!(matches!(
            SignedNotice::open(&bytes, &vk, "joyra", "r1"),
            Err(NoticeRefusal::BadSignature(_))
        ));
        let bytes = serde_json::to_vec(&n).expect("encode");
        assert!(matches!(
            SignedNotice::open(&bytes, &key(2).verifying_key(), "joyra", "r1"),
            Err(NoticeRefusal::BadSignature(_))
        ));
        assert!(matches!(
            SignedNotice::open(&bytes, &vk, "other", "r1"),
            Err(NoticeRefusal::NotOurs { .. })
        ));
    }

    #[test]
    fn the_guard_refuses_replays_also_after_a_restart() {
        let tmp = tempfile::tempdir().expect("tempdir");
        let path = tmp.path().join("seq");
        let mut g = SeqGuard::new(Some(&path)).expect("guard");
        g.accept(10).expect("first");
        assert_eq!(
            g.accept(10),
            Err(NoticeRefusal::Replayed { seq: 10, last: 10 })
        );
        assert!(g.accept(9).is_err());
        let mut g = SeqGuard::new(Some(&path)).expect("guard again");
        assert_eq!(g.last(), 10);
        assert!(g.accept(10).is_err());
        g.accept(11).expect("newer");
    }
}
