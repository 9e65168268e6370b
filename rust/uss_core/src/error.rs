//! The one error type of `uss_core`.
//!
//! Every variant names the offending argument, what it got and what was expected, so the binding can
//! turn it into a Python exception without adding context. The binding maps the variants to exception
//! types in one place (`uss_py/src/errors.rs`).

use std::fmt;

/// An error reported by a `uss_core` function; never a panic.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum CoreError {
    /// An argument has a wrong shape, size or value (Python: `ValueError`).
    Value {
        arg: String,
        got: String,
        expected: String,
    },
    /// An argument has a wrong element type or kind (Python: `TypeError`).
    Type {
        arg: String,
        got: String,
        expected: String,
    },
    /// A JPEG stream could not be decoded (Python: `ValueError`).
    Decode { arg: String, message: String },
}

impl CoreError {
    pub fn value(
        arg: impl Into<String>,
        got: impl Into<String>,
        expected: impl Into<String>,
    ) -> Self {
        CoreError::Value {
            arg: arg.into(),
            got: got.into(),
            expected: expected.into(),
        }
    }

    pub fn type_error(
        arg: impl Into<String>,
        got: impl Into<String>,
        expected: impl Into<String>,
    ) -> Self {
        CoreError::Type {
            arg: arg.into(),
            got: got.into(),
            expected: expected.into(),
        }
    }

    pub fn decode(arg: impl Into<String>, message: impl Into<String>) -> Self {
        CoreError::Decode {
            arg: arg.into(),
            message: message.into(),
        }
    }
}

impl fmt::Display for CoreError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            CoreError::Value { arg, got, expected } | CoreError::Type { arg, got, expected } => {
                write!(f, "{arg}: got {got}, expected {expected}")
            }
            CoreError::Decode { arg, message } => {
                write!(f, "{arg}: not a decodable JPEG ({message})")
            }
        }
    }
}

impl std::error::Error for CoreError {}

pub type Result<T> = std::result::Result<T, CoreError>;

/// Check that `value` is finite, naming `arg` in the error.
pub(crate) fn ensure_finite(arg: &str, value: f64) -> Result<()> {
    if value.is_finite() {
        Ok(())
    } else {
        Err(CoreError::value(arg, format!("{value}"), "a finite number"))
    }
}

/// Format a shape as numpy prints it, for error messages.
pub fn shape_str(shape: &[usize]) -> String {
    match shape {
        [one] => format!("({one},)"),
        _ => format!(
            "({})",
            shape
                .iter()
                .map(|d| d.to_string())
                .collect::<Vec<_>>()
                .join(", ")
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn messages_name_argument_got_and_expected() {
        let e = CoreError::value("boxes", "shape (3, 5)", "shape (k, 4)");
        assert_eq!(
            e.to_string(),
            "boxes: got shape (3, 5), expected shape (k, 4)"
        );
        assert_eq!(shape_str(&[4]), "(4,)");
        assert_eq!(shape_str(&[2, 3]), "(2, 3)");
        assert!(ensure_finite("dt", f64::NAN)
            .unwrap_err()
            .to_string()
            .starts_with("dt: got NaN"));
    }
}
