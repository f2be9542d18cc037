//! Upsampling the network's outputs to a frame's resolution (`gaa-infer`). The network runs at
//! the config's size (320×240 by default); a camera frame is often 4× that on each side.
//!
//! Nearest-neighbour upsampling prints the network's pixels into the frame as blocks, and plain
//! bilinear invents depth between a foreground edge and the background behind it (points that
//! float in mid-air in the point cloud). [`resize_depth_edge_aware`] interpolates bilinearly
//! where the four source depths around a pixel agree, and takes the nearest of them across a
//! depth edge or next to a pixel without depth.

/// The default edge test of [`resize_depth_edge_aware`]: four depths belong to one surface when
/// the largest is within 5% of the smallest.
pub const DEFAULT_EDGE_JUMP: f32 = 0.05;

/// For output position `i` of `dst`, the two source positions around it and the weight of the
/// second, with pixel centres aligned (OpenCV's `INTER_LINEAR`, PyTorch's `align_corners=False`).
fn taps(i: usize, src: usize, dst: usize) -> (usize, usize, f32) {
    let x = ((i as f32 + 0.5) * src as f32 / dst as f32 - 0.5).max(0.0);
    let x0 = (x.floor() as usize).min(src - 1);
    let x1 = (x0 + 1).min(src - 1);
    (x0, x1, (x - x0 as f32).clamp(0.0, 1.0))
}

/// Resamples a single-channel row-major map from `size` to `to` with `pick`, which gets the
/// four source values (top-left, top-right, bottom-left, bottom-right) and the horizontal and
/// vertical weights of the right and bottom ones.
fn resample(
    src: &[f32],
    (w, h): (usize, usize),
    (tw, th): (usize, usize),
    pick: impl Fn([f32; 4], f32, f32) -> f32,
) -> Vec<f32> {
    assert_eq!(src.len(), w * h, "a {w}×{h} map");
    let cols: Vec<_> = (0..tw).map(|x| taps(x, w, tw)).collect();
    let mut out = Vec::with_capacity(tw * th);
    for y in 0..th {
        let (y0, y1, fy) = taps(y, h, th);
        for &(x0, x1, fx) in &cols {
            let v = [src[y0 * w + x0], src[y0 * w + x1], src[y1 * w + x0], src[y1 * w + x1]];
            out.push(pick(v, fx, fy));
        }
    }
    out
}

fn bilinear([a, b, c, d]: [f32; 4], fx: f32, fy: f32) -> f32 {
    let top = a + (b - a) * fx;
    let bottom = c + (d - c) * fx;
    top + (bottom - top) * fy
}

/// Bilinear resampling (pixel centres aligned), for maps without edges to keep, such as the
/// confidence.
pub fn resize_bilinear(src: &[f32], size: (usize, usize), to: (usize, usize)) -> Vec<f32> {
    resample(src, size, to, bilinear)
}

/// Depth resampling that keeps edges: bilinear where the four source depths around a pixel are
/// all valid (finite, > 0) and the largest is within `max_jump` (relative) of the smallest,
/// otherwise the nearest of the four. No depth is invented across an edge, and a pixel without
/// depth spreads no further than nearest-neighbour resampling would spread it.
pub fn resize_depth_edge_aware(src: &[f32], size: (usize, usize), to: (usize, usize), max_jump: f32) -> Vec<f32> {
    resample(src, size, to, |v, fx, fy| {
        let valid = v.iter().all(|z| z.is_finite() && *z > 0.0);
        let (lo, hi) = v.iter().fold((f32::INFINITY, 0f32), |(lo, hi), &z| (lo.min(z), hi.max(z)));
        if valid && hi <= lo * (1.0 + max_jump) {
            bilinear(v, fx, fy)
        } else {
            v[usize::from(fx >= 0.5) + 2 * usize::from(fy >= 0.5)]
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_smooth_surface_is_interpolated_without_blocks() {
        // A plane tilting from 1.0 m to 1.03 m over four pixels, upsampled 4×.
        let src: Vec<f32> = (0..8).map(|i| 1.0 + 0.01 * (i % 4) as f32).collect();
        let up = resize_depth_edge_aware(&src, (4, 2), (16, 8), DEFAULT_EDGE_JUMP);
        let row: Vec<f32> = up[..16].to_vec();
        // Inside the map every output pixel differs from its neighbour: no 4-pixel blocks.
        for x in 2..13 {
            assert!(row[x + 1] > row[x], "{row:?}");
        }
        assert!((row[0] - 1.0).abs() < 1e-6 && (row[15] - 1.03).abs() < 1e-6, "edges clamp: {row:?}");
        assert_eq!(up, resize_bilinear(&src, (4, 2), (16, 8)));
    }

    #[test]
    fn a_depth_edge_and_a_hole_stay_sharp() {
        // Foreground at 0.5 m on the left, background at 2 m on the right, a hole at the end.
        let src = [0.5, 0.5, 2.0, 2.0, 0.0, 0.5, 0.5, 2.0, 2.0, 0.0];
        let up = resize_depth_edge_aware(&src, (5, 2), (20, 4), DEFAULT_EDGE_JUMP);
        for &z in &up {
            assert!(z == 0.0 || z == 0.5 || z == 2.0, "invented depth {z}: {up:?}");
        }
        let row = &up[..20];
        assert_eq!(&row[..8], &[0.5; 8]);
        assert_eq!(&row[8..16], &[2.0; 8]);
        assert_eq!(&row[16..], &[0.0; 4], "the hole spreads as far as with nearest neighbours");
        // Plain bilinear would have put points between the two surfaces.
        assert!(resize_bilinear(&src, (5, 2), (20, 4)).iter().any(|&z| z > 0.5 && z < 2.0));
    }

    #[test]
    fn same_size_is_the_identity() {
        let src: Vec<f32> = (0..12).map(|i| 1.0 + i as f32).collect();
        assert_eq!(resize_depth_edge_aware(&src, (4, 3), (4, 3), DEFAULT_EDGE_JUMP), src);
        assert_eq!(resize_bilinear(&src, (4, 3), (4, 3)), src);
    }
}
