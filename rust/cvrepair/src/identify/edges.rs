//! Sharp edges of the CAD model, where a line scanner sees "small cavities mistaken as tiny
//! bumps": the edges whose two faces turn by more than a dihedral angle, sampled densely enough
//! that "near an edge" is a radius query against the samples.

use std::collections::HashMap;

use rayon::prelude::*;

use crate::mesh::Mesh;

/// End points (mesh frame, mm) of the edges of `mesh` whose two faces' normals differ by more
/// than `angle_deg`. Coincident vertices are merged first (an STL stores every triangle with
/// its own corners); an edge is considered only where exactly two faces share it. Ordered by
/// the merged vertex ids of the edge's ends.
///
/// The faces of each edge are found by sorting the (edge, face) records, not through a hash map
/// of per-edge lists (a third of the time of preparing the CAD before).
pub fn sharp_edge_segments(mesh: &Mesh, angle_deg: f64) -> Vec<[[f64; 3]; 2]> {
    let tm = &mesh.trimesh;
    let verts = tm.vertices();
    let ids = canonical_vertex_ids(verts);
    let mut uses: Vec<(u32, u32, u32)> = Vec::with_capacity(tm.indices().len() * 3);
    for (f, t) in tm.indices().iter().enumerate() {
        for k in 0..3 {
            let (a, b) = (ids[t[k] as usize], ids[t[(k + 1) % 3] as usize]);
            uses.push((a.min(b), a.max(b), f as u32));
        }
    }
    uses.par_sort_unstable();
    let cos_limit = angle_deg.to_radians().cos();
    let normal = |f: u32| tm.triangle(f).normal().map(|n| n.into_inner());
    let mut out = Vec::new();
    let mut start = 0;
    while start < uses.len() {
        let (a, b, f1) = uses[start];
        let mut end = start + 1;
        while end < uses.len() && (uses[end].0, uses[end].1) == (a, b) {
            end += 1;
        }
        if end - start == 2 {
            if let (Some(n1), Some(n2)) = (normal(f1), normal(uses[start + 1].2)) {
                // the angle between the normals exceeds the limit: its cosine is below the limit's
                if n1.dot(&n2).clamp(-1.0, 1.0) < cos_limit {
                    let (pa, pb) = (verts[a as usize], verts[b as usize]);
                    out.push([[pa.x, pa.y, pa.z], [pb.x, pb.y, pb.z]]);
                }
            }
        }
        start = end;
    }
    out
}

/// For each vertex, the index of the first vertex with bit-identical coordinates.
fn canonical_vertex_ids(verts: &[parry3d_f64::math::Point<f64>]) -> Vec<u32> {
    let mut canonical: HashMap<[u64; 3], u32> = HashMap::with_capacity(verts.len());
    verts
        .iter()
        .enumerate()
        .map(|(i, v)| *canonical.entry([v.x.to_bits(), v.y.to_bits(), v.z.to_bits()]).or_insert(i as u32))
        .collect()
}

/// Points at most `step_mm` apart along each segment, both ends included (`ceil(length / step)`
/// equal steps, at least one).
pub fn sample_segments(segments: &[[[f64; 3]; 2]], step_mm: f64) -> Vec<[f64; 3]> {
    let mut out = Vec::new();
    for [a, b] in segments {
        let len = ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2) + (b[2] - a[2]).powi(2)).sqrt();
        let n = ((len / step_mm).ceil() as usize).max(1);
        for k in 0..=n {
            let t = k as f64 / n as f64;
            out.push([a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]), a[2] + t * (b[2] - a[2])]);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_cube_has_twelve_sharp_edges_and_none_below_ninety_degrees() {
        let v = vec![
            [0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.0, 0.0],
            [0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [1.0, 1.0, 1.0], [0.0, 1.0, 1.0],
        ];
        let f = vec![
            [0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
            [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7],
        ];
        let m = Mesh::new(&v, &f).unwrap();
        assert_eq!(sharp_edge_segments(&m, 30.0).len(), 12);
        assert_eq!(sharp_edge_segments(&m, 95.0).len(), 0);
        let s = sample_segments(&[[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]], 0.3);
        assert_eq!(s.len(), 5);
        assert!((s[1][0] - 0.25).abs() < 1e-15);
    }
    /// The previous implementation (a hash map of per-edge face lists), the reference.
    /// End points (mesh frame, mm) of the edges of `mesh` whose two faces' normals differ by more
    /// than `angle_deg`. Coincident vertices are merged first (an STL stores every triangle with
    /// its own corners); an edge is considered only where exactly two faces share it.
    fn sharp_edge_segments_reference(mesh: &Mesh, angle_deg: f64) -> Vec<[[f64; 3]; 2]> {
        let tm = &mesh.trimesh;
        let verts = tm.vertices();
        let mut canonical: HashMap<[u64; 3], u32> = HashMap::with_capacity(verts.len());
        let ids: Vec<u32> = verts
            .iter()
            .enumerate()
            .map(|(i, v)| *canonical.entry([v.x.to_bits(), v.y.to_bits(), v.z.to_bits()]).or_insert(i as u32))
            .collect();
        let mut faces_of: HashMap<(u32, u32), Vec<u32>> = HashMap::with_capacity(tm.indices().len() * 3 / 2);
        for (f, t) in tm.indices().iter().enumerate() {
            for k in 0..3 {
                let (a, b) = (ids[t[k] as usize], ids[t[(k + 1) % 3] as usize]);
                faces_of.entry((a.min(b), a.max(b))).or_default().push(f as u32);
            }
        }
        let cos_limit = angle_deg.to_radians().cos();
        let normal = |f: u32| tm.triangle(f).normal().map(|n| n.into_inner());
        let mut out: Vec<([u32; 2], [[f64; 3]; 2])> = faces_of
            .iter()
            .filter(|(_, fs)| fs.len() == 2)
            .filter_map(|(&(a, b), fs)| {
                let (n1, n2) = (normal(fs[0])?, normal(fs[1])?);
                // the angle between the normals exceeds the limit: its cosine is below the limit's
                if n1.dot(&n2).clamp(-1.0, 1.0) < cos_limit {
                    let (pa, pb) = (verts[a as usize], verts[b as usize]);
                    Some(([a, b], [[pa.x, pa.y, pa.z], [pb.x, pb.y, pb.z]]))
                } else {
                    None
                }
            })
            .collect();
        // a stable order (the hash map's is not): by vertex ids
        out.sort_unstable_by_key(|(k, _)| *k);
        out.into_iter().map(|(_, s)| s).collect()
    }


    /// A closed surface of revolution about +x through the profile `(x, r)` (a closed
    /// polygon, counter-clockwise in the (x, r) half plane), `n` segments per turn, each
    /// triangle with its own three corners (as an STL stores it).
    fn revolved_soup(profile: &[(f64, f64)], n: usize) -> (Vec<[f64; 3]>, Vec<[u32; 3]>) {
        let at = |(x, r): (f64, f64), k: usize| {
            let t = 2.0 * std::f64::consts::PI * (k % n) as f64 / n as f64;
            [x, r * t.cos(), r * t.sin()]
        };
        let (mut v, mut f) = (Vec::new(), Vec::new());
        for i in 0..profile.len() {
            let (p, q) = (profile[i], profile[(i + 1) % profile.len()]);
            for k in 0..n {
                for tri in [[at(p, k), at(q, k), at(q, k + 1)], [at(p, k), at(q, k + 1), at(p, k + 1)]] {
                    let base = v.len() as u32;
                    v.extend_from_slice(&tri);
                    f.push([base, base + 1, base + 2]);
                }
            }
        }
        (v, f)
    }

    #[test]
    fn sorted_edge_records_give_the_hash_map_references_edges_in_its_order() {
        // a stepped pipe with a bore and a chamfer: rims of 90 and about 31 degrees
        let profile = [(0.0, 8.0), (90.0, 8.0), (90.0, 17.0), (60.0, 17.0), (55.0, 14.0), (40.0, 14.0), (40.0, 12.0), (0.0, 12.0)];
        let (v, f) = revolved_soup(&profile, 180);
        let m = Mesh::new(&v, &f).unwrap();
        for (angle, rims) in [(1.0, None), (20.0, Some(8)), (45.0, Some(6)), (89.0, Some(6)), (95.0, Some(0))] {
            let fast = sharp_edge_segments(&m, angle);
            assert_eq!(fast, sharp_edge_segments_reference(&m, angle), "angle {angle}");
            if let Some(rims) = rims {
                assert_eq!(fast.len(), rims * 180, "angle {angle}");
            }
        }
    }
}
