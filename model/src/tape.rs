//! Reverse-mode automatic differentiation: a tape (Wengert list) of 2-D f32 nodes.
//!
//! Every value is a row-major matrix `rows × cols` (a sequence of rows: tokens, latents,
//! examples). The forward pass appends one [`Node`] per op; [`Tape::backward`] walks the list in
//! reverse, and its body is one `match` over [`Op`] with no wildcard arm, so a new op must state
//! its gradient. Parameter leaves read the flat parameter buffer in place and accumulate their
//! gradients straight into the flat gradient buffer (same layout), so nothing is copied.
//!
//! Buffers are kept between steps: [`Tape::reset`] only rewinds the list, and the next forward
//! reuses each node's value/gradient/auxiliary vectors (a `resize` within capacity: values
//! are overwritten in full, only gradients are cleared), so a training step of fixed shapes
//! allocates nothing and clears no value in the steady state. Every matrix
//! product goes through the [`Backend`] seam. All reductions run sequentially in a fixed
//! order, so the same inputs give the same bits.
//!
//! What the tape must not do: know about layers, configs or examples (that is `layers`,
//! `backbone`, `expert`, `vla`).

use crate::backend::{Backend, CpuBackend, View, ViewMut};
use crate::kernels;
use crate::params::{ParamId, ParamStore};
use rayon::prelude::*;

/// Elements per piece of the elementwise activations that run in parallel.
const ELEM_CHUNK: usize = 1 << 14;

mod attention;
mod backward;
mod node;

pub use node::{Node, NodeId, Op, Segment, Span};

/// The tape. See the module doc.
#[derive(Debug)]
pub struct Tape {
    nodes: Vec<Node>,
    len: usize,
    idx: Vec<usize>,
    fv: Vec<f32>,
    scratch: Vec<f32>,
    seg_scratch: Vec<Vec<f32>>,
    backend: Box<dyn Backend>,
}

impl Default for Tape {
    fn default() -> Self {
        Self::new(Box::new(CpuBackend::default()))
    }
}

/// Where an input's gradient goes during backward.
enum Slot {
    None,
    Node(usize, Vec<f32>),
    Param(usize, usize),
}

fn value<'a>(nodes: &'a [Node], params: &'a [f32], id: NodeId) -> &'a [f32] {
    let n = &nodes[id.0];
    match n.op {
        Op::Param { offset, .. } => &params[offset..offset + n.rows * n.cols],
        _ => &n.value,
    }
}

fn take_slot(nodes: &mut [Node], id: NodeId) -> Slot {
    let n = &mut nodes[id.0];
    if !n.needs_grad {
        return Slot::None;
    }
    match n.op {
        Op::Param { offset, .. } => Slot::Param(offset, n.rows * n.cols),
        _ => Slot::Node(id.0, std::mem::take(&mut n.grad)),
    }
}

fn slot_mut<'a>(slot: &'a mut Slot, grads: &'a mut [f32]) -> Option<&'a mut [f32]> {
    match slot {
        Slot::None => None,
        Slot::Node(_, v) => Some(v.as_mut_slice()),
        Slot::Param(off, len) => Some(&mut grads[*off..*off + *len]),
    }
}

fn restore(nodes: &mut [Node], slot: Slot) {
    if let Slot::Node(i, v) = slot {
        nodes[i].grad = v;
    }
}

fn reuse(v: &mut Vec<f32>, n: usize) {
    v.clear();
    v.resize(n, 0.0);
}

/// Length `n` without clearing: for buffers every op overwrites in full (no memset in the
/// steady state, where each node keeps its shape from step to step).
fn fit(v: &mut Vec<f32>, n: usize) {
    v.resize(n, 0.0);
}

impl Tape {
    /// An empty tape on a backend.
    pub fn new(backend: Box<dyn Backend>) -> Self {
        Tape {
            nodes: Vec::new(),
            len: 0,
            idx: Vec::new(),
            fv: Vec::new(),
            scratch: Vec::new(),
            seg_scratch: Vec::new(),
            backend,
        }
    }

    /// The backend the tape runs its products on.
    pub fn backend(&self) -> &dyn Backend {
        self.backend.as_ref()
    }

    /// The backend's name.
    pub fn backend_name(&self) -> &'static str {
        self.backend.name()
    }

    /// Rewind the tape for the next forward; every buffer is kept for reuse.
    pub fn reset(&mut self) {
        self.len = 0;
        self.idx.clear();
        self.fv.clear();
    }

    /// Number of nodes recorded since the last reset.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether no node is recorded.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Shape `(rows, cols)` of a node.
    pub fn shape(&self, id: NodeId) -> (usize, usize) {
        let n = &self.nodes[id.0];
        (n.rows, n.cols)
    }

    /// The value of a node (parameter leaves read `params`).
    pub fn value<'a>(&'a self, params: &'a [f32], id: NodeId) -> &'a [f32] {
        value(&self.nodes[..self.len], params, id)
    }

    /// The gradient of a non-parameter node after [`Tape::backward`] (empty if none flowed).
    pub fn grad(&self, id: NodeId) -> &[f32] {
        &self.nodes[id.0].grad
    }

    /// Total floats held by the tape's buffers (capacity), for reports.
    pub fn capacity_floats(&self) -> usize {
        self.nodes
            .iter()
            .map(|n| n.value.capacity() + n.grad.capacity() + n.aux.capacity())
            .sum::<usize>()
            + self.fv.capacity()
            + self.scratch.capacity()
    }

    fn push(
        &mut self,
        op: Op,
        rows: usize,
        cols: usize,
        needs_grad: bool,
        own_value: bool,
    ) -> NodeId {
        if self.len == self.nodes.len() {
            self.nodes.push(Node::default());
        }
        let n = &mut self.nodes[self.len];
        n.op = op;
        n.rows = rows;
        n.cols = cols;
        n.needs_grad = needs_grad;
        if own_value {
            fit(&mut n.value, rows * cols);
        } else {
            n.value.clear();
        }
        n.grad.clear();
        n.aux.clear();
        self.len += 1;
        NodeId(self.len - 1)
    }

    fn ng(&self, id: NodeId) -> bool {
        self.nodes[id.0].needs_grad
    }

    /// A constant input `rows × cols` (copied into the tape's reusable buffer).
    pub fn input(&mut self, rows: usize, cols: usize, data: &[f32]) -> NodeId {
        assert_eq!(
            data.len(),
            rows * cols,
            "input: data length differs from its shape (a model construction bug)"
        );
        let id = self.push(Op::Input, rows, cols, false, true);
        self.nodes[id.0].value.copy_from_slice(data);
        id
    }

    /// A constant input filled by a closure writing into the tape's reusable buffer.
    pub fn input_with(
        &mut self,
        rows: usize,
        cols: usize,
        fill: impl FnOnce(&mut [f32]),
    ) -> NodeId {
        let id = self.push(Op::Input, rows, cols, false, true);
        reuse(&mut self.nodes[id.0].value, rows * cols);
        fill(&mut self.nodes[id.0].value);
        id
    }

    /// A parameter leaf, shaped `rows × cols` (a vector is `1 × n`).
    pub fn param(&mut self, store: &ParamStore, id: ParamId) -> NodeId {
        let v = store.view(id);
        let (rows, cols) = match v.shape.as_slice() {
            [n] => (1, *n),
            [r, c] => (*r, *c),
            s => (s[0], s[1..].iter().product()),
        };
        self.push(
            Op::Param {
                id,
                offset: v.offset,
            },
            rows,
            cols,
            true,
            false,
        )
    }

    /// `a · b`, or `a · bᵀ` when `trans_b`.
    pub fn matmul(&mut self, params: &[f32], a: NodeId, b: NodeId, trans_b: bool) -> NodeId {
        assert_ne!(
            a, b,
            "matmul of a node with itself is not supported (a model construction bug)"
        );
        let (m, k) = self.shape(a);
        let (br, bc) = self.shape(b);
        let (kb, n) = if trans_b { (bc, br) } else { (br, bc) };
        assert_eq!(
            k, kb,
            "matmul: inner dimensions {k} and {kb} differ (a model construction bug)"
        );
        let ng = self.ng(a) || self.ng(b);
        let id = self.push(Op::MatMul { a, b, trans_b }, m, n, ng, true);
        let (before, rest) = self.nodes.split_at_mut(id.0);
        let out = &mut rest[0].value;
        let av = View::new(value(before, params, a), m, k);
        let bv0 = View::new(value(before, params, b), br, bc);
        let bv = if trans_b { bv0.t() } else { bv0 };
        self.backend
            .gemm(ViewMut::new(out, m, n), av, bv, 1.0, false);
        id
    }

    /// `x + bias` with `bias` a `1 × n` row broadcast over the rows of `x`.
    pub fn add_bias(&mut self, params: &[f32], x: NodeId, bias: NodeId) -> NodeId {
        let (r, c) = self.shape(x);
        assert_eq!(
            self.shape(bias),
            (1, c),
            "add_bias: bias shape (a model construction bug)"
        );
        let ng = self.ng(x) || self.ng(bias);
        let id = self.push(Op::AddBias { x, bias }, r, c, ng, true);
        let (before, rest) = self.nodes.split_at_mut(id.0);
        let out = &mut rest[0].value;
        let xv = value(before, params, x);
        let bv = value(before, params, bias);
        for (orow, xrow) in out.chunks_exact_mut(c).zip(xv.chunks_exact(c)) {
            for ((o, &xi), &bi) in orow.iter_mut().zip(xrow).zip(bv) {
                *o = xi + bi;
            }
        }
        id
    }

    fn binary(&mut self, params: &[f32], a: NodeId, b: NodeId, mul: bool) -> NodeId {
        assert_ne!(
            a, b,
            "elementwise op of a node with itself is not supported (a model construction bug)"
        );
        let (r, c) = self.shape(a);
        assert_eq!(
            self.shape(b),
            (r, c),
            "elementwise op: shapes differ (a model construction bug)"
        );
        let ng = self.ng(a) || self.ng(b);
        let op = if mul {
            Op::Mul { a, b }
        } else {
            Op::Add { a, b }
        };
        let id = self.push(op, r, c, ng, true);
        let (before, rest) = self.nodes.split_at_mut(id.0);
        let out = &mut rest[0].value;
        let av = value(before, params, a);
        let bv = value(before, params, b);
        for ((o, &x), &y) in out.iter_mut().zip(av).zip(bv) {
            *o = if mul { x * y } else { x + y };
        }
        id
    }

    /// Elementwise `a + b`.
    pub fn add(&mut self, params: &[f32], a: NodeId, b: NodeId) -> NodeId {
        self.binary(params, a, b, false)
    }

    /// Elementwise `a ⊙ b`.
    pub fn mul(&mut self, params: &[f32], a: NodeId, b: NodeId) -> NodeId {
        self.binary(params, a, b, true)
    }

    /// Elementwise `mul·x + add`.
    pub fn scale_shift(&mut self, params: &[f32], x: NodeId, mul: f32, add: f32) -> NodeId {
        let (r, c) = self.shape(x);
        let ng = self.ng(x);
        let id = self.push(Op::ScaleShift { x, mul, add }, r, c, ng, true);
        let (before, rest) = self.nodes.split_at_mut(id.0);
        for (o, &xi) in rest[0].value.iter_mut().zip(value(before, params, x)) {
            *o = mul * xi + add;
        }
        id
    }

    fn unary(
        &mut self,
        params: &[f32],
        x: NodeId,
        op: Op,
        f: impl Fn(f32) -> f32 + Sync,
    ) -> NodeId {
        let (r, c) = self.shape(x);
        let ng = self.ng(x);
        let id = self.push(op, r, c, ng, true);
        let (before, rest) = self.nodes.split_at_mut(id.0);
        // Fixed chunks in parallel: elementwise, so the same bits on any pool.
        rest[0]
            .value
            .par_chunks_mut(ELEM_CHUNK)
            .zip(value(before, params, x).par_chunks(ELEM_CHUNK))
            .for_each(|(o, xs)| {
                for (o, &xi) in o.iter_mut().zip(xs) {
                    *o = f(xi);
                }
            });
        id
    }

    /// GELU (tanh approximation).
    pub fn gelu(&mut self, params: &[f32], x: NodeId) -> NodeId {
        self.unary(params, x, Op::Gelu { x }, kernels::gelu)
    }

    /// SiLU.
    pub fn silu(&mut self, params: &[f32], x: NodeId) -> NodeId {
        self.unary(params, x, Op::Silu { x }, kernels::silu)
    }

    /// RMSNorm of each row with gain `1 × n`.
    pub fn rmsnorm(&mut self, params: &[f32], x: NodeId, gain: NodeId, eps: f32) -> NodeId {
        let (r, c) = self.shape(x);
        assert_eq!(
            self.shape(gain),
            (1, c),
            "rmsnorm: gain shape (a model construction bug)"
        );
        let ng = self.ng(x) || self.ng(gain);
        let id = self.push(Op::RmsNorm { x, gain, eps }, r, c, ng, true);
        let (before, rest) = self.nodes.split_at_mut(id.0);
        let node = &mut rest[0];
        fit(&mut node.aux, r);
        let xv = value(before, params, x);
        let gv = value(before, params, gain);
        for ((orow, xrow), a) in node
            .value
            .chunks_exact_mut(c)
            .zip(xv.chunks_exact(c))
            .zip(node.aux.iter_mut())
        {
            *a = kernels::rmsnorm_row(xrow, gv, eps, orow);
        }
        id
    }

    /// LayerNorm of each row, no affine.
    pub fn layernorm(&mut self, params: &[f32], x: NodeId, eps: f32) -> NodeId {
        let (r, c) = self.shape(x);
        let ng = self.ng(x);
        let id = self.push(Op::LayerNorm { x, eps }, r, c, ng, true);
        let (before, rest) = self.nodes.split_at_mut(id.0);
        let node = &mut rest[0];
        fit(&mut node.aux, r);
        let xv = value(before, params, x);
        for ((orow, xrow), a) in node
            .value
            .chunks_exact_mut(c)
            .zip(xv.chunks_exact(c))
            .zip(node.aux.iter_mut())
        {
            *a = kernels::layernorm_row(xrow, eps, orow);
        }
        id
    }

    /// Rows of `x` picked by `idx` (each `< rows(x)`).
    pub fn gather_rows(&mut self, params: &[f32], x: NodeId, idx: &[usize]) -> NodeId {
        let (xr, c) = self.shape(x);
        let start = self.idx.len();
        for &i in idx {
            assert!(
                i < xr,
                "gather_rows: row {i} of {xr} (a model construction bug)"
            );
            self.idx.push(i);
        }
        let span = Span {
            start,
            len: idx.len(),
        };
        let ng = self.ng(x);
        let id = self.push(Op::GatherRows { x, idx: span }, idx.len(), c, ng, true);
        let (before, rest) = self.nodes.split_at_mut(id.0);
        let xv = value(before, params, x);
        for (orow, &i) in rest[0]
            .value
            .chunks_exact_mut(c)
            .zip(&self.idx[span.range()])
        {
            orow.copy_from_slice(&xv[i * c..(i + 1) * c]);
        }
        id
    }

    /// The parts stacked by rows.
    pub fn concat_rows(&mut self, params: &[f32], parts: &[NodeId]) -> NodeId {
        assert!(
            !parts.is_empty(),
            "concat_rows of nothing (a model construction bug)"
        );
        let c = self.shape(parts[0]).1;
        let mut rows = 0;
        let mut ng = false;
        let start = self.idx.len();
        for &p in parts {
            let (r, pc) = self.shape(p);
            assert_eq!(
                pc, c,
                "concat_rows: column counts differ (a model construction bug)"
            );
            rows += r;
            ng |= self.ng(p);
            self.idx.push(p.0);
        }
        let span = Span {
            start,
            len: parts.len(),
        };
        let id = self.push(Op::ConcatRows { parts: span }, rows, c, ng, true);
        let (before, rest) = self.nodes.split_at_mut(id.0);
        let mut at = 0;
        for &p in &self.idx[span.range()] {
            let v = value(before, params, NodeId(p));
            rest[0].value[at..at + v.len()].copy_from_slice(v);
            at += v.len();
        }
        id
    }

    /// Multi-head attention of `q` over `k`, `v` (all `· × d`) within each segment.
    pub fn attention(
        &mut self,
        params: &[f32],
        q: NodeId,
        k: NodeId,
        v: NodeId,
        heads: usize,
        segs: &[Segment],
    ) -> NodeId {
        assert!(
            q != k && k != v && q != v,
            "attention: q, k, v must be distinct nodes (a model construction bug)"
        );
        let (nq, d) = self.shape(q);
        let (nk, dk) = self.shape(k);
        assert_eq!(
            self.shape(v),
            (nk, d),
            "attention: v shape (a model construction bug)"
        );
        assert_eq!(dk, d, "attention: k width (a model construction bug)");
        assert!(
            heads > 0 && d % heads == 0,
            "attention: {d} not divisible by {heads} heads (a model construction bug)"
        );
        let start = self.idx.len();
        let mut probs = 0;
        for s in segs {
            assert!(
                s.q_off + s.q_len <= nq && s.k_off + s.k_len <= nk,
                "attention: segment out of range (a model construction bug)"
            );
            self.idx.extend_from_slice(&[
                s.q_off,
                s.q_len,
                s.k_off,
                s.k_len,
                s.prefix,
                s.causal_shift,
            ]);
            probs += heads * s.q_len * s.k_len;
        }
        let span = Span {
            start,
            len: segs.len() * 6,
        };
        let ng = self.ng(q) || self.ng(k) || self.ng(v);
        let id = self.push(
            Op::Attention {
                q,
                k,
                v,
                heads,
                segs: span,
            },
            nq,
            d,
            ng,
            true,
        );
        let (before, rest) = self.nodes.split_at_mut(id.0);
        let node = &mut rest[0];
        fit(&mut node.aux, probs);
        let x = attention::AttnIn {
            d,
            heads,
            q: value(before, params, q),
            k: value(before, params, k),
            v: value(before, params, v),
        };
        attention::forward(
            self.backend.as_ref(),
            &x,
            segs,
            &mut node.value,
            &mut node.aux,
        );
        id
    }

    /// Weighted cross entropy of each row of `logits` against `targets` (a `1×1` scalar).
    pub fn cross_entropy(
        &mut self,
        params: &[f32],
        logits: NodeId,
        targets: &[usize],
        weights: &[f32],
    ) -> NodeId {
        let (r, vocab) = self.shape(logits);
        assert!(
            targets.len() == r && weights.len() == r,
            "cross_entropy: one target and weight per row (a model construction bug)"
        );
        let tstart = self.idx.len();
        for &t in targets {
            assert!(
                t < vocab,
                "cross_entropy: target {t} outside vocab {vocab} (a model construction bug)"
            );
            self.idx.push(t);
        }
        let wstart = self.fv.len();
        self.fv.extend_from_slice(weights);
        let ts = Span {
            start: tstart,
            len: r,
        };
        let ws = Span {
            start: wstart,
            len: r,
        };
        let ng = self.ng(logits);
        let id = self.push(
            Op::CrossEntropy {
                logits,
                targets: ts,
                weights: ws,
            },
            1,
            1,
            ng,
            true,
        );
        let (before, rest) = self.nodes.split_at_mut(id.0);
        let node = &mut rest[0];
        fit(&mut node.aux, r);
        let lv = value(before, params, logits);
        let mut total = 0.0f64;
        let mut wsum = 0.0f64;
        for (i, row) in lv.chunks_exact(vocab).enumerate() {
            let lse = kernels::logsumexp(row);
            node.aux[i] = lse;
            let w = self.fv[ws.start + i];
            total += (w * (lse - row[self.idx[ts.start + i]])) as f64;
            wsum += w as f64;
        }
        node.value[0] = if wsum > 0.0 {
            (total / wsum) as f32
        } else {
            0.0
        };
        id
    }

    /// Masked MSE Σ m·(p − t)² / Σ m (a `1×1` scalar).
    pub fn masked_mse(
        &mut self,
        params: &[f32],
        pred: NodeId,
        target: NodeId,
        mask: NodeId,
    ) -> NodeId {
        let s = self.shape(pred);
        assert!(
            self.shape(target) == s && self.shape(mask) == s,
            "masked_mse: shapes differ (a model construction bug)"
        );
        assert!(
            !self.ng(target) && !self.ng(mask),
            "masked_mse: target and mask must be constants (a model construction bug)"
        );
        let ng = self.ng(pred);
        let id = self.push(Op::MaskedMse { pred, target, mask }, 1, 1, ng, true);
        let (before, rest) = self.nodes.split_at_mut(id.0);
        let (p, t, m) = (
            value(before, params, pred),
            value(before, params, target),
            value(before, params, mask),
        );
        let mut num = 0.0f64;
        let mut den = 0.0f64;
        for ((&pi, &ti), &mi) in p.iter().zip(t).zip(m) {
            num += (mi * (pi - ti) * (pi - ti)) as f64;
            den += mi as f64;
        }
        rest[0].value[0] = if den > 0.0 { (num / den) as f32 } else { 0.0 };
        id
    }
}
