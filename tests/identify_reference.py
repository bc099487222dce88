"""NumPy reference of identify's segmentation (``cvrepair::identify::segment``), kept to test the
native stage against: the unwrapped deviation map of a turned part (part frame P, axis +x_P, mm),
its smoothing, thresholds, connected components, per-cell plane heights and defect figures, the
same inputs and outputs as :func:`cvrepair_rs.identify.segment_turned`."""

from __future__ import annotations

import math
from collections import deque
from typing import Any

import numpy as np

from cvrepair_rs import _native
from cvrepair_rs.errors import GeometryError, InputError
from cvrepair_rs.grid import CylGrid
from cvrepair_rs.identify import MAX_FALLBACK_FRACTION, MIN_AREA_CELLS, DeviationMap, IdentifyParams


def _gauss_kernel(sigma: float) -> np.ndarray:
    if sigma <= 0:
        return np.ones(1)
    r = int(np.ceil(3 * sigma))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    return k / k.sum()

def _smooth(a: np.ndarray, sigma: float) -> np.ndarray:
    """Separable Gaussian filter: periodic along axis 0 (phi), zero-padded along axis 1 (x)."""
    k = _gauss_kernel(sigma)
    r = k.shape[0] // 2
    if r == 0:
        return a.copy()
    padded = np.concatenate([a[-r:], a, a[:r]], axis=0)
    out = np.apply_along_axis(lambda v: np.convolve(v, k, mode="valid"), 0, padded)
    return np.apply_along_axis(lambda v: np.convolve(v, k, mode="same"), 1, out)

def _components(mask: np.ndarray) -> list[np.ndarray]:
    """8-connected components of ``mask`` (periodic along axis 0), each as (n, 2) cell indices."""
    n0, n1 = mask.shape
    seen = np.zeros_like(mask, dtype=bool)
    comps = []
    for start in zip(*np.nonzero(mask)):
        if seen[start]:
            continue
        seen[start] = True
        queue = deque([start])
        cells = []
        while queue:
            i, j = queue.popleft()
            cells.append((i, j))
            for di in (-1, 0, 1):
                for dj in (-1, 0, 1):
                    a, b = (i + di) % n0, j + dj
                    if 0 <= b < n1 and mask[a, b] and not seen[a, b]:
                        seen[a, b] = True
                        queue.append((a, b))
        comps.append(np.array(cells))
    return comps

def _dilate(region: np.ndarray, free: np.ndarray, steps: int) -> np.ndarray:
    """Grow the boolean ``region`` by ``steps`` 8-neighbour rings into ``free`` cells."""
    out = region.copy()
    for _ in range(steps):
        grown = out.copy()
        for di in (-1, 0, 1):
            rolled = np.roll(out, di, axis=0)
            for dj in (-1, 0, 1):
                shifted = np.zeros_like(rolled)
                if dj > 0:
                    shifted[:, dj:] = rolled[:, :-dj]
                elif dj < 0:
                    shifted[:, :dj] = rolled[:, -dj:]
                else:
                    shifted = rolled
                grown |= shifted
        out = grown & (free | out)
    return out

def _cell_heights(cells: np.ndarray, phi: np.ndarray, xs: np.ndarray, dev: np.ndarray, order: np.ndarray,
                  starts: np.ndarray, n_phi: int, n_x: int, phi_c: np.ndarray, x_c: np.ndarray, r_ref: float,
                  fallback: np.ndarray) -> np.ndarray:
    """Height at the centre of each of ``cells`` ((n, 2) indices) from a linear least-squares fit
    ``h = a + b s + c u`` to the raw points of its 3 x 3 cell neighbourhood (s = r dphi, u = dx).

    Why not the cell mean: scan samples rarely align with the grid, so a cell holds its samples off
    centre (one row instead of two where the sampling phase slips); over a sloped defect the mean
    then reports the height at the wrong place and the integral aliases by several percent. The
    local plane is evaluated exactly at the centre, so that first-order error vanishes."""
    out = np.empty(cells.shape[0])
    for k, (i, j) in enumerate(cells):
        idx = []
        for di in (-1, 0, 1):
            a = (i + di) % n_phi
            for dj in (-1, 0, 1):
                b = j + dj
                if 0 <= b < n_x:
                    f = a * n_x + b
                    idx.append(order[starts[f]:starts[f + 1]])
        sel = np.concatenate(idx) if idx else np.empty(0, dtype=np.int64)
        if sel.shape[0] < 4:
            out[k] = fallback[k]
            continue
        s_ = r_ref * ((phi[sel] - phi_c[i] + np.pi) % (2 * np.pi) - np.pi)
        u_ = xs[sel] - x_c[j]
        A = np.column_stack([np.ones_like(s_), s_, u_])
        coef, _, rank, _ = np.linalg.lstsq(A, dev[sel], rcond=None)
        out[k] = coef[0] if rank == 3 else float(np.mean(dev[sel]))
    return out

def _circular_range(phi: np.ndarray, dphi: float) -> list[float]:
    """[start, end] rad (end may exceed 2 pi) of the shortest arc holding every angle in
    ``phi`` (sorted cell centres, in [0, 2 pi)), widened by half a cell each side: the
    complement of the largest gap, so a defect across phi = 0 gets a short range."""
    t = np.sort(phi)
    gaps = np.diff(np.concatenate([t, [t[0] + 2 * np.pi]]))
    k = int(np.argmax(gaps))
    start = t[(k + 1) % t.shape[0]]
    end = t[k] + (2 * np.pi if k + 1 < t.shape[0] else 0.0)
    return [float(start - dphi / 2), float(end + dphi / 2)]

def _peak_height(phi: np.ndarray, x: np.ndarray, dev: np.ndarray, r: float, peak: tuple[float, float],
                 radius: float, sign: float) -> float:
    """Extreme of a quadratic fitted to the raw deviations within ``radius`` of ``peak``
    (unwrapped coordinates s = r dphi and x), as a magnitude."""
    # the band |dx| <= radius first: the full-size temporaries of the distance test over every
    # lateral point were the segmentation's largest allocation
    band = np.flatnonzero(np.abs(x - peak[1]) <= radius * (1 + 1e-9))
    phi, x, dev = phi[band], x[band], dev[band]
    ds = r * ((phi - peak[0] + np.pi) % (2 * np.pi) - np.pi)
    dx = x - peak[1]
    near = ds**2 + dx**2 <= radius**2
    if near.sum() < 12:
        return float(np.max(sign * dev[near])) if near.any() else float("nan")
    s, u, h = ds[near], dx[near], dev[near]
    A = np.column_stack([np.ones_like(s), s, u, s * s, s * u, u * u])
    c, *_ = np.linalg.lstsq(A, h, rcond=None)
    # stationary point of c0 + c1 s + c2 u + c3 s^2 + c4 s u + c5 u^2
    H = np.array([[2 * c[3], c[4]], [c[4], 2 * c[5]]])
    value = c[0]
    try:
        st = np.linalg.solve(H, -c[1:3])
        definite = np.all(np.linalg.eigvalsh(-sign * H) > 0)
        if definite and st @ st <= radius**2:
            value = c[0] + c[1] * st[0] + c[2] * st[1] + c[3] * st[0] ** 2 + c[4] * st[0] * st[1] + c[5] * st[1] ** 2
    except np.linalg.LinAlgError:
        pass
    return float(sign * value)


def segment_turned_reference(points_P: np.ndarray, deviation: np.ndarray, closest: np.ndarray, normal: np.ndarray,
                               usable: np.ndarray, params: IdentifyParams, spacing: float,
                               sharp_edges: np.ndarray, *, cell_mm: float | None = None,
                               ) -> tuple[list[dict], list[np.ndarray], list[dict], DeviationMap, dict]:
    """The NumPy reference of :func:`segment_turned` (same inputs and outputs), kept for the tests
    that check the native segmentation (``cvrepair::identify::segment``) against it."""
    lateral = usable & (np.abs(normal[:, 0]) < params.lateral_normal_max)
    if lateral.sum() < 10:
        raise InputError("identify: fewer than 10 scan points lie on the lateral surface of the turned CAD part; "
                         "is +x_P the part's centre line?")
    idx_lat = np.nonzero(lateral)[0]
    phi = np.arctan2(closest[idx_lat, 2], closest[idx_lat, 1]) % (2 * np.pi)
    xs = closest[idx_lat, 0]
    rc = np.hypot(closest[idx_lat, 1], closest[idx_lat, 2])
    dev = deviation[idx_lat]
    cell = params.grid_mm or cell_mm or 2.0 * spacing
    r_ref = float(np.median(rc))
    n_phi = max(8, int(np.ceil(2 * np.pi * r_ref / cell)))
    dphi = 2 * np.pi / n_phi
    x0, x1 = float(xs.min()), float(xs.max())
    n_x = max(1, int(np.ceil((x1 - x0) / cell)))
    dx = (x1 - x0) / n_x if x1 > x0 else cell
    phi_c = (np.arange(n_phi) + 0.5) * dphi
    x_c = x0 + (np.arange(n_x) + 0.5) * dx
    it = np.minimum((phi / dphi).astype(int), n_phi - 1)
    ix = np.minimum(((xs - x0) / dx).astype(int), n_x - 1)
    flat = it * n_x + ix
    count = np.bincount(flat, minlength=n_phi * n_x).reshape(n_phi, n_x).astype(float)
    sum_dev = np.bincount(flat, weights=dev, minlength=n_phi * n_x).reshape(n_phi, n_x)
    sum_r = np.bincount(flat, weights=rc, minlength=n_phi * n_x).reshape(n_phi, n_x)
    order = np.argsort(flat, kind="stable")
    starts = np.concatenate([[0], np.cumsum(np.bincount(flat, minlength=n_phi * n_x))])
    smooth, components, dilate = _smooth, _components, _dilate

    def heights(region: np.ndarray, fallback: np.ndarray) -> np.ndarray:
        return _cell_heights(np.argwhere(region), phi, xs, dev, order, starts, n_phi, n_x, phi_c, x_c, r_ref, fallback)
    has = count > 0
    mean_dev = np.where(has, sum_dev / np.maximum(count, 1), np.nan)
    radius = np.where(has, sum_r / np.maximum(count, 1), r_ref)
    wsum = smooth(count, params.smoothing_cells)
    smoothed = np.where(wsum > 1e-9, smooth(sum_dev, params.smoothing_cells) / np.maximum(wsum, 1e-12), 0.0)
    covered = wsum > 0.05 * np.median(wsum[has])
    smoothed = np.where(covered, smoothed, 0.0)
    sigma_pt = params.noise_mm or float(1.4826 * np.median(np.abs(dev - np.median(dev))))
    valid_s = smoothed[has]
    sigma_map = float(1.4826 * np.median(np.abs(valid_s - np.median(valid_s))))
    sigma_map = max(sigma_map, 1e-9)
    seed_t, grow_t = params.k_sigma * sigma_map, params.grow_k_sigma * sigma_map
    min_area = params.min_area_mm2
    if "min_area_mm2" not in params.model_fields_set:
        min_area = max(min_area, MIN_AREA_CELLS * r_ref * dphi * dx)
    occupied = count > 0
    # Per cell: points in its 3 x 3 neighbourhood, and how many of its rows (phi) and columns
    # (x) of neighbours hold any: a plane needs points spread along both.
    neigh_count = np.zeros((n_phi, n_x))
    rows_hit = np.zeros((n_phi, n_x), dtype=np.int32)
    cols_hit = np.zeros((n_phi, n_x), dtype=np.int32)
    col_any = np.zeros((3, n_phi, n_x), dtype=bool)
    for k, di in enumerate((-1, 0, 1)):
        rolled_c, rolled_o = np.roll(count, -di, axis=0), np.roll(occupied, -di, axis=0)
        row_any = np.zeros((n_phi, n_x), dtype=bool)
        for m, dj in enumerate((-1, 0, 1)):
            sh_c, sh_o = np.zeros_like(rolled_c), np.zeros_like(rolled_o)
            if dj > 0:
                sh_c[:, :-dj], sh_o[:, :-dj] = rolled_c[:, dj:], rolled_o[:, dj:]
            elif dj < 0:
                sh_c[:, -dj:], sh_o[:, -dj:] = rolled_c[:, :dj], rolled_o[:, :dj]
            else:
                sh_c, sh_o = rolled_c, rolled_o
            neigh_count += sh_c
            row_any |= sh_o
            col_any[m] |= sh_o
        rows_hit += row_any
    cols_hit = col_any.sum(axis=0)
    no_plane = (neigh_count < 4) | (rows_hit < 2) | (cols_hit < 2)
    worst_fallback = 0.0
    margin = params.sharp_edge_margin_mm or 3 * cell
    edge_tree = _native.KdTree(sharp_edges) if sharp_edges.shape[0] else None

    def near_edge_fraction(core: np.ndarray) -> float:
        # Only the core points of candidate regions are looked up: querying every lateral point
        # cost more than the rest of the segmentation together.
        if edge_tree is None or not core.any():
            return 0.0
        # A bounded search answers "within the margin" without finding the nearest sample of
        # points far from every edge, which took a k-d tree over edge rings seconds per defect.
        offsets, _, _ = edge_tree.query_radius(np.ascontiguousarray(points_P[idx_lat[core]]), margin)
        return float(np.mean(np.diff(np.asarray(offsets)) > 0))
    label = np.zeros((n_phi, n_x), dtype=np.int32)
    taken = np.zeros((n_phi, n_x), dtype=bool)
    defects, members, suppressed = [], [], []
    point_cell = flat
    for kind, sign in (("excess", 1.0), ("missing", -1.0)):
        grow = sign * smoothed > grow_t
        seed = sign * smoothed > seed_t
        for comp in components(grow):
            if not seed[comp[:, 0], comp[:, 1]].any():
                continue
            region = np.zeros_like(grow)
            region[comp[:, 0], comp[:, 1]] = True
            core_area = float(np.sum(radius[region] * dphi * dx))
            core_points = region.ravel()[point_cell]
            region = dilate(region, ~taken & ~(-sign * smoothed > grow_t), params.dilate_cells)
            in_region = region.ravel()[point_cell]
            pts_idx = idx_lat[in_region]
            r_cell = radius[region]
            fallback = np.where(has, mean_dev, smoothed)
            fit = region & ~no_plane
            h_map = np.where(region, fallback, 0.0)
            if fit.any():
                h_map[fit] = heights(fit, fallback[fit])
            h_cell = h_map[region]
            fallback_fraction = float(np.mean(no_plane[region]))
            area = float(np.sum(r_cell * dphi * dx))
            r_in, r_out = r_cell, r_cell + h_cell
            dV = (r_out**2 - r_in**2) / 2 * dphi * dx
            vol = float(np.sum(dV))
            if core_area < min_area or sign * vol <= 0 or pts_idx.shape[0] == 0:
                continue
            ti, xi = np.nonzero(region)
            m_r = (r_out**3 - r_in**3) / 3 * dphi * dx
            centroid = np.array([np.sum(x_c[xi] * dV) / vol, np.sum(np.cos(phi_c[ti]) * m_r) / vol,
                                 np.sum(np.sin(phi_c[ti]) * m_r) / vol])
            k_peak = int(np.argmax(sign * np.where(region, smoothed, -np.inf * sign)))
            pk = (phi_c[k_peak // n_x], x_c[k_peak % n_x])
            # The quadratic must see the cap of the defect only, not its flanks: the fit radius is
            # capped at 0.4 of the footprint's equivalent radius, but never below one grid cell:
            # a smaller disc around a cell centre can hold no sample at all.
            fit_r = max(min(params.peak_fit_radius_mm, 0.4 * np.sqrt(core_area / np.pi)), cell)
            height = _peak_height(phi, xs, dev, float(radius.ravel()[k_peak]), pk, fit_r, sign)
            frac_edge = near_edge_fraction(core_points)
            entry_region = {"kind": kind, "area_mm2": core_area, "max_height_mm": height, "n_points": int(pts_idx.shape[0]),
                            "centroid_mm": centroid, "near_sharp_edge_fraction": frac_edge}
            if frac_edge >= 0.5 and height < params.false_feature_max_height_mm:
                suppressed.append({**entry_region, "reason": "false feature at a sharp CAD edge (low and on the edge)"})
                continue
            if fallback_fraction > MAX_FALLBACK_FRACTION:
                raise GeometryError(
                    f"defect {len(defects) + 1} ({kind}, area {core_area:.1f} mm2): {100 * fallback_fraction:.0f} % of its "
                    f"{int(region.sum())} grid cells have too few scan points for a local surface fit (grid_mm "
                    f"{cell:.3g}, scan spacing {spacing:.3g} mm; expected at most {100 * MAX_FALLBACK_FRACTION:.0f} %); its "
                    f"volume would be a guess, so the inspection is refused: use a coarser grid_mm (--grid-mm)")
            worst_fallback = max(worst_fallback, fallback_fraction)
            taken |= region
            label[region] = len(defects) + 1
            p = points_P[pts_idx]
            peak_r = float(radius.ravel()[k_peak]) + sign * height
            defects.append({
                "id": len(defects) + 1,
                "kind": kind,
                "centroid_mm": centroid,
                "bbox_min_mm": p.min(axis=0),
                "bbox_max_mm": p.max(axis=0),
                "volume_mm3": abs(vol),
                "max_height_mm": height,
                "area_mm2": core_area,
                "integration_area_mm2": area,
                "n_points": int(pts_idx.shape[0]),
                "peak_mm": np.array([pk[1], peak_r * np.cos(pk[0]), peak_r * np.sin(pk[0])]),
                "phi_range_rad": _circular_range(phi_c[np.unique(ti)], dphi),
                "x_range_mm": [float(x_c[xi].min() - dx / 2), float(x_c[xi].max() + dx / 2)],
                "near_sharp_edge_fraction": frac_edge,
                "point_cloud": f"defect_{len(defects) + 1:02d}.ply",
            })
            members.append(pts_idx)
    grid = DeviationMap(CylGrid.of_cells(n_phi, x0, dx, n_x), count=count.astype(np.int32), deviation_mm=mean_dev,
                        smoothed_mm=smoothed, radius_mm=radius, label=label, covered=covered)
    thresholds = {
        "noise_sigma_mm": sigma_pt, "noise_source": "given" if params.noise_mm else "measured (1.4826 MAD of lateral deviations)",
        "map_sigma_mm": sigma_map, "k_sigma": params.k_sigma, "seed_threshold_mm": seed_t,
        "grow_k_sigma": params.grow_k_sigma, "grow_threshold_mm": grow_t, "min_area_mm2": min_area,
        "min_area_source": "given" if "min_area_mm2" in params.model_fields_set else f"default, at least {MIN_AREA_CELLS:g} cells",
        "plane_fit_fallback_fraction_max": worst_fallback,
        "grid_mm": cell, "grid_shape": [n_phi, n_x], "smoothing_cells": params.smoothing_cells,
        "dilate_cells": params.dilate_cells, "peak_fit_radius_mm": params.peak_fit_radius_mm,
        "sharp_edge_angle_deg": params.sharp_edge_angle_deg, "sharp_edge_margin_mm": margin,
        "false_feature_max_height_mm": params.false_feature_max_height_mm,
        "n_points_segmented": int(idx_lat.shape[0]), "n_points_not_lateral": int(usable.sum() - lateral.sum()),
    }
    return defects, members, suppressed, grid, thresholds


# --------------------------------------------------------------------------------------------
# the stage
# --------------------------------------------------------------------------------------------
