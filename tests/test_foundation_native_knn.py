"""KdTree binding: k-nearest, nearest and radius queries against brute force; input errors."""

import numpy as np
import pytest

from cvrepair_rs import InputError
from cvrepair_rs._native import KdTree


@pytest.fixture(scope="module")
def cloud():
    rng = np.random.default_rng(7)
    points = rng.uniform([0, 0, 0], [100, 50, 20], size=(2000, 3))
    queries = rng.uniform([-5, -5, -5], [105, 55, 25], size=(300, 3))
    brute = np.linalg.norm(queries[:, None, :] - points[None, :, :], axis=2)
    return points, queries, brute


def test_knn_matches_brute_force(cloud):
    points, queries, brute = cloud
    tree = KdTree(points)
    assert len(tree) == 2000
    dist, idx = tree.query(queries, 6)
    assert dist.shape == (300, 6) and idx.shape == (300, 6)
    assert dist.dtype == np.float64 and idx.dtype == np.int64
    np.testing.assert_allclose(dist, np.sort(brute, axis=1)[:, :6], rtol=0, atol=1e-12)
    # the indices point at points at exactly those distances
    np.testing.assert_allclose(np.take_along_axis(brute, idx, axis=1), dist, rtol=0, atol=1e-12)
    nd, ni = tree.nearest(queries)
    np.testing.assert_allclose(nd, brute.min(axis=1), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(ni, brute.argmin(axis=1))


def test_radius_query_is_complete_and_sorted(cloud):
    points, queries, brute = cloud
    tree = KdTree(points)
    offsets, idx, dist = tree.query_radius(queries, 6.0)
    assert offsets.shape == (301,) and offsets[-1] == idx.size == dist.size
    for i in range(len(queries)):
        got = idx[offsets[i] : offsets[i + 1]]
        d = dist[offsets[i] : offsets[i + 1]]
        assert np.all(np.diff(d) >= 0)
        np.testing.assert_array_equal(np.sort(got), np.flatnonzero(brute[i] <= 6.0))


def test_non_contiguous_input_is_accepted(cloud):
    points, queries, _ = cloud
    tree = KdTree(np.asfortranarray(points))
    d1, i1 = tree.query(queries[::2], 3)
    d2, i2 = KdTree(points).query(np.ascontiguousarray(queries[::2]), 3)
    np.testing.assert_array_equal(i1, i2)
    np.testing.assert_array_equal(d1, d2)


@pytest.mark.parametrize(
    "points, needle",
    [
        (np.zeros((10, 2)), "(N, 3)"),
        (np.zeros((10, 3), dtype=np.float32), "float32"),
        (np.zeros((0, 3)), "no points"),
        (np.array([[0.0, 0.0, 0.0], [np.nan, 1.0, 2.0]]), "point 1"),
        ([[0.0, 0.0, 0.0]], "list"),
    ],
)
def test_bad_points_raise_input_error(points, needle):
    with pytest.raises(InputError, match=None) as info:
        KdTree(points)
    assert needle in str(info.value)


def test_bad_queries_raise_input_error(cloud):
    points, _, _ = cloud
    tree = KdTree(points)
    with pytest.raises(InputError, match="k = 2001"):
        tree.query(points[:3], 2001)
    with pytest.raises(InputError, match="k must be >= 1"):
        tree.query(points[:3], 0)
    with pytest.raises(InputError, match="not finite"):
        tree.nearest(np.array([[0.0, np.inf, 0.0]]))
    with pytest.raises(InputError, match="radius"):
        tree.query_radius(points[:3], -1.0)
