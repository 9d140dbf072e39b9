//! The MixtureSampler: per-source, per-stage data ratios **enforced**, not held in expectation.
//!
//! A stage's mixture gives each source a non-negative weight, constant or a piecewise-linear
//! schedule over the stage's steps. At step `t` source `i` has share `p_i(t) = w_i(t) / Σ_j w_j(t)`
//! and its cumulative target is `T_i(t) = Σ_{k≤t} B·p_i(k)`. Every step takes an integer count
//! from each source so that its cumulative count `C_i(t)` stays within one sample of `T_i(t)`:
//! the step first computes the largest-remainder apportionment of `B·(t+1)` on the cumulative
//! targets, then takes `max(0, LR_i − C_i(t−1))` from each source and, if that overshoots `B`
//! (only when a weight falls quickly), takes the excess back from the sources furthest ahead of
//! their targets (ties: lower source index). The carried rounding is what keeps the bound.
//!
//! Within a source, the `k`-th sample ever drawn is at position `k mod n` of epoch `k / n` of a
//! seeded pseudo-random permutation of `[0, n)` (a 4-round Feistel network over the next even
//! power of two, cycle-walking back into range): O(1) memory, every sample once per epoch.
//! The global batch is the concatenation of the sources' draws, shuffled by another Feistel
//! permutation keyed by (seed, stage, step). It is a pure function of (seed, stage, step):
//! counts are replayed from a checkpoint of the sampler state kept every [`CHECKPOINT_EVERY`]
//! steps (computed at construction), so a random step costs O(S·64 + B).
//!
//! **Policies.** A `repeat` source starts a new epoch (a fresh permutation) when it runs out. A
//! `stop` source is drawn at most `n` times in a stage: when it runs out its weight is 0 from
//! then on and its share is redistributed to the remaining sources in proportion to their own
//! weights (renormalisation); its target is frozen at its final count, and the fraction of a
//! sample by which target and count differed is handed to the other sources the same way, so
//! targets still sum to the samples drawn. A step whose sources are all exhausted is an error.
//! Everything stays a function of (seed, stage, step).
//!
//! Rank `r` of `W` takes micro-batches `[r·M/W, (r+1)·M/W)` of the `M` fixed micro-batches of
//! the global batch: ranks never overlap, their union is the global batch, and it does not
//! depend on `W`. [`MixtureSampler::fingerprint`] digests the seed, the sources (names, sizes,
//! policies, data fingerprints) and the stages, and [`MixtureSampler::check_resume`] refuses a
//! resume whose saved fingerprint differs.
//!
//! This module must not touch files: it maps (seed, stage, step) to sample references.

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;

mod permutation;
pub use permutation::{mix64, Permutation};

/// The sampler state is checkpointed every this many steps at construction.
pub const CHECKPOINT_EVERY: u64 = 64;

/// What a source does when it has given every sample once.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ExhaustPolicy {
    /// Start another epoch with a fresh permutation.
    #[default]
    Repeat,
    /// Stop drawing from this source for the rest of the stage; its share is redistributed.
    Stop,
}

/// One data source the sampler draws from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SourceSpec {
    /// Name used by stage mixtures (e.g. `web`, `sim`).
    pub name: String,
    /// Number of samples in the source.
    pub len: u64,
    /// What happens when it runs out.
    #[serde(default)]
    pub policy: ExhaustPolicy,
    /// A digest of the source's data (e.g. from the dataset index), checked on resume.
    #[serde(default)]
    pub fingerprint: String,
}

/// A source's weight within a stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Weight {
    /// The same weight at every step.
    Constant(f64),
    /// Piecewise-linear knots `(step, weight)`, steps strictly increasing and inside the stage;
    /// constant before the first and after the last knot.
    Schedule(Vec<(u64, f64)>),
}

impl Weight {
    /// The weight at `step`.
    pub fn at(&self, step: u64) -> f64 {
        match self {
            Weight::Constant(w) => *w,
            Weight::Schedule(knots) => {
                let Some(first) = knots.first() else {
                    return 0.0;
                };
                if step <= first.0 {
                    return first.1;
                }
                for pair in knots.windows(2) {
                    let ((s0, w0), (s1, w1)) = (pair[0], pair[1]);
                    if step <= s1 {
                        let f = (step - s0) as f64 / (s1 - s0) as f64;
                        return w0 + (w1 - w0) * f;
                    }
                }
                knots.last().map(|k| k.1).unwrap_or(0.0)
            }
        }
    }

    fn knot_steps(&self) -> Vec<u64> {
        match self {
            Weight::Constant(_) => vec![],
            Weight::Schedule(k) => k.iter().map(|k| k.0).collect(),
        }
    }
}

/// One stage's mixture.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StageMixture {
    /// Stage name (`stage1`, ...), for messages.
    pub name: String,
    /// Number of steps of the stage.
    pub steps: u64,
    /// Global batch size B.
    pub batch_size: usize,
    /// Number M of fixed micro-batches the global batch is split into (must divide B).
    pub micro_batches: usize,
    /// Weight per source name; sources not named have weight 0 in this stage.
    pub weights: BTreeMap<String, Weight>,
}

/// One sample chosen by the sampler.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct SampleRef {
    /// Index into the sampler's sources.
    pub source: u16,
    /// Sample index within the source, `0..len`.
    pub index: u64,
    /// Which epoch of that source it was drawn in.
    pub epoch: u64,
}

/// Errors of building or querying a sampler; each names the stage, source or step.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum SamplerError {
    /// A mixture names a source the sampler does not have.
    #[error("stage {stage:?}: unknown source {source_name:?}")]
    UnknownSource {
        /// The stage.
        stage: String,
        /// The name.
        source_name: String,
    },
    /// A weight is negative or not finite.
    #[error("stage {stage:?}: source {source_name:?}: weight {weight} at step {step} is negative or not finite")]
    BadWeight {
        /// The stage.
        stage: String,
        /// The source.
        source_name: String,
        /// The step of the knot (0 for a constant).
        step: u64,
        /// The value.
        weight: f64,
    },
    /// At some step every weight is zero.
    #[error("stage {stage:?}: all weights are zero at step {step}")]
    AllZero {
        /// The stage.
        stage: String,
        /// The step.
        step: u64,
    },
    /// A schedule knot lies outside the stage or knots are not increasing.
    #[error("stage {stage:?}: source {source_name:?}: {what}")]
    BadSchedule {
        /// The stage.
        stage: String,
        /// The source.
        source_name: String,
        /// What is wrong.
        what: String,
    },
    /// A stage's shape is invalid (zero steps or batch, M not dividing B, ...).
    #[error("stage {stage:?}: {what}")]
    BadStage {
        /// The stage.
        stage: String,
        /// What is wrong.
        what: String,
    },
    /// Two sources share a name, or there are too many.
    #[error("sources: {0}")]
    BadSources(String),
    /// A stage index beyond the configured stages.
    #[error("no stage #{0}")]
    NoStage(usize),
    /// A step beyond the stage.
    #[error("stage {stage:?}: step {step} is past its {steps} steps")]
    StepOutOfRange {
        /// The stage.
        stage: String,
        /// The step asked for.
        step: u64,
        /// The stage's length.
        steps: u64,
    },
    /// Every source with weight has stopped.
    #[error(
        "stage {stage:?}: step {step}: every weighted source is exhausted (all 'stop' policy)"
    )]
    Exhausted {
        /// The stage.
        stage: String,
        /// The step.
        step: u64,
    },
    /// A rank/world pair that cannot be served.
    #[error("rank {rank} of world {world}: {what}")]
    BadRank {
        /// The rank.
        rank: usize,
        /// The world size.
        world: usize,
        /// What is wrong.
        what: String,
    },
    /// The fingerprint saved with a checkpoint differs from this sampler's.
    #[error("sampler fingerprint changed since the checkpoint (saved {saved}, now {now}): the data or mixture changed")]
    FingerprintMismatch {
        /// The saved one.
        saved: String,
        /// This sampler's.
        now: String,
    },
}

/// The sampler state after a step: cumulative counts and targets per source.
#[derive(Debug, Clone, PartialEq)]
struct State {
    cum: Vec<u64>,
    target: Vec<f64>,
    stopped: Vec<bool>,
}

#[derive(Debug, Clone)]
struct Stage {
    spec: StageMixture,
    /// Weight per sampler source (None: not in this stage).
    weights: Vec<Option<Weight>>,
    /// `checkpoints[j]` is the state before step `j * CHECKPOINT_EVERY`.
    checkpoints: Vec<State>,
}

/// The mixture sampler; see the module docs.
#[derive(Debug, Clone)]
pub struct MixtureSampler {
    seed: u64,
    sources: Vec<SourceSpec>,
    stages: Vec<Stage>,
    fingerprint: String,
}

impl MixtureSampler {
    /// Validate the mixtures and precompute the per-stage checkpoints.
    pub fn new(
        seed: u64,
        sources: Vec<SourceSpec>,
        stages: Vec<StageMixture>,
    ) -> Result<MixtureSampler, SamplerError> {
        if sources.len() > u16::MAX as usize {
            return Err(SamplerError::BadSources(format!(
                "{} sources, at most {}",
                sources.len(),
                u16::MAX
            )));
        }
        let mut names = BTreeMap::new();
        for (i, s) in sources.iter().enumerate() {
            if names.insert(s.name.clone(), i).is_some() {
                return Err(SamplerError::BadSources(format!(
                    "source {:?} listed twice",
                    s.name
                )));
            }
        }
        let mut built = Vec::with_capacity(stages.len());
        for spec in stages {
            built.push(build_stage(&sources, &names, spec)?);
        }
        let mut h = Sha256::new();
        h.update(seed.to_le_bytes());
        // Serialising plain specs cannot fail.
        h.update(serde_json::to_vec(&sources).expect("source specs serialise"));
        for st in &built {
            h.update(serde_json::to_vec(&st.spec).expect("stage specs serialise"));
        }
        let fingerprint = hex::encode(h.finalize());
        let mut sampler = MixtureSampler {
            seed,
            sources,
            stages: built,
            fingerprint,
        };
        for si in 0..sampler.stages.len() {
            sampler.precompute(si)?;
        }
        Ok(sampler)
    }

    /// The sources, in index order (`SampleRef::source` indexes this).
    pub fn sources(&self) -> &[SourceSpec] {
        &self.sources
    }

    /// The stage mixtures.
    pub fn stage(&self, stage: usize) -> Result<&StageMixture, SamplerError> {
        self.stages
            .get(stage)
            .map(|s| &s.spec)
            .ok_or(SamplerError::NoStage(stage))
    }

    /// Number of stages.
    pub fn num_stages(&self) -> usize {
        self.stages.len()
    }

    /// The seed.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// Hex sha256 of seed, sources and stages: save it with a checkpoint.
    pub fn fingerprint(&self) -> &str {
        &self.fingerprint
    }

    /// Refuse to resume when the saved fingerprint differs from this sampler's.
    pub fn check_resume(&self, saved: &str) -> Result<(), SamplerError> {
        if saved == self.fingerprint {
            Ok(())
        } else {
            Err(SamplerError::FingerprintMismatch {
                saved: saved.to_string(),
                now: self.fingerprint.clone(),
            })
        }
    }

    fn precompute(&mut self, si: usize) -> Result<(), SamplerError> {
        let n = self.sources.len();
        let mut state = State {
            cum: vec![0; n],
            target: vec![0.0; n],
            stopped: vec![false; n],
        };
        let steps = self.stages[si].spec.steps;
        let mut checkpoints = Vec::with_capacity((steps / CHECKPOINT_EVERY + 1) as usize);
        let mut counts = vec![0u64; n];
        for t in 0..steps {
            if t % CHECKPOINT_EVERY == 0 {
                checkpoints.push(state.clone());
            }
            self.advance(si, &mut state, t, &mut counts)?;
        }
        self.stages[si].checkpoints = checkpoints;
        Ok(())
    }

    /// One step of the apportionment: fills `counts`, updates `state`.
    // Several per-source arrays are indexed together; index loops read clearest.
    #[allow(clippy::needless_range_loop)]
    fn advance(
        &self,
        si: usize,
        state: &mut State,
        t: u64,
        counts: &mut [u64],
    ) -> Result<(), SamplerError> {
        let stage = &self.stages[si];
        let b = stage.spec.batch_size as u64;
        let n = self.sources.len();
        // Weights of the sources still drawing.
        let mut w = vec![0.0f64; n];
        let mut total_w = 0.0;
        for i in 0..n {
            if state.stopped[i] || self.sources[i].len == 0 {
                continue;
            }
            if let Some(weight) = &stage.weights[i] {
                w[i] = weight.at(t);
                total_w += w[i];
            }
        }
        if total_w <= 0.0 {
            return Err(SamplerError::Exhausted {
                stage: stage.spec.name.clone(),
                step: t,
            });
        }
        for i in 0..n {
            if w[i] > 0.0 {
                state.target[i] += b as f64 * (w[i] / total_w);
            }
        }
        // Largest-remainder apportionment of the cumulative total on the cumulative targets.
        let total: u64 = state.cum.iter().sum::<u64>() + b;
        let mut lr: Vec<u64> = state
            .target
            .iter()
            .map(|&x| x.max(0.0).floor() as u64)
            .collect();
        let assigned: u64 = lr.iter().sum();
        let extra = total.saturating_sub(assigned);
        if extra > 0 {
            let mut order: Vec<usize> = (0..n)
                .filter(|&i| w[i] > 0.0 || state.target[i] > state.cum[i] as f64)
                .collect();
            order.sort_by(|&a, &c| {
                let fa = state.target[a] - state.target[a].floor();
                let fc = state.target[c] - state.target[c].floor();
                fc.total_cmp(&fa).then(a.cmp(&c))
            });
            for &i in order.iter().cycle().take(extra as usize) {
                lr[i] += 1;
            }
        }
        let mut sum = 0u64;
        for i in 0..n {
            let mut c = lr[i].saturating_sub(state.cum[i]);
            if w[i] == 0.0 {
                c = 0;
            }
            if self.sources[i].policy == ExhaustPolicy::Stop {
                c = c.min(self.sources[i].len - state.cum[i]);
            }
            counts[i] = c;
            sum += c;
        }
        // Overshoot: take back from the sources furthest ahead of their targets.
        while sum > b {
            let i = (0..n)
                .filter(|&i| counts[i] > 0)
                .max_by(|&a, &c| {
                    let da = (state.cum[a] + counts[a]) as f64 - state.target[a];
                    let dc = (state.cum[c] + counts[c]) as f64 - state.target[c];
                    da.total_cmp(&dc).then(c.cmp(&a))
                })
                .expect("sum > b > 0 means some count is positive");
            counts[i] -= 1;
            sum -= 1;
        }
        // Undershoot (a stopping source was capped): give to those furthest behind.
        while sum < b {
            let pick = (0..n)
                .filter(|&i| {
                    w[i] > 0.0
                        && (self.sources[i].policy == ExhaustPolicy::Repeat
                            || state.cum[i] + counts[i] < self.sources[i].len)
                })
                .min_by(|&a, &c| {
                    let da = (state.cum[a] + counts[a]) as f64 - state.target[a];
                    let dc = (state.cum[c] + counts[c]) as f64 - state.target[c];
                    da.total_cmp(&dc).then(a.cmp(&c))
                });
            let Some(i) = pick else {
                return Err(SamplerError::Exhausted {
                    stage: stage.spec.name.clone(),
                    step: t,
                });
            };
            counts[i] += 1;
            sum += 1;
        }
        for i in 0..n {
            state.cum[i] += counts[i];
        }
        // Sources that just ran out stop; their target freezes at their count and the
        // difference goes to the others in proportion to their weights.
        for i in 0..n {
            if self.sources[i].policy == ExhaustPolicy::Stop
                && !state.stopped[i]
                && state.cum[i] >= self.sources[i].len
                && w[i] > 0.0
            {
                state.stopped[i] = true;
                let delta = state.target[i] - state.cum[i] as f64;
                state.target[i] = state.cum[i] as f64;
                let rest: f64 = (0..n)
                    .filter(|&j| j != i && !state.stopped[j])
                    .map(|j| w[j])
                    .sum();
                if rest > 0.0 {
                    for j in 0..n {
                        if j != i && !state.stopped[j] && w[j] > 0.0 {
                            state.target[j] += delta * w[j] / rest;
                        }
                    }
                }
            }
        }
        Ok(())
    }

    fn state_before(&self, si: usize, step: u64) -> Result<(State, Vec<u64>), SamplerError> {
        let stage = self.stages.get(si).ok_or(SamplerError::NoStage(si))?;
        if step >= stage.spec.steps {
            return Err(SamplerError::StepOutOfRange {
                stage: stage.spec.name.clone(),
                step,
                steps: stage.spec.steps,
            });
        }
        let j = (step / CHECKPOINT_EVERY) as usize;
        let mut state = stage.checkpoints[j].clone();
        let mut counts = vec![0u64; self.sources.len()];
        for t in j as u64 * CHECKPOINT_EVERY..step {
            self.advance(si, &mut state, t, &mut counts)?;
        }
        Ok((state, counts))
    }

    /// Per-source counts taken at `step`, and the cumulative counts and targets after it.
    pub fn step_counts(&self, stage: usize, step: u64) -> Result<StepCounts, SamplerError> {
        let (mut state, mut counts) = self.state_before(stage, step)?;
        self.advance(stage, &mut state, step, &mut counts)?;
        Ok(StepCounts {
            counts,
            cumulative: state.cum,
            target: state.target,
        })
    }

    /// The global batch of `step` of `stage`: a pure function of (seed, stage, step).
    pub fn global_batch(&self, stage: usize, step: u64) -> Result<Vec<SampleRef>, SamplerError> {
        let (mut state, mut counts) = self.state_before(stage, step)?;
        let before = state.cum.clone();
        self.advance(stage, &mut state, step, &mut counts)?;
        Ok(self.compose(stage, step, &before, &counts))
    }

    fn compose(&self, stage: usize, step: u64, before: &[u64], counts: &[u64]) -> Vec<SampleRef> {
        let b: u64 = counts.iter().sum();
        let mut drawn = Vec::with_capacity(b as usize);
        for (i, (&start, &c)) in before.iter().zip(counts).enumerate() {
            let len = self.sources[i].len;
            let mut perm: Option<(u64, Permutation)> = None;
            for pos in start..start + c {
                let epoch = pos / len;
                let p = match perm {
                    Some((e, p)) if e == epoch => p,
                    _ => {
                        let key = mix64(self.seed ^ mix64((i as u64) << 32 ^ 0x5eed))
                            ^ mix64(epoch.wrapping_add(0x1234_5678));
                        let p = Permutation::new(len, key);
                        perm = Some((epoch, p));
                        p
                    }
                };
                drawn.push(SampleRef {
                    source: i as u16,
                    index: p.apply(pos % len),
                    epoch,
                });
            }
        }
        let key = mix64(self.seed ^ mix64(0xba7c ^ (stage as u64) << 48) ^ mix64(step));
        let shuffle = Permutation::new(b, key);
        (0..b).map(|k| drawn[shuffle.apply(k) as usize]).collect()
    }

    /// The micro-batch range `[lo, hi)` rank `rank` of `world` takes in `stage`.
    pub fn micro_batch_range(
        &self,
        stage: usize,
        rank: usize,
        world: usize,
    ) -> Result<(usize, usize), SamplerError> {
        let m = self.stage(stage)?.micro_batches;
        let bad = |what: String| SamplerError::BadRank { rank, world, what };
        if world == 0 || rank >= world {
            return Err(bad("rank must be below a positive world size".into()));
        }
        if world > m {
            return Err(bad(format!(
                "more ranks than the stage's {m} micro-batches"
            )));
        }
        Ok((rank * m / world, (rank + 1) * m / world))
    }

    /// The samples of rank `rank` of `world` at `step`: its micro-batches, concatenated.
    pub fn rank_slice(
        &self,
        stage: usize,
        step: u64,
        rank: usize,
        world: usize,
    ) -> Result<Vec<SampleRef>, SamplerError> {
        let (lo, hi) = self.micro_batch_range(stage, rank, world)?;
        let spec = self.stage(stage)?;
        let mb = spec.batch_size / spec.micro_batches;
        let batch = self.global_batch(stage, step)?;
        Ok(batch[lo * mb..hi * mb].to_vec())
    }

    /// A sequential cursor over `stage` from `start_step`: the cheap way to stream batches.
    pub fn cursor(&self, stage: usize, start_step: u64) -> Result<Cursor<'_>, SamplerError> {
        let (state, counts) = self.state_before(stage, start_step)?;
        Ok(Cursor {
            sampler: self,
            stage,
            step: start_step,
            state,
            counts,
        })
    }
}

/// Counts of one step (see [`MixtureSampler::step_counts`]).
#[derive(Debug, Clone, PartialEq)]
pub struct StepCounts {
    /// Samples taken from each source at this step.
    pub counts: Vec<u64>,
    /// Cumulative samples per source after this step.
    pub cumulative: Vec<u64>,
    /// Cumulative targets `Σ B·p_i(k)` after this step.
    pub target: Vec<f64>,
}

/// Streams the global batches of one stage in order (O(S + B) per step).
#[derive(Debug)]
pub struct Cursor<'a> {
    sampler: &'a MixtureSampler,
    stage: usize,
    step: u64,
    state: State,
    counts: Vec<u64>,
}

impl Cursor<'_> {
    /// The step the next call returns.
    pub fn step(&self) -> u64 {
        self.step
    }

    /// The next global batch, or `None` past the stage's end.
    pub fn next_batch(&mut self) -> Option<Result<Vec<SampleRef>, SamplerError>> {
        let steps = self.sampler.stages[self.stage].spec.steps;
        if self.step >= steps {
            return None;
        }
        let before = self.state.cum.clone();
        if let Err(e) =
            self.sampler
                .advance(self.stage, &mut self.state, self.step, &mut self.counts)
        {
            return Some(Err(e));
        }
        let batch = self
            .sampler
            .compose(self.stage, self.step, &before, &self.counts);
        self.step += 1;
        Some(Ok(batch))
    }
}

fn build_stage(
    sources: &[SourceSpec],
    names: &BTreeMap<String, usize>,
    spec: StageMixture,
) -> Result<Stage, SamplerError> {
    let stage_name = spec.name.clone();
    let bad_stage = |what: String| SamplerError::BadStage {
        stage: stage_name.clone(),
        what,
    };
    if spec.steps == 0 {
        return Err(bad_stage("zero steps".into()));
    }
    if spec.batch_size == 0 || spec.micro_batches == 0 {
        return Err(bad_stage(
            "batch size and micro-batch count must be positive".into(),
        ));
    }
    if !spec.batch_size.is_multiple_of(spec.micro_batches) {
        return Err(bad_stage(format!(
            "{} micro-batches do not divide the batch of {}",
            spec.micro_batches, spec.batch_size
        )));
    }
    let mut weights = vec![None; sources.len()];
    let mut knots = vec![0, spec.steps - 1];
    for (name, w) in &spec.weights {
        let &i = names.get(name).ok_or_else(|| SamplerError::UnknownSource {
            stage: stage_name.clone(),
            source_name: name.clone(),
        })?;
        let check = |step: u64, weight: f64| {
            if weight.is_finite() && weight >= 0.0 {
                Ok(())
            } else {
                Err(SamplerError::BadWeight {
                    stage: stage_name.clone(),
                    source_name: name.clone(),
                    step,
                    weight,
                })
            }
        };
        match w {
            Weight::Constant(x) => check(0, *x)?,
            Weight::Schedule(k) => {
                let bad = |what: String| SamplerError::BadSchedule {
                    stage: stage_name.clone(),
                    source_name: name.clone(),
                    what,
                };
                if k.is_empty() {
                    return Err(bad("empty schedule".into()));
                }
                for (j, &(s, x)) in k.iter().enumerate() {
                    check(s, x)?;
                    if s >= spec.steps {
                        return Err(bad(format!(
                            "knot at step {s} is outside the stage's {} steps",
                            spec.steps
                        )));
                    }
                    if j > 0 && s <= k[j - 1].0 {
                        return Err(bad(format!(
                            "knot steps must increase: {} then {s}",
                            k[j - 1].0
                        )));
                    }
                }
            }
        }
        knots.extend(w.knot_steps());
        weights[i] = Some(w.clone());
    }
    // The total weight is piecewise linear between knots, so checking knots suffices.
    knots.sort_unstable();
    knots.dedup();
    for &s in &knots {
        let total: f64 = weights
            .iter()
            .zip(sources)
            .filter(|(_, src)| src.len > 0)
            .map(|(w, _)| w.as_ref().map(|w| w.at(s)).unwrap_or(0.0))
            .sum();
        if total <= 0.0 {
            return Err(SamplerError::AllZero {
                stage: stage_name.clone(),
                step: s,
            });
        }
    }
    Ok(Stage {
        spec,
        weights,
        checkpoints: vec![],
    })
}
