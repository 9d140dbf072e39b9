//! Worker membership by zenoh liveliness: every `joyra worker` holds a liveliness token at
//! [`Keys::worker_liveliness`]; its appearance is a join and its disappearance (process exit,
//! kill −9 → TCP close within milliseconds; a hung host → the transport lease) a loss. Here
//! the coordinator follows those tokens and asks each new worker who it is.
//!
//! It must not decide what a loss means for a job: it reports joins and losses; the service
//! re-forms groups.

use std::collections::BTreeMap;
use std::time::Duration;

use joyra_wire::{
    decode, encode, Keys, WorkerCommand, WorkerId, WorkerInfo, WorkerReply, PROTOCOL_VERSION,
};
use zenoh::handlers::FifoChannelHandler;
use zenoh::pubsub::Subscriber;
use zenoh::sample::{Sample, SampleKind};
use zenoh::{Session, Wait};

/// An error talking to the fleet; names the key or worker.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum MembershipError {
    /// zenoh refused a declaration or query.
    #[error("zenoh on {key}: {message}")]
    Zenoh {
        /// The key expression.
        key: String,
        /// What zenoh said.
        message: String,
    },
    /// A worker did not answer a control query in time.
    #[error("worker {worker} did not answer {what} within {timeout_ms} ms")]
    NoReply {
        /// The worker.
        worker: WorkerId,
        /// The command.
        what: &'static str,
        /// The wait.
        timeout_ms: u64,
    },
    /// A worker answered something that is not a [`WorkerReply`].
    #[error("worker {worker} answered garbage to {what}: {message}")]
    BadReply {
        /// The worker.
        worker: WorkerId,
        /// The command.
        what: &'static str,
        /// Why it does not decode.
        message: String,
    },
}

/// A change of the fleet.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Change {
    /// A worker's token appeared.
    Joined(WorkerId),
    /// A worker's token disappeared: the process is gone (or unreachable past the lease).
    Lost(WorkerId),
}

/// The workers whose tokens are alive, with what each said about itself.
pub struct Membership {
    keys: Keys,
    subscriber: Subscriber<FifoChannelHandler<Sample>>,
    alive: BTreeMap<WorkerId, Option<WorkerInfo>>,
}

impl Membership {
    /// Follows the liveliness tokens of every worker under `keys` (with history: workers
    /// already alive are reported as joins on the first [`Membership::poll`]).
    pub fn new(session: &Session, keys: Keys) -> Result<Membership, MembershipError> {
        let key = keys.worker_liveliness_all();
        let subscriber = session
            .liveliness()
            .declare_subscriber(&key)
            .history(true)
            .wait()
            .map_err(|e| MembershipError::Zenoh {
                key: key.clone(),
                message: e.to_string(),
            })?;
        Ok(Membership {
            keys,
            subscriber,
            alive: BTreeMap::new(),
        })
    }

    /// Drains the token changes seen since the last call, in order.
    pub fn poll(&mut self) -> Vec<Change> {
        let mut out = Vec::new();
        while let Ok(Some(sample)) = self.subscriber.try_recv() {
            let Some(worker) = self.keys.worker_from_liveliness(sample.key_expr().as_str()) else {
                tracing::warn!(key = %sample.key_expr(), "liveliness token outside the worker namespace");
                continue;
            };
            match sample.kind() {
                SampleKind::Put => {
                    if !self.alive.contains_key(&worker) {
                        self.alive.insert(worker.clone(), None);
                        out.push(Change::Joined(worker));
                    }
                }
                SampleKind::Delete => {
                    if self.alive.remove(&worker).is_some() {
                        out.push(Change::Lost(worker));
                    }
                }
            }
        }
        out
    }

    /// Whether `worker`'s token is alive.
    pub fn is_alive(&self, worker: &str) -> bool {
        self.alive.contains_key(worker)
    }

    /// What `worker` said about itself, once [`Membership::describe`] succeeded.
    pub fn info(&self, worker: &str) -> Option<&WorkerInfo> {
        self.alive.get(worker).and_then(Option::as_ref)
    }

    /// The live workers.
    pub fn alive(&self) -> impl Iterator<Item = &WorkerId> {
        self.alive.keys()
    }

    /// Asks `worker` who it is and remembers the answer (a worker of another protocol
    /// version is remembered too, and [`Membership::usable`] refuses it).
    pub fn describe(
        &mut self,
        session: &Session,
        worker: &str,
        timeout: Duration,
    ) -> Result<WorkerInfo, MembershipError> {
        let reply = command(
            session,
            &self.keys,
            worker,
            &WorkerCommand::Describe,
            timeout,
        )?;
        match reply {
            WorkerReply::Info(info) => {
                if let Some(slot) = self.alive.get_mut(worker) {
                    *slot = Some(info.clone());
                }
                Ok(info)
            }
            other => Err(MembershipError::BadReply {
                worker: worker.to_string(),
                what: "describe",
                message: format!("expected info, got {other:?}"),
            }),
        }
    }

    /// Whether `worker` is alive, described, speaks our protocol and (if `hosts` is not
    /// empty) runs on one of `hosts`.
    pub fn usable(&self, worker: &str, hosts: &[String]) -> bool {
        match self.info(worker) {
            Some(i) => {
                i.protocol == PROTOCOL_VERSION && (hosts.is_empty() || hosts.contains(&i.host))
            }
            None => false,
        }
    }
}

/// Sends `cmd` to `worker`'s control queryable and waits up to `timeout` for its reply.
pub fn command(
    session: &Session,
    keys: &Keys,
    worker: &str,
    cmd: &WorkerCommand,
    timeout: Duration,
) -> Result<WorkerReply, MembershipError> {
    let what = match cmd {
        WorkerCommand::Describe => "describe",
        WorkerCommand::Run(_) => "run",
        WorkerCommand::Stop { .. } => "stop",
    };
    let key = keys.worker_control(worker);
    let payload = encode(cmd).map_err(|e| MembershipError::BadReply {
        worker: worker.to_string(),
        what,
        message: e.to_string(),
    })?;
    let replies = session
        .get(&key)
        .payload(payload)
        .timeout(timeout)
        .wait()
        .map_err(|e| MembershipError::Zenoh {
            key: key.clone(),
            message: e.to_string(),
        })?;
    match replies.recv_timeout(timeout + Duration::from_millis(200)) {
        Ok(Some(reply)) => match reply.result() {
            Ok(sample) => decode::<WorkerReply>(&sample.payload().to_bytes()).map_err(|e| {
                MembershipError::BadReply {
                    worker: worker.to_string(),
                    what,
                    message: e.to_string(),
                }
            }),
            Err(err) => Err(MembershipError::BadReply {
                worker: worker.to_string(),
                what,
                message: format!(
                    "error reply: {}",
                    String::from_utf8_lossy(&err.payload().to_bytes())
                ),
            }),
        },
        _ => Err(MembershipError::NoReply {
            worker: worker.to_string(),
            what,
            timeout_ms: timeout.as_millis() as u64,
        }),
    }
}
