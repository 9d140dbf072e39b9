//! The action expert f_θ (paper §Model Architecture): a stack of time-aware Perceiver blocks.
//!
//! Latents per example: `Concat(φ_s(s_t), f_future, φ_a(ã_{t:t+H}, τ))` — one state token, the
//! learned future queries, and H noisy-action tokens (with learned step positions). φ_a mixes
//! the action with the time embedding as π0 does: `W₃·SiLU(W₁ã + W₂·emb(τ))`. The context z is
//! the backbone's final hidden states of the prefix (+ the expert-visible subtask tokens),
//! projected once to the expert width; each block applies its own `AdaLN_z(z, τ)`. The
//! velocity is decoded from the H action-token rows by a final RMSNorm and a linear head
//! (zero-initialised). The time embedding is sinusoidal(τ) → Linear → SiLU → Linear.
//!
//! It must not sample noise or τ, nor compute a loss (that is `flow` and `vla`).

use crate::action_space::ACTION_DIM;
use crate::config::ModelConfig;
use crate::layers::{Builder, Graph, Linear, PerceiverBlock, PerceiverRows, RmsNorm};
use crate::params::{Init, ParamId};
use crate::tape::NodeId;

mod infer;

pub use infer::{ContextForm, ExpertInfer};

/// The expert's parameters. See the module doc.
#[derive(Debug, Clone)]
pub struct Expert {
    /// φ_s: state → token.
    pub state_enc: Linear,
    /// φ_a's action input W₁.
    pub act_in: Linear,
    /// φ_a's time input W₂.
    pub act_time: Linear,
    /// φ_a's output W₃.
    pub act_out: Linear,
    /// f_future `[n_future, d_e]`.
    pub future: ParamId,
    /// Action step positions `[H, d_e]`.
    pub act_pos: ParamId,
    /// Time MLP, first layer (sinusoid → d_e).
    pub time1: Linear,
    /// Time MLP, second layer.
    pub time2: Linear,
    /// Projection of the backbone context to the expert width.
    pub z_proj: Linear,
    /// The Perceiver blocks.
    pub blocks: Vec<PerceiverBlock>,
    /// Norm before the head.
    pub final_norm: RmsNorm,
    /// Velocity head `d_e → ACTION_DIM`.
    pub head: Linear,
    /// Expert width.
    pub d: usize,
    /// Sinusoid width.
    pub time_dim: usize,
    /// Future tokens.
    pub n_future: usize,
    /// Horizon.
    pub horizon: usize,
}

/// Sinusoidal embedding of τ (scaled by 1000 as diffusion models do), `dim` values:
/// `[sin(1000τ·f_i)…, cos(1000τ·f_i)…]` with `f_i = 10000^(−i/(dim/2))`.
pub fn time_features(tau: f32, dim: usize, out: &mut [f32]) {
    let half = dim / 2;
    for i in 0..half {
        let f = (-(i as f32) / half as f32 * (10000f32).ln()).exp();
        let a = 1000.0 * tau * f;
        out[i] = a.sin();
        out[half + i] = a.cos();
    }
}

/// One example's expert inputs.
#[derive(Debug, Clone, Copy)]
pub struct ExpertRows {
    /// First context row in `z`.
    pub z_off: usize,
    /// Context rows.
    pub z_len: usize,
}

impl Expert {
    /// Register every parameter under `expert.`.
    pub fn new(bld: &mut Builder<'_>, cfg: &ModelConfig) -> Self {
        let d = cfg.expert.d_model;
        let std = bld.std;
        let state_enc = Linear::new(bld, "expert.state_enc", cfg.state_len(), d, true);
        let act_in = Linear::new(bld, "expert.action_enc.w1", ACTION_DIM, d, true);
        let act_time = Linear::new(bld, "expert.action_enc.w2", d, d, false);
        let act_out = Linear::new(bld, "expert.action_enc.w3", d, d, true);
        let future = bld.reg(
            "expert.future_tokens",
            &[cfg.expert.n_future_tokens.max(1), d],
            Init::Normal(std),
            false,
        );
        let act_pos = bld.reg(
            "expert.action_pos",
            &[cfg.flow.horizon, d],
            Init::Normal(std),
            false,
        );
        let time1 = Linear::new(
            bld,
            "expert.time_mlp.fc1",
            cfg.expert.time_embed_dim,
            d,
            true,
        );
        let time2 = Linear::new(bld, "expert.time_mlp.fc2", d, d, true);
        let z_proj = Linear::new(bld, "expert.z_proj", cfg.backbone.d_model, d, true);
        let blocks = (0..cfg.expert.layers)
            .map(|i| {
                PerceiverBlock::new(
                    bld,
                    &format!("expert.blocks.{i}"),
                    d,
                    cfg.expert.heads,
                    cfg.expert.d_ff,
                    d,
                    cfg.norm_eps,
                )
            })
            .collect();
        let final_norm = RmsNorm::new(bld, "expert.final_norm", d, cfg.norm_eps);
        let head = Linear::with_init(
            bld,
            "expert.velocity_head",
            d,
            ACTION_DIM,
            true,
            Init::Zeros,
        );
        Expert {
            state_enc,
            act_in,
            act_time,
            act_out,
            future,
            act_pos,
            time1,
            time2,
            z_proj,
            blocks,
            final_norm,
            head,
            d,
            time_dim: cfg.expert.time_embed_dim,
            n_future: cfg.expert.n_future_tokens,
            horizon: cfg.flow.horizon,
        }
    }

    /// The context projected to the expert width (τ-independent: inference computes it once).
    pub fn project_context(&self, g: &mut Graph<'_>, z: NodeId) -> NodeId {
        self.z_proj.forward(g, z)
    }

    /// The velocity `v = f_θ(z, a^τ, τ)` for B examples: `ze` is `Nz × d_e`, the context rows
    /// of all examples through [`Expert::project_context`], `state` `B × cfg.state_len()`,
    /// `noisy` `(B·H) × 32`, `tau` one per example, `extra` (`B × d_e`, the read-outs' token,
    /// `crate::readouts`) added to the state token. Returns the velocity node, `(B·H) × 32`, rows in (example,
    /// step) order, and the last block's output at each example's state token (`B × d_e`):
    /// what the keypose head reads when `readouts.keypose.source` is `expert`.
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        g: &mut Graph<'_>,
        ze: NodeId,
        rows: &[ExpertRows],
        state: NodeId,
        extra: Option<NodeId>,
        noisy: NodeId,
        tau: &[f32],
    ) -> (NodeId, NodeId) {
        let b = rows.len();
        let h = self.horizon;
        let f = self.n_future;
        // Time conditioning c (B × d) and its SiLU for the modulations.
        let tf = g.tape.input_with(b, self.time_dim, |buf| {
            for (row, &t) in buf.chunks_exact_mut(self.time_dim).zip(tau) {
                time_features(t, self.time_dim, row);
            }
        });
        let t1 = self.time1.forward(g, tf);
        let t1 = g.silu(t1);
        let temb = self.time2.forward(g, t1);
        let cond = g.silu(temb);
        // φ_s, φ_a.
        let s_tok = self.state_enc.forward(g, state);
        let s_tok = match extra {
            Some(x) => g.add(s_tok, x),
            None => s_tok,
        };
        let a1 = self.act_in.forward(g, noisy);
        let tt = self.act_time.forward(g, temb);
        let per_row: Vec<usize> = (0..b * h).map(|r| r / h).collect();
        let tt_rows = g.gather_rows(tt, &per_row);
        let a2 = g.add(a1, tt_rows);
        let a2 = g.silu(a2);
        let a3 = self.act_out.forward(g, a2);
        let pos_t = g.param(self.act_pos);
        let steps: Vec<usize> = (0..b * h).map(|r| r % h).collect();
        let pos = g.gather_rows(pos_t, &steps);
        let a_tok = g.add(a3, pos);
        // Latents: per example [state, future…, actions…].
        let fut = g.param(self.future);
        let all = g.concat_rows(&[s_tok, fut, a_tok]);
        let l = 1 + f + h;
        let mut order = Vec::with_capacity(b * l);
        for e in 0..b {
            order.push(e);
            order.extend(b..b + f);
            order.extend(b + f + e * h..b + f + (e + 1) * h);
        }
        let mut hcur = g.gather_rows(all, &order);
        let mut z_example = Vec::new();
        let mut prow = Vec::with_capacity(b);
        for (e, r) in rows.iter().enumerate() {
            z_example.extend(std::iter::repeat_n(e, r.z_len));
            prow.push(PerceiverRows {
                h_off: e * l,
                h_len: l,
                z_off: r.z_off,
                z_len: r.z_len,
            });
        }
        for blk in &self.blocks {
            hcur = blk.forward(g, hcur, ze, cond, &prow, &z_example);
        }
        let act_rows: Vec<usize> = (0..b).flat_map(|e| (e * l + 1 + f)..(e + 1) * l).collect();
        let out = g.gather_rows(hcur, &act_rows);
        let out = self.final_norm.forward(g, out);
        let state_rows: Vec<usize> = (0..b).map(|e| e * l).collect();
        let state_out = g.gather_rows(hcur, &state_rows);
        (self.head.forward(g, out), state_out)
    }
}
