//! The tape's entries: [`Node`]s, the [`Op`] that produced each, and the handles and ranges
//! ops refer to.

use crate::params::ParamId;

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
    pub(super) fn range(self) -> std::ops::Range<usize> {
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
    pub(super) value: Vec<f32>,
    pub(super) grad: Vec<f32>,
    pub(super) aux: Vec<f32>,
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
