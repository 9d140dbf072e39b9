//! Health over zenoh: every `joyra coordinator` and `joyra worker` process declares a
//! queryable on `<ns>/health/<id>` ([`serve`]) that answers with a [`Health`] record, and
//! `joyra health --connect ENDPOINT --id ID` ([`check`]) asks it: exit 0 when every named
//! process answered, 1 saying who did not. So a Kubernetes probe tests the process itself
//! through the same zenoh listener its partners use, not merely that a port is open.
//!
//! It must not decide anything: it reports that a process's session and runtime answer.

use std::time::{Duration, Instant};

use joyra_wire::Keys;
use serde::{Deserialize, Serialize};
use zenoh::{Session, Wait};

/// The id a coordinator answers health queries under.
pub const COORDINATOR_ID: &str = "coordinator";

/// What a process answers a health query with.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Health {
    /// The process's id (`coordinator`, or the worker id).
    pub id: String,
    /// `coordinator` or `worker`.
    pub role: String,
    /// The host it reports (a worker's `--host`).
    pub host: String,
    /// Its process id.
    pub pid: u32,
    /// Milliseconds since it declared its health queryable.
    pub uptime_ms: u64,
}

/// The key a process with id `id` answers health queries on.
pub fn key(keys: &Keys, id: &str) -> String {
    format!("{}/health/{id}", keys.prefix())
}

/// Declares the health queryable of process `id` (role `role`, host `host`) on `session`
/// for the session's lifetime. The error names the key.
pub fn serve(
    session: &Session,
    keys: &Keys,
    id: &str,
    role: &str,
    host: &str,
) -> Result<(), String> {
    let k = key(keys, id);
    let start = Instant::now();
    let (id, role, host) = (id.to_string(), role.to_string(), host.to_string());
    session
        .declare_queryable(&k)
        .callback(move |query| {
            let h = Health {
                id: id.clone(),
                role: role.clone(),
                host: host.clone(),
                pid: std::process::id(),
                uptime_ms: start.elapsed().as_millis() as u64,
            };
            let body = serde_json::to_vec(&h).unwrap_or_default();
            if let Err(e) = query.reply(query.key_expr().clone(), body).wait() {
                tracing::warn!(error = %e, "cannot answer a health query");
            }
        })
        .background()
        .wait()
        .map_err(|e| format!("health queryable {k}: {e}"))
}

/// Asks every process of `ids` for its health, retrying until each answered or `timeout`
/// is over (a fresh session needs a moment to learn the routes). Returns the answers in
/// the order of `ids`, or an error naming the ids that did not answer and where it asked.
pub fn check(
    session: &Session,
    keys: &Keys,
    ids: &[String],
    timeout: Duration,
    asked: &str,
) -> Result<Vec<Health>, String> {
    let deadline = Instant::now() + timeout;
    let mut got: Vec<Option<Health>> = vec![None; ids.len()];
    let mut last_error: Vec<String> = vec![String::new(); ids.len()];
    loop {
        for (i, id) in ids.iter().enumerate() {
            if got[i].is_some() {
                continue;
            }
            let left = deadline.saturating_duration_since(Instant::now());
            let attempt = left
                .min(Duration::from_millis(500))
                .max(Duration::from_millis(50));
            let k = key(keys, id);
            let replies = match session.get(&k).timeout(attempt).wait() {
                Ok(r) => r,
                Err(e) => {
                    last_error[i] = e.to_string();
                    continue;
                }
            };
            if let Ok(Some(reply)) = replies.recv_timeout(attempt + Duration::from_millis(50)) {
                match reply.result() {
                    Ok(sample) => {
                        let bytes = sample.payload().to_bytes();
                        match serde_json::from_slice::<Health>(&bytes) {
                            Ok(h) if &h.id == id => got[i] = Some(h),
                            Ok(h) => last_error[i] = format!("answered as {:?}", h.id),
                            Err(e) => last_error[i] = format!("a malformed answer: {e}"),
                        }
                    }
                    Err(e) => last_error[i] = format!("an error reply: {e:?}"),
                }
            }
        }
        if got.iter().all(Option::is_some) {
            return Ok(got.into_iter().flatten().collect());
        }
        if Instant::now() >= deadline {
            let missing: Vec<String> = ids
                .iter()
                .zip(&got)
                .zip(&last_error)
                .filter(|((_, g), _)| g.is_none())
                .map(|((id, _), e)| {
                    if e.is_empty() {
                        format!("{id} (no answer on {})", key(keys, id))
                    } else {
                        format!("{id} ({e})")
                    }
                })
                .collect();
            return Err(format!(
                "unhealthy: {} did not answer within {:?} via {asked}",
                missing.join(", "),
                timeout
            ));
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn peer(listen: Option<&str>, connect: Option<&str>) -> Session {
        let mut cfg = zenoh::Config::default();
        cfg.insert_json5("mode", "\"peer\"").expect("mode");
        cfg.insert_json5("scouting/multicast/enabled", "false")
            .expect("multicast");
        let l = listen.map(|l| format!("[\"{l}\"]")).unwrap_or("[]".into());
        cfg.insert_json5("listen/endpoints", &l).expect("listen");
        let c = connect.map(|c| format!("[\"{c}\"]")).unwrap_or("[]".into());
        cfg.insert_json5("connect/endpoints", &c).expect("connect");
        zenoh::open(cfg).wait().expect("open")
    }

    #[test]
    fn a_declared_process_answers_and_a_missing_one_is_named() {
        let keys = Keys::new("health-test");
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .expect("a free port")
            .port();
        let ep = format!("tcp/127.0.0.1:{port}");
        let server = peer(Some(&ep), None);
        serve(&server, &keys, "w-0", "worker", "h0").expect("serve");
        let probe = peer(None, Some(&ep));
        let ids = vec!["w-0".to_string()];
        let got = check(&probe, &keys, &ids, Duration::from_secs(10), &ep).expect("healthy");
        assert_eq!(got[0].role, "worker");
        assert_eq!(got[0].pid, std::process::id());
        let ids = vec!["w-0".to_string(), "w-9".to_string()];
        let why = check(&probe, &keys, &ids, Duration::from_millis(600), &ep).unwrap_err();
        assert!(why.contains("w-9") && !why.contains("w-0 ("), "{why}");
    }
}
