"""Sweep of the simulated calibration scene over the misalignment and the noise, writing a table of
errors of both methods (the paper's, corrected; the joint estimator) against the simulator's truth:
d_rc 0-2 mm, alpha_rc 0-1 deg, cross-section laser tilt 0-3 deg, z noise 0.02-0.3 mm.

Run: python benchmarks/bench_calibration_sweep.py [--out benchmarks/results/calibration_sweep.md]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from cvrepair_rs.archive import read_scan
from cvrepair_rs.calibrate import calibrate
from cvrepair_rs.errors import CvRepairError
from cvrepair_rs.io import atomic_write
from cvrepair_rs.sim import SimConfig, simulate

BASE = {"d_rc": 0.6, "alpha": 0.05, "tilt": 0.4, "noise": 0.08}
SWEEP = [("d_rc", v) for v in (0.0, 0.3, 1.0, 2.0)] + [("alpha", v) for v in (0.0, 0.2, 0.5, 1.0)] + \
        [("tilt", v) for v in (0.0, 1.0, 3.0)] + [("noise", v) for v in (0.02, 0.15, 0.3)]


def run(case: dict, seed: int, tmp: Path) -> dict:
    # The tilt is put into the cross-section mount's error about x_L (which tilts y_L against x_T).
    cfg = SimConfig.preset_config(
        "paper", mounting__eccentricity_mm=case["d_rc"], mounting__alpha_rc_deg=case["alpha"],
        mounts__cross_section_error__rotation_deg=(case["tilt"], 0.0, 0.0), scanner__z_noise_mm=case["noise"])
    # With the tilt direction perpendicular to the offset, d_rc equals the eccentricity at x_S = 0.
    out = tmp / f"s{seed}_{abs(hash(tuple(sorted(case.items()))))}"
    simulate("calibration", out, seed=seed, config=cfg)
    xs = read_scan(out / "calib_cross_section.h5", load_truth=True)
    lo = read_scan(out / "calib_longitudinal.h5")
    t0 = time.perf_counter()
    cal = calibrate([xs, lo])
    dt = time.perf_counter() - t0
    tr = xs.truth
    paper = cal["methods"]["paper"]
    return {
        "time_s": dt,
        "joint_d_rc": cal["d_rc_mm"] - tr["d_rc_mm"], "paper_d_rc": paper["d_rc_mm"] - tr["d_rc_mm"],
        "joint_alpha": cal["alpha_rc_deg"] - tr["alpha_rc_deg"], "paper_alpha": paper["alpha_rc_deg"] - tr["alpha_rc_deg"],
        "paper1_alpha": paper["single_station_alpha_rc_deg"] - tr["alpha_rc_deg"],
        "joint_ecc": float(np.max(np.abs(np.array(cal["eccentricity_mm"]) - tr["eccentricity_mm"]))),
        "paper_ecc": float(np.max(np.abs(np.array(paper["eccentricity_mm"]) - tr["eccentricity_mm"]))),
        "joint_r": cal["radius_mm"] - 25.0,
        "joint_tilt": cal["mounts"]["cross-section slide"]["laser_tilt_deg"] - tr["laser_tilt_deg"],
        "tilt_std": cal["mounts"]["cross-section slide"]["laser_tilt_deg_std"],
        "comp": cal["compensation"]["longitudinal"]["reduction"],
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "calibration_sweep.md")
    a = ap.parse_args()
    lines = ["# Calibration sweep (paper preset, simulated cell; errors = estimate - truth, worst over seeds)", "",
             f"Base: {BASE}; {a.seeds} seeds per row. 'paper 1-st' = the paper's single-station Eqs. (1)-(10) "
             "(mean over stations); 'paper 3-st' = the stations' E_i combined.", "",
             "| varied | value | joint d_rc mm | paper 3-st d_rc mm | joint alpha deg | paper 3-st alpha deg | "
             "paper 1-st alpha deg | joint max ecc mm | paper max ecc mm | joint radius mm | joint tilt deg (std) | "
             "compensation | time s |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    with tempfile.TemporaryDirectory() as td:
        for name, value in SWEEP:
            case = dict(BASE, **{name: value})
            rows = []
            for seed in range(a.seeds):
                try:
                    rows.append(run(case, seed, Path(td)))
                except CvRepairError as exc:
                    print(f"{name}={value} seed {seed}: {type(exc).__name__}: {exc}")
            if not rows:
                continue

            def worst(k):
                v = [r[k] for r in rows if r[k] is not None]
                return max(v, key=abs) if v else float("nan")
            line = (f"| {name} | {value} | {worst('joint_d_rc'):+.4f} | {worst('paper_d_rc'):+.4f} | {worst('joint_alpha'):+.4f} | "
                    f"{worst('paper_alpha'):+.4f} | {worst('paper1_alpha'):+.2f} | {worst('joint_ecc'):.4f} | {worst('paper_ecc'):.4f} | "
                    f"{worst('joint_r'):+.4f} | {worst('joint_tilt'):+.3f} ({max(r['tilt_std'] for r in rows):.3f}) | "
                    f"{min(r['comp'] for r in rows):.3f} | {np.mean([r['time_s'] for r in rows]):.2f} |")
            print(line, flush=True)
            lines.append(line)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(a.out, "w") as fh:
        fh.write("\n".join(lines) + "\n")
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
