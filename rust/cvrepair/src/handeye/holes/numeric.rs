//! Small numeric helpers that reproduce numpy's conventions (pairwise summation, `np.median`,
//! `np.quantile`'s linear method, `np.remainder`, `np.round`), so the detector's figures match
//! the Python reference it replaced to rounding.

/// numpy's pairwise summation (`np.add.reduce` on a contiguous float64 array).
pub(crate) fn pairwise_sum(a: &[f64]) -> f64 {
    let n = a.len();
    if n < 8 {
        let mut r = 0.0;
        for &x in a {
            r += x;
        }
        r
    } else if n <= 128 {
        let mut r = [a[0], a[1], a[2], a[3], a[4], a[5], a[6], a[7]];
        let mut i = 8;
        while i < n - (n % 8) {
            for k in 0..8 {
                r[k] += a[i + k];
            }
            i += 8;
        }
        let mut res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
        while i < n {
            res += a[i];
            i += 1;
        }
        res
    } else {
        let mut n2 = n / 2;
        n2 -= n2 % 8;
        pairwise_sum(&a[..n2]) + pairwise_sum(&a[n2..])
    }
}

/// `np.mean` of a float64 array (NaN when empty).
pub(crate) fn mean(a: &[f64]) -> f64 {
    pairwise_sum(a) / a.len() as f64
}

/// `np.median` (the mean of the two middle values for an even count; NaN when empty).
pub(crate) fn median(a: &[f64]) -> f64 {
    if a.is_empty() {
        return f64::NAN;
    }
    let mut v = a.to_vec();
    let n = v.len();
    let k = n / 2;
    let (_, hi, _) = v.select_nth_unstable_by(k, f64::total_cmp);
    let hi = *hi;
    if n % 2 == 1 {
        return hi;
    }
    let lo = v[..k].iter().copied().fold(f64::NEG_INFINITY, f64::max);
    (lo + hi) / 2.0
}

/// `np.quantile(a, q)` with the default linear method (numpy's `_lerp`).
pub(crate) fn quantile(a: &[f64], q: f64) -> f64 {
    let mut v = a.to_vec();
    let n = v.len();
    let virt = q * (n - 1) as f64;
    let k = virt.floor() as usize;
    let t = virt - k as f64;
    let (_, lo, rest) = v.select_nth_unstable_by(k, f64::total_cmp);
    let lo = *lo;
    let hi = if k + 1 < n { rest.iter().copied().fold(f64::INFINITY, f64::min) } else { lo };
    let d = hi - lo;
    if t >= 0.5 { hi - d * (1.0 - t) } else { lo + d * t }
}

/// `np.remainder(a, b)` (floor semantics: the result has the sign of `b`).
#[inline]
pub(crate) fn py_mod(a: f64, b: f64) -> f64 {
    let m = a % b;
    if m != 0.0 {
        if (b < 0.0) != (m < 0.0) { m + b } else { m }
    } else {
        0.0_f64.copysign(b)
    }
}

/// An angle difference wrapped into [-pi, pi) as `(a + pi) % (2 pi) - pi`, rad.
#[inline]
pub(crate) fn wrap(a: f64) -> f64 {
    use std::f64::consts::PI;
    py_mod(a + PI, 2.0 * PI) - PI
}

/// `np.round(x, 9)`.
#[inline]
pub(crate) fn round9(x: f64) -> f64 {
    (x * 1e9).round_ties_even() / 1e9
}

/// Python's `repr` of a float (`0.5`, `1.0`), for messages that quote a parameter.
pub(crate) fn py_float(x: f64) -> String {
    if x.is_finite() && x == x.trunc() && x.abs() < 1e16 { format!("{x:.1}") } else { format!("{x}") }
}

/// At most `most` of `pts`, evenly thinned as `pts[np.linspace(0, n - 1, most).astype(int)]`.
pub(crate) fn thin(pts: &[[f64; 2]], most: usize) -> Vec<[f64; 2]> {
    let n = pts.len();
    if n <= most {
        return pts.to_vec();
    }
    let step = (n - 1) as f64 / (most - 1) as f64;
    (0..most).map(|i| if i + 1 == most { pts[n - 1] } else { pts[(i as f64 * step) as usize] }).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numpy_conventions() {
        let a: Vec<f64> = (0..1000).map(|i| (i as f64 * 0.37).sin()).collect();
        let naive: f64 = a.iter().sum();
        assert!((pairwise_sum(&a) - naive).abs() < 1e-12);
        assert_eq!(median(&[3.0, 1.0, 2.0, 10.0]), 2.5);
        assert_eq!(quantile(&[0.0, 1.0, 2.0, 3.0, 4.0], 0.25), 1.0);
        assert!((quantile(&[0.0, 10.0], 0.001) - 0.01).abs() < 1e-15);
        assert_eq!(py_mod(-1.0, 3.0), 2.0);
        assert_eq!(py_float(1.0), "1.0");
        assert_eq!(py_float(0.05), "0.05");
        assert_eq!(thin(&[[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0], [4.0, 0.0]], 3), vec![[0.0, 0.0], [2.0, 0.0], [4.0, 0.0]]);
    }
}
