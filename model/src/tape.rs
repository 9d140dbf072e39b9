//! Reverse-mode automatic differentiation: a tape (Wengert list) of 2-D f32 nodes.
//!
//! Every value is a row-major matrix `rows × cols` (a sequence of rows: tokens, latents,
//! examples). The forward pass appends one [`Node`] per op; [`Tape::backward`] walks the list in
//! reverse, and its body is one `match` over [`Op`] with no wildcard arm, so a new op must state
//! its gradient. Parameter leaves read the flat parameter buffer in place and accumulate their
//! gradients straight into the flat gradient buffer (same layout), so nothing is copied.
//!
//! Buffers are kept between steps: [`Tape::reset`] only rewinds the list, and the next forward
//! reuses each node's value/gradient/auxiliary vectors (a `clear` + `resize` within capacity),
//! so a training step of fixed shapes allocates nothing in the steady state. Every matrix
//! product goes through the [`Backend`] seam. All reductions run sequentially in a fixed
//! order, so the same inputs give the same bits.
//!
//! What the tape must not do: know about layers, configs or examples (that is `layers`,
//! `backbone`, `expert`, `vla`).

use crate::backend::{Backend, CpuBackend, View, ViewMut};
use crate::kernels;
use crate::params::{ParamId, ParamStore};

/// Handle of a node on the tape.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct NodeId(pub usize);

/// A range into one of the tape's side arenas (indices or floats) that an op refers to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Span {
    /// First element.
    pub start: usize,
    /// Element count.
    pub len: usize,
}

impl Span {
    fn range(self) -> std::ops::Range<usize> {
        self.start..self.start + self.len
    }
}

/// One attention segment: the queries `q_off..q_off+q_len` attend to the keys
/// `k_off..k_off+k_len`. Key `j` (relative) is visible to query `i` (relative) when
/// `j < prefix` or `j ≤ i + causal_shift`: `prefix = k_len` is full attention; the prefix-LM
/// mask of the backbone is `prefix = P` with `causal_shift = 0` (queries and keys aligned).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Segment {
    /// First query row.
    pub q_off: usize,
    /// Query rows.
    pub q_len: usize,
    /// First key/value row.
    pub k_off: usize,
    /// Key/value rows.
    pub k_len: usize,
    /// Keys below this (relative) index are visible to every query.
    pub prefix: usize,
    /// Offset of query `i`'s causal horizon in key space.
    pub causal_shift: usize,
}

impl Segment {
    /// Full (unmasked) attention.
    pub fn full(q_off: usize, q_len: usize, k_off: usize, k_len: usize) -> Self {
        Segment {
            q_off,
            q_len,
            k_off,
            k_len,
            prefix: k_len,
            causal_shift: 0,
        }
    }
    /// Number of keys visible to relative query `i` (visible keys are always a leading run).
    pub fn visible(&self, i: usize) -> usize {
        self.k_len.min(self.prefix.max(i + self.causal_shift + 1))
    }
}

/// The ops of the tape. Indices name earlier nodes; spans name the side arenas.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Op {
    /// A constant input (images, noise, targets); no gradient.
    Input,
    /// A parameter leaf: reads the flat parameter buffer at `offset`, no copy.
    Param {
        /// The parameter's handle.
        id: ParamId,
        /// Its first element in the flat buffer.
        offset: usize,
    },
    /// `a · b` (`a: m×k`, `b: k×n`), or `a · bᵀ` when `trans_b` (`b: n×k`).
    MatMul {
        /// Left factor.
        a: NodeId,
        /// Right factor.
        b: NodeId,
        /// Use `bᵀ`.
        trans_b: bool,
    },
    /// `x + 1·bias`: a `1×n` row added to every row of `x`.
    AddBias {
        /// The matrix.
        x: NodeId,
        /// The `1×n` row.
        bias: NodeId,
    },
    /// Elementwise `a + b`, same shapes.
    Add {
        /// Left.
        a: NodeId,
        /// Right.
        b: NodeId,
    },
    /// Elementwise `a ⊙ b`, same shapes.
    Mul {
        /// Left.
        a: NodeId,
        /// Right.
        b: NodeId,
    },
    /// Elementwise `mul·x + add` with constants.
    ScaleShift {
        /// The input.
        x: NodeId,
        /// Constant factor.
        mul: f32,
        /// Constant offset.
        add: f32,
    },
    /// GELU, tanh approximation.
    Gelu {
        /// The input.
        x: NodeId,
    },
    /// SiLU (swish).
    Silu {
        /// The input.
        x: NodeId,
    },
    /// RMSNorm over each row with a `1×n` gain; aux holds 1/rms per row.
    RmsNorm {
        /// The input.
        x: NodeId,
        /// The gain row.
        gain: NodeId,
        /// Added to the mean square.
        eps: f32,
    },
    /// LayerNorm over each row, no affine; aux holds 1/σ per row.
    LayerNorm {
        /// The input.
        x: NodeId,
        /// Added to the variance.
        eps: f32,
    },
    /// Output row `r` = input row `idx[r]` (embedding lookup, reordering, broadcasting).
    GatherRows {
        /// The input.
        x: NodeId,
        /// Row indices (index arena).
        idx: Span,
    },
    /// The inputs stacked by rows (same column count).
    ConcatRows {
        /// Node indices (index arena).
        parts: Span,
    },
    /// Multi-head scaled dot-product attention over segments; aux holds the probabilities.
    Attention {
        /// Queries `Nq × d`.
        q: NodeId,
        /// Keys `Nk × d`.
        k: NodeId,
        /// Values `Nk × d`.
        v: NodeId,
        /// Heads (`d` divisible by it).
        heads: usize,
        /// Segments (index arena, 6 entries each, see [`Segment`]).
        segs: Span,
    },
    /// Weighted next-token cross entropy, a `1×1` scalar: Σ_r w_r·(lse(row r) − row r\[t_r\]) / Σ w.
    /// Aux holds each row's log-sum-exp.
    CrossEntropy {
        /// Logits `R × V`.
        logits: NodeId,
        /// Target ids (index arena, one per row).
        targets: Span,
        /// Weights (float arena, one per row).
        weights: Span,
    },
    /// Masked mean squared error, a `1×1` scalar: Σ m·(p − t)² / Σ m (0 when Σ m = 0).
    MaskedMse {
        /// Prediction.
        pred: NodeId,
        /// Target (an input).
        target: NodeId,
        /// Mask (an input), same shape.
        mask: NodeId,
    },
}

/// One entry of the tape.
#[derive(Debug)]
pub struct Node {
    /// What produced it.
    pub op: Op,
    /// Rows.
    pub rows: usize,
    /// Columns.
    pub cols: usize,
    /// Whether a gradient flows to it (some parameter lies below it).
    pub needs_grad: bool,
    value: Vec<f32>,
    grad: Vec<f32>,
    aux: Vec<f32>,
}

impl Default for Node {
    fn default() -> Self {
        Node {
            op: Op::Input,
            rows: 0,
            cols: 0,
            needs_grad: false,
            value: Vec::new(),
            grad: Vec::new(),
            aux: Vec::new(),
        }
    }
}

/// The tape. See the module doc.
#[derive(Debug)]
pub struct Tape {
    nodes: Vec<Node>,
    len: usize,
    idx: Vec<usize>,
    fv: Vec<f32>,
    scratch: Vec<f32>,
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

impl Tape {
    /// An empty tape on a backend.
    pub fn new(backend: Box<dyn Backend>) -> Self {
        Tape {
            nodes: Vec::new(),
            len: 0,
            idx: Vec::new(),
            fv: Vec::new(),
            scratch: Vec::new(),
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
            reuse(&mut n.value, rows * cols);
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

    fn unary(&mut self, params: &[f32], x: NodeId, op: Op, f: impl Fn(f32) -> f32) -> NodeId {
        let (r, c) = self.shape(x);
        let ng = self.ng(x);
        let id = self.push(op, r, c, ng, true);
        let (before, rest) = self.nodes.split_at_mut(id.0);
        for (o, &xi) in rest[0].value.iter_mut().zip(value(before, params, x)) {
            *o = f(xi);
        }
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
        reuse(&mut node.aux, r);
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
        reuse(&mut node.aux, r);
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
        reuse(&mut node.aux, probs);
        let qv = value(before, params, q);
        let kv = value(before, params, k);
        let vv = value(before, params, v);
        let dh = d / heads;
        let scale = 1.0 / (dh as f32).sqrt();
        let mut at = 0;
        for s in segs {
            for h in 0..heads {
                let p = &mut node.aux[at..at + s.q_len * s.k_len];
                at += s.q_len * s.k_len;
                if s.q_len == 0 || s.k_len == 0 {
                    continue;
                }
                let qh = View::strided(&qv[s.q_off * d + h * dh..], s.q_len, dh, d);
                let kh = View::strided(&kv[s.k_off * d + h * dh..], s.k_len, dh, d);
                let vh = View::strided(&vv[s.k_off * d + h * dh..], s.k_len, dh, d);
                self.backend
                    .gemm(ViewMut::new(p, s.q_len, s.k_len), qh, kh.t(), scale, false);
                for (i, row) in p.chunks_exact_mut(s.k_len).enumerate() {
                    kernels::softmax_row(row, s.visible(i));
                }
                let out = ViewMut::strided(&mut node.value[s.q_off * d + h * dh..], s.q_len, dh, d);
                self.backend
                    .gemm(out, View::new(p, s.q_len, s.k_len), vh, 1.0, false);
            }
        }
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
        reuse(&mut node.aux, r);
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

    /// Reverse pass from the scalar `loss`: OVERWRITES `grads` (the flat gradient buffer, same
    /// layout as `store`) with d loss / d params. `on_ready(range)` is called once per parameter
    /// view as soon as its gradient range is final (unused parameters first, then in the order
    /// backward finishes them), so a caller can start reducing buckets early.
    pub fn backward(
        &mut self,
        store: &ParamStore,
        loss: NodeId,
        grads: &mut [f32],
        on_ready: &mut dyn FnMut(std::ops::Range<usize>),
    ) {
        self.backward_with_values(store, loss, grads, &mut |r, _| on_ready(r));
    }

    /// [`Tape::backward`], handing `on_ready` the final gradient values of each range too
    /// (`&grads[range]`, while the rest of `grads` is still being written), so the caller can
    /// copy a finished bucket out without waiting for backward to return.
    pub fn backward_with_values(
        &mut self,
        store: &ParamStore,
        loss: NodeId,
        grads: &mut [f32],
        on_ready: &mut dyn FnMut(std::ops::Range<usize>, &[f32]),
    ) {
        let params = store.flat();
        assert_eq!(
            grads.len(),
            params.len(),
            "backward: gradient buffer length (checked by the caller)"
        );
        assert_eq!(
            self.shape(loss),
            (1, 1),
            "backward from a non-scalar (a model construction bug)"
        );
        grads.iter_mut().for_each(|g| *g = 0.0);
        // The first (lowest-index) leaf of each parameter: once backward has passed it, every
        // consumer of the parameter is done and its gradient range is final.
        let mut first_leaf = vec![usize::MAX; store.views().len()];
        for i in (0..self.len).rev() {
            if let Op::Param { id, .. } = self.nodes[i].op {
                first_leaf[id.0] = i;
            }
        }
        for (vid, &f) in first_leaf.iter().enumerate() {
            if f == usize::MAX || f > loss.0 {
                let r = store.views()[vid].range();
                on_ready(r.clone(), &grads[r]);
            }
        }
        for i in 0..=loss.0 {
            let n = &mut self.nodes[i];
            if n.needs_grad && !matches!(n.op, Op::Param { .. }) {
                reuse(&mut n.grad, n.rows * n.cols);
            }
        }
        self.nodes[loss.0].grad[0] = 1.0;
        let mut scratch = std::mem::take(&mut self.scratch);
        for i in (0..=loss.0).rev() {
            if !self.nodes[i].needs_grad {
                continue;
            }
            let node = std::mem::take(&mut self.nodes[i]);
            self.backward_node(&node, params, grads, &mut scratch);
            if let Op::Param { id, .. } = node.op {
                if first_leaf[id.0] == i {
                    let r = store.views()[id.0].range();
                    on_ready(r.clone(), &grads[r]);
                }
            }
            self.nodes[i] = node;
        }
        self.scratch = scratch;
    }

    fn backward_node(
        &mut self,
        node: &Node,
        params: &[f32],
        grads: &mut [f32],
        scratch: &mut Vec<f32>,
    ) {
        let g = &node.grad;
        let nodes = &mut self.nodes[..];
        match node.op {
            Op::Input | Op::Param { .. } => {}
            Op::MatMul { a, b, trans_b } => {
                let (m, k) = (nodes[a.0].rows, nodes[a.0].cols);
                let (br, bc) = (nodes[b.0].rows, nodes[b.0].cols);
                let n = node.cols;
                let mut sa = take_slot(nodes, a);
                let mut sb = take_slot(nodes, b);
                let gv = View::new(g, m, n);
                if let Some(ga) = slot_mut(&mut sa, grads) {
                    // dA = dC · Bᵀ   (B: k×n)   or   dC · B   (B stored n×k)
                    let bv = View::new(value(nodes, params, b), br, bc);
                    let bv = if trans_b { bv } else { bv.t() };
                    self.backend.gemm(ViewMut::new(ga, m, k), gv, bv, 1.0, true);
                }
                if let Some(gb) = slot_mut(&mut sb, grads) {
                    let av = View::new(value(nodes, params, a), m, k);
                    if trans_b {
                        // B stored n×k: dB = dCᵀ · A
                        self.backend
                            .gemm(ViewMut::new(gb, br, bc), gv.t(), av, 1.0, true);
                    } else {
                        // dB = Aᵀ · dC
                        self.backend
                            .gemm(ViewMut::new(gb, br, bc), av.t(), gv, 1.0, true);
                    }
                }
                restore(nodes, sa);
                restore(nodes, sb);
            }
            Op::AddBias { x, bias } => {
                let c = node.cols;
                let mut sx = take_slot(nodes, x);
                if let Some(gx) = slot_mut(&mut sx, grads) {
                    gx.iter_mut().zip(g).for_each(|(a, &b)| *a += b);
                }
                restore(nodes, sx);
                let mut sb = take_slot(nodes, bias);
                if let Some(gb) = slot_mut(&mut sb, grads) {
                    for row in g.chunks_exact(c) {
                        gb.iter_mut().zip(row).for_each(|(a, &b)| *a += b);
                    }
                }
                restore(nodes, sb);
            }
            Op::Add { a, b } => {
                for x in [a, b] {
                    let mut s = take_slot(nodes, x);
                    if let Some(gx) = slot_mut(&mut s, grads) {
                        gx.iter_mut().zip(g).for_each(|(a, &b)| *a += b);
                    }
                    restore(nodes, s);
                }
            }
            Op::Mul { a, b } => {
                for (x, other) in [(a, b), (b, a)] {
                    let mut s = take_slot(nodes, x);
                    if let Some(gx) = slot_mut(&mut s, grads) {
                        let ov = value(nodes, params, other);
                        for ((d, &gi), &o) in gx.iter_mut().zip(g).zip(ov) {
                            *d += gi * o;
                        }
                    }
                    restore(nodes, s);
                }
            }
            Op::ScaleShift { x, mul, .. } => {
                let mut s = take_slot(nodes, x);
                if let Some(gx) = slot_mut(&mut s, grads) {
                    gx.iter_mut().zip(g).for_each(|(a, &b)| *a += mul * b);
                }
                restore(nodes, s);
            }
            Op::Gelu { x } | Op::Silu { x } => {
                let gelu = matches!(node.op, Op::Gelu { .. });
                let mut s = take_slot(nodes, x);
                if let Some(gx) = slot_mut(&mut s, grads) {
                    let xv = value(nodes, params, x);
                    // Two monomorphic loops (not a fn pointer) so that each vectorises.
                    if gelu {
                        for ((d, &gi), &xi) in gx.iter_mut().zip(g).zip(xv) {
                            *d += gi * kernels::gelu_grad(xi);
                        }
                    } else {
                        for ((d, &gi), &xi) in gx.iter_mut().zip(g).zip(xv) {
                            *d += gi * kernels::silu_grad(xi);
                        }
                    }
                }
                restore(nodes, s);
            }
            Op::RmsNorm { x, gain, .. } => {
                let c = node.cols;
                let mut sx = take_slot(nodes, x);
                let mut sg = take_slot(nodes, gain);
                let xv = value(nodes, params, x);
                let gv = value(nodes, params, gain);
                for (ri, (grow, xrow)) in g.chunks_exact(c).zip(xv.chunks_exact(c)).enumerate() {
                    let r = node.aux[ri];
                    if let Some(gg) = slot_mut(&mut sg, grads) {
                        for ((d, &gi), &xi) in gg.iter_mut().zip(grow).zip(xrow) {
                            *d += gi * xi * r;
                        }
                    }
                    if let Some(gx) = slot_mut(&mut sx, grads) {
                        let mut dot = 0.0f32;
                        for ((&gi, &xi), &gn) in grow.iter().zip(xrow).zip(gv) {
                            dot += gi * gn * xi * r;
                        }
                        let mean = dot / c as f32;
                        let dxr = &mut gx[ri * c..(ri + 1) * c];
                        for (((d, &gi), &xi), &gn) in dxr.iter_mut().zip(grow).zip(xrow).zip(gv) {
                            *d += r * (gi * gn - xi * r * mean);
                        }
                    }
                }
                restore(nodes, sx);
                restore(nodes, sg);
            }
            Op::LayerNorm { x, .. } => {
                let c = node.cols;
                let mut sx = take_slot(nodes, x);
                if let Some(gx) = slot_mut(&mut sx, grads) {
                    for (ri, (grow, yrow)) in g
                        .chunks_exact(c)
                        .zip(node.value.chunks_exact(c))
                        .enumerate()
                    {
                        let r = node.aux[ri];
                        let mut s1 = 0.0f32;
                        let mut s2 = 0.0f32;
                        for (&gi, &yi) in grow.iter().zip(yrow) {
                            s1 += gi;
                            s2 += gi * yi;
                        }
                        let (m1, m2) = (s1 / c as f32, s2 / c as f32);
                        let dxr = &mut gx[ri * c..(ri + 1) * c];
                        for ((d, &gi), &yi) in dxr.iter_mut().zip(grow).zip(yrow) {
                            *d += r * (gi - m1 - yi * m2);
                        }
                    }
                }
                restore(nodes, sx);
            }
            Op::GatherRows { x, idx } => {
                let c = node.cols;
                let mut s = take_slot(nodes, x);
                if let Some(gx) = slot_mut(&mut s, grads) {
                    for (grow, &i) in g.chunks_exact(c).zip(&self.idx[idx.range()]) {
                        gx[i * c..(i + 1) * c]
                            .iter_mut()
                            .zip(grow)
                            .for_each(|(a, &b)| *a += b);
                    }
                }
                restore(nodes, s);
            }
            Op::ConcatRows { parts } => {
                let mut at = 0;
                for pi in parts.range() {
                    let p = NodeId(self.idx[pi]);
                    let len = nodes[p.0].rows * nodes[p.0].cols;
                    let mut s = take_slot(nodes, p);
                    if let Some(gp) = slot_mut(&mut s, grads) {
                        gp.iter_mut()
                            .zip(&g[at..at + len])
                            .for_each(|(a, &b)| *a += b);
                    }
                    restore(nodes, s);
                    at += len;
                }
            }
            Op::Attention {
                q,
                k,
                v,
                heads,
                segs,
            } => {
                let d = node.cols;
                let dh = d / heads;
                let scale = 1.0 / (dh as f32).sqrt();
                let mut sq = take_slot(nodes, q);
                let mut sk = take_slot(nodes, k);
                let mut sv = take_slot(nodes, v);
                let (qv, kv, vv) = (
                    value(nodes, params, q),
                    value(nodes, params, k),
                    value(nodes, params, v),
                );
                let mut at = 0;
                for si in 0..segs.len / 6 {
                    let b = segs.start + si * 6;
                    let s = Segment {
                        q_off: self.idx[b],
                        q_len: self.idx[b + 1],
                        k_off: self.idx[b + 2],
                        k_len: self.idx[b + 3],
                        prefix: self.idx[b + 4],
                        causal_shift: self.idx[b + 5],
                    };
                    for h in 0..heads {
                        let pl = s.q_len * s.k_len;
                        let p = &node.aux[at..at + pl];
                        at += pl;
                        if pl == 0 {
                            continue;
                        }
                        let go = View::strided(&g[s.q_off * d + h * dh..], s.q_len, dh, d);
                        if let Some(gv_) = slot_mut(&mut sv, grads) {
                            // dV = Pᵀ · dO
                            let out =
                                ViewMut::strided(&mut gv_[s.k_off * d + h * dh..], s.k_len, dh, d);
                            self.backend.gemm(
                                out,
                                View::new(p, s.q_len, s.k_len).t(),
                                go,
                                1.0,
                                true,
                            );
                        }
                        // dP = dO · Vᵀ, then dS = P ⊙ (dP − rowsum(dP ⊙ P)).
                        reuse(scratch, pl);
                        let vh = View::strided(&vv[s.k_off * d + h * dh..], s.k_len, dh, d);
                        self.backend.gemm(
                            ViewMut::new(scratch, s.q_len, s.k_len),
                            go,
                            vh.t(),
                            1.0,
                            false,
                        );
                        for (ds, pr) in scratch
                            .chunks_exact_mut(s.k_len)
                            .zip(p.chunks_exact(s.k_len))
                        {
                            let mut dot = 0.0f32;
                            for (&a, &b) in ds.iter().zip(pr) {
                                dot += a * b;
                            }
                            for (a, &b) in ds.iter_mut().zip(pr) {
                                *a = b * (*a - dot);
                            }
                        }
                        let dsv = View::new(scratch, s.q_len, s.k_len);
                        if let Some(gq) = slot_mut(&mut sq, grads) {
                            let kh = View::strided(&kv[s.k_off * d + h * dh..], s.k_len, dh, d);
                            let out =
                                ViewMut::strided(&mut gq[s.q_off * d + h * dh..], s.q_len, dh, d);
                            self.backend.gemm(out, dsv, kh, scale, true);
                        }
                        if let Some(gk) = slot_mut(&mut sk, grads) {
                            let qh = View::strided(&qv[s.q_off * d + h * dh..], s.q_len, dh, d);
                            let out =
                                ViewMut::strided(&mut gk[s.k_off * d + h * dh..], s.k_len, dh, d);
                            self.backend.gemm(out, dsv.t(), qh, scale, true);
                        }
                    }
                }
                restore(nodes, sq);
                restore(nodes, sk);
                restore(nodes, sv);
            }
            Op::CrossEntropy {
                logits,
                targets,
                weights,
            } => {
                let vocab = nodes[logits.0].cols;
                let wsum: f64 = self.fv[weights.range()].iter().map(|&w| w as f64).sum();
                let mut s = take_slot(nodes, logits);
                if wsum > 0.0 {
                    if let Some(gl) = slot_mut(&mut s, grads) {
                        let lv = value(nodes, params, logits);
                        let coef = g[0] / wsum as f32;
                        for (i, (grow, lrow)) in gl
                            .chunks_exact_mut(vocab)
                            .zip(lv.chunks_exact(vocab))
                            .enumerate()
                        {
                            let w = self.fv[weights.start + i] * coef;
                            if w == 0.0 {
                                continue;
                            }
                            let lse = node.aux[i];
                            for (d, &l) in grow.iter_mut().zip(lrow) {
                                *d += w * (l - lse).exp();
                            }
                            grow[self.idx[targets.start + i]] -= w;
                        }
                    }
                }
                restore(nodes, s);
            }
            Op::MaskedMse { pred, target, mask } => {
                let mut s = take_slot(nodes, pred);
                let (t, m) = (value(nodes, params, target), value(nodes, params, mask));
                let den: f64 = m.iter().map(|&x| x as f64).sum();
                if den > 0.0 {
                    let coef = 2.0 * g[0] / den as f32;
                    let p = value(nodes, params, pred);
                    if let Some(gp) = slot_mut(&mut s, grads) {
                        for (((d, &pi), &ti), &mi) in gp.iter_mut().zip(p).zip(t).zip(m) {
                            *d += coef * mi * (pi - ti);
                        }
                    }
                }
                restore(nodes, s);
            }
        }
    }
}
