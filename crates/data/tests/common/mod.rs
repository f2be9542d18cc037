//! Helpers shared by the data crate's integration tests.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

/// `../shared/data` beside the project root (CI lays it there too); `GAA_SHARED_DATA` overrides.
pub fn shared() -> PathBuf {
    let dir = std::env::var_os("GAA_SHARED_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data"));
    assert!(dir.join("README.md").exists(), "sample data not found at {} (set GAA_SHARED_DATA)", dir.display());
    dir
}

pub fn cg_real(name: &str) -> PathBuf {
    shared().join("cleargrasp-sample/real-val/d435").join(name)
}

pub fn transcg(name: &str) -> PathBuf {
    shared().join("transcg-sample").join(name)
}

/// Asserts that an error message names `path` and returns the message.
pub fn names_file(e: data::DataError, path: &Path, what: &str) -> String {
    let msg = e.to_string();
    assert!(msg.contains(&path.display().to_string()), "{what}: the error does not name {}: {msg}", path.display());
    msg
}

/// Links (or copies) `from` to `to`, creating `to`'s folder.
pub fn link(from: &Path, to: &Path) {
    std::fs::create_dir_all(to.parent().unwrap()).unwrap();
    if std::os::unix::fs::symlink(from, to).is_err() {
        std::fs::copy(from, to).unwrap();
    }
}
