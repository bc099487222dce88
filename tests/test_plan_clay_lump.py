"""The clay-lump scene end to end: scan -> part-frame defect points -> plan, checked against the
simulator's true lump (coverage) and the nominal pipe (gouge); a fixture in the way; exports."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import trimesh

from cvrepair_rs.archive import read_scan
from cvrepair_rs.errors import PlanningError
from cvrepair_rs.grid import HeightField
from cvrepair_rs.plan import PlanParams, plan
from cvrepair_rs.reconstruct import reconstruct
from cvrepair_rs.sim import SimConfig
from cvrepair_rs.sim.cell import Cell
from cvrepair_rs.sim.parts import _bump
from plan_checks import lowest_cutter_radius, remaining_after


def _largest_cluster(pts: np.ndarray, radius: float = 2.0) -> np.ndarray:
    """Points of the largest connected cluster (simple flood fill on a 2-mm voxel grid): the
    stand-in for identify's defect segmentation in these tests."""
    keys = np.floor(pts / radius).astype(np.int64)
    cells: dict[tuple, list[int]] = {}
    for k, key in enumerate(map(tuple, keys)):
        cells.setdefault(key, []).append(k)
    label: dict[tuple, int] = {}
    best, best_n = -1, 0
    for start in cells:
        if start in label:
            continue
        lab = len(set(label.values())) + 1
        stack, members = [start], 0
        label[start] = lab
        while stack:
            c = stack.pop()
            members += len(cells[c])
            for d in np.ndindex(3, 3, 3):
                nb = (c[0] + d[0] - 1, c[1] + d[1] - 1, c[2] + d[2] - 1)
                if nb in cells and nb not in label:
                    label[nb] = lab
                    stack.append(nb)
        if members > best_n:
            best, best_n = lab, members
    keep = np.array([label[tuple(k)] == best for k in keys])
    return pts[keep]


@pytest.fixture(scope="module")
def scene(simulated):
    folder = simulated("clay_lump")
    scan = read_scan(folder / "clay_lump.h5", load_truth=True)
    tr = scan.truth
    cloud = reconstruct(scan, frame="part", T_table_laser=tr["T_table_laser"], T_table_stage=tr["T_table_stage"],
                        T_stage_part0=tr["T_stage_part0"])
    pts = cloud.points
    dev = np.hypot(pts[:, 1], pts[:, 2]) - 25.0
    defect = _largest_cluster(pts[dev > 0.3])
    defects = {"frame": "part", "defects": [{"kind": "excess", "bbox_min_mm": defect.min(0).tolist(),
                                             "bbox_max_mm": defect.max(0).tolist()}],
               "registration": {"T_stage_part0": tr["T_stage_part0"].tolist()}}
    handeye = {"T_robot_table": Cell(SimConfig.preset_config("paper"), seed=0).T_robot_table.tolist()}
    calibration = {"T_table_stage": tr["T_table_stage"].tolist()}
    cad = trimesh.load(folder / "pipe.stl", force="mesh")
    return {"folder": folder, "defect": defect, "defects": defects, "handeye": handeye, "calibration": calibration, "cad": cad,
            "cloud": pts}


@pytest.fixture(scope="module")
def planned(scene):
    return plan(scene["defects"], scene["handeye"], scene["cad"], defect_points=scene["defect"],
                calibration=scene["calibration"])


def test_path_covers_the_true_lump_and_never_enters_the_pipe(planned) -> None:
    cfg = SimConfig.preset_config("paper").parts
    R = cfg.radius_mm
    (x0, th0), (a, b) = cfg.lump_centre, cfg.lump_semi_axes_mm
    grid = 0.25
    phis = np.arange(th0 - (b + 3) / R, th0 + (b + 3) / R, grid / R)
    xs = np.arange(x0 - a - 3, x0 + a + 3, grid)
    PH, X = np.meshgrid(phis, xs, indexing="ij")
    truth = cfg.lump_height_mm * _bump(PH, X, R, (x0, th0), (a, b))
    hf = HeightField.from_arrays(phis[0], grid / R, xs[0], grid, np.full(truth.shape, R), truth)
    p = planned.params
    remaining = remaining_after(planned, hf, p.cutter_kind, p.cutter_radius_mm)
    # Every bit of the true lump is cut down to within 0.1 mm of the nominal surface.
    assert remaining.max() <= 0.1, f"{remaining.max():.3f} mm of the true lump left"
    assert lowest_cutter_radius(planned, p.cutter_kind, p.cutter_radius_mm) >= R - 0.01
    # The checks the planner computed agree and are reported.
    assert planned.checks["gouge"]["passed"] and planned.checks["coverage"]["passed"]
    assert planned.checks["collision"]["passed"] and planned.checks["collision"]["queries"] > 1000


def test_passes_follow_the_paper(planned) -> None:
    p = planned.params
    rough = [q for q in planned.passes if not q["finishing"]]
    fin = [q for q in planned.passes if q["finishing"]]
    assert rough and fin and max(q["layer"] for q in rough) < fin[0]["layer"]
    # Roughing lines at most the stepover apart (arc length at the tool tip), lines along x_P.
    phis = sorted(q["phi_rad"] for q in rough if q["layer"] == 0)
    r_tip = 25.0 + planned.report["layer_heights_mm"][0]
    assert np.all(np.diff(phis) * r_tip <= p.stepover_mm + 1e-9)
    for q in planned.passes:
        cut = np.asarray(q["points_mm"])[np.array(q["kinds"]) == "cut"]
        assert np.ptp(cut[:, 1]) < 1e-6 or abs(math.atan2(cut[0, 2], cut[0, 1]) - q["phi_rad"]) < 1e-9
        # The stage presents every line at the working azimuth (top): its robot-frame tool axis
        # is the table's -z mapped to the robot, the same for every line.
    axes = np.array([q["axes_R"][0] for q in planned.passes])
    assert np.max(np.linalg.norm(axes - axes[0], axis=1)) < 0.02


def test_a_fixture_in_the_way_is_named(scene) -> None:
    # A clamp block above the working area, in the table frame: the spindle runs into it.
    pose = np.eye(4)
    pose[:3, 3] = (50.0, 0.0, 110.0)
    fixture = {"name": "fixture", "frame": "table", "pose": pose, "box_half_extents_mm": (15.0, 15.0, 10.0)}
    with pytest.raises(PlanningError) as err:
        plan(scene["defects"], scene["handeye"], scene["cad"], defect_points=scene["defect"], calibration=scene["calibration"],
             obstacles=[fixture])
    msg = str(err.value)
    assert "fixture" in msg and "spindle" in msg and "move" in msg and "depth" in msg, msg


def test_missing_defects_and_bad_inputs(scene) -> None:
    d = json.loads(json.dumps(scene["defects"]))
    d["defects"][0]["kind"] = "missing"
    with pytest.raises(PlanningError, match="missing material"):
        plan(d, scene["handeye"], scene["cad"], defect_points=scene["defect"])
    with pytest.raises(Exception, match="T_robot_table"):
        plan(scene["defects"], {}, scene["cad"], defect_points=scene["defect"])


def test_exports(planned, tmp_path) -> None:
    files = planned.write(tmp_path)
    data = json.loads(files["toolpath.json"].read_text())
    assert data["frame"] == "part" and data["cutter"]["radius_mm"] == pytest.approx(6.35)
    assert len(data["passes"]) == len(planned.passes) == len(data["robot"]["passes"])
    q0 = data["passes"][0]
    assert np.asarray(q0["points_mm"]).shape[1] == 3 and len(q0["axes"]) == len(q0["points_mm"]) == len(q0["feed_mm_min"])
    # The robot-frame copy is the part-frame path through T_robot_table T_table_stage Rx(theta) T_stage_part0.
    T = planned.frames.T_robot_part(q0["theta_rad"])
    pr = np.asarray(q0["points_mm"]) @ T[:3, :3].T + T[:3, 3]
    assert np.allclose(pr, data["robot"]["passes"][0]["points_mm"], atol=1e-9)
    assert data["checks"]["gouge"]["passed"] and data["cycle_time_s"] > 0
    g = files["toolpath.ngc"].read_text().splitlines()
    assert "G21 G90 G94 G17" in g and any(l.startswith("S") and "M3" in l for l in g)
    assert any("(layer 0 roughing pass 0" in l for l in g) and any("finishing" in l for l in g)
    g93 = [l for l in g if l.startswith("G93")]
    assert g93 and all(" A" in l and " F" in l for l in g93)
    assert all(" A" not in l for l in g if l.startswith("G1 X"))  # cuts do not move A
    rows = files["toolpath_tcp.csv"].read_text().splitlines()
    assert rows[0].startswith("index,pass,layer,kind,time_s,x_mm,y_mm,z_mm,qw,qx,qy,qz")
    t = np.array([float(r.split(",")[4]) for r in rows[1:]])
    assert np.all(np.diff(t) >= -1e-9) and t[-1] == pytest.approx(planned.cycle_time_s, rel=1e-6)
    assert files["toolpath.png"].stat().st_size > 10_000
    # The TCP quaternion turns +z_F onto the robot-frame tool axis of its pass.
    row = next(r.split(",") for r in rows[1:] if r.split(",")[3] == "cut")
    w, x, y, z = map(float, row[8:12])
    zf = np.array([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])
    assert np.allclose(zf, planned.passes[int(row[1])]["axes_R"][0], atol=1e-6)
    # Inverse-time feeds: F = 1 / minutes of the move, so the programme time adds up.
    link_t = sum(float(l["time_s"]) for l in planned.links)
    assert link_t > 0 and link_t < planned.cycle_time_s
