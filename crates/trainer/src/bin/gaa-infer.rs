//! `gaa-infer --checkpoint RUN --rgb FRAME --depth FRAME --intrinsics fx,fy,cx,cy|FILE --out DIR`:
//! completes the depth of one frame, or of every frame of two folders paired by file name, and
//! writes depth (PNG mm, EXR m, NPY m), confidence, a PLY point cloud and a picture per frame;
//! `--overwrite` lets it replace an earlier run's files.

use std::io::IsTerminal;
use std::path::PathBuf;
use std::process::ExitCode;

use clap::Parser;
use indicatif::{ProgressBar, ProgressStyle};
use infer::Completer;
use infer::frames::{IntrinsicsArg, attach_masks, complete_frame, frames, plan_outputs, read_frame};
use trainer::{DeviceArg, DeviceSpec, TrainError};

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
    /// Device (auto: CUDA, then wgpu, where built in and found; else flex).
    #[arg(long, default_value = "auto", value_parser = DeviceArg)]
    device: DeviceSpec,
    /// Keep the sensor's depth wherever it is valid and within M metres of the completion (the
    /// sensor's detail where the model agrees with it; the completion on glass, metal, holes).
    #[arg(long, value_name = "M")]
    keep_raw: Option<f32>,
    /// Keep the sensor's valid depth everywhere outside an object mask (non-zero = transparent or
    /// specular object, e.g. from a segmentation network): the completion only on the objects and
    /// in the sensor's holes. A mask image for one frame, or a folder of them paired by file stem.
    #[arg(long, value_name = "MASK")]
    keep_raw_outside: Option<PathBuf>,
    /// No progress bar; only errors and the final line.
    #[arg(long)]
    quiet: bool,
    #[command(flatten)]
    trust: trainer::checkpoint::TrustArg,
    /// Output folder. Files of a frame that exist already are an error unless --overwrite;
    /// inputs are never overwritten.
    #[arg(long)]
    out: PathBuf,
    /// Replace output files left by an earlier run.
    #[arg(long)]
    overwrite: bool,
}

fn run(a: Args) -> Result<(), TrainError> {
    a.trust.apply();
    if !(a.depth_scale.is_finite() && a.depth_scale > 0.0) {
        return Err(TrainError::Usage("--depth-scale must be a positive number".into()));
    }
    let mut list = frames(&a.rgb, &a.depth)?;
    if let Some(masks) = &a.keep_raw_outside {
        attach_masks(&mut list.frames, masks)?;
    }
    if let Some(first) = list.skipped.first() {
        eprintln!(
            "skipped {} image(s) named like this tool's outputs of another frame there (e.g. {})",
            list.skipped.len(),
            first.display()
        );
    }
    let plans = plan_outputs(&list.frames, &a.intrinsics, &a.out, a.overwrite)?;
    let list = list.frames;
    if let Some(m) = a.keep_raw
        && !(m.is_finite() && m >= 0.0)
    {
        return Err(TrainError::Usage("--keep-raw must be a distance in metres, ≥ 0".into()));
    }
    let device = a.device.open(a.quiet)?;
    let (mut completer, dir) = Completer::from_checkpoint(&a.checkpoint, device)?;
    completer.options.keep_raw = a.keep_raw;
    completer.options.keep_raw_outside_mask = a.keep_raw_outside.is_some();
    if !a.quiet {
        eprintln!("model: {}", dir.display());
    }
    let bar = if a.quiet { ProgressBar::hidden() } else { ProgressBar::new(list.len() as u64) };
    bar.set_style(ProgressStyle::with_template("[{bar:30}] {pos}/{len} frames, {per_sec} {msg}").expect("template"));
    let mut times = Vec::with_capacity(list.len());
    for (f, paths) in list.iter().zip(&plans) {
        bar.set_message(f.name.clone());
        let frame = read_frame(f, a.depth_scale, &a.intrinsics)?;
        let drop = completer.preprocess().range_drop(&frame.raw_depth);
        let o = complete_frame(&completer, &frame, paths)?;
        times.push(o.completion);
        let mut line = format!("{}: {} points → {}", f.name, o.points, o.paths.ply.display());
        if drop.near + drop.far > 0 {
            let warning = if drop.is_warning() { "warning: " } else { "" };
            let range = format!("{warning}{}", drop.describe(&f.name, completer.preprocess()));
            // A drop that looks like a mistake (the objects' side, or nearly all) is a warning,
            // even with --quiet.
            if a.quiet && drop.is_warning() {
                eprintln!("{range}");
            }
            line = format!("{line}\n  {range}");
        }
        match (a.quiet, std::io::stderr().is_terminal()) {
            (true, _) => {}
            (false, true) => bar.println(line),
            // Without a terminal the bar draws nothing, and prints nothing either.
            (false, false) => eprintln!("{line}"),
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    if let Some(latency) = infer::latency::Latency::of(&times)
        && !a.quiet
    {
        eprintln!("{}", latency.describe());
    }
    eprintln!("wrote {} frame(s) to {}", list.len(), a.out.display());
    Ok(())
}

fn main() -> ExitCode {
    let heap = trainer::heap::tune();
    trainer::logging::init();
    tracing::debug!(?heap, "heap thresholds");
    trainer::error::exit_code(run(Args::parse()))
}
