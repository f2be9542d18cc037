//! Nearest-neighbour correspondences both ways between two clouds (Chamfer distance).

use crate::cloud::PointIndex;
use crate::error::Result;
use crate::knn::nearest;

/// For every point of `a` its nearest point in `b`, and the reverse, with squared distances.
/// The Chamfer distance itself is recomputed from these indices with Burn ops so that gradients
/// flow; `chamfer_sq()` gives its value for checking.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Correspondences {
    pub a_to_b: Vec<u32>,
    pub a_to_b_sq: Vec<f32>,
    pub b_to_a: Vec<u32>,
    pub b_to_a_sq: Vec<f32>,
}

impl Correspondences {
    /// Squared-L2 Chamfer distance, `mean_a min_b ‖a − b‖² + mean_b min_a ‖a − b‖²` (PMP-Net's
    /// `CD²`, the training form).
    pub fn chamfer_sq(&self) -> f32 {
        let mean = |v: &[f32]| v.iter().map(|&x| x as f64).sum::<f64>() / v.len().max(1) as f64;
        (mean(&self.a_to_b_sq) + mean(&self.b_to_a_sq)) as f32
    }
}

/// Builds a tree on each cloud and finds the nearest neighbours both ways. Errors if either
/// cloud is empty or has a non-finite point.
pub fn correspondences(a: &[[f32; 3]], b: &[[f32; 3]]) -> Result<Correspondences> {
    let (ta, tb) = (PointIndex::new(a)?, PointIndex::new(b)?);
    correspondences_indexed(&ta, &tb)
}

/// As [`correspondences`], with both trees already built.
pub fn correspondences_indexed(a: &PointIndex, b: &PointIndex) -> Result<Correspondences> {
    let (a_to_b, a_to_b_sq) = nearest(b, a.points())?;
    let (b_to_a, b_to_a_sq) = nearest(a, b.points())?;
    Ok(Correspondences { a_to_b, a_to_b_sq, b_to_a, b_to_a_sq })
}
