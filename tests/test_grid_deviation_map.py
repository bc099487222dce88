"""identify's deviation map lives on the one cylindrical grid (``cvrepair_rs.grid.CylGrid``, part
azimuth ``phi``): its cells are where the points are binned, its file (``deviation_grid.npz``)
carries ``phi_rad``/``x_mm`` centres of that grid, and a file written before the rename (row
centres as ``theta_rad``) still loads."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from typer.testing import CliRunner

from cvrepair_rs import archive, io
from cvrepair_rs.cli import app
from cvrepair_rs.errors import InputError
from cvrepair_rs.grid import CylGrid
from cvrepair_rs.identify import DeviationMap, IdentifyParams, segment_turned

R = 20.0


def _random_cylinder(n=40_000, seed=5):
    """Points at random (phi, x) on a radius-R cylinder, x in [3, 63] mm, with a 0.6 mm Gaussian
    bump (sigma 3 mm) at x = 30 mm, phi = 5.9 rad (near the seam phi = 2 pi) and 0.01 mm noise."""
    rng = np.random.default_rng(seed)
    phi, x = rng.uniform(0.0, 2 * np.pi, n), rng.uniform(3.0, 63.0, n)
    arc = R * ((phi - 5.9 + np.pi) % (2 * np.pi) - np.pi)
    dev = 0.6 * np.exp(-0.5 * ((x - 30.0) ** 2 + arc**2) / 9.0) + rng.normal(0.0, 0.01, n)
    radial = np.column_stack([np.zeros(n), np.cos(phi), np.sin(phi)])
    closest = np.column_stack([x, R * np.cos(phi), R * np.sin(phi)])
    return closest + dev[:, None] * radial, dev, closest, radial, phi, x


def test_segmentation_bins_on_the_cylgrid_it_returns():
    pts, dev, closest, normal, phi, x = _random_cylinder()
    params = IdentifyParams()
    defects, _, _, dmap, thr = segment_turned(pts, dev, closest, normal, np.ones(len(pts), bool), params, 0.4,
                                              np.empty((0, 3)))
    cell = thr["grid_mm"]
    assert cell == pytest.approx(0.8)
    n_phi = max(8, math.ceil(2 * math.pi * R / cell))
    n_x = math.ceil((x.max() - x.min()) / cell)
    want = CylGrid.of_cells(n_phi, x.min(), (x.max() - x.min()) / n_x, n_x)
    g = dmap.grid
    assert (g.n_phi, g.n_x) == (want.n_phi, want.n_x) == tuple(thr["grid_shape"])
    for name in ("phi0", "dphi", "x0", "dx"):
        assert getattr(g, name) == pytest.approx(getattr(want, name), rel=0, abs=1e-12), name
    assert g.periodic and g.phi0 == pytest.approx(g.dphi / 2, abs=1e-15)
    np.testing.assert_allclose(dmap.phi_rad, (np.arange(n_phi) + 0.5) * 2 * np.pi / n_phi, rtol=0, atol=1e-12)
    # Every point sits in the cell of this grid whose centre is nearest: the counts are the
    # grid's own binning of the closest CAD points (a half-cell offset would move every row).
    j, i, _ = g.cells_of(closest)
    np.testing.assert_array_equal(dmap.count, np.bincount(j * g.n_x + i, minlength=n_phi * n_x).reshape(g.shape))
    # the defect's cells are where the bump is on the part, by the grid's own geometry
    assert len(defects) == 1
    jb, ib, ok = g.cells_of(np.array([[30.0, R * math.cos(5.9), R * math.sin(5.9)]]))
    assert ok[0] and dmap.label[jb[0], ib[0]] == 1
    lo, hi = defects[0]["phi_range_rad"]
    assert lo < 5.9 < hi and hi - lo < 1.5


def _old_writer(path, m: DeviationMap) -> None:
    """The deviation_grid.npz layout identify wrote before the azimuth was named phi."""
    np.savez(path, theta_rad=m.phi_rad, x_mm=m.x_mm, count=m.count, deviation_mm=m.deviation_mm,
             smoothed_mm=m.smoothed_mm, radius_mm=m.radius_mm, label=m.label, covered=m.covered)


def test_identify_writes_phi_rad_on_the_cylgrid_and_old_files_load(simulated, tmp_path):
    folder = simulated("clay_lump", seed=0)
    scan = archive.read_scan(folder / "clay_lump.h5", load_truth=True)
    io.write_json(tmp_path / "calibration.json", {"T_table_stage": scan.truth["T_table_stage"],
                                                  "mounts": {scan.mount: {"T_table_laser": scan.truth["T_table_laser"]}}})
    out = tmp_path / "out"
    r = CliRunner().invoke(app, ["identify", str(folder / "clay_lump.h5"), "--calibration", str(tmp_path / "calibration.json"),
                                 "--cad", str(folder / "pipe.stl"), "--out", str(out)])
    assert r.exit_code == 0, r.output
    doc = json.loads((out / "defects.json").read_text())
    with np.load(out / "deviation_grid.npz") as z:
        assert "phi_rad" in z.files and "x_mm" in z.files and "theta_rad" not in z.files
        phi, x, dx = z["phi_rad"], z["x_mm"], float(z["dx_mm"])
        label_shape = z["label"].shape
    n_phi, n_x = doc["thresholds"]["grid_shape"]
    assert label_shape == (n_phi, n_x) == (phi.shape[0], x.shape[0])
    same = CylGrid.of_cells(n_phi, float(x[0]) - dx / 2, dx, n_x)
    np.testing.assert_allclose(phi, same.phi, rtol=0, atol=1e-12)
    np.testing.assert_allclose(x, same.x, rtol=0, atol=1e-9)
    m = DeviationMap.load(out / "deviation_grid.npz")
    assert m.grid.n_phi == n_phi and m.grid.periodic
    # the grid read back puts the true lump's centroid (part frame) in the defect's cells
    j, i, ok = m.grid.cells_of(np.asarray(scan.truth["defect_centroid_P"][:1], float))
    assert ok[0] and m.label[j[0], i[0]] == 1

    _old_writer(tmp_path / "old.npz", m)
    old = DeviationMap.load(tmp_path / "old.npz")
    for name in ("phi0", "dphi", "x0", "dx"):
        assert getattr(old.grid, name) == pytest.approx(getattr(m.grid, name), rel=1e-12, abs=1e-12), name
    assert (old.grid.n_phi, old.grid.n_x) == (m.grid.n_phi, m.grid.n_x)
    for name in ("count", "deviation_mm", "smoothed_mm", "radius_mm", "label", "covered"):
        np.testing.assert_array_equal(getattr(old, name), getattr(m, name))


def test_a_deviation_map_file_that_does_not_fit_is_refused(tmp_path):
    g = CylGrid.of_cells(12, 0.0, 0.5, 6)
    fields = {"x_mm": g.x, "count": np.ones(g.shape, np.int32), "deviation_mm": np.zeros(g.shape),
              "smoothed_mm": np.zeros(g.shape), "radius_mm": np.full(g.shape, 10.0), "label": np.zeros(g.shape, np.int32)}
    np.savez(tmp_path / "no_label.npz", phi_rad=g.phi, **{k: v for k, v in fields.items() if k != "label"})
    with pytest.raises(InputError, match=r"no_label\.npz.*without label"):
        DeviationMap.load(tmp_path / "no_label.npz")
    np.savez(tmp_path / "half_turn.npz", theta_rad=g.phi / 2, **fields)
    with pytest.raises(InputError, match=r"half_turn\.npz.*regular full turn"):
        DeviationMap.load(tmp_path / "half_turn.npz")
    np.savez(tmp_path / "shape.npz", phi_rad=g.phi, **{**fields, "smoothed_mm": np.zeros((12, 5))})
    with pytest.raises(InputError, match=r"shape\.npz: smoothed_mm has shape \(12, 5\)"):
        DeviationMap.load(tmp_path / "shape.npz")
