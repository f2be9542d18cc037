//! Farthest point sampling with the semantics of the PointNet++ CUDA kernel used by PMP-Net
//! (`pointnet2_ops` `furthest_point_sampling`).

use crate::cloud::sq_dist;
use crate::error::{GeomError, Result};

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
/// O(n·m) time, O(n) memory, sequential (parallelise over the batch, not within a cloud).
/// Errors: an empty cloud, a non-finite point, `m > n`.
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
    let skip: Vec<bool> = points.iter().map(|p| sq_dist(p, &[0.0; 3]) <= FPS_SKIP_SQ_NORM).collect();
    let mut running = vec![1e10f32; points.len()];
    let mut last = 0usize;
    chosen.push(0);
    for _ in 1..m {
        let origin = points[last];
        let (mut best, mut best_i) = (-1.0f32, 0usize);
        for (i, (p, r)) in points.iter().zip(running.iter_mut()).enumerate() {
            if skip[i] {
                continue;
            }
            let d = sq_dist(p, &origin).min(*r);
            *r = d;
            if d > best {
                best = d;
                best_i = i;
            }
        }
        last = best_i;
        chosen.push(last as u32);
    }
    Ok(chosen)
}
