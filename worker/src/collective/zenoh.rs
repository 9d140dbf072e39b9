//! The across-hosts link: zenoh pub/sub over TCP between sessions in peer mode.
//!
//! Each rank's session listens on its own endpoint and connects to the endpoints of its
//! lower-ranked partners (explicit endpoints; multicast scouting and gossip off, so nothing
//! outside the group is discovered; [`ZenohLink::with_session`] instead rides an existing session, prefix `{prefix}`). A rank subscribes to `{prefix}/ar/{rank}/*` and
//! publishes to each partner on `{prefix}/ar/{peer}/{rank}` with congestion control
//! `Block` (reliable, never dropped). A message is a 24-byte header (sender, [`Tag`]) followed
//! by the segment's f32 values in the host's byte order. Messages that arrive before they are
//! wanted wait in a small stash. Each rank declares a liveliness token
//! `{prefix}/alive/{rank}`; its deletion (the process or link died) turns a wait into
//! [`CollectiveError::PeerLost`]. This module must not wait without a deadline.

use std::collections::HashMap;
use std::fmt;
use std::time::{Duration, Instant};

use ::zenoh::handlers::FifoChannelHandler;
use ::zenoh::liveliness::LivelinessToken;
use ::zenoh::pubsub::{Publisher, Subscriber};
use ::zenoh::qos::CongestionControl;
use ::zenoh::sample::{Sample, SampleKind};
use ::zenoh::{Config, Session, Wait};

use super::{tree, CollectiveError, Link, RecvOp, Tag};

const HEADER_BYTES: usize = 24;

fn err(op: impl Into<String>, e: impl fmt::Display) -> CollectiveError {
    CollectiveError::Transport {
        transport: "zenoh",
        op: op.into(),
        detail: e.to_string(),
    }
}

/// How a rank's zenoh session is configured.
#[derive(Debug, Clone)]
pub struct ZenohOptions {
    /// The zenoh endpoint of every rank of the group, indexed by rank (`tcp/127.0.0.1:7447`).
    pub endpoints: Vec<String>,
    /// Link lease in milliseconds (how soon a silent peer is declared gone).
    pub lease_ms: u64,
}

/// Builds the zenoh session configuration for `rank`: peer mode, listen on its endpoint,
/// connect to `connect_to`, scouting off.
pub fn session_config(
    listen: &str,
    connect_to: &[String],
    lease_ms: u64,
) -> Result<Config, CollectiveError> {
    let mut c = Config::default();
    let set = |c: &mut Config, k: &str, v: String| {
        c.insert_json5(k, &v)
            .map_err(|e| err(format!("config key {k} = {v}"), e))
    };
    let list = |v: &[String]| serde_json::to_string(v).unwrap_or_else(|_| "[]".into());
    set(&mut c, "mode", "\"peer\"".into())?;
    set(&mut c, "listen/endpoints", list(&[listen.to_string()]))?;
    set(&mut c, "connect/endpoints", list(connect_to))?;
    set(&mut c, "scouting/multicast/enabled", "false".into())?;
    set(&mut c, "scouting/gossip/enabled", "false".into())?;
    set(&mut c, "transport/link/tx/lease", lease_ms.to_string())?;
    set(
        &mut c,
        "connect/retry",
        "{period_init_ms: 50, period_max_ms: 500, period_increase_factor: 2}".into(),
    )?;
    Ok(c)
}

/// A connected zenoh link of one rank to a set of partners.
pub struct ZenohLink {
    group: String,
    rank: usize,
    publishers: HashMap<usize, Publisher<'static>>,
    subscriber: Subscriber<FifoChannelHandler<Sample>>,
    liveliness: Subscriber<FifoChannelHandler<Sample>>,
    _token: LivelinessToken,
    stash: HashMap<(usize, Tag), Vec<u8>>,
    lost: Vec<usize>,
    // Dropped last.
    session: Session,
}

impl fmt::Debug for ZenohLink {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("ZenohLink")
            .field("group", &self.group)
            .field("rank", &self.rank)
            .field("partners", &self.publishers.keys().collect::<Vec<_>>())
            .finish()
    }
}

impl ZenohLink {
    /// Opens `rank`'s session and waits (at most `setup_timeout`) until every rank in
    /// `partner_ranks` subscribes. `group` must be unique per training group.
    pub fn connect(
        group: &str,
        rank: usize,
        partner_ranks: &[usize],
        options: &ZenohOptions,
        setup_timeout: Duration,
    ) -> Result<Self, CollectiveError> {
        let until = Instant::now() + setup_timeout;
        let endpoint = |r: usize| {
            options
                .endpoints
                .get(r)
                .cloned()
                .ok_or(CollectiveError::World {
                    world: options.endpoints.len(),
                    rank: r,
                    reason: "no zenoh endpoint for this rank",
                })
        };
        let listen = endpoint(rank)?;
        let mut connect = Vec::new();
        for &p in partner_ranks.iter().filter(|&&p| p < rank) {
            connect.push(endpoint(p)?);
        }
        let config = session_config(&listen, &connect, options.lease_ms)?;
        let session = ::zenoh::open(config)
            .wait()
            .map_err(|e| err(format!("open session listening on {listen}"), e))?;
        Self::with_session(
            session,
            &format!("joyra/{group}"),
            rank,
            partner_ranks,
            until.saturating_duration_since(Instant::now()),
        )
    }

    /// Builds the link on an existing session (for instance the worker's control-plane
    /// session in router mode, with `prefix` = the coordinator's `Keys::collective(job,
    /// generation)`), so that no endpoint of its own is needed. Waits at most
    /// `setup_timeout` for every partner to subscribe.
    pub fn with_session(
        session: Session,
        prefix: &str,
        rank: usize,
        partner_ranks: &[usize],
        setup_timeout: Duration,
    ) -> Result<Self, CollectiveError> {
        let until = Instant::now() + setup_timeout;
        let group = prefix.trim_end_matches('/').to_string();
        let key = format!("{group}/ar/{rank}/*");
        let subscriber = session
            .declare_subscriber(key.clone())
            .wait()
            .map_err(|e| err(format!("declare subscriber {key}"), e))?;
        let alive = format!("{group}/alive/*");
        let liveliness = session
            .liveliness()
            .declare_subscriber(alive.clone())
            .wait()
            .map_err(|e| err(format!("declare liveliness subscriber {alive}"), e))?;
        let token_key = format!("{group}/alive/{rank}");
        let token = session
            .liveliness()
            .declare_token(token_key.clone())
            .wait()
            .map_err(|e| err(format!("declare token {token_key}"), e))?;
        let mut publishers = HashMap::new();
        for &p in partner_ranks {
            let k = format!("{group}/ar/{p}/{rank}");
            let publisher = session
                .declare_publisher(k.clone())
                .congestion_control(CongestionControl::Block)
                .wait()
                .map_err(|e| err(format!("declare publisher {k}"), e))?;
            publishers.insert(p, publisher);
        }
        // Rendezvous: every partner's subscriber is routed to us.
        loop {
            let mut missing = Vec::new();
            for (&p, publisher) in &publishers {
                let matching = publisher
                    .matching_status()
                    .wait()
                    .map_err(|e| err(format!("matching status to rank {p}"), e))?
                    .matching();
                if !matching {
                    missing.push(p);
                }
            }
            if missing.is_empty() {
                break;
            }
            if Instant::now() >= until {
                missing.sort_unstable();
                return Err(CollectiveError::Transport {
                    transport: "zenoh",
                    op: format!("rendezvous of rank {rank} in group {group}"),
                    detail: format!("partners {missing:?} did not subscribe in {setup_timeout:?}"),
                });
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        Ok(Self {
            group,
            rank,
            publishers,
            subscriber,
            liveliness,
            _token: token,
            stash: HashMap::new(),
            lost: Vec::new(),
            session,
        })
    }

    /// The zenoh session (for the control plane to share, if it wishes).
    pub fn session(&self) -> &Session {
        &self.session
    }

    fn poll_liveliness(&mut self) {
        while let Ok(Some(s)) = self.liveliness.try_recv() {
            if s.kind() != SampleKind::Delete {
                continue;
            }
            let key = s.key_expr().as_str();
            if let Some(r) = key.rsplit('/').next().and_then(|x| x.parse::<usize>().ok()) {
                self.lost.push(r);
            }
        }
    }

    fn decode(bytes: &[u8]) -> Option<(usize, Tag)> {
        if bytes.len() < HEADER_BYTES {
            return None;
        }
        let word = |i: usize| {
            let mut w = [0u8; 8];
            w.copy_from_slice(&bytes[i * 8..i * 8 + 8]);
            u64::from_ne_bytes(w)
        };
        let tag = Tag::from_words([word(1), word(2)])?;
        Some((word(0) as usize, tag))
    }
}

fn apply(op: RecvOp, dst: &mut [f32], body: &[u8]) {
    match (op, bytemuck::try_cast_slice::<u8, f32>(body)) {
        (RecvOp::Add, Ok(src)) => tree::add_assign(dst, src),
        (RecvOp::Copy, Ok(src)) => dst.copy_from_slice(src),
        (_, Err(_)) => {
            for (d, c) in dst.iter_mut().zip(body.chunks_exact(4)) {
                let v = f32::from_ne_bytes([c[0], c[1], c[2], c[3]]);
                match op {
                    RecvOp::Add => *d += v,
                    RecvOp::Copy => *d = v,
                }
            }
        }
    }
}

impl Link for ZenohLink {
    fn send(&mut self, peer: usize, tag: Tag, data: &[f32]) -> Result<u64, CollectiveError> {
        let publisher = self.publishers.get(&peer).ok_or(CollectiveError::World {
            world: 0,
            rank: peer,
            reason: "not a partner of this rank on the zenoh link",
        })?;
        let mut msg = Vec::with_capacity(HEADER_BYTES + data.len() * 4);
        let [w0, w1] = tag.to_words();
        for w in [self.rank as u64, w0, w1] {
            msg.extend_from_slice(&w.to_ne_bytes());
        }
        msg.extend_from_slice(bytemuck::cast_slice(data));
        publisher
            .put(msg)
            .wait()
            .map_err(|e| err(format!("put {tag} to rank {peer}"), e))?;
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
        let start = Instant::now();
        let check_len = |body: &[u8]| {
            if body.len() != dst.len() * 4 {
                Err(CollectiveError::Length {
                    what: "zenoh segment from rank",
                    index: peer,
                    expected: dst.len(),
                    got: body.len() / 4,
                })
            } else {
                Ok(())
            }
        };
        if let Some(msg) = self.stash.remove(&(peer, tag)) {
            check_len(&msg[HEADER_BYTES..])?;
            apply(op, dst, &msg[HEADER_BYTES..]);
            return Ok(start.elapsed());
        }
        loop {
            let now = Instant::now();
            if now >= deadline {
                return Err(CollectiveError::Timeout {
                    peer,
                    step,
                    round: tag.round,
                    phase: tag.phase,
                    waited_ms: start.elapsed().as_millis() as u64,
                });
            }
            let slice_end = deadline.min(now + Duration::from_millis(50));
            let got = self
                .subscriber
                .recv_deadline(slice_end)
                .map_err(|e| err(format!("receive from rank {peer}"), e))?;
            let Some(sample) = got else {
                self.poll_liveliness();
                if self.lost.contains(&peer) {
                    return Err(CollectiveError::PeerLost {
                        peer,
                        step,
                        detail: format!(
                            "zenoh liveliness token {}/alive/{peer} was dropped (waiting for {tag})",
                            self.group
                        ),
                    });
                }
                continue;
            };
            let bytes = sample.payload().to_bytes();
            let Some((src, got)) = Self::decode(&bytes) else {
                return Err(err(
                    format!("decode message on {}", sample.key_expr()),
                    "shorter than its header or unknown phase",
                ));
            };
            if src == peer && got == tag {
                let body = &bytes[HEADER_BYTES..];
                check_len(body)?;
                apply(op, dst, body);
                return Ok(start.elapsed());
            }
            if src == peer && got.seq < tag.seq {
                return Err(CollectiveError::Protocol {
                    peer,
                    expected: tag,
                    got,
                });
            }
            self.stash.insert((src, got), bytes.into_owned());
        }
    }
}
