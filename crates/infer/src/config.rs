//! The run configuration (TOML). Every section rejects unknown keys, naming them; values are
//! checked when the config is loaded.

use std::path::{Path, PathBuf};

use data::{AugmentConfig, DataError, OnUnreadable, PreprocessConfig, SourceConfig};
pub use model::ConfigError;
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// Why a run config cannot be used: the file (when there is one) and what is wrong in it.
#[derive(Debug, Error)]
pub enum ConfigFileError {
    /// The file could not be read.
    #[error("{}: {message}", path.display())]
    Unreadable { path: PathBuf, message: String },
    /// Not TOML, an unknown key, a value of the wrong type, or a `--set` that does not apply;
    /// the message names the key.
    #[error("{}{message}", located(path))]
    Syntax { path: Option<PathBuf>, message: String },
    /// A value out of range, or values that do not go together.
    #[error("{}{error}", located(path))]
    Invalid { path: Option<PathBuf>, error: ConfigError },
}

fn located(path: &Option<PathBuf>) -> String {
    path.as_ref().map_or(String::new(), |p| format!("{}: ", p.display()))
}

impl ConfigFileError {
    /// The same error, about the file `path`.
    fn at(self, file: &Path) -> Self {
        let path = Some(file.to_path_buf());
        match self {
            Self::Syntax { message, .. } => Self::Syntax { path, message },
            Self::Invalid { error, .. } => Self::Invalid { path, error },
            e @ Self::Unreadable { .. } => e,
        }
    }

    /// The field an `Invalid` error is about.
    pub fn field(&self) -> Option<&str> {
        match self {
            Self::Invalid { error, .. } => Some(&error.field),
            _ => None,
        }
    }
}

impl From<ConfigError> for ConfigFileError {
    fn from(error: ConfigError) -> Self {
        Self::Invalid { path: None, error }
    }
}

/// A data section's check as a [`ConfigError`] under `data.` (the data crate names its fields
/// relative to `[data]`).
fn data_field(e: DataError) -> ConfigError {
    match e {
        DataError::Config { field, message } => ConfigError::new(field, message).under("data"),
        other => ConfigError::new("data", other.to_string()),
    }
}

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
    /// Validation datasets scored after every epoch (the best checkpoint is chosen on the first
    /// one's object RMSE). Empty = validate on `test`, as the reference code does.
    #[serde(default)]
    pub val: Vec<SourceConfig>,
}

impl DataConfig {
    /// The splits validated after each epoch.
    pub fn validation(&self) -> &[SourceConfig] {
        if self.val.is_empty() { &self.test } else { &self.val }
    }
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
    #[serde(default)]
    pub train: TrainConfig,
}

/// `[train]`: the optimisation recipe. The defaults are the paper's (docs/usage.md, "Training").
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    pub epochs: usize,
    pub batch_size: usize,
    /// Adam's initial learning rate.
    pub lr: f64,
    /// Epochs (counted from 0) at whose start the learning rate is multiplied by `lr_gamma`.
    pub lr_milestones: Vec<usize>,
    pub lr_gamma: f64,
    pub adam_beta1: f32,
    pub adam_beta2: f32,
    /// PyTorch's default (burn's is 1e-5).
    pub adam_epsilon: f32,
    /// λ of `L = L_I + λ·L_P`.
    pub lambda: f32,
    /// Points sampled from each raw depth map for the point branch.
    pub num_points: usize,
    /// Seeds the epoch order, the augmentation, the point sampling and PMP-Net's noise.
    pub seed: u64,
    /// Validate (and keep the best checkpoint) every this many epochs; the last epoch always.
    pub val_every: usize,
    /// At most this many images per validation split (0 = all).
    pub val_max_images: usize,
    /// Picture panels of the first this many images of each validation split, written every
    /// validated epoch under `RUN/val_panels/epoch-NNNN/` (the same images each time, so the
    /// model's progress shows; 0 = none).
    pub val_panels: usize,
    /// Batches kept ready ahead of the training step.
    pub prefetch_batches: usize,
    /// Protocol of the validation metrics.
    pub protocol: crate::metrics::Protocol,
    /// Burn's balanced gradient checkpointing: element-wise results are recomputed in the
    /// backward pass instead of kept. The same gradients; at 320×240, batch 1, the step peaks at
    /// about 1.9 GiB of heap instead of 3.6 GiB, in about the same time (docs/performance.md, "Memory").
    pub gradient_checkpointing: bool,
    /// Also save a checkpoint every this many steps within an epoch (0 = only at epoch ends), so
    /// a hard kill (`kill -9`, the OOM killer, a power loss) loses at most that much work. A
    /// step checkpoint is written like an epoch's, atomically, and `--resume` continues from it
    /// bit for bit. The default, 1,000 steps, is roughly ten minutes of the paper's training
    /// (batch 16 at 320×240 on one GPU); a checkpoint costs about a second. May be changed on
    /// `--resume`.
    pub checkpoint_every_steps: u64,
    /// GCMF's ReZero scales `α` (`model.fusion_start = "rezero"`) learn at this multiple of the
    /// scheduled rate; every other parameter at the rate itself (our knob, not the paper's:
    /// docs/results/ablation_v2.md, "Next: can the fused path open?"). Adam's step does not
    /// depend on the gradient's scale, so a factor on α's rate is how α moves faster. Left out
    /// of the saved config at its default, 1, so the config hashes of runs made before it
    /// existed still hold.
    #[serde(skip_serializing_if = "is_one")]
    pub rezero_lr_factor: f64,
    pub loss: LossConfig,
}

fn is_one(v: &f64) -> bool {
    *v == 1.0
}

/// `[train.loss]`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LossConfig {
    pub image: model::loss::ImageLossConfig,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            epochs: 40,
            batch_size: 16,
            lr: 1e-3,
            lr_milestones: vec![5, 15, 25, 35],
            lr_gamma: 0.2,
            adam_beta1: 0.9,
            adam_beta2: 0.999,
            adam_epsilon: 1e-8,
            lambda: 0.01,
            num_points: 2048,
            seed: 0,
            val_every: 1,
            val_max_images: 0,
            val_panels: 4,
            prefetch_batches: 2,
            protocol: crate::metrics::Protocol::Transcg,
            gradient_checkpointing: true,
            checkpoint_every_steps: 1000,
            rezero_lr_factor: 1.0,
            loss: LossConfig::default(),
        }
    }
}

impl TrainConfig {
    /// The autodiff device a training step runs on: `device` with autodiff, and with Burn's
    /// balanced gradient checkpointing when `gradient_checkpointing` is set.
    pub fn autodiff(&self, device: &burn::tensor::Device) -> burn::tensor::Device {
        match self.gradient_checkpointing {
            true => device.clone().autodiff().gradient_checkpointing(),
            false => device.clone().autodiff(),
        }
    }

    /// Checks the section; errors name their field under `train.`.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let field = |name: &str, msg: &str| Err(ConfigError::new(format!("train.{name}"), msg));
        if self.epochs == 0 {
            return field("epochs", "must be at least 1");
        }
        if self.batch_size == 0 {
            return field("batch_size", "must be at least 1");
        }
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return field("lr", "must be a positive number");
        }
        if !(self.lr_gamma.is_finite() && self.lr_gamma > 0.0) {
            return field("lr_gamma", "must be a positive number");
        }
        if self.lr_milestones.windows(2).any(|w| w[0] >= w[1]) || self.lr_milestones.first() == Some(&0) {
            return field("lr_milestones", "must be strictly increasing epochs above 0");
        }
        for (name, v) in [("adam_beta1", self.adam_beta1), ("adam_beta2", self.adam_beta2)] {
            if !(0.0..1.0).contains(&v) {
                return field(name, "must be in [0, 1)");
            }
        }
        if !(self.adam_epsilon.is_finite() && self.adam_epsilon > 0.0) {
            return field("adam_epsilon", "must be a positive number");
        }
        if !(self.rezero_lr_factor.is_finite() && self.rezero_lr_factor > 0.0) {
            return field("rezero_lr_factor", "must be a positive number");
        }
        if !(self.lambda.is_finite() && self.lambda >= 0.0) {
            return field("lambda", "must be a number ≥ 0");
        }
        if self.num_points == 0 || self.num_points > MAX_POINTS {
            return field("num_points", &format!("must be in 1..={MAX_POINTS} (a 640×400 frame has 256,000 pixels)"));
        }
        if self.prefetch_batches > MAX_PREFETCH_BATCHES {
            // The channel allocates its whole capacity up front.
            return field("prefetch_batches", &format!("at most {MAX_PREFETCH_BATCHES}"));
        }
        if self.val_every == 0 {
            return field("val_every", "must be at least 1");
        }
        self.loss.image.validate().map_err(|e| e.under("train"))?;
        Ok(())
    }
}

/// The upper bound of `train.num_points`.
pub const MAX_POINTS: usize = 1 << 18;
/// The upper bound of `train.prefetch_batches`.
pub const MAX_PREFETCH_BATCHES: usize = 64;

impl RunConfig {
    /// Reads and checks a TOML config; errors name the file and the key.
    pub fn load(path: &Path) -> Result<Self, ConfigFileError> {
        Self::load_with(path, &[])
    }

    /// Reads and checks a config file with command-line overrides applied first
    /// ([`crate::overrides`]: `--set train.lr=5e-4`).
    pub fn load_with(path: &Path, overrides: &[String]) -> Result<Self, ConfigFileError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| ConfigFileError::Unreadable { path: path.to_path_buf(), message: e.to_string() })?;
        let text = crate::overrides::apply(&text, overrides)
            .map_err(|message| ConfigFileError::Syntax { path: Some(path.to_path_buf()), message })?;
        Self::parse(&text).map_err(|e| e.at(path))
    }

    /// Parses and checks TOML text.
    pub fn parse(text: &str) -> Result<Self, ConfigFileError> {
        let cfg: Self =
            toml::from_str(text).map_err(|e| ConfigFileError::Syntax { path: None, message: e.to_string() })?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// The resolved config (every default written out), as saved beside a run.
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("a config is plain data")
    }

    /// Checks every section and how they fit together; errors name the field.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.data.preprocess.validate().map_err(data_field)?;
        self.data.augment.validate().map_err(data_field)?;
        self.model.validate()?;
        self.train.validate()?;
        self.model
            .image
            .check_input_size(self.data.preprocess.height, self.data.preprocess.width)
            .map_err(|e| ConfigError { field: "data.preprocess.width/height".into(), ..e })?;
        if self.data.num_workers > 64 {
            return Err(ConfigError::new("data.num_workers", "at most 64"));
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
        assert_eq!(cfg.validate().unwrap_err().field, "data.preprocess.depth_max");
        let cfg: RunConfig = toml::from_str("[data]\npreprocess = { width = 100, height = 48 }\n").unwrap();
        let e = cfg.validate().unwrap_err();
        assert!(e.field == "data.preprocess.width/height" && e.message.contains("multiples of 16"), "{e}");
        let e = RunConfig::parse("[data]\n[train]\nlr = -1.0\n").unwrap_err();
        assert_eq!(e.field(), Some("train.lr"), "{e}");
        let e = RunConfig::parse("[data]\n[model.aca]\nk = 0\n").unwrap_err();
        assert_eq!(e.field(), Some("model.aca.k"), "{e}");
        assert!(matches!(RunConfig::parse("[data]\nx = 1\n"), Err(ConfigFileError::Syntax { .. })));
        let e = toml::from_str::<RunConfig>("[data]\n[model]\nfusion_scales = [\"1/3\"]\n").unwrap_err().to_string();
        assert!(e.contains("1/3"), "{e}");
    }

    /// Sizes that would allocate without bound are limited, the error naming the field and
    /// the limit; the limits themselves are accepted.
    #[test]
    fn unbounded_sizes_are_refused_naming_the_field_and_the_limit() {
        let parse = |section: &str| RunConfig::parse(&format!("[data]\n{section}\n"));
        for (section, field, limit) in [
            ("[train]\nnum_points = 262145", "train.num_points", "262144"),
            ("[train]\nprefetch_batches = 65", "train.prefetch_batches", "64"),
            ("[model.image]\nwidth = 1025", "model.image.width", "1024"),
        ] {
            let e = parse(section).unwrap_err();
            assert_eq!(e.field(), Some(field), "{e}");
            assert!(e.to_string().contains(limit), "{e}");
        }
        for ok in ["[train]\nnum_points = 262144", "[train]\nprefetch_batches = 64"] {
            parse(ok).unwrap_or_else(|e| panic!("{ok}: {e}"));
        }
        let cfg = parse("[[data.train]]\nkind = \"synthetic\"\nscenes = 4294967297\nseed = 1").unwrap();
        let e = cfg.data.train[0].open().err().expect("refused").to_string();
        assert!(e.contains("scenes") && e.contains("1000000"), "{e}");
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
        let top = dir.parent().unwrap();
        for name in ["quickstart", "transcg", "cleargrasp_ood", "std"] {
            let cfg = RunConfig::load(&top.join(format!("{name}.toml"))).unwrap_or_else(|e| panic!("{e}"));
            assert!(!cfg.data.train.is_empty() && !cfg.data.test.is_empty(), "{name}");
        }
        let paper = RunConfig::load(&top.join("transcg.toml")).unwrap();
        assert_eq!(paper.train, TrainConfig::default(), "transcg.toml spells out the paper's recipe");
    }
}
