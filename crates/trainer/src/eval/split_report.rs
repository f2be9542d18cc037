//! One split's results, what `metrics.json` and `report.html` ([`super::report_html`]) are
//! written from.

use serde::{Deserialize, Serialize};

use crate::metrics::{ImageResult, Metrics, Protocol};

/// One split's results.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SplitReport {
    pub split: String,
    pub protocol: Protocol,
    /// Object-mask pixels with valid GT (the paper's numbers).
    pub masked: Metrics,
    pub masked_images: usize,
    /// Every valid GT pixel.
    pub all: Metrics,
    pub all_images: usize,
    pub images: Vec<ImageResult>,
    /// The indices into `images` whose panels were drawn (`panels/<split>/NNNN.png`), ascending.
    pub panels: Vec<usize>,
}
