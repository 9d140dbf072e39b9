//! A policy export: a trained checkpoint (or a [`Vla`]) written as a signed policy directory
//! with its normalisation statistics, tokenizers and action-space spec.

use super::*;

/// Everything [`export_vla`] writes besides the weights.
#[derive(Debug, Clone, Copy)]
pub struct ExportParts<'a> {
    /// Normalisation statistics.
    pub norm: &'a NormStats,
    /// The joint tokenizers.
    pub tokenizers: &'a Tokenizers,
    /// The action-space spec.
    pub action_space: &'a ActionSpaceSpec,
    /// Id of the checkpoint the weights come from.
    pub source_checkpoint: &'a str,
    /// That checkpoint's manifest sha256 (hex).
    pub source_manifest_sha256: &'a str,
    /// How the deployed policy runs.
    pub run_settings: &'a RunSettings,
    /// The scene seeds the weights were trained on (none: an untrained policy).
    pub training_seeds: &'a SeedRanges,
}

fn json<T: Serialize>(what: &'static str, v: &T) -> Result<serde_json::Value, PolicyError> {
    serde_json::to_value(v).map_err(|e| PolicyError::Part {
        dir: String::new(),
        part: what,
        why: e.to_string(),
    })
}

/// Writes a signed policy export of `vla` at `out_dir` (which must not exist) through the
/// checkpoint crate's [`export_policy`]; returns the manifest digest.
pub fn export_vla(
    out_dir: &Path,
    vla: &Vla,
    parts: &ExportParts<'_>,
    key: &SigningKey,
) -> Result<String, PolicyError> {
    let weights = TensorRef::all(vla.params().iter());
    let model_config = json("model_config.json", vla.config())?;
    let norm_stats = json("norm_stats.json", parts.norm)?;
    let tokenizer = json("tokenizer.json", parts.tokenizers)?;
    let action_space = json("action_space.json", parts.action_space)?;
    parts
        .run_settings
        .validate()
        .map_err(|why| PolicyError::Part {
            dir: out_dir.display().to_string(),
            part: "run_settings.json",
            why,
        })?;
    let run_settings = json("run_settings.json", parts.run_settings)?;
    let inputs = PolicyInputs {
        source_checkpoint: parts.source_checkpoint,
        source_manifest_sha256: parts.source_manifest_sha256,
        weights: &weights,
        model_config: &model_config,
        norm_stats: &norm_stats,
        tokenizer: &tokenizer,
        action_space: &action_space,
        run_settings: &run_settings,
        training_seeds: &parts.training_seeds.pairs(),
    };
    let verify = |source| PolicyError::Verify {
        dir: out_dir.display().to_string(),
        source: Box::new(source),
    };
    export_policy(out_dir, &inputs, key).map_err(verify)?;
    let bytes = std::fs::read(out_dir.join(joyra_checkpoint::policy::POLICY_MANIFEST_FILE))
        .map_err(|e| PolicyError::Part {
            dir: out_dir.display().to_string(),
            part: "policy.json",
            why: e.to_string(),
        })?;
    use sha2::Digest;
    Ok(hex::encode(sha2::Sha256::digest(&bytes)))
}

/// Which of a checkpoint's weights a policy export takes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ExportWeights {
    /// The moving average of the weights when the checkpoint carries one
    /// ([`joyra_checkpoint::EMA_TENSOR`]), else the raw weights: the default.
    PreferEma,
    /// The raw weights (what training goes on from).
    Raw,
}

/// How [`export_checkpoint_with`] exports: which weights, and the policy's run settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExportOptions {
    /// Which weights.
    pub weights: ExportWeights,
    /// The run settings written beside the weights.
    pub run_settings: RunSettings,
}

impl Default for ExportOptions {
    fn default() -> Self {
        ExportOptions {
            weights: ExportWeights::PreferEma,
            run_settings: RunSettings::default(),
        }
    }
}

/// [`export_checkpoint_with`] taking the moving average of the weights where there is one.
pub fn export_checkpoint(
    ckpt_dir: &Path,
    out_dir: &Path,
    embodiments: &[Embodiment],
    key: &SigningKey,
) -> Result<(String, bool), PolicyError> {
    export_checkpoint_with(
        ckpt_dir,
        out_dir,
        embodiments,
        key,
        &ExportOptions::default(),
    )
}

/// Exports the training checkpoint at `ckpt_dir` (a checkpoint-crate checkpoint: its parent is
/// the store, its name the id) as a signed policy at `out_dir`: the model tensors (the moving
/// average's with [`ExportWeights::PreferEma`] where the checkpoint has one; the policy's
/// source then reads `<id> (EMA <decay>)`), the manifest's model config, and the checkpoint's
/// `norm_stats.json` / `tokenizer.json` extra files (identity statistics for `embodiments` and
/// plain tokenizers where it has none). Returns the digest and whether the checkpoint carried
/// its own statistics and tokenizer. `opts` gives the run settings ([`ExportOptions`]); the
/// weights do not depend on them.
pub fn export_checkpoint_with(
    ckpt_dir: &Path,
    out_dir: &Path,
    embodiments: &[Embodiment],
    key: &SigningKey,
    opts: &ExportOptions,
) -> Result<(String, bool), PolicyError> {
    let verify = |source| PolicyError::Verify {
        dir: ckpt_dir.display().to_string(),
        source: Box::new(source),
    };
    let (store_dir, id) = match (
        ckpt_dir.parent(),
        ckpt_dir.file_name().and_then(|n| n.to_str()),
    ) {
        (Some(p), Some(id)) => (p, id),
        _ => {
            return Err(PolicyError::Part {
                dir: ckpt_dir.display().to_string(),
                part: "checkpoint path",
                why: "needs a store directory and a UTF-8 id".into(),
            })
        }
    };
    let store = joyra_checkpoint::Store::open(store_dir).map_err(verify)?;
    let loaded = store.load(id).map_err(verify)?;
    let cfg: ModelConfig = part(
        ckpt_dir,
        "model_config",
        loaded.manifest().model_config.clone(),
    )?;
    let mut vla = Vla::new(cfg.clone(), 0)?;
    let names: Vec<String> = vla.params().iter().map(|(n, _, _)| n.to_string()).collect();
    for name in names {
        let t = loaded.model().get(&name).map_err(verify)?;
        vla.params_mut().load_named(&name, t.data)?;
    }
    let mut source = id.to_string();
    if opts.weights == ExportWeights::PreferEma {
        if let Ok(t) = loaded.optim().get(joyra_checkpoint::EMA_TENSOR) {
            vla.params_mut().load_flat(t.data)?;
            let decay = loaded.manifest().rng_state.get("ema_decay");
            source = match decay.and_then(|d| d.as_f64()) {
                // Stored from the trainer's f32: print it the way it was written (0.999).
                Some(d) => format!("{id} (EMA {})", d as f32),
                None => format!("{id} (EMA)"),
            };
        }
    }
    let (norm, tokenizers, own) = match (
        loaded.extra("norm_stats.json"),
        loaded.extra("tokenizer.json"),
    ) {
        (Ok(n), Ok(t)) => {
            let norm = NormStats::from_json(&String::from_utf8_lossy(&n))?;
            let tok = Tokenizers::from_json(&String::from_utf8_lossy(&t))?;
            (norm, tok, true)
        }
        _ => {
            let mut norm = NormStats::new();
            for &e in embodiments {
                norm.insert(e, joyra_model::normalize::EmbodimentStats::default());
            }
            (
                norm,
                crate::runtime::plain_tokenizers(cfg.flow.horizon)?,
                false,
            )
        }
    };
    if tokenizers.vocab_size() > cfg.backbone.vocab_size {
        return Err(PolicyError::Part {
            dir: ckpt_dir.display().to_string(),
            part: "tokenizer",
            why: format!(
                "vocabulary of {} ids exceeds the model's {}",
                tokenizers.vocab_size(),
                cfg.backbone.vocab_size
            ),
        });
    }
    let spec = ActionSpaceSpec::unified(embodiments);
    let digest = export_vla(
        out_dir,
        &vla,
        &ExportParts {
            norm: &norm,
            tokenizers: &tokenizers,
            action_space: &spec,
            source_checkpoint: &source,
            source_manifest_sha256: loaded.manifest_sha256(),
            run_settings: &opts.run_settings,
            training_seeds: &SeedRanges::from_pairs(&loaded.manifest().training_seeds),
        },
        key,
    )?;
    Ok((digest, own))
}
