"""The plan stage in the Rust core against the previous Python planner's output on the clay_lump
scene (paper preset, seed 0; tests/data/stages/make_plan_clay_lump.py made the reference with the
pure-Python planner): the same G-code lines (every number within 1e-6 of the reference's), the
same pass count, the same TCP CSV and toolpath.json (keys equal, numbers within 1e-6)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
import trimesh

from cvrepair_rs.plan import plan

DATA = Path(__file__).parent / "data" / "stages"
NUMBER = re.compile(r"[-+]?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?")
TOL = 1e-6


@pytest.fixture(scope="module")
def reference() -> dict:
    return json.loads((DATA / "plan_clay_lump_reference.json").read_text())


@pytest.fixture(scope="module")
def native(simulated):
    inp = np.load(DATA / "plan_clay_lump_inputs.npz")
    cad = trimesh.load(simulated("clay_lump") / "pipe.stl", force="mesh")
    defects = {"frame": "part", "defects": [{"kind": "excess", "bbox_min_mm": inp["bbox_min_mm"].tolist(),
                                             "bbox_max_mm": inp["bbox_max_mm"].tolist()}],
               "registration": {"T_stage_part0": inp["T_stage_part0"].tolist()}}
    return plan(defects, {"T_robot_table": inp["T_robot_table"].tolist()}, cad, defect_points=inp["defect_points_P"],
                calibration={"T_table_stage": inp["T_table_stage"].tolist()})


def _same_numbers(a: str, b: str, where: str) -> None:
    """Two lines equal but for their numbers, which agree within TOL."""
    assert NUMBER.sub("#", a) == NUMBER.sub("#", b), f"{where}: {a!r} vs {b!r}"
    na, nb = [float(v) for v in NUMBER.findall(a)], [float(v) for v in NUMBER.findall(b)]
    assert np.allclose(na, nb, rtol=0, atol=TOL), f"{where}: {a!r} vs {b!r}"


def _same_json(a, b, path: str = "") -> None:
    if isinstance(b, dict):
        assert isinstance(a, dict) and set(a) == set(b), f"{path}: keys {sorted(set(a) ^ set(b))}"
        for k in b:
            _same_json(a[k], b[k], f"{path}.{k}")
    elif isinstance(b, list):
        assert isinstance(a, list) and len(a) == len(b), f"{path}: length {len(a)} vs {len(b)}"
        for k, (x, y) in enumerate(zip(a, b)):
            _same_json(x, y, f"{path}[{k}]")
    elif isinstance(b, bool) or b is None or isinstance(b, str):
        assert a == b, f"{path}: {a!r} vs {b!r}"
    else:
        assert abs(float(a) - float(b)) <= TOL * max(1.0, abs(float(b))), f"{path}: {a} vs {b}"


def test_native_plan_writes_the_previous_gcode(native, reference) -> None:
    assert len(native.passes) == reference["n_passes"]
    lines = native.gcode().splitlines()
    ref = reference["gcode"]
    assert len(lines) == len(ref)
    for k, (a, b) in enumerate(zip(lines, ref)):
        _same_numbers(a, b, f"G-code line {k + 1}")


def test_native_plan_writes_the_previous_tcp_csv_and_toolpath_json(native, reference, tmp_path) -> None:
    rows = native.tcp_csv().splitlines()
    assert len(rows) == len(reference["tcp_csv"])
    for k, (a, b) in enumerate(zip(rows, reference["tcp_csv"])):
        _same_numbers(a, b, f"TCP CSV row {k}")
    files = native.write(tmp_path, figure=False)
    doc = json.loads(files["toolpath.json"].read_text())
    _same_json(doc, reference["toolpath"])
    _same_json(native.checks, reference["checks"])
    assert native.cycle_time_s == pytest.approx(reference["cycle_time_s"], rel=1e-9)


def test_a_prepared_cad_plans_the_same_path_without_a_second_bvh(native, simulated, monkeypatch) -> None:
    """identify's PreparedCad given to plan: its native mesh is reused (built once for every
    stage), and the path is the one planned from the mesh itself."""
    from cvrepair_rs import plan as plan_mod
    from cvrepair_rs.identify import PreparedCad

    monkeypatch.setattr(plan_mod, "native_mesh", lambda *a, **k: pytest.fail("plan built another native mesh"))
    inp = np.load(DATA / "plan_clay_lump_inputs.npz")
    cad = PreparedCad.from_mesh(simulated("clay_lump") / "pipe.stl")
    _ = cad.mesh
    assert cad.native_builds == 1
    defects = {"frame": "part", "defects": [{"kind": "excess", "bbox_min_mm": inp["bbox_min_mm"].tolist(),
                                             "bbox_max_mm": inp["bbox_max_mm"].tolist()}],
               "registration": {"T_stage_part0": inp["T_stage_part0"].tolist()}}
    tp = plan(defects, {"T_robot_table": inp["T_robot_table"].tolist()}, cad, defect_points=inp["defect_points_P"],
              calibration={"T_table_stage": inp["T_table_stage"].tolist()})
    assert cad.native_builds == 1, "plan rebuilt the prepared CAD's BVH"
    a, b = tp.gcode().splitlines(), native.gcode().splitlines()
    assert len(a) == len(b)
    for k, (x, y) in enumerate(zip(a, b)):
        _same_numbers(x, y, f"G-code line {k + 1}")
