//! The one error type of the core crate.
//!
//! Every fallible public function returns [`Result<T>`]. Variants mirror the Python exception
//! hierarchy (`cvrepair_rs.CvRepairError` and its subclasses) so the bindings map them one to one;
//! each message names the argument or field at fault and what was expected.

/// Errors raised by the cvrepair core. Messages are complete sentences meant for the user.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Error {
    /// An argument had the wrong shape, a non-finite value, or was out of its valid range.
    #[error("{0}")]
    Input(String),
    /// A calibration (conic, cylinder, misalignment, laser pose) could not be estimated.
    #[error("{0}")]
    Calibration(String),
    /// A registration (ICP, point-to-mesh) failed or was not trustworthy.
    #[error("{0}")]
    Registration(String),
    /// Tool-path generation, collision checking or feed scheduling failed.
    #[error("{0}")]
    Planning(String),
    /// A mesh or other geometry was unusable (no faces, degenerate faces, not closed...).
    #[error("{0}")]
    Geometry(String),
}

/// Shorthand used throughout the crate.
pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    /// Build an [`Error::Input`] from anything printable.
    pub fn input(msg: impl Into<String>) -> Self {
        Error::Input(msg.into())
    }
}

/// Check that every value is finite; `what` names the argument in the error.
pub fn ensure_finite(values: &[f64], what: &str) -> Result<()> {
    match values.iter().position(|v| !v.is_finite()) {
        None => Ok(()),
        Some(i) => Err(Error::Input(format!(
            "{what}: value {} at flat index {i} is not finite; expected finite numbers",
            values[i]
        ))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ensure_finite_names_the_argument_and_index() {
        let err = ensure_finite(&[1.0, f64::NAN], "points").unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains("points") && msg.contains("index 1"), "{msg}");
        assert!(ensure_finite(&[0.0, -3.5], "points").is_ok());
    }
}
