//! joyra-checkpoint: what survives every failure and what a robot runs — checkpoints as
//! safetensors plus a manifest, committed atomically, verified on load, retained by policy,
//! listed in a registry and promoted to robots through signed pointers.
//!
//! It must not know the model's architecture (it stores named f32 tensors and opaque JSON) nor
//! any transport.
//!
//! # Overview
//! - [`Store`] is a directory of checkpoints. [`Store::commit`] writes one checkpoint directory
//!   (`model.safetensors`, `optim.safetensors`, extra files, `manifest.json`) under a temporary
//!   name, fsyncs every file and the directory, renames it into place, fsyncs the parent and then
//!   moves the `LATEST` pointer (write temp + fsync + rename + fsync).
//! - [`Store::load`] checks every file's size and sha256 against the [`Manifest`], maps the
//!   safetensors files with mmap and hands out tensors as `&[f32]` without copying
//!   ([`Loaded::model`], [`TensorFile::get`]). [`Store::latest_valid`] skips corrupt ones.
//! - [`Store::apply_retention`] keeps the last K, the best N by a metric, everything promoted,
//!   the `LATEST` target and always at least one valid checkpoint.
//! - [`signing`]: ed25519 over the manifest digest; [`Store::sign`] / [`Store::load_signed`]
//!   are what the robot runtime uses to refuse unsigned or tampered checkpoints.
//! - [`policy`]: [`export_policy`] writes a signed policy directory (weights, normalisation
//!   stats, tokenizer, action-space spec, model config); [`policy::load_policy`] verifies it.
//! - [`Promotions`]: per robot target, a pointer plus an append-only JSONL history with
//!   promote / rollback.
//! - [`cli`]: `joyra ckpt list|show|verify|diff|sign|promote|rollback|history` and
//!   `joyra keys generate`.
//!
//! ```no_run
//! use joyra_checkpoint::{ManifestFields, Store, TensorRef};
//! # fn main() -> Result<(), joyra_checkpoint::Error> {
//! let store = Store::open("runs/job1/ckpt")?;
//! let w = vec![0.5f32; 6];
//! let model = [TensorRef { name: "blocks.0.attn.wq", shape: &[2, 3], data: &w }];
//! let fields = ManifestFields { job: "job1".into(), stage: 2, step: 500, ..Default::default() };
//! let id = store.commit("s2-000500", &model, &[], &fields, &[("norm_stats.json", b"{}")])?;
//! let loaded = store.load(id.as_str())?;
//! assert_eq!(loaded.model().get("blocks.0.attn.wq")?.data, &w[..]);
//! # Ok(()) }
//! ```
#![deny(missing_docs)]

pub mod cli;
mod error;
mod fsio;
mod manifest;
pub mod policy;
mod promotion;
pub mod signing;
mod store;

pub use error::{Error, Result};
pub use fsio::{TensorFile, TensorRef};
pub use manifest::{FileEntry, Manifest, ManifestFields, FORMAT_VERSION};
pub use policy::export_policy;
pub use promotion::{Pointer, PromotionAction, PromotionRecord, Promotions};
pub use store::{
    BestBy, CheckpointId, Entry, Loaded, Retention, Store, Validity, LATEST_FILE, MANIFEST_FILE,
    MODEL_FILE, OPTIM_FILE, PROMOTIONS_DIR, SIGNATURE_FILE,
};

/// The tensor of the optimiser file that holds the moving average of the weights (EMA), flat
/// in the parameters' layout, when training keeps one. Written by the trainer; a policy export
/// prefers it to the raw weights.
pub const EMA_TENSOR: &str = "ema.weights";
