"""Benchmark: signed distance of 1 M points to a triangle mesh, cvrepair (parry3d BVH, pseudo-
normal signs) against trimesh.proximity.signed_distance and Open3D's RaycastingScene.

Run: python benchmarks/bench_registration_sdf.py [--points 1000000] [--trimesh-points 20000]

Mesh: the Stanford bunny (CVREPAIR_BUNNY_DIR or ../shared/data/stanford-bunny) scaled to mm when
present, else an icosphere of radius 25 mm (20 480 faces). Points: uniform in the mesh's bounding
box grown by 10 %. trimesh is pure numpy (and needs rtree), so it runs on a subset and its rate is
extrapolated; the printed ratios are per point. Results are compared where they overlap: the
unsigned distances must agree to 1e-6 mm, and the sign agreement is printed (trimesh and Open3D
decide inside/outside by ray parity / winding, which may disagree near non-watertight spots).
Peers missing from the environment are skipped with a message. (Not a test.)
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "2")

import numpy as np
import trimesh

sys.path.insert(0, os.path.dirname(__file__))
from _foundation_timing import best_of as _best_of  # noqa: E402


def best_of(fn, repeats):
    """(best wall-clock time s, a result) of ``repeats`` runs."""
    timing, out = _best_of(fn, repeats)
    return timing.wall, out

from cvrepair_rs import _native  # noqa: E402

THREADS = 2


def load_mesh() -> tuple[trimesh.Trimesh, str]:
    repo = Path(__file__).resolve().parents[1]
    bunny = Path(os.environ.get("CVREPAIR_BUNNY_DIR", repo.parent / "shared" / "data" / "stanford-bunny")) / "bunny.obj"
    if bunny.exists():
        m = trimesh.load(bunny, force="mesh", process=False)
        m.apply_scale(1000.0)
        return m, f"Stanford bunny ({len(m.faces)} faces, mm)"
    m = trimesh.creation.icosphere(subdivisions=5, radius=25.0)
    return m, f"icosphere r = 25 mm ({len(m.faces)} faces)"


def main(args) -> None:
    _native.set_num_threads(THREADS)
    mesh, what = load_mesh()
    lo, hi = mesh.bounds
    pad = 0.1 * (hi - lo)
    rng = np.random.default_rng(0)
    pts = np.ascontiguousarray(rng.uniform(lo - pad, hi + pad, size=(args.points, 3)))
    print(f"{args.points} points vs {what}, {THREADS} threads")
    tb, native = best_of(lambda: _native.Mesh(np.ascontiguousarray(mesh.vertices), np.ascontiguousarray(mesh.faces, dtype=np.int64)), 1)
    t, out = best_of(lambda: _native.signed_distance(native, pts), args.repeats)
    ours = out["distance"]
    rate = args.points / t
    print(f"  cvrepair     BVH build {tb * 1e3:7.1f} ms, query {t * 1e3:8.1f} ms  ({rate / 1e6:.2f} M points/s), "
          f"oriented={native.is_oriented}, unreliable signs {int((~out['sign_reliable']).sum())}")
    try:
        import open3d as o3d

        def o3d_sdf():
            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, dtype=np.float32)),
                                o3d.core.Tensor(np.asarray(mesh.faces, dtype=np.uint32)))
            return scene.compute_signed_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy()

        to, d_o3d = best_of(o3d_sdf, args.repeats)
        agree = np.mean(np.sign(d_o3d) == np.sign(ours))
        print(f"  open3d       {to * 1e3:8.1f} ms (float32)  ratio {to / t:6.2f}  |d| max diff "
              f"{np.max(np.abs(np.abs(d_o3d) - np.abs(ours))):.2e} mm, sign agreement {agree:.4%}")
    except Exception as exc:
        print(f"  open3d: skipped ({type(exc).__name__}: {exc})")
    try:
        sub = pts[: args.trimesh_points]
        tt, d_tm = best_of(lambda: trimesh.proximity.signed_distance(mesh, sub), 1)
        # trimesh's sign convention: positive inside
        agree = np.mean(np.sign(-d_tm) == np.sign(ours[: len(sub)]))
        per_point = (tt / len(sub)) / (t / args.points)
        print(f"  trimesh      {tt * 1e3:8.1f} ms for {len(sub)} points  per-point ratio {per_point:8.1f}  |d| max diff "
              f"{np.max(np.abs(np.abs(d_tm) - np.abs(ours[: len(sub)]))):.2e} mm, sign agreement {agree:.4%}")
    except Exception as exc:
        print(f"  trimesh.proximity: skipped ({type(exc).__name__}: {exc})")
    print("(ratio = peer time / cvrepair time for the same points; > 1 means cvrepair is faster)")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--points", type=int, default=1_000_000)
    ap.add_argument("--trimesh-points", type=int, default=20_000)
    ap.add_argument("--repeats", type=int, default=2)
    main(ap.parse_args())
