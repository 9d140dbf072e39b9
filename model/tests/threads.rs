//! Bit-determinism across thread counts: the backend cuts large products into fixed pieces
//! that run under `rayon::join`, so a one-thread and a two-thread pool must give the same bits
//! — for raw products at shapes that are cut (by rows and by columns), for a `small` train
//! step's loss and gradient, and for a `small` inference.

mod common;

use joyra_model::backend::{Backend, CpuBackend, View, ViewMut, SPLIT_MIN_MACS_ROW};
use joyra_model::config::ModelConfig;
use joyra_model::loss::StageLoss;
use joyra_model::vla::Vla;

fn pool(n: usize) -> rayon::ThreadPool {
    rayon::ThreadPoolBuilder::new()
        .num_threads(n)
        .build()
        .expect("a rayon pool of 1 or 2 threads builds")
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

#[test]
fn gemm_pieces_give_the_same_bits_on_one_and_two_threads() {
    let be = CpuBackend::default();
    // Row cuts, column cuts (few rows, and the single-row GEMV), transposed operands.
    for &(m, k, n, ta, tb) in &[
        (185, 192, 192, false, false),
        (131, 256, 131, false, true),
        (25, 192, 768, false, false),
        (1, 256, 2048, false, true),
        (1, 256, 1024, false, false),
        (100, 300, 77, true, false),
        (131, 256, 1024, true, true),
    ] {
        assert!(m * n * k >= SPLIT_MIN_MACS_ROW, "shape {m}×{k}×{n} is big");
        let a: Vec<f32> = (0..m * k)
            .map(|i| ((i * 7919 % 1009) as f32 - 504.0) / 317.0)
            .collect();
        let b: Vec<f32> = (0..k * n)
            .map(|i| ((i * 104729 % 997) as f32 - 498.0) / 211.0)
            .collect();
        let run = |threads: usize| {
            let mut c = vec![0.5f32; m * n];
            pool(threads).install(|| {
                let av = if ta {
                    View::new(&a, k, m).t()
                } else {
                    View::new(&a, m, k)
                };
                let bv = if tb {
                    View::new(&b, n, k).t()
                } else {
                    View::new(&b, k, n)
                };
                be.gemm(ViewMut::new(&mut c, m, n), av, bv, 0.75, true);
            });
            c
        };
        let (one, two) = (run(1), run(2));
        assert_eq!(bits(&one), bits(&two), "shape {m}×{k}×{n} ta={ta} tb={tb}");
        // And the pieces are right: against a naive f64 product.
        for i in [0, m / 2, m - 1] {
            for j in [0, n / 2, n - 1] {
                let mut s = 0.0f64;
                for p in 0..k {
                    let x = if ta { a[p * m + i] } else { a[i * k + p] };
                    let y = if tb { b[j * k + p] } else { b[p * n + j] };
                    s += x as f64 * y as f64;
                }
                let want = 0.5 + 0.75 * s;
                let got = one[i * n + j] as f64;
                assert!(
                    (got - want).abs() < 1e-3 * (1.0 + want.abs()),
                    "({i},{j}): {got} vs {want}"
                );
            }
        }
    }
}

#[test]
fn small_train_step_and_inference_give_the_same_bits_on_one_and_two_threads() {
    let cfg = ModelConfig::small();
    let ex: Vec<_> = (0..2).map(|i| common::example(&cfg, 40 + i, 1)).collect();
    let stage = StageLoss::Stage2 { alpha: 1.0 };
    let run = |threads: usize| {
        pool(threads).install(|| {
            let mut vla = Vla::new(cfg.clone(), 3).expect("small is valid");
            let mut g = vec![0.0; vla.param_count()];
            let rep = vla
                .loss_and_grad(&ex, &stage, 9, &mut g)
                .expect("valid examples");
            let inf = vla.infer(&ex[0], 4, common::EOS, 5).expect("valid example");
            (rep.total.to_bits(), bits(&g), inf)
        })
    };
    let (one, two) = (run(1), run(2));
    assert_eq!(one.0, two.0, "loss bits differ between 1 and 2 threads");
    assert!(
        one.1 == two.1,
        "gradient bits differ between 1 and 2 threads"
    );
    assert_eq!(one.2.subtask_tokens, two.2.subtask_tokens);
    assert_eq!(
        bits(&one.2.actions),
        bits(&two.2.actions),
        "inferred actions differ"
    );
    assert!(
        one.1.iter().any(|&x| x != 0),
        "the gradient is not all zero"
    );
}
