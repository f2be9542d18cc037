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
    #[serde(default)]
    pub model: model::GaaTsoConfig,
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
        self.model.validate()?;
        self.model
            .image
            .check_input_size(self.data.preprocess.height, self.data.preprocess.width)
            .map_err(|e| format!("data.preprocess: {e}"))?;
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
        let cfg: RunConfig = toml::from_str("[data]\npreprocess = { width = 100, height = 48 }\n").unwrap();
        assert!(cfg.validate().unwrap_err().contains("multiples of 16"));
        let e = toml::from_str::<RunConfig>("[data]\n[model]\nfusion_scales = [\"1/3\"]\n").unwrap_err().to_string();
        assert!(e.contains("1/3"), "{e}");
    }

    #[test]
    fn every_shipped_config_loads() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/ablations");
        let mut n = 0;
        for entry in std::fs::read_dir(&dir).unwrap() {
            let p = entry.unwrap().path();
            RunConfig::load(&p).unwrap_or_else(|e| panic!("{e}"));
            n += 1;
        }
        assert_eq!(n, 9, "five Table 5 rows and four Table 6 rows");
    }
}
