//! One rank's training loop with real processes: W = 2 and W = 4 ranks (over iceoryx2 and
//! over zenoh) end the tiny job with parameters bit-identical to one rank running the same
//! global batches; resuming from a checkpoint reproduces an uninterrupted run; rank 0 writes
//! the metrics and the manifest fields the coordinator relies on.

use std::process::{Command, Stdio};
use std::sync::{mpsc, Arc, Mutex};
use std::time::{Duration, Instant};

use joyra_checkpoint::Store;
use joyra_model::optim::AdamW;
use joyra_worker::collective::{Collective, CollectiveError, CommStats, Local};
use joyra_worker::rank::{RankStep, StepCtx, NEVER_STOP};
use joyra_worker::train::overlap::{CommThread, OverlapStep, StepEvent};
use joyra_worker::train::{
    run_tiny, run_tiny_with, tiny_job, train_stage, Reducer, SyntheticExamples,
};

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
    ranks_with(transport, world, port, "", &[])
}

/// W rank processes of the tiny job with `extra` peer options; their final parameters.
fn ranks_with(
    transport: &str,
    world: usize,
    port: u16,
    tag: &str,
    extra: &[&str],
) -> Vec<Vec<f32>> {
    let dir = tempfile::tempdir().expect("tempdir");
    let group = format!("train{}-{transport}{world}{tag}", std::process::id());
    let mut children: Vec<_> = (0..world)
        .map(|r| {
            Command::new(PEER)
                .args(["--transport", transport, "--group", &group])
                .args(["--rank", &r.to_string(), "--world", &world.to_string()])
                .args(["--base-port", &port.to_string(), "--max-len", "200000"])
                .args(["--steps", &STEPS.to_string()])
                .args(extra)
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
    let next =
        joyra_worker::train::resume(&store, "s2-000002", &mut vla, &mut optim, None, &sampler)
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

/// A W = 1 collective that logs when each all-reduce starts (and its length) and signals it.
struct Recording {
    log: Arc<Mutex<Vec<Event>>>,
    started: mpsc::Sender<()>,
}

#[derive(Debug, Clone, PartialEq)]
enum Event {
    Queued(usize),
    ReduceStart(usize),
    LastBackwardDone,
}

impl Collective for Recording {
    fn rank(&self) -> usize {
        0
    }
    fn world(&self) -> usize {
        1
    }
    fn set_step(&mut self, _step: u64) {}
    fn all_reduce_sum(
        &mut self,
        buf: &mut [f32],
        _deadline: Duration,
    ) -> Result<CommStats, CollectiveError> {
        self.log
            .lock()
            .expect("log lock")
            .push(Event::ReduceStart(buf.len()));
        let _ = self.started.send(());
        Ok(CommStats::default())
    }
    fn all_reduce_sum_bucketed(
        &mut self,
        buf: &mut [f32],
        _bucket_len: usize,
        deadline: Duration,
    ) -> Result<CommStats, CollectiveError> {
        self.all_reduce_sum(buf, deadline)
    }
}

#[test]
fn the_first_bucket_is_reduced_while_the_last_backward_still_runs() {
    let (cfg, sampler, spec, optim_cfg) = tiny_job(1).expect("tiny job");
    let examples = SyntheticExamples { cfg: cfg.clone() };
    let fresh = || joyra_model::vla::Vla::new(cfg.clone(), 7).expect("init");
    let n = fresh().param_count();
    let deadline = Duration::from_secs(30);
    // Inline reference of step 0.
    let mut vla = fresh();
    let mut optim = AdamW::new(optim_cfg, vla.params().decay_mask());
    let mut inline = RankStep::new(n);
    let ctx = StepCtx {
        vla: &mut vla,
        optim: &mut optim,
        sampler: &sampler,
        examples: &examples,
        stage: 0,
        step: 0,
        loss: &spec.loss,
        job_seed: spec.seed,
        deadline,
        stop: &NEVER_STOP,
        busy_ms: 0.0,
        delays: &[],
    };
    inline.run(ctx, &mut Local, 4096).expect("inline step");
    let want = bits(vla.params().flat());
    // Overlapped, recorded: the step's thread waits (bounded) at the first queued bucket for
    // the communication thread to start reducing it, so the order below is deterministic
    // when overlap works, and the wait times out (start after backward) when it does not.
    let log = Arc::new(Mutex::new(Vec::new()));
    let (tx, rx) = mpsc::channel();
    let mut comm = CommThread::with(Recording {
        log: log.clone(),
        started: tx,
    })
    .expect("comm thread");
    let mut vla = fresh();
    let mut optim = AdamW::new(optim_cfg, vla.params().decay_mask());
    let bucket_len = 256;
    let mut step = OverlapStep::new(n, bucket_len);
    let mut first = true;
    let ctx = StepCtx {
        vla: &mut vla,
        optim: &mut optim,
        sampler: &sampler,
        examples: &examples,
        stage: 0,
        step: 0,
        loss: &spec.loss,
        job_seed: spec.seed,
        deadline,
        stop: &NEVER_STOP,
        busy_ms: 0.0,
        delays: &[],
    };
    let out = step
        .run(ctx, &mut comm, &mut |e| match e {
            StepEvent::BucketQueued { bucket, .. } => {
                log.lock().expect("log lock").push(Event::Queued(bucket));
                if std::mem::take(&mut first) {
                    let _ = rx.recv_timeout(Duration::from_secs(20));
                }
            }
            StepEvent::BackwardDone { last: true, .. } => {
                log.lock().expect("log lock").push(Event::LastBackwardDone)
            }
            _ => {}
        })
        .expect("overlapped step");
    let log = log.lock().expect("log lock").clone();
    let buckets = step.buckets();
    assert_eq!(out.buckets, n.div_ceil(bucket_len));
    assert!(out.buckets > 8, "the test needs several buckets");
    let done = log
        .iter()
        .position(|e| *e == Event::LastBackwardDone)
        .expect("backward ended");
    let first_start = log
        .iter()
        .position(|e| matches!(e, Event::ReduceStart(_)))
        .expect("a reduce started");
    assert!(
        first_start < done,
        "the first all-reduce must start before the last backward ends: {:?}",
        &log[..done.min(8)]
    );
    // Buckets go in the fixed order, highest first, several of them during backward.
    let queued: Vec<usize> = log
        .iter()
        .filter_map(|e| match e {
            Event::Queued(b) => Some(*b),
            _ => None,
        })
        .collect();
    assert_eq!(queued, (0..out.buckets).rev().collect::<Vec<_>>());
    assert!(log[..done]
        .iter()
        .any(|e| *e == Event::Queued(buckets.queued(1))));
    // Every bucket and the loss sums were reduced once, with their lengths.
    let starts: Vec<usize> = log
        .iter()
        .filter_map(|e| match e {
            Event::ReduceStart(l) => Some(*l),
            _ => None,
        })
        .collect();
    // Bucket 0, the last, carries the small sums: five loss sums, three timing slots a rank.
    let want_lens: Vec<usize> = (0..out.buckets)
        .rev()
        .map(|b| buckets.range(b).len() + if b == 0 { 5 + 3 } else { 0 })
        .collect();
    assert_eq!(starts, want_lens);
    assert!(
        bits(vla.params().flat()) == want,
        "overlap changed the bits"
    );
    assert!(out.exposed <= out.step.elapsed);
}

#[test]
fn overlapped_buckets_of_every_size_keep_the_bits() {
    let want = one_rank();
    let n = want.len();
    for bucket in [1, 97, 4096, n, usize::MAX] {
        let mut comm = CommThread::with(Local).expect("comm thread");
        let (got, report) = run_tiny_with(
            Reducer::Overlapped(&mut comm),
            STEPS,
            Some(bucket),
            None,
            0,
            None,
        )
        .expect("overlapped run");
        assert_eq!(report.next_step, STEPS);
        assert!(
            bits(&got) == bits(&want),
            "bucket {bucket} differs from inline"
        );
    }
}

#[test]
fn two_ranks_overlapped_with_tiny_and_whole_buckets_match_one_rank() {
    let want = one_rank();
    let n = want.len().to_string();
    for (i, extra) in [
        vec!["--bucket-len", "61"],
        vec!["--bucket-len", n.as_str()],
        vec!["--no-overlap"],
    ]
    .iter()
    .enumerate()
    {
        for (r, got) in ranks_with("iceoryx2", 2, 0, &format!("b{i}"), extra)
            .iter()
            .enumerate()
        {
            assert!(
                bits(got) == bits(&want),
                "iceoryx2 W=2 {extra:?} rank {r} differs from W=1"
            );
        }
    }
}

#[test]
fn a_stop_flag_cancels_an_overlapped_step_waiting_for_a_silent_peer() {
    use joyra_worker::collective::iceoryx2::IceLink;
    use joyra_worker::collective::RecursiveHalving;
    use std::sync::atomic::{AtomicBool, Ordering};

    let (cfg, sampler, spec, optim_cfg) = tiny_job(1).expect("tiny job");
    let mut vla = joyra_model::vla::Vla::new(cfg.clone(), 7).expect("init");
    let mut optim = AdamW::new(optim_cfg, vla.params().decay_mask());
    let n = vla.param_count();
    let group = format!("trainstop{}", std::process::id());
    let setup = Duration::from_secs(30);
    // Rank 1 joins the group and then never takes part.
    let (release_tx, release_rx) = mpsc::channel::<()>();
    let (joined_tx, joined_rx) = mpsc::channel::<()>();
    let g1 = group.clone();
    let silent = std::thread::Builder::new()
        .name("silent-rank-1".into())
        .spawn(move || {
            let link = IceLink::connect(&g1, 1, 2, n, setup).expect("rank 1 connects");
            let _coll = RecursiveHalving::new(link, 1, 2).expect("pow2");
            let _ = joined_tx.send(());
            let _ = release_rx.recv_timeout(Duration::from_secs(120));
        })
        .expect("spawn rank 1");
    let mut comm = CommThread::spawn(move || {
        let link = IceLink::connect(&group, 0, 2, n, setup)?;
        Ok(Box::new(RecursiveHalving::new(link, 0, 2)?) as Box<dyn Collective>)
    })
    .expect("rank 0 connects");
    // Both ranks have met before the step starts: otherwise a step cancelled while rank 0 is
    // still in the rendezvous drops rank 0 before a loaded machine's rank 1 has seen it, and
    // rank 1's connect times out (what the wait below is about is the all-reduce, not that).
    joined_rx
        .recv_timeout(Duration::from_secs(60))
        .expect("rank 1 joined the group");
    let stop = Arc::new(AtomicBool::new(false));
    let examples = SyntheticExamples { cfg };
    let mut step = OverlapStep::new(n, 4096);
    let setter = stop.clone();
    let mut observe = move |e: StepEvent| {
        if matches!(e, StepEvent::BackwardDone { last: true, .. }) {
            setter.store(true, Ordering::Relaxed);
        }
    };
    // A deadline far beyond the test: only the stop flag can end the wait.
    let ctx = StepCtx {
        vla: &mut vla,
        optim: &mut optim,
        sampler: &sampler,
        examples: &examples,
        stage: 0,
        step: 0,
        loss: &spec.loss,
        job_seed: spec.seed,
        deadline: Duration::from_secs(600),
        stop: &stop,
        busy_ms: 0.0,
        delays: &[],
    };
    let r = step.run(ctx, &mut comm, &mut observe);
    assert!(
        matches!(
            r,
            Err(joyra_worker::train::TrainError::Collective(
                CollectiveError::Cancelled { .. }
            ))
        ),
        "{r:?}"
    );
    assert!(comm.is_broken());
    // A broken thread refuses the next step at once.
    let ctx = StepCtx {
        vla: &mut vla,
        optim: &mut optim,
        sampler: &sampler,
        examples: &examples,
        stage: 0,
        step: 1,
        loss: &spec.loss,
        job_seed: spec.seed,
        deadline: Duration::from_secs(600),
        stop: &NEVER_STOP,
        busy_ms: 0.0,
        delays: &[],
    };
    let again = step.run(ctx, &mut comm, &mut |_| {});
    assert!(again.is_err());
    drop(comm);
    let _ = release_tx.send(());
    silent.join().expect("rank 1 thread");
}
