//! What every dataset reader is: a list of samples made once when the dataset is opened, and a
//! lazy per-sample decoder. Readers return samples at their native resolution; the
//! [`crate::burn_dataset::DepthDataset`] preprocesses them.

use std::path::{Path, PathBuf};

use crate::error::DataError;
use crate::io::decode::{Raster, file_error};
use crate::sample::Sample;

/// A listed dataset split. `load` may run on any loader thread.
pub trait SampleSource: Send + Sync {
    /// A short human name, e.g. `cleargrasp-real/known`.
    fn name(&self) -> String;
    /// Number of listed samples.
    fn len(&self) -> usize;
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// The id of sample `index` (stable, unique within the source; used to name predictions).
    fn id(&self, index: usize) -> String;
    /// Decodes sample `index` at native resolution, validated ([`Sample::validated`]).
    fn load(&self, index: usize) -> Result<Sample, DataError>;
}

/// A fingerprint of what `source` lists: its sample count and a 64-bit hash of its ids in
/// order (the project's [`mix`](crate::seed::mix), stable across platforms and releases), e.g.
/// `"104 samples, ids 5f0e2c1a9b3d4e77"`. Two listings with the same fingerprint give the same
/// epoch order and learning-rate schedule; a resumed run compares them (the files' contents
/// are not read).
pub fn fingerprint(source: &dyn SampleSource) -> String {
    let mut h = crate::seed::mix(&[source.len() as u64]);
    for i in 0..source.len() {
        let id = source.id(i);
        let mut words = vec![h, id.len() as u64];
        words.extend(id.as_bytes().chunks(8).map(|c| {
            let mut w = [0u8; 8];
            w[..c.len()].copy_from_slice(c);
            u64::from_le_bytes(w)
        }));
        h = crate::seed::mix(&words);
    }
    format!("{} samples, ids {h:016x}", source.len())
}

/// The entries of `dir`, sorted by name, failing with the directory's name.
pub(crate) fn sorted_entries(dir: &Path) -> Result<Vec<PathBuf>, DataError> {
    let read = std::fs::read_dir(dir).map_err(|e| file_error(dir, format!("cannot list the folder: {e}")))?;
    let mut out = Vec::new();
    for entry in read {
        out.push(entry.map_err(|e| file_error(dir, e))?.path());
    }
    out.sort();
    Ok(out)
}

/// Sorted subfolders of `dir`.
pub(crate) fn sorted_subdirs(dir: &Path) -> Result<Vec<PathBuf>, DataError> {
    Ok(sorted_entries(dir)?.into_iter().filter(|p| p.is_dir()).collect())
}

/// The stems of the files in `dir` whose names end with `suffix`, sorted.
pub(crate) fn stems_with_suffix(dir: &Path, suffix: &str) -> Result<Vec<String>, DataError> {
    Ok(sorted_entries(dir)?
        .into_iter()
        .filter_map(|p| p.file_name()?.to_str()?.strip_suffix(suffix).map(str::to_string))
        .collect())
}

/// Fails with a message naming `path` when it does not exist.
pub(crate) fn require(path: &Path, what: &str) -> Result<(), DataError> {
    if path.exists() { Ok(()) } else { Err(file_error(path, format!("missing {what}"))) }
}

/// Checks that a decoded raster matches the sample's size, naming the file otherwise.
fn check_size(path: &Path, got: (usize, usize), want: (usize, usize)) -> Result<(), DataError> {
    if got == want {
        Ok(())
    } else {
        Err(file_error(path, format!("is {}×{}, expected {}×{} like the RGB image", got.0, got.1, want.0, want.1)))
    }
}

/// Reads a file a sample needs with `read` (a missing file is an error saying what it is) and
/// checks that it has the sample's size.
pub(crate) fn read_sized<T>(
    path: &Path,
    what: &str,
    size: (usize, usize),
    read: impl FnOnce(&Path) -> Result<Raster<T>, DataError>,
) -> Result<Vec<T>, DataError> {
    require(path, what)?;
    let r = read(path)?;
    check_size(path, r.size(), size)?;
    Ok(r.data)
}

/// The raw input of datasets without sensor depth: GT × (1 − mask).
pub(crate) fn mask_out(gt: &[f32], mask: &[bool]) -> Vec<f32> {
    gt.iter().zip(mask).map(|(&z, &m)| if m { 0.0 } else { z }).collect()
}

/// Reads a JSON file into `T`; a missing key or wrong type names the file and the key.
pub(crate) fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, DataError> {
    let text = std::fs::read_to_string(path).map_err(|e| file_error(path, e))?;
    serde_json::from_str(&text).map_err(|e| file_error(path, format!("invalid JSON: {e}")))
}

/// An error for a dataset folder that lists no samples.
pub(crate) fn no_samples(root: &Path, what: &str) -> DataError {
    file_error(root, format!("no samples found ({what})"))
}
