//! The hand-eye stage from arrays (no Python) against analytic truth: synthetic marker sets with
//! a known `T_robot_table`, injected detection and drilling noise, permuted hole lists, a bad
//! marker, and the layouts the stage must refuse (a repeating hole pattern listed in part,
//! collinear markers, angles in degrees, a narrow drilling arc). Frames and units as
//! `cvrepair::handeye`: holes in S0 (mm), markers in the robot frame (mm), angles rad.

use cvrepair::frames::rx;
use cvrepair::handeye::{self, HandEyeError, HandEyeParams, HoleCentre, HoleView, MarkerTable, PoseErrors};
use nalgebra::{Matrix3, Matrix4, Rotation3, Vector3};

mod common;
use common::Noise;

fn rigid(rpy: (f64, f64, f64), t: [f64; 3]) -> Matrix4<f64> {
    let r = Rotation3::from_euler_angles(rpy.0, rpy.1, rpy.2);
    let mut m = Matrix4::identity();
    m.fixed_view_mut::<3, 3>(0, 0).copy_from(r.matrix());
    m.fixed_view_mut::<3, 1>(0, 3).copy_from(&Vector3::from(t));
    m
}

fn apply(t: &Matrix4<f64>, p: &Vector3<f64>) -> Vector3<f64> {
    t.fixed_view::<3, 3>(0, 0) * p + t.fixed_view::<3, 1>(0, 3)
}

fn true_t_robot_table() -> Matrix4<f64> {
    rigid((0.02, -0.01, 1.6), [612.0, -95.0, -310.0])
}

fn t_table_stage() -> Matrix4<f64> {
    rigid((0.0004, -0.0003, 0.0002), [0.3, -0.2, 0.1])
}

/// Covariance of each detected centre, S0 (axial, and the two across the part), mm^2.
fn centre_cov() -> Matrix3<f64> {
    Matrix3::from_diagonal(&Vector3::new(0.02_f64.powi(2), 0.03_f64.powi(2), 0.01_f64.powi(2)))
}

struct Cell {
    holes: Vec<HoleCentre>,
    markers: MarkerTable,
    /// Hole index of each marker in `holes`.
    truth: Vec<usize>,
}

/// The part's axis sits this far off the stage axis (y, z of S0, mm), as a mounted part's does:
/// it breaks the quarter-turn symmetry of a repeating hole pattern.
const ECC: (f64, f64) = (0.6, -0.4);

/// Holes on a 25 mm cylinder about a line parallel to x_S0 at (axial mm, angle deg), marker i
/// drilled as hole `i` at stage reading `layout[i].2` rad; centres perturbed by `centre_scale` x `centre_cov`'s std and the drill by
/// `drill_mm` per axis. `holes` is the detection's list, in the permuted order `perm`.
fn cell(layout: &[(f64, f64, f64)], centre_scale: f64, drill_mm: f64, noise: &mut Noise, perm: &[usize]) -> Cell {
    let t_rt = true_t_robot_table();
    let t_ts = t_table_stage();
    let l = centre_cov().map(f64::sqrt);
    let n = layout.len();
    let true_s0: Vec<Vector3<f64>> =
        layout.iter().map(|&(s, phi, _)| Vector3::new(s, ECC.0 + 25.0 * phi.to_radians().cos(), ECC.1 + 25.0 * phi.to_radians().sin())).collect();
    let mut holes = vec![HoleCentre { centre_s0: [0.0; 3], cov_s0: centre_cov() }; n];
    let mut truth = vec![0; n];
    for (j, &pj) in perm.iter().enumerate() {
        let d = l * Vector3::new(noise.normal(), noise.normal(), noise.normal()) * centre_scale;
        let c = true_s0[pj] + d;
        holes[j].centre_s0 = [c[0], c[1], c[2]];
        truth[pj] = j;
    }
    let mut c_robot = Vec::new();
    let mut theta = Vec::new();
    for (i, &(_, _, th)) in layout.iter().enumerate() {
        let c_t = apply(&(t_ts * rx(th)), &true_s0[i]);
        let c_r = apply(&t_rt, &c_t) + Vector3::new(noise.normal(), noise.normal(), noise.normal()) * drill_mm;
        c_robot.push([c_r[0], c_r[1], c_r[2]]);
        theta.push(th);
    }
    let ids = (0..n as i64).collect();
    Cell { holes, markers: MarkerTable { ids, c_robot, theta, file: "synthetic markers".into() }, truth }
}

/// Stage reading of marker k, rad: a few readings, as a robot drilling from one side would use.
fn drill_theta(k: usize) -> f64 {
    0.15 * (k % 5) as f64
}

/// 16 holes over -30..153 deg along 70 mm, no two alike (a part whose holes do not repeat).
fn spread_layout() -> Vec<(f64, f64, f64)> {
    (0..16)
        .map(|k| (8.0 + 4.6 * k as f64 + 0.7 * ((k * 7) % 5) as f64, -30.0 + 12.0 * k as f64 + 3.0 * ((k * 3) % 4) as f64, drill_theta(k)))
        .collect()
}

fn errors(fit: &handeye::HandEyeFit) -> (Vector3<f64>, Vector3<f64>) {
    let t = Matrix4::from_fn(|r, c| fit.T_robot_table[r][c]);
    let truth = true_t_robot_table();
    let r_err = truth.fixed_view::<3, 3>(0, 0).transpose() * t.fixed_view::<3, 3>(0, 0);
    let w = handeye::rotation_vector(&r_err);
    (Vector3::from(w).map(f64::to_degrees), t.fixed_view::<3, 1>(0, 3) - truth.fixed_view::<3, 1>(0, 3))
}

#[test]
fn exact_markers_give_the_true_transform() {
    let layout = spread_layout();
    let perm: Vec<usize> = (0..16).map(|k| (k * 5 + 3) % 16).collect();
    let c = cell(&layout, 0.0, 0.0, &mut Noise(1), &perm);
    let fit = handeye::solve(&c.holes, &c.markers, &t_table_stage(), &HandEyeParams::default(), None).expect("accepted");
    let (dr, dt) = errors(&fit);
    assert!(dr.norm() < 1e-9 && dt.norm() < 1e-7, "{dr} {dt}");
    assert_eq!(fit.n_markers_used, 16);
    assert!(fit.rms_residual_mm < 1e-8);
    for m in &fit.markers {
        assert_eq!(m.hole, Some(c.truth[m.marker_id as usize]), "marker {} matched to the wrong hole", m.marker_id);
    }
}

#[test]
fn noisy_markers_recover_the_transform_within_the_reported_std() {
    let layout = spread_layout();
    let perm: Vec<usize> = (0..16).rev().collect();
    let mut worst = 0.0_f64;
    for seed in 1..=6u64 {
        let c = cell(&layout, 1.0, 0.02, &mut Noise(seed * 7919), &perm);
        let fit = handeye::solve(&c.holes, &c.markers, &t_table_stage(), &HandEyeParams::default(), None).expect("accepted");
        for m in &fit.markers {
            assert_eq!(m.hole, Some(c.truth[m.marker_id as usize]));
        }
        assert_eq!(fit.n_markers_used, 16);
        let (dr, dt) = errors(&fit);
        let u = &fit.uncertainty;
        for k in 0..3 {
            // about the table axes: rotation error R_true^T R is the table-frame rotation vector
            worst = worst.max(dr[k].abs() / u.rotation_std_deg[k]);
            assert!(dr[k].abs() <= 4.0 * u.rotation_std_deg[k], "seed {seed} axis {k}: {} > 4 x {}", dr[k], u.rotation_std_deg[k]);
            assert!(dt[k].abs() <= 4.0 * u.translation_std_mm[k] + 0.02, "seed {seed}: translation {} vs std {}", dt[k], u.translation_std_mm[k]);
        }
        assert!(dr.norm() < 0.1, "{dr}");
        assert!(fit.loo_rms_mm.unwrap() >= fit.rms_residual_mm);
        assert!(fit.assignment.runner_up_excess_sigma2.is_none_or(|x| x > 25.0));
    }
    assert!(worst > 0.05, "the reported std is far larger than the error: {worst}");
}

#[test]
fn a_displaced_marker_is_rejected_as_an_outlier() {
    let layout = spread_layout();
    let perm: Vec<usize> = (0..16).collect();
    let mut c = cell(&layout, 1.0, 0.02, &mut Noise(5), &perm);
    c.markers.c_robot[4][1] += 1.6; // within match_tol_mm, far beyond the noise
    let fit = handeye::solve(&c.holes, &c.markers, &t_table_stage(), &HandEyeParams::default(), None).expect("accepted");
    let m4 = fit.markers.iter().find(|m| m.marker_id == 4).unwrap();
    assert!(!m4.used && m4.status == "outlier", "{m4:?}");
    assert_eq!(fit.n_markers_used, 15);
    let (dr, dt) = errors(&fit);
    assert!(dr.norm() < 0.1 && dt.norm() < 0.1, "{dr} {dt}");
}

/// The marker part's pattern: 4 rings 20 mm apart, 4 holes a quarter turn apart.
fn repeating_layout() -> Vec<(f64, f64, f64)> {
    (0..16).map(|k| (10.0 + 20.0 * (k / 4) as f64, 90.0 * (k % 4) as f64 + 10.0, drill_theta(k))).collect()
}

#[test]
fn a_partial_list_of_a_repeating_pattern_is_refused_as_ambiguous() {
    let layout = repeating_layout();
    let perm: Vec<usize> = (0..16).collect();
    let full = cell(&layout, 1.0, 0.02, &mut Noise(3), &perm);
    // All 16: unique.
    let fit = handeye::solve(&full.holes, &full.markers, &t_table_stage(), &HandEyeParams::default(), None).expect("all 16 accepted");
    assert!(fit.assignment.runner_up_excess_sigma2.unwrap() > 25.0);
    // The first 8 (rings 1-2) fit rings 2-3 and 3-4 as well.
    let first8 = MarkerTable {
        ids: full.markers.ids[..8].to_vec(),
        c_robot: full.markers.c_robot[..8].to_vec(),
        theta: full.markers.theta[..8].to_vec(),
        file: "first 8".into(),
    };
    let err = handeye::solve(&full.holes, &first8, &t_table_stage(), &HandEyeParams::default(), None).unwrap_err();
    let ambiguity = match &err {
        HandEyeError::AmbiguousAssignment { ambiguity, .. } => ambiguity.clone(),
        HandEyeError::RotationUndetermined { ambiguity: Some(a), .. } => a.clone(),
        other => panic!("expected an ambiguous assignment, got {other:?}"),
    };
    assert!(ambiguity.runner_up_excess_sigma2 < ambiguity.margin_sigma2, "{ambiguity:?}");
    assert!(ambiguity.n_fitting >= 3, "{ambiguity:?}");
    // The placements are whole rings apart (20 mm; which of the three is "best" is a tie).
    let rings = ambiguity.max_translation_apart_mm / 20.0;
    assert!(rings.round() >= 1.0 && (rings - rings.round()).abs() * 20.0 < 0.5, "{ambiguity:?}");
    assert!(err.to_string().contains("ambiguous"));
    let e: cvrepair::Error = err.into();
    match e {
        cvrepair::Error::Refused(r) => assert!(r.reason == "ambiguous_assignment" || r.reason == "rotation_undetermined"),
        other => panic!("{other:?}"),
    }
}

#[test]
fn collinear_and_too_few_markers_are_refused_before_matching() {
    let line: Vec<[f64; 3]> = (0..6).map(|k| [10.0 * k as f64, 0.001 * k as f64, 0.0]).collect();
    match handeye::check_marker_geometry(&line, "line", 0.02) {
        Err(HandEyeError::CollinearMarkers { ratio, limit, .. }) => assert!(ratio < limit),
        other => panic!("{other:?}"),
    }
    match handeye::check_marker_geometry(&line[..2], "two", 0.02) {
        Err(HandEyeError::TooFewMarkers { n_markers: 2, needed: 3, .. }) => {}
        other => panic!("{other:?}"),
    }
}

#[test]
fn angles_in_degrees_are_refused() {
    let layout = spread_layout();
    let perm: Vec<usize> = (0..16).collect();
    let mut c = cell(&layout, 1.0, 0.02, &mut Noise(9), &perm);
    for t in &mut c.markers.theta {
        *t = t.to_degrees();
    }
    let err = handeye::solve(&c.holes, &c.markers, &t_table_stage(), &HandEyeParams::default(), None).unwrap_err();
    assert!(
        matches!(err, HandEyeError::AnglesLookLikeDegrees { .. } | HandEyeError::AnglesBeyondTwoPi { .. }),
        "{err:?}"
    );
    assert!(err.to_string().contains("degrees"));
}

#[test]
fn a_narrow_drilling_arc_leaves_the_rotation_undetermined() {
    // 16 holes over 40..50 deg along 75 mm, all drilled at one stage reading: the markers span
    // 4 mm across their line, so the rotation about it is weak (not collinear: ratio > 0.02).
    let layout: Vec<(f64, f64, f64)> = (0..16).map(|k| (10.0 + 5.0 * k as f64, 40.0 + 10.0 * ((k * 7) % 16) as f64 / 15.0, 0.0)).collect();
    let perm: Vec<usize> = (0..16).collect();
    let c = cell(&layout, 1.0, 0.02, &mut Noise(2), &perm);
    match handeye::solve(&c.holes, &c.markers, &t_table_stage(), &HandEyeParams::default(), None) {
        Err(HandEyeError::RotationUndetermined { std_deg, limit_deg, axis_T, .. }) => {
            assert!(std_deg > limit_deg, "{std_deg} {limit_deg}");
            assert!(axis_T[0].abs() > 0.9, "the weak axis is the line of the markers (x): {axis_T:?}");
        }
        other => panic!("expected RotationUndetermined, got {other:?}"),
    }
}

#[test]
fn the_laser_mounts_axial_std_enters_the_translation_std() {
    // A laser pose known to 0.9 mm along the stage axis moves every hole by the same axial
    // amount: to first order T_robot_table's translation moves by R_robot_table x_T * 0.9 mm.
    let layout = spread_layout();
    let perm: Vec<usize> = (0..16).collect();
    let c = cell(&layout, 1.0, 0.02, &mut Noise(4), &perm);
    let t_ts = t_table_stage();
    let t_tl = rigid((0.0, 0.0, 0.0), [0.0, 0.0, 120.0]);
    let mut tl_std = Matrix4::zeros();
    tl_std[(0, 3)] = 0.9;
    let pe = PoseErrors { t_table_stage: t_ts, t_table_stage_std: Matrix4::zeros(), t_table_laser: vec![t_tl], t_table_laser_std: vec![tl_std] };
    let views: Vec<HoleView> = c
        .holes
        .iter()
        .map(|h| HoleView { theta_scan: std::f64::consts::FRAC_PI_2 - h.centre_s0[2].atan2(h.centre_s0[1]), station: 0 })
        .collect();
    let base = handeye::solve(&c.holes, &c.markers, &t_ts, &HandEyeParams::default(), None).unwrap();
    let with = handeye::solve(&c.holes, &c.markers, &t_ts, &HandEyeParams::default(), Some((&pe, &views))).unwrap();
    let part = with.calibration_pose_std.as_ref().expect("pose part reported");
    assert_eq!(part.n_pose_parameters, 1);
    let r_x = true_t_robot_table().fixed_view::<3, 1>(0, 0).into_owned() * 0.9;
    for k in 0..3 {
        let expected = r_x[k].abs();
        assert!((part.translation_std_mm[k] - expected).abs() < 0.01 * 0.9 + 1e-3, "axis {k}: {} vs {expected}", part.translation_std_mm[k]);
        let total = (base.uncertainty.translation_std_mm[k].powi(2) + part.translation_std_mm[k].powi(2)).sqrt();
        assert!((part.total_translation_std_mm[k] - total).abs() < 1e-3 * total.max(1e-3));
        // the detection figures (and the refusal on them) are unchanged
        assert_eq!(with.uncertainty.translation_std_mm[k], base.uncertainty.translation_std_mm[k]);
    }
    // An axial shift of every hole is a translation: it adds (next to) no rotation std.
    assert!(part.rotation_std_deg.iter().all(|&s| s < 0.01), "{:?}", part.rotation_std_deg);
    assert_eq!(with.T_robot_table, base.T_robot_table);
    // The stage's position across its axis known to 0.2 mm (the laser calibrated against it moves
    // along): every table-frame centre moves by it, so T_robot_table's translation by R y_T 0.2 mm.
    let mut ts_std = Matrix4::zeros();
    ts_std[(1, 3)] = 0.2;
    let pe = PoseErrors { t_table_stage_std: ts_std, t_table_laser_std: vec![Matrix4::zeros()], ..pe };
    let stage = handeye::solve(&c.holes, &c.markers, &t_ts, &HandEyeParams::default(), Some((&pe, &views))).unwrap();
    let part = stage.calibration_pose_std.as_ref().unwrap();
    let r_y = true_t_robot_table().fixed_view::<3, 1>(0, 1).into_owned() * 0.2;
    for k in 0..3 {
        assert!((part.translation_std_mm[k] - r_y[k].abs()).abs() < 0.002, "axis {k}: {} vs {}", part.translation_std_mm[k], r_y[k].abs());
    }
}

#[test]
fn umeyama_and_the_weighted_fit_agree_on_isotropic_weights() {
    let mut noise = Noise(17);
    let t = true_t_robot_table();
    let src: Vec<[f64; 3]> = (0..10).map(|_| [noise.normal() * 30.0, noise.normal() * 30.0, noise.normal() * 30.0]).collect();
    let dst: Vec<[f64; 3]> = src
        .iter()
        .map(|p| {
            let q = apply(&t, &Vector3::from(*p)) + Vector3::new(noise.normal(), noise.normal(), noise.normal()) * 0.05;
            [q[0], q[1], q[2]]
        })
        .collect();
    let a = handeye::umeyama(&src, &dst, None);
    let info = vec![Matrix3::identity(); src.len()];
    let b = handeye::weighted_rigid(&src, &dst, &info, None).unwrap();
    assert!((a - b).amax() < 1e-9, "{}", (a - b).amax());
    assert!(matches!(handeye::weighted_rigid(&src[..2], &dst[..2], &info[..2], None), Err(HandEyeError::InvalidPointPairs { .. })));
}
