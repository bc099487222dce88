//! The (profile, pixel) sample grid, neighbour counts on it, the scan's sample spacing, and the
//! cavities: 8-connected components of deep samples on the unwrapped surface.

use std::collections::HashMap;

use super::numeric::{median, wrap};

/// Point index at each (profile, pixel) cell, `-1` where the scanner returned nothing.
pub(crate) struct SampleGrid {
    pub rows: usize,
    pub cols: usize,
    pub cell: Vec<i64>,
}

impl SampleGrid {
    /// The grid of `profile` x `index` (both non-negative, checked by the caller); a repeated
    /// cell keeps its last point.
    pub fn new(profile: &[i64], index: &[i64]) -> Self {
        let rows = profile.iter().copied().max().unwrap_or(0) as usize + 1;
        let cols = index.iter().copied().max().unwrap_or(0) as usize + 1;
        let mut cell = vec![-1i64; rows * cols];
        for (i, (&p, &q)) in profile.iter().zip(index).enumerate() {
            cell[p as usize * cols + q as usize] = i as i64;
        }
        SampleGrid { rows, cols, cell }
    }

    /// The point at (profile `p`, pixel `q`), `None` outside the grid or where there is none.
    #[inline]
    pub fn at(&self, p: i64, q: i64) -> Option<usize> {
        if p < 0 || q < 0 || p as usize >= self.rows || q as usize >= self.cols {
            return None;
        }
        let v = self.cell[p as usize * self.cols + q as usize];
        (v >= 0).then_some(v as usize)
    }
}

/// For each cell, how many cells within `reach` steps (Chebyshev, the cell itself excluded) are
/// set in `mask` (row-major, `rows` x `cols`), by a summed-area table.
pub(crate) fn neighbour_count(mask: &[bool], rows: usize, cols: usize, reach: usize) -> Vec<u16> {
    let w = cols + 1;
    let mut sat = vec![0u32; (rows + 1) * w];
    for p in 0..rows {
        let mut run = 0u32;
        for q in 0..cols {
            run += mask[p * cols + q] as u32;
            sat[(p + 1) * w + q + 1] = sat[p * w + q + 1] + run;
        }
    }
    let mut out = vec![0u16; rows * cols];
    for p in 0..rows {
        let (p0, p1) = (p.saturating_sub(reach), (p + reach + 1).min(rows));
        for q in 0..cols {
            let (q0, q1) = (q.saturating_sub(reach), (q + reach + 1).min(cols));
            let box_sum = sat[p1 * w + q1] + sat[p0 * w + q0] - sat[p0 * w + q1] - sat[p1 * w + q0];
            out[p * cols + q] = (box_sum - mask[p * cols + q] as u32) as u16;
        }
    }
    out
}

/// Median distance (mm) on the unwrapped surface (axial `s`, arc `radius * phi`) between
/// neighbouring samples along a profile and between neighbouring profiles (same pixel), each
/// from at most ~100 k pairs; 1.0 where the grid has no such pair.
pub(crate) fn sample_spacing(s: &[f64], phi: &[f64], radius: f64, grid: &SampleGrid) -> [f64; 2] {
    let (m, n) = (grid.rows, grid.cols);
    let pairs = |along_profile: bool| -> Vec<(usize, usize)> {
        let mut v = Vec::new();
        let (pr, qr) = if along_profile { (m, n.saturating_sub(1)) } else { (m.saturating_sub(1), n) };
        for p in 0..pr {
            for q in 0..qr {
                let a = grid.cell[p * n + q];
                let b = if along_profile { grid.cell[p * n + q + 1] } else { grid.cell[(p + 1) * n + q] };
                if a >= 0 && b >= 0 {
                    v.push((a as usize, b as usize));
                }
            }
        }
        v
    };
    let mut out = [1.0; 2];
    for (k, along) in [true, false].into_iter().enumerate() {
        let ok = pairs(along);
        if ok.is_empty() {
            continue;
        }
        let stride = (ok.len() / 100_000).max(1);
        let d: Vec<f64> = ok.iter().step_by(stride).map(|&(a, b)| (s[a] - s[b]).hypot(radius * wrap(phi[a] - phi[b]))).collect();
        out[k] = median(&d);
    }
    out
}

/// Connected components (8-neighbourhood) of integer cells, one label per row of `cells`;
/// components are numbered in the order their first cell appears.
pub(crate) fn clusters(cells: &[(i64, i64)]) -> Vec<usize> {
    let mut id: HashMap<(i64, i64), usize> = HashMap::with_capacity(cells.len());
    let mut order: Vec<(i64, i64)> = Vec::new();
    for &c in cells {
        id.entry(c).or_insert_with(|| {
            order.push(c);
            order.len() - 1
        });
    }
    let mut label = vec![usize::MAX; order.len()];
    let mut next = 0;
    let mut stack = Vec::new();
    for start in 0..order.len() {
        if label[start] != usize::MAX {
            continue;
        }
        label[start] = next;
        stack.push(start);
        while let Some(k) = stack.pop() {
            let (a, b) = order[k];
            for da in -1..=1 {
                for db in -1..=1 {
                    if let Some(&nb) = id.get(&(a + da, b + db)) {
                        if label[nb] == usize::MAX {
                            label[nb] = next;
                            stack.push(nb);
                        }
                    }
                }
            }
        }
        next += 1;
    }
    cells.iter().map(|c| label[id[c]]).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_and_components() {
        // 3 x 4 mask with a diagonal pair and a lone cell
        let mask = [true, false, false, false, false, true, false, false, false, false, false, true];
        let c1 = neighbour_count(&mask, 3, 4, 1);
        assert_eq!(c1[0], 1);
        assert_eq!(c1[5], 1);
        assert_eq!(c1[6], 2);
        let lab = clusters(&[(5, 5), (0, 0), (1, 1), (6, 6), (9, 0)]);
        assert_eq!(lab, vec![0, 1, 1, 0, 2]);
    }
}
