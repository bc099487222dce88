//! Array conversions shared by all bindings: numpy views in, owned numpy arrays out.
//!
//! Inputs are borrowed read-only views (no copy when already `float64` C-contiguous); outputs are
//! moved into numpy without a second copy (`from_owned_array` / `into_pyarray`).

use nalgebra::Matrix4;
use numpy::{PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::prelude::*;

use crate::errors::InputError;

/// Borrow an (N, 3) float64 array as a flat row-major slice of length 3N; `what` names it in errors.
pub fn points_slice<'a>(arr: &'a PyReadonlyArray2<'_, f64>, what: &str) -> PyResult<&'a [f64]> {
    let shape = arr.shape();
    if shape[1] != 3 {
        return Err(InputError::new_err(format!(
            "{what}: expected an (N, 3) float64 array of points in mm, got shape {shape:?}"
        )));
    }
    // `as_slice` also accepts Fortran-ordered arrays, whose memory is not row-major.
    let c_order = if arr.is_c_contiguous() { arr.as_slice().ok() } else { None };
    c_order.ok_or_else(|| {
        InputError::new_err(format!(
            "{what}: expected a C-contiguous (N, 3) float64 array (np.ascontiguousarray)"
        ))
    })
}

/// Read a 4x4 homogeneous transform; `what` names it (e.g. `T_table_laser`) in errors.
pub fn transform(arr: &PyReadonlyArray2<'_, f64>, what: &str) -> PyResult<Matrix4<f64>> {
    let shape = arr.shape();
    if shape != [4, 4] {
        return Err(InputError::new_err(format!(
            "{what}: expected a 4x4 float64 homogeneous transform, got shape {shape:?}"
        )));
    }
    let view = arr.as_array();
    let m = Matrix4::from_fn(|r, c| view[[r, c]]);
    cvrepair::frames::validate_rigid(&m, what).map_err(crate::errors::to_py)?;
    Ok(m)
}
