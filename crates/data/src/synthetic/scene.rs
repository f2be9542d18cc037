//! Procedural tabletop scenes and exact ray casting against them.
//!
//! Geometry lives in the *table frame*: the table top is the plane y = 0 with y up, objects
//! stand on it. The camera sits above the table looking down at `elevation` radians below the
//! horizon; camera rays are converted into the table frame once per pixel.

use nalgebra::{Matrix3, Vector3};
use rand::RngExt;
use rand::rngs::StdRng;

pub type V3 = Vector3<f32>;

/// How a surface interacts with light and with the depth sensor.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Material {
    /// Lambertian with an albedo; the sensor sees it.
    Diffuse(V3),
    /// Glass-like: the colour is the tinted background; the sensor sees through or not at all.
    Transparent { tint: V3 },
    /// Metal-like: reflects the environment; the sensor loses or misplaces it.
    Specular { albedo: V3 },
}

impl Material {
    /// Transparent and specular objects are the ones the mask marks.
    pub fn is_difficult(&self) -> bool {
        !matches!(self, Self::Diffuse(_))
    }
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Shape {
    Sphere {
        radius: f32,
    },
    /// Half extents along the object's own x, y (up), z; yawed about y.
    Box {
        half: V3,
        yaw: f32,
    },
    /// Upright cylinder from y = 0 to y = height.
    Cylinder {
        radius: f32,
        height: f32,
    },
    /// Upright capsule: a cylinder of length `length` with hemispherical ends of `radius`.
    Capsule {
        radius: f32,
        length: f32,
    },
}

/// The kinds of [`Shape`], for choosing which a scene stream draws (a held-out-shape split).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ShapeKind {
    Sphere,
    Box,
    Cylinder,
    Capsule,
}

impl ShapeKind {
    /// Every kind, in the order the generator has always drawn them.
    pub const ALL: [ShapeKind; 4] = [Self::Sphere, Self::Box, Self::Cylinder, Self::Capsule];
}

/// Which generator a scene stream uses (docs/datasets.md, "Synthetic scenes").
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SceneStyle {
    /// The first generator: camera 0.55–0.8 m above the table, objects 4–12 px across at 96×64,
    /// sensor failures in object-sized patches, see-through depth exactly on the surface behind.
    #[default]
    V1,
    /// Scenes a depth camera would give: camera 0.24–0.34 m above the table, objects about 15–30
    /// px across at 96×64; valid depth on rims at grazing angles, on caps and on labels; holes in
    /// cells about a quarter of an object; flying pixels at silhouettes; specular depth pushed
    /// along the ray (some below the table); see-through depth offset as by refraction.
    V2,
}

/// One object standing on the table at `(x, z)`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Object {
    pub shape: Shape,
    /// Position of the object's base centre on the table (y = 0).
    pub base: V3,
    pub material: Material,
    /// v2 only: a height band `(y0, y1)` (table frame) of opaque label or cap, which shades
    /// as diffuse paper and which the sensor sees.
    pub opaque_band: Option<(f32, f32)>,
}

impl Object {
    /// Whether a table-frame `point` on this object lies on its opaque band.
    pub fn on_opaque_band(&self, point: &V3) -> bool {
        self.opaque_band.is_some_and(|(y0, y1)| point.y >= y0 && point.y <= y1)
    }

    /// The object's largest horizontal extent (metres): what its size in pixels scales with.
    pub fn width(&self) -> f32 {
        2.0 * footprint(&self.shape)
    }

    /// The height of its top above the table.
    pub fn top(&self) -> f32 {
        match self.shape {
            Shape::Sphere { radius } => 2.0 * radius,
            Shape::Box { half, .. } => 2.0 * half.y,
            Shape::Cylinder { height, .. } => height,
            Shape::Capsule { radius, length } => 2.0 * radius + length,
        }
    }
}

/// A surface hit: ray parameter (= camera z-depth, rays have unit z), normal in the table
/// frame, and what was hit (`None` = table or floor).
#[derive(Clone, Copy, Debug)]
pub struct Hit {
    pub t: f32,
    pub normal: V3,
    pub object: Option<usize>,
    /// Table-frame position of the hit (for textures).
    pub point: V3,
}

/// A random tabletop scene and its camera placement.
#[derive(Clone, Debug)]
pub struct Scene {
    /// Camera-to-table rotation (columns: table x, y, z axes expressed in camera coordinates, transposed).
    pub cam_to_table: Matrix3<f32>,
    /// Camera centre in the table frame.
    pub eye: V3,
    /// Half size of the square table top (metres); beyond it lies the floor.
    pub table_half: f32,
    /// Floor height below the table top (metres, positive).
    pub floor_drop: f32,
    pub objects: Vec<Object>,
    /// Direction towards the light, table frame, unit.
    pub light: V3,
    /// Table texture: two colours and a checker period (metres).
    pub table_colours: (V3, V3),
    pub checker: f32,
    pub style: SceneStyle,
}

/// Parameters of the random layout.
#[derive(Clone, Debug, PartialEq)]
pub struct LayoutConfig {
    pub min_objects: usize,
    pub max_objects: usize,
    /// Probability that an object is transparent; `specular_prob` likewise; the rest are diffuse.
    pub transparent_prob: f32,
    pub specular_prob: f32,
    pub style: SceneStyle,
    /// The kinds drawn (non-empty; all four by default).
    pub shapes: Vec<ShapeKind>,
}

fn colour(rng: &mut StdRng, lo: f32, hi: f32) -> V3 {
    V3::new(rng.random_range(lo..hi), rng.random_range(lo..hi), rng.random_range(lo..hi))
}

impl Scene {
    pub fn random(rng: &mut StdRng, layout: &LayoutConfig) -> Self {
        let v2 = layout.style == SceneStyle::V2;
        // v2: a closer camera and larger objects in a smaller region, so objects are 15–30 px
        // across at 96×64 (v1's draws are unchanged: the same calls with factors of 1).
        let (size, region) = if v2 { (1.3, 0.42) } else { (1.0, 1.0) };
        let elevation: f32 = rng.random_range(45f32..75.0).to_radians();
        let height: f32 = if v2 { rng.random_range(0.24..0.34) } else { rng.random_range(0.55..0.8) };
        // Table frame axes in camera coordinates: up points towards the camera and image-up.
        let up = V3::new(0.0, -elevation.cos(), -elevation.sin());
        let ex = V3::new(1.0, 0.0, 0.0);
        let ez = ex.cross(&up);
        let table_to_cam = Matrix3::from_columns(&[ex, up, ez]);
        let cam_to_table = table_to_cam.transpose();
        // The optical axis meets the table at z = height / sin(elevation); that point is the
        // table-frame origin, so the camera centre is at -(that vector) in table coordinates.
        let centre_cam = V3::new(0.0, 0.0, height / elevation.sin());
        let eye = cam_to_table * (-centre_cam);
        let n = rng.random_range(layout.min_objects..=layout.max_objects.max(layout.min_objects));
        let mut objects: Vec<Object> = Vec::with_capacity(n);
        let mut attempts = 0;
        while objects.len() < n && attempts < 200 {
            attempts += 1;
            // An i32 range, as v1 always drew it (the same stream of numbers).
            let kind = layout.shapes[rng.random_range(0..layout.shapes.len() as i32) as usize];
            let range = |rng: &mut StdRng, lo: f32, hi: f32| rng.random_range(lo * size..hi * size);
            let shape = match kind {
                ShapeKind::Sphere => Shape::Sphere { radius: range(rng, 0.03, 0.06) },
                ShapeKind::Box => Shape::Box {
                    half: V3::new(range(rng, 0.02, 0.05), range(rng, 0.02, 0.06), range(rng, 0.02, 0.05)),
                    yaw: rng.random_range(0.0..std::f32::consts::PI),
                },
                ShapeKind::Cylinder => {
                    Shape::Cylinder { radius: range(rng, 0.025, 0.045), height: range(rng, 0.06, 0.18) }
                }
                ShapeKind::Capsule => Shape::Capsule { radius: range(rng, 0.02, 0.04), length: range(rng, 0.03, 0.1) },
            };
            let base = V3::new(
                rng.random_range(-0.22 * region..0.22 * region),
                0.0,
                rng.random_range(-0.18 * region..0.18 * region),
            );
            let r = footprint(&shape);
            if objects.iter().any(|o| (o.base - base).norm() < r + footprint(&o.shape) + 0.01) {
                continue;
            }
            let p: f32 = rng.random();
            let material = if p < layout.transparent_prob {
                Material::Transparent { tint: colour(rng, 0.8, 0.98) }
            } else if p < layout.transparent_prob + layout.specular_prob {
                Material::Specular { albedo: colour(rng, 0.55, 0.95) }
            } else {
                Material::Diffuse(colour(rng, 0.1, 0.9))
            };
            let mut object = Object { shape, base, material, opaque_band: None };
            // v2: half the cylinders and capsules carry a paper label around their middle, and
            // half the cylinders a cap on top (bottles).
            if v2 && material.is_difficult() && matches!(kind, ShapeKind::Cylinder | ShapeKind::Capsule) {
                let top = object.top();
                let r: f32 = rng.random();
                object.opaque_band = if r < 0.3 {
                    Some((0.35 * top, 0.6 * top))
                } else if r < 0.55 && kind == ShapeKind::Cylinder {
                    Some((0.88 * top, top + 1e-4))
                } else {
                    None
                };
            }
            objects.push(object);
        }
        let light = V3::new(rng.random_range(-0.5..0.5), 1.0, rng.random_range(-0.5..0.5)).normalize();
        let wood = colour(rng, 0.35, 0.75);
        Self {
            cam_to_table,
            eye,
            table_half: rng.random_range(0.35..0.6),
            floor_drop: 0.75,
            objects,
            light,
            table_colours: (wood, wood * rng.random_range(0.6..0.85)),
            checker: rng.random_range(0.03..0.08),
            style: layout.style,
        }
    }

    /// The camera-frame z of a table-frame point.
    pub fn depth_of(&self, p: &V3) -> f32 {
        (self.cam_to_table.transpose() * (p - self.eye)).z
    }

    /// The table-frame direction of the camera ray with camera direction `(x, y, 1)`.
    pub fn ray(&self, x: f32, y: f32) -> V3 {
        self.cam_to_table * V3::new(x, y, 1.0)
    }

    /// The nearest hit along `eye + t·dir` with `t > t_min`, skipping object `skip` (used to
    /// look through a transparent object). Rays have unit camera-z, so `t` is the z-depth.
    pub fn cast(&self, dir: &V3, t_min: f32, skip: Option<usize>) -> Option<Hit> {
        self.cast_from(&self.eye, dir, t_min, skip)
    }

    /// As [`Scene::cast`] from another origin (reflection rays).
    pub fn cast_from(&self, o: &V3, dir: &V3, t_min: f32, skip: Option<usize>) -> Option<Hit> {
        let o = *o;
        let mut best: Option<Hit> = None;
        let mut consider = |t: f32, normal: V3, object: Option<usize>| {
            if t > t_min && best.is_none_or(|b| t < b.t) {
                best = Some(Hit { t, normal, object, point: o + dir * t });
            }
        };
        // Table top (bounded) and floor (unbounded), both horizontal.
        if dir.y < 0.0 {
            let t = -o.y / dir.y;
            let p = o + dir * t;
            if p.x.abs() <= self.table_half && p.z.abs() <= self.table_half {
                consider(t, V3::y(), None);
            } else {
                consider((-self.floor_drop - o.y) / dir.y, V3::y(), None);
            }
        }
        for (i, obj) in self.objects.iter().enumerate() {
            if Some(i) == skip {
                continue;
            }
            if let Some((t, n)) = intersect(obj, &o, dir, t_min) {
                consider(t, n, Some(i));
            }
        }
        best
    }
}

impl Scene {
    /// Light reaching `from` (towards [`Scene::light`]): 1 when nothing is in the way, less
    /// behind each occluding object (transparent ones dim less).
    pub fn light_through(&self, from: &V3, skip: Option<usize>) -> f32 {
        let mut shade = 1.0;
        for (i, obj) in self.objects.iter().enumerate() {
            if Some(i) != skip && intersect(obj, from, &self.light, 1e-4).is_some() {
                shade *= if matches!(obj.material, Material::Transparent { .. }) { 0.85 } else { 0.45 };
            }
        }
        shade
    }
}

/// Radius of the object's footprint on the table.
fn footprint(shape: &Shape) -> f32 {
    match *shape {
        Shape::Sphere { radius } | Shape::Cylinder { radius, .. } | Shape::Capsule { radius, .. } => radius,
        Shape::Box { half, .. } => (half.x * half.x + half.z * half.z).sqrt(),
    }
}

/// The nearest root `t > t_min` of `a t² + b t + c = 0`.
fn nearest_root(a: f32, b: f32, c: f32, t_min: f32) -> Option<f32> {
    let disc = b * b - 4.0 * a * c;
    if disc < 0.0 || a == 0.0 {
        return None;
    }
    let s = disc.sqrt();
    [(-b - s) / (2.0 * a), (-b + s) / (2.0 * a)].into_iter().find(|&t| t > t_min)
}

fn sphere(centre: V3, radius: f32, o: &V3, d: &V3, t_min: f32) -> Option<(f32, V3)> {
    let oc = o - centre;
    let t = nearest_root(d.dot(d), 2.0 * d.dot(&oc), oc.dot(&oc) - radius * radius, t_min)?;
    Some((t, (o + d * t - centre) / radius))
}

/// An upright cylinder (axis y) from `y0` to `y1`, with caps when `caps`.
fn cylinder(c: V3, radius: f32, (y0, y1): (f32, f32), caps: bool, o: &V3, d: &V3, t_min: f32) -> Option<(f32, V3)> {
    let (ox, oz) = (o.x - c.x, o.z - c.z);
    let mut best: Option<(f32, V3)> = None;
    let mut keep = |t: f32, n: V3| {
        if t > t_min && best.is_none_or(|b| t < b.0) {
            best = Some((t, n));
        }
    };
    let a = d.x * d.x + d.z * d.z;
    let disc_b = 2.0 * (ox * d.x + oz * d.z);
    let disc_c = ox * ox + oz * oz - radius * radius;
    let disc = disc_b * disc_b - 4.0 * a * disc_c;
    if a > 0.0 && disc >= 0.0 {
        for t in [(-disc_b - disc.sqrt()) / (2.0 * a), (-disc_b + disc.sqrt()) / (2.0 * a)] {
            let y = o.y + d.y * t;
            if y >= y0 && y <= y1 {
                keep(t, V3::new(ox + d.x * t, 0.0, oz + d.z * t) / radius);
            }
        }
    }
    if caps && d.y != 0.0 {
        for (y, n) in [(y1, V3::y()), (y0, -V3::y())] {
            let t = (y - o.y) / d.y;
            let (px, pz) = (ox + d.x * t, oz + d.z * t);
            if px * px + pz * pz <= radius * radius {
                keep(t, n);
            }
        }
    }
    best
}

fn intersect(obj: &Object, o: &V3, d: &V3, t_min: f32) -> Option<(f32, V3)> {
    let b = obj.base;
    match obj.shape {
        Shape::Sphere { radius } => sphere(b + V3::y() * radius, radius, o, d, t_min),
        Shape::Cylinder { radius, height } => cylinder(b, radius, (0.0, height), true, o, d, t_min),
        Shape::Capsule { radius, length } => {
            let (lo, hi) = (radius, radius + length);
            [
                cylinder(b, radius, (lo, hi), false, o, d, t_min),
                sphere(b + V3::y() * lo, radius, o, d, t_min),
                sphere(b + V3::y() * hi, radius, o, d, t_min),
            ]
            .into_iter()
            .flatten()
            .min_by(|x, y| x.0.total_cmp(&y.0))
        }
        Shape::Box { half, yaw } => {
            // Into the box frame: centred, un-yawed.
            let (s, c) = yaw.sin_cos();
            let rot = |v: V3| V3::new(c * v.x + s * v.z, v.y, -s * v.x + c * v.z);
            let unrot = |v: V3| V3::new(c * v.x - s * v.z, v.y, s * v.x + c * v.z);
            let lo = rot(o - (b + V3::y() * half.y));
            let ld = rot(*d);
            let (mut t0, mut t1) = (f32::NEG_INFINITY, f32::INFINITY);
            let mut axis_in = 0;
            for k in 0..3 {
                if ld[k].abs() < 1e-12 {
                    if lo[k].abs() > half[k] {
                        return None;
                    }
                    continue;
                }
                let (mut a, mut z) = ((-half[k] - lo[k]) / ld[k], (half[k] - lo[k]) / ld[k]);
                if a > z {
                    std::mem::swap(&mut a, &mut z);
                }
                if a > t0 {
                    t0 = a;
                    axis_in = k;
                }
                t1 = t1.min(z);
            }
            if t0 > t1 || t1 <= t_min {
                return None;
            }
            if t0 <= t_min {
                return None; // ray starts inside: never for camera rays, nor see-through rays (they skip the object)
            }
            let mut n = V3::zeros();
            n[axis_in] = -ld[axis_in].signum();
            Some((t0, unrot(n)))
        }
    }
}

#[cfg(test)]
mod tests {
    use rand::SeedableRng;

    use super::*;

    fn straight_down() -> Scene {
        let mut rng = StdRng::seed_from_u64(0);
        let layout = LayoutConfig {
            min_objects: 0,
            max_objects: 0,
            transparent_prob: 0.0,
            specular_prob: 0.0,
            style: SceneStyle::V1,
            shapes: ShapeKind::ALL.to_vec(),
        };
        let mut s = Scene::random(&mut rng, &layout);
        // Camera 1 m above the table looking straight down: camera x = table x, camera y
        // (image down) = table z, camera z (forward) = table −y.
        s.cam_to_table = Matrix3::from_columns(&[V3::x(), V3::z(), -V3::y()]);
        s.eye = V3::new(0.0, 1.0, 0.0);
        s
    }

    #[test]
    fn primitives_are_hit_at_their_analytic_depth() {
        let mut s = straight_down();
        let d = s.ray(0.0, 0.0);
        assert!((d - V3::new(0.0, -1.0, 0.0)).norm() < 1e-6, "{d}");
        assert!((s.cast(&d, 0.0, None).unwrap().t - 1.0).abs() < 1e-6, "table at 1 m");
        let white = Material::Diffuse(V3::new(1.0, 1.0, 1.0));
        for (shape, top) in [
            (Shape::Sphere { radius: 0.05 }, 0.1),
            (Shape::Cylinder { radius: 0.03, height: 0.12 }, 0.12),
            (Shape::Capsule { radius: 0.02, length: 0.05 }, 0.09),
            (Shape::Box { half: V3::new(0.03, 0.04, 0.02), yaw: 0.7 }, 0.08),
        ] {
            s.objects = vec![Object { shape, base: V3::zeros(), material: white, opaque_band: None }];
            let hit = s.cast(&d, 0.0, None).unwrap();
            assert_eq!(hit.object, Some(0), "{shape:?}");
            assert!((hit.t - (1.0 - top)).abs() < 1e-5, "{shape:?}: {}", hit.t);
            assert!((hit.normal - V3::y()).norm() < 1e-4, "{shape:?}: {}", hit.normal);
            let behind = s.cast(&d, 0.0, Some(0)).unwrap();
            assert!(behind.object.is_none() && (behind.t - 1.0).abs() < 1e-6);
        }
    }
}
