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

/// `fold` over the indices `0..n` in parallel with a result that does not depend on the thread
/// count or the scheduling: fixed chunks of `chunk` indices are folded in index order on rayon's
/// pool, and the chunks' results are merged in chunk order. A rayon `fold`/`reduce` tree
/// follows work stealing, so float sums built with it differ in their last bits from run to run.
pub fn ordered_par_fold<A, Z, S, M>(n: usize, chunk: usize, zero: Z, step: S, merge: M) -> A
where
    A: Send,
    Z: Fn() -> A + Sync,
    S: Fn(A, usize) -> A + Sync,
    M: Fn(A, A) -> A,
{
    use rayon::prelude::*;
    let chunk = chunk.max(1);
    let parts: Vec<A> = (0..n.div_ceil(chunk))
        .into_par_iter()
        .map(|c| (c * chunk..((c + 1) * chunk).min(n)).fold(zero(), &step))
        .collect();
    parts.into_iter().fold(zero(), merge)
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

    #[test]
    fn ordered_par_fold_is_the_same_bits_on_any_thread_count() {
        let values: Vec<f64> = (0..100_000).map(|i| ((i as f64) * 0.7).sin() * 1e3 + 1e-3 * i as f64).collect();
        let sum = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            pool.install(|| ordered_par_fold(values.len(), 1000, || 0.0, |a, i| a + values[i], |a, b| a + b))
        };
        let chunked_in_order = values.chunks(1000).map(|c| c.iter().fold(0.0, |a, v| a + v)).fold(0.0, |a, b| a + b);
        for threads in [1, 2, 3, 7] {
            assert_eq!(sum(threads).to_bits(), chunked_in_order.to_bits(), "{threads} threads");
        }
        assert_eq!(ordered_par_fold(0, 10, || 0.0, |a: f64, _| a + 1.0, |a, b| a + b), 0.0);
    }
}
