"""Repair tool paths (O.4): defect -> height field -> layered path -> checks -> feed -> exports.

Frames (CONVENTIONS): the path is generated in the part frame P; at stage angle theta a part
point is at ``p_T = T_table_stage @ Rx(theta) @ T_stage_part0 @ p_P`` in the table frame and at
``p_R = T_robot_table @ p_T`` in the robot frame. Lengths mm, angles rad, feeds mm/min in files
(mm/s inside the scheduler), times s.

The stage runs in the Rust core (``cvrepair::plan``, docs/planning.md): height field, layered path,
gouge / coverage / collision checks, feed schedule, robot-frame mapping, G-code and TCP CSV. This
module is its skin: the parameters (pydantic), reading defects.json and the defects' point clouds,
the CAD, the call, the files and the figure.

Defect input (the seam with ``identify``): ``defects.json`` (per CONVENTIONS: per defect ``kind``,
``bbox_min_mm``/``bbox_max_mm`` in P, plus ``registration.T_stage_part0``) and each defect's point
cloud, the PLY its ``point_cloud`` key names beside defects.json (part frame; identify writes
``defect_NN.ply``), or ``defect_points.ply`` there. :func:`height_field_from_points` turns the
points into the height field ``h(phi, x)`` over the nominal CAD radius
(:class:`cvrepair_rs.grid.HeightField`), which :func:`plan_height_field` plans. The repair loop
calls :func:`plan_height_field` directly with its remaining-excess field.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from cvrepair_rs import _native
from cvrepair_rs.errors import InputError, PlanningError, refusal_reason
from cvrepair_rs.frames import Rx, check_transform
from cvrepair_rs.grid import CylGrid, HeightField
from cvrepair_rs.io import atomic_path, atomic_write, native_mesh, write_json

DEFECT_POINTS_FILE = "defect_points.ply"


class NothingToCut(PlanningError):
    """There is nothing to mill: not an error of the input but a result, told apart from a
    failed plan by its class and its ``reason`` code (one of the class constants), never by the
    message text."""

    #: defects.json lists no "excess" defect (no defects at all, or only missing material)
    NO_EXCESS_DEFECT = "no_excess_defect"
    #: the height field's largest excess is at or below ``coverage_tol_mm`` (the core's
    #: ``PlanError::NothingToCut``; fields ``max_excess_mm``, ``tolerance_mm``)
    BELOW_COVERAGE_TOLERANCE = "nothing_to_cut"

    def __init__(self, message: str, reason: str, fields_json: str | None = None) -> None:
        super().__init__(message)
        self.reason = reason
        self.fields_json = fields_json if fields_json is not None else "{}"


class PlanParams(BaseModel):
    """Tool-path, tool, cell and kinematic parameters (mm, rad, s; feeds per the names)."""

    model_config = ConfigDict(extra="forbid")

    cutter_kind: Literal["flat", "ball"] = Field("flat", description="end mill shape")
    cutter_radius_mm: float = Field(6.35, gt=0, description="cutter radius (the paper's 1/2 inch end mill)")
    flute_length_mm: float = Field(20.0, gt=0, description="cutting length from the tip")
    flutes: int = Field(2, ge=1, le=16, description="number of teeth")
    spindle_rpm: float = Field(8000.0, gt=0, description="spindle speed, rev/min")
    fz_mm: float = Field(0.05, gt=0, description="chip load, mm per tooth; feed limit = fz x flutes x rpm")
    layer_depth_mm: float = Field(5.0, gt=0, description="max radial depth per roughing layer, a_p (paper: 5 mm)")
    stepover_mm: float = Field(6.35, gt=0, description="roughing stepover (<= cut width; paper: cutter radius)")
    finishing_allowance_mm: float = Field(0.5, ge=0, description="stock left by roughing for the final pass")
    coverage_tol_mm: float = Field(0.05, gt=0, description="material allowed above nominal after the path")
    gouge_tol_mm: float = Field(0.01, ge=0, description="allowed penetration of the cutter into the nominal CAD")
    lead_radius_mm: float = Field(3.0, gt=0, description="quarter-arc lead-in/out radius")
    clearance_mm: float = Field(5.0, gt=0, description="link clearance above the highest stock")
    grid_mm: float = Field(0.5, gt=0, description="height-field cell size along x and along the arc")
    margin_mm: float = Field(4.0, ge=0, description="grid margin beyond the defect bbox + cutter + lead")
    defect_threshold_mm: float = Field(0.15, ge=0, description="filtered height above nominal that counts as defect")
    smoothing_mm: float = Field(1.0, ge=0, description="half-width of the box filter on binned points")
    spike_reject_mm: float = Field(1.0, gt=0, description="points this far off the smoothed field are ignored")
    holder_radius_mm: float = Field(12.0, gt=0)
    holder_length_mm: float = Field(30.0, gt=0)
    spindle_radius_mm: float = Field(40.0, gt=0)
    spindle_length_mm: float = Field(100.0, gt=0)
    chuck_radius_mm: float = Field(45.0, gt=0, description="chuck body radius (stage frame, along -x_S from 0)")
    chuck_length_mm: float = Field(40.0, gt=0)
    chuck_clearance_mm: float = Field(2.0, ge=0, description="closest approach of the cutter to the chuck face")
    table_z_mm: float = Field(-120.0, description="table top height in the table frame")
    work_azimuth_rad: float = Field(math.pi / 2, description="where lines are cut, about +x_S from +y_S (pi/2 = top)")
    v_max_mm_s: tuple[float, float, float] = Field((250.0, 250.0, 250.0), description="robot Cartesian velocity limits")
    a_max_mm_s2: tuple[float, float, float] = Field((1500.0, 1500.0, 1500.0), description="robot Cartesian acceleration limits")
    rapid_mm_s: float = Field(150.0, gt=0, description="link traverse speed")
    stage_speed_rad_s: float = Field(1.0, gt=0, description="stage indexing speed")
    feed_grid_mm: float = Field(0.5, gt=0, description="arc-length spacing of the feed-scheduling grid")
    sampling_step_mm: float = Field(0.5, gt=0, description="link sampling step of the collision check (error bound)")
    max_passes: int = Field(500, ge=1, description=(
        "a path of more passes is refused before it is generated: each pass costs about 0.06 s of checks and feed "
        "scheduling, and a count this high almost always means a layer depth or stepover in the wrong unit"))

    @field_validator("v_max_mm_s", "a_max_mm_s2")
    @classmethod
    def _positive(cls, v: tuple[float, float, float]) -> tuple[float, float, float]:
        if any(not (math.isfinite(x) and x > 0) for x in v):
            raise ValueError(f"every limit must be finite and > 0, got {v}")
        return v

    @property
    def feed_max_mm_s(self) -> float:
        """Chip-load feed limit f_z x flutes x n, mm/s."""
        return self.fz_mm * self.flutes * self.spindle_rpm / 60.0


def height_field_from_points(
    points_P: np.ndarray,
    cad_mesh: Any,
    bbox_min_mm: np.ndarray,
    bbox_max_mm: np.ndarray,
    params: PlanParams | None = None,
) -> HeightField:
    """Height field of the excess material seen in ``points_P`` (N, 3, part frame, mm) over the
    nominal radius of ``cad_mesh`` (trimesh, path or native Mesh, part frame), on a grid covering
    the defect's bbox plus cutter radius, lead and margin (``cvrepair::plan::height_field_from_points``:
    cell means smoothed and hole-filled by normalised convolution of ``smoothing_mm``, spikes
    beyond ``spike_reject_mm`` dropped, heights below ``defect_threshold_mm`` zeroed, the mask
    grown by one smoothing width).
    """
    p = params or PlanParams()
    pts = np.ascontiguousarray(points_P, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise InputError(f"defect points: expected a non-empty (N, 3) array in mm, got shape {pts.shape}")
    mesh = _native_cad(cad_mesh)
    grid, nominal, excess = _native.plan_height_field_from_points(
        pts, mesh, [float(v) for v in bbox_min_mm], [float(v) for v in bbox_max_mm], p.model_dump_json())
    return HeightField(CylGrid.from_native(grid), nominal, excess)


@dataclass
class CellFrames:
    """The transforms a plan needs: ``T_robot_table``, ``T_table_stage``, ``T_stage_part0``."""

    T_robot_table: np.ndarray
    T_table_stage: np.ndarray
    T_stage_part0: np.ndarray

    def T_robot_part(self, theta: float) -> np.ndarray:
        """Part -> robot at stage angle ``theta`` (rad)."""
        return self.T_robot_table @ self.T_table_stage @ Rx(theta) @ self.T_stage_part0


@dataclass
class ToolPath:
    """A planned, checked and scheduled repair path (see :func:`plan_height_field`).

    ``passes``: list of dicts (``layer``, ``finishing``, ``line``, ``theta_rad``, ``points_mm``
    (N,3) P, ``axis`` (3,) P, ``kinds``, ``points_R_mm`` (N,3) R, ``axes_R`` (N,3),
    ``feed_mm_min`` (N,), ``time_s`` (N,) from the pass start, ``schedule``); ``links`` likewise
    with per-point ``theta_rad`` and ``time_s``; ``checks`` the computed gouge, coverage and
    collision results; ``cycle_time_s``."""

    passes: list[dict[str, Any]]
    links: list[dict[str, Any]]
    checks: dict[str, Any]
    cycle_time_s: float
    params: PlanParams
    frames: CellFrames
    height_field: HeightField
    remaining_mm: np.ndarray
    report: dict[str, Any] = field(default_factory=dict)

    native: Any = None  # the core's PlannedPath: the files come from it

    # ------------------------------------------------------------------ exports
    def to_json(self) -> dict[str, Any]:
        """The ``toolpath.json`` content (CONVENTIONS): part-frame passes, the same in the robot
        frame, the checks, the roughing levels, the cycle time and the parameters."""
        return json.loads(self.native.toolpath_json())

    def gcode(self) -> str:
        """RS-274 for LinuxCNC: X Y Z = tool tip in the robot frame (mm), A = stage angle (deg);
        cuts in G94 with F in mm/min from the schedule, links moving linear and rotary axes
        together in G93 inverse time; comments name layer and pass."""
        return self.native.gcode()

    def tcp_csv(self) -> str:
        """CSV of robot TCP poses (robot frame R): position mm, orientation quaternion of the
        tool frame F (+z_F = tool axis from holder to tip, +x_F along the feed), stage angle,
        feed, time from the program start."""
        return self.native.tcp_csv()

    def figure(self, path: str | os.PathLike[str]) -> None:
        """PNG: the unwrapped defect height field with the passes over it (left) and the stock
        left above nominal after the path (right)."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        hf = self.height_field
        r = float(np.median(hf.nominal_radius_mm))
        ext = [hf.xs()[0], hf.xs()[-1], hf.phis()[0] * r, hf.phis()[-1] * r]
        fig, axes = plt.subplots(1, 2, figsize=(12, 5), constrained_layout=True)
        im = axes[0].imshow(hf.excess_mm, origin="lower", extent=ext, aspect="equal", cmap="viridis")
        fig.colorbar(im, ax=axes[0], label="excess above nominal (mm)")
        colors = plt.cm.autumn(np.linspace(0, 1, max(1, 1 + max(int(q["layer"]) for q in self.passes))))
        for q in self.passes:
            pts = q["points_mm"]
            phi = np.unwrap(np.arctan2(pts[:, 2], pts[:, 1]))
            axes[0].plot(pts[:, 0], phi * r, "-", lw=1.0, color=colors[int(q["layer"])])
        axes[0].set(title=f"passes on the part ({len(self.passes)} passes, {self.cycle_time_s:.0f} s)", xlabel="x_P (mm)",
                    ylabel="arc R phi (mm)")
        im2 = axes[1].imshow(self.remaining_mm, origin="lower", extent=ext, aspect="equal", cmap="magma",
                             vmin=0, vmax=max(self.params.coverage_tol_mm * 2, float(self.remaining_mm.max())))
        fig.colorbar(im2, ax=axes[1], label="left above nominal (mm)")
        axes[1].set(title=f"after the path: max {self.checks['coverage']['max_remaining_mm']:.3f} mm", xlabel="x_P (mm)")
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=110, format="png")
        plt.close(fig)

    def write(self, out_dir: str | os.PathLike[str], *, figure: bool = True) -> dict[str, Path]:
        """Write ``toolpath.json``, ``toolpath.ngc`` (G-code), ``toolpath_tcp.csv`` and
        ``toolpath.png`` into ``out_dir`` (atomically); returns their paths."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        files = {"toolpath.json": out / "toolpath.json", "toolpath.ngc": out / "toolpath.ngc",
                 "toolpath_tcp.csv": out / "toolpath_tcp.csv"}
        write_json(files["toolpath.json"], self.to_json())
        with atomic_write(files["toolpath.ngc"], "w") as fh:
            fh.write(self.gcode())
        with atomic_write(files["toolpath_tcp.csv"], "w") as fh:
            fh.write(self.tcp_csv())
        if figure:
            files["toolpath.png"] = out / "toolpath.png"
            self.figure(files["toolpath.png"])
        return files


def _normalise_obstacle(o: Any) -> dict[str, Any]:
    """Accept the native dict form, or ``{"name", "mesh": trimesh | (V, F), "frame", "pose"}``."""
    if not isinstance(o, dict) or "name" not in o:
        raise InputError(f"obstacle: expected a dict with at least 'name' and a shape, got {type(o).__name__}")
    d = dict(o)
    if "mesh" in d:
        m = d.pop("mesh")
        v, f = (m if isinstance(m, tuple) else (m.vertices, m.faces))
        d["vertices"] = np.ascontiguousarray(v, dtype=np.float64)
        d["faces"] = np.ascontiguousarray(f, dtype=np.int64)
    if "pose" in d:
        d["pose"] = check_transform(np.asarray(d["pose"], float), f"obstacle {d['name']!r} pose")
    return d


def _native_call(fn: Any, *args: Any, **kwargs: Any) -> Any:
    """Call the native stage; its "nothing to cut" refusal becomes :class:`NothingToCut` (told
    by the refusal's reason code, with its fields)."""
    try:
        return fn(*args, **kwargs)
    except PlanningError as e:
        if refusal_reason(e) == NothingToCut.BELOW_COVERAGE_TOLERANCE:
            raise NothingToCut(str(e), NothingToCut.BELOW_COVERAGE_TOLERANCE, getattr(e, "fields_json", None)) from None
        raise


def _toolpath(core: Any, frames: CellFrames, p: PlanParams) -> ToolPath:
    grid, nominal, excess = core.height_field()
    rep = core.report()
    return ToolPath(passes=core.passes(), links=core.links(), checks=json.loads(core.checks_json()),
                    cycle_time_s=float(core.cycle_time_s), params=p, frames=frames,
                    height_field=HeightField(CylGrid.from_native(grid), nominal, excess),
                    remaining_mm=np.asarray(rep["remaining_mm"]), report=rep, native=core)


def _frames(T_robot_table: np.ndarray, T_table_stage: np.ndarray, T_stage_part0: np.ndarray) -> CellFrames:
    return CellFrames(check_transform(T_robot_table, "T_robot_table"), check_transform(T_table_stage, "T_table_stage"),
                      check_transform(T_stage_part0, "T_stage_part0"))


def plan_height_field(
    hf: HeightField,
    *,
    cad_mesh: Any,
    T_robot_table: np.ndarray,
    T_table_stage: np.ndarray,
    T_stage_part0: np.ndarray,
    params: PlanParams | None = None,
    obstacles: tuple | list = (),
    check_collisions: bool = True,
    cad_x_range_mm: tuple[float, float] | None = None,
) -> ToolPath:
    """Plan, check and schedule a repair path for the excess in ``hf`` (part frame), by
    ``cvrepair::plan::plan_height_field``.

    ``cad_mesh``: the nominal part (trimesh, path or native Mesh) in P; ``T_robot_table``,
    ``T_table_stage``, ``T_stage_part0``: the cell's transforms (4x4, mm); ``obstacles``: extra
    bodies (dicts: ``name``, ``frame`` "part"|"stage"|"table", ``pose`` 4x4, and a shape:
    ``box_half_extents_mm``, ``cylinder`` (half height, radius; local y axis) or ``mesh``).

    Raises :class:`NothingToCut` (``reason`` ``BELOW_COVERAGE_TOLERANCE``) when no excess lies
    above ``coverage_tol_mm``; :class:`PlanningError` when the path would need more than
    ``max_passes`` passes (before generating it), the defect cannot be reached, the path would gouge or
    leave material above tolerance, any move collides (naming the first: move, bodies, depth),
    or the feed limits are infeasible.
    """
    p = params or PlanParams()
    frames = _frames(T_robot_table, T_table_stage, T_stage_part0)
    cad_x = cad_x_range_mm if cad_x_range_mm is not None else _cad_x_range(cad_mesh)
    mesh = _native_cad(cad_mesh)
    obs = [_normalise_obstacle(o) for o in obstacles]
    core = _native_call(_native.plan_height_field, hf.grid.as_native(),
                        np.ascontiguousarray(hf.nominal_radius_mm, dtype=np.float64),
                        np.ascontiguousarray(hf.excess_mm, dtype=np.float64), mesh, frames.T_robot_table,
                        frames.T_table_stage, frames.T_stage_part0, p.model_dump_json(), obstacles=obs,
                        check_collisions=check_collisions, cad_x_range_mm=(float(cad_x[0]), float(cad_x[1])))
    return _toolpath(core, frames, p)


def _native_cad(cad_mesh: Any) -> Any:
    """The native mesh (part frame, mm) of ``cad_mesh``: itself, a PreparedCad's (built once for
    every stage), or one built from a path, trimesh or (vertices, faces)."""
    if isinstance(cad_mesh, _native.Mesh):
        return cad_mesh
    if isinstance(getattr(cad_mesh, "mesh", None), _native.Mesh):
        return cad_mesh.mesh
    return native_mesh(cad_mesh)


def _cad_x_range(cad_mesh: Any) -> tuple[float, float]:
    if hasattr(cad_mesh, "vertices"):
        v = np.asarray(cad_mesh.vertices)
    elif isinstance(cad_mesh, tuple):
        v = np.asarray(cad_mesh[0])
    elif isinstance(cad_mesh, (str, os.PathLike)):
        from cvrepair_rs.io import load_mesh

        v = load_mesh(cad_mesh)[0]
    else:
        return (-math.inf, math.inf)
    return float(v[:, 0].min()), float(v[:, 0].max())


def _excess_defects(doc: dict[str, Any], defects_path: Any = None, defect_index: int | None = None) -> list[dict[str, Any]]:
    """The "excess" defects of a defects.json document (all, or only ``defect_index``);
    :class:`NothingToCut` (``NO_EXCESS_DEFECT``) when there is none, InputError when the
    document's ``defects`` is not a list."""
    where = str(defects_path) if defects_path is not None else "defects.json"
    defects = doc.get("defects") if isinstance(doc, dict) else None
    if not isinstance(defects, list):
        raise InputError(f"{where}: \"defects\" is {type(defects).__name__}; expected a list of defects (CONVENTIONS)")
    if defect_index is not None:
        if not (-len(defects) <= defect_index < len(defects)):
            raise InputError(f"{where}: defect index {defect_index} out of range ({len(defects)} defects)")
        defects = [defects[defect_index]]
    if not all(isinstance(d, dict) for d in defects):
        raise InputError(f"{where}: every entry of \"defects\" must be an object")
    excess = [d for d in defects if d.get("kind") == "excess"]
    if not excess:
        kinds = sorted({str(d.get("kind")) for d in defects})
        have = f"{len(defects)} defects, kinds {kinds}; missing material cannot be repaired by milling" if defects else "no defects"
        raise NothingToCut(f"{where}: no excess defect in defects.json ({have}): nothing to repair",
                           NothingToCut.NO_EXCESS_DEFECT)
    return excess


def load_defect_points(defects_path: str | os.PathLike[str], defects_json: dict[str, Any] | None = None) -> np.ndarray:
    """Part-frame points (mm) of the excess defects of ``defects.json`` at ``defects_path``.

    identify writes each defect's points as the PLY its ``point_cloud`` key names, beside
    defects.json; those of every "excess" defect are concatenated. Without such keys,
    ``defect_points.ply`` beside defects.json is read."""
    from cvrepair_rs.io import read_json, read_ply

    here = Path(defects_path).parent
    doc = defects_json if defects_json is not None else read_json(defects_path, "defects")
    _excess_defects(doc, defects_path)
    clouds = []
    for d in doc.get("defects", []):
        if d.get("kind") == "excess" and d.get("point_cloud"):
            f = here / str(d["point_cloud"])
            if not f.exists():
                raise InputError(f"{f}: point cloud of defect {d.get('id', '?')} named in {defects_path} not found")
            clouds.append(read_ply(f)["points"])
    if clouds:
        return np.concatenate(clouds)
    ply = here / DEFECT_POINTS_FILE
    if not ply.exists():
        raise InputError(f"{ply}: defect point cloud not found (no \"point_cloud\" keys in {defects_path} either); "
                         f"identify writes them beside defects.json, or pass the part-frame points with --points")
    return read_ply(ply)["points"]


def plan(
    defects_json: dict[str, Any],
    handeye: dict[str, Any],
    cad_mesh: Any,
    *,
    params: PlanParams | None = None,
    obstacles: tuple | list = (),
    defect_points: np.ndarray | None = None,
    calibration: dict[str, Any] | None = None,
    defect_index: int | None = None,
    defects_path: str | os.PathLike[str] | None = None,
    cad_name: str | None = None,
) -> ToolPath:
    """Plan the repair of the excess defects of ``defects_json`` (CONVENTIONS, part frame).

    ``handeye`` gives ``T_robot_table``; ``calibration`` (calibration.json) ``T_table_stage``
    (identity when None); ``defects_json["registration"]["T_stage_part0"]`` the part's mounting.
    ``defect_points`` (N, 3) part-frame points of the defects; when None they are read beside
    ``defects_path`` (:func:`load_defect_points`: identify's ``defect_NN.ply``).
    All excess defects (or only ``defect_index``) are merged into one height field.
    ``cad_name`` (the CAD's file) names it in errors. ``cad_mesh`` is a mesh path, a trimesh, a
    native ``Mesh`` or an :class:`~cvrepair_rs.identify.PreparedCad` (whose native mesh is then
    reused, not rebuilt).

    Raises :class:`NothingToCut` (a :class:`PlanningError` with ``reason``) when there is no
    excess defect or no excess above the coverage tolerance; InputError for a CAD whose size does
    not match the defects (units).
    """
    p = params or PlanParams()
    if defects_json.get("frame", "part") != "part":
        raise InputError(f"defects.json: frame is {defects_json.get('frame')!r}; expected \"part\"")
    excess = _excess_defects(defects_json, defects_path, defect_index)
    for k, d in enumerate(excess):
        for key in ("bbox_min_mm", "bbox_max_mm"):
            if key not in d or len(d[key]) != 3:
                raise InputError(f"defects.json: defect {k} has no valid {key!r} (expected 3 numbers, part frame mm)")
    lo = np.min([d["bbox_min_mm"] for d in excess], axis=0)
    hi = np.max([d["bbox_max_mm"] for d in excess], axis=0)
    if "T_robot_table" not in handeye:
        raise InputError("handeye.json: missing \"T_robot_table\"")
    reg = defects_json.get("registration", {})
    if "T_stage_part0" not in reg:
        raise InputError("defects.json: missing registration.T_stage_part0 (the part's mounting)")
    T_ts = np.eye(4) if calibration is None else np.asarray(calibration["T_table_stage"], float)
    if defect_points is None:
        if defects_path is None:
            raise InputError("plan: give defect_points (part-frame (N, 3) points of the defects) or defects_path "
                             "(the defects.json whose point clouds identify wrote beside it)")
        defect_points = load_defect_points(defects_path, defects_json)
    frames = _frames(np.asarray(handeye["T_robot_table"], float), T_ts, np.asarray(reg["T_stage_part0"], float))
    pts = np.ascontiguousarray(defect_points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise InputError(f"defect points: expected a non-empty (N, 3) array in mm, got shape {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise InputError("defect points: non-finite coordinates")
    cad_x = _cad_x_range(cad_mesh)
    mesh = _native_cad(cad_mesh)
    obs = [_normalise_obstacle(o) for o in obstacles]
    core = _native_call(_native.plan_points, pts, [float(v) for v in lo], [float(v) for v in hi], mesh,
                        cad_name or "the CAD mesh", frames.T_robot_table, frames.T_table_stage, frames.T_stage_part0,
                        p.model_dump_json(), obstacles=obs, cad_x_range_mm=(float(cad_x[0]), float(cad_x[1])))
    return _toolpath(core, frames, p)
