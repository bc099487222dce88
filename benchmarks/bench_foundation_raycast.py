"""Benchmark: rays per second of cvrepair's cast_rays vs trimesh's ray casters on one mesh.

Run: python benchmarks/bench_foundation_raycast.py [--sections 500] [--rings 100] [--rays 200000]

The mesh is a pipe (outer radius 25 mm, bore 15 mm, 200 mm long, closed with annular ends),
2 * 2 * sections * rings + end caps ~ 200 k triangles by default. The rays are laser-line-scanner
fans: profiles of rays from a scanner 150 mm above the axis, fanned in a plane across the pipe, the
plane stepped along the axis. Peers: trimesh's pure-numpy `ray_triangle` caster (needs rtree) and
its Embree caster (needs embreex); each is skipped with a message when its optional dependency is
missing. Hits are compared with cvrepair's. (Not a test: timings depend on the machine's load.)
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import trimesh

from _foundation_timing import best_of
from cvrepair_rs._native import Mesh, cast_rays, num_threads


def pipe_mesh(sections: int, rings: int, r_out=25.0, r_in=15.0, length=200.0) -> trimesh.Trimesh:
    a = np.linspace(0, 2 * np.pi, sections, endpoint=False)
    s = np.linspace(0.0, length, rings + 1)
    verts, faces = [], []

    def tube(r, flip, base):
        v = np.stack(np.broadcast_arrays(s[:, None], r * np.cos(a)[None], r * np.sin(a)[None]), -1).reshape(-1, 3)
        i, j = np.meshgrid(np.arange(rings), np.arange(sections), indexing="ij")
        p00 = i * sections + j
        p01 = i * sections + (j + 1) % sections
        p10 = (i + 1) * sections + j
        p11 = (i + 1) * sections + (j + 1) % sections
        f = np.concatenate([np.stack([p00, p01, p11], -1).reshape(-1, 3), np.stack([p00, p11, p10], -1).reshape(-1, 3)])
        return v, (f[:, ::-1] if flip else f) + base

    vo, fo = tube(r_out, False, 0)
    vi, fi = tube(r_in, True, len(vo))
    verts = np.vstack([vo, vi])
    faces = [fo, fi]
    for ring, flip in ((0, False), (rings, True)):  # annular end caps joining outer and inner rings
        o = ring * sections + np.arange(sections)
        n = len(vo) + ring * sections + np.arange(sections)
        o1, n1 = np.roll(o, -1), np.roll(n, -1)
        cap = np.concatenate([np.stack([o, n, n1], -1), np.stack([o, n1, o1], -1)])
        faces.append(cap[:, ::-1] if flip else cap)
    return trimesh.Trimesh(verts, np.vstack(faces), process=False)


def scanner_rays(n_rays: int, per_profile: int = 1000):
    profiles = max(1, n_rays // per_profile)
    fan = np.linspace(-0.2, 0.2, per_profile)  # half-angle ~11.5 degrees
    s = np.linspace(5.0, 195.0, profiles)
    origins = np.repeat(np.column_stack([s, np.zeros(profiles), np.full(profiles, 150.0)]), per_profile, axis=0)
    d = np.column_stack([np.zeros(per_profile), np.sin(fan), -np.cos(fan)])
    directions = np.tile(d, (profiles, 1))
    return origins, directions


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sections", type=int, default=500)
    ap.add_argument("--rings", type=int, default=100)
    ap.add_argument("--rays", type=int, default=200_000)
    ap.add_argument("--peer-rays", type=int, default=20_000, help="rays given to the slow numpy peer")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()

    tm = pipe_mesh(args.sections, args.rings)
    vertices = np.ascontiguousarray(tm.vertices, dtype=np.float64)
    faces = np.ascontiguousarray(tm.faces, dtype=np.int64)
    t0 = time.perf_counter()
    mesh = Mesh(vertices, faces)
    t_build = time.perf_counter() - t0
    origins, directions = scanner_rays(args.rays)
    print(f"mesh: {len(faces)} triangles (oriented: {mesh.is_oriented}), BVH build {t_build * 1e3:.0f} ms; "
          f"{len(origins)} rays; {num_threads()} rayon threads")

    t_rs, (toi, face, _) = best_of(lambda: cast_rays(mesh, origins, directions, 1000.0), args.repeats)
    rate_rs = len(origins) / t_rs.wall
    idle_rs = len(origins) / (t_rs.cpu / num_threads())
    print(f"cvrepair cast_rays        : {rate_rs / 1e6:8.3f} M rays/s  ({np.isfinite(toi).mean():.1%} hit; "
          f"idle-core estimate from CPU time {idle_rs / 1e6:.3f} M rays/s)")

    def compare(name, intersector, n):
        o, d = origins[:n], directions[:n]
        t, (loc, ray_idx, tri) = best_of(lambda: intersector.intersects_location(o, d, multiple_hits=False), 1)
        rate = n / t.wall
        dist = np.full(n, np.nan)
        dist[ray_idx] = np.linalg.norm(loc - o[ray_idx], axis=1)
        same_hits = np.array_equal(np.isnan(dist), np.isnan(toi[:n]))
        both = np.isfinite(dist) & np.isfinite(toi[:n])
        dmax = float(np.max(np.abs(dist[both] - toi[:n][both]))) if both.any() else float("nan")
        print(f"{name:26s}: {rate / 1e6:8.3f} M rays/s  -> cvrepair is {rate_rs / rate:7.1f} x faster "
              f"(same hit/miss: {same_hits}, max |dtoi| = {dmax:.2e} mm, on {n} rays)")

    try:
        import rtree  # noqa: F401  (trimesh's numpy caster needs it)
        from trimesh.ray.ray_triangle import RayMeshIntersector

        compare("trimesh ray_triangle", RayMeshIntersector(tm), min(args.peer_rays, len(origins)))
    except ImportError as exc:
        print(f"trimesh ray_triangle      : skipped ({exc}; install the 'bench' extra)")
    try:
        import embreex  # noqa: F401
        from trimesh.ray.ray_pyembree import RayMeshIntersector as EmbreeIntersector

        compare("trimesh embree", EmbreeIntersector(tm), len(origins))
    except ImportError as exc:
        print(f"trimesh embree            : skipped ({exc})")


if __name__ == "__main__":
    main()
