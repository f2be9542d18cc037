//! Farthest point sampling with the semantics of the PointNet++ CUDA kernel used by PMP-Net
//! (`pointnet2_ops` `furthest_point_sampling`).

use crate::cloud::sq_dist;
use crate::error::{GeomError, Result};
use crate::lanes::Lanes;

/// Points with `‖p‖² ≤` this are never picked after the first (the reference kernel's
/// `if (mag <= 1e-3) continue;`, which skips zero-depth pixels at the camera origin).
pub const FPS_SKIP_SQ_NORM: f32 = 1e-3;

/// Indices of `m` points chosen by farthest point sampling:
/// start at index 0; keep, for every point, the running minimum of its squared distance to the
/// points chosen so far (initialised to 1e10); pick the argmax (lowest index on ties); points
/// within [`FPS_SKIP_SQ_NORM`] of the origin are skipped. Where every remaining point is skipped
/// or already chosen at distance 0 (for instance a cloud of identical points), the reference
/// returns index 0 or repeats, and so does this: the result always has `m` entries.
///
/// O(n·m) time, O(n) memory, sequential (parallelise over the batch, not within a cloud). Each
/// round is one pass over the running minima and their first maximum, eight points at a time
/// (`lanes.rs`); the distance is
/// [`sq_dist`]'s expression, so the picks are the definition's to the bit (tested at every
/// [`crate::SimdLevel`]). Errors: an empty cloud, a non-finite point, `m > n`.
pub fn farthest_point_sample(points: &[[f32; 3]], m: usize) -> Result<Vec<u32>> {
    if points.is_empty() {
        return Err(GeomError::EmptyCloud);
    }
    if let Some(index) = points.iter().position(|p| p.iter().any(|c| !c.is_finite())) {
        return Err(GeomError::NonFinitePoint { index, point: points[index] });
    }
    if m > points.len() {
        return Err(GeomError::SampleTooLarge { requested: m, available: points.len() });
    }
    let mut chosen = Vec::with_capacity(m);
    if m == 0 {
        return Ok(chosen);
    }
    // A skipped point (and the padding) holds a running minimum of −1, below every distance,
    // so it never wins a round.
    let lanes = Lanes::new(points);
    let mut running = vec![SKIPPED; lanes.padded_len()];
    for (i, p) in points.iter().enumerate() {
        if sq_dist(p, &[0.0; 3]) > FPS_SKIP_SQ_NORM {
            running[i] = 1e10;
        }
    }
    let mut last = 0usize;
    chosen.push(0);
    for _ in 1..m {
        let (best, at) = lanes.farthest_round(&mut running, &points[last]);
        // No point left (all skipped): the reference's index 0.
        last = if best > SKIPPED { at } else { 0 };
        chosen.push(last as u32);
    }
    Ok(chosen)
}

/// The running minimum of a point that is never picked.
const SKIPPED: f32 = -1.0;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::SimdLevel;

    /// At every vector level: the picks equal the definition (`brute_force`) on a cloud whose
    /// size is not a whole number of lanes, with points at the origin (skipped), duplicates
    /// (ties, lowest index first) and more samples than distinct points (repeats).
    #[test]
    fn every_level_picks_as_the_definition() {
        let mut s = 7u64;
        let mut next = || {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (s >> 40) as f32 / (1u64 << 24) as f32
        };
        let mut cloud: Vec<[f32; 3]> = (0..203).map(|_| [next() - 0.5, next() - 0.5, next() + 0.2]).collect();
        cloud[17] = [0.0; 3];
        cloud[90] = [0.01, 0.0, 0.0];
        cloud[150] = cloud[40];
        let grid: Vec<[f32; 3]> = (0..5).map(|i| [i as f32, 0.0, 1.0]).chain([[0.0; 3], [2.0, 0.0, 1.0]]).collect();
        let zeros = vec![[0.0f32; 3]; 9];
        for level in SimdLevel::available() {
            assert_eq!(crate::set_simd_level(level), level);
            for (points, m) in [(&cloud, 64), (&cloud, 203), (&grid, 7), (&zeros, 4)] {
                let want = crate::brute_force::farthest_point_sample(points, m);
                assert_eq!(farthest_point_sample(points, m).unwrap(), want, "{level:?}, {} → {m}", points.len());
            }
        }
        crate::set_simd_level(crate::detected_simd_level());
    }
}
