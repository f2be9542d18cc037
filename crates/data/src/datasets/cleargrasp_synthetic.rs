//! ClearGrasp synthetic (docs/datasets.md, "ClearGrasp"): the training download's object folders, and
//! `synthetic-val` (known objects) / `synthetic-test` (novel objects). Per object folder:
//! `rgb-imgs/NNN-rgb.jpg`, `depth-imgs-rectified/NNN-depth-rectified.exr` (GT, planar z in
//! metres), `segmentation-masks/NNN-segmentation-mask.png`, `json-files/NNN-masks.json` (camera
//! field of view and image size). There is no sensor depth: raw = GT × (1 − mask), as in the
//! LIDF and TransCG loaders.

use std::path::{Path, PathBuf};

use geom::Intrinsics;
use serde::{Deserialize, Serialize};

use super::cleargrasp_real::{KnownNovel, test_val_dir};
use crate::error::DataError;
use crate::io::decode::{file_error, read_exr_depth, read_mask, read_rgb};
use crate::sample::Sample;
use crate::source::{
    SampleSource, mask_out, no_samples, read_json, read_sized, require, sorted_subdirs, stems_with_suffix,
};

/// The fields of view both reference loaders fall back to when a json lacks them (radians).
const FALLBACK_FOV: (f32, f32) = (1.211_258_5, 0.742_832_7);

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SyntheticSplit {
    /// Every object folder of `cleargrasp-dataset-train/`.
    Train,
    Known,
    Novel,
}

#[derive(Deserialize)]
struct MasksJson {
    image: ImageJson,
    #[serde(default)]
    camera: Option<CameraJson>,
}

#[derive(Deserialize)]
struct ImageJson {
    width_px: usize,
    height_px: usize,
}

#[derive(Deserialize)]
struct CameraJson {
    #[serde(default)]
    field_of_view: Option<FovJson>,
}

#[derive(Deserialize)]
struct FovJson {
    x_axis_rads: f32,
    y_axis_rads: f32,
}

pub struct ClearGraspSynthetic {
    split: SyntheticSplit,
    /// (object folder, file stem)
    items: Vec<(PathBuf, String)>,
}

impl ClearGraspSynthetic {
    pub fn open(root: &Path, split: SyntheticSplit) -> Result<Self, DataError> {
        let dir = match split {
            SyntheticSplit::Train => {
                let t = root.join("cleargrasp-dataset-train");
                if t.is_dir() { t } else { root.to_path_buf() }
            }
            SyntheticSplit::Known => test_val_dir(root, "synthetic-val")?,
            SyntheticSplit::Novel => test_val_dir(root, "synthetic-test")?,
        };
        let mut items = Vec::new();
        for object in sorted_subdirs(&dir)? {
            let rgb_dir = object.join("rgb-imgs");
            if !rgb_dir.is_dir() {
                continue;
            }
            items.extend(stems_with_suffix(&rgb_dir, "-rgb.jpg")?.into_iter().map(|s| (object.clone(), s)));
        }
        if items.is_empty() {
            return Err(no_samples(&dir, "no `<object>/rgb-imgs/*-rgb.jpg`"));
        }
        Ok(Self { split, items })
    }

    /// The intrinsics of an image of `size` from its `*-masks.json` (the camera's field of view
    /// and the rendered size); public for tests and tools that read single files.
    pub fn read_intrinsics(json_path: &Path, size: (usize, usize)) -> Result<Intrinsics, DataError> {
        let meta: MasksJson = read_json(json_path)?;
        let (fx, fy) =
            meta.camera.and_then(|c| c.field_of_view).map(|f| (f.x_axis_rads, f.y_axis_rads)).unwrap_or(FALLBACK_FOV);
        let k = Intrinsics::from_fov(meta.image.width_px, meta.image.height_px, fx, fy)
            .map_err(|e| file_error(json_path, format!("camera.field_of_view: {e}")))?;
        Ok(k.scaled((meta.image.width_px, meta.image.height_px), size))
    }
}

impl SampleSource for ClearGraspSynthetic {
    fn name(&self) -> String {
        let split = match self.split {
            SyntheticSplit::Train => "train",
            SyntheticSplit::Known => KnownNovel::Known.name(),
            SyntheticSplit::Novel => KnownNovel::Novel.name(),
        };
        format!("cleargrasp-synthetic/{split}")
    }

    fn len(&self) -> usize {
        self.items.len()
    }

    fn id(&self, index: usize) -> String {
        let (object, stem) = &self.items[index];
        let object = object.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        format!("cleargrasp-synthetic/{object}/{stem}")
    }

    fn load(&self, index: usize) -> Result<Sample, DataError> {
        let (object, stem) = &self.items[index];
        let rgb = read_rgb(&object.join("rgb-imgs").join(format!("{stem}-rgb.jpg")))?;
        let size = rgb.size();
        let depth_path = object.join("depth-imgs-rectified").join(format!("{stem}-depth-rectified.exr"));
        let gt_depth = read_sized(&depth_path, "ground-truth depth", size, read_exr_depth)?;
        let mask_path = object.join("segmentation-masks").join(format!("{stem}-segmentation-mask.png"));
        let mask = read_sized(&mask_path, "segmentation mask", size, read_mask)?;
        let json_path = object.join("json-files").join(format!("{stem}-masks.json"));
        require(&json_path, "camera json")?;
        let intrinsics = Self::read_intrinsics(&json_path, size)?;
        let raw_depth = mask_out(&gt_depth, &mask);
        Sample::from_rgb_raster(self.id(index), rgb, raw_depth, gt_depth, mask, intrinsics)
    }
}
