//! Casting scanner rays against a triangle mesh (parry3d BVH), in parallel.
//!
//! All coordinates are in mm in the mesh's own frame (for a CAD model, the part frame P); the
//! caller transforms its rays into that frame first.
//!
//! ## Rays and distances
//! A ray is `p(t) = o + t * d / |d|`: directions need not be unit length, they are normalised
//! here, so the returned `t` (the "time of impact") is the **Euclidean distance in mm** from the
//! origin to the first surface crossed, whatever the length of `d`. Only hits with
//! `0 <= t <= max_dist_mm` count. Both sides of every triangle are hit (the mesh is treated as a
//! surface, not a solid: a ray starting inside a closed part finds the wall it leaves through).
//!
//! The normal reported with a hit is the unit geometric normal of the triangle hit,
//! `n = (b - a) x (c - a) / |.|` with its vertices in the mesh's winding order, so for a closed
//! outward-wound mesh it points out of the material whichever side the ray came from; the
//! incidence is `cos(angle) = -n . d/|d|` (negative when the ray hit the triangle's back).
//!
//! ## Occlusion of segments
//! [`segments_occluded`] answers "does anything lie strictly between two points?", which is how
//! the simulated camera checks that it sees the laser spot (triangulation shadowing). The segment
//! `s -> e` of length `L` is tested on the open interval `t in (eps, L - eps)` along
//! `(e - s)/L`: the `eps` margins keep the surface the lit point itself lies on (and the end the
//! camera sits at) from counting as an obstacle.

use nalgebra::{Point3, Vector3};
use parry3d_f64::query::{Ray, RayCast};
use parry3d_f64::shape::TriMesh;
use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::mesh::Mesh;

/// Rays per rayon task: enough to amortise scheduling, small enough to balance 2-64 cores.
const RAYS_PER_TASK: usize = 512;

/// First hit of one ray.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RayHit {
    /// Distance from the origin to the hit, mm.
    pub distance_mm: f64,
    /// Index of the triangle hit, in the faces given to [`Mesh::new`].
    pub face: usize,
    /// Unit geometric normal of that triangle (winding order), in the mesh frame.
    pub normal: [f64; 3],
}

/// Results of [`cast_rays`], one entry per ray, with misses marked explicitly.
#[derive(Debug, Clone, Default)]
pub struct RayHits {
    /// Distance to the first hit, mm; NaN for a miss.
    pub distance_mm: Vec<f64>,
    /// Triangle hit (caller's face numbering); -1 for a miss.
    pub face: Vec<i64>,
    /// Unit normal of the triangle hit; NaN for a miss.
    pub normal: Vec<[f64; 3]>,
}

fn check_rays(origins: &[[f64; 3]], directions: &[[f64; 3]], names: (&str, &str)) -> Result<()> {
    if origins.len() != directions.len() {
        return Err(Error::input(format!(
            "{} has {} rows but {} has {}; expected one per ray",
            names.0,
            origins.len(),
            names.1,
            directions.len()
        )));
    }
    for (name, rows) in [(names.0, origins), (names.1, directions)] {
        if let Some(i) = rows.iter().position(|p| p.iter().any(|c| !c.is_finite())) {
            return Err(Error::input(format!(
                "{name}: row {i} = {:?} is not finite; expected finite coordinates in mm",
                rows[i]
            )));
        }
    }
    Ok(())
}

/// First hit of the ray from `origin` along `direction` (any non-zero length) within
/// `max_dist_mm`, or `None`. Coordinates in the mesh frame, mm.
pub fn cast_ray(mesh: &Mesh, origin: &[f64; 3], direction: &[f64; 3], max_dist_mm: f64) -> Option<RayHit> {
    first_hit(&mesh.trimesh, &|kept| mesh.source_face(kept), origin, direction, max_dist_mm)
}

/// Cast every ray (row `i`: `origins[i]` along `directions[i]`) against `mesh`, in parallel.
///
/// Distances are in mm along the normalised direction (see the module docs); misses give NaN
/// distance, face -1 and NaN normal. Errors when the two arrays differ in length, hold a
/// non-finite value, a direction is zero, or `max_dist_mm` is not a positive number (infinity is
/// allowed: no limit).
pub fn cast_rays(
    mesh: &Mesh,
    origins: &[[f64; 3]],
    directions: &[[f64; 3]],
    max_dist_mm: f64,
) -> Result<RayHits> {
    cast_rays_on(&mesh.trimesh, &|kept| mesh.source_face(kept), origins, directions, max_dist_mm)
}

/// For each segment `starts[i] -> ends[i]` (mm, mesh frame), whether the mesh crosses it
/// strictly inside, i.e. at a distance in `(eps_mm, L - eps_mm)` from the start (module docs).
/// Segments no longer than `2 * eps_mm` are never occluded. Parallel over segments.
pub fn segments_occluded(mesh: &Mesh, starts: &[[f64; 3]], ends: &[[f64; 3]], eps_mm: f64) -> Result<Vec<bool>> {
    segments_occluded_on(&mesh.trimesh, starts, ends, eps_mm)
}

/// [`cast_ray`] on any parry3d mesh; `source_face` maps parry's triangle index to the caller's
/// face numbering (meshes drop degenerate triangles, so the two differ).
pub(crate) fn first_hit(
    trimesh: &TriMesh,
    source_face: &(dyn Fn(usize) -> usize + Sync),
    origin: &[f64; 3],
    direction: &[f64; 3],
    max_dist_mm: f64,
) -> Option<RayHit> {
    let d = Vector3::from(*direction);
    let len = d.norm();
    if len == 0.0 || !len.is_finite() {
        return None;
    }
    let ray = Ray::new(Point3::from(*origin), d / len);
    let hit = trimesh.cast_local_ray_and_get_normal(&ray, max_dist_mm, false)?;
    let n_tri = trimesh.num_triangles() as u32;
    let kept = match hit.feature {
        parry3d_f64::shape::FeatureId::Face(f) => (if f >= n_tri { f - n_tri } else { f }) as usize,
        // parry always reports a face for triangle meshes; a vertex/edge id would be a parry change.
        _ => return None,
    };
    let tri = trimesh.triangle(kept as u32);
    let n = (tri.b - tri.a).cross(&(tri.c - tri.a));
    let n = n / n.norm();
    Some(RayHit { distance_mm: hit.time_of_impact, face: source_face(kept), normal: [n.x, n.y, n.z] })
}

/// [`cast_rays`] on any parry3d mesh (see [`first_hit`] for `source_face`).
pub(crate) fn cast_rays_on(
    trimesh: &TriMesh,
    source_face: &(dyn Fn(usize) -> usize + Sync),
    origins: &[[f64; 3]],
    directions: &[[f64; 3]],
    max_dist_mm: f64,
) -> Result<RayHits> {
    check_rays(origins, directions, ("origins", "directions"))?;
    if max_dist_mm.is_nan() || max_dist_mm <= 0.0 {
        return Err(Error::input(format!(
            "max_toi = {max_dist_mm}; expected a positive maximum distance in mm (inf for no limit)"
        )));
    }
    if let Some(i) = directions.iter().position(|d| d.iter().all(|&c| c == 0.0)) {
        return Err(Error::input(format!("directions: row {i} is the zero vector; expected a non-zero direction")));
    }
    let n = origins.len();
    let mut out = RayHits { distance_mm: vec![f64::NAN; n], face: vec![-1; n], normal: vec![[f64::NAN; 3]; n] };
    out.distance_mm
        .par_chunks_mut(RAYS_PER_TASK)
        .zip(out.face.par_chunks_mut(RAYS_PER_TASK))
        .zip(out.normal.par_chunks_mut(RAYS_PER_TASK))
        .enumerate()
        .for_each(|(chunk, ((dist, face), normal))| {
            let base = chunk * RAYS_PER_TASK;
            for j in 0..dist.len() {
                if let Some(hit) = first_hit(trimesh, source_face, &origins[base + j], &directions[base + j], max_dist_mm) {
                    dist[j] = hit.distance_mm;
                    face[j] = hit.face as i64;
                    normal[j] = hit.normal;
                }
            }
        });
    Ok(out)
}

/// [`segments_occluded`] on any parry3d mesh.
pub(crate) fn segments_occluded_on(
    trimesh: &TriMesh,
    starts: &[[f64; 3]],
    ends: &[[f64; 3]],
    eps_mm: f64,
) -> Result<Vec<bool>> {
    check_rays(starts, ends, ("starts", "ends"))?;
    if !(eps_mm.is_finite() && eps_mm >= 0.0) {
        return Err(Error::input(format!("eps_mm = {eps_mm}; expected a finite margin >= 0 in mm")));
    }
    Ok(starts
        .par_iter()
        .zip(ends.par_iter())
        .with_min_len(RAYS_PER_TASK)
        .map(|(s, e)| {
            let (s, e) = (Vector3::from(*s), Vector3::from(*e));
            let d = e - s;
            let len = d.norm();
            if len <= 2.0 * eps_mm {
                return false;
            }
            let u = d / len;
            let ray = Ray::new(Point3::from(s + eps_mm * u), u);
            trimesh.intersects_local_ray(&ray, len - 2.0 * eps_mm)
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Axis-aligned box [-1, 1]^3 with outward winding; faces in a known order (2 per side).
    fn cube() -> Mesh {
        let v: Vec<[f64; 3]> = (0..8)
            .map(|i| [if i & 1 == 0 { -1.0 } else { 1.0 }, if i & 2 == 0 { -1.0 } else { 1.0 }, if i & 4 == 0 { -1.0 } else { 1.0 }])
            .collect();
        let f = vec![
            [0, 2, 1], [1, 2, 3], // z = -1
            [4, 5, 6], [5, 7, 6], // z = +1
            [0, 1, 4], [1, 5, 4], // y = -1
            [2, 6, 3], [3, 6, 7], // y = +1
            [0, 4, 2], [2, 4, 6], // x = -1
            [1, 3, 5], [3, 7, 5], // x = +1
        ];
        Mesh::new(&v, &f).unwrap()
    }

    #[test]
    fn rays_hit_the_box_at_the_right_distance_face_and_normal() {
        let m = cube();
        let origins = [[0.2, 0.3, 10.0], [0.2, 0.3, 0.0], [5.0, 5.0, 5.0], [-4.0, 0.1, -0.2]];
        // unnormalised directions: distances must still be in mm
        let dirs = [[0.0, 0.0, -7.0], [0.0, 0.0, 0.01], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]];
        let hits = cast_rays(&m, &origins, &dirs, 100.0).unwrap();
        assert!((hits.distance_mm[0] - 9.0).abs() < 1e-12);
        assert!(hits.face[0] == 2 || hits.face[0] == 3);
        assert_eq!(hits.normal[0], [0.0, 0.0, 1.0]);
        // from inside: the wall it leaves through, normal still outward
        assert!((hits.distance_mm[1] - 1.0).abs() < 1e-12);
        assert_eq!(hits.normal[1], [0.0, 0.0, 1.0]);
        assert!(hits.distance_mm[2].is_nan() && hits.face[2] == -1 && hits.normal[2][0].is_nan());
        assert!((hits.distance_mm[3] - 3.0).abs() < 1e-12);
        assert!(hits.face[3] == 8 || hits.face[3] == 9);
        assert_eq!(hits.normal[3], [-1.0, 0.0, 0.0]);
        // beyond max distance: a miss
        let far = cast_rays(&m, &origins[..1], &dirs[..1], 8.5).unwrap();
        assert!(far.distance_mm[0].is_nan());
    }

    #[test]
    fn segment_occlusion_uses_the_open_interval() {
        let m = cube();
        let starts = [[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [3.0, 0.0, 0.0], [0.0, 0.0, 1.0]];
        let ends = [[0.0, 0.0, 5.0], [0.0, 0.0, -5.0], [3.0, 0.0, 9.0], [0.0, 0.0, 1.0]];
        // 0: leaves the top face away from the box: free; 1: goes through the box: occluded;
        // 2: passes beside the box: free; 3: zero length: free
        let occ = segments_occluded(&m, &starts, &ends, 1e-6).unwrap();
        assert_eq!(occ, vec![false, true, false, false]);
    }

    #[test]
    fn bad_rays_are_refused() {
        let m = cube();
        assert!(cast_rays(&m, &[[0.0; 3]], &[], 1.0).unwrap_err().to_string().contains("1 rows"));
        let e = cast_rays(&m, &[[0.0, f64::NAN, 0.0]], &[[1.0, 0.0, 0.0]], 1.0).unwrap_err().to_string();
        assert!(e.contains("origins: row 0"), "{e}");
        assert!(cast_rays(&m, &[[0.0; 3]], &[[0.0; 3]], 1.0).unwrap_err().to_string().contains("zero"));
        assert!(cast_rays(&m, &[[0.0; 3]], &[[1.0, 0.0, 0.0]], f64::NAN).is_err());
        assert!(cast_rays(&m, &[[0.0; 3]], &[[1.0, 0.0, 0.0]], f64::INFINITY).is_ok());
        assert!(segments_occluded(&m, &[[0.0; 3]], &[[1.0; 3]], -1.0).is_err());
    }
}
