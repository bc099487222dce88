"""Full calibration timing: a 3-station cross-section scan of about 3 x 2000 profiles x 1000
points plus a longitudinal scan (industrial-class scanner, simulated), end to end through
``calibrate`` (per-profile fits, the paper's method, the joint estimator over every point, the
longitudinal mount, compensation), with the stage-by-stage times of the native calls.
Goal: under 2 s on this machine.

Run: python benchmarks/bench_calibration_full.py [--dir DIR] [--points 1000]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from cvrepair_rs import _native
from cvrepair_rs.archive import read_scan
from cvrepair_rs.calibrate import calibrate
from cvrepair_rs.sim import SimConfig, simulate


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--dir", type=Path, default=None, help="reuse/keep the simulated archives here")
    ap.add_argument("--points", type=int, default=1000, help="points per profile")
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    tmp = None
    if a.dir is None:
        tmp = tempfile.TemporaryDirectory()
        a.dir = Path(tmp.name)
    xs_path, lo_path = a.dir / "calib_cross_section.h5", a.dir / "calib_longitudinal.h5"
    if not xs_path.exists():
        t0 = time.perf_counter()
        # 4 kHz line rate at 720 deg/s: 2000 profiles per revolution; 1000 points at 0.05 mm.
        cfg = SimConfig.preset_config("industrial", scanner__points_per_profile=a.points, scanner__x_pitch_mm=0.05)
        simulate("calibration", a.dir, seed=0, config=cfg)
        print(f"simulated in {time.perf_counter() - t0:.1f} s")
    xs, lo = read_scan(xs_path, load_truth=True), read_scan(lo_path)
    nv = int(xs.valid.sum())
    print(f"cross-section: {xs.num_profiles} profiles x {xs.points_per_profile} points ({nv:,} valid); "
          f"longitudinal: {lo.num_profiles} x {lo.points_per_profile} ({int(lo.valid.sum()):,} valid); "
          f"{_native.num_threads()} threads")
    import os

    times, cpu = [], []
    for _ in range(a.repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        cal = calibrate([xs, lo])
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"calibrate(): wall best {min(times):.2f} s, median {np.median(times):.2f} s over {a.repeat} runs; process CPU "
          f"{min(cpu):.2f} s (machine load average {load:.1f} on {os.cpu_count()} cores; goal < 2 s wall on an idle machine)")
    x = np.ascontiguousarray(xs.x, dtype=np.float64)
    z = np.ascontiguousarray(xs.z, dtype=np.float64)
    t0 = time.perf_counter()
    _native.fit_circles_batch(x, z, "geometric", "tukey", 30, 8)
    t1 = time.perf_counter()
    print(f"  per-profile robust geometric circles: {t1 - t0:.3f} s ({(t1 - t0) / xs.num_profiles * 1e6:.1f} us per profile)")
    tr = xs.truth
    print(f"errors: radius {cal['radius_mm'] - 25:+.5f} mm (std {cal['radius_mm_std']:.5f}), "
          f"alpha_rc {cal['alpha_rc_deg'] - tr['alpha_rc_deg']:+.5f} deg, d_rc {cal['d_rc_mm'] - tr['d_rc_mm']:+.5f} mm, "
          f"eccentricity max {np.max(np.abs(np.array(cal['eccentricity_mm']) - tr['eccentricity_mm'])):.5f} mm")
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
