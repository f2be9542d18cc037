//! Pinhole camera intrinsics: scaling, flipping, projection and back-projection.
//!
//! Pixel convention (TransCG `get_xyz`, ClearGrasp): `u` is the column, `v` the row, pixel
//! centres sit at integer coordinates, the camera looks down +Z, X to the right, Y down.

use serde::{Deserialize, Serialize};

use crate::error::{GeomError, Result};

/// Focal lengths and principal point in pixels, at one image resolution.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Intrinsics {
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
}

impl Intrinsics {
    /// Checked constructor: focal lengths must be finite and positive, the principal point finite.
    pub fn new(fx: f32, fy: f32, cx: f32, cy: f32) -> Result<Self> {
        let k = Self { fx, fy, cx, cy };
        k.validate()?;
        Ok(k)
    }

    /// Intrinsics of a camera with the given horizontal and vertical fields of view (radians),
    /// principal point at the image centre `(W/2, H/2)` (ClearGrasp synthetic convention).
    pub fn from_fov(width: usize, height: usize, fov_x: f32, fov_y: f32) -> Result<Self> {
        let half = |n: usize| n as f32 / 2.0;
        for (name, fov) in [("fov_x", fov_x), ("fov_y", fov_y)] {
            if !(fov.is_finite() && fov > 0.0 && fov < std::f32::consts::PI) {
                return Err(GeomError::BadCamera {
                    name,
                    value: fov as f64,
                    why: "a field of view must lie in (0, π) radians",
                });
            }
        }
        Self::new(half(width) / (fov_x / 2.0).tan(), half(height) / (fov_y / 2.0).tan(), half(width), half(height))
    }

    /// Rejects non-finite values and focal lengths ≤ 0, naming the field.
    pub fn validate(&self) -> Result<()> {
        for (name, value) in [("fx", self.fx), ("fy", self.fy)] {
            if !(value.is_finite() && value > 0.0) {
                return Err(GeomError::BadCamera {
                    name,
                    value: value as f64,
                    why: "focal lengths must be finite and > 0",
                });
            }
        }
        for (name, value) in [("cx", self.cx), ("cy", self.cy)] {
            if !value.is_finite() {
                return Err(GeomError::BadCamera {
                    name,
                    value: value as f64,
                    why: "the principal point must be finite",
                });
            }
        }
        Ok(())
    }

    /// The plausible fields of view, in degrees, of the cameras [`Self::check_frame`] accepts:
    /// from a long lens to a wide one short of a fisheye (a D435 sees 87° × 58°).
    pub const PLAUSIBLE_FOV_DEG: (f32, f32) = (5.0, 170.0);

    /// How far the principal point may lie from the frame's centre, as a fraction of the
    /// frame's side: real cameras keep it within a few percent, and intrinsics of another
    /// resolution (a 1280×720 matrix on a 640×480 stream) put it 25% or more away. Two pixels
    /// more are allowed on every frame, so that tiny ones do not fail on half a pixel.
    pub const MAX_CENTRE_OFFSET: f32 = 0.2;

    /// Checks that these intrinsics can belong to a `width × height` frame: the principal point
    /// inside the frame and within [`Self::MAX_CENTRE_OFFSET`] of its centre, and both fields of
    /// view within [`Self::PLAUSIBLE_FOV_DEG`]. The error says what the intrinsics imply (the
    /// frame size their principal point suggests, their fields of view).
    pub fn check_frame(&self, width: usize, height: usize) -> Result<()> {
        self.validate()?;
        let (w, h) = (width as f32, height as f32);
        let fail = |why: String| {
            Err(GeomError::FrameMismatch { fx: self.fx, fy: self.fy, cx: self.cx, cy: self.cy, width, height, why })
        };
        // Pixel centres at integers: the frame spans [-0.5, W - 0.5], its centre is (W - 1)/2.
        let implied = format!(
            "their principal point suggests a frame of about {:.0}×{:.0}",
            (2.0 * self.cx + 1.0).max(0.0),
            (2.0 * self.cy + 1.0).max(0.0)
        );
        let outside = !(-0.5..=w - 0.5).contains(&self.cx) || !(-0.5..=h - 0.5).contains(&self.cy);
        // Distances of the principal point from the centre, in pixels per axis.
        let (dx, dy) = ((self.cx - (w - 1.0) / 2.0).abs(), (self.cy - (h - 1.0) / 2.0).abs());
        // The tolerance is at least 2 pixels, so that tiny frames do not fail on half a pixel.
        let off = ((dx - 2.0).max(0.0) / w).max((dy - 2.0).max(0.0) / h);
        if outside {
            return fail(format!(
                "the principal point lies outside the frame ({implied}; intrinsics of another resolution?)"
            ));
        }
        if off > Self::MAX_CENTRE_OFFSET {
            let centre = (dx / w).max(dy / h);
            return fail(format!(
                "the principal point lies {:.0}% of the frame from its centre, more than {:.0}% ({implied}; \
                 intrinsics of another resolution?)",
                centre * 100.0,
                Self::MAX_CENTRE_OFFSET * 100.0
            ));
        }
        let fov = |side: f32, f: f32| 2.0 * (side / (2.0 * f)).atan().to_degrees();
        let (fov_x, fov_y) = (fov(w, self.fx), fov(h, self.fy));
        let (lo, hi) = Self::PLAUSIBLE_FOV_DEG;
        if [fov_x, fov_y].iter().any(|f| !(lo..=hi).contains(f)) {
            return fail(format!(
                "they give a field of view of {fov_x:.1}° × {fov_y:.1}°, outside the plausible {lo:.0}°–{hi:.0}° \
                 (focal lengths of another resolution, or in other units?)"
            ));
        }
        Ok(())
    }

    /// The intrinsics after resizing the image from `from = (W, H)` to `to = (W', H')`, per axis:
    /// `fx·W'/W, cx·W'/W, fy·H'/H, cy·H'/H` (docs/datasets.md, "Preprocessing").
    pub fn scaled(&self, from: (usize, usize), to: (usize, usize)) -> Self {
        self.scaled_by(to.0 as f32 / from.0 as f32, to.1 as f32 / from.1 as f32)
    }

    /// The intrinsics after scaling x by `sx` and y by `sy` (e.g. 1/4 for a quarter-resolution stage).
    pub fn scaled_by(&self, sx: f32, sy: f32) -> Self {
        Self { fx: self.fx * sx, fy: self.fy * sy, cx: self.cx * sx, cy: self.cy * sy }
    }

    /// The intrinsics of the image average-pooled over `factor × factor` blocks, as the image
    /// branch makes its 1/4 and 1/2 stages (`masked_avg_pool`; docs/design.md, "Stage
    /// intrinsics"). Stage pixel `u'` covers full-resolution pixels `f·u' … f·u' + f − 1`, whose
    /// centre is `f·u' + (f − 1)/2`, so `u' = (u + ½)/f − ½`: `cx' = (cx + ½)/f − ½`, `fx' = fx/f`.
    /// ([`Intrinsics::scaled_by`] with `1/f`, which maps `u` to `u/f`, would put the last
    /// full-resolution column of a block on the next stage pixel.)
    pub fn pooled(&self, factor: usize) -> Self {
        let s = 1.0 / factor as f32;
        Self { fx: self.fx * s, fy: self.fy * s, cx: (self.cx + 0.5) * s - 0.5, cy: (self.cy + 0.5) * s - 0.5 }
    }

    /// The intrinsics of the image mirrored left–right: `cx → W − 1 − cx`.
    pub fn flipped_horizontally(&self, width: usize) -> Self {
        Self { cx: width as f32 - 1.0 - self.cx, ..*self }
    }

    /// Eq. (1): pixel `(u, v)` with depth `z` (metres) to the camera-frame point
    /// `((u − cx)·z/fx, (v − cy)·z/fy, z)`.
    #[inline]
    pub fn back_project(&self, u: f32, v: f32, z: f32) -> [f32; 3] {
        [(u - self.cx) * z / self.fx, (v - self.cy) * z / self.fy, z]
    }

    /// Inverse of Eq. (1): the camera-frame point `p` to `(u, v, z)` with `u = fx·x/z + cx`,
    /// `v = fy·y/z + cy`. `None` for points at or behind the camera (`z ≤ 0`) or non-finite ones.
    #[inline]
    pub fn project(&self, p: [f32; 3]) -> Option<[f32; 3]> {
        let [x, y, z] = p;
        if !(z > 0.0 && x.is_finite() && y.is_finite() && z.is_finite()) {
            return None;
        }
        Some([self.fx * x / z + self.cx, self.fy * y / z + self.cy, z])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Intrinsics of the frame pass; a 1280×720 matrix on a 640×480 stream, one of 640×480 on
    /// 1280×720 frames, and focal lengths in millimetres are refused with what they imply.
    #[test]
    fn intrinsics_of_another_resolution_do_not_fit_the_frame() {
        let d435 = Intrinsics { fx: 615.0, fy: 615.0, cx: 319.5, cy: 239.5 };
        d435.check_frame(640, 480).unwrap();
        let hd = Intrinsics { fx: 910.0, fy: 910.0, cx: 640.0, cy: 360.0 };
        hd.check_frame(1280, 720).unwrap();
        let e = hd.check_frame(640, 480).unwrap_err().to_string();
        assert!(e.contains("640×480") && e.contains("outside the frame") && e.contains("1281×721"), "{e}");
        let e = d435.check_frame(1280, 720).unwrap_err().to_string();
        assert!(e.contains("from its centre") && e.contains("640×480"), "{e}");
        // Half a pixel off on a tiny frame is no mismatch (the tolerance is at least 2 pixels).
        Intrinsics { fx: 2.0, fy: 2.0, cx: 2.0, cy: 1.0 }.check_frame(4, 2).unwrap();
        let mm = Intrinsics { fx: 1.93, fy: 1.93, cx: 319.5, cy: 239.5 };
        let e = mm.check_frame(640, 480).unwrap_err().to_string();
        assert!(e.contains("field of view"), "{e}");
    }

    fn close(a: f32, b: f32, tol: f32) -> bool {
        (a - b).abs() <= tol
    }

    #[test]
    fn cleargrasp_d435_scaled_to_320x240() {
        let k = Intrinsics::new(921.0, 921.0, 642.0, 359.0).unwrap();
        let s = k.scaled((1280, 720), (320, 240));
        assert!(close(s.fx, 230.25, 1e-4), "{s:?}");
        assert!(close(s.fy, 307.0, 1e-4), "{s:?}");
        assert!(close(s.cx, 160.5, 1e-4), "{s:?}");
        assert!(close(s.cy, 119.667, 1e-3), "{s:?}");
    }

    #[test]
    fn back_project_then_project_returns_the_pixel() {
        let k = Intrinsics::new(230.25, 307.0, 160.5, 119.667).unwrap();
        for &(u, v, z) in &[(0.0, 0.0, 0.3), (319.0, 239.0, 1.5), (160.5, 119.667, 0.8), (17.0, 200.0, 0.42)] {
            let p = k.back_project(u, v, z);
            let [u2, v2, z2] = k.project(p).unwrap();
            assert!(close(u, u2, 1e-3) && close(v, v2, 1e-3) && close(z, z2, 1e-6), "{u},{v},{z} -> {u2},{v2},{z2}");
        }
    }

    #[test]
    fn principal_point_back_projects_onto_the_optical_axis() {
        let k = Intrinsics::new(500.0, 400.0, 10.0, 20.0).unwrap();
        assert_eq!(k.back_project(10.0, 20.0, 2.0), [0.0, 0.0, 2.0]);
        assert_eq!(k.back_project(15.0, 20.0, 2.0), [0.02, 0.0, 2.0]);
    }

    #[test]
    fn flip_mirrors_back_projection() {
        let k = Intrinsics::new(300.0, 300.0, 100.0, 60.0).unwrap();
        let f = k.flipped_horizontally(320);
        assert_eq!(f.cx, 219.0);
        // The point seen at column u appears at column W − 1 − u in the mirrored image, with x negated.
        let p = k.back_project(40.0, 30.0, 1.0);
        let q = f.back_project(319.0 - 40.0, 30.0, 1.0);
        assert!(close(p[0], -q[0], 1e-6) && p[1] == q[1] && p[2] == q[2]);
    }

    /// Every full-resolution pixel centre, back-projected at full resolution and projected with
    /// a stage's intrinsics, lands on the stage pixel whose pooling block holds it (`u / f`).
    /// `scaled_by(1/f)` fails this for the blocks' last columns and rows.
    #[test]
    fn pooled_stage_intrinsics_put_each_pixel_in_its_block() {
        let k = Intrinsics::new(83.0, 91.0, 47.3, 31.8).unwrap();
        for f in [1usize, 2, 4] {
            let stage = k.pooled(f);
            let (mut scaled_misses, cam_scaled) = (0, k.scaled_by(1.0 / f as f32, 1.0 / f as f32));
            for v in 0..64usize {
                for u in 0..96usize {
                    let p = k.back_project(u as f32, v as f32, 0.5 + (u + v) as f32 * 0.01);
                    let [su, sv, _] = stage.project(p).unwrap();
                    assert_eq!((su.round() as usize, sv.round() as usize), (u / f, v / f), "f {f}, pixel ({u}, {v})");
                    let [ru, _, _] = cam_scaled.project(p).unwrap();
                    scaled_misses += usize::from(ru.round() as usize != u / f);
                }
            }
            assert_eq!(scaled_misses > 0, f > 1, "f {f}: scaled_by misplaces some columns only when pooling");
        }
        let same = k.pooled(1);
        assert!(close(same.cx, k.cx, 1e-5) && close(same.cy, k.cy, 1e-5) && same.fx == k.fx, "{same:?}");
    }

    #[test]
    fn projection_rejects_points_behind_the_camera() {
        let k = Intrinsics::new(300.0, 300.0, 100.0, 60.0).unwrap();
        assert!(k.project([0.1, 0.1, 0.0]).is_none());
        assert!(k.project([0.1, 0.1, -1.0]).is_none());
        assert!(k.project([f32::NAN, 0.1, 1.0]).is_none());
    }

    #[test]
    fn bad_parameters_are_named() {
        let e = Intrinsics::new(0.0, 1.0, 0.0, 0.0).unwrap_err();
        assert!(e.to_string().contains("`fx`"), "{e}");
        let e = Intrinsics::new(1.0, 1.0, f32::NAN, 0.0).unwrap_err();
        assert!(e.to_string().contains("`cx`"), "{e}");
        assert!(Intrinsics::from_fov(1920, 1080, 0.0, 1.0).is_err());
    }

    #[test]
    fn fov_gives_cleargrasp_synthetic_focal_length() {
        // fx = W/2 / tan(fov_x/2) ≈ 1386.42 at 1920 wide (shared/data README).
        let fov_x = 2.0 * (960.0f32 / 1386.42).atan();
        let k = Intrinsics::from_fov(1920, 1080, fov_x, 1.0).unwrap();
        assert!(close(k.fx, 1386.42, 0.05), "{k:?}");
        assert_eq!((k.cx, k.cy), (960.0, 540.0));
    }
}
