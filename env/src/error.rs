//! Errors of the simulator library.

/// What went wrong, and where.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Error {
    /// A parameter is out of its valid range; `field` is its dotted path.
    #[error("invalid parameter `{field}`: {reason}")]
    InvalidParameter {
        /// Dotted path of the field, e.g. `mechanism.body.mass`.
        field: String,
        /// Why the value was rejected.
        reason: String,
    },
    /// An input array has the wrong length.
    #[error("`{field}` has {got} entries, expected {expected}")]
    Shape {
        /// Name of the input.
        field: String,
        /// Entries received.
        got: usize,
        /// Entries expected.
        expected: usize,
    },
    /// An environment has ended (or was never reset) and must be reset before stepping.
    #[error("environment {index} needs a reset before it can step")]
    NeedsReset {
        /// Index of the environment in its batch.
        index: usize,
    },
    /// An input value is NaN or infinite.
    #[error("`{field}[{index}]` is not finite ({value})")]
    NotFinite {
        /// Name of the input.
        field: String,
        /// Index of the offending entry.
        index: usize,
        /// The value received.
        value: f64,
    },
    /// Snapshot bytes could not be written or read (e.g. another robot's snapshot).
    #[error("snapshot: {0}")]
    Snapshot(String),
    /// The call was abandoned (its cancellation flag was set); nothing changed.
    #[error("the call was cancelled before it finished; the batch is as it was before it")]
    Cancelled,
}

/// Result with the library's [`Error`].
pub type Result<T> = std::result::Result<T, Error>;

/// Validation helpers: each names the field it rejects.
///
/// Fields are named by anything `Display`: a literal, or a [`check::Field`] path that is
/// written out only when a check fails, so that validating allocates nothing (a reset with
/// randomisation on builds and validates a new robot inside a step).
pub(crate) mod check {
    use std::fmt::{self, Display};

    use super::{Error, Result};

    /// The field `parent.name`, formatted only when an error names it.
    #[derive(Clone, Copy)]
    pub struct Field<'a>(pub &'a dyn Display, pub &'static str);

    impl Display for Field<'_> {
        fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
            write!(f, "{}.{}", self.0, self.1)
        }
    }

    /// A number as an error shows it: plain in [1e-3, 1e5), in exponent form outside
    /// (`1e300` rather than its 301 digits; the README keeps echoed input short).
    #[derive(Clone, Copy)]
    pub struct Number(pub f64);

    impl Display for Number {
        fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
            let magnitude = self.0.abs();
            if magnitude == 0.0 || !magnitude.is_finite() || (1e-3..1e5).contains(&magnitude) {
                write!(f, "{}", self.0)
            } else {
                write!(f, "{:e}", self.0)
            }
        }
    }

    fn invalid(field: impl Display, reason: String) -> Error {
        Error::InvalidParameter {
            field: field.to_string(),
            reason,
        }
    }

    /// `value` is finite.
    pub fn finite(field: impl Display, value: f64) -> Result<()> {
        if value.is_finite() {
            Ok(())
        } else {
            Err(invalid(
                field,
                format!("must be finite, got {}", Number(value)),
            ))
        }
    }

    /// `value` is finite and `> 0`.
    pub fn positive(field: impl Display + Copy, value: f64) -> Result<()> {
        finite(field, value)?;
        if value > 0.0 {
            Ok(())
        } else {
            Err(invalid(
                field,
                format!("must be > 0, got {}", Number(value)),
            ))
        }
    }

    /// `value` is finite and `>= 0`.
    pub fn non_negative(field: impl Display + Copy, value: f64) -> Result<()> {
        finite(field, value)?;
        if value >= 0.0 {
            Ok(())
        } else {
            Err(invalid(
                field,
                format!("must be >= 0, got {}", Number(value)),
            ))
        }
    }

    /// `lo <= value <= hi`.
    pub fn within(field: impl Display + Copy, value: f64, lo: f64, hi: f64) -> Result<()> {
        finite(field, value)?;
        if (lo..=hi).contains(&value) {
            Ok(())
        } else {
            Err(invalid(
                field,
                format!(
                    "must be in [{}, {}], got {}",
                    Number(lo),
                    Number(hi),
                    Number(value)
                ),
            ))
        }
    }

    /// `value >= lo` (a bound another parameter sets, e.g. `mu_s >= mu_c`).
    pub fn at_least(field: impl Display + Copy, value: f64, lo: f64) -> Result<()> {
        finite(field, value)?;
        if value >= lo {
            Ok(())
        } else {
            Err(invalid(
                field,
                format!("must be >= {}, got {}", Number(lo), Number(value)),
            ))
        }
    }

    /// `range[0] <= range[1]`, both finite.
    pub fn ordered(field: impl Display + Copy, range: [f64; 2]) -> Result<()> {
        finite(field, range[0])?;
        finite(field, range[1])?;
        if range[0] <= range[1] {
            Ok(())
        } else {
            Err(invalid(
                field,
                format!(
                    "lower bound {} exceeds upper bound {}",
                    Number(range[0]),
                    Number(range[1])
                ),
            ))
        }
    }
}
