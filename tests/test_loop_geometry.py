"""The repair loop's grid comes from what a real cell knows, the CAD and the inspection
(defects.json's max_height_mm), never from the simulator's configuration: a run whose simulator
config says another lump height and part radius than the scan shows still plans from the scan."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from cvrepair_rs import InputError
from cvrepair_rs import repair_loop as rl
from cvrepair_rs.grid import CylGrid


def test_loop_geometry_is_the_cads_radius_and_the_measured_height() -> None:
    cad = trimesh.creation.cylinder(radius=30.0, height=80.0, sections=256)
    cad.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    cad.apply_translation([40.0, 0.0, 0.0])  # axis along x, from 0 to 80 mm
    defects = [{"kind": "missing", "max_height_mm": -1.2},
               {"kind": "excess", "max_height_mm": 2.5}, {"kind": "excess", "max_height_mm": 3.25}]
    geo = rl.loop_geometry(cad, defects)
    assert geo.x_range == pytest.approx((0.0, 80.0), abs=1e-9)
    assert geo.radius_mm == pytest.approx(30.0, abs=1e-9)
    assert geo.r_max_mm == pytest.approx(30.0 + 3.25 + 1.0, abs=1e-9)
    with pytest.raises(InputError, match="no excess defect"):
        rl.loop_geometry(cad, [{"kind": "missing", "max_height_mm": -1.0}])
    with pytest.raises(InputError, match="no excess defect"):
        rl.loop_geometry(cad, [{"kind": "excess", "max_height_mm": float("nan")}])


def test_demo_loop_plans_from_the_scan_not_the_simulator_config(simulated, monkeypatch) -> None:
    from cvrepair_rs import demo
    from cvrepair_rs.archive import read_scan
    from cvrepair_rs.config import CellConfig
    from cvrepair_rs.identify import identify
    from cvrepair_rs.sim import SimConfig
    from cvrepair_rs.sim.cell import Cell

    folder = simulated("clay_lump")  # the paper scene: a 4 mm lump on a 25 mm pipe
    scan = read_scan(folder / "clay_lump.h5", load_truth=True)
    cad_path = folder / "pipe.stl"
    cad = trimesh.load(cad_path, force="mesh")
    calib = {"T_table_stage": np.asarray(scan.truth["T_table_stage"]),
             "T_stage_part0": np.asarray(scan.T_stage_part0_nominal),
             "mounts": {scan.mount: {"T_table_laser": np.asarray(scan.truth["T_table_laser"]).reshape(-1, 4, 4)}}}
    inspection = identify(scan, calib, cad)
    measured_height = max(d["max_height_mm"] for d in inspection.defects if d["kind"] == "excess")
    true_height = float(np.max(scan.truth["defect_max_height_mm"]))
    assert measured_height == pytest.approx(true_height, abs=0.3)

    # The simulator's config for the milling world says something else than the scan shows.
    other = SimConfig.preset_config("paper", parts__lump_height_mm=7.0, parts__radius_mm=27.0)
    cell = Cell(other, seed=0)
    captured: dict = {}

    def fake_run_loop(**kwargs):
        captured.update(kwargs)
        raise RuntimeError("stop: the loop's inputs are captured")

    monkeypatch.setattr(rl, "run_loop", fake_run_loop)
    ctx = {"cfg": CellConfig(), "sim_cfg": other, "seed": 0, "cad": cad, "inspection": inspection,
           "files": {"pipe.stl": cad_path}, "ev": demo.StageEvents(), "calibration": calib,
           "handeye": {"T_robot_table": cell.T_robot_table.tolist()}, "record_dir": None}
    with pytest.raises(RuntimeError, match="captured"):
        demo._repair_loop(ctx)

    cad_radius = float(np.sqrt((np.asarray(cad.vertices)[:, 1:] ** 2).sum(axis=1)).max())
    assert cad_radius == pytest.approx(25.0, abs=1e-3)
    assert captured["x_range"] == pytest.approx((0.0, 100.0), abs=1e-6)
    assert captured["r_max"] == pytest.approx(cad_radius + measured_height + 1.0, abs=1e-9)
    # from the scan: above the true lump's top, and well below what the config would give
    assert 25.0 + true_height + 0.5 < captured["r_max"] < 25.0 + true_height + 1.5
    assert captured["r_max"] < 27.0 + 7.0 + 1.0 - 3.0
    # the repair region is the inspection's defects mapped at the CAD's radius
    grid = CylGrid.covering(0.0, 100.0, captured["r_max"], 0.5)
    cutter_r = float(CellConfig().plan.cutter_radius_mm)
    np.testing.assert_array_equal(captured["region"](grid),
                                  rl.region_from_defects(grid, inspection.defects, cutter_r, cad_radius))
    assert not np.array_equal(captured["region"](grid),
                              rl.region_from_defects(grid, inspection.defects, cutter_r, 27.0))
    # and the nominal surface handed to the planner is the CAD's (inside the end faces)
    nominal = captured["nominal"](grid)[:, 1:-1]
    assert np.nanmax(np.abs(nominal - 25.0)) < 0.01
