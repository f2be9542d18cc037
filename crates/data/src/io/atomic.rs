//! Atomic file writes: the bytes go to a temporary file in the target's folder, which is then
//! renamed over the target, so a reader never sees a half-written file.
//!
//! The files and folders get the modes a plain `File::create` / `create_dir` would give them
//! (`0o666` / `0o777` less the process's umask), not the owner-only `0o600` / `0o700` of a
//! temporary file; after each rename the folder itself is synced, so the new name survives a
//! power loss.

use std::io::{BufWriter, Write};
use std::path::Path;

use crate::error::DataError;
use crate::io::decode::file_error;

/// Writes `path` through `fill`, atomically; creates the parent folders.
pub fn write_atomic<F>(path: &Path, fill: F) -> Result<(), DataError>
where
    F: FnOnce(&mut BufWriter<&mut std::fs::File>) -> std::io::Result<()>,
{
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).map_err(|e| file_error(dir, format!("cannot create the folder: {e}")))?;
    let mut builder = tempfile::Builder::new();
    builder.prefix(".writing-");
    #[cfg(unix)]
    builder.permissions(std::os::unix::fs::PermissionsExt::from_mode(0o666));
    let mut tmp = builder.tempfile_in(dir).map_err(|e| file_error(dir, e))?;
    {
        let mut w = BufWriter::new(tmp.as_file_mut());
        fill(&mut w).map_err(|e| file_error(path, format!("cannot write: {e}")))?;
        w.flush().map_err(|e| file_error(path, e))?;
    }
    tmp.as_file_mut().sync_all().map_err(|e| file_error(path, e))?;
    tmp.persist(path).map_err(|e| file_error(path, e.error))?;
    sync_dir(dir)
}

/// Writes bytes atomically.
pub fn write_bytes_atomic(path: &Path, bytes: &[u8]) -> Result<(), DataError> {
    write_atomic(path, |w| w.write_all(bytes))
}

/// A new, uniquely named folder inside `parent` (which is created if needed) to fill and then
/// rename into place; it is removed on drop unless kept. Its mode honours the umask.
pub fn staging_dir(parent: &Path) -> Result<tempfile::TempDir, DataError> {
    std::fs::create_dir_all(parent).map_err(|e| file_error(parent, format!("cannot create the folder: {e}")))?;
    let mut builder = tempfile::Builder::new();
    builder.prefix(".writing-");
    #[cfg(unix)]
    builder.permissions(std::os::unix::fs::PermissionsExt::from_mode(0o777));
    builder.tempdir_in(parent).map_err(|e| file_error(parent, e))
}

/// Makes the entries of `dir` (a rename into it) durable. A no-op where folders cannot be
/// opened for syncing (Windows).
pub fn sync_dir(dir: &Path) -> Result<(), DataError> {
    #[cfg(unix)]
    std::fs::File::open(dir).and_then(|d| d.sync_all()).map_err(|e| file_error(dir, format!("cannot sync: {e}")))?;
    #[cfg(not(unix))]
    let _ = dir;
    Ok(())
}

#[cfg(all(test, unix))]
mod tests {
    use std::os::unix::fs::PermissionsExt;

    use super::*;

    fn mode(p: &Path) -> u32 {
        std::fs::metadata(p).unwrap().permissions().mode() & 0o777
    }

    /// Written files and staged folders get the modes `File::create` and `create_dir` give
    /// under the same umask (not a temporary file's owner-only mode). The test sets the umask
    /// to 022 itself: under a umask of 077 the owner-only modes would pass unnoticed.
    #[test]
    fn modes_follow_the_umask_like_plain_creation() {
        use nix::sys::stat::{Mode, umask};
        struct Restore(Mode);
        impl Drop for Restore {
            fn drop(&mut self) {
                umask(self.0);
            }
        }
        let _restore = Restore(umask(Mode::from_bits_truncate(0o022)));
        let dir = tempfile::tempdir().unwrap();
        let plain = dir.path().join("plain");
        std::fs::File::create(&plain).unwrap();
        let written = dir.path().join("written");
        write_bytes_atomic(&written, b"x").unwrap();
        assert_eq!(std::fs::read(&written).unwrap(), b"x");
        assert_eq!(mode(&written), mode(&plain), "file mode");
        let plain_dir = dir.path().join("plain_dir");
        std::fs::create_dir(&plain_dir).unwrap();
        let staged = staging_dir(dir.path()).unwrap();
        assert_eq!(mode(staged.path()), mode(&plain_dir), "folder mode");
        assert_eq!((mode(&written), mode(staged.path())), (0o644, 0o755), "the umask 022 modes");
        assert!(staged.path().file_name().unwrap().to_string_lossy().starts_with(".writing-"));
    }

    #[test]
    fn a_failed_fill_leaves_the_old_file_and_no_temporary() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("f");
        write_bytes_atomic(&p, b"old").unwrap();
        let e = write_atomic(&p, |w| {
            w.write_all(b"partial")?;
            Err(std::io::Error::other("disk full"))
        })
        .unwrap_err();
        assert!(e.to_string().contains("disk full"), "{e}");
        assert_eq!(std::fs::read(&p).unwrap(), b"old");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1, "the temporary file is gone");
    }
}
