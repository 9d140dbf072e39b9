//! Attention's forward and backward, one segment at a time: the segments (examples) own
//! disjoint rows of the output and of the query/key/value gradients, so they run in parallel
//! (rayon) with every element computed by the same sequential code whatever the thread count.
//! Within a segment the heads run in order.

use super::Segment;
use crate::backend::{Backend, View, ViewMut};
use crate::kernels;
use rayon::prelude::*;

/// Shapes and inputs every segment reads.
pub(super) struct AttnIn<'a> {
    pub d: usize,
    pub heads: usize,
    pub q: &'a [f32],
    pub k: &'a [f32],
    pub v: &'a [f32],
}

impl AttnIn<'_> {
    fn dh(&self) -> usize {
        self.d / self.heads
    }
    fn scale(&self) -> f32 {
        1.0 / (self.dh() as f32).sqrt()
    }
}

/// Whether the segments' query rows and key rows are each in increasing, disjoint order (so
/// both can be cut into per-segment blocks).
pub(super) fn disjoint(segs: &[Segment]) -> bool {
    segs.windows(2)
        .all(|w| w[0].q_off + w[0].q_len <= w[1].q_off && w[0].k_off + w[0].k_len <= w[1].k_off)
}

/// Cut `buf` (rows of width `d`) into the blocks `ranges` (increasing, disjoint `(off, len)`).
fn blocks(
    mut buf: &mut [f32],
    ranges: impl Iterator<Item = (usize, usize)>,
    d: usize,
) -> Vec<&mut [f32]> {
    let mut at = 0;
    let mut out = Vec::new();
    for (off, len) in ranges {
        let (_, rest) = std::mem::take(&mut buf).split_at_mut((off - at) * d);
        let (b, rest) = rest.split_at_mut(len * d);
        out.push(b);
        buf = rest;
        at = off + len;
    }
    out
}

/// Cut the probabilities (every segment's heads in order) into per-segment blocks.
fn prob_blocks<'a>(mut p: &'a mut [f32], segs: &[Segment], heads: usize) -> Vec<&'a mut [f32]> {
    segs.iter()
        .map(|s| {
            let (b, rest) = std::mem::take(&mut p).split_at_mut(heads * s.q_len * s.k_len);
            p = rest;
            b
        })
        .collect()
}

/// One segment's forward: `out` is its query rows of the output, `p` its probabilities.
fn forward_segment(be: &dyn Backend, x: &AttnIn<'_>, s: &Segment, out: &mut [f32], p: &mut [f32]) {
    let (d, dh) = (x.d, x.dh());
    let pl = s.q_len * s.k_len;
    if pl == 0 {
        return;
    }
    for (h, ph) in p.chunks_exact_mut(pl).enumerate() {
        let qh = View::strided(&x.q[s.q_off * d + h * dh..], s.q_len, dh, d);
        let kh = View::strided(&x.k[s.k_off * d + h * dh..], s.k_len, dh, d);
        let vh = View::strided(&x.v[s.k_off * d + h * dh..], s.k_len, dh, d);
        be.gemm(
            ViewMut::new(ph, s.q_len, s.k_len),
            qh,
            kh.t(),
            x.scale(),
            false,
        );
        for (i, row) in ph.chunks_exact_mut(s.k_len).enumerate() {
            kernels::softmax_row(row, s.visible(i));
        }
        let o = ViewMut::strided(&mut out[h * dh..], s.q_len, dh, d);
        be.gemm(o, View::new(ph, s.q_len, s.k_len), vh, 1.0, false);
    }
}

/// The forward of every segment into `out` (zeroed outside the segments) and `p`.
pub(super) fn forward(
    be: &dyn Backend,
    x: &AttnIn<'_>,
    segs: &[Segment],
    out: &mut [f32],
    p: &mut [f32],
) {
    out.iter_mut().for_each(|v| *v = 0.0);
    if disjoint(segs) {
        let outs = blocks(out, segs.iter().map(|s| (s.q_off, s.q_len)), x.d);
        let ps = prob_blocks(p, segs, x.heads);
        segs.par_iter()
            .zip(outs)
            .zip(ps)
            .for_each(|((s, o), pb)| forward_segment(be, x, s, o, pb));
    } else {
        for (s, pb) in segs.iter().zip(prob_blocks(p, segs, x.heads)) {
            let o = &mut out[s.q_off * x.d..];
            forward_segment(be, x, s, o, pb);
        }
    }
}

/// One segment's gradient blocks: its query rows of dQ, its key rows of dK and dV (each
/// absent when that input takes no gradient).
pub(super) struct SegGrads<'a> {
    pub q: Option<&'a mut [f32]>,
    pub k: Option<&'a mut [f32]>,
    pub v: Option<&'a mut [f32]>,
}

/// One segment's backward: `g` the output's gradient (all rows), `p` its probabilities,
/// `scratch` a buffer of at least `q_len·k_len`.
fn backward_segment(
    be: &dyn Backend,
    x: &AttnIn<'_>,
    s: &Segment,
    g: &[f32],
    p: &[f32],
    gr: SegGrads<'_>,
    scratch: &mut Vec<f32>,
) {
    let (d, dh, scale) = (x.d, x.dh(), x.scale());
    let pl = s.q_len * s.k_len;
    if pl == 0 {
        return;
    }
    let SegGrads {
        q: mut gq,
        k: mut gk,
        v: mut gv,
    } = gr;
    scratch.resize(pl, 0.0);
    for (h, ph) in p.chunks_exact(pl).enumerate() {
        let go = View::strided(&g[s.q_off * d + h * dh..], s.q_len, dh, d);
        if let Some(gv) = gv.as_deref_mut() {
            // dV = Pᵀ · dO
            let out = ViewMut::strided(&mut gv[h * dh..], s.k_len, dh, d);
            be.gemm(out, View::new(ph, s.q_len, s.k_len).t(), go, 1.0, true);
        }
        // dP = dO · Vᵀ, then dS = P ⊙ (dP − rowsum(dP ⊙ P)).
        let vh = View::strided(&x.v[s.k_off * d + h * dh..], s.k_len, dh, d);
        be.gemm(
            ViewMut::new(scratch, s.q_len, s.k_len),
            go,
            vh.t(),
            1.0,
            false,
        );
        for (ds, pr) in scratch
            .chunks_exact_mut(s.k_len)
            .zip(ph.chunks_exact(s.k_len))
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
        if let Some(gq) = gq.as_deref_mut() {
            let kh = View::strided(&x.k[s.k_off * d + h * dh..], s.k_len, dh, d);
            let out = ViewMut::strided(&mut gq[h * dh..], s.q_len, dh, d);
            be.gemm(out, dsv, kh, scale, true);
        }
        if let Some(gk) = gk.as_deref_mut() {
            let qh = View::strided(&x.q[s.q_off * d + h * dh..], s.q_len, dh, d);
            let out = ViewMut::strided(&mut gk[h * dh..], s.k_len, dh, d);
            be.gemm(out, dsv.t(), qh, scale, true);
        }
    }
}

/// Per-segment blocks of an optional gradient buffer: query rows or key rows.
fn cut<'a>(
    b: Option<&'a mut [f32]>,
    segs: &[Segment],
    q_rows: bool,
    d: usize,
) -> Vec<Option<&'a mut [f32]>> {
    match b {
        Some(b) => {
            let r = segs.iter().map(|s| {
                if q_rows {
                    (s.q_off, s.q_len)
                } else {
                    (s.k_off, s.k_len)
                }
            });
            blocks(b, r, d).into_iter().map(Some).collect()
        }
        None => segs.iter().map(|_| None).collect(),
    }
}

/// The backward of every segment, in parallel: the segments must be [`disjoint`]; `gq`, `gk`,
/// `gv` are whole gradient buffers (rows of width `d`); `scratch` holds one buffer per segment.
#[allow(clippy::too_many_arguments)]
pub(super) fn backward(
    be: &dyn Backend,
    x: &AttnIn<'_>,
    segs: &[Segment],
    g: &[f32],
    p: &[f32],
    gq: Option<&mut [f32]>,
    gk: Option<&mut [f32]>,
    gv: Option<&mut [f32]>,
    scratch: &mut Vec<Vec<f32>>,
) {
    let d = x.d;
    let (q, k, v) = (
        cut(gq, segs, true, d),
        cut(gk, segs, false, d),
        cut(gv, segs, false, d),
    );
    if scratch.len() < segs.len() {
        scratch.resize_with(segs.len(), Vec::new);
    }
    let mut at = 0;
    let offs: Vec<usize> = segs
        .iter()
        .map(|s| {
            let o = at;
            at += x.heads * s.q_len * s.k_len;
            o
        })
        .collect();
    let work: Vec<_> = segs
        .iter()
        .zip(offs)
        .zip(q.into_iter().zip(k).zip(v))
        .zip(scratch.iter_mut())
        .collect();
    work.into_par_iter()
        .for_each(|(((s, off), ((q, k), v)), sc)| {
            let pb = &p[off..off + x.heads * s.q_len * s.k_len];
            backward_segment(be, x, s, g, pb, SegGrads { q, k, v }, sc);
        });
}

/// The backward of one segment whose gradient blocks start at its own rows (the sequential
/// fallback for segments that are not [`disjoint`]).
pub(super) fn backward_one(
    be: &dyn Backend,
    x: &AttnIn<'_>,
    s: &Segment,
    g: &[f32],
    p: &[f32],
    gr: SegGrads<'_>,
    scratch: &mut Vec<f32>,
) {
    backward_segment(be, x, s, g, p, gr, scratch);
}
