//! The joint vocabulary: text, location and FAST ids in one id space, and the builder of the
//! model's [`Example`] from raw sample fields.
//!
//! Layout (global ids): `0..T` text (with the specials PAD 0, BOS 1, EOS 2, SEP 3, see
//! [`super::text`]), `T..T+L` location bins, `T+L..T+L+F` FAST ids, with `T` the text
//! vocabulary, `L` the location bins and `F` FAST's configured `vocab_size` (all its slots are
//! reserved, even those training did not fill, so the layout depends on the config only).
//!
//! [`Tokenizers`] travels in checkpoints and policy exports as JSON ([`Tokenizers::save`]).
//! This module must not read data sets; it turns fields it is handed into an [`Example`].

use std::ops::Range;
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::fast::FastTokenizer;
use super::location::LocationTokenizer;
use super::text::{self, TextTokenizer};
use super::TokenError;
use crate::action_space::ACTION_DIM;
use crate::batch::Example;

/// The three tokenizers in one id space.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Tokenizers {
    /// Format version, 1.
    pub version: u32,
    text: TextTokenizer,
    location: LocationTokenizer,
    fast: FastTokenizer,
}

/// One camera image as it comes from an episode: RGB8, row-major.
#[derive(Debug, Clone, Copy)]
pub struct ImageInput<'a> {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// `width · height · 3` bytes.
    pub rgb: &'a [u8],
}

/// The raw fields of one sample (the brief's `build_example` arguments, grouped so the call
/// reads by name).
#[derive(Debug, Clone, Copy)]
pub struct ExampleInput<'a> {
    /// One image per camera view.
    pub images: &'a [ImageInput<'a>],
    /// The language instruction (may be empty for web VQA).
    pub instruction: &'a str,
    /// The current subtask text, the VLM's textual output.
    pub subtask: Option<&'a str>,
    /// A (question, answer) pair: the question joins the prefix, the answer becomes the targets.
    pub vqa: Option<(&'a str, &'a str)>,
    /// Normalised state, [`ACTION_DIM`] values, then `ModelConfig::state_history` motions
    /// of [`ACTION_DIM`] each ([`crate::normalize::NormStats::encode_state`]).
    pub state: &'a [f32],
    /// Normalised action chunk `H × ACTION_DIM` and its mask (same shape), or `None` (web VQA).
    pub actions: Option<(&'a [f32], &'a [f32])>,
}

/// Sizes and switches of [`Tokenizers::build_example`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ExampleLimits {
    /// Images are resized (bilinear) to `image_size × image_size`.
    pub image_size: usize,
    /// Put FAST tokens of the chunk in the targets (stage 1).
    pub with_fast: bool,
    /// Most prefix tokens.
    pub max_prefix: usize,
    /// Most target tokens (at least 3: BOS, SEP, EOS).
    pub max_target: usize,
}

impl Tokenizers {
    /// Join trained tokenizers (version 1).
    pub fn new(text: TextTokenizer, location: LocationTokenizer, fast: FastTokenizer) -> Self {
        Tokenizers {
            version: 1,
            text,
            location,
            fast,
        }
    }

    /// The text tokenizer.
    pub fn text(&self) -> &TextTokenizer {
        &self.text
    }

    /// The location codec.
    pub fn location(&self) -> &LocationTokenizer {
        &self.location
    }

    /// The FAST tokenizer.
    pub fn fast(&self) -> &FastTokenizer {
        &self.fast
    }

    /// Global ids of the text tokens (specials included).
    pub fn text_range(&self) -> Range<u32> {
        0..self.text.vocab_size() as u32
    }

    /// Global ids of the location tokens; bin `b` is `location_range().start + b`.
    pub fn location_range(&self) -> Range<u32> {
        let s = self.text_range().end;
        s..s + self.location.bins()
    }

    /// Global ids of the FAST tokens; local id `f` is `fast_range().start + f`.
    pub fn fast_range(&self) -> Range<u32> {
        let s = self.location_range().end;
        s..s + self.fast.config().vocab_size as u32
    }

    /// Size of the joint vocabulary (the LM head's width).
    pub fn vocab_size(&self) -> usize {
        self.fast_range().end as usize
    }

    /// Padding id.
    pub fn pad_id(&self) -> u32 {
        text::PAD
    }

    /// Beginning-of-output id.
    pub fn bos_id(&self) -> u32 {
        text::BOS
    }

    /// End-of-output id.
    pub fn eos_id(&self) -> u32 {
        text::EOS
    }

    /// Separator id.
    pub fn sep_id(&self) -> u32 {
        text::SEP
    }

    /// Encode text; every well-formed `<loc_XXX>` naming an existing bin becomes that
    /// location id, everything else goes through the text tokenizer.
    pub fn encode_text(&self, s: &str) -> Vec<u32> {
        let mut out = Vec::new();
        let mut from = 0;
        let loc0 = self.location_range().start;
        for (at, len, bin) in self.location.find_all(s) {
            out.extend(self.text.encode(&s[from..at]));
            out.push(loc0 + bin);
            from = at + len;
        }
        out.extend(self.text.encode(&s[from..]));
        out
    }

    /// Decode ids to text: location ids as `<loc_XXX>`, text as text; specials, FAST ids and
    /// ids outside the vocabulary are skipped.
    pub fn decode_text(&self, ids: &[u32]) -> String {
        let mut s = String::new();
        let mut bytes = Vec::new();
        let loc = self.location_range();
        for &id in ids {
            if loc.contains(&id) {
                s.push_str(&String::from_utf8_lossy(&bytes));
                bytes.clear();
                s.push_str(&self.location.token_text(id - loc.start));
            } else if self.text_range().contains(&id) {
                self.text.decode_id_into(id, &mut bytes);
            }
        }
        s.push_str(&String::from_utf8_lossy(&bytes));
        s
    }

    /// Global FAST ids of a normalised chunk.
    pub fn encode_actions(&self, chunk: &[f32]) -> Result<Vec<u32>, TokenError> {
        let f0 = self.fast_range().start;
        Ok(self
            .fast
            .encode(chunk)?
            .into_iter()
            .map(|id| id + f0)
            .collect())
    }

    /// Decode global ids as FAST tokens into an `H × D` chunk; ids outside the FAST range
    /// count as unknown (one zero coefficient each), see [`FastTokenizer::decode`].
    pub fn decode_actions(&self, ids: &[u32]) -> Vec<f32> {
        let fast = self.fast_range();
        let local: Vec<u32> = ids
            .iter()
            .map(|&id| {
                if fast.contains(&id) {
                    id - fast.start
                } else {
                    u32::MAX
                }
            })
            .collect();
        self.fast.decode(&local)
    }

    /// Split a generated output sequence (as the model emits it: optional BOS, subtask text,
    /// SEP, FAST ids, EOS) into the subtask text and the decoded chunk. Without a SEP the
    /// whole sequence is text and the chunk is decoded from nothing (zeros, repaired shape);
    /// tokens after the first EOS are ignored.
    pub fn split_generated(&self, ids: &[u32]) -> (String, Vec<f32>) {
        let end = ids
            .iter()
            .position(|&id| id == text::EOS)
            .unwrap_or(ids.len());
        let ids = &ids[..end];
        match ids.iter().position(|&id| id == text::SEP) {
            Some(sep) => (
                self.decode_text(&ids[..sep]),
                self.decode_actions(&ids[sep + 1..]),
            ),
            None => (self.decode_text(ids), self.decode_actions(&[])),
        }
    }

    /// Build the model's [`Example`] from raw fields.
    ///
    /// - **Images**: each resized bilinearly to `image_size²`, scaled `v / 127.5 − 1` to
    ///   [−1, 1], laid out CHW.
    /// - **Prefix**: the instruction's tokens; with VQA, then SEP and the question's tokens
    ///   (SEP only when the instruction is not empty). Truncation keeps the first `max_prefix`
    ///   tokens.
    /// - **Targets** (non-VQA): BOS + subtask + SEP + FAST tokens of the chunk (when
    ///   `with_fast` and actions are given) + EOS; `expert_visible_targets` = BOS + subtask +
    ///   SEP. VQA: BOS + answer + EOS, `expert_visible_targets` = 0 (the chunk, if any, is
    ///   kept for flow matching but its FAST tokens are not added).
    /// - **Truncation of targets** to `max_target`: BOS, SEP and EOS always stay; the subtask
    ///   (or answer) keeps its first tokens, at most `max_target − 3` (VQA: `− 2`); FAST
    ///   tokens fill what is left, keeping the first (low-frequency) ones — the decoder zero-
    ///   pads the rest, so a truncated chunk loses detail, not shape.
    /// - **target_mask**: 0 for the leading BOS (given, never predicted), 1 elsewhere.
    ///
    /// Errors: wrong image byte counts, a state that is not a multiple of [`ACTION_DIM`] long, a chunk or
    /// mask of the wrong shape (FAST needs exactly `H × D`), non-finite values, limits below
    /// their minimum.
    pub fn build_example(
        &self,
        input: &ExampleInput<'_>,
        limits: &ExampleLimits,
    ) -> Result<Example, TokenError> {
        if limits.image_size == 0 || limits.image_size > 4096 {
            return Err(TokenError::BadConfig {
                field: "image_size",
                reason: format!("{} not in 1..=4096", limits.image_size),
            });
        }
        if limits.max_target < 3 {
            return Err(TokenError::BadConfig {
                field: "max_target",
                reason: format!("{} < 3", limits.max_target),
            });
        }
        let mut images = Vec::with_capacity(input.images.len());
        for (index, im) in input.images.iter().enumerate() {
            images.push(resize_to_chw(index, im, limits.image_size)?);
        }
        // s_t, then any motions (`ModelConfig::state_history`); the model checks how many.
        if input.state.is_empty() || !input.state.len().is_multiple_of(ACTION_DIM) {
            return Err(TokenError::Shape {
                what: "state",
                expected: ACTION_DIM,
                got: input.state.len(),
            });
        }
        if let Some(index) = input.state.iter().position(|v| !v.is_finite()) {
            return Err(TokenError::NonFinite {
                what: "state",
                index,
            });
        }
        let (actions, action_mask) = match input.actions {
            None => (Vec::new(), Vec::new()),
            Some((chunk, mask)) => {
                if chunk.is_empty() || !chunk.len().is_multiple_of(ACTION_DIM) {
                    return Err(TokenError::Shape {
                        what: "action chunk",
                        expected: ACTION_DIM * (chunk.len() / ACTION_DIM).max(1),
                        got: chunk.len(),
                    });
                }
                if mask.len() != chunk.len() {
                    return Err(TokenError::Shape {
                        what: "action mask",
                        expected: chunk.len(),
                        got: mask.len(),
                    });
                }
                if let Some(index) = chunk.iter().position(|v| !v.is_finite()) {
                    return Err(TokenError::NonFinite {
                        what: "action chunk",
                        index,
                    });
                }
                if let Some(index) = mask.iter().position(|v| !v.is_finite()) {
                    return Err(TokenError::NonFinite {
                        what: "action mask",
                        index,
                    });
                }
                (chunk.to_vec(), mask.to_vec())
            }
        };

        let mut prefix_tokens = self.encode_text(input.instruction);
        if let Some((question, _)) = input.vqa {
            if !prefix_tokens.is_empty() {
                prefix_tokens.push(text::SEP);
            }
            prefix_tokens.extend(self.encode_text(question));
        }
        prefix_tokens.truncate(limits.max_prefix);

        let (target_tokens, expert_visible_targets) = match input.vqa {
            Some((_, answer)) => {
                let mut answer = self.encode_text(answer);
                answer.truncate(limits.max_target - 2);
                let mut t = Vec::with_capacity(answer.len() + 2);
                t.push(text::BOS);
                t.extend(answer);
                t.push(text::EOS);
                (t, 0)
            }
            None => {
                let mut subtask = input
                    .subtask
                    .map(|s| self.encode_text(s))
                    .unwrap_or_default();
                subtask.truncate(limits.max_target - 3);
                let mut t = Vec::with_capacity(limits.max_target);
                t.push(text::BOS);
                t.extend(subtask);
                t.push(text::SEP);
                let visible = t.len();
                if limits.with_fast && !actions.is_empty() {
                    let mut fast = self.encode_actions(&actions)?;
                    fast.truncate(limits.max_target - visible - 1);
                    t.extend(fast);
                }
                t.push(text::EOS);
                (t, visible)
            }
        };
        let mut target_mask = vec![1.0f32; target_tokens.len()];
        target_mask[0] = 0.0;

        Ok(Example {
            images,
            prefix_tokens,
            target_tokens,
            target_mask,
            expert_visible_targets,
            state: input.state.to_vec(),
            actions,
            action_mask,
            // The keypose label is the sample reader's, not the tokenizers': the caller sets it.
            keypose: Vec::new(),
            keypose_mask: Vec::new(),
            keyframes: Vec::new(),
            action_prior: Vec::new(),
            keypose_rotation: Vec::new(),
        })
    }

    /// The JSON form.
    pub fn to_json(&self) -> Result<String, TokenError> {
        serde_json::to_string(self).map_err(|source| TokenError::Json { path: None, source })
    }

    /// Parse (and check) the JSON form.
    pub fn from_json(json: &str) -> Result<Self, TokenError> {
        serde_json::from_str(json).map_err(|source| TokenError::Json { path: None, source })
    }

    /// Write the JSON form to `path`.
    pub fn save(&self, path: &Path) -> Result<(), TokenError> {
        let json = self.to_json()?;
        std::fs::write(path, json).map_err(|source| TokenError::Io {
            path: path.to_path_buf(),
            source,
        })
    }

    /// Read the JSON form from `path`.
    pub fn load(path: &Path) -> Result<Self, TokenError> {
        let json = std::fs::read_to_string(path).map_err(|source| TokenError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        serde_json::from_str(&json).map_err(|source| TokenError::Json {
            path: Some(path.to_path_buf()),
            source,
        })
    }
}

/// Resize an RGB8 image bilinearly (pixel-centre aligned) to `size × size` and lay it out as
/// CHW f32 in [−1, 1], as [`Tokenizers::build_example`] does for `Example::images` (`index`
/// names the camera in an error).
pub fn resize_to_chw(
    index: usize,
    im: &ImageInput<'_>,
    size: usize,
) -> Result<Vec<f32>, TokenError> {
    let (w, h) = (im.width as usize, im.height as usize);
    let expected = w * h * 3;
    if w == 0 || h == 0 || im.rgb.len() != expected {
        return Err(TokenError::BadImage {
            index,
            width: im.width,
            height: im.height,
            expected,
            got: im.rgb.len(),
        });
    }
    let plane = size * size;
    let mut out = vec![0.0f32; 3 * plane];
    // Source coordinate of each destination column/row, and its two neighbours and weight.
    let taps = |src: usize| -> Vec<(usize, usize, f32)> {
        (0..size)
            .map(|i| {
                let x = ((i as f32 + 0.5) * src as f32 / size as f32 - 0.5)
                    .clamp(0.0, (src - 1) as f32);
                let x0 = x.floor() as usize;
                let x1 = (x0 + 1).min(src - 1);
                (x0, x1, x - x0 as f32)
            })
            .collect()
    };
    let xs = taps(w);
    let ys = taps(h);
    let px = |x: usize, y: usize, c: usize| f32::from(im.rgb[(y * w + x) * 3 + c]);
    for (oy, &(y0, y1, fy)) in ys.iter().enumerate() {
        for (ox, &(x0, x1, fx)) in xs.iter().enumerate() {
            for c in 0..3 {
                let top = px(x0, y0, c) * (1.0 - fx) + px(x1, y0, c) * fx;
                let bottom = px(x0, y1, c) * (1.0 - fx) + px(x1, y1, c) * fx;
                let v = top * (1.0 - fy) + bottom * fy;
                out[c * plane + oy * size + ox] = v / 127.5 - 1.0;
            }
        }
    }
    Ok(out)
}
