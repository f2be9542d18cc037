//! `gaa-synth --out DIR --scenes N --seed S [--width W --height H] [--style v1|v2] [--preview]`:
//! writes synthetic tabletop scenes with transparent and specular objects in the TransCG layout.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Parser;
use data::synthetic::{SceneConfig, SceneStyle, WriteOptions, write_transcg_reporting};
use indicatif::{ProgressBar, ProgressStyle};

#[derive(Parser)]
#[command(version, about = "Write synthetic RGB-D scenes with transparent and specular objects (TransCG layout)")]
struct Args {
    /// Output folder (the TransCG root: metadata.json, camera_intrinsics/, scene*/).
    #[arg(long)]
    out: PathBuf,
    /// Number of scenes (one view each).
    #[arg(long, default_value_t = 100)]
    scenes: usize,
    /// Seed: the same seed gives the same files, byte for byte.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Image width in pixels.
    #[arg(long, default_value_t = 640)]
    width: usize,
    /// Image height in pixels.
    #[arg(long, default_value_t = 480)]
    height: usize,
    /// Horizontal field of view in degrees.
    #[arg(long, default_value_t = 69.0)]
    fov: f32,
    /// The generator: v1 (the first reports') or v2 (closer camera, larger objects, a sensor
    /// that keeps rims and labels, flying pixels, refraction; docs/datasets.md).
    #[arg(long, value_enum, default_value = "v1")]
    style: Style,
    /// Also write preview/scene{N}.png panels (RGB | raw | GT | mask).
    #[arg(long)]
    preview: bool,
    /// No progress bar and no final line (errors are still printed).
    #[arg(long)]
    quiet: bool,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum Style {
    V1,
    V2,
}

fn main() -> ExitCode {
    trainer::logging::init();
    let a = Args::parse();
    let style = match a.style {
        Style::V1 => SceneStyle::V1,
        Style::V2 => SceneStyle::V2,
    };
    let cfg = SceneConfig { width: a.width, height: a.height, fov_x_deg: a.fov, style, ..Default::default() };
    let opts = WriteOptions { scenes: a.scenes, seed: a.seed, preview: a.preview };
    let bar = if a.quiet { ProgressBar::hidden() } else { ProgressBar::new(a.scenes as u64) };
    bar.set_style(
        ProgressStyle::with_template("rendering [{bar:30}] {pos}/{len} scenes, {per_sec}, eta {eta}")
            .expect("a valid template")
            .progress_chars("=> "),
    );
    let result = write_transcg_reporting(&a.out, &cfg, &opts, &|| bar.inc(1));
    bar.finish_and_clear();
    match result {
        Ok(()) => {
            if !a.quiet {
                eprintln!("wrote {} scenes to {}", a.scenes, a.out.display());
            }
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
