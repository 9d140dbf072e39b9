//! [`Episode`]: what a policy remembers of the episode it acts in — the first frame's images
//! (a keyframes' read-out reads them), the states so far (a policy's past motions), each arm's
//! gripper toggles by its own commands, and its waypoint phase — and the types a policy plans
//! from and answers with ([`PolicyObservation`], [`PolicyOutput`]). A [`super::policy::Policy`]
//! keeps one for `Policy::act`; the robot's control loop keeps its own, since it may swap the
//! policy mid-episode: [`Episode::new`] at the first state, [`Episode::observation`] for the
//! policy's `plan`, [`Episode::planned`] with its answer, [`Episode::executed`] for every
//! action executed.

use joyra_model::action_space::ACTION_DIM;
use joyra_model::readouts::labels::{KEYFRAME_CLOSED_BELOW, KEYPOSE_ARMS};
use joyra_model::tokens::ImageInput;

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

/// What the policy sees at a tick: one RGB8 image per camera (head first), the unified state
/// in physical units, the instruction.
#[derive(Debug, Clone, Copy)]
pub struct PolicyObservation<'a> {
    /// One image per camera.
    pub images: &'a [ImageInput<'a>],
    /// Unified state, physical units, [`ACTION_DIM`] values.
    pub state: &'a [f32; ACTION_DIM],
    /// The states of this episode's earlier ticks, oldest first (empty at its first tick).
    /// A policy with `state_history` takes `s_{t − j·stride}` from it, the first one where
    /// the episode is younger than that, as training does.
    pub history: &'a [[f32; ACTION_DIM]],
    /// The task's instruction.
    pub instruction: &'a str,
    /// The images of the episode's first frame (one per camera), for a policy with a
    /// keyframes' read-out (`ModelConfig::keyframe_ridge`); `None` where the caller has none
    /// (the policy then falls back to its pixel read-out).
    pub first_images: Option<&'a [ImageInput<'a>]>,
    /// Each arm's gripper toggles so far this episode, left and right
    /// ([`GripperPhase`]): the keyframe each arm heads for next.
    pub gripper_toggles: [usize; 2],
    /// Whether each gripper (left, right) is commanded closed now (the same count's state).
    pub gripper_closed: [bool; 2],
    /// Each arm's waypoint phase as the last call left it ([`PolicyOutput::waypoint_phase`];
    /// the default at an episode's start), for a policy that reads waypoints
    /// (`ModelConfig::keyframe_waypoints`); others ignore it. Its holds count ticks as the
    /// length of `history`.
    pub waypoint_phase: WaypointPhase,
    /// The keypose oracle's label ([`crate::eval::keypose_oracle`], evaluation's diagnostic only):
    /// given, a policy with a pixel read-out hands it to its expert in place of its own
    /// next keypose. `None` everywhere else.
    pub oracle_keypose: Option<[f32; 6]>,
}

/// What the policy answers.
#[derive(Debug, Clone, PartialEq)]
pub struct PolicyOutput {
    /// The generated subtask text.
    pub subtask: String,
    /// The action chunk, `horizon` unified actions in physical units (unrealised dims 0).
    pub actions: Vec<[f32; ACTION_DIM]>,
    /// Where the policy's keypose head says each arm grasps or releases next (left, right;
    /// xyz in metres, the unified vector's frame), for a policy trained with the head; a
    /// diagnostic (`Inference::keypose`), the actions do not depend on it.
    pub keypose: Option<[[f32; 3]; 2]>,
    /// The next keypose the policy's own read-outs give (each arm's, as the offset from its
    /// state, units of 10 cm, left xyz then right): the keyframes' read-out's for the arm's
    /// phase where the policy has one and the first frame was given
    /// ([`Policy::keyframe_keypose`]), else the pixel read-out's (`Inference::readout`);
    /// reported whether or not the oracle replaced it; a diagnostic.
    pub readout: Option<Vec<f32>>,
    /// The waypoint phase after this call ([`WaypointPhase::advance`] from the observation's),
    /// to hand back with the next observation; the observation's own for other policies.
    pub waypoint_phase: WaypointPhase,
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

    /// Keep `obs`'s images as the episode's first frame, if none is kept yet.
    pub fn keep_first_frame(&mut self, obs: &Observation<'_>) {
        self.first.get_or_insert_with(|| {
            obs.images
                .iter()
                .map(|i| OwnedImage {
                    width: i.width,
                    height: i.height,
                    rgb: i.rgb.to_vec(),
                })
                .collect()
        });
    }

    /// The episode's first frame as the policy takes it (empty before
    /// [`Episode::keep_first_frame`]).
    pub fn first_frame(&self) -> Vec<ImageInput<'_>> {
        self.first
            .iter()
            .flatten()
            .map(|i| ImageInput {
                width: i.width,
                height: i.height,
                rgb: &i.rgb,
            })
            .collect()
    }

    /// What the policy sees at this tick: `obs` and the episode so far (`first`: from
    /// [`Episode::first_frame`]). `oracle_keypose` is evaluation's diagnostic
    /// (`PolicyObservation::oracle_keypose`); `None` everywhere else.
    pub fn observation<'a>(
        &'a self,
        obs: &Observation<'a>,
        first: &'a [ImageInput<'a>],
        oracle_keypose: Option<[f32; 6]>,
    ) -> PolicyObservation<'a> {
        PolicyObservation {
            images: obs.images,
            state: obs.state,
            history: &self.history,
            instruction: obs.instruction,
            first_images: Some(first),
            gripper_toggles: self.grippers.toggles,
            gripper_closed: self.grippers.closed(),
            waypoint_phase: self.waypoints,
            oracle_keypose,
        }
    }

    /// The policy planned `out` from this episode's observation: keep its waypoint phase.
    pub fn planned(&mut self, out: &PolicyOutput) {
        self.waypoints = out.waypoint_phase;
    }

    /// `action` is executed from `state`, this tick's.
    pub fn executed(&mut self, state: &[f32; ACTION_DIM], action: &[f32; ACTION_DIM]) {
        self.history.push(*state);
        self.grippers.observe(action);
    }
}
