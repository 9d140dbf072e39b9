//! The client side of the coordinator's API: one zenoh `get` on [`Keys::api`] with a
//! [`ClientRequest`], retried until the coordinator is reachable or the timeout passes
//! (declarations propagate a moment after a session connects).
//!
//! A submit carries a [`SubmitTicket`] (its idempotency key) as the zenoh attachment of the
//! query, and the coordinator answers with a [`SubmitReceipt`] as the reply's attachment, so
//! that a submit repeated after a lost reply is answered with the job it already created;
//! both ride beside the `joyra-wire` payload, which stays unchanged (a coordinator that
//! predates them ignores the ticket and sends no receipt).
//!
//! It must not interpret answers beyond decoding them; `joyra job submit|status|cancel|logs`
//! print them.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use joyra_wire::{decode, encode, ClientRequest, ClientResponse, JobState, Keys, ZenohSettings};
use serde::{Deserialize, Serialize};
use zenoh::{Session, Wait};

/// The attachment of a submit query: the key that makes the submit idempotent.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SubmitTicket {
    /// The idempotency key: every submit under one key gets the one job it first created
    /// (default [`crate::service::default_submission_key`]: the job name and the spec's
    /// digest).
    pub idempotency_key: String,
}

/// The attachment of the coordinator's answer to a submit: whether it created the job now
/// or answered with the one an earlier submit under the same key created.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct SubmitReceipt {
    /// The key the submission is journalled under.
    pub idempotency_key: String,
    /// True when the job existed already (nothing new was started).
    pub existing: bool,
    /// The job's state when the coordinator answered.
    pub state: JobState,
}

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
    /// The coordinator refused the request; `message` says why.
    #[error("{message}")]
    Refused {
        /// The coordinator's reason.
        message: String,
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

/// Opens a zenoh session with `settings` ([`crate::transport::zenoh_config`]).
pub fn open_session(settings: &ZenohSettings) -> Result<Session, ClientError> {
    let config = match &settings.config_file {
        Some(f) => format!("{} under {}", settings.to_json5(), f.display()),
        None => settings.to_json5(),
    };
    let cfg = crate::transport::zenoh_config(settings).map_err(|message| ClientError::Open {
        config: config.clone(),
        message,
    })?;
    zenoh::open(cfg).wait().map_err(|e| ClientError::Open {
        config,
        message: e.to_string(),
    })
}

/// The user a client acts as when it names none: `$JOYRA_USER`, else `$USER`, else `local`.
pub fn default_user() -> String {
    ["JOYRA_USER", "USER"]
        .iter()
        .find_map(|v| std::env::var(v).ok().filter(|u| !u.is_empty()))
        .unwrap_or_else(|| "local".to_string())
}

/// Waits until the coordinator's liveliness token is visible (so its queryable is routed),
/// then sends `req` once and returns the answer; all within `timeout`. The request is sent
/// once only; a submit is idempotent anyway ([`submit`]), so a caller may retry one whose
/// answer was lost.
pub fn request(
    session: &Session,
    keys: &Keys,
    req: &ClientRequest,
    timeout: Duration,
) -> Result<ClientResponse, ClientError> {
    request_as(session, keys, &default_user(), req, timeout)
}

/// [`request`] as user `user` (on [`Keys::api_as`]; with TLS and access control the
/// client's certificate must carry that name).
pub fn request_as(
    session: &Session,
    keys: &Keys,
    user: &str,
    req: &ClientRequest,
    timeout: Duration,
) -> Result<ClientResponse, ClientError> {
    request_with(session, keys, user, req, None, timeout).map(|(resp, _)| resp)
}

/// Submits a job spec under `idempotency_key` and returns the coordinator's answer and its
/// receipt (`None` from a coordinator that sends none). A repeated submit under the same key
/// — a retry after a timeout — is answered with the job the first one created.
pub fn submit(
    session: &Session,
    keys: &Keys,
    user: &str,
    spec_toml: String,
    base_dir: PathBuf,
    idempotency_key: &str,
    timeout: Duration,
) -> Result<(ClientResponse, Option<SubmitReceipt>), ClientError> {
    let garbage = |message: String| ClientError::Garbage {
        key: keys.api(),
        message,
    };
    let ticket = encode(&SubmitTicket {
        idempotency_key: idempotency_key.to_string(),
    })
    .map_err(|e| garbage(e.to_string()))?;
    let req = ClientRequest::Submit {
        spec_toml,
        base_dir,
    };
    let (resp, attachment) = request_with(session, keys, user, &req, Some(ticket), timeout)?;
    let receipt = match attachment {
        Some(bytes) => Some(
            decode::<SubmitReceipt>(&bytes)
                .map_err(|e| garbage(format!("the submit receipt: {e}")))?,
        ),
        None => None,
    };
    Ok((resp, receipt))
}

/// Prints `job`'s log lines as they come (the journal, with each worker's own lines tagged
/// `[worker rank N]`), asking every `poll`, until the job has ended and every line is out;
/// returns its final state. One request may wait up to `timeout`.
pub fn follow_logs(
    session: &Session,
    keys: &Keys,
    user: &str,
    job: &joyra_wire::JobId,
    poll: Duration,
    timeout: Duration,
    print: &mut dyn FnMut(&joyra_wire::LogLine),
) -> Result<JobState, ClientError> {
    let mut since = 0;
    let unexpected = |what: &str, r: ClientResponse| match r {
        ClientResponse::Error { message } => ClientError::Refused { message },
        other => ClientError::Garbage {
            key: keys.api_as(user),
            message: format!("{what}: unexpected answer {other:?}"),
        },
    };
    loop {
        let req = ClientRequest::Logs {
            job: job.clone(),
            since,
        };
        let (lines, next) = match request_as(session, keys, user, &req, timeout)? {
            ClientResponse::Logs { lines, next } => (lines, next),
            other => return Err(unexpected("logs", other)),
        };
        lines.iter().for_each(&mut *print);
        since = next;
        let req = ClientRequest::Status {
            job: Some(job.clone()),
        };
        let state = match request_as(session, keys, user, &req, timeout)? {
            ClientResponse::Status { jobs } if jobs.len() == 1 => jobs[0].state,
            other => return Err(unexpected("status", other)),
        };
        if state.is_terminal() && lines.is_empty() {
            return Ok(state);
        }
        std::thread::sleep(poll);
    }
}

/// [`request`] with an optional attachment on the query; returns the answer and the reply's
/// attachment.
fn request_with(
    session: &Session,
    keys: &Keys,
    user: &str,
    req: &ClientRequest,
    attachment: Option<Vec<u8>>,
    timeout: Duration,
) -> Result<(ClientResponse, Option<Vec<u8>>), ClientError> {
    let key = keys.api_as(user);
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
        .attachment(attachment)
        .timeout(left)
        .wait()
        .map_err(|_| no_answer())?;
    match replies.recv_timeout(left + Duration::from_millis(100)) {
        Ok(Some(reply)) => match reply.result() {
            Ok(sample) => {
                let resp =
                    decode(&sample.payload().to_bytes()).map_err(|e| ClientError::Garbage {
                        key: key.clone(),
                        message: e.to_string(),
                    })?;
                let att = sample.attachment().map(|a| a.to_bytes().into_owned());
                Ok((resp, att))
            }
            Err(err) => Err(ClientError::Garbage {
                key: key.clone(),
                message: String::from_utf8_lossy(&err.payload().to_bytes()).into_owned(),
            }),
        },
        _ => Err(no_answer()),
    }
}
