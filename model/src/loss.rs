//! The stage losses (paper §Training Recipe) as ONE configuration, [`StageLoss`], used by the
//! one training loop, and the [`LossReport`] a step returns.
//!
//! - Stage 1 (VLM co-pretraining): next-token NLL under the loss mask M (subtask text, FAST
//!   tokens, VQA answers): `Σ_j M_j·(−log p(y_j | ·)) / Σ_j M_j` over the micro-batch.
//! - Stage 2 (VLA co-pretraining): `α·NLL + flow`.
//! - Stage 3 (post-training): flow only.
//!
//! With `ModelConfig::keypose_weight > 0` every stage with a flow term also adds the weight
//! times the keypose head's masked MSE (`crate::readouts::keypose`).
//!
//! The flow term is the masked MSE `Σ m·(v − (ω − a))² / Σ m` over every action element of the
//! micro-batch (unrealised dimensions and padded steps have m = 0), not a plain mean. A term
//! whose mask sums to zero in a micro-batch is absent (None) and contributes nothing.

/// Which loss a step optimises.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "stage", rename_all = "snake_case")]
pub enum StageLoss {
    /// NLL only.
    Stage1,
    /// `alpha·NLL + flow`.
    Stage2 {
        /// The NLL multiplier α.
        alpha: f32,
    },
    /// Flow matching only.
    Stage3,
}

impl StageLoss {
    /// The NLL weight (0 when the stage has no NLL term).
    pub fn nll_weight(&self) -> f32 {
        match self {
            StageLoss::Stage1 => 1.0,
            StageLoss::Stage2 { alpha } => *alpha,
            StageLoss::Stage3 => 0.0,
        }
    }
    /// Whether the NLL term is computed.
    pub fn has_nll(&self) -> bool {
        !matches!(self, StageLoss::Stage3)
    }
    /// Whether the flow term is computed.
    pub fn has_flow(&self) -> bool {
        !matches!(self, StageLoss::Stage1)
    }
    /// The stage number, 1–3.
    pub fn number(&self) -> u8 {
        match self {
            StageLoss::Stage1 => 1,
            StageLoss::Stage2 { .. } => 2,
            StageLoss::Stage3 => 3,
        }
    }
}

/// The losses of one micro-batch.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct LossReport {
    /// The optimised loss (`nll_weight·nll + flow`).
    pub total: f32,
    /// Mean NLL per counted token, if the stage has it and a token counted.
    pub nll: Option<f32>,
    /// Masked flow MSE, if the stage has it and an element counted.
    pub flow: Option<f32>,
    /// Masked keypose MSE (the auxiliary head, `ModelConfig::keypose_weight`), if the model
    /// has the head and a label counted; the total holds it times the weight.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub keypose: Option<f32>,
    /// Σ M over the micro-batch (counted target tokens), for weighting across micro-batches.
    pub nll_tokens: f32,
    /// Σ m over the micro-batch (counted action elements, every flow draw counted).
    pub flow_elements: f32,
}
