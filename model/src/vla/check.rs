//! [`Vla::check_example`]: an example's shapes and values against the config, before any
//! forward pass, so bad data gets an error naming the field rather than a panic.

use super::*;
use crate::batch::KEYPOSE_DIM;

impl Vla {
    /// Check one example against the config.
    pub fn check_example(&self, index: usize, e: &Example) -> Result<(), ModelError> {
        let c = &self.cfg;
        let bad = |field, reason: String| {
            Err(ModelError::BadExample {
                index,
                field,
                reason,
            })
        };
        if e.images.len() != c.backbone.n_cameras {
            return bad(
                "images",
                format!(
                    "{} camera views, the config has {}",
                    e.images.len(),
                    c.backbone.n_cameras
                ),
            );
        }
        let img_len = 3 * c.backbone.image_size * c.backbone.image_size;
        for (k, im) in e.images.iter().enumerate() {
            if im.len() != img_len {
                return bad(
                    "images",
                    format!(
                        "view {k} has {} values, expected 3×{}×{} = {img_len}",
                        im.len(),
                        c.backbone.image_size,
                        c.backbone.image_size
                    ),
                );
            }
            if !is_finite(im) {
                return bad("images", format!("view {k} holds a non-finite value"));
            }
        }
        if e.prefix_tokens.len() > c.backbone.max_prefix_tokens {
            return bad(
                "prefix_tokens",
                format!(
                    "{} tokens, at most {}",
                    e.prefix_tokens.len(),
                    c.backbone.max_prefix_tokens
                ),
            );
        }
        if e.target_tokens.len() > c.backbone.max_target_tokens {
            return bad(
                "target_tokens",
                format!(
                    "{} tokens, at most {}",
                    e.target_tokens.len(),
                    c.backbone.max_target_tokens
                ),
            );
        }
        for (field, toks) in [
            ("prefix_tokens", &e.prefix_tokens),
            ("target_tokens", &e.target_tokens),
        ] {
            if let Some((j, t)) = toks
                .iter()
                .enumerate()
                .find(|(_, &t)| t as usize >= c.backbone.vocab_size)
            {
                return bad(
                    field,
                    format!(
                        "token {j} is id {t}, outside the vocabulary of {}",
                        c.backbone.vocab_size
                    ),
                );
            }
        }
        if e.target_mask.len() != e.target_tokens.len() {
            return bad(
                "target_mask",
                format!(
                    "{} weights for {} target tokens",
                    e.target_mask.len(),
                    e.target_tokens.len()
                ),
            );
        }
        if !is_finite(&e.target_mask) || e.target_mask.iter().any(|&w| w < 0.0) {
            return bad(
                "target_mask",
                "weights must be finite and non-negative".into(),
            );
        }
        if e.expert_visible_targets > e.target_tokens.len() {
            return bad(
                "expert_visible_targets",
                format!(
                    "{} of {} target tokens",
                    e.expert_visible_targets,
                    e.target_tokens.len()
                ),
            );
        }
        if e.state.len() != c.state_len() || !is_finite(&e.state) {
            return bad(
                "state",
                format!(
                    "{} values (must be {}: s_t and {} motions of {ACTION_DIM}, finite)",
                    e.state.len(),
                    c.state_len(),
                    c.expert.state_history
                ),
            );
        }
        if !e.actions.is_empty() && e.actions.len() != c.chunk_len() {
            return bad(
                "actions",
                format!(
                    "{} values, expected 0 or {}×{ACTION_DIM} = {}",
                    e.actions.len(),
                    c.flow.horizon,
                    c.chunk_len()
                ),
            );
        }
        if !is_finite(&e.actions) {
            return bad("actions", "a non-finite value".into());
        }
        if e.action_mask.len() != e.actions.len() {
            return bad(
                "action_mask",
                format!(
                    "{} values for {} actions",
                    e.action_mask.len(),
                    e.actions.len()
                ),
            );
        }
        if !is_finite(&e.action_mask) || e.action_mask.iter().any(|&m| m < 0.0) {
            return bad(
                "action_mask",
                "values must be finite and non-negative".into(),
            );
        }
        if !e.keypose.is_empty() && (e.keypose.len() != KEYPOSE_DIM || !is_finite(&e.keypose)) {
            return bad(
                "keypose",
                format!(
                    "{} values, expected 0 or {KEYPOSE_DIM}, finite",
                    e.keypose.len()
                ),
            );
        }
        if !e.action_prior.is_empty()
            && (e.action_prior.len() != c.chunk_len() || !is_finite(&e.action_prior))
        {
            return bad(
                "action_prior",
                format!(
                    "{} values, expected {} (horizon × {ACTION_DIM}), all finite",
                    e.action_prior.len(),
                    c.chunk_len()
                ),
            );
        }
        if c.readouts.action_prior.m_per_step.is_some()
            && e.action_prior.is_empty()
            && !e.actions.is_empty()
        {
            return bad(
                "action_prior",
                "the config has a keypose prior (keypose_prior_m_per_step) but the example \
                 carries none"
                    .into(),
            );
        }
        if e.keypose_mask.len() != e.keypose.len()
            || !is_finite(&e.keypose_mask)
            || e.keypose_mask.iter().any(|&m| m < 0.0)
        {
            return bad(
                "keypose_mask",
                format!(
                    "{} values for {} keypose values (finite, non-negative)",
                    e.keypose_mask.len(),
                    e.keypose.len()
                ),
            );
        }
        Ok(())
    }
}
