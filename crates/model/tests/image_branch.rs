//! The image branch and `L_I`: shapes, parameter counts against the published figures,
//! gradients reaching every parameter, an Adam step, fitting a fixed batch, and the loss's
//! handling of invalid ground truth.

use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::{AdamConfig, GradientsParams};
use burn::tensor::{Device, Distribution, Tensor, TensorData};
use model::image::{EncoderKind, ImageBranch, ImageBranchConfig};
use model::loss::{ImageLossConfig, LossRegion, image_loss};
use model::ops::Policy;

mod common;
use common::GradCheck;

const ENCODERS: [EncoderKind; 3] = [EncoderKind::Msgchn, EncoderKind::Resnet18, EncoderKind::Resnet34];

fn branch(kind: EncoderKind, fused: [bool; 3], device: &Device) -> ImageBranch {
    ImageBranchConfig { encoder: kind, width: 32, pretrained: None }.init(fused, device)
}

/// A smooth synthetic scene: a tilted plane with a bump, raw depth with a hole.
fn batch(b: usize, h: usize, w: usize, device: &Device) -> (Tensor<4>, Tensor<4>, Tensor<4>) {
    let mut gt = Vec::with_capacity(b * h * w);
    for i in 0..b {
        for y in 0..h {
            for x in 0..w {
                let (u, v) = (x as f32 / w as f32, y as f32 / h as f32);
                let bump = (-((u - 0.5).powi(2) + (v - 0.5).powi(2)) * 20.0).exp() * 0.1;
                gt.push(0.6 + 0.3 * v + 0.05 * i as f32 - bump);
            }
        }
    }
    let raw: Vec<f32> = gt
        .iter()
        .enumerate()
        .map(|(i, &z)| {
            let (x, y) = (i % w, (i / w) % h);
            if (x as f32 - w as f32 / 2.0).abs() < w as f32 / 6.0 && (y as f32 - h as f32 / 2.0).abs() < h as f32 / 6.0
            {
                0.0
            } else {
                z
            }
        })
        .collect();
    let rgb = Tensor::<4>::random([b, 3, h, w], Distribution::Uniform(0.0, 1.0), device);
    let t = |v: Vec<f32>| Tensor::<4>::from_data(TensorData::new(v, [b, 1, h, w]), device);
    (rgb, t(raw), t(gt))
}

fn check_shapes(kind: EncoderKind, h: usize, w: usize, device: &Device) {
    let net = branch(kind, [true, false, true], device);
    ImageBranchConfig { encoder: kind, width: 32, pretrained: None }.check_input_size(h, w).unwrap();
    let (rgb, raw, _) = batch(2, h, w, device);
    let out = net.forward(rgb, raw, Policy::Host);
    assert_eq!(out.stages.len(), 3);
    for (k, f) in [4, 2, 1].into_iter().enumerate() {
        let s = &out.stages[k];
        assert_eq!(s.post.depth.dims(), [2, 1, h / f, w / f], "{kind:?} stage {k}");
        assert_eq!(s.post.confidence.dims(), [2, 1, h / f, w / f]);
        assert_eq!(s.post.depth_full.dims(), [2, 1, h, w]);
        assert_eq!(s.pre.is_some(), k != 1, "pre-fusion heads only where fused");
    }
    let c = out.confidence().into_data().try_to_vec::<f32>().unwrap();
    assert!(c.iter().all(|v| (0.0..=1.0).contains(v)));
}

#[test]
fn output_shapes_small_and_full_size_for_every_encoder() {
    let device = Device::flex();
    for kind in ENCODERS {
        check_shapes(kind, 48, 64, &device);
    }
    for kind in ENCODERS {
        check_shapes(kind, 240, 320, &device);
    }
    let cfg = ImageBranchConfig::default();
    assert!(cfg.check_input_size(250, 320).unwrap_err().to_string().contains("multiples of 16"));
}

#[test]
fn output_shapes_on_ndarray() {
    for kind in ENCODERS {
        check_shapes(kind, 48, 64, &common::ndarray_device());
    }
}

/// torchvision's parameter count of a ResNet up to layer3 with a `c_in`-channel stem.
fn torchvision_count(c_in: usize, blocks: [usize; 3]) -> usize {
    let conv = |i: usize, o: usize, k: usize| i * o * k * k;
    let bn = |c: usize| 2 * c;
    let mut n = conv(c_in, 64, 7) + bn(64);
    let mut c = 64;
    for (i, &count) in blocks.iter().enumerate() {
        let out = [64, 128, 256][i];
        for b in 0..count {
            let cin = if b == 0 { c } else { out };
            n += conv(cin, out, 3) + bn(out) + conv(out, out, 3) + bn(out);
            if b == 0 && (cin != out) {
                n += conv(cin, out, 1) + bn(out);
            }
        }
        c = out;
    }
    n
}

#[test]
fn parameter_counts_match_the_published_figures() {
    let device = Device::flex();
    // MSG-CHN as published: 363,971 parameters ("364K", its README); our heads add the
    // confidence output channel, 3×3×32 weights + 1 bias per stage.
    let msg = branch(EncoderKind::Msgchn, [false; 3], &device);
    assert_eq!(msg.num_params(), 363_971 + 3 * (32 * 9 + 1));
    for (kind, blocks, published) in
        [(EncoderKind::Resnet18, [2, 2, 2], 2_782_784), (EncoderKind::Resnet34, [3, 4, 6], 8_170_304)]
    {
        let net = branch(kind, [false; 3], &device);
        let model::image::encoder::Encoder::ResNet(enc) = &net.encoder else { panic!("a ResNet encoder") };
        // torchvision's count for 3 input channels, plus the 4th input channel of the stem.
        assert_eq!(torchvision_count(3, blocks), published, "{kind:?}: the reference arithmetic");
        assert_eq!(enc.torchvision_part_params(), published + 64 * 7 * 7, "{kind:?}");
    }
}

/// Every float parameter's gradient is present, finite and not all zero.
fn check_gradients(kind: EncoderKind, device: &Device) {
    device.seed(0xE86F); // the same draws in every run
    let device = device.clone().autodiff();
    let net = branch(kind, [true, true, true], &device);
    let (rgb, raw, gt) = batch(2, 32, 48, &device);
    let mask = gt.clone().greater_elem(0.9).float();
    let out = net.forward(rgb, raw, Policy::Host);
    let loss = image_loss(&ImageLossConfig::default(), &out, gt, mask, 1);
    let grads = GradientsParams::from_grads(loss.total.backward(), &net);
    let mut check = GradCheck::new(&grads);
    net.visit(&mut check);
    assert!(check.seen > 20);
    assert!(check.bad.is_empty(), "{kind:?}: {:#?}", check.bad);
}

#[test]
fn every_parameter_gets_a_gradient() {
    for kind in ENCODERS {
        check_gradients(kind, &Device::flex());
    }
}

#[test]
fn every_parameter_gets_a_gradient_on_ndarray() {
    check_gradients(EncoderKind::Resnet18, &common::ndarray_device());
}

fn adam() -> AdamConfig {
    AdamConfig::new().with_epsilon(1e-8)
}

fn flat(net: &ImageBranch) -> Vec<f32> {
    struct All(Vec<f32>);
    impl ModuleVisitor for All {
        fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
            self.0.extend(p.val().into_data().try_to_vec::<f32>().unwrap());
        }
    }
    let mut all = All(Vec::new());
    net.visit(&mut all);
    all.0
}

fn one_adam_step(device: &Device) {
    device.seed(0xB764); // the same draws in every run
    let device = device.clone().autodiff();
    let net = branch(EncoderKind::Msgchn, [false; 3], &device);
    let before = flat(&net);
    let (rgb, raw, gt) = batch(1, 32, 32, &device);
    let out = net.forward(rgb, raw, Policy::Host);
    let loss = image_loss(&ImageLossConfig::default(), &out, gt.clone(), gt.zeros_like(), 1);
    let grads = GradientsParams::from_grads(loss.total.backward(), &net);
    let mut optim = adam().init();
    let net = optim.step(1e-3, net, grads);
    let after = flat(&net);
    let changed = before.iter().zip(&after).filter(|(a, b)| a != b).count();
    assert!(changed > before.len() / 2, "{changed} of {} parameters changed", before.len());
}

#[test]
fn one_adam_step_changes_the_parameters() {
    one_adam_step(&Device::flex());
}

#[test]
fn one_adam_step_changes_the_parameters_on_ndarray() {
    one_adam_step(&common::ndarray_device());
}

#[test]
fn fifty_steps_halve_the_loss_on_a_fixed_batch() {
    let device = Device::flex().autodiff();
    device.seed(0xAD69); // the same draws in every run
    let mut net = branch(EncoderKind::Msgchn, [false; 3], &device);
    let (rgb, raw, gt) = batch(2, 32, 32, &device);
    let cfg = ImageLossConfig { confidence_beta: 0.0, ..Default::default() };
    let mut optim = adam().init();
    let mut losses = Vec::new();
    for _ in 0..50 {
        let out = net.forward(rgb.clone(), raw.clone(), Policy::Host);
        let loss = image_loss(&cfg, &out, gt.clone(), gt.zeros_like(), 1).total;
        losses.push(loss.clone().into_data().try_to_vec::<f32>().unwrap()[0]);
        let grads = GradientsParams::from_grads(loss.backward(), &net);
        net = optim.step(1e-3, net, grads);
    }
    let (first, last) = (losses[0], *losses.last().unwrap());
    assert!(last < first / 2.0, "loss {first} → {last}: {losses:?}");
}

#[test]
fn the_loss_ignores_pixels_without_ground_truth() {
    let device = Device::flex();
    device.seed(0x30C4); // the same draws in every run
    let net = branch(EncoderKind::Msgchn, [false; 3], &device);
    let (rgb, raw, _) = batch(1, 32, 32, &device);
    let out = net.forward(rgb, raw, Policy::Host);
    // GT valid at three pixels only.
    let mut gt = vec![0.0f32; 32 * 32];
    for (i, z) in [(5, 0.7), (300, 0.8), (1000, 0.9)] {
        gt[i] = z;
    }
    let gt = Tensor::<4>::from_data(TensorData::new(gt.clone(), [1, 1, 32, 32]), &device);
    let cfg = ImageLossConfig { confidence_beta: 0.0, ..Default::default() };
    let loss = image_loss(&cfg, &out, gt.clone(), gt.zeros_like(), 1).total.into_data().try_to_vec::<f32>().unwrap()[0];
    let mut want = 0.0;
    for stage in &out.stages {
        let d = stage.post.depth_full.clone().into_data().try_to_vec::<f32>().unwrap();
        want += [(5, 0.7f32), (300, 0.8), (1000, 0.9)].iter().map(|&(i, z)| (d[i] - z).powi(2)).sum::<f32>() / 3.0;
    }
    assert!((loss - want).abs() < 1e-5 * want.max(1.0), "{loss} vs {want}");

    // Object region: only the masked valid pixel counts.
    let mut mask = vec![0.0f32; 32 * 32];
    mask[300] = 1.0;
    mask[400] = 1.0; // no GT there
    let mask = Tensor::<4>::from_data(TensorData::new(mask, [1, 1, 32, 32]), &device);
    let cfg = ImageLossConfig { confidence_beta: 0.0, region: LossRegion::Object, ..Default::default() };
    let loss = image_loss(&cfg, &out, gt, mask, 20).total.into_data().try_to_vec::<f32>().unwrap()[0];
    let d = out.depth().into_data().try_to_vec::<f32>().unwrap();
    assert!((loss - (d[300] - 0.8).powi(2)).abs() < 1e-6, "epoch 20 weighs only the last stage");
}

#[test]
fn an_all_zero_raw_depth_gives_finite_outputs() {
    let device = Device::flex();
    for kind in ENCODERS {
        let net = branch(kind, [true; 3], &device);
        let (rgb, raw, _) = batch(1, 48, 64, &device);
        let out = net.forward(rgb, raw.zeros_like(), Policy::Host);
        for s in &out.stages {
            for t in [&s.post.depth_full, &s.post.confidence_full] {
                assert!(t.clone().into_data().try_to_vec::<f32>().unwrap().iter().all(|v| v.is_finite()), "{kind:?}");
            }
        }
    }
}

#[test]
fn scale_weights_follow_msgchn() {
    let cfg = ImageLossConfig::default();
    assert_eq!(cfg.weights(1), [1.0, 1.0, 1.0]);
    assert_eq!(cfg.weights(5), [1.0, 1.0, 1.0]);
    assert_eq!(cfg.weights(6), [0.1, 0.1, 1.0]);
    assert_eq!(cfg.weights(10), [0.1, 0.1, 1.0]);
    assert_eq!(cfg.weights(11), [0.0, 0.0, 1.0]);
    cfg.validate().unwrap();
    let e = toml::from_str::<ImageLossConfig>("confidence_bta = 1.0").unwrap_err().to_string();
    assert!(e.contains("confidence_bta"), "{e}");
}
