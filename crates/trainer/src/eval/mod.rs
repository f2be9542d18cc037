//! Evaluation of saved predictions (any method's) or of the raw-depth baseline against a
//! dataset's ground truth, with the metric protocols of [`crate::metrics`]; writes
//! `metrics.json` ([`metrics_file`]), `per_image.csv`, `report.html` and picture panels; and
//! the paired comparison of two evaluations ([`compare`]).

pub mod compare;
pub mod compare_html;
pub mod metrics_file;
pub mod report_html;
mod split_report;

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use data::io::atomic::write_atomic;
use data::io::decode::{read_exr_depth, read_npy_depth, read_png_depth};
use data::vis::panels::evaluation_panel;
use data::{DataError, DepthDataset, PreprocessConfig, Sample, SampleSource, SourceConfig};
use indicatif::{ProgressBar, ProgressStyle};

use crate::error::TrainError;
use crate::metrics::{EvalImage, Metrics, Protocol, average, evaluate_image, format_table, resize_nearest};
use crate::predict::Predictor;
pub use metrics_file::{MetricsFile, Provenance};
pub use split_report::SplitReport;

/// Where the predicted depth of a sample comes from.
pub enum PredictionSource {
    /// The raw sensor depth itself (the baseline every method must beat).
    Raw,
    /// Files named after the sample ids under a folder, the first found of `<id>.npy` (`[H, W]`
    /// float, metres), `<id>.exr` (metres, channel R or the only channel) and `<id>.png` (16-bit,
    /// `depth_scale` metres a unit: 0.001 for millimetres). A prediction must have the
    /// evaluated size or the frame's own; another size is refused unless `resize`
    /// (`--resize-predictions`), which resizes it (nearest) to the evaluated size.
    Folder { dir: PathBuf, depth_scale: f32, resize: bool },
    /// A trained GAA-TSO model, run on batches of samples.
    Model(Box<Predictor>),
}

impl PredictionSource {
    /// Predictions for a chunk of samples; `frame_size(j)` is the native size of the frame of
    /// `samples[j]` (asked only of a saved prediction whose size is not the evaluated one).
    fn predict(
        &self,
        samples: &[Sample],
        frame_size: &dyn Fn(usize) -> Result<(usize, usize), DataError>,
    ) -> Result<Vec<Vec<f32>>, TrainError> {
        match self {
            Self::Raw => Ok(samples.iter().map(|s| s.raw_depth.clone()).collect()),
            Self::Folder { dir, depth_scale, resize } => samples
                .iter()
                .enumerate()
                .map(|(j, s)| Ok(load_saved(dir, s, *depth_scale, *resize, || frame_size(j))?))
                .collect(),
            Self::Model(p) => Ok(p.predict(samples)?.into_iter().map(|p| p.depth).collect()),
        }
    }
}

/// A saved prediction of `s`, resized (nearest) to the sample's size. Its size must be the
/// sample's (the evaluated size) or `frame_size()` (the frame's own), unless `resize`.
fn load_saved(
    dir: &Path,
    s: &Sample,
    depth_scale: f32,
    resize: bool,
    frame_size: impl FnOnce() -> Result<(usize, usize), DataError>,
) -> Result<Vec<f32>, DataError> {
    let path = |ext: &str| dir.join(format!("{}.{ext}", s.id));
    let (npy, exr, png) = (path("npy"), path("exr"), path("png"));
    let (raster, read) = if npy.exists() {
        (read_npy_depth(&npy)?, npy)
    } else if exr.exists() {
        (read_exr_depth(&exr)?, exr)
    } else if png.exists() {
        (read_png_depth(&png, depth_scale)?, png)
    } else {
        let stem = s.id.rsplit('/').next().unwrap_or(&s.id);
        let message = format!(
            "no prediction: none of {stem}.npy, {stem}.exr, {stem}.png is there. Predictions are named by \
             sample id under the folder (`<id>.npy|.exr|.png`, the id's slashes as folders){}",
            first_file_under(dir).map(|f| format!("; the folder holds e.g. {}", f.display())).unwrap_or_default()
        );
        return Err(DataError::File { path: dir.join(&s.id), message });
    };
    let (got, eval) = (raster.size(), (s.width, s.height));
    if got != eval && !resize {
        let frame = frame_size()?;
        if got != frame {
            return Err(data::io::decode::file_error(
                &read,
                format!(
                    "is {}×{}, but the frame is {}×{} and the evaluation runs at {}×{}: pass \
                     --resize-predictions to resize it (nearest) to {}×{}",
                    got.0, got.1, frame.0, frame.1, eval.0, eval.1, eval.0, eval.1
                ),
            ));
        }
    }
    Ok(resize_nearest(&raster.data, got, eval))
}

/// A file under `dir` (depth-first, the first name in order, at most 6 folders deep), to show
/// in the error of a prediction that is missing what layout the folder has.
fn first_file_under(dir: &Path) -> Option<PathBuf> {
    let mut at = dir.to_path_buf();
    for _ in 0..6 {
        let mut entries: Vec<PathBuf> = std::fs::read_dir(&at).ok()?.flatten().map(|e| e.path()).collect();
        entries.sort();
        if let Some(f) = entries.iter().find(|p| p.is_file()) {
            return Some(f.clone());
        }
        at = entries.into_iter().find(|p| p.is_dir())?;
    }
    None
}

/// Writes the prediction of `s` under `dir` as `<id>.png` (16-bit, millimetres) and `<id>.npy`
/// (float32, metres), the forms `--predictions` reads back.
fn save_prediction(dir: &Path, s: &Sample, pred: &[f32]) -> Result<(), DataError> {
    let path = |ext: &str| dir.join(format!("{}.{ext}", s.id));
    data::io::encode::write_depth_png(&path("png"), pred, s.width, s.height, 0.001)?;
    data::io::encode::write_depth_npy(&path("npy"), pred, s.width, s.height)
}

/// Panels of `panels` images of each split go under `out/panels/<split>/`: the worst by object
/// RMSE (`worst_panels`, `gaa-eval`'s), or the first (training's validation, which shows the
/// same images every epoch).
pub struct EvalOptions {
    pub protocol: Protocol,
    pub panels: usize,
    /// Panels of the worst images (by object RMSE, then all-pixel RMSE) instead of the first.
    pub worst_panels: bool,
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
        Self {
            protocol,
            panels: 8,
            worst_panels: true,
            progress: true,
            batch_size: 4,
            max_images: 0,
            stop: None,
            save_predictions: None,
        }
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
    // With `worst_panels`, the panel candidates so far: (score, index, sample, prediction).
    let mut worst: Vec<(f64, usize, Sample, Vec<f32>)> = Vec::new();
    let panel_dir = panels.join(split.replace('/', "_"));
    let mut drawn = Vec::new();
    let indices: Vec<usize> = (0..n).collect();
    for chunk in indices.chunks(opts.batch_size.max(1)) {
        if opts.stop.as_ref().is_some_and(|f| f.load(Ordering::SeqCst)) {
            return Err(TrainError::Stopped);
        }
        let samples = chunk.iter().map(|&i| dataset.sample(i)).collect::<Result<Vec<_>, _>>()?;
        let frame_size = |j: usize| source.load(chunk[j]).map(|f| (f.width, f.height));
        let preds = predictions.predict(&samples, &frame_size)?;
        for ((&i, s), pred) in chunk.iter().zip(&samples).zip(&preds) {
            if let Some(dir) = &opts.save_predictions {
                save_prediction(dir, s, pred)?;
            }
            if !opts.worst_panels && i < opts.panels {
                evaluation_panel(&panel_dir.join(format!("{i:04}.png")), s, pred)?;
                drawn.push(i);
            }
            let img = EvalImage { width: s.width, height: s.height, pred, gt: &s.gt_depth, mask: &s.mask };
            let result = evaluate_image(opts.protocol, s.id.clone(), &img);
            if opts.worst_panels && opts.panels > 0 {
                keep_worst(&mut worst, opts.panels, panel_score(&result), i, s, pred);
            }
            images.push(result);
            bar.inc(1);
        }
    }
    bar.finish_and_clear();
    worst.sort_by_key(|w| w.1);
    for (_, i, s, pred) in &worst {
        evaluation_panel(&panel_dir.join(format!("{i:04}.png")), s, pred)?;
        drawn.push(*i);
    }
    // Raw depth outside the model's range is zeroed; say how much, and warn when it is most.
    let drop = dataset.range_drop();
    match (drop.is_warning(), opts.progress) {
        (true, _) => eprintln!("warning: {}", drop.describe(&split, preprocess)),
        (false, true) => eprintln!("{}", drop.describe(&split, preprocess)),
        (false, false) => {}
    }
    let (masked, masked_images) = average(opts.protocol, images.iter().map(|r| r.masked));
    let (all, all_images) = average(opts.protocol, images.iter().map(|r| r.all));
    Ok(SplitReport { split, protocol: opts.protocol, masked, masked_images, all, all_images, images, panels: drawn })
}

/// How bad an image is, for choosing the panels: its object RMSE, else its all-pixel RMSE
/// (below any object score), else nothing to show.
fn panel_score(r: &crate::metrics::ImageResult) -> f64 {
    match (r.masked, r.all) {
        (Some(m), _) if m.rmse.is_finite() => 1e6 + m.rmse,
        (_, Some(a)) if a.rmse.is_finite() => a.rmse,
        _ => f64::NEG_INFINITY,
    }
}

/// Keeps the `n` highest-scoring images seen so far (ties: the earlier image).
fn keep_worst(
    worst: &mut Vec<(f64, usize, Sample, Vec<f32>)>,
    n: usize,
    score: f64,
    i: usize,
    s: &Sample,
    pred: &[f32],
) {
    if worst.len() < n {
        worst.push((score, i, s.clone(), pred.to_vec()));
        return;
    }
    let (least, at) =
        worst.iter().enumerate().map(|(k, w)| (w.0, k)).fold((f64::INFINITY, 0), |a, b| if b.0 < a.0 { b } else { a });
    if score > least {
        worst[at] = (score, i, s.clone(), pred.to_vec());
    }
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
/// What `gaa-eval --compare` writes under its output folder.
pub const COMPARE_ENTRIES: [&str; 2] = [compare::COMPARE_CSV, report_html::REPORT_FILE];

/// Checks `gaa-eval --out` before anything is computed: a folder holding an earlier report
/// (any of `entries`: [`REPORT_ENTRIES`] or [`COMPARE_ENTRIES`]) is refused unless `overwrite`.
/// Nothing is removed here: with `overwrite`, [`evaluate`] replaces the old report only once
/// the new one is complete, so an evaluation that fails (a typo in the config, a missing
/// prediction) leaves the old one whole.
pub fn prepare_report_folder(out: &Path, entries: &[&str], overwrite: bool) -> Result<(), TrainError> {
    let existing: Vec<PathBuf> = entries.iter().map(|e| out.join(e)).filter(|p| p.exists()).collect();
    let Some(first) = existing.first() else { return Ok(()) };
    if !overwrite {
        return Err(data::io::decode::file_error(
            first,
            "is part of an earlier report: pass --overwrite to replace it, or choose another --out",
        )
        .into());
    }
    Ok(())
}

/// Puts the finished `staged` panels folder in place of `out/panels`: the old folder is renamed
/// aside, the new one renamed in, the old one removed. Each rename is atomic, so `panels/` is
/// at every moment either the old report's or the new one's.
fn replace_panels(staged: tempfile::TempDir, out: &Path) -> Result<(), TrainError> {
    let panels = out.join("panels");
    let fail = |p: &Path, e: std::io::Error| TrainError::from(data::io::decode::file_error(p, e));
    let aside = if panels.exists() {
        let aside = data::io::atomic::staging_dir(out)?;
        let target = aside.path().join("old");
        std::fs::rename(&panels, &target).map_err(|e| fail(&panels, e))?;
        Some(aside)
    } else {
        None
    };
    let staged = staged.keep();
    std::fs::rename(&staged, &panels).map_err(|e| fail(&panels, e))?;
    data::io::atomic::sync_dir(out)?;
    // Dropping the folder aside removes the old pictures.
    drop(aside);
    Ok(())
}

/// Evaluates every split, prints the table, writes `metrics.json` (with `evaluated`, what was
/// scored), `per_image.csv` and `report.html` ([`crate::eval::report_html`]).
pub fn evaluate(
    sources: &[Arc<dyn SampleSource>],
    preprocess: &PreprocessConfig,
    predictions: &PredictionSource,
    opts: &EvalOptions,
    out: &Path,
    evaluated: &Provenance,
) -> Result<Vec<SplitReport>, TrainError> {
    // Panels are drawn into a staging folder beside the report and put in place at the end, so
    // a failed evaluation never leaves an earlier report's pictures removed or mixed with new ones.
    let staged = data::io::atomic::staging_dir(out)?;
    let mut reports = Vec::new();
    for source in sources {
        reports.push(evaluate_split(source.clone(), preprocess, predictions, opts, staged.path())?);
    }
    replace_panels(staged, out)?;
    let rows: Vec<(String, Metrics)> = reports.iter().map(|r| (r.split.clone(), r.masked)).collect();
    println!("object pixels ({:?} protocol):\n{}", opts.protocol, format_table(&rows));
    let rows: Vec<(String, Metrics)> = reports.iter().map(|r| (r.split.clone(), r.all)).collect();
    println!("all valid pixels:\n{}", format_table(&rows));
    let file = MetricsFile { evaluated: evaluated.clone(), splits: reports };
    file.write(out)?;
    write_per_image(out, &file.splits)?;
    crate::eval::report_html::write_report(out, evaluated, &file.splits)?;
    Ok(file.splits)
}

/// `per_image.csv`: one row per image and region (`object`, `all`), the metrics in
/// [`Metrics::HEADER`]'s order, empty where the image has no such pixels; fields quoted where
/// they need it (an id with a comma or quote).
fn write_per_image(out: &Path, reports: &[SplitReport]) -> Result<(), TrainError> {
    write_atomic(&out.join("per_image.csv"), |w| {
        let mut csv = csv::Writer::from_writer(w);
        csv.write_record(["split", "id", "region", "rmse", "rel", "mae", "delta_1.05", "delta_1.10", "delta_1.25"])?;
        for r in reports {
            for img in &r.images {
                for (region, m) in [("object", img.masked), ("all", img.all)] {
                    let values: Vec<String> = match m {
                        Some(m) => m.values().iter().map(f64::to_string).collect(),
                        None => vec![String::new(); 6],
                    };
                    csv.write_record(
                        [r.split.as_str(), img.id.as_str(), region]
                            .into_iter()
                            .chain(values.iter().map(String::as_str)),
                    )?;
                }
            }
        }
        csv.flush()
    })?;
    Ok(())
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
        prepare_report_folder(out, &REPORT_ENTRIES, false).unwrap();
        std::fs::write(out.join("notes.txt"), "mine").unwrap();
        prepare_report_folder(out, &REPORT_ENTRIES, false).expect("other files are not a report");
        std::fs::create_dir_all(out.join("panels/split")).unwrap();
        std::fs::write(out.join("panels/split/0000.png"), "old").unwrap();
        std::fs::write(out.join("metrics.json"), "{}").unwrap();
        let e = prepare_report_folder(out, &REPORT_ENTRIES, false).unwrap_err().to_string();
        assert!(e.contains("metrics.json") && e.contains("--overwrite"), "{e}");
        assert!(out.join("panels/split/0000.png").is_file());
        prepare_report_folder(out, &REPORT_ENTRIES, true).unwrap();
        assert!(out.join("panels/split/0000.png").is_file(), "nothing is removed before the new report is done");
        assert!(out.join("notes.txt").is_file() && out.join("metrics.json").is_file());
    }

    /// With --overwrite the old report is replaced only by a finished new one: an evaluation that
    /// fails part-way leaves the old pictures and files as they were, one that ends replaces
    /// the old panels whole (no old picture left among the new).
    #[test]
    fn an_overwritten_report_is_replaced_only_when_the_new_one_is_done() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("report");
        std::fs::create_dir_all(out.join("panels/old_split")).unwrap();
        std::fs::write(out.join("panels/old_split/0000.png"), "old").unwrap();
        std::fs::write(out.join("metrics.json"), "old").unwrap();
        let cfg = data::synthetic::SceneConfig { width: 16, height: 12, ..Default::default() };
        let source: Arc<dyn SampleSource> = Arc::new(data::synthetic::SyntheticScenes::new(cfg, 2, 1));
        let pre = PreprocessConfig { width: 16, height: 12, ..Default::default() };
        let opts = EvalOptions { panels: 1, progress: false, ..EvalOptions::new(Protocol::Transcg) };
        // Predictions from a folder that holds none: the evaluation fails on the first image.
        let missing = PredictionSource::Folder { dir: dir.path().join("none"), depth_scale: 0.001, resize: false };
        prepare_report_folder(&out, &REPORT_ENTRIES, true).unwrap();
        let evaluated = Provenance::new("raw depth", None, None, None, "", Protocol::Transcg, None).unwrap();
        assert!(evaluate(std::slice::from_ref(&source), &pre, &missing, &opts, &out, &evaluated).is_err());
        assert_eq!(std::fs::read_to_string(out.join("panels/old_split/0000.png")).unwrap(), "old");
        assert_eq!(std::fs::read_to_string(out.join("metrics.json")).unwrap(), "old");
        evaluate(&[source], &pre, &PredictionSource::Raw, &opts, &out, &evaluated).unwrap();
        assert!(!out.join("panels/old_split").exists(), "an old picture is left among the new");
        assert!(out.join("panels").read_dir().unwrap().count() == 1);
        assert_ne!(std::fs::read_to_string(out.join("metrics.json")).unwrap(), "old");
        let left: Vec<_> = std::fs::read_dir(&out).unwrap().flatten().map(|e| e.file_name()).collect();
        assert!(left.iter().all(|n| !n.to_string_lossy().starts_with(".writing-")), "{left:?}");
        assert_eq!(MetricsFile::read(&out).unwrap().evaluated, evaluated, "metrics.json records what was scored");
        let csv = std::fs::read_to_string(out.join("per_image.csv")).unwrap();
        assert!(csv.starts_with("split,id,region,rmse,") && csv.lines().count() == 1 + 2 * 2, "{csv}");
    }

    #[test]
    fn a_missing_prediction_names_the_file_it_expected_and_what_the_folder_holds() {
        let dir = tempfile::tempdir().unwrap();
        let preds = dir.path().join("preds");
        std::fs::create_dir_all(preds.join("synthetic/s1")).unwrap();
        std::fs::write(preds.join("synthetic/s1/frame0.npy"), "x").unwrap();
        let cfg = data::synthetic::SceneConfig { width: 16, height: 12, ..Default::default() };
        let source: Arc<dyn SampleSource> = Arc::new(data::synthetic::SyntheticScenes::new(cfg, 1, 1));
        let pre = PreprocessConfig { width: 16, height: 12, ..Default::default() };
        let folder = PredictionSource::Folder { dir: preds.clone(), depth_scale: 0.001, resize: false };
        let opts = EvalOptions { panels: 0, progress: false, ..EvalOptions::new(Protocol::Transcg) };
        let e = evaluate_split(source, &pre, &folder, &opts, dir.path()).unwrap_err().to_string();
        assert!(e.contains("synthetic/s1/000000:") && e.contains("000000.npy, 000000.exr, 000000.png"), "{e}");
        assert!(e.contains("frame0.npy"), "what is there: {e}");
    }

    /// gaa-eval draws the panels of the worst images (by object RMSE), training's validation
    /// those of the first; the report says which were drawn.
    #[test]
    fn panels_are_of_the_worst_images_or_of_the_first() {
        let cfg = data::synthetic::SceneConfig { width: 16, height: 12, ..Default::default() };
        let source: Arc<dyn SampleSource> = Arc::new(data::synthetic::SyntheticScenes::new(cfg, 6, 1));
        let pre = PreprocessConfig { width: 16, height: 12, ..Default::default() };
        let dir = tempfile::tempdir().unwrap();
        let opts = EvalOptions { panels: 2, progress: false, ..EvalOptions::new(Protocol::Transcg) };
        let r = evaluate_split(source.clone(), &pre, &PredictionSource::Raw, &opts, dir.path()).unwrap();
        let mut by_score: Vec<(f64, usize)> = r.images.iter().map(panel_score).zip(0..).collect();
        by_score.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
        let mut want: Vec<usize> = by_score[..2].iter().map(|w| w.1).collect();
        want.sort();
        assert_eq!(r.panels, want, "the two worst, in index order");
        assert_ne!(r.panels, [0, 1], "this draw's worst are not the first two (else the test shows nothing)");
        let split_dir = dir.path().join(r.split.replace('/', "_"));
        for i in &want {
            assert!(split_dir.join(format!("{i:04}.png")).is_file());
        }
        assert_eq!(std::fs::read_dir(&split_dir).unwrap().count(), 2);
        let first = EvalOptions { worst_panels: false, ..opts };
        let other = tempfile::tempdir().unwrap();
        let r = evaluate_split(source, &pre, &PredictionSource::Raw, &first, other.path()).unwrap();
        assert_eq!(r.panels, [0, 1]);
    }
}
