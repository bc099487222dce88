//! The defect's height field from its points: binning on a `(phi, x)` grid over the nominal
//! radius, normalised-convolution smoothing and hole filling, spike rejection, threshold and mask
//! growth (see the stage docs).

use std::f64::consts::TAU;

use crate::error::{ensure_finite, Error, Result};
use crate::grid::{CylGrid, HeightField};
use crate::mesh::Mesh;
use crate::numeric::{median, wrap_pi};
use crate::toolpath::nominal_radius_grid;

use super::PlanParams;

/// Sum over a `(2 half + 1)^2` window of a row-major `(rows, cols)` array (zero padded), by
/// cumulative sums along each axis in turn.
pub(crate) fn box_filter(a: &[f64], rows: usize, cols: usize, half: usize) -> Vec<f64> {
    if half == 0 {
        return a.to_vec();
    }
    let w = 2 * half + 1;
    // Along rows (axis 0): c[m] = sum of the first m entries of the padded column.
    let mut out = vec![0.0; rows * cols];
    let mut c = vec![0.0; rows + w + 1];
    for i in 0..cols {
        let mut acc = 0.0;
        c[0] = 0.0;
        for m in 0..rows + w {
            // Padded index m holds a[m - (half + 1)] when in range.
            let v = if m >= half + 1 && m - (half + 1) < rows { a[(m - half - 1) * cols + i] } else { 0.0 };
            acc += v;
            c[m + 1] = acc;
        }
        for j in 0..rows {
            out[j * cols + i] = c[w + j + 1] - c[j + 1];
        }
    }
    let src = out.clone();
    let mut c = vec![0.0; cols + w + 1];
    for j in 0..rows {
        let mut acc = 0.0;
        for m in 0..cols + w {
            let v = if m >= half + 1 && m - (half + 1) < cols { src[j * cols + m - half - 1] } else { 0.0 };
            acc += v;
            c[m + 1] = acc;
        }
        for i in 0..cols {
            out[j * cols + i] = c[w + i + 1] - c[i + 1];
        }
    }
    out
}

/// Height field of the excess material seen in `points` (part frame, mm) over the nominal radius
/// of `cad`, on a grid covering the defect's bbox (`bbox_min_mm .. bbox_max_mm`, part frame) plus
/// cutter radius, lead and margin; cell size `grid_mm` along x and along the arc at the points'
/// median radius.
///
/// Each point's height is its radius minus its cell's nominal radius; cells take the mean of their
/// points, smoothed and hole-filled by normalised convolution (box of `smoothing_mm`); a second
/// pass drops the points more than `spike_reject_mm` off the first; heights below
/// `defect_threshold_mm` become 0 and the mask is dilated by one smoothing width so the defect's
/// feathered edge is kept. Errors: no or non-finite points ([`Error::Input`]); a grid cell whose
/// radial ray misses the CAD ([`Error::Geometry`]).
pub fn height_field_from_points(
    points: &[[f64; 3]],
    cad: &Mesh,
    bbox_min_mm: [f64; 3],
    bbox_max_mm: [f64; 3],
    p: &PlanParams,
) -> Result<HeightField> {
    if points.is_empty() {
        return Err(Error::input("defect points: expected a non-empty (N, 3) array in mm, got none"));
    }
    if points.iter().flatten().any(|v| !v.is_finite()) {
        return Err(Error::input("defect points: non-finite coordinates"));
    }
    ensure_finite(&[bbox_min_mm, bbox_max_mm].concat(), "defect bbox (mm)")?;
    let (lo, hi) = (bbox_min_mm, bbox_max_mm);
    let rho: Vec<f64> = points.iter().map(|q| q[1].hypot(q[2])).collect();
    let phi: Vec<f64> = points.iter().map(|q| q[2].atan2(q[1])).collect();
    // Angular extent of the bbox from its corners (the defect sits on one side of the axis).
    let corners = [[lo[1], lo[2]], [lo[1], hi[2]], [hi[1], lo[2]], [hi[1], hi[2]]];
    let centre = (0.5 * (lo[2] + hi[2])).atan2(0.5 * (lo[1] + hi[1]));
    let rel: Vec<f64> = corners.iter().map(|c| wrap_pi(c[1].atan2(c[0]) - centre)).collect();
    let (rel_lo, rel_hi) = rel.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |a, &r| (a.0.min(r), a.1.max(r)));
    let r_ref = median(&rho);
    let g_mm = p.grid_mm;
    let pad = p.cutter_radius_mm + p.lead_radius_mm + p.margin_mm + g_mm;
    let dphi = g_mm / r_ref.max(1.0);
    let ph_lo = centre + rel_lo - pad / r_ref;
    let ph_hi = centre + rel_hi + pad / r_ref;
    let n_phi = (((ph_hi - ph_lo) / dphi).ceil() + 1.0).min((TAU / dphi).floor()) as usize;
    let x0 = lo[0] - pad;
    let n_x = ((hi[0] + pad - x0) / g_mm).ceil() as usize + 1;
    let grid = CylGrid { phi0: ph_lo, dphi, n_phi, x0, dx: g_mm, n_x };
    let corner_max = corners.iter().flatten().fold(0.0f64, |a, v| a.max(v.abs()));
    let r_max = rho.iter().cloned().fold(f64::NEG_INFINITY, f64::max).max(corner_max * 1.5) + 50.0;
    let nominal = nominal_radius_grid(cad, &grid, r_max)?;
    let turn_rows = (TAU / dphi).round() as i64;
    let mut cells: Vec<(usize, f64)> = Vec::with_capacity(points.len());
    for (k, q) in points.iter().enumerate() {
        let mut j = (wrap_pi(phi[k] - ph_lo) / dphi + 0.5 + 1e-12).floor() as i64;
        if j < 0 {
            j += turn_rows;
        }
        let i = ((q[0] - x0) / g_mm + 0.5).floor() as i64;
        if j >= 0 && (j as usize) < n_phi && i >= 0 && (i as usize) < n_x {
            let c = grid.idx(j as usize, i as usize);
            cells.push((c, rho[k] - nominal[c]));
        }
    }
    let half = (p.smoothing_mm / g_mm).round_ties_even() as usize;
    let n = grid.len();
    let smooth = |weights: &[f64]| -> Vec<f64> {
        let mut sums = vec![0.0; n];
        let mut counts = vec![0.0; n];
        for (&(c, h), &w) in cells.iter().zip(weights) {
            sums[c] += h * w;
            counts[c] += w;
        }
        let s_f = box_filter(&sums, n_phi, n_x, half);
        let c_f = box_filter(&counts, n_phi, n_x, half);
        s_f.iter().zip(&c_f).map(|(s, c)| if *c > 0.0 { s / c.max(1e-12) } else { 0.0 }).collect()
    };
    // Two passes: points more than spike_reject_mm off the first smooth field (spikes, mixed
    // pixels the filters missed) get no weight in the second.
    let first = smooth(&vec![1.0; cells.len()]);
    let keep: Vec<f64> = cells.iter().map(|&(c, h)| if (h - first[c]).abs() <= p.spike_reject_mm { 1.0 } else { 0.0 }).collect();
    let filt = smooth(&keep);
    let mask: Vec<f64> = filt.iter().map(|&v| if v > p.defect_threshold_mm { 1.0 } else { 0.0 }).collect();
    let grown = box_filter(&mask, n_phi, n_x, half.max(1));
    let excess: Vec<f64> = filt.iter().zip(&grown).map(|(&v, &g)| if g > 0.0 { v.max(0.0) } else { 0.0 }).collect();
    Ok(HeightField { grid, nominal_radius: nominal, excess })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn box_filter_sums_the_window() {
        let (rows, cols) = (5, 6);
        let a: Vec<f64> = (0..rows * cols).map(|k| (k * 7 % 11) as f64).collect();
        let out = box_filter(&a, rows, cols, 1);
        for j in 0..rows {
            for i in 0..cols {
                let mut s = 0.0;
                for dj in -1i64..=1 {
                    for di in -1i64..=1 {
                        let (jj, ii) = (j as i64 + dj, i as i64 + di);
                        if jj >= 0 && jj < rows as i64 && ii >= 0 && ii < cols as i64 {
                            s += a[jj as usize * cols + ii as usize];
                        }
                    }
                }
                assert!((out[j * cols + i] - s).abs() < 1e-12);
            }
        }
    }

}
