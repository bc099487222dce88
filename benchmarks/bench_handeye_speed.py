"""`handeye` on an industrial-size marker scan (issue 13: 2880 x 1280 = 3.6 M points, <= 10 s on
2 cores): the cell of issue 11 (depth noise 0.08 mm while z_resolution_mm says 0.01, x jitter
0.05 mm = half the 0.1 mm pitch, 0.2 % spikes, markers drilled over -60..60 deg).

Prints the wall and process-CPU time of ``handeye`` (reconstruction, detection, matching, fit),
the machine's load average, the errors against the simulator's truth, a cProfile top list, and
with ``--reference`` the reference path (``HandEyeParams(fast_paths=False)``) and the rotation
between the two transforms (goal: within 0.005 deg); with ``--previous`` the same with the Python
detector the native one replaced (``tests/handeye_holes_reference.py``).

Run: python benchmarks/bench_handeye_speed.py [--dir DIR] [--reference] [--previous] [--profile]
"""

from __future__ import annotations

import argparse
import cProfile
import io
import math
import os
import pstats
import tempfile
import time
from pathlib import Path

import numpy as np

from cvrepair_rs import _native
from cvrepair_rs.archive import read_scan
from cvrepair_rs.frames import inv, rotation_angle_deg
from cvrepair_rs.handeye import HandEyeParams, handeye
from cvrepair_rs.sim import SimConfig, simulate

CELL = {"scanner__points_per_profile": 1280, "scanner__x_pitch_mm": 0.1, "scanner__z_noise_mm": 0.08,
        "scanner__z_resolution_mm": 0.01, "scanner__x_noise_mm": 0.05, "scanner__speckle_prob": 0.002,
        "stage__nominal_speed_rad_s": 2 * math.pi * 4000 / 2880, "robot__drill_tilt_deg": (-60.0, 60.0)}


def _run(scan, csv, cal, params):
    w0, c0 = time.perf_counter(), time.process_time()
    res = handeye(scan, csv, cal, params=params)
    return res, time.perf_counter() - w0, time.process_time() - c0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--dir", type=Path, default=None, help="reuse/keep the simulated archive here")
    ap.add_argument("--reference", action="store_true", help="also run the reference path and compare")
    ap.add_argument("--previous", action="store_true", help="also run with the previous (Python) hole detector and compare")
    ap.add_argument("--profile", action="store_true", help="print the cProfile top entries of one fast run")
    a = ap.parse_args()
    tmp = None
    if a.dir is None:
        tmp = tempfile.TemporaryDirectory()
        a.dir = Path(tmp.name)
    if not (a.dir / "markers.h5").exists():
        t0 = time.perf_counter()
        simulate("markers", a.dir, seed=0, config=SimConfig.preset_config("industrial", **CELL))
        print(f"simulated in {time.perf_counter() - t0:.1f} s")
    scan = read_scan(a.dir / "markers.h5", load_truth=True)
    tr = scan.truth
    cal = {"T_table_stage": tr["T_table_stage"], "mounts": {scan.mount: {"T_table_laser": tr["T_table_laser"]}}}
    csv = a.dir / "markers.csv"
    print(f"scan {scan.num_profiles} x {scan.points_per_profile} ({int(scan.valid.sum()):,} valid points); "
          f"{_native.num_threads()} threads, {os.cpu_count()} cores")
    load0 = os.getloadavg()[0]
    res, wall, cpu = _run(scan, csv, cal, HandEyeParams())
    load1 = os.getloadavg()[0]
    T, Tt = np.asarray(res["T_robot_table"]), tr["T_robot_table"]
    n_ok = sum(h["status"] == "ok" for h in res["holes"])
    print(f"handeye (fast): wall {wall:.1f} s, process CPU {cpu:.1f} s (load average {load0:.1f} -> {load1:.1f}); "
          f"{len(res['holes'])} cavities, {n_ok} ok, {res['n_markers_used']} markers used; "
          f"rotation error {rotation_angle_deg(inv(Tt) @ T):.4f} deg, translation error "
          f"{np.linalg.norm(T[:3, 3] - Tt[:3, 3]):.4f} mm, RMS {res['rms_residual_mm']:.3f} mm; noise {res['noise']}")
    if a.profile:
        pr = cProfile.Profile()
        pr.enable()
        handeye(scan, csv, cal, params=HandEyeParams())
        pr.disable()
        out = io.StringIO()
        pstats.Stats(pr, stream=out).sort_stats("tottime").print_stats(15)
        print(out.getvalue())
    if a.previous:
        import sys
        from unittest import mock

        sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
        from handeye_holes_reference import detect_holes as detect_holes_reference

        with mock.patch("cvrepair_rs.handeye.detect_holes", detect_holes_reference):
            prev, wall_p, cpu_p = _run(scan, csv, cal, HandEyeParams())
        Tp = np.asarray(prev["T_robot_table"])
        print(f"handeye (previous Python detector): wall {wall_p:.1f} s, process CPU {cpu_p:.1f} s (load {os.getloadavg()[0]:.1f}); "
              f"rotation error {rotation_angle_deg(inv(Tt) @ Tp):.4f} deg; native vs previous: "
              f"{rotation_angle_deg(inv(Tp) @ T):.2e} deg, {np.linalg.norm(T[:3, 3] - Tp[:3, 3]):.2e} mm (goal <= 0.005 deg)")
    if a.reference:
        ref, wall_r, cpu_r = _run(scan, csv, cal, HandEyeParams(fast_paths=False))
        Tr = np.asarray(ref["T_robot_table"])
        print(f"handeye (reference): wall {wall_r:.1f} s, process CPU {cpu_r:.1f} s (load {os.getloadavg()[0]:.1f}); "
              f"fast vs reference: {rotation_angle_deg(inv(Tr) @ T):.5f} deg, {np.linalg.norm(T[:3, 3] - Tr[:3, 3]):.5f} mm "
              f"(goal <= 0.005 deg)")


if __name__ == "__main__":
    main()
