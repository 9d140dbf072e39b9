//! Durable file I/O and the safetensors format: hashed writes with fsync, atomic replace,
//! directory fsync, and mmapped, zero-copy f32 tensor files.
//!
//! It must not interpret tensor names or manifests.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};

use memmap2::Mmap;
use sha2::{Digest, Sha256};

use crate::error::{Error, Result};
use crate::manifest::FileEntry;

/// A named f32 tensor borrowed from the caller (for a commit) or from a mapped file (on load).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TensorRef<'a> {
    /// Stable hierarchical name, e.g. `blocks.3.attn.wq`.
    pub name: &'a str,
    /// Shape, outermost first; the product must equal `data.len()`.
    pub shape: &'a [usize],
    /// Row-major values.
    pub data: &'a [f32],
}

impl<'a> TensorRef<'a> {
    /// The tensors of a `(name, shape, data)` iterator, such as the model's
    /// `ParamStore::iter()`, as commit input.
    pub fn all(tensors: impl IntoIterator<Item = (&'a str, &'a [usize], &'a [f32])>) -> Vec<Self> {
        tensors
            .into_iter()
            .map(|(name, shape, data)| TensorRef { name, shape, data })
            .collect()
    }
}

/// Chunk size for hashing and writing large buffers.
const CHUNK: usize = 8 << 20;

/// Seconds since the Unix epoch (0 if the clock is before it).
pub(crate) fn unix_now() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0)
}

/// Checks a name used as a directory or file name inside the store: 1..=128 characters of
/// `[A-Za-z0-9._-]`, not starting with a dot.
pub(crate) fn check_name(name: &str) -> Result<()> {
    let bad = |why| Error::InvalidName {
        name: name.to_string(),
        why,
    };
    if name.is_empty() || name.len() > 128 {
        return Err(bad("must be 1 to 128 characters"));
    }
    if name.starts_with('.') {
        return Err(bad("must not start with '.'"));
    }
    if !name
        .bytes()
        .all(|b| b.is_ascii_alphanumeric() || b == b'.' || b == b'_' || b == b'-')
    {
        return Err(bad(
            "only ASCII letters, digits, '.', '_' and '-' are allowed",
        ));
    }
    Ok(())
}

/// fsyncs a directory so that renames and creations inside it are durable.
pub(crate) fn fsync_dir(dir: &Path) -> Result<()> {
    File::open(dir)
        .and_then(|f| f.sync_all())
        .map_err(Error::io("fsync directory", dir))
}

/// Writes `chunks` to a new file at `path`, hashing them with sha256 on a second thread while
/// writing, then fsyncs the file. Returns the size and digest.
pub(crate) fn write_hashed(path: &Path, chunks: &[&[u8]]) -> Result<FileEntry> {
    let size: u64 = chunks.iter().map(|c| c.len() as u64).sum();
    let (digest, written) = std::thread::scope(|s| {
        let hasher = std::thread::Builder::new()
            .name("ckpt-sha256".into())
            .spawn_scoped(s, || {
                let mut h = Sha256::new();
                for c in chunks {
                    for piece in c.chunks(CHUNK) {
                        h.update(piece);
                    }
                }
                h.finalize()
            });
        let written = (|| -> Result<()> {
            let mut f = File::options()
                .write(true)
                .create_new(true)
                .open(path)
                .map_err(Error::io("create", path))?;
            let mut w = std::io::BufWriter::with_capacity(1 << 20, &mut f);
            for c in chunks {
                for piece in c.chunks(CHUNK) {
                    w.write_all(piece).map_err(Error::io("write", path))?;
                }
            }
            w.flush().map_err(Error::io("write", path))?;
            drop(w);
            f.sync_all().map_err(Error::io("fsync", path))
        })();
        let digest = match hasher {
            Ok(handle) => handle.join().ok(),
            Err(_) => None,
        };
        (digest, written)
    });
    written?;
    let digest = match digest {
        Some(d) => d,
        // The hashing thread could not be spawned or panicked: hash on this thread instead.
        None => {
            let mut h = Sha256::new();
            for c in chunks {
                h.update(c);
            }
            h.finalize()
        }
    };
    Ok(FileEntry {
        size,
        sha256: hex::encode(digest),
    })
}

/// Writes `bytes` to `path` through a temporary sibling, fsyncs it, renames it over `path` and
/// fsyncs the directory: readers see the old content or the new, never a mix.
pub(crate) fn atomic_replace(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = stage_replace(path, bytes)?;
    finish_replace(&tmp, path)
}

/// First half of [`atomic_replace`]: writes and fsyncs `bytes` in a temporary sibling of
/// `path` and returns the sibling's path; `path` itself is untouched.
pub(crate) fn stage_replace(path: &Path, bytes: &[u8]) -> Result<PathBuf> {
    let dir = path.parent().unwrap_or(Path::new("."));
    let fname = path.file_name().and_then(|n| n.to_str()).unwrap_or("file");
    let tmp = dir.join(format!(".{fname}.tmp-{}", std::process::id()));
    let _ = std::fs::remove_file(&tmp);
    write_hashed(&tmp, &[bytes])?;
    Ok(tmp)
}

/// Second half of [`atomic_replace`]: renames the staged `tmp` over `path` and fsyncs the
/// directory.
pub(crate) fn finish_replace(tmp: &Path, path: &Path) -> Result<()> {
    let dir = path.parent().unwrap_or(Path::new("."));
    std::fs::rename(tmp, path).map_err(Error::io("rename", tmp))?;
    fsync_dir(dir)
}

/// Writes several files at once, each as [`write_hashed`] does (its own writer thread and its
/// own sha256 thread, fsynced when written), so that one file's hashing and fsync overlap the
/// others' writing. `also` runs on the calling thread meanwhile. Returns the entries in the
/// order of `files`, and `also`'s result; the first error wins.
pub(crate) fn write_hashed_concurrently<T>(
    files: &[(PathBuf, Vec<&[u8]>)],
    also: impl FnOnce() -> Result<T>,
) -> Result<(Vec<FileEntry>, T)> {
    std::thread::scope(|s| {
        let handles: Vec<_> = files
            .iter()
            .map(|(path, chunks)| {
                std::thread::Builder::new()
                    .name("ckpt-write".into())
                    .spawn_scoped(s, move || write_hashed(path, chunks))
            })
            .collect();
        let also = also();
        let mut entries = Vec::with_capacity(files.len());
        let mut first_err = None;
        for ((path, chunks), h) in files.iter().zip(handles) {
            let r = match h {
                Ok(handle) => handle.join().unwrap_or_else(|_| {
                    Err(Error::Io {
                        op: "join writer thread (it panicked)",
                        path: path.clone(),
                        source: std::io::Error::other("writer thread panicked"),
                    })
                }),
                // No thread to spare: write it on this one.
                Err(_) => write_hashed(path, chunks),
            };
            match r {
                Ok(e) => entries.push(e),
                Err(e) => {
                    first_err.get_or_insert(e);
                }
            }
        }
        match (first_err, also) {
            (Some(e), _) => Err(e),
            (None, Err(e)) => Err(e),
            (None, Ok(t)) => Ok((entries, t)),
        }
    })
}

/// sha256 of a byte slice, hex.
pub(crate) fn sha256_hex(bytes: &[u8]) -> String {
    let mut h = Sha256::new();
    for piece in bytes.chunks(CHUNK) {
        h.update(piece);
    }
    hex::encode(h.finalize())
}

/// Builds the safetensors header (length prefix + JSON, space-padded so that the data starts
/// 8-byte aligned) for `tensors` laid out back to back in the given order.
pub(crate) fn safetensors_header(
    file: &str,
    tensors: &[TensorRef],
    metadata: &BTreeMap<String, String>,
) -> Result<Vec<u8>> {
    let bad = |name: &str, why: String| Error::BadTensor {
        file: file.to_string(),
        name: name.to_string(),
        why,
    };
    let mut header = serde_json::Map::new();
    if !metadata.is_empty() {
        header.insert("__metadata__".into(), serde_json::json!(metadata));
    }
    let mut offset = 0usize;
    for t in tensors {
        if t.name.is_empty() || t.name == "__metadata__" {
            return Err(bad(
                t.name,
                "name must be non-empty and not __metadata__".into(),
            ));
        }
        let numel = t.shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
        if numel != Some(t.data.len()) {
            return Err(bad(
                t.name,
                format!("shape {:?} does not hold {} values", t.shape, t.data.len()),
            ));
        }
        let end = offset + std::mem::size_of_val(t.data);
        let info =
            serde_json::json!({"dtype": "F32", "shape": t.shape, "data_offsets": [offset, end]});
        if header.insert(t.name.to_string(), info).is_some() {
            return Err(bad(t.name, "duplicate tensor name".into()));
        }
        offset = end;
    }
    let mut json = serde_json::to_vec(&header).map_err(|e| bad("", e.to_string()))?;
    while (json.len() + 8) % 8 != 0 {
        json.push(b' ');
    }
    let mut out = Vec::with_capacity(json.len() + 8);
    out.extend_from_slice(&(json.len() as u64).to_le_bytes());
    out.extend_from_slice(&json);
    Ok(out)
}

/// The pieces of a safetensors file of f32 tensors: the header, then every tensor's bytes
/// borrowed from the caller's slices (no copy). Write them in order.
pub(crate) fn safetensors_pieces<'a>(header: &'a [u8], tensors: &[TensorRef<'a>]) -> Vec<&'a [u8]> {
    let mut chunks: Vec<&[u8]> = Vec::with_capacity(tensors.len() + 1);
    chunks.push(header);
    chunks.extend(
        tensors
            .iter()
            .map(|t| bytemuck::cast_slice::<f32, u8>(t.data)),
    );
    chunks
}

/// Writes a safetensors file of f32 tensors at `path` (hashing while writing, fsynced).
pub(crate) fn write_safetensors(
    path: &Path,
    file: &str,
    tensors: &[TensorRef],
    metadata: &BTreeMap<String, String>,
) -> Result<FileEntry> {
    let header = safetensors_header(file, tensors, metadata)?;
    write_hashed(path, &safetensors_pieces(&header, tensors))
}

/// Maps a file read-only.
#[allow(unsafe_code)]
pub(crate) fn map_file(path: &Path) -> Result<Mmap> {
    let f = File::open(path).map_err(|e| {
        if e.kind() == std::io::ErrorKind::NotFound {
            Error::MissingFile {
                path: path.to_path_buf(),
            }
        } else {
            Error::Io {
                op: "open",
                path: path.to_path_buf(),
                source: e,
            }
        }
    })?;
    // SAFETY: the map is read-only and the files mapped are inside committed checkpoint or
    // policy directories, which this crate never writes to again (retention renames a
    // directory away before deleting it). Another process truncating the file while it is
    // mapped would be outside the store's contract; that is documented on `Store::load`.
    unsafe { Mmap::map(&f) }.map_err(Error::io("mmap", path))
}

/// A verified, memory-mapped safetensors file of f32 tensors; tensors are borrowed from the map.
pub struct TensorFile {
    path: PathBuf,
    map: Mmap,
    data_start: usize,
    /// name → (shape, byte range within the data section), in file order.
    index: Vec<(String, Vec<usize>, usize, usize)>,
    by_name: BTreeMap<String, usize>,
    metadata: BTreeMap<String, String>,
}

impl std::fmt::Debug for TensorFile {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TensorFile")
            .field("path", &self.path)
            .field("tensors", &self.index.len())
            .field("bytes", &self.map.len())
            .finish()
    }
}

impl TensorFile {
    /// Parses a mapped safetensors file (the caller has verified its digest); every tensor must
    /// be F32 and 4-byte aligned in memory.
    pub(crate) fn parse(path: &Path, map: Mmap) -> Result<TensorFile> {
        let bad = |why: String| Error::BadSafetensors {
            path: path.to_path_buf(),
            why,
        };
        let (n, meta) =
            safetensors::SafeTensors::read_metadata(&map).map_err(|e| bad(e.to_string()))?;
        let data_start = 8 + n;
        let mut index: Vec<(String, Vec<usize>, usize, usize)> = meta
            .tensors()
            .into_iter()
            .map(|(name, info)| {
                (
                    name,
                    info.shape.clone(),
                    info.data_offsets.0,
                    info.data_offsets.1,
                )
            })
            .collect();
        for (name, _, s, _) in &index {
            let info = meta
                .info(name)
                .ok_or_else(|| bad(format!("tensor {name:?} vanished")))?;
            if info.dtype != safetensors::Dtype::F32 {
                return Err(bad(format!(
                    "tensor {name:?} is {:?}, only F32 is stored",
                    info.dtype
                )));
            }
            let addr = map.as_ptr() as usize + data_start + s;
            if addr & (std::mem::align_of::<f32>() - 1) != 0 {
                return Err(bad(format!("tensor {name:?} is not 4-byte aligned")));
            }
        }
        index.sort_by_key(|(_, _, s, _)| *s);
        let by_name = index
            .iter()
            .enumerate()
            .map(|(i, (n, ..))| (n.clone(), i))
            .collect();
        let metadata = meta
            .metadata()
            .as_ref()
            .map(|m| m.iter().map(|(k, v)| (k.clone(), v.clone())).collect())
            .unwrap_or_default();
        Ok(TensorFile {
            path: path.to_path_buf(),
            map,
            data_start,
            index,
            by_name,
            metadata,
        })
    }

    /// The file this was mapped from.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Size of the file in bytes.
    pub fn byte_len(&self) -> usize {
        self.map.len()
    }

    /// The `__metadata__` string map of the file.
    pub fn metadata(&self) -> &BTreeMap<String, String> {
        &self.metadata
    }

    /// Number of tensors.
    pub fn len(&self) -> usize {
        self.index.len()
    }

    /// Whether the file holds no tensors.
    pub fn is_empty(&self) -> bool {
        self.index.is_empty()
    }

    /// Tensor names in file order.
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.index.iter().map(|(n, ..)| n.as_str())
    }

    fn view(&self, i: usize) -> Result<TensorRef<'_>> {
        let (name, shape, s, e) = &self.index[i];
        let bytes = &self.map[self.data_start + s..self.data_start + e];
        let data =
            bytemuck::try_cast_slice::<u8, f32>(bytes).map_err(|err| Error::BadSafetensors {
                path: self.path.clone(),
                why: format!("tensor {name:?}: {err}"),
            })?;
        Ok(TensorRef { name, shape, data })
    }

    /// The tensor called `name`, borrowed from the map (no copy).
    pub fn get(&self, name: &str) -> Result<TensorRef<'_>> {
        match self.by_name.get(name) {
            Some(&i) => self.view(i),
            None => Err(Error::NoSuchTensor {
                path: self.path.clone(),
                name: name.to_string(),
            }),
        }
    }

    /// Every tensor, in file order.
    pub fn tensors(&self) -> Result<Vec<TensorRef<'_>>> {
        (0..self.index.len()).map(|i| self.view(i)).collect()
    }
}
