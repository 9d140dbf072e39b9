//! The robot process (`joyra robot run --sim g1 --name NAME`): a zenoh peer (explicit endpoints,
//! no multicast scouting) that runs the simulated G1's control loop at the sim's control rate
//! and listens on `<namespace>/robot/<name>/promote` for [`PromotionNotice`]s, each inside a
//! [`SignedNotice`] (signed with the policies' key, sequenced: an unsigned, foreign, replayed
//! or older notice is refused before anything else). A promotion is then checked (size and digest of `policy.json`, then the checkpoint crate's signature and per-file
//! digests, then the action space against the robot) and loaded in a background thread; the
//! verified policy is swapped in at a tick boundary. Anything that does not verify is refused
//! with the reason logged and the old policy keeps running. A rollback notice returns to the
//! previous policy. A queryable on `<namespace>/robot/<name>/status` answers a [`RobotStatus`]
//! (tick counter, active digest, every swap with its tick, refusal reasons) so other processes
//! can watch it.
//!
//! It must not train, and must not stop the control loop for a promotion.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use ed25519_dalek::VerifyingKey;
use joyra_checkpoint::policy::POLICY_MANIFEST_FILE;
use joyra_model::action_space::Embodiment;
use serde::{Deserialize, Serialize};
use sha2::Digest;
use zenoh::Wait;

use super::control::{run_episode, ControlOptions, PolicySlot};
use super::notice::{next_seq, SeqGuard, SignedNotice};
use super::policy::{Policy, PolicyError};
use crate::sim::env::{Env, EnvConfig};
use crate::sim::render::Renderer;
use crate::sim::tasks::{Setting, Task};
use crate::sim::CONTROL_HZ;

pub use super::notice::PromotionNotice;

/// Bytes per streamed chunk.
pub const CHUNK_BYTES: usize = 1 << 20;

/// Zenoh key prefix under which a policy with `digest` is served.
pub fn policy_key(digest: &str) -> String {
    format!("joyra/policy/{digest}")
}

fn policy_files(dir: &Path) -> Result<Vec<(String, u64)>, String> {
    let m: joyra_checkpoint::policy::PolicyManifest = serde_json::from_slice(
        &std::fs::read(dir.join(POLICY_MANIFEST_FILE)).map_err(|e| e.to_string())?,
    )
    .map_err(|e| e.to_string())?;
    let mut files: Vec<(String, u64)> = m.files.iter().map(|(n, e)| (n.clone(), e.size)).collect();
    for extra in [
        POLICY_MANIFEST_FILE,
        joyra_checkpoint::policy::POLICY_SIGNATURE_FILE,
    ] {
        let len = std::fs::metadata(dir.join(extra))
            .map_err(|e| e.to_string())?
            .len();
        files.push((extra.to_string(), len));
    }
    Ok(files)
}

/// Serves a policy directory over a zenoh queryable: `<policy_key>/files` answers the JSON
/// list of (name, bytes); `<policy_key>/file/<name>/<chunk>` answers chunk `chunk` of a listed
/// file ([`CHUNK_BYTES`] each). Only listed files are served.
pub struct PolicyServer {
    _queryable: zenoh::query::Queryable<()>,
}

impl PolicyServer {
    /// Declares the queryable for the policy at `dir` on `session`; returns it and the digest.
    pub fn start(session: &zenoh::Session, dir: &Path) -> Result<(PolicyServer, String), String> {
        let bytes = std::fs::read(dir.join(POLICY_MANIFEST_FILE)).map_err(|e| e.to_string())?;
        let digest = hex::encode(sha2::Sha256::digest(&bytes));
        let files = policy_files(dir)?;
        let prefix = policy_key(&digest);
        let dir = dir.to_path_buf();
        let p2 = prefix.clone();
        let queryable = session
            .declare_queryable(format!("{prefix}/**"))
            .callback(move |query| {
                let key = query.key_expr().as_str().to_string();
                let rest = key.strip_prefix(&p2).unwrap_or("").trim_start_matches('/');
                let answer: Result<Vec<u8>, String> = if rest == "files" {
                    serde_json::to_vec(&files).map_err(|e| e.to_string())
                } else if let Some(tail) = rest.strip_prefix("file/") {
                    match tail.rsplit_once('/') {
                        Some((name, chunk)) if files.iter().any(|(n, _)| n == name) => {
                            match (chunk.parse::<usize>(), std::fs::read(dir.join(name))) {
                                (Ok(c), Ok(all)) => {
                                    let start = (c * CHUNK_BYTES).min(all.len());
                                    let end = (start + CHUNK_BYTES).min(all.len());
                                    Ok(all[start..end].to_vec())
                                }
                                (Err(e), _) => Err(format!("chunk {chunk:?}: {e}")),
                                (_, Err(e)) => Err(format!("{name}: {e}")),
                            }
                        }
                        _ => Err(format!("{tail:?} is not a served file")),
                    }
                } else {
                    Err(format!("{rest:?}: unknown request"))
                };
                let sent = match answer {
                    Ok(b) => query.reply(query.key_expr().clone(), b).wait(),
                    Err(e) => query.reply_err(e).wait(),
                };
                if let Err(e) = sent {
                    tracing::warn!(key = %key, reason = %e, "policy server reply failed");
                }
            })
            .wait()
            .map_err(|e| e.to_string())?;
        Ok((
            PolicyServer {
                _queryable: queryable,
            },
            digest,
        ))
    }
}

fn query_bytes(session: &zenoh::Session, key: &str) -> Result<Vec<u8>, String> {
    let replies = session
        .get(key)
        .timeout(Duration::from_secs(10))
        .wait()
        .map_err(|e| format!("{key}: {e}"))?;
    match replies.recv_timeout(Duration::from_secs(11)) {
        Ok(Some(reply)) => match reply.result() {
            Ok(sample) => Ok(sample.payload().to_bytes().into_owned()),
            Err(err) => Err(format!(
                "{key}: {}",
                String::from_utf8_lossy(&err.payload().to_bytes())
            )),
        },
        _ => Err(format!("{key}: no answer")),
    }
}

/// Fetches the policy with `digest` from a [`PolicyServer`] into `cache/<digest>` (chunk by
/// chunk, checking each file's announced size) and returns that directory. Verification is
/// the caller's ([`verify_and_load`]).
pub fn fetch_policy(
    session: &zenoh::Session,
    digest: &str,
    cache: &Path,
) -> Result<PathBuf, String> {
    if digest.len() != 64 || !digest.bytes().all(|b| b.is_ascii_hexdigit()) {
        return Err(format!("digest {digest:?} is not 64 hex digits"));
    }
    let prefix = policy_key(digest);
    let files: Vec<(String, u64)> =
        serde_json::from_slice(&query_bytes(session, &format!("{prefix}/files"))?)
            .map_err(|e| format!("{prefix}/files: {e}"))?;
    let dir = cache.join(digest);
    let tmp = cache.join(format!(".{digest}.partial"));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).map_err(|e| format!("{}: {e}", tmp.display()))?;
    for (name, size) in &files {
        if name.contains('/') || name.contains("..") || name.is_empty() {
            return Err(format!("refusing file name {name:?}"));
        }
        let mut data = Vec::with_capacity(*size as usize);
        let mut chunk = 0usize;
        while (data.len() as u64) < *size {
            let b = query_bytes(session, &format!("{prefix}/file/{name}/{chunk}"))?;
            if b.is_empty() {
                break;
            }
            data.extend_from_slice(&b);
            chunk += 1;
        }
        if data.len() as u64 != *size {
            return Err(format!(
                "{name}: received {} bytes, announced {size}",
                data.len()
            ));
        }
        std::fs::write(tmp.join(name), &data).map_err(|e| format!("{name}: {e}"))?;
    }
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::rename(&tmp, &dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    Ok(dir)
}

/// Why a promotion was refused.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Refusal {
    /// `policy.json` is not the size the notice announced.
    #[error("{path}: size {got} bytes, the notice says {expected}")]
    Size {
        /// The manifest.
        path: PathBuf,
        /// Announced.
        expected: u64,
        /// Found.
        got: u64,
    },
    /// `policy.json` does not hash to the announced digest.
    #[error("{path}: sha256 {got}, the notice says {expected}")]
    Digest {
        /// The manifest.
        path: PathBuf,
        /// Announced.
        expected: String,
        /// Found.
        got: String,
    },
    /// The manifest could not be read.
    #[error("{path}: {why}")]
    Read {
        /// The manifest.
        path: PathBuf,
        /// Why.
        why: String,
    },
    /// Signature, file digests, parts or action space.
    #[error(transparent)]
    Policy(#[from] PolicyError),
}

/// Checks a promoted policy end to end and loads it: the notice's size and digest, the
/// signature and every file ([`Policy::load`]), the action space ([`Policy::check_fits`]).
pub fn verify_and_load(
    path: &Path,
    digest: &str,
    manifest_bytes: u64,
    key: &VerifyingKey,
    embodiment: Embodiment,
) -> Result<Policy, Refusal> {
    let mpath = path.join(POLICY_MANIFEST_FILE);
    let bytes = std::fs::read(&mpath).map_err(|e| Refusal::Read {
        path: mpath.clone(),
        why: e.to_string(),
    })?;
    if bytes.len() as u64 != manifest_bytes {
        return Err(Refusal::Size {
            path: mpath,
            expected: manifest_bytes,
            got: bytes.len() as u64,
        });
    }
    let got = hex::encode(sha2::Sha256::digest(&bytes));
    if !got.eq_ignore_ascii_case(digest) {
        return Err(Refusal::Digest {
            path: mpath,
            expected: digest.to_string(),
            got,
        });
    }
    let policy = Policy::load(path, key)?;
    if !policy.digest().eq_ignore_ascii_case(digest) {
        return Err(Refusal::Digest {
            path: mpath,
            expected: digest.to_string(),
            got: policy.digest().to_string(),
        });
    }
    policy.check_fits(embodiment)?;
    Ok(policy)
}

/// Handles one notice: a promotion is verified and staged (the old policy keeps running when
/// it is refused), a rollback is staged. Returns the refusal, if any, after logging it.
pub fn handle_notice(
    slot: &PolicySlot,
    notice: &PromotionNotice,
    key: &VerifyingKey,
    embodiment: Embodiment,
) -> Result<(), Refusal> {
    match notice {
        PromotionNotice::Promote {
            digest,
            manifest_bytes,
            path,
        } => match verify_and_load(path, digest, *manifest_bytes, key, embodiment) {
            Ok(p) => {
                tracing::info!(digest = %digest, path = %path.display(), "promotion verified; swapping at the next tick");
                slot.stage(p);
                Ok(())
            }
            Err(e) => {
                tracing::warn!(digest = %digest, path = %path.display(), reason = %e, "promotion refused; the old policy keeps running");
                Err(e)
            }
        },
        PromotionNotice::PromoteStreamed { digest, .. } => {
            let e = Refusal::Read {
                path: PathBuf::from(policy_key(digest)),
                why: "a streamed promotion needs a zenoh session (handle_streamed)".into(),
            };
            tracing::warn!(reason = %e, "promotion refused; the old policy keeps running");
            Err(e)
        }
        PromotionNotice::Rollback => {
            if !slot.stage_rollback() {
                tracing::warn!("rollback refused: no previous policy");
            }
            Ok(())
        }
    }
}

/// Handles any notice, fetching a streamed policy over `session` into `cache` first.
pub fn handle_any(
    slot: &PolicySlot,
    notice: &PromotionNotice,
    key: &VerifyingKey,
    embodiment: Embodiment,
    session: &zenoh::Session,
    cache: &Path,
) -> Result<(), Refusal> {
    match notice {
        PromotionNotice::PromoteStreamed {
            digest,
            manifest_bytes,
        } => {
            let dir = fetch_policy(session, digest, cache).map_err(|why| {
                let e = Refusal::Read {
                    path: PathBuf::from(policy_key(digest)),
                    why,
                };
                tracing::warn!(reason = %e, "streamed promotion refused; the old policy keeps running");
                e
            })?;
            handle_notice(
                slot,
                &PromotionNotice::Promote {
                    digest: digest.clone(),
                    manifest_bytes: *manifest_bytes,
                    path: dir,
                },
                key,
                embodiment,
            )
        }
        other => handle_notice(slot, other, key, embodiment),
    }
}

/// The default key namespace of robots (`--namespace`).
pub const DEFAULT_NAMESPACE: &str = "joyra";

/// Zenoh key of a robot's promotion notices, under `namespace`.
pub fn promote_key(namespace: &str, name: &str) -> String {
    format!("{namespace}/robot/{name}/promote")
}

/// A zenoh peer config: explicit endpoints, multicast and gossip scouting off, on top of
/// the zenoh JSON5 file `base` when given (its TLS and access control, for instance).
pub fn zenoh_config(
    base: Option<&Path>,
    listen: &[String],
    connect: &[String],
) -> Result<zenoh::Config, String> {
    let mut cfg = match base {
        Some(p) => zenoh::Config::from_file(p).map_err(|e| format!("{}: {e}", p.display()))?,
        None => zenoh::Config::default(),
    };
    let set = |cfg: &mut zenoh::Config, key: &str, v: serde_json::Value| {
        cfg.insert_json5(key, &v.to_string())
            .map_err(|e| format!("zenoh config {key}: {e}"))
    };
    if base.is_none() {
        set(&mut cfg, "mode", serde_json::json!("peer"))?;
    }
    if !listen.is_empty() || base.is_none() {
        set(&mut cfg, "listen/endpoints", serde_json::json!(listen))?;
    }
    if !connect.is_empty() || base.is_none() {
        set(&mut cfg, "connect/endpoints", serde_json::json!(connect))?;
    }
    set(
        &mut cfg,
        "scouting/multicast/enabled",
        serde_json::json!(false),
    )?;
    set(
        &mut cfg,
        "scouting/gossip/enabled",
        serde_json::json!(false),
    )?;
    Ok(cfg)
}

/// Where and how to reach a robot runtime, and the key that signs what it is told.
#[derive(Debug, Clone)]
pub struct RobotLink {
    /// The key namespace.
    pub namespace: String,
    /// The robot's name.
    pub name: String,
    /// The robot's zenoh endpoint (`tcp/HOST:PORT`, or `tls/HOST:PORT` with `zenoh_config`).
    pub connect: String,
    /// A zenoh JSON5 file (certificates) to connect with.
    pub zenoh_config: Option<PathBuf>,
    /// The key notices are signed with (the one that signs policies).
    pub signing_key: ed25519_dalek::SigningKey,
}

/// Signs `notice` for `namespace/name` with the next sequence number and publishes it on an
/// open session.
pub fn put_notice(
    session: &zenoh::Session,
    namespace: &str,
    name: &str,
    key: &ed25519_dalek::SigningKey,
    notice: &PromotionNotice,
) -> Result<(), String> {
    let signed = SignedNotice::sign(key, namespace, name, next_seq(), notice.clone());
    let body = serde_json::to_vec(&signed).map_err(|e| e.to_string())?;
    session
        .put(promote_key(namespace, name), body)
        .wait()
        .map_err(|e| e.to_string())
}

/// Signs and publishes `notice` to the robot `link` names, through a peer connected to it.
pub fn send_notice(link: &RobotLink, notice: &PromotionNotice) -> Result<(), String> {
    let cfg = zenoh_config(
        link.zenoh_config.as_deref(),
        &[],
        std::slice::from_ref(&link.connect),
    )?;
    let session = zenoh::open(cfg).wait().map_err(|e| e.to_string())?;
    // Give the link a moment to come up before the put.
    std::thread::sleep(Duration::from_millis(300));
    put_notice(
        &session,
        &link.namespace,
        &link.name,
        &link.signing_key,
        notice,
    )?;
    std::thread::sleep(Duration::from_millis(200));
    session.close().wait().map_err(|e| e.to_string())
}

/// Zenoh key of a robot's status queryable, under `namespace`.
pub fn status_key(namespace: &str, name: &str) -> String {
    format!("{namespace}/robot/{name}/status")
}

/// One policy change the control loop applied, at a tick boundary.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct SwapEvent {
    /// The robot's tick counter (over all episodes) of the first tick the new policy ran.
    pub tick: u64,
    /// The episode it happened in.
    pub episode: u64,
    /// The tick within that episode.
    pub episode_tick: u64,
    /// The digest running from then on.
    pub digest: String,
}

/// Most refusals a status keeps (the oldest are dropped).
pub const STATUS_REFUSALS: usize = 64;

/// What a running robot answers on [`status_key`]: its tick counter, the active policy, every
/// swap it applied and the reasons of the promotions it refused.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct RobotStatus {
    /// The robot's name.
    pub name: String,
    /// Ticks run so far, over all episodes.
    pub ticks: u64,
    /// The current episode.
    pub episode: u64,
    /// Ticks whose in-episode number was not the one after the previous tick's (0 when no
    /// tick was missed or repeated).
    pub tick_gaps: u64,
    /// The active policy's digest.
    pub digest: String,
    /// Swaps applied (promotions and rollbacks), oldest first.
    pub swap_log: Vec<SwapEvent>,
    /// Why promotions were refused, oldest first (at most [`STATUS_REFUSALS`]).
    pub refusals: Vec<String>,
}

fn lock_status(s: &std::sync::Mutex<RobotStatus>) -> std::sync::MutexGuard<'_, RobotStatus> {
    // Every critical section only assigns plain fields; a poisoned lock holds a usable state.
    s.lock().unwrap_or_else(|e| e.into_inner())
}

fn lock_guard(g: &std::sync::Mutex<SeqGuard>) -> std::sync::MutexGuard<'_, SeqGuard> {
    // Its one critical section assigns after the file is written; a poisoned lock is usable.
    g.lock().unwrap_or_else(|e| e.into_inner())
}

/// Adds a refusal reason to the status (dropping the oldest past [`STATUS_REFUSALS`]).
fn push_refusal(status: &std::sync::Mutex<RobotStatus>, why: String) {
    let mut st = lock_status(status);
    if st.refusals.len() >= STATUS_REFUSALS {
        st.refusals.remove(0);
    }
    st.refusals.push(why);
}

/// Asks the robot `namespace/name` for its [`RobotStatus`] over an open session.
pub fn query_status_on(
    session: &zenoh::Session,
    namespace: &str,
    name: &str,
) -> Result<RobotStatus, String> {
    let key = status_key(namespace, name);
    let bytes = query_bytes(session, &key)?;
    serde_json::from_slice(&bytes).map_err(|e| format!("{key}: {e}"))
}

/// Asks the robot `name` (in the default namespace) for its [`RobotStatus`] through a peer
/// connected to `connect` (a few tries while the link comes up).
pub fn query_status(name: &str, connect: &str) -> Result<RobotStatus, String> {
    query_status_in(None, DEFAULT_NAMESPACE, name, connect)
}

/// [`query_status`] in `namespace`, connecting with the zenoh JSON5 file `base` if given.
pub fn query_status_in(
    base: Option<&Path>,
    namespace: &str,
    name: &str,
    connect: &str,
) -> Result<RobotStatus, String> {
    let cfg = zenoh_config(base, &[], &[connect.to_string()])?;
    let session = zenoh::open(cfg).wait().map_err(|e| e.to_string())?;
    let mut last = String::new();
    for _ in 0..10 {
        match query_status_on(&session, namespace, name) {
            Ok(s) => {
                let _ = session.close().wait();
                return Ok(s);
            }
            Err(e) => last = e,
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    let _ = session.close().wait();
    Err(last)
}

/// How the robot process runs.
#[derive(Debug, Clone)]
pub struct RobotOptions {
    /// The robot's name (zenoh keys, promotion target).
    pub name: String,
    /// The key namespace its keys live under ([`DEFAULT_NAMESPACE`] by default).
    pub namespace: String,
    /// Endpoint to listen on, e.g. `tcp/127.0.0.1:7447`.
    pub listen: String,
    /// A zenoh JSON5 file (TLS certificates, access control) the session starts from.
    pub zenoh_config: Option<PathBuf>,
    /// The policy to start with.
    pub policy: PathBuf,
    /// The public key promotions must be signed with.
    pub key: VerifyingKey,
    /// Embodiment.
    pub embodiment: Embodiment,
    /// The task the robot does, episode after episode.
    pub task: Task,
    /// Easy or hard scenes.
    pub setting: Setting,
    /// Re-plan interval; `None`: each episode takes the policy active at its start's
    /// `n_action_steps`, else [`super::policy::DEFAULT_REPLAN_EVERY`].
    pub replan_every: Option<usize>,
    /// The flow's starting-noise scale every policy runs at, the first and each promoted one
    /// ([`ControlOptions::noise_scale`]); `None`: each policy's own. Evaluate with the same
    /// settings to gate what will run.
    pub noise_scale: Option<f32>,
    /// Temporal ensembling's `m` ([`ControlOptions::ensemble`]); `None`: the newest chunk only.
    pub ensemble: Option<f64>,
    /// Stop after this many episodes (None: run until stopped).
    pub episodes: Option<u64>,
    /// Cut each episode at this many ticks (None: the task's budget).
    pub max_ticks: Option<u64>,
    /// Pace ticks to the control rate (false: as fast as possible).
    pub realtime: bool,
    /// Where streamed policies are stored.
    pub cache_dir: PathBuf,
}

/// What the robot did.
#[derive(Debug, Clone, PartialEq)]
pub struct RobotReport {
    /// Ticks run.
    pub ticks: u64,
    /// Ticks that ran later than their slot.
    pub late_ticks: u64,
    /// Policy swaps applied.
    pub swaps: u64,
    /// The digest running at the end.
    pub digest: String,
}

/// Runs the robot process until `stop` is set or the episodes are done.
pub fn run_robot(opts: &RobotOptions, stop: Arc<AtomicBool>) -> Result<RobotReport, String> {
    if let Some(s) = opts.noise_scale {
        super::control::check_noise_scale(s)?;
    }
    if opts.replan_every == Some(0) {
        return Err("replan_every must be at least 1".into());
    }
    if let Some(m) = opts.ensemble {
        super::control::check_ensemble(m)?;
    }
    let first = Policy::load(&opts.policy, &opts.key).map_err(|e| e.to_string())?;
    first
        .check_fits(opts.embodiment)
        .map_err(|e| e.to_string())?;
    let cfg0 = (
        first.config().backbone.image_size,
        first.config().backbone.n_cameras,
    );
    let slot = Arc::new(PolicySlot::new(first));
    let session = zenoh::open(zenoh_config(
        opts.zenoh_config.as_deref(),
        std::slice::from_ref(&opts.listen),
        &[],
    )?)
    .wait()
    .map_err(|e| e.to_string())?;
    if opts.zenoh_config.is_none() {
        tracing::warn!(listen = %opts.listen, "plain zenoh without a --zenoh-config: no TLS, no access control (a single machine only); notices are still checked for signature and sequence");
    }
    std::fs::create_dir_all(&opts.cache_dir)
        .map_err(|e| format!("{}: {e}", opts.cache_dir.display()))?;
    let guard = Arc::new(std::sync::Mutex::new(SeqGuard::new(Some(
        &opts.cache_dir.join(format!("{}.notice-seq", opts.name)),
    ))?));
    let status = Arc::new(std::sync::Mutex::new(RobotStatus {
        name: opts.name.clone(),
        digest: slot.active_digest(),
        ..RobotStatus::default()
    }));
    let status_q = status.clone();
    let _status_queryable = session
        .declare_queryable(status_key(&opts.namespace, &opts.name))
        .callback(move |query| {
            let body = serde_json::to_vec(&*lock_status(&status_q));
            let sent = match body {
                Ok(b) => query.reply(query.key_expr().clone(), b).wait(),
                Err(e) => query.reply_err(e.to_string()).wait(),
            };
            if let Err(e) = sent {
                tracing::warn!(reason = %e, "status reply failed");
            }
        })
        .wait()
        .map_err(|e| e.to_string())?;
    let (s2, key, emb) = (slot.clone(), opts.key, opts.embodiment);
    let (sess2, cache) = (session.clone(), opts.cache_dir.clone());
    let status_l = status.clone();
    let (ns, name) = (opts.namespace.clone(), opts.name.clone());
    let _sub = session
        .declare_subscriber(promote_key(&opts.namespace, &opts.name))
        .callback(move |sample| {
            let bytes = sample.payload().to_bytes();
            let opened = SignedNotice::open(&bytes, &key, &ns, &name).and_then(|n| {
                lock_guard(&guard).accept(n.seq)?;
                Ok(n)
            });
            let notice = match opened {
                Ok(n) => n.notice,
                Err(e) => {
                    tracing::warn!(reason = %e, "notice refused; nothing changes");
                    push_refusal(&status_l, e.to_string());
                    return;
                }
            };
            let (s3, sess3, cache3) = (s2.clone(), sess2.clone(), cache.clone());
            let status3 = status_l.clone();
            // Load in the background: the control loop never waits for a load.
            let spawned = std::thread::Builder::new()
                .name("policy-loader".into())
                .spawn(move || {
                    if let Err(e) = handle_any(&s3, &notice, &key, emb, &sess3, &cache3) {
                        push_refusal(&status3, e.to_string());
                    }
                });
            if let Err(e) = spawned {
                tracing::warn!(reason = %e, "could not start the policy loader");
            }
        })
        .wait()
        .map_err(|e| e.to_string())?;
    tracing::info!(
        name = %opts.name,
        namespace = %opts.namespace,
        listen = %opts.listen,
        replan_every = ?opts.replan_every,
        noise_scale = ?opts.noise_scale,
        ensemble = ?opts.ensemble,
        "robot runtime up"
    );
    let mut renderer = Renderer::new();
    let period = Duration::from_secs_f64(1.0 / CONTROL_HZ);
    let (mut ticks, mut late) = (0u64, 0u64);
    let mut episode = 0u64;
    let start = Instant::now();
    while !stop.load(Ordering::Relaxed) && opts.episodes.is_none_or(|n| episode < n) {
        let mut cfg = EnvConfig::new(opts.task, opts.setting, episode, opts.embodiment);
        cfg.image_size = (cfg0.0 as u32).clamp(8, 224);
        cfg.wrist_cameras = cfg0.1 > 1;
        let mut env = Env::new(cfg).map_err(|e| e.to_string())?;
        let copts = ControlOptions {
            replan_every: super::control::lock(&slot.active()).replan_every(opts.replan_every),
            noise_seed: episode,
            record: false,
            max_ticks: opts.max_ticks,
            ensemble: opts.ensemble,
            noise_scale: opts.noise_scale,
        };
        let mut next_tick = 0u64;
        let out = run_episode(&mut env, &slot, &copts, &mut renderer, &mut |t| {
            {
                let mut st = lock_status(&status);
                if t.tick != next_tick {
                    st.tick_gaps += 1;
                }
                if t.digest != st.digest {
                    tracing::info!(tick = ticks, episode, episode_tick = t.tick, digest = %t.digest, "policy swapped at a tick boundary");
                    st.digest = t.digest.clone();
                    st.swap_log.push(SwapEvent {
                        tick: ticks,
                        episode,
                        episode_tick: t.tick,
                        digest: t.digest.clone(),
                    });
                }
                st.ticks = ticks + 1;
                st.episode = episode;
            }
            next_tick = t.tick + 1;
            ticks += 1;
            if opts.realtime {
                let due = start + period * ticks as u32;
                let now = Instant::now();
                if now > due + period {
                    late += 1;
                } else if due > now {
                    std::thread::sleep(due - now);
                }
            }
            if t.tick % 200 == 0 {
                tracing::info!(tick = t.tick, digest = %&t.digest[..12], latency_us = t.latency_us, "tick");
            }
        })
        .map_err(|e| e.to_string())?;
        tracing::info!(
            episode,
            success = out.success,
            score = out.score,
            "episode done"
        );
        episode += 1;
    }
    let _ = session.close().wait();
    Ok(RobotReport {
        ticks,
        late_ticks: late,
        swaps: slot.swaps(),
        digest: slot.active_digest(),
    })
}
