"""identify -> plan through the files identify writes (defects.json + defect_NN.ply), checked
against the simulator's true lump: the seam between the two stages, end to end."""

from __future__ import annotations

import numpy as np

from cvrepair_rs.archive import read_scan
from cvrepair_rs.identify import identify
from cvrepair_rs.io import read_json
from cvrepair_rs.grid import HeightField
from cvrepair_rs.plan import load_defect_points, plan
from cvrepair_rs.sim import SimConfig
from cvrepair_rs.sim.cell import Cell
from cvrepair_rs.sim.parts import _bump
from plan_checks import lowest_cutter_radius, remaining_after


def test_plan_from_identify_outputs_cuts_the_true_lump(simulated, tmp_path) -> None:
    folder = simulated("clay_lump")
    scan = read_scan(folder / "clay_lump.h5", load_truth=True)
    tr = scan.truth
    # Calibrated poses stand in for calibration.json (the calibration stage is tested on its own).
    ins = identify(scan, None, folder / "pipe.stl", T_table_laser=tr["T_table_laser"], T_table_stage=tr["T_table_stage"],
                   allow_nominal=True)
    ins.write(tmp_path)
    defects = read_json(tmp_path / "defects.json")
    assert len(load_defect_points(tmp_path / "defects.json")) > 100
    tp = plan(defects, {"T_robot_table": Cell(SimConfig.preset_config("paper"), seed=0).T_robot_table}, folder / "pipe.stl",
              defects_path=tmp_path / "defects.json", calibration={"T_table_stage": tr["T_table_stage"]})
    cfg = SimConfig.preset_config("paper").parts
    R = cfg.radius_mm
    (x0, th0), (a, b) = cfg.lump_centre, cfg.lump_semi_axes_mm
    phis = np.arange(th0 - (b + 3) / R, th0 + (b + 3) / R, 0.25 / R)
    xs = np.arange(x0 - a - 3, x0 + a + 3, 0.25)
    PH, X = np.meshgrid(phis, xs, indexing="ij")
    truth = HeightField.from_arrays(phis[0], 0.25 / R, xs[0], 0.25, np.full(PH.shape, R),
                                    cfg.lump_height_mm * _bump(PH, X, R, (x0, th0), (a, b)))
    left = remaining_after(tp, truth, tp.params.cutter_kind, tp.params.cutter_radius_mm)
    assert left.max() <= 0.1, left.max()
    assert lowest_cutter_radius(tp, tp.params.cutter_kind, tp.params.cutter_radius_mm) >= R - 0.01
