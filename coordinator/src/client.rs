//! The client side of the coordinator's API: one zenoh `get` on [`Keys::api`] with a
//! [`ClientRequest`], retried until the coordinator is reachable or the timeout passes
//! (declarations propagate a moment after a session connects).
//!
//! It must not interpret answers beyond decoding them; `joyra submit|status|cancel|logs`
//! print them.

use std::time::{Duration, Instant};

use joyra_wire::{decode, encode, ClientRequest, ClientResponse, Keys, ZenohSettings};
use zenoh::{Session, Wait};

/// An error reaching the coordinator; names the endpoint or key.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ClientError {
    /// The zenoh session could not be opened (bad endpoint, bad configuration).
    #[error("cannot open a zenoh session ({config}): {message}")]
    Open {
        /// The JSON5 configuration tried.
        config: String,
        /// What zenoh said.
        message: String,
    },
    /// No coordinator answered on the key in time.
    #[error("no coordinator answered on {key} within {timeout_ms} ms (is `joyra coordinator` running and reachable at the --connect endpoint?)")]
    NoAnswer {
        /// The API key.
        key: String,
        /// The wait.
        timeout_ms: u64,
    },
    /// The answer did not decode.
    #[error("the coordinator's answer on {key} does not decode: {message}")]
    Garbage {
        /// The API key.
        key: String,
        /// Why.
        message: String,
    },
}

/// Opens a zenoh session with `settings`.
pub fn open_session(settings: &ZenohSettings) -> Result<Session, ClientError> {
    let config = settings.to_json5();
    let cfg = zenoh::Config::from_json5(&config).map_err(|e| ClientError::Open {
        config: config.clone(),
        message: e.to_string(),
    })?;
    zenoh::open(cfg).wait().map_err(|e| ClientError::Open {
        config,
        message: e.to_string(),
    })
}

/// Waits until the coordinator's liveliness token is visible (so its queryable is routed),
/// then sends `req` once and returns the answer; all within `timeout`. The request is sent
/// once only, so a slow coordinator never receives a submission twice.
pub fn request(
    session: &Session,
    keys: &Keys,
    req: &ClientRequest,
    timeout: Duration,
) -> Result<ClientResponse, ClientError> {
    let key = keys.api();
    let no_answer = || ClientError::NoAnswer {
        key: key.clone(),
        timeout_ms: timeout.as_millis() as u64,
    };
    let payload = encode(req).map_err(|e| ClientError::Garbage {
        key: key.clone(),
        message: e.to_string(),
    })?;
    let start = Instant::now();
    let token = keys.coordinator_liveliness();
    loop {
        let left = timeout.saturating_sub(start.elapsed());
        if left.is_zero() {
            return Err(no_answer());
        }
        let attempt = Duration::from_millis(500).min(left);
        if let Ok(replies) = session.liveliness().get(&token).timeout(attempt).wait() {
            if let Ok(Some(r)) = replies.recv_timeout(attempt + Duration::from_millis(50)) {
                if r.result().is_ok() {
                    break;
                }
            }
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let left = timeout
        .saturating_sub(start.elapsed())
        .max(Duration::from_secs(1));
    let replies = session
        .get(&key)
        .payload(payload)
        .timeout(left)
        .wait()
        .map_err(|_| no_answer())?;
    match replies.recv_timeout(left + Duration::from_millis(100)) {
        Ok(Some(reply)) => match reply.result() {
            Ok(sample) => decode(&sample.payload().to_bytes()).map_err(|e| ClientError::Garbage {
                key: key.clone(),
                message: e.to_string(),
            }),
            Err(err) => Err(ClientError::Garbage {
                key: key.clone(),
                message: String::from_utf8_lossy(&err.payload().to_bytes()).into_owned(),
            }),
        },
        _ => Err(no_answer()),
    }
}
