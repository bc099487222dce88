//! A ray-casting-only triangle mesh for surfaces that are scanned once and then replaced (the
//! machined stock the simulated scanner rescans after every milling pass).
//!
//! [`crate::mesh::Mesh`] builds, besides parry3d's BVH, the pseudo-normals and the closed-surface
//! check that signed distances need; for a 0.4 M-triangle stock mesh that is about 8x the cost
//! of the BVH alone, and a scanner needs none of it: it only asks for the first hit of a ray
//! and whether a segment is crossed. [`RayMesh`] keeps the BVH only. Its answers are those of
//! [`crate::raycast::cast_rays`] / [`crate::raycast::segments_occluded`] on a [`crate::mesh::Mesh`]
//! of the same triangles (same parry3d triangle tests, same first-hit rule, same face numbering
//! in the caller's order, same winding-order normals); degenerate (zero-area) triangles are
//! dropped as `Mesh` drops them.
//!
//! Coordinates are mm in the mesh's own frame (the part frame P for a stock mesh).

use parry3d_f64::shape::TriMesh;

use crate::error::{Error, Result};
use crate::mesh;
use crate::raycast::{self, RayHit, RayHits};

/// A triangle mesh with a BVH and nothing else, for ray queries only (module docs).
#[derive(Clone)]
pub struct RayMesh {
    trimesh: TriMesh,
    /// For each kept triangle, its index in the faces given to [`RayMesh::new`].
    source_faces: Vec<u32>,
}

impl RayMesh {
    /// Build from vertices (mm) and triangles (indices into `vertices`); refuses empty input,
    /// non-finite vertices and out-of-range indices, and drops zero-area triangles (the same
    /// rule as [`crate::mesh::Mesh::new`]).
    pub fn new(vertices: &[[f64; 3]], faces: &[[u32; 3]]) -> Result<Self> {
        let (points, kept, source_faces) = mesh::kept_triangles(vertices, faces, "ray mesh", false)?;
        let trimesh = TriMesh::new(points, kept).map_err(|e| Error::Geometry(format!("ray mesh could not be built: {e:?}")))?;
        Ok(RayMesh { trimesh, source_faces })
    }

    /// Number of triangles kept.
    pub fn num_triangles(&self) -> usize {
        self.trimesh.num_triangles()
    }

    /// First hit of the ray from `origin` along `direction` (any non-zero length) within
    /// `max_dist_mm` (distance along the normalised direction, mm), or `None`.
    pub fn cast_ray(&self, origin: &[f64; 3], direction: &[f64; 3], max_dist_mm: f64) -> Option<RayHit> {
        raycast::first_hit(&self.trimesh, &|kept| self.source_faces[kept] as usize, origin, direction, max_dist_mm)
    }

    /// Every ray's first hit, in parallel; misses give NaN distance, face -1, NaN normal (the
    /// contract of [`crate::raycast::cast_rays`], including its input checks).
    pub fn cast_rays(&self, origins: &[[f64; 3]], directions: &[[f64; 3]], max_dist_mm: f64) -> Result<RayHits> {
        raycast::cast_rays_on(&self.trimesh, &|kept| self.source_faces[kept] as usize, origins, directions, max_dist_mm)
    }

    /// For each segment `starts[i] -> ends[i]`, whether the mesh crosses it at a distance in
    /// `(eps_mm, L - eps_mm)` from the start (the contract of
    /// [`crate::raycast::segments_occluded`]).
    pub fn segments_occluded(&self, starts: &[[f64; 3]], ends: &[[f64; 3]], eps_mm: f64) -> Result<Vec<bool>> {
        raycast::segments_occluded_on(&self.trimesh, starts, ends, eps_mm)
    }
}

impl std::fmt::Debug for RayMesh {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RayMesh").field("triangles", &self.num_triangles()).finish()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dexel::Stock;
    use crate::mesh::Mesh;

    /// A wavy stock surface, its mesh as the scanner gets it, and rays from all around.
    fn stock_and_rays() -> (Vec<[f64; 3]>, Vec<[u32; 3]>, Vec<[f64; 3]>, Vec<[f64; 3]>) {
        let (nt, nx) = (180, 60);
        let radii: Vec<f64> = (0..nt * nx)
            .map(|k| {
                let (j, i) = ((k / nx) as f64, (k % nx) as f64);
                20.0 + 0.7 * (0.21 * j).sin() * (0.17 * i).cos() + if (k / nx) % 37 == 3 { 1.5 } else { 0.0 }
            })
            .collect();
        let hf = Stock::from_radii(-15.0, 15.0, nt, nx, radii).unwrap();
        let (v, f) = hf.to_mesh(1, 1).unwrap();
        let mut o = Vec::new();
        let mut d = Vec::new();
        for k in 0..4000 {
            let a = k as f64 * 0.0137;
            let x = -18.0 + 36.0 * ((k * 7919) % 1000) as f64 / 1000.0;
            o.push([x, 40.0 * a.cos(), 40.0 * a.sin()]);
            d.push([0.3 * (a * 3.1).sin(), -a.cos() + 0.05 * (a * 5.3).cos(), -a.sin()]);
        }
        (v, f, o, d)
    }

    #[test]
    fn hits_equal_those_of_the_full_mesh() {
        let (v, f, o, d) = stock_and_rays();
        let full = Mesh::new(&v, &f).unwrap();
        let fast = RayMesh::new(&v, &f).unwrap();
        let a = crate::raycast::cast_rays(&full, &o, &d, 100.0).unwrap();
        let b = fast.cast_rays(&o, &d, 100.0).unwrap();
        let mut hits = 0;
        for i in 0..o.len() {
            let (da, db) = (a.distance_mm[i], b.distance_mm[i]);
            assert_eq!(da.is_nan(), db.is_nan(), "ray {i}: hit/miss differ");
            if da.is_nan() {
                continue;
            }
            hits += 1;
            assert!((da - db).abs() <= 1e-12, "ray {i}: {da} vs {db}");
            let dn: f64 = (0..3).map(|c| (a.normal[i][c] - b.normal[i][c]).abs()).sum();
            assert!(a.face[i] == b.face[i] || dn < 1e-9, "ray {i}: faces {} vs {}", a.face[i], b.face[i]);
        }
        assert!(hits > 3000, "only {hits} rays hit the stock");
        let ends: Vec<[f64; 3]> = o.iter().map(|p| [p[0], -p[1], -p[2]]).collect();
        let short: Vec<[f64; 3]> = o.iter().map(|p| [p[0], 1.05 * p[1], 1.05 * p[2]]).collect();
        for e in [&ends, &short] {
            let oa = crate::raycast::segments_occluded(&full, &o, e, 1e-3).unwrap();
            let ob = fast.segments_occluded(&o, e, 1e-3).unwrap();
            assert_eq!(oa, ob);
        }
    }

    #[test]
    fn bad_input_is_refused() {
        let v = vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]];
        assert!(RayMesh::new(&v, &[]).unwrap_err().to_string().contains("no faces"));
        assert!(RayMesh::new(&v, &[[0, 1, 7]]).unwrap_err().to_string().contains("face 0"));
        assert!(RayMesh::new(&v, &[[0, 0, 1]]).unwrap_err().to_string().contains("degenerate"));
        let m = RayMesh::new(&v, &[[0, 1, 2]]).unwrap();
        assert!(m.cast_rays(&[[0.0; 3]], &[[0.0; 3]], 1.0).unwrap_err().to_string().contains("zero vector"));
        assert!(m.cast_rays(&[[0.0; 3]], &[[0.0, 0.0, 1.0]], 0.0).is_err());
    }
}
