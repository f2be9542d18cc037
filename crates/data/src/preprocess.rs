//! Preprocessing (`docs/datasets.md`, "Preprocessing"): resize to the network resolution (nearest for depth and masks,
//! bilinear or nearest for RGB), intrinsics scaled per axis once, depth outside
//! `[depth_min, depth_max]` set to 0 in raw and GT.

use image::{ImageBuffer, Rgb, imageops};
use serde::{Deserialize, Serialize};

use crate::error::DataError;
use crate::sample::Sample;

/// How RGB is resampled. Depth and masks are always nearest (interpolating across a depth
/// edge invents surfaces that are not there).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RgbResize {
    /// Triangle filter (bilinear, widened when shrinking so it does not alias), as LIDF/TODE.
    #[default]
    Bilinear,
    /// Nearest neighbour, as the TransCG reference code (for parity with its numbers).
    Nearest,
}

/// Which source pixel a nearest-neighbour resize takes for output index `i` (of `dst`, from
/// `src`): the rule decides which raw-depth and mask pixels survive a 4× shrink.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum NearestRule {
    /// OpenCV's `INTER_NEAREST`, `⌊i · src/dst⌋` (1280 → 320 takes columns 0, 4, 8, …): what
    /// `cv2.resize` does in every reference pipeline (TransCG, ClearGrasp, LIDF), so the same
    /// pixels survive as in their numbers.
    #[default]
    OpenCv,
    /// Pixel-centre aligned, `⌊(i + ½) · src/dst⌋` (1280 → 320 takes columns 2, 6, 10, …).
    Centre,
}

/// `[data.preprocess]` of a config.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PreprocessConfig {
    /// Network input width in pixels.
    pub width: usize,
    /// Network input height in pixels.
    pub height: usize,
    /// Depth below this (metres) becomes 0 in raw and GT.
    pub depth_min: f32,
    /// Depth above this (metres) becomes 0 in raw and GT.
    pub depth_max: f32,
    pub rgb_resize: RgbResize,
    /// The nearest-neighbour rule for depth, masks (and RGB with `rgb_resize = "nearest"`).
    pub nearest: NearestRule,
}

impl Default for PreprocessConfig {
    fn default() -> Self {
        Self {
            width: 320,
            height: 240,
            depth_min: 0.3,
            depth_max: 1.5,
            rgb_resize: RgbResize::Bilinear,
            nearest: NearestRule::OpenCv,
        }
    }
}

/// How much of a raw depth map's valid depth lies outside the model's range (and is zeroed by
/// [`PreprocessConfig::apply`]), on each side: counted on the frame before any resize.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RangeDrop {
    /// Pixels with valid (> 0) raw depth.
    pub valid: u64,
    /// Of those, the ones nearer than `depth_min`.
    pub near: u64,
    /// Of those, the ones farther than `depth_max`.
    pub far: u64,
}

/// A warning when more than this share of the valid depth is nearer than `depth_min`: the
/// nearest surfaces are the objects on the table, and their depth (and GT) is being zeroed.
pub const RANGE_NEAR_WARN: f64 = 0.10;
/// A warning when more than this share of the valid depth is out of range on either side: what a
/// wrong depth scale does. Depth beyond `depth_max` alone is usually background, and only
/// reported.
pub const RANGE_ALL_WARN: f64 = 0.90;

impl RangeDrop {
    fn share(&self, n: u64) -> f64 {
        if self.valid == 0 { 0.0 } else { n as f64 / self.valid as f64 }
    }

    /// The share of the valid depth out of range, on either side.
    pub fn fraction(&self) -> f64 {
        self.share(self.near + self.far)
    }

    /// Whether the drop looks like a mistake (see [`RANGE_NEAR_WARN`], [`RANGE_ALL_WARN`]).
    pub fn is_warning(&self) -> bool {
        self.share(self.near) > RANGE_NEAR_WARN || self.fraction() > RANGE_ALL_WARN
    }

    /// `what: N% of the valid raw depth lies outside …`, each side's share, and a hint when
    /// [`Self::is_warning`].
    pub fn describe(&self, what: &str, cfg: &PreprocessConfig) -> String {
        let mut line = format!(
            "{what}: {:.1}% of the valid raw depth ({} of {} pixels) lies outside the model's range {:.2}–{:.2} m \
             and is ignored ({:.1}% nearer, {:.1}% farther)",
            100.0 * self.fraction(),
            self.near + self.far,
            self.valid,
            cfg.depth_min,
            cfg.depth_max,
            100.0 * self.share(self.near),
            100.0 * self.share(self.far),
        );
        if self.fraction() > RANGE_ALL_WARN {
            line.push_str(": nearly all of it; is the depth scale right? (0.001 = millimetres)");
        } else if self.share(self.near) > RANGE_NEAR_WARN {
            line.push_str(
                ": the nearest surfaces are the objects, and their depth and GT are dropped; lower \
                 data.preprocess.depth_min, or check the depth scale",
            );
        }
        line
    }
}

impl PreprocessConfig {
    /// What [`Self::apply`] will drop of `raw` (metres, 0 = missing) for being out of range.
    pub fn range_drop(&self, raw: &[f32]) -> RangeDrop {
        let mut d = RangeDrop::default();
        for &z in raw.iter().filter(|z| **z > 0.0) {
            d.valid += 1;
            d.near += u64::from(z < self.depth_min);
            d.far += u64::from(z > self.depth_max);
        }
        d
    }

    /// Rejects sizes and ranges that cannot work, naming the field.
    pub fn validate(&self) -> Result<(), DataError> {
        if self.width == 0 || self.height == 0 || self.width > 8192 || self.height > 8192 {
            return Err(DataError::config("preprocess.width/height", "each must be in 1..=8192"));
        }
        if !(self.depth_min.is_finite() && self.depth_min >= 0.0) {
            return Err(DataError::config("preprocess.depth_min", "must be finite and ≥ 0"));
        }
        if !(self.depth_max.is_finite() && self.depth_max > self.depth_min) {
            return Err(DataError::config("preprocess.depth_max", "must be finite and greater than depth_min"));
        }
        Ok(())
    }

    /// Resizes a validated native-resolution sample and applies the depth range.
    pub fn apply(&self, sample: Sample) -> Result<Sample, DataError> {
        let (w, h) = (self.width, self.height);
        let (sw, sh) = (sample.width, sample.height);
        let mut out = if (sw, sh) == (w, h) {
            sample
        } else {
            let cols = nearest_map(sw, w, self.nearest);
            let rows = nearest_map(sh, h, self.nearest);
            let rgb = match self.rgb_resize {
                RgbResize::Nearest => resample_nearest(&sample.rgb, sw, 3, &rows, &cols),
                RgbResize::Bilinear => resize_rgb_bilinear(&sample.rgb, sw, sh, w, h),
            };
            Sample {
                rgb,
                raw_depth: resample_nearest(&sample.raw_depth, sw, 1, &rows, &cols),
                gt_depth: resample_nearest(&sample.gt_depth, sw, 1, &rows, &cols),
                mask: resample_nearest(&sample.mask, sw, 1, &rows, &cols),
                intrinsics: sample.intrinsics.scaled((sw, sh), (w, h)),
                width: w,
                height: h,
                ..sample
            }
        };
        for z in out.raw_depth.iter_mut().chain(out.gt_depth.iter_mut()) {
            if *z < self.depth_min || *z > self.depth_max {
                *z = 0.0;
            }
        }
        out.validated()
    }
}

/// Nearest-neighbour resampling of a single-channel row-major map from `(w, h)` to `(tw, th)`
/// by OpenCV's rule ([`NearestRule::OpenCv`]): the resize of the evaluation protocols and of
/// `gaa-infer`'s outputs, as `cv2.resize(…, INTER_NEAREST)` in the reference code.
pub fn resize_nearest<T: Copy>(src: &[T], size: (usize, usize), to: (usize, usize)) -> Vec<T> {
    resize_nearest_by(src, size, to, NearestRule::OpenCv)
}

/// As [`resize_nearest`], by a chosen rule.
pub fn resize_nearest_by<T: Copy>(
    src: &[T],
    (w, h): (usize, usize),
    (tw, th): (usize, usize),
    rule: NearestRule,
) -> Vec<T> {
    resample_nearest(src, w, 1, &nearest_map(h, th, rule), &nearest_map(w, tw, rule))
}

/// For each of `dst` output positions, its source index (see [`NearestRule`]). OpenCV's rule
/// is computed as `resizeNN` does (`ifx = 1 / (dst / src)` in f64, then `⌊i · ifx⌋`), so
/// non-integer ratios round the same way; both clamp to `src − 1`, and a same-size map is the
/// identity.
fn nearest_map(src: usize, dst: usize, rule: NearestRule) -> Vec<usize> {
    match rule {
        NearestRule::OpenCv => {
            let ifx = 1.0 / (dst as f64 / src as f64);
            (0..dst).map(|i| ((i as f64 * ifx).floor() as usize).min(src - 1)).collect()
        }
        NearestRule::Centre => {
            let scale = src as f64 / dst as f64;
            (0..dst).map(|i| (((i as f64 + 0.5) * scale) as usize).min(src - 1)).collect()
        }
    }
}

/// Gathers rows × cols of a row-major image with `channels` values per pixel.
fn resample_nearest<T: Copy>(src: &[T], src_width: usize, channels: usize, rows: &[usize], cols: &[usize]) -> Vec<T> {
    let mut out = Vec::with_capacity(rows.len() * cols.len() * channels);
    for &r in rows {
        let row = &src[r * src_width * channels..(r + 1) * src_width * channels];
        for &c in cols {
            out.extend_from_slice(&row[c * channels..(c + 1) * channels]);
        }
    }
    out
}

fn resize_rgb_bilinear(src: &[f32], sw: usize, sh: usize, w: usize, h: usize) -> Vec<f32> {
    let img: ImageBuffer<Rgb<f32>, Vec<f32>> =
        ImageBuffer::from_raw(sw as u32, sh as u32, src.to_vec()).expect("validated sample has W×H×3 values");
    imageops::resize(&img, w as u32, h as u32, imageops::FilterType::Triangle).into_raw()
}

#[cfg(test)]
mod tests {
    use geom::{Intrinsics, Pose};

    use super::*;

    /// The share of valid raw depth outside the range is counted per side (holes are not valid
    /// depth). Depth nearer than the range (the objects) or nearly all of it out of range (a
    /// wrong scale) is a warning; background beyond the range alone is only reported.
    #[test]
    fn raw_depth_out_of_range_is_counted() {
        let cfg = PreprocessConfig::default();
        let d = cfg.range_drop(&[0.0, 0.2, 0.5, 1.0, 2.0, f32::MAX]);
        assert_eq!(d, RangeDrop { valid: 5, near: 1, far: 2 });
        assert!(d.is_warning(), "20% nearer than depth_min");
        let line = d.describe("frame", &cfg);
        assert!(line.contains("60.0%") && line.contains("0.30–1.50 m") && line.contains("20.0% nearer"), "{line}");
        assert!(line.contains("depth_min"), "{line}");
        let background = cfg.range_drop(&[0.5, 0.5, 2.0, 2.0]);
        assert!(!background.is_warning(), "depth beyond the range is usually background");
        assert!(background.describe("frame", &cfg).contains("50.0% farther"));
        let scaled = cfg.range_drop(&[30.0, 50.0, 80.0, 0.5, 40.0, 60.0, 70.0, 90.0, 99.0, 45.0, 55.0]);
        assert!(scaled.is_warning() && scaled.describe("frame", &cfg).contains("depth scale"));
        assert_eq!(cfg.range_drop(&[0.0; 4]).fraction(), 0.0);
    }

    fn sample(w: usize, h: usize) -> Sample {
        let n = w * h;
        Sample {
            id: "t".into(),
            width: w,
            height: h,
            rgb: (0..n * 3).map(|i| (i % 7) as f32 / 7.0).collect(),
            raw_depth: (0..n).map(|i| 0.2 + i as f32 * 0.1).collect(),
            gt_depth: (0..n).map(|i| 0.2 + i as f32 * 0.1).collect(),
            mask: (0..n).map(|i| i % 3 == 0).collect(),
            intrinsics: Intrinsics::new(100.0, 80.0, 4.0, 2.0).unwrap(),
            pose: Pose::identity(),
        }
        .validated()
        .unwrap()
    }

    #[test]
    fn the_centre_rule_is_centre_aligned() {
        let c = |s, d| nearest_map(s, d, NearestRule::Centre);
        assert_eq!(c(4, 2), vec![1, 3]);
        assert_eq!(c(5, 5), vec![0, 1, 2, 3, 4]);
        assert_eq!(c(2, 4), vec![0, 0, 1, 1]);
        assert_eq!(c(1280, 320).last(), Some(&1278));
    }

    /// OpenCV's `INTER_NEAREST` picks `⌊i · src/dst⌋`, here computed exactly in integers.
    #[test]
    fn the_default_rule_is_opencvs() {
        for (src, dst) in [(1280, 320), (720, 240), (640, 320), (480, 240), (1920, 320), (1080, 240), (7, 3), (3, 7)] {
            let want: Vec<usize> = (0..dst).map(|i| i * src / dst).collect();
            assert_eq!(nearest_map(src, dst, NearestRule::OpenCv), want, "{src} → {dst}");
        }
        assert_eq!(&nearest_map(1280, 320, NearestRule::OpenCv)[..3], &[0, 4, 8], "column 4i, not 4i + 2");
        assert_eq!(&nearest_map(1080, 240, NearestRule::OpenCv)[..4], &[0, 4, 9, 13], "a ratio of 4.5");
        assert_eq!(nearest_map(5, 5, NearestRule::OpenCv), vec![0, 1, 2, 3, 4]);
        assert_eq!(PreprocessConfig::default().nearest, NearestRule::OpenCv);
    }

    /// Whole frames of the three sensor sizes: every output pixel is the source pixel of the
    /// formula, in both axes.
    #[test]
    fn frames_resize_by_the_formula() {
        for (sw, sh) in [(1280, 720), (640, 480), (1920, 1080)] {
            let src: Vec<u32> = (0..sw * sh).map(|i| i as u32).collect();
            let got = resize_nearest(&src, (sw, sh), (320, 240));
            for y in 0..240 {
                for x in 0..320 {
                    let want = (y * sh / 240) * sw + x * sw / 320;
                    assert_eq!(got[y * 320 + x] as usize, want, "{sw}×{sh} at ({x}, {y})");
                }
            }
        }
    }

    #[test]
    fn resize_picks_depth_and_mask_and_scales_intrinsics() {
        let cfg = PreprocessConfig { width: 4, height: 2, depth_min: 0.0, depth_max: 100.0, ..Default::default() };
        let s = cfg.apply(sample(8, 4)).unwrap();
        assert_eq!((s.width, s.height), (4, 2));
        // OpenCV's rule: rows 0 and 2, cols 0,2,4,6 of an 8-wide map whose value at i is 0.2 + 0.1·i.
        let want: Vec<f32> = [0, 2, 4, 6, 16, 18, 20, 22].iter().map(|&i| 0.2 + i as f32 * 0.1).collect();
        assert_eq!(s.raw_depth, want);
        assert_eq!(s.mask, [0, 2, 4, 6, 16, 18, 20, 22].map(|i| i % 3 == 0).to_vec());
        let centre = PreprocessConfig { nearest: NearestRule::Centre, ..cfg };
        let s = centre.apply(sample(8, 4)).unwrap();
        let want: Vec<f32> = [9, 11, 13, 15, 25, 27, 29, 31].iter().map(|&i| 0.2 + i as f32 * 0.1).collect();
        assert_eq!(s.raw_depth, want, "the centre rule: rows 1 and 3, cols 1, 3, 5, 7");
        assert_eq!((s.intrinsics.fx, s.intrinsics.fy, s.intrinsics.cx, s.intrinsics.cy), (50.0, 40.0, 2.0, 1.0));
        assert_eq!(s.rgb.len(), 4 * 2 * 3);
        assert!(s.rgb.iter().all(|c| (0.0..=1.0).contains(c)));
    }

    #[test]
    fn depth_outside_the_range_becomes_zero() {
        let cfg = PreprocessConfig { width: 3, height: 2, depth_min: 0.25, depth_max: 0.65, ..Default::default() };
        let s = cfg.apply(sample(3, 2)).unwrap();
        let want = [0.0, 0.3, 0.4, 0.5, 0.6, 0.0];
        for (got, want) in s.raw_depth.iter().zip(want) {
            assert!((got - want).abs() < 1e-6, "{:?}", s.raw_depth);
        }
        assert_eq!(s.raw_depth.iter().filter(|&&z| z == 0.0).count(), 2);
        assert_eq!(s.gt_depth, s.raw_depth);
    }

    #[test]
    fn bad_configs_name_the_field() {
        let bad = PreprocessConfig { depth_max: 0.1, ..Default::default() };
        assert!(bad.validate().unwrap_err().to_string().contains("depth_max"));
        let bad = PreprocessConfig { width: 0, ..Default::default() };
        assert!(bad.validate().unwrap_err().to_string().contains("width"));
        let e = toml::from_str::<PreprocessConfig>("widht = 3").unwrap_err().to_string();
        assert!(e.contains("widht"), "{e}");
    }
}
