//! `preprocess`, `preprocess_jpeg` and `decode_jpeg`: argument checks, then uss_core with the GIL released.

use half::f16;
use numpy::ndarray::ArrayView3;
use numpy::{Element, IntoPyArray, PyArray3, PyArray4, PyReadonlyArray3, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyList, PyTuple};
use uss_core::{CoreError, OutputElement, Preprocess, Resample};

use crate::convert::{describe, dtype_name, output, readonly, size_pair, three_floats};
use crate::errors::{detached, guarded, to_py_err};

const FRAME: &str = "uint8 RGB frame of shape (H, W, 3)";

/// Resize `frames` to `size`, normalise with `mean`/`std` and write [v, 3, h, w] into `out` or a new array.
#[pyfunction]
#[pyo3(signature = (frames, size, mean, std, *, out=None, dtype=None, antialias=true))]
pub fn preprocess<'py>(
    py: Python<'py>,
    frames: &Bound<'py, PyAny>,
    size: &Bound<'py, PyAny>,
    mean: &Bound<'py, PyAny>,
    std: &Bound<'py, PyAny>,
    out: Option<&Bound<'py, PyAny>>,
    dtype: Option<&Bound<'py, PyAny>>,
    antialias: bool,
) -> PyResult<Bound<'py, PyAny>> {
    let recipe = recipe(size, mean, std, antialias)?;
    let items = sequence(
        frames,
        "frames",
        "a sequence of uint8 RGB frames (H, W, 3), one per view",
    )?;
    let borrows = items
        .iter()
        .enumerate()
        .map(|(i, f)| readonly::<u8, _>(f, &format!("frames[{i}]"), FRAME))
        .collect::<Result<Vec<PyReadonlyArray3<'py, u8>>, _>>()
        .map_err(to_py_err)?;
    let views: Vec<ArrayView3<'_, u8>> = borrows.iter().map(|b| b.as_array()).collect();
    run(py, "preprocess", &recipe, Input::Frames(&views), out, dtype)
}

/// Decode `jpegs` and preprocess them as `preprocess` does, in one pass per view.
#[pyfunction]
#[pyo3(signature = (jpegs, size, mean, std, *, out=None, dtype=None, antialias=true))]
pub fn preprocess_jpeg<'py>(
    py: Python<'py>,
    jpegs: &Bound<'py, PyAny>,
    size: &Bound<'py, PyAny>,
    mean: &Bound<'py, PyAny>,
    std: &Bound<'py, PyAny>,
    out: Option<&Bound<'py, PyAny>>,
    dtype: Option<&Bound<'py, PyAny>>,
    antialias: bool,
) -> PyResult<Bound<'py, PyAny>> {
    let recipe = recipe(size, mean, std, antialias)?;
    let items = sequence(
        jpegs,
        "jpegs",
        "a sequence of JPEG bytes objects, one per view",
    )?;
    let bytes = items
        .iter()
        .enumerate()
        .map(|(i, b)| jpeg_bytes(b, &format!("jpegs[{i}]")))
        .collect::<Result<Vec<_>, _>>()
        .map_err(to_py_err)?;
    // bytes objects are immutable, so their buffers stay valid and unchanged without the GIL.
    let data: Vec<&[u8]> = bytes.iter().map(|b| b.as_bytes()).collect();
    run(
        py,
        "preprocess_jpeg",
        &recipe,
        Input::Jpegs(&data),
        out,
        dtype,
    )
}

/// Decode one JPEG into a new uint8 RGB array [H, W, 3].
#[pyfunction]
pub fn decode_jpeg<'py>(
    py: Python<'py>,
    data: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyArray3<u8>>> {
    let bytes = jpeg_bytes(data, "data").map_err(to_py_err)?;
    let data = bytes.as_bytes();
    let pixels = detached(py, "decode_jpeg", || uss_core::decode_jpeg(data))?;
    Ok(pixels.into_pyarray(py))
}

fn recipe(
    size: &Bound<'_, PyAny>,
    mean: &Bound<'_, PyAny>,
    std: &Bound<'_, PyAny>,
    antialias: bool,
) -> PyResult<Preprocess> {
    guarded("preprocess", || {
        let size = size_pair(size, "size")?;
        let mean = three_floats(mean, "mean", "three floats (R, G, B) on the [0, 1] scale")?;
        let std = three_floats(std, "std", "three floats (R, G, B) > 0 on the [0, 1] scale")?;
        let resample = if antialias {
            Resample::Antialiased
        } else {
            Resample::Interpolated
        };
        Preprocess::new(size, mean, std, resample)
    })
}

/// The items of a list or tuple (or the views of a 4-D array); a lone array is refused, since
/// iterating a single frame would silently yield its rows.
fn sequence<'py>(
    obj: &Bound<'py, PyAny>,
    arg: &str,
    expected: &str,
) -> PyResult<Vec<Bound<'py, PyAny>>> {
    if let Ok(list) = obj.cast::<PyList>() {
        return Ok(list.iter().collect());
    }
    if let Ok(tuple) = obj.cast::<PyTuple>() {
        return Ok(tuple.iter().collect());
    }
    if let Ok(array) = obj.cast::<numpy::PyUntypedArray>() {
        if array.ndim() == 4 {
            return obj.try_iter()?.collect();
        }
        let hint = format!("{expected} (wrap a single frame in a list)");
        return Err(to_py_err(CoreError::value(arg, describe(obj), hint)));
    }
    Err(to_py_err(CoreError::type_error(
        arg,
        describe(obj),
        expected,
    )))
}

fn jpeg_bytes<'py>(obj: &Bound<'py, PyAny>, arg: &str) -> Result<Bound<'py, PyBytes>, CoreError> {
    obj.cast::<PyBytes>().cloned().map_err(|_| {
        CoreError::type_error(
            arg,
            describe(obj),
            "bytes holding a JPEG stream (wrap a bytearray or memoryview in bytes())",
        )
    })
}

/// What to preprocess: decoded frames or JPEG streams, one per view.
#[derive(Clone, Copy)]
enum Input<'a> {
    Frames(&'a [ArrayView3<'a, u8>]),
    Jpegs(&'a [&'a [u8]]),
}

impl Input<'_> {
    fn views(&self) -> usize {
        match self {
            Input::Frames(f) => f.len(),
            Input::Jpegs(j) => j.len(),
        }
    }

    fn run<T: OutputElement>(&self, recipe: &Preprocess, out: &mut [T]) -> uss_core::Result<()> {
        match self {
            Input::Frames(frames) => recipe.run_frames(frames, out),
            Input::Jpegs(jpegs) => recipe.run_jpegs(jpegs, out),
        }
    }
}

/// Resolve the output dtype (`dtype`, else `out`'s, else float32) and buffer, then run the kernel.
fn run<'py>(
    py: Python<'py>,
    what: &str,
    recipe: &Preprocess,
    input: Input<'_>,
    out: Option<&Bound<'py, PyAny>>,
    dtype: Option<&Bound<'py, PyAny>>,
) -> PyResult<Bound<'py, PyAny>> {
    let requested = dtype
        .map(|d| dtype_name(d, "dtype", &["float32", "float16"]))
        .transpose()
        .map_err(to_py_err)?;
    let out_dtype = out
        .and_then(|o| o.cast::<numpy::PyUntypedArray>().ok())
        .map(|a| a.dtype().to_string());
    let name = match (requested, out_dtype.as_deref()) {
        (Some(r), Some(o)) if r != o => {
            let got = out.map(describe).unwrap_or_default();
            return Err(to_py_err(CoreError::type_error(
                "out",
                got,
                format!("a {r} array, as dtype={r} asks"),
            )));
        }
        (Some(r), _) => r,
        (None, Some("float16")) => "float16",
        _ => "float32",
    };
    match name {
        "float16" => write::<f16>(py, what, recipe, input, out),
        _ => write::<f32>(py, what, recipe, input, out),
    }
}

fn write<'py, T: Element + OutputElement>(
    py: Python<'py>,
    what: &str,
    recipe: &Preprocess,
    input: Input<'_>,
    out: Option<&Bound<'py, PyAny>>,
) -> PyResult<Bound<'py, PyAny>> {
    let shape = recipe.output_shape(input.views());
    let target = match out {
        Some(o) => o.clone(),
        None => PyArray4::<T>::zeros(py, shape, false).into_any(),
    };
    let mut borrow = output::<T, numpy::Ix4>(&target, &shape).map_err(to_py_err)?;
    let slice = borrow.as_slice_mut().map_err(|_| {
        to_py_err(CoreError::value(
            "out",
            describe(&target),
            "a C-contiguous array",
        ))
    })?;
    detached(py, what, || input.run(recipe, slice))?;
    drop(borrow);
    Ok(target)
}
