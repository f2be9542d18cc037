//! Depth maps saved with NumPy (`numpy.save`): `[H, W]` float32 or float64, metres, in C or
//! Fortran order, as `gaa-infer` and `gaa-eval --save-predictions` write them and as Python
//! depth-completion code commonly saves its predictions.

use std::path::Path;

use super::{Raster, check_pixels, file_error};
use crate::error::DataError;

/// Reads an `[H, W]` (or `[H, W, 1]`) float NumPy array of depth in metres. The shape is checked
/// against the pixel limit before the values are converted; another dtype or rank is refused.
pub fn read_npy_depth(path: &Path) -> Result<Raster<f32>, DataError> {
    let bytes = std::fs::read(path).map_err(|e| file_error(path, e))?;
    let npy = npyz::NpyFile::new(&bytes[..]).map_err(|e| file_error(path, format!("not a NumPy file: {e}")))?;
    let (h, w) = match npy.shape() {
        &[h, w] | &[h, w, 1] => (h, w),
        other => return Err(file_error(path, format!("expected an H×W depth map, found shape {other:?}"))),
    };
    check_pixels(path, w, h)?;
    let fortran = npy.order() == npyz::Order::Fortran;
    let values: Vec<f32> = match npy.dtype() {
        npyz::DType::Plain(t) if t.type_char() == npyz::TypeChar::Float && t.size_field() == 4 => {
            npy.into_vec::<f32>().map_err(|e| file_error(path, e))?
        }
        npyz::DType::Plain(t) if t.type_char() == npyz::TypeChar::Float && t.size_field() == 8 => {
            npy.into_vec::<f64>().map_err(|e| file_error(path, e))?.into_iter().map(|v| v as f32).collect()
        }
        other => return Err(file_error(path, format!("expected float32 or float64 depth, found {}", other.descr()))),
    };
    let (w, h) = (w as usize, h as usize);
    if values.len() != w * h {
        return Err(file_error(path, format!("holds {} values for a {w}×{h} map", values.len())));
    }
    let data = if fortran { (0..w * h).map(|i| values[(i % w) * h + i / w]).collect() } else { values };
    Ok(Raster { width: w, height: h, data })
}

#[cfg(test)]
mod tests {
    use npyz::WriterBuilder;

    use super::*;

    fn write<T: npyz::Serialize + npyz::AutoSerialize + Copy>(path: &Path, shape: &[u64], v: &[T], order: npyz::Order) {
        let mut out = Vec::new();
        let mut w =
            npyz::WriteOptions::new().default_dtype().shape(shape).order(order).writer(&mut out).begin_nd().unwrap();
        w.extend(v.iter().copied()).unwrap();
        w.finish().unwrap();
        std::fs::write(path, out).unwrap();
    }

    #[test]
    fn float_maps_in_either_order_read_and_others_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("d.npy");
        // A 2×3 map, rows [1 2 3] and [4 5 6] metres.
        write(&p, &[2, 3], &[1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0], npyz::Order::C);
        let r = read_npy_depth(&p).unwrap();
        assert_eq!((r.width, r.height, r.data.clone()), (3, 2, vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]));
        write(&p, &[2, 3], &[1.0f64, 4.0, 2.0, 5.0, 3.0, 6.0], npyz::Order::Fortran);
        assert_eq!(read_npy_depth(&p).unwrap(), r);
        write(&p, &[2, 3, 1], &[1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0], npyz::Order::C);
        assert_eq!(read_npy_depth(&p).unwrap(), r);
        write(&p, &[6], &[1.0f32; 6], npyz::Order::C);
        assert!(read_npy_depth(&p).unwrap_err().to_string().contains("H×W"));
        write(&p, &[2, 3], &[1u16; 6], npyz::Order::C);
        let e = read_npy_depth(&p).unwrap_err().to_string();
        assert!(e.contains("d.npy") && e.contains("float32"), "{e}");
        std::fs::write(&p, b"\x93NUMPY garbage").unwrap();
        assert!(read_npy_depth(&p).unwrap_err().to_string().contains("d.npy"));
    }

    /// An empty array (shape `(0, 320)`, or `(240, 0)`) is an error naming the file, not a
    /// raster that a resize later divides by.
    #[test]
    fn an_empty_map_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("empty.npy");
        for shape in [[0u64, 320], [240, 0]] {
            write::<f32>(&p, &shape, &[], npyz::Order::C);
            let e = read_npy_depth(&p).unwrap_err().to_string();
            assert!(e.contains("empty.npy") && e.contains("empty"), "{e}");
        }
    }
}
