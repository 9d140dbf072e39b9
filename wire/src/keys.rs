//! [`Keys`]: the key expressions of one joyra deployment.

use crate::*;

/// The key expressions of one joyra deployment, all under one namespace prefix.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Keys {
    prefix: String,
}

impl Keys {
    /// Keys under `prefix` (e.g. `joyra`, or `joyra/test-1234` to isolate a test).
    pub fn new(prefix: impl Into<String>) -> Self {
        let prefix: String = prefix.into();
        Keys {
            prefix: prefix.trim_end_matches('/').to_string(),
        }
    }

    /// The namespace prefix.
    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    /// The coordinator's queryable for [`ClientRequest`]s.
    pub fn api(&self) -> String {
        format!("{}/coordinator/api", self.prefix)
    }

    /// Where user `user` sends its [`ClientRequest`]s (`<api>/<user>`): access control lets
    /// a client certificate query only its own name's key, so the name is authenticated.
    pub fn api_as(&self, user: &str) -> String {
        format!("{}/coordinator/api/{user}", self.prefix)
    }

    /// The selector the coordinator's queryable answers: every user's key.
    pub fn api_all(&self) -> String {
        format!("{}/coordinator/api/*", self.prefix)
    }

    /// The user a request on `key` comes from (`None` unless it is `<api>/<user>`).
    pub fn user_from_api(&self, key: &str) -> Option<String> {
        let rest = key.strip_prefix(&self.api())?.strip_prefix('/')?;
        let plain = !rest.is_empty()
            && rest
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.' | '@'));
        plain.then(|| rest.to_string())
    }

    /// The coordinator's liveliness token (workers and clients can see it come and go).
    pub fn coordinator_liveliness(&self) -> String {
        format!("{}/live/coordinator", self.prefix)
    }

    /// Worker `worker`'s liveliness token: present exactly while the worker process lives.
    pub fn worker_liveliness(&self, worker: &str) -> String {
        format!("{}/live/worker/{worker}", self.prefix)
    }

    /// The selector matching every worker's liveliness token.
    pub fn worker_liveliness_all(&self) -> String {
        format!("{}/live/worker/*", self.prefix)
    }

    /// Recovers the worker id from a liveliness token's key expression, if it is one.
    pub fn worker_from_liveliness(&self, key: &str) -> Option<WorkerId> {
        let rest = key
            .strip_prefix(&self.prefix)?
            .strip_prefix("/live/worker/")?;
        (!rest.is_empty() && !rest.contains('/')).then(|| rest.to_string())
    }

    /// Worker `worker`'s queryable for [`WorkerCommand`]s.
    pub fn worker_control(&self, worker: &str) -> String {
        format!("{}/worker/{worker}/control", self.prefix)
    }

    /// Where workers `put` their [`WorkerEvent`]s for the coordinator.
    pub fn events(&self) -> String {
        format!("{}/coordinator/events", self.prefix)
    }

    /// The key prefix a group's zenoh collectives may use for their own traffic
    /// (`<prefix>/collective/<job>/<generation>/...`): one per generation, so a stopped
    /// group's late messages never reach its successor.
    pub fn collective(&self, job: &JobId, generation: u64) -> String {
        format!("{}/collective/{job}/{generation}", self.prefix)
    }
}

impl Default for Keys {
    fn default() -> Self {
        Keys::new("joyra")
    }
}
