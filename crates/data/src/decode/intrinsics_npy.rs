//! TransCG `camera_intrinsics/*.npy`: a 3×3 float64 camera matrix `[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`.

use std::path::Path;

use geom::Intrinsics;

use super::file_error;
use crate::error::DataError;

/// Reads a 3×3 `<f8` (or `<f4`) NumPy array and returns its intrinsics.
pub fn read_npy_intrinsics(path: &Path) -> Result<Intrinsics, DataError> {
    let bytes = std::fs::read(path).map_err(|e| file_error(path, e))?;
    let npy = npyz::NpyFile::new(&bytes[..]).map_err(|e| file_error(path, format!("not a NumPy file: {e}")))?;
    if npy.shape() != [3, 3] {
        return Err(file_error(path, format!("expected a 3×3 camera matrix, found shape {:?}", npy.shape())));
    }
    let m: Vec<f64> = match npy.dtype() {
        npyz::DType::Plain(t) if t.type_char() == npyz::TypeChar::Float && t.size_field() == 4 => {
            npy.into_vec::<f32>().map_err(|e| file_error(path, e))?.into_iter().map(f64::from).collect()
        }
        _ => npy.into_vec::<f64>().map_err(|e| file_error(path, format!("expected float64 values: {e}")))?,
    };
    Intrinsics::new(m[0] as f32, m[4] as f32, m[2] as f32, m[5] as f32).map_err(|e| file_error(path, e))
}
