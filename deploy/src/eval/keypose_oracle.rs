//! The keypose oracle: what the training label `Example::keypose` would say at a state the
//! *policy* reached. A diagnostic of evaluation, never of the robot.
//!
//! The label of a demonstration frame is, per arm, where that arm's gripper next closes or
//! opens (`joyra_sampler::keyposes::next_keyposes`). In an Easy scene nothing moves until a hand
//! takes it, so the scripted expert's demonstration of the same seed holds every such pose of
//! the scene: its k-th gripper toggle per arm, then its last commanded pose
//! (`joyra_sampler::keyposes::episode_keyframes`, the label of the keyframes' read-out). Along a
//! policy's rollout the control loop counts how many times the policy has toggled each
//! gripper ([`GripperPhase`]: its commanded opening crossing [`KEYFRAME_CLOSED_BELOW`]) and
//! the oracle answers the demonstration's next pose for that count, as the offset from the
//! arm's current state in the label's units ([`KEYPOSE_SCALE_M`]). A policy that closes in the wrong place has toggled once and is told
//! the release pose: the oracle follows the policy's phase, not the demonstration's clock.
//!
//! With it the evaluation can (a) measure the policy's own next keypose (its keyframes' or its
//! pixel read-out's, `PolicyOutput::readout`) along its own rollouts, which the
//! demonstrations' held-out frames cannot show (docs/research/lessons.md: the read-out's drift), and (b) hand
//! the expert the exact label in place of its own, which bounds what any read-out of the next
//! keypose can give the closed loop.
//!
//! It must not change the world, and in `measure` mode must not change a single action.

use joyra_model::action_space::ACTION_DIM;

pub use crate::runtime::episode::GripperPhase;
use joyra_model::readouts::labels::{arm_realised, KEYPOSE_ARMS, KEYPOSE_SCALE_M};
use joyra_sampler::keyposes::gripper_toggles;

/// Values of the oracle's answer: xyz of the left arm, then of the right, as the label.
pub const ORACLE_DIM: usize = 6;

/// What the evaluation does with the oracle.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum OracleMode {
    /// No oracle (the default, and the only mode of the robot).
    #[default]
    Off,
    /// Compute it and measure the read-out against it; the policy runs as without.
    Measure,
    /// Give the expert the oracle's keypose in place of its read-out's (and measure).
    Use,
}

impl OracleMode {
    /// `off`, `measure` or `use`.
    pub fn parse(s: &str) -> Result<OracleMode, String> {
        match s.trim().to_ascii_lowercase().as_str() {
            "off" => Ok(OracleMode::Off),
            "measure" => Ok(OracleMode::Measure),
            "use" => Ok(OracleMode::Use),
            other => Err(format!("`{other}`: expected off, measure or use")),
        }
    }

    /// The name [`OracleMode::parse`] reads.
    pub fn name(self) -> &'static str {
        match self {
            OracleMode::Off => "off",
            OracleMode::Measure => "measure",
            OracleMode::Use => "use",
        }
    }
}

/// One arm's poses in a demonstration.
#[derive(Debug, Clone, PartialEq)]
struct ArmPoses {
    /// Action indices of the pose's xyz.
    xyz: std::ops::Range<usize>,
    /// The commanded xyz at each gripper toggle, in order.
    toggles: Vec<[f32; 3]>,
    /// The last commanded xyz (the label once the toggles run out).
    last: [f32; 3],
}

/// The keypose oracle of one scene; see the module doc.
#[derive(Debug, Clone, PartialEq)]
pub struct KeyposeOracle {
    /// One entry per arm whose pose and gripper the embodiment realises, left then right
    /// (`None` for an arm without: its label is 0, as in training).
    arms: [Option<ArmPoses>; 2],
}

impl KeyposeOracle {
    /// The oracle of a demonstration whose commanded actions are `actions` (one per tick), for
    /// an embodiment realising `realised`, starting from the state `start` (the gripper
    /// openings the policy starts from). `None` when the demonstration is empty.
    pub fn from_demonstration(
        actions: &[[f32; ACTION_DIM]],
        realised: &[bool; ACTION_DIM],
        start: &[f32; ACTION_DIM],
    ) -> Option<KeyposeOracle> {
        let last_action = actions.last()?;
        let mut arms: [Option<ArmPoses>; 2] = [None, None];
        for (arm, (xyz, grip)) in KEYPOSE_ARMS.iter().enumerate() {
            if !arm_realised(&realised[..], arm) {
                continue;
            }
            let pose =
                |a: &[f32; ACTION_DIM]| -> [f32; 3] { std::array::from_fn(|j| a[xyz.start + j]) };
            let toggles = gripper_toggles(actions.iter().map(|a| a[*grip]), start[*grip])
                .into_iter()
                .map(|t| pose(&actions[t]))
                .collect();
            arms[arm] = Some(ArmPoses {
                xyz: xyz.clone(),
                toggles,
                last: pose(last_action),
            });
        }
        Some(KeyposeOracle { arms })
    }

    /// The label at `state` (physical units) in `phase`: each arm's next keypose, as the
    /// offset from the state in units of [`KEYPOSE_SCALE_M`]; 0 for an arm the embodiment
    /// does not realise.
    pub fn label(&self, state: &[f32; ACTION_DIM], phase: &GripperPhase) -> [f32; ORACLE_DIM] {
        let mut out = [0.0f32; ORACLE_DIM];
        for (arm, poses) in self.arms.iter().enumerate() {
            let Some(p) = poses else { continue };
            let target = p.toggles.get(phase.toggles[arm]).unwrap_or(&p.last);
            for (j, d) in p.xyz.clone().enumerate() {
                out[arm * 3 + j] = (target[j] - state[d]) / KEYPOSE_SCALE_M;
            }
        }
        out
    }

    /// 1 for each coordinate of an arm the oracle labels, else 0 (the label's mask).
    pub fn mask(&self) -> [f32; ORACLE_DIM] {
        let mut m = [0.0f32; ORACLE_DIM];
        for (arm, poses) in self.arms.iter().enumerate() {
            if poses.is_some() {
                m[arm * 3..arm * 3 + 3].fill(1.0);
            }
        }
        m
    }
}

/// The read-out's squared error against the oracle, summed over the labelled coordinates of
/// every re-plan of an episode.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ReadoutError {
    /// Σ (read-out − oracle)², in the label's units squared.
    pub sum_sq: f64,
    /// Coordinates summed.
    pub values: usize,
}

impl ReadoutError {
    /// Adds one re-plan's read-out `pred` against the oracle's `label` under `mask`.
    pub fn add(&mut self, pred: &[f32], label: &[f32; ORACLE_DIM], mask: &[f32; ORACLE_DIM]) {
        for ((p, l), m) in pred.iter().zip(label).zip(mask) {
            if *m > 0.0 {
                self.sum_sq += f64::from(p - l).powi(2);
                self.values += 1;
            }
        }
    }

    /// RMS per coordinate, cm; `None` before anything was added.
    pub fn rms_cm(&self) -> Option<f64> {
        (self.values > 0)
            .then(|| (self.sum_sq / self.values as f64).sqrt() * f64::from(KEYPOSE_SCALE_M) * 100.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use joyra_model::action_space::Embodiment;

    fn act(right: [f32; 3], grip: f32) -> [f32; ACTION_DIM] {
        let mut a = [0.0f32; ACTION_DIM];
        a[6..9].copy_from_slice(&right);
        a[KEYPOSE_ARMS[1].1] = grip;
        a[KEYPOSE_ARMS[0].1] = 1.0;
        a
    }

    #[test]
    fn the_oracle_follows_the_policys_toggles_not_the_demonstrations_clock() {
        // The demonstration: approach, close at (0.4, 0, 0.1), carry, open at (0.5, -0.3, 0.1).
        let demo = [
            act([0.3, 0.0, 0.3], 1.0),
            act([0.4, 0.0, 0.1], 0.0),
            act([0.45, -0.2, 0.2], 0.0),
            act([0.5, -0.3, 0.1], 1.0),
            act([0.4, -0.1, 0.3], 1.0),
        ];
        let start = act([0.3, 0.1, 0.3], 1.0);
        let mask = Embodiment::G1Gripper.mask();
        let o = KeyposeOracle::from_demonstration(&demo, &mask, &start).expect("oracle");
        let mut phase = GripperPhase::new(&start);
        assert_eq!(o.mask(), [1.0; ORACLE_DIM]);
        let state = act([0.35, 0.0, 0.2], 1.0);
        let l = o.label(&state, &phase);
        // Before any toggle: the grasp pose, as an offset in units of 10 cm.
        let want = [(0.4 - 0.35) / 0.1, 0.0, (0.1 - 0.2) / 0.1];
        for j in 0..3 {
            assert!((l[3 + j] - want[j]).abs() < 1e-5, "{l:?}");
        }
        // The left arm never toggles: its last pose (0) relative to its state (0).
        assert_eq!(&l[..3], &[0.0; 3]);
        // Still open: no change. Closing (anywhere): the release pose is next.
        phase.observe(&act([0.35, 0.0, 0.2], 0.9));
        assert!((o.label(&state, &phase)[3] - want[0]).abs() < 1e-5);
        phase.observe(&act([0.35, 0.0, 0.2], 0.2));
        assert_eq!(phase.toggles, [0, 1]);
        let l = o.label(&state, &phase);
        assert!((l[4] - (-0.3 / 0.1)).abs() < 1e-5, "{l:?}");
        // Opened again, then again closed: past the toggles, the demonstration's last pose.
        phase.observe(&act([0.35, 0.0, 0.2], 0.8));
        phase.observe(&act([0.35, 0.0, 0.2], 0.1));
        let l = o.label(&state, &phase);
        assert!((l[5] - (0.3 - 0.2) / 0.1).abs() < 1e-5, "{l:?}");
    }

    #[test]
    fn an_arm_without_a_gripper_is_unlabelled_and_the_error_counts_only_labels() {
        let demo = [act([0.3, 0.0, 0.3], 1.0)];
        let mut realised = Embodiment::G1Gripper.mask();
        realised[KEYPOSE_ARMS[0].1] = false;
        let start = act([0.3, 0.0, 0.3], 1.0);
        let o = KeyposeOracle::from_demonstration(&demo, &realised, &start).expect("oracle");
        assert_eq!(o.mask(), [0.0, 0.0, 0.0, 1.0, 1.0, 1.0]);
        assert!(KeyposeOracle::from_demonstration(&[], &realised, &start).is_none());
        let mut e = ReadoutError::default();
        assert_eq!(e.rms_cm(), None);
        e.add(
            &[9.0, 9.0, 9.0, 0.1, 0.0, -0.1],
            &[0.0; ORACLE_DIM],
            &o.mask(),
        );
        // Only the right arm: RMS of (0.1, 0, 0.1) units of 10 cm = 0.816 cm.
        let rms = e.rms_cm().expect("rms");
        assert!((rms - (0.02f64 / 3.0).sqrt() * 10.0).abs() < 1e-4, "{rms}");
        assert_eq!(OracleMode::parse("USE"), Ok(OracleMode::Use));
        assert!(OracleMode::parse("sometimes").is_err());
    }
}
