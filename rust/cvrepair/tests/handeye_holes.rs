//! Marker-hole detection from arrays (no Python) against analytic truth: a synthetic scan of a
//! cylinder (radius 60 mm, axis along +x off the origin) on a (profile, pixel) lattice of 0.1 mm,
//! with radial-walled holes 2 mm deep of radius 2.5 mm at known centres, a triangulation shadow
//! over one side of each floor (no return there), depth noise, isolated deep spikes and one hole
//! cut by the scan's end; and the inputs the detector refuses. Frames
//! and units as `cvrepair::handeye::holes`: points in S0, mm.

use cvrepair::handeye::{detect_holes, HandEyeError, HandEyeParams, HoleCloud, HoleRejection, HoleStatus, HoleWalls, ScanNoise};

const R: f64 = 60.0;
const AXIS_YZ: [f64; 2] = [0.4, -0.3];
const HOLE_R: f64 = 2.5;
const DEPTH: f64 = 2.0;
const PITCH: f64 = 0.1;
const DEPTH_NOISE: f64 = 0.02;
/// Axial range of the scan, mm.
const S_RANGE: (f64, f64) = (-20.0, 20.0);
/// (axial mm, azimuth rad) of the holes; the last one is cut by the scan's end.
const HOLES: [(f64, f64); 5] = [(-8.0, -0.25), (6.0, -0.1), (-3.0, 0.15), (10.0, 0.3), (19.5, 0.0)];

mod common;
use common::Noise;

struct Scan {
    points: Vec<[f64; 3]>,
    profile: Vec<i64>,
    index: Vec<i64>,
}

/// Width of the floor strip along each hole's +phi wall that the camera cannot see, mm.
const SHADOW_MM: f64 = 1.2;

/// One profile per azimuth step (arc 0.1 mm) over -0.5..0.5 rad, one pixel per 0.1 mm of the
/// axis; inside a hole (tangent distance below its radius) the sample is on the floor, except
/// in the shadowed strip, where the scanner returns nothing: the cavity's centroid is then
/// ~0.4 mm off the hole's centre toward -phi, and only the shadow labels put it back.
fn scan(spike_prob: f64) -> Scan {
    let mut rng = Noise(0x5eed_1234_abcd_ef01);
    let n_prof = (1.0 / (PITCH / R)).round() as i64;
    let n_pix = ((S_RANGE.1 - S_RANGE.0) / PITCH).round() as i64;
    let (mut points, mut profile, mut index) = (Vec::new(), Vec::new(), Vec::new());
    for pr in 0..n_prof {
        let phi = -0.5 + pr as f64 * PITCH / R;
        for px in 0..n_pix {
            let s = S_RANGE.0 + px as f64 * PITCH;
            let in_hole = HOLES.iter().any(|&(hs, hphi)| (s - hs).hypot(R * (phi - hphi).sin()) < HOLE_R);
            let shadowed = HOLES.iter().any(|&(hs, hphi)| {
                let y = R * (phi - hphi).sin();
                (s - hs).hypot(y) < HOLE_R && y > HOLE_R - SHADOW_MM
            });
            if shadowed {
                continue;
            }
            let mut rho = if in_hole { R - DEPTH } else { R } + DEPTH_NOISE * rng.normal();
            if rng.uniform() < spike_prob {
                rho -= 3.0;
            }
            points.push([s, AXIS_YZ[0] + rho * phi.cos(), AXIS_YZ[1] + rho * phi.sin()]);
            profile.push(pr);
            index.push(px);
        }
    }
    Scan { points, profile, index }
}

fn true_centre(hs: f64, hphi: f64) -> [f64; 3] {
    [hs, AXIS_YZ[0] + R * hphi.cos(), AXIS_YZ[1] + R * hphi.sin()]
}

fn params() -> HandEyeParams {
    HandEyeParams { hole_walls: HoleWalls::Radial, ..HandEyeParams::default() }
}

fn noise() -> ScanNoise {
    ScanNoise { depth_noise_mm: DEPTH_NOISE, lateral_jitter_mm: 0.0 }
}

#[test]
fn detected_centres_match_the_drilled_ones() {
    let sc = scan(0.001);
    let cloud = HoleCloud { points: &sc.points, profile: &sc.profile, index: &sc.index, rays: None };
    let det = detect_holes(&cloud, &params(), &noise()).expect("detection");
    assert!((det.cylinder.radius_mm - R).abs() < 0.005, "cylinder radius {}", det.cylinder.radius_mm);
    // One cavity per hole: the 0.1 % spikes (isolated deep samples) make none.
    assert_eq!(det.holes.len(), HOLES.len(), "{:?}", det.holes.iter().map(|h| (h.axial_mm, &h.reason)).collect::<Vec<_>>());
    for &(hs, hphi) in &HOLES[..4] {
        let truth = true_centre(hs, hphi);
        let h = det
            .holes
            .iter()
            .find(|h| h.centre_S0.is_some_and(|c| (c[0] - truth[0]).hypot(c[1] - truth[1]) < 1.0))
            .unwrap_or_else(|| panic!("no hole found at {truth:?}"));
        assert_eq!(h.status, HoleStatus::Ok, "{}", h.reason);
        let c = h.centre_S0.unwrap();
        let err = ((c[0] - truth[0]).powi(2) + (c[1] - truth[1]).powi(2) + (c[2] - truth[2]).powi(2)).sqrt();
        // The labels sit on a 0.1 mm lattice with 0.02 mm depth noise: the posterior mean is
        // within a tenth of the pitch (measured 0.0019-0.0030 mm); a centre off by one lattice
        // step or a wrong tangent scale (R vs R - depth) would be 0.1 mm.
        eprintln!("hole at {truth:?}: centre error {err:.5} mm, std {:.4} mm", h.centre_std_mm.unwrap());
        assert!(err < 0.01, "hole at {truth:?}: detected {c:?}, error {err} mm");
        assert!(h.centre_std_mm.unwrap() < 0.05);
        assert!((h.radius_mm.unwrap() - HOLE_R).abs() < 0.03, "radius {:?}", h.radius_mm);
        assert!(h.coverage_deg.unwrap() > 350.0);
    }
    // Without the shadow labels the one-sided floor pulls every centre toward the lit side.
    let biased = detect_holes(&cloud, &HandEyeParams { shadow_labels: false, ..params() }, &noise()).unwrap();
    for &(hs, hphi) in &HOLES[..4] {
        let truth = true_centre(hs, hphi);
        let c = biased.holes.iter().filter_map(|h| h.centre_S0).find(|c| (c[0] - truth[0]).hypot(c[1] - truth[1]) < 1.0).unwrap();
        let err = ((c[0] - truth[0]).powi(2) + (c[1] - truth[1]).powi(2) + (c[2] - truth[2]).powi(2)).sqrt();
        eprintln!("without shadow labels: centre error {err:.4} mm");
        assert!(err > 0.012, "{err}"); // measured 0.020-0.021 mm, against 0.002-0.003 with them
    }
    let cut = det.holes.iter().find(|h| h.axial_mm > 17.0).expect("the hole at the scan's end");
    assert_eq!(cut.status, HoleStatus::Rejected);
    assert_eq!(cut.rejection, Some(HoleRejection::TouchesScanEnd));
    assert!(cut.reason.starts_with("partial"), "{}", cut.reason);
    let json = serde_json::to_value(&det).unwrap();
    assert!(json["holes"][0]["centre_S0"].is_array() || json["holes"][0]["status"] == "rejected");
    // 2 mm^2 at the 0.1 x 0.1 mm spacing measured from the scan
    let min_points = json["thresholds"]["min_cavity_points"].as_u64().unwrap();
    assert!((199..=202).contains(&min_points), "{min_points}");
}

#[test]
fn the_fast_paths_give_the_reference_centres() {
    let sc = scan(0.0);
    let cloud = HoleCloud { points: &sc.points, profile: &sc.profile, index: &sc.index, rays: None };
    let fast = detect_holes(&cloud, &params(), &noise()).unwrap();
    let reference = detect_holes(&cloud, &HandEyeParams { fast_paths: false, ..params() }, &noise()).unwrap();
    for (a, b) in fast.holes.iter().zip(&reference.holes) {
        assert_eq!(a.n_rim, b.n_rim);
        if let (Some(ca), Some(cb)) = (a.centre_S0, b.centre_S0) {
            let d = ((ca[0] - cb[0]).powi(2) + (ca[1] - cb[1]).powi(2) + (ca[2] - cb[2]).powi(2)).sqrt();
            assert!(d < 2.0 * a.centre_std_mm.unwrap().max(0.002), "fast vs reference {d} mm");
        }
    }
}

#[test]
fn a_plain_cylinder_has_no_holes() {
    let mut sc = scan(0.0);
    for (p, q) in sc.points.iter_mut().zip(&sc.index) {
        let s = S_RANGE.0 + *q as f64 * PITCH;
        let (y, z) = (p[1] - AXIS_YZ[0], p[2] - AXIS_YZ[1]);
        let rho = y.hypot(z);
        let k = if (rho - R).abs() > 1.0 { R / rho } else { 1.0 };
        *p = [s, AXIS_YZ[0] + y * k, AXIS_YZ[1] + z * k];
    }
    let cloud = HoleCloud { points: &sc.points, profile: &sc.profile, index: &sc.index, rays: None };
    let det = detect_holes(&cloud, &params(), &noise()).unwrap();
    assert!(det.holes.is_empty(), "{} cavities on a plain cylinder", det.holes.len());
}

#[test]
fn refuses_inputs_it_cannot_trust() {
    let mut sc = scan(0.0);
    let short = &sc.profile[..sc.profile.len() - 1];
    let cloud = HoleCloud { points: &sc.points, profile: short, index: &sc.index, rays: None };
    match detect_holes(&cloud, &params(), &noise()) {
        Err(HandEyeError::CloudArrays { n_points, n_profile, .. }) => assert_eq!(n_points, n_profile + 1),
        other => panic!("expected CloudArrays, got {other:?}"),
    }
    let bad_noise = ScanNoise { depth_noise_mm: f64::NAN, lateral_jitter_mm: 0.0 };
    let cloud = HoleCloud { points: &sc.points, profile: &sc.profile, index: &sc.index, rays: None };
    assert!(matches!(detect_holes(&cloud, &params(), &bad_noise), Err(HandEyeError::InvalidNoise { .. })));
    sc.points[123][2] = f64::NAN;
    let cloud = HoleCloud { points: &sc.points, profile: &sc.profile, index: &sc.index, rays: None };
    match detect_holes(&cloud, &params(), &noise()) {
        Err(e @ HandEyeError::NonFinitePoints { first_point: 123, .. }) => {
            let err: cvrepair::Error = e.into();
            assert!(err.to_string().contains("row 123"), "{err}");
        }
        other => panic!("expected NonFinitePoints, got {other:?}"),
    }
    let cloud = HoleCloud { points: &sc.points[..10], profile: &sc.profile[..10], index: &sc.index[..10], rays: None };
    assert!(matches!(detect_holes(&cloud, &params(), &noise()), Err(HandEyeError::TooFewPoints { n_points: 10, .. })));
}
