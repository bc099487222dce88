//! Signed distance of points to a triangle mesh.
//!
//! For a query point `p` the closest point `c` on the mesh is found with parry3d's BVH point
//! projection. The unsigned distance is `|p - c|`. The sign says on which side of the surface `p`
//! lies: **positive outside** the solid (excess material, to be milled away), **negative inside**
//! (missing material, to be added). Units are those of the inputs (mm in cvrepair), in the mesh's
//! own frame (the part frame P for a CAD model).
//!
//! ## Sign from pseudo-normals
//! The sign of `(p - c) . n` is only meaningful with the right normal `n` at `c`. When `c` lies
//! inside a face, `n` is that face's normal; when it lies on an edge or a vertex, a face normal can
//! give the wrong answer (near a sharp convex edge the normal cone is wider than either face's
//! half-space). Bærentzen and Aanæs (IEEE TVCG 2005) showed that the *angle-weighted pseudo-normal*
//! at a vertex, and the mean of the two face normals at an edge, always give the right sign on a
//! closed, consistently oriented 2-manifold. parry3d computes these pseudo-normals when the mesh is
//! built with the `ORIENTED` flag (see [`crate::mesh::Mesh`]) and uses them in its projection.
//!
//! ## Open or inconsistent meshes
//! On a mesh that is not closed (a CAD shell with a hole, a scanned patch) the sign is still right
//! where the closest point is inside a face or on an interior edge/vertex of a consistently
//! oriented region, but it is meaningless where the closest point lies on a *boundary* edge (the
//! point is "beside" the surface, not in front of or behind it) or on a non-manifold /
//! inconsistently wound edge. Such points are flagged `sign_reliable = false`; the caller warns
//! and reports where. On a closed oriented mesh every sign is reliable.

use std::collections::HashMap;

use nalgebra::{Point3, Vector3};
use parry3d_f64::query::{PointQuery, PointQueryWithLocation};
use parry3d_f64::shape::TrianglePointLocation;
use rayon::prelude::*;

use crate::error::{ensure_finite, Error, Result};
use crate::mesh::Mesh;

/// Per-point result of a signed-distance query, all in the mesh frame and units.
#[derive(Debug, Clone)]
pub struct SignedDistances {
    /// Signed distance from each point to the surface: > 0 outside, < 0 inside.
    pub distance: Vec<f64>,
    /// Closest point on the surface for each query point.
    pub closest: Vec<[f64; 3]>,
    /// Unit outward normal of the surface at the closest point (the face normal, or the
    /// pseudo-normal direction when the closest point is on an edge or vertex).
    pub normal: Vec<[f64; 3]>,
    /// Index of the triangle holding the closest point (parry's triangle order).
    pub triangle: Vec<u32>,
    /// False where the sign cannot be trusted (closest point on an open boundary edge or a
    /// non-manifold / inconsistently oriented edge or vertex).
    pub sign_reliable: Vec<bool>,
}

impl SignedDistances {
    /// Number of points whose sign is unreliable.
    pub fn num_unreliable(&self) -> usize {
        self.sign_reliable.iter().filter(|r| !**r).count()
    }
}

/// Which edges and vertices of a mesh carry unreliable signs: those on an edge that is not shared
/// by exactly two consistently wound triangles.
struct Trust {
    bad_edges: std::collections::HashSet<(u32, u32)>,
    bad_vertices: Vec<bool>,
}

impl Trust {
    fn new(mesh: &Mesh) -> Self {
        let indices = mesh.trimesh.indices();
        let nv = mesh.trimesh.vertices().len();
        if mesh.is_oriented() {
            return Trust { bad_edges: Default::default(), bad_vertices: vec![false; nv] };
        }
        let mut directed: HashMap<(u32, u32), u32> = HashMap::with_capacity(indices.len() * 3);
        for t in indices {
            for k in 0..3 {
                *directed.entry((t[k], t[(k + 1) % 3])).or_insert(0) += 1;
            }
        }
        let mut bad_edges = std::collections::HashSet::new();
        let mut bad_vertices = vec![false; nv];
        for (&(a, b), &n) in &directed {
            if n != 1 || directed.get(&(b, a)) != Some(&1) {
                bad_edges.insert((a.min(b), a.max(b)));
                bad_vertices[a as usize] = true;
                bad_vertices[b as usize] = true;
            }
        }
        Trust { bad_edges, bad_vertices }
    }

    fn reliable(&self, tri: [u32; 3], loc: &TrianglePointLocation, have_pseudo_normals: bool) -> bool {
        match *loc {
            TrianglePointLocation::OnFace(..) | TrianglePointLocation::OnSolid => true,
            // Without pseudo-normals an edge/vertex sign comes from one face normal only.
            _ if !have_pseudo_normals => false,
            TrianglePointLocation::OnEdge(i, _) => {
                // parry's edge numbering: 0 = AB, 1 = BC, 2 = AC.
                let (a, b) = match i {
                    0 => (tri[0], tri[1]),
                    1 => (tri[1], tri[2]),
                    _ => (tri[0], tri[2]),
                };
                !self.bad_edges.contains(&(a.min(b), a.max(b)))
            }
            TrianglePointLocation::OnVertex(i) => !self.bad_vertices[tri[i as usize] as usize],
        }
    }
}

/// Check a flat (N*3) coordinate buffer: not empty, length a multiple of 3, all finite.
pub(crate) fn check_points(points: &[f64], what: &str) -> Result<()> {
    if points.is_empty() {
        return Err(Error::input(format!("{what}: no points given; expected an (N, 3) array with N >= 1")));
    }
    if points.len() % 3 != 0 {
        return Err(Error::input(format!("{what}: buffer length {} is not a multiple of 3", points.len())));
    }
    ensure_finite(points, what)
}

/// The closest surface point of one query, in the mesh frame and units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SurfacePoint {
    /// Signed distance from the query to the surface: > 0 outside, < 0 inside.
    pub distance: f64,
    /// Closest point on the surface.
    pub closest: [f64; 3],
    /// Unit outward normal of the surface at the closest point (the face normal, or the
    /// pseudo-normal direction when the closest point is on an edge or vertex).
    pub normal: [f64; 3],
    /// Index of the triangle holding the closest point (parry's triangle order).
    pub triangle: u32,
    /// False where the sign cannot be trusted (see [`SignedDistances::sign_reliable`]).
    pub sign_reliable: bool,
}

/// Queries per chunk of [`for_each_signed_distance`]: large enough that the parallel work of a
/// chunk dwarfs its hand-over, small enough that a chunk's results stay a few MB.
pub const CHUNK_POINTS: usize = 1 << 16;

/// Signed distance of every point (flat row-major (N, 3) buffer, mesh frame and units) to
/// `mesh`; positive outside. Runs in parallel (rayon).
///
/// Errors: empty or non-finite `points`.
pub fn signed_distance(mesh: &Mesh, points: &[f64]) -> Result<SignedDistances> {
    check_points(points, "signed_distance points")?;
    let rows: &[[f64; 3]] = points.as_chunks::<3>().0;
    let n = rows.len();
    let mut out = SignedDistances {
        distance: vec![0.0; n],
        closest: vec![[0.0; 3]; n],
        normal: vec![[0.0; 3]; n],
        triangle: vec![0; n],
        sign_reliable: vec![true; n],
    };
    for_each_signed_distance(mesh, rows, |i, s| {
        out.distance[i] = s.distance;
        out.closest[i] = s.closest;
        out.normal[i] = s.normal;
        out.triangle[i] = s.triangle;
        out.sign_reliable[i] = s.sign_reliable;
    })?;
    Ok(out)
}

/// Signed distance of every point of `points` (mesh frame and units) to `mesh`, handed to
/// `visit(i, &surface_point)` once per input index `i`, in an order of the implementation's
/// choosing (Morton order of the points). The work runs in parallel in chunks of
/// [`CHUNK_POINTS`]; only one chunk's results are held at a time, so a caller that keeps what it
/// needs per point (the distance, a flag) into preallocated outputs never holds the closest
/// points and normals of the whole cloud.
///
/// Errors: empty or non-finite `points`.
pub fn for_each_signed_distance(mesh: &Mesh, points: &[[f64; 3]], mut visit: impl FnMut(usize, &SurfacePoint)) -> Result<()> {
    check_points(points.as_flattened(), "signed_distance points")?;
    let trust = Trust::new(mesh);
    // Query in Morton order. Consecutive points in that order are close, so a run of RUN of
    // them shares one candidate set: with c the run's centroid, R its radius and d_c the
    // distance from c to the mesh, every point p of the run has its closest point within
    // |p - c| + d_c <= R + d_c of p, hence within d_c + 2 R of c. The triangles whose boxes meet
    // that cube (one BVH box query per run) are scanned in order of their box distance to c and
    // the scan stops once that distance, less |p - c|, exceeds the best so far: the result is
    // the exact closest triangle, as an unbounded search finds it. RUN changes only the speed.
    const RUN: usize = 64;
    let order = crate::icp::prep::morton_order(points);
    let trust = &trust;
    let mut results: Vec<SurfacePoint> = Vec::with_capacity(CHUNK_POINTS);
    for chunk in order.chunks(CHUNK_POINTS) {
        results.clear();
        results.par_extend(chunk.par_chunks(RUN).flat_map_iter(|run| run_distances(mesh, trust, points, run)));
        for (&i, s) in chunk.iter().zip(&results) {
            visit(i, s);
        }
    }
    Ok(())
}

/// Candidate triangles of a run beyond which each of its points is searched on its own.
const SPARSE_RUN_CANDIDATES: usize = 256;

/// The closest surface points of one Morton run of queries (indices into `points`), in order.
fn run_distances(mesh: &Mesh, trust: &Trust, points: &[[f64; 3]], run: &[usize]) -> Vec<SurfacePoint> {
    let tm = &mesh.trimesh;
    let pts: Vec<Point3<f64>> = run.iter().map(|&i| Point3::new(points[i][0], points[i][1], points[i][2])).collect();
    let c = Point3::from(pts.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / pts.len() as f64);
    let radius = pts.iter().map(|p| (p - c).norm()).fold(0.0, f64::max);
    let (pc, _) = tm.project_local_point_and_get_location(&c, false);
    let reach = (c - pc.point).norm() + 2.0 * radius;
    let reach = reach * (1.0 + 1e-9) + 1e-12 * (1.0 + c.coords.norm());
    let half = Vector3::repeat(reach);
    let cube = parry3d_f64::bounding_volume::Aabb::new(c - half, c + half);
    let ids: Vec<u32> = tm.bvh().intersect_aabb(&cube).take(SPARSE_RUN_CANDIDATES + 1).collect();
    let mut out = Vec::with_capacity(pts.len());
    // A sparse run (a scan a few mm between points, a finely meshed CAD) has so many candidates
    // that each point would scan most of them: one BVH query per point is then far cheaper (36 k
    // rescan points on a 112 k-triangle CAD: 0.3 s against 9 s) and gives the same exact closest
    // point. Each query is bounded by the distance to a surface point already known near it (the
    // centroid's closest point, the previous point's), which prunes most of the BVH.
    if ids.len() > SPARSE_RUN_CANDIDATES {
        let mut previous: Option<[f64; 3]> = None;
        for p in &pts {
            let mut upper = (p - pc.point).norm();
            if let Some(q) = previous {
                upper = upper.min((p - Point3::from(q)).norm());
            }
            let s = lone_surface_point(mesh, trust, p, upper);
            previous = Some(s.closest);
            out.push(s);
        }
        return out;
    }
    let mut cands: Vec<(f64, u32)> = ids.iter().map(|&t| (tm.triangle(t).local_aabb().distance_to_local_point(&c, true), t)).collect();
    cands.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    out.extend(pts.iter().map(|&p| {
        let dpc = (p - c).norm();
        let mut best: Option<(f64, u32, parry3d_f64::query::PointProjection, TrianglePointLocation)> = None;
        for &(lb, t) in &cands {
            if let Some((d, ..)) = best {
                if lb - dpc > d {
                    break;
                }
            }
            let (proj, loc) = tm.triangle(t).project_local_point_and_get_location(&p, false);
            let d = (p - proj.point).norm();
            if best.as_ref().is_none_or(|b| d < b.0) {
                best = Some((d, t, proj, loc));
            }
        }
        // The run's cube always holds a triangle (the centroid's closest one); the guard keeps a
        // numerically empty cube from ever panicking.
        let Some((_, t, mut proj, loc)) = best else {
            return lone_surface_point(mesh, trust, &p, (p - pc.point).norm());
        };
        // the inside test of parry's mesh projection: pseudo-normal of the feature
        if let Some(pn) = tm.pseudo_normals_if_oriented() {
            let n = match loc {
                TrianglePointLocation::OnFace(..) | TrianglePointLocation::OnSolid => Some(tm.triangle(t).scaled_normal()),
                TrianglePointLocation::OnEdge(i, _) => pn.edges_pseudo_normal.get(t as usize).map(|e| e[i as usize]),
                TrianglePointLocation::OnVertex(i) => pn.vertices_pseudo_normal.get(tm.indices()[t as usize][i as usize] as usize).copied(),
            };
            if let Some(n) = n {
                proj.is_inside = (p - proj.point).dot(&n) <= 0.0;
            }
        }
        surface_point(mesh, trust, &p, proj, t, loc)
    }));
    out
}

/// The closest surface point of `p` searched on its own in the whole mesh, `upper` an upper
/// bound of its distance to the mesh (the distance to any point of the surface).
///
/// parry's BVH search visits nodes depth first, nearer child first, and prunes a node whose box
/// is not strictly nearer than the best so far; starting that best at `upper` (widened, so the
/// closest triangle itself is never pruned) only prunes nodes that cannot hold the closest
/// triangle or one tied with it, so it returns the triangle the unbounded search returns, bit
/// for bit (tested). Should the bound fail to hold, the unbounded search is run.
fn lone_surface_point(mesh: &Mesh, trust: &Trust, p: &Point3<f64>, upper: f64) -> SurfacePoint {
    let tm = &mesh.trimesh;
    let max_dist = upper * (1.0 + 1e-9) + 1e-9 * (1.0 + p.coords.amax());
    let (proj, (t, loc)) = tm
        .project_local_point_and_get_location_with_max_dist(p, false, max_dist)
        .unwrap_or_else(|| tm.project_local_point_and_get_location(p, false));
    surface_point(mesh, trust, p, proj, t, loc)
}

/// The reported surface point of query `p` from its closest point `proj` (with parry's inside
/// flag, from the feature's pseudo-normal) on triangle `tri_id`, at feature `loc`.
fn surface_point(mesh: &Mesh, trust: &Trust, p: &Point3<f64>, proj: parry3d_f64::query::PointProjection, tri_id: u32, loc: TrianglePointLocation) -> SurfacePoint {
    let tm = &mesh.trimesh;
    let have_pseudo = tm.pseudo_normals_if_oriented().is_some();
    let tri = tm.indices()[tri_id as usize];
    let diff: Vector3<f64> = p - proj.point;
    let dist = diff.norm();
    let face_n = tm.triangle(tri_id).normal().map(|n| n.into_inner()).unwrap_or_else(Vector3::z);
    let inside = if have_pseudo { proj.is_inside } else { diff.dot(&face_n) < 0.0 };
    // The surface normal at c: the unit direction to p when p is off the surface (it lies
    // in the normal cone at c), oriented outward; the face normal when p is on the surface.
    let normal = if dist > 1e-12 * (1.0 + p.coords.norm()) {
        let d = diff / dist;
        if inside {
            -d
        } else {
            d
        }
    } else {
        face_n
    };
    SurfacePoint {
        distance: if inside { -dist } else { dist },
        closest: [proj.point.x, proj.point.y, proj.point.z],
        normal: [normal.x, normal.y, normal.z],
        triangle: tri_id,
        sign_reliable: trust.reliable(tri, &loc, have_pseudo),
    }
}

/// The closest point of triangle `triangle` of `mesh` to `p` (mesh frame and units): for the
/// triangle [`for_each_signed_distance`] reported for `p`, bit for bit the `closest` it reported
/// (both are the same projection onto that triangle), so a caller may keep the triangle index
/// (4 bytes) instead of the point (24) and recover it when needed.
pub fn closest_on_triangle(mesh: &Mesh, triangle: u32, p: &[f64; 3]) -> [f64; 3] {
    let q = Point3::new(p[0], p[1], p[2]);
    let (proj, _) = mesh.trimesh.triangle(triangle).project_local_point_and_get_location(&q, false);
    [proj.point.x, proj.point.y, proj.point.z]
}

/// Closest point on `mesh` to `p` within `max_dist`, with the unit face normal of the triangle
/// holding it (the plane used by point-to-plane ICP against a mesh). `None` beyond `max_dist`.
pub fn closest_point_with_normal(mesh: &Mesh, p: &Point3<f64>, max_dist: f64) -> Option<(Point3<f64>, Vector3<f64>)> {
    let tm = &mesh.trimesh;
    let (proj, (tri_id, _loc)) = tm.project_local_point_and_get_location_with_max_dist(p, false, max_dist)?;
    let n = tm.triangle(tri_id).normal()?.into_inner();
    Some((proj.point, n))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Axis-aligned box [0,a]x[0,b]x[0,c], outward-wound.
    fn boxmesh(a: f64, b: f64, c: f64) -> Mesh {
        let v = vec![
            [0.0, 0.0, 0.0], [a, 0.0, 0.0], [a, b, 0.0], [0.0, b, 0.0],
            [0.0, 0.0, c], [a, 0.0, c], [a, b, c], [0.0, b, c],
        ];
        let f = vec![
            [0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
            [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7],
        ];
        Mesh::new(&v, &f).unwrap()
    }

    /// Exact signed distance to the box [0,a]x[0,b]x[0,c].
    fn box_sdf(p: [f64; 3], s: [f64; 3]) -> f64 {
        let q: Vec<f64> = (0..3).map(|i| (p[i] - s[i] / 2.0).abs() - s[i] / 2.0).collect();
        let outside = q.iter().map(|v| v.max(0.0).powi(2)).sum::<f64>().sqrt();
        let inside = q.iter().cloned().fold(f64::MIN, f64::max).min(0.0);
        outside + inside
    }

    #[test]
    fn box_distances_match_the_analytic_sdf_including_edges_and_corners() {
        let s = [2.0, 3.0, 5.0];
        let m = boxmesh(s[0], s[1], s[2]);
        assert!(m.is_oriented());
        // Points in a grid around the box: inside, face regions, edge regions, corner regions.
        let mut pts = Vec::new();
        for i in 0..9 {
            for j in 0..9 {
                for k in 0..9 {
                    pts.extend_from_slice(&[-1.3 + 0.57 * i as f64, -1.1 + 0.66 * j as f64, -1.7 + 1.05 * k as f64]);
                }
            }
        }
        let r = signed_distance(&m, &pts).unwrap();
        assert_eq!(r.num_unreliable(), 0);
        for (i, q) in pts.chunks(3).enumerate() {
            let want = box_sdf([q[0], q[1], q[2]], s);
            assert!((r.distance[i] - want).abs() < 1e-9, "point {q:?}: got {} want {want}", r.distance[i]);
        }
    }

    #[test]
    fn open_mesh_flags_points_beside_its_boundary() {
        // A single square (z = 0, normal +z), open at all four edges.
        let v = vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.0, 0.0]];
        let f = vec![[0, 1, 2], [0, 2, 3]];
        let m = Mesh::new(&v, &f).unwrap();
        assert!(!m.is_oriented());
        let pts = [0.3, 0.4, 0.2, 0.6, 0.5, -0.1, 2.0, 0.5, 0.3];
        let r = signed_distance(&m, &pts).unwrap();
        assert!((r.distance[0] - 0.2).abs() < 1e-12 && r.sign_reliable[0]);
        assert!((r.distance[1] + 0.1).abs() < 1e-12 && r.sign_reliable[1]);
        assert!(!r.sign_reliable[2], "a point beyond the open edge has no meaningful side");
        assert!((r.distance[2].abs() - (1.0f64 + 0.09).sqrt()).abs() < 1e-12);
    }

    #[test]
    fn run_candidate_search_equals_an_unbounded_search_everywhere() {
        // A finely tessellated sphere (many candidate triangles per query) and points scattered
        // from deep inside to far outside, in random order (so consecutive Morton neighbours are
        // sometimes far apart): every distance, sign and closest point equals the unbounded
        // BVH projection of each point on its own.
        let (n_lat, n_lon, r) = (60usize, 120usize, 10.0);
        let mut v = vec![[0.0, 0.0, r], [0.0, 0.0, -r]];
        for i in 1..n_lat {
            let th = std::f64::consts::PI * i as f64 / n_lat as f64;
            for j in 0..n_lon {
                let ph = 2.0 * std::f64::consts::PI * j as f64 / n_lon as f64;
                v.push([r * th.sin() * ph.cos(), r * th.sin() * ph.sin(), r * th.cos()]);
            }
        }
        let idx = |i: usize, j: usize| (2 + (i - 1) * n_lon + (j % n_lon)) as u32;
        let mut f = Vec::new();
        for j in 0..n_lon {
            f.push([0, idx(1, j), idx(1, j + 1)]);
            f.push([1, idx(n_lat - 1, j + 1), idx(n_lat - 1, j)]);
            for i in 1..n_lat - 1 {
                f.push([idx(i, j), idx(i + 1, j), idx(i + 1, j + 1)]);
                f.push([idx(i, j), idx(i + 1, j + 1), idx(i, j + 1)]);
            }
        }
        let mesh = Mesh::new(&v, &f).unwrap();
        assert!(mesh.is_oriented());
        let mut state = 12345u64;
        let mut rnd = || {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        let mut pts = Vec::new();
        for _ in 0..20_000 {
            let rad = r * (0.2 + 1.6 * rnd());
            let (th, ph) = ((2.0 * rnd() - 1.0).acos(), 2.0 * std::f64::consts::PI * rnd());
            pts.extend([rad * th.sin() * ph.cos(), rad * th.sin() * ph.sin(), rad * th.cos()]);
        }
        let sd = signed_distance(&mesh, &pts).unwrap();
        let tm = &mesh.trimesh;
        for (k, q) in pts.chunks(3).enumerate() {
            let p = Point3::new(q[0], q[1], q[2]);
            let (proj, _) = tm.project_local_point_and_get_location(&p, false);
            let d = (p - proj.point).norm();
            let want = if proj.is_inside { -d } else { d };
            assert!((sd.distance[k] - want).abs() <= 1e-12, "point {k}: {} vs {want}", sd.distance[k]);
            let c = sd.closest[k];
            assert!((Point3::new(c[0], c[1], c[2]) - proj.point).norm() <= 1e-9, "point {k}: closest point differs");
            // the reported triangle gives back the reported point, bit for bit (runs and lone points)
            assert_eq!(closest_on_triangle(&mesh, sd.triangle[k], &[q[0], q[1], q[2]]), c, "point {k}");
        }
        // the sphere's inside is negative, its outside positive
        assert!(sd.distance.iter().zip(pts.chunks(3)).all(|(d, q)| {
            let rho = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2]).sqrt();
            // facets sag by r (1 - cos(pi / 60)) = 0.014 mm below the sphere
            (rho - r).abs() < 0.02 || (rho < r) == (*d < 0.0)
        }));
    }

    /// A closed cylinder (radius `r`, x from 0 to `len`) of `n_lon` x `n_len` quads on its
    /// lateral surface and fans on its ends, outward-wound.
    fn cylinder(r: f64, len: f64, n_lon: usize, n_len: usize) -> Mesh {
        let mut v = Vec::new();
        for i in 0..=n_len {
            for j in 0..n_lon {
                let ph = 2.0 * std::f64::consts::PI * j as f64 / n_lon as f64;
                v.push([len * i as f64 / n_len as f64, r * ph.cos(), r * ph.sin()]);
            }
        }
        let (c0, c1) = (v.len() as u32, v.len() as u32 + 1);
        v.push([0.0, 0.0, 0.0]);
        v.push([len, 0.0, 0.0]);
        let id = |i: usize, j: usize| (i * n_lon + j % n_lon) as u32;
        let mut f = Vec::new();
        for i in 0..n_len {
            for j in 0..n_lon {
                f.push([id(i, j), id(i, j + 1), id(i + 1, j + 1)]);
                f.push([id(i, j), id(i + 1, j + 1), id(i + 1, j)]);
            }
        }
        for j in 0..n_lon {
            f.push([c0, id(0, j + 1), id(0, j)]);
            f.push([c1, id(n_len, j), id(n_len, j + 1)]);
        }
        Mesh::new(&v, &f).unwrap()
    }

    #[test]
    fn runs_on_a_finely_meshed_scan_surface_equal_the_unbounded_search_bit_for_bit() {
        // A scan-like lattice (0.1 mm pitch, +-20 um about the surface) on a finely meshed
        // cylinder (triangles of 0.01 mm^2, so both the shared-run search and the lone-point
        // search of sparse runs are taken): every distance, sign and closest point equals the
        // unbounded BVH projection bit for bit, and the reported triangle gives the point back.
        let mesh = cylinder(5.0, 10.0, 400, 40);
        assert!(mesh.is_oriented());
        let mut pts = Vec::new();
        let mut k = 0u64;
        for a in 0..300 {
            for b in 0..80 {
                k += 1;
                let wobble = 0.02 * (((k * 2654435761) % 1000) as f64 / 500.0 - 1.0);
                let (ph, x) = (a as f64 * 0.1 / 5.0, 1.0 + b as f64 * 0.1);
                let rho = 5.0 + wobble;
                pts.push([x, rho * ph.cos(), rho * ph.sin()]);
            }
        }
        let mut got = vec![None; pts.len()];
        for_each_signed_distance(&mesh, &pts, |i, s| got[i] = Some(*s)).unwrap();
        let tm = &mesh.trimesh;
        for (k, q) in pts.iter().enumerate() {
            let s = got[k].unwrap();
            let p = Point3::new(q[0], q[1], q[2]);
            let (proj, _) = tm.project_local_point_and_get_location(&p, false);
            let d = (p - proj.point).norm();
            let want = if proj.is_inside { -d } else { d };
            assert_eq!(s.distance.to_bits(), want.to_bits(), "point {k}: {} vs {want}", s.distance);
            assert_eq!(s.closest, [proj.point.x, proj.point.y, proj.point.z], "point {k}");
            assert_eq!(closest_on_triangle(&mesh, s.triangle, q), s.closest, "point {k}");
        }
    }

    #[test]
    fn bounded_lone_search_returns_the_unbounded_searchs_triangle_bit_for_bit() {
        // Points whose closest point is shared by several triangles (just off every vertex and
        // edge midpoint of a cylinder, where 2 to 6 triangles tie), points on the surface, and
        // bounds from the tightest possible (the distance itself, as a repeated point gets) to a
        // loose one from a neighbouring vertex: the bounded search returns the triangle, point
        // and signed distance of the unbounded one, bit for bit.
        let mesh = cylinder(5.0, 10.0, 40, 10);
        assert!(mesh.is_oriented());
        let (tm, trust) = (&mesh.trimesh, Trust::new(&mesh));
        let verts = tm.vertices();
        let mut pts = Vec::new();
        for (k, v) in verts.iter().enumerate() {
            let u = Vector3::new(0.0, v.y, v.z).try_normalize(1e-12).unwrap_or(Vector3::x());
            for off in [0.0, 0.01, -0.01, 0.3] {
                pts.push((v + u * off, verts[(k + 1) % verts.len()]));
            }
        }
        for t in tm.indices() {
            let (a, b) = (verts[t[0] as usize], verts[t[1] as usize]);
            let mid = Point3::from((a.coords + b.coords) / 2.0);
            let u = Vector3::new(0.0, mid.y, mid.z).try_normalize(1e-12).unwrap_or(Vector3::x());
            pts.push((mid + u * 0.02, a));
            pts.push((mid - u * 0.02, b));
        }
        let mut tied = 0;
        for (k, (p, neighbour)) in pts.iter().enumerate() {
            let (proj, (t, _)) = tm.project_local_point_and_get_location(p, false);
            let d = (p - proj.point).norm();
            let want = if proj.is_inside { -d } else { d };
            tied += tm.indices().iter().enumerate().filter(|(u, _)| *u as u32 != t && (tm.triangle(*u as u32).distance_to_local_point(p, false) - d).abs() < 1e-12).count().min(1);
            for upper in [d, d * 1.5 + 0.1, (p - neighbour).norm()] {
                let s = lone_surface_point(&mesh, &trust, p, upper);
                assert_eq!(s.triangle, t, "point {k}, bound {upper}");
                assert_eq!(s.closest, [proj.point.x, proj.point.y, proj.point.z], "point {k}, bound {upper}");
                assert_eq!(s.distance.to_bits(), want.to_bits(), "point {k}, bound {upper}");
            }
        }
        assert!(tied > pts.len() / 2, "most points should have tied triangles: {tied} of {}", pts.len());
    }

    #[test]
    fn bad_points_are_refused() {
        let m = boxmesh(1.0, 1.0, 1.0);
        assert!(signed_distance(&m, &[]).unwrap_err().to_string().contains("no points"));
        assert!(signed_distance(&m, &[0.0, f64::NAN, 0.0]).unwrap_err().to_string().contains("not finite"));
    }
}
