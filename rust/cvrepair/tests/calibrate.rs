//! The calibration stage from arrays (no Python): synthetic profiles of a cylinder (the
//! standard, tilted and offset against the rotation axis) cut by tilted laser planes, made here
//! by ray casting, with the analytic truth (radius, alpha_rc, d_rc, eccentricities, the laser
//! poses and the axis in each laser frame). Frames per CONVENTIONS; the true T_table_stage is
//! the identity, so S = T.

use cvrepair::calibrate::{calibrate, CalibrateParams, Calibration, ScanInput, ScanMeta};
use cvrepair::{Error, Result};
use nalgebra::{Matrix3, Matrix4, Rotation3, Unit, Vector3, Vector4};

const RADIUS: f64 = 25.0;
/// Centre line at theta = 0 in S: (c_y, c_z) at x_S = 0, slopes (w_y, w_z).
const CENTRE: [f64; 4] = [0.35, -0.45, 0.004, -0.003];

struct Rng(u64);
impl Rng {
    fn uniform(&mut self) -> f64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
    fn normal(&mut self) -> f64 {
        let (u1, u2) = (self.uniform().max(1e-300), self.uniform());
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }
}

fn rigid(r: Matrix3<f64>, t: Vector3<f64>) -> Matrix4<f64> {
    let mut m = Matrix4::identity();
    m.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
    m.fixed_view_mut::<3, 1>(0, 3).copy_from(&t);
    m
}

fn rotation(axis: [f64; 3], deg: f64) -> Matrix3<f64> {
    *Rotation3::from_axis_angle(&Unit::new_normalize(Vector3::from(axis)), deg.to_radians()).matrix()
}

fn rx(theta: f64) -> Matrix4<f64> {
    rigid(*Rotation3::from_axis_angle(&Vector3::x_axis(), theta).matrix(), Vector3::zeros())
}

/// Cross-section scanner 80 mm above the axis at x_S = s: laser plane x_S = s, rays along -z_S.
fn nominal_cross(s: f64) -> Matrix4<f64> {
    rigid(Matrix3::new(0.0, 1.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, 1.0), Vector3::new(s, 0.0, 80.0))
}

/// Longitudinal scanner 80 mm above the axis at x_S = 70: its laser line along x_S.
fn nominal_long() -> Matrix4<f64> {
    rigid(Matrix3::identity(), Vector3::new(70.0, 0.0, 80.0))
}

/// Chamfer of the standard with an axial datum: its centre line ends at this distance from its
/// point at x_S = 0 (x_P, mm), and the last CHAMFER_MM[0] mm lose CHAMFER_MM[1] mm of radius.
const DATUM_END_MM: f64 = 97.0;
const CHAMFER_MM: [f64; 2] = [3.0, 1.0];

/// The standard's meridian with the chamfer (x_P, r; mm).
fn chamfer_meridian() -> cvrepair::axial_datum::Meridian {
    let start = DATUM_END_MM - CHAMFER_MM[0];
    cvrepair::axial_datum::Meridian { x_mm: vec![0.0, start, DATUM_END_MM], r_mm: vec![RADIUS, RADIUS, RADIUS - CHAMFER_MM[1]] }
}

/// Profiles of the true cylinder seen by laser poses `poses` (true `T_S_L`), `per_station`
/// profiles over `turn` revolutions per station, `p` rays from x_L = -half..half along -z_L,
/// depth noise `sigma` mm (NaN where a ray misses). `chamfer_origin`: the standard ends with
/// the chamfer DATUM_END_MM along its centre line from the line's point at x_S = this (hits past
/// the cylinder found by marching along the ray); None: an endless cylinder.
#[allow(clippy::too_many_arguments)]
fn scan(poses: &[Matrix4<f64>], per_station: usize, turn: f64, p: usize, half: f64, sigma: f64,
        chamfer_origin: Option<f64>, rng: &mut Rng) -> (Vec<f32>, Vec<f32>, Vec<f64>, Vec<i32>) {
    let u = Vector3::new(1.0, CENTRE[2], CENTRE[3]).normalize();
    let c0 = Vector3::new(0.0, CENTRE[0], CENTRE[1]);
    let (mut xs, mut zs, mut th, mut st) = (vec![], vec![], vec![], vec![]);
    for (k, t_s_l) in poses.iter().enumerate() {
        for i in 0..per_station {
            let theta = turn * 2.0 * std::f64::consts::PI * i as f64 / per_station as f64 + 0.3 + k as f64;
            // Laser to the part's frame at theta = 0 (q = Rx(-theta) p_S).
            let t = rx(-theta) * t_s_l;
            for j in 0..p {
                let x = -half + 2.0 * half * j as f64 / (p - 1) as f64;
                let o = (t * Vector4::new(x, 0.0, 0.0, 1.0)).xyz();
                let d = (t * Vector4::new(0.0, 0.0, -1.0, 0.0)).xyz();
                let (a0, b0) = ((o - c0).cross(&u), d.cross(&u));
                let (qa, qb, qc) = (b0.dot(&b0), 2.0 * a0.dot(&b0), a0.dot(&a0) - RADIUS * RADIUS);
                let disc = qb * qb - 4.0 * qa * qc;
                let mut hit = if disc < 0.0 { None } else { Some((-qb - disc.sqrt()) / (2.0 * qa)) };
                let axial = |t: f64| (o + d * t - c0).dot(&u) - chamfer_origin.unwrap_or(0.0) / u.x;
                if let (Some(_), Some(tc)) = (chamfer_origin, hit) {
                    if axial(tc) > DATUM_END_MM - CHAMFER_MM[0] {
                        // Outside (> 0) or inside (< 0) the chamfered standard at ray length t.
                        let g = |t: f64| {
                            let q = o + d * t - c0 - u * (chamfer_origin.unwrap_or(0.0) / u.x);
                            let a = axial(t);
                            if a > DATUM_END_MM {
                                return 1.0;
                            }
                            let f = RADIUS - CHAMFER_MM[1] * ((a - DATUM_END_MM + CHAMFER_MM[0]) / CHAMFER_MM[0]).max(0.0);
                            (q - u * a).norm() - f
                        };
                        let steps = (0..2000).map(|i| tc + 0.005 * i as f64);
                        hit = steps.clone().zip(steps.skip(1)).find(|&(_, b)| g(b) < 0.0).map(|(mut lo, mut hi)| {
                            for _ in 0..50 {
                                let mid = 0.5 * (lo + hi);
                                if g(mid) < 0.0 { hi = mid } else { lo = mid }
                            }
                            0.5 * (lo + hi)
                        });
                    }
                }
                match hit {
                    None => {
                        xs.push(f32::NAN);
                        zs.push(f32::NAN);
                    }
                    Some(hit) => {
                        xs.push(x as f32);
                        zs.push((-hit + sigma * rng.normal()) as f32);
                    }
                }
            }
            th.push(theta);
            st.push(k as i32);
        }
    }
    (xs, zs, th, st)
}

struct Cell {
    cross_true: Vec<Matrix4<f64>>,
    long_true: Matrix4<f64>,
}

fn cell() -> Cell {
    cell_tilted(0.6)
}

/// A slide tilted `tilt_deg` (the laser planes are not perpendicular to the axis) with lateral
/// errors per station; the first station's pose is the gauge, so it carries the tilt only.
fn cell_tilted(tilt_deg: f64) -> Cell {
    let tilt = rotation([0.0, 0.6, 0.8], tilt_deg);
    let cross_true = [40.0, 90.0, 140.0]
        .iter()
        .enumerate()
        .map(|(k, &s)| {
            let n = nominal_cross(s);
            let r = tilt * n.fixed_view::<3, 3>(0, 0);
            let t = n.fixed_view::<3, 1>(0, 3).into_owned() + Vector3::new(0.0, 0.05 * k as f64, -0.04 * k as f64);
            rigid(r, t)
        })
        .collect();
    let n = nominal_long();
    let r = rotation([0.3, 1.0, 0.5], 0.35) * n.fixed_view::<3, 3>(0, 0);
    let long_true = rigid(r, n.fixed_view::<3, 1>(0, 3).into_owned() + Vector3::new(0.2, 0.15, -0.1));
    Cell { cross_true, long_true }
}

struct Scans {
    cross: (Vec<f32>, Vec<f32>, Vec<f64>, Vec<i32>),
    long: (Vec<f32>, Vec<f32>, Vec<f64>, Vec<i32>),
}

fn meta(kind: &str, mount: &str, noise: f64) -> ScanMeta {
    ScanMeta {
        label: format!("{mount}.h5"),
        kind: kind.into(),
        mount: mount.into(),
        part_name: "standard".into(),
        cad: "standard.stl".into(),
        depth_noise_mm: Some(noise),
        ..ScanMeta::default()
    }
}

const P_CROSS: usize = 300;
const P_LONG: usize = 300;

fn make_scans(c: &Cell, sigma: f64, stations: usize, turn: f64) -> Scans {
    let mut rng = Rng(0x9e3779b97f4a7c15);
    Scans {
        cross: scan(&c.cross_true[..stations], 240, turn, P_CROSS, 18.0, sigma, None, &mut rng),
        long: scan(&[c.long_true], 240, 1.0, P_LONG, 30.0, sigma, None, &mut rng),
    }
}

fn run(s: &Scans, stations: usize, claimed_noise: f64, params: &CalibrateParams) -> Result<Calibration> {
    run_mounts(s, stations, claimed_noise, params, 2)
}

fn run_mounts(s: &Scans, stations: usize, claimed_noise: f64, params: &CalibrateParams, mounts: usize) -> Result<Calibration> {
    let (cx, cz, ct, cs) = &s.cross;
    let (lx, lz, lt, ls) = &s.long;
    let inputs = [
        ScanInput {
            x: cx,
            z: cz,
            profiles: ct.len(),
            points_per_profile: P_CROSS,
            theta: ct,
            station: cs,
            t_table_laser_nominal: [40.0, 90.0, 140.0][..stations].iter().map(|&s| nominal_cross(s)).collect(),
            t_stage_part0_nominal: Matrix4::identity(),
            meta: meta("cross_section", "cross-section slide", claimed_noise),
        },
        ScanInput {
            x: lx,
            z: lz,
            profiles: lt.len(),
            points_per_profile: P_LONG,
            theta: lt,
            station: ls,
            t_table_laser_nominal: vec![nominal_long()],
            t_stage_part0_nominal: Matrix4::identity(),
            meta: meta("longitudinal", "longitudinal", claimed_noise),
        },
    ];
    calibrate(&inputs[..mounts], RADIUS, params, "test")
}

/// The truth's gauge-free figures.
fn alpha_rc_deg() -> f64 {
    CENTRE[2].hypot(CENTRE[3]).atan().to_degrees()
}
fn d_rc_mm() -> f64 {
    (CENTRE[0] * CENTRE[3] - CENTRE[1] * CENTRE[2]).abs() / CENTRE[2].hypot(CENTRE[3])
}
fn laser_normal_tilt_deg(t: &Matrix4<f64>) -> f64 {
    t[(0, 1)].abs().min(1.0).acos().to_degrees()
}
fn crossing(t: &Matrix4<f64>) -> f64 {
    let n = Vector3::new(t[(0, 1)], t[(1, 1)], t[(2, 1)]);
    n.dot(&Vector3::new(t[(0, 3)], t[(1, 3)], t[(2, 3)])) / n.x
}
/// Axis of the stage in a laser frame: direction, trace angle (deg), trace height (mm).
fn axis_trace(t_s_l: &Matrix4<f64>) -> (Vector3<f64>, f64, f64) {
    let t_l_s = t_s_l.try_inverse().unwrap();
    let d = Vector3::new(t_l_s[(0, 0)], t_l_s[(1, 0)], t_l_s[(2, 0)]);
    let p = (t_l_s * Vector4::new(t_s_l[(0, 3)], 0.0, 0.0, 1.0)).xyz();
    let q = p + d * (-p.x / d.x);
    (d, d.z.atan2(d.x).to_degrees(), q.z)
}

fn check_close(what: &str, est: f64, truth: f64, tol: f64) {
    assert!((est - truth).abs() <= tol, "{what}: estimate {est} truth {truth} (|error| {} > tolerance {tol})", (est - truth).abs());
}

#[test]
fn noise_free_profiles_give_the_truth() {
    let c = cell();
    let s = make_scans(&c, 0.0, 3, 1.0);
    let cal = run(&s, 3, 0.0, &CalibrateParams::default()).unwrap();
    // float32 profiles carry ~5e-6 mm of rounding at 80 mm: the estimates match to well below
    // anything a noisy scan could resolve.
    check_close("radius", cal.radius_mm, RADIUS, 2e-5);
    check_close("alpha_rc", cal.axis.alpha_rc_deg.unwrap(), alpha_rc_deg(), 2e-4);
    check_close("d_rc", cal.axis.d_rc_mm.unwrap(), d_rc_mm(), 2e-4);
    for (k, t) in c.cross_true.iter().enumerate() {
        let sk = crossing(t);
        let e = (CENTRE[0] + CENTRE[2] * sk).hypot(CENTRE[1] + CENTRE[3] * sk);
        check_close(&format!("eccentricity {k}"), cal.axis.eccentricity_mm[k], e, 2e-5);
    }
    let xs = cal.mounts.get("cross-section slide").unwrap();
    check_close("cross-section laser tilt", xs.laser_tilt_deg, laser_normal_tilt_deg(&c.cross_true[0]), 2e-3);
    let lo = cal.mounts.get("longitudinal").unwrap();
    let (_, angle, height) = axis_trace(&c.long_true);
    let tr = lo.axis_trace.as_ref().unwrap();
    check_close("trace angle", tr.angle_deg, angle, 1e-4);
    check_close("trace height", tr.height_mm, height, 1e-4);
    assert!(cal.methods.paper.per_station.len() == 3 && cal.compensation.0.len() == 2);
    let after = &cal.compensation.get("longitudinal").unwrap().after;
    assert!(after.systematic_rms_mm < 1e-3, "calibrated chain leaves {} mm", after.systematic_rms_mm);
}

#[test]
fn noisy_profiles_give_the_truth_within_the_reported_std() {
    let sigma = 0.02;
    let c = cell();
    let s = make_scans(&c, sigma, 3, 1.0);
    let cal = run(&s, 3, sigma, &CalibrateParams::default()).unwrap();
    let n_cross = s.cross.1.iter().filter(|v| v.is_finite()).count() as f64;
    // The radius is seen by every point: its std is a few sigma / sqrt(N) (the short arcs
    // correlate it with the centre), never the noise itself.
    assert!(cal.radius_mm_std > 0.3 * sigma / n_cross.sqrt() && cal.radius_mm_std < 30.0 * sigma / n_cross.sqrt(),
            "radius std {} for sigma / sqrt(N) = {}", cal.radius_mm_std, sigma / n_cross.sqrt());
    check_close("radius", cal.radius_mm, RADIUS, 4.0 * cal.radius_mm_std);
    check_close("alpha_rc", cal.axis.alpha_rc_deg.unwrap(), alpha_rc_deg(), 4.0 * cal.axis.alpha_rc_deg_std.unwrap());
    check_close("d_rc", cal.axis.d_rc_mm.unwrap(), d_rc_mm(), 4.0 * cal.axis.d_rc_mm_std.unwrap());
    assert!(cal.axis.alpha_rc_deg_std.unwrap() < 0.01 && cal.axis.d_rc_mm_std.unwrap() < 0.01);
    for (k, t) in c.cross_true.iter().enumerate() {
        let sk = crossing(t);
        let e = (CENTRE[0] + CENTRE[2] * sk).hypot(CENTRE[1] + CENTRE[3] * sk);
        check_close(&format!("eccentricity {k}"), cal.axis.eccentricity_mm[k], e, 4.0 * cal.axis.eccentricity_mm_std[k]);
    }
    let xs = cal.mounts.get("cross-section slide").unwrap();
    check_close("cross-section tilt", xs.laser_tilt_deg, laser_normal_tilt_deg(&c.cross_true[0]), 4.0 * xs.laser_tilt_deg_std);
    let ratio = xs.residual_sigma_mm / sigma;
    assert!((0.85..1.15).contains(&ratio), "residual scale {} for injected noise {sigma}", xs.residual_sigma_mm);
    let lo = cal.mounts.get("longitudinal").unwrap();
    let (_, angle, height) = axis_trace(&c.long_true);
    let tr = lo.axis_trace.as_ref().unwrap();
    check_close("trace angle", tr.angle_deg, angle, 4.0 * tr.angle_deg_std);
    check_close("trace height", tr.height_mm, height, 4.0 * tr.height_mm_std);
    assert!(tr.angle_deg_std < 0.01 && tr.height_mm_std < 0.01, "{} {}", tr.angle_deg_std, tr.height_mm_std);
    // The paper's three-station combination sees the same misalignment, less precisely.
    check_close("paper alpha_rc", cal.methods.paper.alpha_rc_deg.unwrap(), alpha_rc_deg(), 0.02);
    let json = serde_json::to_value(&cal).unwrap();
    for key in ["T_table_stage", "T_stage_part0_std", "alpha_rc_deg", "eccentricity_station_x_mm", "mounts", "stations", "methods", "compensation"] {
        assert!(json.get(key).is_some(), "calibration.json lacks {key}");
    }
    assert!(json["mounts"]["longitudinal"]["axis_trace"]["height_mm_std"].is_number());
    assert!(json["mounts"]["cross-section slide"].get("axis_trace").is_none());
}

#[test]
fn one_station_reports_no_alpha_rc_and_says_why() {
    let c = cell();
    // The cross-section alone: a longitudinal line would see the standard's 0.29 deg tilt that a
    // single station holds at 0, and its fit is refused for that (its residual is not noise).
    let s = make_scans(&c, 0.01, 1, 1.0);
    let cal = run_mounts(&s, 1, 0.01, &CalibrateParams::default(), 1).unwrap();
    assert!(!cal.alpha_rc_observable && cal.axis.alpha_rc_deg.is_none() && cal.axis.d_rc_mm.is_none());
    assert!(cal.notes.iter().any(|n| n.contains("single cross-section station")), "{:?}", cal.notes);
    let e = (CENTRE[0] + CENTRE[2] * crossing(&c.cross_true[0])).hypot(CENTRE[1] + CENTRE[3] * crossing(&c.cross_true[0]));
    // The cylinder is held parallel to the axis; the true one is tilted by alpha_rc, which a
    // laser plane tilted by t against the axis sees as a centre shift of about R tan(alpha_rc)
    // sin(t) (0.0013 mm here) that the eccentricity's std does not carry.
    let held_w = RADIUS * alpha_rc_deg().to_radians().tan() * laser_normal_tilt_deg(&c.cross_true[0]).to_radians().sin();
    check_close("eccentricity", cal.axis.eccentricity_mm[0], e, 4.0 * cal.axis.eccentricity_mm_std[0] + held_w);
    let params = CalibrateParams { require_alpha_rc: true, ..CalibrateParams::default() };
    match run_mounts(&s, 1, 0.01, &params, 1) {
        Err(Error::Refused(r)) => assert_eq!(r.reason, "alpha_rc_unobservable"),
        other => panic!("expected a refusal, got {:?}", other.map(|c| c.radius_mm)),
    }
}

#[test]
fn refusals_carry_the_values_at_fault() {
    let c = cell();
    // Noise claimed 10x below the injected one: the fit's residual is not the scan's noise.
    let s = make_scans(&c, 0.02, 3, 1.0);
    match run(&s, 3, 0.002, &CalibrateParams::default()) {
        Err(Error::Refused(r)) => {
            assert_eq!(r.reason, "residual_too_large", "{}", r.message);
            let sigma = r.fields["sigma_mm"].as_f64().unwrap();
            assert!((sigma - 0.02).abs() < 0.003, "{sigma}");
            assert_eq!(r.fields["limit_mm"].as_f64().unwrap(), 0.003);
            assert_eq!(r.fields["noise_mm"].as_f64().unwrap(), 0.002);
            assert!(r.message.starts_with("cross-section slide.h5: the cylinder fit leaves"), "{}", r.message);
        }
        other => panic!("expected a refusal, got {:?}", other.map(|c| c.radius_mm)),
    }
    // A fifth of a revolution per station does not separate the axis from the part.
    let s = make_scans(&c, 0.01, 3, 0.2);
    match run(&s, 3, 0.01, &CalibrateParams::default()) {
        Err(Error::Refused(r)) => {
            assert_eq!(r.reason, "station_not_covered", "{}", r.message);
            assert_eq!(r.fields["station"], 0);
            assert!((r.fields["span_deg"].as_f64().unwrap() - 71.7).abs() < 0.5, "{}", r.fields);
            assert_eq!(r.fields["min_deg"].as_f64().unwrap(), 90.0);
        }
        other => panic!("expected a refusal, got {:?}", other.map(|c| c.radius_mm)),
    }
}

/// True x_S (mm) of the calibration's stage origin: the gauge keeps the cross-section's station 0
/// at its nominal pose, so the estimated table frame is the true one moved by
/// T_true_est = T_true_laser0 inv(T_nominal_laser0), and the stage origin is where the axis crosses
/// its x_T = 0 (the part origin, x_P = 0, lies there on the centre line).
fn gauge_origin(c: &Cell) -> f64 {
    let est_from_true = (c.cross_true[0] * nominal_cross(40.0).try_inverse().unwrap()).try_inverse().unwrap();
    let qx = |s: f64| (est_from_true * Vector4::new(s, 0.0, 0.0, 1.0)).x;
    -qx(0.0) / (qx(1.0) - qx(0.0))
}

/// x_S of the longitudinal laser origin: calibrated - true (mm; the true T_table_stage is the
/// identity), and the reported std.
fn axial_error(cal: &Calibration, c: &Cell) -> (f64, f64) {
    let t_ts = Matrix4::from_fn(|r, k| cal.T_table_stage[r][k]);
    let lo = cal.mounts.get("longitudinal").unwrap();
    let t_tl = Matrix4::from_fn(|r, k| lo.T_table_laser[0][r][k]);
    ((t_ts.try_inverse().unwrap() * t_tl)[(0, 3)] - c.long_true[(0, 3)], lo.T_table_laser_std[0][0][3])
}

#[test]
fn an_axial_datum_measures_the_longitudinal_mounts_position_along_the_axis() {
    // The standard ends in a 3 x 1 mm chamfer at x_P = 97 mm, inside the longitudinal line
    // (x_S 40-100); the cross-section stations at 40 and 90 mm see the cylinder only.
    let (c, sigma) = (cell(), 0.01);
    let mut rng = Rng(0x9e3779b97f4a7c15);
    let cross = scan(&c.cross_true[..2], 240, 1.0, P_CROSS, 18.0, sigma, None, &mut rng);
    let s0 = gauge_origin(&c);
    let long = scan(&[c.long_true], 240, 1.0, P_LONG, 30.0, sigma, Some(s0), &mut rng);
    let run_with = |meridian: Option<cvrepair::axial_datum::Meridian>| {
        let mut m_long = meta("longitudinal", "longitudinal", sigma);
        m_long.standard_meridian = meridian;
        m_long.x_pitch_mm = Some(60.0 / (P_LONG - 1) as f64);
        let inputs = [
            ScanInput {
                x: &cross.0,
                z: &cross.1,
                profiles: cross.2.len(),
                points_per_profile: P_CROSS,
                theta: &cross.2,
                station: &cross.3,
                t_table_laser_nominal: [40.0, 90.0].iter().map(|&s| nominal_cross(s)).collect(),
                t_stage_part0_nominal: Matrix4::identity(),
                meta: meta("cross_section", "cross-section slide", sigma),
            },
            ScanInput {
                x: &long.0,
                z: &long.1,
                profiles: long.2.len(),
                points_per_profile: P_LONG,
                theta: &long.2,
                station: &long.3,
                t_table_laser_nominal: vec![nominal_long()],
                t_stage_part0_nominal: Matrix4::identity(),
                meta: m_long,
            },
        ];
        calibrate(&inputs, RADIUS, &CalibrateParams::default(), "test")
    };
    let cal = run_with(Some(chamfer_meridian())).unwrap();
    let (err, std) = axial_error(&cal, &c);
    let err = err + s0;
    let rec = cal.mounts.get("longitudinal").unwrap().axial_position.as_ref().unwrap();
    let datum = rec.datum.as_ref().expect("the datum is located");
    assert!(rec.measured && datum.fit.n_points > 300, "{} flank points", datum.fit.n_points);
    assert!(err.abs() <= 3.0 * std && err.abs() <= 0.05, "axial error {err} mm, std {std} mm");
    assert!(std <= 0.05 && (rec.x_S_mm_std - std).abs() < 1e-12, "std {std}, record {}", rec.x_S_mm_std);
    check_close("recorded x_S", rec.x_S_mm, c.long_true[(0, 3)] - s0, 3.0 * std);
    // The noise part of the datum's std: sigma / tan(flank) / sqrt(n), the flank 18.4 deg.
    let noise_part = sigma * CHAMFER_MM[0] / CHAMFER_MM[1] / (datum.fit.n_points as f64).sqrt();
    check_close("datum noise std", datum.shift_std_noise_mm, noise_part, 0.3 * noise_part);
    assert!(!cal.notes.iter().any(|n| n.contains("not measured")), "{:?}", cal.notes);
    let after = &cal.compensation.get("longitudinal").unwrap().after;
    assert!(after.systematic_rms_mm < 0.05, "calibrated chain leaves {} mm", after.systematic_rms_mm);

    // A malformed meridian is an input error naming the field, before any fit.
    let bad = cvrepair::axial_datum::Meridian { x_mm: vec![0.0, 97.0, 94.0], r_mm: vec![RADIUS, RADIUS, 24.0] };
    match run_with(Some(bad)) {
        Err(Error::Input(m)) => assert!(m.contains("standard_meridian"), "{m}"),
        other => panic!("a decreasing meridian gave {:?}", other.map(|c| c.notes)),
    }

    // Without the CAD meridian the position is seen only through alpha_rc (here 0.29 deg, so to
    // about 0.05 mm) and its prior; the record carries the fit's std, and the notes say so.
    let plain = run_with(None).unwrap();
    let lo = plain.mounts.get("longitudinal").unwrap();
    let rec = lo.axial_position.as_ref().unwrap();
    assert!(!rec.measured && rec.datum.is_none() && rec.x_S_mm_std == lo.T_table_laser_std[0][0][3], "{rec:?}");
    assert!(plain.notes.iter().any(|n| n.contains("position along the rotation axis is not measured")), "{:?}", plain.notes);
}

/// The tilt-prior rule (docs/calibration.md, section 4) widens the cross-section laser's prior
/// exactly when the data alone (the fit without a prior) put its tilt outside the tolerance,
/// including where the prior's pull moves the fit with the prior across it (noisy profiles: the
/// tilt is seen to second order only, its data-only std here ~0.1-0.2 deg) and where the stage
/// decides from the fit with the prior without solving the data alone (`data_tilt_bound`).
#[test]
fn the_tilt_prior_widens_exactly_when_the_data_alone_leave_the_tolerance() {
    let tolerance = CalibrateParams::default().tilt_prior_deg;
    let data_only = CalibrateParams { tilt_prior_deg: 0.0, ..CalibrateParams::default() };
    let mut near = 0;
    for sigma in [0.004, 0.02] {
        for tilt in [0.3, 0.42, 0.46, 0.5, 0.54, 0.58, 0.7] {
            let s = make_scans(&cell_tilted(tilt), sigma, 3, 1.0);
            let free = run_mounts(&s, 3, sigma, &data_only, 1).unwrap();
            let data_tilt = free.mounts.get("cross-section slide").unwrap().laser_tilt_deg;
            let cal = run_mounts(&s, 3, sigma, &CalibrateParams::default(), 1).unwrap();
            let fit_tilt = cal.mounts.get("cross-section slide").unwrap().laser_tilt_deg;
            let widened = cal.notes.iter().any(|n| n.contains("prior widened"));
            assert_eq!(widened, data_tilt > tolerance,
                       "sigma {sigma} mm, true tilt {tilt} deg: data-only tilt {data_tilt} deg, fit {fit_tilt} deg, widened {widened}");
            if !widened && (data_tilt - fit_tilt).abs() > 0.002 {
                near += 1;
            }
        }
    }
    // The sweep must include fits the prior pulled measurably, or it would not test the bound.
    assert!(near >= 2, "only {near} fits kept their prior with a measurable pull");
}
