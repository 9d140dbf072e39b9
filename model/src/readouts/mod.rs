//! The add-ons beside the paper's architecture, each switched on by its own table of
//! `ModelConfig::readouts` and each off in the presets: [`keypoints`] (spatial-softmax
//! keypoints of the backbone's patches), [`pixel_ridge`] (closed-form read-outs of the next
//! keypose and of the episode's keyframes from the raw pixels), [`keypose`] (an auxiliary
//! regression head) and [`action_prior`] (the glide toward the next keypose the flow models
//! the residual of; data-side, applied by the sampler and added back at inference).
//!
//! The model calls them through [`Readouts`]: the sum of their tokens joins the expert's state
//! token, their auxiliary losses join the stage's loss. Nothing of the paper's blocks knows which
//! add-ons exist.

pub mod action_prior;
pub mod keypoints;
pub mod keypose;
pub mod labels;
pub mod pixel_ridge;

use crate::batch::{Example, KEYPOSE_DIM};
use crate::config::ModelConfig;
use crate::error::ModelError;
use crate::layers::{Builder, Graph};
use crate::tape::NodeId;
use keypoints::SpatialKeypoints;
use keypose::KeyposeHead;
use pixel_ridge::PixelRidge;

/// Which pass a read-out's token is built for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pass {
    /// Training; the seed of the step's flow noise (read-outs draw their own noise from it).
    Train {
        /// The step's noise seed.
        noise_seed: u64,
    },
    /// Inference of one example.
    Infer,
}

/// What a read-out sees of the examples it builds tokens for.
#[derive(Debug, Clone, Copy)]
pub struct TokenInputs<'a> {
    /// The pass.
    pub pass: Pass,
    /// The backbone's final hidden rows.
    pub hidden: NodeId,
    /// Row of `hidden` where each example's image tokens start.
    pub image_rows: &'a [usize],
    /// The examples, one per token row.
    pub examples: &'a [&'a Example],
    /// Each example's index in its micro-batch (seeds its training noise).
    pub indices: &'a [usize],
}

/// What an auxiliary loss sees after the expert ran.
#[derive(Debug, Clone, Copy)]
pub struct LossInputs<'a> {
    /// The examples, one per row of `token`.
    pub examples: &'a [&'a Example],
    /// The read-outs' summed token, one row per example (`None`: no read-out gives one).
    pub token: Option<NodeId>,
    /// The expert's state input, one row per flow draw.
    pub state: NodeId,
    /// The expert's last block at its state token, one row per flow draw.
    pub state_out: NodeId,
    /// Flow draws per example (rows of `state` per example).
    pub draws: usize,
}

/// An auxiliary loss term: its node, its weight in the total and its name for the report.
#[derive(Debug, Clone, Copy)]
pub struct AuxTerm {
    /// The scalar loss node.
    pub node: NodeId,
    /// Its weight in the stage's total.
    pub weight: f32,
    /// Its name (`keypose`).
    pub name: &'static str,
}

/// An add-on beside the paper's VLA: it may add a token to the expert's state token and may add
/// an auxiliary loss. Both default to nothing.
pub trait Readout {
    /// The read-out's name (its config table's).
    fn name(&self) -> &'static str;
    /// Its token for the examples (`n × expert.d_model`), recorded on `g`; `None`: it adds none.
    fn token(&self, _g: &mut Graph<'_>, _at: &TokenInputs<'_>) -> Option<NodeId> {
        None
    }
    /// Its auxiliary loss, recorded on `g` (training only); `None`: it has none, or no example
    /// carries its label.
    fn aux_loss(&self, _g: &mut Graph<'_>, _at: &LossInputs<'_>) -> Option<AuxTerm> {
        None
    }
}

/// The read-outs a config switches on, in the order their parameters are registered.
#[derive(Debug, Clone, Default)]
pub struct Readouts {
    /// The spatial-softmax keypoints (`readouts.keypoints`).
    pub keypoints: Option<SpatialKeypoints>,
    /// The auxiliary keypose head (`readouts.keypose`); training only.
    pub keypose: Option<KeyposeHead>,
    /// The read-out fitted by least squares before training, held fixed
    /// (`readouts.pixel_ridge.frames`).
    pub pixel_ridge: Option<PixelRidge>,
    /// The fitted read-out of the episode's keyframes from its first frame
    /// (`readouts.pixel_ridge.keyframes`); the model never runs it (`deploy`'s policy does, once
    /// per episode, through `Vla::keyframe_prediction`).
    pub keyframe_ridge: Option<PixelRidge>,
}

impl Readouts {
    /// Register the parameters of every read-out `cfg` switches on, after the expert's (so a
    /// config without them keeps the paper's layout).
    pub fn new(bld: &mut Builder<'_>, cfg: &ModelConfig) -> Self {
        let keypoints = SpatialKeypoints::new(bld, cfg);
        let keypose = KeyposeHead::new(bld, cfg);
        let pixel_ridge = PixelRidge::new(bld, cfg);
        let keyframe_ridge = PixelRidge::keyframes(bld, cfg);
        Readouts {
            keypoints,
            keypose,
            pixel_ridge,
            keyframe_ridge,
        }
    }

    /// Every read-out that is on, as the trait, in a fixed order (tokens are summed in it).
    pub fn all(&self) -> Vec<&dyn Readout> {
        let mut v: Vec<&dyn Readout> = Vec::new();
        if let Some(k) = &self.keypoints {
            v.push(k);
        }
        if let Some(p) = &self.pixel_ridge {
            v.push(p);
        }
        if let Some(h) = &self.keypose {
            v.push(h);
        }
        v
    }

    /// Whether any read-out adds to the state token.
    pub fn has_token(&self) -> bool {
        self.keypoints.is_some()
            || self
                .pixel_ridge
                .as_ref()
                .is_some_and(|p| p.has_projection())
    }

    /// The sum of the read-outs' tokens, in [`Readouts::all`]'s order; `None` when none gives one.
    pub fn token(&self, g: &mut Graph<'_>, at: &TokenInputs<'_>) -> Option<NodeId> {
        let mut sum = None;
        for r in self.all() {
            if let Some(t) = r.token(g, at) {
                sum = Some(match sum {
                    None => t,
                    Some(acc) => g.add(acc, t),
                });
            }
        }
        sum
    }

    /// The read-outs' auxiliary losses, each refused by name when not finite.
    pub fn aux_losses(
        &self,
        g: &mut Graph<'_>,
        at: &LossInputs<'_>,
    ) -> Result<Vec<(AuxTerm, f32)>, ModelError> {
        let mut out = Vec::new();
        for r in self.all() {
            if let Some(t) = r.aux_loss(g, at) {
                let value = g.tape.value(g.store.flat(), t.node)[0];
                if !value.is_finite() {
                    return Err(ModelError::NonFinite {
                        what: t.name,
                        value,
                    });
                }
                out.push((t, value));
            }
        }
        Ok(out)
    }
}

/// The next-keypose labels of `examples` and their masks, one row each (zeros where an example
/// has none); `None` when no example is labelled.
pub fn keypose_labels(examples: &[&Example]) -> Option<(Vec<f32>, Vec<f32>)> {
    let n = examples.len();
    let (mut ky, mut km) = (vec![0.0f32; n * KEYPOSE_DIM], vec![0.0f32; n * KEYPOSE_DIM]);
    for (j, e) in examples.iter().enumerate() {
        if e.keypose.len() == KEYPOSE_DIM && e.keypose_mask.len() == KEYPOSE_DIM {
            ky[j * KEYPOSE_DIM..(j + 1) * KEYPOSE_DIM].copy_from_slice(&e.keypose);
            km[j * KEYPOSE_DIM..(j + 1) * KEYPOSE_DIM].copy_from_slice(&e.keypose_mask);
        }
    }
    km.iter().any(|&m| m > 0.0).then_some((ky, km))
}
