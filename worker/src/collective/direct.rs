//! The all-reduce for a world size that is not a power of two (3, 5, 6, …), with the bits of
//! the fixed tree.
//!
//! With `M = W·2^k` micro-batches, rank `r` holds the subtree sum of its aligned block of
//! `2^k` leaves, and what is left of the tree over `M` leaves (padded to the next power of
//! two) is the same padded tree over the `W` rank sums. Recursive halving cannot follow that
//! tree when `W` is not a power of two, so here the buffer is cut into `W` contiguous
//! segments ([`segment`]); in the reduce-scatter every rank sends each other rank its piece
//! of that rank's segment, and the owner sums the `W` pieces of its segment in rank order
//! with [`tree::fold_slots`] — the padded tree, exactly as one process would. The all-gather
//! then copies each finished segment to every rank, without arithmetic.
//!
//! Both phases run in `W − 1` (even `W`) or `W` (odd `W`) rounds of the round-robin
//! tournament ([`round_partner`]): in each round every rank exchanges with at most one partner,
//! so a link needs no more buffering than recursive halving needs. Each rank sends and
//! receives `(W − 1)/W · S` bytes per phase for a bucket of `S` bytes, the volume of a ring,
//! in `W − 1` messages per phase instead of `log2 W`.

use std::ops::Range;

use super::{tree, CollectiveError, CommStats, Link, Phase, RecvOp, Tag, Until};

/// The largest world size the round numbers of a [`Tag`] can label.
pub const MAX_WORLD: usize = 256;

/// Segment `s` of a bucket of `len` elements cut into `world` contiguous segments whose
/// lengths differ by at most one.
pub fn segment(len: usize, s: usize, world: usize) -> Range<usize> {
    s * len / world..(s + 1) * len / world
}

/// The number of rounds of the round-robin schedule for `world` ranks: `world − 1` for an
/// even world, `world` for an odd one (each rank idles in one round).
pub fn rounds(world: usize) -> usize {
    (world + (world & 1)).saturating_sub(1)
}

/// `rank`'s partner in `round` of the round-robin tournament over `world` ranks (the circle
/// method on the next even count; `None`: this rank idles this round). Symmetric: if `p` is
/// `r`'s partner then `r` is `p`'s, and over all rounds every other rank is met exactly once.
pub fn round_partner(rank: usize, world: usize, round: usize) -> Option<usize> {
    let n = world + (world & 1);
    if n < 2 {
        return None;
    }
    let m = n - 1;
    let j = round % m;
    let p = if rank == m {
        // The fixed seat meets the i with 2i ≡ j (mod m); m is odd, so 2⁻¹ = (m + 1)/2.
        j * m.div_ceil(2) % m
    } else {
        let p = (j + m - rank) % m;
        if p == rank {
            m
        } else {
            p
        }
    };
    (p < world).then_some(p)
}

/// Who is calling and which message of the protocol: the tags' fields.
#[derive(Debug, Clone, Copy)]
pub struct Call {
    /// This rank.
    pub rank: usize,
    /// The number of ranks.
    pub world: usize,
    /// The collective call's sequence number.
    pub seq: u64,
    /// The training step (labels errors).
    pub step: u64,
    /// The bucket within the call.
    pub bucket: u32,
}

impl Call {
    fn tag(&self, phase: Phase, round: usize) -> Tag {
        Tag {
            seq: self.seq,
            phase,
            round: round as u8,
            bucket: self.bucket,
        }
    }
}

/// All-reduces one bucket `buf` by the direct reduce-scatter and all-gather; `scratch` is
/// reused between calls (it grows to `world` segments).
pub fn reduce_bucket<L: Link + ?Sized>(
    link: &mut L,
    call: Call,
    buf: &mut [f32],
    scratch: &mut Vec<f32>,
    until: &Until<'_>,
    stats: &mut CommStats,
) -> Result<(), CollectiveError> {
    let (rank, world, len) = (call.rank, call.world, buf.len());
    let mine = segment(len, rank, world);
    let seg = mine.len();
    scratch.clear();
    scratch.resize(world * seg, 0.0);
    scratch[rank * seg..(rank + 1) * seg].copy_from_slice(&buf[mine.clone()]);
    for round in 0..rounds(world) {
        let Some(p) = round_partner(rank, world, round) else {
            continue;
        };
        let tag = call.tag(Phase::ReduceScatter, round);
        let give = &buf[segment(len, p, world)];
        let slot = &mut scratch[p * seg..(p + 1) * seg];
        let x = link.exchange(p, tag, call.step, until, give, RecvOp::Copy, slot)?;
        stats.bytes_sent += x.bytes_sent;
        stats.messages += x.messages;
        stats.wait += x.wait;
        stats.bytes_received += (seg * 4) as u64;
    }
    if seg > 0 {
        tree::fold_slots(scratch, seg);
        buf[mine.clone()].copy_from_slice(&scratch[..seg]);
    }
    for round in 0..rounds(world) {
        let Some(p) = round_partner(rank, world, round) else {
            continue;
        };
        let tag = call.tag(Phase::AllGather, round);
        let theirs = segment(len, p, world);
        let received = theirs.len();
        // My finished segment and the partner's, disjoint ranges of `buf` (either may be
        // empty when the bucket has fewer elements than ranks).
        let (done, other) = if mine.end <= theirs.start {
            let (a, b) = buf.split_at_mut(theirs.start);
            (&a[mine.clone()], &mut b[..received])
        } else {
            let (a, b) = buf.split_at_mut(mine.start);
            (&b[..seg], &mut a[theirs])
        };
        let x = link.exchange(p, tag, call.step, until, done, RecvOp::Copy, other)?;
        stats.bytes_sent += x.bytes_sent;
        stats.messages += x.messages;
        stats.wait += x.wait;
        stats.bytes_received += (received * 4) as u64;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_schedule_meets_every_partner_once_symmetrically() {
        for world in 1..=17usize {
            let mut met = vec![vec![0u32; world]; world];
            for round in 0..rounds(world) {
                for (r, row) in met.iter_mut().enumerate() {
                    if let Some(p) = round_partner(r, world, round) {
                        assert_ne!(p, r, "W={world} round {round}");
                        assert_eq!(round_partner(p, world, round), Some(r), "W={world}");
                        row[p] += 1;
                    }
                }
            }
            for (r, row) in met.iter().enumerate() {
                for (p, &n) in row.iter().enumerate() {
                    assert_eq!(n, u32::from(p != r), "W={world}: {r} met {p} {n} times");
                }
            }
        }
    }

    #[test]
    fn segments_partition_the_bucket() {
        for world in [3usize, 5, 6, 7] {
            for len in [0usize, 1, 5, 17, 1000] {
                let mut next = 0;
                for s in 0..world {
                    let r = segment(len, s, world);
                    assert_eq!(r.start, next);
                    assert!(r.len() <= len / world + 1);
                    next = r.end;
                }
                assert_eq!(next, len);
            }
        }
    }
}
