//! Nearest-neighbour search in 3-D: a thin wrapper over kiddo's immutable k-d tree.
//!
//! A [`KdTree`] is built once per point set (coordinates in mm, in whatever frame the caller
//! uses; the tree does not care) and then answers, in parallel over the query points with rayon:
//! - the nearest point ([`KdTree::nearest`], [`KdTree::nearest_batch`]),
//! - the `k` nearest points sorted by distance ([`KdTree::knn`], [`KdTree::knn_batch`]),
//! - every point within a radius ([`KdTree::within`], [`KdTree::within_batch`]).
//!
//! ## Metric
//! kiddo searches with the squared Euclidean metric `d^2 = |p - q|^2`, which orders neighbours
//! exactly like the Euclidean distance and saves a square root per candidate. Every public
//! function here returns the **Euclidean distance in mm** (`sqrt(d^2)`), so results compare
//! directly against tolerances in mm; the one square root per *result* is negligible. Radius
//! arguments are Euclidean radii in mm and are squared before they reach kiddo. A radius search
//! is inclusive: a point at exactly `radius` is returned.
//!
//! ## Ties and duplicates
//! Points at equal distance are returned in an unspecified but deterministic order for a given
//! tree. Duplicate points are allowed (scans often contain exact repeats after quantization).
//!
//! ## Example
//! ```
//! use cvrepair::knn::KdTree;
//!
//! let points = vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 3.0]];
//! let tree = KdTree::new(&points).unwrap();
//! let (index, dist_mm) = tree.nearest(&[0.9, 0.1, 0.0]);
//! assert_eq!(index, 1);
//! assert!((dist_mm - (0.01f64 + 0.01).sqrt()).abs() < 1e-12);
//!
//! let two = tree.knn(&[0.0, 0.0, 0.0], 2).unwrap();
//! assert_eq!(two.iter().map(|n| n.0).collect::<Vec<_>>(), vec![0, 1]);
//! assert_eq!(tree.within(&[0.0, 0.0, 0.0], 2.0).len(), 3); // radius is inclusive
//! ```

use std::num::NonZeroUsize;

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;

use crate::error::{Error, Result};

/// Build once, query many: a 3-D k-d tree over `f64` points (mm), indices into the input slice.
pub struct KdTree {
    tree: ImmutableKdTree<f64, 3>,
    points: Vec<[f64; 3]>,
}

/// Validate a set of 3-D points: non-empty when `non_empty`, every coordinate finite.
fn check_points(points: &[[f64; 3]], what: &str) -> Result<()> {
    if let Some(i) = points.iter().position(|p| p.iter().any(|c| !c.is_finite())) {
        return Err(Error::input(format!(
            "{what}: point {i} = {:?} is not finite; expected finite coordinates in mm (drop invalid points first)",
            points[i]
        )));
    }
    Ok(())
}

impl KdTree {
    /// Build the tree over `points` (mm). Refuses an empty set, non-finite coordinates and more
    /// than `u32::MAX` points (kiddo stores `u32` indices).
    pub fn new(points: &[[f64; 3]]) -> Result<Self> {
        if points.is_empty() {
            return Err(Error::input("KdTree: no points given; expected at least one (N, 3) point"));
        }
        if points.len() >= u32::MAX as usize {
            return Err(Error::input(format!(
                "KdTree: {} points exceed the supported maximum of {}",
                points.len(),
                u32::MAX - 1
            )));
        }
        check_points(points, "KdTree points")?;
        let tree = ImmutableKdTree::<f64, 3>::new_from_slice(points)
            .map_err(|e| Error::input(format!("KdTree: construction failed: {e}")))?;
        Ok(KdTree { tree, points: points.to_vec() })
    }

    /// Number of points in the tree.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// Always false: an empty tree cannot be built.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// The points the tree was built on, in input order (mm).
    pub fn points(&self) -> &[[f64; 3]] {
        &self.points
    }

    /// Nearest point to `query`: `(index, Euclidean distance in mm)`.
    pub fn nearest(&self, query: &[f64; 3]) -> (usize, f64) {
        let r = self.tree.query(query).nearest_one::<SquaredEuclidean<f64>>().execute();
        (r.item as usize, r.distance.sqrt())
    }

    /// The `k` nearest points to `query`, nearest first: `(index, distance mm)` pairs.
    /// Errors when `k` is 0 or larger than the number of points.
    pub fn knn(&self, query: &[f64; 3], k: usize) -> Result<Vec<(usize, f64)>> {
        let k = self.check_k(k)?;
        Ok(self.knn_unchecked(query, k))
    }

    fn check_k(&self, k: usize) -> Result<NonZeroUsize> {
        if k > self.len() {
            return Err(Error::input(format!(
                "k = {k} neighbours requested but the tree holds only {} points; expected 1 <= k <= {}",
                self.len(),
                self.len()
            )));
        }
        NonZeroUsize::new(k).ok_or_else(|| Error::input("k must be >= 1 (number of neighbours)"))
    }

    fn knn_unchecked(&self, query: &[f64; 3], k: NonZeroUsize) -> Vec<(usize, f64)> {
        let found: Vec<_> = self.tree.query(query).nearest_n::<SquaredEuclidean<f64>>(k).execute();
        found.into_iter().map(|r| (r.item as usize, r.distance.sqrt())).collect()
    }

    /// Every point within `radius_mm` of `query` (inclusive), nearest first.
    pub fn within(&self, query: &[f64; 3], radius_mm: f64) -> Vec<(usize, f64)> {
        let found: Vec<_> = self
            .tree
            .query(query)
            .within::<SquaredEuclidean<f64>>(radius_mm * radius_mm)
            .execute();
        found.into_iter().map(|r| (r.item as usize, r.distance.sqrt())).collect()
    }

    /// Nearest point of every query, in parallel: `(indices (Q,), distances mm (Q,))`.
    /// Errors on a non-finite query (it names its row).
    pub fn nearest_batch(&self, queries: &[[f64; 3]]) -> Result<(Vec<usize>, Vec<f64>)> {
        check_points(queries, "queries")?;
        let pairs: Vec<(usize, f64)> = queries.par_iter().map(|q| self.nearest(q)).collect();
        Ok(pairs.into_iter().unzip())
    }

    /// The `k` nearest points of every query, in parallel, nearest first, flattened row-major:
    /// `(indices (Q*k,), distances mm (Q*k,))`; row `i` holds query `i`'s neighbours.
    pub fn knn_batch(&self, queries: &[[f64; 3]], k: usize) -> Result<(Vec<usize>, Vec<f64>)> {
        let k = self.check_k(k)?;
        check_points(queries, "queries")?;
        let mut indices = vec![0usize; queries.len() * k.get()];
        let mut dists = vec![0.0f64; queries.len() * k.get()];
        indices
            .par_chunks_mut(k.get())
            .zip(dists.par_chunks_mut(k.get()))
            .zip(queries.par_iter())
            .for_each(|((idx_row, dist_row), q)| {
                for (j, (i, d)) in self.knn_unchecked(q, k).into_iter().enumerate() {
                    idx_row[j] = i;
                    dist_row[j] = d;
                }
            });
        Ok((indices, dists))
    }

    /// Every point within `radius_mm` of each query, in parallel, in compressed-row form:
    /// `(offsets (Q+1,), indices, distances mm)`; query `i`'s neighbours, nearest first, are
    /// `indices[offsets[i]..offsets[i+1]]`.
    pub fn within_batch(
        &self,
        queries: &[[f64; 3]],
        radius_mm: f64,
    ) -> Result<(Vec<usize>, Vec<usize>, Vec<f64>)> {
        if !(radius_mm.is_finite() && radius_mm >= 0.0) {
            return Err(Error::input(format!(
                "radius_mm = {radius_mm}; expected a finite radius >= 0 in mm"
            )));
        }
        check_points(queries, "queries")?;
        let rows: Vec<Vec<(usize, f64)>> =
            queries.par_iter().map(|q| self.within(q, radius_mm)).collect();
        let mut offsets = Vec::with_capacity(rows.len() + 1);
        offsets.push(0usize);
        let total: usize = rows.iter().map(Vec::len).sum();
        let mut indices = Vec::with_capacity(total);
        let mut dists = Vec::with_capacity(total);
        for row in rows {
            for (i, d) in row {
                indices.push(i);
                dists.push(d);
            }
            offsets.push(indices.len());
        }
        Ok((offsets, indices, dists))
    }
}

impl std::fmt::Debug for KdTree {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("KdTree").field("points", &self.len()).finish()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Small deterministic generator (no rand dependency): xorshift64*.
    pub(crate) fn cloud(n: usize, seed: u64) -> Vec<[f64; 3]> {
        let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        let mut next = move || {
            s ^= s >> 12;
            s ^= s << 25;
            s ^= s >> 27;
            (s.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 / (1u64 << 53) as f64
        };
        (0..n).map(|_| [100.0 * next(), 50.0 * next(), 20.0 * next()]).collect()
    }

    fn brute(points: &[[f64; 3]], q: &[f64; 3]) -> Vec<(usize, f64)> {
        let mut all: Vec<(usize, f64)> = points
            .iter()
            .enumerate()
            .map(|(i, p)| (i, ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)).sqrt()))
            .collect();
        all.sort_by(|a, b| a.1.total_cmp(&b.1));
        all
    }

    #[test]
    fn knn_matches_brute_force_distances() {
        let pts = cloud(3000, 1);
        let queries = cloud(200, 2);
        let tree = KdTree::new(&pts).unwrap();
        let (idx, dist) = tree.knn_batch(&queries, 8).unwrap();
        for (qi, q) in queries.iter().enumerate() {
            let truth = brute(&pts, q);
            for j in 0..8 {
                assert!((dist[qi * 8 + j] - truth[j].1).abs() < 1e-12);
                let p = pts[idx[qi * 8 + j]];
                let d = ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)).sqrt();
                assert!((d - dist[qi * 8 + j]).abs() < 1e-12);
            }
        }
        let (nidx, ndist) = tree.nearest_batch(&queries).unwrap();
        for (qi, q) in queries.iter().enumerate() {
            assert!((ndist[qi] - brute(&pts, q)[0].1).abs() < 1e-12);
            assert_eq!(nidx[qi], idx[qi * 8]);
        }
    }

    #[test]
    fn radius_search_is_inclusive_and_complete() {
        let pts = cloud(2000, 3);
        let tree = KdTree::new(&pts).unwrap();
        let queries = cloud(50, 4);
        let (off, idx, dist) = tree.within_batch(&queries, 7.5).unwrap();
        for (qi, q) in queries.iter().enumerate() {
            let truth: Vec<usize> = brute(&pts, q).into_iter().filter(|t| t.1 <= 7.5).map(|t| t.0).collect();
            let mut got: Vec<usize> = idx[off[qi]..off[qi + 1]].to_vec();
            assert!(dist[off[qi]..off[qi + 1]].windows(2).all(|w| w[0] <= w[1]));
            got.sort_unstable();
            let mut truth = truth;
            truth.sort_unstable();
            assert_eq!(got, truth);
        }
        let on_boundary = KdTree::new(&[[0.0, 0.0, 0.0], [3.0, 4.0, 0.0]]).unwrap();
        assert_eq!(on_boundary.within(&[0.0, 0.0, 0.0], 5.0).len(), 2);
    }

    #[test]
    fn duplicates_and_bad_input() {
        let dup = vec![[1.0, 2.0, 3.0]; 500];
        let tree = KdTree::new(&dup).unwrap();
        assert_eq!(tree.knn(&[0.0, 0.0, 0.0], 100).unwrap().len(), 100);
        assert_eq!(tree.within(&[1.0, 2.0, 3.0], 0.0).len(), 500);
        assert!(KdTree::new(&[]).unwrap_err().to_string().contains("no points"));
        let err = KdTree::new(&[[0.0, 0.0, 0.0], [f64::NAN, 0.0, 0.0]]).unwrap_err().to_string();
        assert!(err.contains("point 1"), "{err}");
        assert!(tree.knn(&[0.0; 3], 0).is_err());
        assert!(tree.knn(&[0.0; 3], 501).unwrap_err().to_string().contains("501"));
        assert!(tree.nearest_batch(&[[f64::INFINITY, 0.0, 0.0]]).is_err());
        assert!(tree.within_batch(&[[0.0; 3]], -1.0).is_err());
    }
}
