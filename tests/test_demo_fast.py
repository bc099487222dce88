"""The demo's fast paths give the answers of their reference paths (issue 13).

- the simulated robot's air-move skip (``mill.execute(skip_air=True)``) against cutting every
  segment through ``Stock.engagement`` (``skip_air=False``): the same stock to the bit
  and the same per-segment records to 1e-9;
- the stock's pruned ray search against its exhaustive reference (``exhaustive_reference``):
  the same stock to the bit through ``mill.execute``;
- the air test itself is sound: it never calls a segment clear that ``engagement`` finds
  cutting;
- the loop's native cut prediction (``repair_loop.predict_cut``) against the Python reference
  (``_predict_cut_reference``): the same owners, surface and chips to 1e-9 mm;
- the scanner's ray-only mesh (``_native.RayMesh``) against the full ``_native.Mesh``: the same
  simulated scan (x, z to 1e-12 mm, the same dropouts).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from cvrepair_rs import _native
from cvrepair_rs import mill as mill_mod
from cvrepair_rs import repair_loop as rl
from cvrepair_rs.grid import CylGrid


def _bumped_stock(pitch_mm: float = 0.2) -> _native.Stock:
    """A 25 mm pipe over x in [-30, 30] mm with a 3 mm high elliptical lump at phi = pi/2."""
    n_t = int(math.ceil(2 * math.pi * 29.0 / pitch_mm))
    n_x = int(round(60.0 / pitch_mm)) + 1
    th = np.arange(n_t) * 2 * math.pi / n_t
    x = np.linspace(-30.0, 30.0, n_x)
    u = (25.0 * (th[:, None] - math.pi / 2) / 9.0) ** 2 + (x[None, :] / 11.0) ** 2
    radii = 25.0 + 3.0 * np.sqrt(np.clip(1.0 - u, 0.0, None))
    return _native.Stock.from_radii(-30.0, 30.0, radii)


def _passes(depth_over_nominal: float, tilt_deg: float) -> list[mill_mod.RobotPass]:
    """Lines along x over the lump (tip radius 25 + depth), running 15 mm past it into air,
    with a tool axis tilted by ``tilt_deg`` from radial; identity robot chain."""
    out = []
    for k, dz in enumerate(np.linspace(-7.0, 7.0, 5)):
        ang = math.pi / 2 + dz / 25.0
        radial = np.array([0.0, math.cos(ang), math.sin(ang)])
        tilt = math.radians(tilt_deg)
        axis = -(math.cos(tilt) * radial + math.sin(tilt) * np.array([1.0, 0.0, 0.0]))
        r = 25.0 + depth_over_nominal
        x = np.linspace(-27.0, 27.0, 10)
        pts = np.stack([x, r * math.cos(ang) * np.ones_like(x), r * math.sin(ang) * np.ones_like(x)], axis=1)
        out.append(mill_mod.RobotPass(pts, np.repeat(axis[None], len(x), 0), 0.0, layer=0, line=k))
    return out


@pytest.mark.parametrize("kind,depth,tilt", [("flat", 1.2, 0.2), ("flat", 0.3, 0.5), ("ball", 0.6, 0.0)])
def test_air_skip_mills_exactly_what_the_reference_mills(kind, depth, tilt, monkeypatch) -> None:
    identity = mill_mod.MachineTruth(np.eye(4), np.eye(4), np.eye(4))
    cutter = _native.Cutter(kind, 4.0, 20.0)
    params = mill_mod.MillParams()
    skipped = []
    clear = mill_mod._clear_of_stock
    monkeypatch.setattr(mill_mod, "_clear_of_stock", lambda *a: skipped.append(clear(*a)) or skipped[-1])
    results = {}
    for skip in (False, True):
        stock = _bumped_stock()
        res = mill_mod.execute(_passes(depth, tilt), stock, cutter, identity, params, skip_air=skip)
        results[skip] = (stock.radii, res)
    (r_ref, ref), (r_fast, fast) = results[False], results[True]
    assert sum(skipped) >= 10, f"only {sum(skipped)} of {len(skipped)} segments were found clear of the stock"
    assert ref.removed_mm3 > 50.0
    # The same stock to the bit: the skipped segments remove nothing in the reference either.
    assert np.array_equal(r_ref, r_fast)
    for a, b in zip(ref.passes, fast.passes):
        assert a.removed_mm3 == pytest.approx(b.removed_mm3, abs=1e-9)
        for name in ("depth_mm", "width_mm", "force_n", "deflection_axial_mm", "deflection_lateral_mm"):
            np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=0, atol=1e-9, err_msg=name)


@pytest.mark.parametrize("kind,depth,tilt", [("flat", 1.2, 0.2), ("flat", 0.3, 25.0), ("ball", 0.6, 10.0)])
def test_pruned_ray_search_mills_what_the_exhaustive_search_mills(kind, depth, tilt) -> None:
    """The stock's default ray search (rows from the tool's oriented box, rays whose surface
    point is clearly outside the tool skipped) against visiting every ray of each move's
    bounding box (``exhaustive_reference``), through the robot's whole chip-and-deflection loop
    with tools tilted up to 25 degrees: the same stock to 1e-12 mm, the same records to 1e-9.

    Not to the bit: where consecutive pieces of one tilted move meet, their ray intervals end at
    the same depth up to rounding, and a row the oriented box leaves out drops the redundant one
    (measured: 311 of 274 512 rays 1.8e-14 mm apart at 25 degrees, none at 10). A ray the pruning
    wrongly skipped would keep its uncut radius, off by the depth of cut (0.3-1.2 mm here)."""
    identity = mill_mod.MachineTruth(np.eye(4), np.eye(4), np.eye(4))
    cutter = _native.Cutter(kind, 4.0, 20.0)
    runs = {}
    for exhaustive in (True, False):
        stock = _bumped_stock()
        if exhaustive:
            stock = stock.exhaustive_reference()
        res = mill_mod.execute(_passes(depth, tilt), stock, cutter, identity, mill_mod.MillParams(), skip_air=False)
        runs[exhaustive] = (stock.radii, res)
    (r_ref, ref), (r_fast, fast) = runs[True], runs[False]
    assert ref.removed_mm3 > 50.0
    np.testing.assert_allclose(r_fast, r_ref, rtol=0, atol=1e-12)
    for a, b in zip(ref.passes, fast.passes, strict=True):
        assert a.removed_mm3 == pytest.approx(b.removed_mm3, rel=1e-12)
        for name in ("depth_mm", "width_mm", "force_n", "deflection_axial_mm", "deflection_lateral_mm"):
            np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=0, atol=1e-9, err_msg=name)


def test_the_air_test_never_clears_a_segment_that_cuts() -> None:
    """Random short moves near and above the lump, tilted up to 3 degrees: whenever
    ``engagement`` reports a cut ray, ``_clear_of_stock`` must say False (it may be unsure,
    never wrong)."""
    stock = _bumped_stock(0.25)
    bm = mill_mod._block_max(stock.radii)
    rng = np.random.default_rng(7)
    cut = cleared = 0
    for kind in ("flat", "ball"):
        cutter = _native.Cutter(kind, 3.0, 15.0)
        for _ in range(400):
            ang = math.pi / 2 + rng.uniform(-0.6, 0.6)
            r = 25.0 + rng.uniform(-0.5, 3.5)
            radial = np.array([0.0, math.cos(ang), math.sin(ang)])
            tilt = rng.normal(size=3)
            axis = -radial + math.radians(rng.uniform(0, 3.0)) * (tilt - (tilt @ radial) * radial) / np.linalg.norm(tilt)
            axis /= np.linalg.norm(axis)
            s = np.array([rng.uniform(-20, 20), 0.0, 0.0]) + r * radial
            e = s + np.array([rng.uniform(-2, 2), rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5)])
            eng = stock.engagement(s, e, axis, cutter, 0.02)
            is_clear = mill_mod._clear_of_stock(s, e, axis, cutter, bm, stock.n_phi, stock.x_range[0], stock.dx, 2e-3)
            if eng["rays_cut"]:
                cut += 1
                assert not is_clear, (kind, s, e, axis, eng)
            cleared += is_clear
    assert cut > 100 and cleared > 100, (cut, cleared)


def test_native_prediction_equals_the_reference() -> None:
    grid = CylGrid.covering(-30.0, 30.0, 29.0, 0.25)
    base = _bumped_stock(0.25).radii
    assert base.shape == (grid.n_phi, grid.n_x)
    cutter = _native.Cutter("flat", 4.0, 20.0)
    passes = []
    for k, (depth, dz) in enumerate([(1.5, -3.0), (1.5, 0.0), (1.0, 3.0), (0.2, 1.5)]):
        ang = math.pi / 2 + dz / 25.0
        radial = np.array([0.0, math.cos(ang), math.sin(ang)])
        x = np.linspace(-20.0, 20.0, 15)
        pts = (25.0 + depth) * radial[None, :] + x[:, None] * np.array([1.0, 0.0, 0.0])
        passes.append(rl.LoopPass(0, k, False, 0.0, pts, -radial * 3.0, pts, np.repeat(-radial[None], len(x), 0)))
    fast = rl.predict_cut(grid, base, passes, cutter)
    ref = rl._predict_cut_reference(grid, base, passes, cutter)
    assert (ref.owner >= 0).sum() > 1000
    # The ordering lift is active: later segments of a pass are lifted by their predecessor's chip.
    assert ref.lift_mm.max() > 0.01
    np.testing.assert_array_equal(fast.owner, ref.owner)
    np.testing.assert_array_equal(fast.segment_pass, ref.segment_pass)
    for name in ("radii_after", "depth", "chip_mm2", "segment_x_mm", "segment_start", "segment_end", "segment_axis", "lift_mm"):
        np.testing.assert_allclose(getattr(fast, name), getattr(ref, name), rtol=0, atol=1e-9, err_msg=name)
    for a, b in zip(fast.point_chip_mm2, ref.point_chip_mm2):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-9)


def test_native_prediction_refuses_bad_input() -> None:
    from cvrepair_rs.errors import InputError

    grid = CylGrid.covering(-5.0, 5.0, 10.0, 0.5)
    base = np.full((grid.n_phi, grid.n_x), 9.0)
    bad = rl.LoopPass(0, 0, False, 0.0, np.array([[0.0, 0.0, 9.0], [1.0, 0.0, 9.0]]), np.zeros(3),
                      np.zeros((2, 3)), np.zeros((2, 3)))
    with pytest.raises(InputError, match="tool axis"):
        rl.predict_cut(grid, base, [bad], _native.Cutter("flat", 1.0, 5.0))


def test_ray_mesh_scans_like_the_full_mesh() -> None:
    """The simulated scanner on the stock's mesh: RayMesh and Mesh give the same profiles."""
    from cvrepair_rs.sim.cell import LONGITUDINAL, Cell
    from cvrepair_rs.sim.config import SimConfig
    from cvrepair_rs.sim.scanner import scan_profiles

    stock = _bumped_stock(0.3)
    v, f = stock.to_mesh(1, 1)
    cell = Cell(SimConfig.preset_config("paper"), seed=3)
    part = cell.part("pipe")
    T_sp0 = cell.mounting("pipe")
    thetas = np.linspace(0.0, 2 * math.pi, 90, endpoint=False)
    true = cell.mounts[LONGITUDINAL]["true"][0]
    from cvrepair_rs.frames import Rx, inv

    T_part_laser = np.stack([inv(cell.T_table_stage @ Rx(t) @ T_sp0) @ true for t in thetas])
    import trimesh

    stock_part = type(part)(name="pipe", mesh=trimesh.Trimesh(v, f, process=False), cad=None, cad_file="", radius_mm=0.0,
                            length_mm=0.0)
    out = {}
    for name, mesh in (("full", _native.Mesh(v, f)), ("ray", _native.RayMesh(v, f))):
        out[name] = scan_profiles(stock_part, mesh, T_part_laser, cell.scanner, np.random.default_rng(11))
    a, b = out["full"], out["ray"]
    assert np.isfinite(a.z).sum() > 0.3 * a.z.size
    np.testing.assert_array_equal(np.isnan(a.z), np.isnan(b.z))
    np.testing.assert_allclose(a.z, b.z, rtol=0, atol=1e-12, equal_nan=True)
    np.testing.assert_allclose(a.x, b.x, rtol=0, atol=1e-12, equal_nan=True)
    np.testing.assert_array_equal(a.spike_mask, b.spike_mask)
    assert _native.RayMesh(v, f).num_triangles == _native.Mesh(v, f).num_triangles


def test_signed_distance_of_a_sparse_cloud_on_a_fine_cad_is_exact() -> None:
    """The rescans are sparse (a point every ~1 mm) against a finely meshed CAD; the signed
    distance's per-point branch for such runs must give the exact closest point: here against a
    closed 25 mm cylinder of 2 x 720 x 200 triangles, whose signed distance is known in closed
    form away from the ends (r - 25, up to the facets' sagitta of 25 (1 - cos(pi / 720)) < 0.24 um)."""
    n_t, n_x = 720, 200
    th = np.arange(n_t) * 2 * math.pi / n_t
    x = np.linspace(-40.0, 40.0, n_x)
    radii = np.full((n_t, n_x), 25.0)
    v, f = _native.Stock.from_radii(-40.0, 40.0, radii).to_mesh(1, 1)
    mesh = _native.Mesh(v, f)
    assert mesh.is_oriented and mesh.num_triangles > 250_000
    rng = np.random.default_rng(5)
    n = 3000
    phi = rng.uniform(0, 2 * math.pi, n)
    xs = rng.uniform(-30.0, 30.0, n)
    r = 25.0 + rng.uniform(-3.0, 3.0, n)
    pts = np.stack([xs, r * np.cos(phi), r * np.sin(phi)], axis=1)
    out = _native.signed_distance(mesh, np.ascontiguousarray(pts))
    d = np.asarray(out["distance"])
    # The facets' chord lies inside the circle: the mesh's radius at phi is between
    # 25 cos(pi / 720) and 25, so the exact signed distance is within that band of r - 25.
    sag = 25.0 * (1 - math.cos(math.pi / n_t))
    assert np.all(d <= r - 25.0 + sag + 1e-9) and np.all(d >= r - 25.0 - 1e-9 - sag), float(np.abs(d - (r - 25)).max())
    closest = np.asarray(out["closest"])
    np.testing.assert_allclose(np.linalg.norm(pts - closest, axis=1), np.abs(d), rtol=0, atol=1e-9)
    assert (np.sign(d) == np.sign(r - 25.0)).mean() > 0.999
