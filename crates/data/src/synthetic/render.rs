//! Per-pixel rendering of a [`Scene`]: exact GT depth, a shaded RGB image, the object mask, and
//! the simulated sensor depth of docs/datasets.md, "Synthetic scenes" (holes and see-through depth on transparent and
//! specular objects, depth-dependent noise and edge dropout elsewhere).
//!
//! Every random choice per pixel is a hash of (scene seed, pixel, purpose), so rows render in
//! parallel and the result is the same on any number of threads.

use rayon::prelude::*;

use super::scene::{Hit, Material, Scene, SceneStyle, V3};
use crate::seed::mix;

/// A uniform number in [0, 1) from a hash of `words`.
fn unit(words: &[u64]) -> f32 {
    (mix(words) >> 40) as f32 / (1u64 << 24) as f32
}

/// A standard normal number from two hashed uniforms (Box–Muller).
fn normal(words: &[u64], salt: u64) -> f32 {
    let a = unit(&[words[0], words[1], salt]).max(1e-7);
    let b = unit(&[words[0], words[1], salt ^ 0x5555]);
    (-2.0 * a.ln()).sqrt() * (std::f32::consts::TAU * b).cos()
}

/// Smooth value noise in [0, 1] over the image, one independent field per `key`.
fn value_noise(key: u64, u: f32, v: f32, cell: f32) -> f32 {
    let (x, y) = (u / cell, v / cell);
    let (x0, y0) = (x.floor(), y.floor());
    let (fx, fy) = (x - x0, y - y0);
    let s = |t: f32| t * t * (3.0 - 2.0 * t);
    let g = |i: f32, j: f32| unit(&[key, (i as i64) as u64, (j as i64) as u64]);
    let (a, b) = (g(x0, y0), g(x0 + 1.0, y0));
    let (c, d) = (g(x0, y0 + 1.0), g(x0 + 1.0, y0 + 1.0));
    let top = a + (b - a) * s(fx);
    let bottom = c + (d - c) * s(fx);
    top + (bottom - top) * s(fy)
}

/// How the simulated sensor treats one difficult object: fractions of its pixels (by a smooth
/// random field, so the parts are contiguous patches) that are holes, see-through or biased.
#[derive(Clone, Copy, Debug)]
pub struct SensorFailure {
    pub hole: f32,
    /// Transparent: the depth behind the object; specular: a depth biased away from the camera.
    pub wrong: f32,
    /// Depth bias of the "wrong" part of a specular object (metres).
    pub bias: f32,
}

/// The four buffers of one rendered frame (or of one row while rendering).
pub struct Frame {
    pub rgb: Vec<f32>,
    pub gt: Vec<f32>,
    pub raw: Vec<f32>,
    pub mask: Vec<bool>,
    /// The object each pixel shows (−1: table, floor or nothing), for statistics.
    pub object: Vec<i32>,
}

/// Camera description for rendering: pixel `(u, v)` looks along `((u − cx)/fx, (v − cy)/fy, 1)`.
#[derive(Clone, Copy, Debug)]
pub struct Pinhole {
    pub width: usize,
    pub height: usize,
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
}

const SENSOR_MAX: f32 = 3.0;

/// The colour of v2's labels and caps.
const LABEL: V3 = V3::new(0.86, 0.84, 0.78);

/// v2: the index of refraction of the glass, and how far a ray through it is bent sideways.
const GLASS_INDEX: f32 = 1.5;
const GLASS_BEND: f32 = 0.2;

fn environment(dir: &V3) -> V3 {
    let t = 0.5 * (dir.normalize().y + 1.0);
    V3::new(0.35, 0.33, 0.3) * (1.0 - t) + V3::new(0.9, 0.92, 0.95) * t
}

impl Scene {
    fn lit(&self, hit: &Hit) -> f32 {
        let lambert = hit.normal.dot(&self.light).max(0.0);
        let shade = self.light_through(&(hit.point + hit.normal * 1e-4), hit.object);
        0.3 + 0.7 * lambert * shade
    }

    fn diffuse_colour(&self, hit: &Hit) -> V3 {
        match hit.object {
            None => {
                let on_table = hit.point.y > -1e-3;
                let base = if on_table {
                    let k = ((hit.point.x / self.checker).floor() + (hit.point.z / self.checker).floor()) as i64;
                    if k.rem_euclid(2) == 0 { self.table_colours.0 } else { self.table_colours.1 }
                } else {
                    V3::new(0.25, 0.25, 0.27)
                };
                base * self.lit(hit)
            }
            Some(i) => match self.objects[i].material {
                Material::Diffuse(albedo) => albedo * self.lit(hit),
                _ => V3::new(0.5, 0.5, 0.5) * self.lit(hit),
            },
        }
    }

    /// Colour seen along `dir` at `hit`; transparent objects recurse up to `bounces` times.
    fn shade(&self, dir: &V3, hit: &Hit, bounces: u32) -> V3 {
        let Some(i) = hit.object else { return self.diffuse_colour(hit) };
        if self.objects[i].on_opaque_band(&hit.point) {
            return LABEL * self.lit(hit); // paper: the camera sees it, as the sensor does
        }
        let view = -dir.normalize();
        let n = hit.normal;
        let reflect = (-view) - n * 2.0 * (-view).dot(&n);
        let highlight = reflect.dot(&self.light).max(0.0).powi(60);
        match self.objects[i].material {
            Material::Diffuse(_) => self.diffuse_colour(hit),
            Material::Specular { albedo } => {
                let mirrored = if bounces > 0 {
                    match self.cast_from(&(hit.point + n * 1e-4), &reflect, 1e-4, Some(i)) {
                        Some(h) => self.diffuse_colour(&h),
                        None => environment(&reflect),
                    }
                } else {
                    environment(&reflect)
                };
                albedo.component_mul(&(mirrored * 0.75 + environment(&reflect) * 0.25)) + V3::repeat(highlight)
            }
            Material::Transparent { tint } => {
                let behind = if bounces > 0 {
                    match self.cast(dir, hit.t, Some(i)) {
                        Some(h) => self.shade(dir, &h, bounces - 1),
                        None => environment(dir),
                    }
                } else {
                    V3::repeat(0.5)
                };
                let cos = view.dot(&n).abs();
                let fresnel = 0.04 + 0.96 * (1.0 - cos).powi(5);
                let body = behind.component_mul(&tint) * (0.75 + 0.25 * cos);
                body * (1.0 - fresnel) + environment(&reflect) * fresnel + V3::repeat(highlight)
            }
        }
    }

    /// Renders every buffer. `failures[i]` describes the sensor on object `i` (ignored for
    /// diffuse objects); `seed` drives every per-pixel random choice.
    pub fn render(&self, cam: &Pinhole, failures: &[SensorFailure], seed: u64) -> Frame {
        let (w, h) = (cam.width, cam.height);
        let v2 = self.style == SceneStyle::V2;
        let cell = (w.max(h) as f32 / 20.0).max(3.0);
        // v2: each object's failure patches are a quarter of its size in pixels.
        let cells: Vec<f32> = self
            .objects
            .iter()
            .map(|o| {
                let z = self.depth_of(&(o.base + V3::y() * (0.5 * o.top()))).max(0.05);
                if v2 { (o.width() * cam.fx / z / 4.0).max(1.5) } else { cell }
            })
            .collect();
        let rows: Vec<Frame> = (0..h)
            .into_par_iter()
            .map(|v| {
                let mut rgb = Vec::with_capacity(w * 3);
                let mut gt = Vec::with_capacity(w);
                let mut raw = Vec::with_capacity(w);
                let mut mask = Vec::with_capacity(w);
                let mut object = Vec::with_capacity(w);
                for u in 0..w {
                    let dir = self.ray((u as f32 - cam.cx) / cam.fx, (v as f32 - cam.cy) / cam.fy);
                    let pixel = (v * w + u) as u64;
                    let Some(hit) = self.cast(&dir, 1e-3, None) else {
                        rgb.extend(environment(&dir).iter());
                        gt.push(0.0);
                        raw.push(0.0);
                        mask.push(false);
                        object.push(-1);
                        continue;
                    };
                    object.push(hit.object.map_or(-1, |i| i as i32));
                    let c = self.shade(&dir, &hit, 2);
                    rgb.extend(c.iter().map(|x| x.clamp(0.0, 1.0)));
                    gt.push(hit.t);
                    let difficult = hit.object.is_some_and(|i| self.objects[i].material.is_difficult());
                    mask.push(difficult);
                    let noise = |z: f32, scale: f32| z + normal(&[seed, pixel], 1) * (0.0005 + 0.0015 * z * z) * scale;
                    let z = match hit.object.filter(|_| difficult) {
                        Some(i) if v2 && self.objects[i].on_opaque_band(&hit.point) => noise(hit.t, 1.5),
                        Some(i) => {
                            let f = value_noise(mix(&[seed, i as u64, 77]), u as f32, v as f32, cells[i]);
                            let fail = failures[i];
                            let cos = dir.normalize().dot(&hit.normal).abs();
                            if v2 && cos < 0.3 && unit(&[seed, pixel, 11]) < 0.75 {
                                noise(hit.t, 2.0) // a rim seen at a grazing angle returns
                            } else if f < fail.hole {
                                0.0
                            } else if f < fail.hole + fail.wrong {
                                match self.objects[i].material {
                                    Material::Transparent { .. } if v2 => {
                                        self.through_glass(&dir, &hit, i, cos).map_or(0.0, |z| noise(z, 1.0))
                                    }
                                    Material::Transparent { .. } => {
                                        self.cast(&dir, hit.t, Some(i)).map_or(0.0, |b| noise(b.t, 1.0))
                                    }
                                    // Along the ray (rays have unit camera z): behind the
                                    // surface, in v2 often below the table.
                                    _ => noise(hit.t + fail.bias, 2.0),
                                }
                            } else {
                                noise(hit.t, 3.0)
                            }
                        }
                        None => noise(hit.t, 1.0),
                    };
                    let speckle = unit(&[seed, pixel, 3]) < 0.003;
                    raw.push(if speckle || !(0.0..=SENSOR_MAX).contains(&z) {
                        0.0
                    } else {
                        (z * 1000.0).round() / 1000.0
                    });
                }
                Frame { rgb, gt, raw, mask, object }
            })
            .collect();
        let mut frame = Frame {
            rgb: Vec::with_capacity(w * h * 3),
            gt: Vec::with_capacity(w * h),
            raw: Vec::with_capacity(w * h),
            mask: Vec::with_capacity(w * h),
            object: Vec::with_capacity(w * h),
        };
        for row in rows {
            frame.rgb.extend(row.rgb);
            frame.gt.extend(row.gt);
            frame.raw.extend(row.raw);
            frame.mask.extend(row.mask);
            frame.object.extend(row.object);
        }
        drop_depth_edges(&mut frame.raw, &frame.gt, w, h, seed, v2);
        frame
    }

    /// v2's see-through depth: the ray bent sideways by the glass (more at grazing angles) finds
    /// the surface behind, whose depth reads a quarter of the glass's thickness farther, as the
    /// slower light in glass makes a time-of-flight sensor see it. `cos`: |view · normal|.
    fn through_glass(&self, dir: &V3, hit: &Hit, i: usize, cos: f32) -> Option<f32> {
        let bent = *dir - hit.normal * (GLASS_BEND * (1.0 - cos) * dir.norm());
        let unit_depth = self.depth_of(&(self.eye + bent));
        if unit_depth <= 1e-3 {
            return None;
        }
        let bent = bent / unit_depth; // unit camera z again, so `t` is a depth
        let behind = self.cast(&bent, hit.t, Some(i))?;
        let thickness = self.objects[i].width() * cos;
        Some(behind.t + 0.5 * (GLASS_INDEX - 1.0) * thickness)
    }
}

/// Stereo and ToF sensors lose depth at discontinuities: raw pixels next to a GT jump of more
/// than 3% of the depth are dropped with probability 0.6. In v2 (`flying`) only 0.35 are
/// dropped, and another 0.35 become flying pixels: a depth between the two sides of the jump,
/// as a sensor mixes a foreground and a background return.
fn drop_depth_edges(raw: &mut [f32], gt: &[f32], w: usize, h: usize, seed: u64, flying: bool) {
    let at = |u: usize, v: usize| gt[v * w + u];
    let drop = if flying { 0.35 } else { 0.6 };
    for v in 0..h {
        for u in 0..w {
            let z = at(u, v);
            let across = [(u.wrapping_sub(1), v), (u + 1, v), (u, v.wrapping_sub(1)), (u, v + 1)]
                .into_iter()
                .filter(|&(x, y)| x < w && y < h)
                .map(|(x, y)| at(x, y))
                .find(|&other| (other - z).abs() > 0.03 * z.max(other));
            let Some(other) = across else { continue };
            let p = unit(&[seed, (v * w + u) as u64, 5]);
            let i = v * w + u;
            if p < drop {
                raw[i] = 0.0;
            } else if flying && p < 2.0 * drop && raw[i] > 0.0 && other > 0.0 {
                let a = 0.3 + 0.4 * unit(&[seed, i as u64, 6]);
                raw[i] = ((z + (other - z) * a) * 1000.0).round() / 1000.0;
            }
        }
    }
}
