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
2. **Stop?** When the largest measured excess in the region is within ``tolerance_mm`` and the
   measured residual volume over the region (per-cell trimmed means, with its standard error)
   is within ``1 - min_removed_fraction`` of the first inspection's, or the pass budget is spent.
3. **Plan.** The planner cuts the measured excess down to a target surface ``nominal + offset``
   (O.4). The first milling iteration keeps ``first_pass_offset_mm`` above the nominal surface:
   nothing is known yet about where the robot really cuts (eye-to-hand error, compliance), and
   a margin larger than that uncertainty means it cannot gouge. Later iterations aim at
   ``nominal + finish_margin_mm``, or closer where that margin spread over the region would
   hold more than half the volume the removal goal allows to remain. Only the plan's first layer is milled before the next
   rescan (layer by layer, as the paper mills), so every pass meets measured stock.
4. **Predict.** The layer's passes, in 3 mm segments, are cut into the loop's own model of the
   measured stock: the predicted surface, the segment that shapes each cell last, and each
   segment's chip section (volume removed per unit length).
5. **Compensate.** Each point is commanded deeper along its robot-frame tool axis by the
   under-cut model at the chip predicted there, held back by ``compensation_safety`` standard
   errors; where the pass meets no material it is never commanded deeper (only shallower) and is
   lifted by ``air_lift_mm``; clamped to ``max_compensation_mm``.
6. **Mill** through the robot's TRUE chain with its compliance (``cvrepair_rs.mill``).
7. **Rescan** and estimate: per segment, the under-cut is the median of (rescanned - predicted
   radius) over the cells it shaped last (where the plan removed clearly more than the expected
   under-cut, and under the middle of the cutter), plus the compensation it was given; a robust
   fit over all segments so far gives ``u = b + c A`` (``b`` a systematic offset along the tool
   axis, e.g. the eye-to-hand error; ``c`` the compliance per mm^2 of chip; optionally a drift
   along x). See docs/repair_loop.md for the reasons behind each rule and measured results.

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
from cvrepair_rs.grid import CylGrid


class LoopParams(BaseModel):
    """Parameters of the repair loop. Lengths mm."""

    model_config = ConfigDict(extra="forbid")

    tolerance_mm: float = Field(0.1, gt=0, le=5, description="stop when no measured excess above the nominal surface exceeds this, mm")
    max_iterations: int = Field(8, ge=1, le=50, description="pass budget: mill/rescan iterations at most")
    stock_resolution_mm: float = Field(0.1, gt=0, le=0.1, description="pitch of the simulated stock's height field (arc at the largest radius, and axial), mm")
    prediction_resolution_mm: float = Field(0.25, gt=0, le=2, description="pitch of the loop's own model of the measured stock, mm")
    plan_grid_mm: float = Field(0.5, gt=0, le=5, description="pitch of the measured excess field handed to the planner, mm")
    measure_cell_mm: float = Field(1.5, gt=0, le=10, description="cell of the rescan's per-cell medians (a few scanner points each), mm")
    rescan_mesh_step_mm: float = Field(0.3, gt=0, le=5, description="pitch of the stock mesh the simulated scanner rescans, mm")
    first_pass_offset_mm: float = Field(0.5, ge=0, le=5, description="the first milling iteration stops this far above nominal (uncertainty margin), mm")
    finish_margin_mm: float = Field(0.005, ge=0, le=1, description="later iterations aim this far above the nominal surface, never below it, or closer when that is needed to meet min_removed_fraction (the target then leaves at most half the goal's volume over the repair region), mm")
    coverage_tol_mm: float = Field(0.02, gt=0, le=1, description="the planner's coverage tolerance inside the loop (finer than a one-off plan's: the scallops it leaves are what stays of the defect), mm; the smaller of this and plan.coverage_tol_mm is used")
    compensation: bool = Field(True, description="correct each pass's depth by the under-cut model fitted on the rescans")
    compensation_gain: float = Field(1.0, gt=0, le=1, description="share of the predicted under-cut added to the command")
    compensation_safety: float = Field(1.0, ge=0, le=10, description="the compensation is held back by this many standard errors of the under-cut model's prediction")
    max_compensation_mm: float = Field(2.0, gt=0, le=10, description="largest depth correction (deeper or shallower) applied to any point, mm")
    fit_drift: bool = Field(False, description="also fit a linear drift of the under-cut along x (a rotation error of the eye-to-hand transform); off by default: the chip varies along a line too, and a spurious drift gouges")
    min_chip_mm2: float = Field(0.02, ge=0, description="points whose predicted chip is below this are never commanded deeper, mm^2")
    air_lift_mm: float = Field(0.1, ge=0, le=1, description="points with no predicted chip are lifted this much above the target (tool-tilt rim allowance), mm")
    rotation_allowance_deg: float = Field(0.3, ge=0, le=5, description="allowance for the eye-to-hand rotation error: points beyond the axial span where the under-cut was measured are lifted by tan(this) per mm beyond it (the demo derives it from the hand-eye leave-one-out residuals when they are larger), deg")
    min_estimation_depth_mm: float = Field(0.15, ge=0, description="a cell enters the under-cut estimate only where the plan removes more than this (and 1.5 b + 0.05), mm")
    segment_mm: float = Field(3.0, gt=0, le=50, description="passes are split into segments this long for prediction, estimation and compensation, mm")
    min_layer_depth_mm: float = Field(0.25, ge=0, description="a roughing layer that would remove less than this is skipped for the next layer, mm")
    estimation_band: float = Field(0.6, gt=0, le=1, description="estimate the under-cut only within this fraction of the cutter radius of each segment's centre line")
    min_segment_points: int = Field(8, ge=1, description="rescan points a path segment must have shaped to enter the under-cut fit")
    min_removed_fraction: float = Field(0.99, ge=0, le=1, description="also continue while the measured residual volume exceeds (1 - this) of the first inspection's")


# ----------------------------------------------------------------------------- grids and fields

@dataclass
class MeasuredField:
    """The measured excess above the CAD on a grid, and the noise it was judged against."""

    excess: np.ndarray  # (n_phi, n_x) mm, >= 0, zero outside the region and below threshold
    smoothed: np.ndarray  # (n_phi, n_x) mm, the smoothed deviation (signed, bias removed)
    threshold_mm: float
    noise_mm: float  # estimated standard deviation of one smoothed cell
    bias_mm: float  # median deviation of the untouched surface around the region (removed)
    residual_mm3: float  # signed volume above the CAD over the region, from per-cell trimmed means, mm^3
    residual_std_mm3: float = 0.0  # its standard error from the points' scatter (cells and the ring's level), mm^3
    region_area_mm2: float = 0.0  # area of the region on the surface, mm^2

    @property
    def max_excess_mm(self) -> float:
        return float(self.excess.max()) if self.excess.size else 0.0


def measure_field(grid: CylGrid, points_P: np.ndarray, deviation_mm: np.ndarray, region: np.ndarray,
                  cell_mm: float, tolerance_mm: float, smooth_cells: bool = True) -> MeasuredField:
    """Excess above nominal (mm) on the full-turn planning ``grid`` from a rescan: ``points_P``
    (N, 3) part frame mm, ``deviation_mm`` (N,) their signed distance from the CAD (+ outward),
    ``region`` (n_phi, n_x) the repair region on ``grid``.

    Per-cell medians on a coarser measurement grid of ``cell_mm`` (several scanner points per
    cell), gaps filled from neighbours, minus the median of the untouched surface in a ring
    around ``region`` (so a small calibration or registration offset of the whole cloud does
    not read as excess), a 3 x 3 mean, interpolated onto ``grid``; zero outside ``region`` and
    below a threshold of three times the smoothed cells' noise (estimated from the medians'
    scatter about the smoothed field), and at least a tenth of the tolerance. With
    ``smooth_cells`` False the medians themselves are interpolated (sharper, noisier: the loop's
    model of the stock for predicting chips). The residual volume and its standard error come
    from per-cell trimmed means (a median reads low under a scallop texture). The work is
    ``cvrepair::repair_loop::measure`` (its module docs give the error model)."""
    from cvrepair_rs import _native

    d = _native.loop_measure_field(grid.as_native(), np.ascontiguousarray(points_P, dtype=np.float64),
                                   np.ascontiguousarray(deviation_mm, dtype=np.float64),
                                   np.ascontiguousarray(region, dtype=bool), float(cell_mm), float(tolerance_mm),
                                   bool(smooth_cells))
    return MeasuredField(d["excess_mm"], d["smoothed_mm"], float(d["threshold_mm"]), float(d["noise_mm"]),
                         float(d["bias_mm"]), float(d["residual_mm3"]), float(d["residual_std_mm3"]),
                         float(d["region_area_mm2"]))


def region_from_defects(grid: CylGrid, defects: list[dict[str, Any]], margin_mm: float, radius_mm: float) -> np.ndarray:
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


@dataclass(frozen=True)
class LoopGeometry:
    """Where the loop works, from what a real cell knows: the CAD and the inspection. Part
    frame P (x along the turned axis), mm."""

    x_range: tuple[float, float]  # the CAD's extent along x
    radius_mm: float  # the CAD's outer radius about the x axis
    r_max_mm: float  # radius + the highest excess the inspection measured + a margin


def loop_geometry(cad_vertices: Any, defects: list[dict[str, Any]], margin_mm: float = 1.0) -> LoopGeometry:
    """The loop's grid extent from the CAD mesh's vertices ((V, 3) or a mesh with ``vertices``;
    part frame, mm) and the inspection's defects (``defects.json``): x range of the CAD, the CAD's
    outer radius (largest vertex distance from the x axis: a turned part's facets lie inside
    their vertices' circle), and ``r_max`` = radius + the largest ``max_height_mm`` of the excess
    defects + ``margin_mm``, so every planning ray starts above the measured material.

    Raises :class:`InputError` when the CAD has no finite vertices or no excess defect has a
    finite positive height (nothing to plan from)."""
    v = np.asarray(getattr(cad_vertices, "vertices", cad_vertices), dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] == 0 or not np.isfinite(v).all():
        raise InputError(f"repair loop: the CAD vertices must be a finite (V, 3) array in mm, got shape {v.shape}")
    radius = float(np.sqrt(v[:, 1] ** 2 + v[:, 2] ** 2).max())
    heights = [float(d.get("max_height_mm", math.nan)) for d in defects if d.get("kind") == "excess"]
    heights = [h for h in heights if math.isfinite(h) and h > 0]
    if not heights:
        raise InputError("repair loop: no excess defect with a finite max_height_mm in the inspection; nothing to repair")
    if not (radius > 0 and margin_mm >= 0):
        raise InputError(f"repair loop: CAD radius {radius} mm and margin {margin_mm} mm must be > 0 and >= 0")
    return LoopGeometry((float(v[:, 0].min()), float(v[:, 0].max())), radius, radius + max(heights) + float(margin_mm))


# ----------------------------------------------------------------------------- the true stock

@dataclass
class StockTruth:
    """The simulator's side: the real stock (height field) and the nominal radius on the same
    grid, both in the part frame. Only the simulator and the tests read this; the loop itself
    sees the stock through rescans."""

    stock: Any  # _native.Stock
    nominal: np.ndarray  # (n_phi, n_x) mm
    initial_excess_mm3: float
    weights: np.ndarray  # (n_x,) trapezoid weights in x

    @staticmethod
    def from_meshes(part_mesh: Any, cad_mesh: Any, x_min: float, x_max: float, r_max: float,
                    resolution_mm: float) -> StockTruth:
        """Sample the as-manufactured part (defect included) and its CAD (each a trimesh, a
        ``(vertices, faces)`` pair, a ``_native.Mesh`` or a ``PreparedCad``) on a height field of
        ``resolution_mm`` (arc at ``r_max`` and axial) over ``[x_min, x_max]`` less half a pitch
        at each end (the end faces are not part of the turned surface)."""
        from cvrepair_rs.io import native_mesh

        def native(mesh: Any) -> Any:
            # An already built native mesh (or a PreparedCad's) is used as is.
            if isinstance(mesh, _native.Mesh):
                return mesh
            built = getattr(mesh, "mesh", None)
            return built if isinstance(built, _native.Mesh) else native_mesh(mesh)

        # Rays exactly in the end planes would graze the end faces: stay half a pitch inside.
        x_min, x_max = x_min + 0.5 * resolution_mm, x_max - 0.5 * resolution_mm
        g = CylGrid.covering(x_min, x_max, r_max, resolution_mm)
        stock = _native.Stock.from_mesh(native(part_mesh), x_min, x_max, g.n_phi, g.n_x, 2.0 * r_max)
        nominal = _native.Stock.from_mesh(native(cad_mesh), x_min, x_max, g.n_phi, g.n_x, 2.0 * r_max).radii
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
        return float(dv.sum() * self.stock.d_phi * self.stock.dx)

    def figures(self) -> dict[str, float]:
        """True remaining excess (max), gouge (max depth below nominal), removed fraction."""
        r = self.stock.radii
        d = r - self.nominal
        remaining = self.excess_volume_mm3()
        jg, ig = np.unravel_index(int(np.argmin(d)), d.shape)
        je, ie = np.unravel_index(int(np.argmax(d)), d.shape)
        phi, x = self.stock.phi, self.stock.x
        return {
            "true_max_excess_mm": float(max(d.max(), 0.0)),
            "true_max_excess_at_x_phi": [float(x[ie]), float(phi[je])],
            "true_max_gouge_mm": float(max(-d.min(), 0.0)),
            "true_max_gouge_at_x_phi": [float(x[ig]), float(phi[jg])],
            "true_remaining_excess_mm3": remaining,
            "true_removed_fraction": float(1.0 - remaining / self.initial_excess_mm3),
        }

    def mesh(self, step_mm: float) -> Any:
        """The stock's outer surface as a trimesh (part frame) at about ``step_mm``."""
        import trimesh

        st = self.stock
        r_max = float(st.radii.max())
        stride_t = max(1, int(round(step_mm / (r_max * st.d_phi))))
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
    """``u = b + g (x - x_ref) + c A``: the depth (mm) the robot falls short of a command along
    its tool axis, for a segment at part-frame axial position x (mm) cutting a chip section A
    (mm^2). ``b`` is the systematic offset (eye-to-hand and stage errors along the tool axis),
    ``g`` its drift along the part (a small rotation error of the eye-to-hand transform, since
    every line is presented at the same place in the cell and runs along x), ``c`` the
    compliance per mm^2 of chip."""

    b_mm: float = 0.0
    g_per_mm: float = 0.0
    c_mm_per_mm2: float = 0.0
    x_ref_mm: float = 0.0
    n_samples: int = 0
    rms_mm: float = 0.0
    x_span_mm: tuple[float, float] = (-math.inf, math.inf)  # the drift is not extrapolated beyond the samples

    @property
    def standard_error_mm(self) -> float:
        """Standard error of the fitted level: the residual RMS over the square root of the
        number of samples, at least 5 um (the scanner's calibration uncertainty)."""
        return max(self.rms_mm / math.sqrt(max(self.n_samples, 1)), 0.005)

    def predict(self, chip_mm2: Any, x_mm: Any) -> Any:
        """Predicted under-cut (mm) at chip ``chip_mm2`` and axial position ``x_mm``."""
        x = np.clip(np.asarray(x_mm, dtype=np.float64), self.x_span_mm[0], self.x_span_mm[1])
        return self.b_mm + self.g_per_mm * (x - self.x_ref_mm) + self.c_mm_per_mm2 * np.asarray(chip_mm2)


def fit_undercut(samples: list[tuple[float, float, float, int]], min_spread_mm2: float = 0.5,
                 min_spread_x_mm: float = 10.0, drift: bool = True) -> UndercutModel:
    """Robust weighted least squares of ``u = b + g (x - x_ref) + c A`` over (A mm^2, x mm,
    u mm, n_points) samples: weights sqrt(n), Huber reweighting; ``c`` (``g``) is held at 0 when
    the chips (the positions) spread too little to tell it apart from ``b``; ``c`` is never
    negative (a robot does not cut deeper for a bigger chip). The fit is
    ``cvrepair::repair_loop::undercut``."""
    if not samples:
        return UndercutModel()
    from cvrepair_rs import _native

    d = _native.fit_undercut(np.asarray(samples, dtype=np.float64).reshape(-1, 4), min_spread_mm2, min_spread_x_mm, drift)
    return UndercutModel(float(d["b_mm"]), float(d["g_per_mm"]), float(d["c_mm_per_mm2"]), float(d["x_ref_mm"]),
                         int(d["n_samples"]), float(d["rms_mm"]), (float(d["x_span_mm"][0]), float(d["x_span_mm"][1])))

# ----------------------------------------------------------------------------- prediction

@dataclass
class Prediction:
    """The ideal cut of a plan into the loop's model of the measured stock. Segments are the
    pieces between consecutive points of each pass, numbered in cutting order."""

    grid: CylGrid
    radii_after: np.ndarray  # (n_phi, n_x) predicted surface radius, mm
    owner: np.ndarray  # (n_phi, n_x) global index of the segment that shaped the cell last, -1 none
    depth: np.ndarray  # (n_phi, n_x) radial depth that segment removed there, mm
    segment_pass: np.ndarray  # (n_segments,) pass index of each segment
    chip_mm2: np.ndarray  # (n_segments,) removed volume / segment length, mm^2
    segment_x_mm: np.ndarray  # (n_segments,) axial position of each segment's midpoint, mm
    segment_start: np.ndarray  # (n_segments, 3) tool tip at the start, part frame, mm
    segment_end: np.ndarray  # (n_segments, 3)
    segment_axis: np.ndarray  # (n_segments, 3) unit tool axis
    point_chip_mm2: list[np.ndarray]  # per pass, (n_points,) chip at each point (mean of its segments)
    lift_mm: np.ndarray  # (n_segments,) the ordering lift each segment was cut with

    def pass_of_cell(self) -> np.ndarray:
        """Pass index that shaped each cell last (-1 none)."""
        out = np.full(self.owner.shape, -1, dtype=np.int64)
        m = self.owner >= 0
        out[m] = self.segment_pass[self.owner[m]]
        return out


#: Chip-proportional lift of each segment in the prediction, mm per mm^2 of chip: a tiny
#: stand-in for the robot's compliance, so that where two passes overlap the cell is credited to
#: the one with the smaller chip, which really cuts deeper there (see :func:`predict_cut`).
ORDERING_LIFT_MM_PER_MM2 = 0.004


def predict_cut(grid: CylGrid, radii_before: np.ndarray, passes: list[LoopPass], cutter: Any,
                min_depth_mm: float = 0.001) -> Prediction:
    """Cut ``passes`` (part frame, exact transforms) segment by segment into a height field of
    ``radii_before`` on ``grid`` (mm) in one native call (``_native.predict_cut``, the
    algorithm of :func:`_predict_cut_reference`, which it equals to rounding): the predicted
    surface, the segment that lowered each cell last (by more than ``min_depth_mm``) and by how
    much, and each segment's chip section (removed volume per unit length, mm^2), each segment
    lifted by :data:`ORDERING_LIFT_MM_PER_MM2` times the chip of the one before it (at most
    0.05 mm). See :func:`_predict_cut_reference` for the reasons."""
    pts = [np.ascontiguousarray(ps.points_P, dtype=np.float64) for ps in passes]
    axes = np.ascontiguousarray(np.array([np.asarray(ps.axis_P, dtype=np.float64) for ps in passes]).reshape(-1, 3))
    out = _native.predict_cut(grid.x0, grid.x0 + grid.dx * (grid.n_x - 1), np.ascontiguousarray(radii_before, dtype=np.float64),
                              pts, axes, str(cutter.kind), float(cutter.radius_mm), float(cutter.length_mm),
                              tolerance_mm=0.02, min_depth_mm=min_depth_mm, lift_per_mm2=ORDERING_LIFT_MM_PER_MM2,
                              max_lift_mm=0.05)
    return Prediction(grid, out["radii_after"], out["owner"], out["depth"], out["segment_pass"], out["chip_mm2"],
                      out["segment_x_mm"], out["segment_start"], out["segment_end"], out["segment_axis"],
                      list(out["point_chip_mm2"]), out["lift_mm"])


def _predict_cut_reference(grid: CylGrid, radii_before: np.ndarray, passes: list[LoopPass], cutter: Any,
                           min_depth_mm: float = 0.001) -> Prediction:
    """Cut ``passes`` (part frame, exact transforms) segment by segment into a height field of
    ``radii_before`` on ``grid``: the predicted surface, the segment that lowered each cell last
    (by more than ``min_depth_mm``) and by how much, and each segment's chip section (removed
    volume per unit length, mm^2).

    Each segment is lifted along its axis by :data:`ORDERING_LIFT_MM_PER_MM2` times the chip of
    the segment before it (at most ~0.05 mm), as a compliant robot's would be: where a line with
    a big chip and an overlapping line with a small one reach the same planned depth, the small
    chip really cuts deeper, and the rescan there shows that line's under-cut, not the other's.
    The lift is subtracted again in :attr:`Prediction.lift` bookkeeping (``radii_after`` is the
    lifted surface; the loop adds the owner's lift back when it estimates the under-cut)."""
    hf = _native.Stock.from_radii(grid.x0, grid.x0 + grid.dx * (grid.n_x - 1), np.ascontiguousarray(radii_before))
    owner = np.full(radii_before.shape, -1, dtype=np.int64)
    depth = np.zeros(radii_before.shape)
    seg_pass: list[int] = []
    seg_x: list[float] = []
    seg_lift: list[float] = []
    seg_geom: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    chips: list[float] = []
    point_chips: list[np.ndarray] = []
    prev = hf.radii
    for k, ps in enumerate(passes):
        pts = np.asarray(ps.points_P, dtype=np.float64)
        ax = np.asarray(ps.axis_P, dtype=np.float64)
        ax = ax / np.linalg.norm(ax)
        c_seg = np.zeros(max(len(pts) - 1, 0))
        last_chip = 0.0
        for i in range(len(pts) - 1):
            lift = min(ORDERING_LIFT_MM_PER_MM2 * last_chip, 0.05)
            shift = -ax * lift
            eng = hf.cut_engaged(pts[i] + shift, pts[i + 1] + shift, ax, cutter, 0.02)
            length = float(np.linalg.norm(pts[i + 1] - pts[i]))
            c_seg[i] = eng["volume_mm3"] / length if length > 1e-9 else 0.0
            last_chip = c_seg[i]
            if eng["rays_cut"]:
                now = hf.radii
                lowered = (prev - now) > min_depth_mm
                owner[lowered] = len(chips)
                depth[lowered] = (radii_before - now)[lowered]
                prev = now
            seg_pass.append(k)
            chips.append(float(c_seg[i]))
            seg_x.append(0.5 * float(pts[i, 0] + pts[i + 1, 0]))
            seg_lift.append(lift)
            seg_geom.append((pts[i], pts[i + 1], ax))
        pc = np.zeros(len(pts))
        if len(c_seg):
            pc[:-1] += c_seg
            pc[1:] += c_seg
            pc[1:-1] *= 0.5
        point_chips.append(pc)
    geom = np.array([np.concatenate(g) for g in seg_geom]).reshape(-1, 9)
    return Prediction(grid, prev, owner, depth, np.asarray(seg_pass, dtype=np.int64), np.asarray(chips),
                      np.asarray(seg_x), geom[:, 0:3], geom[:, 3:6], geom[:, 6:9], point_chips, np.asarray(seg_lift))


# ----------------------------------------------------------------------------- the loop

@dataclass
class IterationRecord:
    """Everything one iteration saw and did (mm, mm^3, s). Iteration 0 is the inspection
    before any milling; ``true_*`` figures come from the simulator's stock when available."""

    iteration: int
    measured_max_excess_mm: float
    measured_excess_mm3: float
    n_passes: int = 0
    layer: int | None = None  # the plan's layer cut in this iteration
    finishing: bool | None = None  # whether that layer is the finishing pass
    target_offset_mm: float | None = None
    cycle_time_s: float = 0.0
    removed_mm3: float | None = 0.0  # as the robot's records report it; None when no record says
    undercut_b_mm: float | None = None
    undercut_c_mm_per_mm2: float | None = None
    undercut_g_per_mm: float | None = None
    undercut_rms_mm: float | None = None
    compensation_mm: list[float] = field(default_factory=list)
    pass_undercut_mm: list[dict[str, float]] = field(default_factory=list)
    prediction_rms_mm: float | None = None  # rescan vs predicted surface over the cut cells
    measurement_noise_mm: float | None = None  # std of one smoothed cell of the measured field
    measurement_threshold_mm: float | None = None
    measured_residual_mm3: float | None = None  # signed volume of the measured deviation over the region
    measured_residual_std_mm3: float | None = None  # its standard error from the rescan's scatter
    measurement_bias_mm: float | None = None
    true_max_excess_mm: float | None = None
    true_max_gouge_mm: float | None = None
    true_max_gouge_at_x_phi: list[float] | None = None
    true_max_excess_at_x_phi: list[float] | None = None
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
    samples: list[tuple[float, float, float, int, int]] = field(default_factory=list)  # (A, x, u, n, iteration)
    #: Whether the last rescan confirms the removal goal: its residual plus two standard errors
    #: within the volume ``min_removed_fraction`` lets remain (None: the loop did not get there).
    removal_goal_confirmed: bool | None = None
    removal_goal_mm3: float | None = None

    def to_json(self) -> dict[str, Any]:
        return {
            "converged": self.converged,
            "reason": self.reason,
            "removal_goal_mm3": self.removal_goal_mm3,
            "removal_goal_confirmed": self.removal_goal_confirmed,
            "iterations": [it.to_json() for it in self.iterations],
            "undercut_model": {"b_mm": self.undercut.b_mm, "g_per_mm": self.undercut.g_per_mm,
                               "c_mm_per_mm2": self.undercut.c_mm_per_mm2, "x_ref_mm": self.undercut.x_ref_mm,
                               "n_samples": self.undercut.n_samples, "rms_mm": self.undercut.rms_mm},
            "cycle_time_s": float(sum(it.cycle_time_s for it in self.iterations)),
        }


Measure = Callable[[Any], tuple[np.ndarray, np.ndarray]]
Planner = Callable[[CylGrid, np.ndarray, np.ndarray], PlanOutcome]
Mill = Callable[[list[LoopPass], Any], list[Any]]
Rescan = Callable[[], Any]


def _beyond_span(x_mm: np.ndarray, span: tuple[float, float]) -> np.ndarray:
    """Distance (mm) of each axial position outside ``span`` (0 inside)."""
    lo, hi = span
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return np.zeros_like(x_mm)
    return np.maximum(np.maximum(lo - x_mm, x_mm - hi), 0.0)


def _shift_pass(ps: LoopPass, depth_mm: np.ndarray) -> LoopPass:
    """The pass commanded ``depth_mm`` (per point) deeper along its robot-frame tool axis."""
    axes = ps.axes_R / np.linalg.norm(ps.axes_R, axis=1, keepdims=True)
    return LoopPass(ps.layer, ps.line, ps.finishing, ps.theta_rad, ps.points_P, ps.axis_P,
                    ps.points_R + np.asarray(depth_mm)[:, None] * axes, ps.axes_R, ps.feed_mm_min, ps.spindle_rpm)


def densify(ps: LoopPass, max_len_mm: float) -> LoopPass:
    """The same pass with points inserted so no segment is longer than ``max_len_mm`` (linear in
    both frames: the part-to-robot map is rigid, so it commutes with the interpolation)."""
    pts = np.asarray(ps.points_P, dtype=np.float64)
    n_sub = np.maximum(1, np.ceil(np.linalg.norm(np.diff(pts, axis=0), axis=1) / max_len_mm).astype(int))
    if np.all(n_sub == 1):
        return ps

    def interp(a: np.ndarray | None) -> np.ndarray | None:
        if a is None:
            return None
        a = np.asarray(a, dtype=np.float64)
        out = [a[:1]]
        for k, m in enumerate(n_sub):
            t = (np.arange(1, m + 1) / m).reshape((-1,) + (1,) * (a.ndim - 1))
            out.append(a[k] + t * (a[k + 1] - a[k]))
        return np.concatenate(out)

    axes = interp(ps.axes_R)
    axes = axes / np.linalg.norm(axes, axis=1, keepdims=True)
    return LoopPass(ps.layer, ps.line, ps.finishing, ps.theta_rad, interp(pts), ps.axis_P, interp(ps.points_R), axes,
                    interp(ps.feed_mm_min), ps.spindle_rpm)


def run_loop(*, rescan: Rescan, measure: Measure, planner: Planner, mill: Mill, nominal: Callable[[CylGrid], np.ndarray],
             region: Callable[[CylGrid], np.ndarray], x_range: tuple[float, float], r_max: float,
             params: LoopParams | None = None, truth: StockTruth | None = None,
             first_measurement: tuple[np.ndarray, np.ndarray] | None = None,
             progress: Callable[[str], None] | None = None) -> LoopResult:
    """Run the loop (see the module docstring) with the stages given as callables:

    - ``rescan()`` -> a scan of the current stock; ``measure(scan)`` -> (points_P (N, 3),
      signed deviation from the CAD (N,), mm, + outward);
    - ``planner(grid, nominal_radius, excess)`` -> :class:`PlanOutcome` cutting ``excess``
      (mm above ``nominal_radius``) away;
    - ``mill(passes, cutter)`` -> per-pass records (the robot's real cut; ``removed_mm3`` read
      when a record has it);
    - ``nominal(grid)`` / ``region(grid)`` -> the CAD radius and the repair region on a grid
      whose rows start at phi = 0.

    ``first_measurement`` (points, deviation) skips the first rescan (the inspection scan).
    :meth:`cvrepair_rs.devices.CellDevices.loop_stages` gives ``rescan`` and ``mill`` from a
    cell's devices (the simulator's, a recording's or a real cell's; docs/devices.md).
    """
    p = params or LoopParams()
    say = progress or (lambda _msg: None)
    grid0 = CylGrid.covering(x_range[0], x_range[1], r_max, p.plan_grid_mm)
    reg0 = region(grid0)
    if not reg0.any():
        raise InputError("repair loop: the repair region is empty (no excess defect to repair)")
    # Start the planning grid's rows half a turn away from the region's centre, so the region
    # never straddles the seam at phi0 (a planner sees one contiguous patch).
    rows = np.flatnonzero(reg0.any(axis=1))
    ang = rows * grid0.dphi
    centre = math.atan2(float(np.sin(ang).mean()), float(np.cos(ang).mean()))
    shift = int(round((centre - math.pi) / grid0.dphi)) % grid0.n_phi
    grid = grid0.rolled(shift)
    nom, reg = np.roll(nominal(grid0), -shift, axis=0), np.roll(reg0, -shift, axis=0)
    pgrid = CylGrid.covering(x_range[0], x_range[1], r_max, p.prediction_resolution_mm)
    pnom = nominal(pgrid)
    samples: list[tuple[float, float, float, int]] = []
    sample_iter: list[int] = []
    model = UndercutModel()
    records: list[IterationRecord] = []
    prediction: Prediction | None = None
    last_passes: list[LoopPass] = []
    last_seg_comp = np.zeros(0)
    all_pass_records: list[Any] = []
    first_passes: list[LoopPass] = []
    converged, reason = False, "pass budget spent"
    pts = dev = None
    initial_residual = 1e-9
    finish = p.finish_margin_mm
    cutter_radius = 0.0
    for it in range(p.max_iterations + 1):
        t0 = time.perf_counter()
        if it == 0 and first_measurement is not None:
            pts, dev = first_measurement
        else:
            say(f"iteration {it}: rescan and identify")
            pts, dev = measure(rescan())
        field_m = measure_field(grid, pts, dev, reg, p.measure_cell_mm, p.tolerance_mm)
        excess = field_m.excess
        area = (nom + 0.5 * excess) * grid.dphi * grid.dx
        rec = IterationRecord(it, field_m.max_excess_mm, float((excess * area).sum()))
        rec.measurement_noise_mm, rec.measurement_threshold_mm = field_m.noise_mm, field_m.threshold_mm
        rec.measured_residual_mm3, rec.measurement_bias_mm = field_m.residual_mm3, field_m.bias_mm
        rec.measured_residual_std_mm3 = field_m.residual_std_mm3
        if it == 0:
            initial_residual = max(field_m.residual_mm3, 1e-9)
            # A target ``finish`` above the nominal surface leaves about finish x area of stock
            # by design; it must stay well inside the removal goal, or meeting the goal would
            # rest on the compensation overshooting the target (and on a rescan that cannot see
            # a few micrometres over the whole region).
            goal_mm3 = (1.0 - p.min_removed_fraction) * initial_residual
            finish = p.finish_margin_mm
            if field_m.region_area_mm2 > 0:
                finish = min(finish, 0.5 * goal_mm3 / field_m.region_area_mm2)
        # Estimate the previous plan's under-cut against its prediction, segment by segment:
        # the rescanned minus predicted radius over the cells each segment shaped last, plus
        # the compensation that segment was given.
        if prediction is not None:
            j, i, ok = pgrid.cells_of(pts)
            r_meas = pnom[j, i] + dev
            diff = r_meas - prediction.radii_after[j, i]
            own = np.where(ok, prediction.owner[j, i], -1)
            cut_mask = own >= 0
            rec.prediction_rms_mm = float(np.sqrt(np.mean(diff[cut_mask] ** 2))) if cut_mask.any() else None
            # Only where the plan meant to remove clearly more than the robot is expected to fall
            # short by: where the tool really missed the stock, the rescan shows the stock, not
            # the tool, and the under-cut would read too small.
            min_depth = max(p.min_estimation_depth_mm, 1.5 * max(model.b_mm, 0.0) + 0.05)
            cut_mask &= prediction.depth[j, i] > min_depth
            # ... and only under the middle of the flat of the cutter, where a sideways shift of
            # the tool (its lateral deflection, a lateral eye-to-hand error) changes nothing.
            sid_all = np.where(cut_mask, own, 0)
            a0, a1, ax = (prediction.segment_start[sid_all], prediction.segment_end[sid_all],
                          prediction.segment_axis[sid_all])
            feed = a1 - a0
            lat = np.cross(ax, feed)
            lat /= np.maximum(np.linalg.norm(lat, axis=1, keepdims=True), 1e-12)
            lateral = np.abs(np.einsum("ij,ij->i", pts - a0, lat))
            cut_mask &= lateral <= p.estimation_band * cutter_radius
            order = np.argsort(own[cut_mask], kind="stable")
            seg_ids, starts, counts = np.unique(own[cut_mask][order], return_index=True, return_counts=True)
            dsorted = diff[cut_mask][order]
            per_pass: dict[int, list[float]] = {}
            for sid, st, cnt in zip(seg_ids, starts, counts):
                if cnt < p.min_segment_points:
                    continue
                u = float(np.median(dsorted[st:st + cnt])) + float(last_seg_comp[sid]) + float(prediction.lift_mm[sid])
                samples.append((float(prediction.chip_mm2[sid]), float(prediction.segment_x_mm[sid]), u, int(cnt)))
                sample_iter.append(it)
                per_pass.setdefault(int(prediction.segment_pass[sid]), []).append(u)
            for k, us in sorted(per_pass.items()):
                ps = last_passes[k]
                rec.pass_undercut_mm.append({"layer": ps.layer, "line": ps.line, "finishing": ps.finishing,
                                             "undercut_mm": float(np.median(us)), "n_segments": len(us)})
            model = fit_undercut(samples, drift=p.fit_drift)
            rec.undercut_b_mm, rec.undercut_c_mm_per_mm2 = model.b_mm, model.c_mm_per_mm2
            rec.undercut_g_per_mm, rec.undercut_rms_mm = model.g_per_mm, model.rms_mm
        if truth is not None:
            for k, v in truth.figures().items():
                setattr(rec, k, v)
        records.append(rec)
        residual_ok = field_m.residual_mm3 <= (1.0 - p.min_removed_fraction) * initial_residual
        goal_confirmed = field_m.residual_mm3 + 2.0 * field_m.residual_std_mm3 <= (1.0 - p.min_removed_fraction) * initial_residual
        if rec.measured_max_excess_mm <= p.tolerance_mm and residual_ok and it > 0:
            converged, reason = True, (f"measured excess {rec.measured_max_excess_mm:.3f} mm <= tolerance {p.tolerance_mm} mm, "
                                       f"residual {field_m.residual_mm3:.1f} +- {field_m.residual_std_mm3:.1f} mm^3 <= "
                                       f"{100 * (1 - p.min_removed_fraction):.0f} % of the first inspection's "
                                       f"{initial_residual:.1f} mm^3")
            if not goal_confirmed:
                # Said, not hidden: the stop follows the measured residual, but this rescan's
                # scatter cannot tell the goal's volume from none.
                reason += (f"; this rescan cannot confirm the removal goal: the residual's 2-std uncertainty "
                           f"{2 * field_m.residual_std_mm3:.1f} mm^3 is not inside the {goal_mm3:.1f} mm^3 it allows")
            rec.wall_time_s = time.perf_counter() - t0
            break
        if rec.measured_max_excess_mm <= 0.5 * p.tolerance_mm and it == 0:
            converged, reason = True, "nothing to repair"
            break
        if it == p.max_iterations:
            rec.wall_time_s = time.perf_counter() - t0
            break
        offset = p.first_pass_offset_mm if not samples else finish
        rec.target_offset_mm = offset
        target_excess = np.maximum(excess - offset, 0.0)
        if not (target_excess > 0).any():
            # Within the offset but above tolerance: aim at the finishing margin directly.
            offset = finish
            rec.target_offset_mm = offset
            target_excess = np.maximum(excess - offset, 0.0)
        if not (target_excess > 0).any():
            # Every cell is below the noise threshold but together they still hold too much:
            # a skim pass over the region where the smoothed field is above the target.
            target_excess = np.where(reg, np.maximum(field_m.smoothed - offset, 0.0), 0.0)
        say(f"iteration {it + 1}: plan (target nominal + {offset:.3f} mm)")
        outcome = planner(grid, nom + offset, target_excess)
        if not outcome.passes:
            within = rec.measured_max_excess_mm <= p.tolerance_mm
            converged = within and residual_ok
            reason = (f"the planner found nothing more to cut; measured excess {rec.measured_max_excess_mm:.3f} mm "
                      f"({'within' if within else 'above'} the tolerance {p.tolerance_mm} mm), residual "
                      f"{field_m.residual_mm3:.1f} +- {field_m.residual_std_mm3:.1f} mm^3 "
                      f"({'within' if residual_ok else 'above'} {100 * (1 - p.min_removed_fraction):.0f} % of the first "
                      f"inspection's {initial_residual:.1f} mm^3)")
            rec.wall_time_s = time.perf_counter() - t0
            break
        cutter_radius = float(outcome.cutter.radius_mm)
        # Layer by layer, as the paper mills: only the plan's first layer is cut before the next
        # rescan, so every pass meets the stock that was measured (its chip is predictable and
        # its under-cut observable) and the next layer is planned on what is really there.
        layers = sorted({ps.layer for ps in outcome.passes})
        # The loop's own model of the measured stock, on the finer prediction grid.
        pex = measure_field(pgrid, pts, dev, region(pgrid), p.measure_cell_mm, p.tolerance_mm, smooth_cells=False).excess
        layer0 = layers[0]
        passes = [densify(ps, p.segment_mm) for ps in outcome.passes if ps.layer == layer0]
        prediction = predict_cut(pgrid, pnom + pex, passes, outcome.cutter)
        if len(layers) > 1 and float(prediction.depth.max(initial=0.0)) < p.min_layer_depth_mm:
            # A roughing layer that would only skim what the last one under-cut: go on to the
            # next layer (the finishing pass takes it in its stride).
            layer0 = layers[1]
            passes = [densify(ps, p.segment_mm) for ps in outcome.passes if ps.layer == layer0]
            prediction = predict_cut(pgrid, pnom + pex, passes, outcome.cutter)
        length_all = sum(float(np.linalg.norm(np.diff(ps.points_P, axis=0), axis=1).sum()) for ps in outcome.passes)
        length_cut = sum(float(np.linalg.norm(np.diff(ps.points_P, axis=0), axis=1).sum()) for ps in passes)
        cycle_time = float(outcome.cycle_time_s) * (length_cut / length_all if length_all > 0 else 1.0)
        # Compensation per point from the under-cut model at the chip the prediction expects
        # there (so a line that meets more material where the last one under-cut is pushed
        # deeper there), clamped to [0, max_compensation_mm].
        comp_pts: list[np.ndarray] = []
        commanded = []
        for k, ps in enumerate(passes):
            c = np.zeros(len(ps.points_R))
            if p.compensation and samples:
                # Held back by the model's own scatter: a compensation that is too small leaves
                # material for the next rescan to see; one that is too large gouges.
                chip = prediction.point_chip_mm2[k]
                u_pred = model.predict(chip, np.asarray(ps.points_P)[:, 0])
                c = p.compensation_gain * u_pred - p.compensation_safety * model.standard_error_mm
                # Where the pass meets no material (it runs over a surface already at the
                # target) a deeper command buys nothing and risks a gouge: only ever raise there.
                # It is lifted by ``air_lift_mm`` there too: the rim of a slightly tilted flat end
                # mill (an eye-to-hand rotation error) dips below its centre, and it would do so
                # on the finished surface around the repair, where the lines run out.
                c = np.where(chip < p.min_chip_mm2, np.minimum(c, 0.0) - p.air_lift_mm, c)
                # The under-cut model's level was measured about x_ref over an axial span; an
                # eye-to-hand rotation error tilts the part's axis in the robot frame, so a line
                # drifts deeper by up to tan(allowance) per mm away from there. Where the line
                # runs over a finished surface (no chip: its lead-in/out) lifting costs nothing:
                # lift by the whole drift from x_ref. Where it cuts, only beyond the measured
                # span (the next rescan measures it there).
                x_pts = np.asarray(ps.points_P)[:, 0]
                rate = math.tan(math.radians(p.rotation_allowance_deg))
                # (Only at air points whose neighbours are in air too, so the ramp up lies wholly
                # over the finished surface and leaves no material at the end of the cut.)
                air = chip < p.min_chip_mm2
                deep_air = air & np.r_[air[1:], True] & np.r_[True, air[:-1]]
                drift = np.where(deep_air, np.abs(x_pts - model.x_ref_mm), _beyond_span(x_pts, model.x_span_mm))
                c = c - rate * drift
                c = np.clip(c, -p.max_compensation_mm, p.max_compensation_mm)
            comp_pts.append(c)
            commanded.append(_shift_pass(ps, c) if np.any(c != 0.0) else ps)
        seg_comp = np.concatenate([0.5 * (c[:-1] + c[1:]) for c in comp_pts]) if comp_pts else np.zeros(0)
        comp = [float(c.mean()) if c.size else 0.0 for c in comp_pts]
        say(f"iteration {it + 1}: mill {len(commanded)} passes")
        pass_recs = mill(commanded, outcome.cutter)
        all_pass_records.append(pass_recs)
        rec.n_passes = len(commanded)
        rec.cycle_time_s = cycle_time
        rec.layer = int(layer0)
        rec.finishing = bool(all(ps.finishing for ps in passes))
        removed = [float(r.removed_mm3) for r in pass_recs if getattr(r, "removed_mm3", None) is not None]
        rec.removed_mm3 = float(sum(removed)) if len(removed) == len(pass_recs) else None
        rec.compensation_mm = comp
        last_passes, last_seg_comp = passes, seg_comp
        if not first_passes:
            first_passes = list(passes)
        rec.wall_time_s = time.perf_counter() - t0
    confirmed = goal_confirmed if records and records[-1].iteration > 0 else None
    return LoopResult(records, converged, reason, model, prediction, pts, dev, all_pass_records, first_passes,
                      [(*smp, it_of) for smp, it_of in zip(samples, sample_iter)], confirmed,
                      (1.0 - p.min_removed_fraction) * initial_residual if records else None)


__all__ = ["LoopParams", "StockTruth", "LoopPass", "PlanOutcome", "UndercutModel", "Prediction",
           "IterationRecord", "LoopResult", "run_loop", "predict_cut", "fit_undercut", "measure_field", "MeasuredField",
           "region_from_defects", "LoopGeometry", "loop_geometry"]

