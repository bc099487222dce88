"""Calibration on simulated cells with truth (paper and industrial presets, several seeds):
misalignment figures, radius, laser tilt, the longitudinal mount's axis trace, compensation,
std honesty, calibration.json round trip. Truth is read only here, never by the estimator."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from cvrepair_rs.archive import read_scan
from cvrepair_rs.calibrate import calibrate, load_calibration, radial_deviation, write_calibration
from cvrepair_rs.frames import inv

CASES = [("paper", 0, {}), ("paper", 1, {}), ("paper", 2, {}), ("industrial", 0, {"quick": True})]
_cache: dict = {}


def _run(simulated, preset, seed, overrides):
    key = (preset, seed, tuple(sorted(overrides.items())))
    if key not in _cache:
        d = simulated("calibration", preset=preset, seed=seed, **overrides)
        xs = read_scan(d / "calib_cross_section.h5", load_truth=True)
        lo = read_scan(d / "calib_longitudinal.h5", load_truth=True)
        _cache[key] = (calibrate([d / "calib_cross_section.h5", d / "calib_longitudinal.h5"], radius_mm=25.0), xs, lo)
    return _cache[key]


def _axis_trace_truth(lo):
    T_L_S = inv(lo.truth["T_table_laser"][0]) @ lo.truth["T_table_stage"]
    d, p = T_L_S[:3, 0], T_L_S[:3, 3]
    q = p - p[0] / d[0] * d
    return math.degrees(math.atan2(d[2], d[0])), q[2], q[1]


@pytest.mark.parametrize("preset,seed,overrides", CASES)
def test_misalignment_radius_and_axis_within_tolerance(simulated, preset, seed, overrides):
    cal, xs, lo = _run(simulated, preset, seed, overrides)
    tr = xs.truth
    assert cal["alpha_rc_observable"] is True
    assert abs(cal["radius_mm"] - 25.0) <= 0.01
    assert abs(cal["alpha_rc_deg"] - tr["alpha_rc_deg"]) <= 0.01
    assert abs(cal["d_rc_mm"] - tr["d_rc_mm"]) <= 0.01
    np.testing.assert_allclose(cal["eccentricity_mm"], tr["eccentricity_mm"], atol=0.01)
    # Laser tilt of the cross-section mount: second-order observable, within 3 reported std.
    m = cal["mounts"]["cross-section slide"]
    assert abs(m["laser_tilt_deg"] - tr["laser_tilt_deg"]) <= 3 * m["laser_tilt_deg_std"]
    # Longitudinal mount: the axis trace in the laser plane (first order) and its normal offset.
    ml = cal["mounts"]["longitudinal"]
    ang, height, normal = _axis_trace_truth(lo)
    t = ml["axis_trace"]
    assert abs(t["angle_deg"] - ang) <= 0.01
    assert abs(t["height_mm"] - height) <= 0.02
    assert abs(t["normal_offset_mm"] - normal) <= 3 * t["normal_offset_mm_std"]
    # Its tilt out of the laser plane (second order, like the normal offset): see the std test.
    assert abs(ml["laser_tilt_deg"] - lo.truth["laser_tilt_deg"]) < 0.3
    # The per-mount poses are rigid, one per station, and the held DOFs are reported.
    assert np.array(m["T_table_laser"]).shape == (3, 4, 4) and np.array(ml["T_table_laser"]).shape == (1, 4, 4)
    assert any("along the axis" in h for h in ml["held_dofs"])


def test_reported_std_is_consistent_with_actual_error_over_seeds(simulated):
    """z = error / reported std over three paper seeds and every figure: none beyond 4, and their
    RMS between 0.3 and 2 (a std ten times too small or too large fails)."""
    z = []
    for preset, seed, ov in CASES[:3]:
        cal, xs, lo = _run(simulated, preset, seed, ov)
        tr = xs.truth
        z.append((cal["radius_mm"] - 25.0) / cal["radius_mm_std"])
        z.append((cal["alpha_rc_deg"] - tr["alpha_rc_deg"]) / cal["alpha_rc_deg_std"])
        z.append((cal["d_rc_mm"] - tr["d_rc_mm"]) / cal["d_rc_mm_std"])
        z += list((np.array(cal["eccentricity_mm"]) - tr["eccentricity_mm"]) / np.array(cal["eccentricity_mm_std"]))
        ml = cal["mounts"]["longitudinal"]
        ang, height, _ = _axis_trace_truth(lo)
        z.append((ml["axis_trace"]["angle_deg"] - ang) / ml["axis_trace"]["angle_deg_std"])
        z.append((ml["axis_trace"]["height_mm"] - height) / ml["axis_trace"]["height_mm_std"])
        z.append((ml["laser_tilt_deg"] - lo.truth["laser_tilt_deg"]) / ml["laser_tilt_deg_std"])
    z = np.array(z)
    assert np.all(np.abs(z) < 4.0), z
    assert 0.3 < np.sqrt(np.mean(z ** 2)) < 2.0, z


def test_compensation_reduces_the_radial_deviation_by_90_percent(simulated):
    cal, xs, lo = _run(simulated, "paper", 0, {})
    for mount in ("cross-section slide", "longitudinal"):
        c = cal["compensation"][mount]
        assert c["before"]["systematic_rms_mm"] > 0.3, c  # the paper's > 0.6 mm class of error
        assert c["reduction"] >= 0.90, c
    # Independently of the report: reconstruct the longitudinal scan with and without.
    T_ts, T_sp = np.array(cal["T_table_stage"]), np.array(cal["T_stage_part0"])
    before = radial_deviation(lo, lo.T_table_laser_nominal, np.eye(4), np.eye(4), 25.0)["deviation"]
    after = radial_deviation(lo, np.array(cal["mounts"]["longitudinal"]["T_table_laser"]), T_ts, T_sp, 25.0)["deviation"]
    assert abs(np.median(after)) < 0.01 and np.percentile(np.abs(after), 90) < 0.2
    assert np.percentile(np.abs(before), 90) > 0.5


def test_calibration_json_round_trip_and_contents(simulated, tmp_path):
    cal, xs, lo = _run(simulated, "paper", 0, {})
    path = write_calibration(tmp_path / "calibration.json", cal)
    text = path.read_text(encoding="utf-8")
    assert "NaN" not in text and "Infinity" not in text
    raw = json.loads(text)
    for key in ("T_table_stage", "standard_part", "T_stage_part0", "alpha_rc_deg", "d_rc_mm", "eccentricity_mm",
                "radius_mm", "mounts", "alpha_rc_deg_std", "d_rc_mm_std", "eccentricity_mm_std", "radius_mm_std",
                "stations", "methods"):
        assert key in raw, key
    assert raw["standard_part"] == xs.part_name
    for name, m in raw["mounts"].items():
        for key in ("T_table_laser", "rotation_axis_L", "laser_tilt_deg", "laser_tilt_deg_std", "held_dofs", "residual_rms_mm"):
            assert key in m, (name, key)
        assert set(m["rotation_axis_L"]) >= {"point", "direction"}
    assert set(raw["methods"]) == {"joint", "paper"}
    assert len(raw["stations"]) == 3 and len(raw["stations"][0]["centre_L_mm"]) == raw["stations"][0]["n_profiles"]
    loaded = load_calibration(path)
    assert loaded["T_table_stage"].shape == (4, 4)
    assert loaded["mounts"]["cross-section slide"]["T_table_laser"].shape == (3, 4, 4)
    # The paper's method, side by side: its E_i radius is the eccentricity (paper: 0.6 +- 0.08 mm).
    paper = raw["methods"]["paper"]
    np.testing.assert_allclose(paper["eccentricity_mm"], xs.truth["eccentricity_mm"], atol=0.02)
    assert abs(paper["alpha_rc_deg"] - xs.truth["alpha_rc_deg"]) < 0.02


def test_reconstruction_with_calibration_json_puts_the_cylinder_on_its_radius(simulated, tmp_path):
    """The calibration written to disk, resolved by the reconstruction's own pose lookup
    (``reconstruct.poses_for``), reconstructs the longitudinal scan onto the nominal radius."""
    from cvrepair_rs.reconstruct import poses_for, reconstruct

    cal, xs, lo = _run(simulated, "paper", 0, {})
    loaded = load_calibration(write_calibration(tmp_path / "calibration.json", cal))
    for scan in (lo, xs):
        poses = poses_for(scan, loaded)
        cloud = reconstruct(scan, frame="part", T_table_laser=poses.T_table_laser, T_table_stage=poses.T_table_stage,
                            T_stage_part0=poses.T_stage_part0)
        dev = np.hypot(cloud.points[:, 1], cloud.points[:, 2]) - 25.0
        nominal = reconstruct(scan, frame="part")
        dev0 = np.hypot(nominal.points[:, 1], nominal.points[:, 2]) - 25.0
        assert abs(np.median(dev)) < 0.01 and np.percentile(np.abs(dev), 90) < 0.2, scan.mount
        assert np.percentile(np.abs(dev0), 90) > 0.5


def test_encoder_offset_is_absorbed_in_the_centre_line_phase(simulated):
    """An encoder offset (reading - physical angle) is, for a cylinder, the same as the phase of
    its centre line: the calibration recovers the centre line at reading 0 (as the simulator
    folds the offset into T_stage_part0) and holds the unobservable roll about it."""
    d = simulated("calibration", preset="paper", seed=0, stage__encoder_offset_rad=0.3)
    xs = read_scan(d / "calib_cross_section.h5", load_truth=True)
    cal = calibrate([xs])
    T, Tt = np.array(cal["T_stage_part0"]), xs.truth["T_stage_part0"]
    np.testing.assert_allclose(T[1:3, 3], Tt[1:3, 3], atol=0.01)        # centre line at x_S = 0
    np.testing.assert_allclose(T[:3, 0], Tt[:3, 0], atol=2e-4)           # its direction
    assert abs(cal["alpha_rc_deg"] - xs.truth["alpha_rc_deg"]) < 0.01
    assert cal["compensation"]["cross-section slide"]["reduction"] > 0.9
