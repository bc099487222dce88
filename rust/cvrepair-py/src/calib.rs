//! Calibration bindings: circle / ellipse fits (single and batched over profiles), the KCR bound
//! and the joint rotation-axis / cylinder estimator.
//!
//! Units and frames are those of the inputs (profile points in the laser plane, mm; angles rad;
//! poses `T_stage_laser` 4x4 mapping laser to stage coordinates). Arrays are borrowed (float64,
//! C-contiguous; the Python wrappers in `cvrepair_rs.calibrate` make sure of it), the GIL is
//! released for the work, and results are moved into numpy.

use cvrepair::conic::{self, CircleMethod, EllipseOptions, FitOptions, Robust};
use cvrepair::cylinder::{self, CylinderModel, Freedom, JointOptions, Profiles};
use nalgebra::Matrix4;
use numpy::ndarray::{Array1, Array2, Array3};
use numpy::{IntoPyArray, PyReadonlyArray1, PyReadonlyArray2, PyReadonlyArray3, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::convert::contiguous;
use crate::errors::{run_detached, InputError};
fn options(robust: &str, max_iter: usize, min_points: usize) -> PyResult<FitOptions> {
    let robust = Robust::parse(robust).map_err(crate::errors::to_py)?;
    Ok(FitOptions { robust, max_iter, min_points })
}

/// Fit one circle to 2-D points `x`, `y` (mm). `method`: kasa, pratt, taubin, hyper or
/// geometric; `robust`: none, huber or tukey. Returns a dict with `center` (2,), `radius`,
/// `std` (3,) of (x_c, y_c, r), `rms`, `sigma`, `inliers` (N,) bool, `n_inliers`.
#[pyfunction]
#[pyo3(signature = (x, y, method="geometric", robust="none", max_iter=50, min_points=5))]
fn fit_circle<'py>(
    py: Python<'py>,
    x: PyReadonlyArray1<'py, f64>,
    y: PyReadonlyArray1<'py, f64>,
    method: &str,
    robust: &str,
    max_iter: usize,
    min_points: usize,
) -> PyResult<Bound<'py, PyDict>> {
    let method = CircleMethod::parse(method).map_err(crate::errors::to_py)?;
    let opts = options(robust, max_iter, min_points)?;
    let (xs, ys) = (contiguous(&x, "x")?, contiguous(&y, "y")?);
    let fit = run_detached(py, "fit_circle", || conic::fit_circle(xs, ys, method, &opts))?;
    let d = PyDict::new(py);
    d.set_item("center", fit.center.to_vec().into_pyarray(py))?;
    d.set_item("radius", fit.radius)?;
    d.set_item("std", fit.std.to_vec().into_pyarray(py))?;
    d.set_item("rms", fit.rms)?;
    d.set_item("sigma", fit.sigma)?;
    d.set_item("inliers", fit.inliers.into_pyarray(py))?;
    d.set_item("n_inliers", fit.n_inliers)?;
    Ok(d)
}

/// Fit one ellipse to 2-D points (mm): Halir-Flusser direct fit, geometric refinement if
/// `geometric`, semi-minor axis fixed to `fixed_minor` if given. Returns `center`, `semi_major`,
/// `semi_minor`, `angle` (rad, major axis from +x), `std` (5,), `rms`, `sigma`, `inliers`.
#[pyfunction]
#[pyo3(signature = (x, y, fixed_minor=None, geometric=true, robust="none", max_iter=50, min_points=6))]
#[allow(clippy::too_many_arguments)]
fn fit_ellipse<'py>(
    py: Python<'py>,
    x: PyReadonlyArray1<'py, f64>,
    y: PyReadonlyArray1<'py, f64>,
    fixed_minor: Option<f64>,
    geometric: bool,
    robust: &str,
    max_iter: usize,
    min_points: usize,
) -> PyResult<Bound<'py, PyDict>> {
    let opts = EllipseOptions { fit: options(robust, max_iter, min_points)?, fixed_minor, geometric };
    let (xs, ys) = (contiguous(&x, "x")?, contiguous(&y, "y")?);
    let fit = run_detached(py, "fit_ellipse", || conic::fit_ellipse(xs, ys, &opts))?;
    let d = PyDict::new(py);
    d.set_item("center", fit.center.to_vec().into_pyarray(py))?;
    d.set_item("semi_major", fit.semi_major)?;
    d.set_item("semi_minor", fit.semi_minor)?;
    d.set_item("angle", fit.angle)?;
    d.set_item("std", fit.std.to_vec().into_pyarray(py))?;
    d.set_item("rms", fit.rms)?;
    d.set_item("sigma", fit.sigma)?;
    d.set_item("inliers", fit.inliers.into_pyarray(py))?;
    d.set_item("n_inliers", fit.n_inliers)?;
    Ok(d)
}

fn grid<'a>(
    x: &'a PyReadonlyArray2<'_, f64>,
    y: &'a PyReadonlyArray2<'_, f64>,
) -> PyResult<(&'a [f64], &'a [f64], usize, usize)> {
    if x.shape() != y.shape() {
        return Err(InputError::new_err(format!(
            "batched fit: x has shape {:?} but z has {:?}; expected the same (M, P)",
            x.shape(),
            y.shape()
        )));
    }
    let (m, p) = (x.shape()[0], x.shape()[1]);
    Ok((contiguous(x, "x")?, contiguous(y, "z")?, m, p))
}

/// Package batched row results: `ok` (M,) bool, `inliers` (M, P) bool, `rms`, `sigma`,
/// `n_inliers` (M,), `errors` [(row, message)] for rows that could not be fitted (their numeric
/// entries are 0, never NaN).
fn batch_common<'py, T>(
    py: Python<'py>,
    rows: &[conic::RowFit<T>],
    p: usize,
    stats: impl Fn(&T) -> (f64, f64, usize),
) -> PyResult<Bound<'py, PyDict>> {
    let m = rows.len();
    let mut ok = Vec::with_capacity(m);
    let mut inl = Array2::<bool>::from_elem((m, p), false);
    let (mut rms, mut sig, mut nin) = (vec![0.0; m], vec![0.0; m], vec![0u64; m]);
    let mut errors: Vec<(usize, String)> = Vec::new();
    for (i, r) in rows.iter().enumerate() {
        match r {
            Ok((fit, mask)) => {
                ok.push(true);
                for (j, &b) in mask.iter().enumerate() {
                    inl[(i, j)] = b;
                }
                let (a, b, c) = stats(fit);
                rms[i] = a;
                sig[i] = b;
                nin[i] = c as u64;
            }
            Err(e) => {
                ok.push(false);
                errors.push((i, e.to_string()));
            }
        }
    }
    let d = PyDict::new(py);
    d.set_item("ok", ok.into_pyarray(py))?;
    d.set_item("inliers", inl.into_pyarray(py))?;
    d.set_item("rms", rms.into_pyarray(py))?;
    d.set_item("sigma", sig.into_pyarray(py))?;
    d.set_item("n_inliers", nin.into_pyarray(py))?;
    d.set_item("errors", errors)?;
    Ok(d)
}

/// Fit a circle to every row of an (M, P) grid of profile points (x_L, z_L mm, NaN = invalid),
/// in parallel with the GIL released. Returns `params` (M, 3) = (x_c, z_c, r), `std` (M, 3),
/// plus the per-row fields of the batch (`ok`, `inliers`, `rms`, `sigma`, `n_inliers`, `errors`).
#[pyfunction]
#[pyo3(signature = (x, z, method="geometric", robust="none", max_iter=50, min_points=5))]
fn fit_circles_batch<'py>(
    py: Python<'py>,
    x: PyReadonlyArray2<'py, f64>,
    z: PyReadonlyArray2<'py, f64>,
    method: &str,
    robust: &str,
    max_iter: usize,
    min_points: usize,
) -> PyResult<Bound<'py, PyDict>> {
    let method = CircleMethod::parse(method).map_err(crate::errors::to_py)?;
    let opts = options(robust, max_iter, min_points)?;
    let (xs, zs, m, p) = grid(&x, &z)?;
    let rows = run_detached(py, "fit_circles_batch", || conic::fit_circles_rows(xs, zs, m, p, method, &opts))?;
    let mut params = Array2::<f64>::zeros((m, 3));
    let mut std = Array2::<f64>::zeros((m, 3));
    for (i, r) in rows.iter().enumerate() {
        if let Ok((f, _)) = r {
            params[(i, 0)] = f.center[0];
            params[(i, 1)] = f.center[1];
            params[(i, 2)] = f.radius;
            for k in 0..3 {
                std[(i, k)] = f.std[k];
            }
        }
    }
    let d = batch_common(py, &rows, p, |f| (f.rms, f.sigma, f.n_inliers))?;
    d.set_item("params", params.into_pyarray(py))?;
    d.set_item("std", std.into_pyarray(py))?;
    Ok(d)
}

/// Fit an ellipse to every row of an (M, P) grid (x_L, z_L mm, NaN = invalid), in parallel.
/// Returns `params` (M, 5) = (x_c, z_c, a, b, angle), `std` (M, 5) and the per-row batch fields.
#[pyfunction]
#[pyo3(signature = (x, z, fixed_minor=None, geometric=true, robust="none", max_iter=50, min_points=6))]
#[allow(clippy::too_many_arguments)]
fn fit_ellipses_batch<'py>(
    py: Python<'py>,
    x: PyReadonlyArray2<'py, f64>,
    z: PyReadonlyArray2<'py, f64>,
    fixed_minor: Option<f64>,
    geometric: bool,
    robust: &str,
    max_iter: usize,
    min_points: usize,
) -> PyResult<Bound<'py, PyDict>> {
    let opts = EllipseOptions { fit: options(robust, max_iter, min_points)?, fixed_minor, geometric };
    let (xs, zs, m, p) = grid(&x, &z)?;
    let rows = run_detached(py, "fit_ellipses_batch", || conic::fit_ellipses_rows(xs, zs, m, p, &opts))?;
    let mut params = Array2::<f64>::zeros((m, 5));
    let mut std = Array2::<f64>::zeros((m, 5));
    for (i, r) in rows.iter().enumerate() {
        if let Ok((f, _)) = r {
            let v = [f.center[0], f.center[1], f.semi_major, f.semi_minor, f.angle];
            for k in 0..5 {
                params[(i, k)] = v[k];
                std[(i, k)] = f.std[k];
            }
        }
    }
    let d = batch_common(py, &rows, p, |f| (f.rms, f.sigma, f.n_inliers))?;
    d.set_item("params", params.into_pyarray(py))?;
    d.set_item("std", std.into_pyarray(py))?;
    Ok(d)
}

/// KCR lower bound on the standard deviations of (x_c, y_c, r) of a circle sampled at polar
/// angles `phi` (rad) with isotropic noise `sigma` (mm). Returns a (3,) array.
#[pyfunction]
fn circle_kcr_std<'py>(py: Python<'py>, phi: PyReadonlyArray1<'py, f64>, sigma: f64) -> PyResult<Bound<'py, numpy::PyArray1<f64>>> {
    let ph = contiguous(&phi, "phi")?;
    let v = run_detached(py, "circle_kcr_std", || conic::circle_kcr_std(ph, sigma))?;
    Ok(v.to_vec().into_pyarray(py))
}

/// Joint robust fit of the scanner poses `T_stage_laser` (K, 4, 4), the centre line
/// `centre` = (c_y, c_z, w_y, w_z) of the standard cylinder at theta = 0 in the stage frame and
/// its `radius` (mm), over every valid point of the (M, P) grids `x`, `z` (laser frame, mm, NaN =
/// invalid) with stage angles `theta` (M,) rad and station indices `station` (M,).
/// `free_rotation` (3,) and `free_translation` (K, 3) select the pose DOFs (about/along x_S,
/// y_S, z_S), `free_centre` (4,) and `free_radius` the cylinder's. Returns the refined model,
/// `pivots` (K,), `names`, `free` (n,), `covariance` (n, n) of the local parameters
/// (docs/calibration.md), `rms`, `sigma`, `n_points`, `n_inliers`, `iterations`,
/// `profile_rms` (M,). `prior_std` (n,) optionally puts a Gaussian prior (std, 0 = none) on
/// each parameter, centred on its initial value.
#[pyfunction]
#[pyo3(signature = (x, z, theta, station, T_stage_laser, centre, radius, free_rotation, free_translation, free_centre, free_radius, robust="huber", max_iter=30, min_points=50, prior_std=None))]
#[allow(clippy::too_many_arguments, non_snake_case)]
fn fit_cylinder_joint<'py>(
    py: Python<'py>,
    x: PyReadonlyArray2<'py, f64>,
    z: PyReadonlyArray2<'py, f64>,
    theta: PyReadonlyArray1<'py, f64>,
    station: PyReadonlyArray1<'py, i64>,
    T_stage_laser: PyReadonlyArray3<'py, f64>,
    centre: [f64; 4],
    radius: f64,
    free_rotation: [bool; 3],
    free_translation: Vec<[bool; 3]>,
    free_centre: [bool; 4],
    free_radius: bool,
    robust: &str,
    max_iter: usize,
    min_points: usize,
    prior_std: Option<Vec<f64>>,
) -> PyResult<Bound<'py, PyDict>> {
    let robust = Robust::parse(robust).map_err(crate::errors::to_py)?;
    let (xs, zs, m, p) = grid(&x, &z)?;
    let th = contiguous(&theta, "theta")?;
    let st_raw = contiguous(&station, "station")?;
    if let Some(bad) = st_raw.iter().find(|&&s| s < 0) {
        return Err(InputError::new_err(format!("station: index {bad} is negative; expected 0..K-1")));
    }
    let st: Vec<usize> = st_raw.iter().map(|&s| s as usize).collect();
    let shape = T_stage_laser.shape();
    if shape.len() != 3 || shape[1] != 4 || shape[2] != 4 {
        return Err(InputError::new_err(format!("T_stage_laser: expected (K, 4, 4), got {shape:?}")));
    }
    let view = T_stage_laser.as_array();
    let poses: Vec<Matrix4<f64>> = (0..shape[0]).map(|k| Matrix4::from_fn(|r, c| view[[k, r, c]])).collect();
    let init = CylinderModel { t_stage_laser: poses, centre, radius };
    let freedom = Freedom {
        rotation: free_rotation,
        translation: free_translation,
        centre: free_centre,
        radius: free_radius,
        prior_std: prior_std.unwrap_or_default(),
    };
    let opts = JointOptions { robust, max_iter, min_points };
    let profiles = Profiles { x: xs, z: zs, m, p, theta: th, station: &st };
    let fit = run_detached(py, "fit_cylinder_joint", || cylinder::fit_joint(&profiles, &init, &freedom, &opts))?;
    let k = fit.model.t_stage_laser.len();
    let mut poses = Array3::<f64>::zeros((k, 4, 4));
    for (i, t) in fit.model.t_stage_laser.iter().enumerate() {
        for r in 0..4 {
            for c in 0..4 {
                poses[[i, r, c]] = t[(r, c)];
            }
        }
    }
    let n = fit.covariance.nrows();
    let cov = Array2::from_shape_fn((n, n), |(r, c)| fit.covariance[(r, c)]);
    let d = PyDict::new(py);
    d.set_item("T_stage_laser", poses.into_pyarray(py))?;
    d.set_item("centre", fit.model.centre.to_vec().into_pyarray(py))?;
    d.set_item("radius", fit.model.radius)?;
    d.set_item("pivots", fit.pivots.into_pyarray(py))?;
    d.set_item("names", fit.names)?;
    d.set_item("free", Array1::from(fit.free).into_pyarray(py))?;
    d.set_item("covariance", cov.into_pyarray(py))?;
    d.set_item("rms", fit.rms)?;
    d.set_item("sigma", fit.sigma)?;
    d.set_item("n_points", fit.n_points)?;
    d.set_item("n_inliers", fit.n_inliers)?;
    d.set_item("iterations", fit.iterations)?;
    d.set_item("cost", fit.cost)?;
    d.set_item("profile_rms", fit.profile_rms.into_pyarray(py))?;
    Ok(d)
}

/// Posterior of a drilled hole's centre from `inside` (n, 2) and `outside` (m, 2) rim samples
/// (tangent-frame mm, float64, C-contiguous), rim `radius`, candidate grid `guess` +- `half` in
/// steps of `step`, label width `tau` and mislabel probability `eps` (mm; `cvrepair::rim`).
/// Returns `(mean (2,), cov (2, 2), log_evidence)`.
#[pyfunction]
#[pyo3(signature = (inside, outside, radius, guess, half, step, tau=0.03, eps=0.01))]
#[allow(clippy::too_many_arguments)]
fn hole_centre_posterior<'py>(
    py: Python<'py>,
    inside: PyReadonlyArray2<'py, f64>,
    outside: PyReadonlyArray2<'py, f64>,
    radius: f64,
    guess: (f64, f64),
    half: f64,
    step: f64,
    tau: f64,
    eps: f64,
) -> PyResult<(Bound<'py, numpy::PyArray1<f64>>, Bound<'py, numpy::PyArray2<f64>>, f64)> {
    fn pairs(a: &PyReadonlyArray2<'_, f64>, what: &str) -> PyResult<Vec<[f64; 2]>> {
        if a.shape()[1] != 2 {
            return Err(InputError::new_err(format!("{what}: shape {:?}; expected (n, 2) tangent-frame positions", a.shape())));
        }
        Ok(contiguous(a, what)?.chunks_exact(2).map(|c| [c[0], c[1]]).collect())
    }
    let (ins, outs) = (pairs(&inside, "inside")?, pairs(&outside, "outside")?);
    let model = cvrepair::rim::RimModel { radius, tau, eps };
    let grid = cvrepair::rim::CandidateGrid { guess: [guess.0, guess.1], half, step };
    let post = run_detached(py, "hole_centre_posterior", || cvrepair::rim::centre_posterior(&ins, &outs, &model, &grid))?;
    let cov = Array2::from_shape_fn((2, 2), |(r, c)| post.cov[r][c]);
    Ok((post.mean.to_vec().into_pyarray(py), cov.into_pyarray(py), post.log_evidence))
}

/// The calibration stage (`cvrepair::calibrate::calibrate`) on in-memory scans. `scans`: one
/// tuple per archive `(x, z, theta, station, T_table_laser_nominal, T_stage_part0_nominal)` with
/// x, z (M, P) float32 laser-frame mm (NaN = invalid), theta (M,) float64 rad, station (M,)
/// int32, (K, 4, 4) and (4, 4) float64; `metas_json`: one JSON object per scan
/// (`cvrepair::calibrate::ScanMeta`: label, archive, kind, mount, part_name, cad,
/// depth_noise_mm, noise_error, noise, cad_path, cad_radius_mm, standard_meridian, x_pitch_mm);
/// `params_json`: the `[calibration]` parameters as JSON.
/// Returns the calibration.json content as a JSON string. Refusals raise `CalibrationError`
/// with `.reason` and `.fields_json`.
#[pyfunction]
#[pyo3(signature = (scans, metas_json, radius_mm, params_json, created))]
#[allow(clippy::type_complexity)]
fn calibrate_stage<'py>(
    py: Python<'py>,
    scans: Vec<(
        PyReadonlyArray2<'py, f32>,
        PyReadonlyArray2<'py, f32>,
        PyReadonlyArray1<'py, f64>,
        PyReadonlyArray1<'py, i32>,
        PyReadonlyArray3<'py, f64>,
        PyReadonlyArray2<'py, f64>,
    )>,
    metas_json: Vec<String>,
    radius_mm: f64,
    params_json: &str,
    created: &str,
) -> PyResult<String> {
    use cvrepair::calibrate::{self as stage, CalibrateParams, ScanInput, ScanMeta};
    if metas_json.len() != scans.len() {
        return Err(InputError::new_err(format!(
            "calibrate_stage: {} scans but {} metadata records; expected one per scan",
            scans.len(),
            metas_json.len()
        )));
    }
    let params: CalibrateParams = serde_json::from_str(params_json)
        .map_err(|e| InputError::new_err(format!("calibration parameters: {e}")))?;
    let mut inputs = Vec::with_capacity(scans.len());
    for (i, ((x, z, theta, station, t_tl, t_sp), meta)) in scans.iter().zip(&metas_json).enumerate() {
        let meta: ScanMeta = serde_json::from_str(meta)
            .map_err(|e| InputError::new_err(format!("calibrate_stage: metadata of scan {i}: {e}")))?;
        if x.shape() != z.shape() {
            return Err(InputError::new_err(format!(
                "{}: x has shape {:?} but z has {:?}; expected the same (M, P)",
                meta.label,
                x.shape(),
                z.shape()
            )));
        }
        let sh = t_tl.shape();
        if sh[1] != 4 || sh[2] != 4 || t_sp.shape() != [4, 4] {
            return Err(InputError::new_err(format!(
                "{}: nominal poses of shape {:?} and {:?}; expected (K, 4, 4) and (4, 4)",
                meta.label,
                sh,
                t_sp.shape()
            )));
        }
        let v = t_tl.as_array();
        let poses: Vec<Matrix4<f64>> = (0..sh[0]).map(|k| Matrix4::from_fn(|r, c| v[[k, r, c]])).collect();
        let vs = t_sp.as_array();
        inputs.push(ScanInput {
            x: contiguous(x, "x")?,
            z: contiguous(z, "z")?,
            profiles: x.shape()[0],
            points_per_profile: x.shape()[1],
            theta: contiguous(theta, "theta")?,
            station: contiguous(station, "station")?,
            t_table_laser_nominal: poses,
            t_stage_part0_nominal: Matrix4::from_fn(|r, c| vs[[r, c]]),
            meta,
        });
    }
    let cal = run_detached(py, "calibrate", || stage::calibrate(&inputs, radius_mm, &params, created))?;
    serde_json::to_string(&cal).map_err(|e| crate::errors::CvRepairError::new_err(format!("calibrate: {e}")))
}

/// Residuals of the paper's two corrected beta equations (`cvrepair::calibrate::paper_equation_residual`).
#[pyfunction]
fn paper_equation_residual(x_a: f64, x_ra: f64, l_ab: f64, psi: f64, sin_beta_a: f64, sin_beta_b: f64) -> (f64, f64) {
    let r = cvrepair::calibrate::paper_equation_residual(x_a, x_ra, l_ab, psi, sin_beta_a, sin_beta_b);
    (r[0], r[1])
}

/// The paper's corrected Eqs. (1)-(10) solved from `x_a0` (mm, None = l_AB / 2), `x_ra0`
/// (`cvrepair::calibrate::solve_paper_equations`); returns the solution as a JSON string.
#[pyfunction]
#[pyo3(signature = (l_ab, psi, beta_a, beta_b, x_a0=None, x_ra0=0.01))]
fn solve_paper_equations(l_ab: f64, psi: f64, beta_a: f64, beta_b: f64, x_a0: Option<f64>, x_ra0: f64) -> PyResult<String> {
    let s = cvrepair::calibrate::solve_paper_equations(l_ab, psi, beta_a, beta_b, x_a0, x_ra0);
    serde_json::to_string(&s).map_err(|e| crate::errors::CvRepairError::new_err(e.to_string()))
}

/// Systematic radial deviation summary of deviations `dev` (mm) of points of profiles
/// `profile` (`cvrepair::calibrate::compensation_summary`): (systematic_rms_mm,
/// max_abs_profile_median_mm, point_rms_mm).
#[pyfunction]
fn compensation_summary<'py>(
    py: Python<'py>,
    dev: PyReadonlyArray1<'py, f64>,
    profile: PyReadonlyArray1<'py, i64>,
    n_profiles: usize,
) -> PyResult<(f64, f64, f64)> {
    let d = contiguous(&dev, "dev")?;
    let p = contiguous(&profile, "profile")?;
    if d.len() != p.len() || d.is_empty() {
        return Err(InputError::new_err(format!("compensation_summary: {} deviations and {} profile indices; expected the same non-zero count", d.len(), p.len())));
    }
    if let Some(bad) = p.iter().find(|&&v| v < 0) {
        return Err(InputError::new_err(format!("compensation_summary: profile index {bad} is negative")));
    }
    let pu: Vec<usize> = p.iter().map(|&v| v as usize).collect();
    let s = py.detach(|| cvrepair::calibrate::compensation_summary(d, &pu, n_profiles));
    Ok((s.systematic_rms_mm, s.max_abs_profile_median_mm, s.point_rms_mm))
}

/// Register this domain's functions on the module.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(fit_circle, m)?)?;
    m.add_function(wrap_pyfunction!(fit_ellipse, m)?)?;
    m.add_function(wrap_pyfunction!(fit_circles_batch, m)?)?;
    m.add_function(wrap_pyfunction!(fit_ellipses_batch, m)?)?;
    m.add_function(wrap_pyfunction!(circle_kcr_std, m)?)?;
    m.add_function(wrap_pyfunction!(fit_cylinder_joint, m)?)?;
    m.add_function(wrap_pyfunction!(hole_centre_posterior, m)?)?;
    m.add_function(wrap_pyfunction!(calibrate_stage, m)?)?;
    m.add_function(wrap_pyfunction!(paper_equation_residual, m)?)?;
    m.add_function(wrap_pyfunction!(solve_paper_equations, m)?)?;
    m.add_function(wrap_pyfunction!(compensation_summary, m)?)?;
    Ok(())
}
