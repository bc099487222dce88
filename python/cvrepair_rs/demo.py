"""The main job, end to end on the simulated paper cell: simulate -> calibrate (O.1, O.2) ->
identify the defect (O.3) -> eye-to-hand calibration and planning (O.4) -> the repair loop ->
``report.html`` and ``summary.json``.

Every stage is the package's own public API, run on the archives the simulator writes to
``DIR/data`` exactly as on archives from a real cell; only the milling and the rescans use the
simulator (the robot's true errors and compliance, the machined stock). A stage whose module is
missing from the installation is an error, never a silent skip.
"""

from __future__ import annotations

import importlib
import math
import platform
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cvrepair_rs.errors import CvRepairError, InputError

#: Demo scenes: name -> (scanner preset, sim overrides as ``__``-nested keys, description).
SCENES: dict[str, tuple[str, dict[str, Any], str]] = {
    "paper": ("paper", {}, "the paper's cell: paper-like scanner (0.2 mm z, 1 mm x), 4 mm clay lump on a 25 mm pipe"),
    "industrial": ("industrial", {"quick": True}, "the same cell with a current industrial line scanner (quick scans)"),
    "small": ("paper", {"parts__lump_height_mm": 2.0, "parts__lump_semi_axes_mm": (9.0, 7.0)},
              "the paper cell with a smaller lump (2 mm high, 18 x 14 mm): a shorter run for tests"),
}

STAGES = ("simulate", "calibrate", "identify", "handeye", "plan", "repair loop", "paper cut", "report")


def _stage_module(name: str, stage: str) -> Any:
    """Import a pipeline module; a missing one is an error naming the stage."""
    try:
        return importlib.import_module(name)
    except ImportError as exc:
        raise CvRepairError(f"demo stage {stage!r} needs {name}, which is not available in this installation ({exc})") from None


@dataclass
class StageEvents:
    """Callbacks the CLI uses to show progress: ``start(stage)``, ``done(stage, seconds, note)``,
    ``info(message)``."""

    start: Callable[[str], None] = lambda _s: None
    done: Callable[[str, float, str], None] = lambda _s, _t, _n: None
    info: Callable[[str], None] = lambda _m: None


@dataclass
class DemoResult:
    """Where the demo wrote its outputs and what it measured."""

    out_dir: Path
    report: Path
    summary_path: Path
    summary: dict[str, Any]
    timings_s: dict[str, float] = field(default_factory=dict)


def _cell_config(scene: str, config: Any) -> Any:
    from cvrepair_rs.sim.config import SimConfig

    if scene not in SCENES:
        raise InputError(f"demo scene {scene!r} unknown; expected one of {sorted(SCENES)}")
    preset, overrides, _ = SCENES[scene]
    base = SimConfig.preset_config(preset, **overrides)
    if config is None or "sim" not in config.model_fields_set:
        return base
    # A TOML [sim] section replaces the scene's simulator settings key by key.
    given = config.sim.model_dump(exclude_unset=True)
    merged = base.model_dump()
    _deep_update(merged, given)
    return SimConfig.model_validate(merged)


def _deep_update(dst: dict[str, Any], src: dict[str, Any]) -> None:
    for k, v in src.items():
        if isinstance(v, dict) and isinstance(dst.get(k), dict):
            _deep_update(dst[k], v)
        else:
            dst[k] = v


def run_demo(out_dir: str | Path, *, scene: str = "paper", seed: int = 0, config: Any = None,
             events: StageEvents | None = None, record_dir: str | Path | None = None) -> DemoResult:
    """Run the whole pipeline on a simulated cell and write ``report.html`` and
    ``summary.json`` into ``out_dir`` (plus the stages' own files). ``config`` is a
    :class:`~cvrepair_rs.config.CellConfig` (None: defaults). The loop's rescans and toolpaths
    are recorded into ``record_dir`` (default ``out_dir/loop``) for a
    :class:`~cvrepair_rs.devices.Replay` (docs/devices.md)."""
    from cvrepair_rs.config import CellConfig, require_sections

    require_sections()
    cfg = config if config is not None else CellConfig()
    ev = events or StageEvents()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    ctx: dict[str, Any] = {"out": out, "cfg": cfg, "seed": int(seed), "scene": scene, "ev": ev}
    ctx["sim_cfg"] = _cell_config(scene, cfg)
    ctx["record_dir"] = Path(record_dir) if record_dir is not None else out / "loop"
    if ctx["record_dir"].exists() and not ctx["record_dir"].is_dir():
        raise InputError(f"--record {ctx['record_dir']}: exists and is not a folder; expected a folder for the loop's recording")
    t_all = time.perf_counter()
    # Work that depends on no earlier stage's result runs on a second thread (its native parts
    # release the GIL) while the stages go on: the paper's one-line cut from the start, the
    # simulator's true stock once the CAD is written. The stages wait for their results; the
    # results are those of running them in line.
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="cvrepair-demo") as background:
        ctx["paper_cut_future"] = background.submit(_paper_cut_results, cfg)
        try:
            _run_stages(ctx, background, timings)
        except BaseException:
            background.shutdown(wait=True, cancel_futures=True)
            raise
    ev.start("report")
    t0 = time.perf_counter()
    summary = _summary(ctx, timings)
    timings["report"] = time.perf_counter() - t0
    summary["timings_s"] = {**timings, "total": time.perf_counter() - t_all}
    from cvrepair_rs.io import write_json

    report_path = _write_report(ctx, summary)
    summary["timings_s"]["report"] = time.perf_counter() - t0
    summary["timings_s"]["total"] = time.perf_counter() - t_all
    summary_path = out / "summary.json"
    write_json(summary_path, summary)
    ev.done("report", time.perf_counter() - t0, str(report_path))
    return DemoResult(out, report_path, summary_path, summary, summary["timings_s"])


def _run_stages(ctx: dict[str, Any], background: ThreadPoolExecutor, timings: dict[str, float]) -> None:
    """Run the pipeline stages in order (timings in ``timings``, s); the true stock is started on
    ``background`` once the CAD exists."""
    ev, cfg = ctx["ev"], ctx["cfg"]
    for stage, fn in (("simulate", _simulate), ("calibrate", _calibrate), ("identify", _identify),
                      ("handeye", _handeye), ("plan", _first_plan), ("repair loop", _repair_loop),
                      ("paper cut", _paper_cut)):
        ev.start(stage)
        t0 = time.perf_counter()
        note = fn(ctx)
        timings[stage] = time.perf_counter() - t0
        ev.done(stage, timings[stage], note or "")
        if stage == "simulate":
            ctx["cad"] = _load_cad(ctx["files"]["pipe.stl"])
            ctx["stock_truth_future"] = background.submit(_stock_truth, ctx["sim_cfg"], ctx["seed"], ctx["cad"],
                                                          cfg.loop.stock_resolution_mm)


# ----------------------------------------------------------------------------- stages

def _simulate(ctx: dict[str, Any]) -> str:
    sim = _stage_module("cvrepair_rs.sim", "simulate")
    data = ctx["out"] / "data"
    files: dict[str, Path] = {}
    for scene in ("calibration", "clay_lump", "markers"):
        files.update(sim.simulate(scene, data, seed=ctx["seed"], config=ctx["sim_cfg"]))
    ctx["files"] = files
    return f"{len(files)} files in {data}"


def _calibrate(ctx: dict[str, Any]) -> str:
    cal = _stage_module("cvrepair_rs.calibrate", "calibrate")
    from cvrepair_rs.archive import read_scan

    f = ctx["files"]
    scans = [read_scan(f["calib_cross_section.h5"]), read_scan(f["calib_longitudinal.h5"])]
    calib = cal.calibrate(scans, radius_mm=float(ctx["sim_cfg"].parts.radius_mm), params=ctx["cfg"].calibration)
    cal.write_calibration(ctx["out"] / "calibration.json", calib)
    ctx["calibration"] = calib
    ctx["calib_scans"] = scans
    d = calib.get("d_rc_mm")
    return f"d_rc {d:.3f} mm, alpha_rc {calib.get('alpha_rc_deg', float('nan')):.4f} deg" if d is not None else "eccentricity only"


def _load_cad(path: Path) -> Any:
    """The CAD (part frame, mm) prepared once (``identify.PreparedCad``): its native mesh and
    sharp edges are built on first use and shared by every identification, the planner, the
    loop's nominal surface and the simulator's truth."""
    from cvrepair_rs.identify import PreparedCad

    return PreparedCad.from_mesh(path)


def _prepared_cad(ctx: dict[str, Any]) -> Any:
    """``ctx["cad"]`` as a ``PreparedCad`` (a trimesh or path given by a caller is prepared once
    and put back)."""
    from cvrepair_rs.identify import PreparedCad

    ctx["cad"] = PreparedCad.from_mesh(ctx["cad"])
    return ctx["cad"]


def _identify(ctx: dict[str, Any]) -> str:
    ident = _stage_module("cvrepair_rs.identify", "identify")
    from cvrepair_rs.archive import read_scan

    f = ctx["files"]
    scan = read_scan(f["clay_lump.h5"])
    cad = ctx["cad"] if "cad" in ctx else _load_cad(f["pipe.stl"])
    insp = ident.identify(scan, ctx["calibration"], cad, params=ctx["cfg"].identify)
    insp.write(ctx["out"] / "identify")
    ctx.update(inspection=insp, cad=cad, pipe_scan=scan)
    exc = [d for d in insp.defects if d["kind"] == "excess"]
    if not exc:
        raise CvRepairError("identify found no excess-material defect on the clay-lump pipe; nothing to repair")
    big = max(exc, key=lambda d: d["volume_mm3"])
    return f"{len(insp.defects)} defect(s); largest excess {big['volume_mm3']:.1f} mm^3, {big['max_height_mm']:.2f} mm high"


def _handeye(ctx: dict[str, Any]) -> str:
    he = _stage_module("cvrepair_rs.handeye", "handeye")
    from cvrepair_rs.archive import read_scan
    from cvrepair_rs.io import write_json

    f = ctx["files"]
    result = he.handeye(read_scan(f["markers.h5"]), f["markers.csv"], ctx["calibration"], params=ctx["cfg"].handeye)
    write_json(ctx["out"] / "handeye.json", result)
    ctx["handeye"] = result
    return f"marker residual RMS {_handeye_rms(result):.3f} mm"


def _handeye_rms(he: dict[str, Any]) -> float:
    for key in ("rms_residual_mm", "rms_mm", "residual_rms_mm"):
        if key in he:
            return float(he[key])
    raise CvRepairError(f"handeye result has no RMS residual (keys: {sorted(he)})")


def _first_plan(ctx: dict[str, Any]) -> str:
    """The plan of the whole repair from the inspection (``defects.json`` and the defects'
    points), written as the planner's files (toolpath.json, G-code, CSV) for the user; the loop
    then replans layer by layer from each rescan."""
    plan = _stage_module("cvrepair_rs.plan", "plan")
    insp = ctx["inspection"]
    idx = [np.asarray(ix) for ix, d in zip(insp.defect_points, insp.defects) if d["kind"] == "excess"]
    pts = np.asarray(insp.cloud.points)[np.concatenate(idx)] if idx else np.zeros((0, 3))
    tp = plan.plan(insp.to_json(), ctx["handeye"], ctx["cad"], params=ctx["cfg"].plan, defect_points=pts,
                   calibration=ctx["calibration"])
    tp.write(ctx["out"] / "plan")
    ctx["first_toolpath"] = tp
    return f"{len(tp.passes)} passes, cycle time {tp.cycle_time_s:.1f} s"


def _repair_loop(ctx: dict[str, Any]) -> str:
    from cvrepair_rs import devices as devices_mod
    from cvrepair_rs import mill as mill_mod
    from cvrepair_rs import repair_loop as rl
    from cvrepair_rs.grid import CylGrid
    from cvrepair_rs.sim.cell import LONGITUDINAL

    cfg = ctx["cfg"]
    cad = _prepared_cad(ctx)
    lp = cfg.loop
    he_rot = handeye_rotation_uncertainty_deg(ctx["handeye"])
    if he_rot is not None and he_rot > lp.rotation_allowance_deg:
        lp = lp.model_copy(update={"rotation_allowance_deg": he_rot})
    ctx["rotation_allowance_deg"] = lp.rotation_allowance_deg
    insp0 = ctx["inspection"]
    # The loop knows the part as a real cell would: the CAD's extent and radius, and the lump's
    # height as the inspection measured it; the simulator's configuration is not read here.
    geo = rl.loop_geometry(ctx["cad"], insp0.defects)
    ctx["loop_geometry"] = geo
    # The simulator's side: the true stock, sampled from the true part's own mesh (on the
    # background thread when run_demo started it there).
    fut = ctx.pop("stock_truth_future", None)
    cell, truth = fut.result() if fut is not None else _stock_truth(ctx["sim_cfg"], ctx["seed"], cad, lp.stock_resolution_mm)
    machine = mill_mod.MachineTruth(cell.T_robot_table, cell.T_table_stage, cell.mounting("pipe"))
    ident = _stage_module("cvrepair_rs.identify", "identify")

    mounting = np.asarray(insp0.registration["T_stage_part0"], float)

    def measure(scan: Any) -> tuple[np.ndarray, np.ndarray]:
        insp = ident.identify(scan, ctx["calibration"], cad, params=cfg.identify, mounting=mounting)
        return _cloud_deviation(insp)

    # The loop drives the cell's devices: the simulator's by default, or those the caller put in
    # ctx["devices"] (e.g. a devices.Replay); every rescan and toolpath is recorded into
    # ctx["record_dir"] (default DIR/loop, None: not recorded) for a later replay.
    devices = ctx.get("devices") or devices_mod.SimulatedCell(
        cell, truth, machine, mill_params=cfg.mill, mount=LONGITUDINAL, part_name="pipe",
        cad=ctx["files"]["pipe.stl"].name, mesh_step_mm=lp.rescan_mesh_step_mm)
    simulated = isinstance(devices, devices_mod.SimulatedCell)
    record_dir = ctx["record_dir"] if "record_dir" in ctx else ctx["out"] / "loop"
    if record_dir is not None:
        devices = devices_mod.record(devices, record_dir, overwrite=True)
    rescan, cell_mill = devices.loop_stages()

    planner = _planner_for(ctx)
    records: list[Any] = []

    def mill(passes: list[rl.LoopPass], cutter: Any) -> list[Any]:
        res = cell_mill(passes, cutter)
        records.extend(res)
        return res

    radius = geo.radius_mm
    cad_hf_cache: dict[Any, np.ndarray] = {}

    def nominal(grid: CylGrid) -> np.ndarray:
        key = (grid.n_phi, grid.n_x)
        if key not in cad_hf_cache:
            from cvrepair_rs import _native

            cad_hf_cache[key] = _native.Stock.from_mesh(cad.mesh, grid.x0, grid.x0 + grid.dx * (grid.n_x - 1),
                                                        grid.n_phi, grid.n_x, 3.0 * radius).radii
        return cad_hf_cache[key]

    cutter_r = float(getattr(cfg.plan, "cutter_radius_mm", 6.35))

    def region(grid: CylGrid) -> np.ndarray:
        return rl.region_from_defects(grid, insp0.defects, cutter_r, radius)

    before = truth.figures()
    ctx["stock_before"] = truth.stock.radii
    ctx["nominal"] = nominal
    if not simulated:
        truth = None  # a recording or a real cell: the simulator's stock is not what was cut
    result = rl.run_loop(rescan=rescan, measure=measure, planner=planner, mill=mill, nominal=nominal, region=region,
                         x_range=geo.x_range, r_max=geo.r_max_mm,
                         params=lp, truth=truth, first_measurement=_cloud_deviation(insp0), progress=ctx["ev"].info)
    ctx.update(loop=result, stock_truth=truth, loop_before=before, mill_records=records)
    last = result.iterations[-1]
    if truth is None:
        return (f"{len(result.iterations) - 1} iteration(s), {'converged' if result.converged else 'NOT converged'}: "
                f"measured max excess {last.measured_max_excess_mm:.3f} mm")
    return (f"{len(result.iterations) - 1} iteration(s), {'converged' if result.converged else 'NOT converged'}: "
            f"true max excess {last.true_max_excess_mm:.3f} mm, gouge {last.true_max_gouge_mm:.3f} mm, "
            f"removed {100 * last.true_removed_fraction:.2f} %")


def _stock_truth(sim_cfg: Any, seed: int, cad: Any, resolution_mm: float) -> tuple[Any, Any]:
    """The simulated cell and its true stock (``repair_loop.StockTruth``: the as-manufactured
    pipe and the CAD sampled on a height field of ``resolution_mm``, part frame, mm)."""
    from cvrepair_rs import repair_loop as rl
    from cvrepair_rs.sim.cell import Cell

    cell = Cell(sim_cfg, seed=seed)
    part = cell.part("pipe")
    true_v = np.asarray(part.mesh.vertices, dtype=np.float64)
    true_r_max = float(np.sqrt(true_v[:, 1] ** 2 + true_v[:, 2] ** 2).max()) + 1.0
    truth = rl.StockTruth.from_meshes(part.mesh, cad.mesh, float(true_v[:, 0].min()), float(true_v[:, 0].max()),
                                      true_r_max, resolution_mm)
    return cell, truth


def handeye_rotation_uncertainty_deg(he: dict[str, Any]) -> float | None:
    """A conservative bound on the eye-to-hand rotation error (deg): the larger of the
    handeye result's 3-std bound from its covariance (``rotation_bound_3std_deg``) and the
    largest leave-one-out marker error (mm) over the markers' RMS lever arm about their centroid
    (mm, robot frame). The covariance holds the markers' detection and drilling errors only,
    not those of the calibration's poses the scan was reconstructed with (on the demo cell: 3-std
    bound 0.12 deg, leave-one-out bound 0.23 deg, true error 0.12 deg), so it never lowers the
    leave-one-out figure. None when the result lacks both."""
    bounds = []
    b3 = he.get("rotation_bound_3std_deg")
    if b3 is not None and math.isfinite(float(b3)):
        bounds.append(float(b3))
    pts = [m.get("commanded_R_mm") for m in he.get("markers", []) if m.get("used", True)]
    loo = he.get("loo_max_mm")
    if loo is not None and len(pts) >= 3:
        c = np.asarray(pts, dtype=np.float64)
        lever = float(np.sqrt(((c - c.mean(axis=0)) ** 2).sum(axis=1).mean()))
        if lever > 0 and math.isfinite(float(loo)):
            bounds.append(math.degrees(float(loo) / lever))
    return max(bounds) if bounds else None


def _cloud_deviation(insp: Any) -> tuple[np.ndarray, np.ndarray]:
    cloud = insp.cloud
    if "deviation" not in cloud.scalars:
        raise CvRepairError("identify's cloud has no 'deviation' scalar; the loop needs the signed deviation per point")
    return np.asarray(cloud.points, dtype=np.float64), np.asarray(cloud.scalars["deviation"], dtype=np.float64)


def _planner_for(ctx: dict[str, Any]) -> Callable[..., Any]:
    """Adapter from the planner's height-field entry point to the loop's :class:`PlanOutcome`."""
    plan = _stage_module("cvrepair_rs.plan", "plan")
    from cvrepair_rs import _native
    from cvrepair_rs import repair_loop as rl
    from cvrepair_rs.grid import HeightField
    cad = _prepared_cad(ctx)
    cad_native = cad.mesh
    x_range = (float(np.min(cad.vertices[:, 0])), float(np.max(cad.vertices[:, 0])))
    T_rt = np.asarray(ctx["handeye"]["T_robot_table"], float)
    T_ts = np.asarray(ctx["calibration"]["T_table_stage"], float)
    T_sp = np.asarray(ctx["inspection"].registration["T_stage_part0"], float)

    # Inside the loop the planner's scallops are what stays of the defect: plan finer than a
    # one-off plan (the 99 % removal goal leaves about 0.013 mm on average over the lump).
    prm0 = ctx["cfg"].plan
    loop_tol = min(float(prm0.coverage_tol_mm), float(ctx["cfg"].loop.coverage_tol_mm))
    loop_plan_params = prm0.model_copy(update={"coverage_tol_mm": loop_tol})

    def planner(grid: Any, nominal_radius: np.ndarray, excess: np.ndarray) -> Any:
        hf = HeightField(grid, np.ascontiguousarray(nominal_radius), np.ascontiguousarray(excess))
        try:
            tp = plan.plan_height_field(hf, cad_mesh=cad_native, cad_x_range_mm=x_range, T_robot_table=T_rt,
                                        T_table_stage=T_ts, T_stage_part0=T_sp, params=loop_plan_params)
        except plan.NothingToCut:
            prm = ctx["cfg"].plan
            return rl.PlanOutcome([], _native.Cutter(prm.cutter_kind, prm.cutter_radius_mm, prm.flute_length_mm), 0.0)
        return _outcome_from_toolpath(tp, _native)

    return planner


def _outcome_from_toolpath(tp: Any, native: Any) -> Any:
    from cvrepair_rs import repair_loop as rl

    prm = tp.params
    cutter = native.Cutter(prm.cutter_kind, prm.cutter_radius_mm, prm.flute_length_mm)
    passes = []
    for q in tp.passes:
        passes.append(rl.LoopPass(int(q["layer"]), int(q["line"]), bool(q["finishing"]), float(q["theta_rad"]),
                                  np.asarray(q["points_mm"], float), np.asarray(q["axis"], float),
                                  np.asarray(q["points_R_mm"], float), np.asarray(q["axes_R"], float),
                                  np.asarray(q["feed_mm_min"], float), float(prm.spindle_rpm)))
    return rl.PlanOutcome(passes, cutter, float(tp.cycle_time_s), tp.checks, tp)


def _paper_cut_results(cfg: Any) -> tuple[Any, dict[str, Any]]:
    """The paper's one-line cut and the validation cut (simulated and predicted) with the
    configuration's mill (``cfg.mill``) at the loop's stock resolution."""
    from cvrepair_rs import mill as mill_mod

    prm, res = cfg.mill, cfg.loop.stock_resolution_mm
    cut = mill_mod.paper_one_line_cut(prm, resolution_mm=res)
    # The stiffness is derived from the paper's cut, so the cut above reproduces the paper by
    # construction; a cut the model was not fitted to shows whether it predicts anything.
    w, d = mill_mod.VALIDATION_CUT_WIDTH_MM, mill_mod.VALIDATION_CUT_DEPTH_MM
    return cut, {"simulated": mill_mod.one_line_cut(w, d, prm, resolution_mm=res),
                 "predicted": mill_mod.predict_edge_cut(w, d, prm),
                 "paper_predicted": mill_mod.predict_edge_cut(cut.designed_width_mm, cut.designed_depth_mm, prm)}


def _paper_cut(ctx: dict[str, Any]) -> str:
    from cvrepair_rs import mill as mill_mod

    fut = ctx.pop("paper_cut_future", None)
    cut, ctx["validation_cut"] = fut.result() if fut is not None else _paper_cut_results(ctx["cfg"])
    ctx["paper_cut"] = cut
    w, d = mill_mod.VALIDATION_CUT_WIDTH_MM, mill_mod.VALIDATION_CUT_DEPTH_MM
    v = ctx["validation_cut"]
    return (f"designed {cut.designed_width_mm} x {cut.designed_depth_mm} mm, achieved {cut.achieved_width_mm:.2f} x "
            f"{cut.achieved_depth_mm:.2f} mm (fitted); {w} x {d} mm: predicted {v['predicted'].a_e_mm:.2f} x "
            f"{v['predicted'].a_p_mm:.2f}, simulated {v['simulated'].achieved_width_mm:.2f} x {v['simulated'].achieved_depth_mm:.2f} mm")


#: Where each figure of the summary comes from (``summary.json: figure_provenance``).
FIGURE_PROVENANCE = {
    "fitted_to_paper": {
        "paper_comparison.cut_achieved_width_mm": "reproduces the paper's 5.56 mm by construction: the mill's "
                                                  "stiffness is derived from this cut (mill.derive_stiffness)",
        "paper_comparison.cut_achieved_depth_mm": "reproduces the paper's 3.48 mm by construction (same derivation)",
        "mill.stiffness_axial_n_mm": "derived from the paper's achieved depth",
        "mill.stiffness_lateral_n_mm": "derived from the paper's achieved width",
    },
    "assumed": {
        "mill.kc11_n_mm2, mill.mc, mill.feed_per_tooth_mm, mill.flutes, mill.axial_force_ratio, "
        "mill.lateral_force_ratio": "material and process constants (one cut identifies only their ratio to the stiffness)",
    },
    "commanded": {
        "paper_comparison.cut_designed_width_mm": "the paper's commanded cut",
        "paper_comparison.cut_designed_depth_mm": "the paper's commanded cut",
        "validation_cut.designed_width_mm, validation_cut.designed_depth_mm": "a cut the model was not fitted to",
    },
    "predicted": {
        "validation_cut.predicted_width_mm, validation_cut.predicted_depth_mm": "closed-form compliance model "
        "(mill.predict_edge_cut), compared with validation_cut.simulated_*; the simulator uses the same model, so "
        "this checks the model's consistency away from the fitted cut, not the model against a real robot",
    },
    "measured": {
        "paper_comparison.E_s_radius_mm, E_i_radius_mm, d_rc_mm, deviation_before_mm, deviation_after_mm, "
        "marker_residual_mm": "estimated by the pipeline from the simulated archives (truth column: the simulator's)",
        "defects, handeye, loop": "estimated by the pipeline; the loop's true_* figures are the simulator's truth",
    },
}


# ----------------------------------------------------------------------------- summary

def _summary(ctx: dict[str, Any], timings: dict[str, float]) -> dict[str, Any]:
    from cvrepair_rs.archive import read_scan

    calib = ctx["calibration"]
    # The simulator's truth, for the report's truth column only (no estimator reads it).
    truth_cal = read_scan(ctx["files"]["calib_cross_section.h5"], load_truth=True).truth or {}
    pipe_truth = read_scan(ctx["files"]["clay_lump.h5"], load_truth=True).truth or {}
    stations = calib.get("stations", [])
    es = [s["radius_mean_mm"] for s in stations]
    es_spread = [s["radius_spread_mm"] for s in stations]
    ecc = np.asarray(calib["eccentricity_mm"], dtype=float)
    ecc_std = np.asarray(calib.get("eccentricity_mm_std", np.zeros_like(ecc)), dtype=float)
    comp = calib.get("compensation", {})
    cross = next(iter(comp.values())) if comp else None
    he = ctx["handeye"]
    he_truth = _handeye_truth_error(ctx)
    cut = ctx["paper_cut"]
    loop = ctx["loop"]
    last = loop.iterations[-1]
    paper_rows = {
        "E_s_radius_mm": {"value": float(np.mean(es)), "std": float(np.mean(es_spread)), "truth": truth_cal.get("radius_mm")},
        "E_i_radius_mm": {"value": float(np.mean(ecc)), "std": float(np.sqrt(np.mean(ecc_std**2))),
                          "truth": float(np.mean(truth_cal["eccentricity_mm"])) if "eccentricity_mm" in truth_cal else None},
        "d_rc_mm": {"value": calib.get("d_rc_mm"), "std": calib.get("d_rc_mm_std"), "truth": truth_cal.get("d_rc_mm")},
        "deviation_before_mm": {"value": cross["before"]["max_abs_profile_median_mm"] if cross else None, "std": None, "truth": None},
        "deviation_after_mm": {"value": cross["after"]["max_abs_profile_median_mm"] if cross else None, "std": None, "truth": 0.0},
        "marker_residual_mm": {"value": _handeye_rms(he), "std": None, "truth": None},
        "cut_designed_width_mm": {"value": cut.designed_width_mm, "std": None, "truth": None},
        "cut_designed_depth_mm": {"value": cut.designed_depth_mm, "std": None, "truth": None},
        "cut_achieved_width_mm": {"value": cut.achieved_width_mm, "std": None, "truth": None, "basis": "fitted to the paper"},
        "cut_achieved_depth_mm": {"value": cut.achieved_depth_mm, "std": None, "truth": None, "basis": "fitted to the paper"},
    }
    val = ctx["validation_cut"]
    sim_cut, pred, pred_paper = val["simulated"], val["predicted"], val["paper_predicted"]
    validation = {
        "designed_width_mm": sim_cut.designed_width_mm, "designed_depth_mm": sim_cut.designed_depth_mm,
        "predicted_width_mm": pred.a_e_mm, "predicted_depth_mm": pred.a_p_mm,
        "predicted_force_n": pred.force_tangential_n,
        "simulated_width_mm": sim_cut.achieved_width_mm, "simulated_depth_mm": sim_cut.achieved_depth_mm,
        "simulated_force_n": sim_cut.force_n,
        "width_error_mm": sim_cut.achieved_width_mm - pred.a_e_mm,
        "depth_error_mm": sim_cut.achieved_depth_mm - pred.a_p_mm,
        "paper_cut_predicted_width_mm": pred_paper.a_e_mm, "paper_cut_predicted_depth_mm": pred_paper.a_p_mm,
        "note": "predicted: the compliance model in closed form (mill.predict_edge_cut); simulated: the simulator's "
                "cut measured on the stock (mill.one_line_cut, the simulator's truth). The paper's cut is fitted "
                "(the stiffness is derived from it); this one is not.",
    }
    insp = ctx["inspection"]
    return {
        "format": "cvrepair.demo-summary", "version": 1,
        "scene": ctx["scene"], "scene_description": SCENES[ctx["scene"]][2], "seed": ctx["seed"],
        "machine": {"python": platform.python_version(), "platform": platform.platform()},
        "paper_comparison": paper_rows,
        "calibration": {k: calib.get(k) for k in ("alpha_rc_deg", "alpha_rc_deg_std", "d_rc_mm", "d_rc_mm_std",
                                                     "eccentricity_mm", "eccentricity_mm_std", "radius_mm", "radius_mm_std")},
        "calibration_truth": {k: _plain(truth_cal.get(k)) for k in ("alpha_rc_deg", "d_rc_mm", "eccentricity_mm", "radius_mm")},
        "compensation": comp,
        "defects": insp.to_json().get("defects", []),
        "defect_truth": {k: _plain(pipe_truth.get(k)) for k in ("defect_volume_mm3", "defect_max_height_mm", "defect_centroid_P")},
        "handeye": {"rms_residual_mm": _handeye_rms(he), "T_robot_table_error": he_truth,
                    "rotation_uncertainty_deg": handeye_rotation_uncertainty_deg(he),
                    "loop_rotation_allowance_deg": ctx.get("rotation_allowance_deg")},
        "paper_cut": {**cut.__dict__, "basis": "fitted to the paper: the mill's stiffness is derived from this cut, "
                                               "so it reproduces the paper's achieved 5.56 x 3.48 mm by construction"},
        "validation_cut": validation,
        "figure_provenance": FIGURE_PROVENANCE,
        "loop_geometry": {"x_range_mm": list(ctx["loop_geometry"].x_range), "radius_mm": ctx["loop_geometry"].radius_mm,
                          "r_max_mm": ctx["loop_geometry"].r_max_mm,
                          "source": "the CAD mesh (x range, outer radius) and the inspection's largest excess "
                                    "max_height_mm + 1 mm; not the simulator's configuration"},
        "loop": {**loop.to_json(), "initial": ctx["loop_before"],
                 "final": {"true_max_excess_mm": last.true_max_excess_mm, "true_max_gouge_mm": last.true_max_gouge_mm,
                           "true_removed_fraction": last.true_removed_fraction,
                           "true_remaining_excess_mm3": last.true_remaining_excess_mm3}},
        "tolerance_mm": ctx["cfg"].loop.tolerance_mm,
        "loop_recording": None if ctx.get("record_dir") is None else str(ctx["record_dir"]),
    }


def _plain(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    return v


def _handeye_truth_error(ctx: dict[str, Any]) -> dict[str, float] | None:
    from cvrepair_rs.sim.cell import Cell

    cell = Cell(ctx["sim_cfg"], seed=ctx["seed"])
    est = np.asarray(ctx["handeye"].get("T_robot_table"), dtype=float)
    if est.shape != (4, 4):
        return None
    d = np.linalg.inv(cell.T_robot_table) @ est
    ang = math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(d[:3, :3]) - 1) / 2))))
    return {"translation_mm": float(np.linalg.norm(d[:3, 3])), "rotation_deg": ang}


# ----------------------------------------------------------------------------- report

def _write_report(ctx: dict[str, Any], summary: dict[str, Any]) -> Path:
    from cvrepair_rs import report as rep

    r = rep.Report("cvrepair: computer-vision-based robotic part repair",
                   f"scene {ctx['scene']} ({SCENES[ctx['scene']][2]}), seed {ctx['seed']}")
    r.heading("The paper's figures beside this run")
    r.table("Reported figures", ["quantity", "paper", "this run (\u00b1 std)", "simulator truth"],
            rep.paper_comparison_rows(summary["paper_comparison"]),
            note="E_s: mean and spread of the per-profile circle radius; E_i: eccentricity (mean over stations, "
                 "\u00b1 its estimated standard deviation); deviations: largest per-profile median radial deviation of the "
                 "cross-section scan of the standard cylinder; the one-line cut is simulated with the mill's compliance model, "
                 "whose stiffness is derived from the paper's achieved cut: this run's achieved cut reproduces the paper by "
                 "construction (fitted, not predicted). The next table tests the model on a cut it was not fitted to.")
    v = summary["validation_cut"]
    r.table("The milling model on a cut it was not fitted to",
            ["cut", "commanded W x D, mm", "predicted by the model, mm", "simulated (truth), mm", "simulated - predicted, mm"],
            [["the paper's cut (fitted)", f"{summary['paper_cut']['designed_width_mm']} x {summary['paper_cut']['designed_depth_mm']}",
              f"{v['paper_cut_predicted_width_mm']:.3f} x {v['paper_cut_predicted_depth_mm']:.3f}",
              f"{summary['paper_cut']['achieved_width_mm']:.3f} x {summary['paper_cut']['achieved_depth_mm']:.3f}",
              f"{summary['paper_cut']['achieved_width_mm'] - v['paper_cut_predicted_width_mm']:+.3f} / "
              f"{summary['paper_cut']['achieved_depth_mm'] - v['paper_cut_predicted_depth_mm']:+.3f}"],
             ["a second cut (not fitted)", f"{v['designed_width_mm']} x {v['designed_depth_mm']}",
              f"{v['predicted_width_mm']:.3f} x {v['predicted_depth_mm']:.3f}",
              f"{v['simulated_width_mm']:.3f} x {v['simulated_depth_mm']:.3f}",
              f"{v['width_error_mm']:+.3f} / {v['depth_error_mm']:+.3f}"]],
            note="Predicted: the compliance model's static equilibrium in closed form (mill.predict_edge_cut). Simulated: "
                 "the simulated robot's cut in 2 mm segments on the dexel stock, measured on it (mill.one_line_cut). The "
                 "simulator implements the same model with assumed material constants, so agreement shows the model is "
                 "consistent away from the cut it was fitted to; the paper reports one cut only, so no figure here is "
                 "validated against a real robot.")
    loop = summary["loop"]
    rows = [[it["iteration"], it["n_passes"], it["target_offset_mm"], it["measured_max_excess_mm"], it["true_max_excess_mm"],
             it["true_max_gouge_mm"], None if it["true_removed_fraction"] is None else 100 * it["true_removed_fraction"],
             it["undercut_b_mm"], it["undercut_c_mm_per_mm2"], it["cycle_time_s"]] for it in loop["iterations"]]
    r.table("Repair loop, per iteration (what the paper did not have)",
            ["iteration", "passes", "target offset mm", "measured max excess mm", "true max excess mm", "true max gouge mm",
             "removed %", "under-cut b mm", "under-cut c mm/mm\u00b2", "cycle time s"], rows,
            note=f"{'converged' if loop['converged'] else 'did not converge'}: {loop['reason']}. Total cycle time "
                 f"{loop['cycle_time_s']:.1f} s.")
    t = {k: v for k, v in summary["timings_s"].items() if k not in ("report", "total")}
    r.table("Wall time per stage (s)", ["stage", "seconds"], [[k, v] for k, v in t.items()] + [["all stages before the report", sum(t.values())]])
    rep.add_run_figures(r, ctx, summary)
    path = ctx["out"] / "report.html"
    r.write(path)
    return path


__all__ = ["run_demo", "DemoResult", "StageEvents", "SCENES", "STAGES"]
