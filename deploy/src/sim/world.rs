//! The kinematic world: the table, its objects and the rules that move them. This is **not a
//! physics engine** — there are no forces, contacts or collisions. Instead:
//!
//! - **Grasp**: when an effector closes (gripper opening falls below ½, or a hand's mean
//!   closure rises above ½) with a movable object's grasp site within [`CAPTURE_RADIUS_M`] of
//!   the grasp centre between its fingers, the object is held at a fixed offset from the tool.
//!   Closing on an object that the other arm holds takes it over (a hand-over). A held handle
//!   of an articulated part (oven door, tray) drives the joint: its value follows the tool's
//!   position projected onto the joint, within the limits and the oven's interlocks (the tray
//!   slides only with the door open; the door closes only with the tray in).
//! - **Release**: when the effector opens, the object is let go and **settles** on the highest
//!   surface below it: inside a container whose opening is under it, on a support (plate, pad,
//!   tray), hanging on a hook when its hang site is at the hook's arm, else on the table. It
//!   lands upright, keeping its yaw; things resting on it move with it.
//! - **Pouring**: contents (liquid in a cup, scraps on a plate) run out while the carrier is
//!   tilted past [`POUR_TILT_RAD`]; what runs out over a container's opening goes into it, the
//!   rest is spilled.
//!
//! It must not render and must not know the tasks' rubrics.

use std::collections::HashMap;

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};

use super::objects::{Attach, ContentsKind, JointKind, Object, ObjectId, Role};
use super::robot::{ArmSide, Robot};
use super::scene::{Light, Primitive, Scene, Shape, Surface};

/// How close a grasp site must be to the grasp centre for a closing effector to take it, m.
pub const CAPTURE_RADIUS_M: f64 = 0.03;
/// Tilt of a carrier (angle between its z axis and the world's) beyond which contents pour, rad.
pub const POUR_TILT_RAD: f64 = 1.05;
/// Fraction of full contents that pours out per second at full tilt.
pub const POUR_RATE_PER_S: f64 = 1.5;
/// While holding, an effector's opening cannot fall below this (the object blocks it).
pub const HELD_OPENING: f64 = 0.3;

/// Something that happened in the world, for rubrics and logs.
#[derive(Debug, Clone, PartialEq)]
pub enum WorldEvent {
    /// An arm took an object.
    Grasped {
        /// Tick.
        tick: u64,
        /// The object.
        object: ObjectId,
        /// The arm.
        side: ArmSide,
    },
    /// An object changed hands from one arm to the other.
    HandedOver {
        /// Tick.
        tick: u64,
        /// The object.
        object: ObjectId,
        /// The arm that gave it.
        from: ArmSide,
        /// The arm that took it.
        to: ArmSide,
    },
    /// An arm let an object go and it settled.
    Released {
        /// Tick.
        tick: u64,
        /// The object.
        object: ObjectId,
        /// Where it settled (`None` = the table).
        on: Option<ObjectId>,
    },
}

/// The look of the room and table (randomised in the Hard setting).
#[derive(Debug, Clone, PartialEq)]
pub struct Appearance {
    /// Table-top surface.
    pub table: Surface,
    /// Table-top height relative to nominal, m.
    pub table_dz_m: f64,
    /// Wall behind the table.
    pub wall: Surface,
    /// Colour where nothing is drawn.
    pub background: [f32; 3],
    /// The light.
    pub light: Light,
}

impl Default for Appearance {
    fn default() -> Self {
        Appearance {
            table: Surface::Solid([0.72, 0.6, 0.45]),
            table_dz_m: 0.0,
            wall: Surface::Solid([0.82, 0.84, 0.86]),
            background: [0.9, 0.92, 0.95],
            light: Light {
                direction: Vector3::new(0.3, 0.2, -1.0),
                ambient: 0.45,
                diffuse: 0.6,
            },
        }
    }
}

/// The table and everything on it.
#[derive(Debug, Clone, PartialEq)]
pub struct World {
    /// The objects; their indices are [`ObjectId`]s.
    pub objects: Vec<Object>,
    /// The room's look.
    pub appearance: Appearance,
    /// Control ticks so far.
    pub tick: u64,
    /// What happened, in order.
    pub events: Vec<WorldEvent>,
    was_closed: HashMap<ArmSide, bool>,
    /// Interlocks of articulated parts: (door, tray) pairs of an oven.
    pub oven_interlocks: Vec<(ObjectId, ObjectId)>,
    dt_s: f64,
}

/// Half extent of the table top, m (x from 0.12 to 0.92, y ±0.7).
pub const TABLE_X: (f64, f64) = (0.12, 0.92);
/// Half width of the table, m.
pub const TABLE_HALF_Y: f64 = 0.7;

impl World {
    /// A world with these objects and look, and no history.
    pub fn new(objects: Vec<Object>, appearance: Appearance) -> World {
        let mut w = World {
            objects,
            appearance,
            tick: 0,
            events: Vec::new(),
            was_closed: HashMap::new(),
            oven_interlocks: Vec::new(),
            dt_s: 1.0 / super::CONTROL_HZ,
        };
        w.resolve_poses(None);
        w
    }

    /// Height of the table top in the world, m.
    pub fn table_z(&self) -> f64 {
        self.appearance.table_dz_m
    }

    /// The id of the object named `name`.
    pub fn id(&self, name: &str) -> Option<ObjectId> {
        self.objects.iter().position(|o| o.name == name)
    }

    /// Which arm holds `id`, if any (articulated parts count by their handle).
    pub fn holder(&self, id: ObjectId) -> Option<ArmSide> {
        match &self.objects.get(id)?.attach {
            Attach::Held { side, .. } => Some(*side),
            Attach::Articulated(a) => a.held_by,
            _ => None,
        }
    }

    /// What `id` rests on (support, container or hook), if not the table or a hand.
    pub fn parent(&self, id: ObjectId) -> Option<ObjectId> {
        match &self.objects.get(id)?.attach {
            Attach::On { parent, .. } => Some(*parent),
            _ => None,
        }
    }

    /// True when `id` rests (directly or through other objects) on or in `ancestor`.
    pub fn is_within(&self, id: ObjectId, ancestor: ObjectId) -> bool {
        let mut cur = id;
        for _ in 0..8 {
            match self.parent(cur) {
                Some(p) if p == ancestor => return true,
                Some(p) => cur = p,
                None => return false,
            }
        }
        false
    }

    /// The current value of an articulated part (rad or m), if `id` is one.
    pub fn joint_value(&self, id: ObjectId) -> Option<f64> {
        match &self.objects.get(id)?.attach {
            Attach::Articulated(a) => Some(a.value),
            _ => None,
        }
    }

    /// World position of grasp site `site` of object `id`.
    pub fn grasp_site(&self, id: ObjectId, site: usize) -> Option<Point3<f64>> {
        let o = self.objects.get(id)?;
        o.grasp_sites.get(site).map(|p| o.world_from_object * p)
    }

    /// Distance, m, from `point` to the nearest grasp site of an object a hand could take
    /// (movable or articulated) that no hand holds now; `None` when there is none.
    pub fn nearest_free_grasp_site_m(&self, point: &Point3<f64>) -> Option<f64> {
        self.objects
            .iter()
            .enumerate()
            .filter(|(id, o)| {
                (o.movable || matches!(o.attach, Attach::Articulated(_)))
                    && self.holder(*id).is_none()
            })
            .flat_map(|(_, o)| {
                o.grasp_sites
                    .iter()
                    .map(move |s| (o.world_from_object * s - point).norm())
            })
            .min_by(f64::total_cmp)
    }

    /// Grasps so far (a hand closing on an object; hand-overs not counted).
    pub fn grasps(&self) -> usize {
        self.events
            .iter()
            .filter(|e| matches!(e, WorldEvent::Grasped { .. }))
            .count()
    }

    /// Advance the world by one tick after the robot moved: grasps and releases, articulated
    /// parts, dependent poses, pouring.
    pub fn update(&mut self, robot: &mut Robot) {
        self.tick += 1;
        let tools: Vec<(ArmSide, Isometry3<f64>, bool)> = robot
            .arms
            .iter()
            .map(|a| (a.side, a.world_from_tool(), a.effector.is_closed()))
            .collect();
        for &(side, tool, closed) in &tools {
            let was = self.was_closed.get(&side).copied().unwrap_or(closed);
            if closed && !was {
                self.try_grasp(side, &tool);
            } else if !closed && was {
                self.release_all(side);
            }
            self.was_closed.insert(side, closed);
        }
        for &(side, tool, _) in &tools {
            self.drive_articulations(side, &tool);
        }
        self.resolve_poses(Some(&tools));
        self.pour();
        // Tell the robot which effectors are blocked by what they hold.
        for arm in &mut robot.arms {
            let holding = self.objects.iter().any(|o| match &o.attach {
                Attach::Held { side, .. } => *side == arm.side,
                Attach::Articulated(a) => a.held_by == Some(arm.side),
                _ => false,
            });
            arm.blocked_opening = if holding { Some(HELD_OPENING) } else { None };
        }
    }

    fn try_grasp(&mut self, side: ArmSide, tool: &Isometry3<f64>) {
        let centre = Point3::from(tool.translation.vector);
        let mut best: Option<(ObjectId, f64)> = None;
        for (id, o) in self.objects.iter().enumerate() {
            let grabbable = o.movable || matches!(o.attach, Attach::Articulated(_));
            if !grabbable {
                continue;
            }
            if self.holder(id) == Some(side) {
                continue;
            }
            for s in &o.grasp_sites {
                let d = (o.world_from_object * s - centre).norm();
                if d <= CAPTURE_RADIUS_M && best.is_none_or(|(_, bd)| d < bd) {
                    best = Some((id, d));
                }
            }
        }
        let Some((id, _)) = best else { return };
        let previous = self.holder(id);
        let tick = self.tick;
        let obj_pose = self.objects[id].world_from_object;
        match &mut self.objects[id].attach {
            Attach::Articulated(a) => a.held_by = Some(side),
            attach => {
                *attach = Attach::Held {
                    side,
                    tool_from_object: tool.inverse() * obj_pose,
                }
            }
        }
        match previous {
            Some(from) if from != side => {
                self.events.push(WorldEvent::HandedOver {
                    tick,
                    object: id,
                    from,
                    to: side,
                });
            }
            _ => self.events.push(WorldEvent::Grasped {
                tick,
                object: id,
                side,
            }),
        }
    }

    fn release_all(&mut self, side: ArmSide) {
        for id in 0..self.objects.len() {
            let held_here = match &self.objects[id].attach {
                Attach::Held { side: s, .. } => *s == side,
                Attach::Articulated(a) => a.held_by == Some(side),
                _ => false,
            };
            if !held_here {
                continue;
            }
            if let Attach::Articulated(a) = &mut self.objects[id].attach {
                a.held_by = None;
                continue;
            }
            let on = self.settle(id);
            let tick = self.tick;
            self.events.push(WorldEvent::Released {
                tick,
                object: id,
                on,
            });
        }
    }

    /// Let `id` settle on the highest surface below it; returns what it rests on.
    fn settle(&mut self, id: ObjectId) -> Option<ObjectId> {
        let pose = self.objects[id].world_from_object;
        let p = pose.translation.vector;
        // The lowest point of the object's parts approximates its bottom; use its origin's xy.
        let bottom_z = self.lowest_z(id);
        // Hooks first: the hang site near the arm.
        if let Some(site) = self.objects[id].grasp_sites.first().map(|s| pose * s) {
            for (hid, h) in self.objects.iter().enumerate() {
                if let Role::Hook {
                    arm_point,
                    arm_half_len_m,
                } = &h.role
                {
                    let local = h.world_from_object.inverse() * site;
                    let dx = (local.x - arm_point.x).abs();
                    let dy = (local.y - arm_point.y).abs();
                    let dz = local.z - arm_point.z;
                    if dx <= *arm_half_len_m && dy <= 0.03 && (-0.01..=0.06).contains(&dz) {
                        // Hang: the headband over the arm, the object turned upright in the hook's frame.
                        let turn = UnitQuaternion::from_axis_angle(
                            &Vector3::y_axis(),
                            -std::f64::consts::FRAC_PI_2,
                        );
                        let hang_local = self.objects[id].grasp_sites[0];
                        let hook_from_obj_rot = turn;
                        let offset = hook_from_obj_rot * hang_local.coords;
                        let target = Point3::new(
                            local
                                .x
                                .clamp(arm_point.x - arm_half_len_m, arm_point.x + arm_half_len_m),
                            arm_point.y,
                            arm_point.z + 0.012,
                        );
                        let parent_from_object = Isometry3::from_parts(
                            Translation3::from(target.coords - offset),
                            hook_from_obj_rot,
                        );
                        self.objects[id].attach = Attach::On {
                            parent: hid,
                            parent_from_object,
                        };
                        self.resolve_poses(None);
                        return Some(hid);
                    }
                }
            }
        }
        let mut best: Option<(ObjectId, f64)> = None;
        for (sid, s) in self.objects.iter().enumerate() {
            if sid == id || self.is_within(sid, id) {
                continue;
            }
            let (top, half) = match &s.role {
                Role::Support { top_m, half_xy } => (*top_m, *half_xy),
                Role::Container {
                    floor_m, half_xy, ..
                } => (*floor_m, *half_xy),
                _ => continue,
            };
            let local = s.world_from_object.inverse() * Point3::from(p);
            if local.x.abs() > half[0] || local.y.abs() > half[1] {
                continue;
            }
            // Upright supports only: a tilted plate holds nothing.
            if (s.world_from_object.rotation * Vector3::z()).z < 0.9 {
                continue;
            }
            let top_world = (s.world_from_object * Point3::new(local.x, local.y, top)).z;
            let rim = match &s.role {
                Role::Container { rim_m, .. } => {
                    (s.world_from_object * Point3::new(0.0, 0.0, *rim_m)).z
                }
                _ => top_world,
            };
            if bottom_z + 0.02 < rim {
                continue;
            }
            if best.is_none_or(|(_, bz)| top_world > bz) {
                best = Some((sid, top_world));
            }
        }
        let yaw = {
            let x = pose.rotation * Vector3::x();
            x.y.atan2(x.x)
        };
        let upright = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw);
        match best {
            Some((sid, z)) => {
                let world_from_object =
                    Isometry3::from_parts(Translation3::new(p.x, p.y, z), upright);
                let parent_from_object =
                    self.objects[sid].world_from_object.inverse() * world_from_object;
                self.objects[id].attach = Attach::On {
                    parent: sid,
                    parent_from_object,
                };
                self.resolve_poses(None);
                Some(sid)
            }
            None => {
                self.objects[id].attach = Attach::Table;
                self.objects[id].world_from_object =
                    Isometry3::from_parts(Translation3::new(p.x, p.y, self.table_z()), upright);
                self.resolve_poses(None);
                None
            }
        }
    }

    fn lowest_z(&self, id: ObjectId) -> f64 {
        let o = &self.objects[id];
        let mut lo = f64::INFINITY;
        for part in &o.parts {
            let c = o.world_from_object * part.object_from_part;
            let r = match part.shape {
                Shape::Box { half_extents } => {
                    let rm = c.rotation.to_rotation_matrix();
                    let m = rm.matrix();
                    (0..3)
                        .map(|k| (m[(2, k)] * half_extents[k]).abs())
                        .sum::<f64>()
                }
                Shape::Cylinder {
                    radius,
                    half_height,
                } => {
                    let ax = c.rotation * Vector3::z();
                    half_height * ax.z.abs() + radius * (1.0 - ax.z * ax.z).max(0.0).sqrt()
                }
                Shape::Sphere { radius } => radius,
            };
            lo = lo.min(c.translation.vector.z - r);
        }
        if lo.is_finite() {
            lo
        } else {
            o.world_from_object.translation.vector.z
        }
    }

    fn drive_articulations(&mut self, side: ArmSide, tool: &Isometry3<f64>) {
        for id in 0..self.objects.len() {
            let Attach::Articulated(a) = &self.objects[id].attach else {
                continue;
            };
            if a.held_by != Some(side) {
                continue;
            }
            let parent_pose = self.objects[a.parent].world_from_object;
            let joint_world = parent_pose * a.parent_from_joint;
            let p = joint_world.inverse() * Point3::from(tool.translation.vector);
            let site = self.objects[id]
                .grasp_sites
                .first()
                .copied()
                .unwrap_or(Point3::origin());
            let site_j = a.joint_from_part * site;
            let mut value = match a.kind {
                JointKind::Hinge => {
                    // The site at angle 0 is at (sx, sz); rotation by θ about y moves it.
                    let base_angle = site_j.x.atan2(site_j.z);
                    p.x.atan2(p.z) - base_angle
                }
                JointKind::Slide => p.x - site_j.x,
            };
            let (mut lo, mut hi) = (a.lower, a.upper);
            for &(door, tray) in &self.oven_interlocks {
                let door_v = match &self.objects[door].attach {
                    Attach::Articulated(d) => d.value,
                    _ => 0.0,
                };
                let tray_v = match &self.objects[tray].attach {
                    Attach::Articulated(t) => t.value,
                    _ => 0.0,
                };
                if id == tray && door_v > -1.2 {
                    // Door not open enough: the tray stays where it is.
                    lo = tray_v;
                    hi = tray_v;
                }
                if id == door && tray_v < -0.02 {
                    // Tray out: the door cannot rise past it.
                    hi = hi.min(-1.3);
                }
            }
            value = value.clamp(lo.min(hi), hi.max(lo));
            if let Attach::Articulated(a) = &mut self.objects[id].attach {
                a.value = value;
            }
        }
    }

    /// Recompute the poses of held, articulated and resting objects from their parents.
    fn resolve_poses(&mut self, tools: Option<&[(ArmSide, Isometry3<f64>, bool)]>) {
        let n = self.objects.len();
        let mut done = vec![false; n];
        for _pass in 0..8 {
            let mut progressed = false;
            for id in 0..n {
                if done[id] {
                    continue;
                }
                let new_pose = match &self.objects[id].attach {
                    Attach::Table | Attach::Fixed => Some(self.objects[id].world_from_object),
                    Attach::Held {
                        side,
                        tool_from_object,
                    } => match tools {
                        Some(t) => t
                            .iter()
                            .find(|(s, _, _)| s == side)
                            .map(|(_, tool, _)| tool * tool_from_object),
                        None => Some(self.objects[id].world_from_object),
                    },
                    Attach::On {
                        parent,
                        parent_from_object,
                    } => {
                        if done[*parent] {
                            Some(self.objects[*parent].world_from_object * parent_from_object)
                        } else {
                            None
                        }
                    }
                    Attach::Articulated(a) => {
                        if done[a.parent] {
                            Some(self.objects[a.parent].world_from_object * a.parent_from_part())
                        } else {
                            None
                        }
                    }
                };
                if let Some(p) = new_pose {
                    self.objects[id].world_from_object = p;
                    done[id] = true;
                    progressed = true;
                }
            }
            if !progressed {
                break;
            }
        }
    }

    fn pour(&mut self) {
        let dt = self.dt_s;
        for id in 0..self.objects.len() {
            let pose = self.objects[id].world_from_object;
            let Some(c) = &self.objects[id].contents else {
                continue;
            };
            if c.amount <= 0.0 {
                continue;
            }
            let up = pose.rotation * Vector3::z();
            let tilt = up.z.clamp(-1.0, 1.0).acos();
            if tilt < POUR_TILT_RAD {
                continue;
            }
            let rate = match c.kind {
                ContentsKind::Liquid => POUR_RATE_PER_S,
                ContentsKind::Scraps => POUR_RATE_PER_S * 1.5,
            };
            let amount = (rate * dt * ((tilt - POUR_TILT_RAD) / 0.5).min(1.0)).min(c.amount);
            // Contents leave at the lowest point of the rim.
            let rim_centre = pose * Point3::new(0.0, 0.0, c.fill_height_m);
            // The rim's lowest point: from the rim centre along −z made perpendicular to the axis.
            let mut down = -Vector3::z() + up * up.z;
            if down.norm() > 1e-9 {
                down = down.normalize();
            }
            let lip = rim_centre + down * c.radius_m;
            let mut into: Option<ObjectId> = None;
            for (cid, o) in self.objects.iter().enumerate() {
                if cid == id {
                    continue;
                }
                if let Role::Container { half_xy, rim_m, .. } = &o.role {
                    let local = o.world_from_object.inverse() * lip;
                    if local.x.abs() <= half_xy[0]
                        && local.y.abs() <= half_xy[1]
                        && local.z > *rim_m - 0.01
                    {
                        into = Some(cid);
                        break;
                    }
                }
            }
            if let Some(c) = &mut self.objects[id].contents {
                c.amount -= amount;
                match into {
                    Some(cid) => match c.poured_into.iter_mut().find(|(k, _)| *k == cid) {
                        Some(entry) => entry.1 += amount,
                        None => c.poured_into.push((cid, amount)),
                    },
                    None => c.spilled += amount,
                }
            }
        }
    }

    /// Fraction of `carrier`'s contents that went into `container`.
    pub fn poured_into(&self, carrier: ObjectId, container: ObjectId) -> f64 {
        self.objects
            .get(carrier)
            .and_then(|o| o.contents.as_ref())
            .map(|c| {
                c.poured_into
                    .iter()
                    .filter(|(k, _)| *k == container)
                    .map(|(_, a)| a)
                    .sum()
            })
            .unwrap_or(0.0)
    }

    /// The primitives of the table, the room and every object (not the robot).
    pub fn primitives(&self) -> Vec<Primitive> {
        let mut out = Vec::new();
        let tz = self.table_z();
        let (x0, x1) = TABLE_X;
        out.push(Primitive {
            shape: Shape::Box {
                half_extents: Vector3::new((x1 - x0) / 2.0, TABLE_HALF_Y, 0.02),
            },
            world_from_shape: Isometry3::translation((x0 + x1) / 2.0, 0.0, tz - 0.02),
            surface: self.appearance.table,
        });
        out.push(Primitive {
            shape: Shape::Box {
                half_extents: Vector3::new(0.01, 2.0, 1.2),
            },
            world_from_shape: Isometry3::translation(1.4, 0.0, 0.3),
            surface: self.appearance.wall,
        });
        out.push(Primitive {
            shape: Shape::Box {
                half_extents: Vector3::new(2.0, 2.0, 0.01),
            },
            world_from_shape: Isometry3::translation(0.5, 0.0, -0.75),
            surface: Surface::Solid([0.45, 0.45, 0.5]),
        });
        for o in &self.objects {
            for part in &o.parts {
                out.push(Primitive {
                    shape: part.shape,
                    world_from_shape: o.world_from_object * part.object_from_part,
                    surface: part.surface,
                });
            }
            if let Some(c) = &o.contents {
                if c.amount > 0.02 {
                    match c.kind {
                        ContentsKind::Liquid => out.push(Primitive {
                            shape: Shape::Cylinder {
                                radius: c.radius_m,
                                half_height: 0.002,
                            },
                            world_from_shape: o.world_from_object
                                * Isometry3::translation(
                                    0.0,
                                    0.0,
                                    c.fill_height_m * (0.3 + 0.7 * c.amount),
                                ),
                            surface: Surface::Solid(c.colour),
                        }),
                        ContentsKind::Scraps => {
                            let k = (c.amount * 4.0).ceil() as usize;
                            for i in 0..k.min(4) {
                                let a = i as f64 * 1.7;
                                out.push(Primitive {
                                    shape: Shape::Sphere { radius: 0.012 },
                                    world_from_shape: o.world_from_object
                                        * Isometry3::translation(
                                            c.radius_m * 0.6 * a.cos(),
                                            c.radius_m * 0.6 * a.sin(),
                                            c.fill_height_m,
                                        ),
                                    surface: Surface::Solid(c.colour),
                                });
                            }
                        }
                    }
                }
            }
        }
        // What was poured into containers shows as a fill inside them.
        for (cid, o) in self.objects.iter().enumerate() {
            if let Role::Container {
                floor_m, half_xy, ..
            } = &o.role
            {
                let mut liquid = 0.0;
                let mut scraps = 0.0;
                for carrier in &self.objects {
                    if let Some(c) = &carrier.contents {
                        let a: f64 = c
                            .poured_into
                            .iter()
                            .filter(|(k, _)| *k == cid)
                            .map(|(_, a)| a)
                            .sum();
                        match c.kind {
                            ContentsKind::Liquid => liquid += a,
                            ContentsKind::Scraps => scraps += a,
                        }
                    }
                }
                if liquid > 0.05 {
                    out.push(Primitive {
                        shape: Shape::Cylinder {
                            radius: half_xy[0].min(half_xy[1]),
                            half_height: 0.002,
                        },
                        world_from_shape: o.world_from_object
                            * Isometry3::translation(0.0, 0.0, floor_m + 0.01 * liquid),
                        surface: Surface::Solid([0.35, 0.55, 0.9]),
                    });
                }
                if scraps > 0.05 {
                    out.push(Primitive {
                        shape: Shape::Sphere { radius: 0.015 },
                        world_from_shape: o.world_from_object
                            * Isometry3::translation(0.0, 0.0, floor_m + 0.012),
                        surface: Surface::Solid([0.55, 0.35, 0.15]),
                    });
                }
            }
        }
        out
    }

    /// The scene of this tick: the world's primitives plus the robot's.
    pub fn scene(&self, robot: &Robot) -> Scene {
        let mut primitives = self.primitives();
        primitives.extend(robot.primitives());
        Scene {
            primitives,
            background: self.appearance.background,
            light: self.appearance.light,
        }
    }
}
