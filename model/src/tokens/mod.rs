//! Tokenizers of the VLM: byte-level BPE text tokens ([`text`]), location tokens for points
//! and boxes ([`location`]), FAST action tokens ([`fast`]), and the joint vocabulary
//! ([`vocab::Tokenizers`]) that lays all three out in one id space and builds the model's
//! [`crate::batch::Example`] from raw sample fields.
//!
//! Overview: train a [`text::TextTokenizer`] on the data's text, a [`fast::FastTokenizer`] on
//! normalised action chunks, pick a [`location::LocationTokenizer`] bin count, and join them
//! with [`vocab::Tokenizers::new`]; save it as JSON next to the checkpoint.
//!
//! This module must not read data sets or compute normalisation statistics; it tokenizes what
//! it is handed.

pub mod bpe;
pub mod fast;
pub mod location;
pub mod text;
pub mod vocab;

pub use fast::{FastConfig, FastTokenizer};
pub use location::LocationTokenizer;
pub use text::TextTokenizer;
pub use vocab::{resize_to_chw, ExampleInput, ExampleLimits, ImageInput, Tokenizers};

use std::path::PathBuf;

/// Errors of the tokenizers; each names what and where (field, index, file).
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum TokenError {
    /// A requested vocabulary is smaller than its fixed part.
    #[error("{what} vocabulary size {requested} is below the minimum {minimum}")]
    VocabTooSmall {
        /// Which tokenizer.
        what: &'static str,
        /// Size asked for.
        requested: usize,
        /// Smallest size possible.
        minimum: usize,
    },
    /// A configuration field is out of range.
    #[error("bad config field `{field}`: {reason}")]
    BadConfig {
        /// The field.
        field: &'static str,
        /// What is wrong.
        reason: String,
    },
    /// A training set has nothing in it.
    #[error("empty training set for the {what} tokenizer")]
    EmptyTrainingSet {
        /// Which tokenizer.
        what: &'static str,
    },
    /// A buffer has the wrong number of values.
    #[error("{what} has {got} values, expected {expected}")]
    Shape {
        /// Which buffer.
        what: &'static str,
        /// Expected length.
        expected: usize,
        /// Length found.
        got: usize,
    },
    /// A value is NaN or infinite.
    #[error("non-finite value in {what} at index {index}")]
    NonFinite {
        /// Which buffer.
        what: &'static str,
        /// Index of the first bad value.
        index: usize,
    },
    /// An image's byte count does not match its size.
    #[error("image {index}: {width}×{height} RGB needs {expected} bytes, got {got}")]
    BadImage {
        /// Index of the image in the sample.
        index: usize,
        /// Declared width.
        width: u32,
        /// Declared height.
        height: u32,
        /// `width · height · 3`.
        expected: usize,
        /// Bytes given.
        got: usize,
    },
    /// A symbol is outside the BPE base alphabet.
    #[error("symbol {symbol} at index {index} is outside the base alphabet of size {base_size}")]
    SymbolOutOfRange {
        /// The symbol.
        symbol: u32,
        /// Where.
        index: usize,
        /// Alphabet size.
        base_size: u32,
    },
    /// A serialised merge table is inconsistent.
    #[error("merge {index} is invalid: {reason}")]
    InvalidMerge {
        /// Index of the merge.
        index: usize,
        /// What is wrong.
        reason: String,
    },
    /// Reading or writing a tokenizer file failed.
    #[error("tokenizer file {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The JSON form of a tokenizer is malformed.
    #[error("tokenizer JSON{}: {source}", path.as_ref().map(|p| format!(" in {}", p.display())).unwrap_or_default())]
    Json {
        /// The file, when read from one.
        path: Option<PathBuf>,
        /// The cause (with line and column).
        source: serde_json::Error,
    },
}
