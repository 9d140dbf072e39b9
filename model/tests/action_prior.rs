//! The keypose prior (`joyra_model::readouts::action_prior`) in the model: the flow learns the chunk
//! less the prior, inference adds it back, and a config with the prior refuses a training
//! example that lacks it.

mod common;

use joyra_model::action_space::ACTION_DIM;
use joyra_model::batch::Example;
use joyra_model::config::ModelConfig;
use joyra_model::error::ModelError;
use joyra_model::loss::StageLoss;
use joyra_model::vla::Vla;

/// A prior on every element (the model does not care where it came from).
fn prior(cfg: &ModelConfig, scale: f32) -> Vec<f32> {
    (0..cfg.chunk_len())
        .map(|i| scale * ((i % ACTION_DIM) as f32 - 7.0) / 7.0)
        .collect()
}

#[test]
fn the_flow_learns_the_chunk_less_the_prior() {
    let cfg = ModelConfig::tiny();
    let mut vla = Vla::new(cfg.clone(), 7).expect("tiny config is valid");
    let with: Vec<Example> = common::batch(&cfg, 0, 4)
        .into_iter()
        .map(|mut e| {
            if !e.actions.is_empty() {
                e.action_prior = prior(&cfg, 0.6);
            }
            e
        })
        .collect();
    // The same examples with the prior already taken off their actions.
    let shifted: Vec<Example> = with
        .iter()
        .map(|e| {
            let mut e = e.clone();
            for (a, p) in e.actions.iter_mut().zip(&e.action_prior) {
                *a -= p;
            }
            e.action_prior.clear();
            e
        })
        .collect();
    let plain = common::batch(&cfg, 0, 4);
    let mut g1 = vec![0.0; vla.param_count()];
    let mut g2 = vec![0.0; vla.param_count()];
    let a = vla
        .loss_and_grad(&with, &StageLoss::Stage3, 5, &mut g1)
        .unwrap();
    let b = vla
        .loss_and_grad(&shifted, &StageLoss::Stage3, 5, &mut g2)
        .unwrap();
    let c = vla.loss(&plain, &StageLoss::Stage3, 5).unwrap();
    assert_eq!(a.flow, b.flow, "the prior is the same as shifting the data");
    assert_eq!(g1, g2);
    assert_ne!(a.flow, c.flow, "and it changes the loss");
}

#[test]
fn inference_adds_the_prior_back_on_realised_elements() {
    let cfg = ModelConfig::tiny();
    let mut vla = Vla::new(cfg.clone(), 7).expect("tiny config is valid");
    let mut ex = common::example(&cfg, 3, 0);
    // Inference reads the chunk's mask (the embodiment's), never the actions.
    let mask = ex.action_mask.clone();
    let base = vla.infer(&ex, 2, common::EOS, 9).unwrap().actions;
    let p = prior(&cfg, 0.4);
    ex.action_prior = p.clone();
    let moved = vla.infer(&ex, 2, common::EOS, 9).unwrap().actions;
    for i in 0..cfg.chunk_len() {
        let want = if mask[i] > 0.0 { base[i] + p[i] } else { 0.0 };
        assert_eq!(moved[i], want, "element {i}");
    }
}

#[test]
fn a_config_with_the_prior_refuses_an_example_without_it() {
    let mut cfg = ModelConfig::tiny();
    cfg.readouts.pixel_ridge.frames = 64;
    cfg.readouts.action_prior.m_per_step = Some(0.0125);
    cfg.validate().expect("valid with pixel_ridge");
    let mut vla = Vla::new(cfg.clone(), 7).expect("valid config");
    let ex = common::batch(&cfg, 0, 2);
    match vla.loss(&ex, &StageLoss::Stage3, 1) {
        Err(ModelError::BadExample { field, .. }) => assert_eq!(field, "action_prior"),
        other => panic!("expected a bad example naming action_prior, got {other:?}"),
    }
    // A wrong length is refused too, naming the lengths.
    let mut short = ex.clone();
    short[0].action_prior = vec![0.0; 3];
    let e = vla.loss(&short, &StageLoss::Stage3, 1).unwrap_err();
    assert!(e.to_string().contains("3 values"), "{e}");
    // Without the prior in the config, a model must refuse a zero step.
    cfg.readouts.action_prior.m_per_step = Some(0.0);
    assert!(cfg.validate().is_err());
}

#[test]
fn with_the_flow_off_the_chunk_is_the_prior_alone() {
    let cfg = ModelConfig::tiny();
    let mut vla = Vla::new(cfg.clone(), 7).expect("tiny config is valid");
    let mut ex = common::example(&cfg, 3, 0);
    let mask = ex.action_mask.clone();
    let p = prior(&cfg, 0.4);
    ex.action_prior = p.clone();
    vla.set_flow_off(true);
    let off = vla.infer(&ex, 2, common::EOS, 9).unwrap().actions;
    for i in 0..cfg.chunk_len() {
        let want = if mask[i] > 0.0 { p[i] } else { 0.0 };
        assert_eq!(off[i], want, "element {i}");
    }
    vla.set_flow_off(false);
    let on = vla.infer(&ex, 2, common::EOS, 9).unwrap().actions;
    assert_ne!(on, off, "the flow's own chunk is not zero");
}
