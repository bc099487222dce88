//! Hand-eye stage bindings (`cvrepair::handeye`): the solve from detected hole centres and the
//! marker file's arrays, and the rigid fits and covariance it is built on. Frames: hole centres
//! in the part-fixed frame S0, markers in the robot frame, transforms `T_robot_table`; mm, rad.
//! Parameters cross as the JSON of `HandEyeParams`, the solve's result as handeye.json's JSON.

use nalgebra::{Matrix3, Matrix4};
use numpy::ndarray::{Array1, Array2};
use numpy::{IntoPyArray, PyReadonlyArray1, PyReadonlyArray2, PyReadonlyArray3, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use cvrepair::handeye::{self, HandEyeParams, HoleCentre, HoleView, MarkerTable, PoseErrors};

use crate::errors::{run_detached, InputError};

fn rows3(arr: &PyReadonlyArray2<'_, f64>, what: &str) -> PyResult<Vec<[f64; 3]>> {
    if arr.shape()[1] != 3 {
        return Err(InputError::new_err(format!("{what}: expected an (n, 3) float64 array, got shape {:?}", arr.shape())));
    }
    Ok(arr.as_array().rows().into_iter().map(|r| [r[0], r[1], r[2]]).collect())
}

fn mats3(arr: &PyReadonlyArray3<'_, f64>, what: &str) -> PyResult<Vec<Matrix3<f64>>> {
    let s = arr.shape();
    if s[1] != 3 || s[2] != 3 {
        return Err(InputError::new_err(format!("{what}: expected an (n, 3, 3) float64 array, got shape {s:?}")));
    }
    let a = arr.as_array();
    Ok((0..s[0]).map(|i| Matrix3::from_fn(|r, c| a[[i, r, c]])).collect())
}

fn mats4(arr: &PyReadonlyArray3<'_, f64>, what: &str, rigid: bool) -> PyResult<Vec<Matrix4<f64>>> {
    let s = arr.shape();
    if s[1] != 4 || s[2] != 4 {
        return Err(InputError::new_err(format!("{what}: expected an (n, 4, 4) float64 array, got shape {s:?}")));
    }
    let a = arr.as_array();
    let out: Vec<Matrix4<f64>> = (0..s[0]).map(|i| Matrix4::from_fn(|r, c| a[[i, r, c]])).collect();
    if rigid {
        for (i, m) in out.iter().enumerate() {
            cvrepair::frames::validate_rigid(m, &format!("{what}[{i}]")).map_err(crate::errors::to_py)?;
        }
    }
    Ok(out)
}

fn plain4(arr: &PyReadonlyArray2<'_, f64>, what: &str) -> PyResult<Matrix4<f64>> {
    if arr.shape() != [4, 4] {
        return Err(InputError::new_err(format!("{what}: expected a 4x4 float64 array, got shape {:?}", arr.shape())));
    }
    let a = arr.as_array();
    Ok(Matrix4::from_fn(|r, c| a[[r, c]]))
}

fn params_from(json: &str) -> PyResult<HandEyeParams> {
    serde_json::from_str(json).map_err(|e| InputError::new_err(format!("handeye params: {e}")))
}

fn mat_array<'py>(py: Python<'py>, m: &Matrix4<f64>) -> Bound<'py, numpy::PyArray2<f64>> {
    Array2::from_shape_fn((4, 4), |(r, c)| m[(r, c)]).into_pyarray(py)
}

/// T_robot_table from the accepted holes (`centres_s0` (k, 3) S0 mm, `centre_cov_s0` (k, 3, 3)
/// mm^2) and the marker file (`ids` (n,), `c_robot` (n, 3) robot mm, `theta` (n,) rad) given the
/// stage pose `T_table_stage` the scan was reconstructed with; `params_json`: `HandEyeParams`;
/// `marker_file` names the markers in messages. With `T_table_stage_std`, `T_table_laser` (K, 4, 4),
/// `T_table_laser_std` (K, 4, 4), `hole_theta_scan` (k,) rad and `hole_station` (k,), the
/// calibration's pose errors are added to the reported covariance. Returns handeye.json's
/// transform part as JSON; refusals raise `CalibrationError` with `.reason` / `.fields_json`.
#[pyfunction]
#[pyo3(signature = (centres_s0, centre_cov_s0, ids, c_robot, theta, T_table_stage, params_json, marker_file,
                    T_table_stage_std=None, T_table_laser=None, T_table_laser_std=None, hole_theta_scan=None, hole_station=None))]
#[allow(clippy::too_many_arguments, non_snake_case)]
fn handeye_solve(
    py: Python<'_>,
    centres_s0: PyReadonlyArray2<'_, f64>,
    centre_cov_s0: PyReadonlyArray3<'_, f64>,
    ids: PyReadonlyArray1<'_, i64>,
    c_robot: PyReadonlyArray2<'_, f64>,
    theta: PyReadonlyArray1<'_, f64>,
    T_table_stage: PyReadonlyArray2<'_, f64>,
    params_json: &str,
    marker_file: &str,
    T_table_stage_std: Option<PyReadonlyArray2<'_, f64>>,
    T_table_laser: Option<PyReadonlyArray3<'_, f64>>,
    T_table_laser_std: Option<PyReadonlyArray3<'_, f64>>,
    hole_theta_scan: Option<PyReadonlyArray1<'_, f64>>,
    hole_station: Option<PyReadonlyArray1<'_, i64>>,
) -> PyResult<String> {
    let centres = rows3(&centres_s0, "centres_s0")?;
    let covs = mats3(&centre_cov_s0, "centre_cov_s0")?;
    if covs.len() != centres.len() {
        return Err(InputError::new_err(format!("centre_cov_s0: {} covariances for {} holes", covs.len(), centres.len())));
    }
    let holes: Vec<HoleCentre> = centres.iter().zip(&covs).map(|(c, v)| HoleCentre { centre_s0: *c, cov_s0: *v }).collect();
    let markers = MarkerTable {
        ids: ids.as_array().to_vec(),
        c_robot: rows3(&c_robot, "c_robot")?,
        theta: theta.as_array().to_vec(),
        file: marker_file.to_string(),
    };
    if markers.ids.len() != markers.c_robot.len() || markers.theta.len() != markers.c_robot.len() {
        return Err(InputError::new_err(format!(
            "markers: {} ids, {} positions, {} angles; expected one of each per marker",
            markers.ids.len(),
            markers.c_robot.len(),
            markers.theta.len()
        )));
    }
    let t_ts = crate::convert::transform(&T_table_stage, "T_table_stage")?;
    let params = params_from(params_json)?;
    let poses = match (T_table_stage_std, T_table_laser, T_table_laser_std, hole_theta_scan, hole_station) {
        (Some(ts_std), Some(tl), Some(tl_std), Some(th), Some(st)) => {
            let pe = PoseErrors {
                t_table_stage: t_ts,
                t_table_stage_std: plain4(&ts_std, "T_table_stage_std")?,
                t_table_laser: mats4(&tl, "T_table_laser", true)?,
                t_table_laser_std: mats4(&tl_std, "T_table_laser_std", false)?,
            };
            let (th, st) = (th.as_array().to_vec(), st.as_array().to_vec());
            if th.len() != holes.len() || st.len() != holes.len() || pe.t_table_laser.len() != pe.t_table_laser_std.len() {
                return Err(InputError::new_err("hole_theta_scan / hole_station: one per hole, and one T_table_laser_std per station"));
            }
            let views: Vec<HoleView> =
                th.iter().zip(&st).map(|(&t, &s)| HoleView { theta_scan: t, station: s.max(0) as usize }).collect();
            Some((pe, views))
        }
        (None, None, None, None, None) => None,
        _ => return Err(InputError::new_err("handeye_solve: give all of the pose-error arguments or none")),
    };
    let fit = run_detached(py, "handeye_solve", || {
        handeye::solve(&holes, &markers, &t_ts, &params, poses.as_ref().map(|(p, v)| (p, v.as_slice()))).map_err(Into::into)
    })?;
    serde_json::to_string(&fit).map_err(|e| crate::errors::CvRepairError::new_err(format!("handeye result: {e}")))
}

/// Refuse fewer than 3 markers or collinear ones (`c_robot` (n, 3) mm); `what` names them.
#[pyfunction]
fn handeye_check_markers(c_robot: PyReadonlyArray2<'_, f64>, what: &str, collinear_ratio: f64) -> PyResult<()> {
    let c = rows3(&c_robot, "c_robot")?;
    handeye::check_marker_geometry(&c, what, collinear_ratio).map_err(|e| crate::errors::to_py(e.into()))
}

/// Umeyama / Kabsch `dst ~ R src + t` with optional weights `w` (n,); returns 4x4 `T_dst_src`.
#[pyfunction]
#[pyo3(signature = (src, dst, w=None))]
fn handeye_umeyama<'py>(
    py: Python<'py>,
    src: PyReadonlyArray2<'py, f64>,
    dst: PyReadonlyArray2<'py, f64>,
    w: Option<PyReadonlyArray1<'py, f64>>,
) -> PyResult<Bound<'py, numpy::PyArray2<f64>>> {
    let (s, d) = (rows3(&src, "src")?, rows3(&dst, "dst")?);
    let w = w.map(|w| w.as_array().to_vec());
    if s.len() != d.len() || w.as_ref().is_some_and(|w| w.len() != s.len()) || s.is_empty() {
        return Err(InputError::new_err(format!("umeyama: {} source, {} target points; expected equal, non-zero counts", s.len(), d.len())));
    }
    Ok(mat_array(py, &handeye::umeyama(&s, &d, w.as_deref())))
}

/// Generalised least-squares rigid fit with per-pair information matrices `info` (n, 3, 3)
/// from `t0` (4x4, default Umeyama); returns 4x4 `T_dst_src`.
#[pyfunction]
#[pyo3(signature = (src, dst, info, t0=None))]
fn handeye_weighted_rigid<'py>(
    py: Python<'py>,
    src: PyReadonlyArray2<'py, f64>,
    dst: PyReadonlyArray2<'py, f64>,
    info: PyReadonlyArray3<'py, f64>,
    t0: Option<PyReadonlyArray2<'py, f64>>,
) -> PyResult<Bound<'py, numpy::PyArray2<f64>>> {
    let (s, d, w) = (rows3(&src, "src")?, rows3(&dst, "dst")?, mats3(&info, "W")?);
    let t0 = t0.map(|t| plain4(&t, "T0")).transpose()?;
    let t = run_detached(py, "weighted_rigid", || handeye::weighted_rigid(&s, &d, &w, t0.as_ref()).map_err(Into::into))?;
    Ok(mat_array(py, &t))
}

/// Robust rigid fit (Huber IRLS, outlier rejection; `cov` (n, 3, 3) for generalised least
/// squares); returns a dict `T`, `inliers`, `residuals`, `weights`, `sigma`.
#[pyfunction]
#[pyo3(signature = (src, dst, params_json, cov=None))]
fn handeye_robust_rigid_fit<'py>(
    py: Python<'py>,
    src: PyReadonlyArray2<'py, f64>,
    dst: PyReadonlyArray2<'py, f64>,
    params_json: &str,
    cov: Option<PyReadonlyArray3<'py, f64>>,
) -> PyResult<Bound<'py, PyDict>> {
    let (s, d) = (rows3(&src, "src")?, rows3(&dst, "dst")?);
    let cov = cov.map(|c| mats3(&c, "cov")).transpose()?;
    let params = params_from(params_json)?;
    let fit = run_detached(py, "robust_rigid_fit", || handeye::robust_rigid_fit(&s, &d, &params, cov.as_deref()).map_err(Into::into))?;
    let out = PyDict::new(py);
    out.set_item("T", mat_array(py, &fit.t))?;
    out.set_item("inliers", Array1::from(fit.inliers).into_pyarray(py))?;
    out.set_item("residuals", Array1::from(fit.residuals).into_pyarray(py))?;
    out.set_item("weights", Array1::from(fit.weights).into_pyarray(py))?;
    out.set_item("sigma", fit.sigma)?;
    Ok(out)
}

/// Sandwich covariance of a rigid fit at `T` (6x6: rotation vector in `dst`'s frame, rad;
/// translation, mm); returns a dict `cov`, `cov_predicted`, `chi2_reduced` (None when
/// `3 n - 6 <= 0`), `dof`.
#[pyfunction]
#[pyo3(signature = (src, dst, T, cov, fit_info=None))]
#[allow(non_snake_case)]
fn handeye_rigid_fit_covariance<'py>(
    py: Python<'py>,
    src: PyReadonlyArray2<'py, f64>,
    dst: PyReadonlyArray2<'py, f64>,
    T: PyReadonlyArray2<'py, f64>,
    cov: PyReadonlyArray3<'py, f64>,
    fit_info: Option<PyReadonlyArray3<'py, f64>>,
) -> PyResult<Bound<'py, PyDict>> {
    let (s, d, c) = (rows3(&src, "src")?, rows3(&dst, "dst")?, mats3(&cov, "cov")?);
    let info = fit_info.map(|f| mats3(&f, "fit_info")).transpose()?;
    if s.len() != d.len() || c.len() != s.len() || info.as_ref().is_some_and(|i| i.len() != s.len()) {
        return Err(InputError::new_err("rigid_fit_covariance: src, dst, cov (and fit_info) need one entry per point pair"));
    }
    let t = plain4(&T, "T")?;
    let f = handeye::rigid_fit_covariance(&s, &d, &t, &c, info.as_deref());
    let six = |m: &nalgebra::Matrix6<f64>| Array2::from_shape_fn((6, 6), |(r, k)| m[(r, k)]).into_pyarray(py);
    let out = PyDict::new(py);
    out.set_item("cov", six(&f.cov))?;
    out.set_item("cov_predicted", six(&f.cov_predicted))?;
    out.set_item("chi2_reduced", f.chi2_reduced)?;
    out.set_item("dof", f.dof)?;
    Ok(out)
}

/// handeye.json's uncertainty figures of `T` from the fit's 6x6 covariance (robot frame) and
/// the leave-one-out refits `loo_T` (k, 4, 4); returns their JSON.
#[pyfunction]
#[allow(non_snake_case)]
fn handeye_transform_uncertainty(T: PyReadonlyArray2<'_, f64>, cov_6: PyReadonlyArray2<'_, f64>, loo_T: PyReadonlyArray3<'_, f64>) -> PyResult<String> {
    let t = plain4(&T, "T_robot_table")?;
    if cov_6.shape() != [6, 6] {
        return Err(InputError::new_err(format!("cov_6: expected 6x6, got shape {:?}", cov_6.shape())));
    }
    let a = cov_6.as_array();
    let c = nalgebra::Matrix6::from_fn(|r, k| a[[r, k]]);
    let loo = mats4(&loo_T, "loo_T", false)?;
    let u = handeye::transform_uncertainty(&t, &c, &loo);
    serde_json::to_string(&u).map_err(|e| crate::errors::CvRepairError::new_err(format!("uncertainty: {e}")))
}

/// Rotation vector (rad) of a 3x3 rotation `R` (log map).
#[pyfunction]
#[allow(non_snake_case)]
fn handeye_rotation_vector<'py>(py: Python<'py>, R: PyReadonlyArray2<'py, f64>) -> PyResult<Bound<'py, numpy::PyArray1<f64>>> {
    if R.shape() != [3, 3] {
        return Err(InputError::new_err(format!("R: expected 3x3, got shape {:?}", R.shape())));
    }
    let a = R.as_array();
    let r = Matrix3::from_fn(|i, j| a[[i, j]]);
    Ok(handeye::rotation_vector(&r).to_vec().into_pyarray(py))
}

/// Marker holes in a reconstructed scan (`cvrepair::handeye::detect_holes`): `points` (N, 3)
/// S0 mm, `profile` and `index` (N,) the samples' provenance, `rays` (N, 3) unit laser-ray
/// directions toward the scanner in S0 (for `entry_labels`) or None; `params_json`:
/// `HandEyeParams`; `depth_noise_mm`, `lateral_jitter_mm`: the scan's noise (std, mm). Returns
/// the detection (`holes`, `cylinder`, `thresholds`) as JSON; refusals raise `InputError` /
/// `CalibrationError` with `.reason` / `.fields_json`.
#[pyfunction]
#[pyo3(signature = (points, profile, index, params_json, depth_noise_mm, lateral_jitter_mm, rays=None))]
fn handeye_detect_holes(
    py: Python<'_>,
    points: PyReadonlyArray2<'_, f64>,
    profile: PyReadonlyArray1<'_, i64>,
    index: PyReadonlyArray1<'_, i64>,
    params_json: &str,
    depth_noise_mm: f64,
    lateral_jitter_mm: f64,
    rays: Option<PyReadonlyArray2<'_, f64>>,
) -> PyResult<String> {
    fn xyz<'a>(a: &'a PyReadonlyArray2<'_, f64>, what: &str) -> PyResult<&'a [[f64; 3]]> {
        if a.shape()[1] != 3 {
            return Err(InputError::new_err(format!("{what}: expected an (n, 3) float64 array, got shape {:?}", a.shape())));
        }
        let flat = a.as_slice().map_err(|_| InputError::new_err(format!("{what}: expected a C-contiguous array")))?;
        Ok(flat.as_chunks::<3>().0)
    }
    let pts = xyz(&points, "points")?;
    let ray_arr = rays.as_ref().map(|r| xyz(r, "rays")).transpose()?;
    let prof = profile.as_slice().map_err(|_| InputError::new_err("profile: expected a C-contiguous int64 array"))?;
    let idx = index.as_slice().map_err(|_| InputError::new_err("index: expected a C-contiguous int64 array"))?;
    let params = params_from(params_json)?;
    let noise = handeye::ScanNoise { depth_noise_mm, lateral_jitter_mm };
    let det = run_detached(py, "handeye_detect_holes", || {
        let cloud = handeye::HoleCloud { points: pts, profile: prof, index: idx, rays: ray_arr };
        handeye::detect_holes(&cloud, &params, &noise).map_err(Into::into)
    })?;
    serde_json::to_string(&det).map_err(|e| crate::errors::CvRepairError::new_err(format!("detect_holes result: {e}")))
}

/// Register this domain's functions on the module.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(handeye_solve, m)?)?;
    m.add_function(wrap_pyfunction!(handeye_detect_holes, m)?)?;
    m.add_function(wrap_pyfunction!(handeye_check_markers, m)?)?;
    m.add_function(wrap_pyfunction!(handeye_umeyama, m)?)?;
    m.add_function(wrap_pyfunction!(handeye_weighted_rigid, m)?)?;
    m.add_function(wrap_pyfunction!(handeye_robust_rigid_fit, m)?)?;
    m.add_function(wrap_pyfunction!(handeye_rigid_fit_covariance, m)?)?;
    m.add_function(wrap_pyfunction!(handeye_transform_uncertainty, m)?)?;
    m.add_function(wrap_pyfunction!(handeye_rotation_vector, m)?)?;
    Ok(())
}
