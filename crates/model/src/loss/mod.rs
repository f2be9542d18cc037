//! Losses of SPEC §5. Each equation lives in one file.

pub mod chamfer;
pub mod confidence;
pub mod image_loss;
pub mod masked_mse;

pub use chamfer::chamfer_sq;
pub use confidence::confidence_loss;
pub use image_loss::{ImageLoss, ImageLossConfig, LossRegion, ScaleWeights, image_loss};
pub use masked_mse::{masked_mse, masked_mse_in};
