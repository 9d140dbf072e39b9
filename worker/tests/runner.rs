//! `ModelRunner` end to end on a tiny generated data set (one task, one episode per source,
//! 16-pixel images) with the `tiny` model at W = 1: stages 1 → 2 → 3 with hand-off, the
//! loss going down on fixed data, bit-identical resume from a mid-stage checkpoint, and the
//! final checkpoint exporting as a policy through deploy's `export_checkpoint`.
//!
//! New runner tests go here; collective and train-loop tests live in `collective.rs` and
//! `train.rs`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::OnceLock;

use joyra_checkpoint::Store;
use joyra_deploy::datagen::{generate, GenerateOptions};
use joyra_deploy::sim::tasks::Setting;
use joyra_model::action_space::Embodiment;
use joyra_sampler::episode::Source;
use joyra_wire::{
    CheckpointPlan, EventKind, JobId, LossKind, LrSchedule, MixtureEntry, ModelPlan, Peer,
    RunError, RunStage, SourcePlan, StagePlan, StageRunner,
};
use joyra_worker::runner::ModelRunner;

const SOURCES: [(Source, &str); 4] = [
    (Source::Web, "web"),
    (Source::Human, "human"),
    (Source::Sim, "sim"),
    (Source::Real, "real"),
];

/// The tiny data set, generated once per test binary.
fn data_dir() -> &'static Path {
    static DIR: OnceLock<(tempfile::TempDir, PathBuf)> = OnceLock::new();
    let (_, p) = DIR.get_or_init(|| {
        let t = tempfile::tempdir().expect("temp dir");
        let root = t.path().join("data");
        for (source, name) in SOURCES {
            let mut o = GenerateOptions::new(source, root.join(name));
            o.seed = 3;
            o.wrist_cameras = true;
            o.tasks = vec!["mouse".into()];
            o.episodes = 1;
            o.settings = vec![Setting::Easy];
            o.image_size = 16;
            o.progress = false;
            generate(&o).expect("generate data");
        }
        (t, root)
    });
    p
}

fn plan(stage: u8, steps: u64, every: u64, ckpt: &Path) -> StagePlan {
    let (loss, mixture, peak): (LossKind, &[(&str, f64)], f64) = match stage {
        1 => (
            LossKind::Nll,
            &[("web", 0.4), ("human", 0.2), ("sim", 0.4)],
            1e-3,
        ),
        2 => (
            LossKind::NllFlow,
            &[("web", 0.1), ("human", 0.2), ("sim", 0.3), ("real", 0.4)],
            1e-3,
        ),
        _ => (LossKind::Flow, &[("real", 1.0)], 5e-4),
    };
    StagePlan {
        stage,
        model: ModelPlan {
            config: "tiny".into(),
            overrides: BTreeMap::new(),
            init_from: None,
            refit: Vec::new(),
        },
        seed: 11,
        sources: SOURCES
            .iter()
            .map(|(_, n)| SourcePlan {
                name: n.to_string(),
                dir: data_dir().join(n),
                stats: true,
            })
            .collect(),
        mixture: mixture
            .iter()
            .map(|(s, w)| MixtureEntry {
                source: s.to_string(),
                weight: *w,
                schedule: Vec::new(),
            })
            .collect(),
        steps,
        global_batch: 8,
        micro_batches: 2,
        lr: LrSchedule {
            peak,
            warmup_steps: 1,
            floor: peak / 10.0,
        },
        weight_decay: 0.01,
        clip_grad_norm: 1.0,
        ema_decay: 0.0,
        alpha: 0.5,
        early_frames: None,
        loss,
        checkpoint: CheckpointPlan {
            dir: ckpt.to_path_buf(),
            every_steps: every,
            keep_last: 4,
            keep_best: 1,
            best_metric: "loss".into(),
        },
    }
}

fn order(plan: StagePlan, run_dir: &Path, resume_from: Option<PathBuf>) -> RunStage {
    RunStage {
        job: JobId("tiny-1".into()),
        generation: 1,
        rank: 0,
        peers: vec![Peer {
            rank: 0,
            worker: "w0".into(),
            host: "localhost".into(),
        }],
        plan,
        resume_from,
        run_dir: run_dir.to_path_buf(),
        collective_deadline_ms: 5000,
    }
}

/// Runs one order; returns the final checkpoint and every event.
fn run(
    o: &RunStage,
    stop_after_checkpoint: Option<u64>,
) -> (Result<PathBuf, RunError>, Vec<EventKind>) {
    run_with(o, stop_after_checkpoint, ModelRunner::local())
}

/// [`run`] on a given runner.
fn run_with(
    o: &RunStage,
    stop_after_checkpoint: Option<u64>,
    mut runner: ModelRunner,
) -> (Result<PathBuf, RunError>, Vec<EventKind>) {
    let stop = AtomicBool::new(false);
    let mut events = Vec::new();
    let r = runner.run_stage(o, &stop, &mut |e| {
        if let (EventKind::Checkpoint { step, .. }, Some(at)) = (&e, stop_after_checkpoint) {
            if *step == at {
                stop.store(true, Ordering::Relaxed);
            }
        }
        events.push(e);
    });
    (r, events)
}

fn step_losses(events: &[EventKind]) -> Vec<f64> {
    events
        .iter()
        .filter_map(|e| match e {
            EventKind::Step(m) => m.losses.get("total").copied(),
            _ => None,
        })
        .collect()
}

fn params(ckpt: &Path) -> Vec<(String, Vec<u32>)> {
    let store = Store::open(ckpt.parent().expect("store")).expect("open store");
    let id = ckpt.file_name().and_then(|n| n.to_str()).expect("id");
    let loaded = store.load(id).expect("load");
    let mut out: Vec<(String, Vec<u32>)> = loaded
        .model()
        .names()
        .map(|n| {
            let t = loaded.model().get(n).expect("tensor");
            (n.to_string(), t.data.iter().map(|v| v.to_bits()).collect())
        })
        .collect();
    out.sort();
    out
}

#[test]
fn three_stages_hand_off_and_export_a_policy() {
    let t = tempfile::tempdir().expect("temp dir");
    let (run_dir, ckpt) = (t.path().join("run"), t.path().join("ckpt"));
    let mut from = None;
    for stage in 1..=3u8 {
        let o = order(plan(stage, 3, 0, &ckpt), &run_dir, from.clone());
        let (r, events) = run(&o, None);
        let last = r.expect("stage runs");
        assert!(
            matches!(events.first(), Some(EventKind::Started { stage: s, start_step: 0 }) if *s == stage)
        );
        let losses = step_losses(&events);
        assert_eq!(losses.len(), 3, "one step event per step");
        assert!(losses.iter().all(|l| l.is_finite()), "{losses:?}");
        assert!(last.is_dir(), "final checkpoint {} exists", last.display());
        assert!(events
            .iter()
            .any(|e| matches!(e, EventKind::Checkpoint { step: 3, path, .. } if *path == last)));
        if let Some(prev) = &from {
            assert_ne!(
                params(prev),
                params(&last),
                "stage {stage} trained on from its predecessor"
            );
        }
        from = Some(last);
    }
    let last = from.expect("three stages ran");
    // Cached preparation: the statistics and tokenizers were written once and reused.
    for f in ["norm_stats.json", "tokenizers.json", "fingerprint.txt"] {
        assert!(run_dir.join("prepared").join(f).is_file(), "{f}");
    }
    let key_dir = t.path().join("keys");
    let keys = joyra_checkpoint::signing::generate_keypair(&key_dir).expect("keys");
    let sk = joyra_checkpoint::signing::load_signing_key(&keys.secret_path).expect("sk");
    let (digest, own) = joyra_deploy::runtime::policy::export_checkpoint(
        &last,
        &t.path().join("policy"),
        &[Embodiment::G1Gripper, Embodiment::G1Dexterous],
        &sk,
    )
    .expect("export");
    assert!(
        own,
        "the checkpoint carried its own statistics and tokenizer"
    );
    assert_eq!(digest.len(), 64);
}

#[test]
fn stage2_loss_decreases_on_fixed_data() {
    let t = tempfile::tempdir().expect("temp dir");
    let mut p = plan(2, 30, 0, &t.path().join("ckpt"));
    p.lr.peak = 3e-3;
    p.lr.floor = 3e-4;
    let o = order(p, &t.path().join("run"), None);
    let (r, events) = run(&o, None);
    r.expect("stage runs");
    let l = step_losses(&events);
    assert_eq!(l.len(), 30);
    assert!(l.iter().all(|v| v.is_finite()), "{l:?}");
    let first: f64 = l[..5].iter().sum::<f64>() / 5.0;
    let last: f64 = l[25..].iter().sum::<f64>() / 5.0;
    assert!(
        last < 0.9 * first,
        "mean loss of the last 5 steps {last} vs first 5 {first}: {l:?}"
    );
}

#[test]
fn resume_mid_stage_gives_the_same_bits() {
    let t = tempfile::tempdir().expect("temp dir");
    let straight = order(
        plan(2, 8, 4, &t.path().join("ckpt-a")),
        &t.path().join("run-a"),
        None,
    );
    let (r, _) = run(&straight, None);
    let a = r.expect("uninterrupted run");

    let o = order(
        plan(2, 8, 4, &t.path().join("ckpt-b")),
        &t.path().join("run-b"),
        None,
    );
    let (r, events) = run(&o, Some(4));
    assert_eq!(
        r,
        Err(RunError::Stopped),
        "stops after the step-4 checkpoint"
    );
    assert_eq!(step_losses(&events).len(), 4);
    // Resumed with no resume point named: the runner finds its own newest checkpoint.
    let (r, events) = run(&o, None);
    let b = r.expect("resumed run");
    assert!(matches!(
        events.first(),
        Some(EventKind::Started { start_step: 4, .. })
    ));
    assert_eq!(step_losses(&events).len(), 4);
    assert_eq!(
        params(&a),
        params(&b),
        "resumed parameters equal bit for bit"
    );
}

#[test]
fn two_ranks_on_one_host_match_one_rank_bit_for_bit() {
    let t = tempfile::tempdir().expect("temp dir");
    let one = order(
        plan(2, 3, 0, &t.path().join("ckpt-1")),
        &t.path().join("run-1"),
        None,
    );
    let (r, _) = run(&one, None);
    let single = r.expect("W = 1 run");

    let mut two = order(
        plan(2, 3, 0, &t.path().join("ckpt-2")),
        &t.path().join("run-2"),
        None,
    );
    two.job = JobId(format!("tiny-w2-{}", std::process::id()));
    two.peers = (0..2)
        .map(|r| Peer {
            rank: r,
            worker: format!("w{r}"),
            host: "one-host".into(),
        })
        .collect();
    let handles: Vec<_> = (0..2u32)
        .map(|rank| {
            let mut o = two.clone();
            o.rank = rank;
            std::thread::Builder::new()
                .name(format!("rank-{rank}"))
                .spawn(move || run(&o, None))
                .expect("spawn rank")
        })
        .collect();
    let mut paths = Vec::new();
    for (rank, h) in handles.into_iter().enumerate() {
        let (r, events) = h.join().expect("rank thread");
        paths.push(r.expect("W = 2 run"));
        let steps = step_losses(&events).len();
        assert_eq!(
            steps,
            if rank == 0 { 3 } else { 0 },
            "only rank 0 reports steps"
        );
    }
    assert_eq!(
        paths[0], paths[1],
        "both ranks name rank 0's final checkpoint"
    );
    assert_eq!(
        params(&single),
        params(&paths[0]),
        "W = 2 over iceoryx2 gives W = 1's parameters"
    );
}

#[test]
fn two_ranks_overlapping_small_buckets_match_one_rank_reducing_inline() {
    let t = tempfile::tempdir().expect("temp dir");
    let one = order(
        plan(2, 3, 0, &t.path().join("ckpt-1")),
        &t.path().join("run-1"),
        None,
    );
    let mut inline = ModelRunner::local();
    inline.overlap = false;
    let (r, _) = run_with(&one, None, inline);
    let single = r.expect("W = 1 inline run");

    let mut two = order(
        plan(2, 3, 0, &t.path().join("ckpt-2")),
        &t.path().join("run-2"),
        None,
    );
    two.job = JobId(format!("tiny-w2-buckets-{}", std::process::id()));
    two.peers = (0..2)
        .map(|r| Peer {
            rank: r,
            worker: format!("w{r}"),
            host: "one-host".into(),
        })
        .collect();
    let handles: Vec<_> = (0..2u32)
        .map(|rank| {
            let mut o = two.clone();
            o.rank = rank;
            std::thread::Builder::new()
                .name(format!("rank-{rank}"))
                .spawn(move || {
                    let mut runner = ModelRunner::local();
                    runner.bucket_len = 1000;
                    run_with(&o, None, runner)
                })
                .expect("spawn rank")
        })
        .collect();
    let mut results = Vec::new();
    for h in handles {
        let (r, events) = h.join().expect("rank thread");
        results.push((r.expect("W = 2 overlapped run"), events));
    }
    let steps: Vec<&joyra_wire::StepMetrics> = results[0]
        .1
        .iter()
        .filter_map(|e| match e {
            EventKind::Step(m) => Some(m),
            _ => None,
        })
        .collect();
    assert_eq!(steps.len(), 3);
    for m in steps {
        assert!(
            (0.0..=1.0).contains(&m.comm_fraction),
            "exposed communication is a fraction of the step: {}",
            m.comm_fraction
        );
        assert_eq!(m.world_size, 2);
    }
    assert_eq!(
        params(&single),
        params(&results[0].0),
        "W = 2 overlapped in 1000-element buckets gives W = 1 inline's parameters"
    );
}

/// A peer session for the two-host test: `listen` or `connect` on loopback, nothing else.
fn session(listen: Option<&str>, connect: Option<&str>) -> zenoh::Session {
    use zenoh::Wait;
    let s = joyra_wire::ZenohSettings {
        listen: listen.map(|e| vec![e.to_string()]).unwrap_or_default(),
        connect: connect.map(|e| vec![e.to_string()]).unwrap_or_default(),
        ..Default::default()
    };
    let cfg = zenoh::Config::from_json5(&s.to_json5()).expect("zenoh config");
    zenoh::open(cfg).wait().expect("open zenoh session")
}

#[test]
fn two_hosts_over_the_agents_zenoh_sessions_match_one_rank() {
    let t = tempfile::tempdir().expect("temp dir");
    let one = order(
        plan(2, 2, 0, &t.path().join("ckpt-1")),
        &t.path().join("run-1"),
        None,
    );
    let (r, _) = run(&one, None);
    let single = r.expect("W = 1 run");

    let endpoint = format!("tcp/127.0.0.1:{}", 23000 + std::process::id() % 2000);
    let sessions = [
        session(Some(&endpoint), None),
        session(None, Some(&endpoint)),
    ];
    let mut two = order(
        plan(2, 2, 0, &t.path().join("ckpt-2")),
        &t.path().join("run-2"),
        None,
    );
    two.peers = (0..2)
        .map(|r| Peer {
            rank: r,
            worker: format!("w{r}"),
            host: format!("host-{r}"),
        })
        .collect();
    let keys = joyra_wire::Keys::new(format!("joyra/test-{}", std::process::id()));
    let handles: Vec<_> = sessions
        .into_iter()
        .enumerate()
        .map(|(rank, s)| {
            let mut o = two.clone();
            o.rank = rank as u32;
            let keys = keys.clone();
            std::thread::Builder::new()
                .name(format!("host-rank-{rank}"))
                .spawn(move || {
                    let stop = AtomicBool::new(false);
                    let mut runner = ModelRunner::with_session(s, keys);
                    runner.run_stage(&o, &stop, &mut |_| {})
                })
                .expect("spawn rank")
        })
        .collect();
    let paths: Vec<PathBuf> = handles
        .into_iter()
        .map(|h| h.join().expect("rank thread").expect("W = 2 run"))
        .collect();
    assert_eq!(
        params(&single),
        params(&paths[0]),
        "W = 2 over zenoh gives W = 1's parameters"
    );
}

#[test]
fn statistics_from_the_target_source_are_its_own_and_change_the_fingerprint() {
    use joyra_worker::data::{prepare, prepare_with, DataError};
    let t = tempfile::tempdir().expect("temp dir");
    let cfg = joyra_model::config::ModelConfig::tiny();
    let all: Vec<(String, PathBuf)> = SOURCES
        .iter()
        .map(|(_, n)| (n.to_string(), data_dir().join(n)))
        .collect();
    let names: Vec<String> = all.iter().map(|(n, _)| n.clone()).collect();
    let pooled = prepare(&all, &t.path().join("pooled"), &cfg).expect("pooled");
    let listed = prepare_with(&all, &names, &t.path().join("listed"), &cfg, None).expect("listed");
    assert_eq!(
        pooled.fingerprint, listed.fingerprint,
        "every source listed is the default"
    );
    let sim = prepare_with(&all, &["sim".into()], &t.path().join("sim"), &cfg, None).expect("sim");
    assert_ne!(sim.fingerprint, pooled.fingerprint);
    // The G1 gripper (in sim and real) takes the statistics of a job that reads sim alone.
    let only: Vec<(String, PathBuf)> = vec![("sim".into(), data_dir().join("sim"))];
    let sim_alone = prepare(&only, &t.path().join("alone"), &cfg).expect("sim alone");
    let g1 = Embodiment::G1Gripper;
    assert_eq!(sim.stats.embodiments[&g1], sim_alone.stats.embodiments[&g1]);
    assert_ne!(sim.stats.embodiments[&g1], pooled.stats.embodiments[&g1]);
    match prepare_with(&only, &["real".into()], &t.path().join("bad"), &cfg, None) {
        Err(e @ DataError::StatsSource { .. }) => {
            let m = e.to_string();
            assert!(m.contains("\"real\"") && m.contains("[sim]"), "{m}");
        }
        other => panic!("wrong result {:?}", other.map(|p| p.fingerprint)),
    }
}

/// A source directory made of symbolic links to another's MCAP files (a subset picked by
/// hand, as `data/small_easy` is) is read as those files, not skipped as "no episodes".
#[test]
fn a_source_of_symbolic_links_reads_the_files_they_point_to() {
    use joyra_worker::data::prepare;
    let t = tempfile::tempdir().expect("temp dir");
    let cfg = joyra_model::config::ModelConfig::tiny();
    let linked = t.path().join("linked").join("sim");
    std::fs::create_dir_all(&linked).expect("mkdir");
    let real_dir = data_dir().join("sim");
    let mut n = 0;
    for e in std::fs::read_dir(&real_dir).expect("read sim") {
        let p = e.expect("entry").path();
        if p.extension().is_some_and(|x| x == "mcap") {
            std::os::unix::fs::symlink(&p, linked.join(p.file_name().expect("name")))
                .expect("symlink");
            n += 1;
        }
    }
    assert!(n > 0, "the tiny sim source has files");
    let direct = prepare(
        &[("sim".into(), real_dir.clone())],
        &t.path().join("direct"),
        &cfg,
    )
    .expect("direct");
    let via_links = prepare(&[("sim".into(), linked)], &t.path().join("via"), &cfg)
        .expect("a source of links prepares");
    assert_eq!(direct.stats, via_links.stats);
    assert_eq!(direct.fingerprint, via_links.fingerprint);
}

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
    let mut o = GenerateOptions::new(Source::Sim, sim16.clone());
    o.seed = 5;
    o.wrist_cameras = true;
    o.tasks = vec!["mouse".into()];
    o.episodes = 16;
    o.settings = vec![Setting::Easy];
    o.image_size = 16;
    o.progress = false;
    generate(&o).expect("generate data");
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
    o.out_dir = t.path().join("sim16b");
    o.seed = 21;
    generate(&o).expect("generate other data");
    let same = |dir: &str, refit_keyframes: bool| {
        let mut p = fine_tuned(&t.path().join(dir), &o.out_dir, &c);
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

/// A one-step stage 1 (a job's first stage is the one that starts from `init_from`) on `sim`
/// alone, from checkpoint `init`, at learning rate 0 and no weight decay: its weights end as they
/// began, so what it changes is what loading and fitting did.
fn fine_tuned(ckpt: &Path, sim: &Path, init: &Path) -> StagePlan {
    let mut p = plan(3, 1, 1, ckpt);
    p.stage = 1;
    p.sources = vec![SourcePlan {
        name: "sim".into(),
        dir: sim.to_path_buf(),
        stats: true,
    }];
    p.mixture = vec![MixtureEntry {
        source: "sim".into(),
        weight: 1.0,
        schedule: Vec::new(),
    }];
    p.lr = LrSchedule {
        peak: 0.0,
        warmup_steps: 0,
        floor: 0.0,
    };
    p.weight_decay = 0.0;
    p.model.init_from = Some(init.to_path_buf());
    p
}
