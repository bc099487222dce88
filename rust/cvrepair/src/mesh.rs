//! The validated triangle mesh every mesh query shares (ray casting, closest point, signed
//! distance, collision).
//!
//! A [`Mesh`] wraps parry3d's `TriMesh`, whose bounding-volume hierarchy is built once at
//! construction. Vertices are in mm in the mesh's own frame (for a CAD model, the part frame P).
//! Construction refuses empty, non-finite and out-of-range input, drops degenerate and duplicate
//! triangles (counting them, so callers can warn), and tries to compute the pseudo-normals that
//! make the sign of a distance reliable; when the mesh is not an oriented 2-manifold the mesh is
//! still usable for unsigned queries and [`Mesh::is_oriented`] says so.

use nalgebra::Point3;
use rayon::prelude::*;
use parry3d_f64::shape::{TriMesh, TriMeshFlags};

use crate::error::{Error, Result};

/// A triangle mesh with its BVH, in mm, in the frame its vertices are given in.
#[derive(Clone)]
pub struct Mesh {
    /// The parry3d mesh (BVH, optional pseudo-normals).
    pub trimesh: TriMesh,
    /// Whether pseudo-normals (and so reliable inside/outside signs) are available.
    oriented: bool,
    /// Triangles dropped as degenerate (zero area) or duplicated at construction.
    dropped_triangles: usize,
    /// For each kept triangle, its index in the faces given to [`Mesh::new`].
    source_faces: Vec<u32>,
}

impl Mesh {
    /// Build a mesh from vertices (mm) and triangles (indices into `vertices`).
    ///
    /// Errors name the offending vertex or triangle: no triangles, a non-finite vertex, an index
    /// out of range, or every triangle degenerate.
    pub fn new(vertices: &[[f64; 3]], faces: &[[u32; 3]]) -> Result<Self> {
        let (points, kept, source_faces) = kept_triangles(vertices, faces, "mesh", true)?;
        let dropped_triangles = faces.len() - kept.len();
        let oriented_flags = TriMeshFlags::ORIENTED | TriMeshFlags::MERGE_DUPLICATE_VERTICES;
        match TriMesh::with_flags(points.clone(), kept.clone(), oriented_flags) {
            Ok(trimesh) if trimesh.pseudo_normals().is_some() => {
                let oriented = is_closed_and_consistent(trimesh.indices());
                Ok(Mesh { trimesh, oriented, dropped_triangles, source_faces })
            }
            _ => {
                let trimesh = TriMesh::new(points, kept)
                    .map_err(|e| Error::Geometry(format!("mesh could not be built: {e:?}")))?;
                Ok(Mesh { trimesh, oriented: false, dropped_triangles, source_faces })
            }
        }
    }

    /// True when pseudo-normals exist, so signed distances have reliable signs.
    pub fn is_oriented(&self) -> bool {
        self.oriented
    }

    /// Number of degenerate or duplicate triangles dropped at construction.
    pub fn dropped_triangles(&self) -> usize {
        self.dropped_triangles
    }

    /// Number of triangles kept.
    pub fn num_triangles(&self) -> usize {
        self.trimesh.num_triangles()
    }

    /// Index, in the faces given to [`Mesh::new`], of kept triangle `kept` (parry's numbering).
    /// Queries report faces in the caller's numbering through this map.
    pub fn source_face(&self, kept: usize) -> usize {
        self.source_faces[kept] as usize
    }
}

/// Validate `vertices` (mm) and `faces` and keep the triangles a BVH can use: errors (naming
/// the mesh as `what`) for no faces, a non-finite vertex, an index out of range or every
/// triangle degenerate; zero-area triangles are dropped, and with `drop_duplicates` also every
/// repeat of a vertex triple. Returns the points, the kept triangles and, for each, its index in
/// `faces`.
pub(crate) fn kept_triangles(
    vertices: &[[f64; 3]],
    faces: &[[u32; 3]],
    what: &str,
    drop_duplicates: bool,
) -> Result<(Vec<Point3<f64>>, Vec<[u32; 3]>, Vec<u32>)> {
    if faces.is_empty() {
        return Err(Error::Geometry(format!("{what} has no faces; expected at least one triangle")));
    }
    if let Some(i) = vertices.iter().position(|v| v.iter().any(|c| !c.is_finite())) {
        return Err(Error::Geometry(format!("{what} vertex {i} is not finite: {:?}", vertices[i])));
    }
    let nv = vertices.len() as u64;
    if let Some(i) = faces.iter().position(|f| f.iter().any(|&k| u64::from(k) >= nv)) {
        return Err(Error::Geometry(format!(
            "{what} face {i} = {:?} indexes a vertex >= the {nv} vertices given",
            faces[i]
        )));
    }
    let points: Vec<Point3<f64>> = vertices.iter().map(|v| Point3::new(v[0], v[1], v[2])).collect();
    let mut kept: Vec<[u32; 3]> = Vec::with_capacity(faces.len());
    let mut source_faces: Vec<u32> = Vec::with_capacity(faces.len());
    let mut seen = std::collections::HashSet::with_capacity(if drop_duplicates { faces.len() } else { 0 });
    for (fi, f) in faces.iter().enumerate() {
        let (a, b, c) = (points[f[0] as usize], points[f[1] as usize], points[f[2] as usize]);
        let area2 = (b - a).cross(&(c - a)).norm();
        let scale = (b - a).norm().max((c - a).norm()).max(1e-300);
        if area2 <= 1e-12 * scale * scale {
            continue;
        }
        if drop_duplicates {
            let mut key = *f;
            key.sort_unstable();
            if !seen.insert(key) {
                continue;
            }
        }
        kept.push(*f);
        source_faces.push(fi as u32);
    }
    if kept.is_empty() {
        return Err(Error::Geometry(format!(
            "all {} {what} faces are degenerate (zero area); expected real triangles",
            faces.len()
        )));
    }
    Ok((points, kept, source_faces))
}

/// A closed, consistently oriented surface has every directed edge exactly once and its
/// reverse exactly once; only then do pseudo-normal signs mean inside/outside everywhere.
fn is_closed_and_consistent(indices: &[[u32; 3]]) -> bool {
    // sorted directed edges instead of a hash map of their counts: each must occur once, and
    // the set of reversed edges must be the same set
    let mut directed: Vec<(u32, u32)> = indices.iter().flat_map(|t| [(t[0], t[1]), (t[1], t[2]), (t[2], t[0])]).collect();
    directed.par_sort_unstable();
    if directed.windows(2).any(|w| w[0] == w[1]) {
        return false;
    }
    let mut reversed: Vec<(u32, u32)> = directed.iter().map(|&(a, b)| (b, a)).collect();
    reversed.par_sort_unstable();
    directed == reversed
}

/// A triangle mesh as a file stores it: vertices (mm, the file's own frame) and triangles.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct MeshData {
    /// Vertices, mm (for an STL: three per triangle, in file order, as `trimesh` loads it
    /// without processing).
    pub vertices: Vec<[f64; 3]>,
    /// Triangles, indices into `vertices`.
    pub faces: Vec<[u32; 3]>,
}

impl MeshData {
    /// The hex SHA-256 of the arrays as the Python `PreparedCad` hashes them (the numpy shape's
    /// repr, then the little-endian float64 vertices; the same for the int64 faces), so both
    /// layers name one CAD content by one key (`defects.json`'s `source.cad_sha256`).
    #[cfg(feature = "hdf5")]
    pub fn sha256(&self) -> String {
        use sha2::{Digest, Sha256};
        let mut h = Sha256::new();
        h.update(format!("({}, 3)", self.vertices.len()).as_bytes());
        for v in &self.vertices {
            for c in v {
                h.update(c.to_le_bytes());
            }
        }
        h.update(format!("({}, 3)", self.faces.len()).as_bytes());
        for f in &self.faces {
            for &k in f {
                h.update(i64::from(k).to_le_bytes());
            }
        }
        h.finalize().iter().map(|b| format!("{b:02x}")).collect()
    }
}

/// Read a binary or ASCII STL (`stl_io`, feature `hdf5`) into vertices (mm, three per
/// triangle in file order, float32 widened to float64) and triangles. Errors name the file:
/// not readable, not an STL, no triangles, a non-finite coordinate.
#[cfg(feature = "hdf5")]
pub fn read_stl(path: &std::path::Path) -> Result<MeshData> {
    let shown = path.display();
    let mut file = std::fs::File::open(path).map_err(|e| Error::input(format!("{shown}: cannot read the mesh ({e})")))?;
    let reader = stl_io::create_stl_reader(&mut file).map_err(|e| Error::input(format!("{shown}: not an STL mesh ({e})")))?;
    let mut out = MeshData::default();
    for (i, tri) in reader.enumerate() {
        let tri = tri.map_err(|e| Error::input(format!("{shown}: cannot read triangle {i} ({e}); truncated or not an STL?")))?;
        let base = u32::try_from(out.vertices.len()).map_err(|_| Error::input(format!("{shown}: more than 2^32 vertices")))?;
        for v in tri.vertices {
            let p = [f64::from(v[0]), f64::from(v[1]), f64::from(v[2])];
            if p.iter().any(|c| !c.is_finite()) {
                return Err(Error::input(format!("{shown}: mesh has non-finite vertex coordinates (triangle {i}: {p:?})")));
            }
            out.vertices.push(p);
        }
        out.faces.push([base, base + 1, base + 2]);
    }
    if out.faces.is_empty() {
        return Err(Error::input(format!("{shown}: mesh has no triangles (expected a triangle mesh)")));
    }
    Ok(out)
}

impl std::fmt::Debug for Mesh {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Mesh")
            .field("triangles", &self.num_triangles())
            .field("vertices", &self.trimesh.vertices().len())
            .field("oriented", &self.oriented)
            .field("dropped_triangles", &self.dropped_triangles)
            .finish()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tetra() -> (Vec<[f64; 3]>, Vec<[u32; 3]>) {
        let v = vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        let f = vec![[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]];
        (v, f)
    }

    #[test]
    fn closed_tetrahedron_is_oriented() {
        let (v, f) = tetra();
        let m = Mesh::new(&v, &f).unwrap();
        assert!(m.is_oriented());
        assert_eq!(m.num_triangles(), 4);
    }

    #[test]
    fn bad_meshes_are_refused_with_a_reason() {
        let (v, _) = tetra();
        assert!(Mesh::new(&v, &[]).unwrap_err().to_string().contains("no faces"));
        assert!(Mesh::new(&v, &[[0, 1, 9]]).unwrap_err().to_string().contains("face 0"));
        assert!(Mesh::new(&v, &[[0, 0, 1]]).unwrap_err().to_string().contains("degenerate"));
        let mut bad = v.clone();
        bad[2][1] = f64::NAN;
        assert!(Mesh::new(&bad, &[[0, 1, 2]]).unwrap_err().to_string().contains("vertex 2"));
    }

    #[test]
    fn open_mesh_is_usable_but_not_oriented() {
        let (v, f) = tetra();
        let m = Mesh::new(&v, &f[..2]).unwrap();
        assert!(!m.is_oriented());
        assert_eq!(m.num_triangles(), 2);
    }
    /// The previous check (a hash map of directed-edge counts), the reference.
    fn is_closed_and_consistent_reference(indices: &[[u32; 3]]) -> bool {
        let mut directed = std::collections::HashMap::with_capacity(indices.len() * 3);
        for t in indices {
            for k in 0..3 {
                *directed.entry((t[k], t[(k + 1) % 3])).or_insert(0u32) += 1;
            }
        }
        directed.iter().all(|(&(a, b), &n)| n == 1 && directed.get(&(b, a)) == Some(&1))
    }

    #[test]
    fn sorted_edge_check_agrees_with_the_hash_map_reference() {
        let (_, f) = tetra();
        let mut cases: Vec<(Vec<[u32; 3]>, bool)> = vec![(f.clone(), true)];
        cases.push((f[1..].to_vec(), false)); // a hole
        let mut flipped = f.clone();
        flipped[0].swap(1, 2);
        cases.push((flipped, false)); // one face wound the other way
        let mut doubled = f.clone();
        doubled.push(f[0]);
        cases.push((doubled, false)); // a face twice
        let mut two = f.clone();
        two.extend(f.iter().map(|t| [t[0] + 4, t[1] + 4, t[2] + 4]));
        cases.push((two, true)); // two closed shells
        for (faces, expected) in cases {
            assert_eq!(is_closed_and_consistent(&faces), expected, "{faces:?}");
            assert_eq!(is_closed_and_consistent_reference(&faces), expected, "{faces:?}");
        }
    }
}
