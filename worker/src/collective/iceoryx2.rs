//! The same-host link: iceoryx2 shared memory.
//!
//! One publish-subscribe service per directed pair of partners (`{group}/ar/{src}-{dst}`,
//! payload `[f32]` dynamic slices, a two-word user header carrying the [`Tag`]), and one event
//! service per rank (`{group}/ev/{rank}`) on which partners signal "a segment is waiting". A
//! segment is written once into a loaned shared-memory sample and the receiver adds (or
//! copies) straight out of the sample: no socket, no serialisation.
//!
//! Gradients must never be dropped, so safe overflow is **off** (iceoryx2's default is on)
//! and the publisher retries until delivered. That cannot block forever: the protocol is in
//! lockstep per pair, so at most two of a partner's messages are ever unread (W = 2; a few more at larger W), below the
//! subscriber buffer of [`SUBSCRIBER_BUFFER`]. Waits poll the partner's node liveness, so a
//! killed partner gives [`CollectiveError::PeerLost`] (and its stale resources are removed),
//! a stalled one [`CollectiveError::Timeout`]. This module must not allocate per message
//! beyond what iceoryx2 does, nor block without a deadline.

use std::fmt;
use std::time::{Duration, Instant};

use ::iceoryx2::config::Config;
use ::iceoryx2::node::{Node, NodeBuilder, NodeState, NodeView};
use ::iceoryx2::port::listener::Listener;
use ::iceoryx2::port::notifier::Notifier;
use ::iceoryx2::port::publisher::Publisher;
use ::iceoryx2::port::subscriber::Subscriber;
use ::iceoryx2::prelude::{
    ipc, set_log_level, AllocationStrategy, BackpressureStrategy, CallbackProgression, LogLevel,
    NodeName, PortFactory, ServiceName,
};
use ::iceoryx2::service::port_factory::{event, publish_subscribe};

use super::{partners, tree, CollectiveError, Link, RecvOp, Tag};

/// Subscriber queue depth per directed pair (see the module doc for why it suffices).
pub const SUBSCRIBER_BUFFER: usize = 4;

/// How often a waiting rank checks whether its partner's process is still alive.
const LIVENESS_PERIOD: Duration = Duration::from_millis(100);

/// The longest single blocking wait on the event listener.
const WAIT_SLICE: Duration = Duration::from_millis(20);

type Header = [u64; 2];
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

/// A connected iceoryx2 link of one rank to its recursive-halving partners on this host.
pub struct IceLink {
    group: String,
    rank: usize,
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
    /// `max_len` is the largest buffer, in elements, that will be all-reduced (larger ones
    /// still work: the publisher reallocates).
    pub fn connect(
        group: &str,
        rank: usize,
        world: usize,
        max_len: usize,
        setup_timeout: Duration,
    ) -> Result<Self, CollectiveError> {
        super::check_world(rank, world)?;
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
                    .subscriber_max_buffer_size(SUBSCRIBER_BUFFER)
                    .subscriber_max_borrowed_samples(2)
                    .history_size(0)
                    .max_publishers(1)
                    .max_subscribers(1)
                    .max_nodes(2)
                    .open_or_create()
            })
        };
        let slice_len = max_len.div_ceil(2).max(1);
        let mut ps = Vec::new();
        for peer in partners(rank, world) {
            let out_service = open_pubsub(rank, peer)?;
            let in_service = open_pubsub(peer, rank)?;
            let publisher = out_service
                .publisher_builder()
                .initial_max_slice_len(slice_len)
                .allocation_strategy(AllocationStrategy::PowerOfTwo)
                .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
                .max_loaned_samples(2)
                .create()
                .map_err(|e| err(format!("create publisher {rank}-{peer}"), e))?;
            let subscriber = in_service
                .subscriber_builder()
                .buffer_size(SUBSCRIBER_BUFFER)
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

impl Link for IceLink {
    fn send(&mut self, peer: usize, tag: Tag, data: &[f32]) -> Result<u64, CollectiveError> {
        let i = self.partner(peer)?;
        let p = &self.partners[i];
        let mut sample = p
            .publisher
            .loan_slice_uninit(data.len())
            .map_err(|e| err(format!("loan {} floats for rank {peer}", data.len()), e))?;
        *sample.user_header_mut() = tag.to_words();
        let sample = sample.write_from_slice(data);
        sample
            .send()
            .map_err(|e| err(format!("send {tag} to rank {peer}"), e))?;
        p.notifier
            .notify()
            .map_err(|e| err(format!("notify rank {peer}"), e))?;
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
        let i = self.partner(peer)?;
        let start = Instant::now();
        let mut last_check = start;
        loop {
            let received = self.partners[i]
                .subscriber
                .receive()
                .map_err(|e| err(format!("receive from rank {peer}"), e))?;
            if let Some(sample) = received {
                let got = Tag::from_words(*sample.user_header()).ok_or_else(|| {
                    err(
                        format!("header from rank {peer}"),
                        sample.user_header().to_vec(),
                    )
                })?;
                if got != tag {
                    return Err(CollectiveError::Protocol {
                        peer,
                        expected: tag,
                        got,
                    });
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
                return Ok(start.elapsed());
            }
            let now = Instant::now();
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
            if now >= deadline {
                return Err(CollectiveError::Timeout {
                    peer,
                    step,
                    round: tag.round,
                    phase: tag.phase,
                    waited_ms: start.elapsed().as_millis() as u64,
                });
            }
            let slice = deadline.saturating_duration_since(now).min(WAIT_SLICE);
            self.listener
                .timed_wait(|_| {}, slice)
                .map_err(|e| err(format!("wait for rank {peer}"), e))?;
        }
    }
}
