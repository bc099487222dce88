//! (bindings under construction)
use pyo3::prelude::*;

/// Register this domain's functions on the module.
pub fn register(_m: &Bound<'_, PyModule>) -> PyResult<()> {
    Ok(())
}
