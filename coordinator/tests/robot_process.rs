//! The robot runtime as a real separate process (`joyra robot run --sim g1`), driven over zenoh
//! on loopback TCP (peer mode, explicit endpoints) by the real `joyra` binary: a gated
//! promotion with `--notify` swaps the policy at a tick boundary, a policy signed with a
//! foreign key and a tampered one are refused with the reason reported while the promoted
//! policy keeps running, `joyra robot rollback --notify` returns to the previous policy, and no tick
//! is missed or repeated throughout. The robot is SIGKILLed at the end; everything it wrote
//! lives in a temporary directory, so a rerun starts clean.

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use joyra_deploy::runtime::cli::notify_promote;
use joyra_deploy::runtime::robot::{query_status, RobotLink, RobotStatus, DEFAULT_NAMESPACE};

const JOYRA: &str = env!("CARGO_BIN_EXE_joyra");
const ROBOT: &str = "r1";

/// Kills the robot (SIGKILL) however the test ends.
struct Robot(Child);

impl Drop for Robot {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Runs `joyra ARGS` in `cwd` to completion; returns its stdout, failing with its stderr.
fn joyra(cwd: &Path, args: &[&str]) -> String {
    let out = Command::new(JOYRA)
        .args(args)
        .current_dir(cwd)
        .env("RUST_LOG", "info,zenoh=error")
        .output()
        .expect("run joyra");
    assert!(
        out.status.success(),
        "joyra {args:?} failed: {}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// `joyra policy init OUT`; returns the digest it prints.
fn policy_init(cwd: &Path, out: &Path, key: &Path, seed: u64) -> String {
    let s = joyra(
        cwd,
        &[
            "policy-init",
            out.to_str().expect("utf-8 path"),
            "--signing-key",
            key.to_str().expect("utf-8 path"),
            "--config",
            "tiny",
            "--seed",
            &seed.to_string(),
        ],
    );
    let digest = s
        .split_whitespace()
        .last()
        .expect("policy-init prints the digest")
        .to_string();
    assert_eq!(digest.len(), 64, "{s}");
    digest
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .expect("bind an ephemeral port")
        .local_addr()
        .expect("local addr")
        .port()
}

/// Polls the robot's status until `done` holds (or fails after `secs`).
fn wait_for(
    endpoint: &str,
    secs: u64,
    what: &str,
    log: &Path,
    done: impl Fn(&RobotStatus) -> bool,
) -> RobotStatus {
    let until = Instant::now() + Duration::from_secs(secs);
    let mut last = None;
    while Instant::now() < until {
        match query_status(ROBOT, endpoint) {
            Ok(s) if done(&s) => return s,
            Ok(s) => last = Some(format!("{s:?}")),
            Err(e) => last = Some(e),
        }
        std::thread::sleep(Duration::from_millis(250));
    }
    panic!(
        "timed out waiting for {what}; last status {last:?}\nrobot log:\n{}",
        std::fs::read_to_string(log).unwrap_or_default()
    );
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).expect("mkdir");
    for e in std::fs::read_dir(from).expect("read_dir") {
        let e = e.expect("entry");
        std::fs::copy(e.path(), to.join(e.file_name())).expect("copy");
    }
}

fn promote_args<'a>(policy: &'a str, key: &'a str, root: &'a str) -> Vec<&'a str> {
    vec![
        "promote",
        policy,
        "--key",
        key,
        "--robot",
        ROBOT,
        "--tasks",
        "mouse",
        "--trials",
        "1",
        "--max-ticks",
        "8",
        "--no-record",
        "--out",
        root,
        "--promotions",
        "promotions",
    ]
}

fn assert_contiguous(s: &RobotStatus) {
    assert_eq!(s.tick_gaps, 0, "a tick was missed or repeated: {s:?}");
    assert!(
        s.swap_log.windows(2).all(|w| w[0].tick < w[1].tick),
        "swaps in tick order: {s:?}"
    );
}

#[test]
fn a_robot_process_swaps_refuses_and_rolls_back_over_zenoh() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let root = tmp.path();
    let s = |p: &Path| -> String { p.to_str().expect("utf-8 path").to_string() };

    // Keys and policies: A and B signed with k1, C with k2, D a tampered copy of B.
    joyra(root, &["keys", "generate", "--out", "k1"]);
    joyra(root, &["keys", "generate", "--out", "k2"]);
    use joyra_checkpoint::signing::{PUBLIC_KEY_FILE, SECRET_KEY_FILE};
    let (sk1, pk1) = (
        root.join("k1").join(SECRET_KEY_FILE),
        root.join("k1").join(PUBLIC_KEY_FILE),
    );
    let sk2 = root.join("k2").join(SECRET_KEY_FILE);
    let (a, b, c, d) = (
        root.join("A"),
        root.join("B"),
        root.join("C"),
        root.join("D"),
    );
    let da = policy_init(root, &a, &sk1, 1);
    let db = policy_init(root, &b, &sk1, 2);
    let dc = policy_init(root, &c, &sk2, 3);
    assert!(da != db && db != dc, "three different policies");
    copy_dir(&b, &d);
    let w = d.join("weights.safetensors");
    let mut bytes = std::fs::read(&w).expect("weights");
    let mid = bytes.len() / 2 + 7;
    bytes[mid] ^= 0x10;
    std::fs::write(&w, bytes).expect("write tampered weights");

    // The robot process, on A.
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let log = root.join("robot.log");
    let robot = Robot(
        Command::new(JOYRA)
            .args([
                "robot", "--sim", "g1", "--name", ROBOT, "--listen", &endpoint,
            ])
            .args(["--policy", &s(&a), "--key", &s(&pk1), "--max-ticks", "60"])
            .args(["--cache-dir", &s(&root.join("cache"))])
            .current_dir(root)
            .env("RUST_LOG", "info,zenoh=error")
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&log).expect("log file"))
            .spawn()
            .expect("spawn joyra robot"),
    );
    let up = wait_for(&endpoint, 30, "the robot to run A", &log, |st| st.ticks > 0);
    assert_eq!(up.digest, da);
    assert!(up.swap_log.is_empty() && up.refusals.is_empty(), "{up:?}");

    // A is the promoted policy of record; B goes through the gate and is notified.
    let (pk, r) = (s(&pk1), s(&root.join("eval")));
    joyra(root, &promote_args(&s(&a), &pk, &r));
    let bs = s(&b);
    let mut args = promote_args(&bs, &pk, &r);
    let sk1s = s(&sk1);
    args.extend(["--notify", &endpoint, "--signing-key", &sk1s]);
    let out = joyra(root, &args);
    assert!(out.contains("PROMOTED"), "{out}");
    let on_b = wait_for(&endpoint, 20, "the swap to B", &log, |st| st.digest == db);
    assert_eq!(on_b.swap_log.len(), 1, "{on_b:?}");
    assert_eq!(on_b.swap_log[0].digest, db);
    assert!(on_b.swap_log[0].tick > up.ticks - 1, "swapped after start");
    assert_contiguous(&on_b);

    // C (foreign key) and D (tampered): refused with the reason, B keeps running.
    let link = RobotLink {
        namespace: DEFAULT_NAMESPACE.into(),
        name: ROBOT.into(),
        connect: endpoint.clone(),
        zenoh_config: None,
        signing_key: joyra_checkpoint::signing::load_signing_key(&sk1).expect("k1"),
    };
    notify_promote(&link, &c).expect("notify C");
    notify_promote(&link, &d).expect("notify D");
    let refused = wait_for(&endpoint, 20, "two refusals", &log, |st| {
        st.refusals.len() >= 2
    });
    assert_eq!(refused.refusals.len(), 2, "{refused:?}");
    assert_eq!(refused.digest, db, "B keeps running");
    assert_eq!(refused.swap_log.len(), 1, "no swap for a refused policy");
    assert!(refused.ticks > on_b.ticks, "the loop kept ticking");
    let why = |dir: &Path| -> String {
        let name = s(dir);
        let mut hits = refused
            .refusals
            .iter()
            .filter(|r| r.contains(&format!("policy {name}:")));
        let r = hits
            .next()
            .unwrap_or_else(|| panic!("no refusal names {name}: {refused:?}"));
        assert!(hits.next().is_none(), "one refusal each: {refused:?}");
        r.clone()
    };
    let (why_c, why_d) = (why(&c), why(&d));
    assert!(
        why_c.contains("signature refused") && why_c.contains("trusted key"),
        "the foreign key is named: {why_c}"
    );
    assert!(
        why_d.contains("weights.safetensors") && why_d.contains("tampered"),
        "the tampered file is named: {why_d}"
    );
    let text = std::fs::read_to_string(&log).expect("robot log");
    assert_eq!(
        text.matches("promotion refused; the old policy keeps running")
            .count(),
        2,
        "{text}"
    );
    let still = query_status(ROBOT, &endpoint).expect("status");
    assert_eq!(still.digest, db);

    // Rollback: back to A, at a tick boundary.
    let out = joyra(
        root,
        &[
            "rollback",
            "--robot",
            ROBOT,
            "--promotions",
            "promotions",
            "--notify",
            &endpoint,
            "--signing-key",
            &sk1s,
        ],
    );
    assert!(out.contains(ROBOT), "{out}");
    let back = wait_for(&endpoint, 20, "the rollback to A", &log, |st| {
        st.digest == da
    });
    assert_eq!(back.swap_log.len(), 2, "{back:?}");
    assert_eq!(back.swap_log[1].digest, da);
    assert_contiguous(&back);
    assert!(
        back.episode >= 1,
        "episodes rolled over while running: {back:?}"
    );

    // SIGKILL; the port is free again for the next run.
    drop(robot);
    assert!(
        query_status(ROBOT, &endpoint).is_err(),
        "nothing answers after the kill"
    );
}
