//! The one seam between data generation and the world: build a task's scene for a seed and
//! setting, run a scripted demonstration, and record every tick as a [`Tick`] (the scene to
//! draw, the cameras, unified state and action, subtask text, the objects' labels and poses).
//!
//! The sources ([`super::sim`], [`super::real`], [`super::human`], [`super::web`]) only read
//! [`Trajectory`]s; when the world's own tasks and experts change, only this file follows.
//!
//! The demonstration here is a waypoint expert on the right arm (reach above the task's
//! object, descend, close, lift, carry over the task's target, descend, open, retreat) driven
//! through [`Robot::apply_action`] (the QP IK) and [`World::update`] (grasp, release,
//! settling), with the instruction and subtasks of the task. The left arm holds its pose.
//!
//! It must not render, and must not change the world's rules.

use joyra_model::action_space::{Embodiment, ACTION_DIM};
use nalgebra::{Isometry3, Point3, Translation3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::DatagenError;
use crate::sim::embodiment::build_robot;
use crate::sim::objects::{self, Object, ObjectId};
use crate::sim::robot::{pose_to_vec6, ArmSide, Effector, Robot};
use crate::sim::scene::{Camera, Light, Primitive, Scene, Surface};
use crate::sim::world::{Appearance, World};

/// The six tasks of the paper's real-world benchmark, in the paper's order.
pub const TASKS: [&str; 6] = [
    "headphones",
    "mouse",
    "cup",
    "croissant",
    "food_scraps",
    "remedy",
];

/// Clean (Easy) or randomised (Hard) scenes, as RoboTwin 2.0 has them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Setting {
    /// Fixed table, wall, light and colours; no clutter.
    Easy,
    /// Random table and wall textures and colours, light, table height, object colours and
    /// distractor clutter.
    Hard,
}

impl Setting {
    /// Both settings.
    pub const ALL: [Setting; 2] = [Setting::Easy, Setting::Hard];

    /// `easy` or `hard`.
    pub fn name(self) -> &'static str {
        match self {
            Setting::Easy => "easy",
            Setting::Hard => "hard",
        }
    }

    /// Parses `easy` or `hard`.
    pub fn from_name(name: &str) -> Result<Setting, DatagenError> {
        match name {
            "easy" => Ok(Setting::Easy),
            "hard" => Ok(Setting::Hard),
            _ => Err(DatagenError::UnknownSetting {
                name: name.to_string(),
            }),
        }
    }
}

/// The canonical name of a task, or an error listing the known ones.
pub fn task_name(name: &str) -> Result<&'static str, DatagenError> {
    TASKS
        .iter()
        .copied()
        .find(|t| *t == name)
        .ok_or_else(|| DatagenError::UnknownTask {
            name: name.to_string(),
            known: TASKS.join(", "),
        })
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

/// A task's scene: the world, the instruction and the expert's plan.
struct TaskScene {
    world: World,
    instruction: String,
    /// Object to carry and where to put it down (world point of the grasp centre at release).
    pick: ObjectId,
    place: Point3<f64>,
    /// Subtask names: reach/grasp, carry, place.
    subtasks: [String; 3],
}

fn iso(x: f64, y: f64, yaw: f64) -> Isometry3<f64> {
    Isometry3::new(Vector3::new(x, y, 0.0), Vector3::new(0.0, 0.0, yaw))
}

fn pick_colour(rng: &mut ChaCha8Rng, setting: Setting, easy: [f32; 3]) -> [f32; 3] {
    match setting {
        Setting::Easy => easy,
        Setting::Hard => {
            let h = rng.gen_range(0.0..1.0f32);
            hsv(h, rng.gen_range(0.5..0.9), rng.gen_range(0.5..0.9))
        }
    }
}

/// A linear-RGB colour from hue, saturation, value.
pub fn hsv(h: f32, s: f32, v: f32) -> [f32; 3] {
    let h6 = (h.rem_euclid(1.0)) * 6.0;
    let c = v * s;
    let x = c * (1.0 - ((h6 % 2.0) - 1.0).abs());
    let (r, g, b) = match h6 as u32 {
        0 => (c, x, 0.0),
        1 => (x, c, 0.0),
        2 => (0.0, c, x),
        3 => (0.0, x, c),
        4 => (x, 0.0, c),
        _ => (c, 0.0, x),
    };
    let m = v - c;
    [r + m, g + m, b + m]
}

fn appearance(rng: &mut ChaCha8Rng, setting: Setting) -> Appearance {
    match setting {
        Setting::Easy => Appearance::default(),
        Setting::Hard => {
            let table_a = hsv(
                rng.gen_range(0.0..1.0),
                rng.gen_range(0.2..0.6),
                rng.gen_range(0.35..0.8),
            );
            let table_b = hsv(
                rng.gen_range(0.0..1.0),
                rng.gen_range(0.2..0.6),
                rng.gen_range(0.2..0.6),
            );
            let table = if rng.gen_bool(0.5) {
                Surface::Checker {
                    a: table_a,
                    b: table_b,
                    cell: rng.gen_range(0.04..0.12),
                }
            } else {
                Surface::Noise {
                    base: table_a,
                    amplitude: rng.gen_range(0.15..0.4),
                    cell: rng.gen_range(0.02..0.06),
                    seed: rng.gen(),
                }
            };
            let wall = Surface::Noise {
                base: hsv(
                    rng.gen_range(0.0..1.0),
                    rng.gen_range(0.1..0.5),
                    rng.gen_range(0.4..0.9),
                ),
                amplitude: rng.gen_range(0.1..0.35),
                cell: rng.gen_range(0.05..0.2),
                seed: rng.gen(),
            };
            Appearance {
                table,
                table_dz_m: rng.gen_range(-0.03..0.03),
                wall,
                background: hsv(
                    rng.gen_range(0.0..1.0),
                    rng.gen_range(0.0..0.4),
                    rng.gen_range(0.3..0.95),
                ),
                light: Light {
                    direction: Vector3::new(
                        rng.gen_range(-0.6..0.6),
                        rng.gen_range(-0.6..0.6),
                        -1.0,
                    ),
                    ambient: rng.gen_range(0.25..0.55),
                    diffuse: rng.gen_range(0.4..0.8),
                },
            }
        }
    }
}

fn jitter(rng: &mut ChaCha8Rng, r: f64) -> (f64, f64) {
    (rng.gen_range(-r..r), rng.gen_range(-r..r))
}

fn build_task(task: &'static str, setting: Setting, seed: u64) -> TaskScene {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5ce7_e000 ^ (task.len() as u64) << 40);
    let look = appearance(&mut rng, setting);
    let mut objs: Vec<Object> = Vec::new();
    let (dx, dy) = jitter(&mut rng, 0.04);
    let yaw = rng.gen_range(-0.4..0.4);
    let (pick_name, place, instruction, subtasks): (&str, Point3<f64>, String, [&str; 3]) =
        match task {
            "headphones" => {
                let c = pick_colour(&mut rng, setting, [0.1, 0.1, 0.12]);
                objs.push(objects::headphones(iso(0.40 + dx, -0.12 + dy, yaw), c));
                objs.push(objects::hook_bracket(iso(0.55, 0.15, 0.0), 0.25));
                let hook = Point3::new(0.55, 0.15, 0.27);
                (
                    "headphones",
                    hook,
                    "Hang the headphones on the hook bracket.".into(),
                    [
                        "grasp the headphones",
                        "carry the headphones to the hook",
                        "hang the headphones on the hook",
                    ],
                )
            }
            "mouse" => {
                let c = pick_colour(&mut rng, setting, [0.15, 0.15, 0.17]);
                let pc = pick_colour(&mut rng, setting, [0.2, 0.3, 0.7]);
                objs.push(objects::mouse(iso(0.38 + dx, -0.18 + dy, yaw), c));
                objs.push(objects::mouse_pad(iso(0.45, 0.05, 0.0), pc));
                objs.push(objects::laptop(iso(0.62, 0.25, 0.0)));
                (
                    "mouse",
                    Point3::new(0.45, 0.05, 0.06),
                    "Put the mouse on the mouse pad.".into(),
                    [
                        "grasp the mouse",
                        "carry the mouse to the pad",
                        "place the mouse on the pad",
                    ],
                )
            }
            "cup" => {
                let c = pick_colour(&mut rng, setting, [0.95, 0.95, 0.9]);
                let tc = pick_colour(&mut rng, setting, [0.3, 0.3, 0.32]);
                objs.push(objects::paper_cup(iso(0.38 + dx, -0.15 + dy, 0.0), c));
                objs.push(objects::round_container(
                    "trash_can",
                    "the trash can",
                    iso(0.5, 0.12, 0.0),
                    0.08,
                    0.14,
                    tc,
                ));
                (
                    "cup",
                    Point3::new(0.5, 0.12, 0.26),
                    "Throw the paper cup into the trash can.".into(),
                    [
                        "grasp the paper cup",
                        "carry the cup over the trash can",
                        "drop the cup into the trash can",
                    ],
                )
            }
            "croissant" => {
                objs.push(objects::croissant(iso(0.36 + dx, -0.2 + dy, yaw)));
                let oc = pick_colour(&mut rng, setting, [0.75, 0.75, 0.78]);
                let id = objs.len();
                objs.extend(objects::oven(iso(0.62, 0.1, std::f64::consts::PI), id, oc));
                let pc = pick_colour(&mut rng, setting, [0.9, 0.9, 0.88]);
                objs.push(objects::plate(
                    "plate",
                    "the plate",
                    iso(0.42, 0.02, 0.0),
                    pc,
                    false,
                ));
                (
                    "croissant",
                    Point3::new(0.42, 0.02, 0.07),
                    "Put the croissant on the plate by the oven.".into(),
                    [
                        "grasp the croissant",
                        "carry the croissant to the plate",
                        "place the croissant on the plate",
                    ],
                )
            }
            "food_scraps" => {
                let a = pick_colour(&mut rng, setting, [0.92, 0.92, 0.9]);
                let b = pick_colour(&mut rng, setting, [0.6, 0.8, 0.9]);
                objs.push(objects::plate(
                    "plate_a",
                    "the plate with scraps",
                    iso(0.38 + dx, -0.16 + dy, 0.0),
                    a,
                    true,
                ));
                objs.push(objects::plate(
                    "plate_b",
                    "the other plate",
                    iso(0.46, 0.14, 0.0),
                    b,
                    false,
                ));
                (
                    "plate_a",
                    Point3::new(0.46, 0.14, 0.08),
                    "Stack the plate with scraps on the other plate.".into(),
                    [
                        "grasp the plate",
                        "carry the plate to the other plate",
                        "stack the plates",
                    ],
                )
            }
            _ => {
                let bc = pick_colour(&mut rng, setting, [0.85, 0.75, 0.55]);
                objs.push(objects::package_bag(iso(0.5, 0.12, 0.0), bc));
                let names = ["red", "green", "blue"];
                let colours = [[0.8, 0.1, 0.1], [0.1, 0.7, 0.2], [0.1, 0.25, 0.85]];
                let target = rng.gen_range(0..3usize);
                for k in 0..3 {
                    let (jx, jy) = jitter(&mut rng, 0.015);
                    objs.push(objects::medicine_box(
                        &format!("drug_{k}"),
                        &format!("the {} medicine box", names[k]),
                        iso(0.34 + 0.07 * k as f64 + jx, -0.2 + jy, 0.0),
                        colours[k],
                    ));
                }
                let pick = format!("drug_{target}");
                let label = format!("the {} medicine box", names[target]);
                let instruction = format!("Put {label} into the package bag.");
                let world = World::new(with_clutter(objs, &mut rng, setting), look);
                let id = world.id(&pick).unwrap_or(0);
                return TaskScene {
                    world,
                    instruction,
                    pick: id,
                    place: Point3::new(0.5, 0.12, 0.2),
                    subtasks: [
                        format!("grasp {label}"),
                        "carry it to the bag".into(),
                        "put it into the bag".into(),
                    ],
                };
            }
        };
    let world = World::new(with_clutter(objs, &mut rng, setting), look);
    let pick = world.id(pick_name).unwrap_or(0);
    TaskScene {
        world,
        instruction,
        pick,
        place,
        subtasks: subtasks.map(|s| s.to_string()),
    }
}

fn with_clutter(mut objs: Vec<Object>, rng: &mut ChaCha8Rng, setting: Setting) -> Vec<Object> {
    if setting == Setting::Hard {
        let n = rng.gen_range(1..=3);
        for k in 0..n {
            let at = iso(
                rng.gen_range(0.7..0.85),
                rng.gen_range(-0.4..0.4),
                rng.gen_range(0.0..3.0),
            );
            let c = hsv(rng.gen_range(0.0..1.0), 0.7, 0.8);
            objs.push(objects::clutter(
                &format!("clutter_{k}"),
                at,
                rng.gen_range(0..3),
                c,
            ));
        }
    }
    objs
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

fn record(world: &World, robot: &Robot, action: [f32; ACTION_DIM], subtask: &str) -> Tick {
    Tick {
        scene: world.scene(robot),
        cameras: robot.cameras(),
        state: robot.state(),
        action,
        subtask: subtask.to_string(),
        objects: object_views(world),
        tools: robot
            .arms
            .iter()
            .map(|a| (a.side, a.world_from_tool()))
            .collect(),
    }
}

/// The first tick of a task's scene: what `joyra sim render` and the contact sheet draw.
pub fn initial_tick(
    task: &str,
    setting: Setting,
    seed: u64,
    embodiment: Embodiment,
    image_size: u32,
    wrist_cameras: bool,
) -> Result<Tick, DatagenError> {
    let task = task_name(task)?;
    let scene = build_task(task, setting, seed);
    let robot = build_robot(embodiment, image_size, wrist_cameras);
    let action = robot.state();
    Ok(record(&scene.world, &robot, action, &scene.subtasks[0]))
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
    let task = task_name(task)?;
    let TaskScene {
        mut world,
        instruction,
        pick,
        place,
        subtasks,
    } = build_task(task, setting, seed);
    let mut robot = build_robot(embodiment, image_size, wrist_cameras);
    let mut rng = ChaCha8Rng::seed_from_u64(style.seed ^ 0x0be7_a70e);
    let side = ArmSide::Right;
    let world_err = |reason: String| DatagenError::World {
        task: task.to_string(),
        setting: setting.name(),
        seed,
        reason,
    };
    let start = robot
        .arm(side)
        .map(|a| a.world_from_tool())
        .ok_or_else(|| world_err("robot has no right arm".into()))?;
    let grasp = world
        .grasp_site(pick, 0)
        .ok_or_else(|| world_err("the object to pick has no grasp site".into()))?;
    let rot = start.rotation;
    let at = |p: Point3<f64>| Isometry3::from_parts(Translation3::from(p.coords), rot);
    let up = Vector3::new(0.0, 0.0, 0.10);
    // (target, closed, subtask index, ticks to get there)
    let waypoints: Vec<(Isometry3<f64>, bool, usize, usize)> = vec![
        (at(grasp + up), false, 0, 20),
        (at(grasp), false, 0, 10),
        (at(grasp), true, 0, 6),
        (at(grasp + up), true, 1, 10),
        (at(place + up * 0.5), true, 1, 24),
        (at(place), true, 2, 8),
        (at(place), false, 2, 6),
        (at(place + up), false, 2, 10),
    ];
    let mut ticks = Vec::new();
    let mut from = start;
    let mut held_ok = false;
    for (target, closed, sub, n) in waypoints {
        let mut legs = Vec::new();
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
        if rng.gen_bool(style.hesitation.clamp(0.0, 1.0)) {
            legs.insert(0, (from, rng.gen_range(3..=8)));
        }
        for (goal, steps) in legs {
            for k in 1..=steps {
                let t = k as f64 / steps as f64;
                let s = t * t * (3.0 - 2.0 * t);
                let p = from.translation.vector.lerp(&goal.translation.vector, s);
                let q = from.rotation.slerp(&goal.rotation, s);
                let world_pose = Isometry3::from_parts(Translation3::from(p), q);
                let mut action = robot.state();
                let v = pose_to_vec6(&robot.to_camera_frame(&world_pose));
                for (j, i) in side.pose_group().range().enumerate() {
                    action[i] = v[j] as f32;
                }
                set_effector(&robot, side, &mut action, closed);
                let tick = record(&world, &robot, action, &subtasks[sub]);
                robot
                    .apply_action(&action)
                    .map_err(|e| world_err(e.to_string()))?;
                world.update(&mut robot);
                ticks.push(tick);
            }
            from = goal;
        }
        if closed && world.holder(pick) == Some(side) {
            held_ok = true;
        }
    }
    let final_pick = world
        .objects
        .get(pick)
        .map(|o| o.world_from_object.translation.vector);
    let placed = final_pick
        .map(|p| (p.xy() - place.coords.xy()).norm() < 0.08)
        .unwrap_or(false);
    Ok(Trajectory {
        task,
        setting,
        seed,
        embodiment,
        instruction,
        plan: subtasks.to_vec(),
        ticks,
        success: held_ok && placed && world.holder(pick).is_none(),
    })
}
