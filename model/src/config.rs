//! [`ModelConfig`]: the policy's sizes, nested as the paper draws it — the VLM
//! [`BackboneConfig`], the Perceiver action [`ExpertConfig`], the [`FlowConfig`] of flow matching
//! — and the optional add-ons beside it ([`ReadoutsConfig`], `crate::readouts`), one table each.
//! Named presets: `tiny` (tests: a train step on a micro-batch of 8 well under a second on one
//! core), `small` (learns the simulated tasks on a laptop: 64×64 images, a few M parameters) and
//! `base` (benchmarks, clusters), the last two struct updates of `tiny`. Unknown keys are refused
//! when deserialising. `backbone.vocab_size` is the joint vocabulary (text + location + FAST), set
//! by the tokenizers through [`ModelConfig::with_vocab_size`]. How a deployed policy runs (actions
//! per re-plan, noise scale, gripper gate) is not here: it is the policy export's run settings.

use crate::action_space::ACTION_DIM;
use crate::error::ModelError;

/// Fewest frames one ridge of the fitted pixel read-out takes: every eighth is held out to choose λ.
pub const MIN_FIT_FRAMES: usize = 16;

/// The model's sizes: the paper's three blocks and the add-on read-outs.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// The config's name (`tiny`, `small`, `base`, or a custom one).
    pub name: String,
    /// Epsilon of every norm.
    pub norm_eps: f32,
    /// Standard deviation of the normal init of matrices and embeddings.
    pub init_std: f32,
    /// The VLM backbone: vision patches, the instruction and the text it writes.
    pub backbone: BackboneConfig,
    /// The Perceiver action expert over the backbone's context.
    pub expert: ExpertConfig,
    /// Flow matching: the action chunk, the τ law, the Euler steps.
    pub flow: FlowConfig,
    /// Add-on read-outs beside the paper's architecture (all off in the presets).
    #[serde(default)]
    pub readouts: ReadoutsConfig,
}

/// The VLM backbone's sizes (`crate::backbone`).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BackboneConfig {
    /// Side of each square camera image, pixels.
    pub image_size: usize,
    /// Camera views per observation (each gets its own patch positions).
    pub n_cameras: usize,
    /// Side of a square image patch, pixels (`image_size` must be a multiple).
    pub patch_size: usize,
    /// Backbone width.
    pub d_model: usize,
    /// Transformer blocks.
    pub n_layers: usize,
    /// Attention heads (`d_model` must be a multiple).
    pub n_heads: usize,
    /// MLP hidden width.
    pub d_ff: usize,
    /// Joint vocabulary size (text + location + FAST), set by the tokenizers.
    pub vocab_size: usize,
    /// Most prefix tokens (instruction, question) per example.
    pub max_prefix_tokens: usize,
    /// Most target tokens (subtask text, FAST tokens, answers) per example.
    pub max_target_tokens: usize,
    /// Whether the policy states its subtask before acting (the paper's inference: text, then
    /// the chunk conditioned on it). A policy never trained on text (no NLL stage) is built
    /// without it, so training and inference show the expert the same context: `[BOS, SEP]`
    /// in place of `[BOS, subtask…, SEP]`, nothing decoded.
    #[serde(default = "yes")]
    pub subtask_text: bool,
    /// Whether the position table starts at fixed sin-cos values (MAE's 2-D sin-cos for the
    /// patches, 1-D for the tokens after them) instead of Normal(0, init_std²); it stays learned.
    #[serde(default)]
    pub sincos_positions: bool,
}

/// The Perceiver action expert's sizes (`crate::expert`).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExpertConfig {
    /// Expert width.
    pub d_model: usize,
    /// Time-aware Perceiver blocks.
    pub layers: usize,
    /// Attention heads (`d_model` must be a multiple).
    pub heads: usize,
    /// MLP hidden width.
    pub d_ff: usize,
    /// Learned future query tokens f_future.
    pub n_future_tokens: usize,
    /// Width of the sinusoidal embedding of τ (even).
    pub time_embed_dim: usize,
    /// Past states the expert sees besides `s_t`, as motions: feature `j` (1..=n) is
    /// `s_t − s_{t − j·state_history_stride}` normalised as a relative chunk row of the same
    /// span (LeRobot's `n_obs_steps` gives diffusion policy the same). 0: the state alone.
    #[serde(default)]
    pub state_history: usize,
    /// Ticks between the past states of `state_history`.
    #[serde(default = "four")]
    pub state_history_stride: usize,
    /// Whether the expert sees the robot's state `s_t` (and its motions). Off, its state token
    /// is fed zeros, so where the hand is must be read from the cameras; actions stay relative
    /// to `s_t` (the runtime adds it back).
    #[serde(default = "yes")]
    pub proprioception: bool,
}

/// Flow matching's settings (`crate::flow`).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FlowConfig {
    /// Action chunk length H (steps).
    pub horizon: usize,
    /// Euler steps at inference (paper/openpi: 10).
    pub steps: usize,
    /// τ law: s ~ Beta(`tau_beta_a`, 1), τ = `tau_max`·(1 − s); with a = 1.5 the density of τ
    /// is ∝ (1 − τ/τ_max)^0.5, most weight near τ = 0, the noise end.
    pub tau_beta_a: f32,
    /// Largest τ sampled in training (keeps τ = 1, pure data, out as openpi does).
    pub tau_max: f32,
    /// (τ, noise) draws per example: the backbone's context is computed once and the (cheap)
    /// expert is trained on that many noisy versions of the chunk (the loss is their mean).
    #[serde(default = "one")]
    pub samples: usize,
    /// Whether relative arm-pose actions are normalised with the statistics of each chunk step
    /// alone rather than pooled over the chunk (`crate::normalize`); the statistics travel with
    /// the policy.
    #[serde(default)]
    pub per_step_action_stats: bool,
}

/// The add-on read-outs (`crate::readouts`), each its own table; absent or zero: off.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReadoutsConfig {
    /// Spatial-softmax keypoints of the backbone's patches (`readouts::keypoints`).
    #[serde(default)]
    pub keypoints: KeypointsConfig,
    /// The closed-form pixel read-outs of the next keypose and of the keyframes
    /// (`readouts::pixel_ridge`).
    #[serde(default)]
    pub pixel_ridge: PixelRidgeConfig,
    /// The auxiliary keypose head (`readouts::keypose`).
    #[serde(default)]
    pub keypose: KeyposeConfig,
    /// The keypose prior the flow models the residual of (`readouts::action_prior`).
    #[serde(default)]
    pub action_prior: ActionPriorConfig,
}

/// `readouts.keypoints`.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct KeypointsConfig {
    /// Spatial-softmax keypoints per camera added to the expert's state token (0: none):
    /// keypoint `k` is `Σ_i softmax_i(w_k · z_i) · (x_i, y_i)` over the camera's patch rows
    /// (robomimic's and diffusion policy's SpatialSoftmax, on ViT patches).
    #[serde(default)]
    pub count: usize,
}

/// `readouts.pixel_ridge`.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PixelRidgeConfig {
    /// Frames of the first stage's data a ridge regression from the raw pixels to the next
    /// keypose is fitted on, in closed form, before the first step; its prediction, held fixed,
    /// reaches the expert's state token through a trained projection (0: none).
    #[serde(default)]
    pub frames: usize,
    /// Groups of frames, by what the cameras show, with one ridge each.
    #[serde(default = "one")]
    pub clusters: usize,
    /// How frames are grouped: k-means on the pixels, or by task (a linear router at run time).
    #[serde(default)]
    pub route: RidgeRoute,
    /// Episodes whose first frames a second read-out is fitted on: from the first frame's
    /// pixels to every pose each arm will grasp or release at; at run time the policy reads it
    /// once per episode and hands the expert the keyframe of each arm's phase (0: none).
    #[serde(default)]
    pub keyframes: usize,
    /// In training, give the expert the example's next-keypose label plus Gaussian noise of
    /// this σ (metres) instead of the read-out's own prediction (what the keyframes give at
    /// run time). Inference is unchanged.
    #[serde(default)]
    pub input_label_noise_m: Option<f32>,
    /// Keyposes at waypoints (`joyra_sampler::waypoints`): the next corner of the demonstration's
    /// commanded pose or gripper toggle, not only the next toggle; the keyframes' read-out also
    /// reads each waypoint's rotation and closedness, and the runtime advances each arm's phase
    /// when its hand arrives. Needs `keyframes` and `readouts.action_prior.m_per_step`.
    #[serde(default)]
    pub waypoints: bool,
}

impl Default for PixelRidgeConfig {
    fn default() -> Self {
        PixelRidgeConfig {
            frames: 0,
            clusters: 1,
            route: RidgeRoute::Pixels,
            keyframes: 0,
            input_label_noise_m: None,
            waypoints: false,
        }
    }
}

/// `readouts.keypose`.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct KeyposeConfig {
    /// Weight of the auxiliary keypose loss (0: no head): a small MLP regresses each arm's next
    /// keypose (`Example::keypose`) and its masked MSE joins the flow loss times this weight.
    /// Training only.
    #[serde(default)]
    pub weight: f32,
    /// Hidden width of the head.
    #[serde(default = "sixty_four")]
    pub hidden: usize,
    /// What the head reads: the keypoint token or the expert's output at its state token.
    #[serde(default)]
    pub source: KeyposeSource,
}

impl Default for KeyposeConfig {
    fn default() -> Self {
        KeyposeConfig {
            weight: 0.0,
            hidden: 64,
            source: KeyposeSource::Keypoints,
        }
    }
}

/// `readouts.action_prior`.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActionPriorConfig {
    /// The prior's speed, metres per tick: the flow models the chunk less a straight glide of
    /// each hand toward the next keypose the expert is given (None: no prior). Needs
    /// `readouts.pixel_ridge.frames`.
    #[serde(default)]
    pub m_per_step: Option<f32>,
    /// The prior's rotation rate, radians per tick, toward each keypose's rotation. Needs
    /// `m_per_step` and `readouts.pixel_ridge.keyframes`.
    #[serde(default)]
    pub rad_per_step: Option<f32>,
}

fn four() -> usize {
    4
}

/// How the fitted pixel read-out (`readouts.pixel_ridge`) groups its frames.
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

/// Where the auxiliary keypose head (`readouts.keypose`) reads its features from.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum KeyposeSource {
    /// The keypoint token the expert's state token gets (patch keypoints and pixel read-out).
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
    /// Every field a config has, as dotted paths (`backbone.d_model`,
    /// `readouts.pixel_ridge.frames`, …), the optional ones too: what a job's
    /// `[model] overrides` may set.
    pub fn field_names() -> Vec<String> {
        let mut c = ModelConfig::tiny();
        // Each optional field set, so that it appears in the JSON.
        c.readouts.pixel_ridge.input_label_noise_m = Some(0.0);
        c.readouts.action_prior.m_per_step = Some(0.0);
        c.readouts.action_prior.rad_per_step = Some(0.0);
        let mut out = Vec::new();
        if let Ok(v) = serde_json::to_value(&c) {
            leaf_paths("", &v, &mut out);
        }
        out
    }

    /// This config with `overrides` merged in: a JSON object whose keys are fields of the
    /// config, nested tables merged table by table (`{"expert": {"layers": 2}}`) and dotted
    /// keys taken as paths (`{"expert.layers": 2}`). An unknown field is refused by its path.
    pub fn with_overrides(
        &self,
        overrides: &serde_json::Map<String, serde_json::Value>,
    ) -> Result<Self, ModelError> {
        let bad = |key: String, reason: String| ModelError::Override { key, reason };
        let mut v = serde_json::to_value(self).map_err(|e| bad(String::new(), e.to_string()))?;
        for (k, val) in overrides {
            let path: Vec<&str> = k.split('.').collect();
            merge_at(&mut v, &path, val, String::new())?;
        }
        serde_json::from_value(v).map_err(|e| bad(String::new(), e.to_string()))
    }

    /// The test config: a train step on 8 examples well under a second on one core.
    pub fn tiny() -> Self {
        ModelConfig {
            name: "tiny".into(),
            norm_eps: 1e-5,
            init_std: 0.02,
            backbone: BackboneConfig {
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
                subtask_text: true,
                sincos_positions: false,
            },
            expert: ExpertConfig {
                d_model: 32,
                layers: 2,
                heads: 2,
                d_ff: 64,
                n_future_tokens: 2,
                time_embed_dim: 16,
                state_history: 0,
                state_history_stride: 4,
                proprioception: true,
            },
            flow: FlowConfig {
                horizon: 4,
                steps: 10,
                tau_beta_a: 1.5,
                tau_max: 0.999,
                samples: 1,
                per_step_action_stats: false,
            },
            readouts: ReadoutsConfig::default(),
        }
    }

    /// The laptop config: 64×64 images from 2 cameras, a few M parameters (the sizes that
    /// differ from `tiny`; norms, flow law and read-outs off are the same).
    pub fn small() -> Self {
        let tiny = ModelConfig::tiny();
        ModelConfig {
            name: "small".into(),
            backbone: BackboneConfig {
                image_size: 64,
                d_model: 256,
                n_layers: 4,
                n_heads: 4,
                d_ff: 1024,
                vocab_size: 2048,
                max_prefix_tokens: 48,
                max_target_tokens: 96,
                ..tiny.backbone.clone()
            },
            expert: ExpertConfig {
                d_model: 192,
                layers: 4,
                heads: 4,
                d_ff: 768,
                n_future_tokens: 8,
                time_embed_dim: 64,
                ..tiny.expert.clone()
            },
            flow: FlowConfig {
                horizon: 16,
                ..tiny.flow.clone()
            },
            ..tiny
        }
    }

    /// The benchmark/cluster config (the sizes that differ from `tiny`).
    pub fn base() -> Self {
        let tiny = ModelConfig::tiny();
        ModelConfig {
            name: "base".into(),
            backbone: BackboneConfig {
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
                ..tiny.backbone.clone()
            },
            expert: ExpertConfig {
                d_model: 384,
                layers: 6,
                heads: 6,
                d_ff: 1536,
                n_future_tokens: 16,
                time_embed_dim: 128,
                ..tiny.expert.clone()
            },
            flow: FlowConfig {
                horizon: 32,
                ..tiny.flow.clone()
            },
            ..tiny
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
        self.backbone.vocab_size = vocab_size;
        self
    }

    /// Patches per camera view.
    pub fn patches_per_image(&self) -> usize {
        let s = self.backbone.image_size / self.backbone.patch_size.max(1);
        s * s
    }

    /// Vision tokens per example (all cameras).
    pub fn image_tokens(&self) -> usize {
        self.backbone.n_cameras * self.patches_per_image()
    }

    /// Longest backbone sequence (images + prefix + targets): the position table's length.
    pub fn max_seq(&self) -> usize {
        self.image_tokens() + self.backbone.max_prefix_tokens + self.backbone.max_target_tokens
    }

    /// Width of one flattened patch (3 colour channels).
    pub fn patch_dim(&self) -> usize {
        3 * self.backbone.patch_size * self.backbone.patch_size
    }

    /// Latent tokens of the expert: state + future queries + H action tokens.
    pub fn expert_latents(&self) -> usize {
        1 + self.expert.n_future_tokens + self.flow.horizon
    }

    /// Values of the expert's state input: `s_t` and the `state_history` motions, each
    /// [`ACTION_DIM`] long.
    pub fn state_len(&self) -> usize {
        (1 + self.expert.state_history) * ACTION_DIM
    }

    /// Values in one action chunk (`horizon × ACTION_DIM`).
    pub fn chunk_len(&self) -> usize {
        self.flow.horizon * ACTION_DIM
    }

    /// Check that the sizes fit together; an error names the field by its path.
    pub fn validate(&self) -> Result<(), ModelError> {
        let bad = |key, reason: String| Err(ModelError::InvalidConfig { key, reason });
        let (b, x, f, r) = (&self.backbone, &self.expert, &self.flow, &self.readouts);
        let positive = [
            ("backbone.image_size", b.image_size),
            ("backbone.n_cameras", b.n_cameras),
            ("backbone.patch_size", b.patch_size),
            ("backbone.d_model", b.d_model),
            ("backbone.n_layers", b.n_layers),
            ("backbone.n_heads", b.n_heads),
            ("backbone.d_ff", b.d_ff),
            ("backbone.vocab_size", b.vocab_size),
            ("backbone.max_target_tokens", b.max_target_tokens),
            ("expert.d_model", x.d_model),
            ("expert.layers", x.layers),
            ("expert.heads", x.heads),
            ("expert.d_ff", x.d_ff),
            ("expert.time_embed_dim", x.time_embed_dim),
            ("expert.state_history_stride", x.state_history_stride),
            ("flow.horizon", f.horizon),
            ("flow.steps", f.steps),
            ("flow.samples", f.samples),
            ("readouts.keypose.hidden", r.keypose.hidden),
            ("readouts.pixel_ridge.clusters", r.pixel_ridge.clusters),
        ];
        for (k, v) in positive {
            if v == 0 {
                return bad(k, "must be positive".into());
            }
        }
        let (kp, pr, ap) = (&r.keypose, &r.pixel_ridge, &r.action_prior);
        if !(kp.weight.is_finite() && kp.weight >= 0.0) {
            return bad(
                "readouts.keypose.weight",
                format!("{} must be finite and >= 0", kp.weight),
            );
        }
        if kp.weight > 0.0
            && kp.source == KeyposeSource::Keypoints
            && r.keypoints.count == 0
            && pr.frames == 0
        {
            return bad(
                "readouts.keypose.weight",
                "the keypose head reads the keypoint token: set readouts.keypoints.count or \
                 readouts.pixel_ridge.frames, or readouts.keypose.source = \"expert\""
                    .into(),
            );
        }
        if pr.frames > 0 && pr.frames < MIN_FIT_FRAMES * pr.clusters {
            return bad(
                "readouts.pixel_ridge.frames",
                format!(
                    "{} frames for {} clusters: each cluster's ridge needs at least {}",
                    pr.frames, pr.clusters, MIN_FIT_FRAMES
                ),
            );
        }
        if let Some(sigma) = pr.input_label_noise_m {
            if pr.frames == 0 || !(sigma.is_finite() && sigma >= 0.0) {
                return bad(
                    "readouts.pixel_ridge.input_label_noise_m",
                    format!(
                        "{sigma}: must be a finite number ≥ 0 (metres), with readouts.pixel_ridge.frames"
                    ),
                );
            }
        }
        if let Some(step) = ap.m_per_step {
            if pr.frames == 0 || !(step.is_finite() && step > 0.0) {
                return bad(
                    "readouts.action_prior.m_per_step",
                    format!(
                        "{step}: must be a finite number > 0 (metres per tick), with readouts.pixel_ridge.frames"
                    ),
                );
            }
        }
        if let Some(rate) = ap.rad_per_step {
            if ap.m_per_step.is_none() || pr.keyframes == 0 || !(rate.is_finite() && rate > 0.0) {
                return bad(
                    "readouts.action_prior.rad_per_step",
                    format!(
                        "{rate}: must be a finite number > 0 (radians per tick), with \
                         readouts.action_prior.m_per_step and readouts.pixel_ridge.keyframes"
                    ),
                );
            }
        }
        if pr.waypoints && (pr.keyframes == 0 || ap.m_per_step.is_none()) {
            return bad(
                "readouts.pixel_ridge.waypoints",
                "needs readouts.pixel_ridge.keyframes and readouts.action_prior.m_per_step: the \
                 waypoints are read by the keyframes' read-out and followed by the prior"
                    .into(),
            );
        }
        if pr.keyframes > 0 && pr.frames == 0 {
            return bad(
                "readouts.pixel_ridge.keyframes",
                "needs readouts.pixel_ridge.frames: the keyframes reach the expert through its \
                 projection"
                    .into(),
            );
        }
        if pr.keyframes > 0 && pr.keyframes < MIN_FIT_FRAMES * pr.clusters {
            return bad(
                "readouts.pixel_ridge.keyframes",
                format!(
                    "{} episodes for {} clusters: each cluster's ridge needs at least {}",
                    pr.keyframes, pr.clusters, MIN_FIT_FRAMES
                ),
            );
        }
        if !b.image_size.is_multiple_of(b.patch_size) {
            return bad(
                "backbone.patch_size",
                format!(
                    "{} does not divide image_size {}",
                    b.patch_size, b.image_size
                ),
            );
        }
        if !b.d_model.is_multiple_of(b.n_heads) {
            return bad(
                "backbone.n_heads",
                format!("{} does not divide d_model {}", b.n_heads, b.d_model),
            );
        }
        if !x.d_model.is_multiple_of(x.heads) {
            return bad(
                "expert.heads",
                format!("{} does not divide d_model {}", x.heads, x.d_model),
            );
        }
        if !x.time_embed_dim.is_multiple_of(2) {
            return bad(
                "expert.time_embed_dim",
                format!("{} must be even", x.time_embed_dim),
            );
        }
        let positive_finite = [
            ("norm_eps", self.norm_eps),
            ("init_std", self.init_std),
            ("flow.tau_beta_a", f.tau_beta_a),
        ];
        for (k, v) in positive_finite {
            if !(v > 0.0 && v.is_finite()) {
                return bad(k, format!("{v} must be positive and finite"));
            }
        }
        if !(f.tau_max > 0.0 && f.tau_max <= 1.0) {
            return bad("flow.tau_max", format!("{} must lie in (0, 1]", f.tau_max));
        }
        Ok(())
    }
}

/// The dotted paths of `v`'s leaves under `prefix`.
fn leaf_paths(prefix: &str, v: &serde_json::Value, out: &mut Vec<String>) {
    match v {
        serde_json::Value::Object(m) => {
            for (k, child) in m {
                let key = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}.{k}")
                };
                leaf_paths(&key, child, out);
            }
        }
        _ => out.push(prefix.to_string()),
    }
}

/// Merge `val` into `v` at `path` (`at`: the path so far, for errors); tables merge key by key.
fn merge_at(
    v: &mut serde_json::Value,
    path: &[&str],
    val: &serde_json::Value,
    at: String,
) -> Result<(), ModelError> {
    use serde_json::Value;
    let Some((first, rest)) = path.split_first() else {
        return match (v.is_object(), val) {
            (true, Value::Object(src)) => {
                for (k, x) in src {
                    let keys: Vec<&str> = k.split('.').collect();
                    merge_at(v, &keys, x, at.clone())?;
                }
                Ok(())
            }
            (true, _) => Err(ModelError::Override {
                key: at,
                reason: "is a table: set its fields".into(),
            }),
            (false, _) => {
                *v = val.clone();
                Ok(())
            }
        };
    };
    let here = if at.is_empty() {
        first.to_string()
    } else {
        format!("{at}.{first}")
    };
    match v {
        Value::Object(m) => match m.get_mut(*first) {
            Some(child) => merge_at(child, rest, val, here),
            None => Err(ModelError::Override {
                key: here,
                reason: "no such config field".into(),
            }),
        },
        _ => Err(ModelError::Override {
            key: at,
            reason: format!("is a value, not a table: {first} cannot be set under it"),
        }),
    }
}
