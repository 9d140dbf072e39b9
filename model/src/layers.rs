//! The layers, each a struct of parameter handles with a `forward` onto the tape: [`Linear`],
//! [`RmsNorm`], [`Mlp`], [`SelfAttention`] (with its [`TransformerBlock`]), [`AdaLn`] and the
//! time-aware [`PerceiverBlock`] of the action expert. [`Graph`] pairs the tape with the
//! parameter store for one forward pass.
//!
//! Layers own no buffers and do no I/O; their parameter names are registered under the prefix
//! the caller passes (`backbone.layers.0.attn.wq`).

use crate::params::{Init, ParamId, ParamStore};
use crate::tape::{NodeId, Segment, Tape};
use rand_chacha::ChaCha8Rng;

/// One forward pass in progress: the tape and the parameters it reads.
#[derive(Debug)]
pub struct Graph<'a> {
    /// The tape being recorded.
    pub tape: &'a mut Tape,
    /// The parameters.
    pub store: &'a ParamStore,
}

impl<'a> Graph<'a> {
    /// A parameter leaf.
    pub fn param(&mut self, id: ParamId) -> NodeId {
        self.tape.param(self.store, id)
    }
    /// A constant input.
    pub fn input(&mut self, rows: usize, cols: usize, data: &[f32]) -> NodeId {
        self.tape.input(rows, cols, data)
    }
    /// `a · b` (`a · bᵀ` when `trans_b`).
    pub fn matmul(&mut self, a: NodeId, b: NodeId, trans_b: bool) -> NodeId {
        self.tape.matmul(self.store.flat(), a, b, trans_b)
    }
    /// `a + b`.
    pub fn add(&mut self, a: NodeId, b: NodeId) -> NodeId {
        self.tape.add(self.store.flat(), a, b)
    }
    /// `a ⊙ b`.
    pub fn mul(&mut self, a: NodeId, b: NodeId) -> NodeId {
        self.tape.mul(self.store.flat(), a, b)
    }
    /// `mul·x + add`.
    pub fn scale_shift(&mut self, x: NodeId, mul: f32, add: f32) -> NodeId {
        self.tape.scale_shift(self.store.flat(), x, mul, add)
    }
    /// GELU.
    pub fn gelu(&mut self, x: NodeId) -> NodeId {
        self.tape.gelu(self.store.flat(), x)
    }
    /// SiLU.
    pub fn silu(&mut self, x: NodeId) -> NodeId {
        self.tape.silu(self.store.flat(), x)
    }
    /// LayerNorm without affine.
    pub fn layernorm(&mut self, x: NodeId, eps: f32) -> NodeId {
        self.tape.layernorm(self.store.flat(), x, eps)
    }
    /// Rows of `x` by index.
    pub fn gather_rows(&mut self, x: NodeId, idx: &[usize]) -> NodeId {
        self.tape.gather_rows(self.store.flat(), x, idx)
    }
    /// Stack by rows.
    pub fn concat_rows(&mut self, parts: &[NodeId]) -> NodeId {
        self.tape.concat_rows(self.store.flat(), parts)
    }
    /// Multi-head attention over segments.
    pub fn attention(
        &mut self,
        q: NodeId,
        k: NodeId,
        v: NodeId,
        heads: usize,
        segs: &[Segment],
    ) -> NodeId {
        self.tape.attention(self.store.flat(), q, k, v, heads, segs)
    }
    /// Weighted cross entropy.
    pub fn cross_entropy(&mut self, logits: NodeId, targets: &[usize], weights: &[f32]) -> NodeId {
        self.tape
            .cross_entropy(self.store.flat(), logits, targets, weights)
    }
    /// Masked MSE.
    pub fn masked_mse(&mut self, pred: NodeId, target: NodeId, mask: NodeId) -> NodeId {
        self.tape.masked_mse(self.store.flat(), pred, target, mask)
    }
}

/// What a layer's constructor needs: the store, the init stream and the config's init scale.
#[derive(Debug)]
pub struct Builder<'a> {
    /// The store parameters are registered in.
    pub store: &'a mut ParamStore,
    /// The seeded init stream.
    pub rng: &'a mut ChaCha8Rng,
    /// Standard deviation of matrix inits.
    pub std: f32,
}

impl<'a> Builder<'a> {
    /// Register a parameter.
    pub fn reg(&mut self, name: &str, shape: &[usize], init: Init, decay: bool) -> ParamId {
        self.store.register(name, shape, init, decay, self.rng)
    }

    /// Register a parameter that starts at `values` (row-major, `shape`'s length). A wrong
    /// length is a model construction bug and panics.
    pub fn reg_values(
        &mut self,
        name: &str,
        shape: &[usize],
        values: Vec<f32>,
        decay: bool,
    ) -> ParamId {
        let id = self
            .store
            .register(name, shape, Init::Zeros, decay, self.rng);
        let range = self.store.view(id).range();
        assert_eq!(
            range.len(),
            values.len(),
            "parameter `{name}`: {} start values for {} slots (a model construction bug)",
            values.len(),
            range.len()
        );
        self.store.flat_mut()[range].copy_from_slice(&values);
        id
    }
}

/// `y = x·W + b`, `W: [d_in, d_out]`.
#[derive(Debug, Clone)]
pub struct Linear {
    /// Weight `[d_in, d_out]`.
    pub w: ParamId,
    /// Bias `[d_out]`, if any.
    pub b: Option<ParamId>,
}

impl Linear {
    /// Register `{name}.w` (normal init with the builder's std, or zeros) and `{name}.b`.
    pub fn new(bld: &mut Builder<'_>, name: &str, d_in: usize, d_out: usize, bias: bool) -> Self {
        let std = bld.std;
        Self::with_init(bld, name, d_in, d_out, bias, Init::Normal(std))
    }
    /// The same with an explicit weight init (zeros for AdaLN modulations and output heads).
    pub fn with_init(
        bld: &mut Builder<'_>,
        name: &str,
        d_in: usize,
        d_out: usize,
        bias: bool,
        init: Init,
    ) -> Self {
        let w = bld.reg(&format!("{name}.w"), &[d_in, d_out], init, true);
        let b = bias.then(|| bld.reg(&format!("{name}.b"), &[d_out], Init::Zeros, false));
        Linear { w, b }
    }
    /// `x·W + b`.
    pub fn forward(&self, g: &mut Graph<'_>, x: NodeId) -> NodeId {
        let w = g.param(self.w);
        let y = g.matmul(x, w, false);
        match self.b {
            Some(b) => {
                let bn = g.param(b);
                g.tape.add_bias(g.store.flat(), y, bn)
            }
            None => y,
        }
    }
}

/// RMSNorm with a learned gain.
#[derive(Debug, Clone)]
pub struct RmsNorm {
    /// Gain `[d]`, init ones.
    pub gain: ParamId,
    /// Epsilon.
    pub eps: f32,
}

impl RmsNorm {
    /// Register `{name}.gain`.
    pub fn new(bld: &mut Builder<'_>, name: &str, d: usize, eps: f32) -> Self {
        RmsNorm {
            gain: bld.reg(&format!("{name}.gain"), &[d], Init::Ones, false),
            eps,
        }
    }
    /// Normalise each row.
    pub fn forward(&self, g: &mut Graph<'_>, x: NodeId) -> NodeId {
        let gn = g.param(self.gain);
        g.tape.rmsnorm(g.store.flat(), x, gn, self.eps)
    }
}

/// Two-layer GELU MLP.
#[derive(Debug, Clone)]
pub struct Mlp {
    /// `d → d_ff`.
    pub fc1: Linear,
    /// `d_ff → d`.
    pub fc2: Linear,
}

impl Mlp {
    /// Register `{name}.fc1`, `{name}.fc2`.
    pub fn new(bld: &mut Builder<'_>, name: &str, d: usize, d_ff: usize) -> Self {
        Mlp {
            fc1: Linear::new(bld, &format!("{name}.fc1"), d, d_ff, true),
            fc2: Linear::new(bld, &format!("{name}.fc2"), d_ff, d, true),
        }
    }
    /// `fc2(gelu(fc1(x)))`.
    pub fn forward(&self, g: &mut Graph<'_>, x: NodeId) -> NodeId {
        let h = self.fc1.forward(g, x);
        let h = g.gelu(h);
        self.fc2.forward(g, h)
    }
}

/// Multi-head attention projections (no biases).
#[derive(Debug, Clone)]
pub struct SelfAttention {
    /// Query projection `[d, d]`.
    pub wq: Linear,
    /// Key projection.
    pub wk: Linear,
    /// Value projection.
    pub wv: Linear,
    /// Output projection.
    pub wo: Linear,
    /// Heads.
    pub heads: usize,
}

impl SelfAttention {
    /// Register `{name}.wq/wk/wv/wo`.
    pub fn new(bld: &mut Builder<'_>, name: &str, d: usize, heads: usize) -> Self {
        SelfAttention {
            wq: Linear::new(bld, &format!("{name}.wq"), d, d, false),
            wk: Linear::new(bld, &format!("{name}.wk"), d, d, false),
            wv: Linear::new(bld, &format!("{name}.wv"), d, d, false),
            wo: Linear::new(bld, &format!("{name}.wo"), d, d, false),
            heads,
        }
    }
}

/// The keys and values a block computed (what a KV cache keeps).
#[derive(Debug, Clone, Copy)]
pub struct KvNodes {
    /// Keys, `N × d`.
    pub k: NodeId,
    /// Values, `N × d`.
    pub v: NodeId,
}

/// A pre-norm transformer block of the backbone: `x + Attn(norm(x))`, then `x + MLP(norm(x))`.
#[derive(Debug, Clone)]
pub struct TransformerBlock {
    /// Norm before attention.
    pub norm1: RmsNorm,
    /// Attention.
    pub attn: SelfAttention,
    /// Norm before the MLP.
    pub norm2: RmsNorm,
    /// MLP.
    pub mlp: Mlp,
}

impl TransformerBlock {
    /// Register `{name}.norm1/attn/norm2/mlp`.
    pub fn new(
        bld: &mut Builder<'_>,
        name: &str,
        d: usize,
        heads: usize,
        d_ff: usize,
        eps: f32,
    ) -> Self {
        TransformerBlock {
            norm1: RmsNorm::new(bld, &format!("{name}.norm1"), d, eps),
            attn: SelfAttention::new(bld, &format!("{name}.attn"), d, heads),
            norm2: RmsNorm::new(bld, &format!("{name}.norm2"), d, eps),
            mlp: Mlp::new(bld, &format!("{name}.mlp"), d, d_ff),
        }
    }
    /// One block over packed sequences (`segs` give each example's rows and mask).
    pub fn forward(&self, g: &mut Graph<'_>, x: NodeId, segs: &[Segment]) -> (NodeId, KvNodes) {
        let xn = self.norm1.forward(g, x);
        let q = self.attn.wq.forward(g, xn);
        let k = self.attn.wk.forward(g, xn);
        let v = self.attn.wv.forward(g, xn);
        let a = g.attention(q, k, v, self.attn.heads, segs);
        let o = self.attn.wo.forward(g, a);
        let x = g.add(x, o);
        let xn = self.norm2.forward(g, x);
        let m = self.mlp.forward(g, xn);
        (g.add(x, m), KvNodes { k, v })
    }
}

/// Timestep-adaptive LayerNorm: `AdaLN(z, τ) = LN(z) ⊙ (1 + scale(c)) + shift(c)`, with `c`
/// the (SiLU-activated) time embedding of the example each row belongs to. The modulation
/// weights start at zero, so the block starts as a plain LayerNorm.
#[derive(Debug, Clone)]
pub struct AdaLn {
    /// `c → scale`.
    pub scale: Linear,
    /// `c → shift`.
    pub shift: Linear,
    /// Epsilon.
    pub eps: f32,
}

impl AdaLn {
    /// Register `{name}.scale`, `{name}.shift`.
    pub fn new(bld: &mut Builder<'_>, name: &str, d_cond: usize, d: usize, eps: f32) -> Self {
        AdaLn {
            scale: Linear::with_init(bld, &format!("{name}.scale"), d_cond, d, true, Init::Zeros),
            shift: Linear::with_init(bld, &format!("{name}.shift"), d_cond, d, true, Init::Zeros),
            eps,
        }
    }
    /// Modulate the rows of `z` (`Nz × d`); `c` is `B × d_cond`, `row_example[r]` the example
    /// of row `r`.
    pub fn forward(
        &self,
        g: &mut Graph<'_>,
        z: NodeId,
        c: NodeId,
        row_example: &[usize],
    ) -> NodeId {
        let zn = g.layernorm(z, self.eps);
        let sc = self.scale.forward(g, c);
        let sh = self.shift.forward(g, c);
        let sc_rows = g.gather_rows(sc, row_example);
        let one_plus = g.scale_shift(sc_rows, 1.0, 1.0);
        let sh_rows = g.gather_rows(sh, row_example);
        let y = g.mul(zn, one_plus);
        g.add(y, sh_rows)
    }
}

/// Row layout of one example inside a Perceiver block: its latent rows in `h` and its context
/// rows in `z`.
#[derive(Debug, Clone, Copy)]
pub struct PerceiverRows {
    /// First latent row.
    pub h_off: usize,
    /// Latent rows.
    pub h_len: usize,
    /// First context row.
    pub z_off: usize,
    /// Context rows.
    pub z_len: usize,
}

/// A time-aware Perceiver block of the action expert (paper §Model Architecture):
/// `z̃ = AdaLN_z(z, τ)`; `h' = h + MHA(Q = h, K,V = [h; z̃])`; `h_out = h' + MLP(h')`.
/// As in every pre-norm transformer, `h` is RMS-normalised where it enters the attention and
/// the MLP (the residual stream itself is not).
#[derive(Debug, Clone)]
pub struct PerceiverBlock {
    /// Norm of the latents before attention.
    pub norm_h: RmsNorm,
    /// AdaLN_z of the vision-language context.
    pub ada_z: AdaLn,
    /// Attention projections.
    pub attn: SelfAttention,
    /// Norm before the MLP.
    pub norm2: RmsNorm,
    /// MLP.
    pub mlp: Mlp,
}

impl PerceiverBlock {
    /// Register `{name}.norm_h/ada_z/attn/norm2/mlp`.
    pub fn new(
        bld: &mut Builder<'_>,
        name: &str,
        d: usize,
        heads: usize,
        d_ff: usize,
        d_cond: usize,
        eps: f32,
    ) -> Self {
        PerceiverBlock {
            norm_h: RmsNorm::new(bld, &format!("{name}.norm_h"), d, eps),
            ada_z: AdaLn::new(bld, &format!("{name}.ada_z"), d_cond, d, eps),
            attn: SelfAttention::new(bld, &format!("{name}.attn"), d, heads),
            norm2: RmsNorm::new(bld, &format!("{name}.norm2"), d, eps),
            mlp: Mlp::new(bld, &format!("{name}.mlp"), d, d_ff),
        }
    }

    /// One block. `h`: latents of every example (`Nh × d`); `z`: contexts (`Nz × d`); `c`:
    /// time conditioning (`B × d_cond`); `z_example[r]`: example of context row `r`.
    pub fn forward(
        &self,
        g: &mut Graph<'_>,
        h: NodeId,
        z: NodeId,
        c: NodeId,
        rows: &[PerceiverRows],
        z_example: &[usize],
    ) -> NodeId {
        let nh = g.tape.shape(h).0;
        let hn = self.norm_h.forward(g, h);
        let zt = self.ada_z.forward(g, z, c, z_example);
        let both = g.concat_rows(&[hn, zt]);
        let mut order = Vec::with_capacity(nh + z_example.len());
        let mut segs = Vec::with_capacity(rows.len());
        for r in rows {
            let k_off = order.len();
            order.extend(r.h_off..r.h_off + r.h_len);
            order.extend(nh + r.z_off..nh + r.z_off + r.z_len);
            segs.push(Segment::full(r.h_off, r.h_len, k_off, r.h_len + r.z_len));
        }
        let kv_in = g.gather_rows(both, &order);
        let q = self.attn.wq.forward(g, hn);
        let k = self.attn.wk.forward(g, kv_in);
        let v = self.attn.wv.forward(g, kv_in);
        let a = g.attention(q, k, v, self.attn.heads, &segs);
        let o = self.attn.wo.forward(g, a);
        let h1 = g.add(h, o);
        let hn2 = self.norm2.forward(g, h1);
        let m = self.mlp.forward(g, hn2);
        g.add(h1, m)
    }
}
