"""Benchmark: cvrepair's ICP against Open3D's registration_icp (point-to-plane) and small_gicp
(PLANE_ICP, GICP) on the same clouds, with the same stopping rule and 2 threads each.

Run: python benchmarks/bench_registration_icp.py [--sizes 100000 1000000] [--repeats 2]

Clouds: two independent samplings (N points each, 0.01 mm noise) of an asymmetric 80 x 60 mm
height field; the source is moved by a known 3 deg / 3 mm transform. Every method runs one level
at the same maximum correspondence distance (2 mm), at most 30 iterations, stopping when the
increment is below 1e-5 rad and 1e-4 mm (Open3D has no increment test: its relative fitness and
RMSE tolerances are set to 1e-9 so it stops at convergence or the cap). Wall time includes
everything each method needs from raw points: the k-d tree and normals (or covariances) of the
target, and for GICP of the source. "cvrepair (default)" is the library's default coarse-to-fine
schedule for comparison. Final error: rotation (deg) and translation (mm) against the truth.
Peers missing from the environment are skipped with a message. (Not a test.)
"""

from __future__ import annotations

import argparse
import os
import sys

os.environ.setdefault("OMP_NUM_THREADS", "2")  # Open3D's OpenMP pool, before it is imported

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from _foundation_timing import best_of  # noqa: E402

from cvrepair_rs import _native, frames  # noqa: E402
from cvrepair_rs.register import ICPParams, make_target  # noqa: E402

THREADS = 2
MAX_DIST = 2.0
MAX_IT = 30
ROT_EPS = 1e-5
TRANS_EPS = 1e-4


def surface(n: int, rng: np.random.Generator) -> np.ndarray:
    x, y = rng.uniform(-40, 40, n), rng.uniform(-30, 30, n)
    z = 6 * np.sin(x / 13) * np.cos(y / 9) + 0.004 * x * x - 0.003 * x * y + 8 * np.exp(-((x - 15) ** 2 + (y + 10) ** 2) / 120)
    return np.ascontiguousarray(np.column_stack([x, y, z + 0.01 * rng.normal(size=n)]))


def error(T: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    d = T @ frames.inv(truth)
    return frames.rotation_angle_deg(d), float(np.linalg.norm(d[:3, 3]))


def run_cvrepair(src, tgt, single_level: bool):
    params = ICPParams(max_iterations=MAX_IT, rotation_tolerance_rad=ROT_EPS, translation_tolerance=TRANS_EPS)
    if single_level:
        params = params.model_copy(update={"voxel_sizes": [0.0], "max_correspondence_distances": [MAX_DIST]})

    def go():
        target = make_target(tgt, params=params)
        return _native.icp(src, target, np.eye(4), **params.native_kwargs())

    t, out = best_of(go, ARGS.repeats)
    return t, out["T_target_source"], out["iterations"]


def run_open3d(src, tgt):
    try:
        import open3d as o3d
    except Exception as exc:  # ImportError, or a missing system library (libusb)
        print(f"  open3d: skipped ({type(exc).__name__}: {exc})")
        return None
    reg = o3d.pipelines.registration

    def go():
        s = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src))
        t = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(tgt))
        t.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(10))
        crit = reg.ICPConvergenceCriteria(relative_fitness=1e-9, relative_rmse=1e-9, max_iteration=MAX_IT)
        return reg.registration_icp(s, t, MAX_DIST, np.eye(4), reg.TransformationEstimationPointToPlane(), crit)

    t, out = best_of(go, ARGS.repeats)
    return t, np.asarray(out.transformation), None


def run_small_gicp(src, tgt, kind: str):
    try:
        import small_gicp
    except ImportError as exc:
        print(f"  small_gicp {kind}: skipped ({exc})")
        return None

    def go():
        # explicit preprocessing without downsampling, so every method sees the same points
        t_pc = small_gicp.PointCloud(tgt)
        t_tree = small_gicp.KdTree(t_pc, num_threads=THREADS)
        s_pc = small_gicp.PointCloud(src)
        if kind == "GICP":
            small_gicp.estimate_covariances(t_pc, t_tree, num_neighbors=10, num_threads=THREADS)
            s_tree = small_gicp.KdTree(s_pc, num_threads=THREADS)
            small_gicp.estimate_covariances(s_pc, s_tree, num_neighbors=10, num_threads=THREADS)
        else:
            small_gicp.estimate_normals(t_pc, t_tree, num_neighbors=10, num_threads=THREADS)
        return small_gicp.align(t_pc, s_pc, t_tree, np.eye(4), registration_type=kind,
                                max_correspondence_distance=MAX_DIST, num_threads=THREADS, max_iterations=MAX_IT,
                                rotation_epsilon=ROT_EPS, translation_epsilon=TRANS_EPS)

    t, out = best_of(go, ARGS.repeats)
    return t, np.asarray(out.T_target_source), int(out.iterations)


def main() -> None:
    _native.set_num_threads(THREADS)
    rng = np.random.default_rng(0)
    truth = frames.axis_angle(np.array([0.3, -1.0, 0.6]), np.radians(3.0))
    truth[:3, 3] = [2.0, -1.5, 1.5]
    for n in ARGS.sizes:
        tgt = surface(n, rng)
        src = np.ascontiguousarray(frames.apply(frames.inv(truth), surface(n, rng)))
        print(f"\n{n} points, {THREADS} threads, single level, d_max {MAX_DIST} mm, <= {MAX_IT} iterations")
        rows = {}
        rows["cvrepair point_to_plane"] = run_cvrepair(src, tgt, True)
        rows["cvrepair (default pyramid)"] = run_cvrepair(src, tgt, False)
        rows["open3d point_to_plane"] = run_open3d(src, tgt)
        rows["small_gicp PLANE_ICP"] = run_small_gicp(src, tgt, "PLANE_ICP")
        rows["small_gicp GICP"] = run_small_gicp(src, tgt, "GICP")
        base = rows["cvrepair point_to_plane"][0]
        print(f"  {'method':30s} {'time ms':>9s} {'ratio':>7s} {'cpu/thr ms':>10s} {'ratio':>7s} {'iters':>6s} "
              f"{'rot err deg':>12s} {'trans err mm':>13s}")
        for name, row in rows.items():
            if row is None:
                continue
            t, T, iters = row
            ang, tr = error(T, truth)
            print(f"  {name:30s} {t.wall * 1e3:9.1f} {t.wall / base.wall:7.2f} {t.cpu / THREADS * 1e3:10.1f} "
                  f"{t.cpu / base.cpu:7.2f} {str(iters or '-'):>6s} {ang:12.5f} {tr:13.5f}")
        print("  (ratio = time / cvrepair point_to_plane time; > 1 means cvrepair is faster; cpu/thr = process CPU "
              "time / threads, the wall time on idle cores)")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[100_000, 1_000_000])
    ap.add_argument("--repeats", type=int, default=2)
    ARGS = ap.parse_args()
    main()
