//! The pictures every command draws, in one place: colour maps and tiles ([`colour`]: viridis
//! depth with its range, masks, RGB), a small raster canvas with a bitmap font ([`canvas`]: the
//! loss curve, the ablation chart), labelled multi-tile figures with colour bars ([`figure`]),
//! and the two panels users look at ([`panels`]: `gaa-eval`'s and `gaa-infer`'s).

pub mod canvas;
pub mod colour;
pub mod figure;
pub mod panels;
