"""The loop's measurement of what is left: the residual volume over the repair region and its
standard error, on synthetic rescans of a cylinder whose excess is known exactly.

The residual decides when the loop stops (``min_removed_fraction``), so it must be unbiased for
the volume under a scallop texture (where a per-cell median reads low) and its standard error
must describe its real scatter over rescans (else the stop is a coin toss the loop does not
report)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cvrepair_rs import _native
from cvrepair_rs import repair_loop as rl
from cvrepair_rs.grid import CylGrid

from loop_reference import fit_undercut_reference, measure_field_reference

RADIUS = 25.0
X0, X1 = 0.0, 60.0


def _points(rng: np.random.Generator, pitch_mm: float) -> np.ndarray:
    """Points of a cylinder (part frame, axis x) on a jittered lattice of about ``pitch_mm``."""
    n_phi = int(2 * math.pi * RADIUS / pitch_mm)
    n_x = int((X1 - X0) / pitch_mm)
    phi = (np.arange(n_phi)[:, None] + rng.uniform(-0.5, 0.5, (n_phi, n_x))) * (2 * math.pi / n_phi)
    x = X0 + (np.arange(n_x)[None, :] + rng.uniform(-0.5, 0.5, (n_phi, n_x))) * pitch_mm
    phi, x = phi.ravel(), x.ravel()
    return np.column_stack([x, RADIUS * np.cos(phi), RADIUS * np.sin(phi)])


def _scallops(points_P: np.ndarray, period_mm: float, height_mm: float) -> np.ndarray:
    """A cutter's scallop texture along x: parabolic valleys meeting in sharp cusps of
    ``height_mm``; its mean height is ``height_mm / 3``, its median ``height_mm / 4``."""
    u = np.mod(points_P[:, 0], period_mm) / period_mm - 0.5
    return height_mm * (2 * u) ** 2


def test_trimmed_mean_reads_the_volume_of_a_scallop_texture_and_drops_spikes() -> None:
    rng = np.random.default_rng(3)
    pts = _points(rng, 0.1)
    h = 0.03
    dev = _scallops(pts, 1.0, h) + rng.normal(0.0, 0.005, len(pts))
    spikes = rng.random(len(pts)) < 0.01
    dev[spikes] += rng.choice([-1.0, 1.0], spikes.sum()) * 2.0
    grid = CylGrid.covering(X0, X1, RADIUS, 3.0)
    stats = _native.binned_cell_stats(grid.as_native(), pts, dev)
    mean, med = stats["mean"], stats["median"]
    # A 3 mm cell holds whole scallop periods: the mean height is h / 3 = 0.010 mm.
    assert abs(np.nanmean(mean) - h / 3) < 4e-4, np.nanmean(mean)
    # The median of the same points reads the texture's median, h / 4 (0.0075 mm): 25 % low.
    assert abs(np.nanmean(med) - h / 4) < 1e-3, np.nanmean(med)
    # An untrimmed mean is thrown by the spikes (2 mm, 1 % of points, signs at random).
    j, i, ok = grid.cells_of(pts)
    flat = j * grid.n_x + i
    raw = np.bincount(flat, dev, grid.n_phi * grid.n_x) / np.maximum(np.bincount(flat, minlength=grid.n_phi * grid.n_x), 1)
    assert np.std(raw) > 5 * np.std(mean)


def _bump(points_P: np.ndarray, x_c: float, phi_c: float, sigma_mm: float, height_mm: float) -> np.ndarray:
    phi = np.arctan2(points_P[:, 2], points_P[:, 1])
    arc = RADIUS * np.angle(np.exp(1j * (phi - phi_c)))
    return height_mm * np.exp(-((points_P[:, 0] - x_c) ** 2 + arc**2) / (2 * sigma_mm**2))


def test_residual_is_unbiased_and_its_standard_error_matches_its_scatter() -> None:
    grid = CylGrid.covering(X0, X1, RADIUS, 0.5)
    phi_c, x_c = 1.0, 30.0
    arc = RADIUS * np.angle(np.exp(1j * (grid.phi[:, None] - phi_c)))
    region = (np.abs(grid.x[None, :] - x_c) < 12.0) & (np.abs(arc) < 12.0)
    sigma_b, h_b = 3.0, 0.02
    # The bump's volume to first order (its height is 1e-3 of the radius): 2 pi s^2 h.
    true_mm3 = 2 * math.pi * sigma_b**2 * h_b
    noise = 0.06  # the demo cell's point scatter about the stock
    residuals, stds = [], []
    for seed in range(24):
        rng = np.random.default_rng(100 + seed)
        pts = _points(rng, 0.4)
        offset = 0.002 * rng.standard_normal()  # a registration offset of the whole cloud
        dev = _bump(pts, x_c, phi_c, sigma_b, h_b) + offset + rng.normal(0.0, noise, len(pts))
        field = rl.measure_field(grid, pts, dev, region, 1.5, 0.1)
        residuals.append(field.residual_mm3)
        stds.append(field.residual_std_mm3)
    residuals, stds = np.array(residuals), np.array(stds)
    scatter = float(np.std(residuals, ddof=1))
    reported = float(np.sqrt(np.mean(stds**2)))
    # Unbiased: the mean over 24 rescans within 3 standard errors of that mean.
    assert abs(residuals.mean() - true_mm3) < 3 * reported / math.sqrt(len(residuals)), (residuals.mean(), true_mm3, reported)
    # Honest: the reported standard error is the real scatter (24 draws: the ratio's own
    # spread is ~15 %, so 0.7-1.4 only fails a std that misses or double counts a term).
    assert 0.7 < scatter / reported < 1.4, (scatter, reported)


def test_a_rolled_planning_grid_measures_the_same_residual() -> None:
    """The loop rolls its planning grid so the region never straddles the seam; the ring of
    untouched surface the level is taken from must follow the region round, not stay where
    the rows would be on the unrolled grid."""
    rng = np.random.default_rng(7)
    pts = _points(rng, 0.4)
    phi_c, x_c = 1.0, 30.0
    dev = _bump(pts, x_c, phi_c, 3.0, 0.02) + rng.normal(0.0, 0.06, len(pts))
    # A level that differs round the part (a registration tilt): a ring taken anywhere but
    # about the region reads another level.
    dev += 0.01 * np.cos(np.arctan2(pts[:, 2], pts[:, 1]) - phi_c)
    grid0 = CylGrid.covering(X0, X1, RADIUS, 0.5)
    arc = RADIUS * np.angle(np.exp(1j * (grid0.phi[:, None] - phi_c)))
    region0 = (np.abs(grid0.x[None, :] - x_c) < 12.0) & (np.abs(arc) < 12.0)
    f0 = rl.measure_field(grid0, pts, dev, region0, 1.5, 0.1)
    shift = grid0.n_phi // 3
    f1 = rl.measure_field(grid0.rolled(shift), pts, dev, np.roll(region0, -shift, axis=0), 1.5, 0.1)
    assert abs(f1.bias_mm - f0.bias_mm) < 1e-9, (f0.bias_mm, f1.bias_mm)
    assert abs(f1.residual_mm3 - f0.residual_mm3) < 1e-6 * max(1.0, abs(f0.residual_mm3)), (f0.residual_mm3, f1.residual_mm3)
    assert abs(f1.residual_std_mm3 - f0.residual_std_mm3) < 1e-9
    # And the level was the local one: the bump's volume is read, not the tilt's.
    assert abs(f0.residual_mm3 - 2 * math.pi * 9 * 0.02) < 3 * f0.residual_std_mm3


def test_native_measurement_equals_the_numpy_reference() -> None:
    """``cvrepair::repair_loop::measure`` against the NumPy reference (tests/loop_reference.py)
    on a rescan with a bump, a tilt, spikes, a gap and a rolled grid: the same field to 1e-12 mm
    and the same figures to 1e-9 relative (summation order is all that differs)."""
    rng = np.random.default_rng(11)
    pts = _points(rng, 0.4)
    keep = ~((pts[:, 0] > 40) & (pts[:, 0] < 44) & (pts[:, 1] > 0))  # a gap the filling must bridge
    pts = pts[keep]
    dev = _bump(pts, 30.0, 1.0, 3.0, 0.2) + rng.normal(0.0, 0.03, len(pts))
    dev += 0.004 * np.cos(np.arctan2(pts[:, 2], pts[:, 1]))
    spikes = rng.random(len(pts)) < 0.005
    dev[spikes] += 1.5
    grid = CylGrid.covering(X0, X1, RADIUS, 0.5).rolled(57)
    arc = RADIUS * np.angle(np.exp(1j * (grid.phi[:, None] - 1.0)))
    region = (np.abs(grid.x[None, :] - 30.0) < 10.0) & (np.abs(arc) < 10.0)
    for smooth in (True, False):
        got = rl.measure_field(grid, pts, dev, region, 1.5, 0.1, smooth_cells=smooth)
        ref = measure_field_reference(grid, pts, dev, region, 1.5, 0.1, smooth_cells=smooth)
        np.testing.assert_allclose(got.smoothed, ref.smoothed, rtol=0, atol=1e-12)
        np.testing.assert_allclose(got.excess, ref.excess, rtol=0, atol=1e-12)
        for name in ("threshold_mm", "noise_mm", "bias_mm", "residual_mm3", "residual_std_mm3", "region_area_mm2"):
            a, b = getattr(got, name), getattr(ref, name)
            assert abs(a - b) <= 1e-9 * max(1.0, abs(b)), (name, a, b)
        assert got.max_excess_mm > 0.1  # the bump is seen


def test_native_undercut_fit_equals_the_numpy_reference() -> None:
    rng = np.random.default_rng(5)
    A = rng.uniform(0.2, 3.0, 60)
    x = rng.uniform(10.0, 70.0, 60)
    u = 0.02 + 0.0003 * (x - 40.0) + 0.04 * A + rng.normal(0.0, 0.004, 60)
    u[[3, 17]] += 0.3  # outliers the Huber weights must hold off
    n = rng.integers(8, 60, 60)
    samples = [(float(a), float(xx), float(uu), int(nn)) for a, xx, uu, nn in zip(A, x, u, n)]
    for drift in (True, False):
        got, ref = rl.fit_undercut(samples, drift=drift), fit_undercut_reference(samples, drift=drift)
        for name in ("b_mm", "g_per_mm", "c_mm_per_mm2", "x_ref_mm", "rms_mm"):
            assert abs(getattr(got, name) - getattr(ref, name)) < 1e-10, (name, getattr(got, name), getattr(ref, name))
        assert got.n_samples == ref.n_samples and got.x_span_mm == ref.x_span_mm
    assert abs(rl.fit_undercut(samples).c_mm_per_mm2 - 0.04) < 0.003


def test_bad_rescans_and_samples_are_refused_by_name() -> None:
    from cvrepair_rs import InputError

    grid = CylGrid.covering(X0, X1, RADIUS, 0.5)
    region = np.zeros(grid.shape, bool)
    pts = _points(np.random.default_rng(1), 1.0)
    dev = np.zeros(len(pts))
    with pytest.raises(InputError, match="deviations"):
        rl.measure_field(grid, pts, dev[:-1], region, 1.5, 0.1)
    with pytest.raises(InputError, match="region"):
        rl.measure_field(grid, pts, dev, region[:, :-1], 1.5, 0.1)
    with pytest.raises(InputError, match="no points"):
        rl.measure_field(grid, pts[:0], dev[:0], region, 1.5, 0.1)
    bad = dev.copy()
    bad[3] = np.nan
    with pytest.raises(InputError, match="not finite"):
        rl.measure_field(grid, pts, bad, region, 1.5, 0.1)
    with pytest.raises(InputError, match="axial span"):
        rl.measure_field(grid, pts + [500.0, 0.0, 0.0], dev, region, 1.5, 0.1)
    with pytest.raises(InputError, match="measure_cell_mm"):
        rl.measure_field(grid, pts, dev, region, 0.0, 0.1)
    with pytest.raises(InputError, match="point count"):
        rl.fit_undercut([(1.0, 2.0, 0.01, 0)])
    with pytest.raises(InputError, match="not finite"):
        rl.fit_undercut([(float("nan"), 2.0, 0.01, 5)])
