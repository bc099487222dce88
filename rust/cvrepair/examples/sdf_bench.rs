//! Time the signed distance of a large cloud to a CAD mesh (`cvrepair::sdf`), for profiling:
//!
//!     cargo run --release -p cvrepair --example sdf_bench -- POINTS.f64 VERTS.f64 FACES.u32 [REPEATS] [REF.f64] [REF_TRI.u32]
//!
//! Inputs are raw little-endian arrays (as numpy's `tofile` writes them): points and vertices
//! (N, 3) float64 (part frame P, mm), faces (F, 3) uint32. With `REF.f64` (N,) float64 the
//! distances are checked bit for bit against it (e.g. a previous build's output), and with
//! `REF_TRI.u32` (N,) uint32 the closest triangles; a reference file that does not exist is
//! written from this run instead. Every run prints its wall and CPU time (user + system of the
//! process, all threads) and a hash of every output bit (distance, closest point, normal,
//! triangle, sign flag), so two builds can be compared on all of them.
//!
//! The inputs of the industrial benchmark: run `cvrepair identify` on the archive of
//! `benchmarks/bench_identify_industrial.py` and dump the registered points (part frame) and
//! the CAD's vertices and faces with numpy's `tofile`.
use std::time::Instant;

fn read_f64(path: &str) -> Vec<f64> {
    let b = std::fs::read(path).unwrap_or_else(|e| panic!("{path}: {e}"));
    b.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap())).collect()
}

/// CPU seconds (user + system, all threads) of this process so far, from /proc/self/stat.
fn cpu_seconds() -> f64 {
    let s = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let after = s.rsplit_once(')').map(|x| x.1).unwrap_or("");
    let f: Vec<&str> = after.split_whitespace().collect();
    // fields 14 and 15 of stat (utime, stime) are the 12th and 13th after the command name
    let ticks: f64 = f.get(11).and_then(|v| v.parse().ok()).unwrap_or(0.0) + f.get(12).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    ticks / 100.0
}

fn main() {
    let a: Vec<String> = std::env::args().collect();
    if a.len() < 4 {
        eprintln!("usage: sdf_bench POINTS.f64 VERTS.f64 FACES.u32 [REPEATS] [REF.f64] [REF_TRI.u32]");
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
    let mut tri = vec![0u32; rows.len()];
    for r in 0..repeats {
        let mut hash = vec![0u64; rows.len()];
        let (t, c0) = (Instant::now(), cpu_seconds());
        cvrepair::sdf::for_each_signed_distance(&mesh, rows, |i, s| {
            dist[i] = s.distance;
            tri[i] = s.triangle;
            let mut h = 0xcbf29ce484222325u64;
            let words = [s.distance.to_bits(), s.closest[0].to_bits(), s.closest[1].to_bits(), s.closest[2].to_bits(), s.normal[0].to_bits(), s.normal[1].to_bits(), s.normal[2].to_bits(), s.triangle as u64, s.sign_reliable as u64];
            for w in words {
                h = (h ^ w).wrapping_mul(0x100000001b3);
            }
            hash[i] = h;
        })
        .unwrap();
        let (wall, cpu) = (t.elapsed().as_secs_f64(), cpu_seconds() - c0);
        let all = hash.iter().fold(0u64, |acc, h| (acc ^ h).wrapping_mul(0x100000001b3));
        println!("run {r}: {} points, {wall:.3} s wall, {cpu:.2} s CPU, output hash {all:016x}", rows.len());
    }
    if let Some(p) = a.get(5) {
        if std::path::Path::new(p).exists() {
            let want = read_f64(p);
            let differ: Vec<f64> = dist.iter().zip(&want).filter(|(a, b)| a.to_bits() != b.to_bits()).map(|(a, b)| (a - b).abs()).collect();
            let worst = differ.iter().cloned().fold(0.0, f64::max);
            println!("bitwise different from {p}: {} of {} (largest difference {worst:e})", differ.len(), want.len());
        } else {
            std::fs::write(p, dist.iter().flat_map(|d| d.to_le_bytes()).collect::<Vec<u8>>()).unwrap();
            println!("wrote {p}");
        }
    }
    if let Some(p) = a.get(6) {
        if std::path::Path::new(p).exists() {
            let b = std::fs::read(p).unwrap();
            let want: Vec<u32> = b.chunks_exact(4).map(|c| u32::from_le_bytes(c.try_into().unwrap())).collect();
            let differ = tri.iter().zip(&want).filter(|(a, b)| a != b).count();
            println!("closest triangle different from {p}: {differ} of {}", want.len());
        } else {
            std::fs::write(p, tri.iter().flat_map(|t| t.to_le_bytes()).collect::<Vec<u8>>()).unwrap();
            println!("wrote {p}");
        }
    }
}
