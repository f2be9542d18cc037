//! Evaluation of saved predictions (any method's) or of the raw-depth baseline against a
//! dataset's ground truth, with the metric protocols of [`crate::metrics`]; writes
//! `metrics.json`, `per_image.csv`, `report.html` and picture panels.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use data::io::atomic::write_atomic;
use data::io::decode::{read_exr_depth, read_npy_depth, read_png_depth};
use data::vis::panels::evaluation_panel;
use data::{DataError, DepthDataset, PreprocessConfig, Sample, SampleSource, SourceConfig};
use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;

use crate::error::TrainError;
use crate::metrics::{
    EvalImage, ImageResult, Metrics, Protocol, average, evaluate_image, format_table, resize_nearest,
};
use crate::predict::Predictor;

/// Where the predicted depth of a sample comes from.
pub enum PredictionSource {
    /// The raw sensor depth itself (the baseline every method must beat).
    Raw,
    /// Files named after the sample ids under a folder, the first found of `<id>.npy` (`[H, W]`
    /// float, metres), `<id>.exr` (metres, channel R or the only channel) and `<id>.png` (16-bit,
    /// `depth_scale` metres a unit: 0.001 for millimetres).
    Folder { dir: PathBuf, depth_scale: f32 },
    /// A trained GAA-TSO model, run on batches of samples.
    Model(Box<Predictor>),
}

impl PredictionSource {
    /// Predictions for a chunk of samples.
    fn predict(&self, samples: &[Sample]) -> Result<Vec<Vec<f32>>, TrainError> {
        match self {
            Self::Raw => Ok(samples.iter().map(|s| s.raw_depth.clone()).collect()),
            Self::Folder { dir, depth_scale } => {
                samples.iter().map(|s| Ok(load_saved(dir, s, *depth_scale)?)).collect()
            }
            Self::Model(p) => Ok(p.predict(samples)?.into_iter().map(|p| p.depth).collect()),
        }
    }
}

/// A saved prediction of `s`, resized (nearest) to the sample's size.
fn load_saved(dir: &Path, s: &Sample, depth_scale: f32) -> Result<Vec<f32>, DataError> {
    let path = |ext: &str| dir.join(format!("{}.{ext}", s.id));
    let (npy, exr, png) = (path("npy"), path("exr"), path("png"));
    let raster = if npy.exists() {
        read_npy_depth(&npy)?
    } else if exr.exists() {
        read_exr_depth(&exr)?
    } else if png.exists() {
        read_png_depth(&png, depth_scale)?
    } else {
        let message = "missing: no prediction there, nor beside it as .npy or .exr".into();
        return Err(DataError::File { path: png, message });
    };
    Ok(resize_nearest(&raster.data, raster.size(), (s.width, s.height)))
}

/// Writes the prediction of `s` under `dir` as `<id>.png` (16-bit, millimetres) and `<id>.npy`
/// (float32, metres), the forms `--predictions` reads back.
fn save_prediction(dir: &Path, s: &Sample, pred: &[f32]) -> Result<(), DataError> {
    let path = |ext: &str| dir.join(format!("{}.{ext}", s.id));
    data::io::encode::write_depth_png(&path("png"), pred, s.width, s.height, 0.001)?;
    data::io::encode::write_depth_npy(&path("npy"), pred, s.width, s.height)
}

/// One split's results.
#[derive(Clone, Debug, Serialize)]
pub struct SplitReport {
    pub split: String,
    pub protocol: Protocol,
    /// Object-mask pixels with valid GT (the paper's numbers).
    pub masked: Metrics,
    pub masked_images: usize,
    /// Every valid GT pixel.
    pub all: Metrics,
    pub all_images: usize,
    pub images: Vec<ImageResult>,
}

/// Panels of the first `panels` images of each split go under `out/panels/<split>/`.
pub struct EvalOptions {
    pub protocol: Protocol,
    pub panels: usize,
    pub progress: bool,
    /// Samples per model batch.
    pub batch_size: usize,
    /// At most this many images per split (0 = all).
    pub max_images: usize,
    /// Checked before each batch: once set, the evaluation ends with
    /// [`TrainError::Stopped`] (training's validation, on Ctrl-C or SIGTERM).
    pub stop: Option<Arc<AtomicBool>>,
    /// Write every prediction under this folder, named by sample id (see [`save_prediction`]).
    pub save_predictions: Option<PathBuf>,
}

impl EvalOptions {
    /// The options of a plain evaluation: every image, 8 panels, a progress bar.
    pub fn new(protocol: Protocol) -> Self {
        Self { protocol, panels: 8, progress: true, batch_size: 4, max_images: 0, stop: None, save_predictions: None }
    }
}

/// Evaluates one split; its panels go under `panels/<split>/`.
pub fn evaluate_split(
    source: Arc<dyn SampleSource>,
    preprocess: &PreprocessConfig,
    predictions: &PredictionSource,
    opts: &EvalOptions,
    panels: &Path,
) -> Result<SplitReport, TrainError> {
    let split = source.name();
    let dataset = DepthDataset::new(source.clone(), preprocess.clone())?;
    let n = if opts.max_images > 0 { source.len().min(opts.max_images) } else { source.len() };
    let bar = if opts.progress { ProgressBar::new(n as u64) } else { ProgressBar::hidden() };
    bar.set_style(
        ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} images, {per_sec}")
            .expect("template")
            .progress_chars("=> "),
    );
    bar.set_message(split.clone());
    let mut images = Vec::with_capacity(n);
    let indices: Vec<usize> = (0..n).collect();
    for chunk in indices.chunks(opts.batch_size.max(1)) {
        if opts.stop.as_ref().is_some_and(|f| f.load(Ordering::SeqCst)) {
            return Err(TrainError::Stopped);
        }
        let samples = chunk.iter().map(|&i| dataset.sample(i)).collect::<Result<Vec<_>, _>>()?;
        let preds = predictions.predict(&samples)?;
        for ((&i, s), pred) in chunk.iter().zip(&samples).zip(&preds) {
            if let Some(dir) = &opts.save_predictions {
                save_prediction(dir, s, pred)?;
            }
            if i < opts.panels {
                let name = format!("{i:04}.png");
                evaluation_panel(&panels.join(split.replace('/', "_")).join(name), s, pred)?;
            }
            let img = EvalImage { width: s.width, height: s.height, pred, gt: &s.gt_depth, mask: &s.mask };
            images.push(evaluate_image(opts.protocol, s.id.clone(), &img));
            bar.inc(1);
        }
    }
    bar.finish_and_clear();
    let (masked, masked_images) = average(opts.protocol, images.iter().map(|r| r.masked));
    let (all, all_images) = average(opts.protocol, images.iter().map(|r| r.all));
    Ok(SplitReport { split, protocol: opts.protocol, masked, masked_images, all, all_images, images })
}

/// Opens the test splits of a config (listing each once; samples are read while evaluating).
pub fn open_tests(tests: &[SourceConfig]) -> Result<Vec<Arc<dyn SampleSource>>, TrainError> {
    if tests.is_empty() {
        return Err(DataError::config("data.test", "no test dataset in the config").into());
    }
    Ok(tests.iter().map(|t| t.open().map(Arc::from)).collect::<Result<_, DataError>>()?)
}

/// What [`evaluate`] writes under its output folder.
pub const REPORT_ENTRIES: [&str; 4] = ["metrics.json", "per_image.csv", "report.html", "panels"];

/// Checks `gaa-eval --out` before anything is computed: a folder holding an earlier report
/// (any of [`REPORT_ENTRIES`]) is refused unless `overwrite`; with it, the old `panels/` is
/// removed, so the new report does not mix with pictures of the old one (the two files are
/// replaced as they are written).
pub fn prepare_report_folder(out: &Path, overwrite: bool) -> Result<(), TrainError> {
    let existing: Vec<PathBuf> = REPORT_ENTRIES.iter().map(|e| out.join(e)).filter(|p| p.exists()).collect();
    let Some(first) = existing.first() else { return Ok(()) };
    if !overwrite {
        return Err(data::io::decode::file_error(
            first,
            "is part of an earlier report: pass --overwrite to replace it, or choose another --out",
        )
        .into());
    }
    let panels = out.join("panels");
    if panels.is_dir() {
        std::fs::remove_dir_all(&panels).map_err(|e| data::io::decode::file_error(&panels, e))?;
    }
    Ok(())
}

/// Evaluates every split, prints the table, writes `metrics.json`, `per_image.csv` and
/// `report.html` ([`crate::report_html`]).
pub fn evaluate(
    sources: &[Arc<dyn SampleSource>],
    preprocess: &PreprocessConfig,
    predictions: &PredictionSource,
    opts: &EvalOptions,
    out: &Path,
) -> Result<Vec<SplitReport>, TrainError> {
    let mut reports = Vec::new();
    for source in sources {
        reports.push(evaluate_split(source.clone(), preprocess, predictions, opts, &out.join("panels"))?);
    }
    let rows: Vec<(String, Metrics)> = reports.iter().map(|r| (r.split.clone(), r.masked)).collect();
    println!("object pixels ({:?} protocol):\n{}", opts.protocol, format_table(&rows));
    let rows: Vec<(String, Metrics)> = reports.iter().map(|r| (r.split.clone(), r.all)).collect();
    println!("all valid pixels:\n{}", format_table(&rows));
    let json = serde_json::to_string_pretty(&reports).expect("plain values");
    write_atomic(&out.join("metrics.json"), |w| w.write_all(json.as_bytes()))?;
    write_atomic(&out.join("per_image.csv"), |w| {
        writeln!(w, "split,id,region,rmse,rel,mae,delta_1.05,delta_1.10,delta_1.25")?;
        for r in &reports {
            for img in &r.images {
                for (region, m) in [("object", img.masked), ("all", img.all)] {
                    match m {
                        Some(m) => {
                            let v = m.values();
                            writeln!(
                                w,
                                "{},{},{region},{},{},{},{},{},{}",
                                r.split, img.id, v[0], v[1], v[2], v[3], v[4], v[5]
                            )?
                        }
                        None => writeln!(w, "{},{},{region},,,,,,", r.split, img.id)?,
                    }
                }
            }
        }
        Ok(())
    })?;
    crate::report_html::write_report(out, &reports, opts.panels)?;
    Ok(reports)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_set_stop_flag_ends_the_evaluation() {
        let cfg = data::synthetic::SceneConfig { width: 16, height: 12, ..Default::default() };
        let source: Arc<dyn SampleSource> = Arc::new(data::synthetic::SyntheticScenes::new(cfg, 3, 1));
        let pre = PreprocessConfig { width: 16, height: 12, ..Default::default() };
        let stop = Arc::new(AtomicBool::new(false));
        let opts =
            EvalOptions { panels: 0, progress: false, stop: Some(stop.clone()), ..EvalOptions::new(Protocol::Transcg) };
        let dir = tempfile::tempdir().unwrap();
        let r = evaluate_split(source.clone(), &pre, &PredictionSource::Raw, &opts, dir.path()).unwrap();
        assert_eq!(r.images.len(), 3);
        stop.store(true, Ordering::SeqCst);
        let e = evaluate_split(source, &pre, &PredictionSource::Raw, &opts, dir.path()).unwrap_err();
        assert!(matches!(e, TrainError::Stopped), "{e}");
    }

    #[test]
    fn an_earlier_report_is_kept_unless_overwrite() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path();
        prepare_report_folder(out, false).unwrap();
        std::fs::write(out.join("notes.txt"), "mine").unwrap();
        prepare_report_folder(out, false).expect("other files are not a report");
        std::fs::create_dir_all(out.join("panels/split")).unwrap();
        std::fs::write(out.join("panels/split/0000.png"), "old").unwrap();
        std::fs::write(out.join("metrics.json"), "{}").unwrap();
        let e = prepare_report_folder(out, false).unwrap_err().to_string();
        assert!(e.contains("metrics.json") && e.contains("--overwrite"), "{e}");
        assert!(out.join("panels/split/0000.png").is_file());
        prepare_report_folder(out, true).unwrap();
        assert!(!out.join("panels").exists(), "the old pictures go");
        assert!(out.join("notes.txt").is_file() && out.join("metrics.json").is_file());
    }
}
