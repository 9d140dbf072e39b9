//! One rank's training loop with real processes: W = 2 and W = 4 ranks (over iceoryx2 and
//! over zenoh) end the tiny job with parameters bit-identical to one rank running the same
//! global batches; resuming from a checkpoint reproduces an uninterrupted run; rank 0 writes
//! the metrics and the manifest fields the coordinator relies on.

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use joyra_checkpoint::Store;
use joyra_worker::collective::Local;
use joyra_worker::train::{run_tiny, tiny_job, train_stage, SyntheticExamples};

const PEER: &str = env!("CARGO_BIN_EXE_joyra-train-peer");
const STEPS: u64 = 3;

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

fn one_rank() -> Vec<f32> {
    run_tiny(&mut Local, STEPS, None, 0, None)
        .expect("W=1 run")
        .0
}

fn ranks(transport: &str, world: usize, port: u16) -> Vec<Vec<f32>> {
    let dir = tempfile::tempdir().expect("tempdir");
    let group = format!("train{}-{transport}{world}", std::process::id());
    let mut children: Vec<_> = (0..world)
        .map(|r| {
            Command::new(PEER)
                .args(["--transport", transport, "--group", &group])
                .args(["--rank", &r.to_string(), "--world", &world.to_string()])
                .args(["--base-port", &port.to_string(), "--max-len", "200000"])
                .args(["--steps", &STEPS.to_string()])
                .arg("--out")
                .arg(dir.path().join(format!("r{r}.f32")))
                .stdout(Stdio::null())
                .stderr(Stdio::piped())
                .spawn()
                .expect("train peer starts")
        })
        .collect();
    let until = Instant::now() + Duration::from_secs(150);
    for (r, c) in children.iter_mut().enumerate() {
        let status = loop {
            if let Some(s) = c.try_wait().expect("try_wait") {
                break s;
            }
            if Instant::now() > until {
                let _ = c.kill();
                panic!("{transport} rank {r} hung");
            }
            std::thread::sleep(Duration::from_millis(20));
        };
        let mut err = String::new();
        if let Some(mut e) = c.stderr.take() {
            let _ = std::io::Read::read_to_string(&mut e, &mut err);
        }
        assert!(status.success(), "{transport} rank {r}: {status} {err}");
    }
    (0..world)
        .map(|r| {
            let b = std::fs::read(dir.path().join(format!("r{r}.f32"))).expect("params");
            b.chunks_exact(4)
                .map(|c| f32::from_ne_bytes([c[0], c[1], c[2], c[3]]))
                .collect()
        })
        .collect()
}

#[test]
fn two_and_four_ranks_match_one_rank_bit_for_bit() {
    let want = one_rank();
    let (cfg, ..) = tiny_job(STEPS).expect("tiny job");
    let init = joyra_model::vla::Vla::new(cfg, 7).expect("init");
    assert_ne!(
        bits(init.params().flat()),
        bits(&want),
        "training must move the parameters"
    );
    for (transport, world, port) in [("iceoryx2", 2, 0), ("zenoh", 2, 23100), ("iceoryx2", 4, 0)] {
        for (r, got) in ranks(transport, world, port).iter().enumerate() {
            assert_eq!(got.len(), want.len());
            assert!(
                bits(got) == bits(&want),
                "{transport} W={world} rank {r} differs from W=1"
            );
        }
    }
}

#[test]
fn resume_from_a_checkpoint_equals_an_uninterrupted_run() {
    let want = one_rank();
    let dir = tempfile::tempdir().expect("tempdir");
    let store = Store::open(dir.path()).expect("store");
    // Interrupted: the first run commits after step 2 (cadence 2) and at the end.
    let (_, report) = run_tiny(&mut Local, STEPS, Some(&store), 2, None).expect("first run");
    assert_eq!(report.checkpoints, vec!["s2-000002", "s2-000003"]);
    let loaded = store.load("s2-000002").expect("checkpoint loads");
    let m = loaded.manifest();
    assert_eq!(m.step, 2);
    assert_eq!(m.world_size, 1);
    assert_eq!(m.sampler_state["next_step"], 2);
    assert_eq!(m.rng_state["adamw_step"], 2);
    // Resume from step 2 in a fresh process state.
    let (cfg, sampler, spec, optim_cfg) = tiny_job(STEPS).expect("tiny job");
    let mut vla = joyra_model::vla::Vla::new(cfg.clone(), 7).expect("init");
    let mut optim = joyra_model::optim::AdamW::new(optim_cfg, vla.params().decay_mask());
    let next = joyra_worker::train::resume(&store, "s2-000002", &mut vla, &mut optim, &sampler)
        .expect("resume");
    assert_eq!(next, 2);
    let other = tempfile::tempdir().expect("tempdir");
    let store2 = Store::open(other.path()).expect("store");
    let examples = SyntheticExamples { cfg };
    train_stage(
        &mut vla,
        &mut optim,
        &sampler,
        &examples,
        &mut Local,
        &spec,
        Some(&store2),
        next,
    )
    .expect("resumed run");
    assert!(
        bits(vla.params().flat()) == bits(&want),
        "resumed run differs"
    );
}

#[test]
fn rank_zero_writes_one_metrics_line_per_step() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (cfg, sampler, mut spec, optim_cfg) = tiny_job(STEPS).expect("tiny job");
    let path = dir.path().join("metrics.jsonl");
    spec.metrics_path = Some(path.clone());
    let mut vla = joyra_model::vla::Vla::new(cfg.clone(), 7).expect("init");
    let mut optim = joyra_model::optim::AdamW::new(optim_cfg, vla.params().decay_mask());
    let examples = SyntheticExamples { cfg };
    train_stage(
        &mut vla, &mut optim, &sampler, &examples, &mut Local, &spec, None, 0,
    )
    .expect("run");
    let text = std::fs::read_to_string(&path).expect("metrics file");
    let lines: Vec<joyra_wire::StepMetrics> = text
        .lines()
        .map(|l| serde_json::from_str(l).expect("a StepMetrics line"))
        .collect();
    assert_eq!(lines.len(), STEPS as usize);
    for (i, m) in lines.iter().enumerate() {
        assert_eq!(m.step, i as u64);
        assert!(m.losses["total"].is_finite());
        assert!(m.losses.contains_key("flow") && m.losses.contains_key("nll"));
        let actual: u64 = m.samples_actual.values().sum();
        assert_eq!(actual, 8 * (i as u64 + 1), "cumulative samples");
        for (src, &a) in &m.samples_actual {
            assert!(
                (a as f64 - m.samples_target[src]).abs() <= 1.0,
                "{src} ratio"
            );
        }
        assert!(m.grad_norm > 0.0 && m.lr > 0.0);
    }
}
