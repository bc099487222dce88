//! The robot's under-cut model and its robust fit.
//!
//! `u = b + g (x - x_ref) + c A`: the depth (mm) the robot falls short of a command along its
//! tool axis, for a path segment at part-frame axial position `x` (mm) cutting a chip section
//! `A` (mm^2). `b` is the systematic offset (eye-to-hand and stage errors along the tool axis),
//! `g` its drift along the part (a small rotation error of the eye-to-hand transform: every line
//! is presented at the same place in the cell and runs along x), `c` the compliance per mm^2 of
//! chip.
//!
//! The fit is weighted least squares over the loop's per-segment samples, weights `sqrt(n)` for
//! a sample of `n` rescan points, with four rounds of Huber reweighting at 1.5 robust sigma.
//! `c` (`g`) is held at 0 when the chips (the positions) spread too little to tell it from `b`,
//! and `c` is never negative: a robot does not cut deeper for a bigger chip.

use nalgebra::{DMatrix, DVector};

use crate::error::{Error, Result};
use crate::numeric::median_in_place as median;

/// One per-segment sample: chip section (mm^2), axial position (mm), under-cut (mm), points.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct UndercutSample {
    /// Chip section the segment was predicted to cut, mm^2.
    pub chip_mm2: f64,
    /// Axial position of the segment's midpoint, part frame, mm.
    pub x_mm: f64,
    /// Measured under-cut (rescanned minus predicted radius, plus the compensation given), mm.
    pub undercut_mm: f64,
    /// Rescan points the segment shaped last.
    pub n_points: usize,
}

/// When the fit may use the compliance and drift terms.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct UndercutFitParams {
    /// Least spread of the chips (max - min) for `c` to be fitted, mm^2.
    pub min_spread_mm2: f64,
    /// Least spread of the positions for `g` to be fitted, mm.
    pub min_spread_x_mm: f64,
    /// Fit the drift `g` at all.
    pub drift: bool,
}

impl Default for UndercutFitParams {
    fn default() -> Self {
        UndercutFitParams { min_spread_mm2: 0.5, min_spread_x_mm: 10.0, drift: true }
    }
}

/// The fitted model (mm, mm per mm, mm per mm^2).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct UndercutModel {
    /// Systematic offset along the tool axis, mm.
    pub b_mm: f64,
    /// Drift of the offset along the part, mm per mm.
    pub g_per_mm: f64,
    /// Compliance, mm of under-cut per mm^2 of chip.
    pub c_mm_per_mm2: f64,
    /// The position the drift is measured from (the samples' weighted mean x), mm.
    pub x_ref_mm: f64,
    /// Samples fitted.
    pub n_samples: usize,
    /// Weighted RMS of the residuals, mm.
    pub rms_mm: f64,
    /// Axial span of the samples (the drift is not extrapolated beyond it), mm.
    pub x_span_mm: (f64, f64),
}

impl Default for UndercutModel {
    fn default() -> Self {
        UndercutModel {
            b_mm: 0.0,
            g_per_mm: 0.0,
            c_mm_per_mm2: 0.0,
            x_ref_mm: 0.0,
            n_samples: 0,
            rms_mm: 0.0,
            x_span_mm: (f64::NEG_INFINITY, f64::INFINITY),
        }
    }
}

impl UndercutModel {
    /// Predicted under-cut (mm) at chip `chip_mm2` and axial position `x_mm` (clamped to the
    /// samples' span for the drift).
    pub fn predict(&self, chip_mm2: f64, x_mm: f64) -> f64 {
        let x = x_mm.clamp(self.x_span_mm.0, self.x_span_mm.1);
        self.b_mm + self.g_per_mm * (x - self.x_ref_mm) + self.c_mm_per_mm2 * chip_mm2
    }
}

fn spread(v: &[f64]) -> f64 {
    v.iter().cloned().fold(f64::NEG_INFINITY, f64::max) - v.iter().cloned().fold(f64::INFINITY, f64::min)
}

/// Fit the under-cut model to `samples` (see the module docs). No samples give the zero model;
/// non-finite samples or a zero point count are refused.
pub fn fit_undercut(samples: &[UndercutSample], params: &UndercutFitParams) -> Result<UndercutModel> {
    if samples.is_empty() {
        return Ok(UndercutModel::default());
    }
    if let Some(k) = samples
        .iter()
        .position(|s| !(s.chip_mm2.is_finite() && s.x_mm.is_finite() && s.undercut_mm.is_finite()) || s.n_points == 0)
    {
        return Err(Error::input(format!(
            "under-cut fit: sample {k} is not finite or has no points ({:?}); expected finite chip, x and under-cut",
            samples[k]
        )));
    }
    let a: Vec<f64> = samples.iter().map(|s| s.chip_mm2).collect();
    let x: Vec<f64> = samples.iter().map(|s| s.x_mm).collect();
    let u: Vec<f64> = samples.iter().map(|s| s.undercut_mm).collect();
    let w: Vec<f64> = samples.iter().map(|s| (s.n_points as f64).sqrt()).collect();
    let w_sum: f64 = w.iter().sum();
    let x_ref = x.iter().zip(&w).map(|(x, w)| x * w).sum::<f64>() / w_sum;
    let use_c = spread(&a) >= params.min_spread_mm2 && samples.len() >= 4;
    let use_g = params.drift && spread(&x) >= params.min_spread_x_mm && samples.len() >= 4;
    let n = samples.len();
    let solve = |with_c: bool| -> (Vec<f64>, Vec<char>) {
        let mut names = vec!['b'];
        if use_g {
            names.push('g');
        }
        if with_c {
            names.push('c');
        }
        let design = DMatrix::from_fn(n, names.len(), |r, c| match names[c] {
            'b' => 1.0,
            'g' => x[r] - x_ref,
            _ => a[r],
        });
        let mut ww = w.clone();
        let mut coef = DVector::zeros(names.len());
        for _ in 0..4 {
            let sw: Vec<f64> = ww.iter().map(|v| v.sqrt()).collect();
            let xs = DMatrix::from_fn(n, names.len(), |r, c| design[(r, c)] * sw[r]);
            let us = DVector::from_fn(n, |r, _| u[r] * sw[r]);
            // Least squares through the SVD, as numpy's lstsq (the design may be rank-deficient
            // when every chip or position is the same).
            coef = xs.svd(true, true).solve(&us, 1e-12).unwrap_or_else(|_| DVector::zeros(names.len()));
            let res: Vec<f64> = (0..n).map(|r| u[r] - (design.row(r) * &coef)[0]).collect();
            let mut abs: Vec<f64> = res.iter().map(|v| v.abs()).collect();
            let k = 1.5 * (1.4826 * median(&mut abs) + 1e-6);
            ww = (0..n).map(|r| w[r] * if res[r].abs() <= k { 1.0 } else { k / res[r].abs().max(1e-12) }).collect();
        }
        (coef.iter().cloned().collect(), names)
    };
    let (mut coef, mut names) = solve(use_c);
    let get = |coef: &[f64], names: &[char], n: char| names.iter().position(|c| *c == n).map_or(0.0, |k| coef[k]);
    if get(&coef, &names, 'c') < 0.0 {
        (coef, names) = solve(false);
    }
    let x_span = (x.iter().cloned().fold(f64::INFINITY, f64::min), x.iter().cloned().fold(f64::NEG_INFINITY, f64::max));
    let mut model = UndercutModel {
        b_mm: get(&coef, &names, 'b'),
        g_per_mm: get(&coef, &names, 'g'),
        c_mm_per_mm2: get(&coef, &names, 'c'),
        x_ref_mm: x_ref,
        n_samples: n,
        rms_mm: 0.0,
        x_span_mm: x_span,
    };
    let ss: f64 = (0..n).map(|r| w[r] * (u[r] - model.predict(a[r], x[r])).powi(2)).sum();
    model.rms_mm = (ss / w_sum).sqrt();
    Ok(model)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recovers_offset_drift_and_compliance_through_an_outlier() {
        let (b, g, c) = (0.03, 0.0004, 0.05);
        let mut samples: Vec<UndercutSample> = (0..40)
            .map(|k| {
                let a = 0.2 + 0.05 * k as f64;
                let x = 10.0 + 1.5 * ((k * 7) % 40) as f64;
                UndercutSample { chip_mm2: a, x_mm: x, undercut_mm: b + g * (x - 40.0) + c * a, n_points: 20 }
            })
            .collect();
        samples[5].undercut_mm += 0.5;
        let m = fit_undercut(&samples, &UndercutFitParams::default()).unwrap();
        assert!((m.c_mm_per_mm2 - c).abs() < 1e-4, "{m:?}");
        assert!((m.g_per_mm - g).abs() < 1e-5, "{m:?}");
        assert!((m.predict(1.0, 40.0) - (b + c + g * 0.0)).abs() < 2e-4, "{m:?}");
    }

    #[test]
    fn compliance_is_never_negative_and_needs_spread() {
        let samples: Vec<UndercutSample> = (0..10)
            .map(|k| UndercutSample { chip_mm2: 0.1 * k as f64, x_mm: 30.0, undercut_mm: 0.05 - 0.02 * 0.1 * k as f64, n_points: 9 })
            .collect();
        let m = fit_undercut(&samples, &UndercutFitParams::default()).unwrap();
        assert_eq!(m.c_mm_per_mm2, 0.0);
        assert_eq!(m.g_per_mm, 0.0);
        let narrow: Vec<UndercutSample> = samples.iter().map(|s| UndercutSample { chip_mm2: 1.0 + 0.01 * s.chip_mm2, ..*s }).collect();
        assert_eq!(fit_undercut(&narrow, &UndercutFitParams::default()).unwrap().c_mm_per_mm2, 0.0);
        let bad = [UndercutSample { chip_mm2: f64::NAN, x_mm: 0.0, undercut_mm: 0.0, n_points: 1 }];
        assert!(fit_undercut(&bad, &UndercutFitParams::default()).is_err());
    }
}
