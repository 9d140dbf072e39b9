//! `joyra.Client`: `joyra job submit|status|cancel|logs` against a coordinator, on one zenoh
//! session (TLS and access control from the zenoh config `joyra keys cluster` writes).

use std::path::PathBuf;
use std::time::Duration;

use joyra_coordinator::client::{default_user, follow_logs, open_session, request_as, submit};
use joyra_coordinator::service::{default_submission_key, spec_digest};
use joyra_coordinator::spec::Job;
use joyra_wire::{ClientRequest, ClientResponse, JobId, Keys, ZenohMode, ZenohSettings};
use pyo3::prelude::*;

use crate::{joyra_err, value_err};

/// A client of a coordinator: `Client(connect="tcp/HOST:7447", namespace="joyra", user=None,
/// zenoh_config=None, timeout_s=10.0)`; `zenoh_config` is the client's TLS configuration
/// (`joyra keys cluster`), `user` the name its certificate carries.
#[pyclass(module = "joyra", frozen)]
pub struct Client {
    session: zenoh::Session,
    keys: Keys,
    user: String,
    timeout: Duration,
}

fn to_py(py: Python<'_>, v: &impl serde::Serialize) -> PyResult<Py<PyAny>> {
    let json = serde_json::to_string(v).map_err(joyra_err)?;
    Ok(py.import("json")?.call_method1("loads", (json,))?.unbind())
}

impl Client {
    fn call(&self, py: Python<'_>, req: ClientRequest) -> PyResult<ClientResponse> {
        let resp = py
            .detach(|| request_as(&self.session, &self.keys, &self.user, &req, self.timeout))
            .map_err(joyra_err)?;
        match resp {
            ClientResponse::Error { message } => Err(joyra_err(message)),
            r => Ok(r),
        }
    }
}

#[pymethods]
impl Client {
    #[new]
    #[pyo3(signature = (connect="tcp/127.0.0.1:7447", namespace="joyra", user=None, zenoh_config=None, timeout_s=10.0))]
    fn new(
        py: Python<'_>,
        connect: &str,
        namespace: &str,
        user: Option<String>,
        zenoh_config: Option<PathBuf>,
        timeout_s: f64,
    ) -> PyResult<Client> {
        if !(timeout_s.is_finite() && timeout_s > 0.0) {
            return Err(value_err(format!("timeout_s {timeout_s} must be > 0")));
        }
        let settings = ZenohSettings {
            mode: ZenohMode::Peer,
            listen: Vec::new(),
            connect: vec![connect.to_string()],
            multicast_scouting: false,
            lease_ms: 2000,
            config_file: zenoh_config,
        };
        let session = py.detach(|| open_session(&settings)).map_err(joyra_err)?;
        Ok(Client {
            session,
            keys: Keys::new(namespace.to_string()),
            user: user.unwrap_or_else(default_user),
            timeout: Duration::from_secs_f64(timeout_s),
        })
    }

    /// Submit the job spec at `spec_path`; returns the job id. A retry of the same spec is
    /// answered with the job the first submit created.
    fn submit(&self, py: Python<'_>, spec_path: PathBuf) -> PyResult<String> {
        let job = Job::load(&spec_path).map_err(|e| value_err(e.to_string()))?;
        let text = std::fs::read_to_string(&spec_path)
            .map_err(|e| value_err(format!("{}: {e}", spec_path.display())))?;
        let key = default_submission_key(&job.name, &spec_digest(&text, &job.base_dir));
        let (resp, _) = py
            .detach(|| {
                submit(
                    &self.session,
                    &self.keys,
                    &self.user,
                    text,
                    job.base_dir.clone(),
                    &key,
                    self.timeout,
                )
            })
            .map_err(joyra_err)?;
        match resp {
            ClientResponse::Submitted { job } => Ok(job.0),
            ClientResponse::Error { message } => Err(joyra_err(message)),
            other => Err(joyra_err(format!("unexpected answer {other:?}"))),
        }
    }

    /// The status of `job` (or of every job) as a list of dicts.
    #[pyo3(signature = (job=None))]
    fn status(&self, py: Python<'_>, job: Option<String>) -> PyResult<Py<PyAny>> {
        match self.call(
            py,
            ClientRequest::Status {
                job: job.map(JobId),
            },
        )? {
            ClientResponse::Status { jobs } => to_py(py, &jobs),
            other => Err(joyra_err(format!("unexpected answer {other:?}"))),
        }
    }

    /// Cancel `job`; returns its state afterwards.
    fn cancel(&self, py: Python<'_>, job: String) -> PyResult<Py<PyAny>> {
        match self.call(py, ClientRequest::Cancel { job: JobId(job) })? {
            ClientResponse::Cancelled { state, .. } => to_py(py, &state),
            other => Err(joyra_err(format!("unexpected answer {other:?}"))),
        }
    }

    /// The log lines of `job` as `[(unix_ms, text)]`; with `follow=True`, waits for the job to
    /// end, printing lines as they come, and returns them all.
    #[pyo3(signature = (job, follow=false))]
    fn logs(&self, py: Python<'_>, job: String, follow: bool) -> PyResult<Vec<(u64, String)>> {
        if follow {
            let mut lines = Vec::new();
            py.detach(|| {
                follow_logs(
                    &self.session,
                    &self.keys,
                    &self.user,
                    &JobId(job),
                    Duration::from_millis(500),
                    self.timeout,
                    &mut |l| {
                        println!("{} {}", l.unix_ms, l.text);
                        lines.push((l.unix_ms, l.text.clone()));
                    },
                )
            })
            .map_err(joyra_err)?;
            return Ok(lines);
        }
        match self.call(
            py,
            ClientRequest::Logs {
                job: JobId(job),
                since: 0,
            },
        )? {
            ClientResponse::Logs { lines, .. } => {
                Ok(lines.into_iter().map(|l| (l.unix_ms, l.text)).collect())
            }
            other => Err(joyra_err(format!("unexpected answer {other:?}"))),
        }
    }
}
