//! STD (Dai et al., ECCV 2022; docs/datasets.md, "STD"), the real test set of DREDS: `STD-CatKnown` and
//! `STD-CatNovel`, scene folders holding `NNNN_color.png`, `NNNN_depth_415.exr` (RealSense D415
//! raw depth, metres), `NNNN_gt_depth.exr`, `NNNN_mask.png` (instance ids) and `NNNN_meta.txt`
//! (one line per instance: `id label folder name scale material quat(4) trans(3)`). The object
//! mask is every instance whose material is 2 (transparent) or 3 (specular).

use std::path::{Path, PathBuf};

use geom::Intrinsics;

use super::cleargrasp_real::KnownNovel;
use crate::error::DataError;
use crate::io::decode::{file_error, read_exr_depth, read_labels, read_rgb};
use crate::sample::Sample;
use crate::source::{SampleSource, no_samples, read_sized, require, sorted_subdirs, stems_with_suffix};

/// D415 focal lengths at 1280×720 (SwinDRNet `trainer.py`); the principal point is not
/// calibrated there and is taken as the image centre `W/2 − ½, H/2 − ½`.
const D415_FOCAL: (f32, f32) = (918.295_2, 917.543_95);
const D415_SIZE: (usize, usize) = (1280, 720);

/// Material codes of `*_meta.txt` that form the object mask.
const MASK_MATERIALS: [u32; 2] = [2, 3];

pub struct StdDataset {
    split: KnownNovel,
    /// (scene folder, frame stem)
    items: Vec<(PathBuf, String)>,
}

impl StdDataset {
    /// Lists `STD-CatKnown` (known) or `STD-CatNovel` (novel) under `root` (or `root/STD`).
    pub fn open(root: &Path, split: KnownNovel) -> Result<Self, DataError> {
        let name = match split {
            KnownNovel::Known => "STD-CatKnown",
            KnownNovel::Novel => "STD-CatNovel",
        };
        let dir = [root.join(name), root.join("STD").join(name)]
            .into_iter()
            .find(|d| d.is_dir())
            .ok_or_else(|| file_error(root, format!("no `{name}` folder here or in `STD/`")))?;
        let mut items = Vec::new();
        for scene in sorted_subdirs(&dir)? {
            items.extend(stems_with_suffix(&scene, "_color.png")?.into_iter().map(|s| (scene.clone(), s)));
        }
        if items.is_empty() {
            return Err(no_samples(&dir, "no `<scene>/*_color.png`"));
        }
        Ok(Self { split, items })
    }
}

/// The instance ids of `meta.txt` whose material is transparent or specular.
pub(crate) fn masked_instances(path: &Path) -> Result<Vec<u16>, DataError> {
    let text = std::fs::read_to_string(path).map_err(|e| file_error(path, e))?;
    let mut ids = Vec::new();
    for (n, line) in text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()) {
        let words: Vec<&str> = line.split_whitespace().collect();
        let bad = |what: &str| file_error(path, format!("line {}: {what}: `{line}`", n + 1));
        if words.len() < 6 {
            return Err(bad("expected `id label folder name scale material …`"));
        }
        let id: u16 = words[0].parse().map_err(|_| bad("instance id is not an integer"))?;
        let material: u32 = words[5].parse().map_err(|_| bad("material is not an integer"))?;
        if MASK_MATERIALS.contains(&material) {
            ids.push(id);
        }
    }
    Ok(ids)
}

impl SampleSource for StdDataset {
    fn name(&self) -> String {
        format!("std/{}", self.split.name())
    }

    fn len(&self) -> usize {
        self.items.len()
    }

    fn id(&self, index: usize) -> String {
        let (scene, stem) = &self.items[index];
        let scene = scene.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        format!("std/{}/{scene}/{stem}", self.split.name())
    }

    fn load(&self, index: usize) -> Result<Sample, DataError> {
        let (scene, stem) = &self.items[index];
        let path = |suffix: &str| scene.join(format!("{stem}{suffix}"));
        let rgb = read_rgb(&path("_color.png"))?;
        let size = rgb.size();
        let raw_depth = read_sized(&path("_depth_415.exr"), "depth file", size, read_exr_depth)?;
        let gt_depth = read_sized(&path("_gt_depth.exr"), "depth file", size, read_exr_depth)?;
        let labels = read_sized(&path("_mask.png"), "instance mask", size, read_labels)?;
        let meta_path = path("_meta.txt");
        require(&meta_path, "instance materials")?;
        let ids = masked_instances(&meta_path)?;
        let (w, h) = size;
        let k = Intrinsics::new(
            D415_FOCAL.0 * w as f32 / D415_SIZE.0 as f32,
            D415_FOCAL.1 * h as f32 / D415_SIZE.1 as f32,
            w as f32 * 0.5 - 0.5,
            h as f32 * 0.5 - 0.5,
        )
        .map_err(|e| file_error(&path("_color.png"), e))?;
        Sample::from_rgb_raster(
            self.id(index),
            rgb,
            raw_depth,
            gt_depth,
            labels.iter().map(|l| ids.contains(l)).collect(),
            k,
        )
    }
}
