//! ICP against analytic truth: known transforms on asymmetric surfaces with outliers, the held
//! axial directions of a cylinder, and the failure modes.

use super::*;
use crate::mesh::Mesh;
use nalgebra::{Matrix4, Rotation3, Translation3, Vector3};

/// Deterministic xorshift generator (no rand dependency in the core crate).
struct Rng(u64);
impl Rng {
    fn uniform(&mut self) -> f64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
    fn range(&mut self, a: f64, b: f64) -> f64 {
        a + (b - a) * self.uniform()
    }
    fn gauss(&mut self) -> f64 {
        let u = self.uniform().max(1e-300);
        let v = self.uniform();
        (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
    }
}

fn rigid(axis: Vector3<f64>, angle_deg: f64, t: Vector3<f64>) -> Matrix4<f64> {
    let r = Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(axis), angle_deg.to_radians());
    Translation3::from(t).to_homogeneous() * r.to_homogeneous()
}

fn apply(t: &Matrix4<f64>, pts: &[[f64; 3]]) -> Vec<[f64; 3]> {
    pts.iter()
        .map(|p| {
            let q = t.transform_point(&nalgebra::Point3::new(p[0], p[1], p[2]));
            [q.x, q.y, q.z]
        })
        .collect()
}

/// Rotation angle (deg) and translation norm between two transforms.
fn error(a: &Matrix4<f64>, b: &Matrix4<f64>) -> (f64, f64) {
    let d = a * b.try_inverse().unwrap();
    let r = Rotation3::from_matrix(&d.fixed_view::<3, 3>(0, 0).into_owned());
    (r.angle().to_degrees(), d.fixed_view::<3, 1>(0, 3).norm())
}

/// An asymmetric height field: no rigid motion maps it onto itself.
fn surface(x: f64, y: f64) -> f64 {
    6.0 * (x / 13.0).sin() * (y / 9.0).cos() + 0.004 * x * x - 0.003 * x * y + 8.0 * (-((x - 15.0).powi(2) + (y + 10.0).powi(2)) / 120.0).exp()
}

fn surface_samples(rng: &mut Rng, n: usize, noise: f64) -> Vec<[f64; 3]> {
    (0..n)
        .map(|_| {
            let x = rng.range(-40.0, 40.0);
            let y = rng.range(-30.0, 30.0);
            [x, y, surface(x, y) + noise * rng.gauss()]
        })
        .collect()
}

fn surface_mesh(h: f64) -> Mesh {
    let nx = (80.0 / h) as usize + 1;
    let ny = (60.0 / h) as usize + 1;
    let mut v = Vec::new();
    for j in 0..ny {
        for i in 0..nx {
            let (x, y) = (-40.0 + i as f64 * h, -30.0 + j as f64 * h);
            v.push([x, y, surface(x, y)]);
        }
    }
    let mut f = Vec::new();
    for j in 0..ny - 1 {
        for i in 0..nx - 1 {
            let a = (j * nx + i) as u32;
            let b = a + 1;
            let c = a + nx as u32;
            let d = c + 1;
            f.push([a, b, d]);
            f.push([a, d, c]);
        }
    }
    Mesh::new(&v, &f).unwrap()
}

/// Source: part of the surface plus `outlier_fraction` uniform outliers in its bounding box.
fn source_with_outliers(rng: &mut Rng, n: usize, outlier_fraction: f64) -> Vec<[f64; 3]> {
    let n_out = (n as f64 * outlier_fraction / (1.0 - outlier_fraction)) as usize;
    let mut pts = surface_samples(rng, n, 0.01);
    for _ in 0..n_out {
        pts.push([rng.range(-40.0, 40.0), rng.range(-30.0, 30.0), rng.range(-15.0, 25.0)]);
    }
    pts
}

#[test]
fn recovers_large_transforms_with_30_percent_outliers_cloud_target() {
    let mut rng = Rng(0x9E3779B97F4A7C15);
    let target = CloudTarget::new(&surface_samples(&mut rng, 30_000, 0.01), None, 10).unwrap();
    let cases = [
        (Vector3::new(1.0, 2.0, 3.0), 10.0, Vector3::new(10.0, -4.0, 3.0)),
        (Vector3::new(-2.0, 1.0, 0.5), 8.0, Vector3::new(-6.0, 7.0, -2.0)),
        (Vector3::new(0.0, 0.3, 1.0), 10.0, Vector3::new(2.0, 3.0, 9.0)),
    ];
    for (axis, deg, t) in cases {
        let truth = rigid(axis, deg, t); // T_target_source
        let part = source_with_outliers(&mut rng, 7_000, 0.3);
        let source = apply(&truth.try_inverse().unwrap(), &part);
        // point-to-point on the first case only (it is the slower, looser variant)
        let methods: &[Method] = if deg == 10.0 && t.x == 10.0 { &[Method::PointToPlane, Method::PointToPoint] } else { &[Method::PointToPlane] };
        for &method in methods {
            let params = IcpParams { method, ..Default::default() };
            let r = register(&source, &target, &Matrix4::identity(), &params).unwrap();
            let (ang, tr) = error(&r.transform, &truth);
            // Point-to-point against a discrete cloud is biased by the sampling (its residual is
            // to the nearest sample, not to the surface), so it gets a looser bound.
            let tol = if method == Method::PointToPlane { 0.01 } else { 0.1 };
            assert!(ang < tol && tr < tol, "{method:?} {deg} deg: error {ang:.4} deg {tr:.4} mm");
            assert!(r.converged, "{:?}", r.stop_reason);
            assert!(r.held.is_empty(), "an asymmetric surface has no weak direction: {:?}", r.held);
            // 30 % of the points are outliers; fitness counts the rest (plus the few outliers
            // that happen to lie within the final distance of the surface).
            assert!(r.fitness > 0.69 && r.fitness < 0.8, "fitness {}", r.fitness);
            // Against a cloud, distances are to the nearest *sample* (about half the spacing on
            // a surface), so rmse is bounded by the final distance, not by the noise.
            assert!(r.rmse > 0.0 && r.rmse < r.final_max_distance, "rmse {}", r.rmse);
        }
    }
}

#[test]
fn recovers_a_known_transform_point_to_mesh() {
    let mut rng = Rng(42);
    let mesh = surface_mesh(0.5);
    let target = MeshTarget::new(&mesh);
    let truth = rigid(Vector3::new(0.4, -1.0, 0.7), 9.0, Vector3::new(-8.0, 5.0, 4.0));
    let part = source_with_outliers(&mut rng, 6_000, 0.3);
    let source = apply(&truth.try_inverse().unwrap(), &part);
    let r = register(&source, &target, &Matrix4::identity(), &IcpParams::default()).unwrap();
    let (ang, tr) = error(&r.transform, &truth);
    assert!(ang < 0.01 && tr < 0.01, "error {ang:.4} deg {tr:.4} mm");
    assert!(r.converged);
    assert_eq!(r.distances.len(), source.len());
    assert!(r.iterations >= r.iterations_per_level.len());
}

/// The registration is the same bits on any thread count (its sums are added in a fixed order),
/// so the same scan gives the same defects.json on every machine and every run.
#[test]
fn registration_is_the_same_bits_on_any_thread_count() {
    let mut rng = Rng(7);
    let mesh = surface_mesh(0.5);
    let target = MeshTarget::new(&mesh);
    let truth = rigid(Vector3::new(0.4, -1.0, 0.7), 4.0, Vector3::new(-3.0, 2.0, 1.0));
    let part = source_with_outliers(&mut rng, 40_000, 0.1);
    let source = apply(&truth.try_inverse().unwrap(), &part);
    let on = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        pool.install(|| register(&source, &target, &Matrix4::identity(), &IcpParams::default()).unwrap())
    };
    let one = on(1);
    for threads in [2, 3, 5] {
        let r = on(threads);
        assert_eq!(r.transform, one.transform, "{threads} threads");
        assert_eq!(r.iterations, one.iterations, "{threads} threads");
    }
}

/// Closed cylinder of radius `r` along x from 0 to `len`, `seg` segments around.
fn cylinder_mesh(r: f64, len: f64, seg: usize, rings: usize) -> Mesh {
    let mut v = Vec::new();
    for k in 0..=rings {
        let x = len * k as f64 / rings as f64;
        for s in 0..seg {
            let a = std::f64::consts::TAU * s as f64 / seg as f64;
            v.push([x, r * a.cos(), r * a.sin()]);
        }
    }
    let c0 = v.len() as u32;
    v.push([0.0, 0.0, 0.0]);
    v.push([len, 0.0, 0.0]);
    let mut f = Vec::new();
    let idx = |k: usize, s: usize| (k * seg + s % seg) as u32;
    for k in 0..rings {
        for s in 0..seg {
            // Outward winding: the ring advances with +x and the angle turns right-handed about +x.
            f.push([idx(k, s), idx(k, s + 1), idx(k + 1, s + 1)]);
            f.push([idx(k, s), idx(k + 1, s + 1), idx(k + 1, s)]);
        }
    }
    for s in 0..seg {
        f.push([c0, idx(0, s + 1), idx(0, s)]);
        f.push([c0 + 1, idx(rings, s), idx(rings, s + 1)]);
    }
    Mesh::new(&v, &f).unwrap()
}

#[test]
fn cylinder_axis_directions_are_held_at_the_prior() {
    let mut rng = Rng(7);
    let mesh = cylinder_mesh(25.0, 120.0, 720, 4);
    assert!(mesh.is_oriented());
    let target = MeshTarget::new(&mesh);
    // Scan of the lateral surface (part frame) with a 2 mm clay lump the ICP must ignore.
    let mut part = Vec::new();
    for _ in 0..15_000 {
        let x = rng.range(10.0, 110.0);
        let a = rng.range(-2.0, 2.0);
        let dx: f64 = x - 60.0;
        let da: f64 = (a - 0.5) * 25.0;
        let lump = 2.0 * (-(dx * dx + da * da) / 40.0).exp();
        let r = 25.0 + lump + 0.003 * rng.gauss();
        part.push([x, r * a.cos(), r * a.sin()]);
    }
    // The source is the part seen in the target frame through the truth, then the initial guess
    // carries an axial error A (unobservable) after an observable error E.
    let truth = Matrix4::identity();
    let axial = rigid(Vector3::x(), 3.0, Vector3::new(2.0, 0.0, 0.0));
    let observable = rigid(Vector3::y(), 0.4, Vector3::new(0.0, 0.3, -0.2));
    let init = observable * axial * truth;
    let source = apply(&truth.try_inverse().unwrap(), &part);
    let r = register(&source, &target, &init, &IcpParams::default()).unwrap();
    // Expected: the observable error removed, the axial one kept exactly as in the prior.
    let want = axial * truth;
    let (ang, tr) = error(&r.transform, &want);
    assert!(ang < 0.002 && tr < 0.005, "error vs prior-held truth: {ang:.5} deg {tr:.5} mm");
    let kinds: Vec<&str> = r.held.iter().map(|h| h.kind).collect();
    assert_eq!(r.held.len(), 2, "held: {:?}", r.held);
    assert!(kinds.contains(&"rotation") && kinds.contains(&"translation"), "{kinds:?}");
    for h in &r.held {
        // the reported axis is oriented (largest component positive), so two runs whose
        // eigenvectors come out with opposite signs write the same file
        assert!(h.axis[0] > 0.999, "held direction is not the +x axis: {h:?}");
        if h.kind == "rotation" {
            assert!(h.point[1].abs() < 0.05 && h.point[2].abs() < 0.05, "axis point {h:?}");
        }
    }
}

#[test]
fn no_overlap_and_wrong_units_are_errors() {
    let mut rng = Rng(3);
    let target = CloudTarget::new(&surface_samples(&mut rng, 5000, 0.0), None, 10).unwrap();
    let far = apply(&rigid(Vector3::z(), 0.0, Vector3::new(500.0, 0.0, 0.0)), &surface_samples(&mut rng, 2000, 0.0));
    let e = register(&far, &target, &Matrix4::identity(), &IcpParams::default()).unwrap_err();
    assert!(matches!(e, Error::Registration(_)) && e.to_string().contains("do not overlap"), "{e}");
    let metres_vs_mm: Vec<[f64; 3]> = surface_samples(&mut rng, 2000, 0.0).iter().map(|p| [p[0] * 1000.0, p[1] * 1000.0, p[2] * 1000.0]).collect();
    let e = register(&metres_vs_mm, &target, &Matrix4::identity(), &IcpParams::default()).unwrap_err();
    assert!(e.to_string().contains("units"), "{e}");
    let e = register(&[[f64::NAN, 0.0, 0.0]; 5], &target, &Matrix4::identity(), &IcpParams::default()).unwrap_err();
    assert!(e.to_string().contains("not finite"), "{e}");
    assert!(register(&[], &target, &Matrix4::identity(), &IcpParams::default()).unwrap_err().to_string().contains("empty"));
}

#[test]
fn small_overlap_is_flagged_not_converged() {
    let mut rng = Rng(11);
    let target = CloudTarget::new(&surface_samples(&mut rng, 20_000, 0.0), None, 10).unwrap();
    // 85 % of the source lies beyond the target's edge (x > 40).
    let mut src = surface_samples(&mut rng, 300, 0.0);
    for _ in 0..1700 {
        src.push([rng.range(45.0, 120.0), rng.range(-30.0, 30.0), rng.range(-5.0, 5.0)]);
    }
    let r = register(&src, &target, &Matrix4::identity(), &IcpParams::default()).unwrap();
    assert!(r.fitness < 0.3, "fitness {}", r.fitness);
    assert!(!r.converged);
    assert_eq!(r.stop_reason, StopReason::InsufficientOverlap);
}




#[test]
fn sampled_registration_matches_the_all_points_reference_within_a_fraction_of_the_noise() {
    // 200 000 noisy samples (0.01 mm) of the asymmetric surface, moved by 3 deg / 3 mm, to its
    // mesh with 15 % outliers: the sampled path (5 000 points per level, normal-space sampling)
    // lands where the all-points reference does, within 20 % of the noise, and both near truth.
    let mut rng = Rng(0x2545F4914F6CDD1D);
    let mesh = surface_mesh(0.5);
    let target = MeshTarget::new(&mesh);
    let truth = rigid(Vector3::new(0.3, -1.0, 0.6), 3.0, Vector3::new(1.5, -2.0, 2.0));
    let part = source_with_outliers(&mut rng, 200_000, 0.15);
    let source = apply(&truth.try_inverse().unwrap(), &part);
    let params = IcpParams { normal_compatibility: Some(45f64.to_radians()), ..Default::default() };
    let reference = register(&source, &target, &Matrix4::identity(), &params).unwrap();
    let sampled_params = IcpParams { max_points: Some(5_000), per_point_distances: false, ..params.clone() };
    let sampled = register(&source, &target, &Matrix4::identity(), &sampled_params).unwrap();
    assert!(sampled.converged && reference.converged, "{:?} {:?} {:?} {:?}", sampled.stop_reason, sampled.iterations_per_level, reference.stop_reason, reference.iterations_per_level);
    assert!(sampled.points_per_level.iter().all(|n| *n <= 5_000), "{:?}", sampled.points_per_level);
    assert!(sampled.distances.is_empty() && reference.distances.len() == source.len());
    // Displacement of the part's corners between the two solutions.
    let corners = [[-40.0, -30.0, 0.0], [40.0, -30.0, 0.0], [-40.0, 30.0, 0.0], [40.0, 30.0, 0.0]];
    let a = apply(&sampled.transform, &corners);
    let b = apply(&reference.transform, &corners);
    let c = apply(&truth, &corners);
    for k in 0..4 {
        let d_ref = Vector3::from(a[k]) - Vector3::from(b[k]);
        let d_true = Vector3::from(b[k]) - Vector3::from(c[k]);
        assert!(d_ref.norm() < 0.2 * 0.01, "corner {k}: sampled vs reference {:.5} mm", d_ref.norm());
        assert!(d_true.norm() < 0.5 * 0.01, "corner {k}: reference vs truth {:.5} mm", d_true.norm());
    }
    // The sample's fitness is measured on the normal-space sample, which weights directions, not
    // points: it need not equal the cloud's (0.85 here), only show the overlap.
    assert!(sampled.fitness > 0.8 && (reference.fitness - 0.85).abs() < 0.01, "{} / {}", sampled.fitness, reference.fitness);
}
