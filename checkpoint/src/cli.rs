//! The registry command line: `joyra ckpt list|show|verify|diff|sign|pin|unpin|history`
//! and `joyra keys generate`, as clap derive structs plus `run_*` functions that the `joyra`
//! binary calls and tests drive through the library.
//!
//! A checkpoint can be named by its id in `--store` or by its directory's path
//! (`runs/x/checkpoints/job-1/stage1/s1-000060`): a path names its store too. `list` of a
//! directory whose entries are stores (a job's `stage1/`, `stage2/`, …) lists each of them.
//!
//! It must not print secret key material, and the gated, evaluated promotion is
//! `joyra robot promote` in the deploy crate (`ckpt pin` only moves the pointer).

use std::io::Write;
use std::path::{Path, PathBuf};

use clap::{Args, Subcommand};

use crate::error::{Error, Result};
use crate::signing;
use crate::store::{Store, Validity, MANIFEST_FILE};

/// `joyra ckpt ...`: inspect and manage a checkpoint store.
#[derive(Args, Debug, Clone)]
pub struct CkptArgs {
    /// The store directory (a checkpoint given by its path names its own).
    #[arg(long, default_value = "checkpoints")]
    pub store: PathBuf,
    /// What to do.
    #[command(subcommand)]
    pub command: CkptCommand,
}

/// The `ckpt` subcommands.
#[derive(Subcommand, Debug, Clone)]
pub enum CkptCommand {
    /// One line per checkpoint: id, stage, step, size, manifest digest, validity, metrics.
    List {
        /// The store directory to list (default `--store`); a directory of stores (a job's
        /// checkpoints) lists each of them.
        dir: Option<PathBuf>,
    },
    /// The manifest of one checkpoint, its validity and its tensors.
    Show {
        /// Checkpoint id.
        id: String,
    },
    /// Verify sizes and digests (and the signature with --key); exit non-zero if any fails.
    Verify {
        /// Checkpoint ids (all when none given).
        ids: Vec<String>,
        /// Also require a valid signature by this public key.
        #[arg(long)]
        key: Option<PathBuf>,
    },
    /// Manifest differences and per-tensor max |a - b| of the model tensors.
    Diff {
        /// First checkpoint.
        a: String,
        /// Second checkpoint.
        b: String,
    },
    /// Sign a checkpoint's manifest digest with a secret key.
    Sign {
        /// Checkpoint id.
        id: String,
        /// Secret key file (from `joyra keys generate`).
        #[arg(long)]
        key: PathBuf,
    },
    /// Point a robot target at a checkpoint: the ungated pointer move (`joyra robot promote`
    /// is the gated, evaluated one).
    #[command(alias = "promote")]
    Pin {
        /// Robot target name.
        #[arg(long)]
        target: String,
        /// Checkpoint id (must verify).
        id: String,
        /// Why.
        #[arg(long, default_value = "manual")]
        reason: String,
    },
    /// Return a robot target's pointer to the checkpoint pinned before the current one.
    #[command(alias = "rollback")]
    Unpin {
        /// Robot target name.
        #[arg(long)]
        target: String,
        /// Why.
        #[arg(long, default_value = "manual")]
        reason: String,
    },
    /// A target's promotion history.
    History {
        /// Robot target name.
        #[arg(long)]
        target: String,
    },
}

/// `joyra keys ...`: signing keys.
#[derive(Args, Debug, Clone)]
pub struct KeysArgs {
    /// What to do.
    #[command(subcommand)]
    pub command: KeysCommand,
}

/// The `keys` subcommands.
#[derive(Subcommand, Debug, Clone)]
pub enum KeysCommand {
    /// Generate an ed25519 key pair (secret key mode 0600; refuses to overwrite).
    Generate {
        /// Directory for the key files.
        #[arg(long)]
        out: PathBuf,
    },
}

/// Errors of the command line: a store error, or a check that failed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum CliError {
    /// The store or a file reported an error.
    #[error(transparent)]
    Checkpoint(#[from] Error),
    /// Writing the output failed.
    #[error("writing output: {0}")]
    Output(#[from] std::io::Error),
    /// The store directory does not exist.
    #[error("{0}: no such checkpoint store (a directory of checkpoints)")]
    NoStore(PathBuf),
    /// A path that cannot name a checkpoint.
    #[error("{0}: not a checkpoint directory")]
    NotACheckpoint(PathBuf),
    /// `ckpt verify` found checkpoints that do not verify.
    #[error("{failed} of {total} checkpoints failed verification")]
    VerifyFailed {
        /// How many failed.
        failed: usize,
        /// How many were checked.
        total: usize,
    },
}

fn metrics_text(m: &std::collections::BTreeMap<String, f64>) -> String {
    m.iter()
        .map(|(k, v)| format!("{k}={v:.6}"))
        .collect::<Vec<_>>()
        .join(" ")
}

/// A checkpoint named by `id`: an id in `store`, or the path of a checkpoint directory
/// (containing a separator, or an existing directory with a manifest), whose parent is its store.
fn locate(store: &Path, id: &str) -> Result<(Store, String), CliError> {
    let path = Path::new(id);
    let is_path = id.contains(std::path::MAIN_SEPARATOR) || path.join(MANIFEST_FILE).is_file();
    if !is_path {
        return Ok((open_existing(store)?, id.to_string()));
    }
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().to_string())
        .ok_or_else(|| CliError::NotACheckpoint(path.to_path_buf()))?;
    let parent = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    Ok((open_existing(&parent)?, name))
}

/// Opens a store that must already exist (a typo must not create a directory).
fn open_existing(root: &Path) -> Result<Store, CliError> {
    if !root.is_dir() {
        return Err(CliError::NoStore(root.to_path_buf()));
    }
    Ok(Store::open(root)?)
}

/// Whether `dir` holds checkpoint stores rather than checkpoints: no entry has a manifest and
/// some entry has entries that do.
fn is_store_of_stores(dir: &Path) -> bool {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return false;
    };
    let subdirs: Vec<PathBuf> = entries
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.is_dir())
        .collect();
    let has_checkpoint = |d: &Path| d.join(MANIFEST_FILE).is_file();
    !subdirs.iter().any(|d| has_checkpoint(d))
        && subdirs.iter().any(|d| {
            std::fs::read_dir(d)
                .map(|es| es.flatten().any(|e| has_checkpoint(&e.path())))
                .unwrap_or(false)
        })
}

/// `ckpt list` of one store, or of each store under a directory of stores.
fn list(root: &Path, out: &mut dyn Write) -> Result<(), CliError> {
    let root = open_existing(root)?.root().to_path_buf();
    if is_store_of_stores(&root) {
        let mut subs: Vec<PathBuf> = std::fs::read_dir(&root)
            .map_err(|e| {
                CliError::Output(std::io::Error::new(
                    e.kind(),
                    format!("{}: {e}", root.display()),
                ))
            })?
            .flatten()
            .map(|e| e.path())
            .filter(|p| p.is_dir())
            .collect();
        subs.sort();
        for sub in subs {
            writeln!(out, "{}:", sub.display())?;
            list_one(&Store::open(&sub)?, out)?;
        }
        return Ok(());
    }
    list_one(&Store::open(&root)?, out)
}

fn list_one(store: &Store, out: &mut dyn Write) -> Result<(), CliError> {
    {
        {
            let latest = store.latest()?;
            writeln!(
                out,
                "{:<24} {:>5} {:>10} {:>12} {:<16} {:<8} metrics",
                "id", "stage", "step", "bytes", "manifest", "valid"
            )?;
            for e in store.list()? {
                let (stage, step, metrics) = match &e.manifest {
                    Some(m) => (
                        m.stage.to_string(),
                        m.step.to_string(),
                        metrics_text(&m.metrics),
                    ),
                    None => ("?".into(), "?".into(), String::new()),
                };
                let mark = if latest.as_ref() == Some(&e.id) {
                    "*"
                } else {
                    " "
                };
                let digest = e
                    .manifest_sha256
                    .as_deref()
                    .map(|d| &d[..16.min(d.len())])
                    .unwrap_or("-");
                let valid = match &e.validity {
                    Validity::Valid if e.signed => "ok+sig".to_string(),
                    Validity::Valid => "ok".to_string(),
                    Validity::Invalid(_) => "CORRUPT".to_string(),
                };
                writeln!(
                    out,
                    "{mark}{:<23} {stage:>5} {step:>10} {:>12} {digest:<16} {valid:<8} {metrics}",
                    e.id.as_str(),
                    e.total_bytes
                )?;
                if let Validity::Invalid(why) = &e.validity {
                    writeln!(out, "    {why}")?;
                }
            }
        }
    }
    Ok(())
}

/// Runs `joyra ckpt ...`, writing human-readable output to `out`.
pub fn run_ckpt(args: &CkptArgs, out: &mut dyn Write) -> Result<(), CliError> {
    match &args.command {
        CkptCommand::List { dir } => list(dir.as_deref().unwrap_or(&args.store), out)?,
        CkptCommand::Show { id } => {
            let (store, id) = locate(&args.store, id)?;
            let id = &id;
            let loaded = store.load(id);
            match &loaded {
                Ok(l) => {
                    let m = l.manifest();
                    writeln!(
                        out,
                        "id: {}\nvalid: yes\nmanifest sha256: {}",
                        l.id(),
                        l.manifest_sha256()
                    )?;
                    writeln!(
                        out,
                        "job: {}\nstage: {}\nstep: {}\nworld size: {}",
                        m.job, m.stage, m.step, m.world_size
                    )?;
                    writeln!(
                        out,
                        "parent: {}\ndata fingerprint: {}",
                        m.parent.as_deref().unwrap_or("-"),
                        m.data_fingerprint
                    )?;
                    writeln!(
                        out,
                        "created (unix): {}\nmetrics: {}",
                        m.created_unix,
                        metrics_text(&m.metrics)
                    )?;
                    writeln!(out, "model config: {}", m.model_config)?;
                    writeln!(
                        out,
                        "sampler state: {}\nrng state: {}",
                        m.sampler_state, m.rng_state
                    )?;
                    writeln!(out, "files:")?;
                    for (name, f) in &m.files {
                        writeln!(out, "  {name:<24} {:>12} {}", f.size, f.sha256)?;
                    }
                    for (label, file) in [("model", l.model()), ("optim", l.optim())] {
                        writeln!(out, "{label} tensors: {}", file.len())?;
                        for t in file.tensors()? {
                            writeln!(out, "  {:<40} {:?}", t.name, t.shape)?;
                        }
                    }
                }
                Err(e) => {
                    writeln!(out, "id: {id}\nvalid: NO — {e}")?;
                }
            }
            loaded?;
        }
        CkptCommand::Verify { ids, key } => {
            let key = key
                .as_deref()
                .map(signing::load_verifying_key)
                .transpose()?;
            let named: Vec<(Store, String)> = if ids.is_empty() {
                let store = open_existing(&args.store)?;
                store
                    .list()?
                    .into_iter()
                    .map(|e| (store.clone(), e.id.as_str().to_string()))
                    .collect()
            } else {
                ids.iter()
                    .map(|id| locate(&args.store, id))
                    .collect::<Result<_, _>>()?
            };
            let mut failed = 0;
            for (store, id) in &named {
                let r = match &key {
                    Some(k) => store.load_signed(id, k).map(|_| ()),
                    None => store.verify(id),
                };
                match r {
                    Ok(()) => writeln!(
                        out,
                        "{id}: ok{}",
                        if key.is_some() { " (signature ok)" } else { "" }
                    )?,
                    Err(e) => {
                        failed += 1;
                        writeln!(out, "{id}: FAILED: {e}")?;
                    }
                }
            }
            if failed > 0 {
                return Err(CliError::VerifyFailed {
                    failed,
                    total: named.len(),
                });
            }
        }
        CkptCommand::Diff { a, b } => {
            let (sa, a) = locate(&args.store, a)?;
            let (sb, b) = locate(&args.store, b)?;
            diff(&sa, &a, &sb, &b, out)?
        }
        CkptCommand::Sign { id, key } => {
            let (store, id) = locate(&args.store, id)?;
            let id = &id;
            let key = signing::load_signing_key(key)?;
            let s = store.sign(id, &key)?;
            writeln!(
                out,
                "{id}: signed manifest {} with key {}",
                s.manifest_sha256, s.key_id
            )?;
        }
        CkptCommand::Pin { target, id, reason } => {
            let (store, id) = locate(&args.store, id)?;
            let id = &id;
            let l = store.load(id)?;
            let r = store
                .promotions()?
                .promote(target, id, l.manifest_sha256(), reason)?;
            writeln!(
                out,
                "{target}: {} -> {} (seq {})",
                r.previous.as_deref().unwrap_or("-"),
                r.checkpoint,
                r.seq
            )?;
        }
        CkptCommand::Unpin { target, reason } => {
            let r = open_existing(&args.store)?
                .promotions()?
                .rollback(target, reason)?;
            writeln!(
                out,
                "{target}: rolled back {} -> {} (seq {})",
                r.previous.as_deref().unwrap_or("-"),
                r.checkpoint,
                r.seq
            )?;
        }
        CkptCommand::History { target } => {
            for r in open_existing(&args.store)?.promotions()?.history(target)? {
                writeln!(
                    out,
                    "{:>4} {:<8} {:<24} from {:<24} unix {} {}",
                    r.seq,
                    format!("{:?}", r.action).to_lowercase(),
                    r.checkpoint,
                    r.previous.as_deref().unwrap_or("-"),
                    r.unix,
                    r.reason
                )?;
            }
        }
    }
    Ok(())
}

/// Writes the manifest differences and per-tensor max absolute differences of two checkpoints.
fn diff(sa: &Store, a: &str, sb: &Store, b: &str, out: &mut dyn Write) -> Result<(), CliError> {
    let la = sa.load(a)?;
    let lb = sb.load(b)?;
    let (ma, mb) = (la.manifest(), lb.manifest());
    writeln!(out, "diff {a} {b}")?;
    let fields: [(&str, String, String); 8] = [
        ("job", ma.job.clone(), mb.job.clone()),
        ("stage", ma.stage.to_string(), mb.stage.to_string()),
        ("step", ma.step.to_string(), mb.step.to_string()),
        (
            "world_size",
            ma.world_size.to_string(),
            mb.world_size.to_string(),
        ),
        (
            "parent",
            format!("{:?}", ma.parent),
            format!("{:?}", mb.parent),
        ),
        (
            "data_fingerprint",
            ma.data_fingerprint.clone(),
            mb.data_fingerprint.clone(),
        ),
        (
            "model_config",
            ma.model_config.to_string(),
            mb.model_config.to_string(),
        ),
        (
            "sampler_state",
            ma.sampler_state.to_string(),
            mb.sampler_state.to_string(),
        ),
    ];
    for (name, x, y) in fields {
        if x != y {
            writeln!(out, "  {name}: {x} -> {y}")?;
        }
    }
    let keys: std::collections::BTreeSet<&String> =
        ma.metrics.keys().chain(mb.metrics.keys()).collect();
    for k in keys {
        let (x, y) = (ma.metrics.get(k), mb.metrics.get(k));
        if x != y {
            writeln!(out, "  metrics.{k}: {x:?} -> {y:?}")?;
        }
    }
    writeln!(out, "model tensors (max |a-b|):")?;
    let names: std::collections::BTreeSet<&str> =
        la.model().names().chain(lb.model().names()).collect();
    for name in names {
        match (la.model().get(name), lb.model().get(name)) {
            (Ok(ta), Ok(tb)) if ta.shape == tb.shape => {
                let m = ta
                    .data
                    .iter()
                    .zip(tb.data)
                    .map(|(x, y)| (x - y).abs())
                    .fold(0.0f32, f32::max);
                writeln!(out, "  {name:<40} {m:.6e}")?;
            }
            (Ok(ta), Ok(tb)) => {
                writeln!(out, "  {name:<40} shape {:?} -> {:?}", ta.shape, tb.shape)?
            }
            (Ok(_), Err(_)) => writeln!(out, "  {name:<40} only in {a}")?,
            _ => writeln!(out, "  {name:<40} only in {b}")?,
        }
    }
    Ok(())
}

/// Runs `joyra keys ...`. Prints paths and the key id, never key material.
pub fn run_keys(args: &KeysArgs, out: &mut dyn Write) -> Result<(), CliError> {
    match &args.command {
        KeysCommand::Generate { out: dir } => {
            let k = signing::generate_keypair(dir)?;
            writeln!(
                out,
                "secret key: {} (mode 0600; keep it off robots and out of git)",
                k.secret_path.display()
            )?;
            writeln!(
                out,
                "public key: {}\nkey id: {}",
                k.public_path.display(),
                k.key_id
            )?;
        }
    }
    Ok(())
}
