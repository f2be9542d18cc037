//! The one sample type every reader returns (docs/datasets.md, "The sample"), so the model never knows the dataset.

use geom::{BackProjected, Intrinsics, Pose, back_project_depth};

use crate::error::DataError;
use crate::io::decode::Raster;

/// One RGB-D frame with its ground truth, at one resolution `width × height`, row-major.
///
/// Invariants (established by [`Sample::validated`], which every reader calls): every buffer has
/// the image's size; depth values are finite and ≥ 0 with 0 meaning missing (NaN, ±inf and
/// negative values become 0); RGB lies in `0..=1` (non-finite values become 0, others are
/// clamped).
#[derive(Clone, Debug, PartialEq)]
pub struct Sample {
    pub id: String,
    pub width: usize,
    pub height: usize,
    /// `[H, W, 3]`, 0..1.
    pub rgb: Vec<f32>,
    /// `[H, W]`, metres, 0 = missing (the sensor's depth, the network input).
    pub raw_depth: Vec<f32>,
    /// `[H, W]`, metres, 0 = invalid ground truth.
    pub gt_depth: Vec<f32>,
    /// `[H, W]`, true on transparent or specular object pixels.
    pub mask: Vec<bool>,
    /// Intrinsics at this resolution.
    pub intrinsics: Intrinsics,
    /// Camera-to-world transform (identity unless the dataset provides one).
    pub pose: Pose,
}

fn sanitise_depth(depth: &mut [f32]) {
    for z in depth {
        if !(z.is_finite() && *z > 0.0) {
            *z = 0.0;
        }
    }
}

impl Sample {
    /// A validated sample from a decoded RGB image and the other fields at its size, with the
    /// identity pose: how every file-based reader builds its samples.
    pub fn from_rgb_raster(
        id: String,
        rgb: Raster<[f32; 3]>,
        raw_depth: Vec<f32>,
        gt_depth: Vec<f32>,
        mask: Vec<bool>,
        intrinsics: Intrinsics,
    ) -> Result<Self, DataError> {
        let (width, height) = rgb.size();
        let rgb = rgb.data.into_iter().flatten().collect();
        Self { id, width, height, rgb, raw_depth, gt_depth, mask, intrinsics, pose: Pose::identity() }.validated()
    }

    /// Checks sizes and camera, and sanitises values as the type's invariants say.
    pub fn validated(self) -> Result<Self, DataError> {
        let Self { id, width, height, mut rgb, mut raw_depth, mut gt_depth, mask, intrinsics, pose } = self;
        if width == 0 || height == 0 {
            return Err(DataError::EmptyImage { id, width, height });
        }
        let n = width * height;
        for (field, len, channels) in [
            ("rgb", rgb.len(), 3),
            ("raw_depth", raw_depth.len(), 1),
            ("gt_depth", gt_depth.len(), 1),
            ("mask", mask.len(), 1),
        ] {
            if len != n * channels {
                return Err(DataError::FieldSize { id, field, len, expected: n * channels, width, height, channels });
            }
        }
        intrinsics.validate().map_err(|source| DataError::Camera { id: id.clone(), source })?;
        for c in &mut rgb {
            *c = if c.is_finite() { c.clamp(0.0, 1.0) } else { 0.0 };
        }
        sanitise_depth(&mut raw_depth);
        sanitise_depth(&mut gt_depth);
        Ok(Self { id, width, height, rgb, raw_depth, gt_depth, mask, intrinsics, pose })
    }

    /// Pixels with valid ground truth.
    pub fn valid_gt_pixels(&self) -> usize {
        self.gt_depth.iter().filter(|&&z| z > 0.0).count()
    }

    /// The valid raw depth back-projected into the camera frame (Eq. (1)) with pixel indices:
    /// the point-cloud branch's input before sampling. Errors only if the public fields were
    /// edited out of shape after [`Sample::validated`].
    pub fn raw_points(&self) -> Result<BackProjected, DataError> {
        back_project_depth(&self.raw_depth, self.width, self.height, &self.intrinsics, None)
            .map_err(|source| DataError::Camera { id: self.id.clone(), source })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parts(w: usize, h: usize) -> Sample {
        Sample {
            id: "s0".into(),
            width: w,
            height: h,
            rgb: vec![0.5; w * h * 3],
            raw_depth: vec![0.8; w * h],
            gt_depth: vec![0.8; w * h],
            mask: vec![false; w * h],
            intrinsics: Intrinsics::new(100.0, 100.0, w as f32 / 2.0, h as f32 / 2.0).unwrap(),
            pose: Pose::identity(),
        }
    }

    #[test]
    fn invalid_values_become_zero_and_rgb_is_clamped() {
        let mut p = parts(2, 2);
        p.raw_depth = vec![f32::NAN, -1.0, f32::INFINITY, 0.5];
        p.gt_depth = vec![0.0, f32::NEG_INFINITY, 1.0, f32::NAN];
        p.rgb[0] = 1.5;
        p.rgb[1] = f32::NAN;
        p.rgb[2] = -0.2;
        let s = p.validated().unwrap();
        assert_eq!(s.raw_depth, vec![0.0, 0.0, 0.0, 0.5]);
        assert_eq!(s.gt_depth, vec![0.0, 0.0, 1.0, 0.0]);
        assert_eq!(&s.rgb[..3], &[1.0, 0.0, 0.0]);
        assert_eq!(s.valid_gt_pixels(), 1);
        let pts = s.raw_points().unwrap();
        assert_eq!(pts.pixels, vec![3]);
    }

    #[test]
    fn wrong_sizes_name_the_field() {
        let mut p = parts(4, 3);
        p.gt_depth.pop();
        let e = p.validated().unwrap_err().to_string();
        assert!(e.contains("`gt_depth`") && e.contains("`s0`") && e.contains("expected 12"), "{e}");
        let mut p = parts(4, 3);
        p.rgb.truncate(12);
        assert!(p.validated().unwrap_err().to_string().contains("`rgb`"));
        assert!(matches!(parts(0, 3).validated().unwrap_err(), DataError::EmptyImage { .. }));
        let mut p = parts(4, 3);
        p.intrinsics.fx = -1.0;
        assert!(p.validated().unwrap_err().to_string().contains("`fx`"));
    }

    #[test]
    fn edited_fields_give_an_error_not_a_panic() {
        let mut s = parts(3, 3).validated().unwrap();
        s.raw_depth.truncate(4);
        assert!(s.raw_points().unwrap_err().to_string().contains("`s0`"));
    }

    #[test]
    fn an_all_zero_depth_map_gives_an_empty_cloud() {
        let mut p = parts(3, 3);
        p.raw_depth = vec![0.0; 9];
        assert!(p.validated().unwrap().raw_points().unwrap().is_empty());
    }
}
