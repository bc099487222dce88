"""Defect identification against the simulator's truth: the clay lump on the pipe and the dent,
several seeds and mountings. Poses: the simulator's true scanner and stage poses (calibration is
another stage's job), the archive's nominal mounting as the prior."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cvrepair_rs import archive, frames, io
from cvrepair_rs.identify import IdentifyParams, identify

CASES = [
    ("clay_lump", 0, {}),
    ("clay_lump", 1, {"mounting__eccentricity_mm": 1.2, "mounting__eccentric_phase_deg": 200.0,
                      "mounting__alpha_rc_deg": 0.12, "mounting__tilt_phase_deg": 10.0}),
    ("dent", 2, {}),
    ("dent", 3, {"mounting__eccentricity_mm": 0.3, "mounting__eccentric_phase_deg": -70.0, "mounting__alpha_rc_deg": 0.2}),
]
FILES = {"clay_lump": ("clay_lump.h5", "pipe.stl"), "dent": ("dent.h5", "dent_part.stl")}


def _run(simulated, scene, seed, overrides):
    folder = simulated(scene, seed=seed, **overrides)
    h5, stl = FILES[scene]
    scan = archive.read_scan(folder / h5, load_truth=True)
    truth = scan.truth
    insp = identify(scan, None, folder / stl, T_table_laser=truth["T_table_laser"], T_table_stage=truth["T_table_stage"])
    return folder, scan, truth, insp


@pytest.fixture(scope="module")
def results(simulated):
    return {i: _run(simulated, *case) for i, case in enumerate(CASES)}


@pytest.mark.parametrize("case", range(len(CASES)), ids=[f"{c[0]}-seed{c[1]}" for c in CASES])
def test_defect_matches_truth(results, case):
    _, _, truth, insp = results[case]
    kind = truth["defect_kind"][0].decode()
    assert len(insp.defects) == 1, f"expected one {kind} defect, got {[(d['kind'], d['area_mm2']) for d in insp.defects]}"
    d = insp.defects[0]
    assert d["kind"] == kind
    err_c = np.linalg.norm(np.asarray(d["centroid_mm"]) - truth["defect_centroid_P"][0])
    assert err_c < 0.3, f"centroid off by {err_c:.3f} mm"
    v_true = float(truth["defect_volume_mm3"][0])
    assert abs(d["volume_mm3"] - v_true) < 0.03 * v_true, f"volume {d['volume_mm3']:.2f} vs {v_true:.2f} mm^3"
    h_true = float(truth["defect_max_height_mm"][0])
    assert abs(d["max_height_mm"] - h_true) < 0.1, f"max height {d['max_height_mm']:.3f} vs {h_true}"
    # The footprint beyond the grow threshold lies inside the true footprint and covers most of it.
    assert 0.7 * truth["defect_area_mm2"][0] < d["area_mm2"] <= 1.05 * truth["defect_area_mm2"][0]
    lo, hi = np.asarray(d["bbox_min_mm"]), np.asarray(d["bbox_max_mm"])
    assert np.all(lo <= d["centroid_mm"]) and np.all(d["centroid_mm"] <= hi)
    assert d["n_points"] == insp.defect_points[0].shape[0] > 100
    t0, t1 = d["phi_range_rad"]
    assert 0 < t1 - t0 < 1.5, "a compact defect spans a short arc, also across phi = 0"
    # the defect's points carry the defect's sign
    dev = insp.cloud.scalars["deviation"][insp.defect_points[0]]
    assert np.mean(dev) * (1 if kind == "excess" else -1) > 0.1


@pytest.mark.parametrize("case", range(len(CASES)), ids=[f"{c[0]}-seed{c[1]}" for c in CASES])
def test_registration_matches_truth_and_holds_the_axis(results, case):
    _, scan, truth, insp = results[case]
    reg = insp.registration
    T_est, T_true, T_prior = reg["T_stage_part0"], truth["T_stage_part0"], reg["T_stage_part0_prior"]
    np.testing.assert_allclose(T_prior, scan.T_stage_part0_nominal)
    # E maps the estimated part frame to the true one; for a turned part only a turn about and a
    # slide along +x_P are unobservable, so E's tilt and its offset of the axis must vanish.
    E = frames.inv(T_true) @ T_est
    rotvec_deg = np.degrees(np.array([E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1]]) / 2)
    tilt_deg = float(np.hypot(rotvec_deg[1], rotvec_deg[2]))
    assert tilt_deg < 0.01, f"axis tilt error {tilt_deg:.5f} deg"
    for x in (0.0, 50.0, 100.0):
        moved = frames.apply(E, np.array([[x, 0.0, 0.0]]))[0]
        assert np.hypot(moved[1], moved[2]) < 0.02, f"axis offset error at x = {x}: {moved}"
    # held: the turn about and the slide along the axis, left at the prior
    kinds = sorted(h["kind"] for h in reg["held_directions"])
    assert kinds == ["rotation", "translation"], reg["held_directions"]
    assert all(abs(h["axis"][0]) > 0.999 for h in reg["held_directions"])
    C = reg["T_part_priorpart"]
    assert abs(np.degrees(C[2, 1] - C[1, 2]) / 2) < 1e-3, "rotation about the axis moved from the prior"
    assert abs(C[0, 3]) < 2e-3, f"slide along the axis moved from the prior by {C[0, 3]:.4f} mm"
    assert reg["converged"] and reg["fitness"] > 0.9


def test_outputs_follow_the_conventions(results, tmp_path):
    _, _, truth, insp = results[0]
    written = insp.write(tmp_path)
    doc = json.loads((tmp_path / "defects.json").read_text())
    assert doc["frame"] == "part"
    keys = {"kind", "centroid_mm", "bbox_min_mm", "bbox_max_mm", "volume_mm3", "max_height_mm", "area_mm2", "n_points"}
    assert keys <= set(doc["defects"][0])
    assert np.asarray(doc["registration"]["T_stage_part0"]).shape == (4, 4)
    assert {"rmse", "fitness", "held_directions"} <= set(doc["registration"])
    assert {"noise_sigma_mm", "seed_threshold_mm", "min_area_mm2", "k_sigma"} <= set(doc["thresholds"])
    ply = io.read_ply(tmp_path / doc["defects"][0]["point_cloud"])
    assert ply["points"].shape == (doc["defects"][0]["n_points"], 3)
    np.testing.assert_allclose(ply["points"].mean(axis=0), truth["defect_centroid_P"][0], atol=3.0)
    full = io.read_ply(tmp_path / "deviation.ply")
    assert {"deviation", "red", "green", "blue"} <= set(full["scalars"])
    grid = np.load(tmp_path / "deviation_grid.npz")
    assert grid["label"].max() == 1 and grid["smoothed_mm"].shape == grid["label"].shape
    for png in ("deviation_map.png", "deviation_3d.png"):
        assert (tmp_path / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert set(written) >= {"defects.json", "deviation.ply", "deviation_map.png", "deviation_3d.png", "deviation_grid.npz"}


def test_params_are_validated():
    with pytest.raises(Exception, match="extra"):
        IdentifyParams(k_sigmaa=3)
    with pytest.raises(Exception):
        IdentifyParams(k_sigma=-1)
