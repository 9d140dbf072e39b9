//! Per-embodiment, per-dimension normalisation of states and actions (openpi-style quantile
//! normalisation): the 1st and 99th percentiles of each realised dimension map to −1 and +1,
//! linearly, and the result is bounded to `[−NORM_BOUND, NORM_BOUND]`.
//!
//! This module holds the statistics type ([`NormStats`], serialised as JSON, travelling with
//! every checkpoint and policy export) and the transforms. It must not compute the statistics
//! from data sets: the sampler crate walks the episodes and fills [`DimStats`].
//!
//! Rules:
//! - **The tails are kept**: a value outside `[q01, q99]` normalises beyond ±1 (as openpi's
//!   quantile normalisation, which does not clip). Clipping at ±1 was tried first and broke the
//!   demonstrations themselves: the 1% of targets beyond q99 are exactly the deepest reach of
//!   a grasp or the highest lift, and a recorded demo replayed through a ±1 clip failed its
//!   task (deploy/tests/action_pipeline.rs). Only values beyond [`NORM_BOUND`] (far outside
//!   anything the data holds) are bounded, so that no input can feed the model a huge number;
//!   round trips are exact inside `q01 ∓ (NORM_BOUND−1)/2·(q99−q01)`.
//! - **Degenerate dimensions** (`q99 − q01 ≤ DEGENERATE_RANGE`, e.g. a gripper that never
//!   moves) normalise to 0 and denormalise to the constant `mean`.
//! - **Unrealised dimensions** (not in the embodiment's mask) are 0 both ways, whatever the
//!   input holds.
//! - **Relative arm poses** (when [`NormStats::relative_actions`] is set): the action chunk's
//!   end-effector pose dimensions ([`RELATIVE_DIMS`]) are stored as the offset from the
//!   frame's *raw* state, `a_{t+k} − s_t`, before normalisation, and their statistics are those
//!   of the offsets (openpi's `DeltaActions`; grippers and hands stay absolute). A chunk then
//!   says "where to go from here", which the model learns far sooner than where the arm ends
//!   up in the camera frame: a 1 cm error is a larger share of an offset's range than of the
//!   workspace's. [`NormStats::encode_actions`] and [`NormStats::decode_actions`] are the two
//!   directions; training and the runtime both call them, so they cannot disagree.
//! - **Per-step statistics of relative poses** (when [`EmbodimentStats::action_steps`] is
//!   filled, [`crate::config::ModelConfig::per_step_action_stats`]): row `k` of a relative
//!   chunk is normalised with the statistics of the offsets `a_{t+k} − s_t` at that `k` alone.
//!   Pooled over `k`, the 1st–99th percentile range of the offsets is set by the chunk's far
//!   end (on the sim G1's Mouse demos the right hand's x offset has a std of 0.85 cm at k = 0
//!   and 11.5 cm at k = 15, 7.5 cm pooled), so an error that is small in normalised units is
//!   several centimetres on the first actions, the ones a robot executes before re-planning.
//!   Per step, every row's range is its own.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::action_space::{Embodiment, ACTION_DIM};
use serde::{Deserialize, Serialize};

/// Normalised values are bounded to `[−NORM_BOUND, NORM_BOUND]` (the quantiles map to ±1).
pub const NORM_BOUND: f32 = 4.0;

/// The unified dimensions held relative to the state when [`NormStats::relative_actions`] is
/// set: both end-effector poses (xyz and axis-angle).
pub const RELATIVE_DIMS: std::ops::Range<usize> = 0..12;

/// A quantile range at or below this is treated as a constant dimension.
pub const DEGENERATE_RANGE: f32 = 1e-6;

/// Statistics of one dimension.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DimStats {
    /// 1st percentile.
    pub q01: f32,
    /// 99th percentile.
    pub q99: f32,
    /// Mean.
    pub mean: f32,
    /// Standard deviation.
    pub std: f32,
}

impl Default for DimStats {
    /// The identity-like statistics of an unrealised dimension: q01 = −1, q99 = 1, mean 0,
    /// std 1.
    fn default() -> Self {
        DimStats {
            q01: -1.0,
            q99: 1.0,
            mean: 0.0,
            std: 1.0,
        }
    }
}

impl DimStats {
    /// Whether the quantile range is too small to scale by.
    pub fn is_degenerate(&self) -> bool {
        (self.q99 - self.q01).is_nan() || self.q99 - self.q01 <= DEGENERATE_RANGE
    }

    /// Map `x` so that q01 → −1 and q99 → +1, bounded to `[−NORM_BOUND, NORM_BOUND]`
    /// (degenerate: 0).
    pub fn normalize(&self, x: f32) -> f32 {
        if self.is_degenerate() {
            return 0.0;
        }
        let y = 2.0 * (x - self.q01) / (self.q99 - self.q01) - 1.0;
        if y.is_nan() {
            0.0
        } else {
            y.clamp(-NORM_BOUND, NORM_BOUND)
        }
    }

    /// Inverse of [`DimStats::normalize`] on `[−NORM_BOUND, NORM_BOUND]` (inputs outside are
    /// bounded first);
    /// degenerate dimensions return `mean`.
    pub fn denormalize(&self, y: f32) -> f32 {
        if self.is_degenerate() {
            return self.mean;
        }
        let y = if y.is_nan() {
            0.0
        } else {
            y.clamp(-NORM_BOUND, NORM_BOUND)
        };
        (y + 1.0) * 0.5 * (self.q99 - self.q01) + self.q01
    }
}

/// Statistics of one embodiment: one [`DimStats`] per unified dimension, for the state and
/// for the action vectors (they differ: a state is where the arm is, an action where it goes).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EmbodimentStats {
    /// Per-dimension state statistics, [`ACTION_DIM`] entries.
    pub state: Vec<DimStats>,
    /// Per-dimension action statistics, [`ACTION_DIM`] entries.
    pub action: Vec<DimStats>,
    /// Per chunk step `k`, per-dimension statistics of relative actions ([`ACTION_DIM`]
    /// entries each; only the [`RELATIVE_DIMS`] are used, the others follow `action`). Empty:
    /// every step uses `action` (the pooled form, and every older file).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub action_steps: Vec<Vec<DimStats>>,
}

impl Default for EmbodimentStats {
    fn default() -> Self {
        EmbodimentStats {
            state: vec![DimStats::default(); ACTION_DIM],
            action: vec![DimStats::default(); ACTION_DIM],
            action_steps: Vec::new(),
        }
    }
}

/// Which kind of vector a transform applies to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Quantity {
    /// The state s_t.
    State,
    /// The action vectors (one per step of a chunk).
    Action,
}

impl Quantity {
    fn name(self) -> &'static str {
        match self {
            Quantity::State => "state",
            Quantity::Action => "action",
        }
    }
}

/// Errors of normalisation; each names the embodiment, quantity, index or file at fault.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum NormError {
    /// No statistics were recorded for this embodiment.
    #[error("no normalisation statistics for embodiment `{}`", .0.name())]
    MissingEmbodiment(Embodiment),
    /// A statistics table does not have [`ACTION_DIM`] entries.
    #[error("{quantity} statistics of `{}` have {got} dimensions, expected {ACTION_DIM}", embodiment.name())]
    StatsLength {
        /// The embodiment.
        embodiment: Embodiment,
        /// `state` or `action`.
        quantity: &'static str,
        /// Entries found.
        got: usize,
    },
    /// A statistic is NaN/infinite or q01 > q99.
    #[error("{quantity} statistics of `{}` dimension {dim} are invalid: {reason}", embodiment.name())]
    InvalidStats {
        /// The embodiment.
        embodiment: Embodiment,
        /// `state` or `action`.
        quantity: &'static str,
        /// The dimension.
        dim: usize,
        /// What is wrong.
        reason: &'static str,
    },
    /// A relative chunk has more steps than the per-step statistics describe.
    #[error("a relative action chunk of {got} steps for `{}`, whose per-step statistics cover {steps}", embodiment.name())]
    ChunkLonger {
        /// The embodiment.
        embodiment: Embodiment,
        /// Steps in the chunk.
        got: usize,
        /// Steps with statistics.
        steps: usize,
    },
    /// The keypose prior was asked of a keypose or a step it cannot use
    /// (`crate::readouts::action_prior::keypose_prior`).
    #[error("keypose prior: {0}")]
    Prior(String),
    /// The values are not a whole number of [`ACTION_DIM`]-vectors.
    #[error("{quantity} values have length {got}, not a multiple of {ACTION_DIM}")]
    ValuesLength {
        /// `state` or `action`.
        quantity: &'static str,
        /// Length found.
        got: usize,
    },
    /// Reading or writing a statistics file failed.
    #[error("normalisation stats file {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The JSON form is malformed.
    #[error("normalisation stats JSON{}: {source}", path.as_ref().map(|p| format!(" in {}", p.display())).unwrap_or_default())]
    Json {
        /// The file, when read from one.
        path: Option<PathBuf>,
        /// The cause (with line and column).
        source: serde_json::Error,
    },
}

/// `chunk[k][d] += sign · state[d]` for every row `k` and `d` in [`RELATIVE_DIMS`].
fn shift_relative(state: &[f32], chunk: &mut [f32], sign: f32) -> Result<(), NormError> {
    if state.len() != ACTION_DIM {
        return Err(NormError::ValuesLength {
            quantity: "state",
            got: state.len(),
        });
    }
    if !chunk.len().is_multiple_of(ACTION_DIM) {
        return Err(NormError::ValuesLength {
            quantity: "action",
            got: chunk.len(),
        });
    }
    for row in chunk.chunks_exact_mut(ACTION_DIM) {
        for d in RELATIVE_DIMS {
            row[d] += sign * state[d];
        }
    }
    Ok(())
}

/// Normalisation statistics of every embodiment in a data set, keyed by embodiment. The JSON
/// form is `{"version": 1, "embodiments": {"g1_gripper": {"state": [{"q01":…,"q99":…,
/// "mean":…,"std":…}, …32], "action": [...]}, …}}`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct NormStats {
    /// Format version, 1.
    pub version: u32,
    /// Per-embodiment statistics.
    pub embodiments: BTreeMap<Embodiment, EmbodimentStats>,
    /// Whether action chunks hold [`RELATIVE_DIMS`] as offsets from the frame's state (see
    /// the module doc). Absent in older files: absolute.
    #[serde(default)]
    pub relative_actions: bool,
}

impl NormStats {
    /// Empty statistics (version 1).
    pub fn new() -> Self {
        NormStats {
            version: 1,
            embodiments: BTreeMap::new(),
            relative_actions: false,
        }
    }

    /// Record (or replace) the statistics of one embodiment.
    pub fn insert(&mut self, embodiment: Embodiment, stats: EmbodimentStats) {
        self.embodiments.insert(embodiment, stats);
    }

    /// Check every table: [`ACTION_DIM`] entries, finite values, q01 ≤ q99.
    pub fn validate(&self) -> Result<(), NormError> {
        for (&embodiment, stats) in &self.embodiments {
            let tables = [("state", &stats.state), ("action", &stats.action)];
            let steps = stats.action_steps.iter().map(|t| ("per-step action", t));
            for (quantity, table) in tables.into_iter().chain(steps) {
                if table.len() != ACTION_DIM {
                    return Err(NormError::StatsLength {
                        embodiment,
                        quantity,
                        got: table.len(),
                    });
                }
                for (dim, s) in table.iter().enumerate() {
                    let finite = [s.q01, s.q99, s.mean, s.std].iter().all(|v| v.is_finite());
                    let reason = if !finite {
                        "non-finite value"
                    } else if s.q01 > s.q99 {
                        "q01 > q99"
                    } else {
                        continue;
                    };
                    return Err(NormError::InvalidStats {
                        embodiment,
                        quantity,
                        dim,
                        reason,
                    });
                }
            }
        }
        Ok(())
    }

    fn table(&self, embodiment: Embodiment, quantity: Quantity) -> Result<&[DimStats], NormError> {
        let stats = self
            .embodiments
            .get(&embodiment)
            .ok_or(NormError::MissingEmbodiment(embodiment))?;
        let table = match quantity {
            Quantity::State => &stats.state,
            Quantity::Action => &stats.action,
        };
        if table.len() != ACTION_DIM {
            return Err(NormError::StatsLength {
                embodiment,
                quantity: quantity.name(),
                got: table.len(),
            });
        }
        Ok(table)
    }

    fn apply(
        &self,
        embodiment: Embodiment,
        quantity: Quantity,
        values: &mut [f32],
        f: fn(&DimStats, f32) -> f32,
    ) -> Result<(), NormError> {
        if !values.len().is_multiple_of(ACTION_DIM) {
            return Err(NormError::ValuesLength {
                quantity: quantity.name(),
                got: values.len(),
            });
        }
        let table = self.table(embodiment, quantity)?;
        let mask = embodiment.mask();
        for row in values.chunks_exact_mut(ACTION_DIM) {
            for ((v, s), realised) in row.iter_mut().zip(table).zip(mask) {
                *v = if realised { f(s, *v) } else { 0.0 };
            }
        }
        Ok(())
    }

    /// Normalise in place one or more unified vectors (`values.len()` a multiple of
    /// [`ACTION_DIM`], e.g. a state or an `H × ACTION_DIM` chunk): realised dimensions by
    /// [`DimStats::normalize`] (clipped), unrealised ones set to 0.
    pub fn normalize(
        &self,
        embodiment: Embodiment,
        quantity: Quantity,
        values: &mut [f32],
    ) -> Result<(), NormError> {
        self.apply(embodiment, quantity, values, DimStats::normalize)
    }

    /// Inverse of [`NormStats::normalize`]: realised dimensions by [`DimStats::denormalize`],
    /// unrealised ones 0. Values that were clipped come back as q01/q99.
    pub fn denormalize(
        &self,
        embodiment: Embodiment,
        quantity: Quantity,
        values: &mut [f32],
    ) -> Result<(), NormError> {
        self.apply(embodiment, quantity, values, DimStats::denormalize)
    }

    /// A raw action chunk (`H × ACTION_DIM`, robot units, row `k` the action at `t + k`) as
    /// the model learns it: the [`RELATIVE_DIMS`] made offsets from `raw_state` (the frame's
    /// state, not normalised) when [`NormStats::relative_actions`] is set, then normalised
    /// (row `k` of the relative dimensions by the step-`k` statistics where there are some).
    pub fn encode_actions(
        &self,
        embodiment: Embodiment,
        raw_state: &[f32],
        chunk: &mut [f32],
    ) -> Result<(), NormError> {
        if self.relative_actions {
            shift_relative(raw_state, chunk, -1.0)?;
            return self.apply_steps(embodiment, chunk, DimStats::normalize);
        }
        self.normalize(embodiment, Quantity::Action, chunk)
    }

    /// The action transform `f` on a relative chunk: pooled statistics, except the relative
    /// dimensions of row `k` when the embodiment has per-step statistics.
    fn apply_steps(
        &self,
        embodiment: Embodiment,
        chunk: &mut [f32],
        f: fn(&DimStats, f32) -> f32,
    ) -> Result<(), NormError> {
        let steps = self
            .embodiments
            .get(&embodiment)
            .map(|s| s.action_steps.as_slice())
            .unwrap_or_default();
        if steps.is_empty() {
            return self.apply(embodiment, Quantity::Action, chunk, f);
        }
        if !chunk.len().is_multiple_of(ACTION_DIM) {
            return Err(NormError::ValuesLength {
                quantity: "action",
                got: chunk.len(),
            });
        }
        let rows = chunk.len() / ACTION_DIM;
        if rows > steps.len() {
            return Err(NormError::ChunkLonger {
                embodiment,
                got: rows,
                steps: steps.len(),
            });
        }
        let pooled = self.table(embodiment, Quantity::Action)?;
        let mask = embodiment.mask();
        for (row, step) in chunk.chunks_exact_mut(ACTION_DIM).zip(steps) {
            for (d, v) in row.iter_mut().enumerate() {
                let s = if RELATIVE_DIMS.contains(&d) {
                    &step[d]
                } else {
                    &pooled[d]
                };
                *v = if mask[d] { f(s, *v) } else { 0.0 };
            }
        }
        Ok(())
    }

    /// The expert's state input (`ModelConfig::state_history`): `s_t` normalised as a state,
    /// then for each past state `s_{t − j·stride}` (`past`, raw, nearest first, j = 1, 2, …)
    /// the motion `s_t − s_{t − j·stride}`. A relative dimension's motion is normalised as
    /// row `j·stride − 1` of a relative chunk (that step's statistics when the table has
    /// them, else the pooled ones): the hand's last `j·stride` ticks are scaled like its next
    /// ones. Any other dimension (and every one, with absolute actions) gets the difference
    /// of the normalised states. Unrealised dimensions are 0.
    pub fn encode_state(
        &self,
        embodiment: Embodiment,
        raw_now: &[f32],
        past: &[&[f32]],
        stride: usize,
    ) -> Result<Vec<f32>, NormError> {
        let mut out = raw_now.to_vec();
        self.normalize(embodiment, Quantity::State, &mut out)?;
        if past.is_empty() {
            return Ok(out);
        }
        let now_norm = out.clone();
        let pooled = self.table(embodiment, Quantity::Action)?;
        let steps = &self.embodiments[&embodiment].action_steps;
        let mask = embodiment.mask();
        for (j, p) in past.iter().enumerate() {
            let mut p_norm = p.to_vec();
            self.normalize(embodiment, Quantity::State, &mut p_norm)?;
            let span = (j + 1) * stride.max(1);
            let table: &[DimStats] = steps
                .get(span - 1)
                .or(steps.last())
                .map(|s| s.as_slice())
                .unwrap_or(pooled);
            for d in 0..ACTION_DIM {
                out.push(if !mask[d] {
                    0.0
                } else if self.relative_actions && RELATIVE_DIMS.contains(&d) {
                    table[d].normalize(raw_now[d] - p[d])
                } else {
                    now_norm[d] - p_norm[d]
                });
            }
        }
        Ok(out)
    }

    /// Inverse of [`NormStats::encode_actions`]: the model's chunk back in robot units, the
    /// relative dimensions added to `raw_state` again.
    pub fn decode_actions(
        &self,
        embodiment: Embodiment,
        raw_state: &[f32],
        chunk: &mut [f32],
    ) -> Result<(), NormError> {
        if !self.relative_actions {
            return self.denormalize(embodiment, Quantity::Action, chunk);
        }
        self.apply_steps(embodiment, chunk, DimStats::denormalize)?;
        shift_relative(raw_state, chunk, 1.0)?;
        // Unrealised dimensions stay exactly 0, as `denormalize` left them.
        let mask = embodiment.mask();
        for row in chunk.chunks_exact_mut(ACTION_DIM) {
            for d in RELATIVE_DIMS {
                if !mask[d] {
                    row[d] = 0.0;
                }
            }
        }
        Ok(())
    }

    /// The JSON form (pretty-printed).
    pub fn to_json(&self) -> Result<String, NormError> {
        serde_json::to_string_pretty(self).map_err(|source| NormError::Json { path: None, source })
    }

    /// Parse and validate the JSON form.
    pub fn from_json(json: &str) -> Result<Self, NormError> {
        let stats: NormStats =
            serde_json::from_str(json).map_err(|source| NormError::Json { path: None, source })?;
        stats.validate()?;
        Ok(stats)
    }

    /// Write the JSON form to `path`.
    pub fn save(&self, path: &Path) -> Result<(), NormError> {
        let json = self.to_json()?;
        std::fs::write(path, json).map_err(|source| NormError::Io {
            path: path.to_path_buf(),
            source,
        })
    }

    /// Read and validate the JSON form from `path`.
    pub fn load(path: &Path) -> Result<Self, NormError> {
        let json = std::fs::read_to_string(path).map_err(|source| NormError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let stats: NormStats = serde_json::from_str(&json).map_err(|source| NormError::Json {
            path: Some(path.to_path_buf()),
            source,
        })?;
        stats.validate()?;
        Ok(stats)
    }
}

#[cfg(test)]
mod relative_tests {
    use super::*;

    fn stats(relative: bool) -> NormStats {
        let mut s = NormStats::new();
        s.relative_actions = relative;
        let dim = DimStats {
            q01: -0.5,
            q99: 1.5,
            mean: 0.5,
            std: 0.4,
        };
        s.insert(
            Embodiment::G1Gripper,
            EmbodimentStats {
                state: vec![dim; ACTION_DIM],
                action: vec![dim; ACTION_DIM],
                action_steps: Vec::new(),
            },
        );
        s
    }

    /// Relative statistics with `n` per-step tables: step k's offsets span ±(k + 1)·0.1
    /// around 0.
    fn with_steps(n: usize) -> NormStats {
        let mut s = stats(true);
        let step = |k: usize| {
            let r = 0.1 * (k + 1) as f32;
            DimStats {
                q01: -r,
                q99: r,
                mean: 0.0,
                std: r / 2.0,
            }
        };
        s.embodiments
            .get_mut(&Embodiment::G1Gripper)
            .expect("g1")
            .action_steps = (0..n).map(|k| vec![step(k); ACTION_DIM]).collect();
        s
    }

    #[test]
    fn state_motions_are_scaled_like_the_chunk_row_of_the_same_span() {
        let emb = Embodiment::G1Gripper;
        let mask = emb.mask();
        let s = with_steps(8);
        let now = vec![0.3f32; ACTION_DIM];
        let p1 = vec![0.2f32; ACTION_DIM];
        let p2 = vec![0.1f32; ACTION_DIM];
        // No past: the normalised state alone, exactly as `normalize` gives it.
        let alone = s.encode_state(emb, &now, &[], 2).expect("encode");
        let mut want = now.clone();
        s.normalize(emb, Quantity::State, &mut want).expect("norm");
        assert_eq!(alone, want);
        let out = s.encode_state(emb, &now, &[&p1, &p2], 2).expect("encode");
        assert_eq!(out.len(), 3 * ACTION_DIM);
        assert_eq!(&out[..ACTION_DIM], want.as_slice());
        for d in 0..ACTION_DIM {
            let (m1, m2) = (out[ACTION_DIM + d], out[2 * ACTION_DIM + d]);
            if !mask[d] {
                assert_eq!((m1, m2), (0.0, 0.0), "unrealised {d}");
            } else if RELATIVE_DIMS.contains(&d) {
                // Motion 0.1 over 2 ticks: row 1's range ±0.2 → 0.5; 0.2 over 4: row 3's ±0.4.
                assert!((m1 - 0.5).abs() < 1e-5, "dim {d}: {m1}");
                assert!((m2 - 0.5).abs() < 1e-5, "dim {d}: {m2}");
            } else {
                // The difference of normalised states (range 2 → scale 1 per unit).
                assert!((m1 - 0.1).abs() < 1e-5, "dim {d}: {m1}");
                assert!((m2 - 0.2).abs() < 1e-5, "dim {d}: {m2}");
            }
        }
        // A span past the table takes its last step; absolute actions difference everything.
        let far = s.encode_state(emb, &now, &[&p2], 10).expect("encode");
        assert!((far[ACTION_DIM] - 0.25).abs() < 1e-5, "{}", far[ACTION_DIM]);
        let abs = stats(false)
            .encode_state(emb, &now, &[&p1], 2)
            .expect("encode");
        assert!((abs[ACTION_DIM] - 0.1).abs() < 1e-5, "{}", abs[ACTION_DIM]);
        // A past state of the wrong length is refused.
        assert!(s.encode_state(emb, &now, &[&p1[..5]], 2).is_err());
    }

    #[test]
    fn per_step_statistics_scale_each_row_of_a_relative_chunk_by_its_own() {
        let emb = Embodiment::G1Gripper;
        let mut s = with_steps(3);
        s.validate().expect("valid");
        let state = vec![0.2f32; ACTION_DIM];
        // Every row's relative dims sit at the top of their step's range: all normalise to 1.
        let raw: Vec<f32> = (0..3 * ACTION_DIM)
            .map(|i| 0.2 + 0.1 * (i / ACTION_DIM + 1) as f32)
            .collect();
        let mut c = raw.clone();
        s.encode_actions(emb, &state, &mut c).expect("encode");
        let mask = emb.mask();
        for (i, &y) in c.iter().enumerate() {
            let d = i % ACTION_DIM;
            if mask[d] && RELATIVE_DIMS.contains(&d) {
                assert!((y - 1.0).abs() < 1e-5, "element {i}: {y}");
            } else if mask[d] {
                // Gripper dims: the pooled table, absolute.
                let want = stats(true).embodiments[&emb].action[d].normalize(raw[i]);
                assert!((y - want).abs() < 1e-6, "element {i}: {y} vs {want}");
            }
        }
        s.decode_actions(emb, &state, &mut c).expect("decode");
        for (i, (&x, &y)) in raw.iter().zip(&c).enumerate() {
            let want = if mask[i % ACTION_DIM] { x } else { 0.0 };
            assert!((y - want).abs() < 1e-5, "element {i}: {y} vs {want}");
        }
        // A chunk longer than the statistics is refused, naming both lengths.
        let mut long = vec![0.2f32; 4 * ACTION_DIM];
        let e = s.encode_actions(emb, &state, &mut long).unwrap_err();
        assert!(
            e.to_string().contains("4 steps") && e.to_string().contains("cover 3"),
            "{e}"
        );
        // A per-step table of the wrong width does not validate.
        s.embodiments.get_mut(&emb).expect("g1").action_steps[1].pop();
        let e = s.validate().unwrap_err();
        assert!(e.to_string().contains("per-step action"), "{e}");
    }

    #[test]
    fn relative_chunks_are_offsets_from_the_raw_state_and_decode_back() {
        let emb = Embodiment::G1Gripper;
        let mask = emb.mask();
        let state: Vec<f32> = (0..ACTION_DIM).map(|d| 0.1 * d as f32 - 0.7).collect();
        let raw: Vec<f32> = (0..2 * ACTION_DIM)
            .map(|i| 0.05 * (i % 13) as f32 + state[i % ACTION_DIM])
            .collect();
        let (abs, rel) = (stats(false), stats(true));
        let (mut a, mut r) = (raw.clone(), raw.clone());
        abs.encode_actions(emb, &state, &mut a).expect("absolute");
        rel.encode_actions(emb, &state, &mut r).expect("relative");
        for (i, (&x, &y)) in a.iter().zip(&r).enumerate() {
            let d = i % ACTION_DIM;
            if !mask[d] {
                assert_eq!((x, y), (0.0, 0.0), "unrealised dim {d}");
            } else if RELATIVE_DIMS.contains(&d) {
                // The relative form normalises raw − state: 0.05·(i mod 13).
                let want = DimStats {
                    q01: -0.5,
                    q99: 1.5,
                    mean: 0.5,
                    std: 0.4,
                }
                .normalize(raw[i] - state[d]);
                assert!((y - want).abs() < 1e-6, "dim {d}: {y} vs {want}");
            } else {
                assert_eq!(x, y, "gripper/hand dim {d} stays absolute");
            }
        }
        rel.decode_actions(emb, &state, &mut r).expect("decode");
        for (i, (&x, &y)) in raw.iter().zip(&r).enumerate() {
            let d = i % ACTION_DIM;
            let want = if mask[d] { x } else { 0.0 };
            assert!((y - want).abs() < 1e-5, "element {i}: {y} vs {want}");
        }
        let e = rel.encode_actions(emb, &state[..3], &mut r).unwrap_err();
        assert!(e.to_string().contains("state"), "{e}");
    }

    #[test]
    fn older_stats_files_without_the_flag_are_absolute() {
        let json = stats(false).to_json().expect("json");
        let stripped = json.replace("\"relative_actions\": false", "\"_\": 0");
        assert!(
            !NormStats::from_json(&stripped)
                .expect("parse")
                .relative_actions
        );
    }
}
