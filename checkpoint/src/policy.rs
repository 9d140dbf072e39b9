//! Policy export: everything a robot needs to run a checkpoint and nothing it does not —
//! weights, normalisation statistics per embodiment, tokenizer, action-space spec and model
//! config — in one signed directory, and the verifying loader the robot runtime uses.
//!
//! It must not carry optimiser state, sampler state or training data, and it must not accept
//! an unsigned or altered policy.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use ed25519_dalek::{SigningKey, VerifyingKey};
use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::error::{Error, Result};
use crate::fsio::{self, TensorFile, TensorRef};
use crate::manifest::{FileEntry, FORMAT_VERSION};
use crate::signing;
use crate::store::verify_files;

/// Weights file of a policy directory.
pub const WEIGHTS_FILE: &str = "weights.safetensors";
/// Normalisation statistics per embodiment (JSON).
pub const NORM_STATS_FILE: &str = "norm_stats.json";
/// Tokenizer(s) (JSON).
pub const TOKENIZER_FILE: &str = "tokenizer.json";
/// Action-space specification (JSON).
pub const ACTION_SPACE_FILE: &str = "action_space.json";
/// Model configuration (JSON).
pub const MODEL_CONFIG_FILE: &str = "model_config.json";
/// How the policy runs when deployed: actions per re-plan, noise scale, gates (JSON).
pub const RUN_SETTINGS_FILE: &str = "run_settings.json";
/// The policy manifest.
pub const POLICY_MANIFEST_FILE: &str = "policy.json";
/// Signature over the policy manifest digest.
pub const POLICY_SIGNATURE_FILE: &str = "policy.sig.json";

/// What goes into a policy export.
#[derive(Clone, Copy, Debug)]
pub struct PolicyInputs<'a> {
    /// Id of the checkpoint the weights come from.
    pub source_checkpoint: &'a str,
    /// That checkpoint's manifest sha256.
    pub source_manifest_sha256: &'a str,
    /// The model parameters (e.g. `loaded.model().tensors()?`).
    pub weights: &'a [TensorRef<'a>],
    /// Model configuration.
    pub model_config: &'a Value,
    /// Normalisation statistics per embodiment.
    pub norm_stats: &'a Value,
    /// Tokenizer(s).
    pub tokenizer: &'a Value,
    /// Action-space specification.
    pub action_space: &'a Value,
    /// Run settings of the deployed policy (an object; `{}`: the runtime's defaults).
    pub run_settings: &'a Value,
    /// The scene seeds the weights were trained on (`Manifest::training_seeds`).
    pub training_seeds: &'a [[u64; 2]],
}

/// A policy directory's `policy.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PolicyManifest {
    /// On-disk format version.
    pub format_version: u32,
    /// Always `joyra-policy`.
    pub kind: String,
    /// Checkpoint the weights come from.
    pub source_checkpoint: String,
    /// Its manifest sha256.
    pub source_manifest_sha256: String,
    /// Export time, seconds since the Unix epoch.
    pub created_unix: u64,
    /// The scene seeds the weights were trained on, `[start, end)` pairs (signed with the
    /// manifest; none recorded for exports made before they existed, or for an untrained
    /// policy).
    #[serde(default)]
    pub training_seeds: Vec<[u64; 2]>,
    /// Size and sha256 of every file except this manifest and its signature.
    pub files: BTreeMap<String, FileEntry>,
}

/// A verified policy: manifest, mapped weights and the JSON parts.
#[derive(Debug)]
pub struct LoadedPolicy {
    /// The policy manifest.
    pub manifest: PolicyManifest,
    /// sha256 of `policy.json` (hex).
    pub manifest_sha256: String,
    /// The weights, memory-mapped.
    pub weights: TensorFile,
    /// Model configuration.
    pub model_config: Value,
    /// Normalisation statistics.
    pub norm_stats: Value,
    /// Tokenizer(s).
    pub tokenizer: Value,
    /// Action-space specification.
    pub action_space: Value,
    /// Run settings (`{}` for a policy exported before they existed).
    pub run_settings: Value,
}

fn json_bytes(path: &Path, v: &Value) -> Result<Vec<u8>> {
    serde_json::to_vec_pretty(v).map_err(|e| Error::BadField {
        field: path.display().to_string(),
        why: e.to_string(),
    })
}

/// Writes a signed policy directory at `out_dir` (which must not exist), atomically: built
/// under a temporary sibling name, fsynced, signed, renamed into place.
pub fn export_policy(
    out_dir: &Path,
    inputs: &PolicyInputs,
    key: &SigningKey,
) -> Result<PolicyManifest> {
    if out_dir.exists() {
        return Err(Error::AlreadyExists {
            path: out_dir.to_path_buf(),
        });
    }
    let parent = match out_dir.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let name = out_dir
        .file_name()
        .and_then(|n| n.to_str())
        .ok_or_else(|| Error::InvalidName {
            name: out_dir.display().to_string(),
            why: "policy directory needs a UTF-8 final component",
        })?;
    std::fs::create_dir_all(&parent).map_err(Error::io("create directory", &parent))?;
    let tmp = parent.join(format!(".{name}.tmp-{}", std::process::id()));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(Error::io("remove", &tmp))?;
    }
    std::fs::create_dir(&tmp).map_err(Error::io("create directory", &tmp))?;
    let built = (|| -> Result<PolicyManifest> {
        let mut files = BTreeMap::new();
        let meta = BTreeMap::from([("joyra_kind".to_string(), "policy".to_string())]);
        files.insert(
            WEIGHTS_FILE.to_string(),
            fsio::write_safetensors(&tmp.join(WEIGHTS_FILE), WEIGHTS_FILE, inputs.weights, &meta)?,
        );
        for (fname, v) in [
            (NORM_STATS_FILE, inputs.norm_stats),
            (TOKENIZER_FILE, inputs.tokenizer),
            (ACTION_SPACE_FILE, inputs.action_space),
            (MODEL_CONFIG_FILE, inputs.model_config),
            (RUN_SETTINGS_FILE, inputs.run_settings),
        ] {
            let path = tmp.join(fname);
            let bytes = json_bytes(&path, v)?;
            files.insert(fname.to_string(), fsio::write_hashed(&path, &[&bytes])?);
        }
        let manifest = PolicyManifest {
            format_version: FORMAT_VERSION,
            kind: "joyra-policy".into(),
            source_checkpoint: inputs.source_checkpoint.to_string(),
            source_manifest_sha256: inputs.source_manifest_sha256.to_string(),
            created_unix: fsio::unix_now(),
            training_seeds: inputs.training_seeds.to_vec(),
            files,
        };
        let mpath = tmp.join(POLICY_MANIFEST_FILE);
        let mbytes = serde_json::to_vec_pretty(&manifest).map_err(|e| Error::BadField {
            field: "policy manifest".into(),
            why: e.to_string(),
        })?;
        fsio::write_hashed(&mpath, &[&mbytes])?;
        signing::write_signature_file(&tmp.join(POLICY_SIGNATURE_FILE), &mbytes, key)?;
        fsio::fsync_dir(&tmp)?;
        Ok(manifest)
    })();
    let manifest = match built {
        Ok(m) => m,
        Err(e) => {
            let _ = std::fs::remove_dir_all(&tmp);
            return Err(e);
        }
    };
    std::fs::rename(&tmp, out_dir).map_err(Error::io("rename into place", out_dir))?;
    fsio::fsync_dir(&parent)?;
    tracing::info!(dir = %out_dir.display(), source = inputs.source_checkpoint, "exported signed policy");
    Ok(manifest)
}

/// Loads a policy directory for the robot runtime: refuses it unless it is signed by `key`,
/// the manifest is the one signed, and every file has its recorded size and digest.
pub fn load_policy(dir: &Path, key: &VerifyingKey) -> Result<LoadedPolicy> {
    let mpath = dir.join(POLICY_MANIFEST_FILE);
    let mbytes = std::fs::read(&mpath).map_err(|e| {
        if e.kind() == std::io::ErrorKind::NotFound {
            Error::MissingFile {
                path: mpath.clone(),
            }
        } else {
            Error::Io {
                op: "read",
                path: mpath.clone(),
                source: e,
            }
        }
    })?;
    signing::check_signature_file(&dir.join(POLICY_SIGNATURE_FILE), &mbytes, key)?;
    let bad = |why: String| Error::BadManifest {
        path: mpath.clone(),
        why,
    };
    let manifest: PolicyManifest =
        serde_json::from_slice(&mbytes).map_err(|e| bad(e.to_string()))?;
    if manifest.kind != "joyra-policy"
        || manifest.format_version == 0
        || manifest.format_version > FORMAT_VERSION
    {
        return Err(bad(format!(
            "kind {:?} version {} is not a readable policy",
            manifest.kind, manifest.format_version
        )));
    }
    for name in manifest.files.keys() {
        fsio::check_name(name).map_err(|e| bad(format!("files: {e}")))?;
    }
    for required in [
        WEIGHTS_FILE,
        NORM_STATS_FILE,
        TOKENIZER_FILE,
        ACTION_SPACE_FILE,
        MODEL_CONFIG_FILE,
    ] {
        if !manifest.files.contains_key(required) {
            return Err(bad(format!("files does not list {required}")));
        }
    }
    let mut maps = verify_files(dir, &manifest.files, &[WEIGHTS_FILE])?.into_iter();
    let weights = maps.next().ok_or_else(|| Error::MissingFile {
        path: dir.join(WEIGHTS_FILE),
    })?;
    let read_json = |fname: &str| -> Result<Value> {
        let path = dir.join(fname);
        let bytes = std::fs::read(&path).map_err(Error::io("read", &path))?;
        let entry = manifest
            .files
            .get(fname)
            .ok_or_else(|| Error::MissingFile { path: path.clone() })?;
        let actual = fsio::sha256_hex(&bytes);
        if actual != entry.sha256 {
            return Err(Error::DigestMismatch {
                path,
                expected: entry.sha256.clone(),
                actual,
            });
        }
        serde_json::from_slice(&bytes).map_err(|e| Error::BadManifest {
            path: dir.join(fname),
            why: e.to_string(),
        })
    };
    Ok(LoadedPolicy {
        model_config: read_json(MODEL_CONFIG_FILE)?,
        norm_stats: read_json(NORM_STATS_FILE)?,
        tokenizer: read_json(TOKENIZER_FILE)?,
        action_space: read_json(ACTION_SPACE_FILE)?,
        run_settings: if manifest.files.contains_key(RUN_SETTINGS_FILE) {
            read_json(RUN_SETTINGS_FILE)?
        } else {
            Value::Object(Default::default())
        },
        manifest_sha256: fsio::sha256_hex(&mbytes),
        manifest,
        weights,
    })
}
