"""Write tests/data/stages/calibration_lownoise_estimates.json: the estimates and stds of
``calibrate`` on the simulator's paper calibration scene (seed 0) with a depth noise of 0.01 mm,
where the data see the cross-section laser's tilt to ~0.05 deg (well inside its 0.5 deg
tolerance), as computed before the tilt-prior rule learned to skip its data-only solve (commit
c1d4dda, native module built from it). tests/test_calibration_estimates.py compares today's
stage with it. Run from the repository root of a checkout of that commit:
PYTHONPATH=python python tests/data/stages/make_calibration_estimates_fixture.py
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

from cvrepair_rs.calibrate import calibrate
from cvrepair_rs.sim import SimConfig, simulate

OUT = Path(__file__).with_name("calibration_lownoise_estimates.json")
OVERRIDES = {"scanner__z_noise_mm": 0.01}


def estimates(cal: dict) -> dict:
    """The figures a calibration reports with a std: name -> (value, std)."""
    out = {k: (cal[k], cal[f"{k}_std"]) for k in ("radius_mm", "alpha_rc_deg", "d_rc_mm", "eccentricity_at_s0_mm")}
    for k, (v, s) in enumerate(zip(cal["eccentricity_mm"], cal["eccentricity_mm_std"])):
        out[f"eccentricity_mm[{k}]"] = (v, s)
    for name, m in cal["mounts"].items():
        out[f"{name}.laser_tilt_deg"] = (m["laser_tilt_deg"], m["laser_tilt_deg_std"])
        for k, (t, ts) in enumerate(zip(m["T_table_laser"], m["T_table_laser_std"])):
            for r in range(3):
                out[f"{name}.T_table_laser[{k}][{r}][3]"] = (t[r][3], ts[r][3])
        if "axis_trace" in m:
            tr = m["axis_trace"]
            out[f"{name}.trace_angle_deg"] = (tr["angle_deg"], tr["angle_deg_std"])
            out[f"{name}.trace_height_mm"] = (tr["height_mm"], tr["height_mm_std"])
    for r in range(3):
        out[f"T_table_stage[{r}][3]"] = (cal["T_table_stage"][r][3], cal["T_table_stage_std"][r][3])
        out[f"T_stage_part0[{r}][3]"] = (cal["T_stage_part0"][r][3], cal["T_stage_part0_std"][r][3])
    return out


def main() -> None:
    with tempfile.TemporaryDirectory() as d:
        files = simulate("calibration", d, seed=0, config=SimConfig.preset_config("paper", **OVERRIDES))
        cal = calibrate([files["calib_cross_section.h5"], files["calib_longitudinal.h5"]], radius_mm=25.0)
    OUT.write_text(json.dumps({"overrides": OVERRIDES, "notes": cal["notes"], "estimates": estimates(cal)}, indent=1) + "\n")
    print(f"wrote {OUT} ({OUT.stat().st_size} bytes)")


if __name__ == "__main__":
    main()
