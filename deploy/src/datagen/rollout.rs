//! The one seam between data generation and the world: build a task's episode with the
//! world's [`Env`] (its scene for a seed and setting, robot, instruction and rubric), run a
//! scripted demonstration through [`Env::step`], and record every tick as a [`Tick`] (the
//! scene to draw, the cameras, unified state and action, subtask text, the objects' labels and
//! poses, the tool poses).
//!
//! The sources ([`super::sim`], [`super::real`], [`super::human`], [`super::web`]) only read
//! [`Trajectory`]s; when the world's experts change, only this file follows.
//!
//! The demonstration here is a waypoint expert on the right arm (reach above the task's
//! object, descend, close, lift, carry over the task's target, descend, open, retreat) driven
//! through the step API (QP IK, grasp, release, settling); the left arm holds its pose.
//! Success is the task's own rubric ([`Env::success`]). Tasks that need two arms (Food
//! Scraps, Remedy) are refused by [`Env`] for one-armed embodiments; the sources skip those.
//!
//! It must not render, and must not change the world's rules.

use joyra_model::action_space::{Embodiment, ACTION_DIM};
use nalgebra::{Isometry3, Point3, Translation3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::DatagenError;
use crate::sim::env::{Env, EnvConfig, SimError};
use crate::sim::objects::Role;
use crate::sim::robot::{pose_to_vec6, ArmSide, Effector, Robot};
use crate::sim::scene::{Camera, Primitive, Scene};
pub use crate::sim::tasks::{Setting, Task};
use crate::sim::world::World;

/// The six tasks of the paper's real-world benchmark, in the paper's order.
pub const TASKS: [&str; 6] = [
    "headphones",
    "mouse",
    "cup",
    "croissant",
    "food_scraps",
    "remedy",
];

/// Parses `easy` or `hard`.
pub fn parse_setting(name: &str) -> Result<Setting, DatagenError> {
    name.parse().map_err(|_| DatagenError::UnknownSetting {
        name: name.to_string(),
    })
}

/// The task of a name, or an error listing the known ones.
pub fn parse_task(name: &str) -> Result<Task, DatagenError> {
    Task::ALL
        .into_iter()
        .find(|t| t.name() == name)
        .ok_or_else(|| DatagenError::UnknownTask {
            name: name.to_string(),
            known: TASKS.join(", "),
        })
}

/// The canonical name of a task, or an error listing the known ones.
pub fn task_name(name: &str) -> Result<&'static str, DatagenError> {
    parse_task(name).map(Task::name)
}

/// Whether `embodiment` can do `task` (two-arm tasks need a G1).
pub fn supports(task: Task, embodiment: Embodiment) -> bool {
    !task.needs_two_arms() || matches!(embodiment, Embodiment::G1Gripper | Embodiment::G1Dexterous)
}

/// An object as VQA sees it.
#[derive(Debug, Clone, PartialEq)]
pub struct ObjectView {
    /// Stable name.
    pub name: String,
    /// What a person calls it.
    pub label: String,
    /// Main colour (linear RGB).
    pub colour: [f32; 3],
    /// Its primitives in the world frame (exactly as in the tick's scene).
    pub primitives: Vec<Primitive>,
    /// Whether it can be picked up.
    pub movable: bool,
}

/// One recorded control tick.
#[derive(Debug, Clone, PartialEq)]
pub struct Tick {
    /// What to draw.
    pub scene: Scene,
    /// Every camera of the robot (head first).
    pub cameras: Vec<Camera>,
    /// Unified state before the action.
    pub state: [f32; ACTION_DIM],
    /// Unified action commanded at this tick.
    pub action: [f32; ACTION_DIM],
    /// The subtask being done.
    pub subtask: String,
    /// The objects (not the table or the robot).
    pub objects: Vec<ObjectView>,
    /// Each arm's tool pose in the world.
    pub tools: Vec<(ArmSide, Isometry3<f64>)>,
}

/// A whole demonstration.
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    /// Task name.
    pub task: &'static str,
    /// Setting.
    pub setting: Setting,
    /// Scene seed.
    pub seed: u64,
    /// Embodiment.
    pub embodiment: Embodiment,
    /// The instruction.
    pub instruction: String,
    /// The subtasks in plan order.
    pub plan: Vec<String>,
    /// The ticks.
    pub ticks: Vec<Tick>,
    /// Whether the demo did what the task asks.
    pub success: bool,
}

/// How an operator deviates from the clean expert (the real source).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct OperatorStyle {
    /// Probability, per waypoint, of pausing 3–8 ticks before it.
    pub hesitation: f64,
    /// Probability, per waypoint, of first going to a point 1–3 cm off and then correcting.
    pub correction: f64,
    /// Seed of these choices.
    pub seed: u64,
}

fn object_views(world: &World) -> Vec<ObjectView> {
    world
        .objects
        .iter()
        .map(|o| ObjectView {
            name: o.name.clone(),
            label: o.label.clone(),
            colour: o.colour,
            primitives: o
                .parts
                .iter()
                .map(|p| Primitive {
                    shape: p.shape,
                    world_from_shape: o.world_from_object * p.object_from_part,
                    surface: p.surface,
                })
                .collect(),
            movable: o.movable,
        })
        .collect()
}

fn record(env: &Env, action: [f32; ACTION_DIM], subtask: &str) -> Tick {
    let obs = env.observation();
    Tick {
        scene: obs.scene,
        cameras: obs.cameras,
        state: obs.state,
        action,
        subtask: subtask.to_string(),
        objects: object_views(&env.world),
        tools: env
            .robot
            .arms
            .iter()
            .map(|a| (a.side, a.world_from_tool()))
            .collect(),
    }
}

fn sim_err(task: Task, setting: Setting, seed: u64) -> impl Fn(SimError) -> DatagenError {
    move |e| DatagenError::World {
        task: task.name().to_string(),
        setting: setting.name(),
        seed,
        reason: e.to_string(),
    }
}

fn env_for(
    task: Task,
    setting: Setting,
    seed: u64,
    embodiment: Embodiment,
    image_size: u32,
    wrist_cameras: bool,
) -> Result<Env, DatagenError> {
    let mut cfg = EnvConfig::new(task, setting, seed, embodiment);
    cfg.image_size = image_size;
    cfg.wrist_cameras = wrist_cameras;
    Env::new(cfg).map_err(sim_err(task, setting, seed))
}

/// The first tick of a task's episode: what `joyra sim render` and the contact sheet draw.
pub fn initial_tick(
    task: &str,
    setting: Setting,
    seed: u64,
    embodiment: Embodiment,
    image_size: u32,
    wrist_cameras: bool,
) -> Result<Tick, DatagenError> {
    let task = parse_task(task)?;
    let env = env_for(task, setting, seed, embodiment, image_size, wrist_cameras)?;
    let plan = plan_of(task, &env);
    Ok(record(
        &env,
        env.state(),
        plan.subtasks.first().map(String::as_str).unwrap_or(""),
    ))
}

/// What the waypoint expert does in a task: carry `pick` to `place`.
struct Plan {
    pick: Option<usize>,
    place: Option<Point3<f64>>,
    subtasks: Vec<String>,
}

/// The object to carry and where its grasp site should be when it is let go.
fn plan_of(task: Task, env: &Env) -> Plan {
    let w = &env.world;
    let (pick, dest) = match task {
        Task::Headphones => ("headphones", "bracket"),
        Task::Mouse => ("mouse", "pad"),
        Task::Cup => ("cup", "trash_can"),
        Task::Croissant => ("croissant", "plate"),
        Task::FoodScraps => ("plate", "other_plate"),
        Task::Remedy => (env.target().unwrap_or("drug_0"), "bag"),
    };
    let pick_id = w.id(pick);
    let site_z = pick_id
        .and_then(|i| w.objects.get(i))
        .and_then(|o| o.grasp_sites.first())
        .map(|p| p.z)
        .unwrap_or(0.02);
    let dest_obj = w.id(dest).and_then(|i| w.objects.get(i));
    let place = dest_obj.map(|o| {
        let local = match &o.role {
            Role::Support { top_m, .. } => Point3::new(0.0, 0.0, top_m + site_z + 0.01),
            Role::Container { rim_m, .. } => Point3::new(0.0, 0.0, rim_m + site_z + 0.04),
            Role::Hook { arm_point, .. } => *arm_point,
            Role::Item => Point3::new(0.0, 0.0, site_z + 0.05),
        };
        o.world_from_object * local
    });
    let label = |name: &str| {
        w.id(name)
            .and_then(|i| w.objects.get(i))
            .map(|o| o.label.clone())
            .unwrap_or_else(|| name.to_string())
    };
    let (pl, dl) = (label(pick), label(dest));
    let verb = match task {
        Task::Headphones => "hang",
        Task::Cup | Task::Remedy => "drop",
        _ => "place",
    };
    let prep = match task {
        Task::Headphones => "on",
        Task::Cup | Task::Remedy => "into",
        _ => "on",
    };
    Plan {
        pick: pick_id,
        place,
        subtasks: vec![
            format!("grasp {pl}"),
            format!("carry {pl} to {dl}"),
            format!("{verb} {pl} {prep} {dl}"),
            "retreat the arm".into(),
        ],
    }
}

/// Sets the effector part of `action` for `side`: gripper opening or hand closure.
fn set_effector(robot: &Robot, side: ArmSide, action: &mut [f32; ACTION_DIM], closed: bool) {
    if let Some(arm) = robot.arm(side) {
        match arm.effector {
            Effector::Gripper { .. } => {
                action[side.gripper_index()] = if closed { 0.0 } else { 1.0 }
            }
            Effector::Hand { .. } => {
                for i in side.hand_group().range() {
                    action[i] = if closed { 1.0 } else { 0.0 };
                }
            }
        }
    }
}

/// Runs the task's demonstration for `embodiment` and records every tick.
pub fn rollout(
    task: &str,
    setting: Setting,
    seed: u64,
    embodiment: Embodiment,
    image_size: u32,
    wrist_cameras: bool,
    style: OperatorStyle,
) -> Result<Trajectory, DatagenError> {
    let task = parse_task(task)?;
    let mut env = env_for(task, setting, seed, embodiment, image_size, wrist_cameras)?;
    let plan = plan_of(task, &env);
    let world_err = |reason: &str| DatagenError::World {
        task: task.name().to_string(),
        setting: setting.name(),
        seed,
        reason: reason.to_string(),
    };
    let side = ArmSide::Right;
    let start = env
        .robot
        .arm(side)
        .map(|a| a.world_from_tool())
        .ok_or_else(|| world_err("robot has no right arm"))?;
    let pick = plan
        .pick
        .ok_or_else(|| world_err("the task has no object to pick"))?;
    let grasp = env
        .world
        .grasp_site(pick, 0)
        .ok_or_else(|| world_err("the object to pick has no grasp site"))?;
    let place = plan
        .place
        .ok_or_else(|| world_err("the task has no place to put the object"))?;
    let mut rng = ChaCha8Rng::seed_from_u64(style.seed ^ 0x0be7_a70e);
    let rot = start.rotation;
    let at = |p: Point3<f64>| Isometry3::from_parts(Translation3::from(p.coords), rot);
    let up = Vector3::new(0.0, 0.0, 0.10);
    // (target, closed, subtask index, ticks to get there)
    let waypoints: Vec<(Isometry3<f64>, bool, usize, usize)> = vec![
        (at(grasp + up), false, 0, 20),
        (at(grasp), false, 0, 10),
        (at(grasp), true, 0, 6),
        (at(grasp + up), true, 1, 10),
        (at(place + up * 0.6), true, 1, 24),
        (at(place), true, 2, 8),
        (at(place), false, 2, 6),
        (at(place + up), false, 3, 10),
    ];
    let mut ticks = Vec::new();
    let mut from = start;
    for (target, closed, sub, n) in waypoints {
        let mut legs = Vec::new();
        if rng.gen_bool(style.hesitation.clamp(0.0, 1.0)) {
            legs.push((from, rng.gen_range(3..=8)));
        }
        if rng.gen_bool(style.correction.clamp(0.0, 1.0)) {
            let off = Vector3::new(
                rng.gen_range(-0.03..0.03),
                rng.gen_range(-0.03..0.03),
                rng.gen_range(0.0..0.02),
            );
            legs.push((
                Isometry3::from_parts(Translation3::from(target.translation.vector + off), rot),
                n / 2 + 2,
            ));
        }
        legs.push((target, n));
        for (goal, steps) in legs {
            for k in 1..=steps {
                let t = k as f64 / steps as f64;
                let s = t * t * (3.0 - 2.0 * t);
                let p = from.translation.vector.lerp(&goal.translation.vector, s);
                let q = from.rotation.slerp(&goal.rotation, s);
                let world_pose = Isometry3::from_parts(Translation3::from(p), q);
                let mut action = env.state();
                let v = pose_to_vec6(&env.robot.to_camera_frame(&world_pose));
                for (j, i) in side.pose_group().range().enumerate() {
                    action[i] = v[j] as f32;
                }
                set_effector(&env.robot, side, &mut action, closed);
                let tick = record(&env, action, &plan.subtasks[sub]);
                env.step(&action).map_err(sim_err(task, setting, seed))?;
                ticks.push(tick);
            }
            from = goal;
        }
    }
    Ok(Trajectory {
        task: task.name(),
        setting,
        seed,
        embodiment,
        instruction: env.instruction().to_string(),
        plan: plan.subtasks,
        ticks,
        success: env.success(),
    })
}
