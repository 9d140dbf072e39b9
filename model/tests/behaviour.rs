//! Behaviour of the whole policy: masking, over-fitting, determinism, the KV cache, errors,
//! buffer reuse and the gradient-ready hook. Examples are hand-built (tests/common).

mod common;

use common::train;

use joyra_model::action_space::{Embodiment, ACTION_DIM};
use joyra_model::config::ModelConfig;
use joyra_model::error::ModelError;
use joyra_model::loss::StageLoss;
use joyra_model::optim::{AdamW, AdamWConfig, LrSchedule};
use joyra_model::vla::Vla;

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
