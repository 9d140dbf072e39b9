//! The crate's one error type: every variant names the file (or key, line, tensor) and what is
//! wrong with it.

use std::path::PathBuf;

/// Result alias for this crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// What went wrong, and where.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// An operating-system call failed on a path.
    #[error("{op} {path}: {source}")]
    Io {
        /// What was being done ("create", "fsync", "rename", ...).
        op: &'static str,
        /// The path it was done to.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// A checkpoint id, target name or file name is not acceptable.
    #[error("invalid name {name:?}: {why}")]
    InvalidName {
        /// The offending name.
        name: String,
        /// Why it is refused.
        why: &'static str,
    },
    /// Something that must not exist already does.
    #[error("{path} already exists")]
    AlreadyExists {
        /// The path that exists.
        path: PathBuf,
    },
    /// A checkpoint that was asked for is not in the store.
    #[error("checkpoint {id:?} not found in {root}")]
    NotFound {
        /// The id asked for.
        id: String,
        /// The store's root directory.
        root: PathBuf,
    },
    /// A tensor handed to a commit or export is malformed.
    #[error("tensor {name:?} for {file}: {why}")]
    BadTensor {
        /// The file it was meant for (`model.safetensors`, ...).
        file: String,
        /// The tensor's name.
        name: String,
        /// What is wrong.
        why: String,
    },
    /// Manifest fields handed to a commit are malformed.
    #[error("manifest field {field}: {why}")]
    BadField {
        /// The field (e.g. `metrics.loss`).
        field: String,
        /// What is wrong.
        why: String,
    },
    /// A file listed in a manifest is absent.
    #[error("{path}: listed in the manifest but missing")]
    MissingFile {
        /// The missing file.
        path: PathBuf,
    },
    /// A file's size disagrees with its manifest (truncation or growth).
    #[error("{path}: size is {actual} bytes, the manifest says {expected} (truncated or altered)")]
    SizeMismatch {
        /// The file.
        path: PathBuf,
        /// Size recorded in the manifest.
        expected: u64,
        /// Size found on disk.
        actual: u64,
    },
    /// A file's sha256 disagrees with its manifest (corruption or tampering).
    #[error("{path}: sha256 is {actual}, the manifest says {expected} (corrupt or tampered)")]
    DigestMismatch {
        /// The file.
        path: PathBuf,
        /// Digest recorded in the manifest (hex).
        expected: String,
        /// Digest of the bytes on disk (hex).
        actual: String,
    },
    /// A manifest cannot be read or is inconsistent.
    #[error("{path}: bad manifest: {why}")]
    BadManifest {
        /// The manifest file.
        path: PathBuf,
        /// What is wrong.
        why: String,
    },
    /// A safetensors file does not parse or holds something other than f32 tensors.
    #[error("{path}: bad safetensors file: {why}")]
    BadSafetensors {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        why: String,
    },
    /// A tensor asked for is not in the file.
    #[error("{path}: no tensor named {name:?}")]
    NoSuchTensor {
        /// The safetensors file.
        path: PathBuf,
        /// The name asked for.
        name: String,
    },
    /// A checkpoint or policy carries no signature and one is required.
    #[error("{path}: unsigned (no signature file); refusing it")]
    Unsigned {
        /// The signature file that is absent.
        path: PathBuf,
    },
    /// A signature is malformed, made by another key, or does not match the manifest.
    #[error("{path}: signature refused: {why}")]
    BadSignature {
        /// The signature file.
        path: PathBuf,
        /// Why it is refused.
        why: String,
    },
    /// A key file is malformed or has unsafe permissions.
    #[error("key file {path}: {why}")]
    BadKey {
        /// The key file.
        path: PathBuf,
        /// What is wrong.
        why: String,
    },
    /// A promotion history line cannot be read.
    #[error("{path} line {line}: {why}")]
    BadHistory {
        /// The history file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        why: String,
    },
    /// A promotion operation is not possible.
    #[error("target {target:?}: {why}")]
    Promotion {
        /// The robot target.
        target: String,
        /// Why.
        why: String,
    },
}

impl Error {
    /// Wraps an I/O error with the operation and the path.
    pub(crate) fn io(
        op: &'static str,
        path: impl Into<PathBuf>,
    ) -> impl FnOnce(std::io::Error) -> Error {
        let path = path.into();
        move |source| Error::Io { op, path, source }
    }
}
