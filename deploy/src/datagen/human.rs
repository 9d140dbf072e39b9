//! The human egocentric source: the floating, skin-coloured human hand (the `human_hand`
//! embodiment: wrist pose + six finger closures) seen from a head-height egocentric camera,
//! doing the same tasks with per-frame subtask labels, retargeted to the G1 layout. The
//! hand is one right hand, so the two-arm tasks (Food Scraps, Remedy) have no human episodes.
//!
//! **Retargeting** (paper §Unified Action Space): both sides meet in the camera frame.
//!
//! - wrist pose → right arm end-effector pose: the hand's tool frame is its grasp centre, the
//!   point the G1 gripper's tool frame also names, so the camera-frame pose is copied as it is
//!   into `right_arm_pose` (6..12);
//! - finger closure → right hand joints (20..26) as they are, and → right gripper (13) as
//!   `1 − mean(closures)` (a closed fist is a closed gripper).
//!
//! The mask marks `right_arm_pose`, `right_gripper` and `right_hand`: a G1 with grippers
//! learns from the pose and gripper dims, one with hands from the pose and hand dims.
//!
//! It must not use the robot's cameras or arms: only the hand and its egocentric view.

use joyra_model::action_space::{Embodiment, RIGHT_GRIPPER, RIGHT_HAND};
use joyra_sampler::episode::Source;

use super::rollout::{parse_task, rollout, supports, ExpertOptions, Setting};
use super::sim::episode_from;
use super::{DatagenError, GenerateOptions, Generated};

/// Writes the retargeted gripper dimension of a human-hand vector in place.
pub fn retarget(v: &mut [f32]) {
    let r = RIGHT_HAND.range();
    if v.len() < r.end {
        return;
    }
    let mean = v[r].iter().sum::<f32>() / RIGHT_HAND.len as f32;
    v[RIGHT_GRIPPER.start] = (1.0 - mean).clamp(0.0, 1.0);
}

/// The mask of a retargeted human episode.
pub fn retargeted_mask() -> Vec<bool> {
    let mut m = Embodiment::HumanHand.mask().to_vec();
    m[RIGHT_GRIPPER.start] = true;
    m
}

/// One human-hand episode, or none for the tasks that need two arms (the hand is one).
pub fn generate(
    task: &'static str,
    setting: Setting,
    seed: u64,
    opts: &GenerateOptions,
) -> Result<Vec<Generated>, DatagenError> {
    if !supports(parse_task(task)?, Embodiment::HumanHand) {
        return Ok(Vec::new());
    }
    let traj = rollout(
        task,
        setting,
        seed,
        Embodiment::HumanHand,
        opts.image_size,
        false,
        &ExpertOptions {
            seed,
            ..ExpertOptions::default()
        },
    )?;
    let mut ep = episode_from(&traj, Source::Human);
    for f in &mut ep.frames {
        retarget(&mut f.state);
        retarget(&mut f.action);
    }
    ep.meta.action_mask = retargeted_mask();
    Ok(vec![Generated {
        episode: ep,
        expert_success: traj.success,
    }])
}
