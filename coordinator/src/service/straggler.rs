//! Stragglers: which rank of a running group holds the others up.
//!
//! Every step, rank 0's metrics carry two figures per rank of the previous step: its busy
//! time (wall time less the time it waited for peers; `StepMetrics::rank_busy_ms`) and how
//! long its cross-host messages took to arrive (`rank_delay_ms`). A rank on a slow host is
//! busy longer while the others wait for it; a rank behind a slow link sends messages that
//! queue at its end. The coordinator keeps an exponentially weighted moving average of each
//! per rank and names a rank whose average is at least [`FACTOR`] times the group's median
//! (and [`FLOOR_MS`] above it, so that sub-millisecond noise names nobody) as a straggler,
//! in the job's status message and once in its log. It must not act on it: a straggler
//! slows the job but does not fail it.

/// The weight of a new step in the moving averages.
pub const ALPHA: f64 = 0.3;
/// How many times the group's median makes a straggler.
pub const FACTOR: f64 = 1.5;
/// How far above the median (ms) a straggler must also be.
pub const FLOOR_MS: f64 = 5.0;
/// Steps averaged before any rank is named (the first steps warm caches and connections).
pub const WARMUP_STEPS: u32 = 3;

/// What a straggler is slow at.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Slow {
    /// Its own work: busy time a step.
    Busy,
    /// Its link: the delay of its messages.
    Link,
}

/// Per-rank moving averages of one group's timings.
#[derive(Debug, Default, Clone)]
pub struct BusyTimes {
    busy: Vec<f64>,
    delay: Vec<f64>,
    steps: u32,
    /// The rank named last, so that the log says it once.
    named: Option<usize>,
}

/// A rank the others wait for.
#[derive(Debug, Clone, PartialEq)]
pub struct Straggler {
    /// Its rank in the group.
    pub rank: usize,
    /// What it is slow at.
    pub slow: Slow,
    /// Its average, ms.
    pub ms: f64,
    /// The group's median average, ms.
    pub median_ms: f64,
}

impl Straggler {
    /// How many times the median it is.
    pub fn ratio(&self) -> f64 {
        self.ms / self.median_ms.max(1e-3)
    }

    /// What it is, for a person: `"{who} is busy …"` or `"{who}: its messages take …"`.
    pub fn describe(&self, who: &str) -> String {
        match self.slow {
            Slow::Busy => format!(
                "straggler: {who} is busy {:.0} ms a step, {:.1}× the group's median of {:.1} ms",
                self.ms,
                self.ratio(),
                self.median_ms
            ),
            Slow::Link => format!(
                "straggler: {who}: its messages take {:.1} ms to arrive, {:.1}× the group's \
                 median of {:.1} ms (a slow link)",
                self.ms,
                self.ratio(),
                self.median_ms
            ),
        }
    }
}

fn ewma(avg: &mut Vec<f64>, new: &[f64]) {
    if avg.len() != new.len() {
        *avg = new.to_vec();
    } else {
        for (e, &b) in avg.iter_mut().zip(new) {
            *e += ALPHA * (b - *e);
        }
    }
}

/// The rank furthest above the median of `avg`, if it is a straggler: (rank, value, median).
fn outlier(avg: &[f64]) -> Option<(usize, f64, f64)> {
    if avg.len() < 2 {
        return None;
    }
    let mut sorted = avg.to_vec();
    sorted.sort_by(f64::total_cmp);
    let n = sorted.len();
    let median = if n % 2 == 1 {
        sorted[n / 2]
    } else {
        (sorted[n / 2 - 1] + sorted[n / 2]) / 2.0
    };
    let (rank, &v) = avg.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1))?;
    (v >= FACTOR * median && v - median >= FLOOR_MS).then_some((rank, v, median))
}

impl BusyTimes {
    /// Forgets the group (a new one formed).
    pub fn reset(&mut self) {
        *self = Self::default();
    }

    /// Takes one step's busy times and message delays (rank order; a group's first step
    /// has no busy times and is skipped) and returns the straggler, if there is one now, and
    /// whether it is newly named. A slow link is looked for first: its rank's busy time is
    /// often normal (its sends queue, it waits like the others).
    pub fn observe(&mut self, busy_ms: &[f64], delay_ms: &[f64]) -> (Option<Straggler>, bool) {
        if busy_ms.len() < 2 || busy_ms.iter().all(|&b| b <= 0.0) {
            return (None, false);
        }
        if self.busy.len() != busy_ms.len() {
            self.steps = 0;
        }
        ewma(&mut self.busy, busy_ms);
        if delay_ms.len() == busy_ms.len() {
            ewma(&mut self.delay, delay_ms);
        }
        self.steps += 1;
        if self.steps < WARMUP_STEPS {
            return (None, false);
        }
        let found = outlier(&self.delay)
            .map(|o| (o, Slow::Link))
            .or_else(|| outlier(&self.busy).map(|o| (o, Slow::Busy)));
        let Some(((rank, ms, median_ms), slow)) = found else {
            self.named = None;
            return (None, false);
        };
        let fresh = self.named != Some(rank);
        self.named = Some(rank);
        (
            Some(Straggler {
                rank,
                slow,
                ms,
                median_ms,
            }),
            fresh,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_rank_well_above_the_median_is_named_once() {
        let mut t = BusyTimes::default();
        assert_eq!(t.observe(&[0.0, 0.0, 0.0], &[]), (None, false));
        let mut named = 0;
        for _ in 0..10 {
            let (s, fresh) = t.observe(&[100.0, 110.0, 400.0], &[]);
            if let Some(s) = s {
                assert_eq!(s.rank, 2);
                assert!(s.ratio() > 3.0, "{s:?}");
            }
            named += usize::from(fresh);
        }
        assert_eq!(named, 1, "named once while it stays slow");
        // It recovers: no straggler once its average falls under 1.5× the median.
        let mut last = None;
        for _ in 0..20 {
            last = t.observe(&[100.0, 110.0, 105.0], &[]).0;
        }
        assert_eq!(last, None);
    }

    #[test]
    fn an_even_group_takes_the_mean_of_the_middle_two() {
        let mut t = BusyTimes::default();
        let mut s = None;
        for _ in 0..5 {
            s = t.observe(&[100.0, 100.0, 100.0, 300.0], &[]).0;
        }
        let s = s.expect("rank 3 is slow");
        assert_eq!((s.rank, s.median_ms, s.slow), (3, 100.0, Slow::Busy));
        // Within 1.5×: nobody.
        let mut t = BusyTimes::default();
        for _ in 0..5 {
            assert_eq!(t.observe(&[100.0, 120.0, 130.0, 140.0], &[]).0, None);
        }
    }

    #[test]
    fn a_slow_link_is_named_by_its_delays_and_noise_names_nobody() {
        let mut t = BusyTimes::default();
        let mut s = None;
        for _ in 0..5 {
            s = t.observe(&[20.0, 21.0, 19.0], &[0.4, 0.5, 60.0]).0;
        }
        let s = s.expect("rank 2's link is slow");
        assert_eq!((s.rank, s.slow), (2, Slow::Link));
        assert!(
            s.describe("w3").contains("slow link"),
            "{}",
            s.describe("w3")
        );
        // 3× the median but under a millisecond: nobody.
        let mut t = BusyTimes::default();
        for _ in 0..5 {
            assert_eq!(t.observe(&[20.0, 21.0, 19.0], &[0.1, 0.1, 0.3]).0, None);
        }
    }
}
