//! Defect figures that are not sums over cells: the peak height from a local quadratic, and
//! the angular range of a region across phi = 0.

use std::f64::consts::PI;

use nalgebra::{DMatrix, DVector, Matrix2, SymmetricEigen, Vector2};

/// Extreme (a magnitude, `sign` +1 for a bump, -1 for a dent) of the quadratic
/// `c0 + c1 s + c2 u + c3 s^2 + c4 s u + c5 u^2` fitted by least squares to the raw deviations
/// `dev` (mm) of the points within `radius` (mm) of `peak = (phi, x)` on the unwrapped
/// surface (`s = r (phi - phi_peak)` wrapped, `u = x - x_peak`).
///
/// Why a fit: a raw maximum is biased upward by the noise, a smoothed one downward. The value
/// is the stationary point when the quadratic is definite with the right sign there and the
/// point lies within the disc, else `c0`. With fewer than 12 points in the disc the raw extreme
/// is returned; with none, NaN.
pub fn peak_height(phi: &[f64], x: &[f64], dev: &[f64], r: f64, peak: (f64, f64), radius: f64, sign: f64) -> f64 {
    let band = radius * (1.0 + 1e-9);
    let mut rows: Vec<(f64, f64, f64)> = Vec::new();
    for k in 0..phi.len() {
        let u = x[k] - peak.1;
        if u.abs() > band {
            continue;
        }
        let s = r * ((phi[k] - peak.0 + PI).rem_euclid(2.0 * PI) - PI);
        if s * s + u * u <= radius * radius {
            rows.push((s, u, dev[k]));
        }
    }
    if rows.len() < 12 {
        return rows.iter().map(|row| sign * row.2).fold(f64::NAN, f64::max);
    }
    let m = rows.len();
    let a = DMatrix::from_fn(m, 6, |i, j| {
        let (s, u, _) = rows[i];
        [1.0, s, u, s * s, s * u, u * u][j]
    });
    let b = DVector::from_iterator(m, rows.iter().map(|row| row.2));
    // least squares as numpy.linalg.lstsq: SVD, singular values below eps * max(M, N) * s_max cut
    let svd = a.svd(true, true);
    let s_max = svd.singular_values.max();
    let c = match svd.solve(&b, f64::EPSILON * m.max(6) as f64 * s_max) {
        Ok(c) => c,
        Err(_) => return f64::NAN,
    };
    let h = Matrix2::new(2.0 * c[3], c[4], c[4], 2.0 * c[5]);
    let mut value = c[0];
    if let Some(inv) = h.try_inverse() {
        let st: Vector2<f64> = inv * -Vector2::new(c[1], c[2]);
        let definite = SymmetricEigen::new(-sign * h).eigenvalues.iter().all(|e| *e > 0.0);
        if definite && st.norm_squared() <= radius * radius {
            value = c[0] + c[1] * st[0] + c[2] * st[1] + c[3] * st[0] * st[0] + c[4] * st[0] * st[1] + c[5] * st[1] * st[1];
        }
    }
    sign * value
}

/// `[start, end]` rad (end may exceed 2 pi) of the shortest arc holding every angle of `phi`
/// (cell centres in `[0, 2 pi)`), widened by half a cell `dphi` each side: the complement of the
/// largest gap, so a region across phi = 0 gets a short range.
pub fn circular_range(phi: &[f64], dphi: f64) -> [f64; 2] {
    let mut t = phi.to_vec();
    t.sort_unstable_by(f64::total_cmp);
    t.dedup();
    let n = t.len();
    let mut k = 0;
    let mut widest = f64::NEG_INFINITY;
    for i in 0..n {
        let next = if i + 1 < n { t[i + 1] } else { t[0] + 2.0 * PI };
        if next - t[i] > widest {
            widest = next - t[i];
            k = i;
        }
    }
    let start = t[(k + 1) % n];
    let end = t[k] + if k + 1 < n { 2.0 * PI } else { 0.0 };
    [start - dphi / 2.0, end + dphi / 2.0]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quadratic_cap_height_is_recovered_exactly() {
        // h = 2 - 0.1 s^2 - 0.2 u^2 around (1.0 rad, 5 mm) on r = 10, sampled on a 0.2 mm lattice
        let (mut th, mut x, mut dev) = (Vec::new(), Vec::new(), Vec::new());
        for i in -20..=20 {
            for j in -20..=20 {
                let (s, u) = (0.2 * i as f64 + 0.03, 0.2 * j as f64 - 0.05);
                th.push(1.0 + s / 10.0);
                x.push(5.0 + u);
                dev.push(2.0 - 0.1 * s * s - 0.2 * u * u);
            }
        }
        let h = peak_height(&th, &x, &dev, 10.0, (1.0, 5.0), 2.0, 1.0);
        assert!((h - 2.0).abs() < 1e-10, "{h}");
        assert!(peak_height(&th, &x, &dev, 10.0, (4.0, 5.0), 0.1, 1.0).is_nan());
    }

    #[test]
    fn range_across_zero_is_short() {
        let d = 0.1;
        let r = circular_range(&[0.05, 6.25, 0.15], d);
        assert!((r[0] - (6.25 - 0.05)).abs() < 1e-12 && (r[1] - (0.15 + 2.0 * PI + 0.05)).abs() < 1e-12, "{r:?}");
        let r = circular_range(&[1.0, 1.1], d);
        assert!((r[0] - 0.95).abs() < 1e-12 && (r[1] - 1.15).abs() < 1e-12, "{r:?}");
    }
}
