//! The two panels users judge the model by: `gaa-eval`'s per image (RGB | raw | GT |
//! prediction | |error|) and `gaa-infer`'s per frame (RGB | raw | completed | confidence).
//! Depth tiles share one range, printed under them in metres.

use std::path::Path;

use super::canvas::label;
use super::colour::{Tile, depth_range};
use super::figure::{Bar, write_figure};
use crate::error::DataError;
use crate::sample::Sample;

/// The error tile's full scale: an error of 10 cm or more is drawn at the top of the map.
pub const ERROR_SCALE_M: f32 = 0.1;

/// The depth bar under tiles `first..=last`, labelled with the range in metres.
fn depth_bar(first: usize, last: usize, (lo, hi): (f32, f32)) -> Bar {
    Bar { first, last, low: format!("{} m", label(lo as f64)), high: format!("{} m", label(hi as f64)) }
}

/// RGB | raw | GT | prediction | |error| of one evaluated image (`pred` at the sample's size),
/// labelled, scaled up to a readable size, with the GT's depth range under the three depth
/// tiles and the error's 0–10 cm under its tile.
pub fn evaluation_panel(path: &Path, s: &Sample, pred: &[f32]) -> Result<(), DataError> {
    let (w, h) = (s.width, s.height);
    let (lo, hi) = depth_range(&s.gt_depth);
    let err: Vec<f32> = pred
        .iter()
        .zip(&s.gt_depth)
        .map(|(&p, &g)| if g > 0.0 { ((p - g).abs() / ERROR_SCALE_M).min(1.0) } else { 0.0 })
        .collect();
    let tiles = [
        Tile::rgb(&s.rgb, w, h),
        Tile::depth(&s.raw_depth, w, h, lo, hi),
        Tile::depth(&s.gt_depth, w, h, lo, hi),
        Tile::depth(pred, w, h, lo, hi),
        Tile::scalar(&err, w, h),
    ];
    let bars = [depth_bar(1, 3, (lo, hi)), Bar { first: 4, last: 4, low: "0".into(), high: "0.1 m".into() }];
    write_figure(path, &tiles, &["RGB", "raw", "GT", "prediction", "|error|"], &bars)
}

/// RGB | raw | completed | confidence of one completed frame (`depth` and `confidence` at the
/// frame's size), labelled, with the completion's depth range under the two depth tiles and
/// 0..1 under the confidence.
pub fn completion_panel(path: &Path, frame: &Sample, depth: &[f32], confidence: &[f32]) -> Result<(), DataError> {
    let (w, h) = (frame.width, frame.height);
    let (lo, hi) = depth_range(depth);
    let tiles = [
        Tile::rgb(&frame.rgb, w, h),
        Tile::depth(&frame.raw_depth, w, h, lo, hi),
        Tile::depth(depth, w, h, lo, hi),
        Tile::scalar(confidence, w, h),
    ];
    let bars = [depth_bar(1, 2, (lo, hi)), Bar { first: 3, last: 3, low: "0".into(), high: "1".into() }];
    write_figure(path, &tiles, &["RGB", "raw depth", "completed", "confidence"], &bars)
}
