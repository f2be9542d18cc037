//! OOD, the Omniverse Object Dataset of LIDF (docs/datasets.md, "OOD"): one HDF5 file per sample under
//! `<root>/<folder>/*.h5` with `rgb_glass` (H×W×3, RGB), `depth` (stored as 1/(depth in cm):
//! metres = 0.01/(d + 1e-8)), `semantic_seg` (C×H×W one-hot; 1-based class 2 = transparent)
//! and a `camera` group (`focal_length`, `horizontal_aperture`, `vertical_aperture`). Raw depth
//! = GT × (1 − transparent mask), the reference loaders' evaluation form. Split: the sorted
//! files, the first `split_ratio` for training and the rest for testing (TransCG's split).
//!
//! Built only with the `ood` feature: HDF5 is read through the HDF Group's C library
//! (`libhdf5-dev`), the same library h5py used to write the dataset, so every layout and
//! filter it can hold is readable.

use std::path::{Path, PathBuf};

use geom::{Intrinsics, Pose};

use super::transcg::TrainTest;
use crate::error::DataError;
use crate::io::decode::{check_pixels, file_error};
use crate::sample::Sample;
use crate::source::{SampleSource, mask_out, no_samples, sorted_entries, sorted_subdirs};

/// 1-based semantic class of transparent objects.
const TRANSPARENT_CLASS: usize = 2;
/// The most semantic classes a file may declare (OOD has a handful): more is a corrupt header,
/// refused before `semantic_seg` (C×H×W bytes) is allocated.
const MAX_CLASSES: usize = 256;

pub struct Ood {
    split: TrainTest,
    files: Vec<PathBuf>,
}

impl Ood {
    pub fn open(root: &Path, split: TrainTest, split_ratio: f32) -> Result<Self, DataError> {
        if !(0.0..=1.0).contains(&split_ratio) {
            return Err(DataError::config("split_ratio", "must be in 0..=1"));
        }
        let mut all = Vec::new();
        for dir in sorted_subdirs(root)? {
            all.extend(sorted_entries(&dir)?.into_iter().filter(|p| p.extension().is_some_and(|e| e == "h5")));
        }
        all.sort();
        let cut = (all.len() as f64 * split_ratio as f64) as usize;
        let files = match split {
            TrainTest::Train => all[..cut].to_vec(),
            TrainTest::Test => all[cut..].to_vec(),
        };
        if files.is_empty() {
            return Err(no_samples(root, "no `<folder>/*.h5` in this part of the split"));
        }
        Ok(Self { split, files })
    }
}

fn h5_error(path: &Path, what: &str, e: hdf5::Error) -> DataError {
    file_error(path, format!("{what}: {e}"))
}

fn scalar(file: &hdf5::File, path: &Path, name: &str) -> Result<f64, DataError> {
    let ds = file.dataset(name).map_err(|e| h5_error(path, name, e))?;
    let v: Vec<f64> = ds.read_raw().map_err(|e| h5_error(path, name, e))?;
    v.first().copied().ok_or_else(|| file_error(path, format!("`{name}` is empty")))
}

/// Decodes one OOD file into a sample (public for tests and tools that read single files).
pub fn read_ood_file(path: &Path, id: String) -> Result<Sample, DataError> {
    let file = hdf5::File::open(path).map_err(|e| h5_error(path, "cannot open HDF5", e))?;
    let rgb_ds = file.dataset("rgb_glass").map_err(|e| h5_error(path, "rgb_glass", e))?;
    let shape = rgb_ds.shape();
    let [h, w, 3] = shape[..] else {
        return Err(file_error(path, format!("`rgb_glass` has shape {shape:?}, expected H×W×3")));
    };
    // The header's sizes are checked before any dataset is read into memory.
    check_pixels(path, w as u64, h as u64)?;
    let rgb: Vec<u8> = rgb_ds.read_raw().map_err(|e| h5_error(path, "rgb_glass", e))?;
    let depth_ds = file.dataset("depth").map_err(|e| h5_error(path, "depth", e))?;
    if depth_ds.size() != w * h {
        return Err(file_error(path, format!("`depth` has shape {:?}, expected {h}×{w}", depth_ds.shape())));
    }
    let stored: Vec<f32> = depth_ds.read_raw().map_err(|e| h5_error(path, "depth", e))?;
    let seg_ds = file.dataset("semantic_seg").map_err(|e| h5_error(path, "semantic_seg", e))?;
    let seg_shape = seg_ds.shape();
    let classes = match seg_shape[..] {
        [c, sh, sw] if sh == h && sw == w && c <= MAX_CLASSES => c,
        _ => {
            return Err(file_error(
                path,
                format!("`semantic_seg` has shape {seg_shape:?}, expected C×{h}×{w} with C ≤ {MAX_CLASSES}"),
            ));
        }
    };
    let seg: Vec<u8> = seg_ds.read_raw().map_err(|e| h5_error(path, "semantic_seg", e))?;
    let mask: Vec<bool> = if classes >= TRANSPARENT_CLASS {
        seg[(TRANSPARENT_CLASS - 1) * w * h..TRANSPARENT_CLASS * w * h].iter().map(|&v| v != 0).collect()
    } else {
        vec![false; w * h]
    };
    let focal = scalar(&file, path, "camera/focal_length")?;
    let h_ap = scalar(&file, path, "camera/horizontal_aperture")?;
    let v_ap = scalar(&file, path, "camera/vertical_aperture")?;
    let k = Intrinsics::new(
        (focal / h_ap * w as f64) as f32,
        (focal / v_ap * h as f64) as f32,
        (w / 2) as f32,
        (h / 2) as f32,
    )
    .map_err(|e| file_error(path, format!("camera group: {e}")))?;
    let gt_depth: Vec<f32> = stored.iter().map(|&d| 0.01 / (d + 1e-8)).collect();
    let raw_depth = mask_out(&gt_depth, &mask);
    Sample {
        id,
        width: w,
        height: h,
        rgb: rgb.iter().map(|&c| c as f32 / 255.0).collect(),
        raw_depth,
        gt_depth,
        mask,
        intrinsics: k,
        pose: Pose::identity(),
    }
    .validated()
}

impl SampleSource for Ood {
    fn name(&self) -> String {
        format!("ood/{}", if self.split == TrainTest::Train { "train" } else { "test" })
    }

    fn len(&self) -> usize {
        self.files.len()
    }

    fn id(&self, index: usize) -> String {
        let p = &self.files[index];
        let folder = p.parent().and_then(|d| d.file_name()).map(|n| n.to_string_lossy().into_owned());
        let stem = p.file_stem().map(|n| n.to_string_lossy().into_owned());
        format!("ood/{}/{}", folder.unwrap_or_default(), stem.unwrap_or_default())
    }

    fn load(&self, index: usize) -> Result<Sample, DataError> {
        read_ood_file(&self.files[index], self.id(index))
    }
}
