//! One stage of the cascade: MSG-CHN's depth encoder + decoder, the pre-fusion head (only when
//! this stage is fused, docs/design.md, "Where GCMF's output goes") and the post-fusion head.

use burn::module::Module;
use burn::tensor::{Device, Tensor};

use super::depth_decoder::{Decoded, DepthDecoder};
use super::depth_encoder::DepthEncoder;
use super::head::DepthHead;
use crate::ops::Policy;

#[derive(Module, Debug)]
pub struct Hourglass {
    pub encoder: DepthEncoder,
    pub decoder: DepthDecoder,
    /// `(D'_k, C'_k)` from the decoder feature before fusion; absent when the stage is not fused.
    pub pre_head: Option<DepthHead>,
    /// `(D_k, C_k)` from the (fused) feature.
    pub post_head: DepthHead,
}

impl Hourglass {
    pub fn new(c_in: usize, channels: usize, fused: bool, device: &Device) -> Self {
        Self {
            encoder: DepthEncoder::new(c_in, channels, device),
            decoder: DepthDecoder::new(channels, device),
            pre_head: fused.then(|| DepthHead::new(channels, device)),
            post_head: DepthHead::new(channels, device),
        }
    }

    /// Encoder and decoder: `input: [B, c_in, h, w]`, guidance at (h, h/2, h/4), the previous
    /// stage's `(x2, x3, x4)`.
    pub fn decode(
        &self,
        input: Tensor<4>,
        guidance: [Tensor<4>; 3],
        prev: Option<[Tensor<4>; 3]>,
        policy: Policy,
    ) -> Decoded {
        self.decoder.forward(self.encoder.forward(input, prev, policy), guidance, policy)
    }
}
