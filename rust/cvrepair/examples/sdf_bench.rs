//! Time the signed distance of a large cloud to a CAD mesh (`cvrepair::sdf`), for profiling:
//!
//!     cargo run --release -p cvrepair --example sdf_bench -- POINTS.f64 VERTS.f64 FACES.u32 [REPEATS] [REF.f64]
//!
//! Inputs are raw little-endian arrays (as numpy's `tofile` writes them): points and vertices
//! (N, 3) float64 (part frame P, mm), faces (F, 3) uint32. With `REF.f64` (N,) float64 the
//! distances are checked bit for bit against it (e.g. a previous build's output).
use std::time::Instant;

fn read_f64(path: &str) -> Vec<f64> {
    let b = std::fs::read(path).unwrap_or_else(|e| panic!("{path}: {e}"));
    b.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap())).collect()
}

fn main() {
    let a: Vec<String> = std::env::args().collect();
    if a.len() < 4 {
        eprintln!("usage: sdf_bench POINTS.f64 VERTS.f64 FACES.u32 [REPEATS] [REF.f64]");
        std::process::exit(2);
    }
    let pts = read_f64(&a[1]);
    let verts: Vec<[f64; 3]> = read_f64(&a[2]).chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
    let fb = std::fs::read(&a[3]).unwrap();
    let faces: Vec<[u32; 3]> = fb
        .chunks_exact(12)
        .map(|c| [0, 1, 2].map(|k| u32::from_le_bytes(c[4 * k..4 * k + 4].try_into().unwrap())))
        .collect();
    let repeats: usize = a.get(4).map(|s| s.parse().unwrap()).unwrap_or(3);
    let t = Instant::now();
    let mesh = cvrepair::mesh::Mesh::new(&verts, &faces).unwrap();
    println!("mesh: {} triangles, {:.3} s", faces.len(), t.elapsed().as_secs_f64());
    let rows: &[[f64; 3]] = pts.as_chunks::<3>().0;
    let mut dist = vec![0.0f64; rows.len()];
    for r in 0..repeats {
        let t = Instant::now();
        cvrepair::sdf::for_each_signed_distance(&mesh, rows, |i, s| dist[i] = s.distance).unwrap();
        println!("run {r}: {} points, {:.3} s", rows.len(), t.elapsed().as_secs_f64());
    }
    if let Some(p) = a.get(5) {
        let want = read_f64(p);
        let differ: Vec<f64> = dist.iter().zip(&want).filter(|(a, b)| a.to_bits() != b.to_bits()).map(|(a, b)| (a - b).abs()).collect();
        let worst = differ.iter().cloned().fold(0.0, f64::max);
        println!("bitwise different from {p}: {} of {} (largest difference {worst:e})", differ.len(), want.len());
    }
}
