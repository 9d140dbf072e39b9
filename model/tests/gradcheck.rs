//! Central finite-difference checks of every op's backward, and of the whole tiny model on a
//! sample of parameters.
//!
//! Method: each op's output is reduced to a scalar by a masked MSE against zero with random
//! positive weights (itself an op under test); every input is a parameter, so its gradient
//! lands in the flat gradient buffer. The derivative along each coordinate is
//! `(L(θ + ε) − L(θ − ε)) / 2ε` with the loss accumulated in f64 inside the reductions and
//! ε = 1e-3 (ops) / 3e-3 (whole model). Tolerance: |fd − analytic| ≤ 2e-3 + 2e-2·|analytic|
//! for ops, 1e-3 + 5e-2·|analytic| for the model — f32 round-off divided by 2ε is ≈ 1e-4 at
//! these loss scales (the observed worst model error is ≈ 1e-4).

mod common;

use joyra_model::config::{KeyposeSource, ModelConfig};
use joyra_model::loss::StageLoss;
use joyra_model::params::{Init, ParamStore};
use joyra_model::tape::{NodeId, Segment, Tape};
use joyra_model::vla::Vla;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A graph under test: builds a scalar loss on `tape` from the store's parameters.
type Build = dyn Fn(&mut Tape, &ParamStore) -> NodeId;

fn loss_of(tape: &mut Tape, store: &ParamStore, build: &Build) -> f64 {
    tape.reset();
    let l = build(tape, store);
    tape.value(store.flat(), l)[0] as f64
}

fn check(name: &str, store: &mut ParamStore, build: &Build) {
    let mut tape = Tape::default();
    tape.reset();
    let l = build(&mut tape, store);
    let mut grads = vec![0.0; store.len()];
    tape.backward(store, l, &mut grads, &mut |_| {});
    let eps = 1e-3f32;
    let mut worst = 0.0f64;
    for (i, &an) in grads.iter().enumerate() {
        let x = store.flat()[i];
        store.flat_mut()[i] = x + eps;
        let lp = loss_of(&mut tape, store, build);
        store.flat_mut()[i] = x - eps;
        let lm = loss_of(&mut tape, store, build);
        store.flat_mut()[i] = x;
        let fd = (lp - lm) / (2.0 * eps as f64);
        let an = an as f64;
        let err = (fd - an).abs();
        worst = worst.max(err);
        assert!(
            err <= 2e-3 + 2e-2 * an.abs(),
            "{name}: coordinate {i}: finite difference {fd} vs backward {an}"
        );
    }
    assert!(
        grads.iter().any(|&g| g != 0.0),
        "{name}: every gradient is zero, the check proves nothing"
    );
    eprintln!(
        "{name}: {} coordinates, worst |fd − analytic| = {worst:.2e}",
        store.len()
    );
}

struct Setup {
    store: ParamStore,
    rng: ChaCha8Rng,
}

impl Setup {
    fn new(seed: u64) -> Self {
        Setup {
            store: ParamStore::new(),
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }
    fn p(&mut self, name: &str, shape: &[usize], std: f32) -> joyra_model::params::ParamId {
        self.store
            .register(name, shape, Init::Normal(std), true, &mut self.rng)
    }
}

/// Scalarise `y` by a masked MSE against 0 with random positive weights.
fn reduce(tape: &mut Tape, store: &ParamStore, y: NodeId, seed: u64) -> NodeId {
    let (r, c) = tape.shape(y);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let m: Vec<f32> = (0..r * c).map(|_| rng.gen_range(0.2..1.0)).collect();
    let t: Vec<f32> = (0..r * c).map(|_| rng.gen_range(-0.5..0.5)).collect();
    let tn = tape.input(r, c, &t);
    let mn = tape.input(r, c, &m);
    tape.masked_mse(store.flat(), y, tn, mn)
}

#[test]
fn matmul_both_layouts() {
    let mut s = Setup::new(1);
    let a = s.p("a", &[3, 4], 1.0);
    let b = s.p("b", &[4, 5], 1.0);
    let bt = s.p("bt", &[5, 4], 1.0);
    check("matmul", &mut s.store, &move |t, st| {
        let (an, bn) = (t.param(st, a), t.param(st, b));
        let y = t.matmul(st.flat(), an, bn, false);
        reduce(t, st, y, 9)
    });
    check("matmul_trans_b", &mut s.store, &move |t, st| {
        let (an, bn) = (t.param(st, a), t.param(st, bt));
        let y = t.matmul(st.flat(), an, bn, true);
        reduce(t, st, y, 9)
    });
}

#[test]
fn elementwise_ops() {
    let mut s = Setup::new(2);
    let x = s.p("x", &[3, 4], 1.0);
    let y = s.p("y", &[3, 4], 1.0);
    let b = s.p("b", &[4], 1.0);
    check("add_bias", &mut s.store, &move |t, st| {
        let (xn, bn) = (t.param(st, x), t.param(st, b));
        let o = t.add_bias(st.flat(), xn, bn);
        reduce(t, st, o, 3)
    });
    check("add", &mut s.store, &move |t, st| {
        let (xn, yn) = (t.param(st, x), t.param(st, y));
        let o = t.add(st.flat(), xn, yn);
        reduce(t, st, o, 3)
    });
    check("mul", &mut s.store, &move |t, st| {
        let (xn, yn) = (t.param(st, x), t.param(st, y));
        let o = t.mul(st.flat(), xn, yn);
        reduce(t, st, o, 3)
    });
    check("scale_shift", &mut s.store, &move |t, st| {
        let xn = t.param(st, x);
        let o = t.scale_shift(st.flat(), xn, -1.7, 0.3);
        reduce(t, st, o, 3)
    });
    check("gelu", &mut s.store, &move |t, st| {
        let xn = t.param(st, x);
        let o = t.gelu(st.flat(), xn);
        reduce(t, st, o, 3)
    });
    check("silu", &mut s.store, &move |t, st| {
        let xn = t.param(st, x);
        let o = t.silu(st.flat(), xn);
        reduce(t, st, o, 3)
    });
}

#[test]
fn norms() {
    let mut s = Setup::new(3);
    let x = s.p("x", &[3, 6], 1.0);
    let g = s.p("g", &[6], 1.0);
    check("rmsnorm", &mut s.store, &move |t, st| {
        let (xn, gn) = (t.param(st, x), t.param(st, g));
        let o = t.rmsnorm(st.flat(), xn, gn, 1e-5);
        reduce(t, st, o, 4)
    });
    check("layernorm", &mut s.store, &move |t, st| {
        let xn = t.param(st, x);
        let o = t.layernorm(st.flat(), xn, 1e-5);
        reduce(t, st, o, 4)
    });
}

#[test]
fn gather_and_concat_rows() {
    let mut s = Setup::new(4);
    let x = s.p("x", &[4, 3], 1.0);
    let y = s.p("y", &[2, 3], 1.0);
    check("gather_rows (with repeats)", &mut s.store, &move |t, st| {
        let xn = t.param(st, x);
        let o = t.gather_rows(st.flat(), xn, &[3, 0, 3, 1, 3]);
        reduce(t, st, o, 5)
    });
    check("concat_rows", &mut s.store, &move |t, st| {
        let (xn, yn) = (t.param(st, x), t.param(st, y));
        let o = t.concat_rows(st.flat(), &[yn, xn, yn]);
        reduce(t, st, o, 5)
    });
}

#[test]
fn attention_prefix_lm_and_full() {
    let mut s = Setup::new(5);
    // Two packed sequences of lengths 4 and 3 (width 4, 2 heads).
    let q = s.p("q", &[7, 4], 1.0);
    let k = s.p("k", &[7, 4], 1.0);
    let v = s.p("v", &[7, 4], 1.0);
    check("attention (prefix-LM)", &mut s.store, &move |t, st| {
        let (qn, kn, vn) = (t.param(st, q), t.param(st, k), t.param(st, v));
        let segs = [
            Segment {
                q_off: 0,
                q_len: 4,
                k_off: 0,
                k_len: 4,
                prefix: 2,
                causal_shift: 0,
            },
            Segment {
                q_off: 4,
                q_len: 3,
                k_off: 4,
                k_len: 3,
                prefix: 1,
                causal_shift: 0,
            },
        ];
        let o = t.attention(st.flat(), qn, kn, vn, 2, &segs);
        reduce(t, st, o, 6)
    });
    let q2 = s.p("q2", &[3, 4], 1.0);
    check("attention (full, cross)", &mut s.store, &move |t, st| {
        let (qn, kn, vn) = (t.param(st, q2), t.param(st, k), t.param(st, v));
        let segs = [Segment::full(0, 2, 0, 5), Segment::full(2, 1, 5, 2)];
        let o = t.attention(st.flat(), qn, kn, vn, 2, &segs);
        reduce(t, st, o, 6)
    });
    // Inputs that are nodes, not parameters: the backward's per-segment parallel path.
    check(
        "attention (segments in parallel)",
        &mut s.store,
        &move |t, st| {
            let (qp, kp, vp) = (t.param(st, q), t.param(st, k), t.param(st, v));
            let qn = t.scale_shift(st.flat(), qp, 1.5, 0.1);
            let kn = t.scale_shift(st.flat(), kp, 0.7, 0.0);
            let vn = t.scale_shift(st.flat(), vp, 1.0, -0.2);
            let segs = [
                Segment {
                    q_off: 0,
                    q_len: 4,
                    k_off: 0,
                    k_len: 4,
                    prefix: 2,
                    causal_shift: 0,
                },
                Segment::full(4, 3, 4, 3),
            ];
            let o = t.attention(st.flat(), qn, kn, vn, 2, &segs);
            reduce(t, st, o, 6)
        },
    );
}

#[test]
fn cross_entropy_and_masked_mse() {
    let mut s = Setup::new(6);
    let l = s.p("logits", &[4, 5], 1.5);
    check("cross_entropy", &mut s.store, &move |t, st| {
        let ln = t.param(st, l);
        t.cross_entropy(st.flat(), ln, &[1, 4, 0, 4], &[1.0, 0.5, 0.0, 2.0])
    });
    check("masked_mse", &mut s.store, &move |t, st| {
        let ln = t.param(st, l);
        reduce(t, st, ln, 7)
    });
}

#[test]
fn attention_masks_what_it_should() {
    // A query must not depend on a key it may not see: perturbing a later target key leaves
    // an earlier row's output unchanged (bit for bit).
    let mut s = Setup::new(8);
    let q = s.p("q", &[5, 4], 1.0);
    let k = s.p("k", &[5, 4], 1.0);
    let v = s.p("v", &[5, 4], 1.0);
    let seg = [Segment {
        q_off: 0,
        q_len: 5,
        k_off: 0,
        k_len: 5,
        prefix: 2,
        causal_shift: 0,
    }];
    let run = |st: &ParamStore| {
        let mut t = Tape::default();
        let (qn, kn, vn) = (t.param(st, q), t.param(st, k), t.param(st, v));
        let o = t.attention(st.flat(), qn, kn, vn, 2, &seg);
        t.value(st.flat(), o).to_vec()
    };
    let before = run(&s.store);
    let kv = s.store.view(k).offset;
    let vv = s.store.view(v).offset;
    // Perturb key and value of row 3 (a causal target row).
    for j in 0..4 {
        s.store.flat_mut()[kv + 3 * 4 + j] += 0.5;
        s.store.flat_mut()[vv + 3 * 4 + j] -= 0.5;
    }
    let after = run(&s.store);
    // Rows 0, 1 (prefix) and 2 (target before row 3) do not see row 3; rows 3 and 4 do.
    assert_eq!(&before[..12], &after[..12]);
    assert_ne!(&before[12..], &after[12..]);
}

/// Randomise every parameter (so zero-initialised heads and modulations are active).
fn randomise(vla: &mut Vla, seed: u64, std: f32) {
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    for x in vla.params_mut().flat_mut() {
        *x = std * joyra_model::params::standard_normal(&mut r);
    }
    // Norm gains near one.
    let gains: Vec<_> = vla
        .params()
        .views()
        .iter()
        .filter(|v| v.name.ends_with(".gain"))
        .map(|v| v.range())
        .collect();
    for g in gains {
        for x in &mut vla.params_mut().flat_mut()[g] {
            *x += 1.0;
        }
    }
}

#[test]
fn whole_tiny_model_matches_finite_differences() {
    whole_model_matches_finite_differences(ModelConfig::tiny(), StageLoss::Stage2 { alpha: 0.7 });
}

/// Several (τ, noise) draws per example share the backbone's context rows: the gradients of
/// the copies must add up through the gather.
#[test]
fn several_flow_draws_per_example_match_finite_differences() {
    let mut cfg = ModelConfig::tiny();
    cfg.flow.samples = 3;
    whole_model_matches_finite_differences(cfg, StageLoss::Stage2 { alpha: 0.7 });
}

#[test]
fn past_state_motions_match_finite_differences() {
    let mut cfg = ModelConfig::tiny();
    cfg.expert.state_history = 2;
    whole_model_matches_finite_differences(cfg, StageLoss::Stage2 { alpha: 0.7 });
}

/// The spatial-softmax keypoint readout (`ModelConfig::keypoints`) against central
/// differences, through the whole tiny model.
#[test]
fn spatial_keypoints_match_finite_differences() {
    let mut cfg = ModelConfig::tiny();
    cfg.readouts.keypoints.count = 2;
    whole_model_matches_finite_differences(cfg, StageLoss::Stage2 { alpha: 0.7 });
}

/// The fitted pixel read-out (`ModelConfig::pixel_ridge`): its projection against central
/// differences through the whole tiny model, alone and beside the keypoint read-outs with the
/// keypose head reading their sum. Its fitted map `W`, `b` is a constant of the model (fitted
/// once by least squares, never trained): the loss moves with it, but its gradient must be
/// exactly zero, so that AdamW leaves it where the fit put it.
#[test]
fn pixel_ridge_matches_finite_differences_and_holds_its_fit_constant() {
    let mut cfg = ModelConfig::tiny();
    cfg.readouts.pixel_ridge.frames = 16;
    let fixed = ["expert.pixel_ridge.w", "expert.pixel_ridge.b"];
    check_whole_model(cfg.clone(), StageLoss::Stage3, &fixed);
    cfg.readouts.keypoints.count = 2;
    cfg.readouts.keypose.weight = 0.7;
    cfg.readouts.keypose.hidden = 8;
    check_whole_model(cfg, StageLoss::Stage2 { alpha: 0.7 }, &fixed);
}

#[test]
fn keypose_head_matches_finite_differences() {
    let mut cfg = ModelConfig::tiny();
    cfg.readouts.keypoints.count = 2;
    cfg.readouts.keypose.weight = 0.7;
    cfg.readouts.keypose.hidden = 8;
    whole_model_matches_finite_differences(cfg.clone(), StageLoss::Stage3);
    whole_model_matches_finite_differences(cfg, StageLoss::Stage2 { alpha: 0.7 });
}

#[test]
fn keypose_head_on_the_expert_matches_finite_differences() {
    // No keypoints at all: the head reads the expert's state row, every flow draw.
    let mut cfg = ModelConfig::tiny();
    cfg.readouts.keypose.weight = 0.7;
    cfg.readouts.keypose.hidden = 8;
    cfg.readouts.keypose.source = KeyposeSource::Expert;
    cfg.flow.samples = 2;
    whole_model_matches_finite_differences(cfg.clone(), StageLoss::Stage3);
    cfg.readouts.keypoints.count = 2;
    whole_model_matches_finite_differences(cfg, StageLoss::Stage2 { alpha: 0.7 });
}

fn whole_model_matches_finite_differences(cfg: ModelConfig, stage: StageLoss) {
    check_whole_model(cfg, stage, &[]);
}

/// Every parameter view's gradient against central differences, except the views named in
/// `constants`: those must get a gradient of exactly zero, and must move the loss (else
/// "constant" would be untested).
fn check_whole_model(cfg: ModelConfig, stage: StageLoss, constants: &[&str]) {
    let mut vla = Vla::new(cfg.clone(), 11).expect("tiny is valid");
    randomise(&mut vla, 12, 0.15);
    let ex = common::batch(&cfg, 100, 3);
    let mut grads = vec![0.0; vla.param_count()];
    vla.loss_and_grad(&ex, &stage, 5, &mut grads)
        .expect("valid batch");
    // Sample: the first and a random coordinate of every view.
    let mut r = ChaCha8Rng::seed_from_u64(13);
    let mut coords = Vec::new();
    for v in vla.params().views() {
        coords.push((v.name.clone(), v.offset));
        coords.push((v.name.clone(), v.offset + r.gen_range(0..v.len)));
    }
    let eps = 3e-3f32;
    let mut checked_nonzero = 0;
    let mut constants_moved = 0;
    for (name, i) in coords {
        if constants.contains(&name.as_str()) {
            let id = vla.params().id(&name).expect("a registered view");
            let range = vla.params().view(id).range();
            assert!(
                grads[range].iter().all(|&g| g == 0.0),
                "{name} is a constant of the model, yet it has a non-zero gradient"
            );
            let x = vla.params().flat()[i];
            vla.params_mut().flat_mut()[i] = x + 0.5;
            let lp = vla.loss(&ex, &stage, 5).expect("valid").total;
            vla.params_mut().flat_mut()[i] = x;
            let l0 = vla.loss(&ex, &stage, 5).expect("valid").total;
            if lp != l0 {
                constants_moved += 1;
            }
            continue;
        }
        let x = vla.params().flat()[i];
        vla.params_mut().flat_mut()[i] = x + eps;
        let lp = vla.loss(&ex, &stage, 5).expect("valid").total as f64;
        vla.params_mut().flat_mut()[i] = x - eps;
        let lm = vla.loss(&ex, &stage, 5).expect("valid").total as f64;
        vla.params_mut().flat_mut()[i] = x;
        let fd = (lp - lm) / (2.0 * eps as f64);
        let an = grads[i] as f64;
        if an != 0.0 {
            checked_nonzero += 1;
        }
        assert!(
            (fd - an).abs() <= 1e-3 + 5e-2 * an.abs(),
            "{name} (flat index {i}): finite difference {fd} vs backward {an}"
        );
    }
    assert!(
        checked_nonzero > 50,
        "only {checked_nonzero} sampled gradients were non-zero"
    );
    assert!(
        constants.is_empty() || constants_moved > 0,
        "none of the constants {constants:?} moved the loss: the check would pass for a map \
         the model never reads"
    );
}
