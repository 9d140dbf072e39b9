//! The model's input: one [`Example`] per sample, already tokenized and normalised. The
//! tokenizers (`crate::tokens`) build it from raw samples; the model (`crate::vla`) consumes it.
//! Nothing here knows about files or sources.

/// One training or inference example, in the model's own terms.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Example {
    /// One image per camera view, each `3 × image_size × image_size` f32, CHW, scaled to [-1, 1].
    pub images: Vec<Vec<f32>>,
    /// Prefix tokens (the instruction, and for VQA the question), ids in the joint vocabulary.
    /// Images and prefix attend to each other bidirectionally.
    pub prefix_tokens: Vec<u32>,
    /// Output tokens, causal, trained by next-token prediction: the subtask text, then (stage 1)
    /// FAST action tokens, or a VQA answer. Starts with BOS and ends with EOS where the
    /// tokenizer says so.
    pub target_tokens: Vec<u32>,
    /// NLL weight per entry of `target_tokens` (the loss mask M): 1.0 counts, 0.0 does not.
    pub target_mask: Vec<f32>,
    /// How many leading `target_tokens` (the subtask text) the action expert may see; FAST
    /// tokens after them are never visible to the expert.
    pub expert_visible_targets: usize,
    /// State s_t, normalised, `ACTION_DIM` values.
    pub state: Vec<f32>,
    /// Normalised action chunk a_{t:t+H}, `H × ACTION_DIM`, row-major; empty when the sample
    /// has no actions (web VQA), in which case no flow-matching loss is taken.
    pub actions: Vec<f32>,
    /// Flow-matching mask, same shape as `actions`: 1.0 where the dimension is realised by the
    /// embodiment AND the step lies inside the episode, else 0.0.
    pub action_mask: Vec<f32>,
    /// The next keypose of each arm (left xyz, right xyz offsets from the state, in units of
    /// 10 cm; the sampler's `next_keyposes`), the target of the auxiliary keypose head
    /// (`ModelConfig::keypose_weight`); empty when the sample has none, or `KEYPOSE_DIM` values.
    pub keypose: Vec<f32>,
    /// Same shape as `keypose`: 1.0 where the arm has a labelled keypose.
    pub keypose_mask: Vec<f32>,
    /// The episode's keyframes seen from this frame (`KEYFRAME_DIM` values: each arm's
    /// grasp and release poses in order, offsets from the state in units of 10 cm; the
    /// sampler's `episode_keyframes`): the label of the keyframes' read-out
    /// (`ModelConfig::keyframe_ridge`), fitted on first frames; empty when the example has none.
    pub keyframes: Vec<f32>,
    /// The keypose prior (`crate::readouts::action_prior`, `ModelConfig::keypose_prior_m_per_step`):
    /// the chunk a glide toward the next keypose would be, normalised as `actions`; the flow
    /// models `actions` less it, and inference adds it back. Empty without the prior.
    pub action_prior: Vec<f32>,
    /// The rotation of each arm's next keypose (left, right axis-angle, radians, offsets from
    /// the state's; the sampler's `next_key_rotations`), for the keypose prior's rotations
    /// (`ModelConfig::keypose_prior_rad_per_step`); empty without.
    pub keypose_rotation: Vec<f32>,
}

/// Values of [`Example::keypose`]: xyz of the left and the right arm.
pub const KEYPOSE_DIM: usize = 6;

/// The unit of `Example::keypose` and `Example::keyframes`, metres (the sampler's
/// `KEYPOSE_SCALE_M`).
pub const KEYPOSE_UNIT_M: f32 = 0.1;

/// Keyframe slots per arm of [`Example::keyframes`] (the sampler's `KEYFRAMES`).
pub const KEYFRAMES: usize = 12;

/// Values of [`Example::keyframes`]: `2 arms × KEYFRAMES × xyz`, layout `[arm][k][xyz]`.
pub const KEYFRAME_DIM: usize = 2 * KEYFRAMES * 3;

/// Waypoint slots per arm of [`Example::keyframes`] with `ModelConfig::keyframe_waypoints` (the
/// sampler's `waypoints`: every corner of the commanded pose and every gripper toggle; Croissant
/// Toasting's right arm has the most, 30).
pub const WAYPOINTS: usize = 32;

/// Values of [`Example::keyframes`] with `ModelConfig::keyframe_waypoints`: `2 arms × WAYPOINTS`
/// × (xyz, axis-angle, closedness, hold ticks, hold sync), laid out as the positions
/// `[arm][k][xyz]`, the rotations `[arm][k][axis]`, the closedness `[arm][k]`, then the holds'
/// two values `[arm][k]` each (the sampler's `waypoints`: how long the hand rests at the
/// waypoint, or which waypoint of the other arm it waits for).
pub const WAYPOINT_DIM: usize = 2 * WAYPOINTS * 9;
