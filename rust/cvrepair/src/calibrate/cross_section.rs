//! The cross-section mount: initial guess from the profile centres, the joint fit with the
//! laser-tilt prior (widened where the data pull against it), the gauge and every figure's std.

use nalgebra::{DMatrix, Matrix4, Vector3};

use crate::calibrate::error::{fit_error, CalibrateError};
use crate::calibrate::joint::{joint, joint_with_start, JointSetup};
use crate::calibrate::paper::{centre_model, line_through, paper_method, PaperMethod};
use crate::calibrate::profiles::{check_station_coverage, profile_fits, ProfileFits};
use crate::calibrate::propagate::{apply_step, flat_stack, propagate, Figures};
use crate::calibrate::util::{col, median, plane_axis_crossing, rigid, rot, rot_x_to};
use crate::calibrate::{mount_dofs, CalibrateParams, Grid};
use crate::cylinder::JointFit;
use crate::error::{Error, Result};
use crate::frames::invert_rigid;

/// Everything the cross-section calibration hands on to the other mounts and the report.
pub(crate) struct CrossSection {
    pub fits: ProfileFits,
    pub stations: Vec<Vec<usize>>,
    pub paper: PaperMethod,
    pub fit: JointFit,
    pub vals: Figures,
    pub std: Figures,
    pub radius_second_order_std: Option<f64>,
    pub held: Vec<String>,
    pub free: Vec<String>,
    pub widened_note: String,
    /// The laser-tilt prior's width the fit used (the mount's tolerance, or widened), deg.
    pub tilt_prior_used_deg: f64,
}

/// `G = T_S'_S`: the rotation about / shift along x_S that makes the stage frame seen from the
/// nominal station-0 pose obey CONVENTIONS (origin on x_T = 0, y_S = unit(z_T x x_S)).
pub(crate) fn stage_gauge(t_table_l0: &Matrix4<f64>, t_s_l0: &Matrix4<f64>) -> Result<Matrix4<f64>> {
    let t_t_s = t_table_l0 * invert_rigid(t_s_l0);
    let (xs, o) = (col(&t_t_s, 0), col(&t_t_s, 3));
    if xs.x.abs() < 1e-6 {
        return Err(CalibrateError::AxisPerpendicularToTable { axis_x: xs.x }.into());
    }
    let o2 = o - xs * (o.x / xs.x);
    let ys = Vector3::z().cross(&xs).normalize();
    let zs = xs.cross(&ys);
    let r = nalgebra::Matrix3::from_columns(&[xs, ys, zs]);
    Ok(invert_rigid(&rigid(&r, &o2)) * t_t_s)
}

/// Centre line (point at x = 0, unit direction) after the rigid map `g`.
pub(crate) fn line_in(g: &Matrix4<f64>, centre: &[f64; 4]) -> (Vector3<f64>, Vector3<f64>) {
    let c0 = Vector3::new(0.0, centre[0], centre[1]);
    let u = Vector3::new(1.0, centre[2], centre[3]).normalize();
    let c1 = rot(g) * c0 + col(g, 3);
    let u1 = rot(g) * u;
    (c1 - u1 * (c1.x / u1.x), u1)
}

/// Initial `T_S_Lk` (S = T, then each station's laser moved onto the axis found from its
/// profile centres) and the centre line from the stations' eccentricity vectors.
fn init(grid: &Grid, fits: &ProfileFits, stations: &[Vec<usize>]) -> (Vec<Matrix4<f64>>, [f64; 4]) {
    let mut poses = grid.poses_nominal.clone();
    let (mut ev, mut sp) = (Vec::new(), Vec::new());
    for (k, rows) in stations.iter().enumerate() {
        let t = poses[k];
        let yz: Vec<[f64; 2]> = rows
            .iter()
            .map(|&i| {
                let p = t * nalgebra::Vector4::new(fits.centre[i][0], 0.0, fits.centre[i][1], 1.0);
                [p[1], p[2]]
            })
            .collect();
        let theta: Vec<f64> = rows.iter().map(|&i| grid.theta[i]).collect();
        let (a, e, _) = centre_model(&theta, &yz);
        poses[k][(1, 3)] -= a[0];
        poses[k][(2, 3)] -= a[1];
        ev.push(e);
        sp.push(plane_axis_crossing(&poses[k]));
    }
    let centre = if stations.len() >= 2 {
        let (c0, w) = line_through(&sp, &ev);
        [c0[0], c0[1], w[0], w[1]]
    } else {
        [ev[0][0], ev[0][1], 0.0, 0.0]
    };
    (poses, centre)
}

/// Gauge-free figures (and the gauged frames) of a cross-section model in S.
fn figures(poses: &[Matrix4<f64>], centre: &[f64; 4], radius: f64, t_table_l0: &Matrix4<f64>) -> Result<Figures> {
    let g = stage_gauge(t_table_l0, &poses[0])?;
    let (c0, u) = line_in(&g, centre);
    let poses2: Vec<Matrix4<f64>> = poses.iter().map(|t| g * t).collect();
    let w = [u.y / u.x, u.z / u.x];
    let s_k: Vec<f64> = poses2.iter().map(plane_axis_crossing).collect();
    let ecc: Vec<f64> = s_k.iter().map(|s| (c0.y + w[0] * s).hypot(c0.z + w[1] * s)).collect();
    let wn = w[0].hypot(w[1]);
    let d_rc = if wn > 1e-15 { (c0.y * w[1] - c0.z * w[0]).abs() / wn } else { c0.y.hypot(c0.z) };
    let n0 = col(&poses2[0], 1);
    let tilt = n0.x.abs().min(1.0).acos().to_degrees();
    let comps = vec![n0.y.clamp(-1.0, 1.0).asin().to_degrees(), n0.z.clamp(-1.0, 1.0).asin().to_degrees()];
    let t_l0_s = invert_rigid(&poses2[0]);
    let axis_pt = rot(&t_l0_s) * Vector3::new(s_k[0], 0.0, 0.0) + col(&t_l0_s, 3);
    let axis_dir = col(&t_l0_s, 0);
    let t_table_stage = t_table_l0 * invert_rigid(&poses2[0]);
    let t_table_laser: Vec<Matrix4<f64>> = poses2.iter().map(|t| t_table_stage * t).collect();
    let mut t_sp0 = rot_x_to(&u);
    t_sp0[(0, 3)] = c0.x;
    t_sp0[(1, 3)] = c0.y;
    t_sp0[(2, 3)] = c0.z;
    let mut f = Figures::new();
    f.insert("radius_mm", vec![radius]);
    f.insert("alpha_rc_deg", vec![wn.atan().to_degrees()]);
    f.insert("d_rc_mm", vec![d_rc]);
    f.insert("eccentricity_mm", ecc);
    f.insert("station_x_mm", s_k);
    f.insert("eccentricity_at_s0_mm", vec![c0.y.hypot(c0.z)]);
    f.insert("laser_tilt_deg", vec![tilt]);
    f.insert("laser_tilt_components_deg", comps);
    f.insert("axis_point_L", axis_pt.iter().copied().collect());
    f.insert("axis_direction_L", axis_dir.iter().copied().collect());
    f.insert("T_table_stage", flat_stack(&[t_table_stage]));
    f.insert("T_table_laser", flat_stack(&t_table_laser));
    f.insert("T_stage_part0", flat_stack(&[t_sp0]));
    Ok(f)
}

/// Magnitude (deg) of the laser tilt the joint fit applied: the angle between station 0's
/// fitted laser normal (in S) and `start_normal`.
fn tilt_of(fit: &JointFit, start_normal: &Vector3<f64>) -> f64 {
    col(&fit.model.t_stage_laser[0], 1).dot(start_normal).abs().clamp(-1.0, 1.0).acos().to_degrees()
}

/// Margin on the prior's pull in [`data_tilt_bound`]: the fit's sandwich covariance stands in
/// for the data's inverse curvature, and the pull is a linearisation.
const PULL_MARGIN: f64 = 4.0;

/// Upper bound (deg) on the tilt the data alone would put the laser at, from the fit with the
/// tilt prior (std `prior_deg` on the rotations about y_S and z_S, centred on the poses
/// `prior_centre` the fit started from). Both solve the same data, so near the solution they
/// differ by the prior's pull `C_d P (x - x_c)`: `P = I / prior^2`, `x - x_c` the fit's rotation
/// away from the prior's centre, `C_d` the data-only covariance of the two rotations, whose
/// eigenvalues are `l / (1 - l / prior^2)` of the fit's (`C_d^-1 = C^-1 - P`). A rotation by
/// `|w|` turns the normal by at most `|w|`, so the data's tilt is at most the fit's plus
/// [`PULL_MARGIN`] pulls. None when the prior weighs as much as the data (an eigenvalue of `C`
/// of half the prior's variance or more): only the data-only solve can tell then.
pub(crate) fn data_tilt_bound(fit: &JointFit, prior_centre: &[Matrix4<f64>], start_normal: &Vector3<f64>, prior_deg: f64) -> Option<f64> {
    let c = &fit.covariance;
    if c.nrows() < 3 || prior_centre.is_empty() || fit.model.t_stage_laser.is_empty() || !(prior_deg > 0.0) {
        return None;
    }
    let (a, b, d) = (c[(1, 1)], c[(1, 2)], c[(2, 2)]);
    let l_max = 0.5 * (a + d) + (0.25 * (a - d) * (a - d) + b * b).sqrt();
    let rho = l_max / prior_deg.to_radians().powi(2);
    if !(rho.is_finite() && (0.0..0.5).contains(&rho)) {
        return None;
    }
    let turn = rot(&fit.model.t_stage_laser[0]) * rot(&prior_centre[0]).transpose();
    let moved = ((turn.trace() - 1.0) / 2.0).clamp(-1.0, 1.0).acos();
    let pull_deg = (rho / (1.0 - rho) * moved).to_degrees();
    let bound = tilt_of(fit, start_normal) + PULL_MARGIN * pull_deg;
    bound.is_finite().then_some(bound)
}

/// The cross-section joint fit with the laser-tilt prior, widened where the data pull against
/// it (docs/calibration.md, section 4): also solved without the prior, and when that puts the
/// tilt outside the prior's width the prior becomes hypot(tolerance, data tilt) and the fit is
/// repeated. The data-only solve is skipped when [`data_tilt_bound`] already keeps the data's
/// tilt inside the tolerance (the rule then keeps the prior whatever that solve gives).
/// Returns (fit, prior width used in deg, why it was widened or "").
fn tilt_prior_fit(
    grid: &Grid,
    poses0: &[Matrix4<f64>],
    centre0: [f64; 4],
    r0: f64,
    setup: &mut JointSetup,
    params: &CalibrateParams,
) -> Result<(JointFit, f64, String)> {
    let label = &grid.label;
    let n = setup.prior.len();
    let start_normal = col(&poses0[0], 1);
    if params.tilt_prior_deg <= 0.0 {
        setup.prior = vec![0.0; n];
        let fit = joint(grid, poses0, centre0, r0, setup, params).map_err(|e| fit_error(label, e))?;
        return Ok((fit, 0.0, String::new()));
    }
    setup.prior = vec![0.0; n];
    setup.prior[1] = params.tilt_prior_deg.to_radians();
    setup.prior[2] = params.tilt_prior_deg.to_radians();
    let (fit, prior_centre) = joint_with_start(grid, poses0, centre0, r0, setup, params).map_err(|e| fit_error(label, e))?;
    if data_tilt_bound(&fit, &prior_centre, &start_normal, params.tilt_prior_deg).is_some_and(|b| b <= params.tilt_prior_deg) {
        return Ok((fit, params.tilt_prior_deg, String::new()));
    }
    let free_setup = JointSetup { prior: vec![0.0; n], ..setup.clone() };
    let free_fit = match joint(grid, poses0, centre0, r0, &free_setup, params) {
        Ok(f) => f,
        // The data alone cannot resolve the tilt: the prior stands.
        Err(Error::Calibration(_)) => return Ok((fit, params.tilt_prior_deg, String::new())),
        Err(e) => return Err(e),
    };
    let data_tilt = tilt_of(&free_fit, &start_normal);
    if !(data_tilt.is_finite() && data_tilt > params.tilt_prior_deg) {
        return Ok((fit, params.tilt_prior_deg, String::new()));
    }
    let width = params.tilt_prior_deg.hypot(data_tilt);
    setup.prior[1] = width.to_radians();
    setup.prior[2] = width.to_radians();
    let fit = joint(grid, poses0, centre0, r0, setup, params).map_err(|e| fit_error(label, e))?;
    Ok((
        fit,
        width,
        format!(
            "the data alone put the tilt at {data_tilt:.2} deg, outside that tolerance, and a prior that holds it there would \
             move the radius and every figure that depends on it"
        ),
    ))
}

/// Python's `{:.3g}`.
pub(crate) fn g3(v: f64) -> String {
    if v == 0.0 || !v.is_finite() {
        return format!("{v}");
    }
    let e = v.abs().log10().floor() as i32;
    if !(-5..3).contains(&e) {
        let s = format!("{v:.2e}");
        let (m, ex) = s.split_once('e').unwrap();
        let m = m.trim_end_matches('0').trim_end_matches('.');
        let ex: i32 = ex.parse().unwrap();
        return format!("{m}e{}{:02}", if ex < 0 { '-' } else { '+' }, ex.abs());
    }
    let dec = (2 - e).max(0) as usize;
    let s = format!("{v:.dec$}");
    if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        s
    }
}

/// Calibrate the cross-section mount from its scan (docs/calibration.md, sections 2-4).
pub(crate) fn calibrate_cross_section(grid: &Grid, radius_mm: f64, params: &CalibrateParams) -> Result<CrossSection> {
    let label = &grid.label;
    let fits = profile_fits(grid, params)?;
    let stations = check_station_coverage(grid, &fits, params)?;
    let k = stations.len();
    let radii: Vec<f64> = (0..grid.m).filter(|&i| fits.ok[i]).map(|i| fits.radius[i]).collect();
    let med_r = median(&radii);
    if (med_r - radius_mm).abs() > params.radius_tolerance_mm {
        return Err(CalibrateError::RadiusFarFromData {
            label: label.clone(),
            radius_nominal_mm: radius_mm,
            median_radius_mm: med_r,
            tolerance_mm: params.radius_tolerance_mm,
        }
        .into());
    }
    if k < 2 && params.require_alpha_rc {
        return Err(CalibrateError::AlphaRcUnobservable { label: label.clone() }.into());
    }
    let paper = paper_method(grid, &fits, &stations, radius_mm, params)?;
    let (poses0, centre0) = init(grid, &fits, &stations);
    let r0 = if params.fit_radius { med_r } else { radius_mm };
    let mut setup = JointSetup {
        free_rot: [false, true, true],
        free_tr: vec![[false, true, true]; k],
        free_centre: [true, true, k >= 2, k >= 2],
        free_radius: params.fit_radius,
        prior: vec![0.0; 3 + 3 * k + 5],
    };
    let (fit, tilt_prior_deg, widened) = tilt_prior_fit(grid, &poses0, centre0, r0, &mut setup, params)?;
    if fit.sigma > params.max_residual_mm {
        return Err(CalibrateError::NotACylinder {
            label: label.clone(),
            what: "of the cylinder fit".into(),
            surface: "a cylinder".into(),
            sigma_mm: fit.sigma,
            max_residual_mm: params.max_residual_mm,
        }
        .into());
    }
    let t_l0 = grid.poses_nominal[0];
    let model = &fit.model;
    let fun = |step: &[f64]| {
        let (p, c, r) = apply_step(&model.t_stage_laser, &fit.pivots, &model.centre, model.radius, step);
        figures(&p, &c, r, &t_l0)
    };
    let (vals, mut std) = propagate(fun, &fit.covariance, &fit.free)?;
    // The tilt is a magnitude, whose central difference vanishes at zero tilt (where a symmetric
    // fit can sit exactly); its spread there is that of its components, so never report less.
    let comps = std["laser_tilt_components_deg"].clone();
    let min_comp = comps.iter().cloned().fold(f64::INFINITY, f64::min);
    std.insert("laser_tilt_deg", vec![std["laser_tilt_deg"][0].max(min_comp)]);
    let mut second = None;
    if params.fit_radius {
        // The radius absorbs the ellipse's elongation R (1/cos t - 1) ~ R |t|^2 / 2, even in the
        // tilt: first-order propagation at a tilt near zero misses it. Its second-order part for a
        // tilt error d ~ N(0, s^2 I_2) is (R/2) |d|^2, whose RMS is R s^2 sqrt(2).
        let s2 = comps.iter().map(|c| c.to_radians().powi(2)).sum::<f64>() / comps.len() as f64;
        let so = vals["radius_mm"][0] * s2 * 2f64.sqrt();
        second = Some(so);
        std.insert("radius_mm", vec![std["radius_mm"][0].hypot(so)]);
    }
    if (vals["radius_mm"][0] - radius_mm).abs() > params.radius_tolerance_mm {
        return Err(CalibrateError::FittedRadiusFar {
            label: label.clone(),
            radius_mm: vals["radius_mm"][0],
            radius_nominal_mm: radius_mm,
            tolerance_mm: params.radius_tolerance_mm,
        }
        .into());
    }
    let (held, mut free) = mount_dofs(&setup.free_rot, &setup.free_tr);
    if tilt_prior_deg > 0.0 {
        let what = if widened.is_empty() {
            format!(" (prior {} deg about nominal)", g3(tilt_prior_deg))
        } else {
            format!(
                " (prior {} deg about nominal, widened from the mount's tolerance {} deg: {widened})",
                g3(tilt_prior_deg),
                crate::calibrate::error::py(params.tilt_prior_deg)
            )
        };
        for f in free.iter_mut() {
            if f.starts_with("rotation") {
                f.push_str(&what);
            }
        }
    }
    let widened_note = if widened.is_empty() {
        String::new()
    } else {
        format!(
            "cross-section laser tilt: prior widened from the mount's tolerance --tilt-prior-deg {} to {} deg: {widened}",
            crate::calibrate::error::py(params.tilt_prior_deg),
            g3(tilt_prior_deg)
        )
    };
    Ok(CrossSection {
        fits,
        stations,
        paper,
        fit,
        vals,
        std,
        radius_second_order_std: second,
        held,
        free,
        widened_note,
        tilt_prior_used_deg: tilt_prior_deg,
    })
}

/// Marginal covariance of the cylinder (c_y, c_z, w_y, w_z, r): the last 5 rows/columns.
pub(crate) fn cylinder_covariance(fit: &JointFit) -> DMatrix<f64> {
    let n = fit.covariance.nrows();
    fit.covariance.view((n - 5, n - 5), (5, 5)).into_owned()
}
