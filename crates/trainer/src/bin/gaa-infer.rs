//! `gaa-infer --checkpoint RUN --rgb FRAME --depth FRAME --intrinsics fx,fy,cx,cy|FILE --out DIR`:
//! completes the depth of one frame, or of every frame of two folders paired by file name, and
//! writes depth (PNG mm, EXR m, NPY m), confidence, a PLY point cloud and a picture per frame;
//! `--overwrite` lets it replace an earlier run's files.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Parser;
use indicatif::{ProgressBar, ProgressStyle};
use trainer::infer::{IntrinsicsArg, complete_frame, frames, plan_outputs, read_frame};
use trainer::predict::Predictor;
use trainer::{DeviceSpec, TrainError};

#[derive(Parser)]
#[command(version, about = "Complete the depth of RGB-D frames with a trained GAA-TSO model")]
struct Args {
    /// A run folder (its best checkpoint) or a checkpoint folder.
    #[arg(long)]
    checkpoint: PathBuf,
    /// RGB frame (PNG/JPEG), or a folder of them.
    #[arg(long)]
    rgb: PathBuf,
    /// Raw depth: 16-bit PNG (see --depth-scale) or EXR in metres; a folder when --rgb is one
    /// (frames are paired by file stem).
    #[arg(long)]
    depth: PathBuf,
    /// Camera intrinsics at the frame's resolution: `fx,fy,cx,cy`, or a ClearGrasp .yaml, a
    /// TransCG .npy or a JSON {"fx","fy","cx","cy"} file.
    #[arg(long)]
    intrinsics: IntrinsicsArg,
    /// Metres per unit of a 16-bit depth PNG (0.001 = millimetres; L515 TransCG: 0.00025).
    #[arg(long, default_value_t = 0.001)]
    depth_scale: f32,
    #[arg(long, default_value = "auto")]
    device: String,
    /// Output folder. Files of a frame that exist already are an error unless --overwrite;
    /// inputs are never overwritten.
    #[arg(long)]
    out: PathBuf,
    /// Replace output files left by an earlier run.
    #[arg(long)]
    overwrite: bool,
}

fn run(a: Args) -> Result<(), TrainError> {
    if !(a.depth_scale.is_finite() && a.depth_scale > 0.0) {
        return Err(TrainError::Config("--depth-scale must be a positive number".into()));
    }
    let list = frames(&a.rgb, &a.depth)?;
    if let Some(first) = list.skipped.first() {
        eprintln!(
            "skipped {} image(s) named like this tool's outputs of another frame there (e.g. {})",
            list.skipped.len(),
            first.display()
        );
    }
    let plans = plan_outputs(&list.frames, &a.intrinsics, &a.out, a.overwrite)?;
    let list = list.frames;
    let device = a.device.parse::<DeviceSpec>()?.device()?;
    let (predictor, cfg, dir) = Predictor::from_checkpoint(&a.checkpoint, device)?;
    eprintln!("model: {}", dir.display());
    let bar = ProgressBar::new(list.len() as u64);
    bar.set_style(ProgressStyle::with_template("[{bar:30}] {pos}/{len} frames, {per_sec} {msg}").expect("template"));
    for (f, paths) in list.iter().zip(&plans) {
        bar.set_message(f.name.clone());
        let frame = read_frame(f, a.depth_scale, &a.intrinsics)?;
        let o = complete_frame(&predictor, &cfg.data.preprocess, frame, paths)?;
        bar.println(format!("{}: {} points → {}", f.name, o.points, o.paths.ply.display()));
        bar.inc(1);
    }
    bar.finish_and_clear();
    eprintln!("wrote {} frame(s) to {}", list.len(), a.out.display());
    Ok(())
}

fn main() -> ExitCode {
    trainer::error::exit_code(run(Args::parse()))
}
