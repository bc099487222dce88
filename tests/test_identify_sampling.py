"""The deviation grid from the scan's sampling (issue 11): on an anisotropic line scan of a small
part (0.17 mm of arc between profiles, 1 mm between the points of a profile) the grid cell is
set by the coarse axis, not by twice the nearest-neighbour spacing; and a grid too fine for the
data is refused instead of integrating planes extrapolated from one line of samples."""

from __future__ import annotations

import numpy as np
import pytest

from cvrepair_rs import _native
from cvrepair_rs.errors import GeometryError
from cvrepair_rs.identify import IdentifyParams, grid_cell_from_sampling, scan_sampling, segment_turned
from cvrepair_rs.sim.parts import turned_mesh

R, L = 10.0, 60.0
ARC_STEP, X_STEP = 0.17, 1.0
BLOB_X, BLOB_THETA, BLOB_R, BLOB_H = 30.0, 1.0, 6.0, 2.0


def _scan(noise=0.01, seed=0):
    """Points in P of a line scan along x (one profile per stage step), the provenance arrays and
    the signed distance to the nominal cylinder; a (1 - q)^2 blob of radius BLOB_R, height BLOB_H."""
    rng = np.random.default_rng(seed)
    n_prof = int(round(2 * np.pi * R / ARC_STEP))
    prof, idx = np.meshgrid(np.arange(n_prof), np.arange(int(L / X_STEP) - 1), indexing="ij")
    prof, idx = prof.ravel(), idx.ravel()
    th = prof * (2 * np.pi / n_prof)
    x = 0.5 + idx * X_STEP + 0.05 * np.sin(prof)          # profiles not exactly aligned along x
    ds = R * ((th - BLOB_THETA + np.pi) % (2 * np.pi) - np.pi)
    q = ((x - BLOB_X) ** 2 + ds**2) / BLOB_R**2
    h = np.where(q < 1, BLOB_H * (1 - np.minimum(q, 1)) ** 2, 0.0)
    r = R + h + noise * rng.normal(size=th.shape)
    pts = np.column_stack([x, r * np.cos(th), r * np.sin(th)])
    m, _ = turned_mesh(R, np.arange(1440) * (2 * np.pi / 1440), np.array([0.0, L]))
    mesh = _native.Mesh(np.ascontiguousarray(m.vertices), np.ascontiguousarray(m.faces))
    return pts, prof.astype(np.int32), idx.astype(np.int32), np.zeros_like(prof, dtype=np.int32), _native.signed_distance(mesh, pts)


def _segment(pts, sd, cell_mm, params=None):
    return segment_turned(pts, sd["distance"], sd["closest"], sd["normal"], np.ones(len(pts), bool),
                          params or IdentifyParams(), ARC_STEP, np.empty((0, 3)), cell_mm=cell_mm)


def test_grid_cell_follows_the_coarse_sampling_axis():
    pts, prof, idx, sta, _ = _scan()
    s = scan_sampling(pts, prof, idx, sta)
    assert s["step_phi_mm"] == pytest.approx(ARC_STEP, rel=0.03)
    # the x extent of one lattice cell: the 1 mm step plus the profiles' offset along x
    assert s["step_x_mm"] == pytest.approx(X_STEP + 0.05 * np.median(np.abs(np.diff(np.sin(np.arange(400))))), rel=0.01)
    assert s["step_profile_mm"] == pytest.approx(ARC_STEP, rel=0.1)
    assert s["step_index_mm"] == pytest.approx(X_STEP, rel=0.03)
    # nearest-neighbour spacing is the fine axis' 0.17 mm: 2 x that would be a 0.34 mm cell
    assert grid_cell_from_sampling(ARC_STEP, s) == s["step_x_mm"]
    # an isotropic scan keeps twice its spacing
    assert grid_cell_from_sampling(0.44, {"step_phi_mm": 0.44, "step_x_mm": 0.44}) == pytest.approx(0.88)


def test_volume_on_an_anisotropic_scan_with_the_grid_from_sampling():
    pts, prof, idx, sta, sd = _scan()
    cell = grid_cell_from_sampling(ARC_STEP, scan_sampling(pts, prof, idx, sta))
    defects, _, _, _, thr = _segment(pts, sd, cell)
    v_true = np.pi * BLOB_R**2 * BLOB_H / 3 + np.pi * BLOB_R**2 * BLOB_H**2 / (10 * R)
    assert len(defects) == 1, [(d["kind"], d["volume_mm3"]) for d in defects]
    d = defects[0]
    assert d["volume_mm3"] == pytest.approx(v_true, rel=0.03)
    assert d["centroid_mm"][0] == pytest.approx(BLOB_X, abs=0.3)
    assert thr["plane_fit_fallback_fraction_max"] <= 0.25


def test_a_grid_finer_than_the_sampling_is_refused_not_integrated():
    pts, prof, idx, sta, sd = _scan()
    with pytest.raises(GeometryError, match=r"too few scan points for a local surface fit.*--grid-mm"):
        _segment(pts, sd, None, IdentifyParams(grid_mm=2 * ARC_STEP))
