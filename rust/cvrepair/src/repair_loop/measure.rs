//! The measured excess over the repair region, and the residual volume with its standard error.
//!
//! # Field
//! The rescan's points (part frame P, mm) and their signed deviation from the CAD (mm, +
//! outward) are binned on a coarse full-turn grid of about `cell_mm` (several scanner points per
//! cell): per-cell medians, empty cells filled from their neighbours, minus the median of an
//! untouched ring of cells about the region (a small calibration or registration offset of the
//! whole cloud does not read as excess), a 3 x 3 mean, interpolated bilinearly onto the loop's
//! planning grid. The excess is that field, clipped at zero, inside the region and above a
//! threshold of three times the smoothed cells' noise (the medians' robust scatter about the
//! smoothed field, / 3 for the 3 x 3 mean), and at least a tenth of the tolerance.
//!
//! # Residual
//! The signed volume above the CAD over the region, from per-cell *trimmed means* (a median is
//! the robust choice for where a surface is, but under a skewed texture such as a cutter's
//! scallops it is a biased estimate of the volume; see [`binned_trimmed_mean`]). It is linear
//! in the coarse cells' means, `R = sum_c w_c (m_c - level)`, `w_c` the area each coarse cell
//! carries into the region through the interpolation, so its variance is
//! `sum_c w_c^2 s^2 / n_c + (sum_c w_c)^2 var(level)`: `s` the points' pooled scatter about
//! their cells' means, `n_c` the points of cell `c` (an empty, filled cell counts as one), and
//! the ring's level the median of its `M` cell means, `var = pi/2 mean(s^2 / n_c) / M`.

use std::f64::consts::{PI, TAU};

use crate::error::{Error, Result};
use crate::grid::CylGrid;
use crate::numeric::median_in_place as median;

/// How the loop measures a rescan (the `loop` TOML section's `measure_cell_mm` and
/// `tolerance_mm`).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MeasureParams {
    /// Pitch of the coarse measurement grid (arc at the points' median radius, and axial), mm.
    pub cell_mm: f64,
    /// The loop's tolerance, mm: the excess threshold is at least a tenth of it.
    pub tolerance_mm: f64,
    /// Smooth the medians over 3 x 3 cells (true: the loop's stop and plan) or interpolate the
    /// medians themselves (false: sharper and noisier, the loop's model of the stock).
    pub smooth_cells: bool,
}

impl Default for MeasureParams {
    fn default() -> Self {
        MeasureParams { cell_mm: 1.5, tolerance_mm: 0.1, smooth_cells: true }
    }
}

/// The measured field on the planning grid (arrays `(n_phi, n_x)` row-major) and its figures.
#[derive(Debug, Clone, serde::Serialize)]
pub struct MeasuredField {
    /// Excess above the CAD, mm: >= 0, zero outside the region and at or below the threshold.
    pub excess_mm: Vec<f64>,
    /// The smoothed deviation (signed, the ring's level removed), mm.
    pub smoothed_mm: Vec<f64>,
    /// The excess threshold, mm.
    pub threshold_mm: f64,
    /// Standard deviation of one smoothed cell, mm.
    pub noise_mm: f64,
    /// The untouched ring's median deviation (removed from the field), mm.
    pub bias_mm: f64,
    /// Signed volume above the CAD over the region, from per-cell trimmed means, mm^3.
    pub residual_mm3: f64,
    /// Its standard error from the points' scatter (cells and the ring's level), mm^3.
    pub residual_std_mm3: f64,
    /// Area of the region on the surface (at the points' median radius), mm^2.
    pub region_area_mm2: f64,
}

/// Per-cell trimmed means with the figures their standard errors follow from.
#[derive(Debug, Clone)]
pub struct TrimmedMeans {
    /// Mean of the kept points per cell (NaN where none), same unit as the values.
    pub mean: Vec<f64>,
    /// Points kept per cell.
    pub count: Vec<usize>,
    /// Pooled standard deviation of the kept points about their cells' means (one degree of
    /// freedom per non-empty cell taken off).
    pub scatter: f64,
}

fn round_index(v: f64) -> i64 {
    v.round_ties_even() as i64
}

/// Nearest cell `(j, i)` of a part-frame point on a full-turn grid, rows periodic, `None` when
/// its axial column falls outside.
fn cell_of(grid: &CylGrid, p: &[f64; 3]) -> Option<usize> {
    let phi = (p[2].atan2(p[1]) - grid.phi0).rem_euclid(TAU);
    let j = round_index(phi / grid.dphi).rem_euclid(grid.n_phi as i64) as usize;
    let i = round_index((p[0] - grid.x0) / grid.dx);
    (i >= 0 && (i as usize) < grid.n_x).then(|| grid.idx(j, i as usize))
}

fn cells_of(grid: &CylGrid, points: &[[f64; 3]]) -> Vec<Option<usize>> {
    points.iter().map(|p| cell_of(grid, p)).collect()
}

/// Median of `values` per cell of a full-turn `grid` (part-frame `points`, mm; NaN where no
/// point falls), row-major `(n_phi, n_x)`; an even count gives the mean of the middle two.
pub fn binned_median(grid: &CylGrid, points: &[[f64; 3]], values: &[f64]) -> Vec<f64> {
    median_of_cells(grid, &cells_of(grid, points), values)
}

fn median_of_cells(grid: &CylGrid, cells: &[Option<usize>], values: &[f64]) -> Vec<f64> {
    let mut count = vec![0usize; grid.len()];
    for c in cells.iter().flatten() {
        count[*c] += 1;
    }
    let mut start = vec![0usize; grid.len() + 1];
    for k in 0..grid.len() {
        start[k + 1] = start[k] + count[k];
    }
    let mut fill = start.clone();
    let mut sorted = vec![0.0; start[grid.len()]];
    for (v, c) in values.iter().zip(cells) {
        if let Some(c) = c {
            sorted[fill[*c]] = *v;
            fill[*c] += 1;
        }
    }
    (0..grid.len())
        .map(|k| if count[k] == 0 { f64::NAN } else { median(&mut sorted[start[k]..start[k + 1]]) })
        .collect()
}

/// Mean of `values` per cell of a full-turn `grid` (part-frame `points`, mm; NaN where no point
/// falls), leaving out the points more than `k_sigma` robust standard deviations from their
/// cell's median (spikes, mixed pixels); the scale is one for the whole cloud, the normalised
/// MAD of every point's offset from its cell's median.
///
/// Under a scallop texture (narrow cusps, wide valleys) the median lies below the mean; the
/// volume under a surface is its mean height, so volumes come from this.
pub fn binned_trimmed_mean(grid: &CylGrid, points: &[[f64; 3]], values: &[f64], k_sigma: f64) -> TrimmedMeans {
    let cells = cells_of(grid, points);
    let med = median_of_cells(grid, &cells, values);
    trimmed_of_cells(grid, &cells, values, &med, k_sigma)
}

/// [`binned_trimmed_mean`] from the points' cells and the cells' medians, already computed.
fn trimmed_of_cells(grid: &CylGrid, cells: &[Option<usize>], values: &[f64], med: &[f64], k_sigma: f64) -> TrimmedMeans {
    let offsets: Vec<f64> = values.iter().zip(cells).filter_map(|(v, c)| c.map(|c| v - med[c])).collect();
    let n_cells = grid.len();
    if offsets.is_empty() {
        return TrimmedMeans { mean: vec![f64::NAN; n_cells], count: vec![0; n_cells], scatter: 0.0 };
    }
    let mut abs: Vec<f64> = offsets.iter().map(|o| o.abs()).collect();
    let scale = 1.4826 * median(&mut abs);
    let keep = |v: f64, c: usize| scale <= 0.0 || (v - med[c]).abs() <= k_sigma * scale;
    let mut total = vec![0.0; n_cells];
    let mut count = vec![0usize; n_cells];
    for (v, c) in values.iter().zip(cells) {
        if let Some(c) = *c {
            if keep(*v, c) {
                total[c] += v;
                count[c] += 1;
            }
        }
    }
    let mean: Vec<f64> = (0..n_cells).map(|k| if count[k] > 0 { total[k] / count[k] as f64 } else { f64::NAN }).collect();
    let mut sq = 0.0;
    let mut kept = 0usize;
    for (v, c) in values.iter().zip(cells) {
        if let Some(c) = *c {
            if keep(*v, c) {
                sq += (v - mean[c]).powi(2);
                kept += 1;
            }
        }
    }
    let occupied = count.iter().filter(|&&n| n > 0).count();
    let scatter = if kept > occupied { (sq / (kept - occupied) as f64).sqrt() } else { scale };
    TrimmedMeans { mean, count, scatter }
}

/// The 3 x 3 neighbourhood of cell `(j, i)`, rows periodic and columns clamped (an edge cell
/// counts its own column twice), in a fixed order.
fn neighbours(n_phi: usize, n_x: usize, j: usize, i: usize) -> impl Iterator<Item = usize> {
    [1usize, 0, n_phi - 1].into_iter().flat_map(move |dj| {
        let row = (j + dj) % n_phi;
        (0..3).map(move |di| row * n_x + (i + di).saturating_sub(1).min(n_x - 1))
    })
}

/// Fill the NaN cells of a full-turn field `(n_phi, n_x)` with the median of their filled 3 x 3
/// neighbours, round by round (at most `max_rounds`; 0 where nothing is left to fill from).
pub fn fill_gaps(values: &[f64], n_phi: usize, n_x: usize, max_rounds: usize) -> Vec<f64> {
    let mut out = values.to_vec();
    let mut buf = Vec::with_capacity(9);
    for _ in 0..max_rounds {
        if !out.iter().any(|v| v.is_nan()) {
            return out;
        }
        let prev = out.clone();
        for j in 0..n_phi {
            for i in 0..n_x {
                let k = j * n_x + i;
                if !prev[k].is_nan() {
                    continue;
                }
                buf.clear();
                buf.extend(neighbours(n_phi, n_x, j, i).map(|q| prev[q]).filter(|v| !v.is_nan()));
                if !buf.is_empty() {
                    out[k] = median(&mut buf);
                }
            }
        }
    }
    out.into_iter().map(|v| if v.is_nan() { 0.0 } else { v }).collect()
}

fn neighbourhood_mean(values: &[f64], n_phi: usize, n_x: usize) -> Vec<f64> {
    let mut out = vec![0.0; values.len()];
    for j in 0..n_phi {
        for i in 0..n_x {
            let (mut s, mut n) = (0.0, 0usize);
            for q in neighbours(n_phi, n_x, j, i) {
                if !values[q].is_nan() {
                    s += values[q];
                    n += 1;
                }
            }
            out[j * n_x + i] = if n > 0 { s / n as f64 } else { f64::NAN };
        }
    }
    out
}

fn dilate(mask: &[bool], n_phi: usize, n_x: usize, rounds: usize) -> Vec<bool> {
    let mut out = mask.to_vec();
    for _ in 0..rounds {
        let prev = out.clone();
        for j in 0..n_phi {
            for i in 0..n_x {
                out[j * n_x + i] = neighbours(n_phi, n_x, j, i).any(|q| prev[q]);
            }
        }
    }
    out
}

/// The full-turn grid over `[x_min, x_max]` whose arc pitch at `r_max` and axial pitch are at
/// most `pitch` (mm).
fn covering(x_min: f64, x_max: f64, r_max: f64, pitch: f64) -> CylGrid {
    let n_phi = (TAU * r_max / pitch).ceil() as usize;
    let n_x = ((x_max - x_min) / pitch).ceil() as usize + 1;
    CylGrid::full_turn(x_min, x_max, n_phi, n_x)
}

/// Bilinear interpolation weights from a full-turn coarse grid onto each cell of a fine one:
/// per fine row the two coarse rows and the weight of the second, per fine column the two
/// coarse columns and the weight of the second.
struct Interp {
    rows: Vec<(usize, usize, f64)>,
    cols: Vec<(usize, f64)>,
}

impl Interp {
    fn new(fine: &CylGrid, coarse: &CylGrid) -> Self {
        let rows = (0..fine.n_phi)
            .map(|j| {
                let fj = fine.phi(j) / coarse.dphi;
                let j0 = (fj.floor() as i64).rem_euclid(coarse.n_phi as i64) as usize;
                (j0, (j0 + 1) % coarse.n_phi, fj - fj.floor())
            })
            .collect();
        let cols = (0..fine.n_x)
            .map(|i| {
                let fi = ((fine.x(i) - coarse.x0) / coarse.dx).clamp(0.0, (coarse.n_x - 1) as f64);
                let i0 = (fi.floor() as usize).min(coarse.n_x - 2);
                (i0, fi - i0 as f64)
            })
            .collect();
        Interp { rows, cols }
    }

    fn apply(&self, src: &[f64], coarse_nx: usize) -> Vec<f64> {
        let mut out = Vec::with_capacity(self.rows.len() * self.cols.len());
        for &(j0, j1, tj) in &self.rows {
            for &(i0, ti) in &self.cols {
                let a = (1.0 - ti) * src[j0 * coarse_nx + i0] + ti * src[j0 * coarse_nx + i0 + 1];
                let b = (1.0 - ti) * src[j1 * coarse_nx + i0] + ti * src[j1 * coarse_nx + i0 + 1];
                out.push((1.0 - tj) * a + tj * b);
            }
        }
        out
    }

    /// The transpose: the weight each coarse cell carries into `sum_fine area_f value_f`.
    fn transpose(&self, area: &[f64], coarse: &CylGrid) -> Vec<f64> {
        let mut w = vec![0.0; coarse.len()];
        let nx = coarse.n_x;
        for (jf, &(j0, j1, tj)) in self.rows.iter().enumerate() {
            for (i_f, &(i0, ti)) in self.cols.iter().enumerate() {
                let a = area[jf * self.cols.len() + i_f];
                if a == 0.0 {
                    continue;
                }
                w[j0 * nx + i0] += a * (1.0 - tj) * (1.0 - ti);
                w[j0 * nx + i0 + 1] += a * (1.0 - tj) * ti;
                w[j1 * nx + i0] += a * tj * (1.0 - ti);
                w[j1 * nx + i0 + 1] += a * tj * ti;
            }
        }
        w
    }
}

/// Measure the excess above the CAD on the planning `grid` (a full-turn grid, any `phi0`) from
/// a rescan: `points` in the part frame P (mm), `deviation_mm` their signed distance from the
/// CAD (mm, + outward), `region` the repair region on `grid` (row-major `(n_phi, n_x)`). See the
/// module docs for the rules. Refuses mismatched lengths, a non-full-turn grid, no points on the
/// grid, and non-finite input.
pub fn measure_field(
    grid: &CylGrid,
    points: &[[f64; 3]],
    deviation_mm: &[f64],
    region: &[bool],
    params: &MeasureParams,
) -> Result<MeasuredField> {
    grid.validate()?;
    if !grid.periodic() {
        return Err(Error::input(format!(
            "repair loop measurement: the planning grid must span the full turn, got n_phi = {} x dphi = {} rad",
            grid.n_phi, grid.dphi
        )));
    }
    if points.len() != deviation_mm.len() {
        return Err(Error::input(format!(
            "repair loop measurement: {} points but {} deviations; expected one deviation per point",
            points.len(),
            deviation_mm.len()
        )));
    }
    if region.len() != grid.len() {
        return Err(Error::input(format!(
            "repair loop measurement: region has {} cells, the grid {} x {} = {}",
            region.len(),
            grid.n_phi,
            grid.n_x,
            grid.len()
        )));
    }
    if !(params.cell_mm.is_finite() && params.cell_mm > 0.0 && params.tolerance_mm.is_finite() && params.tolerance_mm > 0.0) {
        return Err(Error::input(format!(
            "repair loop measurement: measure_cell_mm = {} and tolerance_mm = {} must be finite and > 0",
            params.cell_mm, params.tolerance_mm
        )));
    }
    if let Some(k) = (0..points.len()).find(|&k| !(points[k].iter().all(|v| v.is_finite()) && deviation_mm[k].is_finite())) {
        return Err(Error::input(format!("repair loop measurement: point {k} or its deviation is not finite")));
    }
    let mut radii: Vec<f64> = points.iter().map(|p| p[1].hypot(p[2])).collect();
    if radii.is_empty() {
        return Err(Error::input("repair loop measurement: the rescan has no points; expected the stock's surface"));
    }
    let r_ref = median(&mut radii);
    let coarse = covering(grid.x0, grid.x_max(), r_ref, params.cell_mm);
    if coarse.n_x < 2 || coarse.n_phi < 3 {
        return Err(Error::input(format!(
            "repair loop measurement: a {} mm cell leaves {} x {} cells on the part; expected a finer cell",
            params.cell_mm, coarse.n_phi, coarse.n_x
        )));
    }
    let (cn_phi, cn_x) = (coarse.n_phi, coarse.n_x);
    let cells = cells_of(&coarse, points);
    if cells.iter().all(|c| c.is_none()) {
        return Err(Error::input("repair loop measurement: no rescan point falls on the planning grid's axial span"));
    }
    let raw_median = median_of_cells(&coarse, &cells, deviation_mm);
    let mut med = fill_gaps(&raw_median, cn_phi, cn_x, 50);
    // The region on the coarse grid (nearest planning cell), and a ring of untouched surface.
    let creg: Vec<bool> = (0..cn_phi)
        .flat_map(|j| {
            let jj = round_index((coarse.phi(j) - grid.phi0) / grid.dphi).rem_euclid(grid.n_phi as i64) as usize;
            (0..cn_x).map(move |i| {
                let ii = round_index((coarse.x(i) - grid.x0) / grid.dx).clamp(0, grid.n_x as i64 - 1) as usize;
                (jj, ii)
            })
        })
        .map(|(jj, ii)| region[grid.idx(jj, ii)])
        .collect();
    let outer = dilate(&creg, cn_phi, cn_x, 4);
    let inner = dilate(&creg, cn_phi, cn_x, 1);
    let ring: Vec<bool> = outer.iter().zip(&inner).map(|(o, i)| *o && !*i).collect();
    let ring_level = |field: &[f64]| {
        let mut v: Vec<f64> = field.iter().zip(&ring).filter(|(_, r)| **r).map(|(f, _)| *f).collect();
        if v.is_empty() {
            0.0
        } else {
            median(&mut v)
        }
    };
    let bias = ring_level(&med);
    med.iter_mut().for_each(|v| *v -= bias);
    let smooth = neighbourhood_mean(&med, cn_phi, cn_x);
    let mut resid: Vec<f64> = med.iter().zip(&smooth).map(|(m, s)| m - s).collect();
    let centre = median(&mut resid.clone());
    resid.iter_mut().for_each(|r| *r = (*r - centre).abs());
    let noise = 1.4826 * median(&mut resid) / 3.0;
    let interp = Interp::new(grid, &coarse);
    let smoothed = interp.apply(if params.smooth_cells { &smooth } else { &med }, cn_x);
    let threshold = (3.0 * noise).max(0.1 * params.tolerance_mm);
    let excess: Vec<f64> = smoothed
        .iter()
        .zip(region)
        .map(|(s, r)| {
            let e = if *r { s.max(0.0) } else { 0.0 };
            if e > threshold {
                e
            } else {
                0.0
            }
        })
        .collect();
    let cell_area = r_ref * grid.dphi * grid.dx;
    let trimmed = trimmed_of_cells(&coarse, &cells, deviation_mm, &raw_median, 3.5);
    let mut mean = fill_gaps(&trimmed.mean, cn_phi, cn_x, 50);
    let level = ring_level(&mean);
    mean.iter_mut().for_each(|v| *v -= level);
    let inside = interp.apply(&mean, cn_x);
    let residual = inside.iter().zip(region).filter(|(_, r)| **r).map(|(v, _)| v).sum::<f64>() * cell_area;
    let area: Vec<f64> = region.iter().map(|r| if *r { cell_area } else { 0.0 }).collect();
    let region_area = area.iter().sum::<f64>();
    let weights = interp.transpose(&area, &coarse);
    let var_cell: Vec<f64> = trimmed.count.iter().map(|n| trimmed.scatter.powi(2) / (*n).max(1) as f64).collect();
    let n_ring = ring.iter().filter(|r| **r).count();
    let var_level = if n_ring > 0 {
        let mean_var = var_cell.iter().zip(&ring).filter(|(_, r)| **r).map(|(v, _)| v).sum::<f64>() / n_ring as f64;
        PI / 2.0 * mean_var / n_ring as f64
    } else {
        0.0
    };
    let w_sum: f64 = weights.iter().sum();
    let var = weights.iter().zip(&var_cell).map(|(w, v)| w * w * v).sum::<f64>() + w_sum * w_sum * var_level;
    Ok(MeasuredField {
        excess_mm: excess,
        smoothed_mm: smoothed,
        threshold_mm: threshold,
        noise_mm: noise,
        bias_mm: bias,
        residual_mm3: residual,
        residual_std_mm3: var.sqrt(),
        region_area_mm2: region_area,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cylinder_points(radius: f64, pitch: f64, x_len: f64) -> Vec<[f64; 3]> {
        let n_phi = (TAU * radius / pitch) as usize;
        let n_x = (x_len / pitch) as usize;
        let mut v = Vec::with_capacity(n_phi * n_x);
        for j in 0..n_phi {
            let phi = (j as f64 + 0.25) * TAU / n_phi as f64;
            for i in 0..n_x {
                v.push([(i as f64 + 0.5) * pitch, radius * phi.cos(), radius * phi.sin()]);
            }
        }
        v
    }

    #[test]
    fn a_flat_excess_over_the_region_reads_its_volume() {
        let (radius, h) = (25.0, 0.05);
        let grid = covering(0.0, 60.0, radius, 0.5);
        let points = cylinder_points(radius, 0.2, 60.0);
        let region: Vec<bool> =
            (0..grid.len()).map(|k| (20.0..40.0).contains(&grid.x(k % grid.n_x)) && grid.phi(k / grid.n_x) < 1.0).collect();
        let region_cells: Vec<bool> = region.clone();
        // The deviation is h wherever the point's nearest planning cell is in the region.
        let dev: Vec<f64> = points.iter().map(|p| cell_of(&grid, p).map_or(0.0, |c| if region_cells[c] { h } else { 0.0 })).collect();
        let f = measure_field(&grid, &points, &dev, &region, &MeasureParams::default()).unwrap();
        let expect = h * f.region_area_mm2;
        // Noise-free: the residual is the volume up to the interpolation's blur at the edges.
        assert!((f.residual_mm3 - expect).abs() < 0.1 * expect, "{} vs {expect}", f.residual_mm3);
        // No noise: the scatter is only that of the cells astride the region's edge.
        assert!(f.residual_std_mm3 < 0.005 * expect, "{}", f.residual_std_mm3);
        assert!(f.bias_mm.abs() < 1e-12);
        // The threshold is a tenth of the tolerance here (no noise), the excess h inside.
        assert!((f.threshold_mm - 0.01).abs() < 1e-12);
        assert!(f.excess_mm.iter().cloned().fold(0.0, f64::max) > 0.9 * h);
    }

    #[test]
    fn bad_input_is_refused() {
        let grid = covering(0.0, 10.0, 5.0, 0.5);
        let p = vec![[1.0, 5.0, 0.0]];
        let region = vec![false; grid.len()];
        assert!(measure_field(&grid, &p, &[0.0, 1.0], &region, &MeasureParams::default()).unwrap_err().to_string().contains("deviations"));
        assert!(measure_field(&grid, &p, &[0.0], &region[1..], &MeasureParams::default()).unwrap_err().to_string().contains("region"));
        assert!(measure_field(&grid, &[], &[], &region, &MeasureParams::default()).unwrap_err().to_string().contains("no points"));
        assert!(measure_field(&grid, &[[f64::NAN, 5.0, 0.0]], &[0.0], &region, &MeasureParams::default())
            .unwrap_err()
            .to_string()
            .contains("not finite"));
        let far = vec![[100.0, 5.0, 0.0]];
        assert!(measure_field(&grid, &far, &[0.0], &region, &MeasureParams::default()).unwrap_err().to_string().contains("axial span"));
    }

    #[test]
    fn fill_gaps_takes_the_median_of_filled_neighbours() {
        let nan = f64::NAN;
        // 3 x 3 periodic rows, clamped columns: the centre sees eight neighbours.
        let a = vec![1.0, 2.0, 3.0, 4.0, nan, 6.0, 7.0, 8.0, 9.0];
        let f = fill_gaps(&a, 3, 3, 50);
        assert_eq!(f[4], 5.0);
        let all = fill_gaps(&[nan; 9], 3, 3, 5);
        assert!(all.iter().all(|v| *v == 0.0));
    }
}
