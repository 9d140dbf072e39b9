//! [`ModelRunner`], the real [`StageRunner`]: one rank trains one stage of a job on the job's
//! MCAP data with the VLA model — prepare the data ([`crate::data::prepare`]), build or
//! resume the model and AdamW, build the [`MixtureSampler`] from the plan's mixture, connect
//! the collective for the world ([`crate::group`]: W = 1 none; all ranks on one host:
//! iceoryx2; otherwise same-host levels over iceoryx2, the rest over the agent's zenoh
//! session), then run the steps, reporting each step and checkpoint and looking at `stop`
//! (and [`ModelRunner::preempt`]) before every step. By default the gradient is all-reduced in
//! [`ModelRunner::bucket_len`] buckets on a communication thread (which builds the collective
//! itself: iceoryx2's ports are not `Send`), each bucket as soon as backward of the last
//! micro-batch has finished it ([`crate::train::overlap`]); `overlap = false` reduces inline
//! after backward. Both give the same bits; the step metrics' `comm_fraction` is the exposed
//! (not overlapped) communication time over the step time.
//!
//! Checkpoints (rank 0) live in one store per stage, `<checkpoint.dir>/<job>/stage<S>`, with
//! ids `s<S>-<step:06>`; besides the model, the AdamW moments and the manifest (model
//! config with the trained vocabulary size, sampler and RNG state) each carries
//! `norm_stats.json` and `tokenizer.json`, what `joyra_deploy`'s `export_checkpoint` reads to
//! export a policy. With the plan's `ema_decay` > 0 every step also updates a moving average
//! of the weights ([`Ema`]), checkpointed beside the moments and exported instead of the raw
//! weights. Stages 2 and 3 start from the previous stage's final weights with a **fresh**
//! optimiser state and average (the moments belong to another loss and schedule).
//!
//! It must not decide membership or retry: an error ends the stage (retryable for transport
//! failures, fatal for bad data or plans) and the coordinator re-forms the group.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use joyra_checkpoint::{ManifestFields, Retention, Store};
use joyra_model::config::ModelConfig;
use joyra_model::ema::Ema;
use joyra_model::loss::StageLoss;
use joyra_model::optim::{AdamW, AdamWConfig, LrSchedule};
use joyra_model::vla::Vla;
use joyra_sampler::mixture::mix64;
use joyra_sampler::splits::SeedRanges;
use joyra_sampler::{MixtureSampler, StageMixture, Weight};
use joyra_wire::{
    EventKind, Keys, LossKind, RunError, RunStage, StagePlan, StageRunner, StepMetrics,
};

use crate::collective::CollectiveError;
use crate::data::{self, DataError, DatasetExamples, Prepared, StageNeeds};
use crate::group::{connect_collective, host_indices, ice_group, GroupPlan};
use crate::rank::StepCtx;
use crate::train::overlap::{CommThread, DEFAULT_BUCKET_LEN};
use crate::train::{
    checkpoint_id, commit_state, resume, ReducedStep, Reducer, Stepper, TrainError,
};

/// Elements per gradient bucket of the all-reduce by default (4 MB of `f32`).
pub const BUCKET_LEN: usize = DEFAULT_BUCKET_LEN;
pub use crate::group::SETUP_TIMEOUT;

/// The real stage runner (see the module docs).
pub struct ModelRunner {
    session: Option<zenoh::Session>,
    keys: Keys,
    /// Draw a progress bar on stderr (rank 0).
    pub progress: bool,
    /// Elements per gradient bucket ([`BUCKET_LEN`] by default).
    pub bucket_len: usize,
    /// Reduce each bucket on a communication thread while backward runs (the default);
    /// `false`: inline after backward.
    pub overlap: bool,
    /// Set when the process is told to go (SIGTERM, a preemption): the stage finishes the
    /// step it is in, commits a checkpoint there (any rank: all hold the same state) unless
    /// rank 0's cadence already did, and returns [`RunError::Stopped`].
    pub preempt: Arc<AtomicBool>,
}

impl ModelRunner {
    /// A runner without a zenoh session: W = 1, or all ranks on one host (iceoryx2).
    pub fn local() -> Self {
        ModelRunner {
            session: None,
            keys: Keys::default(),
            progress: false,
            bucket_len: BUCKET_LEN,
            overlap: true,
            preempt: Arc::new(AtomicBool::new(false)),
        }
    }

    /// A runner whose cross-host collectives go over `session` (the agent's), under
    /// `keys.collective(job, generation)`.
    pub fn with_session(session: zenoh::Session, keys: Keys) -> Self {
        ModelRunner {
            session: Some(session),
            keys,
            progress: false,
            bucket_len: BUCKET_LEN,
            overlap: true,
            preempt: Arc::new(AtomicBool::new(false)),
        }
    }
}

fn fatal(e: impl std::fmt::Display) -> RunError {
    RunError::Fatal(e.to_string())
}

fn train_err(e: TrainError) -> RunError {
    match e {
        TrainError::Collective(c) => RunError::Retryable(format!("collective: {c}")),
        TrainError::Io { .. } | TrainError::Checkpoint(_) => RunError::Retryable(e.to_string()),
        other => RunError::Fatal(other.to_string()),
    }
}

/// The model config a plan names, with its overrides merged in (dotted paths or nested
/// tables: `ModelConfig::with_overrides`; unknown fields and wrong types are errors) and
/// validated.
pub fn model_config(plan: &StagePlan) -> Result<ModelConfig, RunError> {
    let base = ModelConfig::named(&plan.model.config).map_err(fatal)?;
    let overrides: serde_json::Map<String, serde_json::Value> = plan
        .model
        .overrides
        .iter()
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    let cfg = base.with_overrides(&overrides).map_err(fatal)?;
    cfg.validate().map_err(fatal)?;
    Ok(cfg)
}

/// The model loss of a plan's loss.
pub fn stage_loss(plan: &StagePlan) -> StageLoss {
    match plan.loss {
        LossKind::Nll => StageLoss::Stage1,
        LossKind::NllFlow => StageLoss::Stage2 {
            alpha: plan.alpha as f32,
        },
        LossKind::Flow => StageLoss::Stage3,
    }
}

/// The sampler of one stage: the prepared sources, the plan's mixture, seeded by (job seed,
/// stage) so each stage draws its own batches.
pub fn stage_sampler(plan: &StagePlan, prepared: &Prepared) -> Result<MixtureSampler, RunError> {
    let weights: BTreeMap<String, Weight> = plan
        .mixture
        .iter()
        .map(|m| {
            let w = if m.schedule.is_empty() {
                Weight::Constant(m.weight)
            } else {
                Weight::Schedule(m.schedule.clone())
            };
            (m.source.clone(), w)
        })
        .collect();
    let stage = StageMixture {
        name: format!("stage{}", plan.stage),
        steps: plan.steps,
        batch_size: plan.global_batch as usize,
        micro_batches: plan.micro_batches as usize,
        weights,
    };
    MixtureSampler::new(
        mix64(plan.seed ^ (u64::from(plan.stage) << 56)),
        prepared.sources.clone(),
        vec![stage],
    )
    .map_err(fatal)
}

/// The sampler the fixed pixel read-out (`ModelConfig::pixel_ridge`) is fitted from: the
/// stage's mixture on its own seeded stream, so that the frames it is fitted on are (all but
/// by chance) not the frames the stage trains on. Fitted on the training stream's first
/// frames (as measured), the expert trained for the first N/batch steps on
/// the read-out's in-sample answers, which are far better than any it gives elsewhere: the
/// keypose head's error rose from 1.0 to 1.7 cm the step the fit's frames ran out.
pub fn pixel_ridge_sampler(
    plan: &StagePlan,
    prepared: &Prepared,
    frames: usize,
) -> Result<MixtureSampler, RunError> {
    let stage = stage_sampler(plan, prepared)?;
    let mut spec = stage.stage(0).map_err(fatal)?.clone();
    // A stage shorter than the fit's frames (a job that only fits its read-outs) runs the
    // fit's own stream for as many steps as the frames take; a longer one is left as it is.
    let need = frames.div_ceil(spec.batch_size.max(1)) as u64;
    spec.steps = spec.steps.max(need);
    MixtureSampler::new(
        mix64(plan.seed ^ (u64::from(plan.stage) << 56) ^ PIXEL_RIDGE_STREAM),
        prepared.sources.clone(),
        vec![spec],
    )
    .map_err(fatal)
}

/// Mixed into the seed of [`pixel_ridge_sampler`]'s stream.
const PIXEL_RIDGE_STREAM: u64 = 0x7069_7865_6c5f_7269; // "pixel_ri"

/// The AdamW settings of a plan.
pub fn adamw_config(plan: &StagePlan) -> AdamWConfig {
    AdamWConfig {
        schedule: LrSchedule {
            peak_lr: plan.lr.peak as f32,
            min_lr: plan.lr.floor as f32,
            warmup_steps: plan.lr.warmup_steps,
            total_steps: plan.steps,
        },
        weight_decay: plan.weight_decay as f32,
        max_grad_norm: (plan.clip_grad_norm > 0.0).then_some(plan.clip_grad_norm as f32),
        ..AdamWConfig::default()
    }
}

/// The checkpoint store of `stage` of `job` under the plan's checkpoint directory.
pub fn stage_store_dir(plan: &StagePlan, job: &str, stage: u8) -> PathBuf {
    plan.checkpoint.dir.join(job).join(format!("stage{stage}"))
}

/// The store and id of a checkpoint directory (its parent is the store).
fn split_checkpoint(dir: &Path) -> Result<(Store, String), RunError> {
    let (Some(parent), Some(id)) = (dir.parent(), dir.file_name().and_then(|n| n.to_str())) else {
        return Err(fatal(format!(
            "checkpoint {}: needs a store directory and a UTF-8 id",
            dir.display()
        )));
    };
    Ok((Store::open(parent).map_err(fatal)?, id.to_string()))
}

/// The checkpoint a fine-tuned job starts from (`ModelPlan::init_from`), verified.
struct Init {
    dir: PathBuf,
    loaded: joyra_checkpoint::Loaded,
    inherited: data::Inherited,
    /// `"EMA"` or `"raw"`: which weights the first stage starts from.
    weights: &'static str,
}

fn init_checkpoint(dir: &Path) -> Result<Init, RunError> {
    let what = |e: String| fatal(format!("model.init_from {}: {e}", dir.display()));
    let (store, id) = split_checkpoint(dir).map_err(|e| what(e.to_string()))?;
    let loaded = store.load(&id).map_err(|e| what(e.to_string()))?;
    let text = |name: &str| -> Result<String, RunError> {
        let bytes = loaded
            .extra(name)
            .map_err(|e| what(format!("{name}: {e}")))?;
        String::from_utf8(bytes).map_err(|e| what(format!("{name}: {e}")))
    };
    let inherited = data::Inherited {
        norm_json: text(data::NORM_STATS_FILE)?,
        tokenizers_json: text(data::CHECKPOINT_TOKENIZER_FILE)?,
    };
    let weights = if loaded.optim().get(joyra_checkpoint::EMA_TENSOR).is_ok() {
        "EMA"
    } else {
        "raw"
    };
    Ok(Init {
        dir: dir.to_path_buf(),
        loaded,
        inherited,
        weights,
    })
}

/// Loads the initial checkpoint's weights into `vla`: its moving average where it has one
/// (what its policy export carries), else its raw weights. Every parameter must be there
/// with its shape, but for a keyframes' read-out (`ModelConfig::keyframe_ridge`) that the
/// checkpoint's model did not have, or had of another shape, or whose parameters `refit` names
/// (`ModelPlan::refit`): registered last, it is left unfitted, and the worker fits it before
/// the first step (so a trained policy can gain one, or a new one, without retraining).
fn load_init(init: &Init, vla: &mut Vla, refit: &[String]) -> Result<(), RunError> {
    let what = |e: String| fatal(format!("model.init_from {}: {e}", init.dir.display()));
    let params: Vec<(String, usize)> = vla
        .params()
        .iter()
        .map(|(n, _, d)| (n.to_string(), d.len()))
        .collect();
    // Where the parameters the checkpoint lacks begin in the flat layout, if any, and how
    // many values the checkpoint's own keyframes' read-out has there (one of another target,
    // e.g. toggles where this model reads waypoints, is refitted as a missing one is).
    let (mut offset, mut missing_from, mut replaced) = (0usize, None, 0usize);
    for (name, len) in &params {
        match init.loaded.model().get(name) {
            Ok(t)
                if name.starts_with("expert.keyframe_ridge.")
                    && (refit.iter().any(|p| name.starts_with(p.as_str()))
                        || t.data.len() != *len
                        || missing_from.is_some()) =>
            {
                missing_from.get_or_insert(offset);
                replaced += t.data.len();
            }
            Ok(t) => {
                if missing_from.is_some() {
                    return Err(what(format!(
                        "{name} follows a parameter the checkpoint lacks; only a keyframes' \
                         read-out, registered last, may be missing"
                    )));
                }
                vla.params_mut()
                    .load_named(name, t.data)
                    .map_err(|e| what(e.to_string()))?;
            }
            Err(_) if name.starts_with("expert.keyframe_ridge.") => {
                missing_from.get_or_insert(offset);
            }
            Err(e) => return Err(what(e.to_string())),
        }
        offset += len;
    }
    if let Ok(t) = init.loaded.optim().get(joyra_checkpoint::EMA_TENSOR) {
        let flat = vla.params_mut().flat_mut();
        match missing_from {
            Some(n) if t.data.len() == n + replaced => flat[..n].copy_from_slice(&t.data[..n]),
            _ if t.data.len() == flat.len() => flat.copy_from_slice(t.data),
            _ => {
                return Err(what(format!(
                    "EMA weights: {} values for a model of {} ({} without a keyframes' read-out)",
                    t.data.len(),
                    flat.len(),
                    missing_from.unwrap_or(flat.len())
                )))
            }
        }
    }
    Ok(())
}

/// Where this stage starts: a checkpoint of this stage to resume (newest verified of the
/// stage's store or the ordered one, whichever is further), or previous-stage weights.
enum Start {
    Fresh,
    Resume(Store, String),
    Weights(Store, String),
}

fn choose_start(order: &RunStage, store: &Store) -> Result<Start, RunError> {
    let plan = &order.plan;
    let job = order.job.to_string();
    let own = store
        .latest_valid()
        .map_err(fatal)?
        .filter(|(_, l)| l.manifest().job == job && l.manifest().stage == plan.stage)
        .map(|(id, l)| (id.as_str().to_string(), l.manifest().step));
    let ordered = match &order.resume_from {
        Some(dir) => {
            let (s, id) = split_checkpoint(dir)?;
            match s.load(&id) {
                Ok(l) => Some((s, id, l.manifest().stage, l.manifest().step)),
                Err(e) => {
                    tracing::warn!(dir = %dir.display(), error = %e, "the ordered resume point does not verify");
                    None
                }
            }
        }
        None => None,
    };
    match (own, ordered) {
        (Some((id, step)), Some((s, oid, ostage, ostep))) => {
            if ostage == plan.stage && ostep > step {
                Ok(Start::Resume(s, oid))
            } else {
                Ok(Start::Resume(Store::open(store.root()).map_err(fatal)?, id))
            }
        }
        (Some((id, _)), None) => Ok(Start::Resume(Store::open(store.root()).map_err(fatal)?, id)),
        (None, Some((s, oid, ostage, _))) => {
            if ostage == plan.stage {
                Ok(Start::Resume(s, oid))
            } else {
                Ok(Start::Weights(s, oid))
            }
        }
        (None, None) if plan.stage > 1 => {
            // The previous stage's newest verified checkpoint, if the coordinator named none.
            let prev = Store::open(stage_store_dir(plan, &job, plan.stage - 1)).map_err(fatal)?;
            match prev.latest_valid().map_err(fatal)? {
                Some((id, _)) => Ok(Start::Weights(prev, id.as_str().to_string())),
                None => Ok(Start::Fresh),
            }
        }
        (None, None) => Ok(Start::Fresh),
    }
}

/// Commits rank 0's checkpoint with the extras a policy export needs.
#[allow(clippy::too_many_arguments)]
fn commit(
    store: &Store,
    vla: &Vla,
    optim: &AdamW,
    ema: Option<&Ema>,
    sampler: &MixtureSampler,
    order: &RunStage,
    prepared: &Prepared,
    next_step: u64,
    metrics: &BTreeMap<String, f64>,
    parent: Option<String>,
) -> Result<String, RunError> {
    let plan = &order.plan;
    let fields = ManifestFields {
        job: order.job.to_string(),
        stage: plan.stage,
        step: next_step,
        model_config: serde_json::to_value(vla.config()).map_err(fatal)?,
        data_fingerprint: prepared.fingerprint.clone(),
        sampler_state: serde_json::json!({
            "stage_index": 0,
            "next_step": next_step,
            "seed": sampler.seed(),
            "fingerprint": sampler.fingerprint(),
        }),
        rng_state: serde_json::json!({
            "job_seed": plan.seed,
            "noise": "micro_noise_seed(job_seed, 0, step, micro)",
            "adamw_step": optim.step_count(),
        }),
        world_size: order.world_size(),
        metrics: metrics
            .iter()
            .filter(|(_, v)| v.is_finite())
            .map(|(k, v)| (k.clone(), *v))
            .chain(
                metrics
                    .get("total")
                    .filter(|v| v.is_finite())
                    .map(|v| ("loss".to_string(), *v)),
            )
            .collect(),
        parent,
        training_seeds: prepared.training_seeds.pairs(),
    };
    let id = checkpoint_id(plan.stage, next_step);
    let extras: [(&str, &[u8]); 2] = [
        (data::NORM_STATS_FILE, prepared.norm_json.as_bytes()),
        (
            data::CHECKPOINT_TOKENIZER_FILE,
            prepared.tokenizers_json.as_bytes(),
        ),
    ];
    commit_state(store, &id, vla, optim, ema, &fields, &extras)
        .map_err(|e| RunError::Retryable(format!("commit checkpoint {id}: {e}")))?;
    let final_id = checkpoint_id(plan.stage, plan.steps);
    let retention = Retention {
        keep_last: plan.checkpoint.keep_last.max(1) as usize,
        keep_best: (plan.checkpoint.keep_best > 0).then(|| joyra_checkpoint::BestBy {
            metric: plan.checkpoint.best_metric.clone(),
            n: plan.checkpoint.keep_best as usize,
            higher_is_better: false,
        }),
        protect: BTreeSet::from([final_id]),
    };
    if let Err(e) = store.apply_retention(&retention) {
        tracing::warn!(error = %e, "checkpoint retention failed");
    }
    Ok(id)
}

impl ModelRunner {
    fn group_plan(&self, order: &RunStage, n_params: usize) -> Result<GroupPlan, RunError> {
        let hosts = host_indices(&order.peers)?;
        let one_host = hosts.iter().all(|&h| h == 0);
        if hosts.len() > 1 && !one_host && self.session.is_none() {
            return Err(fatal(
                "ranks on several hosts need a zenoh session (ModelRunner::with_session)",
            ));
        }
        Ok(GroupPlan {
            group: ice_group(order),
            rank: order.rank as usize,
            hosts,
            session: self.session.clone(),
            prefix: self.keys.collective(&order.job, order.generation),
            n_params,
            delays: Default::default(),
        })
    }
}

impl StageRunner for ModelRunner {
    fn run_stage(
        &mut self,
        order: &RunStage,
        stop: &AtomicBool,
        report: &mut dyn FnMut(EventKind),
    ) -> Result<PathBuf, RunError> {
        let plan = &order.plan;
        let job = order.job.to_string();
        let base_cfg = model_config(plan)?;
        let sources: Vec<(String, PathBuf)> = plan
            .sources
            .iter()
            .map(|s| (s.name.clone(), s.dir.clone()))
            .collect();
        let stats_from: Vec<String> = plan
            .sources
            .iter()
            .filter(|s| s.stats)
            .map(|s| s.name.clone())
            .collect();
        let init = match &plan.model.init_from {
            Some(dir) => Some(init_checkpoint(dir)?),
            None => None,
        };
        let mut prepared = data::prepare_with(
            &sources,
            &stats_from,
            &order.run_dir,
            &base_cfg,
            init.as_ref().map(|i| &i.inherited),
        )
        .map_err(|e: DataError| fatal(format!("prepare data: {e}")))?;
        if let Some(i) = &init {
            prepared.training_seeds = prepared
                .training_seeds
                .union(&SeedRanges::from_pairs(&i.loaded.manifest().training_seeds));
        }
        let cfg = base_cfg.with_vocab_size(prepared.tokenizers.vocab_size());
        cfg.validate().map_err(fatal)?;
        let sampler = stage_sampler(plan, &prepared)?;
        let loss = stage_loss(plan);
        let examples = DatasetExamples::new(
            &prepared,
            &sampler,
            &cfg,
            StageNeeds {
                fast_targets: matches!(loss, StageLoss::Stage1),
                early_frames: plan.early_frames,
            },
        )
        .map_err(fatal)?;
        let store = Store::open(stage_store_dir(plan, &job, plan.stage)).map_err(fatal)?;
        let mut vla = Vla::new(cfg.clone(), plan.seed).map_err(fatal)?;
        let mut optim = AdamW::new(adamw_config(plan), vla.params().decay_mask());
        let mut ema = if plan.ema_decay > 0.0 {
            Some(Ema::new(plan.ema_decay as f32, vla.params().flat()).map_err(fatal)?)
        } else {
            None
        };
        let mut start_step = 0;
        match choose_start(order, &store)? {
            Start::Fresh => {
                if let (Some(init), 1) = (&init, plan.stage) {
                    load_init(init, &mut vla, &plan.model.refit)?;
                    if let Some(e) = ema.as_mut() {
                        *e = Ema::new(e.decay(), vla.params().flat()).map_err(fatal)?;
                    }
                    tracing::info!(from = %init.dir.display(), weights = init.weights, "fine-tuning from a checkpoint");
                }
            }
            Start::Resume(s, id) => {
                start_step = resume(&s, &id, &mut vla, &mut optim, ema.as_mut(), &sampler)
                    .map_err(train_err)?;
                tracing::info!(id, start_step, "resuming the stage");
            }
            Start::Weights(s, id) => {
                let loaded = s.load(&id).map_err(fatal)?;
                let names: Vec<String> =
                    vla.params().iter().map(|(n, _, _)| n.to_string()).collect();
                for name in names {
                    let t = loaded
                        .model()
                        .get(&name)
                        .map_err(|e| fatal(format!("checkpoint {id}: {e}")))?;
                    vla.params_mut()
                        .load_named(&name, t.data)
                        .map_err(|e| fatal(format!("checkpoint {id}: {e}")))?;
                }
                if let Some(e) = ema.as_mut() {
                    *e = Ema::new(e.decay(), vla.params().flat()).map_err(fatal)?;
                }
                prepared.training_seeds = prepared
                    .training_seeds
                    .union(&SeedRanges::from_pairs(&loaded.manifest().training_seeds));
                tracing::info!(id, "starting from the previous stage's weights");
            }
        }
        // A fixed pixel read-out is fitted once, before the first step of the first stage
        // that has it (later stages and resumed ones load it with the weights).
        let mut progress = |text: String| {
            tracing::info!("{text}");
            report(EventKind::Log { text });
        };
        // … and the keyframes' read-out after it, on episodes' first frames.
        let ridge_sampler =
            pixel_ridge_sampler(plan, &prepared, vla.config().readouts.pixel_ridge.frames)?;
        let fits = [
            (
                crate::pixel_ridge::fit_if_needed as crate::pixel_ridge::FitFn,
                "fitted the pixel ridge read-out",
            ),
            (
                crate::pixel_ridge::fit_keyframes_if_needed,
                "fitted the keyframes' read-out",
            ),
        ];
        for (fit_if_needed, what) in fits {
            let fit = fit_if_needed(
                &mut vla,
                &ridge_sampler,
                &prepared.index,
                &examples,
                &mut progress,
            )
            .map_err(train_err)?;
            if let Some(fit) = fit {
                if let Some(e) = ema.as_mut() {
                    *e = Ema::new(e.decay(), vla.params().flat()).map_err(fatal)?;
                }
                tracing::info!(
                    frames = fit.frames,
                    clusters = ?fit.cluster_sizes,
                    lambdas = ?fit.lambdas,
                    route_accuracy = ?fit.route_accuracy,
                    val_rms_cm = fit.val_rms * 10.0,
                    blind_rms_cm = fit.blind_rms * 10.0,
                    "{what}"
                );
            }
        }
        report(EventKind::Started {
            stage: plan.stage,
            start_step,
        });
        let final_dir = store.dir(&checkpoint_id(plan.stage, plan.steps));
        if start_step >= plan.steps {
            return Ok(final_dir);
        }
        let group = self.group_plan(order, vla.param_count())?;
        let delays = group.delays.clone();
        let world = group.hosts.len();
        let transport = |e: CollectiveError| RunError::Retryable(e.to_string());
        let mut inline;
        let mut thread;
        let mut reducer = if self.overlap {
            thread = CommThread::spawn(move || connect_collective(&group)).map_err(transport)?;
            Reducer::Overlapped(&mut thread)
        } else {
            inline = connect_collective(&group).map_err(transport)?;
            Reducer::Inline(inline.as_mut())
        };
        let mut step_buf = Stepper::new();
        let deadline = Duration::from_millis(order.collective_deadline_ms.max(1));
        let names: Vec<String> = sampler.sources().iter().map(|s| s.name.clone()).collect();
        let rank = order.rank;
        let bar = if self.progress && rank == 0 {
            indicatif::ProgressBar::new(plan.steps)
        } else {
            indicatif::ProgressBar::hidden()
        };
        bar.set_position(start_step);
        let mut parent = None;
        let mut last_losses = BTreeMap::new();
        // This rank's busy time and its partners' message delays of the previous step,
        // gathered with the next step's sums.
        let mut busy_ms = 0.0f32;
        let mut seen: Vec<(f32, f32)> = Vec::new();
        for step in start_step..plan.steps {
            if stop.load(Ordering::Relaxed) {
                bar.finish_and_clear();
                return Err(RunError::Stopped);
            }
            if self.preempt.load(Ordering::Relaxed) {
                bar.finish_and_clear();
                // `step` steps are done; at the cadence rank 0 committed them already.
                let every = plan.checkpoint.every_steps;
                let on_cadence = every > 0 && step % every == 0;
                let text = if step == start_step {
                    format!("preempted before step {step}: nothing new to commit")
                } else if on_cadence {
                    format!("preempted after step {step}: rank 0 committed it at its cadence")
                } else {
                    let id = commit(
                        &store,
                        &vla,
                        &optim,
                        ema.as_ref(),
                        &sampler,
                        order,
                        &prepared,
                        step,
                        &last_losses,
                        parent.take(),
                    )?;
                    report(EventKind::Checkpoint {
                        stage: plan.stage,
                        step,
                        path: store.dir(&id),
                    });
                    format!("preempted after step {step}: committed checkpoint {id}")
                };
                tracing::info!(rank, "{text}");
                report(EventKind::Log { text });
                return Err(RunError::Stopped);
            }
            let ReducedStep {
                outcome: out,
                exposed,
            } = step_buf
                .run(
                    StepCtx {
                        vla: &mut vla,
                        optim: &mut optim,
                        sampler: &sampler,
                        examples: &examples,
                        stage: 0,
                        step,
                        loss: &loss,
                        job_seed: plan.seed,
                        deadline,
                        stop,
                        busy_ms,
                        delays: &seen,
                    },
                    &mut reducer,
                    self.bucket_len,
                )
                .map_err(|e| match e {
                    TrainError::Collective(CollectiveError::Cancelled { .. })
                        if stop.load(Ordering::Relaxed) =>
                    {
                        RunError::Stopped
                    }
                    e => train_err(e),
                })?;
            busy_ms = out.busy_ms();
            seen = delays.take(world);
            if let Some(e) = ema.as_mut() {
                e.update(vla.params().flat()).map_err(fatal)?;
            }
            let losses: BTreeMap<String, f64> = out
                .losses
                .iter()
                .map(|(k, v)| (k.to_string(), *v))
                .collect();
            if losses.values().any(|v| !v.is_finite()) {
                return Err(fatal(format!(
                    "stage {} step {step}: non-finite loss {losses:?}",
                    plan.stage
                )));
            }
            if rank == 0 {
                let counts = sampler.step_counts(0, step).map_err(fatal)?;
                let secs = out.elapsed.as_secs_f64().max(1e-9);
                report(EventKind::Step(StepMetrics {
                    stage: plan.stage,
                    step,
                    losses: losses.clone(),
                    samples_actual: names.iter().cloned().zip(counts.cumulative).collect(),
                    samples_target: names.iter().cloned().zip(counts.target).collect(),
                    grad_norm: f64::from(out.optim.grad_norm),
                    lr: f64::from(out.optim.lr),
                    samples_per_sec: f64::from(plan.global_batch) / secs,
                    comm_fraction: (exposed.as_secs_f64() / secs).min(1.0),
                    world_size: order.world_size(),
                    rank_busy_ms: out.rank_busy_ms.iter().map(|&b| f64::from(b)).collect(),
                    rank_delay_ms: out.rank_delay_ms.iter().map(|&d| f64::from(d)).collect(),
                }));
            }
            let done = step + 1;
            let every = plan.checkpoint.every_steps;
            if rank == 0 && ((every > 0 && done % every == 0) || done == plan.steps) {
                let id = commit(
                    &store,
                    &vla,
                    &optim,
                    ema.as_ref(),
                    &sampler,
                    order,
                    &prepared,
                    done,
                    &losses,
                    parent.take(),
                )?;
                report(EventKind::Checkpoint {
                    stage: plan.stage,
                    step: done,
                    path: store.dir(&id),
                });
                parent = Some(id);
            }
            last_losses = losses;
            bar.inc(1);
        }
        bar.finish_and_clear();
        Ok(final_dir)
    }
}
