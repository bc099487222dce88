//! The sample steps of a line scan on the unwrapped surface of a turned part, and what follows
//! from them: the default grid cell and the PCA neighbourhood of the scan's normals.

use std::f64::consts::PI;

use rayon::prelude::*;
use serde::Serialize;

/// The sample steps of a line scan (mm), from the median displacement between consecutive
/// points of a profile and between the same point of consecutive profiles (same station).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Sampling {
    /// Extent along the azimuth phi (arc `r dphi`) of one cell of the sampling lattice: the sum of the
    /// two steps' arc components.
    pub step_phi_mm: f64,
    /// Extent along x of one lattice cell: the sum of the two steps' axial components.
    pub step_x_mm: f64,
    /// 3-D length of the step between consecutive points of a profile.
    pub step_index_mm: f64,
    /// 3-D length of the step between the same point of consecutive profiles.
    pub step_profile_mm: f64,
}

/// Median as numpy computes it (mean of the two middle values for an even count); 0 when empty.
/// Reorders `values`.
pub fn median(values: &mut [f64]) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    crate::numeric::median_in_place(values)
}

/// The sample steps of the scan `points` (part frame, axis +x, mm) with provenance `profile`,
/// `index` (in the profile) and `station` per point: any axis-aligned rectangle at least
/// `step_phi_mm` x `step_x_mm` holds a sample wherever it lies, so a grid cell no smaller
/// never has to be empty. Zero for a step that never occurs (one profile, one point per profile).
pub fn scan_sampling(points: &[[f64; 3]], profile: &[i32], index: &[i32], station: &[i32]) -> Sampling {
    let n = points.len();
    let polar = |k: usize| {
        let p = points[k];
        (p[2].atan2(p[1]), p[1].hypot(p[2]))
    };
    // (arc, axial, 3-D) medians over the consecutive pairs of `order` that `same` accepts
    let steps = |order: &[u32], same: &(dyn Fn(usize, usize) -> bool + Sync)| -> (f64, f64, f64) {
        let pairs: Vec<(u32, u32)> = order
            .par_windows(2)
            .filter(|w| same(w[0] as usize, w[1] as usize))
            .map(|w| (w[0], w[1]))
            .collect();
        if pairs.is_empty() {
            return (0.0, 0.0, 0.0);
        }
        let mut ds: Vec<f64> = pairs
            .par_iter()
            .map(|&(a, b)| {
                let ((ta, ra), (tb, rb)) = (polar(a as usize), polar(b as usize));
                (0.5 * (ra + rb) * ((tb - ta + PI).rem_euclid(2.0 * PI) - PI)).abs()
            })
            .collect();
        let s = median(&mut ds);
        for (v, &(a, b)) in ds.iter_mut().zip(&pairs) {
            *v = (points[b as usize][0] - points[a as usize][0]).abs();
        }
        let x = median(&mut ds);
        for (v, &(a, b)) in ds.iter_mut().zip(&pairs) {
            let (pa, pb) = (points[a as usize], points[b as usize]);
            *v = ((pb[0] - pa[0]).powi(2) + (pb[1] - pa[1]).powi(2) + (pb[2] - pa[2]).powi(2)).sqrt();
        }
        (s, x, median(&mut ds))
    };
    let mut order: Vec<u32> = (0..n as u32).collect();
    // A reconstructed scan arrives in (profile, index) order: then the first sort is a check and
    // the second a stable counting sort by (index, station), whose ties keep that profile order.
    let in_scan_order = (1..n).into_par_iter().all(|k| (profile[k - 1], index[k - 1]) < (profile[k], index[k]));
    if !in_scan_order {
        order.par_sort_unstable_by_key(|&k| (profile[k as usize], index[k as usize], k));
    }
    let (s1, x1, l1) = steps(&order, &|a, b| profile[a] == profile[b] && index[b] as i64 - index[a] as i64 == 1);
    match in_scan_order.then(|| counting_order(index, station)).flatten() {
        Some(o) => order = o,
        None => order.par_sort_unstable_by_key(|&k| (index[k as usize], station[k as usize], profile[k as usize], k)),
    }
    let (s2, x2, l2) = steps(&order, &|a, b| {
        index[a] == index[b] && station[a] == station[b] && profile[b] as i64 - profile[a] as i64 == 1
    });
    Sampling { step_phi_mm: s1 + s2, step_x_mm: x1 + x2, step_index_mm: l1, step_profile_mm: l2 }
}

/// Point indices in ascending `(index, station)`, ties in input order (a stable counting sort);
/// `None` when the keys span too wide a range for one (more buckets than four per point).
fn counting_order(index: &[i32], station: &[i32]) -> Option<Vec<u32>> {
    let n = index.len();
    let span = |v: &[i32]| v.iter().fold((i32::MAX, i32::MIN), |(lo, hi), &x| (lo.min(x), hi.max(x)));
    let ((i0, i1), (s0, s1)) = (span(index), span(station));
    if n == 0 {
        return Some(Vec::new());
    }
    let n_st = (s1 as i64 - s0 as i64 + 1) as usize;
    let buckets = (i1 as i64 - i0 as i64 + 1) as usize * n_st;
    if buckets > 4 * n + 1024 {
        return None;
    }
    let key = |k: usize| (index[k] - i0) as usize * n_st + (station[k] - s0) as usize;
    let mut starts = vec![0usize; buckets + 1];
    for k in 0..n {
        starts[key(k) + 1] += 1;
    }
    for b in 0..buckets {
        starts[b + 1] += starts[b];
    }
    let mut order = vec![0u32; n];
    for k in 0..n {
        let b = key(k);
        order[starts[b]] = k as u32;
        starts[b] += 1;
    }
    Some(order)
}

/// Default cell (mm) of the unwrapped deviation grid: twice the scan's point spacing
/// `spacing_mm` (median nearest-neighbour distance), so a cell holds about four samples, but
/// never finer than the sampling lattice's extent along either grid axis: with an anisotropic
/// scan (0.17 mm of arc between profiles, 1 mm between points) the nearest-neighbour spacing
/// follows the fine axis and a 2 x spacing cell would leave most cells empty along the coarse one.
pub fn grid_cell_from_sampling(spacing_mm: f64, sampling: &Sampling) -> f64 {
    (2.0 * spacing_mm).max(sampling.step_phi_mm).max(sampling.step_x_mm)
}

/// Neighbours for the scan's PCA normals so the neighbourhood spans about 1.5 steps of the
/// coarse sampling axis: a disc of radius 1.5 b holds pi (1.5 b)^2 / (a b) = 7 b / a samples on
/// an a x b lattice. With the default and a strongly anisotropic scan the neighbours lie on one
/// line and the normal is undetermined. At most 200.
pub fn pca_neighbours_for_sampling(sampling: &Sampling, default: usize) -> usize {
    let (a, b) = if sampling.step_index_mm <= sampling.step_profile_mm {
        (sampling.step_index_mm, sampling.step_profile_mm)
    } else {
        (sampling.step_profile_mm, sampling.step_index_mm)
    };
    if !(a > 0.0 && b > 0.0) {
        return default;
    }
    ((7.07 * b / a).ceil().max(default as f64).min(200.0)) as usize
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn median_is_numpys() {
        assert_eq!(median(&mut [3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&mut [4.0, 1.0, 3.0, 2.0]), 2.5);
        assert_eq!(median(&mut []), 0.0);
    }

    #[test]
    fn steps_of_a_regular_lattice() {
        // 200 profiles 0.01 rad apart on a radius-10 cylinder, 30 points 0.5 mm apart in each
        let (mut pts, mut prof, mut idx) = (Vec::new(), Vec::new(), Vec::new());
        for p in 0..200 {
            for i in 0..30 {
                let t = 0.01 * p as f64;
                pts.push([0.5 * i as f64, 10.0 * t.cos(), 10.0 * t.sin()]);
                prof.push(p);
                idx.push(i);
            }
        }
        let s = scan_sampling(&pts, &prof, &idx, &vec![0; pts.len()]);
        assert!((s.step_phi_mm - 0.1).abs() < 1e-9 && (s.step_x_mm - 0.5).abs() < 1e-12, "{s:?}");
        assert!((s.step_index_mm - 0.5).abs() < 1e-12 && (s.step_profile_mm - 0.1).abs() < 1e-4, "{s:?}");
        assert_eq!(grid_cell_from_sampling(0.1, &s), 0.5);
        assert_eq!(pca_neighbours_for_sampling(&s, 10), 36);
        // the same lattice out of scan order takes the sorting path and finds the same steps
        let n = pts.len();
        let perm: Vec<usize> = (0..n).map(|k| (k * 7919) % n).collect();
        let pick = |v: &[i32]| perm.iter().map(|&k| v[k]).collect::<Vec<i32>>();
        let shuffled: Vec<[f64; 3]> = perm.iter().map(|&k| pts[k]).collect();
        let t = scan_sampling(&shuffled, &pick(&prof), &pick(&idx), &vec![0; n]);
        assert_eq!(s, t);
    }
}
