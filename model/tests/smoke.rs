//! Smoke test of the public API: a tiny model runs a train step and an inference.

mod common;

use joyra_model::config::ModelConfig;
use joyra_model::loss::StageLoss;
use joyra_model::vla::Vla;

#[test]
fn tiny_train_step_and_inference_run() {
    let cfg = ModelConfig::tiny();
    let mut vla = Vla::new(cfg.clone(), 7).expect("tiny config is valid");
    let ex = common::batch(&cfg, 0, 8);
    let mut grads = vec![0.0; vla.param_count()];
    for stage in [
        StageLoss::Stage1,
        StageLoss::Stage2 { alpha: 0.5 },
        StageLoss::Stage3,
    ] {
        let r = vla
            .loss_and_grad(&ex, &stage, 3, &mut grads)
            .expect("valid batch");
        assert!(r.total.is_finite() && r.total > 0.0, "{stage:?}: {r:?}");
        assert!(grads.iter().any(|&g| g != 0.0));
    }
    let inf = vla.infer(&ex[0], 4, common::EOS, 1).expect("valid example");
    assert_eq!(inf.actions.len(), cfg.chunk_len());
    assert!(inf.subtask_tokens.len() <= 4);
}
