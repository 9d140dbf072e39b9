//! The checkpoint manifest: what a checkpoint is (job, stage, step, configs, sampler and RNG
//! state, metrics, parent) and the size and sha256 of every file in it.
//!
//! It must not interpret the opaque JSON values (model config, sampler state, RNG state).

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use serde_json::Value;

/// Version of the on-disk layout this crate writes; loads refuse newer versions.
pub const FORMAT_VERSION: u32 = 1;

/// Size and sha256 of one file of a checkpoint or policy.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct FileEntry {
    /// Size in bytes.
    pub size: u64,
    /// Lower-case hex sha256 of the whole file.
    pub sha256: String,
}

/// The fields a caller supplies when committing; the store adds id, files, time and version.
#[derive(Clone, Debug, PartialEq, Default, Serialize, Deserialize)]
pub struct ManifestFields {
    /// Training job name.
    pub job: String,
    /// Training stage (the paper's recipe has stages 1–3).
    pub stage: u8,
    /// Optimiser step within the job.
    pub step: u64,
    /// The model's configuration (opaque; the trainer rebuilds the architecture from it).
    pub model_config: Value,
    /// Fingerprint of the training data mixture.
    pub data_fingerprint: String,
    /// Sampler position, so that resuming neither loses nor repeats samples (opaque).
    pub sampler_state: Value,
    /// RNG state(s) (opaque).
    pub rng_state: Value,
    /// Number of data-parallel ranks that wrote it.
    pub world_size: u32,
    /// Named metrics (loss, eval success, ...); must be finite.
    pub metrics: BTreeMap<String, f64>,
    /// Id of the checkpoint this one continued from.
    pub parent: Option<String>,
    /// The scene seeds of every episode the weights were trained on, this job's data and
    /// that of any checkpoint it started from, as sorted half-open `[start, end)` pairs
    /// (`joyra_sampler::splits::SeedRanges`); evaluation refuses seeds inside them.
    pub training_seeds: Vec<[u64; 2]>,
}

/// A checkpoint's `manifest.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// On-disk format version ([`FORMAT_VERSION`]).
    pub format_version: u32,
    /// The checkpoint id (its directory name).
    pub id: String,
    /// Training job name.
    pub job: String,
    /// Training stage.
    pub stage: u8,
    /// Optimiser step.
    pub step: u64,
    /// Model configuration (opaque).
    pub model_config: Value,
    /// Fingerprint of the training data mixture.
    pub data_fingerprint: String,
    /// Sampler state (opaque).
    pub sampler_state: Value,
    /// RNG state (opaque).
    pub rng_state: Value,
    /// Data-parallel world size.
    pub world_size: u32,
    /// Named metrics.
    pub metrics: BTreeMap<String, f64>,
    /// Parent checkpoint id.
    pub parent: Option<String>,
    /// The training data's scene seeds as `[start, end)` pairs (none recorded before
    /// manifests carried them).
    #[serde(default)]
    pub training_seeds: Vec<[u64; 2]>,
    /// Commit time, seconds since the Unix epoch.
    pub created_unix: u64,
    /// Every file of the checkpoint except the manifest itself and its signature.
    pub files: BTreeMap<String, FileEntry>,
}

impl Manifest {
    /// Combines caller fields with what the store computed.
    pub(crate) fn new(
        id: &str,
        f: &ManifestFields,
        files: BTreeMap<String, FileEntry>,
        created_unix: u64,
    ) -> Manifest {
        Manifest {
            format_version: FORMAT_VERSION,
            id: id.to_string(),
            job: f.job.clone(),
            stage: f.stage,
            step: f.step,
            model_config: f.model_config.clone(),
            data_fingerprint: f.data_fingerprint.clone(),
            sampler_state: f.sampler_state.clone(),
            rng_state: f.rng_state.clone(),
            world_size: f.world_size,
            metrics: f.metrics.clone(),
            parent: f.parent.clone(),
            training_seeds: f.training_seeds.clone(),
            created_unix,
            files,
        }
    }

    /// Sum of the sizes of all listed files.
    pub fn total_bytes(&self) -> u64 {
        self.files.values().map(|f| f.size).sum()
    }
}
