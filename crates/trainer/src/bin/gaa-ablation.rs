//! `gaa-ablation --config configs/ablation_synthetic.toml [--seeds 0,1,2] [--out runs/ablation]
//! [--report FILE [--overwrite]]`: trains every row of the paper's Tables 5 and 6, the paired
//! control and the oracle with each seed on the config's synthetic scenes, scores them on its
//! test scenes, and writes the report and its chart (by default `<out>/ablation.md`). Finished
//! runs are reused and a run cut short resumes from its last checkpoint, so an interrupted
//! benchmark continues; a saved run of another config is refused. An existing report named
//! with `--report` (a committed one under docs/, say) is replaced only with `--overwrite`.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use clap::Parser;
use trainer::ablation::report::{ReportContext, write};
use trainer::ablation::{AblationOptions, AblationResults, load_saved, run, score_raw, test_split};
use trainer::config::RunConfig;
use trainer::{DeviceArg, DeviceSpec, TrainError};

#[derive(Parser)]
#[command(version, about = "Train and score the ablations of the paper's Tables 5 and 6 on synthetic scenes")]
struct Args {
    /// Base run config: data, training recipe and the `[model]` every row starts from.
    #[arg(long, default_value = "configs/ablation_synthetic.toml")]
    config: PathBuf,
    /// Seeds, comma-separated; each row is trained once per seed.
    #[arg(long, default_value = "0,1,2", value_delimiter = ',')]
    seeds: Vec<u64>,
    /// Folder of the runs (`<row>/seed<S>/`).
    #[arg(long, default_value = "runs/ablation")]
    out: PathBuf,
    /// The Markdown report; its chart is written beside it, named after it (`ablation.md` →
    /// `ablation.png`). Default: `<out>/ablation.md`.
    #[arg(long)]
    report: Option<PathBuf>,
    /// Replace the file given with `--report` if it exists.
    #[arg(long)]
    overwrite: bool,
    /// Device of every run.
    #[arg(long, default_value = "flex", value_parser = DeviceArg)]
    device: DeviceSpec,
    /// Only these rows (by folder name: baseline, baseline_preheads, plus_3d, gcmf_q, gcmf_qh,
    /// ours, agg_none, agg_knn, agg_ball, oracle_cloud).
    #[arg(long, value_delimiter = ',')]
    only: Vec<String>,
    /// Rewrite the report from the saved results without training.
    #[arg(long)]
    report_only: bool,
    /// No device line and no line per run (errors and the final `wrote` line are still printed).
    #[arg(long)]
    quiet: bool,
    #[command(flatten)]
    trust: trainer::checkpoint::TrustArg,
    /// Text for the report's "Setup" line.
    #[arg(long, default_value = "see the config")]
    setup: String,
}

fn machine(device: &DeviceSpec) -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_else(|| "unknown CPU".into());
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    format!("{cores} cores, {cpu}; device {}", device.describe())
}

fn main_inner(a: Args) -> Result<(), TrainError> {
    a.trust.apply();
    let cfg = RunConfig::load(&a.config).map_err(TrainError::from)?;
    let report = match &a.report {
        Some(path) if path.exists() && !a.overwrite => {
            return Err(TrainError::Usage(format!(
                "--report {}: the file exists; pass --overwrite to replace it, or name another file \
                 (without --report the report goes to {})",
                path.display(),
                a.out.join("ablation.md").display()
            )));
        }
        Some(path) => path.clone(),
        None => a.out.join("ablation.md"),
    };
    let started = Instant::now();
    let AblationResults { rows, raw_masked, raw_all } = if a.report_only {
        let (raw_masked, raw_all) = score_raw(&cfg, test_split(&cfg)?, &a.out)?;
        let mut rows = load_saved(&a.out, &cfg.model, &a.seeds);
        rows.retain(|(r, runs)| !runs.is_empty() && (a.only.is_empty() || a.only.iter().any(|o| o == r.slug)));
        AblationResults { rows, raw_masked, raw_all }
    } else {
        if !a.quiet {
            eprintln!("device: {}", a.device.describe());
        }
        let opts = AblationOptions {
            out: a.out.clone(),
            seeds: a.seeds.clone(),
            device: a.device.clone(),
            only: a.only.clone(),
            quiet: a.quiet,
            stop_after_steps: None,
        };
        run(&cfg, &opts)?
    };
    let train_minutes: f64 =
        rows.iter().flat_map(|(_, r)| r.iter().map(|x| (x.train_seconds + x.eval_seconds) / 60.0)).sum();
    let chart = format!("{}.png", report.file_stem().map_or("ablation".into(), |s| s.to_string_lossy()));
    let command = std::env::args().collect::<Vec<_>>().join(" ");
    let ctx = ReportContext {
        command: &command,
        machine: &machine(&a.device),
        setup: &a.setup,
        wall_minutes: if a.report_only { train_minutes } else { started.elapsed().as_secs_f64() / 60.0 },
        chart: &chart,
    };
    write(&report, &chart, &rows, (&raw_masked, &raw_all), &ctx)?;
    eprintln!("wrote {}", report.display());
    Ok(())
}

fn main() -> ExitCode {
    let joined = trainer::threads::join_pool(); // it trains in this process, as `gaa-train`
    let heap = trainer::heap::tune();
    trainer::logging::init();
    tracing::debug!(?heap, joined, "heap thresholds; the main thread in rayon's pool");
    trainer::error::exit_code(main_inner(Args::parse()))
}
