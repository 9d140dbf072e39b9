//! One rank's training step: its micro-batches of the global batch, one gradient each,
//! summed with the fixed tree, all-reduced, divided by the global micro-batch count once,
//! then AdamW (which clips the global norm) on the identical reduced gradient.
//!
//! Every rank of a group ends the step with the same parameter bits, and the same bits as
//! one rank running the whole global batch: micro-batch m's gradient depends only on
//! (parameters, micro-batch m, noise seed of m), and the sum is the fixed tree over m.
//! This module must not read files or talk to the coordinator.

use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use joyra_model::batch::Example;
use joyra_model::loss::{LossReport, StageLoss};
use joyra_model::optim::{AdamW, StepStats};
use joyra_model::vla::Vla;
use joyra_sampler::{MixtureSampler, SampleRef};

use crate::collective::tree::TreeAccumulator;
use crate::collective::{Collective, CollectiveError, CommStats};

/// Why training stopped.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum TrainError {
    /// A collective failed (peer lost, timeout): the step did not complete.
    #[error("collective: {0}")]
    Collective(#[from] CollectiveError),
    /// The model refused an input or a buffer.
    #[error("model: {0}")]
    Model(#[from] joyra_model::error::ModelError),
    /// The sampler refused a stage, step or rank.
    #[error("sampler: {0}")]
    Sampler(#[from] joyra_sampler::SamplerError),
    /// A checkpoint could not be written or read.
    #[error("checkpoint: {0}")]
    Checkpoint(#[from] joyra_checkpoint::Error),
    /// A checkpoint does not fit this run.
    #[error("checkpoint {id}: {what}")]
    Resume {
        /// The checkpoint.
        id: String,
        /// What does not fit.
        what: String,
    },
    /// An example could not be produced.
    #[error("example {sample:?}: {what}")]
    Example {
        /// The sample.
        sample: SampleRef,
        /// Why.
        what: String,
    },
    /// The bucketed reduce saw a gradient bucket that backward did not finish exactly once.
    #[error("gradient bucket {bucket}: {what}")]
    Bucket {
        /// The bucket index.
        bucket: usize,
        /// What was wrong.
        what: String,
    },
    /// The stage's micro-batches cannot be split over the group with the fixed tree's bits.
    #[error(
        "stage {stage}: rank {rank} of {world} would take micro-batches [{lo}, {hi}) of {micro}, \
         not an aligned power-of-two block, so its sum would not be a subtree of the fixed tree \
         (micro_batches must be W·2^k)"
    )]
    Layout {
        /// The sampler stage.
        stage: usize,
        /// This rank.
        rank: usize,
        /// The world size.
        world: usize,
        /// The block's first micro-batch.
        lo: usize,
        /// One past its last.
        hi: usize,
        /// The stage's micro-batch count.
        micro: usize,
    },
    /// Writing metrics failed.
    #[error("write {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
}

/// The micro-batches `[lo, hi)` `rank` of `world` takes in `stage`: the whole batch for one
/// rank, otherwise an aligned power-of-two block (a subtree of the fixed tree), or
/// [`TrainError::Layout`].
pub fn rank_block(
    sampler: &MixtureSampler,
    stage: usize,
    rank: usize,
    world: usize,
) -> Result<(usize, usize), TrainError> {
    let (lo, hi) = sampler.micro_batch_range(stage, rank, world)?;
    let size = hi - lo;
    if world > 1 && !(size.is_power_of_two() && lo.is_multiple_of(size)) {
        return Err(TrainError::Layout {
            stage,
            rank,
            world,
            lo,
            hi,
            micro: sampler.stage(stage)?.micro_batches,
        });
    }
    Ok((lo, hi))
}

/// Turns a sampler's [`SampleRef`] into the model's [`Example`] (the loader's job).
pub trait ExampleSource {
    /// The example of `sample`.
    fn example(&self, sample: &SampleRef) -> Result<Example, TrainError>;
}

/// The noise seed of global micro-batch `micro` of `step` in `stage`: independent of the
/// rank that computes it, so W ranks draw the same flow-matching noise as one.
pub fn micro_noise_seed(job_seed: u64, stage: usize, step: u64, micro: usize) -> u64 {
    joyra_sampler::mixture::mix64(
        job_seed
            ^ joyra_sampler::mixture::mix64(((stage as u64) << 56) ^ (step << 16) ^ micro as u64),
    )
}

/// What one rank's step produced.
#[derive(Debug, Clone)]
pub struct StepOutcome {
    /// Global loss terms: each term's mean over the global batch's micro-batches that have it
    /// (`total`, `nll`, `flow`).
    pub losses: Vec<(&'static str, f64)>,
    /// The optimiser's report (learning rate, norm before clipping).
    pub optim: StepStats,
    /// Communication cost of the step.
    pub comm: CommStats,
    /// Wall time of the whole step.
    pub elapsed: Duration,
    /// Every rank's busy time of its previous step (ms; [`StepCtx::busy_ms`]), in rank order.
    pub rank_busy_ms: Vec<f32>,
    /// Every rank's mean message delay as a sender in the previous step (ms; 0 where none was
    /// measured), in rank order.
    pub rank_delay_ms: Vec<f32>,
}

impl StepOutcome {
    /// This step's busy time on this rank (ms): its wall time less the wait for peers.
    pub fn busy_ms(&self) -> f32 {
        self.elapsed.saturating_sub(self.comm.wait).as_secs_f32() * 1000.0
    }
}

/// A stop flag nobody sets: for steps that cannot be cancelled.
pub static NEVER_STOP: AtomicBool = AtomicBool::new(false);

/// What one step of a rank reads and updates, whichever way its gradient is reduced.
pub struct StepCtx<'a> {
    /// The model (its parameters are updated).
    pub vla: &'a mut Vla,
    /// The optimiser (its state is updated).
    pub optim: &'a mut AdamW,
    /// The sampler, which fixes the global batch of (stage, step).
    pub sampler: &'a MixtureSampler,
    /// Turns sample references into examples.
    pub examples: &'a dyn ExampleSource,
    /// The sampler stage.
    pub stage: usize,
    /// The step within the stage.
    pub step: u64,
    /// The stage's loss.
    pub loss: &'a StageLoss,
    /// The job's seed (noise seeds derive from it).
    pub job_seed: u64,
    /// The collective deadline of each reduce.
    pub deadline: Duration,
    /// The rank loop's stop flag: a set flag ends the reduce's waits with
    /// [`CollectiveError::Cancelled`] ([`NEVER_STOP`] for none).
    pub stop: &'a AtomicBool,
    /// This rank's busy time (ms, wall time less the wait for peers) of its previous step,
    /// gathered into every rank's [`StepOutcome::rank_busy_ms`].
    pub busy_ms: f32,
    /// What this rank saw of its partners' messages in its previous step: per sender rank,
    /// (sum of arrival delays in ms, messages) ([`crate::collective::delays`]; empty for
    /// none), gathered into every rank's [`StepOutcome::rank_delay_ms`].
    pub delays: &'a [(f32, f32)],
}

/// The small sums reduced beside the gradient: the five loss sums (total, nll, count(nll),
/// flow, count(flow)); one slot per rank holding that rank's busy time (the others' slots
/// zero, so the sum gathers them exactly); per sender rank the sum of the delays its
/// messages took to arrive, and their count, over every receiver.
pub(crate) fn small_sums(
    busy_ms: f32,
    delays: &[(f32, f32)],
    rank: usize,
    world: usize,
) -> Vec<f32> {
    let mut sums = vec![0.0f32; LOSS_SUMS + 3 * world];
    sums[LOSS_SUMS + rank] = busy_ms;
    for (p, &(sum, n)) in delays.iter().enumerate().take(world) {
        sums[LOSS_SUMS + world + p] = sum;
        sums[LOSS_SUMS + 2 * world + p] = n;
    }
    sums
}

/// The per-rank timings at the tail of reduced [`small_sums`]: each rank's busy time, and
/// each rank's mean message delay as a sender (0 where nothing was measured).
pub(crate) fn rank_timings(sums: &[f32], world: usize) -> (Vec<f32>, Vec<f32>) {
    let t = &sums[LOSS_SUMS..];
    let busy = t[..world].to_vec();
    let delay = (0..world)
        .map(|p| {
            let n = t[2 * world + p];
            if n > 0.0 {
                t[world + p] / n
            } else {
                0.0
            }
        })
        .collect();
    (busy, delay)
}

/// The number of loss sums at the head of [`small_sums`].
pub(crate) const LOSS_SUMS: usize = 5;

/// Reusable buffers of one rank's step.
#[derive(Debug)]
pub struct RankStep {
    grad: Vec<f32>,
    micro_grad: Vec<f32>,
    acc: TreeAccumulator,
}

impl RankStep {
    /// Buffers for a model of `n_params` parameters.
    pub fn new(n_params: usize) -> Self {
        Self {
            grad: vec![0.0; n_params],
            micro_grad: vec![0.0; n_params],
            acc: TreeAccumulator::new(n_params),
        }
    }

    /// The reduced, divided gradient of the last step (identical on every rank).
    pub fn gradient(&self) -> &[f32] {
        &self.grad
    }

    /// Runs `ctx.step` of sampler stage `ctx.stage` as this collective's rank, reducing the
    /// gradient in buckets of `bucket_len` elements. The all-reduce's waits end, with
    /// [`CollectiveError::Cancelled`](crate::collective::CollectiveError::Cancelled) inside
    /// [`TrainError::Collective`], soon after `ctx.stop` is set (the rank loop's stop flag,
    /// set by a coordinator cancel or re-form from another thread).
    pub fn run(
        &mut self,
        ctx: StepCtx<'_>,
        coll: &mut dyn Collective,
        bucket_len: usize,
    ) -> Result<StepOutcome, TrainError> {
        let StepCtx {
            vla,
            optim,
            sampler,
            examples,
            stage,
            step,
            loss,
            job_seed,
            deadline,
            stop,
            busy_ms,
            delays,
        } = ctx;
        let start = Instant::now();
        let (rank, world) = (coll.rank(), coll.world());
        let spec = sampler.stage(stage)?;
        let micro_total = spec.micro_batches;
        let per_micro = spec.batch_size / micro_total;
        let (lo, hi) = rank_block(sampler, stage, rank, world)?;
        let slice = sampler.rank_slice(stage, step, rank, world)?;
        // Loss sums over this rank's micro-batches, then the ranks' busy times.
        let mut sums = small_sums(busy_ms, delays, rank, world);
        for m in lo..hi {
            let refs = &slice[(m - lo) * per_micro..(m - lo + 1) * per_micro];
            let batch: Vec<Example> = refs
                .iter()
                .map(|r| examples.example(r))
                .collect::<Result<_, _>>()?;
            let seed = micro_noise_seed(job_seed, stage, step, m);
            let report: LossReport = vla.loss_and_grad(&batch, loss, seed, &mut self.micro_grad)?;
            self.acc.push(&self.micro_grad)?;
            add_report(&mut sums, &report);
        }
        self.acc.finish_into(&mut self.grad)?;
        coll.set_step(step);
        let mut comm =
            coll.all_reduce_sum_bucketed_cancellable(&mut self.grad, bucket_len, deadline, stop)?;
        let small = coll.all_reduce_sum_cancellable(&mut sums, deadline, stop)?;
        comm.merge(&small);
        let (losses, optim_stats) = apply_reduced(vla, optim, &mut self.grad, &sums, micro_total)?;
        let (rank_busy_ms, rank_delay_ms) = rank_timings(&sums, world);
        Ok(StepOutcome {
            losses,
            optim: optim_stats,
            comm,
            elapsed: start.elapsed(),
            rank_busy_ms,
            rank_delay_ms,
        })
    }
}

/// Each loss term's global mean, by name (`total`, `nll`, `flow`).
pub(crate) type LossTerms = Vec<(&'static str, f64)>;

/// Adds one micro-batch's [`LossReport`] to a rank's loss sums: total, nll, count(nll), flow,
/// count(flow) (the five values reduced beside the gradient).
pub(crate) fn add_report(sums: &mut [f32], report: &LossReport) {
    sums[0] += report.total;
    if let Some(nll) = report.nll {
        sums[1] += nll;
        sums[2] += 1.0;
    }
    if let Some(flow) = report.flow {
        sums[3] += flow;
        sums[4] += 1.0;
    }
}

/// The end of a step once gradient and loss sums are reduced over the group: divide the
/// gradient by the global micro-batch count, AdamW, and each loss term's global mean.
pub(crate) fn apply_reduced(
    vla: &mut Vla,
    optim: &mut AdamW,
    grad: &mut [f32],
    sums: &[f32],
    micro_total: usize,
) -> Result<(LossTerms, StepStats), TrainError> {
    let count = micro_total as f32;
    for g in grad.iter_mut() {
        *g /= count;
    }
    let optim_stats = optim.step(vla.params_mut().flat_mut(), grad)?;
    let mut losses = vec![("total", sums[0] as f64 / micro_total as f64)];
    if sums[2] > 0.0 {
        losses.push(("nll", (sums[1] / sums[2]) as f64));
    }
    if sums[4] > 0.0 {
        losses.push(("flow", (sums[3] / sums[4]) as f64));
    }
    Ok((losses, optim_stats))
}
