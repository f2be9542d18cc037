//! `gaa-eval (--checkpoint RUN | --predictions DIR | --baseline raw) [--config C.toml] [--split S]
//! [--protocol …] --out DIR`: scores a trained model, saved depth maps of any method, or the raw
//! depth on the config's `[[data.test]]` datasets and prints the paper's table per split.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, ValueEnum};
use trainer::config::RunConfig;
use trainer::eval::{EvalOptions, PredictionSource, evaluate, open_tests, prepare_report_folder};
use trainer::metrics::Protocol;
use trainer::predict::Predictor;
use trainer::{DeviceSpec, TrainError};

#[derive(Clone, Copy, ValueEnum)]
enum Baseline {
    /// The raw sensor depth as the prediction.
    Raw,
}

#[derive(Clone, Copy, ValueEnum)]
enum ProtocolArg {
    Transcg,
    Cleargrasp,
    Std,
}

#[derive(Parser)]
#[command(version, about = "Evaluate depth completion (RMSE, REL, MAE, δ1.05/1.10/1.25) on the config's test datasets")]
struct Args {
    /// A trained model: a run folder (its best checkpoint) or a checkpoint folder.
    #[arg(long, conflicts_with_all = ["predictions", "baseline"])]
    checkpoint: Option<PathBuf>,
    /// Folder of predictions named after the sample ids: `<id>.png` (16-bit mm) or `<id>.exr` (m).
    #[arg(long, conflicts_with = "baseline")]
    predictions: Option<PathBuf>,
    /// Score a built-in baseline.
    #[arg(long, value_enum)]
    baseline: Option<Baseline>,
    /// Config (TOML) whose `[[data.test]]` entries are evaluated; with --checkpoint, defaults to
    /// the checkpoint's own config.
    #[arg(long, visible_alias = "dataset")]
    config: Option<PathBuf>,
    /// Evaluate only the test splits whose name contains this text.
    #[arg(long)]
    split: Option<String>,
    /// Metric protocol (resolution and empty-mask rule of the reference code).
    #[arg(long, value_enum, default_value = "transcg")]
    protocol: ProtocolArg,
    /// Picture panels (RGB | raw | GT | prediction | error) for the first N images of each split.
    #[arg(long, default_value_t = 8)]
    panels: usize,
    /// Device for --checkpoint.
    #[arg(long, default_value = "auto")]
    device: String,
    /// Images per model batch (--checkpoint).
    #[arg(long, default_value_t = 4)]
    batch_size: usize,
    /// At most this many images per split (0 = all).
    #[arg(long, default_value_t = 0)]
    max_images: usize,
    /// Output folder for metrics.json, per_image.csv and panels/. An earlier report there is
    /// an error unless --overwrite.
    #[arg(long)]
    out: PathBuf,
    /// Replace an earlier report in --out (its old panels/ are removed).
    #[arg(long)]
    overwrite: bool,
}

fn run(a: Args) -> Result<(), TrainError> {
    prepare_report_folder(&a.out, a.overwrite)?;
    let given = a.config.as_ref().map(|p| RunConfig::load(p)).transpose().map_err(TrainError::Config)?;
    let (predictions, cfg) = match (&a.checkpoint, &a.predictions, a.baseline) {
        (Some(ck), _, _) => {
            let device = a.device.parse::<DeviceSpec>()?.device()?;
            let (p, own, dir) = Predictor::from_checkpoint(ck, device)?;
            eprintln!("model: {}", dir.display());
            let mut cfg = given.unwrap_or(own.clone());
            // The model's input size is fixed by its training.
            cfg.data.preprocess = own.data.preprocess;
            (PredictionSource::Model(Box::new(p)), cfg)
        }
        (None, Some(dir), _) => (PredictionSource::Folder(dir.clone()), need_config(given)?),
        (None, None, Some(Baseline::Raw)) => (PredictionSource::Raw, need_config(given)?),
        (None, None, None) => {
            return Err(TrainError::Config(
                "name what to evaluate: --checkpoint, --predictions or --baseline raw".into(),
            ));
        }
    };
    let mut tests = open_tests(&cfg.data.test)?;
    if let Some(want) = &a.split {
        let names: Vec<String> = tests.iter().map(|t| t.name()).collect();
        tests.retain(|t| t.name().contains(want.as_str()));
        if tests.is_empty() {
            return Err(TrainError::Config(format!("--split `{want}` matches none of the test splits: {names:?}")));
        }
    }
    let protocol = match a.protocol {
        ProtocolArg::Transcg => Protocol::Transcg,
        ProtocolArg::Cleargrasp => Protocol::Cleargrasp,
        ProtocolArg::Std => Protocol::Std,
    };
    let opts = EvalOptions {
        panels: a.panels,
        batch_size: a.batch_size,
        max_images: a.max_images,
        ..EvalOptions::new(protocol)
    };
    evaluate(&tests, &cfg.data.preprocess, &predictions, &opts, &a.out)?;
    eprintln!("wrote {}", a.out.join("metrics.json").display());
    Ok(())
}

fn need_config(c: Option<RunConfig>) -> Result<RunConfig, TrainError> {
    c.ok_or_else(|| TrainError::Config("--config (or --dataset) is needed to know what to evaluate".into()))
}

fn main() -> ExitCode {
    trainer::error::exit_code(run(Args::parse()))
}
