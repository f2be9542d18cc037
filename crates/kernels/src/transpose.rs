//! Eight positions by eight channels at a time between channel-first planes and channel-last
//! rows, in AVX2 registers: the host convolutions' change of layout, on the way in (the padded
//! channel-last grid, `crate::conv3x3::pad_channel_last`) and on the way out (the output planes,
//! `crate::conv3x3::grid_to_planes`). Written one value at a time, each value of a tile is a
//! scalar load and a store `C` values apart; as eight loads, an 8×8 transpose (24 shuffles) and
//! eight stores, a tile of 64 values takes 40 instructions instead of 128 (docs/performance.md,
//! "The convolutions' change of layout in vector registers").
//!
//! Each of those two returns `false`, having written nothing, where it does not apply (no AVX2,
//! or a channel count that is not a multiple of 8); the caller then runs its scalar loop.
//! [`channel_last`] and [`channel_first`] change a whole tensor's layout with them, runs of
//! positions side by side: GCMF's tokens on the way into its stage and out of it
//! (docs/performance.md, "GCMF's stage without layout copies").

use std::mem::MaybeUninit;

use rayon::prelude::*;

use crate::conv3x3::InputMap;

/// `dst[p·c + ci] = map(planes[ci·stride + p])` for the `n` positions `p` (a multiple of 8) and
/// every channel `ci < c`: a run of positions of a
/// row, read from each of `c` planes `stride` apart, written channel-last. Eight channels at a
/// time along the whole run, so that it reads eight streams, not `c` (the planes of a
/// 320×240 image are a multiple of 4 KiB apart, and `c` of them at the same offset contend for
/// one set of the first-level cache).
pub(crate) fn rows_from_planes(
    dst: &mut [MaybeUninit<f32>],
    planes: &[f32],
    stride: usize,
    (c, n): (usize, usize),
    map: InputMap,
) -> bool {
    if !applies(c) || n == 0 || !n.is_multiple_of(8) {
        return false;
    }
    assert!(dst.len() >= n * c, "transpose: the destination holds fewer than n positions");
    assert!(planes.len() >= (c - 1) * stride + n, "transpose: the planes are too short");
    // SAFETY: AVX2 is present (`applies`), and the lengths are checked above.
    #[cfg(target_arch = "x86_64")]
    unsafe {
        avx2::rows_from_planes(dst, planes, stride, (c, n), map == InputMap::Relu)
    };
    true
}

/// `planes[k][at + p] = rows[p·o + k] + bias[k]` for the `n` positions `p` (a multiple of 8) and
/// every channel `k < o` (`o = bias.len()`): a run of channel-last rows written into each
/// channel's plane, eight channels at a time along the run (as [`rows_from_planes`]).
pub(crate) fn planes_from_rows(
    planes: &mut [&mut [MaybeUninit<f32>]],
    at: usize,
    rows: &[f32],
    n: usize,
    bias: &[f32],
) -> bool {
    let o = bias.len();
    if !applies(o) || n == 0 || !n.is_multiple_of(8) {
        return false;
    }
    assert!(planes.len() == o && planes.iter().all(|p| p.len() >= at + n), "transpose: the planes are too short");
    assert!(rows.len() >= n * o, "transpose: the rows hold fewer than n positions");
    // SAFETY: AVX2 is present (`applies`), and the lengths are checked above.
    #[cfg(target_arch = "x86_64")]
    unsafe {
        avx2::planes_from_rows(planes, at, rows, n, bias)
    };
    true
}

/// Positions per task of [`channel_last`] and [`channel_first`] (a multiple of 8).
const RUN: usize = 2048;

/// Channel-first planes `[B, C, P]` → channel-last rows `[B, P, C]`: runs of positions side by
/// side, each in vector registers where [`rows_from_planes`] applies (the same values either
/// way: this is a copy).
pub fn channel_last(planes: &[f32], b: usize, c: usize, p: usize) -> Vec<f32> {
    assert_eq!(planes.len(), b * c * p, "transpose: the planes are not [B, C, P]");
    let fill = |out: &mut [MaybeUninit<f32>]| {
        for (i, batch) in out.chunks_mut((p * c).max(1)).enumerate() {
            let src = &planes[i * c * p..(i + 1) * c * p];
            batch.par_chunks_mut(RUN * c).enumerate().for_each(|(j, dst)| {
                let (p0, n) = (j * RUN, dst.len() / c);
                let full = n / 8 * 8;
                let done = if rows_from_planes(dst, &src[p0..], p, (c, full), InputMap::Identity) { full } else { 0 };
                for q in done..n {
                    for ci in 0..c {
                        dst[q * c + ci].write(src[ci * p + p0 + q]);
                    }
                }
            });
        }
    };
    // SAFETY: every run writes each of its positions' `c` values (vector tiles, then the rest).
    unsafe { crate::fresh::filled(b * c * p, fill) }
}

/// Channel-last rows `[B, P, C]` → channel-first planes `[B, C, P]`, runs of positions side by
/// side as in [`channel_last`].
pub fn channel_first(rows: &[f32], b: usize, c: usize, p: usize) -> Vec<f32> {
    assert_eq!(rows.len(), b * c * p, "transpose: the rows are not [B, P, C]");
    let zero = vec![0.0; c];
    let fill = |out: &mut [MaybeUninit<f32>]| {
        for (i, batch) in out.chunks_mut((p * c).max(1)).enumerate() {
            // Each run's part of every plane.
            let mut runs: Vec<Vec<&mut [MaybeUninit<f32>]>> =
                (0..p.div_ceil(RUN)).map(|_| Vec::with_capacity(c)).collect();
            for plane in batch.chunks_mut(p) {
                for (j, part) in plane.chunks_mut(RUN).enumerate() {
                    runs[j].push(part);
                }
            }
            let src = &rows[i * p * c..(i + 1) * p * c];
            runs.into_par_iter().enumerate().for_each(|(j, mut parts)| {
                let (p0, n) = (j * RUN, parts[0].len());
                let full = n / 8 * 8;
                // `+ 0.0` leaves every value as it was, but `−0` becomes `+0`; written alike below.
                let done = if planes_from_rows(&mut parts, 0, &src[p0 * c..], full, &zero) { full } else { 0 };
                for (k, part) in parts.iter_mut().enumerate() {
                    for q in done..n {
                        part[q].write(src[(p0 + q) * c + k] + 0.0);
                    }
                }
            });
        }
    };
    // SAFETY: every run writes each of its positions in every plane (vector tiles, then the rest).
    unsafe { crate::fresh::filled(b * c * p, fill) }
}

fn applies(c: usize) -> bool {
    cfg!(target_arch = "x86_64") && c > 0 && c.is_multiple_of(8) && geom::simd_level() >= geom::SimdLevel::Avx2
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;
    use std::mem::MaybeUninit;

    /// The 8×8 transpose: lane `j` of output `i` is lane `i` of input `j`.
    #[target_feature(enable = "avx2")]
    fn transpose8(r: [__m256; 8]) -> [__m256; 8] {
        let t0 = _mm256_unpacklo_ps(r[0], r[1]);
        let t1 = _mm256_unpackhi_ps(r[0], r[1]);
        let t2 = _mm256_unpacklo_ps(r[2], r[3]);
        let t3 = _mm256_unpackhi_ps(r[2], r[3]);
        let t4 = _mm256_unpacklo_ps(r[4], r[5]);
        let t5 = _mm256_unpackhi_ps(r[4], r[5]);
        let t6 = _mm256_unpacklo_ps(r[6], r[7]);
        let t7 = _mm256_unpackhi_ps(r[6], r[7]);
        let s0 = _mm256_shuffle_ps::<0x44>(t0, t2);
        let s1 = _mm256_shuffle_ps::<0xEE>(t0, t2);
        let s2 = _mm256_shuffle_ps::<0x44>(t1, t3);
        let s3 = _mm256_shuffle_ps::<0xEE>(t1, t3);
        let s4 = _mm256_shuffle_ps::<0x44>(t4, t6);
        let s5 = _mm256_shuffle_ps::<0xEE>(t4, t6);
        let s6 = _mm256_shuffle_ps::<0x44>(t5, t7);
        let s7 = _mm256_shuffle_ps::<0xEE>(t5, t7);
        [
            _mm256_permute2f128_ps::<0x20>(s0, s4),
            _mm256_permute2f128_ps::<0x20>(s1, s5),
            _mm256_permute2f128_ps::<0x20>(s2, s6),
            _mm256_permute2f128_ps::<0x20>(s3, s7),
            _mm256_permute2f128_ps::<0x31>(s0, s4),
            _mm256_permute2f128_ps::<0x31>(s1, s5),
            _mm256_permute2f128_ps::<0x31>(s2, s6),
            _mm256_permute2f128_ps::<0x31>(s3, s7),
        ]
    }

    /// # Safety
    ///
    /// AVX2; `dst` holds `n·c` values and `planes` `(c − 1)·stride + n`; `c` and `n` multiples
    /// of 8.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn rows_from_planes(
        dst: &mut [MaybeUninit<f32>],
        planes: &[f32],
        stride: usize,
        (c, n): (usize, usize),
        relu: bool,
    ) {
        let zero = _mm256_setzero_ps();
        for c0 in (0..c).step_by(8) {
            for x0 in (0..n).step_by(8) {
                let mut tile = [zero; 8];
                for (k, t) in tile.iter_mut().enumerate() {
                    // SAFETY: channel `c0 + k` reads `planes[(c0 + k)·stride + x0 ..][..8]`, inside `planes`.
                    let v = unsafe { _mm256_loadu_ps(planes.as_ptr().add((c0 + k) * stride + x0)) };
                    // `max` returns its second operand for NaN: 0, as `f32::max(v, 0)` does.
                    *t = if relu { _mm256_max_ps(v, zero) } else { v };
                }
                for (p, v) in transpose8(tile).into_iter().enumerate() {
                    // SAFETY: position `x0 + p`'s channels `c0..c0 + 8` lie inside `dst`.
                    unsafe { _mm256_storeu_ps(dst.as_mut_ptr().add((x0 + p) * c + c0).cast::<f32>(), v) };
                }
            }
        }
    }

    /// # Safety
    ///
    /// AVX2; each plane holds `at + n` values, `rows` `n·o`; `o = bias.len() = planes.len()` and
    /// `n` multiples of 8.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn planes_from_rows(
        planes: &mut [&mut [MaybeUninit<f32>]],
        at: usize,
        rows: &[f32],
        n: usize,
        bias: &[f32],
    ) {
        let o = bias.len();
        for c0 in (0..o).step_by(8) {
            for x0 in (0..n).step_by(8) {
                let mut tile = [_mm256_setzero_ps(); 8];
                for (p, t) in tile.iter_mut().enumerate() {
                    // SAFETY: position `x0 + p`'s channels `c0..c0 + 8` lie inside `rows`.
                    *t = unsafe { _mm256_loadu_ps(rows.as_ptr().add((x0 + p) * o + c0)) };
                }
                for (k, v) in transpose8(tile).into_iter().enumerate() {
                    let v = _mm256_add_ps(v, _mm256_set1_ps(bias[c0 + k]));
                    // SAFETY: channel `c0 + k`'s plane holds `at + n` values.
                    unsafe { _mm256_storeu_ps(planes[c0 + k].as_mut_ptr().add(at + x0).cast::<f32>(), v) };
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::values;

    fn written(v: Vec<MaybeUninit<f32>>) -> Vec<f32> {
        // SAFETY: the tests fill every element before reading.
        v.into_iter().map(|x| unsafe { x.assume_init() }).collect()
    }

    /// Whole tensors both ways, at batch sizes and position counts that fill no run or tile
    /// evenly, channel counts the vector tiles take and do not, and back again to the same bits.
    #[test]
    fn whole_tensors_change_layout_and_back() {
        for (b, c, p) in [(1, 32, RUN * 2 + 13), (2, 16, 70), (3, 12, 9), (1, 8, 8), (2, 5, 1)] {
            let planes = values(b * c * p, 6, 1.0);
            let rows = channel_last(&planes, b, c, p);
            for (i, ci, q) in (0..b).flat_map(|i| (0..c).flat_map(move |ci| (0..p).map(move |q| (i, ci, q)))) {
                assert_eq!(
                    rows[(i * p + q) * c + ci],
                    planes[(i * c + ci) * p + q],
                    "[{b}, {c}, {p}] at ({i}, {ci}, {q})"
                );
            }
            assert_eq!(channel_first(&rows, b, c, p), planes, "[{b}, {c}, {p}] back");
        }
    }

    /// Both directions against their definitions, with and without the ReLU, for channel counts
    /// of one and several tiles; where the function does not apply (a count not a multiple of 8,
    /// or no AVX2) it says so.
    #[test]
    fn both_directions_follow_the_definitions() {
        let n = 24;
        for c in [8, 16, 32, 40, 12] {
            let stride = n + 5;
            let planes = values(c * stride, 3, 1.0);
            for (map, relu) in [(InputMap::Identity, false), (InputMap::Relu, true)] {
                let mut dst = vec![MaybeUninit::new(f32::NAN); n * c];
                if !rows_from_planes(&mut dst, &planes, stride, (c, n), map) {
                    assert!(!applies(c), "{c}: applies but declined");
                    continue;
                }
                let dst = written(dst);
                for p in 0..n {
                    for ci in 0..c {
                        let v = planes[ci * stride + p];
                        assert_eq!(dst[p * c + ci], if relu { v.max(0.0) } else { v }, "c = {c}, ({p}, {ci})");
                    }
                }
            }
            let rows = values(n * c, 4, 1.0);
            let bias = values(c, 5, 1.0);
            let at = 3;
            let mut store: Vec<Vec<MaybeUninit<f32>>> = (0..c).map(|_| vec![MaybeUninit::new(0.0); at + n]).collect();
            let mut planes: Vec<&mut [MaybeUninit<f32>]> = store.iter_mut().map(|p| p.as_mut_slice()).collect();
            if !planes_from_rows(&mut planes, at, &rows, n, &bias) {
                assert!(!applies(c), "{c}: applies but declined");
                continue;
            }
            for (k, plane) in store.into_iter().map(written).enumerate() {
                for p in 0..n {
                    assert_eq!(plane[at + p], rows[p * c + k] + bias[k], "c = {c}, channel {k}, position {p}");
                }
                assert!(plane[..at].iter().all(|&v| v == 0.0), "c = {c}: outside the tile");
            }
        }
    }
}
