//! The read-outs beside the paper's blocks (`joyra_model::readouts`) and what the images teach:
//! a chunk learned from what and where the images show something, spatial keypoints, the
//! keypose head, the fitted pixel read-outs and the keyframes' read-out.

mod common;

use common::train;

use joyra_model::batch::Example;
use joyra_model::config::{KeyposeSource, ModelConfig, RidgeRoute};
use joyra_model::error::ModelError;
use joyra_model::loss::StageLoss;
use joyra_model::optim::{AdamW, AdamWConfig, LrSchedule};
use joyra_model::vla::Vla;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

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
