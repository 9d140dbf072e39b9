//! The unified action space (paper §Unified Action Space): one fixed-length vector that covers
//! every actuator group of every embodiment. State uses the same layout.
//!
//! Layout (indices into a vector of [`ACTION_DIM`]):
//!
//! | group            | range   | meaning                                                        |
//! |------------------|---------|----------------------------------------------------------------|
//! | `left_arm_pose`  | 0..6    | left end-effector pose in the camera frame: xyz (m) + axis-angle (rad) |
//! | `right_arm_pose` | 6..12   | right end-effector pose in the camera frame                    |
//! | `left_gripper`   | 12      | left gripper opening, 0 = closed, 1 = open                     |
//! | `right_gripper`  | 13      | right gripper opening                                          |
//! | `left_hand`      | 14..20  | left dexterous hand joints (thumb rot, thumb, index, middle, ring, pinky), 0..1 closure |
//! | `right_hand`     | 20..26  | right dexterous hand joints                                    |
//! | `reserved`       | 26..32  | room for more groups (waist, head, base); no embodiment realises it yet |

/// Total length of the unified action (and state) vector.
pub const ACTION_DIM: usize = 32;

mod declared;
pub use declared::{slot_index, slot_name, Declared};

/// A named, contiguous group of dimensions of the unified vector.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Group {
    /// Stable name, used in specs and reports.
    pub name: &'static str,
    /// First index.
    pub start: usize,
    /// Number of dimensions.
    pub len: usize,
}

impl Group {
    /// Whether this is an end-effector pose group (6 values, name ending in `_pose`), the
    /// kind [`write_arm_pose`] and [`read_arm_pose`] accept.
    pub fn is_pose(&self) -> bool {
        self.len == 6 && self.name.ends_with("_pose")
    }

    /// The index range of this group.
    pub fn range(&self) -> std::ops::Range<usize> {
        self.start..self.start + self.len
    }
}

/// Left end-effector pose in the camera frame: xyz (m) then axis-angle (rad).
pub const LEFT_ARM_POSE: Group = Group {
    name: "left_arm_pose",
    start: 0,
    len: 6,
};
/// Right end-effector pose in the camera frame: xyz (m) then axis-angle (rad).
pub const RIGHT_ARM_POSE: Group = Group {
    name: "right_arm_pose",
    start: 6,
    len: 6,
};
/// Left gripper opening, 0 = closed, 1 = open.
pub const LEFT_GRIPPER: Group = Group {
    name: "left_gripper",
    start: 12,
    len: 1,
};
/// Right gripper opening, 0 = closed, 1 = open.
pub const RIGHT_GRIPPER: Group = Group {
    name: "right_gripper",
    start: 13,
    len: 1,
};
/// Left dexterous hand joints, 0..1 closure.
pub const LEFT_HAND: Group = Group {
    name: "left_hand",
    start: 14,
    len: 6,
};
/// Right dexterous hand joints, 0..1 closure.
pub const RIGHT_HAND: Group = Group {
    name: "right_hand",
    start: 20,
    len: 6,
};
/// Room for more groups (waist, head, base); no embodiment realises it yet.
pub const RESERVED: Group = Group {
    name: "reserved",
    start: 26,
    len: 6,
};

/// Every group, in layout order; together they tile `0..ACTION_DIM`.
pub const GROUPS: [Group; 7] = [
    LEFT_ARM_POSE,
    RIGHT_ARM_POSE,
    LEFT_GRIPPER,
    RIGHT_GRIPPER,
    LEFT_HAND,
    RIGHT_HAND,
    RESERVED,
];

/// The embodiments joyra knows: four built in, and any number declared in data
/// ([`Embodiment::declare`]: a name and the unified dimensions it realises). Each realises a
/// subset of the dimensions; the rest are masked out of every loss and gradient.
///
/// Serialised as a string: a built-in's name (`g1_gripper`), or a declared one's name and
/// realised dimensions (`toy_arm[6-8,13]`), so statistics and policy exports keyed by it carry
/// the whole declaration.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Embodiment {
    /// AgiBot G1-like dual-arm humanoid with parallel grippers.
    G1Gripper,
    /// The same humanoid with dexterous hands instead of grippers.
    G1Dexterous,
    /// A single-arm gripper robot (realises the right arm and right gripper).
    SingleArmGripper,
    /// A human hand seen egocentrically (right wrist pose + right hand joints).
    HumanHand,
    /// An embodiment declared in data, not in code.
    Declared(Declared),
}

impl Embodiment {
    /// The built-in embodiments, in a stable order.
    pub const ALL: [Embodiment; 4] = [
        Embodiment::G1Gripper,
        Embodiment::G1Dexterous,
        Embodiment::SingleArmGripper,
        Embodiment::HumanHand,
    ];

    /// Stable snake_case name (a declared embodiment's declared name).
    pub fn name(self) -> &'static str {
        match self {
            Embodiment::G1Gripper => "g1_gripper",
            Embodiment::G1Dexterous => "g1_dexterous",
            Embodiment::SingleArmGripper => "single_arm_gripper",
            Embodiment::HumanHand => "human_hand",
            Embodiment::Declared(d) => d.name(),
        }
    }

    /// Parse a built-in's name or a declared embodiment's key (`toy_arm[6-8,13]`, see
    /// [`Embodiment::key`]).
    pub fn from_name(name: &str) -> Option<Embodiment> {
        Embodiment::ALL
            .into_iter()
            .find(|e| e.name() == name)
            .or_else(|| Declared::parse(name).ok().map(Embodiment::Declared))
    }

    /// The string this embodiment is serialised as: the name of a built-in, the name and
    /// realised dimensions of a declared one (`toy_arm[6-8,13]`).
    pub fn key(self) -> String {
        match self {
            Embodiment::Declared(d) => d.key(),
            e => e.name().to_string(),
        }
    }

    /// Declare an embodiment in data: `name` (lowercase letters, digits, `_`; not a
    /// built-in's) realising the unified dimensions `dims` (each below [`ACTION_DIM`]).
    pub fn declare(name: &str, dims: &[usize]) -> Result<Embodiment, ActionSpaceError> {
        Declared::new(name, dims).map(Embodiment::Declared)
    }

    /// The built-in groups this embodiment realises (a declared embodiment: none, it may
    /// realise parts of groups; [`Embodiment::mask`] is its layout).
    pub fn groups(self) -> &'static [Group] {
        match self {
            Embodiment::G1Gripper => &[LEFT_ARM_POSE, RIGHT_ARM_POSE, LEFT_GRIPPER, RIGHT_GRIPPER],
            Embodiment::G1Dexterous => &[LEFT_ARM_POSE, RIGHT_ARM_POSE, LEFT_HAND, RIGHT_HAND],
            Embodiment::SingleArmGripper => &[RIGHT_ARM_POSE, RIGHT_GRIPPER],
            Embodiment::HumanHand => &[RIGHT_ARM_POSE, RIGHT_HAND],
            Embodiment::Declared(_) => &[],
        }
    }

    /// The realised-dimension mask: `true` where this embodiment has an actuator.
    pub fn mask(self) -> [bool; ACTION_DIM] {
        if let Embodiment::Declared(d) = self {
            return d.mask();
        }
        let mut m = [false; ACTION_DIM];
        for g in self.groups() {
            for i in g.range() {
                m[i] = true;
            }
        }
        m
    }
}

/// Which arm of a two-armed embodiment (a single-arm robot and the human hand use `Right`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Arm {
    /// The left arm (groups `left_arm_pose`, `left_gripper`, `left_hand`).
    Left,
    /// The right arm (groups `right_arm_pose`, `right_gripper`, `right_hand`).
    Right,
}

impl Arm {
    /// The 6-d end-effector pose group of this arm.
    pub fn pose_group(self) -> Group {
        match self {
            Arm::Left => LEFT_ARM_POSE,
            Arm::Right => RIGHT_ARM_POSE,
        }
    }

    /// The 1-d gripper group of this arm.
    pub fn gripper_group(self) -> Group {
        match self {
            Arm::Left => LEFT_GRIPPER,
            Arm::Right => RIGHT_GRIPPER,
        }
    }

    /// The dexterous-hand joint group of this arm.
    pub fn hand_group(self) -> Group {
        match self {
            Arm::Left => LEFT_HAND,
            Arm::Right => RIGHT_HAND,
        }
    }
}

impl Embodiment {
    /// The realised-dimension mask as f32 weights (1.0 realised, 0.0 not), the form the
    /// flow-matching loss multiplies by.
    pub fn mask_f32(self) -> [f32; ACTION_DIM] {
        let mut m = [0.0; ACTION_DIM];
        for (w, realised) in m.iter_mut().zip(self.mask()) {
            if realised {
                *w = 1.0;
            }
        }
        m
    }
}

/// Errors of the unified-action-space helpers; each names the group or vector at fault.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum ActionSpaceError {
    /// A unified vector does not have [`ACTION_DIM`] entries.
    #[error("unified vector has {got} entries, expected {ACTION_DIM}")]
    VectorLength {
        /// Entries found.
        got: usize,
    },
    /// Values written into a group do not match its length.
    #[error("group `{group}` takes {expected} values, got {got}")]
    GroupLength {
        /// The group's name.
        group: &'static str,
        /// The group's length.
        expected: usize,
        /// Values given.
        got: usize,
    },
    /// A pose was read from or written to a group that is not a pose group ([`Group::is_pose`]).
    #[error("group `{group}` is not a 6-d pose group (length {len})")]
    NotAPoseGroup {
        /// The group's name.
        group: &'static str,
        /// Its length.
        len: usize,
    },
    /// A declared embodiment is malformed (name, dimensions, key).
    #[error("declared embodiment {what}")]
    Declaration {
        /// What is wrong.
        what: String,
    },
    /// A value is NaN or infinite.
    #[error("non-finite value in group `{group}` at offset {offset}")]
    NonFinite {
        /// The group's name.
        group: &'static str,
        /// Offset inside the group.
        offset: usize,
    },
}

/// The camera-frame 6-vector (translation in metres, then axis-angle in radians) of an
/// end-effector whose pose in the robot base frame is `base_from_ee`, seen by a camera at
/// `base_from_camera`: the vector of `camera_from_ee = base_from_camera⁻¹ · base_from_ee`.
///
/// The axis-angle part comes from nalgebra's `scaled_axis`, so its angle lies in `[0, π]`:
/// a rotation that crosses π flips to the opposite axis (a jump of 2π in the vector). Along
/// a trajectory, pass each step through [`continuous_axis_angle`] to keep the signal smooth.
pub fn camera_vec_from_pose(
    base_from_camera: &nalgebra::Isometry3<f64>,
    base_from_ee: &nalgebra::Isometry3<f64>,
) -> [f64; 6] {
    let camera_from_ee = base_from_camera.inverse() * base_from_ee;
    let t = camera_from_ee.translation.vector;
    let r = camera_from_ee.rotation.scaled_axis();
    [t.x, t.y, t.z, r.x, r.y, r.z]
}

/// The base-frame end-effector pose of a camera-frame 6-vector (inverse of
/// [`camera_vec_from_pose`]). Any axis-angle magnitude is accepted (angles above π, as
/// [`continuous_axis_angle`] may produce, describe the same rotation as their wrapped form).
pub fn pose_from_camera_vec(
    base_from_camera: &nalgebra::Isometry3<f64>,
    v: &[f64; 6],
) -> nalgebra::Isometry3<f64> {
    let camera_from_ee = nalgebra::Isometry3::new(
        nalgebra::Vector3::new(v[0], v[1], v[2]),
        nalgebra::Vector3::new(v[3], v[4], v[5]),
    );
    base_from_camera * camera_from_ee
}

/// Of the axis-angle vectors that describe the same rotation as `r` (`(θ + 2πk)·r̂`,
/// k ∈ {−1, 0, 1}), the one nearest to `previous`. Feeding each step of a trajectory with
/// the previous step's output removes the 2π jumps where the rotation angle crosses π. The
/// identity (`|r| ≈ 0`) has no axis and is returned as it is.
pub fn continuous_axis_angle(previous: [f64; 3], r: [f64; 3]) -> [f64; 3] {
    let rv = nalgebra::Vector3::from(r);
    let theta = rv.norm();
    if theta < 1e-12 {
        return r;
    }
    let axis = rv / theta;
    let prev = nalgebra::Vector3::from(previous);
    let mut best = rv;
    let mut best_dist = (rv - prev).norm();
    for k in [-1.0, 1.0] {
        let cand = axis * (theta + k * std::f64::consts::TAU);
        let dist = (cand - prev).norm();
        if dist < best_dist {
            best = cand;
            best_dist = dist;
        }
    }
    [best.x, best.y, best.z]
}

fn check_vector_len(len: usize) -> Result<(), ActionSpaceError> {
    if len == ACTION_DIM {
        Ok(())
    } else {
        Err(ActionSpaceError::VectorLength { got: len })
    }
}

/// The values of `group` in a unified vector.
pub fn read_group(vector: &[f32], group: Group) -> Result<&[f32], ActionSpaceError> {
    check_vector_len(vector.len())?;
    Ok(&vector[group.range()])
}

/// Write `values` into `group` of a unified vector, leaving the other groups untouched.
pub fn write_group(
    vector: &mut [f32],
    group: Group,
    values: &[f32],
) -> Result<(), ActionSpaceError> {
    check_vector_len(vector.len())?;
    if values.len() != group.len {
        return Err(ActionSpaceError::GroupLength {
            group: group.name,
            expected: group.len,
            got: values.len(),
        });
    }
    if let Some(offset) = values.iter().position(|v| !v.is_finite()) {
        return Err(ActionSpaceError::NonFinite {
            group: group.name,
            offset,
        });
    }
    vector[group.range()].copy_from_slice(values);
    Ok(())
}

/// Write the camera-frame 6-vector of a base-frame end-effector pose into pose group
/// `group` (see [`camera_vec_from_pose`]). Pass `previous` (the same group's values at the
/// previous step) to keep the axis-angle continuous across π (see [`continuous_axis_angle`]).
pub fn write_arm_pose(
    vector: &mut [f32],
    group: Group,
    base_from_camera: &nalgebra::Isometry3<f64>,
    base_from_ee: &nalgebra::Isometry3<f64>,
    previous: Option<&[f32]>,
) -> Result<(), ActionSpaceError> {
    if !group.is_pose() {
        return Err(ActionSpaceError::NotAPoseGroup {
            group: group.name,
            len: group.len,
        });
    }
    let mut v = camera_vec_from_pose(base_from_camera, base_from_ee);
    if let Some(prev) = previous {
        if prev.len() != 6 {
            return Err(ActionSpaceError::GroupLength {
                group: group.name,
                expected: 6,
                got: prev.len(),
            });
        }
        let p = [f64::from(prev[3]), f64::from(prev[4]), f64::from(prev[5])];
        let r = continuous_axis_angle(p, [v[3], v[4], v[5]]);
        v[3..6].copy_from_slice(&r);
    }
    let values: [f32; 6] = v.map(|x| x as f32);
    write_group(vector, group, &values)
}

/// Read pose group `group` of a unified vector back as a base-frame end-effector pose.
pub fn read_arm_pose(
    vector: &[f32],
    group: Group,
    base_from_camera: &nalgebra::Isometry3<f64>,
) -> Result<nalgebra::Isometry3<f64>, ActionSpaceError> {
    if !group.is_pose() {
        return Err(ActionSpaceError::NotAPoseGroup {
            group: group.name,
            len: group.len,
        });
    }
    let values = read_group(vector, group)?;
    if let Some(offset) = values.iter().position(|v| !v.is_finite()) {
        return Err(ActionSpaceError::NonFinite {
            group: group.name,
            offset,
        });
    }
    let mut v = [0.0f64; 6];
    for (dst, src) in v.iter_mut().zip(values) {
        *dst = f64::from(*src);
    }
    Ok(pose_from_camera_vec(base_from_camera, &v))
}
