//! The writers of the files we hand back to users and to the datasets' own tools: depth maps
//! (16-bit PNG, float32 NPY, float32 EXR), coloured point clouds (binary PLY) and intrinsics
//! (NPY). Each goes through [`write_atomic`], so a reader never sees half a file.

use std::io::Write;
use std::path::Path;

use geom::Intrinsics;
use npyz::WriterBuilder;

use super::atomic::write_atomic;
use crate::error::DataError;

/// 16-bit greyscale PNG of `depth` (`w × h`, metres) in units of `metres_per_unit` (0.001 =
/// millimetres, as TransCG's D435 and `gaa-infer` write; 0.00025 for its L515). Missing or
/// non-finite depth is 0; depth beyond 65,535 units is clamped.
pub fn write_depth_png(path: &Path, depth: &[f32], w: usize, h: usize, metres_per_unit: f32) -> Result<(), DataError> {
    let units: Vec<u16> = depth
        .iter()
        .map(|&z| if z.is_finite() && z > 0.0 { (z / metres_per_unit).round().min(65535.0) as u16 } else { 0 })
        .collect();
    let img = image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(w as u32, h as u32, units)
        .ok_or_else(|| size_error(path, depth.len(), w, h))?;
    write_atomic(path, |wr| img.write_to(wr, image::ImageFormat::Png).map_err(std::io::Error::other))
}

/// `[H, W]` float32 NumPy array in metres, row-major (`numpy.load` gives the depth map as it
/// is); missing depth is 0.
pub fn write_depth_npy(path: &Path, depth: &[f32], w: usize, h: usize) -> Result<(), DataError> {
    if depth.len() != w * h {
        return Err(size_error(path, depth.len(), w, h));
    }
    write_atomic(path, |wr| {
        let mut npy = npyz::WriteOptions::new().default_dtype().shape(&[h as u64, w as u64]).writer(wr).begin_nd()?;
        npy.extend(depth.iter().copied())?;
        npy.finish()
    })
}

/// One-channel 32-bit float EXR in metres. The channel is `R`: the ClearGrasp and TransCG
/// loaders (`exr_loader(path, ['R'])`) read that one, so they open our files as their own.
pub fn write_depth_exr(path: &Path, depth: &[f32], w: usize, h: usize) -> Result<(), DataError> {
    use exr::prelude::*;
    if depth.len() != w * h {
        return Err(size_error(path, depth.len(), w, h));
    }
    let pixels =
        SpecificChannels::build().with_channel("R").with_pixel_fn(|p: Vec2<usize>| (depth[p.y() * w + p.x()],));
    let image = Image::from_channels((w, h), pixels);
    write_atomic(path, |wr| {
        let mut buf = std::io::Cursor::new(Vec::new());
        image.write().to_buffered(&mut buf).map_err(std::io::Error::other)?;
        wr.write_all(buf.get_ref())
    })
}

/// Binary little-endian PLY, as open3d and PCL read it: `x y z` (float, metres, camera frame)
/// and `red green blue` (uchar) per point; `colours[i]` is point `i`'s RGB in 0..1.
pub fn write_ply(path: &Path, points: &[[f32; 3]], colours: &[[f32; 3]]) -> Result<(), DataError> {
    if points.len() != colours.len() {
        let message = format!("{} points but {} colours", points.len(), colours.len());
        return Err(crate::io::decode::file_error(path, message));
    }
    write_atomic(path, |w| {
        write!(
            w,
            "ply\nformat binary_little_endian 1.0\ncomment GAA-TSO completed depth, camera frame, metres\n\
             element vertex {}\nproperty float x\nproperty float y\nproperty float z\n\
             property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n",
            points.len()
        )?;
        for (p, c) in points.iter().zip(colours) {
            for v in p {
                w.write_all(&v.to_le_bytes())?;
            }
            let rgb: [u8; 3] = std::array::from_fn(|i| (c[i].clamp(0.0, 1.0) * 255.0).round() as u8);
            w.write_all(&rgb)?;
        }
        Ok(())
    })
}

/// The 3×3 camera matrix `[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]` as a float64 NPY, the layout
/// of TransCG's `camera_intrinsics/*.npy`.
pub fn write_intrinsics_npy(path: &Path, k: &Intrinsics) -> Result<(), DataError> {
    let m = [k.fx as f64, 0.0, k.cx as f64, 0.0, k.fy as f64, k.cy as f64, 0.0, 0.0, 1.0];
    write_atomic(path, |w| {
        let mut npy = npyz::WriteOptions::new().default_dtype().shape(&[3, 3]).writer(w).begin_nd()?;
        npy.extend(m)?;
        npy.finish()
    })
}

fn size_error(path: &Path, values: usize, w: usize, h: usize) -> DataError {
    crate::io::decode::file_error(path, format!("{values} depth values for a {w}×{h} map"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::decode::{read_exr_depth, read_npy_depth, read_npy_intrinsics, read_png_depth};

    #[test]
    fn every_depth_format_reads_back() {
        let dir = tempfile::tempdir().unwrap();
        let depth = vec![0.0, 0.5, 1.25, f32::NAN, 2.0, 70.0];
        let p = dir.path().join("d.png");
        write_depth_png(&p, &depth, 3, 2, 0.001).unwrap();
        let back = read_png_depth(&p, 0.001).unwrap();
        let want = [0.0, 0.5, 1.25, 0.0, 2.0, 65.535]; // NaN → 0, beyond 65,535 mm clamped
        assert!(back.data.iter().zip(want).all(|(a, b)| (a - b).abs() < 1e-4), "{:?}", back.data);
        let p = dir.path().join("d.npy");
        write_depth_npy(&p, &depth[..4], 2, 2).unwrap();
        let back = read_npy_depth(&p).unwrap();
        assert_eq!((back.width, back.height), (2, 2));
        let p = dir.path().join("d.exr");
        write_depth_exr(&p, &[0.5, 1.0, 1.5, 2.0], 2, 2).unwrap();
        assert_eq!(read_exr_depth(&p).unwrap().data, vec![0.5, 1.0, 1.5, 2.0]);
        assert!(write_depth_png(&dir.path().join("x.png"), &depth, 4, 2, 0.001).is_err(), "6 values for 4×2");
        let p = dir.path().join("k.npy");
        let k = Intrinsics::new(600.0, 610.0, 319.5, 239.5).unwrap();
        write_intrinsics_npy(&p, &k).unwrap();
        assert_eq!(read_npy_intrinsics(&p).unwrap(), k);
    }
}
