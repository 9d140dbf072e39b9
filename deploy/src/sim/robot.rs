//! The simulated robots: the AgiBot G1-like humanoid (two 7-DoF arms on a torso, parallel
//! grippers or six-joint dexterous hands, a fixed head camera and optional wrist cameras), the
//! single-arm gripper robot and the floating human hand, all driven through the unified action
//! space in the camera frame.
//!
//! Frames: the world frame is the G1 base frame — origin on the torso axis at the nominal
//! table-top height, x forward, y left, z up. Every end-effector ("tool") frame has z along the
//! approach direction (from the wrist to between the fingertips) and x along the direction in
//! which the fingers close; its origin is the grasp centre between the fingertips.
//!
//! This module knows arms, effectors and cameras; it must not know objects or tasks (the
//! world decides what a closed gripper holds).

use joyra_model::action_space::{self, Embodiment, ACTION_DIM};
use nalgebra::{Isometry3, Point3, Translation3, Unit, UnitQuaternion, Vector3};

use super::ik::{ik_tick, IkConfig, IkError};
use super::kinematics::{pose_from_axes, Chain, Joint};
use super::scene::{Camera, Primitive, Shape, Surface};

/// Which side of the body an arm is on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ArmSide {
    /// The robot's left (+y).
    Left,
    /// The robot's right (−y).
    Right,
}

impl ArmSide {
    /// `left` or `right`.
    pub fn name(self) -> &'static str {
        match self {
            ArmSide::Left => "left",
            ArmSide::Right => "right",
        }
    }
    /// The unified-action group of this side's end-effector pose.
    pub fn pose_group(self) -> action_space::Group {
        match self {
            ArmSide::Left => action_space::LEFT_ARM_POSE,
            ArmSide::Right => action_space::RIGHT_ARM_POSE,
        }
    }
    /// The unified-action index of this side's gripper opening.
    pub fn gripper_index(self) -> usize {
        match self {
            ArmSide::Left => action_space::LEFT_GRIPPER.start,
            ArmSide::Right => action_space::RIGHT_GRIPPER.start,
        }
    }
    /// The unified-action group of this side's dexterous-hand joints.
    pub fn hand_group(self) -> action_space::Group {
        match self {
            ArmSide::Left => action_space::LEFT_HAND,
            ArmSide::Right => action_space::RIGHT_HAND,
        }
    }
}

/// Upper-arm length of the G1-like arm (shoulder to elbow), m.
pub const UPPER_ARM_M: f64 = 0.30;
/// Forearm length (elbow to wrist centre), m.
pub const FOREARM_M: f64 = 0.30;
/// Wrist centre to grasp centre, m.
pub const HAND_M: f64 = 0.14;
/// Full finger separation of the parallel gripper at opening 1, m.
pub const GRIPPER_MAX_WIDTH_M: f64 = 0.09;
/// How fast a gripper opening (0..1) or a hand closure can change, per second.
pub const EFFECTOR_RATE_PER_S: f64 = 4.0;
/// Largest speed of the floating human hand, m/s.
pub const HUMAN_HAND_MAX_SPEED_M_S: f64 = 0.8;
/// Largest angular speed of the floating human hand, rad/s.
pub const HUMAN_HAND_MAX_RATE_RAD_S: f64 = 5.0;

/// A 7-DoF arm of the G1-like humanoid: shoulder pitch, roll, yaw; elbow pitch; forearm yaw,
/// wrist pitch, flange roll. At zero every link hangs straight down and the tool points down
/// with its closing axis along −y. `world_from_shoulder` places the shoulder.
pub fn g1_arm(side: ArmSide, world_from_shoulder: Isometry3<f64>) -> Chain {
    let s = side.name();
    // Roll limits mirror between the sides: an arm swings outward further than across the body.
    let (roll_lo, roll_hi) = match side {
        ArmSide::Right => (-1.8, 0.6),
        ArmSide::Left => (-0.6, 1.8),
    };
    let y = Vector3::y_axis();
    let x = Vector3::x_axis();
    let z = Vector3::z_axis();
    let at = |dz: f64| Isometry3::translation(0.0, 0.0, dz);
    let joint = |name: &str,
                 origin: Isometry3<f64>,
                 axis: Unit<Vector3<f64>>,
                 lo: f64,
                 hi: f64,
                 vel: f64| Joint {
        name: format!("{s}_{name}"),
        parent_from_joint: origin,
        axis,
        lower_rad: lo,
        upper_rad: hi,
        max_velocity_rad_s: vel,
    };
    let joints = vec![
        joint("shoulder_pitch", Isometry3::identity(), y, -3.0, 1.0, 2.5),
        joint(
            "shoulder_roll",
            Isometry3::identity(),
            x,
            roll_lo,
            roll_hi,
            2.5,
        ),
        joint("shoulder_yaw", Isometry3::identity(), z, -2.8, 2.8, 3.0),
        joint("elbow_pitch", at(-UPPER_ARM_M), y, -2.6, 0.0, 3.0),
        joint("forearm_yaw", Isometry3::identity(), z, -2.8, 2.8, 3.5),
        joint("wrist_pitch", at(-FOREARM_M), y, -2.0, 2.0, 3.5),
        joint("flange_roll", Isometry3::identity(), z, -2.9, 2.9, 4.0),
    ];
    // Tool at zero: z down, x along −y.
    let tool_rot = pose_from_axes(Point3::origin(), -Vector3::y(), -Vector3::z()).rotation;
    Chain {
        world_from_root: world_from_shoulder,
        joints,
        last_from_tool: Isometry3::from_parts(Translation3::new(0.0, 0.0, -HAND_M), tool_rot),
    }
}

/// The rest ("ready") posture of a G1 arm: elbow bent, hand in front of the shoulder, tool down.
pub fn g1_rest_posture(side: ArmSide) -> Vec<f64> {
    let roll = match side {
        ArmSide::Right => -0.1,
        ArmSide::Left => 0.1,
    };
    vec![-0.55, roll, 0.0, -1.35, 0.0, 1.9, 0.0]
}

/// What is at the end of an arm.
#[derive(Debug, Clone, PartialEq)]
pub enum Effector {
    /// A parallel gripper: opening 0 (closed) .. 1 (open).
    Gripper {
        /// Current opening.
        opening: f64,
    },
    /// A six-joint dexterous hand (thumb rotation, thumb, index, middle, ring, pinky), each
    /// closure 0 (open) .. 1 (closed).
    Hand {
        /// Current closures.
        closure: [f64; 6],
        /// Skin-coloured (the human hand) rather than the robot's grey.
        skin: bool,
    },
}

/// A gripper opening below this is closed (holds what it closed on); the same threshold
/// reads a commanded opening as a close (`runtime::control`'s first-close figure).
pub const GRIPPER_CLOSED_BELOW: f64 = 0.5;

impl Effector {
    /// True when the effector is closed enough to hold something.
    pub fn is_closed(&self) -> bool {
        match self {
            Effector::Gripper { opening } => *opening < GRIPPER_CLOSED_BELOW,
            Effector::Hand { closure, .. } => closure.iter().sum::<f64>() / 6.0 > 0.5,
        }
    }
}

/// How an arm moves its tool.
#[derive(Debug, Clone, PartialEq)]
pub enum Mount {
    /// A serial chain tracked by the QP IK.
    Chain {
        /// The kinematic chain.
        chain: Chain,
        /// Joint positions (rad).
        q: Vec<f64>,
        /// The rest posture of the IK's null-space pull.
        q_rest: Vec<f64>,
    },
    /// A floating tool (the human hand): the pose moves toward the command, rate-limited.
    Floating {
        /// The tool pose in the world.
        world_from_tool: Isometry3<f64>,
    },
}

/// One arm (or floating hand) with its effector.
#[derive(Debug, Clone, PartialEq)]
pub struct Arm {
    /// Which side it realises in the unified action space.
    pub side: ArmSide,
    /// How it moves.
    pub mount: Mount,
    /// What it ends in.
    pub effector: Effector,
    /// While holding, the effector cannot close beyond this opening (0..1), as the object
    /// blocks the fingers; `None` when nothing is held.
    pub blocked_opening: Option<f64>,
}

impl Arm {
    /// The tool (grasp centre) pose in the world.
    pub fn world_from_tool(&self) -> Isometry3<f64> {
        match &self.mount {
            Mount::Chain { chain, q, .. } => chain.forward(q),
            Mount::Floating { world_from_tool } => *world_from_tool,
        }
    }

    /// Joint positions (empty for a floating hand).
    pub fn joints(&self) -> &[f64] {
        match &self.mount {
            Mount::Chain { q, .. } => q,
            Mount::Floating { .. } => &[],
        }
    }
}

/// A robot: its embodiment, arms and cameras.
#[derive(Debug, Clone, PartialEq)]
pub struct Robot {
    /// Which embodiment of the unified action space this is.
    pub embodiment: Embodiment,
    /// The arms (or the floating hand), left before right.
    pub arms: Vec<Arm>,
    /// The fixed camera whose frame the actions and states use.
    pub head_camera: Camera,
    /// Whether wrist cameras are produced.
    pub wrist_cameras: bool,
    /// Image side of every camera (square), pixels.
    pub image_size: u32,
    /// Where the torso stands (G1 embodiments; `None` for the others).
    pub torso: Option<Isometry3<f64>>,
    /// Where the single arm's pedestal stands.
    pub pedestal: Option<Point3<f64>>,
    ik: IkConfig,
}

/// Why a robot could not follow an action.
#[derive(Debug, thiserror::Error, PartialEq)]
#[non_exhaustive]
pub enum RobotError {
    /// An action entry this embodiment realises is NaN or infinite.
    #[error("action index {index} ({group}) is not finite: {value}")]
    NonFiniteAction {
        /// Index into the unified vector.
        index: usize,
        /// The group it belongs to.
        group: &'static str,
        /// The value.
        value: f32,
    },
    /// The IK of an arm failed.
    #[error("{side} arm: {source}")]
    Ik {
        /// The arm.
        side: &'static str,
        /// The solver's error.
        #[source]
        source: IkError,
    },
}

/// A pinhole camera of `size`×`size` pixels, horizontal field of view `fov_deg`, placed at
/// `eye` looking at `target` (OpenCV axes: x right, y down, z forward).
pub fn look_at_camera(
    name: &str,
    size: u32,
    fov_deg: f64,
    eye: Point3<f64>,
    target: Point3<f64>,
) -> Camera {
    let forward = (target - eye).normalize();
    let mut right = forward.cross(&Vector3::z());
    if right.norm() < 1e-6 {
        right = Vector3::x();
    }
    let world_from_camera = pose_from_axes(eye, right.normalize(), forward);
    let f = size as f64 / 2.0 / (fov_deg.to_radians() / 2.0).tan();
    Camera {
        name: name.to_string(),
        width: size,
        height: size,
        fx: f,
        fy: f,
        cx: size as f64 / 2.0,
        cy: size as f64 / 2.0,
        world_from_camera,
    }
}

/// The unified 6-vector (translation, axis-angle) of a pose.
pub fn pose_to_vec6(pose: &Isometry3<f64>) -> [f64; 6] {
    let t = pose.translation.vector;
    let r = pose.rotation.scaled_axis();
    [t.x, t.y, t.z, r.x, r.y, r.z]
}

/// The pose of a unified 6-vector (translation, axis-angle).
pub fn vec6_to_pose(v: &[f64; 6]) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(v[0], v[1], v[2]),
        UnitQuaternion::from_scaled_axis(Vector3::new(v[3], v[4], v[5])),
    )
}

impl Robot {
    /// Assemble a robot; used by [`super::embodiment::build_robot`].
    pub fn new(
        embodiment: Embodiment,
        arms: Vec<Arm>,
        head_camera: Camera,
        wrist_cameras: bool,
        image_size: u32,
        torso: Option<Isometry3<f64>>,
        pedestal: Option<Point3<f64>>,
    ) -> Robot {
        Robot {
            embodiment,
            arms,
            head_camera,
            wrist_cameras,
            image_size,
            torso,
            pedestal,
            ik: IkConfig::default(),
        }
    }

    /// The arm on `side`, if this robot has one.
    pub fn arm(&self, side: ArmSide) -> Option<&Arm> {
        self.arms.iter().find(|a| a.side == side)
    }

    /// The arm on `side`, mutably.
    pub fn arm_mut(&mut self, side: ArmSide) -> Option<&mut Arm> {
        self.arms.iter_mut().find(|a| a.side == side)
    }

    /// `camera_from_world` of the action frame (the head camera).
    pub fn camera_from_world(&self) -> Isometry3<f64> {
        self.head_camera.world_from_camera.inverse()
    }

    /// A world tool pose expressed in the action (head camera) frame.
    pub fn to_camera_frame(&self, world_from_tool: &Isometry3<f64>) -> Isometry3<f64> {
        self.camera_from_world() * world_from_tool
    }

    /// A camera-frame tool pose expressed in the world frame.
    pub fn to_world_frame(&self, camera_from_tool: &Isometry3<f64>) -> Isometry3<f64> {
        self.head_camera.world_from_camera * camera_from_tool
    }

    /// The state in the unified layout: each arm's tool pose in the camera frame, gripper
    /// openings or hand closures; unrealised dimensions are 0.
    pub fn state(&self) -> [f32; ACTION_DIM] {
        let mut s = [0.0f32; ACTION_DIM];
        for arm in &self.arms {
            let v = pose_to_vec6(&self.to_camera_frame(&arm.world_from_tool()));
            for (k, i) in arm.side.pose_group().range().enumerate() {
                s[i] = v[k] as f32;
            }
            match &arm.effector {
                Effector::Gripper { opening } => s[arm.side.gripper_index()] = *opening as f32,
                Effector::Hand { closure, .. } => {
                    for (k, i) in arm.side.hand_group().range().enumerate() {
                        s[i] = closure[k] as f32;
                    }
                }
            }
        }
        s
    }

    /// Follow one action for one control tick: every arm tracks its commanded camera-frame
    /// pose (QP IK within joint position and velocity limits, or the rate-limited floating
    /// hand), and every effector moves toward its commanded opening or closure.
    pub fn apply_action(&mut self, action: &[f32; ACTION_DIM]) -> Result<(), RobotError> {
        let mask = self.embodiment.mask();
        for (i, (&v, &m)) in action.iter().zip(mask.iter()).enumerate() {
            if m && !v.is_finite() {
                let group = action_space::GROUPS
                    .iter()
                    .find(|g| g.range().contains(&i))
                    .map(|g| g.name)
                    .unwrap_or("?");
                return Err(RobotError::NonFiniteAction {
                    index: i,
                    group,
                    value: v,
                });
            }
        }
        let world_from_camera = self.head_camera.world_from_camera;
        let dt = self.ik.dt_s;
        let ik = self.ik.clone();
        for arm in &mut self.arms {
            let g = arm.side.pose_group().range();
            let v: [f64; 6] = std::array::from_fn(|k| action[g.start + k] as f64);
            let target = world_from_camera * vec6_to_pose(&v);
            match &mut arm.mount {
                Mount::Chain { chain, q, q_rest } => {
                    let next = ik_tick(chain, q, &target, q_rest, &ik).map_err(|source| {
                        RobotError::Ik {
                            side: arm.side.name(),
                            source,
                        }
                    })?;
                    *q = next;
                }
                Mount::Floating { world_from_tool } => {
                    *world_from_tool = rate_limited(world_from_tool, &target, dt);
                }
            }
            let step = EFFECTOR_RATE_PER_S * dt;
            match &mut arm.effector {
                Effector::Gripper { opening } => {
                    let cmd = (action[arm.side.gripper_index()] as f64).clamp(0.0, 1.0);
                    let mut next = *opening + (cmd - *opening).clamp(-step, step);
                    if let Some(min) = arm.blocked_opening {
                        if cmd < min {
                            next = next.max(min.min(*opening));
                        }
                    }
                    *opening = next;
                }
                Effector::Hand { closure, .. } => {
                    for (k, i) in arm.side.hand_group().range().enumerate() {
                        let cmd = (action[i] as f64).clamp(0.0, 1.0);
                        let mut next = closure[k] + (cmd - closure[k]).clamp(-step, step);
                        if let Some(min_open) = arm.blocked_opening {
                            // Fingers wrap the object: closure stops at 1 − blocked opening.
                            let max_closure = 1.0 - min_open;
                            if cmd > max_closure {
                                next = next.min(max_closure.max(closure[k]));
                            }
                        }
                        closure[k] = next;
                    }
                }
            }
        }
        Ok(())
    }

    /// The cameras of this tick: the head camera first, then wrist cameras if enabled.
    pub fn cameras(&self) -> Vec<Camera> {
        let mut out = vec![self.head_camera.clone()];
        if self.wrist_cameras {
            for arm in &self.arms {
                let tool = arm.world_from_tool();
                // Behind and above the fingers, looking along the approach axis.
                let eye = tool * Point3::new(0.0, -0.06, -0.10);
                let look = tool * Point3::new(0.0, 0.0, 0.05);
                let up_hint = tool.rotation * Vector3::x();
                let forward = (look - eye).normalize();
                let world_from_camera = pose_from_axes(eye, up_hint, forward);
                let size = self.image_size;
                let f = size as f64 / 2.0 / (80f64.to_radians() / 2.0).tan();
                out.push(Camera {
                    name: format!("{}_wrist", arm.side.name()),
                    width: size,
                    height: size,
                    fx: f,
                    fy: f,
                    cx: size as f64 / 2.0,
                    cy: size as f64 / 2.0,
                    world_from_camera,
                });
            }
        }
        out
    }

    /// The robot's own primitives (torso, head, links, grippers or hands).
    pub fn primitives(&self) -> Vec<Primitive> {
        let grey = Surface::Solid([0.55, 0.57, 0.6]);
        let dark = Surface::Solid([0.2, 0.22, 0.25]);
        let skin = Surface::Solid([0.87, 0.67, 0.55]);
        let mut out = Vec::new();
        if let Some(torso) = self.torso {
            out.push(Primitive {
                shape: Shape::Box {
                    half_extents: Vector3::new(0.1, 0.17, 0.3),
                },
                world_from_shape: torso * Isometry3::translation(-0.08, 0.0, 0.15),
                surface: Surface::Solid([0.85, 0.86, 0.88]),
            });
            out.push(Primitive {
                shape: Shape::Box {
                    half_extents: Vector3::new(0.08, 0.08, 0.09),
                },
                world_from_shape: torso * Isometry3::translation(-0.05, 0.0, 0.6),
                surface: Surface::Solid([0.9, 0.9, 0.92]),
            });
        }
        if let Some(p) = self.pedestal {
            let top = p.z;
            out.push(Primitive {
                shape: Shape::Cylinder {
                    radius: 0.06,
                    half_height: (top + 0.6) / 2.0,
                },
                world_from_shape: Isometry3::translation(p.x, p.y, (top - 0.6) / 2.0),
                surface: dark,
            });
        }
        for arm in &self.arms {
            if let Mount::Chain { chain, q, .. } = &arm.mount {
                let poses = chain.poses(q);
                let mut prev = chain.world_from_root.translation.vector;
                for pose in &poses.world_from_joint {
                    let p = pose.translation.vector;
                    if (p - prev).norm() > 1e-6 {
                        out.push(segment(prev, p, 0.035, grey));
                    }
                    prev = p;
                }
                out.push(Primitive {
                    shape: Shape::Sphere { radius: 0.045 },
                    world_from_shape: chain.world_from_root,
                    surface: dark,
                });
            }
            let tool = arm.world_from_tool();
            match &arm.effector {
                Effector::Gripper { opening } => {
                    out.push(Primitive {
                        shape: Shape::Box {
                            half_extents: Vector3::new(0.055, 0.025, 0.025),
                        },
                        world_from_shape: tool * Isometry3::translation(0.0, 0.0, -0.065),
                        surface: dark,
                    });
                    let half = (opening.clamp(0.0, 1.0) * GRIPPER_MAX_WIDTH_M / 2.0).max(0.006);
                    for sign in [-1.0, 1.0] {
                        out.push(Primitive {
                            shape: Shape::Box {
                                half_extents: Vector3::new(0.006, 0.012, 0.035),
                            },
                            world_from_shape: tool
                                * Isometry3::translation(sign * (half + 0.006), 0.0, -0.01),
                            surface: grey,
                        });
                    }
                }
                Effector::Hand {
                    closure,
                    skin: is_skin,
                } => {
                    let s = if *is_skin { skin } else { grey };
                    out.push(Primitive {
                        shape: Shape::Box {
                            half_extents: Vector3::new(0.045, 0.015, 0.05),
                        },
                        world_from_shape: tool * Isometry3::translation(0.0, 0.0, -0.06),
                        surface: s,
                    });
                    // Four fingers along x at the palm's end, bending toward +y with closure.
                    for (k, c) in closure[2..].iter().enumerate() {
                        let x = -0.033 + 0.022 * k as f64;
                        let bend = c.clamp(0.0, 1.0) * 1.4;
                        let base = tool * Isometry3::translation(x, 0.0, -0.01);
                        let tip = base
                            * Isometry3::rotation(Vector3::x() * -bend)
                            * Isometry3::translation(0.0, 0.0, 0.02);
                        out.push(Primitive {
                            shape: Shape::Box {
                                half_extents: Vector3::new(0.008, 0.008, 0.022),
                            },
                            world_from_shape: tip,
                            surface: s,
                        });
                    }
                    let thumb_bend = closure[1].clamp(0.0, 1.0) * 1.2;
                    let thumb_rot = closure[0].clamp(0.0, 1.0) * 0.8;
                    let thumb = tool
                        * Isometry3::translation(0.045, 0.01, -0.05)
                        * Isometry3::rotation(Vector3::z() * thumb_rot)
                        * Isometry3::rotation(Vector3::y() * -(0.6 + thumb_bend))
                        * Isometry3::translation(0.0, 0.0, 0.025);
                    out.push(Primitive {
                        shape: Shape::Box {
                            half_extents: Vector3::new(0.009, 0.009, 0.025),
                        },
                        world_from_shape: thumb,
                        surface: s,
                    });
                    if *is_skin {
                        // The forearm the hand hangs from.
                        let wrist = tool * Point3::new(0.0, 0.0, -0.11);
                        let elbow = tool * Point3::new(0.0, 0.0, -0.36);
                        out.push(segment(elbow.coords, wrist.coords, 0.03, s));
                    }
                }
            }
        }
        out
    }
}

/// A cylinder of `radius` from `a` to `b`.
pub fn segment(a: Vector3<f64>, b: Vector3<f64>, radius: f64, surface: Surface) -> Primitive {
    let d = b - a;
    let len = d.norm().max(1e-9);
    let rot = UnitQuaternion::rotation_between(&Vector3::z(), &d).unwrap_or_else(|| {
        UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI)
    });
    Primitive {
        shape: Shape::Cylinder {
            radius,
            half_height: len / 2.0,
        },
        world_from_shape: Isometry3::from_parts(Translation3::from((a + b) / 2.0), rot),
        surface,
    }
}

/// Move `current` toward `target` by at most the human hand's speed limits over `dt`.
fn rate_limited(current: &Isometry3<f64>, target: &Isometry3<f64>, dt: f64) -> Isometry3<f64> {
    let dp = target.translation.vector - current.translation.vector;
    let max_dp = HUMAN_HAND_MAX_SPEED_M_S * dt;
    let dp = if dp.norm() > max_dp {
        dp * (max_dp / dp.norm())
    } else {
        dp
    };
    let angle = current.rotation.angle_to(&target.rotation);
    let max_da = HUMAN_HAND_MAX_RATE_RAD_S * dt;
    let rot = if angle > max_da {
        current.rotation.slerp(&target.rotation, max_da / angle)
    } else {
        target.rotation
    };
    Isometry3::from_parts(Translation3::from(current.translation.vector + dp), rot)
}
