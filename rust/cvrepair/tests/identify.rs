//! The identify stage from arrays (no Python): a line scan of a cylinder with one smooth bump of
//! known shape, meshed and scanned in the test, reconstructed into a prior part frame that is off
//! by a known rigid motion. The stage must undo the motion, find one excess defect and measure
//! its volume and centroid against their analytic values; and refuse a grid too fine for the scan.

use std::f64::consts::PI;

use cvrepair::identify::{identify, Cad, IdentifyError, IdentifyParams, ScanCloud};
use cvrepair::mesh::Mesh;
use nalgebra::{Matrix4, Rotation3, Vector3};

const R: f64 = 20.0;
const L: f64 = 80.0;
const BUMP_X: f64 = 40.0;
const BUMP_PHI: f64 = 1.0;
const BUMP_RHO: f64 = 5.0;
const BUMP_H: f64 = 1.0;
const NOISE: f64 = 0.005;

/// Closed cylinder of radius R from x = 0 to L, `n` facets around, outward-wound.
fn cylinder(n: usize) -> Mesh {
    let mut v = Vec::new();
    for x in [0.0, L] {
        for i in 0..n {
            let t = 2.0 * PI * i as f64 / n as f64;
            v.push([x, R * t.cos(), R * t.sin()]);
        }
    }
    v.push([0.0, 0.0, 0.0]);
    v.push([L, 0.0, 0.0]);
    let (c0, c1) = (2 * n as u32, 2 * n as u32 + 1);
    let mut f = Vec::new();
    for i in 0..n as u32 {
        let j = (i + 1) % n as u32;
        let (a0, b0, a1, b1) = (i, j, i + n as u32, j + n as u32);
        f.push([a0, b0, b1]);
        f.push([a0, b1, a1]);
        f.push([c0, b0, a0]);
        f.push([c1, a1, b1]);
    }
    Mesh::new(&v, &f).unwrap()
}

/// Height of the bump at unwrapped offsets (s = R dphi, u = dx) from its centre, mm.
fn bump(s: f64, u: f64) -> f64 {
    let q = (s * s + u * u) / (BUMP_RHO * BUMP_RHO);
    if q < 1.0 {
        BUMP_H * (1.0 - q).powi(2)
    } else {
        0.0
    }
}

/// Volume and centroid of the bump as a radial height field over the cylinder, by quadrature.
fn truth() -> (f64, [f64; 3]) {
    let step = 0.005;
    let n = (2.0 * BUMP_RHO / step) as i64;
    let (mut vol, mut my, mut mz) = (0.0, 0.0, 0.0);
    for a in 0..n {
        for b in 0..n {
            let (s, u) = (-BUMP_RHO + (a as f64 + 0.5) * step, -BUMP_RHO + (b as f64 + 0.5) * step);
            let h = bump(s, u);
            if h == 0.0 {
                continue;
            }
            let th = BUMP_PHI + s / R;
            let dth_dx = step / R * step;
            vol += ((R + h).powi(2) - R * R) / 2.0 * dth_dx;
            let m = ((R + h).powi(3) - R.powi(3)) / 3.0 * dth_dx;
            my += th.cos() * m;
            mz += th.sin() * m;
        }
    }
    (vol, [BUMP_X, my / vol, mz / vol])
}

struct Scan {
    points: Vec<[f64; 3]>,
    profile: Vec<i32>,
    index: Vec<i32>,
    station: Vec<i32>,
}

/// Profiles every 0.175 mm of arc, points every 0.2 mm along x, Gaussian noise NOISE along the
/// radius, all mapped by `t_prior_true` (the prior frame's error).
fn scan(t_prior_true: &Matrix4<f64>) -> Scan {
    let n_prof = (2.0 * PI * R / 0.175).round() as usize;
    let mut state = 0x2545_f491_4f6c_dd1du64;
    let mut uniform = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 11) as f64 / (1u64 << 53) as f64
    };
    let mut s = Scan { points: Vec::new(), profile: Vec::new(), index: Vec::new(), station: Vec::new() };
    for p in 0..n_prof {
        let th = 2.0 * PI * p as f64 / n_prof as f64;
        for i in 0..395 {
            let x = 0.6 + 0.2 * i as f64;
            let ds = R * ((th - BUMP_PHI + PI).rem_euclid(2.0 * PI) - PI);
            let gauss = (-2.0 * uniform().max(1e-300).ln()).sqrt() * (2.0 * PI * uniform()).cos();
            let r = R + bump(ds, x - BUMP_X) + NOISE * gauss;
            let q = t_prior_true.transform_point(&nalgebra::Point3::new(x, r * th.cos(), r * th.sin()));
            s.points.push([q.x, q.y, q.z]);
            s.profile.push(p as i32);
            s.index.push(i);
            s.station.push(0);
        }
    }
    s
}

/// A rigid error of the prior frame in the directions a cylinder shows: a tilt of its axis and
/// an offset across it.
fn prior_error() -> Matrix4<f64> {
    let rot = Rotation3::from_axis_angle(&Vector3::z_axis(), 0.2f64.to_radians());
    let mut t = Matrix4::identity();
    t.fixed_view_mut::<3, 3>(0, 0).copy_from(rot.matrix());
    t[(1, 3)] = 0.08;
    t[(2, 3)] = -0.05;
    t
}

#[test]
fn a_bump_on_a_cylinder_is_found_registered_and_measured() {
    let mesh = cylinder(720);
    let params = IdentifyParams::default();
    let cad = Cad::new(&mesh, "cylinder", params.sharp_edge_angle_deg);
    assert_eq!(cad.sharp_edges.len(), 2 * 720, "the two rim circles are the sharp edges");
    let t_err = prior_error();
    let mut s = scan(&t_err);
    let cloud = ScanCloud { points: &mut s.points, profile: &s.profile, index: &s.index, station: &s.station };
    let found = identify(cloud, &cad, &params, &Matrix4::identity(), None).unwrap();

    // the registration undoes the prior's error: T_part_priorpart ~ inv(t_err)
    let t = Matrix4::from_fn(|r, c| found.registration.T_part_priorpart[r][c]);
    let residual = t * t_err;
    let rot_err = Rotation3::from_matrix(&residual.fixed_view::<3, 3>(0, 0).into_owned()).angle();
    assert!(rot_err < 2e-5, "rotation left {rot_err} rad");
    assert!(residual[(1, 3)].abs() < 1e-3 && residual[(2, 3)].abs() < 1e-3, "offset left {residual}");
    assert!(found.registration.fitness > 0.95, "{}", found.registration.fitness);

    assert_eq!(found.defects.len(), 1, "{:?}", found.defects);
    let d = &found.defects[0];
    let (v_true, c_true) = truth();
    // analytic: pi rho^2 H / 3 + pi rho^2 H^2 / (10 R)
    let v_formula = PI * BUMP_RHO.powi(2) * BUMP_H / 3.0 + PI * BUMP_RHO.powi(2) * BUMP_H.powi(2) / (10.0 * R);
    assert!((v_true - v_formula).abs() < 1e-3 * v_formula, "quadrature {v_true} vs formula {v_formula}");
    assert_eq!(d.kind, "excess");
    assert!((d.volume_mm3 - v_true).abs() < 0.01 * v_true, "volume {} vs {v_true}", d.volume_mm3);
    for k in 0..3 {
        assert!((d.centroid_mm[k] - c_true[k]).abs() < 0.02, "centroid {:?} vs {c_true:?}", d.centroid_mm);
    }
    assert!((d.max_height_mm - BUMP_H).abs() < 0.02, "height {}", d.max_height_mm);
    assert!(found.suppressed.is_empty(), "{:?}", found.suppressed);
    // the deviation is per point, and the noise the segmentation measured is the simulated one
    assert_eq!(found.deviation.len(), s.points.len());
    let noise = found.thresholds.segment.noise_sigma_mm;
    assert!((noise - NOISE).abs() < 0.1 * NOISE, "noise {noise}");
    // the JSON has defects.json's keys
    let json = serde_json::to_value(&found).unwrap();
    for key in ["volume_mm3", "centroid_mm", "max_height_mm", "area_mm2", "peak_mm", "phi_range_rad", "point_cloud"] {
        assert!(json["defects"][0].get(key).is_some(), "{key}");
    }
    assert!(json["registration"].get("T_stage_part0").is_some() && json["thresholds"].get("sampling_mm").is_some());
    // every point of the defect lies on the bump's footprint, widened by the smoothing kernel's
    // reach (3 sigma) and the dilation fringe
    let th = &found.thresholds.segment;
    let fringe = th.grid_mm * (th.dilate_cells as f64 + 3.0 * th.smoothing_cells + 1.0);
    // the deviation map lies on the full-turn CylGrid of its cell centres: every lateral point is
    // binned on it, and its cell at the bump's (phi, x) belongs to the defect
    let map = &found.deviation_map;
    let g = map.grid;
    assert!(g.periodic() && (g.phi0 - 0.5 * g.dphi).abs() < 1e-15, "{g:?}");
    assert_eq!([g.n_phi, g.n_x], th.grid_shape);
    assert_eq!(map.count.iter().map(|&c| c as usize).sum::<usize>(), th.n_points_segmented);
    assert_eq!(map.label[g.cell_containing(BUMP_PHI, BUMP_X)], 1);
    assert_eq!(map.label[g.cell_containing(BUMP_PHI + PI, BUMP_X)], 0);
    for &i in &found.defect_points[0] {
        let p = s.points[i as usize];
        let ds = R * ((p[2].atan2(p[1]) - BUMP_PHI + PI).rem_euclid(2.0 * PI) - PI);
        assert!(((p[0] - BUMP_X).powi(2) + ds * ds).sqrt() < BUMP_RHO + fringe, "point {p:?} far from the bump");
    }
}

#[test]
fn a_grid_finer_than_the_scan_is_refused_with_its_figures() {
    let mesh = cylinder(720);
    let params = IdentifyParams { grid_mm: Some(0.06), ..IdentifyParams::default() };
    let cad = Cad::new(&mesh, "cylinder", params.sharp_edge_angle_deg);
    let mut s = scan(&Matrix4::identity());
    let cloud = ScanCloud { points: &mut s.points, profile: &s.profile, index: &s.index, station: &s.station };
    match identify(cloud, &cad, &params, &Matrix4::identity(), None) {
        Err(IdentifyError::TooManyPlaneFitFallbacks { defect, fraction, limit, grid_mm, .. }) => {
            assert_eq!(defect, 1);
            assert!(fraction > limit && limit == 0.25 && grid_mm == 0.06, "{fraction} {limit} {grid_mm}");
        }
        other => panic!("expected a plane-fit refusal, got {other:?}"),
    }
}

#[test]
fn too_few_points_and_mismatched_provenance_are_refused() {
    let mesh = cylinder(90);
    let cad = Cad::new(&mesh, "cylinder", 30.0);
    let mut pts = vec![[1.0, R, 0.0]; 50];
    let v = vec![0i32; 50];
    let err = identify(ScanCloud { points: &mut pts, profile: &v, index: &v, station: &v }, &cad, &IdentifyParams::default(), &Matrix4::identity(), None)
        .unwrap_err();
    assert!(matches!(err, IdentifyError::TooFewPoints { n_points: 50, min_points: 100 }), "{err:?}");
    let short = vec![0i32; 49];
    let err = identify(ScanCloud { points: &mut pts, profile: &v, index: &short, station: &v }, &cad, &IdentifyParams::default(), &Matrix4::identity(), None)
        .unwrap_err();
    assert!(matches!(err, IdentifyError::ProvenanceMismatch { index: 49, .. }), "{err:?}");
    assert!(matches!(cvrepair::Error::from(err), cvrepair::Error::Refused(r) if r.reason == "provenance_mismatch"));
}

#[test]
fn the_stage_segmentation_from_closest_triangles_equals_the_one_from_kept_samples() {
    // The stage keeps only each lateral point's closest triangle through the segmentation and
    // recomputes the unwrapped coordinates where it needs them (every sample once to bin it,
    // then the cells around each region for the plane and peak fits). On the bump scan it must
    // give the segmentation of the 36-byte-per-point samples: the same grid, cells, labels and
    // member points, and figures equal up to the order of floating-point sums.
    use cvrepair::identify::segment::{self, ClosestTriangles, LateralSamples, NOT_LATERAL};
    let mesh = cylinder(720);
    let params = IdentifyParams::default();
    let s = scan(&Matrix4::identity());
    let n = s.points.len();
    let mut deviation = vec![0.0; n];
    let mut kept = LateralSamples::with_capacity(n);
    let mut triangle = vec![NOT_LATERAL; n];
    let (mut radii, mut x_range, mut n_usable) = (Vec::new(), (f64::INFINITY, f64::NEG_INFINITY), 0);
    cvrepair::sdf::for_each_signed_distance(&mesh, &s.points, |i, sp| {
        deviation[i] = sp.distance;
        if sp.sign_reliable {
            n_usable += 1;
            if sp.normal[0].abs() < params.lateral_normal_max {
                kept.push(i as u32, sp.closest, sp.distance);
                triangle[i] = sp.triangle;
                let [_, x, r] = segment::unwrap(sp.closest);
                radii.push(r);
                x_range = (x_range.0.min(x), x_range.1.max(x));
            }
        }
    })
    .unwrap();
    let spacing = 0.175;
    let a = segment::segment_turned(&s.points, kept, n_usable, &params, spacing, Some(0.4), &[]).unwrap();
    let src = ClosestTriangles { mesh: &mesh, points: &s.points, deviation: &deviation, triangle };
    let b = segment::segment_samples(&s.points, &src, radii, x_range, n_usable, &params, spacing, Some(0.4), &[]).unwrap();
    assert_eq!(a.defects.len(), 1);
    assert_eq!(a.defects.len(), b.defects.len());
    assert_eq!(a.defect_points, b.defect_points);
    let (ma, mb) = (&a.deviation_map, &b.deviation_map);
    assert_eq!((ma.grid.n_phi, ma.grid.n_x, ma.grid.x0, ma.grid.dx), (mb.grid.n_phi, mb.grid.n_x, mb.grid.x0, mb.grid.dx));
    assert_eq!(ma.count, mb.count);
    assert_eq!(ma.label, mb.label);
    let close = |x: f64, y: f64| (x - y).abs() <= 1e-12 * x.abs().max(1.0);
    for (x, y) in a.defects.iter().zip(&b.defects) {
        assert!(close(x.volume_mm3, y.volume_mm3), "{} vs {}", x.volume_mm3, y.volume_mm3);
        assert!(close(x.max_height_mm, y.max_height_mm), "{} vs {}", x.max_height_mm, y.max_height_mm);
        assert!(close(x.area_mm2, y.area_mm2) && close(x.integration_area_mm2, y.integration_area_mm2));
        assert!((0..3).all(|k| close(x.centroid_mm[k], y.centroid_mm[k]) && close(x.peak_mm[k], y.peak_mm[k])));
        assert_eq!(x.n_points, y.n_points);
    }
    assert!(close(a.thresholds.map_sigma_mm, b.thresholds.map_sigma_mm));
    assert_eq!(a.thresholds.noise_sigma_mm, b.thresholds.noise_sigma_mm);
}
