//! What the runner tests share: the tiny generated data set, a stage plan of the `tiny` model,
//! and running one order to its events.

#![allow(dead_code, unused_imports)]

pub use std::collections::BTreeMap;
pub use std::path::{Path, PathBuf};
pub use std::sync::atomic::{AtomicBool, Ordering};
pub use std::sync::OnceLock;

pub use joyra_checkpoint::Store;
pub use joyra_deploy::datagen::{generate, GenerateOptions};
pub use joyra_deploy::sim::tasks::Setting;
pub use joyra_model::action_space::Embodiment;
pub use joyra_sampler::episode::Source;
pub use joyra_wire::{
    CheckpointPlan, EventKind, JobId, LossKind, LrSchedule, MixtureEntry, ModelPlan, Peer,
    RunError, RunStage, SourcePlan, StagePlan, StageRunner,
};
pub use joyra_worker::runner::ModelRunner;

pub const SOURCES: [(Source, &str); 4] = [
    (Source::Web, "web"),
    (Source::Human, "human"),
    (Source::Sim, "sim"),
    (Source::Real, "real"),
];

/// The tiny data set, generated once per test binary.
pub fn data_dir() -> &'static Path {
    static DIR: OnceLock<(tempfile::TempDir, PathBuf)> = OnceLock::new();
    let (_, p) = DIR.get_or_init(|| {
        let t = tempfile::tempdir().expect("temp dir");
        let root = t.path().join("data");
        for (source, name) in SOURCES {
            mouse_episodes(source, &root.join(name), 3, 1);
        }
        (t, root)
    });
    p
}

/// Generates `episodes` Easy mouse episodes of `source` at 16×16 with wrist cameras into `dir`.
pub fn mouse_episodes(source: Source, dir: &Path, seed: u64, episodes: usize) {
    let mut o = GenerateOptions::new(source, dir.to_path_buf());
    o.seed = seed;
    o.wrist_cameras = true;
    o.tasks = vec!["mouse".into()];
    o.episodes = episodes;
    o.settings = vec![Setting::Easy];
    o.image_size = 16;
    o.progress = false;
    generate(&o).expect("generate data");
}

pub fn plan(stage: u8, steps: u64, every: u64, ckpt: &Path) -> StagePlan {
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

pub fn order(plan: StagePlan, run_dir: &Path, resume_from: Option<PathBuf>) -> RunStage {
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
pub fn run(
    o: &RunStage,
    stop_after_checkpoint: Option<u64>,
) -> (Result<PathBuf, RunError>, Vec<EventKind>) {
    run_with(o, stop_after_checkpoint, ModelRunner::local())
}

/// [`run`] on a given runner.
pub fn run_with(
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

pub fn step_losses(events: &[EventKind]) -> Vec<f64> {
    events
        .iter()
        .filter_map(|e| match e {
            EventKind::Step(m) => m.losses.get("total").copied(),
            _ => None,
        })
        .collect()
}

pub fn params(ckpt: &Path) -> Vec<(String, Vec<u32>)> {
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

/// A one-step stage 1 (a job's first stage is the one that starts from `init_from`) on `sim`
/// alone, from checkpoint `init`, at learning rate 0 and no weight decay: its weights end as they
/// began, so what it changes is what loading and fitting did.
pub fn fine_tuned(ckpt: &Path, sim: &Path, init: &Path) -> StagePlan {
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
