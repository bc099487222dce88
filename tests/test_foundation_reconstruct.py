"""Reconstruction: exactness on the analytic cylinder, agreement with a numpy reference chain,
pose resolution from calibration.json, provenance."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cvrepair_rs.archive import read_scan
from cvrepair_rs.errors import CalibrationError, InputError
from cvrepair_rs.frames import Rx, inv
from cvrepair_rs.reconstruct import poses_for, reconstruct
from cvrepair_rs.sim import CROSS_SECTION, LONGITUDINAL, Cell, SimConfig


def reference_chain(scan, T_tl, T_ts, T_sp, frame="part"):
    """Plain numpy CONVENTIONS chain, one profile at a time (test reference only)."""
    out = []
    for m in range(scan.x.shape[0]):
        ok = np.isfinite(scan.x[m]) & np.isfinite(scan.z[m])
        pL = np.stack([scan.x[m, ok], np.zeros(ok.sum()), scan.z[m, ok], np.ones(ok.sum())]).astype(np.float64)
        T = {"laser": np.eye(4), "table": T_tl[scan.station[m]],
             "stage": inv(T_ts) @ T_tl[scan.station[m]],
             "part": inv(T_sp) @ Rx(-scan.theta[m]) @ inv(T_ts) @ T_tl[scan.station[m]]}[frame]
        out.append((T @ pL)[:3].T)
    return np.concatenate(out)


@pytest.fixture(scope="module")
def ideal_cell() -> Cell:
    return Cell(SimConfig.preset_config("paper", ideal=True), seed=3)


@pytest.mark.parametrize("mount", [CROSS_SECTION, LONGITUDINAL])
def test_noise_free_scan_lies_on_the_analytic_cylinder(ideal_cell: Cell, mount: str) -> None:
    part = ideal_cell.part("standard_cylinder")
    scan = ideal_cell.scan_part(part, mount)
    tr = scan.truth
    cloud = reconstruct(scan, frame="part", T_table_laser=tr["T_table_laser"], T_table_stage=tr["T_table_stage"],
                        T_stage_part0=tr["T_stage_part0"])
    assert len(cloud) > 0.3 * scan.x.size  # a real scan, not a handful of points
    r = np.hypot(cloud.points[:, 1], cloud.points[:, 2])
    on_side = (cloud.points[:, 0] > 1e-3) & (cloud.points[:, 0] < part.length_mm - 1e-3)
    assert on_side.mean() > 0.95
    assert np.abs(r[on_side] - 25.0).max() < 1e-6
    # the same scan through the archive (float32 profiles): bounded by float32 rounding
    # (|z_L| <= 25 mm -> half an ulp <= 1e-6 mm, x up to 64 mm -> <= 4e-6 mm)
    x32, z32 = scan.x.astype(np.float32), scan.z.astype(np.float32)
    scan.x, scan.z = x32, z32
    c32 = reconstruct(scan, T_table_laser=tr["T_table_laser"], T_table_stage=tr["T_table_stage"], T_stage_part0=tr["T_stage_part0"])
    r32 = np.hypot(c32.points[:, 1], c32.points[:, 2])
    assert np.abs(r32[on_side] - 25.0).max() < 1e-5


def test_nominal_poses_show_the_misalignment(ideal_cell: Cell) -> None:
    """Without compensation the cylinder is off by about the eccentricity: the test above
    would fail with nominal poses, so it checks the chain, not a tautology."""
    scan = ideal_cell.scan_part(ideal_cell.part("standard_cylinder"), CROSS_SECTION)
    cloud = reconstruct(scan)
    r = np.hypot(cloud.points[:, 1], cloud.points[:, 2])
    assert np.abs(r - 25.0).max() > 0.3


@pytest.mark.parametrize("frame", ["laser", "table", "stage", "part"])
def test_native_chain_matches_numpy_reference(simulated, frame: str) -> None:
    scan = read_scan(simulated("calibration") / "calib_cross_section.h5", load_truth=True)
    tr = scan.truth
    cloud = reconstruct(scan, frame=frame, T_table_laser=tr["T_table_laser"], T_table_stage=tr["T_table_stage"],
                        T_stage_part0=tr["T_stage_part0"])
    ref = reference_chain(scan, tr["T_table_laser"], tr["T_table_stage"], tr["T_stage_part0"], frame)
    np.testing.assert_allclose(cloud.points, ref, atol=1e-9)
    assert cloud.frame == frame
    # provenance points back at the profile grid
    np.testing.assert_array_equal(cloud.station, scan.station[cloud.profile])
    np.testing.assert_array_equal(cloud.theta, scan.theta[cloud.profile])
    assert np.all(np.isfinite(scan.z[cloud.profile, cloud.index]))
    if frame == "laser":
        np.testing.assert_allclose(cloud.points[:, 0], scan.x[cloud.profile, cloud.index], atol=1e-5)
        np.testing.assert_allclose(cloud.points[:, 2], scan.z[cloud.profile, cloud.index], atol=1e-5)


def _calibration(scan, mounts: dict) -> dict:
    tr = scan.truth
    return {"T_table_stage": tr["T_table_stage"].tolist(), "standard_part": "standard_cylinder",
            "T_stage_part0": tr["T_stage_part0"].tolist(), "mounts": mounts}


def test_poses_for_resolution_and_sources(simulated, tmp_path: Path) -> None:
    folder = simulated("paper")
    scan = read_scan(folder / "calib_longitudinal.h5", load_truth=True)
    tr = scan.truth
    calib = _calibration(scan, {LONGITUDINAL: {"T_table_laser": tr["T_table_laser"].tolist()}})
    poses = poses_for(scan, calib)
    assert poses.sources["T_table_laser"].startswith("calibration")
    assert poses.sources["T_stage_part0"].startswith("calibration (standard part")
    np.testing.assert_array_equal(poses.T_stage_part0, tr["T_stage_part0"])
    # another part: mounting is not the standard part's -> nominal, unless a file is given
    pipe = read_scan(folder / "clay_lump.h5", load_truth=True)
    poses = poses_for(pipe, calib)
    assert poses.sources["T_stage_part0"] == "nominal (archive)"
    np.testing.assert_array_equal(poses.T_stage_part0, pipe.T_stage_part0_nominal)
    (tmp_path / "m.json").write_text(json.dumps({"T_stage_part0": pipe.truth["T_stage_part0"].tolist()}))
    poses = poses_for(pipe, calib, mounting=tmp_path / "m.json")
    assert "mounting file" in poses.sources["T_stage_part0"]
    np.testing.assert_allclose(poses.T_stage_part0, pipe.truth["T_stage_part0"])
    np.savetxt(tmp_path / "m.txt", pipe.truth["T_stage_part0"])
    np.testing.assert_allclose(poses_for(pipe, calib, mounting=tmp_path / "m.txt").T_stage_part0, pipe.truth["T_stage_part0"])
    # a mount missing from the calibration is refused, or nominal with a warning when allowed
    cross = read_scan(folder / "calib_cross_section.h5")
    with pytest.raises(CalibrationError, match="no entry for mount 'cross-section slide'"):
        poses_for(cross, calib)
    with pytest.warns(UserWarning, match="nominal"):
        poses = poses_for(cross, calib, allow_nominal=True)
    assert poses.sources["T_table_laser"].startswith("nominal")
    bad = _calibration(scan, {CROSS_SECTION: {"T_table_laser": np.eye(4).tolist()}})
    with pytest.raises(CalibrationError, match=r"expected \(3, 4, 4\)"):
        poses_for(cross, bad)


def test_reconstruct_rejects_bad_inputs(simulated) -> None:
    scan = read_scan(simulated("calibration") / "calib_cross_section.h5")
    with pytest.raises(InputError, match="frame 'robot' unknown"):
        reconstruct(scan, frame="robot")
    with pytest.raises(InputError, match="K = 3 stations"):
        reconstruct(scan, T_table_laser=np.eye(4))
    with pytest.raises(InputError, match="T_stage_part0"):
        reconstruct(scan, T_stage_part0=np.diag([1.0, 2.0, 1.0, 1.0]))


def test_cloud_write_ply_keeps_provenance(simulated, tmp_path: Path) -> None:
    from cvrepair_rs.io import read_ply

    scan = read_scan(simulated("calibration") / "calib_longitudinal.h5")
    cloud = reconstruct(scan, frame="table")
    cloud.scalars["deviation"] = np.linspace(-1, 1, len(cloud))
    cloud.write(tmp_path / "c.ply")
    back = read_ply(tmp_path / "c.ply")
    np.testing.assert_array_equal(back["points"], cloud.points)
    np.testing.assert_array_equal(back["scalars"]["profile"], cloud.profile)
    np.testing.assert_array_equal(back["scalars"]["index"], cloud.index)
    np.testing.assert_allclose(back["scalars"]["deviation"], cloud.scalars["deviation"], rtol=1e-6)
    assert "frame table" in back["comments"]
