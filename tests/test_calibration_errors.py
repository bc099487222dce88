"""Bad input gives a CalibrationError that says what is missing, never a NaN result."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cvrepair_rs.archive import read_scan
from cvrepair_rs.calibrate import CalibrationParams, calibrate
from cvrepair_rs.errors import CalibrationError, InputError


@pytest.fixture(scope="module")
def scans(simulated):
    d = simulated("calibration", preset="paper", seed=0)
    return read_scan(d / "calib_cross_section.h5"), read_scan(d / "calib_longitudinal.h5")


def _subset(scan, rows, stations=None):
    kw = dict(x=scan.x[rows], z=scan.z[rows], t=scan.t[rows], theta=scan.theta[rows], station=scan.station[rows],
              intensity=None if scan.intensity is None else scan.intensity[rows])
    if stations is not None:
        kw["T_table_laser_nominal"] = scan.T_table_laser_nominal[stations]
    return dataclasses.replace(scan, **kw)


def test_too_few_valid_points(scans):
    xs, _ = scans
    x = xs.x.copy()
    x[:, ::2] = np.nan
    x[:, 1::4] = np.nan  # 3 of 4 points gone: ~11 per profile, then keep only a few profiles valid
    x[np.arange(xs.num_profiles) % 40 != 0] = np.nan
    with pytest.raises(CalibrationError, match="too few valid points|valid points"):
        calibrate([dataclasses.replace(xs, x=x)])


def test_less_than_a_quarter_revolution(scans):
    xs, _ = scans
    rows = np.flatnonzero(np.mod(xs.theta, 2 * np.pi) < np.radians(60))
    with pytest.raises(CalibrationError, match="quarter revolution"):
        calibrate([_subset(xs, rows)])


def test_surface_that_is_not_a_cylinder(scans):
    xs, _ = scans
    # A square bar seen edge-on: each profile a V, not a circular arc.
    z = (5.0 - np.abs(xs.x) * 0.9).astype(np.float32)
    with pytest.raises(CalibrationError, match="not a cylinder"):
        calibrate([dataclasses.replace(xs, z=np.where(np.isfinite(xs.z), z, np.nan))])


def test_single_station_reports_eccentricity_only_or_refuses_alpha(scans):
    xs, lo = scans
    one = _subset(xs, np.flatnonzero(xs.station == 0), stations=[0])
    with pytest.raises(CalibrationError, match="single station"):
        calibrate([one], params=CalibrationParams(require_alpha_rc=True))
    cal = calibrate([one, lo])
    assert cal["alpha_rc_observable"] is False and cal["alpha_rc_deg"] is None and cal["d_rc_mm"] is None
    assert any("single cross-section station" in n for n in cal["notes"])
    assert len(cal["eccentricity_mm"]) == 1 and abs(cal["eccentricity_mm"][0] - 0.6) < 0.01


def test_radius_far_from_the_data(scans):
    xs, _ = scans
    with pytest.raises(CalibrationError, match="far from the data"):
        calibrate([xs], radius_mm=30.0)
    with pytest.raises(InputError, match="radius_mm"):
        calibrate([xs], radius_mm=float("nan"))


def test_missing_cross_section_and_duplicate_mounts(scans):
    xs, lo = scans
    with pytest.raises(CalibrationError, match="cross-section"):
        calibrate([lo])
    with pytest.raises(CalibrationError, match="mount"):
        calibrate([xs, dataclasses.replace(lo, scanner={**lo.scanner, "mount": xs.mount})])


def test_bad_parameters_and_binding_inputs(scans):
    from cvrepair_rs import _native
    from cvrepair_rs.errors import ConfigError

    xs, _ = scans
    with pytest.raises(ConfigError, match="tilt_prior_deg"):
        calibrate([xs], params={"tilt_prior_deg": -1})
    x = np.zeros((4, 10))
    eye = np.eye(4)[None]
    free = ([False, True, True], [[False, True, True]], [True, True, False, False], True)
    with pytest.raises(InputError, match="theta"):
        _native.fit_cylinder_joint(x, x, np.zeros(3), np.zeros(4, dtype=np.int64), eye, [0.0] * 4, 25.0, *free)
    with pytest.raises(InputError, match="station"):
        _native.fit_cylinder_joint(x, x, np.zeros(4), np.array([0, 0, 1, 0]), eye, [0.0] * 4, 25.0, *free)
    with pytest.raises(InputError, match="T_stage_laser"):
        _native.fit_cylinder_joint(x, x, np.zeros(4), np.zeros(4, dtype=np.int64), np.eye(3)[None], [0.0] * 4, 25.0, *free)
    with pytest.raises(CalibrationError, match="valid points"):
        _native.fit_cylinder_joint(np.full((4, 10), np.nan), x, np.zeros(4), np.zeros(4, dtype=np.int64), eye, [0.0] * 4,
                                   25.0, *free)
    bad = _native.fit_ellipses_batch(np.full((2, 8), np.nan), np.full((2, 8), np.nan), 25.0)
    assert not bad["ok"].any() and np.all(bad["params"] == 0) and len(bad["errors"]) == 2
