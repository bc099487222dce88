"""plan says what is wrong before the work (issue 12): nothing to repair, a CAD in other units, a
pass count beyond the cap; "nothing to cut" is a structured error (class and reason code)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import trimesh
from typer.testing import CliRunner

from cvrepair_rs import _native
from cvrepair_rs import plan as plan_mod
from cvrepair_rs.archive import read_scan
from cvrepair_rs.cli import app
from cvrepair_rs.errors import InputError, PlanningError
from cvrepair_rs.frames import Ry
from cvrepair_rs.io import load_mesh, write_json, write_ply, write_stl
from cvrepair_rs.plan import NothingToCut, PlanParams, plan, plan_height_field

from plan_checks import blob_field, clay_lump_defect_points

R = 25.0
runner = CliRunner()


def _cylinder_cad(length: float = 120.0) -> trimesh.Trimesh:
    m = trimesh.creation.cylinder(radius=R, height=length, sections=512)
    m.apply_transform(Ry(math.pi / 2))
    m.apply_translation([length / 2, 0, 0])
    return m


def _plan_field(hf, **kw):
    return plan_height_field(hf, cad_mesh=_cylinder_cad(), T_robot_table=np.eye(4), T_table_stage=np.eye(4),
                             T_stage_part0=np.eye(4), params=PlanParams(**kw), check_collisions=False)


@pytest.fixture(scope="module")
def lump_files(simulated, tmp_path_factory):
    """The clay lump's defect points and defects.json (true poses), and handeye/calibration."""
    from cvrepair_rs.sim import SimConfig
    from cvrepair_rs.sim.cell import Cell

    tmp = tmp_path_factory.mktemp("plan_refusals")
    cl = simulated("clay_lump")
    lump = read_scan(cl / "clay_lump.h5", load_truth=True)
    tr = lump.truth
    defect = clay_lump_defect_points(lump)
    write_ply(tmp / "defect_points.ply", defect)
    doc = {"frame": "part", "defects": [{"kind": "excess", "bbox_min_mm": defect.min(0), "bbox_max_mm": defect.max(0)}],
           "registration": {"T_stage_part0": tr["T_stage_part0"]}}
    write_json(tmp / "defects.json", doc)
    write_json(tmp / "handeye.json", {"T_robot_table": Cell(SimConfig.preset_config("paper"), seed=0).T_robot_table})
    write_json(tmp / "cal.json", {"T_table_stage": tr["T_table_stage"]})
    return {"dir": tmp, "cad": cl / "pipe.stl", "doc": doc, "points": defect}


def _plan_cli(files, defects, cad, *extra):
    d = files["dir"]
    return runner.invoke(app, ["plan", "--defects", str(defects), "--handeye", str(d / "handeye.json"), "--cad", str(cad),
                               "--calibration", str(d / "cal.json"), "--out", str(d / "tp"), "--no-figure", *extra])


@pytest.mark.parametrize("defects", [[], [{"kind": "missing", "bbox_min_mm": [0, 0, 0], "bbox_max_mm": [1, 1, 1]}]],
                         ids=["no defects", "only missing"])
def test_nothing_to_repair_says_so(lump_files, defects):
    d = lump_files["dir"]
    f = d / "empty_defects.json"
    write_json(f, {**lump_files["doc"], "defects": defects})
    r = _plan_cli(lump_files, f, lump_files["cad"])
    assert r.exit_code == 2, r.output
    out = " ".join(r.output.split())
    assert "no excess defect in defects.json" in out and "not found" not in out
    with pytest.raises(NothingToCut) as info:
        plan({**lump_files["doc"], "defects": defects}, {"T_robot_table": np.eye(4)}, lump_files["cad"], defects_path=f)
    assert info.value.reason == NothingToCut.NO_EXCESS_DEFECT and isinstance(info.value, PlanningError)


def test_defects_not_a_list_is_an_input_error(lump_files):
    with pytest.raises(InputError, match=r"\"defects\" is dict; expected a list"):
        plan({**lump_files["doc"], "defects": {}}, {"T_robot_table": np.eye(4)}, lump_files["cad"],
             defect_points=lump_files["points"])


def test_cad_in_metres_says_units(lump_files):
    v, f = load_mesh(lump_files["cad"])
    metres = lump_files["dir"] / "pipe_m.stl"
    write_stl(metres, v / 1000.0, f)
    r = _plan_cli(lump_files, lump_files["dir"] / "defects.json", metres)
    assert r.exit_code == 2, r.output
    out = " ".join(r.output.split())
    assert "pipe_m.stl: units?" in out and "1000x too small" in out and "misses" not in out
    assert "outer radius about x_P is 0.025" in out


def test_a_tiny_layer_depth_is_refused_before_any_path_is_generated(lump_files, monkeypatch):
    def never(*a, **k):
        raise AssertionError("the generator ran")

    monkeypatch.setattr(_native, "generate_toolpath", never)
    with pytest.raises(PlanningError, match=r"more than 500 passes \(max_passes\): \d{5} roughing layers of at most "
                                            r"layer_depth_mm = 0.0001 mm"):
        plan(lump_files["doc"], json.loads((lump_files["dir"] / "handeye.json").read_text()), lump_files["cad"],
             params=PlanParams(layer_depth_mm=0.0001), defect_points=lump_files["points"])


@pytest.mark.parametrize("kind", ["flat", "ball"])
def test_pass_count_estimate_matches_the_generator(kind):
    """The up-front count is the generator's own on a 9 mm blob (2 roughing layers and the
    cusp-limited finishing layer): a cap one below the real count refuses, the real count passes."""
    hf = blob_field(9.0)
    tp = _plan_field(hf, cutter_kind=kind)
    n = len(tp.passes)
    assert n > 20
    with pytest.raises(PlanningError, match=rf"more than {n - 1} passes"):
        _plan_field(hf, cutter_kind=kind, max_passes=n - 1)
    assert len(_plan_field(hf, cutter_kind=kind, max_passes=n).passes) == n


def test_nothing_to_cut_is_structured():
    hf = blob_field(0.04)  # below the 0.05 mm coverage tolerance everywhere
    with pytest.raises(NothingToCut) as info:
        _plan_field(hf)
    assert info.value.reason == NothingToCut.BELOW_COVERAGE_TOLERANCE
    assert "0.0400 mm" in str(info.value)


def test_demo_planner_tells_nothing_to_cut_by_class_not_by_message(monkeypatch):
    """The demo's loop planner turns NothingToCut into an empty plan whatever its wording, and
    lets any other PlanningError through, even one whose text says 'nothing to cut'."""
    from types import SimpleNamespace

    from cvrepair_rs import demo
    from cvrepair_rs.config import CellConfig

    cfg = CellConfig()
    cad = _cylinder_cad()
    ctx = {"cad": cad, "handeye": {"T_robot_table": np.eye(4)}, "calibration": {"T_table_stage": np.eye(4)},
           "inspection": SimpleNamespace(registration={"T_stage_part0": np.eye(4)}), "cfg": cfg}
    grid = SimpleNamespace(phi0=0.0, dphi=0.01, x0=0.0, dx=0.5)
    field = (np.full((4, 4), R), np.zeros((4, 4)))

    def quiet(*a, **k):
        raise NothingToCut("reworded: the stock is within tolerance", NothingToCut.BELOW_COVERAGE_TOLERANCE)

    monkeypatch.setattr(plan_mod, "plan_height_field", quiet)
    outcome = demo._planner_for(ctx)(grid, *field)
    assert outcome.passes == []

    def failing(*a, **k):
        raise PlanningError("collision: nothing to cut around the chuck")

    monkeypatch.setattr(plan_mod, "plan_height_field", failing)
    with pytest.raises(PlanningError, match="collision"):
        demo._planner_for(ctx)(grid, *field)
