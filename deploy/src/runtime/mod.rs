//! The robot runtime: the policy wrapper ([`policy`]), the control loop shared by the robot and
//! evaluation ([`control`]), the robot process on zenoh that receives, verifies and hot-swaps
//! promoted policies ([`robot`]), and the CLI of `joyra robot | eval | promote | rollback`
//! ([`cli`]).
//!
//! It must not pull in the training loop (no worker, no coordinator) and must never run a
//! policy that did not verify.
//!
//! # Overview
//! - [`policy::Policy::load`]`(dir, &key)` verifies and loads a policy export;
//!   [`policy::Policy::act`] maps an observation to a denormalised chunk.
//! - [`episode::Episode`] is what a policy remembers of its episode (first frame, past
//!   states, gripper toggles, waypoint phase): `Episode::new(start)`, then `act` and
//!   `executed` per tick; the policy itself stays stateless and swappable.
//! - [`control::PolicySlot`] holds the active policy; [`control::run_episode`] is the loop.
//! - [`keypose_oracle::KeyposeOracle`]: the training label at the policy's own states, for
//!   evaluation's diagnostics only.
//! - [`waypoint_phase::WaypointPhase`]: which waypoint each arm heads for next, for a policy
//!   that reads an episode's waypoints (`ModelConfig::keyframe_waypoints`).
//! - [`initial_policy`] writes a signed export of a freshly initialised model (tests, and the
//!   quickstart's baseline).

pub mod cli;
pub mod control;
pub mod episode;
pub mod keyframes;
pub mod notice;
pub mod policy;
pub mod policy_error;
pub mod robot;
pub mod waypoint_phase;

use std::path::Path;

use ed25519_dalek::SigningKey;
use joyra_model::action_space::{Embodiment, ACTION_DIM};
use joyra_model::config::ModelConfig;
use joyra_model::normalize::{EmbodimentStats, NormStats};
use joyra_model::tokens::{
    FastConfig, FastTokenizer, LocationTokenizer, TextTokenizer, Tokenizers,
};
use joyra_model::vla::Vla;

use policy::{export_vla, ActionSpaceSpec, ExportParts, PolicyError};

/// Tokenizers with no learned merges (bytes-only text, 32 location bins, a FAST tokenizer fit
/// on zero chunks) for a policy of `horizon` steps.
pub fn plain_tokenizers(horizon: usize) -> Result<Tokenizers, PolicyError> {
    let mut fast_cfg = FastConfig {
        horizon,
        action_dim: ACTION_DIM,
        scale: 10.0,
        vocab_size: 64,
    };
    fast_cfg.vocab_size = fast_cfg.alphabet_size().max(64);
    let zeros = vec![0.0f32; horizon * ACTION_DIM];
    let fast = FastTokenizer::train(std::iter::once(&zeros[..]), fast_cfg)?;
    Ok(Tokenizers::new(
        TextTokenizer::bytes_only(),
        LocationTokenizer::new(32)?,
        fast,
    ))
}

/// Writes a signed export of a freshly initialised policy (`config` by name, `seed`) for the
/// G1 embodiments with identity normalisation at `out_dir`; returns its digest. This is the
/// untrained baseline, not a trained policy.
pub fn initial_policy(
    out_dir: &Path,
    config: &str,
    seed: u64,
    embodiments: &[Embodiment],
    key: &SigningKey,
) -> Result<String, PolicyError> {
    let base = ModelConfig::named(config)?;
    initial_policy_of(
        out_dir,
        &base,
        &format!("init-{config}-{seed}"),
        seed,
        embodiments,
        &policy::RunSettings::default(),
        key,
    )
}

/// [`initial_policy`] of any model config (its vocabulary replaced by the plain tokenizers'),
/// exported as `source` with `run_settings`: the untrained baseline of a trained policy.
pub fn initial_policy_of(
    out_dir: &Path,
    base: &ModelConfig,
    source: &str,
    seed: u64,
    embodiments: &[Embodiment],
    run_settings: &policy::RunSettings,
    key: &SigningKey,
) -> Result<String, PolicyError> {
    let tokenizers = plain_tokenizers(base.flow.horizon)?;
    let cfg = base.clone().with_vocab_size(tokenizers.vocab_size());
    let vla = Vla::new(cfg, seed)?;
    let mut norm = NormStats::new();
    for &e in embodiments {
        norm.insert(e, EmbodimentStats::default());
    }
    let spec = ActionSpaceSpec::unified(embodiments);
    export_vla(
        out_dir,
        &vla,
        &ExportParts {
            norm: &norm,
            tokenizers: &tokenizers,
            action_space: &spec,
            source_checkpoint: source,
            source_manifest_sha256: &"0".repeat(64),
            run_settings,
            training_seeds: &joyra_sampler::splits::SeedRanges::new(),
        },
        key,
    )
}
