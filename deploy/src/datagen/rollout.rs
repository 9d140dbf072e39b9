//! The one seam between data generation and the world: build a task's episode with the
//! world's [`Env`] (its scene for a seed and setting, robot, instruction and rubric), run a
//! scripted demonstration through [`Env::step`], and record every tick as a [`Tick`] (the
//! scene to draw, the cameras, unified state and action, subtask text, the objects' labels and
//! poses, the tool poses).
//!
//! The sources ([`super::sim`], [`super::real`], [`super::human`], [`super::web`]) only read
//! [`Trajectory`]s; when the world's experts change, only this file follows.
//!
//! The demonstrations are the world's scripted experts ([`crate::sim::expert::rollout`]),
//! with [`ExpertOptions`] for the operator of the real source (hesitation, corrections,
//! latency). Success is the task's own rubric. Tasks that need two arms (Food Scraps, Remedy)
//! have no expert for one-armed embodiments; the sources skip those ([`supports`]).
//!
//! It must not render, and must not change the world's rules.

use joyra_model::action_space::{Embodiment, ACTION_DIM};
use nalgebra::Isometry3;

use super::DatagenError;
use crate::sim::embodiment::arm_sides;
use crate::sim::env::{Env, EnvConfig, SimError};
pub use crate::sim::expert::ExpertOptions;
use crate::sim::expert::{self, RolloutFrame};
use crate::sim::robot::{vec6_to_pose, ArmSide};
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
    expert::supported(task, embodiment)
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
    /// The objects (not the table or the robot); filled by [`initial_tick`] and, for chosen
    /// ticks, by [`objects_at`]; empty in the ticks of [`rollout`].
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
    Ok(record(&env, env.state(), "start"))
}

/// Converts a recorded expert frame into a [`Tick`] (objects left empty: see [`objects_at`]).
fn tick_of(frame: RolloutFrame, arms: &[ArmSide]) -> Option<Tick> {
    let scene = frame.scene?;
    let base_from_camera = frame.cameras.first()?.world_from_camera;
    let tools = arms
        .iter()
        .map(|&side| {
            let g = side.pose_group().range();
            let v: [f64; 6] = std::array::from_fn(|k| frame.state[g.start + k] as f64);
            (side, base_from_camera * vec6_to_pose(&v))
        })
        .collect();
    Some(Tick {
        scene,
        cameras: frame.cameras,
        state: frame.state,
        action: frame.action,
        subtask: frame.subtask,
        objects: Vec::new(),
        tools,
    })
}

/// The distinct subtasks of a demo in the order they first appear.
fn plan_of(ticks: &[Tick]) -> Vec<String> {
    let mut plan: Vec<String> = Vec::new();
    for t in ticks {
        if !plan.contains(&t.subtask) {
            plan.push(t.subtask.clone());
        }
    }
    plan
}

/// Runs the world's scripted expert of `task` for `embodiment` with `options` and records
/// every tick (with its scene and cameras).
pub fn rollout(
    task: &str,
    setting: Setting,
    seed: u64,
    embodiment: Embodiment,
    image_size: u32,
    wrist_cameras: bool,
    options: &ExpertOptions,
) -> Result<Trajectory, DatagenError> {
    let task = parse_task(task)?;
    let mut cfg = EnvConfig::new(task, setting, seed, embodiment);
    cfg.image_size = image_size;
    cfg.wrist_cameras = wrist_cameras;
    let opts = ExpertOptions {
        record_scenes: true,
        ..options.clone()
    };
    let r = expert::rollout(&cfg, &opts).map_err(|e| DatagenError::World {
        task: task.name().to_string(),
        setting: setting.name(),
        seed,
        reason: e.to_string(),
    })?;
    Ok(trajectory_of(r))
}

/// The [`Trajectory`] of an expert's recorded rollout (frames without a scene are left out:
/// record with `record_scenes`).
pub fn trajectory_of(r: expert::Rollout) -> Trajectory {
    let arms = arm_sides(r.config.embodiment);
    let ticks: Vec<Tick> = r
        .frames
        .into_iter()
        .filter_map(|f| tick_of(f, arms))
        .collect();
    Trajectory {
        task: r.config.task.name(),
        setting: r.config.setting,
        seed: r.config.seed,
        embodiment: r.config.embodiment,
        instruction: r.instruction,
        plan: plan_of(&ticks),
        ticks,
        success: r.success,
    }
}

/// The objects of the world at each of `at` (tick indices, ascending), found by replaying the
/// recorded actions of a latency-free `traj` in a fresh [`Env`]. Errors if the replay does not
/// reproduce the recorded scene (it must: the world is deterministic).
pub fn objects_at(traj: &Trajectory, at: &[usize]) -> Result<Vec<Vec<ObjectView>>, DatagenError> {
    let task = parse_task(traj.task)?;
    let fail = |reason: String| DatagenError::World {
        task: traj.task.to_string(),
        setting: traj.setting.name(),
        seed: traj.seed,
        reason,
    };
    let size = traj
        .ticks
        .first()
        .and_then(|t| t.cameras.first())
        .map(|c| c.width)
        .unwrap_or(64);
    let wrist = traj
        .ticks
        .first()
        .map(|t| t.cameras.len() > 1)
        .unwrap_or(false);
    let mut env = env_for(task, traj.setting, traj.seed, traj.embodiment, size, wrist)?;
    let mut out = Vec::with_capacity(at.len());
    let mut next = 0;
    for (k, tick) in traj.ticks.iter().enumerate() {
        if next < at.len() && at[next] == k {
            if env.world.scene(&env.robot) != tick.scene {
                return Err(fail(format!(
                    "replay diverged from the recorded demo at tick {k}"
                )));
            }
            out.push(object_views(&env.world));
            next += 1;
        }
        if next == at.len() {
            break;
        }
        env.step(&tick.action).map_err(|e| fail(e.to_string()))?;
    }
    if out.len() != at.len() {
        return Err(fail(format!(
            "asked for ticks {at:?} of a {}-tick demo",
            traj.ticks.len()
        )));
    }
    Ok(out)
}
