//! Atomic file writes: the bytes go to a temporary file in the target's folder, which is then
//! renamed over the target, so a reader never sees a half-written file.

use std::io::{BufWriter, Write};
use std::path::Path;

use crate::decode::file_error;
use crate::error::DataError;

/// Writes `path` through `fill`, atomically; creates the parent folders.
pub fn write_atomic<F>(path: &Path, fill: F) -> Result<(), DataError>
where
    F: FnOnce(&mut BufWriter<&mut std::fs::File>) -> std::io::Result<()>,
{
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).map_err(|e| file_error(dir, format!("cannot create the folder: {e}")))?;
    let mut tmp = tempfile::NamedTempFile::new_in(dir).map_err(|e| file_error(dir, e))?;
    {
        let mut w = BufWriter::new(tmp.as_file_mut());
        fill(&mut w).map_err(|e| file_error(path, format!("cannot write: {e}")))?;
        w.flush().map_err(|e| file_error(path, e))?;
    }
    tmp.as_file_mut().sync_all().map_err(|e| file_error(path, e))?;
    tmp.persist(path).map_err(|e| file_error(path, e.error))?;
    Ok(())
}

/// Writes bytes atomically.
pub fn write_bytes_atomic(path: &Path, bytes: &[u8]) -> Result<(), DataError> {
    write_atomic(path, |w| w.write_all(bytes))
}
