//! The image branch (paper §III-B; docs/design.md, "The network"): encoder, then three cascaded
//! hourglasses at 1/4, 1/2 and 1/1 exactly as MSG-CHN's `network.forward`, each with depth +
//! confidence heads and a slot for fusion between the pre- and post-fusion heads. With fusion off
//! everywhere this is the paper's Baseline (Table 5, first row).

use burn::module::Module;
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

use super::encoder::{Encoder, EncoderKind};
use super::hourglass::Hourglass;
use super::resample::{masked_avg_pool, upsample};
use crate::ops::Policy;

/// `[model.image]` of a config.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ImageBranchConfig {
    pub encoder: EncoderKind,
    /// Hourglass channel width, `C` in the shape comments (MSG-CHN's repository: 32).
    pub width: usize,
    /// Published weights (`.safetensors`, `.pth` or `.pt`, supplied by the user), loaded when a
    /// training run starts (not on `--resume`): torchvision ImageNet weights for a ResNet
    /// encoder, an MSG-CHN checkpoint for `msgchn`; see [`super::pretrained`]. Unset: the
    /// branch starts from its random initialisation.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub pretrained: Option<std::path::PathBuf>,
}

impl Default for ImageBranchConfig {
    fn default() -> Self {
        Self { encoder: EncoderKind::Resnet18, width: 32, pretrained: None }
    }
}

/// The number of cascaded hourglass stages (the paper's 1/4, 1/2 and 1/1).
pub const STAGES: usize = 3;

/// The last (full-resolution) stage, whose outputs are the network's.
pub const LAST_STAGE: usize = STAGES - 1;

/// Down-sampling factor of each stage relative to the input (stage 1 = 1/4, 2 = 1/2, 3 = 1/1).
pub const STAGE_FACTORS: [usize; STAGES] = [4, 2, 1];

impl ImageBranchConfig {
    /// `pre_heads[k]`: whether stage k gets a pre-fusion head (where the full model inserts
    /// GCMF or plain fusion).
    pub fn init(&self, pre_heads: [bool; STAGES], device: &Device) -> ImageBranch {
        let channels = self.width;
        ImageBranch {
            encoder: Encoder::new(self.encoder, channels, device),
            stages: vec![
                Hourglass::new(1, channels, pre_heads[0], device),
                Hourglass::new(2, channels, pre_heads[1], device),
                Hourglass::new(2, channels, pre_heads[2], device),
            ],
        }
    }

    /// The input sizes the branch accepts: both sides positive multiples of 16 (the encoder
    /// goes down to 1/16 and every stride-2 step must round-trip exactly). A wrong size is
    /// named `input size`: the caller knows which config field sets it.
    pub fn check_input_size(&self, height: usize, width: usize) -> Result<(), crate::ConfigError> {
        if height == 0 || width == 0 || !height.is_multiple_of(16) || !width.is_multiple_of(16) {
            let message =
                format!("the image branch needs height and width that are multiples of 16, got {width}×{height}");
            return Err(crate::ConfigError::new("input size", message));
        }
        if self.width == 0 {
            return Err(crate::ConfigError::new("model.image.width", "must be at least 1"));
        }
        Ok(())
    }
}

#[derive(Module, Debug)]
pub struct ImageBranch {
    pub encoder: Encoder,
    pub stages: Vec<Hourglass>,
}

/// What the fusion hook is given at a fused stage.
pub struct FusionInput {
    /// 0, 1, 2 for the 1/4, 1/2, 1/1 stages.
    pub stage: usize,
    /// The decoder feature `[B, C, h, w]`.
    pub feature: Tensor<4>,
    /// `D'_k [B, 1, h, w]` (metres) and `C'_k [B, 1, h, w]`.
    pub pre_depth: Tensor<4>,
    pub pre_confidence: Tensor<4>,
}

/// Inserts a fused feature between the heads of the stages built with a pre-fusion head.
pub trait StageFusion {
    /// Returns the feature the post-fusion head sees, `[B, C, h, w]`.
    fn fuse(&mut self, input: FusionInput) -> Tensor<4>;

    /// Whether the fused feature of `stage` also replaces the decoder output `x4` that the next
    /// stage's encoder receives (the second reading of the paper's "sent to the decoder of the
    /// hourglass network"; `docs/design.md`, "Where GCMF's output goes"). Default: it feeds only
    /// the post-fusion head.
    fn feeds_next_stage(&self, _stage: usize) -> bool {
        false
    }
}

/// The identity hook (part 1: the pre-fusion head is computed, the feature passes unchanged).
pub struct NoFusion;

impl StageFusion for NoFusion {
    fn fuse(&mut self, input: FusionInput) -> Tensor<4> {
        input.feature
    }
}

/// One head's prediction at stage resolution and up-sampled to the input resolution.
#[derive(Clone, Debug)]
pub struct HeadOutput {
    /// `[B, 1, h, w]` at the stage's resolution.
    pub depth: Tensor<4>,
    pub confidence: Tensor<4>,
    /// `[B, 1, H, W]` (bilinear, align_corners, as MSG-CHN's `output_d14`/`output_d12`).
    pub depth_full: Tensor<4>,
    pub confidence_full: Tensor<4>,
}

#[derive(Clone, Debug)]
pub struct StageOutput {
    pub pre: Option<HeadOutput>,
    pub post: HeadOutput,
}

#[derive(Clone, Debug)]
pub struct ImageOutput {
    /// Stages at 1/4, 1/2, 1/1.
    pub stages: Vec<StageOutput>,
}

impl ImageOutput {
    /// The completed depth `D_3`, `[B, 1, H, W]`.
    pub fn depth(&self) -> Tensor<4> {
        self.stages[LAST_STAGE].post.depth.clone()
    }

    /// Its confidence `C_3`, `[B, 1, H, W]`.
    pub fn confidence(&self) -> Tensor<4> {
        self.stages[LAST_STAGE].post.confidence.clone()
    }
}

fn head_output(depth: Tensor<4>, confidence: Tensor<4>, factor: usize, policy: Policy) -> HeadOutput {
    HeadOutput {
        depth_full: upsample(depth.clone(), factor, policy),
        confidence_full: upsample(confidence.clone(), factor, policy),
        depth,
        confidence,
    }
}

impl ImageBranch {
    /// `rgb: [B, 3, H, W]` in 0..1, `raw_depth: [B, 1, H, W]` in metres (0 = missing), H and W
    /// multiples of 16 → every stage's heads; the host kernels as `policy` says (`crate::ops`).
    pub fn forward(&self, rgb: Tensor<4>, raw_depth: Tensor<4>, policy: Policy) -> ImageOutput {
        self.forward_with(rgb, raw_depth, &mut NoFusion, policy)
    }

    /// As [`ImageBranch::forward`], calling `fusion` at every stage that has a pre-fusion head.
    pub fn forward_with(
        &self,
        rgb: Tensor<4>,
        raw_depth: Tensor<4>,
        fusion: &mut dyn StageFusion,
        policy: Policy,
    ) -> ImageOutput {
        let [_, _, h, w] = raw_depth.dims();
        assert!(h % 16 == 0 && w % 16 == 0, "image size {w}×{h}: check_input_size should have rejected it");
        let enc = self.encoder.forward(rgb, raw_depth.clone(), policy); // [B, C, H/2^i, W/2^i], i = 0..4
        let mut stages = Vec::with_capacity(3);
        let mut prev_depth: Option<Tensor<4>> = None; // D_{k−1} at the previous stage's resolution
        let mut prev_feats: Option<[Tensor<4>; 3]> = None; // its decoder's (x2, x3, x4)
        for (k, stage) in self.stages.iter().enumerate() {
            let f = STAGE_FACTORS[k];
            // Guidance at the stage's 1, 1/2, 1/4: encoder maps 2−k, 3−k, 4−k.
            let guidance = [enc[2 - k].clone(), enc[3 - k].clone(), enc[4 - k].clone()];
            let pooled = masked_avg_pool(raw_depth.clone(), f); // [B, 1, H/f, W/f]
            let (input, base) = match prev_depth.take() {
                None => (pooled, None),
                Some(d) => {
                    let p = upsample(d, 2, policy); // [B, 1, H/f, W/f]
                    (Tensor::cat(vec![pooled, p.clone()], 1), Some(p)) // [B, 2, H/f, W/f]
                }
            };
            let decoded = stage.decode(input, guidance, prev_feats.take(), policy);
            let mut feature = decoded.feature; // [B, C, H/f, W/f]
            let mut x4 = decoded.x4;
            let pre = match &stage.pre_head {
                Some(head) => {
                    let (d, c) = head.forward(feature.clone(), base.clone(), policy);
                    feature =
                        fusion.fuse(FusionInput { stage: k, feature, pre_depth: d.clone(), pre_confidence: c.clone() });
                    if fusion.feeds_next_stage(k) {
                        x4 = feature.clone();
                    }
                    Some(head_output(d, c, f, policy))
                }
                None => None,
            };
            let (d, c) = stage.post_head.forward(feature, base, policy); // [B, 1, H/f, W/f] each
            prev_depth = Some(d.clone());
            prev_feats = Some([decoded.x2, decoded.x3, x4]);
            stages.push(StageOutput { pre, post: head_output(d, c, f, policy) });
        }
        ImageOutput { stages }
    }
}
