//! [`Episode`]: what a policy remembers of the episode it acts in — the first frame's images
//! (a keyframes' read-out reads them), the states so far (a policy's past motions), each arm's
//! gripper toggles by its own commands, and its waypoint phase. A policy's weights are shared
//! and may be swapped mid-episode; the episode is the control loop's (or a user's), so
//! [`Episode::act`] takes the policy it asks. Start one with [`Episode::new`] at the first
//! state, call [`Episode::act`] to plan and [`Episode::executed`] for every action executed.

use joyra_model::action_space::{Embodiment, ACTION_DIM};
use joyra_model::tokens::ImageInput;
use joyra_sampler::keyposes::{KEYFRAME_CLOSED_BELOW, KEYPOSE_ARMS};

use super::policy::{Policy, PolicyError, PolicyObservation, PolicyOutput};
use super::waypoint_phase::WaypointPhase;

/// Each arm's gripper toggles so far in an episode (left, right): its commanded opening
/// crossing [`KEYFRAME_CLOSED_BELOW`], counted from the opening at the episode's start. The
/// phase of the task the policy is in, by its own commands: the keyframe it heads for next is
/// the one of that index (`joyra_sampler::keyposes::episode_keyframes`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct GripperPhase {
    closed: [bool; 2],
    /// Toggles per arm.
    pub toggles: [usize; 2],
}

impl GripperPhase {
    /// At an episode's start, from its state.
    pub fn new(start: &[f32; ACTION_DIM]) -> GripperPhase {
        GripperPhase {
            closed: KEYPOSE_ARMS.map(|(_, g)| start[g] < KEYFRAME_CLOSED_BELOW),
            toggles: [0, 0],
        }
    }

    /// Whether each gripper (left, right) is commanded closed now.
    pub fn closed(&self) -> [bool; 2] {
        self.closed
    }

    /// `action` is about to be executed.
    pub fn observe(&mut self, action: &[f32; ACTION_DIM]) {
        for (arm, (_, g)) in KEYPOSE_ARMS.iter().enumerate() {
            let c = action[*g] < KEYFRAME_CLOSED_BELOW;
            if c != self.closed[arm] {
                self.closed[arm] = c;
                self.toggles[arm] += 1;
            }
        }
    }
}

/// What a caller hands [`Episode::act`] at a tick: the cameras (head first), the unified state
/// in physical units, the instruction.
#[derive(Debug, Clone, Copy)]
pub struct Observation<'a> {
    /// One RGB8 image per camera.
    pub images: &'a [ImageInput<'a>],
    /// Unified state, physical units.
    pub state: &'a [f32; ACTION_DIM],
    /// The task's instruction.
    pub instruction: &'a str,
}

/// One camera image, owned (the first frame's, kept for the episode).
#[derive(Debug, Clone)]
struct OwnedImage {
    width: u32,
    height: u32,
    rgb: Vec<u8>,
}

/// A policy's episode. See the module doc.
#[derive(Debug, Clone)]
pub struct Episode {
    first: Option<Vec<OwnedImage>>,
    history: Vec<[f32; ACTION_DIM]>,
    grippers: GripperPhase,
    waypoints: WaypointPhase,
}

impl Episode {
    /// An episode starting at `start` (its grippers' opening is where toggles count from).
    pub fn new(start: &[f32; ACTION_DIM]) -> Episode {
        Episode {
            first: None,
            history: Vec::new(),
            grippers: GripperPhase::new(start),
            waypoints: WaypointPhase::default(),
        }
    }

    /// Each arm's gripper toggles so far and their commanded state.
    pub fn grippers(&self) -> &GripperPhase {
        &self.grippers
    }

    /// The states of the ticks executed so far, oldest first.
    pub fn history(&self) -> &[[f32; ACTION_DIM]] {
        &self.history
    }

    /// Plans a chunk with `policy` from `obs`: the first call's images are the episode's first
    /// frame. `oracle_keypose` is evaluation's diagnostic (`PolicyObservation::oracle_keypose`);
    /// `None` everywhere else.
    pub fn act(
        &mut self,
        policy: &mut Policy,
        obs: &Observation<'_>,
        embodiment: Embodiment,
        noise_seed: u64,
        oracle_keypose: Option<[f32; 6]>,
    ) -> Result<PolicyOutput, PolicyError> {
        let first = self.first.get_or_insert_with(|| {
            obs.images
                .iter()
                .map(|i| OwnedImage {
                    width: i.width,
                    height: i.height,
                    rgb: i.rgb.to_vec(),
                })
                .collect()
        });
        let first_images: Vec<ImageInput> = first
            .iter()
            .map(|i| ImageInput {
                width: i.width,
                height: i.height,
                rgb: &i.rgb,
            })
            .collect();
        let pobs = PolicyObservation {
            images: obs.images,
            state: obs.state,
            history: &self.history,
            instruction: obs.instruction,
            first_images: Some(&first_images),
            gripper_toggles: self.grippers.toggles,
            gripper_closed: self.grippers.closed(),
            waypoint_phase: self.waypoints,
            oracle_keypose,
        };
        let out = policy.act(&pobs, embodiment, noise_seed)?;
        self.waypoints = out.waypoint_phase;
        Ok(out)
    }

    /// `action` is executed from `state`, this tick's.
    pub fn executed(&mut self, state: &[f32; ACTION_DIM], action: &[f32; ACTION_DIM]) {
        self.history.push(*state);
        self.grippers.observe(action);
    }
}
