//! Hand-built synthetic examples for the model tests (no tokenizer, no data files).

#![allow(dead_code)]

use joyra_model::action_space::{Embodiment, ACTION_DIM};
use joyra_model::batch::Example;
use joyra_model::config::ModelConfig;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// BOS id used by the synthetic examples.
pub const BOS: u32 = 1;
/// EOS id used by the synthetic examples.
pub const EOS: u32 = 2;

/// One synthetic example: random images, prefix, subtask + FAST-like targets, smooth actions
/// masked by the G1-gripper embodiment with the last `padded_steps` steps padded.
pub fn example(cfg: &ModelConfig, seed: u64, padded_steps: usize) -> Example {
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    let n = 3 * cfg.backbone.image_size * cfg.backbone.image_size;
    let images = (0..cfg.backbone.n_cameras)
        .map(|_| (0..n).map(|_| r.gen_range(-1.0..1.0)).collect())
        .collect();
    let np = r.gen_range(2..=cfg.backbone.max_prefix_tokens.min(5));
    let v = cfg.backbone.vocab_size as u32;
    let prefix_tokens = (0..np).map(|_| r.gen_range(3..v)).collect();
    let ns = r.gen_range(1..=3);
    let mut target_tokens = vec![BOS];
    target_tokens.extend((0..ns).map(|_| r.gen_range(3..v)));
    target_tokens.push(EOS);
    let visible = target_tokens.len();
    let nf = (cfg.backbone.max_target_tokens - visible).min(3);
    target_tokens.extend((0..nf).map(|_| r.gen_range(3..v)));
    let mut target_mask = vec![1.0; target_tokens.len()];
    target_mask[0] = 0.0;
    let state = (0..cfg.state_len())
        .map(|_| r.gen_range(-1.0..1.0))
        .collect();
    let emb = Embodiment::G1Gripper.mask();
    let h = cfg.flow.horizon;
    let phase: f32 = r.gen_range(0.0..std::f32::consts::TAU);
    let mut actions = vec![0.0; h * ACTION_DIM];
    let mut action_mask = vec![0.0; h * ACTION_DIM];
    for t in 0..h {
        for (d, &realised) in emb.iter().enumerate() {
            let i = t * ACTION_DIM + d;
            if realised {
                actions[i] = 0.8 * (phase + 0.3 * t as f32 + d as f32).sin();
                if t + padded_steps < h {
                    action_mask[i] = 1.0;
                }
            }
        }
    }
    // A keypose label for models with the keypose head (ignored by the others); one
    // coordinate masked out.
    let keypose = (0..6).map(|_| r.gen_range(-1.5..1.5)).collect();
    let keypose_mask = vec![1.0, 1.0, 0.0, 1.0, 1.0, 1.0];
    Example {
        images,
        prefix_tokens,
        target_tokens,
        target_mask,
        expert_visible_targets: visible,
        state,
        actions,
        action_mask,
        keypose,
        keypose_mask,
        keyframes: Vec::new(),
        action_prior: Vec::new(),
        keypose_rotation: Vec::new(),
    }
}

/// `n` examples with seeds `base..base+n`; every third one has no actions (VQA-like).
pub fn batch(cfg: &ModelConfig, base: u64, n: usize) -> Vec<Example> {
    (0..n)
        .map(|i| {
            let mut e = example(cfg, base + i as u64, i % 2);
            if i % 3 == 2 {
                e.actions.clear();
                e.action_mask.clear();
            }
            e
        })
        .collect()
}

/// `steps` AdamW steps of `stage` on `ex` at peak rate `lr` (10 warm-up steps, cosine to a
/// tenth); the losses, step by step.
pub fn train(
    vla: &mut joyra_model::vla::Vla,
    ex: &[Example],
    stage: joyra_model::loss::StageLoss,
    steps: u64,
    lr: f32,
) -> Vec<f32> {
    let cfg = joyra_model::optim::AdamWConfig {
        schedule: joyra_model::optim::LrSchedule {
            peak_lr: lr,
            min_lr: lr * 0.1,
            warmup_steps: 10,
            total_steps: steps,
        },
        weight_decay: 0.0,
        ..joyra_model::optim::AdamWConfig::default()
    };
    let mut opt = joyra_model::optim::AdamW::new(cfg, vla.params().decay_mask());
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
