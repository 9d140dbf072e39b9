//! The text tokenizer: **byte-level BPE** (GPT-2 style) trained on the data's own text
//! (instructions, subtasks, VQA questions and answers). Any UTF-8 string encodes (every byte
//! has an id), and decoding gives the bytes back exactly.
//!
//! Id layout: `0` PAD, `1` BOS, `2` EOS, `3` SEP (the special tokens; never produced by
//! [`TextTokenizer::encode`]), `4..260` the 256 bytes, then the learned merges.
//!
//! Pre-tokenisation splits text into words (an optional single leading space, then a run of
//! letters, a run of digits, or a run of other symbols; whitespace runs on their own); merges
//! never cross words. Location tokens `<loc_XXX>` are not this module's business: the joint
//! vocabulary ([`super::vocab::Tokenizers`]) cuts them out before text reaches here.

use std::collections::HashMap;

use serde::{Deserialize, Serialize};

use super::bpe::Bpe;
use super::TokenError;

/// Padding id.
pub const PAD: u32 = 0;
/// Beginning of the output sequence.
pub const BOS: u32 = 1;
/// End of the output sequence.
pub const EOS: u32 = 2;
/// Separator between the subtask text and the FAST action tokens (and instruction/question).
pub const SEP: u32 = 3;
/// Number of special ids before the byte ids.
pub const N_SPECIAL: u32 = 4;
/// Id of byte 0.
pub const BYTE_OFFSET: u32 = N_SPECIAL;
/// Smallest vocabulary: the specials and the 256 bytes.
pub const MIN_VOCAB: usize = (N_SPECIAL + 256) as usize;

/// A trained byte-level BPE text tokenizer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TextTokenizer {
    bpe: Bpe,
}

#[derive(Clone, Copy, PartialEq, Eq)]
enum Class {
    Letter,
    Digit,
    Space,
    Other,
}

fn class(c: char) -> Class {
    if c.is_alphabetic() {
        Class::Letter
    } else if c.is_numeric() {
        Class::Digit
    } else if c.is_whitespace() {
        Class::Space
    } else {
        Class::Other
    }
}

/// Split `s` into pre-tokenisation words (see the module doc). The concatenation of the words
/// is `s`.
pub fn pre_tokenize(s: &str) -> Vec<&str> {
    let chars: Vec<(usize, char)> = s.char_indices().collect();
    let mut words = Vec::new();
    let mut i = 0;
    while i < chars.len() {
        let start = chars[i].0;
        let mut j = i;
        let c = chars[i].1;
        if c == ' ' && i + 1 < chars.len() && class(chars[i + 1].1) != Class::Space {
            j += 1; // the space joins the following word
        }
        let k = class(chars[j].1);
        if k == Class::Space {
            // A whitespace run; leave its last ' ' to the next word if one follows.
            while j < chars.len() && class(chars[j].1) == Class::Space {
                j += 1;
            }
            if j < chars.len() && j - i > 1 && chars[j - 1].1 == ' ' {
                j -= 1;
            }
        } else {
            while j < chars.len() && class(chars[j].1) == k {
                j += 1;
            }
        }
        let end = chars.get(j).map_or(s.len(), |c| c.0);
        words.push(&s[start..end]);
        i = j;
    }
    words
}

fn to_symbols(word: &str) -> Vec<u32> {
    word.bytes().map(u32::from).collect()
}

impl TextTokenizer {
    /// Train on `corpus` to a vocabulary of `vocab_size` ids (specials and bytes included; at
    /// least [`MIN_VOCAB`]). Training stops early when no pair occurs twice.
    pub fn train<'a>(
        corpus: impl Iterator<Item = &'a str>,
        vocab_size: usize,
    ) -> Result<Self, TokenError> {
        if vocab_size < MIN_VOCAB {
            return Err(TokenError::VocabTooSmall {
                what: "text",
                requested: vocab_size,
                minimum: MIN_VOCAB,
            });
        }
        let mut counts: HashMap<&'a str, u64> = HashMap::new();
        for line in corpus {
            for w in pre_tokenize(line) {
                *counts.entry(w).or_insert(0) += 1;
            }
        }
        let words = counts.into_iter().map(|(w, c)| (to_symbols(w), c));
        let bpe = Bpe::train(256, words, vocab_size - N_SPECIAL as usize, 2)?;
        Ok(TextTokenizer { bpe })
    }

    /// A tokenizer with no merges (bytes only), for tests and as a fallback.
    pub fn bytes_only() -> Self {
        TextTokenizer {
            bpe: Bpe::from_merges(256, Vec::new()).expect("an empty merge table is valid"),
        }
    }

    /// Number of ids, specials included.
    pub fn vocab_size(&self) -> usize {
        N_SPECIAL as usize + self.bpe.vocab_size()
    }

    /// Encode text (no special tokens are added).
    pub fn encode(&self, s: &str) -> Vec<u32> {
        let mut out = Vec::with_capacity(s.len() / 3 + 1);
        let mut word_ids = Vec::new();
        for w in pre_tokenize(s) {
            word_ids.clear();
            self.bpe.encode_word_into(&to_symbols(w), &mut word_ids);
            out.extend(word_ids.iter().map(|id| id + N_SPECIAL));
        }
        out
    }

    /// Append the bytes of one id to `out`; specials and unknown ids append nothing and return
    /// false.
    pub fn decode_id_into(&self, id: u32, out: &mut Vec<u8>) -> bool {
        if id < N_SPECIAL {
            return false;
        }
        let mut symbols = Vec::new();
        if !self.bpe.expand_into(id - N_SPECIAL, &mut symbols) {
            return false;
        }
        out.extend(symbols.iter().map(|&b| b as u8));
        true
    }

    /// Decode ids to text: specials and ids outside the vocabulary are skipped; invalid UTF-8
    /// (a sequence cut inside a character) is replaced by U+FFFD.
    pub fn decode(&self, ids: &[u32]) -> String {
        let mut bytes = Vec::with_capacity(ids.len() * 3);
        for &id in ids {
            self.decode_id_into(id, &mut bytes);
        }
        String::from_utf8_lossy(&bytes).into_owned()
    }

    /// The underlying merge table.
    pub fn bpe(&self) -> &Bpe {
        &self.bpe
    }
}
