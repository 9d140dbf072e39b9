//! The control plane on mutual TLS with access control, between real processes: the
//! certificates `joyra keys cluster` makes, a coordinator, workers and a robot with them,
//! and clients — the Rust CLI and a client the project did not write (Python's
//! `eclipse-zenoh`, `tests/foreign_client.py`). Without a certificate nothing answers and
//! nothing changes; with one, a user submits and reads status, cancels and reads only
//! their own jobs (admins every job), and cannot put events, pose as a worker, ask as
//! another user or send a robot notice. A job whose paths leave the storage root is refused.

mod common;

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

use common::{free_port, World, JOYRA};
use joyra_wire::JobState;

fn stderr(out: &std::process::Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// A robot runtime on TLS (identity `r1`) running a fresh tiny policy; returns its endpoint.
fn robot(w: &mut World) -> String {
    let dir = w.path().to_path_buf();
    let s = |p: &Path| p.to_str().expect("utf-8").to_string();
    let run = |args: &[&str]| {
        let out = Command::new(JOYRA)
            .args(args)
            .current_dir(&dir)
            .output()
            .expect("run joyra");
        assert!(out.status.success(), "{args:?}: {}", stderr(&out));
    };
    use joyra_checkpoint::signing::{PUBLIC_KEY_FILE, SECRET_KEY_FILE};
    run(&["keys", "generate", "--out", "sign"]);
    let policy = s(&dir.join("policy"));
    run(&[
        "policy-init",
        &policy,
        "--signing-key",
        &s(&dir.join("sign").join(SECRET_KEY_FILE)),
        "--config",
        "tiny",
    ]);
    let ep = format!("tls/127.0.0.1:{}", free_port());
    let mut args = vec!["robot", "--sim", "g1", "--name", "r1", "--listen", &ep];
    let pk = s(&dir.join("sign").join(PUBLIC_KEY_FILE));
    let cache = s(&dir.join("robot-cache"));
    let ns = w.ns.clone();
    args.extend(["--policy", &policy, "--key", &pk, "--cache-dir", &cache]);
    args.extend(["--namespace", &ns, "--max-ticks", "20"]);
    let tls = w.zenoh_args("r1");
    args.extend(tls.iter().map(String::as_str));
    w.spawn("robot", &args);
    ep
}

#[test]
fn without_a_certificate_nothing_answers_and_with_one_users_do_only_their_own() {
    let mut w = World::secure("sec", &["w0", "w1"], &["alice", "bob"], &["root"], &["r1"]);
    w.coordinator_with(&["--admin", "root"]);
    w.worker("w0", 100);
    w.worker("w1", 100);
    w.wait_log("coordinator", "worker joined", 2, Duration::from_secs(30));
    let robot_ep = robot(&mut w);

    // `joyra health` (the chart's probes): a client's and a worker's certificate get the
    // coordinator's answer through the access control; no certificate gets none.
    let health = |name: Option<&str>| {
        let mut c = Command::new(JOYRA);
        c.args(["health", "--id", "coordinator", "--timeout-ms", "3000"])
            .args(["--namespace", &w.ns, "--connect", &w.endpoint]);
        if let Some(n) = name {
            c.args(w.zenoh_args(n));
        }
        c.env("RUST_LOG", "warn")
            .output()
            .expect("run joyra health")
    };
    for name in ["alice", "w0"] {
        let out = health(Some(name));
        assert!(out.status.success(), "health as {name}: {}", stderr(&out));
    }
    let out = health(None);
    assert!(
        !out.status.success() && stderr(&out).contains("unhealthy"),
        "{}",
        stderr(&out)
    );

    // bob's job runs; alice's certificate answers as alice only.
    let spec = w.spec("owned", 1, 1000, 1, 1);
    w.user = "bob".into();
    let job = w.submit(&spec);
    w.user = "alice".into();
    let s = w.wait_for(&job, "bob's job running", Duration::from_secs(30), |s| {
        s.state == JobState::Running
    });
    assert_eq!(s.submitter.as_deref(), Some("bob"));

    // The Rust CLI without a certificate: TLS refuses it, plain TCP to the port too.
    for ep in [w.endpoint.clone(), w.endpoint.replace("tls/", "tcp/")] {
        let out = Command::new(JOYRA)
            .args(["cancel", &job, "--namespace", &w.ns, "--connect", &ep])
            .args(["--timeout-ms", "2000", "--user", "bob"])
            .output()
            .expect("run joyra");
        assert!(!out.status.success(), "{ep}: {}", stderr(&out));
    }
    // alice may not cancel or read bob's job; the admin may read it.
    let out = w.client(&["cancel", &job]);
    assert!(!out.status.success());
    assert!(
        stderr(&out).contains("cancel")
            && stderr(&out).contains("user \"alice\"")
            && stderr(&out).contains("belongs to \"bob\""),
        "{}",
        stderr(&out)
    );
    assert!(!w.client(&["logs", &job]).status.success());
    let out = w.client_as("root", &["logs", &job]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(String::from_utf8_lossy(&out.stdout).contains("submitted by bob"));

    // A path escape is refused at submission, naming the key.
    let escape = w.path().join("escape.toml");
    let text = std::fs::read_to_string(&spec).expect("spec");
    std::fs::write(
        &escape,
        text.replace("run_dir = \"run-owned\"", "run_dir = \"../../x\""),
    )
    .expect("write");
    let out = w.client(&["submit", escape.to_str().expect("utf-8")]);
    assert!(!out.status.success());
    assert!(
        stderr(&out).contains("run_dir = \"../../x\" resolves outside"),
        "{}",
        stderr(&out)
    );

    // The foreign client.
    let py = Command::new("python3")
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/foreign_client.py"))
        .args([&w.endpoint, &w.ns])
        .arg(w.tls.as_ref().expect("tls"))
        .arg(&job)
        .arg(w.spec("foreign", 1, 2, 1, 1))
        .args([&robot_ep, "r1"])
        .stderr(Stdio::inherit())
        .output()
        .expect("python3 (with `pip install eclipse-zenoh`)");
    assert!(py.status.success(), "foreign client: {}", stderr(&py));
    let report: serde_json::Value = serde_json::from_slice(&py.stdout).expect("its report");
    eprintln!("foreign client: {report}");
    for label in ["no_cert_tls", "no_cert_tcp"] {
        let r = &report[label];
        if r.get("open").is_none() {
            for op in ["submit", "cancel", "status"] {
                assert!(r[op].is_null(), "{label} {op} answered: {r}");
            }
        }
    }
    assert_eq!(report["alice_status"]["reply"], "status", "{report}");
    assert!(
        report["alice_as_bob"].is_null(),
        "alice asked as bob: {report}"
    );
    let alice = &report["alice"];
    assert_eq!(alice["submit"]["reply"], "submitted", "{report}");
    assert_eq!(alice["cancel"]["reply"], "error", "{report}");
    assert!(
        alice["robot_session"].as_bool().unwrap_or(false),
        "{report}"
    );

    // Nothing changed: bob's job runs on, no intruder joined, the robot took no notice.
    std::thread::sleep(Duration::from_millis(500));
    let s = w.status(&job);
    assert_eq!(s.state, JobState::Running, "{s:?}");
    let log = w.process_log("coordinator");
    assert!(
        !log.contains("intruder") && !log.contains("forged"),
        "{log}"
    );
    // A worker starved of CPU may be lost and join again; the two of them stay the only ones.
    let joined: Vec<&str> = log
        .lines()
        .filter(|l| l.contains("worker joined"))
        .collect();
    assert!(
        joined
            .iter()
            .all(|l| l.contains("w0 ") || l.contains("w1 ")),
        "{log}"
    );
    assert_eq!(
        joined.len(),
        2 + log.matches("worker lost").count(),
        "{log}"
    );
    let st = joyra_deploy::runtime::robot::query_status_in(
        Some(&w.tls.as_ref().expect("tls").join("root.json5")),
        &w.ns,
        "r1",
        &robot_ep,
    )
    .expect("the robot's status, asked by the admin");
    assert!(st.refusals.is_empty() && st.swap_log.is_empty(), "{st:?}");

    // bob cancels his own job.
    let out = w.client_as("bob", &["cancel", &job]);
    assert!(out.status.success(), "{}", stderr(&out));
}
