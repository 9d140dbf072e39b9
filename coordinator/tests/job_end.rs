//! A job that ends with its own evaluation and promotion (`joyra train --local` with the spec's
//! `[evaluation]` and `[promotion]`, `--robot NAME`): the final checkpoint is exported as a
//! signed policy, evaluated on the sim G1 through the robot's control loop, gated, promoted
//! and the decision logged; a spec without `[evaluation]` ends with none.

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
