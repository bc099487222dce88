"""Independent checks of an exported tool path (numpy only, no planner code): the stock left
after sweeping the cutter's exact envelope along the part-frame passes, and the lowest radius any
point of the cutter's end reaches. Used by the test_plan_* files."""

from __future__ import annotations

import math

import numpy as np

from cvrepair_rs.grid import HeightField


def remaining_after(tp, hf: HeightField, kind: str, rc: float, step: float = 0.2) -> np.ndarray:
    """Independent sweep (numpy) of the exported part-frame path over the height field."""
    top = hf.nominal_radius_mm + hf.excess_mm
    PH, X = np.meshgrid(hf.phis(), hf.xs(), indexing="ij")
    for q in tp.passes:
        pts = np.asarray(q["points_mm"])
        for a, b in zip(pts[:-1], pts[1:]):
            n = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
            for t in np.linspace(0, 1, n + 1):
                p = a + t * (b - a)
                r_t, phi_t = math.hypot(p[1], p[2]), math.atan2(p[2], p[1])
                sel = np.abs(X[0] - p[0]) <= rc
                dphi = PH[:, sel] - phi_t
                dx = X[:, sel] - p[0]
                c, s = np.cos(dphi), np.sin(dphi)
                if kind == "flat":
                    rho = r_t / np.maximum(c, 1e-9)
                    ok = (c > 0) & (dx**2 + (rho * s) ** 2 <= rc**2)
                else:
                    cc = r_t + rc
                    disc = rc**2 - dx**2 - (cc * s) ** 2
                    ok = (c > 0) & (disc >= 0)
                    rho = cc * c - np.sqrt(np.maximum(disc, 0))
                sub = top[:, sel]
                top[:, sel] = np.where(ok, np.minimum(sub, rho), sub)
    return top - hf.nominal_radius_mm


def lowest_cutter_radius(tp, kind: str, rc: float) -> float:
    """Smallest radius reached by any point of the cutter's end (flat disc or hemisphere)
    over every pass and link sample."""
    u = np.linspace(-1, 1, 21)
    U, V = np.meshgrid(u, u)
    disc = np.stack([U.ravel(), V.ravel()], -1)
    disc = disc[np.hypot(disc[:, 0], disc[:, 1]) <= 1.0] * rc
    low = math.inf
    for q in tp.passes:
        axis = np.asarray(q["axis"])
        e1 = np.array([1.0, 0.0, 0.0])
        e2 = np.cross(axis, e1)
        pts = np.asarray(q["points_mm"])
        fine = np.concatenate([np.linspace(a, b, 8, endpoint=False) for a, b in zip(pts[:-1], pts[1:])] + [pts[-1:]])
        for p in fine:
            if kind == "flat":
                body = p + disc[:, :1] * e1 + disc[:, 1:] * e2
            else:
                centre = p - rc * axis
                lat = disc[:, :1] * e1 + disc[:, 1:] * e2
                depth = np.sqrt(np.maximum(rc**2 - np.sum(lat**2, axis=1)[:, None], 0))
                body = centre + lat + depth * axis
            low = min(low, float(np.min(np.hypot(body[:, 1], body[:, 2]))))
    return low


def clay_lump_defect_points(lump) -> np.ndarray:
    """The clay lump's points (part frame, mm) from its archive reconstructed with the true poses:
    more than 0.3 mm outside the 25 mm pipe and near the lump's simulated centre."""
    from cvrepair_rs.reconstruct import reconstruct
    from cvrepair_rs.sim import SimConfig

    tr = lump.truth
    pts = reconstruct(lump, frame="part", T_table_laser=tr["T_table_laser"], T_table_stage=tr["T_table_stage"],
                      T_stage_part0=tr["T_stage_part0"]).points
    dev = np.hypot(pts[:, 1], pts[:, 2]) - 25.0
    (x0, th0) = SimConfig.preset_config("paper").parts.lump_centre
    near = (np.abs(pts[:, 0] - x0) < 16) & (np.abs(np.arctan2(pts[:, 2], pts[:, 1]) - th0) < 0.5)
    return pts[(dev > 0.3) & near]


def blob_field(h0: float, sig: float = 5.0, x_c: float = 60.0, phi_c: float = math.pi / 2, grid: float = 0.4,
               radius: float = 25.0):
    """A Gaussian bump of height ``h0`` mm and width ``sig`` mm centred at ``(phi_c, x_c)`` on a
    cylinder of ``radius`` mm, as a ``grid.HeightField`` on a ``grid`` mm square grid (excess
    below 0.01 mm cut to 0)."""
    from cvrepair_rs.grid import HeightField

    pad = 4 * sig + 14
    dphi = grid / radius
    phis = np.arange(phi_c - pad / radius, phi_c + pad / radius, dphi)
    xs = np.arange(x_c - pad, x_c + pad, grid)
    PH, X = np.meshgrid(phis, xs, indexing="ij")
    h = h0 * np.exp(-(((PH - phi_c) * radius) ** 2 + (X - x_c) ** 2) / (2 * sig**2))
    h[h < 0.01] = 0.0
    return HeightField.from_arrays(phis[0], dphi, xs[0], grid, np.full(h.shape, radius), h)
