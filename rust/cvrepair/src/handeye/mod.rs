//! Eye-to-hand calibration (O.4): marker holes in a scan of the marker part -> `T_robot_table`.
//!
//! ## Frames
//! The robot drilled marker `i` with the stage at encoder reading `theta_i` and its tool centre
//! at the commanded robot-frame position `c_R_i` (markers.csv). A point fixed in the part lies,
//! at stage reading `theta`, at `c_T = T_table_stage Rx(theta) c_S0` in the table frame, where
//! `S0` is the part-fixed frame that coincides with the stage frame at theta = 0 (the part's own
//! mounting cancels). The stage solves `c_R_i ~ T_robot_table c_T_i` for the holes detected in S0.
//!
//! ## Matching ([`matching`])
//! The marker part's holes repeat, so which hole is which marker is found, not assumed: marker
//! triplets whose robot-frame distances match the table-frame distances of hole triplets (placed
//! at the markers' drilling angles) give rigid hypotheses; each is refined by reassignment. The
//! chosen assignment must be unique: every rival that moves the tool positions by more than
//! `5 sigma` must cost `25 sigma^2` more in truncated squared residuals (`sigma` the measured
//! residual noise), else the stage refuses ([`HandEyeError::AmbiguousAssignment`]). Angles in
//! degrees are refused the same way ([`HandEyeError::AnglesLookLikeDegrees`]).
//!
//! ## Fit ([`fit`])
//! Generalised least squares: marker `i`'s residual `r_i = R c_T_i + t - c_R_i` has covariance
//! `C_i = A_i Sigma_i A_i^T + drill_error_mm^2 I` (`Sigma_i` the hole centre's posterior
//! covariance in S0, `A_i` its rotation into the robot frame); the fit minimises
//! `sum w_i r_i^T C_i^-1 r_i` with Huber weights `w_i` on the residual norms (robust std from the
//! MAD), by Gauss-Newton on a rotation vector, and rejects residuals beyond `outlier_k` robust
//! std (never below `outlier_floor_mm`). `weighted_fit = false`: equal weights (Umeyama/Kabsch).
//! Leave-one-out refits predict each used marker.
//!
//! ## Covariance ([`covariance`])
//! The sandwich `A^-1 B A^-1` at the solution, `A = sum J_i^T W_i J_i`, `B = sum J_i^T W_i C_i
//! W_i J_i` (`J_i = [-[R c_T_i]x, I]`, `W_i` the weights the fit used), scaled up by the reduced
//! chi-square when the residuals are larger than `C_i` predicts. The stage refuses
//! ([`HandEyeError::RotationUndetermined`]) when the largest rotation std exceeds
//! `max_rotation_std_deg` (or the leave-one-out spread along that axis does, when it is more than
//! [`LOO_STD_FACTOR`] times larger).
//!
//! Lengths mm, angles rad (`_deg` names in degrees), `T_a_b` maps frame b to frame a.

pub mod covariance;
pub mod error;
pub mod fit;
pub mod holes;
pub mod matching;
mod params;
pub mod poses;

use nalgebra::{DMatrix, Matrix3, Matrix4};
use rayon::prelude::*;
use serde::Serialize;

pub use covariance::{axis_name, rigid_fit_covariance, transform_uncertainty, FitCovariance, TransformUncertainty};
pub use error::{Ambiguity, HandEyeError};
pub use holes::{detect_holes, CylinderFit, Hole, HoleCloud, HoleDetection, HoleRejection, HoleStatus, HoleThresholds, ScanNoise};
pub use fit::{robust_rigid_fit, rotation_angle_deg, rotation_vector, umeyama, weighted_rigid, RobustFit};
pub use matching::{assignment_cost, check_angle_units, check_unique_assignment, greedy_assign, marker_assignments, Assignment, Uniqueness};
pub use params::{HandEyeParams, HoleWalls};
pub use poses::{HoleView, PoseErrors};

use fit::{apply, rotation, v3};

/// The leave-one-out (jackknife) rotation std overrides the covariance's in the refusal only
/// when it is this many times larger: on the paper cell (16 markers, seeds 0-7) it is 0.94-1.37
/// times the covariance's, so 2 is beyond its own scatter.
pub const LOO_STD_FACTOR: f64 = 2.0;

/// What handeye.json says its covariance holds.
pub const UNCERTAINTY_NOTE: &str = "T_robot_table_cov holds the markers' detection (posterior centre covariances, scaled by the \
reduced chi-square when the residuals are larger) and drilling errors, given the stage and laser poses the scan was \
reconstructed with; those poses' own errors are not included";

/// What handeye.json says its covariance holds when calibration.json gave the poses' stds.
pub const UNCERTAINTY_NOTE_WITH_POSES: &str = "T_robot_table_cov holds the markers' detection (posterior centre covariances, \
scaled by the reduced chi-square when the residuals are larger) and drilling errors, given the stage and laser poses the scan \
was reconstructed with (the refusal, max_rotation_std_deg, uses it); calibration_pose_std adds the calibrated stage and laser \
poses' errors (calibration.json's T_table_stage_std and T_table_laser_std, entries taken as independent, a stage error moving \
the lasers with it, first order): its total_* figures are T_robot_table's uncertainty against the true table frame";

/// What the calibration's pose errors add to `T_robot_table`'s uncertainty (handeye.json's
/// `calibration_pose_std`).
#[allow(non_snake_case)]
#[derive(Debug, Clone, Serialize)]
pub struct PoseContribution {
    /// Rotation std about the table's x, y, z from the pose errors alone, deg.
    pub rotation_std_deg: [f64; 3],
    /// Translation std along the robot's x, y, z from the pose errors alone, mm.
    pub translation_std_mm: [f64; 3],
    /// Rotation std about the table axes, detection, drilling and poses together, deg.
    pub total_rotation_std_deg: [f64; 3],
    /// Translation std, detection, drilling and poses together, mm.
    pub total_translation_std_mm: [f64; 3],
    /// 3 times the root of the total rotation block's trace, deg.
    pub total_rotation_bound_3std_deg: f64,
    /// The total 6x6 covariance, in the order of `T_robot_table_cov`.
    pub T_robot_table_cov_total: [[f64; 6]; 6],
    /// Pose entries with a non-zero std.
    pub n_pose_parameters: usize,
}

/// The markers of markers.csv (CONVENTIONS).
#[derive(Debug, Clone)]
pub struct MarkerTable {
    /// `marker_id` per marker.
    pub ids: Vec<i64>,
    /// Commanded tool centre per marker, robot frame, mm.
    pub c_robot: Vec<[f64; 3]>,
    /// Stage reading when the marker was drilled, rad.
    pub theta: Vec<f64>,
    /// Where the markers come from (the file's path), for messages.
    pub file: String,
}

/// A detected hole: its centre in the part-fixed frame S0 and that centre's covariance.
#[derive(Debug, Clone, Copy)]
pub struct HoleCentre {
    /// Centre, S0, mm.
    pub centre_s0: [f64; 3],
    /// Covariance of the centre, S0, mm^2.
    pub cov_s0: Matrix3<f64>,
}

/// One marker's line of handeye.json (keys as handeye.json has them).
#[allow(non_snake_case)]
#[derive(Debug, Clone, Serialize)]
pub struct MarkerResult {
    /// `marker_id` of markers.csv.
    pub marker_id: i64,
    /// Stage reading at drilling, rad.
    pub theta_rad: f64,
    /// Commanded tool centre, robot frame, mm.
    pub commanded_R_mm: [f64; 3],
    /// Its hole's centre in the table frame at the drilling angle, mm (`None`: not found).
    pub detected_centre_T_mm: Option<[f64; 3]>,
    /// `T_robot_table` applied to that centre, mm (absent when not found).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub predicted_R_mm: Option<[f64; 3]>,
    /// `|predicted - commanded|`, mm.
    pub residual_mm: Option<f64>,
    /// Leave-one-out prediction error, mm.
    pub loo_error_mm: Option<f64>,
    /// Whether the fit used it.
    pub used: bool,
    /// `ok`, `outlier` or `not found in the scan`.
    pub status: String,
    /// Index of its hole in the `holes` given to [`solve`] (not written to handeye.json).
    #[serde(skip)]
    pub hole: Option<usize>,
}

/// The transform part of handeye.json (keys and order as handeye.json has them); the caller adds
/// the detection's `holes`, `cylinder_S0`, `noise`, and the provenance.
#[allow(non_snake_case)]
#[derive(Debug, Clone, Serialize)]
pub struct HandEyeFit {
    /// Robot <- table, 4x4 row-major, mm.
    pub T_robot_table: [[f64; 4]; 4],
    /// RMS residual of the used markers, mm.
    pub rms_residual_mm: f64,
    /// Largest residual of the used markers, mm.
    pub max_residual_mm: f64,
    /// RMS of the leave-one-out errors, mm (`None` with 3 markers).
    pub loo_rms_mm: Option<f64>,
    /// Largest leave-one-out error, mm.
    pub loo_max_mm: Option<f64>,
    /// Markers used.
    pub n_markers_used: usize,
    /// Robust residual scale of the fit, mm.
    pub robust_sigma_mm: f64,
    /// Evidence that the assignment is unique.
    pub assignment: Uniqueness,
    /// Rotation angle of `T_robot_table`, deg.
    pub rotation_deg: f64,
    /// The covariance and its figures.
    #[serde(flatten)]
    pub uncertainty: TransformUncertainty,
    /// Reduced chi-square of the fit.
    pub chi2_reduced: Option<f64>,
    /// [`UNCERTAINTY_NOTE`].
    pub uncertainty_note: String,
    /// The refusal's tolerance, deg.
    pub max_rotation_std_deg: f64,
    /// Every marker of the file: matched ones first (file order), then those not found.
    pub markers: Vec<MarkerResult>,
    /// The calibration poses' share of the uncertainty (when their stds were given).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub calibration_pose_std: Option<PoseContribution>,
    /// Why the leave-one-out figures are undefined, when they are.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub loo_note: Option<String>,
}

fn rows4(m: &Matrix4<f64>) -> [[f64; 4]; 4] {
    let mut out = [[0.0; 4]; 4];
    for (r, row) in out.iter_mut().enumerate() {
        for (c, v) in row.iter_mut().enumerate() {
            *v = m[(r, c)];
        }
    }
    out
}

fn arr(v: &nalgebra::Vector3<f64>) -> [f64; 3] {
    [v[0], v[1], v[2]]
}

/// Refuse fewer than 3 markers or (nearly) collinear ones (second / first singular value of the
/// centred positions below `collinear_ratio`): the rotation about their line is undetermined.
/// `what` names the markers in the message.
pub fn check_marker_geometry(c: &[[f64; 3]], what: &str, collinear_ratio: f64) -> Result<(), HandEyeError> {
    if c.len() < 3 {
        return Err(HandEyeError::TooFewMarkers { marker_file: what.to_string(), n_markers: c.len(), needed: 3 });
    }
    let n = c.len();
    let mean = c.iter().fold(nalgebra::Vector3::zeros(), |s, p| s + v3(p)) / n as f64;
    let x = DMatrix::from_fn(n, 3, |r, k| c[r][k] - mean[k]);
    let mut sv: Vec<f64> = x.singular_values().iter().copied().collect();
    sv.sort_by(|a, b| b.total_cmp(a));
    sv.resize(3, 0.0);
    let ratio = if sv[0] > 0.0 { sv[1] / sv[0] } else { 0.0 };
    if sv[0] <= 0.0 || ratio < collinear_ratio {
        return Err(HandEyeError::CollinearMarkers {
            marker_file: what.to_string(),
            singular_values_mm: [sv[0], sv[1], sv[2]],
            ratio,
            limit: collinear_ratio,
        });
    }
    Ok(())
}

/// Measured noise of a marker residual (norm, mm): the used markers' residual RMS corrected for
/// the 6 fitted parameters (`sum r^2 / (n - 2)`: 3 n coordinates, 6 dof), never below what the
/// hole centres' covariances and the drilling error predict (3 or 4 markers leave too few
/// degrees of freedom to measure it), nor below 1 um.
pub fn residual_noise_mm(residuals_used: &[f64], centre_covs: &[Matrix3<f64>], drill_error_mm: f64) -> f64 {
    let n = residuals_used.len();
    let fitted = if n > 2 { (residuals_used.iter().map(|r| r * r).sum::<f64>() / (n as f64 - 2.0)).sqrt() } else { 0.0 };
    let mean_trace = centre_covs.iter().map(|c| c.trace()).sum::<f64>() / centre_covs.len().max(1) as f64;
    let predicted = (mean_trace + 3.0 * drill_error_mm * drill_error_mm).sqrt();
    fitted.max(predicted).max(1e-3)
}

/// The refusal of a rotation the markers do not determine to `params.max_rotation_std_deg`
/// (`None`: accepted). `basis`: `"predicted"` or `"covariance"`, where `unc` comes from.
fn rotation_undetermined(
    unc: &TransformUncertainty,
    params: &HandEyeParams,
    marker_file: &str,
    n_used: usize,
    basis: &str,
) -> Option<HandEyeError> {
    let std = unc.rotation_std_max_deg;
    let (figure, source) = match unc.loo_rotation_std_along_weakest_deg {
        Some(loo) if loo > LOO_STD_FACTOR * std => (loo, "leave_one_out"),
        _ => (std, basis),
    };
    if figure <= params.max_rotation_std_deg {
        return None;
    }
    Some(HandEyeError::RotationUndetermined {
        marker_file: marker_file.to_string(),
        axis_T: unc.rotation_weakest_axis_T,
        std_deg: figure,
        limit_deg: params.max_rotation_std_deg,
        std_basis: source.to_string(),
        covariance_std_deg: std,
        n_used,
        ambiguity: None,
    })
}

fn nonfinite_paths(fit: &HandEyeFit) -> Vec<String> {
    let mut bad = Vec::new();
    let mut check = |path: String, values: &[f64]| {
        if values.iter().any(|v| !v.is_finite()) {
            bad.push(path);
        }
    };
    check("T_robot_table".into(), fit.T_robot_table.as_flattened());
    check("T_robot_table_cov".into(), fit.uncertainty.T_robot_table_cov.as_flattened());
    check("rms_residual_mm".into(), &[fit.rms_residual_mm, fit.max_residual_mm, fit.robust_sigma_mm]);
    check("rotation_std_deg".into(), &fit.uncertainty.rotation_std_deg);
    check("translation_std_mm".into(), &fit.uncertainty.translation_std_mm);
    check("chi2_reduced".into(), &fit.chi2_reduced.into_iter().collect::<Vec<_>>());
    for (i, m) in fit.markers.iter().enumerate() {
        let mut v: Vec<f64> = m.commanded_R_mm.to_vec();
        v.extend(m.detected_centre_T_mm.into_iter().flatten());
        v.extend(m.predicted_R_mm.into_iter().flatten());
        v.extend(m.residual_mm);
        v.extend(m.loo_error_mm);
        check(format!("markers[{i}]"), &v);
    }
    bad
}

/// `T_robot_table` from detected holes and the marker file: matching, the robust weighted fit,
/// leave-one-out, covariance, and every refusal of the stage after detection (see the module
/// docs). `holes`: the accepted holes (S0, mm); `t_table_stage`: the stage pose the scan was
/// reconstructed with. Markers are checked for count and collinearity first. `poses`: the
/// calibration's pose stds and where each hole was seen (one [`HoleView`] per hole), to add their
/// errors to the reported covariance ([`poses`]); `None` leaves them out, as the note says.
pub fn solve(
    holes: &[HoleCentre],
    markers: &MarkerTable,
    t_table_stage: &Matrix4<f64>,
    params: &HandEyeParams,
    poses: Option<(&PoseErrors, &[HoleView])>,
) -> Result<HandEyeFit, HandEyeError> {
    let p = params;
    let file = markers.file.as_str();
    check_marker_geometry(&markers.c_robot, file, p.collinear_ratio)?;
    let centres: Vec<[f64; 3]> = holes.iter().map(|h| h.centre_s0).collect();
    let cands = marker_assignments(&centres, &markers.c_robot, &markers.theta, t_table_stage, p);
    let n = markers.c_robot.len();
    let assign: Vec<Option<usize>> = cands.first().map_or(vec![None; n], |c| c.assign.clone());
    let matched: Vec<usize> = (0..n).filter(|&i| assign[i].is_some()).collect();
    let theta_max = markers.theta.iter().fold(0.0_f64, |m, t| m.max(t.abs()));
    if matched.len() < 3 && theta_max > 2.0 * std::f64::consts::PI + 1e-9 {
        return Err(HandEyeError::AnglesBeyondTwoPi { marker_file: file.to_string(), theta_max_abs: theta_max, n_matched: matched.len() });
    }
    if matched.len() < 3 {
        return Err(HandEyeError::TooFewMatched { marker_file: file.to_string(), n_matched: matched.len(), match_tol_mm: p.match_tol_mm });
    }
    let hole_of = |i: usize| assign[i].expect("matched marker");
    let c_t: Vec<[f64; 3]> = matched
        .iter()
        .map(|&i| arr(&apply(&(t_table_stage * crate::frames::rx(markers.theta[i])), &v3(&centres[hole_of(i)]))))
        .collect();
    let c_r: Vec<[f64; 3]> = matched.iter().map(|&i| markers.c_robot[i]).collect();
    check_marker_geometry(&c_r, &format!("{file} (matched markers)"), p.collinear_ratio)?;
    // Residual covariance in the robot frame: the detection's (S0 -> table at the drilling angle
    // -> robot, with the rotation of the unweighted fit; the weights are insensitive to it) plus
    // the robot's isotropic drilling error.
    let r0 = rotation(&umeyama(&c_t, &c_r, None));
    let cov_all: Vec<Matrix3<f64>> = matched
        .iter()
        .map(|&i| {
            let a = r0 * rotation(&(t_table_stage * crate::frames::rx(markers.theta[i])));
            a * holes[hole_of(i)].cov_s0 * a.transpose() + Matrix3::identity() * (p.drill_error_mm * p.drill_error_mm)
        })
        .collect();
    let cov_fit = p.weighted_fit.then_some(cov_all.as_slice());
    let fit = robust_rigid_fit(&c_t, &c_r, p, cov_fit)?;
    let t = fit.t;
    let inl: Vec<usize> = (0..matched.len()).filter(|&k| fit.inliers[k]).collect();
    if inl.len() < 3 {
        return Err(HandEyeError::TooFewInliers { n_inliers: inl.len(), n_matched: matched.len() });
    }
    // Leave-one-out: refit without each inlier and predict it.
    let loo_fits: Vec<(usize, Option<(f64, Matrix4<f64>)>)> = inl
        .par_iter()
        .map(|&k| {
            let keep: Vec<usize> = inl.iter().copied().filter(|&j| j != k).collect();
            if keep.len() < 3 {
                return Ok((k, None));
            }
            let s: Vec<[f64; 3]> = keep.iter().map(|&j| c_t[j]).collect();
            let d: Vec<[f64; 3]> = keep.iter().map(|&j| c_r[j]).collect();
            let cv: Vec<Matrix3<f64>> = keep.iter().map(|&j| cov_all[j]).collect();
            let tk = robust_rigid_fit(&s, &d, p, p.weighted_fit.then_some(cv.as_slice()))?.t;
            Ok((k, Some(((apply(&tk, &v3(&c_t[k])) - v3(&c_r[k])).norm(), tk))))
        })
        .collect::<Result<_, HandEyeError>>()?;
    let mut loo = vec![None; matched.len()];
    let mut loo_t = Vec::new();
    for (k, r) in loo_fits {
        if let Some((e, tk)) = r {
            loo[k] = Some(e);
            loo_t.push(tk);
        }
    }
    let s_in: Vec<[f64; 3]> = inl.iter().map(|&k| c_t[k]).collect();
    let d_in: Vec<[f64; 3]> = inl.iter().map(|&k| c_r[k]).collect();
    let cov_in: Vec<Matrix3<f64>> = inl.iter().map(|&k| cov_all[k]).collect();
    let fit_info: Vec<Matrix3<f64>> = inl
        .iter()
        .map(|&k| {
            let base = if p.weighted_fit { cov_all[k].try_inverse().unwrap_or_else(Matrix3::zeros) } else { Matrix3::identity() };
            base * fit.weights[k]
        })
        .collect();
    let fcov = rigid_fit_covariance(&s_in, &d_in, &t, &cov_in, Some(&fit_info));
    let unc = transform_uncertainty(&t, &fcov.cov, &loo_t);
    let pose_part = match poses {
        Some((pe, views)) if views.len() == holes.len() => {
            let ids: Vec<usize> = inl.iter().map(|&k| hole_of(matched[k])).collect();
            let cs: Vec<[f64; 3]> = ids.iter().map(|&h| centres[h]).collect();
            let vs: Vec<HoleView> = ids.iter().map(|&h| views[h]).collect();
            let th: Vec<f64> = inl.iter().map(|&k| markers.theta[matched[k]]).collect();
            let (sens, stds) = poses::centre_sensitivities(pe, &cs, &vs, &th);
            let cov_pose = poses::pose_covariance(&t, &s_in, &fit_info, &sens, &stds);
            let alone = transform_uncertainty(&t, &cov_pose, &[]);
            let total = transform_uncertainty(&t, &(fcov.cov + cov_pose), &[]);
            Some(PoseContribution {
                rotation_std_deg: alone.rotation_std_deg,
                translation_std_mm: alone.translation_std_mm,
                total_rotation_std_deg: total.rotation_std_deg,
                total_translation_std_mm: total.translation_std_mm,
                total_rotation_bound_3std_deg: total.rotation_bound_3std_deg,
                T_robot_table_cov_total: total.T_robot_table_cov,
                n_pose_parameters: stds.len(),
            })
        }
        _ => None,
    };
    let res_in: Vec<f64> = inl.iter().map(|&k| fit.residuals[k]).collect();
    let covs_s0: Vec<Matrix3<f64>> = inl.iter().map(|&k| holes[hole_of(matched[k])].cov_s0).collect();
    let sigma = residual_noise_mm(&res_in, &covs_s0, p.drill_error_mm);
    check_angle_units(&cands[0], &centres, &markers.c_robot, &markers.theta, t_table_stage, p, sigma, file)?;
    // Where the geometry alone leaves the rotation undetermined, rival assignments fit as well
    // because of it (a narrow arc rotated about its own line), not because the holes repeat.
    let predicted = transform_uncertainty(&t, &fcov.cov_predicted, &[]);
    let undetermined = rotation_undetermined(&predicted, p, file, inl.len(), "predicted");
    let uniqueness = match check_unique_assignment(&cands, &cands[0], sigma, &c_t) {
        Ok(u) => u,
        Err(ambiguity) => {
            return Err(match undetermined {
                Some(HandEyeError::RotationUndetermined { marker_file, axis_T, std_deg, limit_deg, std_basis, covariance_std_deg, n_used, .. }) => {
                    HandEyeError::RotationUndetermined {
                        marker_file,
                        axis_T,
                        std_deg,
                        limit_deg,
                        std_basis,
                        covariance_std_deg,
                        n_used,
                        ambiguity: Some(Box::new(ambiguity)),
                    }
                }
                _ => HandEyeError::AmbiguousAssignment { marker_file: file.to_string(), ambiguity: Box::new(ambiguity) },
            })
        }
    };
    if let Some(e) = undetermined {
        return Err(e);
    }
    if let Some(e) = rotation_undetermined(&unc, p, file, inl.len(), "covariance") {
        return Err(e);
    }
    let mut out_markers = Vec::with_capacity(n);
    for (row, &i) in matched.iter().enumerate() {
        let used = fit.inliers[row];
        out_markers.push(MarkerResult {
            marker_id: markers.ids[i],
            theta_rad: markers.theta[i],
            commanded_R_mm: markers.c_robot[i],
            detected_centre_T_mm: Some(c_t[row]),
            predicted_R_mm: Some(arr(&apply(&t, &v3(&c_t[row])))),
            residual_mm: Some(fit.residuals[row]),
            loo_error_mm: loo[row],
            used,
            status: if used { "ok" } else { "outlier" }.to_string(),
            hole: Some(hole_of(i)),
        });
    }
    for i in (0..n).filter(|&i| assign[i].is_none()) {
        out_markers.push(MarkerResult {
            marker_id: markers.ids[i],
            theta_rad: markers.theta[i],
            commanded_R_mm: markers.c_robot[i],
            detected_centre_T_mm: None,
            predicted_R_mm: None,
            residual_mm: None,
            loo_error_mm: None,
            used: false,
            status: "not found in the scan".to_string(),
            hole: None,
        });
    }
    let loo_in: Vec<f64> = inl.iter().filter_map(|&k| loo[k]).collect();
    let result = HandEyeFit {
        T_robot_table: rows4(&t),
        rms_residual_mm: (res_in.iter().map(|r| r * r).sum::<f64>() / res_in.len() as f64).sqrt(),
        max_residual_mm: res_in.iter().copied().fold(f64::NEG_INFINITY, f64::max),
        loo_rms_mm: (!loo_in.is_empty()).then(|| (loo_in.iter().map(|r| r * r).sum::<f64>() / loo_in.len() as f64).sqrt()),
        loo_max_mm: (!loo_in.is_empty()).then(|| loo_in.iter().copied().fold(f64::NEG_INFINITY, f64::max)),
        n_markers_used: inl.len(),
        robust_sigma_mm: fit.sigma,
        assignment: uniqueness,
        rotation_deg: rotation_angle_deg(&t),
        uncertainty: unc,
        chi2_reduced: fcov.chi2_reduced,
        uncertainty_note: if pose_part.is_some() { UNCERTAINTY_NOTE_WITH_POSES } else { UNCERTAINTY_NOTE }.to_string(),
        max_rotation_std_deg: p.max_rotation_std_deg,
        markers: out_markers,
        calibration_pose_std: pose_part,
        loo_note: loo_in.is_empty().then(|| {
            format!(
                "undefined: {} markers used; leaving one out leaves fewer than the 3 a rigid fit needs (list at least 4 markers \
                 for a prediction check)",
                inl.len()
            )
        }),
    };
    let bad = nonfinite_paths(&result);
    if !bad.is_empty() {
        return Err(HandEyeError::NonFiniteResult { paths: bad });
    }
    Ok(result)
}
