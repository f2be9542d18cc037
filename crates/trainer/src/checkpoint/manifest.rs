//! `checksums.json`: the size and CRC-32 of every file of a checkpoint, written last into the
//! staging folder, checked on every load. A record with flipped bits (bit rot, a bad copy, a disk
//! that returned garbage) is refused with an error naming the file, where Burn would otherwise
//! load whatever weights the bytes now spell.
//!
//! Checkpoints written before the manifest existed have none; their files are read unchecked.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::TrainError;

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

fn crc32(bytes: &[u8]) -> String {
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
    pub fn read(dir: &Path) -> Result<Option<Self>, TrainError> {
        let path = dir.join(MANIFEST_FILE);
        if !path.exists() {
            return Ok(None);
        }
        let bytes = std::fs::read(&path).map_err(|e| TrainError::checkpoint(&path, e))?;
        serde_json::from_slice(&bytes)
            .map(Some)
            .map_err(|e| TrainError::checkpoint(&path, format!("unreadable checksums: {e}")))
    }

    /// Checks `bytes`, read from `dir/name`, against the manifest. A file the manifest does not
    /// list is accepted (no manifest lists itself).
    pub fn check(&self, dir: &Path, name: &str, bytes: &[u8]) -> Result<(), TrainError> {
        let Some(want) = self.files.get(name) else { return Ok(()) };
        let got = FileSum { bytes: bytes.len() as u64, crc32: crc32(bytes) };
        if got != *want {
            return Err(TrainError::checkpoint(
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

/// Reads `dir/name` whole, checked against the checkpoint's manifest when it has one.
pub fn read_checked(dir: &Path, name: &str) -> Result<Vec<u8>, TrainError> {
    let path = dir.join(name);
    let bytes = std::fs::read(&path).map_err(|e| TrainError::checkpoint(&path, e))?;
    if let Some(m) = Manifest::read(dir)? {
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
        assert_eq!(read_checked(dir.path(), "model.bpk").unwrap(), b"weights");
        for bad in [&b"weightr"[..], b"weight"] {
            std::fs::write(dir.path().join("model.bpk"), bad).unwrap();
            let e = read_checked(dir.path(), "model.bpk").unwrap_err().to_string();
            assert!(e.contains("model.bpk") && e.contains("corrupt"), "{e}");
        }
        // Files the manifest does not list, and checkpoints without a manifest, read unchecked.
        std::fs::write(dir.path().join("other"), b"x").unwrap();
        assert!(read_checked(dir.path(), "other").is_ok());
        std::fs::remove_file(dir.path().join(MANIFEST_FILE)).unwrap();
        assert!(read_checked(dir.path(), "model.bpk").is_ok());
    }

    #[test]
    fn crc32_is_the_ieee_polynomial() {
        assert_eq!(crc32(b"123456789"), "cbf43926");
    }
}
