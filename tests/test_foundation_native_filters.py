"""Filter bindings: spike / mixed-pixel mask, statistical outliers, voxel grid, normals."""

import numpy as np
import pytest

from cvrepair_rs import InputError
from cvrepair_rs._native import estimate_normals, spike_filter, statistical_outliers, voxel_downsample


def stepped_profiles(rng, m=150, p=500, pitch=0.1, noise=0.02):
    """Profiles over a part with two 5 mm steps, a slope and a round (r = 25 mm) bump."""
    x = np.tile(-25.0 + pitch * np.arange(p), (m, 1))
    z = np.where(x < -10, 100.0, np.where(x < 5, 105.0, 100.0)) + 0.05 * x
    bump = np.abs(x - 15) < 5
    z = np.where(bump, z + np.sqrt(np.maximum(25.0**2 - (x - 15) ** 2, 0)) - np.sqrt(25.0**2 - 25.0), z)
    z = z + rng.normal(0, noise, size=z.shape)
    spikes = np.zeros((m, p), dtype=bool)
    steps = [np.searchsorted(x[0], -10.0), np.searchsorted(x[0], 5.0)]
    for i in range(m):
        for s in steps:  # one or two mixed pixels at each step
            n_mixed = 1 + (i % 2)
            for j in range(s - n_mixed // 2 - (i % 3 == 0), s - n_mixed // 2 - (i % 3 == 0) + n_mixed):
                lo, hi = z[i, j - 3], z[i, j + 3]
                z[i, j] = lo + rng.uniform(0.2, 0.8) * (hi - lo)
                spikes[i, j] = True
    free = ~spikes
    free[:, [0, 1, p - 2, p - 1]] = False
    isolated = (rng.random((m, p)) < 0.006) & free
    z[isolated] += rng.choice([-1, 1], isolated.sum()) * rng.uniform(0.3, 5.0, isolated.sum())
    spikes |= isolated
    dropouts = (rng.random((m, p)) < 0.02) & ~spikes
    x[dropouts] = np.nan
    z[dropouts] = np.nan
    return x.astype(np.float32), z.astype(np.float32), spikes, steps


def test_spike_filter_recall_precision_and_no_erosion_at_steps():
    rng = np.random.default_rng(5)
    x, z, spikes, steps = stepped_profiles(rng)
    keep = spike_filter(x, z, noise_mm=0.02)
    assert keep.shape == x.shape and keep.dtype == np.bool_
    valid = ~np.isnan(z)
    assert not keep[~valid].any()
    removed = valid & ~keep
    recall = (removed & spikes).sum() / spikes.sum()
    precision = (removed & spikes).sum() / removed.sum()
    assert recall >= 0.95 and precision >= 0.95, (recall, precision)
    # true points next to the steps (the edge points themselves) are kept
    near = np.zeros_like(spikes)
    for s in steps:
        near[:, s - 4 : s + 4] = True
    true_near = near & valid & ~spikes
    assert keep[true_near].mean() >= 0.98


def test_spike_filter_float64_and_errors():
    rng = np.random.default_rng(6)
    x, z, _, _ = stepped_profiles(rng, m=4)
    np.testing.assert_array_equal(
        spike_filter(x, z, 0.02), spike_filter(x.astype(np.float64), z.astype(np.float64), 0.02)
    )
    with pytest.raises(InputError, match="window"):
        spike_filter(x, z, 0.02, window=1)
    with pytest.raises(InputError, match="noise_mm"):
        spike_filter(x, z, np.nan)
    with pytest.raises(InputError, match="shape"):
        spike_filter(x, z[:, :-1], 0.02)
    with pytest.raises(InputError, match="x: expected"):
        spike_filter(x[0], z[0], 0.02)


def plane_and_outliers(rng):
    g = np.stack(np.meshgrid(np.arange(60.0), np.arange(40.0)), -1).reshape(-1, 2)
    plane = np.column_stack([g, rng.normal(0, 0.01, len(g))]) + [200.0, -50.0, 300.0]
    outliers = rng.uniform([200, -50, 305], [260, -10, 320], size=(30, 3))
    return np.vstack([plane, outliers]), len(plane)


def brute_sor(points, k, ratio):
    d = np.linalg.norm(points[:, None] - points[None], axis=2)
    mean_d = np.sort(d, axis=1)[:, 1 : k + 1].mean(axis=1)
    return mean_d <= mean_d.mean() + ratio * mean_d.std()


def test_statistical_outliers_matches_brute_force():
    rng = np.random.default_rng(8)
    pts, n_plane = plane_and_outliers(rng)
    keep = statistical_outliers(pts, k=8, std_ratio=1.0)
    np.testing.assert_array_equal(keep, brute_sor(pts, 8, 1.0))
    assert keep[:n_plane].all() and not keep[n_plane:].any()
    with pytest.raises(InputError, match="at least"):
        statistical_outliers(pts[:5], k=8)
    with pytest.raises(InputError, match="not finite"):
        statistical_outliers(np.vstack([pts, [[np.nan, 0, 0]]]), k=8)


def test_voxel_downsample_one_per_voxel_nearest_centroid():
    rng = np.random.default_rng(9)
    pts = rng.uniform(-20, 20, size=(5000, 3))
    h = 4.0
    idx = voxel_downsample(pts, h)
    assert idx.dtype == np.int64 and np.all(np.diff(idx) > 0)
    keys = np.floor(pts / h).astype(np.int64)
    uniq, inverse = np.unique(keys, axis=0, return_inverse=True)
    inverse = inverse.ravel()
    assert len(idx) == len(uniq)
    for v in range(0, len(uniq), 37):
        members = np.flatnonzero(inverse == v)
        c = pts[members].mean(axis=0)
        best = members[np.argmin(np.linalg.norm(pts[members] - c, axis=1))]
        assert best in idx
    with pytest.raises(InputError, match="voxel_mm"):
        voxel_downsample(pts, -1.0)


def test_normals_on_a_cylinder_are_radial_and_oriented():
    r = 25.0
    a, s = np.meshgrid(np.linspace(0, 2 * np.pi, 180, endpoint=False), np.linspace(0, 60, 60))
    pts = np.column_stack([s.ravel(), r * np.cos(a.ravel()), r * np.sin(a.ravel())]) + [0, 300.0, -40.0]
    radial = np.column_stack([np.zeros(a.size), np.cos(a.ravel()), np.sin(a.ravel())])
    views = pts + 100.0 * radial  # a scanner outside the cylinder, per point
    normals, variation = estimate_normals(pts, views, k=12)
    cos = np.einsum("ij,ij->i", normals, radial)
    assert cos.min() > 0.999
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-12)
    assert variation.max() < 0.01
    # one viewpoint on the axis: all normals point inward
    inward, _ = estimate_normals(pts, np.array([30.0, 300.0, -40.0]), k=12)
    assert np.einsum("ij,ij->i", inward, radial).max() < -0.999
    with pytest.raises(InputError, match="viewpoints"):
        estimate_normals(pts, np.zeros((2, 2)), k=12)
    with pytest.raises(InputError, match="one per point"):
        estimate_normals(pts, views[:10], k=12)
    with pytest.raises(InputError, match="k = 2"):
        estimate_normals(pts, views, k=2)
