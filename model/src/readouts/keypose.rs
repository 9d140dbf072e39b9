//! [`KeyposeHead`]: an auxiliary head that regresses each arm's next keypose (where the
//! demonstration next grasps or releases, as an offset from the hand; `Example::keypose`)
//! from the keypoint token and the state, when `ModelConfig::keypose_weight > 0`.
//!
//! `ŷ = W₂·GELU(W₁·kp + W_s·s + b₁) + b₂`, `kp` the keypoint token the expert's state token
//! gets (patch and pixel keypoints summed), `s` the normalised state. Its masked MSE against
//! the label, times the weight, is added to the flow loss. The flow teaches the keypoints
//! *where* only through action chunks whose far end also says *when* (how many ticks until
//! the hand stops); the keypose is the where alone, so the keypoints get a direct, dense
//! reason to find the object the task goes to next, as PerAct and C2F-ARM predict a next key
//! pose. It is built from the tape's matmul and GELU, so its gradient is those ops' (checked
//! against finite differences through the whole model).
//!
//! With `ModelConfig::keypose_source = expert` the head reads, in place of the keypoint token,
//! the expert's last block's output at the state token, once per flow draw: a row that has
//! attended to the instruction and every camera patch. The keypoint token does not know the
//! task, so a head on it cannot tell which object to look for (it measured no better
//! than one fit on the state alone without the task); the expert's row does, and the target
//! then trains the very attention the flow acts through.
//!
//! It must not feed the flow: the policy acts exactly as without it, only its keypoints (or
//! the expert) were trained with the extra target. Inference never runs it.

use crate::batch::KEYPOSE_DIM;
use crate::config::{KeyposeSource, ModelConfig};
use crate::layers::{Builder, Graph, Linear};
use crate::tape::NodeId;

/// The keypose head's parameters. See the module doc.
#[derive(Debug, Clone)]
pub struct KeyposeHead {
    /// The features it reads (the keypoint token, or the expert's state row) → hidden,
    /// `d_e → keypose_hidden`, with the bias b₁.
    pub from_features: Linear,
    /// State → hidden, `state_len → keypose_hidden`.
    pub from_state: Linear,
    /// Hidden → the keypose, `keypose_hidden → KEYPOSE_DIM`.
    pub out: Linear,
    /// What it reads.
    pub source: KeyposeSource,
    /// Its loss's weight in the stage's total.
    pub weight: f32,
}

impl KeyposeHead {
    /// Register `expert.keypose.{from_keypoints | from_expert, from_state, out}` (the first
    /// named after `keypose_source`); `None` when the config's `keypose_weight` is 0.
    pub fn new(bld: &mut Builder<'_>, cfg: &ModelConfig) -> Option<Self> {
        if cfg.readouts.keypose.weight <= 0.0 {
            return None;
        }
        let h = cfg.readouts.keypose.hidden;
        let features = match cfg.readouts.keypose.source {
            KeyposeSource::Keypoints => "expert.keypose.from_keypoints",
            KeyposeSource::Expert => "expert.keypose.from_expert",
        };
        Some(KeyposeHead {
            from_features: Linear::new(bld, features, cfg.expert.d_model, h, true),
            from_state: Linear::new(bld, "expert.keypose.from_state", cfg.state_len(), h, false),
            out: Linear::new(bld, "expert.keypose.out", h, KEYPOSE_DIM, true),
            source: cfg.readouts.keypose.source,
            weight: cfg.readouts.keypose.weight,
        })
    }

    /// The predicted keyposes, `n × KEYPOSE_DIM`, from the features `x` (`n × d_e`: keypoint
    /// tokens or the expert's state rows) and the states `s` (`n × state_len`).
    pub fn forward(&self, g: &mut Graph<'_>, x: NodeId, s: NodeId) -> NodeId {
        let a = self.from_features.forward(g, x);
        let b = self.from_state.forward(g, s);
        let h = g.add(a, b);
        let h = g.gelu(h);
        self.out.forward(g, h)
    }
}

impl super::Readout for KeyposeHead {
    fn name(&self) -> &'static str {
        "keypose"
    }

    /// The masked MSE of the predicted next keypose against each example's label: on the
    /// read-outs' token once per example (its first draw's state), or on the expert's state
    /// row once per draw.
    fn aux_loss(&self, g: &mut Graph<'_>, at: &super::LossInputs<'_>) -> Option<super::AuxTerm> {
        let (ky, km) = super::keypose_labels(at.examples)?;
        let n = at.examples.len();
        let (pred, rows, y, m) = match self.source {
            KeyposeSource::Keypoints => {
                let tok = at.token?;
                let first: Vec<usize> = (0..n).map(|j| j * at.draws).collect();
                let sn = g.gather_rows(at.state, &first);
                (self.forward(g, tok, sn), n, ky, km)
            }
            KeyposeSource::Expert => {
                let nb = n * at.draws;
                let (mut yd, mut md) = (
                    Vec::with_capacity(nb * KEYPOSE_DIM),
                    Vec::with_capacity(nb * KEYPOSE_DIM),
                );
                for j in (0..nb).map(|r| r / at.draws) {
                    yd.extend_from_slice(&ky[j * KEYPOSE_DIM..(j + 1) * KEYPOSE_DIM]);
                    md.extend_from_slice(&km[j * KEYPOSE_DIM..(j + 1) * KEYPOSE_DIM]);
                }
                (self.forward(g, at.state_out, at.state), nb, yd, md)
            }
        };
        let yt = g.input(rows, KEYPOSE_DIM, &y);
        let ym = g.input(rows, KEYPOSE_DIM, &m);
        Some(super::AuxTerm {
            node: g.masked_mse(pred, yt, ym),
            weight: self.weight,
            name: "keypose",
        })
    }
}
