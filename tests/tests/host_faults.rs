//! Faults across simulated hosts with the real `tiny` model and the real binaries: SIGTERM
//! of a worker and of the coordinator (preemption: finish the step, commit, exit 0), a
//! host's link going down mid-stage, and coming back (its worker rejoins at the next
//! checkpoint), and a slow host (a `tc tbf` rate limit on its link: the coordinator names its
//! worker as the straggler in `joyra job status`), and high latency (a delaying TCP proxy
//! of the test crate between a host and the coordinator's router). Each ends in a finished job whose final parameters equal one uninterrupted
//! worker's (`joyra train --local`) bit for bit.
//!
//! New fault tests across hosts go here; plain training across hosts in `across_hosts.rs`.

use std::sync::OnceLock;
use std::time::{Duration, Instant};

use joyra_checkpoint::Store;
use joyra_tests::cluster::{
    differing_values, final_checkpoint, model_bits, model_spec_batch, model_spec_text,
    one_at_a_time, reference_bits, shared_data, Cluster, TensorBits,
};
use joyra_wire::JobState;

/// Steps per stage (checkpoints every 2).
const STEPS: u64 = 6;
/// Micro-batches per global batch.
const MICRO: u32 = 2;

/// The spec of this file's jobs: W = 2 wanted, 1 required, a 10 s collective deadline.
fn spec() -> String {
    model_spec_text("faults", shared_data(), STEPS, 2, MICRO, 10_000)
}

/// Steps per stage of the link-back and worker-SIGTERM tests: long enough at W = 1 for the
/// host's worker to reconnect before the job ends, and for a SIGTERM to land mid-stage.
const LONG_STEPS: u64 = 300;

/// The link-back test's spec: [`spec`] with [`LONG_STEPS`] steps a stage.
fn long_spec() -> String {
    model_spec_text("faults", shared_data(), LONG_STEPS, 2, MICRO, 10_000)
}

/// W = 1's final tensors, computed once for the file's tests.
fn reference() -> &'static Vec<TensorBits> {
    static REF: OnceLock<Vec<TensorBits>> = OnceLock::new();
    REF.get_or_init(|| {
        let c = Cluster::new("fault-ref", 1);
        reference_bits(&c.hosts, &spec())
    })
}

/// W = 1's final tensors of [`long_spec`].
fn long_reference() -> &'static Vec<TensorBits> {
    static REF: OnceLock<Vec<TensorBits>> = OnceLock::new();
    REF.get_or_init(|| {
        let c = Cluster::new("fault-ref-long", 1);
        reference_bits(&c.hosts, &long_spec())
    })
}

/// A coordinator on host 0 and peer-mode workers `w1` (host 1, rank 0) and `w2` (host 2,
/// rank 1), the job submitted; returns the cluster, the job and its directory.
fn two_host_job(test: &str) -> (Cluster, String, std::path::PathBuf) {
    two_host_job_of(test, &spec())
}

/// [`two_host_job`] of `spec`.
fn two_host_job_of(test: &str, spec: &str) -> (Cluster, String, std::path::PathBuf) {
    let mut c = Cluster::new(test, 3);
    c.coordinator(&[]);
    c.peer_worker(1, "w1");
    c.peer_worker(2, "w2");
    c.wait_joined(&["w1", "w2"]);
    let (job, dir) = c.submit(test, spec);
    (c, job, dir)
}

/// Waits for a verified checkpoint of `stage` past step `after` under the job's run dir.
fn wait_checkpoint(c: &Cluster, dir: &std::path::Path, stage: u8, after: u64) {
    let start = Instant::now();
    loop {
        let hit = std::fs::read_dir(dir.join("run/checkpoints"))
            .ok()
            .and_then(|mut d| d.next())
            .and_then(|e| e.ok())
            .and_then(|e| Store::open(e.path().join(format!("stage{stage}"))).ok())
            .and_then(|s| s.latest_valid().ok().flatten())
            .and_then(|(id, _)| {
                id.as_str()
                    .strip_prefix(&format!("s{stage}-"))?
                    .parse::<u64>()
                    .ok()
            })
            .is_some_and(|step| step > after);
        if hit {
            return;
        }
        if start.elapsed() > Duration::from_secs(120) {
            c.hosts.dump_logs(60);
            panic!("no stage-{stage} checkpoint past step {after} within 120 s");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Waits for the job's end, which must be a success, and compares with the reference.
fn finish_equal(c: &Cluster, job: &str, dir: &std::path::Path, what: &str) -> String {
    finish_equal_to(c, job, dir, what, reference())
}

/// [`finish_equal`] against `want`.
fn finish_equal_to(
    c: &Cluster,
    job: &str,
    dir: &std::path::Path,
    what: &str,
    want: &[TensorBits],
) -> String {
    let s = c.wait_for(job, "the job's end", Duration::from_secs(180), |s| {
        s.state.is_terminal()
    });
    let logs = c.logs(job);
    if s.state != JobState::Succeeded {
        c.hosts.dump_logs(60);
        panic!("{what}: the job ended {s:?}\n{logs}");
    }
    let got = model_bits(&final_checkpoint(&dir.join("run")));
    let diff = differing_values(&got, want);
    if diff != 0 {
        c.hosts.dump_logs(40);
        panic!("{what}: {diff} values differ from W = 1\n{logs}");
    }
    logs
}

#[test]
fn sigterm_of_a_worker_commits_exits_zero_and_the_job_resumes_with_the_same_bits() {
    let _machine = one_at_a_time();
    // The long stages: with 6 steps a stage the SIGTERM could land between two stages (the
    // tiny model's steps take milliseconds), where the agent rightly leaves without a commit.
    long_reference();
    let (mut c, job, dir) = two_host_job_of("sigterm-worker", &long_spec());
    wait_checkpoint(&c, &dir, 1, 2);
    // Rank 1 goes: any rank can commit (every rank holds the same state).
    c.hosts.signal("w2", "TERM");
    let t = Instant::now();
    let status = c.hosts.wait_exit("w2", Duration::from_secs(30));
    let log = c.hosts.log("w2");
    assert!(
        status.is_some_and(|s| s.success()),
        "w2 exited {status:?} within 30 s of SIGTERM:\n{log}"
    );
    assert!(log.contains("preempted"), "w2 said what it did:\n{log}");
    eprintln!("w2 left {:?} after SIGTERM", t.elapsed());
    let logs = finish_equal_to(&c, &job, &dir, "SIGTERM of w2", long_reference());
    // w2 said so to the coordinator before it left: its session's close flushed the report.
    assert!(
        logs.lines()
            .any(|l| l.contains("[w2 rank 1") && l.contains("] preempted")),
        "the job's log carries w2's preemption:\n{logs}"
    );
}

#[test]
fn sigterm_of_the_coordinator_exits_zero_and_a_restarted_one_finishes_the_job() {
    let _machine = one_at_a_time();
    let (mut c, job, dir) = two_host_job("sigterm-coord");
    wait_checkpoint(&c, &dir, 1, 0);
    c.hosts.signal("coordinator", "TERM");
    let status = c.hosts.wait_exit("coordinator", Duration::from_secs(30));
    assert!(
        status.is_some_and(|s| s.success()),
        "the coordinator exited {status:?} within 30 s of SIGTERM:\n{}",
        c.hosts.log("coordinator")
    );
    c.coordinator(&[]);
    finish_equal(&c, &job, &dir, "SIGTERM of the coordinator");
}

#[test]
fn a_host_whose_link_goes_down_mid_stage_is_dropped_and_the_job_ends_with_the_same_bits() {
    let _machine = one_at_a_time();
    let (c, job, dir) = two_host_job("link-down");
    wait_checkpoint(&c, &dir, 2, 0);
    let t = Instant::now();
    c.hosts.set_link(2, false);
    let logs = finish_equal(&c, &job, &dir, "link down");
    eprintln!(
        "finished {:?} after the link went down\n{logs}",
        t.elapsed()
    );
    assert!(
        logs.contains("re-forming") && logs.contains("ranks [\"w1\"]"),
        "the loss was seen and the group re-formed without w2:\n{logs}"
    );
}

#[test]
fn a_host_whose_link_comes_back_rejoins_at_a_checkpoint_and_the_bits_stay_the_same() {
    let _machine = one_at_a_time();
    long_reference();
    let (c, job, dir) = two_host_job_of("link-back", &long_spec());
    wait_checkpoint(&c, &dir, 1, 0);
    c.hosts.set_link(2, false);
    let t = Instant::now();
    let alone = "ranks [\"w1\"]";
    c.wait_for(&job, "a group without w2", Duration::from_secs(60), |s| {
        s.state == JobState::Running && s.message.contains("running") && {
            let logs = c.logs(&job);
            logs.contains(alone)
        }
    });
    let dropped = t.elapsed();
    c.hosts.set_link(2, true);
    let t = Instant::now();
    let logs = finish_equal_to(&c, &job, &dir, "link back", long_reference());
    let both = "ranks [\"w1\", \"w2\"]";
    // A group with both after the one without w2: w2 rejoined at a checkpoint or a stage's
    // start. (Its first step there can still time out while zenoh re-links the two hosts, and
    // the group re-forms without it again; the bits hold either way.)
    let back = logs
        .find(alone)
        .and_then(|at| logs[at..].find(both))
        .is_some();
    eprintln!(
        "w2 dropped {dropped:?} after its link went down; the job ended {:?} after it came \
         back\n{logs}",
        t.elapsed()
    );
    assert!(
        back,
        "w2 rejoined the group after its link came back:\n{logs}"
    );
    let at = if logs.contains("scaling up from 1 to 2") {
        "a checkpoint"
    } else {
        "a stage's start"
    };
    eprintln!("w2 rejoined at {at}");
}

/// The slow-host test's spec: W = 3 (one worker on each of three hosts), a global batch of
/// 12 in 6 micro-batches (two a rank).
fn slow_spec() -> String {
    model_spec_batch("slow", shared_data(), 8, 3, (12, 6), 20_000)
}

#[test]
fn a_slow_host_is_named_the_straggler_and_the_job_ends_with_the_same_bits() {
    let _machine = one_at_a_time();
    let want = {
        let c = Cluster::new("slow-ref", 1);
        reference_bits(&c.hosts, &slow_spec())
    };
    let mut c = Cluster::new("slow-host", 4);
    c.coordinator(&[]);
    for h in 1..=3 {
        c.peer_worker(h, &format!("w{h}"));
    }
    c.wait_joined(&["w1", "w2", "w3"]);
    // Host 3 sends at 16 Mbit/s; the others at the veth's speed.
    c.hosts.limit_rate(3, "16mbit");
    let t = Instant::now();
    let (job, dir) = c.submit("slow-host", &slow_spec());
    let s = c.wait_for(
        &job,
        "a straggler in the status",
        Duration::from_secs(120),
        |s| s.message.contains("straggler") || s.state.is_terminal(),
    );
    eprintln!("{:?} after submission: {}", t.elapsed(), s.message);
    let busy: Vec<String> = std::fs::read_to_string(dir.join("run/metrics.jsonl"))
        .unwrap_or_default()
        .lines()
        .filter_map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).ok()?;
            Some(format!(
                "{} {}",
                v.pointer("/rank_busy_ms")?,
                v.pointer("/rank_delay_ms")?
            ))
        })
        .collect();
    assert!(
        s.message.contains("straggler: w3 (rank 2, host h3)"),
        "the status names w3 on h3: {s:?}\nbusy ms by step: {busy:?}"
    );
    let logs = finish_equal_to(&c, &job, &dir, "slow host", &want);
    eprintln!(
        "slow host: the job ended {:?} after submission",
        t.elapsed()
    );
    assert!(
        logs.contains("straggler: w3"),
        "the job's log names the straggler:\n{logs}"
    );
}

/// The delaying proxy (`tests/src/bin/joyra-delay-proxy.rs`).
const PROXY: &str = env!("CARGO_BIN_EXE_joyra-delay-proxy");

#[test]
fn a_high_latency_link_slows_the_job_but_the_bits_stay_the_same() {
    let _machine = one_at_a_time();
    let mut c = Cluster::new("latency", 3);
    c.coordinator(&["--mode", "router"]);
    // Host 2 reaches the router only through a proxy on host 0 that delays every byte by
    // 25 ms each way (a 50 ms round trip); host 1 connects directly.
    let h0 = c.hosts.host(0).addr;
    let proxied = format!("{h0}:7449");
    let upstream = format!("{h0}:{}", joyra_tests::cluster::COORDINATOR_PORT);
    c.hosts.spawn(
        0,
        "proxy",
        std::path::Path::new(PROXY),
        &[&proxied, &upstream, "25"],
    );
    // It logs only failures (a bind error exits it); clients retry their connect anyway.
    std::thread::sleep(Duration::from_millis(300));
    let proxy_log = c.hosts.log("proxy");
    assert!(proxy_log.is_empty(), "the proxy failed: {proxy_log}");
    c.worker_with(1, "w1", &["--mode", "client"]);
    let via = format!("tcp/{proxied}");
    let (ep, host) = (via.as_str(), c.hosts.host(2).name.clone());
    let args = [
        "worker",
        "--connect",
        ep,
        "--id",
        "w2",
        "--host",
        &host,
        "--mode",
        "client",
    ];
    c.hosts
        .spawn(2, "w2", &joyra_tests::cluster::joyra_bin(), &args);
    c.wait_joined(&["w1", "w2"]);
    reference();
    let t = Instant::now();
    let (job, dir) = c.submit("latency", &spec());
    let logs = finish_equal(&c, &job, &dir, "high latency");
    eprintln!(
        "high latency (50 ms round trip for w2): the job took {:?}",
        t.elapsed()
    );
    let reforms = logs.matches("re-forming").count();
    eprintln!("high latency: {reforms} re-form(s)");
    assert!(
        logs.contains("stage 3 generation") && logs.contains("ranks [\"w1\", \"w2\"]"),
        "both workers trained through the delay:\n{logs}"
    );
}
