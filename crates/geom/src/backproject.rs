//! Back-projection of a whole depth map into a point cloud (Eqs. (1)–(2)).

use crate::error::{GeomError, Result};
use crate::intrinsics::Intrinsics;
use crate::pose::Pose;

/// Valid depth: finite and strictly positive. Zero, negative, NaN and ±inf mean "missing".
#[inline]
pub fn is_valid_depth(z: f32) -> bool {
    z.is_finite() && z > 0.0
}

/// The points of one depth map and, for each, its pixel index `v·W + u` in the map.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct BackProjected {
    pub points: Vec<[f32; 3]>,
    pub pixels: Vec<u32>,
}

impl BackProjected {
    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }
}

/// Back-projects every valid pixel of a row-major `width × height` depth map (metres) with
/// Eq. (1), then into the world frame with Eq. (2) when `pose` is given. Invalid depth
/// (0, negative, NaN, inf) is skipped.
pub fn back_project_depth(
    depth: &[f32],
    width: usize,
    height: usize,
    intrinsics: &Intrinsics,
    pose: Option<&Pose>,
) -> Result<BackProjected> {
    let mut out = BackProjected::default();
    back_project_depth_into(depth, width, height, intrinsics, pose, &mut out)?;
    Ok(out)
}

/// As [`back_project_depth`], reusing the buffers of `out` (cleared first): one allocation at
/// most per buffer and call, none per pixel.
pub fn back_project_depth_into(
    depth: &[f32],
    width: usize,
    height: usize,
    intrinsics: &Intrinsics,
    pose: Option<&Pose>,
    out: &mut BackProjected,
) -> Result<()> {
    let expected = width * height;
    if depth.len() != expected {
        return Err(GeomError::DepthSize { len: depth.len(), width, height, expected });
    }
    if expected > u32::MAX as usize {
        return Err(GeomError::DepthSize { len: depth.len(), width, height, expected });
    }
    intrinsics.validate()?;
    out.points.clear();
    out.pixels.clear();
    let valid = depth.iter().filter(|z| is_valid_depth(**z)).count();
    out.points.reserve(valid);
    out.pixels.reserve(valid);
    for (v, row) in depth.chunks_exact(width.max(1)).enumerate() {
        for (u, &z) in row.iter().enumerate() {
            if !is_valid_depth(z) {
                continue;
            }
            let p = intrinsics.back_project(u as f32, v as f32, z);
            out.points.push(match pose {
                Some(pose) => pose.to_world(p),
                None => p,
            });
            out.pixels.push((v * width + u) as u32);
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn skips_invalid_depth_and_keeps_pixel_indices() {
        let k = Intrinsics::new(100.0, 100.0, 1.0, 0.5).unwrap();
        let depth = [1.0, 0.0, f32::NAN, -2.0, f32::INFINITY, 2.0];
        let bp = back_project_depth(&depth, 3, 2, &k, None).unwrap();
        assert_eq!(bp.pixels, vec![0, 5]);
        assert_eq!(bp.points[0], [-0.01, -0.005, 1.0]);
        assert_eq!(bp.points[1], [0.02, 0.01, 2.0]);
    }

    #[test]
    fn every_pixel_round_trips() {
        let (w, h) = (32, 24);
        let k = Intrinsics::new(230.25, 307.0, 160.5, 119.667).unwrap().scaled((320, 240), (w, h));
        let depth: Vec<f32> = (0..w * h).map(|i| 0.3 + (i % 97) as f32 * 0.01).collect();
        let bp = back_project_depth(&depth, w, h, &k, None).unwrap();
        assert_eq!(bp.len(), w * h);
        for (p, &pix) in bp.points.iter().zip(&bp.pixels) {
            let [u, v, z] = k.project(*p).unwrap();
            let (u0, v0) = ((pix as usize % w) as f32, (pix as usize / w) as f32);
            assert!((u - u0).abs() < 1e-3 && (v - v0).abs() < 1e-3, "pixel {pix}: {u},{v}");
            assert!((z - depth[pix as usize]).abs() < 1e-6);
        }
    }

    #[test]
    fn world_frame_round_trips_through_the_pose() {
        let k = Intrinsics::new(50.0, 50.0, 2.0, 2.0).unwrap();
        let pose = Pose::from_row_major([
            [1.0, 0.0, 0.0, 0.1],
            [0.0, 0.0, -1.0, 0.2],
            [0.0, 1.0, 0.0, 0.3],
            [0.0, 0.0, 0.0, 1.0],
        ])
        .unwrap();
        let depth = vec![0.5; 16];
        let bp = back_project_depth(&depth, 4, 4, &k, Some(&pose)).unwrap();
        for (p, &pix) in bp.points.iter().zip(&bp.pixels) {
            let [u, v, _] = k.project(pose.to_camera(*p)).unwrap();
            assert!((u - (pix % 4) as f32).abs() < 1e-4 && (v - (pix / 4) as f32).abs() < 1e-4);
        }
    }

    #[test]
    fn wrong_size_and_empty_maps() {
        let k = Intrinsics::new(1.0, 1.0, 0.0, 0.0).unwrap();
        let e = back_project_depth(&[1.0; 5], 3, 2, &k, None).unwrap_err();
        assert!(matches!(e, GeomError::DepthSize { len: 5, expected: 6, .. }));
        assert!(back_project_depth(&[], 0, 0, &k, None).unwrap().is_empty());
        assert!(back_project_depth(&[0.0; 6], 3, 2, &k, None).unwrap().is_empty());
    }
}
