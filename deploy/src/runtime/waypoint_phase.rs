//! The waypoint phase: which waypoint each arm heads for next along a policy's own rollout.
//!
//! A policy with `ModelConfig::keyframe_waypoints` reads an episode's waypoints from its first
//! frame (`joyra_sampler::waypoints`: every corner of the demonstration's commanded pose and
//! every gripper toggle, each with its rotation and whether the gripper is closed there) and
//! hands its expert and its keypose prior the waypoint of each arm's phase. Training's phase of
//! a frame is the number of waypoints at or before it, a count of the demonstration's clock;
//! the policy's must follow the policy's own hand, so it advances when
//! - the hand *arrives*: within [`ARRIVE_M`] of the waypoint, with the gripper as it is there
//!   (a close's waypoint is closed: the hand at the grasp pose with the gripper open waits
//!   there for the policy's close), and, for a waypoint that only turns the hand (within
//!   [`joyra_sampler::waypoints::TURN_ONLY_M`] of the one before: the cup's tilt and its
//!   return), within [`ARRIVE_RAD`] of its rotation too. Other waypoints' rotations do not gate
//!   the phase: where an object's yaw sets them, a linear read-out of the pixels reads them
//!   poorly, and a phase waiting for a rotation the hand never takes would hold
//!   the hand there;
//! - or it has *passed* the waypoint on the way to the next one: within [`PASS_M`] of it and
//!   nearer the next than the waypoint itself is, by [`PASS_MARGIN_M`] (the expert chains
//!   glides without stopping, and so does the policy that learned from it); never a waypoint
//!   that only turns the hand;
//! - or the gripper toggles: the phase jumps past the first waypoint at or after it where the
//!   gripper is as it now is, so a policy that closes early, late or beside the waypoint still
//!   finds its place in the sequence (as `keypose_oracle::GripperPhase` counts toggles).
//!
//! A waypoint with a *hold* (`joyra_sampler::waypoints`: the demonstration rested there) is not
//! left on arrival (nor passed): the arm holds there, the prior keeping the hand still, until
//! the hold's ticks have gone by or, for a hold that waits for the other arm, until the other
//! arm's phase has completed the read-out's count of waypoints, and [`HOLD_SETTLE_TICKS`]
//! more (the other hand's grip closing: the demonstration's right hand lets the plate go only
//! once the left has closed on it).
//!
//! The *gripper gate* ([`WaypointPhase::gate_grippers`], for a policy exported with
//! `ModelConfig::waypoint_gripper_gate`) makes the chunk's gripper commands agree with the
//! waypoints, as a keyframe policy's gripper state comes with its keyframe (PerAct,
//! C2F-ARM): a toggle the flow commands is let through only toward the state of the arm's
//! next waypoint and only where the commanded hand is within [`GRIP_GATE_M`] of it (the
//! mouse's closes at 4–5 cm from it stop), and where the flow does not toggle, the gate
//! toggles once the commanded hand has stopped within [`ARRIVE_M`] of it (a hand at the
//! plate's rim that never closed now does). Holding arms keep their grippers, and so does an
//! arm whose waypoint holds before its toggle until that hold is done: arriving there, the arm
//! holds with the gripper as it was (the right hand keeps the plate until the left has closed
//! on it, and [`HOLD_SETTLE_TICKS`] more), then toggles.
//!
//! [`WaypointPhase::advance`] must not change the world nor any action: it only says which
//! waypoint is next; the gate changes only the chunk's gripper commands.

use joyra_model::action_space::ACTION_DIM;
use joyra_model::batch::WAYPOINTS;
#[cfg(test)]
use joyra_model::batch::WAYPOINT_DIM;
#[cfg(test)]
use joyra_model::readouts::labels::HOLD_TICKS_AT;
use joyra_model::readouts::labels::{
    arm_realised, turn_only, Waypoints, HOLD_TICKS_UNIT, KEYFRAME_CLOSED_BELOW, KEYPOSE_ARMS,
    KEYPOSE_SCALE_M, KEY_ROTATION_DIMS,
};
#[cfg(test)]
use joyra_model::readouts::labels::{CLOSED_AT, HOLD_SYNC_AT, ROTATIONS_AT};

/// A rest this many ticks or longer in a demonstration is a hold (the sampler's
/// `HOLD_MIN_TICKS`); a read-out's hold counts from half of it.
const HOLD_MIN_TICKS: usize = 10;

/// A hand this close to its waypoint (metres) has arrived …
pub const ARRIVE_M: f32 = 0.02;
/// … and, at a waypoint that only turns the hand, when its rotation is also this close
/// (radians, the norm of the axis-angle offset).
pub const ARRIVE_RAD: f32 = 0.2;

/// A hand this close to its waypoint (metres) and nearer the next one than the waypoint is, by
/// [`PASS_MARGIN_M`], has passed it.
pub const PASS_M: f32 = 0.04;
/// How much nearer the next waypoint the hand must be than the waypoint is (metres), so that a
/// hand resting at the waypoint, read-out errors and all, does not pass it.
pub const PASS_MARGIN_M: f32 = 0.01;

/// A hold that waits for the other arm ends this many ticks after the other arm's phase
/// completed the count. The count is of waypoints *completed*, holds included, so the other
/// arm may still have a glide, a close and the grip's 6 ticks to go: in Food Scraps the left
/// hand completes its waypoint beside the far rim 7 ticks before it closes there and 14 before
/// the demonstration's right hand lets go (and the phase sees it at a re-plan, up to a chunk
/// late). 12 ticks let the plate fall in some trials; 24 leave the left's grip time to close.
pub const HOLD_SETTLE_TICKS: usize = 24;

/// The gripper gate lets a toggle the flow commands through only where the commanded hand is
/// this close to the waypoint whose state it toggles to (metres).
pub const GRIP_GATE_M: f32 = 0.03;
/// The gate toggles for the flow where the commanded hand is within [`ARRIVE_M`] of the
/// waypoint and moves less than this from the chunk's row before (metres): the prior's glide
/// has stopped there.
pub const GRIP_STOPPED_M: f32 = 0.002;

/// Each arm's next waypoint (left, right) and the gripper toggles already accounted for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct WaypointPhase {
    /// The slot (`< WAYPOINTS`) each arm heads for.
    pub next: [usize; 2],
    /// Each arm's toggles the phase has seen.
    toggles_seen: [usize; 2],
    /// The tick each arm began holding at its waypoint `next` (a waypoint with a hold), if it
    /// is holding.
    held_since: [Option<usize>; 2],
    /// The tick each arm's wait for the other arm was first met (the settle's start).
    synced_since: [Option<usize>; 2],
    /// The slot whose hold before its toggle each arm has done (the toggle may come now).
    held_before: [Option<usize>; 2],
}

/// A waypoint's hold as the read-out gives it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Hold {
    /// Rest this many ticks.
    Ticks(usize),
    /// Rest until the other arm has completed this many waypoints.
    Other(usize),
}

/// Arm `arm`'s waypoint `k`'s hold in `waypoints` and whether it comes before the waypoint's
/// toggle (the read-out's values negative, `joyra_sampler::waypoints::hold_values`): a wait
/// for the other arm where the read-out's count is 0.5 or more in size (rounded), else a rest
/// of its ticks where they are half of `HOLD_MIN_TICKS` or more; else none.
fn hold(waypoints: &Waypoints, arm: usize, k: usize) -> Option<(Hold, bool)> {
    let (ticks, other) = waypoints.hold(arm, k);
    let ticks = ticks * HOLD_TICKS_UNIT;
    if other.abs() >= 0.5 {
        Some((Hold::Other(other.abs().round() as usize), other < 0.0))
    } else if ticks.abs() >= HOLD_MIN_TICKS as f32 / 2.0 {
        Some((Hold::Ticks(ticks.abs().round() as usize), ticks < 0.0))
    } else {
        None
    }
}

/// One waypoint of one arm seen from the current state: position offset (metres), rotation
/// offset (radians), whether the gripper is closed there.
struct Seen {
    xyz: [f32; 3],
    rot: [f32; 3],
    closed: bool,
}

fn norm(v: &[f32; 3]) -> f32 {
    v.iter().map(|x| x * x).sum::<f32>().sqrt()
}

impl WaypointPhase {
    /// Advance each arm's phase (see the module doc) at tick `tick` of the episode given the
    /// read-out's `waypoints` (`joyra_model::readouts::labels::Waypoints`, as
    /// offsets from the episode's first state `first`), the current `state`, each gripper's
    /// commanded closedness `closed` and its toggles so far `toggles`, for an embodiment
    /// realising `realised`. Arms the embodiment lacks stay at 0.
    #[allow(clippy::too_many_arguments)]
    pub fn advance(
        &mut self,
        tick: usize,
        waypoints: &Waypoints,
        first: &[f32; ACTION_DIM],
        state: &[f32; ACTION_DIM],
        closed: [bool; 2],
        toggles: [usize; 2],
        realised: &[bool],
    ) {
        for arm in 0..KEYPOSE_ARMS.len() {
            if !arm_realised(realised, arm) {
                continue;
            }
            let xyz = KEYPOSE_ARMS[arm].0.clone();
            let rot = KEY_ROTATION_DIMS[arm].clone();
            let with_rot = rot
                .clone()
                .all(|d| realised.get(d).copied().unwrap_or(false));
            let seen = |k: usize| {
                let (p, r) = (waypoints.position(arm, k), waypoints.rotation(arm, k));
                Seen {
                    xyz: std::array::from_fn(|j| {
                        let d = xyz.start + j;
                        KEYPOSE_SCALE_M * p[j] + first[d] - state[d]
                    }),
                    rot: std::array::from_fn(|j| {
                        let d = rot.start + j;
                        if with_rot {
                            r[j] + first[d] - state[d]
                        } else {
                            0.0
                        }
                    }),
                    closed: waypoints.closed(arm, k),
                }
            };
            let last = WAYPOINTS - 1;
            let positions = waypoints.positions(arm);
            // Toggles first: each one moves the phase past the first waypoint at or after it
            // whose gripper is as it was left by that toggle.
            while self.toggles_seen[arm] < toggles[arm] {
                self.toggles_seen[arm] += 1;
                let after = toggles[arm] - self.toggles_seen[arm];
                let now = closed[arm] ^ (after % 2 == 1);
                if let Some(k) = (self.next[arm]..=last).find(|&k| seen(k).closed == now) {
                    // A toggle's waypoint with a hold after it: the hand rests there, from now
                    // (a hold before the toggle is over once it has come).
                    let held = matches!(hold(waypoints, arm, k), Some((_, false))) && k < last;
                    self.next[arm] = if held { k } else { (k + 1).min(last) };
                    self.held_since[arm] = held.then_some(tick);
                }
            }
            // Then arrivals and passings, as many as the hand has made, and holds' ends.
            while self.next[arm] < last {
                let k = self.next[arm];
                let held = hold(waypoints, arm, k);
                if let Some(since) = self.held_since[arm] {
                    let over = match held.map(|(h, _)| h) {
                        Some(Hold::Ticks(n)) => tick >= since + n,
                        // An arm the embodiment lacks completes nothing: no wait for it.
                        Some(Hold::Other(_)) if !arm_realised(realised, 1 - arm) => true,
                        Some(Hold::Other(n)) if self.next[1 - arm] >= n => {
                            let met = *self.synced_since[arm].get_or_insert(tick);
                            tick >= met + HOLD_SETTLE_TICKS
                        }
                        Some(Hold::Other(_)) => false,
                        None => true,
                    };
                    if !over {
                        break;
                    }
                    self.held_since[arm] = None;
                    self.synced_since[arm] = None;
                    if matches!(held, Some((_, true))) {
                        // Held before the toggle: the toggle may come now, here.
                        self.held_before[arm] = Some(k);
                        break;
                    }
                    self.next[arm] = k + 1;
                    continue;
                }
                let (here, next) = (seen(k), seen(k + 1));
                let d = norm(&here.xyz);
                let turns = turn_only(&positions, k, [0.0; 3], KEYPOSE_SCALE_M);
                let arrived = d < ARRIVE_M && (!turns || norm(&here.rot) < ARRIVE_RAD);
                if here.closed != closed[arm] {
                    // A hold before this waypoint's toggle starts when the hand arrives.
                    if matches!(held, Some((_, true)))
                        && arrived
                        && self.held_before[arm] != Some(k)
                    {
                        self.held_since[arm] = Some(tick);
                    }
                    break;
                }
                // Only a hold after the waypoint holds an arm whose gripper is as it is there.
                let held = held.filter(|&(_, before)| !before);
                let gap: [f32; 3] = std::array::from_fn(|j| next.xyz[j] - here.xyz[j]);
                // A waypoint that only turns the hand is never passed by position: the hand is
                // there before the turn as after it (the cup's tilt, then its return, then the
                // glide to the trash can, which the hand over the container is as near as the
                // return is).
                let passed = !turns
                    && held.is_none()
                    && d < PASS_M
                    && norm(&next.xyz) + PASS_MARGIN_M < norm(&gap);
                if held.is_some() && arrived {
                    self.held_since[arm] = Some(tick);
                } else if arrived || passed {
                    self.next[arm] = k + 1;
                } else {
                    break;
                }
            }
        }
    }

    /// The gripper gate (module doc): rewrites the gripper commands of `actions` (a chunk in
    /// physical units, absolute poses, the first row executed next) so that each arm toggles
    /// only toward the state of its phase's waypoint in `waypoints` (offsets from the episode's
    /// first state `first`), at it; `closed` is each gripper's commanded state before the
    /// chunk. A toggled gripper is commanded fully closed (0) or open (1). Arms the embodiment
    /// (`realised`) lacks are left as they are.
    pub fn gate_grippers(
        &self,
        waypoints: &Waypoints,
        first: &[f32; ACTION_DIM],
        closed: [bool; 2],
        actions: &mut [[f32; ACTION_DIM]],
        realised: &[bool],
    ) {
        for (arm, (xyz, grip)) in KEYPOSE_ARMS.iter().enumerate() {
            if !arm_realised(realised, arm) {
                continue;
            }
            let k = self.next[arm];
            let p = waypoints.position(arm, k);
            let target: [f32; 3] =
                std::array::from_fn(|j| first[xyz.start + j] + KEYPOSE_SCALE_M * p[j]);
            let want = waypoints.closed(arm, k);
            // Holding, or yet to hold before this waypoint's toggle: no toggle.
            let holding = self.held_since[arm].is_some()
                || (matches!(hold(waypoints, arm, k), Some((_, true)))
                    && self.held_before[arm] != Some(self.next[arm]));
            let mut now = closed[arm];
            let mut before: Option<[f32; 3]> = None;
            for row in actions.iter_mut() {
                let hand: [f32; 3] = std::array::from_fn(|j| row[xyz.start + j]);
                let to = |p: &[f32; 3]| norm(&std::array::from_fn(|j| hand[j] - p[j]));
                let d = to(&target);
                let stopped = before.is_some_and(|b| to(&b) < GRIP_STOPPED_M);
                before = Some(hand);
                let flow = row[*grip] < KEYFRAME_CLOSED_BELOW;
                if now != want
                    && !holding
                    && ((flow == want && d < GRIP_GATE_M) || (d < ARRIVE_M && stopped))
                {
                    now = want;
                }
                if flow != now {
                    row[*grip] = if now { 0.0 } else { 1.0 };
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn typed(w: &[f32]) -> Waypoints {
        Waypoints::from_tensor(w.to_vec()).expect("waypoints")
    }

    /// Right-arm waypoints (metres from the first state; closedness): above the grasp, the
    /// grasp (open), the close (closed, same pose), the lift, the release (open), then the last
    /// command repeated.
    fn waypoints() -> Vec<f32> {
        let poses: [([f32; 3], bool); 5] = [
            ([0.1, 0.0, 0.1], false),
            ([0.1, 0.0, 0.0], false),
            ([0.1, 0.0, 0.0], true),
            ([0.1, 0.0, 0.2], true),
            ([0.3, 0.0, 0.2], false),
        ];
        let mut w = vec![0.0f32; WAYPOINT_DIM];
        for k in 0..WAYPOINTS {
            let (p, c) = poses[k.min(poses.len() - 1)];
            let slot = WAYPOINTS + k;
            for j in 0..3 {
                w[slot * 3 + j] = p[j] / KEYPOSE_SCALE_M;
            }
            w[CLOSED_AT + slot] = if c { 1.0 } else { 0.0 };
        }
        w
    }

    fn at(x: f32, z: f32) -> [f32; ACTION_DIM] {
        let mut s = [0.0f32; ACTION_DIM];
        s[6] = x;
        s[8] = z;
        s
    }

    /// `phase.advance` at `tick` from the first state `at(0, 0)`, every dimension realised,
    /// the left gripper open and untoggled, the right one `closed` after `toggles` toggles.
    fn right(
        phase: &mut WaypointPhase,
        tick: usize,
        w: &[f32],
        state: [f32; ACTION_DIM],
        closed: bool,
        toggles: usize,
    ) {
        let first = at(0.0, 0.0);
        let realised = [true; ACTION_DIM];
        phase.advance(
            tick,
            &typed(w),
            &first,
            &state,
            [false, closed],
            [0, toggles],
            &realised,
        );
    }

    #[test]
    fn the_phase_follows_the_hand_and_waits_for_the_gripper() {
        let w = waypoints();
        let mut p = WaypointPhase::default();
        // Far from everything: still heading above the grasp.
        right(&mut p, 0, &w, at(0.0, 0.0), false, 0);
        assert_eq!(p.next[1], 0);
        // The left arm's waypoints are all where its hand is: it runs through them to the last.
        assert_eq!(p.next[0], WAYPOINTS - 1);
        // 3 cm from above the grasp, on the way down to it: passed.
        right(&mut p, 0, &w, at(0.1, 0.07), false, 0);
        assert_eq!(p.next[1], 1);
        // At the grasp pose, open: arrives, and the close's waypoint waits for the gripper.
        right(&mut p, 0, &w, at(0.1, 0.005), false, 0);
        assert_eq!(p.next[1], 2);
        right(&mut p, 0, &w, at(0.1, 0.005), false, 0);
        assert_eq!(p.next[1], 2, "no close yet");
        // The policy closes: past the close, heading for the lift.
        right(&mut p, 0, &w, at(0.1, 0.005), true, 1);
        assert_eq!(p.next[1], 3);
        // At the lift, closed: heads for the release.
        right(&mut p, 0, &w, at(0.1, 0.19), true, 1);
        assert_eq!(p.next[1], 4);
    }

    #[test]
    fn a_waypoint_that_only_turns_the_hand_waits_for_the_turn_and_others_do_not() {
        let mut w = waypoints();
        // The lift's waypoint (3) also turns the hand 1 rad about z; a fourth, turn-only
        // waypoint is inserted after it by making the release (4) the lift's position, turned
        // back.
        let rot = ROTATIONS_AT;
        w[rot + (WAYPOINTS + 3) * 3 + 2] = 1.0;
        for k in 4..WAYPOINTS {
            w[(WAYPOINTS + k) * 3] = 0.1 / KEYPOSE_SCALE_M;
            w[(WAYPOINTS + k) * 3 + 2] = 0.2 / KEYPOSE_SCALE_M;
            w[CLOSED_AT + WAYPOINTS + k] = 1.0;
        }
        let mut p = WaypointPhase {
            next: [0, 3],
            toggles_seen: [0, 1],
            ..WaypointPhase::default()
        };
        // At the lift's position, not turned: the lift moves the hand, so its rotation does
        // not hold the phase; the next only turns it back, and the hand is turned as it is
        // there (0 rad): arrived too.
        right(&mut p, 0, &w, at(0.1, 0.2), true, 1);
        assert_eq!(p.next[1], WAYPOINTS - 1);
        // Turn-only waypoint 4 now turns the hand by 1 rad from the lift's 0: the hand at the
        // lift, turned 0, has not arrived at 4.
        for k in 4..WAYPOINTS {
            w[rot + (WAYPOINTS + k) * 3 + 2] = 1.0;
        }
        w[rot + (WAYPOINTS + 3) * 3 + 2] = 0.0;
        let mut q = WaypointPhase {
            next: [0, 3],
            toggles_seen: [0, 1],
            ..WaypointPhase::default()
        };
        right(&mut q, 0, &w, at(0.1, 0.2), true, 1);
        assert_eq!(q.next[1], 4);
        // With waypoint 5 20 cm along x, a hand 3 cm toward it is nearer it than waypoint 4
        // is, by more than the margin: a waypoint that moves the hand would be passed, but
        // waypoint 4 only turns it, and holds the phase until the turn.
        for k in 5..WAYPOINTS {
            w[(WAYPOINTS + k) * 3] = 0.3 / KEYPOSE_SCALE_M;
        }
        let mut toward = at(0.1, 0.2);
        toward[6] += 0.03;
        right(&mut q, 0, &w, toward, true, 1);
        assert_eq!(
            q.next[1], 4,
            "a turn-only waypoint is not passed by position"
        );
        let mut turned = at(0.1, 0.2);
        turned[11] = 0.95;
        // Turned: arrived at 4, heading for 5.
        right(&mut q, 0, &w, turned, true, 1);
        assert_eq!(q.next[1], 5);
    }

    #[test]
    fn a_hold_keeps_the_arm_at_its_waypoint_for_its_ticks_or_until_the_other_arm_is_there() {
        let (mut w, first, realised) = (waypoints(), at(0.0, 0.0), [true; ACTION_DIM]);
        // The grasp (right slot 1) holds 20 ticks; the left arm's start (slot 0, where its
        // hand is) waits for the right arm to complete 3 waypoints.
        w[HOLD_TICKS_AT + WAYPOINTS + 1] = 20.0 / HOLD_TICKS_UNIT;
        w[HOLD_SYNC_AT] = 3.0;
        let mut p = WaypointPhase {
            next: [0, 1],
            toggles_seen: [0, 0],
            ..WaypointPhase::default()
        };
        // At the grasp pose at tick 8: arrived, holding; 3 cm on toward the next waypoint (the
        // close's, same pose) changes nothing: a hold is not passed.
        right(&mut p, 8, &w, at(0.1, 0.005), false, 0);
        assert_eq!(p.next, [0, 1]);
        right(&mut p, 24, &w, at(0.1, 0.005), false, 0);
        assert_eq!(p.next, [0, 1], "16 of 20 ticks");
        right(&mut p, 28, &w, at(0.1, 0.005), false, 0);
        assert_eq!(p.next, [0, 2], "the hold's 20 ticks are over");
        // The close: the right arm has completed 3 waypoints; the left's wait is met at its
        // next call and ends HOLD_SETTLE_TICKS later (the right's grip closing); then it runs
        // on through its waypoints (all where its hand is).
        right(&mut p, 32, &w, at(0.1, 0.005), true, 1);
        assert_eq!(p.next[1], 3);
        right(&mut p, 40, &w, at(0.1, 0.005), true, 1);
        assert_eq!(p.next[0], 0, "met at tick 40, settling");
        right(
            &mut p,
            40 + HOLD_SETTLE_TICKS - 1,
            &w,
            at(0.1, 0.005),
            true,
            1,
        );
        assert_eq!(p.next[0], 0, "one tick short of the settle");
        right(&mut p, 40 + HOLD_SETTLE_TICKS, &w, at(0.1, 0.005), true, 1);
        assert_eq!(p.next[0], WAYPOINTS - 1);
        // Without the right arm in the embodiment, the left does not wait for it.
        let mut left_only = realised;
        left_only[13] = false;
        let mut q = WaypointPhase::default();
        q.advance(
            0,
            &typed(&w),
            &first,
            &at(0.0, 0.0),
            [false; 2],
            [0, 0],
            &left_only,
        );
        assert_eq!(q.next[0], WAYPOINTS - 1);
    }

    #[test]
    fn a_toggle_away_from_the_waypoints_finds_its_place_in_the_sequence() {
        let (w, first, realised) = (waypoints(), at(0.0, 0.0), [true; ACTION_DIM]);
        let mut p = WaypointPhase::default();
        // Closed far from the grasp, while heading above it: past the close.
        right(&mut p, 0, &w, at(0.0, 0.0), true, 1);
        assert_eq!(p.next[1], 3);
        // Closes and opens again between two calls: past the close (slot 2), then past the
        // first open waypoint after it (the release, 4), heading for the last command.
        let mut q = WaypointPhase::default();
        right(&mut q, 0, &w, at(0.0, 0.0), false, 2);
        assert_eq!(q.next[1], 5);
        // An arm the embodiment lacks stays at 0; a read-out of another length changes nothing.
        let mut right_only = realised;
        right_only[12] = false;
        let mut o = WaypointPhase::default();
        o.advance(
            0,
            &typed(&w),
            &first,
            &at(0.0, 0.0),
            [false; 2],
            [0, 0],
            &right_only,
        );
        assert_eq!(o.next[0], 0);
        // A read-out of another length is no waypoints at all.
        assert!(Waypoints::from_tensor(w[..10].to_vec()).is_err());
    }

    /// A chunk for the right arm: the hand at `x` (metres) in every row, at height 0, the
    /// right gripper commanded `grips[i]` (0 closed, 1 open) in row `i`.
    fn chunk(xs: &[f32], grips: &[f32]) -> Vec<[f32; ACTION_DIM]> {
        xs.iter()
            .zip(grips)
            .map(|(&x, &g)| {
                let mut a = at(x, 0.0);
                a[13] = g;
                a
            })
            .collect()
    }

    #[test]
    fn the_gripper_gate_toggles_only_at_the_waypoint_and_toward_its_state() {
        let (w, first, realised) = (waypoints(), at(0.0, 0.0), [true; ACTION_DIM]);
        // Heading for the close (slot 2, closed, at x 0.1, z 0).
        let p = WaypointPhase {
            next: [WAYPOINTS - 1, 2],
            ..WaypointPhase::default()
        };
        let right_grips = |c: &[[f32; ACTION_DIM]]| c.iter().map(|a| a[13]).collect::<Vec<_>>();
        // The flow closes 5 cm short of it: held open until the hand is within 3 cm.
        let mut c = chunk(&[0.05, 0.06, 0.075, 0.08], &[0.0; 4]);
        p.gate_grippers(&typed(&w), &first, [false; 2], &mut c, &realised);
        assert_eq!(right_grips(&c), [1.0, 1.0, 0.0, 0.0]);
        // The flow never closes; the hand stops at the waypoint: the gate closes there, from
        // the first row that has stopped, and keeps it closed.
        let mut c = chunk(&[0.07, 0.09, 0.1, 0.1, 0.1], &[1.0; 5]);
        p.gate_grippers(&typed(&w), &first, [false; 2], &mut c, &realised);
        assert_eq!(right_grips(&c), [1.0, 1.0, 1.0, 0.0, 0.0]);
        // Already closed (the close's state): the flow's open is not let through.
        let mut c = chunk(&[0.1, 0.1], &[1.0, 1.0]);
        p.gate_grippers(&typed(&w), &first, [false, true], &mut c, &realised);
        assert_eq!(right_grips(&c), [0.0, 0.0]);
        // Holding: no toggle at all, the flow's nor the gate's.
        let held = WaypointPhase {
            held_since: [None, Some(0)],
            ..p
        };
        let mut c = chunk(&[0.1, 0.1, 0.1], &[0.0, 0.0, 1.0]);
        held.gate_grippers(&typed(&w), &first, [false; 2], &mut c, &realised);
        assert_eq!(right_grips(&c), [1.0, 1.0, 1.0]);
        // An embodiment without the right gripper: untouched.
        let mut no_right = realised;
        no_right[13] = false;
        let mut c = chunk(&[0.05], &[0.0]);
        p.gate_grippers(&typed(&w), &first, [false; 2], &mut c, &no_right);
        assert_eq!(right_grips(&c), [0.0]);
    }

    #[test]
    fn a_hold_before_a_toggle_keeps_the_gripper_as_it_was_until_it_is_over() {
        let (mut w, first, realised) = (waypoints(), at(0.0, 0.0), [true; ACTION_DIM]);
        // The close (right slot 2) rests 20 ticks before it closes.
        w[HOLD_TICKS_AT + WAYPOINTS + 2] = -20.0 / HOLD_TICKS_UNIT;
        let mut p = WaypointPhase {
            next: [WAYPOINTS - 1, 2],
            ..WaypointPhase::default()
        };
        let grips = |c: &[[f32; ACTION_DIM]]| c.iter().map(|a| a[13]).collect::<Vec<_>>();
        // On the way, 2.5 cm short: the flow's close is not let through (the hold comes first).
        let mut c = chunk(&[0.075, 0.075], &[0.0, 0.0]);
        p.gate_grippers(&typed(&w), &first, [false; 2], &mut c, &realised);
        assert_eq!(grips(&c), [1.0, 1.0]);
        // Arrived, open, at tick 8: holding, still heading for the close.
        right(&mut p, 8, &w, at(0.1, 0.005), false, 0);
        assert_eq!(p.next[1], 2);
        let mut c = chunk(&[0.1, 0.1, 0.1], &[0.0, 0.0, 0.0]);
        p.gate_grippers(&typed(&w), &first, [false; 2], &mut c, &realised);
        assert_eq!(grips(&c), [1.0, 1.0, 1.0], "held open");
        right(&mut p, 24, &w, at(0.1, 0.005), false, 0);
        assert!(p.held_since[1].is_some(), "16 of 20 ticks");
        // Over: the phase stays at the close, and the gate closes for the flow where it
        // stops.
        right(&mut p, 28, &w, at(0.1, 0.005), false, 0);
        assert_eq!((p.next[1], p.held_since[1]), (2, None));
        let mut c = chunk(&[0.1, 0.1, 0.1], &[1.0, 1.0, 1.0]);
        p.gate_grippers(&typed(&w), &first, [false; 2], &mut c, &realised);
        assert_eq!(grips(&c), [1.0, 0.0, 0.0]);
        // It does not hold again at the same waypoint; the close moves the phase past it
        // without a hold after it.
        right(&mut p, 32, &w, at(0.1, 0.005), false, 0);
        assert_eq!(p.held_since[1], None);
        right(&mut p, 36, &w, at(0.1, 0.005), true, 1);
        assert_eq!((p.next[1], p.held_since[1]), (3, None));
    }
}
