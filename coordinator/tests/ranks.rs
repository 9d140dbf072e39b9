//! `joyra worker --ranks N` as a process (the Helm chart's worker container): a coordinator
//! and one `--ranks 2` worker on loopback. Both ranks join with ids `<id>-0`, `<id>-1`, answer
//! `joyra health` on their own ports (the base port + the rank), and SIGTERM to the parent
//! ends both with status 0; a rank that cannot start (its port is taken) makes the parent stop
//! the other one and exit non-zero, so a pod fails and restarts as one.

mod common;

use std::process::Command;
use std::time::{Duration, Instant};

use common::{free_port, World, JOYRA};

/// `text` without its ANSI colour sequences (the processes' logs are coloured).
fn plain(text: &str) -> String {
    let mut out = String::new();
    let mut esc = false;
    for ch in text.chars() {
        match (esc, ch) {
            (false, '\u{1b}') => esc = true,
            (true, 'm') => esc = false,
            (true, _) => {}
            (false, c) => out.push(c),
        }
    }
    out
}

/// Two consecutive free loopback ports (rank 0's and rank 1's).
fn two_free_ports() -> u16 {
    loop {
        let p = free_port();
        if p < u16::MAX && std::net::TcpListener::bind(("127.0.0.1", p + 1)).is_ok() {
            return p;
        }
    }
}

#[test]
fn ranks_join_answer_health_and_stop_together() {
    let mut w = World::new("ranks");
    w.coordinator();
    let port = two_free_ports();
    let listen = format!("tcp/127.0.0.1:{port}");
    let (ep, ns) = (w.endpoint.clone(), w.ns.clone());
    w.spawn(
        "pod",
        &[
            "worker",
            "--ranks",
            "2",
            "--id",
            "pod",
            "--host",
            "pod",
            "--listen",
            &listen,
            "--connect",
            &ep,
            "--namespace",
            &ns,
            "--runner",
            "synthetic",
        ],
    );
    w.wait_log("coordinator", "worker joined", 2, Duration::from_secs(30));
    let log = plain(&w.process_log("coordinator"));
    assert!(
        log.contains("worker=pod-0 ") && log.contains("worker=pod-1 "),
        "{log}"
    );
    let second = format!("tcp/127.0.0.1:{}", port + 1);
    let out = Command::new(JOYRA)
        .args([
            "health",
            "--namespace",
            &ns,
            "--connect",
            &listen,
            "--connect",
            &second,
        ])
        .args(["--id", "pod-0", "--id", "pod-1"])
        .env("RUST_LOG", "warn")
        .output()
        .expect("joyra health");
    assert!(
        out.status.success(),
        "health: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let said = String::from_utf8_lossy(&out.stdout);
    assert!(
        said.contains("pod-0 healthy") && said.contains("pod-1 healthy"),
        "{said}"
    );
    w.signal("pod", "-TERM");
    let status = w.wait_exit("pod", Duration::from_secs(20));
    assert_eq!(
        status.and_then(|s| s.code()),
        Some(0),
        "{}",
        w.process_log("pod")
    );
}

#[test]
fn a_rank_that_fails_stops_its_sibling_and_the_parent_fails() {
    let mut w = World::new("ranks-fail");
    w.coordinator();
    let port = two_free_ports();
    // Rank 1's port is taken: it cannot listen and exits 1.
    let _taken = std::net::TcpListener::bind(("127.0.0.1", port + 1)).expect("take the port");
    let listen = format!("tcp/127.0.0.1:{port}");
    let (ep, ns) = (w.endpoint.clone(), w.ns.clone());
    let t = Instant::now();
    w.spawn(
        "pod",
        &[
            "worker",
            "--ranks",
            "2",
            "--id",
            "pod",
            "--host",
            "pod",
            "--listen",
            &listen,
            "--connect",
            &ep,
            "--namespace",
            &ns,
            "--runner",
            "synthetic",
        ],
    );
    let status = w.wait_exit("pod", Duration::from_secs(30));
    let log = plain(&w.process_log("pod"));
    assert!(
        status.is_some_and(|s| !s.success()),
        "the parent must fail: {status:?}\n{log}"
    );
    assert!(
        log.contains("a rank failed; stopping the others") && log.contains("rank=pod-0"),
        "{log}"
    );
    eprintln!("a failed rank ended its pod in {:?}", t.elapsed());
}
