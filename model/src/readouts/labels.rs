//! The labels of the keyframe/waypoint read-outs, in one place: the layout of their tensors
//! (`Example::keyframes`, what `readouts::pixel_ridge` reads), the unified-vector indices they
//! speak of, and typed views ([`Keyframes`], [`Waypoints`], [`KeyframeReadout`]) so that
//! nothing past the model's edge reads a packed vector by offsets or tells a read-out's kind by
//! its length. The sampler builds the tensors from demonstrations (`joyra_sampler::keyposes`,
//! `joyra_sampler::waypoints`); the runtime reads the views.

use std::ops::Range;

use crate::batch::{KEYFRAMES, KEYFRAME_DIM, KEYPOSE_UNIT_M, WAYPOINTS, WAYPOINT_DIM};
use crate::error::ModelError;

/// The unit of a keypose label's offsets, metres (10 cm, so a reach across the workspace is a
/// few units).
pub const KEYPOSE_SCALE_M: f32 = KEYPOSE_UNIT_M;

/// Each arm's (xyz of the pose, gripper) indices in the unified vector, left then right.
pub const KEYPOSE_ARMS: [(Range<usize>, usize); 2] = [(0..3, 12), (6..9, 13)];

/// Where each arm's rotation sits in the unified vector (axis-angle), left then right.
pub const KEY_ROTATION_DIMS: [Range<usize>; 2] = [3..6, 9..12];

/// A gripper opening below this is closed (the sim's `GRIPPER_CLOSED_BELOW`); a keyframe is
/// where an arm's commanded opening crosses it.
pub const KEYFRAME_CLOSED_BELOW: f32 = 0.5;

/// Ticks per unit of a waypoint's hold ticks (a read-out's value near 1).
pub const HOLD_TICKS_UNIT: f32 = 100.0;

/// A waypoint within this of the one before (metres) only turns the hand.
pub const TURN_ONLY_M: f32 = 0.01;

/// Offsets in the waypoints' tensor: positions `[arm][k][xyz]` from 0, then rotations
/// `[arm][k][axis]`, closedness `[arm][k]`, hold ticks `[arm][k]`, hold sync `[arm][k]`.
pub const ROTATIONS_AT: usize = 2 * WAYPOINTS * 3;
/// See [`ROTATIONS_AT`].
pub const CLOSED_AT: usize = 2 * WAYPOINTS * 6;
/// See [`ROTATIONS_AT`].
pub const HOLD_TICKS_AT: usize = 2 * WAYPOINTS * 7;
/// See [`ROTATIONS_AT`].
pub const HOLD_SYNC_AT: usize = 2 * WAYPOINTS * 8;

/// Whether an embodiment realising `realised` (per unified dimension) has arm `arm`'s pose and
/// gripper ([`KEYPOSE_ARMS`]).
pub fn arm_realised(realised: &[bool], arm: usize) -> bool {
    let (xyz, grip) = &KEYPOSE_ARMS[arm];
    let has = |d: usize| realised.get(d).copied().unwrap_or(false);
    has(*grip) && xyz.clone().all(has)
}

/// Whether waypoint `k` of `positions` (each waypoint's xyz, any common origin) only turns the
/// hand: within [`TURN_ONLY_M`] (in the positions' unit, `unit` metres) of waypoint `k − 1`,
/// or of `start` for `k = 0`.
pub fn turn_only(positions: &[[f32; 3]], k: usize, start: [f32; 3], unit: f32) -> bool {
    let Some(here) = positions.get(k) else {
        return false;
    };
    let before = if k == 0 { start } else { positions[k - 1] };
    let d: f32 = (0..3)
        .map(|j| (here[j] - before[j]).powi(2))
        .sum::<f32>()
        .sqrt();
    d * unit < TURN_ONLY_M
}

fn length(what: &'static str, want: usize, got: usize) -> Result<(), ModelError> {
    if want == got {
        Ok(())
    } else {
        Err(ModelError::BufferLen {
            what,
            expected: want,
            got,
        })
    }
}

/// Every pose each arm grasps or releases at, as offsets from the episode's first state
/// (units of [`KEYPOSE_SCALE_M`]), with their rotations (radians) where the read-out has them.
#[derive(Debug, Clone, PartialEq)]
pub struct Keyframes {
    values: Vec<f32>,
    rotations: bool,
}

impl Keyframes {
    /// From the tensor (`KEYFRAME_DIM` values, then as many rotations with `rotations`).
    pub fn from_tensor(values: Vec<f32>, rotations: bool) -> Result<Keyframes, ModelError> {
        let n = if rotations { 2 } else { 1 } * KEYFRAME_DIM;
        length("keyframes", n, values.len())?;
        Ok(Keyframes { values, rotations })
    }

    /// Arm `arm`'s keyframe `k`'s position (clamped to the last slot).
    pub fn position(&self, arm: usize, k: usize) -> [f32; 3] {
        let at = (arm * KEYFRAMES + k.min(KEYFRAMES - 1)) * 3;
        std::array::from_fn(|j| self.values[at + j])
    }

    /// Its rotation, where the read-out has them.
    pub fn rotation(&self, arm: usize, k: usize) -> Option<[f32; 3]> {
        let at = KEYFRAME_DIM + (arm * KEYFRAMES + k.min(KEYFRAMES - 1)) * 3;
        self.rotations
            .then(|| std::array::from_fn(|j| self.values[at + j]))
    }

    /// Whether it has rotations.
    pub fn has_rotations(&self) -> bool {
        self.rotations
    }

    /// The tensor.
    pub fn as_tensor(&self) -> &[f32] {
        &self.values
    }
}

/// Every waypoint of each arm (`joyra_sampler::waypoints`): position (offset from the first
/// state, units of [`KEYPOSE_SCALE_M`]), rotation (radians), gripper closed or not, and hold.
#[derive(Debug, Clone, PartialEq)]
pub struct Waypoints {
    values: Vec<f32>,
}

impl Waypoints {
    /// From the tensor (`WAYPOINT_DIM` values, the layout of [`ROTATIONS_AT`]).
    pub fn from_tensor(values: Vec<f32>) -> Result<Waypoints, ModelError> {
        length("waypoints", WAYPOINT_DIM, values.len())?;
        Ok(Waypoints { values })
    }

    fn slot(arm: usize, k: usize) -> usize {
        arm * WAYPOINTS + k
    }

    /// Arm `arm`'s waypoint `k`'s position.
    pub fn position(&self, arm: usize, k: usize) -> [f32; 3] {
        let at = Self::slot(arm, k) * 3;
        std::array::from_fn(|j| self.values[at + j])
    }

    /// Every waypoint position of arm `arm`, in order.
    pub fn positions(&self, arm: usize) -> Vec<[f32; 3]> {
        (0..WAYPOINTS).map(|k| self.position(arm, k)).collect()
    }

    /// Its rotation (axis-angle offset from the first state's).
    pub fn rotation(&self, arm: usize, k: usize) -> [f32; 3] {
        let at = ROTATIONS_AT + Self::slot(arm, k) * 3;
        std::array::from_fn(|j| self.values[at + j])
    }

    /// Whether the gripper is closed there.
    pub fn closed(&self, arm: usize, k: usize) -> bool {
        self.values[CLOSED_AT + Self::slot(arm, k)] > 0.5
    }

    /// Its hold's two values: ticks (units of [`HOLD_TICKS_UNIT`]; negative: before a toggle)
    /// and the other arm's count of waypoints it waits for (0: none).
    pub fn hold(&self, arm: usize, k: usize) -> (f32, f32) {
        let s = Self::slot(arm, k);
        (
            self.values[HOLD_TICKS_AT + s],
            self.values[HOLD_SYNC_AT + s],
        )
    }

    /// The tensor.
    pub fn as_tensor(&self) -> &[f32] {
        &self.values
    }
}

/// What the keyframes' read-out of a first frame gives, by what it was fitted to.
#[derive(Debug, Clone, PartialEq)]
pub enum KeyframeReadout {
    /// Grasp and release poses (with rotations or not).
    Keyframes(Keyframes),
    /// Every waypoint.
    Waypoints(Waypoints),
}

impl KeyframeReadout {
    /// The tensor.
    pub fn as_tensor(&self) -> &[f32] {
        match self {
            KeyframeReadout::Keyframes(k) => k.as_tensor(),
            KeyframeReadout::Waypoints(w) => w.as_tensor(),
        }
    }
}
