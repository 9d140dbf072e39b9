//! The keypose labels of a demonstration, read from its commanded actions: each arm's next
//! keypose (where it next grasps or releases, [`next_keyposes`]) and its rotation, the
//! gripper toggles, and the episode's keyframes (every pose an arm grasps or releases at,
//! [`episode_keyframes`]). The loader attaches them to each sample;
//! [`crate::waypoints`] builds the finer waypoint labels on the same primitives.

use crate::episode::VECTOR_LEN;

/// The label layout and the unified-vector indices the labels speak of, owned by the model
/// (`joyra_model::readouts::labels`).
pub use joyra_model::readouts::labels::{
    arm_realised, KEYFRAME_CLOSED_BELOW, KEYPOSE_ARMS, KEYPOSE_SCALE_M, KEY_ROTATION_DIMS,
};

/// A gripper command that moves by more than this between two ticks is a grasp or a release.
pub const GRIPPER_EVENT: f32 = 0.5;

/// The next keypose of each arm after frame `t` of an episode whose commanded actions are
/// `actions` (`frames × VECTOR_LEN`): the commanded xyz at the first frame after `t` where
/// that arm's gripper command changes by more than [`GRIPPER_EVENT`] (the pose the arm grasps
/// or releases at), else the episode's last commanded xyz; as the offset from the raw state
/// `raw_state` (s_t) divided by [`KEYPOSE_SCALE_M`]. Returns (`keypose`, `keypose_mask`), 6
/// values each (left xyz, right xyz); the mask is 1 for an arm whose pose and gripper the
/// embodiment realises (`realised`), else 0 with the offset 0.
///
/// This is what a scripted demonstration says about *where* the task goes next, independent
/// of when: the label an auxiliary head learns to read from the cameras (the model's
/// `keypose_weight`), as PerAct and C2F-ARM predict the next key pose.
pub fn next_keyposes(
    actions: &[f32],
    frames: usize,
    t: usize,
    raw_state: &[f32],
    realised: &[bool],
) -> (Vec<f32>, Vec<f32>) {
    let arms =
        std::array::from_fn(|arm| arm_realised(realised, arm).then(|| KEYPOSE_ARMS[arm].0.clone()));
    at_next_event(actions, frames, t, raw_state, arms, KEYPOSE_SCALE_M)
}

/// The first frame after `t` (of `frames`, `frames ≥ 1`) where gripper command `grip`
/// changes by more than [`GRIPPER_EVENT`], else the last frame.
fn next_event(actions: &[f32], frames: usize, t: usize, grip: usize) -> usize {
    let at = |f: usize| actions[f * VECTOR_LEN + grip];
    (t + 1..frames)
        .find(|&f| (at(f) - at(f - 1)).abs() > GRIPPER_EVENT)
        .unwrap_or(frames - 1)
}

/// Each arm's `dims` (`None`: an arm the labels leave out, offset 0 and mask 0) at its next
/// gripper event after `t` ([`next_event`]), as offsets from `raw_state` divided by `unit`:
/// 6 values (left, right) and their mask.
fn at_next_event(
    actions: &[f32],
    frames: usize,
    t: usize,
    raw_state: &[f32],
    dims: [Option<std::ops::Range<usize>>; 2],
    unit: f32,
) -> (Vec<f32>, Vec<f32>) {
    let (mut out, mut mask) = (vec![0.0f32; 6], vec![0.0f32; 6]);
    let frames = frames.min(actions.len() / VECTOR_LEN);
    if frames == 0 || raw_state.len() < VECTOR_LEN {
        return (out, mask);
    }
    for (arm, range) in dims.iter().enumerate() {
        let Some(range) = range else { continue };
        let event = next_event(actions, frames, t, KEYPOSE_ARMS[arm].1);
        for (j, d) in range.clone().enumerate() {
            out[arm * 3 + j] = (actions[event * VECTOR_LEN + d] - raw_state[d]) / unit;
            mask[arm * 3 + j] = 1.0;
        }
    }
    (out, mask)
}

/// Each arm's rotation dimensions where the embodiment realises its pose, gripper and
/// rotation ([`arm_realised`] and [`KEY_ROTATION_DIMS`]), else `None`.
fn rotation_dims(realised: &[bool]) -> [Option<std::ops::Range<usize>>; 2] {
    std::array::from_fn(|arm| {
        let rot = KEY_ROTATION_DIMS[arm].clone();
        let has = rot
            .clone()
            .all(|d| realised.get(d).copied().unwrap_or(false));
        (arm_realised(realised, arm) && has).then_some(rot)
    })
}

/// [`next_keyposes`]'s rotations: the commanded axis-angle of each arm at the same frame, as
/// the offset from `raw_state`'s, in radians (the relative actions' own form, `a − s` per
/// component). 6 values (left, right) and the same mask.
pub fn next_key_rotations(
    actions: &[f32],
    frames: usize,
    t: usize,
    raw_state: &[f32],
    realised: &[bool],
) -> (Vec<f32>, Vec<f32>) {
    at_next_event(actions, frames, t, raw_state, rotation_dims(realised), 1.0)
}

/// Keyframe slots per arm in [`episode_keyframes`] (more than any task's grasps and releases
/// by one arm) and its values, `2 arms × KEYFRAMES × xyz`: the model's layout.
pub use joyra_model::batch::{KEYFRAMES, KEYFRAME_DIM};

/// Each toggle of one gripper along `commands` (its commanded openings, tick by tick),
/// starting from the opening `start`: the ticks where the command crosses
/// [`KEYFRAME_CLOSED_BELOW`], in order.
pub fn gripper_toggles(commands: impl IntoIterator<Item = f32>, start: f32) -> Vec<usize> {
    let mut closed = start < KEYFRAME_CLOSED_BELOW;
    let mut out = Vec::new();
    for (t, c) in commands.into_iter().enumerate() {
        if (c < KEYFRAME_CLOSED_BELOW) != closed {
            closed = !closed;
            out.push(t);
        }
    }
    out
}

/// An episode's keyframes seen from `raw_state`: for each arm (left, right) and slot
/// `k < KEYFRAMES`, the commanded xyz at the arm's `k`-th gripper toggle
/// ([`gripper_toggles`] from the episode's first state `first_state`), or the episode's last
/// commanded xyz for `k` past its toggles; as offsets from `raw_state` in units of
/// [`KEYPOSE_SCALE_M`]. Layout `[arm][k][xyz]`, [`KEYFRAME_DIM`] values, and a mask of the
/// same shape (1 for an arm whose pose and gripper the embodiment realises, as in
/// [`next_keyposes`]).
///
/// In an Easy scene nothing moves until a hand takes it, so the whole sequence is a function
/// of what the first frame shows: the label of a read-out fitted on first frames
/// (`ModelConfig::keyframe_ridge`). Slot `k` of an arm is [`next_keyposes`]'s label at every
/// frame after the arm's `k`-th toggle and up to its `k + 1`-th.
pub fn episode_keyframes(
    actions: &[f32],
    frames: usize,
    first_state: &[f32],
    raw_state: &[f32],
    realised: &[bool],
) -> (Vec<f32>, Vec<f32>) {
    let arms =
        std::array::from_fn(|arm| arm_realised(realised, arm).then(|| KEYPOSE_ARMS[arm].0.clone()));
    at_toggles(
        actions,
        frames,
        first_state,
        raw_state,
        arms,
        KEYPOSE_SCALE_M,
    )
}

/// Each arm's `dims` (`None`: left out, offsets and mask 0) at each of its gripper toggles
/// ([`gripper_toggles`] from `first_state`), the last frame past them, as offsets from
/// `raw_state` divided by `unit`: layout `[arm][k][3]`, [`KEYFRAME_DIM`] values, and the mask.
fn at_toggles(
    actions: &[f32],
    frames: usize,
    first_state: &[f32],
    raw_state: &[f32],
    dims: [Option<std::ops::Range<usize>>; 2],
    unit: f32,
) -> (Vec<f32>, Vec<f32>) {
    let (mut out, mut mask) = (vec![0.0f32; KEYFRAME_DIM], vec![0.0f32; KEYFRAME_DIM]);
    let frames = frames.min(actions.len() / VECTOR_LEN);
    if frames == 0 || raw_state.len() < VECTOR_LEN || first_state.len() < VECTOR_LEN {
        return (out, mask);
    }
    let row = |f: usize| &actions[f * VECTOR_LEN..(f + 1) * VECTOR_LEN];
    for (arm, range) in dims.iter().enumerate() {
        let Some(range) = range else { continue };
        let grip = KEYPOSE_ARMS[arm].1;
        let toggles = gripper_toggles((0..frames).map(|f| row(f)[grip]), first_state[grip]);
        for k in 0..KEYFRAMES {
            let f = toggles.get(k).copied().unwrap_or(frames - 1);
            for (j, d) in range.clone().enumerate() {
                let i = (arm * KEYFRAMES + k) * 3 + j;
                out[i] = (row(f)[d] - raw_state[d]) / unit;
                mask[i] = 1.0;
            }
        }
    }
    (out, mask)
}

/// [`episode_keyframes`]'s rotations: each arm's commanded axis-angle at the same frames, as
/// offsets from `raw_state`'s in radians, in the same layout (`[arm][k][axis]`,
/// [`KEYFRAME_DIM`] values) and with the same mask rule ([`next_key_rotations`]'s).
pub fn episode_key_rotations(
    actions: &[f32],
    frames: usize,
    first_state: &[f32],
    raw_state: &[f32],
    realised: &[bool],
) -> (Vec<f32>, Vec<f32>) {
    at_toggles(
        actions,
        frames,
        first_state,
        raw_state,
        rotation_dims(realised),
        1.0,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An episode of `n` frames whose right hand moves 1 cm a frame along x, closes its gripper
    /// at frame 5 and opens it at frame 9; the left arm stays put.
    fn episode(n: usize) -> Vec<f32> {
        let mut a = vec![0.0f32; n * VECTOR_LEN];
        for f in 0..n {
            let r = &mut a[f * VECTOR_LEN..(f + 1) * VECTOR_LEN];
            r[6] = 0.01 * f as f32;
            r[7] = 0.2;
            r[8] = 0.7;
            r[12] = 1.0;
            r[13] = if (5..9).contains(&f) { 0.0 } else { 1.0 };
        }
        a
    }

    fn realised() -> Vec<bool> {
        (0..VECTOR_LEN).map(|d| d < 14).collect()
    }

    #[test]
    fn the_keypose_is_where_the_gripper_next_changes_relative_to_the_state() {
        let a = episode(12);
        let mut state = vec![0.0f32; VECTOR_LEN];
        state[6] = 0.02;
        state[7] = 0.1;
        state[8] = 0.7;
        // From frame 2 the next change is the close at frame 5 (x = 5 cm).
        let (k, m) = next_keyposes(&a, 12, 2, &state, &realised());
        assert_eq!(m, vec![1.0; 6]);
        let want = [(0.05 - 0.02) / KEYPOSE_SCALE_M, 0.1 / KEYPOSE_SCALE_M, 0.0];
        for j in 0..3 {
            assert!((k[3 + j] - want[j]).abs() < 1e-5, "right {j}: {k:?}");
            // The left arm never changes its gripper: its keypose is its last pose, 0 − 0.
            assert!(k[j].abs() < 1e-6, "left {j}: {k:?}");
        }
        // At the close itself, the next change is the release at frame 9.
        let (k, _) = next_keyposes(&a, 12, 5, &state, &realised());
        assert!(
            (k[3] - (0.09 - 0.02) / KEYPOSE_SCALE_M).abs() < 1e-5,
            "{k:?}"
        );
        // After the release, no change is ahead: the last commanded pose (frame 11).
        let (k, _) = next_keyposes(&a, 12, 10, &state, &realised());
        assert!(
            (k[3] - (0.11 - 0.02) / KEYPOSE_SCALE_M).abs() < 1e-5,
            "{k:?}"
        );
    }

    #[test]
    fn arms_without_a_realised_gripper_are_masked_and_empty_episodes_label_nothing() {
        let a = episode(12);
        let state = vec![0.0f32; VECTOR_LEN];
        let mut r = realised();
        r[12] = false;
        let (k, m) = next_keyposes(&a, 12, 0, &state, &r);
        assert_eq!(&m[..3], &[0.0; 3]);
        assert_eq!(&k[..3], &[0.0; 3]);
        assert_eq!(&m[3..], &[1.0; 3]);
        let (k, m) = next_keyposes(&[], 0, 0, &state, &realised());
        assert_eq!((k, m), (vec![0.0; 6], vec![0.0; 6]));
    }

    #[test]
    fn the_keyframes_are_every_toggle_then_the_last_pose_and_each_is_a_next_keypose() {
        let a = episode(12);
        let first = &a[..VECTOR_LEN];
        assert_eq!(
            gripper_toggles((0..12).map(|f| a[f * VECTOR_LEN + 13]), 1.0),
            [5, 9]
        );
        assert_eq!(gripper_toggles([0.2, 0.3, 0.9], 0.1), [2], "from closed");
        let mut state = vec![0.0f32; VECTOR_LEN];
        state[6] = 0.02;
        let (k, m) = episode_keyframes(&a, 12, first, &state, &realised());
        assert_eq!((k.len(), m), (KEYFRAME_DIM, vec![1.0; KEYFRAME_DIM]));
        let right_x = |slot: usize| k[(KEYFRAMES + slot) * 3];
        assert!(
            (right_x(0) - 0.3).abs() < 1e-5,
            "the close at x = 5 cm: {}",
            right_x(0)
        );
        assert!(
            (right_x(1) - 0.7).abs() < 1e-5,
            "the release at 9 cm: {}",
            right_x(1)
        );
        for slot in 2..KEYFRAMES {
            assert!(
                (right_x(slot) - 0.9).abs() < 1e-5,
                "then the last pose, 11 cm"
            );
        }
        // Slot k is the next keypose at every frame between toggles k − 1 and k.
        for t in [0usize, 3, 5, 7, 10] {
            let row = &a[t * VECTOR_LEN..(t + 1) * VECTOR_LEN];
            let (next, _) = next_keyposes(&a, 12, t, row, &realised());
            let (kf, _) = episode_keyframes(&a, 12, first, row, &realised());
            let slot = [5usize, 9].iter().filter(|&&g| g <= t).count();
            for j in 0..3 {
                let (from_kf, want) = (kf[(KEYFRAMES + slot) * 3 + j], next[3 + j]);
                assert!(
                    (from_kf - want).abs() < 1e-5,
                    "t {t} slot {slot} {j}: {from_kf} vs {want}"
                );
            }
        }
        let mut r = realised();
        r[13] = false;
        let (_, m) = episode_keyframes(&a, 12, first, &state, &r);
        assert!(m[KEYFRAMES * 3..].iter().all(|&v| v == 0.0) && m[0] == 1.0);
    }

    #[test]
    fn the_key_rotations_are_the_commanded_rotations_at_the_same_frames() {
        // The right hand turns 0.1 rad a frame about z.
        let mut a = episode(12);
        for f in 0..12 {
            a[f * VECTOR_LEN + 11] = 0.1 * f as f32;
        }
        let first = a[..VECTOR_LEN].to_vec();
        let mut state = vec![0.0f32; VECTOR_LEN];
        state[11] = 0.2;
        // From frame 2 the next change is the close at frame 5: 0.5 − 0.2 rad, in radians.
        let (r, m) = next_key_rotations(&a, 12, 2, &state, &realised());
        assert_eq!(m, vec![1.0; 6]);
        assert!(
            (r[5] - 0.3).abs() < 1e-6 && r[..5].iter().all(|v| v.abs() < 1e-6),
            "{r:?}"
        );
        // The keyframes' rotations: the close (0.5), the release (0.9), then the last (1.1).
        let (k, km) = episode_key_rotations(&a, 12, &first, &state, &realised());
        assert_eq!((k.len(), km.len()), (KEYFRAME_DIM, KEYFRAME_DIM));
        let right_z = |slot: usize| k[(KEYFRAMES + slot) * 3 + 2];
        for (slot, want) in [(0, 0.5), (1, 0.9), (2, 1.1), (KEYFRAMES - 1, 1.1)] {
            assert!(
                (right_z(slot) - (want - 0.2)).abs() < 1e-5,
                "slot {slot}: {}",
                right_z(slot)
            );
        }
        // Slot k's rotation is the next keypose's rotation between toggles, as for the xyz.
        for t in [0usize, 6, 10] {
            let row = &a[t * VECTOR_LEN..(t + 1) * VECTOR_LEN];
            let (next, _) = next_key_rotations(&a, 12, t, row, &realised());
            let (kf, _) = episode_key_rotations(&a, 12, &first, row, &realised());
            let slot = [5usize, 9].iter().filter(|&&g| g <= t).count();
            assert!(
                (kf[(KEYFRAMES + slot) * 3 + 2] - next[5]).abs() < 1e-5,
                "t {t}"
            );
        }
        // An arm without its rotation realised has none.
        let mut no_rot = realised();
        no_rot[11] = false;
        let (_, m) = next_key_rotations(&a, 12, 2, &state, &no_rot);
        assert_eq!(&m[3..], &[0.0; 3]);
    }
}
