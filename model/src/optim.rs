//! AdamW (decoupled weight decay) with a linear warm-up + cosine learning-rate schedule and
//! global-norm gradient clipping, over flat slices (the layout of [`crate::params::ParamStore`]).
//! Deterministic: the norm is summed in f64 in index order, the update is elementwise.
//!
//! It must not own the parameters or the gradients: the caller (the trainer) passes them in,
//! after the collective has reduced the gradient buffer.

use crate::error::ModelError;

/// Linear warm-up from 0 to `peak_lr` over `warmup_steps`, then a cosine decay to `min_lr` at
/// `total_steps` (held there after).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LrSchedule {
    /// Learning rate at the end of warm-up.
    pub peak_lr: f32,
    /// Learning rate at and after `total_steps`.
    pub min_lr: f32,
    /// Warm-up steps.
    pub warmup_steps: u64,
    /// Total steps of the stage.
    pub total_steps: u64,
}

impl LrSchedule {
    /// A constant learning rate.
    pub fn constant(lr: f32) -> Self {
        LrSchedule {
            peak_lr: lr,
            min_lr: lr,
            warmup_steps: 0,
            total_steps: 0,
        }
    }
    /// The learning rate of step `step` (0-based).
    pub fn lr(&self, step: u64) -> f32 {
        if step < self.warmup_steps {
            return self.peak_lr * (step + 1) as f32 / self.warmup_steps as f32;
        }
        if self.total_steps <= self.warmup_steps || step >= self.total_steps {
            return if self.total_steps <= self.warmup_steps {
                self.peak_lr
            } else {
                self.min_lr
            };
        }
        let p = (step - self.warmup_steps) as f64 / (self.total_steps - self.warmup_steps) as f64;
        let c = 0.5 * (1.0 + (std::f64::consts::PI * p).cos());
        (self.min_lr as f64 + (self.peak_lr - self.min_lr) as f64 * c) as f32
    }
}

/// AdamW hyper-parameters.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AdamWConfig {
    /// The schedule.
    pub schedule: LrSchedule,
    /// β₁.
    pub beta1: f32,
    /// β₂.
    pub beta2: f32,
    /// ε.
    pub eps: f32,
    /// Decoupled weight decay (applied where the decay mask is 1).
    pub weight_decay: f32,
    /// Clip the global gradient norm to this (None: no clipping).
    pub max_grad_norm: Option<f32>,
}

impl Default for AdamWConfig {
    fn default() -> Self {
        AdamWConfig {
            schedule: LrSchedule {
                peak_lr: 3e-4,
                min_lr: 3e-5,
                warmup_steps: 100,
                total_steps: 10_000,
            },
            beta1: 0.9,
            beta2: 0.95,
            eps: 1e-8,
            weight_decay: 0.01,
            max_grad_norm: Some(1.0),
        }
    }
}

/// What one optimiser step did.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StepStats {
    /// The learning rate used.
    pub lr: f32,
    /// Global gradient norm before clipping.
    pub grad_norm: f32,
    /// Whether clipping scaled the gradient.
    pub clipped: bool,
}

/// AdamW state: first and second moments and the step count.
#[derive(Debug, Clone)]
pub struct AdamW {
    /// Hyper-parameters.
    pub cfg: AdamWConfig,
    m: Vec<f32>,
    v: Vec<f32>,
    decay_mask: Vec<f32>,
    step: u64,
}

/// The global L2 norm of a flat buffer, summed in f64 in index order.
pub fn global_norm(g: &[f32]) -> f32 {
    g.iter()
        .map(|&x| (x as f64) * (x as f64))
        .sum::<f64>()
        .sqrt() as f32
}

impl AdamW {
    /// Fresh state for `decay_mask.len()` parameters (see [`crate::params::ParamStore::decay_mask`]).
    pub fn new(cfg: AdamWConfig, decay_mask: Vec<f32>) -> Self {
        let n = decay_mask.len();
        AdamW {
            cfg,
            m: vec![0.0; n],
            v: vec![0.0; n],
            decay_mask,
            step: 0,
        }
    }

    /// Steps taken.
    pub fn step_count(&self) -> u64 {
        self.step
    }

    /// First moments (checkpointing).
    pub fn m(&self) -> &[f32] {
        &self.m
    }

    /// Second moments (checkpointing).
    pub fn v(&self) -> &[f32] {
        &self.v
    }

    /// Restore the state saved by a checkpoint.
    pub fn load_state(&mut self, m: &[f32], v: &[f32], step: u64) -> Result<(), ModelError> {
        let n = self.m.len();
        if m.len() != n {
            return Err(ModelError::BufferLen {
                what: "AdamW first moment",
                expected: n,
                got: m.len(),
            });
        }
        if v.len() != n {
            return Err(ModelError::BufferLen {
                what: "AdamW second moment",
                expected: n,
                got: v.len(),
            });
        }
        self.m.copy_from_slice(m);
        self.v.copy_from_slice(v);
        self.step = step;
        Ok(())
    }

    /// One update of `params` from `grads` (same layout); clips the global norm first.
    pub fn step(&mut self, params: &mut [f32], grads: &[f32]) -> Result<StepStats, ModelError> {
        let n = self.m.len();
        if params.len() != n {
            return Err(ModelError::BufferLen {
                what: "parameters",
                expected: n,
                got: params.len(),
            });
        }
        if grads.len() != n {
            return Err(ModelError::BufferLen {
                what: "gradients",
                expected: n,
                got: grads.len(),
            });
        }
        let norm = global_norm(grads);
        if !norm.is_finite() {
            return Err(ModelError::NonFinite {
                what: "gradient norm",
                value: norm,
            });
        }
        let (scale, clipped) = match self.cfg.max_grad_norm {
            Some(mx) if norm > mx => (mx / (norm + 1e-6), true),
            _ => (1.0, false),
        };
        let lr = self.cfg.schedule.lr(self.step);
        self.step += 1;
        let (b1, b2) = (self.cfg.beta1, self.cfg.beta2);
        let bc1 = 1.0 - (b1 as f64).powi(self.step as i32);
        let bc2 = 1.0 - (b2 as f64).powi(self.step as i32);
        let step_size = (lr as f64 / bc1) as f32;
        let inv_bc2_sqrt = (1.0 / bc2.sqrt()) as f32;
        let wd = lr * self.cfg.weight_decay;
        let eps = self.cfg.eps;
        for i in 0..n {
            let g = grads[i] * scale;
            let m = b1 * self.m[i] + (1.0 - b1) * g;
            let v = b2 * self.v[i] + (1.0 - b2) * g * g;
            self.m[i] = m;
            self.v[i] = v;
            let p = params[i] * (1.0 - wd * self.decay_mask[i]);
            params[i] = p - step_size * m / ((v.sqrt() * inv_bc2_sqrt) + eps);
        }
        Ok(StepStats {
            lr,
            grad_norm: norm,
            clipped,
        })
    }
}
