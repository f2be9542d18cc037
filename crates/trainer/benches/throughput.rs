//! Training and evaluation throughput at 320×240, batch 4, through the trainer's own step
//! (`step::gradients` + Adam) and predictor, on synthetic scenes: GAA-TSO (ResNet-18, fusion at
//! 1/4, 1/2, 1/1, 2,048 points) beside the image-only Baseline measured in the same run.
//!
//! `cargo bench -p trainer --bench throughput [-- FLAGS]`, with the workspace's shared bench
//! flags (`crates/model/benches/common/args.rs`): `--backends flex,ndarray` (the default),
//! `--steps N` timed training steps (default 2), `--no-warmup` skips the untimed warm-up step
//! and batch (for the slow ndarray runs; the CPU backends have no autotuning, so the first step
//! differs only by its allocations), `--no-checkpointing` trains without gradient checkpointing
//! (on by default, as `train.gradient_checkpointing` is in `gaa-train`).

use std::sync::Arc;
use std::time::Instant;

use burn::optim::AdamConfig;
use burn::tensor::Device;
use data::synthetic::{SceneConfig, SyntheticScenes};
use data::{DepthBatcher, DepthDataset, PreprocessConfig, Sample, SampleSource};
use model::GaaTsoConfig;
use model::image::{EncoderKind, ImageBranchConfig};
use model::loss::ImageLossConfig;
use trainer::config::TrainConfig;

#[path = "../../model/benches/common/args.rs"]
mod bench_args;
use trainer::predict::Predictor;
use trainer::run::step::{StepContext, gradients};

const B: usize = 4;

fn batch() -> Vec<Sample> {
    let source: Arc<dyn SampleSource> = Arc::new(SyntheticScenes::new(SceneConfig::default(), B, 11));
    let ds = DepthDataset::new(source, PreprocessConfig::default()).unwrap();
    (0..B).map(|i| ds.sample(i).unwrap()).collect()
}

/// Training samples/s over `steps` steps after a warm-up step.
fn train_rate(cfg: &GaaTsoConfig, device: &Device, samples: &[Sample], steps: usize, warm_up: bool) -> f64 {
    let gradient_checkpointing = !bench_args::BenchArgs::get().no_checkpointing;
    let ad = TrainConfig { gradient_checkpointing, ..Default::default() }.autodiff(device);
    let mut model = cfg.init(&ad);
    let mut optim = AdamConfig::new().with_epsilon(1e-8).init();
    let loss = ImageLossConfig::default();
    let batcher = DepthBatcher::default();
    let devices = [ad];
    let mut run = |model: model::GaaTso| {
        let ctx = StepContext { loss: &loss, lambda: 0.01, epoch: 1, batcher: &batcher, seed: 0 };
        let (g, _) = gradients(&model, samples.to_vec(), &devices, &ctx).unwrap();
        optim.step_multi(1e-3, model, g)
    };
    if warm_up {
        model = run(model);
    }
    let t = Instant::now();
    for _ in 0..steps {
        model = run(model);
    }
    (steps * B) as f64 / t.elapsed().as_secs_f64()
}

/// Evaluation samples/s (forward without autodiff, outputs read back) over two batches.
fn eval_rate(cfg: &GaaTsoConfig, device: &Device, samples: &[Sample], warm_up: bool) -> f64 {
    let p = Predictor::new(cfg.init(device), device.clone(), 2048, 0);
    if warm_up {
        drop(p.predict(samples).unwrap());
    }
    let t = Instant::now();
    for _ in 0..2 {
        drop(p.predict(samples).unwrap());
    }
    (2 * B) as f64 / t.elapsed().as_secs_f64()
}

fn main() {
    let args = bench_args::BenchArgs::get();
    let steps = args.steps.unwrap_or(2);
    let warm_up = !args.no_warmup;
    let mut devices = Vec::new();
    for name in args.backends.iter().map(|b| b.trim()) {
        match name {
            "flex" => devices.push(("flex", Device::flex())),
            "ndarray" => devices.push(("ndarray", trainer::ndarray_device())),
            other => {
                eprintln!("--backends: unknown backend {other:?} (flex, ndarray)");
                std::process::exit(2);
            }
        }
    }
    let image = ImageBranchConfig { encoder: EncoderKind::Resnet18, width: 32, pretrained: None };
    let full = GaaTsoConfig { image: image.clone(), ..Default::default() };
    let base = GaaTsoConfig { image, point_branch: false, fusion_scales: vec![], ..Default::default() };
    let samples = batch();
    println!(
        "320×240, batch {B}; training: {steps} timed steps, evaluation: 2 batches, {}",
        if warm_up { "each after a warm-up" } else { "without a warm-up" }
    );
    println!("{:<8} {:<9} {:>14} {:>14}", "backend", "model", "train samp/s", "eval samp/s");
    for (name, device) in devices {
        let mut rates = Vec::new();
        for (label, cfg) in [("Baseline", &base), ("GAA-TSO", &full)] {
            let tr = train_rate(cfg, &device, &samples, steps, warm_up);
            let ev = eval_rate(cfg, &device, &samples, warm_up);
            println!("{name:<8} {label:<9} {tr:>14.3} {ev:>14.3}");
            rates.push((tr, ev));
        }
        println!(
            "{name:<8} GAA-TSO / Baseline: training {:.3}×, evaluation {:.3}×",
            rates[1].0 / rates[0].0,
            rates[1].1 / rates[0].1
        );
    }
}
