//! The control loop the robot runtime and evaluation share: at each tick of the sim's control
//! rate, cameras + state → policy → action chunk, executed `replan_every` steps and then
//! re-planned (openpi's chunk broker), each action → QP IK → the robot (inside
//! [`Env::step`]); per-tick latency recorded. Policies are swapped only at a tick boundary
//! through a [`PolicySlot`], so a swap never costs a tick.
//!
//! It must not verify or load policies (that is [`super::policy`] and the loader thread) nor
//! pace itself to wall-clock time (the robot process does that in its tick hook; evaluation
//! runs as fast as it can).

use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Instant;

use joyra_model::action_space::ACTION_DIM;
use joyra_model::tokens::ImageInput;
use joyra_sampler::episode::{Frame, Image};

use super::episode::{Episode, Observation};
use super::episode::{GripperPhase, PolicyOutput};
use super::policy::{Policy, PolicyError, DEFAULT_REPLAN_EVERY};
use crate::sim::env::{Env, SimError};
use crate::sim::render::Renderer;
use crate::sim::CONTROL_HZ;

/// Errors of a control loop run.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ControlError {
    /// The policy failed at a tick.
    #[error("tick {tick}: policy {digest}: {source}")]
    Policy {
        /// The tick.
        tick: u64,
        /// The policy that failed.
        digest: String,
        /// Why.
        #[source]
        source: PolicyError,
    },
    /// The world refused an action.
    #[error(transparent)]
    Sim(#[from] SimError),
    /// The options are unusable.
    #[error("control options: {0}")]
    Options(String),
}

/// A shared policy: the control loop locks it once per re-plan.
pub type SharedPolicy = Arc<Mutex<Policy>>;

pub(crate) fn lock(p: &SharedPolicy) -> MutexGuard<'_, Policy> {
    // A panic while holding the policy leaves it as it was before the call (inference only
    // reads the weights), so a poisoned lock is still usable.
    p.lock().unwrap_or_else(|e| e.into_inner())
}

enum Pending {
    Swap(SharedPolicy),
    Rollback,
}

struct SlotState {
    active: SharedPolicy,
    digest: String,
    /// Policies run before the active one, most recent last.
    history: Vec<(SharedPolicy, String)>,
    pending: Option<Pending>,
    swaps: u64,
}

/// The robot's current policy and what waits to replace it. Loader threads [`stage`] a
/// verified policy; the control loop applies it at the next tick boundary
/// ([`PolicySlot::at_tick_boundary`]).
///
/// [`stage`]: PolicySlot::stage
pub struct PolicySlot {
    state: Mutex<SlotState>,
}

impl std::fmt::Debug for PolicySlot {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PolicySlot")
            .field("active", &self.active_digest())
            .finish()
    }
}

impl PolicySlot {
    /// A slot running `policy`.
    pub fn new(policy: Policy) -> PolicySlot {
        let digest = policy.digest().to_string();
        PolicySlot {
            state: Mutex::new(SlotState {
                active: Arc::new(Mutex::new(policy)),
                digest,
                history: Vec::new(),
                pending: None,
                swaps: 0,
            }),
        }
    }

    fn st(&self) -> MutexGuard<'_, SlotState> {
        // Every critical section below only moves Arcs; a poisoned lock holds a consistent state.
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Queues `policy` to become active at the next tick boundary (replacing anything queued).
    pub fn stage(&self, policy: Policy) {
        self.st().pending = Some(Pending::Swap(Arc::new(Mutex::new(policy))));
    }

    /// Queues a return to the previous policy; false when there is none.
    pub fn stage_rollback(&self) -> bool {
        let mut s = self.st();
        if s.history.is_empty() {
            return false;
        }
        s.pending = Some(Pending::Rollback);
        true
    }

    /// Applies what is queued; returns the new active digest when it changed. Called by the
    /// control loop between two ticks.
    pub fn at_tick_boundary(&self) -> Option<String> {
        let mut s = self.st();
        match s.pending.take()? {
            Pending::Swap(p) => {
                let digest = lock(&p).digest().to_string();
                let old = std::mem::replace(&mut s.active, p);
                let old_digest = std::mem::replace(&mut s.digest, digest.clone());
                s.history.push((old, old_digest));
                s.swaps += 1;
                Some(digest)
            }
            Pending::Rollback => {
                let (p, d) = s.history.pop()?;
                s.active = p;
                s.digest = d.clone();
                s.swaps += 1;
                Some(d)
            }
        }
    }

    /// The active policy.
    pub fn active(&self) -> SharedPolicy {
        self.st().active.clone()
    }

    /// The active policy's digest.
    pub fn active_digest(&self) -> String {
        self.st().digest.clone()
    }

    /// Swaps applied so far (promotions and rollbacks).
    pub fn swaps(&self) -> u64 {
        self.st().swaps
    }
}

/// How the loop runs.
#[derive(Debug, Clone, PartialEq)]
pub struct ControlOptions {
    /// Execute this many actions of each chunk, then re-plan (1 ..= horizon; larger values are
    /// cut to the chunk's length).
    pub replan_every: usize,
    /// Stop after this many ticks even if the task's budget is larger.
    pub max_ticks: Option<u64>,
    /// Base seed of the flow's noise; re-plan `r` uses `mix(noise_seed, r)`.
    pub noise_seed: u64,
    /// Keep every tick's rendered images, state, action and subtask (for MCAP).
    pub record: bool,
    /// Temporal ensembling (ACT, Zhao et al., 2023) with this `m`: each tick executes the
    /// weighted mean of every chunk planned for it, the k-th plan (oldest first) weighted
    /// `exp(-m·k)`, instead of the newest chunk alone. `None`: the newest chunk only. It only
    /// matters when plans overlap (`replan_every` shorter than the chunk).
    pub ensemble: Option<f64>,
    /// The flow's starting-noise scale every policy the loop plans with runs at
    /// ([`Policy::set_noise_scale`]: 1 samples, 0 takes the centre of the learned
    /// distribution). It is set on the first policy and again on each one swapped in, so a
    /// promoted policy runs as the one it replaced did, and as evaluation ran it. `None`:
    /// each policy's own setting.
    pub noise_scale: Option<f32>,
}

impl Default for ControlOptions {
    fn default() -> Self {
        ControlOptions {
            replan_every: DEFAULT_REPLAN_EVERY,
            max_ticks: None,
            noise_seed: 0,
            record: false,
            ensemble: None,
            noise_scale: None,
        }
    }
}

/// What the loop reports to its hook after every tick.
#[derive(Debug, Clone, PartialEq)]
pub struct TickInfo {
    /// The tick just executed.
    pub tick: u64,
    /// Digest of the policy that produced its action.
    pub digest: String,
    /// Whether this tick re-planned.
    pub replanned: bool,
    /// Wall time of the tick (render, inference if any, IK, world), microseconds.
    pub latency_us: u64,
}

/// How an episode ended.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeOutcome {
    /// All rubric items done.
    pub success: bool,
    /// Items done / items.
    pub score: f64,
    /// Each rubric item and its flag.
    pub rubric: Vec<(String, bool)>,
    /// Ticks executed.
    pub ticks: u64,
    /// Inferences made.
    pub replans: u64,
    /// Per-tick latency, microseconds (not part of any deterministic result).
    pub latencies_us: Vec<u64>,
    /// Every tick, when recording.
    pub frames: Vec<Frame>,
}

/// Whether `m` is a usable temporal-ensembling weight ([`ControlOptions::ensemble`]).
pub fn check_ensemble(m: f64) -> Result<(), String> {
    if m.is_finite() && m >= 0.0 {
        Ok(())
    } else {
        Err(format!(
            "ensemble weight m = {m} must be a finite number ≥ 0"
        ))
    }
}

/// Whether `s` is a usable starting-noise scale ([`ControlOptions::noise_scale`]).
pub fn check_noise_scale(s: f32) -> Result<(), String> {
    if s.is_finite() && s >= 0.0 {
        Ok(())
    } else {
        Err(format!("noise scale {s} must be a finite number ≥ 0"))
    }
}

/// One future tick's ensemble: the weighted sum of the actions planned for it so far.
struct Ensembled {
    sum: [f64; ACTION_DIM],
    weight: f64,
    plans: i32,
}

impl Ensembled {
    fn new(a: &[f32; ACTION_DIM]) -> Ensembled {
        Ensembled {
            sum: a.map(f64::from),
            weight: 1.0,
            plans: 1,
        }
    }

    /// Adds the `plans`-th plan for this tick with ACT's weight `exp(-m·plans)`.
    fn add(&mut self, a: &[f32; ACTION_DIM], m: f64) {
        let w = (-m * f64::from(self.plans)).exp();
        for (s, x) in self.sum.iter_mut().zip(a) {
            *s += w * f64::from(*x);
        }
        self.weight += w;
        self.plans += 1;
    }

    fn mean(&self) -> [f32; ACTION_DIM] {
        self.sum.map(|s| (s / self.weight) as f32)
    }
}

/// SplitMix64 step: the seed of re-plan `r` from a base seed.
pub fn mix_seed(base: u64, r: u64) -> u64 {
    let mut z = base ^ r.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// What watches an episode beside the loop (evaluation's diagnostics, `crate::eval::diagnostics`;
/// DAgger's snapshots): it sees the world and the plans, and changes nothing but what
/// [`EpisodeWatcher::keypose_for_policy`] gives the policy. Every method defaults to nothing.
pub trait EpisodeWatcher {
    /// The world before a tick is planned and executed.
    fn before_tick(&mut self, _env: &Env) {}
    /// The world as the episode left it.
    fn ended(&mut self, _env: &Env) {}
    /// At a re-plan: a next keypose to give the policy in place of its read-out's
    /// (`PolicyObservation::oracle_keypose`); `None`: the policy's own.
    fn keypose_for_policy(
        &mut self,
        _state: &[f32; ACTION_DIM],
        _grippers: &GripperPhase,
    ) -> Option<[f32; 6]> {
        None
    }
    /// The policy planned `out` at a re-plan from `state`.
    fn planned(
        &mut self,
        _state: &[f32; ACTION_DIM],
        _grippers: &GripperPhase,
        _out: &PolicyOutput,
    ) {
    }
    /// `action` is about to be executed at `tick`, from the world `env` shows.
    fn executing(&mut self, _env: &Env, _tick: u64, _action: &[f32; ACTION_DIM]) {}
}

/// A watcher that watches nothing.
impl EpisodeWatcher for () {}

/// Runs one episode of `env` under the slot's policy until the task is done or out of ticks.
/// `hook` sees every tick (the robot paces and publishes there). The outcome is a pure
/// function of (env config, policies, options) as long as the slot does not change.
pub fn run_episode(
    env: &mut Env,
    slot: &PolicySlot,
    opts: &ControlOptions,
    renderer: &mut Renderer,
    hook: &mut dyn FnMut(&TickInfo),
) -> Result<EpisodeOutcome, ControlError> {
    run_episode_observed(env, slot, opts, renderer, hook, &mut ())
}

/// As [`run_episode`], with `watcher` beside the loop ([`EpisodeWatcher`]: evaluation's
/// diagnostics, DAgger's snapshots of the world for the expert to take over).
pub fn run_episode_observed(
    env: &mut Env,
    slot: &PolicySlot,
    opts: &ControlOptions,
    renderer: &mut Renderer,
    hook: &mut dyn FnMut(&TickInfo),
    watcher: &mut dyn EpisodeWatcher,
) -> Result<EpisodeOutcome, ControlError> {
    if opts.replan_every == 0 {
        return Err(ControlError::Options(
            "replan_every must be at least 1".into(),
        ));
    }
    if let Some(m) = opts.ensemble {
        check_ensemble(m).map_err(ControlError::Options)?;
    }
    if let Some(s) = opts.noise_scale {
        check_noise_scale(s).map_err(ControlError::Options)?;
    }
    let embodiment = env.config().embodiment;
    let budget = env.config().task.max_ticks();
    let max_ticks = opts.max_ticks.map_or(budget, |m| m.min(budget));
    let mut queue: Vec<[f32; ACTION_DIM]> = Vec::new();
    // Temporal ensembling's running sums for the ticks ahead (aligned with `queue`).
    let mut ensemble: Vec<Ensembled> = Vec::new();
    let mut next = 0usize;
    let mut executed = 0usize;
    let mut subtask = String::new();
    let mut replans = 0u64;
    let mut latencies = Vec::new();
    let mut frames = Vec::new();
    let mut rgb: Vec<Vec<u8>> = Vec::new();
    let mut policy = slot.active();
    let mut digest = slot.active_digest();
    let at_noise_scale = |p: &SharedPolicy, digest: &str, tick: u64| match opts.noise_scale {
        Some(s) => lock(p)
            .set_noise_scale(s)
            .map_err(|source| ControlError::Policy {
                tick,
                digest: digest.to_string(),
                source,
            }),
        None => Ok(()),
    };
    at_noise_scale(&policy, &digest, env.tick())?;
    // What the policy remembers of this episode: first frame, states, toggles, waypoints.
    let mut episode = Episode::new(&env.state());
    while env.tick() < max_ticks {
        watcher.before_tick(env);
        let t0 = Instant::now();
        if let Some(d) = slot.at_tick_boundary() {
            policy = slot.active();
            digest = d;
            at_noise_scale(&policy, &digest, env.tick())?;
            // A new policy plans from this tick on; the old chunk is dropped.
            queue.clear();
            ensemble.clear();
        }
        let tick = env.tick();
        let replan = next >= queue.len() || executed >= opts.replan_every;
        let obs = env.observation();
        if replan || opts.record {
            rgb.resize_with(obs.cameras.len(), Vec::new);
            for (cam, buf) in obs.cameras.iter().zip(rgb.iter_mut()) {
                renderer.render_into(&obs.scene, cam, buf);
            }
        }
        if replan {
            let images: Vec<ImageInput> = obs
                .cameras
                .iter()
                .zip(&rgb)
                .map(|(c, b)| ImageInput {
                    width: c.width,
                    height: c.height,
                    rgb: b,
                })
                .collect();
            let now = Observation {
                images: &images,
                state: &obs.state,
                instruction: &obs.instruction,
            };
            let oracle_keypose = watcher.keypose_for_policy(&obs.state, episode.grippers());
            episode.keep_first_frame(&now);
            let out = {
                let first = episode.first_frame();
                let seen = episode.observation(&now, &first, oracle_keypose);
                lock(&policy).plan(&seen, embodiment, mix_seed(opts.noise_seed, replans))
            }
            .map_err(|source| ControlError::Policy {
                tick,
                digest: digest.clone(),
                source,
            })?;
            episode.planned(&out);
            watcher.planned(&obs.state, episode.grippers(), &out);
            if out.actions.is_empty() {
                return Err(ControlError::Policy {
                    tick,
                    digest: digest.clone(),
                    source: PolicyError::Observation("the policy returned an empty chunk".into()),
                });
            }
            queue = match opts.ensemble {
                None => out.actions,
                Some(m) => {
                    // The ticks already executed leave the sums; the new chunk joins the rest.
                    ensemble.drain(..next.min(ensemble.len()));
                    for (i, a) in out.actions.iter().enumerate() {
                        match ensemble.get_mut(i) {
                            Some(e) => e.add(a, m),
                            None => ensemble.push(Ensembled::new(a)),
                        }
                    }
                    ensemble.iter().map(Ensembled::mean).collect()
                }
            };
            subtask = out.subtask;
            next = 0;
            executed = 0;
            replans += 1;
        }
        let action = queue[next];
        next += 1;
        executed += 1;
        watcher.executing(env, tick, &action);
        episode.executed(&obs.state, &action);
        let result = env.step(&action)?;
        let latency_us = t0.elapsed().as_micros() as u64;
        latencies.push(latency_us);
        if opts.record {
            frames.push(Frame {
                timestamp_ns: (tick as f64 * 1e9 / CONTROL_HZ).round() as u64,
                images: obs
                    .cameras
                    .iter()
                    .zip(&rgb)
                    .map(|(c, b)| Image {
                        camera: c.name.clone(),
                        width: c.width,
                        height: c.height,
                        rgb: b.clone(),
                    })
                    .collect(),
                state: obs.state.to_vec(),
                action: action.to_vec(),
                subtask: subtask.clone(),
            });
        }
        hook(&TickInfo {
            tick,
            digest: digest.clone(),
            replanned: replan,
            latency_us,
        });
        if result.done {
            break;
        }
    }
    watcher.ended(env);
    Ok(EpisodeOutcome {
        success: env.success(),
        score: env.rubric_score(),
        rubric: env.rubric(),
        ticks: env.tick(),
        replans,
        latencies_us: latencies,
        frames,
    })
}
