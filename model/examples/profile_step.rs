//! One `small` train step (stage 2, batch 8) or one inference, repeated, for profilers
//! (`valgrind --tool=callgrind`, `perf stat -e instructions`): the same inputs as the
//! `train_step` bench, one rayon thread unless `RAYON_NUM_THREADS` says otherwise.
//!
//! Run: `cargo run --release -p joyra-model --example profile_step -- train 2` (or `infer 5`).

#[path = "../tests/common/mod.rs"]
mod common;

use joyra_model::config::ModelConfig;
use joyra_model::loss::StageLoss;
use joyra_model::vla::Vla;

fn main() {
    let mut args = std::env::args().skip(1);
    let what = args.next().unwrap_or_else(|| "train".into());
    let reps: u64 = args.next().and_then(|s| s.parse().ok()).unwrap_or(1);
    let cfg = ModelConfig::small();
    let mut vla = Vla::new(cfg.clone(), 1).expect("small is valid");
    let ex: Vec<_> = (0..8)
        .map(|i| common::example(&cfg, 10 + i as u64, 1))
        .collect();
    match what.as_str() {
        "infer" => {
            let mut e = ex[0].clone();
            e.target_tokens.truncate(1);
            e.target_mask.truncate(1);
            e.expert_visible_targets = 1;
            for s in 0..reps {
                let inf = vla.infer(&e, 8, common::EOS, s).expect("valid");
                std::hint::black_box(inf);
            }
        }
        _ => {
            let mut g = vec![0.0; vla.param_count()];
            let stage = StageLoss::Stage2 { alpha: 1.0 };
            for s in 0..reps {
                let r = vla.loss_and_grad(&ex, &stage, s, &mut g).expect("valid");
                std::hint::black_box(r);
            }
        }
    }
}
