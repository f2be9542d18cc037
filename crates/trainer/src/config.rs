//! The run configuration (TOML). Every section rejects unknown keys, naming them; values are
//! checked when the config is loaded.

use std::path::Path;

use data::{AugmentConfig, OnUnreadable, PreprocessConfig, SourceConfig};
use serde::{Deserialize, Serialize};

/// `[data]`: what is read and how.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataConfig {
    #[serde(default)]
    pub preprocess: PreprocessConfig,
    #[serde(default)]
    pub augment: AugmentConfig,
    #[serde(default)]
    pub on_unreadable: OnUnreadable,
    /// Loader worker threads.
    #[serde(default = "default_workers")]
    pub num_workers: usize,
    /// Training datasets, merged in order.
    #[serde(default)]
    pub train: Vec<SourceConfig>,
    /// Test datasets, each evaluated and reported separately.
    #[serde(default)]
    pub test: Vec<SourceConfig>,
}

fn default_workers() -> usize {
    2
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    pub data: DataConfig,
}

impl RunConfig {
    /// Reads and checks a TOML config; errors name the file and the key.
    pub fn load(path: &Path) -> Result<Self, String> {
        let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
        let cfg: Self = toml::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))?;
        cfg.validate().map_err(|e| format!("{}: {e}", path.display()))?;
        Ok(cfg)
    }

    pub fn validate(&self) -> Result<(), String> {
        self.data.preprocess.validate().map_err(|e| e.to_string())?;
        self.data.augment.validate().map_err(|e| e.to_string())?;
        if self.data.num_workers > 64 {
            return Err("config field `data.num_workers`: at most 64".into());
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unknown_keys_are_named() {
        let e = toml::from_str::<RunConfig>("[data]\nnum_workerz = 1\n").unwrap_err().to_string();
        assert!(e.contains("num_workerz"), "{e}");
        let e = toml::from_str::<RunConfig>("[data.preprocess]\nwidth = 320\nheigth = 240\n").unwrap_err().to_string();
        assert!(e.contains("heigth"), "{e}");
        let cfg: RunConfig = toml::from_str("[data]\n[data.preprocess]\ndepth_min = 2.0\n").unwrap();
        assert!(cfg.validate().unwrap_err().contains("depth_max"));
    }
}
