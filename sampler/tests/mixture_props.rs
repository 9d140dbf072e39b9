//! Property tests of the MixtureSampler: the one-sample bound, rank slicing, W-independence,
//! resume, epoch coverage, validation errors.

use joyra_sampler::mixture::{Permutation, StepCounts};
use joyra_sampler::{
    ExhaustPolicy, MixtureSampler, SamplerError, SourceSpec, StageMixture, Weight,
};
use proptest::prelude::*;
use std::collections::BTreeMap;

fn sources(lens: &[u64]) -> Vec<SourceSpec> {
    lens.iter()
        .enumerate()
        .map(|(i, &len)| SourceSpec {
            name: format!("s{i}"),
            len,
            policy: ExhaustPolicy::Repeat,
            fingerprint: format!("fp{i}"),
        })
        .collect()
}

fn weight_strategy(steps: u64) -> impl Strategy<Value = Weight> {
    prop_oneof![
        (0.0f64..5.0).prop_map(Weight::Constant),
        proptest::collection::vec((0..steps, 0.0f64..5.0), 1..4).prop_map(|mut k| {
            k.sort_by_key(|x| x.0);
            k.dedup_by_key(|x| x.0);
            Weight::Schedule(k)
        }),
    ]
}

fn mixture_strategy() -> impl Strategy<Value = (Vec<u64>, StageMixture)> {
    (
        2usize..6,
        1u64..120,
        prop_oneof![Just(1usize), Just(2), Just(4), Just(8)],
        1usize..9,
    )
        .prop_flat_map(|(n, steps, m, per)| {
            let b = m * per;
            (
                proptest::collection::vec(1u64..50, n),
                proptest::collection::vec(weight_strategy(steps), n),
                Just((steps, b, m)),
            )
                .prop_map(|(lens, ws, (steps, b, m))| {
                    let mut weights = BTreeMap::new();
                    for (i, w) in ws.into_iter().enumerate() {
                        weights.insert(format!("s{i}"), w);
                    }
                    // Keep the mixture valid: source 0 always has some weight.
                    weights.insert("s0".into(), Weight::Constant(0.5));
                    (
                        lens,
                        StageMixture {
                            name: "stage".into(),
                            steps,
                            batch_size: b,
                            micro_batches: m,
                            weights,
                        },
                    )
                })
        })
}

/// The target computed independently: Σ_{k≤t} B·w_i(k)/Σ_j w_j(k).
fn independent_targets(m: &StageMixture, n: usize) -> Vec<Vec<f64>> {
    let mut acc = vec![0.0; n];
    let mut out = vec![];
    for t in 0..m.steps {
        let w: Vec<f64> = (0..n)
            .map(|i| {
                m.weights
                    .get(&format!("s{i}"))
                    .map(|w| w.at(t))
                    .unwrap_or(0.0)
            })
            .collect();
        let total: f64 = w.iter().sum();
        for i in 0..n {
            acc[i] += m.batch_size as f64 * w[i] / total;
        }
        out.push(acc.clone());
    }
    out
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    #[test]
    fn one_sample_bound_every_step((lens, m) in mixture_strategy(), seed in any::<u64>()) {
        let n = lens.len();
        let targets = independent_targets(&m, n);
        let s = MixtureSampler::new(seed, sources(&lens), vec![m.clone()]).expect("valid mixture");
        let mut cum = vec![0u64; n];
        let mut cursor = s.cursor(0, 0).expect("cursor");
        for t in 0..m.steps {
            let batch = cursor.next_batch().expect("in range").expect("batch");
            prop_assert_eq!(batch.len(), m.batch_size);
            for r in &batch {
                cum[r.source as usize] += 1;
                prop_assert!(r.index < lens[r.source as usize]);
            }
            for i in 0..n {
                let dev = cum[i] as f64 - targets[t as usize][i];
                prop_assert!(dev.abs() <= 1.0 + 1e-9, "step {} source {}: count {} target {}", t, i, cum[i], targets[t as usize][i]);
            }
            let StepCounts { cumulative, .. } = s.step_counts(0, t).expect("counts");
            prop_assert_eq!(&cumulative, &cum);
        }
    }

    #[test]
    fn ranks_disjoint_union_and_world_independent((lens, m) in mixture_strategy(), seed in any::<u64>(), step_frac in 0.0f64..1.0) {
        let s = MixtureSampler::new(seed, sources(&lens), vec![m.clone()]).expect("valid");
        let step = ((m.steps as f64 - 1.0) * step_frac) as u64;
        let global = s.global_batch(0, step).expect("batch");
        for world in 1..=8usize {
            if world > m.micro_batches {
                let refused = matches!(s.rank_slice(0, step, 0, world), Err(SamplerError::BadRank { .. }));
                prop_assert!(refused, "world above M is refused");
                continue;
            }
            let mut joined = vec![];
            for rank in 0..world {
                joined.extend(s.rank_slice(0, step, rank, world).expect("slice"));
            }
            // Union in rank order is exactly the global batch: disjoint positions, same content.
            prop_assert_eq!(&joined, &global);
        }
    }

    #[test]
    fn resume_equals_uninterrupted((lens, m) in mixture_strategy(), seed in any::<u64>(), at in 0.0f64..1.0) {
        let s = MixtureSampler::new(seed, sources(&lens), vec![m.clone()]).expect("valid");
        let resume = ((m.steps as f64) * at) as u64 % m.steps;
        let mut all = vec![];
        let mut c = s.cursor(0, 0).expect("cursor");
        while let Some(b) = c.next_batch() { all.push(b.expect("batch")); }
        // A fresh sampler (as after a restart), resumed at a random step.
        let s2 = MixtureSampler::new(seed, sources(&lens), vec![m.clone()]).expect("valid");
        s2.check_resume(s.fingerprint()).expect("same fingerprint");
        let mut c2 = s2.cursor(0, resume).expect("cursor");
        let mut t = resume;
        while let Some(b) = c2.next_batch() {
            prop_assert_eq!(&b.expect("batch"), &all[t as usize]);
            prop_assert_eq!(&s2.global_batch(0, t).expect("batch"), &all[t as usize]);
            t += 1;
        }
    }

    #[test]
    fn permutation_is_a_bijection(n in 1u64..3000, key in any::<u64>()) {
        let p = Permutation::new(n, key);
        let mut seen = vec![false; n as usize];
        for x in 0..n {
            let y = p.apply(x);
            prop_assert!(y < n);
            prop_assert!(!seen[y as usize]);
            seen[y as usize] = true;
        }
    }
}

#[test]
fn one_epoch_covers_every_sample_once() {
    let lens = [37u64, 100, 5];
    let mut weights = BTreeMap::new();
    weights.insert("s0".to_string(), Weight::Constant(0.37));
    weights.insert("s1".to_string(), Weight::Constant(1.0));
    weights.insert("s2".to_string(), Weight::Constant(0.05));
    let m = StageMixture {
        name: "st".into(),
        steps: 200,
        batch_size: 8,
        micro_batches: 4,
        weights,
    };
    let s = MixtureSampler::new(9, sources(&lens), vec![m]).expect("valid");
    let mut drawn: Vec<Vec<(u64, u64)>> = vec![vec![]; 3];
    let mut c = s.cursor(0, 0).expect("cursor");
    while let Some(b) = c.next_batch() {
        for r in b.expect("batch") {
            drawn[r.source as usize].push((r.epoch, r.index));
        }
    }
    for (i, d) in drawn.iter().enumerate() {
        let n = lens[i];
        let full_epochs = d.len() as u64 / n;
        assert!(full_epochs >= 1, "source {i} finished an epoch");
        for e in 0..full_epochs {
            let mut idx: Vec<u64> = d.iter().filter(|x| x.0 == e).map(|x| x.1).collect();
            idx.sort_unstable();
            assert_eq!(idx, (0..n).collect::<Vec<_>>(), "source {i} epoch {e}");
        }
        // Different epochs use different orders.
        let e0: Vec<u64> = d.iter().filter(|x| x.0 == 0).map(|x| x.1).collect();
        let e1: Vec<u64> = d
            .iter()
            .filter(|x| x.0 == 1)
            .map(|x| x.1)
            .take(e0.len())
            .collect();
        if e1.len() == e0.len() && n > 4 {
            assert_ne!(e0, e1, "source {i}: epochs reshuffle");
        }
    }
}

#[test]
fn stopping_source_runs_out_and_share_moves() {
    let mut srcs = sources(&[10, 1000]);
    srcs[0].policy = ExhaustPolicy::Stop;
    let mut weights = BTreeMap::new();
    weights.insert("s0".to_string(), Weight::Constant(1.0));
    weights.insert("s1".to_string(), Weight::Constant(1.0));
    let m = StageMixture {
        name: "st".into(),
        steps: 20,
        batch_size: 4,
        micro_batches: 2,
        weights,
    };
    let s = MixtureSampler::new(1, srcs, vec![m]).expect("valid");
    let last = s.step_counts(0, 19).expect("counts");
    assert_eq!(
        last.cumulative[0], 10,
        "a stopping source gives each sample once"
    );
    assert_eq!(last.cumulative[1], 70);
    // Every sample of the stopping source exactly once.
    let mut seen = vec![];
    for t in 0..20 {
        seen.extend(
            s.global_batch(0, t)
                .expect("batch")
                .into_iter()
                .filter(|r| r.source == 0)
                .map(|r| r.index),
        );
    }
    seen.sort_unstable();
    assert_eq!(seen, (0..10).collect::<Vec<_>>());
    // All-stop sources run dry: an error, not a hang or a panic.
    let mut srcs = sources(&[3]);
    srcs[0].policy = ExhaustPolicy::Stop;
    let mut weights = BTreeMap::new();
    weights.insert("s0".to_string(), Weight::Constant(1.0));
    let m = StageMixture {
        name: "dry".into(),
        steps: 5,
        batch_size: 2,
        micro_batches: 1,
        weights,
    };
    assert!(matches!(
        MixtureSampler::new(1, srcs, vec![m]),
        Err(SamplerError::Exhausted { .. })
    ));
}

#[test]
fn validation_errors() {
    let mk = |weights: Vec<(&str, Weight)>, steps: u64| StageMixture {
        name: "stage2".into(),
        steps,
        batch_size: 8,
        micro_batches: 4,
        weights: weights
            .into_iter()
            .map(|(k, v)| (k.to_string(), v))
            .collect(),
    };
    let src = || sources(&[10, 10]);
    let e = MixtureSampler::new(
        0,
        src(),
        vec![mk(vec![("nope", Weight::Constant(1.0))], 10)],
    )
    .unwrap_err();
    assert!(matches!(e, SamplerError::UnknownSource { .. }), "{e}");
    let e = MixtureSampler::new(
        0,
        src(),
        vec![mk(
            vec![("s0", Weight::Constant(0.0)), ("s1", Weight::Constant(0.0))],
            10,
        )],
    )
    .unwrap_err();
    assert!(matches!(e, SamplerError::AllZero { .. }), "{e}");
    let e = MixtureSampler::new(0, src(), vec![mk(vec![("s0", Weight::Constant(-1.0))], 10)])
        .unwrap_err();
    assert!(matches!(e, SamplerError::BadWeight { .. }), "{e}");
    let e = MixtureSampler::new(
        0,
        src(),
        vec![mk(
            vec![("s0", Weight::Schedule(vec![(0, 1.0), (10, 2.0)]))],
            10,
        )],
    )
    .unwrap_err();
    assert!(matches!(e, SamplerError::BadSchedule { .. }), "{e}");
    // A ramp that is zero at some step for every source.
    let e = MixtureSampler::new(
        0,
        src(),
        vec![mk(
            vec![
                ("s0", Weight::Schedule(vec![(0, 1.0), (5, 0.0)])),
                ("s1", Weight::Schedule(vec![(5, 0.0), (9, 1.0)])),
            ],
            10,
        )],
    )
    .unwrap_err();
    assert!(matches!(e, SamplerError::AllZero { step: 5, .. }), "{e}");
    let mut bad = mk(vec![("s0", Weight::Constant(1.0))], 10);
    bad.micro_batches = 3;
    assert!(matches!(
        MixtureSampler::new(0, src(), vec![bad]),
        Err(SamplerError::BadStage { .. })
    ));
    // A changed data set changes the fingerprint, and resume refuses it.
    let a = MixtureSampler::new(0, src(), vec![mk(vec![("s0", Weight::Constant(1.0))], 10)])
        .expect("valid");
    let b = MixtureSampler::new(
        0,
        sources(&[10, 11]),
        vec![mk(vec![("s0", Weight::Constant(1.0))], 10)],
    )
    .expect("valid");
    assert!(matches!(
        b.check_resume(a.fingerprint()),
        Err(SamplerError::FingerprintMismatch { .. })
    ));
    assert!(matches!(
        a.global_batch(0, 10),
        Err(SamplerError::StepOutOfRange { .. })
    ));
}

#[test]
fn progressive_ramp_follows_the_schedule() {
    // Stage 2 style: VQA introduced progressively from 0 to 30 %.
    let mut weights = BTreeMap::new();
    weights.insert(
        "s0".to_string(),
        Weight::Schedule(vec![(0, 0.0), (99, 0.3)]),
    );
    weights.insert("s1".to_string(), Weight::Constant(0.7));
    let m = StageMixture {
        name: "stage2".into(),
        steps: 100,
        batch_size: 32,
        micro_batches: 4,
        weights,
    };
    let s = MixtureSampler::new(3, sources(&[500, 500]), vec![m]).expect("valid");
    assert_eq!(s.step_counts(0, 0).expect("c").counts[0], 0);
    let late = s.step_counts(0, 99).expect("c").counts[0];
    assert!((9..=10).contains(&late), "30% of 32 at the end, got {late}");
}
