//! The whole network (`docs/design.md`, "The network"): the image branch, PMP-Net on the
//! back-projected raw depth, and at each fused stage k, ACA from the stage's pre-fusion depth and
//! confidence into `P_k` followed by GCMF, whose output feeds the stage's post-fusion head; at
//! the other stages, with the point branch on, plain fusion (the nearest point's feature). Configs
//! reproduce the paper's Table 5 as increments (Baseline; +3D = plain fusion everywhere; GCMF at
//! 1/4; at 1/4 and 1/2; everywhere) and Table 6 (aggregation).

use burn::module::Module;
use burn::tensor::{Device, Tensor};
use geom::Intrinsics;
use geom::seed::mix;
use serde::{Deserialize, Serialize};

use crate::ConfigError;
use crate::aca::{Aca, AcaConfig, back_project};
use crate::fusion::{FusionStart, Gcmf, GcmfConfig, PlainFusion, StageGeometry};
use crate::image::branch::{STAGE_FACTORS, STAGES};
use crate::image::{FusionInput, ImageBranch, ImageBranchConfig, ImageOutput, StageFusion};
use crate::loss::{ImageLoss, ImageLossConfig, PointLoss, image_loss, point_loss};
use crate::ops::Policy;
use crate::point::{PmpConfig, PmpNet, PmpStepOutput};

/// A cascade stage by its scale.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Scale {
    #[serde(rename = "1/4")]
    Quarter,
    #[serde(rename = "1/2")]
    Half,
    #[serde(rename = "1/1")]
    Full,
}

impl Scale {
    pub fn stage(self) -> usize {
        match self {
            Self::Quarter => 0,
            Self::Half => 1,
            Self::Full => 2,
        }
    }
}

fn all_scales() -> Vec<Scale> {
    vec![Scale::Quarter, Scale::Half, Scale::Full]
}

/// `[model]` of a config.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GaaTsoConfig {
    pub image: ImageBranchConfig,
    /// `false` = the image-only Baseline (then `fusion_scales` must be empty).
    pub point_branch: bool,
    /// Stages that fuse the point branch with GCMF (any subset of "1/4", "1/2", "1/1").
    pub fusion_scales: Vec<Scale>,
    /// With the point branch on, the stages outside `fusion_scales` add their pixels' nearest
    /// point feature (Table 5's "+3D"); `false` leaves them image-only.
    pub plain_fusion: bool,
    pub point: PmpConfig,
    pub aca: AcaConfig,
    pub gcmf: GcmfConfig,
    /// How plain fusion and GCMF start ([`FusionStart`]): `"random"` (Burn's initialisation, the
    /// default), or an identity start, `"rezero"` or `"gate_bias"`, under which every fusion path
    /// returns the decoder feature unchanged at initialisation.
    pub fusion_start: FusionStart,
    /// Give every stage a pre-fusion head, supervised as in the fused rows, whether or not it
    /// fuses. With `point_branch = false` this is the paired control of the fused rows
    /// (`baseline_preheads`): the same heads and loss terms, no point branch.
    pub pre_heads_everywhere: bool,
    /// The cloud PMP-Net is fed ([`InputCloud`]): the raw depth's (default) or, for the oracle
    /// row, the ground truth's.
    pub input_cloud: InputCloud,
}

/// The cloud the point branch reads.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum InputCloud {
    /// Sampled from the raw sensor depth, as the paper.
    #[default]
    Raw,
    /// Sampled from the ground-truth depth (a draw independent of the point loss's): an oracle
    /// that bounds what the 3D path can bring (`oracle_cloud` in the ablation).
    GroundTruth,
}

impl Default for GaaTsoConfig {
    fn default() -> Self {
        Self {
            image: ImageBranchConfig::default(),
            point_branch: true,
            fusion_scales: all_scales(),
            plain_fusion: true,
            point: PmpConfig::default(),
            aca: AcaConfig::default(),
            gcmf: GcmfConfig::default(),
            fusion_start: FusionStart::Random,
            pre_heads_everywhere: false,
            input_cloud: InputCloud::Raw,
        }
    }
}

/// The upper bound of `model.image.width`: a first stage of 1,024 channels is 32 times the
/// paper's, and its weights alone several GB.
pub const MAX_IMAGE_WIDTH: usize = 1024;

impl GaaTsoConfig {
    /// Checks the model section; errors name their field under `model.`.
    pub fn validate(&self) -> Result<(), ConfigError> {
        // First: the fusion layers' checks divide by it.
        if self.image.width == 0 || self.image.width > MAX_IMAGE_WIDTH {
            return Err(ConfigError::new(
                "model.image.width",
                format!("must be in 1..={MAX_IMAGE_WIDTH} (channels of the first stage; the paper's is 32)"),
            ));
        }
        if !self.point_branch && !self.fusion_scales.is_empty() {
            return Err(ConfigError::new("model.fusion_scales", "needs model.point_branch = true"));
        }
        if self.point_branch && self.point.steps < 3 && self.fusion_scales.iter().any(|s| s.stage() >= self.point.steps)
        {
            return Err(ConfigError::new(
                "model.fusion_scales",
                "stage k fuses P_k, so it needs at least k PMP-Net steps",
            ));
        }
        if !self.point_branch && self.input_cloud != InputCloud::Raw {
            return Err(ConfigError::new(
                "model.input_cloud",
                "needs model.point_branch = true (nothing reads the cloud)",
            ));
        }
        if self.point_branch && self.fusion_scales.is_empty() && !self.plain_fusion {
            return Err(ConfigError::new(
                "model",
                "point_branch = true with no fusion_scales and plain_fusion = false gives the point \
                 branch no path into the depth (only L_P would reach it, so the output equals the Baseline's); \
                 set plain_fusion = true (Table 5's +3D), add fusion_scales, or set point_branch = false",
            ));
        }
        self.point.validate().map_err(|e| e.under("model.point"))?;
        self.aca.validate().map_err(|e| e.under("model.aca"))?;
        self.gcmf.validate(self.image.width).map_err(|e| e.under("model.gcmf"))?;
        Ok(())
    }

    fn fused(&self) -> [bool; STAGES] {
        let mut f = [false; STAGES];
        for s in &self.fusion_scales {
            f[s.stage()] = true;
        }
        f
    }

    /// Stages with plain fusion: the point branch on, no GCMF there, `plain_fusion`.
    fn plain(&self) -> [bool; STAGES] {
        let fused = self.fused();
        std::array::from_fn(|k| self.point_branch && self.plain_fusion && !fused[k])
    }

    /// The network with lazily initialised parameters: their values are drawn from the
    /// device's generator when first read, so two calls give different weights. For weights
    /// that a seed fixes use [`GaaTsoConfig::init_seeded`]; a record loaded into this one
    /// replaces every value before any is drawn.
    pub fn init(&self, device: &Device) -> GaaTso {
        let (fused, plain) = (self.fused(), self.plain());
        let channels = self.image.width;
        // Both kinds of fusion place their pixels with the stage's pre-fusion depth.
        let pre_heads = std::array::from_fn(|k| fused[k] || plain[k] || self.pre_heads_everywhere);
        let start = self.fusion_start;
        GaaTso {
            image: self.image.init(pre_heads, device),
            point: self.point_branch.then(|| self.point.init(device)),
            aca: fused.iter().map(|&f| f.then(|| self.aca.init(self.point.width, channels, device))).collect(),
            gcmf: fused
                .iter()
                .map(|&f| f.then(|| self.gcmf.init(channels, device).with_start(start, device)))
                .collect(),
            plain: plain
                .iter()
                .map(|&p| p.then(|| PlainFusion::new(self.point.width, channels, device).with_start(start, device)))
                .collect(),
            input_cloud: self.input_cloud,
        }
    }

    /// The network with every initial weight fixed by `seed`, each part from a sub-seed of its
    /// own (`mix(seed, part, stage)`, [`seeded`]): the image branch's trunk (encoder,
    /// hourglasses, post-fusion heads), each pre-fusion head, PMP-Net, and each stage's ACA,
    /// GCMF and plain fusion. So rows of the ablation that share a seed start from identical
    /// image weights whatever else they add, and a fused row with an identity start computes
    /// its control's depth at initialisation (docs/design.md, "Paired rows").
    pub fn init_seeded(&self, seed: u64, device: &Device) -> GaaTso {
        let net = self.init(device);
        let draw = |part: u64, stage: usize, module: &dyn Fn()| {
            device.seed(mix(&[seed, part, stage as u64]));
            module();
        };
        draw(seeded::IMAGE_TRUNK, 0, &|| {
            materialise(&net.image.encoder);
            for s in &net.image.stages {
                materialise(&s.encoder);
                materialise(&s.decoder);
                materialise(&s.post_head);
            }
        });
        for (k, s) in net.image.stages.iter().enumerate() {
            if let Some(head) = &s.pre_head {
                draw(seeded::PRE_HEAD, k, &|| materialise(head));
            }
        }
        if let Some(point) = &net.point {
            draw(seeded::POINT, 0, &|| materialise(point));
        }
        for k in 0..STAGES {
            if let Some(m) = &net.aca[k] {
                draw(seeded::ACA, k, &|| materialise(m));
            }
            if let Some(m) = &net.gcmf[k] {
                draw(seeded::GCMF, k, &|| materialise(m));
            }
            if let Some(m) = &net.plain[k] {
                draw(seeded::PLAIN, k, &|| materialise(m));
            }
        }
        net
    }
}

/// The parts of [`GaaTsoConfig::init_seeded`], each drawn from its own sub-seed.
pub mod seeded {
    pub const IMAGE_TRUNK: u64 = 0x1A6E;
    pub const PRE_HEAD: u64 = 0x97E;
    pub const POINT: u64 = 0x9017;
    pub const ACA: u64 = 0xACA;
    pub const GCMF: u64 = 0x6C3F;
    pub const PLAIN: u64 = 0x91A1;
}

/// Draws every lazily initialised parameter of `module` now, in the module's visiting order.
fn materialise<M: Module>(module: &M) {
    struct Touch;
    impl burn::module::ModuleVisitor for Touch {
        fn visit_float<const D: usize>(&mut self, param: &burn::module::Param<Tensor<D>>) {
            let _ = param.val();
        }
    }
    module.visit(&mut Touch);
}

#[derive(Module, Debug)]
pub struct GaaTso {
    pub image: ImageBranch,
    pub point: Option<PmpNet>,
    /// Per stage, present where fused.
    pub aca: Vec<Option<Aca>>,
    pub gcmf: Vec<Option<Gcmf>>,
    /// Per stage, present where plain fusion runs.
    pub plain: Vec<Option<PlainFusion>>,
    /// The cloud the batches must give PMP-Net (the config's `input_cloud`).
    #[module(skip)]
    pub input_cloud: InputCloud,
}

/// Everything the losses and the outputs need.
#[derive(Clone, Debug)]
pub struct GaaTsoOutput {
    pub image: ImageOutput,
    /// PMP-Net's steps (empty for the Baseline).
    pub points: Vec<PmpStepOutput>,
    /// True in-ball neighbours per pixel of each fused stage (diagnostics).
    pub neighbour_counts: Vec<Option<Vec<u32>>>,
    /// GCMF's mean update gate `z` of each fused stage (`[1]`, detached), where the ConvGRU ran
    /// in Burn ops (every training step): diagnostics.
    pub gate_means: Vec<Option<Tensor<1>>>,
}

/// The fusion hook: ACA + GCMF at each fused stage, plain fusion at the others, against that
/// stage's PMP-Net step (the last step where PMP-Net has fewer than the stage's index).
struct GeometryFusion<'a> {
    model: &'a GaaTso,
    steps: &'a [PmpStepOutput],
    cameras: &'a [Intrinsics],
    counts: Vec<Option<Vec<u32>>>,
    gates: Vec<Option<Tensor<1>>>,
    policy: Policy,
}

impl StageFusion for GeometryFusion<'_> {
    fn fuse(&mut self, input: FusionInput) -> Tensor<4> {
        let k = input.stage;
        let Some(step) = self.steps.get(k).or(self.steps.last()) else { return input.feature };
        let [b, _, h, w] = input.pre_depth.dims();
        let cams: Vec<Intrinsics> = self.cameras.iter().map(|c| c.pooled(STAGE_FACTORS[k])).collect();
        let pixels = back_project(input.pre_depth, &cams); // [B, h·w, 3]
        let (Some(aca), Some(gcmf)) = (&self.model.aca[k], &self.model.gcmf[k]) else {
            return match &self.model.plain[k] {
                Some(plain) => plain.forward(input.feature, &pixels, &step.points, step.features.clone(), self.policy),
                None => input.feature,
            };
        };
        let neighbours = aca.search(&pixels, &input.pre_confidence, &step.points, w);
        let n = step.points.dims()[1];
        self.counts[k] = Some(neighbours.counts.clone());
        let geo = StageGeometry {
            aca,
            pixels: pixels.reshape([b * h * w, 3]),
            points: step.points.clone().reshape([b * n, 3]),
            projected: aca.project_points(step.features.clone()),
            neighbours: std::sync::Arc::new(neighbours),
        };
        let (out, gate) = gcmf.forward_gated(input.feature, &geo, self.policy);
        self.gates[k] = gate;
        out
    }

    fn feeds_next_stage(&self, stage: usize) -> bool {
        self.model.gcmf[stage].as_ref().is_some_and(|g| g.feeds_next_stage)
    }
}

impl GaaTso {
    /// `rgb: [B, 3, H, W]` 0..1, `raw_depth: [B, 1, H, W]` metres, `points: [B, N, 3]` the
    /// sampled raw-depth cloud (camera frame), `cameras`: intrinsics at `H × W` per sample.
    /// `training` switches PMP-Net's reference noise on. The host kernels run where
    /// `crate::ops` allows ([`Policy::Host`]).
    pub fn forward(
        &self,
        rgb: Tensor<4>,
        raw_depth: Tensor<4>,
        points: Tensor<3>,
        cameras: &[Intrinsics],
        training: bool,
    ) -> GaaTsoOutput {
        self.forward_with(rgb, raw_depth, points, cameras, training, Policy::Host)
    }

    /// [`GaaTso::forward`] with the policy passed down to every layer ([`Policy::Reference`]:
    /// Burn ops everywhere, the reference of the tests).
    pub fn forward_with(
        &self,
        rgb: Tensor<4>,
        raw_depth: Tensor<4>,
        points: Tensor<3>,
        cameras: &[Intrinsics],
        training: bool,
        policy: Policy,
    ) -> GaaTsoOutput {
        let steps = match &self.point {
            Some(pmp) => pmp.forward(points, training),
            None => Vec::new(),
        };
        let (counts, gates) = (vec![None; STAGES], vec![None; STAGES]);
        let mut hook = GeometryFusion { model: self, steps: &steps, cameras, counts, gates, policy };
        let image = self.image.forward_with(rgb, raw_depth, &mut hook, policy);
        let (neighbour_counts, gate_means) = (hook.counts, hook.gates);
        GaaTsoOutput { image, points: steps, neighbour_counts, gate_means }
    }
}

/// The terms of `L = L_I + λ·L_P`.
#[derive(Clone, Debug)]
pub struct FullLoss {
    pub total: Tensor<1>,
    pub image: ImageLoss,
    pub point: Option<PointLoss>,
}

/// docs/design.md, "Loss": `L = L_I + λ·L_P` (λ = 0.01 by default). `gt_points: [B, N, 3]` with `gt_valid`.
#[allow(clippy::too_many_arguments)]
pub fn full_loss(
    cfg: &ImageLossConfig,
    lambda: f32,
    out: &GaaTsoOutput,
    gt_depth: Tensor<4>,
    object_mask: Tensor<4>,
    gt_points: Tensor<3>,
    gt_valid: &[bool],
    epoch: usize,
) -> Result<FullLoss, crate::ModelError> {
    let image = image_loss(cfg, &out.image, gt_depth, object_mask, epoch);
    if out.points.is_empty() {
        return Ok(FullLoss { total: image.total.clone(), image, point: None });
    }
    let point = point_loss(&out.points, gt_points, gt_valid)?;
    Ok(FullLoss { total: image.total.clone() + point.total.clone() * lambda, image, point: Some(point) })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_point_branch_without_a_path_into_the_depth_is_rejected() {
        let cfg = GaaTsoConfig { fusion_scales: vec![], plain_fusion: false, ..Default::default() };
        let e = cfg.validate().unwrap_err();
        assert_eq!(e.field, "model");
        assert!(e.message.contains("no path into the depth") && e.message.contains("plain_fusion"), "{e}");
        // +3D (plain fusion everywhere) and the Baseline are fine.
        GaaTsoConfig { fusion_scales: vec![], ..Default::default() }.validate().unwrap();
        GaaTsoConfig { point_branch: false, fusion_scales: vec![], plain_fusion: false, ..Default::default() }
            .validate()
            .unwrap();
    }

    #[test]
    fn plain_fusion_fills_the_stages_without_gcmf() {
        let device = Device::flex();
        let net = GaaTsoConfig { fusion_scales: vec![Scale::Quarter], ..Default::default() }.init(&device);
        assert_eq!(net.plain.iter().map(Option::is_some).collect::<Vec<_>>(), [false, true, true]);
        assert_eq!(net.gcmf.iter().map(Option::is_some).collect::<Vec<_>>(), [true, false, false]);
        assert!(net.image.stages.iter().all(|s| s.pre_head.is_some()), "plain stages place X_p with D'_k");
        let base = GaaTsoConfig { point_branch: false, fusion_scales: vec![], ..Default::default() }.init(&device);
        assert!(base.plain.iter().all(Option::is_none) && base.image.stages.iter().all(|s| s.pre_head.is_none()));
    }
}
