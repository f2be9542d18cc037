//! The whole GAA-TSO network: every ablation config of the paper's Tables 5 and 6 builds and
//! runs at 48×64, every parameter of the full model gets a gradient from `L = L_I + λ·L_P`, a
//! frame without valid raw depth runs, the network fits a fixed batch, and a seeded device
//! repeats its draws.

use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams};
use burn::tensor::{Device, Distribution, Tensor, TensorData};
use geom::Intrinsics;
use model::loss::ImageLossConfig;
use model::{GaaTso, GaaTsoConfig, full_loss};

mod common;
use common::GradCheck;

const H: usize = 48;
const W: usize = 64;
const N: usize = 512;

/// The `[model]` table of each shipped ablation config.
fn ablations() -> Vec<(String, GaaTsoConfig)> {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/ablations");
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).unwrap() {
        let p = entry.unwrap().path();
        let v: toml::Value = toml::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
        let model = v.get("model").cloned().unwrap_or(toml::Value::Table(Default::default()));
        let mut cfg: GaaTsoConfig = model.try_into().unwrap();
        cfg.image.encoder = model::image::EncoderKind::Msgchn; // small and fast for the tests
        cfg.validate().unwrap();
        out.push((p.file_name().unwrap().to_string_lossy().into_owned(), cfg));
    }
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out
}

struct Inputs {
    rgb: Tensor<4>,
    raw: Tensor<4>,
    gt: Tensor<4>,
    mask: Tensor<4>,
    points: Tensor<3>,
    gt_points: Tensor<3>,
    cameras: Vec<Intrinsics>,
}

/// A plane with a box on it; raw depth missing on the box; clouds back-projected.
fn inputs(b: usize, device: &Device) -> Inputs {
    let k = Intrinsics { fx: 60.0, fy: 60.0, cx: 31.5, cy: 23.5 };
    let mut gt = Vec::new();
    let mut mask = Vec::new();
    for i in 0..b {
        for y in 0..H {
            for x in 0..W {
                let on_box = (20..40).contains(&x) && (14..30).contains(&y);
                mask.push(on_box as u8 as f32);
                gt.push(if on_box { 0.75 } else { 0.8 + 0.004 * y as f32 + 0.01 * i as f32 });
            }
        }
    }
    let raw: Vec<f32> = gt.iter().zip(&mask).map(|(&z, &m)| if m > 0.0 { 0.0 } else { z }).collect();
    let cloud = |depth: &[f32]| -> Vec<f32> {
        let mut pts = Vec::new();
        for i in 0..b {
            let all = geom::back_project_depth(&depth[i * H * W..(i + 1) * H * W], W, H, &k, None).unwrap();
            pts.extend((0..N).flat_map(|j| all.points[(j * 7) % all.len()]));
        }
        pts
    };
    let t4 = |v: Vec<f32>| Tensor::<4>::from_data(TensorData::new(v, [b, 1, H, W]), device);
    let t3 = |v: Vec<f32>| Tensor::<3>::from_data(TensorData::new(v, [b, N, 3]), device);
    Inputs {
        rgb: Tensor::random([b, 3, H, W], Distribution::Uniform(0.0, 1.0), device),
        points: t3(cloud(&raw)),
        gt_points: t3(cloud(&gt)),
        raw: t4(raw),
        gt: t4(gt),
        mask: t4(mask),
        cameras: vec![k; b],
    }
}

fn forward(net: &GaaTso, x: &Inputs, training: bool) -> model::GaaTsoOutput {
    net.forward(x.rgb.clone(), x.raw.clone(), x.points.clone(), &x.cameras, training)
}

fn loss(net: &GaaTso, x: &Inputs, cfg: &ImageLossConfig) -> model::FullLoss {
    let out = forward(net, x, true);
    let b = x.cameras.len();
    full_loss(cfg, 0.01, &out, x.gt.clone(), x.mask.clone(), x.gt_points.clone(), &vec![true; b], 1).unwrap()
}

fn check_configs(device: &Device, which: fn(usize) -> bool) {
    device.seed(0x4398); // the same draws in every run
    let x = inputs(2, device);
    for (name, cfg) in ablations().into_iter().enumerate().filter(|(i, _)| which(*i)).map(|(_, c)| c) {
        let net = cfg.init(device);
        let out = forward(&net, &x, false);
        assert_eq!(out.image.depth().dims(), [2, 1, H, W], "{name}");
        assert_eq!(out.points.len(), if cfg.point_branch { 3 } else { 0 }, "{name}");
        for s in &cfg.fusion_scales {
            assert!(out.neighbour_counts[s.stage()].is_some(), "{name}: stage {s:?} fused");
        }
        assert!(out.image.depth().into_data().try_to_vec::<f32>().unwrap().iter().all(|v| v.is_finite()), "{name}");
    }
}

#[test]
fn every_ablation_config_runs_at_48x64() {
    check_configs(&Device::flex(), |_| true);
}

/// `crate::ops`'s policy: the whole network's evaluation forward on the host kernels equals
/// Burn's ops everywhere (`Policy::Reference`), for every ablation config, on flex. Each kernel
/// is held to 1e-5 against its Burn ops alone (the unit tests of `crate::ops` and the layers);
/// through the cascade's dozens of layers at random initialisation the rounding differences add
/// up (1e-7 to 1e-4 measured, varying with the draw, with the same ACA neighbours on both
/// paths), so the whole network is held to 1e-3: enough for a wiring fault (a kernel given
/// another layer's weights, a policy not passed on), which shows at 1e-2 and more.
#[test]
fn the_host_kernels_give_the_reference_forward_for_every_config() {
    use model::ops::Policy;
    let device = Device::flex();
    device.seed(0xF412); // the same draws in every run
    let x = inputs(2, &device);
    for (name, cfg) in ablations() {
        let net = cfg.init(&device);
        let run = |policy| {
            let out = net.forward_with(x.rgb.clone(), x.raw.clone(), x.points.clone(), &x.cameras, false, policy);
            (out.image.depth().into_data().try_to_vec::<f32>().unwrap(), out.neighbour_counts)
        };
        let ((host, counts_host), (reference, counts_reference)) = (run(Policy::Host), run(Policy::Reference));
        assert_eq!(counts_host, counts_reference, "{name}: the same neighbours on both paths");
        let worst = host.iter().zip(&reference).map(|(a, b)| (a - b).abs() / (1.0 + b.abs())).fold(0f32, f32::max);
        eprintln!("{name}: largest relative difference {worst:e}");
        assert!(worst <= 1e-3, "{name}: the host kernels differ from Burn's ops by {worst:e}");
    }
}

#[test]
fn the_baseline_and_the_full_model_run_on_ndarray() {
    // ndarray is several times slower than flex: two configs (Baseline, GCMF at every scale).
    check_configs(&common::ndarray_device(), |i| i <= 1); // sorted: table5_baseline, table5_gcmf_all
}

/// Table 5's rows are increments: wherever the point branch is on, the completed depth depends
/// on the cloud (so the row can differ from the Baseline), and every parameter — PMP-Net, plain
/// fusion, ACA, GCMF — gets a gradient from the loss.
#[test]
fn every_point_branch_config_depends_on_the_cloud_and_trains_every_parameter() {
    let plain = Device::flex();
    plain.seed(0x114C); // the same draws in every run
    let device = plain.clone().autodiff();
    // 128 of the 512 points: PMP-Net's cost scales with them, and every path is still exercised.
    let mut x = inputs(1, &device);
    x.points = x.points.slice([0..1, 0..128, 0..3]);
    x.gt_points = x.gt_points.slice([0..1, 0..128, 0..3]);
    let mut moved = inputs(1, &device);
    moved.rgb = x.rgb.clone();
    moved.gt_points = x.gt_points.clone();
    // The same cloud pulled 5 cm towards the camera, and shuffled in x.
    moved.points = x.points.clone().flip([1])
        - Tensor::<3>::from_data(TensorData::new(vec![0.0f32, 0.0, 0.05], [1, 1, 3]), &device);
    let mut checked = 0;
    for (name, mut cfg) in ablations() {
        if !cfg.point_branch {
            continue;
        }
        cfg.image.width = 16;
        cfg.point.noise = false;
        let net = cfg.init(&device);
        let depth = |x: &Inputs| forward(&net, x, false).image.depth().into_data().try_to_vec::<f32>().unwrap();
        let (a, b) = (depth(&x), depth(&moved));
        let change = a.iter().zip(&b).map(|(p, q)| (p - q).abs()).fold(0.0f32, f32::max);
        assert!(change > 1e-6, "{name}: the depth output does not depend on the cloud");
        every_parameter_has_a_gradient(&name, &net, loss(&net, &x, &ImageLossConfig::default()));
        checked += 1;
    }
    assert_eq!(checked, 8, "every shipped config but the Baseline has the point branch");
}

/// Every parameter of the full model with `encoder` and PMP-Net at `point_width` gets a
/// gradient from a batch of `batch`, built on `device` and moved onto its autodiff device with
/// `to_device` (which keeps the backend's primitive: the inputs read as untracked, and the
/// network's host paths must still leave the tracked layers to Burn's ops).
fn check_gradients(device: &Device, encoder: model::image::EncoderKind, point_width: usize, batch: usize) {
    device.seed(0xFC7F); // the same draws in every run
    let plain = device.clone();
    let device = device.clone().autodiff();
    let cfg = GaaTsoConfig {
        image: model::image::ImageBranchConfig { encoder, width: 32, pretrained: None },
        point: model::point::PmpConfig { width: point_width, ..Default::default() },
        ..Default::default()
    };
    let net = cfg.init(&device);
    let x = moved(&inputs(batch, &plain), &device);
    assert!(!x.rgb.is_autodiff(), "the case this checks: inputs that read as untracked");
    let l = loss(&net, &x, &ImageLossConfig::default());
    assert!(l.point.is_some());
    let seen = every_parameter_has_a_gradient("the full model", &net, l);
    assert!(seen > 100, "{seen}");
}

/// `x` with every tensor moved onto `device`.
fn moved(x: &Inputs, device: &Device) -> Inputs {
    Inputs {
        rgb: x.rgb.clone().to_device(device),
        raw: x.raw.clone().to_device(device),
        gt: x.gt.clone().to_device(device),
        mask: x.mask.clone().to_device(device),
        points: x.points.clone().to_device(device),
        gt_points: x.gt_points.clone().to_device(device),
        cameras: x.cameras.clone(),
    }
}

/// Backpropagates `l` and checks every parameter of `net` got a gradient; returns how many
/// parameters were seen.
fn every_parameter_has_a_gradient(name: &str, net: &GaaTso, l: model::FullLoss) -> usize {
    let grads = GradientsParams::from_grads(l.total.backward(), net);
    let mut check = GradCheck::new(&grads);
    net.visit(&mut check);
    assert!(
        check.bad.is_empty(),
        "{name}: {} of {} parameters without a gradient: {:?}",
        check.bad.len(),
        check.seen,
        check.bad
    );
    check.seen
}

#[test]
fn every_parameter_of_the_full_model_gets_a_gradient() {
    check_gradients(&Device::flex(), model::image::EncoderKind::Resnet18, model::point::REFERENCE_WIDTH, 2);
}

/// The same on ndarray, sized for its slower convolutions: one image, PMP-Net at width 32 (the
/// same layers, narrower).
#[test]
fn every_parameter_of_the_full_model_gets_a_gradient_on_ndarray() {
    check_gradients(&common::ndarray_device(), model::image::EncoderKind::Msgchn, 32, 1);
}

#[test]
fn gradient_checkpointing_gives_the_same_gradients() {
    // The trainer's default: Burn's balanced checkpointing recomputes element-wise results in
    // the backward pass. Same network, same inputs.
    let plain = Device::flex();
    plain.seed(0x6E7A); // the same draws in every run
    let (ad, ck) = (plain.clone().autodiff(), plain.clone().autodiff().gradient_checkpointing());
    let cfg = GaaTsoConfig {
        image: model::image::ImageBranchConfig {
            encoder: model::image::EncoderKind::Msgchn,
            width: 16,
            pretrained: None,
        },
        ..Default::default()
    };
    let net = cfg.init(&ad);
    let x = inputs(1, &plain);
    let grads_on = |device: Device| {
        let net = net.clone().fork(&device);
        let x = moved(&x, &device);
        // Without PMP-Net's training noise: the backend's generator is shared with the tests
        // running beside this one, so reseeding would not give both passes the same noise.
        let out = forward(&net, &x, false);
        let l = full_loss(
            &ImageLossConfig::default(),
            0.01,
            &out,
            x.gt.clone(),
            x.mask.clone(),
            x.gt_points.clone(),
            &[true],
            1,
        )
        .unwrap();
        let grads = GradientsParams::from_grads(l.total.backward(), &net);
        let mut v = common::GradValues { grads: &grads, values: Vec::new() };
        net.visit(&mut v);
        v.values
    };
    let a = grads_on(ad);
    let b = grads_on(ck);
    assert_eq!(a.len(), b.len());
    for (i, (a, b)) in a.iter().zip(&b).enumerate() {
        assert_eq!(a.len(), b.len(), "parameter {i}");
        let diff: f32 = a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum::<f32>().sqrt();
        let norm: f32 = a.iter().map(|x| x * x).sum::<f32>().sqrt();
        assert!(diff <= 1e-5 * norm.max(1e-12), "parameter {i}: |Δ| {diff} of |g| {norm}");
    }
}

#[test]
fn a_frame_without_valid_raw_depth_runs() {
    let device = Device::flex();
    device.seed(0x245C); // the same draws in every run
    let net = GaaTsoConfig {
        image: model::image::ImageBranchConfig {
            encoder: model::image::EncoderKind::Msgchn,
            width: 32,
            pretrained: None,
        },
        ..Default::default()
    }
    .init(&device);
    let mut x = inputs(1, &device);
    x.raw = x.raw.zeros_like();
    x.points = x.points.zeros_like(); // the batcher's zeros + flag for an empty cloud
    let out = forward(&net, &x, false);
    for t in [out.image.depth(), out.image.confidence()] {
        assert!(t.into_data().try_to_vec::<f32>().unwrap().iter().all(|v| v.is_finite()));
    }
    assert!(out.points[2].points.clone().into_data().try_to_vec::<f32>().unwrap().iter().all(|v| v.is_finite()));
}

/// The full model trains: fifty Adam steps on one batch halve its loss (MSG-CHN, PMP-Net at
/// width 32, as in the synthetic ablation benchmark).
#[test]
fn fifty_adam_steps_halve_the_full_loss() {
    let device = Device::flex().autodiff();
    device.seed(0x62CE); // the same draws in every run
    let cfg = GaaTsoConfig {
        image: model::image::ImageBranchConfig {
            encoder: model::image::EncoderKind::Msgchn,
            width: 32,
            pretrained: None,
        },
        point: model::point::PmpConfig { width: 32, ..Default::default() },
        ..Default::default()
    };
    let mut net = cfg.init(&device);
    let x = inputs(1, &device);
    let loss_cfg = ImageLossConfig { confidence_beta: 0.0, ..Default::default() };
    let mut optim = AdamConfig::new().with_epsilon(1e-8).init();
    let mut losses = Vec::new();
    for _ in 0..50 {
        let l = loss(&net, &x, &loss_cfg).total;
        losses.push(l.clone().into_data().try_to_vec::<f32>().unwrap()[0]);
        let grads = GradientsParams::from_grads(l.backward(), &net);
        net = optim.step(1e-3, net, grads);
    }
    eprintln!("loss: {:.4} at step 1, {:.4} at step 50", losses[0], losses[49]);
    assert!(losses[49] < losses[0] / 2.0, "{losses:?}");
    let _ = net.num_params();
}

/// GCMF's chunks in training are one recomputed step (`model::recompute`): the same output and
/// gradients as Burn's autodiff through every chunk, gated and ungated, under plain autodiff
/// and the balanced checkpointing the trainer uses, on flex and ndarray, whose forward and
/// backward take the host chunk (the trainer's wgpu tests check wgpu, which takes Burn ops).
#[test]
fn recomputed_fusion_chunks_equal_the_tape() {
    use model::aca::Aggregation;
    let flex = Device::flex();
    let devices =
        [flex.clone().autodiff(), flex.autodiff().gradient_checkpointing(), common::ndarray_device().autodiff()];
    // Widths a multiple of eight and not, on every vector path of this CPU (the host chunk's).
    for level in geom::SimdLevel::available() {
        geom::set_simd_level(level);
        for device in &devices {
            for aggregation in [Aggregation::Aca, Aggregation::Knn, Aggregation::None] {
                for width in [(8, 2), (12, 3)] {
                    common::recompute_check::recomputed_gcmf_equals_taped(device, aggregation, width, 1e-5);
                }
            }
        }
    }
    geom::set_simd_level(geom::detected_simd_level());
}

/// A small model whose fusion paths start as the identity (docs/design.md, "Starts that are the
/// Baseline") and the paired control: the Baseline's image branch with the fused rows'
/// pre-fusion heads, no point branch.
fn paired_configs(start: model::fusion::FusionStart) -> (GaaTsoConfig, GaaTsoConfig) {
    let mut fused = GaaTsoConfig::default();
    fused.image.encoder = model::image::EncoderKind::Msgchn;
    fused.image.width = 8;
    fused.gcmf.heads = 2;
    fused.point.width = 16;
    fused.point.zero_init_displacement = true;
    fused.fusion_start = start;
    let control =
        GaaTsoConfig { point_branch: false, fusion_scales: vec![], pre_heads_everywhere: true, ..fused.clone() };
    (fused, control)
}

fn depth_of(cfg: &GaaTsoConfig, seed: u64, x: &Inputs, device: &Device) -> Vec<f32> {
    let net = cfg.init_seeded(seed, device);
    forward(&net, x, false).image.depth().into_data().try_to_vec::<f32>().unwrap()
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

/// Rows that share a seed start from the same image weights: the Baseline and the control
/// (whose pre-fusion heads feed nothing without a point branch) give the same depth, and
/// another seed gives another.
#[test]
fn seeded_rows_share_their_image_weights() {
    let device = Device::flex();
    let x = inputs(1, &device);
    let (_, control) = paired_configs(model::fusion::FusionStart::Rezero);
    let baseline = GaaTsoConfig { pre_heads_everywhere: false, ..control.clone() };
    let a = depth_of(&baseline, 7, &x, &device);
    assert_eq!(a, depth_of(&control, 7, &x, &device), "same seed, same trunk");
    assert_eq!(a, depth_of(&baseline, 7, &x, &device), "reproducible");
    assert!(max_diff(&a, &depth_of(&baseline, 8, &x, &device)) > 1e-4, "another seed, other weights");
}

/// With the zero-init displacement and an identity fusion start, every fused row computes the
/// control's depth before its first step (+3D, GCMF at 1/4 with plain fusion elsewhere, GCMF
/// everywhere); Burn's default start does not.
#[test]
fn identity_starts_make_every_fused_row_start_as_its_control() {
    use model::Scale::{Full, Half, Quarter};
    use model::fusion::FusionStart;
    let device = Device::flex();
    let x = inputs(1, &device);
    let (_, control) = paired_configs(FusionStart::Rezero);
    let want = depth_of(&control, 3, &x, &device);
    for scales in [vec![], vec![Quarter], vec![Quarter, Half, Full]] {
        let (mut fused, _) = paired_configs(FusionStart::Rezero);
        fused.fusion_scales = scales.clone();
        let got = depth_of(&fused, 3, &x, &device);
        assert!(max_diff(&got, &want) <= 1e-6, "{scales:?}: {}", max_diff(&got, &want));
        // The gate-bias start is near the identity, not at it; the random start is far from it.
        let (mut gate, _) = paired_configs(FusionStart::GateBias);
        gate.fusion_scales = scales.clone();
        let (mut random, _) = paired_configs(FusionStart::Random);
        random.fusion_scales = scales.clone();
        let off = max_diff(&depth_of(&random, 3, &x, &device), &want);
        assert!(off > 1e-4, "{scales:?}: the random start moved the depth by only {off}");
        if !scales.is_empty() {
            let near = max_diff(&depth_of(&gate, 3, &x, &device), &want);
            assert!(near < off, "{scales:?}: gate bias {near} vs random {off}");
        }
    }
}

/// `point.zero_init_displacement`: `P_k = P_0` exactly at initialisation, noise on or off; the
/// default head moves the cloud.
#[test]
fn zero_init_displacement_keeps_the_raw_cloud() {
    let device = Device::flex();
    device.seed(0x3B6D); // the same draws in every run
    let x = inputs(1, &device);
    let p0 = x.points.clone().into_data().try_to_vec::<f32>().unwrap();
    for (zero, training) in [(true, true), (true, false), (false, false)] {
        let cfg = model::point::PmpConfig { width: 16, zero_init_displacement: zero, ..Default::default() };
        let steps = cfg.init(&device).forward(x.points.clone(), training);
        for (k, s) in steps.iter().enumerate() {
            let pk = s.points.clone().into_data().try_to_vec::<f32>().unwrap();
            if zero {
                assert_eq!(pk, p0, "step {k}, training {training}");
            } else if k == 0 {
                assert!(max_diff(&pk, &p0) > 0.01, "the default head moves the cloud");
            }
        }
    }
}

/// The model's tests seed their device (`device.seed(…)`) so that every run draws the same
/// inputs and initial weights, and a failure repeats. This checks that premise on each backend
/// they use: the same seed gives the same tensor and the same layer, another seed other values.
#[test]
fn a_seeded_device_repeats_its_draws() {
    use burn::nn::LinearConfig;
    for device in [Device::flex(), Device::flex().autodiff(), common::ndarray_device()] {
        let draw = |seed| {
            device.seed(seed);
            let x = Tensor::<2>::random([3, 5], Distribution::Default, &device);
            let layer = LinearConfig::new(5, 4).init(&device);
            let values = |t: Tensor<2>| t.into_data().try_to_vec::<f32>().unwrap();
            (values(x), values(layer.weight.val()))
        };
        assert_eq!(draw(7), draw(7), "{device:?}: one seed, one draw");
        let (a, b) = (draw(7), draw(8));
        assert!(a.0 != b.0 && a.1 != b.1, "{device:?}: another seed, other values");
    }
}
