//! `roi_align`: argument checks, then uss_core's torchvision-exact kernel with the GIL released.

use numpy::ndarray::ArrayView2;
use numpy::{PyArray4, PyArrayMethods};
use pyo3::prelude::*;
use uss_core::{CoreError, RoiAlign};

use crate::convert::{has_dtype, readonly, size_pair};
use crate::errors::{detached, guarded, to_py_err};

const BOXES: &str =
    "a float32 (or float64) array of shape (k, 4): (x1, y1, x2, y2) in input pixels";

/// RoIAlign of token-major `tokens` [p, c] over `grid` (h, w) inside `boxes` [k, 4] -> [k, c, ph, pw].
#[pyfunction]
#[pyo3(signature = (tokens, grid, boxes, output_size, spatial_scale=1.0, sampling_ratio=-1, aligned=false))]
pub fn roi_align<'py>(
    py: Python<'py>,
    tokens: &Bound<'py, PyAny>,
    grid: &Bound<'py, PyAny>,
    boxes: &Bound<'py, PyAny>,
    output_size: &Bound<'py, PyAny>,
    spatial_scale: f64,
    sampling_ratio: i64,
    aligned: bool,
) -> PyResult<Bound<'py, PyArray4<f32>>> {
    let (op, grid) = guarded("roi_align", || {
        let grid = size_pair(grid, "grid")?;
        let output_size = size_pair(output_size, "output_size")?;
        Ok((
            RoiAlign::new(output_size, spatial_scale, sampling_ratio, aligned)?,
            grid,
        ))
    })?;
    let tokens = readonly::<f32, numpy::Ix2>(
        tokens,
        "tokens",
        "a float32 array of shape (p, c), token-major",
    )
    .map_err(to_py_err)?;
    // float64 boxes are rounded to float32 first, as torchvision needs boxes in the input's dtype.
    let (boxes_f32, converted);
    let box_view: ArrayView2<'_, f32> = if has_dtype::<f64>(boxes) {
        let b64 = readonly::<f64, numpy::Ix2>(boxes, "boxes", BOXES).map_err(to_py_err)?;
        converted = b64.as_array().mapv(|v| v as f32);
        converted.view()
    } else {
        boxes_f32 = readonly::<f32, numpy::Ix2>(boxes, "boxes", BOXES).map_err(to_py_err)?;
        boxes_f32.as_array()
    };
    let tokens_view = tokens.as_array();
    let shape = op.output_shape(box_view.nrows(), tokens_view.ncols());
    let out = PyArray4::<f32>::zeros(py, shape, false);
    {
        let mut borrow = out.readwrite();
        let slice = borrow.as_slice_mut().map_err(|_| {
            to_py_err(CoreError::value(
                "out",
                "a non-contiguous array",
                "a fresh C-contiguous array",
            ))
        })?;
        detached(py, "roi_align", || {
            op.run(tokens_view, grid, box_view, slice)
        })?;
    }
    Ok(out)
}
