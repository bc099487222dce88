"""Simulated workpieces: turned parts as triangle meshes in their own frame P, with exact truth.

Every part is turned about +x_P, from x_P = 0 (chuck face) to ``length``; a surface point at
angle ``phi`` (right-handed about +x_P, 0 along +y_P) and axial position x is
``(x, r cos phi, r sin phi)``. Defects and holes are radial height fields ``r(phi, x)``
over the nominal radius R, meshed on tensor grids refined where the geometry changes, so the
mesh's faceting error stays far below the scanner's noise (numbers in docs/simulator.md).

Truth (volume, centroid, area, maximum height of each defect; marker hole centres) is computed
from the analytic height field itself, not from the mesh.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import trimesh

from cvrepair_rs.sim.config import PartsConfig

HeightField = Callable[[np.ndarray, np.ndarray], np.ndarray]


@dataclass
class Part:
    """A workpiece: ``mesh`` as manufactured (what the scanner sees, defects included) and
    ``cad`` the nominal shape written beside the archives, both in frame P, mm.

    ``lateral_faces`` marks the faces lying on the analytic cylinder r = ``radius_mm`` (the
    scanner refines those hits onto the exact surface). ``defects`` holds one dict per defect
    (kind, centroid_P, volume_mm3, max_height_mm, area_mm2); ``markers`` the hole truth.
    """

    name: str
    mesh: trimesh.Trimesh
    cad: trimesh.Trimesh
    cad_file: str
    radius_mm: float
    length_mm: float
    lateral_faces: np.ndarray | None = None
    defects: list[dict] = field(default_factory=list)
    markers: dict | None = None


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def graded_samples(lo: float, hi: float, coarse: float, fine: float, bands: list[tuple[float, float]]) -> np.ndarray:
    """Sorted samples over [lo, hi] with spacing ``fine`` inside ``bands`` and ``coarse``
    elsewhere (each piece split evenly so no gap exceeds its spacing)."""
    edges = sorted({lo, hi, *[min(max(b, lo), hi) for band in bands for b in band]})
    out = [np.array([lo])]
    for a, b in zip(edges[:-1], edges[1:]):
        if b <= a:
            continue
        mid = 0.5 * (a + b)
        inside = any(b0 <= mid <= b1 for b0, b1 in bands)
        step = fine if inside else coarse
        n = max(1, int(np.ceil((b - a) / step - 1e-9)))
        out.append(np.linspace(a, b, n + 1)[1:])
    return np.unique(np.concatenate(out))


def turned_mesh(
    radius: float,
    phis: np.ndarray,
    xs: np.ndarray,
    dr: np.ndarray | None = None,
    inner_radius: float | None = None,
) -> tuple[trimesh.Trimesh, np.ndarray]:
    """Closed, outward-oriented mesh of a turned surface ``r = radius + dr[j, k]`` sampled at
    ``phis[j]`` (periodic, in [0, 2 pi)) and ``xs[k]``, capped by discs (solid) or annuli to
    the bore ``inner_radius`` (pipe). Returns the mesh and a (F,) bool mask of outer faces."""
    n, m = len(phis), len(xs)
    r = np.full((n, m), float(radius)) if dr is None else radius + dr
    c, s = np.cos(phis)[:, None], np.sin(phis)[:, None]
    outer = np.stack([np.broadcast_to(xs[None, :], (n, m)), r * c, r * s], axis=-1).reshape(-1, 3)
    idx = np.arange(n * m).reshape(n, m)
    a, b = idx[:, :-1], np.roll(idx, -1, axis=0)[:, :-1]
    cc, d = np.roll(idx, -1, axis=0)[:, 1:], idx[:, 1:]
    faces = [np.stack([a, b, cc], -1).reshape(-1, 3), np.stack([a, cc, d], -1).reshape(-1, 3)]
    n_outer = sum(len(f) for f in faces)
    verts = [outer]
    o0, oL = idx[:, 0], idx[:, -1]
    o0n, oLn = np.roll(o0, -1), np.roll(oL, -1)
    base = n * m
    if inner_radius is None:
        centres = np.array([[xs[0], 0.0, 0.0], [xs[-1], 0.0, 0.0]])
        verts.append(centres)
        c0, cL = np.full(n, base), np.full(n, base + 1)
        faces += [np.stack([c0, o0n, o0], -1), np.stack([cL, oL, oLn], -1)]
    else:
        ring = np.stack([np.zeros(n), inner_radius * np.cos(phis), inner_radius * np.sin(phis)], -1)
        verts += [ring + [xs[0], 0, 0], ring + [xs[-1], 0, 0]]
        i0, iL = base + np.arange(n), base + n + np.arange(n)
        i0n, iLn = np.roll(i0, -1), np.roll(iL, -1)
        # bore: inward-facing (reverse winding of an outer surface)
        faces += [np.stack([i0, iLn, i0n], -1), np.stack([i0, iL, iLn], -1)]
        # end annuli: -x at x = xs[0], +x at x = xs[-1]
        faces += [np.stack([o0, i0n, o0n], -1), np.stack([o0, i0, i0n], -1)]
        faces += [np.stack([oL, oLn, iLn], -1), np.stack([oL, iLn, iL], -1)]
    F = np.concatenate(faces).astype(np.int64)
    mesh = trimesh.Trimesh(np.concatenate(verts), F, process=False)
    lateral = np.zeros(len(F), dtype=bool)
    lateral[:n_outer] = True
    return mesh, lateral


def _bump(phi: np.ndarray, x: np.ndarray, R: float, centre: tuple[float, float], semi: tuple[float, float]) -> np.ndarray:
    """(1 - q)^2 on the unwrapped surface, q = ((x-x0)/a)^2 + ((R dphi)/b)^2 < 1: a smooth
    (C1) blob of unit height and elliptic footprint."""
    x0, phi0 = centre
    a, b = semi
    q = ((x - x0) / a) ** 2 + ((R * _wrap(phi - phi0)) / b) ** 2
    return np.where(q < 1.0, (1.0 - np.minimum(q, 1.0)) ** 2, 0.0)


def _defect_truth(kind: str, R: float, h: HeightField, centre: tuple[float, float], semi: tuple[float, float], peak: float) -> dict:
    """Integrate the radial height field h (mm, + outward) over its footprint on a fine grid.

    The region between the nominal radius R and R + h has volume dV = |((R+h)^2 - R^2) / 2|
    dphi dx; the centroid integrates the cylindrical volume element. The volume also has the
    closed form pi a b (H/3 +- H^2/(10 R)) for the (1-q)^2 blob, used by the tests as a check.
    """
    a, b = semi
    x0, phi0 = centre
    n = 1601
    xs = np.linspace(x0 - a, x0 + a, n)
    dphi = b / R
    phis_ = np.linspace(phi0 - dphi, phi0 + dphi, n)
    PH, X = np.meshgrid(phis_, xs, indexing="ij")
    H = h(PH, X)
    r_in, r_out = np.minimum(R, R + H), np.maximum(R, R + H)
    w = np.full(n, 1.0)
    w[0] = w[-1] = 0.5
    W = np.outer(w, w) * (xs[1] - xs[0]) * (phis_[1] - phis_[0])  # trapezoid weights
    dV = (r_out**2 - r_in**2) / 2.0 * W
    V = dV.sum()
    m_r = (r_out**3 - r_in**3) / 3.0 * W  # integral of r * r dr
    cx = (X * dV).sum() / V
    cy = (np.cos(PH) * m_r).sum() / V
    cz = (np.sin(PH) * m_r).sum() / V
    return {
        "kind": kind,
        "centroid_P": np.array([cx, cy, cz]),
        "volume_mm3": float(V),
        "max_height_mm": float(peak),
        "area_mm2": float(np.pi * a * b),
        "volume_closed_form_mm3": float(np.pi * a * b * (peak / 3 + (1 if kind == "excess" else -1) * peak**2 / (10 * R))),
        "centre_x_phi": (float(x0), float(phi0)),
        "semi_axes_mm": (float(a), float(b)),
    }


def standard_cylinder(cfg: PartsConfig) -> Part:
    """The calibration standard: a solid cylinder r = ``radius_mm``, faceting error
    R (1 - cos(pi / n)) (1.2e-4 mm for r = 25 and n = 1024); scanner hits on its lateral faces
    are refined onto the exact cylinder.

    With ``standard_chamfer_mm`` = (a, c) > 0 its free end carries a conical chamfer from
    (x_P = length - a, r = R) to (length, R - c): the axial datum a longitudinal scan locates
    (the CAD has it too; only the cylindrical faces are refined onto the exact cylinder)."""
    n = cfg.cylinder_sections
    phis = np.arange(n) * (2 * np.pi / n)
    a, c = cfg.standard_chamfer_mm
    if a <= 0:
        mesh, lateral = turned_mesh(cfg.radius_mm, phis, np.array([0.0, cfg.length_mm]))
    else:
        xs = np.array([0.0, cfg.length_mm - a, cfg.length_mm])
        dr = np.zeros((n, 3))
        dr[:, 2] = -c
        mesh, outer = turned_mesh(cfg.radius_mm, phis, xs, dr)
        # outer faces come as two triangles per (phi, x-interval) cell, x-interval fastest:
        # interval 0 is the cylinder, interval 1 the cone
        lateral = np.zeros_like(outer)
        cell_interval = np.tile(np.arange(2), 2 * n)
        lateral[:outer.sum()] = cell_interval == 0
    return Part("standard_cylinder", mesh, mesh, "standard_cylinder.stl", cfg.radius_mm, cfg.length_mm, lateral_faces=lateral)


def _defect_part(cfg: PartsConfig, name: str, cad_file: str, kind: str, centre, semi, peak, inner) -> Part:
    R, L = cfg.radius_mm, cfg.length_mm
    sign = 1.0 if kind == "excess" else -1.0

    def h(phi: np.ndarray, x: np.ndarray) -> np.ndarray:
        return sign * peak * _bump(phi, x, R, centre, semi)

    x0, phi0 = centre
    a, b = semi
    coarse_phi = 0.5 / R
    phi_band = (phi0 - 1.05 * b / R, phi0 + 1.05 * b / R)
    bands = [(t % (2 * np.pi), t % (2 * np.pi) + (phi_band[1] - phi_band[0])) for t in [phi_band[0]]]
    phis = graded_samples(0.0, 2 * np.pi, coarse_phi, cfg.grid_mm / R, bands + [(bands[0][0] - 2 * np.pi, bands[0][1] - 2 * np.pi)])
    phis = phis[phis < 2 * np.pi - 1e-12]
    xs = graded_samples(0.0, L, 2.0, cfg.grid_mm, [(x0 - 1.05 * a, x0 + 1.05 * a)])
    PH, X = np.meshgrid(phis, xs, indexing="ij")
    mesh, lateral = turned_mesh(R, phis, xs, h(PH, X), inner_radius=inner)
    cad, _ = turned_mesh(R, phis, xs, None, inner_radius=inner)
    truth = _defect_truth(kind, R, h, centre, semi, peak)
    return Part(name, mesh, cad, cad_file, R, L, lateral_faces=None, defects=[truth])


def clay_lump_pipe(cfg: PartsConfig) -> Part:
    """A pipe (bore ``pipe_inner_radius_mm``) with the paper's clay lump: a smooth blob of
    height ``lump_height_mm`` and elliptic footprint; the CAD is the plain pipe."""
    return _defect_part(cfg, "pipe", "pipe.stl", "excess", cfg.lump_centre, cfg.lump_semi_axes_mm,
                        cfg.lump_height_mm, cfg.pipe_inner_radius_mm)


def dent_part(cfg: PartsConfig) -> Part:
    """A solid shaft with a worn patch (missing material) of depth ``dent_depth_mm``."""
    return _defect_part(cfg, "dent_part", "dent_part.stl", "missing", cfg.dent_centre, cfg.dent_semi_axes_mm,
                        cfg.dent_depth_mm, None)


#: Marker hole layout: 4 axial rows x 4 angles, (x mm, phi rad).
def marker_layout(cfg: PartsConfig) -> np.ndarray:
    """(16, 2) hole positions (x mm, phi rad) in P: rows at 20/40/60/80 % of the length,
    at phi 0.2 + k pi/2, staggered per row by nothing (a tensor grid keeps the mesh small)."""
    L = cfg.length_mm
    rows = np.array([0.2, 0.4, 0.6, 0.8]) * L
    angles = 0.2 + np.arange(4) * np.pi / 2
    return np.array([(x, t) for x in rows for t in angles])


def marker_part(cfg: PartsConfig) -> Part:
    """The eye-to-hand marker part: a solid shaft with 16 flat-bottomed radial holes
    (``hole_diameter_mm``, ``hole_depth_mm`` below the surface at the hole axis).

    A surface point (phi, x) lies in hole i when (x - x_i)^2 + R^2 sin^2(phi - phi_i) <
    (d/2)^2 (distance to the hole axis); the floor is the plane at R - depth along the hole axis,
    r = (R - depth) / cos(phi - phi_i). The CAD includes the holes (they are nominal)."""
    R, L = cfg.radius_mm, cfg.length_mm
    rad = cfg.hole_diameter_mm / 2
    layout = marker_layout(cfg)
    margin = rad + 0.6

    def h(phi: np.ndarray, x: np.ndarray) -> np.ndarray:
        out = np.zeros(np.broadcast(phi, x).shape)
        for x0, t0 in layout:
            dphi = _wrap(phi - t0)
            inside = ((x - x0) ** 2 + (R * np.sin(dphi)) ** 2 < rad**2) & (np.cos(dphi) > 0)
            floor = (R - cfg.hole_depth_mm) / np.cos(np.where(inside, dphi, 0.0)) - R
            out = np.where(inside, floor, out)
        return out

    phi_bands = []
    for t0 in np.unique(layout[:, 1]):
        w = np.arcsin(min(1.0, margin / R))
        phi_bands.append((t0 - w, t0 + w))
    phis = graded_samples(0.0, 2 * np.pi, 0.5 / R, cfg.hole_grid_mm / R, phi_bands)
    phis = phis[phis < 2 * np.pi - 1e-12]
    xs = graded_samples(0.0, L, 2.0, cfg.hole_grid_mm, [(x0 - margin, x0 + margin) for x0 in np.unique(layout[:, 0])])
    PH, X = np.meshgrid(phis, xs, indexing="ij")
    mesh, _ = turned_mesh(R, phis, xs, h(PH, X))
    x0, t0 = layout[:, 0], layout[:, 1]
    centres = np.stack([x0, R * np.cos(t0), R * np.sin(t0)], -1)
    axes = np.stack([np.zeros_like(t0), np.cos(t0), np.sin(t0)], -1)
    markers = {"centres_P": centres, "axes_P": axes, "diameter_mm": cfg.hole_diameter_mm, "depth_mm": cfg.hole_depth_mm,
               "layout": layout}
    return Part("marker_part", mesh, mesh, "marker_part.stl", R, L, lateral_faces=None, markers=markers)


#: Stepped shaft: (x_start mm, radial step mm) of each axial section, up to the length.
STEPS: tuple[tuple[float, float], ...] = ((0.0, 0.0), (20.0, -2.0), (35.0, 0.0), (50.0, -3.0), (62.0, 0.0), (75.0, 1.5))


def stepped_shaft(cfg: PartsConfig) -> Part:
    """A shaft with two grooves (2 and 3 mm deep) and a 1.5 mm shoulder: sharp radial steps in
    every longitudinal profile, where the scanner produces mixed pixels (filter tests). The
    step walls are radial planes (0.002 mm wide on the mesh)."""
    R, L = cfg.radius_mm, cfg.length_mm
    starts = np.array([a for a, _ in STEPS] + [L])
    heights = np.array([h for _, h in STEPS])
    xs = np.unique(np.concatenate([np.linspace(0.0, L, int(L / 2) + 1)] + [[a - 1e-3, a + 1e-3] for a in starts[1:-1]]))
    phis = np.arange(int(np.ceil(2 * np.pi * R / 0.5))) * (2 * np.pi / int(np.ceil(2 * np.pi * R / 0.5)))
    section = np.clip(np.searchsorted(starts, xs, side="right") - 1, 0, len(heights) - 1)
    dr = np.broadcast_to(heights[section][None, :], (len(phis), len(xs)))
    mesh, _ = turned_mesh(R, phis, xs, np.ascontiguousarray(dr))
    return Part("stepped_shaft", mesh, mesh, "stepped_shaft.stl", R, L)


PART_BUILDERS: dict[str, Callable[[PartsConfig], Part]] = {
    "standard_cylinder": standard_cylinder,
    "pipe": clay_lump_pipe,
    "dent_part": dent_part,
    "marker_part": marker_part,
    "stepped_shaft": stepped_shaft,
}
