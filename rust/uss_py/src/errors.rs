//! The one place where uss_core errors and Rust panics become Python exceptions.
//!
//! `CoreError::Value` and `CoreError::Decode` raise `ValueError`, `CoreError::Type` raises `TypeError`.
//! A panic (a bug, never bad input) is caught before it can unwind into Python and raises
//! `RuntimeError` naming the function, instead of pyo3's `PanicException`, which derives from
//! `BaseException` and slips past a server's `except Exception`.

use std::panic::{catch_unwind, AssertUnwindSafe};

use pyo3::exceptions::{PyRuntimeError, PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::Python;
use uss_core::CoreError;

pub fn to_py_err(err: CoreError) -> PyErr {
    match err {
        CoreError::Type { .. } => PyTypeError::new_err(err.to_string()),
        CoreError::Value { .. } | CoreError::Decode { .. } => {
            PyValueError::new_err(err.to_string())
        }
    }
}

fn panic_message(what: &str, payload: Box<dyn std::any::Any + Send>) -> PyErr {
    let detail = payload
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| payload.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "unknown panic".into());
    PyRuntimeError::new_err(format!(
        "internal error in uss_serve._core.{what}: {detail} (please report this bug)"
    ))
}

/// Run `f` with the GIL held, turning its error or panic into a Python exception.
pub fn guarded<T>(what: &str, f: impl FnOnce() -> Result<T, CoreError>) -> PyResult<T> {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(result) => result.map_err(to_py_err),
        Err(payload) => Err(panic_message(what, payload)),
    }
}

/// Run `f` with the GIL released (other Python threads run meanwhile), as `guarded` does otherwise.
pub fn detached<T, F>(py: Python<'_>, what: &str, f: F) -> PyResult<T>
where
    T: Send,
    F: FnOnce() -> Result<T, CoreError> + Send,
{
    match py.detach(|| catch_unwind(AssertUnwindSafe(f))) {
        Ok(result) => result.map_err(to_py_err),
        Err(payload) => Err(panic_message(what, payload)),
    }
}
