//! Bucketed gradient all-reduce overlapped with backward: the step of one rank whose last
//! micro-batch hands each finished gradient bucket to a communication thread while backward
//! goes on ([`OverlapStep`] over a [`CommThread`]).
//!
//! The bits are those of [`crate::rank::RankStep`] (and so of one rank running the whole
//! global batch):
//! - Buckets are fixed, contiguous ranges of the flat parameter buffer, `bucket_len` elements
//!   each (the last may be shorter).
//! - The micro-batches before the last are pushed into [`TreeAccumulator`], the same fixed tree
//!   ([`crate::collective::tree`]) `RankStep` uses. On the last one the model's ready hook
//!   ([`Vla::loss_and_grad_with_values`](joyra_model::vla::Vla::loss_and_grad_with_values)) hands over each parameter's final gradient; the
//!   rank's subtree for that range is finished there ([`TreeAccumulator::finish_range`]: the same
//!   additions, on the same elements, in the same order as [`TreeAccumulator`]'s push and
//!   finish), so no element's bits change.
//! - A bucket whose every element is final is copied into a message and queued on the
//!   communication thread, which runs the collective's `all_reduce_sum` on it. The
//!   cross-rank tree is per element, so reducing a bucket alone gives the bits of reducing the
//!   whole buffer.
//! - Every rank must issue the same collective calls in the same order, but backward finishes
//!   parameters in an order that depends on the micro-batch (a batch without flow examples
//!   has no expert graph): buckets are therefore queued in one fixed order, the highest index
//!   first (the layout is creation order, so the last layers, which backward finishes first),
//!   a finished bucket waiting until those above it are queued. The last of the order,
//!   bucket 0, goes when backward returns, with the small sums appended (the five loss sums
//!   and one busy time per rank: one call fewer).
//!
//! The collectives may not be `Send` (iceoryx2 ports are not): [`CommThread::spawn`] builds
//! the collective inside the thread from a `Send` closure, and the step talks to it through
//! channels. Exposed communication — the step's time blocked on communication, not hidden
//! behind backward — is measured on the step's thread: queueing the buckets plus the wait for
//! the replies after backward ([`OverlapOutcome::exposed`]).
//!
//! A stop flag ([`OverlapStep::run_cancellable`]) cancels the queued calls: the step, waiting
//! for its replies, passes it on to the thread's own flag, which the collective's waits look
//! at ([`Collective::all_reduce_sum_cancellable`]); dropping the thread sets that flag too, so
//! a failed step never waits out the deadline of calls still queued.
//!
//! This module must not decide membership or retry a failed collective: the first error ends
//! the step, and the thread refuses every later step ([`CommThread::is_broken`]).
//!

use std::ops::Range;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use joyra_model::batch::Example;
use joyra_model::loss::LossReport;

use crate::collective::tree::TreeAccumulator;
use crate::collective::{Collective, CollectiveError, CommStats};
use crate::rank::{
    add_report, apply_reduced, micro_noise_seed, rank_timings, small_sums, StepCtx, StepOutcome,
};
use crate::train::TrainError;

/// The default bucket: 4 MB of `f32` gradients.
pub const DEFAULT_BUCKET_BYTES: usize = 4 << 20;

/// [`DEFAULT_BUCKET_BYTES`] in elements.
pub const DEFAULT_BUCKET_LEN: usize = DEFAULT_BUCKET_BYTES / std::mem::size_of::<f32>();

/// How long the step waits for one reply beyond the collective deadline before it calls the
/// communication thread lost (each queued call is bounded by the deadline itself).
const REPLY_SLACK: Duration = Duration::from_secs(5);

/// How often a step waiting for replies looks at its stop flag.
const STOP_POLL: Duration = Duration::from_millis(20);

fn thread_error(op: String, detail: impl Into<String>) -> CollectiveError {
    CollectiveError::Transport {
        transport: "communication thread",
        op,
        detail: detail.into(),
    }
}

/// The fixed bucket layout of a flat buffer: `bucket_len` elements each, the last shorter.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Buckets {
    len: usize,
    bucket_len: usize,
}

impl Buckets {
    /// The buckets of a buffer of `len` elements (`bucket_len` 0 is taken as 1).
    pub fn new(len: usize, bucket_len: usize) -> Self {
        Self {
            len,
            bucket_len: bucket_len.max(1),
        }
    }

    /// The number of buckets.
    pub fn count(&self) -> usize {
        self.len.div_ceil(self.bucket_len)
    }

    /// The elements per bucket (the last may hold fewer).
    pub fn bucket_len(&self) -> usize {
        self.bucket_len
    }

    /// The range of bucket `b` in the flat buffer.
    pub fn range(&self, b: usize) -> Range<usize> {
        let lo = b.saturating_mul(self.bucket_len).min(self.len);
        lo..lo.saturating_add(self.bucket_len).min(self.len)
    }

    /// The `k`-th bucket of the order every rank queues them in: the highest index first.
    pub fn queued(&self, k: usize) -> usize {
        self.count() - 1 - k
    }
}

/// What the step tells an observer while it runs (tests record these to check overlap).
#[derive(Debug, Clone, PartialEq, Eq)]
#[non_exhaustive]
pub enum StepEvent {
    /// Bucket `bucket` (its `range` of the flat buffer) was queued on the communication
    /// thread: during the backward of the step's last micro-batch, or (bucket 0, with the
    /// loss sums) just after it.
    BucketQueued {
        /// The bucket index.
        bucket: usize,
        /// Its elements.
        range: Range<usize>,
    },
    /// Backward of global micro-batch `micro` returned; `last` for the rank's last one.
    BackwardDone {
        /// The global micro-batch index.
        micro: usize,
        /// Whether it was this rank's last micro-batch of the step.
        last: bool,
    },
}

enum Job {
    Step(u64),
    Reduce {
        id: usize,
        data: Vec<f32>,
        deadline: Duration,
    },
}

struct Done {
    id: usize,
    data: Vec<f32>,
    result: Result<CommStats, CollectiveError>,
}

/// A thread that owns one rank's collective and runs its all-reduce calls in the order they
/// are queued (see the module docs). Dropping it lets the call in progress end (bounded by
/// its deadline), skips the rest and joins the thread.
pub struct CommThread {
    jobs: Option<mpsc::Sender<Job>>,
    done: mpsc::Receiver<Done>,
    cancel: Arc<AtomicBool>,
    handle: Option<JoinHandle<()>>,
    rank: usize,
    world: usize,
    broken: bool,
}

impl std::fmt::Debug for CommThread {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CommThread")
            .field("rank", &self.rank)
            .field("world", &self.world)
            .field("broken", &self.broken)
            .finish()
    }
}

impl CommThread {
    /// Starts the thread and builds the collective there with `connect` (so that a collective
    /// which is not `Send` never crosses threads); returns once it is connected, or with
    /// `connect`'s error.
    pub fn spawn<F>(connect: F) -> Result<Self, CollectiveError>
    where
        F: FnOnce() -> Result<Box<dyn Collective>, CollectiveError> + Send + 'static,
    {
        let (jobs_tx, jobs_rx) = mpsc::channel::<Job>();
        let (done_tx, done_rx) = mpsc::channel::<Done>();
        let (ready_tx, ready_rx) = mpsc::channel::<Result<(usize, usize), CollectiveError>>();
        let cancel = Arc::new(AtomicBool::new(false));
        let flag = cancel.clone();
        let handle = std::thread::Builder::new()
            .name("joyra-comm".into())
            .spawn(move || {
                let mut coll = match connect() {
                    Ok(c) => c,
                    Err(e) => {
                        let _ = ready_tx.send(Err(e));
                        return;
                    }
                };
                if ready_tx.send(Ok((coll.rank(), coll.world()))).is_err() {
                    return;
                }
                serve(coll.as_mut(), &jobs_rx, &done_tx, &flag);
            })
            .map_err(|e| thread_error("spawn".into(), e.to_string()))?;
        let (rank, world) = match ready_rx.recv() {
            Ok(Ok(rw)) => rw,
            Ok(Err(e)) => {
                let _ = handle.join();
                return Err(e);
            }
            Err(_) => {
                let _ = handle.join();
                return Err(thread_error(
                    "connect".into(),
                    "the thread ended while connecting",
                ));
            }
        };
        Ok(Self {
            jobs: Some(jobs_tx),
            done: done_rx,
            cancel,
            handle: Some(handle),
            rank,
            world,
            broken: false,
        })
    }

    /// [`spawn`](Self::spawn) with a collective that is already connected and `Send`
    /// ([`crate::collective::Local`], test collectives).
    pub fn with<C: Collective + Send + 'static>(coll: C) -> Result<Self, CollectiveError> {
        Self::spawn(move || Ok(Box::new(coll) as Box<dyn Collective>))
    }

    /// This rank.
    pub fn rank(&self) -> usize {
        self.rank
    }

    /// The number of ranks.
    pub fn world(&self) -> usize {
        self.world
    }

    /// Whether a step failed on this thread; a broken thread refuses every later step (its
    /// collective's call sequence no longer matches its peers').
    pub fn is_broken(&self) -> bool {
        self.broken
    }

    fn submit(&mut self, job: Job) -> Result<(), CollectiveError> {
        let sent = match &self.jobs {
            Some(tx) => tx.send(job).is_ok(),
            None => false,
        };
        if sent {
            Ok(())
        } else {
            self.broken = true;
            Err(thread_error("queue".into(), "the thread has ended"))
        }
    }

    /// Cancels the queued and running calls: each ends with [`CollectiveError::Cancelled`]
    /// within a wait slice, and the thread is broken from then on.
    pub fn cancel(&mut self) {
        self.cancel.store(true, Ordering::Relaxed);
        self.broken = true;
    }

    /// The next reply, passing `stop` on to the thread while it waits.
    fn reply(
        &mut self,
        deadline: Duration,
        step: u64,
        stop: &AtomicBool,
    ) -> Result<Done, CollectiveError> {
        let until = Instant::now() + deadline + REPLY_SLACK;
        loop {
            if stop.load(Ordering::Relaxed) && !self.cancel.load(Ordering::Relaxed) {
                self.cancel();
            }
            let slice = until
                .saturating_duration_since(Instant::now())
                .min(STOP_POLL);
            match self.done.recv_timeout(slice) {
                Ok(d) => return Ok(d),
                Err(mpsc::RecvTimeoutError::Timeout) if Instant::now() < until => continue,
                Err(e) => {
                    self.broken = true;
                    return Err(thread_error(
                        format!("reply at step {step}"),
                        match e {
                            mpsc::RecvTimeoutError::Timeout => "no reply within the deadline",
                            mpsc::RecvTimeoutError::Disconnected => "the thread has ended",
                        },
                    ));
                }
            }
        }
    }
}

/// The thread's loop: run the queued calls in order until the queue closes.
fn serve(
    coll: &mut dyn Collective,
    jobs: &mpsc::Receiver<Job>,
    done: &mpsc::Sender<Done>,
    cancel: &AtomicBool,
) {
    let mut failed: Option<String> = None;
    while let Ok(job) = jobs.recv() {
        match job {
            Job::Step(step) => coll.set_step(step),
            Job::Reduce {
                id,
                mut data,
                deadline,
            } => {
                let result = match &failed {
                    Some(first) => Err(thread_error(
                        format!("call {id}"),
                        format!("an earlier call failed: {first}"),
                    )),
                    None => coll.all_reduce_sum_cancellable(&mut data, deadline, cancel),
                };
                if let Err(e) = &result {
                    failed.get_or_insert_with(|| e.to_string());
                }
                if done.send(Done { id, data, result }).is_err() {
                    return;
                }
            }
        }
    }
}

impl Drop for CommThread {
    fn drop(&mut self) {
        self.cancel.store(true, Ordering::Relaxed);
        self.jobs = None;
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

/// What one overlapped step produced.
#[derive(Debug, Clone)]
pub struct OverlapOutcome {
    /// Losses, optimiser report, the collective calls' merged cost (`comm.elapsed` is the
    /// communication thread's busy time) and the step's wall time.
    pub step: StepOutcome,
    /// Communication time NOT hidden behind backward, measured on the step's thread: copying
    /// and queueing the buckets, and waiting for the replies after backward returned.
    pub exposed: Duration,
    /// The number of gradient buckets reduced.
    pub buckets: usize,
}

/// Reusable buffers of one rank's overlapped step (see the module docs).
#[derive(Debug)]
pub struct OverlapStep {
    grad: Vec<f32>,
    micro_grad: Vec<f32>,
    tree: TreeAccumulator,
    buckets: Buckets,
    remaining: Vec<usize>,
    pool: Vec<Vec<f32>>,
}

impl OverlapStep {
    /// Buffers for a model of `n_params` parameters, reduced in buckets of `bucket_len`
    /// elements (0 is taken as 1).
    pub fn new(n_params: usize, bucket_len: usize) -> Self {
        let buckets = Buckets::new(n_params, bucket_len);
        Self {
            grad: vec![0.0; n_params],
            micro_grad: vec![0.0; n_params],
            tree: TreeAccumulator::new(n_params),
            buckets,
            remaining: vec![0; buckets.count()],
            pool: Vec::new(),
        }
    }

    /// The bucket layout.
    pub fn buckets(&self) -> Buckets {
        self.buckets
    }

    /// The reduced, divided gradient of the last step (identical on every rank).
    pub fn gradient(&self) -> &[f32] {
        &self.grad
    }

    /// Runs `ctx.step` of sampler stage `ctx.stage` as `comm`'s rank, telling `observe`
    /// what happens. The reduce ends, with [`CollectiveError::Cancelled`] inside
    /// [`TrainError::Collective`], soon after `ctx.stop` is set (the rank loop's stop flag,
    /// set by a coordinator cancel or re-form from another thread); the thread is broken then.
    pub fn run(
        &mut self,
        ctx: StepCtx<'_>,
        comm: &mut CommThread,
        observe: &mut dyn FnMut(StepEvent),
    ) -> Result<OverlapOutcome, TrainError> {
        if comm.broken {
            return Err(TrainError::Collective(thread_error(
                format!("step {}", ctx.step),
                "an earlier step failed on this communication thread",
            )));
        }
        let result = self.run_inner(ctx, comm, observe);
        if result.is_err() {
            // The queued calls no longer match the peers': no later step may use the thread.
            comm.broken = true;
        }
        self.tree.reset();
        result
    }

    fn run_inner(
        &mut self,
        ctx: StepCtx<'_>,
        comm: &mut CommThread,
        observe: &mut dyn FnMut(StepEvent),
    ) -> Result<OverlapOutcome, TrainError> {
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
        let (rank, world) = (comm.rank(), comm.world());
        let spec = sampler.stage(stage)?;
        let micro_total = spec.micro_batches;
        let per_micro = spec.batch_size / micro_total;
        let (lo, hi) = crate::rank::rank_block(sampler, stage, rank, world)?;
        if hi <= lo {
            return Err(TrainError::Collective(CollectiveError::NoLeaves));
        }
        let slice = sampler.rank_slice(stage, step, rank, world)?;
        let n = self.grad.len();
        if vla.param_count() != n {
            return Err(TrainError::Model(
                joyra_model::error::ModelError::BufferLen {
                    what: "overlapped step gradient buffer",
                    expected: vla.param_count(),
                    got: n,
                },
            ));
        }
        comm.submit(Job::Step(step))?;
        let buckets = self.buckets;
        let n_buckets = buckets.count();
        for (b, r) in self.remaining.iter_mut().enumerate() {
            *r = buckets.range(b).len();
        }
        let mut exposed = Duration::ZERO;
        let mut queued = 0usize;
        // Loss sums over this rank's micro-batches, then the ranks' busy times.
        let mut sums = small_sums(busy_ms, delays, rank, world);
        for m in lo..hi {
            let refs = &slice[(m - lo) * per_micro..(m - lo + 1) * per_micro];
            let batch: Vec<Example> = refs
                .iter()
                .map(|r| examples.example(r))
                .collect::<Result<_, _>>()?;
            let seed = micro_noise_seed(job_seed, stage, step, m);
            let last = m + 1 == hi;
            let report: LossReport = if !last {
                let r = vla.loss_and_grad(&batch, loss, seed, &mut self.micro_grad)?;
                self.tree.push(&self.micro_grad)?;
                r
            } else {
                let Self {
                    grad,
                    micro_grad,
                    tree,
                    remaining,
                    pool,
                    ..
                } = self;
                let mut failure: Option<TrainError> = None;
                let mut hook = |r: Range<usize>, values: &[f32]| {
                    if failure.is_some() || r.is_empty() {
                        return;
                    }
                    if let Err(e) = tree.finish_range(r.clone(), values, &mut grad[r.clone()]) {
                        failure = Some(e.into());
                        return;
                    }
                    let bl = buckets.bucket_len();
                    let first = r.start / bl;
                    let touched = remaining
                        .iter_mut()
                        .enumerate()
                        .take(r.end.div_ceil(bl))
                        .skip(first);
                    for (b, rem) in touched {
                        let br = buckets.range(b);
                        let overlap = br.end.min(r.end) - br.start.max(r.start);
                        match rem.checked_sub(overlap) {
                            Some(left) => *rem = left,
                            None => {
                                failure = Some(TrainError::Bucket {
                                    bucket: b,
                                    what: format!("range {r:?} was reported twice"),
                                });
                                return;
                            }
                        }
                    }
                    // The last bucket of the order waits for backward to return: it carries
                    // the loss sums (one call fewer).
                    while queued + 1 < n_buckets && remaining[buckets.queued(queued)] == 0 {
                        let t = Instant::now();
                        let b = buckets.queued(queued);
                        let br = buckets.range(b);
                        let mut data = pool.pop().unwrap_or_default();
                        data.clear();
                        data.extend_from_slice(&grad[br.clone()]);
                        if let Err(e) = comm.submit(Job::Reduce {
                            id: b,
                            data,
                            deadline,
                        }) {
                            failure = Some(e.into());
                            return;
                        }
                        exposed += t.elapsed();
                        queued += 1;
                        observe(StepEvent::BucketQueued {
                            bucket: b,
                            range: br,
                        });
                    }
                };
                let r = vla.loss_and_grad_with_values(&batch, loss, seed, micro_grad, &mut hook)?;
                if let Some(e) = failure {
                    return Err(e);
                }
                r
            };
            observe(StepEvent::BackwardDone { micro: m, last });
            add_report(&mut sums, &report);
        }
        // Bucket 0 (the last of the order) goes now, with the small sums appended: the
        // tree is per element, so neither its gradient nor the sums change bits.
        if queued + 1 != n_buckets.max(1) || self.remaining.first().is_some_and(|&r| r > 0) {
            let b = if queued + 1 < n_buckets {
                buckets.queued(queued)
            } else {
                0
            };
            return Err(TrainError::Bucket {
                bucket: b,
                what: format!(
                    "backward left {} of its {} elements unreported",
                    self.remaining.get(b).copied().unwrap_or(0),
                    buckets.range(b).len()
                ),
            });
        }
        let wait = Instant::now();
        let last = buckets.range(0);
        let mut data = self.pool.pop().unwrap_or_default();
        data.clear();
        data.extend_from_slice(&self.grad[last.clone()]);
        data.extend_from_slice(&sums);
        comm.submit(Job::Reduce {
            id: 0,
            data,
            deadline,
        })?;
        observe(StepEvent::BucketQueued {
            bucket: 0,
            range: last,
        });
        let mut stats = CommStats::default();
        for _ in 0..n_buckets.max(1) {
            let done = comm.reply(deadline, step, stop)?;
            stats.merge(&done.result?);
            let br = buckets.range(done.id);
            let tail = if done.id == 0 { sums.len() } else { 0 };
            if done.data.len() != br.len() + tail {
                return Err(TrainError::Collective(CollectiveError::Length {
                    what: "reduced bucket",
                    index: done.id,
                    expected: br.len() + tail,
                    got: done.data.len(),
                }));
            }
            let (g, s) = done.data.split_at(br.len());
            self.grad[br].copy_from_slice(g);
            if tail > 0 {
                sums.copy_from_slice(s);
            }
            self.pool.push(done.data);
        }
        exposed += wait.elapsed();
        let (losses, optim_stats) = apply_reduced(vla, optim, &mut self.grad, &sums, micro_total)?;
        let (rank_busy_ms, rank_delay_ms) = rank_timings(&sums, world);
        Ok(OverlapOutcome {
            step: StepOutcome {
                losses,
                optim: optim_stats,
                comm: stats,
                elapsed: start.elapsed(),
                rank_busy_ms,
                rank_delay_ms,
            },
            exposed,
            buckets: n_buckets,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::collective::tree::{synthetic_leaf, TreeAccumulator};
    use crate::collective::Local;

    #[test]
    fn ranged_finish_equals_the_accumulator_bit_for_bit() {
        let len = 301;
        for leaves in 1..=9u64 {
            let data: Vec<Vec<f32>> = (0..leaves).map(|i| synthetic_leaf(5, i, len)).collect();
            let mut acc = TreeAccumulator::new(len);
            for d in &data {
                acc.push(d).expect("length");
            }
            let mut want = vec![0.0; len];
            acc.finish_into(&mut want).expect("leaves");
            let mut tree = TreeAccumulator::new(len);
            for d in &data[..data.len() - 1] {
                tree.push(d).expect("length");
            }
            let last = &data[data.len() - 1];
            let mut got = vec![0.0; len];
            // Ranges out of order and of odd sizes, as backward hands them over.
            for r in [200..301, 0..1, 1..57, 57..200] {
                tree.finish_range(r.clone(), &last[r.clone()], &mut got[r])
                    .expect("range");
            }
            assert!(
                got.iter()
                    .zip(&want)
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
                "{leaves} leaves"
            );
            tree.reset();
            assert_eq!(tree.leaves(), 0);
        }
    }

    #[test]
    fn bad_ranges_are_errors_not_panics() {
        let tree = TreeAccumulator::new(10);
        let mut out = [0.0; 4];
        assert!(tree.finish_range(8..12, &[0.0; 4], &mut out).is_err());
        assert!(tree.finish_range(0..4, &[0.0; 3], &mut out).is_err());
    }

    #[test]
    fn buckets_cover_the_buffer_highest_first() {
        let b = Buckets::new(10, 4);
        assert_eq!(b.count(), 3);
        assert_eq!(
            (0..3).map(|k| b.range(b.queued(k))).collect::<Vec<_>>(),
            vec![8..10, 4..8, 0..4]
        );
        assert_eq!(Buckets::new(10, 0).count(), 10);
        assert_eq!(Buckets::new(10, 100).count(), 1);
    }

    #[test]
    fn a_failed_connect_is_returned_by_spawn() {
        let r = CommThread::spawn(|| Err(CollectiveError::NoLeaves));
        assert!(matches!(r, Err(CollectiveError::NoLeaves)));
        let t = CommThread::with(Local).expect("local");
        assert_eq!((t.rank(), t.world()), (0, 1));
        assert!(!t.is_broken());
    }
}
