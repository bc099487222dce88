"""`calibrate` at the size of issue 13: a 3-station cross-section scan of 3 x 1440 profiles x 1024
points plus a longitudinal scan of 1440 profiles x 1280 points (industrial preset, 4 kHz line
rate, the stage turned so that a revolution takes 1440 profiles, 0.05 mm pitch), end to end through
``calibrate`` (per-profile fits, paper method, joint estimator, longitudinal mount, compensation).
Budget (issue 13): <= 5 s wall on 2 cores.

The archives are made reproducibly from the simulator (seed 0) by two ``simulate('calibration')``
runs that differ only in ``scanner__points_per_profile`` (1024 for the cross-section archive, 1280
for the longitudinal one); the cell (mounts, stage, errors) is the same in both.

Run: python benchmarks/bench_calibrate_industrial.py [--dir DIR] [--repeat 3] [--profile]
"""

from __future__ import annotations

import argparse
import cProfile
import io
import os
import pstats
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from cvrepair_rs.archive import read_scan
from cvrepair_rs.calibrate import calibrate
from cvrepair_rs.sim import SimConfig, simulate

RATE_HZ, PROFILES_PER_REV, SPEED_ERROR = 4000.0, 1440, 0.002


def make_archives(d: Path) -> tuple[Path, Path]:
    """Simulate (once) the cross-section archive at 1024 points and the longitudinal at 1280."""
    xs_path, lo_path = d / "xs1024r" / "calib_cross_section.h5", d / "lo1280r" / "calib_longitudinal.h5"
    for sub, pts, path in (("xs1024r", 1024, xs_path), ("lo1280r", 1280, lo_path)):
        if not path.exists():
            t0 = time.perf_counter()
            # the stage's true speed is nominal * (1 + speed_error): nominal chosen so that one
            # revolution takes exactly PROFILES_PER_REV profiles at the preset's 4 kHz
            speed = 2 * np.pi * RATE_HZ / PROFILES_PER_REV / (1 + SPEED_ERROR)
            cfg = SimConfig.preset_config("industrial", scanner__points_per_profile=pts, scanner__x_pitch_mm=0.05,
                                          stage__nominal_speed_rad_s=speed, stage__speed_error_frac=SPEED_ERROR)
            simulate("calibration", d / sub, seed=0, config=cfg)
            print(f"simulated {sub} in {time.perf_counter() - t0:.1f} s")
    return xs_path, lo_path


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--dir", type=Path, default=None, help="reuse/keep the simulated archives here")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--profile", action="store_true", help="also print cProfile's top entries of one run")
    a = ap.parse_args()
    tmp = None
    if a.dir is None:
        tmp = tempfile.TemporaryDirectory()
        a.dir = Path(tmp.name)
    xs_path, lo_path = make_archives(a.dir)
    xs, lo = read_scan(xs_path, load_truth=True), read_scan(lo_path, load_truth=True)
    print(f"cross-section: {xs.num_profiles} profiles x {xs.points_per_profile} points ({int(xs.valid.sum()):,} valid); "
          f"longitudinal: {lo.num_profiles} x {lo.points_per_profile} ({int(lo.valid.sum()):,} valid)")
    times, cpu = [], []
    cal = None
    for _ in range(a.repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        cal = calibrate([xs, lo])
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    load = os.getloadavg()
    print(f"calibrate(): wall best {min(times):.2f} s, median {np.median(times):.2f} s over {a.repeat} runs; process CPU "
          f"{min(cpu):.2f} s; load average {load[0]:.1f}/{load[1]:.1f}/{load[2]:.1f} on {os.cpu_count()} cores; "
          f"budget <= 5 s")
    tr, tl = xs.truth, lo.truth
    print("errors against /truth:")
    print(f"cross-section: radius {cal['radius_mm'] - 25:+.5f} mm (std {cal['radius_mm_std']:.5f}), "
          f"alpha_rc {cal['alpha_rc_deg'] - tr['alpha_rc_deg']:+.5f} deg (std {cal['alpha_rc_deg_std']:.5f}), "
          f"d_rc {cal['d_rc_mm'] - tr['d_rc_mm']:+.5f} mm (std {cal['d_rc_mm_std']:.5f})")
    # The CLI end to end (imports, reading, calibrate, calibration.json, with and without the
    # three figures), as the cell runs it; the package of this checkout is the one run.
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1] / "python"))
    for flag in ("--figures", "--no-figures"):
        with tempfile.TemporaryDirectory() as out:
            cli = []
            for _ in range(a.repeat):
                t0 = time.perf_counter()
                subprocess.run([sys.executable, "-m", "cvrepair_rs.cli", "calibrate", str(xs_path), str(lo_path), "--out", out,
                                flag], env=env, check=True, stdout=subprocess.DEVNULL)
                cli.append(time.perf_counter() - t0)
        load = os.getloadavg()
        print(f"python -m cvrepair_rs.cli calibrate {flag}: wall best {min(cli):.2f} s, median {np.median(cli):.2f} s "
              f"over {a.repeat} runs; load average {load[0]:.1f}; budget <= 5 s")
    if a.profile:
        pr = cProfile.Profile()
        pr.enable()
        calibrate([xs, lo])
        pr.disable()
        s = io.StringIO()
        pstats.Stats(pr, stream=s).sort_stats("cumulative").print_stats(25)
        print(s.getvalue())
        s = io.StringIO()
        pstats.Stats(pr, stream=s).sort_stats("tottime").print_stats(15)
        print(s.getvalue())
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
