//! Waypoints: the keyposes of a demonstration that are not only its grasps and releases.
//!
//! The scripted expert moves from waypoint to waypoint, each a straight glide of the commanded
//! pose at a constant rate (`deploy`'s `sim::expert`), so its commanded pose, tick by tick, is a
//! polyline: a waypoint is a *corner* of it, a tick where the command's per-tick step changes
//! (it turns, or comes to rest), and every gripper toggle is one too. The toggles alone
//! ([`crate::keyposes::episode_keyframes`]) skip what happens between a grasp and a release: the
//! cup's pour over the container, the plate's tilt over the bin, the hover above the hook,
//! the oven door's arc. The keypose prior glided straight past them; a waypoint
//! label names each one, position, rotation and whether the gripper is closed there.
//!
//! A waypoint where the hand then *rests* ([`HOLD_MIN_TICKS`] or more with the command
//! unchanged: the pour's wait over the bin, an arm waiting for the other's hand-over, the
//! left arm idle until the right is done) has a *hold*: the frames of the rest head for the
//! waypoint itself, not the next one, so the keypose prior holds the hand there as the
//! demonstration does (the glide's prior pulled on toward the next waypoint through every rest,
//! and the flow learned to cancel it; the plate then stayed tilted over the bin for ever, and
//! the left hand drifted to the hand-over before the plate was there). A hold ends after its
//! ticks, or, where the other arm reached waypoints during it, when the other arm has
//! completed as many as it had when the rest ended in the demonstration ([`hold_values`]). The
//! episode's start is every arm's first waypoint (slot 0), so an arm that waits before it
//! first moves holds there. A waypoint that toggles the gripper where the hand has rested,
//! gripper unchanged, at its pose since arriving (the corner of the arrival is merged into the
//! toggle: the right hand at the hand-over, closed on the plate until the left has closed on
//! it) has that rest *before* the toggle as its hold ([`Waypoint::since`]): the toggle waits.
//!
//! Layout of [`episode_waypoints`] ([`WAYPOINT_DIM`] values): positions `[arm][k][xyz]` (units
//! of [`KEYPOSE_SCALE_M`], offsets from the state the sample is seen from), then rotations
//! `[arm][k][axis]` (axis-angle offsets, radians), then `[arm][k]` the gripper's commanded
//! closedness at the waypoint (1 closed, 0 open; not an offset), then `[arm][k]` the hold's
//! ticks (units of [`HOLD_TICKS_UNIT`]; 0 for none or a hold that waits for the other arm),
//! then `[arm][k]` the other arm's waypoints it waits for (a count; 0 for none); both negative
//! for a hold before the waypoint's toggle. Slot `k` past
//! an arm's waypoints holds the episode's last command. [`next_waypoints`] is slot `k` of the
//! frame's own phase (the waypoints completed by it, a hold's at its end), as
//! [`crate::keyposes::next_keyposes`] is of the toggles.
//!
//! It must not read files or choose samples: it labels one episode's commanded actions.

use crate::episode::VECTOR_LEN;
use crate::keyposes::{
    arm_realised, gripper_toggles, KEYFRAME_CLOSED_BELOW, KEYPOSE_ARMS, KEYPOSE_SCALE_M,
    KEY_ROTATION_DIMS,
};
pub use joyra_model::batch::{WAYPOINTS, WAYPOINT_DIM};

/// A corner needs the command's step to change by at least this (the unified vector's units:
/// metres and radians per tick; the expert's full speed is 0.0125 m and 0.075 rad a tick) …
pub const CORNER_MIN_CHANGE: f32 = 2e-3;
/// … and by at least this fraction of the larger of the two steps, so the slow curvature of a
/// slerp's axis-angle does not count.
pub const CORNER_MIN_FRACTION: f32 = 0.3;

/// A rest of the commanded pose and gripper after a waypoint this many ticks or longer is a
/// hold (see the module doc); shorter ones (a grip's 6 ticks, a glide's settling) are not.
pub const HOLD_MIN_TICKS: usize = 10;

/// The layout of [`episode_waypoints`] and the hold and turn constants, owned by the model
/// (`joyra_model::readouts::labels`).
pub use joyra_model::readouts::labels::{
    turn_only, CLOSED_AT, HOLD_SYNC_AT, HOLD_TICKS_AT, HOLD_TICKS_UNIT, ROTATIONS_AT, TURN_ONLY_M,
};

/// One waypoint of one arm: its frame, the last frame of the hold after it (its own frame
/// where it has none) and, for a toggle, the first frame of the rest before it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Waypoint {
    /// The waypoint's frame.
    pub frame: usize,
    /// The last frame of its hold; `frame` without one.
    pub end: usize,
    /// For a waypoint that toggles the gripper, the first frame of a rest of
    /// [`HOLD_MIN_TICKS`] or more just before it at its pose with the gripper as it was: the
    /// hold then comes before the toggle (and none after it, `end == frame`). `frame` without
    /// one.
    pub since: usize,
}

/// The pose dimensions of arm `arm` (xyz then axis-angle) in the unified vector.
fn pose_dims(arm: usize) -> std::ops::Range<usize> {
    let xyz = &KEYPOSE_ARMS[arm].0;
    xyz.start..KEY_ROTATION_DIMS[arm].end
}

/// The waypoint frames of arm `arm` in an episode of `frames` commanded actions (`actions`,
/// `frames × VECTOR_LEN`) whose first state is `first_state`: each gripper toggle
/// ([`gripper_toggles`]) and each corner of the commanded pose — a frame `f` whose step in
/// (`a_f − a_{f−1}`) is not zero and differs from its step out (`a_{f+1} − a_f`) by
/// [`CORNER_MIN_CHANGE`] and [`CORNER_MIN_FRACTION`] — in order, each frame once. A corner
/// where the hand comes to rest for the toggle that follows (the commanded pose the same up to
/// it: the grasp's approach ends, then the gripper closes) is left out: the toggle is the
/// waypoint there, so the frames before it head for the pose where the gripper changes, as
/// they do for the toggles' own label.
pub fn arm_waypoints(
    actions: &[f32],
    frames: usize,
    arm: usize,
    first_state: &[f32],
) -> Vec<usize> {
    let frames = frames.min(actions.len() / VECTOR_LEN);
    if frames == 0 || first_state.len() < VECTOR_LEN {
        return Vec::new();
    }
    let dims = pose_dims(arm);
    let grip = KEYPOSE_ARMS[arm].1;
    let at = |f: usize, d: usize| actions[f * VECTOR_LEN + d];
    let toggles = gripper_toggles((0..frames).map(|f| at(f, grip)), first_state[grip]);
    let mut out = toggles.clone();
    for f in 1..frames.saturating_sub(1) {
        let (mut inn, mut out_sq, mut diff) = (0.0f32, 0.0f32, 0.0f32);
        for d in dims.clone() {
            let a = at(f, d) - at(f - 1, d);
            let b = at(f + 1, d) - at(f, d);
            inn += a * a;
            out_sq += b * b;
            diff += (a - b) * (a - b);
        }
        let (inn, out_n, diff) = (inn.sqrt(), out_sq.sqrt(), diff.sqrt());
        if inn > 1e-5 && diff > CORNER_MIN_CHANGE && diff > CORNER_MIN_FRACTION * inn.max(out_n) {
            out.push(f);
        }
    }
    out.sort_unstable();
    out.dedup();
    let same_pose = |a: usize, b: usize| dims.clone().all(|d| (at(a, d) - at(b, d)).abs() < 1e-6);
    let before_toggle = |i: usize, f: usize| {
        out.get(i + 1)
            .is_some_and(|&g| toggles.contains(&g) && !toggles.contains(&f) && same_pose(f, g))
    };
    out.iter()
        .enumerate()
        .filter(|&(i, &f)| !before_toggle(i, f))
        .map(|(_, &f)| f)
        .collect()
}

/// Arm `arm`'s waypoints with their holds: the episode's start (frame 0), then
/// [`arm_waypoints`]; each one's hold is the rest of the commanded pose and gripper after it,
/// where that lasts [`HOLD_MIN_TICKS`] or more — for a toggle, the rest before it at its pose
/// ([`Waypoint::since`]) where there is one.
pub fn arm_holds(actions: &[f32], frames: usize, arm: usize, first_state: &[f32]) -> Vec<Waypoint> {
    let frames = frames.min(actions.len() / VECTOR_LEN);
    if frames == 0 || first_state.len() < VECTOR_LEN {
        return Vec::new();
    }
    let grip = KEYPOSE_ARMS[arm].1;
    let dims: Vec<usize> = pose_dims(arm).chain(std::iter::once(grip)).collect();
    let at = |f: usize, d: usize| actions[f * VECTOR_LEN + d];
    let same = |a: usize, b: usize| dims.iter().all(|&d| (at(a, d) - at(b, d)).abs() < 1e-6);
    let mut starts = vec![0];
    starts.extend(
        arm_waypoints(actions, frames, arm, first_state)
            .into_iter()
            .filter(|&f| f > 0),
    );
    starts
        .into_iter()
        .map(|frame| {
            // A toggle: the rest before it, the pose as at the toggle and the gripper as it was.
            let closed = |f: usize| at(f, grip) < KEYFRAME_CLOSED_BELOW;
            let toggles = frame > 0 && closed(frame) != closed(frame - 1);
            let mut since = frame;
            if toggles {
                let pose_as_here =
                    |f: usize| pose_dims(arm).all(|d| (at(f, d) - at(frame, d)).abs() < 1e-6);
                while since > 0 && pose_as_here(since - 1) && same(since - 1, frame - 1) {
                    since -= 1;
                }
            }
            if frame - since >= HOLD_MIN_TICKS {
                return Waypoint {
                    frame,
                    end: frame,
                    since,
                };
            }
            let mut end = frame;
            while end + 1 < frames && same(frame, end + 1) {
                end += 1;
            }
            let end = if end - frame >= HOLD_MIN_TICKS {
                end
            } else {
                frame
            };
            Waypoint {
                frame,
                end,
                since: frame,
            }
        })
        .collect()
}

/// Waypoint `k`'s hold in `mine` as [`episode_waypoints`] writes it, `(ticks, sync)`: none
/// `(0, 0)`; where the other arm (`other`, its [`arm_holds`]) completed waypoints during the
/// rest, the count it had completed when the rest ended, `(0, count)`; else the rest's length
/// in units of [`HOLD_TICKS_UNIT`], `(ticks, 0)`. A rest before the waypoint's toggle
/// ([`Waypoint::since`]) is written negative: `(0, −count)` or `(−ticks, 0)`.
pub fn hold_values(mine: &[Waypoint], other: &[Waypoint], k: usize) -> (f32, f32) {
    let Some(w) = mine.get(k) else {
        return (0.0, 0.0);
    };
    let (from, to, sign) = if w.since < w.frame {
        (w.since, w.frame, -1.0)
    } else {
        (w.frame, w.end, 1.0)
    };
    if to == from {
        return (0.0, 0.0);
    }
    let done = |t: usize| other.iter().filter(|o| o.end <= t).count();
    let (before, after) = (done(from), done(to));
    if after > before {
        (0.0, sign * after as f32)
    } else {
        (sign * (to - from) as f32 / HOLD_TICKS_UNIT, 0.0)
    }
}

/// An episode's waypoints seen from `raw_state` (see the module doc for the layout), and the
/// mask: 1 for an arm whose pose and gripper the embodiment realises (`realised`; its rotation
/// block also needs the rotation realised), else 0 with the value 0.
pub fn episode_waypoints(
    actions: &[f32],
    frames: usize,
    first_state: &[f32],
    raw_state: &[f32],
    realised: &[bool],
) -> (Vec<f32>, Vec<f32>) {
    let (mut out, mut mask) = (vec![0.0f32; WAYPOINT_DIM], vec![0.0f32; WAYPOINT_DIM]);
    let frames = frames.min(actions.len() / VECTOR_LEN);
    if frames == 0 || raw_state.len() < VECTOR_LEN || first_state.len() < VECTOR_LEN {
        return (out, mask);
    }
    let row = |f: usize| &actions[f * VECTOR_LEN..(f + 1) * VECTOR_LEN];
    let holds: Vec<Vec<Waypoint>> = (0..KEYPOSE_ARMS.len())
        .map(|arm| {
            if arm_realised(realised, arm) {
                arm_holds(actions, frames, arm, first_state)
            } else {
                Vec::new()
            }
        })
        .collect();
    for arm in 0..KEYPOSE_ARMS.len() {
        if !arm_realised(realised, arm) {
            continue;
        }
        let rot = KEY_ROTATION_DIMS[arm].clone();
        let has_rot = rot
            .clone()
            .all(|d| realised.get(d).copied().unwrap_or(false));
        let (xyz, grip) = &KEYPOSE_ARMS[arm];
        let events = &holds[arm];
        for k in 0..WAYPOINTS {
            let a = row(events.get(k).map_or(frames - 1, |w| w.frame));
            let slot = arm * WAYPOINTS + k;
            let (ticks, sync) = hold_values(events, &holds[1 - arm], k);
            out[HOLD_TICKS_AT + slot] = ticks;
            out[HOLD_SYNC_AT + slot] = sync;
            mask[HOLD_TICKS_AT + slot] = 1.0;
            mask[HOLD_SYNC_AT + slot] = 1.0;
            for (j, d) in xyz.clone().enumerate() {
                out[slot * 3 + j] = (a[d] - raw_state[d]) / KEYPOSE_SCALE_M;
                mask[slot * 3 + j] = 1.0;
            }
            if has_rot {
                for (j, d) in rot.clone().enumerate() {
                    out[ROTATIONS_AT + slot * 3 + j] = a[d] - raw_state[d];
                    mask[ROTATIONS_AT + slot * 3 + j] = 1.0;
                }
            }
            out[CLOSED_AT + slot] = if a[*grip] < KEYFRAME_CLOSED_BELOW {
                1.0
            } else {
                0.0
            };
            mask[CLOSED_AT + slot] = 1.0;
        }
    }
    (out, mask)
}

/// Each arm's next waypoint after frame `t` (the first of [`arm_holds`] whose hold ends later
/// than `t`, else the last command): `(keypose, keypose_mask, rotation)`, the position as
/// [`crate::keyposes::next_keyposes`]'s label (6 values, offsets from `raw_state` in units of
/// [`KEYPOSE_SCALE_M`]) and its rotation as [`crate::keyposes::next_key_rotations`]'s (6
/// values, radians) where the waypoint only turns the hand ([`turn_only`]), else 0 (the
/// prior holds the hand's rotation and the flow turns it).
pub fn next_waypoints(
    actions: &[f32],
    frames: usize,
    t: usize,
    first_state: &[f32],
    raw_state: &[f32],
    realised: &[bool],
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let (mut xyz_out, mut mask, mut rot_out) = (vec![0.0f32; 6], vec![0.0f32; 6], vec![0.0; 6]);
    let frames = frames.min(actions.len() / VECTOR_LEN);
    if frames == 0 || raw_state.len() < VECTOR_LEN || first_state.len() < VECTOR_LEN {
        return (xyz_out, mask, rot_out);
    }
    for arm in 0..KEYPOSE_ARMS.len() {
        if !arm_realised(realised, arm) {
            continue;
        }
        let holds = arm_holds(actions, frames, arm, first_state);
        let events: Vec<usize> = holds.iter().map(|w| w.frame).collect();
        let k = holds.iter().position(|w| w.end > t).unwrap_or(events.len());
        let f = events.get(k).copied().unwrap_or(frames - 1);
        let a = &actions[f * VECTOR_LEN..(f + 1) * VECTOR_LEN];
        let xyz = KEYPOSE_ARMS[arm].0.clone();
        let pos = |f: usize| -> [f32; 3] {
            std::array::from_fn(|j| actions[f * VECTOR_LEN + xyz.start + j])
        };
        let mut positions: Vec<[f32; 3]> = events.iter().map(|&e| pos(e)).collect();
        positions.push(pos(frames - 1));
        let start = std::array::from_fn(|j| first_state[xyz.start + j]);
        let turns = turn_only(&positions, k, start, 1.0);
        for (j, d) in KEYPOSE_ARMS[arm].0.clone().enumerate() {
            xyz_out[arm * 3 + j] = (a[d] - raw_state[d]) / KEYPOSE_SCALE_M;
            mask[arm * 3 + j] = 1.0;
        }
        let rot = KEY_ROTATION_DIMS[arm].clone();
        if turns
            && rot
                .clone()
                .all(|d| realised.get(d).copied().unwrap_or(false))
        {
            for (j, d) in rot.enumerate() {
                rot_out[arm * 3 + j] = a[d] - raw_state[d];
            }
        }
    }
    (xyz_out, mask, rot_out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A waypoint at `frame` whose hold after it ends at `end`, before it starts at `since`.
    fn wp(frame: usize, end: usize, since: usize) -> Waypoint {
        Waypoint { frame, end, since }
    }

    /// One right arm (dims 6..12, gripper 13) gliding from x = 0 to 0.05 in 5 ticks, resting 3,
    /// closing, turning its rotation z by 0.3 in 4 ticks, gliding y to 0.04 in 4, opening.
    fn episode() -> (Vec<f32>, usize) {
        let mut rows: Vec<[f32; VECTOR_LEN]> = Vec::new();
        let mut a = [0.0f32; VECTOR_LEN];
        a[12] = 1.0;
        a[13] = 1.0;
        rows.push(a);
        for _ in 0..5 {
            a[6] += 0.01;
            rows.push(a);
        }
        for _ in 0..3 {
            rows.push(a);
        }
        a[13] = 0.0;
        for _ in 0..3 {
            rows.push(a);
        }
        for _ in 0..4 {
            a[11] += 0.075;
            rows.push(a);
        }
        for _ in 0..4 {
            a[7] += 0.01;
            rows.push(a);
        }
        a[13] = 1.0;
        for _ in 0..2 {
            rows.push(a);
        }
        let n = rows.len();
        (rows.concat(), n)
    }

    #[test]
    fn the_waypoints_are_the_corners_of_the_commanded_pose_and_the_toggles() {
        let (actions, frames) = episode();
        let first = &actions[..VECTOR_LEN];
        // Arrives at x = 0.05 at frame 5 and rests there until the close at 9 (the close is
        // the waypoint, not the arrival); the turn ends at 15 (its next step is the y glide's,
        // as large but in another direction: a corner); the glide ends at 19, where the
        // gripper opens at 20 (again the toggle, not the arrival).
        assert_eq!(arm_waypoints(&actions, frames, 1, first), vec![9, 15, 20]);
        // The left arm never moves nor toggles: no waypoints.
        assert!(arm_waypoints(&actions, frames, 0, first).is_empty());
    }

    #[test]
    fn a_rest_after_a_waypoint_is_a_hold_whose_frames_head_for_the_waypoint_itself() {
        // The right arm glides x to 0.03 in 3 ticks, rests 15, glides z to 0.03 in 3, rests 2.
        let mut rows: Vec<[f32; VECTOR_LEN]> = Vec::new();
        let mut a = [0.0f32; VECTOR_LEN];
        a[12] = 1.0;
        a[13] = 1.0;
        rows.push(a);
        for _ in 0..3 {
            a[6] += 0.01;
            rows.push(a);
        }
        for _ in 0..15 {
            rows.push(a);
        }
        for _ in 0..3 {
            a[8] += 0.01;
            rows.push(a);
        }
        for _ in 0..2 {
            rows.push(a);
        }
        let (frames, actions) = (rows.len(), rows.concat());
        let first = &actions[..VECTOR_LEN];
        let holds = arm_holds(&actions, frames, 1, first);
        assert_eq!(holds, vec![wp(0, 0, 0), wp(3, 18, 3), wp(21, 21, 21),]);
        // The left arm never moves: its start holds to the end, and the right arm's three
        // waypoints come during it; the right's rest sees the left complete none: it is timed.
        let left = arm_holds(&actions, frames, 0, first);
        assert_eq!(left, vec![wp(0, frames - 1, 0)]);
        assert_eq!(hold_values(&left, &holds, 0), (0.0, 3.0));
        assert_eq!(hold_values(&holds, &left, 1), (15.0 / HOLD_TICKS_UNIT, 0.0));
        assert_eq!(hold_values(&holds, &left, 2), (0.0, 0.0));
        // Through the rest (frames 3..=17) the next waypoint is the rest's own pose; from its
        // last frame on, the z glide's end.
        let realised = vec![true; VECTOR_LEN];
        let row = |t: usize| &actions[t * VECTOR_LEN..(t + 1) * VECTOR_LEN];
        for t in [3, 10, 17] {
            let (xyz, _, _) = next_waypoints(&actions, frames, t, first, row(t), &realised);
            assert!(xyz[3..].iter().all(|v| v.abs() < 1e-6), "t {t}: {xyz:?}");
        }
        let (xyz, _, _) = next_waypoints(&actions, frames, 18, first, row(18), &realised);
        assert!((xyz[5] - 0.3).abs() < 1e-5, "{xyz:?}");
    }

    #[test]
    fn a_rest_before_a_toggle_at_its_pose_is_the_toggles_hold() {
        // The right arm glides x to 0.03 in 3 ticks and rests there closed for 12 ticks, while
        // the left glides z to 0.02 in 2 ticks (its waypoint, completed during the rest); then
        // the right opens and stays 3 ticks. The left glides z by 0.02 twice during the rest.
        let mut rows: Vec<[f32; VECTOR_LEN]> = Vec::new();
        let mut a = [0.0f32; VECTOR_LEN];
        a[12] = 1.0;
        a[13] = 0.0;
        rows.push(a);
        for _ in 0..3 {
            a[6] += 0.01;
            rows.push(a);
        }
        for i in 0..12 {
            if (2..4).contains(&i) || (8..10).contains(&i) {
                a[2] += 0.01;
            }
            rows.push(a);
        }
        a[13] = 1.0;
        for _ in 0..3 {
            rows.push(a);
        }
        let (frames, actions) = (rows.len(), rows.concat());
        let first = &actions[..VECTOR_LEN];
        let right = arm_holds(&actions, frames, 1, first);
        // The arrival's corner (frame 3) is merged into the toggle (frame 16), whose hold is
        // the rest before it, from the arrival on.
        assert_eq!(right, vec![wp(0, 0, 0), wp(16, 16, 3),]);
        let left = arm_holds(&actions, frames, 0, first);
        // The left completed its glides' ends during the right's rest: the toggle waits for
        // the left's count at the toggle.
        let done = |t: usize| left.iter().filter(|o| o.end <= t).count() as f32;
        assert!(done(16) > done(3), "{left:?}");
        let done = done(16);
        assert_eq!(
            hold_values(&right, &left, 1),
            (0.0, -done),
            "before the toggle: negative"
        );
        // A toggle straight after arriving has no such hold.
        let short: Vec<[f32; VECTOR_LEN]> = rows[..6].iter().chain(&rows[16..]).copied().collect();
        let (f2, a2) = (short.len(), short.concat());
        let r2 = arm_holds(&a2, f2, 1, &a2[..VECTOR_LEN]);
        assert!(r2.iter().all(|w| w.since == w.frame), "{r2:?}");
    }

    #[test]
    fn the_next_waypoint_is_the_slot_of_the_frames_phase_with_rotation_and_grip() {
        let (actions, frames) = episode();
        let first = &actions[..VECTOR_LEN];
        let realised = vec![true; VECTOR_LEN];
        let t = 10; // after the close at 9: next is the turn's end at 15, which only turns
        let s = &actions[t * VECTOR_LEN..(t + 1) * VECTOR_LEN];
        let (xyz, mask, rot) = next_waypoints(&actions, frames, t, first, s, &realised);
        assert_eq!(mask, vec![1.0; 6]);
        assert!(xyz.iter().all(|v| v.abs() < 1e-6), "{xyz:?}");
        assert!((rot[5] - 0.3).abs() < 1e-5, "{rot:?}");
        let (all, m) = episode_waypoints(&actions, frames, first, s, &realised);
        assert_eq!(all.len(), WAYPOINT_DIM);
        assert!(m.iter().all(|&v| v == 1.0));
        let slot = |k: usize| WAYPOINTS + k; // the right arm
                                             // Slot 2 (the start, the close, then the turn's end) is the next waypoint at t = 10.
        for j in 0..3 {
            assert_eq!(all[slot(2) * 3 + j], xyz[3 + j]);
            assert_eq!(all[ROTATIONS_AT + slot(2) * 3 + j], rot[3 + j]);
        }
        // Closedness: open at the start (slot 0), closed from the close (1) to the turn's end
        // (2), open at the release (3) and past it.
        let grip = |k: usize| all[CLOSED_AT + slot(k)];
        assert_eq!(
            (0..5).map(grip).collect::<Vec<_>>(),
            vec![0.0, 1.0, 1.0, 0.0, 0.0]
        );
        // Slot 3 is 4 cm along y from the state at t = 10 (0.4 units of 10 cm); it moves the
        // hand, so its rotation is not the prior's: seen from t = 0 the label's rotation is 0
        // where the read-out's label keeps it (0.3 rad).
        assert!((all[slot(3) * 3 + 1] - 0.4).abs() < 1e-5);
        let s12 = &actions[12 * VECTOR_LEN..13 * VECTOR_LEN];
        let (_, _, rot12) = next_waypoints(&actions, frames, 15, first, s12, &realised);
        assert_eq!(rot12[5], 0.0, "{rot12:?}");
        let (from_12, _) = episode_waypoints(&actions, frames, first, s12, &realised);
        assert!(from_12[ROTATIONS_AT + slot(3) * 3 + 2] > 0.1);
        // The right arm's rests are short (3 ticks before the close and after it): no holds.
        assert!((0..WAYPOINTS).all(|k| all[HOLD_TICKS_AT + slot(k)] == 0.0));
        assert!((0..WAYPOINTS).all(|k| all[HOLD_SYNC_AT + slot(k)] == 0.0));
        // The left arm rests at its start through the episode while the right arm completes
        // its four waypoints (the start, the close, the turn, the release): it waits for them.
        assert_eq!(all[HOLD_SYNC_AT], 4.0);
        assert_eq!(all[HOLD_TICKS_AT], 0.0);
        assert!(turn_only(&[[0.0; 3], [0.0, 0.0, 0.005]], 1, [1.0; 3], 1.0));
        assert!(!turn_only(&[[0.0; 3], [0.0, 0.0, 0.02]], 1, [1.0; 3], 1.0));
        assert!(!turn_only(&[[0.0; 3]], 0, [1.0; 3], 1.0));
        // An arm the embodiment lacks is masked out.
        let mut left_only = vec![true; VECTOR_LEN];
        left_only[13] = false;
        let (_, m) = episode_waypoints(&actions, frames, first, s, &left_only);
        assert!(m[slot(0) * 3..slot(0) * 3 + 3].iter().all(|&v| v == 0.0));
    }
}
