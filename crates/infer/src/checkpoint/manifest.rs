//! `checksums.json`: the size and CRC-32 of every file of a checkpoint, written last into the
//! staging folder, checked on every load. A record with flipped bits (bit rot, a bad copy, a disk
//! that returned garbage) is refused with an error naming the file, where Burn would otherwise
//! load whatever weights the bytes now spell.
//!
//! A checkpoint without a manifest (one written before the manifest existed, or one whose
//! `checksums.json` was deleted) is refused: deleting one file must not turn every check off.
//! `--trust-unverified` ([`set_trust_unverified`]) reads such a checkpoint unchecked.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};

use serde::{Deserialize, Serialize};

use crate::error::InferError;

pub const MANIFEST_FILE: &str = "checksums.json";

#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileSum {
    bytes: u64,
    /// CRC-32 (IEEE), as 8 hex digits.
    crc32: String,
}

/// The checksums of a checkpoint's files, by file name.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    files: BTreeMap<String, FileSum>,
}

/// CRC-32 (IEEE) of `bytes` as 8 hex digits: the checksum of `checksums.json`, `run.json`'s
/// config hash and `metrics.json`'s weights and config hashes.
pub fn crc32(bytes: &[u8]) -> String {
    let mut h = crc32fast::Hasher::new();
    h.update(bytes);
    format!("{:08x}", h.finalize())
}

impl Manifest {
    /// Records `name` holding `bytes`.
    pub fn add(&mut self, name: &str, bytes: &[u8]) {
        self.files.insert(name.to_string(), FileSum { bytes: bytes.len() as u64, crc32: crc32(bytes) });
    }

    pub fn to_json(&self) -> Vec<u8> {
        serde_json::to_vec_pretty(self).expect("plain data")
    }

    /// The manifest of checkpoint `dir`, or `None` for a checkpoint without one.
    pub fn read(dir: &Path) -> Result<Option<Self>, InferError> {
        let path = dir.join(MANIFEST_FILE);
        if !path.exists() {
            return Ok(None);
        }
        let bytes = std::fs::read(&path).map_err(|e| InferError::checkpoint(&path, e))?;
        serde_json::from_slice(&bytes)
            .map(Some)
            .map_err(|e| InferError::checkpoint(&path, format!("unreadable checksums: {e}")))
    }

    /// Checks `bytes`, read from `dir/name`, against the manifest. A file the manifest does not
    /// list is accepted (no manifest lists itself).
    pub fn check(&self, dir: &Path, name: &str, bytes: &[u8]) -> Result<(), InferError> {
        let Some(want) = self.files.get(name) else { return Ok(()) };
        let got = FileSum { bytes: bytes.len() as u64, crc32: crc32(bytes) };
        if got != *want {
            return Err(InferError::checkpoint(
                dir.join(name),
                format!(
                    "corrupt: {} bytes with CRC-32 {}, where {MANIFEST_FILE} records {} bytes with CRC-32 {} \
                     (a damaged copy or disk; use another checkpoint)",
                    got.bytes, got.crc32, want.bytes, want.crc32
                ),
            ));
        }
        Ok(())
    }
}

static TRUST_UNVERIFIED: AtomicBool = AtomicBool::new(false);

/// Whether checkpoints without a manifest are read, unchecked, for the rest of the process:
/// what the binaries' `--trust-unverified` sets. Off by default.
pub fn set_trust_unverified(trust: bool) {
    TRUST_UNVERIFIED.store(trust, Ordering::Relaxed);
}

/// Reads `dir/name` whole, checked against the checkpoint's manifest; a checkpoint without one
/// is refused unless [`set_trust_unverified`] allowed it.
pub fn read_checked(dir: &Path, name: &str) -> Result<Vec<u8>, InferError> {
    read_verified(dir, name, TRUST_UNVERIFIED.load(Ordering::Relaxed))
}

/// [`read_checked`] with the trust decision given.
fn read_verified(dir: &Path, name: &str, trust_unverified: bool) -> Result<Vec<u8>, InferError> {
    let path = dir.join(name);
    let manifest = Manifest::read(dir)?;
    if manifest.is_none() && !trust_unverified {
        return Err(InferError::checkpoint(
            &path,
            format!(
                "cannot be verified: the checkpoint has no {MANIFEST_FILE} (deleted, or written by a release \
                 before checksums); pass --trust-unverified to load it unchecked"
            ),
        ));
    }
    let bytes = std::fs::read(&path).map_err(|e| InferError::checkpoint(&path, e))?;
    if let Some(m) = manifest {
        m.check(dir, name, &bytes)?;
    }
    Ok(bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_flipped_bit_or_a_truncation_is_refused_naming_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let mut m = Manifest::default();
        m.add("model.bpk", b"weights");
        std::fs::write(dir.path().join(MANIFEST_FILE), m.to_json()).unwrap();
        std::fs::write(dir.path().join("model.bpk"), b"weights").unwrap();
        assert_eq!(read_verified(dir.path(), "model.bpk", false).unwrap(), b"weights");
        for bad in [&b"weightr"[..], b"weight"] {
            std::fs::write(dir.path().join("model.bpk"), bad).unwrap();
            for trust in [false, true] {
                let e = read_verified(dir.path(), "model.bpk", trust).unwrap_err().to_string();
                assert!(e.contains("model.bpk") && e.contains("corrupt"), "{e}");
            }
        }
        // Files the manifest does not list read unchecked.
        std::fs::write(dir.path().join("other"), b"x").unwrap();
        assert!(read_verified(dir.path(), "other", false).is_ok());
    }

    /// Deleting `checksums.json` does not turn the checks off: the checkpoint is refused, with
    /// the flag that loads it anyway named, unless the user trusts it.
    #[test]
    fn a_checkpoint_without_its_manifest_is_refused_unless_trusted() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("model.bpk"), b"weightr").unwrap();
        let e = read_verified(dir.path(), "model.bpk", false).unwrap_err().to_string();
        assert!(e.contains("model.bpk") && e.contains(MANIFEST_FILE) && e.contains("--trust-unverified"), "{e}");
        assert_eq!(read_verified(dir.path(), "model.bpk", true).unwrap(), b"weightr");
    }

    #[test]
    fn crc32_is_the_ieee_polynomial() {
        assert_eq!(crc32(b"123456789"), "cbf43926");
    }
}
