"""Feed scheduling: clarabel (Verscheure convex form, ``_native.feed_schedule_samples``) against
TOPP-RA (``toppra``) on the same path, grid and limits.

The path is a smooth spline through 3-D waypoints (mm). Both get the same uniform grid on the
spline parameter ``s``, the same per-axis velocity and acceleration limits and the same path-speed
limit (for TOPP-RA a fourth "joint" q4(s) = s with that velocity limit). Both use collocation
(limits imposed at the grid points). Prints traversal times, their relative difference and the
run-time ratio. Skips cleanly when toppra is not installed (``pip install toppra``).
"""

from __future__ import annotations

import sys
import time

import numpy as np

from cvrepair_rs import _native


def main() -> int:
    try:
        import toppra as ta
        import toppra.algorithm as algo
        import toppra.constraint as constraint
    except ImportError:
        print("toppra not installed: skipping (pip install toppra)")
        return 0
    ta.setup_logging("WARNING")
    rng = np.random.default_rng(0)
    way = np.cumsum(rng.uniform([20, -15, -5], [40, 15, 5], (8, 3)), axis=0)
    seg = np.linalg.norm(np.diff(way, axis=0), axis=1)
    ss_way = np.concatenate([[0.0], np.cumsum(seg)])
    path = ta.SplineInterpolator(ss_way, way)
    v_max = np.array([120.0, 90.0, 60.0])
    a_max = np.array([900.0, 700.0, 500.0])
    feed = 80.0
    print(f"path length parameter {ss_way[-1]:.1f} mm; limits v {v_max} mm/s, a {a_max} mm/s^2, feed {feed} mm/s")
    print(f"{'grid':>6} {'T clarabel (s)':>15} {'T toppra (s)':>13} {'diff %':>8} {'clarabel ms':>12} {'toppra ms':>10} {'ratio':>6}")
    for n in (200, 500, 1000, 2000):
        s = np.linspace(0, ss_way[-1], n)
        dq = np.ascontiguousarray(path(s, 1))
        ddq = np.ascontiguousarray(path(s, 2))
        # TOPP-RA on a 4-joint path [q(s), s].
        q4 = np.column_stack([path(ss_way), ss_way])
        path4 = ta.SplineInterpolator(ss_way, q4)
        vlim = np.column_stack([-np.append(v_max, feed), np.append(v_max, feed)])
        alim = np.column_stack([-np.append(a_max, 1e9), np.append(a_max, 1e9)])
        pc_vel = constraint.JointVelocityConstraint(vlim)
        pc_acc = constraint.JointAccelerationConstraint(alim, discretization_scheme=constraint.DiscretizationType.Collocation)

        def run_toppra():
            inst = algo.TOPPRA([pc_vel, pc_acc], path4, gridpoints=s, solver_wrapper="seidel")
            out = inst.compute_parameterization(0, 0)
            return out[1]

        def run_clarabel():
            return _native.feed_schedule_samples(s, dq, ddq, list(v_max), list(a_max), feed)

        reps = 5
        run_toppra(), run_clarabel()
        t0 = time.perf_counter()
        for _ in range(reps):
            sd = run_toppra()
        t_tp = (time.perf_counter() - t0) / reps
        t0 = time.perf_counter()
        for _ in range(reps):
            res = run_clarabel()
        t_cl = (time.perf_counter() - t0) / reps
        if sd is None:
            print(f"{n:>6} toppra failed")
            continue
        T_tp = float(np.sum(2 * np.diff(s) / (sd[1:] + sd[:-1])))
        T_cl = res["total_time_s"]
        print(f"{n:>6} {T_cl:>15.5f} {T_tp:>13.5f} {100 * (T_cl - T_tp) / T_tp:>8.3f} {1e3 * t_cl:>12.2f} {1e3 * t_tp:>10.2f} "
              f"{t_cl / t_tp:>6.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
