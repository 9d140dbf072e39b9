//! Collectives: the all-reduce that sums every rank's gradient in a fixed order.
//!
//! The algorithm ([`RecursiveHalving`]) is written once, over a [`Link`] that moves segments
//! between two ranks: recursive-halving reduce-scatter with *growing* partner distance
//! (r⊕1, r⊕2, r⊕4, …) followed by a recursive-doubling all-gather. Every addition it performs
//! is one node of the fixed balanced tree over the ranks' leaf sums (see [`tree`]), so for any
//! power-of-two world size the result has the same bits as one process summing all micro-batch
//! gradients with [`tree::tree_sum`]. Links: [`iceoryx2::IceLink`] (same host, shared memory),
//! [`zenoh::ZenohLink`] (across hosts, TCP), [`hier::HierLink`] (host-major ranks: the first
//! levels over iceoryx2, the rest over zenoh). [`Local`] is the W = 1 collective.
//!
//! Every wait is bounded: a lost or stalled peer gives [`CollectiveError::Timeout`] or
//! [`CollectiveError::PeerLost`], never a hang. This module must not decide membership or
//! retry: the rank loop reports the error and the coordinator re-forms the group.

pub mod hier;
pub mod iceoryx2;
pub mod tree;
pub mod zenoh;

use std::fmt;
use std::time::{Duration, Instant};

/// What went wrong in a collective, naming the peer, step and round where it did.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum CollectiveError {
    /// A peer's segment did not arrive before the deadline.
    #[error("timed out after {waited_ms} ms waiting for rank {peer} at step {step} ({phase} round {round})")]
    Timeout {
        /// The rank waited for.
        peer: usize,
        /// The training step label set with [`Collective::set_step`].
        step: u64,
        /// The tree level (0 = partner distance 1).
        round: u8,
        /// Reduce-scatter or all-gather.
        phase: Phase,
        /// How long this wait lasted, in milliseconds.
        waited_ms: u64,
    },
    /// The transport saw the peer's process or session disappear.
    #[error("rank {peer} was lost at step {step}: {detail}")]
    PeerLost {
        /// The rank that disappeared.
        peer: usize,
        /// The training step label.
        step: u64,
        /// What the transport observed.
        detail: String,
    },
    /// A buffer or message had the wrong number of elements.
    #[error("{what} {index}: expected {expected} elements, got {got}")]
    Length {
        /// Which buffer.
        what: &'static str,
        /// Its index (leaf, bucket or message number).
        index: usize,
        /// The expected element count.
        expected: usize,
        /// The element count seen.
        got: usize,
    },
    /// A tree sum was finished without any leaf.
    #[error("a tree sum needs at least one leaf")]
    NoLeaves,
    /// The world size is not supported (the fixed tree needs a power of two).
    #[error("world size {world} (rank {rank}) is not supported: {reason}")]
    World {
        /// The world size given.
        world: usize,
        /// The rank given.
        rank: usize,
        /// Why not.
        reason: &'static str,
    },
    /// A peer sent a message the protocol did not expect next.
    #[error("rank {peer} sent {got}, expected {expected}")]
    Protocol {
        /// The sender.
        peer: usize,
        /// The tag this rank waited for.
        expected: Tag,
        /// The tag that came.
        got: Tag,
    },
    /// The transport itself failed (service creation, loan, send, session).
    #[error("{transport}: {op}: {detail}")]
    Transport {
        /// `iceoryx2` or `zenoh`.
        transport: &'static str,
        /// The operation, with the service or key it was on.
        op: String,
        /// The transport's own message.
        detail: String,
    },
}

/// The two phases of the all-reduce.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Phase {
    /// Recursive-halving reduce-scatter: segments are added.
    ReduceScatter = 0,
    /// Recursive-doubling all-gather: finished segments are copied.
    AllGather = 1,
}

impl fmt::Display for Phase {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Phase::ReduceScatter => "reduce-scatter",
            Phase::AllGather => "all-gather",
        })
    }
}

/// Identifies one message of the protocol; both ends compute it, so a mismatch is a bug or a
/// peer from another group and is reported, never silently summed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Tag {
    /// The collective call's sequence number in this group (0, 1, 2, … on every rank).
    pub seq: u64,
    /// The phase.
    pub phase: Phase,
    /// The tree level.
    pub round: u8,
    /// The bucket within a bucketed call (0 for a plain call).
    pub bucket: u32,
}

impl Tag {
    /// Packs the tag into two words (for message headers).
    pub fn to_words(self) -> [u64; 2] {
        [
            self.seq,
            ((self.phase as u64) << 40) | ((self.round as u64) << 32) | self.bucket as u64,
        ]
    }

    /// Unpacks [`to_words`](Self::to_words); `None` for an unknown phase.
    pub fn from_words(w: [u64; 2]) -> Option<Self> {
        let phase = match (w[1] >> 40) & 0xff {
            0 => Phase::ReduceScatter,
            1 => Phase::AllGather,
            _ => return None,
        };
        Some(Self {
            seq: w[0],
            phase,
            round: ((w[1] >> 32) & 0xff) as u8,
            bucket: (w[1] & 0xffff_ffff) as u32,
        })
    }
}

impl fmt::Display for Tag {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "call {} {} round {} bucket {}",
            self.seq, self.phase, self.round, self.bucket
        )
    }
}

/// What one collective call cost.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct CommStats {
    /// Payload bytes this rank sent.
    pub bytes_sent: u64,
    /// Payload bytes this rank received.
    pub bytes_received: u64,
    /// Messages sent.
    pub messages: u64,
    /// Wall time of the call.
    pub elapsed: Duration,
    /// Of which blocked waiting for peers.
    pub wait: Duration,
}

impl CommStats {
    /// Adds another call's figures to these.
    pub fn merge(&mut self, other: &CommStats) {
        self.bytes_sent += other.bytes_sent;
        self.bytes_received += other.bytes_received;
        self.messages += other.messages;
        self.elapsed += other.elapsed;
        self.wait += other.wait;
    }
}

/// An all-reduce over the ranks of one group.
pub trait Collective {
    /// This rank, in `0..world()`.
    fn rank(&self) -> usize;
    /// The number of ranks.
    fn world(&self) -> usize;
    /// Labels the following calls with the training step (it appears in errors).
    fn set_step(&mut self, step: u64);
    /// Replaces `buf` on every rank with the fixed-tree sum of all ranks' `buf`, or fails within
    /// `deadline` (measured from the call).
    fn all_reduce_sum(
        &mut self,
        buf: &mut [f32],
        deadline: Duration,
    ) -> Result<CommStats, CollectiveError>;
    /// The same, reducing `buf` in buckets of `bucket_len` elements (the last may be shorter),
    /// each its own exchange. The bits equal [`all_reduce_sum`](Self::all_reduce_sum)'s: the
    /// tree is per element. `deadline` bounds the whole call.
    fn all_reduce_sum_bucketed(
        &mut self,
        buf: &mut [f32],
        bucket_len: usize,
        deadline: Duration,
    ) -> Result<CommStats, CollectiveError>;
}

/// The collective of a single rank (W = 1): the sum is the buffer itself.
#[derive(Debug, Default)]
pub struct Local;

impl Collective for Local {
    fn rank(&self) -> usize {
        0
    }
    fn world(&self) -> usize {
        1
    }
    fn set_step(&mut self, _step: u64) {}
    fn all_reduce_sum(
        &mut self,
        _buf: &mut [f32],
        _deadline: Duration,
    ) -> Result<CommStats, CollectiveError> {
        Ok(CommStats::default())
    }
    fn all_reduce_sum_bucketed(
        &mut self,
        _buf: &mut [f32],
        _bucket_len: usize,
        _deadline: Duration,
    ) -> Result<CommStats, CollectiveError> {
        Ok(CommStats::default())
    }
}

/// What a receiver does with an arriving segment.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RecvOp {
    /// `dst[i] = dst[i] + msg[i]` (reduce-scatter).
    Add,
    /// `dst[i] = msg[i]` (all-gather).
    Copy,
}

/// Moves segments between this rank and its partners: the transport under [`RecursiveHalving`].
pub trait Link {
    /// Sends `data` to `peer` under `tag`; returns the payload bytes sent.
    fn send(&mut self, peer: usize, tag: Tag, data: &[f32]) -> Result<u64, CollectiveError>;
    /// Waits (until `deadline`) for `peer`'s message `tag`, and applies it to `dst` by `op`.
    /// Returns how long it blocked. `step` labels errors.
    fn recv(
        &mut self,
        peer: usize,
        tag: Tag,
        step: u64,
        deadline: Instant,
        op: RecvOp,
        dst: &mut [f32],
    ) -> Result<Duration, CollectiveError>;
}

/// The partner ranks of `rank` in a world of `world` ranks: `rank ⊕ 2^k` for every level.
pub fn partners(rank: usize, world: usize) -> Vec<usize> {
    let mut out = Vec::new();
    let mut d = 1;
    while d < world {
        out.push(rank ^ d);
        d <<= 1;
    }
    out
}

/// Checks that `world` is a power of two and `rank < world`; returns log2(world).
pub fn check_world(rank: usize, world: usize) -> Result<u32, CollectiveError> {
    if world == 0 || !world.is_power_of_two() {
        return Err(CollectiveError::World {
            world,
            rank,
            reason: "the fixed reduction tree needs a power-of-two world size",
        });
    }
    if rank >= world {
        return Err(CollectiveError::World {
            world,
            rank,
            reason: "rank must be below the world size",
        });
    }
    Ok(world.trailing_zeros())
}

/// Recursive-halving reduce-scatter + recursive-doubling all-gather over a [`Link`].
#[derive(Debug)]
pub struct RecursiveHalving<L> {
    link: L,
    rank: usize,
    world: usize,
    levels: u32,
    seq: u64,
    step: u64,
}

impl<L: Link> RecursiveHalving<L> {
    /// Wraps a connected link; `world` must be a power of two.
    pub fn new(link: L, rank: usize, world: usize) -> Result<Self, CollectiveError> {
        let levels = check_world(rank, world)?;
        Ok(Self {
            link,
            rank,
            world,
            levels,
            seq: 0,
            step: 0,
        })
    }

    /// The link underneath.
    pub fn link(&self) -> &L {
        &self.link
    }

    fn reduce_one(
        &mut self,
        buf: &mut [f32],
        bucket: u32,
        deadline: Instant,
        stats: &mut CommStats,
    ) -> Result<(), CollectiveError> {
        let seq = self.seq;
        let (mut lo, mut hi) = (0usize, buf.len());
        let mut ranges = Vec::with_capacity(self.levels as usize);
        for k in 0..self.levels {
            let d = 1usize << k;
            let peer = self.rank ^ d;
            let mid = lo + (hi - lo) / 2;
            let (keep, give) = if self.rank & d == 0 {
                (lo..mid, mid..hi)
            } else {
                (mid..hi, lo..mid)
            };
            let tag = Tag {
                seq,
                phase: Phase::ReduceScatter,
                round: k as u8,
                bucket,
            };
            stats.bytes_sent += self.link.send(peer, tag, &buf[give.clone()])?;
            stats.messages += 1;
            stats.wait += self.link.recv(
                peer,
                tag,
                self.step,
                deadline,
                RecvOp::Add,
                &mut buf[keep.clone()],
            )?;
            stats.bytes_received += (keep.len() * 4) as u64;
            ranges.push((lo, hi));
            (lo, hi) = (keep.start, keep.end);
        }
        for k in (0..self.levels).rev() {
            let d = 1usize << k;
            let peer = self.rank ^ d;
            let (plo, phi) = ranges[k as usize];
            let other = if lo == plo { hi..phi } else { plo..lo };
            let tag = Tag {
                seq,
                phase: Phase::AllGather,
                round: k as u8,
                bucket,
            };
            stats.bytes_sent += self.link.send(peer, tag, &buf[lo..hi])?;
            stats.messages += 1;
            stats.wait += self.link.recv(
                peer,
                tag,
                self.step,
                deadline,
                RecvOp::Copy,
                &mut buf[other.clone()],
            )?;
            stats.bytes_received += (other.len() * 4) as u64;
            (lo, hi) = (plo, phi);
        }
        Ok(())
    }
}

impl<L: Link> Collective for RecursiveHalving<L> {
    fn rank(&self) -> usize {
        self.rank
    }
    fn world(&self) -> usize {
        self.world
    }
    fn set_step(&mut self, step: u64) {
        self.step = step;
    }
    fn all_reduce_sum(
        &mut self,
        buf: &mut [f32],
        deadline: Duration,
    ) -> Result<CommStats, CollectiveError> {
        let len = buf.len().max(1);
        self.all_reduce_sum_bucketed(buf, len, deadline)
    }
    fn all_reduce_sum_bucketed(
        &mut self,
        buf: &mut [f32],
        bucket_len: usize,
        deadline: Duration,
    ) -> Result<CommStats, CollectiveError> {
        let start = Instant::now();
        let until = start + deadline;
        let mut stats = CommStats::default();
        if self.world > 1 && !buf.is_empty() {
            for (b, chunk) in buf.chunks_mut(bucket_len.max(1)).enumerate() {
                self.reduce_one(chunk, b as u32, until, &mut stats)?;
            }
        }
        self.seq += 1;
        stats.elapsed = start.elapsed();
        Ok(stats)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;
    use std::sync::mpsc;

    /// An in-process link over channels, to test the algorithm apart from the transports.
    struct ChanLink {
        rank: usize,
        tx: Vec<mpsc::Sender<(usize, Tag, Vec<f32>)>>,
        rx: mpsc::Receiver<(usize, Tag, Vec<f32>)>,
        stash: HashMap<(usize, Tag), Vec<f32>>,
    }

    impl Link for ChanLink {
        fn send(&mut self, peer: usize, tag: Tag, data: &[f32]) -> Result<u64, CollectiveError> {
            self.tx[peer]
                .send((self.rank, tag, data.to_vec()))
                .map_err(|e| CollectiveError::Transport {
                    transport: "chan",
                    op: "send".into(),
                    detail: e.to_string(),
                })?;
            Ok((data.len() * 4) as u64)
        }
        fn recv(
            &mut self,
            peer: usize,
            tag: Tag,
            step: u64,
            deadline: Instant,
            op: RecvOp,
            dst: &mut [f32],
        ) -> Result<Duration, CollectiveError> {
            let msg = loop {
                if let Some(m) = self.stash.remove(&(peer, tag)) {
                    break m;
                }
                let left = deadline.saturating_duration_since(Instant::now());
                match self.rx.recv_timeout(left) {
                    Ok((src, t, m)) => {
                        self.stash.insert((src, t), m);
                    }
                    Err(_) => {
                        return Err(CollectiveError::Timeout {
                            peer,
                            step,
                            round: tag.round,
                            phase: tag.phase,
                            waited_ms: 0,
                        })
                    }
                }
            };
            match op {
                RecvOp::Add => tree::add_assign(dst, &msg),
                RecvOp::Copy => dst.copy_from_slice(&msg),
            }
            Ok(Duration::ZERO)
        }
    }

    fn data(r: usize, len: usize) -> Vec<f32> {
        (0..len)
            .map(|i| {
                let h = ((r * 7919 + i * 104729) as u32).wrapping_mul(2654435761);
                ((h >> 8) as f32 / 16777216.0 - 0.5) * 2f32.powi((h % 23) as i32 - 11)
            })
            .collect()
    }

    fn run_world(world: usize, len: usize, bucket: usize) -> Vec<Vec<f32>> {
        let mut txs = Vec::new();
        let mut rxs = Vec::new();
        for _ in 0..world {
            let (tx, rx) = mpsc::channel();
            txs.push(tx);
            rxs.push(rx);
        }
        let handles: Vec<_> = rxs
            .into_iter()
            .enumerate()
            .map(|(rank, rx)| {
                let link = ChanLink {
                    rank,
                    tx: txs.clone(),
                    rx,
                    stash: HashMap::new(),
                };
                std::thread::Builder::new()
                    .name(format!("rank-{rank}"))
                    .spawn(move || {
                        let mut c = RecursiveHalving::new(link, rank, world).expect("pow2");
                        let mut buf = data(rank, len);
                        c.all_reduce_sum_bucketed(&mut buf, bucket, Duration::from_secs(20))
                            .expect("all-reduce");
                        buf
                    })
                    .expect("spawn")
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("join"))
            .collect()
    }

    #[test]
    fn recursive_halving_equals_the_fixed_tree_bit_for_bit() {
        for world in [2usize, 4, 8] {
            for (len, bucket) in [(1usize, 1usize), (13, 13), (1000, 1000), (1000, 77)] {
                let leaves: Vec<Vec<f32>> = (0..world).map(|r| data(r, len)).collect();
                let refs: Vec<&[f32]> = leaves.iter().map(|v| v.as_slice()).collect();
                let mut want = vec![0.0; len];
                tree::tree_sum(&refs, &mut want).expect("lengths");
                for (r, got) in run_world(world, len, bucket).iter().enumerate() {
                    let same = got
                        .iter()
                        .zip(&want)
                        .all(|(a, b)| a.to_bits() == b.to_bits());
                    assert!(same, "W={world} len={len} bucket={bucket} rank {r}");
                }
            }
        }
    }

    #[test]
    fn non_power_of_two_world_is_refused() {
        assert!(matches!(
            check_world(0, 3),
            Err(CollectiveError::World { world: 3, .. })
        ));
        assert!(check_world(4, 4).is_err());
        assert_eq!(check_world(3, 4).ok(), Some(2));
    }

    #[test]
    fn tags_round_trip() {
        let t = Tag {
            seq: 123456789,
            phase: Phase::AllGather,
            round: 5,
            bucket: 4000,
        };
        assert_eq!(Tag::from_words(t.to_words()), Some(t));
        assert_eq!(Tag::from_words([0, 7 << 40]), None);
    }
}
