//! [`KeyframeAdapter`]: the keyframe/waypoint logic of a policy with a keyframes' read-out
//! (`readouts.pixel_ridge.keyframes`), one adapter behind [`PlanAdapter`]: before inference it
//! reads the episode's first frame once and hands the expert the next keyframe (or waypoint)
//! of each arm's phase, advancing the waypoint phase ([`WaypointPhase`]); after it, with the
//! gripper gate on, it rewrites the chunk's gripper commands. A policy without the read-out has
//! no adapter and runs the paper's model alone.

use joyra_model::action_space::{Embodiment, ACTION_DIM};
use joyra_model::readouts::labels::{
    arm_realised, turn_only, KeyframeReadout, Waypoints, KEYPOSE_ARMS, KEYPOSE_SCALE_M,
    KEY_ROTATION_DIMS,
};
use joyra_model::tokens::{resize_to_chw, ImageInput};
use joyra_model::vla::Vla;

use super::episode::PolicyObservation;
use super::policy_error::PolicyError;
use super::waypoint_phase::WaypointPhase;

/// What a policy's hand-written parts do around the model's inference.
pub trait PlanAdapter {
    /// What it gives the expert for `obs` (the next keypose of each arm and its rotation) and
    /// keeps for [`PlanAdapter::after`]; `None`: nothing, the model runs as it is.
    fn before(
        &self,
        vla: &Vla,
        obs: &PolicyObservation<'_>,
        embodiment: Embodiment,
    ) -> Result<Option<KeyframeTargets>, PolicyError>;
    /// Rewrites the planned chunk (`actions`, physical units) given what `before` found.
    fn after(
        &self,
        targets: &KeyframeTargets,
        obs: &PolicyObservation<'_>,
        actions: &mut [[f32; ACTION_DIM]],
        embodiment: Embodiment,
    );
}

/// The keyframes' read-out's adapter. See the module doc.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct KeyframeAdapter {
    /// Gate the chunk's gripper commands by the waypoints (the export's run settings).
    pub gripper_gate: bool,
}

/// The keyframes' read-out of an episode's first frame (`first`, one image per camera, head
/// first), typed by what it reads (`joyra_model::readouts::labels`): keyframes (with rotations
/// or not) or waypoints, offsets from the first state; `None` for a policy without the read-out.
pub fn read_first_frame(
    vla: &Vla,
    first: &[ImageInput<'_>],
) -> Result<Option<KeyframeReadout>, PolicyError> {
    let cfg = vla.config();
    if cfg.readouts.pixel_ridge.keyframes == 0 {
        return Ok(None);
    }
    if first.len() < cfg.backbone.n_cameras {
        return Err(PolicyError::Observation(format!(
            "{} first-frame images, the policy needs {}",
            first.len(),
            cfg.backbone.n_cameras
        )));
    }
    let images = first[..cfg.backbone.n_cameras]
        .iter()
        .enumerate()
        .map(|(i, im)| resize_to_chw(i, im, cfg.backbone.image_size))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(vla.keyframe_prediction(&images)?)
}

/// A position read from the first frame (`p`, offset from the first state `s0` in units of
/// [`KEYPOSE_SCALE_M`]) as the offset from `state`, into `out[..3]`; `xyz` its unified dims.
fn seen_from(
    out: &mut [f32],
    xyz: &std::ops::Range<usize>,
    p: [f32; 3],
    s0: &[f32; ACTION_DIM],
    state: &[f32; ACTION_DIM],
) {
    for (j, d) in xyz.clone().enumerate() {
        out[j] = p[j] + (s0[d] - state[d]) / KEYPOSE_SCALE_M;
    }
}

impl PlanAdapter for KeyframeAdapter {
    /// Each arm's next keypose from the keyframes' read-out of the episode's first frame: the
    /// keyframe of the arm's phase (`obs.gripper_toggles`; the last slot once past them) or,
    /// for a read-out of waypoints, the waypoint of its phase advanced by
    /// [`WaypointPhase::advance`]; as the offset from the current state in units of 10 cm, 0
    /// for an arm the embodiment does not realise, with its rotation where the read-out has
    /// them. `None` for an observation without the first frame.
    fn before(
        &self,
        vla: &Vla,
        obs: &PolicyObservation<'_>,
        embodiment: Embodiment,
    ) -> Result<Option<KeyframeTargets>, PolicyError> {
        let Some(first) = obs.first_images else {
            return Ok(None);
        };
        let Some(kf) = read_first_frame(vla, first)? else {
            return Ok(None);
        };
        // The episode's first state: the oldest of the history, else this one.
        let s0 = obs.history.first().unwrap_or(obs.state);
        let realised = embodiment.mask();
        let mut out = vec![0.0f32; KEYPOSE_ARMS.len() * 3];
        let kf = match kf {
            KeyframeReadout::Waypoints(w) => w,
            KeyframeReadout::Keyframes(k) => {
                let mut rot = vec![0.0f32; if k.has_rotations() { out.len() } else { 0 }];
                for (arm, (xyz, _)) in KEYPOSE_ARMS.iter().enumerate() {
                    if !arm_realised(&realised[..], arm) {
                        continue;
                    }
                    let n = obs.gripper_toggles[arm];
                    seen_from(&mut out[arm * 3..], xyz, k.position(arm, n), s0, obs.state);
                    if let Some(r) = k.rotation(arm, n) {
                        for (j, d) in KEY_ROTATION_DIMS[arm].clone().enumerate() {
                            rot[arm * 3 + j] = r[j] + s0[d] - obs.state[d];
                        }
                    }
                }
                return Ok(Some(KeyframeTargets {
                    xyz: out,
                    rotation: rot,
                    phase: obs.waypoint_phase,
                    waypoints: None,
                }));
            }
        };
        let mut phase = obs.waypoint_phase;
        phase.advance(
            obs.history.len(),
            &kf,
            s0,
            obs.state,
            obs.gripper_closed,
            obs.gripper_toggles,
            &realised[..],
        );
        let mut rot = vec![0.0f32; out.len()];
        for (arm, (xyz, _)) in KEYPOSE_ARMS.iter().enumerate() {
            if !arm_realised(&realised[..], arm) {
                continue;
            }
            let k = phase.next[arm];
            seen_from(&mut out[arm * 3..], xyz, kf.position(arm, k), s0, obs.state);
            // Only a waypoint that only turns the hand hands the prior its rotation, as in
            // training (`joyra_sampler::waypoints::next_waypoints`).
            if !turn_only(&kf.positions(arm), k, [0.0; 3], KEYPOSE_SCALE_M) {
                continue;
            }
            let r = kf.rotation(arm, k);
            for (j, d) in KEY_ROTATION_DIMS[arm].clone().enumerate() {
                if realised[d] {
                    rot[arm * 3 + j] = r[j] + s0[d] - obs.state[d];
                }
            }
        }
        Ok(Some(KeyframeTargets {
            xyz: out,
            rotation: rot,
            phase,
            waypoints: Some(kf),
        }))
    }

    /// With the gripper gate on and a read-out of waypoints: each arm toggles only toward its
    /// phase's waypoint's state and only at it ([`WaypointPhase::gate_grippers`]).
    fn after(
        &self,
        targets: &KeyframeTargets,
        obs: &PolicyObservation<'_>,
        actions: &mut [[f32; ACTION_DIM]],
        embodiment: Embodiment,
    ) {
        if let (true, Some(w)) = (self.gripper_gate, &targets.waypoints) {
            let first = obs.history.first().unwrap_or(obs.state);
            targets.phase.gate_grippers(
                w,
                first,
                obs.gripper_closed,
                actions,
                &embodiment.mask()[..],
            );
        }
    }
}

/// What the keyframes' read-out gives the expert and the runtime at one call.
#[derive(Debug, Clone)]
pub struct KeyframeTargets {
    /// Each arm's next keypose (xyz offsets from the state, units of 10 cm).
    pub xyz: Vec<f32>,
    /// Its rotation (axis-angle offsets, radians; empty when the read-out has none).
    pub rotation: Vec<f32>,
    /// The waypoint phase they were read at.
    pub phase: WaypointPhase,
    /// The read-out's waypoints (offsets from the first state) where it reads waypoints.
    pub waypoints: Option<Waypoints>,
}
