//! joyra-wire: the messages the coordinator, its clients (`joyra job submit/status/cancel/logs`)
//! and its workers exchange over zenoh — key expressions, the client API, the stage plan a
//! worker runs, and the events a worker reports — all as serde types encoded as JSON.
//!
//! It must not open sessions, touch files or depend on any other joyra crate: it is the
//! vocabulary both sides share, nothing more. Bulk data (gradients) never travels in these
//! types; the collectives carry their own buffers.
//!
//! # Overview
//!
//! - [`Keys`] names every key expression under one namespace prefix (default `joyra`).
//! - Clients send a [`ClientRequest`] as the payload of a zenoh `get` on [`Keys::api`]; the
//!   coordinator answers with one [`ClientResponse`].
//! - A worker declares a liveliness token on [`Keys::worker_liveliness`] and a queryable on
//!   [`Keys::worker_control`]; the coordinator sends it a [`WorkerCommand`] as a `get` payload
//!   and the worker answers one [`WorkerReply`].
//! - A worker `put`s [`WorkerEvent`]s on [`Keys::events`]: step metrics, checkpoints, the end
//!   of a stage, failures.
//! - [`ZenohSettings`] renders the one zenoh configuration both sides use (peer mode,
//!   explicit endpoints, multicast scouting off by default).
//!
//! Every message carries the job and the **generation**: the coordinator bumps the generation
//! each time a group (re-)forms, and a worker or coordinator ignores a message from an older
//! generation, so a stopped group can never disturb its replacement.
//!
//! ```
//! use joyra_wire::{decode, encode, ClientRequest, Keys};
//! let keys = Keys::new("joyra");
//! assert_eq!(keys.api(), "joyra/coordinator/api");
//! let bytes = encode(&ClientRequest::Status { job: None }).unwrap();
//! let back: ClientRequest = decode(&bytes).unwrap();
//! assert_eq!(back, ClientRequest::Status { job: None });
//! ```
#![deny(missing_docs)]

use std::fmt;

use serde::{de::DeserializeOwned, Deserialize, Serialize};

/// The protocol version; a worker whose [`WorkerInfo::protocol`] differs is refused.
pub const PROTOCOL_VERSION: u32 = 1;

/// An error encoding or decoding a wire message.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum WireError {
    /// The bytes were not a valid message of the expected type.
    #[error("cannot decode {what} from {len} bytes: {source}")]
    Decode {
        /// The Rust type that was expected.
        what: &'static str,
        /// How many bytes arrived.
        len: usize,
        /// What serde_json said, with line and column.
        source: serde_json::Error,
    },
    /// A message could not be encoded (a map with non-string keys, a non-finite float...).
    #[error("cannot encode {what}: {source}")]
    Encode {
        /// The Rust type being encoded.
        what: &'static str,
        /// What serde_json said.
        source: serde_json::Error,
    },
}

/// Encodes a message as JSON bytes.
pub fn encode<T: Serialize>(msg: &T) -> Result<Vec<u8>, WireError> {
    serde_json::to_vec(msg).map_err(|source| WireError::Encode {
        what: std::any::type_name::<T>(),
        source,
    })
}

/// Decodes a message from JSON bytes; malformed input is an error, never a panic.
pub fn decode<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, WireError> {
    serde_json::from_slice(bytes).map_err(|source| WireError::Decode {
        what: std::any::type_name::<T>(),
        len: bytes.len(),
        source,
    })
}

/// A job's identifier, assigned by the coordinator at submission (`<name>-<n>`).
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(transparent)]
pub struct JobId(pub String);

impl fmt::Display for JobId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

/// A worker's identifier: unique in the fleet, stable across its lifetime, a single zenoh key
/// chunk (no `/`, `*`, `$`, `?`, `#`); by default `<host>-<pid>`.
pub type WorkerId = String;

mod client;
mod keys;
mod plan;
mod worker;
mod zenoh;

pub use client::*;
pub use keys::*;
pub use plan::*;
pub use worker::*;
pub use zenoh::*;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_and_liveliness_roundtrip() {
        let k = Keys::new("joyra/t1/");
        assert_eq!(k.worker_liveliness("h-1"), "joyra/t1/live/worker/h-1");
        assert_eq!(
            k.worker_from_liveliness("joyra/t1/live/worker/h-1"),
            Some("h-1".to_string())
        );
        assert_eq!(k.worker_from_liveliness("joyra/t2/live/worker/h-1"), None);
        assert_eq!(k.worker_from_liveliness("joyra/t1/live/worker/a/b"), None);
        assert_eq!(
            k.collective(&JobId("j-1".into()), 3),
            "joyra/t1/collective/j-1/3"
        );
    }

    #[test]
    fn garbage_is_an_error_not_a_panic() {
        let r: Result<WorkerCommand, _> = decode(b"{\"cmd\":\"fly\"}");
        assert!(matches!(r, Err(WireError::Decode { len: 13, .. })));
        let r: Result<ClientRequest, _> = decode(&[0xff, 0x00]);
        assert!(r.is_err());
    }

    #[test]
    fn lr_schedule_warms_up_and_decays_to_floor() {
        let lr = LrSchedule {
            peak: 1e-3,
            warmup_steps: 10,
            floor: 1e-4,
        };
        assert!((lr.at(0, 100) - 1e-4).abs() < 1e-12);
        assert!((lr.at(9, 100) - 1e-3).abs() < 1e-12);
        assert!((lr.at(10, 100) - 1e-3).abs() < 1e-12);
        assert!((lr.at(100, 100) - 1e-4).abs() < 1e-12);
        assert!(lr.at(50, 100) < 1e-3 && lr.at(50, 100) > 1e-4);
    }

    #[test]
    fn mixture_schedule_interpolates_and_holds() {
        let e = MixtureEntry {
            source: "web_vqa".into(),
            weight: 0.0,
            schedule: vec![(10, 0.0), (20, 0.5)],
        };
        assert_eq!(e.weight_at(0), 0.0);
        assert!((e.weight_at(15) - 0.25).abs() < 1e-12);
        assert_eq!(e.weight_at(99), 0.5);
        let c = MixtureEntry {
            schedule: vec![],
            weight: 0.7,
            ..e
        };
        assert_eq!(c.weight_at(5), 0.7);
    }

    #[test]
    fn zenoh_settings_render_explicit_endpoints_without_scouting() {
        let s = ZenohSettings {
            listen: vec!["tcp/127.0.0.1:7447".into()],
            ..Default::default()
        };
        let j = s.to_json5();
        assert!(j.contains("mode: \"peer\""));
        assert!(j.contains("multicast: { enabled: false }"));
        assert!(j.contains("[\"tcp/127.0.0.1:7447\"]"));
        assert!(
            j.contains("gossip: { enabled: true }"),
            "a listening peer gossips"
        );
        let out_only = ZenohSettings {
            connect: vec!["tcp/127.0.0.1:7447".into()],
            ..Default::default()
        };
        assert!(out_only.to_json5().contains("gossip: { enabled: false }"));
        let client = ZenohSettings {
            mode: ZenohMode::Client,
            listen: vec!["tcp/127.0.0.1:7448".into()],
            ..Default::default()
        };
        assert!(!client.gossips());
    }
}
