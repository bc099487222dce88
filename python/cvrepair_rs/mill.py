"""Simulated robotic milling: the robot follows a robot-frame path with its true errors and its
compliance, and the stock (a :class:`~cvrepair_rs._native.Stock`) loses what the cutter
really sweeps.

Frames and units follow CONVENTIONS: mm, rad, ``T_a_b`` maps b to a; R robot, T table, S stage,
P part. The chain from a commanded robot-frame tool tip ``p_R`` at stage angle theta to where it
really is on the part is the TRUE one, not the one the planner estimated:

    p_P = inv(T_stage_part0) @ Rx(-theta) @ inv(T_table_stage) @ inv(T_robot_table) @ p_R

so any error of the eye-to-hand calibration or of the stage calibration shows up in the cut,
as it would on the real cell.

Compliance model (see docs/repair_loop.md for the derivation)
-------------------------------------------------------------
A milling cut is described by its chip section: axial depth ``a_p`` (along the tool axis) and
radial engagement ``a_e`` (across the feed), both measured on the stock by
``Stock.engagement``. With feed per tooth ``f_z``, ``z`` flutes and diameter ``D = 2R``:

- engagement angle ``phi_e = arccos(1 - 2 a_e / D)`` (a_e <= D) and mean chip thickness
  ``h_m = f_z (1 - cos phi_e) / phi_e``;
- specific cutting pressure (Kienzle) ``k_c = k_c11 * h_m**(-m_c)``, N/mm^2 (h_m in mm);
- mean tangential force ``F_t = k_c * MRR / v_c = k_c a_p a_e f_z z / (pi D)`` (the spindle speed
  cancels), N; axial and lateral (normal to feed) forces ``F_a = K_a F_t``, ``F_l = K_l F_t``;
- a static TCP stiffness per direction (``k_axial``, ``k_lateral``, N/mm) gives the deflection
  ``delta_a = F_a / k_axial`` (the tool backs off along its axis) and
  ``delta_l = s F_l / k_lateral`` (away from the material, ``s`` in [0, 1] the share of the chip
  on one side of the tool axis: 1 for a cut at an edge, 0 for a centred slot);
- the force depends on the chip actually cut, so the achieved cut is the static equilibrium
  ``a_p = a_p0 - delta_a(a_p, a_e)``, ``a_e = a_e0 - delta_l(a_p, a_e)``. For fixed ``a_e`` the
  first equation is linear in ``a_p``; the remaining scalar equation in ``a_e`` is monotone and
  solved by bisection.

Defaults reproduce the paper's one-line cut: commanded 6.35 mm wide (the cutter radius, at the
edge of the defect) by 5 mm deep with a 12.7 mm flat end mill, achieved 5.56 x 3.48 mm. With one
measured cut only the ratio of cutting pressure to stiffness is identifiable, so the material
constants are set to values typical of a soft engineering plastic and the two stiffnesses are
derived from the paper's achieved cut by :func:`derive_stiffness` (not fitted by hand).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from cvrepair_rs import _native
from cvrepair_rs.errors import InputError
from cvrepair_rs.frames import Rx

#: The paper's one-line cut (Sec. IV): cutter radius, commanded width and depth, achieved ones.
PAPER_CUTTER_RADIUS_MM = 6.35
PAPER_DESIGNED_WIDTH_MM = 6.35
PAPER_DESIGNED_DEPTH_MM = 5.0
PAPER_ACHIEVED_WIDTH_MM = 5.56
PAPER_ACHIEVED_DEPTH_MM = 3.48

# Material and process constants behind the defaults (see the module docstring).
_KC11 = 400.0  # N/mm^2 at h = 1 mm: a soft engineering plastic / stiff clay
_MC = 0.25  # Kienzle exponent
_FZ = 0.1  # mm per tooth
_FLUTES = 2
_KA = 0.6  # axial / tangential force ratio
_KL = 0.5  # lateral / tangential force ratio


def mean_chip_thickness(a_e_mm: float, radius_mm: float, feed_per_tooth_mm: float) -> float:
    """Mean uncut chip thickness h_m (mm) over the engagement arc of a side cut of radial
    engagement ``a_e_mm`` with a cutter of ``radius_mm``: ``f_z (1 - cos phi_e) / phi_e`` with
    ``phi_e = arccos(1 - a_e / R)``; a_e is clipped to [0, 2R]."""
    d = 2.0 * radius_mm
    a_e = min(max(a_e_mm, 0.0), d)
    if a_e <= 0.0:
        return 0.0
    phi = math.acos(1.0 - 2.0 * a_e / d)
    return feed_per_tooth_mm * (1.0 - math.cos(phi)) / phi


def specific_cutting_pressure(h_m_mm: float, kc11_n_mm2: float, mc: float) -> float:
    """Kienzle's specific cutting pressure k_c = k_c11 h_m^(-m_c), N/mm^2 (h_m in mm, floored at
    1 um so an infinitesimal chip does not give an infinite pressure)."""
    return kc11_n_mm2 * max(h_m_mm, 1e-3) ** (-mc)


class MillParams(BaseModel):
    """The simulated milling robot: cutting-force model, static TCP stiffness and the sweep
    resolution. Lengths mm, forces N, stiffness N/mm."""

    model_config = ConfigDict(extra="forbid")

    compliance: bool = Field(True, description="apply the deflection model (False: rigid robot)")
    kc11_n_mm2: float = Field(_KC11, gt=0, description="Kienzle specific cutting pressure at h = 1 mm, N/mm^2")
    mc: float = Field(_MC, ge=0, lt=1, description="Kienzle exponent m_c")
    feed_per_tooth_mm: float = Field(_FZ, gt=0, le=2, description="chip load f_z used when the path gives no feed/spindle")
    flutes: int = Field(_FLUTES, ge=1, le=12, description="number of flutes z")
    axial_force_ratio: float = Field(_KA, ge=0, description="F_axial / F_tangential")
    lateral_force_ratio: float = Field(_KL, ge=0, description="F_lateral / F_tangential")
    stiffness_axial_n_mm: float = Field(0.0, ge=0, description="TCP stiffness along the tool axis, N/mm (0: derive from the paper's cut)")
    stiffness_lateral_n_mm: float = Field(0.0, ge=0, description="TCP stiffness normal to axis and feed, N/mm (0: derive from the paper's cut)")
    segment_length_mm: float = Field(2.0, gt=0, le=50, description="moves are split into segments this long; the deflection is solved per segment")
    sweep_tolerance_mm: float = Field(0.02, gt=0, le=0.1, description="bound on the over-cut of ramps/turns in the swept volume (never below the move's lowest tip)")

    @model_validator(mode="after")
    def _derive_missing_stiffness(self) -> MillParams:
        if self.stiffness_axial_n_mm == 0.0 or self.stiffness_lateral_n_mm == 0.0:
            k_ax, k_lat = derive_stiffness(self)
            if self.stiffness_axial_n_mm == 0.0:
                object.__setattr__(self, "stiffness_axial_n_mm", k_ax)
            if self.stiffness_lateral_n_mm == 0.0:
                object.__setattr__(self, "stiffness_lateral_n_mm", k_lat)
        return self


def tangential_force(a_p_mm: float, a_e_mm: float, radius_mm: float, p: MillParams,
                     feed_per_tooth_mm: float | None = None) -> float:
    """Mean tangential cutting force F_t (N) for a chip section a_p x a_e (mm) with a cutter of
    ``radius_mm``: ``k_c(h_m) a_p a_e f_z z / (pi D)``."""
    fz = p.feed_per_tooth_mm if feed_per_tooth_mm is None else feed_per_tooth_mm
    if a_p_mm <= 0.0 or a_e_mm <= 0.0:
        return 0.0
    h_m = mean_chip_thickness(a_e_mm, radius_mm, fz)
    kc = specific_cutting_pressure(h_m, p.kc11_n_mm2, p.mc)
    return kc * a_p_mm * a_e_mm * fz * p.flutes / (math.pi * 2.0 * radius_mm)


#: Surface radius of the synthetic reproduction of the paper's cut (25 mm pipe + 10 mm block).
PAPER_BLOCK_RADIUS_MM = 35.0


def edge_cut_mean_depth(a_p_mm: float, a_e_mm: float, surface_radius_mm: float) -> float:
    """Mean radial chip depth (mm) of a flat end mill with a radial axis whose tip is ``a_p``
    below a cylindrical surface of radius ``rho``, engaging ``a_e`` on one side of its axis: the
    chip between the surface and the flat bottom (at radius ``t / cos(phi)`` on the ray at phi,
    ``t = rho - a_p``) over ``phi in [0, asin(a_e / rho)]``, divided by ``a_e``:
    ``(rho^2 phi_w - t^2 tan(phi_w)) / (2 a_e)``. Tends to a_p on a flat surface."""
    rho, t = surface_radius_mm, surface_radius_mm - a_p_mm
    phi_w = math.asin(min(a_e_mm / rho, 1.0))
    return (rho * rho * phi_w - t * t * math.tan(phi_w)) / (2.0 * a_e_mm)


def derive_stiffness(p: MillParams) -> tuple[float, float]:
    """The TCP stiffnesses (axial, lateral; N/mm) that make the paper's one-line cut come out as
    measured, with the material constants of ``p``: at the achieved chip (3.48 mm deep at the
    tool centre, 5.56 mm wide, on the reproduction's 35 mm surface, whose mean chip depth is
    :func:`edge_cut_mean_depth`) the force is F_t, and ``k = K F_t / (commanded - achieved)``
    per direction (the edge cut has its whole chip on one side, s = 1)."""
    mean_depth = edge_cut_mean_depth(PAPER_ACHIEVED_DEPTH_MM, PAPER_ACHIEVED_WIDTH_MM, PAPER_BLOCK_RADIUS_MM)
    f_t = tangential_force(mean_depth, PAPER_ACHIEVED_WIDTH_MM, PAPER_CUTTER_RADIUS_MM, p)
    k_ax = p.axial_force_ratio * f_t / (PAPER_DESIGNED_DEPTH_MM - PAPER_ACHIEVED_DEPTH_MM)
    k_lat = p.lateral_force_ratio * f_t / (PAPER_DESIGNED_WIDTH_MM - PAPER_ACHIEVED_WIDTH_MM)
    return float(f"{k_ax:.6g}"), float(f"{k_lat:.6g}")


@dataclass(frozen=True)
class Equilibrium:
    """Achieved chip and forces of one cut at static equilibrium (mm, N)."""

    a_p_mm: float
    a_e_mm: float
    force_tangential_n: float
    deflection_axial_mm: float
    deflection_lateral_mm: float


def solve_equilibrium(a_p0_mm: float, a_e0_mm: float, one_sidedness: float, radius_mm: float,
                      p: MillParams, feed_per_tooth_mm: float | None = None) -> Equilibrium:
    """Achieved depth and width of a commanded chip ``a_p0 x a_e0`` (mm) under the static
    deflection the cutting force causes; ``one_sidedness`` in [0, 1] scales the lateral
    deflection (1: the chip is all on one side of the tool axis). See the module docstring."""
    if not p.compliance or a_p0_mm <= 0.0 or a_e0_mm <= 0.0:
        f = tangential_force(a_p0_mm, a_e0_mm, radius_mm, p, feed_per_tooth_mm)
        return Equilibrium(max(a_p0_mm, 0.0), max(a_e0_mm, 0.0), f, 0.0, 0.0)
    s = min(max(one_sidedness, 0.0), 1.0)
    alpha = p.axial_force_ratio / p.stiffness_axial_n_mm
    beta = p.lateral_force_ratio * s / p.stiffness_lateral_n_mm

    def per_depth(a_e: float) -> float:  # F_t / a_p at width a_e
        return tangential_force(1.0, a_e, radius_mm, p, feed_per_tooth_mm)

    def depth_at(a_e: float) -> float:  # a_p = a_p0 - alpha a_p g(a_e), linear in a_p
        return a_p0_mm / (1.0 + alpha * per_depth(a_e))

    # h(a_e) = a_e + beta a_p(a_e) g(a_e) - a_e0 is increasing; h(0) <= 0 <= h(a_e0).
    lo, hi = 0.0, a_e0_mm
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if mid + beta * depth_at(mid) * per_depth(mid) > a_e0_mm:
            hi = mid
        else:
            lo = mid
    a_e = 0.5 * (lo + hi)
    a_p = depth_at(a_e)
    f_t = a_p * per_depth(a_e)
    return Equilibrium(a_p, a_e, f_t, a_p0_mm - a_p, a_e0_mm - a_e)


@dataclass
class RobotPass:
    """One pass as the robot is commanded: tool-tip points and tool axes (+z_F, holder -> tip)
    in the robot frame R (mm), at stage angle ``theta_rad``. ``feed_mm_min`` per point and
    ``spindle_rpm`` give the chip load when known."""

    points_R: np.ndarray
    axes_R: np.ndarray
    theta_rad: float
    layer: int = 0
    line: int = 0
    feed_mm_min: np.ndarray | None = None
    spindle_rpm: float | None = None
    cutting: bool = True


@dataclass(frozen=True)
class MachineTruth:
    """The cell's TRUE transforms (from the simulator), which the robot really moves through."""

    T_robot_table: np.ndarray
    T_table_stage: np.ndarray
    T_stage_part0: np.ndarray

    def T_part_robot(self, theta_rad: float) -> np.ndarray:
        """Where a robot-frame point really is on the part at stage angle theta."""
        T_robot_part = self.T_robot_table @ self.T_table_stage @ Rx(theta_rad) @ self.T_stage_part0
        return np.linalg.inv(T_robot_part)


@dataclass
class PassRecord:
    """What one pass did: per segment the commanded and achieved chip, forces and deflections,
    the true part-frame tip path, and the volume removed."""

    layer: int
    line: int
    theta_rad: float
    start_P: np.ndarray  # (n, 3) true commanded segment starts in the part frame
    end_P: np.ndarray
    axis_P: np.ndarray
    depth_cmd_mm: np.ndarray  # (n,) mean commanded chip depth per segment
    width_cmd_mm: np.ndarray
    depth_mm: np.ndarray  # achieved
    width_mm: np.ndarray
    force_n: np.ndarray
    deflection_axial_mm: np.ndarray
    deflection_lateral_mm: np.ndarray
    removed_mm3: float = 0.0


@dataclass
class MillResult:
    """Every pass's record and totals."""

    passes: list[PassRecord] = field(default_factory=list)

    @property
    def removed_mm3(self) -> float:
        """Total volume removed, mm^3."""
        return float(sum(p.removed_mm3 for p in self.passes))

    @property
    def max_force_n(self) -> float:
        """Largest mean tangential force of any segment, N."""
        vals = [float(p.force_n.max()) for p in self.passes if p.force_n.size]
        return max(vals) if vals else 0.0


def _segments(points: np.ndarray, axes: np.ndarray, seg_len: float, chord_tol: float = 0.01
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Re-segment a polyline (and its axes) into pieces about ``seg_len`` long: consecutive
    points are merged while the piece stays within ``seg_len`` and every skipped point lies
    within ``chord_tol`` of the chord (so arcs keep their shape), and long pieces are split."""
    pts = np.asarray(points, dtype=np.float64)
    keep = [0]
    i, n = 0, len(pts)
    while i < n - 1:
        j = i + 1
        while j + 1 < n:
            cand = j + 1
            chord = pts[cand] - pts[i]
            length = float(np.linalg.norm(chord))
            if length > seg_len:
                break
            mid = pts[i + 1:cand]
            u = chord / max(length, 1e-12)
            off = (mid - pts[i]) - np.outer((mid - pts[i]) @ u, u)
            if np.any(np.einsum("ij,ij->i", off, off) > chord_tol * chord_tol):
                break
            j = cand
        keep.append(j)
        i = j
    pts, axs = pts[keep], np.asarray(axes, dtype=np.float64)[keep]
    starts, ends, ax = [], [], []
    for k in range(len(pts) - 1):
        a, b = pts[k], pts[k + 1]
        m = max(1, int(math.ceil(np.linalg.norm(b - a) / seg_len)))
        t = np.linspace(0.0, 1.0, m + 1)[:, None]
        seg = a + t * (b - a)
        aa = axs[k] + t * (axs[k + 1] - axs[k])
        aa /= np.linalg.norm(aa, axis=1, keepdims=True)
        starts.append(seg[:-1])
        ends.append(seg[1:])
        ax.append(0.5 * (aa[:-1] + aa[1:]))
    if not starts:
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3))
    s, e, a = np.vstack(starts), np.vstack(ends), np.vstack(ax)
    return s, e, a / np.linalg.norm(a, axis=1, keepdims=True)


#: Rows per block of the stock's block maxima (:func:`_block_max`).
_AIR_BLOCK_ROWS = 16


def _block_max(radii: np.ndarray) -> np.ndarray:
    """Largest radius (mm) of each block of :data:`_AIR_BLOCK_ROWS` phi rows, per x column:
    shape (ceil(n_phi / B), n_x)."""
    n_t, n_x = radii.shape
    nb = -(-n_t // _AIR_BLOCK_ROWS)
    pad = np.full((nb * _AIR_BLOCK_ROWS, n_x), -np.inf)
    pad[:n_t] = radii
    return pad.reshape(nb, _AIR_BLOCK_ROWS, n_x).max(axis=1)


def _clear_of_stock(start: np.ndarray, end: np.ndarray, axis: np.ndarray, cutter: _native.Cutter,
                    block_max: np.ndarray, n_phi: int, x_min: float, dx: float, margin_mm: float) -> bool:
    """True when the tool swept from tip ``start`` to ``end`` (part frame, mm; unit ``axis``
    +z_F) provably touches no ray of a stock whose radii are bounded by ``block_max``
    (:func:`_block_max` of radii at least as large as the stock's), so
    :meth:`Stock.engagement` would report no chip.

    The body (a ball end mill lies inside the flat one of length ``L' = max(L, 2R)``) is within
    ``{tip(t) + h a_up + q : t in [0, 1], h in [0, L'], q normal to the axis, |q| <= R}``. For
    the unit vector n normal to +x_P through the move's midpoint, ``p . n <= |p_yz|`` (the
    point's radius), and the smallest ``p . n`` over that set is ``min(start . n, end . n) +
    min(0, L' a_up . n) - R |n - (n . a_up) a_up|``. When that exceeds every radius of the rays
    the body's bounding box spans (rows by angle, columns by x, one ray of slack each way) by
    ``margin_mm`` (the sweep's over-cut allowance), no ray meets the body below its surface."""
    ryz = math.hypot(float(start[1] + end[1]), float(start[2] + end[2]))
    if ryz < 1e-9:
        return False
    n = np.array([0.0, (start[1] + end[1]) / ryz, (start[2] + end[2]) / ryz])
    a_up = -axis
    length = max(cutter.length_mm, 2.0 * cutter.radius_mm)
    an = float(a_up @ n)
    lower = (min(float(start @ n), float(end @ n)) + min(0.0, length * an)
             - cutter.radius_mm * math.sqrt(max(1.0 - an * an, 0.0)))
    # Bounding box of the body: per coordinate, tips +- the disc's reach +- the axis' reach.
    lo, hi = np.empty(3), np.empty(3)
    for c in range(3):
        side = cutter.radius_mm * math.sqrt(max(1.0 - float(a_up[c]) ** 2, 0.0))
        lo[c] = min(float(start[c]), float(end[c])) + min(0.0, length * float(a_up[c])) - side
        hi[c] = max(float(start[c]), float(end[c])) + max(0.0, length * float(a_up[c])) + side
    nb, n_x = block_max.shape
    c0 = int(math.floor((lo[0] - x_min) / dx)) - 1
    c1 = int(math.ceil((hi[0] - x_min) / dx)) + 1
    if c1 < 0 or c0 > n_x - 1:
        return True
    cols = slice(max(c0, 0), min(c1, n_x - 1) + 1)
    if lo[1] <= 0.0 <= hi[1] and lo[2] <= 0.0 <= hi[2]:
        blocks = np.arange(nb)
    else:
        ang = np.arctan2([lo[2], lo[2], hi[2], hi[2]], [lo[1], hi[1], lo[1], hi[1]])
        centre = math.atan2(float(n[2]), float(n[1]))
        rel = (ang - centre + math.pi) % (2 * math.pi) - math.pi
        d_phi = 2 * math.pi / n_phi
        j0 = int(math.floor((centre + rel.min()) / d_phi)) - 1
        j1 = int(math.ceil((centre + rel.max()) / d_phi)) + 1
        if j1 - j0 + 1 >= n_phi:
            blocks = np.arange(nb)
        else:
            rows = np.arange(j0, j1 + 1) % n_phi
            blocks = np.unique(rows // _AIR_BLOCK_ROWS)
    r_max = float(block_max[blocks, cols].max()) if blocks.size == 1 else float(block_max[blocks][:, cols].max())
    return lower > r_max + margin_mm


def _check_pass(k: int, ps: RobotPass) -> None:
    for name in ("points_R", "axes_R"):
        arr = np.asarray(getattr(ps, name))
        if arr.ndim != 2 or arr.shape[1] != 3 or len(arr) < 2 or not np.all(np.isfinite(arr)):
            raise InputError(f"pass {k}: {name} must be a finite (N >= 2, 3) array in mm, got shape {arr.shape}")
    if len(ps.points_R) != len(ps.axes_R):
        raise InputError(f"pass {k}: points_R and axes_R differ in length ({len(ps.points_R)} vs {len(ps.axes_R)})")
    if not np.isfinite(ps.theta_rad):
        raise InputError(f"pass {k}: theta_rad = {ps.theta_rad} is not finite")


def execute(passes: list[RobotPass], stock: _native.Stock, cutter: _native.Cutter,
            truth: MachineTruth, params: MillParams | None = None, *, skip_air: bool = True) -> MillResult:
    """Mill ``passes`` (robot frame) into ``stock`` (part frame) in place.

    Each pass's points go through the TRUE chain of ``truth`` to the part frame, are split into
    segments of ``segment_length_mm``, and each segment is cut in order where the tool really
    is: its chip is measured on the current stock (``Stock.engagement``), the compliance
    model gives the static deflection, and the deflected segment is what is removed. Non-cutting passes (``cutting``
    False, e.g. rapid moves) are skipped.

    With ``skip_air`` (the default) a segment whose tool provably clears the stock
    (:func:`_clear_of_stock` against the stock's block maxima, taken once per call: cuts only lower
    radii) is not sent to ``engagement``: it would report no chip, and the segment would
    remove nothing and leave no deflection. The result is the same as with ``skip_air=False``
    (tests/test_demo_fast.py); on the demo's passes most segments are such air moves (lead-in and
    lead-out over finished surface).
    """
    p = params or MillParams()
    result = MillResult()
    radius = cutter.radius_mm
    block_max = _block_max(stock.radii) if skip_air else None
    n_phi = stock.n_phi
    x_min, dx = stock.x_range[0], stock.dx
    # Each segment keeps one tool axis, so its swept volume is exact up to the ramp pieces'
    # micrometre over-cut (docs/repair_loop.md): keep twice that clear.
    margin = 2e-3
    for k, ps in enumerate(passes):
        _check_pass(k, ps)
        if not ps.cutting:
            continue
        T = truth.T_part_robot(ps.theta_rad)
        pts = np.asarray(ps.points_R, dtype=np.float64) @ T[:3, :3].T + T[:3, 3]
        axs = np.asarray(ps.axes_R, dtype=np.float64) @ T[:3, :3].T
        norms = np.linalg.norm(axs, axis=1, keepdims=True)
        if np.any(norms < 1e-9):
            raise InputError(f"pass {k}: a tool axis has zero length")
        axs = axs / norms
        fz = p.feed_per_tooth_mm
        if ps.feed_mm_min is not None and ps.spindle_rpm:
            feed = np.asarray(ps.feed_mm_min, dtype=np.float64)
            fz = float(np.median(feed)) / (p.flutes * ps.spindle_rpm)
            if not (fz > 0 and np.isfinite(fz)):
                raise InputError(f"pass {k}: feed/spindle give a chip load of {fz} mm; expected > 0")
        s, e, a = _segments(pts, axs, p.segment_length_mm)
        n = len(s)
        rec = PassRecord(ps.layer, ps.line, ps.theta_rad, s, e, a, *(np.zeros(n) for _ in range(7)))
        # Each segment's chip is first measured where the tool would be under the previous
        # segment's deflection, referred back to the commanded pose (plus that deflection) so the
        # groove the deflected tool already left behind is not mistaken for new chip; the static
        # equilibrium of that chip gives this segment's deflection, and the segment is cut there.
        shift = np.zeros(3)
        prev_da = prev_dl = 0.0
        for i in range(n):
            seg_len = float(np.linalg.norm(e[i] - s[i]))
            if block_max is not None and _clear_of_stock(s[i] + shift, e[i] + shift, a[i], cutter, block_max, n_phi,
                                                         x_min, dx, margin):
                # No chip: no deflection, nothing removed (what engagement would lead to below).
                shift = -a[i] * 0.0
                prev_da = prev_dl = 0.0
                continue
            eng = stock.engagement(s[i] + shift, e[i] + shift, a[i], cutter, p.sweep_tolerance_mm)
            depth = width = 0.0
            if eng["rays_cut"] and seg_len > 1e-9:
                # The cut rays' extent plus one ray pitch at the surface: each ray stands for a
                # strip one pitch wide, so the bare extent is short by a pitch on average.
                pitch = (float(np.hypot(s[i, 1], s[i, 2])) + eng["depth_max_mm"]) * stock.d_phi
                width = min(max(eng["lateral_max_mm"] - eng["lateral_min_mm"], 0.0) + pitch, 2.0 * radius)
                if width > 1e-9:
                    depth = min(eng["volume_mm3"] / (seg_len * width), eng["depth_max_mm"])
            centroid = eng["lateral_centroid_mm"]
            one_sided = min(abs(centroid) / (0.5 * width), 1.0) if width > 1e-9 else 0.0
            if depth > 0.0:
                depth0 = depth + prev_da
                width0 = min(width + prev_dl * one_sided, 2.0 * radius)
            else:
                depth0 = width0 = 0.0
            eq = solve_equilibrium(depth0, width0, one_sided, radius, p, fz)
            shift = -a[i] * eq.deflection_axial_mm
            if eq.deflection_lateral_mm > 0.0 and seg_len > 1e-9:
                feed_dir = (e[i] - s[i]) / seg_len
                lat = np.cross(a[i], feed_dir)
                lat /= max(np.linalg.norm(lat), 1e-12)
                shift = shift - np.sign(centroid) * eq.deflection_lateral_mm * lat
            prev_da, prev_dl = eq.deflection_axial_mm, eq.deflection_lateral_mm
            if not eng["rays_cut"] and not shift.any():
                continue  # an air move: nothing where the tool is, nothing to remove
            got = stock.cut_engaged(s[i] + shift, e[i] + shift, a[i], cutter, p.sweep_tolerance_mm)
            rec.removed_mm3 += got["volume_mm3"]
            rec.depth_cmd_mm[i], rec.width_cmd_mm[i] = depth0, width0
            rec.depth_mm[i], rec.width_mm[i] = eq.a_p_mm, eq.a_e_mm
            rec.force_n[i] = eq.force_tangential_n
            rec.deflection_axial_mm[i] = eq.deflection_axial_mm
            rec.deflection_lateral_mm[i] = eq.deflection_lateral_mm
        result.passes.append(rec)
    return result


@dataclass(frozen=True)
class LineCut:
    """Designed and achieved width/depth of a one-line cut, mm (measured on the stock)."""

    designed_width_mm: float
    designed_depth_mm: float
    achieved_width_mm: float
    achieved_depth_mm: float
    force_n: float
    profile_lateral_mm: list[float] = field(default_factory=list, repr=False)  # groove section at mid-length
    profile_depth_mm: list[float] = field(default_factory=list, repr=False)


def measure_line_cut(before: np.ndarray, after: np.ndarray, stock: _native.Stock, x_mm: float,
                     lateral_dir: np.ndarray, min_depth_mm: float = 0.02) -> tuple[float, float]:
    """Width and largest depth (mm) of the groove a cut left in the cross-section nearest
    ``x_mm``: the width is the extent, along the unit ``lateral_dir`` (normal to the tool axis
    and the feed, part frame), of the cut rays' points on the original surface; rays lowered by
    less than ``min_depth_mm`` do not count as cut."""
    i = int(np.clip(round((x_mm - stock.x_range[0]) / stock.dx), 0, stock.n_x - 1))
    d = before[:, i] - after[:, i]
    cut = np.flatnonzero(d > min_depth_mm)
    if cut.size == 0:
        return 0.0, 0.0
    phi = stock.phi[cut]
    lat = before[cut, i] * (np.cos(phi) * lateral_dir[1] + np.sin(phi) * lateral_dir[2])
    # Each ray stands for a strip one pitch wide: add one pitch to the extent of the cut rays.
    pitch = float(np.median(before[cut, i])) * stock.d_phi
    return float(lat.max() - lat.min() + pitch), float(d.max())


#: A cut the stiffness was not derived from, to validate the compliance model on: commanded
#: 3 mm wide by 2 mm deep at the edge of the same block (the paper's cut is 6.35 x 5 mm).
VALIDATION_CUT_WIDTH_MM = 3.0
VALIDATION_CUT_DEPTH_MM = 2.0


def predict_edge_cut(designed_width_mm: float, designed_depth_mm: float,
                     params: MillParams | None = None,
                     surface_radius_mm: float = PAPER_BLOCK_RADIUS_MM,
                     cutter_radius_mm: float = PAPER_CUTTER_RADIUS_MM) -> Equilibrium:
    """The compliance model's closed-form prediction of an edge cut (no simulation): a flat
    end mill with a radial axis, commanded ``designed_depth_mm`` below a cylindrical surface of
    ``surface_radius_mm`` at the edge of the material and ``designed_width_mm`` into it (its
    whole chip on one side, s = 1). The achieved depth D (at the edge, mm) and width W (mm)
    satisfy ``D = D0 - K_a F / k_axial``, ``W = W0 - K_l F / k_lateral`` with
    ``F = F_t(edge_cut_mean_depth(D, W), W)``; ``F - F_t(D(F), W(F))`` is monotone in F, so
    F is found by bisection. ``a_p_mm`` of the result is D (not the mean chip depth)."""
    p = params or MillParams()
    d0, w0, r = float(designed_depth_mm), float(designed_width_mm), float(cutter_radius_mm)
    if not (0 < d0 < surface_radius_mm and 0 < w0 <= 2 * r):
        raise InputError(f"predict_edge_cut: designed width {w0} mm must be in (0, {2 * r}] and depth "
                         f"{d0} mm in (0, {surface_radius_mm})")

    def chip(force: float) -> tuple[float, float]:
        if not p.compliance:
            return d0, w0
        d = max(d0 - p.axial_force_ratio * force / p.stiffness_axial_n_mm, 0.0)
        w = max(w0 - p.lateral_force_ratio * force / p.stiffness_lateral_n_mm, 0.0)
        return d, w

    def force_of(d: float, w: float) -> float:
        if d <= 0.0 or w <= 0.0:
            return 0.0
        return tangential_force(edge_cut_mean_depth(d, w, surface_radius_mm), w, r, p)

    lo, hi = 0.0, force_of(d0, w0)
    if p.compliance:
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            if force_of(*chip(mid)) > mid:
                lo = mid
            else:
                hi = mid
            if hi - lo < 1e-10:
                break
    force = 0.5 * (lo + hi) if p.compliance else hi
    d, w = chip(force)
    return Equilibrium(d, w, force, d0 - d, w0 - w)


def one_line_cut(designed_width_mm: float, designed_depth_mm: float,
                 params: MillParams | None = None, resolution_mm: float = 0.05) -> LineCut:
    """Simulate a one-line edge cut with :func:`execute` on the synthetic stock of
    :func:`paper_one_line_cut` (a 25 mm pipe with a 10 mm high block whose edge is the radial
    plane phi = pi/2; the 12.7 mm flat end mill with a radial axis, ``designed_depth_mm``
    below the block's top, its axis ``R - designed_width_mm`` outside the edge so that
    ``designed_width_mm`` of it engages the block, 70 mm along x) and measure the groove on the
    height field (the simulator's truth). Widths and depths mm, force N."""
    p = params or MillParams()
    r_pipe = 25.0
    top = PAPER_BLOCK_RADIUS_MM
    if not (0 < designed_width_mm <= PAPER_CUTTER_RADIUS_MM and 0 < designed_depth_mm < top - r_pipe):
        raise InputError(f"one_line_cut: designed width {designed_width_mm} mm must be in (0, "
                         f"{PAPER_CUTTER_RADIUS_MM}] and depth {designed_depth_mm} mm in (0, {top - r_pipe})")
    n_phi = int(round(2 * np.pi * top / resolution_mm))
    n_x = int(round(80.0 / resolution_mm)) + 1
    phi = np.arange(n_phi) * (2 * np.pi / n_phi)
    x = np.linspace(-40.0, 40.0, n_x)
    radii = np.full((n_phi, n_x), r_pipe)
    block = (phi >= np.pi / 2 - 1e-12) & (phi <= np.pi / 2 + 0.6)
    radii[np.ix_(block, np.abs(x) <= 25.0)] = top
    stock = _native.Stock.from_radii(-40.0, 40.0, radii)
    cutter = _native.Cutter("flat", PAPER_CUTTER_RADIUS_MM, 40.0)
    # The block lies at y < 0 (phi beyond pi/2): a tool axis at y = R - W engages W of it.
    z_tip = top - designed_depth_mm
    y_axis = PAPER_CUTTER_RADIUS_MM - designed_width_mm
    tip = np.array([[-35.0, y_axis, z_tip], [35.0, y_axis, z_tip]])
    axes = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, -1.0]])
    identity = MachineTruth(np.eye(4), np.eye(4), np.eye(4))
    before = stock.radii
    res = execute([RobotPass(tip, axes, 0.0)], stock, cutter, identity, p)
    after = stock.radii
    width, depth = measure_line_cut(before, after, stock, 0.0, np.array([0.0, 1.0, 0.0]))
    forces = res.passes[0].force_n
    i = int(round(40.0 / stock.dx))
    near = np.abs(phi - np.pi / 2) < 0.4
    lateral = -(before[near, i] * np.cos(phi[near]))  # distance into the block from its edge
    return LineCut(float(designed_width_mm), float(designed_depth_mm), width, depth,
                   float(np.median(forces[forces > 0])) if np.any(forces > 0) else 0.0,
                   lateral.tolist(), (before[near, i] - after[near, i]).tolist())


def paper_one_line_cut(params: MillParams | None = None, resolution_mm: float = 0.05) -> LineCut:
    """Reproduce the paper's one-line cut on a synthetic stock: a 25 mm pipe with a 10 mm high
    raised block (the clay defect) whose edge is the radial plane phi = pi/2; a 12.7 mm flat
    end mill with a radial axis at the edge commanded 5 mm deep (so 6.35 mm = R of it engages the
    block), 60 mm along x. Returns the designed and achieved width and depth.

    With the default stiffnesses this reproduces the paper's achieved cut by construction:
    :func:`derive_stiffness` derives them from that very cut. See :func:`one_line_cut` and
    :func:`predict_edge_cut` for a cut the model was not fitted to."""
    return one_line_cut(PAPER_DESIGNED_WIDTH_MM, PAPER_DESIGNED_DEPTH_MM, params, resolution_mm)


__all__ = [
    "MillParams", "RobotPass", "MachineTruth", "PassRecord", "MillResult", "Equilibrium", "LineCut",
    "execute", "solve_equilibrium", "tangential_force", "derive_stiffness", "mean_chip_thickness",
    "specific_cutting_pressure", "paper_one_line_cut", "one_line_cut", "predict_edge_cut", "measure_line_cut",
    "VALIDATION_CUT_WIDTH_MM", "VALIDATION_CUT_DEPTH_MM",
    "PAPER_DESIGNED_WIDTH_MM", "PAPER_DESIGNED_DEPTH_MM", "PAPER_ACHIEVED_WIDTH_MM", "PAPER_ACHIEVED_DEPTH_MM",
]
