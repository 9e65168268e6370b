//! Argument conversion: Python objects -> checked numpy borrows and plain values.
//!
//! Each helper names the argument in its error and says what it got (type, dtype, shape) and what it
//! expected, so the kernels only ever see well-typed views.

use numpy::{
    dtype, Element, PyArray, PyArrayDescr, PyArrayDescrMethods, PyArrayMethods, PyReadonlyArray,
    PyReadwriteArray, PyUntypedArray, PyUntypedArrayMethods,
};
use pyo3::prelude::*;
use pyo3::types::{PyString, PyTuple};
use uss_core::error::shape_str;
use uss_core::CoreError;

/// "a float32 array of shape (2, 3)" or "an object of type list", for error messages.
pub fn describe(obj: &Bound<'_, PyAny>) -> String {
    if let Ok(array) = obj.cast::<PyUntypedArray>() {
        format!(
            "a {} array of shape {}",
            array.dtype(),
            shape_str(array.shape())
        )
    } else {
        let name = obj
            .get_type()
            .name()
            .map(|n| n.to_string())
            .unwrap_or_else(|_| "?".into());
        format!("an object of type {name}")
    }
}

/// Whether `obj` is a numpy array of element type `T`.
pub fn has_dtype<T: Element>(obj: &Bound<'_, PyAny>) -> bool {
    obj.cast::<PyUntypedArray>()
        .is_ok_and(|a| a.dtype().is_equiv_to(&dtype::<T>(obj.py())))
}

/// Check `obj` is a numpy array of element `T` and dimension `D`; `expected` describes it in errors.
pub fn typed_array<'a, 'py, T: Element, D: numpy::ndarray::Dimension>(
    obj: &'a Bound<'py, PyAny>,
    arg: &str,
    expected: &str,
) -> Result<&'a Bound<'py, PyArray<T, D>>, CoreError> {
    let Ok(untyped) = obj.cast::<PyUntypedArray>() else {
        return Err(CoreError::type_error(
            arg,
            describe(obj),
            format!("a numpy {expected}"),
        ));
    };
    if !has_dtype::<T>(obj) {
        return Err(CoreError::type_error(arg, describe(obj), expected));
    }
    if D::NDIM.is_some_and(|n| n != untyped.ndim()) {
        return Err(CoreError::value(arg, describe(obj), expected));
    }
    obj.cast::<PyArray<T, D>>()
        .map_err(|_| CoreError::value(arg, describe(obj), expected))
}

/// A read borrow of `obj` as a numpy array of element `T` and dimension `D`.
pub fn readonly<'py, T: Element, D: numpy::ndarray::Dimension>(
    obj: &Bound<'py, PyAny>,
    arg: &str,
    expected: &str,
) -> Result<PyReadonlyArray<'py, T, D>, CoreError> {
    typed_array::<T, D>(obj, arg, expected)?
        .try_readonly()
        .map_err(|e| {
            CoreError::value(
                arg,
                format!("an array that cannot be read now ({e})"),
                expected,
            )
        })
}

/// A write borrow of `out`: right dtype, exactly `shape`, C-contiguous and writeable.
pub fn output<'py, T: Element, D: numpy::ndarray::Dimension>(
    out: &Bound<'py, PyAny>,
    shape: &[usize],
) -> Result<PyReadwriteArray<'py, T, D>, CoreError> {
    let expected = format!(
        "a C-contiguous, writeable {} array of shape {}",
        dtype::<T>(out.py()),
        shape_str(shape)
    );
    let array = typed_array::<T, D>(out, "out", &expected)?;
    if array.shape() != shape {
        return Err(CoreError::value("out", describe(out), expected));
    }
    if !array.is_c_contiguous() {
        return Err(CoreError::value(
            "out",
            format!("{} that is not C-contiguous", describe(out)),
            expected,
        ));
    }
    array.try_readwrite().map_err(|e| {
        let why = match e {
            numpy::BorrowError::NotWriteable => "that is read-only",
            _ => "that overlaps an input or is in use",
        };
        CoreError::value("out", format!("{} {why}", describe(out)), expected)
    })
}

/// `int` or `(int, int)`: a (height, width) pair of positive sizes.
pub fn size_pair(obj: &Bound<'_, PyAny>, arg: &str) -> Result<(usize, usize), CoreError> {
    let expected = "an int or a (height, width) tuple of ints";
    if let Ok(side) = obj.extract::<i64>() {
        let side = positive(side, arg)?;
        return Ok((side, side));
    }
    if let Ok(tuple) = obj.cast::<PyTuple>() {
        if let Ok((h, w)) = tuple.extract::<(i64, i64)>() {
            return Ok((positive(h, arg)?, positive(w, arg)?));
        }
    }
    Err(CoreError::type_error(arg, describe_value(obj), expected))
}

fn positive(value: i64, arg: &str) -> Result<usize, CoreError> {
    usize::try_from(value)
        .ok()
        .filter(|&v| v > 0)
        .ok_or_else(|| CoreError::value(arg, value.to_string(), "sizes >= 1"))
}

/// Three floats from any sequence (list, tuple, numpy array).
pub fn three_floats(
    obj: &Bound<'_, PyAny>,
    arg: &str,
    expected: &str,
) -> Result<[f64; 3], CoreError> {
    if obj.is_instance_of::<PyString>() {
        return Err(CoreError::type_error(arg, describe_value(obj), expected));
    }
    let values: Vec<f64> = obj
        .extract()
        .map_err(|_| CoreError::type_error(arg, describe_value(obj), expected))?;
    values
        .try_into()
        .map_err(|v: Vec<f64>| CoreError::value(arg, format!("{} values", v.len()), expected))
}

/// `repr(obj)` for small values, else its type.
pub fn describe_value(obj: &Bound<'_, PyAny>) -> String {
    if obj.cast::<PyUntypedArray>().is_ok() {
        return describe(obj);
    }
    match obj.repr() {
        Ok(r) if r.to_string().len() <= 80 => r.to_string(),
        _ => describe(obj),
    }
}

/// A dtype argument ("float32", np.float16, np.dtype(...)) resolved to one of the supported names.
pub fn dtype_name(
    obj: &Bound<'_, PyAny>,
    arg: &str,
    supported: &[&str],
) -> Result<&'static str, CoreError> {
    let expected = format!("one of {}", supported.join(", "));
    let name = PyArrayDescr::new(obj.py(), obj)
        .ok()
        .and_then(|d| d.getattr("name").ok().map(|n| n.to_string()));
    match name.as_deref() {
        Some("float32") if supported.contains(&"float32") => Ok("float32"),
        Some("float16") if supported.contains(&"float16") => Ok("float16"),
        _ => Err(CoreError::value(arg, describe_value(obj), expected)),
    }
}
