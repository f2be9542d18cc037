//! One reader per dataset (docs/datasets.md, "Readers"), all returning [`crate::Sample`], and the
//! `[[data.train]]` / `[[data.test]]` entries of a config that open them.

pub mod cleargrasp_real;
pub mod cleargrasp_synthetic;
#[cfg(feature = "ood")]
pub mod ood;
pub mod std_real;
pub mod transcg;

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

pub use cleargrasp_real::{ClearGraspReal, KnownNovel};
pub use cleargrasp_synthetic::{ClearGraspSynthetic, SyntheticSplit};
pub use std_real::StdDataset;
pub use transcg::{TrainTest, TransCg, TransCgCamera};

use crate::error::DataError;
use crate::merge::Merged;
use crate::source::SampleSource;
use crate::synthetic::{SceneConfig, SyntheticScenes};

fn default_split_ratio() -> f32 {
    0.9
}

fn default_cameras() -> Vec<TransCgCamera> {
    TransCgCamera::ALL.to_vec()
}

/// One dataset split, as written in a config: `kind` picks the reader.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum SourceConfig {
    /// ClearGrasp real: `split = "known"` (real-val) or `"novel"` (real-test).
    ClearGraspReal { root: PathBuf, split: KnownNovel },
    /// ClearGrasp synthetic: `split = "train" | "known" | "novel"`.
    ClearGraspSynthetic { root: PathBuf, split: SyntheticSplit },
    /// OOD (needs the `ood` feature): `split = "train" | "test"` of the sorted files.
    Ood {
        root: PathBuf,
        split: TrainTest,
        #[serde(default = "default_split_ratio")]
        split_ratio: f32,
    },
    /// TransCG: `split = "train" | "test"`, `cameras = ["d435", "l515"]` by default.
    TransCg {
        root: PathBuf,
        split: TrainTest,
        #[serde(default = "default_cameras")]
        cameras: Vec<TransCgCamera>,
    },
    /// STD: `split = "known"` (STD-CatKnown) or `"novel"` (STD-CatNovel).
    Std { root: PathBuf, split: KnownNovel },
    /// Synthetic scenes generated in memory.
    Synthetic {
        scenes: usize,
        seed: u64,
        #[serde(default)]
        scene: SceneConfig,
    },
}

impl SourceConfig {
    /// The dataset's folder (`None` for synthetic scenes, which have none).
    pub fn root_mut(&mut self) -> Option<&mut PathBuf> {
        match self {
            Self::ClearGraspReal { root, .. }
            | Self::ClearGraspSynthetic { root, .. }
            | Self::Ood { root, .. }
            | Self::TransCg { root, .. }
            | Self::Std { root, .. } => Some(root),
            Self::Synthetic { .. } => None,
        }
    }

    /// Lists the split (reading only metadata, never the samples).
    pub fn open(&self) -> Result<Box<dyn SampleSource>, DataError> {
        Ok(match self {
            Self::ClearGraspReal { root, split } => Box::new(ClearGraspReal::open(root, *split)?),
            Self::ClearGraspSynthetic { root, split } => Box::new(ClearGraspSynthetic::open(root, *split)?),
            #[cfg(feature = "ood")]
            Self::Ood { root, split, split_ratio } => Box::new(ood::Ood::open(root, *split, *split_ratio)?),
            #[cfg(not(feature = "ood"))]
            Self::Ood { .. } => {
                return Err(DataError::config(
                    "kind = \"ood\"",
                    "this build has no OOD reader: install libhdf5-dev and pkg-config, then rebuild with `--features ood`",
                ));
            }
            Self::TransCg { root, split, cameras } => {
                if cameras.is_empty() {
                    return Err(DataError::config("cameras", "name at least one of \"d435\", \"l515\""));
                }
                Box::new(TransCg::open(root, *split, cameras)?)
            }
            Self::Std { root, split } => Box::new(StdDataset::open(root, *split)?),
            Self::Synthetic { scenes, seed, scene } => {
                scene.validate()?;
                crate::synthetic::check_scene_count("scenes", *scenes)?;
                Box::new(SyntheticScenes::new(scene.clone(), *scenes, *seed))
            }
        })
    }
}

/// Opens every entry; several are merged into one source (in the order given).
pub fn open_all(configs: &[SourceConfig]) -> Result<Box<dyn SampleSource>, DataError> {
    let mut parts = configs.iter().map(SourceConfig::open).collect::<Result<Vec<_>, _>>()?;
    match parts.len() {
        0 => Err(DataError::config("data", "no dataset given")),
        1 => Ok(parts.pop().expect("one part")),
        _ => Ok(Box::new(Merged::new(parts))),
    }
}
