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
//! Both phases run in the `W − 1` rounds of the shift schedule ([`shift_partners`]): in round
//! `j` rank `r` sends to `r + j` and receives from `r − j` (mod `W`), so every rank is busy in
//! every round and at most one message per directed pair and phase is in flight (a link needs
//! no more buffering than recursive halving needs). Each rank sends and receives
//! `(W − 1)/W · S` bytes per phase for a bucket of `S` bytes, the volume of a ring, in `W − 1`
//! messages per phase instead of `log2 W`. (A first version paired ranks by the round-robin
//! tournament, one exchange a round: for odd W a rank idles each round and the rounds
//! serialise; W = 3 over iceoryx2 reached 0.26–0.31 GB/s busbw against 0.59–0.65 for W = 4.)

use std::ops::Range;

use super::{tree, CollectiveError, CommStats, Link, Phase, RecvOp, Tag, Until};

/// The largest world size the round numbers of a [`Tag`] can label.
pub const MAX_WORLD: usize = 256;

/// Segment `s` of a bucket of `len` elements cut into `world` contiguous segments whose
/// lengths differ by at most one.
pub fn segment(len: usize, s: usize, world: usize) -> Range<usize> {
    s * len / world..(s + 1) * len / world
}

/// The ranks `rank` sends to and receives from in round `round` (1 ≤ round < world) of the
/// shift schedule: `rank + round` and `rank − round` (mod world). Every rank is busy in every
/// round, and over the `world − 1` rounds it sends to and receives from every other rank once.
pub fn shift_partners(rank: usize, world: usize, round: usize) -> (usize, usize) {
    (
        (rank + round) % world,
        (rank + world - round % world) % world,
    )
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
    for round in 1..world {
        let (to, from) = shift_partners(rank, world, round);
        let tag = call.tag(Phase::ReduceScatter, round);
        stats.bytes_sent += link.send(to, tag, &buf[segment(len, to, world)])?;
        stats.messages += 1;
        let slot = &mut scratch[from * seg..(from + 1) * seg];
        stats.wait += link.recv(from, tag, call.step, until, RecvOp::Copy, slot)?;
        stats.bytes_received += (seg * 4) as u64;
    }
    if seg > 0 {
        tree::fold_slots(scratch, seg);
        buf[mine.clone()].copy_from_slice(&scratch[..seg]);
    }
    for round in 1..world {
        let (to, from) = shift_partners(rank, world, round);
        let tag = call.tag(Phase::AllGather, round);
        stats.bytes_sent += link.send(to, tag, &buf[mine.clone()])?;
        stats.messages += 1;
        let theirs = segment(len, from, world);
        let received = theirs.len();
        stats.wait += link.recv(from, tag, call.step, until, RecvOp::Copy, &mut buf[theirs])?;
        stats.bytes_received += (received * 4) as u64;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shift_schedule_pairs_every_send_with_its_receive_once() {
        for world in 2..=17usize {
            let mut sent = vec![vec![0u32; world]; world];
            for round in 1..world {
                for (r, row) in sent.iter_mut().enumerate() {
                    let (to, from) = shift_partners(r, world, round);
                    assert_ne!(to, r, "W={world} round {round}");
                    // Whom r sends to this round receives from r this round.
                    assert_eq!(shift_partners(to, world, round).1, r, "W={world}");
                    assert_ne!(from, r);
                    row[to] += 1;
                }
            }
            for (r, row) in sent.iter().enumerate() {
                for (p, &n) in row.iter().enumerate() {
                    assert_eq!(n, u32::from(p != r), "W={world}: {r} sent to {p} {n} times");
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
