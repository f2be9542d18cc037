//! `metrics.json`, written by `gaa-eval`: what was evaluated ([`Provenance`]: the model or
//! predictions, their checksum, the config's hash, the build, the device, the date) and each
//! split's results ([`SplitReport`]). `gaa-eval --compare` reads two of them back.

use std::path::{Path, PathBuf};
use std::time::SystemTime;

use data::io::atomic::write_bytes_atomic;
use data::io::decode::file_error;
use serde::{Deserialize, Serialize};

use super::split_report::SplitReport;
use crate::error::TrainError;
use crate::metrics::Protocol;
use infer::checkpoint::manifest::crc32;

pub const METRICS_FILE: &str = "metrics.json";

/// What an evaluation scored and how, so that two `metrics.json` can be told apart (and a table
/// in a paper traced to its weights) without the command line that made them.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Provenance {
    /// `checkpoint`, `exported model`, `predictions` or `raw depth`.
    pub evaluated: String,
    /// The checkpoint folder, exported `.safetensors` file or predictions folder, as given
    /// (absolute where it could be resolved); none for the raw depth.
    pub path: Option<String>,
    /// CRC-32 (IEEE, 8 hex digits, as the checkpoints' own `checksums.json`) of the weights that
    /// ran: a checkpoint's `model.bpk`, or the exported file.
    pub weights_crc32: Option<String>,
    /// The `--config` file, or none where the checkpoint's own config was used.
    pub config: Option<String>,
    /// CRC-32 of the resolved config as TOML (the same hash as `run.json`'s `config_crc32` for
    /// a checkpoint evaluated with its own config).
    pub config_crc32: String,
    pub protocol: Protocol,
    /// The device the model ran on, in words (none for saved predictions and the raw depth).
    pub device: Option<String>,
    pub version: String,
    /// The git commit of the build, where it was built in a git checkout.
    pub git_commit: Option<String>,
    pub command: Vec<String>,
    /// When the evaluation started (UTC, RFC 3339).
    pub date: String,
}

impl Provenance {
    /// The record of this process evaluating `evaluated` (see the fields); the build, command
    /// line and date are filled in here. `weights` is the file whose checksum is recorded.
    pub fn new(
        evaluated: &str,
        path: Option<&Path>,
        weights: Option<&Path>,
        config: Option<&Path>,
        config_toml: &str,
        protocol: Protocol,
        device: Option<String>,
    ) -> Result<Self, TrainError> {
        let shown = |p: &Path| std::fs::canonicalize(p).unwrap_or_else(|_| p.to_path_buf()).display().to_string();
        let weights_crc32 = match weights {
            Some(w) => Some(crc32(&std::fs::read(w).map_err(|e| file_error(w, e))?)),
            None => None,
        };
        Ok(Self {
            evaluated: evaluated.into(),
            path: path.map(shown),
            weights_crc32,
            config: config.map(shown),
            config_crc32: crc32(config_toml.as_bytes()),
            protocol,
            device,
            version: env!("CARGO_PKG_VERSION").into(),
            git_commit: option_env!("GAA_GIT_COMMIT").map(str::to_string),
            command: std::env::args().collect(),
            date: humantime::format_rfc3339_seconds(SystemTime::now()).to_string(),
        })
    }
}

/// The whole of `metrics.json`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct MetricsFile {
    pub evaluated: Provenance,
    pub splits: Vec<SplitReport>,
}

impl MetricsFile {
    /// Writes `out/metrics.json` atomically.
    pub fn write(&self, out: &Path) -> Result<(), TrainError> {
        let json = serde_json::to_vec_pretty(self).expect("plain values");
        Ok(write_bytes_atomic(&out.join(METRICS_FILE), &json)?)
    }

    /// Reads an evaluation: its folder (holding `metrics.json`) or the file itself. A file of
    /// another shape (an older release's bare list of splits, or not ours) is an error naming it.
    pub fn read(path: &Path) -> Result<Self, TrainError> {
        let file: PathBuf = if path.is_dir() { path.join(METRICS_FILE) } else { path.to_path_buf() };
        let bytes = std::fs::read(&file).map_err(|e| file_error(&file, e))?;
        serde_json::from_slice(&bytes).map_err(|e| {
            let hint = if bytes.first() == Some(&b'[') {
                " (a bare list of splits, as gaa-eval wrote before metrics.json recorded what was evaluated: evaluate again)"
            } else {
                ""
            };
            file_error(&file, format!("not a gaa-eval metrics.json: {e}{hint}")).into()
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::metrics::{ImageResult, Metrics};

    #[test]
    fn a_metrics_file_reads_back_and_a_foreign_one_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let weights = dir.path().join("model.bpk");
        std::fs::write(&weights, b"123456789").unwrap();
        let evaluated =
            Provenance::new("checkpoint", Some(dir.path()), Some(&weights), None, "x = 1\n", Protocol::Transcg, None)
                .unwrap();
        assert_eq!(evaluated.weights_crc32.as_deref(), Some("cbf43926"), "CRC-32 of the weights");
        assert_eq!(evaluated.config_crc32, crc32(b"x = 1\n"));
        assert!(evaluated.date.ends_with('Z') && evaluated.config.is_none());
        let split = SplitReport {
            split: "s".into(),
            protocol: Protocol::Transcg,
            masked: Metrics::default(),
            masked_images: 1,
            all: Metrics::default(),
            all_images: 1,
            images: vec![ImageResult { id: "s/0".into(), masked: None, all: Some(Metrics::default()) }],
            panels: vec![],
        };
        let file = MetricsFile { evaluated, splits: vec![split] };
        file.write(dir.path()).unwrap();
        let back = MetricsFile::read(dir.path()).unwrap();
        assert_eq!(back.evaluated, file.evaluated);
        assert_eq!(back.splits[0].images, file.splits[0].images);

        std::fs::write(dir.path().join(METRICS_FILE), "[]").unwrap();
        let e = MetricsFile::read(dir.path()).unwrap_err().to_string();
        assert!(e.contains("metrics.json") && e.contains("evaluate again"), "{e}");
        let e = MetricsFile::read(&dir.path().join("none")).unwrap_err().to_string();
        assert!(e.contains("none"), "{e}");
    }
}
