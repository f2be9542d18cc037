//! `gaa_tso`, the Python module: a trained GAA-TSO model completing RGB-D frames held in NumPy
//! arrays, built on the inference library (`crates/infer`). Python's view of it is in
//! `python/README.md`; every function releases the GIL while the network runs, and bad input
//! raises `ValueError` (arrays, intrinsics, options) or `OSError` (files, checkpoints) with the
//! library's message, never a crash.

use std::path::PathBuf;

use geom::Intrinsics;
use infer::device::DeviceSpec;
use infer::{CompleteOptions, Completer as Inner, InferError};
use numpy::{PyArray2, PyArrayMethods, PyUntypedArray, PyUntypedArrayMethods};
use pyo3::exceptions::{PyOSError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyList;

/// The library's error as the Python exception a user expects: files and checkpoints are
/// `OSError`, everything about the arguments `ValueError`.
fn py_error(e: InferError) -> PyErr {
    match &e {
        InferError::Checkpoint { .. } | InferError::Config(_) | InferError::Data(data::DataError::File { .. }) => {
            PyOSError::new_err(e.to_string())
        }
        _ => PyValueError::new_err(e.to_string()),
    }
}

/// `what` must be a NumPy array; its dtype's name (`uint8`, `float32`, …) and its shape.
fn array<'py>(what: &str, x: &Bound<'py, PyAny>) -> PyResult<(Bound<'py, PyUntypedArray>, String, Vec<usize>)> {
    let a = x
        .cast::<PyUntypedArray>()
        .map_err(|_| PyValueError::new_err(format!("{what} must be a NumPy array, got {}", type_name(x))))?
        .clone();
    let dtype = a.dtype().str()?.to_string();
    let shape = a.shape().to_vec();
    Ok((a, dtype, shape))
}

fn type_name(x: &Bound<'_, PyAny>) -> String {
    x.get_type().name().map_or_else(|_| "an object".into(), |n| n.to_string())
}

/// A row-major copy of the array's values as `T` (any memory layout accepted).
fn values<T: numpy::Element + Copy>(a: &Bound<'_, PyUntypedArray>) -> PyResult<Vec<T>> {
    let typed = a.cast::<numpy::PyArrayDyn<T>>().map_err(|e| PyValueError::new_err(e.to_string()))?;
    Ok(typed.readonly().as_array().iter().copied().collect())
}

/// `rgb`: `uint8 (H, W, 3)` (0..255) or `float32 (H, W, 3)` (0..1) → values in 0..1, H, W.
fn rgb_values(x: &Bound<'_, PyAny>) -> PyResult<(Vec<f32>, usize, usize)> {
    let (a, dtype, shape) = array("rgb", x)?;
    let [h, w, 3] = shape[..] else {
        return Err(PyValueError::new_err(format!("rgb must have shape (H, W, 3), got {shape:?}")));
    };
    let v = match dtype.as_str() {
        "uint8" => values::<u8>(&a)?.into_iter().map(|v| v as f32 / 255.0).collect(),
        "float32" => values::<f32>(&a)?,
        other => {
            return Err(PyValueError::new_err(format!(
                "rgb must be uint8 (0..255) or float32 (0..1), got dtype {other}"
            )));
        }
    };
    Ok((v, w, h))
}

/// `depth`: `uint16 (H, W)` in units of `depth_scale` metres, or `float32 (H, W)` metres → metres.
fn depth_values(x: &Bound<'_, PyAny>, depth_scale: f32, (w, h): (usize, usize)) -> PyResult<Vec<f32>> {
    let (a, dtype, shape) = array("depth", x)?;
    if shape != [h, w] {
        return Err(PyValueError::new_err(format!("depth must have the RGB frame's shape ({h}, {w}), got {shape:?}")));
    }
    match dtype.as_str() {
        "uint16" => {
            if !(depth_scale.is_finite() && depth_scale > 0.0) {
                return Err(PyValueError::new_err(format!("depth_scale must be a positive number, got {depth_scale}")));
            }
            Ok(values::<u16>(&a)?.into_iter().map(|v| v as f32 * depth_scale).collect())
        }
        "float32" => Ok(values::<f32>(&a)?),
        other => Err(PyValueError::new_err(format!(
            "depth must be uint16 (with depth_scale) or float32 metres, got dtype {other}"
        ))),
    }
}

/// `k`: the 3×3 camera matrix `[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]` (float64 or float32).
fn intrinsics(x: &Bound<'_, PyAny>) -> PyResult<Intrinsics> {
    let (a, dtype, shape) = array("K", x)?;
    if shape != [3, 3] {
        return Err(PyValueError::new_err(format!("K must be a 3×3 camera matrix, got shape {shape:?}")));
    }
    let m: Vec<f64> = match dtype.as_str() {
        "float64" => values::<f64>(&a)?,
        "float32" => values::<f32>(&a)?.into_iter().map(f64::from).collect(),
        other => return Err(PyValueError::new_err(format!("K must be float64 or float32, got dtype {other}"))),
    };
    let zero = [m[1], m[3], m[6], m[7]];
    if zero.iter().any(|v| v.abs() > 1e-9) || (m[8] - 1.0).abs() > 1e-9 {
        return Err(PyValueError::new_err(format!(
            "K must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], got {m:?} (row-major)"
        )));
    }
    Intrinsics::new(m[0] as f32, m[4] as f32, m[2] as f32, m[5] as f32)
        .map_err(|e| PyValueError::new_err(e.to_string()))
}

/// A NumPy `float32 (rows, cols)` array of `v`.
fn matrix<'py>(py: Python<'py>, v: Vec<f32>, rows: usize, cols: usize) -> PyResult<Bound<'py, PyArray2<f32>>> {
    numpy::PyArray1::from_vec(py, v).reshape([rows, cols])
}

/// A trained GAA-TSO model, loaded once, completing frames.
///
/// `Completer(path, device="auto")`: `path` is a run folder (its best checkpoint), a
/// checkpoint folder, or a `gaa-export`ed `.safetensors` with its `.toml` beside it; `device`
/// one of `auto`, `flex`, `ndarray`, `wgpu`, `wgpu:N`, `wgpu-cpu`, `cuda`, `cuda:N`.
#[pyclass(frozen, module = "gaa_tso")]
struct Completer {
    inner: Inner,
    checkpoint: PathBuf,
    device: String,
}

#[pymethods]
impl Completer {
    #[new]
    #[pyo3(signature = (path, device = "auto"))]
    fn new(py: Python<'_>, path: PathBuf, device: &str) -> PyResult<Self> {
        let spec: DeviceSpec =
            device.parse().map_err(|e: infer::device::DeviceError| PyValueError::new_err(e.to_string()))?;
        let described = spec.describe();
        let opened = spec.device().map_err(|e| PyValueError::new_err(e.to_string()))?;
        let (inner, checkpoint) = py.detach(|| Inner::from_checkpoint(&path, opened)).map_err(py_error)?;
        Ok(Self { inner, checkpoint, device: described })
    }

    /// Completes one frame: `rgb` uint8 (H, W, 3) or float32 (H, W, 3) in 0..1; `depth`
    /// uint16 (H, W) in units of `depth_scale` metres (0.001: millimetres) or float32 (H, W)
    /// metres, 0 = no depth; `K` the 3×3 camera matrix at this resolution. `keep_raw=M` keeps
    /// the sensor's depth where it is within M metres of the completion; `keep_raw_outside`
    /// (bool or uint8 (H, W), non-zero = an object) keeps it everywhere outside the objects.
    /// Returns the completed depth, float32 (H, W) metres, and with `confidence=True` a tuple
    /// (depth, confidence).
    #[pyo3(signature = (rgb, depth, K, depth_scale = 0.001, keep_raw = None, keep_raw_outside = None, confidence = false))]
    #[allow(non_snake_case, clippy::too_many_arguments)]
    fn complete<'py>(
        &self,
        py: Python<'py>,
        rgb: &Bound<'py, PyAny>,
        depth: &Bound<'py, PyAny>,
        K: &Bound<'py, PyAny>,
        depth_scale: f32,
        keep_raw: Option<f32>,
        keep_raw_outside: Option<&Bound<'py, PyAny>>,
        confidence: bool,
    ) -> PyResult<Bound<'py, PyAny>> {
        let (rgb, w, h) = rgb_values(rgb)?;
        let depth = depth_values(depth, depth_scale, (w, h))?;
        let k = intrinsics(K)?;
        if let Some(m) = keep_raw
            && !(m.is_finite() && m >= 0.0)
        {
            return Err(PyValueError::new_err(format!("keep_raw must be a non-negative number of metres, got {m}")));
        }
        let mask = keep_raw_outside.map(|m| mask_values(m, (w, h))).transpose()?;
        let options = CompleteOptions { keep_raw, keep_raw_outside_mask: mask.is_some(), ..self.inner.options };
        let done = py
            .detach(|| self.inner.complete_with(&rgb, &depth, mask.as_deref(), w, h, k, &options))
            .map_err(py_error)?;
        let d = matrix(py, done.depth, h, w)?.into_any();
        if confidence {
            let c = matrix(py, done.confidence, h, w)?.into_any();
            return Ok((d, c).into_pyobject(py)?.into_any());
        }
        Ok(d)
    }

    /// [`Completer.complete`] for a list of `(rgb, depth, K)` frames (of any sizes), with the
    /// same options for all; returns a list of results in order.
    #[pyo3(signature = (frames, depth_scale = 0.001, keep_raw = None, confidence = false))]
    fn complete_batch<'py>(
        &self,
        py: Python<'py>,
        frames: &Bound<'py, PyList>,
        depth_scale: f32,
        keep_raw: Option<f32>,
        confidence: bool,
    ) -> PyResult<Bound<'py, PyList>> {
        let out = PyList::empty(py);
        for (i, frame) in frames.iter().enumerate() {
            let (rgb, depth, k): (Bound<'py, PyAny>, Bound<'py, PyAny>, Bound<'py, PyAny>) = frame
                .extract()
                .map_err(|_| PyValueError::new_err(format!("frames[{i}] must be a tuple (rgb, depth, K)")))?;
            let done = self
                .complete(py, &rgb, &depth, &k, depth_scale, keep_raw, None, confidence)
                .map_err(|e| PyErr::from_type(e.get_type(py), format!("frames[{i}]: {}", e.value(py))))?;
            out.append(done)?;
        }
        Ok(out)
    }

    /// The depth back-projected: `depth` float32 (H, W) metres (0, NaN or negative = none),
    /// `K` at its resolution → float32 (N, 3), camera frame, metres, row-major pixel order.
    #[allow(non_snake_case)]
    fn point_cloud<'py>(
        &self,
        py: Python<'py>,
        depth: &Bound<'py, PyAny>,
        K: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyArray2<f32>>> {
        let (a, dtype, shape) = array("depth", depth)?;
        let [h, w] = shape[..] else {
            return Err(PyValueError::new_err(format!("depth must have shape (H, W), got {shape:?}")));
        };
        if dtype != "float32" {
            return Err(PyValueError::new_err(format!("depth must be float32 metres, got dtype {dtype}")));
        }
        let z = values::<f32>(&a)?;
        let k = intrinsics(K)?;
        let cloud = py
            .detach(|| geom::back_project_depth(&z, w, h, &k, None))
            .map_err(|e| PyValueError::new_err(e.to_string()))?;
        let n = cloud.points.len();
        matrix(py, cloud.points.into_iter().flatten().collect(), n, 3)
    }

    /// The checkpoint folder (or exported file) the model was loaded from.
    #[getter]
    fn checkpoint(&self) -> PathBuf {
        self.checkpoint.clone()
    }

    /// The device the model runs on, in words (for `auto`, with the reason of its choice).
    #[getter]
    fn device(&self) -> String {
        self.device.clone()
    }

    /// The network's input size `(width, height)`: frames are resized to it and back.
    #[getter]
    fn input_size(&self) -> (usize, usize) {
        let p = self.inner.preprocess();
        (p.width, p.height)
    }

    fn __repr__(&self) -> String {
        format!("gaa_tso.Completer({:?}, device: {})", self.checkpoint.display().to_string(), self.device)
    }
}

/// `keep_raw_outside`: bool or uint8 (H, W), non-zero = an object pixel.
fn mask_values(x: &Bound<'_, PyAny>, (w, h): (usize, usize)) -> PyResult<Vec<bool>> {
    let (a, dtype, shape) = array("keep_raw_outside", x)?;
    if shape != [h, w] {
        return Err(PyValueError::new_err(format!(
            "keep_raw_outside must have the RGB frame's shape ({h}, {w}), got {shape:?}"
        )));
    }
    match dtype.as_str() {
        "bool" => values::<bool>(&a),
        "uint8" => Ok(values::<u8>(&a)?.into_iter().map(|v| v != 0).collect()),
        other => Err(PyValueError::new_err(format!("keep_raw_outside must be bool or uint8, got dtype {other}"))),
    }
}

#[pymodule]
fn gaa_tso(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Completer>()?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
