//! One training step's gradients, on one device or data-parallel over several.
//!
//! With several devices the batch is split into near-equal shares, one per device; each device
//! forks the model (Burn's `Module::fork` gives it its own autodiff graph), runs forward and
//! backward on its share in its own thread, and moves its gradients to the main device. The
//! gradients are handed to [`ModuleOptimizer::step_multi`](burn::optim::ModuleOptimizer::step_multi)
//! as one [`MultiGradientsParams`], which sums them — the mechanism behind burn-train's
//! `MultiDevice` strategy with the optimiser on the main device. Each share's loss is weighted
//! by its fraction of the batch. The losses are means over valid pixels, so the result equals
//! the one-device gradient when the shares hold equal numbers of valid pixels (tested), and
//! otherwise weighs pixels per share, as PyTorch's `DataParallel` does; batch norm normalises
//! each share with its own statistics, also as `DataParallel` does.

use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::{GradientsParams, MultiGradientsParams};
use burn::tensor::{Device, Tensor};
use data::seed::mix;
use data::{DepthBatcher, Sample};
use model::GaaTso;
use model::loss::ImageLossConfig;

use crate::error::TrainError;

/// Batch means of the loss terms.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StepLosses {
    pub total: f64,
    pub image: f64,
    pub point: f64,
    /// `L_P` had PMP-Net not moved the cloud (every `P_k = P_0`, `Δ_k = 0`): the floor a point
    /// branch that learnt nothing would sit at (0 without a point branch).
    pub point_floor: f64,
    /// Per stage (1/4, 1/2, 1/1), ACA's mean count of true in-ball neighbours per pixel, weighted
    /// as the losses; 0 at a stage without GCMF.
    pub neighbours: [f64; 3],
    /// Per stage, GCMF's mean update gate `z` (ConvGRU), weighted as the losses; 0 at a stage
    /// without GCMF.
    pub gates: [f64; 3],
}

impl StepLosses {
    pub fn is_finite(&self) -> bool {
        self.total.is_finite() && self.image.is_finite() && self.point.is_finite()
    }
}

/// What a step needs besides the model and the samples.
pub struct StepContext<'a> {
    pub loss: &'a ImageLossConfig,
    pub lambda: f32,
    /// 1-based (the loss's scale schedule counts epochs from 1).
    pub epoch: usize,
    pub batcher: &'a DepthBatcher,
    /// Seeds PMP-Net's noise on each device for this step.
    pub seed: u64,
}

/// A one-element tensor read back (one counted read, `model::host`).
pub(crate) fn scalar(t: Tensor<1>) -> f64 {
    model::host::read_f32(&t)[0] as f64
}

/// Forward and backward of one share on `device`; gradients end up on `main`. With several
/// devices, every share's forward pass ends before any backward pass begins (`backward_gate`,
/// one wait per share): a backward pass holds its graph's lock while it runs, and the fusion's
/// recomputed step (`model::recompute`) builds graphs inside it, which needs Burn's graph
/// registry; a forward pass on another device holds that registry while it merges graphs, the
/// two devices' graphs among them, so the two would wait on each other.
#[allow(clippy::too_many_arguments)]
fn share_gradients(
    model: GaaTso,
    samples: Vec<Sample>,
    device: &Device,
    main: &Device,
    weight: f64,
    ctx: &StepContext,
    index: u64,
    backward_gate: Option<&std::sync::Barrier>,
) -> Result<(GradientsParams, StepLosses), TrainError> {
    let forward = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        share_forward(&model, samples, device, weight, ctx, index)
    }));
    if let Some(gate) = backward_gate {
        gate.wait(); // reached on every path, a failed or panicked forward included
    }
    let (loss, losses) = match forward {
        Ok(result) => result?,
        Err(panic) => std::panic::resume_unwind(panic),
    };
    let grads = GradientsParams::from_grads(loss.backward(), &model);
    let grads = if device == main { grads } else { grads.to_device(main, &model) };
    Ok((grads, losses))
}

/// The forward pass of one share: the weighted loss to take backward, and its logged terms.
fn share_forward(
    model: &GaaTso,
    samples: Vec<Sample>,
    device: &Device,
    weight: f64,
    ctx: &StepContext,
    index: u64,
) -> Result<(Tensor<1>, StepLosses), TrainError> {
    device.seed(mix(&[ctx.seed, index]));
    let batch = ctx.batcher.build(&samples, device);
    let out = model.forward(batch.rgb, batch.raw_depth, batch.points, &batch.cameras, true);
    // The zero-move floor of `L_P`, on the host from the batch's own clouds (no device read).
    let floor = match out.points.len() {
        0 => 0.0,
        steps => {
            let (host_in, host_gt) = (&batch.points_host, &batch.gt_points_host);
            model::loss::zero_move_floor(host_in, host_gt, samples.len(), &batch.gt_points_valid, steps)?
        }
    };
    let neighbours = std::array::from_fn(|k| {
        out.neighbour_counts[k]
            .as_ref()
            .filter(|c| !c.is_empty())
            .map_or(0.0, |c| c.iter().map(|&n| n as f64).sum::<f64>() / c.len() as f64 * weight)
    });
    let l = model::full_loss(
        ctx.loss,
        ctx.lambda,
        &out,
        batch.gt_depth,
        batch.mask,
        batch.gt_points,
        &batch.gt_points_valid,
        ctx.epoch,
    )?;
    // The three logged terms and the stages' gate means in one read (one synchronisation on a
    // GPU).
    let point = l.point.as_ref().map_or_else(|| Tensor::zeros([1], device), |p| p.total.clone().detach());
    let gated: Vec<usize> = (0..3).filter(|&k| out.gate_means.get(k).is_some_and(Option::is_some)).collect();
    let mut logged = vec![l.total.clone().detach(), l.image.total.clone().detach(), point];
    logged.extend(gated.iter().filter_map(|&k| out.gate_means[k].clone()));
    let terms = model::host::read_f32(&Tensor::cat(logged, 0));
    let mut gates = [0.0; 3];
    for (i, &k) in gated.iter().enumerate() {
        gates[k] = terms[3 + i] as f64 * weight;
    }
    let losses = StepLosses {
        total: terms[0] as f64 * weight,
        image: terms[1] as f64 * weight,
        point: terms[2] as f64 * weight,
        point_floor: floor * weight,
        neighbours,
        gates,
    };
    Ok((l.total * weight as f32, losses))
}

/// Whether every gradient of `model`'s parameters in `grads` is finite. A finite loss can
/// still give NaN or infinite gradients (an exploding backward pass), and an optimiser step
/// with them writes NaN into the weights. The check is one sum per gradient tensor, added up on
/// the device, and a single read: NaN and ±∞ survive the sum (so does a total beyond the f32
/// range, which is as unusable).
pub fn gradients_are_finite(model: &GaaTso, grads: &MultiGradientsParams) -> bool {
    struct Sum<'a> {
        grads: &'a MultiGradientsParams,
        total: Option<Tensor<1>>,
    }
    impl ModuleVisitor for Sum<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            for (g, _) in &self.grads.grads {
                if let Some(t) = g.get::<D>(param.id) {
                    let s = t.sum();
                    self.total = Some(match self.total.take() {
                        Some(total) => total + s,
                        None => s,
                    });
                }
            }
        }
    }
    let mut sum = Sum { grads, total: None };
    model.visit(&mut sum);
    sum.total.is_none_or(|t| scalar(t).is_finite())
}

/// The fault-injection switch of the end-to-end tests: `GAA_FAULT_NAN_GRADIENT_AT_STEP=N` makes
/// the gradients of optimiser step N (from 1) non-finite while its loss stays finite, the case
/// [`gradients_are_finite`] exists for and which no real config produces on demand. Unset in
/// normal use.
pub const FAULT_NAN_GRADIENT_ENV: &str = "GAA_FAULT_NAN_GRADIENT_AT_STEP";

/// The step [`FAULT_NAN_GRADIENT_ENV`] names, if set.
pub fn fault_nan_gradient_step() -> Option<u64> {
    std::env::var(FAULT_NAN_GRADIENT_ENV).ok().and_then(|v| v.trim().parse().ok())
}

/// Makes the gradient of `model`'s first parameter that has one NaN (the injected fault of
/// [`FAULT_NAN_GRADIENT_ENV`]).
pub fn poison_gradients(model: &GaaTso, grads: &mut MultiGradientsParams) {
    struct Poison<'a> {
        grads: &'a mut MultiGradientsParams,
        done: bool,
    }
    impl ModuleVisitor for Poison<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if self.done {
                return;
            }
            for (g, _) in &mut self.grads.grads {
                if let Some(t) = g.remove::<D>(param.id) {
                    g.register::<D>(param.id, t.mul_scalar(f32::NAN));
                    self.done = true;
                    return;
                }
            }
        }
    }
    model.visit(&mut Poison { grads, done: false });
}

/// Splits `n` items into `parts` near-equal consecutive shares (the first ones one larger).
pub fn shares(n: usize, parts: usize) -> Vec<usize> {
    let parts = parts.max(1);
    (0..parts).map(|i| n / parts + usize::from(i < n % parts)).collect()
}

/// The warning for a run whose batch gives some device a single image while the point branch
/// is on: PMP-Net's batch norms (training mode) then remove whatever is constant over that
/// device's one cloud, and its global level (`sa3`, one feature vector per cloud) is exactly
/// that, so the level gets no gradient (docs/design.md, "Point-branch batch statistics").
pub fn single_cloud_warning(model: &model::GaaTsoConfig, batch_size: usize, devices: usize) -> Option<String> {
    if !model.point_branch {
        return None;
    }
    let fewest = shares(batch_size, devices).into_iter().filter(|&n| n > 0).min()?;
    (fewest == 1).then(|| {
        format!(
            "train.batch_size = {batch_size} over {devices} device(s) gives a device one image: PMP-Net's \
             batch norms then remove its global feature (one vector per cloud), so that level learns \
             nothing; give every device at least 2 images (docs/design.md, \"Point-branch batch statistics\")"
        )
    })
}

/// The gradients of the batch's mean loss over `devices` (autodiff devices; the first is the
/// main one, where `model` lives and the gradients are gathered).
pub fn gradients(
    model: &GaaTso,
    samples: Vec<Sample>,
    devices: &[Device],
    ctx: &StepContext,
) -> Result<(MultiGradientsParams, StepLosses), TrainError> {
    let main = &devices[0];
    let n = samples.len();
    if devices.len() == 1 {
        let (g, l) = share_gradients(model.clone(), samples, main, main, 1.0, ctx, 0, None)?;
        return Ok((MultiGradientsParams { grads: vec![(g, main.clone())] }, l));
    }
    let mut rest = samples;
    let mut work = Vec::new();
    for (i, (device, size)) in devices.iter().zip(shares(n, devices.len())).enumerate() {
        let tail = rest.split_off(size.min(rest.len()));
        let share = std::mem::replace(&mut rest, tail);
        if !share.is_empty() {
            let m = if device == main { model.clone() } else { model.clone().fork(device) };
            work.push((i as u64, device, share, m));
        }
    }
    let gate = std::sync::Barrier::new(work.len());
    let gate = &gate;
    let results: Vec<Result<(GradientsParams, StepLosses), TrainError>> = std::thread::scope(|scope| {
        let handles: Vec<_> = work
            .into_iter()
            .map(|(i, device, share, m)| {
                let weight = share.len() as f64 / n as f64;
                scope.spawn(move || share_gradients(m, share, device, main, weight, ctx, i, Some(gate)))
            })
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join().unwrap_or_else(|p| Err(TrainError::WorkerPanicked(data::error::panic_message(p.as_ref()))))
            })
            .collect()
    });
    let mut grads = Vec::new();
    let mut total = StepLosses::default();
    for r in results {
        let (g, l) = r?;
        grads.push((g, main.clone()));
        total.total += l.total;
        total.image += l.image;
        total.point += l.point;
        total.point_floor += l.point_floor;
        for (t, n) in total.neighbours.iter_mut().zip(l.neighbours) {
            *t += n;
        }
        for (t, z) in total.gates.iter_mut().zip(l.gates) {
            *t += z;
        }
    }
    Ok((MultiGradientsParams { grads }, total))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_nan_or_infinite_gradient_is_found() {
        struct FirstVector(Option<(burn::module::ParamId, usize)>);
        impl ModuleVisitor for FirstVector {
            fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
                if D == 1 && self.0.is_none() {
                    self.0 = Some((param.id, param.val().dims()[0]));
                }
            }
        }
        let device = Device::flex();
        let cfg = model::GaaTsoConfig {
            image: model::image::ImageBranchConfig {
                encoder: model::image::EncoderKind::Msgchn,
                width: 8,
                pretrained: None,
            },
            ..Default::default()
        };
        let model = cfg.init(&device);
        let mut first = FirstVector(None);
        model.visit(&mut first);
        let (id, len) = first.0.expect("the model has a bias");
        let with = |v: f32| {
            let mut g = GradientsParams::new();
            g.register::<1>(id, Tensor::full([len], v, &device));
            MultiGradientsParams { grads: vec![(g, device.clone())] }
        };
        assert!(gradients_are_finite(&model, &with(0.5)));
        assert!(!gradients_are_finite(&model, &with(f32::NAN)));
        assert!(!gradients_are_finite(&model, &with(f32::INFINITY)));
        assert!(gradients_are_finite(&model, &MultiGradientsParams { grads: vec![] }));
    }

    #[test]
    fn a_device_with_one_cloud_is_warned_about() {
        let full = model::GaaTsoConfig::default();
        let image_only = model::GaaTsoConfig { point_branch: false, ..Default::default() };
        assert!(single_cloud_warning(&full, 1, 1).unwrap().contains("train.batch_size = 1"));
        assert!(single_cloud_warning(&full, 3, 2).is_some(), "shares 2 and 1");
        assert!(single_cloud_warning(&full, 4, 2).is_none());
        assert!(single_cloud_warning(&full, 2, 1).is_none());
        assert!(single_cloud_warning(&image_only, 1, 1).is_none(), "no point branch, no norm over clouds");
    }

    #[test]
    fn shares_cover_the_batch() {
        assert_eq!(shares(16, 2), vec![8, 8]);
        assert_eq!(shares(5, 2), vec![3, 2]);
        assert_eq!(shares(1, 3), vec![1, 0, 0]);
        assert_eq!(shares(7, 1), vec![7]);
    }
}
