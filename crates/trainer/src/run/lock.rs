//! One trainer per run folder. Two `gaa-train` processes writing one folder would both pass the
//! "already holds a run" check and then prune each other's checkpoints; the first to start takes
//! an exclusive lock on `RUN/.gaa-train.lock` and the second stops with an error naming the
//! first's process id.
//!
//! The lock is the operating system's (`flock` on Unix, `LockFileEx` on Windows), held for as
//! long as the trainer runs: it goes with the process however it ends, `kill -9` included, so
//! there are no stale locks to clean up. The file itself stays behind, holding the last holder's
//! process id. (Network file systems may not honour such locks.)

use std::fs::{File, OpenOptions, TryLockError};
use std::io::Write;
use std::path::{Path, PathBuf};

use crate::error::TrainError;

/// The lock file's name inside the run folder.
pub const LOCK_FILE: &str = ".gaa-train.lock";

/// The held lock of a run folder; released on drop.
#[derive(Debug)]
pub struct RunLock {
    _file: File,
    pub path: PathBuf,
}

impl RunLock {
    /// Creates `run` if needed and locks it, or says who holds it.
    pub fn acquire(run: &Path) -> Result<Self, TrainError> {
        let io = |e: std::io::Error| TrainError::checkpoint(run, format!("cannot lock the run folder: {e}"));
        std::fs::create_dir_all(run).map_err(io)?;
        let path = run.join(LOCK_FILE);
        let mut file =
            OpenOptions::new().read(true).write(true).create(true).truncate(false).open(&path).map_err(io)?;
        match file.try_lock() {
            Ok(()) => {}
            Err(TryLockError::WouldBlock) => {
                let holder = std::fs::read_to_string(&path).unwrap_or_default();
                let holder = if holder.trim().is_empty() { "another process".to_string() } else { holder };
                return Err(TrainError::RunInUse { run: run.to_path_buf(), holder: holder.trim().to_string() });
            }
            Err(TryLockError::Error(e)) => return Err(io(e)),
        }
        file.set_len(0).map_err(io)?;
        write!(file, "pid {}", std::process::id()).map_err(io)?;
        Ok(Self { _file: file, path })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_locked_run_folder_is_refused_until_released() {
        let dir = tempfile::tempdir().unwrap();
        let run = dir.path().join("run");
        let held = RunLock::acquire(&run).unwrap();
        let e = RunLock::acquire(&run).unwrap_err().to_string();
        assert!(e.contains("in use by another gaa-train") && e.contains(&format!("pid {}", std::process::id())), "{e}");
        drop(held);
        RunLock::acquire(&run).expect("released on drop");
    }
}
