//! Helpers shared by the data crate's integration tests.
#![allow(dead_code)]

pub mod mutate;

use std::path::{Path, PathBuf};

/// `../shared/data` beside the project root (CI lays it there too); `GAA_SHARED_DATA` overrides.
pub fn shared() -> PathBuf {
    let dir = std::env::var_os("GAA_SHARED_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data"));
    assert!(dir.join("README.md").exists(), "sample data not found at {} (set GAA_SHARED_DATA)", dir.display());
    dir
}

pub fn cg_real(name: &str) -> PathBuf {
    shared().join("cleargrasp-sample/real-val/d435").join(name)
}

pub fn transcg(name: &str) -> PathBuf {
    shared().join("transcg-sample").join(name)
}

/// Asserts that an error message names `path` and returns the message.
pub fn names_file(e: data::DataError, path: &Path, what: &str) -> String {
    let msg = e.to_string();
    assert!(msg.contains(&path.display().to_string()), "{what}: the error does not name {}: {msg}", path.display());
    msg
}

/// Links (or copies) `from` to `to`, creating `to`'s folder.
pub fn link(from: &Path, to: &Path) {
    std::fs::create_dir_all(to.parent().unwrap()).unwrap();
    if std::os::unix::fs::symlink(from, to).is_err() {
        std::fs::copy(from, to).unwrap();
    }
}

/// The collector's D435 perspective inside a TransCG layout built around it: a root and a
/// scene metadata.json, and a mask derived from where GT and raw differ (the sample predates
/// the released dataset's masks).
pub fn transcg_layout(dir: &Path) {
    let view = dir.join("scene0/0");
    for f in ["rgb1.png", "depth1.png", "depth1-gt.png", "rgb2.png", "depth2.png"] {
        link(&transcg(&format!("scene0/0/{f}")), &view.join(f));
    }
    for f in ["1-camIntrinsics-D435.npy", "2-camIntrinsics-L515.npy"] {
        link(&transcg(&format!("camera_intrinsics/{f}")), &dir.join("camera_intrinsics").join(f));
    }
    let raw = data::io::decode::read_png_depth(&view.join("depth1.png"), 1.0).unwrap();
    let gt = data::io::decode::read_png_depth(&view.join("depth1-gt.png"), 1.0).unwrap();
    let mask: Vec<u8> = raw.data.iter().zip(&gt.data).map(|(r, g)| if r != g { 255 } else { 0 }).collect();
    image::GrayImage::from_raw(1280, 720, mask).unwrap().save(view.join("depth1-gt-mask.png")).unwrap();
    std::fs::write(dir.join("metadata.json"), r#"{"total_scenes": 1, "train": [], "test": [0]}"#).unwrap();
    std::fs::write(
        dir.join("scene0/metadata.json"),
        r#"{"type": "cluttered", "split": "test", "D435_valid_perspective_list": [0], "L515_valid_perspective_list": [0]}"#,
    )
    .unwrap();
}

#[cfg(feature = "ood")]
/// Writes one OOD-style file with the HDF5 C library (as h5py would).
pub fn write_h5(path: &Path, w: usize, h: usize, depth_m: f32) {
    let f = hdf5::File::create(path).unwrap();
    let rgb: Vec<u8> = (0..h * w * 3).map(|i| (i % 256) as u8).collect();
    f.new_dataset_builder()
        .with_data(&ndarray::Array3::from_shape_vec((h, w, 3), rgb).unwrap())
        .create("rgb_glass")
        .unwrap();
    let stored: Vec<f32> = (0..h * w).map(|_| 1.0 / (depth_m * 100.0)).collect();
    f.new_dataset_builder()
        .deflate(4)
        .chunk((h, w))
        .with_data(&ndarray::Array2::from_shape_vec((h, w), stored).unwrap())
        .create("depth")
        .unwrap();
    // 3 classes, one-hot; class index 1 (1-based 2 = transparent) on the left half.
    let mut seg = vec![0u8; 3 * h * w];
    for y in 0..h {
        for x in 0..w {
            let c = if x < w / 2 { 1 } else { 0 };
            seg[(c * h + y) * w + x] = 1;
        }
    }
    f.new_dataset_builder()
        .with_data(&ndarray::Array3::from_shape_vec((3, h, w), seg).unwrap())
        .create("semantic_seg")
        .unwrap();
    let cam = f.create_group("camera").unwrap();
    cam.new_dataset_builder().with_data(&ndarray::arr0(2.0f64)).create("focal_length").unwrap();
    cam.new_dataset_builder().with_data(&ndarray::arr0(4.0f64)).create("horizontal_aperture").unwrap();
    cam.new_dataset_builder().with_data(&ndarray::arr0(3.0f64)).create("vertical_aperture").unwrap();
}
