//! The whole network on the GPU code path: wgpu on a software Vulkan adapter (Mesa lavapipe,
//! selected by `scripts/test.sh`), against flex with identical weights.
//!
//! - the rows of the paper's Table 5 (the synthetic benchmark's rows): an evaluation forward at
//!   48×64 gives the same depth and confidence on both backends (measured: within 5e-7 m). Each
//!   run checks Ours and one other row drawn by a seed, which it prints
//!   (`GAA_WGPU_ROW_SEED=N` repeats a draw, `GAA_WGPU_ALL_ROWS=1` checks every row: about
//!   8 min on lavapipe with its shader cache cold, against about 2.5 for the pair);
//! - the image network: one training step (forward, backward, Adam) gives the same loss and the
//!   same updated weights (measured: loss equal, weights within 7e-6);
//! - GCMF's chunks as one recomputed autodiff step (`model::recompute`, the training default):
//!   the same output and gradients as Burn's autodiff through every chunk, on wgpu;
//! - the full model's training step with one PMP-Net step: the same loss, and the same updated
//!   weights wherever the gradient is above rounding (ignored for time);
//! - the full model's training step with three, which does not agree and is not expected to
//!   (ignored; its comment says why).
//!
//! Sized for lavapipe, which runs every kernel on the CPU: MSG-CHN at width 8, PMP-Net at
//! width 16, 128 points, one scene. Built only with `--features wgpu`; without an adapter wgpu
//! cannot start and these tests fail, so the GPU path never silently goes untested.
#![cfg(feature = "wgpu")]

use burn::module::Module;
use burn::optim::{AdamConfig, MultiGradientsParams, SgdConfig};
use burn::store::ModuleRecord;
use burn::tensor::Device;
use data::DepthBatcher;
use model::loss::ImageLossConfig;
use model::{GaaTso, GaaTsoConfig};
use trainer::DeviceSpec;
use trainer::predict::Predictor;
use trainer::run::step::{StepContext, StepLosses, gradients};

mod common;
use common::{synthetic_samples, trained_params};
#[path = "../../model/tests/common/recompute_check.rs"]
mod recompute_check;

const POINTS: usize = 128;

fn wgpu() -> Device {
    DeviceSpec::WgpuCpu.device().expect("wgpu is compiled in")
}

/// The gated ACA (its ops include the ungated one's; flex and ndarray check both).
#[test]
fn recomputed_fusion_chunks_equal_the_tape_on_wgpu() {
    recompute_check::recomputed_gcmf_equals_taped(&wgpu().autodiff(), model::aca::Aggregation::Aca, (8, 2), 1e-5);
}

/// The benchmark's model, shrunk for lavapipe.
fn small(mut cfg: GaaTsoConfig) -> GaaTsoConfig {
    cfg.image.encoder = model::image::EncoderKind::Msgchn;
    cfg.image.width = 8;
    cfg.point.width = 16;
    cfg.validate().unwrap();
    cfg
}

/// Largest absolute difference, and how many entries differ by more than `tol`.
fn compare(a: &[f32], b: &[f32], tol: f32) -> (f32, usize) {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold((0.0f32, 0), |(m, n), v| (m.max(v), n + usize::from(v.is_nan() || v > tol)))
}

/// Eval forward of every Table 5 row (Table 6's rows differ from "Ours" only in the host-side
/// neighbour search). Depth is in metres (~0.5–1.5 here); the tolerance is 1e-5 m. The neighbour
/// search runs on the host from each backend's own depth, so a point right on a ball's border can
/// fall in on one backend and out on the other, and that point's aggregated feature reaches every
/// pixel that samples it through the fusion and the up-sampling: one CI run saw 29 of 3,072
/// pixels (0.9%) differ, by at most 1.5e-4 m, where two local runs of the same draw saw none,
/// and at 7d41267 (flex's products in AVX-512, another rounding) one CI run saw 112 (3.6%), by
/// at most 1.4e-4 m, where two runs after it saw none: the weights were drawn anew in every
/// process then. They are now drawn from a fixed seed per row, so a run is repeatable on a
/// machine, and up to 10% of the pixels may differ by more than 1e-5 m, none by more than 1 cm
/// (a wrong kernel moves most pixels, by far more).
#[test]
fn table5_rows_on_wgpu_equal_flex() {
    let flex = Device::flex();
    let gpu = wgpu();
    let samples = synthetic_samples(1);
    let base = small(GaaTsoConfig::default());
    let table5: Vec<_> =
        trainer::ablation::rows(&base).into_iter().filter(|r| r.labels.iter().any(|(t, _)| *t == "5")).collect();
    let all = std::env::var("GAA_WGPU_ALL_ROWS").is_ok_and(|v| v == "1");
    let seed: u64 = std::env::var("GAA_WGPU_ROW_SEED").ok().and_then(|v| v.parse().ok()).unwrap_or_else(|| {
        std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs())
    });
    let others: Vec<usize> = (0..table5.len()).filter(|&i| table5[i].slug != "ours").collect();
    let drawn = others[(data::seed::mix(&[seed]) % others.len() as u64) as usize];
    let chosen: Vec<_> =
        table5.into_iter().enumerate().filter(|(i, r)| all || r.slug == "ours" || *i == drawn).collect();
    eprintln!(
        "Table 5 rows on wgpu: {} (GAA_WGPU_ROW_SEED={seed}; GAA_WGPU_ALL_ROWS=1 for all)",
        chosen.iter().map(|(_, r)| r.slug).collect::<Vec<_>>().join(", ")
    );
    for (i, row) in chosen {
        let t0 = std::time::Instant::now();
        let cfg = row.model; // already shrunk: the rows derive from `base`
        flex.seed(data::seed::mix(&[0x3D5, i as u64]));
        let record = cfg.init(&flex).into_record();
        let predict = |device: &Device| {
            let net = cfg.init(device).load_record(record.clone());
            Predictor::new(net, device.clone(), POINTS, 0).predict(&samples).unwrap()
        };
        let (a, b) = (predict(&flex), predict(&gpu));
        for (i, (a, b)) in a.iter().zip(&b).enumerate() {
            let (worst, off) = compare(&a.depth, &b.depth, 1e-5);
            eprintln!(
                "{} sample {i}: depth max |Δ| {worst:.2e} m, {off} of {} pixels above 1e-5 ({:.1} s)",
                row.slug,
                a.depth.len(),
                t0.elapsed().as_secs_f64()
            );
            assert!(b.depth.iter().all(|v| v.is_finite()), "{}: non-finite depth on wgpu", row.slug);
            assert!(
                off * 10 <= a.depth.len() && worst <= 1e-2,
                "{}: depth differs, max {worst} m at {off} pixels",
                row.slug
            );
            let (worst, off) = compare(&a.confidence, &b.confidence, 1e-5);
            assert!(
                off * 10 <= a.depth.len() && worst <= 1e-2,
                "{}: confidence differs, max {worst} at {off} pixels",
                row.slug
            );
        }
    }
}

/// One training step of `cfg` on `device` (PMP-Net's noise off, so both backends see the same
/// function), the update made by `update`: the losses, the trained weights after it and the
/// step taken (`w_after − w_before`).
fn step_with(
    device: &Device,
    record: &ModuleRecord,
    cfg: &GaaTsoConfig,
    update: impl FnOnce(GaaTso, MultiGradientsParams) -> GaaTso,
) -> (StepLosses, Vec<f32>, Vec<f32>) {
    let model = cfg.init(device).load_record(record.clone());
    let loss = ImageLossConfig::default();
    let batcher = DepthBatcher::fixed(POINTS, 0);
    let ctx = StepContext { loss: &loss, lambda: 0.01, epoch: 1, batcher: &batcher, seed: 1 };
    let before = trained_params(&model);
    let (grads, l) = gradients(&model, synthetic_samples(1), std::slice::from_ref(device), &ctx).unwrap();
    let after = trained_params(&update(model, grads));
    let step: Vec<f32> = after.iter().zip(&before).map(|(a, b)| a - b).collect();
    (l, after, step)
}

/// One training step of `cfg` with Adam (the trainer's optimiser) at [`LR`].
fn train_step(device: &Device, record: &ModuleRecord, cfg: &GaaTsoConfig) -> (StepLosses, Vec<f32>, Vec<f32>) {
    step_with(device, record, cfg, |model, grads| {
        AdamConfig::new().with_epsilon(1e-8).init().step_multi(LR, model, grads)
    })
}

const LR: f64 = 1e-3;

/// The same step on flex and on wgpu-cpu: the loss to 1e-5 relative, the weights after one
/// Adam step as [`assert_adam_steps_agree`] holds them, and the steps taken (`w_after −
/// w_before`) to 1e-3 relative (L2).
fn check_training_step(mut cfg: GaaTsoConfig) {
    cfg.point.noise = false;
    let record = cfg.init(&Device::flex()).into_record();
    let g = gradient(&Device::flex().autodiff(), &record, &cfg);
    let t0 = std::time::Instant::now();
    let (flex, w_flex, s_flex) = train_step(&Device::flex().autodiff(), &record, &cfg);
    let t1 = std::time::Instant::now();
    let (gpu, w_gpu, s_gpu) = train_step(&wgpu().autodiff(), &record, &cfg);
    eprintln!(
        "loss: flex {flex:?} ({:.1} s), wgpu {gpu:?} ({:.1} s)",
        (t1 - t0).as_secs_f64(),
        t1.elapsed().as_secs_f64()
    );
    let (diff, norm) = s_flex
        .iter()
        .zip(&s_gpu)
        .fold((0f64, 0f64), |(d, n), (a, b)| (d + ((a - b) as f64).powi(2), n + (*a as f64).powi(2)));
    let rel = (diff / norm).sqrt();
    eprintln!("steps differ by {rel:.2e} (relative L2)");
    let (a, b) = (flex.total, gpu.total);
    assert!(b.is_finite() && (a - b).abs() <= 1e-5 * a.abs(), "loss: flex {a}, wgpu {b}");
    assert!(norm > 0.0, "the step did nothing");
    assert_adam_steps_agree(&g, &w_flex, &w_gpu);
    assert!(rel <= 1e-3, "the Adam steps differ by {rel} (relative L2)");
}

/// The weights after one Adam step on two backends, `g` the gradient on the first: to 2e-5
/// for every weight whose gradient is at least 1e-5 of the largest, and at least a quarter of
/// the weights are that. The others may differ by up to `2 · lr`: a first Adam step moves each
/// weight by about `lr · sign(g)`, and below that threshold the sign is increasingly rounding.
/// (The image network's step once had 1 of its 23,822 weights off, by 2.5e-4, when a change of
/// flex's products changed only their rounding.)
fn assert_adam_steps_agree(g: &[f32], w_flex: &[f32], w_gpu: &[f32]) {
    let largest = g.iter().fold(0f32, |m, v| m.max(v.abs()));
    let (mut tested, mut off, mut worst_rest) = (0, 0, 0f32);
    for ((g, a), b) in g.iter().zip(w_flex).zip(w_gpu) {
        let d = (a - b).abs();
        if g.abs() >= 1e-5 * largest {
            tested += 1;
            off += usize::from(d.is_nan() || d > 2e-5);
        } else {
            worst_rest = worst_rest.max(d);
        }
    }
    eprintln!(
        "weights: {tested} of {} with |g| ≥ 1e-5 · {largest:.2e}, {off} of them off by more than 2e-5; \
         the rest differ by up to {worst_rest:.2e}",
        g.len()
    );
    assert_eq!(off, 0, "weights with a gradient above rounding took different Adam steps");
    assert!(worst_rest <= 2.0 * LR as f32 + 1e-6, "an Adam step is at most lr: {worst_rest}");
    assert!(tested * 4 >= g.len(), "at least a quarter of the weights are tested: {tested} of {}", g.len());
}

#[test]
fn one_training_step_of_the_image_network_on_wgpu_equals_flex() {
    let mut cfg = small(GaaTsoConfig::default());
    cfg.point_branch = false;
    cfg.fusion_scales = vec![];
    check_training_step(cfg);
}

/// Not equal, and not expected to be (`cargo test --features wgpu -- --ignored` runs it; about
/// 5 minutes on lavapipe). The evaluation forward of every configuration agrees to 5e-7
/// (above), but in training PMP-Net's batch normalisation uses batch statistics, and at random
/// initialisation on a 128-point cloud those amplify rounding: its first step's displacements
/// differ by 1.1e-4 between flex and ndarray, two CPU backends, and by 2–4e-4 between flex and
/// wgpu, against 1.5e-7 in evaluation (`pmp_net_in_training_mode_differs_by_rounding_only`).
/// From step 2 on, each backend's farthest-point sampling and ball queries run on its own moved
/// points and pick different points, so the function itself differs (step 2's displacements:
/// 2e-2 apart on ndarray, 3e-2 on wgpu, for a largest entry of 0.09): the full model's loss was
/// 21.7128 on flex and 21.7022 on wgpu-cpu. With one PMP-Net step the step agrees
/// (`one_training_step_with_one_pmp_step_equals_flex`), except for the weights whose gradient is
/// zero by construction (19% of them here, 12,667 of 65,711 between flex and ndarray): a first
/// Adam step moves every weight by about `lr · sign(g)`, and their sign is rounding.
#[test]
#[ignore = "the point branch's training step is ill-conditioned at initialisation (see the comment)"]
fn one_training_step_of_the_full_model_on_wgpu_equals_flex() {
    check_training_step(small(GaaTsoConfig::default()));
}

/// The gradient of every trained parameter of `cfg` on `device`, flattened in the order of
/// [`trained_params`]: the step of plain SGD at learning rate 1 is `−g`.
fn gradient(device: &Device, record: &ModuleRecord, cfg: &GaaTsoConfig) -> Vec<f32> {
    let (_, _, step) =
        step_with(device, record, cfg, |model, grads| SgdConfig::new().init().step_multi(1.0, model, grads));
    step.into_iter().map(|s| -s).collect()
}

/// The full model with one PMP-Net step (so no sampling runs on moved points): one training
/// step on wgpu-cpu gives the same loss terms as on flex to 2e-5 relative (measured in four
/// runs: 6.6e-6, 1.8e-6, 1.1e-6 and 4.3e-6 on the total), and the same weights after the Adam
/// step to 2e-5 for every weight whose gradient is at least 1e-5 of the largest (measured from
/// two random initialisations: 30,671 and 27,794 of the 65,711 weights, none off). The others may differ by up to `2 · lr`: a first Adam step moves
/// each weight by about `lr · sign(g)`, and below that threshold the sign is increasingly
/// rounding. Many of them have gradients that are zero by construction in this configuration
/// (batch 1, 128 points; docs/design.md, "Point-branch batch statistics"): the convolution
/// biases before PMP-Net's batch norms, PMP-Net's global level (`sa3`, and `fp3`'s weights for
/// it), and the cross-attention's query and key weights where each pixel's K neighbours are one
/// point repeated (attention over identical keys returns that key's value whatever the
/// weights). Between flex and ndarray no gradient above 1e-5 of the largest changed sign, 1 of
/// 8,218 between 1e-6 and 1e-5, 398 of 3,778 between 1e-7 and 1e-6. Ignored for time (about 4
/// minutes on lavapipe).
#[test]
#[ignore = "about 4 minutes on lavapipe"]
fn one_training_step_with_one_pmp_step_equals_flex() {
    let mut cfg = small(GaaTsoConfig::default());
    cfg.point.steps = 1;
    cfg.point.noise = false;
    let record = cfg.init(&Device::flex()).into_record();
    let g = gradient(&Device::flex().autodiff(), &record, &cfg);
    let (flex, w_flex, _) = train_step(&Device::flex().autodiff(), &record, &cfg);
    let (gpu, w_gpu, _) = train_step(&wgpu().autodiff(), &record, &cfg);
    eprintln!("loss: flex {flex:?}, wgpu {gpu:?}");
    for (name, a, b) in
        [("total", flex.total, gpu.total), ("image", flex.image, gpu.image), ("point", flex.point, gpu.point)]
    {
        assert!(b.is_finite() && (a - b).abs() <= 2e-5 * a.abs(), "{name} loss: flex {a}, wgpu {b}");
    }
    assert_adam_steps_agree(&g, &w_flex, &w_gpu);
}

/// PMP-Net alone, from one cloud, on flex, ndarray and wgpu-cpu, in evaluation (running
/// statistics) and in training (batch statistics, on autodiff devices): evaluation agrees to
/// rounding on all three (measured: 1.5e-7 at most), training differs between the two CPU
/// backends about as much as between flex and wgpu (first step: 1.1e-4 and 3.9e-4 in Δ, whose
/// largest entry is 0.95; second step: 2.1e-2 and 3.1e-2), so the difference is the network's
/// conditioning, not the GPU backend. Ignored for time (about a minute on lavapipe); it prints
/// the per-step differences.
#[test]
#[ignore = "about a minute on lavapipe"]
fn pmp_net_in_training_mode_differs_by_rounding_only() {
    use burn::tensor::{Distribution, Tensor};
    let mut cfg = small(GaaTsoConfig::default());
    cfg.point.noise = false;
    let record = cfg.init(&Device::flex()).into_record();
    let cloud = Tensor::<3>::random([1, POINTS, 3], Distribution::Uniform(-0.3, 0.3), &Device::flex())
        + Tensor::<1>::from_floats([0.0, 0.0, 0.9], &Device::flex()).reshape([1, 1, 3]);
    let cloud = cloud.into_data();
    let run = |device: &Device| {
        let net = cfg.init(device).load_record(record.clone());
        let pts = Tensor::<3>::from_data(cloud.clone(), device);
        let steps = net.point.expect("the full model has a point branch").forward(pts, true);
        steps.into_iter().map(|s| s.delta.try_to_vec_as::<f32>().unwrap()).collect::<Vec<_>>()
    };
    let mut first_step = Vec::new();
    for training in [false, true] {
        let on = |d: Device| if training { d.autodiff() } else { d };
        let flex = run(&on(Device::flex()));
        for (name, other) in [("ndarray", run(&on(trainer::ndarray_device()))), ("wgpu", run(&on(wgpu())))] {
            for (k, (a, b)) in flex.iter().zip(&other).enumerate() {
                let diff = compare(a, b, 0.0).0;
                eprintln!("training {training}, flex vs {name}, step {}: Δ max |diff| {diff:.2e}", k + 1);
                if k == 0 {
                    first_step.push((training, diff));
                }
            }
        }
    }
    for (training, diff) in first_step {
        let bound = if training { 1e-3 } else { 1e-5 };
        assert!(diff <= bound, "training {training}: the first step differs by {diff} (bound {bound})");
    }
}
