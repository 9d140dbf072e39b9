//! FAST action tokens (Pertsch et al., 2025) for normalised action chunks of shape
//! `H × D` (row-major, one row per step, `D = ACTION_DIM` by default):
//!
//! 1. DCT-II, orthonormal, over time for each dimension: `C[k][d] = s_k Σ_n x[n][d]
//!    cos(π (n + ½) k / H)`, `s_0 = √(1/H)`, `s_k = √(2/H)`.
//! 2. Scale (default 10) and round to integers; clamp to `±R`, `R = ⌈scale · √H⌉`, which no
//!    chunk inside `[−1, 1]` reaches (an orthonormal transform keeps `‖C‖₂ = ‖x‖₂ ≤ √H`).
//!    Normalisation keeps the 1% tails beyond ±1 (see `normalize`); those few chunks lose
//!    their excess here and in the decoder's clip, which costs nothing at run time: FAST is
//!    the backbone's auxiliary target, the robot's actions come from the flow expert.
//! 3. Flatten low frequencies first: all dimensions' coefficient 0, then coefficient 1, ….
//! 4. Byte-pair encoding over the `2R + 1` integer symbols, trained on action chunks
//!    (vocabulary size configurable, default 1024), the whole chunk one word.
//!
//! Error: rounding moves each coefficient by at most `1/(2·scale)`, so (orthonormality) the
//! chunk's RMS reconstruction error is at most `1/(2·scale)` (0.05 at scale 10) and about
//! `1/(scale·√12)` ≈ 0.029 in practice; decoded values are clipped to `[−1, 1]`.
//!
//! Decoding ALWAYS returns an `H × D` chunk of finite values, repairing bad sequences (openpi
//! returns zeros instead, and its users hit that on a third of episodes): an unknown id
//! stands for one zero coefficient (keeping the place of those after it), missing trailing
//! coefficients are zero (a truncated sequence loses only high frequencies — the reason for
//! low-frequency-first order), and extra coefficients are dropped. [`FastTokenizer::decode_report`]
//! says what was repaired.
//!
//! This module must not normalise actions (see `crate::normalize`) nor read data sets.

use serde::{Deserialize, Serialize};

use super::bpe::Bpe;
use super::TokenError;
use crate::action_space::ACTION_DIM;

/// FAST settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FastConfig {
    /// Steps per chunk, H.
    pub horizon: usize,
    /// Dimensions per step, D ([`ACTION_DIM`] for the unified space).
    pub action_dim: usize,
    /// Multiplier before rounding (default 10): larger is more precise and less compressed.
    pub scale: f32,
    /// Number of FAST ids: base symbols plus BPE merges (default 1024).
    pub vocab_size: usize,
}

impl Default for FastConfig {
    fn default() -> Self {
        FastConfig {
            horizon: 16,
            action_dim: ACTION_DIM,
            scale: 10.0,
            vocab_size: 1024,
        }
    }
}

impl FastConfig {
    /// Check ranges: horizon 1..=1024, action_dim 1..=1024, scale finite in (0, 1000],
    /// vocab_size at least the base alphabet `2R + 1`.
    pub fn validate(&self) -> Result<(), TokenError> {
        if !(1..=1024).contains(&self.horizon) {
            return Err(TokenError::BadConfig {
                field: "fast.horizon",
                reason: format!("{} not in 1..=1024", self.horizon),
            });
        }
        if !(1..=1024).contains(&self.action_dim) {
            return Err(TokenError::BadConfig {
                field: "fast.action_dim",
                reason: format!("{} not in 1..=1024", self.action_dim),
            });
        }
        if !(self.scale.is_finite() && self.scale > 0.0 && self.scale <= 1000.0) {
            return Err(TokenError::BadConfig {
                field: "fast.scale",
                reason: format!("{} not in (0, 1000]", self.scale),
            });
        }
        let minimum = self.alphabet_size();
        if self.vocab_size < minimum {
            return Err(TokenError::VocabTooSmall {
                what: "fast",
                requested: self.vocab_size,
                minimum,
            });
        }
        Ok(())
    }

    /// The coefficient clamp `R = ⌈scale · √H⌉`.
    pub fn radius(&self) -> i32 {
        (self.scale * (self.horizon as f32).sqrt()).ceil() as i32
    }

    /// Number of base symbols, `2R + 1`.
    pub fn alphabet_size(&self) -> usize {
        2 * self.radius() as usize + 1
    }

    /// Values per chunk, `H · D`.
    pub fn chunk_len(&self) -> usize {
        self.horizon * self.action_dim
    }
}

/// What [`FastTokenizer::decode_report`] had to repair.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct DecodeReport {
    /// Ids outside the FAST vocabulary, each read as one zero coefficient.
    pub unknown_ids: usize,
    /// Trailing coefficients missing, set to zero.
    pub missing_coefficients: usize,
    /// Coefficients beyond `H · D`, dropped.
    pub extra_coefficients: usize,
}

impl DecodeReport {
    /// Whether the sequence decoded without repair.
    pub fn is_clean(&self) -> bool {
        *self == DecodeReport::default()
    }
}

/// A trained FAST tokenizer; ids are local, `0..vocab_size()`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "FastRepr", into = "FastRepr")]
pub struct FastTokenizer {
    config: FastConfig,
    bpe: Bpe,
    /// `dct[k * H + n] = s_k cos(π (n + ½) k / H)`.
    dct: Vec<f32>,
}

#[derive(Serialize, Deserialize)]
struct FastRepr {
    config: FastConfig,
    bpe: Bpe,
}

impl From<FastTokenizer> for FastRepr {
    fn from(f: FastTokenizer) -> Self {
        FastRepr {
            config: f.config,
            bpe: f.bpe,
        }
    }
}

impl TryFrom<FastRepr> for FastTokenizer {
    type Error = TokenError;
    fn try_from(r: FastRepr) -> Result<Self, TokenError> {
        FastTokenizer::from_parts(r.config, r.bpe)
    }
}

/// The orthonormal DCT-II matrix, `H × H`, row k = frequency.
fn dct_matrix(h: usize) -> Vec<f32> {
    let mut m = vec![0.0f32; h * h];
    let hf = h as f64;
    for k in 0..h {
        let s = if k == 0 {
            (1.0 / hf).sqrt()
        } else {
            (2.0 / hf).sqrt()
        };
        for n in 0..h {
            m[k * h + n] =
                (s * (std::f64::consts::PI * (n as f64 + 0.5) * k as f64 / hf).cos()) as f32;
        }
    }
    m
}

impl FastTokenizer {
    fn from_parts(config: FastConfig, bpe: Bpe) -> Result<Self, TokenError> {
        config.validate()?;
        if bpe.base_size() as usize != config.alphabet_size() {
            return Err(TokenError::BadConfig {
                field: "fast.bpe.base_size",
                reason: format!(
                    "{} does not match the config's alphabet {}",
                    bpe.base_size(),
                    config.alphabet_size()
                ),
            });
        }
        if bpe.vocab_size() > config.vocab_size {
            return Err(TokenError::BadConfig {
                field: "fast.bpe.merges",
                reason: format!(
                    "{} ids exceed vocab_size {}",
                    bpe.vocab_size(),
                    config.vocab_size
                ),
            });
        }
        let dct = dct_matrix(config.horizon);
        Ok(FastTokenizer { config, bpe, dct })
    }

    /// Train the BPE on normalised chunks (each `H · D` values). Stops early, with fewer ids
    /// than `vocab_size`, when no symbol pair occurs twice.
    pub fn train<'a>(
        chunks: impl Iterator<Item = &'a [f32]>,
        config: FastConfig,
    ) -> Result<Self, TokenError> {
        config.validate()?;
        let plain = FastTokenizer::from_parts(
            config,
            Bpe::from_merges(config.alphabet_size() as u32, Vec::new())?,
        )?;
        let mut words = Vec::new();
        for chunk in chunks {
            words.push((plain.symbols(chunk)?, 1u64));
        }
        if words.is_empty() {
            return Err(TokenError::EmptyTrainingSet { what: "fast" });
        }
        let bpe = Bpe::train(config.alphabet_size() as u32, words, config.vocab_size, 2)?;
        FastTokenizer::from_parts(config, bpe)
    }

    /// The settings.
    pub fn config(&self) -> &FastConfig {
        &self.config
    }

    /// Number of ids the trained tokenizer can emit (≤ `config.vocab_size`). The joint
    /// vocabulary reserves `config.vocab_size` slots.
    pub fn trained_vocab_size(&self) -> usize {
        self.bpe.vocab_size()
    }

    /// Quantised DCT coefficients, low frequencies first: entry `k · D + d` is
    /// `round(scale · C[k][d])`, clamped to `±R`.
    pub fn quantize(&self, chunk: &[f32]) -> Result<Vec<i32>, TokenError> {
        let (h, d) = (self.config.horizon, self.config.action_dim);
        if chunk.len() != h * d {
            return Err(TokenError::Shape {
                what: "fast chunk",
                expected: h * d,
                got: chunk.len(),
            });
        }
        if let Some(index) = chunk.iter().position(|v| !v.is_finite()) {
            return Err(TokenError::NonFinite {
                what: "fast chunk",
                index,
            });
        }
        let r = self.config.radius();
        let mut out = vec![0i32; h * d];
        let mut acc = vec![0.0f32; d];
        for k in 0..h {
            acc.iter_mut().for_each(|a| *a = 0.0);
            for n in 0..h {
                let c = self.dct[k * h + n];
                for (a, x) in acc.iter_mut().zip(&chunk[n * d..(n + 1) * d]) {
                    *a += c * x;
                }
            }
            for (o, a) in out[k * d..(k + 1) * d].iter_mut().zip(&acc) {
                *o = ((a * self.config.scale).round() as i32).clamp(-r, r);
            }
        }
        Ok(out)
    }

    /// Inverse of [`FastTokenizer::quantize`] (exactly `H · D` coefficients expected; fewer
    /// are zero-padded, more dropped), clipped to `[−1, 1]`.
    pub fn dequantize(&self, coefficients: &[i32]) -> Vec<f32> {
        let (h, d) = (self.config.horizon, self.config.action_dim);
        let mut out = vec![0.0f32; h * d];
        for k in 0..h {
            for dim in 0..d {
                let q = coefficients.get(k * d + dim).copied().unwrap_or(0);
                if q == 0 {
                    continue;
                }
                let c = q as f32 / self.config.scale;
                for n in 0..h {
                    out[n * d + dim] += self.dct[k * h + n] * c;
                }
            }
        }
        for v in &mut out {
            *v = v.clamp(-1.0, 1.0);
        }
        out
    }

    fn symbols(&self, chunk: &[f32]) -> Result<Vec<u32>, TokenError> {
        let r = self.config.radius();
        Ok(self
            .quantize(chunk)?
            .into_iter()
            .map(|q| (q + r) as u32)
            .collect())
    }

    /// Encode one normalised chunk (`H · D` values, row-major) to local FAST ids.
    pub fn encode(&self, chunk: &[f32]) -> Result<Vec<u32>, TokenError> {
        Ok(self.bpe.encode_word(&self.symbols(chunk)?))
    }

    /// Decode local FAST ids to an `H · D` chunk, repairing whatever is malformed.
    pub fn decode(&self, ids: &[u32]) -> Vec<f32> {
        self.decode_report(ids).0
    }

    /// [`FastTokenizer::decode`], also saying what was repaired.
    pub fn decode_report(&self, ids: &[u32]) -> (Vec<f32>, DecodeReport) {
        let n = self.config.chunk_len();
        let r = self.config.radius() as u32;
        let mut report = DecodeReport::default();
        let mut symbols = Vec::with_capacity(n);
        for &id in ids {
            if !self.bpe.expand_into(id, &mut symbols) {
                report.unknown_ids += 1;
                symbols.push(r);
            }
        }
        if symbols.len() < n {
            report.missing_coefficients = n - symbols.len();
        } else {
            report.extra_coefficients = symbols.len() - n;
        }
        let coefficients: Vec<i32> = symbols
            .iter()
            .take(n)
            .map(|&s| s as i32 - r as i32)
            .collect();
        (self.dequantize(&coefficients), report)
    }
}
