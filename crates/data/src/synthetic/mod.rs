//! Synthetic tabletop scenes with transparent and specular objects and a simulated depth
//! sensor (docs/datasets.md, "Synthetic scenes"): for trying the project without a dataset, for tests, and for the
//! quickstart. Deterministic from a seed at any resolution; streamed in memory
//! ([`SyntheticScenes`]) or written in the TransCG layout ([`write_transcg`]).

mod render;
mod scene;
mod writer;

pub use render::{Pinhole, SensorFailure};
pub use scene::{LayoutConfig, Material, Scene, SceneStyle, Shape, ShapeKind};
pub use writer::{PARTIAL_MARKER, WriteOptions, write_transcg, write_transcg_reporting};

use std::sync::{Arc, OnceLock};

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
    /// The generator: `"v1"` (the default, which the first reports used) or `"v2"`, scenes a
    /// depth camera would give ([`SceneStyle`]; docs/datasets.md, "Synthetic scenes").
    pub style: SceneStyle,
    /// The shapes drawn (all four by default); a split with shapes the training split lacks is
    /// a held-out-shape test.
    pub shapes: Vec<ShapeKind>,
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
            style: SceneStyle::V1,
            shapes: ShapeKind::ALL.to_vec(),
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
        if self.shapes.is_empty() {
            return Err(DataError::config(
                "synthetic.shapes",
                "needs at least one of \"sphere\", \"box\", \"cylinder\", \"capsule\"",
            ));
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
    let (_, frame, k) = render_scene(cfg, seed, index);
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

/// The scene, its rendered frame and the camera of [`generate`].
fn render_scene(cfg: &SceneConfig, seed: u64, index: usize) -> (Scene, render::Frame, Intrinsics) {
    let scene_seed = mix(&[seed, index as u64, 0x5CE7E]);
    let mut rng = StdRng::seed_from_u64(scene_seed);
    let layout = LayoutConfig {
        min_objects: cfg.min_objects,
        max_objects: cfg.max_objects,
        transparent_prob: cfg.transparent_prob,
        specular_prob: cfg.specular_prob,
        style: cfg.style,
        shapes: cfg.shapes.clone(),
    };
    let scene = Scene::random(&mut rng, &layout);
    let v2 = cfg.style == SceneStyle::V2;
    let failures: Vec<SensorFailure> = scene
        .objects
        .iter()
        .map(|o| match (o.material, v2) {
            (Material::Transparent { .. }, false) => {
                SensorFailure { hole: rng.random_range(0.25..0.6), wrong: rng.random_range(0.2..0.4), bias: 0.0 }
            }
            (_, false) => SensorFailure {
                hole: rng.random_range(0.3..0.6),
                wrong: rng.random_range(0.15..0.35),
                bias: rng.random_range(0.02..0.08),
            },
            // v2: see-through depth is the common failure of glass; metal's depth is pushed
            // farther along the ray, often beyond the table.
            (Material::Transparent { .. }, true) => {
                SensorFailure { hole: rng.random_range(0.2..0.45), wrong: rng.random_range(0.3..0.5), bias: 0.0 }
            }
            (_, true) => SensorFailure {
                hole: rng.random_range(0.2..0.45),
                wrong: rng.random_range(0.2..0.4),
                bias: rng.random_range(0.03..0.15),
            },
        })
        .collect();
    let k = cfg.intrinsics();
    let cam = Pinhole { width: cfg.width, height: cfg.height, fx: k.fx, fy: k.fy, cx: k.cx, cy: k.cy };
    let frame = scene.render(&cam, &failures, scene_seed);
    (scene, frame, k)
}

/// The most scenes one synthetic dataset (a config's `scenes`, `gaa-synth --scenes`) may hold:
/// scene ids are 32-bit in the TransCG layout, and a million scenes is already ~1 TB of files
/// at 640×480.
pub const MAX_SCENES: usize = 1_000_000;

/// Refuses a scene count of 0 or above [`MAX_SCENES`], naming `field`.
pub fn check_scene_count(field: &str, scenes: usize) -> Result<(), DataError> {
    if scenes == 0 || scenes > MAX_SCENES {
        return Err(DataError::config(field, format!("must be in 1..={MAX_SCENES}, not {scenes}")));
    }
    Ok(())
}

/// A synthetic set whose scenes take at most this many bytes in all keeps each scene after its
/// first rendering (the 40 scenes of 96×64 of `configs/ablation_*.toml` take 5 MiB); a larger
/// one renders every scene each time it is read.
pub const KEPT_SCENE_BYTES: usize = 256 << 20;

/// `scenes` synthetic samples streamed from memory (nothing touches the disk). A scene is the
/// same function of `(config, seed, index)` every time, so a set within [`KEPT_SCENE_BYTES`]
/// renders each scene once and hands out copies after (an epoch of the ablation's 40 scenes
/// rendered again took 3.6% of the Baseline's training samples on the loader's threads).
#[derive(Clone, Debug)]
pub struct SyntheticScenes {
    cfg: SceneConfig,
    scenes: usize,
    seed: u64,
    /// One slot per scene where the set is kept, else empty.
    rendered: Arc<[OnceLock<Sample>]>,
}

impl SyntheticScenes {
    pub fn new(cfg: SceneConfig, scenes: usize, seed: u64) -> Self {
        // RGB, raw and true depth as f32, the mask as one byte.
        let bytes = cfg.width.saturating_mul(cfg.height).saturating_mul(21).saturating_mul(scenes);
        let rendered =
            if bytes <= KEPT_SCENE_BYTES { (0..scenes).map(|_| OnceLock::new()).collect() } else { Arc::from([]) };
        Self { cfg, scenes, seed, rendered }
    }

    /// Whether the set keeps its scenes after rendering them ([`KEPT_SCENE_BYTES`]).
    pub fn keeps_scenes(&self) -> bool {
        !self.rendered.is_empty()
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
        let slot = self.rendered.get(index);
        if let Some(kept) = slot.and_then(OnceLock::get) {
            return Ok(kept.clone());
        }
        self.cfg.validate()?;
        let sample = generate(&self.cfg, self.seed, index).validated()?;
        if let Some(slot) = slot {
            let _ = slot.set(sample.clone()); // another thread may have set the same scene first
        }
        Ok(sample)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small() -> SceneConfig {
        SceneConfig { width: 96, height: 72, min_objects: 3, max_objects: 5, ..Default::default() }
    }

    /// A kept scene is handed out as rendered, the second read as the first; a set over the
    /// bound keeps nothing and renders the same scenes.
    #[test]
    fn kept_scenes_equal_fresh_renderings() {
        let set = SyntheticScenes::new(small(), 3, 9);
        assert!(set.keeps_scenes());
        for i in [1, 1, 0] {
            assert_eq!(set.load(i).unwrap(), generate(&small(), 9, i).validated().unwrap());
        }
        let big = SyntheticScenes::new(small(), KEPT_SCENE_BYTES / (96 * 72 * 21) + 1, 9);
        assert!(!big.keeps_scenes());
        assert_eq!(big.load(1).unwrap(), set.load(1).unwrap());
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

    /// Per scene of `cfg`: each object's width in pixels (objects wholly inside the frame) and
    /// its pixels' counts: all, with valid raw depth (within the sensor noise of the GT).
    fn object_stats(cfg: &SceneConfig, scenes: usize) -> (Vec<usize>, Vec<(usize, usize)>) {
        let (mut widths, mut valid) = (Vec::new(), Vec::new());
        for i in 0..scenes {
            let (scene, f, _) = render_scene(cfg, 21, i);
            for (o, obj) in scene.objects.iter().enumerate() {
                let px: Vec<usize> = (0..f.object.len()).filter(|&p| f.object[p] == o as i32).collect();
                if px.is_empty() {
                    continue;
                }
                let (us, vs): (Vec<usize>, Vec<usize>) = px.iter().map(|&p| (p % cfg.width, p / cfg.width)).unzip();
                let inside =
                    us.iter().all(|&u| u > 0 && u + 1 < cfg.width) && vs.iter().all(|&v| v > 0 && v + 1 < cfg.height);
                if inside {
                    widths.push(us.iter().max().unwrap() - us.iter().min().unwrap() + 1);
                }
                if obj.material.is_difficult() {
                    let ok = |p: usize| {
                        let (raw, gt) = (f.raw[p], f.gt[p]);
                        raw > 0.0 && (raw - gt).abs() <= 6.0 * (0.0005 + 0.0015 * gt * gt) + 0.001
                    };
                    valid.push((px.len(), px.iter().filter(|&&p| ok(p)).count()));
                }
            }
        }
        (widths, valid)
    }

    fn v2(width: usize, height: usize) -> SceneConfig {
        SceneConfig { width, height, style: SceneStyle::V2, ..Default::default() }
    }

    fn median(mut v: Vec<usize>) -> usize {
        v.sort();
        v[v.len() / 2]
    }

    /// docs/datasets.md's claims about v2 at 96×64: objects 15–30 px across (v1: under 12), and
    /// transparent and specular objects keep some valid depth (rims, labels, caps, the parts the
    /// sensor sees) without being all valid: a quarter-object hole cell seldom covers a whole one.
    #[test]
    fn v2_objects_are_larger_and_partly_seen() {
        let (w2, valid2) = object_stats(&v2(96, 64), 40);
        let (w1, valid1) = object_stats(&SceneConfig { width: 96, height: 64, ..Default::default() }, 40);
        let m2 = median(w2.clone());
        assert!((15..=30).contains(&m2), "v2 median object width {m2} px ({} objects)", w2.len());
        let in_range = w2.iter().filter(|&&x| (12..=36).contains(&x)).count() as f64 / w2.len() as f64;
        assert!(in_range > 0.6, "v2: {in_range:.2} of objects 12–36 px across");
        assert!(median(w1) < 12, "v1 objects are small");
        let share = |v: &[(usize, usize)]| {
            v.iter().map(|x| x.1).sum::<usize>() as f64 / v.iter().map(|x| x.0).sum::<usize>() as f64
        };
        let mixed = |v: &[(usize, usize)]| v.iter().filter(|x| x.1 > 0 && x.1 < x.0).count() as f64 / v.len() as f64;
        let (s2, m2) = (share(&valid2), mixed(&valid2));
        assert!((0.15..0.6).contains(&s2), "v2: {s2:.2} of object pixels have valid depth");
        assert!(m2 > 0.8, "v2: {m2:.2} of objects are partly valid");
        assert!(m2 > mixed(&valid1), "v1 objects are more often all hole or all valid");
    }

    /// v2's sensor: flying pixels at silhouettes (a depth between the two sides, away from
    /// both), specular depth pushed well behind the surface, and see-through depth off the
    /// surface behind.
    #[test]
    fn v2_has_flying_pixels_and_off_surface_returns() {
        let cfg = v2(96, 64);
        let (mut flying, mut pushed, mut through) = (0, 0, 0);
        for i in 0..12 {
            let (scene, f, _) = render_scene(&cfg, 5, i);
            let (w, h) = (cfg.width, cfg.height);
            for v in 1..h - 1 {
                for u in 1..w - 1 {
                    let p = v * w + u;
                    let (raw, gt) = (f.raw[p], f.gt[p]);
                    if raw <= 0.0 {
                        continue;
                    }
                    flying += [p - 1, p + 1, p - w, p + w].iter().any(|&q| {
                        let (lo, hi) = (gt.min(f.gt[q]), gt.max(f.gt[q]));
                        hi - lo > 0.06 && raw > lo + 0.02 && raw < hi - 0.02
                    }) as usize;
                    if f.object[p] >= 0 {
                        match scene.objects[f.object[p] as usize].material {
                            Material::Specular { .. } => pushed += (raw - gt > 0.05) as usize,
                            Material::Transparent { .. } => through += (raw - gt > 0.02) as usize,
                            Material::Diffuse(_) => {}
                        }
                    }
                }
            }
        }
        assert!(flying > 20, "{flying} flying pixels");
        assert!(pushed > 20 && through > 20, "pushed {pushed}, through {through}");
    }

    /// A held-out-shape split draws only the shapes it names; an empty list is refused.
    #[test]
    fn a_shape_list_restricts_the_shapes() {
        let cfg = SceneConfig { shapes: vec![ShapeKind::Capsule], ..v2(48, 32) };
        for i in 0..8 {
            let (scene, _, _) = render_scene(&cfg, 3, i);
            assert!(scene.objects.iter().all(|o| matches!(o.shape, Shape::Capsule { .. })));
        }
        let e = SceneConfig { shapes: vec![], ..Default::default() }.validate().unwrap_err().to_string();
        assert!(e.contains("synthetic.shapes"), "{e}");
    }

    #[test]
    fn config_errors_name_the_field() {
        let bad = SceneConfig { fov_x_deg: 200.0, ..Default::default() };
        assert!(bad.validate().unwrap_err().to_string().contains("fov_x_deg"));
        let bad = SceneConfig { transparent_prob: 0.8, specular_prob: 0.5, ..Default::default() };
        assert!(bad.validate().unwrap_err().to_string().contains("transparent_prob"));
    }
}
