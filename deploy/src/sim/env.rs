//! The step API of the simulated world: observation → action → observation at the fixed
//! control rate of [`super::CONTROL_HZ`] (20 Hz), deterministic for a seed.
//!
//! ```no_run
//! use joyra_deploy::sim::env::{Env, EnvConfig};
//! use joyra_deploy::sim::tasks::{Setting, Task};
//! use joyra_model::action_space::Embodiment;
//! let mut env = Env::new(EnvConfig::new(Task::Mouse, Setting::Easy, 7, Embodiment::G1Gripper))?;
//! let obs = env.observation();
//! let result = env.step(&obs.state)?; // hold still: the state is a valid action
//! println!("{:?} score {}", result.rubric, env.rubric_score());
//! # Ok::<(), joyra_deploy::sim::env::SimError>(())
//! ```
//!
//! Rendering is not part of a step: whoever wants images calls the renderer on
//! [`Observation::scene`] with [`Observation::cameras`], so sim steps/s can be measured alone.

use joyra_model::action_space::{self, Embodiment, ACTION_DIM};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::embodiment::{build_robot, MAX_IMAGE_SIZE, MIN_IMAGE_SIZE};
use super::robot::{Robot, RobotError};
use super::scene::{Camera, Scene};
use super::tasks::{self, Setting, Task};
use super::world::World;

/// Errors of the simulated world.
#[derive(Debug, thiserror::Error, PartialEq)]
#[non_exhaustive]
pub enum SimError {
    /// The image size is outside `MIN_IMAGE_SIZE..=MAX_IMAGE_SIZE`.
    #[error("image size {got} outside {MIN_IMAGE_SIZE}..={MAX_IMAGE_SIZE}")]
    ImageSize {
        /// What was asked.
        got: u32,
    },
    /// The task needs two arms and the embodiment has one.
    #[error("task `{task}` needs two arms; embodiment `{embodiment}` has one (use g1_gripper or g1_dexterous)")]
    UnsupportedEmbodiment {
        /// The task.
        task: &'static str,
        /// The embodiment.
        embodiment: &'static str,
    },
    /// The embodiment was declared in data; the sim has no body for it.
    #[error("embodiment `{embodiment}` is declared in data; the sim has no body for it")]
    NotSimulated {
        /// The embodiment.
        embodiment: &'static str,
    },
    /// The robot could not follow the action (non-finite value, IK failure).
    #[error("task `{task}` seed {seed} tick {tick}: {source}")]
    Robot {
        /// The task.
        task: &'static str,
        /// The seed.
        seed: u64,
        /// The tick.
        tick: u64,
        /// What went wrong.
        #[source]
        source: RobotError,
    },
}

/// What an environment is.
#[derive(Debug, Clone, PartialEq)]
pub struct EnvConfig {
    /// Which task.
    pub task: Task,
    /// Easy or Hard.
    pub setting: Setting,
    /// The seed of the scene's randomisation.
    pub seed: u64,
    /// Which embodiment.
    pub embodiment: Embodiment,
    /// Square image side of every camera, pixels (default 64, at most 224).
    pub image_size: u32,
    /// Whether the wrist cameras are produced.
    pub wrist_cameras: bool,
}

impl EnvConfig {
    /// A configuration with 64×64 images and no wrist cameras.
    pub fn new(task: Task, setting: Setting, seed: u64, embodiment: Embodiment) -> EnvConfig {
        EnvConfig {
            task,
            setting,
            seed,
            embodiment,
            image_size: 64,
            wrist_cameras: false,
        }
    }
}

/// What the policy sees at a tick.
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    /// State in the unified layout (end-effector poses in the camera frame, gripper openings,
    /// hand closures; unrealised dimensions 0).
    pub state: [f32; ACTION_DIM],
    /// The scene to draw.
    pub scene: Scene,
    /// The cameras to draw it from (the head camera first).
    pub cameras: Vec<Camera>,
    /// The task's instruction.
    pub instruction: String,
}

/// What a step reports.
#[derive(Debug, Clone, PartialEq)]
pub struct StepResult {
    /// Each rubric item and whether it is done (latched).
    pub rubric: Vec<(String, bool)>,
    /// True when every item is done or the tick budget is spent.
    pub done: bool,
}

/// A running episode of one task.
#[derive(Debug, Clone)]
pub struct Env {
    config: EnvConfig,
    /// The robot.
    pub robot: Robot,
    /// The table and its objects.
    pub world: World,
    instruction: String,
    target: Option<String>,
    done_items: Vec<bool>,
    tick: u64,
    last_state: [f32; ACTION_DIM],
}

impl Env {
    /// Build the episode of `config`: the task's scene for the seed, the robot at rest.
    pub fn new(config: EnvConfig) -> Result<Env, SimError> {
        if !(MIN_IMAGE_SIZE..=MAX_IMAGE_SIZE).contains(&config.image_size) {
            return Err(SimError::ImageSize {
                got: config.image_size,
            });
        }
        if config.task.needs_two_arms() && super::embodiment::arm_sides(config.embodiment).len() < 2
        {
            return Err(SimError::UnsupportedEmbodiment {
                task: config.task.name(),
                embodiment: config.embodiment.name(),
            });
        }
        let mut rng = ChaCha8Rng::seed_from_u64(config.seed ^ 0x6a6f_7972_6173_696d);
        let built = tasks::build(config.task, config.setting, &mut rng);
        let robot = build_robot(config.embodiment, config.image_size, config.wrist_cameras).ok_or(
            SimError::NotSimulated {
                embodiment: config.embodiment.name(),
            },
        )?;
        let n = config.task.rubric_items().len();
        let mut env = Env {
            config,
            robot,
            world: built.world,
            instruction: built.instruction,
            target: built.target,
            done_items: vec![false; n],
            tick: 0,
            last_state: [0.0; ACTION_DIM],
        };
        env.last_state = env.compute_state();
        Ok(env)
    }

    /// The configuration.
    pub fn config(&self) -> &EnvConfig {
        &self.config
    }

    /// The instruction.
    pub fn instruction(&self) -> &str {
        &self.instruction
    }

    /// For Remedy, the object name of the named drug.
    pub fn target(&self) -> Option<&str> {
        self.target.as_deref()
    }

    /// Ticks stepped so far.
    pub fn tick(&self) -> u64 {
        self.tick
    }

    /// The unified state now (cheap; no scene).
    pub fn state(&self) -> [f32; ACTION_DIM] {
        self.last_state
    }

    fn compute_state(&self) -> [f32; ACTION_DIM] {
        let mut s = self.robot.state();
        // Keep the axis-angle continuous across π from tick to tick.
        for arm in &self.robot.arms {
            let g = arm.side.pose_group().range();
            let prev = [
                self.last_state[g.start + 3] as f64,
                self.last_state[g.start + 4] as f64,
                self.last_state[g.start + 5] as f64,
            ];
            let cur = [
                s[g.start + 3] as f64,
                s[g.start + 4] as f64,
                s[g.start + 5] as f64,
            ];
            let r = if self.tick == 0 && prev == [0.0; 3] {
                cur
            } else {
                action_space::continuous_axis_angle(prev, cur)
            };
            for k in 0..3 {
                s[g.start + 3 + k] = r[k] as f32;
            }
        }
        s
    }

    /// The observation now: state, scene, cameras, instruction.
    pub fn observation(&self) -> Observation {
        Observation {
            state: self.last_state,
            scene: self.world.scene(&self.robot),
            cameras: self.robot.cameras(),
            instruction: self.instruction.clone(),
        }
    }

    /// Apply one action (unified layout, camera-frame poses; unrealised entries ignored) for
    /// one tick of 1/20 s: the arms track it through the QP IK, the world updates grasps,
    /// articulations and pouring, and the rubric is graded.
    pub fn step(&mut self, action: &[f32; ACTION_DIM]) -> Result<StepResult, SimError> {
        let cfg = &self.config;
        self.robot
            .apply_action(action)
            .map_err(|source| SimError::Robot {
                task: cfg.task.name(),
                seed: cfg.seed,
                tick: self.tick,
                source,
            })?;
        self.world.update(&mut self.robot);
        self.tick += 1;
        self.last_state = self.compute_state();
        tasks::grade(
            self.config.task,
            &self.world,
            self.target.as_deref(),
            &mut self.done_items,
        );
        Ok(StepResult {
            rubric: self.rubric(),
            done: self.success() || self.tick >= self.config.task.max_ticks(),
        })
    }

    /// Distance, m, from the nearer hand's tool centre to the nearest grasp site of an object
    /// no hand holds (what a grasp needs within `CAPTURE_RADIUS_M`); `None` when every such
    /// object is held or there is none. A diagnostic of how close a failing policy gets.
    pub fn nearest_grasp_site_m(&self) -> Option<f64> {
        self.robot
            .arms
            .iter()
            .filter_map(|a| self.grasp_site_m_of(a.side))
            .min_by(f64::total_cmp)
    }

    /// The same for one arm: its tool centre's distance to the nearest free grasp site, m;
    /// `None` for an arm the robot lacks or a world without free sites.
    pub fn grasp_site_m_of(&self, side: super::robot::ArmSide) -> Option<f64> {
        let a = self.robot.arms.iter().find(|a| a.side == side)?;
        let t = a.world_from_tool().translation.vector;
        self.world
            .nearest_free_grasp_site_m(&nalgebra::Point3::from(t))
    }

    /// Each rubric item with its flag.
    pub fn rubric(&self) -> Vec<(String, bool)> {
        self.config
            .task
            .rubric_items()
            .iter()
            .zip(&self.done_items)
            .map(|(s, d)| (s.to_string(), *d))
            .collect()
    }

    /// Items done / items.
    pub fn rubric_score(&self) -> f64 {
        let n = self.done_items.len().max(1);
        self.done_items.iter().filter(|d| **d).count() as f64 / n as f64
    }

    /// All items done.
    pub fn success(&self) -> bool {
        self.done_items.iter().all(|d| *d)
    }
}
