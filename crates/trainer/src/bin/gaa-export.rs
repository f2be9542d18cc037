//! `gaa-export --checkpoint RUN --out model.safetensors [--overwrite]`: writes a trained network
//! as a `.safetensors` file with PyTorch-style names, and the run's config beside it
//! (`model.toml`), for PyTorch tools and for `gaa-eval`/`gaa-infer --checkpoint model.safetensors`.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Parser;
use trainer::TrainError;
use trainer::checkpoint::export::export;

#[derive(Parser)]
#[command(
    version,
    about = "Export a trained GAA-TSO network to .safetensors (PyTorch-style names) with its config beside it"
)]
struct Args {
    /// A trained model: a run folder (its best checkpoint) or a checkpoint folder.
    #[arg(long)]
    checkpoint: PathBuf,
    /// The weight file to write (`.safetensors`); the config goes beside it as `<name>.toml`.
    #[arg(long)]
    out: PathBuf,
    /// Replace existing files at --out and beside it.
    #[arg(long)]
    overwrite: bool,
    /// Print nothing but errors.
    #[arg(long)]
    quiet: bool,
    #[command(flatten)]
    trust: trainer::checkpoint::TrustArg,
}

fn run(a: Args) -> Result<(), TrainError> {
    a.trust.apply();
    let s = export(&a.checkpoint, &a.out, a.overwrite)?;
    if !a.quiet {
        eprintln!("model: {}", s.checkpoint.display());
        eprintln!("wrote {} ({} tensors, {} parameters)", s.weights.display(), s.tensors, s.parameters);
        eprintln!("wrote {}", s.config.display());
    }
    Ok(())
}

fn main() -> ExitCode {
    trainer::logging::init();
    trainer::error::exit_code(run(Args::parse()))
}
