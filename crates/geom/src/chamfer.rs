//! Nearest-neighbour correspondences both ways between two clouds (Chamfer distance).

use rayon::prelude::*;

use crate::checks::check_cloud;
use crate::cloud::PointIndex;
use crate::error::Result;
use crate::knn::nearest;
use crate::lanes::{Columns, Lanes, SCAN_MAX_POINTS};

/// Queries per task of the scan both ways. Fixed, so the result does not depend on the
/// threads (it would not anyway: ties go to the lowest index whatever the split).
const SCAN_QUERIES: usize = 256;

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

/// The nearest neighbours both ways. Errors if either cloud is empty or has a non-finite point
/// (`a` is checked first). Clouds of up to 4,096 points each are scanned eight points at a
/// time, each distance computed once for both directions; larger ones get a tree each. Either
/// way the rows are the brute-force scan's, ties to the lowest index.
pub fn correspondences(a: &[[f32; 3]], b: &[[f32; 3]]) -> Result<Correspondences> {
    if a.len() <= SCAN_MAX_POINTS && b.len() <= SCAN_MAX_POINTS {
        check_cloud(a)?;
        check_cloud(b)?;
        return Ok(scanned(a, b));
    }
    let (ta, tb) = (PointIndex::new(a)?, PointIndex::new(b)?);
    correspondences_indexed(&ta, &tb)
}

/// [`correspondences`] of two valid small clouds: `a`'s points as the queries of a scan of `b`,
/// in blocks of [`SCAN_QUERIES`] side by side, whose nearest queries per point of `b` are joined
/// in block order.
fn scanned(a: &[[f32; 3]], b: &[[f32; 3]]) -> Correspondences {
    let lanes = Lanes::new(b);
    let parts: Vec<(Vec<(u32, f32)>, Columns)> = a
        .par_chunks(SCAN_QUERIES)
        .enumerate()
        .map(|(t, qs)| {
            let (mut rows, mut cols) = (Vec::with_capacity(qs.len()), Columns::new(&lanes));
            lanes.nearest_both_ways(qs, (t * SCAN_QUERIES) as u32, &mut rows, &mut cols);
            (rows, cols)
        })
        .collect();
    let mut cols = Columns::new(&lanes);
    let (mut a_to_b, mut a_to_b_sq) = (Vec::with_capacity(a.len()), Vec::with_capacity(a.len()));
    for (rows, part) in &parts {
        cols.join(part);
        a_to_b.extend(rows.iter().map(|r| r.0));
        a_to_b_sq.extend(rows.iter().map(|r| r.1));
    }
    cols.d.truncate(b.len());
    cols.at.truncate(b.len());
    Correspondences { a_to_b, a_to_b_sq, b_to_a: cols.at, b_to_a_sq: cols.d }
}

/// As [`correspondences`], with both trees already built.
pub fn correspondences_indexed(a: &PointIndex, b: &PointIndex) -> Result<Correspondences> {
    let (a_to_b, a_to_b_sq) = nearest(b, a.points())?;
    let (b_to_a, b_to_a_sq) = nearest(a, b.points())?;
    Ok(Correspondences { a_to_b, a_to_b_sq, b_to_a, b_to_a_sq })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::brute_force::nearest_one;
    use crate::simd::{SimdLevel, detected_simd_level, set_simd_level};

    fn assert_brute_force(what: &str, a: &[[f32; 3]], b: &[[f32; 3]], c: &Correspondences) {
        for (i, p) in a.iter().enumerate() {
            assert_eq!((c.a_to_b[i], c.a_to_b_sq[i]), nearest_one(b, p), "{what}: a[{i}]");
        }
        for (j, p) in b.iter().enumerate() {
            assert_eq!((c.b_to_a[j], c.b_to_a_sq[j]), nearest_one(a, p), "{what}: b[{j}]");
        }
    }

    /// Ties both ways, across the scan's blocks of queries and of points: repeated queries in
    /// different blocks of [`SCAN_QUERIES`], repeated points in different lanes, a cloud of one
    /// point repeated, sizes that are not multiples of 8; at every SIMD level, and the same rows
    /// as the trees.
    #[test]
    fn the_scan_both_ways_is_the_brute_force_one_with_its_ties() {
        let grid = |n: usize, seed: usize| -> Vec<[f32; 3]> {
            // Coordinates on a coarse grid, so that many distances tie exactly.
            (0..n).map(|i| [((i * 7 + seed) % 5) as f32 * 0.25, ((i * 3 + seed) % 4) as f32 * 0.25, 1.0]).collect()
        };
        let mut a = grid(3 * SCAN_QUERIES + 37, 1);
        a[2 * SCAN_QUERIES + 5] = a[3];
        let b = grid(301, 2);
        let same = vec![[0.5f32, -0.25, 2.0]; 13];
        for level in SimdLevel::available() {
            assert_eq!(set_simd_level(level), level);
            for (what, a, b) in
                [("grid", &a, &b), ("grid reversed", &b, &a), ("one point repeated", &a, &same), ("both", &same, &same)]
            {
                let c = correspondences(a, b).unwrap();
                assert_brute_force(&format!("{level:?} {what}"), a, b, &c);
                let trees =
                    correspondences_indexed(&PointIndex::new(a).unwrap(), &PointIndex::new(b).unwrap()).unwrap();
                assert_eq!(c, trees, "{level:?} {what}: the scan and the trees");
            }
        }
        set_simd_level(detected_simd_level());
    }

    #[test]
    fn an_empty_or_non_finite_cloud_is_named() {
        let good = [[0.0f32, 0.0, 1.0]];
        assert_eq!(correspondences(&[], &good).unwrap_err(), crate::GeomError::EmptyCloud);
        assert_eq!(correspondences(&good, &[]).unwrap_err(), crate::GeomError::EmptyCloud);
        let bad = [[0.0, 0.0, 1.0], [0.0, f32::NAN, 1.0]];
        assert!(matches!(correspondences(&good, &bad).unwrap_err(), crate::GeomError::NonFinitePoint { index: 1, .. }));
    }
}
