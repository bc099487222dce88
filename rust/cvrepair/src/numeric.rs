//! Small numeric helpers shared across stages (numpy's semantics where the Python
//! implementation used numpy).

use std::f64::consts::{PI, TAU};

/// numpy's median (the mean of the two middle values for an even count); NaN for no values.
pub(crate) fn median(values: &[f64]) -> f64 {
    median_in_place(&mut values.to_vec())
}

/// [`median`] without the copy: reorders `values` (linear-time selection, not a sort).
pub(crate) fn median_in_place(values: &mut [f64]) -> f64 {
    let n = values.len();
    if n == 0 {
        return f64::NAN;
    }
    let (lower, mid, _) = values.select_nth_unstable_by(n / 2, f64::total_cmp);
    let hi = *mid;
    if n % 2 == 1 {
        hi
    } else {
        0.5 * (lower.iter().copied().fold(f64::NEG_INFINITY, f64::max) + hi)
    }
}

/// An angle (rad) wrapped into `[-pi, pi)`.
pub(crate) fn wrap_pi(a: f64) -> f64 {
    (a + PI).rem_euclid(TAU) - PI
}

/// The largest `s` in `[0, cap]` with `rise(s) <= limit`, for a `rise` that grows with `s`:
/// `cap` itself when it qualifies, else 60 bisection steps (the bracket shrinks to
/// `cap * 2^-60`, below f64 resolution of any cap).
pub(crate) fn largest_within(rise: impl Fn(f64) -> f64, cap: f64, limit: f64) -> f64 {
    let (mut lo, mut hi) = (0.0, cap);
    if rise(hi) <= limit {
        return hi;
    }
    for _ in 0..60 {
        let mid = 0.5 * (lo + hi);
        if rise(mid) <= limit {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    lo
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn median_is_numpys() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&[4.0, 1.0, 3.0, 2.0]), 2.5);
        assert!(median(&[]).is_nan());
        let mut v = [5.0, -1.0, 7.0, 7.0, 2.0, 0.5];
        assert_eq!(median_in_place(&mut v), 3.5);
    }

    #[test]
    fn wrap_and_bisection() {
        assert!((wrap_pi(3.0 * PI / 2.0) + PI / 2.0).abs() < 1e-15);
        assert_eq!(wrap_pi(PI), -PI);
        // sqrt(s) <= 0.5 up to s = 0.25
        let s = largest_within(f64::sqrt, 1.0, 0.5);
        assert!((s - 0.25).abs() < 1e-15, "{s}");
        assert_eq!(largest_within(f64::sqrt, 0.1, 0.5), 0.1);
    }
}
