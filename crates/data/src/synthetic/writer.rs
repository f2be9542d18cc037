//! Writes synthetic scenes in the TransCG layout (docs/datasets.md, "TransCG"), so the TransCG reader is
//! exercised on them: `metadata.json`, `camera_intrinsics/*.npy`, and per scene
//! `scene{N}/metadata.json` and `scene{N}/0/{rgb1,depth1,depth1-gt,depth1-gt-mask}.png`
//! (camera 1, D435 units: depth in millimetres). Every file is written atomically.

use std::io::Write;
use std::path::Path;

use image::{GrayImage, ImageFormat, RgbImage};
use rayon::prelude::*;
use serde_json::{Value, json};

use super::{SceneConfig, generate};
use crate::datasets::transcg::TransCgCamera;
use crate::error::DataError;
use crate::io::atomic::{write_atomic, write_bytes_atomic};
use crate::io::decode::file_error;
use crate::io::encode::{write_depth_png, write_intrinsics_npy};
use crate::sample::Sample;
use crate::vis::colour::{Tile, depth_range, save_panel};

#[derive(Clone, Debug)]
pub struct WriteOptions {
    pub scenes: usize,
    pub seed: u64,
    /// Also write `preview/scene{N}.png`: RGB | raw | GT | mask.
    pub preview: bool,
}

/// The scene ids (1-based, as TransCG) of the train and test lists: the last fifth (at least
/// one scene) is the test split; a single scene is in both.
pub fn split_scenes(n: usize) -> (Vec<u32>, Vec<u32>) {
    let ids: Vec<u32> = (1..=n as u32).collect();
    if n < 2 {
        return (ids.clone(), ids);
    }
    let test = (n / 5).max(1);
    (ids[..n - test].to_vec(), ids[n - test..].to_vec())
}

fn write_png(
    path: &Path,
    encode: impl FnOnce(&mut std::io::Cursor<Vec<u8>>) -> image::ImageResult<()>,
) -> Result<(), DataError> {
    let mut buf = std::io::Cursor::new(Vec::new());
    encode(&mut buf).map_err(|e| file_error(path, e))?;
    write_bytes_atomic(path, buf.get_ref())
}

fn depth_png(path: &Path, s: &Sample, depth: &[f32], metres_per_unit: f32) -> Result<(), DataError> {
    write_depth_png(path, depth, s.width, s.height, metres_per_unit)
}

fn write_scene(root: &Path, scene_id: u32, s: &Sample, split: &str, preview: bool) -> Result<(), DataError> {
    let cam = TransCgCamera::D435;
    let c = cam.number();
    let dir = root.join(format!("scene{scene_id}"));
    let view = dir.join("0");
    let rgb8: Vec<u8> = s.rgb.iter().map(|&v| (v.clamp(0.0, 1.0) * 255.0).round() as u8).collect();
    let rgb = RgbImage::from_raw(s.width as u32, s.height as u32, rgb8).expect("W×H×3 values");
    write_png(&view.join(format!("rgb{c}.png")), |w| rgb.write_to(w, ImageFormat::Png))?;
    depth_png(&view.join(format!("depth{c}.png")), s, &s.raw_depth, cam.metres_per_unit())?;
    depth_png(&view.join(format!("depth{c}-gt.png")), s, &s.gt_depth, cam.metres_per_unit())?;
    let mask: Vec<u8> = s.mask.iter().map(|&m| if m { 255 } else { 0 }).collect();
    let mask = GrayImage::from_raw(s.width as u32, s.height as u32, mask).expect("W×H values");
    write_png(&view.join(format!("depth{c}-gt-mask.png")), |w| mask.write_to(w, ImageFormat::Png))?;
    let meta = json!({
        "type": "cluttered",
        "split": split,
        "model_list": [],
        "D435_valid_perspective_num": 1,
        "D435_valid_perspective_list": [0],
        "L515_valid_perspective_num": 0,
        "L515_valid_perspective_list": [],
        "generator": { "name": "gaa-synth", "sample": s.id },
    });
    write_bytes_atomic(&dir.join("metadata.json"), serde_json::to_string_pretty(&meta).unwrap().as_bytes())?;
    if preview {
        let (lo, hi) = depth_range(&s.gt_depth);
        let tiles = [
            Tile::rgb(&s.rgb, s.width, s.height),
            Tile::depth(&s.raw_depth, s.width, s.height, lo, hi),
            Tile::depth(&s.gt_depth, s.width, s.height, lo, hi),
            Tile::mask(&s.mask, s.width, s.height),
        ];
        save_panel(&tiles, &root.join("preview").join(format!("scene{scene_id}.png")))?;
    }
    Ok(())
}

/// Written first into the output folder, before any scene: it marks the folder as gaa-synth's
/// (with the settings), so that a run cut short is recognised by its rerun, which finishes it.
/// The top-level `metadata.json`, written last, says the output is complete.
pub const PARTIAL_MARKER: &str = ".gaa-synth.json";

/// The generator settings an output folder records, in `metadata.json` and [`PARTIAL_MARKER`].
fn generator(cfg: &SceneConfig, opts: &WriteOptions) -> Value {
    json!({ "name": "gaa-synth", "seed": opts.seed, "config": cfg })
}

/// `root` must be missing, empty, or an output of gaa-synth with the same settings, complete
/// (its `metadata.json` names `gaa-synth` with the same seed, scene settings and scene count)
/// or cut short (its [`PARTIAL_MARKER`] says so): writing again gives the same bytes, and
/// finishes a partial output. A folder holding anything else — another dataset, scenes of
/// other settings, a stray file — is refused, never merged into or replaced.
fn check_target(root: &Path, cfg: &SceneConfig, opts: &WriteOptions) -> Result<(), DataError> {
    let mut entries = match std::fs::read_dir(root) {
        Ok(entries) => entries,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(file_error(root, e)),
    };
    if entries.next().is_none() {
        return Ok(());
    }
    let refuse = |why: String| {
        Err(file_error(
            root,
            format!(
                "{why}; gaa-synth writes only into an empty folder or over its own output of the same \
                 settings (choose another --out, or remove this folder)"
            ),
        ))
    };
    let read =
        |name: &str| std::fs::read_to_string(root.join(name)).ok().and_then(|t| serde_json::from_str::<Value>(&t).ok());
    let ours = |m: &Value| m["generator"]["name"] == "gaa-synth";
    let (meta, state) = match (read("metadata.json").filter(ours), read(PARTIAL_MARKER).filter(ours)) {
        (Some(meta), _) => (meta, "complete"),
        (None, Some(marker)) => (marker, "cut short"),
        (None, None) => {
            return refuse("is not empty and is not a gaa-synth output (no gaa-synth metadata.json)".into());
        }
    };
    let same = meta["generator"] == generator(cfg, opts) && meta["total_scenes"] == json!(opts.scenes);
    if !same {
        return refuse(format!(
            "holds a gaa-synth output ({state}) of other settings ({} scenes, seed {})",
            meta["total_scenes"], meta["generator"]["seed"]
        ));
    }
    Ok(())
}

/// Renders and writes `opts.scenes` scenes under `root` (created if needed; see
/// [`check_target`] for what an existing folder may hold).
pub fn write_transcg(root: &Path, cfg: &SceneConfig, opts: &WriteOptions) -> Result<(), DataError> {
    write_transcg_reporting(root, cfg, opts, &|| {})
}

/// As [`write_transcg`], calling `scene_done` (from the rendering threads) after each scene is
/// written: how `gaa-synth` moves its progress bar.
pub fn write_transcg_reporting(
    root: &Path,
    cfg: &SceneConfig,
    opts: &WriteOptions,
    scene_done: &(dyn Fn() + Send + Sync),
) -> Result<(), DataError> {
    cfg.validate()?;
    super::check_scene_count("--scenes", opts.scenes)?;
    check_target(root, cfg, opts)?;
    let marker = json!({ "total_scenes": opts.scenes, "generator": generator(cfg, opts) });
    let marker = serde_json::to_string_pretty(&marker).expect("JSON of plain values");
    std::fs::create_dir_all(root).map_err(|e| file_error(root, format!("cannot create the folder: {e}")))?;
    write_atomic(&root.join(PARTIAL_MARKER), |w| w.write_all(marker.as_bytes()))?;
    let (train, test) = split_scenes(opts.scenes);
    let k = cfg.intrinsics();
    for cam in TransCgCamera::ALL {
        write_intrinsics_npy(&root.join("camera_intrinsics").join(cam.intrinsics_file()), &k)?;
    }
    (0..opts.scenes).into_par_iter().try_for_each(|i| {
        let id = i as u32 + 1;
        let split = if test.contains(&id) && !train.contains(&id) { "test" } else { "train" };
        let s = generate(cfg, opts.seed, i);
        write_scene(root, id, &s, split, opts.preview)?;
        scene_done();
        Ok::<(), DataError>(())
    })?;
    let meta = json!({
        "total_scenes": opts.scenes,
        "perspective_num": 1,
        "total_samples": opts.scenes,
        "D435_samples": opts.scenes,
        "L515_samples": 0,
        "train": train,
        "test": test,
        "generator": generator(cfg, opts),
    });
    let text = serde_json::to_string_pretty(&meta).expect("JSON of plain values");
    write_atomic(&root.join("metadata.json"), |w| w.write_all(text.as_bytes()))
}
