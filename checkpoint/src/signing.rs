//! Signing: ed25519 over the sha256 digest of a manifest (checkpoint or policy), key files, and
//! the verification the robot runtime uses to refuse unsigned or tampered artefacts.
//!
//! It must never write secret key material anywhere but the secret key file (mode 0600): not
//! to logs, manifests, signature files or `Debug` output.

use std::io::Write;
use std::os::unix::fs::{OpenOptionsExt, PermissionsExt};
use std::path::{Path, PathBuf};

use ed25519_dalek::pkcs8::{DecodePrivateKey, DecodePublicKey, EncodePrivateKey, EncodePublicKey};
use ed25519_dalek::{Signature, Signer, SigningKey, VerifyingKey};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::error::{Error, Result};
use crate::fsio;

/// File name of the secret key written by [`generate_keypair`] (PKCS#8 PEM, mode 0600).
pub const SECRET_KEY_FILE: &str = "joyra-signing.key";
/// File name of the public key written by [`generate_keypair`] (SPKI PEM).
pub const PUBLIC_KEY_FILE: &str = "joyra-signing.pub";
/// Domain separation prefix of the signed message.
const DOMAIN: &[u8] = b"joyra-manifest-sha256-v1\0";

/// Where [`generate_keypair`] put the keys.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct GeneratedKeys {
    /// The secret key file (mode 0600).
    pub secret_path: PathBuf,
    /// The public key file.
    pub public_path: PathBuf,
    /// Short id of the public key ([`key_id`]).
    pub key_id: String,
}

/// A detached signature file (`signature.json`): public data only.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct SignatureFile {
    /// Always `ed25519`.
    pub algorithm: String,
    /// [`key_id`] of the signing key's public half.
    pub key_id: String,
    /// Hex sha256 of the manifest bytes that were signed.
    pub manifest_sha256: String,
    /// Hex ed25519 signature over the domain-separated digest.
    pub signature: String,
}

/// A short, stable id of a public key: the first 16 hex digits of sha256 of its bytes.
pub fn key_id(key: &VerifyingKey) -> String {
    let d = Sha256::digest(key.as_bytes());
    hex::encode(&d[..8])
}

/// The key pair in `dir` (`joyra-signing.key` / `.pub`), generated there first if `dir` holds
/// no secret key yet: what a local job or the quickstart signs its policies with.
pub fn load_or_generate_keypair(dir: &Path) -> Result<(SigningKey, VerifyingKey)> {
    if !dir.join(SECRET_KEY_FILE).exists() {
        generate_keypair(dir)?;
    }
    Ok((
        load_signing_key(&dir.join(SECRET_KEY_FILE))?,
        load_verifying_key(&dir.join(PUBLIC_KEY_FILE))?,
    ))
}

/// Generates an ed25519 key pair into `dir` (created if needed): the secret key with mode
/// 0600, the public key world-readable. Refuses to overwrite existing keys.
pub fn generate_keypair(dir: &Path) -> Result<GeneratedKeys> {
    std::fs::create_dir_all(dir).map_err(Error::io("create directory", dir))?;
    let secret_path = dir.join(SECRET_KEY_FILE);
    let public_path = dir.join(PUBLIC_KEY_FILE);
    for p in [&secret_path, &public_path] {
        if p.exists() {
            return Err(Error::AlreadyExists { path: p.clone() });
        }
    }
    let key = SigningKey::generate(&mut rand::rngs::OsRng);
    let pem = key
        .to_pkcs8_pem(ed25519_dalek::pkcs8::spki::der::pem::LineEnding::LF)
        .map_err(|e| Error::BadKey {
            path: secret_path.clone(),
            why: e.to_string(),
        })?;
    {
        let mut f = std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .mode(0o600)
            .open(&secret_path)
            .map_err(Error::io("create", &secret_path))?;
        f.write_all(pem.as_bytes())
            .map_err(Error::io("write", &secret_path))?;
        f.sync_all().map_err(Error::io("fsync", &secret_path))?;
    }
    let public = key.verifying_key();
    let pub_pem = public
        .to_public_key_pem(ed25519_dalek::pkcs8::spki::der::pem::LineEnding::LF)
        .map_err(|e| Error::BadKey {
            path: public_path.clone(),
            why: e.to_string(),
        })?;
    fsio::atomic_replace(&public_path, pub_pem.as_bytes())?;
    fsio::fsync_dir(dir)?;
    let key_id = key_id(&public);
    tracing::info!(key_id, public = %public_path.display(), "generated signing key pair");
    Ok(GeneratedKeys {
        secret_path,
        public_path,
        key_id,
    })
}

/// Loads a secret key; refuses a file that group or others can read.
pub fn load_signing_key(path: &Path) -> Result<SigningKey> {
    let meta = std::fs::metadata(path).map_err(Error::io("stat", path))?;
    let mode = meta.permissions().mode();
    if mode & 0o077 != 0 {
        return Err(Error::BadKey {
            path: path.to_path_buf(),
            why: format!("mode {:o} lets others read it; chmod 600", mode & 0o777),
        });
    }
    let pem = std::fs::read_to_string(path).map_err(Error::io("read", path))?;
    SigningKey::from_pkcs8_pem(&pem).map_err(|_| Error::BadKey {
        path: path.to_path_buf(),
        why: "not a PKCS#8 PEM ed25519 private key".into(),
    })
}

/// Loads a public key (SPKI PEM).
pub fn load_verifying_key(path: &Path) -> Result<VerifyingKey> {
    let pem = std::fs::read_to_string(path).map_err(Error::io("read", path))?;
    VerifyingKey::from_public_key_pem(&pem).map_err(|e| Error::BadKey {
        path: path.to_path_buf(),
        why: format!("not an SPKI PEM ed25519 public key: {e}"),
    })
}

fn message(manifest_digest: &[u8; 32]) -> Vec<u8> {
    let mut m = DOMAIN.to_vec();
    m.extend_from_slice(manifest_digest);
    m
}

/// Signs a manifest digest (sha256 of the manifest file's bytes).
pub fn sign_manifest(key: &SigningKey, manifest_digest: &[u8; 32]) -> Signature {
    key.sign(&message(manifest_digest))
}

/// Verifies a signature over a manifest digest (strict ed25519 verification).
pub fn verify(
    key: &VerifyingKey,
    manifest_digest: &[u8; 32],
    signature: &Signature,
) -> std::result::Result<(), ed25519_dalek::SignatureError> {
    key.verify_strict(&message(manifest_digest), signature)
}

fn digest_of(bytes: &[u8]) -> [u8; 32] {
    Sha256::digest(bytes).into()
}

/// Signs `manifest_bytes` and writes the signature file at `path` atomically.
pub(crate) fn write_signature_file(
    path: &Path,
    manifest_bytes: &[u8],
    key: &SigningKey,
) -> Result<SignatureFile> {
    let digest = digest_of(manifest_bytes);
    let sig = sign_manifest(key, &digest);
    let file = SignatureFile {
        algorithm: "ed25519".into(),
        key_id: key_id(&key.verifying_key()),
        manifest_sha256: hex::encode(digest),
        signature: hex::encode(sig.to_bytes()),
    };
    let json = serde_json::to_vec_pretty(&file).map_err(|e| Error::BadSignature {
        path: path.to_path_buf(),
        why: e.to_string(),
    })?;
    fsio::atomic_replace(path, &json)?;
    Ok(file)
}

/// Checks the signature file at `path` against `manifest_bytes` and `key`: refuses a missing
/// file (unsigned), another key, a digest that is not the manifest's (tampered manifest) and a
/// signature that does not verify.
pub fn check_signature_file(
    path: &Path,
    manifest_bytes: &[u8],
    key: &VerifyingKey,
) -> Result<SignatureFile> {
    let bad = |why: String| Error::BadSignature {
        path: path.to_path_buf(),
        why,
    };
    let bytes = match std::fs::read(path) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(Error::Unsigned {
                path: path.to_path_buf(),
            })
        }
        Err(e) => {
            return Err(Error::Io {
                op: "read",
                path: path.to_path_buf(),
                source: e,
            })
        }
    };
    let file: SignatureFile = serde_json::from_slice(&bytes).map_err(|e| bad(e.to_string()))?;
    if file.algorithm != "ed25519" {
        return Err(bad(format!(
            "algorithm {:?} is not ed25519",
            file.algorithm
        )));
    }
    let expected_id = key_id(key);
    if file.key_id != expected_id {
        return Err(bad(format!(
            "signed by key {}, the trusted key is {expected_id}",
            file.key_id
        )));
    }
    let digest = digest_of(manifest_bytes);
    if file.manifest_sha256 != hex::encode(digest) {
        return Err(bad(format!(
            "signed manifest sha256 {} but the manifest on disk is {} (manifest altered)",
            file.manifest_sha256,
            hex::encode(digest)
        )));
    }
    let raw =
        hex::decode(&file.signature).map_err(|e| bad(format!("signature is not hex: {e}")))?;
    let sig = Signature::from_slice(&raw).map_err(|e| bad(format!("malformed signature: {e}")))?;
    verify(key, &digest, &sig).map_err(|_| bad("ed25519 verification failed".into()))?;
    Ok(file)
}
