"""The longitudinal mount's position along the rotation axis when no axial datum measures it
(issue 11: a reported std must describe the real error; docs/calibration.md section 4a).

A plain standard shows that position only relative to the cylinder, i.e. relative to where the
cross-section laser plane crosses the axis, and the gauge holds that crossing at nominal. A
cross-section mount turned about its in-plane axis moves the crossing by the lever from the laser
origin to the axis times the angle, which no cylinder shows. On a noise-free scan the fit's own std
of the position is 3e-5 mm while the position is off by that crossing's shift (0.066 mm on the
paper cell's 0.2 deg mount error, 2500 std). The std now carries the crossing's tolerance. Truth:
the simulator's."""

from __future__ import annotations

import numpy as np
import pytest

from cvrepair_rs.archive import read_scan
from cvrepair_rs.calibrate import calibrate
from cvrepair_rs.frames import inv

LONG, CROSS = "longitudinal", "cross-section slide"


def _crossing_x_S(T_stage_laser: np.ndarray) -> float:
    """x_S where the laser plane y_L = 0 crosses the rotation axis (the x_S line), mm."""
    n, o = T_stage_laser[:3, 1], T_stage_laser[:3, 3]
    return float(n @ o / n[0])


@pytest.mark.parametrize("overrides", [
    pytest.param({}, id="paper-cell"),
    pytest.param({"mounts__cross_section_error__rotation_deg": (1.5, 0.0, 0.35)}, id="cross-section-1p5deg-about-x_L"),
])
def test_unmeasured_axial_position_std_carries_the_cross_section_crossing(simulated, overrides):
    d = simulated("calibration", seed=1, ideal=True, **overrides)
    xs = read_scan(d / "calib_cross_section.h5", load_truth=True)
    lo = read_scan(d / "calib_longitudinal.h5", load_truth=True)
    cal = calibrate([xs, lo], radius_mm=25.0)
    ml = cal["mounts"][LONG]
    T_ts_e, T_ts_t = np.asarray(cal["T_table_stage"]), lo.truth["T_table_stage"]
    T_sl_e = inv(T_ts_e) @ np.asarray(ml["T_table_laser"])[0]
    T_sl_t = inv(T_ts_t) @ lo.truth["T_table_laser"][0]
    err = T_sl_e[0, 3] - T_sl_t[0, 3]
    std = ml["axial_position"]["x_S_mm_std"]
    assert not ml["axial_position"]["measured"]
    assert std == pytest.approx(float(np.asarray(ml["T_table_laser_std"])[0][0, 3]), rel=1e-9)
    # The error is the cross-section plane's unseen crossing shift: relative to that crossing the
    # position is exact on a noise-free scan (the fit has converged along the weak axial direction).
    xc_e = _crossing_x_S(inv(T_ts_e) @ np.asarray(cal["mounts"][CROSS]["T_table_laser"])[0])
    xc_t = _crossing_x_S(inv(T_ts_t) @ xs.truth["T_table_laser"][0])
    assert abs((T_sl_e[0, 3] - xc_e) - (T_sl_t[0, 3] - xc_t)) < 0.002
    assert abs(err) > 0.05                      # the crossing's shift is real on these cells
    assert abs(err) <= 3.0 * std, (err, std)
    # ... and the std is that tolerance (lever ~20 mm times the tilt prior), not a blanket widening.
    assert std < 1.5 * 20.0 * np.radians(max(0.5, np.hypot(0.5, 1.5) if overrides else 0.5)) + 0.01
