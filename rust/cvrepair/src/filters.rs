//! Scan artefact filters: spikes and mixed pixels along profiles, statistical outliers, voxel
//! downsampling, and normals by k-NN PCA. All parallel (rayon), all deterministic.
//!
//! ## Spikes and mixed pixels along a profile ([`spike_mask`])
//! A line scanner returns spikes at sharp edges and steps: isolated points far from the surface,
//! and *mixed pixels* at a depth step, whose depth lies between the two surfaces. The physics
//! gives three signatures: an isolated spike disagrees with **both** sides, which agree with
//! each other; a mixed pixel lies **between** its left and right sides, which disagree with each
//! other by a step; a true point, including the last one before a step or a silhouette, lies on
//! the smooth continuation of at least one side.
//!
//! For profile point `q = (x_j, z_j)` (laser frame, mm; the scanner's noise displaces points in
//! depth `z`, with standard deviation `sigma = noise_mm`), take the nearest `w` valid points on
//! the left and on the right (within `max_index_span` columns), nearest first.
//!
//! **Fit of a set of points.** Total-least-squares line (principal frame: centroid, unit
//! direction `t = (t_x, t_z)`, coordinates `(s, u)` along and across). A depth error `e` is a
//! perpendicular error `e |t_x|`, so every tolerance is a depth tolerance seen across the line.
//! The set is *one smooth surface* when every `|u_i| <= max(3 sigma, floor_mm) |t_x|` for the
//! line, or (4 points or more) for the least-squares parabola `u = a0 + a1 s + c s^2` in that
//! frame, whose curvature must satisfy `|2 c| <= 1 / min_radius_mm + 5 se(c)` (a parabola bent
//! through a step is not a surface). The line is used unless `|c| > 2.5 se(c)` (significant
//! curvature: a cylinder's flank). In the principal frame the line is `u = 0`, and with `r_i` the
//! residual of `s_i^2` on `(1, s)`, `c = sum u_i s_i^2 / sum r_i^2`: closed form, no matrix
//! inverse. The prediction at `q` gives a signed depth residual `rho` (positive toward the
//! scanner) with standard error `sigma sqrt(1 + h)` (`h` = leverage of `q`: `1/n + s_q^2 /
//! sum s^2` for the line, plus `g^2 / sum r^2` for the parabola), and a bias bound `b`: for a
//! line of 4 points or more the parabola's offset `|c g|` at `q`; for 2-3 points the
//! extrapolation bias of a curve of radius `min_radius_mm`, `|sum_i w_i (s_i - s_q)^2| / (2 R)`
//! with the line's hat weights `w_i`; for a parabola, `|c|^3 t_q^4` (`t_q` from the support's
//! centroid: how far a circle of curvature `2 c` leaves its osculating parabola; it matters only
//! for one-sided extrapolation, e.g. the last point before a cylinder's silhouette).
//!
//! **Two-sided fit.** When the nearest 4 (at most) on each side together are one smooth surface,
//! that interpolating fit alone decides: keep `q` iff `|rho| <= max(k_sigma se, floor_mm) + b`.
//! Inside a smooth surface this has no extrapolation and no curvature bias.
//!
//! **One-sided fits** (a step, an edge or an artefact nearby). Each side's support set is the
//! whole side if it is one smooth surface; else the side without one point (each left out in
//! turn, nearest first: a spike or mixed pixel among the neighbours); else the longest run of
//! nearest neighbours that is one surface (a step or edge inside the window). Then
//! - *mixed-pixel test*: `q` is removed when the two sides' residuals have opposite signs and
//!   both exceed `max(k_mixed se, floor_mm)` (plus, for a line on a side whose curvature is below
//!   significance, the part of the parabola's offset beyond 1.5 of its standard errors: an
//!   inflection), one side being a level of at least 4 points and the other of at least 2, both
//!   including their nearest neighbour. `k_mixed` (2.5) is lower than `k_sigma` because a true
//!   point next to a step has to be this far from its **own** side too. A short side (2-3
//!   points: a hole floor at coarse pitch) facing a level is judged **parallel to that level**
//!   (its offset along the level's normal, from the longest run of its nearest 2-3 points that
//!   is one such line within `3 sigma`; standard error `sigma sqrt(1 + 1/k)`), not by its own
//!   free line: a free 2-point line extrapolates with 2.5x the noise (it kept mixed pixels
//!   beside 2-pixel floors) and a free 3-point line through two floor pixels and a mixed pixel
//!   is a ramp (it removed the true floor pixel beside it). Floors and ledges are parallel to
//!   the surface they are cut in to within the noise over 1-3 mm;
//! - *isolated-spike test*: otherwise `q` is kept when one side supports it,
//!   `|rho| <= max(k_sigma se, floor_mm) + b`;
//! - *bridge*: when both sides are broken right after their nearest neighbour (support sets of
//!   <= 3 points or without the nearest: the middle pixel of a hole floor seen by 3 pixels), `q`
//!   is also kept when it lies on the chord of its two nearest neighbours within the same
//!   threshold (standard error `sigma sqrt(1 + s^2 + (1 - s)^2)`, curvature bias
//!   `d_1 d_2 / (2 R)`).
//!
//! A point with fewer than 2 valid neighbours on both sides cannot be verified and is removed (a
//! lone return inside a dropout is almost always spurious). Known limits: a hole floor or ledge
//! seen by 1-2 pixels is removed (it cannot be told from a spike); a mixed pixel less than
//! about `2.5 sigma sqrt(1.5)` from a 2-pixel floor is kept (it is indistinguishable from it).
//!
//! **Speed.** The two-sided fit decides about 97 % of the points of a smooth scan. It is
//! computed for 4 points at a time in lanes (same operations in the same order, so the mask is
//! bit-identical to the one-point-at-a-time form, which the tests keep as a reference): its
//! chain of dependent divisions and square roots is latency-bound, and independent chains
//! overlap.

//! ## Statistical outliers ([`statistical_outliers`])
//! `d_i` = mean distance of point i to its `k` nearest other points; with `mu`, `sigma` the mean
//! and standard deviation of all `d_i`, point i is an outlier when `d_i > mu + std_ratio * sigma`.
//!
//! ## Voxel grid ([`voxel_downsample`])
//! Voxels are the cubes `[a h, (a + 1) h) x [b h, ..) x [c h, ..)` of edge `h` aligned to the
//! frame's origin (so two clouds in the same frame share voxels). Each occupied voxel is
//! represented by its point nearest the voxel's centroid (ties: the lowest index); indices are
//! returned in increasing order, so the result is independent of thread count.
//!
//! ## Normals ([`estimate_normals`])
//! The normal of point i is the eigenvector of the smallest eigenvalue of the covariance of its
//! `k` nearest points (itself included), flipped to point toward its viewpoint `v_i` (the
//! scanner position in the cloud's frame): `n . (v_i - p_i) >= 0`. The surface variation
//! `l_min / (l_0 + l_1 + l_2)` (0 on a plane, 1/3 for isotropic scatter) is returned beside it.
//! When all neighbours coincide the normal is undefined; it is then taken as the unit direction
//! to the viewpoint, with variation 0.

use nalgebra::{Matrix3, SymmetricEigen, Vector3};
use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::knn::KdTree;

// ---------------------------------------------------------------------------------------------
// spikes and mixed pixels

/// Parameters of [`spike_mask`] (lengths in mm in the laser frame).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SpikeParams {
    /// Valid neighbours used on each side (>= 2).
    pub window: usize,
    /// Standard deviation of the depth noise (include quantization, `q / sqrt(12)`), mm: measure
    /// it from the scan ([`crate::noise::estimate_noise`]); a scanner's "z resolution" is a
    /// quantisation step, not this. The default (0.05) is only a placeholder.
    pub noise_mm: f64,
    /// Support threshold of the isolated-spike test, in standard errors of the prediction.
    pub k_sigma: f64,
    /// Threshold of the mixed-pixel test (a point between two disagreeing sides), in standard
    /// errors; lower than `k_sigma` because a point there has to be far from **both** sides.
    pub k_mixed: f64,
    /// Depth residual always accepted, mm (model error: curvature changes inside the window,
    /// small scanner artefacts, float32 rounding). It scales with the pitch: the Python layer
    /// uses `max(0.03, 2/3 pitch^2 / min_radius_mm)` (`reconstruct.model_floor_mm`).
    pub floor_mm: f64,
    /// Smallest radius of curvature of the real surface in a profile, mm: bounds the bias of a
    /// straight extrapolation from 2-3 points (a cylinder near its silhouette). 0 = no bound.
    /// A property of the parts scanned, not of the data (a measured curvature would follow the
    /// artefacts it has to judge).
    pub min_radius_mm: f64,
    /// Neighbours farther than this many columns from the point are ignored (dropout gaps).
    pub max_index_span: usize,
}

impl Default for SpikeParams {
    fn default() -> Self {
        SpikeParams {
            window: 10,
            noise_mm: 0.05,
            k_sigma: 4.5,
            k_mixed: 2.5,
            floor_mm: 0.02,
            min_radius_mm: 10.0,
            max_index_span: 16,
        }
    }
}

impl SpikeParams {
    fn validate(&self) -> Result<()> {
        if !(2..=MAX_WINDOW).contains(&self.window) {
            return Err(Error::input(format!(
                "window = {}; expected 2..={MAX_WINDOW} neighbours per side",
                self.window
            )));
        }
        for (name, v) in [
            ("noise_mm", self.noise_mm),
            ("k_sigma", self.k_sigma),
            ("k_mixed", self.k_mixed),
            ("floor_mm", self.floor_mm),
            ("min_radius_mm", self.min_radius_mm),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(Error::input(format!("{name} = {v}; expected a finite value >= 0")));
            }
        }
        if self.noise_mm * self.k_sigma == 0.0 && self.floor_mm == 0.0 {
            return Err(Error::input("noise_mm * k_sigma and floor_mm are both 0; expected a positive threshold"));
        }
        if self.max_index_span < self.window {
            return Err(Error::input(format!(
                "max_index_span = {} < window = {}; expected a span of at least the window",
                self.max_index_span, self.window
            )));
        }
        Ok(())
    }
}

/// Largest supported [`SpikeParams::window`] (neighbours are gathered in a stack buffer).
pub const MAX_WINDOW: usize = 32;

/// Residual bound (in noise standard deviations) for a side's points to count as one smooth
/// surface (module docs, "support set").
const FIT_K: f64 = 3.0;

/// Smallest `|t_x|` of a side's direction used to turn perpendicular residuals into depths
/// (a side seen almost edge-on, 87 degrees).
const MIN_TX: f64 = 0.05;

/// A side's curvature is used (parabola instead of line) when its t^2 coefficient exceeds this
/// many standard errors.
const CURVATURE_T: f64 = 2.5;

/// The parabola's offset beyond this many of its standard errors counts as curvature bias in
/// the mixed-pixel test (an inflection, e.g. the rim of the clay lump, where two lines miss in
/// opposite directions).
const MIXED_BIAS_T: f64 = 1.5;

/// Sizes of the support sets the mixed-pixel test needs: one side a level of at least
/// `MIXED_LEVEL_N` points, the other at least `MIXED_SHORT_N` (a hole floor seen by 2 pixels).
const MIXED_LEVEL_N: usize = 4;
const MIXED_SHORT_N: usize = 2;

/// Residual bound of the two-sided fit: tighter than [`FIT_K`], because a tilted line through a
/// step and its mixed pixel (a "ramp") must not pass for one surface; a smooth set that fails
/// it is judged by the one-sided tests instead.
const UNION_FIT_K: f64 = 2.5;

/// Neighbours per side in the two-sided (interpolating) fit.
const UNION_PER_SIDE: usize = 4;

/// One side's prediction of the tested point, in depth units (mm along z_L).
#[derive(Debug, Clone, Copy)]
struct SidePrediction {
    /// Signed depth residual of the point (positive: the point lies toward +z_L, the scanner).
    residual: f64,
    /// Standard error of that residual in units of the noise: `sqrt(1 + h)` (h = leverage).
    se: f64,
    /// Bound of the curvature bias of a straight extrapolation (0 for a parabola), mm.
    bias: f64,
    /// Points in the support set.
    n: usize,
    /// Whether the support set holds the side's nearest neighbour.
    nearest: bool,
    /// The part of `bias` the noise cannot explain (a line on a gently curved side, whose
    /// curvature is below significance): widens the mixed-pixel test, which `bias` itself would
    /// blunt on every flat level.
    mixed_bias: f64,
    /// Unit direction `(t_x, t_z)` of the support set's principal line (laser frame): the
    /// level a short side on the other side of a step is judged parallel to.
    dir: (f64, f64),
}

/// Fit a side's points (relative to the tested point at the origin) with one smooth curve: a
/// total-least-squares line, else (4 points or more) a parabola in the line's frame. `None`
/// when neither explains every point within `max(FIT_K noise, floor)` in depth.
fn fit_side(points: &[(f64, f64)], p: &SpikeParams) -> Option<SidePrediction> {
    fit_side_k(points, p, FIT_K)
}

/// [`fit_side`] with the residual bound `fit_k` noise standard deviations.
fn fit_side_k(points: &[(f64, f64)], p: &SpikeParams, fit_k: f64) -> Option<SidePrediction> {
    let n = points.len();
    if n < 2 {
        return None;
    }
    let nf = n as f64;
    let (mut mx, mut mz) = (0.0, 0.0);
    for q in points {
        mx += q.0;
        mz += q.1;
    }
    mx /= nf;
    mz /= nf;
    let (mut a, mut b, mut c) = (0.0, 0.0, 0.0);
    for q in points {
        let (dx, dz) = (q.0 - mx, q.1 - mz);
        a += dx * dx;
        b += dx * dz;
        c += dz * dz;
    }
    let half = 0.5 * (a - c);
    let root = (half * half + b * b).sqrt();
    let l_max = 0.5 * (a + c) + root;
    if l_max <= 1e-18 {
        return None;
    }
    let (u, v) = if a >= c { (l_max - c, b) } else { (b, l_max - a) };
    let norm = (u * u + v * v).sqrt();
    let (tx, tz) = if norm > 0.0 { (u / norm, v / norm) } else { (1.0, 0.0) };
    // principal frame: t along the line, w across (normal (-tz, tx), whose z component is tx);
    // centred, so sum t = sum w = sum t w = 0 and the least-squares line is w = 0
    // (t, w) are recomputed by the same expressions where needed (bit-identical) instead of
    // stored: a zeroed stack buffer per call cost more than the few multiplications
    let frame = |q: &(f64, f64)| {
        let (dx, dz) = (q.0 - mx, q.1 - mz);
        (tx * dx + tz * dz, -tz * dx + tx * dz)
    };
    let (mut s3, mut s4, mut sw2, mut max_w) = (0.0, 0.0, 0.0, 0.0f64);
    for q in points {
        let (t, w) = frame(q);
        let t2 = t * t;
        s3 += t2 * t;
        s4 += t2 * t2;
        sw2 += w * t2;
        max_w = max_w.max(w.abs());
    }
    let s2 = l_max;
    let (tq, wq) = (-(tx * mx + tz * mz), tz * mx - tx * mz);
    let atx = tx.abs().max(MIN_TX);
    let depth_sign = if tx >= 0.0 { 1.0 } else { -1.0 };
    // perpendicular tolerance for the set's own points: depth tolerance seen across the line
    let tol = (fit_k * p.noise_mm).max(p.floor_mm) * atx;
    let line_fits = max_w <= tol;
    let h_line = 1.0 / nf + tq * tq / s2;
    let line = |bias: f64| SidePrediction {
        residual: depth_sign * wq / atx,
        se: (1.0 + h_line).sqrt(),
        bias,
        n,
        nearest: true,
        mixed_bias: 0.0,
        dir: (tx, tz),
    };
    if n < 4 {
        if !line_fits {
            return None;
        }
        // too few points to measure curvature: bound the bias of the line's prediction at q for
        // a parabola w = t^2 / (2 R_min): sum_i weight_i (t_i - t_q)^2 / (2 R_min), with the
        // hat weights of the prediction
        let mut bias = 0.0;
        if p.min_radius_mm > 0.0 {
            let mut sum = 0.0;
            for (ti, _) in points.iter().map(frame) {
                sum += (1.0 / nf + tq * ti / s2) * (ti - tq) * (ti - tq);
            }
            bias = sum.abs() / (2.0 * p.min_radius_mm) / atx;
        }
        return Some(line(bias));
    }
    // the parabola w = a0 + a1 t + c t^2 by the residual r = t^2 - m2 - beta t of t^2 on (1, t):
    // c = sum w r / sum r^2 = sum w t^2 / sum r^2 (w is orthogonal to 1 and t), its prediction
    // at t_q is c g with g = t_q^2 - m2 - beta t_q, and its leverage h_line + g^2 / sum r^2
    let m2 = s2 / nf;
    let beta = s3 / s2;
    let srr = s4 - m2 * s2 - beta * s3;
    if srr <= 1e-18 * s2 * s2 {
        return line_fits.then(|| line(0.0));
    }
    let curv = sw2 / srr;
    let se_c = p.noise_mm * atx / srr.sqrt();
    let g = tq * tq - m2 - beta * tq;
    let quad_pred = curv * g;
    let significant = curv.abs() > CURVATURE_T * se_c;
    if line_fits && !significant {
        // no significant curvature: the line, which extrapolates a flat side with half the
        // standard error of a parabola; the parabola's offset bounds its curvature bias
        let se_pred = p.noise_mm * atx * g.abs() / srr.sqrt();
        let excess = (quad_pred.abs() - MIXED_BIAS_T * se_pred).max(0.0) / atx;
        return Some(SidePrediction { mixed_bias: excess, ..line(quad_pred.abs() / atx) });
    }
    // a real surface bends no tighter than 1 / min_radius (2 c is the parabola's curvature):
    // a parabola bent through a step and the points beyond it is not one surface
    if p.min_radius_mm > 0.0 && (2.0 * curv).abs() > 1.0 / p.min_radius_mm + 2.0 * CURVATURE_T * se_c {
        return line_fits.then(|| line(0.0));
    }
    for (t, w) in points.iter().map(frame) {
        if (w - curv * (t * t - m2 - beta * t)).abs() > tol {
            return line_fits.then(|| line(0.0));
        }
    }
    let h = h_line + g * g / srr;
    Some(SidePrediction {
        residual: depth_sign * (wq - quad_pred) / atx,
        se: (1.0 + h).sqrt(),
        bias: parabola_bias(curv, tq, atx),
        n,
        nearest: true,
        mixed_bias: 0.0,
        dir: (tx, tz),
    })
}

/// Bound of a parabola's extrapolation bias at `t_q` from its support's centroid (depth units):
/// a circle of curvature `2 c` leaves its osculating parabola `w = c t^2` by `c^3 t^4` (the
/// quartic term of `R - sqrt(R^2 - t^2)`), which the least-squares parabola over the support
/// only partly absorbs. Negligible inside a surface (`t_q` near 0: the two-sided fit), it is
/// what a silhouette point, extrapolated from one steep, curved side, may miss by (0.1 mm at
/// 10 mm from the centroid on a 25 mm circle).
#[inline(always)]
fn parabola_bias(curv: f64, tq: f64, atx: f64) -> f64 {
    let c = curv.abs();
    let t2 = tq * tq;
    c * c * c * t2 * t2 / atx
}

/// The support set of a side (neighbours nearest first, relative to the tested point) and its
/// prediction: the whole side; else the side without its worst point (a spike or mixed pixel
/// among the neighbours); else the longest run of nearest neighbours that is one surface (a
/// step or an edge inside the window). `None` with fewer than 2 neighbours.
fn side_prediction(side: &[(f64, f64)], p: &SpikeParams) -> Option<SidePrediction> {
    let n = side.len();
    if n < 2 {
        return None;
    }
    if let Some(f) = fit_side(side, p) {
        return Some(f);
    }
    if n >= 3 {
        // one bad point among the neighbours (a spike, a mixed pixel): leave each out in turn,
        // nearest first
        let mut buf = [(0.0, 0.0); MAX_WINDOW];
        for skip in 0..n {
            let mut m = 0;
            for (i, q) in side.iter().enumerate() {
                if i != skip {
                    buf[m] = *q;
                    m += 1;
                }
            }
            if let Some(f) = fit_side(&buf[..m], p) {
                return Some(SidePrediction { nearest: skip != 0, ..f });
            }
        }
    }
    (2..n).rev().find_map(|s| fit_side(&side[..s], p))
}

/// Isolated-spike test: does the side's surface (its prediction, with the curvature bound of a
/// straight extrapolation) explain the point?
fn supported_by(f: &SidePrediction, p: &SpikeParams) -> bool {
    f.residual.abs() <= (p.k_sigma * p.noise_mm * f.se).max(p.floor_mm) + f.bias
}

/// Mixed-pixel test, one side: is the point clearly off this side's surface?
fn far_from(f: &SidePrediction, p: &SpikeParams) -> bool {
    f.residual.abs() > (p.k_mixed * p.noise_mm * f.se).max(p.floor_mm) + f.mixed_bias
}

/// A short side (<= 3 points) across a step from a level, refitted with the level's direction
/// (the floor of a hole, the ledge of a step are parallel to the surface they are cut in): its
/// `(residual, se)` at the tested point, from the longest run of its nearest `2..=3` points that
/// is one such line within `FIT_K` noise. `None` when not even the nearest 2 are.
///
/// Why: a free line through 2-3 points extrapolates with 1.7-2.5x the noise, and when the third
/// point is a mixed pixel it tilts into a ramp, so the mixed-pixel test both misses mixed
/// pixels beside 2-pixel floors and removes true floor pixels beside a ramp. With the slope
/// known from the level, the offset of k points has standard error `sqrt(1 + 1/k)`.
fn parallel_prediction(level: &SidePrediction, short: &[(f64, f64)], p: &SpikeParams) -> Option<(f64, f64)> {
    let (tx, tz) = level.dir;
    let atx = tx.abs().max(MIN_TX);
    let depth_sign = if tx >= 0.0 { 1.0 } else { -1.0 };
    let tol = (FIT_K * p.noise_mm).max(p.floor_mm) * atx;
    let offset = |q: &(f64, f64)| -tz * q.0 + tx * q.1;
    (MIXED_SHORT_N..=short.len().min(MIXED_LEVEL_N - 1)).rev().find_map(|k| {
        let mean = short[..k].iter().map(offset).sum::<f64>() / k as f64;
        let fits = short[..k].iter().all(|q| (offset(q) - mean).abs() <= tol);
        // the tested point is at the origin: its offset from the line is -mean
        fits.then(|| (depth_sign * -mean / atx, (1.0 + 1.0 / k as f64).sqrt()))
    })
}

/// Verdict on one point from its two sides' predictions and their neighbours (relative to the
/// point, nearest first) (module docs).
fn keep_point(
    left: Option<SidePrediction>,
    right: Option<SidePrediction>,
    left_pts: &[(f64, f64)],
    right_pts: &[(f64, f64)],
    p: &SpikeParams,
) -> bool {
    let supports = |f: &SidePrediction| supported_by(f, p);
    match (left, right) {
        (None, None) => false,
        (Some(f), None) | (None, Some(f)) => supports(&f),
        (Some(l), Some(r)) => {
            // a level is told by 4 points or more that include the nearest neighbour; a shorter
            // set (a hole floor seen by 3 pixels, one of them mixed) may itself be tilted
            let level = |f: &SidePrediction, n: usize| f.n >= n && f.nearest;
            let levels = (level(&l, MIXED_LEVEL_N) && level(&r, MIXED_SHORT_N)) || (level(&l, MIXED_SHORT_N) && level(&r, MIXED_LEVEL_N));
            // each side's residual and whether the point is clearly off it; a short side facing
            // a level is judged parallel to that level
            let judged = |f: &SidePrediction, other: &SidePrediction, pts: &[(f64, f64)]| {
                let parallel = (f.n < MIXED_LEVEL_N && level(other, MIXED_LEVEL_N)).then(|| parallel_prediction(other, pts, p)).flatten();
                match parallel {
                    Some((residual, se)) => (residual, residual.abs() > (p.k_mixed * p.noise_mm * se).max(p.floor_mm)),
                    None => (f.residual, far_from(f, p)),
                }
            };
            let between = levels && {
                let ((rl, far_l), (rr, far_r)) = (judged(&l, &r, left_pts), judged(&r, &l, right_pts));
                rl * rr < 0.0 && far_l && far_r
            };
            !between && (supports(&l) || supports(&r))
        }
    }
}

/// Bridge test for a point whose sides are both broken after their nearest neighbour (the
/// middle of a hole floor seen by 3 pixels): is it on the chord of its two nearest neighbours?
/// `l`, `r`: those neighbours relative to the point.
fn bridge_supports(l: (f64, f64), r: (f64, f64), p: &SpikeParams) -> bool {
    let (dx, dz) = (r.0 - l.0, r.1 - l.1);
    let len = (dx * dx + dz * dz).sqrt();
    if len <= 0.0 {
        return false;
    }
    let (tx, tz) = (dx / len, dz / len);
    // along-chord position of the point from l, in [0, len] when it lies between them
    let along = -(tx * l.0 + tz * l.1);
    if !(0.0..=len).contains(&along) {
        return false;
    }
    let w = -tz * (-l.0) + tx * (-l.1);
    let atx = tx.abs().max(MIN_TX);
    let s = along / len;
    let se = (1.0 + s * s + (1.0 - s) * (1.0 - s)).sqrt();
    let bias = if p.min_radius_mm > 0.0 { along * (len - along) / (2.0 * p.min_radius_mm) } else { 0.0 };
    (w / atx).abs() <= (p.k_sigma * p.noise_mm * se).max(p.floor_mm) + bias / atx
}

/// Points whose two-sided fits are computed together, one per lane (see [`union_verdicts`]).
const LANES: usize = 4;

/// Verdicts of the batched two-sided fit, per valid point of a profile.
const UNION_UNTRIED: u8 = 0;
const UNION_KEEP: u8 = 1;
const UNION_REMOVE: u8 = 2;
/// The full 4 + 4 window is not one smooth surface: the one-sided tests decide.
const UNION_FAILED: u8 = 3;

/// The two-sided fit ([`fit_side_k`] with `UNION_FIT_K` on the 4 nearest points of each side)
/// and its support test, for `LANES` points at once: `dx[k][l]`, `dz[k][l]` is neighbour `k`
/// (left nearest first, then right nearest first) of lane `l`'s point, relative to it.
///
/// Why lanes: the scalar fit is a chain of about 15 dependent divisions and square roots, so a
/// core sits idle waiting on latency. The same arithmetic over independent points, in the same
/// order as [`fit_side_k`] (bit-identical results: every branch is evaluated and selected), lets
/// the core overlap the chains and the compiler use packed instructions.
#[inline(always)]
fn union_fit_lanes(dx: &[[f64; LANES]; 2 * UNION_PER_SIDE], dz: &[[f64; LANES]; 2 * UNION_PER_SIDE], p: &SpikeParams) -> [u8; LANES] {
    const N: usize = 2 * UNION_PER_SIDE;
    let nf = N as f64;
    let mut mx = [0.0f64; LANES];
    let mut mz = [0.0f64; LANES];
    for k in 0..N {
        for l in 0..LANES {
            mx[l] += dx[k][l];
            mz[l] += dz[k][l];
        }
    }
    for l in 0..LANES {
        mx[l] /= nf;
        mz[l] /= nf;
    }
    let (mut a, mut b, mut c) = ([0.0f64; LANES], [0.0f64; LANES], [0.0f64; LANES]);
    for k in 0..N {
        for l in 0..LANES {
            let (ex, ez) = (dx[k][l] - mx[l], dz[k][l] - mz[l]);
            a[l] += ex * ex;
            b[l] += ex * ez;
            c[l] += ez * ez;
        }
    }
    let (mut tx, mut tz, mut l_max) = ([0.0f64; LANES], [0.0f64; LANES], [0.0f64; LANES]);
    for l in 0..LANES {
        let half = 0.5 * (a[l] - c[l]);
        let root = (half * half + b[l] * b[l]).sqrt();
        l_max[l] = 0.5 * (a[l] + c[l]) + root;
        let (u, v) = if a[l] >= c[l] { (l_max[l] - c[l], b[l]) } else { (b[l], l_max[l] - a[l]) };
        let norm = (u * u + v * v).sqrt();
        (tx[l], tz[l]) = if norm > 0.0 { (u / norm, v / norm) } else { (1.0, 0.0) };
    }
    let mut t = [[0.0f64; LANES]; N];
    let mut w = [[0.0f64; LANES]; N];
    let (mut s3, mut s4, mut sw2, mut max_w) = ([0.0f64; LANES], [0.0f64; LANES], [0.0f64; LANES], [0.0f64; LANES]);
    for k in 0..N {
        for l in 0..LANES {
            let (ex, ez) = (dx[k][l] - mx[l], dz[k][l] - mz[l]);
            let (tk, wk) = (tx[l] * ex + tz[l] * ez, -tz[l] * ex + tx[l] * ez);
            t[k][l] = tk;
            w[k][l] = wk;
            let t2 = tk * tk;
            s3[l] += t2 * tk;
            s4[l] += t2 * t2;
            sw2[l] += wk * t2;
            let aw = wk.abs();
            max_w[l] = if aw > max_w[l] { aw } else { max_w[l] };
        }
    }
    let tol_depth = (UNION_FIT_K * p.noise_mm).max(p.floor_mm);
    let mut curv_a = [0.0f64; LANES];
    let mut m2_a = [0.0f64; LANES];
    let mut beta_a = [0.0f64; LANES];
    let mut tol_a = [0.0f64; LANES];
    let mut quad_ok = [false; LANES];
    // per lane: the line's and the parabola's (residual, se, bias) and which of fit_side_k's
    // branches applies; the parabola's own residual check runs for all lanes afterwards
    let mut line_pred = [(0.0f64, 0.0f64, 0.0f64); LANES];
    let mut line_fits = [false; LANES];
    let mut quad_pred_a = [(0.0f64, 0.0f64, 0.0f64); LANES];
    let mut branch = [Branch::None; LANES];
    let line_or_none = |fits: bool| if fits { Branch::Line } else { Branch::None };
    for l in 0..LANES {
        if l_max[l] <= 1e-18 {
            continue;
        }
        let s2 = l_max[l];
        let (tq, wq) = (-(tx[l] * mx[l] + tz[l] * mz[l]), tz[l] * mx[l] - tx[l] * mz[l]);
        let atx = tx[l].abs().max(MIN_TX);
        let depth_sign = if tx[l] >= 0.0 { 1.0 } else { -1.0 };
        let tol = tol_depth * atx;
        tol_a[l] = tol;
        line_fits[l] = max_w[l] <= tol;
        let h_line = 1.0 / nf + tq * tq / s2;
        let line_residual = depth_sign * wq / atx;
        let line_se = (1.0 + h_line).sqrt();
        let m2 = s2 / nf;
        let beta = s3[l] / s2;
        let srr = s4[l] - m2 * s2 - beta * s3[l];
        if srr <= 1e-18 * s2 * s2 {
            line_pred[l] = (line_residual, line_se, 0.0);
            branch[l] = line_or_none(line_fits[l]);
            continue;
        }
        let curv = sw2[l] / srr;
        let se_c = p.noise_mm * atx / srr.sqrt();
        let g = tq * tq - m2 - beta * tq;
        let quad_pred = curv * g;
        let significant = curv.abs() > CURVATURE_T * se_c;
        if line_fits[l] && !significant {
            line_pred[l] = (line_residual, line_se, quad_pred.abs() / atx);
            branch[l] = Branch::Line;
            continue;
        }
        line_pred[l] = (line_residual, line_se, 0.0);
        if p.min_radius_mm > 0.0 && (2.0 * curv).abs() > 1.0 / p.min_radius_mm + 2.0 * CURVATURE_T * se_c {
            branch[l] = line_or_none(line_fits[l]);
            continue;
        }
        curv_a[l] = curv;
        m2_a[l] = m2;
        beta_a[l] = beta;
        let h = h_line + g * g / srr;
        quad_pred_a[l] = (depth_sign * (wq - quad_pred) / atx, (1.0 + h).sqrt(), parabola_bias(curv, tq, atx));
        branch[l] = Branch::Parabola;
        quad_ok[l] = true;
    }
    for k in 0..N {
        for l in 0..LANES {
            let (tk, wk) = (t[k][l], w[k][l]);
            if (wk - curv_a[l] * (tk * tk - m2_a[l] - beta_a[l] * tk)).abs() > tol_a[l] {
                quad_ok[l] = false;
            }
        }
    }
    let supports = |(residual, se, bias): (f64, f64, f64)| residual.abs() <= (p.k_sigma * p.noise_mm * se).max(p.floor_mm) + bias;
    let verdict = |f: (f64, f64, f64)| if supports(f) { UNION_KEEP } else { UNION_REMOVE };
    std::array::from_fn(|l| match branch[l] {
        Branch::Line => verdict(line_pred[l]),
        Branch::Parabola if quad_ok[l] => verdict(quad_pred_a[l]),
        // the parabola fails its own residual check: fit_side_k falls back to the line
        Branch::Parabola if line_fits[l] => verdict(line_pred[l]),
        _ => UNION_FAILED,
    })
}

/// Which of [`fit_side_k`]'s results a lane of [`union_fit_lanes`] takes.
#[derive(Clone, Copy)]
enum Branch {
    /// Not one smooth surface.
    None,
    Line,
    /// The parabola, if its residual check passes (else the line, if that fits).
    Parabola,
}

/// Verdicts of the two-sided fit for every valid point of a profile (`pts` relative to nothing,
/// `cols` their columns) whose 4 nearest neighbours on each side lie within `max_index_span`;
/// [`UNION_UNTRIED`] for the others (near a profile's end or a dropout gap, or a window < 4).
fn union_verdicts(cols: &[usize], pts: &[(f64, f64)], p: &SpikeParams) -> Vec<u8> {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2 (checked just above).
            return unsafe { union_verdicts_avx2(cols, pts, p) };
        }
    }
    union_verdicts_body(cols, pts, p)
}

/// [`union_verdicts`] compiled for AVX2, so that a lane set of [`union_fit_lanes`] is one
/// 256-bit register instead of two 128-bit ones (the portable build targets SSE2). FMA is not
/// enabled: the compiler never fuses a multiply and an add without it, so every rounding is the
/// scalar path's and the mask stays bit-identical to [`fit_side_k`]'s.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn union_verdicts_avx2(cols: &[usize], pts: &[(f64, f64)], p: &SpikeParams) -> Vec<u8> {
    union_verdicts_body(cols, pts, p)
}

#[inline(always)]
fn union_verdicts_body(cols: &[usize], pts: &[(f64, f64)], p: &SpikeParams) -> Vec<u8> {
    const H: usize = UNION_PER_SIDE;
    let np = pts.len();
    let mut verdict = vec![UNION_UNTRIED; np];
    if p.window < H || np < 2 * H + 1 {
        return verdict;
    }
    let mut lane_of = [0usize; LANES];
    let mut dx = [[0.0f64; LANES]; 2 * H];
    let mut dz = [[0.0f64; LANES]; 2 * H];
    let mut filled = 0;
    let mut flush = |filled: usize, lane_of: &[usize; LANES], dx: &mut [[f64; LANES]; 2 * H], dz: &mut [[f64; LANES]; 2 * H]| {
        // unused lanes repeat lane 0 (computed and discarded)
        for l in filled..LANES {
            for k in 0..2 * H {
                dx[k][l] = dx[k][0];
                dz[k][l] = dz[k][0];
            }
        }
        let out = union_fit_lanes(dx, dz, p);
        for l in 0..filled {
            verdict[lane_of[l]] = out[l];
        }
    };
    for v in H..np - H {
        let j = cols[v];
        if j - cols[v - H] > p.max_index_span || cols[v + H] - j > p.max_index_span {
            continue;
        }
        let q = pts[v];
        // the order of fit_side_k's sums: left nearest first, then right nearest first
        for k in 0..H {
            let (lp, rp) = (pts[v - 1 - k], pts[v + 1 + k]);
            dx[k][filled] = lp.0 - q.0;
            dz[k][filled] = lp.1 - q.1;
            dx[H + k][filled] = rp.0 - q.0;
            dz[H + k][filled] = rp.1 - q.1;
        }
        lane_of[filled] = v;
        filled += 1;
        if filled == LANES {
            flush(filled, &lane_of, &mut dx, &mut dz);
            filled = 0;
        }
    }
    if filled > 0 {
        flush(filled, &lane_of, &mut dx, &mut dz);
    }
    verdict
}

/// Keep mask of one profile (valid points in column order).
fn spike_mask_profile<F: Copy + Into<f64>>(x: &[F], z: &[F], p: &SpikeParams, keep: &mut [bool]) {
    let mut cols: Vec<usize> = Vec::with_capacity(x.len());
    let mut pts: Vec<(f64, f64)> = Vec::with_capacity(x.len());
    for (j, (&xv, &zv)) in x.iter().zip(z).enumerate() {
        let (xv, zv): (f64, f64) = (xv.into(), zv.into());
        if xv.is_finite() && zv.is_finite() {
            cols.push(j);
            pts.push((xv, zv));
        }
    }
    let verdict = union_verdicts(&cols, &pts, p);
    let mut left = [(0.0, 0.0); MAX_WINDOW];
    let mut right = [(0.0, 0.0); MAX_WINDOW];
    for v in 0..pts.len() {
        let (j, q) = (cols[v], pts[v]);
        match verdict[v] {
            UNION_KEEP | UNION_REMOVE => {
                keep[j] = verdict[v] == UNION_KEEP;
                continue;
            }
            _ => {}
        }
        // neighbours relative to q, nearest first: fits stay accurate at hundreds of mm. Only
        // the nearest UNION_PER_SIDE per side are gathered first: the two-sided fit decides
        // about 97 % of the points of a smooth scan, and the rest of the window is gathered
        // only when it does not
        let gather_left = |from: usize, upto: usize, left: &mut [(f64, f64)]| {
            let mut nl = from;
            for u in (v.saturating_sub(upto)..v - from).rev() {
                if j - cols[u] > p.max_index_span {
                    return (nl, true);
                }
                left[nl] = (pts[u].0 - q.0, pts[u].1 - q.1);
                nl += 1;
            }
            (nl, false)
        };
        let gather_right = |from: usize, upto: usize, right: &mut [(f64, f64)]| {
            let mut nr = from;
            for u in v + 1 + from..(v + 1 + upto).min(pts.len()) {
                if cols[u] - j > p.max_index_span {
                    return (nr, true);
                }
                right[nr] = (pts[u].0 - q.0, pts[u].1 - q.1);
                nr += 1;
            }
            (nr, false)
        };
        let first = p.window.min(UNION_PER_SIDE);
        let (mut nl, left_cut) = gather_left(0, first, &mut left);
        let (mut nr, right_cut) = gather_right(0, first, &mut right);
        // inside one smooth surface: interpolate from both sides at once (no extrapolation,
        // no curvature bias); that fit alone decides
        let (ul, ur) = (nl.min(UNION_PER_SIDE), nr.min(UNION_PER_SIDE));
        if ul >= 2 && ur >= 2 && verdict[v] != UNION_FAILED {
            let mut both = [(0.0, 0.0); 2 * UNION_PER_SIDE];
            both[..ul].copy_from_slice(&left[..ul]);
            both[ul..ul + ur].copy_from_slice(&right[..ur]);
            if let Some(f) = fit_side_k(&both[..ul + ur], p, UNION_FIT_K) {
                keep[j] = supported_by(&f, p);
                continue;
            }
        }
        if !left_cut && nl == first {
            nl = gather_left(first, p.window, &mut left).0;
        }
        if !right_cut && nr == first {
            nr = gather_right(first, p.window, &mut right).0;
        }
        let fl = side_prediction(&left[..nl], p);
        // the usual case: the left side explains the point well inside the mixed-pixel band,
        // so neither test can remove it and the right side is not needed
        if let Some(f) = &fl {
            if f.n >= MIXED_LEVEL_N && !far_from(f, p) && supported_by(f, p) {
                keep[j] = true;
                continue;
            }
        }
        let fr = side_prediction(&right[..nr], p);
        let broken = |f: &Option<SidePrediction>| f.as_ref().is_none_or(|f| f.n <= 3 || !f.nearest);
        keep[j] = keep_point(fl, fr, &left[..nl], &right[..nr], p)
            || (nl >= 1 && nr >= 1 && broken(&fl) && broken(&fr) && bridge_supports(left[0], right[0], p));
    }
}

/// Keep mask (row-major (M, P), true = keep) of the spike / mixed-pixel filter (module docs)
/// over profiles `x`, `z` (laser frame, mm, NaN = invalid; invalid points are never kept).
pub fn spike_mask<F>(x: &[F], z: &[F], profiles: usize, points_per_profile: usize, params: &SpikeParams) -> Result<Vec<bool>>
where
    F: Copy + Into<f64> + Send + Sync,
{
    params.validate()?;
    let n = profiles * points_per_profile;
    if x.len() != n || z.len() != n {
        return Err(Error::input(format!(
            "x has {} values and z has {}; expected {profiles} x {points_per_profile} = {n}",
            x.len(),
            z.len()
        )));
    }
    let mut keep = vec![false; n];
    if n == 0 {
        return Ok(keep);
    }
    let p = points_per_profile;
    keep.par_chunks_mut(p)
        .zip(x.par_chunks(p).zip(z.par_chunks(p)))
        .for_each(|(k, (xs, zs))| spike_mask_profile(xs, zs, params, k));
    Ok(keep)
}

// ---------------------------------------------------------------------------------------------
// statistical outliers

/// Keep mask (true = inlier) of statistical outlier removal over `points` (mm; module docs).
/// Needs at least `k + 1` points.
pub fn statistical_outliers(points: &[[f64; 3]], k: usize, std_ratio: f64) -> Result<Vec<bool>> {
    if k == 0 {
        return Err(Error::input("k = 0; expected >= 1 neighbours"));
    }
    if !std_ratio.is_finite() {
        return Err(Error::input(format!("std_ratio = {std_ratio}; expected a finite number")));
    }
    if points.len() < k + 1 {
        return Err(Error::input(format!(
            "statistical outlier removal with k = {k} needs at least {} points, got {}",
            k + 1,
            points.len()
        )));
    }
    let tree = KdTree::new(points)?;
    // k + 1: the nearest point of a point is itself (distance 0)
    let (_, dist) = tree.knn_batch(points, k + 1)?;
    let mean_d: Vec<f64> = dist.par_chunks(k + 1).map(|row| row[1..].iter().sum::<f64>() / k as f64).collect();
    let n = mean_d.len() as f64;
    let mu = mean_d.iter().sum::<f64>() / n;
    let sigma = (mean_d.iter().map(|d| (d - mu) * (d - mu)).sum::<f64>() / n).sqrt();
    let limit = mu + std_ratio * sigma;
    Ok(mean_d.into_iter().map(|d| d <= limit).collect())
}

// ---------------------------------------------------------------------------------------------
// voxel grid

/// Indices (increasing) of one representative point per occupied voxel of edge `voxel_mm`.
pub fn voxel_downsample(points: &[[f64; 3]], voxel_mm: f64) -> Result<Vec<usize>> {
    if !(voxel_mm.is_finite() && voxel_mm > 0.0) {
        return Err(Error::input(format!("voxel_mm = {voxel_mm}; expected a positive voxel edge in mm")));
    }
    let limit = (1u64 << 52) as f64;
    let keys: Vec<([i64; 3], usize)> = points
        .par_iter()
        .enumerate()
        .map(|(i, p)| {
            let mut key = [0i64; 3];
            for c in 0..3 {
                let cell = (p[c] / voxel_mm).floor();
                if !cell.is_finite() || cell.abs() > limit {
                    return Err(Error::input(format!(
                        "point {i} = {p:?} is not finite or too far from the origin for voxel_mm = {voxel_mm}"
                    )));
                }
                key[c] = cell as i64;
            }
            Ok((key, i))
        })
        .collect::<Result<_>>()?;
    let mut keys = keys;
    keys.par_sort_unstable();
    let mut starts: Vec<usize> = Vec::new();
    for (r, w) in keys.iter().enumerate() {
        if r == 0 || keys[r - 1].0 != w.0 {
            starts.push(r);
        }
    }
    starts.push(keys.len());
    let mut reps: Vec<usize> = starts
        .par_windows(2)
        .map(|w| {
            let run = &keys[w[0]..w[1]];
            let mut c = [0.0f64; 3];
            for &(_, i) in run {
                for a in 0..3 {
                    c[a] += points[i][a];
                }
            }
            let m = run.len() as f64;
            let c = [c[0] / m, c[1] / m, c[2] / m];
            // run is sorted by index within a voxel, so min_by keeps the lowest index on ties
            run.iter()
                .map(|&(_, i)| (i, (0..3).map(|a| (points[i][a] - c[a]).powi(2)).sum::<f64>()))
                .min_by(|a, b| a.1.total_cmp(&b.1))
                .map(|(i, _)| i)
                .unwrap_or(run[0].1)
        })
        .collect();
    reps.par_sort_unstable();
    Ok(reps)
}

// ---------------------------------------------------------------------------------------------
// normals

/// Viewpoints for normal orientation: one for all points, or one per point (mm, cloud frame).
#[derive(Debug, Clone, Copy)]
pub enum Viewpoints<'a> {
    /// The same scanner position for every point.
    Single([f64; 3]),
    /// `points.len()` positions, one per point (e.g. the scanner at each profile's pose).
    PerPoint(&'a [[f64; 3]]),
}

/// Unit normals (oriented toward the viewpoints) and surface variation of every point, from
/// the PCA of its `k` nearest points (module docs). Needs `k >= 3` and at least `k` points.
pub fn estimate_normals(points: &[[f64; 3]], k: usize, viewpoints: Viewpoints<'_>) -> Result<(Vec<[f64; 3]>, Vec<f64>)> {
    if k < 3 {
        return Err(Error::input(format!("k = {k}; expected >= 3 neighbours for a plane fit")));
    }
    if points.len() < k {
        return Err(Error::input(format!("normals with k = {k} need at least {k} points, got {}", points.len())));
    }
    match viewpoints {
        Viewpoints::Single(v) if v.iter().any(|c| !c.is_finite()) => {
            return Err(Error::input(format!("viewpoint {v:?} is not finite")));
        }
        Viewpoints::PerPoint(v) => {
            if v.len() != points.len() {
                return Err(Error::input(format!(
                    "viewpoints has {} rows; expected one per point ({}) or a single (3,) position",
                    v.len(),
                    points.len()
                )));
            }
            if let Some(i) = v.iter().position(|p| p.iter().any(|c| !c.is_finite())) {
                return Err(Error::input(format!("viewpoints row {i} = {:?} is not finite", v[i])));
            }
        }
        _ => {}
    }
    let tree = KdTree::new(points)?;
    let kk = std::num::NonZeroUsize::new(k).ok_or_else(|| Error::input("k must be >= 1"))?;
    let results: Vec<([f64; 3], f64)> = points
        .par_iter()
        .enumerate()
        .with_min_len(256)
        .map(|(i, p)| {
            let view = match viewpoints {
                Viewpoints::Single(v) => v,
                Viewpoints::PerPoint(v) => v[i],
            };
            let neighbours = tree.knn(p, kk.get()).unwrap_or_default();
            let pc = Vector3::from(*p);
            // centre on the point itself first: coordinates of hundreds of mm, spreads of 0.1 mm
            let mut mean = Vector3::zeros();
            for &(j, _) in &neighbours {
                mean += Vector3::from(points[j]) - pc;
            }
            mean /= neighbours.len() as f64;
            let mut cov = Matrix3::zeros();
            for &(j, _) in &neighbours {
                let d = Vector3::from(points[j]) - pc - mean;
                cov += d * d.transpose();
            }
            let to_view = Vector3::from(view) - pc;
            let trace = cov.trace();
            if trace <= 0.0 {
                let n = to_view.try_normalize(0.0).unwrap_or(Vector3::z());
                return ([n.x, n.y, n.z], 0.0);
            }
            let eig = SymmetricEigen::new(cov);
            let (imin, lmin) = eig
                .eigenvalues
                .iter()
                .enumerate()
                .min_by(|a, b| a.1.total_cmp(b.1))
                .map(|(i, l)| (i, *l))
                .unwrap_or((0, 0.0));
            let mut n: Vector3<f64> = eig.eigenvectors.column(imin).into_owned();
            n /= n.norm();
            if n.dot(&to_view) < 0.0 {
                n = -n;
            }
            ([n.x, n.y, n.z], lmin.max(0.0) / trace)
        })
        .collect();
    Ok(results.into_iter().unzip())
}

/// The spike filter before its speed-up, kept verbatim as the reference the fast one must match
/// bit for bit.
#[cfg(test)]
mod reference {
    use super::*;

    fn fit_side_k_fitk(points: &[(f64, f64)], p: &SpikeParams) -> Option<SidePrediction> {
        fit_side_k(points, p, FIT_K)
    }

    /// [`fit_side`] with the residual bound `fit_k` noise standard deviations.
    pub(super) fn fit_side_k(points: &[(f64, f64)], p: &SpikeParams, fit_k: f64) -> Option<SidePrediction> {
        let n = points.len();
        if n < 2 {
            return None;
        }
        let nf = n as f64;
        let (mut mx, mut mz) = (0.0, 0.0);
        for q in points {
            mx += q.0;
            mz += q.1;
        }
        mx /= nf;
        mz /= nf;
        let (mut a, mut b, mut c) = (0.0, 0.0, 0.0);
        for q in points {
            let (dx, dz) = (q.0 - mx, q.1 - mz);
            a += dx * dx;
            b += dx * dz;
            c += dz * dz;
        }
        let half = 0.5 * (a - c);
        let root = (half * half + b * b).sqrt();
        let l_max = 0.5 * (a + c) + root;
        if l_max <= 1e-18 {
            return None;
        }
        let (u, v) = if a >= c { (l_max - c, b) } else { (b, l_max - a) };
        let norm = (u * u + v * v).sqrt();
        let (tx, tz) = if norm > 0.0 { (u / norm, v / norm) } else { (1.0, 0.0) };
        // principal frame: t along the line, w across (normal (-tz, tx), whose z component is tx);
        // centred, so sum t = sum w = sum t w = 0 and the least-squares line is w = 0
        let mut tw = [(0.0, 0.0); 2 * MAX_WINDOW];
        let (mut s3, mut s4, mut sw2, mut max_w) = (0.0, 0.0, 0.0, 0.0f64);
        for (k, q) in points.iter().enumerate() {
            let (dx, dz) = (q.0 - mx, q.1 - mz);
            let (t, w) = (tx * dx + tz * dz, -tz * dx + tx * dz);
            tw[k] = (t, w);
            let t2 = t * t;
            s3 += t2 * t;
            s4 += t2 * t2;
            sw2 += w * t2;
            max_w = max_w.max(w.abs());
        }
        let s2 = l_max;
        let (tq, wq) = (-(tx * mx + tz * mz), tz * mx - tx * mz);
        let atx = tx.abs().max(MIN_TX);
        let depth_sign = if tx >= 0.0 { 1.0 } else { -1.0 };
        // perpendicular tolerance for the set's own points: depth tolerance seen across the line
        let tol = (fit_k * p.noise_mm).max(p.floor_mm) * atx;
        let line_fits = max_w <= tol;
        let h_line = 1.0 / nf + tq * tq / s2;
        let line = |bias: f64| SidePrediction {
            residual: depth_sign * wq / atx,
            se: (1.0 + h_line).sqrt(),
            bias,
            n,
            nearest: true,
            mixed_bias: 0.0,
            dir: (tx, tz),
        };
        if n < 4 {
            if !line_fits {
                return None;
            }
            // too few points to measure curvature: bound the bias of the line's prediction at q for
            // a parabola w = t^2 / (2 R_min): sum_i weight_i (t_i - t_q)^2 / (2 R_min), with the
            // hat weights of the prediction
            let mut bias = 0.0;
            if p.min_radius_mm > 0.0 {
                let mut sum = 0.0;
                for &(ti, _) in &tw[..n] {
                    sum += (1.0 / nf + tq * ti / s2) * (ti - tq) * (ti - tq);
                }
                bias = sum.abs() / (2.0 * p.min_radius_mm) / atx;
            }
            return Some(line(bias));
        }
        // the parabola w = a0 + a1 t + c t^2 by the residual r = t^2 - m2 - beta t of t^2 on (1, t):
        // c = sum w r / sum r^2 = sum w t^2 / sum r^2 (w is orthogonal to 1 and t), its prediction
        // at t_q is c g with g = t_q^2 - m2 - beta t_q, and its leverage h_line + g^2 / sum r^2
        let m2 = s2 / nf;
        let beta = s3 / s2;
        let srr = s4 - m2 * s2 - beta * s3;
        if srr <= 1e-18 * s2 * s2 {
            return line_fits.then(|| line(0.0));
        }
        let curv = sw2 / srr;
        let se_c = p.noise_mm * atx / srr.sqrt();
        let g = tq * tq - m2 - beta * tq;
        let quad_pred = curv * g;
        let significant = curv.abs() > CURVATURE_T * se_c;
        if line_fits && !significant {
            // no significant curvature: the line, which extrapolates a flat side with half the
            // standard error of a parabola; the parabola's offset bounds its curvature bias
            let se_pred = p.noise_mm * atx * g.abs() / srr.sqrt();
            let excess = (quad_pred.abs() - MIXED_BIAS_T * se_pred).max(0.0) / atx;
            return Some(SidePrediction { mixed_bias: excess, ..line(quad_pred.abs() / atx) });
        }
        // a real surface bends no tighter than 1 / min_radius (2 c is the parabola's curvature):
        // a parabola bent through a step and the points beyond it is not one surface
        if p.min_radius_mm > 0.0 && (2.0 * curv).abs() > 1.0 / p.min_radius_mm + 2.0 * CURVATURE_T * se_c {
            return line_fits.then(|| line(0.0));
        }
        for &(t, w) in &tw[..n] {
            if (w - curv * (t * t - m2 - beta * t)).abs() > tol {
                return line_fits.then(|| line(0.0));
            }
        }
        let h = h_line + g * g / srr;
        Some(SidePrediction {
            residual: depth_sign * (wq - quad_pred) / atx,
            se: (1.0 + h).sqrt(),
            bias: parabola_bias(curv, tq, atx),
            n,
            nearest: true,
            mixed_bias: 0.0,
            dir: (tx, tz),
        })
    }

    /// The support set of a side (neighbours nearest first, relative to the tested point) and its
    /// prediction: the whole side; else the side without its worst point (a spike or mixed pixel
    /// among the neighbours); else the longest run of nearest neighbours that is one surface (a
    /// step or an edge inside the window). `None` with fewer than 2 neighbours.
    pub(super) fn side_prediction(side: &[(f64, f64)], p: &SpikeParams) -> Option<SidePrediction> {
        let n = side.len();
        if n < 2 {
            return None;
        }
        if let Some(f) = fit_side_k_fitk(side, p) {
            return Some(f);
        }
        if n >= 3 {
            // one bad point among the neighbours (a spike, a mixed pixel): leave each out in turn,
            // nearest first
            let mut buf = [(0.0, 0.0); MAX_WINDOW];
            for skip in 0..n {
                let mut m = 0;
                for (i, q) in side.iter().enumerate() {
                    if i != skip {
                        buf[m] = *q;
                        m += 1;
                    }
                }
                if let Some(f) = fit_side_k_fitk(&buf[..m], p) {
                    return Some(SidePrediction { nearest: skip != 0, ..f });
                }
            }
        }
        (2..n).rev().find_map(|s| fit_side_k_fitk(&side[..s], p))
    }

    /// Keep mask of one profile (valid points in column order).
    pub(super) fn spike_mask_profile<F: Copy + Into<f64>>(x: &[F], z: &[F], p: &SpikeParams, keep: &mut [bool]) {
        let mut cols: Vec<usize> = Vec::with_capacity(x.len());
        let mut pts: Vec<(f64, f64)> = Vec::with_capacity(x.len());
        for (j, (&xv, &zv)) in x.iter().zip(z).enumerate() {
            let (xv, zv): (f64, f64) = (xv.into(), zv.into());
            if xv.is_finite() && zv.is_finite() {
                cols.push(j);
                pts.push((xv, zv));
            }
        }
        let mut left = [(0.0, 0.0); MAX_WINDOW];
        let mut right = [(0.0, 0.0); MAX_WINDOW];
        for v in 0..pts.len() {
            let (j, q) = (cols[v], pts[v]);
            // neighbours relative to q, nearest first: fits stay accurate at hundreds of mm
            let mut nl = 0;
            for u in (v.saturating_sub(p.window)..v).rev() {
                if j - cols[u] > p.max_index_span {
                    break;
                }
                left[nl] = (pts[u].0 - q.0, pts[u].1 - q.1);
                nl += 1;
            }
            let mut nr = 0;
            for u in v + 1..(v + 1 + p.window).min(pts.len()) {
                if cols[u] - j > p.max_index_span {
                    break;
                }
                right[nr] = (pts[u].0 - q.0, pts[u].1 - q.1);
                nr += 1;
            }
            // inside one smooth surface: interpolate from both sides at once (no extrapolation,
            // no curvature bias); that fit alone decides
            let (ul, ur) = (nl.min(UNION_PER_SIDE), nr.min(UNION_PER_SIDE));
            if ul >= 2 && ur >= 2 {
                let mut both = [(0.0, 0.0); 2 * UNION_PER_SIDE];
                both[..ul].copy_from_slice(&left[..ul]);
                both[ul..ul + ur].copy_from_slice(&right[..ur]);
                if let Some(f) = fit_side_k(&both[..ul + ur], p, UNION_FIT_K) {
                    keep[j] = supported_by(&f, p);
                    continue;
                }
            }
            let fl = side_prediction(&left[..nl], p);
            // the usual case: the left side explains the point well inside the mixed-pixel band,
            // so neither test can remove it and the right side is not needed
            if let Some(f) = &fl {
                if f.n >= MIXED_LEVEL_N && !far_from(f, p) && supported_by(f, p) {
                    keep[j] = true;
                    continue;
                }
            }
            let fr = side_prediction(&right[..nr], p);
            let broken = |f: &Option<SidePrediction>| f.as_ref().is_none_or(|f| f.n <= 3 || !f.nearest);
            keep[j] = keep_point(fl, fr, &left[..nl], &right[..nr], p)
                || (nl >= 1 && nr >= 1 && broken(&fl) && broken(&fr) && bridge_supports(left[0], right[0], p));
        }
    }

}

#[cfg(test)]
mod tests {
    use super::*;

    /// Deterministic standard normal samples (xorshift + Box-Muller), no rand dependency.
    fn normals(n: usize, seed: u64) -> Vec<f64> {
        let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        let mut uni = move || {
            s ^= s >> 12;
            s ^= s << 25;
            s ^= s >> 27;
            ((s.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 + 0.5) / (1u64 << 53) as f64
        };
        (0..n).map(|_| (-2.0 * uni().ln()).sqrt() * (std::f64::consts::TAU * uni()).cos()).collect()
    }

    /// One profile over a step (z = 100 for x < 0, z = 90 after) on a tilted line, with noise.
    fn step_profile(noise: f64) -> (Vec<f64>, Vec<f64>) {
        let e = normals(200, 5);
        let x: Vec<f64> = (0..200).map(|j| -50.0 + 0.5 * j as f64).collect();
        let z: Vec<f64> = x
            .iter()
            .enumerate()
            .map(|(j, &xv)| if xv < 0.0 { 100.0 } else { 90.0 } + 0.1 * xv + noise * e[j])
            .collect();
        (x, z)
    }

    #[test]
    fn spikes_and_mixed_pixels_go_true_steps_stay() {
        let noise = 0.02;
        let (x, mut z) = step_profile(noise);
        // mixed pixels: the two points either side of the step pulled halfway
        let step = x.iter().position(|&v| v >= 0.0).unwrap();
        z[step - 1] = 95.0 - 0.05;
        z[step] = 94.0;
        // isolated spikes, one in a pair
        for &(j, dz) in &[(30usize, 3.0), (31, -2.0), (120, 1.5), (170, -0.8)] {
            z[j] += dz;
        }
        let injected = [step - 1, step, 30, 31, 120, 170];
        let params = SpikeParams { noise_mm: noise, ..SpikeParams::default() };
        let keep = spike_mask(&x, &z, 1, x.len(), &params).unwrap();
        for j in 0..x.len() {
            assert_eq!(keep[j], !injected.contains(&j), "point {j} (x = {}, z = {})", x[j], z[j]);
        }
    }

    #[test]
    fn curved_surfaces_edges_and_nan_are_handled() {
        // a circle of radius 25 mm seen from above (z = sqrt(r^2 - x^2)), x pitch 0.5 mm,
        // then a 90 degree corner: a vertical wall at x = 20 (points with the same x, rising z)
        let r = 25.0;
        let mut x: Vec<f32> = (0..70).map(|j| -20.0 + 0.5 * j as f32).collect();
        let mut z: Vec<f32> = x.iter().map(|&v| (r * r - v * v).sqrt()).collect();
        // a dropout gap and an isolated lone point inside a long gap
        for j in 20..24 {
            x[j] = f32::NAN;
        }
        for j in 40..60 {
            z[j] = f32::NAN;
        }
        z[50] = 20.0;
        x[50] = 5.0;
        let params = SpikeParams { noise_mm: 0.01, ..SpikeParams::default() };
        let keep = spike_mask(&x, &z, 1, x.len(), &params).unwrap();
        for j in 0..x.len() {
            let valid = !(x[j].is_nan() || z[j].is_nan());
            let expect = valid && j != 50;
            assert_eq!(keep[j], expect, "point {j}");
        }
        // a sharp corner: horizontal then a 70 degree wall, every point has support on one side
        let xs: Vec<f64> = (0..20).map(|j| j as f64).chain((0..20).map(|j| 20.0 + 0.364 * (1 + j) as f64)).collect();
        let zs: Vec<f64> = (0..20).map(|_| 0.0).chain((0..20).map(|j| 1.0 + j as f64)).collect();
        let keep = spike_mask(&xs, &zs, 1, xs.len(), &params).unwrap();
        assert!(keep.iter().all(|&k| k));
    }

    /// Coarse, noisy profiles (1 mm pitch, sigma 0.08 mm, the paper scanner): 1.5 mm steps
    /// with a mixed pixel 0.45-0.75 mm from the nearer level at every step, and the flank of a
    /// 25 mm circle down to 80 degrees of slope. Mixed pixels go, no true point goes.
    #[test]
    fn coarse_noisy_steps_and_a_steep_circle() {
        let (m, p) = (200usize, 60usize);
        let e = normals(m * p, 11);
        let u = normals(m, 12);
        let mut x = vec![0.0f64; m * p];
        let mut z = vec![0.0f64; m * p];
        let mut mixed = vec![false; m * p];
        for i in 0..m {
            for j in 0..p {
                let xv = j as f64;
                let level = if (20..40).contains(&j) { 1.5 } else { 0.0 };
                x[i * p + j] = xv;
                z[i * p + j] = level + 0.01 * xv + 0.08 * e[i * p + j];
            }
            // one mixed pixel per step, 0.3 to 0.5 of the 1.5 mm step (0.45-0.75 mm off)
            let frac = 0.3 + 0.2 * (0.5 + 0.5 * u[i].tanh());
            for &(j, from_low) in &[(20usize, true), (40usize, false)] {
                let k = i * p + j;
                let lo = 0.01 * j as f64;
                z[k] = if from_low { lo + frac * 1.5 } else { lo + 1.5 - frac * 1.5 } + 0.08 * e[k];
                mixed[k] = true;
            }
        }
        let params = SpikeParams { noise_mm: 0.1, ..SpikeParams::default() };
        let keep = spike_mask(&x, &z, m, p, &params).unwrap();
        let found = (0..m * p).filter(|&k| mixed[k] && !keep[k]).count();
        let lost = (0..m * p).filter(|&k| !mixed[k] && !keep[k]).count();
        assert!(found as f64 >= 0.95 * (2 * m) as f64, "mixed pixels removed: {found} of {}", 2 * m);
        // 0.2 %: profile ends (one side only) and noise tails beside the steps
        assert!(lost <= m * p / 500, "true points removed: {lost}");
        // the true edge points (last point of each level at the steps) survive
        let edges: Vec<usize> = (0..m).flat_map(|i| [i * p + 19, i * p + 21, i * p + 39, i * p + 41]).collect();
        let edges_kept = edges.iter().filter(|&&k| keep[k]).count();
        assert!(edges_kept as f64 >= 0.99 * edges.len() as f64, "edges kept {edges_kept} of {}", edges.len());

        // circle of radius 25 seen from above, 1 mm pitch, down to 80 degrees of slope
        let r = 25.0f64;
        let xs: Vec<f64> = (0..50).map(|j| -24.6 + j as f64).filter(|v| v.abs() <= 24.62).collect();
        let n = xs.len();
        let e = normals(n * 100, 13);
        let xx: Vec<f64> = (0..100).flat_map(|_| xs.iter().copied()).collect();
        let zz: Vec<f64> = (0..100 * n).map(|k| (r * r - xx[k] * xx[k]).sqrt() + 0.08 * e[k]).collect();
        let keep = spike_mask(&xx, &zz, 100, n, &params).unwrap();
        let lost = keep.iter().filter(|&&k| !k).count();
        assert!(lost <= 2, "circle points removed: {lost} of {}", 100 * n);
    }

    /// The fast filter's keep mask equals the reference implementation's, point for point, on
    /// scenes that exercise every branch: arcs, steps with mixed pixels, spikes, pairs of
    /// spikes, dropouts, lone returns, several noise levels and windows.
    #[test]
    fn spike_mask_matches_the_reference_bit_for_bit() {
        let (m, p) = (120usize, 400usize);
        let e = normals(m * p * 3, 21);
        let mut x = vec![0.0f64; m * p];
        let mut z = vec![0.0f64; m * p];
        for i in 0..m {
            for j in 0..p {
                let k = i * p + j;
                let xv = -60.0 + 0.3 * j as f64 + 0.01 * i as f64;
                let arc = (80.0f64 * 80.0 - xv * xv).max(0.0).sqrt();
                let level = if (100 + i % 7..160).contains(&j) { 1.2 } else if (250..260 + i % 5).contains(&j) { -2.0 } else { 0.0 };
                x[k] = xv;
                z[k] = arc + level + 0.03 * e[k];
                // spikes, mixed pixels and dropouts at pseudo-random places
                let r = e[m * p + k];
                if r > 2.6 {
                    z[k] += 3.0 * e[2 * m * p + k];
                } else if r < -2.8 {
                    x[k] = f64::NAN;
                } else if j == 100 + i % 7 {
                    z[k] -= 0.6;
                }
            }
        }
        for window in [3usize, 4, 10, 16] {
            for noise_mm in [0.01, 0.03, 0.1] {
                let params = SpikeParams { window, noise_mm, ..SpikeParams::default() };
                let fast = spike_mask(&x, &z, m, p, &params).unwrap();
                let mut slow = vec![false; m * p];
                for i in 0..m {
                    let r = i * p..(i + 1) * p;
                    reference::spike_mask_profile(&x[r.clone()], &z[r.clone()], &params, &mut slow[r]);
                }
                let removed = slow.iter().filter(|&&k| !k).count();
                assert!(removed > 100, "the scene must exercise the filter: {removed} removed");
                let differ: Vec<usize> = (0..m * p).filter(|&k| fast[k] != slow[k]).collect();
                assert!(differ.is_empty(), "window {window}, noise {noise_mm}: {} differ, first {:?}", differ.len(), &differ[..differ.len().min(5)]);
            }
        }
    }

    /// The AVX2 build of the two-sided lanes gives the portable build's verdicts, point for
    /// point (the reference test above sees only the path this CPU dispatches to).
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn avx2_lanes_equal_the_portable_lanes() {
        if !std::arch::is_x86_feature_detected!("avx2") {
            return;
        }
        // an arc with a 0.8 mm step, 2 mm spikes and a skipped column every 97, 0.02 mm noise;
        // judged with a noise of 0.005 mm (most two-sided fits fail), 0.02 and 0.2 mm
        let n = 4000;
        let e = normals(2 * n, 31);
        let cols: Vec<usize> = (0..n).map(|j| j + j / 97).collect();
        let pts: Vec<(f64, f64)> = (0..n)
            .map(|j| {
                let x = -50.0 + 0.025 * cols[j] as f64;
                let step = if (1200..1800).contains(&j) { 0.8 } else { 0.0 };
                let spike = if e[n + j] > 2.5 { 2.0 } else { 0.0 };
                (x, (60.0f64 * 60.0 - x * x).sqrt() + step + spike + 0.02 * e[j])
            })
            .collect();
        let mut seen = [0usize; 4];
        for noise_mm in [0.005, 0.02, 0.2] {
            let params = SpikeParams { noise_mm, ..SpikeParams::default() };
            let portable = union_verdicts_body(&cols, &pts, &params);
            // SAFETY: AVX2 support checked above.
            let avx2 = unsafe { union_verdicts_avx2(&cols, &pts, &params) };
            assert_eq!(portable, avx2, "noise {noise_mm}");
            for v in portable {
                seen[v as usize] += 1;
            }
        }
        assert!(seen.iter().all(|&c| c >= 8), "every verdict must occur: {seen:?}");
    }

    /// A hole floor of 2-3 pixels beside a mixed pixel (the paper scanner's marker holes at
    /// 1 mm pitch): the floor is judged parallel to the surface, so the mixed pixel goes and the
    /// floor pixels stay, including the one beside the mixed pixel and the one beside the
    /// camera's shadow (NaN). Depths as measured on the simulated paper marker part.
    #[test]
    fn short_hole_floors_beside_mixed_pixels() {
        let surface = |j: usize| 5.0 + 0.06 * [1.0, -1.0, 0.5, -0.5, 0.0][j % 5];
        let run = |floor: &[(usize, f64)], mixed: usize, mixed_z: f64, shadow: Option<usize>| {
            let n = 48;
            let x: Vec<f64> = (0..n).map(|j| j as f64).collect();
            let mut z: Vec<f64> = (0..n).map(surface).collect();
            for &(j, d) in floor {
                z[j] = d;
            }
            z[mixed] = mixed_z;
            if let Some(j) = shadow {
                z[j] = f64::NAN;
            }
            let params = SpikeParams { noise_mm: 0.1, ..SpikeParams::default() };
            spike_mask(&x, &z, 1, n, &params).unwrap()
        };
        // surface | shadow | 3-pixel floor | mixed | surface: the first floor pixel's right side
        // is floor, floor, mixed -- a free 3-point line through them is a ramp
        let keep = run(&[(22, 2.13), (23, 2.10), (24, 2.05)], 25, 2.77, Some(21));
        assert!(keep[22] && keep[23] && keep[24], "floor removed: {:?}", &keep[20..27]);
        assert!(!keep[25], "mixed pixel kept");
        assert!(keep[..21].iter().all(|&k| k) && keep[26..].iter().all(|&k| k));
        // surface | 2-pixel floor | mixed 0.8 mm above it | surface: a free 2-point line
        // extrapolates with 2.5x the noise and would keep the mixed pixel
        let keep = run(&[(21, 2.0), (22, 2.23)], 23, 2.96, None);
        assert!(!keep[23], "mixed pixel kept: {:?}", &keep[19..26]);
        assert!(keep[..21].iter().all(|&k| k) && keep[24..].iter().all(|&k| k));
    }

    #[test]
    fn spike_mask_checks_its_input() {
        let x = [0.0f64; 6];
        assert!(spike_mask(&x, &x[..5], 1, 6, &SpikeParams::default()).is_err());
        let bad = SpikeParams { window: 1, ..SpikeParams::default() };
        assert!(spike_mask(&x, &x, 1, 6, &bad).unwrap_err().to_string().contains("window"));
        let bad = SpikeParams { noise_mm: f64::NAN, ..SpikeParams::default() };
        assert!(spike_mask(&x, &x, 1, 6, &bad).unwrap_err().to_string().contains("noise_mm"));
    }

    fn plane_with_outliers() -> Vec<[f64; 3]> {
        let e = normals(3000, 9);
        let mut pts: Vec<[f64; 3]> = (0..2500)
            .map(|i| [(i % 50) as f64, (i / 50) as f64, 0.01 * e[i]])
            .collect();
        for i in 0..25 {
            pts.push([e[2500 + i] * 20.0 + 25.0, e[2600 + i] * 20.0 + 25.0, 8.0 + 5.0 * e[2700 + i].abs()]);
        }
        pts
    }

    #[test]
    fn statistical_outliers_removes_floating_points() {
        let pts = plane_with_outliers();
        let keep = statistical_outliers(&pts, 8, 2.0).unwrap();
        let removed_plane = keep[..2500].iter().filter(|&&k| !k).count();
        let kept_outliers = keep[2500..].iter().filter(|&&k| k).count();
        assert_eq!(removed_plane, 0);
        assert!(kept_outliers <= 1, "{kept_outliers}");
        assert!(statistical_outliers(&pts[..5], 8, 2.0).is_err());
    }

    #[test]
    fn voxel_grid_picks_one_point_per_voxel_deterministically() {
        let pts = plane_with_outliers();
        let reps = voxel_downsample(&pts, 5.0).unwrap();
        assert!(reps.windows(2).all(|w| w[0] < w[1]));
        let key = |p: &[f64; 3]| [(p[0] / 5.0).floor() as i64, (p[1] / 5.0).floor() as i64, (p[2] / 5.0).floor() as i64];
        let occupied: std::collections::BTreeSet<[i64; 3]> = pts.iter().map(key).collect();
        let chosen: std::collections::BTreeSet<[i64; 3]> = reps.iter().map(|&i| key(&pts[i])).collect();
        assert_eq!(reps.len(), occupied.len());
        assert_eq!(chosen, occupied);
        // the plane voxels are 5 x 5 grid points: the one nearest the centroid is the middle one
        let first = reps.iter().find(|&&i| key(&pts[i]) == [0, 0, -1] || key(&pts[i]) == [0, 0, 0]).unwrap();
        assert_eq!((pts[*first][0], pts[*first][1]), (2.0, 2.0));
        assert_eq!(voxel_downsample(&pts, 5.0).unwrap(), reps);
        assert!(voxel_downsample(&pts, 0.0).is_err());
        assert!(voxel_downsample(&[[f64::NAN, 0.0, 0.0]], 1.0).is_err());
    }

    #[test]
    fn normals_of_a_sphere_point_outward_toward_an_outside_viewer() {
        // points on a sphere of radius 40 about (100, 200, 300), viewed from outside per point
        let c = [100.0, 200.0, 300.0];
        let mut pts = Vec::new();
        let mut views = Vec::new();
        for a in 0..60 {
            for b in 1..30 {
                let (th, ph) = (a as f64 * std::f64::consts::TAU / 60.0, b as f64 * std::f64::consts::PI / 30.0);
                let u = [th.cos() * ph.sin(), th.sin() * ph.sin(), ph.cos()];
                pts.push([c[0] + 40.0 * u[0], c[1] + 40.0 * u[1], c[2] + 40.0 * u[2]]);
                views.push([c[0] + 200.0 * u[0], c[1] + 200.0 * u[1], c[2] + 200.0 * u[2]]);
            }
        }
        let (n, var) = estimate_normals(&pts, 10, Viewpoints::PerPoint(&views)).unwrap();
        for (i, p) in pts.iter().enumerate() {
            let radial = [(p[0] - c[0]) / 40.0, (p[1] - c[1]) / 40.0, (p[2] - c[2]) / 40.0];
            let cos = n[i][0] * radial[0] + n[i][1] * radial[1] + n[i][2] * radial[2];
            assert!(cos > 0.99, "point {i}: cos = {cos}");
            assert!(var[i] < 0.05);
        }
        // a single viewpoint at the centre flips every normal inward
        let (n_in, _) = estimate_normals(&pts, 10, Viewpoints::Single(c)).unwrap();
        assert!(n_in.iter().zip(&n).all(|(a, b)| a[0] * b[0] + a[1] * b[1] + a[2] * b[2] < -0.99));
        assert!(estimate_normals(&pts, 2, Viewpoints::Single(c)).is_err());
        assert!(estimate_normals(&pts, 10, Viewpoints::PerPoint(&views[..3])).is_err());
    }
}

