//! Device → host reads per forward and per training step (docs/devices.md, "Host round-trips"), counted
//! by `model::host`, through which every read of the network, its loss and the training step
//! goes. The neighbour searches run on the host, so each PMP-Net step reads its cloud once and
//! each fused stage reads its pixels, points and confidence in one joined transfer; the point
//! loss reads the GT cloud once and each step's cloud; the step reads its three loss terms at
//! once, and the finite-gradient check once. The counts are held here so they cannot creep back.

use burn::tensor::Device;
use data::DepthBatcher;
use model::GaaTsoConfig;
use model::host::reads_on_this_thread;
use model::image::{EncoderKind, ImageBranchConfig};
use model::loss::ImageLossConfig;
use trainer::run::step::{StepContext, gradients, gradients_are_finite};

mod common;
use common::synthetic_samples;

/// The full network (PMP-Net's three steps, ACA + GCMF at 1/4, 1/2 and 1/1), narrow.
fn full() -> GaaTsoConfig {
    GaaTsoConfig {
        image: ImageBranchConfig { encoder: EncoderKind::Msgchn, width: 8, pretrained: None },
        ..Default::default()
    }
}

#[test]
fn reads_per_forward_and_per_training_step() {
    let cfg = full();
    let (steps, stages) = (cfg.point.steps as u64, cfg.fusion_scales.len() as u64);
    assert_eq!((steps, stages), (3, 3));
    let samples = synthetic_samples(2);
    let batcher = DepthBatcher::fixed(128, 0);

    let device = Device::flex();
    let model = cfg.init(&device);
    let batch = batcher.build(&samples, &device);
    let before = reads_on_this_thread();
    let out = model.forward(batch.rgb, batch.raw_depth, batch.points, &batch.cameras, false);
    let forward = reads_on_this_thread() - before;
    drop(out);
    assert_eq!(forward, steps + stages, "one read per PMP-Net step and one per fused stage");

    let ad = device.autodiff();
    let model = cfg.init(&ad);
    let loss = ImageLossConfig::default();
    let ctx = StepContext { loss: &loss, lambda: 0.01, epoch: 1, batcher: &batcher, seed: 1 };
    let before = reads_on_this_thread();
    let (grads, _) = gradients(&model, samples, std::slice::from_ref(&ad), &ctx).unwrap();
    assert!(gradients_are_finite(&model, &grads));
    let step = reads_on_this_thread() - before;
    // The forward, the point loss (the GT cloud once, each step's cloud), the loss terms and
    // the gradient check.
    assert_eq!(step, forward + (1 + steps) + 1 + 1, "reads of one training step");
}
