//! Segmentation of the signed deviation of a turned part into defects on its unwrapped
//! (phi, x) grid ([`CylGrid`]), and the defects' figures. The grid primitives (binning, smoothing,
//! components, dilation, plane heights) are [`crate::segment`]'s; this module holds the method
//! (thresholds, hysteresis, fringe, figures, the false-feature and plane-fit guards).

use std::f64::consts::PI;

use rayon::prelude::*;

use super::figures::{circular_range, peak_height};
use super::params::{IdentifyParams, DEFAULT_MIN_AREA_MM2, MAX_FALLBACK_FRACTION, MIN_AREA_CELLS};
use super::result::{Defect, DeviationMap, SegmentThresholds, Segmentation, Suppressed};
use super::sampling::median;
use super::IdentifyError;
use crate::knn::KdTree;
use crate::grid::CylGrid;
use crate::segment::{components, dilate, smooth_on, UnwrappedMap};

/// The points of a cloud that lie on the lateral surface of the turned CAD part, by their
/// closest CAD point: `index` into the cloud, that point's azimuth `phi` (rad, `[0, 2 pi)`),
/// `x` (mm) and radius `r` (mm), and the point's signed deviation `dev` (mm).
#[derive(Debug, Clone, Default)]
pub struct LateralSamples {
    /// Index of each sample in the cloud.
    pub index: Vec<u32>,
    /// Azimuth of the closest CAD point about +x_P, rad in `[0, 2 pi)`.
    pub phi: Vec<f64>,
    /// Axial position of the closest CAD point, mm.
    pub x: Vec<f64>,
    /// Distance of the closest CAD point from the axis, mm.
    pub r: Vec<f64>,
    /// Signed deviation of the point, mm.
    pub dev: Vec<f64>,
}

impl LateralSamples {
    /// Room for `n` samples.
    pub fn with_capacity(n: usize) -> Self {
        LateralSamples {
            index: Vec::with_capacity(n),
            phi: Vec::with_capacity(n),
            x: Vec::with_capacity(n),
            r: Vec::with_capacity(n),
            dev: Vec::with_capacity(n),
        }
    }

    /// Add cloud point `index` with deviation `dev` (mm) whose closest CAD point is `closest`
    /// (part frame, mm).
    pub fn push(&mut self, index: u32, closest: [f64; 3], dev: f64) {
        let [phi, x, r] = unwrap(closest);
        self.index.push(index);
        self.phi.push(phi);
        self.x.push(x);
        self.r.push(r);
        self.dev.push(dev);
    }

    /// Number of samples.
    pub fn len(&self) -> usize {
        self.index.len()
    }

    /// Whether there is none.
    pub fn is_empty(&self) -> bool {
        self.index.is_empty()
    }
}

/// `(phi, x, r)` of a closest CAD point (part frame, mm): azimuth about +x_P in `[0, 2 pi)`
/// rad, axial position and distance from the axis, mm.
#[inline]
pub fn unwrap(closest: [f64; 3]) -> [f64; 3] {
    [closest[2].atan2(closest[1]).rem_euclid(2.0 * PI), closest[0], closest[1].hypot(closest[2])]
}

/// Where [`segment_samples`] reads the lateral samples: slots `0..slots()`, each holding one
/// sample (a cloud point on the lateral surface) or none. Read in parallel, several times.
pub trait LateralSource: Sync {
    /// Number of slots.
    fn slots(&self) -> usize;
    /// The cloud index of the sample in slot `k`; `None` for an empty slot.
    fn index(&self, k: usize) -> Option<u32>;
    /// `(phi, x, r)` ([`unwrap`]) of the closest CAD point of the sample in slot `k` (a full slot).
    fn unwrapped(&self, k: usize) -> [f64; 3];
    /// Signed deviation (mm) of the sample in slot `k` (a full slot).
    fn dev(&self, k: usize) -> f64;
}

impl LateralSource for LateralSamples {
    fn slots(&self) -> usize {
        self.index.len()
    }
    fn index(&self, k: usize) -> Option<u32> {
        Some(self.index[k])
    }
    fn unwrapped(&self, k: usize) -> [f64; 3] {
        [self.phi[k], self.x[k], self.r[k]]
    }
    fn dev(&self, k: usize) -> f64 {
        self.dev[k]
    }
}

/// The stage's lateral samples, 4 bytes per cloud point: slot `i` is cloud point `i`, holding
/// the triangle of its closest CAD point when that point is on the lateral surface (and its sign
/// reliable), [`NOT_LATERAL`] otherwise. The closest point is recomputed from its triangle when
/// needed, bit for bit what the signed distance found ([`crate::sdf::closest_on_triangle`]),
/// instead of keeping 36 bytes per point through the segmentation.
#[derive(Debug)]
pub struct ClosestTriangles<'a> {
    /// The CAD mesh (part frame P, mm).
    pub mesh: &'a crate::mesh::Mesh,
    /// The registered cloud (P, mm).
    pub points: &'a [[f64; 3]],
    /// Signed deviation of every point, mm.
    pub deviation: &'a [f64],
    /// Per point: the triangle holding its closest CAD point, or [`NOT_LATERAL`].
    pub triangle: Vec<u32>,
}

/// The [`ClosestTriangles`] slot of a point that is not a lateral sample.
pub const NOT_LATERAL: u32 = u32::MAX;

impl LateralSource for ClosestTriangles<'_> {
    fn slots(&self) -> usize {
        self.triangle.len()
    }
    fn index(&self, k: usize) -> Option<u32> {
        (self.triangle[k] != NOT_LATERAL).then_some(k as u32)
    }
    fn unwrapped(&self, k: usize) -> [f64; 3] {
        unwrap(crate::sdf::closest_on_triangle(self.mesh, self.triangle[k], &self.points[k]))
    }
    fn dev(&self, k: usize) -> f64 {
        self.deviation[k]
    }
}

/// The least number of lateral points the segmentation works with.
pub const MIN_LATERAL_POINTS: usize = 10;

/// Segment the deviation of a turned part (axis +x of the part frame P) into defects.
///
/// `points` is the registered cloud (P, mm; for the defects' boxes and the sharp-edge test),
/// `lateral` its points on the lateral surface, `n_usable` the points with a reliable sign
/// (for the record), `spacing` the scan's nearest-neighbour spacing (mm), `cell_mm` the grid
/// cell when `params.grid_mm` is not given (else `2 spacing`), `sharp_edges` points along the
/// CAD's sharp edges (P, mm). See the [module docs of the stage](super) for the method.
pub fn segment_turned(
    points: &[[f64; 3]],
    lateral: LateralSamples,
    n_usable: usize,
    params: &IdentifyParams,
    spacing: f64,
    cell_mm: Option<f64>,
    sharp_edges: &[[f64; 3]],
) -> Result<Segmentation, IdentifyError> {
    let n = lateral.len();
    if lateral.phi.len() != n || lateral.x.len() != n || lateral.r.len() != n || lateral.dev.len() != n {
        return Err(crate::Error::input(format!(
            "unwrapped map: phi has {} values, x {}, dev {}, r {}; expected one of each per point",
            lateral.phi.len(),
            lateral.x.len(),
            lateral.dev.len(),
            lateral.r.len()
        ))
        .into());
    }
    if n >= MIN_LATERAL_POINTS {
        for (name, v) in [("phi", &lateral.phi[..]), ("x", &lateral.x[..]), ("dev", &lateral.dev[..]), ("r", &lateral.r[..])] {
            crate::error::ensure_finite(v, name)?;
        }
        if let Some(k) = lateral.phi.iter().position(|t| !(*t >= 0.0 && *t <= 2.0 * PI)) {
            return Err(crate::Error::input(format!("unwrapped map: phi[{k}] = {} rad; expected 0 <= phi < 2 pi", lateral.phi[k])).into());
        }
    }
    let x_range = lateral.x.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &v| (lo.min(v), hi.max(v)));
    let radii = lateral.r.clone();
    segment_samples(points, &lateral, radii, x_range, n_usable, params, spacing, cell_mm, sharp_edges)
}

/// [`segment_turned`] on lateral samples read from `src`, with their radii `radii` (any order,
/// consumed by the median) and the `(min, max)` of their `x` given: the stage keeps 4 bytes per
/// point through the segmentation ([`ClosestTriangles`]) and recomputes a sample's unwrapped
/// coordinates where they are needed: once to bin every sample, then only in the few cells
/// around each candidate region. The figures equal [`segment_turned`]'s on the same samples up
/// to the order of floating-point sums (samples are binned in slot order).
#[allow(clippy::too_many_arguments)]
pub fn segment_samples<S: LateralSource>(
    points: &[[f64; 3]],
    src: &S,
    mut radii: Vec<f64>,
    x_range: (f64, f64),
    n_usable: usize,
    params: &IdentifyParams,
    spacing: f64,
    cell_mm: Option<f64>,
    sharp_edges: &[[f64; 3]],
) -> Result<Segmentation, IdentifyError> {
    let slots = src.slots();
    let n_lat = radii.len();
    if n_lat < MIN_LATERAL_POINTS {
        return Err(IdentifyError::TooFewLateralPoints { n_lateral: n_lat, min_points: MIN_LATERAL_POINTS, lateral_normal_max: params.lateral_normal_max });
    }
    if let Some(bad) = (0..slots).into_par_iter().filter_map(|k| src.index(k)).find_any(|&i| i as usize >= points.len()) {
        return Err(crate::Error::input(format!("lateral sample index {bad} outside the {} points", points.len())).into());
    }
    if n_lat > u32::MAX as usize || slots > u32::MAX as usize {
        return Err(crate::Error::input(format!("unwrapped map: {n_lat} points; at most 2^32")).into());
    }
    let cell = params.grid_mm.or(cell_mm).unwrap_or(2.0 * spacing);
    let r_ref = median(&mut radii);
    drop(radii);
    let n_phi = ((2.0 * PI * r_ref / cell).ceil() as usize).max(8);
    let dphi = 2.0 * PI / n_phi as f64;
    let (x0, x1) = x_range;
    let n_x = (((x1 - x0) / cell).ceil() as usize).max(1);
    let dx = if x1 > x0 { (x1 - x0) / n_x as f64 } else { cell };
    let grid = CylGrid::full_turn_cells(n_phi, x0, dx, n_x);
    if grid.len() > u32::MAX as usize {
        return Err(crate::Error::input(format!("unwrapped map: {} cells; at most 2^32", grid.len())).into());
    }
    let phi_c: Vec<f64> = (0..n_phi).map(|j| grid.phi(j)).collect();
    let x_c: Vec<f64> = (0..n_x).map(|i| grid.x(i)).collect();
    let sigma_pt = match params.noise_mm {
        Some(v) => v,
        None => {
            let mut d: Vec<f64> = (0..slots).into_par_iter().filter(|&k| src.index(k).is_some()).map(|k| src.dev(k)).collect();
            let m = median(&mut d);
            d.par_iter_mut().for_each(|v| *v = (*v - m).abs());
            1.4826 * median(&mut d)
        }
    };
    // Every sample's cell (NO_CELL for an empty slot), then the per-cell sums in slot order.
    const NO_CELL: u32 = u32::MAX;
    let nc = grid.len();
    let (point_cell, radius_of): (Vec<u32>, Vec<f64>) = (0..slots)
        .into_par_iter()
        .map(|k| match src.index(k) {
            Some(_) => {
                let [phi, x, r] = src.unwrapped(k);
                (grid.cell_containing(phi, x) as u32, r)
            }
            None => (NO_CELL, 0.0),
        })
        .unzip();
    let mut count_v = vec![0.0; nc];
    let mut sum_dev = vec![0.0; nc];
    let mut sum_r = vec![0.0; nc];
    for (k, (&c, &r)) in point_cell.iter().zip(&radius_of).enumerate() {
        if c != NO_CELL {
            let c = c as usize;
            count_v[c] += 1.0;
            sum_dev[c] += src.dev(k);
            sum_r[c] += r;
        }
    }
    drop(radius_of);
    // The samples of the cells in `mask`, binned on the grid (their raw coordinates for the
    // local plane fits and the peak fit).
    let local_map = |mask: &[bool]| -> crate::Result<UnwrappedMap> {
        let keep: Vec<usize> = (0..slots).into_par_iter().filter(|&k| point_cell[k] != NO_CELL && mask[point_cell[k] as usize]).collect();
        let u: Vec<[f64; 3]> = keep.par_iter().map(|&k| src.unwrapped(k)).collect();
        let dev: Vec<f64> = keep.iter().map(|&k| src.dev(k)).collect();
        let r: Vec<f64> = u.iter().map(|v| v[2]).collect();
        UnwrappedMap::from_parts(grid, u.iter().map(|v| v[0]).collect(), u.iter().map(|v| v[1]).collect(), dev, &r)
    };
    let sample_index = |k: usize| src.index(k).unwrap_or(0);
    let nc = grid.len();
    let count = &count_v;
    let has: Vec<bool> = count.iter().map(|c| *c > 0.0).collect();
    let mean_dev: Vec<f64> = (0..nc).map(|c| if has[c] { sum_dev[c] / count[c] } else { f64::NAN }).collect();
    let radius: Vec<f64> = (0..nc).map(|c| if has[c] { sum_r[c] / count[c] } else { r_ref }).collect();
    drop(sum_r);
    let wsum = smooth_on(&grid, count, params.smoothing_cells)?;
    let mut smoothed = smooth_on(&grid, &sum_dev, params.smoothing_cells)?;
    drop(sum_dev);
    let covered_floor = 0.05 * median(&mut (0..nc).filter(|&c| has[c]).map(|c| wsum[c]).collect::<Vec<f64>>());
    let covered: Vec<bool> = wsum.iter().map(|w| *w > covered_floor).collect();
    smoothed.par_iter_mut().zip(wsum.par_iter()).zip(covered.par_iter()).for_each(|((s, &w), &cov)| {
        *s = if w > 1e-9 && cov { *s / w.max(1e-12) } else { 0.0 };
    });
    drop(wsum);
    let sigma_map = {
        let mut v: Vec<f64> = (0..nc).filter(|&c| has[c]).map(|c| smoothed[c]).collect();
        let m = median(&mut v);
        v.iter_mut().for_each(|s| *s = (*s - m).abs());
        (1.4826 * median(&mut v)).max(1e-9)
    };
    let (seed_t, grow_t) = (params.k_sigma * sigma_map, params.grow_k_sigma * sigma_map);
    let min_area = match params.min_area_mm2 {
        Some(v) => v,
        None => DEFAULT_MIN_AREA_MM2.max(MIN_AREA_CELLS * r_ref * dphi * dx),
    };
    // A cell carries a local plane when its 3 x 3 neighbourhood holds at least 4 points spread
    // over at least two rows (phi) and two columns (x) of cells.
    let no_plane = |c: usize| -> bool {
        let (i, j) = (c / n_x, c % n_x);
        let (mut total, mut rows, mut cols) = (0.0, 0usize, [false; 3]);
        for di in [n_phi - 1, 0, 1] {
            let a = (i + di) % n_phi;
            let mut row_any = false;
            for (m, dj) in [-1i64, 0, 1].into_iter().enumerate() {
                let b = j as i64 + dj;
                if b < 0 || b >= n_x as i64 {
                    continue;
                }
                let k = count[a * n_x + b as usize];
                total += k;
                if k > 0.0 {
                    row_any = true;
                    cols[m] = true;
                }
            }
            rows += row_any as usize;
        }
        total < 4.0 || rows < 2 || cols.iter().filter(|c| **c).count() < 2
    };
    let margin = params.sharp_edge_margin_mm.unwrap_or(3.0 * cell);
    let edge_tree = if sharp_edges.is_empty() { None } else { Some(KdTree::new(sharp_edges)?) };
    let near_edge_fraction = |core: &[bool]| -> f64 {
        // Only the core points of candidate regions are looked up: querying every lateral point
        // would cost more than the rest of the segmentation together.
        let Some(tree) = &edge_tree else { return 0.0 };
        let (n, near) = point_cell
            .par_iter()
            .enumerate()
            .filter(|(_, c)| **c != NO_CELL && core[**c as usize])
            .map(|(k, _)| (1usize, !tree.within(&points[sample_index(k) as usize], margin).is_empty() as usize))
            .reduce(|| (0, 0), |a, b| (a.0 + b.0, a.1 + b.1));
        if n == 0 {
            0.0
        } else {
            near as f64 / n as f64
        }
    };
    let mut label = vec![0i32; nc];
    let mut taken = vec![false; nc];
    let mut defects: Vec<Defect> = Vec::new();
    let mut members: Vec<Vec<u32>> = Vec::new();
    let mut suppressed: Vec<Suppressed> = Vec::new();
    let mut worst_fallback: f64 = 0.0;
    let cell_area = dphi * dx;
    // The raw samples the plane fits (3 x 3 neighbourhood of each cell of a dilated region) and
    // the peak fits (a disc of at most max(peak_fit_radius_mm, cell) about a region cell) can
    // see, for every seeded region of either sign: one box of rows x columns per region,
    // widened by the dilation, one ring and the largest peak disc (rows at the smallest cell
    // radius). Binned once, so the segmentation holds no per-sample coordinates elsewhere.
    let local = {
        let fit_r_max = params.peak_fit_radius_mm.max(cell) * (1.0 + 1e-9);
        let r_min = radius.iter().cloned().fold(f64::INFINITY, f64::min);
        let ring = params.dilate_cells + 1;
        let ext_rows = if r_min > 0.0 { (fit_r_max / (r_min * dphi)).ceil() as usize + 1 + ring } else { n_phi };
        let ext_cols = (fit_r_max / dx).ceil() as usize + 1 + ring;
        let mut mask = vec![false; nc];
        for sign in [1.0f64, -1.0] {
            let grow: Vec<bool> = smoothed.iter().map(|s| sign * s > grow_t).collect();
            for comp in components(&grow, n_phi, n_x)? {
                if !comp.iter().any(|&c| sign * smoothed[c] > seed_t) {
                    continue;
                }
                let mut rows = vec![false; n_phi];
                let (mut j0, mut j1) = (usize::MAX, 0usize);
                for &c in &comp {
                    let (i, j) = (c / n_x, c % n_x);
                    j0 = j0.min(j);
                    j1 = j1.max(j);
                    for d in 0..=2 * ext_rows.min(n_phi) {
                        rows[(i + n_phi * (ext_rows / n_phi + 1) + d - ext_rows.min(n_phi)) % n_phi] = true;
                    }
                }
                let (j0, j1) = (j0.saturating_sub(ext_cols), (j1 + ext_cols).min(n_x - 1));
                for (i, _) in rows.iter().enumerate().filter(|(_, r)| **r) {
                    mask[i * n_x + j0..=i * n_x + j1].iter_mut().for_each(|m| *m = true);
                }
            }
        }
        local_map(&mask)?
    };
    for (kind, sign) in [("excess", 1.0f64), ("missing", -1.0f64)] {
        let grow: Vec<bool> = smoothed.iter().map(|s| sign * s > grow_t).collect();
        let opposite: Vec<bool> = smoothed.iter().map(|s| -sign * s > grow_t).collect();
        for comp in components(&grow, n_phi, n_x)? {
            if !comp.iter().any(|&c| sign * smoothed[c] > seed_t) {
                continue;
            }
            let mut core = vec![false; nc];
            for &c in &comp {
                core[c] = true;
            }
            let core_area: f64 = (0..nc).filter(|&c| core[c]).map(|c| radius[c] * cell_area).sum();
            let free: Vec<bool> = (0..nc).map(|c| !taken[c] && !opposite[c]).collect();
            let region = dilate(&core, &free, n_phi, n_x, params.dilate_cells)?;
            let cells: Vec<usize> = (0..nc).filter(|&c| region[c]).collect();
            let pts_idx: Vec<u32> = {
                let mut v: Vec<u32> = point_cell
                    .par_iter()
                    .enumerate()
                    .filter(|(_, c)| **c != NO_CELL && region[**c as usize])
                    .map(|(k, _)| sample_index(k))
                    .collect();
                v.par_sort_unstable();
                v
            };
            let fallback = |c: usize| if has[c] { mean_dev[c] } else { smoothed[c] };
            let fit: Vec<usize> = cells.iter().copied().filter(|&c| !no_plane(c)).collect();
            let fit_fb: Vec<f64> = fit.iter().map(|&c| fallback(c)).collect();
            let k_peak = cells.iter().copied().fold(None::<usize>, |best, c| match best {
                Some(b) if sign * smoothed[b] >= sign * smoothed[c] => Some(b),
                _ => Some(c),
            });
            let k_peak = k_peak.unwrap_or(cells[0]);
            // The quadratic must see the cap of the defect only, not its flanks: the fit radius
            // is capped at 0.4 of the footprint's equivalent radius, but never below one grid
            // cell: a smaller disc around a cell centre can hold no sample at all.
            let fit_r = params.peak_fit_radius_mm.min(0.4 * (core_area / PI).sqrt()).max(cell);
            // The raw samples the plane fits (the 3 x 3 neighbourhood of each region cell) and
            // the peak fit (the disc of fit_r about the peak cell's centre) can see.
            let fit_h = local.plane_heights(&fit, r_ref, &fit_fb)?;
            let mut h_cell: Vec<f64> = cells.iter().map(|&c| fallback(c)).collect();
            {
                let mut k = 0;
                for (slot, &c) in h_cell.iter_mut().zip(&cells) {
                    if k < fit.len() && fit[k] == c {
                        *slot = fit_h[k];
                        k += 1;
                    }
                }
            }
            let n_fallback = cells.len() - fit.len();
            let fallback_fraction = n_fallback as f64 / cells.len() as f64;
            let area: f64 = cells.iter().map(|&c| radius[c] * cell_area).sum();
            let (mut vol, mut mx, mut my, mut mz) = (0.0, 0.0, 0.0, 0.0);
            for (&c, &h) in cells.iter().zip(&h_cell) {
                let (r_in, r_out) = (radius[c], radius[c] + h);
                let dv = (r_out * r_out - r_in * r_in) / 2.0 * cell_area;
                let m_r = (r_out.powi(3) - r_in.powi(3)) / 3.0 * cell_area;
                let (ti, xi) = (c / n_x, c % n_x);
                vol += dv;
                mx += x_c[xi] * dv;
                my += phi_c[ti].cos() * m_r;
                mz += phi_c[ti].sin() * m_r;
            }
            if core_area < min_area || sign * vol <= 0.0 || pts_idx.is_empty() {
                continue;
            }
            let centroid = [mx / vol, my / vol, mz / vol];
            let pk = (phi_c[k_peak / n_x], x_c[k_peak % n_x]);
            let height = peak_height(local.phi(), local.x(), local.dev(), radius[k_peak], pk, fit_r, sign);
            let frac_edge = near_edge_fraction(&core);
            if frac_edge >= 0.5 && height < params.false_feature_max_height_mm {
                suppressed.push(Suppressed {
                    kind: kind.into(),
                    area_mm2: Some(core_area),
                    max_height_mm: Some(height),
                    n_points: pts_idx.len(),
                    centroid_mm: Some(centroid),
                    near_sharp_edge_fraction: Some(frac_edge),
                    reason: "false feature at a sharp CAD edge (low and on the edge)".into(),
                    note: None,
                });
                continue;
            }
            if fallback_fraction > MAX_FALLBACK_FRACTION {
                return Err(IdentifyError::TooManyPlaneFitFallbacks {
                    defect: defects.len() + 1,
                    kind: kind.into(),
                    area_mm2: core_area,
                    fraction: fallback_fraction,
                    limit: MAX_FALLBACK_FRACTION,
                    cells: cells.len(),
                    grid_mm: cell,
                    spacing_mm: spacing,
                });
            }
            worst_fallback = worst_fallback.max(fallback_fraction);
            let id = defects.len() + 1;
            for &c in &cells {
                taken[c] = true;
                label[c] = id as i32;
            }
            let mut lo = [f64::INFINITY; 3];
            let mut hi = [f64::NEG_INFINITY; 3];
            for &i in &pts_idx {
                let p = points[i as usize];
                for k in 0..3 {
                    lo[k] = lo[k].min(p[k]);
                    hi[k] = hi[k].max(p[k]);
                }
            }
            let peak_r = radius[k_peak] + sign * height;
            let rows: Vec<f64> = {
                let mut t: Vec<usize> = cells.iter().map(|&c| c / n_x).collect();
                t.dedup();
                t.sort_unstable();
                t.dedup();
                t.into_iter().map(|i| phi_c[i]).collect()
            };
            let (xmin, xmax) = cells.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &c| {
                (a.min(x_c[c % n_x]), b.max(x_c[c % n_x]))
            });
            defects.push(Defect {
                id,
                kind: kind.into(),
                centroid_mm: centroid,
                bbox_min_mm: lo,
                bbox_max_mm: hi,
                volume_mm3: vol.abs(),
                max_height_mm: height,
                area_mm2: core_area,
                integration_area_mm2: area,
                n_points: pts_idx.len(),
                peak_mm: [pk.1, peak_r * pk.0.cos(), peak_r * pk.0.sin()],
                phi_range_rad: circular_range(&rows, dphi),
                x_range_mm: [xmin - dx / 2.0, xmax + dx / 2.0],
                near_sharp_edge_fraction: frac_edge,
                point_cloud: format!("defect_{id:02}.ply"),
            });
            members.push(pts_idx);
        }
    }
    let thresholds = SegmentThresholds {
        noise_sigma_mm: sigma_pt,
        noise_source: if params.noise_mm.is_some() { "given".into() } else { "measured (1.4826 MAD of lateral deviations)".into() },
        map_sigma_mm: sigma_map,
        k_sigma: params.k_sigma,
        seed_threshold_mm: seed_t,
        grow_k_sigma: params.grow_k_sigma,
        grow_threshold_mm: grow_t,
        min_area_mm2: min_area,
        min_area_source: if params.min_area_mm2.is_some() {
            "given".into()
        } else {
            format!("default, at least {} cells", super::error::fmt_g(MIN_AREA_CELLS, 6))
        },
        plane_fit_fallback_fraction_max: worst_fallback,
        grid_mm: cell,
        grid_shape: [n_phi, n_x],
        smoothing_cells: params.smoothing_cells,
        dilate_cells: params.dilate_cells,
        peak_fit_radius_mm: params.peak_fit_radius_mm,
        sharp_edge_angle_deg: params.sharp_edge_angle_deg,
        sharp_edge_margin_mm: margin,
        false_feature_max_height_mm: params.false_feature_max_height_mm,
        n_points_segmented: n_lat,
        n_points_not_lateral: n_usable.saturating_sub(n_lat),
    };
    let deviation_map = DeviationMap {
        grid,
        count: count_v.iter().map(|c| *c as i32).collect(),
        deviation_mm: mean_dev,
        smoothed_mm: smoothed,
        radius_mm: radius,
        label,
        covered,
    };
    Ok(Segmentation { defects, defect_points: members, suppressed, deviation_map, thresholds })
}

/// Refuse a defect with a figure that is not finite ([`IdentifyError::NonFiniteFigure`]); in a
/// suppressed region such a figure becomes `None` with a note, since nothing downstream
/// measures or mills it. `cad` names the CAD model in the message.
pub fn refuse_non_finite_figures(defects: &[Defect], suppressed: &mut [Suppressed], cad: &str) -> Result<(), IdentifyError> {
    let all_finite = |v: &[f64]| v.iter().all(|x| x.is_finite());
    for d in defects {
        let figures: Vec<(&str, bool)> = vec![
            ("centroid_mm", all_finite(&d.centroid_mm)),
            ("bbox_min_mm", all_finite(&d.bbox_min_mm)),
            ("bbox_max_mm", all_finite(&d.bbox_max_mm)),
            ("volume_mm3", d.volume_mm3.is_finite()),
            ("max_height_mm", d.max_height_mm.is_finite()),
            ("area_mm2", d.area_mm2.is_finite()),
            ("integration_area_mm2", d.integration_area_mm2.is_finite()),
            ("peak_mm", all_finite(&d.peak_mm)),
            ("phi_range_rad", all_finite(&d.phi_range_rad)),
            ("x_range_mm", all_finite(&d.x_range_mm)),
            ("near_sharp_edge_fraction", d.near_sharp_edge_fraction.is_finite()),
        ];
        let bad: Vec<String> = figures.into_iter().filter(|(_, ok)| !ok).map(|(k, _)| k.to_string()).collect();
        if !bad.is_empty() {
            return Err(IdentifyError::NonFiniteFigure { defect: d.id, kind: d.kind.clone(), figures: bad, cad: cad.into() });
        }
    }
    for s in suppressed.iter_mut() {
        let mut bad = Vec::new();
        if s.area_mm2.is_some_and(|v| !v.is_finite()) {
            s.area_mm2 = None;
            bad.push("area_mm2");
        }
        if s.max_height_mm.is_some_and(|v| !v.is_finite()) {
            s.max_height_mm = None;
            bad.push("max_height_mm");
        }
        if s.centroid_mm.is_some_and(|v| !all_finite(&v)) {
            s.centroid_mm = None;
            bad.push("centroid_mm");
        }
        if s.near_sharp_edge_fraction.is_some_and(|v| !v.is_finite()) {
            s.near_sharp_edge_fraction = None;
            bad.push("near_sharp_edge_fraction");
        }
        if !bad.is_empty() {
            s.note = Some(format!("{} could not be computed", bad.join(", ")));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn defect(height: f64) -> Defect {
        Defect {
            id: 1,
            kind: "excess".into(),
            centroid_mm: [1.0, 2.0, 3.0],
            bbox_min_mm: [0.0; 3],
            bbox_max_mm: [1.0; 3],
            volume_mm3: 5.0,
            max_height_mm: height,
            area_mm2: 4.0,
            integration_area_mm2: 6.0,
            n_points: 10,
            peak_mm: [1.0, 25.0 + height, 0.0],
            phi_range_rad: [0.0, 0.1],
            x_range_mm: [0.0, 1.0],
            near_sharp_edge_fraction: 0.0,
            point_cloud: "defect_01.ply".into(),
        }
    }

    #[test]
    fn a_defect_figure_that_cannot_be_computed_is_refused_not_nan() {
        let err = refuse_non_finite_figures(&[defect(f64::NAN)], &mut [], "pipe.stl").unwrap_err();
        assert_eq!(
            err.to_string(),
            "defect 1 (excess): max_height_mm, peak_mm could not be computed (not finite) against the CAD 'pipe.stl'; \
             its deviation is not trustworthy there, so the inspection is refused"
        );
        assert!(matches!(&err, IdentifyError::NonFiniteFigure { figures, .. } if figures == &["max_height_mm", "peak_mm"]));
        assert!(refuse_non_finite_figures(&[defect(1.0)], &mut [], "pipe.stl").is_ok());
    }

    #[test]
    fn suppressed_region_figures_become_none() {
        let mut s = [Suppressed {
            kind: "excess".into(),
            area_mm2: Some(3.0),
            max_height_mm: Some(f64::NAN),
            n_points: 4,
            centroid_mm: Some([1.0, 2.0, 3.0]),
            near_sharp_edge_fraction: Some(0.9),
            reason: "x".into(),
            note: None,
        }];
        refuse_non_finite_figures(&[], &mut s, "cad.stl").unwrap();
        assert_eq!(s[0].max_height_mm, None);
        assert_eq!(s[0].area_mm2, Some(3.0));
        assert!(s[0].note.as_deref().unwrap().contains("max_height_mm"));
    }
}
