//! Data-parallel scaling: samples/s of training with W = 1 against W = 2 worker processes on
//! this host (iceoryx2 collective, one compute thread each, the same global batch), and the
//! fraction of step time spent in communication. W = 2 runs twice more with the bucketed
//! all-reduce overlapped with backward (a communication thread per rank): step time with and
//! without overlap, and the exposed (not overlapped) communication. Medians over the timed
//! steps after warm-up; every peer is measured in the same run, each rank its own process.
//!
//! Run: `cargo bench -p joyra-worker --bench scaling`. `JOYRA_SCALING_CONFIGS=tiny,small`
//! (the default), `JOYRA_SCALING_STEPS=8` (timed steps), `JOYRA_SCALING_WARMUP=2`,
//! `JOYRA_SCALING_BUCKETS=1048576,65536` (elements per bucket of the overlapped runs; the
//! inline runs keep 65536-element exchanges), `JOYRA_SCALING_ROUNDS=1` (the runs repeated in
//! turn, their steps pooled: on a shared machine the load drifts between runs).
//! The bench re-executes itself as the ranks (`JOYRA_SCALING_CHILD` set): it must not be
//! used as a test.

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::Duration;

use clap::Parser;
use joyra_model::config::ModelConfig;
use joyra_model::loss::StageLoss;
use joyra_model::optim::{AdamW, AdamWConfig, LrSchedule};
use joyra_model::vla::Vla;
use joyra_sampler::{ExhaustPolicy, MixtureSampler, SourceSpec, StageMixture, Weight};
use joyra_worker::peer::GroupArgs;
use joyra_worker::rank::{RankStep, StepCtx, NEVER_STOP};
use joyra_worker::train::overlap::{CommThread, OverlapStep};
use joyra_worker::train::SyntheticExamples;

/// The bucket of the inline (not overlapped) runs, as before overlap existed.
const INLINE_BUCKET: usize = 1 << 16;

/// Group membership parsed as the peer binaries parse it (new options keep their defaults).
#[derive(Parser)]
struct Group {
    #[command(flatten)]
    args: GroupArgs,
}

/// Micro-batches of the global batch (both W share them: W = 2 computes two each).
const MICRO: usize = 4;

fn env_or<T: std::str::FromStr>(key: &str, default: T) -> T {
    std::env::var(key)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    if v.is_empty() {
        return f64::NAN;
    }
    v[v.len() / 2]
}

fn config(name: &str) -> Option<(ModelConfig, usize)> {
    // (config, global batch): 2 samples per micro-batch for `small`, 4 for `tiny`.
    match name {
        "tiny" => Some((ModelConfig::tiny(), 4 * MICRO)),
        "small" => Some((ModelConfig::small(), 2 * MICRO)),
        _ => None,
    }
}

/// One rank: trains `steps` steps and prints `step <s> <elapsed s> <comm s> <exposed s>` per
/// step (inline, exposed = comm; overlapped, comm is the communication thread's busy time).
fn child() -> Result<(), String> {
    let name = std::env::var("JOYRA_SCALING_CFG").map_err(|e| e.to_string())?;
    let rank: usize = env_or("JOYRA_SCALING_RANK", 0);
    let world: usize = env_or("JOYRA_SCALING_WORLD", 1);
    let steps: u64 = env_or("JOYRA_SCALING_TOTAL", 4);
    let group = std::env::var("JOYRA_SCALING_GROUP").map_err(|e| e.to_string())?;
    let overlap: usize = env_or("JOYRA_SCALING_OVERLAP", 0);
    let (cfg, batch) = config(&name).ok_or_else(|| format!("unknown config {name}"))?;
    let sources = vec![
        SourceSpec {
            name: "web".into(),
            len: 400,
            policy: ExhaustPolicy::Repeat,
            fingerprint: "synthetic-web".into(),
        },
        SourceSpec {
            name: "sim".into(),
            len: 600,
            policy: ExhaustPolicy::Repeat,
            fingerprint: "synthetic-sim".into(),
        },
    ];
    let stage = StageMixture {
        name: "stage2".into(),
        steps,
        batch_size: batch,
        micro_batches: MICRO,
        weights: BTreeMap::from([
            ("web".to_string(), Weight::Constant(0.25)),
            ("sim".to_string(), Weight::Constant(0.75)),
        ]),
    };
    let sampler = MixtureSampler::new(1234, sources, vec![stage]).map_err(|e| e.to_string())?;
    let mut vla = Vla::new(cfg.clone(), 7).map_err(|e| e.to_string())?;
    let optim_cfg = AdamWConfig {
        schedule: LrSchedule {
            peak_lr: 1e-3,
            min_lr: 1e-4,
            warmup_steps: 1,
            total_steps: steps,
        },
        ..AdamWConfig::default()
    };
    let mut optim = AdamW::new(optim_cfg, vla.params().decay_mask());
    let n = vla.param_count();
    let args = Group::try_parse_from([
        "scaling-rank".to_string(),
        "--transport=iceoryx2".into(),
        format!("--group={group}"),
        format!("--rank={rank}"),
        format!("--world={world}"),
        format!("--max-len={n}"),
        "--setup-timeout-ms=30000".into(),
    ])
    .map_err(|e| e.to_string())?
    .args;
    let examples = SyntheticExamples { cfg };
    let loss = StageLoss::Stage2 { alpha: 0.5 };
    let deadline = Duration::from_secs(120);
    if overlap > 0 {
        let mut comm = CommThread::spawn(move || joyra_worker::peer::connect(&args))
            .map_err(|e| e.to_string())?;
        let mut buf = OverlapStep::new(n, overlap);
        for step in 0..steps {
            let ctx = StepCtx {
                vla: &mut vla,
                optim: &mut optim,
                sampler: &sampler,
                examples: &examples,
                stage: 0,
                step,
                loss: &loss,
                job_seed: 99,
                deadline,
                stop: &NEVER_STOP,
                busy_ms: 0.0,
                delays: &[],
            };
            let out = buf
                .run(ctx, &mut comm, &mut |_| {})
                .map_err(|e| format!("step {step}: {e}"))?;
            println!(
                "step {step} {} {} {}",
                out.step.elapsed.as_secs_f64(),
                out.step.comm.elapsed.as_secs_f64(),
                out.exposed.as_secs_f64()
            );
        }
        println!("buckets {}", buf.buckets().count());
    } else {
        let mut coll = joyra_worker::peer::connect(&args).map_err(|e| e.to_string())?;
        let mut buf = RankStep::new(n);
        for step in 0..steps {
            let ctx = StepCtx {
                vla: &mut vla,
                optim: &mut optim,
                sampler: &sampler,
                examples: &examples,
                stage: 0,
                step,
                loss: &loss,
                job_seed: 99,
                deadline,
                stop: &NEVER_STOP,
                busy_ms: 0.0,
                delays: &[],
            };
            let out = buf
                .run(ctx, coll.as_mut(), INLINE_BUCKET)
                .map_err(|e| format!("step {step}: {e}"))?;
            let comm = out.comm.elapsed.as_secs_f64();
            println!("step {step} {} {comm} {comm}", out.elapsed.as_secs_f64());
        }
    }
    println!("params {n}");
    Ok(())
}

/// One step of a group run: the slowest rank's wall time, rank 0's communication time (the
/// communication thread's busy time when overlapped) and rank 0's exposed communication.
#[derive(Debug, Clone, Copy)]
struct Row {
    elapsed: f64,
    comm: f64,
    exposed: f64,
}

/// The per-step rows of a W-rank run (`overlap`: its bucket length, 0 for inline), the param
/// count and the overlapped run's bucket count.
fn run_group(name: &str, world: usize, total: u64, overlap: usize) -> (Vec<Row>, usize, usize) {
    let exe = std::env::current_exe().expect("the bench knows its own path");
    let group = format!("scal{}-{name}{world}o{overlap}", std::process::id());
    let children: Vec<_> = (0..world)
        .map(|r| {
            Command::new(&exe)
                .env("JOYRA_SCALING_CHILD", "1")
                .env("JOYRA_SCALING_CFG", name)
                .env("JOYRA_SCALING_RANK", r.to_string())
                .env("JOYRA_SCALING_WORLD", world.to_string())
                .env("JOYRA_SCALING_TOTAL", total.to_string())
                .env("JOYRA_SCALING_GROUP", &group)
                .env("JOYRA_SCALING_OVERLAP", overlap.to_string())
                .env("RAYON_NUM_THREADS", "1")
                .stdout(Stdio::piped())
                .spawn()
                .expect("rank process starts")
        })
        .collect();
    let mut per_rank: Vec<Vec<Row>> = Vec::new();
    let (mut params, mut buckets) = (0, 0);
    for (r, mut c) in children.into_iter().enumerate() {
        let out = c.stdout.take().expect("stdout was piped");
        let mut rows = Vec::new();
        let num = |s: &str| s.parse().unwrap_or(f64::NAN);
        for line in BufReader::new(out).lines().map_while(Result::ok) {
            let f: Vec<&str> = line.split_whitespace().collect();
            match f.as_slice() {
                ["step", _, e, m, x] => rows.push(Row {
                    elapsed: num(e),
                    comm: num(m),
                    exposed: num(x),
                }),
                ["params", p] => params = p.parse().unwrap_or(0),
                ["buckets", b] => buckets = b.parse().unwrap_or(0),
                _ => {}
            }
        }
        let status = c.wait().expect("wait for rank");
        assert!(status.success(), "{name} W={world} rank {r}: {status}");
        per_rank.push(rows);
    }
    let steps = per_rank.iter().map(Vec::len).min().unwrap_or(0);
    let rows = (0..steps)
        .map(|s| Row {
            elapsed: per_rank.iter().map(|r| r[s].elapsed).fold(0.0, f64::max),
            ..per_rank[0][s]
        })
        .collect();
    (rows, params, buckets)
}

fn main() {
    if std::env::var_os("JOYRA_SCALING_CHILD").is_some() {
        if let Err(e) = child() {
            eprintln!("scaling rank: {e}");
            std::process::exit(1);
        }
        return;
    }
    let configs = std::env::var("JOYRA_SCALING_CONFIGS").unwrap_or_else(|_| "tiny,small".into());
    let timed: u64 = env_or("JOYRA_SCALING_STEPS", 8);
    let warmup: u64 = env_or("JOYRA_SCALING_WARMUP", 2);
    let rounds: usize = env_or("JOYRA_SCALING_ROUNDS", 1);
    let buckets: Vec<usize> = std::env::var("JOYRA_SCALING_BUCKETS")
        .unwrap_or_else(|_| "1048576,65536".into())
        .split(',')
        .filter_map(|b| b.trim().parse().ok())
        .filter(|&b| b > 0)
        .collect();
    println!(
        "scaling: iceoryx2, one compute thread per rank, {MICRO} micro-batches, {warmup} warm-up + {timed} timed steps x {rounds} rounds, medians"
    );
    for name in configs.split(',').map(str::trim).filter(|s| !s.is_empty()) {
        let Some((_, batch)) = config(name) else {
            eprintln!("unknown config {name}, skipped");
            continue;
        };
        let mut sps = Vec::new();
        let mut inline_step = f64::NAN;
        let runs: Vec<(usize, usize)> = [(1usize, 0usize), (2, 0)]
            .into_iter()
            .chain(buckets.iter().map(|&b| (2, b)))
            .collect();
        let mut pooled: Vec<(Vec<Row>, usize, usize)> = vec![(Vec::new(), 0, 0); runs.len()];
        for _ in 0..rounds {
            for (i, &(world, overlap)) in runs.iter().enumerate() {
                let (rows, params, n_buckets) = run_group(name, world, warmup + timed, overlap);
                pooled[i]
                    .0
                    .extend_from_slice(&rows[(warmup as usize).min(rows.len())..]);
                pooled[i].1 = params;
                pooled[i].2 = n_buckets;
            }
        }
        for (&(world, overlap), (rows, params, n_buckets)) in runs.iter().zip(&pooled) {
            let step = median(rows.iter().map(|r| r.elapsed).collect());
            let frac = median(rows.iter().map(|r| r.comm / r.elapsed.max(1e-12)).collect());
            let exposed = median(
                rows.iter()
                    .map(|r| r.exposed / r.elapsed.max(1e-12))
                    .collect(),
            );
            let rate = batch as f64 / step;
            if overlap == 0 {
                println!(
                    "{name:>6} W={world}: {params} params, batch {batch}, step {:.1} ms, {rate:.2} samples/s, comm {:.1}% of step",
                    step * 1e3,
                    frac * 100.0
                );
                sps.push(rate);
                if world == 2 {
                    inline_step = step;
                }
            } else {
                println!(
                    "{name:>6} W=2 overlapped, {n_buckets} buckets of {overlap}: step {:.1} ms ({:.3}x the inline W=2 step), {rate:.2} samples/s, comm busy {:.1}% / exposed {:.1}% of step",
                    step * 1e3,
                    step / inline_step,
                    frac * 100.0,
                    exposed * 100.0
                );
            }
        }
        if let [one, two] = sps.as_slice() {
            println!("{name:>6} W=2 / W=1: {:.2}x (goal >= 1.8x)", two / one);
        }
    }
}
