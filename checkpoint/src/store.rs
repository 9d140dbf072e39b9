//! The checkpoint store: a directory of checkpoint directories plus a `LATEST` pointer.
//! Commit is atomic (temp dir → fsync → rename → fsync parent), load verifies every byte,
//! retention deletes only what policy allows.
//!
//! It must not know the model's architecture, and it assumes one writer per store (readers
//! may be many).

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use ed25519_dalek::{SigningKey, VerifyingKey};

use crate::error::{Error, Result};
use crate::fsio::{self, TensorFile, TensorRef};
use crate::manifest::{FileEntry, Manifest, ManifestFields, FORMAT_VERSION};
use crate::promotion::Promotions;
use crate::signing::{self, SignatureFile};

/// Model parameters file of a checkpoint.
pub const MODEL_FILE: &str = "model.safetensors";
/// Optimiser state (AdamW moments) file of a checkpoint.
pub const OPTIM_FILE: &str = "optim.safetensors";
/// The manifest file of a checkpoint.
pub const MANIFEST_FILE: &str = "manifest.json";
/// The detached ed25519 signature over the manifest digest.
pub const SIGNATURE_FILE: &str = "signature.json";
/// The store's pointer to its latest committed checkpoint.
pub const LATEST_FILE: &str = "LATEST";
/// Directory of promotion pointers and histories inside a store.
pub const PROMOTIONS_DIR: &str = "promotions";

const RESERVED_FILES: [&str; 4] = [MODEL_FILE, OPTIM_FILE, MANIFEST_FILE, SIGNATURE_FILE];
const RESERVED_IDS: [&str; 2] = [LATEST_FILE, PROMOTIONS_DIR];

/// The id (directory name) of a committed checkpoint, e.g. `s2-000500`.
#[derive(Clone, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct CheckpointId(String);

impl CheckpointId {
    /// The id as a string.
    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl std::fmt::Display for CheckpointId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

/// Whether a checkpoint verified.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Validity {
    /// Every file is present with the recorded size and digest, and parses.
    Valid,
    /// It does not verify; the text says which file and what.
    Invalid(String),
}

/// One row of [`Store::list`].
#[derive(Clone, Debug)]
pub struct Entry {
    /// The checkpoint id.
    pub id: CheckpointId,
    /// The manifest, when it could be read.
    pub manifest: Option<Manifest>,
    /// sha256 of `manifest.json` (hex), when it could be read.
    pub manifest_sha256: Option<String>,
    /// Total bytes of the files the manifest lists (0 without a manifest).
    pub total_bytes: u64,
    /// Whether a signature file is present (not checked against any key here).
    pub signed: bool,
    /// Result of full verification.
    pub validity: Validity,
}

/// Keep the best `n` checkpoints by a named metric.
#[derive(Clone, Debug, PartialEq)]
pub struct BestBy {
    /// The metric name in the manifest's `metrics`.
    pub metric: String,
    /// How many to keep.
    pub n: usize,
    /// Whether larger values are better (success rate) or smaller (loss).
    pub higher_is_better: bool,
}

/// A retention policy. Checkpoints kept: the last `keep_last` valid ones, the best by
/// `keep_best`, those in `protect`, every checkpoint named in the store's promotion histories,
/// the `LATEST` target, and — whatever the numbers — at least the newest valid one. Invalid
/// checkpoints are never deleted by retention (they stay for inspection).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Retention {
    /// Number of newest valid checkpoints to keep.
    pub keep_last: usize,
    /// Best-N by metric.
    pub keep_best: Option<BestBy>,
    /// Ids the caller wants kept regardless.
    pub protect: BTreeSet<String>,
}

/// A verified checkpoint: its manifest and its two tensor files, memory-mapped.
#[derive(Debug)]
pub struct Loaded {
    id: CheckpointId,
    dir: PathBuf,
    manifest: Manifest,
    manifest_sha256: String,
    model: TensorFile,
    optim: TensorFile,
}

impl Loaded {
    /// The checkpoint id.
    pub fn id(&self) -> &CheckpointId {
        &self.id
    }
    /// The checkpoint directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }
    /// The manifest.
    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }
    /// sha256 of `manifest.json` (hex) — what signatures and promotion records refer to.
    pub fn manifest_sha256(&self) -> &str {
        &self.manifest_sha256
    }
    /// The model parameters.
    pub fn model(&self) -> &TensorFile {
        &self.model
    }
    /// The optimiser state.
    pub fn optim(&self) -> &TensorFile {
        &self.optim
    }
    /// Reads an extra file of the checkpoint, checking its size and digest again.
    pub fn extra(&self, name: &str) -> Result<Vec<u8>> {
        let entry = self
            .manifest
            .files
            .get(name)
            .filter(|_| name != MODEL_FILE && name != OPTIM_FILE)
            .ok_or_else(|| Error::InvalidName {
                name: name.to_string(),
                why: "not an extra file of this checkpoint",
            })?;
        let path = self.dir.join(name);
        let bytes = read_listed(&path)?;
        check_bytes(&path, entry, &bytes)?;
        Ok(bytes)
    }
}

fn read_listed(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| {
        if e.kind() == std::io::ErrorKind::NotFound {
            Error::MissingFile {
                path: path.to_path_buf(),
            }
        } else {
            Error::Io {
                op: "read",
                path: path.to_path_buf(),
                source: e,
            }
        }
    })
}

fn check_bytes(path: &Path, entry: &FileEntry, bytes: &[u8]) -> Result<()> {
    if bytes.len() as u64 != entry.size {
        return Err(Error::SizeMismatch {
            path: path.to_path_buf(),
            expected: entry.size,
            actual: bytes.len() as u64,
        });
    }
    let actual = fsio::sha256_hex(bytes);
    if actual != entry.sha256 {
        return Err(Error::DigestMismatch {
            path: path.to_path_buf(),
            expected: entry.sha256.clone(),
            actual,
        });
    }
    Ok(())
}

/// Checks that `entry` holds for the file at `path` and maps it.
fn verify_mapped(path: &Path, entry: &FileEntry) -> Result<memmap2::Mmap> {
    let meta = std::fs::metadata(path).map_err(|e| {
        if e.kind() == std::io::ErrorKind::NotFound {
            Error::MissingFile {
                path: path.to_path_buf(),
            }
        } else {
            Error::Io {
                op: "stat",
                path: path.to_path_buf(),
                source: e,
            }
        }
    })?;
    if meta.len() != entry.size {
        return Err(Error::SizeMismatch {
            path: path.to_path_buf(),
            expected: entry.size,
            actual: meta.len(),
        });
    }
    let map = fsio::map_file(path)?;
    check_bytes(path, entry, &map)?;
    Ok(map)
}

/// Parses and checks a manifest's bytes (version, id, file names).
fn parse_manifest(path: &Path, bytes: &[u8], dir_name: &str) -> Result<Manifest> {
    let bad = |why: String| Error::BadManifest {
        path: path.to_path_buf(),
        why,
    };
    let m: Manifest = serde_json::from_slice(bytes).map_err(|e| bad(e.to_string()))?;
    if m.format_version == 0 || m.format_version > FORMAT_VERSION {
        return Err(bad(format!(
            "format_version {} is not supported (this build reads 1..={FORMAT_VERSION})",
            m.format_version
        )));
    }
    if m.id != dir_name {
        return Err(bad(format!(
            "id {:?} does not match the directory {dir_name:?}",
            m.id
        )));
    }
    for required in [MODEL_FILE, OPTIM_FILE] {
        if !m.files.contains_key(required) {
            return Err(bad(format!("files does not list {required}")));
        }
    }
    for name in m.files.keys() {
        fsio::check_name(name).map_err(|e| bad(format!("files: {e}")))?;
        if name == MANIFEST_FILE || name == SIGNATURE_FILE {
            return Err(bad(format!("files lists {name}, which cannot be in it")));
        }
    }
    Ok(m)
}

/// Verifies every file of a checkpoint or policy directory against `files`, mapping the
/// safetensors ones named in `mapped` (returned in that order). Large files are hashed on two
/// threads.
pub(crate) fn verify_files(
    dir: &Path,
    files: &BTreeMap<String, FileEntry>,
    mapped: &[&str],
) -> Result<Vec<TensorFile>> {
    let mut results: Vec<Option<Result<memmap2::Mmap>>> = Vec::new();
    std::thread::scope(|s| -> Result<()> {
        let (first, rest) = match mapped.split_first() {
            Some((f, r)) => (Some(*f), r),
            None => (None, &[][..]),
        };
        let first_handle = first.map(|name| {
            let path = dir.join(name);
            let entry = files.get(name).cloned();
            std::thread::Builder::new()
                .name("ckpt-verify".into())
                .spawn_scoped(s, move || match entry {
                    Some(e) => verify_mapped(&path, &e),
                    None => Err(Error::BadManifest {
                        path: path.clone(),
                        why: format!("files does not list {}", path.display()),
                    }),
                })
        });
        // Everything else on this thread meanwhile.
        let mut rest_maps = Vec::new();
        let mut rest_err = None;
        for name in rest {
            let path = dir.join(name);
            match files.get(*name) {
                Some(e) => rest_maps.push(verify_mapped(&path, e)),
                None => rest_maps.push(Err(Error::BadManifest {
                    path,
                    why: format!("files does not list {name}"),
                })),
            }
        }
        for (name, entry) in files {
            if mapped.contains(&name.as_str()) {
                continue;
            }
            let path = dir.join(name);
            if let Err(e) = read_listed(&path).and_then(|b| check_bytes(&path, entry, &b)) {
                rest_err.get_or_insert(e);
            }
        }
        if let Some(h) = first_handle {
            let first_result = match h {
                Ok(handle) => handle.join().unwrap_or_else(|_| {
                    Err(Error::BadManifest {
                        path: dir.to_path_buf(),
                        why: "verifier thread panicked".into(),
                    })
                }),
                Err(e) => Err(Error::Io {
                    op: "spawn verifier thread",
                    path: dir.to_path_buf(),
                    source: e,
                }),
            };
            results.push(Some(first_result));
        }
        results.extend(rest_maps.into_iter().map(Some));
        match rest_err {
            Some(e) => Err(e),
            None => Ok(()),
        }
    })?;
    let mut out = Vec::with_capacity(mapped.len());
    for (name, r) in mapped.iter().zip(results) {
        let map = r.unwrap_or_else(|| {
            Err(Error::MissingFile {
                path: dir.join(name),
            })
        })?;
        out.push(TensorFile::parse(&dir.join(name), map)?);
    }
    Ok(out)
}

/// A directory of checkpoints.
#[derive(Clone, Debug)]
pub struct Store {
    root: PathBuf,
}

impl Store {
    /// Opens (creating if needed) a store rooted at `root`.
    pub fn open(root: impl AsRef<Path>) -> Result<Store> {
        let root = root.as_ref().to_path_buf();
        std::fs::create_dir_all(&root).map_err(Error::io("create directory", &root))?;
        Ok(Store { root })
    }

    /// The store's root directory.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// The directory a checkpoint id lives in.
    pub fn dir(&self, id: &str) -> PathBuf {
        self.root.join(id)
    }

    fn check_id(id: &str) -> Result<()> {
        fsio::check_name(id)?;
        if RESERVED_IDS.contains(&id) {
            return Err(Error::InvalidName {
                name: id.to_string(),
                why: "reserved by the store",
            });
        }
        Ok(())
    }

    /// Removes temporary directories left by writers that no longer run (crashed commits)
    /// (and the `LATEST` they staged) and half-deleted ones left by an interrupted retention.
    fn sweep(&self) -> Result<()> {
        let me = std::process::id().to_string();
        let rd = std::fs::read_dir(&self.root).map_err(Error::io("read directory", &self.root))?;
        for e in rd.flatten() {
            let name = e.file_name().to_string_lossy().to_string();
            let dead = |pid: &str| pid != me && !Path::new("/proc").join(pid).exists();
            let stale = if let Some(rest) = name.strip_prefix(".tmp-") {
                dead(rest.split('-').next().unwrap_or(""))
            } else if let Some(pid) = name.strip_prefix(&format!(".{LATEST_FILE}.tmp-")) {
                // A LATEST staged by a commit that never got to rename it.
                dead(pid)
            } else {
                name.starts_with(".trash-")
            };
            if stale {
                tracing::debug!(path = %e.path().display(), "removing stale temporary directory");
                let _ = if e.path().is_dir() {
                    std::fs::remove_dir_all(e.path())
                } else {
                    std::fs::remove_file(e.path())
                };
            }
        }
        Ok(())
    }

    /// Commits a checkpoint atomically and points `LATEST` at it.
    ///
    /// `model` and `optim` become `model.safetensors` and `optim.safetensors`; each of
    /// `extra_files` (plain names such as `norm_stats.json`) is written beside them. Every
    /// file's size and sha256 go into the manifest. After a crash at any point the store holds
    /// either the previous state or the new checkpoint, never a partial one.
    pub fn commit(
        &self,
        id: &str,
        model: &[TensorRef],
        optim: &[TensorRef],
        fields: &ManifestFields,
        extra_files: &[(&str, &[u8])],
    ) -> Result<CheckpointId> {
        Self::check_id(id)?;
        for (k, v) in &fields.metrics {
            if !v.is_finite() {
                return Err(Error::BadField {
                    field: format!("metrics.{k}"),
                    why: format!("{v} is not finite"),
                });
            }
        }
        let mut seen = BTreeSet::new();
        for (name, _) in extra_files {
            fsio::check_name(name)?;
            if RESERVED_FILES.contains(name) {
                return Err(Error::InvalidName {
                    name: name.to_string(),
                    why: "reserved file name",
                });
            }
            if !seen.insert(*name) {
                return Err(Error::InvalidName {
                    name: name.to_string(),
                    why: "extra file given twice",
                });
            }
        }
        let dest = self.dir(id);
        if dest.exists() {
            return Err(Error::AlreadyExists { path: dest });
        }
        self.sweep()?;
        let tmp = self.root.join(format!(".tmp-{}-{id}", std::process::id()));
        if tmp.exists() {
            std::fs::remove_dir_all(&tmp).map_err(Error::io("remove", &tmp))?;
        }
        std::fs::create_dir(&tmp).map_err(Error::io("create directory", &tmp))?;
        let latest_path = self.root.join(LATEST_FILE);
        let staged = match self.write_into(&tmp, id, model, optim, fields, extra_files) {
            Ok(staged) => staged,
            Err(e) => {
                let _ = std::fs::remove_dir_all(&tmp);
                let staged = format!(".{LATEST_FILE}.tmp-{}", std::process::id());
                let _ = std::fs::remove_file(self.root.join(staged));
                return Err(e);
            }
        };
        if let Err(e) = std::fs::rename(&tmp, &dest) {
            let _ = std::fs::remove_dir_all(&tmp);
            let _ = std::fs::remove_file(&staged);
            return Err(Error::Io {
                op: "rename into place",
                path: dest,
                source: e,
            });
        }
        // The checkpoint is durable before LATEST may name it.
        fsio::fsync_dir(&self.root)?;
        fsio::finish_replace(&staged, &latest_path)?;
        tracing::info!(
            id,
            step = fields.step,
            stage = fields.stage,
            "checkpoint committed"
        );
        Ok(CheckpointId(id.to_string()))
    }

    /// Writes every file of checkpoint `id` into `tmp` and fsyncs it; meanwhile stages the new
    /// `LATEST` content (written and fsynced under a temporary name, not yet renamed) and
    /// returns the staged file's path. The model and optimiser files are written at once, each
    /// by its own writer thread with its own sha256 thread, straight from the caller's slices;
    /// the extra files and the staging run on this thread meanwhile.
    fn write_into(
        &self,
        tmp: &Path,
        id: &str,
        model: &[TensorRef],
        optim: &[TensorRef],
        fields: &ManifestFields,
        extra_files: &[(&str, &[u8])],
    ) -> Result<PathBuf> {
        let mut headers = Vec::with_capacity(2);
        for (name, tensors, kind) in [(MODEL_FILE, model, "model"), (OPTIM_FILE, optim, "optim")] {
            let meta = BTreeMap::from([
                ("joyra_checkpoint".to_string(), id.to_string()),
                ("joyra_kind".to_string(), kind.to_string()),
            ]);
            headers.push(fsio::safetensors_header(name, tensors, &meta)?);
        }
        let big = [
            (
                tmp.join(MODEL_FILE),
                fsio::safetensors_pieces(&headers[0], model),
            ),
            (
                tmp.join(OPTIM_FILE),
                fsio::safetensors_pieces(&headers[1], optim),
            ),
        ];
        let (entries, (mut files, staged)) = fsio::write_hashed_concurrently(&big, || {
            let mut files = BTreeMap::new();
            for (name, bytes) in extra_files {
                files.insert(
                    name.to_string(),
                    fsio::write_hashed(&tmp.join(name), &[bytes])?,
                );
            }
            let staged =
                fsio::stage_replace(&self.root.join(LATEST_FILE), format!("{id}\n").as_bytes())?;
            Ok((files, staged))
        })?;
        for (name, entry) in [MODEL_FILE, OPTIM_FILE].into_iter().zip(entries) {
            files.insert(name.to_string(), entry);
        }
        let result = (|| {
            let manifest = Manifest::new(id, fields, files, fsio::unix_now());
            let json = serde_json::to_vec_pretty(&manifest).map_err(|e| Error::BadField {
                field: "manifest".into(),
                why: e.to_string(),
            })?;
            fsio::write_hashed(&tmp.join(MANIFEST_FILE), &[&json])?;
            fsio::fsync_dir(tmp)
        })();
        match result {
            Ok(()) => Ok(staged),
            Err(e) => {
                let _ = std::fs::remove_file(&staged);
                Err(e)
            }
        }
    }

    /// Points `LATEST` at `id` (atomically: write temp, fsync, rename, fsync the root).
    pub fn set_latest(&self, id: &str) -> Result<()> {
        Self::check_id(id)?;
        if !self.dir(id).is_dir() {
            return Err(Error::NotFound {
                id: id.to_string(),
                root: self.root.clone(),
            });
        }
        fsio::atomic_replace(&self.root.join(LATEST_FILE), format!("{id}\n").as_bytes())
    }

    /// The checkpoint `LATEST` points at (not verified; see [`Store::latest_valid`]).
    pub fn latest(&self) -> Result<Option<CheckpointId>> {
        let path = self.root.join(LATEST_FILE);
        match std::fs::read_to_string(&path) {
            Ok(s) => {
                let id = s.trim();
                Self::check_id(id)?;
                Ok(Some(CheckpointId(id.to_string())))
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(Error::Io {
                op: "read",
                path,
                source: e,
            }),
        }
    }

    fn read_manifest_bytes(&self, id: &str) -> Result<(PathBuf, Vec<u8>)> {
        Self::check_id(id)?;
        let dir = self.dir(id);
        if !dir.is_dir() {
            return Err(Error::NotFound {
                id: id.to_string(),
                root: self.root.clone(),
            });
        }
        let path = dir.join(MANIFEST_FILE);
        let bytes = read_listed(&path)?;
        Ok((dir, bytes))
    }

    fn load_from(&self, id: &str, dir: PathBuf, bytes: &[u8]) -> Result<Loaded> {
        let manifest = parse_manifest(&dir.join(MANIFEST_FILE), bytes, id)?;
        let mut maps = verify_files(&dir, &manifest.files, &[MODEL_FILE, OPTIM_FILE])?.into_iter();
        let (Some(model), Some(optim)) = (maps.next(), maps.next()) else {
            return Err(Error::MissingFile {
                path: dir.join(MODEL_FILE),
            });
        };
        Ok(Loaded {
            id: CheckpointId(id.to_string()),
            dir,
            manifest,
            manifest_sha256: fsio::sha256_hex(bytes),
            model,
            optim,
        })
    }

    /// Loads a checkpoint, verifying the manifest and every file's size and sha256; the tensor
    /// files are memory-mapped and their tensors borrowed without copying. Any corruption
    /// (bit flip, truncation, missing file, bad manifest) is an error naming the file and what.
    /// The files must not be modified while the result is alive.
    pub fn load(&self, id: &str) -> Result<Loaded> {
        let (dir, bytes) = self.read_manifest_bytes(id)?;
        self.load_from(id, dir, &bytes)
    }

    /// Like [`Store::load`], and first requires a valid signature by `key` over the manifest
    /// digest: what the robot runtime uses to refuse unsigned or tampered checkpoints.
    pub fn load_signed(&self, id: &str, key: &VerifyingKey) -> Result<Loaded> {
        let (dir, bytes) = self.read_manifest_bytes(id)?;
        signing::check_signature_file(&dir.join(SIGNATURE_FILE), &bytes, key)?;
        self.load_from(id, dir, &bytes)
    }

    /// Verifies a checkpoint and signs its manifest digest, writing `signature.json` in its
    /// directory (atomically). Returns what was written (no secret material).
    pub fn sign(&self, id: &str, key: &SigningKey) -> Result<SignatureFile> {
        let (dir, bytes) = self.read_manifest_bytes(id)?;
        self.load_from(id, dir.clone(), &bytes)?;
        signing::write_signature_file(&dir.join(SIGNATURE_FILE), &bytes, key)
    }

    /// Verifies a checkpoint fully (see [`Store::load`]).
    pub fn verify(&self, id: &str) -> Result<()> {
        self.load(id).map(|_| ())
    }

    /// Names of the checkpoint directories (not verified), unordered.
    fn ids(&self) -> Result<Vec<String>> {
        let rd = std::fs::read_dir(&self.root).map_err(Error::io("read directory", &self.root))?;
        let mut ids = Vec::new();
        for e in rd {
            let e = e.map_err(Error::io("read directory", &self.root))?;
            let name = e.file_name().to_string_lossy().to_string();
            if Self::check_id(&name).is_ok() && e.path().is_dir() {
                ids.push(name);
            }
        }
        Ok(ids)
    }

    /// Every checkpoint, oldest first (by stage, step, commit time, id; those without a
    /// readable manifest first), each fully verified.
    pub fn list(&self) -> Result<Vec<Entry>> {
        let mut out = Vec::new();
        for id in self.ids()? {
            let dir = self.dir(&id);
            let signed = dir.join(SIGNATURE_FILE).is_file();
            let (manifest, sha, validity) = match self.read_manifest_bytes(&id) {
                Err(e) => (None, None, Validity::Invalid(e.to_string())),
                Ok((dir, bytes)) => {
                    let sha = fsio::sha256_hex(&bytes);
                    let manifest = parse_manifest(&dir.join(MANIFEST_FILE), &bytes, &id).ok();
                    let validity = match self.load_from(&id, dir, &bytes) {
                        Ok(_) => Validity::Valid,
                        Err(e) => Validity::Invalid(e.to_string()),
                    };
                    (manifest, Some(sha), validity)
                }
            };
            let total_bytes = manifest.as_ref().map(|m| m.total_bytes()).unwrap_or(0);
            out.push(Entry {
                id: CheckpointId(id),
                manifest,
                manifest_sha256: sha,
                total_bytes,
                signed,
                validity,
            });
        }
        out.sort_by_key(order_key);
        Ok(out)
    }

    /// The newest checkpoint that verifies: `LATEST` if it does, otherwise the newest valid one
    /// by (stage, step, time), skipping corrupt ones (each skip is logged with its reason).
    pub fn latest_valid(&self) -> Result<Option<(CheckpointId, Loaded)>> {
        let latest = self.latest().ok().flatten();
        if let Some(id) = &latest {
            match self.load(id.as_str()) {
                Ok(l) => return Ok(Some((id.clone(), l))),
                Err(e) => {
                    tracing::warn!(id = %id, error = %e, "LATEST does not verify; looking for an older one")
                }
            }
        }
        let mut keyed = Vec::new();
        for id in self.ids()? {
            if let Ok((dir, bytes)) = self.read_manifest_bytes(&id) {
                if let Ok(m) = parse_manifest(&dir.join(MANIFEST_FILE), &bytes, &id) {
                    keyed.push(((m.stage, m.step, m.created_unix, id.clone()), id));
                }
            }
        }
        keyed.sort();
        for (_, id) in keyed.into_iter().rev() {
            if latest.as_ref().is_some_and(|l| l.as_str() == id) {
                continue;
            }
            match self.load(&id) {
                Ok(l) => return Ok(Some((CheckpointId(id), l))),
                Err(e) => tracing::warn!(id, error = %e, "skipping corrupt checkpoint"),
            }
        }
        Ok(None)
    }

    /// The store's promotion pointers (`<root>/promotions`).
    pub fn promotions(&self) -> Result<Promotions> {
        Promotions::open(self.root.join(PROMOTIONS_DIR))
    }

    /// Applies a retention policy and returns the ids it deleted (oldest first). See
    /// [`Retention`] for what is always kept. A deleted checkpoint is first renamed to a hidden
    /// name, so an interrupted deletion never leaves a partial checkpoint visible.
    pub fn apply_retention(&self, policy: &Retention) -> Result<Vec<CheckpointId>> {
        let entries = self.list()?;
        let valid: Vec<&Entry> = entries
            .iter()
            .filter(|e| e.validity == Validity::Valid && e.manifest.is_some())
            .collect();
        let mut keep: BTreeSet<String> = policy.protect.clone();
        keep.extend(self.promotions()?.referenced()?);
        if let Some(l) = self.latest()? {
            keep.insert(l.0);
        }
        for e in valid.iter().rev().take(policy.keep_last) {
            keep.insert(e.id.0.clone());
        }
        if let Some(best) = &policy.keep_best {
            let mut scored: Vec<(f64, &str)> = valid
                .iter()
                .filter_map(|e| {
                    let m = e.manifest.as_ref()?;
                    Some((*m.metrics.get(&best.metric)?, e.id.as_str()))
                })
                .collect();
            scored.sort_by(|a, b| a.0.total_cmp(&b.0));
            if best.higher_is_better {
                scored.reverse();
            }
            keep.extend(
                scored
                    .into_iter()
                    .take(best.n)
                    .map(|(_, id)| id.to_string()),
            );
        }
        if !valid.iter().any(|e| keep.contains(e.id.as_str())) {
            if let Some(newest) = valid.last() {
                keep.insert(newest.id.0.clone());
            }
        }
        let mut deleted = Vec::new();
        for e in &valid {
            if keep.contains(e.id.as_str()) {
                continue;
            }
            let dir = self.dir(e.id.as_str());
            let trash = self.root.join(format!(".trash-{}", e.id));
            std::fs::rename(&dir, &trash).map_err(Error::io("rename for deletion", &dir))?;
            fsio::fsync_dir(&self.root)?;
            std::fs::remove_dir_all(&trash).map_err(Error::io("remove", &trash))?;
            tracing::info!(id = %e.id, "retention deleted checkpoint");
            deleted.push(e.id.clone());
        }
        Ok(deleted)
    }
}

fn order_key(e: &Entry) -> (bool, u8, u64, u64, String) {
    match &e.manifest {
        Some(m) => (true, m.stage, m.step, m.created_unix, e.id.0.clone()),
        None => (false, 0, 0, 0, e.id.0.clone()),
    }
}
