"""The scan -> identify -> plan -> mill -> rescan loop (the paper's Fig. 2), with adaptive
compensation of the robot's under-cut (the paper's future work).

Frames and units follow CONVENTIONS (mm, rad, ``T_a_b`` maps b to a; P part, R robot).

One iteration
-------------
1. **Measure.** The stock is scanned by the cell's scanner (the simulator rescans the machined
   stock mesh, so it sees what was really cut), identified against the CAD (registration and
   signed deviation, O.3), and the deviation of every point is binned on the planning grid
   ``(phi, x)`` of the part frame: a per-cell median, smoothed over a 3 x 3 neighbourhood to
   beat the scanner noise, kept only inside the repair region (the first inspection's excess
   defects, dilated by the cutter radius) and above half the tolerance.
2. **Stop?** When the largest measured excess in the region is within ``tolerance_mm``, or the
   pass budget is spent.
3. **Plan.** The planner cuts the measured excess down to a target surface ``nominal + offset``
   (O.4). The first milling iteration keeps ``first_pass_offset_mm`` above the nominal surface:
   nothing is known yet about where the robot really cuts (eye-to-hand error, compliance), and
   a margin larger than that uncertainty means it cannot gouge. Later iterations aim at
   ``nominal + finish_margin_mm``.
4. **Predict.** The planned path is cut, ideally (rigid robot, exact transforms), into a model
   of the measured stock: the predicted surface, which cells each pass shapes last, and each
   pass's chip section (volume removed per unit feed length).
5. **Compensate.** Each pass is shifted deeper along its tool axis by
   ``gain * (b + c * A_pass)``, the under-cut model fitted on the previous rescans (below),
   never below what the previous estimate supports and clamped to ``max_compensation_mm``.
6. **Mill** through the robot's TRUE chain with its compliance (``cvrepair_rs.mill``).
7. **Rescan** and estimate: for each pass, the under-cut is the median of (rescanned radius -
   predicted radius) over the cells it shaped, plus the compensation it was given; a robust
   weighted least-squares fit over all passes so far gives ``u = b + c A`` (``b`` a systematic
   offset along the tool axis, e.g. the eye-to-hand error; ``c`` the compliance per mm^2 of
   chip). With too little spread in A, ``c`` is held at 0 and ``b`` alone is fitted.

Every iteration is recorded (:class:`IterationRecord`), with the measured figures the loop
itself sees and, when a simulator truth is given, the true ones (excess, gouge, removed volume).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from cvrepair_rs import _native
from cvrepair_rs.errors import InputError


class LoopParams(BaseModel):
    """Parameters of the repair loop. Lengths mm."""

    model_config = ConfigDict(extra="forbid")

    tolerance_mm: float = Field(0.1, gt=0, le=5, description="stop when no measured excess above the nominal surface exceeds this, mm")
    max_iterations: int = Field(5, ge=1, le=50, description="pass budget: mill/rescan iterations at most")
    stock_resolution_mm: float = Field(0.1, gt=0, le=0.1, description="pitch of the simulated stock's height field (arc at the largest radius, and axial), mm")
    prediction_resolution_mm: float = Field(0.25, gt=0, le=2, description="pitch of the loop's own model of the measured stock, mm")
    plan_grid_mm: float = Field(0.5, gt=0, le=5, description="pitch of the measured excess field handed to the planner, mm")
    rescan_mesh_step_mm: float = Field(0.3, gt=0, le=5, description="pitch of the stock mesh the simulated scanner rescans, mm")
    first_pass_offset_mm: float = Field(0.5, ge=0, le=5, description="the first milling iteration stops this far above nominal (uncertainty margin), mm")
    finish_margin_mm: float = Field(0.04, ge=0, le=1, description="later iterations aim this far above the nominal surface, never below it, mm")
    compensation: bool = Field(True, description="correct each pass's depth by the under-cut model fitted on the rescans")
    compensation_gain: float = Field(0.9, gt=0, le=1, description="share of the predicted under-cut added to the command")
    max_compensation_mm: float = Field(2.0, gt=0, le=10, description="largest depth correction applied to any pass, mm")
    min_pass_cells: int = Field(20, ge=1, description="rescan points a pass must have shaped to enter the under-cut fit")


# ----------------------------------------------------------------------------- grids and fields

@dataclass(frozen=True)
class Grid:
    """A regular ``(phi, x)`` grid of the part frame: row j at ``phi = j * 2 pi / n_phi``
    (periodic, about +x_P from +y_P), column i at ``x = x0 + i * dx``."""

    n_phi: int
    x0: float
    dx: float
    n_x: int

    @property
    def dphi(self) -> float:
        return 2 * math.pi / self.n_phi

    @property
    def phi(self) -> np.ndarray:
        return np.arange(self.n_phi) * self.dphi

    @property
    def x(self) -> np.ndarray:
        return self.x0 + np.arange(self.n_x) * self.dx

    @staticmethod
    def covering(x_min: float, x_max: float, r_max: float, pitch: float) -> Grid:
        """The grid over [x_min, x_max] whose arc pitch at ``r_max`` and axial pitch are at most
        ``pitch`` (mm)."""
        n_phi = int(math.ceil(2 * math.pi * r_max / pitch))
        n_x = int(math.ceil((x_max - x_min) / pitch)) + 1
        return Grid(n_phi, x_min, (x_max - x_min) / (n_x - 1), n_x)

    def cells_of(self, points_P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Row, column and validity of the cell nearest each part-frame point."""
        phi = np.mod(np.arctan2(points_P[:, 2], points_P[:, 1]), 2 * math.pi)
        j = np.rint(phi / self.dphi).astype(np.int64) % self.n_phi
        i = np.rint((points_P[:, 0] - self.x0) / self.dx).astype(np.int64)
        ok = (i >= 0) & (i < self.n_x)
        return j, np.clip(i, 0, self.n_x - 1), ok


def binned_median(grid: Grid, points_P: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Median of ``values`` per grid cell (NaN where no point falls)."""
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


def _neighbourhood(a: np.ndarray, reducer: Callable[..., np.ndarray], k: int = 1) -> np.ndarray:
    """Reduce each cell's (2k+1)^2 neighbourhood (periodic in phi, clamped in x), NaN-aware."""
    stack = []
    pad = np.pad(a, ((0, 0), (k, k)), mode="edge")
    for dj in range(-k, k + 1):
        rolled = np.roll(pad, dj, axis=0)
        for di in range(2 * k + 1):
            stack.append(rolled[:, di:di + a.shape[1]])
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            return reducer(np.stack(stack), axis=0)


def fill_gaps(a: np.ndarray, max_rounds: int = 50) -> np.ndarray:
    """Fill NaN cells with the largest of their filled neighbours, round by round
    (conservative for excess: a gap never hides material)."""
    out = a.copy()
    for _ in range(max_rounds):
        holes = np.isnan(out)
        if not holes.any():
            return out
        grown = _neighbourhood(out, np.nanmax)
        out = np.where(holes, grown, out)
    return np.where(np.isnan(out), 0.0, out)


def measured_excess(grid: Grid, points_P: np.ndarray, deviation_mm: np.ndarray, region: np.ndarray,
                    tolerance_mm: float) -> np.ndarray:
    """Excess above nominal (mm, >= 0) per cell from a measured cloud: binned median, gaps
    filled, 3 x 3 median smoothing, zero outside ``region`` and below half the tolerance."""
    med = fill_gaps(binned_median(grid, points_P, deviation_mm))
    smooth = _neighbourhood(med, np.nanmedian)
    e = np.where(region, np.maximum(smooth, 0.0), 0.0)
    return np.where(e > 0.5 * tolerance_mm, e, 0.0)


def region_from_defects(grid: Grid, defects: list[dict[str, Any]], margin_mm: float, radius_mm: float) -> np.ndarray:
    """Cells inside the (dilated) footprint of the excess defects: each defect's bounding box
    in the part frame, grown by ``margin_mm``, mapped to (phi, x) at ``radius_mm``."""
    region = np.zeros((grid.n_phi, grid.n_x), dtype=bool)
    phi, x = grid.phi, grid.x
    for d in defects:
        if d.get("kind") != "excess":
            continue
        lo, hi = np.asarray(d["bbox_min_mm"], float), np.asarray(d["bbox_max_mm"], float)
        corners = np.array([[a, b, c] for a in (lo[0], hi[0]) for b in (lo[1], hi[1]) for c in (lo[2], hi[2])])
        ang = np.arctan2(corners[:, 2], corners[:, 1])
        centre = math.atan2(float(d["centroid_mm"][2]), float(d["centroid_mm"][1]))
        rel = (ang - centre + math.pi) % (2 * math.pi) - math.pi
        grow = margin_mm / radius_mm
        a0, a1 = centre + rel.min() - grow, centre + rel.max() + grow
        dphi = (phi[:, None] - centre + math.pi) % (2 * math.pi) - math.pi
        in_phi = (dphi >= a0 - centre) & (dphi <= a1 - centre)
        in_x = (x[None, :] >= lo[0] - margin_mm) & (x[None, :] <= hi[0] + margin_mm)
        region |= in_phi & in_x
    return region


# ----------------------------------------------------------------------------- the true stock

@dataclass
class StockTruth:
    """The simulator's side: the real stock (height field) and the nominal radius on the same
    grid, both in the part frame. Only the simulator and the tests read this; the loop itself
    sees the stock through rescans."""

    stock: Any  # _native.HeightField
    nominal: np.ndarray  # (n_theta, n_x) mm
    initial_excess_mm3: float
    weights: np.ndarray  # (n_x,) trapezoid weights in x

    @staticmethod
    def from_meshes(part_mesh: Any, cad_mesh: Any, x_min: float, x_max: float, r_max: float,
                    resolution_mm: float) -> StockTruth:
        """Sample the as-manufactured part (defect included) and its CAD on a height field of
        ``resolution_mm`` (arc at ``r_max`` and axial)."""
        from cvrepair_rs.io import native_mesh

        g = Grid.covering(x_min, x_max, r_max, resolution_mm)
        stock = _native.HeightField.from_mesh(native_mesh(part_mesh), x_min, x_max, g.n_phi, g.n_x, 2.0 * r_max)
        nominal = _native.HeightField.from_mesh(native_mesh(cad_mesh), x_min, x_max, g.n_phi, g.n_x, 2.0 * r_max).radii
        w = np.ones(g.n_x)
        w[0] = w[-1] = 0.5
        t = StockTruth(stock, nominal, 0.0, w)
        t.initial_excess_mm3 = t.excess_volume_mm3()
        if t.initial_excess_mm3 <= 0:
            raise InputError("the part has no material above its CAD; nothing to repair")
        return t

    def excess_volume_mm3(self) -> float:
        """Volume of stock above the nominal surface, mm^3."""
        r = self.stock.radii
        above = np.maximum(r, self.nominal)
        dv = 0.5 * (above**2 - self.nominal**2) * self.weights[None, :]
        return float(dv.sum() * self.stock.d_theta * self.stock.dx)

    def figures(self) -> dict[str, float]:
        """True remaining excess (max), gouge (max depth below nominal), removed fraction."""
        r = self.stock.radii
        d = r - self.nominal
        remaining = self.excess_volume_mm3()
        return {
            "true_max_excess_mm": float(max(d.max(), 0.0)),
            "true_max_gouge_mm": float(max(-d.min(), 0.0)),
            "true_remaining_excess_mm3": remaining,
            "true_removed_fraction": float(1.0 - remaining / self.initial_excess_mm3),
        }

    def mesh(self, step_mm: float) -> Any:
        """The stock's outer surface as a trimesh (part frame) at about ``step_mm``."""
        import trimesh

        st = self.stock
        r_max = float(st.radii.max())
        stride_t = max(1, int(round(step_mm / (r_max * st.d_theta))))
        stride_x = max(1, int(round(step_mm / st.dx)))
        v, f = st.to_mesh(stride_t, stride_x)
        return trimesh.Trimesh(v, f, process=False)


# ----------------------------------------------------------------------------- passes

@dataclass
class LoopPass:
    """One planned pass as the loop handles it: part-frame points/axis (the plan's intent) and
    robot-frame points/axes (what is commanded), the stage angle, and which points cut."""

    layer: int
    line: int
    finishing: bool
    theta_rad: float
    points_P: np.ndarray
    axis_P: np.ndarray
    points_R: np.ndarray
    axes_R: np.ndarray
    feed_mm_min: np.ndarray | None = None
    spindle_rpm: float | None = None


@dataclass
class PlanOutcome:
    """What the planner returns to the loop."""

    passes: list[LoopPass]
    cutter: Any  # _native.Cutter
    cycle_time_s: float
    report: dict[str, Any] = field(default_factory=dict)
    toolpath: Any = None


# ----------------------------------------------------------------------------- under-cut model

@dataclass
class UndercutModel:
    """``u = b + c * A``: the depth the robot falls short of a command, mm, for a pass of chip
    section A (mm^2)."""

    b_mm: float = 0.0
    c_mm_per_mm2: float = 0.0
    n_passes: int = 0
    rms_mm: float = 0.0

    def predict(self, chip_mm2: float) -> float:
        return self.b_mm + self.c_mm_per_mm2 * chip_mm2


def fit_undercut(samples: list[tuple[float, float, int]], min_spread_mm2: float = 0.5) -> UndercutModel:
    """Robust weighted least squares of ``u = b + c A`` over (A, u, n_points) samples: weights
    sqrt(n), two Huber reweighting rounds; ``c`` held at 0 (and clipped at >= 0: a robot does not
    cut deeper for a bigger chip) when the chips' spread is below ``min_spread_mm2``."""
    if not samples:
        return UndercutModel()
    A = np.array([s[0] for s in samples])
    u = np.array([s[1] for s in samples])
    w = np.sqrt(np.array([s[2] for s in samples], dtype=float))
    use_c = float(A.max() - A.min()) >= min_spread_mm2 and len(samples) >= 3
    X = np.c_[np.ones_like(A), A] if use_c else np.ones((len(A), 1))
    coef = np.zeros(X.shape[1])
    ww = w.copy()
    for _ in range(3):
        sw = np.sqrt(ww)
        coef, *_ = np.linalg.lstsq(X * sw[:, None], u * sw, rcond=None)
        res = u - X @ coef
        s = 1.4826 * np.median(np.abs(res)) + 1e-6
        k = 1.5 * s
        ww = w * np.where(np.abs(res) <= k, 1.0, k / np.maximum(np.abs(res), 1e-12))
    b, c = float(coef[0]), float(coef[1]) if use_c else 0.0
    if c < 0.0:
        c = 0.0
        b = float(np.average(u, weights=w))
    res = u - (b + c * A)
    return UndercutModel(b, c, len(samples), float(np.sqrt(np.average(res**2, weights=w))))


# ----------------------------------------------------------------------------- prediction

@dataclass
class Prediction:
    """The ideal cut of a plan into the loop's model of the measured stock."""

    grid: Grid
    radii_after: np.ndarray  # (n_phi, n_x) predicted surface radius, mm
    owner: np.ndarray  # (n_phi, n_x) index of the pass that shaped the cell last, -1 none
    chip_mm2: np.ndarray  # (n_passes,) volume removed per unit cut length
    removed_mm3: np.ndarray  # (n_passes,)


def predict_cut(grid: Grid, radii_before: np.ndarray, passes: list[LoopPass], cutter: Any,
                min_depth_mm: float = 0.01) -> Prediction:
    """Cut ``passes`` (part frame, rigid, exact) into a height field of ``radii_before`` on
    ``grid``; record per cell the last pass that lowered it by more than ``min_depth_mm`` and
    per pass the chip section (removed volume / cut length)."""
    hf = _native.HeightField.from_radii(grid.x0, grid.x0 + grid.dx * (grid.n_x - 1), np.ascontiguousarray(radii_before))
    owner = np.full(radii_before.shape, -1, dtype=np.int64)
    chip = np.zeros(len(passes))
    removed = np.zeros(len(passes))
    prev = hf.radii
    for k, ps in enumerate(passes):
        pts = np.ascontiguousarray(ps.points_P, dtype=np.float64)
        ax = np.ascontiguousarray(np.broadcast_to(ps.axis_P, pts.shape), dtype=np.float64)
        removed[k] = hf.cut(pts[:-1].copy(), pts[1:].copy(), ax[:-1].copy(), cutter)
        now = hf.radii
        owner[(prev - now) > min_depth_mm] = k
        length = float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())
        chip[k] = removed[k] / length if length > 0 else 0.0
        prev = now
    return Prediction(grid, prev, owner, chip, removed)


# ----------------------------------------------------------------------------- the loop

@dataclass
class IterationRecord:
    """Everything one iteration saw and did (mm, mm^3, s). Iteration 0 is the inspection
    before any milling; ``true_*`` figures come from the simulator's stock when available."""

    iteration: int
    measured_max_excess_mm: float
    measured_excess_mm3: float
    n_passes: int = 0
    target_offset_mm: float | None = None
    cycle_time_s: float = 0.0
    removed_mm3: float = 0.0
    undercut_b_mm: float | None = None
    undercut_c_mm_per_mm2: float | None = None
    compensation_mm: list[float] = field(default_factory=list)
    pass_undercut_mm: list[dict[str, float]] = field(default_factory=list)
    prediction_rms_mm: float | None = None  # rescan vs predicted surface over the cut cells
    true_max_excess_mm: float | None = None
    true_max_gouge_mm: float | None = None
    true_remaining_excess_mm3: float | None = None
    true_removed_fraction: float | None = None
    wall_time_s: float = 0.0

    def to_json(self) -> dict[str, Any]:
        return {k: v for k, v in self.__dict__.items()}


@dataclass
class LoopResult:
    """The loop's record: every iteration, whether it converged, the last prediction."""

    iterations: list[IterationRecord]
    converged: bool
    reason: str
    undercut: UndercutModel
    last_prediction: Prediction | None = None
    last_rescan_points_P: np.ndarray | None = None
    last_rescan_deviation: np.ndarray | None = None
    pass_records: list[Any] = field(default_factory=list)
    first_passes: list[LoopPass] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        return {
            "converged": self.converged,
            "reason": self.reason,
            "iterations": [it.to_json() for it in self.iterations],
            "undercut_model": {"b_mm": self.undercut.b_mm, "c_mm_per_mm2": self.undercut.c_mm_per_mm2,
                               "n_passes": self.undercut.n_passes, "rms_mm": self.undercut.rms_mm},
            "cycle_time_s": float(sum(it.cycle_time_s for it in self.iterations)),
        }


Measure = Callable[[Any], tuple[np.ndarray, np.ndarray]]
Planner = Callable[[Grid, np.ndarray, np.ndarray], PlanOutcome]
Mill = Callable[[list[LoopPass], Any], list[Any]]
Rescan = Callable[[], Any]


def _shift_pass(ps: LoopPass, depth_mm: float) -> LoopPass:
    """The pass commanded ``depth_mm`` deeper along its robot-frame tool axis."""
    axes = ps.axes_R / np.linalg.norm(ps.axes_R, axis=1, keepdims=True)
    return LoopPass(ps.layer, ps.line, ps.finishing, ps.theta_rad, ps.points_P, ps.axis_P,
                    ps.points_R + depth_mm * axes, ps.axes_R, ps.feed_mm_min, ps.spindle_rpm)


def run_loop(*, rescan: Rescan, measure: Measure, planner: Planner, mill: Mill, nominal: Callable[[Grid], np.ndarray],
             region: Callable[[Grid], np.ndarray], x_range: tuple[float, float], r_max: float,
             params: LoopParams | None = None, truth: StockTruth | None = None,
             first_measurement: tuple[np.ndarray, np.ndarray] | None = None,
             progress: Callable[[str], None] | None = None) -> LoopResult:
    """Run the loop (see the module docstring) with the stages given as callables:

    - ``rescan()`` -> a scan of the current stock; ``measure(scan)`` -> (points_P (N, 3),
      signed deviation from the CAD (N,), mm, + outward);
    - ``planner(grid, nominal_radius, excess)`` -> :class:`PlanOutcome` cutting ``excess``
      (mm above ``nominal_radius``) away;
    - ``mill(passes, cutter)`` -> per-pass records (the robot's real cut);
    - ``nominal(grid)`` / ``region(grid)`` -> the CAD radius and the repair region on a grid.

    ``first_measurement`` (points, deviation) skips the first rescan (the inspection scan).
    """
    p = params or LoopParams()
    say = progress or (lambda _msg: None)
    grid = Grid.covering(x_range[0], x_range[1], r_max, p.plan_grid_mm)
    pgrid = Grid.covering(x_range[0], x_range[1], r_max, p.prediction_resolution_mm)
    nom, reg = nominal(grid), region(grid)
    pnom = nominal(pgrid)
    samples: list[tuple[float, float, int]] = []
    model = UndercutModel()
    records: list[IterationRecord] = []
    prediction: Prediction | None = None
    last_passes: list[LoopPass] = []
    last_comp: list[float] = []
    all_pass_records: list[Any] = []
    first_passes: list[LoopPass] = []
    converged, reason = False, "pass budget spent"
    pts = dev = None
    for it in range(p.max_iterations + 1):
        t0 = time.perf_counter()
        if it == 0 and first_measurement is not None:
            pts, dev = first_measurement
        else:
            say(f"iteration {it}: rescan and identify")
            pts, dev = measure(rescan())
        excess = measured_excess(grid, pts, dev, reg, p.tolerance_mm)
        area = (nom + 0.5 * excess) * grid.dphi * grid.dx
        rec = IterationRecord(it, float(excess.max()), float((excess * area).sum()))
        # Estimate the previous passes' under-cut against their prediction.
        if prediction is not None:
            j, i, ok = pgrid.cells_of(pts)
            r_meas = pnom[j, i] + dev
            diff = r_meas - prediction.radii_after[j, i]
            own = prediction.owner[j, i]
            cut_mask = ok & (own >= 0)
            rec.prediction_rms_mm = float(np.sqrt(np.mean(diff[cut_mask] ** 2))) if cut_mask.any() else None
            for k, ps in enumerate(last_passes):
                sel = cut_mask & (own == k)
                if sel.sum() >= p.min_pass_cells:
                    u = float(np.median(diff[sel])) + last_comp[k]
                    samples.append((float(prediction.chip_mm2[k]), u, int(sel.sum())))
                    rec.pass_undercut_mm.append({"layer": ps.layer, "line": ps.line, "chip_mm2": float(prediction.chip_mm2[k]),
                                                 "undercut_mm": u, "n_points": int(sel.sum())})
            model = fit_undercut(samples)
            rec.undercut_b_mm, rec.undercut_c_mm_per_mm2 = model.b_mm, model.c_mm_per_mm2
        if truth is not None:
            for k, v in truth.figures().items():
                setattr(rec, k, v)
        records.append(rec)
        if rec.measured_max_excess_mm <= p.tolerance_mm and it > 0:
            converged, reason = True, f"measured excess {rec.measured_max_excess_mm:.3f} mm <= tolerance {p.tolerance_mm} mm"
            rec.wall_time_s = time.perf_counter() - t0
            break
        if rec.measured_max_excess_mm <= 0.5 * p.tolerance_mm and it == 0:
            converged, reason = True, "nothing to repair"
            break
        if it == p.max_iterations:
            rec.wall_time_s = time.perf_counter() - t0
            break
        offset = p.first_pass_offset_mm if not samples else p.finish_margin_mm
        rec.target_offset_mm = offset
        target_excess = np.maximum(excess - offset, 0.0)
        if not (target_excess > 0).any():
            # Within the offset but above tolerance: aim at the finishing margin directly.
            offset = p.finish_margin_mm
            rec.target_offset_mm = offset
            target_excess = np.maximum(excess - offset, 0.0)
        say(f"iteration {it + 1}: plan (target nominal + {offset:.3f} mm)")
        outcome = planner(grid, nom + offset, target_excess)
        if not outcome.passes:
            reason = "the planner found nothing to cut"
            break
        # The loop's own model of the measured stock, on the finer prediction grid.
        pex = measured_excess(pgrid, pts, dev, region(pgrid), p.tolerance_mm)
        prediction = predict_cut(pgrid, pnom + pex, outcome.passes, outcome.cutter)
        comp = []
        commanded = []
        for k, ps in enumerate(outcome.passes):
            c = 0.0
            if p.compensation and samples:
                c = float(np.clip(p.compensation_gain * model.predict(float(prediction.chip_mm2[k])), 0.0, p.max_compensation_mm))
            comp.append(c)
            commanded.append(_shift_pass(ps, c) if c > 0 else ps)
        say(f"iteration {it + 1}: mill {len(commanded)} passes")
        pass_recs = mill(commanded, outcome.cutter)
        all_pass_records.append(pass_recs)
        rec.n_passes = len(commanded)
        rec.cycle_time_s = float(outcome.cycle_time_s)
        rec.removed_mm3 = float(sum(getattr(r, "removed_mm3", 0.0) for r in pass_recs))
        rec.compensation_mm = comp
        last_passes, last_comp = outcome.passes, comp
        if not first_passes:
            first_passes = list(outcome.passes)
        rec.wall_time_s = time.perf_counter() - t0
    return LoopResult(records, converged, reason, model, prediction, pts, dev, all_pass_records, first_passes)


__all__ = ["LoopParams", "Grid", "StockTruth", "LoopPass", "PlanOutcome", "UndercutModel", "Prediction",
           "IterationRecord", "LoopResult", "run_loop", "predict_cut", "fit_undercut", "measured_excess",
           "binned_median", "fill_gaps", "region_from_defects"]

