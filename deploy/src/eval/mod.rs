//! Evaluation on the simulated G1: N seeded trials per task, skipping seeds the scripted
//! expert fails (as RoboTwin 2.0 does), each trial run through the robot's own control loop
//! ([`crate::runtime::control::run_episode`]), just not over the network. The result is a
//! pure function of (policy, tasks, setting, trials, seed, options): trials are spread over
//! worker threads, each with its own copy of the policy, and gathered back in trial order.
//!
//! It must not decide promotions ([`crate::promote`] does) and must not put timing into the
//! deterministic results (latency goes to a separate summary).

pub mod diagnostics;
pub mod interval;
pub mod keypose_oracle;
pub mod report;
pub mod tables;

use std::path::{Path, PathBuf};

use ed25519_dalek::VerifyingKey;
use joyra_model::action_space::{Embodiment, ACTION_DIM};
use joyra_sampler::episode::{Episode, EpisodeMeta, Source};
use joyra_sampler::splits::{SeedRanges, Split};
use serde::{Deserialize, Serialize};

use crate::datagen::common::camera_info;
use crate::runtime::control::{
    mix_seed, run_episode_observed, ControlError, ControlOptions, PolicySlot,
};
use crate::runtime::policy::{Policy, PolicyError};
use crate::sim::embodiment::{MAX_IMAGE_SIZE, MIN_IMAGE_SIZE};
use crate::sim::env::{Env, EnvConfig};
use crate::sim::expert::{self, ExpertOptions};
use crate::sim::render::Renderer;
use crate::sim::tasks::{Setting, Task};
use crate::sim::CONTROL_HZ;
use diagnostics::Diagnostics;
use keypose_oracle::{KeyposeOracle, OracleMode};

/// Errors of an evaluation; each names the task and seed where it applies.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum EvalError {
    /// The policy would not load or does not fit.
    #[error(transparent)]
    Policy(#[from] PolicyError),
    /// A trial failed to run (not: failed the task).
    #[error("task {task} seed {seed}: {source}")]
    Trial {
        /// The task.
        task: &'static str,
        /// The seed.
        seed: u64,
        /// Why.
        #[source]
        source: Box<ControlError>,
    },
    /// The scripted expert could not run.
    #[error("task {task} seed {seed}: expert: {source}")]
    Expert {
        /// The task.
        task: &'static str,
        /// The seed.
        seed: u64,
        /// Why.
        #[source]
        source: Box<expert::ExpertError>,
    },
    /// Too few seeds the expert solves.
    #[error("task {task}: the expert solved {found} of {tried} seeds, {needed} needed")]
    TooFewSeeds {
        /// The task.
        task: &'static str,
        /// Seeds solved.
        found: usize,
        /// Seeds tried.
        tried: u64,
        /// Trials asked for.
        needed: usize,
    },
    /// Bad options.
    #[error("eval options: {0}")]
    Options(String),
    /// The policy was trained on scenes the evaluation would draw.
    #[error(
        "the policy was trained on seeds {overlap} of the {split}, which this evaluation draws \
         from (seeds {drawn}); evaluate on a split the policy never saw (`--split val` or \
         `--split test`), or train on data generated from the train split (seeds >= 10000)"
    )]
    SeedOverlap {
        /// The split (or `seed range` for a plain `--seed`).
        split: String,
        /// The seeds an evaluation could draw there.
        drawn: String,
        /// Those the policy was trained on.
        overlap: String,
    },
    /// Writing an output failed.
    #[error("write {path}: {why}")]
    Output {
        /// The file.
        path: PathBuf,
        /// Why.
        why: String,
    },
}

/// What to evaluate and how.
#[derive(Debug, Clone, PartialEq)]
pub struct EvalOptions {
    /// Tasks, in report order.
    pub tasks: Vec<Task>,
    /// Easy or Hard.
    pub setting: Setting,
    /// Trials per task (seeds the expert solves).
    pub trials: usize,
    /// Base seed: candidate seeds are `seed, seed + 1, …` (with `split`, counted from the
    /// split's first seed).
    pub seed: u64,
    /// The seed split drawn from ([`Split::first`] + `seed` onwards), if one is named; the
    /// policy must not have been trained on any seed of it.
    pub split: Option<Split>,
    /// Zero the learned flow's output ([`Policy::set_flow_off`]): the row of what the
    /// hand-written and fitted parts do alone.
    pub flow_off: bool,
    /// The command line that asked for this evaluation (written into the results).
    pub command: Option<String>,
    /// The robot.
    pub embodiment: Embodiment,
    /// Cut every trial at this many ticks (None: the task's own budget).
    pub max_ticks: Option<u64>,
    /// Actions executed per chunk before re-planning; `None`: the policy's own
    /// (`ModelConfig::n_action_steps`, else
    /// [`crate::runtime::policy::DEFAULT_REPLAN_EVERY`]).
    pub replan_every: Option<usize>,
    /// The scale of the flow's starting noise ([`Policy::set_noise_scale`]; 1 samples the
    /// learned distribution of chunks, 0 takes its centre); `None`: the policy's own
    /// (`ModelConfig::inference_noise_scale`, else 1).
    pub noise_scale: Option<f32>,
    /// Temporal ensembling's `m` ([`ControlOptions::ensemble`]); `None`: the newest chunk only.
    pub ensemble: Option<f64>,
    /// The keypose oracle ([`crate::eval::keypose_oracle`]): off; `Measure`, the pixel
    /// read-out's error along every rollout against the label the demonstration of the same
    /// scene gives at the policy's states; `Use`, the expert is given that label in place of
    /// the read-out's (a diagnostic: what a perfect read-out would give the closed loop).
    pub keypose_oracle: OracleMode,
    /// Worker threads (each loads its own copy of the policy); results do not depend on it.
    pub jobs: usize,
    /// Where to write the MCAP recordings (one file per task), if anywhere.
    pub record_dir: Option<PathBuf>,
    /// Show a progress bar on stderr.
    pub progress: bool,
}

impl EvalOptions {
    /// The paper's protocol: all six tasks, 20 trials, the G1 with grippers, re-planning and
    /// starting noise as the policy was exported to run (re-plan every 4 and noise 1 where it
    /// says nothing).
    pub fn new(setting: Setting, seed: u64) -> EvalOptions {
        EvalOptions {
            tasks: Task::ALL.to_vec(),
            setting,
            trials: 20,
            seed,
            split: None,
            flow_off: false,
            command: None,
            embodiment: Embodiment::G1Gripper,
            max_ticks: None,
            replan_every: None,
            noise_scale: None,
            ensemble: None,
            keypose_oracle: OracleMode::Off,
            jobs: 1,
            record_dir: None,
            progress: false,
        }
    }
}

/// One trial's deterministic result.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrialResult {
    /// The scene seed.
    pub seed: u64,
    /// All rubric items done.
    pub success: bool,
    /// Rubric score (items done / items).
    pub score: f64,
    /// Ticks run.
    pub ticks: u64,
    /// Each rubric item's flag.
    pub rubric: Vec<bool>,
    /// The closest a hand came to a free grasp site, cm (a grasp needs 3); how near a
    /// failing policy gets. Reports written before it existed: none.
    #[serde(default)]
    pub closest_grasp_cm: Option<f64>,
    /// The same at tick 0, before the policy moves (what holding still would get), cm.
    /// Reports written before it existed: none.
    #[serde(default)]
    pub start_grasp_cm: Option<f64>,
    /// Grasps made. Reports written before it existed: 0.
    #[serde(default)]
    pub grasps: usize,
    /// The tick the policy first commanded a gripper to close, if it did. Reports written
    /// before it existed: none.
    #[serde(default)]
    pub first_close_tick: Option<u64>,
    /// That hand's distance to the nearest free grasp site at that tick, cm (a grasp needs
    /// 3): whether the policy closes where its hand is. Reports written before it existed: none.
    #[serde(default)]
    pub first_close_grasp_cm: Option<f64>,
    /// The pixel read-out's error against the keypose oracle over the trial's re-plans (RMS
    /// per coordinate, cm), when the evaluation ran the oracle and the policy has a read-out.
    #[serde(default)]
    pub readout_error_cm: Option<f64>,
}

/// One task's results.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TaskResult {
    /// Task name.
    pub task: String,
    /// Seeds skipped because the scripted expert fails them.
    pub skipped_seeds: Vec<u64>,
    /// The trials, in seed order.
    pub trials: Vec<TrialResult>,
    /// Fraction of trials that succeeded.
    pub success_rate: f64,
    /// Mean rubric score.
    pub mean_score: f64,
}

fn unit_noise() -> f32 {
    1.0
}

/// A whole evaluation's deterministic results (the report's JSON).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalResults {
    /// The policy's manifest digest.
    pub policy_digest: String,
    /// The checkpoint the policy came from.
    pub source_checkpoint: String,
    /// `easy` or `hard`.
    pub setting: String,
    /// First candidate seed (within the split, when one is named, this is the absolute seed).
    pub seed: u64,
    /// The split the seeds came from (`val`, `test`; none: a plain seed range).
    #[serde(default)]
    pub split: Option<String>,
    /// The scene seeds the policy was trained on, as its signed manifest records them.
    #[serde(default)]
    pub training_seeds: SeedRanges,
    /// Whether the learned flow's output was zeroed (the hand-written parts alone).
    #[serde(default)]
    pub flow_off: bool,
    /// The command that produced these results, if it was given.
    #[serde(default)]
    pub command: Option<String>,
    /// Trials per task.
    pub trials: usize,
    /// Embodiment name.
    pub embodiment: String,
    /// Tick cap, if any.
    pub max_ticks: Option<u64>,
    /// Re-plan interval.
    pub replan_every: usize,
    /// The flow's starting-noise scale (reports written before it existed: 1).
    #[serde(default = "unit_noise")]
    pub noise_scale: f32,
    /// Temporal ensembling's `m`, if on (reports written before it existed: off).
    #[serde(default)]
    pub ensemble: Option<f64>,
    /// The keypose oracle's mode (`measure` or `use`), when it ran; reports written before it
    /// existed: none.
    #[serde(default)]
    pub keypose_oracle: Option<String>,
    /// Per task.
    pub tasks: Vec<TaskResult>,
    /// Mean of the per-task success rates.
    pub average_success: f64,
    /// Mean of the per-task mean scores.
    pub average_score: f64,
}

/// Timing of an evaluation (not deterministic; kept out of [`EvalResults`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalTiming {
    /// Ticks run in all.
    pub ticks: u64,
    /// Median per-tick latency, microseconds.
    pub tick_p50_us: u64,
    /// 99th percentile per-tick latency, microseconds.
    pub tick_p99_us: u64,
    /// Wall time of the whole evaluation, seconds.
    pub wall_s: f64,
}

/// Seeds `seed, seed + 1, …` the expert solves, `n` of them, and those it fails on the way.
pub fn expert_seeds(
    task: Task,
    setting: Setting,
    embodiment: Embodiment,
    seed: u64,
    n: usize,
) -> Result<(Vec<u64>, Vec<u64>), EvalError> {
    let opts = ExpertOptions {
        record_scenes: false,
        ..ExpertOptions::default()
    };
    let (mut ok, mut failed) = (Vec::new(), Vec::new());
    let limit = candidate_limit(n);
    let mut s = seed;
    while ok.len() < n && s - seed < limit {
        let r = expert::rollout(&EnvConfig::new(task, setting, s, embodiment), &opts).map_err(
            |source| EvalError::Expert {
                task: task.name(),
                seed: s,
                source: Box::new(source),
            },
        )?;
        if r.success {
            ok.push(s);
        } else {
            failed.push(s);
        }
        s += 1;
    }
    if ok.len() < n {
        return Err(EvalError::TooFewSeeds {
            task: task.name(),
            found: ok.len(),
            tried: s - seed,
            needed: n,
        });
    }
    Ok((ok, failed))
}

fn image_side(policy_px: usize) -> u32 {
    (policy_px as u32).clamp(MIN_IMAGE_SIZE, MAX_IMAGE_SIZE)
}

/// The env a trial runs in: the policy's image size and camera count.
pub fn trial_env_config(
    task: Task,
    setting: Setting,
    seed: u64,
    embodiment: Embodiment,
    policy: &Policy,
) -> EnvConfig {
    let mut c = EnvConfig::new(task, setting, seed, embodiment);
    c.image_size = image_side(policy.config().backbone.image_size);
    c.wrist_cameras = policy.config().backbone.n_cameras > 1;
    c
}

/// One trial to run.
pub(crate) struct Job {
    pub(crate) task: Task,
    pub(crate) seed: u64,
    pub(crate) index: usize,
}

/// One finished trial.
pub(crate) struct Done {
    pub(crate) index: usize,
    pub(crate) result: TrialResult,
    pub(crate) latencies: Vec<u64>,
    pub(crate) episode: Option<Episode>,
}

/// The inference settings an evaluation runs at: the options' where given, else the policy's.
#[derive(Debug, Clone, Copy)]
struct Settings {
    replan_every: usize,
    noise_scale: f32,
}

fn run_trial(
    slot: &PolicySlot,
    job: &Job,
    opts: &EvalOptions,
    settings: Settings,
    renderer: &mut Renderer,
) -> Result<Done, EvalError> {
    let active = slot.active();
    let cfg = {
        let p = active.lock().unwrap_or_else(|e| e.into_inner());
        trial_env_config(job.task, opts.setting, job.seed, opts.embodiment, &p)
    };
    let trial_err = |source| EvalError::Trial {
        task: job.task.name(),
        seed: job.seed,
        source: Box::new(source),
    };
    let mut env = Env::new(cfg.clone()).map_err(|e| trial_err(ControlError::Sim(e)))?;
    let oracle = match opts.keypose_oracle {
        OracleMode::Off => None,
        OracleMode::Measure | OracleMode::Use => Some(scene_oracle(job, opts, &env)?),
    };
    let copts = ControlOptions {
        replan_every: settings.replan_every,
        max_ticks: opts.max_ticks,
        noise_seed: mix_seed(opts.seed ^ job.seed, job.task as u64 + 1),
        record: opts.record_dir.is_some(),
        ensemble: opts.ensemble,
        noise_scale: Some(settings.noise_scale),
    };
    let mut watch =
        Diagnostics::new(&env, oracle).give_oracle(opts.keypose_oracle == OracleMode::Use);
    let out = run_episode_observed(&mut env, slot, &copts, renderer, &mut |_| {}, &mut watch)
        .map_err(trial_err)?;
    let diag = watch.finish(&env);
    let episode = opts.record_dir.as_ref().map(|_| {
        let obs = env.observation();
        let cameras = obs
            .cameras
            .iter()
            .map(|c| camera_info(c, &c.world_from_camera))
            .collect();
        Episode {
            meta: EpisodeMeta {
                episode_id: format!(
                    "eval-{}-{}-{}-{:06}",
                    cfg.embodiment.name(),
                    job.task.name(),
                    opts.setting.name(),
                    job.seed
                ),
                source: Source::Sim,
                embodiment: cfg.embodiment,
                task: job.task.name().to_string(),
                seed: job.seed,
                setting: opts.setting.name().to_string(),
                instruction: obs.instruction.clone(),
                control_hz: CONTROL_HZ,
                action_mask: cfg.embodiment.mask().to_vec(),
                cameras,
                embodiment_spec: None,
            },
            frames: out.frames.clone(),
            vqa: Vec::new(),
        }
    });
    Ok(Done {
        index: job.index,
        result: TrialResult {
            seed: job.seed,
            success: out.success,
            score: out.score,
            ticks: out.ticks,
            rubric: out.rubric.iter().map(|(_, d)| *d).collect(),
            closest_grasp_cm: diag.closest_grasp_site_m.map(|m| m * 100.0),
            start_grasp_cm: diag.start_grasp_site_m.map(|m| m * 100.0),
            grasps: diag.grasps,
            first_close_tick: diag.first_close.map(|(t, _)| t),
            first_close_grasp_cm: diag.first_close.and_then(|(_, d)| d).map(|m| m * 100.0),
            readout_error_cm: diag.readout_error.and_then(|e| e.rms_cm()),
        },
        latencies: out.latencies_us,
        episode,
    })
}

/// The keypose oracle of a trial's scene: the scripted expert's demonstration of the same
/// seed (Easy scenes hold still until a hand moves them, so its poses are the scene's).
fn scene_oracle(job: &Job, opts: &EvalOptions, env: &Env) -> Result<KeyposeOracle, EvalError> {
    let expert_opts = ExpertOptions {
        record_scenes: false,
        ..ExpertOptions::default()
    };
    let config = EnvConfig::new(job.task, opts.setting, job.seed, opts.embodiment);
    let demo = expert::rollout(&config, &expert_opts).map_err(|source| EvalError::Expert {
        task: job.task.name(),
        seed: job.seed,
        source: Box::new(source),
    })?;
    let actions: Vec<[f32; ACTION_DIM]> = demo.frames.iter().map(|f| f.action).collect();
    KeyposeOracle::from_demonstration(&actions, &opts.embodiment.mask(), &env.state()).ok_or_else(
        || {
            EvalError::Options(format!(
                "task {} seed {}: the expert's demonstration is empty, no keypose oracle",
                job.task.name(),
                job.seed
            ))
        },
    )
}

fn percentile(sorted: &[u64], q: f64) -> u64 {
    if sorted.is_empty() {
        return 0;
    }
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

/// The most candidate seeds [`expert_seeds`] tries for `trials` trials.
pub fn candidate_limit(trials: usize) -> u64 {
    (4 * trials as u64).max(8)
}

/// The first candidate seed: `opts.seed`, counted from the split's first seed when a split
/// is named; refused where the candidates would leave the split.
pub fn first_seed(opts: &EvalOptions) -> Result<u64, EvalError> {
    let Some(split) = opts.split else {
        return Ok(opts.seed);
    };
    let range = split.seeds();
    let first = range.start.saturating_add(opts.seed);
    if split == Split::Train {
        return Err(EvalError::Options(
            "--split train: the train split's seeds are for data generation; evaluate on \
             `val` (development decisions) or `test` (reported tables)"
                .into(),
        ));
    }
    if first.saturating_add(candidate_limit(opts.trials)) > range.end {
        return Err(EvalError::Options(format!(
            "--split {split} --seed {}: {} trials may try up to {} seeds from {first}, past the \
             split's last seed {}",
            opts.seed,
            opts.trials,
            candidate_limit(opts.trials),
            range.end - 1
        )));
    }
    Ok(first)
}

/// Refuses a policy trained on any seed the evaluation could draw: with a split, any seed
/// of the split (a development decision taken on one seed of it would leak); without, the
/// candidate seeds from `first`.
pub fn check_unseen(trained: &SeedRanges, opts: &EvalOptions, first: u64) -> Result<(), EvalError> {
    let (what, range) = match opts.split {
        Some(s) => (format!("{s} split"), s.seeds()),
        None => (
            "evaluation's seed range".to_string(),
            first..first.saturating_add(candidate_limit(opts.trials)),
        ),
    };
    let overlap = trained.intersect(range.clone());
    if overlap.is_empty() {
        return Ok(());
    }
    Err(EvalError::SeedOverlap {
        split: what,
        drawn: SeedRanges::from_pairs(&[[range.start, range.end]]).to_string(),
        overlap: overlap.to_string(),
    })
}

/// Runs the evaluation of the policy at `policy_dir` (verified against `key`).
pub fn evaluate(
    policy_dir: &Path,
    key: &VerifyingKey,
    opts: &EvalOptions,
) -> Result<(EvalResults, EvalTiming), EvalError> {
    let t0 = std::time::Instant::now();
    if opts.trials == 0 || opts.tasks.is_empty() || opts.replan_every == Some(0) || opts.jobs == 0 {
        return Err(EvalError::Options(
            "trials, tasks, replan_every and jobs must be at least 1".into(),
        ));
    }
    let mut first = Policy::load(policy_dir, key)?;
    let settings = Settings {
        replan_every: first.replan_every(opts.replan_every),
        noise_scale: opts.noise_scale.unwrap_or(first.noise_scale()),
    };
    // The control loop sets the scale on every policy it runs (`ControlOptions::noise_scale`);
    // setting it here refuses a bad one before any trial.
    first.set_noise_scale(settings.noise_scale)?;
    first.check_fits(opts.embodiment)?;
    if opts.keypose_oracle == OracleMode::Use && first.config().readouts.pixel_ridge.frames == 0 {
        return Err(EvalError::Options(
            "--keypose-oracle use: the policy has no pixel read-out (`pixel_ridge`) for the \
             oracle to replace"
                .into(),
        ));
    }
    first.set_flow_off(opts.flow_off);
    let base_seed = first_seed(opts)?;
    check_unseen(first.training_seeds(), opts, base_seed)?;
    let training_seeds = first.training_seeds().clone();
    let digest = first.digest().to_string();
    let source = first.source_checkpoint().to_string();
    // Seeds the expert solves, per task (deterministic, sequential).
    let mut jobs = Vec::new();
    let mut skipped = Vec::new();
    for &task in &opts.tasks {
        if !expert::supported(task, opts.embodiment) {
            return Err(EvalError::Options(format!(
                "task {} needs two arms; embodiment {} has one",
                task.name(),
                opts.embodiment.name()
            )));
        }
        let (ok, failed) =
            expert_seeds(task, opts.setting, opts.embodiment, base_seed, opts.trials)?;
        skipped.push(failed);
        for seed in ok {
            jobs.push(Job {
                task,
                seed,
                index: jobs.len(),
            });
        }
    }
    let bar = crate::datagen::common::progress_bar(jobs.len() as u64, opts.progress, "eval");
    let n_workers = opts.jobs.min(jobs.len()).max(1);
    let mut slots = vec![PolicySlot::new(first)];
    for _ in 1..n_workers {
        let mut p = Policy::load(policy_dir, key)?;
        p.set_flow_off(opts.flow_off);
        slots.push(PolicySlot::new(p));
    }
    let mut done: Vec<Result<Done, EvalError>> = Vec::new();
    std::thread::scope(|scope| {
        let mut handles = Vec::new();
        for (w, slot) in slots.iter().enumerate() {
            let mine: Vec<&Job> = jobs.iter().skip(w).step_by(n_workers).collect();
            let bar = &bar;
            let h = std::thread::Builder::new()
                .name(format!("eval-{w}"))
                .spawn_scoped(scope, move || {
                    let mut renderer = Renderer::new();
                    let mut out = Vec::new();
                    for job in mine {
                        let r = run_trial(slot, job, opts, settings, &mut renderer);
                        bar.inc(1);
                        let stop = r.is_err();
                        out.push(r);
                        if stop {
                            break;
                        }
                    }
                    out
                });
            handles.push(h);
        }
        for h in handles {
            match h {
                Ok(h) => match h.join() {
                    Ok(v) => done.extend(v),
                    Err(_) => done.push(Err(EvalError::Options("an eval worker panicked".into()))),
                },
                Err(e) => done.push(Err(EvalError::Options(format!("spawn eval worker: {e}")))),
            }
        }
    });
    bar.finish_and_clear();
    let mut done: Vec<Done> = done.into_iter().collect::<Result<_, _>>()?;
    done.sort_by_key(|d| d.index);
    let mut lat: Vec<u64> = done
        .iter()
        .flat_map(|d| d.latencies.iter().copied())
        .collect();
    lat.sort_unstable();
    if let Some(dir) = &opts.record_dir {
        report::write_recordings(dir, &opts.tasks, &jobs, &done)?;
    }
    let mut tasks = Vec::new();
    for (ti, &task) in opts.tasks.iter().enumerate() {
        let trials: Vec<TrialResult> = done
            .iter()
            .filter(|d| jobs[d.index].task == task)
            .map(|d| d.result.clone())
            .collect();
        let n = trials.len().max(1) as f64;
        tasks.push(TaskResult {
            task: task.name().to_string(),
            skipped_seeds: skipped[ti].clone(),
            success_rate: trials.iter().filter(|t| t.success).count() as f64 / n,
            mean_score: trials.iter().map(|t| t.score).sum::<f64>() / n,
            trials,
        });
    }
    let nt = tasks.len().max(1) as f64;
    let results = EvalResults {
        policy_digest: digest,
        source_checkpoint: source,
        setting: opts.setting.name().to_string(),
        seed: base_seed,
        split: opts.split.map(|s| s.name().to_string()),
        training_seeds,
        flow_off: opts.flow_off,
        command: opts.command.clone(),
        trials: opts.trials,
        embodiment: opts.embodiment.name().to_string(),
        max_ticks: opts.max_ticks,
        replan_every: settings.replan_every,
        noise_scale: settings.noise_scale,
        ensemble: opts.ensemble,
        keypose_oracle: (opts.keypose_oracle != OracleMode::Off)
            .then(|| opts.keypose_oracle.name().to_string()),
        average_success: tasks.iter().map(|t| t.success_rate).sum::<f64>() / nt,
        average_score: tasks.iter().map(|t| t.mean_score).sum::<f64>() / nt,
        tasks,
    };
    let timing = EvalTiming {
        ticks: lat.len() as u64,
        tick_p50_us: percentile(&lat, 0.5),
        tick_p99_us: percentile(&lat, 0.99),
        wall_s: t0.elapsed().as_secs_f64(),
    };
    Ok((results, timing))
}
