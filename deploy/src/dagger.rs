//! DAgger's recovery demonstrations (Ross et al., 2011, "A Reduction of Imitation Learning
//! and Structured Prediction to No-Regret Online Learning"; taken over by the expert as in
//! HG-DAgger, Kelly et al., 2019): a trained policy drives the simulated G1 from the start of
//! an episode, and at a few chosen ticks the scripted expert takes over a copy of the world
//! from wherever the policy left it ([`expert::takeover`]) and finishes the task. Each
//! takeover the expert finishes is one episode of the `sim` source: the expert's frames from
//! the takeover tick on. Its first frames label the policy's own states (the ones behaviour
//! cloning never sees: covariate shift) with the expert's way back to the task.
//!
//! The policy part of a rollout is an evaluation trial's ([`crate::eval`]): the same env, the
//! same noise seed, the same control loop, so on a scene an evaluation with base seed
//! [`DaggerOptions::seed`] runs, it visits exactly the states that trial did. Takeover ticks are drawn from the seed; a takeover where a hand
//! holds something is skipped (the script starts with open hands and would drop it), as is
//! one after the policy's episode has ended. The result is a pure function of (policy,
//! options): rollouts are spread over worker threads and written back in order.
//!
//! It must not train, and must not write an episode the expert failed: every frame written
//! is the expert's.

use std::path::{Path, PathBuf};
use std::time::Instant;

use ed25519_dalek::VerifyingKey;
use joyra_model::action_space::Embodiment;
use joyra_sampler::episode::{Episode, Source};
use joyra_sampler::mcap_io::EpisodeWriter;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::datagen::rollout::trajectory_of;
use crate::datagen::{common, sim as sim_source, DatagenError};
use crate::eval::trial_env_config;
use crate::runtime::control::{
    mix_seed, run_episode_observed, ControlError, ControlOptions, EpisodeWatcher, PolicySlot,
};
use crate::runtime::policy::{Policy, PolicyError};
use crate::sim::env::Env;
use crate::sim::expert::{self, ExpertOptions};
use crate::sim::render::Renderer;
use crate::sim::tasks::{Setting, Task};

/// Why a DAgger collection failed; each variant names the task and seed where it applies.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum DaggerError {
    /// The policy would not load or does not fit.
    #[error(transparent)]
    Policy(#[from] PolicyError),
    /// A policy rollout failed to run (not: failed the task).
    #[error("task {task} seed {seed}: {source}")]
    Rollout {
        /// The task.
        task: &'static str,
        /// The scene seed.
        seed: u64,
        /// Why.
        #[source]
        source: Box<ControlError>,
    },
    /// The expert could not run from a takeover.
    #[error("task {task} seed {seed}, takeover at tick {tick}: {source}")]
    Expert {
        /// The task.
        task: &'static str,
        /// The scene seed.
        seed: u64,
        /// The takeover tick.
        tick: u64,
        /// Why.
        #[source]
        source: Box<expert::ExpertError>,
    },
    /// Bad options.
    #[error("dagger options: {0}")]
    Options(String),
    /// Writing the episodes failed.
    #[error(transparent)]
    Write(#[from] DatagenError),
}

/// What to collect and how.
#[derive(Debug, Clone, PartialEq)]
pub struct DaggerOptions {
    /// Tasks, in file order.
    pub tasks: Vec<Task>,
    /// Easy or Hard.
    pub setting: Setting,
    /// Policy rollouts per task; rollout `i` uses scene seed `seed + i`.
    pub rollouts: usize,
    /// Base scene seed (keep it apart from the evaluation seeds 0, 1, …).
    pub seed: u64,
    /// Takeovers per rollout.
    pub takeovers: usize,
    /// Takeover ticks fall in `1 ..= takeover_until · budget` (the task's tick budget), so the
    /// expert keeps time to finish.
    pub takeover_until: f64,
    /// The robot.
    pub embodiment: Embodiment,
    /// Actions executed per chunk before re-planning; `None`: the policy's own.
    pub replan_every: Option<usize>,
    /// The flow's starting-noise scale; `None`: the policy's own.
    pub noise_scale: Option<f32>,
    /// Temporal ensembling's `m` ([`ControlOptions::ensemble`]); `None`: the newest chunk only.
    pub ensemble: Option<f64>,
    /// Worker threads (each loads its own copy of the policy); results do not depend on it.
    pub jobs: usize,
    /// Where the MCAP files go (`sim_<task>_<setting>_<embodiment>_dagger.mcap`).
    pub out_dir: PathBuf,
    /// Show a progress bar on stderr.
    pub progress: bool,
}

impl DaggerOptions {
    /// Every task, 16 rollouts from seed 60,000 with 3 takeovers each in the first half of
    /// the budget, the G1 with grippers, the policy's own inference settings.
    pub fn new(setting: Setting, out_dir: PathBuf) -> DaggerOptions {
        DaggerOptions {
            tasks: Task::ALL.to_vec(),
            setting,
            rollouts: 16,
            seed: 60_000,
            takeovers: 3,
            takeover_until: 0.5,
            embodiment: Embodiment::G1Gripper,
            replan_every: None,
            noise_scale: None,
            ensemble: None,
            jobs: 1,
            out_dir,
            progress: false,
        }
    }
}

/// What a collection did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct DaggerReport {
    /// Policy rollouts run.
    pub rollouts: usize,
    /// Takeovers the expert finished: the episodes written.
    pub episodes: usize,
    /// Frames written.
    pub frames: usize,
    /// Takeovers the expert did not finish (not written).
    pub expert_failed: usize,
    /// Takeover ticks skipped because a hand held something.
    pub skipped_holding: usize,
    /// Takeover ticks after the policy's episode had ended (done or solved).
    pub after_end: usize,
    /// Files written.
    pub files: Vec<PathBuf>,
    /// Wall time, seconds.
    pub seconds: f64,
}

/// The file of one task's recovery episodes under `dir`.
pub fn file_path(dir: &Path, task: Task, setting: Setting, embodiment: Embodiment) -> PathBuf {
    dir.join(format!(
        "sim_{}_{}_{}_dagger.mcap",
        task.name(),
        setting.name(),
        embodiment.name()
    ))
}

/// The takeover ticks of a rollout: `n` distinct ticks in `1 ..= until`, ascending, drawn
/// from the collection seed and the scene.
pub fn takeover_ticks(seed: u64, task: Task, scene_seed: u64, n: usize, until: u64) -> Vec<u64> {
    let until = until.max(1);
    let mut rng = ChaCha8Rng::seed_from_u64(mix_seed(seed ^ scene_seed, 0xda66e2 + task as u64));
    let mut ticks: Vec<u64> = Vec::with_capacity(n);
    let want = n.min(until as usize);
    while ticks.len() < want {
        let t = rng.gen_range(1..=until);
        if !ticks.contains(&t) {
            ticks.push(t);
        }
    }
    ticks.sort_unstable();
    ticks
}

/// One rollout's outcome.
#[derive(Default)]
struct Collected {
    episodes: Vec<Episode>,
    expert_failed: usize,
    skipped_holding: usize,
    after_end: usize,
}

fn collect_one(
    slot: &PolicySlot,
    task: Task,
    scene_seed: u64,
    opts: &DaggerOptions,
    settings: (usize, f32),
    renderer: &mut Renderer,
) -> Result<Collected, DaggerError> {
    let cfg = {
        let active = slot.active();
        let p = active.lock().unwrap_or_else(|e| e.into_inner());
        trial_env_config(task, opts.setting, scene_seed, opts.embodiment, &p)
    };
    let rollout_err = |source| DaggerError::Rollout {
        task: task.name(),
        seed: scene_seed,
        source: Box::new(source),
    };
    let until = (opts.takeover_until * task.max_ticks() as f64).floor() as u64;
    let ticks = takeover_ticks(opts.seed, task, scene_seed, opts.takeovers, until);
    let Some(&last) = ticks.last() else {
        return Ok(Collected::default());
    };
    let mut env = Env::new(cfg).map_err(|e| rollout_err(ControlError::Sim(e)))?;
    let copts = ControlOptions {
        replan_every: settings.0,
        // The policy drives through the last takeover tick (`before_tick` sees the world
        // before it): what comes after is never used.
        max_ticks: Some(last + 1),
        // The seed of an evaluation trial of this scene with base seed `opts.seed`
        // (crate::eval), so the two visit the same states.
        noise_seed: mix_seed(opts.seed ^ scene_seed, task as u64 + 1),
        record: false,
        ensemble: opts.ensemble,
        noise_scale: Some(settings.1),
    };
    let mut snap = Snapshots {
        ticks: &ticks,
        taken: Vec::new(),
    };
    run_episode_observed(&mut env, slot, &copts, renderer, &mut |_| {}, &mut snap)
        .map_err(rollout_err)?;
    let snapshots = snap.taken;
    // The loop stops once the task is done: the ticks it never reached come after the end.
    let mut out = Collected {
        after_end: ticks.len() - snapshots.len(),
        ..Collected::default()
    };
    for world in snapshots {
        let tick = world.tick();
        if expert::holding(&world) {
            out.skipped_holding += 1;
            continue;
        }
        let eopts = ExpertOptions {
            seed: scene_seed,
            record_scenes: true,
            ..ExpertOptions::default()
        };
        let r = expert::takeover(world, &eopts).map_err(|source| DaggerError::Expert {
            task: task.name(),
            seed: scene_seed,
            tick,
            source: Box::new(source),
        })?;
        if !r.success {
            out.expert_failed += 1;
            continue;
        }
        let mut ep = sim_source::episode_from(&trajectory_of(r), Source::Sim);
        ep.meta.episode_id = format!("{}-dagger-t{tick:04}", ep.meta.episode_id);
        out.episodes.push(ep);
    }
    Ok(out)
}

/// Runs the collection with the policy at `policy_dir` (verified against `key`) and writes one
/// file per task into `opts.out_dir`.
pub fn collect(
    policy_dir: &Path,
    key: &VerifyingKey,
    opts: &DaggerOptions,
) -> Result<DaggerReport, DaggerError> {
    let t0 = Instant::now();
    if opts.rollouts == 0 || opts.takeovers == 0 || opts.tasks.is_empty() || opts.jobs == 0 {
        return Err(DaggerError::Options(
            "rollouts, takeovers, tasks and jobs must be at least 1".into(),
        ));
    }
    if !(opts.takeover_until > 0.0 && opts.takeover_until <= 1.0) {
        return Err(DaggerError::Options(format!(
            "takeover_until must be in (0, 1], got {}",
            opts.takeover_until
        )));
    }
    if opts.replan_every == Some(0) {
        return Err(DaggerError::Options(
            "replan_every must be at least 1".into(),
        ));
    }
    for &task in &opts.tasks {
        if !expert::supported(task, opts.embodiment) {
            return Err(DaggerError::Options(format!(
                "task {} needs two arms; embodiment {} has one",
                task.name(),
                opts.embodiment.name()
            )));
        }
    }
    let mut first = Policy::load(policy_dir, key)?;
    let settings = (
        first.replan_every(opts.replan_every),
        opts.noise_scale.unwrap_or(first.noise_scale()),
    );
    first.set_noise_scale(settings.1)?;
    first.check_fits(opts.embodiment)?;
    std::fs::create_dir_all(&opts.out_dir).map_err(|source| DatagenError::Output {
        path: opts.out_dir.clone(),
        source,
    })?;
    let n_workers = opts.jobs.min(opts.rollouts).max(1);
    let mut slots = vec![PolicySlot::new(first)];
    for _ in 1..n_workers {
        slots.push(PolicySlot::new(Policy::load(policy_dir, key)?));
    }
    let bar = common::progress_bar(
        (opts.tasks.len() * opts.rollouts) as u64,
        opts.progress,
        "dagger",
    );
    let mut report = DaggerReport::default();
    for &task in &opts.tasks {
        // One task at a time: its episodes (rendered) are held until its file is written.
        let mut done: Vec<(usize, Result<Collected, DaggerError>)> = Vec::new();
        std::thread::scope(|scope| {
            let handles: Vec<_> = slots
                .iter()
                .enumerate()
                .map(|(w, slot)| {
                    let bar = &bar;
                    std::thread::Builder::new()
                        .name(format!("dagger-{w}"))
                        .spawn_scoped(scope, move || {
                            let mut renderer = Renderer::new();
                            let mut out = Vec::new();
                            for i in (w..opts.rollouts).step_by(n_workers) {
                                let seed = opts.seed.wrapping_add(i as u64);
                                let r =
                                    collect_one(slot, task, seed, opts, settings, &mut renderer);
                                bar.inc(1);
                                let stop = r.is_err();
                                out.push((i, r));
                                if stop {
                                    break;
                                }
                            }
                            out
                        })
                })
                .collect();
            for h in handles {
                match h {
                    Ok(h) => match h.join() {
                        Ok(v) => done.extend(v),
                        Err(_) => done.push((
                            usize::MAX,
                            Err(DaggerError::Options("a dagger worker panicked".into())),
                        )),
                    },
                    Err(e) => done.push((
                        usize::MAX,
                        Err(DaggerError::Options(format!("spawn dagger worker: {e}"))),
                    )),
                }
            }
        });
        done.sort_by_key(|(i, _)| *i);
        let path = file_path(&opts.out_dir, task, opts.setting, opts.embodiment);
        let mut writer: Option<EpisodeWriter> = None;
        for (_, r) in done {
            let c = r?;
            report.rollouts += 1;
            report.expert_failed += c.expert_failed;
            report.skipped_holding += c.skipped_holding;
            report.after_end += c.after_end;
            for ep in &c.episodes {
                let w = match writer.as_mut() {
                    Some(w) => w,
                    None => {
                        writer.insert(EpisodeWriter::create(&path).map_err(DatagenError::from)?)
                    }
                };
                w.write_episode(ep).map_err(DatagenError::from)?;
                report.episodes += 1;
                report.frames += ep.frames.len();
            }
        }
        // No takeover finished: no file (and none of an earlier run left behind).
        if common::finish_or_remove(writer, &path)? {
            report.files.push(path);
        }
    }
    bar.finish_and_clear();
    report.seconds = t0.elapsed().as_secs_f64();
    Ok(report)
}

/// Copies of the world at the takeover ticks, taken before the policy plans them.
struct Snapshots<'a> {
    ticks: &'a [u64],
    taken: Vec<Env>,
}

impl EpisodeWatcher for Snapshots<'_> {
    fn before_tick(&mut self, env: &Env) {
        if self.ticks.contains(&env.tick()) {
            self.taken.push(env.clone());
        }
    }
}
