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
///
/// A scan in (profile, index) order, as reconstruction writes it, is walked profile by profile
/// (each step pairs a point with its neighbour in the same or the next profile, found by a merge
/// of the two profiles' sorted indices): the same pairs, hence the same medians bit for bit, as
/// the sorting path any other order takes, without two passes of random access over the cloud.
pub fn scan_sampling(points: &[[f64; 3]], profile: &[i32], index: &[i32], station: &[i32]) -> Sampling {
    let n = points.len();
    if n < 2 {
        return Sampling { step_phi_mm: 0.0, step_x_mm: 0.0, step_index_mm: 0.0, step_profile_mm: 0.0 };
    }
    let in_scan_order = (1..n).into_par_iter().all(|k| (profile[k - 1], index[k - 1]) < (profile[k], index[k]));
    if in_scan_order {
        scan_order_sampling(points, profile, index, station)
    } else {
        sorted_sampling(points, profile, index, station)
    }
}

/// Arc `r dphi` about +x of the step from a point at polar `(ta, ra)` to one at `(tb, rb)`
/// (`polar` of each), mm.
fn arc(ta: f64, ra: f64, tb: f64, rb: f64) -> f64 {
    (0.5 * (ra + rb) * ((tb - ta + PI).rem_euclid(2.0 * PI) - PI)).abs()
}

/// 3-D length of the step from `pa` to `pb`, mm.
fn length(pa: &[f64; 3], pb: &[f64; 3]) -> f64 {
    ((pb[0] - pa[0]).powi(2) + (pb[1] - pa[1]).powi(2) + (pb[2] - pa[2]).powi(2)).sqrt()
}

/// `(atan2(z, y), hypot(y, z))`: azimuth about +x (rad) and distance from the axis (mm).
fn polar(p: &[f64; 3]) -> (f64, f64) {
    (p[2].atan2(p[1]), p[1].hypot(p[2]))
}

/// [`scan_sampling`] of a cloud in any order: sorts by (profile, index), then by
/// (index, station, profile), and takes the (arc, axial, 3-D) medians of the steps between
/// neighbours in each order. The reference of the scan-order path.
pub fn sorted_sampling(points: &[[f64; 3]], profile: &[i32], index: &[i32], station: &[i32]) -> Sampling {
    let n = points.len();
    let medians = |order: &[u32], same: &(dyn Fn(usize, usize) -> bool + Sync)| -> [f64; 3] {
        let pairs: Vec<(u32, u32)> =
            order.par_windows(2).filter(|w| same(w[0] as usize, w[1] as usize)).map(|w| (w[0], w[1])).collect();
        if pairs.is_empty() {
            return [0.0; 3];
        }
        let (pa, pb) = (|k: usize| &points[pairs[k].0 as usize], |k: usize| &points[pairs[k].1 as usize]);
        let mut ds: Vec<f64> = (0..pairs.len())
            .into_par_iter()
            .map(|k| {
                let ((ta, ra), (tb, rb)) = (polar(pa(k)), polar(pb(k)));
                arc(ta, ra, tb, rb)
            })
            .collect();
        let s = median(&mut ds);
        ds.par_iter_mut().enumerate().for_each(|(k, v)| *v = (pb(k)[0] - pa(k)[0]).abs());
        let x = median(&mut ds);
        ds.par_iter_mut().enumerate().for_each(|(k, v)| *v = length(pa(k), pb(k)));
        [s, x, median(&mut ds)]
    };
    let mut order: Vec<u32> = (0..n as u32).collect();
    order.par_sort_unstable_by_key(|&k| (profile[k as usize], index[k as usize], k));
    let [s1, x1, l1] = medians(&order, &|a, b| profile[a] == profile[b] && index[b] as i64 - index[a] as i64 == 1);
    order.par_sort_unstable_by_key(|&k| (index[k as usize], station[k as usize], profile[k as usize], k));
    let [s2, x2, l2] = medians(&order, &|a, b| {
        index[a] == index[b] && station[a] == station[b] && profile[b] as i64 - profile[a] as i64 == 1
    });
    Sampling { step_phi_mm: s1 + s2, step_x_mm: x1 + x2, step_index_mm: l1, step_profile_mm: l2 }
}

/// Profiles per task of [`scan_order_sampling`]: a task computes the polar coordinates of each
/// of its profiles once (and those of the next task's first profile again).
const PROFILES_PER_TASK: usize = 16;

/// No partner (see [`partners`]).
const NONE: u32 = u32::MAX;

/// [`scan_sampling`] of a cloud whose `(profile, index)` strictly increases: the profiles are
/// contiguous runs of increasing index, so the step along a profile pairs neighbours in memory
/// and the step across profiles pairs each point with the point of the same index (and station)
/// in the run of the next profile number, found by merging the two runs. Each point starts at
/// most one step of each kind, so a step is stored at its start point, in two arrays of one
/// value per point (no list of pairs, no sorted copy).
fn scan_order_sampling(points: &[[f64; 3]], profile: &[i32], index: &[i32], station: &[i32]) -> Sampling {
    let n = points.len();
    // run r spans points runs[r]..runs[r + 1]
    let mut runs: Vec<usize> = (1..n).into_par_iter().filter(|&k| profile[k] != profile[k - 1]).collect();
    runs.insert(0, 0);
    runs.push(n);
    // the two kinds side by side: each ends in three serial selections
    let ([s1, x1, l1], [s2, x2, l2]) = rayon::join(
        || step_medians(points, partners(points, profile, index, station, &runs, false)),
        || step_medians(points, partners(points, profile, index, station, &runs, true)),
    );
    Sampling { step_phi_mm: s1 + s2, step_x_mm: x1 + x2, step_index_mm: l1, step_profile_mm: l2 }
}

/// For each point `a` of a scan in (profile, index) order with profile runs `runs`, the point
/// `b` its step ends at (`NONE` when it starts none) and the step's arc: along its profile
/// (`across` false: the next point, when its index is one more) or across profiles (`across`
/// true: the point of the same index and station in the next profile number).
fn partners(
    points: &[[f64; 3]],
    profile: &[i32],
    index: &[i32],
    station: &[i32],
    runs: &[usize],
    across: bool,
) -> (Vec<u32>, Vec<f64>) {
    let n = points.len();
    let n_runs = runs.len() - 1;
    let mut partner = vec![NONE; n];
    let mut arcs = vec![0.0f64; n];
    let mut tasks = Vec::new();
    let (mut p_rest, mut a_rest) = (&mut partner[..], &mut arcs[..]);
    for r0 in (0..n_runs).step_by(PROFILES_PER_TASK) {
        let r1 = (r0 + PROFILES_PER_TASK).min(n_runs);
        let (p, pr) = std::mem::take(&mut p_rest).split_at_mut(runs[r1] - runs[r0]);
        let (a, ar) = std::mem::take(&mut a_rest).split_at_mut(runs[r1] - runs[r0]);
        (p_rest, a_rest) = (pr, ar);
        tasks.push((r0, r1, p, a));
    }
    let polar_of = |r: usize| points[runs[r]..runs[r + 1]].iter().map(polar).collect::<Vec<_>>();
    tasks.into_par_iter().for_each(|(r0, r1, partner, arcs)| {
        let base = runs[r0];
        let mut here = polar_of(r0);
        for r in r0..r1 {
            let (lo, hi) = (runs[r], runs[r + 1]);
            if !across {
                for k in lo..hi - 1 {
                    if index[k + 1] as i64 - index[k] as i64 == 1 {
                        let ((ta, ra), (tb, rb)) = (here[k - lo], here[k + 1 - lo]);
                        partner[k - base] = k as u32 + 1;
                        arcs[k - base] = arc(ta, ra, tb, rb);
                    }
                }
                if r + 1 < r1 {
                    here = polar_of(r + 1);
                }
                continue;
            }
            if r + 1 == n_runs {
                break;
            }
            let next = polar_of(r + 1);
            let (nlo, nhi) = (runs[r + 1], runs[r + 2]);
            if profile[nlo] as i64 - profile[lo] as i64 == 1 {
                let (mut a, mut b) = (lo, nlo);
                while a < hi && b < nhi {
                    match index[a].cmp(&index[b]) {
                        std::cmp::Ordering::Less => a += 1,
                        std::cmp::Ordering::Greater => b += 1,
                        std::cmp::Ordering::Equal => {
                            if station[a] == station[b] {
                                let ((ta, ra), (tb, rb)) = (here[a - lo], next[b - nlo]);
                                partner[a - base] = b as u32;
                                arcs[a - base] = arc(ta, ra, tb, rb);
                            }
                            a += 1;
                            b += 1;
                        }
                    }
                }
            }
            here = next;
        }
    });
    (partner, arcs)
}

/// (arc, axial, 3-D) medians of the steps [`partners`] found (zeros when there are none): the
/// arcs are compacted in place, then the array is refilled with each other component.
fn step_medians(points: &[[f64; 3]], (partner, mut ds): (Vec<u32>, Vec<f64>)) -> [f64; 3] {
    let mut w = 0;
    for a in 0..partner.len() {
        if partner[a] != NONE {
            ds[w] = ds[a];
            w += 1;
        }
    }
    if w == 0 {
        return [0.0; 3];
    }
    ds.truncate(w);
    let s = median(&mut ds);
    let refill = |ds: &mut [f64], value: &dyn Fn(&[f64; 3], &[f64; 3]) -> f64| {
        let mut w = 0;
        for (a, &b) in partner.iter().enumerate() {
            if b != NONE {
                ds[w] = value(&points[a], &points[b as usize]);
                w += 1;
            }
        }
    };
    refill(&mut ds, &|pa, pb| (pb[0] - pa[0]).abs());
    let x = median(&mut ds);
    refill(&mut ds, &length);
    [s, x, median(&mut ds)]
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
    #[test]
    fn scan_order_walk_equals_the_sorted_reference_bit_for_bit() {
        // a jittered lattice in scan order with dropped points, a missing profile, profiles
        // with no pairs, two stations (changing along profiles and between them) and an even
        // pair count somewhere: the walk must find exactly the sorting path's pairs
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let mut next = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        let (mut pts, mut prof, mut idx, mut sta) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for p in 0..300 {
            if p == 117 {
                continue;
            }
            for i in 0..40 {
                if next() < 0.15 || (p == 200 && i % 2 == 1) {
                    continue;
                }
                let t = 0.021 * p as f64 + 0.002 * next();
                let r = 10.0 + 0.01 * next();
                pts.push([0.5 * i as f64 + 0.03 * next(), r * t.cos(), r * t.sin()]);
                prof.push(p);
                idx.push(i);
                sta.push(((p / 50) + (i > 25) as i32) % 2);
            }
        }
        let fast = scan_sampling(&pts, &prof, &idx, &sta);
        let reference = sorted_sampling(&pts, &prof, &idx, &sta);
        assert_eq!(fast, reference);
        assert!(fast.step_profile_mm > 0.0 && fast.step_index_mm > 0.0, "{fast:?}");
        // a prefix ending mid-profile, a single profile and two points
        for m in [1000, 25, 2] {
            let f = scan_sampling(&pts[..m], &prof[..m], &idx[..m], &sta[..m]);
            assert_eq!(f, sorted_sampling(&pts[..m], &prof[..m], &idx[..m], &sta[..m]), "first {m} points");
        }
        assert_eq!(scan_sampling(&pts[..1], &prof[..1], &idx[..1], &sta[..1]).step_x_mm, 0.0);
    }
}
