//! `L_I` (MSG-CHN's multi-scale loss with the confidence term; `docs/design.md`, "Loss"):
//! `L_I = Σ_k s_k(epoch)·MSE(up(D_k), D*) + Σ_k max(s_k, s_min)·MSE(up(D'_k), D*) + β·Σ_heads L_C`.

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
    /// Floor of the pre-fusion heads' depth weight, `max(s_k, pre_head_min_weight)`: those heads
    /// place ACA's query points and set its radius, so the schedule's late `s_k = 0` must not
    /// leave them unsupervised. 0 gives MSG-CHN's schedule unchanged.
    pub pre_head_min_weight: f32,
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
            pre_head_min_weight: 0.1,
        }
    }
}

impl ImageLossConfig {
    /// Checks the section; fields are named as in `train.loss`'s table (`loss.image.…`).
    pub fn validate(&self) -> Result<(), crate::ConfigError> {
        use crate::ConfigError;
        if self.scale_schedule.is_empty() {
            return Err(ConfigError::new("loss.image.scale_schedule", "give at least one entry"));
        }
        let mut last = 0;
        for (i, s) in self.scale_schedule.iter().enumerate() {
            match s.until_epoch {
                Some(e) if e <= last => {
                    return Err(ConfigError::new(
                        format!("loss.image.scale_schedule[{i}].until_epoch"),
                        "must increase",
                    ));
                }
                Some(e) => last = e,
                None if i + 1 != self.scale_schedule.len() => {
                    let field = format!("loss.image.scale_schedule[{i}]");
                    return Err(ConfigError::new(field, "only the last entry may omit until_epoch"));
                }
                None => {}
            }
            if s.weights.iter().any(|w| !(w.is_finite() && *w >= 0.0)) {
                return Err(ConfigError::new(
                    format!("loss.image.scale_schedule[{i}].weights"),
                    "must be finite and ≥ 0",
                ));
            }
        }
        if !(self.confidence_beta.is_finite() && self.confidence_beta >= 0.0) {
            return Err(ConfigError::new("loss.image.confidence_beta", "must be finite and ≥ 0"));
        }
        if !(self.pre_head_min_weight.is_finite() && self.pre_head_min_weight >= 0.0) {
            return Err(ConfigError::new("loss.image.pre_head_min_weight", "must be finite and ≥ 0"));
        }
        if !(self.confidence_tau.is_finite() && self.confidence_tau > 0.0) {
            return Err(ConfigError::new("loss.image.confidence_tau", "must be finite and > 0"));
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
        let pre = stage.pre.iter().map(|h| (h, s.max(cfg.pre_head_min_weight)));
        let heads: Vec<(&HeadOutput, f32)> = pre.chain(std::iter::once((&stage.post, s))).collect();
        for (head, s) in heads {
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

#[cfg(test)]
mod tests {
    use burn::tensor::{Device, TensorData};

    use super::*;
    use crate::image::StageOutput;

    fn head(depth: f32, device: &Device) -> HeadOutput {
        let t = |v: f32| Tensor::<4>::from_data(TensorData::new(vec![v; 4], [1, 1, 2, 2]), device);
        HeadOutput { depth: t(depth), confidence: t(0.5), depth_full: t(depth), confidence_full: t(0.5) }
    }

    /// GT 1 m everywhere; every head predicts a constant, so each MSE is (d − 1)².
    #[test]
    fn pre_fusion_heads_keep_their_floor_weight_when_the_schedule_drops_them() {
        let device = Device::flex();
        let out = ImageOutput {
            stages: vec![
                StageOutput { pre: Some(head(2.0, &device)), post: head(3.0, &device) }, // 1, 4
                StageOutput { pre: Some(head(1.5, &device)), post: head(0.0, &device) }, // 0.25, 1
                StageOutput { pre: Some(head(1.1, &device)), post: head(1.2, &device) }, // 0.01, 0.04
            ],
        };
        let gt = Tensor::<4>::ones([1, 1, 2, 2], &device);
        let cfg = ImageLossConfig { confidence_beta: 0.0, ..Default::default() };
        let loss = |cfg: &ImageLossConfig, epoch| {
            image_loss(cfg, &out, gt.clone(), gt.zeros_like(), epoch).total.into_data().try_to_vec::<f32>().unwrap()[0]
        };
        let close = |got: f32, want: f32| assert!((got - want).abs() < 1e-5, "{got} vs {want}");
        // Epoch 20, s = (0, 0, 1): pre-heads of stages 1–2 at 0.1, post-heads at 0.
        close(loss(&cfg, 20), 0.1 * 1.0 + 0.1 * 0.25 + 0.01 + 0.04);
        // Epoch 7, s = (0.1, 0.1, 1): the floor changes nothing.
        close(loss(&cfg, 7), 0.1 * (1.0 + 4.0) + 0.1 * (0.25 + 1.0) + 0.01 + 0.04);
        // Floor 0: MSG-CHN's schedule as published.
        close(loss(&ImageLossConfig { pre_head_min_weight: 0.0, ..cfg.clone() }, 20), 0.01 + 0.04);
        // A floor above s_k lifts only the pre-fusion heads.
        close(
            loss(&ImageLossConfig { pre_head_min_weight: 0.5, ..cfg.clone() }, 7),
            0.5 + 0.1 * 4.0 + 0.125 + 0.1 + 0.01 + 0.04,
        );
    }
}
