//! The whole network (SPEC §4): the image branch, PMP-Net on the back-projected raw depth, and
//! at each fused stage k, ACA from the stage's pre-fusion depth and confidence into `P_k`
//! followed by GCMF, whose output feeds the stage's post-fusion head. Configs reproduce the
//! paper's Table 5 (Baseline, +3D, GCMF at 1/4, 1/4+1/2, all three) and Table 6 (aggregation).

use burn::module::Module;
use burn::tensor::{Device, Tensor};
use geom::Intrinsics;
use serde::{Deserialize, Serialize};

use crate::aca::{Aca, AcaConfig, back_project};
use crate::fusion::{Gcmf, GcmfConfig, StageGeometry};
use crate::image::branch::STAGE_FACTORS;
use crate::image::{FusionInput, ImageBranch, ImageBranchConfig, ImageOutput, StageFusion};
use crate::loss::{ImageLoss, ImageLossConfig, PointLoss, image_loss, point_loss};
use crate::point::{POINT_FEATURES, PmpConfig, PmpNet, PmpStepOutput};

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
    /// Stages that fuse the point branch (any subset of "1/4", "1/2", "1/1").
    pub fusion_scales: Vec<Scale>,
    pub point: PmpConfig,
    pub aca: AcaConfig,
    pub gcmf: GcmfConfig,
}

impl Default for GaaTsoConfig {
    fn default() -> Self {
        Self {
            image: ImageBranchConfig::default(),
            point_branch: true,
            fusion_scales: all_scales(),
            point: PmpConfig::default(),
            aca: AcaConfig::default(),
            gcmf: GcmfConfig::default(),
        }
    }
}

impl GaaTsoConfig {
    pub fn validate(&self) -> Result<(), String> {
        if !self.point_branch && !self.fusion_scales.is_empty() {
            return Err("model.fusion_scales needs model.point_branch = true".into());
        }
        if self.point_branch && self.point.steps < 3 && self.fusion_scales.iter().any(|s| s.stage() >= self.point.steps)
        {
            return Err("model.fusion_scales: stage k fuses P_k, so it needs at least k PMP-Net steps".into());
        }
        self.point.validate()?;
        self.aca.validate()?;
        self.gcmf.validate(self.image.width)?;
        if self.image.width == 0 {
            return Err("model.image.width must be at least 1".into());
        }
        Ok(())
    }

    fn fused(&self) -> [bool; 3] {
        let mut f = [false; 3];
        for s in &self.fusion_scales {
            f[s.stage()] = true;
        }
        f
    }

    pub fn init(&self, device: &Device) -> GaaTso {
        let fused = self.fused();
        let w = self.image.width;
        GaaTso {
            image: self.image.init(fused, device),
            point: self.point_branch.then(|| self.point.init(device)),
            aca: fused.iter().map(|&f| f.then(|| self.aca.init(POINT_FEATURES, w, device))).collect(),
            gcmf: fused.iter().map(|&f| f.then(|| self.gcmf.init(w, device))).collect(),
        }
    }
}

#[derive(Module, Debug)]
pub struct GaaTso {
    pub image: ImageBranch,
    pub point: Option<PmpNet>,
    /// Per stage, present where fused.
    pub aca: Vec<Option<Aca>>,
    pub gcmf: Vec<Option<Gcmf>>,
}

/// Everything the losses and the outputs need.
#[derive(Clone, Debug)]
pub struct GaaTsoOutput {
    pub image: ImageOutput,
    /// PMP-Net's steps (empty for the Baseline).
    pub points: Vec<PmpStepOutput>,
    /// True in-ball neighbours per pixel of each fused stage (diagnostics).
    pub neighbour_counts: Vec<Option<Vec<u32>>>,
}

/// The fusion hook: ACA + GCMF at each fused stage, against that stage's PMP-Net step.
struct GeometryFusion<'a> {
    model: &'a GaaTso,
    steps: &'a [PmpStepOutput],
    cameras: &'a [Intrinsics],
    counts: Vec<Option<Vec<u32>>>,
}

impl StageFusion for GeometryFusion<'_> {
    fn fuse(&mut self, input: FusionInput) -> Tensor<4> {
        let k = input.stage;
        let (Some(aca), Some(gcmf)) = (&self.model.aca[k], &self.model.gcmf[k]) else { return input.feature };
        let step = &self.steps[k];
        let [b, _, h, w] = input.pre_depth.dims();
        let f = 1.0 / STAGE_FACTORS[k] as f32;
        let cams: Vec<Intrinsics> = self.cameras.iter().map(|c| c.scaled_by(f, f)).collect();
        let pixels = back_project(input.pre_depth, &cams); // [B, h·w, 3]
        let neighbours = aca.search(&pixels, &input.pre_confidence, &step.points, w);
        let n = step.points.dims()[1];
        self.counts[k] = Some(neighbours.counts.clone());
        let geo = StageGeometry {
            aca,
            pixels: pixels.reshape([b * h * w, 3]),
            points: step.points.clone().reshape([b * n, 3]),
            projected: aca.project_points(step.features.clone()),
            neighbours,
        };
        gcmf.forward(input.feature, &geo)
    }
}

impl GaaTso {
    /// `rgb: [B, 3, H, W]` 0..1, `raw_depth: [B, 1, H, W]` metres, `points: [B, N, 3]` the
    /// sampled raw-depth cloud (camera frame), `cameras`: intrinsics at `H × W` per sample.
    /// `training` switches PMP-Net's reference noise on.
    pub fn forward(
        &self,
        rgb: Tensor<4>,
        raw_depth: Tensor<4>,
        points: Tensor<3>,
        cameras: &[Intrinsics],
        training: bool,
    ) -> GaaTsoOutput {
        let steps = match &self.point {
            Some(pmp) => pmp.forward(points, training),
            None => Vec::new(),
        };
        let mut hook = GeometryFusion { model: self, steps: &steps, cameras, counts: vec![None, None, None] };
        let image = self.image.forward_with(rgb, raw_depth, &mut hook);
        let neighbour_counts = hook.counts;
        GaaTsoOutput { image, points: steps, neighbour_counts }
    }
}

/// The terms of `L = L_I + λ·L_P`.
#[derive(Clone, Debug)]
pub struct FullLoss {
    pub total: Tensor<1>,
    pub image: ImageLoss,
    pub point: Option<PointLoss>,
}

/// SPEC §5: `L = L_I + λ·L_P` (λ = 0.01 by default). `gt_points: [B, N, 3]` with `gt_valid`.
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
) -> Result<FullLoss, geom::GeomError> {
    let image = image_loss(cfg, &out.image, gt_depth, object_mask, epoch);
    if out.points.is_empty() {
        return Ok(FullLoss { total: image.total.clone(), image, point: None });
    }
    let point = point_loss(&out.points, gt_points, gt_valid)?;
    Ok(FullLoss { total: image.total.clone() + point.total.clone() * lambda, image, point: Some(point) })
}
