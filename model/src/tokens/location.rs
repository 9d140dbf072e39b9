//! Location tokens for points and boxes in images (PaliGemma-style bins): a normalised image
//! coordinate `v ∈ [0, 1]` (x = column / width, y = row / height) falls in bin
//! `⌊v · bins⌋` (clamped to `0..bins`), and a bin decodes to its centre `(bin + ½) / bins`, so
//! the round-trip error is at most `1 / (2 · bins)`.
//!
//! Text form: `<loc_XXX>` with the bin zero-padded to at least 3 digits (4 for 1024 bins).
//! A point is written x then y (`<loc_x><loc_y>`); a box as x_min, y_min, x_max, y_max. This
//! is the form the web VQA generator writes in answers; [`super::vocab::Tokenizers::encode_text`]
//! turns it into location ids. Parsing accepts any number of digits.
//!
//! This module must not know pixel sizes beyond the normalisation the caller did.

use serde::{Deserialize, Serialize};

use super::TokenError;

/// Default number of bins.
pub const DEFAULT_BINS: u32 = 256;

/// The location-token codec; ids are local, `0..bins`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct LocationTokenizer {
    bins: u32,
}

impl Default for LocationTokenizer {
    fn default() -> Self {
        LocationTokenizer { bins: DEFAULT_BINS }
    }
}

impl LocationTokenizer {
    /// A codec with `bins` bins (2 ..= 10 000).
    pub fn new(bins: u32) -> Result<Self, TokenError> {
        if !(2..=10_000).contains(&bins) {
            return Err(TokenError::BadConfig {
                field: "location.bins",
                reason: format!("{bins} is outside 2..=10000"),
            });
        }
        Ok(LocationTokenizer { bins })
    }

    /// Number of bins (= number of location ids).
    pub fn bins(&self) -> u32 {
        self.bins
    }

    /// The bin of a normalised coordinate; values outside `[0, 1]` clamp to the edge bins,
    /// NaN goes to bin 0.
    pub fn bin(&self, v: f32) -> u32 {
        let b = (v * self.bins as f32).floor();
        if b.is_nan() || b < 0.0 {
            0
        } else {
            (b as u32).min(self.bins - 1)
        }
    }

    /// The centre of a bin as a normalised coordinate (bins past the end clamp to the last).
    pub fn center(&self, bin: u32) -> f32 {
        (bin.min(self.bins - 1) as f32 + 0.5) / self.bins as f32
    }

    /// Bins of a point `(x, y)`.
    pub fn encode_point(&self, x: f32, y: f32) -> [u32; 2] {
        [self.bin(x), self.bin(y)]
    }

    /// The point `(x, y)` of two bins.
    pub fn decode_point(&self, bins: [u32; 2]) -> (f32, f32) {
        (self.center(bins[0]), self.center(bins[1]))
    }

    /// Bins of a box `[x_min, y_min, x_max, y_max]`.
    pub fn encode_box(&self, b: [f32; 4]) -> [u32; 4] {
        b.map(|v| self.bin(v))
    }

    /// The box `[x_min, y_min, x_max, y_max]` of four bins.
    pub fn decode_box(&self, bins: [u32; 4]) -> [f32; 4] {
        bins.map(|b| self.center(b))
    }

    /// The text form of one bin, `<loc_XXX>`.
    pub fn token_text(&self, bin: u32) -> String {
        let width = digits(self.bins - 1).max(3);
        format!("<loc_{:0width$}>", bin.min(self.bins - 1), width = width)
    }

    /// The text form of a point, `<loc_x><loc_y>`.
    pub fn format_point(&self, x: f32, y: f32) -> String {
        self.encode_point(x, y)
            .iter()
            .map(|&b| self.token_text(b))
            .collect()
    }

    /// The text form of a box, `<loc_x0><loc_y0><loc_x1><loc_y1>`.
    pub fn format_box(&self, b: [f32; 4]) -> String {
        self.encode_box(b)
            .iter()
            .map(|&v| self.token_text(v))
            .collect()
    }

    /// If `s` starts with a location token naming a bin of this codec, that bin and the byte
    /// length of the token.
    pub fn parse_prefix(&self, s: &str) -> Option<(u32, usize)> {
        let rest = s.strip_prefix("<loc_")?;
        let n_digits = rest.bytes().take_while(u8::is_ascii_digit).count();
        if n_digits == 0 || n_digits > 5 || rest.as_bytes().get(n_digits) != Some(&b'>') {
            return None;
        }
        let bin: u32 = rest[..n_digits].parse().ok()?;
        (bin < self.bins).then_some((bin, 5 + n_digits + 1))
    }

    /// Every location token in `s`, as (byte offset, byte length, bin), left to right.
    pub fn find_all(&self, s: &str) -> Vec<(usize, usize, u32)> {
        let mut found = Vec::new();
        let mut from = 0;
        while let Some(pos) = s[from..].find("<loc_") {
            let at = from + pos;
            if let Some((bin, len)) = self.parse_prefix(&s[at..]) {
                found.push((at, len, bin));
                from = at + len;
            } else {
                from = at + 1;
            }
        }
        found
    }

    /// Parse text holding exactly two location tokens (and nothing but whitespace between) as
    /// a point.
    pub fn parse_point(&self, s: &str) -> Option<(f32, f32)> {
        let bins = self.parse_exact::<2>(s)?;
        Some(self.decode_point(bins))
    }

    /// Parse text holding exactly four location tokens as a box.
    pub fn parse_box(&self, s: &str) -> Option<[f32; 4]> {
        Some(self.decode_box(self.parse_exact::<4>(s)?))
    }

    fn parse_exact<const N: usize>(&self, s: &str) -> Option<[u32; N]> {
        let mut out = [0u32; N];
        let mut rest = s.trim();
        for slot in out.iter_mut() {
            let (bin, len) = self.parse_prefix(rest)?;
            *slot = bin;
            rest = rest[len..].trim_start();
        }
        rest.is_empty().then_some(out)
    }
}

fn digits(mut n: u32) -> usize {
    let mut d = 1;
    while n >= 10 {
        n /= 10;
        d += 1;
    }
    d
}
