//! Joint estimator of the rotation axis, the scanner poses and an eccentrically mounted cylinder
//! from every valid point of every profile of one or more scan stations at once.
//!
//! ## Model
//! Frames as in CONVENTIONS: the stage frame S has +x_S on the true rotation axis; a point fixed
//! in the part is at `p_S = Rx(theta) T_S_P0 p_P`. The standard part is a cylinder of radius `r`
//! whose centre line at theta = 0 is, in S,
//! `c(s) = (s, c_y + w_y s, c_z + w_z s)`, so `alpha_rc = atan(|(w_y, w_z)|)` and the
//! eccentricity in the plane `x_S = s` is `|(c_y + w_y s, c_z + w_z s)|`.
//! A profile point `(x, 0, z)` of station k (laser frame L_k) is at `p_S = T_S_Lk (x, 0, z)`;
//! undoing the stage rotation, `q = Rx(-theta) p_S` must lie on the cylinder, so the residual is
//! the point-to-cylinder distance `f = |(q - c_0) - ((q - c_0).u) u| - r`, `c_0 = (0, c_y, c_z)`,
//! `u = (1, w_y, w_z) / |(1, w_y, w_z)|`.
//!
//! ## Unknowns and gauge
//! The poses are refined by a shared small rotation `omega` (about a pivot on the axis at each
//! station, `(x_S of the laser origin, 0, 0)`, which decouples rotation from translation) and a
//! per-station translation `tau_k`, both in S:
//! `p_S' = pivot_k + exp([omega]x) (p_S - pivot_k) + tau_k`; plus the cylinder `(c_y, c_z, w_y,
//! w_z, r)`. Which of these are free is the caller's choice ([`Freedom`]): for a cross-section
//! scan, the roll about x_S (identical to an encoder phase, hence to the centre line's phase) and
//! the translation along x_S (a cylinder is invariant along its axis) are unobservable and held;
//! with one station `w_y, w_z` (the tilt alpha_rc) are unobservable too. For the longitudinal
//! mount the cylinder is known from the cross-section scans and the pose is free except along
//! the axis.
//!
//! ## Solver
//! Levenberg-Marquardt on the weighted normal equations, accumulated in parallel (rayon) over
//! profiles; each point touches 11 columns (omega, tau_k, cylinder), so per-station 11x11 blocks
//! are summed and scattered into the full matrix. Robust weights (Huber/Tukey) are recomputed
//! from the median absolute residual of a subsample each outer iteration. The covariance of the
//! free parameters is the M-estimator's sandwich `H^-1 B H^-1`: `H = sum psi'(r) j j^T + s^2 P`
//! (the robust cost's curvature, priors `P` scaled by the robust scale `s` as in the solver) and
//! `B = sum_profiles (sum_i psi(r_i) j_i)(...)^T + s^4 P`, the score's variance measured from the
//! residuals with one cluster per profile; it holds for noise whose size varies over a profile
//! and for errors shared by a profile's points, where `sigma_hat^2 (J^T W J)^-1` does not. Derived
//! figures get their standard deviations by
//! propagating it (done by the caller).
//!
//! Derivatives (with `n` the unit radial direction of `q - c_0` perpendicular to `u`,
//! `n_S = Rx(theta) n`, `v = p_S - pivot_k`, `a = (q - c_0).u`):
//! `df/domega = v x n_S`, `df/dtau = n_S`, `df/dc_y = -n_y`, `df/dc_z = -n_z`,
//! `df/dw_y = -a n_y / |(1,w_y,w_z)|`, `df/dw_z = -a n_z / |(1,w_y,w_z)|`, `df/dr = -1`.

use nalgebra::{DMatrix, DVector, Matrix3, Matrix4, Rotation3, SMatrix, SVector, Vector3};
use rayon::prelude::*;

use crate::conic::Robust;
use crate::error::{Error, Result};
use crate::numeric::ordered_par_fold;

/// Number of parameters one residual depends on: omega (3), tau_k (3), cylinder (5).
const LOCAL: usize = 11;

/// The profiles of one scan pass (or several passes of one mount): an (M, P) grid of laser-frame
/// points (x_L, z_L in mm, row-major, NaN = invalid), the stage angle of each profile (rad) and
/// its station index.
#[derive(Debug, Clone, Copy)]
pub struct Profiles<'a> {
    /// x_L of each point, mm, M*P values.
    pub x: &'a [f64],
    /// z_L of each point, mm, M*P values.
    pub z: &'a [f64],
    /// Number of profiles M.
    pub m: usize,
    /// Points per profile P.
    pub p: usize,
    /// Stage angle of each profile, rad (M values).
    pub theta: &'a [f64],
    /// Station index of each profile (M values, < number of poses).
    pub station: &'a [usize],
}

/// The current estimate: each station's scanner pose in the stage frame and the cylinder.
#[derive(Debug, Clone, PartialEq)]
pub struct CylinderModel {
    /// `T_S_Lk`, one 4x4 rigid transform per station.
    pub t_stage_laser: Vec<Matrix4<f64>>,
    /// Centre line at theta = 0 in S: (c_y, c_z) at x_S = 0 and slopes (w_y, w_z), mm and mm/mm.
    pub centre: [f64; 4],
    /// Cylinder radius, mm.
    pub radius: f64,
}

/// Which parameters are estimated (true) or held (false).
#[derive(Debug, Clone, PartialEq)]
pub struct Freedom {
    /// Shared pose rotation about x_S, y_S, z_S.
    pub rotation: [bool; 3],
    /// Per-station translation along x_S, y_S, z_S.
    pub translation: Vec<[bool; 3]>,
    /// Centre line (c_y, c_z, w_y, w_z).
    pub centre: [bool; 4],
    /// Radius.
    pub radius: bool,
    /// Optional Gaussian prior (standard deviation, in the parameter's unit) on each parameter
    /// of the full vector, centred on the initial value; 0 or empty = no prior. A prior makes a
    /// weakly observable DOF (e.g. the roll of a longitudinal scanner about its line) honest:
    /// its estimate stays near nominal and its reported deviation approaches the prior's.
    pub prior_std: Vec<f64>,
}

impl Freedom {
    fn mask(&self, k: usize) -> Result<Vec<bool>> {
        if self.translation.len() != k {
            return Err(Error::input(format!(
                "joint cylinder fit: translation freedom given for {} stations, expected {k}",
                self.translation.len()
            )));
        }
        let mut v = self.rotation.to_vec();
        for t in &self.translation {
            v.extend_from_slice(t);
        }
        v.extend_from_slice(&self.centre);
        v.push(self.radius);
        Ok(v)
    }
}

/// Options of the joint fit.
#[derive(Debug, Clone, Copy)]
pub struct JointOptions {
    /// Robust weight of the point-to-cylinder residuals.
    pub robust: Robust,
    /// Maximum Levenberg-Marquardt iterations.
    pub max_iter: usize,
    /// Minimum number of valid points.
    pub min_points: usize,
}

impl Default for JointOptions {
    fn default() -> Self {
        Self { robust: Robust::Huber, max_iter: 30, min_points: 50 }
    }
}

/// Result of the joint fit.
#[derive(Debug, Clone)]
pub struct JointFit {
    /// The refined model.
    pub model: CylinderModel,
    /// Pivot (on x_S) of each station's rotation parameters, mm: the linearisation point of the
    /// covariance below.
    pub pivots: Vec<f64>,
    /// Names of all parameters, in order (free or held).
    pub names: Vec<String>,
    /// Free flag per parameter.
    pub free: Vec<bool>,
    /// Covariance of all parameters at the solution (rows/columns of held parameters are 0):
    /// omega (rad), tau (mm), centre (mm, mm/mm), radius (mm).
    pub covariance: DMatrix<f64>,
    /// RMS of the residuals of the inliers, mm.
    pub rms: f64,
    /// Robust scale of the residuals (1.4826 MAD), mm.
    pub sigma: f64,
    /// Valid points used.
    pub n_points: usize,
    /// Points within 3 sigma.
    pub n_inliers: usize,
    /// LM iterations taken.
    pub iterations: usize,
    /// Final robustly weighted sum of squared residuals (mm^2), priors excluded.
    pub cost: f64,
    /// RMS residual of each profile's inliers (0 for a profile without valid points), mm.
    pub profile_rms: Vec<f64>,
}

struct StationPrep {
    r0: Vector3<f64>,
    r1: Vector3<f64>,
    r2: Vector3<f64>,
    t: Vector3<f64>,
    pivot: Vector3<f64>,
    /// Unit direction of the centre line and the norm of (1, w_y, w_z) (same for all stations,
    /// kept here so the per-point code does not recompute them).
    u: Vector3<f64>,
    nu: f64,
}

fn prep(model: &CylinderModel, pivots: &[f64]) -> Vec<StationPrep> {
    let ut = Vector3::new(1.0, model.centre[2], model.centre[3]);
    let nu = ut.norm();
    let u = ut / nu;
    model
        .t_stage_laser
        .iter()
        .zip(pivots)
        .map(|(t, &px)| StationPrep {
            r0: Vector3::new(t[(0, 0)], t[(1, 0)], t[(2, 0)]),
            r1: Vector3::new(t[(0, 1)], t[(1, 1)], t[(2, 1)]),
            r2: Vector3::new(t[(0, 2)], t[(1, 2)], t[(2, 2)]),
            t: Vector3::new(t[(0, 3)], t[(1, 3)], t[(2, 3)]),
            pivot: Vector3::new(px, 0.0, 0.0),
            u,
            nu,
        })
        .collect()
}

/// 3-D point-to-cylinder residual, its local Jacobian (omega, tau, cy, cz, wy, wz, r) and the
/// in-plane factor `g = |projection of the surface normal onto the laser plane|`.
#[inline]
fn point_residual_3d(
    st: &StationPrep,
    ct: f64,
    stt: f64,
    x: f64,
    z: f64,
    centre: &[f64; 4],
    radius: f64,
) -> (f64, SVector<f64, LOCAL>, f64, f64, Vector3<f64>) {
    let p_s = st.r0 * x + st.r2 * z + st.t;
    let q = Vector3::new(p_s.x, ct * p_s.y + stt * p_s.z, -stt * p_s.y + ct * p_s.z);
    let w = q - Vector3::new(0.0, centre[0], centre[1]);
    let (u, nu) = (st.u, st.nu);
    let a = w.dot(&u);
    let perp = w - u * a;
    let rho = perp.norm().max(1e-300);
    let n = perp / rho;
    let n_s = Vector3::new(n.x, ct * n.y - stt * n.z, stt * n.y + ct * n.z);
    let v = p_s - st.pivot;
    let dw = v.cross(&n_s);
    let j = SVector::<f64, LOCAL>::from_column_slice(&[
        dw.x, dw.y, dw.z, n_s.x, n_s.y, n_s.z, -n.y, -n.z, -a * n.y / nu, -a * n.z / nu, -1.0,
    ]);
    // In-plane distance: the noise lives in the laser plane, where a surface crossed obliquely
    // is farther (by 1/g) than in 3-D; without this the fit prefers a tilted plane because
    // tilting shrinks the noise (see module docs).
    let ny = n_s.dot(&st.r1);
    let g = (1.0 - ny * ny).max(1e-4).sqrt();
    (rho - radius, j, g, ny, st.r1.cross(&n_s))
}

/// In-plane residual `f / g` only (no Jacobian): the cost, scale and residual passes.
#[inline]
fn point_value(st: &StationPrep, ct: f64, stt: f64, x: f64, z: f64, centre: &[f64; 4], u: &Vector3<f64>, radius: f64) -> f64 {
    let p_s = st.r0 * x + st.r2 * z + st.t;
    let q = Vector3::new(p_s.x, ct * p_s.y + stt * p_s.z, -stt * p_s.y + ct * p_s.z);
    let w = Vector3::new(q.x, q.y - centre[0], q.z - centre[1]);
    let a = w.dot(u);
    let perp = w - u * a;
    let rho2 = perp.norm_squared();
    let rho = rho2.sqrt().max(1e-300);
    // n_S . y_L with n = perp / rho, n_S = Rx(theta) n.
    let ny = (perp.x * st.r1.x + (ct * perp.y - stt * perp.z) * st.r1.y + (stt * perp.y + ct * perp.z) * st.r1.z) / rho;
    let g = (1.0 - ny * ny).max(1e-4).sqrt();
    (rho - radius) / g
}

/// Unit direction of the centre line `(1, w_y, w_z)`.
#[inline]
fn centre_dir(centre: &[f64; 4]) -> Vector3<f64> {
    Vector3::new(1.0, centre[2], centre[3]).normalize()
}

/// In-plane residual `f / g` and its Jacobian, including the change of `g` with the pose
/// rotation (without it the Gauss-Newton fixed point is not the minimum of the in-plane cost and
/// a tilted cross-section laser comes out biased).
#[inline]
fn point_residual(
    st: &StationPrep,
    ct: f64,
    stt: f64,
    x: f64,
    z: f64,
    centre: &[f64; 4],
    radius: f64,
) -> (f64, SVector<f64, LOCAL>) {
    let (f, mut j, g, ny, r1xn) = point_residual_3d(st, ct, stt, x, z, centre, radius);
    // d(f/g) = f'/g - f g'/g^2 with g' = -ny ny'/g; ny = n_S . y_L changes with the pose rotation
    // as ny'(omega) = (y_L x n_S) (the surface normal's own change is left out: second order).
    let k = f * ny / (g * g * g);
    for a in 0..3 {
        j[a] = j[a] / g + k * r1xn[a];
    }
    for a in 3..LOCAL {
        j[a] /= g;
    }
    (f / g, j)
}

fn validate(profiles: &Profiles<'_>, model: &CylinderModel) -> Result<()> {
    let (m, p) = (profiles.m, profiles.p);
    if profiles.x.len() != m * p || profiles.z.len() != m * p {
        return Err(Error::input(format!(
            "joint cylinder fit: x/z hold {}/{} values; expected M*P = {m}*{p}",
            profiles.x.len(),
            profiles.z.len()
        )));
    }
    if profiles.theta.len() != m || profiles.station.len() != m {
        return Err(Error::input(format!(
            "joint cylinder fit: theta/station hold {}/{} values; expected one per profile (M = {m})",
            profiles.theta.len(),
            profiles.station.len()
        )));
    }
    let k = model.t_stage_laser.len();
    if k == 0 {
        return Err(Error::input("joint cylinder fit: no station poses given"));
    }
    if let Some(bad) = profiles.station.iter().find(|&&s| s >= k) {
        return Err(Error::input(format!("joint cylinder fit: station index {bad} >= number of poses {k}")));
    }
    crate::error::ensure_finite(profiles.theta, "joint cylinder fit theta")?;
    crate::error::ensure_finite(&model.centre, "joint cylinder fit initial centre line")?;
    if !(model.radius.is_finite() && model.radius > 0.0) {
        return Err(Error::input(format!("joint cylinder fit: initial radius {} must be positive", model.radius)));
    }
    for (i, t) in model.t_stage_laser.iter().enumerate() {
        crate::frames::validate_rigid(t, &format!("T_stage_laser[{i}]"))?;
    }
    Ok(())
}

struct Acc {
    blocks: Vec<(SMatrix<f64, LOCAL, LOCAL>, SVector<f64, LOCAL>)>,
    cost: f64,
}

impl Acc {
    fn new(k: usize) -> Self {
        Acc { blocks: vec![(SMatrix::zeros(), SVector::zeros()); k], cost: 0.0 }
    }
    fn merge(mut self, other: Acc) -> Acc {
        for (a, b) in self.blocks.iter_mut().zip(other.blocks) {
            a.0 += b.0;
            a.1 += b.1;
        }
        self.cost += other.cost;
        self
    }
}

/// Profiles per partial sum of the normal equations and costs ([`ordered_par_fold`]): the sums
/// are added in a fixed order, so a calibration is the same bits on every run and thread count.
const PROFILES_PER_SUM: usize = 16;

/// Weighted cost, normal equations (full parameter space) for the current model.
fn accumulate(
    profiles: &Profiles<'_>,
    model: &CylinderModel,
    pivots: &[f64],
    robust: Robust,
    scale: f64,
) -> (DMatrix<f64>, DVector<f64>, f64) {
    let k = model.t_stage_laser.len();
    let st = prep(model, pivots);
    let p = profiles.p;
    let acc = ordered_par_fold(
        profiles.m,
        PROFILES_PER_SUM,
        || Acc::new(k),
        |mut acc, i| {
                let s = &st[profiles.station[i]];
                let (stt, ct) = profiles.theta[i].sin_cos();
                let block = &mut acc.blocks[profiles.station[i]];
                for j in i * p..(i + 1) * p {
                    let (x, z) = (profiles.x[j], profiles.z[j]);
                    if !(x.is_finite() && z.is_finite()) {
                        continue;
                    }
                    let (r, jac) = point_residual(s, ct, stt, x, z, &model.centre, model.radius);
                    let w = robust.weight(r, scale);
                    if w == 0.0 {
                        continue;
                    }
                    // Upper triangle only (the block is symmetric; mirrored once at the end).
                    for a in 0..LOCAL {
                        let wa = w * jac[a];
                        if wa == 0.0 {
                            continue;
                        }
                        for b in a..LOCAL {
                            block.0[(a, b)] += wa * jac[b];
                        }
                        block.1[a] += wa * r;
                    }
                    acc.cost += w * r * r;
                }
                acc
        },
        Acc::merge,
    );
    let n = 3 + 3 * k + 5;
    let mut jtj = DMatrix::<f64>::zeros(n, n);
    let mut jtr = DVector::<f64>::zeros(n);
    let mut blocks = acc.blocks;
    for (b, _) in blocks.iter_mut() {
        for a in 0..LOCAL {
            for c in 0..a {
                b[(a, c)] = b[(c, a)];
            }
        }
    }
    for (s, (b, g)) in blocks.iter().enumerate() {
        let idx: Vec<usize> = (0..3).chain(3 + 3 * s..6 + 3 * s).chain(3 + 3 * k..n).collect();
        for (a, &ia) in idx.iter().enumerate() {
            jtr[ia] += g[a];
            for (bb, &ib) in idx.iter().enumerate() {
                jtj[(ia, ib)] += b[(a, bb)];
            }
        }
    }
    (jtj, jtr, acc.cost)
}

/// Derivative of the robust influence function `psi(r) = w(r) r` at `r` for the scale `sigma`:
/// the curvature of the robust cost that the sandwich covariance's "bread" needs (Huber: 1 inside
/// `k sigma`, 0 outside; Tukey: `(1 - u^2)(1 - 5 u^2)` for `u = r / c` inside `c`).
#[inline]
fn psi_prime(robust: Robust, r: f64, sigma: f64) -> f64 {
    match robust {
        Robust::None => 1.0,
        Robust::Huber => {
            if r.abs() <= 1.345 * sigma { 1.0 } else { 0.0 }
        }
        Robust::Tukey => {
            let c = 4.685 * sigma;
            if r.abs() >= c {
                0.0
            } else {
                let u2 = (r / c).powi(2);
                (1.0 - u2) * (1.0 - 5.0 * u2)
            }
        }
    }
}

/// The two halves of the M-estimator's sandwich covariance at the solution (full parameter
/// space, priors excluded): the "bread" `H = sum psi'(r_i) j_i j_i^T` (the Gauss-Newton curvature
/// of the robust cost) and the "meat" `B = sum_profiles g_p g_p^T`, `g_p = sum_{i in p} psi(r_i)
/// j_i`, the score's variance estimated from the residuals themselves, one cluster per profile.
fn sandwich_parts(profiles: &Profiles<'_>, model: &CylinderModel, pivots: &[f64], robust: Robust, scale: f64) -> (DMatrix<f64>, DMatrix<f64>) {
    let k = model.t_stage_laser.len();
    let st = prep(model, pivots);
    let p = profiles.p;
    type Blocks = Vec<(SMatrix<f64, LOCAL, LOCAL>, SMatrix<f64, LOCAL, LOCAL>)>;
    let zero = || -> Blocks { vec![(SMatrix::zeros(), SMatrix::zeros()); k] };
    let blocks = ordered_par_fold(
        profiles.m,
        PROFILES_PER_SUM,
        zero,
        |mut acc, i| {
            let s = &st[profiles.station[i]];
            let (stt, ct) = profiles.theta[i].sin_cos();
            let block = &mut acc[profiles.station[i]];
            let mut g = SVector::<f64, LOCAL>::zeros();
            for j in i * p..(i + 1) * p {
                let (x, z) = (profiles.x[j], profiles.z[j]);
                if !(x.is_finite() && z.is_finite()) {
                    continue;
                }
                let (r, jac) = point_residual(s, ct, stt, x, z, &model.centre, model.radius);
                let dpsi = psi_prime(robust, r, scale);
                if dpsi != 0.0 {
                    block.0 += (jac * jac.transpose()) * dpsi;
                }
                g += jac * (robust.weight(r, scale) * r);
            }
            block.1 += g * g.transpose();
            acc
        },
        |mut a: Blocks, b| {
            for (x, y) in a.iter_mut().zip(b) {
                x.0 += y.0;
                x.1 += y.1;
            }
            a
        },
    );
    let n = 3 + 3 * k + 5;
    let (mut h, mut b) = (DMatrix::<f64>::zeros(n, n), DMatrix::<f64>::zeros(n, n));
    for (s, (bh, bb)) in blocks.iter().enumerate() {
        let idx: Vec<usize> = (0..3).chain(3 + 3 * s..6 + 3 * s).chain(3 + 3 * k..n).collect();
        for (a, &ia) in idx.iter().enumerate() {
            for (c, &ic) in idx.iter().enumerate() {
                h[(ia, ic)] += bh[(a, c)];
                b[(ia, ic)] += bb[(a, c)];
            }
        }
    }
    (h, b)
}

/// All residuals (NaN for invalid points), in grid order.
fn residuals(profiles: &Profiles<'_>, model: &CylinderModel, pivots: &[f64]) -> Vec<f64> {
    let st = prep(model, pivots);
    let u = centre_dir(&model.centre);
    let p = profiles.p;
    let mut out = vec![f64::NAN; profiles.m * p];
    out.par_chunks_mut(p.max(1)).enumerate().for_each(|(i, row)| {
        let s = &st[profiles.station[i]];
        let (stt, ct) = profiles.theta[i].sin_cos();
        for (jj, r) in row.iter_mut().enumerate() {
            let j = i * p + jj;
            let (x, z) = (profiles.x[j], profiles.z[j]);
            if x.is_finite() && z.is_finite() {
                *r = point_value(s, ct, stt, x, z, &model.centre, &u, model.radius);
            }
        }
    });
    out
}

/// Robust scale (1.4826 MAD) of the residuals of every `stride`-th profile, so that at most
/// ~200k residuals are sorted whatever the scan size.
fn robust_scale_sampled(profiles: &Profiles<'_>, model: &CylinderModel, pivots: &[f64]) -> f64 {
    let n_valid_est = profiles.x.iter().step_by(97).filter(|v| v.is_finite()).count() * 97;
    let stride = (n_valid_est / 200_000).max(1);
    let st = prep(model, pivots);
    let u = centre_dir(&model.centre);
    let u = &u;
    let p = profiles.p;
    let mut sample: Vec<f64> = (0..profiles.m)
        .into_par_iter()
        .step_by(stride)
        .flat_map_iter(|i| {
            let s = &st[profiles.station[i]];
            let (stt, ct) = profiles.theta[i].sin_cos();
            (i * p..(i + 1) * p).filter_map(move |j| {
                let (x, z) = (profiles.x[j], profiles.z[j]);
                (x.is_finite() && z.is_finite()).then(|| point_value(s, ct, stt, x, z, &model.centre, u, model.radius).abs())
            })
        })
        .collect();
    if sample.is_empty() {
        return 0.0;
    }
    let mid = sample.len() / 2;
    let (_, m, _) = sample.select_nth_unstable_by(mid, |a, b| a.total_cmp(b));
    1.4826 * *m
}

/// Apply a full-length parameter step to the model.
fn apply_step(model: &CylinderModel, pivots: &[f64], step: &DVector<f64>) -> CylinderModel {
    let k = model.t_stage_laser.len();
    let omega = Vector3::new(step[0], step[1], step[2]);
    let rot = Rotation3::new(omega);
    let rm: Matrix3<f64> = *rot.matrix();
    let t_stage_laser = model
        .t_stage_laser
        .iter()
        .enumerate()
        .map(|(s, t)| {
            let pivot = Vector3::new(pivots[s], 0.0, 0.0);
            let r = t.fixed_view::<3, 3>(0, 0).into_owned();
            let tr = Vector3::new(t[(0, 3)], t[(1, 3)], t[(2, 3)]);
            let tau = Vector3::new(step[3 + 3 * s], step[4 + 3 * s], step[5 + 3 * s]);
            let r_new = rm * r;
            // Re-orthonormalise so round-off never accumulates over iterations.
            let r_new = Rotation3::from_matrix_unchecked(r_new).renormalize_and_get();
            let t_new = pivot + rm * (tr - pivot) + tau;
            let mut out = Matrix4::identity();
            out.fixed_view_mut::<3, 3>(0, 0).copy_from(&r_new);
            out[(0, 3)] = t_new.x;
            out[(1, 3)] = t_new.y;
            out[(2, 3)] = t_new.z;
            out
        })
        .collect();
    let o = 3 + 3 * k;
    CylinderModel {
        t_stage_laser,
        centre: [model.centre[0] + step[o], model.centre[1] + step[o + 1], model.centre[2] + step[o + 2], model.centre[3] + step[o + 3]],
        radius: model.radius + step[o + 4],
    }
}

trait Renorm {
    fn renormalize_and_get(self) -> Matrix3<f64>;
}
impl Renorm for Rotation3<f64> {
    fn renormalize_and_get(mut self) -> Matrix3<f64> {
        self.renormalize();
        *self.matrix()
    }
}

/// Parameter names in the order of the full parameter vector.
pub fn parameter_names(k: usize) -> Vec<String> {
    let mut names: Vec<String> = ["omega_x", "omega_y", "omega_z"].iter().map(|s| s.to_string()).collect();
    for s in 0..k {
        for a in ["x", "y", "z"] {
            names.push(format!("tau{s}_{a}"));
        }
    }
    for n in ["c_y", "c_z", "w_y", "w_z", "radius"] {
        names.push(n.to_string());
    }
    names
}

/// Refine `init` by robust Levenberg-Marquardt over every valid point; see the module docs.
///
/// Errors (`Calibration`): fewer than `min_points` valid points, a singular problem (a free
/// parameter the data cannot observe), or a solution that is not finite.
pub fn fit_joint(profiles: &Profiles<'_>, init: &CylinderModel, freedom: &Freedom, opts: &JointOptions) -> Result<JointFit> {
    validate(profiles, init)?;
    let k = init.t_stage_laser.len();
    let free = freedom.mask(k)?;
    let n_full = free.len();
    let idx: Vec<usize> = (0..n_full).filter(|&i| free[i]).collect();
    let nf = idx.len();
    let n_points = profiles.x.iter().zip(profiles.z).filter(|(a, b)| a.is_finite() && b.is_finite()).count();
    if n_points < opts.min_points.max(nf + 1) {
        return Err(Error::Calibration(format!(
            "joint cylinder fit: {n_points} valid points, need at least {}",
            opts.min_points.max(nf + 1)
        )));
    }
    let pivots: Vec<f64> = init.t_stage_laser.iter().map(|t| t[(0, 3)]).collect();
    let mut model = init.clone();
    let mut scale = robust_scale_sampled(profiles, &model, &pivots).max(1e-9);
    let mut lambda = 1e-4;
    let mut iterations = 0;
    let prior: Vec<f64> = (0..n_full)
        .map(|i| match freedom.prior_std.get(i) {
            Some(&sd) if sd > 0.0 && sd.is_finite() => 1.0 / (sd * sd),
            _ => 0.0,
        })
        .collect();
    let mut deviation = DVector::<f64>::zeros(n_full);
    let add_prior = |jtj: &mut DMatrix<f64>, jtr: &mut DVector<f64>, dev: &DVector<f64>, scale: f64| -> f64 {
        let mut c = 0.0;
        for i in 0..n_full {
            if prior[i] > 0.0 {
                let w = scale * scale * prior[i];
                jtj[(i, i)] += w;
                jtr[i] += w * dev[i];
                c += w * dev[i] * dev[i];
            }
        }
        c
    };
    let prior_cost = |dev: &DVector<f64>, scale: f64| -> f64 {
        (0..n_full).map(|i| scale * scale * prior[i] * dev[i] * dev[i]).sum()
    };
    for _ in 0..opts.max_iter {
        iterations += 1;
        let (mut jtj, mut jtr, mut cost) = accumulate(profiles, &model, &pivots, opts.robust, scale);
        cost += add_prior(&mut jtj, &mut jtr, &deviation, scale);
        let a = DMatrix::from_fn(nf, nf, |r, c| jtj[(idx[r], idx[c])]);
        let g = DVector::from_fn(nf, |r, _| jtr[idx[r]]);
        let mut accepted = false;
        let mut small = false;
        for _ in 0..8 {
            let mut damped = a.clone();
            for i in 0..nf {
                damped[(i, i)] += lambda * a[(i, i)].max(1e-12);
            }
            let Some(ch) = damped.cholesky() else {
                lambda *= 10.0;
                continue;
            };
            let step_free = ch.solve(&(-&g));
            let mut step = DVector::<f64>::zeros(n_full);
            for (r, &i) in idx.iter().enumerate() {
                step[i] = step_free[r];
            }
            let trial = apply_step(&model, &pivots, &step);
            let (_, _, trial_cost) = accumulate_cost_only(profiles, &trial, &pivots, opts.robust, scale);
            let trial_cost = trial_cost + prior_cost(&(&deviation + &step), scale);
            if trial_cost.is_finite() && trial_cost <= cost {
                deviation += &step;
                // Convergence on the predicted decrease relative to the cost.
                // Converged when a step gains less than 1e-7 of the cost: the parameters then move
                // by a small fraction of their standard deviations.
                small = (cost - trial_cost) <= 1e-7 * cost.max(1e-300);
                model = trial;
                lambda = (lambda * 0.3).max(1e-10);
                accepted = true;
                break;
            }
            lambda *= 10.0;
        }
        scale = robust_scale_sampled(profiles, &model, &pivots).max(1e-9);
        if !accepted || small {
            break;
        }
    }
    let res = residuals(profiles, &model, &pivots);
    let (mut jtj, mut jtr_final, _) = accumulate(profiles, &model, &pivots, opts.robust, scale);
    add_prior(&mut jtj, &mut jtr_final, &deviation, scale);
    let a = DMatrix::from_fn(nf, nf, |r, c| jtj[(idx[r], idx[c])]);
    let (mut wss, mut ss_in, mut n_in) = (0.0, 0.0, 0usize);
    let limit = 3.0 * scale;
    let mut profile_rms = vec![0.0; profiles.m];
    for i in 0..profiles.m {
        let (mut s, mut c) = (0.0, 0usize);
        for &r in &res[i * profiles.p..(i + 1) * profiles.p] {
            if !r.is_finite() {
                continue;
            }
            let w = opts.robust.weight(r, scale);
            wss += w * r * r;
            if r.abs() <= limit {
                ss_in += r * r;
                n_in += 1;
                s += r * r;
                c += 1;
            }
        }
        profile_rms[i] = if c > 0 { (s / c as f64).sqrt() } else { 0.0 };
    }
    // The M-estimator's sandwich covariance H^-1 B H^-1 (Huber 1981, ch. 7): H the robust cost's
    // curvature (psi' weights plus the priors), B the score's variance from the residuals, one
    // cluster per profile (plus the priors' own variance, s^4 P, for a prior centred on a truth
    // drawn from it). `sigma_hat^2 (J^T W J)^-1` with `sigma_hat^2 = sum w r^2 / (sum w - n)` is
    // not this covariance: for Huber weights on Gaussian noise it is 8.7 % too small in std (the
    // 95 % efficiency and the weighted variance's shortfall), it does not see noise whose size
    // varies over the profile (depth noise along z_L is cos(phi) times smaller normal to a
    // surface seen at phi), nor errors shared by a profile's points; with spikes it was too large.
    let (h, mut b) = sandwich_parts(profiles, &model, &pivots, opts.robust, scale);
    // Residuals at the solution are smaller than the errors by the fitted parameters' leverage:
    // with G balanced clusters and n free parameters E[B_hat] = (1 - n/G) B, hence G / (G - n)
    // (the cluster-robust CR1 correction).
    let clusters = (0..profiles.m).filter(|&i| res[i * profiles.p..(i + 1) * profiles.p].iter().any(|r| r.is_finite())).count() as f64;
    b *= clusters / (clusters - nf as f64).max(1.0);
    let s2p = scale * scale;
    let hh = DMatrix::from_fn(nf, nf, |r, c| h[(idx[r], idx[c])] + if r == c { s2p * prior[idx[r]] } else { 0.0 });
    let bb = DMatrix::from_fn(nf, nf, |r, c| b[(idx[r], idx[c])] + if r == c { s2p * s2p * prior[idx[r]] } else { 0.0 });
    let hinv = hh.try_inverse().filter(|_| a.clone().try_inverse().is_some()).ok_or_else(|| {
        Error::Calibration("joint cylinder fit: the data cannot observe every free parameter (singular normal matrix)".into())
    })?;
    let c = &hinv * bb * &hinv;
    let mut cov = DMatrix::<f64>::zeros(n_full, n_full);
    for (r, &i) in idx.iter().enumerate() {
        for (cc, &j) in idx.iter().enumerate() {
            cov[(i, j)] = 0.5 * (c[(r, cc)] + c[(cc, r)]);
        }
    }
    let rms = if n_in > 0 { (ss_in / n_in as f64).sqrt() } else { f64::INFINITY };
    let finite = rms.is_finite()
        && cov.iter().all(|v| v.is_finite())
        && model.centre.iter().all(|v| v.is_finite())
        && model.radius.is_finite()
        && model.t_stage_laser.iter().all(|t| t.iter().all(|v| v.is_finite()));
    if !finite {
        return Err(Error::Calibration("joint cylinder fit: the solution is not finite".into()));
    }
    Ok(JointFit {
        model,
        pivots,
        names: parameter_names(k),
        free,
        covariance: cov,
        rms,
        sigma: scale,
        n_points,
        n_inliers: n_in,
        iterations,
        cost: wss,
        profile_rms,
    })
}

/// Weighted cost only (no Jacobian): used to test LM trial steps cheaply.
fn accumulate_cost_only(profiles: &Profiles<'_>, model: &CylinderModel, pivots: &[f64], robust: Robust, scale: f64) -> ((), (), f64) {
    let st = prep(model, pivots);
    let u = centre_dir(&model.centre);
    let p = profiles.p;
    let cost = ordered_par_fold(
        profiles.m,
        PROFILES_PER_SUM,
        || 0.0,
        |mut c, i| {
            let s = &st[profiles.station[i]];
            let (stt, ct) = profiles.theta[i].sin_cos();
            for j in i * p..(i + 1) * p {
                let (x, z) = (profiles.x[j], profiles.z[j]);
                if x.is_finite() && z.is_finite() {
                    let r = point_value(s, ct, stt, x, z, &model.centre, &u, model.radius);
                    c += robust.weight(r, scale) * r * r;
                }
            }
            c
        },
        |a, b| a + b,
    );
    ((), (), cost)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conic::tests::Rng;

    fn rx(t: f64) -> Matrix4<f64> {
        let (s, c) = t.sin_cos();
        Matrix4::new(1.0, 0.0, 0.0, 0.0, 0.0, c, -s, 0.0, 0.0, s, c, 0.0, 0.0, 0.0, 0.0, 1.0)
    }

    fn pose(axis: Vector3<f64>, angle: f64, t: Vector3<f64>) -> Matrix4<f64> {
        let r = Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(axis), angle);
        let mut m = Matrix4::identity();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(r.matrix());
        m[(0, 3)] = t.x;
        m[(1, 3)] = t.y;
        m[(2, 3)] = t.z;
        m
    }

    /// Cross-section scanner at axial position s looking down (-z_S): laser x along y_S, laser
    /// normal y_L along -x_S... chosen so that the laser plane is x_S = s (nominal).
    fn nominal_cross(s: f64) -> Matrix4<f64> {
        // columns: x_L -> y_S, y_L -> x_S, z_L -> -z_S would be left-handed; use z_L -> z_S
        // with x_L -> -y_S: det([-y, x, z]) = +1.
        let mut m = Matrix4::identity();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(&Matrix3::new(0.0, 1.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, 1.0));
        m[(0, 3)] = s;
        m[(2, 3)] = 80.0; // scanner 80 mm above the axis
        m
    }

    /// Ray-cast a cylinder (true model) with laser rays along -z_L from x_L in [-span, span].
    fn scan(truth: &CylinderModel, m_per: usize, p: usize, sigma: f64, rng: &mut Rng) -> (Vec<f64>, Vec<f64>, Vec<f64>, Vec<usize>) {
        scan_with(truth, m_per, p, rng, &mut |r: &mut Rng, _| (sigma * r.normal(), sigma * r.normal()))
    }

    /// `scan` with the noise (dx_L, dz_L) of each point drawn by `noise` (given the profile's index).
    fn scan_with(
        truth: &CylinderModel,
        m_per: usize,
        p: usize,
        rng: &mut Rng,
        noise: &mut dyn FnMut(&mut Rng, usize) -> (f64, f64),
    ) -> (Vec<f64>, Vec<f64>, Vec<f64>, Vec<usize>) {
        let k = truth.t_stage_laser.len();
        let (mut xs, mut zs, mut th, mut stn) = (vec![], vec![], vec![], vec![]);
        let ut = Vector3::new(1.0, truth.centre[2], truth.centre[3]).normalize();
        let c0 = Vector3::new(0.0, truth.centre[0], truth.centre[1]);
        for s in 0..k {
            for i in 0..m_per {
                let theta = 2.0 * std::f64::consts::PI * i as f64 / m_per as f64 + 0.1;
                // Part frame at theta=0 (S coordinates) -> laser frame.
                let t_l_p = truth.t_stage_laser[s].try_inverse().unwrap() * rx(theta);
                let t_p_l = t_l_p.try_inverse().unwrap();
                for j in 0..p {
                    let x = -18.0 + 36.0 * j as f64 / (p - 1) as f64;
                    // Ray (x, 0, z) for z decreasing; in P0 coords: o + t d.
                    let o = (t_p_l * nalgebra::Vector4::new(x, 0.0, 0.0, 1.0)).xyz();
                    let d = (t_p_l * nalgebra::Vector4::new(0.0, 0.0, -1.0, 0.0)).xyz();
                    // |((o + t d) - c0) x u| = r: quadratic in t.
                    let a0 = (o - c0).cross(&ut);
                    let b0 = d.cross(&ut);
                    let (qa, qb, qc) = (b0.dot(&b0), 2.0 * a0.dot(&b0), a0.dot(&a0) - truth.radius * truth.radius);
                    let disc = qb * qb - 4.0 * qa * qc;
                    th.push(0.0);
                    if disc < 0.0 {
                        xs.push(f64::NAN);
                        zs.push(f64::NAN);
                        continue;
                    }
                    let t = (-qb - disc.sqrt()) / (2.0 * qa);
                    let (dx, dz) = noise(rng, s * m_per + i);
                    xs.push(x + dx);
                    zs.push(-t + dz);
                }
                th.truncate(th.len() - p);
                th.push(theta);
                stn.push(s);
            }
        }
        (xs, zs, th, stn)
    }

    #[test]
    fn recovers_axis_tilt_eccentricity_and_radius_from_three_stations() {
        let stations = [40.0, 90.0, 140.0];
        // Truth: stage axis tilted 0.3 deg against the laser normal; per-station lateral slide error.
        let err = pose(Vector3::new(0.2, 1.0, 0.6), 0.3f64.to_radians(), Vector3::new(0.0, 0.15, -0.1));
        let truth = CylinderModel {
            t_stage_laser: stations.iter().enumerate().map(|(i, &s)| {
                let mut t = err * nominal_cross(s);
                t[(1, 3)] += 0.02 * i as f64;
                t
            }).collect(),
            centre: [0.35, -0.45, 0.004, -0.003],
            radius: 25.0,
        };
        let mut rng = Rng::new(42);
        let (x, z, theta, station) = scan(&truth, 180, 300, 0.03, &mut rng);
        let m = theta.len();
        let profiles = Profiles { x: &x, z: &z, m, p: 300, theta: &theta, station: &station };
        let init = CylinderModel {
            t_stage_laser: stations.iter().map(|&s| nominal_cross(s)).collect(),
            centre: [0.0, 0.0, 0.0, 0.0],
            radius: 25.3,
        };
        let freedom = Freedom {
            rotation: [false, true, true],
            translation: vec![[false, true, true]; 3],
            centre: [true; 4],
            radius: true,
            prior_std: vec![],
        };
        let fit = fit_joint(&profiles, &init, &freedom, &JointOptions::default()).unwrap();
        let c = fit.model.centre;
        let sd = |name: &str| {
            let i = fit.names.iter().position(|n| n == name).unwrap();
            fit.covariance[(i, i)].sqrt()
        };
        assert!((fit.model.radius - 25.0).abs() < 0.002, "radius {}", fit.model.radius);
        assert!((c[2] - 0.004).abs() < 4.0 * sd("w_y") && (c[3] + 0.003).abs() < 4.0 * sd("w_z"), "{c:?}");
        // Eccentricity vector where each station's laser plane meets the axis (gauge-free).
        for (te_, tt_) in fit.model.t_stage_laser.iter().zip(&truth.t_stage_laser) {
            let s_of = |t: &Matrix4<f64>| {
                let (n, o) = (Vector3::new(t[(0, 1)], t[(1, 1)], t[(2, 1)]), Vector3::new(t[(0, 3)], t[(1, 3)], t[(2, 3)]));
                n.dot(&o) / n.x
            };
            let (se, st_) = (s_of(te_), s_of(tt_));
            let ee = (c[0] + c[2] * se, c[1] + c[3] * se);
            let et = (0.35 + 0.004 * st_, -0.45 - 0.003 * st_);
            assert!((ee.0 - et.0).abs() < 0.003 && (ee.1 - et.1).abs() < 0.003, "eccentricity {ee:?} vs {et:?}");
        }
        // Laser tilt: angle between the laser normal y_L (in S) and x_S.
        let tilt = |t: &Matrix4<f64>| Vector3::new(t[(0, 1)], t[(1, 1)], t[(2, 1)]).angle(&Vector3::x());
        let (te, tt) = (tilt(&fit.model.t_stage_laser[0]), tilt(&truth.t_stage_laser[0]));
        // Laser tilt is observable only to second order in a cross-section: within 3 of its std.
        let tilt_sd = (sd("omega_y").powi(2) + sd("omega_z").powi(2)).sqrt();
        assert!((te - tt).abs() < 3.0 * tilt_sd, "tilt {} vs {} (sd {})", te.to_degrees(), tt.to_degrees(), tilt_sd.to_degrees());
        assert!((fit.rms - 0.03).abs() < 0.003, "rms {}", fit.rms);
        assert!(sd("w_y") > 0.0 && sd("w_y") < 1e-3);
    }

    /// A calibration is the same bits on any thread count: its normal equations, sandwich
    /// covariance and costs are summed in a fixed order.
    #[test]
    fn the_fit_is_the_same_bits_on_any_thread_count() {
        let stations = [40.0, 90.0];
        let err = pose(Vector3::new(0.2, 1.0, 0.6), 0.3f64.to_radians(), Vector3::new(0.0, 0.15, -0.1));
        let truth = CylinderModel {
            t_stage_laser: stations.iter().map(|&s| err * nominal_cross(s)).collect(),
            centre: [0.35, -0.45, 0.004, -0.003],
            radius: 25.0,
        };
        let mut rng = Rng::new(7);
        let (x, z, theta, station) = scan(&truth, 120, 300, 0.03, &mut rng);
        let profiles = Profiles { x: &x, z: &z, m: theta.len(), p: 300, theta: &theta, station: &station };
        let init = CylinderModel { t_stage_laser: stations.iter().map(|&s| nominal_cross(s)).collect(), centre: [0.0; 4], radius: 25.3 };
        let freedom = Freedom {
            rotation: [false, true, true],
            translation: vec![[false, true, true]; 2],
            centre: [true; 4],
            radius: true,
            prior_std: vec![],
        };
        let on = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            pool.install(|| fit_joint(&profiles, &init, &freedom, &JointOptions::default()).unwrap())
        };
        let one = on(1);
        for threads in [2, 3, 5] {
            let fit = on(threads);
            assert_eq!(fit.model.centre, one.model.centre, "{threads} threads");
            assert_eq!(fit.model.t_stage_laser, one.model.t_stage_laser, "{threads} threads");
            assert_eq!(fit.covariance, one.covariance, "{threads} threads");
        }
    }

    /// The reported std must describe the real error: over 30 seeds of a small three-station
    /// scan whose depth noise is along z_L only (its size normal to the surface falls as cos phi
    /// toward the silhouette), 0.05 mm per point plus 0.01 mm shared by every point of a profile
    /// (a profile-wide depth jitter), the RMS of (estimate - truth) / std of the cylinder's c_y,
    /// c_z, w_y, w_z and radius lies within 0.8-1.25. The former `sigma_hat^2 (J^T W J)^-1`,
    /// which treats every point as independent with one noise level, fails here (computed at the
    /// same solutions below).
    #[test]
    fn reported_std_matches_the_error_over_seeds() {
        let stations = [40.0, 90.0, 140.0];
        let truth = CylinderModel {
            t_stage_laser: stations.iter().enumerate().map(|(i, &s)| {
                let mut t = nominal_cross(s);
                t[(1, 3)] += 0.02 * i as f64;
                t
            }).collect(),
            centre: [0.35, -0.45, 0.004, -0.003],
            radius: 25.0,
        };
        let freedom = Freedom {
            rotation: [false; 3],
            translation: vec![[false, true, true]; 3],
            centre: [true; 4],
            radius: true,
            prior_std: vec![],
        };
        let names = ["c_y", "c_z", "w_y", "w_z", "radius"];
        let true_vals = [0.35, -0.45, 0.004, -0.003, 25.0];
        let (mut sum_z2, mut old_z2, mut n) = (0.0, 0.0, 0usize);
        let mut per: Vec<f64> = vec![0.0; 5];
        let seeds = 30;
        for seed in 0..seeds {
            let mut rng = Rng::new(1000 + seed);
            let (mut last, mut shared) = (usize::MAX, 0.0);
            let mut noise = |r: &mut Rng, profile: usize| {
                if profile != last {
                    (last, shared) = (profile, 0.01 * r.normal());
                }
                (0.0, shared + 0.05 * r.normal())
            };
            let (x, z, theta, station) = scan_with(&truth, 72, 90, &mut rng, &mut noise);
            let profiles = Profiles { x: &x, z: &z, m: theta.len(), p: 90, theta: &theta, station: &station };
            let init = CylinderModel { t_stage_laser: stations.iter().map(|&s| nominal_cross(s)).collect(), centre: [0.0; 4], radius: 25.2 };
            let fit = fit_joint(&profiles, &init, &freedom, &JointOptions::default()).unwrap();
            let est = [fit.model.centre[0], fit.model.centre[1], fit.model.centre[2], fit.model.centre[3], fit.model.radius];
            // The former propagation, sigma_hat^2 (J^T W J)^-1, at the same solution: the test
            // must fail with it.
            let (jtj, _, _) = accumulate(&profiles, &fit.model, &fit.pivots, Robust::Huber, fit.sigma);
            let (mut wss, mut sw) = (0.0, 0.0);
            for r in residuals(&profiles, &fit.model, &fit.pivots).into_iter().filter(|r| r.is_finite()) {
                let w = Robust::Huber.weight(r, fit.sigma);
                wss += w * r * r;
                sw += w;
            }
            let idx: Vec<usize> = (0..fit.free.len()).filter(|&i| fit.free[i]).collect();
            let old = DMatrix::from_fn(idx.len(), idx.len(), |r, c| jtj[(idx[r], idx[c])]).try_inverse().unwrap()
                * (wss / (sw - idx.len() as f64));
            for (q, name) in names.iter().enumerate() {
                let i = fit.names.iter().position(|nm| nm == name).unwrap();
                let z = (est[q] - true_vals[q]) / fit.covariance[(i, i)].sqrt();
                sum_z2 += z * z;
                per[q] += z * z;
                let io = idx.iter().position(|&j| j == i).unwrap();
                old_z2 += ((est[q] - true_vals[q]) / old[(io, io)].sqrt()).powi(2);
                n += 1;
            }
        }
        let rms = (sum_z2 / n as f64).sqrt();
        let per: Vec<f64> = per.iter().map(|v| (v / seeds as f64).sqrt()).collect();
        let old_rms = (old_z2 / n as f64).sqrt();
        eprintln!("RMS of error / std over {seeds} seeds: {rms:.3} (per parameter {per:.2?}); former propagation {old_rms:.3}");
        assert!((0.8..=1.25).contains(&rms), "RMS of error / std over {seeds} seeds: {rms:.3} (per parameter {per:.2?})");
        assert!(!(0.8..=1.25).contains(&old_rms), "the former propagation passes too: {old_rms:.3}");
    }

    #[test]
    fn too_few_points_and_bad_stations_are_errors() {
        let init = CylinderModel { t_stage_laser: vec![nominal_cross(0.0)], centre: [0.0; 4], radius: 25.0 };
        let x = vec![f64::NAN; 20];
        let z = vec![f64::NAN; 20];
        let theta = vec![0.0; 2];
        let station = vec![0usize; 2];
        let profiles = Profiles { x: &x, z: &z, m: 2, p: 10, theta: &theta, station: &station };
        let fr = Freedom { rotation: [false; 3], translation: vec![[false, true, true]], centre: [true, true, false, false], radius: true, prior_std: vec![] };
        let e = fit_joint(&profiles, &init, &fr, &JointOptions::default()).unwrap_err();
        assert!(matches!(e, Error::Calibration(_)) && e.to_string().contains("valid points"), "{e}");
        let station = vec![0usize, 3];
        let profiles = Profiles { station: &station, ..profiles };
        assert!(matches!(fit_joint(&profiles, &init, &fr, &JointOptions::default()), Err(Error::Input(_))));
    }
}

#[cfg(test)]
mod jacobian_check {
    use super::*;

    #[test]
    fn analytic_jacobian_matches_finite_differences() {
        let mut t = Matrix4::identity();
        let r = Rotation3::from_euler_angles(0.1, -0.2, 0.3);
        t.fixed_view_mut::<3, 3>(0, 0).copy_from(r.matrix());
        t[(0, 3)] = 50.0;
        t[(1, 3)] = 3.0;
        t[(2, 3)] = 70.0;
        let model = CylinderModel { t_stage_laser: vec![t], centre: [0.3, -0.2, 0.01, -0.02], radius: 25.0 };
        let pivots = [50.0];
        let (x, z, theta) = (4.0, -60.0, 0.7);
        let (stt, ct) = f64::sin_cos(theta);
        let st = prep(&model, &pivots);
        let (r0, j, _, _, _) = point_residual_3d(&st[0], ct, stt, x, z, &model.centre, model.radius);
        for k in 0..LOCAL {
            let mut step = DVector::<f64>::zeros(LOCAL);
            let h = 1e-6;
            step[k] = h;
            let m2 = apply_step(&model, &pivots, &step);
            let st2 = prep(&m2, &pivots);
            let (r1, _, _, _, _) = point_residual_3d(&st2[0], ct, stt, x, z, &m2.centre, m2.radius);
            let fd = (r1 - r0) / h;
            assert!((fd - j[k]).abs() < 1e-4 * (1.0 + fd.abs()), "param {k}: fd {fd} analytic {}", j[k]);
        }
    }
}

#[cfg(test)]
mod in_plane_jacobian_check {
    use super::*;

    #[test]
    fn in_plane_rotation_derivative_matches_finite_differences() {
        let mut t = Matrix4::identity();
        let r = Rotation3::from_euler_angles(0.05, -0.04, 0.03);
        t.fixed_view_mut::<3, 3>(0, 0).copy_from(r.matrix());
        t[(0, 3)] = 50.0;
        t[(2, 3)] = 20.0;
        let model = CylinderModel { t_stage_laser: vec![t], centre: [0.3, -0.2, 0.001, -0.002], radius: 25.0 };
        let pivots = [50.0];
        let (x, theta) = (9.0, 0.7);
        let (stt, ct) = f64::sin_cos(theta);
        let st = prep(&model, &pivots);
        // A point 0.3 mm off the surface: the g' term is proportional to the residual.
        let mut z = 0.0;
        for _ in 0..50 {
            let (f, _) = point_residual(&st[0], ct, stt, x, z, &model.centre, model.radius);
            z -= (f - 0.3) * 0.9;
        }
        let (f0, j) = point_residual(&st[0], ct, stt, x, z, &model.centre, model.radius);
        assert!((f0 - 0.3).abs() < 1e-3, "{f0}");
        // Tilts about y_S and z_S (the roll about x_S, held in practice, also turns the surface
        // normal, which the approximation leaves out).
        for k in 1..3 {
            let mut step = DVector::<f64>::zeros(LOCAL);
            let h = 1e-6;
            step[k] = h;
            let m2 = apply_step(&model, &pivots, &step);
            let (f1, _) = point_residual(&prep(&m2, &pivots)[0], ct, stt, x, z, &m2.centre, m2.radius);
            let fd = (f1 - f0) / h;
            assert!((fd - j[k]).abs() < 0.03 * fd.abs() + 1e-4, "omega {k}: fd {fd} analytic {}", j[k]);
        }
    }
}

#[cfg(test)]
mod value_check {
    use super::*;

    #[test]
    fn value_only_residual_equals_the_full_one() {
        let mut t = Matrix4::identity();
        t.fixed_view_mut::<3, 3>(0, 0).copy_from(Rotation3::from_euler_angles(0.02, -0.05, 0.03).matrix());
        t[(0, 3)] = 40.0;
        t[(2, 3)] = 20.0;
        let model = CylinderModel { t_stage_laser: vec![t], centre: [0.3, -0.2, 0.004, -0.002], radius: 25.0 };
        let st = prep(&model, &[40.0]);
        let u = centre_dir(&model.centre);
        for (x, z, th) in [(3.0, -15.0, 0.3), (-12.0, -21.0, 2.0), (20.0, -33.0, 4.5)] {
            let (stt, ct) = f64::sin_cos(th);
            let full = point_residual(&st[0], ct, stt, x, z, &model.centre, model.radius).0;
            let fast = point_value(&st[0], ct, stt, x, z, &model.centre, &u, model.radius);
            assert!((full - fast).abs() < 1e-12, "{full} vs {fast}");
        }
    }
}
