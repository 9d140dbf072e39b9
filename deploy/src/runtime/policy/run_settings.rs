//! [`RunSettings`]: how a deployed policy runs, written beside its weights at export
//! (`run_settings.json`) and read by `joyra policy eval` and `joyra robot` when their
//! command lines do not say otherwise. Training never reads them, so a trained checkpoint can
//! be exported with other settings without retraining.

use serde::{Deserialize, Serialize};

/// A policy export's run settings; every field absent means the runtime's default.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunSettings {
    /// Actions of each chunk executed before planning again (LeRobot's `n_action_steps`);
    /// absent: [`super::DEFAULT_REPLAN_EVERY`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub n_action_steps: Option<usize>,
    /// The flow's starting-noise scale (1 samples the learned distribution of chunks, 0 takes
    /// its centre); absent: 1.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub noise_scale: Option<f32>,
    /// Gate the chunk's gripper commands by the waypoints' read-out (a toggle only toward the
    /// next waypoint's state and only at it; `super::super::waypoint_phase`). Needs a model
    /// with `readouts.pixel_ridge.waypoints`; absent: off.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub gripper_gate: bool,
}

impl RunSettings {
    /// Refuses values no runtime can run, naming the field.
    pub fn validate(&self) -> Result<(), String> {
        if self.n_action_steps == Some(0) {
            return Err("n_action_steps: must be at least 1".into());
        }
        if let Some(s) = self.noise_scale {
            if !(s.is_finite() && s >= 0.0) {
                return Err(format!("noise_scale: {s} must be finite and >= 0"));
            }
        }
        Ok(())
    }
}
