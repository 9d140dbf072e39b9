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
    /// The index range of this group.
    pub fn range(&self) -> std::ops::Range<usize> {
        self.start..self.start + self.len
    }
}

pub const LEFT_ARM_POSE: Group = Group { name: "left_arm_pose", start: 0, len: 6 };
pub const RIGHT_ARM_POSE: Group = Group { name: "right_arm_pose", start: 6, len: 6 };
pub const LEFT_GRIPPER: Group = Group { name: "left_gripper", start: 12, len: 1 };
pub const RIGHT_GRIPPER: Group = Group { name: "right_gripper", start: 13, len: 1 };
pub const LEFT_HAND: Group = Group { name: "left_hand", start: 14, len: 6 };
pub const RIGHT_HAND: Group = Group { name: "right_hand", start: 20, len: 6 };
pub const RESERVED: Group = Group { name: "reserved", start: 26, len: 6 };

/// Every group, in layout order; together they tile `0..ACTION_DIM`.
pub const GROUPS: [Group; 7] =
    [LEFT_ARM_POSE, RIGHT_ARM_POSE, LEFT_GRIPPER, RIGHT_GRIPPER, LEFT_HAND, RIGHT_HAND, RESERVED];

/// The embodiments joyra knows. Each realises a subset of the groups; the rest are masked out
/// of every loss and gradient.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Embodiment {
    /// AgiBot G1-like dual-arm humanoid with parallel grippers.
    G1Gripper,
    /// The same humanoid with dexterous hands instead of grippers.
    G1Dexterous,
    /// A single-arm gripper robot (realises the right arm and right gripper).
    SingleArmGripper,
    /// A human hand seen egocentrically (right wrist pose + right hand joints).
    HumanHand,
}

impl Embodiment {
    /// All embodiments, in a stable order.
    pub const ALL: [Embodiment; 4] =
        [Embodiment::G1Gripper, Embodiment::G1Dexterous, Embodiment::SingleArmGripper, Embodiment::HumanHand];

    /// Stable snake_case name.
    pub fn name(self) -> &'static str {
        match self {
            Embodiment::G1Gripper => "g1_gripper",
            Embodiment::G1Dexterous => "g1_dexterous",
            Embodiment::SingleArmGripper => "single_arm_gripper",
            Embodiment::HumanHand => "human_hand",
        }
    }

    /// Parse a stable name.
    pub fn from_name(name: &str) -> Option<Embodiment> {
        Embodiment::ALL.into_iter().find(|e| e.name() == name)
    }

    /// The groups this embodiment realises.
    pub fn groups(self) -> &'static [Group] {
        match self {
            Embodiment::G1Gripper => &[LEFT_ARM_POSE, RIGHT_ARM_POSE, LEFT_GRIPPER, RIGHT_GRIPPER],
            Embodiment::G1Dexterous => &[LEFT_ARM_POSE, RIGHT_ARM_POSE, LEFT_HAND, RIGHT_HAND],
            Embodiment::SingleArmGripper => &[RIGHT_ARM_POSE, RIGHT_GRIPPER],
            Embodiment::HumanHand => &[RIGHT_ARM_POSE, RIGHT_HAND],
        }
    }

    /// The realised-dimension mask: `true` where this embodiment has an actuator.
    pub fn mask(self) -> [bool; ACTION_DIM] {
        let mut m = [false; ACTION_DIM];
        for g in self.groups() {
            for i in g.range() {
                m[i] = true;
            }
        }
        m
    }
}
