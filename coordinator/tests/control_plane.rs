//! The coordinator's control plane with real processes on real transports: a `joyra
//! coordinator`, `joyra worker` processes (the synthetic training loop) and the `joyra`
//! clients, over zenoh on loopback TCP, each test in its own key namespace and temp dir.
//!
//! New tests of the service go here; tests of one module go in that module.

mod common;

use std::process::Command;
use std::time::Duration;

use common::{final_params, reference_params, World, JOYRA};
use joyra_wire::JobState;

#[test]
fn submit_status_cancel_and_logs_between_processes() {
    let (w, _, job) = World::with_long_job("long");
    let s = w.wait_for(&job, "running", Duration::from_secs(30), |s| {
        s.state == JobState::Running && s.step >= 1
    });
    assert_eq!(s.workers, vec!["w0".to_string()]);
    let out = w.client(&["cancel", &job]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("cancelled"));
    let s = w.status(&job);
    assert_eq!(s.state, JobState::Cancelled);
    let logs = w.logs(&job);
    assert!(
        logs.contains("submitted") && logs.contains("cancelled"),
        "{logs}"
    );
    // The cancel reached the worker as a stop: it let go of the run and takes the next job.
    let next = w.submit(&w.spec("next", 1, 2, 1, 1));
    let s = w.wait_for(&next, "the next job on w0", Duration::from_secs(30), |s| {
        s.state.is_terminal()
    });
    assert_eq!(s.state, JobState::Succeeded, "{s:?}");
    let worker_log = w.process_log("w0");
    assert!(
        worker_log.contains("stopping") && worker_log.contains("job cancelled"),
        "{worker_log}"
    );
    // An unknown job is a clear error, not a hang.
    let out = w.client(&["status", "nope-9"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("no job nope-9"));
}

#[test]
fn a_bad_spec_is_refused_naming_the_key() {
    let w = World::new("badspec");
    let spec = w.spec("bad", 2, 5, 1, 1);
    let text = std::fs::read_to_string(&spec).expect("read");
    // The second stage's mixture gets a misspelt key.
    let idx = text.rfind("mixture = { weights").expect("a mixture");
    let bad = format!("{}mixture = {{ wieght = {{ sim = 1.0 }} }}\n", &text[..idx]);
    std::fs::write(&spec, bad).expect("write");
    let out = Command::new(JOYRA)
        .args(["validate", spec.to_str().expect("utf-8")])
        .output()
        .expect("run");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("stages[1].mixture.wieght"), "{err}");
}

#[test]
fn a_coordinator_killed_mid_job_is_restarted_and_finishes_it() {
    let mut w = World::new("restart");
    w.coordinator();
    w.worker("w0", 60);
    let spec = w.spec("restart", 2, 12, 1, 1);
    let job = w.submit(&spec);
    w.wait_for(&job, "a checkpoint", Duration::from_secs(60), |s| {
        s.state == JobState::Running && s.last_checkpoint.is_some()
    });
    w.kill("coordinator");
    std::thread::sleep(Duration::from_millis(300));
    w.coordinator();
    let s = w.wait_for(&job, "success", Duration::from_secs(120), |s| {
        s.state.is_terminal()
    });
    assert_eq!(s.state, JobState::Succeeded, "{s:?}");
    assert_eq!(s.stage, 2);
    assert_eq!(final_params(&s), reference_params(&w, &spec));
}

#[test]
fn a_worker_killed_mid_stage_is_seen_and_the_job_resumes_bit_identically() {
    let mut w = World::new("kill");
    w.coordinator();
    w.worker("w0", 50);
    w.worker("w1", 50);
    let spec = w.spec("kill", 2, 15, 2, 1);
    let job = w.submit(&spec);
    let s = w.wait_for(
        &job,
        "a checkpoint in stage 1",
        Duration::from_secs(60),
        |s| s.state == JobState::Running && s.last_checkpoint.is_some() && s.workers.len() == 2,
    );
    // Kill the rank that is not rank 0 half the time, rank 0 the other: here, rank 0.
    let victim = s.workers[0].clone();
    w.kill(&victim);
    let s = w.wait_for(&job, "success", Duration::from_secs(120), |s| {
        s.state.is_terminal()
    });
    assert_eq!(s.state, JobState::Succeeded, "{s:?}");
    let logs = w.logs(&job);
    assert!(
        logs.contains(&format!("re-forming after worker {victim} lost")),
        "the loss is seen through liveliness, not a timeout:\n{logs}"
    );
    assert!(logs.contains("stage 2 generation"), "{logs}");
    assert_eq!(final_params(&s), reference_params(&w, &spec));
}

#[test]
fn a_replacement_worker_takes_the_lost_ones_place() {
    let mut w = World::new("replace");
    w.coordinator();
    w.worker("w0", 50);
    w.worker("w1", 50);
    // Two workers wanted and two required: the group waits for a replacement.
    let spec = w.spec("replace", 1, 30, 2, 2);
    let job = w.submit(&spec);
    w.wait_for(&job, "a checkpoint", Duration::from_secs(60), |s| {
        s.state == JobState::Running && s.last_checkpoint.is_some()
    });
    w.kill("w1");
    let s = w.wait_for(&job, "re-forming", Duration::from_secs(30), |s| {
        s.state == JobState::Reforming
    });
    assert!(s.workers.is_empty(), "{s:?}");
    w.worker("w2", 50);
    let s = w.wait_for(&job, "the new group", Duration::from_secs(30), |s| {
        s.state == JobState::Running && s.workers.len() == 2
    });
    assert_eq!(s.workers, vec!["w0".to_string(), "w2".to_string()]);
    let s = w.wait_for(&job, "success", Duration::from_secs(120), |s| {
        s.state.is_terminal()
    });
    assert_eq!(s.state, JobState::Succeeded, "{s:?}");
    assert_eq!(final_params(&s), reference_params(&w, &spec));
}

#[test]
fn a_hung_worker_is_declared_lost_by_the_lease_and_the_job_goes_on() {
    let mut w = World::new("hung");
    w.coordinator();
    // 150 ms a step: 40 steps last ≈ 6 s, so that the window in which both workers are in
    // and a checkpoint exists is seen by the poll also on a loaded machine (at 40 ms the job
    // could finish before the second worker's process had joined).
    w.worker("w0", 150);
    w.worker("w1", 150);
    // Both in before the job starts: on a loaded machine a worker process can take longer to
    // start than the whole job takes.
    w.wait_log("coordinator", "worker joined", 2, Duration::from_secs(60));
    let spec = w.spec("hung", 1, 40, 2, 1);
    let job = w.submit(&spec);
    let s = w.wait_for(&job, "a checkpoint", Duration::from_secs(60), |s| {
        s.state == JobState::Running && s.last_checkpoint.is_some() && s.workers.len() == 2
    });
    // SIGSTOP of rank 0 (the rank that reports and checkpoints): the process lives and its
    // TCP connection stays open, so only the transport lease can tell it is gone.
    let victim = s.workers[0].clone();
    w.signal(&victim, "-STOP");
    let s = w.wait_for(&job, "success", Duration::from_secs(120), |s| {
        s.state.is_terminal()
    });
    w.kill(&victim);
    assert_eq!(s.state, JobState::Succeeded, "{s:?}");
    let logs = w.logs(&job);
    assert!(
        logs.contains(&format!("re-forming after worker {victim} lost")),
        "{logs}"
    );
    assert_eq!(final_params(&s), reference_params(&w, &spec));
}

/// Regression: `joyra job submit` retried after a lost reply started a second job.
#[test]
fn a_repeated_submit_is_answered_with_the_same_job_also_after_a_restart() {
    let (mut w, spec, job) = World::with_long_job("idem");
    // The retry: the same spec again, through a second client process.
    let out = w.client(&["submit", spec.to_str().expect("utf-8")]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(String::from_utf8_lossy(&out.stdout).trim(), job);
    let said = String::from_utf8_lossy(&out.stderr);
    assert!(
        said.contains(&format!("{job} was already submitted")) && said.contains("nothing new"),
        "{said}"
    );
    w.wait_for(&job, "running", Duration::from_secs(30), |s| {
        s.state == JobState::Running && s.step >= 1
    });
    // The key is journalled: a restarted coordinator answers the same.
    w.kill("coordinator");
    std::thread::sleep(Duration::from_millis(300));
    w.coordinator();
    assert_eq!(w.submit(&spec), job);
    let jobs: Vec<_> = w.statuses().into_iter().map(|s| s.job.0).collect();
    assert_eq!(jobs, vec![job.clone()], "one job only");
    // Another spec under the running job's name is refused, naming the job.
    let text = std::fs::read_to_string(&spec).expect("read spec");
    std::fs::write(&spec, text.replacen("steps = 1000", "steps = 999", 1)).expect("write");
    let out = w.client(&["submit", spec.to_str().expect("utf-8")]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("a different spec under job name \"idem\"")
            && err.contains(&format!("as {job}")),
        "{err}"
    );
    std::fs::write(&spec, &text).expect("write");
    // So is the same spec under another key while the job is unfinished.
    let out = w.client(&[
        "submit",
        spec.to_str().expect("utf-8"),
        "--idempotency-key",
        "rerun",
    ]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains(&format!("as {job}")), "{err}");
    // Once it has ended, a new key runs the spec again; the old key still names the old job.
    let out = w.client(&["cancel", &job]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let rerun = w.submit_with(&spec, &["--idempotency-key", "rerun"]);
    assert_ne!(rerun, job);
    assert_eq!(w.submit(&spec), job);
    assert_eq!(w.statuses().len(), 2);
    let logs = w.logs(&job);
    assert_eq!(
        logs.matches("a repeated submit").count(),
        3,
        "each repeat is journalled on the job:\n{logs}"
    );
}

/// A worker that could not be told to stop (its session was gone past the lease when its
/// job was cancelled) is told once it is back, and lets go of the cancelled run to take the
/// next job (it used to run the ended job to its last step).
#[test]
fn a_worker_back_from_a_partition_is_stopped_from_its_cancelled_run() {
    let (w, _, job) = World::with_long_job("loststop");
    w.wait_for(&job, "running", Duration::from_secs(30), |s| {
        s.state == JobState::Running && s.step >= 1
    });
    // A hung worker: past the transport lease (2 s) it is lost and the job re-forms.
    w.signal("w0", "-STOP");
    w.wait_for(&job, "re-forming", Duration::from_secs(30), |s| {
        s.state == JobState::Reforming
    });
    let out = w.client(&["cancel", &job]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // Back: it rejoins still running the cancelled job's stage.
    w.signal("w0", "-CONT");
    let next = w.submit(&w.spec("after", 1, 2, 1, 1));
    let s = w.wait_for(&next, "the next job on w0", Duration::from_secs(60), |s| {
        s.state.is_terminal()
    });
    assert_eq!(s.state, JobState::Succeeded, "{s:?}");
    let worker_log = w.process_log("w0");
    assert!(
        worker_log.contains(&format!("job {job} has ended")),
        "the stop came for the ended job:\n{worker_log}"
    );
}
