//! Robust, degeneracy-aware, coarse-to-fine ICP (iterative closest point).
//!
//! Finds the rigid transform `T_target_source` that maps a source cloud onto a target (a cloud or
//! a triangle mesh) by alternating two steps until the motion stops:
//! 1. **correspondences** ([`target`]): every transformed source point takes the closest target
//!    point within the level's maximum correspondence distance `d` (k-d tree for clouds, parry3d's
//!    BVH for meshes), in parallel;
//! 2. **solve** ([`factor`], [`solver`]): one Gauss-Newton step of the robust (IRLS) least-squares
//!    problem over those correspondences, restricted to the well-constrained directions.
//!
//! The three parts are separate modules behind small interfaces (like koide3/small_gicp's
//! correspondence / factor / optimizer split), so a target, a residual or a kernel can be swapped
//! without touching the loop.
//!
//! ## Coarse to fine
//! Levels run from coarse to fine: at level `l` the source is voxel-downsampled with edge
//! `voxel_sizes[l]` (0 = all points) and correspondences are accepted up to
//! `max_correspondence_distances[l]`, which shrinks from level to level. Coarse levels are cheap and
//! reach far (large initial errors); the last level is precise and rejects far points. With
//! empty lists, defaults come from the data's own spacing `h` (median nearest-neighbour distance
//! of the source) and size `D` (source bounding-box diagonal): voxels `8h, 4h, 2h, 0` and
//! distances shrinking geometrically from `0.15 D` to `3h`, so the defaults work in any unit.
//!
//! ## Robustness
//! IRLS with a Huber, Tukey or Cauchy kernel whose scale is the residual scale `sigma` (given, or
//! `1.4826 * median |r|`, re-estimated every iteration), optionally after trimming (only the
//! `trim_fraction` smallest residuals take part, as in trimmed ICP). A defect region, spikes and
//! non-overlapping parts are outliers and get (near) zero weight.
//!
//! ## Stopping
//! A level stops when the increment is below both tolerances (`|w| < rotation_tolerance` rad and
//! `|t| < translation_tolerance`), when the relative change of the cost (RMS of the kept residuals)
//! is below `relative_cost_tolerance`, or after `max_iterations`. Coarse levels use the increment
//! tolerances multiplied by `d_level / d_final`. The defaults (1e-5 rad, 1e-3 h, 1e-6) sit just
//! above the jitter floor of IRLS with discrete correspondences (about 1e-6 rad on real scans,
//! where correspondences switch between samples or triangles from one iteration to the next). The result's `converged` is true
//! only when the **last** level stopped by one of the first two rules and the final overlap is
//! sufficient (fitness >= `min_fitness`): it means what it says.
//!
//! ## Degeneracy
//! See [`solver`]: weak directions of the normal equations are held at the initial guess and
//! reported as [`HeldDirection`]s in the target frame.

pub mod factor;
pub mod prep;
pub mod solver;
pub mod target;

use nalgebra::{Matrix3, Matrix4, Rotation3, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
pub use factor::{Kernel, Method};
pub use target::{CloudTarget, MeshTarget, Target};

/// Correspondences per partial sum of the normal equations (one rayon task each). The
/// partials are added in order, so the sum does not depend on the thread count or scheduling.
const NORMALS_CHUNK: usize = 4096;

/// ICP settings. Lengths are in the data's units; `None`/empty means "derive from the data".
///
/// Serialised (serde) with the field names of `cvrepair_rs.register.ICPParams`, i.e. of the
/// `[identify.icp]` TOML section: angles carry their unit in the key, `rotation_tolerance_rad`
/// and `normal_compatibility_deg` (given in degrees, held here in radians).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct IcpParams {
    /// Error metric of each correspondence (point-to-point or point-to-plane).
    pub method: Method,
    /// Robust kernel applied to the residuals.
    pub kernel: Kernel,
    /// Residual scale sigma for the kernel (data units); `None` = 1.4826 * median |r| per iteration.
    pub kernel_scale: Option<f64>,
    /// Fraction of correspondences (smallest residuals) kept each iteration, in (0, 1].
    pub trim_fraction: f64,
    /// Voxel edge per level, coarse to fine (0 = full resolution). Empty = `[8h, 4h, 2h, 0]`.
    pub voxel_sizes: Vec<f64>,
    /// Maximum correspondence distance per level. Empty = geometric from `0.15 D` to `3h`.
    pub max_correspondence_distances: Vec<f64>,
    /// Iteration cap per level.
    pub max_iterations: usize,
    /// Stop when the translation increment is below this (data units); `None` = `1e-3 h`.
    pub translation_tolerance: Option<f64>,
    /// Stop when the rotation increment is below this (rad).
    #[serde(rename = "rotation_tolerance_rad")]
    pub rotation_tolerance: f64,
    /// Stop when the relative change of the cost is below this.
    pub relative_cost_tolerance: f64,
    /// A direction is weak when its eigenvalue is below this fraction of the largest.
    pub degeneracy_ratio: f64,
    /// Hold weak directions at the initial guess (true) or solve the full system anyway.
    pub hold_weak_directions: bool,
    /// Below this final fitness the result is flagged (`converged = false`, insufficient overlap).
    pub min_fitness: f64,
    /// Neighbours used for PCA normals of a cloud target (and of the source when needed).
    pub normal_neighbours: usize,
    /// Reject a correspondence when the source normal (k-NN PCA, rotated by the current
    /// estimate) and the target normal differ by more than this angle (rad; serialised in
    /// degrees as `normal_compatibility_deg`). `None` = off.
    #[serde(rename = "normal_compatibility_deg", with = "option_degrees")]
    pub normal_compatibility: Option<f64>,
    /// At most this many source points take part in each level: a stratified random pool of
    /// [`POOL_FACTOR`] times as many ([`prep::stratified_subset`], the points in their input
    /// proportions) is voxel-thinned per level as usual and then thinned by normal-space
    /// sampling ([`prep::normal_space_sample`]); the source normals (for normal compatibility
    /// and the sampling) come from PCA on the pool. `None` = every point (the reference path).
    pub max_points: Option<usize>,
    /// Compute [`IcpResult::distances`] and [`IcpResult::inlier`] for every source point at the
    /// final transform (one more closest-point query per point). When false they are empty and
    /// `rmse` / `fitness` are measured on the last level's points instead (with `max_points`,
    /// a normal-space sample: its fitness weights directions, not points).
    pub per_point_distances: bool,
}

/// An optional angle held in radians and written in degrees.
mod option_degrees {
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    pub fn serialize<S: Serializer>(rad: &Option<f64>, s: S) -> Result<S::Ok, S::Error> {
        rad.map(f64::to_degrees).serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Option<f64>, D::Error> {
        Ok(Option::<f64>::deserialize(d)?.map(f64::to_radians))
    }
}

/// Pool size over the sample size in [`IcpParams::max_points`]: normal-space sampling needs
/// several candidates per direction bin to choose from, and PCA normals on the pool need its
/// neighbours close (a ratio; the pool's spacing follows from the data).
pub const POOL_FACTOR: usize = 4;

impl Default for IcpParams {
    fn default() -> Self {
        IcpParams {
            method: Method::PointToPlane,
            kernel: Kernel::Tukey,
            kernel_scale: None,
            trim_fraction: 1.0,
            voxel_sizes: Vec::new(),
            max_correspondence_distances: Vec::new(),
            max_iterations: 60,
            translation_tolerance: None,
            rotation_tolerance: 1e-5,
            relative_cost_tolerance: 1e-6,
            degeneracy_ratio: 1e-3,
            hold_weak_directions: true,
            min_fitness: 0.3,
            normal_neighbours: 10,
            normal_compatibility: None,
            max_points: None,
            per_point_distances: true,
        }
    }
}

/// Why the final level stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StopReason {
    /// The increment fell below both tolerances.
    IncrementBelowTolerance,
    /// The cost stopped changing.
    CostChangeBelowTolerance,
    /// The iteration cap was reached before either tolerance.
    MaxIterations,
    /// Too few source points overlap the target (fitness below `min_fitness`).
    InsufficientOverlap,
}

impl StopReason {
    /// The name used in result files.
    pub fn as_str(&self) -> &'static str {
        match self {
            StopReason::IncrementBelowTolerance => "increment_below_tolerance",
            StopReason::CostChangeBelowTolerance => "cost_change_below_tolerance",
            StopReason::MaxIterations => "max_iterations",
            StopReason::InsufficientOverlap => "insufficient_overlap",
        }
    }
}

/// A direction held at the initial guess, in the target frame.
#[derive(Debug, Clone)]
pub struct HeldDirection {
    /// `"rotation"` (about `axis` through `point`) or `"translation"` (along `axis`), whichever
    /// dominates the weak twist.
    pub kind: &'static str,
    /// Unit axis (target frame).
    pub axis: [f64; 3],
    /// A point on the rotation axis (target frame; the linearisation centre for translations).
    pub point: [f64; 3],
    /// Eigenvalue ratio `lambda / lambda_max` that made it weak.
    pub ratio: f64,
}

/// The outcome of a registration.
#[derive(Debug, Clone)]
pub struct IcpResult {
    /// `T_target_source`: maps source coordinates into the target frame.
    pub transform: Matrix4<f64>,
    /// Root mean square of the Euclidean distance from each transformed source point to its
    /// closest target point, over the inliers (distance <= final maximum correspondence distance).
    pub rmse: f64,
    /// Inlier fraction: inliers / all source points (full resolution).
    pub fitness: f64,
    /// Total Gauss-Newton iterations over all levels.
    pub iterations: usize,
    /// Iterations per level, coarse to fine.
    pub iterations_per_level: Vec<usize>,
    /// See the module docs: true only when the last level met a tolerance with enough overlap.
    pub converged: bool,
    /// Why the last level stopped.
    pub stop_reason: StopReason,
    /// Per source point (full resolution, input order): Euclidean distance to the closest target
    /// point at the final transform (not limited by the correspondence distance).
    pub distances: Vec<f64>,
    /// Per source point: distance <= final maximum correspondence distance.
    pub inlier: Vec<bool>,
    /// Weak directions held at the initial guess in the last iteration.
    pub held: Vec<HeldDirection>,
    /// Eigenvalue ratios of the information matrix at the last iteration, ascending.
    pub eigenvalue_ratios: [f64; 6],
    /// Kernel scale sigma used in the last iteration (data units).
    pub kernel_scale: f64,
    /// Maximum correspondence distance of the last level (data units).
    pub final_max_distance: f64,
    /// Source spacing h (data units).
    pub spacing: f64,
    /// The levels actually used: (voxel size, max correspondence distance).
    pub levels: Vec<(f64, f64)>,
    /// Source points that took part in each level, coarse to fine.
    pub points_per_level: Vec<usize>,
}

fn as_vec3(p: &[f64; 3]) -> Vector3<f64> {
    Vector3::new(p[0], p[1], p[2])
}

fn median(values: &mut [f64]) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    let mid = values.len() / 2;
    values.select_nth_unstable_by(mid, |a, b| a.total_cmp(b));
    values[mid]
}

/// Validate a source cloud: non-empty, finite.
fn check_cloud(points: &[[f64; 3]], what: &str) -> Result<()> {
    if points.is_empty() {
        return Err(Error::input(format!("{what}: cloud is empty; expected at least 3 finite points")));
    }
    if let Some(i) = points.iter().position(|p| p.iter().any(|c| !c.is_finite())) {
        return Err(Error::input(format!(
            "{what}: point {i} = {:?} is not finite; drop invalid (NaN) points before registration",
            points[i]
        )));
    }
    if points.len() < 3 {
        return Err(Error::input(format!("{what}: cloud has {} points; expected at least 3", points.len())));
    }
    Ok(())
}

fn check_params(p: &IcpParams) -> Result<()> {
    let bad = |m: String| Err(Error::input(m));
    if !(p.trim_fraction > 0.0 && p.trim_fraction <= 1.0) {
        return bad(format!("trim_fraction = {}; expected 0 < trim_fraction <= 1", p.trim_fraction));
    }
    if !p.voxel_sizes.is_empty()
        && !p.max_correspondence_distances.is_empty()
        && p.voxel_sizes.len() != p.max_correspondence_distances.len()
    {
        return bad(format!(
            "voxel_sizes has {} levels but max_correspondence_distances has {}; expected the same number",
            p.voxel_sizes.len(),
            p.max_correspondence_distances.len()
        ));
    }
    if p.voxel_sizes.iter().any(|v| !(v.is_finite() && *v >= 0.0)) {
        return bad(format!("voxel_sizes = {:?}; expected finite sizes >= 0", p.voxel_sizes));
    }
    if p.max_correspondence_distances.iter().any(|v| !(v.is_finite() && *v > 0.0)) {
        return bad(format!("max_correspondence_distances = {:?}; expected finite distances > 0", p.max_correspondence_distances));
    }
    if p.max_iterations == 0 {
        return bad("max_iterations = 0; expected at least 1".into());
    }
    if let Some(a) = p.normal_compatibility {
        if !(a > 0.0 && a <= std::f64::consts::FRAC_PI_2) {
            return bad(format!("normal_compatibility = {a} rad; expected 0 < angle <= pi/2 or None"));
        }
    }
    if p.max_points == Some(0) {
        return bad("max_points = 0; expected at least 1 point per level, or None for all".into());
    }
    if let Some(s) = p.kernel_scale {
        if !(s.is_finite() && s > 0.0) {
            return bad(format!("kernel_scale = {s}; expected a finite scale > 0 or None (automatic)"));
        }
    }
    if !(p.degeneracy_ratio >= 0.0 && p.degeneracy_ratio < 1.0) {
        return bad(format!("degeneracy_ratio = {}; expected 0 <= ratio < 1", p.degeneracy_ratio));
    }
    if !(p.min_fitness >= 0.0 && p.min_fitness <= 1.0) {
        return bad(format!("min_fitness = {}; expected 0 <= min_fitness <= 1", p.min_fitness));
    }
    Ok(())
}

/// Resolve the per-level (voxel, distance) schedule.
fn schedule(p: &IcpParams, h: f64, extent: f64) -> Vec<(f64, f64)> {
    let n = if !p.voxel_sizes.is_empty() {
        p.voxel_sizes.len()
    } else if !p.max_correspondence_distances.is_empty() {
        p.max_correspondence_distances.len()
    } else {
        4
    };
    let voxels: Vec<f64> = if p.voxel_sizes.is_empty() {
        (0..n).map(|l| if l + 1 == n { 0.0 } else { h * 2f64.powi((n - 1 - l) as i32) }).collect()
    } else {
        p.voxel_sizes.clone()
    };
    let dists: Vec<f64> = if p.max_correspondence_distances.is_empty() {
        let d_fine = 3.0 * h;
        let d_coarse = (0.15 * extent).max(d_fine);
        (0..n)
            .map(|l| if n == 1 { d_fine } else { d_coarse * (d_fine / d_coarse).powf(l as f64 / (n - 1) as f64) })
            .collect()
    } else {
        p.max_correspondence_distances.clone()
    };
    voxels.into_iter().zip(dists).collect()
}

struct LevelOutcome {
    iterations: usize,
    reason: StopReason,
    held: Vec<HeldDirection>,
    ratios: [f64; 6],
    sigma: f64,
}

/// Apply the scaled twist `delta` about `c` (scale `l`) on the left of `t`.
fn apply_delta(t: &Matrix4<f64>, delta: &nalgebra::Vector6<f64>, c: &Vector3<f64>, l: f64) -> Matrix4<f64> {
    let w = Vector3::new(delta[0], delta[1], delta[2]) / l;
    let v = Vector3::new(delta[3], delta[4], delta[5]);
    let r: Matrix3<f64> = Rotation3::new(w).into_inner();
    let mut u = Matrix4::identity();
    u.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
    u.fixed_view_mut::<3, 1>(0, 3).copy_from(&(c + v - r * c));
    let mut out = u * t;
    // Re-orthonormalise to keep round-off from accumulating over many iterations.
    let rot = Rotation3::from_matrix(&out.fixed_view::<3, 3>(0, 0).into_owned());
    out.fixed_view_mut::<3, 3>(0, 0).copy_from(rot.matrix());
    out
}

/// An eigenvector's sign is arbitrary and flips with the last bits of the data, so a reported
/// axis is oriented with its largest-magnitude component positive (the same line either way).
fn oriented(axis: Vector3<f64>) -> Vector3<f64> {
    if axis[axis.iamax()] < 0.0 { -axis } else { axis }
}

fn held_direction(w: &solver::WeakDirection, c: &Vector3<f64>, l: f64) -> HeldDirection {
    let ws = Vector3::new(w.vector[0], w.vector[1], w.vector[2]);
    let v = Vector3::new(w.vector[3], w.vector[4], w.vector[5]);
    if ws.norm() >= v.norm() {
        let omega = ws / l;
        let axis = oriented(omega.normalize());
        // p' = p + w x (p - c) + v = p + w x (p - a) with v = w x (c - a): a = c + w x v / |w|^2.
        let a = c + omega.cross(&v) / omega.norm_squared();
        HeldDirection { kind: "rotation", axis: [axis.x, axis.y, axis.z], point: [a.x, a.y, a.z], ratio: w.ratio }
    } else {
        let axis = oriented(v.normalize());
        HeldDirection { kind: "translation", axis: [axis.x, axis.y, axis.z], point: [c.x, c.y, c.z], ratio: w.ratio }
    }
}

/// The point nearest (least squares) to every weak rotation axis, or `None` when no weak
/// direction is rotation-dominated. Along an axis the point is the projection of `c`.
fn weak_axis_centre(weak: &[solver::WeakDirection], c: &Vector3<f64>, l: f64) -> Option<Vector3<f64>> {
    let mut a_sum = Matrix3::zeros();
    let mut b_sum = Vector3::zeros();
    let mut any = false;
    for w in weak {
        let hd = held_direction(w, c, l);
        if hd.kind != "rotation" {
            continue;
        }
        any = true;
        let u = Vector3::from(hd.axis);
        let proj = Matrix3::identity() - u * u.transpose();
        a_sum += proj;
        b_sum += proj * Vector3::from(hd.point);
    }
    if !any {
        return None;
    }
    let eps = 1e-9 * a_sum.trace().max(1.0);
    let lhs = a_sum + Matrix3::identity() * eps;
    let rhs = b_sum + c * eps;
    lhs.lu().solve(&rhs)
}

fn run_level(
    source: &[[f64; 3]],
    source_normals: Option<&[[f64; 3]]>,
    target: &dyn Target,
    t: &mut Matrix4<f64>,
    d_max: f64,
    p: &IcpParams,
    trans_tol: f64,
    min_matches: usize,
) -> Result<LevelOutcome> {
    let method = if p.method == Method::PointToPlane && !target.has_normals() {
        Method::PointToPoint
    } else {
        p.method
    };
    let mut prev_cost = f64::INFINITY;
    let mut outcome = LevelOutcome { iterations: 0, reason: StopReason::MaxIterations, held: Vec::new(), ratios: [0.0; 6], sigma: 0.0 };
    for it in 0..p.max_iterations {
        let rot = t.fixed_view::<3, 3>(0, 0).into_owned();
        let tr = t.fixed_view::<3, 1>(0, 3).into_owned();
        let min_cos = p.normal_compatibility.map(f64::cos);
        let matches: Vec<(Vector3<f64>, target::Match)> = source
            .par_iter()
            .enumerate()
            .filter_map(|(i, s)| {
                let q = rot * as_vec3(s) + tr;
                let m = target.closest(&q, d_max)?;
                // A scan point matched across a sharp edge (the lateral surface of a shaft to its
                // end face) would drag the part along its axis: such pairs disagree in normal.
                if let (Some(ns), Some(nt), Some(c)) = (source_normals, m.normal.as_ref(), min_cos) {
                    if (rot * as_vec3(&ns[i])).dot(nt).abs() < c {
                        return None;
                    }
                }
                Some((q, m))
            })
            .collect();
        if matches.len() < min_matches {
            return Err(Error::Registration(format!(
                "only {} of {} source points have a target point within {d_max:.4e} (iteration {it}); \
                 the clouds do not overlap at the initial guess (check the initial transform and the units)",
                matches.len(),
                source.len()
            )));
        }
        let abs_r: Vec<f64> = matches
            .par_iter()
            .map(|(q, m)| factor::residual(method, q, &m.point, m.normal.as_ref()).abs())
            .collect();
        let trim_cut = if p.trim_fraction < 1.0 {
            let mut tmp = abs_r.clone();
            let k = ((tmp.len() as f64 * p.trim_fraction).ceil() as usize).clamp(1, tmp.len()) - 1;
            tmp.select_nth_unstable_by(k, |a, b| a.total_cmp(b));
            tmp[k]
        } else {
            f64::INFINITY
        };
        let sigma = match p.kernel_scale {
            Some(s) => s,
            None => {
                let med = median(&mut abs_r.clone());
                // Floor: a perfect fit would give sigma = 0 and zero every weight.
                (1.4826 * med).max(1e-9 * target.extent())
            }
        };
        let k_thr = p.kernel.tuning_constant() * sigma;
        let (kept_sq, kept_n) = abs_r
            .iter()
            .filter(|r| **r <= trim_cut)
            .fold((0.0, 0usize), |(s, n), r| (s + r * r, n + 1));
        let cost = (kept_sq / kept_n.max(1) as f64).sqrt();
        let c = matches.iter().fold(Vector3::zeros(), |acc, (q, _)| acc + q) / matches.len() as f64;
        let l = (matches.iter().map(|(q, _)| (q - c).norm_squared()).sum::<f64>() / matches.len() as f64)
            .sqrt()
            .max(1e-12 * target.extent().max(1e-300));
        let inv_l = 1.0 / l;
        // summed in a fixed order: the registration's last bits must not follow the scheduling
        let acc = crate::numeric::ordered_par_fold(
            matches.len(),
            NORMALS_CHUNK,
            factor::Normals::zero,
            |mut acc, i| {
                let ((q, m), r) = (&matches[i], abs_r[i]);
                if r <= trim_cut {
                    let w = p.kernel.weight(r, k_thr);
                    acc.add(method, q, &m.point, m.normal.as_ref(), w, &c, inv_l);
                }
                acc
            },
            factor::Normals::merge,
        );
        if !(acc.weight_sum > 0.0) {
            return Err(Error::Registration(format!(
                "every correspondence got zero weight (kernel {} with scale {sigma:.3e}); \
                 the kernel scale is too small for these residuals",
                p.kernel.as_str()
            )));
        }
        let mut step = solver::solve(&acc.h, &acc.g, &acc.info, p.degeneracy_ratio, p.hold_weak_directions)?;
        let mut centre = c;
        if let Some(a) = weak_axis_centre(&step.weak, &c, l) {
            // Split weak from strong about a point on the weak rotation axis (see solver::recentre).
            let (h2, g2, i2) = solver::recentre(&acc.h, &acc.g, &acc.info, &((a - c) / l));
            step = solver::solve(&h2, &g2, &i2, p.degeneracy_ratio, p.hold_weak_directions)?;
            centre = a;
        }
        *t = apply_delta(t, &step.delta, &centre, l);
        outcome.iterations = it + 1;
        outcome.held = step.weak.iter().map(|w| held_direction(w, &centre, l)).collect();
        outcome.ratios = step.ratios;
        outcome.sigma = sigma;
        let dw = Vector3::new(step.delta[0], step.delta[1], step.delta[2]).norm() / l;
        let dv = Vector3::new(step.delta[3], step.delta[4], step.delta[5]).norm();
        if dw < p.rotation_tolerance && dv < trans_tol {
            outcome.reason = StopReason::IncrementBelowTolerance;
            return Ok(outcome);
        }
        if prev_cost.is_finite() && (prev_cost - cost).abs() <= p.relative_cost_tolerance * prev_cost.max(1e-300) {
            outcome.reason = StopReason::CostChangeBelowTolerance;
            return Ok(outcome);
        }
        prev_cost = cost;
    }
    Ok(outcome)
}

/// Register `source` (target-frame-independent coordinates, any consistent unit) to `target`,
/// starting from `init = T_target_source` (the prior). Returns `T_target_source` and the
/// statistics of [`IcpResult`].
///
/// Errors (`Error::Input`): empty or non-finite cloud, invalid parameters, a source far larger
/// than the target (mismatched units). Errors (`Error::Registration`): no overlap at some level,
/// numerically unusable normal equations.
pub fn register(source: &[[f64; 3]], target: &dyn Target, init: &Matrix4<f64>, params: &IcpParams) -> Result<IcpResult> {
    check_cloud(source, "ICP source")?;
    check_params(params)?;
    crate::frames::validate_rigid(init, "ICP initial transform T_target_source")?;
    let h = prep::spacing(source)?;
    let extent = target::bbox_diagonal(source);
    let t_extent = target.extent();
    if !(t_extent > 0.0) {
        return Err(Error::input("ICP target has zero extent (all points coincide)"));
    }
    if extent > 20.0 * t_extent || extent < t_extent / 2000.0 {
        return Err(Error::input(format!(
            "ICP source spans {extent:.4e} but the target spans {t_extent:.4e} (ratio {:.3e}); \
             the two are probably in different units (e.g. metres vs millimetres)",
            extent / t_extent
        )));
    }
    let trans_tol = params.translation_tolerance.unwrap_or(1e-3 * h);
    let levels = schedule(params, h, extent);
    let mut t = *init;
    let mut per_level = Vec::with_capacity(levels.len());
    let mut last: Option<LevelOutcome> = None;
    let d_final = levels.last().map(|l| l.1).unwrap_or(3.0 * h);
    // Work in Morton order (cache-friendly queries); results go back to input order at the end.
    // The sampled path only needs its pool in that order, which is far cheaper to sort.
    let order: Vec<usize> = if params.max_points.is_none() || params.per_point_distances {
        prep::morton_order(source)
    } else {
        Vec::new()
    };
    let input = source;
    let sorted: Vec<[f64; 3]> = order.iter().map(|&i| input[i]).collect();
    let source: &[[f64; 3]] = if order.is_empty() { input } else { &sorted };
    let mut points_per_level = Vec::with_capacity(levels.len());
    let mut last_points: Vec<[f64; 3]> = Vec::new();
    if let Some(n_max) = params.max_points {
        // Sampled path: every level draws from one pool, whose PCA normals serve both the
        // normal-space sampling and the normal compatibility test.
        let pool = prep::stratified_subset(source.len(), POOL_FACTOR.saturating_mul(n_max));
        let pool_pts: Vec<[f64; 3]> = pool.iter().map(|&i| source[i]).collect();
        let pool_order = prep::morton_order(&pool_pts);
        let pool_pts: Vec<[f64; 3]> = pool_order.iter().map(|&i| pool_pts[i]).collect();
        let k = params.normal_neighbours.clamp(3, pool_pts.len().max(3));
        let (pool_nrm, variation) =
            crate::filters::estimate_normals(&pool_pts, k, crate::filters::Viewpoints::Single([0.0, 0.0, 1e12]))?;
        let mut sorted_var = variation.clone();
        let typical = median(&mut sorted_var);
        let reliable: Vec<bool> = variation.iter().map(|v| *v <= prep::UNRELIABLE_NORMAL_VARIATION_RATIO * typical).collect();
        for &(voxel, d) in &levels {
            let mut keep = prep::level_indices(&pool_pts, voxel)?;
            if keep.len() > n_max {
                let nrm: Vec<[f64; 3]> = keep.iter().map(|&i| pool_nrm[i]).collect();
                let ok: Vec<bool> = keep.iter().map(|&i| reliable[i]).collect();
                keep = prep::normal_space_sample(&nrm, &ok, n_max).into_iter().map(|k| keep[k]).collect();
            }
            let pts: Vec<[f64; 3]> = keep.iter().map(|&i| pool_pts[i]).collect();
            let nrm: Option<Vec<[f64; 3]>> = params.normal_compatibility.map(|_| keep.iter().map(|&i| pool_nrm[i]).collect());
            let out = run_one_level(&pts, nrm.as_deref(), target, &mut t, d, d_final, params, trans_tol)?;
            points_per_level.push(pts.len());
            per_level.push(out.iterations);
            last = Some(out);
            last_points = pts;
        }
    } else {
        let source_normals = match params.normal_compatibility {
            Some(_) => Some(prep::target_normals(source, params.normal_neighbours)?),
            None => None,
        };
        for &(voxel, d) in &levels {
            let keep = prep::level_indices(source, voxel)?;
            let pts: Vec<[f64; 3]> = keep.iter().map(|&i| source[i]).collect();
            let nrm: Option<Vec<[f64; 3]>> = source_normals.as_ref().map(|n| keep.iter().map(|&i| n[i]).collect());
            let out = run_one_level(&pts, nrm.as_deref(), target, &mut t, d, d_final, params, trans_tol)?;
            points_per_level.push(pts.len());
            per_level.push(out.iterations);
            last = Some(out);
            if !params.per_point_distances {
                last_points = pts;
            }
        }
    }
    let last = last.ok_or_else(|| Error::input("ICP needs at least one level"))?;
    let rot = t.fixed_view::<3, 3>(0, 0).into_owned();
    let tr = t.fixed_view::<3, 1>(0, 3).into_owned();
    let closest_distance = |s: &[f64; 3]| {
        let q = rot * as_vec3(s) + tr;
        target.closest(&q, f64::INFINITY).map(|m| m.distance).unwrap_or(f64::MAX)
    };
    let (distances, inlier, fitness, rmse) = if params.per_point_distances {
        let sorted_distances: Vec<f64> = source.par_iter().map(closest_distance).collect();
        let mut distances = vec![0.0; input.len()];
        for (k, &i) in order.iter().enumerate() {
            distances[i] = sorted_distances[k];
        }
        let inlier: Vec<bool> = distances.iter().map(|d| *d <= d_final).collect();
        let (fitness, rmse) = fitness_rmse(&distances, d_final);
        (distances, inlier, fitness, rmse)
    } else {
        let sample: Vec<f64> = last_points.par_iter().map(closest_distance).collect();
        let (fitness, rmse) = fitness_rmse(&sample, d_final);
        (Vec::new(), Vec::new(), fitness, rmse)
    };
    let mut stop_reason = last.reason;
    if fitness < params.min_fitness {
        stop_reason = StopReason::InsufficientOverlap;
    }
    let converged = matches!(stop_reason, StopReason::IncrementBelowTolerance | StopReason::CostChangeBelowTolerance);
    Ok(IcpResult {
        transform: t,
        rmse,
        fitness,
        iterations: per_level.iter().sum(),
        iterations_per_level: per_level,
        converged,
        stop_reason,
        distances,
        inlier,
        held: last.held,
        eigenvalue_ratios: last.ratios,
        kernel_scale: last.sigma,
        final_max_distance: d_final,
        spacing: h,
        levels,
        points_per_level,
    })
}

/// `(fitness, rmse)` of distances: the fraction within `d_final` and the RMS over those.
fn fitness_rmse(distances: &[f64], d_final: f64) -> (f64, f64) {
    let (n_in, sq) = distances.iter().filter(|d| **d <= d_final).fold((0usize, 0.0), |(n, s), d| (n + 1, s + d * d));
    let fitness = n_in as f64 / distances.len().max(1) as f64;
    (fitness, if n_in > 0 { (sq / n_in as f64).sqrt() } else { 0.0 })
}

/// One pyramid level: the coarse level's tolerances grow with its correspondence distance, so
/// no time is spent polishing a coarse solution that only has to bring the next within reach.
#[allow(clippy::too_many_arguments)]
fn run_one_level(
    pts: &[[f64; 3]],
    nrm: Option<&[[f64; 3]]>,
    target: &dyn Target,
    t: &mut Matrix4<f64>,
    d: f64,
    d_final: f64,
    params: &IcpParams,
    trans_tol: f64,
) -> Result<LevelOutcome> {
    let min_matches = 6usize.max(pts.len() / 100).min(pts.len());
    let loosen = (d / d_final).max(1.0);
    let level_params = IcpParams { rotation_tolerance: params.rotation_tolerance * loosen, ..params.clone() };
    run_level(pts, nrm, target, t, d, &level_params, trans_tol * loosen, min_matches)
}

#[cfg(test)]
mod tests;
