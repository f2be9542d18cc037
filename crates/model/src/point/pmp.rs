//! PMP-Net (Wen et al., CVPR 2021; `models/model.py`, Completion3D configuration), the point branch
//! of GAA-TSO (paper §III-C; docs/design.md, "Point-branch grouping" and "Point-branch width"):
//! three point-moving steps, each a PointNet++ encoder–decoder with recurrent units carrying
//! features across steps and a displacement head, `Δ_k = tanh(·)·10^{−(k−1)}`,
//! `P_k = P_{k−1} + Δ_k`.

use burn::module::Module;
use burn::nn::Initializer;
use burn::nn::conv::{Conv1d, Conv1dConfig};
use burn::tensor::activation::tanh;
use burn::tensor::{Device, Distribution, Tensor};
use serde::{Deserialize, Serialize};

use super::feature_propagation::FeaturePropagation;
use super::set_abstraction::{SaGrouping, SetAbstraction};
use super::shared_mlp::PointMlp;
use super::unit::Unit;
use crate::host::clouds;

/// `[model.point]` of a config.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PmpConfig {
    pub steps: usize,
    /// Draw the reference's noise (initial states N(0, 0.01²), displacement-head noise N(0, 1))
    /// in training; at evaluation it is always zero, so inference is deterministic.
    pub noise: bool,
    /// Set-abstraction grouping: `first_k` (PointNet++'s kernel, the default) or `nearest`.
    pub sa_grouping: SaGrouping,
    /// Channels of the point features `F_k`; every layer of PMP-Net scales with it. The
    /// reference is 128 (5.4 M parameters); a multiple of 16. Smaller widths are a departure
    /// for toy-scale runs (docs/design.md, "Point-branch width").
    pub width: usize,
    /// Start every step's displacement head at zero (`head_out`'s weight and bias), so that
    /// `Δ_k = 0` and `P_k = P_0` at initialisation: the point branch starts from the raw cloud
    /// instead of moving it by `tanh(·)·1 m` of random output (≈ 0.37 m rms per coordinate at the
    /// 1/4 step). The gradient of `head_out` is not zero, so it learns from the first step. Our
    /// choice where the paper is silent (docs/design.md, "Starts that are the Baseline"); off by
    /// default, as PMP-Net's reference.
    pub zero_init_displacement: bool,
}

impl Default for PmpConfig {
    fn default() -> Self {
        Self {
            steps: 3,
            noise: true,
            sa_grouping: SaGrouping::FirstK,
            width: REFERENCE_WIDTH,
            zero_init_displacement: false,
        }
    }
}

/// PMP-Net's width: the channels of the point features `F_k` in the reference.
pub const REFERENCE_WIDTH: usize = 128;
/// Channels of the head's noise input (the reference's 32, scaled with the width).
const HEAD_NOISE: usize = 32;

impl PmpConfig {
    /// Checks the section; fields are named relative to it (`steps`, `width`).
    pub fn validate(&self) -> Result<(), crate::ConfigError> {
        if !(1..=3).contains(&self.steps) {
            return Err(crate::ConfigError::new("steps", "must be 1, 2 or 3"));
        }
        if self.width == 0 || !self.width.is_multiple_of(16) {
            let message = format!("must be a positive multiple of 16 (the reference is 128), got {}", self.width);
            return Err(crate::ConfigError::new("width", message));
        }
        Ok(())
    }

    pub fn init(&self, device: &Device) -> PmpNet {
        PmpNet {
            steps: (1..=self.steps)
                .map(|k| {
                    let mut step = PmpStep::new(k, self.sa_grouping, self.width, device);
                    if self.zero_init_displacement {
                        step.head_out = Conv1dConfig::new(step.head_out.weight.lazy_shape()[1], 3, 1)
                            .with_initializer(Initializer::Zeros)
                            .init(device);
                    }
                    step
                })
                .collect(),
            noise: self.noise,
            width: self.width,
        }
    }
}

#[derive(Module, Debug)]
pub struct PmpStep {
    pub sa1: SetAbstraction,
    pub sa2: SetAbstraction,
    pub sa3: SetAbstraction,
    pub fp3: FeaturePropagation,
    pub fp2: FeaturePropagation,
    pub fp1: FeaturePropagation,
    pub unit3: Unit,
    pub unit2: Unit,
    pub unit1: Unit,
    pub head: PointMlp,
    pub head_out: Conv1d,
    pub step: usize,
    /// Channels of the noise the head takes beside `F_k`.
    pub head_noise: usize,
}

impl PmpStep {
    /// The reference's layers (`width` = 128); every channel count is scaled by `width / 128`.
    pub fn new(step: usize, grouping: SaGrouping, width: usize, device: &Device) -> Self {
        let c = |reference: usize| reference * width / REFERENCE_WIDTH;
        let head_noise = c(HEAD_NOISE);
        Self {
            sa1: SetAbstraction::new(512, 0.2, 32, 3, &[c(64), c(64), c(128)], grouping, device),
            sa2: SetAbstraction::new(128, 0.4, 32, c(128), &[c(128), c(128), c(256)], grouping, device),
            sa3: SetAbstraction::group_all(c(256), &[c(256), c(512), c(1024)], device),
            fp3: FeaturePropagation::new(c(1024), c(256), &[c(256), c(256)], device),
            fp2: FeaturePropagation::new(c(256), c(128), &[c(256), c(128)], device),
            fp1: FeaturePropagation::new(c(128), 6, &[c(128), c(128), c(128)], device),
            unit3: Unit::new(step, c(256), device),
            unit2: Unit::new(step, c(128), device),
            unit1: Unit::new(step, c(128), device),
            head: PointMlp::new(width + head_noise, &[c(128), c(64)], device),
            head_out: Conv1dConfig::new(c(64), 3, 1).init(device),
            step,
            head_noise,
        }
    }
}

/// The recurrent states of the three levels (reference width `C` = 128): `[B, C, N]`,
/// `[B, C, 512]`, `[B, 2C, 128]`.
pub struct PmpState {
    pub l0: Tensor<3>,
    pub l1: Tensor<3>,
    pub l2: Tensor<3>,
}

/// One step's result.
#[derive(Clone, Debug)]
pub struct PmpStepOutput {
    /// `P_k: [B, N, 3]` after the move.
    pub points: Tensor<3>,
    /// `Δ_k: [B, N, 3]`.
    pub delta: Tensor<3>,
    /// `F_k: [B, width, N]` (level-0 features after the unit), at `points`.
    pub features: Tensor<3>,
}

impl PmpStep {
    /// `points: [B, N, 3]` → the moved points, displacement, features and new state.
    pub fn forward(&self, points: Tensor<3>, state: PmpState, noise: bool) -> (PmpStepOutput, PmpState) {
        let [b, n, _] = points.dims();
        let device = points.device();
        let l0_feat = points.clone().swap_dims(1, 2); // [B, 3, N]: the input features are the coordinates
        let l0_host = clouds(&points); // the one read of this step's cloud from the device
        // Channel counts below are the reference's (w = 128); they scale with the width.
        let (l1_xyz, l1_host, l1) = self.sa1.forward(points.clone(), &l0_host, l0_feat.clone()); // [B, 512, 3], [B, 128, 512]
        let (l2_xyz, l2_host, l2) = self.sa2.forward(l1_xyz, &l1_host, l1.clone()); // [B, 128, 3], [B, 256, 128]
        let (_, l3_host, l3) = self.sa3.forward(l2_xyz, &l2_host, l2.clone()); // [B, 1, 3], [B, 1024, 1]
        let l2 = self.unit3.forward(self.fp3.forward(&l2_host, &l3_host, l2, l3), state.l2); // [B, 256, 128]
        let l1 = self.unit2.forward(self.fp2.forward(&l1_host, &l2_host, l1, l2.clone()), state.l1); // [B, 128, 512]
        let dense = Tensor::cat(vec![l0_feat.clone(), l0_feat], 1); // [B, 6, N]: cat(l0_xyz, l0_points)
        let l0 = self.unit1.forward(self.fp1.forward(&l0_host, &l1_host, dense, l1.clone()), state.l0); // [B, 128, N]
        let z = if noise {
            Tensor::random([b, self.head_noise, n], Distribution::Normal(0.0, 1.0), &device)
        } else {
            Tensor::zeros([b, self.head_noise, n], &device)
        };
        let raw =
            crate::conv_backward::pointwise(&self.head_out, self.head.forward(Tensor::cat(vec![l0.clone(), z], 1))); // [B, 3, N]
        let delta = (tanh(raw) * 10f32.powi(1 - self.step as i32)).swap_dims(1, 2); // [B, N, 3]
        let out = PmpStepOutput { points: points + delta.clone(), delta, features: l0.clone() };
        (out, PmpState { l0, l1, l2 })
    }
}

#[derive(Module, Debug)]
pub struct PmpNet {
    pub steps: Vec<PmpStep>,
    pub noise: bool,
    /// Channels of `F_k`.
    pub width: usize,
}

impl PmpNet {
    /// `points: [B, N, 3]` (N ≥ 512) → one output per step. `training` enables the reference
    /// noise (when configured); at evaluation the initial states and head noise are zero.
    pub fn forward(&self, points: Tensor<3>, training: bool) -> Vec<PmpStepOutput> {
        let [b, n, _] = points.dims();
        let device = points.device();
        let noisy = self.noise && training;
        let init = |c: usize, m: usize| {
            if noisy {
                Tensor::random([b, c, m], Distribution::Normal(0.0, 0.01), &device)
            } else {
                Tensor::zeros([b, c, m], &device)
            }
        };
        let w = self.width;
        let mut state = PmpState { l0: init(w, n), l1: init(w, 512.min(n)), l2: init(2 * w, 128.min(n)) };
        let mut p = points;
        let mut outs = Vec::with_capacity(self.steps.len());
        for step in &self.steps {
            let (out, next) = step.forward(p, state, noisy);
            p = out.points.clone();
            state = next;
            outs.push(out);
        }
        outs
    }
}

#[cfg(test)]
mod tests {
    use burn::module::Module;

    use super::*;

    #[test]
    fn three_steps_move_points_with_shrinking_steps() {
        let device = Device::flex();
        device.seed(0x760D); // the same draws in every run
        let net = PmpConfig::default().init(&device);
        let p = Tensor::<3>::random([2, 600, 3], Distribution::Uniform(-0.3, 0.3), &device) + 0.5;
        let outs = net.forward(p.clone(), false);
        assert_eq!(outs.len(), 3);
        for (k, o) in outs.iter().enumerate() {
            assert_eq!(o.points.dims(), [2, 600, 3]);
            assert_eq!(o.features.dims(), [2, 128, 600]);
            let max = o.delta.clone().abs().max().into_data().try_to_vec::<f32>().unwrap()[0];
            assert!(max <= 10f32.powi(-(k as i32)) + 1e-6, "step {k}: |Δ| ≤ 10^−k, got {max}");
        }
        // Evaluation is deterministic.
        let again = net.forward(p, false);
        assert_eq!(outs[2].points.clone().into_data(), again[2].points.clone().into_data());
        // PMP-Net's 3 steps hold ≈ 5.4 M parameters; Burn also counts the
        // BatchNorm running statistics.
        let n = net.num_params();
        assert!((5_300_000..5_600_000).contains(&n), "{n}");
    }

    /// PMP-Net's checkpoint names (`step_1.sa_module_1.mlp_conv.0.conv.weight`, …) → this
    /// port's module paths, applied in order.
    const PMP_NET_NAMES: &[(&str, &str)] = &[
        (r"^step_1\.", "steps.0."),
        (r"^step_2\.", "steps.1."),
        (r"^step_3\.", "steps.2."),
        (r"\.(sa|fp)_module_(\d)\.mlp_conv\.(\d)\.conv\.", ".${1}${2}.mlp.convs.${3}."),
        (r"\.(sa|fp)_module_(\d)\.mlp_conv\.(\d)\.bn\.", ".${1}${2}.mlp.norms.${3}."),
        (r"\.unit_(\d)\.conv_z\.", ".unit${1}.gates.0."),
        (r"\.unit_(\d)\.conv_r\.", ".unit${1}.gates.1."),
        (r"\.unit_(\d)\.conv_h\.", ".unit${1}.gates.2."),
        (r"^(steps\.\d)\.mlp_conv\.([01])\.conv\.", "${1}.head.convs.${2}."),
        (r"^(steps\.\d)\.mlp_conv\.([01])\.bn\.", "${1}.head.norms.${2}."),
        (r"^(steps\.\d)\.mlp_conv\.2\.", "${1}.head_out."),
    ];

    /// Parity with PMP-Net built in PyTorch (`scripts/make_parity_fixtures.py`, width 32, two
    /// clouds of 640 points, noise off, norms in evaluation mode), loaded under PMP-Net's own
    /// names. First the samplers: farthest point sampling and the first-K ball query of step 1's
    /// first set abstraction, index for index, as PointNet++'s kernels pick them. Then each step
    /// from PyTorch's input to it (the previous step's points and states): its moved points, its
    /// head's `tanh(·)` before the `10^{−(k−1)}` scale, its features `F_k` and the recurrent
    /// states it hands on.
    ///
    /// Each step starts from PyTorch's values, not from ours: a step moves the cloud, a moved
    /// point differs by up to ~1e-6 (relative) between the two, and that is enough to flip a
    /// ball-query boundary in the next step (the clouds the steps start from have 0 to 2 of the
    /// 327,680 centre–point pairs of the first set abstraction within 1e-6 of the radius).
    /// Chained, step 3's points differed by 1.3e-4 for that reason. From the same input both sides
    /// compute the same distances in the same order and pick the same points, so the comparison
    /// is of the layers.
    #[test]
    fn each_step_equals_pmp_net_in_pytorch() {
        use crate::parity_fixtures::{assert_matches, load_pytorch, tensor, tensors};
        let device = Device::flex();
        device.seed(0xA48B); // the same draws in every run
        let mut net = PmpConfig { width: 32, ..PmpConfig::default() }.init(&device);
        load_pytorch(&mut net, "pmp_net.safetensors", PMP_NET_NAMES);
        let io = tensors("pmp_net_io.safetensors");
        let points: Tensor<3> = tensor(&io, "points", &device);
        let ints = |key: &str| io[key].clone().convert::<i64>().try_into_vec::<i64>().unwrap();
        let (fps, ball) = (ints("step1_fps"), ints("step1_ball"));
        for (b, cloud) in crate::host::clouds(&points).iter().enumerate() {
            let got = geom::farthest_point_sample(cloud, 512).unwrap();
            let got: Vec<i64> = got.iter().map(|&i| i as i64).collect();
            assert_eq!(got, fps[b * 512..(b + 1) * 512], "farthest point sampling, cloud {b}");
            let centres: Vec<[f32; 3]> = got.iter().map(|&i| cloud[i as usize]).collect();
            let index = geom::PointIndex::new(cloud).unwrap();
            let groups = geom::ball_query_first_k(&index, &centres, 0.2, 32).unwrap();
            let groups: Vec<i64> = groups.indices.iter().map(|&i| i as i64).collect();
            assert_eq!(groups, ball[b * 512 * 32..(b + 1) * 512 * 32], "first-K ball query, cloud {b}");
        }
        // Step s starts from PyTorch's step s − 1: its points, and its features and level states.
        let input = |s: usize| {
            if s == 1 {
                let zeros = |c: usize, m: usize| Tensor::<3>::zeros([2, c, m], &device);
                return (points.clone(), PmpState { l0: zeros(32, 640), l1: zeros(32, 512), l2: zeros(64, 128) });
            }
            let prev = |what: &str| tensor::<3>(&io, &format!("step{}_{what}", s - 1), &device);
            (prev("points"), PmpState { l0: prev("features"), l1: prev("state_l1"), l2: prev("state_l2") })
        };
        for (k, step) in net.steps.iter().enumerate() {
            let s = k + 1;
            let (points, state) = input(s);
            let (out, next) = step.forward(points, state, false);
            let want = |what: &str| &io[&format!("step{s}_{what}")];
            assert_matches(out.points, want("points"), &format!("step {s}: P_k"));
            assert_matches(out.delta * 10f32.powi(k as i32), want("head"), &format!("step {s}: the head's tanh"));
            assert_matches(out.features, want("features"), &format!("step {s}: F_k"));
            if s < 3 {
                assert_matches(next.l1, want("state_l1"), &format!("step {s}: the state of level 1"));
                assert_matches(next.l2, want("state_l2"), &format!("step {s}: the state of level 2"));
            }
        }
    }

    #[test]
    fn a_narrower_width_scales_every_layer() {
        let device = Device::flex();
        device.seed(0x885A); // the same draws in every run
        let cfg = PmpConfig { width: 32, ..PmpConfig::default() };
        cfg.validate().unwrap();
        let net = cfg.init(&device);
        let p = Tensor::<3>::random([1, 520, 3], Distribution::Uniform(-0.3, 0.3), &device) + 0.5;
        let outs = net.forward(p, true);
        assert_eq!(outs[2].features.dims(), [1, 32, 520]);
        assert_eq!(outs[2].points.dims(), [1, 520, 3]);
        // Parameters scale about with the square of the width: ÷ 16 at a quarter of it.
        let n = net.num_params();
        assert!((5_300_000 / 20..5_600_000 / 12).contains(&n), "{n}");
        for width in [0, 24, 100] {
            let err = crate::GaaTsoConfig { point: PmpConfig { width, ..PmpConfig::default() }, ..Default::default() }
                .validate()
                .unwrap_err();
            assert_eq!(err.field, "model.point.width", "{err}");
        }
    }
}
