//! Conversions shared by all bindings: numpy views in, owned numpy arrays out, JSON parameters.
//!
//! Inputs are borrowed read-only views (no copy when already `float64` C-contiguous); outputs are
//! moved into numpy without a second copy (`into_pyarray`). Every refusal is an `InputError`
//! naming the argument (`what`) and what was expected.

use std::borrow::Cow;

use nalgebra::Matrix4;
use numpy::ndarray::{Array2, Dimension};
use numpy::{Element, IntoPyArray, PyArray2, PyReadonlyArray, PyReadonlyArray2, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::prelude::*;
use serde::de::DeserializeOwned;

use crate::errors::{CvRepairError, InputError};

/// Borrow a C-contiguous array's data (row-major); `what` names it in errors.
pub fn contiguous<'a, T: Element, D: Dimension>(arr: &'a PyReadonlyArray<'_, T, D>, what: &str) -> PyResult<&'a [T]> {
    // `as_slice` also accepts Fortran-ordered arrays, whose memory is not row-major; refuse them
    // rather than read the data transposed.
    let c_order = if arr.is_c_contiguous() { arr.as_slice().ok() } else { None };
    c_order.ok_or_else(|| InputError::new_err(format!("{what}: expected a C-contiguous array (np.ascontiguousarray)")))
}

/// Row-major data of any array: a view when C-contiguous, else one copy in logical order.
pub fn row_major<'a, T: Element + Copy>(arr: &'a PyReadonlyArrayDyn<'_, T>) -> Cow<'a, [T]> {
    match contiguous(arr, "") {
        Ok(s) => Cow::Borrowed(s),
        Err(_) => Cow::Owned(arr.as_array().iter().copied().collect()),
    }
}

fn check_points_shape(arr: &PyReadonlyArray2<'_, f64>, what: &str) -> PyResult<()> {
    let shape = arr.shape();
    if shape[1] != 3 {
        return Err(InputError::new_err(format!(
            "{what}: expected an (N, 3) float64 array of points in mm, got shape {shape:?}"
        )));
    }
    Ok(())
}

/// Borrow an (N, 3) float64 array as a flat row-major slice of length 3N; `what` names it in errors.
pub fn points_slice<'a>(arr: &'a PyReadonlyArray2<'_, f64>, what: &str) -> PyResult<&'a [f64]> {
    check_points_shape(arr, what)?;
    contiguous(arr, what)
        .map_err(|_| InputError::new_err(format!("{what}: expected a C-contiguous (N, 3) float64 array (np.ascontiguousarray)")))
}

/// Borrow a C-contiguous (N, 3) float64 array as rows of `[f64; 3]`.
pub fn point_rows<'a>(arr: &'a PyReadonlyArray2<'_, f64>, what: &str) -> PyResult<&'a [[f64; 3]]> {
    Ok(points_slice(arr, what)?.as_chunks::<3>().0)
}

/// Copy an (N, 3) float64 array of any memory layout into rows of `[f64; 3]`.
pub fn points_owned(arr: &PyReadonlyArray2<'_, f64>, what: &str) -> PyResult<Vec<[f64; 3]>> {
    check_points_shape(arr, what)?;
    Ok(arr.as_array().rows().into_iter().map(|r| [r[0], r[1], r[2]]).collect())
}

/// Three numbers (a vector or a point) from a list or array of length 3.
pub fn vec3(values: &[f64], what: &str) -> PyResult<[f64; 3]> {
    <[f64; 3]>::try_from(values).map_err(|_| InputError::new_err(format!("{what}: expected 3 numbers, got {}", values.len())))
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

/// Move a row-major vector into a new `(rows, cols)` numpy array.
pub fn array2<'py, T: Element>(py: Python<'py>, v: Vec<T>, (rows, cols): (usize, usize)) -> PyResult<Bound<'py, PyArray2<T>>> {
    Array2::from_shape_vec((rows, cols), v)
        .map(|a| a.into_pyarray(py))
        .map_err(|e| CvRepairError::new_err(format!("internal shape error: {e}")))
}

/// Points (mm) as a new (N, 3) float64 array.
pub fn points_out<'py>(py: Python<'py>, v: Vec<[f64; 3]>) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let n = v.len();
    array2(py, v.into_flattened(), (n, 3))
}

/// A 4x4 transform as a new float64 array.
pub fn mat4_out<'py>(py: Python<'py>, m: &Matrix4<f64>) -> Bound<'py, PyArray2<f64>> {
    Array2::from_shape_fn((4, 4), |(r, c)| m[(r, c)]).into_pyarray(py)
}

/// A stage's parameters from their TOML section as JSON; `what` names the section in errors.
pub fn parse_params<T: DeserializeOwned>(json: &str, what: &str) -> PyResult<T> {
    serde_json::from_str(json).map_err(|e| InputError::new_err(format!("{what}: {e}")))
}
