//! ClearGrasp `camera_intrinsics.yaml`: `xres`, `yres`, `fx`, `fy`, `cx`, `cy` at full resolution.

use std::path::Path;

use geom::Intrinsics;
use serde::Deserialize;

use super::file_error;
use crate::error::DataError;

/// The fields this project reads; others (`camera_name`) are allowed and ignored.
#[derive(Clone, Debug, PartialEq, Deserialize)]
pub struct CameraYaml {
    pub xres: usize,
    pub yres: usize,
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
}

/// Reads the file; returns the intrinsics and the `(width, height)` they refer to. A missing
/// key is an error naming it (serde's "missing field `fx`").
pub fn read_yaml_intrinsics(path: &Path) -> Result<(Intrinsics, (usize, usize)), DataError> {
    let text = std::fs::read_to_string(path).map_err(|e| file_error(path, e))?;
    let cam: CameraYaml = serde_norway::from_str(&text).map_err(|e| file_error(path, e))?;
    let k = Intrinsics::new(cam.fx, cam.fy, cam.cx, cam.cy).map_err(|e| file_error(path, e))?;
    Ok((k, (cam.xres, cam.yres)))
}
