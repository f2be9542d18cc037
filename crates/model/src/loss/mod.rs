//! Losses (docs/design.md, "Loss"). Each equation lives in one file.

pub mod chamfer;
pub mod confidence;
pub mod image_loss;
pub mod masked_mse;
pub mod point_loss;

pub use chamfer::{chamfer_sq, chamfer_sq_against, chamfer_sq_host, chamfer_sq_masked};
pub use confidence::confidence_loss;
pub use image_loss::{ImageLoss, ImageLossConfig, LossRegion, ScaleWeights, image_loss};
pub use masked_mse::{masked_mse, masked_mse_in};
pub use point_loss::{PointLoss, point_loss, zero_move_floor};
