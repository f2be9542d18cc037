//! Training augmentation (docs/datasets.md, "Augmentation"): horizontal flip with the principal point mirrored, and
//! colour jitter on RGB only. Off for evaluation. Reproducible: every draw comes from the
//! generator the caller passes, which the dataset seeds from (seed, epoch, sample index).

use rand::{RngExt, rngs::StdRng};
use serde::{Deserialize, Serialize};

use crate::error::DataError;
use crate::sample::Sample;

/// `[data.augment]` of a config. Each jitter is the half-width of a uniform range around "no
/// change": brightness 0.2 scales RGB by a factor in [0.8, 1.2].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AugmentConfig {
    /// Whether training samples are augmented at all (evaluation never is).
    pub enabled: bool,
    /// Probability of a left–right flip.
    pub flip_prob: f32,
    /// Probability that colour jitter is applied (TransCG/LIDF use 0.8).
    pub jitter_prob: f32,
    pub brightness: f32,
    pub contrast: f32,
    pub saturation: f32,
    /// Hue rotation, as a fraction of a full turn.
    pub hue: f32,
}

impl Default for AugmentConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            flip_prob: 0.5,
            jitter_prob: 0.8,
            brightness: 0.2,
            contrast: 0.2,
            saturation: 0.2,
            hue: 0.02,
        }
    }
}

impl AugmentConfig {
    pub fn validate(&self) -> Result<(), DataError> {
        for (field, p) in [("augment.flip_prob", self.flip_prob), ("augment.jitter_prob", self.jitter_prob)] {
            if !(0.0..=1.0).contains(&p) {
                return Err(DataError::config(field, "a probability must be in 0..=1"));
            }
        }
        for (field, v, max) in [
            ("augment.brightness", self.brightness, 1.0),
            ("augment.contrast", self.contrast, 1.0),
            ("augment.saturation", self.saturation, 1.0),
            ("augment.hue", self.hue, 0.5),
        ] {
            if !(0.0..=max).contains(&v) {
                return Err(DataError::config(field, format!("must be in 0..={max}")));
            }
        }
        Ok(())
    }

    /// Augments one preprocessed sample. The number of draws from `rng` is fixed (six), so one
    /// sample's augmentation never shifts another's.
    pub fn apply(&self, mut s: Sample, rng: &mut StdRng) -> Sample {
        let draws: [f32; 6] = std::array::from_fn(|_| rng.random::<f32>());
        if !self.enabled {
            return s;
        }
        if draws[0] < self.flip_prob {
            flip_rows(&mut s.rgb, s.width, 3);
            flip_rows(&mut s.raw_depth, s.width, 1);
            flip_rows(&mut s.gt_depth, s.width, 1);
            flip_rows(&mut s.mask, s.width, 1);
            s.intrinsics = s.intrinsics.flipped_horizontally(s.width);
        }
        if draws[1] < self.jitter_prob {
            let spread = |u: f32, half: f32| 1.0 + (2.0 * u - 1.0) * half;
            let jitter = ColourJitter {
                brightness: spread(draws[2], self.brightness),
                contrast: spread(draws[3], self.contrast),
                saturation: spread(draws[4], self.saturation),
                hue_turns: (2.0 * draws[5] - 1.0) * self.hue,
            };
            jitter.apply(&mut s.rgb);
        }
        s
    }
}

/// Mirrors every row of a row-major image with `channels` values per pixel.
fn flip_rows<T>(data: &mut [T], width: usize, channels: usize) {
    for row in data.chunks_exact_mut(width * channels) {
        row.reverse();
        if channels > 1 {
            for px in row.chunks_exact_mut(channels) {
                px.reverse();
            }
        }
    }
}

/// Brightness, contrast, saturation factors and a hue rotation (turns) applied in that order.
struct ColourJitter {
    brightness: f32,
    contrast: f32,
    saturation: f32,
    hue_turns: f32,
}

impl ColourJitter {
    fn apply(&self, rgb: &mut [f32]) {
        let luma = |p: &[f32]| 0.299 * p[0] + 0.587 * p[1] + 0.114 * p[2];
        let n = (rgb.len() / 3).max(1) as f32;
        let mean = rgb.chunks_exact(3).map(luma).sum::<f32>() / n * self.brightness;
        // Hue rotation about the grey axis in YIQ space.
        let (sin, cos) = (self.hue_turns * std::f32::consts::TAU).sin_cos();
        for p in rgb.chunks_exact_mut(3) {
            let mut c = [p[0] * self.brightness, p[1] * self.brightness, p[2] * self.brightness];
            for v in &mut c {
                *v = mean + (*v - mean) * self.contrast;
            }
            let y = luma(&c);
            for v in &mut c {
                *v = y + (*v - y) * self.saturation;
            }
            let i = 0.596 * c[0] - 0.274 * c[1] - 0.322 * c[2];
            let q = 0.211 * c[0] - 0.523 * c[1] + 0.312 * c[2];
            let (i, q) = (i * cos - q * sin, i * sin + q * cos);
            p[0] = (y + 0.956 * i + 0.621 * q).clamp(0.0, 1.0);
            p[1] = (y - 0.272 * i - 0.647 * q).clamp(0.0, 1.0);
            p[2] = (y - 1.106 * i + 1.703 * q).clamp(0.0, 1.0);
        }
    }
}

#[cfg(test)]
mod tests {
    use geom::{Intrinsics, Pose};
    use rand::SeedableRng;

    use super::*;

    fn sample() -> Sample {
        Sample {
            id: "a".into(),
            width: 3,
            height: 2,
            rgb: (0..18).map(|i| i as f32 / 18.0).collect(),
            raw_depth: vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0],
            gt_depth: vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0],
            mask: vec![true, false, false, false, false, true],
            intrinsics: Intrinsics::new(10.0, 10.0, 0.5, 1.0).unwrap(),
            pose: Pose::identity(),
        }
    }

    #[test]
    fn flip_mirrors_every_field_and_the_principal_point() {
        let cfg = AugmentConfig { flip_prob: 1.0, jitter_prob: 0.0, ..Default::default() };
        let s = cfg.apply(sample(), &mut StdRng::seed_from_u64(0));
        assert_eq!(s.raw_depth, vec![3.0, 2.0, 1.0, 6.0, 5.0, 4.0]);
        assert_eq!(s.mask, vec![false, false, true, true, false, false]);
        let px = |i: usize| (s.rgb[3 * i] * 18.0).round() as usize;
        assert_eq!((px(0), px(2), px(3)), (6, 0, 15));
        assert_eq!(s.rgb[1] * 18.0, 7.0, "channels stay in RGB order");
        assert_eq!(s.intrinsics.cx, 1.5);
    }

    #[test]
    fn same_seed_same_result_and_disabled_is_identity() {
        let cfg = AugmentConfig { jitter_prob: 1.0, ..Default::default() };
        let a = cfg.apply(sample(), &mut StdRng::seed_from_u64(7));
        let b = cfg.apply(sample(), &mut StdRng::seed_from_u64(7));
        assert_eq!(a, b);
        assert_ne!(a.rgb, sample().rgb, "jitter changes colour");
        assert_eq!(a.gt_depth.iter().sum::<f32>(), 21.0, "jitter leaves depth alone");
        let off = AugmentConfig { enabled: false, ..Default::default() };
        assert_eq!(off.apply(sample(), &mut StdRng::seed_from_u64(7)), sample());
    }

    #[test]
    fn neutral_jitter_keeps_colours() {
        let mut rgb = vec![0.2, 0.5, 0.9, 0.1, 0.1, 0.1];
        ColourJitter { brightness: 1.0, contrast: 1.0, saturation: 1.0, hue_turns: 0.0 }.apply(&mut rgb);
        for (a, b) in rgb.iter().zip([0.2, 0.5, 0.9, 0.1, 0.1, 0.1]) {
            assert!((a - b).abs() < 2e-3, "{rgb:?}");
        }
    }

    #[test]
    fn out_of_range_values_name_the_field() {
        let bad = AugmentConfig { flip_prob: 1.5, ..Default::default() };
        assert!(bad.validate().unwrap_err().to_string().contains("augment.flip_prob"));
    }
}
