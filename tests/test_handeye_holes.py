"""The native marker-hole detector (``cvrepair::handeye::detect_holes``) against the Python
implementation it replaced (``tests/handeye_holes_reference.py``, moved verbatim) on simulated
marker scans: the same cavities, statuses and reasons, the same rim crossings, and centres equal
to rounding.

Tolerances: the two differ only in floating-point summation order (BLAS matrix products in the
cylinder fit, LAPACK's least squares for the circle's start), so continuous figures agree to
~1e-9 relative; centres are compared at 1e-6 mm (the posterior's lattice snapping would turn a
real difference into a jump of 0.004 mm or more), counts and texts exactly."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cvrepair_rs.archive import read_scan
from cvrepair_rs.errors import CalibrationError, InputError, refusal_reason
from cvrepair_rs.handeye import HandEyeParams, detect_holes, laser_ray_directions, scan_noise
from cvrepair_rs.reconstruct import reconstruct
from handeye_holes_reference import detect_holes as detect_holes_reference


def _kw(scan):
    tr = scan.truth
    return {"frame": "part", "T_table_laser": tr["T_table_laser"], "T_table_stage": tr["T_table_stage"], "T_stage_part0": np.eye(4)}


@pytest.fixture(scope="module")
def paper(simulated):
    scan = read_scan(simulated("markers") / "markers.h5", load_truth=True)
    return scan, reconstruct(scan, **_kw(scan)), scan_noise(scan)


def _compare(native: dict, ref: dict) -> None:
    assert len(native["holes"]) == len(ref["holes"]) > 0
    for a, b in zip(native["holes"], ref["holes"]):
        assert set(a) == set(b), set(a) ^ set(b)
        for k in ("status", "reason", "rim_fit", "n_rim", "n_points", "n_entry_labels", "n_shadow_labels"):
            assert a.get(k) == b.get(k), (k, a.get(k), b.get(k))
        for k in ("axial_mm", "arc_mm", "rim_rms_mm", "radius_mm", "coverage_deg", "mislabelled_fraction", "centre_std_mm",
                  "crossing_centre_shift_mm"):
            if b.get(k) is None:
                assert a.get(k) is None, k
            else:
                assert abs(a[k] - b[k]) <= 1e-6 * max(1.0, abs(b[k])), (k, a[k], b[k])
        if "centre_S0" in b:
            assert np.abs(a["centre_S0"] - b["centre_S0"]).max() < 1e-6, (a["centre_S0"], b["centre_S0"])
            assert np.abs(a["centre_cov_S0"] - b["centre_cov_S0"]).max() < 1e-9
    for k, v in ref["thresholds"].items():
        assert np.allclose(native["thresholds"][k], v, rtol=1e-9, atol=0), k
    assert abs(native["cylinder"]["radius_mm"] - ref["cylinder"]["radius_mm"]) < 1e-9
    assert np.abs(native["cylinder"]["point"] - ref["cylinder"]["point"]).max() < 1e-9


@pytest.mark.parametrize("params", [HandEyeParams(), HandEyeParams(fast_paths=False, hole_diameter_mm=5.0),
                                    HandEyeParams(shadow_labels=False, hole_walls="radial")],
                         ids=["default", "reference-paths", "radial-no-shadow"])
def test_native_detector_matches_the_python_reference(paper, params) -> None:
    scan, cloud, noise = paper
    native, ref = detect_holes(cloud, params, noise=noise), detect_holes_reference(cloud, params, noise=noise)
    _compare(native, ref)
    assert sum(h["status"] == "ok" for h in native["holes"]) == 16


def test_native_entry_labels_match_the_reference(paper) -> None:
    scan, cloud, noise = paper
    p = HandEyeParams(entry_labels=True)
    rays = laser_ray_directions(scan, cloud, _kw(scan))
    native, ref = detect_holes(cloud, p, rays=rays, noise=noise), detect_holes_reference(cloud, p, rays=rays, noise=noise)
    _compare(native, ref)
    assert sum(h["n_entry_labels"] for h in native["holes"]) > 100


def test_detector_refusals_name_the_values(paper) -> None:
    scan, cloud, noise = paper
    from dataclasses import replace

    short = replace(cloud, profile=cloud.profile[:-1])
    with pytest.raises(InputError, match="points but") as e:
        detect_holes(short, noise=noise)
    assert refusal_reason(e.value) == "cloud_arrays"
    with pytest.raises(InputError, match="depth_noise_mm = 0") as e:
        detect_holes(cloud, noise={"depth_noise_mm": 0.0, "lateral_jitter_mm": 0.0})
    assert refusal_reason(e.value) == "invalid_noise"
    few = cloud.select(np.arange(50))
    with pytest.raises(CalibrationError, match="50 points"):
        detect_holes(few, noise=noise)
    assert math.isfinite(detect_holes(cloud, noise=noise)["cylinder"]["radius_mm"])
