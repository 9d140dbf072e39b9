//! Byte-pair encoding over integer symbol sequences, shared by the text tokenizer (symbols are
//! bytes) and FAST (symbols are quantised DCT coefficients).
//!
//! Training merges, greedily, the most frequent adjacent pair across all words (ties broken by
//! the smaller pair, so training is deterministic), updating pair counts incrementally for the
//! words that hold the merged pair only. Encoding applies merges in rank order (the lowest-rank
//! pair present first), as GPT-2's BPE does. This module knows nothing about what the symbols
//! mean and must not do I/O.

use std::cmp::Reverse;
use std::collections::{BinaryHeap, HashMap, HashSet};

use serde::{Deserialize, Serialize};

use super::TokenError;

/// A trained merge table. Ids `0..base_size` are the base symbols; merge `i` creates id
/// `base_size + i` from the pair `merges[i]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "BpeRepr", into = "BpeRepr")]
pub struct Bpe {
    base_size: u32,
    merges: Vec<(u32, u32)>,
    ranks: HashMap<(u32, u32), u32>,
    expansions: Vec<Vec<u32>>,
}

/// The serialised form: the base size and the merge list.
#[derive(Serialize, Deserialize)]
struct BpeRepr {
    base_size: u32,
    merges: Vec<(u32, u32)>,
}

impl From<Bpe> for BpeRepr {
    fn from(b: Bpe) -> Self {
        BpeRepr {
            base_size: b.base_size,
            merges: b.merges,
        }
    }
}

impl TryFrom<BpeRepr> for Bpe {
    type Error = TokenError;
    fn try_from(r: BpeRepr) -> Result<Self, TokenError> {
        Bpe::from_merges(r.base_size, r.merges)
    }
}

impl Bpe {
    /// A table from its merges, checked: each merge may only use ids that exist before it,
    /// and no pair may be merged twice.
    pub fn from_merges(base_size: u32, merges: Vec<(u32, u32)>) -> Result<Self, TokenError> {
        let mut ranks = HashMap::with_capacity(merges.len());
        let mut expansions: Vec<Vec<u32>> = Vec::with_capacity(merges.len());
        for (i, &(a, b)) in merges.iter().enumerate() {
            let limit = u64::from(base_size) + i as u64;
            if u64::from(a) >= limit || u64::from(b) >= limit {
                return Err(TokenError::InvalidMerge {
                    index: i,
                    reason: format!("pair ({a}, {b}) uses an id not defined before id {limit}"),
                });
            }
            if ranks.insert((a, b), i as u32).is_some() {
                return Err(TokenError::InvalidMerge {
                    index: i,
                    reason: format!("pair ({a}, {b}) merged twice"),
                });
            }
            let mut e = Vec::new();
            for id in [a, b] {
                if id < base_size {
                    e.push(id);
                } else {
                    e.extend_from_slice(&expansions[(id - base_size) as usize]);
                }
            }
            expansions.push(e);
        }
        if u64::from(base_size) + merges.len() as u64 > u64::from(u32::MAX) {
            return Err(TokenError::InvalidMerge {
                index: merges.len(),
                reason: "too many ids for u32".into(),
            });
        }
        Ok(Bpe {
            base_size,
            merges,
            ranks,
            expansions,
        })
    }

    /// Train on `words` (each a symbol sequence with its count) until the vocabulary holds
    /// `vocab_size` ids or no pair occurs at least `min_frequency` times. Merges never cross
    /// word boundaries.
    pub fn train(
        base_size: u32,
        words: impl IntoIterator<Item = (Vec<u32>, u64)>,
        vocab_size: usize,
        min_frequency: u64,
    ) -> Result<Self, TokenError> {
        if vocab_size < base_size as usize {
            return Err(TokenError::VocabTooSmall {
                what: "bpe",
                requested: vocab_size,
                minimum: base_size as usize,
            });
        }
        // Deduplicate words; sort for a deterministic layout.
        let mut counted: HashMap<Vec<u32>, u64> = HashMap::new();
        for (w, c) in words {
            if let Some((index, &symbol)) = w.iter().enumerate().find(|(_, &s)| s >= base_size) {
                return Err(TokenError::SymbolOutOfRange {
                    symbol,
                    index,
                    base_size,
                });
            }
            if c > 0 && !w.is_empty() {
                *counted.entry(w).or_insert(0) += c;
            }
        }
        let mut words: Vec<(Vec<u32>, u64)> = counted.into_iter().collect();
        words.sort();

        let mut pair_counts: HashMap<(u32, u32), i64> = HashMap::new();
        let mut where_: HashMap<(u32, u32), Vec<usize>> = HashMap::new();
        for (wi, (w, c)) in words.iter().enumerate() {
            for p in w.windows(2) {
                let pair = (p[0], p[1]);
                *pair_counts.entry(pair).or_insert(0) += *c as i64;
                where_.entry(pair).or_default().push(wi);
            }
        }
        let mut heap: BinaryHeap<(i64, Reverse<(u32, u32)>)> =
            pair_counts.iter().map(|(&p, &c)| (c, Reverse(p))).collect();

        let n_merges = vocab_size - base_size as usize;
        let mut merges: Vec<(u32, u32)> = Vec::with_capacity(n_merges);
        let min_frequency = min_frequency.max(1) as i64;
        while merges.len() < n_merges {
            let Some((count, Reverse(pair))) = heap.pop() else {
                break;
            };
            if pair_counts.get(&pair).copied().unwrap_or(0) != count {
                continue; // stale heap entry
            }
            if count < min_frequency {
                break;
            }
            let new_id = base_size + merges.len() as u32;
            merges.push(pair);
            let mut idxs = where_.remove(&pair).unwrap_or_default();
            idxs.sort_unstable();
            idxs.dedup();
            let mut changed: HashSet<(u32, u32)> = HashSet::new();
            for wi in idxs {
                let (w, c) = &words[wi];
                let c = *c as i64;
                let merged = merge_pair(w, pair, new_id);
                if merged.len() == w.len() {
                    continue;
                }
                for p in w.windows(2) {
                    let key = (p[0], p[1]);
                    if let Some(v) = pair_counts.get_mut(&key) {
                        *v -= c;
                    }
                    changed.insert(key);
                }
                for p in merged.windows(2) {
                    let key = (p[0], p[1]);
                    *pair_counts.entry(key).or_insert(0) += c;
                    where_.entry(key).or_default().push(wi);
                    changed.insert(key);
                }
                words[wi].0 = merged;
            }
            pair_counts.remove(&pair);
            for key in changed {
                if let Some(&c) = pair_counts.get(&key) {
                    if c > 0 && key != pair {
                        heap.push((c, Reverse(key)));
                    }
                }
            }
        }
        Bpe::from_merges(base_size, merges)
    }

    /// Number of base symbols.
    pub fn base_size(&self) -> u32 {
        self.base_size
    }

    /// Number of ids: base symbols plus merges.
    pub fn vocab_size(&self) -> usize {
        self.base_size as usize + self.merges.len()
    }

    /// The merge list, in rank order.
    pub fn merges(&self) -> &[(u32, u32)] {
        &self.merges
    }

    /// Encode one word (base symbols; symbols `>= base_size` pass through unmerged), appending
    /// ids to `out`.
    pub fn encode_word_into(&self, symbols: &[u32], out: &mut Vec<u32>) {
        let mut w: Vec<u32> = symbols.to_vec();
        loop {
            let best = w
                .windows(2)
                .filter_map(|p| self.ranks.get(&(p[0], p[1])).copied())
                .min();
            let Some(rank) = best else { break };
            let pair = self.merges[rank as usize];
            w = merge_pair(&w, pair, self.base_size + rank);
        }
        out.extend_from_slice(&w);
    }

    /// Encode one word into a fresh vector.
    pub fn encode_word(&self, symbols: &[u32]) -> Vec<u32> {
        let mut out = Vec::with_capacity(symbols.len());
        self.encode_word_into(symbols, &mut out);
        out
    }

    /// Append the base symbols of `id` to `out`; returns false (appending nothing) for an id
    /// outside the vocabulary.
    pub fn expand_into(&self, id: u32, out: &mut Vec<u32>) -> bool {
        if id < self.base_size {
            out.push(id);
            true
        } else if let Some(e) = self.expansions.get((id - self.base_size) as usize) {
            out.extend_from_slice(e);
            true
        } else {
            false
        }
    }
}

/// Replace every non-overlapping occurrence of `pair` (left to right) by `new_id`.
fn merge_pair(w: &[u32], pair: (u32, u32), new_id: u32) -> Vec<u32> {
    let mut out = Vec::with_capacity(w.len());
    let mut i = 0;
    while i < w.len() {
        if i + 1 < w.len() && w[i] == pair.0 && w[i + 1] == pair.1 {
            out.push(new_id);
            i += 2;
        } else {
            out.push(w[i]);
            i += 1;
        }
    }
    out
}
