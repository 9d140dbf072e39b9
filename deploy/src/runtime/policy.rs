//! The policy wrapper: a verified policy export (weights, normalisation statistics, tokenizers,
//! action-space spec, model config) turned into something a robot can call — observation
//! (rendered cameras + unified state + instruction) → [`Example`] → [`Vla::infer`] (subtask
//! text + action chunk) → denormalised unified actions.
//!
//! It must not load anything that did not verify (size, digest, ed25519 signature: the
//! checkpoint crate's [`load_policy`]) nor run a policy whose action space does not fit the
//! robot's embodiment.

use std::path::Path;

mod export;
mod run_settings;
pub use export::{
    export_checkpoint, export_checkpoint_with, export_vla, ExportOptions, ExportParts,
    ExportWeights,
};
pub use run_settings::RunSettings;

use ed25519_dalek::{SigningKey, VerifyingKey};
use joyra_checkpoint::policy::{load_policy, PolicyInputs};
use joyra_checkpoint::{export_policy, TensorRef};
use joyra_model::action_space::{Embodiment, ACTION_DIM};
use joyra_model::batch::Example;
use joyra_model::config::ModelConfig;
use joyra_model::normalize::{NormStats, Quantity};
use joyra_model::readouts::action_prior::{keypose_prior, PriorSpeed};
use joyra_model::readouts::labels::{KeyframeReadout, KEYPOSE_SCALE_M};
use joyra_model::tokens::{ExampleInput, ExampleLimits, ImageInput, Tokenizers};
use joyra_model::vla::Vla;
use joyra_sampler::splits::SeedRanges;
use serde::{Deserialize, Serialize};

use super::episode::{Episode, Observation};
pub use super::episode::{PolicyObservation, PolicyOutput};
use super::keyframes::{KeyframeAdapter, PlanAdapter};
pub use super::policy_error::PolicyError;

/// Actions executed per chunk before re-planning when neither the caller nor the policy
/// ([`RunSettings::n_action_steps`]) says.
pub const DEFAULT_REPLAN_EVERY: usize = 4;

/// `action_space.json` of a policy export: which unified layout and embodiments it was
/// trained for.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActionSpaceSpec {
    /// Width of the unified action vector (must be [`ACTION_DIM`]).
    pub action_dim: usize,
    /// Embodiments the policy may drive.
    pub embodiments: Vec<Embodiment>,
    /// Control rate the chunks were trained at, Hz.
    pub control_hz: f64,
}

impl ActionSpaceSpec {
    /// The spec of a policy for `embodiments` in the unified layout at the sim's rate.
    pub fn unified(embodiments: &[Embodiment]) -> ActionSpaceSpec {
        ActionSpaceSpec {
            action_dim: ACTION_DIM,
            embodiments: embodiments.to_vec(),
            control_hz: crate::sim::CONTROL_HZ,
        }
    }

    /// Why this spec cannot drive `embodiment` at `control_hz`, or `None` when it fits.
    pub fn misfit(&self, embodiment: Embodiment, control_hz: f64) -> Option<String> {
        if self.action_dim != ACTION_DIM {
            return Some(format!(
                "action_dim {} but the robot's unified layout has {ACTION_DIM}",
                self.action_dim
            ));
        }
        if !self.embodiments.contains(&embodiment) {
            let names: Vec<&str> = self.embodiments.iter().map(|e| e.name()).collect();
            return Some(format!("trained for {names:?} only"));
        }
        if (self.control_hz - control_hz).abs() > 1e-9 {
            return Some(format!(
                "chunks at {} Hz but the robot runs at {control_hz} Hz",
                self.control_hz
            ));
        }
        None
    }
}

/// A loaded, verified policy.
#[derive(Debug)]
pub struct Policy {
    vla: Vla,
    norm: NormStats,
    tokenizers: Tokenizers,
    spec: ActionSpaceSpec,
    digest: String,
    source: String,
    training_seeds: SeedRanges,
    settings: RunSettings,
    episode: Option<Episode>,
    adapter: Option<KeyframeAdapter>,
}

fn part<T: serde::de::DeserializeOwned>(
    dir: &Path,
    name: &'static str,
    v: serde_json::Value,
) -> Result<T, PolicyError> {
    serde_json::from_value(v).map_err(|e| PolicyError::Part {
        dir: dir.display().to_string(),
        part: name,
        why: e.to_string(),
    })
}

impl Policy {
    /// Loads and verifies the policy export at `dir` against `key`: refuses an unsigned or
    /// tampered export, unreadable parts and weights that do not fit the model config.
    pub fn load(dir: &Path, key: &VerifyingKey) -> Result<Policy, PolicyError> {
        let verify = |source| PolicyError::Verify {
            dir: dir.display().to_string(),
            source: Box::new(source),
        };
        let loaded = load_policy(dir, key).map_err(verify)?;
        let cfg: ModelConfig = part(dir, "model_config.json", loaded.model_config.clone())?;
        let norm: NormStats = part(dir, "norm_stats.json", loaded.norm_stats.clone())?;
        norm.validate().map_err(|e| PolicyError::Part {
            dir: dir.display().to_string(),
            part: "norm_stats.json",
            why: e.to_string(),
        })?;
        let tokenizers: Tokenizers = part(dir, "tokenizer.json", loaded.tokenizer.clone())?;
        if tokenizers.vocab_size() > cfg.backbone.vocab_size {
            return Err(PolicyError::Part {
                dir: dir.display().to_string(),
                part: "tokenizer.json",
                why: format!(
                    "vocabulary of {} ids exceeds the model's {}",
                    tokenizers.vocab_size(),
                    cfg.backbone.vocab_size
                ),
            });
        }
        let spec: ActionSpaceSpec = part(dir, "action_space.json", loaded.action_space.clone())?;
        let settings: RunSettings = part(dir, "run_settings.json", loaded.run_settings.clone())?;
        settings.validate().map_err(|why| PolicyError::Part {
            dir: dir.display().to_string(),
            part: "run_settings.json",
            why,
        })?;
        let cfg_keyframes = cfg.readouts.pixel_ridge.keyframes;
        let mut vla = Vla::new(cfg, 0)?;
        let names: Vec<String> = vla.params().iter().map(|(n, _, _)| n.to_string()).collect();
        for name in names {
            let t = loaded.weights.get(&name).map_err(verify)?;
            vla.params_mut().load_named(&name, t.data)?;
        }
        // The policy starts at the noise scale it was exported to run at.
        if let Some(s) = settings.noise_scale {
            vla.set_noise_scale(s)?;
        }
        Ok(Policy {
            vla,
            norm,
            tokenizers,
            spec,
            digest: loaded.manifest_sha256,
            source: loaded.manifest.source_checkpoint,
            training_seeds: SeedRanges::from_pairs(&loaded.manifest.training_seeds),
            adapter: (cfg_keyframes > 0).then_some(KeyframeAdapter {
                gripper_gate: settings.gripper_gate,
            }),
            settings,
            episode: None,
        })
    }

    /// Refuses with [`PolicyError::Mismatch`] unless the policy can drive `embodiment` at the
    /// sim's control rate (layout, embodiment list, rate, normalisation statistics).
    pub fn check_fits(&self, embodiment: Embodiment) -> Result<(), PolicyError> {
        let mismatch = |why: String| PolicyError::Mismatch {
            digest: self.digest.clone(),
            embodiment: embodiment.name(),
            why,
        };
        if let Some(why) = self.spec.misfit(embodiment, crate::sim::CONTROL_HZ) {
            return Err(mismatch(why));
        }
        let mut probe = [0.0f32; ACTION_DIM];
        self.norm
            .normalize(embodiment, Quantity::State, &mut probe)
            .map_err(|e| mismatch(format!("no normalisation statistics: {e}")))?;
        Ok(())
    }

    /// The manifest digest (sha256 of `policy.json`, hex).
    pub fn digest(&self) -> &str {
        &self.digest
    }

    /// The checkpoint the weights come from.
    pub fn source_checkpoint(&self) -> &str {
        &self.source
    }

    /// The scene seeds the weights were trained on, as the signed manifest records them
    /// (none for an untrained policy or an export made before manifests carried them).
    pub fn training_seeds(&self) -> &SeedRanges {
        &self.training_seeds
    }

    /// Zeroes the learned flow's output ([`Vla::set_flow_off`]): what the hand-written and
    /// fitted parts around it do alone.
    pub fn set_flow_off(&mut self, off: bool) {
        self.vla.set_flow_off(off);
    }

    /// The model config.
    pub fn config(&self) -> &ModelConfig {
        self.vla.config()
    }

    /// The action-space spec.
    pub fn action_space(&self) -> &ActionSpaceSpec {
        &self.spec
    }

    /// Builds the model's example for `obs` (normalised state, resized images, the
    /// instruction as prefix, BOS as the forced start of the targets).
    pub fn example(
        &self,
        obs: &PolicyObservation<'_>,
        embodiment: Embodiment,
    ) -> Result<Example, PolicyError> {
        let cfg = self.vla.config();
        if obs.images.len() < cfg.backbone.n_cameras {
            return Err(PolicyError::Observation(format!(
                "{} camera images, the policy needs {}",
                obs.images.len(),
                cfg.backbone.n_cameras
            )));
        }
        let stride = cfg.expert.state_history_stride.max(1);
        let past: Vec<&[f32]> = (1..=cfg.expert.state_history)
            .map(|j| {
                let back = j * stride;
                let h = obs.history;
                match h.len().checked_sub(back) {
                    Some(i) => h[i].as_slice(),
                    None => h.first().unwrap_or(obs.state).as_slice(),
                }
            })
            .collect();
        let state = self
            .norm
            .encode_state(embodiment, obs.state, &past, stride)?;
        let limits = ExampleLimits {
            image_size: cfg.backbone.image_size,
            with_fast: false,
            max_prefix: cfg.backbone.max_prefix_tokens,
            max_target: cfg.backbone.max_target_tokens.max(3),
        };
        let input = ExampleInput {
            images: &obs.images[..cfg.backbone.n_cameras],
            instruction: obs.instruction,
            subtask: None,
            vqa: None,
            state: &state,
            actions: None,
        };
        let mut ex = self.tokenizers.build_example(&input, &limits)?;
        // With subtask text the policy decodes it after BOS; without (a policy never trained
        // on text), the expert sees what training showed it: BOS and SEP, nothing between.
        ex.target_tokens = if cfg.backbone.subtask_text {
            vec![self.tokenizers.bos_id()]
        } else {
            vec![self.tokenizers.bos_id(), self.tokenizers.sep_id()]
        };
        ex.target_mask = vec![0.0; ex.target_tokens.len()];
        ex.expert_visible_targets = ex.target_tokens.len();
        Ok(ex)
    }

    /// Scale the flow's starting noise ([`Vla::set_noise_scale`]: 1 samples, 0 takes the
    /// centre of the learned distribution of chunks).
    pub fn set_noise_scale(&mut self, scale: f32) -> Result<(), PolicyError> {
        Ok(self.vla.set_noise_scale(scale)?)
    }

    /// The run settings the policy was exported with.
    pub fn run_settings(&self) -> &RunSettings {
        &self.settings
    }

    /// Actions per chunk the policy was exported to execute before re-planning
    /// ([`RunSettings::n_action_steps`]); `None`: the runtime's default.
    pub fn n_action_steps(&self) -> Option<usize> {
        self.settings.n_action_steps
    }

    /// The re-plan interval to run this policy at: `asked` where given, else its own
    /// [`Policy::n_action_steps`], else [`DEFAULT_REPLAN_EVERY`].
    pub fn replan_every(&self, asked: Option<usize>) -> usize {
        asked
            .or(self.n_action_steps())
            .unwrap_or(DEFAULT_REPLAN_EVERY)
    }

    /// The flow's starting-noise scale this policy runs at ([`Policy::set_noise_scale`]; a
    /// freshly loaded one runs at its [`RunSettings::noise_scale`], else 1).
    pub fn noise_scale(&self) -> f32 {
        self.vla.noise_scale()
    }

    /// Forget the episode [`Policy::act`] was in: the next call starts one (its images are
    /// the first frame).
    pub fn reset(&mut self) {
        self.episode = None;
    }

    /// Plans a chunk for `obs` in the policy's own episode (started by the first call after
    /// [`Policy::reset`] or load): what a user's control loop calls at each re-plan, as
    /// LeRobot's and openpi's policies are called. Report each action executed with
    /// [`Policy::executed`], so the episode's states and gripper toggles are the robot's.
    pub fn act(
        &mut self,
        obs: &Observation<'_>,
        embodiment: Embodiment,
        noise_seed: u64,
    ) -> Result<PolicyOutput, PolicyError> {
        let mut ep = self
            .episode
            .take()
            .unwrap_or_else(|| Episode::new(obs.state));
        ep.keep_first_frame(obs);
        let out = {
            let first = ep.first_frame();
            let pobs = ep.observation(obs, &first, None);
            self.plan(&pobs, embodiment, noise_seed)
        };
        if let Ok(o) = &out {
            ep.planned(o);
        }
        self.episode = Some(ep);
        out
    }

    /// `action` was executed from `state` in the episode of [`Policy::act`].
    pub fn executed(&mut self, state: &[f32; ACTION_DIM], action: &[f32; ACTION_DIM]) {
        self.episode
            .get_or_insert_with(|| Episode::new(state))
            .executed(state, action);
    }

    /// One inference, stateless: the subtask greedily (up to the config's target budget,
    /// stopping at SEP, which ends the subtask in training), then the chunk, denormalised for
    /// `embodiment`. Everything it knows of the episode is in `obs` ([`Episode`] fills it in).
    /// `noise_seed` seeds the flow's starting noise: the same observation and seed give the
    /// same bits.
    pub fn plan(
        &mut self,
        obs: &PolicyObservation<'_>,
        embodiment: Embodiment,
        noise_seed: u64,
    ) -> Result<PolicyOutput, PolicyError> {
        let mut ex = self.example(obs, embodiment)?;
        // The expert's next keypose: the oracle's (a diagnostic), else the adapter's (the
        // keyframes' read-out's for each arm's phase); else the model reads its pixel
        // read-out itself.
        let targets = match &self.adapter {
            Some(a) => a.before(&self.vla, obs, embodiment)?,
            None => None,
        };
        let keyframes = targets.as_ref().map(|t| t.xyz.clone());
        let waypoint_phase = targets.as_ref().map_or(obs.waypoint_phase, |t| t.phase);
        let rotation = targets
            .as_ref()
            .map(|t| t.rotation.clone())
            .unwrap_or_default();
        if let Some(k) = obs.oracle_keypose.map(|k| k.to_vec()).or(keyframes.clone()) {
            ex.keypose_mask = vec![1.0; k.len()];
            ex.keypose = k;
        }
        ex.keypose_rotation = rotation;
        // The keypose prior (`joyra_model::readouts::action_prior`) from the keypose the expert is
        // given: the one above, else the pixel read-out's own.
        if let Some(speed) = PriorSpeed::of(self.vla.config()) {
            let (k, m) = if ex.keypose.is_empty() {
                let k = self.vla.pixel_ridge_prediction(&ex).unwrap_or_default();
                let m = vec![1.0; k.len()];
                (k, m)
            } else {
                (ex.keypose.clone(), ex.keypose_mask.clone())
            };
            let horizon = self.vla.config().flow.horizon;
            ex.action_prior = keypose_prior(
                &self.norm,
                embodiment,
                &k,
                &m,
                &ex.keypose_rotation,
                horizon,
                speed,
            )?;
        }
        let cfg = self.vla.config();
        let budget = if cfg.backbone.subtask_text {
            cfg.backbone.max_target_tokens.saturating_sub(1)
        } else {
            0
        };
        let sep = self.tokenizers.sep_id();
        let inf = self.vla.infer(&ex, budget, sep, noise_seed)?;
        let text: Vec<u32> = inf
            .subtask_tokens
            .iter()
            .copied()
            .take_while(|&t| t != sep && t != self.tokenizers.eos_id())
            .collect();
        let subtask = self.tokenizers.decode_text(&text);
        let mut chunk = inf.actions;
        self.norm
            .decode_actions(embodiment, obs.state, &mut chunk)?;
        let mut actions: Vec<[f32; ACTION_DIM]> = chunk
            .chunks_exact(ACTION_DIM)
            .map(|row| {
                let mut a = [0.0f32; ACTION_DIM];
                a.copy_from_slice(row);
                a
            })
            .collect();
        if let (Some(a), Some(t)) = (&self.adapter, &targets) {
            a.after(t, obs, &mut actions, embodiment);
        }
        // The head's offsets (units of KEYPOSE_SCALE_M) from each arm's hand.
        let keypose = inf.keypose.as_deref().and_then(|k| {
            let arm = |i: usize, at: usize| -> [f32; 3] {
                std::array::from_fn(|j| obs.state[at + j] + KEYPOSE_SCALE_M * k[3 * i + j])
            };
            (k.len() == 6).then(|| [arm(0, 0), arm(1, 6)])
        });
        Ok(PolicyOutput {
            subtask,
            actions,
            keypose,
            readout: keyframes.or(inf.readout),
            waypoint_phase,
        })
    }

    /// The next keypose of each arm from the keyframes' read-out
    /// ([`super::keyframes::KeyframeAdapter`]) for `obs`, as offsets from the current state in
    /// units of 10 cm; `None` for a policy without the read-out or an observation without the
    /// first frame.
    pub fn keyframe_keypose(
        &self,
        obs: &PolicyObservation<'_>,
        embodiment: Embodiment,
    ) -> Result<Option<Vec<f32>>, PolicyError> {
        Ok(KeyframeAdapter {
            gripper_gate: false,
        }
        .before(&self.vla, obs, embodiment)?
        .map(|t| t.xyz))
    }

    /// The keyframes' read-out of an episode's first frame (`first`, one image per camera,
    /// head first), typed by what it reads; `None` for a policy without the read-out.
    pub fn keyframe_readout(
        &self,
        first: &[ImageInput<'_>],
    ) -> Result<Option<KeyframeReadout>, PolicyError> {
        super::keyframes::read_first_frame(&self.vla, first)
    }
}
