"""The calibration's estimates stay where they were before the stage learned to skip work: on
the simulator's paper calibration scene with a 0.01 mm depth noise (seed 0; the cross-section
laser's tilt is measured at 0.38 +- 0.16 deg there, inside its 0.5 deg tolerance, so the
tilt-prior rule now decides from the fit with the prior and does not solve the data alone) every
figure with a std is within 0.1 of that std of the values the stage gave before
(tests/data/stages/calibration_lownoise_estimates.json, written by
tests/data/stages/make_calibration_estimates_fixture.py), and the notes are the same up to the
std figures they quote (those follow the std model, which may change while the estimates stay)."""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

from cvrepair_rs.calibrate import calibrate

STAGES = Path(__file__).parent / "data" / "stages"
FIXTURE = STAGES / "calibration_lownoise_estimates.json"


def test_estimates_within_a_tenth_of_their_std_of_before(simulated):
    sys.path.insert(0, str(STAGES))
    try:
        from make_calibration_estimates_fixture import estimates
    finally:
        sys.path.remove(str(STAGES))
    before = json.loads(FIXTURE.read_text())
    d = simulated("calibration", preset="paper", seed=0, **before["overrides"])
    cal = calibrate([d / "calib_cross_section.h5", d / "calib_longitudinal.h5"], radius_mm=25.0)
    now = estimates(cal)
    assert set(now) == set(before["estimates"])
    off = {k: (v, now[k][0], s) for k, (v, s) in before["estimates"].items() if not abs(now[k][0] - v) <= 0.1 * s}
    assert not off, f"moved by more than 0.1 std (before, now, std): {off}"
    def figures_masked(notes: list[str]) -> list[str]:
        return [re.sub(r"\d+(\.\d+)?", "#", n) for n in notes]

    assert figures_masked(cal["notes"]) == figures_masked(before["notes"])
