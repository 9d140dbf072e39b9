//! Collectives: the all-reduce that sums every rank's gradient in a fixed order.
//!
//! The algorithm ([`RecursiveHalving`]) is written once, over a [`Link`] that moves segments
//! between two ranks. For a power-of-two world it is recursive-halving reduce-scatter with
//! *growing* partner distance (r⊕1, r⊕2, r⊕4, …) followed by a recursive-doubling all-gather;
//! for any other world size it is the direct reduce-scatter of [`direct`] (each segment's
//! owner gathers every rank's piece of it and sums them with the fixed tree), then a direct
//! all-gather. Either way every addition is one node of the fixed tree over the ranks' leaf
//! sums (see [`tree`]: the dyadic tree padded to the next power of two), so for any world
//! size whose ranks hold aligned power-of-two blocks of the micro-batches the result has the
//! same bits as one process summing all micro-batch gradients with [`tree::tree_sum`]. Links:
//! [`iceoryx2::IceLink`] (same host, shared memory), [`zenoh::ZenohLink`] (across hosts, TCP),
//! [`hier::HierLink`] (host-major ranks: same-host partners over iceoryx2, the rest over
//! zenoh). [`Local`] is the W = 1 collective.
//!
//! Every wait is bounded: a lost or stalled peer gives [`CollectiveError::Timeout`] or
//! [`CollectiveError::PeerLost`], never a hang; and every wait slice looks at the rank's stop
//! flag (the `_cancellable` calls), so a rank told to stop mid-collective returns
//! [`CollectiveError::Cancelled`] within a slice instead of waiting out its deadline. This
//! module must not decide membership or retry: the rank loop reports the error and the
//! coordinator re-forms the group.

pub mod delays;
pub mod direct;
pub mod hier;
pub mod iceoryx2;
pub mod tree;
pub mod zenoh;

use std::fmt;
use std::sync::atomic::{AtomicBool, Ordering};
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
    /// The rank's stop flag was set (coordinator cancel or re-form) while it waited.
    #[error("cancelled at step {step} after {waited_ms} ms waiting for rank {peer} ({phase} round {round})")]
    Cancelled {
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
    /// The world size or rank is not supported (a rank outside the world, too many ranks).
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

/// When a wait must end: at `deadline`, or as soon as `stop` is seen set. Links look at it
/// once per wait slice ([`WAIT_SLICE`] at most), so a set flag ends a wait within a slice.
#[derive(Debug, Clone, Copy)]
pub struct Until<'a> {
    /// The instant after which a wait gives [`CollectiveError::Timeout`].
    pub deadline: Instant,
    /// The rank's stop flag; `None` for a call that cannot be cancelled.
    pub stop: Option<&'a AtomicBool>,
}

/// The longest a link blocks between two looks at the deadline and the stop flag.
pub const WAIT_SLICE: Duration = Duration::from_millis(20);

impl<'a> Until<'a> {
    /// A bound with no stop flag.
    pub fn deadline(deadline: Instant) -> Self {
        Self {
            deadline,
            stop: None,
        }
    }

    /// True when the stop flag is set.
    pub fn stopped(&self) -> bool {
        self.stop.is_some_and(|s| s.load(Ordering::Relaxed))
    }

    /// `Err(Cancelled)` if the stop flag is set, else `Err(Timeout)` if the deadline has
    /// passed, else `Ok`: the check every wait slice makes. `started` is when the wait began.
    pub fn check(
        &self,
        peer: usize,
        tag: Tag,
        step: u64,
        started: Instant,
    ) -> Result<(), CollectiveError> {
        let waited_ms = started.elapsed().as_millis() as u64;
        if self.stopped() {
            return Err(CollectiveError::Cancelled {
                peer,
                step,
                round: tag.round,
                phase: tag.phase,
                waited_ms,
            });
        }
        if Instant::now() >= self.deadline {
            return Err(CollectiveError::Timeout {
                peer,
                step,
                round: tag.round,
                phase: tag.phase,
                waited_ms,
            });
        }
        Ok(())
    }

    /// How long the next blocking wait may last: until the deadline, at most [`WAIT_SLICE`].
    pub fn slice(&self) -> Duration {
        self.deadline
            .saturating_duration_since(Instant::now())
            .min(WAIT_SLICE)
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
    /// [`all_reduce_sum_bucketed`](Self::all_reduce_sum_bucketed) that also ends, with
    /// [`CollectiveError::Cancelled`], within a wait slice of `stop` being set (from another
    /// thread: the rank loop's stop flag). A group whose call was cancelled is out of step and
    /// must be re-formed. The default looks at `stop` only before the call; the collectives
    /// of this module look at it in every wait.
    fn all_reduce_sum_bucketed_cancellable(
        &mut self,
        buf: &mut [f32],
        bucket_len: usize,
        deadline: Duration,
        stop: &AtomicBool,
    ) -> Result<CommStats, CollectiveError> {
        if stop.load(Ordering::Relaxed) {
            return Err(CollectiveError::Cancelled {
                peer: self.rank(),
                step: 0,
                round: 0,
                phase: Phase::ReduceScatter,
                waited_ms: 0,
            });
        }
        self.all_reduce_sum_bucketed(buf, bucket_len, deadline)
    }
    /// [`all_reduce_sum`](Self::all_reduce_sum), cancellable by `stop` as
    /// [`all_reduce_sum_bucketed_cancellable`](Self::all_reduce_sum_bucketed_cancellable).
    fn all_reduce_sum_cancellable(
        &mut self,
        buf: &mut [f32],
        deadline: Duration,
        stop: &AtomicBool,
    ) -> Result<CommStats, CollectiveError> {
        let len = buf.len().max(1);
        self.all_reduce_sum_bucketed_cancellable(buf, len, deadline, stop)
    }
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
    fn all_reduce_sum_bucketed_cancellable(
        &mut self,
        _buf: &mut [f32],
        _bucket_len: usize,
        _deadline: Duration,
        _stop: &AtomicBool,
    ) -> Result<CommStats, CollectiveError> {
        // Nothing to wait for, so nothing to cancel: the rank loop looks at its flag itself.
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

/// What one [`Link::exchange`] moved.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Exchanged {
    /// Payload bytes sent.
    pub bytes_sent: u64,
    /// Messages sent (a link may cut a segment into several).
    pub messages: u64,
    /// Time blocked waiting for the partner.
    pub wait: Duration,
}

/// Moves segments between this rank and its partners: the transport under [`RecursiveHalving`].
pub trait Link {
    /// Sends `data` to `peer` under `tag`; returns the payload bytes sent.
    fn send(&mut self, peer: usize, tag: Tag, data: &[f32]) -> Result<u64, CollectiveError>;
    /// Waits (until `until` says stop) for `peer`'s message `tag`, and applies it to `dst` by
    /// `op`. Returns how long it blocked. `step` labels errors.
    fn recv(
        &mut self,
        peer: usize,
        tag: Tag,
        step: u64,
        until: &Until<'_>,
        op: RecvOp,
        dst: &mut [f32],
    ) -> Result<Duration, CollectiveError>;
    /// One round with `peer`: sends `data` and applies `peer`'s segment of the same round to
    /// `dst` by `op` (both ranks call it with each other's lengths: my `data.len()` is the
    /// partner's `dst.len()`). The default is [`send`](Self::send) then
    /// [`recv`](Self::recv); a link may interleave the two in pieces (iceoryx2 does, so that
    /// the bytes pass through the shared cache instead of memory).
    #[allow(clippy::too_many_arguments)]
    fn exchange(
        &mut self,
        peer: usize,
        tag: Tag,
        step: u64,
        until: &Until<'_>,
        data: &[f32],
        op: RecvOp,
        dst: &mut [f32],
    ) -> Result<Exchanged, CollectiveError> {
        let bytes_sent = self.send(peer, tag, data)?;
        let wait = self.recv(peer, tag, step, until, op, dst)?;
        Ok(Exchanged {
            bytes_sent,
            messages: 1,
            wait,
        })
    }
}

/// The partner ranks of `rank` in a world of `world` ranks: for a power of two `rank ⊕ 2^k`
/// for every level (recursive halving), otherwise every other rank (the direct algorithm).
pub fn partners(rank: usize, world: usize) -> Vec<usize> {
    if !world.is_power_of_two() {
        return (0..world).filter(|&p| p != rank).collect();
    }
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
            reason: "recursive halving needs a power-of-two world size",
        });
    }
    check_rank(rank, world)?;
    Ok(world.trailing_zeros())
}

/// Checks that `0 < world ≤` [`direct::MAX_WORLD`] and `rank < world` (any world size).
pub fn check_rank(rank: usize, world: usize) -> Result<(), CollectiveError> {
    if world == 0 || world > direct::MAX_WORLD {
        return Err(CollectiveError::World {
            world,
            rank,
            reason: "the world size must be in 1..=256",
        });
    }
    if rank >= world {
        return Err(CollectiveError::World {
            world,
            rank,
            reason: "rank must be below the world size",
        });
    }
    Ok(())
}

/// The fixed-tree all-reduce over a [`Link`]: recursive-halving reduce-scatter +
/// recursive-doubling all-gather for a power-of-two world, the [`direct`] reduce-scatter and
/// all-gather for any other.
#[derive(Debug)]
pub struct RecursiveHalving<L> {
    link: L,
    rank: usize,
    world: usize,
    /// log2(world) for a power of two; `None` runs the direct algorithm.
    levels: Option<u32>,
    seq: u64,
    step: u64,
    /// The direct algorithm's gathered pieces of this rank's segment, one slot per rank.
    scratch: Vec<f32>,
}

impl<L: Link> RecursiveHalving<L> {
    /// Wraps a connected link (its partners must be [`partners`]`(rank, world)`).
    pub fn new(link: L, rank: usize, world: usize) -> Result<Self, CollectiveError> {
        check_rank(rank, world)?;
        Ok(Self {
            link,
            rank,
            world,
            levels: world.is_power_of_two().then(|| world.trailing_zeros()),
            seq: 0,
            step: 0,
            scratch: Vec::new(),
        })
    }

    /// The link underneath.
    pub fn link(&self) -> &L {
        &self.link
    }

    /// One bucket by recursive halving and doubling, over `levels` = log2(world) levels.
    fn reduce_one(
        &mut self,
        buf: &mut [f32],
        bucket: u32,
        levels: u32,
        until: &Until<'_>,
        stats: &mut CommStats,
    ) -> Result<(), CollectiveError> {
        let seq = self.seq;
        let (mut lo, mut hi) = (0usize, buf.len());
        let mut ranges = Vec::with_capacity(levels as usize);
        for k in 0..levels {
            let d = 1usize << k;
            let peer = self.rank ^ d;
            let mid = lo + (hi - lo) / 2;
            let (low, high) = buf[lo..hi].split_at_mut(mid - lo);
            // Keep the lower half when this rank's bit for distance d is 0.
            let keep_low = self.rank & d == 0;
            let (keep, give) = if keep_low { (low, high) } else { (high, low) };
            let tag = Tag {
                seq,
                phase: Phase::ReduceScatter,
                round: k as u8,
                bucket,
            };
            let x = self
                .link
                .exchange(peer, tag, self.step, until, give, RecvOp::Add, keep)?;
            stats.bytes_sent += x.bytes_sent;
            stats.messages += x.messages;
            stats.wait += x.wait;
            stats.bytes_received += (if keep_low { mid - lo } else { hi - mid } * 4) as u64;
            ranges.push((lo, hi));
            (lo, hi) = if keep_low { (lo, mid) } else { (mid, hi) };
        }
        for k in (0..levels).rev() {
            let d = 1usize << k;
            let peer = self.rank ^ d;
            let (plo, phi) = ranges[k as usize];
            let tag = Tag {
                seq,
                phase: Phase::AllGather,
                round: k as u8,
                bucket,
            };
            // This rank's finished range [lo, hi) and the partner's, its other side in [plo, phi).
            let (mine, other) = if lo == plo {
                let (a, b) = buf[plo..phi].split_at_mut(hi - plo);
                (&a[..], b)
            } else {
                let (a, b) = buf[plo..phi].split_at_mut(lo - plo);
                (&b[..], a)
            };
            let received = other.len();
            let x = self
                .link
                .exchange(peer, tag, self.step, until, mine, RecvOp::Copy, other)?;
            stats.bytes_sent += x.bytes_sent;
            stats.messages += x.messages;
            stats.wait += x.wait;
            stats.bytes_received += (received * 4) as u64;
            (lo, hi) = (plo, phi);
        }
        Ok(())
    }

    fn run(
        &mut self,
        buf: &mut [f32],
        bucket_len: usize,
        deadline: Duration,
        stop: Option<&AtomicBool>,
    ) -> Result<CommStats, CollectiveError> {
        let start = Instant::now();
        let until = Until {
            deadline: start + deadline,
            stop,
        };
        let mut stats = CommStats::default();
        // The sequence number advances even when the call fails, so that a late message of a
        // failed call is never taken for one of the next.
        let seq_done = self.seq + 1;
        let result = (|| {
            if self.world > 1 && !buf.is_empty() {
                for (b, chunk) in buf.chunks_mut(bucket_len.max(1)).enumerate() {
                    match self.levels {
                        Some(levels) => {
                            self.reduce_one(chunk, b as u32, levels, &until, &mut stats)?
                        }
                        None => direct::reduce_bucket(
                            &mut self.link,
                            direct::Call {
                                rank: self.rank,
                                world: self.world,
                                seq: self.seq,
                                step: self.step,
                                bucket: b as u32,
                            },
                            chunk,
                            &mut self.scratch,
                            &until,
                            &mut stats,
                        )?,
                    }
                }
            }
            Ok(())
        })();
        self.seq = seq_done;
        result?;
        stats.elapsed = start.elapsed();
        Ok(stats)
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
        self.run(buf, len, deadline, None)
    }
    fn all_reduce_sum_bucketed(
        &mut self,
        buf: &mut [f32],
        bucket_len: usize,
        deadline: Duration,
    ) -> Result<CommStats, CollectiveError> {
        self.run(buf, bucket_len, deadline, None)
    }
    fn all_reduce_sum_bucketed_cancellable(
        &mut self,
        buf: &mut [f32],
        bucket_len: usize,
        deadline: Duration,
        stop: &AtomicBool,
    ) -> Result<CommStats, CollectiveError> {
        self.run(buf, bucket_len, deadline, Some(stop))
    }
}

#[cfg(test)]
mod testing;
