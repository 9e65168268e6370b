//! `uss_serve._core`: the thin pyo3 binding of uss_core.
//!
//! Each function converts and checks its arguments (errors name the argument, what it got and what it
//! expected), releases the GIL around real work, and maps uss_core's one error type to Python
//! exceptions in `errors.rs`. The documented Python API is `uss_serve/_core.pyi`.

// Python-facing functions take one Rust argument per Python argument of the documented signature.
#![allow(clippy::too_many_arguments)]

mod convert;
mod errors;
mod memory_bank;
mod preprocess;
mod roi_align;
mod velocity;

use pyo3::prelude::*;

use crate::errors::{guarded, to_py_err};

/// Set the number of threads the kernels may use (default 1: the calling thread only).
#[pyfunction]
fn set_num_threads(n: i64) -> PyResult<()> {
    let n = usize::try_from(n).map_err(|_| {
        to_py_err(uss_core::CoreError::value(
            "n",
            n.to_string(),
            format!("an integer in [1, {}]", uss_core::threads::MAX_THREADS),
        ))
    })?;
    guarded("set_num_threads", || uss_core::set_num_threads(n))
}

/// The number of threads the kernels may use.
#[pyfunction]
fn get_num_threads() -> usize {
    uss_core::num_threads()
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add_function(wrap_pyfunction!(preprocess::preprocess, m)?)?;
    m.add_function(wrap_pyfunction!(preprocess::preprocess_jpeg, m)?)?;
    m.add_function(wrap_pyfunction!(preprocess::decode_jpeg, m)?)?;
    m.add_function(wrap_pyfunction!(roi_align::roi_align, m)?)?;
    m.add_function(wrap_pyfunction!(velocity::waypoints_to_velocity, m)?)?;
    m.add_function(wrap_pyfunction!(set_num_threads, m)?)?;
    m.add_function(wrap_pyfunction!(get_num_threads, m)?)?;
    m.add("MemoryBank", m.py().get_type::<memory_bank::PyMemoryBank>())?;
    Ok(())
}
