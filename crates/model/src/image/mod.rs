//! The image branch of GAA-TSO (paper §III-B; MSG-CHN; docs/design.md, "The network"), one file per
//! block type.

pub mod basic_block;
pub mod branch;
pub mod depth_decoder;
pub mod depth_encoder;
pub mod encoder;
pub mod head;
pub mod hourglass;
pub mod msgchn_encoder;
pub mod msgchn_layers;
pub mod pretrained;
pub mod resample;
pub mod resnet_encoder;
pub mod upsample_step;

pub use branch::{
    FusionInput, HeadOutput, ImageBranch, ImageBranchConfig, ImageOutput, NoFusion, StageFusion, StageOutput,
};
pub use encoder::EncoderKind;
