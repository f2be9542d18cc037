//! `gaa-eval (--checkpoint RUN | --predictions DIR | --baseline raw) [--config C.toml] [--split S]
//! [--protocol …] --out DIR`: scores a trained model, saved depth maps of any method, or the raw
//! depth on the config's `[[data.test]]` datasets and prints the paper's table per split.
//! `gaa-eval --compare A B --out DIR`: pairs two such evaluations image by image.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::builder::TypedValueParser;
use clap::{ArgGroup, Parser, ValueEnum};
use trainer::config::RunConfig;
use trainer::eval::compare::{CompareOptions, Metric, Region, compare, format_comparison, unshared_splits, write_csv};
use trainer::eval::compare_html::write_compare_report;
use trainer::eval::{
    COMPARE_ENTRIES, EvalOptions, MetricsFile, PredictionSource, Provenance, REPORT_ENTRIES, evaluate, open_tests,
    prepare_report_folder,
};
use trainer::metrics::Protocol;
use trainer::predict::Predictor;
use trainer::{DeviceArg, DeviceSpec, TrainError};

#[derive(Clone, Copy, ValueEnum)]
enum Baseline {
    /// The raw sensor depth as the prediction.
    Raw,
}

#[derive(Parser)]
#[command(
    version,
    about = "Evaluate depth completion (RMSE, REL, MAE, δ1.05/1.10/1.25) on the config's test datasets",
    group(ArgGroup::new("what").required(true).args(["checkpoint", "predictions", "baseline", "compare"]))
)]
struct Args {
    /// A trained model: a run folder (its best checkpoint) or a checkpoint folder.
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// Folder of predictions named after the sample ids: `<id>.npy` (float, m), `<id>.exr` (m)
    /// or `<id>.png` (16-bit, see --depth-scale), the first found.
    #[arg(long)]
    predictions: Option<PathBuf>,
    /// Score a built-in baseline.
    #[arg(long, value_enum)]
    baseline: Option<Baseline>,
    /// Compare two earlier evaluations (their --out folders, or their metrics.json) image by
    /// image: per split the mean of B − A ± sd and SE, the images each one wins, and the images
    /// where they differ most; writes report.html and compare.csv to --out.
    #[arg(long, num_args = 2, value_names = ["A", "B"])]
    compare: Vec<PathBuf>,
    /// With --compare: the metric compared.
    #[arg(long, default_value = "rmse", requires = "compare",
          value_parser = clap::builder::PossibleValuesParser::new(Metric::NAMES).map(|s| s.parse::<Metric>().expect("one of the names")))]
    metric: Metric,
    /// With --compare: the pixels compared, the object mask (the paper's numbers) or all valid.
    #[arg(long, default_value = "object", requires = "compare",
          value_parser = clap::builder::PossibleValuesParser::new(Region::NAMES).map(|s| s.parse::<Region>().expect("one of the names")))]
    region: Region,
    /// With --compare: how many of the largest per-image differences to print per split.
    #[arg(long, default_value_t = 10, requires = "compare")]
    top: usize,
    /// Metres per unit of a 16-bit PNG prediction (0.001 = millimetres).
    #[arg(long, default_value_t = 0.001, requires = "predictions")]
    depth_scale: f32,
    /// Resize (nearest) predictions whose size is neither the frame's nor the evaluated one;
    /// without it they are refused, naming both sizes.
    #[arg(long, requires = "predictions")]
    resize_predictions: bool,
    /// Config (TOML) whose `[[data.test]]` entries are evaluated; with --checkpoint, defaults to
    /// the checkpoint's own config.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Evaluate only the test splits whose name contains this text.
    #[arg(long)]
    split: Option<String>,
    /// Metric protocol (resolution and empty-mask rule of the reference code); default: the
    /// config's `train.protocol`.
    #[arg(long, value_parser = clap::builder::PossibleValuesParser::new(Protocol::NAMES)
        .map(|s| s.parse::<Protocol>().expect("one of the names")))]
    protocol: Option<Protocol>,
    /// Picture panels (RGB | raw | GT | prediction | error) of the N worst images of each split
    /// (by object RMSE, then all-pixel RMSE).
    #[arg(long, default_value_t = 8)]
    panels: usize,
    /// Device for --checkpoint (auto: CUDA, then wgpu, where built in and found; else flex).
    #[arg(long, default_value = "auto", value_parser = DeviceArg)]
    device: DeviceSpec,
    /// Images per model batch (--checkpoint).
    #[arg(long, default_value_t = 4)]
    batch_size: usize,
    /// At most this many images per split (0 = all).
    #[arg(long, default_value_t = 0)]
    max_images: usize,
    /// With --checkpoint: write every prediction to this folder as `<id>.png` (16-bit, mm) and
    /// `<id>.npy` (float32, m), at the evaluated resolution, for other tools to score (and
    /// `gaa-eval --predictions` to read back). An existing non-empty folder needs --overwrite.
    #[arg(long, requires = "checkpoint", value_name = "DIR")]
    save_predictions: Option<PathBuf>,
    /// Output folder for metrics.json, per_image.csv and panels/. An earlier report there is
    /// an error unless --overwrite.
    #[arg(long)]
    out: PathBuf,
    /// Replace an earlier report in --out (its old panels/ are removed) and earlier predictions
    /// in --save-predictions.
    #[arg(long)]
    overwrite: bool,
    /// No progress bar and no device line (the table and errors are still printed).
    #[arg(long)]
    quiet: bool,
    #[command(flatten)]
    trust: trainer::checkpoint::TrustArg,
}

/// `--compare A B`: reads both, prints the paired summary, writes report.html and compare.csv.
fn run_compare(a: &Args) -> Result<(), TrainError> {
    prepare_report_folder(&a.out, &COMPARE_ENTRIES, a.overwrite)?;
    let (pa, pb) = (&a.compare[0], &a.compare[1]);
    let (fa, fb) = (MetricsFile::read(pa)?, MetricsFile::read(pb)?);
    let opts = CompareOptions { metric: a.metric, region: a.region };
    let cmp = compare(&fa, &fb, opts)?;
    for (label, p, f) in [("A", pa, &fa), ("B", pb, &fb)] {
        let what = f.evaluated.path.as_deref().map(|p| format!(" {p}")).unwrap_or_default();
        println!("{label}: {} ({}{what})", p.display(), f.evaluated.evaluated);
    }
    if fa.evaluated.protocol != fb.evaluated.protocol {
        eprintln!(
            "warning: A was scored with the {:?} protocol and B with {:?}: their values are not comparable",
            fa.evaluated.protocol, fb.evaluated.protocol
        );
    }
    let unshared = unshared_splits(&fa, &fb);
    if !unshared.is_empty() {
        eprintln!("splits in only one of the two, left out: {unshared:?}");
    }
    print!("{}", format_comparison(&cmp, opts, a.top));
    std::fs::create_dir_all(&a.out).map_err(|e| data::io::decode::file_error(&a.out, e))?;
    write_csv(&a.out, &cmp, opts)?;
    let (sa, sb) = (pa.display().to_string(), pb.display().to_string());
    write_compare_report(&a.out, (&sa, &fa.evaluated), (&sb, &fb.evaluated), &cmp, opts)?;
    eprintln!("wrote {}", a.out.join("report.html").display());
    Ok(())
}

fn run(a: Args) -> Result<(), TrainError> {
    a.trust.apply();
    if !a.compare.is_empty() {
        return run_compare(&a);
    }
    prepare_report_folder(&a.out, &REPORT_ENTRIES, a.overwrite)?;
    if let Some(dir) = &a.save_predictions {
        let used = std::fs::read_dir(dir).map(|mut d| d.next().is_some()).unwrap_or(false);
        if used && !a.overwrite {
            return Err(TrainError::Usage(format!(
                "--save-predictions {} is not empty: pass --overwrite to write over it, or choose another folder",
                dir.display()
            )));
        }
    }
    if !(a.depth_scale.is_finite() && a.depth_scale > 0.0) {
        return Err(TrainError::Usage("--depth-scale must be a positive number".into()));
    }
    let given = a.config.as_ref().map(|p| RunConfig::load(p)).transpose().map_err(TrainError::from)?;
    let need_config =
        |c: Option<RunConfig>| c.ok_or_else(|| TrainError::Usage("--config is needed to know what to evaluate".into()));
    // What is scored, from where, with which weights (for metrics.json's `evaluated`).
    let (predictions, cfg, what) = match (&a.checkpoint, &a.predictions) {
        (Some(ck), _) => {
            let device = a.device.open(a.quiet)?;
            let (p, own, dir) = Predictor::from_checkpoint(ck, device)?;
            if !a.quiet {
                eprintln!("model: {}", dir.display());
            }
            let mut cfg = given.clone().unwrap_or(own.clone());
            // The model's input size is fixed by its training.
            cfg.data.preprocess = own.data.preprocess;
            let what = if infer::exported::is_exported(&dir) {
                ("exported model", Some(dir.clone()), Some(dir.clone()), Some(a.device.describe()))
            } else {
                let weights = dir.join(infer::checkpoint::MODEL_FILE);
                ("checkpoint", Some(dir.clone()), Some(weights), Some(a.device.describe()))
            };
            (PredictionSource::Model(Box::new(p)), cfg, what)
        }
        (None, Some(dir)) => (
            PredictionSource::Folder { dir: dir.clone(), depth_scale: a.depth_scale, resize: a.resize_predictions },
            need_config(given.clone())?,
            ("predictions", Some(dir.clone()), None, None),
        ),
        // The argument group requires one of the four.
        (None, None) => (PredictionSource::Raw, need_config(given.clone())?, ("raw depth", None, None, None)),
    };
    let mut tests = open_tests(&cfg.data.test)?;
    if let Some(want) = &a.split {
        let names: Vec<String> = tests.iter().map(|t| t.name()).collect();
        tests.retain(|t| t.name().contains(want.as_str()));
        if tests.is_empty() {
            return Err(TrainError::Usage(format!("--split `{want}` matches none of the test splits: {names:?}")));
        }
    }
    let opts = EvalOptions {
        panels: a.panels,
        progress: !a.quiet,
        batch_size: a.batch_size,
        max_images: a.max_images,
        save_predictions: a.save_predictions.clone(),
        ..EvalOptions::new(a.protocol.unwrap_or(cfg.train.protocol))
    };
    let config_toml = cfg.to_toml();
    let (evaluated, path, weights, device) = what;
    let provenance = Provenance::new(
        evaluated,
        path.as_deref(),
        weights.as_deref(),
        a.config.as_deref(),
        &config_toml,
        opts.protocol,
        device,
    )?;
    evaluate(&tests, &cfg.data.preprocess, &predictions, &opts, &a.out, &provenance)?;
    eprintln!("wrote {}", a.out.join("metrics.json").display());
    if let Some(dir) = &a.save_predictions {
        eprintln!("predictions: {}", dir.display());
    }
    Ok(())
}

fn main() -> ExitCode {
    let heap = trainer::heap::tune();
    trainer::logging::init();
    tracing::debug!(?heap, "heap thresholds");
    trainer::error::exit_code(run(Args::parse()))
}
