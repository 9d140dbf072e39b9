//! The across-hosts link: zenoh pub/sub over TCP between sessions in peer mode.
//!
//! Each rank's session listens on its own endpoint and connects to the endpoints of its
//! lower-ranked partners (explicit endpoints; multicast scouting and gossip off, so nothing
//! outside the group is discovered; [`ZenohLink::with_session`] instead rides an existing session, prefix `{prefix}`). A rank subscribes to `{prefix}/ar/{rank}/*` and
//! publishes to each partner on `{prefix}/ar/{peer}/{rank}` with congestion control
//! `Block` (reliable, never dropped). A message is a 40-byte header (sender, [`Tag`], piece
//! index, send time: [`super::delays`]) followed by f32 values in the host's byte order. A round ([`Link::exchange`]) goes
//! in pieces of [`PIECE_LEN`] elements, interleaving this rank's puts with applying the
//! partner's pieces, at most [`WINDOW`] ahead; values are applied straight out of the slices
//! zenoh reassembled, without a contiguous copy. Messages that arrive before they are
//! wanted wait in a small stash. Each rank declares a liveliness token
//! `{prefix}/alive/{rank}`; its deletion (the process or link died) turns a wait into
//! [`CollectiveError::PeerLost`]; a set stop flag ends a wait with
//! [`CollectiveError::Cancelled`] within a slice. This module must not wait without a deadline.

use std::collections::HashMap;
use std::fmt;
use std::sync::Arc;
use std::time::{Duration, Instant};

use ::zenoh::bytes::ZBytes;
use ::zenoh::handlers::FifoChannelHandler;
use ::zenoh::liveliness::LivelinessToken;
use ::zenoh::pubsub::{Publisher, Subscriber};
use ::zenoh::qos::CongestionControl;
use ::zenoh::sample::{Sample, SampleKind};
use ::zenoh::{Config, Session, Wait};

use super::delays::{now_micros, SendDelays};
use super::{tree, CollectiveError, Exchanged, Link, RecvOp, Tag, Until};

/// Message header: sender, the tag's two words, the piece index, the send time in µs since
/// the Unix epoch (native-order u64s).
const HEADER_BYTES: usize = 40;

/// The piece index of a message sent whole by [`Link::send`].
const WHOLE: u64 = u64::MAX;

/// Pieces a rank may put ahead of the partner's pieces it has consumed, in one round (2 MiB
/// in flight at [`PIECE_LEN`]).
pub const WINDOW: usize = 32;

/// Elements per piece of a round: 64,000 bytes, so that a piece and its header fit one zenoh
/// batch (at most 65,535 bytes). zenoh then never fragments it, and the receiver applies it
/// straight from the link's receive buffer, with no reassembly copy. Measured between two
/// simulated hosts (`tests/benches/hosts_busbw.sh`, W = 2): with [`THROUGHPUT`] and this
/// window, 1.06 / 1.33 / 1.35 GB/s at 16 / 64 / 256 MiB against 0.59 / 0.55 / 0.71 for
/// 256 KiB pieces, a window of 4 and zenoh's default queues (Gloo 1.17 / 1.40 / 1.40 in the
/// same run).
pub const PIECE_LEN: usize = 16_000;

/// The zenoh settings the link needs for throughput, applied to every session it runs on
/// ([`session_config`], and the processes' own sessions: `joyra_coordinator::transport`):
/// 16 batches in the data priority's transmit queue (default 2: a blocking put waits for the
/// socket after 128 KiB) and a 1 MiB receive buffer per link (default 64 KiB).
pub const THROUGHPUT: [(&str, &str); 2] = [
    ("transport/link/tx/queue/size/data", "16"),
    ("transport/link/rx/buffer_size", "1048576"),
];

/// Sets [`THROUGHPUT`] on `c`.
pub fn set_throughput(c: &mut Config) -> Result<(), String> {
    for (k, v) in THROUGHPUT {
        c.insert_json5(k, v)
            .map_err(|e| format!("zenoh config {k} = {v}: {e}"))?;
    }
    Ok(())
}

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
    set_throughput(&mut c).map_err(|e| err("config", e))?;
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
    stash: HashMap<(usize, Tag, u64), ZBytes>,
    piece_len: usize,
    lost: Vec<usize>,
    /// Where arrival delays per sender are recorded, if anyone reads them.
    delays: Option<Arc<SendDelays>>,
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
            piece_len: PIECE_LEN,
            lost: Vec::new(),
            delays: None,
            session,
        })
    }

    /// Sets the elements per piece of a round (default [`PIECE_LEN`]; at least 1). Both ranks
    /// of a pair must use the same value.
    pub fn set_piece_len(&mut self, piece_len: usize) {
        self.piece_len = piece_len.max(1);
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

    /// Records every message's arrival delay into `delays` (see [`super::delays`]).
    pub fn set_delays(&mut self, delays: Arc<SendDelays>) {
        self.delays = Some(delays);
    }

    /// The header of a message: sender, tag, piece index and send time.
    fn decode(payload: &ZBytes) -> Option<(usize, Tag, u64, u64)> {
        let mut head = [0u8; HEADER_BYTES];
        let mut n = 0;
        for s in payload.slices() {
            let k = (HEADER_BYTES - n).min(s.len());
            head[n..n + k].copy_from_slice(&s[..k]);
            n += k;
            if n == HEADER_BYTES {
                break;
            }
        }
        if n < HEADER_BYTES {
            return None;
        }
        let word = |i: usize| {
            let mut w = [0u8; 8];
            w.copy_from_slice(&head[i * 8..i * 8 + 8]);
            u64::from_ne_bytes(w)
        };
        let tag = Tag::from_words([word(1), word(2)])?;
        Some((word(0) as usize, tag, word(3), word(4)))
    }

    /// Puts piece `piece` of `tag` (`data`) to `peer`: header and values copied once into
    /// the message, which zenoh then owns (no second copy on the way to the socket).
    fn put_piece(
        &self,
        peer: usize,
        tag: Tag,
        piece: u64,
        data: &[f32],
    ) -> Result<(), CollectiveError> {
        let publisher = self.publishers.get(&peer).ok_or(CollectiveError::World {
            world: 0,
            rank: peer,
            reason: "not a partner of this rank on the zenoh link",
        })?;
        let mut msg = Vec::with_capacity(HEADER_BYTES + data.len() * 4);
        let [w0, w1] = tag.to_words();
        for w in [self.rank as u64, w0, w1, piece, now_micros()] {
            msg.extend_from_slice(&w.to_ne_bytes());
        }
        msg.extend_from_slice(bytemuck::cast_slice(data));
        publisher
            .put(msg)
            .wait()
            .map_err(|e| err(format!("put {tag} piece {piece} to rank {peer}"), e))
    }

    /// Waits for `peer`'s piece `piece` of `tag` (from the stash, or the subscriber in wait
    /// slices that look at the stop flag, the deadline and the partner's liveliness),
    /// stashing messages that belong to later rounds. Returns the payload and the wait.
    fn take(
        &mut self,
        peer: usize,
        tag: Tag,
        piece: u64,
        step: u64,
        until: &Until<'_>,
    ) -> Result<(ZBytes, Duration), CollectiveError> {
        let start = Instant::now();
        if let Some(msg) = self.stash.remove(&(peer, tag, piece)) {
            return Ok((msg, Duration::ZERO));
        }
        loop {
            until.check(peer, tag, step, start)?;
            let slice_end = Instant::now() + until.slice();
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
            let payload = sample.payload().clone();
            let Some((src, got, got_piece, sent)) = Self::decode(&payload) else {
                return Err(err(
                    format!("decode message on {}", sample.key_expr()),
                    "shorter than its header or unknown phase",
                ));
            };
            if let Some(d) = &self.delays {
                d.record(src, sent);
            }
            if src == peer && got == tag && got_piece == piece {
                return Ok((payload, start.elapsed()));
            }
            if src == peer && (got.seq < tag.seq || (got == tag && got_piece < piece)) {
                return Err(CollectiveError::Protocol {
                    peer,
                    expected: tag,
                    got,
                });
            }
            self.stash.insert((src, got, got_piece), payload);
        }
    }
}

/// Applies a message's values (after its header) to `dst` by `op`, slice by slice as zenoh
/// reassembled them: no contiguous copy of the message first.
fn apply_payload(
    peer: usize,
    op: RecvOp,
    dst: &mut [f32],
    payload: &ZBytes,
) -> Result<(), CollectiveError> {
    let body = payload.len().saturating_sub(HEADER_BYTES);
    if body != dst.len() * 4 {
        return Err(CollectiveError::Length {
            what: "zenoh segment from rank",
            index: peer,
            expected: dst.len(),
            got: body / 4,
        });
    }
    let mut skip = HEADER_BYTES;
    let mut pos = 0usize;
    // A value split across two slices.
    let mut carry = [0u8; 4];
    let mut carried = 0usize;
    for s in payload.slices() {
        let mut s = s;
        let k = skip.min(s.len());
        s = &s[k..];
        skip -= k;
        if carried > 0 {
            let k = (4 - carried).min(s.len());
            carry[carried..carried + k].copy_from_slice(&s[..k]);
            carried += k;
            s = &s[k..];
            if carried < 4 {
                // This slice ended inside the value: the next one completes it.
                continue;
            }
            apply(op, &mut dst[pos..pos + 1], &carry);
            pos += 1;
        }
        let whole = s.len() / 4;
        apply(op, &mut dst[pos..pos + whole], &s[..whole * 4]);
        pos += whole;
        let rest = &s[whole * 4..];
        carry[..rest.len()].copy_from_slice(rest);
        carried = rest.len();
    }
    Ok(())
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
        self.put_piece(peer, tag, WHOLE, data)?;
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
        let (payload, waited) = self.take(peer, tag, WHOLE, step, until)?;
        apply_payload(peer, op, dst, &payload)?;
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
        let c = self.piece_len;
        let (n_send, n_recv) = (data.len().div_ceil(c), dst.len().div_ceil(c));
        let mut out = Exchanged::default();
        let (mut sent, mut got) = (0usize, 0usize);
        while sent < n_send || got < n_recv {
            while sent < n_send && sent < got + WINDOW {
                let piece = &data[sent * c..(sent + 1).saturating_mul(c).min(data.len())];
                self.put_piece(peer, tag, sent as u64, piece)?;
                out.bytes_sent += (piece.len() * 4) as u64;
                out.messages += 1;
                sent += 1;
            }
            if got < n_recv {
                let (payload, waited) = self.take(peer, tag, got as u64, step, until)?;
                out.wait += waited;
                let range = got * c..(got + 1).saturating_mul(c).min(dst.len());
                apply_payload(peer, op, &mut dst[range], &payload)?;
                got += 1;
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A message cut into slices at awkward byte offsets (inside the header, inside values),
    /// as zenoh's reassembly of fragments may hand it over.
    fn sliced(values: &[f32], cuts: &[usize]) -> ZBytes {
        let mut bytes = vec![0u8; HEADER_BYTES];
        bytes.extend_from_slice(bytemuck::cast_slice(values));
        let mut w = ZBytes::writer();
        let mut at = 0;
        for &c in cuts.iter().chain(std::iter::once(&bytes.len())) {
            w.append(ZBytes::from(bytes[at..c].to_vec()));
            at = c;
        }
        let z = w.finish();
        assert!(z.slices().count() > 1, "the test needs a sliced message");
        z
    }

    #[test]
    fn sliced_payloads_apply_like_contiguous_ones() {
        let values: Vec<f32> = (0..37).map(|i| i as f32 * 0.37 - 3.0).collect();
        let cuts = [5, 33, 34, 35, 51, 51, 90, 141];
        let z = sliced(&values, &cuts);
        let mut copied = vec![0.0f32; values.len()];
        apply_payload(1, RecvOp::Copy, &mut copied, &z).expect("lengths match");
        assert_eq!(copied, values);
        let mut added = vec![1.0f32; values.len()];
        apply_payload(1, RecvOp::Add, &mut added, &z).expect("lengths match");
        let want: Vec<f32> = values.iter().map(|v| 1.0 + v).collect();
        assert_eq!(added, want);
        let mut short = vec![0.0f32; values.len() - 1];
        assert!(matches!(
            apply_payload(1, RecvOp::Copy, &mut short, &z),
            Err(CollectiveError::Length { got: 37, .. })
        ));
    }
}
