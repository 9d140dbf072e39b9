//! The reverse pass of the [`Tape`]: [`Tape::backward`] walks the nodes in reverse and its
//! body is one `match` over [`Op`] with no wildcard arm, so a new op must state its gradient.

use super::*;

impl Tape {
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
                let be = self.backend.as_ref();
                let av = View::new(value(nodes, params, a), m, k);
                let bv = View::new(value(nodes, params, b), br, bc);
                // dA = dC · Bᵀ (B: k×n) or dC · B (B stored n×k).
                let da = |ga: &mut [f32]| {
                    let bt = if trans_b { bv } else { bv.t() };
                    be.gemm(ViewMut::new(ga, m, k), gv, bt, 1.0, true);
                };
                // dB = Aᵀ · dC, or dCᵀ · A when B is stored n×k.
                let db = |gb: &mut [f32]| {
                    let (x, y) = if trans_b { (gv.t(), av) } else { (av.t(), gv) };
                    be.gemm(ViewMut::new(gb, br, bc), x, y, 1.0, true);
                };
                // The two products are independent: side by side when they write different
                // buffers (a node's gradient and a parameter's range, or two nodes').
                match (&mut sa, &mut sb) {
                    (Slot::Node(_, ga), Slot::Param(off, len)) => {
                        let gb = &mut grads[*off..*off + *len];
                        rayon::join(|| da(ga), || db(gb));
                    }
                    (Slot::Node(_, ga), Slot::Node(_, gb)) => {
                        rayon::join(|| da(ga), || db(gb));
                    }
                    _ => {
                        if let Some(ga) = slot_mut(&mut sa, grads) {
                            da(ga);
                        }
                        if let Some(gb) = slot_mut(&mut sb, grads) {
                            db(gb);
                        }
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
                    // Two monomorphic loops (not a fn pointer) so that each vectorises;
                    // fixed chunks in parallel (elementwise: the same bits on any pool).
                    let work = gx
                        .par_chunks_mut(ELEM_CHUNK)
                        .zip(g.par_chunks(ELEM_CHUNK))
                        .zip(xv.par_chunks(ELEM_CHUNK));
                    if gelu {
                        work.for_each(|((gx, g), xv)| {
                            for ((d, &gi), &xi) in gx.iter_mut().zip(g).zip(xv) {
                                *d += gi * kernels::gelu_grad(xi);
                            }
                        });
                    } else {
                        work.for_each(|((gx, g), xv)| {
                            for ((d, &gi), &xi) in gx.iter_mut().zip(g).zip(xv) {
                                *d += gi * kernels::silu_grad(xi);
                            }
                        });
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
                let aux = &node.aux;
                if let Some(gg) = slot_mut(&mut sg, grads) {
                    // The gain's gradient sums over rows in row order.
                    for (ri, (grow, xrow)) in g.chunks_exact(c).zip(xv.chunks_exact(c)).enumerate()
                    {
                        let r = aux[ri];
                        for ((d, &gi), &xi) in gg.iter_mut().zip(grow).zip(xrow) {
                            *d += gi * xi * r;
                        }
                    }
                }
                if let Some(gx) = slot_mut(&mut sx, grads) {
                    // Rows are independent: fixed blocks of them in parallel.
                    let rows = (ELEM_CHUNK / c).max(1);
                    gx.par_chunks_mut(rows * c)
                        .zip(g.par_chunks(rows * c))
                        .zip(xv.par_chunks(rows * c))
                        .zip(aux.par_chunks(rows))
                        .for_each(|(((gx, g), xv), aux)| {
                            for (((dxr, grow), xrow), &r) in gx
                                .chunks_exact_mut(c)
                                .zip(g.chunks_exact(c))
                                .zip(xv.chunks_exact(c))
                                .zip(aux)
                            {
                                let mut dot = 0.0f32;
                                for ((&gi, &xi), &gn) in grow.iter().zip(xrow).zip(gv) {
                                    dot += gi * gn * xi * r;
                                }
                                let mean = dot / c as f32;
                                for (((d, &gi), &xi), &gn) in
                                    dxr.iter_mut().zip(grow).zip(xrow).zip(gv)
                                {
                                    *d += r * (gi * gn - xi * r * mean);
                                }
                            }
                        });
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
                let segs_v: Vec<Segment> = (0..segs.len / 6)
                    .map(|si| {
                        let b = segs.start + si * 6;
                        Segment {
                            q_off: self.idx[b],
                            q_len: self.idx[b + 1],
                            k_off: self.idx[b + 2],
                            k_len: self.idx[b + 3],
                            prefix: self.idx[b + 4],
                            causal_shift: self.idx[b + 5],
                        }
                    })
                    .collect();
                let mut sq = take_slot(nodes, q);
                let mut sk = take_slot(nodes, k);
                let mut sv = take_slot(nodes, v);
                let x = attention::AttnIn {
                    d,
                    heads,
                    q: value(nodes, params, q),
                    k: value(nodes, params, k),
                    v: value(nodes, params, v),
                };
                let be = self.backend.as_ref();
                let is_param = |s: &Slot| matches!(s, Slot::Param(..));
                if attention::disjoint(&segs_v)
                    && !is_param(&sq)
                    && !is_param(&sk)
                    && !is_param(&sv)
                {
                    let (gq, gk, gv) = (node_buf(&mut sq), node_buf(&mut sk), node_buf(&mut sv));
                    attention::backward(
                        be,
                        &x,
                        &segs_v,
                        g,
                        &node.aux,
                        gq,
                        gk,
                        gv,
                        &mut self.seg_scratch,
                    );
                } else {
                    let mut at = 0;
                    for s in &segs_v {
                        let pl = heads * s.q_len * s.k_len;
                        let p = &node.aux[at..at + pl];
                        at += pl;
                        // Each input's gradient in turn (two may share the flat buffer).
                        for which in 0..3 {
                            let (slot, off) = match which {
                                0 => (&mut sq, s.q_off),
                                1 => (&mut sk, s.k_off),
                                _ => (&mut sv, s.k_off),
                            };
                            let Some(buf) = slot_mut(slot, grads) else {
                                continue;
                            };
                            let blk = &mut buf[off * d..];
                            let gr = match which {
                                0 => attention::SegGrads {
                                    q: Some(blk),
                                    k: None,
                                    v: None,
                                },
                                1 => attention::SegGrads {
                                    q: None,
                                    k: Some(blk),
                                    v: None,
                                },
                                _ => attention::SegGrads {
                                    q: None,
                                    k: None,
                                    v: Some(blk),
                                },
                            };
                            attention::backward_one(be, &x, s, g, p, gr, scratch);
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

/// The buffer of a node's gradient slot (`None` for no gradient or a parameter's range).
fn node_buf(s: &mut Slot) -> Option<&mut [f32]> {
    match s {
        Slot::Node(_, v) => Some(v.as_mut_slice()),
        _ => None,
    }
}
