//! The stage plan: everything a worker needs to run one stage of a job.

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::PathBuf;

/// The loss a stage optimises (paper §Training Recipe).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LossKind {
    /// Stage 1: next-token NLL over text and FAST action tokens.
    Nll,
    /// Stage 2: α·NLL + flow matching.
    NllFlow,
    /// Stage 3: flow matching only.
    Flow,
}

/// A learning-rate schedule: linear warmup to `peak`, then cosine decay to `floor` at the
/// stage's last step.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LrSchedule {
    /// The peak learning rate.
    pub peak: f64,
    /// Linear warmup steps from 0 to `peak`.
    pub warmup_steps: u64,
    /// The cosine floor reached at the stage's last step.
    pub floor: f64,
}

impl LrSchedule {
    /// The learning rate at `step` (0-based) of a stage of `total_steps`: warmup
    /// `peak·(step+1)/warmup`, then `floor + (peak−floor)·(1+cos(π·p))/2` with
    /// `p = (step−warmup)/(total−warmup)` clamped to [0, 1].
    pub fn at(&self, step: u64, total_steps: u64) -> f64 {
        if step < self.warmup_steps {
            return self.peak * (step + 1) as f64 / self.warmup_steps as f64;
        }
        let span = total_steps.saturating_sub(self.warmup_steps).max(1) as f64;
        let p = ((step - self.warmup_steps) as f64 / span).clamp(0.0, 1.0);
        self.floor + (self.peak - self.floor) * 0.5 * (1.0 + (std::f64::consts::PI * p).cos())
    }
}

/// One data source the job reads: a name (`web`, `human`, `sim`, `real`, or any) and
/// the directory of its MCAP files.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct SourcePlan {
    /// The source's name, as mixtures refer to it.
    pub name: String,
    /// The directory holding its MCAP files (absolute).
    pub dir: PathBuf,
    /// Whether its episodes count toward the normalisation statistics (`[data] stats_from`;
    /// when every source does, the statistics are those of all the data).
    #[serde(default = "stats_default")]
    pub stats: bool,
}

fn stats_default() -> bool {
    true
}

/// One source's share of a stage's mixture: a constant weight, or a piecewise-linear
/// schedule over the stage's steps.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MixtureEntry {
    /// The source's name (one of [`StagePlan::sources`]).
    pub source: String,
    /// The weight before any schedule applies (and always, without one).
    pub weight: f64,
    /// `(step, weight)` knots, steps strictly increasing: the weight is interpolated
    /// linearly between knots and held constant outside them. Empty: constant `weight`.
    pub schedule: Vec<(u64, f64)>,
}

impl MixtureEntry {
    /// This source's (unnormalised) weight at `step`.
    pub fn weight_at(&self, step: u64) -> f64 {
        let knots = &self.schedule;
        match (knots.first(), knots.last()) {
            (Some(&(s0, w0)), Some(&(sn, wn))) => {
                if step <= s0 {
                    return w0;
                }
                if step >= sn {
                    return wn;
                }
                for pair in knots.windows(2) {
                    let ((a, wa), (b, wb)) = (pair[0], pair[1]);
                    if step >= a && step <= b {
                        let t = (step - a) as f64 / (b - a).max(1) as f64;
                        return wa + (wb - wa) * t;
                    }
                }
                wn
            }
            _ => self.weight,
        }
    }
}

/// Checkpoint cadence and retention for a job.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckpointPlan {
    /// The directory checkpoints are committed under (absolute).
    pub dir: PathBuf,
    /// Rank 0 commits a checkpoint every this many steps (and at each stage's end).
    pub every_steps: u64,
    /// Keep the last K checkpoints.
    pub keep_last: u32,
    /// Also keep the best N by `best_metric`.
    pub keep_best: u32,
    /// The metric "best" ranks by (lower is better), e.g. `loss`.
    pub best_metric: String,
}

/// The model a job trains: a named config (`tiny`, `small`, `base`) and overrides of its
/// fields by name.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelPlan {
    /// The named config.
    pub config: String,
    /// Field overrides (`d_model = 96`, ...), applied by the model crate's config.
    pub overrides: BTreeMap<String, serde_json::Value>,
    /// Fine-tuning: a checkpoint directory (absolute) whose weights (its moving average where
    /// it has one: what its policy export carries), normalisation statistics and tokenizers
    /// the job's first stage starts from, instead of a fresh initialisation and statistics of
    /// the job's own data. The model must have the checkpoint's shapes.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init_from: Option<PathBuf>,
    /// With `init_from`: parameters (by name prefix) not loaded from the checkpoint but fitted
    /// again before the first step (a fitted read-out whose labels changed; the rest of the
    /// model did not). Empty: load everything.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub refit: Vec<String>,
}

/// Everything one stage needs, identical for every rank of the group.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StagePlan {
    /// The stage, 1–3.
    pub stage: u8,
    /// The model.
    pub model: ModelPlan,
    /// The job's seed: the sampler's global batch is fixed by (seed, stage, step).
    pub seed: u64,
    /// Every source the job knows.
    pub sources: Vec<SourcePlan>,
    /// This stage's mixture.
    pub mixture: Vec<MixtureEntry>,
    /// The stage's steps.
    pub steps: u64,
    /// Samples per global batch (summed over ranks).
    pub global_batch: u32,
    /// Fixed micro-batches per global batch (W·2^k for every world size W the job runs at);
    /// rank r of W takes micro-batches `[r·M/W, (r+1)·M/W)`.
    pub micro_batches: u32,
    /// The learning-rate schedule.
    pub lr: LrSchedule,
    /// AdamW weight decay.
    pub weight_decay: f64,
    /// Global gradient-norm clip (0 = none).
    pub clip_grad_norm: f64,
    /// Decay of the moving average of the weights that checkpoints carry and policies are
    /// exported with (0 = none; `joyra_model::ema`).
    #[serde(default)]
    pub ema_decay: f64,
    /// The weight α of the NLL term in stage 2 (ignored by other losses).
    pub alpha: f64,
    /// Oversampling of each episode's first ticks (none: every frame as often as any other).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub early_frames: Option<EarlyFrames>,
    /// The loss.
    pub loss: LossKind,
    /// Checkpoint cadence and retention.
    pub checkpoint: CheckpointPlan,
}

/// A stage's oversampling of the first ticks of every episode: a fixed, seeded `fraction` of
/// the sample indices are read at frame `t mod ticks` in place of their own frame `t`
/// (`joyra_sampler::loader::SampleReader::with_early_frames`). At an episode's first ticks the
/// hand has not moved yet, so only the cameras say where the task's object is: these are the
/// frames that teach a policy to look, and uniform sampling gives them about `ticks / frames`
/// of the batch (a twentieth for 10 of ~200 ticks).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EarlyFrames {
    /// The window: frames `0..ticks` of each episode (≥ 1).
    pub ticks: u32,
    /// The share of samples moved into the window, in [0, 1].
    pub fraction: f64,
}
