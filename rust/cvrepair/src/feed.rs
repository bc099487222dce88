//! Time-optimal feed scheduling along a fixed path (Verscheure et al. 2009), solved with clarabel.
//!
//! # Problem
//! A pass is a geometric path `q(s)` in the robot frame (mm), `s` its arc length. Moving along it
//! with path speed `s_dot(t)` gives the Cartesian velocity `q'(s) s_dot` and acceleration
//! `q'(s) s_ddot + q''(s) s_dot^2`. With the change of variables of Verscheure, Demeulenaere,
//! Swevers, De Schutter and Diehl (IEEE TAC 54(10), 2009)
//!
//! ```text
//!   b(s) = s_dot^2,   a(s) = s_ddot,   b'(s) = 2 a(s)
//! ```
//! every limit becomes linear in `(a, b)`:
//! - per-axis velocity `|q_i'| sqrt(b) <= v_i`  <=>  `b <= v_i^2 / q_i'^2`,
//! - the chip-load feed limit `sqrt(b) <= f_max` (`f_max = f_z * flutes * n / 60`, mm/s), as
//!   `b <= f_max^2` (with `|q'| = 1` the feed is the path speed),
//! - per-axis acceleration `|q_i' a + q_i'' b| <= A_i`,
//!
//! and the traversal time `T = int ds / sqrt(b)` is convex in `b`.
//!
//! # Discretisation
//! On a grid `s_0 < ... < s_K` (uniform here), `b_k` lives on the grid points, `a_k` is constant on
//! `[s_k, s_{k+1}]` so `b_{k+1} - b_k = 2 a_k ds` (we eliminate `a`). The acceleration limits are
//! imposed at every grid point `k` with `a_k` (and at `s_K` with `a_{K-1}`), so every sample of the
//! returned schedule satisfies every limit. With `b` linear in `s` on each interval the exact time
//! of the interval is `2 ds / (sqrt(b_k) + sqrt(b_{k+1}))`; the objective is their sum, written
//! with two second-order-cone epigraphs per interval (Verscheure's Eq. 19-21):
//!
//! ```text
//!   c_k^2 <= b_k                       (SOC: ||(b_k - 1, 2 c_k)|| <= b_k + 1)
//!   d_k (c_k + c_{k+1}) >= 1           (SOC: ||(d_k - c_k - c_{k+1}, 2)|| <= d_k + c_k + c_{k+1})
//!   minimise  sum_k 2 ds d_k
//! ```
//! At the optimum `c_k = sqrt(b_k)` and `d_k = 1 / (c_k + c_{k+1})`.
//!
//! # Scaling and structure
//! Raw data mixes `b ~ 1e3 mm^2/s^2` with `q'' ~ 1e-1 /mm` and `A ~ 1e3 mm/s^2`; solved unscaled
//! the interior point method stalls at "almost solved". We non-dimensionalise with a reference
//! speed `v_r` (the most restrictive velocity-type limit) and acceleration `A_r`: length unit
//! `L = v_r^2 / A_r`, time unit `tau = v_r / A_r`, so the scaled `b`, `a`, limits and objective
//! terms are all O(1). Every constraint couples only grid neighbours `k, k+1`, so the KKT matrix is
//! banded after clarabel's AMD ordering and each factorisation is O(K).
//!
//! Units: mm, s; feeds reported in mm/s (callers convert to mm/min for G-code).

use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettings, DefaultSolver, IPSolver, SolverStatus, SupportedConeT,
};

use crate::error::{Error, Result};

/// Kinematic limits for one pass, in the frame the path is given in (mm, s).
#[derive(Debug, Clone, Copy)]
pub struct FeedLimits {
    /// Per-axis velocity limits (mm/s), > 0.
    pub v_max: [f64; 3],
    /// Per-axis acceleration limits (mm/s^2), > 0.
    pub a_max: [f64; 3],
    /// Path-speed (feed) limit (mm/s), e.g. chip load `f_z * flutes * n / 60`; > 0.
    pub feed_max: f64,
    /// Path speed at the first sample (mm/s), >= 0.
    pub v_start: f64,
    /// Path speed at the last sample (mm/s), >= 0.
    pub v_end: f64,
}

/// Feed limit from the chip load: `f_z` (mm/tooth) x `flutes` x spindle speed (rev/min), in mm/s.
pub fn chip_load_feed_mm_s(fz_mm: f64, flutes: u32, spindle_rpm: f64) -> f64 {
    fz_mm * f64::from(flutes) * spindle_rpm / 60.0
}

/// A path sampled on a uniform arc-length grid: `s` (mm), unit tangent `dq = q'(s)` and
/// curvature vector `ddq = q''(s)` (1/mm), in the robot frame.
#[derive(Debug, Clone)]
pub struct PathSamples {
    /// Arc length at each sample (mm), strictly increasing, uniform spacing.
    pub s: Vec<f64>,
    /// Position at each sample (mm).
    pub q: Vec<[f64; 3]>,
    /// First derivative dq/ds at each sample.
    pub dq: Vec<[f64; 3]>,
    /// Second derivative d2q/ds2 at each sample (1/mm).
    pub ddq: Vec<[f64; 3]>,
}

/// The optimal schedule on the grid.
#[derive(Debug, Clone)]
pub struct FeedSchedule {
    /// Arc length of each sample (mm).
    pub s: Vec<f64>,
    /// Path speed (feed) at each sample (mm/s).
    pub speed: Vec<f64>,
    /// Path acceleration `s_ddot` on each interval (mm/s^2), K values.
    pub accel: Vec<f64>,
    /// Time at each sample from the start of the pass (s).
    pub time: Vec<f64>,
    /// Traversal time of the pass (s).
    pub total_time: f64,
    /// Interior-point iterations clarabel took.
    pub iterations: u32,
    /// "Solved" or "AlmostSolved" (the latter only after the limits were verified).
    pub status: String,
}

/// Sample a polyline (mm) uniformly in arc length with `n` points, with central-difference
/// derivatives. Corners become short high-curvature stretches, so the schedule slows for them.
pub fn sample_polyline(points: &[[f64; 3]], n: usize) -> Result<PathSamples> {
    if points.len() < 2 {
        return Err(Error::input(format!(
            "feed path: expected at least 2 points, got {}",
            points.len()
        )));
    }
    if n < 3 {
        return Err(Error::input(format!("feed path: n_grid must be >= 3, got {n}")));
    }
    crate::error::ensure_finite(&points.iter().flatten().copied().collect::<Vec<_>>(), "feed path points")?;
    // Repeated points carry no direction: drop them.
    let mut kept: Vec<[f64; 3]> = Vec::with_capacity(points.len());
    for p in points {
        if kept.last().is_none_or(|l| dist(l, p) > 1e-9) {
            kept.push(*p);
        }
    }
    if kept.len() < 2 {
        return Err(Error::input("feed path: all points coincide; expected a path longer than 1e-9 mm"));
    }
    let points = &kept[..];
    let mut cum = vec![0.0; points.len()];
    for i in 1..points.len() {
        cum[i] = cum[i - 1] + dist(&points[i], &points[i - 1]);
    }
    let length = cum[points.len() - 1];
    if length <= 1e-9 {
        return Err(Error::input("feed path: total length is zero; expected a path longer than 1e-9 mm"));
    }
    let ds = length / (n - 1) as f64;
    // Discrete curvature of a polyline: the turn at vertex v (angle theta_v between the unit
    // tangents of its two segments) spread evenly over a window of width w_v = the shorter of
    // those segments, centred on v: |q''| = theta_v / w_v along the turn's normal. An arc given
    // as chords of length c then gets its true curvature c/R / c = 1/R everywhere, a sharp
    // corner a finite spike whose integral is its angle, and a straight segment zero (a global
    // finite-difference step would smear an arc's curvature over any long neighbouring line).
    let nseg = points.len() - 1;
    let tangent = |i: usize| -> [f64; 3] {
        let l = (cum[i + 1] - cum[i]).max(1e-300);
        let (a, b) = (points[i], points[i + 1]);
        [(b[0] - a[0]) / l, (b[1] - a[1]) / l, (b[2] - a[2]) / l]
    };
    // turn[v] for interior vertices v = 1..nseg-1: curvature vector and half window.
    let mut turn: Vec<([f64; 3], f64)> = vec![([0.0; 3], 0.0); points.len()];
    for v in 1..nseg {
        let (t1, t2) = (tangent(v - 1), tangent(v));
        let d = [t2[0] - t1[0], t2[1] - t1[1], t2[2] - t1[2]];
        let dn = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        let cosang = (t1[0] * t2[0] + t1[1] * t2[1] + t1[2] * t2[2]).clamp(-1.0, 1.0);
        let w = (cum[v] - cum[v - 1]).min(cum[v + 1] - cum[v]).max(ds);
        if dn > 1e-15 {
            let k = cosang.acos() / w;
            turn[v] = ([k * d[0] / dn, k * d[1] / dn, k * d[2] / dn], 0.5 * w);
        }
    }
    let s: Vec<f64> = (0..n).map(|k| (k as f64 * ds).min(length)).collect();
    let mut q = Vec::with_capacity(n);
    let mut dq = Vec::with_capacity(n);
    let mut ddq = Vec::with_capacity(n);
    for &sk in &s {
        let seg = match cum.partition_point(|&c| c <= sk) {
            0 => 0,
            p => (p - 1).min(nseg - 1),
        };
        let l = (cum[seg + 1] - cum[seg]).max(1e-300);
        let t = ((sk - cum[seg]) / l).clamp(0.0, 1.0);
        let (a, b) = (points[seg], points[seg + 1]);
        q.push([a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]), a[2] + t * (b[2] - a[2])]);
        dq.push(tangent(seg));
        let mut c = [0.0; 3];
        for v in [seg, seg + 1] {
            let (kv, half) = turn[v];
            if half > 0.0 && (sk - cum[v]).abs() <= half * (1.0 + 1e-9) {
                for i in 0..3 {
                    c[i] += kv[i];
                }
            }
        }
        ddq.push(c);
    }
    Ok(PathSamples { s, q, dq, ddq })
}

fn dist(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

fn check_limits(l: &FeedLimits) -> Result<()> {
    for (name, vals) in [("v_max", l.v_max), ("a_max", l.a_max)] {
        if let Some(i) = vals.iter().position(|v| !(v.is_finite() && *v > 0.0)) {
            return Err(Error::input(format!(
                "feed limits: {name}[{i}] = {} must be a finite number > 0 (mm/s or mm/s^2)",
                vals[i]
            )));
        }
    }
    if !(l.feed_max.is_finite() && l.feed_max > 0.0) {
        return Err(Error::input(format!(
            "feed limits: feed_max = {} mm/s must be finite and > 0 (check f_z, flutes and spindle speed)",
            l.feed_max
        )));
    }
    for (name, v) in [("v_start", l.v_start), ("v_end", l.v_end)] {
        if !(v.is_finite() && v >= 0.0) {
            return Err(Error::input(format!("feed limits: {name} = {v} mm/s must be finite and >= 0")));
        }
    }
    Ok(())
}

/// Upper bound on `b = s_dot^2` at a sample from the velocity and feed limits (mm^2/s^2).
fn b_upper(dq: &[f64; 3], l: &FeedLimits) -> f64 {
    let mut ub = l.feed_max * l.feed_max;
    for i in 0..3 {
        if dq[i].abs() > 1e-12 {
            ub = ub.min((l.v_max[i] / dq[i]).powi(2));
        }
    }
    ub
}

/// A decision variable of the discretised problem (grid index).
#[derive(Clone, Copy)]
enum Var {
    B(usize),
    C(usize),
    D(usize),
}

/// Solve the time-optimal feed on `path` under `limits` (Verscheure's convex formulation, clarabel).
///
/// Errors: [`Error::Input`] for bad limits or samples; [`Error::Planning`] when the limits make the
/// problem infeasible (e.g. a start speed above the velocity limits, or one that cannot be braked
/// to the end speed within the pass) or the solver fails, naming the status.
pub fn schedule(path: &PathSamples, limits: &FeedLimits) -> Result<FeedSchedule> {
    check_limits(limits)?;
    let n = path.s.len();
    if n < 3 || path.dq.len() != n || path.ddq.len() != n {
        return Err(Error::input(format!(
            "feed path: s, dq, ddq must have the same length >= 3 (got {}, {}, {})",
            n,
            path.dq.len(),
            path.ddq.len()
        )));
    }
    let ds_mm = (path.s[n - 1] - path.s[0]) / (n - 1) as f64;
    if !(ds_mm > 0.0) || path.s.windows(2).any(|w| ((w[1] - w[0]) - ds_mm).abs() > 1e-6 * ds_mm.max(1.0)) {
        return Err(Error::input("feed path: s must be uniformly spaced and increasing"));
    }
    let ub_mm: Vec<f64> = path.dq.iter().map(|d| b_upper(d, limits)).collect();
    let b_start = limits.v_start * limits.v_start;
    let b_end = limits.v_end * limits.v_end;
    if b_start > ub_mm[0] * (1.0 + 1e-9) {
        return Err(Error::Planning(format!(
            "feed schedule infeasible: start speed {} mm/s exceeds the velocity/feed limit {:.6} mm/s at the first sample",
            limits.v_start,
            ub_mm[0].sqrt()
        )));
    }
    if b_end > ub_mm[n - 1] * (1.0 + 1e-9) {
        return Err(Error::Planning(format!(
            "feed schedule infeasible: end speed {} mm/s exceeds the velocity/feed limit {:.6} mm/s at the last sample",
            limits.v_end,
            ub_mm[n - 1].sqrt()
        )));
    }

    // Reference scales (see module docs): the speed actually reachable (velocity limits, or
    // accelerating over the whole path) and the smallest acceleration limit.
    let a_ref = limits.a_max.iter().cloned().fold(f64::INFINITY, f64::min);
    let length = path.s[n - 1] - path.s[0];
    let v_ub = ub_mm.iter().cloned().fold(f64::INFINITY, f64::min).sqrt();
    let v_ref = v_ub.min((a_ref * length).sqrt()).max(limits.v_start).max(limits.v_end).max(1e-9);
    let len_unit = v_ref * v_ref / a_ref;
    let ds = ds_mm / len_unit;
    // Limits are tightened by a relative 1e-5 inside the solver so its last-digit infeasibility
    // never shows as a violation of the user's limits (cost: 1e-5 of the cycle time).
    const SHRINK: f64 = 1.0 - 1e-5;
    let kk = n - 1;
    let v2 = v_ref * v_ref;
    // The boundary speeds are constants, not variables: with b_0 = 0 as a variable the cone
    // c_0^2 <= b_0 would have no strictly feasible point (Slater fails) and the interior point
    // method ends at "almost solved". Variables are interleaved per grid point (b_k, c_k, d_k) so
    // the KKT matrix is banded even before ordering; d_0 goes last.
    let (b_fix0, b_fix1) = (b_start / v2, b_end / v2);
    let idx = |v: Var| -> Option<usize> {
        match v {
            Var::B(k) | Var::C(k) if k == 0 || k == kk => None,
            Var::B(k) => Some(3 * (k - 1)),
            Var::C(k) => Some(3 * (k - 1) + 1),
            Var::D(0) => Some(3 * (kk - 1)),
            Var::D(k) => Some(3 * (k - 1) + 2),
        }
    };
    let fixed = |v: Var| -> f64 {
        match v {
            Var::B(0) => b_fix0,
            Var::B(_) => b_fix1,
            Var::C(0) => b_fix0.sqrt(),
            Var::C(_) => b_fix1.sqrt(),
            Var::D(_) => 0.0,
        }
    };
    let nvar = 3 * (kk - 1) + 1;
    let mut rows_i: Vec<usize> = Vec::with_capacity(20 * n);
    let mut cols_j: Vec<usize> = Vec::with_capacity(20 * n);
    let mut vals: Vec<f64> = Vec::with_capacity(20 * n);
    let mut rhs: Vec<f64> = Vec::with_capacity(12 * n);
    // Add `coef * var` to row `row` of A (whose rhs entry already exists).
    let mut add = |row: usize, v: Var, coef: f64, rhs: &mut Vec<f64>| {
        if coef == 0.0 {
            return;
        }
        match idx(v) {
            Some(c) => {
                rows_i.push(row);
                cols_j.push(c);
                vals.push(coef);
            }
            None => rhs[row] -= coef * fixed(v),
        }
    };
    let mut cones: Vec<SupportedConeT<f64>> = Vec::new();
    // Linear inequalities: velocity/feed upper bounds, then accelerations.
    let mut row = 0usize;
    for k in 1..kk {
        rhs.push(SHRINK * SHRINK * ub_mm[k] / v2);
        add(row, Var::B(k), 1.0, &mut rhs);
        row += 1;
    }
    for k in 0..=kk {
        // a on the interval that starts at k (the last sample uses the last interval).
        let (k0, k1) = if k < kk { (k, k + 1) } else { (kk - 1, kk) };
        for i in 0..3 {
            let d1 = path.dq[k][i];
            let d2 = path.ddq[k][i] * len_unit;
            let amax = SHRINK * limits.a_max[i] / a_ref;
            // q' (b_{k1} - b_{k0}) / (2 ds) + q'' b_k  in [-amax, amax]
            let (mut c0, mut c1) = (-d1 / (2.0 * ds), d1 / (2.0 * ds));
            if k == k0 {
                c0 += d2;
            } else {
                c1 += d2;
            }
            if c0.abs() < 1e-14 && c1.abs() < 1e-14 {
                continue;
            }
            for sign in [1.0, -1.0] {
                rhs.push(amax);
                add(row, Var::B(k0), sign * c0, &mut rhs);
                add(row, Var::B(k1), sign * c1, &mut rhs);
                row += 1;
            }
        }
    }
    cones.push(SupportedConeT::NonnegativeConeT(row));
    // c_k^2 <= b_k for the interior points.
    for k in 1..kk {
        rhs.extend_from_slice(&[1.0, -1.0, 0.0]);
        add(row, Var::B(k), -1.0, &mut rhs);
        add(row + 1, Var::B(k), -1.0, &mut rhs);
        add(row + 2, Var::C(k), -2.0, &mut rhs);
        row += 3;
        cones.push(SupportedConeT::SecondOrderConeT(3));
    }
    // d_k (c_k + c_{k+1}) >= 1.
    for k in 0..kk {
        rhs.extend_from_slice(&[0.0, 0.0, 2.0]);
        for (v, c) in [(Var::D(k), -1.0), (Var::C(k), -1.0), (Var::C(k + 1), -1.0)] {
            add(row, v, c, &mut rhs);
        }
        for (v, c) in [(Var::D(k), -1.0), (Var::C(k), 1.0), (Var::C(k + 1), 1.0)] {
            add(row + 1, v, c, &mut rhs);
        }
        row += 3;
        cones.push(SupportedConeT::SecondOrderConeT(3));
    }
    let nrow = row;
    let a_mat = CscMatrix::new_from_triplets(nrow, nvar, rows_i, cols_j, vals);
    let p_mat = CscMatrix::zeros((nvar, nvar));
    // Objective normalised by a rough time estimate so its terms are O(1 / K).
    let s_tot = length / len_unit;
    let t_est = if s_tot >= 1.0 { s_tot + 1.0 } else { 2.0 * s_tot.sqrt() };
    let mut q = vec![0.0; nvar];
    for k in 0..kk {
        if let Some(c) = idx(Var::D(k)) {
            q[c] = 2.0 * ds / t_est.max(1e-12);
        }
    }
    let settings = DefaultSettings::<f64> {
        verbose: std::env::var_os("CVREPAIR_CLARABEL_VERBOSE").is_some(),
        max_iter: 100,
        tol_gap_abs: 1e-8,
        tol_gap_rel: 1e-8,
        tol_feas: 1e-8,
        presolve_enable: false,
        // Iterative refinement roughly doubles the cost of each KKT solve and buys nothing
        // here: the returned schedule is verified against every limit below.
        iterative_refinement_enable: false,
        ..DefaultSettings::default()
    };
    let mut solver = DefaultSolver::new(&p_mat, &q, &a_mat, &rhs, &cones, settings)
        .map_err(|e| Error::Planning(format!("feed schedule: clarabel setup failed: {e}")))?;
    solver.solve();
    let sol = &solver.solution;
    let status = sol.status;
    match status {
        SolverStatus::Solved | SolverStatus::AlmostSolved => {}
        SolverStatus::PrimalInfeasible | SolverStatus::AlmostPrimalInfeasible => {
            return Err(Error::Planning(format!(
                "feed schedule infeasible under the given limits (v_max {:?} mm/s, a_max {:?} mm/s^2, feed_max {} mm/s, v_start {} mm/s, v_end {} mm/s): the path cannot be followed, e.g. the start speed cannot be braked to the end speed within {:.3} mm",
                limits.v_max, limits.a_max, limits.feed_max, limits.v_start, limits.v_end, path.s[kk] - path.s[0]
            )))
        }
        other => {
            return Err(Error::Planning(format!(
                "feed schedule: clarabel stopped with status {other:?} after {} iterations",
                sol.iterations
            )))
        }
    }
    let b: Vec<f64> = (0..n)
        .map(|k| match idx(Var::B(k)) {
            Some(c) => (sol.x[c] * v2).clamp(0.0, ub_mm[k]),
            None => fixed(Var::B(k)) * v2,
        })
        .collect();
    let speed: Vec<f64> = b.iter().map(|v| v.sqrt()).collect();
    let accel: Vec<f64> = (0..kk).map(|k| (b[k + 1] - b[k]) / (2.0 * ds_mm)).collect();
    let mut time = vec![0.0; n];
    for k in 0..kk {
        let denom = speed[k] + speed[k + 1];
        if denom <= 0.0 {
            return Err(Error::Planning(format!(
                "feed schedule: the path speed is zero on the interval at s = {:.3} mm (a limit forces a stop there)",
                path.s[k]
            )));
        }
        time[k + 1] = time[k] + 2.0 * ds_mm / denom;
    }
    let sched = FeedSchedule {
        s: path.s.clone(),
        total_time: time[kk],
        speed,
        accel,
        time,
        iterations: sol.iterations,
        status: format!("{status:?}"),
    };
    let worst = max_violation(path, limits, &sched);
    if worst > 1e-6 {
        return Err(Error::Planning(format!(
            "feed schedule: clarabel returned {status:?} but a limit is exceeded by a relative {worst:.2e}; refusing the schedule"
        )));
    }
    Ok(sched)
}

/// Largest relative violation of any limit at any sample (0 when all are respected):
/// `max(|v_i|/v_max_i, |acc_i|/a_max_i, speed/feed_max) - 1`, clipped at 0.
pub fn max_violation(path: &PathSamples, l: &FeedLimits, sched: &FeedSchedule) -> f64 {
    let n = path.s.len();
    let kk = n - 1;
    let mut worst: f64 = 0.0;
    for k in 0..n {
        let v = sched.speed[k];
        worst = worst.max(v / l.feed_max - 1.0);
        let a = if k < kk { sched.accel[k] } else { sched.accel[kk - 1] };
        for i in 0..3 {
            worst = worst.max((path.dq[k][i] * v).abs() / l.v_max[i] - 1.0);
            let acc = path.dq[k][i] * a + path.ddq[k][i] * v * v;
            worst = worst.max(acc.abs() / l.a_max[i] - 1.0);
        }
    }
    worst
}

/// Time of the "constant feed at the most restrictive limit" plan used as a baseline: the largest
/// speed allowed everywhere on the path (velocity, feed and centripetal `|q_i''| v^2 <= A_i`
/// limits), reached and left with a trapezoidal profile at the smallest axis acceleration.
pub fn constant_feed_time(path: &PathSamples, l: &FeedLimits) -> Result<f64> {
    check_limits(l)?;
    let mut v = f64::INFINITY;
    for k in 0..path.s.len() {
        v = v.min(b_upper(&path.dq[k], l).sqrt());
        for i in 0..3 {
            if path.ddq[k][i].abs() > 1e-12 {
                v = v.min((l.a_max[i] / path.ddq[k][i].abs()).sqrt());
            }
        }
    }
    let a = l.a_max.iter().cloned().fold(f64::INFINITY, f64::min);
    let length = path.s[path.s.len() - 1] - path.s[0];
    // Trapezoid from rest to rest (or a triangle when the path is too short to reach v).
    if v * v / a >= length {
        Ok(2.0 * (length / a).sqrt())
    } else {
        Ok(length / v + v / a)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn line(len: f64, n: usize) -> PathSamples {
        sample_polyline(&[[0.0, 0.0, 0.0], [len, 0.0, 0.0]], n).unwrap()
    }

    fn limits(v: f64, a: f64, f: f64) -> FeedLimits {
        FeedLimits { v_max: [v; 3], a_max: [a; 3], feed_max: f, v_start: 0.0, v_end: 0.0 }
    }

    #[test]
    fn straight_line_matches_the_analytic_bang_coast_bang_time() {
        // Rest to rest on a 100 mm line, v = 20 mm/s, A = 100 mm/s^2: trapezoid
        // T = L / v + v / A = 5 + 0.2 = 5.2 s (the grid adds O(ds) error).
        let path = line(100.0, 801);
        let sched = schedule(&path, &limits(50.0, 100.0, 20.0)).unwrap();
        assert!((sched.total_time - 5.2).abs() < 5.2 * 2e-3, "T = {}", sched.total_time);
        assert!(max_violation(&path, &limits(50.0, 100.0, 20.0), &sched) <= 1e-6);
        let peak = sched.speed.iter().cloned().fold(0.0, f64::max);
        assert!((peak - 20.0).abs() < 1e-3, "peak {peak}");
    }

    #[test]
    fn short_line_gives_the_triangular_profile() {
        // 4 mm at A = 100 mm/s^2 with a high feed: T = 2 sqrt(L / A) = 0.4 s.
        let path = line(4.0, 401);
        let sched = schedule(&path, &limits(500.0, 100.0, 500.0)).unwrap();
        assert!((sched.total_time - 0.4).abs() < 0.4 * 5e-3, "T = {}", sched.total_time);
    }

    #[test]
    fn circle_speed_is_limited_by_centripetal_acceleration() {
        // Circle of radius 10 mm: per-axis |q''| b <= A with |q''_i| up to 1/R -> v <= sqrt(A R).
        let r = 10.0;
        let n = 601;
        let ds = std::f64::consts::PI * r / (n - 1) as f64;
        let s: Vec<f64> = (0..n).map(|k| k as f64 * ds).collect();
        let q = s.iter().map(|&t| [r * (t / r).cos(), r * (t / r).sin(), 0.0]).collect();
        let dq = s.iter().map(|&t| [-(t / r).sin(), (t / r).cos(), 0.0]).collect();
        let ddq = s.iter().map(|&t| [-(t / r).cos() / r, -(t / r).sin() / r, 0.0]).collect();
        let path = PathSamples { s, q, dq, ddq };
        let lim = FeedLimits { v_start: 0.0, v_end: 0.0, ..limits(1e3, 100.0, 1e3) };
        let sched = schedule(&path, &lim).unwrap();
        assert!(max_violation(&path, &lim, &sched) <= 1e-6);
        let mid = sched.speed[300];
        // At the apex the centripetal acceleration is along y only: v <= sqrt(A R) = 31.6 mm/s.
        assert!(mid <= (100.0f64 * r).sqrt() * (1.0 + 1e-6), "apex speed {mid}");
        // Time-optimal means bang-bang: at almost every sample some limit is (nearly) active
        // (a few samples around switching points are not, as in any collocation scheme).
        let mut idle = 0;
        for k in 1..600 {
            let v = sched.speed[k];
            let a = sched.accel[k];
            let mut act: f64 = v / lim.feed_max;
            for i in 0..3 {
                act = act.max((path.dq[k][i] * a + path.ddq[k][i] * v * v).abs() / lim.a_max[i]);
            }
            if act < 0.97 {
                idle += 1;
            }
        }
        assert!(idle <= 12, "{idle} of 599 samples have no active limit");
        let base = constant_feed_time(&path, &lim).unwrap();
        assert!(sched.total_time <= base, "optimal {} slower than constant {base}", sched.total_time);
    }

    #[test]
    fn chorded_arc_gets_its_true_curvature() {
        // A quarter circle of radius 20 mm given as 30 chords: |q''| must be ~1/20 everywhere
        // inside, not spikes at the vertices.
        let pts: Vec<[f64; 3]> = (0..=30)
            .map(|i| {
                let t = i as f64 / 30.0 * std::f64::consts::FRAC_PI_2;
                [20.0 * t.cos(), 20.0 * t.sin(), 0.0]
            })
            .collect();
        let p = sample_polyline(&pts, 300).unwrap();
        for k in 20..280 {
            let c = (p.ddq[k][0].powi(2) + p.ddq[k][1].powi(2)).sqrt();
            assert!((c - 0.05).abs() < 0.05 * 0.05, "curvature {c} at {k}");
        }
    }

    #[test]
    fn a_long_line_does_not_smear_the_curvature_of_the_arc_after_it() {
        // 50 mm line, then a quarter arc r = 3 mm as 12 chords (a lead-out).
        let mut pts = vec![[0.0, 0.0, 0.0], [50.0, 0.0, 0.0]];
        for k in 1..=12 {
            let a = std::f64::consts::FRAC_PI_2 * k as f64 / 12.0;
            pts.push([50.0 + 3.0 * a.sin(), 0.0, 3.0 * (1.0 - a.cos())]);
        }
        let p = sample_polyline(&pts, 2000).unwrap();
        for k in 0..p.s.len() {
            let c = (p.ddq[k][0].powi(2) + p.ddq[k][2].powi(2)).sqrt();
            if p.s[k] < 49.0 {
                assert!(c == 0.0, "curvature {c} on the line at s = {}", p.s[k]);
            } else if p.s[k] > 50.5 && p.s[k] < 50.0 + 3.0 * std::f64::consts::FRAC_PI_2 - 0.5 {
                assert!((c - 1.0 / 3.0).abs() < 0.02, "curvature {c} on the arc at s = {}", p.s[k]);
            }
        }
    }

    #[test]
    fn impossible_braking_is_reported_as_infeasible() {
        // Start at 50 mm/s and stop within 1 mm at 100 mm/s^2 needs 12.5 mm: infeasible.
        let path = line(1.0, 101);
        let lim = FeedLimits { v_start: 50.0, ..limits(100.0, 100.0, 100.0) };
        let err = schedule(&path, &lim).unwrap_err();
        assert!(matches!(err, Error::Planning(_)), "{err}");
        assert!(err.to_string().contains("infeasible"), "{err}");
    }

    #[test]
    fn bad_limits_name_the_field() {
        let path = line(10.0, 11);
        let err = schedule(&path, &limits(0.0, 100.0, 10.0)).unwrap_err();
        assert!(err.to_string().contains("v_max[0]"), "{err}");
        let err = schedule(&path, &limits(10.0, 100.0, f64::NAN)).unwrap_err();
        assert!(err.to_string().contains("feed_max"), "{err}");
    }
}
