//! Depth noise, lateral jitter and point spacing of a line scan, measured from the scan itself.
//!
//! A scanner's data sheet gives a "z resolution" that is a quantisation step, not the scatter
//! of its points on a given surface; thresholds downstream (the spike filter, segmentation,
//! hole detection) need that scatter. This module measures it robustly from the profiles.
//!
//! ## Residuals: the fourth difference along a profile
//! Along a profile, `z` (and `x`) are smooth functions of the column index `i` wherever the
//! surface is smooth: the scanner's rays are evenly spaced in `i`, so a smooth surface gives a
//! smooth `z(i)` even where `x` spacing varies (a fan, a tilted surface). For five consecutive
//! valid columns `i-2..=i+2` the least-squares parabola in `i` leaves at the centre the residual
//! `(3/35) D4(i)`, with the fourth difference `D4(i) = z[i-2] - 4 z[i-1] + 6 z[i] - 4 z[i+1] +
//! z[i+2]`. So it is exact for every cubic (a circle's flank, a tilt, the fan's scaling): its
//! only bias is the fourth derivative, `z''''(i) pitch^4`, e.g. `3 pitch^4 / R^3` at the crown of
//! a circle of radius `R` (1.9e-4 mm at R = 25 mm, pitch 1 mm), and it does not see `x` at all,
//! so lateral jitter does not leak into the depth estimate. With independent depth noise of
//! standard deviation `sigma` per point, `D4` has standard deviation `sqrt(1 + 16 + 36 + 16 + 1)
//! sigma = sqrt(70) sigma`; the scaled residual `r(i) = D4(i) / sqrt(70)` has standard deviation
//! `sigma` exactly, for every surface shape (no leverage factor, no fit). The same stencil on
//! `x(i)` measures the lateral jitter: the irregularity of the `x` spacing beyond a smooth
//! (cubic) trend.
//!
//! ## Robust scale: MAD, then exclusion, then a trimmed variance
//! Steps, edges, mixed pixels and spikes give large `|r|` on the windows that contain them
//! (a spike of height `e` gives `e (1, 4, 6, 4, 1) / sqrt(70)` on the five windows around it;
//! a step of height `h` gives `h (1, 3, 3, 1) / sqrt(70)`). Three stages, per group of profiles
//! (a station):
//! 1. `s0 = 1.4826 median |r|` (median absolute deviation; `r` has zero mean on a smooth
//!    surface), from a logarithmic histogram of 0.8 % bins. Robust to half the windows being
//!    contaminated, but biased upward by contamination (10 % contaminated windows: +13 %) and
//!    coarse when the depths are quantised (`|r|` then takes few values).
//! 2. A window is *hot* when `|r| > K_HOT s0` (5: a clean window is hot with probability
//!    6e-7 even when `s0` underestimates by 20 %). Every point of a hot window is suspect, and
//!    every window containing a suspect point (centres within 4 columns of a hot centre) is
//!    excluded: that removes the whole footprint of a spike or a step, including its small
//!    outer residuals. A step is also sought directly, with twice the fourth difference's
//!    sensitivity: across each gap `i | i+1` the lines through the 4 points on each side
//!    (8 consecutive valid points) are extrapolated to the gap; their difference `D` is exact
//!    for any parabola (both sides' curvature biases are equal), has standard deviation
//!    `sqrt(2 (1/4 + 4/5)) sigma = 1.45 sigma`, and equals `h` at a step of height `h`. Both
//!    points of a gap with `|D| > 4 * 1.45 s` are suspect (a 7.5 sigma step is found 86 % of the
//!    time; the fourth difference's cut needs 14 sigma). Depth suspects exclude the lateral
//!    windows too (a step or spike moves x along its ray); lateral hot windows only their own.
//! 3. On the remaining windows, the variance trimmed at `t = c sigma` (c = 3), divided by the
//!    truncated normal's variance factor `kappa(c) = 1 - 2 c phi(c) / erf(c / sqrt 2)`,
//!    iterated from `sigma = s0` to its fixed point `sigma^2 = mean(r^2 | |r| < c sigma) /
//!    kappa(c)`. The hot cut also truncates at `K_HOT s0`; when that is below `c sigma` the cut
//!    `t = K_HOT s0` is used with `kappa(t / sigma)`. A sum of squares has no discreteness
//!    problem with quantised depths (the MAD does), and the trim removes whatever contamination
//!    stage 2 let through beyond `3 sigma`.
//! 4. Stages 2 and 3 once more, the hot cut now at `K_HOT2 sigma` (3.5) of stage 3's scale: a
//!    step of 10-14 sigma is below the MAD's cut (its largest residuals are `3 h / sqrt(70)`)
//!    but its outer residuals `h / sqrt(70)` would pass the trim. Clean windows are hot with
//!    probability 5e-4 at this cut; excluding their neighbours (correlated with them: lag 1
//!    -0.8, lag 2 +0.4) lowers the variance by about 0.3 %.
//!
//! ## Quantisation
//! Depths rounded to a step `q` add an error uniform on `[-q/2, q/2]`: on a surface that moves
//! across the quantisation grid (any tilt or curvature) it is independent from point to point,
//! so the measured scatter is `sqrt(sigma_sensor^2 + q^2 / 12)`, which is what every threshold
//! needs (the points scatter that much about the surface). On a surface at a constant depth the
//! rounding error is the same for every point and the residuals vanish; the scatter reported is
//! therefore at least `q / sqrt(12)` (`depth_noise_mm`), and the raw measurement is reported
//! beside it (`depth_measured_mm`).
//!
//! ## Point spacing
//! `pitch_mm` is the median `|x[i+1] - x[i]|` over adjacent valid columns (0.8 % bins).
//!
//! ## Speed
//! Stage 1 and the first exclusion round only set thresholds and look at every k-th profile
//! of a group (about 0.4 M points); the final round reads every profile. Each pass is a
//! five-point stencil per coordinate into per-task histograms (rayon over blocks of profiles,
//! merged in a fixed order: the result does not depend on the thread count). No sorting, no
//! logarithms, no allocation proportional to the scan.

use rayon::prelude::*;

use crate::error::{Error, Result};

/// Points in a residual window (the fourth difference needs five consecutive valid columns).
pub const WINDOW: usize = 5;

/// `sqrt(1 + 16 + 36 + 16 + 1)`: standard deviation of the fourth difference of independent
/// unit-variance values.
const D4_NORM: f64 = 8.366_600_265_340_756;

/// Median of `|N(0, 1)|` is `1 / 1.4826`.
const MAD_TO_SIGMA: f64 = 1.482_602_218_505_602;

/// Hot-window threshold in MAD scales (module docs, stage 2).
pub const K_HOT: f64 = 5.0;

/// Hot-window threshold of the second round, in stage-3 standard deviations (module docs).
pub const K_HOT2: f64 = 3.5;

/// Step test threshold, in standard deviations of the test statistic (module docs, stage 2).
pub const K_STEP: f64 = 4.0;

/// Standard deviation of the step statistic (difference of two 4-point line extrapolations
/// to the gap between them) in units of the depth noise: `sqrt(2 (1/4 + 2^2 / 5))`.
const STEP_SD: f64 = 1.449_137_674_618_944;

/// Trim of the variance estimate, in standard deviations (module docs, stage 3).
pub const K_TRIM: f64 = 3.0;

/// Points per group that stage 1 and the first exclusion round look at (they only set
/// thresholds; the final round uses every profile).
const SAMPLE_POINTS: usize = 400_000;

/// Blocks of profiles the estimate is accumulated in (one rayon task each, merged in order):
/// enough to keep 2-16 cores busy, and fixed so that the estimate does not depend on the core
/// count.
const NOISE_BLOCKS: usize = 64;

/// Fewest usable windows for an estimate: the trimmed standard deviation of `n` windows has a
/// relative standard error of about `0.9 / sqrt(n)` (overlapping windows are correlated), so
/// 200 windows give about 6 %.
pub const MIN_WINDOWS: usize = 200;

/// Log histogram of stage 1, binned by the float's exponent and its top `LOG_MANTISSA_BITS`
/// mantissa bits (no logarithm per value): bins of relative width 2^-7 = 0.8 % from
/// `2^LOG_MIN_EXP` mm (~1e-9) up to 2^14 mm; smaller values share bin 0.
const LOG_MANTISSA_BITS: u32 = 7;
const LOG_MIN_EXP: i64 = -30;
const LOG_SHIFT: u32 = 52 - LOG_MANTISSA_BITS;
const LOG_KEY_MIN: u64 = ((1023 + LOG_MIN_EXP) as u64) << LOG_MANTISSA_BITS;
const LOG_BINS: usize = (44 << LOG_MANTISSA_BITS) + 1;
/// Linear histogram of stage 3 over `[0, K_HOT s0)`.
const LIN_BINS: usize = 4096;

/// Noise figures of a scan or of one group of its profiles (all mm, laser frame).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NoiseEstimate {
    /// Standard deviation of a single point's depth about the local surface, including
    /// quantisation, at least `quantum / sqrt(12)`.
    pub depth_noise_mm: f64,
    /// The same, as measured (without the quantisation floor).
    pub depth_measured_mm: f64,
    /// Standard deviation of a point's `x` about a smooth spacing along its profile.
    pub lateral_jitter_mm: f64,
    /// Median spacing of adjacent valid points along a profile.
    pub pitch_mm: f64,
    /// Windows used for the depth estimate (after exclusion, before the trim).
    pub n_depth: usize,
    /// Windows used for the lateral estimate.
    pub n_lateral: usize,
    /// Fraction of the depth windows excluded as steps, edges, mixed pixels or spikes.
    pub excluded_fraction: f64,
}

/// Result of [`estimate_noise`]: the whole scan and each group of profiles (`None` for a
/// group with fewer than [`MIN_WINDOWS`] usable windows).
#[derive(Debug, Clone, PartialEq)]
pub struct ScanNoise {
    /// The whole scan: the groups' clean windows pooled (each group's variance weighted by its
    /// windows).
    pub scan: NoiseEstimate,
    /// One entry per group index `0..n_groups`.
    pub per_group: Vec<Option<NoiseEstimate>>,
}

/// Stage-1 histograms of one group.
#[derive(Clone)]
struct LogHists {
    z: Vec<u64>,
    x: Vec<u64>,
    dx: Vec<u64>,
}

impl LogHists {
    fn new() -> Self {
        LogHists {
            z: vec![0; LOG_BINS],
            x: vec![0; LOG_BINS],
            dx: vec![0; LOG_BINS],
        }
    }
    fn add(&mut self, o: &LogHists) {
        for (h, g) in [
            (&mut self.z, &o.z),
            (&mut self.x, &o.x),
            (&mut self.dx, &o.dx),
        ] {
            h.iter_mut().zip(g).for_each(|(a, b)| *a += b);
        }
    }
}

fn log_bin(v: f64) -> usize {
    let key = v.abs().to_bits() >> LOG_SHIFT;
    if key < LOG_KEY_MIN {
        0
    } else {
        ((key - LOG_KEY_MIN) as usize + 1).min(LOG_BINS - 1)
    }
}

/// Lower edge of log bin `b >= 1`, mm.
fn log_edge(b: usize) -> f64 {
    f64::from_bits(((b as u64 - 1) + LOG_KEY_MIN) << LOG_SHIFT)
}

/// Median of the values in a log histogram (linear interpolation inside the bin); 0 when
/// empty or when half the values are below the smallest bin.
fn log_median(h: &[u64]) -> f64 {
    let n: u64 = h.iter().sum();
    if n == 0 {
        return 0.0;
    }
    let half = n as f64 / 2.0;
    let mut cum = 0.0;
    for (b, &c) in h.iter().enumerate() {
        let next = cum + c as f64;
        if next >= half && c > 0 {
            if b == 0 {
                return 0.0;
            }
            let frac = (half - cum) / c as f64;
            let (lo, hi) = (log_edge(b), log_edge(b + 1));
            return lo + frac * (hi - lo);
        }
        cum = next;
    }
    0.0
}

/// Stage-3 histogram of one coordinate of one group: counts and sums of `r^2` per bin of
/// `[0, top)`.
#[derive(Clone)]
struct LinHist {
    top: f64,
    count: Vec<u64>,
    sum2: Vec<f64>,
    excluded: u64,
    total: u64,
}

impl LinHist {
    fn new(top: f64) -> Self {
        LinHist {
            top,
            count: vec![0; LIN_BINS],
            sum2: vec![0.0; LIN_BINS],
            excluded: 0,
            total: 0,
        }
    }
    fn push(&mut self, r: f64) {
        let a = r.abs();
        if self.top > 0.0 && a < self.top {
            let b = ((a / self.top) * LIN_BINS as f64) as usize;
            let b = b.min(LIN_BINS - 1);
            self.count[b] += 1;
            self.sum2[b] += a * a;
        }
    }
    fn add(&mut self, o: &LinHist) {
        self.count
            .iter_mut()
            .zip(&o.count)
            .for_each(|(a, b)| *a += b);
        self.sum2.iter_mut().zip(&o.sum2).for_each(|(a, b)| *a += b);
        self.excluded += o.excluded;
        self.total += o.total;
    }
    fn used(&self) -> u64 {
        self.count.iter().sum()
    }
    /// Count and sum of squares of the values below `t` (the bin holding `t` pro rata).
    fn below(&self, t: f64) -> (f64, f64) {
        let pos = (t / self.top * LIN_BINS as f64).clamp(0.0, LIN_BINS as f64);
        let full = pos.floor() as usize;
        let (mut n, mut s) = (0.0, 0.0);
        for b in 0..full.min(LIN_BINS) {
            n += self.count[b] as f64;
            s += self.sum2[b];
        }
        if full < LIN_BINS {
            let f = pos - full as f64;
            n += f * self.count[full] as f64;
            s += f * self.sum2[full];
        }
        (n, s)
    }
    /// Trimmed-variance scale (module docs, stage 3), starting from `s0`.
    fn trimmed_sigma(&self, s0: f64) -> f64 {
        if self.top <= 0.0 || s0 <= 0.0 {
            return 0.0;
        }
        let mut sigma = s0;
        for _ in 0..100 {
            let t = (K_TRIM * sigma).min(self.top);
            let (n, s) = self.below(t);
            if n < 1.0 || s <= 0.0 {
                return 0.0;
            }
            let next = (s / (n * truncated_variance_factor(t / sigma))).sqrt();
            let done = (next - sigma).abs() <= 1e-9 * sigma;
            sigma = next;
            if done {
                break;
            }
        }
        sigma
    }
}

/// `E[N^2 | |N| < c]` for a standard normal `N`: `1 - 2 c phi(c) / erf(c / sqrt 2)`.
pub fn truncated_variance_factor(c: f64) -> f64 {
    if c <= 0.0 {
        return 1.0 / 3.0; // limit c -> 0 (uniform near the centre)
    }
    let phi = (-0.5 * c * c).exp() / (2.0 * std::f64::consts::PI).sqrt();
    let mass = erf(c / std::f64::consts::SQRT_2);
    if mass <= 1e-12 {
        return 1.0 / 3.0;
    }
    (1.0 - 2.0 * c * phi / mass).max(1e-12)
}

/// Error function, from the Chebyshev fit of `erfc` in Numerical Recipes (fractional error
/// below 1.2e-7 everywhere: ample for a variance factor).
fn erf(x: f64) -> f64 {
    let z = x.abs();
    let t = 1.0 / (1.0 + 0.5 * z);
    let ans = t
        * (-z * z - 1.265_512_23
            + t * (1.000_023_68
                + t * (0.374_091_96
                    + t * (0.096_784_18
                        + t * (-0.186_288_06
                            + t * (0.278_868_07
                                + t * (-1.135_203_98
                                    + t * (1.488_515_87
                                        + t * (-0.822_152_23 + t * 0.170_872_77)))))))))
            .exp();
    let erfc = if x >= 0.0 { ans } else { 2.0 - ans };
    1.0 - erfc
}

/// Fourth-difference residuals `r = D4 / sqrt(70)` of `v` at every column whose five-column
/// window is valid (`NaN` elsewhere), written to `out`.
fn residuals(v: &[f64], valid: &[bool], out: &mut [f64]) {
    let p = v.len();
    out.iter_mut().for_each(|o| *o = f64::NAN);
    if p < WINDOW {
        return;
    }
    for j in 2..p - 2 {
        if valid[j - 2] && valid[j - 1] && valid[j] && valid[j + 1] && valid[j + 2] {
            let d4 = v[j - 2] - 4.0 * v[j - 1] + 6.0 * v[j] - 4.0 * v[j + 1] + v[j + 2];
            out[j] = d4 / D4_NORM;
        }
    }
}

/// Per-task scratch: one profile's coordinates, validity and residuals.
struct Scratch {
    x: Vec<f64>,
    z: Vec<f64>,
    valid: Vec<bool>,
    rx: Vec<f64>,
    rz: Vec<f64>,
    hot: Vec<u32>,
    suspect: Vec<bool>,
}

impl Scratch {
    fn new(p: usize) -> Self {
        Scratch {
            x: vec![0.0; p],
            z: vec![0.0; p],
            valid: vec![false; p],
            rx: vec![0.0; p],
            rz: vec![0.0; p],
            hot: vec![0; p + 1],
            suspect: vec![false; p],
        }
    }
    fn load<F: Copy + Into<f64>>(&mut self, xs: &[F], zs: &[F]) {
        for j in 0..xs.len() {
            let (xv, zv): (f64, f64) = (xs[j].into(), zs[j].into());
            self.x[j] = xv;
            self.z[j] = zv;
            self.valid[j] = xv.is_finite() && zv.is_finite();
        }
        residuals(&self.x, &self.valid, &mut self.rx);
        residuals(&self.z, &self.valid, &mut self.rz);
    }
}

/// Mark the points of every window of `r` beyond `limit` as suspect.
fn mark_hot(r: &[f64], limit: f64, suspect: &mut [bool]) {
    let h = WINDOW / 2;
    for j in 0..r.len() {
        if !r[j].is_nan() && r[j].abs() > limit {
            suspect[j - h..=j + h].iter_mut().for_each(|s| *s = true);
        }
    }
}

/// Mark both points of every gap `j | j+1` whose two 4-point line extrapolations disagree by
/// more than `limit` (a step; module docs, stage 4).
fn mark_steps(z: &[f64], valid: &[bool], limit: f64, suspect: &mut [bool]) {
    // D = (right line at the gap) - (left line at the gap) as one 8-tap filter over
    // z[j-3..=j+4]: left mean + 2 slope has weights (-0.35, 0.05, 0.45, 0.85), right mean -
    // 2 slope (0.85, 0.45, 0.05, -0.35)
    const W: [f64; 8] = [0.35, -0.05, -0.45, -0.85, 0.85, 0.45, 0.05, -0.35];
    let p = z.len();
    let mut run = 0usize; // consecutive valid points ending at column e
    for e in 0..p {
        run = if valid[e] { run + 1 } else { 0 };
        if run < 8 {
            continue;
        }
        let s = e - 7;
        let v = &z[s..=e];
        let d = W[0] * v[0] + W[1] * v[1] + W[2] * v[2] + W[3] * v[3] + W[4] * v[4] + W[5] * v[5] + W[6] * v[6] + W[7] * v[7];
        if d.abs() > limit {
            suspect[s + 3] = true;
            suspect[s + 4] = true;
        }
    }
}

/// Push the residuals of every window without a suspect point into `hist`.
fn push_unsuspected(r: &[f64], suspect: &[bool], prefix: &mut [u32], hist: &mut LinHist) {
    let p = r.len();
    prefix[0] = 0;
    for j in 0..p {
        prefix[j + 1] = prefix[j] + suspect[j] as u32;
    }
    let h = WINDOW / 2;
    for j in 0..p {
        if r[j].is_nan() {
            continue;
        }
        hist.total += 1;
        if prefix[j + h + 1] - prefix[j - h] > 0 {
            hist.excluded += 1;
            continue;
        }
        hist.push(r[j]);
    }
}

/// Stages 2-4 for one loaded profile: windows touching a hot window or a step are excluded
/// (steps and spikes move x too, so depth suspects exclude lateral windows as well; lateral
/// hot windows exclude lateral windows only), the rest go into the histograms.
fn push_clean(sc: &mut Scratch, limits: (f64, f64), step_limit: f64, hz: &mut LinHist, hx: &mut LinHist) {
    sc.suspect.iter_mut().for_each(|s| *s = false);
    mark_hot(&sc.rz, limits.0, &mut sc.suspect);
    if step_limit > 0.0 {
        mark_steps(&sc.z, &sc.valid, step_limit, &mut sc.suspect);
    }
    push_unsuspected(&sc.rz, &sc.suspect, &mut sc.hot, hz);
    mark_hot(&sc.rx, limits.1, &mut sc.suspect);
    push_unsuspected(&sc.rx, &sc.suspect, &mut sc.hot, hx);
}

/// Measure depth noise, lateral jitter and pitch of profiles `x`, `z` ((M, P) row-major,
/// laser frame, mm, NaN = invalid) per group of profiles (`group[m]` in `0..n_groups`, e.g. the
/// station) and for the whole scan (module docs). `quantum_mm` (>= 0) is the depth quantisation
/// step the scanner reports (0 = none).
///
/// Errors: shapes that do not match; a group index out of range; a scan with fewer than
/// [`MIN_WINDOWS`] windows of five consecutive valid points (the noise cannot be measured).
pub fn estimate_noise<F>(
    x: &[F],
    z: &[F],
    profiles: usize,
    points_per_profile: usize,
    group: &[u32],
    n_groups: usize,
    quantum_mm: f64,
) -> Result<ScanNoise>
where
    F: Copy + Into<f64> + Send + Sync,
{
    let (m, p) = (profiles, points_per_profile);
    let n = m * p;
    if x.len() != n || z.len() != n {
        return Err(Error::input(format!(
            "x has {} values and z has {}; expected {m} x {p} = {n}",
            x.len(),
            z.len()
        )));
    }
    if group.len() != m {
        return Err(Error::input(format!(
            "group has {} values; expected one per profile ({m})",
            group.len()
        )));
    }
    if n_groups == 0 {
        return Err(Error::input(
            "n_groups = 0; expected at least one group of profiles",
        ));
    }
    if let Some(i) = group.iter().position(|&g| g as usize >= n_groups) {
        return Err(Error::input(format!(
            "group[{i}] = {}; expected 0..{n_groups}",
            group[i]
        )));
    }
    if !(quantum_mm.is_finite() && quantum_mm >= 0.0) {
        return Err(Error::input(format!(
            "quantum_mm = {quantum_mm}; expected a finite step >= 0 mm"
        )));
    }
    let quant_floor = quantum_mm / 12f64.sqrt();
    if n == 0 {
        return Err(Error::input(
            "the scan has no points; the noise cannot be measured",
        ));
    }
    // blocks of profiles, one accumulator each, merged in block order; the blocks do not depend
    // on the thread count, so neither do the float sums (the same scan, the same estimate)
    let rows = m.div_ceil(NOISE_BLOCKS).max(1);
    let blocks: Vec<(usize, usize)> = (0..m)
        .step_by(rows)
        .map(|s| (s, (s + rows).min(m)))
        .collect();

    // stage 1 and the first exclusion round only set thresholds: every stride-th profile of a
    // group, enough for about SAMPLE_POINTS points per group
    let mut count = vec![0usize; n_groups];
    let mut rank = vec![0usize; m];
    for (i, &g) in group.iter().enumerate() {
        rank[i] = count[g as usize];
        count[g as usize] += 1;
    }
    let stride: Vec<usize> = count.iter().map(|&c| (c * p / SAMPLE_POINTS).max(1)).collect();
    let sampled = |i: usize| rank[i] % stride[group[i] as usize] == 0;

    // stage 1: MAD scales per group
    let stage1: Vec<Vec<LogHists>> = blocks
        .par_iter()
        .map(|&(s, e)| {
            let mut hists = vec![LogHists::new(); n_groups];
            let mut sc = Scratch::new(p);
            for i in (s..e).filter(|&i| sampled(i)) {
                let r = i * p..(i + 1) * p;
                sc.load(&x[r.clone()], &z[r]);
                let h = &mut hists[group[i] as usize];
                for j in 0..p {
                    if !sc.rz[j].is_nan() {
                        h.z[log_bin(sc.rz[j].abs())] += 1;
                        h.x[log_bin(sc.rx[j].abs())] += 1;
                    }
                    if j + 1 < p && sc.valid[j] && sc.valid[j + 1] {
                        h.dx[log_bin((sc.x[j + 1] - sc.x[j]).abs())] += 1;
                    }
                }
            }
            hists
        })
        .collect();
    let mut log = vec![LogHists::new(); n_groups];
    for b in &stage1 {
        for (g, h) in b.iter().enumerate() {
            log[g].add(h);
        }
    }
    let mut all_log = LogHists::new();
    for h in &log {
        all_log.add(h);
    }
    let s0: Vec<(f64, f64)> = log
        .iter()
        .map(|h| {
            (
                MAD_TO_SIGMA * log_median(&h.z),
                MAD_TO_SIGMA * log_median(&h.x),
            )
        })
        .collect();

    // stages 2 and 3, then once more with the hot cut at K_HOT2 of the stage-3 scale (catches
    // steps of 10-14 sigma that the MAD's cut let through)
    let run_stage2 = |limits: &[(f64, f64)], steps: &[f64], subsample: bool| -> Vec<(LinHist, LinHist)> {
        let fresh = || -> Vec<(LinHist, LinHist)> {
            limits
                .iter()
                .map(|&(lz, lx)| (LinHist::new(lz), LinHist::new(lx)))
                .collect()
        };
        let parts: Vec<Vec<(LinHist, LinHist)>> = blocks
            .par_iter()
            .map(|&(s, e)| {
                let mut hists = fresh();
                let mut sc = Scratch::new(p);
                for i in (s..e).filter(|&i| !subsample || sampled(i)) {
                    let g = group[i] as usize;
                    let r = i * p..(i + 1) * p;
                    sc.load(&x[r.clone()], &z[r]);
                    let (hz, hx) = &mut hists[g];
                    push_clean(&mut sc, limits[g], steps[g], hz, hx);
                }
                hists
            })
            .collect();
        let mut lin = fresh();
        for b in &parts {
            for (g, (hz, hx)) in b.iter().enumerate() {
                lin[g].0.add(hz);
                lin[g].1.add(hx);
            }
        }
        lin
    };
    let limits: Vec<(f64, f64)> = s0
        .iter()
        .map(|&(sz, sx)| (K_HOT * sz, K_HOT * sx))
        .collect();
    let steps: Vec<f64> = s0.iter().map(|&(sz, _)| K_STEP * STEP_SD * sz).collect();
    let lin1 = run_stage2(&limits, &steps, true);
    let s1: Vec<(f64, f64)> = lin1
        .iter()
        .zip(&s0)
        .map(|((hz, hx), &(sz, sx))| (hz.trimmed_sigma(sz), hx.trimmed_sigma(sx)))
        .collect();
    let limits: Vec<(f64, f64)> = s1
        .iter()
        .map(|&(sz, sx)| (K_HOT2 * sz, K_HOT2 * sx))
        .collect();
    let steps: Vec<f64> = s1.iter().map(|&(sz, _)| K_STEP * STEP_SD * sz).collect();
    let lin = run_stage2(&limits, &steps, false);
    let s0 = s1;
    let estimate = |hz: &LinHist, hx: &LinHist, s0z: f64, s0x: f64, dx: &[u64]| {
        let measured = hz.trimmed_sigma(s0z);
        NoiseEstimate {
            depth_noise_mm: measured.max(quant_floor),
            depth_measured_mm: measured,
            lateral_jitter_mm: hx.trimmed_sigma(s0x),
            pitch_mm: log_median(dx),
            n_depth: hz.used() as usize,
            n_lateral: hx.used() as usize,
            excluded_fraction: if hz.total > 0 {
                hz.excluded as f64 / hz.total as f64
            } else {
                0.0
            },
        }
    };
    let per_group: Vec<Option<NoiseEstimate>> = (0..n_groups)
        .map(|g| {
            let (hz, hx) = &lin[g];
            (hz.total as usize >= MIN_WINDOWS && hz.used() as usize >= MIN_WINDOWS)
                .then(|| estimate(hz, hx, s0[g].0, s0[g].1, &log[g].dx))
        })
        .collect();
    // the whole scan: the groups' clean windows pooled, each trimmed against its own group's
    // scale (a station with more noise is not an outlier of the others)
    let total_windows: u64 = lin.iter().map(|(hz, _)| hz.total).sum();
    if (total_windows as usize) < MIN_WINDOWS {
        return Err(Error::input(format!(
            "the scan has {total_windows} windows of {WINDOW} consecutive valid points along its profiles; \
             at least {MIN_WINDOWS} are needed to measure its noise"
        )));
    }
    let scan = pooled(&lin, &s0, &all_log.dx, quant_floor);
    Ok(ScanNoise { scan, per_group })
}

/// Whole-scan estimate from the per-group stage-3 histograms: each group's trimmed variance
/// weighted by its windows (the pooled variance).
fn pooled(
    lin: &[(LinHist, LinHist)],
    s0: &[(f64, f64)],
    dx: &[u64],
    quant_floor: f64,
) -> NoiseEstimate {
    let (mut vz, mut nz, mut vx, mut nx, mut excl, mut tot) = (0.0, 0u64, 0.0, 0u64, 0u64, 0u64);
    for ((hz, hx), &(sz, sx)) in lin.iter().zip(s0) {
        let (uz, ux) = (hz.used(), hx.used());
        if uz > 0 {
            vz += hz.trimmed_sigma(sz).powi(2) * uz as f64;
            nz += uz;
        }
        if ux > 0 {
            vx += hx.trimmed_sigma(sx).powi(2) * ux as f64;
            nx += ux;
        }
        excl += hz.excluded;
        tot += hz.total;
    }
    let measured = if nz > 0 { (vz / nz as f64).sqrt() } else { 0.0 };
    NoiseEstimate {
        depth_noise_mm: measured.max(quant_floor),
        depth_measured_mm: measured,
        lateral_jitter_mm: if nx > 0 { (vx / nx as f64).sqrt() } else { 0.0 },
        pitch_mm: log_median(dx),
        n_depth: nz as usize,
        n_lateral: nx as usize,
        excluded_fraction: if tot > 0 {
            excl as f64 / tot as f64
        } else {
            0.0
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Standard normal samples (Box-Muller on a SplitMix64 stream).
    fn normals(n: usize, seed: u64) -> Vec<f64> {
        let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15).wrapping_add(1);
        let mut next = || {
            s = s.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = s;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
        };
        (0..n)
            .map(|_| {
                let (u, v) = (next().max(1e-300), next());
                (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
            })
            .collect()
    }

    /// Profiles across a circle of radius 25 with a 1.5 mm step, spikes and dropouts; depth
    /// noise `sz`, lateral jitter `sx`, quantised to `q`.
    fn scene(
        m: usize,
        p: usize,
        pitch: f64,
        sz: f64,
        sx: f64,
        q: f64,
        spikes: f64,
        seed: u64,
    ) -> (Vec<f64>, Vec<f64>) {
        let e = normals(4 * m * p, seed);
        let (mut x, mut z) = (vec![0.0; m * p], vec![0.0; m * p]);
        for i in 0..m {
            for j in 0..p {
                let k = i * p + j;
                let xv = (j as f64 - (p - 1) as f64 / 2.0) * pitch;
                let step = if j > p / 3 && j < p / 2 { 1.5 } else { 0.0 };
                let mut zv = 100.0
                    + (25.0f64 * 25.0 - (0.9 * xv).powi(2)).max(0.0).sqrt()
                    + step
                    + sz * e[k];
                let u = 0.5 * (1.0 + e[m * p + k].tanh());
                if u < spikes {
                    zv += 3.0 * e[2 * m * p + k].signum() * (1.0 + e[2 * m * p + k].abs());
                }
                if q > 0.0 {
                    zv = (zv / q).round() * q;
                }
                x[k] = xv + sx * e[3 * m * p + k];
                z[k] = zv;
                if u > 0.97 {
                    x[k] = f64::NAN;
                    z[k] = f64::NAN;
                }
            }
        }
        (x, z)
    }

    #[test]
    fn recovers_depth_noise_and_jitter_with_steps_spikes_and_quantisation() {
        let (m, p) = (200, 400);
        for &(sz, sx, q) in &[
            (0.005, 0.0, 0.0),
            (0.08, 0.02, 0.01),
            (0.2, 0.05, 0.01),
            (0.02, 0.0, 0.0005),
        ] {
            let (x, z) = scene(m, p, 0.1, sz, sx, q, 0.01, 7);
            let r = estimate_noise(&x, &z, m, p, &vec![0; m], 1, q).unwrap();
            let truth = (sz * sz + q * q / 12.0).sqrt();
            let rel = r.scan.depth_noise_mm / truth - 1.0;
            assert!(
                rel.abs() < 0.03,
                "sz {sz} q {q}: {} vs {truth}",
                r.scan.depth_noise_mm
            );
            if sx > 0.0 {
                let rel = r.scan.lateral_jitter_mm / sx - 1.0;
                assert!(rel.abs() < 0.03, "sx {sx}: {}", r.scan.lateral_jitter_mm);
            } else {
                assert!(
                    r.scan.lateral_jitter_mm < 1e-9,
                    "{}",
                    r.scan.lateral_jitter_mm
                );
            }
            assert!(
                (r.scan.pitch_mm / 0.1 - 1.0).abs() < 0.02 || sx > 0.0,
                "pitch {}",
                r.scan.pitch_mm
            );
            assert!(
                r.scan.excluded_fraction > 0.01,
                "spikes and steps must be excluded: {}",
                r.scan.excluded_fraction
            );
        }
    }

    #[test]
    fn a_flat_quantised_surface_reports_the_quantisation_floor() {
        let (m, p) = (50, 100);
        let x: Vec<f64> = (0..m * p).map(|k| (k % p) as f64 * 0.1).collect();
        let z = vec![10.0; m * p];
        let r = estimate_noise(&x, &z, m, p, &vec![0; m], 1, 0.01).unwrap();
        assert_eq!(r.scan.depth_measured_mm, 0.0);
        assert!((r.scan.depth_noise_mm - 0.01 / 12f64.sqrt()).abs() < 1e-15);
    }

    #[test]
    fn groups_get_their_own_noise() {
        let (m, p) = (200, 300);
        let (x, mut z) = scene(m, p, 0.1, 0.01, 0.0, 0.0, 0.0, 3);
        let (_, z2) = scene(m, p, 0.1, 0.05, 0.0, 0.0, 0.0, 4);
        let group: Vec<u32> = (0..m).map(|i| (i >= m / 2) as u32).collect();
        z[(m / 2) * p..].copy_from_slice(&z2[(m / 2) * p..]);
        let r = estimate_noise(&x, &z, m, p, &group, 3, 0.0).unwrap();
        let (e0, e1) = (r.per_group[0].unwrap(), r.per_group[1].unwrap());
        let (g0, g1) = (e0.depth_noise_mm, e1.depth_noise_mm);
        assert!(
            (g0 / 0.01 - 1.0).abs() < 0.04 && (g1 / 0.05 - 1.0).abs() < 0.04,
            "{g0} {g1}"
        );
        assert!(r.per_group[2].is_none());
        // the pooled variance, each group weighted by its windows
        let (n0, n1) = (e0.n_depth as f64, e1.n_depth as f64);
        let pooled = ((n0 * g0 * g0 + n1 * g1 * g1) / (n0 + n1)).sqrt();
        assert!(
            (r.scan.depth_noise_mm / pooled - 1.0).abs() < 1e-9,
            "{} {pooled}",
            r.scan.depth_noise_mm
        );
        assert_eq!(r.scan.n_depth, e0.n_depth + e1.n_depth);
    }

    #[test]
    fn checks_its_input() {
        let x = vec![0.0f64; 12];
        assert!(estimate_noise(&x, &x[..11], 2, 6, &[0, 0], 1, 0.0).is_err());
        assert!(estimate_noise(&x, &x, 2, 6, &[0, 1], 1, 0.0)
            .unwrap_err()
            .to_string()
            .contains("group[1]"));
        assert!(estimate_noise(&x, &x, 2, 6, &[0, 0], 1, f64::NAN)
            .unwrap_err()
            .to_string()
            .contains("quantum_mm"));
        let msg = estimate_noise(&x, &x, 2, 6, &[0, 0], 1, 0.0)
            .unwrap_err()
            .to_string();
        assert!(msg.contains("at least 200"), "{msg}");
        assert!((truncated_variance_factor(3.0) - 0.973_336_924).abs() < 1e-6);
    }
}
