"""End to end in one simulated cell: calibrate the stage and the longitudinal mount from the
standard cylinder, then identify the clay lump with that calibration.json (no truth poses)."""

from __future__ import annotations

import numpy as np
import pytest

from cvrepair_rs import archive, frames


@pytest.mark.slow
def test_lump_with_the_cells_own_calibration(simulated, tmp_path):
    from cvrepair_rs.calibrate import calibrate, load_calibration, write_calibration
    from cvrepair_rs.identify import identify

    folder = simulated("paper", seed=4)
    calib = calibrate([folder / "calib_cross_section.h5", folder / "calib_longitudinal.h5"])
    write_calibration(tmp_path / "calibration.json", calib)
    calib = load_calibration(tmp_path / "calibration.json")
    scan = archive.read_scan(folder / "clay_lump.h5", load_truth=True)
    insp = identify(scan, calib, folder / "pipe.stl")
    assert insp.registration["poses"]["T_table_laser"].startswith("calibration")
    assert len(insp.defects) == 1
    d, truth = insp.defects[0], scan.truth
    assert np.linalg.norm(np.asarray(d["centroid_mm"]) - truth["defect_centroid_P"][0]) < 0.3
    assert abs(d["volume_mm3"] - truth["defect_volume_mm3"][0]) < 0.03 * truth["defect_volume_mm3"][0]
    assert abs(d["max_height_mm"] - truth["defect_max_height_mm"][0]) < 0.1
    # the part's axis in the stage frame, from calibrated poses: within 0.02 mm / 0.01 deg
    E = frames.inv(truth["T_stage_part0"]) @ insp.registration["T_stage_part0"]
    tilt = np.degrees(np.hypot(E[0, 2] - E[2, 0], E[1, 0] - E[0, 1]) / 2)
    assert tilt < 0.01, f"axis tilt error {tilt:.4f} deg"
    for x in (0.0, 100.0):
        p = frames.apply(E, np.array([[x, 0.0, 0.0]]))[0]
        assert np.hypot(p[1], p[2]) < 0.02, f"axis offset error at x = {x}: {p}"
