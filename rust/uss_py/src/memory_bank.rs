//! `MemoryBank`: uss_core's ring buffer behind a lock, with a zero-copy numpy view of its storage.
//!
//! Locking: the lock is only ever taken with the GIL released around real work (push, anchor, reset)
//! or for a few instructions with the GIL held (properties, ages, valid, the storage pointer); no path
//! holds the lock while waiting for the GIL, so threads of a server pool cannot deadlock on it.

use std::sync::{Mutex, MutexGuard};

use half::f16;
use numpy::ndarray::{ArrayView, ArrayView4, Dimension, IxDyn};
use numpy::{
    Element, IntoPyArray, PyArray, PyArrayDyn, PyArrayMethods, PyReadonlyArray, PyUntypedArray,
    PyUntypedArrayMethods,
};
use pyo3::prelude::*;
use uss_core::memory_bank::BankElement;
use uss_core::{CoreError, MemoryBank, Tokens};

use crate::convert::{dtype_name, has_dtype, readonly};
use crate::errors::{detached, guarded, to_py_err};

enum Bank {
    F32(MemoryBank<f32>),
    F16(MemoryBank<f16>),
}

/// Runs `$body` with `$b` bound to the typed bank, whatever its storage dtype.
macro_rules! with_bank {
    ($bank:expr, $b:ident => $body:expr) => {
        match $bank {
            Bank::F32($b) => $body,
            Bank::F16($b) => $body,
        }
    };
}

/// A per-session memory bank of `views` x (`length` + 1) slots x `tokens` x `channels`.
#[pyclass(frozen, name = "MemoryBank", module = "uss_serve._core")]
pub struct PyMemoryBank {
    bank: Mutex<Bank>,
}

/// A float32 or float16 read borrow of a tokens argument, kept alive across the GIL release.
enum TokenBorrow<'py, D: Dimension> {
    F32(PyReadonlyArray<'py, f32, D>),
    F16(PyReadonlyArray<'py, f16, D>),
}

impl<'py, D: Dimension> TokenBorrow<'py, D> {
    fn new(obj: &Bound<'py, PyAny>, arg: &str, expected: &str) -> Result<Self, CoreError> {
        if has_dtype::<f16>(obj) {
            Ok(TokenBorrow::F16(readonly(obj, arg, expected)?))
        } else {
            Ok(TokenBorrow::F32(readonly(obj, arg, expected)?))
        }
    }

    fn view(&self) -> Tokens<'_, D> {
        match self {
            TokenBorrow::F32(a) => Tokens::F32(a.as_array()),
            TokenBorrow::F16(a) => Tokens::F16(a.as_array()),
        }
    }
}

impl PyMemoryBank {
    fn lock(&self) -> MutexGuard<'_, Bank> {
        // The core never panics while mutating; if a bug ever did, the bank's state is still whole.
        self.bank.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn dims(&self) -> [usize; 4] {
        with_bank!(&*self.lock(), b => b.shape())
    }

    /// Zero-copy numpy view [v, s, p, c] (or [1, v, s, p, c]) of the storage, read-only.
    fn view<'py, T: BankElement + Element>(
        slf: &Bound<'py, Self>,
        bank: &MemoryBank<T>,
        batched: bool,
    ) -> PyResult<Bound<'py, PyAny>> {
        let flat = ArrayView4::from_shape(bank.shape(), bank.storage()).map_err(|e| {
            to_py_err(CoreError::value(
                "storage",
                e.to_string(),
                "a [v, s, p, c] buffer",
            ))
        })?;
        let view: ArrayView<'_, T, IxDyn> = if batched {
            flat.insert_axis(numpy::ndarray::Axis(0)).into_dyn()
        } else {
            flat.into_dyn()
        };
        // SAFETY: the storage Vec is allocated once in MemoryBank::new and never reallocated (push, anchor
        // and reset write in place), and the array holds a reference to `slf`, which owns it.
        let array: Bound<'py, PyArrayDyn<T>> =
            unsafe { PyArray::borrow_from_array(&view, slf.clone().into_any()) };
        // Read-only for Python: only push/set_anchor/reset may change a bank's contents.
        let readonly = array
            .try_readwrite()
            .map_err(|e| to_py_err(CoreError::value("storage", e.to_string(), "a fresh view")))?
            .make_nonwriteable();
        Ok(readonly.as_any().clone())
    }
}

#[pymethods]
impl PyMemoryBank {
    #[new]
    #[pyo3(signature = (views, length, tokens, channels, dtype=None))]
    fn new(
        py: Python<'_>,
        views: i64,
        length: i64,
        tokens: i64,
        channels: i64,
        dtype: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<Self> {
        // Negative sizes get a range message naming the argument rather than pyo3's bare OverflowError.
        let size = |name: &str, v: i64, min: u8| {
            usize::try_from(v).map_err(|_| {
                to_py_err(CoreError::value(
                    name,
                    v.to_string(),
                    format!("an integer >= {min}"),
                ))
            })
        };
        let (views, length) = (size("views", views, 1)?, size("length", length, 0)?);
        let (tokens, channels) = (size("tokens", tokens, 1)?, size("channels", channels, 1)?);
        let name = match dtype {
            Some(d) => dtype_name(d, "dtype", &["float32", "float16"]).map_err(to_py_err)?,
            None => "float32",
        };
        let bank = detached(py, "MemoryBank", || {
            Ok(match name {
                "float16" => Bank::F16(MemoryBank::new(views, length, tokens, channels)?),
                _ => Bank::F32(MemoryBank::new(views, length, tokens, channels)?),
            })
        })?;
        Ok(PyMemoryBank {
            bank: Mutex::new(bank),
        })
    }

    /// Write one frame of all views [v, p, c] over the oldest ring slot.
    fn push(&self, py: Python<'_>, frame_tokens: &Bound<'_, PyAny>) -> PyResult<()> {
        let [v, _, p, c] = self.dims();
        let expected = format!(
            "a float32 or float16 array of shape ({v}, {p}, {c}) = (views, tokens, channels)"
        );
        let frame = TokenBorrow::<numpy::Ix3>::new(frame_tokens, "frame_tokens", &expected)
            .map_err(to_py_err)?;
        let frame = frame.view();
        detached(
            py,
            "MemoryBank.push",
            || with_bank!(&mut *self.lock(), b => b.push(frame)),
        )
    }

    /// Store the anchor: [p, c] (copied into every view) or [v, p, c].
    fn set_anchor(&self, py: Python<'_>, anchor: &Bound<'_, PyAny>) -> PyResult<()> {
        let [v, _, p, c] = self.dims();
        let expected = format!("a float32 or float16 array of shape ({p}, {c}) or ({v}, {p}, {c})");
        let ndim = anchor
            .cast::<PyUntypedArray>()
            .map(|a| a.ndim())
            .unwrap_or(0);
        if ndim == 2 {
            let a =
                TokenBorrow::<numpy::Ix2>::new(anchor, "anchor", &expected).map_err(to_py_err)?;
            let a = a.view();
            detached(
                py,
                "MemoryBank.set_anchor",
                || with_bank!(&mut *self.lock(), b => b.set_anchor_shared(a)),
            )
        } else {
            let a =
                TokenBorrow::<numpy::Ix3>::new(anchor, "anchor", &expected).map_err(to_py_err)?;
            let a = a.view();
            detached(
                py,
                "MemoryBank.set_anchor",
                || with_bank!(&mut *self.lock(), b => b.set_anchor(a)),
            )
        }
    }

    /// Mark the anchor slot invalid.
    fn clear_anchor(&self) -> PyResult<()> {
        guarded("MemoryBank.clear_anchor", || {
            with_bank!(&mut *self.lock(), b => b.clear_anchor());
            Ok(())
        })
    }

    /// Forget all frames and the anchor and zero the storage.
    fn reset(&self, py: Python<'_>) -> PyResult<()> {
        detached(py, "MemoryBank.reset", || {
            with_bank!(&mut *self.lock(), b => b.reset());
            Ok(())
        })
    }

    /// Zero-copy, read-only view of the storage [v, s, p, c]; [1, v, s, p, c] when `batched`.
    #[pyo3(signature = (batched=false))]
    fn storage<'py>(slf: &Bound<'py, Self>, batched: bool) -> PyResult<Bound<'py, PyAny>> {
        let this = slf.get();
        let guard = this.lock();
        with_bank!(&*guard, b => Self::view(slf, b, batched))
    }

    /// Per-slot ages in frames, float32 [s] ([1, s] when `batched`).
    #[pyo3(signature = (batched=false))]
    fn ages<'py>(&self, py: Python<'py>, batched: bool) -> PyResult<Bound<'py, PyAny>> {
        let ages = with_bank!(&*self.lock(), b => {
            let mut ages = vec![0f32; b.slots()];
            b.ages_into(&mut ages);
            ages
        });
        batch_axis(ages.into_pyarray(py).into_any(), batched)
    }

    /// Per-slot validity, bool [s] ([1, s] when `batched`).
    #[pyo3(signature = (batched=false))]
    fn valid<'py>(&self, py: Python<'py>, batched: bool) -> PyResult<Bound<'py, PyAny>> {
        let valid = with_bank!(&*self.lock(), b => {
            let mut valid = vec![false; b.slots()];
            b.valid_into(&mut valid);
            valid
        });
        batch_axis(valid.into_pyarray(py).into_any(), batched)
    }

    #[getter]
    fn views(&self) -> usize {
        self.dims()[0]
    }
    #[getter]
    fn length(&self) -> usize {
        self.dims()[1] - 1
    }
    #[getter]
    fn slots(&self) -> usize {
        self.dims()[1]
    }
    #[getter]
    fn tokens(&self) -> usize {
        self.dims()[2]
    }
    #[getter]
    fn channels(&self) -> usize {
        self.dims()[3]
    }
    /// (v, s, p, c) of `storage()`.
    #[getter]
    fn shape(&self) -> (usize, usize, usize, usize) {
        let [v, s, p, c] = self.dims();
        (v, s, p, c)
    }
    #[getter]
    fn dtype(&self) -> &'static str {
        match &*self.lock() {
            Bank::F32(_) => f32::DTYPE,
            Bank::F16(_) => f16::DTYPE,
        }
    }
    #[getter]
    fn frames_pushed(&self) -> u64 {
        with_bank!(&*self.lock(), b => b.frames_pushed())
    }
    #[getter]
    fn filled(&self) -> usize {
        with_bank!(&*self.lock(), b => b.filled())
    }
    #[getter]
    fn has_anchor(&self) -> bool {
        with_bank!(&*self.lock(), b => b.has_anchor())
    }

    fn __repr__(&self) -> String {
        let [v, s, p, c] = self.dims();
        format!(
            "MemoryBank(views={v}, length={}, tokens={p}, channels={c}, dtype={:?}, frames_pushed={}, has_anchor={})",
            s - 1,
            self.dtype(),
            self.frames_pushed(),
            if self.has_anchor() { "True" } else { "False" },
        )
    }
}

fn batch_axis(array: Bound<'_, PyAny>, batched: bool) -> PyResult<Bound<'_, PyAny>> {
    if batched {
        array.get_item(array.py().None()) // array[None]: a view with a leading axis, no copy
    } else {
        Ok(array)
    }
}
