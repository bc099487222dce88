//! The numerical core of defect segmentation on the unwrapped surface of a turned part.
//!
//! A turned part's lateral surface is unwrapped about its centre line (+x of the part frame P,
//! CONVENTIONS): a point maps to `(phi, x)`, the azimuth `phi = atan2(z, y)` in `[0, 2 pi)` rad and `x`
//! in mm, and is binned on the full-turn [`CylGrid`] (periodic in `phi`). On that
//! grid this module provides what the Python stage (`cvrepair_rs.identify.segment_turned`) needs
//! per point cloud, each the exact counterpart of a NumPy reference kept there:
//! - [`UnwrappedMap::new`]: per-cell point counts and sums of deviation and radius, and the
//!   points grouped by cell;
//! - [`UnwrappedMap::smooth`]: separable Gaussian smoothing (periodic in phi, zero-padded in x);
//! - [`components`]: 8-connected components of a cell mask, periodic in phi;
//! - [`dilate`]: growth of a region by rings of 8-neighbours into allowed cells;
//! - [`UnwrappedMap::plane_heights`]: the height at each cell centre of a plane fitted to the raw
//!   points of its 3 x 3 neighbourhood (why a plane and not the cell mean: see the method's docs).
//!
//! Fields are row-major `(n_phi, n_x)`: cell `(i, j)` is index `i * n_x + j`.

use std::collections::VecDeque;
use std::f64::consts::PI;

use nalgebra::{Matrix3, SymmetricEigen, Vector3};
use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::grid::CylGrid;

/// Check that `grid` can bin an unwrapped surface: at least one cell each way, rows spanning the
/// full turn (the smoothing, components and dilation wrap around), finite origin and `dx > 0`.
fn check_grid(grid: &CylGrid) -> Result<()> {
    if grid.n_phi < 1 || grid.n_x < 1 {
        return Err(Error::input(format!("grid of {} x {} cells; expected at least 1 x 1", grid.n_phi, grid.n_x)));
    }
    if !(grid.dx.is_finite() && grid.dx > 0.0 && grid.x0.is_finite() && grid.phi0.is_finite()) {
        return Err(Error::input(format!("grid x0 = {} mm, dx = {} mm; expected finite values, dx > 0", grid.x0, grid.dx)));
    }
    if !grid.periodic() {
        return Err(Error::input(format!(
            "grid of {} rows of {} rad; expected rows spanning the full turn (n_phi dphi = 2 pi)",
            grid.n_phi, grid.dphi
        )));
    }
    Ok(())
}

/// Points binned on an unwrapped grid: per-cell sums and the points grouped by cell.
#[derive(Debug, Clone)]
pub struct UnwrappedMap {
    /// The grid the points are binned on (each to the cell whose extent holds it).
    pub grid: CylGrid,
    /// Per point: its flat cell index.
    pub cell: Vec<u32>,
    /// Point indices grouped by cell (ascending cell, input order inside a cell).
    pub order: Vec<u32>,
    /// `order[starts[c]..starts[c + 1]]` are the points of cell `c` (`len + 1` entries).
    pub starts: Vec<usize>,
    /// Per cell: number of points.
    pub count: Vec<f64>,
    /// Per cell: sum of the points' deviations, mm.
    pub sum_dev: Vec<f64>,
    /// Per cell: sum of the points' radii, mm.
    pub sum_r: Vec<f64>,
    phi: Vec<f64>,
    x: Vec<f64>,
    dev: Vec<f64>,
}

impl UnwrappedMap {
    /// Bin points given by their unwrapped coordinates `phi` (azimuth, rad, `[0, 2 pi)`), `x`
    /// (mm, not below the first cell's lower edge `grid.x0 - grid.dx / 2`), signed deviation
    /// `dev` (mm) and radius `r` (mm, for the per-cell mean radius) on the full-turn `grid`.
    /// Errors: arrays of different lengths, non-finite values, phi outside `[0, 2 pi]`, x below
    /// the grid, more than 2^32 points or cells.
    pub fn new(grid: CylGrid, phi: &[f64], x: &[f64], dev: &[f64], r: &[f64]) -> Result<Self> {
        Self::from_parts(grid, phi.to_vec(), x.to_vec(), dev.to_vec(), r)
    }

    /// [`UnwrappedMap::new`] taking ownership of the per-point arrays it keeps (no copies of
    /// the cloud's coordinates).
    pub fn from_parts(grid: CylGrid, phi: Vec<f64>, x: Vec<f64>, dev: Vec<f64>, r: &[f64]) -> Result<Self> {
        check_grid(&grid)?;
        let n = phi.len();
        if x.len() != n || dev.len() != n || r.len() != n {
            return Err(Error::input(format!(
                "unwrapped map: phi has {n} values, x {}, dev {}, r {}; expected one of each per point",
                x.len(),
                dev.len(),
                r.len()
            )));
        }
        if n > u32::MAX as usize || grid.len() > u32::MAX as usize {
            return Err(Error::input(format!("unwrapped map: {n} points on {} cells; at most 2^32 of each", grid.len())));
        }
        for (name, v) in [("phi", &phi[..]), ("x", &x[..]), ("dev", &dev[..]), ("r", r)] {
            crate::error::ensure_finite(v, name)?;
        }
        if let Some(k) = phi.iter().position(|t| !(*t >= 0.0 && *t <= 2.0 * PI)) {
            return Err(Error::input(format!("unwrapped map: phi[{k}] = {} rad; expected 0 <= phi < 2 pi", phi[k])));
        }
        // The lower edge is recomputed from the first centre, so it may lie an ulp off the
        // smallest x the caller built the grid from: a relative 1e-9 cell is allowed.
        let x_start = grid.x0 - 0.5 * grid.dx;
        if let Some(k) = x.iter().position(|v| *v < x_start - 1e-9 * grid.dx) {
            return Err(Error::input(format!("unwrapped map: x[{k}] = {} mm lies below the grid start {} mm", x[k], x_start)));
        }
        let cell: Vec<u32> = phi.par_iter().zip(x.par_iter()).map(|(t, v)| grid.cell_containing(*t, *v) as u32).collect();
        let nc = grid.len();
        let mut count = vec![0.0; nc];
        let mut sum_dev = vec![0.0; nc];
        let mut sum_r = vec![0.0; nc];
        let mut starts = vec![0usize; nc + 1];
        for (k, &c) in cell.iter().enumerate() {
            let c = c as usize;
            count[c] += 1.0;
            sum_dev[c] += dev[k];
            sum_r[c] += r[k];
            starts[c + 1] += 1;
        }
        for c in 0..nc {
            starts[c + 1] += starts[c];
        }
        let mut fill = starts.clone();
        let mut order = vec![0u32; n];
        for (k, &c) in cell.iter().enumerate() {
            order[fill[c as usize]] = k as u32;
            fill[c as usize] += 1;
        }
        Ok(UnwrappedMap { grid, cell, order, starts, count, sum_dev, sum_r, phi, x, dev })
    }

    /// Per point: its azimuth, rad.
    pub fn phi(&self) -> &[f64] {
        &self.phi
    }

    /// Per point: its axial position, mm.
    pub fn x(&self) -> &[f64] {
        &self.x
    }

    /// Per point: its signed deviation, mm.
    pub fn dev(&self) -> &[f64] {
        &self.dev
    }

    /// Separable Gaussian smoothing of a per-cell field (row-major `(n_phi, n_x)`) with standard
    /// deviation `sigma_cells` cells, truncated at `ceil(3 sigma)` and normalised to unit sum:
    /// periodic along phi, zero-padded along x (cells beyond the scanned length count as
    /// empty). `sigma_cells <= 0` returns the field unchanged.
    pub fn smooth(&self, values: &[f64], sigma_cells: f64) -> Result<Vec<f64>> {
        smooth_on(&self.grid, values, sigma_cells)
    }

    /// Height (mm) at the centre of each of `cells` (flat indices) from a least-squares plane
    /// `h = a + b s + c u` through the raw points of the cell's 3 x 3 neighbourhood, with
    /// `s = r_ref * (phi - phi_c)` (wrapped to `(-pi, pi]`) and `u = x - x_c` in mm about the
    /// cell centre: the value is `a`. A cell with fewer than 4 such points takes `fallback[k]`; a
    /// rank-deficient fit (all points on a line) takes their mean.
    ///
    /// Why not the cell mean: scan samples rarely align with the grid, so a cell holds its
    /// samples off centre (one row instead of two where the sampling phase slips); over a sloped
    /// defect the mean then reports the height at the wrong place and the integral aliases by
    /// several percent. The plane is evaluated exactly at the centre, so that first-order error
    /// vanishes.
    pub fn plane_heights(&self, cells: &[usize], r_ref: f64, fallback: &[f64]) -> Result<Vec<f64>> {
        if fallback.len() != cells.len() {
            return Err(Error::input(format!("plane_heights: {} fallbacks for {} cells", fallback.len(), cells.len())));
        }
        let (n0, n1) = (self.grid.n_phi, self.grid.n_x);
        if let Some(c) = cells.iter().find(|c| **c >= n0 * n1) {
            return Err(Error::input(format!("plane_heights: cell {c} outside the {n0} x {n1} grid")));
        }
        Ok(cells
            .par_iter()
            .zip(fallback.par_iter())
            .map(|(&c, &fb)| {
                let (i, j) = (c / n1, c % n1);
                let (tc, xc) = (self.grid.phi(i), self.grid.x(j));
                let mut ata = Matrix3::<f64>::zeros();
                let mut atb = Vector3::<f64>::zeros();
                let (mut m, mut sum) = (0usize, 0.0);
                for di in [n0 - 1, 0, 1] {
                    let a = (i + di) % n0;
                    for dj in -1i64..=1 {
                        let b = j as i64 + dj;
                        if b < 0 || b >= n1 as i64 {
                            continue;
                        }
                        let f = a * n1 + b as usize;
                        for &k in &self.order[self.starts[f]..self.starts[f + 1]] {
                            let k = k as usize;
                            let s = r_ref * ((self.phi[k] - tc + PI).rem_euclid(2.0 * PI) - PI);
                            let u = self.x[k] - xc;
                            let row = Vector3::new(1.0, s, u);
                            ata += row * row.transpose();
                            atb += row * self.dev[k];
                            m += 1;
                            sum += self.dev[k];
                        }
                    }
                }
                if m < 4 {
                    return fb;
                }
                // Rank test as numpy.linalg.lstsq's (singular values of A above eps * max(M, N)
                // times the largest), on the eigenvalues of A^T A, which are their squares.
                let eig = SymmetricEigen::new(ata).eigenvalues;
                let (lo, hi) = (eig.min(), eig.max());
                let tol = f64::EPSILON * m as f64;
                if !(hi > 0.0) || lo <= tol * tol * hi {
                    return sum / m as f64;
                }
                match ata.cholesky() {
                    Some(ch) => ch.solve(&atb)[0],
                    None => sum / m as f64,
                }
            })
            .collect())
    }
}

/// [`UnwrappedMap::smooth`] of a per-cell field on `grid` (no binned points needed).
pub fn smooth_on(grid: &CylGrid, values: &[f64], sigma_cells: f64) -> Result<Vec<f64>> {
    let (n0, n1) = (grid.n_phi, grid.n_x);
    if values.len() != n0 * n1 {
        return Err(Error::input(format!("smooth: {} values for a {n0} x {n1} grid", values.len())));
    }
    let kernel = gauss_kernel(sigma_cells);
    let r = kernel.len() / 2;
    if r == 0 {
        return Ok(values.to_vec());
    }
    // along phi (periodic)
    let mut tmp = vec![0.0; n0 * n1];
    tmp.par_chunks_mut(n1).enumerate().for_each(|(i, row)| {
        for (k, w) in kernel.iter().enumerate() {
            let src = (i + n0 * (r / n0 + 1) + k - r) % n0;
            let s = &values[src * n1..(src + 1) * n1];
            for j in 0..n1 {
                row[j] += w * s[j];
            }
        }
    });
    // along x (zero-padded, centred)
    let mut out = vec![0.0; n0 * n1];
    out.par_chunks_mut(n1).enumerate().for_each(|(i, row)| {
        let s = &tmp[i * n1..(i + 1) * n1];
        for (j, o) in row.iter_mut().enumerate() {
            let mut acc = 0.0;
            for (k, w) in kernel.iter().enumerate() {
                let jj = j as i64 + k as i64 - r as i64;
                if jj >= 0 && (jj as usize) < n1 {
                    acc += w * s[jj as usize];
                }
            }
            *o = acc;
        }
    });
    Ok(out)
}

/// Normalised Gaussian taps for `sigma` (in cells), radius `ceil(3 sigma)`; `[1]` for `sigma <= 0`.
pub fn gauss_kernel(sigma: f64) -> Vec<f64> {
    if !(sigma > 0.0) {
        return vec![1.0];
    }
    let r = (3.0 * sigma).ceil() as i64;
    let k: Vec<f64> = (-r..=r).map(|i| (-0.5 * (i as f64 / sigma).powi(2)).exp()).collect();
    let s: f64 = k.iter().sum();
    k.into_iter().map(|v| v / s).collect()
}

/// Call `visit` with cell `c` itself and each of its 8 neighbours on the row-major `(n0, n1)`
/// grid: rows (phi) wrap around, columns (x) stop at the grid's ends.
fn for_each_neighbour(c: usize, n0: usize, n1: usize, mut visit: impl FnMut(usize)) {
    let (i, j) = (c / n1, c % n1);
    for di in [n0 - 1, 0, 1] {
        let a = (i + di) % n0;
        for b in j.saturating_sub(1)..=(j + 1).min(n1 - 1) {
            visit(a * n1 + b);
        }
    }
}

/// 8-connected components of `mask` (row-major `(n0, n1)`, periodic along rows = phi), each as
/// the flat indices of its cells in breadth-first order from its first cell in row-major order.
pub fn components(mask: &[bool], n0: usize, n1: usize) -> Result<Vec<Vec<usize>>> {
    if mask.len() != n0 * n1 {
        return Err(Error::input(format!("components: mask of {} cells for a {n0} x {n1} grid", mask.len())));
    }
    let mut seen = vec![false; mask.len()];
    let mut out = Vec::new();
    let mut queue = VecDeque::new();
    for start in 0..mask.len() {
        if !mask[start] || seen[start] {
            continue;
        }
        seen[start] = true;
        queue.push_back(start);
        let mut cells = Vec::new();
        while let Some(c) = queue.pop_front() {
            cells.push(c);
            for_each_neighbour(c, n0, n1, |f| {
                if mask[f] && !seen[f] {
                    seen[f] = true;
                    queue.push_back(f);
                }
            });
        }
        out.push(cells);
    }
    Ok(out)
}

/// Grow `region` by `steps` rings of 8-neighbours (periodic along phi), each ring only into
/// cells where `free` is true; cells of `region` stay in it.
pub fn dilate(region: &[bool], free: &[bool], n0: usize, n1: usize, steps: usize) -> Result<Vec<bool>> {
    if region.len() != n0 * n1 || free.len() != n0 * n1 {
        return Err(Error::input(format!(
            "dilate: region of {} and free mask of {} cells for a {n0} x {n1} grid",
            region.len(),
            free.len()
        )));
    }
    // Ring by ring from the current boundary only: the work is proportional to the region, not
    // to the grid (an industrial map has millions of cells and a defect a few thousand).
    let mut out = region.to_vec();
    let mut frontier: Vec<usize> = (0..out.len()).filter(|&c| out[c]).collect();
    for _ in 0..steps {
        let mut next = Vec::new();
        for &c in &frontier {
            for_each_neighbour(c, n0, n1, |f| {
                if !out[f] && free[f] {
                    out[f] = true;
                    next.push(f);
                }
            });
        }
        if next.is_empty() {
            break;
        }
        frontier = next;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec() -> CylGrid {
        CylGrid::full_turn_cells(40, 0.0, 0.5, 30)
    }

    #[test]
    fn a_tilted_plane_is_recovered_at_the_cell_centre() {
        // Points on h = 0.1 + 0.02 s - 0.03 u (s = r dphi) at scattered positions: every
        // interior cell's plane height equals the plane at its centre, which a cell mean of
        // off-centre samples would miss.
        let g = spec();
        let r_ref = 10.0;
        let (mut th, mut x, mut dev) = (Vec::new(), Vec::new(), Vec::new());
        for k in 0..20_000 {
            let t = ((k as f64 * 0.618_033_988_75) % 1.0) * 2.0 * PI * 0.999;
            let v = ((k as f64 * 0.414_213_562_37) % 1.0) * 15.0 * 0.999;
            th.push(t);
            x.push(v);
            dev.push(0.1 + 0.02 * r_ref * t - 0.03 * v);
        }
        let r = vec![r_ref; th.len()];
        let map = UnwrappedMap::new(g, &th, &x, &dev, &r).unwrap();
        let cells: Vec<usize> = (0..g.len()).filter(|c| c / g.n_x > 0 && c / g.n_x < g.n_phi - 1 && c % g.n_x > 0 && c % g.n_x < g.n_x - 1).collect();
        let h = map.plane_heights(&cells, r_ref, &vec![f64::NAN; cells.len()]).unwrap();
        for (c, v) in cells.iter().zip(&h) {
            let (tc, xc) = (g.phi(c / g.n_x), g.x(c % g.n_x));
            let want = 0.1 + 0.02 * r_ref * tc - 0.03 * xc;
            assert!((v - want).abs() < 1e-9, "cell {c}: {v} vs {want}");
        }
        let total: f64 = map.count.iter().sum();
        assert_eq!(total as usize, th.len());
    }

    #[test]
    fn components_wrap_around_phi_and_use_diagonals() {
        let (n0, n1) = (6, 5);
        let mut m = vec![false; n0 * n1];
        m[2] = true; // (0, 2)
        m[5 * n1 + 3] = true; // (5, 3): diagonal neighbour of (0, 2) across phi = 0
        m[3 * n1] = true; // (3, 0): alone
        let comps = components(&m, n0, n1).unwrap();
        assert_eq!(comps.len(), 2);
        let mut sizes: Vec<usize> = comps.iter().map(|c| c.len()).collect();
        sizes.sort_unstable();
        assert_eq!(sizes, vec![1, 2]);
    }

    #[test]
    fn dilation_stops_at_cells_that_are_not_free() {
        let (n0, n1) = (5, 5);
        let mut region = vec![false; 25];
        region[2 * 5 + 2] = true;
        let mut free = vec![true; 25];
        free[2 * 5 + 3] = false;
        let out = dilate(&region, &free, n0, n1, 1).unwrap();
        assert_eq!(out.iter().filter(|b| **b).count(), 8);
        assert!(!out[2 * 5 + 3]);
        let out = dilate(&region, &free, n0, n1, 2).unwrap();
        assert_eq!(out.iter().filter(|b| **b).count(), 24);
    }

    #[test]
    fn smoothing_preserves_the_sum_along_phi_and_spreads_a_spike() {
        let g = spec();
        let map = UnwrappedMap::new(g, &[0.1], &[7.0], &[1.0], &[1.0]).unwrap();
        let mut v = vec![0.0; g.len()];
        v[15] = 1.0; // row 0: the kernel wraps to the last rows
        let s = map.smooth(&v, 1.0).unwrap();
        let total: f64 = s.iter().sum();
        assert!((total - 1.0).abs() < 1e-12, "{total}");
        // one row back across phi = 0, same column: the product of the taps at offsets 1 and 0
        let k = gauss_kernel(1.0);
        let want = k[2] * k[3];
        assert!((s[(g.n_phi - 1) * g.n_x + 15] - want).abs() < 1e-15, "{}", s[(g.n_phi - 1) * g.n_x + 15]);
    }

    #[test]
    fn bad_input_is_refused() {
        let g = spec();
        assert!(UnwrappedMap::new(g, &[7.0], &[1.0], &[0.0], &[1.0]).is_err());
        assert!(UnwrappedMap::new(g, &[1.0], &[-1.0], &[0.0], &[1.0]).is_err());
        assert!(UnwrappedMap::new(g, &[1.0], &[1.0], &[f64::NAN], &[1.0]).is_err());
        assert!(UnwrappedMap::new(CylGrid { n_x: 0, ..g }, &[1.0], &[1.0], &[0.0], &[1.0]).is_err());
        assert!(UnwrappedMap::new(CylGrid { n_phi: 39, ..g }, &[1.0], &[1.0], &[0.0], &[1.0]).is_err(), "rows short of the full turn");
    }
}
