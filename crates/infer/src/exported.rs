//! A model written by `gaa-export`: `model.safetensors` with PyTorch-style names and the run's
//! config beside it as `model.toml` (the format: docs/weights.md; the writer:
//! `trainer::checkpoint::export`).

use std::path::{Path, PathBuf};

use burn::store::SafetensorsStore;
use burn::tensor::Device;
use model::GaaTso;
use model::weight_check::load_pytorch_named;

use crate::config::RunConfig;
use crate::error::InferError;

/// The config file beside an exported `.safetensors` (`model.safetensors` → `model.toml`).
pub fn config_beside(weights: &Path) -> PathBuf {
    weights.with_extension("toml")
}

/// Whether `path` names an exported weight file rather than a checkpoint or run folder.
pub fn is_exported(path: &Path) -> bool {
    path.is_file() && path.extension().is_some_and(|e| e.eq_ignore_ascii_case("safetensors"))
}

/// The config and model of an exported file, on `device`. Every tensor of the model must come
/// from the file and every tensor of the file must fit.
pub fn load_exported(weights: &Path, device: &Device) -> Result<(RunConfig, GaaTso), InferError> {
    let config = config_beside(weights);
    if !config.is_file() {
        return Err(InferError::checkpoint(
            weights,
            format!("its config {} is missing (gaa-export writes both)", config.display()),
        ));
    }
    let cfg = RunConfig::load(&config)?;
    let bytes = std::fs::read(weights).map_err(|e| InferError::checkpoint(weights, e))?;
    let mut model = cfg.model.init(device);
    let store = SafetensorsStore::from_bytes(Some(bytes)).skip_enum_variants(true);
    load_pytorch_named(&mut model, store).map_err(|m| InferError::checkpoint(weights, m))?;
    Ok((cfg, model))
}
