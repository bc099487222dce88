"""Planning core through the bindings: feed scheduling, the layered path on an analytic blob,
gouge/coverage checked independently of the generator, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from cvrepair_rs import _native
from cvrepair_rs.errors import InputError, PlanningError
from cvrepair_rs.frames import Ry
from cvrepair_rs.grid import HeightField
from cvrepair_rs.plan import PlanParams, plan_height_field
from plan_checks import blob_field, lowest_cutter_radius, remaining_after

R = 25.0


def _limits_ok(path: dict, sched: dict, v_max, a_max, feed_max, rel=1e-6) -> float:
    """Worst relative violation of any limit at any sample, computed here from the samples."""
    v = sched["speed_mm_s"]
    a = np.append(sched["accel_mm_s2"], sched["accel_mm_s2"][-1])
    dq, ddq = path["dq"], path["ddq"]
    worst = np.max(v / feed_max) - 1
    for i in range(3):
        worst = max(worst, np.max(np.abs(dq[:, i] * v) / v_max[i]) - 1)
        worst = max(worst, np.max(np.abs(dq[:, i] * a + ddq[:, i] * v * v) / a_max[i]) - 1)
    return worst


def _wavy_path(n: int = 400) -> np.ndarray:
    t = np.linspace(0.0, 1.0, n)
    return np.stack([120 * t, 15 * np.sin(2 * np.pi * t), 6 * np.cos(3 * np.pi * t)], -1)


@pytest.mark.parametrize("feed_max", [20.0, 120.0])
def test_schedule_respects_every_limit_and_beats_constant_feed(feed_max: float) -> None:
    pts = _wavy_path()
    v_max, a_max = [80.0, 60.0, 100.0], [800.0, 500.0, 900.0]
    sched = _native.feed_schedule(pts, v_max, a_max, feed_max, n_grid=800)
    path = _native.sample_path(pts, 800)
    assert _limits_ok(path, sched, v_max, a_max, feed_max) <= 1e-6
    # The reported time is the time of the speeds returned.
    v, s = sched["speed_mm_s"], sched["s_mm"]
    t = np.sum(2 * np.diff(s) / (v[1:] + v[:-1]))
    assert t == pytest.approx(sched["total_time_s"], rel=1e-9)
    base = _native.constant_feed_time(pts, v_max, a_max, feed_max, n_grid=800)
    assert sched["total_time_s"] <= base * (1 + 1e-9)
    if feed_max > 100:  # the acceleration limits bind: the optimum is much faster
        assert sched["total_time_s"] < 0.9 * base, (sched["total_time_s"], base)
    assert v[0] == 0.0 and v[-1] == 0.0


def test_infeasible_limits_are_a_planning_error() -> None:
    pts = np.array([[0.0, 0, 0], [2.0, 0, 0]])
    with pytest.raises(PlanningError, match="infeasible"):
        _native.feed_schedule(pts, [100.0] * 3, [100.0] * 3, 100.0, n_grid=100, v_start=60.0)
    with pytest.raises(InputError, match="a_max"):
        _native.feed_schedule(pts, [100.0] * 3, [0.0, 1, 1], 100.0)
    with pytest.raises(PlanningError, match="exceeds the velocity"):
        _native.feed_schedule(pts, [10.0] * 3, [100.0] * 3, 100.0, v_start=20.0)


def _cylinder_cad(length: float = 120.0) -> trimesh.Trimesh:
    """Solid cylinder r = 25 along +x_P from 0 to ``length`` (fine facets: faceting error 1e-3)."""
    m = trimesh.creation.cylinder(radius=R, height=length, sections=512)
    m.apply_transform(Ry(math.pi / 2))
    m.apply_translation([length / 2, 0, 0])
    return m


@pytest.mark.parametrize("kind", ["flat", "ball"])
def test_blob_path_covers_the_excess_and_never_gouges(kind: str) -> None:
    hf = blob_field(h0=9.0, sig=5.0, x_c=60.0)
    p = PlanParams(cutter_kind=kind)
    tp = plan_height_field(hf, cad_mesh=_cylinder_cad(), T_robot_table=np.eye(4), T_table_stage=np.eye(4),
                           T_stage_part0=np.eye(4), params=p)
    assert tp.checks["gouge"]["passed"] and tp.checks["coverage"]["passed"] and tp.checks["collision"]["passed"]
    # 9 mm - 0.5 allowance in layers of <= 5 mm: 2 roughing layers, then finishing.
    layers = sorted({q["layer"] for q in tp.passes})
    assert layers == [0, 1, 2]
    assert tp.report["layer_heights_mm"][0] <= 9.0 and 9.0 - tp.report["layer_heights_mm"][0] <= 5.0 + 1e-9
    # Independent checks of the exported path.
    remaining = remaining_after(tp, hf, kind, p.cutter_radius_mm)
    assert remaining.max() <= p.coverage_tol_mm + 1e-3, remaining.max()
    assert lowest_cutter_radius(tp, kind, p.cutter_radius_mm) >= R - 0.01
    assert tp.cycle_time_s > 0
    for q in tp.passes:
        assert np.all(q["feed_mm_min"] <= p.feed_max_mm_s * 60 * (1 + 1e-6))


def test_a_defect_at_the_chuck_cannot_be_reached() -> None:
    hf = blob_field(h0=3.0, sig=3.0, x_c=4.0)
    with pytest.raises(PlanningError, match="cannot reach"):
        plan_height_field(hf, cad_mesh=_cylinder_cad(), T_robot_table=np.eye(4), T_table_stage=np.eye(4),
                          T_stage_part0=np.eye(4))


def test_bad_height_fields_and_parameters_are_named() -> None:
    hf = blob_field(h0=3.0, sig=3.0, x_c=60.0)
    bad = HeightField.from_arrays(hf.phi0, hf.dphi, hf.x0, hf.dx, hf.nominal_radius_mm, -hf.excess_mm - 1.0)
    with pytest.raises(InputError, match="excess"):
        plan_height_field(bad, cad_mesh=_cylinder_cad(), T_robot_table=np.eye(4), T_table_stage=np.eye(4), T_stage_part0=np.eye(4))
    with pytest.raises(InputError, match="cut width"):
        plan_height_field(hf, cad_mesh=_cylinder_cad(), T_robot_table=np.eye(4), T_table_stage=np.eye(4), T_stage_part0=np.eye(4),
                          params=PlanParams(stepover_mm=13.0))
    flat = HeightField.from_arrays(hf.phi0, hf.dphi, hf.x0, hf.dx, hf.nominal_radius_mm, np.zeros_like(hf.excess_mm))
    with pytest.raises(PlanningError, match="nothing to cut"):
        plan_height_field(flat, cad_mesh=_cylinder_cad(), T_robot_table=np.eye(4), T_table_stage=np.eye(4), T_stage_part0=np.eye(4))


def test_excess_straddling_phi_zero_plans_as_one_patch() -> None:
    # A full-turn field whose blob sits on the seam (rows 0 and n-1): planned as one patch,
    # like the same blob in the middle of the rows.
    grid = 0.4
    n_phi = int(round(2 * math.pi * R / grid))
    dphi = 2 * math.pi / n_phi
    xs = np.arange(40.0, 80.0, grid)
    phis = np.arange(n_phi) * dphi
    PH, X = np.meshgrid(phis, xs, indexing="ij")
    rel = (PH + math.pi) % (2 * math.pi) - math.pi
    h = 3.0 * np.exp(-((rel * R) ** 2 + (X - 60.0) ** 2) / (2 * 4.0**2))
    h[h < 0.01] = 0.0
    hf = HeightField.from_arrays(0.0, dphi, xs[0], grid, np.full(h.shape, R), h)
    assert h[0].any() and h[-1].any()
    tp = plan_height_field(hf, cad_mesh=_cylinder_cad(), T_robot_table=np.eye(4), T_table_stage=np.eye(4),
                           T_stage_part0=np.eye(4))
    assert tp.checks["gouge"]["passed"] and tp.checks["coverage"]["passed"] and tp.checks["collision"]["passed"]
    # Every line lies within the blob's angular extent about phi = 0 (none a turn away).
    for q in tp.passes:
        phi = np.arctan2(q["points_mm"][:, 2], q["points_mm"][:, 1])
        assert np.all(np.abs(phi) < 0.7), phi
