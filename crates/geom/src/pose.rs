//! Camera-to-world extrinsics (a 4×4 homogeneous transform `T`).

use nalgebra::{Matrix4, Point3};

use crate::error::{GeomError, Result};

/// A validated camera-to-world transform and its inverse, both computed once.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pose {
    camera_to_world: Matrix4<f32>,
    world_to_camera: Matrix4<f32>,
}

impl Default for Pose {
    fn default() -> Self {
        Self::identity()
    }
}

impl Pose {
    /// The camera frame is the world frame.
    pub fn identity() -> Self {
        Self { camera_to_world: Matrix4::identity(), world_to_camera: Matrix4::identity() }
    }

    /// Accepts a finite, invertible affine transform whose last row is `[0, 0, 0, 1]`.
    pub fn from_camera_to_world(t: Matrix4<f32>) -> Result<Self> {
        if t.iter().any(|v| !v.is_finite()) {
            return Err(GeomError::BadExtrinsic("it has a NaN or infinite entry"));
        }
        let last = t.row(3);
        if (last[0], last[1], last[2], last[3]) != (0.0, 0.0, 0.0, 1.0) {
            return Err(GeomError::BadExtrinsic("its last row is not [0, 0, 0, 1]"));
        }
        let inv = t
            .try_inverse()
            .filter(|m| m.iter().all(|v| v.is_finite()))
            .ok_or(GeomError::BadExtrinsic("it is singular"))?;
        Ok(Self { camera_to_world: t, world_to_camera: inv })
    }

    /// Row-major 4×4 entries, as stored in dataset files.
    pub fn from_row_major(rows: [[f32; 4]; 4]) -> Result<Self> {
        Self::from_camera_to_world(Matrix4::from_fn(|r, c| rows[r][c]))
    }

    pub fn camera_to_world(&self) -> &Matrix4<f32> {
        &self.camera_to_world
    }

    pub fn world_to_camera(&self) -> &Matrix4<f32> {
        &self.world_to_camera
    }

    /// Eq. (2): a camera-frame point to the world frame, `T·[x, y, z, 1]ᵀ`.
    #[inline]
    pub fn to_world(&self, p: [f32; 3]) -> [f32; 3] {
        let q = self.camera_to_world.transform_point(&Point3::from(p));
        [q.x, q.y, q.z]
    }

    /// Inverse of Eq. (2): a world-frame point to the camera frame.
    #[inline]
    pub fn to_camera(&self, p: [f32; 3]) -> [f32; 3] {
        let q = self.world_to_camera.transform_point(&Point3::from(p));
        [q.x, q.y, q.z]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rigid() -> Pose {
        // 90° about Z, then a translation.
        Pose::from_row_major([[0.0, -1.0, 0.0, 0.5], [1.0, 0.0, 0.0, -0.2], [0.0, 0.0, 1.0, 1.0], [0.0, 0.0, 0.0, 1.0]])
            .unwrap()
    }

    #[test]
    fn world_and_back() {
        let pose = rigid();
        let p = [0.1, 0.2, 0.7];
        let w = pose.to_world(p);
        assert!((w[0] - 0.3).abs() < 1e-6 && (w[1] + 0.1).abs() < 1e-6 && (w[2] - 1.7).abs() < 1e-6, "{w:?}");
        let c = pose.to_camera(w);
        for i in 0..3 {
            assert!((c[i] - p[i]).abs() < 1e-6);
        }
    }

    #[test]
    fn unusable_matrices_are_rejected() {
        let mut m = Matrix4::identity();
        m[(3, 0)] = 1.0;
        assert!(Pose::from_camera_to_world(m).unwrap_err().to_string().contains("last row"));
        let mut m = Matrix4::<f32>::identity();
        m[(1, 1)] = 0.0;
        assert!(Pose::from_camera_to_world(m).unwrap_err().to_string().contains("singular"));
        let mut m = Matrix4::<f32>::identity();
        m[(0, 3)] = f32::NAN;
        assert!(Pose::from_camera_to_world(m).is_err());
    }
}
