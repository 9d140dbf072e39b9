//! `ModelRunner` across runs: the weight average (committed, resumed, exported), a job that
//! starts from another's checkpoint (weights, statistics, tokenizers), the fitted pixel read-out
//! (once, before the first stage, carried after), config overrides, and a checkpoint that gains a
//! keyframes read-out when fine-tuned.

mod common;
use common::*;

/// The moving average of the weights (`ema_decay`): committed beside the moments, resumed bit
/// for bit, distinct from the raw weights, and what a policy export takes by default
/// (`ExportWeights::Raw` takes the raw ones).
#[test]
fn the_weight_average_is_checkpointed_resumed_and_exported() {
    use joyra_deploy::runtime::policy::{export_checkpoint_with, ExportOptions, ExportWeights};
    let t = tempfile::tempdir().expect("temp dir");
    let ema_plan = |dir: &str| {
        let mut p = plan(2, 8, 4, &t.path().join(dir));
        p.ema_decay = 0.9;
        p
    };
    let ema_of = |ckpt: &Path| -> (Vec<u32>, u64) {
        let store = Store::open(ckpt.parent().expect("store")).expect("open store");
        let id = ckpt.file_name().and_then(|n| n.to_str()).expect("id");
        let loaded = store.load(id).expect("load");
        let t = loaded
            .optim()
            .get(joyra_checkpoint::EMA_TENSOR)
            .expect("the EMA tensor");
        let updates = loaded.manifest().rng_state["ema_updates"]
            .as_u64()
            .expect("ema_updates");
        (t.data.iter().map(|v| v.to_bits()).collect(), updates)
    };
    let straight = order(ema_plan("ckpt-a"), &t.path().join("run-a"), None);
    let a = run(&straight, None).0.expect("uninterrupted run");
    let o = order(ema_plan("ckpt-b"), &t.path().join("run-b"), None);
    assert_eq!(run(&o, Some(4)).0, Err(RunError::Stopped));
    let b = run(&o, None).0.expect("resumed run");
    let (ema_a, n_a) = ema_of(&a);
    assert_eq!(n_a, 8, "one update per step");
    assert_eq!(
        (ema_a.clone(), n_a),
        ema_of(&b),
        "resumed EMA equals bit for bit"
    );
    assert_eq!(params(&a), params(&b));
    let raw: Vec<u32> = {
        let store = Store::open(a.parent().expect("store")).expect("store");
        let loaded = store.load("s2-000008").expect("load");
        let mut flat = Vec::new();
        let cfg = serde_json::from_value(loaded.manifest().model_config.clone()).expect("cfg");
        let vla = joyra_model::vla::Vla::new(cfg, 0).expect("vla");
        for (name, _, _) in vla.params().iter() {
            let t = loaded.model().get(name).expect("tensor");
            flat.extend(t.data.iter().map(|v| v.to_bits()));
        }
        flat
    };
    assert_eq!(raw.len(), ema_a.len());
    assert_ne!(raw, ema_a, "the average lags the raw weights");
    // No EMA in a plan without ema_decay.
    let plain = order(
        plan(2, 2, 0, &t.path().join("ckpt-c")),
        &t.path().join("run-c"),
        None,
    );
    let c = run(&plain, None).0.expect("plain run");
    let store = Store::open(c.parent().expect("store")).expect("store");
    assert!(store
        .load("s2-000002")
        .expect("load")
        .optim()
        .get(joyra_checkpoint::EMA_TENSOR)
        .is_err());

    let keys = joyra_checkpoint::signing::generate_keypair(&t.path().join("keys")).expect("keys");
    let sk = joyra_checkpoint::signing::load_signing_key(&keys.secret_path).expect("sk");
    let vk = joyra_checkpoint::signing::load_verifying_key(&keys.public_path).expect("vk");
    let emb = [Embodiment::G1Gripper, Embodiment::G1Dexterous];
    for (weights, want, dir) in [
        (ExportWeights::PreferEma, &ema_a, "policy-ema"),
        (ExportWeights::Raw, &raw, "policy-raw"),
    ] {
        let out = t.path().join(dir);
        let opts = ExportOptions {
            weights,
            ..ExportOptions::default()
        };
        export_checkpoint_with(&a, &out, &emb, &sk, &opts).expect("export");
        let p = joyra_checkpoint::policy::load_policy(&out, &vk).expect("load policy");
        let cfg = serde_json::from_value(p.model_config.clone()).expect("cfg");
        let vla = joyra_model::vla::Vla::new(cfg, 0).expect("vla");
        let mut got = Vec::new();
        for (name, _, _) in vla.params().iter() {
            let t = p.weights.get(name).expect("tensor");
            got.extend(t.data.iter().map(|v| v.to_bits()));
        }
        assert_eq!(&got, want, "{weights:?} exports the right weights");
        let ema = weights == ExportWeights::PreferEma;
        assert_eq!(
            p.manifest.source_checkpoint.contains("(EMA 0.9"),
            ema,
            "{}",
            p.manifest.source_checkpoint
        );
    }
    // The run settings an export may carry go into its run_settings.json, and nothing else
    // changes: the same EMA bits, and the loaded policy runs at them.
    let out = t.path().join("policy-deploy");
    let settings = joyra_deploy::runtime::policy::RunSettings {
        n_action_steps: Some(8),
        noise_scale: Some(0.0),
        gripper_gate: true,
    };
    let opts = ExportOptions {
        run_settings: settings,
        ..ExportOptions::default()
    };
    export_checkpoint_with(&a, &out, &emb, &sk, &opts).expect("export with settings");
    let p = joyra_checkpoint::policy::load_policy(&out, &vk).expect("load policy");
    let cfg: joyra_model::config::ModelConfig =
        serde_json::from_value(p.model_config.clone()).expect("cfg");
    assert_eq!(
        serde_json::from_value::<joyra_deploy::runtime::policy::RunSettings>(
            p.run_settings.clone()
        )
        .expect("run settings"),
        settings
    );
    let vla = joyra_model::vla::Vla::new(cfg, 0).expect("vla");
    let mut got = Vec::new();
    for (name, _, _) in vla.params().iter() {
        got.extend(
            p.weights
                .get(name)
                .expect("tensor")
                .data
                .iter()
                .map(|v| v.to_bits()),
        );
    }
    assert_eq!(got, ema_a, "the settings do not touch the weights");
    let policy = joyra_deploy::runtime::policy::Policy::load(&out, &vk).expect("policy");
    assert_eq!(
        (policy.n_action_steps(), policy.noise_scale()),
        (Some(8), 0.0)
    );
    let bad = ExportOptions {
        run_settings: joyra_deploy::runtime::policy::RunSettings {
            n_action_steps: Some(0),
            ..settings
        },
        ..ExportOptions::default()
    };
    let e = export_checkpoint_with(&a, &t.path().join("policy-bad"), &emb, &sk, &bad)
        .expect_err("n_action_steps = 0");
    assert!(e.to_string().contains("n_action_steps"), "{e}");
}

/// Fine-tuning (`ModelPlan::init_from`): a job's first stage starts from another job's
/// checkpoint — its moving average of the weights, its statistics and its tokenizers — not
/// from a fresh initialisation and its own data's statistics. At learning rate 0 the weights
/// it ends with are the ones it started from, bit for bit.
#[test]
fn a_fine_tuned_job_starts_from_the_checkpoints_weights_statistics_and_tokenizers() {
    let t = tempfile::tempdir().expect("temp dir");
    let mut base = plan(2, 4, 4, &t.path().join("ckpt-base"));
    base.ema_decay = 0.9;
    let a = run(&order(base, &t.path().join("run-base"), None), None)
        .0
        .expect("base run");
    let store = Store::open(a.parent().expect("store")).expect("store");
    let loaded = store.load("s2-000004").expect("load");
    let ema_bits: Vec<u32> = loaded
        .optim()
        .get(joyra_checkpoint::EMA_TENSOR)
        .expect("EMA")
        .data
        .iter()
        .map(|v| v.to_bits())
        .collect();
    let base_stats = loaded.extra("norm_stats.json").expect("stats");

    // A stage-1 job on the sim source alone (statistics of its own would differ), flow loss.
    let tuned_plan = |dir: &str, init: Option<PathBuf>, peak: f64| {
        let mut p = plan(3, 2, 2, &t.path().join(dir));
        p.stage = 1;
        p.sources.retain(|s| s.name == "sim");
        p.mixture = vec![MixtureEntry {
            source: "sim".into(),
            weight: 1.0,
            schedule: Vec::new(),
        }];
        p.lr = LrSchedule {
            peak,
            warmup_steps: 1,
            floor: peak / 10.0,
        };
        p.weight_decay = 0.0;
        p.model.init_from = init;
        p
    };
    let job = order(
        tuned_plan("ckpt-tuned", Some(a.clone()), 0.0),
        &t.path().join("run-tuned"),
        None,
    );
    let tuned = run(&job, None).0.expect("fine-tuned run");
    let got: Vec<u32> = {
        let store = Store::open(tuned.parent().expect("store")).expect("store");
        let l = store.load("s1-000002").expect("load");
        assert_eq!(
            l.extra("norm_stats.json").expect("stats"),
            base_stats,
            "the statistics are the initial checkpoint's"
        );
        assert_eq!(
            l.extra("tokenizer.json").expect("tokenizers"),
            loaded.extra("tokenizer.json").expect("base tokenizers")
        );
        let cfg = serde_json::from_value(l.manifest().model_config.clone()).expect("cfg");
        let vla = joyra_model::vla::Vla::new(cfg, 0).expect("vla");
        vla.params()
            .iter()
            .flat_map(|(name, _, _)| {
                let t = l.model().get(name).expect("tensor");
                t.data.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
            })
            .collect()
    };
    assert_eq!(got, ema_bits, "at lr 0 the weights stay the initial EMA's");

    // Without init_from the same job starts fresh, with statistics of its own data.
    let fresh = run(
        &order(
            tuned_plan("ckpt-fresh", None, 0.0),
            &t.path().join("run-fresh"),
            None,
        ),
        None,
    )
    .0
    .expect("fresh run");
    let store = Store::open(fresh.parent().expect("store")).expect("store");
    let l = store.load("s1-000002").expect("load");
    assert_ne!(l.extra("norm_stats.json").expect("stats"), base_stats);

    // A directory that is no checkpoint is refused, naming the field and the path.
    let missing = t.path().join("no-such-checkpoint");
    let bad = order(
        tuned_plan("ckpt-bad", Some(missing), 1e-3),
        &t.path().join("run-bad"),
        None,
    );
    match run(&bad, None).0 {
        Err(RunError::Fatal(m)) => {
            assert!(
                m.contains("model.init_from") && m.contains("no-such-checkpoint"),
                "{m}"
            )
        }
        other => panic!("wrong result {other:?}"),
    }
}

/// The fixed pixel read-out (`ModelConfig::pixel_ridge`) is fitted before the first stage's
/// first step, on that stage's own frames, and only then: the checkpoint carries a non-zero
/// fit, the next stage starts from it and ends with the same bits (neither refitted nor
/// trained), and a second run of the first stage fits the same bits (a function of the data).
#[test]
fn the_pixel_ridge_is_fitted_once_before_the_first_stage_and_carried_after() {
    let t = tempfile::tempdir().expect("temp dir");
    let ridge = |ckpt: &Path| -> Vec<(String, Vec<u32>)> {
        params(ckpt)
            .into_iter()
            .filter(|(n, _)| n == "expert.pixel_ridge.w" || n == "expert.pixel_ridge.b")
            .collect()
    };
    let with_ridge = |stage: u8, ckpt: &Path| {
        // 5 steps of 8: the fit reads all 40 frames (the web's have no label).
        let mut p = plan(stage, 5, 0, ckpt);
        p.model
            .overrides
            .insert("readouts.pixel_ridge.frames".into(), serde_json::json!(40));
        p
    };
    let o = order(
        with_ridge(2, &t.path().join("ckpt")),
        &t.path().join("run"),
        None,
    );
    let s2 = run(&o, None).0.expect("stage 2 runs");
    let fit = ridge(&s2);
    assert_eq!(fit.len(), 2, "the checkpoint holds the read-out");
    assert!(
        fit.iter()
            .any(|(_, bits)| bits.iter().any(|&b| f32::from_bits(b) != 0.0)),
        "the read-out was fitted"
    );
    let again = order(
        with_ridge(2, &t.path().join("ckpt-2")),
        &t.path().join("run-2"),
        None,
    );
    let s2b = run(&again, None).0.expect("stage 2 again");
    assert_eq!(ridge(&s2b), fit, "the same data fit the same bits");
    let o = order(
        with_ridge(3, &t.path().join("ckpt")),
        &t.path().join("run"),
        Some(s2.clone()),
    );
    let s3 = run(&o, None).0.expect("stage 3 runs");
    assert_ne!(params(&s3), params(&s2), "stage 3 trained");
    assert_eq!(ridge(&s3), fit, "stage 3 kept the fit");
}

/// `[model] overrides` set nested fields by dotted path or by table, the optional ones too;
/// an unknown path is refused by its name.
#[test]
fn overrides_reach_nested_and_optional_fields_and_refuse_unknown_ones() {
    use joyra_worker::runner::model_config;
    let t = tempfile::tempdir().expect("temp dir");
    let mut p = plan(3, 1, 1, t.path());
    p.model
        .overrides
        .insert("expert.layers".into(), serde_json::json!(3));
    p.model.overrides.insert(
        "readouts".into(),
        serde_json::json!({ "pixel_ridge": { "frames": 32, "input_label_noise_m": 0.005 } }),
    );
    let cfg = model_config(&p).expect("overrides apply");
    assert_eq!(cfg.expert.layers, 3);
    assert_eq!(cfg.readouts.pixel_ridge.frames, 32);
    assert_eq!(cfg.readouts.pixel_ridge.input_label_noise_m, Some(0.005));
    assert_eq!(cfg.expert.heads, 2, "the rest is the preset's");
    p.model
        .overrides
        .insert("expert.layerz".into(), serde_json::json!(8));
    match model_config(&p) {
        Err(RunError::Fatal(m)) => assert!(m.contains("expert.layerz"), "{m}"),
        other => panic!("wrong result {other:?}"),
    }
}

/// A trained checkpoint gains a keyframes' read-out (`keyframe_ridge`) without retraining: a
/// job that starts from it (`init_from`) with the read-out in its config loads every other
/// weight as it was, fits the read-out on its data's first frames before the first step,
/// and at learning rate 0 ends with the checkpoint's weights and the fit beside them.
#[test]
fn a_checkpoint_without_a_keyframes_readout_gains_one_when_fine_tuned() {
    let t = tempfile::tempdir().expect("temp dir");
    let with = |p: &mut StagePlan, keyframes: Option<usize>| {
        p.model
            .overrides
            .insert("readouts.pixel_ridge.frames".into(), serde_json::json!(32));
        if let Some(k) = keyframes {
            p.model.overrides.insert(
                "readouts.pixel_ridge.keyframes".into(),
                serde_json::json!(k),
            );
        }
    };
    let mut base = plan(3, 4, 4, &t.path().join("ckpt-base"));
    with(&mut base, None);
    let a = run(&order(base, &t.path().join("run-base"), None), None)
        .0
        .expect("base run");
    let before = params(&a);
    assert!(before
        .iter()
        .all(|(n, _)| !n.starts_with("expert.keyframe_ridge")));
    // Sixteen episodes, so sixteen first frames to fit on.
    let sim16 = t.path().join("sim16");
    mouse_episodes(Source::Sim, &sim16, 5, 16);
    let mut tuned = fine_tuned(&t.path().join("ckpt-tuned"), &sim16, &a);
    with(&mut tuned, Some(16));
    let b = run(&order(tuned, &t.path().join("run-tuned"), None), None)
        .0
        .expect("fine-tuned run with the new read-out");
    let after = params(&b);
    let (fit, kept): (Vec<_>, Vec<_>) = after
        .into_iter()
        .partition(|(n, _)| n.starts_with("expert.keyframe_ridge"));
    assert_eq!(kept, before, "every other weight is the checkpoint's");
    assert!(
        fit.iter()
            .any(|(_, bits)| bits.iter().any(|&b| f32::from_bits(b) != 0.0)),
        "the keyframes' read-out was fitted: {:?}",
        fit.iter().map(|(n, _)| n).collect::<Vec<_>>()
    );
    // … and one whose read-out has another target (waypoints, `keyframe_waypoints`, where
    // the checkpoint's reads toggles) refits it, its shapes the new target's, the rest kept.
    let mut again = fine_tuned(&t.path().join("ckpt-waypoints"), &sim16, &b);
    with(&mut again, Some(16));
    let waypoints = |p: &mut StagePlan| {
        for (k, v) in [
            (
                "readouts.action_prior.m_per_step",
                serde_json::json!(0.0125),
            ),
            (
                "readouts.action_prior.rad_per_step",
                serde_json::json!(0.075),
            ),
            ("readouts.pixel_ridge.waypoints", serde_json::json!(true)),
        ] {
            p.model.overrides.insert(k.into(), v);
        }
    };
    waypoints(&mut again);
    let c = run(&order(again, &t.path().join("run-waypoints"), None), None)
        .0
        .expect("fine-tuned run with a read-out of waypoints");
    let (refit, kept_again): (Vec<_>, Vec<_>) = params(&c)
        .into_iter()
        .partition(|(n, _)| n.starts_with("expert.keyframe_ridge"));
    assert_eq!(kept_again, before, "every other weight is the checkpoint's");
    let bias = |v: &[(String, Vec<u32>)]| {
        v.iter()
            .find(|(n, _)| n == "expert.keyframe_ridge.b")
            .map(|(_, b)| b.len())
    };
    assert_eq!(
        bias(&refit),
        Some(joyra_model::batch::WAYPOINT_DIM),
        "one cluster's bias per waypoint value"
    );
    assert!(refit
        .iter()
        .any(|(_, bits)| bits.iter().any(|&b| f32::from_bits(b) != 0.0)));
    // A read-out of the same shape is the checkpoint's unless the job asks to fit it again
    // (`refit_keyframes`, for labels that changed): fitted on another 16 scenes' first frames,
    // it differs from the loaded one, and the rest is kept either way.
    let sim16b = t.path().join("sim16b");
    mouse_episodes(Source::Sim, &sim16b, 21, 16);
    let same = |dir: &str, refit_keyframes: bool| {
        let mut p = fine_tuned(&t.path().join(dir), &sim16b, &c);
        with(&mut p, Some(16));
        waypoints(&mut p);
        if refit_keyframes {
            p.model.refit = vec!["expert.keyframe_ridge.".into()];
        }
        let d = run(&order(p, &t.path().join(format!("run-{dir}")), None), None)
            .0
            .expect("fine-tuned run from the waypoints' checkpoint");
        params(&d)
            .into_iter()
            .partition::<Vec<_>, _>(|(n, _)| n.starts_with("expert.keyframe_ridge"))
    };
    let (loaded, kept_loaded) = same("ckpt-loaded", false);
    assert_eq!(
        loaded, refit,
        "without refit_keyframes the checkpoint's read-out is loaded"
    );
    assert_eq!(kept_loaded, before);
    let (fitted_again, kept_fitted) = same("ckpt-refit", true);
    assert_ne!(fitted_again, refit, "refit_keyframes fits it again");
    assert_eq!(
        kept_fitted, before,
        "every other weight is the checkpoint's"
    );
}
