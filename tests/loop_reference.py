"""NumPy reference of the repair loop's estimators, kept to test the native ones against
(``cvrepair::repair_loop``): the measured field of a rescan (per-cell medians and trimmed means,
gap filling, the untouched ring's level, the residual and its standard error) and the robust
under-cut fit. Part frame P, mm; grids are :class:`cvrepair_rs.grid.CylGrid`."""

from __future__ import annotations

import math
import warnings
from typing import Any, Callable

import numpy as np

from cvrepair_rs.grid import CylGrid
from cvrepair_rs.repair_loop import MeasuredField, UndercutModel

def binned_median(grid: CylGrid, points_P: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Median of ``values`` per cell of a full-turn ``grid`` (part-frame points, NaN where no
    point falls), (n_phi, n_x)."""
    j, i, ok = grid.cells_of(points_P)
    flat = (j * grid.n_x + i)[ok]
    v = values[ok]
    out = np.full(grid.n_phi * grid.n_x, np.nan)
    if flat.size:
        order = np.lexsort((v, flat))
        flat, v = flat[order], v[order]
        starts = np.flatnonzero(np.r_[True, flat[1:] != flat[:-1]])
        counts = np.diff(np.r_[starts, flat.size])
        lo = v[starts + (counts - 1) // 2]
        hi = v[starts + counts // 2]
        out[flat[starts]] = 0.5 * (lo + hi)
    return out.reshape(grid.n_phi, grid.n_x)


def binned_trimmed_mean(grid: CylGrid, points_P: np.ndarray, values: np.ndarray, k_sigma: float = 3.5,
                        with_stats: bool = False) -> Any:
    """Mean of ``values`` per cell of a full-turn ``grid`` (part-frame points; NaN where no point
    falls), (n_phi, n_x), leaving out the points more than ``k_sigma`` robust standard deviations
    from their cell's median (spikes, mixed pixels). The scale is one for the whole cloud: the
    normalised MAD of every point's offset from its cell's median, so a cell with few points is
    trimmed by the same rule as the rest. With ``with_stats`` it returns ``(mean, count,
    scatter)``: the points kept per cell and their pooled standard deviation about their cells'
    means (same unit as ``values``; one degree of freedom per cell taken off, so it is not
    shrunk by cells of a few points), from which a cell's standard error is
    ``scatter / sqrt(count)``.

    A median is the robust choice for *where* the surface is, but it is a biased estimate of the
    *volume* under a skewed surface texture: across the scallops a cutter leaves (narrow cusps,
    wide valleys) the median lies below the mean. Volumes (the loop's residual) come from this
    mean."""
    j, i, ok = grid.cells_of(points_P)
    flat = (j * grid.n_x + i)[ok]
    v = np.asarray(values, float)[ok]
    n_cells = grid.n_phi * grid.n_x
    if not flat.size:
        empty = np.full((grid.n_phi, grid.n_x), np.nan)
        return (empty, np.zeros((grid.n_phi, grid.n_x), np.int64), 0.0) if with_stats else empty
    med = binned_median(grid, points_P, values).reshape(-1)
    offset = v - med[flat]
    scale = 1.4826 * float(np.median(np.abs(offset)))
    keep = np.abs(offset) <= k_sigma * scale if scale > 0 else np.ones(offset.shape, bool)
    total = np.bincount(flat[keep], weights=v[keep], minlength=n_cells)
    count = np.bincount(flat[keep], minlength=n_cells)
    mean = np.where(count > 0, total / np.maximum(count, 1), np.nan)
    out = mean.reshape(grid.n_phi, grid.n_x)
    if not with_stats:
        return out
    sq = np.bincount(flat[keep], weights=(v[keep] - mean[flat[keep]]) ** 2, minlength=n_cells)
    dof = int(keep.sum()) - int((count > 0).sum())
    scatter = math.sqrt(float(sq.sum()) / dof) if dof > 0 else scale
    return out, count.reshape(grid.n_phi, grid.n_x), scatter

def neighbourhood(a: np.ndarray, reducer: Callable[..., np.ndarray], k: int = 1) -> np.ndarray:
    """Reduce each cell's (2k+1)^2 neighbourhood of a full-turn field (periodic in phi, clamped
    in x), NaN-aware."""
    stack = []
    pad = np.pad(a, ((0, 0), (k, k)), mode="edge")
    for dj in range(-k, k + 1):
        rolled = np.roll(pad, dj, axis=0)
        for di in range(2 * k + 1):
            stack.append(rolled[:, di:di + a.shape[1]])
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return reducer(np.stack(stack), axis=0)


def fill_gaps(a: np.ndarray, max_rounds: int = 50) -> np.ndarray:
    """Fill NaN cells of a full-turn field with the median of their filled neighbours, round by
    round (0 where nothing is left to fill from)."""
    out = a.copy()
    for _ in range(max_rounds):
        holes = np.isnan(out)
        if not holes.any():
            return out
        grown = neighbourhood(out, np.nanmedian)
        out = np.where(holes, grown, out)
    return np.where(np.isnan(out), 0.0, out)


def _dilate(mask: np.ndarray, k: int) -> np.ndarray:
    out = mask.copy()
    for _ in range(k):
        out = neighbourhood(out.astype(float), np.max) > 0
    return out


def measure_field_reference(grid: CylGrid, points_P: np.ndarray, deviation_mm: np.ndarray, region: np.ndarray,
                  cell_mm: float, tolerance_mm: float, smooth_cells: bool = True) -> MeasuredField:
    """The NumPy reference of :func:`cvrepair_rs.repair_loop.measure_field` (same arguments and
    result; the rules are in ``cvrepair::repair_loop::measure``'s module docs)."""
    x1 = grid.x0 + grid.dx * (grid.n_x - 1)
    r_ref = float(np.median(np.hypot(points_P[:, 1], points_P[:, 2]))) if len(points_P) else 1.0
    coarse = CylGrid.covering(grid.x0, x1, r_ref, cell_mm)
    med = fill_gaps(binned_median(coarse, points_P, deviation_mm))
    # The region on the coarse grid (nearest planning cell), and a ring of untouched surface.
    jj = np.rint((coarse.phi - grid.phi0) / grid.dphi).astype(int) % grid.n_phi
    ii = np.clip(np.rint((coarse.x - grid.x0) / grid.dx).astype(int), 0, grid.n_x - 1)
    creg = region[np.ix_(jj, ii)]
    ring = _dilate(creg, 4) & ~_dilate(creg, 1)
    bias = float(np.median(med[ring])) if ring.any() else 0.0
    med = med - bias
    smooth = neighbourhood(med, np.nanmean)
    resid = med - smooth
    noise = float(1.4826 * np.median(np.abs(resid - np.median(resid)))) / 3.0
    # Bilinear interpolation from the coarse grid onto the planning grid (periodic in phi).
    fj = grid.phi / coarse.dphi
    j0 = np.floor(fj).astype(int) % coarse.n_phi
    j1 = (j0 + 1) % coarse.n_phi
    tj = (fj - np.floor(fj))[:, None]
    fi = np.clip((grid.x - coarse.x0) / coarse.dx, 0, coarse.n_x - 1)
    i0 = np.minimum(np.floor(fi).astype(int), coarse.n_x - 2)
    ti = (fi - i0)[None, :]

    def onto_grid(src: np.ndarray) -> np.ndarray:
        return ((1 - tj) * ((1 - ti) * src[j0][:, i0] + ti * src[j0][:, i0 + 1])
                + tj * ((1 - ti) * src[j1][:, i0] + ti * src[j1][:, i0 + 1]))

    sm = onto_grid(smooth if smooth_cells else med)
    thr = max(3.0 * noise, 0.1 * tolerance_mm)
    e = np.where(region, np.maximum(sm, 0.0), 0.0)
    cell_area = r_ref * grid.dphi * grid.dx
    # The residual volume from per-cell trimmed means, not medians: the volume under a
    # scallop texture is its mean height (see binned_trimmed_mean), and the medians would
    # under-read the last few per cent the loop's removal goal is judged on. The untouched
    # ring's level is removed the same way as for the medians.
    mean, count, scatter = binned_trimmed_mean(coarse, points_P, deviation_mm, with_stats=True)
    mean = fill_gaps(mean)
    mean = mean - (float(np.median(mean[ring])) if ring.any() else 0.0)
    inside = np.where(region, onto_grid(mean), 0.0)
    residual = float(inside.sum() * cell_area)
    # Its standard error. The residual is linear in the coarse cells' means, sum_c w_c (m_c -
    # level), with w_c the area each coarse cell carries into the region through the
    # interpolation; a cell's mean has variance scatter^2 / n_c (an empty cell, filled from its
    # neighbours, counts as one point), and the ring's level, the median of the ring's cell
    # means, moves the whole region at once (variance pi/2 x their mean variance / cells).
    region_area = float(region.sum() * cell_area)
    weights = np.zeros(coarse.shape)
    area = np.where(region, cell_area, 0.0)
    for jc, wj in ((j0, 1 - tj), (j1, tj)):
        for ic, wi in ((i0, 1 - ti), (i0 + 1, ti)):
            np.add.at(weights, (jc[:, None], ic[None, :]), area * wj * wi)
    var_cell = scatter**2 / np.maximum(count, 1)
    var_level = (math.pi / 2) * float(var_cell[ring].mean()) / int(ring.sum()) if ring.any() else 0.0
    residual_std = math.sqrt(float(np.sum(weights**2 * var_cell)) + float(weights.sum()) ** 2 * var_level)
    return MeasuredField(np.where(e > thr, e, 0.0), sm, thr, noise, bias, residual, residual_std, region_area)


def fit_undercut_reference(samples: list[tuple[float, float, float, int]], min_spread_mm2: float = 0.5,
                 min_spread_x_mm: float = 10.0, drift: bool = True) -> UndercutModel:
    """Robust weighted least squares of ``u = b + g (x - x_ref) + c A`` over (A, x, u, n_points)
    samples: weights sqrt(n), Huber reweighting; ``c`` (``g``) is held at 0 when the chips (the
    positions) spread too little to tell it apart from ``b``; ``c`` is never negative (a robot
    does not cut deeper for a bigger chip)."""
    if not samples:
        return UndercutModel()
    A = np.array([s[0] for s in samples])
    x = np.array([s[1] for s in samples])
    u = np.array([s[2] for s in samples])
    w = np.sqrt(np.array([s[3] for s in samples], dtype=float))
    x_ref = float(np.average(x, weights=w))
    use_c = float(np.ptp(A)) >= min_spread_mm2 and len(samples) >= 4
    use_g = drift and float(np.ptp(x)) >= min_spread_x_mm and len(samples) >= 4

    def solve(with_c: bool) -> tuple[np.ndarray, list[str]]:
        cols, names = [np.ones_like(A)], ["b"]
        if use_g:
            cols.append(x - x_ref)
            names.append("g")
        if with_c:
            cols.append(A)
            names.append("c")
        X = np.stack(cols, axis=1)
        ww = w.copy()
        coef = np.zeros(X.shape[1])
        for _ in range(4):
            sw = np.sqrt(ww)
            coef, *_ = np.linalg.lstsq(X * sw[:, None], u * sw, rcond=None)
            res = u - X @ coef
            k = 1.5 * (1.4826 * np.median(np.abs(res)) + 1e-6)
            ww = w * np.where(np.abs(res) <= k, 1.0, k / np.maximum(np.abs(res), 1e-12))
        return coef, names

    coef, names = solve(use_c)
    vals = dict(zip(names, coef))
    if vals.get("c", 0.0) < 0.0:
        coef, names = solve(False)
        vals = dict(zip(names, coef))
    m = UndercutModel(float(vals["b"]), float(vals.get("g", 0.0)), float(vals.get("c", 0.0)), x_ref, len(samples),
                      x_span_mm=(float(x.min()), float(x.max())))
    res = u - m.predict(A, x)
    m.rms_mm = float(np.sqrt(np.average(res**2, weights=w)))
    return m
