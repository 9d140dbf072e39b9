//! One rank's stage loop: steps from a start step to the stage's end, per-step metrics as
//! JSONL ([`joyra_wire::StepMetrics`]), and — on rank 0 — checkpoints at the cadence
//! (manifest: step, sampler state, RNG state, world size), plus resuming from one. A progress
//! bar on stderr while it runs.
//!
//! A step reduces its gradient one of two ways ([`Reducer`]): inline after backward
//! ([`crate::rank::RankStep`] on a borrowed [`Collective`]), or bucket by bucket on a
//! communication thread while backward of the last micro-batch still runs
//! ([`overlap::OverlapStep`] on an [`overlap::CommThread`]); both give the same bits. The
//! metrics' `comm_fraction` is the *exposed* communication: the step's time blocked on it.
//!
//! It must not decide membership or retry a failed collective: an error ends the stage and
//! the coordinator re-forms the group and resumes from the last checkpoint.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::PathBuf;
use std::time::Duration;

use joyra_checkpoint::{ManifestFields, Store, TensorRef};
use joyra_model::batch::Example;
use joyra_model::config::ModelConfig;
use joyra_model::ema::Ema;
use joyra_model::loss::StageLoss;
use joyra_model::optim::{AdamW, AdamWConfig, LrSchedule};
use joyra_model::vla::Vla;
use joyra_sampler::mixture::mix64;
use joyra_sampler::{ExhaustPolicy, MixtureSampler, SampleRef, SourceSpec, StageMixture, Weight};
use joyra_wire::StepMetrics;

use crate::collective::Collective;
use crate::rank::{ExampleSource, RankStep, StepCtx, StepOutcome, NEVER_STOP};

pub mod overlap;

use overlap::{CommThread, OverlapStep, StepEvent};

pub use crate::rank::TrainError;

/// What a stage run needs besides the model, optimiser, sampler and collective.
#[derive(Debug, Clone)]
pub struct TrainSpec {
    /// Job name (manifests, checkpoint ids).
    pub job: String,
    /// The job's seed (noise seeds derive from it).
    pub seed: u64,
    /// Index of the stage in the sampler.
    pub stage_index: usize,
    /// The stage's loss.
    pub loss: StageLoss,
    /// Rank 0 commits a checkpoint after every this many steps and at the stage's end
    /// (0: only at the end).
    pub checkpoint_every: u64,
    /// Elements per gradient bucket (the inline reduce's exchanges, the overlapped reduce's
    /// units of overlap; [`overlap::DEFAULT_BUCKET_LEN`] is 4 MB).
    pub bucket_len: usize,
    /// Deadline of every collective call.
    pub collective_deadline: Duration,
    /// Where rank 0 appends per-step metrics (JSONL), if anywhere.
    pub metrics_path: Option<PathBuf>,
    /// Show a progress bar.
    pub progress: bool,
}

/// How a stage run ended.
#[derive(Debug, Clone, PartialEq)]
pub struct StageReport {
    /// The step after the last completed one.
    pub next_step: u64,
    /// Checkpoints rank 0 committed, in order.
    pub checkpoints: Vec<String>,
    /// The last step's total loss.
    pub last_loss: Option<f64>,
}

/// The id of the checkpoint taken after `next_step` steps of `stage`.
pub fn checkpoint_id(stage: u8, next_step: u64) -> String {
    format!("s{stage}-{next_step:06}")
}

/// Commits the model, the AdamW state and the manifest (rank 0's job).
#[allow(clippy::too_many_arguments)]
pub fn commit_checkpoint(
    store: &Store,
    vla: &Vla,
    optim: &AdamW,
    sampler: &MixtureSampler,
    spec: &TrainSpec,
    next_step: u64,
    world: usize,
    metrics: BTreeMap<String, f64>,
    parent: Option<String>,
) -> Result<String, TrainError> {
    let fields = ManifestFields {
        job: spec.job.clone(),
        stage: spec.loss.number(),
        step: next_step,
        model_config: serde_json::to_value(vla.config()).unwrap_or(serde_json::Value::Null),
        data_fingerprint: sampler.fingerprint().to_string(),
        sampler_state: serde_json::json!({
            "stage_index": spec.stage_index,
            "next_step": next_step,
            "seed": sampler.seed(),
            "fingerprint": sampler.fingerprint(),
        }),
        rng_state: serde_json::json!({
            "job_seed": spec.seed,
            "noise": "micro_noise_seed(job_seed, stage, step, micro)",
            "adamw_step": optim.step_count(),
        }),
        world_size: world as u32,
        metrics: metrics.into_iter().filter(|(_, v)| v.is_finite()).collect(),
        parent,
        // This loop trains on sample references alone and sees no episode's seed.
        training_seeds: Vec::new(),
    };
    let id = checkpoint_id(spec.loss.number(), next_step);
    commit_state(store, &id, vla, optim, None, &fields, &[])?;
    Ok(id)
}

/// The optimiser-file tensor that holds the moving average of the weights, flat in the
/// parameters' layout (what a policy export prefers to the raw weights).
pub const EMA_TENSOR: &str = joyra_checkpoint::EMA_TENSOR;

/// Commits `vla`'s parameters (named tensors), `optim`'s AdamW moments (`adamw.m`,
/// `adamw.v`) and, with `ema`, the moving average of the weights ([`EMA_TENSOR`]; its update
/// count goes in `fields.rng_state.ema_updates`) as checkpoint `id` with `fields` and
/// `extras`: the one place that lays the training state out as checkpoint tensors, shared by
/// [`commit_checkpoint`] and the model runner.
pub fn commit_state(
    store: &Store,
    id: &str,
    vla: &Vla,
    optim: &AdamW,
    ema: Option<&Ema>,
    fields: &ManifestFields,
    extras: &[(&str, &[u8])],
) -> Result<(), joyra_checkpoint::Error> {
    let params = vla.params();
    let model = TensorRef::all(params.iter());
    let n = [optim.m().len()];
    let mut optim_t = vec![
        TensorRef {
            name: "adamw.m",
            shape: &n,
            data: optim.m(),
        },
        TensorRef {
            name: "adamw.v",
            shape: &n,
            data: optim.v(),
        },
    ];
    let mut fields = fields.clone();
    if let Some(ema) = ema {
        optim_t.push(TensorRef {
            name: EMA_TENSOR,
            shape: &n,
            data: ema.shadow(),
        });
        if let Some(obj) = fields.rng_state.as_object_mut() {
            obj.insert("ema_updates".into(), ema.updates().into());
            obj.insert("ema_decay".into(), f64::from(ema.decay()).into());
        }
    }
    store.commit(id, &model, &optim_t, &fields, extras)?;
    Ok(())
}

/// Loads checkpoint `id` into `vla`, `optim` and (when training keeps one) `ema`; returns the
/// step to continue from. A checkpoint without an average restarts `ema` from the loaded
/// weights.
pub fn resume(
    store: &Store,
    id: &str,
    vla: &mut Vla,
    optim: &mut AdamW,
    ema: Option<&mut Ema>,
    sampler: &MixtureSampler,
) -> Result<u64, TrainError> {
    let loaded = store.load(id)?;
    let bad = |what: String| TrainError::Resume {
        id: id.to_string(),
        what,
    };
    let state = &loaded.manifest().sampler_state;
    if let Some(fp) = state.get("fingerprint").and_then(|v| v.as_str()) {
        sampler.check_resume(fp)?;
    }
    let next_step = state
        .get("next_step")
        .and_then(|v| v.as_u64())
        .ok_or_else(|| bad("sampler_state.next_step is missing".into()))?;
    let adam_step = loaded
        .manifest()
        .rng_state
        .get("adamw_step")
        .and_then(|v| v.as_u64())
        .ok_or_else(|| bad("rng_state.adamw_step is missing".into()))?;
    let names: Vec<String> = vla.params().iter().map(|(n, _, _)| n.to_string()).collect();
    for name in names {
        let t = loaded.model().get(&name)?;
        vla.params_mut().load_named(&name, t.data)?;
    }
    let m = loaded.optim().get("adamw.m")?;
    let v = loaded.optim().get("adamw.v")?;
    optim.load_state(m.data, v.data, adam_step)?;
    if let Some(ema) = ema {
        match loaded.optim().get(EMA_TENSOR) {
            Ok(t) => {
                let updates = loaded
                    .manifest()
                    .rng_state
                    .get("ema_updates")
                    .and_then(|v| v.as_u64())
                    .ok_or_else(|| bad("rng_state.ema_updates is missing".into()))?;
                ema.load_state(t.data, updates)?;
            }
            Err(_) => *ema = Ema::new(ema.decay(), vla.params().flat())?,
        }
    }
    Ok(next_step)
}

/// How a rank's steps all-reduce their gradient.
pub enum Reducer<'a> {
    /// On the step's thread, after the last backward, in `bucket_len` exchanges
    /// ([`RankStep`]): no overlap.
    Inline(&'a mut dyn Collective),
    /// On a communication thread, each bucket as soon as backward of the last micro-batch
    /// has finished it ([`OverlapStep`]).
    Overlapped(&'a mut CommThread),
}

impl Reducer<'_> {
    /// This rank.
    pub fn rank(&self) -> usize {
        match self {
            Reducer::Inline(c) => c.rank(),
            Reducer::Overlapped(t) => t.rank(),
        }
    }

    /// The number of ranks.
    pub fn world(&self) -> usize {
        match self {
            Reducer::Inline(c) => c.world(),
            Reducer::Overlapped(t) => t.world(),
        }
    }
}

/// One step's outcome and its exposed (not overlapped) communication time.
#[derive(Debug, Clone)]
pub struct ReducedStep {
    /// What the step produced.
    pub outcome: StepOutcome,
    /// Communication time the step's thread was blocked on: all of it inline; queueing the
    /// buckets and the wait after backward when overlapped.
    pub exposed: std::time::Duration,
}

/// The reusable buffers of a rank's steps, for either [`Reducer`] (built on first use).
#[derive(Debug, Default)]
pub struct Stepper {
    inline: Option<RankStep>,
    overlapped: Option<OverlapStep>,
}

impl Stepper {
    /// No buffers yet.
    pub fn new() -> Self {
        Self::default()
    }

    /// Runs `ctx.step` of sampler stage `ctx.stage` as `reducer`'s rank, in buckets of
    /// `bucket_len` elements; the reduce ends with `CollectiveError::Cancelled` soon after
    /// `ctx.stop` is set.
    pub fn run(
        &mut self,
        ctx: StepCtx<'_>,
        reducer: &mut Reducer<'_>,
        bucket_len: usize,
    ) -> Result<ReducedStep, TrainError> {
        let n = ctx.vla.param_count();
        match reducer {
            Reducer::Inline(coll) => {
                let buf = self.inline.get_or_insert_with(|| RankStep::new(n));
                let outcome = buf.run(ctx, *coll, bucket_len)?;
                Ok(ReducedStep {
                    exposed: outcome.comm.elapsed,
                    outcome,
                })
            }
            Reducer::Overlapped(comm) => {
                let stale = self
                    .overlapped
                    .as_ref()
                    .is_some_and(|b| b.buckets() != overlap::Buckets::new(n, bucket_len));
                if stale {
                    self.overlapped = None;
                }
                let buf = self
                    .overlapped
                    .get_or_insert_with(|| OverlapStep::new(n, bucket_len));
                let out = buf.run(ctx, comm, &mut |_: StepEvent| {})?;
                Ok(ReducedStep {
                    outcome: out.step,
                    exposed: out.exposed,
                })
            }
        }
    }
}

/// Runs the stage from `start_step` to its end as `coll`'s rank, reducing inline.
#[allow(clippy::too_many_arguments)]
pub fn train_stage(
    vla: &mut Vla,
    optim: &mut AdamW,
    sampler: &MixtureSampler,
    examples: &dyn ExampleSource,
    coll: &mut dyn Collective,
    spec: &TrainSpec,
    store: Option<&Store>,
    start_step: u64,
) -> Result<StageReport, TrainError> {
    train_stage_with(
        vla,
        optim,
        sampler,
        examples,
        Reducer::Inline(coll),
        spec,
        store,
        start_step,
    )
}

/// Runs the stage from `start_step` to its end as `reducer`'s rank.
#[allow(clippy::too_many_arguments)]
pub fn train_stage_with(
    vla: &mut Vla,
    optim: &mut AdamW,
    sampler: &MixtureSampler,
    examples: &dyn ExampleSource,
    mut reducer: Reducer<'_>,
    spec: &TrainSpec,
    store: Option<&Store>,
    start_step: u64,
) -> Result<StageReport, TrainError> {
    let stage = sampler.stage(spec.stage_index)?.clone();
    let (rank, world) = (reducer.rank(), reducer.world());
    let mut step_buf = Stepper::new();
    let mut report = StageReport {
        next_step: start_step,
        checkpoints: Vec::new(),
        last_loss: None,
    };
    let bar = if spec.progress && rank == 0 {
        indicatif::ProgressBar::new(stage.steps)
    } else {
        indicatif::ProgressBar::hidden()
    };
    bar.set_position(start_step);
    let mut metrics_file = match (&spec.metrics_path, rank) {
        (Some(p), 0) => Some(
            std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(p)
                .map_err(|source| TrainError::Io {
                    path: p.clone(),
                    source,
                })?,
        ),
        _ => None,
    };
    let names: Vec<String> = sampler.sources().iter().map(|s| s.name.clone()).collect();
    let mut parent: Option<String> = None;
    let mut busy_ms = 0.0f32;
    for step in start_step..stage.steps {
        let ctx = StepCtx {
            vla: &mut *vla,
            optim: &mut *optim,
            sampler,
            examples,
            stage: spec.stage_index,
            step,
            loss: &spec.loss,
            job_seed: spec.seed,
            deadline: spec.collective_deadline,
            stop: &NEVER_STOP,
            busy_ms,
            delays: &[],
        };
        let ReducedStep {
            outcome: out,
            exposed,
        } = step_buf.run(ctx, &mut reducer, spec.bucket_len)?;
        busy_ms = out.busy_ms();
        let losses: BTreeMap<String, f64> = out
            .losses
            .iter()
            .map(|(k, v)| (k.to_string(), *v))
            .collect();
        report.last_loss = losses.get("total").copied();
        report.next_step = step + 1;
        if let Some(f) = metrics_file.as_mut() {
            let counts = sampler.step_counts(spec.stage_index, step)?;
            let secs = out.elapsed.as_secs_f64().max(1e-9);
            let m = StepMetrics {
                stage: spec.loss.number(),
                step,
                losses: losses.clone(),
                samples_actual: names.iter().cloned().zip(counts.cumulative).collect(),
                samples_target: names.iter().cloned().zip(counts.target).collect(),
                grad_norm: out.optim.grad_norm as f64,
                lr: out.optim.lr as f64,
                samples_per_sec: stage.batch_size as f64 / secs,
                comm_fraction: (exposed.as_secs_f64() / secs).min(1.0),
                world_size: world as u32,
                rank_busy_ms: out.rank_busy_ms.iter().map(|&b| f64::from(b)).collect(),
                rank_delay_ms: out.rank_delay_ms.iter().map(|&d| f64::from(d)).collect(),
            };
            let line = serde_json::to_string(&m).unwrap_or_default();
            let path = spec.metrics_path.clone().unwrap_or_default();
            writeln!(f, "{line}").map_err(|source| TrainError::Io { path, source })?;
        }
        let cadence = spec.checkpoint_every > 0 && (step + 1) % spec.checkpoint_every == 0;
        if rank == 0 && (cadence || step + 1 == stage.steps) {
            if let Some(store) = store {
                let id = commit_checkpoint(
                    store,
                    vla,
                    optim,
                    sampler,
                    spec,
                    step + 1,
                    world,
                    losses,
                    parent.take(),
                )?;
                parent = Some(id.clone());
                report.checkpoints.push(id);
            }
        }
        bar.inc(1);
        tracing::debug!(rank, step, loss = ?report.last_loss, "step done");
    }
    bar.finish_and_clear();
    Ok(report)
}

/// Deterministic synthetic examples for the `tiny` and `small` configs (CI and tests, until
/// the MCAP loader feeds real episodes): images, tokens, state and actions are hashed from
/// the [`SampleRef`]; source 0 has no actions (a VQA-like source), the others do.
#[derive(Debug, Clone)]
pub struct SyntheticExamples {
    /// The model config the examples must fit.
    pub cfg: ModelConfig,
}

impl ExampleSource for SyntheticExamples {
    fn example(&self, s: &SampleRef) -> Result<Example, TrainError> {
        let c = &self.cfg;
        let mut state = mix64((s.source as u64) << 48 ^ s.index ^ s.epoch.rotate_left(32));
        let mut next = move || {
            state = mix64(state.wrapping_add(0x9E37_79B9_7F4A_7C15));
            state
        };
        let mut unit = move || (next() >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0;
        let img = 3 * c.backbone.image_size * c.backbone.image_size;
        let images = (0..c.backbone.n_cameras)
            .map(|_| (0..img).map(|_| unit()).collect())
            .collect();
        let vocab = c.backbone.vocab_size.max(2) as f32;
        let mut tok = |n: usize| -> Vec<u32> {
            (0..n)
                .map(|_| {
                    (((unit() + 1.0) * 0.5 * (vocab - 1.0)) as u32)
                        .min(c.backbone.vocab_size as u32 - 1)
                })
                .collect()
        };
        let prefix_tokens = tok(c.backbone.max_prefix_tokens.min(4));
        let target_tokens = tok(c.backbone.max_target_tokens.min(6));
        let target_mask = vec![1.0; target_tokens.len()];
        let state_v: Vec<f32> = (0..joyra_model::action_space::ACTION_DIM)
            .map(|_| unit())
            .collect();
        let (actions, action_mask) = if s.source == 0 {
            (Vec::new(), Vec::new())
        } else {
            let n = c.chunk_len();
            let a: Vec<f32> = (0..n).map(|_| unit()).collect();
            let m: Vec<f32> = (0..n)
                .map(|i| {
                    if i % joyra_model::action_space::ACTION_DIM < 14 {
                        1.0
                    } else {
                        0.0
                    }
                })
                .collect();
            (a, m)
        };
        Ok(Example {
            images,
            prefix_tokens,
            expert_visible_targets: target_tokens.len().min(2),
            target_tokens,
            target_mask,
            state: state_v,
            actions,
            action_mask,
            keypose: Vec::new(),
            keypose_mask: Vec::new(),
            keyframes: Vec::new(),
            action_prior: Vec::new(),
            keypose_rotation: Vec::new(),
        })
    }
}

/// A tiny job for CI and the W-invariance tests: the `tiny` model, two synthetic sources,
/// one stage-2 mixture of `steps` steps with a global batch of 8 in 4 micro-batches.
pub fn tiny_job(
    steps: u64,
) -> Result<(ModelConfig, MixtureSampler, TrainSpec, AdamWConfig), TrainError> {
    let cfg = ModelConfig::tiny();
    let sources = vec![
        SourceSpec {
            name: "web".into(),
            len: 40,
            policy: ExhaustPolicy::Repeat,
            fingerprint: "synthetic-web".into(),
        },
        SourceSpec {
            name: "sim".into(),
            len: 60,
            policy: ExhaustPolicy::Repeat,
            fingerprint: "synthetic-sim".into(),
        },
    ];
    let stage = StageMixture {
        name: "stage2".into(),
        steps,
        batch_size: 8,
        micro_batches: 4,
        weights: BTreeMap::from([
            ("web".to_string(), Weight::Constant(0.25)),
            ("sim".to_string(), Weight::Constant(0.75)),
        ]),
    };
    let sampler = MixtureSampler::new(1234, sources, vec![stage])?;
    let spec = TrainSpec {
        job: "tiny".into(),
        seed: 99,
        stage_index: 0,
        loss: StageLoss::Stage2 { alpha: 0.5 },
        checkpoint_every: 0,
        bucket_len: 4096,
        collective_deadline: Duration::from_secs(30),
        metrics_path: None,
        progress: false,
    };
    let optim = AdamWConfig {
        schedule: LrSchedule {
            peak_lr: 1e-3,
            min_lr: 1e-4,
            warmup_steps: 1,
            total_steps: steps,
        },
        ..AdamWConfig::default()
    };
    Ok((cfg, sampler, spec, optim))
}

/// Arguments of one training rank of the tiny job (tests start it as a process).
#[derive(Debug, Clone, clap::Parser)]
#[command(name = "joyra-train-peer", about = "One rank of the tiny training job")]
pub struct TrainPeerArgs {
    /// Group membership.
    #[command(flatten)]
    pub group_args: crate::peer::GroupArgs,
    /// Steps of the stage.
    #[arg(long, default_value_t = 3)]
    pub steps: u64,
    /// Where to write the final parameters (raw native-order f32).
    #[arg(long)]
    pub out: PathBuf,
    /// Checkpoint directory (rank 0 commits there).
    #[arg(long)]
    pub ckpt_dir: Option<PathBuf>,
    /// Checkpoint cadence in steps.
    #[arg(long, default_value_t = 0)]
    pub checkpoint_every: u64,
    /// Resume from this checkpoint id in `--ckpt-dir`.
    #[arg(long)]
    pub resume: Option<String>,
    /// Reduce inline after backward instead of overlapping the buckets with it.
    #[arg(long)]
    pub no_overlap: bool,
    /// Elements per gradient bucket (default: the tiny job's).
    #[arg(long)]
    pub bucket_len: Option<usize>,
}

/// Runs one rank of the tiny job, reducing inline; returns its final parameters.
pub fn run_tiny(
    coll: &mut dyn Collective,
    steps: u64,
    store: Option<&Store>,
    checkpoint_every: u64,
    resume_id: Option<&str>,
) -> Result<(Vec<f32>, StageReport), TrainError> {
    run_tiny_with(
        Reducer::Inline(coll),
        steps,
        None,
        store,
        checkpoint_every,
        resume_id,
    )
}

/// Runs one rank of the tiny job with `reducer`, in buckets of `bucket_len` elements (`None`:
/// the tiny job's); returns its final parameters.
pub fn run_tiny_with(
    reducer: Reducer<'_>,
    steps: u64,
    bucket_len: Option<usize>,
    store: Option<&Store>,
    checkpoint_every: u64,
    resume_id: Option<&str>,
) -> Result<(Vec<f32>, StageReport), TrainError> {
    let (cfg, sampler, mut spec, optim_cfg) = tiny_job(steps)?;
    spec.checkpoint_every = checkpoint_every;
    if let Some(b) = bucket_len {
        spec.bucket_len = b;
    }
    let mut vla = Vla::new(cfg.clone(), 7)?;
    let mut optim = AdamW::new(optim_cfg, vla.params().decay_mask());
    let start = match (store, resume_id) {
        (Some(s), Some(id)) => resume(s, id, &mut vla, &mut optim, None, &sampler)?,
        _ => 0,
    };
    let examples = SyntheticExamples { cfg };
    let report = train_stage_with(
        &mut vla, &mut optim, &sampler, &examples, reducer, &spec, store, start,
    )?;
    Ok((vla.params().flat().to_vec(), report))
}

/// The `joyra-train-peer` process: connect (on the communication thread unless
/// `--no-overlap`), train, write the final parameters.
pub fn run_train_peer(args: &TrainPeerArgs) -> Result<(), crate::peer::PeerError> {
    let store = match &args.ckpt_dir {
        Some(d) => Some(Store::open(d).map_err(|e| crate::peer::PeerError::Args(e.to_string()))?),
        None => None,
    };
    let mut inline;
    let mut thread;
    let reducer = if args.no_overlap {
        inline = crate::peer::connect(&args.group_args)?;
        Reducer::Inline(inline.as_mut())
    } else {
        let group = args.group_args.clone();
        thread = CommThread::spawn(move || crate::peer::connect(&group))?;
        Reducer::Overlapped(&mut thread)
    };
    let (params, _) = run_tiny_with(
        reducer,
        args.steps,
        args.bucket_len,
        store.as_ref(),
        args.checkpoint_every,
        args.resume.as_deref(),
    )
    .map_err(|e| match e {
        TrainError::Collective(c) => crate::peer::PeerError::Collective(c),
        other => crate::peer::PeerError::Args(other.to_string()),
    })?;
    std::fs::write(&args.out, bytemuck::cast_slice(&params)).map_err(|source| {
        crate::peer::PeerError::Io {
            path: args.out.clone(),
            source,
        }
    })
}
