//! Synthetic tabletop scenes with transparent and specular objects and a simulated depth
//! sensor (docs/datasets.md, "Synthetic scenes"): for trying the project without a dataset, for tests, and for the
//! quickstart. Deterministic from a seed at any resolution; streamed in memory
//! ([`SyntheticScenes`]) or written in the TransCG layout ([`write_transcg`]).

mod render;
mod scene;
mod writer;

pub use render::{Pinhole, SensorFailure};
pub use scene::{LayoutConfig, Material, Scene, Shape};
pub use writer::{WriteOptions, write_transcg, write_transcg_reporting};

use geom::{Intrinsics, Pose};
use rand::rngs::StdRng;
use rand::{RngExt, SeedableRng};
use serde::{Deserialize, Serialize};

use crate::error::DataError;
use crate::sample::Sample;
use crate::seed::mix;
use crate::source::SampleSource;

/// `[data.synthetic]`: image size, camera and scene content.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SceneConfig {
    pub width: usize,
    pub height: usize,
    /// Horizontal field of view in degrees (square pixels; the D435 colour camera is ≈ 69°).
    pub fov_x_deg: f32,
    pub min_objects: usize,
    pub max_objects: usize,
    pub transparent_prob: f32,
    pub specular_prob: f32,
}

impl Default for SceneConfig {
    fn default() -> Self {
        Self {
            width: 320,
            height: 240,
            fov_x_deg: 69.0,
            min_objects: 2,
            max_objects: 5,
            transparent_prob: 0.45,
            specular_prob: 0.25,
        }
    }
}

impl SceneConfig {
    pub fn validate(&self) -> Result<(), DataError> {
        if self.width == 0 || self.height == 0 || self.width > 8192 || self.height > 8192 {
            return Err(DataError::config("synthetic.width/height", "each must be in 1..=8192"));
        }
        if !(10.0..=150.0).contains(&self.fov_x_deg) {
            return Err(DataError::config("synthetic.fov_x_deg", "must be in 10..=150 degrees"));
        }
        if self.min_objects > self.max_objects || self.max_objects > 12 {
            return Err(DataError::config("synthetic.max_objects", "need min_objects ≤ max_objects ≤ 12"));
        }
        let (t, s) = (self.transparent_prob, self.specular_prob);
        if !(0.0..=1.0).contains(&t) || !(0.0..=1.0).contains(&s) || t + s > 1.0 {
            return Err(DataError::config("synthetic.transparent_prob", "probabilities in 0..=1 summing to ≤ 1"));
        }
        Ok(())
    }

    pub fn intrinsics(&self) -> Intrinsics {
        let f = self.width as f32 / 2.0 / (self.fov_x_deg.to_radians() / 2.0).tan();
        Intrinsics { fx: f, fy: f, cx: (self.width as f32 - 1.0) / 2.0, cy: (self.height as f32 - 1.0) / 2.0 }
    }
}

/// Renders scene `index` of the stream `seed`.
pub fn generate(cfg: &SceneConfig, seed: u64, index: usize) -> Sample {
    let scene_seed = mix(&[seed, index as u64, 0x5CE7E]);
    let mut rng = StdRng::seed_from_u64(scene_seed);
    let layout = LayoutConfig {
        min_objects: cfg.min_objects,
        max_objects: cfg.max_objects,
        transparent_prob: cfg.transparent_prob,
        specular_prob: cfg.specular_prob,
    };
    let scene = Scene::random(&mut rng, &layout);
    let failures: Vec<SensorFailure> = scene
        .objects
        .iter()
        .map(|o| match o.material {
            Material::Transparent { .. } => {
                SensorFailure { hole: rng.random_range(0.25..0.6), wrong: rng.random_range(0.2..0.4), bias: 0.0 }
            }
            _ => SensorFailure {
                hole: rng.random_range(0.3..0.6),
                wrong: rng.random_range(0.15..0.35),
                bias: rng.random_range(0.02..0.08),
            },
        })
        .collect();
    let k = cfg.intrinsics();
    let cam = Pinhole { width: cfg.width, height: cfg.height, fx: k.fx, fy: k.fy, cx: k.cx, cy: k.cy };
    let frame = scene.render(&cam, &failures, scene_seed);
    Sample {
        id: format!("synthetic/s{seed}/{index:06}"),
        width: cfg.width,
        height: cfg.height,
        rgb: frame.rgb,
        raw_depth: frame.raw,
        gt_depth: frame.gt,
        mask: frame.mask,
        intrinsics: k,
        pose: Pose::identity(),
    }
}

/// `scenes` synthetic samples streamed from memory (nothing touches the disk).
#[derive(Clone, Debug)]
pub struct SyntheticScenes {
    cfg: SceneConfig,
    scenes: usize,
    seed: u64,
}

impl SyntheticScenes {
    pub fn new(cfg: SceneConfig, scenes: usize, seed: u64) -> Self {
        Self { cfg, scenes, seed }
    }

    pub fn config(&self) -> &SceneConfig {
        &self.cfg
    }
}

impl SampleSource for SyntheticScenes {
    fn name(&self) -> String {
        format!("synthetic/s{}", self.seed)
    }

    fn len(&self) -> usize {
        self.scenes
    }

    fn id(&self, index: usize) -> String {
        format!("synthetic/s{}/{index:06}", self.seed)
    }

    fn load(&self, index: usize) -> Result<Sample, DataError> {
        self.cfg.validate()?;
        generate(&self.cfg, self.seed, index).validated()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small() -> SceneConfig {
        SceneConfig { width: 96, height: 72, min_objects: 3, max_objects: 5, ..Default::default() }
    }

    #[test]
    fn same_seed_same_scene_other_seed_other_scene() {
        let a = generate(&small(), 4, 2);
        let b = generate(&small(), 4, 2);
        assert_eq!(a, b);
        assert_ne!(a.gt_depth, generate(&small(), 5, 2).gt_depth);
        assert_ne!(a.gt_depth, generate(&small(), 4, 3).gt_depth);
    }

    #[test]
    fn masks_mark_where_the_sensor_fails() {
        let mut in_mask = 0;
        let mut wrong_in_mask = 0;
        let mut wrong_outside = 0;
        for i in 0..6 {
            let s = generate(&small(), 11, i).validated().unwrap();
            assert!(s.valid_gt_pixels() == s.width * s.height, "the table or floor is everywhere");
            for p in 0..s.width * s.height {
                let (raw, gt) = (s.raw_depth[p], s.gt_depth[p]);
                // Beyond noise: 6σ of the sensor model plus the 1 mm quantisation.
                let wrong = raw > 0.0 && (raw - gt).abs() > 6.0 * (0.0005 + 0.0015 * gt * gt) + 0.001;
                if s.mask[p] {
                    in_mask += 1;
                    wrong_in_mask += (raw == 0.0 || wrong) as usize;
                } else {
                    wrong_outside += wrong as usize;
                }
            }
        }
        assert!(in_mask > 0, "the scenes contain transparent or specular objects");
        assert_eq!(wrong_outside, 0, "outside the mask the raw depth is GT plus noise (or a hole)");
        let share = wrong_in_mask as f64 / in_mask as f64;
        assert!(share > 0.4, "most mask pixels are holes or wrong depth ({share:.2})");
    }

    #[test]
    fn config_errors_name_the_field() {
        let bad = SceneConfig { fov_x_deg: 200.0, ..Default::default() };
        assert!(bad.validate().unwrap_err().to_string().contains("fov_x_deg"));
        let bad = SceneConfig { transparent_prob: 0.8, specular_prob: 0.5, ..Default::default() };
        assert!(bad.validate().unwrap_err().to_string().contains("transparent_prob"));
    }
}
