//! [`ModelConfig`]: every size of the policy in one serde struct, with the named configs
//! `tiny` (tests: a train step on a micro-batch of 8 well under a second on one core), `small`
//! (learns the simulated tasks on a laptop: 64×64 images, a few M parameters) and `base`
//! (benchmarks, clusters). Unknown keys are refused when deserialising. `vocab_size` is the
//! joint vocabulary (text + location + FAST), set by the tokenizers through
//! [`ModelConfig::with_vocab_size`].

use crate::action_space::ACTION_DIM;
use crate::error::ModelError;

/// Fewest frames one ridge of the fitted pixel read-out takes: every eighth is held out to choose λ.
pub const MIN_FIT_FRAMES: usize = 16;

/// The model's sizes. See the module doc; every field is documented with its role.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// The config's name (`tiny`, `small`, `base`, or a custom one).
    pub name: String,
    /// Side of each square camera image, pixels.
    pub image_size: usize,
    /// Camera views per observation (each gets its own patch positions).
    pub n_cameras: usize,
    /// Side of a square image patch, pixels (`image_size` must be a multiple).
    pub patch_size: usize,
    /// Backbone width.
    pub d_model: usize,
    /// Backbone transformer blocks.
    pub n_layers: usize,
    /// Backbone attention heads (`d_model` must be a multiple).
    pub n_heads: usize,
    /// Backbone MLP hidden width.
    pub d_ff: usize,
    /// Joint vocabulary size (text + location + FAST), set by the tokenizers.
    pub vocab_size: usize,
    /// Most prefix tokens (instruction, question) per example.
    pub max_prefix_tokens: usize,
    /// Most target tokens (subtask text, FAST tokens, answers) per example.
    pub max_target_tokens: usize,
    /// Action chunk length H (steps).
    pub horizon: usize,
    /// Action expert width.
    pub expert_d_model: usize,
    /// Time-aware Perceiver blocks of the expert.
    pub expert_layers: usize,
    /// Expert attention heads (`expert_d_model` must be a multiple).
    pub expert_heads: usize,
    /// Expert MLP hidden width.
    pub expert_d_ff: usize,
    /// Learned future query tokens f_future.
    pub n_future_tokens: usize,
    /// Width of the sinusoidal embedding of τ (even).
    pub time_embed_dim: usize,
    /// Euler steps at inference (paper/openpi: 10).
    pub flow_steps: usize,
    /// Epsilon of every norm.
    pub norm_eps: f32,
    /// Standard deviation of the normal init of matrices and embeddings.
    pub init_std: f32,
    /// τ law: s ~ Beta(`tau_beta_a`, 1), τ = `tau_max`·(1 − s); with a = 1.5 the density
    /// of τ is ∝ (1 − τ/τ_max)^0.5, most weight near τ = 0, the noise end.
    pub tau_beta_a: f32,
    /// Largest τ sampled in training (keeps τ = 1, pure data, out as openpi does).
    pub tau_max: f32,
    /// Whether the policy states its subtask before acting (the paper's inference: text,
    /// then the chunk conditioned on it). A policy never trained on text (post-training
    /// only: no NLL stage) is built without it, so that training and inference show the
    /// expert the same context: `[BOS, SEP]` in place of `[BOS, subtask…, SEP]`, nothing
    /// decoded. Absent in older configs: true.
    #[serde(default = "yes")]
    pub subtask_text: bool,
    /// (τ, noise) draws per example in a flow loss: the backbone's context is computed once
    /// and the (cheap) expert is trained on `flow_samples` noisy versions of the chunk, so one
    /// backbone forward gives the expert that many targets (the flow loss is their mean).
    /// Inference is unaffected. Absent in older configs: 1 (the paper's one draw).
    #[serde(default = "one")]
    pub flow_samples: usize,
    /// Whether relative arm-pose actions are normalised with the statistics of each chunk
    /// step alone (`crate::normalize::EmbodimentStats::action_steps`) rather than pooled over
    /// the chunk: the first actions, the ones executed before a re-plan, then get their own
    /// range (see the normalize module). The statistics travel with the policy, so the
    /// runtime needs no flag. Absent in older configs: false (pooled, openpi's form).
    #[serde(default)]
    pub per_step_action_stats: bool,
    /// Past states the expert sees besides `s_t`, as motions: feature `j` (1..=n) is
    /// `s_t − s_{t − j·state_history_stride}` normalised as a relative chunk row of the same
    /// span ([`crate::normalize::NormStats::encode_state`]). One frame shows where the hand is,
    /// not where it is going; a policy without them averages the speeds of every demo that
    /// passed the same spot (LeRobot's `n_obs_steps` gives diffusion policy the same).
    /// Absent in older configs: 0 (the state alone).
    #[serde(default)]
    pub state_history: usize,
    /// Ticks between the past states of `state_history`. Absent in older configs: 4.
    #[serde(default = "four")]
    pub state_history_stride: usize,
    /// Whether the backbone's position table starts at fixed sin-cos values (MAE's 2-D
    /// sin-cos for the image patches: camera, row and column each get a share of the width;
    /// 1-D for the tokens after them) instead of Normal(0, init_std²). The table stays a
    /// learned parameter; only its start changes. A from-scratch ViT's learned positions
    /// know nothing of the patch grid, so where an object is in the image (what a grasp
    /// needs) has to be learned before it can be used. Absent in older configs: false.
    #[serde(default)]
    pub sincos_positions: bool,
    /// Whether the expert sees the robot's state `s_t` (and its `state_history` motions).
    /// Off, its state token is fed zeros, so where the hand is relative to the objects must
    /// be read from the cameras; actions stay relative to `s_t` (the runtime adds it back), so
    /// nothing else changes. A policy that can fit the demonstrations from the state alone
    /// may never learn to look (`openloop --blind` shows whether it does). Absent in older
    /// configs: true.
    #[serde(default = "yes")]
    pub proprioception: bool,
    /// Spatial-softmax keypoints per camera added to the expert's state token (0: none).
    /// Keypoint `k` of a camera is `Σ_i softmax_i(w_k · z_i) · (x_i, y_i)` over that camera's
    /// patch rows `z_i` of the backbone, `(x_i, y_i)` the patch centre in [−1, 1]: the expected
    /// image position of what `w_k` responds to (robomimic's and diffusion policy's
    /// SpatialSoftmax, on ViT patches). Attention pooling alone starts at a saddle for
    /// *where* something is (content and position must interact before either helps; the
    /// ignored test `the_chunk_can_be_learned_from_where_the_images_show_something`), while
    /// here the gradient of `w_k` is first-order from step 0. Absent in older configs: 0.
    #[serde(default)]
    pub keypoints: usize,
    /// Frames of the first stage's data that a ridge regression from the raw pixels to the
    /// next keypose is fitted on, in closed form, before the first step; its prediction, held
    /// fixed, is added to the expert's state token through a trained projection (0: none;
    /// `pixel_ridge`). Absent in older configs: 0.
    #[serde(default)]
    pub pixel_ridge: usize,
    /// Groups of frames, by what the cameras show, that the fitted pixel read-out fits one
    /// ridge each for (k-means on the pixels; `pixel_ridge`). Absent in older configs: 1.
    #[serde(default = "one")]
    pub pixel_ridge_clusters: usize,
    /// How the fitted pixel read-out groups frames: by k-means on the pixels, or by the task
    /// each frame shows (then a linear router picks the task from the pixels at run time;
    /// `pixel_ridge`). Absent in older configs: pixels.
    #[serde(default)]
    pub pixel_ridge_route: RidgeRoute,
    /// Episodes whose first frames a second fitted read-out is fitted on, before the first
    /// step, grouped as the pixel read-out is: from the first frame's pixels to every pose
    /// each arm will grasp or release at (`Example::keyframes`; `pixel_ridge::Target`).
    /// In an Easy scene nothing moves until a hand takes it, so the first frame, where the
    /// arm is at rest as in every demonstration, says where the whole task goes; at run time
    /// the policy reads it once per episode and hands the expert the keyframe of each arm's
    /// phase (its gripper toggles so far) in place of the pixel read-out's next keypose,
    /// which drifts once the policy's arm is where no demonstration's was.
    /// Needs `pixel_ridge` (its projection carries the keypose to the expert). Absent in
    /// older configs: 0.
    #[serde(default)]
    pub keyframe_ridge: usize,
    /// What the expert is given through the pixel read-out's projection in training: `None`,
    /// the read-out's own prediction; `Some(σ)`, the example's next-keypose label
    /// plus Gaussian noise of σ metres per coordinate (seeded per example, as the flow's
    /// noise), which is what the keyframes' read-out gives it at run time, off by its error
    /// (about half a centimetre on held-out first frames) and not by the pixel
    /// read-out's drift. Inference is unchanged. Needs `pixel_ridge`. Absent in older
    /// configs: none.
    #[serde(default)]
    pub ridge_input_label_noise_m: Option<f32>,
    /// The keypose prior's speed, metres per tick (`action_prior`): the flow models the
    /// action chunk less a straight glide of each hand toward the next keypose the expert is
    /// given (the label in training, the keyframes' or pixel read-out's at run time), so near
    /// a grasp the expert's target is a residual near zero instead of an offset it must copy
    /// from its input. Needs `pixel_ridge` (the keypose at run time). Absent in
    /// older configs: no prior.
    #[serde(default)]
    pub keypose_prior_m_per_step: Option<f32>,
    /// The keypose prior's rotation rate, radians per tick: the prior also turns each hand
    /// toward the rotation of its next keypose (the label's in training, the keyframes' at run
    /// time, which then read each keyframe's rotation too: `pixel_ridge::Target::KeyframePoses`).
    /// Needs `keypose_prior_m_per_step` and `keyframe_ridge`. Absent in older configs: the
    /// prior has no rotations.
    #[serde(default)]
    pub keypose_prior_rad_per_step: Option<f32>,
    /// Keyposes at waypoints (`joyra_sampler::waypoints`): the next keypose the expert is
    /// given, the prior glides to and the keyframes' read-out reads is the next corner of the
    /// demonstration's commanded pose or gripper toggle, not only the next toggle, so the prior
    /// follows the pour, the tilt, the hover; the read-out also reads each
    /// waypoint's rotation and closedness, and the policy advances each arm's phase when its hand
    /// arrives at the waypoint with the gripper as it is there (`deploy`'s `WaypointPhase`).
    /// With `keypose_prior_rad_per_step` the prior turns the hands toward each waypoint's
    /// rotation too. Needs `keyframe_ridge` and `keypose_prior_m_per_step`. Absent in older
    /// configs: false.
    #[serde(default)]
    pub keyframe_waypoints: bool,
    /// Weight of the auxiliary keypose loss (0: no head). A small MLP reads the keypoint token
    /// and the state and regresses each arm's next keypose (`Example::keypose`: where the
    /// demonstration next grasps or releases, as an offset from the hand), and its masked MSE
    /// is added to the flow loss times this weight. The flow learns *where* only through
    /// chunks whose far end is also *when*; the keypose is where alone, one dense target per
    /// frame, which gives the keypoints a direct reason to find the object. Needs `keypoints`,
    /// `pixel_ridge` or `keypose_source = "expert"`; training only (inference never runs the head). Absent in older
    /// configs: 0.
    #[serde(default)]
    pub keypose_weight: f32,
    /// Hidden width of the keypose head. Absent in older configs: 64.
    #[serde(default = "sixty_four")]
    pub keypose_hidden: usize,
    /// What the keypose head reads (`KeyposeSource`): the keypoint token (the default, and
    /// what older configs mean) or the expert's own output at its state token, which has
    /// attended to the instruction and the cameras, so the target trains the pathway the flow
    /// uses and the head knows which task's object to look for.
    #[serde(default)]
    pub keypose_source: KeyposeSource,
    /// Actions of each chunk a deployed policy executes before it plans again (LeRobot's
    /// `n_action_steps`): what `joyra eval` and `joyra robot` use when not told otherwise.
    /// Training ignores it, so it can be set on a trained checkpoint at export
    /// (`joyra policy-export --n-action-steps`). Absent: the runtime's default, 4.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub n_action_steps: Option<usize>,
    /// The flow's starting-noise scale a deployed policy runs at (`Vla::set_noise_scale`: 1
    /// samples the learned distribution of chunks, 0 takes its centre); `joyra eval` and
    /// `joyra robot` use it when not told otherwise. Training ignores it, like
    /// `n_action_steps`. Absent: 1.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub inference_noise_scale: Option<f32>,
    /// A deployed policy with a waypoints' read-out (`keyframe_waypoints`) gates its chunk's
    /// gripper commands by its waypoints (`joyra_deploy::runtime::waypoint_phase`: a toggle
    /// only toward the next waypoint's state and only at it; the toggle made for the flow where
    /// the hand stops there without one). Training ignores it, like `n_action_steps`
    /// (`joyra policy-export --gripper-gate`). Absent: off.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub waypoint_gripper_gate: bool,
}

fn four() -> usize {
    4
}

/// How the fitted pixel read-out (`ModelConfig::pixel_ridge`) groups its frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RidgeRoute {
    /// k-means on the raw pixels; a frame is read by its nearest centre's ridge.
    #[default]
    Pixels,
    /// The task of each frame (told at fit time); a linear router on the pixels picks it
    /// at run time.
    Task,
}

/// Where the auxiliary keypose head (`keypose`) reads its features from.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum KeyposeSource {
    /// The keypoint token the expert's state token gets (patch and pixel keypoints summed).
    #[default]
    Keypoints,
    /// The expert's last block's output at the state token (one row per flow draw).
    Expert,
}

fn sixty_four() -> usize {
    64
}

fn yes() -> bool {
    true
}

fn one() -> usize {
    1
}

impl ModelConfig {
    /// Every field a config has, the optional ones (left out of its JSON while unset) too:
    /// what a job's `[model] overrides` may name.
    pub fn field_names() -> Vec<String> {
        let mut c = ModelConfig::tiny();
        // Each optional field set, so that it appears in the JSON.
        c.n_action_steps = Some(1);
        c.inference_noise_scale = Some(1.0);
        c.waypoint_gripper_gate = true;
        match serde_json::to_value(&c) {
            Ok(serde_json::Value::Object(m)) => m.keys().cloned().collect(),
            _ => Vec::new(),
        }
    }
    /// The test config: a train step on 8 examples well under a second on one core.
    pub fn tiny() -> Self {
        ModelConfig {
            name: "tiny".into(),
            image_size: 16,
            n_cameras: 2,
            patch_size: 8,
            d_model: 32,
            n_layers: 2,
            n_heads: 2,
            d_ff: 64,
            vocab_size: 64,
            max_prefix_tokens: 8,
            max_target_tokens: 12,
            horizon: 4,
            expert_d_model: 32,
            expert_layers: 2,
            expert_heads: 2,
            expert_d_ff: 64,
            n_future_tokens: 2,
            time_embed_dim: 16,
            flow_steps: 10,
            norm_eps: 1e-5,
            init_std: 0.02,
            tau_beta_a: 1.5,
            tau_max: 0.999,
            subtask_text: true,
            flow_samples: 1,
            per_step_action_stats: false,
            state_history: 0,
            state_history_stride: 4,
            sincos_positions: false,
            proprioception: true,
            keypoints: 0,
            pixel_ridge: 0,
            pixel_ridge_clusters: 1,
            pixel_ridge_route: RidgeRoute::Pixels,
            keyframe_ridge: 0,
            ridge_input_label_noise_m: None,
            keypose_prior_m_per_step: None,
            keypose_prior_rad_per_step: None,
            keyframe_waypoints: false,
            keypose_weight: 0.0,
            keypose_hidden: 64,
            keypose_source: KeyposeSource::Keypoints,
            n_action_steps: None,
            inference_noise_scale: None,
            waypoint_gripper_gate: false,
        }
    }

    /// The laptop config: 64×64 images from 2 cameras, a few M parameters.
    pub fn small() -> Self {
        ModelConfig {
            name: "small".into(),
            image_size: 64,
            n_cameras: 2,
            patch_size: 8,
            d_model: 256,
            n_layers: 4,
            n_heads: 4,
            d_ff: 1024,
            vocab_size: 2048,
            max_prefix_tokens: 48,
            max_target_tokens: 96,
            horizon: 16,
            expert_d_model: 192,
            expert_layers: 4,
            expert_heads: 4,
            expert_d_ff: 768,
            n_future_tokens: 8,
            time_embed_dim: 64,
            flow_steps: 10,
            norm_eps: 1e-5,
            init_std: 0.02,
            tau_beta_a: 1.5,
            tau_max: 0.999,
            subtask_text: true,
            flow_samples: 1,
            per_step_action_stats: false,
            state_history: 0,
            state_history_stride: 4,
            sincos_positions: false,
            proprioception: true,
            keypoints: 0,
            pixel_ridge: 0,
            pixel_ridge_clusters: 1,
            pixel_ridge_route: RidgeRoute::Pixels,
            keyframe_ridge: 0,
            ridge_input_label_noise_m: None,
            keypose_prior_m_per_step: None,
            keypose_prior_rad_per_step: None,
            keyframe_waypoints: false,
            keypose_weight: 0.0,
            keypose_hidden: 64,
            keypose_source: KeyposeSource::Keypoints,
            n_action_steps: None,
            inference_noise_scale: None,
            waypoint_gripper_gate: false,
        }
    }

    /// The benchmark/cluster config.
    pub fn base() -> Self {
        ModelConfig {
            name: "base".into(),
            image_size: 128,
            n_cameras: 3,
            patch_size: 16,
            d_model: 512,
            n_layers: 8,
            n_heads: 8,
            d_ff: 2048,
            vocab_size: 4096,
            max_prefix_tokens: 64,
            max_target_tokens: 160,
            horizon: 32,
            expert_d_model: 384,
            expert_layers: 6,
            expert_heads: 6,
            expert_d_ff: 1536,
            n_future_tokens: 16,
            time_embed_dim: 128,
            flow_steps: 10,
            norm_eps: 1e-5,
            init_std: 0.02,
            tau_beta_a: 1.5,
            tau_max: 0.999,
            subtask_text: true,
            flow_samples: 1,
            per_step_action_stats: false,
            state_history: 0,
            state_history_stride: 4,
            sincos_positions: false,
            proprioception: true,
            keypoints: 0,
            pixel_ridge: 0,
            pixel_ridge_clusters: 1,
            pixel_ridge_route: RidgeRoute::Pixels,
            keyframe_ridge: 0,
            ridge_input_label_noise_m: None,
            keypose_prior_m_per_step: None,
            keypose_prior_rad_per_step: None,
            keyframe_waypoints: false,
            keypose_weight: 0.0,
            keypose_hidden: 64,
            keypose_source: KeyposeSource::Keypoints,
            n_action_steps: None,
            inference_noise_scale: None,
            waypoint_gripper_gate: false,
        }
    }

    /// A named config (`tiny`, `small`, `base`), validated.
    pub fn named(name: &str) -> Result<Self, ModelError> {
        let c = match name {
            "tiny" => Self::tiny(),
            "small" => Self::small(),
            "base" => Self::base(),
            _ => {
                return Err(ModelError::UnknownConfig {
                    name: name.to_string(),
                })
            }
        };
        c.validate()?;
        Ok(c)
    }

    /// The same config with the joint vocabulary size the tokenizers report.
    pub fn with_vocab_size(mut self, vocab_size: usize) -> Self {
        self.vocab_size = vocab_size;
        self
    }

    /// Patches per camera view.
    pub fn patches_per_image(&self) -> usize {
        let s = self.image_size / self.patch_size.max(1);
        s * s
    }

    /// Vision tokens per example (all cameras).
    pub fn image_tokens(&self) -> usize {
        self.n_cameras * self.patches_per_image()
    }

    /// Longest backbone sequence (images + prefix + targets): the position table's length.
    pub fn max_seq(&self) -> usize {
        self.image_tokens() + self.max_prefix_tokens + self.max_target_tokens
    }

    /// Width of one flattened patch (3 colour channels).
    pub fn patch_dim(&self) -> usize {
        3 * self.patch_size * self.patch_size
    }

    /// Latent tokens of the expert: state + future queries + H action tokens.
    pub fn expert_latents(&self) -> usize {
        1 + self.n_future_tokens + self.horizon
    }

    /// Values of the expert's state input: `s_t` and the `state_history` motions, each
    /// [`ACTION_DIM`] long.
    pub fn state_len(&self) -> usize {
        (1 + self.state_history) * ACTION_DIM
    }

    /// Values in one action chunk (`horizon × ACTION_DIM`).
    pub fn chunk_len(&self) -> usize {
        self.horizon * ACTION_DIM
    }

    /// Check that the sizes fit together.
    pub fn validate(&self) -> Result<(), ModelError> {
        let bad = |key, reason: String| Err(ModelError::InvalidConfig { key, reason });
        let positive = [
            ("image_size", self.image_size),
            ("n_cameras", self.n_cameras),
            ("patch_size", self.patch_size),
            ("d_model", self.d_model),
            ("n_layers", self.n_layers),
            ("n_heads", self.n_heads),
            ("d_ff", self.d_ff),
            ("vocab_size", self.vocab_size),
            ("max_target_tokens", self.max_target_tokens),
            ("horizon", self.horizon),
            ("expert_d_model", self.expert_d_model),
            ("expert_layers", self.expert_layers),
            ("expert_heads", self.expert_heads),
            ("expert_d_ff", self.expert_d_ff),
            ("time_embed_dim", self.time_embed_dim),
            ("flow_steps", self.flow_steps),
            ("flow_samples", self.flow_samples),
            ("state_history_stride", self.state_history_stride),
            ("keypose_hidden", self.keypose_hidden),
        ];
        for (k, v) in positive {
            if v == 0 {
                return bad(k, "must be positive".into());
            }
        }
        if !(self.keypose_weight.is_finite() && self.keypose_weight >= 0.0) {
            return bad(
                "keypose_weight",
                format!("{} must be finite and >= 0", self.keypose_weight),
            );
        }
        if self.keypose_weight > 0.0
            && self.keypose_source == KeyposeSource::Keypoints
            && self.keypoints == 0
            && self.pixel_ridge == 0
        {
            return bad(
                "keypose_weight",
                "the keypose head reads the keypoint token: set keypoints or pixel_ridge, \
                 or keypose_source = \"expert\""
                    .into(),
            );
        }
        if self.pixel_ridge_clusters == 0 {
            return bad("pixel_ridge_clusters", "must be at least 1".into());
        }
        if self.pixel_ridge > 0 && self.pixel_ridge < MIN_FIT_FRAMES * self.pixel_ridge_clusters {
            return bad(
                "pixel_ridge",
                format!(
                    "{} frames for {} clusters: each cluster's ridge needs at least {}",
                    self.pixel_ridge, self.pixel_ridge_clusters, MIN_FIT_FRAMES
                ),
            );
        }
        if let Some(sigma) = self.ridge_input_label_noise_m {
            if self.pixel_ridge == 0 || !(sigma.is_finite() && sigma >= 0.0) {
                return bad(
                    "ridge_input_label_noise_m",
                    format!(
                        "{sigma}: must be a finite number ≥ 0 (metres), on a model with pixel_ridge"
                    ),
                );
            }
        }
        if let Some(step) = self.keypose_prior_m_per_step {
            if self.pixel_ridge == 0 || !(step.is_finite() && step > 0.0) {
                return bad(
                    "keypose_prior_m_per_step",
                    format!(
                        "{step}: must be a finite number > 0 (metres per tick), on a model with pixel_ridge"
                    ),
                );
            }
        }
        if let Some(rate) = self.keypose_prior_rad_per_step {
            if self.keypose_prior_m_per_step.is_none()
                || self.keyframe_ridge == 0
                || !(rate.is_finite() && rate > 0.0)
            {
                return bad(
                    "keypose_prior_rad_per_step",
                    format!(
                        "{rate}: must be a finite number > 0 (radians per tick), on a model with \
                         keypose_prior_m_per_step and keyframe_ridge"
                    ),
                );
            }
        }
        if self.keyframe_waypoints
            && (self.keyframe_ridge == 0 || self.keypose_prior_m_per_step.is_none())
        {
            return bad(
                "keyframe_waypoints",
                "needs keyframe_ridge and keypose_prior_m_per_step: the waypoints are read by the \
                 keyframes' read-out and followed by the prior"
                    .into(),
            );
        }
        if self.keyframe_ridge > 0 && self.pixel_ridge == 0 {
            return bad(
                "keyframe_ridge",
                "needs pixel_ridge: the keyframes reach the expert through its projection".into(),
            );
        }
        if self.keyframe_ridge > 0
            && self.keyframe_ridge < MIN_FIT_FRAMES * self.pixel_ridge_clusters
        {
            return bad(
                "keyframe_ridge",
                format!(
                    "{} episodes for {} clusters: each cluster's ridge needs at least {}",
                    self.keyframe_ridge, self.pixel_ridge_clusters, MIN_FIT_FRAMES
                ),
            );
        }
        if self.n_action_steps == Some(0) {
            return bad("n_action_steps", "must be at least 1".into());
        }
        if let Some(s) = self.inference_noise_scale {
            if !(s.is_finite() && s >= 0.0) {
                return bad(
                    "inference_noise_scale",
                    format!("{s} must be finite and >= 0"),
                );
            }
        }
        if !self.image_size.is_multiple_of(self.patch_size) {
            return bad(
                "patch_size",
                format!(
                    "{} does not divide image_size {}",
                    self.patch_size, self.image_size
                ),
            );
        }
        if !self.d_model.is_multiple_of(self.n_heads) {
            return bad(
                "n_heads",
                format!("{} does not divide d_model {}", self.n_heads, self.d_model),
            );
        }
        if !self.expert_d_model.is_multiple_of(self.expert_heads) {
            return bad(
                "expert_heads",
                format!(
                    "{} does not divide expert_d_model {}",
                    self.expert_heads, self.expert_d_model
                ),
            );
        }
        if !self.time_embed_dim.is_multiple_of(2) {
            return bad(
                "time_embed_dim",
                format!("{} must be even", self.time_embed_dim),
            );
        }
        if !(self.norm_eps > 0.0 && self.norm_eps.is_finite()) {
            return bad(
                "norm_eps",
                format!("{} must be positive and finite", self.norm_eps),
            );
        }
        if !(self.init_std > 0.0 && self.init_std.is_finite()) {
            return bad(
                "init_std",
                format!("{} must be positive and finite", self.init_std),
            );
        }
        if !(self.tau_beta_a > 0.0 && self.tau_beta_a.is_finite()) {
            return bad(
                "tau_beta_a",
                format!("{} must be positive and finite", self.tau_beta_a),
            );
        }
        if !(self.tau_max > 0.0 && self.tau_max <= 1.0) {
            return bad("tau_max", format!("{} must lie in (0, 1]", self.tau_max));
        }
        Ok(())
    }
}
