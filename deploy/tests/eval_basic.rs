//! Evaluation: the same seed and policy give the same results, whatever the worker count;
//! the report (JSON, Markdown table, SVG chart) and the MCAP recordings are written and read
//! back; promotion gates, logs every decision and rolls back.

use std::path::PathBuf;

use joyra_checkpoint::signing::{generate_keypair, load_signing_key, load_verifying_key};
use joyra_deploy::eval::{self, report, EvalOptions};
use joyra_deploy::promote::{self, Gate};
use joyra_deploy::runtime::initial_policy;
use joyra_deploy::sim::tasks::{Setting, Task};
use joyra_model::action_space::Embodiment;
use joyra_sampler::mcap_io::EpisodeFile;

struct Fixture {
    _tmp: tempfile::TempDir,
    root: PathBuf,
    key: ed25519_dalek::VerifyingKey,
    sk: ed25519_dalek::SigningKey,
}

fn fixture() -> Fixture {
    let tmp = tempfile::tempdir().expect("tempdir");
    let root = tmp.path().to_path_buf();
    let keys = generate_keypair(&root.join("keys")).expect("keys");
    Fixture {
        sk: load_signing_key(&keys.secret_path).expect("sk"),
        key: load_verifying_key(&keys.public_path).expect("pk"),
        _tmp: tmp,
        root,
    }
}

fn opts(seed: u64, jobs: usize, record: Option<PathBuf>) -> EvalOptions {
    let mut o = EvalOptions::new(Setting::Easy, seed);
    o.tasks = vec![Task::Mouse, Task::Remedy];
    o.trials = 2;
    o.max_ticks = Some(24);
    o.jobs = jobs;
    o.record_dir = record;
    o
}

#[test]
fn evaluation_is_deterministic_and_writes_its_report() {
    let f = fixture();
    let p = f.root.join("policy");
    initial_policy(&p, "tiny", 7, &[Embodiment::G1Gripper], &f.sk).expect("export");
    let rec = f.root.join("rollouts");
    let (r1, t1) = eval::evaluate(&p, &f.key, &opts(11, 1, Some(rec.clone()))).expect("eval 1");
    let (r2, _) = eval::evaluate(&p, &f.key, &opts(11, 2, None)).expect("eval 2");
    assert_eq!(r1, r2, "same seed and policy, 1 or 2 workers: same results");
    assert_eq!(r1.tasks.len(), 2);
    for t in &r1.tasks {
        assert_eq!(t.trials.len(), 2);
        for tr in &t.trials {
            assert!(!t.skipped_seeds.contains(&tr.seed));
            assert!(tr.ticks <= 24 && tr.ticks > 0);
        }
    }
    assert_eq!(
        t1.ticks,
        r1.tasks
            .iter()
            .flat_map(|t| &t.trials)
            .map(|t| t.ticks)
            .sum::<u64>()
    );
    // Without starting noise the same trials run and the scale is reported; a negative
    // scale is refused before any trial.
    let mut o = opts(11, 1, None);
    o.noise_scale = Some(0.0);
    let (r0, _) = eval::evaluate(&p, &f.key, &o).expect("eval without noise");
    assert_eq!(r0.noise_scale, 0.0);
    let seeds = |r: &eval::EvalResults| -> Vec<u64> {
        r.tasks
            .iter()
            .flat_map(|t| &t.trials)
            .map(|t| t.seed)
            .collect()
    };
    assert_eq!(seeds(&r0), seeds(&r1));
    o.noise_scale = Some(-1.0);
    let err = eval::evaluate(&p, &f.key, &o).expect_err("negative scale");
    assert!(err.to_string().contains("noise_scale"), "{err}");
    // Another seed gives other scenes.
    let (r3, _) = eval::evaluate(&p, &f.key, &opts(12, 1, None)).expect("eval 3");
    assert_ne!(
        r1.tasks[0]
            .trials
            .iter()
            .map(|t| t.seed)
            .collect::<Vec<_>>(),
        r3.tasks[0]
            .trials
            .iter()
            .map(|t| t.seed)
            .collect::<Vec<_>>()
    );

    let out = f.root.join("report");
    let paths = report::write_report(&out, &r1, &t1).expect("report");
    let back: eval::EvalResults =
        serde_json::from_slice(&std::fs::read(&paths.json).expect("json")).expect("parse");
    assert_eq!(back, r1);
    // Reports written before the starting-noise scale existed read as scale 1.
    assert_eq!(r1.noise_scale, 1.0);
    let mut old = serde_json::to_value(&r1).expect("value");
    old.as_object_mut().expect("object").remove("noise_scale");
    let old: eval::EvalResults = serde_json::from_value(old).expect("old report parses");
    assert_eq!(old, r1);
    let md = std::fs::read_to_string(&paths.table).expect("md");
    assert!(
        md.contains("| Metric | Mouse Picking and Placing | Remedy Packaging | Avg. |"),
        "{md}"
    );
    assert!(md.contains("| Success (%) |"));
    assert!(md.contains("| … at the first close (cm, median) |"), "{md}");
    // How near each trial got: every trial has a distance, the table its medians.
    for tr in r1.tasks.iter().flat_map(|t| &t.trials) {
        let d = tr.closest_grasp_cm.expect("a free object to reach for");
        let s = tr.start_grasp_cm.expect("and at the start");
        assert!(d > 0.0 && d.is_finite() && d <= s, "closest {d}, start {s}");
    }
    assert!(
        md.contains("| Closest to a grasp site (cm, median) |"),
        "{md}"
    );
    assert!(md.contains("| Trials with a grasp (%) |"), "{md}");
    assert!(md.contains("| … at the start (cm, median) |"), "{md}");
    // Reports written before the distance existed read as none and no grasps.
    let mut older = serde_json::to_value(&r1).expect("value");
    for t in older["tasks"].as_array_mut().expect("tasks") {
        for tr in t["trials"].as_array_mut().expect("trials") {
            let o = tr.as_object_mut().expect("trial");
            o.remove("closest_grasp_cm");
            o.remove("grasps");
            o.remove("start_grasp_cm");
        }
    }
    let older: eval::EvalResults = serde_json::from_value(older).expect("older report parses");
    assert!(older.tasks[0].trials[0].closest_grasp_cm.is_none());
    assert!(report::markdown_table(&older).contains("| – |"));
    let svg = std::fs::read_to_string(&paths.chart).expect("svg");
    assert!(
        svg.starts_with("<svg") && svg.contains("rect"),
        "an SVG with bars"
    );

    for task in [Task::Mouse, Task::Remedy] {
        let file = EpisodeFile::open(report::recording_path(&rec, task)).expect("mcap opens");
        let eps = file.read_all().expect("read back");
        assert_eq!(eps.len(), 2);
        for (ep, tr) in eps
            .iter()
            .zip(&r1.tasks[if task == Task::Mouse { 0 } else { 1 }].trials)
        {
            assert_eq!(ep.frames.len() as u64, tr.ticks);
            assert_eq!(ep.meta.seed, tr.seed);
            assert!(ep.frames[0].images.len() >= 2, "head and wrist cameras");
        }
    }
}

#[test]
fn evaluation_refuses_a_policy_that_does_not_fit() {
    let f = fixture();
    let p = f.root.join("single");
    initial_policy(&p, "tiny", 7, &[Embodiment::SingleArmGripper], &f.sk).expect("export");
    let err = eval::evaluate(&p, &f.key, &opts(1, 1, None)).expect_err("mismatch");
    assert!(err.to_string().contains("does not fit"), "{err}");
}

#[test]
fn the_gate_promotes_refuses_logs_and_rolls_back() {
    let f = fixture();
    let a = f.root.join("pa");
    let b = f.root.join("pb");
    initial_policy(&a, "tiny", 1, &[Embodiment::G1Gripper], &f.sk).expect("a");
    initial_policy(&b, "tiny", 2, &[Embodiment::G1Gripper], &f.sk).expect("b");
    let (mut ra, _) = eval::evaluate(&a, &f.key, &opts(3, 1, None)).expect("eval a");
    let (mut rb, _) = eval::evaluate(&b, &f.key, &opts(3, 1, None)).expect("eval b");
    let dir = f.root.join("promotions");
    let gate = Gate {
        min_success: 0.0,
        beat_promoted_by: 0.1,
    };
    // Averages are set by hand to exercise the gate's arithmetic; digests stay real.
    ra.average_success = 0.4;
    let (d, rec) = promote::promote(&dir, "g1", &a, &ra, &gate).expect("promote a");
    assert!(d.passed && rec.is_some(), "{}", d.reason);
    rb.average_success = 0.45;
    let (d, rec) = promote::promote(&dir, "g1", &b, &rb, &gate).expect("gate b");
    assert!(
        !d.passed && rec.is_none(),
        "0.45 does not beat 0.4 by 0.1: {}",
        d.reason
    );
    assert_eq!(d.promoted_success, Some(0.4));
    rb.average_success = 0.6;
    let (d, _) = promote::promote(&dir, "g1", &b, &rb, &gate).expect("promote b");
    assert!(d.passed, "{}", d.reason);
    assert_eq!(
        promote::current_policy_dir(&dir, "g1").expect("cur"),
        Some(b.clone())
    );
    let strict = Gate {
        min_success: 0.9,
        beat_promoted_by: 0.0,
    };
    let (d, _) = promote::promote(&dir, "g1", &a, &ra, &strict).expect("threshold");
    assert!(!d.passed);
    assert_eq!(
        promote::decisions(&dir, "g1").expect("log").len(),
        4,
        "every decision logged"
    );
    let r = promote::rollback(&dir, "g1", "test").expect("rollback");
    assert_eq!(r.checkpoint, "pa");
    assert_eq!(
        promote::current_policy_dir(&dir, "g1").expect("cur"),
        Some(a)
    );
}

#[test]
fn a_job_can_end_with_automatic_evaluation_and_promotion() {
    let f = fixture();
    let p = f.root.join("final");
    initial_policy(&p, "tiny", 5, &[Embodiment::G1Gripper], &f.sk).expect("export");
    let gate = Gate {
        min_success: 0.0,
        beat_promoted_by: 0.0,
    };
    let auto = promote::evaluate_and_promote(
        &p,
        &f.key,
        &opts(2, 1, None),
        &f.root.join("report"),
        &f.root.join("promotions"),
        "g1",
        &gate,
        None,
    )
    .expect("auto");
    assert!(auto.decision.passed && !auto.notified);
    assert!(f.root.join("report/table.md").exists());
    // A strict gate refuses the same policy and says why.
    let strict = Gate {
        min_success: 1.01,
        beat_promoted_by: 0.0,
    };
    let auto = promote::evaluate_and_promote(
        &p,
        &f.key,
        &opts(2, 1, None),
        &f.root.join("report2"),
        &f.root.join("promotions"),
        "g1",
        &strict,
        None,
    )
    .expect("auto 2");
    assert!(!auto.decision.passed);
    assert!(
        auto.decision.reason.contains("below the threshold"),
        "{}",
        auto.decision.reason
    );
    assert_eq!(
        promote::decisions(&f.root.join("promotions"), "g1")
            .expect("log")
            .len(),
        2
    );
}

/// A policy exported with run settings `n_action_steps` and `noise_scale` is evaluated at them
/// when the options say nothing, exactly as when they name the same values; what the options
/// name wins.
#[test]
fn evaluation_runs_a_policy_at_its_own_inference_settings_unless_told_otherwise() {
    let f = fixture();
    let p = export_tiny(
        &f,
        "policy-own-settings",
        |_, run| {
            run.n_action_steps = Some(2);
            run.noise_scale = Some(0.0);
        },
        |_| {},
    );
    let mut o = opts(3, 1, None);
    o.tasks = vec![Task::Mouse];
    let (own, _) = eval::evaluate(&p, &f.key, &o).expect("the policy's settings");
    assert_eq!((own.replan_every, own.noise_scale), (2, 0.0));
    o.replan_every = Some(2);
    o.noise_scale = Some(0.0);
    let (named, _) = eval::evaluate(&p, &f.key, &o).expect("the same, named");
    assert_eq!(own, named);
    o.replan_every = Some(4);
    o.noise_scale = Some(1.0);
    let (over, _) = eval::evaluate(&p, &f.key, &o).expect("overridden");
    assert_eq!((over.replan_every, over.noise_scale), (4, 1.0));
    let closest = |r: &eval::EvalResults| -> Vec<Option<f64>> {
        r.tasks[0]
            .trials
            .iter()
            .map(|t| t.closest_grasp_cm)
            .collect()
    };
    assert_ne!(
        closest(&over),
        closest(&own),
        "the settings changed nothing: no check"
    );
}

#[test]
fn the_keypose_oracle_measures_without_changing_the_policy_and_replaces_the_readout_when_used() {
    use joyra_deploy::eval::keypose_oracle::OracleMode;
    let f = fixture();
    // A tiny policy with a pixel read-out that was never fitted: it predicts 0 everywhere, so
    // its error against the oracle is the oracle's own label, a reach of some 20 cm. A fresh
    // model's zero-initialised output layers make its chunk ignore every input: all weights
    // but the read-out's map move off their initial values.
    let p = export_tiny(
        &f,
        "policy-ridge",
        |cfg, run| {
            cfg.readouts.pixel_ridge.frames = 16;
            run.noise_scale = Some(0.0);
        },
        |vla| {
            let moved: Vec<(String, Vec<f32>)> = vla
                .params()
                .iter()
                .filter(|(n, _, _)| {
                    !n.starts_with("expert.pixel_ridge.w") && !n.ends_with("ridge.b")
                })
                .map(|(n, _, d)| {
                    let v = d
                        .iter()
                        .enumerate()
                        .map(|(i, x)| x + 0.05 * (i as f32 * 0.37 + n.len() as f32).sin())
                        .collect();
                    (n.to_string(), v)
                })
                .collect();
            for (n, v) in &moved {
                vla.params_mut().load_named(n, v).expect("load");
            }
        },
    );
    let mut o = opts(5, 1, None);
    o.tasks = vec![Task::Mouse];
    let (off, _) = eval::evaluate(&p, &f.key, &o).expect("off");
    o.keypose_oracle = OracleMode::Measure;
    let (measured, _) = eval::evaluate(&p, &f.key, &o).expect("measure");
    assert_eq!(measured.keypose_oracle.as_deref(), Some("measure"));
    for (a, b) in off.tasks[0].trials.iter().zip(&measured.tasks[0].trials) {
        assert_eq!(a.readout_error_cm, None);
        let e = b.readout_error_cm.expect("measured");
        assert!(
            (2.0..30.0).contains(&e),
            "the unfitted read-out's error {e} cm"
        );
        let mut b = b.clone();
        b.readout_error_cm = None;
        assert_eq!(*a, b, "measuring changed the rollout");
    }
    let table = report::markdown_table(&measured);
    assert!(table.contains("keypose oracle"), "{table}");
    o.keypose_oracle = OracleMode::Use;
    let (used, _) = eval::evaluate(&p, &f.key, &o).expect("use");
    // The error is still measured along the rollout; the states it is measured at moved.
    let readout = |r: &eval::EvalResults| -> Vec<Option<f64>> {
        r.tasks[0]
            .trials
            .iter()
            .map(|t| t.readout_error_cm)
            .collect()
    };
    assert!(readout(&used).iter().all(Option::is_some));
    assert_ne!(
        readout(&used),
        readout(&measured),
        "the oracle's label reached nothing"
    );
    assert!(report::markdown_table(&used).contains("not the policy's score"));
    // A policy with no read-out has nothing for the oracle to replace: refused, by name.
    let plain = f.root.join("policy-plain");
    initial_policy(&plain, "tiny", 7, &[Embodiment::G1Gripper], &f.sk).expect("export");
    let err = eval::evaluate(&plain, &f.key, &o).expect_err("no read-out");
    assert!(err.to_string().contains("pixel_ridge"), "{err}");
}

/// Exports a tiny policy with `config` applied to its model config and run settings, then
/// `weights` to its weights, at
/// `f.root/name`, signed with the fixture's key.
fn export_tiny(
    f: &Fixture,
    name: &str,
    config: impl FnOnce(
        &mut joyra_model::config::ModelConfig,
        &mut joyra_deploy::runtime::policy::RunSettings,
    ),
    weights: impl FnOnce(&mut joyra_model::vla::Vla),
) -> PathBuf {
    use joyra_deploy::runtime::plain_tokenizers;
    use joyra_deploy::runtime::policy::{export_vla, ActionSpaceSpec, ExportParts};
    use joyra_model::normalize::{EmbodimentStats, NormStats};
    let mut cfg = joyra_model::config::ModelConfig::tiny();
    let tokenizers = plain_tokenizers(cfg.flow.horizon).expect("tokenizers");
    cfg = cfg.with_vocab_size(tokenizers.vocab_size());
    let mut run = joyra_deploy::runtime::policy::RunSettings::default();
    config(&mut cfg, &mut run);
    let mut vla = joyra_model::vla::Vla::new(cfg, 5).expect("vla");
    weights(&mut vla);
    let mut norm = NormStats::new();
    norm.insert(Embodiment::G1Gripper, EmbodimentStats::default());
    let p = f.root.join(name);
    export_vla(
        &p,
        &vla,
        &ExportParts {
            norm: &norm,
            tokenizers: &tokenizers,
            action_space: &ActionSpaceSpec::unified(&[Embodiment::G1Gripper]),
            source_checkpoint: "test",
            source_manifest_sha256: &"0".repeat(64),
            run_settings: &run,
            training_seeds: &joyra_sampler::splits::SeedRanges::new(),
        },
        &f.sk,
    )
    .expect("export");
    p
}
