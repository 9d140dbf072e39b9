//! Scripted experts: one per task, waypoints in the world frame tracked through the step API
//! (so through the QP IK), with per-phase subtask text. They produce the demonstrations that
//! data generation records.
//!
//! A waypoint move interpolates the commanded tool pose toward the target at
//! [`EXPERT_SPEED_M_S`] / [`EXPERT_RATE_RAD_S`], then waits until the arm is there. Grasp
//! orientations: top-down for the headphones, mouse, croissant, medicines, bag strap and oven
//! door handle; from the front for the cup and the tray handle; from the side for the plates.
//!
//! Which embodiments each expert supports: all four (`g1_gripper`, `g1_dexterous`,
//! `single_arm_gripper`, `human_hand`) for Headphones, Mouse, Cup and Croissant (right arm
//! only); only the two G1 embodiments for Food Scraps and Remedy (they need both arms).
//!
//! [`ExpertOptions`] adds what a human operator does (the "real" source): hesitation (pauses
//! before moves), small corrections (overshoot beside the target, then correct), and action
//! latency (the robot executes the action of `latency_ticks` ago). With the defaults the
//! expert is the clean "sim" source.
//!
//! [`ExpertOptions::dart_noise_m`] injects noise the DART way (Laskey et al., 2017, "DART:
//! Noise Injection for Robust Imitation Learning"): during the expert's transport moves the
//! robot executes the command plus a slowly varying offset, while the frame records the clean
//! command. The demonstrations then visit states beside the expert's path and label them with
//! the way back, which is what a cloned policy needs once its own errors take it off the path.
//! Final approaches, grasps and releases stay clean, so most demonstrations still succeed
//! (data generation drops the rest).
//!
//! It must not render and must not change the world's rules.

use std::collections::VecDeque;

mod scripts;

use joyra_model::action_space::{self, Embodiment, ACTION_DIM};
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use super::env::{Env, EnvConfig, SimError};
use super::kinematics::{pose_distance, pose_from_axes};
use super::objects::{Attach, ObjectId};
use super::robot::{ArmSide, Effector};
use super::scene::{Camera, Scene};
use super::tasks::{food_scraps as food_task, remedy as remedy_task, Setting, Task};

/// Tool speed of the expert's moves, m/s.
pub const EXPERT_SPEED_M_S: f64 = 0.25;
/// Tool angular rate of the expert's moves, rad/s.
pub const EXPERT_RATE_RAD_S: f64 = 1.5;
/// A move is done when the tool is this close to its target, m.
pub const REACH_TOL_M: f64 = 0.006;
/// … and this close in rotation, rad.
pub const REACH_TOL_RAD: f64 = 0.06;

/// Knobs of the operator model.
#[derive(Debug, Clone, PartialEq)]
pub struct ExpertOptions {
    /// Seed of the operator's own randomness (pauses, corrections).
    pub seed: u64,
    /// Chance of a pause (4–15 ticks) before each move.
    pub hesitation_prob: f64,
    /// Chance of an overshoot-then-correct on each final approach.
    pub correction_prob: f64,
    /// Ticks between commanding an action and the robot executing it.
    pub latency_ticks: usize,
    /// Record a scene snapshot per frame (turn off to measure rollouts alone).
    pub record_scenes: bool,
    /// DART noise: the stationary standard deviation, per axis, of the tool-position offset
    /// (metres) the robot executes on top of the recorded command during transport moves.
    /// 0 turns it off.
    pub dart_noise_m: f64,
}

impl Default for ExpertOptions {
    fn default() -> Self {
        ExpertOptions {
            seed: 0,
            hesitation_prob: 0.0,
            correction_prob: 0.0,
            latency_ticks: 0,
            record_scenes: true,
            dart_noise_m: 0.0,
        }
    }
}

impl ExpertOptions {
    /// The operator of the "real" source: some hesitation and corrections, 2 ticks (100 ms) of
    /// latency.
    pub fn real(seed: u64) -> ExpertOptions {
        ExpertOptions {
            seed,
            hesitation_prob: 0.15,
            correction_prob: 0.25,
            latency_ticks: 2,
            record_scenes: true,
            dart_noise_m: 0.0,
        }
    }
}

/// One recorded tick.
#[derive(Debug, Clone, PartialEq)]
pub struct RolloutFrame {
    /// Tick index (time = tick / 20 s).
    pub tick: u64,
    /// State before the action (unified layout).
    pub state: [f32; ACTION_DIM],
    /// The action the operator commanded at this tick (unified layout).
    pub action: [f32; ACTION_DIM],
    /// The subtask being done ("grasp the mouse").
    pub subtask: String,
    /// The scene before the action (empty when `record_scenes` is off).
    pub scene: Option<Scene>,
    /// The cameras before the action (the head camera first).
    pub cameras: Vec<Camera>,
}

/// A whole demonstration.
#[derive(Debug, Clone, PartialEq)]
pub struct Rollout {
    /// What was run.
    pub config: EnvConfig,
    /// The instruction.
    pub instruction: String,
    /// Every tick.
    pub frames: Vec<RolloutFrame>,
    /// All rubric items done at the end.
    pub success: bool,
    /// The rubric at the end.
    pub rubric: Vec<(String, bool)>,
    /// Items done / items.
    pub score: f64,
}

/// Why an expert could not run.
#[derive(Debug, thiserror::Error, PartialEq)]
#[non_exhaustive]
pub enum ExpertError {
    /// The world refused the configuration or an action.
    #[error(transparent)]
    Sim(#[from] SimError),
    /// No expert for this task on this embodiment.
    #[error("no scripted expert for task `{task}` on embodiment `{embodiment}` (two-arm tasks need g1_gripper or g1_dexterous)")]
    Unsupported {
        /// The task.
        task: &'static str,
        /// The embodiment.
        embodiment: &'static str,
    },
}

/// Whether an expert exists for `task` on `embodiment`.
pub fn supported(task: Task, embodiment: Embodiment) -> bool {
    !task.needs_two_arms() || matches!(embodiment, Embodiment::G1Gripper | Embodiment::G1Dexterous)
}

/// Run the scripted expert of `config.task` and record every tick.
pub fn rollout(config: &EnvConfig, options: &ExpertOptions) -> Result<Rollout, ExpertError> {
    if !supported(config.task, config.embodiment) {
        return Err(ExpertError::Unsupported {
            task: config.task.name(),
            embodiment: config.embodiment.name(),
        });
    }
    takeover(Env::new(config.clone())?, options)
}

/// Whether a hand of `env`'s robot holds something (an object or an articulated handle).
pub fn holding(env: &Env) -> bool {
    (0..env.world.objects.len()).any(|id| env.world.holder(id).is_some())
}

/// Run the scripted expert of `env`'s task from wherever the world is now (a policy may have
/// driven it for a while: DAgger's takeover) to the end of the episode's budget, recording
/// every tick from here on. The script reads the objects where they lie, so it recovers from a
/// policy's misses; it starts with open hands, so a takeover while a hand holds something
/// ([`holding`]) would drop it first: the caller decides whether to take over there.
pub fn takeover(env: Env, options: &ExpertOptions) -> Result<Rollout, ExpertError> {
    let config = env.config().clone();
    if !supported(config.task, config.embodiment) {
        return Err(ExpertError::Unsupported {
            task: config.task.name(),
            embodiment: config.embodiment.name(),
        });
    }
    let mut d = Driver::new(env, options);
    let outcome = match config.task {
        Task::Headphones => scripts::headphones(&mut d),
        Task::Mouse => scripts::mouse(&mut d),
        Task::Cup => scripts::cup(&mut d),
        Task::Croissant => scripts::croissant(&mut d),
        Task::FoodScraps => scripts::food_scraps(&mut d),
        Task::Remedy => scripts::remedy(&mut d),
    };
    match outcome {
        Ok(()) | Err(Stop::Done) => {}
        Err(Stop::Sim(e)) => return Err(ExpertError::Sim(e)),
    }
    // Let things settle and the rubric latch.
    d.subtask = "done".to_string();
    let _ = d.wait(3);
    let env = &d.env;
    Ok(Rollout {
        config,
        instruction: env.instruction().to_string(),
        frames: d.frames,
        success: env.success(),
        rubric: env.rubric(),
        score: env.rubric_score(),
    })
}

/// The seeds `0..n` on which the expert fails `task` in `setting` on `embodiment` (evaluation
/// skips them, as RoboTwin does). Runs the expert without recording scenes.
pub fn expert_failed_seeds(
    task: Task,
    setting: Setting,
    embodiment: Embodiment,
    n: u64,
) -> Result<Vec<u64>, ExpertError> {
    let mut failed = Vec::new();
    let opts = ExpertOptions {
        record_scenes: false,
        ..ExpertOptions::default()
    };
    for seed in 0..n {
        let r = rollout(&EnvConfig::new(task, setting, seed, embodiment), &opts)?;
        if !r.success {
            failed.push(seed);
        }
    }
    Ok(failed)
}

enum Stop {
    /// The episode's tick budget is spent (or the task succeeded early).
    Done,
    /// The world refused an action.
    Sim(SimError),
}

impl From<SimError> for Stop {
    fn from(e: SimError) -> Stop {
        Stop::Sim(e)
    }
}

type Step = Result<(), Stop>;

struct Driver {
    env: Env,
    /// Commanded tool pose per arm (world frame), left then right.
    cmd: Vec<(ArmSide, Isometry3<f64>)>,
    closed: Vec<(ArmSide, bool)>,
    subtask: String,
    frames: Vec<RolloutFrame>,
    rng: ChaCha8Rng,
    opts: ExpertOptions,
    queue: VecDeque<[f32; ACTION_DIM]>,
    prev_action: [f32; ACTION_DIM],
    /// DART's offset per arm (world frame, metres), left then right.
    dart: Vec<(ArmSide, Vector3<f64>)>,
    /// DART's own randomness (apart from the operator's, so a noise level leaves the operator's
    /// pauses and corrections as they were).
    dart_rng: ChaCha8Rng,
    /// Whether the current ticks belong to a transport move (DART noise applies).
    transport: bool,
}

/// DART's offset is an Ornstein–Uhlenbeck process: it relaxes towards 0 by this fraction per
/// tick (a time constant of 10 ticks, 0.5 s), slow enough for the arm to follow it.
const DART_RELAX_PER_TICK: f64 = 0.1;

/// Tool rotation for a top-down grasp whose fingers close along world direction `yaw`.
fn down(yaw: f64) -> UnitQuaternion<f64> {
    pose_from_axes(
        Point3::origin(),
        Vector3::new(yaw.cos(), yaw.sin(), 0.0),
        -Vector3::z(),
    )
    .rotation
}

/// Of `yaw` and `yaw + π` (the same grasp for symmetric fingers), the one nearest −π/2 (the
/// arms' rest).
fn near_rest(yaw: f64) -> f64 {
    nearest_yaw(yaw, -std::f64::consts::FRAC_PI_2)
}

/// Of `yaw` and `yaw + π`, the one nearest `around`. The choice flips where `yaw` is a quarter
/// turn from `around`, and nearly the same scene then gets two grasps half a turn apart: a
/// task passes an `around` a quarter turn from every yaw its objects take. The headphones and
/// the medicine boxes lie within half a radian of yaw 0, a quarter turn from the arms' rest,
/// so [`near_rest`] flipped in the middle of their range, and the grasp's rotation was one of
/// two values ±1.4 rad apart by the sign of a small yaw: no read-out of the pixels
/// reads that, and a flow with its noise at 0 averages the two.
fn nearest_yaw(yaw: f64, around: f64) -> f64 {
    let wrap = |a: f64| {
        (a + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI
    };
    let a = wrap(yaw);
    let b = wrap(yaw + std::f64::consts::PI);
    if (wrap(a - around)).abs() <= (wrap(b - around)).abs() {
        a
    } else {
        b
    }
}

/// Tool rotation with approach axis `z` and closing axis `x` (world directions).
fn axes(x: Vector3<f64>, z: Vector3<f64>) -> UnitQuaternion<f64> {
    pose_from_axes(Point3::origin(), x, z).rotation
}

fn pose(p: Point3<f64>, r: UnitQuaternion<f64>) -> Isometry3<f64> {
    Isometry3::from_parts(Translation3::from(p.coords), r)
}

fn yaw_of(iso: &Isometry3<f64>) -> f64 {
    let x = iso.rotation * Vector3::x();
    x.y.atan2(x.x)
}

impl Driver {
    fn new(env: Env, opts: &ExpertOptions) -> Driver {
        let cmd: Vec<(ArmSide, Isometry3<f64>)> = env
            .robot
            .arms
            .iter()
            .map(|a| (a.side, a.world_from_tool()))
            .collect();
        let closed = env.robot.arms.iter().map(|a| (a.side, false)).collect();
        let dart = env
            .robot
            .arms
            .iter()
            .map(|a| (a.side, Vector3::zeros()))
            .collect();
        let mut d = Driver {
            env,
            cmd,
            closed,
            subtask: "start".to_string(),
            frames: Vec::new(),
            rng: ChaCha8Rng::seed_from_u64(opts.seed ^ 0x0e78_e127),
            opts: opts.clone(),
            queue: VecDeque::new(),
            prev_action: [0.0; ACTION_DIM],
            dart,
            dart_rng: ChaCha8Rng::seed_from_u64(opts.seed ^ 0xda27_0015),
            transport: false,
        };
        d.prev_action = d.env.state();
        d
    }

    fn world_id(&self, name: &str) -> ObjectId {
        // Task builders always create the objects their expert names.
        self.env.world.id(name).unwrap_or(usize::MAX)
    }

    fn obj_pose(&self, id: ObjectId) -> Isometry3<f64> {
        self.env
            .world
            .objects
            .get(id)
            .map(|o| o.world_from_object)
            .unwrap_or_else(Isometry3::identity)
    }

    fn site(&self, id: ObjectId, k: usize) -> Point3<f64> {
        self.env
            .world
            .grasp_site(id, k)
            .unwrap_or_else(Point3::origin)
    }

    fn tool(&self, side: ArmSide) -> Isometry3<f64> {
        self.env
            .robot
            .arm(side)
            .map(|a| a.world_from_tool())
            .unwrap_or_else(Isometry3::identity)
    }

    fn cmd_of(&self, side: ArmSide) -> Isometry3<f64> {
        self.cmd
            .iter()
            .find(|(s, _)| *s == side)
            .map(|(_, p)| *p)
            .unwrap_or_else(Isometry3::identity)
    }

    fn set_cmd(&mut self, side: ArmSide, p: Isometry3<f64>) {
        if let Some(e) = self.cmd.iter_mut().find(|(s, _)| *s == side) {
            e.1 = p;
        }
    }

    /// The command as a unified action vector.
    fn action(&self) -> [f32; ACTION_DIM] {
        self.action_offset(false)
    }

    /// The command, with DART's offsets added to the tool positions when `with_dart`.
    fn action_offset(&self, with_dart: bool) -> [f32; ACTION_DIM] {
        let mut a = [0.0f32; ACTION_DIM];
        let base_from_camera = self.env.robot.head_camera.world_from_camera;
        for arm in &self.env.robot.arms {
            let g = arm.side.pose_group();
            let mut cmd = self.cmd_of(arm.side);
            if with_dart {
                if let Some((_, off)) = self.dart.iter().find(|(s, _)| *s == arm.side) {
                    cmd.translation.vector += off;
                }
            }
            let prev = self.prev_action[g.range()].to_vec();
            // The vector has ACTION_DIM entries and g is a pose group: this cannot fail.
            let _ = action_space::write_arm_pose(&mut a, g, &base_from_camera, &cmd, Some(&prev));
            let closed = self
                .closed
                .iter()
                .find(|(s, _)| *s == arm.side)
                .map(|(_, c)| *c)
                .unwrap_or(false);
            match arm.effector {
                Effector::Gripper { .. } => {
                    a[arm.side.gripper_index()] = if closed { 0.0 } else { 1.0 }
                }
                Effector::Hand { .. } => {
                    let profile = [0.7, 0.8, 0.9, 0.9, 0.9, 0.85];
                    for (k, i) in arm.side.hand_group().range().enumerate() {
                        a[i] = if closed { profile[k] } else { 0.0 };
                    }
                }
            }
        }
        a
    }

    /// Advance DART's offsets by one tick (they relax to 0 outside transport moves).
    fn step_dart(&mut self) {
        let sigma = self.opts.dart_noise_m;
        let transport = self.transport;
        // Stationary std `sigma` for x' = (1 - θ) x + s·n: s = sigma·sqrt(1 - (1 - θ)²).
        let keep = 1.0 - DART_RELAX_PER_TICK;
        let s = sigma * (1.0 - keep * keep).sqrt();
        for (_, off) in self.dart.iter_mut() {
            if transport {
                let n = Vector3::from_fn(|_, _| self.dart_rng.sample::<f64, _>(StandardNormal));
                *off = *off * keep + n * s;
            } else {
                // Back on the path quickly (3 ticks to a third) before a grasp or release.
                *off *= 0.7;
            }
        }
    }

    fn tick(&mut self) -> Step {
        let action = self.action();
        self.prev_action = action;
        let executed = if self.opts.dart_noise_m > 0.0 {
            self.step_dart();
            self.action_offset(true)
        } else {
            action
        };
        self.queue.push_back(executed);
        let applied = if self.queue.len() > self.opts.latency_ticks {
            self.queue.pop_front().unwrap_or(executed)
        } else {
            self.queue[0]
        };
        let (scene, cameras) = if self.opts.record_scenes {
            let o = self.env.observation();
            (Some(o.scene), o.cameras)
        } else {
            (None, Vec::new())
        };
        self.frames.push(RolloutFrame {
            tick: self.env.tick(),
            state: self.env.state(),
            action,
            subtask: self.subtask.clone(),
            scene,
            cameras,
        });
        let r = self.env.step(&applied)?;
        if r.done {
            return Err(Stop::Done);
        }
        Ok(())
    }

    fn wait(&mut self, n: usize) -> Step {
        for _ in 0..n {
            self.tick()?;
        }
        Ok(())
    }

    fn maybe_hesitate(&mut self) -> Step {
        if self.opts.hesitation_prob > 0.0
            && self.rng.gen_bool(self.opts.hesitation_prob.clamp(0.0, 1.0))
        {
            let n = self.rng.gen_range(4..=15);
            self.wait(n)?;
        }
        Ok(())
    }

    /// Interpolate the command to `target`, then wait for the arm to get there.
    fn glide(&mut self, side: ArmSide, target: Isometry3<f64>) -> Step {
        let dt = 1.0 / super::CONTROL_HZ;
        let start = self.cmd_of(side);
        let (dp, dr) = pose_distance(&start, &target);
        let n = ((dp / (EXPERT_SPEED_M_S * dt))
            .max(dr / (EXPERT_RATE_RAD_S * dt))
            .ceil() as usize)
            .max(1);
        for k in 1..=n {
            let s = k as f64 / n as f64;
            let t = start.translation.vector.lerp(&target.translation.vector, s);
            let r = start.rotation.slerp(&target.rotation, s);
            self.set_cmd(side, Isometry3::from_parts(Translation3::from(t), r));
            self.tick()?;
        }
        // DART's noise stops once the command is at the target: settling stays clean.
        self.transport = false;
        self.set_cmd(side, target);
        for _ in 0..40 {
            let (p, r) = pose_distance(&self.tool(side), &target);
            if p < REACH_TOL_M && r < REACH_TOL_RAD {
                break;
            }
            self.tick()?;
        }
        Ok(())
    }

    /// A transport move, with the operator's hesitation (and DART's noise, when on).
    fn go(&mut self, side: ArmSide, target: Isometry3<f64>) -> Step {
        self.maybe_hesitate()?;
        self.transport = true;
        let r = self.glide(side, target);
        self.transport = false;
        r
    }

    /// A final approach (before a grasp or release), with the operator's corrections.
    fn approach(&mut self, side: ArmSide, target: Isometry3<f64>) -> Step {
        self.maybe_hesitate()?;
        if self.opts.correction_prob > 0.0
            && self.rng.gen_bool(self.opts.correction_prob.clamp(0.0, 1.0))
        {
            let a = self.rng.gen_range(0.0..std::f64::consts::TAU);
            let r = self.rng.gen_range(0.01..0.025);
            let off = Vector3::new(r * a.cos(), r * a.sin(), 0.012);
            let mut miss = target;
            miss.translation.vector += off;
            self.glide(side, miss)?;
            self.wait(3)?;
        }
        self.glide(side, target)
    }

    fn grip(&mut self, side: ArmSide, closed: bool) -> Step {
        if let Some(e) = self.closed.iter_mut().find(|(s, _)| *s == side) {
            e.1 = closed;
        }
        self.wait(6 + self.opts.latency_ticks)
    }

    /// Move the tool up by `dz` keeping its rotation.
    fn lift(&mut self, side: ArmSide, dz: f64) -> Step {
        let mut t = self.cmd_of(side);
        t.translation.vector.z += dz;
        self.go(side, t)
    }

    /// The tool pose that puts held object `id` at `object_target`.
    fn tool_for_object(
        &self,
        side: ArmSide,
        id: ObjectId,
        object_target: &Isometry3<f64>,
    ) -> Isometry3<f64> {
        let tool_from_object = match self.env.world.objects.get(id).map(|o| &o.attach) {
            Some(Attach::Held {
                side: s,
                tool_from_object,
            }) if *s == side => *tool_from_object,
            _ => self.tool(side).inverse() * self.obj_pose(id),
        };
        object_target * tool_from_object.inverse()
    }

    /// Reach above `grasp`, descend, close, lift by `lift_m`.
    fn pick(
        &mut self,
        side: ArmSide,
        name: &str,
        grasp: Isometry3<f64>,
        pre: Vector3<f64>,
        lift_m: f64,
    ) -> Step {
        self.subtask = format!("reach {name}");
        let mut above = grasp;
        above.translation.vector += pre;
        self.go(side, above)?;
        self.subtask = format!("grasp {name}");
        self.approach(side, grasp)?;
        self.grip(side, true)?;
        self.subtask = format!("lift {name}");
        self.lift(side, lift_m)
    }

    /// Carry a held object so it sits at `object_target` (via a point `hover_m` above), open.
    fn place(
        &mut self,
        side: ArmSide,
        id: ObjectId,
        what: &str,
        onto: &str,
        object_target: Isometry3<f64>,
        hover_m: f64,
    ) -> Step {
        self.subtask = format!("move {what} to {onto}");
        let mut hover = object_target;
        hover.translation.vector.z += hover_m;
        let t = self.tool_for_object(side, id, &hover);
        self.go(side, t)?;
        self.subtask = format!("place {what} {onto}");
        let t = self.tool_for_object(side, id, &object_target);
        self.approach(side, t)?;
        self.grip(side, false)?;
        self.subtask = "retreat".to_string();
        self.lift(side, 0.08)
    }
}
