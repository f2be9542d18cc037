//! TransCG `camera_intrinsics/*.npy`: a 3×3 float64 camera matrix `[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`.

use std::path::Path;

use geom::Intrinsics;

use super::file_error;
use crate::error::DataError;

/// Reads a 3×3 `<f8` or `<f4` NumPy array, in C or Fortran order, and returns its intrinsics.
///
/// The matrix must be a pinhole camera matrix: zeros below the diagonal and `[0, 0, 1]` as its
/// last row (a skew term is ignored). Anything else — another dtype, a transposed matrix, a
/// file of another shape — is refused with an error naming the file, never read as a camera
/// with `cx = cy = 0`.
pub fn read_npy_intrinsics(path: &Path) -> Result<Intrinsics, DataError> {
    let bytes = std::fs::read(path).map_err(|e| file_error(path, e))?;
    let npy = npyz::NpyFile::new(&bytes[..]).map_err(|e| file_error(path, format!("not a NumPy file: {e}")))?;
    if npy.shape() != [3, 3] {
        return Err(file_error(path, format!("expected a 3×3 camera matrix, found shape {:?}", npy.shape())));
    }
    let fortran = npy.order() == npyz::Order::Fortran;
    let values: Vec<f64> = match npy.dtype() {
        npyz::DType::Plain(t) if t.type_char() == npyz::TypeChar::Float && t.size_field() == 4 => {
            npy.into_vec::<f32>().map_err(|e| file_error(path, e))?.into_iter().map(f64::from).collect()
        }
        npyz::DType::Plain(t) if t.type_char() == npyz::TypeChar::Float && t.size_field() == 8 => {
            npy.into_vec::<f64>().map_err(|e| file_error(path, e))?
        }
        other => return Err(file_error(path, format!("expected float64 or float32 values, found {}", other.descr()))),
    };
    // Row r, column c of the matrix, whichever order the file stores it in.
    let m = |r: usize, c: usize| if fortran { values[c * 3 + r] } else { values[r * 3 + c] };
    let lower = [m(1, 0), m(2, 0), m(2, 1)];
    if lower.iter().any(|v| *v != 0.0) || (m(2, 2) - 1.0).abs() > 1e-9 {
        let rows: Vec<[f64; 3]> = (0..3).map(|r| [m(r, 0), m(r, 1), m(r, 2)]).collect();
        return Err(file_error(
            path,
            format!("not a camera matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]: {rows:?} (a transposed matrix?)"),
        ));
    }
    Intrinsics::new(m(0, 0) as f32, m(1, 1) as f32, m(0, 2) as f32, m(1, 2) as f32).map_err(|e| file_error(path, e))
}

#[cfg(test)]
mod tests {
    use npyz::WriterBuilder;

    use super::*;

    fn write<T: npyz::Serialize + npyz::AutoSerialize + Copy>(path: &Path, values: &[T], order: npyz::Order) {
        let mut out = Vec::new();
        let mut w =
            npyz::WriteOptions::new().default_dtype().shape(&[3, 3]).order(order).writer(&mut out).begin_nd().unwrap();
        w.extend(values.iter().copied()).unwrap();
        w.finish().unwrap();
        std::fs::write(path, out).unwrap();
    }

    #[test]
    fn c_and_fortran_order_give_the_same_camera_and_other_files_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("k.npy");
        let c = [600.0f64, 0.0, 320.5, 0.0, 610.0, 240.5, 0.0, 0.0, 1.0];
        write(&p, &c, npyz::Order::C);
        let k = read_npy_intrinsics(&p).unwrap();
        assert_eq!((k.fx, k.fy, k.cx, k.cy), (600.0, 610.0, 320.5, 240.5));
        // The same matrix stored column by column (numpy.asfortranarray).
        let f = [600.0f64, 0.0, 0.0, 0.0, 610.0, 0.0, 320.5, 240.5, 1.0];
        write(&p, &f, npyz::Order::Fortran);
        assert_eq!(read_npy_intrinsics(&p).unwrap(), k);
        write(&p, &c.map(|v| v as f32), npyz::Order::C);
        assert_eq!(read_npy_intrinsics(&p).unwrap(), k);
        // The transposed matrix in C order: the principal point in the last row.
        write(&p, &f, npyz::Order::C);
        let e = read_npy_intrinsics(&p).unwrap_err().to_string();
        assert!(e.contains("k.npy") && e.contains("not a camera matrix"), "{e}");
        // Integers are another dtype.
        write(&p, &[600i64, 0, 320, 0, 610, 240, 0, 0, 1], npyz::Order::C);
        let e = read_npy_intrinsics(&p).unwrap_err().to_string();
        assert!(e.contains("k.npy") && e.contains("float64"), "{e}");
    }
}
