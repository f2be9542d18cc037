//! Reading a training checkpoint: which folder a path names, its files checked against their
//! checksums, the model's weights and the config it was trained with. Training writes them
//! (`trainer::checkpoint`, which documents the layout):
//!
//! ```text
//! RUN/checkpoints/epoch-0003/{model.bpk, optim.bpk, scheduler.bpk, state.toml, config.toml,
//!                             checksums.json}
//! RUN/checkpoints/last.json          {"dir": "epoch-0003"}
//! RUN/checkpoints/best.json          {"dir": "epoch-0002"}
//! ```

pub mod manifest;

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::store::ModuleRecord;
use burn::tensor::Bytes;
use model::GaaTso;
use serde::{Deserialize, Serialize};

use crate::config::RunConfig;
use crate::error::InferError;
pub use manifest::{MANIFEST_FILE, Manifest, read_checked, set_trust_unverified};

/// The weights (burnpack).
pub const MODEL_FILE: &str = "model.bpk";
/// The run's resolved config, copied into each checkpoint so that one is self-contained.
pub const CONFIG_FILE: &str = "config.toml";
/// The loop state, the last file a complete checkpoint holds.
pub const STATE_FILE: &str = "state.toml";

fn io(path: &Path, e: impl std::fmt::Display) -> InferError {
    InferError::checkpoint(path, e)
}

/// `last.json` and `best.json`: the checkpoint folder each names, relative to `checkpoints/`.
#[derive(Serialize, Deserialize)]
pub struct Pointer {
    pub dir: String,
}

/// The checkpoint `RUN/checkpoints/<which>.json` names (`which` = `last` or `best`), if the
/// pointer exists; an error if it names a folder that is missing or incomplete.
pub fn pointed(checkpoints: &Path, which: &str) -> Result<Option<PathBuf>, InferError> {
    let path = checkpoints.join(format!("{which}.json"));
    if !path.exists() {
        return Ok(None);
    }
    let bytes = std::fs::read(&path).map_err(|e| io(&path, e))?;
    let p: Pointer = serde_json::from_slice(&bytes).map_err(|e| io(&path, format!("unreadable pointer: {e}")))?;
    let dir = checkpoints.join(&p.dir);
    if !dir.join(STATE_FILE).exists() {
        return Err(io(&path, format!("names `{}`, which is missing or incomplete", p.dir)));
    }
    Ok(Some(dir))
}

/// A checkpoint folder from what a user names: the folder itself (it holds `model.bpk`) or a
/// run folder, whose best checkpoint is taken (its last one when it has no best yet).
pub fn resolve(path: &Path) -> Result<PathBuf, InferError> {
    if path.join(MODEL_FILE).is_file() {
        return Ok(path.to_path_buf());
    }
    let root = path.join("checkpoints");
    if let Some(dir) = pointed(&root, "best")? {
        tracing::debug!("{}: its best checkpoint, {}", path.display(), dir.display());
        return Ok(dir);
    }
    if let Some(dir) = pointed(&root, "last")? {
        tracing::debug!("{}: no best checkpoint yet, its last, {}", path.display(), dir.display());
        return Ok(dir);
    }
    Err(io(path, "neither a checkpoint folder (with model.bpk) nor a run folder with checkpoints/"))
}

/// Loads the weights into `model` (built from the checkpoint's config).
pub fn load_model(dir: &Path, model: GaaTso) -> Result<GaaTso, InferError> {
    let path = dir.join(MODEL_FILE);
    let bytes = read_bytes(dir, MODEL_FILE)?;
    decode(&path, || {
        let record = ModuleRecord::from_bytes(bytes).map_err(|e| io(&path, e))?;
        let model =
            model.try_load_record(record).map_err(|e| io(&path, format!("does not fit the configured model: {e}")))?;
        tracing::debug!("loaded {} ({} parameters)", path.display(), model.num_params());
        Ok(model)
    })
}

/// The config a checkpoint was trained with.
pub fn load_config(dir: &Path) -> Result<RunConfig, InferError> {
    read_checked(dir, CONFIG_FILE)?;
    Ok(RunConfig::load(&dir.join(CONFIG_FILE))?)
}

/// A record file read whole into memory and checked against the manifest. Burn's file loaders
/// may keep a record backed by its file and reopen it by path on first use; a loaded model must
/// not depend on a checkpoint that a running trainer can prune a moment later.
pub fn read_bytes(dir: &Path, name: &str) -> Result<Bytes, InferError> {
    Ok(Bytes::from_bytes_vec(read_checked(dir, name)?))
}

/// Runs one of Burn's record decoders. Some of them panic on malformed input (an optimiser
/// record whose tensors lost their parameter ids, say): that is an error naming the file.
pub fn decode<T, E: From<InferError>>(path: &Path, f: impl FnOnce() -> Result<T, E>) -> Result<T, E> {
    catch_unwind(AssertUnwindSafe(f)).unwrap_or_else(|panic| {
        let what = panic
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| panic.downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "the decoder panicked".into());
        Err(io(path, format!("malformed record: {what}")).into())
    })
}
