//! The expert's forward at inference, off the tape: [`ExpertInfer`] holds what one chunk
//! reuses (the context's LayerNorm, computed once) and every buffer of a flow step, so the
//! Euler loop allocates nothing and records nothing.
//!
//! AdaLN's modulation of the context is affine per channel, so it can be moved onto the
//! queries ([`ContextForm::OntoQueries`]): with `n = LN(z)` and `A = Q_h·W_k,hᵀ` the scores on
//! the context columns are `(A ⊙ (1+γ))·nᵀ + (A·β)·1ᵀ`, and with `P_z` the probabilities on
//! those columns `P_z·Ṽ_h = ((P_z·n) ⊙ (1+γ) + (P_z·1)·β)·W_v,h` (the projections have no
//! bias). That trades the `N·d²` products of `z̃`'s keys and values per block and step for
//! `heads·L·N·d`; [`ContextForm::cheaper`] picks the form with fewer multiply-adds. Both are
//! exact up to float rounding; the tests check them against the tape's direct form.
//!
//! Heads run in parallel (each writes its own buffer, copied into its columns afterwards) and
//! the block's q/k/v products side by side; every output element is the same sequential
//! reduction whatever the thread count, so the bits do not depend on it.

use super::{time_features, Expert};
use crate::backend::{Backend, View, ViewMut};
use crate::kernels;
use crate::layers::Linear;
use crate::params::ParamStore;
use rayon::prelude::*;

/// How the modulated context enters a block's attention at inference (module doc).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ContextForm {
    /// Form `z̃ = n ⊙ (1+γ) + β` and project it to keys and values.
    Direct,
    /// Move the modulation onto the queries and the weighted sums.
    #[default]
    OntoQueries,
}

impl ContextForm {
    /// The form with fewer multiply-adds per block and step for `l` latents over `n` context
    /// rows of width `d` with `heads` heads.
    pub fn cheaper(l: usize, n: usize, d: usize, heads: usize) -> Self {
        let direct = 2 * n * d * d + 2 * l * n * d;
        let onto = 2 * l * d * d + 2 * heads * l * n * d;
        if onto < direct {
            ContextForm::OntoQueries
        } else {
            ContextForm::Direct
        }
    }
}

/// One head's buffers.
#[derive(Debug, Default)]
struct HeadScratch {
    /// Scores, then probabilities: `L × (L + N)`, latents' keys first.
    s: Vec<f32>,
    /// `A = Q_h·W_k,hᵀ`, then `P_z·n` (`L × d`).
    a: Vec<f32>,
    /// The head's output `L × d_h`.
    out: Vec<f32>,
}

/// The reusable state of the expert's inference (module doc).
#[derive(Debug, Default)]
pub struct ExpertInfer {
    form: ContextForm,
    nz: usize,
    n: Vec<f32>,
    zt: Vec<f32>,
    kz: Vec<f32>,
    vz: Vec<f32>,
    tf: Vec<f32>,
    t1: Vec<f32>,
    temb: Vec<f32>,
    cond: Vec<f32>,
    gam1: Vec<f32>,
    bet: Vec<f32>,
    s_tok: Vec<f32>,
    a1: Vec<f32>,
    tt: Vec<f32>,
    h: Vec<f32>,
    hn: Vec<f32>,
    q: Vec<f32>,
    kh: Vec<f32>,
    vh: Vec<f32>,
    att: Vec<f32>,
    o: Vec<f32>,
    mid: Vec<f32>,
    rows: Vec<f32>,
    heads: Vec<HeadScratch>,
    state_out: Vec<f32>,
}

/// `y ← x·W + b` for `rows` rows of `x`.
fn linear(be: &dyn Backend, store: &ParamStore, lin: &Linear, x: &[f32], y: &mut Vec<f32>) {
    let v = store.view(lin.w);
    let (din, dout) = (v.shape[0], v.shape[1]);
    let rows = x.len() / din;
    y.resize(rows * dout, 0.0);
    be.gemm(
        ViewMut::new(y, rows, dout),
        View::new(x, rows, din),
        View::new(store.get(lin.w), din, dout),
        1.0,
        false,
    );
    if let Some(b) = lin.b {
        let b = store.get(b);
        for row in y.chunks_exact_mut(dout) {
            row.iter_mut().zip(b).for_each(|(o, &bi)| *o += bi);
        }
    }
}

/// RMSNorm of every row of `x` into `y`.
fn rmsnorm(x: &[f32], gain: &[f32], eps: f32, y: &mut Vec<f32>) {
    let d = gain.len();
    y.resize(x.len(), 0.0);
    for (yr, xr) in y.chunks_exact_mut(d).zip(x.chunks_exact(d)) {
        kernels::rmsnorm_row(xr, gain, eps, yr);
    }
}

/// What one head reads.
struct HeadIn<'a> {
    l: usize,
    nz: usize,
    d: usize,
    dh: usize,
    scale: f32,
    q: &'a [f32],
    kh: &'a [f32],
    vh: &'a [f32],
    n: &'a [f32],
    kz: &'a [f32],
    vz: &'a [f32],
    gam1: &'a [f32],
    bet: &'a [f32],
    wk: &'a [f32],
    wv: &'a [f32],
}

fn head(be: &dyn Backend, x: &HeadIn<'_>, form: ContextForm, hd: usize, hs: &mut HeadScratch) {
    let (l, nz, d, dh) = (x.l, x.nz, x.d, x.dh);
    let kc = l + nz;
    let c0 = hd * dh;
    hs.s.resize(l * kc, 0.0);
    hs.out.resize(l * dh, 0.0);
    let qh = View::strided(&x.q[c0..], l, dh, d);
    be.gemm(
        ViewMut::strided(&mut hs.s, l, l, kc),
        qh,
        View::strided(&x.kh[c0..], l, dh, d).t(),
        x.scale,
        false,
    );
    match form {
        ContextForm::Direct => {
            be.gemm(
                ViewMut::strided(&mut hs.s[l..], l, nz, kc),
                qh,
                View::strided(&x.kz[c0..], nz, dh, d).t(),
                x.scale,
                false,
            );
        }
        ContextForm::OntoQueries => {
            hs.a.resize(l * d, 0.0);
            // A = Q_h·W_k,hᵀ (W_k is stored d_in × d_out; head h owns its columns).
            be.gemm(
                ViewMut::new(&mut hs.a, l, d),
                qh,
                View::strided(&x.wk[c0..], d, dh, d).t(),
                1.0,
                false,
            );
            for (i, ar) in hs.a.chunks_exact_mut(d).enumerate() {
                let mut c = 0.0f32;
                for ((a, &g), &b) in ar.iter_mut().zip(x.gam1).zip(x.bet) {
                    c += *a * b;
                    *a *= g;
                }
                hs.s[i * kc + l..(i + 1) * kc]
                    .iter_mut()
                    .for_each(|s| *s = x.scale * c);
            }
            be.gemm(
                ViewMut::strided(&mut hs.s[l..], l, nz, kc),
                View::new(&hs.a, l, d),
                View::new(x.n, nz, d).t(),
                x.scale,
                true,
            );
        }
    }
    for row in hs.s.chunks_exact_mut(kc) {
        kernels::softmax_row(row, kc);
    }
    be.gemm(
        ViewMut::new(&mut hs.out, l, dh),
        View::strided(&hs.s, l, l, kc),
        View::strided(&x.vh[c0..], l, dh, d),
        1.0,
        false,
    );
    let pz = View::strided(&hs.s[l..], l, nz, kc);
    match form {
        ContextForm::Direct => {
            be.gemm(
                ViewMut::new(&mut hs.out, l, dh),
                pz,
                View::strided(&x.vz[c0..], nz, dh, d),
                1.0,
                true,
            );
        }
        ContextForm::OntoQueries => {
            hs.a.resize(l * d, 0.0);
            be.gemm(
                ViewMut::new(&mut hs.a, l, d),
                pz,
                View::new(x.n, nz, d),
                1.0,
                false,
            );
            for (i, br) in hs.a.chunks_exact_mut(d).enumerate() {
                let r: f32 = hs.s[i * kc + l..(i + 1) * kc].iter().sum();
                for ((b, &g), &be_) in br.iter_mut().zip(x.gam1).zip(x.bet) {
                    *b = *b * g + r * be_;
                }
            }
            be.gemm(
                ViewMut::new(&mut hs.out, l, dh),
                View::new(&hs.a, l, d),
                View::strided(&x.wv[c0..], d, dh, d),
                1.0,
                true,
            );
        }
    }
}

impl ExpertInfer {
    /// Start a chunk: `ze` is the projected context (`nz × d_e` rows, from
    /// [`Expert::project_context`]); `form` overrides the cheaper form (tests).
    pub fn prepare(&mut self, expert: &Expert, ze: &[f32], form: Option<ContextForm>) {
        let d = expert.d;
        self.nz = ze.len() / d;
        let l = 1 + expert.n_future + expert.horizon;
        let heads = expert.blocks.first().map_or(1, |b| b.attn.heads);
        self.form = form.unwrap_or_else(|| ContextForm::cheaper(l, self.nz, d, heads));
        // Every block normalises the same context with the same epsilon: once per chunk.
        let eps = expert.blocks.first().map_or(1e-5, |b| b.ada_z.eps);
        self.n.resize(ze.len(), 0.0);
        for (o, z) in self.n.chunks_exact_mut(d).zip(ze.chunks_exact(d)) {
            kernels::layernorm_row(z, eps, o);
        }
        self.heads.resize_with(heads, HeadScratch::default);
    }

    /// The form in use for this chunk.
    pub fn form(&self) -> ContextForm {
        self.form
    }

    /// The last block's output at the state token of the last [`ExpertInfer::velocity`].
    pub fn state_out(&self) -> &[f32] {
        &self.state_out
    }

    /// The velocity at `(noisy, tau)` into `v` (`H × ACTION_DIM`); `state` is the expert's
    /// state input, `extra` the token added to the state token (keypoints), if any.
    #[allow(clippy::too_many_arguments)]
    pub fn velocity(
        &mut self,
        be: &dyn Backend,
        expert: &Expert,
        store: &ParamStore,
        state: &[f32],
        extra: Option<&[f32]>,
        noisy: &[f32],
        tau: f32,
        v: &mut [f32],
    ) {
        let d = expert.d;
        let (f, hz) = (expert.n_future, expert.horizon);
        let l = 1 + f + hz;
        let s = self;
        s.tf.resize(expert.time_dim, 0.0);
        time_features(tau, expert.time_dim, &mut s.tf);
        linear(be, store, &expert.time1, &s.tf, &mut s.t1);
        s.t1.iter_mut().for_each(|x| *x = kernels::silu(*x));
        linear(be, store, &expert.time2, &s.t1, &mut s.temb);
        s.cond.clear();
        s.cond.extend(s.temb.iter().map(|&x| kernels::silu(x)));
        linear(be, store, &expert.state_enc, state, &mut s.s_tok);
        if let Some(x) = extra {
            s.s_tok.iter_mut().zip(x).for_each(|(a, &b)| *a += b);
        }
        linear(be, store, &expert.act_in, noisy, &mut s.a1);
        linear(be, store, &expert.act_time, &s.temb, &mut s.tt);
        for row in s.a1.chunks_exact_mut(d) {
            for (a, &t) in row.iter_mut().zip(&s.tt) {
                *a = kernels::silu(*a + t);
            }
        }
        linear(be, store, &expert.act_out, &s.a1, &mut s.rows);
        s.h.clear();
        s.h.extend_from_slice(&s.s_tok);
        s.h.extend_from_slice(store.get(expert.future));
        let pos = store.get(expert.act_pos);
        s.h.extend(s.rows.iter().zip(pos).map(|(&a, &p)| a + p));
        for blk in &expert.blocks {
            linear(be, store, &blk.ada_z.scale, &s.cond, &mut s.gam1);
            s.gam1.iter_mut().for_each(|g| *g += 1.0);
            linear(be, store, &blk.ada_z.shift, &s.cond, &mut s.bet);
            rmsnorm(&s.h, store.get(blk.norm_h.gain), blk.norm_h.eps, &mut s.hn);
            let hn = &s.hn;
            let (q, kh, vh) = (&mut s.q, &mut s.kh, &mut s.vh);
            rayon::join(
                || linear(be, store, &blk.attn.wq, hn, q),
                || {
                    rayon::join(
                        || linear(be, store, &blk.attn.wk, hn, kh),
                        || linear(be, store, &blk.attn.wv, hn, vh),
                    )
                },
            );
            if s.form == ContextForm::Direct {
                s.zt.clear();
                for nr in s.n.chunks_exact(d) {
                    s.zt.extend(
                        nr.iter()
                            .zip(&s.gam1)
                            .zip(&s.bet)
                            .map(|((&x, &g), &b)| x * g + b),
                    );
                }
                let zt = &s.zt;
                let (kz, vz) = (&mut s.kz, &mut s.vz);
                rayon::join(
                    || linear(be, store, &blk.attn.wk, zt, kz),
                    || linear(be, store, &blk.attn.wv, zt, vz),
                );
            }
            let nh = blk.attn.heads;
            let dh = d / nh;
            let input = HeadIn {
                l,
                nz: s.nz,
                d,
                dh,
                scale: 1.0 / (dh as f32).sqrt(),
                q: &s.q,
                kh: &s.kh,
                vh: &s.vh,
                n: &s.n,
                kz: &s.kz,
                vz: &s.vz,
                gam1: &s.gam1,
                bet: &s.bet,
                wk: store.get(blk.attn.wk.w),
                wv: store.get(blk.attn.wv.w),
            };
            let form = s.form;
            s.heads
                .par_iter_mut()
                .enumerate()
                .for_each(|(hd, hs)| head(be, &input, form, hd, hs));
            s.att.resize(l * d, 0.0);
            for (hd, hs) in s.heads.iter().enumerate() {
                for (ar, or) in s.att.chunks_exact_mut(d).zip(hs.out.chunks_exact(dh)) {
                    ar[hd * dh..(hd + 1) * dh].copy_from_slice(or);
                }
            }
            linear(be, store, &blk.attn.wo, &s.att, &mut s.o);
            s.h.iter_mut().zip(&s.o).for_each(|(a, &b)| *a += b);
            rmsnorm(&s.h, store.get(blk.norm2.gain), blk.norm2.eps, &mut s.hn);
            linear(be, store, &blk.mlp.fc1, &s.hn, &mut s.mid);
            s.mid.iter_mut().for_each(|x| *x = kernels::gelu(*x));
            linear(be, store, &blk.mlp.fc2, &s.mid, &mut s.o);
            s.h.iter_mut().zip(&s.o).for_each(|(a, &b)| *a += b);
        }
        s.state_out.clear();
        s.state_out.extend_from_slice(&s.h[..d]);
        rmsnorm(
            &s.h[(1 + f) * d..],
            store.get(expert.final_norm.gain),
            expert.final_norm.eps,
            &mut s.rows,
        );
        linear(be, store, &expert.head, &s.rows, &mut s.o);
        v.copy_from_slice(&s.o);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::action_space::ACTION_DIM;
    use crate::backend::CpuBackend;
    use crate::config::ModelConfig;
    use crate::expert::ExpertRows;
    use crate::layers::{Builder, Graph};
    use crate::tape::Tape;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// The off-tape expert in both forms against the tape's direct form, with every
    /// parameter (the zero-initialised modulations and head included) drawn at random.
    #[test]
    fn both_context_forms_match_the_tape() {
        let cfg = ModelConfig::small();
        let mut store = ParamStore::new();
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let expert = {
            let mut bld = Builder {
                store: &mut store,
                rng: &mut rng,
                std: 0.02,
            };
            Expert::new(&mut bld, &cfg)
        };
        let mut r = ChaCha8Rng::seed_from_u64(11);
        let flat: Vec<f32> = (0..store.len()).map(|_| r.gen_range(-0.08..0.08)).collect();
        store.load_flat(&flat).expect("same length");
        let d = cfg.expert.d_model;
        let nz = 137;
        let ze: Vec<f32> = (0..nz * d).map(|_| r.gen_range(-2.0..2.0)).collect();
        let state: Vec<f32> = (0..cfg.state_len())
            .map(|_| r.gen_range(-1.0..1.0))
            .collect();
        let noisy: Vec<f32> = (0..cfg.flow.horizon * ACTION_DIM)
            .map(|_| r.gen_range(-1.5..1.5))
            .collect();
        let extra: Vec<f32> = (0..d).map(|_| r.gen_range(-0.5..0.5)).collect();
        for tau in [0.0, 0.37, 0.9] {
            let mut tape = Tape::default();
            let want = {
                let mut g = Graph {
                    tape: &mut tape,
                    store: &store,
                };
                let zn = g.input(nz, d, &ze);
                let s = g.input(1, cfg.state_len(), &state);
                let x = g.input(cfg.flow.horizon, ACTION_DIM, &noisy);
                let e = g.input(1, d, &extra);
                let rows = [ExpertRows {
                    z_off: 0,
                    z_len: nz,
                }];
                let (v, so) = expert.forward(&mut g, zn, &rows, s, Some(e), x, &[tau]);
                let p = g.store.flat();
                (g.tape.value(p, v).to_vec(), g.tape.value(p, so).to_vec())
            };
            let scale = want.0.iter().fold(0.0f32, |m, x| m.max(x.abs()));
            assert!(scale > 1e-2, "the velocity is not trivially zero ({scale})");
            for form in [ContextForm::Direct, ContextForm::OntoQueries] {
                let mut run = ExpertInfer::default();
                run.prepare(&expert, &ze, Some(form));
                let mut v = vec![0.0; want.0.len()];
                let be = CpuBackend::default();
                run.velocity(
                    &be,
                    &expert,
                    &store,
                    &state,
                    Some(&extra),
                    &noisy,
                    tau,
                    &mut v,
                );
                for (got, want, what) in [
                    (&v[..], &want.0[..], "velocity"),
                    (run.state_out(), &want.1[..], "state row"),
                ] {
                    let worst = got
                        .iter()
                        .zip(want)
                        .map(|(a, b)| (a - b).abs())
                        .fold(0.0f32, f32::max);
                    let top = want.iter().fold(0.0f32, |m, x| m.max(x.abs()));
                    assert!(
                        worst <= 2e-5 * (1.0 + top),
                        "{form:?} {what} at τ = {tau}: worst difference {worst} (scale {top})"
                    );
                }
            }
        }
    }

    #[test]
    fn the_cheaper_form_follows_the_multiply_adds() {
        // small: 25 latents, ~140 context rows, width 192, 4 heads.
        assert_eq!(
            ContextForm::cheaper(25, 140, 192, 4),
            ContextForm::OntoQueries
        );
        // Many heads and latents over a short context: the direct form.
        assert_eq!(ContextForm::cheaper(64, 20, 64, 8), ContextForm::Direct);
    }
}
