//! The registry command line: `joyra ckpt list|show|verify|diff|sign|promote|rollback|history`
//! and `joyra keys generate`, as clap derive structs plus `run_*` functions that the `joyra`
//! binary calls and tests drive through the library.
//!
//! It must not print secret key material, and the gated, evaluated `joyra promote` lives in the
//! deploy crate (this `ckpt promote` only moves the pointer).

use std::io::Write;
use std::path::PathBuf;

use clap::{Args, Subcommand};

use crate::error::{Error, Result};
use crate::signing;
use crate::store::{Store, Validity};

/// `joyra ckpt ...`: inspect and manage a checkpoint store.
#[derive(Args, Debug, Clone)]
pub struct CkptArgs {
    /// The store directory.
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
    List,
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
    /// Point a robot target at a checkpoint (ungated; see `joyra promote` for the gated one).
    Promote {
        /// Robot target name.
        #[arg(long)]
        target: String,
        /// Checkpoint id (must verify).
        id: String,
        /// Why.
        #[arg(long, default_value = "manual")]
        reason: String,
    },
    /// Return a robot target to the checkpoint promoted before the current one.
    Rollback {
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

/// Runs `joyra ckpt ...`, writing human-readable output to `out`.
pub fn run_ckpt(args: &CkptArgs, out: &mut dyn Write) -> Result<(), CliError> {
    let store = Store::open(&args.store)?;
    match &args.command {
        CkptCommand::List => {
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
        CkptCommand::Show { id } => {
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
            let ids: Vec<String> = if ids.is_empty() {
                store
                    .list()?
                    .into_iter()
                    .map(|e| e.id.as_str().to_string())
                    .collect()
            } else {
                ids.clone()
            };
            let mut failed = 0;
            for id in &ids {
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
                    total: ids.len(),
                });
            }
        }
        CkptCommand::Diff { a, b } => diff(&store, a, b, out)?,
        CkptCommand::Sign { id, key } => {
            let key = signing::load_signing_key(key)?;
            let s = store.sign(id, &key)?;
            writeln!(
                out,
                "{id}: signed manifest {} with key {}",
                s.manifest_sha256, s.key_id
            )?;
        }
        CkptCommand::Promote { target, id, reason } => {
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
        CkptCommand::Rollback { target, reason } => {
            let r = store.promotions()?.rollback(target, reason)?;
            writeln!(
                out,
                "{target}: rolled back {} -> {} (seq {})",
                r.previous.as_deref().unwrap_or("-"),
                r.checkpoint,
                r.seq
            )?;
        }
        CkptCommand::History { target } => {
            for r in store.promotions()?.history(target)? {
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
fn diff(store: &Store, a: &str, b: &str, out: &mut dyn Write) -> Result<(), CliError> {
    let la = store.load(a)?;
    let lb = store.load(b)?;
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
