"""The Rust segmentation core (``cvrepair::segment`` via ``_native.UnwrappedMap``,
``grid_components``, ``grid_dilate``) against the NumPy reference path of ``segment_turned``:
same defects (volume to 1e-9 relative, centroid to 1e-9 mm, identical footprints and point sets),
same grid; and the pieces one by one on random data."""

from __future__ import annotations

import numpy as np
import pytest

from cvrepair_rs import _native
from cvrepair_rs.grid import CylGrid
from cvrepair_rs.identify import IdentifyParams, _sharp_edge_samples, segment_turned

from identify_reference import _cell_heights, _components, _dilate, _smooth, segment_turned_reference

from test_identify_segmentation import _scene


def test_native_segmentation_matches_the_numpy_reference():
    params = IdentifyParams()
    pts, sd, m = _scene(0.01)
    edges = _sharp_edge_samples(np.asarray(m.vertices), np.asarray(m.faces), params.sharp_edge_angle_deg, 0.3)
    args = (pts, sd["distance"], sd["closest"], sd["normal"], np.ones(len(pts), bool), params, 0.35, edges)
    fast = segment_turned(*args)
    ref = segment_turned_reference(*args)
    assert len(fast[0]) == len(ref[0]) == 2
    for a, b in zip(fast[0], ref[0]):
        assert a["kind"] == b["kind"] and a["n_points"] == b["n_points"]
        assert a["volume_mm3"] == pytest.approx(b["volume_mm3"], rel=1e-9)
        assert np.max(np.abs(np.asarray(a["centroid_mm"]) - b["centroid_mm"])) < 1e-9
        assert a["area_mm2"] == pytest.approx(b["area_mm2"], rel=1e-12)
        assert a["max_height_mm"] == pytest.approx(b["max_height_mm"], abs=1e-9)
    for a, b in zip(fast[1], ref[1]):
        np.testing.assert_array_equal(a, b)
    assert len(fast[2]) == len(ref[2]) == 1
    np.testing.assert_array_equal(fast[3].label, ref[3].label)
    np.testing.assert_array_equal(fast[3].count, ref[3].count)
    np.testing.assert_allclose(fast[3].smoothed_mm, ref[3].smoothed_mm, rtol=0, atol=1e-12)
    assert fast[4]["map_sigma_mm"] == pytest.approx(ref[4]["map_sigma_mm"], rel=1e-9)


def test_grid_pieces_match_their_references_on_random_data():
    rng = np.random.default_rng(3)
    n_th, n_x, x0, dx, r_ref = 37, 23, -4.0, 0.7, 12.0
    n = 6000
    th = rng.uniform(0, 2 * np.pi, n)
    xs = rng.uniform(x0, x0 + n_x * dx, n)
    dev = 0.05 * np.sin(3 * th) + 0.01 * xs + rng.normal(0, 0.01, n)
    rc = r_ref + rng.normal(0, 0.1, n)
    umap = _native.UnwrappedMap(th, xs, dev, rc, CylGrid.of_cells(n_th, x0, dx, n_x).as_native())
    flat = np.minimum((th / (2 * np.pi / n_th)).astype(int), n_th - 1) * n_x + np.minimum(((xs - x0) / dx).astype(int), n_x - 1)
    np.testing.assert_array_equal(umap.cell, flat)
    count = np.bincount(flat, minlength=n_th * n_x).reshape(n_th, n_x).astype(float)
    np.testing.assert_array_equal(umap.count, count)
    np.testing.assert_allclose(umap.sum_dev, np.bincount(flat, weights=dev, minlength=n_th * n_x).reshape(n_th, n_x), atol=1e-12)
    for sigma in (0.0, 0.7, 1.0, 2.5):
        np.testing.assert_allclose(umap.smooth(umap.sum_dev, sigma), _smooth(umap.sum_dev, sigma), rtol=0, atol=1e-13)
    mask = rng.random((n_th, n_x)) < 0.3
    fast = sorted(tuple(sorted(map(tuple, c))) for c in _native.grid_components(mask))
    ref = sorted(tuple(sorted(map(tuple, c))) for c in _components(mask))
    assert fast == ref and len(ref) > 5
    free = rng.random((n_th, n_x)) < 0.7
    for steps in (0, 1, 3):
        np.testing.assert_array_equal(_native.grid_dilate(mask, free, steps), _dilate(mask, free, steps))
    cells = np.argwhere(mask)
    order = np.argsort(flat, kind="stable")
    starts = np.concatenate([[0], np.cumsum(np.bincount(flat, minlength=n_th * n_x))])
    theta_c = (np.arange(n_th) + 0.5) * 2 * np.pi / n_th
    x_c = x0 + (np.arange(n_x) + 0.5) * dx
    fallback = np.full(cells.shape[0], -7.0)
    ref_h = _cell_heights(cells, th, xs, dev, order, starts, n_th, n_x, theta_c, x_c, r_ref, fallback)
    fast_h = umap.plane_heights(np.flatnonzero(mask).astype(np.int64), r_ref, fallback)
    np.testing.assert_allclose(fast_h, ref_h, rtol=0, atol=1e-10)


def test_unwrapped_map_refuses_bad_input():
    from cvrepair_rs.errors import InputError

    cells = CylGrid.of_cells(4, 0.0, 1.0, 4).as_native()
    with pytest.raises(InputError, match="phi"):
        _native.UnwrappedMap(np.array([7.0]), np.array([0.0]), np.array([0.0]), np.array([1.0]), cells)
    with pytest.raises(InputError, match="below the grid start"):
        _native.UnwrappedMap(np.array([1.0]), np.array([-1.0]), np.array([0.0]), np.array([1.0]), cells)
    with pytest.raises(InputError, match="one of each per point"):
        _native.UnwrappedMap(np.array([1.0, 2.0]), np.array([1.0]), np.array([0.0]), np.array([1.0]), cells)
