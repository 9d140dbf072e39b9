//! Behaviour of the whole policy: masking, over-fitting, determinism, the KV cache, errors,
//! buffer reuse and the gradient-ready hook. Examples are hand-built (tests/common).

mod common;

use joyra_model::action_space::{Embodiment, ACTION_DIM};
use joyra_model::batch::Example;
use joyra_model::config::{KeyposeSource, ModelConfig, RidgeRoute};
use joyra_model::error::ModelError;
use joyra_model::loss::StageLoss;
use joyra_model::optim::{AdamW, AdamWConfig, LrSchedule};
use joyra_model::vla::Vla;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn tiny() -> (ModelConfig, Vla) {
    let cfg = ModelConfig::tiny();
    let vla = Vla::new(cfg.clone(), 21).expect("tiny is valid");
    (cfg, vla)
}

#[test]
fn masked_dimensions_get_exactly_zero_gradient() {
    let (cfg, mut vla) = tiny();
    // G1 with grippers only: dims 14..32 are unrealised.
    let ex: Vec<_> = (0..4).map(|i| common::example(&cfg, 40 + i, 1)).collect();
    let mut g = vec![0.0; vla.param_count()];
    vla.loss_and_grad(&ex, &StageLoss::Stage3, 1, &mut g)
        .expect("valid");
    let w = vla
        .params()
        .view(vla.params().id("expert.velocity_head.w").expect("exists"))
        .clone();
    let b = vla
        .params()
        .view(vla.params().id("expert.velocity_head.b").expect("exists"))
        .clone();
    let realised = Embodiment::G1Gripper.mask();
    let d_in = w.shape[0];
    for (d, &r) in realised.iter().enumerate() {
        let col: Vec<f32> = (0..d_in)
            .map(|i| g[w.offset + i * ACTION_DIM + d])
            .collect();
        if r {
            assert!(
                col.iter().any(|&x| x != 0.0),
                "realised dim {d} got no gradient"
            );
            assert_ne!(g[b.offset + d], 0.0);
        } else {
            assert!(
                col.iter().all(|&x| x == 0.0),
                "unrealised dim {d} got a gradient"
            );
            assert_eq!(g[b.offset + d], 0.0, "unrealised dim {d} bias");
        }
    }
}

#[test]
fn padded_steps_and_masked_values_contribute_nothing() {
    let (cfg, mut vla) = tiny();
    let ex: Vec<_> = (0..3).map(|i| common::example(&cfg, 60 + i, 2)).collect();
    let mut garbage = ex.clone();
    for e in &mut garbage {
        for (a, &m) in e.actions.iter_mut().zip(&e.action_mask) {
            if m == 0.0 {
                *a = 1e3;
            }
        }
    }
    for stage in [StageLoss::Stage2 { alpha: 1.0 }, StageLoss::Stage3] {
        let mut g1 = vec![0.0; vla.param_count()];
        let mut g2 = vec![0.0; vla.param_count()];
        let r1 = vla.loss_and_grad(&ex, &stage, 4, &mut g1).expect("valid");
        let r2 = vla
            .loss_and_grad(&garbage, &stage, 4, &mut g2)
            .expect("valid");
        assert_eq!(r1.total.to_bits(), r2.total.to_bits());
        assert!(g1.iter().zip(&g2).all(|(a, b)| a.to_bits() == b.to_bits()));
    }
    // And the masked values are really not all equal to begin with: real data changes the loss.
    let mut other = ex.clone();
    for e in &mut other {
        for (a, &m) in e.actions.iter_mut().zip(&e.action_mask) {
            if m > 0.0 {
                *a += 0.5;
            }
        }
    }
    let a = vla.loss(&ex, &StageLoss::Stage3, 4).expect("valid").total;
    let b = vla
        .loss(&other, &StageLoss::Stage3, 4)
        .expect("valid")
        .total;
    assert_ne!(a, b);
}

fn train(
    vla: &mut Vla,
    ex: &[joyra_model::batch::Example],
    stage: StageLoss,
    steps: u64,
    lr: f32,
) -> Vec<f32> {
    let cfg = AdamWConfig {
        schedule: LrSchedule {
            peak_lr: lr,
            min_lr: lr * 0.1,
            warmup_steps: 10,
            total_steps: steps,
        },
        weight_decay: 0.0,
        ..AdamWConfig::default()
    };
    let mut opt = AdamW::new(cfg, vla.params().decay_mask());
    let mut g = vec![0.0; vla.param_count()];
    let mut losses = Vec::new();
    for s in 0..steps {
        let r = vla
            .loss_and_grad(ex, &stage, 1000 + s, &mut g)
            .expect("valid");
        losses.push(r.total);
        opt.step(vla.params_mut().flat_mut(), &g)
            .expect("same layout");
    }
    losses
}

#[test]
fn overfits_eight_examples_stage1_and_stage2() {
    let (cfg, mut vla) = tiny();
    let ex: Vec<_> = (0..8)
        .map(|i| common::example(&cfg, 80 + i, i as usize % 2))
        .collect();
    let s1 = StageLoss::Stage1;
    let before = vla
        .loss(&ex, &s1, 0)
        .expect("valid")
        .nll
        .expect("has tokens");
    train(&mut vla, &ex, s1, 150, 1e-2);
    let after = vla
        .loss(&ex, &s1, 0)
        .expect("valid")
        .nll
        .expect("has tokens");
    eprintln!("stage-1 NLL {before} → {after}");
    assert!(after * 10.0 <= before, "stage-1 NLL {before} → {after}");

    let (_, mut vla) = tiny();
    let s2 = StageLoss::Stage2 { alpha: 1.0 };
    // Evaluate on a fixed set of noise draws (the same before and after).
    let eval = |v: &mut Vla| {
        (0..4)
            .map(|k| v.loss(&ex, &s2, 7 + k).expect("valid").total)
            .sum::<f32>()
            / 4.0
    };
    let before = eval(&mut vla);
    train(&mut vla, &ex, s2, 400, 5e-3);
    let after = eval(&mut vla);
    eprintln!("stage-2 loss {before} → {after}");
    assert!(after * 10.0 <= before, "stage-2 loss {before} → {after}");
}

#[test]
fn same_seed_same_loss_bits_after_20_steps() {
    let cfg = ModelConfig::tiny();
    let ex = common::batch(&cfg, 300, 6);
    let run = |seed: u64| {
        let mut v = Vla::new(cfg.clone(), seed).expect("valid");
        let l = train(&mut v, &ex, StageLoss::Stage2 { alpha: 0.5 }, 20, 3e-3);
        (
            l[19].to_bits(),
            v.params()
                .flat()
                .iter()
                .map(|x| x.to_bits())
                .collect::<Vec<_>>(),
        )
    };
    let (a, pa) = run(5);
    let (b, pb) = run(5);
    let (c, _) = run(6);
    assert_eq!(a, b);
    assert_eq!(pa, pb);
    assert_ne!(a, c, "a different seed must give a different run");
}

#[test]
fn kv_cached_decoding_matches_the_full_forward() {
    let (cfg, mut vla) = tiny();
    let mut e = common::example(&cfg, 500, 0);
    e.target_tokens.truncate(1);
    e.target_mask.truncate(1);
    e.expert_visible_targets = 1;
    let inf = vla.infer(&e, 6, common::EOS, 3).expect("valid");
    assert!(!inf.subtask_tokens.is_empty());
    // Teacher-force the generated tokens and recompute every logit with the packed forward.
    let mut full = e.clone();
    full.target_tokens.extend(&inf.subtask_tokens);
    full.target_mask = vec![1.0; full.target_tokens.len()];
    let h = vla.hidden_states(&full).expect("valid");
    let d = cfg.backbone.d_model;
    let emb = vla
        .params()
        .get_named("backbone.tok_embed")
        .expect("exists")
        .to_vec();
    let p = cfg.image_tokens() + e.prefix_tokens.len();
    for (j, &t) in inf.subtask_tokens.iter().enumerate() {
        let row = &h[(p + j) * d..(p + j + 1) * d];
        let logits: Vec<f32> = (0..cfg.backbone.vocab_size)
            .map(|v| {
                row.iter()
                    .zip(&emb[v * d..(v + 1) * d])
                    .map(|(a, b)| a * b)
                    .sum()
            })
            .collect();
        let best = joyra_model::kernels::argmax(&logits);
        assert_eq!(best as u32, t, "generated token {j}");
    }
    // The same example infers the same bits; a different noise seed moves the actions.
    let again = vla.infer(&e, 6, common::EOS, 3).expect("valid");
    assert_eq!(inf, again);
    let other = vla.infer(&e, 6, common::EOS, 4).expect("valid");
    assert_ne!(inf.actions, other.actions);
}

#[test]
fn zero_starting_noise_gives_the_same_chunk_for_every_seed() {
    let (cfg, mut vla) = tiny();
    let mut e = common::example(&cfg, 502, 0);
    let m = Embodiment::SingleArmGripper.mask();
    e.action_mask = (0..cfg.flow.horizon)
        .flat_map(|_| m.iter().map(|&b| if b { 1.0 } else { 0.0 }))
        .collect();
    let sampled = vla.infer(&e, 2, common::EOS, 3).expect("valid");
    assert_eq!(vla.noise_scale(), 1.0);
    for bad in [-0.5, f32::NAN, f32::INFINITY] {
        assert!(vla.set_noise_scale(bad).is_err(), "{bad} refused");
    }
    assert_eq!(vla.noise_scale(), 1.0, "a refused scale changes nothing");
    vla.set_noise_scale(0.0).expect("valid");
    let a = vla.infer(&e, 2, common::EOS, 3).expect("valid");
    let b = vla.infer(&e, 2, common::EOS, 4).expect("valid");
    assert_eq!(a.actions, b.actions, "no noise: the seed does not matter");
    assert_ne!(a.actions, sampled.actions);
    assert!(a.actions.iter().all(|x| x.is_finite()));
    for (i, &x) in a.actions.iter().enumerate() {
        if !m[i % ACTION_DIM] {
            assert_eq!(x, 0.0, "unrealised element {i} stays 0");
        }
    }
    // Scale 1 is the sampling of before, bit for bit.
    vla.set_noise_scale(1.0).expect("valid");
    assert_eq!(vla.infer(&e, 2, common::EOS, 3).expect("valid"), sampled);
}

#[test]
fn inference_zeroes_unrealised_dimensions() {
    let (cfg, mut vla) = tiny();
    let mut e = common::example(&cfg, 501, 0);
    let m = Embodiment::SingleArmGripper.mask();
    e.action_mask = (0..cfg.flow.horizon)
        .flat_map(|_| m.iter().map(|&b| if b { 1.0 } else { 0.0 }))
        .collect();
    let inf = vla.infer(&e, 3, common::EOS, 9).expect("valid");
    assert_eq!(inf.actions.len(), cfg.chunk_len());
    for (i, &a) in inf.actions.iter().enumerate() {
        if m[i % ACTION_DIM] {
            assert!(a.is_finite());
        } else {
            assert_eq!(a, 0.0, "element {i}");
        }
    }
}

#[test]
fn bad_examples_are_errors_not_panics() {
    let (cfg, mut vla) = tiny();
    let good = common::example(&cfg, 600, 0);
    let mut g = vec![0.0; vla.param_count()];
    let mut e = good.clone();
    e.images.pop();
    let err = vla
        .loss_and_grad(&[good.clone(), e], &StageLoss::Stage1, 0, &mut g)
        .unwrap_err();
    assert!(
        matches!(
            err,
            ModelError::BadExample {
                index: 1,
                field: "images",
                ..
            }
        ),
        "{err}"
    );
    let mut e = good.clone();
    e.target_tokens[1] = cfg.backbone.vocab_size as u32;
    assert!(matches!(
        vla.loss(&[e], &StageLoss::Stage1, 0),
        Err(ModelError::BadExample {
            field: "target_tokens",
            ..
        })
    ));
    let mut e = good.clone();
    e.actions.pop();
    assert!(matches!(
        vla.infer(&e, 2, 2, 0),
        Err(ModelError::BadExample {
            field: "actions",
            ..
        })
    ));
    let mut e = good.clone();
    e.expert_visible_targets = 99;
    assert!(matches!(
        vla.loss(&[e], &StageLoss::Stage3, 0),
        Err(ModelError::BadExample {
            field: "expert_visible_targets",
            ..
        })
    ));
    assert!(matches!(
        vla.loss(&[], &StageLoss::Stage1, 0),
        Err(ModelError::EmptyBatch)
    ));
    let mut short = vec![0.0; 3];
    assert!(matches!(
        vla.loss_and_grad(&[good], &StageLoss::Stage1, 0, &mut short),
        Err(ModelError::BufferLen { .. })
    ));
    assert!(matches!(
        ModelConfig::named("huge"),
        Err(ModelError::UnknownConfig { .. })
    ));
}

#[test]
fn steady_state_steps_reuse_the_tape_buffers() {
    let (cfg, mut vla) = tiny();
    let ex = common::batch(&cfg, 700, 8);
    let mut g = vec![0.0; vla.param_count()];
    let stage = StageLoss::Stage2 { alpha: 1.0 };
    vla.loss_and_grad(&ex, &stage, 0, &mut g).expect("valid");
    let cap = vla.tape_capacity_floats();
    for s in 1..4 {
        vla.loss_and_grad(&ex, &stage, s, &mut g).expect("valid");
        assert_eq!(
            vla.tape_capacity_floats(),
            cap,
            "step {s} grew the tape's buffers"
        );
    }
}

#[test]
fn ready_hook_reports_every_parameter_once_and_final() {
    let (cfg, mut vla) = tiny();
    let ex = common::batch(&cfg, 800, 4);
    let n = vla.param_count();
    let mut g = vec![0.0; n];
    let mut seen = vec![0u8; n];
    let mut ranges = Vec::new();
    vla.loss_and_grad_with_hook(
        &ex,
        &StageLoss::Stage2 { alpha: 1.0 },
        2,
        &mut g,
        &mut |r| {
            for i in r.clone() {
                seen[i] += 1;
            }
            ranges.push(r);
        },
    )
    .expect("valid");
    assert!(seen.iter().all(|&c| c == 1));
    assert_eq!(ranges.len(), vla.params().views().len());
    // Stage 1 never touches the expert: its ranges are reported first, as zeros.
    let mut first = None;
    vla.loss_and_grad_with_hook(&ex, &StageLoss::Stage1, 2, &mut g, &mut |r| {
        first.get_or_insert(r);
    })
    .expect("valid");
    let first = first.expect("some range");
    let expert0 = vla
        .params()
        .views()
        .iter()
        .find(|v| v.name.starts_with("expert."))
        .expect("expert params")
        .range();
    assert_eq!(first, expert0);
    assert!(g[expert0].iter().all(|&x| x == 0.0));
}

#[test]
fn schedule_and_clipping() {
    let s = LrSchedule {
        peak_lr: 1.0,
        min_lr: 0.1,
        warmup_steps: 4,
        total_steps: 14,
    };
    assert_eq!(s.lr(0), 0.25);
    assert_eq!(s.lr(3), 1.0);
    assert!((s.lr(9) - 0.55).abs() < 1e-6);
    assert!((s.lr(14) - 0.1).abs() < 1e-6);
    let mut opt = AdamW::new(
        AdamWConfig {
            schedule: LrSchedule::constant(0.1),
            max_grad_norm: Some(1.0),
            weight_decay: 0.0,
            ..AdamWConfig::default()
        },
        vec![1.0; 2],
    );
    let mut p = vec![0.0, 0.0];
    let st = opt.step(&mut p, &[3.0, 4.0]).expect("same length");
    assert_eq!(st.grad_norm, 5.0);
    assert!(st.clipped);
    // Adam's first step moves every coordinate by lr·sign(g), whatever the scale.
    assert!(
        (p[0] + 0.1).abs() < 1e-5 && (p[1] + 0.1).abs() < 1e-5,
        "{p:?}"
    );
    assert!(opt.step(&mut p, &[1.0]).is_err());
}

/// Training and inference must agree on the flow: after overfitting four examples with the
/// flow loss alone, `infer` (prefix once, context projected once, 10 Euler steps from noise)
/// must land each example's chunk near its own actions, much nearer than the other examples'.
#[test]
fn inference_reproduces_the_overfit_action_chunks() {
    let (cfg, mut vla) = tiny();
    let ex: Vec<_> = (0..4).map(|i| common::example(&cfg, 700 + i, 0)).collect();
    // 2,000 steps take the flow loss from 1.39 to ≈ 0.006; at 600 (loss ≈ 0.27) the chunks
    // are still 0.29 off, which is what an under-trained policy looks like.
    let losses = train(&mut vla, &ex, StageLoss::Stage3, 2000, 5e-3);
    eprintln!("flow loss {} → {}", losses[0], losses[losses.len() - 1]);
    let m = Embodiment::G1Gripper.mask();
    let dist = |a: &[f32], b: &[f32]| {
        let (mut s, mut n) = (0.0f32, 0);
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            if m[i % ACTION_DIM] {
                s += (x - y).abs();
                n += 1;
            }
        }
        s / n as f32
    };
    for (i, e) in ex.iter().enumerate() {
        let mut q = e.clone();
        q.target_tokens.truncate(e.expert_visible_targets);
        q.target_mask.truncate(e.expert_visible_targets);
        let inf = vla.infer(&q, 0, common::EOS, 31 + i as u64).expect("valid");
        let own = dist(&inf.actions, &e.actions);
        let others = ex
            .iter()
            .enumerate()
            .filter(|&(j, _)| j != i)
            .map(|(_, o)| dist(&inf.actions, &o.actions))
            .fold(f32::INFINITY, f32::min);
        eprintln!("example {i}: |inferred − own| {own:.4}, nearest other {others:.4}");
        assert!(
            own * 4.0 < others,
            "example {i}: own {own}, others {others}"
        );
    }
}

/// `sincos_positions` starts the position table at the sin-cos code: the policy's
/// `backbone.pos_embed` is that table, neighbouring patches are coded closer than far ones,
/// the same cell of two cameras differs only in the camera share, and the default start is
/// unchanged (random, not the table).
#[test]
fn sincos_positions_start_the_table_at_a_2d_code() {
    use joyra_model::backbone::sincos_table;
    let mut cfg = ModelConfig::tiny();
    cfg.backbone.sincos_positions = true;
    let vla = Vla::new(cfg.clone(), 21).expect("valid");
    let table = sincos_table(&cfg);
    let d = cfg.backbone.d_model;
    assert_eq!(table.len(), cfg.max_seq() * d);
    let got = vla
        .params()
        .get_named("backbone.pos_embed")
        .expect("exists");
    assert_eq!(got, &table[..]);
    let rms = (table.iter().map(|v| v * v).sum::<f32>() / table.len() as f32).sqrt();
    assert!((rms - 0.1).abs() < 1e-4, "rms {rms}");

    let g = cfg.backbone.image_size / cfg.backbone.patch_size;
    assert!(g >= 2, "tiny has a grid to test on");
    let row = |p: usize| &table[p * d..(p + 1) * d];
    let dist = |a: usize, b: usize| -> f32 {
        row(a)
            .iter()
            .zip(row(b))
            .map(|(x, y)| (x - y).powi(2))
            .sum::<f32>()
    };
    // Patch (0,0) is nearer (0,1) than (g-1,g-1), and no two patches share a code.
    assert!(dist(0, 1) < dist(0, g * g - 1));
    for a in 0..cfg.image_tokens() {
        for b in 0..a {
            assert!(dist(a, b) > 1e-6, "positions {a} and {b} coded alike");
        }
    }
    // The same cell in cameras 0 and 1: equal outside the camera quarter.
    let (c0, c1) = (row(1), row(g * g + 1));
    assert_ne!(&c0[..d / 4], &c1[..d / 4]);
    assert_eq!(&c0[d / 4..], &c1[d / 4..]);

    let plain = Vla::new(ModelConfig::tiny(), 21).expect("valid");
    let p = plain
        .params()
        .get_named("backbone.pos_embed")
        .expect("exists");
    assert_ne!(p, &table[..]);
}

/// Without proprioception the state does not reach the expert: two examples that differ only
/// in their state give the same flow loss, the same gradient and the same chunk; with it
/// (the default) they differ.
#[test]
fn without_proprioception_the_state_changes_nothing() {
    let check = |proprioception: bool| -> (bool, bool, bool) {
        let mut cfg = ModelConfig::tiny();
        cfg.expert.proprioception = proprioception;
        let mut vla = Vla::new(cfg.clone(), 21).expect("valid");
        // The velocity head starts at zero (the chunk ignores every input then): give it
        // values, so that what reaches the expert shows in the output.
        let head = vla.params().id("expert.velocity_head.w").expect("exists");
        let range = vla.params().view(head).range();
        for (i, w) in vla.params_mut().flat_mut()[range].iter_mut().enumerate() {
            *w = 0.05 * ((i as f32) * 0.37).sin();
        }
        let a = common::example(&cfg, 40, 1);
        let mut b = a.clone();
        for (i, s) in b.state.iter_mut().enumerate() {
            *s += 0.5 + 0.1 * i as f32;
        }
        let (mut ga, mut gb) = (vec![0.0; vla.param_count()], vec![0.0; vla.param_count()]);
        let la = vla
            .loss_and_grad(std::slice::from_ref(&a), &StageLoss::Stage3, 5, &mut ga)
            .expect("valid")
            .flow;
        let lb = vla
            .loss_and_grad(std::slice::from_ref(&b), &StageLoss::Stage3, 5, &mut gb)
            .expect("valid")
            .flow;
        let ia = vla.infer(&a, 6, common::EOS, 3).expect("valid").actions;
        let ib = vla.infer(&b, 6, common::EOS, 3).expect("valid").actions;
        (la == lb, ga == gb, ia == ib)
    };
    assert_eq!(check(false), (true, true, true));
    let (l, g, i) = check(true);
    assert!(!l && !g && !i, "with proprioception the state matters");
}

/// Fit two examples that differ only in their images (blank state, no proprioception) to
/// opposite chunks; the mean chunk value each gets afterwards (noise 0).
fn fit_by_images(cfg: &ModelConfig, a_img: Vec<f32>, b_img: Vec<f32>, steps: u64) -> (f32, f32) {
    let mut cfg = cfg.clone();
    cfg.expert.proprioception = false;
    let mut vla = Vla::new(cfg.clone(), 21).expect("valid");
    let base = common::example(&cfg, 40, 0);
    let make = |img: &Vec<f32>, sign: f32| {
        let mut e = base.clone();
        e.images = vec![img.clone(); cfg.backbone.n_cameras];
        for (a, m) in e.actions.iter_mut().zip(&e.action_mask) {
            *a = if *m > 0.0 { sign * 0.8 } else { 0.0 };
        }
        e
    };
    let ex = vec![make(&a_img, 1.0), make(&b_img, -1.0)];
    train(&mut vla, &ex, StageLoss::Stage3, steps, 3e-3);
    vla.set_noise_scale(0.0).expect("valid");
    let mut mean = |e: &joyra_model::batch::Example| -> f32 {
        let a = vla.infer(e, 6, common::EOS, 3).expect("valid").actions;
        let (s, n) = a
            .iter()
            .zip(&e.action_mask)
            .filter(|(_, m)| **m > 0.0)
            .fold((0.0, 0.0), |(s, n), (x, _)| (s + x, n + 1.0));
        s / n
    };
    (mean(&ex[0]), mean(&ex[1]))
}

/// A `3 × s × s` image of `bg` with the `p × p` patch at grid cell (`row`, `col`) set to `fg`.
fn spot(s: usize, p: usize, bg: f32, fg: f32, cell: Option<(usize, usize)>) -> Vec<f32> {
    let mut im = vec![bg; 3 * s * s];
    if let Some((r, c)) = cell {
        for ch in 0..3 {
            for y in r * p..(r + 1) * p {
                for x in c * p..(c + 1) * p {
                    im[ch * s * s + y * s + x] = fg;
                }
            }
        }
    }
    im
}

/// [`fit_by_images`] on the same bright patch at grid cell (0, 0) and at (1, 1).
fn fit_where(cfg: &ModelConfig, steps: u64) -> (f32, f32) {
    let (s, p) = (cfg.backbone.image_size, cfg.backbone.patch_size);
    fit_by_images(
        cfg,
        spot(s, p, -0.3, 0.9, Some((0, 0))),
        spot(s, p, -0.3, 0.9, Some((1, 1))),
        steps,
    )
}

/// What the cameras show reaches the chunk: two examples with the same tokens and a blank
/// state whose images differ in content (all bright against all dark) are fitted to opposite
/// chunks and told apart. A model whose image path were cut would give both the same chunk.
#[test]
fn the_chunk_can_be_learned_from_what_the_images_show() {
    let cfg = ModelConfig::tiny();
    let (s, p) = (cfg.backbone.image_size, cfg.backbone.patch_size);
    let (a, b) = fit_by_images(
        &cfg,
        spot(s, p, 0.8, 0.0, None),
        spot(s, p, -0.6, 0.0, None),
        150,
    );
    assert!(a > 0.4 && b < -0.4, "bright {a}, dark {b} (want ±0.8)");
}

/// KNOWN TO FAIL (2026-12-14), kept as the measure of the open learning problem of issue 7:
/// the same bright patch at grid cell (0, 0) in one example and (1, 1) in the other (the same
/// content, only *where* differs) is not told apart even after 2,500 steps, with learned or
/// sin-cos positions and with a 7× larger init; both examples get the same chunk to 1e-4. A
/// grasp needs exactly this (where the object is), and the early `small` policies
/// score the same with their cameras replaced by grey (`openloop --blind`). Run it with
/// `cargo test --release -p joyra-model --test behaviour -- --ignored where_the_images`.
#[test]
#[ignore = "known limitation: the model does not learn where things are in its images"]
fn the_chunk_can_be_learned_from_where_the_images_show_something() {
    let cfg = ModelConfig::tiny();
    let (a, b) = fit_where(&cfg, 2500);
    assert!(
        a > 0.4 && b < -0.4,
        "spot top-left {a}, bottom-right {b} (want ±0.8)"
    );
}

/// With spatial-softmax keypoints (`ModelConfig::keypoints`) the same bright patch at grid
/// cell (0, 0) in one example and (1, 1) in the other is told apart: the readout the test
/// above shows missing.
#[test]
fn keypoints_learn_where_the_images_show_something() {
    let mut cfg = ModelConfig::tiny();
    cfg.readouts.keypoints.count = 4;
    let (a, b) = fit_where(&cfg, 600);
    assert!(
        a > 0.4 && b < -0.4,
        "spot top-left {a}, bottom-right {b} (want ±0.8)"
    );
}

/// The keypose head adds `weight × its masked MSE` to the loss and touches nothing else: the
/// flow of a model with the head is the flow of the same model without it (the head's
/// parameters are registered last, so everything else starts the same), and training it
/// brings its own loss down. Without the head no keypose term is reported.
#[test]
fn the_keypose_head_adds_its_weighted_loss_and_leaves_the_flow_alone() {
    let mut plain = ModelConfig::tiny();
    plain.readouts.keypoints.count = 2;
    the_keypose_head_leaves_the_flow_alone(plain.clone(), KeyposeSource::Keypoints);
    // On the expert's state row, with two draws per example and no keypoints at all.
    plain.readouts.keypoints.count = 0;
    plain.flow.samples = 2;
    the_keypose_head_leaves_the_flow_alone(plain, KeyposeSource::Expert);
}

#[test]
fn inference_reads_the_keypose_head_without_changing_the_actions() {
    for (source, keypoints) in [(KeyposeSource::Keypoints, 2), (KeyposeSource::Expert, 0)] {
        let mut plain = ModelConfig::tiny();
        plain.readouts.keypoints.count = keypoints;
        let mut with = plain.clone();
        with.readouts.keypose.weight = 0.5;
        with.readouts.keypose.source = source;
        let mut a = Vla::new(plain.clone(), 41).expect("valid");
        let mut b = Vla::new(with, 41).expect("valid");
        let e = common::example(&plain, 9, 1);
        let ia = a.infer(&e, 6, common::EOS, 3).expect("valid");
        let ib = b.infer(&e, 6, common::EOS, 3).expect("valid");
        assert_eq!(ia.keypose, None, "{source:?}");
        assert_eq!(
            ia.actions, ib.actions,
            "{source:?}: the head changed the actions"
        );
        let k = ib.keypose.expect("the head's reading");
        assert_eq!(k.len(), 6);
        assert!(k.iter().all(|x| x.is_finite()), "{k:?}");
        // The reading is the observation's: another state moves it.
        let mut moved = e.clone();
        moved.state.iter_mut().for_each(|x| *x += 0.5);
        let km = b.infer(&moved, 6, common::EOS, 3).expect("valid").keypose;
        assert_ne!(km.as_deref(), Some(k.as_slice()), "{source:?}");
    }
}

fn the_keypose_head_leaves_the_flow_alone(plain: ModelConfig, source: KeyposeSource) {
    let mut with = plain.clone();
    with.readouts.keypose.weight = 0.5;
    with.readouts.keypose.source = source;
    let mut a = Vla::new(plain.clone(), 31).expect("valid");
    let mut b = Vla::new(with.clone(), 31).expect("valid");
    assert!(b.param_count() > a.param_count());
    let ex: Vec<_> = (0..4).map(|i| common::example(&plain, 70 + i, 1)).collect();
    let ra = a.loss(&ex, &StageLoss::Stage3, 3).expect("valid");
    let rb = b.loss(&ex, &StageLoss::Stage3, 3).expect("valid");
    assert_eq!(ra.keypose, None);
    assert_eq!(ra.flow, rb.flow);
    let k = rb.keypose.expect("the head's term");
    assert!(k > 0.0);
    assert!(
        (rb.total - (rb.flow.expect("flow") + 0.5 * k)).abs() < 1e-5,
        "{rb:?}"
    );
    // Examples without a label count nothing: no term.
    let unlabelled: Vec<_> = ex
        .iter()
        .cloned()
        .map(|mut e| {
            e.keypose.clear();
            e.keypose_mask.clear();
            e
        })
        .collect();
    assert_eq!(
        b.loss(&unlabelled, &StageLoss::Stage3, 3)
            .expect("valid")
            .keypose,
        None
    );
    // A few steps of AdamW on one batch bring the keypose loss down.
    let mut opt = AdamW::new(
        AdamWConfig {
            schedule: LrSchedule::constant(3e-3),
            weight_decay: 0.0,
            ..AdamWConfig::default()
        },
        b.params().decay_mask(),
    );
    let mut g = vec![0.0; b.param_count()];
    for s in 0..40 {
        b.loss_and_grad(&ex, &StageLoss::Stage3, 100 + s, &mut g)
            .expect("valid");
        opt.step(b.params_mut().flat_mut(), &g).expect("finite");
    }
    let after = b
        .loss(&ex, &StageLoss::Stage3, 3)
        .expect("valid")
        .keypose
        .expect("term");
    assert!(after < 0.5 * k, "{source:?}: keypose loss {k} -> {after}");
}

#[test]
fn keypose_configs_and_labels_are_checked() {
    let mut cfg = ModelConfig::tiny();
    cfg.readouts.keypose.weight = 0.5;
    assert!(matches!(
        Vla::new(cfg.clone(), 1),
        Err(ModelError::InvalidConfig {
            key: "readouts.keypose.weight",
            ..
        })
    ));
    // On the expert's state row it needs no keypoints.
    let mut on_expert = cfg.clone();
    on_expert.readouts.keypose.source = KeyposeSource::Expert;
    assert!(Vla::new(on_expert, 1).is_ok());
    cfg.readouts.keypoints.count = 2;
    cfg.readouts.keypose.weight = f32::NAN;
    assert!(matches!(
        Vla::new(cfg.clone(), 1),
        Err(ModelError::InvalidConfig {
            key: "readouts.keypose.weight",
            ..
        })
    ));
    cfg.readouts.keypose.weight = 0.5;
    let mut vla = Vla::new(cfg.clone(), 1).expect("valid");
    let mut e = common::example(&cfg, 5, 0);
    e.keypose.pop();
    assert!(matches!(
        vla.loss(&[e], &StageLoss::Stage3, 0),
        Err(ModelError::BadExample {
            field: "keypose",
            ..
        })
    ));
    let mut e = common::example(&cfg, 5, 0);
    e.keypose_mask[0] = -1.0;
    assert!(matches!(
        vla.loss(&[e], &StageLoss::Stage3, 0),
        Err(ModelError::BadExample {
            field: "keypose_mask",
            ..
        })
    ));
}

/// Frames whose cameras show a scene driven by two latent numbers (each pixel a fixed random
/// mix of them, plus a little noise) and whose keypose label is a fixed linear function of the
/// same two numbers: what a linear read-out of the pixels can recover exactly.
fn latent_scene_frames(cfg: &ModelConfig, n: usize, seed: u64) -> Vec<Example> {
    let mut r = ChaCha8Rng::seed_from_u64(7);
    let per = 3 * cfg.backbone.image_size * cfg.backbone.image_size;
    let patterns: Vec<Vec<f32>> = (0..2 * cfg.backbone.n_cameras)
        .map(|_| (0..per).map(|_| r.gen_range(-0.4..0.4)).collect())
        .collect();
    let mix = [
        [0.8f32, -0.3],
        [0.2, 0.9],
        [-0.5, 0.4],
        [0.1, 0.1],
        [1.0, 0.0],
        [0.0, -1.0],
    ];
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|i| {
            let z: [f32; 2] = [r.gen_range(-1.0..1.0), r.gen_range(-1.0..1.0)];
            let mut e = common::example(cfg, seed * 1000 + i as u64, 0);
            for (c, im) in e.images.iter_mut().enumerate() {
                for (k, px) in im.iter_mut().enumerate() {
                    *px = z[0] * patterns[2 * c][k]
                        + z[1] * patterns[2 * c + 1][k]
                        + r.gen_range(-0.01..0.01);
                }
            }
            e.keypose = mix.iter().map(|m| m[0] * z[0] + m[1] * z[1]).collect();
            e.keypose_mask = vec![1.0; 6];
            e
        })
        .collect()
}

/// The fixed pixel read-out (`ModelConfig::pixel_ridge`): fitted in closed form on frames
/// whose label is linear in the pixels, it predicts frames it has not seen (far better than
/// their mean), the model then carries the fit (`needs_pixel_ridge_fit` turns false), and
/// AdamW steps with weight decay on leave the fit bit for bit where it was while the rest of
/// the model trains.
#[test]
fn the_pixel_ridge_is_fitted_once_and_training_leaves_it_alone() {
    let mut cfg = ModelConfig::tiny();
    cfg.readouts.pixel_ridge.frames = 120;
    let mut vla = Vla::new(cfg.clone(), 5).expect("valid");
    assert!(vla.needs_pixel_ridge_fit());
    let frames = latent_scene_frames(&cfg, 120, 1);
    let refs: Vec<&Example> = frames.iter().collect();
    let fit = vla
        .fit_pixel_ridge(&refs, None, &mut |_| {})
        .expect("a fit")
        .expect("the config has the read-out");
    assert!(!vla.needs_pixel_ridge_fit());
    assert_eq!(fit.frames, 120);
    assert!(
        fit.val_rms < 0.1 * fit.blind_rms,
        "validation RMS {} vs the mean label's {}",
        fit.val_rms,
        fit.blind_rms
    );
    // Unseen frames.
    let (mut err, mut spread) = (0.0f32, 0.0f32);
    for e in latent_scene_frames(&cfg, 20, 2) {
        let p = vla.pixel_ridge_prediction(&e).expect("the read-out");
        for (a, b) in p.iter().zip(&e.keypose) {
            err += (a - b).powi(2);
            spread += b.powi(2);
        }
    }
    assert!(
        err < 0.01 * spread,
        "held-out error {err} vs label power {spread}"
    );
    // Training moves the model, not the fit.
    let fixed = |v: &Vla| {
        let w = v
            .params()
            .get_named("expert.pixel_ridge.w")
            .expect("w")
            .to_vec();
        let b = v
            .params()
            .get_named("expert.pixel_ridge.b")
            .expect("b")
            .to_vec();
        (w, b)
    };
    let before = fixed(&vla);
    let proj_before = vla
        .params()
        .get_named("expert.pixel_ridge.proj.w")
        .expect("proj")
        .to_vec();
    let opt_cfg = AdamWConfig {
        schedule: LrSchedule {
            peak_lr: 1e-3,
            min_lr: 1e-4,
            warmup_steps: 0,
            total_steps: 3,
        },
        weight_decay: 0.1,
        ..AdamWConfig::default()
    };
    let mut opt = AdamW::new(opt_cfg, vla.params().decay_mask());
    let mut g = vec![0.0; vla.param_count()];
    for s in 0..3 {
        vla.loss_and_grad(&frames[..4], &StageLoss::Stage3, s, &mut g)
            .expect("valid");
        opt.step(vla.params_mut().flat_mut(), &g).expect("layout");
    }
    assert_eq!(fixed(&vla), before, "training moved the fitted map");
    assert_ne!(
        vla.params()
            .get_named("expert.pixel_ridge.proj.w")
            .expect("proj"),
        proj_before.as_slice(),
        "the projection of the prediction did not train"
    );
}

/// Frames of two different-looking scenes whose labels follow opposite maps of the same
/// latents (what one linear map cannot fit): the second has a bright backdrop and the
/// negated label.
fn two_scene_frames(cfg: &ModelConfig, n: usize, seed: u64) -> Vec<Example> {
    let mut frames = latent_scene_frames(cfg, n, seed);
    frames.extend(
        latent_scene_frames(cfg, n, seed + 1)
            .into_iter()
            .map(|mut e| {
                e.images.iter_mut().flatten().for_each(|v| *v += 0.5);
                e.keypose.iter_mut().for_each(|v| *v = -*v);
                e
            }),
    );
    frames
}

/// Relative squared error of a fitted read-out on `held_out`, and the fit.
fn ridge_error(
    cfg: &ModelConfig,
    train: &[Example],
    tasks: Option<&[usize]>,
    held_out: &[Example],
) -> (f32, joyra_model::readouts::pixel_ridge::RidgeFit) {
    let refs: Vec<&Example> = train.iter().collect();
    let mut vla = Vla::new(cfg.clone(), 5).expect("valid");
    let fit = vla
        .fit_pixel_ridge(&refs, tasks, &mut |_| {})
        .expect("fit")
        .expect("read-out");
    let (mut err, mut power) = (0.0f32, 0.0f32);
    for e in held_out {
        let p = vla.pixel_ridge_prediction(e).expect("read-out");
        for (a, b) in p.iter().zip(&e.keypose) {
            err += (a - b).powi(2);
            power += b.powi(2);
        }
    }
    (err / power, fit)
}

/// With clusters (`ModelConfig::pixel_ridge_clusters`) two scenes that one linear map cannot
/// serve are grouped apart by k-means, one ridge each, and read back by the nearest centre;
/// routed by task (`pixel_ridge_route = "task"`, the fit told each frame's scene), one ridge
/// per task and a router that finds the task from the pixels do the same. Held-out frames of
/// both scenes are predicted either way, where the single pooled map is far off.
#[test]
fn the_grouped_pixel_ridge_reads_each_scene_with_its_own_map() {
    let mut cfg = ModelConfig::tiny();
    cfg.readouts.pixel_ridge.frames = 240;
    let train = two_scene_frames(&cfg, 120, 1);
    let held_out = two_scene_frames(&cfg, 10, 5);
    let (pooled, _) = ridge_error(&cfg, &train, None, &held_out);
    cfg.readouts.pixel_ridge.clusters = 2;
    let (clustered, fit) = ridge_error(&cfg, &train, None, &held_out);
    assert_eq!(
        fit.cluster_sizes,
        vec![120, 120],
        "the scenes were grouped apart"
    );
    assert!(clustered < 0.02, "clustered relative error {clustered}");
    assert!(
        pooled > 10.0 * clustered,
        "pooled {pooled} vs clustered {clustered}"
    );
    cfg.readouts.pixel_ridge.route = RidgeRoute::Task;
    let tasks: Vec<usize> = (0..240).map(|i| i / 120).collect();
    let (routed, fit) = ridge_error(&cfg, &train, Some(&tasks), &held_out);
    assert_eq!(fit.route_accuracy, Some(1.0), "the router finds the scene");
    assert!(fit.centroids.is_empty() && fit.router.is_some());
    assert!(routed < 0.02, "routed relative error {routed}");
    // More tasks than groups is refused, naming the setting.
    let three: Vec<usize> = (0..240).map(|i| i % 3).collect();
    let refs: Vec<&Example> = train.iter().collect();
    let mut vla = Vla::new(cfg.clone(), 5).expect("valid");
    match vla.fit_pixel_ridge(&refs, Some(&three), &mut |_| {}) {
        Err(ModelError::BadHyperparameter { name, .. }) => assert_eq!(name, "pixel_ridge_clusters"),
        other => panic!("three tasks in two groups: {other:?}"),
    }
}

/// The keyframes' read-out (`ModelConfig::keyframe_ridge`): a second fitted map, from the same
/// pixels to `KEYFRAME_DIM` values, fitted from `Example::keyframes` alone (the next-keypose
/// read-out keeps its own fit), recovers unseen frames, and is refused without the pixel
/// read-out whose projection carries its answer to the expert.
#[test]
fn the_keyframe_ridge_reads_every_keyframe_from_the_first_frame() {
    use joyra_model::batch::KEYFRAME_DIM;
    let mut cfg = ModelConfig::tiny();
    cfg.readouts.pixel_ridge.frames = 120;
    cfg.readouts.pixel_ridge.keyframes = 120;
    let mut vla = Vla::new(cfg.clone(), 5).expect("valid");
    assert!(vla.needs_keyframe_fit() && vla.needs_pixel_ridge_fit());
    // Keyframes linear in the scene's two latents, read back from its keypose label.
    let with_keyframes = |frames: Vec<Example>| -> Vec<Example> {
        frames
            .into_iter()
            .map(|mut e| {
                let (a, b) = (e.keypose[0], e.keypose[1]);
                e.keyframes = (0..KEYFRAME_DIM)
                    .map(|i| (i as f32 * 0.1).sin() * a + (i as f32 * 0.07).cos() * b)
                    .collect();
                e
            })
            .collect()
    };
    let frames = with_keyframes(latent_scene_frames(&cfg, 120, 1));
    let refs: Vec<&Example> = frames.iter().collect();
    let fit = vla
        .fit_keyframe_ridge(&refs, None, &mut |_| {})
        .expect("a fit")
        .expect("the config has the read-out");
    assert!(!vla.needs_keyframe_fit());
    assert!(vla.needs_pixel_ridge_fit(), "the keyframes' fit is its own");
    assert!(fit.val_rms < 0.1 * fit.blind_rms, "{fit:?}");
    let (mut err, mut spread) = (0.0f32, 0.0f32);
    for e in with_keyframes(latent_scene_frames(&cfg, 20, 2)) {
        let p = match vla.keyframe_prediction(&e.images) {
            Ok(Some(joyra_model::readouts::labels::KeyframeReadout::Keyframes(k))) => k,
            other => panic!("a read-out of keyframes: {other:?}"),
        };
        assert_eq!(p.as_tensor().len(), KEYFRAME_DIM);
        for (a, b) in p.as_tensor().iter().zip(&e.keyframes) {
            err += (a - b).powi(2);
            spread += b.powi(2);
        }
    }
    assert!(
        err < 0.01 * spread,
        "held-out error {err} vs label power {spread}"
    );
    // Frames without keyframes are not a fit.
    let plain = latent_scene_frames(&cfg, 40, 3);
    let refs: Vec<&Example> = plain.iter().collect();
    assert!(Vla::new(cfg.clone(), 5)
        .expect("valid")
        .fit_keyframe_ridge(&refs, None, &mut |_| {})
        .is_err());
    let mut bad = ModelConfig::tiny();
    bad.readouts.pixel_ridge.keyframes = 120;
    let err = Vla::new(bad, 5).expect_err("no pixel read-out");
    assert!(
        err.to_string().contains("readouts.pixel_ridge.keyframes"),
        "{err}"
    );
}
