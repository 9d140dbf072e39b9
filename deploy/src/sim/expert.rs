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
        Task::Headphones => headphones(&mut d),
        Task::Mouse => mouse(&mut d),
        Task::Cup => cup(&mut d),
        Task::Croissant => croissant(&mut d),
        Task::FoodScraps => food_scraps(&mut d),
        Task::Remedy => remedy(&mut d),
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
/// two values ±1.4 rad apart by the sign of a small yaw (recipe 20): no read-out of the pixels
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

fn headphones(d: &mut Driver) -> Step {
    let side = ArmSide::Right;
    let id = d.world_id("headphones");
    let bracket = d.world_id("bracket");
    let site = d.site(id, 0);
    let yaw = nearest_yaw(yaw_of(&d.obj_pose(id)), 0.0);
    d.pick(
        side,
        "the headphones",
        pose(site, down(yaw)),
        Vector3::new(0.0, 0.0, 0.08),
        0.2,
    )?;
    // The headband over the middle of the hook's arm, 3 cm above it.
    let Some(super::objects::Role::Hook { arm_point, .. }) =
        d.env.world.objects.get(bracket).map(|o| o.role.clone())
    else {
        return Ok(());
    };
    let arm_world = d.obj_pose(bracket) * arm_point;
    let tool = d.tool(side);
    let held_site = d.site(id, 0);
    let site_from_tool = held_site - Point3::from(tool.translation.vector);
    let goal = |dz: f64| {
        let mut t = tool;
        t.translation.vector = arm_world.coords + Vector3::new(0.0, 0.0, dz) - site_from_tool;
        t
    };
    d.subtask = "move the headphones to the bracket".to_string();
    d.go(side, goal(0.1))?;
    d.subtask = "hang the headphones on the bracket".to_string();
    d.approach(side, goal(0.03))?;
    d.grip(side, false)?;
    d.subtask = "retreat".to_string();
    d.lift(side, 0.06)
}

fn mouse(d: &mut Driver) -> Step {
    let side = ArmSide::Right;
    let id = d.world_id("mouse");
    let pad = d.world_id("pad");
    let site = d.site(id, 0);
    let yaw = near_rest(yaw_of(&d.obj_pose(id)) + std::f64::consts::FRAC_PI_2);
    d.pick(
        side,
        "the mouse",
        pose(site, down(yaw)),
        Vector3::new(0.0, 0.0, 0.08),
        0.1,
    )?;
    let pad_pose = d.obj_pose(pad);
    let mut target = d.obj_pose(id);
    target.translation.vector = pad_pose.translation.vector + Vector3::new(0.0, 0.0, 0.015);
    d.place(side, id, "the mouse", "onto the mouse pad", target, 0.06)
}

fn cup(d: &mut Driver) -> Step {
    let side = ArmSide::Right;
    let id = d.world_id("cup");
    let basin = d.world_id("container");
    let trash = d.world_id("trash_can");
    let site = d.site(id, 0);
    let front = axes(-Vector3::y(), Vector3::x());
    d.pick(
        side,
        "the paper cup",
        pose(site, front),
        Vector3::new(-0.08, 0.0, 0.0),
        0.14,
    )?;
    // Over the container: the tool 4 cm to its +y side, high enough that the lip clears the rim.
    let bp = d.obj_pose(basin).translation.vector;
    let tz = d.env.world.table_z();
    let over = Point3::new(bp.x, bp.y + 0.045, tz + 0.07 + 0.09);
    d.subtask = "move the cup over the container".to_string();
    d.go(side, pose(over, front))?;
    d.subtask = "pour the water into the container".to_string();
    let tilt = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), 1.9) * front;
    d.go(side, pose(over, tilt))?;
    d.wait(25)?;
    d.go(side, pose(over, front))?;
    // Over the trash can, the cup's bottom above the rim, then let go.
    let tp = d.obj_pose(trash).translation.vector;
    let mut cup_target = d.obj_pose(id);
    cup_target.translation.vector = Vector3::new(tp.x, tp.y, tz + 0.14 + 0.04);
    cup_target.rotation = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw_of(&cup_target));
    d.subtask = "move the cup over the trash can".to_string();
    let t = d.tool_for_object(side, id, &cup_target);
    d.go(side, t)?;
    d.subtask = "throw the cup into the trash can".to_string();
    d.grip(side, false)?;
    d.subtask = "retreat".to_string();
    d.lift(side, 0.06)
}

/// Tool positions along a hinge arc of the door handle from angle `a0` to `a1`.
fn door_arc(d: &Driver, door: ObjectId, a0: f64, a1: f64, steps: usize) -> Vec<Point3<f64>> {
    let Some(Attach::Articulated(art)) = d.env.world.objects.get(door).map(|o| o.attach.clone())
    else {
        return Vec::new();
    };
    let parent = d.obj_pose(art.parent);
    let joint = parent * art.parent_from_joint;
    let site = d.env.world.objects[door]
        .grasp_sites
        .first()
        .copied()
        .unwrap_or(Point3::origin());
    (1..=steps)
        .map(|k| {
            let a = a0 + (a1 - a0) * k as f64 / steps as f64;
            joint * (Isometry3::rotation(Vector3::y() * a) * art.joint_from_part * site)
        })
        .collect()
}

fn croissant(d: &mut Driver) -> Step {
    let side = ArmSide::Right;
    let door = d.world_id("oven_door");
    let tray = d.world_id("tray");
    let food = d.world_id("croissant");
    let handle_rot = down(0.0);
    // 1. Open the door: grasp its handle from above, swing it down along the hinge arc.
    let h = d.site(door, 0);
    d.pick(
        side,
        "the oven door handle",
        pose(h, handle_rot),
        Vector3::new(0.0, 0.0, 0.07),
        0.0,
    )?;
    d.subtask = "open the oven door".to_string();
    let a0 = d.env.world.joint_value(door).unwrap_or(0.0);
    for p in door_arc(d, door, a0, -1.45, 10) {
        d.glide(side, pose(p, handle_rot))?;
    }
    d.grip(side, false)?;
    d.subtask = "retreat".to_string();
    d.lift(side, 0.08)?;
    // 2. Pull out the tray: grasp its handle from the front, slide it out.
    let front = axes(Vector3::z(), Vector3::x());
    let th = d.site(tray, 0);
    d.pick(
        side,
        "the baking tray handle",
        pose(th, front),
        Vector3::new(-0.08, 0.0, 0.0),
        0.0,
    )?;
    d.subtask = "pull out the baking tray".to_string();
    let out = th + Vector3::new(-0.165, 0.0, 0.0);
    d.go(side, pose(out, front))?;
    d.grip(side, false)?;
    d.subtask = "retreat".to_string();
    d.lift(side, 0.12)?;
    // 3. Croissant from the plate onto the tray.
    let cs = d.site(food, 0);
    d.pick(
        side,
        "the croissant",
        pose(cs, down(near_rest(0.0))),
        Vector3::new(0.0, 0.0, 0.08),
        0.12,
    )?;
    let tray_pose = d.obj_pose(tray);
    let mut target = d.obj_pose(food);
    target.translation.vector = (tray_pose * Point3::new(-0.03, 0.0, 0.012)).coords;
    d.place(
        side,
        food,
        "the croissant",
        "onto the baking tray",
        target,
        0.06,
    )?;
    // 4. Push the tray in: the handle is out of the oven now, so take it from above.
    let th = d.site(tray, 0);
    let top = down(0.0);
    d.pick(
        side,
        "the baking tray handle",
        pose(th, top),
        Vector3::new(0.0, 0.0, 0.08),
        0.0,
    )?;
    d.subtask = "push the baking tray back in".to_string();
    let inside = th + Vector3::new(0.17, 0.0, 0.0);
    d.go(side, pose(inside, top))?;
    d.grip(side, false)?;
    d.subtask = "retreat".to_string();
    d.lift(side, 0.1)?;
    // 5. Close the door: grasp the handle where it lies, swing it up.
    let h = d.site(door, 0);
    d.pick(
        side,
        "the oven door handle",
        pose(h, handle_rot),
        Vector3::new(0.0, 0.0, 0.08),
        0.0,
    )?;
    d.subtask = "close the oven door".to_string();
    let a0 = d.env.world.joint_value(door).unwrap_or(-1.45);
    for p in door_arc(d, door, a0, 0.02, 10) {
        d.glide(side, pose(p, handle_rot))?;
    }
    d.grip(side, false)?;
    d.subtask = "retreat".to_string();
    let mut t = d.cmd_of(side);
    t.translation.vector += Vector3::new(-0.06, 0.0, 0.06);
    d.go(side, t)
}

fn food_scraps(d: &mut Driver) -> Step {
    let (right, left) = (ArmSide::Right, ArmSide::Left);
    let plate = d.world_id("plate");
    let other = d.world_id("other_plate");
    let trash = d.world_id("trash_can");
    let tz = d.env.world.table_z();
    // Right arm: side grasp on the −y rim, approach +y, fingers closing vertically.
    let right_rot = axes(Vector3::z(), Vector3::y());
    let rim = d.site(plate, 0);
    d.pick(
        right,
        "the plate",
        pose(rim, right_rot),
        Vector3::new(0.0, -0.07, 0.0),
        0.16,
    )?;
    // Over the trash can, tilt to pour the scraps.
    let tp = d.obj_pose(trash).translation.vector;
    let mut over = d.obj_pose(plate);
    over.translation.vector = Vector3::new(tp.x, tp.y, tz + 0.12 + 0.1);
    d.subtask = "move the plate over the trash can".to_string();
    let t = d.tool_for_object(right, plate, &over);
    d.go(right, t)?;
    d.subtask = "empty the food scraps into the trash can".to_string();
    let mut tilted = t;
    tilted.rotation = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), -1.4) * t.rotation;
    d.go(right, tilted)?;
    d.wait(20)?;
    d.go(right, t)?;
    // Hand-over in the middle.
    let mut mid = d.obj_pose(plate);
    mid.translation.vector =
        Vector3::new(food_task::HANDOVER[0], food_task::HANDOVER[1], tz + 0.22);
    mid.rotation = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw_of(&mid));
    d.subtask = "bring the plate to the left hand".to_string();
    let t = d.tool_for_object(right, plate, &mid);
    d.go(right, t)?;
    let left_rot = axes(Vector3::z(), -Vector3::y());
    let far_rim = d.site(plate, 1);
    d.subtask = "pass the plate to the left hand".to_string();
    d.pick(
        left,
        "the plate",
        pose(far_rim, left_rot),
        Vector3::new(0.0, 0.07, 0.0),
        0.0,
    )?;
    d.grip(right, false)?;
    d.subtask = "retreat".to_string();
    let mut back = d.cmd_of(right);
    back.translation.vector += Vector3::new(-0.05, -0.08, 0.05);
    d.go(right, back)?;
    // Left arm stacks it.
    let op = d.obj_pose(other);
    let mut target = d.obj_pose(plate);
    target.translation.vector = op.translation.vector + Vector3::new(0.0, 0.0, 0.02);
    target.rotation = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw_of(&target));
    d.place(
        left,
        plate,
        "the plate",
        "on top of the other plate",
        target,
        0.06,
    )
}

fn remedy(d: &mut Driver) -> Step {
    let (right, left) = (ArmSide::Right, ArmSide::Left);
    let bag = d.world_id("bag");
    let tz = d.env.world.table_z();
    // Left arm: the bag by its strap, to the centre.
    let strap = d.site(bag, 0);
    d.pick(
        left,
        "the package bag",
        pose(strap, down(0.0)),
        Vector3::new(0.0, 0.0, 0.08),
        0.1,
    )?;
    let mut target = d.obj_pose(bag);
    target.translation.vector =
        Vector3::new(remedy_task::CENTRE[0], remedy_task::CENTRE[1], tz + 0.01);
    target.rotation = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw_of(&target));
    d.place(
        left,
        bag,
        "the package bag",
        "in the centre of the table",
        target,
        0.05,
    )?;
    let mut away = d.cmd_of(left);
    away.translation.vector += Vector3::new(-0.08, 0.12, 0.06);
    d.go(left, away)?;
    // Right arm: the named drug into the bag.
    let name = d.env.target().unwrap_or("drug_0").to_string();
    let drug = d.world_id(&name);
    let label = d
        .env
        .world
        .objects
        .get(drug)
        .map(|o| o.label.clone())
        .unwrap_or_default();
    let site = d.site(drug, 0);
    let yaw = nearest_yaw(yaw_of(&d.obj_pose(drug)), 0.0);
    d.pick(
        right,
        &label,
        pose(site, down(yaw)),
        Vector3::new(0.0, 0.0, 0.08),
        0.16,
    )?;
    let bp = d.obj_pose(bag);
    let mut t = d.obj_pose(drug);
    t.translation.vector = bp.translation.vector + Vector3::new(0.0, 0.0, 0.07 + 0.03);
    t.rotation = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw_of(&t));
    d.place(right, drug, &label, "into the package bag", t, 0.04)
}
