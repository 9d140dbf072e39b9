//! The VLM backbone (paper §Model Architecture): a patch embedding of each camera view into
//! vision tokens, token embeddings of the joint vocabulary (text + location + FAST), learned
//! absolute positions (one table over the whole sequence, so each camera's patches have their
//! own positions; optionally started at 2-D sin-cos values, [`sincos_table`]), pre-norm transformer blocks under a prefix-LM mask (images + prefix tokens
//! bidirectional, targets causal), a final RMSNorm, and an LM head tied to the token
//! embedding. Training packs the micro-batch's sequences row-wise (no padding; attention runs
//! per segment). Inference uses a [`KvCache`]: the prefix runs once, then one row per token.
//!
//! It must not know about losses or the action expert: it returns hidden states.

use crate::backend::{Backend, View, ViewMut};
use crate::config::ModelConfig;
use crate::kernels;
use crate::layers::{Builder, Graph, KvNodes, Linear, RmsNorm, TransformerBlock};
use crate::params::{Init, ParamId, ParamStore};
use crate::tape::{NodeId, Segment, Tape};

/// The backbone's parameters. See the module doc.
#[derive(Debug, Clone)]
pub struct Backbone {
    /// Patch embedding `3·p² → d`.
    pub patch: Linear,
    /// Token embedding `[vocab, d]`, also the LM head (tied).
    pub tok_emb: ParamId,
    /// Position table `[max_seq, d]`.
    pub pos: ParamId,
    /// Transformer blocks.
    pub blocks: Vec<TransformerBlock>,
    /// Final norm.
    pub final_norm: RmsNorm,
    /// Width.
    pub d: usize,
    /// Heads.
    pub heads: usize,
    /// Vocabulary.
    pub vocab: usize,
}

/// One example's rows in the packed sequence.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SeqLayout {
    /// First row of the example.
    pub off: usize,
    /// Vision tokens.
    pub n_img: usize,
    /// Prefix tokens.
    pub n_prefix: usize,
    /// Target tokens fed.
    pub n_target: usize,
}

impl SeqLayout {
    /// Bidirectional rows (images + prefix).
    pub fn prefix_len(&self) -> usize {
        self.n_img + self.n_prefix
    }
    /// All rows.
    pub fn len(&self) -> usize {
        self.n_img + self.n_prefix + self.n_target
    }
    /// Whether it has no rows.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// The backbone's inputs for a packed micro-batch.
#[derive(Debug, Clone, Default)]
pub struct BackboneInput {
    /// Flattened patches of every example's every camera, `(Σ n_img) × 3p²`, row-major.
    pub patches: Vec<f32>,
    /// Token ids of every example (prefix then targets), in example order.
    pub tokens: Vec<usize>,
    /// Per-example layout.
    pub layout: Vec<SeqLayout>,
}

/// What the forward returns.
#[derive(Debug, Clone)]
pub struct BackboneOut {
    /// Final-normed hidden states, `N × d` (N = Σ layout lens).
    pub hidden: NodeId,
    /// Each block's keys and values (what the KV cache keeps).
    pub kv: Vec<KvNodes>,
}

/// RMS of the sin-cos position table: that of a patch embedding at init (weights of std
/// `init_std` over `3·p²` inputs of RMS ≈ 0.4), so neither swamps the other at step 0.
const SINCOS_RMS: f32 = 0.1;

/// `dims` values of the 1-D sin-cos code of `pos` (sin, cos pairs at frequencies
/// `1 / 10000^(2i/dims)`), written to `out`; an odd last value stays 0.
fn sincos_1d(pos: f32, out: &mut [f32]) {
    let half = out.len() / 2;
    for i in 0..half {
        let w = 1.0 / 10000f32.powf(2.0 * i as f32 / out.len() as f32);
        out[2 * i] = (pos * w).sin();
        out[2 * i + 1] = (pos * w).cos();
    }
}

/// The starting position table of `cfg.backbone.sincos_positions`, `[max_seq, d_model]` row-major.
/// Sequence position `c·g² + r·g + k` (camera `c`, patch row `r`, column `k` of a `g × g`
/// grid) gets the camera code in the first quarter of the width and the row and column codes
/// in three-eighths each (MAE's 2-D table, plus the camera); the positions after the images
/// (prefix and target tokens) get a 1-D code of their index among the tokens. An example
/// with fewer cameras than the config (a web image) starts its tokens earlier, at rows coded
/// as patches: the table is learned from there.
pub fn sincos_table(cfg: &ModelConfig) -> Vec<f32> {
    let d = cfg.backbone.d_model;
    let g = cfg.backbone.image_size / cfg.backbone.patch_size.max(1);
    let per_image = g * g;
    let n_img = cfg.image_tokens();
    let d_cam = d / 4;
    let d_row = (d - d_cam) / 2;
    let mut t = vec![0f32; cfg.max_seq() * d];
    for (p, row) in t.chunks_exact_mut(d).enumerate() {
        if p < n_img {
            let (c, rest) = (p / per_image, p % per_image);
            let (r, k) = (rest / g, rest % g);
            let (cam, grid) = row.split_at_mut(d_cam);
            let (rows, cols) = grid.split_at_mut(d_row);
            sincos_1d(c as f32, cam);
            sincos_1d(r as f32, rows);
            sincos_1d(k as f32, cols);
        } else {
            sincos_1d((p - n_img) as f32, row);
        }
    }
    let rms = (t.iter().map(|v| v * v).sum::<f32>() / t.len().max(1) as f32).sqrt();
    if rms > 0.0 {
        let s = SINCOS_RMS / rms;
        t.iter_mut().for_each(|v| *v *= s);
    }
    t
}

/// Cut a CHW image (`3 × s × s`) into `(s/p)²` patches of `3·p²` values each (channel, then
/// row, then column within the patch), appended to `out`.
pub fn patchify(img: &[f32], s: usize, p: usize, out: &mut Vec<f32>) {
    let n = s / p;
    for py in 0..n {
        for px in 0..n {
            for c in 0..3 {
                for dy in 0..p {
                    let row = (c * s + py * p + dy) * s + px * p;
                    out.extend_from_slice(&img[row..row + p]);
                }
            }
        }
    }
}

impl Backbone {
    /// Register every parameter under `backbone.`.
    pub fn new(bld: &mut Builder<'_>, cfg: &ModelConfig) -> Self {
        let d = cfg.backbone.d_model;
        let std = bld.std;
        let patch = Linear::new(bld, "backbone.patch_embed", cfg.patch_dim(), d, true);
        let tok_emb = bld.reg(
            "backbone.tok_embed",
            &[cfg.backbone.vocab_size, d],
            Init::Normal(std),
            false,
        );
        let pos = if cfg.backbone.sincos_positions {
            bld.reg_values(
                "backbone.pos_embed",
                &[cfg.max_seq(), d],
                sincos_table(cfg),
                false,
            )
        } else {
            bld.reg(
                "backbone.pos_embed",
                &[cfg.max_seq(), d],
                Init::Normal(std),
                false,
            )
        };
        let blocks = (0..cfg.backbone.n_layers)
            .map(|i| {
                TransformerBlock::new(
                    bld,
                    &format!("backbone.layers.{i}"),
                    d,
                    cfg.backbone.n_heads,
                    cfg.backbone.d_ff,
                    cfg.norm_eps,
                )
            })
            .collect();
        let final_norm = RmsNorm::new(bld, "backbone.final_norm", d, cfg.norm_eps);
        Backbone {
            patch,
            tok_emb,
            pos,
            blocks,
            final_norm,
            d,
            heads: cfg.backbone.n_heads,
            vocab: cfg.backbone.vocab_size,
        }
    }

    /// The packed forward pass (training, and the prefix pass of inference).
    pub fn forward(
        &self,
        g: &mut Graph<'_>,
        input: &BackboneInput,
        patch_dim: usize,
    ) -> BackboneOut {
        let n_img: usize = input.layout.iter().map(|l| l.n_img).sum();
        let patches = g.input(n_img, patch_dim, &input.patches);
        let img = self.patch.forward(g, patches);
        let emb = g.param(self.tok_emb);
        let mut parts = vec![img];
        if !input.tokens.is_empty() {
            let tok = g.gather_rows(emb, &input.tokens);
            parts.push(tok);
        }
        let both = g.concat_rows(&parts);
        // Interleave per example: its image rows, then its token rows.
        let total: usize = input.layout.iter().map(|l| l.len()).sum();
        let mut order = Vec::with_capacity(total);
        let mut positions = Vec::with_capacity(total);
        let (mut img_at, mut tok_at) = (0, n_img);
        let mut segs = Vec::with_capacity(input.layout.len());
        for l in &input.layout {
            order.extend(img_at..img_at + l.n_img);
            img_at += l.n_img;
            let nt = l.n_prefix + l.n_target;
            order.extend(tok_at..tok_at + nt);
            tok_at += nt;
            positions.extend(0..l.len());
            segs.push(Segment {
                q_off: l.off,
                q_len: l.len(),
                k_off: l.off,
                k_len: l.len(),
                prefix: l.prefix_len(),
                causal_shift: 0,
            });
        }
        let x0 = g.gather_rows(both, &order);
        let pos_t = g.param(self.pos);
        let pos = g.gather_rows(pos_t, &positions);
        let mut x = g.add(x0, pos);
        let mut kv = Vec::with_capacity(self.blocks.len());
        for b in &self.blocks {
            let (y, k) = b.forward(g, x, &segs);
            x = y;
            kv.push(k);
        }
        BackboneOut {
            hidden: self.final_norm.forward(g, x),
            kv,
        }
    }

    /// LM logits for chosen rows of `hidden` (`rows.len() × vocab`), through the tied embedding.
    pub fn logits(&self, g: &mut Graph<'_>, hidden: NodeId, rows: &[usize]) -> NodeId {
        let h = g.gather_rows(hidden, rows);
        let emb = g.param(self.tok_emb);
        g.matmul(h, emb, true)
    }
}

/// Keys and values of every layer for one sequence, grown one row per decoded token; every
/// buffer is reused across calls.
#[derive(Debug, Clone, Default)]
pub struct KvCache {
    /// Per layer, keys `len × d`.
    pub k: Vec<Vec<f32>>,
    /// Per layer, values `len × d`.
    pub v: Vec<Vec<f32>>,
    /// Rows held.
    pub len: usize,
    x: Vec<f32>,
    xn: Vec<f32>,
    q: Vec<f32>,
    att: Vec<f32>,
    o: Vec<f32>,
    hmid: Vec<f32>,
    scores: Vec<f32>,
}

impl KvCache {
    /// Fill the cache from a single-example prefix forward on `tape`.
    pub fn fill(&mut self, tape: &Tape, params: &[f32], out: &BackboneOut) {
        self.k.resize(out.kv.len(), Vec::new());
        self.v.resize(out.kv.len(), Vec::new());
        for (l, kvn) in out.kv.iter().enumerate() {
            self.k[l].clear();
            self.k[l].extend_from_slice(tape.value(params, kvn.k));
            self.v[l].clear();
            self.v[l].extend_from_slice(tape.value(params, kvn.v));
        }
        self.len = tape.shape(out.hidden).0;
    }
}

fn linear_row(
    be: &dyn Backend,
    params: &[f32],
    store: &ParamStore,
    lin: &Linear,
    x: &[f32],
    y: &mut Vec<f32>,
) {
    let v = store.view(lin.w);
    let (din, dout) = (v.shape[0], v.shape[1]);
    y.clear();
    y.resize(dout, 0.0);
    be.gemm(
        ViewMut::new(y, 1, dout),
        View::new(x, 1, din),
        View::new(&params[v.range()], din, dout),
        1.0,
        false,
    );
    if let Some(b) = lin.b {
        for (yo, &bi) in y.iter_mut().zip(store.get(b)) {
            *yo += bi;
        }
    }
}

impl Backbone {
    /// Feed one token at sequence position `pos` through every layer against the cache,
    /// appending its keys/values; writes its final-normed hidden state into `hidden` and its
    /// LM logits into `logits`.
    #[allow(clippy::too_many_arguments)]
    pub fn decode_step(
        &self,
        be: &dyn Backend,
        store: &ParamStore,
        cache: &mut KvCache,
        token: usize,
        pos: usize,
        hidden: &mut Vec<f32>,
        logits: &mut Vec<f32>,
    ) {
        let params = store.flat();
        let d = self.d;
        let dh = d / self.heads;
        let scale = 1.0 / (dh as f32).sqrt();
        let emb = store.get(self.tok_emb);
        let pt = store.get(self.pos);
        let c = cache;
        c.x.clear();
        c.x.extend(
            emb[token * d..(token + 1) * d]
                .iter()
                .zip(&pt[pos * d..(pos + 1) * d])
                .map(|(a, b)| a + b),
        );
        let n = c.len + 1;
        for (l, blk) in self.blocks.iter().enumerate() {
            c.xn.resize(d, 0.0);
            kernels::rmsnorm_row(&c.x, store.get(blk.norm1.gain), blk.norm1.eps, &mut c.xn);
            linear_row(be, params, store, &blk.attn.wq, &c.xn, &mut c.q);
            linear_row(be, params, store, &blk.attn.wk, &c.xn, &mut c.o);
            c.k[l].truncate(c.len * d);
            c.k[l].extend_from_slice(&c.o);
            linear_row(be, params, store, &blk.attn.wv, &c.xn, &mut c.o);
            c.v[l].truncate(c.len * d);
            c.v[l].extend_from_slice(&c.o);
            c.att.clear();
            c.att.resize(d, 0.0);
            c.scores.resize(n, 0.0);
            for h in 0..self.heads {
                let qh = View::new(&c.q[h * dh..(h + 1) * dh], 1, dh);
                let kh = View::strided(&c.k[l][h * dh..], n, dh, d);
                be.gemm(ViewMut::new(&mut c.scores, 1, n), qh, kh.t(), scale, false);
                kernels::softmax_row(&mut c.scores, n);
                let vh = View::strided(&c.v[l][h * dh..], n, dh, d);
                be.gemm(
                    ViewMut::new(&mut c.att[h * dh..(h + 1) * dh], 1, dh),
                    View::new(&c.scores, 1, n),
                    vh,
                    1.0,
                    false,
                );
            }
            linear_row(be, params, store, &blk.attn.wo, &c.att, &mut c.o);
            c.x.iter_mut().zip(&c.o).for_each(|(a, b)| *a += b);
            kernels::rmsnorm_row(&c.x, store.get(blk.norm2.gain), blk.norm2.eps, &mut c.xn);
            linear_row(be, params, store, &blk.mlp.fc1, &c.xn, &mut c.hmid);
            c.hmid.iter_mut().for_each(|v| *v = kernels::gelu(*v));
            linear_row(be, params, store, &blk.mlp.fc2, &c.hmid, &mut c.o);
            c.x.iter_mut().zip(&c.o).for_each(|(a, b)| *a += b);
        }
        c.len = n;
        hidden.clear();
        hidden.resize(d, 0.0);
        kernels::rmsnorm_row(
            &c.x,
            store.get(self.final_norm.gain),
            self.final_norm.eps,
            hidden,
        );
        logits.clear();
        logits.resize(self.vocab, 0.0);
        be.gemm(
            ViewMut::new(logits, 1, self.vocab),
            View::new(hidden, 1, d),
            View::new(emb, self.vocab, d).t(),
            1.0,
            false,
        );
    }
}
