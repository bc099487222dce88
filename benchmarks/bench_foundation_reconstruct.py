"""Benchmark: laser profiles -> part frame (+ spike filter) in Rust vs the same chain in numpy.

Run: python benchmarks/bench_foundation_reconstruct.py [--profiles 2500] [--points 2048]

Prints points per second of `cvrepair_rs._native.laser_to_frame` (frame "part", the full
CONVENTIONS chain p_P = inv(T_S_P0) Rx(-theta) inv(T_T_S) T_T_L[station] (x, 0, z), NaN points
dropped, provenance kept), of the same call followed by `spike_filter`, and of a vectorised numpy
implementation of the same chain (per-profile 3x4 matrices, then one broadcast multiply-add and
a boolean mask), with the ratio. The two outputs are compared point by point.
(Not a test: timings depend on the machine and its load.)
"""

from __future__ import annotations

import argparse

import numpy as np

from _foundation_timing import best_of
from cvrepair_rs._native import laser_to_frame, num_threads, spike_filter
from cvrepair_rs.frames import axis_angle, inv, translation


def make_scan(m: int, p: int, k: int, seed: int = 0):
    """A synthetic cross-section scan: M profiles of P points, ~3% invalid, K stations."""
    rng = np.random.default_rng(seed)
    x = np.tile(np.linspace(-40.0, 40.0, p, dtype=np.float32), (m, 1))
    z = (120.0 + np.sqrt(np.maximum(0.0, 30.0**2 - x.astype(np.float64) ** 2)) * 0.5).astype(np.float32)
    z += rng.normal(0, 0.02, size=z.shape).astype(np.float32)
    z[rng.random(z.shape) < 0.03] = np.nan
    theta = np.linspace(0.0, 2 * np.pi * 3, m)
    station = (np.arange(m) * k // m).astype(np.int32)
    T_table_laser = np.stack(
        [translation(30.0 * s, 2.0, 150.0) @ axis_angle(np.array([0.2, 1.0, 0.1]), 1.5) for s in range(k)]
    )
    T_table_stage = translation(0.0, 0.1, -0.2) @ axis_angle(np.array([0.0, 0.3, 1.0]), 0.002)
    T_stage_part0 = translation(0.4, 0.5, -0.2) @ axis_angle(np.array([0.0, 1.0, 0.2]), 0.01)
    return x, z, theta, station, T_table_laser, T_table_stage, T_stage_part0


def numpy_chain(x, z, theta, station, T_table_laser, T_table_stage, T_stage_part0):
    """The same chain, vectorised: per-profile matrices, broadcast multiply-add, NaN mask."""
    m = len(theta)
    c, s = np.cos(-theta), np.sin(-theta)
    Rx = np.zeros((m, 4, 4))
    Rx[:, 0, 0] = Rx[:, 3, 3] = 1.0
    Rx[:, 1, 1], Rx[:, 1, 2], Rx[:, 2, 1], Rx[:, 2, 2] = c, -s, s, c
    A = inv(T_stage_part0) @ Rx @ (inv(T_table_stage) @ T_table_laser[station])  # (M, 4, 4)
    valid = ~(np.isnan(x) | np.isnan(z))
    rows, cols = np.nonzero(valid)
    xv = x[valid].astype(np.float64)
    zv = z[valid].astype(np.float64)
    Ar = A[rows]
    points = Ar[:, :3, 0] * xv[:, None] + Ar[:, :3, 2] * zv[:, None] + Ar[:, :3, 3]
    return points, rows.astype(np.int32), cols.astype(np.int32), station[rows]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--profiles", type=int, default=2500)
    ap.add_argument("--points", type=int, default=2048, help="points per profile")
    ap.add_argument("--stations", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()

    scan = make_scan(args.profiles, args.points, args.stations)
    x, z = scan[0], scan[1]
    n_valid = int((~(np.isnan(x) | np.isnan(z))).sum())
    print(f"grid {args.profiles} x {args.points} = {x.size / 1e6:.2f} M points, {n_valid / 1e6:.2f} M valid, "
          f"{num_threads()} rayon threads")

    t_rs, rs = best_of(lambda: laser_to_frame(*scan, frame="part"), args.repeats)

    def rust_filtered():
        keep = spike_filter(x, z, noise_mm=0.02)
        return laser_to_frame(*scan, frame="part", keep=keep)

    t_rs_f, rs_f = best_of(rust_filtered, args.repeats)
    t_spike, _ = best_of(lambda: spike_filter(x, z, noise_mm=0.02), args.repeats)
    t_np, ref = best_of(lambda: numpy_chain(*scan), max(1, args.repeats // 2))

    err = float(np.max(np.abs(rs[0] - ref[0])))
    same_provenance = all(np.array_equal(a, b) for a, b in zip(rs[1:], ref[1:]))
    threads = num_threads()
    print(f"max |rust - numpy| = {err:.3e} mm, provenance identical: {same_provenance}")
    print("                                  wall clock                | CPU time / threads (idle-core estimate)")

    def row(name, t, n):
        print(f"{name:31s}: {t.wall * 1e3:8.1f} ms {n / t.wall / 1e6:7.1f} M points/s | "
              f"{n / (t.cpu / threads) / 1e6:7.1f} M points/s")

    row("rust  laser_to_frame", t_rs, n_valid)
    row("rust  spike_filter", t_spike, x.size)
    row("rust  spike_filter + chain", t_rs_f, n_valid)
    # numpy runs on one thread: its CPU time is its idle-core wall time
    print(f"{'numpy chain (vectorised)':31s}: {t_np.wall * 1e3:8.1f} ms {n_valid / t_np.wall / 1e6:7.1f} M points/s | "
          f"{n_valid / t_np.cpu / 1e6:7.1f} M points/s")
    print(f"kept after spike filter: {len(rs_f[0])} of {n_valid}")
    print(f"ratio rust/numpy, chain only   : {t_np.wall / t_rs.wall:6.1f} x wall, "
          f"{t_np.cpu / (t_rs.cpu / threads):6.1f} x idle-core estimate")
    print(f"ratio rust(filter+chain)/numpy : {t_np.wall / t_rs_f.wall:6.1f} x wall, "
          f"{t_np.cpu / (t_rs_f.cpu / threads):6.1f} x idle-core estimate (numpy without any filter)")

if __name__ == "__main__":
    main()
