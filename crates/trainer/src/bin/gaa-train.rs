//! `gaa-train --config C.toml [--device flex|ndarray|wgpu[:N]|…[,…]] [--resume] [--out RUN]`:
//! trains GAA-TSO with the config's recipe; Ctrl-C or SIGTERM saves a checkpoint that `--resume`
//! continues (exit status 130 or 143).

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use clap::Parser;
use trainer::config::RunConfig;
use trainer::run::progress::ProgressMode;
use trainer::run::signals::{EXIT_INTERRUPTED, StopSignals};
use trainer::run::train::{TrainOptions, resume_config, train};
use trainer::{DeviceArg, DeviceSpec, TrainError};

#[derive(Parser)]
#[command(version, about = "Train GAA-TSO (depth completion for transparent and specular objects)")]
struct Args {
    /// Run config (TOML). Optional with --resume (the run's saved config.toml is used).
    #[arg(long, required_unless_present = "resume")]
    config: Option<PathBuf>,
    /// Device (auto: CUDA, then wgpu, where built in and found; else flex), or a
    /// comma-separated list for data-parallel training (e.g. `wgpu:0,wgpu:1`).
    #[arg(long, default_value = "auto", value_parser = DeviceArg, value_delimiter = ',')]
    device: Vec<DeviceSpec>,
    /// Continue the run in --out from its last checkpoint.
    #[arg(long)]
    resume: bool,
    /// Start a new run from a whole trained network, e.g. to fine-tune on your own scenes: a
    /// run folder (its best checkpoint), a checkpoint folder or a `gaa-export`ed .safetensors.
    /// The optimiser and the schedule start anew; the config's [model] must fit its tensors.
    #[arg(long, value_name = "RUN|CHECKPOINT|FILE", conflicts_with = "resume")]
    init_from: Option<PathBuf>,
    /// With --resume: continue even though the training data's listing (sample count and ids)
    /// differs from the checkpoint's (the epoch order and the schedule then differ too).
    #[arg(long, requires = "resume")]
    allow_changed_data: bool,
    /// Override a config value, in TOML syntax: `--set train.lr=5e-4 --set data.num_workers=4`
    /// (repeatable; checked as the file is; recorded in the run's config.toml). With --resume
    /// and no --config, applied to the run's saved config.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    sets: Vec<String>,
    /// Run folder (default: runs/<config file stem>).
    #[arg(long)]
    out: Option<PathBuf>,
    /// No progress bars and no step lines: one line per epoch, on stdout.
    #[arg(long)]
    quiet: bool,
    #[command(flatten)]
    trust: trainer::checkpoint::TrustArg,
    /// When stderr is not a terminal (nohup, Slurm, `2>log`), print a progress line every N
    /// steps (0: only the epoch lines). On a terminal, live bars are drawn instead.
    #[arg(long, value_name = "N", default_value_t = 100)]
    log_every: u64,
    /// Also write the losses, learning rate, throughput and validation metrics as TensorBoard
    /// event files under DIR (`tensorboard --logdir DIR`); a resume adds a file that continues them.
    #[arg(long, value_name = "DIR")]
    tensorboard: Option<PathBuf>,
    /// Stop as on Ctrl-C after this many steps (for testing the interrupted path).
    #[arg(long, hide = true)]
    stop_after_steps: Option<u64>,
}

fn run(a: Args, interrupt: Arc<AtomicBool>) -> Result<(), TrainError> {
    a.trust.apply();
    let out = match (&a.out, &a.config) {
        (Some(o), _) => o.clone(),
        (None, Some(c)) => PathBuf::from("runs").join(c.file_stem().unwrap_or_default()),
        (None, None) => return Err(TrainError::Usage("--resume without --config needs --out RUN".into())),
    };
    let source = match &a.config {
        Some(c) => Some(c.clone()),
        // --set on a resumed run changes its saved config (only what a resume may change).
        None if !a.sets.is_empty() => Some(out.join(trainer::checkpoint::CONFIG_FILE)),
        None => None,
    };
    let given = source.map(|p| RunConfig::load_with(&p, &a.sets)).transpose().map_err(TrainError::from)?;
    let cfg = if a.resume { resume_config(&out, given)? } else { given.expect("required without --resume") };
    let devices = a.device.clone();
    if !a.quiet {
        for d in &devices {
            eprintln!("device: {}", d.describe());
        }
    }
    let mut opts = TrainOptions::new(out.clone(), devices);
    opts.resume = a.resume;
    opts.allow_changed_data = a.allow_changed_data;
    opts.progress = ProgressMode::detect(a.quiet);
    opts.log_every = a.log_every;
    opts.stop_after_steps = a.stop_after_steps;
    opts.init_from = a.init_from.clone();
    opts.tensorboard = a.tensorboard.clone();
    opts.interrupt = interrupt;
    let summary = train(&cfg, &opts)?;
    eprintln!("last checkpoint: {}", summary.last.display());
    if let Some(b) = summary.best {
        eprintln!("best checkpoint: {}", b.display());
    }
    eprintln!("metrics: {}", out.join("metrics.csv").display());
    Ok(())
}

fn main() -> ExitCode {
    let joined = trainer::threads::join_pool();
    let heap = trainer::heap::tune();
    trainer::logging::init();
    tracing::debug!(?heap, joined, "heap thresholds; the main thread in rayon's pool");
    let args = Args::parse();
    let interrupt = Arc::new(AtomicBool::new(false));
    let signals = StopSignals::install(interrupt.clone())
        .inspect_err(|e| eprintln!("warning: Ctrl-C and SIGTERM will not save a checkpoint: {e}"))
        .ok();
    match run(args, interrupt) {
        Err(e @ TrainError::Interrupted(_)) => {
            eprintln!("{e}");
            ExitCode::from(signals.map_or(EXIT_INTERRUPTED, |s| s.exit_status()))
        }
        result => trainer::error::exit_code(result),
    }
}
