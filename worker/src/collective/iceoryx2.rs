//! The same-host link: iceoryx2 shared memory.
//!
//! One publish-subscribe service per directed pair of partners (`{group}/ar/{src}-{dst}`,
//! payload `[f32]` dynamic slices, a three-word user header carrying the [`Tag`] and the piece
//! index), and one event service per rank (`{group}/ev/{rank}`) on which partners signal "a
//! segment is waiting". Bytes are written once, straight into a loaned shared-memory sample,
//! and the receiver adds (or copies) straight out of the sample into its buffer: no socket,
//! no serialisation, no buffer in between.
//!
//! A round ([`Link::exchange`]) may cut the segment into pieces of [`IceOptions::chunk_len`]
//! elements, interleaving sending its own pieces with consuming the partner's, never more
//! than [`IceOptions::window`] pieces ahead of what it has consumed (so that pieces in flight
//! could stay in the shared cache). The default is one piece per segment — one sample, one
//! copy in, one pass out: on the loaded 2-core bench host, 256 KiB–16 MiB pieces with windows
//! of 2–600 were 25–45% slower than one sample per 128 MiB segment (the peer's
//! `--chunk-len`/`--window`; the `allreduce` bench's `ice pieces` column keeps the comparison).
//!
//! Gradients must never be dropped, so safe overflow is **off** (iceoryx2's default is on)
//! and the publisher retries until delivered. That cannot block: a rank sends piece `i` only
//! once it has consumed `i − window` of its partner's pieces, and its partner does the same,
//! so at most `3·window + 1` of a rank's pieces are ever unread (two rounds overlap at most),
//! below the subscriber buffer of `3·window + 2` ([`SUBSCRIBER_BUFFER`] by default). The plain [`Link::send`] /
//! [`Link::recv`] pair sends a segment as one sample instead (both ranks of a round must use
//! the same form). Waits poll the partner's node liveness, so a killed partner gives
//! [`CollectiveError::PeerLost`] (and its stale resources are removed), a stalled one
//! [`CollectiveError::Timeout`], a set stop flag [`CollectiveError::Cancelled`]. This module
//! must not allocate per message beyond what iceoryx2 does, nor block without a deadline.

use std::fmt;
use std::time::{Duration, Instant};

use ::iceoryx2::config::Config;
use ::iceoryx2::node::{Node, NodeBuilder, NodeState, NodeView};
use ::iceoryx2::port::listener::Listener;
use ::iceoryx2::port::notifier::Notifier;
use ::iceoryx2::port::publisher::Publisher;
use ::iceoryx2::port::subscriber::Subscriber;
use ::iceoryx2::port::{BackpressureAction, BackpressureInfo};
use ::iceoryx2::prelude::{
    ipc, set_log_level, AllocationStrategy, BackpressureStrategy, CallbackProgression, LogLevel,
    NodeName, PortFactory, ServiceName,
};
use ::iceoryx2::service::port_factory::{event, publish_subscribe};

use super::{partners, tree, CollectiveError, Exchanged, Link, RecvOp, Tag, Until};

/// Pieces a rank may send ahead of the partner's pieces it has consumed, in one round, by
/// default (one: with one piece per segment, the window only sizes the queue).
pub const WINDOW: usize = 1;

/// Subscriber queue depth per directed pair with the default window (see the module doc for
/// why it suffices).
pub const SUBSCRIBER_BUFFER: usize = buffer_for(WINDOW);

/// The subscriber queue depth a window needs (the module doc's bound, plus one).
const fn buffer_for(window: usize) -> usize {
    3 * window + 2
}

/// Elements per piece of a round by default: unbounded, so a segment is one sample (see the
/// module doc for the measurement behind it).
pub const DEFAULT_CHUNK_LEN: usize = usize::MAX;

/// How often a waiting rank checks whether its partner's process is still alive.
const LIVENESS_PERIOD: Duration = Duration::from_millis(100);

/// How long a rank spins on its subscriber before it blocks on the event listener: about
/// the time a partner takes to write one piece, so that a partner running in step is waited
/// for without a wake-up.
const SPIN: Duration = Duration::from_micros(40);

/// The longest a send waits for room in a partner's queue before it fails.
const BACKPRESSURE_LIMIT: Duration = Duration::from_secs(10);

/// The piece index of a message sent whole by [`Link::send`].
const WHOLE: u64 = u64::MAX;

/// User header: the tag's two words and the piece index.
type Header = [u64; 3];
type PubSub = publish_subscribe::PortFactory<ipc::Service, [f32], Header>;

fn err(op: impl Into<String>, e: impl fmt::Debug) -> CollectiveError {
    CollectiveError::Transport {
        transport: "iceoryx2",
        op: op.into(),
        detail: format!("{e:?}"),
    }
}

/// Node name of `rank` in `group` (used to tell a partner's liveness).
fn node_name(group: &str, rank: usize) -> String {
    format!("joyra-{group}-r{rank}")
}

struct Partner {
    rank: usize,
    publisher: Publisher<ipc::Service, [f32], Header>,
    subscriber: Subscriber<ipc::Service, [f32], Header>,
    notifier: Notifier<ipc::Service>,
    out_service: PubSub,
    in_service: PubSub,
    event_service: event::PortFactory<ipc::Service>,
}

/// How an [`IceLink`] cuts rounds into pieces.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct IceOptions {
    /// Elements per piece of a round ([`DEFAULT_CHUNK_LEN`]); at least 1.
    pub chunk_len: usize,
    /// Pieces sent ahead of those consumed ([`WINDOW`]); at least 1. Every rank of a group
    /// must use the same value (it sizes the shared queues).
    pub window: usize,
}

impl Default for IceOptions {
    fn default() -> Self {
        Self {
            chunk_len: DEFAULT_CHUNK_LEN,
            window: WINDOW,
        }
    }
}

/// A connected iceoryx2 link of one rank to its all-reduce partners on this host.
pub struct IceLink {
    group: String,
    rank: usize,
    chunk_len: usize,
    window: usize,
    partners: Vec<Partner>,
    listener: Listener<ipc::Service>,
    _own_events: event::PortFactory<ipc::Service>,
    // Dropped last: ports above belong to this node.
    _node: Node<ipc::Service>,
}

impl fmt::Debug for IceLink {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("IceLink")
            .field("group", &self.group)
            .field("rank", &self.rank)
            .field(
                "partners",
                &self.partners.iter().map(|p| p.rank).collect::<Vec<_>>(),
            )
            .finish()
    }
}

fn retry<T, E: fmt::Debug>(
    what: &str,
    until: Instant,
    mut f: impl FnMut() -> Result<T, E>,
) -> Result<T, CollectiveError> {
    loop {
        match f() {
            Ok(v) => return Ok(v),
            Err(e) if Instant::now() >= until => return Err(err(what, e)),
            Err(_) => std::thread::sleep(Duration::from_millis(5)),
        }
    }
}

fn service_name(s: &str) -> Result<ServiceName, CollectiveError> {
    ServiceName::new(s).map_err(|e| err(format!("service name {s}"), e))
}

impl IceLink {
    /// Opens this rank's services and waits (at most `setup_timeout`) until every partner's
    /// ports exist. `group` must be unique per training group (it names the services);
    /// `max_len` is the largest buffer, in elements, that will be all-reduced (it bounds the
    /// size of a piece; larger buffers still work). Pieces of [`DEFAULT_CHUNK_LEN`].
    pub fn connect(
        group: &str,
        rank: usize,
        world: usize,
        max_len: usize,
        setup_timeout: Duration,
    ) -> Result<Self, CollectiveError> {
        Self::connect_with(
            group,
            rank,
            world,
            max_len,
            &IceOptions::default(),
            setup_timeout,
        )
    }

    /// [`connect`](Self::connect) with explicit [`IceOptions`].
    pub fn connect_with(
        group: &str,
        rank: usize,
        world: usize,
        max_len: usize,
        options: &IceOptions,
        setup_timeout: Duration,
    ) -> Result<Self, CollectiveError> {
        super::check_rank(rank, world)?;
        Self::connect_partners(
            group,
            rank,
            world,
            &partners(rank, world),
            max_len,
            options,
            setup_timeout,
        )
    }

    /// Connects `rank` to the given `partner_ranks` only (ranks of a larger group of `world`
    /// ranks: a host's share of a group spread over hosts). Every rank of `group` must pass
    /// the same `world` (it sizes the shared services).
    pub fn connect_partners(
        group: &str,
        rank: usize,
        world: usize,
        partner_ranks: &[usize],
        max_len: usize,
        options: &IceOptions,
        setup_timeout: Duration,
    ) -> Result<Self, CollectiveError> {
        let chunk_len = options.chunk_len.max(1);
        let window = options.window.max(1);
        let queue = buffer_for(window);
        set_log_level(LogLevel::Error);
        let until = Instant::now() + setup_timeout;
        let name = node_name(group, rank);
        let node_name = NodeName::new(&name).map_err(|e| err(format!("node name {name}"), e))?;
        let node = NodeBuilder::new()
            .name(&node_name)
            .create::<ipc::Service>()
            .map_err(|e| err(format!("create node {name}"), e))?;
        let max_nodes = world.max(2) + 2;
        let open_events = |r: usize| -> Result<event::PortFactory<ipc::Service>, CollectiveError> {
            let s = format!("joyra/{group}/ev/{r}");
            let sn = service_name(&s)?;
            retry(&format!("open event service {s}"), until, || {
                node.service_builder(&sn)
                    .event()
                    .max_notifiers(64)
                    .max_listeners(2)
                    .max_nodes(max_nodes)
                    .open_or_create()
            })
        };
        let own_events = open_events(rank)?;
        let listener = own_events
            .listener_builder()
            .create()
            .map_err(|e| err(format!("create listener joyra/{group}/ev/{rank}"), e))?;
        let open_pubsub = |src: usize, dst: usize| -> Result<PubSub, CollectiveError> {
            let s = format!("joyra/{group}/ar/{src}-{dst}");
            let sn = service_name(&s)?;
            retry(&format!("open service {s}"), until, || {
                node.service_builder(&sn)
                    .publish_subscribe::<[f32]>()
                    .user_header::<Header>()
                    .enable_safe_overflow(false)
                    .subscriber_max_buffer_size(queue)
                    .subscriber_max_borrowed_samples(2)
                    .history_size(0)
                    .max_publishers(1)
                    .max_subscribers(1)
                    .max_nodes(2)
                    .open_or_create()
            })
        };
        // A piece is the largest slice sent in a round; a larger whole-segment send grows
        // the segment (power-of-two allocation).
        let slice_len = max_len.div_ceil(2).clamp(1, chunk_len);
        let mut ps = Vec::new();
        for &peer in partner_ranks {
            let out_service = open_pubsub(rank, peer)?;
            let in_service = open_pubsub(peer, rank)?;
            let publisher = out_service
                .publisher_builder()
                .initial_max_slice_len(slice_len)
                .allocation_strategy(AllocationStrategy::PowerOfTwo)
                .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
                // The window keeps queues short, so this never runs in a working group; it
                // turns a wedged partner into an error instead of a publisher spinning forever.
                .set_backpressure_handler(|info: &BackpressureInfo| {
                    if info.elapsed_time >= BACKPRESSURE_LIMIT {
                        BackpressureAction::DiscardDataAndFail
                    } else {
                        BackpressureAction::Retry
                    }
                })
                .max_loaned_samples(2)
                .create()
                .map_err(|e| err(format!("create publisher {rank}-{peer}"), e))?;
            let subscriber = in_service
                .subscriber_builder()
                .buffer_size(queue)
                .create()
                .map_err(|e| err(format!("create subscriber {peer}-{rank}"), e))?;
            let event_service = open_events(peer)?;
            let notifier = event_service
                .notifier_builder()
                .create()
                .map_err(|e| err(format!("create notifier joyra/{group}/ev/{peer}"), e))?;
            ps.push(Partner {
                rank: peer,
                publisher,
                subscriber,
                notifier,
                out_service,
                in_service,
                event_service,
            });
        }
        // Rendezvous: every partner's subscriber, publisher and listener exists.
        loop {
            let ready = ps.iter().all(|p| {
                p.out_service.dynamic_config().number_of_subscribers() >= 1
                    && p.in_service.dynamic_config().number_of_publishers() >= 1
                    && p.event_service.dynamic_config().number_of_listeners() >= 1
            });
            if ready {
                break;
            }
            if Instant::now() >= until {
                let missing: Vec<usize> = ps
                    .iter()
                    .filter(|p| p.out_service.dynamic_config().number_of_subscribers() == 0)
                    .map(|p| p.rank)
                    .collect();
                return Err(CollectiveError::Transport {
                    transport: "iceoryx2",
                    op: format!("rendezvous of rank {rank} in group {group}"),
                    detail: format!("partners {missing:?} did not appear in {setup_timeout:?}"),
                });
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        Ok(Self {
            group: group.to_string(),
            rank,
            chunk_len,
            window,
            partners: ps,
            listener,
            _own_events: own_events,
            _node: node,
        })
    }

    fn partner(&self, peer: usize) -> Result<usize, CollectiveError> {
        self.partners
            .iter()
            .position(|p| p.rank == peer)
            .ok_or(CollectiveError::World {
                world: 0,
                rank: peer,
                reason: "not a partner of this rank on the iceoryx2 link",
            })
    }

    /// True when iceoryx2 reports `peer`'s node as dead (its process is gone); its stale
    /// resources are removed on the way.
    pub fn peer_is_dead(&self, peer: usize) -> bool {
        peer_is_dead(&self.group, peer)
    }
}

/// True when the node of `rank` in `group` is dead; removes its stale resources if so.
pub fn peer_is_dead(group: &str, rank: usize) -> bool {
    let want = node_name(group, rank);
    let mut dead = Vec::new();
    let listed = Node::<ipc::Service>::list(Config::global_config(), |state| {
        if let NodeState::Dead(view) = state {
            let matches = view
                .details()
                .as_ref()
                .is_some_and(|d| d.name().as_str() == want);
            if matches {
                dead.push(view);
            }
        }
        CallbackProgression::Continue
    });
    if listed.is_err() {
        return false;
    }
    let found = !dead.is_empty();
    for view in dead {
        if let Err(e) = view.try_remove_stale_resources() {
            tracing::warn!(node = %want, error = ?e, "could not remove a dead node's resources");
        }
    }
    found
}

/// Removes the resources of every dead iceoryx2 node whose name belongs to `group`; returns
/// how many were found. For tests and for a rank that re-forms a group after a failure.
pub fn cleanup_dead_nodes(group: &str) -> usize {
    set_log_level(LogLevel::Error);
    let prefix = format!("joyra-{group}-r");
    let mut dead = Vec::new();
    let _ = Node::<ipc::Service>::list(Config::global_config(), |state| {
        if let NodeState::Dead(view) = state {
            if view
                .details()
                .as_ref()
                .is_some_and(|d| d.name().as_str().starts_with(&prefix))
            {
                dead.push(view);
            }
        }
        CallbackProgression::Continue
    });
    let n = dead.len();
    for view in dead {
        let _ = view.try_remove_stale_resources();
    }
    n
}

type Received = ::iceoryx2::sample::Sample<ipc::Service, [f32], Header>;

impl IceLink {
    /// The next sample from partner `i`: spins for [`SPIN`], then blocks on the listener in
    /// slices, looking at the stop flag, the deadline and (every [`LIVENESS_PERIOD`]) the
    /// partner's liveness. Returns the sample and how long this rank waited for it.
    fn next_sample(
        &self,
        i: usize,
        peer: usize,
        tag: Tag,
        step: u64,
        until: &Until<'_>,
    ) -> Result<(Received, Duration), CollectiveError> {
        let subscriber = &self.partners[i].subscriber;
        let receive = || {
            subscriber
                .receive()
                .map_err(|e| err(format!("receive from rank {peer}"), e))
        };
        if let Some(sample) = receive()? {
            return Ok((sample, Duration::ZERO));
        }
        let start = Instant::now();
        let spin_until = start + SPIN;
        let mut last_check = start;
        loop {
            if let Some(sample) = receive()? {
                return Ok((sample, start.elapsed()));
            }
            let now = Instant::now();
            if now < spin_until {
                std::hint::spin_loop();
                continue;
            }
            until.check(peer, tag, step, start)?;
            if now.duration_since(last_check) >= LIVENESS_PERIOD {
                last_check = now;
                if self.peer_is_dead(peer) {
                    return Err(CollectiveError::PeerLost {
                        peer,
                        step,
                        detail: format!(
                            "iceoryx2 node {} is dead (waiting for {tag})",
                            node_name(&self.group, peer)
                        ),
                    });
                }
            }
            self.listener
                .timed_wait(|_| {}, until.slice())
                .map_err(|e| err(format!("wait for rank {peer}"), e))?;
        }
    }

    /// Loans a sample of `data.len()` floats from partner `i`'s publisher, writes `data`
    /// into it (the only copy) and sends it with `tag` and piece index `piece`.
    fn send_piece(
        &self,
        i: usize,
        tag: Tag,
        piece: u64,
        data: &[f32],
    ) -> Result<(), CollectiveError> {
        let p = &self.partners[i];
        let mut sample = p
            .publisher
            .loan_slice_uninit(data.len())
            .map_err(|e| err(format!("loan {} floats for rank {}", data.len(), p.rank), e))?;
        let [w0, w1] = tag.to_words();
        *sample.user_header_mut() = [w0, w1, piece];
        sample
            .write_from_slice(data)
            .send()
            .map_err(|e| err(format!("send {tag} piece {piece} to rank {}", p.rank), e))?;
        Ok(())
    }

    fn notify(&self, i: usize) -> Result<(), CollectiveError> {
        let p = &self.partners[i];
        p.notifier
            .notify()
            .map_err(|e| err(format!("notify rank {}", p.rank), e))?;
        Ok(())
    }
}

/// Checks that `sample` is piece `piece` of `tag` from `peer` with `len` floats, and applies
/// it to `dst` by `op`, straight out of shared memory.
fn apply_sample(
    peer: usize,
    tag: Tag,
    piece: u64,
    sample: &Received,
    op: RecvOp,
    dst: &mut [f32],
) -> Result<(), CollectiveError> {
    let [w0, w1, got_piece] = *sample.user_header();
    let got = Tag::from_words([w0, w1])
        .ok_or_else(|| err(format!("header from rank {peer}"), [w0, w1, got_piece]))?;
    if got != tag {
        return Err(CollectiveError::Protocol {
            peer,
            expected: tag,
            got,
        });
    }
    if got_piece != piece {
        return Err(err(
            format!("piece order from rank {peer} ({tag})"),
            format!("expected piece {piece}, got {got_piece}"),
        ));
    }
    let payload = sample.payload();
    if payload.len() != dst.len() {
        return Err(CollectiveError::Length {
            what: "iceoryx2 segment from rank",
            index: peer,
            expected: dst.len(),
            got: payload.len(),
        });
    }
    match op {
        RecvOp::Add => tree::add_assign(dst, payload),
        RecvOp::Copy => dst.copy_from_slice(payload),
    }
    Ok(())
}

impl Link for IceLink {
    fn send(&mut self, peer: usize, tag: Tag, data: &[f32]) -> Result<u64, CollectiveError> {
        let i = self.partner(peer)?;
        self.send_piece(i, tag, WHOLE, data)?;
        self.notify(i)?;
        Ok((data.len() * 4) as u64)
    }

    fn recv(
        &mut self,
        peer: usize,
        tag: Tag,
        step: u64,
        until: &Until<'_>,
        op: RecvOp,
        dst: &mut [f32],
    ) -> Result<Duration, CollectiveError> {
        let i = self.partner(peer)?;
        let (sample, waited) = self.next_sample(i, peer, tag, step, until)?;
        apply_sample(peer, tag, WHOLE, &sample, op, dst)?;
        Ok(waited)
    }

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
        let i = self.partner(peer)?;
        let c = self.chunk_len;
        let (n_send, n_recv) = (data.len().div_ceil(c), dst.len().div_ceil(c));
        let mut out = Exchanged::default();
        let (mut sent, mut got) = (0usize, 0usize);
        while sent < n_send || got < n_recv {
            // Send what the window allows (the partner's lengths are ours swapped, so the
            // counts differ by at most one and this never stalls once all is received).
            let before = sent;
            while sent < n_send && sent < got + self.window {
                let piece = &data[sent * c..(sent + 1).saturating_mul(c).min(data.len())];
                self.send_piece(i, tag, sent as u64, piece)?;
                out.bytes_sent += (piece.len() * 4) as u64;
                out.messages += 1;
                sent += 1;
            }
            if sent > before {
                self.notify(i)?;
            }
            if got < n_recv {
                let (sample, waited) = self.next_sample(i, peer, tag, step, until)?;
                out.wait += waited;
                let range = got * c..(got + 1).saturating_mul(c).min(dst.len());
                apply_sample(peer, tag, got as u64, &sample, op, &mut dst[range])?;
                got += 1;
            }
        }
        Ok(out)
    }
}
