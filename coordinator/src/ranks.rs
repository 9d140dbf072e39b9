//! `joyra worker --ranks N`: one process (a container) that runs N ranks of one host, as
//! torchrun's `nproc_per_node` does. It starts N copies of itself as `joyra worker` with the
//! same arguments, ids `<id>-0` … `<id>-<N-1>`, the same `--host` (so they reduce over
//! iceoryx2 through the shared `/dev/shm`) and each `--listen` endpoint's port raised by
//! the rank's index (`tcp/IP:7448` → 7448, 7449, …; port 0 stays 0), forwards SIGTERM and
//! SIGINT to them, and exits with the worst of their statuses once all have exited; a rank
//! that fails makes it SIGTERM the others (the pod fails and restarts as one). Each child
//! dies with its parent (a parent-death signal it sets itself, [`die_with_parent`]).
//!
//! It must not train or talk zenoh: the children are ordinary workers.

use std::ffi::OsString;
use std::process::{Child, Command};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use rustix::process::{kill_process, Pid, Signal};

/// The environment variable a rank process finds its parent's pid in.
pub const PARENT_ENV: &str = "JOYRA_RANKS_PARENT";

/// `endpoint` with its port raised by `k` (`tcp/10.0.0.2:7448`, 1 → `tcp/10.0.0.2:7449`);
/// port 0 (any free port) is left as it is. The error names the endpoint.
pub fn offset_port(endpoint: &str, k: u32) -> Result<String, String> {
    let (head, port) = endpoint
        .rsplit_once(':')
        .ok_or_else(|| format!("--listen {endpoint:?}: expected PROTO/ADDRESS:PORT"))?;
    // zenoh endpoints may carry `#config` or `?metadata` after the port.
    let end = port.find(['#', '?']).unwrap_or(port.len());
    let (digits, tail) = port.split_at(end);
    let p: u32 = digits
        .parse()
        .map_err(|_| format!("--listen {endpoint:?}: {digits:?} is not a port"))?;
    if p == 0 {
        return Ok(endpoint.to_string());
    }
    let q = p + k;
    if q > u32::from(u16::MAX) {
        return Err(format!(
            "--listen {endpoint:?}: port {p} + rank {k} is above 65535"
        ));
    }
    Ok(format!("{head}:{q}{tail}"))
}

/// The arguments of rank `k`: `args` (without the program name) less `--ranks`, `--id` and
/// `--listen`, then `--id <id>-<k>` and each listen endpoint with its port raised by `k`.
pub fn child_args(args: &[OsString], id: &str, k: u32) -> Result<Vec<OsString>, String> {
    let mut out = Vec::new();
    let mut listen = Vec::new();
    let mut it = args.iter();
    while let Some(a) = it.next() {
        let s = a.to_string_lossy();
        let flag = s.split_once('=').map(|(f, _)| f).unwrap_or(&s);
        match flag {
            "--ranks" | "--id" | "--listen" => {
                let value = match s.split_once('=') {
                    Some((_, v)) => v.to_string(),
                    None => it
                        .next()
                        .ok_or_else(|| format!("{flag} needs a value"))?
                        .to_string_lossy()
                        .into_owned(),
                };
                if flag == "--listen" {
                    listen.push(offset_port(&value, k)?);
                }
            }
            _ => out.push(a.clone()),
        }
    }
    out.push("--id".into());
    out.push(format!("{id}-{k}").into());
    for l in listen {
        out.push("--listen".into());
        out.push(l.into());
    }
    Ok(out)
}

/// In a rank process started by [`run`]: die with the parent (SIGKILL when it goes), so a
/// parent killed with −9 leaves no rank behind. Does nothing in a process started otherwise.
pub fn die_with_parent() {
    let Some(parent) = std::env::var(PARENT_ENV)
        .ok()
        .and_then(|p| p.parse::<i32>().ok())
    else {
        return;
    };
    if let Err(e) = rustix::process::set_parent_process_death_signal(Some(Signal::KILL)) {
        tracing::warn!(error = %e, "cannot set the parent-death signal");
    }
    // The parent may have gone before the signal was set.
    if rustix::process::getppid().map(|p| p.as_raw_nonzero().get()) != Some(parent) {
        tracing::error!(parent, "the --ranks parent is gone; exiting");
        std::process::exit(1);
    }
}

/// The exit code a child's status stands for (128 + the signal for a killed one).
fn code(status: std::process::ExitStatus) -> i32 {
    use std::os::unix::process::ExitStatusExt;
    status
        .code()
        .unwrap_or_else(|| 128 + status.signal().unwrap_or(0))
}

/// Runs `n` ranks `<id>-0` … as children of this process (the program's own arguments,
/// rewritten by [`child_args`]); returns the worst exit code once all have exited.
pub fn run(n: u32, id: &str) -> anyhow::Result<i32> {
    anyhow::ensure!(n >= 1, "--ranks {n}: must be at least 1");
    let exe = std::env::current_exe()
        .map_err(|e| anyhow::anyhow!("--ranks: cannot find this program: {e}"))?;
    let args: Vec<OsString> = std::env::args_os().skip(1).collect();
    let term = Arc::new(AtomicBool::new(false));
    for s in [signal_hook::consts::SIGTERM, signal_hook::consts::SIGINT] {
        signal_hook::flag::register(s, term.clone())?;
    }
    let mut children: Vec<(String, Option<Child>)> = Vec::new();
    for k in 0..n {
        let a = child_args(&args, id, k).map_err(anyhow::Error::msg)?;
        let rank_id = format!("{id}-{k}");
        let child = Command::new(&exe)
            .args(&a)
            .env(PARENT_ENV, std::process::id().to_string())
            .spawn()
            .map_err(|e| anyhow::anyhow!("--ranks: start rank {rank_id}: {e}"))?;
        tracing::info!(rank = %rank_id, pid = child.id(), "rank process started");
        children.push((rank_id, Some(child)));
    }
    let mut worst = 0;
    let mut failed = false;
    while children.iter().any(|(_, c)| c.is_some()) {
        // A rank that fails takes its siblings down (they checkpoint and drain on SIGTERM):
        // the container exits non-zero as one, and its restart brings every rank back.
        let failing = worst != 0 && !failed;
        if failing {
            failed = true;
            tracing::warn!(code = worst, "a rank failed; stopping the others");
        }
        if term.swap(false, Ordering::Relaxed) || failing {
            for (rank, c) in children.iter().filter_map(|(r, c)| Some((r, c.as_ref()?))) {
                tracing::info!(%rank, "forwarding SIGTERM");
                if let Err(e) = kill_process(Pid::from_child(c), Signal::TERM) {
                    tracing::warn!(%rank, error = %e, "cannot forward SIGTERM");
                }
            }
        }
        for (rank, slot) in children.iter_mut() {
            let Some(c) = slot.as_mut() else { continue };
            match c.try_wait() {
                Ok(Some(status)) => {
                    let k = code(status);
                    if k == 0 {
                        tracing::info!(%rank, "rank exited 0");
                    } else {
                        tracing::warn!(%rank, code = k, "rank exited with an error");
                    }
                    worst = worst.max(k);
                    *slot = None;
                }
                Ok(None) => {}
                Err(e) => anyhow::bail!("--ranks: wait for rank {rank}: {e}"),
            }
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    Ok(worst)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn os(v: &[&str]) -> Vec<OsString> {
        v.iter().map(OsString::from).collect()
    }

    #[test]
    fn each_rank_gets_its_id_and_port() {
        let args = os(&[
            "worker",
            "--ranks",
            "2",
            "--id=pod-3",
            "--host",
            "pod-3",
            "--listen",
            "tcp/10.1.2.3:7448",
            "--listen=tcp/10.1.2.3:0",
            "--connect",
            "tcp/c:7447",
        ]);
        let got = child_args(&args, "pod-3", 1).expect("args");
        assert_eq!(
            got,
            os(&[
                "worker",
                "--host",
                "pod-3",
                "--connect",
                "tcp/c:7447",
                "--id",
                "pod-3-1",
                "--listen",
                "tcp/10.1.2.3:7449",
                "--listen",
                "tcp/10.1.2.3:0",
            ])
        );
        assert_eq!(
            offset_port("tls/[::1]:7448#iface=eth0", 3).expect("ipv6"),
            "tls/[::1]:7451#iface=eth0"
        );
        let why = offset_port("tcp/host:port", 1).unwrap_err();
        assert!(why.contains("\"port\" is not a port"), "{why}");
        assert!(offset_port("tcp/h:65535", 1).unwrap_err().contains("65535"));
        assert!(child_args(&os(&["worker", "--ranks"]), "x", 0)
            .unwrap_err()
            .contains("--ranks needs a value"));
    }
}
