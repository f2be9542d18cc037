//! ClearGrasp real (`real-val` = known objects, `real-test` = novel objects) (docs/datasets.md, "ClearGrasp").
//! Per camera folder (`d415`, `d435`): `NNN-transparent-rgb-img.jpg` (input RGB),
//! `NNN-transparent-depth-img.exr` (raw sensor depth), `NNN-opaque-depth-img.exr` (GT, taken
//! with spray-painted copies; invalid = 0 or NaN), `NNN-mask.png` (0/255) and one
//! `camera_intrinsics.yaml`.

use std::path::{Path, PathBuf};

use geom::Intrinsics;
use serde::{Deserialize, Serialize};

use crate::error::DataError;
use crate::io::decode::{read_exr_depth, read_mask, read_rgb, read_yaml_intrinsics};
use crate::sample::Sample;
use crate::source::{SampleSource, no_samples, read_sized, require, sorted_subdirs, stems_with_suffix};

/// Known objects (`*-val` folders) or novel objects (`*-test` folders), ClearGrasp's own split.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum KnownNovel {
    Known,
    Novel,
}

impl KnownNovel {
    pub(crate) fn name(self) -> &'static str {
        match self {
            Self::Known => "known",
            Self::Novel => "novel",
        }
    }
}

/// The test-val download unpacks to `cleargrasp-dataset-test-val/`; accept that folder, the
/// folder holding it, or any folder holding `sub` directly.
pub(crate) fn test_val_dir(root: &Path, sub: &str) -> Result<PathBuf, DataError> {
    for dir in [root.to_path_buf(), root.join("cleargrasp-dataset-test-val")] {
        if dir.join(sub).is_dir() {
            return Ok(dir.join(sub));
        }
    }
    Err(crate::io::decode::file_error(root, format!("no `{sub}` folder here or in `cleargrasp-dataset-test-val/`")))
}

struct Camera {
    dir: PathBuf,
    name: String,
    intrinsics: Intrinsics,
    size: (usize, usize),
}

pub struct ClearGraspReal {
    split_name: &'static str,
    split: KnownNovel,
    cameras: Vec<Camera>,
    /// (camera index, file stem)
    items: Vec<(usize, String)>,
}

impl ClearGraspReal {
    /// Lists `real-val` (known) or `real-test` (novel) under `root`, every camera folder present.
    pub fn open(root: &Path, split: KnownNovel) -> Result<Self, DataError> {
        let split_name = match split {
            KnownNovel::Known => "real-val",
            KnownNovel::Novel => "real-test",
        };
        let dir = test_val_dir(root, split_name)?;
        let mut cameras = Vec::new();
        let mut items = Vec::new();
        for cam_dir in sorted_subdirs(&dir)? {
            let yaml = cam_dir.join("camera_intrinsics.yaml");
            require(&yaml, "camera intrinsics of this camera folder")?;
            let (intrinsics, size) = read_yaml_intrinsics(&yaml)?;
            let stems = stems_with_suffix(&cam_dir, "-transparent-rgb-img.jpg")?;
            let c = cameras.len();
            items.extend(stems.into_iter().map(|s| (c, s)));
            let name = cam_dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            cameras.push(Camera { dir: cam_dir, name, intrinsics, size });
        }
        if items.is_empty() {
            return Err(no_samples(&dir, "no `*-transparent-rgb-img.jpg` in any camera folder"));
        }
        Ok(Self { split_name, split, cameras, items })
    }
}

impl SampleSource for ClearGraspReal {
    fn name(&self) -> String {
        format!("cleargrasp-real/{}", self.split.name())
    }

    fn len(&self) -> usize {
        self.items.len()
    }

    fn id(&self, index: usize) -> String {
        let (c, stem) = &self.items[index];
        format!("cleargrasp/{}/{}/{stem}", self.split_name, self.cameras[*c].name)
    }

    fn load(&self, index: usize) -> Result<Sample, DataError> {
        let (c, stem) = &self.items[index];
        let cam = &self.cameras[*c];
        let path = |suffix: &str| cam.dir.join(format!("{stem}{suffix}"));
        let rgb = read_rgb(&path("-transparent-rgb-img.jpg"))?;
        let size = rgb.size();
        let raw_depth = read_sized(&path("-transparent-depth-img.exr"), "depth file", size, read_exr_depth)?;
        let gt_depth = read_sized(&path("-opaque-depth-img.exr"), "depth file", size, read_exr_depth)?;
        let mask = read_sized(&path("-mask.png"), "mask file", size, read_mask)?;
        Sample::from_rgb_raster(self.id(index), rgb, raw_depth, gt_depth, mask, cam.intrinsics.scaled(cam.size, size))
    }
}
