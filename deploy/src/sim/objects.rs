//! The things on the table: rigid objects built from primitives (boxes, cylinders, spheres
//! and compounds of them), supports (plates, the mouse pad, the baking tray), containers (the
//! trash can, the package bag, the pouring container), the hook bracket, articulated parts
//! (the oven door on a hinge, the tray on a slide) and contents (liquid in a cup, scraps on a
//! plate) that pour out when tilted.
//!
//! Every object's frame has its origin at the centre of its bottom face with z up when it
//! stands upright. This module defines data and constructors; the rules (grasping, settling,
//! pouring) live in [`super::world`].

use nalgebra::{Isometry3, Point3, Vector3};

use super::robot::ArmSide;
use super::scene::{Shape, Surface};

/// Index of an object in [`super::world::World::objects`].
pub type ObjectId = usize;

/// One primitive of an object, in the object's frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Part {
    /// Geometry.
    pub shape: Shape,
    /// Pose in the object's frame.
    pub object_from_part: Isometry3<f64>,
    /// Colour or texture.
    pub surface: Surface,
}

/// What an object does for others.
#[derive(Debug, Clone, PartialEq)]
pub enum Role {
    /// Nothing rests on it.
    Item,
    /// Objects released over it rest on its top face (plates, the mouse pad, the tray).
    Support {
        /// Height of the top face above the object's origin, m.
        top_m: f64,
        /// Half extents of the top face in the object's xy, m.
        half_xy: [f64; 2],
    },
    /// Objects released over its opening fall inside and rest on its floor.
    Container {
        /// Height of the inner floor above the origin, m.
        floor_m: f64,
        /// Half extents of the opening in the object's xy, m (a round one uses its radius twice).
        half_xy: [f64; 2],
        /// Height of the rim above the origin, m.
        rim_m: f64,
    },
    /// A hook bracket: objects released with their hang site near the arm hang on it.
    Hook {
        /// The middle of the hook's arm, in the object's frame.
        arm_point: Point3<f64>,
        /// Half length of the arm along the object's x, m.
        arm_half_len_m: f64,
    },
}

/// How an object's pose is determined.
#[derive(Debug, Clone, PartialEq)]
pub enum Attach {
    /// Resting on the table where it is.
    Table,
    /// Held by an arm's effector, at a fixed offset.
    Held {
        /// The arm.
        side: ArmSide,
        /// The object's pose in the tool frame.
        tool_from_object: Isometry3<f64>,
    },
    /// Resting on (or inside, or hanging from) another object, at a fixed offset.
    On {
        /// The support, container or hook.
        parent: ObjectId,
        /// The object's pose in the parent's frame.
        parent_from_object: Isometry3<f64>,
    },
    /// A moving part of another object (door, tray).
    Articulated(Articulation),
    /// Fixed in the world (oven body, hook bracket).
    Fixed,
}

/// The kind of an articulation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum JointKind {
    /// Rotation about the joint frame's y axis, value in rad.
    Hinge,
    /// Translation along the joint frame's x axis, value in m.
    Slide,
}

/// A one-DoF joint of a part to its parent.
#[derive(Debug, Clone, PartialEq)]
pub struct Articulation {
    /// The body the part moves on.
    pub parent: ObjectId,
    /// The joint frame in the parent's frame.
    pub parent_from_joint: Isometry3<f64>,
    /// Hinge or slide.
    pub kind: JointKind,
    /// Current value (rad or m).
    pub value: f64,
    /// Lower limit.
    pub lower: f64,
    /// Upper limit.
    pub upper: f64,
    /// The part's pose in the joint frame at value 0.
    pub joint_from_part: Isometry3<f64>,
    /// Which arm holds the handle, if any.
    pub held_by: Option<ArmSide>,
}

impl Articulation {
    /// The part's pose in the parent's frame at the current value.
    pub fn parent_from_part(&self) -> Isometry3<f64> {
        let motion = match self.kind {
            JointKind::Hinge => Isometry3::rotation(Vector3::y() * self.value),
            JointKind::Slide => Isometry3::translation(self.value, 0.0, 0.0),
        };
        self.parent_from_joint * motion * self.joint_from_part
    }
}

/// What a cup or plate carries and can pour.
#[derive(Debug, Clone, PartialEq)]
pub struct Contents {
    /// `liquid` or `scraps`.
    pub kind: ContentsKind,
    /// Fraction still inside, 0..1.
    pub amount: f64,
    /// Fraction poured into each container so far.
    pub poured_into: Vec<(ObjectId, f64)>,
    /// Fraction spilled outside any container.
    pub spilled: f64,
    /// Colour of the contents.
    pub colour: [f32; 3],
    /// Height of the contents' surface above the origin when full, m.
    pub fill_height_m: f64,
    /// Radius of the contents' disc, m.
    pub radius_m: f64,
}

/// The kinds of contents.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ContentsKind {
    /// Water in a cup.
    Liquid,
    /// Food scraps on a plate.
    Scraps,
}

/// One object in the world.
#[derive(Debug, Clone, PartialEq)]
pub struct Object {
    /// Stable name (`mouse`, `pad`, `trash_can`, `drug_2`, …), unique in a world.
    pub name: String,
    /// What a person would call it (`the red medicine box`); used by instructions and VQA.
    pub label: String,
    /// Its primitives.
    pub parts: Vec<Part>,
    /// Pose in the world.
    pub world_from_object: Isometry3<f64>,
    /// Where a closing effector can take it, in the object's frame.
    pub grasp_sites: Vec<Point3<f64>>,
    /// Whether it can be picked up (false for the oven body, the hook, the table clutter).
    pub movable: bool,
    /// What it does for others.
    pub role: Role,
    /// How its pose is determined.
    pub attach: Attach,
    /// What it carries.
    pub contents: Option<Contents>,
    /// Footprint radius in xy, m (for placing objects apart).
    pub footprint_m: f64,
    /// The main colour (for instructions and VQA).
    pub colour: [f32; 3],
}

fn solid(c: [f32; 3]) -> Surface {
    Surface::Solid(c)
}

fn cyl(radius: f64, height: f64, z0: f64, colour: [f32; 3]) -> Part {
    Part {
        shape: Shape::Cylinder {
            radius,
            half_height: height / 2.0,
        },
        object_from_part: Isometry3::translation(0.0, 0.0, z0 + height / 2.0),
        surface: solid(colour),
    }
}

fn boxp(half: [f64; 3], centre: [f64; 3], colour: [f32; 3]) -> Part {
    Part {
        shape: Shape::Box {
            half_extents: Vector3::new(half[0], half[1], half[2]),
        },
        object_from_part: Isometry3::translation(centre[0], centre[1], centre[2]),
        surface: solid(colour),
    }
}

fn base(name: &str, label: &str, at: Isometry3<f64>, colour: [f32; 3], footprint_m: f64) -> Object {
    Object {
        name: name.to_string(),
        label: label.to_string(),
        parts: Vec::new(),
        world_from_object: at,
        grasp_sites: Vec::new(),
        movable: true,
        role: Role::Item,
        attach: Attach::Table,
        contents: None,
        footprint_m,
        colour,
    }
}

/// Over-ear headphones lying flat: a U-shaped headband (top bar at +x) and two ear cups.
/// The grasp (and hang) site is the middle of the headband.
pub fn headphones(at: Isometry3<f64>, colour: [f32; 3]) -> Object {
    let mut o = base("headphones", "the headphones", at, colour, 0.11);
    let dark = [colour[0] * 0.5, colour[1] * 0.5, colour[2] * 0.5];
    o.parts
        .push(boxp([0.012, 0.085, 0.008], [0.07, 0.0, 0.008], colour));
    for s in [-1.0, 1.0] {
        o.parts.push(boxp(
            [0.035, 0.01, 0.008],
            [0.035, s * 0.085, 0.008],
            colour,
        ));
        o.parts.push(Part {
            shape: Shape::Cylinder {
                radius: 0.035,
                half_height: 0.015,
            },
            object_from_part: Isometry3::new(
                Vector3::new(0.0, s * 0.075, 0.035),
                Vector3::x() * std::f64::consts::FRAC_PI_2,
            ),
            surface: solid(dark),
        });
    }
    o.grasp_sites.push(Point3::new(0.07, 0.0, 0.016));
    o
}

/// The hook bracket: a base plate, a post, and an arm along −x at `arm_height_m`.
pub fn hook_bracket(at: Isometry3<f64>, arm_height_m: f64) -> Object {
    let c = [0.25, 0.25, 0.28];
    let mut o = base("bracket", "the hook bracket", at, c, 0.07);
    o.parts
        .push(boxp([0.05, 0.05, 0.005], [0.0, 0.0, 0.005], c));
    o.parts.push(cyl(0.012, arm_height_m + 0.02, 0.0, c));
    o.parts
        .push(boxp([0.05, 0.008, 0.008], [-0.05, 0.0, arm_height_m], c));
    o.parts.push(boxp(
        [0.008, 0.008, 0.02],
        [-0.1, 0.0, arm_height_m + 0.02],
        c,
    ));
    o.movable = false;
    o.attach = Attach::Fixed;
    o.role = Role::Hook {
        arm_point: Point3::new(-0.055, 0.0, arm_height_m + 0.008),
        arm_half_len_m: 0.04,
    };
    o
}

/// A computer mouse: a rounded box; grasped from above.
pub fn mouse(at: Isometry3<f64>, colour: [f32; 3]) -> Object {
    let mut o = base("mouse", "the mouse", at, colour, 0.05);
    o.parts
        .push(boxp([0.03, 0.02, 0.012], [0.0, 0.0, 0.012], colour));
    o.parts.push(Part {
        shape: Shape::Sphere { radius: 0.02 },
        object_from_part: Isometry3::translation(0.01, 0.0, 0.02),
        surface: solid(colour),
    });
    o.grasp_sites.push(Point3::new(0.0, 0.0, 0.022));
    o
}

/// A mouse pad: a thin support.
pub fn mouse_pad(at: Isometry3<f64>, colour: [f32; 3]) -> Object {
    let mut o = base("pad", "the mouse pad", at, colour, 0.1);
    o.parts
        .push(boxp([0.09, 0.11, 0.002], [0.0, 0.0, 0.002], colour));
    o.movable = false;
    o.role = Role::Support {
        top_m: 0.004,
        half_xy: [0.09, 0.11],
    };
    o
}

/// A laptop-like clutter object for the office desk (not movable).
pub fn laptop(at: Isometry3<f64>) -> Object {
    let c = [0.3, 0.3, 0.33];
    let mut o = base("laptop", "the laptop", at, c, 0.14);
    o.parts.push(boxp([0.1, 0.14, 0.008], [0.0, 0.0, 0.008], c));
    o.parts.push(boxp(
        [0.006, 0.14, 0.09],
        [0.1, 0.0, 0.1],
        [0.15, 0.2, 0.35],
    ));
    o.movable = false;
    o.attach = Attach::Fixed;
    o
}

/// A paper cup holding liquid; grasped from the side at mid height.
pub fn paper_cup(at: Isometry3<f64>, colour: [f32; 3]) -> Object {
    let mut o = base("cup", "the paper cup", at, colour, 0.045);
    o.parts.push(cyl(0.03, 0.1, 0.0, colour));
    o.grasp_sites.push(Point3::new(0.0, 0.0, 0.05));
    o.contents = Some(Contents {
        kind: ContentsKind::Liquid,
        amount: 1.0,
        poured_into: Vec::new(),
        spilled: 0.0,
        colour: [0.35, 0.55, 0.9],
        fill_height_m: 0.09,
        radius_m: 0.027,
    });
    o
}

/// A round open container (trash can or pouring basin) of `radius_m` and `height_m`.
pub fn round_container(
    name: &str,
    label: &str,
    at: Isometry3<f64>,
    radius_m: f64,
    height_m: f64,
    colour: [f32; 3],
) -> Object {
    let mut o = base(name, label, at, colour, radius_m + 0.01);
    o.parts.push(cyl(radius_m, 0.01, 0.0, colour));
    // The wall as eight staves around the rim.
    for k in 0..8 {
        let a = k as f64 * std::f64::consts::TAU / 8.0;
        let w = radius_m * 0.42;
        o.parts.push(Part {
            shape: Shape::Box {
                half_extents: Vector3::new(0.004, w, height_m / 2.0),
            },
            object_from_part: Isometry3::new(
                Vector3::new(radius_m * a.cos(), radius_m * a.sin(), height_m / 2.0),
                Vector3::z() * a,
            ),
            surface: solid(colour),
        });
    }
    o.movable = false;
    o.role = Role::Container {
        floor_m: 0.01,
        half_xy: [radius_m * 0.85, radius_m * 0.85],
        rim_m: height_m,
    };
    o
}

/// A plate: a thin round support; graspable at its rim on four sides.
pub fn plate(
    name: &str,
    label: &str,
    at: Isometry3<f64>,
    colour: [f32; 3],
    scraps: bool,
) -> Object {
    let r = 0.085;
    let mut o = base(name, label, at, colour, r + 0.01);
    o.parts.push(cyl(r, 0.014, 0.0, colour));
    for (x, y) in [(0.0, -1.0), (0.0, 1.0), (1.0, 0.0), (-1.0, 0.0)] {
        o.grasp_sites
            .push(Point3::new(x * (r - 0.012), y * (r - 0.012), 0.007));
    }
    o.role = Role::Support {
        top_m: 0.014,
        half_xy: [r * 0.7, r * 0.7],
    };
    if scraps {
        o.contents = Some(Contents {
            kind: ContentsKind::Scraps,
            amount: 1.0,
            poured_into: Vec::new(),
            spilled: 0.0,
            colour: [0.55, 0.35, 0.15],
            fill_height_m: 0.024,
            radius_m: 0.045,
        });
    }
    o
}

/// The toaster oven body (fixed), its drop-down door (hinged along the front bottom edge) and
/// its baking tray (on a slide toward −x). Returns `[body, door, tray]`; the caller fixes the
/// parent ids (`body_id`).
pub fn oven(at: Isometry3<f64>, body_id: ObjectId, colour: [f32; 3]) -> [Object; 3] {
    // Body: 0.26 deep (x), 0.32 wide (y), 0.2 high; open front at x = −0.13.
    let (hx, hy, h) = (0.13, 0.16, 0.2);
    let mut body = base("oven", "the oven", at, colour, 0.2);
    // Raised on four feet 0.03 high, so the open door clears the table.
    let f = 0.03;
    body.parts
        .push(boxp([hx, hy, 0.008], [0.0, 0.0, f + h - 0.008], colour));
    body.parts
        .push(boxp([hx, hy, 0.008], [0.0, 0.0, f + 0.008], colour));
    body.parts.push(boxp(
        [0.008, hy, h / 2.0],
        [hx - 0.008, 0.0, f + h / 2.0],
        colour,
    ));
    for s in [-1.0, 1.0] {
        body.parts.push(boxp(
            [hx, 0.008, h / 2.0],
            [0.0, s * (hy - 0.008), f + h / 2.0],
            colour,
        ));
        for t in [-1.0, 1.0] {
            body.parts.push(boxp(
                [0.01, 0.01, f / 2.0],
                [t * (hx - 0.02), s * (hy - 0.02), f / 2.0],
                [0.1, 0.1, 0.1],
            ));
        }
    }
    body.movable = false;
    body.attach = Attach::Fixed;
    // Door: a panel whose joint frame is the bottom front edge; closed = vertical (value 0),
    // open = lying toward the robot (value −π/2 about y turns +z toward −x).
    let door_colour = [0.2, 0.2, 0.22];
    let mut door = base("oven_door", "the oven door", at, door_colour, 0.0);
    door.parts.push(boxp(
        [0.006, hy - 0.01, h / 2.0 - 0.01],
        [-0.006, 0.0, h / 2.0 - 0.01],
        door_colour,
    ));
    door.parts.push(boxp(
        [0.012, 0.08, 0.006],
        [-0.02, 0.0, h - 0.04],
        [0.8, 0.8, 0.82],
    ));
    door.grasp_sites.push(Point3::new(-0.03, 0.0, h - 0.04));
    door.attach = Attach::Articulated(Articulation {
        parent: body_id,
        parent_from_joint: Isometry3::translation(-hx, 0.0, 0.04),
        kind: JointKind::Hinge,
        value: 0.0,
        lower: -1.45,
        upper: 0.0,
        joint_from_part: Isometry3::identity(),
        held_by: None,
    });
    // Tray: slides along −x out of the oven; joint value 0 = inside, negative = out.
    let tray_colour = [0.55, 0.55, 0.58];
    let mut tray = base("tray", "the baking tray", at, tray_colour, 0.0);
    tray.parts
        .push(boxp([0.1, 0.12, 0.004], [0.0, 0.0, 0.004], tray_colour));
    tray.parts.push(boxp(
        [0.02, 0.05, 0.004],
        [-0.115, 0.0, 0.006],
        [0.3, 0.3, 0.32],
    ));
    tray.grasp_sites.push(Point3::new(-0.125, 0.0, 0.008));
    tray.role = Role::Support {
        top_m: 0.008,
        half_xy: [0.09, 0.11],
    };
    tray.attach = Attach::Articulated(Articulation {
        parent: body_id,
        parent_from_joint: Isometry3::translation(0.0, 0.0, 0.07),
        kind: JointKind::Slide,
        value: 0.0,
        lower: -0.16,
        upper: 0.0,
        joint_from_part: Isometry3::identity(),
        held_by: None,
    });
    [body, door, tray]
}

/// A croissant: three spheres in a crescent; grasped from above at the middle.
pub fn croissant(at: Isometry3<f64>) -> Object {
    let c = [0.85, 0.6, 0.25];
    let mut o = base("croissant", "the croissant", at, c, 0.06);
    o.parts.push(Part {
        shape: Shape::Sphere { radius: 0.022 },
        object_from_part: Isometry3::translation(0.0, 0.0, 0.02),
        surface: solid(c),
    });
    for s in [-1.0, 1.0] {
        o.parts.push(Part {
            shape: Shape::Sphere { radius: 0.016 },
            object_from_part: Isometry3::translation(-0.012, s * 0.028, 0.016),
            surface: solid(c),
        });
    }
    o.grasp_sites.push(Point3::new(0.0, 0.0, 0.025));
    o
}

/// The package bag: an open box container with a handle strap on top; grasped at the strap.
pub fn package_bag(at: Isometry3<f64>, colour: [f32; 3]) -> Object {
    let (hx, hy, h) = (0.06, 0.08, 0.07);
    let mut o = base("bag", "the package bag", at, colour, 0.1);
    o.parts
        .push(boxp([hx, hy, 0.004], [0.0, 0.0, 0.004], colour));
    for s in [-1.0, 1.0] {
        o.parts
            .push(boxp([0.003, hy, h / 2.0], [s * hx, 0.0, h / 2.0], colour));
        o.parts
            .push(boxp([hx, 0.003, h / 2.0], [0.0, s * hy, h / 2.0], colour));
    }
    o.parts.push(boxp(
        [0.004, 0.04, 0.012],
        [0.0, hy - 0.01, h + 0.012],
        [colour[0] * 0.6, colour[1] * 0.6, colour[2] * 0.6],
    ));
    o.grasp_sites.push(Point3::new(0.0, hy - 0.01, h + 0.015));
    o.role = Role::Container {
        floor_m: 0.008,
        half_xy: [hx - 0.01, hy - 0.01],
        rim_m: h,
    };
    o
}

/// A medicine box (the remedy or a distractor), grasped from above.
pub fn medicine_box(name: &str, label: &str, at: Isometry3<f64>, colour: [f32; 3]) -> Object {
    let mut o = base(name, label, at, colour, 0.04);
    o.parts
        .push(boxp([0.018, 0.028, 0.022], [0.0, 0.0, 0.022], colour));
    o.parts.push(boxp(
        [0.0185, 0.012, 0.008],
        [0.0, 0.0, 0.03],
        [0.95, 0.95, 0.95],
    ));
    o.grasp_sites.push(Point3::new(0.0, 0.0, 0.04));
    o
}

/// A clutter object for Hard scenes: box, cylinder or sphere (not graspable).
pub fn clutter(name: &str, at: Isometry3<f64>, kind: u32, colour: [f32; 3]) -> Object {
    let mut o = base(name, "a distractor", at, colour, 0.045);
    match kind % 3 {
        0 => o
            .parts
            .push(boxp([0.025, 0.03, 0.025], [0.0, 0.0, 0.025], colour)),
        1 => o.parts.push(cyl(0.025, 0.07, 0.0, colour)),
        _ => o.parts.push(Part {
            shape: Shape::Sphere { radius: 0.025 },
            object_from_part: Isometry3::translation(0.0, 0.0, 0.025),
            surface: solid(colour),
        }),
    }
    o.movable = false;
    o
}
