//! `L_I` of SPEC §5 (MSG-CHN's multi-scale loss, architecture.md §6.1) with the confidence
//! term: `L_I = Σ_k s_k(epoch)·[MSE(up(D_k), D*) + MSE(up(D'_k), D*)] + β·Σ_heads L_C`.

use burn::tensor::Tensor;
use serde::{Deserialize, Serialize};

use super::confidence::confidence_loss;
use super::masked_mse::masked_mse_in;
use crate::image::{HeadOutput, ImageOutput};

/// Scale weights `(s_1/4, s_1/2, s_1/1)` that apply while `epoch < until_epoch` (epochs count
/// from 1, as MSG-CHN); the last entry (no `until_epoch`) applies afterwards.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScaleWeights {
    #[serde(default)]
    pub until_epoch: Option<usize>,
    pub weights: [f32; 3],
}

/// Which pixels the depth and confidence terms average over.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LossRegion {
    /// Every pixel with valid GT (MSG-CHN).
    #[default]
    Valid,
    /// Valid GT inside the object mask (TransCG's region for cluttered scenes).
    Object,
}

/// `[loss.image]` of a config.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ImageLossConfig {
    pub scale_schedule: Vec<ScaleWeights>,
    /// β of the confidence loss; 0 turns it off.
    pub confidence_beta: f32,
    /// τ of the confidence target, metres.
    pub confidence_tau: f32,
    pub region: LossRegion,
}

impl Default for ImageLossConfig {
    fn default() -> Self {
        Self {
            scale_schedule: vec![
                ScaleWeights { until_epoch: Some(6), weights: [1.0, 1.0, 1.0] },
                ScaleWeights { until_epoch: Some(11), weights: [0.1, 0.1, 1.0] },
                ScaleWeights { until_epoch: None, weights: [0.0, 0.0, 1.0] },
            ],
            confidence_beta: 0.1,
            confidence_tau: 0.05,
            region: LossRegion::Valid,
        }
    }
}

impl ImageLossConfig {
    pub fn validate(&self) -> Result<(), String> {
        if self.scale_schedule.is_empty() {
            return Err("loss.image.scale_schedule: give at least one entry".into());
        }
        let mut last = 0;
        for (i, s) in self.scale_schedule.iter().enumerate() {
            match s.until_epoch {
                Some(e) if e <= last => {
                    return Err(format!("loss.image.scale_schedule[{i}].until_epoch must increase"));
                }
                Some(e) => last = e,
                None if i + 1 != self.scale_schedule.len() => {
                    return Err(format!("loss.image.scale_schedule[{i}]: only the last entry may omit until_epoch"));
                }
                None => {}
            }
            if s.weights.iter().any(|w| !(w.is_finite() && *w >= 0.0)) {
                return Err(format!("loss.image.scale_schedule[{i}].weights must be finite and ≥ 0"));
            }
        }
        if !(self.confidence_beta.is_finite() && self.confidence_beta >= 0.0) {
            return Err("loss.image.confidence_beta must be finite and ≥ 0".into());
        }
        if !(self.confidence_tau.is_finite() && self.confidence_tau > 0.0) {
            return Err("loss.image.confidence_tau must be finite and > 0".into());
        }
        Ok(())
    }

    /// The scale weights at `epoch` (1-based).
    pub fn weights(&self, epoch: usize) -> [f32; 3] {
        let s = &self.scale_schedule;
        s.iter()
            .find(|w| w.until_epoch.is_some_and(|e| epoch < e))
            .unwrap_or_else(|| s.last().expect("validated"))
            .weights
    }
}

/// The terms of `L_I`, each `[1]`.
#[derive(Clone, Debug)]
pub struct ImageLoss {
    pub total: Tensor<1>,
    pub depth: Tensor<1>,
    pub confidence: Tensor<1>,
}

/// `out`: the branch's outputs; `gt: [B, 1, H, W]` metres (0 = invalid); `object_mask:
/// [B, 1, H, W]` in {0, 1} (needed for `LossRegion::Object`); `epoch` from 1.
pub fn image_loss(
    cfg: &ImageLossConfig,
    out: &ImageOutput,
    gt: Tensor<4>,
    object_mask: Tensor<4>,
    epoch: usize,
) -> ImageLoss {
    let mut region = gt.clone().greater_elem(0.0).float(); // [B, 1, H, W]
    if cfg.region == LossRegion::Object {
        region = region * object_mask;
    }
    let weights = cfg.weights(epoch);
    let device = gt.device();
    let mut depth = Tensor::<1>::zeros([1], &device);
    let mut conf = Tensor::<1>::zeros([1], &device);
    for (stage, &s) in out.stages.iter().zip(&weights) {
        let heads: Vec<&HeadOutput> = stage.pre.iter().chain(std::iter::once(&stage.post)).collect();
        for head in heads {
            if s > 0.0 {
                depth = depth + masked_mse_in(head.depth_full.clone(), gt.clone(), region.clone()) * s;
            }
            if cfg.confidence_beta > 0.0 {
                let c = confidence_loss(
                    head.confidence_full.clone(),
                    head.depth_full.clone(),
                    gt.clone(),
                    region.clone(),
                    cfg.confidence_tau,
                );
                conf = conf + c;
            }
        }
    }
    let confidence = conf * cfg.confidence_beta;
    ImageLoss { total: depth.clone() + confidence.clone(), depth, confidence }
}
