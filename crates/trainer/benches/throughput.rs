//! Training and evaluation throughput through the trainer's own step (`step::gradients` + Adam)
//! and predictor, on synthetic scenes, every figure beside the image-only Baseline measured in
//! the same run. Two parts (`--parts full,rows`, both by default):
//!
//! * `full`: 320×240, batch 4, GAA-TSO (ResNet-18, fusion at 1/4, 1/2, 1/1, 2,048 points),
//!   training and evaluation;
//! * `rows`: the synthetic benchmark at its own size (`configs/ablation_starts.toml`: v2 scenes at
//!   96×64, batch 4, MSG-CHN width 16, PMP-Net width 32, 1,024 points), the training step of
//!   every row of Table 5 and Table 6 (`trainer::ablation::rows`), as issue 33's goal is stated
//!   (Ours ≤ 2× the Baseline, +3D ≤ 1.5×). `scripts/bench_pytorch.py` times PyTorch's MSG-CHN
//!   at the same size (docs/performance.md, "Against PyTorch").
//!
//! `cargo bench -p trainer --bench throughput [-- FLAGS]`, with the workspace's shared bench
//! flags (`crates/model/benches/common/args.rs`): `--backends flex,ndarray` (the default),
//! `--steps N` timed training steps (default 2 in `full`, 6 in `rows`), `--no-warmup` skips the
//! untimed warm-up step and batch (for the slow ndarray runs; the CPU backends have no
//! autotuning, so the first step differs only by its allocations), `--no-checkpointing` trains
//! without gradient checkpointing (on by default, as `train.gradient_checkpointing` is in
//! `gaa-train`; the `rows` part follows the config, which leaves it on), `--chunk N` and
//! `--kept-mib N` set `model.gcmf.chunk_pixels` and `model.gcmf.kept_activations_mib` in both
//! parts, `--rows baseline,plus_3d,ours` times only those rows of `rows` (the Baseline always,
//! first).

use std::sync::Arc;
use std::time::Instant;

use burn::optim::AdamConfig;
use burn::tensor::Device;
use data::synthetic::{SceneConfig, SyntheticScenes};
use data::{DepthBatcher, DepthDataset, PreprocessConfig, Sample, SampleSource};
use model::image::{EncoderKind, ImageBranchConfig};
use model::{GaaTsoConfig, InputCloud};
use trainer::config::{RunConfig, TrainConfig};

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

/// Seconds of each of `steps` training steps of `model` (on the autodiff device `ad`) on
/// `samples`, after an untimed warm-up step when `warm_up`, through the trainer's step with
/// `tc`'s loss, λ, points, learning rate and Adam ε; `gt_input` feeds the ground-truth cloud.
fn step_seconds(
    mut model: model::GaaTso,
    tc: &TrainConfig,
    gt_input: bool,
    ad: &Device,
    samples: &[Sample],
    steps: usize,
    warm_up: bool,
) -> Vec<f64> {
    let mut optim = AdamConfig::new().with_epsilon(tc.adam_epsilon).init();
    let batcher = DepthBatcher::fixed(tc.num_points, tc.seed).with_ground_truth_input(gt_input);
    let devices = [ad.clone()];
    let mut run = |model: model::GaaTso| {
        let ctx = StepContext { loss: &tc.loss.image, lambda: tc.lambda, epoch: 1, batcher: &batcher, seed: 0 };
        let (g, _) = gradients(&model, samples.to_vec(), &devices, &ctx).unwrap();
        optim.step_multi(tc.lr, model, g)
    };
    if warm_up {
        model = run(model);
    }
    let mut seconds = Vec::with_capacity(steps);
    for _ in 0..steps {
        let t = Instant::now();
        model = run(model);
        seconds.push(t.elapsed().as_secs_f64());
    }
    seconds
}

/// Training samples/s over `steps` steps (the config's defaults otherwise).
fn train_rate(cfg: &GaaTsoConfig, device: &Device, samples: &[Sample], steps: usize, warm_up: bool) -> f64 {
    let gradient_checkpointing = !bench_args::BenchArgs::get().no_checkpointing;
    let tc = TrainConfig { gradient_checkpointing, ..Default::default() };
    let ad = tc.autodiff(device);
    let t = step_seconds(cfg.init(&ad), &tc, false, &ad, samples, steps, warm_up);
    (steps * B) as f64 / t.iter().sum::<f64>()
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

/// The synthetic benchmark's config, the size issue 33's goal is stated at.
const BENCHMARK_CONFIG: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/ablation_starts.toml");

/// `cfg`'s GCMF settings as `--chunk` and `--kept-mib` give them.
fn gcmf_flags(cfg: &mut GaaTsoConfig) {
    let args = bench_args::BenchArgs::get();
    if let Some(chunk) = args.chunk {
        cfg.gcmf.chunk_pixels = chunk;
    }
    if let Some(mib) = args.kept_mib {
        cfg.gcmf.kept_activations_mib = mib;
    }
}

/// Training samples/s of one row of the benchmark: its config's loss, λ, points, checkpointing
/// and paired image init (`init_seeded`), on the first batch of its training scenes.
fn row_rate(cfg: &RunConfig, device: &Device, samples: &[Sample], steps: usize, warm_up: bool) -> f64 {
    let tc = &cfg.train;
    let ad = tc.autodiff(device);
    let gt_input = cfg.model.input_cloud == InputCloud::GroundTruth;
    let mut t = step_seconds(cfg.model.init_seeded(tc.seed, &ad), tc, gt_input, &ad, samples, steps, warm_up);
    // The median step: a stray slow step (another process, a page-fault burst) moves the mean.
    t.sort_by(f64::total_cmp);
    samples.len() as f64 / t[t.len() / 2]
}

/// Part `rows`: every row of the benchmark at its size, beside the Baseline.
fn rows(devices: &[(&str, Device)], steps: usize, warm_up: bool) {
    let mut base = RunConfig::load(std::path::Path::new(BENCHMARK_CONFIG)).unwrap_or_else(|e| {
        eprintln!("{BENCHMARK_CONFIG}: {e}");
        std::process::exit(1)
    });
    gcmf_flags(&mut base.model);
    let train = data::open_all(&base.data.train).expect("the benchmark's synthetic scenes");
    let set = DepthDataset::new(Arc::from(train), base.data.preprocess.clone()).expect("its preprocessing");
    let samples: Vec<Sample> = (0..base.train.batch_size).map(|i| set.sample(i).unwrap()).collect();
    let p = &base.data.preprocess;
    println!(
        "\nthe benchmark's size ({}): {}×{}, batch {}, {} points; training: median of {steps} steps{}",
        BENCHMARK_CONFIG.rsplit('/').next().unwrap_or(BENCHMARK_CONFIG),
        p.width,
        p.height,
        samples.len(),
        base.train.num_points,
        if warm_up { " after a warm-up" } else { "" }
    );
    println!("{:<8} {:<18} {:<44} {:>13} {:>11}", "backend", "row", "tables", "train samp/s", "× Baseline");
    for (name, device) in devices {
        let mut baseline = None;
        let args = bench_args::BenchArgs::get();
        for (i, row) in trainer::ablation::rows(&base.model).into_iter().enumerate() {
            if i > 0 && !args.row(row.slug) {
                continue;
            }
            let cfg = trainer::ablation::row_config(&base, &row, base.train.seed);
            let rate = row_rate(&cfg, device, &samples, steps, warm_up);
            // The Baseline is the first row; every other row's time is given as a multiple of its.
            let base_rate = *baseline.get_or_insert(rate);
            let tables: Vec<String> = row.labels.iter().map(|(t, l)| format!("{t}: {l}")).collect();
            let tables = tables.join("; ");
            let tables: String = tables.chars().take(44).collect();
            println!("{name:<8} {:<18} {tables:<44} {rate:>13.3} {:>10.2}×", row.slug, base_rate / rate);
        }
    }
}

fn main() {
    trainer::threads::join_pool(); // as `gaa-train` does
    // The binaries' heap settings, so the rows are timed as `gaa-train` runs them.
    trainer::heap::tune();
    let args = bench_args::BenchArgs::get();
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
    if args.part("full", true) {
        full(&devices, args.steps.unwrap_or(2), warm_up);
    }
    if args.part("rows", true) {
        rows(&devices, args.steps.unwrap_or(6), warm_up);
    }
}

/// Part `full`: GAA-TSO at 320×240 beside the Baseline, training and evaluation.
fn full(devices: &[(&str, Device)], steps: usize, warm_up: bool) {
    let image = ImageBranchConfig { encoder: EncoderKind::Resnet18, width: 32, pretrained: None };
    let mut full = GaaTsoConfig { image: image.clone(), ..Default::default() };
    gcmf_flags(&mut full);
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
            let tr = train_rate(cfg, device, &samples, steps, warm_up);
            let ev = eval_rate(cfg, device, &samples, warm_up);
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
