//! GCMF's recomputed chunks (`model::recompute`, the default) against Burn's autodiff through
//! every chunk (`Backprop::Tape`, the reference), on any device (the recomputed step's forward
//! takes the host chunk on the CPU backends, so its output is checked against the Burn-op chunk too): shared by the model's tests
//! (flex, ndarray, both checkpointing strategies) and the trainer's wgpu tests.

use std::sync::Arc;

use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::{Device, Distribution, Gradients, Tensor};
use geom::Intrinsics;
use model::aca::{AcaConfig, Aggregation, back_project};
use model::fusion::gcmf::kept_chunk_bytes;
use model::fusion::{Gcmf, GcmfConfig, StageGeometry};
use model::ops::Policy;
use model::recompute::{Backprop, recorded_steps};

/// Every parameter's gradient (flattened; `None` where it has none), in visiting order.
struct ParamGrads<'a> {
    grads: &'a Gradients,
    found: Vec<Option<Vec<f32>>>,
}

impl ModuleVisitor for ParamGrads<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let g = param.val().grad(self.grads).map(|g| g.into_data().try_to_vec::<f32>().unwrap());
        self.found.push(g);
    }
}

/// One stage of ACA + GCMF at `aggregation` and width `c` with `heads` heads, with `device` an
/// autodiff device: the output, the
/// gradients of every input (depth, points, point features, the 2D feature) and of every
/// parameter of ACA and GCMF agree to `tol` (relative, floor 1) between the recomputed step and
/// the tape; chunks of 7 pixels do not divide the 48. Where the tape has no gradient (the
/// ungated ACA never reads `X_p` or `P_k`) the recomputed step gives zero. The recomputed step
/// must have been taken, and agrees both ways: every chunk evaluated again in the backward
/// pass, and the first three of seven chunks' activations kept by the forward pass
/// (`kept_activations_mib`). On flex its forward and backward run the host chunk
/// (`Policy::Host`, `model::ops`), so this checks those against the tape too.
pub fn recomputed_gcmf_equals_taped(device: &Device, aggregation: Aggregation, (c, heads): (usize, usize), tol: f32) {
    device.seed(0x6C3A); // the same draws in every call
    let (b, h, w, n) = (2, 4, 6, 40);
    let aca = AcaConfig { aggregation, ..Default::default() }.init(16, c, device);
    let gcmf = GcmfConfig { heads, chunk_pixels: 7, kept_activations_mib: 0, ..Default::default() }.init(c, device);
    let depth = Tensor::<4>::random([b, 1, h, w], Distribution::Uniform(0.8, 1.0), device).require_grad();
    let points = Tensor::<3>::random([b, n, 3], Distribution::Uniform(-0.3, 1.0), device).require_grad();
    let point_features = Tensor::<3>::random([b, 16, n], Distribution::Default, device).require_grad();
    let feature = Tensor::<4>::random([b, c, h, w], Distribution::Default, device).require_grad();
    let weights = Tensor::<4>::random([b, c, h, w], Distribution::Default, device);
    let cams = vec![Intrinsics { fx: 5.0, fy: 5.0, cx: 2.5, cy: 1.5 }; b];
    let conf = Tensor::<4>::full([b, 1, h, w], 0.3, device);
    let run = |backprop: Backprop, kept_chunks: usize| {
        let pixels = back_project(depth.clone(), &cams);
        let neighbours = aca.search(&pixels, &conf, &points, w);
        let per_chunk = kept_chunk_bytes(7, neighbours.slots, c, aca.gate.is_some());
        let gcmf = Gcmf { kept_bytes: kept_chunks * per_chunk, ..gcmf.clone() };
        let geo = StageGeometry {
            aca: &aca,
            pixels: pixels.reshape([b * h * w, 3]),
            points: points.clone().reshape([b * n, 3]),
            projected: aca.project_points(point_features.clone()),
            neighbours: Arc::new(neighbours),
        };
        let out = gcmf.forward_with(feature.clone(), &geo, backprop, Policy::Host);
        let grads = (out.clone() * weights.clone()).sum().backward();
        let v4 = |t: Option<Tensor<4>>| t.map(|g| g.into_data().try_to_vec::<f32>().unwrap());
        let v3 = |t: Option<Tensor<3>>| t.map(|g| g.into_data().try_to_vec::<f32>().unwrap());
        let mut all = vec![Some(out.inner().into_data().try_to_vec::<f32>().unwrap())];
        all.extend([v4(depth.grad(&grads)), v3(points.grad(&grads)), v3(point_features.grad(&grads))]);
        all.push(v4(feature.grad(&grads)));
        let mut params = ParamGrads { grads: &grads, found: Vec::new() };
        gcmf.visit(&mut params);
        aca.visit(&mut params);
        all.extend(params.found);
        all
    };
    let before = recorded_steps();
    let fast = run(Backprop::Recompute, 0);
    assert!(recorded_steps() > before, "the recomputed step was not taken");
    let kept = run(Backprop::Recompute, 3);
    let taped = run(Backprop::Tape, 0);
    if aggregation == Aggregation::Aca {
        assert!(taped.iter().chain(&fast).all(Option::is_some), "gated: every input and parameter has a gradient");
    }
    for (way, got) in [("recomputed", &fast), ("kept", &kept)] {
        assert_eq!(got.len(), taped.len());
        for (i, (a, b)) in got.iter().zip(&taped).enumerate() {
            let (a, b) = match (a, b) {
                (Some(a), Some(b)) => (a, b),
                (Some(z), None) | (None, Some(z)) => {
                    assert!(z.iter().all(|&x| x == 0.0), "{aggregation:?}, {way}, tensor {i}: on one side only");
                    continue;
                }
                (None, None) => continue,
            };
            assert_eq!(a.len(), b.len());
            for (x, y) in a.iter().zip(b) {
                assert!(
                    (x - y).abs() <= tol * (1.0 + y.abs()),
                    "{aggregation:?}, {way}, c = {c}, tensor {i}: {x} vs {y}"
                );
            }
        }
    }
}
