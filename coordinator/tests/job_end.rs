//! A job that ends with its own evaluation and promotion (`joyra train --local` with the spec's
//! `[evaluation]` and `[promotion]`, `--robot NAME`): the final checkpoint is exported as a
//! signed policy, evaluated on the sim G1 through the robot's control loop, gated, promoted
//! and the decision logged; a spec without `[evaluation]` ends with none. A cluster job
//! (`joyra coordinator --robot NAME` and a model worker) ends the same way, on the
//! coordinator, with the outcome in its journal.

mod common;

use joyra_coordinator::job_end::{self, JobEndOptions};
use joyra_coordinator::local::{train_local, LocalOptions};
use joyra_coordinator::quickstart::local_runner;
use joyra_coordinator::spec::Job;
use joyra_deploy::quickstart::{generate_data, job_spec};

#[test]
fn a_job_ends_with_its_evaluation_and_gated_promotion() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let data = tmp.path().join("data");
    generate_data(&data, true, 3).expect("data");
    let spec_path = tmp.path().join("job.toml");
    let spec = job_spec(&data, &tmp.path().join("run"), true, 3);
    let with_eval = format!(
        "{spec}\n[evaluation]\ntasks = [\"mouse\"]\ntrials = 1\nsetting = \"easy\"\nseed = 5\n"
    );
    std::fs::write(&spec_path, &with_eval).expect("write spec");
    let status = train_local(
        &spec_path,
        LocalOptions {
            state_dir: None,
            runner: local_runner(),
            progress: false,
        },
    )
    .expect("train");
    let ckpt = status.last_checkpoint.expect("a final checkpoint");
    let job = Job::load(&spec_path).expect("spec");
    let opts = JobEndOptions {
        robot: Some("g1-test".into()),
        replan_every: Some(8),
        jobs: 1,
        ..JobEndOptions::default()
    };
    let s = job_end::run(&job, &ckpt, &opts)
        .expect("job end")
        .expect("the spec asks for an evaluation");
    assert!(s.policy_dir.join("policy.json").exists());
    let results: serde_json::Value = serde_json::from_slice(
        &std::fs::read(s.report_dir.join("results.json")).expect("results.json"),
    )
    .expect("json");
    assert_eq!(results["tasks"][0]["task"], "mouse");
    assert_eq!(results["trials"], 1);
    assert_eq!(results["seed"], 5);
    assert_eq!(s.promoted, Some(true), "the spec's open gate passes");
    let log = std::fs::read_to_string(job.run_dir.join("promotions/g1-test.decisions.jsonl"))
        .expect("the decision is logged");
    assert_eq!(log.lines().count(), 1);
    assert!(job.run_dir.join("keys/joyra-signing.key").exists());

    // Without a robot: evaluation only, no decision.
    let opts = JobEndOptions {
        replan_every: Some(8),
        jobs: 1,
        ..JobEndOptions::default()
    };
    let again = job_end::run(&job, &ckpt, &opts)
        .expect("job end")
        .expect("eval");
    assert_eq!(again.promoted, None);

    // A spec without `[evaluation]` ends with nothing to do.
    std::fs::write(&spec_path, &spec).expect("write spec");
    let job = Job::load(&spec_path).expect("spec");
    assert!(job_end::run(&job, &ckpt, &opts).expect("job end").is_none());
}

#[test]
fn a_cluster_job_ends_with_its_evaluation_on_the_coordinator() {
    let mut w = common::World::new("clusterend");
    let data = w.path().join("data");
    generate_data(&data, true, 3).expect("data");
    let spec = job_spec(&data, &w.path().join("run"), true, 3);
    let spec_path = w.path().join("job.toml");
    std::fs::write(
        &spec_path,
        format!(
            "{spec}\n[evaluation]\ntasks = [\"mouse\"]\ntrials = 1\nsetting = \"easy\"\nseed = 5\n"
        ),
    )
    .expect("write spec");
    w.coordinator_with(&["--robot", "g1-test"]);
    w.model_worker("w0");
    let job = w.submit(&spec_path);
    let s = w.wait_for(&job, "success", std::time::Duration::from_secs(120), |s| {
        s.state.is_terminal()
    });
    assert_eq!(s.state, joyra_wire::JobState::Succeeded, "{s:?}");
    let start = std::time::Instant::now();
    let logs = loop {
        let logs = w.logs(&job);
        if logs.contains("evaluation") && !logs.trim_end().ends_with("robot g1-test") {
            break logs;
        }
        if start.elapsed() > std::time::Duration::from_secs(120) {
            w.dump_logs();
            panic!("no evaluation journalled:\n{logs}");
        }
        std::thread::sleep(std::time::Duration::from_millis(200));
    };
    assert!(
        logs.contains("evaluating the final checkpoint on the coordinator, then the promotion gate for robot g1-test"),
        "{logs}"
    );
    assert!(
        logs.contains("% average success; report")
            && logs.contains("promotion: passed the gate, promoted"),
        "{logs}"
    );
    let decisions = s.run_dir.join("promotions/g1-test.decisions.jsonl");
    assert!(decisions.exists(), "{}", decisions.display());
}
