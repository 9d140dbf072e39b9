//! The three seed splits of scenes: `train` (data generation), `val` (every decision made
//! while developing: constants, thresholds, which checkpoint), `test` (reported tables only),
//! and [`SeedRanges`], the set of seeds a data set or a policy was trained on, which an
//! evaluation checks against the seeds it draws.
//!
//! A scene is a pure function of (task, setting, seed), so disjoint seeds are disjoint
//! scenes. The ranges are fixed here, one place, so data generation, training manifests
//! and evaluation agree without configuration.

use std::fmt;
use std::ops::Range;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

/// One of the three disjoint seed ranges.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    /// Data generation: seeds ≥ 10,000.
    Train,
    /// Development decisions: seeds 0–4,999 (the seeds earlier recipe work was tuned on).
    Val,
    /// Reported tables: seeds 5,000–9,999.
    Test,
}

impl Split {
    /// Every split, in the order train, val, test.
    pub const ALL: [Split; 3] = [Split::Train, Split::Val, Split::Test];

    /// The split's seeds.
    pub fn seeds(self) -> Range<u64> {
        match self {
            Split::Val => 0..5_000,
            Split::Test => 5_000..10_000,
            Split::Train => 10_000..u64::MAX,
        }
    }

    /// The split's first seed: where `--split NAME --seed K` starts counting (at K after it).
    pub fn first(self) -> u64 {
        self.seeds().start
    }

    /// Its name on the command line and in results (`train`, `val`, `test`).
    pub fn name(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Val => "val",
            Split::Test => "test",
        }
    }

    /// The split `seed` falls in.
    pub fn of(seed: u64) -> Split {
        Split::ALL
            .into_iter()
            .find(|s| s.seeds().contains(&seed))
            .unwrap_or(Split::Train)
    }
}

impl fmt::Display for Split {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Split {
    type Err = String;
    fn from_str(s: &str) -> Result<Split, String> {
        match s {
            "train" => Ok(Split::Train),
            "val" | "validation" => Ok(Split::Val),
            "test" => Ok(Split::Test),
            other => Err(format!("unknown split `{other}` (train, val or test)")),
        }
    }
}

/// A set of seeds as sorted, disjoint, non-adjacent half-open ranges `[start, end)`; in JSON
/// a list of `[start, end]` pairs.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(transparent)]
pub struct SeedRanges(Vec<[u64; 2]>);

impl SeedRanges {
    /// The empty set.
    pub fn new() -> SeedRanges {
        SeedRanges(Vec::new())
    }

    /// The set of `seeds` (any order, repeats allowed).
    pub fn from_seeds(seeds: impl IntoIterator<Item = u64>) -> SeedRanges {
        let mut r = SeedRanges(
            seeds
                .into_iter()
                .map(|s| [s, s.saturating_add(1)])
                .collect(),
        );
        r.normalise();
        r
    }

    /// The set of `[start, end)` pairs as a manifest stores them (any order, overlaps allowed).
    pub fn from_pairs(pairs: &[[u64; 2]]) -> SeedRanges {
        let mut r = SeedRanges(pairs.to_vec());
        r.normalise();
        r
    }

    /// The `[start, end)` pairs, sorted and disjoint.
    pub fn pairs(&self) -> Vec<[u64; 2]> {
        self.0.clone()
    }

    /// Adds `range` (empty ranges are ignored).
    pub fn insert(&mut self, range: Range<u64>) {
        if range.is_empty() {
            return;
        }
        self.0.push([range.start, range.end]);
        self.normalise();
    }

    /// The union of `self` and `other`.
    pub fn union(&self, other: &SeedRanges) -> SeedRanges {
        let mut r = SeedRanges(self.0.iter().chain(&other.0).copied().collect());
        r.normalise();
        r
    }

    fn normalise(&mut self) {
        self.0.retain(|[a, b]| a < b);
        self.0.sort_unstable();
        let mut out: Vec<[u64; 2]> = Vec::with_capacity(self.0.len());
        for [a, b] in self.0.drain(..) {
            match out.last_mut() {
                Some(last) if a <= last[1] => last[1] = last[1].max(b),
                _ => out.push([a, b]),
            }
        }
        self.0 = out;
    }

    /// No seed at all.
    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }

    /// The ranges, sorted.
    pub fn ranges(&self) -> impl Iterator<Item = Range<u64>> + '_ {
        self.0.iter().map(|&[a, b]| a..b)
    }

    /// Whether `seed` is in the set.
    pub fn contains(&self, seed: u64) -> bool {
        self.ranges().any(|r| r.contains(&seed))
    }

    /// The part of the set inside `range`.
    pub fn intersect(&self, range: Range<u64>) -> SeedRanges {
        let mut r = SeedRanges(
            self.0
                .iter()
                .map(|&[a, b]| [a.max(range.start), b.min(range.end)])
                .collect(),
        );
        r.normalise();
        r
    }

    /// How many seeds the set holds (saturating).
    pub fn count(&self) -> u64 {
        self.0
            .iter()
            .fold(0u64, |n, [a, b]| n.saturating_add(b - a))
    }
}

impl fmt::Display for SeedRanges {
    /// `10000–10079, 20000` (inclusive ends), `none` when empty.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.0.is_empty() {
            return f.write_str("none");
        }
        for (i, [a, b]) in self.0.iter().enumerate() {
            if i > 0 {
                f.write_str(", ")?;
            }
            if *b == a + 1 {
                write!(f, "{a}")?;
            } else if *b == u64::MAX {
                write!(f, "{a}–")?;
            } else {
                write!(f, "{a}–{}", b - 1)?;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_splits_are_disjoint_and_cover_every_seed() {
        for (i, a) in Split::ALL.iter().enumerate() {
            for b in &Split::ALL[i + 1..] {
                let (ra, rb) = (a.seeds(), b.seeds());
                assert!(
                    ra.end <= rb.start || rb.end <= ra.start,
                    "{a} and {b} overlap"
                );
            }
        }
        for s in [0, 4_999, 5_000, 9_999, 10_000, u64::MAX - 1] {
            assert!(Split::of(s).seeds().contains(&s), "{s}");
        }
        assert_eq!(Split::of(42), Split::Val);
        assert_eq!(Split::of(7_000), Split::Test);
        assert_eq!(Split::of(10_000), Split::Train);
        assert_eq!("validation".parse::<Split>(), Ok(Split::Val));
        assert!("dev"
            .parse::<Split>()
            .unwrap_err()
            .contains("train, val or test"));
    }

    #[test]
    fn seed_ranges_merge_intersect_and_print() {
        let r = SeedRanges::from_seeds([10_003, 10_000, 10_001, 10_002, 20_000, 10_001]);
        assert_eq!(r.to_string(), "10000–10003, 20000");
        assert_eq!(r.count(), 5);
        assert!(r.contains(10_002) && !r.contains(10_004));
        let u = r.union(&SeedRanges::from_seeds([10_004, 3]));
        assert_eq!(u.to_string(), "3, 10000–10004, 20000");
        assert_eq!(u.intersect(Split::Val.seeds()).to_string(), "3");
        assert!(u.intersect(Split::Test.seeds()).is_empty());
        let json = serde_json::to_string(&u).unwrap();
        assert_eq!(json, "[[3,4],[10000,10005],[20000,20001]]");
        assert_eq!(serde_json::from_str::<SeedRanges>(&json).unwrap(), u);
        assert_eq!(SeedRanges::new().to_string(), "none");
    }
}
