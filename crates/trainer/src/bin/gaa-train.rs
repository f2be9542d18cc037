//! `gaa-train --config C.toml [--device flex|ndarray|wgpu[:N]|…[,…]] [--resume] [--out RUN]`:
//! trains GAA-TSO with the config's recipe; Ctrl-C saves a checkpoint that `--resume` continues.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::Ordering;

use clap::Parser;
use trainer::config::RunConfig;
use trainer::train::{TrainOptions, resume_config, train};
use trainer::{TrainError, parse_device_list};

#[derive(Parser)]
#[command(version, about = "Train GAA-TSO (depth completion for transparent and specular objects)")]
struct Args {
    /// Run config (TOML). Optional with --resume (the run's saved config.toml is used).
    #[arg(long, required_unless_present = "resume")]
    config: Option<PathBuf>,
    /// Device, or a comma-separated list for data-parallel training (e.g. `wgpu:0,wgpu:1`).
    #[arg(long, default_value = "auto")]
    device: String,
    /// Continue the run in --out from its last checkpoint.
    #[arg(long)]
    resume: bool,
    /// Run folder (default: runs/<config file stem>).
    #[arg(long)]
    out: Option<PathBuf>,
    /// No progress bars; one line per epoch instead.
    #[arg(long)]
    quiet: bool,
    /// Stop as on Ctrl-C after this many steps (for testing the interrupted path).
    #[arg(long, hide = true)]
    stop_after_steps: Option<u64>,
}

fn run(a: Args) -> Result<(), TrainError> {
    let given = a.config.as_ref().map(|p| RunConfig::load(p)).transpose().map_err(TrainError::Config)?;
    let out = match (&a.out, &a.config) {
        (Some(o), _) => o.clone(),
        (None, Some(c)) => PathBuf::from("runs").join(c.file_stem().unwrap_or_default()),
        (None, None) => return Err(TrainError::Config("--resume without --config needs --out RUN".into())),
    };
    let cfg = if a.resume { resume_config(&out, given)? } else { given.expect("required without --resume") };
    let devices = parse_device_list(&a.device)?;
    let mut opts = TrainOptions::new(out.clone(), devices);
    opts.resume = a.resume;
    opts.progress = !a.quiet;
    opts.stop_after_steps = a.stop_after_steps;
    let flag = opts.interrupt.clone();
    let handler = ctrlc::set_handler(move || {
        if flag.swap(true, Ordering::SeqCst) {
            eprintln!("\nsecond interrupt: exiting without a checkpoint");
            std::process::exit(130);
        }
        eprintln!("\ninterrupt: saving a checkpoint after the current step (Ctrl-C again to quit now)");
    });
    if let Err(e) = handler {
        eprintln!("warning: Ctrl-C will not save a checkpoint: {e}");
    }
    let summary = train(&cfg, &opts)?;
    eprintln!("last checkpoint: {}", summary.last.display());
    if let Some(b) = summary.best {
        eprintln!("best checkpoint: {}", b.display());
    }
    eprintln!("metrics: {}", out.join("metrics.csv").display());
    Ok(())
}

fn main() -> ExitCode {
    trainer::error::exit_code(run(Args::parse()))
}
