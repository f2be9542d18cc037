//! The decoders on the genuine ClearGrasp and TransCG files in `../shared/data/` (facts from its
//! README), and on broken copies of them.

use std::path::PathBuf;

use data::io::decode::{
    read_exr_depth, read_mask, read_npy_intrinsics, read_png_depth, read_rgb, read_yaml_intrinsics,
};

mod common;
use common::{cg_real, names_file, shared, transcg};

fn cg_synth(sub: &str, name: &str) -> PathBuf {
    shared().join("cleargrasp-sample/synthetic-val/square-plastic-bottle-val").join(sub).join(name)
}

struct Stats {
    zeros: usize,
    nans: usize,
    min_nonzero: f32,
    max: f32,
}

fn stats(v: &[f32]) -> Stats {
    let finite = v.iter().copied().filter(|x| x.is_finite());
    Stats {
        zeros: v.iter().filter(|&&x| x == 0.0).count(),
        nans: v.iter().filter(|x| x.is_nan()).count(),
        min_nonzero: finite.clone().filter(|&x| x > 0.0).fold(f32::INFINITY, f32::min),
        max: finite.fold(0.0, f32::max),
    }
}

#[test]
fn cleargrasp_real_depth_exr() {
    let raw = read_exr_depth(&cg_real("000000080-transparent-depth-img.exr")).unwrap();
    assert_eq!(raw.size(), (1280, 720));
    let s = stats(&raw.data);
    assert_eq!((s.zeros, s.nans), (125_275, 0));
    assert!((s.min_nonzero - 0.429).abs() < 1e-3 && (s.max - 0.951).abs() < 1e-3, "{} {}", s.min_nonzero, s.max);

    let gt = read_exr_depth(&cg_real("000000080-opaque-depth-img.exr")).unwrap();
    let s = stats(&gt.data);
    assert_eq!((s.zeros, s.nans), (0, 81_078), "invalid GT is NaN here");
    let gt = read_exr_depth(&cg_real("000000153-opaque-depth-img.exr")).unwrap();
    let s = stats(&gt.data);
    assert_eq!((s.zeros, s.nans), (434_347, 0), "and 0 there");
}

#[test]
fn cleargrasp_real_rgb_mask_and_intrinsics() {
    let rgb = read_rgb(&cg_real("000000080-transparent-rgb-img.jpg")).unwrap();
    assert_eq!(rgb.size(), (1280, 720));
    assert!(rgb.data.iter().flatten().all(|c| (0.0..=1.0).contains(c)));
    let mask = read_mask(&cg_real("000000080-mask.png")).unwrap();
    assert_eq!(mask.size(), (1280, 720));
    let on = mask.data.iter().filter(|&&m| m).count();
    assert!(on > 0 && on < mask.data.len(), "a 0/255 mask has both values ({on})");

    let (k, size) = read_yaml_intrinsics(&cg_real("camera_intrinsics.yaml")).unwrap();
    assert_eq!(size, (1280, 720));
    assert_eq!((k.fx, k.fy, k.cx, k.cy), (921.0, 921.0, 642.0, 359.0));
}

#[test]
fn cleargrasp_synthetic_files() {
    let gt = read_exr_depth(&cg_synth("depth-imgs-rectified", "000000000-depth-rectified.exr")).unwrap();
    let s = stats(&gt.data);
    assert_eq!((s.zeros, s.nans), (0, 0));
    assert!((s.min_nonzero - 0.518).abs() < 2e-3 && (s.max - 1.787).abs() < 2e-3, "{} {}", s.min_nonzero, s.max);
    let rgb = read_rgb(&cg_synth("rgb-imgs", "000000000-rgb.jpg")).unwrap();
    assert_eq!(rgb.size(), (1920, 1080));
    assert_eq!(gt.size(), rgb.size());
    let mask = read_mask(&cg_synth("segmentation-masks", "000000000-segmentation-mask.png")).unwrap();
    assert_eq!(mask.size(), (1920, 1080));
    assert!(mask.data.iter().any(|&m| m));
}

#[test]
fn transcg_depth_units_and_intrinsics() {
    let d435 = read_png_depth(&transcg("scene0/0/depth1.png"), 1e-3).unwrap();
    assert_eq!(d435.size(), (1280, 720));
    assert!((stats(&d435.data).max - 0.590).abs() < 1e-6, "max 590 mm");
    let gt = read_png_depth(&transcg("scene0/0/depth1-gt.png"), 1e-3).unwrap();
    assert!((stats(&gt.data).max - 0.582).abs() < 1e-6, "max 582 mm");
    let l515 = read_png_depth(&transcg("scene0/0/depth2.png"), 1.0 / 4000.0).unwrap();
    assert!((stats(&l515.data).max - 10731.0 / 4000.0).abs() < 1e-5, "max 10731 / 4000 m");

    let k = read_npy_intrinsics(&transcg("camera_intrinsics/1-camIntrinsics-D435.npy")).unwrap();
    for (got, want) in [(k.fx, 927.17), (k.fy, 927.37), (k.cx, 651.32), (k.cy, 349.62)] {
        assert!((got - want).abs() < 0.01, "D435 {k:?}");
    }
    let k = read_npy_intrinsics(&transcg("camera_intrinsics/2-camIntrinsics-L515.npy")).unwrap();
    for (got, want) in [(k.fx, 902.403), (k.fy, 902.803), (k.cx, 650.961), (k.cy, 365.441)] {
        assert!((got - want).abs() < 0.01, "L515 {k:?}");
    }
}

/// Each broken file gives an error that names it; none panics.
#[test]
fn broken_files_are_errors_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let named = names_file;

    let exr = std::fs::read(cg_real("000000080-transparent-depth-img.exr")).unwrap();
    let truncated = dir.path().join("truncated.exr");
    std::fs::write(&truncated, &exr[..exr.len() / 2]).unwrap();
    named(read_exr_depth(&truncated).unwrap_err(), &truncated, "truncated EXR");

    let png = std::fs::read(transcg("scene0/0/depth1.png")).unwrap();
    let corrupt = dir.path().join("corrupt.png");
    let mut bytes = png.clone();
    bytes.truncate(png.len() / 3);
    std::fs::write(&corrupt, &bytes).unwrap();
    named(read_png_depth(&corrupt, 1e-3).unwrap_err(), &corrupt, "truncated PNG");

    let fake = dir.path().join("not-a-jpeg.jpg");
    std::fs::write(&fake, b"this is a text file, not a JPEG").unwrap();
    named(read_rgb(&fake).unwrap_err(), &fake, "fake JPEG");

    let rgb_as_depth = transcg("scene0/0/rgb1.png");
    let msg = named(read_png_depth(&rgb_as_depth, 1e-3).unwrap_err(), &rgb_as_depth, "colour PNG as depth");
    assert!(msg.contains("16-bit single-channel"), "{msg}");

    let missing = dir.path().join("missing-gt.png");
    named(read_png_depth(&missing, 1e-3).unwrap_err(), &missing, "missing file");

    let yaml = dir.path().join("camera_intrinsics.yaml");
    std::fs::write(&yaml, "xres: 1280\nyres: 720\nfy: 921\ncx: 642\ncy: 359\n").unwrap();
    let msg = named(read_yaml_intrinsics(&yaml).unwrap_err(), &yaml, "YAML without fx");
    assert!(msg.contains("fx"), "{msg}");

    let npy = std::fs::read(transcg("camera_intrinsics/1-camIntrinsics-D435.npy")).unwrap();
    let short = dir.path().join("short.npy");
    std::fs::write(&short, &npy[..npy.len() - 16]).unwrap();
    named(read_npy_intrinsics(&short).unwrap_err(), &short, "truncated NPY");
}
