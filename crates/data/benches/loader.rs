//! Loader throughput: samples per second through read + preprocess (320×240) + batch
//! (2,048 points), for each reader on the genuine sample files and on synthetic scenes, with
//! 0, 1 and 2 loader worker threads, in one run.
//!
//! `cargo bench -p data --bench loader` (set `GAA_SHARED_DATA` if `../shared/data` is
//! elsewhere). Ratios between rows are meaningful; absolute rates depend on the machine.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use burn::data::dataloader::DataLoaderBuilder;
use burn::tensor::Device;
use data::datasets::{
    ClearGraspReal, ClearGraspSynthetic, KnownNovel, SyntheticSplit, TrainTest, TransCg, TransCgCamera,
};
use data::synthetic::{SceneConfig, SyntheticScenes, WriteOptions, write_transcg};
use data::{DepthBatcher, DepthDataset, PreprocessConfig, SampleSource};

fn shared() -> PathBuf {
    std::env::var_os("GAA_SHARED_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data"))
}

/// TransCG layout around the collector's D435 perspective (mask = where GT and raw differ).
fn transcg_layout(dir: &Path) {
    let src = shared().join("transcg-sample");
    let view = dir.join("scene0/0");
    std::fs::create_dir_all(&view).unwrap();
    std::fs::create_dir_all(dir.join("camera_intrinsics")).unwrap();
    for f in ["rgb1.png", "depth1.png", "depth1-gt.png"] {
        std::fs::copy(src.join("scene0/0").join(f), view.join(f)).unwrap();
    }
    std::fs::copy(
        src.join("camera_intrinsics/1-camIntrinsics-D435.npy"),
        dir.join("camera_intrinsics/1-camIntrinsics-D435.npy"),
    )
    .unwrap();
    let raw = data::io::decode::read_png_depth(&view.join("depth1.png"), 1.0).unwrap();
    let gt = data::io::decode::read_png_depth(&view.join("depth1-gt.png"), 1.0).unwrap();
    let mask: Vec<u8> = raw.data.iter().zip(&gt.data).map(|(r, g)| if r != g { 255 } else { 0 }).collect();
    image::GrayImage::from_raw(1280, 720, mask).unwrap().save(view.join("depth1-gt-mask.png")).unwrap();
    std::fs::write(dir.join("metadata.json"), r#"{"train": [], "test": [0]}"#).unwrap();
    std::fs::write(
        dir.join("scene0/metadata.json"),
        r#"{"type": "cluttered", "D435_valid_perspective_list": [0], "L515_valid_perspective_list": []}"#,
    )
    .unwrap();
}

/// Samples per second over `passes` passes of the source with `workers` loader threads.
fn rate(source: &Arc<dyn SampleSource>, workers: usize, passes: usize) -> f64 {
    let dataset = DepthDataset::new(source.clone(), PreprocessConfig::default()).unwrap();
    let loader = DataLoaderBuilder::new(DepthBatcher::default())
        .batch_size(4)
        .num_workers(workers)
        .set_device(Device::flex())
        .build(dataset);
    let start = Instant::now();
    let mut n = 0;
    for _ in 0..passes {
        for batch in loader.iter() {
            n += batch.unwrap().ids.len();
        }
    }
    n as f64 / start.elapsed().as_secs_f64()
}

fn main() {
    let tmp = tempfile::tempdir().unwrap();
    transcg_layout(&tmp.path().join("transcg"));
    let synth_dir = tmp.path().join("synthetic");
    let cfg = SceneConfig { width: 640, height: 480, ..Default::default() };
    write_transcg(&synth_dir, &cfg, &WriteOptions { scenes: 8, seed: 0, preview: false }).unwrap();
    let cg = shared().join("cleargrasp-sample");
    let sources: Vec<(&str, Arc<dyn SampleSource>)> = vec![
        ("ClearGrasp real 1280×720 (4)", Arc::new(ClearGraspReal::open(&cg, KnownNovel::Known).unwrap())),
        (
            "ClearGrasp synthetic 1920×1080 (3)",
            Arc::new(ClearGraspSynthetic::open(&cg, SyntheticSplit::Known).unwrap()),
        ),
        (
            "TransCG D435 1280×720 (1)",
            Arc::new(TransCg::open(&tmp.path().join("transcg"), TrainTest::Test, &[TransCgCamera::D435]).unwrap()),
        ),
        (
            "gaa-synth on disk 640×480 (8)",
            Arc::new(TransCg::open(&synth_dir, TrainTest::Train, &[TransCgCamera::D435]).unwrap()),
        ),
        ("synthetic in memory 320×240 (8)", Arc::new(SyntheticScenes::new(SceneConfig::default(), 8, 0))),
    ];
    println!("samples/s through read + preprocess to 320×240 + batch (B = 4, N = 2048 points)");
    println!("{:<38} {:>10} {:>10} {:>10} {:>8}", "reader (samples)", "0 workers", "1 worker", "2 workers", "2w / 0w");
    for (name, src) in &sources {
        let passes = (16 / src.len()).max(2);
        rate(src, 0, 1); // warm the page cache
        let r: Vec<f64> = [0, 1, 2].iter().map(|&w| rate(src, w, passes)).collect();
        println!("{name:<38} {:>10.1} {:>10.1} {:>10.1} {:>8.2}", r[0], r[1], r[2], r[2] / r[0]);
    }
}
