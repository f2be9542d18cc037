//! The dataset readers on the genuine ClearGrasp and TransCG files of `../shared/data/`, on
//! STD and OOD fixtures written by independent writers (the `exr` and `image` crates, the HDF5
//! C library), and on broken layouts.

use std::path::Path;

use data::datasets::{
    ClearGraspReal, ClearGraspSynthetic, KnownNovel, StdDataset, SyntheticSplit, TrainTest, TransCg, TransCgCamera,
};
use data::synthetic::{SceneConfig, WriteOptions, generate, write_transcg};
use data::{SampleSource, SourceConfig};

mod common;
use common::{cg_real, link, names_file, shared, transcg_layout};

fn zeros(v: &[f32]) -> usize {
    v.iter().filter(|&&z| z == 0.0).count()
}

#[test]
fn cleargrasp_real_known() {
    let src = ClearGraspReal::open(&shared().join("cleargrasp-sample"), KnownNovel::Known).unwrap();
    assert_eq!(src.len(), 4);
    assert_eq!(src.id(0), "cleargrasp/real-val/d435/000000080");
    let s = src.load(0).unwrap();
    assert_eq!((s.width, s.height), (1280, 720));
    assert_eq!((s.intrinsics.fx, s.intrinsics.fy, s.intrinsics.cx, s.intrinsics.cy), (921.0, 921.0, 642.0, 359.0));
    assert_eq!(zeros(&s.raw_depth), 125_275, "raw holes stay 0");
    assert_eq!(zeros(&s.gt_depth), 81_078, "the 81,078 NaN GT pixels become 0");
    assert!(s.gt_depth.iter().chain(&s.raw_depth).all(|z| z.is_finite() && *z < 1.0));
    let on = s.mask.iter().filter(|&&m| m).count();
    assert!(on > 1000 && on < s.mask.len() / 2, "{on}");
    let s = src.load(3).unwrap();
    assert_eq!(zeros(&s.gt_depth), 434_347, "000000153: invalid GT stored as 0");
    assert!(ClearGraspReal::open(&shared().join("cleargrasp-sample"), KnownNovel::Novel).is_err(), "no real-test");
}

#[test]
fn cleargrasp_synthetic_known() {
    let src = ClearGraspSynthetic::open(&shared().join("cleargrasp-sample"), SyntheticSplit::Known).unwrap();
    assert_eq!(src.len(), 3);
    let s = src.load(0).unwrap();
    assert_eq!((s.width, s.height), (1920, 1080));
    assert!((s.intrinsics.fx - 1386.42).abs() < 0.05 && (s.intrinsics.fy - 1386.42).abs() < 0.5, "{:?}", s.intrinsics);
    assert_eq!((s.intrinsics.cx, s.intrinsics.cy), (960.0, 540.0));
    assert_eq!(zeros(&s.gt_depth), 0);
    for ((&raw, &gt), &m) in s.raw_depth.iter().zip(&s.gt_depth).zip(&s.mask) {
        assert_eq!(raw, if m { 0.0 } else { gt }, "raw = GT × (1 − mask)");
    }
}

#[test]
fn transcg_reader_on_the_collector_sample() {
    let dir = tempfile::tempdir().unwrap();
    transcg_layout(dir.path());
    let src = TransCg::open(dir.path(), TrainTest::Test, &[TransCgCamera::D435]).unwrap();
    assert_eq!((src.len(), src.id(0).as_str()), (1, "transcg/scene0/0/d435"));
    let s = src.load(0).unwrap();
    assert_eq!((s.width, s.height), (1280, 720));
    let max = |v: &[f32]| v.iter().copied().fold(0.0, f32::max);
    assert!((max(&s.raw_depth) - 0.590).abs() < 1e-6 && (max(&s.gt_depth) - 0.582).abs() < 1e-6, "millimetres");
    assert!((s.intrinsics.fx - 927.17).abs() < 0.01 && (s.intrinsics.cy - 349.62).abs() < 0.01);
    assert!(s.mask.iter().any(|&m| m));
    assert!(TransCg::open(dir.path(), TrainTest::Train, &[TransCgCamera::D435]).is_err(), "empty train list");

    // The L515 view is listed but has no GT in this sample: a clear error naming the file.
    let both = TransCg::open(dir.path(), TrainTest::Test, &TransCgCamera::ALL).unwrap();
    assert_eq!(both.len(), 2);
    let missing = dir.path().join("scene0/0/depth2-gt.png");
    let msg = names_file(both.load(1).unwrap_err(), &missing, "missing GT");
    assert!(msg.contains("missing"), "{msg}");
}

#[test]
fn transcg_metadata_with_a_missing_key_names_file_and_key() {
    let dir = tempfile::tempdir().unwrap();
    transcg_layout(dir.path());
    let scene_meta = dir.path().join("scene0/metadata.json");
    std::fs::write(&scene_meta, r#"{"type": "cluttered", "L515_valid_perspective_list": []}"#).unwrap();
    let err = TransCg::open(dir.path(), TrainTest::Test, &[TransCgCamera::D435]).err().unwrap();
    let msg = names_file(err, &scene_meta, "scene metadata");
    assert!(msg.contains("D435_valid_perspective_list"), "{msg}");
    let root_meta = dir.path().join("metadata.json");
    std::fs::write(&root_meta, r#"{"train": [1]}"#).unwrap();
    let msg = names_file(TransCg::open(dir.path(), TrainTest::Test, &[]).err().unwrap(), &root_meta, "root");
    assert!(msg.contains("`test`"), "{msg}");
}

#[test]
fn synthetic_scenes_round_trip_through_the_transcg_reader() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = SceneConfig { width: 64, height: 48, ..Default::default() };
    let opts = WriteOptions { scenes: 5, seed: 3, preview: true };
    write_transcg(dir.path(), &cfg, &opts).unwrap();
    assert!(dir.path().join("preview/scene1.png").exists());
    let train = TransCg::open(dir.path(), TrainTest::Train, &TransCgCamera::ALL).unwrap();
    let test = TransCg::open(dir.path(), TrainTest::Test, &TransCgCamera::ALL).unwrap();
    assert_eq!((train.len(), test.len()), (4, 1));
    let read = test.load(0).unwrap();
    let made = generate(&cfg, 3, 4).validated().unwrap();
    assert_eq!(read.mask, made.mask);
    for (a, b) in read.gt_depth.iter().zip(&made.gt_depth).chain(read.raw_depth.iter().zip(&made.raw_depth)) {
        assert!((a - b).abs() <= 0.0005 + 1e-6, "depth is stored in whole millimetres: {a} vs {b}");
    }
    for (a, b) in read.rgb.iter().zip(&made.rgb) {
        assert!((a - b).abs() <= 0.5 / 255.0 + 1e-6);
    }
    let k = made.intrinsics;
    assert!((read.intrinsics.fx - k.fx).abs() < 1e-4 && (read.intrinsics.cy - k.cy).abs() < 1e-4);

    // Same seed, same bytes.
    let again = tempfile::tempdir().unwrap();
    write_transcg(again.path(), &cfg, &opts).unwrap();
    for rel in [
        "metadata.json",
        "scene2/metadata.json",
        "scene2/0/rgb1.png",
        "scene2/0/depth1.png",
        "scene5/0/depth1-gt-mask.png",
    ] {
        let a = std::fs::read(dir.path().join(rel)).unwrap();
        assert_eq!(a, std::fs::read(again.path().join(rel)).unwrap(), "{rel} differs between runs");
    }
}

/// gaa-synth writes into an empty folder, or again over its own output of the same settings;
/// a folder with anything else is refused and left as it was.
#[test]
fn synthetic_scenes_never_replace_another_dataset() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = SceneConfig { width: 32, height: 24, ..Default::default() };
    let opts = WriteOptions { scenes: 2, seed: 5, preview: false };
    let root = dir.path().join("synth");
    write_transcg(&root, &cfg, &opts).unwrap();
    let before = std::fs::read(root.join("metadata.json")).unwrap();
    write_transcg(&root, &cfg, &opts).unwrap();
    assert_eq!(std::fs::read(root.join("metadata.json")).unwrap(), before, "the same settings again");
    for other in [WriteOptions { seed: 6, ..opts.clone() }, WriteOptions { scenes: 3, ..opts.clone() }] {
        let e = write_transcg(&root, &cfg, &other).unwrap_err().to_string();
        assert!(e.contains("synth") && e.contains("other settings"), "{e}");
    }
    let wider = SceneConfig { width: 40, ..cfg.clone() };
    assert!(write_transcg(&root, &wider, &opts).unwrap_err().to_string().contains("other settings"));
    assert_eq!(std::fs::read(root.join("metadata.json")).unwrap(), before);
    assert!(!root.join("scene3").exists());
    // Another dataset's folder (a TransCG root of its own), and a folder with a stray file.
    let transcg = dir.path().join("transcg");
    std::fs::create_dir(&transcg).unwrap();
    std::fs::write(transcg.join("metadata.json"), r#"{"total_scenes": 130}"#).unwrap();
    let e = write_transcg(&transcg, &cfg, &opts).unwrap_err().to_string();
    assert!(e.contains("not a gaa-synth output"), "{e}");
    assert_eq!(std::fs::read_to_string(transcg.join("metadata.json")).unwrap(), r#"{"total_scenes": 130}"#);
    let stray = dir.path().join("stray");
    std::fs::create_dir(&stray).unwrap();
    std::fs::write(stray.join("notes.txt"), "mine").unwrap();
    assert!(write_transcg(&stray, &cfg, &opts).is_err());
    assert_eq!(std::fs::read_dir(&stray).unwrap().count(), 1);
}

/// A gaa-synth run cut short (its top-level `metadata.json` is written last) is finished by a
/// rerun with the same arguments, byte for byte as an uninterrupted run; a rerun with other
/// settings is refused as for a complete output; the scene count is bounded.
#[test]
fn an_interrupted_synthetic_output_is_finished_by_its_rerun() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = SceneConfig { width: 32, height: 24, ..Default::default() };
    let opts = WriteOptions { scenes: 3, seed: 5, preview: false };
    let whole = dir.path().join("whole");
    write_transcg(&whole, &cfg, &opts).unwrap();
    // The state a kill leaves: the marker and some scenes, no metadata.json.
    let cut = dir.path().join("cut");
    write_transcg(&cut, &cfg, &opts).unwrap();
    std::fs::remove_file(cut.join("metadata.json")).unwrap();
    std::fs::remove_dir_all(cut.join("scene3")).unwrap();
    assert!(cut.join(data::synthetic::PARTIAL_MARKER).is_file());
    let e = write_transcg(&cut, &cfg, &WriteOptions { seed: 6, ..opts.clone() }).unwrap_err().to_string();
    assert!(e.contains("cut short") && e.contains("other settings"), "{e}");
    write_transcg(&cut, &cfg, &opts).unwrap();
    for rel in ["metadata.json", "scene3/metadata.json", "scene3/0/depth1.png", "scene1/0/rgb1.png"] {
        let a = std::fs::read(whole.join(rel)).unwrap();
        assert_eq!(a, std::fs::read(cut.join(rel)).unwrap(), "{rel} differs from the uninterrupted run's");
    }
    // More scenes than 32-bit ids (or a sane dataset) allow is an error naming the argument.
    let many = WriteOptions { scenes: data::synthetic::MAX_SCENES + 1, ..opts.clone() };
    let e = write_transcg(&dir.path().join("many"), &cfg, &many).unwrap_err().to_string();
    assert!(e.contains("--scenes") && e.contains("1000000"), "{e}");
    assert!(!dir.path().join("many").exists());
}

/// Writes a 3-channel float EXR with the same depth in R, G, B (as DREDS and ClearGrasp do).
fn write_depth_exr(path: &Path, w: usize, h: usize, depth: &[f32]) {
    use exr::prelude::*;
    let img = Image::from_channels(
        (w, h),
        SpecificChannels::rgb(|p: Vec2<usize>| {
            let z = depth[p.y() * w + p.x()];
            (z, z, z)
        }),
    );
    img.write().to_file(path).unwrap();
}

fn std_fixture(dir: &Path) -> std::path::PathBuf {
    let (w, h) = (64, 36);
    let scene = dir.join("STD-CatKnown/scene_a");
    std::fs::create_dir_all(&scene).unwrap();
    // Instance ids: 1 (left third), 2 (middle), 3 (right); background 0 in the top rows.
    let label = |x: usize, y: usize| if y < 6 { 0u8 } else { (1 + 3 * x / w) as u8 };
    let labels: Vec<u8> = (0..w * h).map(|i| label(i % w, i / w)).collect();
    image::GrayImage::from_raw(w as u32, h as u32, labels).unwrap().save(scene.join("0000_mask.png")).unwrap();
    image::RgbImage::from_pixel(w as u32, h as u32, image::Rgb([10, 200, 30]))
        .save(scene.join("0000_color.png"))
        .unwrap();
    let gt: Vec<f32> = (0..w * h).map(|i| 0.5 + (i % w) as f32 * 0.01).collect();
    let raw: Vec<f32> = gt.iter().enumerate().map(|(i, &z)| if i % w < w / 3 { -0.001 } else { z }).collect();
    write_depth_exr(&scene.join("0000_gt_depth.exr"), w, h, &gt);
    write_depth_exr(&scene.join("0000_depth_415.exr"), w, h, &raw);
    let meta = "1 5 bottle_1 bottle 1.0 2 1 0 0 0 0 0 0.5\n2 3 mug_2 mug 1.0 1 1 0 0 0 0.1 0 0.5\n3 0 can_3 can 1.0 3 1 0 0 0 0.2 0 0.5\n";
    std::fs::write(scene.join("0000_meta.txt"), meta).unwrap();
    scene
}

#[test]
fn std_reader_on_a_fixture() {
    let dir = tempfile::tempdir().unwrap();
    std_fixture(dir.path());
    let src = StdDataset::open(dir.path(), KnownNovel::Known).unwrap();
    assert_eq!((src.len(), src.id(0).as_str()), (1, "std/known/scene_a/0000"));
    let s = src.load(0).unwrap();
    let w = 64;
    for y in [0, 10, 35] {
        for x in [0, 30, 63] {
            let want = y >= 6 && (x < w / 3 || x > 2 * w / 3);
            assert_eq!(s.mask[y * w + x], want, "({x},{y}): materials 2 and 3 form the mask, 1 does not");
        }
    }
    assert_eq!(s.raw_depth[10 * w], 0.0, "invalid sensor depth (−0.001) becomes 0");
    assert!((s.gt_depth[10 * w + 5] - 0.55).abs() < 1e-6);
    assert!((s.intrinsics.fx - 918.2952 * 64.0 / 1280.0).abs() < 1e-3);
    assert!((s.intrinsics.fy - 917.54395 * 36.0 / 720.0).abs() < 1e-3);
    assert_eq!((s.intrinsics.cx, s.intrinsics.cy), (31.5, 17.5));
    assert_eq!((s.rgb[0], s.rgb[1]), (10.0 / 255.0, 200.0 / 255.0));
}

#[test]
fn std_depth_of_the_wrong_size_is_an_error_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let scene = std_fixture(dir.path());
    let gt = scene.join("0000_gt_depth.exr");
    write_depth_exr(&gt, 32, 18, &vec![0.5; 32 * 18]);
    let src = StdDataset::open(dir.path(), KnownNovel::Known).unwrap();
    let msg = names_file(src.load(0).unwrap_err(), &gt, "wrong size");
    assert!(msg.contains("32×18") && msg.contains("64×36"), "{msg}");
    std::fs::write(scene.join("0000_meta.txt"), "1 5 bottle\n").unwrap();
    write_depth_exr(&gt, 64, 36, &vec![0.5; 64 * 36]);
    let msg = names_file(src.load(0).unwrap_err(), &scene.join("0000_meta.txt"), "short meta line");
    assert!(msg.contains("line 1"), "{msg}");
}

/// A ClearGrasp real layout of links to the genuine files, one of them replaced.
fn cleargrasp_copy(dir: &Path) -> std::path::PathBuf {
    let cam = dir.join("real-val/d435");
    for entry in std::fs::read_dir(cg_real("")).unwrap() {
        let p = entry.unwrap().path();
        link(&p, &cam.join(p.file_name().unwrap()));
    }
    cam
}

#[test]
fn cleargrasp_broken_files_name_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let cam = cleargrasp_copy(dir.path());
    let yaml = cam.join("camera_intrinsics.yaml");
    std::fs::remove_file(&yaml).unwrap();
    std::fs::write(&yaml, "xres: 1280\nyres: 720\nfy: 921\ncx: 642\ncy: 359\n").unwrap();
    let msg = names_file(ClearGraspReal::open(dir.path(), KnownNovel::Known).err().unwrap(), &yaml, "no fx");
    assert!(msg.contains("fx"), "{msg}");
    std::fs::remove_file(&yaml).unwrap();
    link(&cg_real("camera_intrinsics.yaml"), &yaml);

    let src = ClearGraspReal::open(dir.path(), KnownNovel::Known).unwrap();
    let exr = cam.join("000000123-opaque-depth-img.exr");
    let bytes = std::fs::read(&exr).unwrap();
    std::fs::remove_file(&exr).unwrap();
    std::fs::write(&exr, &bytes[..bytes.len() / 2]).unwrap();
    names_file(src.load(1).unwrap_err(), &exr, "truncated EXR");

    let jpg = cam.join("000000130-transparent-rgb-img.jpg");
    std::fs::remove_file(&jpg).unwrap();
    std::fs::write(&jpg, b"GIF89a, not a JPEG at all").unwrap();
    names_file(src.load(2).unwrap_err(), &jpg, "not a JPEG");

    let png = cam.join("000000153-mask.png");
    let bytes = std::fs::read(&png).unwrap();
    std::fs::remove_file(&png).unwrap();
    let mut corrupt = bytes.clone();
    for b in corrupt.iter_mut().skip(60).take(200) {
        *b ^= 0x5a;
    }
    std::fs::write(&png, &corrupt).unwrap();
    names_file(src.load(3).unwrap_err(), &png, "corrupt PNG");
    assert!(src.load(0).is_ok(), "the intact sample still loads");
}

#[test]
fn config_entries_open_readers_and_reject_unknown_keys() {
    let root = shared().join("cleargrasp-sample");
    let text = format!(
        "[[data]]\nkind = \"clear_grasp_real\"\nroot = {:?}\nsplit = \"known\"\n\n[[data]]\nkind = \"synthetic\"\nscenes = 3\nseed = 1\nscene = {{ width = 32, height = 24 }}\n",
        root.display().to_string()
    );
    #[derive(serde::Deserialize)]
    struct File {
        data: Vec<SourceConfig>,
    }
    let f: File = toml::from_str(&text).unwrap();
    let src = data::open_all(&f.data).unwrap();
    assert_eq!(src.len(), 7);
    assert_eq!(src.load(6).unwrap().width, 32);
    let bad = "kind = \"std\"\nroot = \"/x\"\nsplit = \"known\"\nsplitt = 1\n";
    let e = toml::from_str::<SourceConfig>(bad).unwrap_err().to_string();
    assert!(e.contains("splitt"), "{e}");
    let e = toml::from_str::<SourceConfig>("kind = \"std\"\nroot = \"/x\"\nsplit = \"val\"\n").unwrap_err().to_string();
    assert!(e.contains("val"), "{e}");
}

#[cfg(feature = "ood")]
mod ood {
    use super::*;
    use common::write_h5;
    use data::datasets::ood::Ood;

    #[test]
    fn ood_reader_on_fixtures() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(dir.path().join("20200904")).unwrap();
        for (i, z) in [0.8f32, 0.9, 1.0, 1.1].iter().enumerate() {
            write_h5(&dir.path().join(format!("20200904/{i}.h5")), 8, 6, *z);
        }
        let train = Ood::open(dir.path(), TrainTest::Train, 0.75).unwrap();
        let test = Ood::open(dir.path(), TrainTest::Test, 0.75).unwrap();
        assert_eq!((train.len(), test.len()), (3, 1));
        assert_eq!(test.id(0), "ood/20200904/3");
        let s = test.load(0).unwrap();
        assert_eq!((s.width, s.height), (8, 6));
        assert!((s.gt_depth[5] - 1.1).abs() < 1e-5, "0.01 / (1/110 + 1e-8) m");
        assert!(s.mask[0] && !s.mask[7], "class 2 on the left half");
        assert_eq!((s.raw_depth[0], s.raw_depth[7]), (0.0, s.gt_depth[7]), "raw = GT × (1 − mask)");
        assert_eq!((s.intrinsics.fx, s.intrinsics.fy, s.intrinsics.cx, s.intrinsics.cy), (4.0, 4.0, 4.0, 3.0));
        assert_eq!(s.rgb[4], 4.0 / 255.0);

        let bad = dir.path().join("20200904/3.h5");
        std::fs::write(&bad, b"not an HDF5 file").unwrap();
        names_file(test.load(0).unwrap_err(), &bad, "corrupt HDF5");
    }
}
