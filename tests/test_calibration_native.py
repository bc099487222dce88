"""The calibration stage in the core crate (``cvrepair::calibrate`` through
``_native.calibrate_stage``) gives the calibration.json the Python implementation gave on the
simulator's paper calibration scene (seed 0): the fixture tests/data/stages/calibration_paper_seed0.json
was written by that implementation (tests/data/stages/make_calibration_fixture.py at commit
e7b62d9). Same keys everywhere; poses within 1e-6 mm (translations) and 1e-8 (rotation
entries); every std within 0.8-1.4 x the fixture's (the fixture's stds come from the former
covariance sigma_hat^2 (J^T W J)^-1; the stage now reports the robust sandwich, docs/calibration.md
section 3, which moves them by 0.89-1.34 x on this scene; before that change every std agreed within
1 %), and notes equal with their numbers masked; every other number within 1e-6 relative, except the roots of the
paper's single-station equations (a nearly degenerate 2x2 system solved by a numeric-Jacobian
Gauss-Newton: 1e-4). Refusals carry their reason and fields."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import pytest

from cvrepair_rs.archive import read_scan
from cvrepair_rs.calibrate import calibrate
from cvrepair_rs.errors import CalibrationError, refusal_fields, refusal_reason

FIXTURE = Path(__file__).parent / "data" / "stages" / "calibration_paper_seed0.json"
_NUMBER = re.compile(r"[0-9]+(\.[0-9]+)?")
ROOT_KEYS = ("x_A_mm", "x_ra", "alpha_rc_deg", "d_rc_mm", "equation_residual")


@pytest.fixture(scope="module")
def cal_dir(simulated):
    return simulated("calibration", preset="paper", seed=0)


@pytest.fixture(scope="module")
def native(cal_dir):
    return calibrate([cal_dir / "calib_cross_section.h5", cal_dir / "calib_longitudinal.h5"], radius_mm=25.0)


def _tolerance(path: str, expected: float) -> float:
    leaf = path.rsplit(".", 1)[-1].split("[", 1)[0]
    if leaf.endswith("_std") or ".rotation_axis_L.point_std" in path or "direction_std" in path:
        return math.inf
    if ".per_station" in path and leaf in ROOT_KEYS or leaf.startswith("single_station"):
        return 1e-4
    if leaf.startswith("T_") and not leaf.endswith("_std"):
        col = int(path.rsplit("[", 1)[-1].rstrip("]"))
        return 1e-6 if col == 3 else 1e-8
    return 1e-6 * abs(expected) + 1e-9


def _compare(expected, got, path: str, out: list[str]) -> None:
    if isinstance(expected, dict):
        if set(expected) != set(got):
            out.append(f"{path}: keys differ: {sorted(set(expected) ^ set(got))}")
            return
        for k in expected:
            _compare(expected[k], got[k], f"{path}.{k}", out)
    elif isinstance(expected, list):
        if not isinstance(got, list) or len(expected) != len(got):
            out.append(f"{path}: length {len(expected)} vs {len(got) if isinstance(got, list) else got!r}")
            return
        for i, (e, g) in enumerate(zip(expected, got)):
            _compare(e, g, f"{path}[{i}]", out)
    elif isinstance(expected, (bool, str)) or expected is None:
        if path in (".created",) or path.endswith(".archive"):
            return
        if path.startswith(".notes") and isinstance(expected, str) and isinstance(got, str):
            expected, got = _NUMBER.sub("#", expected), _NUMBER.sub("#", got)
        if expected != got:
            out.append(f"{path}: {expected!r} vs {got!r}")
    else:
        if isinstance(got, bool) or not isinstance(got, (int, float)) or not math.isfinite(got):
            out.append(f"{path}: {expected!r} vs {got!r}")
            return
        tol = _tolerance(path, expected)
        if tol == math.inf:
            if not (0.8 * abs(expected) - 1e-9 <= abs(got) <= 1.4 * abs(expected) + 1e-9):
                out.append(f"{path}: {expected!r} vs {got!r} (std ratio outside 0.8-1.4)")
            return
        if abs(got - expected) > tol:
            out.append(f"{path}: {expected!r} vs {got!r} (|diff| {abs(got - expected):.3g} > {tol:.3g})")


def test_native_stage_equals_the_python_implementation(native):
    expected = json.loads(FIXTURE.read_text())
    problems: list[str] = []
    _compare(expected, native, "", problems)
    assert not problems, "\n".join(problems[:40])
    assert native["mounts"]["longitudinal"]["archive"].endswith("calib_longitudinal.h5")


def test_native_refusal_names_the_reason_and_the_values(cal_dir):
    """A cross-section scan whose claimed noise is far below its residuals: the refusal is a
    CalibrationError whose reason and fields say which fit, by how much and against what."""
    xs = read_scan(cal_dir / "calib_cross_section.h5")
    with pytest.raises(CalibrationError) as err:
        calibrate([xs], radius_mm=25.0, params={"max_residual_to_noise": 1.01, "residual_floor_mm": 0.0,
                                                "max_residual_mm": 0.01})
    assert refusal_reason(err.value) == "not_circular_arcs"
    fields = refusal_fields(err.value)
    assert fields["max_residual_mm"] == 0.01 and fields["median_residual_mm"] > 0.05
    assert "not circular arcs" in str(err.value)
