//! Cloud preparation for ICP: sample spacing, voxel-grid downsampling, PCA normals.
//!
//! All lengths are in the cloud's own units (mm in cvrepair, metres for foreign data); nothing
//! here assumes a scale, which is what makes the ICP defaults scale-free.

use std::collections::HashMap;

use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::knn::KdTree;

/// Typical distance between neighbouring samples of a surface cloud: the median nearest-neighbour
/// distance.
///
/// Clouds of up to 40 000 points are measured whole. Larger clouds are measured on four local
/// patches of full density (the 10 000 points nearest to four seeds spread through the input
/// order), probing only the inner quarter of each patch so that no probe sits at the patch edge.
/// Unlike a random subset, a patch keeps the true local density, so the answer does not depend on
/// whether the cloud is a regular scan grid or scattered samples. Errors for fewer than 2 points
/// or when every point coincides.
pub fn spacing(points: &[[f64; 3]]) -> Result<f64> {
    let n = points.len();
    if n < 2 {
        return Err(Error::input(format!("cloud has {n} point(s); at least 2 are needed to measure its spacing")));
    }
    const WHOLE: usize = 40_000;
    const PATCH: usize = 10_000;
    let mut nn: Vec<f64> = Vec::new();
    if n <= WHOLE {
        let tree = KdTree::new(points)?;
        let stride = (n / 4000).max(1);
        let probes: Vec<[f64; 3]> = points.iter().step_by(stride).copied().collect();
        let (_, d) = tree.knn_batch(&probes, 2)?;
        nn.extend(d.chunks(2).map(|c| c[1]));
    } else {
        for s in 0..4 {
            let seed = points[n * s / 4 + n / 8];
            let mut order: Vec<(f64, usize)> = points
                .par_iter()
                .enumerate()
                .map(|(i, p)| ((p[0] - seed[0]).powi(2) + (p[1] - seed[1]).powi(2) + (p[2] - seed[2]).powi(2), i))
                .collect();
            order.select_nth_unstable_by(PATCH, |a, b| a.0.total_cmp(&b.0));
            order.truncate(PATCH);
            order.sort_unstable_by(|a, b| a.0.total_cmp(&b.0));
            let patch: Vec<[f64; 3]> = order.iter().map(|&(_, i)| points[i]).collect();
            let tree = KdTree::new(&patch)?;
            let (_, d) = tree.knn_batch(&patch[..PATCH / 4], 2)?;
            nn.extend(d.chunks(2).map(|c| c[1]));
        }
    }
    nn.retain(|v| *v > 0.0);
    if nn.is_empty() {
        return Err(Error::input("cloud: all points coincide; cannot measure a spacing"));
    }
    let mid = nn.len() / 2;
    nn.select_nth_unstable_by(mid, |a, b| a.total_cmp(b));
    Ok(nn[mid])
}

/// Voxel-grid downsampling: the centroid of the points in each occupied cube of edge `voxel`.
/// Returns the input unchanged when `voxel <= 0`. Output order follows the first point of each
/// voxel in input order, so the result is deterministic.
pub fn voxel_downsample(points: &[[f64; 3]], voxel: f64) -> Vec<[f64; 3]> {
    if !(voxel > 0.0) {
        return points.to_vec();
    }
    let inv = 1.0 / voxel;
    let mut cells: HashMap<(i64, i64, i64), usize> = HashMap::with_capacity(points.len() / 4 + 1);
    let mut sums: Vec<([f64; 3], u32)> = Vec::new();
    for p in points {
        let key = ((p[0] * inv).floor() as i64, (p[1] * inv).floor() as i64, (p[2] * inv).floor() as i64);
        let slot = *cells.entry(key).or_insert_with(|| {
            sums.push(([0.0; 3], 0));
            sums.len() - 1
        });
        let s = &mut sums[slot];
        for k in 0..3 {
            s.0[k] += p[k];
        }
        s.1 += 1;
    }
    sums.into_iter().map(|(s, c)| {
        let c = f64::from(c);
        [s[0] / c, s[1] / c, s[2] / c]
    }).collect()
}

/// Unit surface normals by principal component analysis of each point's `k` nearest neighbours
/// (the eigenvector of the smallest covariance eigenvalue). The sign is arbitrary (point-to-plane
/// residuals do not depend on it). A point whose neighbourhood is degenerate (all neighbours on a
/// line or coincident) gets the best available direction; it is never NaN.
pub fn pca_normals(tree: &KdTree, k: usize) -> Result<Vec<[f64; 3]>> {
    let pts = tree.points();
    let k = k.min(pts.len()).max(1);
    let (idx, _) = tree.knn_batch(pts, k)?;
    Ok(idx
        .par_chunks(k)
        .map(|nb| {
            let mut mean = Vector3::zeros();
            for &j in nb {
                mean += Vector3::from(pts[j]);
            }
            mean /= nb.len() as f64;
            let mut cov = Matrix3::zeros();
            for &j in nb {
                let d = Vector3::from(pts[j]) - mean;
                cov += d * d.transpose();
            }
            let eig = cov.symmetric_eigen();
            let i_min = eig.eigenvalues.imin();
            let n = eig.eigenvectors.column(i_min).into_owned();
            let norm = n.norm();
            if norm.is_finite() && norm > 0.0 {
                let n = n / norm;
                [n.x, n.y, n.z]
            } else {
                [0.0, 0.0, 1.0]
            }
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid(n: usize, h: f64) -> Vec<[f64; 3]> {
        let mut v = Vec::new();
        for i in 0..n {
            for j in 0..n {
                v.push([i as f64 * h, j as f64 * h, 0.0]);
            }
        }
        v
    }

    #[test]
    fn spacing_of_a_grid_is_its_pitch() {
        let h = spacing(&grid(50, 0.25)).unwrap();
        assert!((h - 0.25).abs() < 1e-12, "{h}");
        // The patch path of large clouds gives the same answer.
        let h = spacing(&grid(500, 0.1)).unwrap();
        assert!((h - 0.1).abs() < 1e-9, "{h}");
    }

    #[test]
    fn voxel_downsample_averages_each_cell() {
        let pts = vec![[0.1, 0.1, 0.1], [0.3, 0.3, 0.3], [1.5, 0.0, 0.0]];
        let d = voxel_downsample(&pts, 1.0);
        assert_eq!(d.len(), 2);
        assert!((d[0][0] - 0.2).abs() < 1e-12 && (d[1][0] - 1.5).abs() < 1e-12);
    }

    #[test]
    fn normals_of_a_plane_are_its_normal() {
        let tree = KdTree::new(&grid(20, 1.0)).unwrap();
        for n in pca_normals(&tree, 8).unwrap() {
            assert!((n[2].abs() - 1.0).abs() < 1e-9);
        }
    }
}
