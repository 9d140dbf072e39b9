//! The six tasks of the paper's real-world benchmark (Appendix "Real-World Experiment
//! Details"): Headphones, Mouse, Cup, Croissant, Food Scraps, Remedy. Each builds its table
//! scene for a seed and setting, words its instruction from templates with paraphrases, and
//! grades its rubric exactly as the paper lists it: score = items done / items, success = all
//! items done. Items are latched (once done they stay done), and the items of a sequential
//! task count only after the items before them.
//!
//! Settings: **Easy** keeps the table, wall, light and colours fixed and adds no clutter;
//! **Hard** randomises table and wall textures (checker or noise) and colours, the light,
//! the table height (±3 cm), the object colours and adds 2–4 distractor objects.
//!
//! This module must not move the robot: the scripted experts live in [`super::expert`].

use std::fmt;
use std::str::FromStr;

use nalgebra::{Isometry3, Vector3};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::objects::{self, Object};
use super::scene::{Light, Surface};
use super::world::{Appearance, World};

pub mod croissant;
pub mod cup;
pub mod food_scraps;
pub mod headphones;
pub mod mouse;
pub mod remedy;

/// One of the six benchmark tasks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Task {
    /// Headphones Hanging: the right arm hangs the headphones on the bracket.
    Headphones,
    /// Mouse Picking and Placing: the right arm puts the mouse on the mouse pad.
    Mouse,
    /// Cup Discarding: pick the paper cup, pour into the container, throw it in the trash.
    Cup,
    /// Croissant Toasting: open oven, pull tray, place croissant, push tray, close oven.
    Croissant,
    /// Food Scraps Cleaning: empty the plate into the trash, hand it to the left arm, stack it.
    FoodScraps,
    /// Remedy Packaging: the left arm places the bag, the right arm puts the named drug in.
    Remedy,
}

impl Task {
    /// All tasks, in the paper's order.
    pub const ALL: [Task; 6] = [
        Task::Headphones,
        Task::Mouse,
        Task::Cup,
        Task::Croissant,
        Task::FoodScraps,
        Task::Remedy,
    ];

    /// Stable snake_case name (`food_scraps`).
    pub fn name(self) -> &'static str {
        match self {
            Task::Headphones => "headphones",
            Task::Mouse => "mouse",
            Task::Cup => "cup",
            Task::Croissant => "croissant",
            Task::FoodScraps => "food_scraps",
            Task::Remedy => "remedy",
        }
    }

    /// The rubric items, worded as the paper's Appendix lists them.
    pub fn rubric_items(self) -> &'static [&'static str] {
        match self {
            Task::Headphones => &["Pick up the headphones and hang them on the bracket."],
            Task::Mouse => &["Pick up the mouse and place it on the mouse pad."],
            Task::Cup => {
                &["Pick up the paper cup, pour out the water, and put it in the trash can."]
            }
            Task::Croissant => &[
                "Open the oven door.",
                "Pull out the baking tray.",
                "Pick up the croissant and place it on the baking tray.",
                "Push the baking tray back in.",
                "Close the oven door.",
            ],
            Task::FoodScraps => &[
                "Pick up the plate to empty food scraps.",
                "Pass the plate.",
                "Place the plate on top of the plate.",
            ],
            Task::Remedy => &[
                "Pick up and place the package bag.",
                "Pick up and put the remedy into the package bag.",
            ],
        }
    }

    /// Whether an item counts only once the item before it is done.
    pub fn sequential(self) -> bool {
        matches!(self, Task::Croissant | Task::FoodScraps)
    }

    /// Whether the task needs both arms (so only the G1 embodiments can do it).
    pub fn needs_two_arms(self) -> bool {
        matches!(self, Task::FoodScraps | Task::Remedy)
    }

    /// Control ticks an episode may last before it is cut off.
    pub fn max_ticks(self) -> u64 {
        match self {
            Task::Headphones | Task::Mouse => 600,
            Task::Cup => 900,
            Task::Croissant => 1800,
            Task::FoodScraps => 1400,
            Task::Remedy => 1100,
        }
    }
}

impl fmt::Display for Task {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A name that is not a task or setting.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum ParseError {
    /// Not one of the six tasks.
    #[error(
        "unknown task `{got}`; valid tasks: headphones, mouse, cup, croissant, food_scraps, remedy"
    )]
    UnknownTask {
        /// What was given.
        got: String,
    },
    /// Not `easy` or `hard`.
    #[error("unknown setting `{got}`; valid settings: easy, hard")]
    UnknownSetting {
        /// What was given.
        got: String,
    },
}

impl FromStr for Task {
    type Err = ParseError;
    fn from_str(s: &str) -> Result<Task, ParseError> {
        let norm = s.trim().to_ascii_lowercase().replace(['-', ' '], "_");
        Task::ALL
            .into_iter()
            .find(|t| t.name() == norm)
            .ok_or(ParseError::UnknownTask { got: s.to_string() })
    }
}

/// Easy (clean) or Hard (randomised) scenes, as RoboTwin 2.0 has them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Setting {
    /// Fixed look, no clutter.
    Easy,
    /// Randomised textures, colours, light, table height and clutter.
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
}

impl fmt::Display for Setting {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Setting {
    type Err = ParseError;
    fn from_str(s: &str) -> Result<Setting, ParseError> {
        match s.trim().to_ascii_lowercase().as_str() {
            "easy" => Ok(Setting::Easy),
            "hard" => Ok(Setting::Hard),
            _ => Err(ParseError::UnknownSetting { got: s.to_string() }),
        }
    }
}

/// A named colour of the palette objects draw from (so instructions can name colours).
pub const PALETTE: [(&str, [f32; 3]); 10] = [
    ("red", [0.8, 0.12, 0.1]),
    ("green", [0.15, 0.65, 0.2]),
    ("blue", [0.12, 0.3, 0.85]),
    ("yellow", [0.92, 0.82, 0.1]),
    ("orange", [0.95, 0.5, 0.08]),
    ("purple", [0.55, 0.2, 0.7]),
    ("white", [0.92, 0.92, 0.9]),
    ("black", [0.08, 0.08, 0.09]),
    ("pink", [0.95, 0.5, 0.65]),
    ("cyan", [0.1, 0.75, 0.8]),
];

/// What a task's builder returns: the world, the instruction and the names of the objects the
/// rubric and the expert refer to.
#[derive(Debug, Clone, PartialEq)]
pub struct Built {
    /// The world at tick 0.
    pub world: World,
    /// The instruction, from the task's templates.
    pub instruction: String,
    /// For Remedy: the name of the target drug object.
    pub target: Option<String>,
}

/// The randomisation context of one episode.
pub struct Ctx<'a> {
    /// The episode's generator.
    pub rng: &'a mut ChaCha8Rng,
    /// Easy or Hard.
    pub setting: Setting,
    /// Table-top height (0 in Easy).
    pub table_z: f64,
    /// Footprints taken so far: (x, y, radius).
    pub taken: Vec<(f64, f64, f64)>,
}

impl Ctx<'_> {
    /// A pose on the table at a free spot in `x × y`, with yaw in `yaw`, keeping `radius` clear
    /// of everything placed before; after 200 tries it takes the last candidate.
    pub fn place(
        &mut self,
        x: (f64, f64),
        y: (f64, f64),
        yaw: (f64, f64),
        radius: f64,
    ) -> Isometry3<f64> {
        let mut cand = (x.0, y.0);
        for _ in 0..200 {
            cand = (self.rng.gen_range(x.0..=x.1), self.rng.gen_range(y.0..=y.1));
            if self.taken.iter().all(|&(tx, ty, tr)| {
                ((tx - cand.0).powi(2) + (ty - cand.1).powi(2)).sqrt() > tr + radius
            }) {
                break;
            }
        }
        self.taken.push((cand.0, cand.1, radius));
        let yaw = if yaw.1 > yaw.0 {
            self.rng.gen_range(yaw.0..=yaw.1)
        } else {
            yaw.0
        };
        Isometry3::new(
            Vector3::new(cand.0, cand.1, self.table_z),
            Vector3::z() * yaw,
        )
    }

    /// Reserve a spot (a target area) without placing anything there.
    pub fn reserve(&mut self, x: f64, y: f64, radius: f64) {
        self.taken.push((x, y, radius));
    }

    /// The colour `easy` in Easy; a random palette colour (name, rgb) in Hard.
    pub fn colour(&mut self, easy: usize) -> (&'static str, [f32; 3]) {
        let i = match self.setting {
            Setting::Easy => easy,
            Setting::Hard => self.rng.gen_range(0..PALETTE.len()),
        };
        PALETTE[i % PALETTE.len()]
    }

    /// Pick one of `templates` at random.
    pub fn pick<'t>(&mut self, templates: &[&'t str]) -> &'t str {
        templates[self.rng.gen_range(0..templates.len())]
    }
}

/// The look of the room: fixed in Easy, randomised in Hard.
pub fn appearance(setting: Setting, rng: &mut ChaCha8Rng) -> Appearance {
    match setting {
        Setting::Easy => Appearance::default(),
        Setting::Hard => {
            let mut c = || -> [f32; 3] {
                [
                    rng.gen_range(0.15..0.95),
                    rng.gen_range(0.15..0.95),
                    rng.gen_range(0.15..0.95),
                ]
            };
            let a = c();
            let b = c();
            let wall_base = c();
            let background = c();
            let table = if rng.gen_bool(0.5) {
                Surface::Checker {
                    a,
                    b,
                    cell: rng.gen_range(0.04..0.15),
                }
            } else {
                Surface::Noise {
                    base: a,
                    amplitude: rng.gen_range(0.1..0.4),
                    cell: rng.gen_range(0.02..0.08),
                    seed: rng.gen(),
                }
            };
            let wall = if rng.gen_bool(0.5) {
                Surface::Solid(wall_base)
            } else {
                Surface::Noise {
                    base: wall_base,
                    amplitude: rng.gen_range(0.1..0.3),
                    cell: rng.gen_range(0.05..0.2),
                    seed: rng.gen(),
                }
            };
            Appearance {
                table,
                table_dz_m: rng.gen_range(-0.03..=0.03),
                wall,
                background,
                light: Light {
                    direction: Vector3::new(
                        rng.gen_range(-0.8..0.8),
                        rng.gen_range(-0.8..0.8),
                        -1.0,
                    ),
                    ambient: rng.gen_range(0.25..0.6),
                    diffuse: rng.gen_range(0.35..0.8),
                },
            }
        }
    }
}

/// In Hard, 2–4 clutter objects on free spots of the table; none in Easy.
pub fn clutter(ctx: &mut Ctx<'_>) -> Vec<Object> {
    if ctx.setting == Setting::Easy {
        return Vec::new();
    }
    let n = ctx.rng.gen_range(2..=4);
    let mut out = Vec::new();
    for k in 0..n {
        let at = ctx.place((0.55, 0.75), (-0.45, 0.45), (-3.0, 3.0), 0.05);
        let kind = ctx.rng.gen_range(0..3);
        let (_, colour) = ctx.colour(k);
        out.push(objects::clutter(&format!("clutter_{k}"), at, kind, colour));
    }
    out
}

/// Build the world of `task` for this episode's generator.
pub fn build(task: Task, setting: Setting, rng: &mut ChaCha8Rng) -> Built {
    let look = appearance(setting, rng);
    let mut ctx = Ctx {
        rng,
        setting,
        table_z: look.table_dz_m,
        taken: Vec::new(),
    };
    let (objects, instruction, target, interlocks) = match task {
        Task::Headphones => headphones::build(&mut ctx),
        Task::Mouse => mouse::build(&mut ctx),
        Task::Cup => cup::build(&mut ctx),
        Task::Croissant => croissant::build(&mut ctx),
        Task::FoodScraps => food_scraps::build(&mut ctx),
        Task::Remedy => remedy::build(&mut ctx),
    };
    let mut all = objects;
    all.extend(clutter(&mut ctx));
    let mut world = World::new(all, look);
    world.oven_interlocks = interlocks;
    Built {
        world,
        instruction,
        target,
    }
}

/// What a task builder returns: objects, instruction, target name, oven interlocks.
pub type TaskParts = (Vec<Object>, String, Option<String>, Vec<(usize, usize)>);

/// Evaluate the rubric of `task` on `world`, latching into `done` (one flag per item).
pub fn grade(task: Task, world: &World, target: Option<&str>, done: &mut [bool]) {
    let now: Vec<bool> = match task {
        Task::Headphones => headphones::rubric(world),
        Task::Mouse => mouse::rubric(world),
        Task::Cup => cup::rubric(world),
        Task::Croissant => croissant::rubric(world),
        Task::FoodScraps => food_scraps::rubric(world),
        Task::Remedy => remedy::rubric(world, target),
    };
    for i in 0..done.len().min(now.len()) {
        let prior = !task.sequential() || i == 0 || done[i - 1];
        if now[i] && prior {
            done[i] = true;
        }
    }
}

/// True when `name` rests on `parent` (directly) and no arm holds it.
pub fn resting_on(world: &World, name: &str, parent: &str) -> bool {
    match (world.id(name), world.id(parent)) {
        (Some(o), Some(p)) => world.parent(o) == Some(p) && world.holder(o).is_none(),
        _ => false,
    }
}
