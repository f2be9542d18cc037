//! `gaa-eval --config C.toml (--predictions DIR | --baseline raw) [--protocol …] --out DIR`:
//! scores depth maps against the config's `[[data.test]]` datasets and prints the paper's table.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, ValueEnum};
use trainer::config::RunConfig;
use trainer::eval::{EvalOptions, PredictionSource, evaluate};
use trainer::metrics::Protocol;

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
#[command(
    version,
    about = "Evaluate depth predictions (RMSE, REL, MAE, δ1.05/1.10/1.25) on the config's test datasets"
)]
struct Args {
    /// Run config (TOML) whose `[[data.test]]` entries are evaluated.
    #[arg(long)]
    config: PathBuf,
    /// Folder of predictions named after the sample ids: `<id>.png` (16-bit mm) or `<id>.exr` (m).
    #[arg(long, conflicts_with = "baseline", required_unless_present = "baseline")]
    predictions: Option<PathBuf>,
    /// Score a built-in baseline instead of predictions.
    #[arg(long, value_enum)]
    baseline: Option<Baseline>,
    /// Metric protocol (resolution and empty-mask rule of the reference code).
    #[arg(long, value_enum, default_value = "transcg")]
    protocol: ProtocolArg,
    /// Picture panels (RGB | raw | GT | prediction | error) for the first N images of each split.
    #[arg(long, default_value_t = 8)]
    panels: usize,
    /// Output folder for metrics.json, per_image.csv and panels/.
    #[arg(long)]
    out: PathBuf,
}

fn main() -> ExitCode {
    let a = Args::parse();
    let cfg = match RunConfig::load(&a.config) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::FAILURE;
        }
    };
    let predictions = match (a.predictions, a.baseline) {
        (Some(dir), _) => PredictionSource::Folder(dir),
        (None, _) => PredictionSource::Raw,
    };
    let protocol = match a.protocol {
        ProtocolArg::Transcg => Protocol::Transcg,
        ProtocolArg::Cleargrasp => Protocol::Cleargrasp,
        ProtocolArg::Std => Protocol::Std,
    };
    let opts = EvalOptions { protocol, panels: a.panels, progress: true };
    match evaluate(&cfg.data.test, &cfg.data.preprocess, &predictions, &opts, &a.out) {
        Ok(_) => {
            eprintln!("wrote {}", a.out.join("metrics.json").display());
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
