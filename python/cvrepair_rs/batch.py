"""Batch processing of scan archives, locally (a process pool) or on a Dask cluster.

Every archive named by the inputs (files, folders, globs; expanded deterministically) goes
through one *task* -- by default :func:`process_archive`, the real pipeline: read the archive,
then either calibrate it (a calibration scan: kind ``cross_section``, or an archive of the
calibration's standard part) or reconstruct, register against the CAD model and inspect it
(:func:`cvrepair_rs.identify.identify`). Each finished archive leaves, in ``DIR/archives/<name>/``,
its result file (``defects.json`` or ``calibration.json``) and a ``record.json`` holding one
row of the result table; ``record.json`` is written last and atomically, so its presence means
the archive is done. The table (``DIR/results.parquet`` and ``DIR/results.csv``) is rebuilt
from the records, so a crash never loses a finished archive.

A record is matched on a rerun by its *key*: the SHA-256 of the archive's bytes plus the
SHA-256 of the settings (calibration content, CAD content, parameters, task, cvrepair version).
Rerunning an interrupted batch with the same arguments therefore skips what is done and finishes
the rest; changing the calibration, the CAD model or a parameter redoes everything.

Lengths in the table are mm, volumes mm^3, times s; all geometry is in the part (CAD) frame as
``defects.json`` defines it in CONVENTIONS.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import dataclasses
import datetime as _dt
import fcntl
import glob as _glob
import hashlib
import json
import math
import multiprocessing
import os
import re
import socket
import sys
import threading
import time
import traceback
import uuid
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import pyarrow as pa

from cvrepair_rs.errors import CvRepairError, InputError
from cvrepair_rs.io import atomic_path, atomic_write, read_json, write_json

__all__ = [
    "ARCHIVE_SUFFIXES",
    "ArchiveJob",
    "ArchiveResult",
    "BatchSettings",
    "RESULT_SCHEMA",
    "check_cad",
    "connect_scheduler",
    "expand_inputs",
    "file_sha256",
    "input_rows",
    "make_settings",
    "prepared_cad",
    "process_archive",
    "read_records",
    "records_table",
    "run_archive",
    "run_batch",
]

#: File name endings taken as scan archives when a folder is expanded.
ARCHIVE_SUFFIXES = (".h5", ".hdf5", ".hdf")
RECORD_FORMAT = "cvrepair.batch.record"
RECORD_VERSION = 1
#: Error types that say nothing about the archive itself: such failures are retried on a rerun.
TRANSIENT_ERRORS = frozenset({"WorkerLost", "KilledWorker", "CancelledError"})
#: Sections of ``params``: the stages the default task calls.
PARAM_SECTIONS = ("identify", "calibration")

#: The calibration path and hash recorded for a batch run with ``--allow-nominal``.
NOMINAL = "nominal"
PHASES = ("read", "reconstruct", "register", "identify", "calibrate", "write")

#: One row per archive. Lengths mm, volumes mm^3, areas mm^2, times s.
RESULT_SCHEMA = pa.schema(
    [
        ("path", pa.string()),
        ("content_sha256", pa.string()),
        ("part_name", pa.string()),
        ("kind", pa.string()),
        ("action", pa.string()),  # "identify" | "calibrate" | "" when the archive was unreadable
        ("status", pa.string()),  # "ok" | "failed"
        ("error_type", pa.string()),
        ("error", pa.string()),
        ("n_defects", pa.int64()),
        ("n_excess", pa.int64()),
        ("n_missing", pa.int64()),
        ("total_volume_mm3", pa.float64()),
        ("largest_volume_mm3", pa.float64()),
        ("max_height_mm", pa.float64()),  # highest excess material above the CAD surface
        ("max_depth_mm", pa.float64()),  # deepest missing material below it
        ("registration_rmse_mm", pa.float64()),  # identify: ICP RMSE; calibrate: fit residual RMS
        ("registration_fitness", pa.float64()),
        ("n_points", pa.int64()),
        *[(f"t_{phase}_s", pa.float64()) for phase in PHASES],
        ("t_total_s", pa.float64()),
        ("attempts", pa.int64()),
        ("result_dir", pa.string()),
        ("worker", pa.string()),
        ("run_id", pa.string()),
        ("finished_utc", pa.string()),
        ("settings_sha256", pa.string()),
    ]
)
#: Columns that describe how and when a row was produced rather than what was found; they
#: legitimately differ between two runs of the same batch.
RUN_COLUMNS = ("worker", "run_id", "finished_utc", "attempts", "t_total_s") + tuple(
    f"t_{phase}_s" for phase in PHASES
)


# --------------------------------------------------------------------------------------------
# Inputs, hashes, settings
# --------------------------------------------------------------------------------------------


def _is_archive_name(path: Path) -> bool:
    # Dot files include the temporary names of atomic writers in progress.
    return path.suffix.lower() in ARCHIVE_SUFFIXES and not path.name.startswith(".")


def expand_inputs(inputs: Iterable[str | os.PathLike[str]]) -> list[Path]:
    """Expand files, folders and glob patterns into a deterministic list of archive paths.

    A file is taken as it is (whatever its name); a folder contributes every archive
    (``*.h5``, ``*.hdf5``, ``*.hdf``, not hidden) below it, recursively, in sorted order; a
    pattern with ``*``, ``?`` or ``[`` is globbed (``**`` recursive) and sorted. Inputs keep
    their order, and a path named twice is kept once, at its first place. Paths are absolute.

    Raises :class:`InputError` for an input that does not exist or matches no archive: in a
    batch that runs for hours, a mistyped path is better refused at once.
    """
    seen: set[Path] = set()
    out: list[Path] = []

    def add(p: Path) -> None:
        rp = p.resolve()
        if rp not in seen:
            seen.add(rp)
            out.append(rp)

    for raw in inputs:
        text = os.fspath(raw)
        p = Path(text).expanduser()
        if p.is_file():
            add(p)
        elif p.is_dir():
            found = sorted(q for q in p.rglob("*") if q.is_file() and _is_archive_name(q)
                           and not any(part.startswith(".") for part in q.relative_to(p).parts))
            if not found:
                raise InputError(f"{p}: folder holds no scan archives (expected files ending in "
                                 f"{', '.join(ARCHIVE_SUFFIXES)})")
            for q in found:
                add(q)
        elif _glob.has_magic(text):
            found = sorted(Path(m) for m in _glob.glob(os.path.expanduser(text), recursive=True))
            found = [q for q in found if q.is_file() and not q.name.startswith(".")]
            if not found:
                raise InputError(f"{text}: pattern matches no files")
            for q in found:
                add(q)
        else:
            raise InputError(f"{text}: no such file or folder (expected a scan archive, a folder "
                             "of archives or a glob pattern)")
    return out


def file_sha256(path: str | os.PathLike[str]) -> str:
    """SHA-256 (hex) of a file's bytes, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _canonical(obj: Any) -> Any:
    """JSON-ready form of parameters (pydantic models dumped, mappings sorted)."""
    if hasattr(obj, "model_dump"):
        return _canonical(obj.model_dump(mode="json"))
    if isinstance(obj, Mapping):
        return {str(k): _canonical(v) for k, v in sorted(obj.items(), key=lambda kv: str(kv[0]))}
    if isinstance(obj, (list, tuple)):
        return [_canonical(v) for v in obj]
    if hasattr(obj, "tolist"):
        return obj.tolist()
    return obj


def _task_name(task: Callable[..., Any]) -> str:
    return f"{getattr(task, '__module__', '?')}.{getattr(task, '__qualname__', repr(task))}"


@dataclasses.dataclass(frozen=True)
class BatchSettings:
    """Everything a task needs besides the archive, self-contained so that remote workers need
    neither the calibration file nor the CAD file on their own disks.

    ``calibration`` is the ``calibration.json`` content; ``cad_bytes`` the CAD mesh file's bytes
    (its type from ``cad_name``'s suffix); ``params`` maps stage name (``identify``,
    ``calibration``) to that stage's parameters (a dict); ``rust_threads``
    bounds the Rust thread pool in each worker process (None: chosen by the runner).
    """

    calibration: dict[str, Any]
    calibration_path: str
    calibration_sha256: str
    cad_bytes: bytes
    cad_name: str
    cad_sha256: str
    params: dict[str, Any]
    task_name: str
    settings_sha256: str
    rust_threads: int | None = None


def make_settings(calibration: str | os.PathLike[str] | None, cad: str | os.PathLike[str],
                  params: Mapping[str, Any] | None = None,
                  task: Callable[..., Any] | None = None, *,
                  allow_nominal: bool = False) -> BatchSettings:
    """Read the calibration and CAD files and fix the settings of a batch and their hash.

    The settings hash covers the calibration file's content, the CAD file's content, the
    parameters (canonical JSON), the task's qualified name and the cvrepair version: a record
    made under other settings is never taken for done. ``calibration=None`` is accepted only
    with ``allow_nominal=True``: every archive is then reconstructed with its own nominal
    scanner poses and an identity ``T_table_stage`` (``calibration`` in the settings is ``{}``,
    its path and hash ``"nominal"``), and calibration scans are refused per archive.
    """
    from cvrepair_rs import __version__

    task = task or process_archive
    if calibration is None and not allow_nominal:
        raise InputError("--calibration not given: expected the cell's calibration.json (from `cvrepair calibrate`), "
                         "or --allow-nominal to use each archive's nominal scanner and stage poses")
    cad_path = Path(cad)
    cal_path = None if calibration is None else Path(calibration)
    for p, what in ((cal_path, "calibration file"), (cad_path, "CAD mesh file")):
        if p is not None and not p.is_file():
            raise InputError(f"{p}: {what} not found")
    calib = {} if cal_path is None else _load_calibration(cal_path)
    cad_bytes = cad_path.read_bytes()
    if not cad_bytes:
        raise InputError(f"{cad_path}: CAD mesh file is empty")
    if task is process_archive:
        # Every archive needs both: a bad CAD or calibration is one error now, not one failed
        # row per archive after the batch has run.
        check_cad(cad_bytes, str(cad_path))
        if cal_path is not None:
            _check_batch_calibration(calib, cal_path)
    canon_params = _canonical(dict(params or {}))
    unknown = set(canon_params) - set(PARAM_SECTIONS)
    if unknown:
        raise InputError(f"batch params: unknown section(s) {sorted(unknown)}; expected "
                         f"{' or '.join(map(repr, PARAM_SECTIONS))}")
    if task is process_archive:  # validate now, not in every worker
        for section in canon_params:
            _stage_params(canon_params, section)
    cal_hash = NOMINAL if cal_path is None else file_sha256(cal_path)
    cad_hash = hashlib.sha256(cad_bytes).hexdigest()
    fingerprint = json.dumps(
        {"calibration_sha256": cal_hash, "cad_sha256": cad_hash, "params": canon_params,
         "task": _task_name(task), "cvrepair": __version__},
        sort_keys=True, separators=(",", ":"))
    return BatchSettings(
        calibration=calib, calibration_path=NOMINAL if cal_path is None else str(cal_path.resolve()),
        calibration_sha256=cal_hash,
        cad_bytes=cad_bytes, cad_name=cad_path.name, cad_sha256=cad_hash,
        params=canon_params, task_name=_task_name(task),
        settings_sha256=hashlib.sha256(fingerprint.encode()).hexdigest())


def _load_calibration(path: Path) -> dict[str, Any]:
    from cvrepair_rs.results import read_calibration

    return read_calibration(path)


def _check_batch_calibration(calib: Mapping[str, Any], path: Path) -> None:
    """The fields :func:`process_archive` reads from the calibration beyond what the
    calibration reader validates: ``standard_part`` (a part name, to tell calibration scans
    apart) and ``radius_nominal_mm`` (the standard part's radius, mm)."""
    from cvrepair_rs.errors import CalibrationError

    standard = calib.get("standard_part")
    if standard is not None and not isinstance(standard, str):
        raise CalibrationError(f"{path}: 'standard_part' must be a part name (a string), got "
                               f"{standard!r}")
    if "radius_nominal_mm" in calib:
        radius = calib["radius_nominal_mm"]
        ok = isinstance(radius, (int, float)) and not isinstance(radius, bool)
        if not ok or not math.isfinite(radius) or radius <= 0:
            raise CalibrationError(f"{path}: 'radius_nominal_mm' must be a finite radius > 0 mm, "
                                   f"got {radius!r}")


def _load_cad_bytes(cad_bytes: bytes, name: str, process: bool = True) -> Any:
    """Parse CAD mesh bytes (type from ``name``'s suffix) into a trimesh, part frame, mm;
    ``process=False`` keeps the file's vertices as they are (trimesh would silently drop the
    triangles of a NaN vertex)."""
    import io as _io

    import trimesh

    suffix = Path(name).suffix.lstrip(".").lower() or "stl"
    try:
        mesh = trimesh.load(_io.BytesIO(cad_bytes), file_type=suffix, force="mesh",
                            process=process)
    except Exception as exc:  # trimesh raises many types for a bad file
        raise InputError(f"{name}: cannot read the CAD mesh (--cad) as {suffix.upper()} "
                         f"({type(exc).__name__}: {exc})") from None
    if not hasattr(mesh, "faces") or len(mesh.faces) == 0:
        raise InputError(f"{name}: the CAD mesh (--cad) has no triangles (expected a "
                         "triangle mesh of the part, mm)")
    return mesh


def check_cad(cad_bytes: bytes, name: str) -> None:
    """Refuse a CAD mesh file that no archive could be inspected against, before the batch
    runs: it must parse as a triangle mesh, with finite vertex coordinates (part frame, mm) and
    a non-zero surface area, and pass the checks of
    :class:`cvrepair_rs.identify.PreparedCad` and be a closed, consistently oriented solid
    (:func:`cvrepair_rs.cad.check_solid`). Raises :class:`InputError` or :class:`GeometryError`
    naming the file."""
    import numpy as np

    mesh = _load_cad_bytes(cad_bytes, name, process=False)
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    if not np.isfinite(vertices).all():
        bad = int((~np.isfinite(vertices)).any(axis=1).sum())
        raise InputError(f"{name}: the CAD mesh (--cad) has {bad} vertices with NaN or infinite "
                         "coordinates")
    if not float(mesh.area) > 0.0:
        raise InputError(f"{name}: the CAD mesh (--cad) has zero surface area (all "
                         f"{len(mesh.faces)} triangles degenerate)")
    from cvrepair_rs.cad import check_prepared
    from cvrepair_rs.identify import PreparedCad

    # The same solidity check identify applies, once here rather than as one failed row per archive.
    check_prepared(PreparedCad(vertices, np.asarray(mesh.faces), name=name))


# --------------------------------------------------------------------------------------------
# The per-archive task
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass
class ArchiveResult:
    """What a task reports about one archive; lengths mm, volumes mm^3, times s.

    ``files`` maps a file name to its content (a JSON-able dict, or bytes) to be written into
    the archive's result folder by the batch runner (which, unlike a remote worker, owns DIR).
    ``timings`` maps phase names (``read``, ``reconstruct``, ``register``, ``identify``,
    ``calibrate``) to seconds.
    """

    part_name: str = ""
    kind: str = ""
    action: str = ""
    n_defects: int | None = None
    n_excess: int | None = None
    n_missing: int | None = None
    total_volume_mm3: float | None = None
    largest_volume_mm3: float | None = None
    max_height_mm: float | None = None
    max_depth_mm: float | None = None
    registration_rmse_mm: float | None = None
    registration_fitness: float | None = None
    n_points: int | None = None
    timings: dict[str, float] = dataclasses.field(default_factory=dict)
    files: dict[str, Any] = dataclasses.field(default_factory=dict)


_MESH_CACHE: dict[str, Any] = {}


def cad_mesh(settings: BatchSettings) -> Any:
    """The CAD mesh (trimesh, part frame, mm) of the settings, loaded once per process."""
    mesh = _MESH_CACHE.get(settings.cad_sha256)
    if mesh is None:
        mesh = _load_cad_bytes(settings.cad_bytes, settings.cad_name)
        _MESH_CACHE.clear()
        _MESH_CACHE[settings.cad_sha256] = mesh
    return mesh


_PREPARED_CAD: dict[str, Any] = {}
#: Per-process counters of :func:`prepared_cad`: ``builds`` (CAD prepared: native mesh and
#: sharp edges built) and ``hits`` (served from the cache).
PREPARED_CAD_STATS = {"builds": 0, "hits": 0}
_PREPARED_CAD_LOCK = threading.Lock()


def prepared_cad(settings: BatchSettings) -> Any:
    """The settings' CAD model as a :class:`cvrepair_rs.identify.PreparedCad` (native mesh and
    sharp edges built), once per process: cached under the CAD file's content hash, so every
    archive a worker process inspects after its first reuses the search structures."""
    from cvrepair_rs.identify import PreparedCad

    with _PREPARED_CAD_LOCK:
        cad = _PREPARED_CAD.get(settings.cad_sha256)
        if cad is not None:
            PREPARED_CAD_STATS["hits"] += 1
            return cad
        cad = PreparedCad.from_mesh(cad_mesh(settings))
        cad.name = settings.cad_name
        cad.prepare(_stage_params(settings.params, "identify"))
        _PREPARED_CAD.clear()  # one batch, one CAD: do not hold the previous one's structures
        _PREPARED_CAD[settings.cad_sha256] = cad
        PREPARED_CAD_STATS["builds"] += 1
        return cad


def is_calibration_scan(scan: Any, calibration: Mapping[str, Any] | None) -> bool:
    """True when the archive is to be calibrated rather than inspected: a cross-section scan, or
    a scan of the calibration's standard part."""
    return _is_calibration(scan.kind, scan.part_name, calibration)


def _is_calibration(kind: str, part_name: str, calibration: Mapping[str, Any] | None) -> bool:
    if kind == "cross_section":
        return True
    standard = (calibration or {}).get("standard_part")
    return bool(standard) and part_name == standard


def _stage_params(params: Mapping[str, Any], section: str) -> Any:
    """The pydantic parameter model of a stage from its section of the batch params."""
    values = params.get(section)
    if values is None:
        return None
    if section == "identify":
        from cvrepair_rs.identify import IdentifyParams as model
    else:
        from cvrepair_rs.calibrate import CalibrationParams as model
    from pydantic import ValidationError

    from cvrepair_rs.errors import ConfigError

    try:
        return model.model_validate(values)
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(map(str, e['loc'])) or '(section)'}: {e['msg']} (got {e.get('input')!r})"
            for e in exc.errors())
        raise ConfigError(f"batch params [{section}] for {model.__name__}: {problems}") from None


def _defect_metrics(defects: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    excess = [d for d in defects if d.get("kind") == "excess"]
    missing = [d for d in defects if d.get("kind") == "missing"]
    volumes = [abs(float(d["volume_mm3"])) for d in defects]
    return {
        "n_defects": len(defects),
        "n_excess": len(excess),
        "n_missing": len(missing),
        "total_volume_mm3": float(sum(volumes)),
        "largest_volume_mm3": max(volumes) if volumes else 0.0,
        "max_height_mm": max((abs(float(d["max_height_mm"])) for d in excess), default=0.0),
        "max_depth_mm": max((abs(float(d["max_height_mm"])) for d in missing), default=0.0),
    }


def process_archive(path: str | os.PathLike[str], settings: BatchSettings,
                    companions: Sequence[str] = ()) -> ArchiveResult:
    """The real per-archive pipeline (the default task of :func:`run_batch`).

    Reads the archive. A calibration scan (see :func:`is_calibration_scan`) is calibrated with
    :func:`cvrepair_rs.calibrate.calibrate` -- a cross-section scan alone, a scan of another
    mount together with its ``companions`` (the cross-section scan of the same calibration set,
    which the runner finds beside it) -- and yields ``calibration.json``; its row reports the
    residual RMS of its own mount (mm). Any other archive is reconstructed in the part frame
    with the calibration's poses, registered to the CAD model and inspected with
    :func:`cvrepair_rs.identify.identify`, yielding ``defects.json`` (part frame, mm).
    Errors propagate; the runner turns them into a failed row.
    """
    from cvrepair_rs.archive import read_scan

    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    scan = read_scan(path)
    others = [read_scan(c) for c in companions]
    timings["read"] = time.perf_counter() - t0
    nominal = settings.calibration_sha256 == NOMINAL
    if is_calibration_scan(scan, settings.calibration):
        if nominal:
            raise InputError(f"{path}: a calibration scan (kind {scan.kind!r}) in a batch run with --allow-nominal: "
                             "calibrating needs the standard's nominal radius from a calibration.json; "
                             "run `cvrepair calibrate` on it, or give --calibration")
        from cvrepair_rs.calibrate import calibrate

        radius = float(settings.calibration.get("radius_nominal_mm", 25.0))
        t0 = time.perf_counter()
        calib = calibrate([scan, *others], radius_mm=radius,
                          params=_stage_params(settings.params, "calibration"))
        timings["calibrate"] = time.perf_counter() - t0
        own = calib.get("mounts", {}).get(scan.mount, {})
        return ArchiveResult(
            part_name=scan.part_name, kind=scan.kind, action="calibrate",
            registration_rmse_mm=_opt_float(own.get("residual_rms_mm")),
            n_points=_opt_int(own.get("n_points")),
            timings=timings, files={"calibration.json": calib})

    from cvrepair_rs.identify import identify

    t0 = time.perf_counter()
    cad = prepared_cad(settings)  # built by the first archive of this process, then reused
    inspection = identify(scan, None if nominal else settings.calibration, cad,
                          params=_stage_params(settings.params, "identify"))
    elapsed = time.perf_counter() - t0
    # identify reports its own phases; what is not reconstruct or register (CAD preparation,
    # deviation, segmentation) is the inspection proper
    phases = {k: float(inspection.timings.get(k, 0.0)) for k in ("reconstruct", "register")}
    timings.update(phases)
    timings["identify"] = max(0.0, elapsed - sum(phases.values()))
    reg = inspection.registration or {}
    cloud = getattr(inspection, "cloud", None)
    return ArchiveResult(
        part_name=scan.part_name, kind=scan.kind, action="identify",
        registration_rmse_mm=_opt_float(reg.get("rmse")),
        registration_fitness=_opt_float(reg.get("fitness")),
        n_points=None if cloud is None else int(len(cloud.points)),
        timings=timings, files={"defects.json": inspection.to_json()},
        **_defect_metrics(inspection.defects))


def _opt_int(value: Any) -> int | None:
    return None if value is None else int(value)


def _opt_float(value: Any) -> float | None:
    return None if value is None else float(value)


# --------------------------------------------------------------------------------------------
# Running one job (worker side)
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ArchiveJob:
    """One archive to process: its absolute path, content hash, record key (covering its
    companions too) and result folder name, the task to run, and which attempt this is."""

    path: str
    content_sha256: str
    key: str
    result_name: str
    task: Callable[..., ArchiveResult]
    attempt: int = 1
    #: other archives the task needs (the cross-section scan of a calibration set)
    companions: tuple[str, ...] = ()


def _utc_now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="microseconds").replace("+00:00", "Z")


def _worker_id() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


_THREADS_BOUND: int | None = None


def bound_rust_threads(n: int | None) -> int:
    """Bound the Rust (rayon) thread pool of this process to ``n`` threads, once.

    ``None`` keeps ``RAYON_NUM_THREADS`` when set, else shares the machine's cores among the
    threads of a Dask worker (or takes them all). Must run before the first Rust call of the
    process, which is why the runners call it first thing in every worker.
    """
    global _THREADS_BOUND
    if _THREADS_BOUND is None:
        from cvrepair_rs import _native

        if n is None and not os.environ.get("RAYON_NUM_THREADS"):
            threads_here = 1
            with contextlib.suppress(Exception):
                from distributed import get_worker

                threads_here = max(1, int(get_worker().state.nthreads))
            n = max(1, _cores() // threads_here)
        if n is not None:
            _native.set_num_threads(int(n))
        _THREADS_BOUND = _native.num_threads()
    return _THREADS_BOUND


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def run_archive(job: ArchiveJob, settings: BatchSettings, run_id: str = "") -> dict[str, Any]:
    """Run ``job.task`` on one archive and return ``{"record": row, "files": {...}}``.

    Never raises for a bad archive: any exception (a Rust panic included), a metric that does
    not fit its column, or a result file holding NaN/Infinity becomes a failed row naming its
    type and message, so the batch goes on. (KeyboardInterrupt and SystemExit still propagate.)
    """
    bound_rust_threads(settings.rust_threads)
    t_start = time.perf_counter()
    started = _utc_now()
    files: dict[str, Any] = {}
    try:
        extra = {"companions": job.companions} if job.companions else {}
        result = job.task(job.path, settings, **extra)
        if not isinstance(result, ArchiveResult):
            raise TypeError(f"task {_task_name(job.task)} returned {type(result).__name__}, "
                            "expected ArchiveResult")
        fields = _checked_fields(result)
        fields.update(status="ok", error_type="", error="")
        timings, files = result.timings, result.files
        _check_files(files, job.path)
    except (KeyboardInterrupt, SystemExit):
        raise
    except BaseException as exc:  # noqa: BLE001 -- a Rust panic (pyo3 PanicException) is a BaseException
        fields = {"status": "failed", "error_type": type(exc).__name__,
                  "error": str(exc) or type(exc).__name__,
                  "traceback": "".join(traceback.format_exception(exc)[-6:])}
        timings, files = {}, {}
    record = {
        **_empty_row(),
        **fields,
        **{f"t_{k}_s": float(v) for k, v in timings.items() if k in PHASES},
        "path": job.path,
        "content_sha256": job.content_sha256,
        "key": job.key,
        "settings_sha256": settings.settings_sha256,
        "result_dir": job.result_name,
        "attempts": job.attempt,
        "worker": _worker_id(),
        "run_id": run_id,
        "started_utc": started,
        "t_total_s": time.perf_counter() - t_start,
    }
    return {"record": record, "files": files}


class ResultFileError(CvRepairError):
    """A task's result file cannot be written as it is (NaN/Infinity, or not JSON-able)."""


_INT_FIELDS = {f.name for f in RESULT_SCHEMA if f.type == pa.int64()}
_FLOAT_FIELDS = {f.name for f in RESULT_SCHEMA if f.type == pa.float64()}


def _checked_fields(result: ArchiveResult) -> dict[str, Any]:
    """The row fields of a task's result, each converted to its column's type; a value that
    does not fit (``n_points="many"``) raises ``TypeError`` naming the field. Non-finite floats
    become null (shown as missing), never NaN in the table."""
    fields: dict[str, Any] = {}
    for f in dataclasses.fields(ArchiveResult):
        if f.name in ("timings", "files"):
            continue
        value = getattr(result, f.name)
        if value is not None:
            try:
                if f.name in _INT_FIELDS:
                    if isinstance(value, float) and not value.is_integer():
                        raise ValueError("not a whole number")
                    value = int(value)
                elif f.name in _FLOAT_FIELDS:
                    value = float(value)
                    value = value if math.isfinite(value) else None
                else:
                    value = str(value)
            except (TypeError, ValueError, OverflowError):
                raise TypeError(f"task result field {f.name} = {value!r} does not fit its "
                                "column") from None
        fields[f.name] = value
    return fields


def _first_nonfinite(obj: Any, where: str = "") -> str | None:
    """JSON path of the first NaN/Infinity in a JSON-like value (numpy arrays included)."""
    import numpy as np

    if isinstance(obj, float):
        return None if math.isfinite(obj) else where or "(top level)"
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind in "fc" and not np.isfinite(obj).all():
            index = tuple(int(i) for i in np.argwhere(~np.isfinite(obj))[0])
            return f"{where}[{', '.join(map(str, index))}]"
        return None
    if isinstance(obj, np.floating):
        return None if np.isfinite(obj) else where
    if isinstance(obj, Mapping):
        for key, value in obj.items():
            found = _first_nonfinite(value, f"{where}.{key}" if where else str(key))
            if found:
                return found
    elif isinstance(obj, (list, tuple)):
        for i, value in enumerate(obj):
            found = _first_nonfinite(value, f"{where}[{i}]")
            if found:
                return found
    return None


def _check_files(files: Mapping[str, Any], archive: str) -> None:
    """Refuse result files that could not be written as they are: a result file never holds
    NaN or Infinity (CONVENTIONS), and a file the runner cannot serialise would otherwise fail
    in the runner, after the task, outside any archive's row."""
    from cvrepair_rs.io import _jsonable

    for name, content in files.items():
        if isinstance(content, (bytes, bytearray)):
            continue
        where = _first_nonfinite(content)
        if where is not None:
            raise ResultFileError(f"{archive}: the result {name} would hold NaN or Infinity at "
                                  f"{where}; nothing written for this archive")
        try:
            json.dumps(content, default=_jsonable, allow_nan=False)
        except (TypeError, ValueError) as exc:
            raise ResultFileError(f"{archive}: the result {name} cannot be written as JSON "
                                  f"({exc})") from None


def _empty_row() -> dict[str, Any]:
    return {name: ("" if RESULT_SCHEMA.field(name).type == pa.string() else None)
            for name in RESULT_SCHEMA.names}


def _failed_output(job: ArchiveJob, settings: BatchSettings, run_id: str, error_type: str,
                   error: str) -> dict[str, Any]:
    record = {**_empty_row(), "path": job.path, "content_sha256": job.content_sha256,
              "key": job.key, "settings_sha256": settings.settings_sha256,
              "result_dir": job.result_name, "status": "failed", "error_type": error_type,
              "error": error, "attempts": job.attempt, "run_id": run_id,
              "started_utc": _utc_now()}
    return {"record": record, "files": {}}


# Local pool worker state: the settings arrive once per process through the initializer.
_WORKER_SETTINGS: BatchSettings | None = None


def _die_with(batch_pid: int) -> None:
    """End this worker process when the batch's process ``batch_pid`` ends, however it ends.

    A pool worker's parent is the forkserver, not the batch, and the pool's pipes stay open in
    every worker, so a worker would outlive a SIGKILLed batch (and keep the forkserver alive);
    the kernel's parent-death signal covers the forkserver, a thread waiting on the batch's
    pidfd covers the batch (the Rust calls release the GIL, so the thread runs during them).
    """
    import signal

    if os.getppid() != batch_pid:  # forked by the forkserver (not spawned by the batch itself)
        with contextlib.suppress(Exception):
            import ctypes

            PR_SET_PDEATHSIG = 1
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
    pidfd: int | None = None
    try:
        pidfd = os.pidfd_open(batch_pid)
    except ProcessLookupError:  # the batch is already gone
        os._exit(1)
    except (AttributeError, OSError):  # no pidfd on this system: poll instead
        pidfd = None

    def watch() -> None:
        if pidfd is not None:
            import select

            select.select([pidfd], [], [])  # readable once the process has ended
        else:
            while True:
                time.sleep(0.5)
                try:
                    os.kill(batch_pid, 0)
                except ProcessLookupError:
                    break
                except PermissionError:  # the pid was reused by another user's process
                    break
        os._exit(1)

    threading.Thread(target=watch, name="cvrepair-batch-watchdog", daemon=True).start()


def _init_local_worker(settings: BatchSettings, rust_threads: int, batch_pid: int | None = None) -> None:
    global _WORKER_SETTINGS
    import signal

    # Ctrl-C reaches the whole foreground process group; the batch's own process handles it
    # (records what is done, stops the pool), so a worker neither dies of it nor prints a
    # traceback.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    sys.excepthook = sys.__excepthook__  # the forkserver's quiet hook is for the forkserver only
    if batch_pid is not None:
        _die_with(batch_pid)
    _WORKER_SETTINGS = settings
    bound_rust_threads(rust_threads)
    if settings.task_name == _task_name(process_archive):
        # Pay the imports and the CAD preparation while the pool starts, not in the first archive.
        import cvrepair_rs.archive  # noqa: F401
        import cvrepair_rs.calibrate  # noqa: F401
        import cvrepair_rs.identify  # noqa: F401

        with contextlib.suppress(Exception):  # a bad CAD file fails each task, with its row
            prepared_cad(settings)


def _run_local_job(job: ArchiveJob, run_id: str) -> dict[str, Any]:
    assert _WORKER_SETTINGS is not None, "worker initializer did not run"
    return run_archive(job, _WORKER_SETTINGS, run_id)


def _identity(x: Any) -> Any:
    return x


# --------------------------------------------------------------------------------------------
# Records and the table (runner side)
# --------------------------------------------------------------------------------------------


def _safe_name(stem: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", stem).strip("._") or "archive"


def _write_output(out_dir: Path, output: dict[str, Any]) -> dict[str, Any]:
    """Write an archive's result files, then its record (last: the record means "done")."""
    record = dict(output["record"])
    folder = out_dir / "archives" / record["result_dir"]
    t0 = time.perf_counter()
    written: list[Path] = []
    try:
        for name, content in output.get("files", {}).items():
            if isinstance(content, (bytes, bytearray)):
                with atomic_write(folder / name, "wb") as fh:
                    fh.write(content)
            else:
                write_json(folder / name, content)
            written.append(folder / name)
    except (TypeError, ValueError, CvRepairError) as exc:
        # The content of this archive's result, not the folder, is at fault (the worker checks
        # it, a custom runner may not): a failed row, and no partial set of result files.
        for path in written:
            with contextlib.suppress(OSError):
                path.unlink()
        record.update(status="failed", error_type=type(exc).__name__,
                      error=f"{record.get('path', '')}: a result file cannot be written ({exc})")
    record["t_write_s"] = time.perf_counter() - t0
    record["finished_utc"] = _utc_now()
    record["format"], record["version"] = RECORD_FORMAT, RECORD_VERSION
    write_json(folder / "record.json", _finite(record))
    return record


def _finite(record: dict[str, Any]) -> dict[str, Any]:
    # A NaN metric (e.g. from a custom task) must not make the record unwritable; it becomes
    # null, which the table shows as missing.
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
            for k, v in record.items()}


def read_records(out_dir: str | os.PathLike[str]) -> dict[str, dict[str, Any]]:
    """Every readable ``record.json`` under ``DIR/archives``, keyed by result folder name.

    A record that is not valid JSON (impossible with atomic writes, but a user may edit) is
    ignored, so its archive is redone.
    """
    records: dict[str, dict[str, Any]] = {}
    base = Path(out_dir) / "archives"
    if not base.is_dir():
        return records
    for p in sorted(base.glob("*/record.json")):
        try:
            rec = read_json(p, "batch record")
        except CvRepairError:
            continue
        if rec.get("format") == RECORD_FORMAT:
            records[p.parent.name] = rec
    return records


def records_table(records: Sequence[Mapping[str, Any]]) -> pa.Table:
    """The result table (:data:`RESULT_SCHEMA`) of the given records, one row each, in order."""
    columns = {name: [rec.get(name) for rec in records] for name in RESULT_SCHEMA.names}
    return pa.table(columns, schema=RESULT_SCHEMA)


def write_table(table: pa.Table, out_dir: Path) -> tuple[Path, Path]:
    """Write the table as ``results.parquet`` and ``results.csv`` in ``out_dir``, atomically."""
    import pyarrow.csv as pacsv
    import pyarrow.parquet as pq

    parquet, csv = out_dir / "results.parquet", out_dir / "results.csv"
    with atomic_path(parquet) as tmp:
        pq.write_table(table, tmp)
    with atomic_path(csv) as tmp:
        pacsv.write_csv(table, tmp)
    return parquet, csv


@contextlib.contextmanager
def _exclusive(out_dir: Path) -> Iterator[None]:
    # Two batches writing the same records would race; the lock dies with its process, so a
    # killed batch never blocks its rerun.
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        lock = open(out_dir / ".batch.lock", "w")  # noqa: SIM115 -- closed below
    except OSError as exc:
        raise InputError(f"{out_dir}: --out cannot be written ({type(exc).__name__}: "
                         f"{exc.strerror or exc}); expected a folder this user can write") from None
    with lock as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise InputError(f"{out_dir}: another cvrepair batch is writing to this folder") from None
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


# --------------------------------------------------------------------------------------------
# Runners
# --------------------------------------------------------------------------------------------


def _run_inline(jobs: Sequence[ArchiveJob], settings: BatchSettings, run_id: str,
                on_output: Callable[[ArchiveJob, dict[str, Any]], None], **_: Any) -> None:
    for job in jobs:
        on_output(job, run_archive(job, settings, run_id))


def _run_local(jobs: Sequence[ArchiveJob], settings: BatchSettings, run_id: str,
               on_output: Callable[[ArchiveJob, dict[str, Any]], None], *, workers: int,
               rust_threads: int, max_attempts: int) -> None:
    """Process pool with at most ``workers`` jobs in flight (so every job in flight is running).

    When a worker process dies (killed, out of memory, crashed) the pool breaks and every job in
    flight fails with it, the guilty one and its innocent neighbours alike. They are resubmitted
    to a fresh pool as *suspects*, each run alone, so that a further death is attributable: a
    job is recorded as failed (``WorkerLost``) only when its worker died while it ran alone and
    it has had ``max_attempts`` attempts.
    """
    pending: deque[ArchiveJob] = deque(jobs)
    suspects: set[str] = set()
    # Never fork a process whose Rust thread pool may already be running (its threads would not
    # survive the fork): workers come from a fresh forkserver (or spawn).
    method = "forkserver" if "forkserver" in multiprocessing.get_all_start_methods() else "spawn"
    ctx = multiprocessing.get_context(method)
    if method == "forkserver":
        _start_forkserver()
    while pending:
        broken = False
        crowd: int | None = None
        inflight: dict[cf.Future[dict[str, Any]], ArchiveJob] = {}
        pool = cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx,
                                      initializer=_init_local_worker,
                                      initargs=(settings, rust_threads, os.getpid()))
        try:
            while pending or inflight:
                while pending and not broken and len(inflight) < workers:
                    solo = pending[0].key in suspects
                    if (solo and inflight) or any(j.key in suspects for j in inflight.values()):
                        break
                    job = pending.popleft()
                    try:
                        with _sigint_deferred():  # a worker is never half started
                            inflight[pool.submit(_run_local_job, job, run_id)] = job
                    except cf.process.BrokenProcessPool:
                        pending.appendleft(job)
                        broken = True
                if not inflight:
                    break
                n_running = len(inflight)
                done, _ = cf.wait(inflight, return_when=cf.FIRST_COMPLETED)
                retry: list[ArchiveJob] = []
                for fut in done:
                    job = inflight.pop(fut)
                    try:
                        output = fut.result()
                    except cf.process.BrokenProcessPool:
                        if crowd is None:  # jobs in flight when the pool broke
                            crowd = n_running
                        broken = True
                        alone = crowd == 1
                        if alone and job.attempt >= max_attempts:
                            on_output(job, _failed_output(
                                job, settings, run_id, "WorkerLost",
                                f"the worker process died {job.attempt} times while processing "
                                f"{job.path}"))
                        else:
                            suspects.add(job.key)
                            retry.append(dataclasses.replace(job, attempt=job.attempt + 1))
                        continue
                    except Exception as exc:  # e.g. a result that cannot be unpickled
                        output = _failed_output(job, settings, run_id, type(exc).__name__, str(exc))
                    on_output(job, output)
                pending.extendleft(reversed(retry))
                if broken and not inflight:
                    break
        except BaseException:
            # Interrupted (Ctrl-C) or failing: the jobs in flight are abandoned now rather than
            # waited for; what finished is recorded, and a rerun redoes the rest.
            _kill_pool(pool)
            raise
        finally:
            pool.shutdown(wait=True, cancel_futures=True)


def _start_forkserver() -> None:
    """Start multiprocessing's forkserver (if it is not running yet) with SIGINT ignored.

    An ignored signal stays ignored across exec, so the forkserver, the resource tracker and
    every worker forked from the forkserver ignore SIGINT from their first instruction: a Ctrl-C
    while they import cannot kill them with a traceback. SIGINT is blocked in this process
    while its handler is swapped, so a Ctrl-C in that window is delivered here afterwards,
    not lost.
    """
    import signal
    from multiprocessing import forkserver

    # a Ctrl-C while a worker is being requested must not leave the forkserver's traceback
    # under the batch's one-line message (cvrepair_rs._forkserver_quiet)
    forkserver.set_forkserver_preload(["cvrepair_rs._forkserver_quiet"])
    if threading.current_thread() is not threading.main_thread():
        forkserver.ensure_running()
        return
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    handler = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        forkserver.ensure_running()
    finally:
        signal.signal(signal.SIGINT, handler)
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)


@contextlib.contextmanager
def _sigint_deferred() -> Iterator[None]:
    """Hold SIGINT back (blocked, then delivered) while the block runs in the main thread.

    Submitting to the pool may start a worker process; interrupted halfway, the worker would be
    started but unknown to the pool, outlive the interruption's clean-up and fail with a
    traceback when it unpickles the pool's queues, which that clean-up removed."""
    import signal

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)


def _kill_pool(pool: cf.ProcessPoolExecutor) -> None:
    """SIGKILL a process pool's workers (the executor has no public way to end running jobs
    before Python 3.14), then let its management thread wind down. Killed first: a worker
    still unpickling its start-up data when the pool's queues are removed would fail with a
    traceback."""
    processes = list(getattr(pool, "_processes", {}).values())
    for proc in processes:
        with contextlib.suppress(Exception):
            proc.kill()
    for proc in processes:
        with contextlib.suppress(Exception):
            proc.join(timeout=5)
    pool.shutdown(wait=False, cancel_futures=True)


def _run_dask(jobs: Sequence[ArchiveJob], settings: BatchSettings, run_id: str,
              on_output: Callable[[ArchiveJob, dict[str, Any]], None], *, client: Any,
              max_attempts: int) -> None:
    """Same tasks on a Dask distributed cluster (``client`` connected); each result is written
    as it arrives.

    A worker that dies mid-task has its tasks rescheduled by the scheduler (up to its
    ``distributed.scheduler.allowed-failures``); ``retries`` covers failures outside the task
    body. A task that still fails becomes a failed row. On an interruption the tasks not yet
    finished are cancelled on the cluster.
    """
    import asyncio

    from distributed import as_completed

    # A task (not scattered data): if every worker holding it dies, the scheduler recomputes
    # it from the graph instead of failing the batch.
    settings_future = client.submit(_identity, settings, pure=False,
                                    key=f"cvrepair-batch-settings-{run_id}")
    futures = client.map(run_archive, list(jobs), settings=settings_future, run_id=run_id,
                         key=[f"cvrepair-batch-{run_id}-{i}" for i in range(len(jobs))],
                         pure=False, retries=max(0, max_attempts - 1))
    by_key = {fut.key: job for fut, job in zip(futures, jobs, strict=True)}
    try:
        for fut in as_completed(futures):
            job = by_key[fut.key]
            try:
                output = fut.result()
            except (Exception, asyncio.CancelledError) as exc:  # KilledWorker, lost connection
                output = _failed_output(job, settings, run_id, type(exc).__name__, str(exc))
            on_output(job, output)
            fut.release()
    except BaseException:
        with contextlib.suppress(Exception):
            client.cancel(futures)
        raise
    finally:
        settings_future.release()


#: Schemes of Dask scheduler addresses that name a host and a port.
_HOST_PORT_SCHEMES = ("tcp", "tls", "ws", "wss", "ucx")


def connect_scheduler(scheduler: Any, timeout_s: float = 30.0) -> tuple[Any, bool]:
    """A ``distributed.Client`` for ``scheduler`` and whether it is ours to close.

    A string must be a scheduler address (``tcp://HOST:PORT``, or another scheme Dask knows);
    anything else is refused at once. No scheduler answering within ``timeout_s`` seconds is an
    :class:`InputError` naming the address, not a wait without end or a traceback. An existing
    ``Client`` is returned as it is.
    """
    from distributed import Client

    if isinstance(scheduler, Client):
        return scheduler, False
    if not isinstance(scheduler, str):
        raise InputError(f"--scheduler: expected a Dask scheduler address such as "
                         f"tcp://HOST:8786 or a distributed.Client, got {type(scheduler).__name__}")
    if not (math.isfinite(timeout_s) and timeout_s > 0):
        raise InputError(f"--scheduler-timeout-s: expected a number of seconds > 0, got {timeout_s!r}")
    from distributed.comm.addressing import parse_address, parse_host_port
    from distributed.comm.registry import backends

    address = scheduler.strip()
    expected = "expected an address such as tcp://HOST:8786"
    try:
        scheme, location = parse_address(address, strict=True)
    except ValueError:
        raise InputError(f"--scheduler {scheduler!r}: not a Dask scheduler address ({expected})") from None
    if scheme not in backends:
        raise InputError(f"--scheduler {scheduler!r}: unknown protocol {scheme!r} (known: "
                         f"{', '.join(sorted(backends))}; {expected})")
    if scheme in _HOST_PORT_SCHEMES:
        try:
            host, port = parse_host_port(location)
        except ValueError as exc:
            raise InputError(f"--scheduler {scheduler!r}: {exc} ({expected})") from None
        if not host or not 0 < int(port) < 65536:
            raise InputError(f"--scheduler {scheduler!r}: needs a host and a port 1-65535 "
                             f"({expected})")
    try:
        client = Client(address, timeout=timeout_s)
    except (OSError, TimeoutError) as exc:
        raise InputError(f"--scheduler {address}: no Dask scheduler answered within "
                         f"{timeout_s:g} s (is `dask scheduler` running there and reachable? "
                         f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''})"
                         ) from None
    return client, True


def _progress(total: int, enabled: bool) -> Any:
    from rich.progress import (BarColumn, MofNCompleteColumn, Progress, ProgressColumn,
                               TextColumn, TimeElapsedColumn, TimeRemainingColumn)
    from rich.text import Text

    class RateColumn(ProgressColumn):
        def render(self, task: Any) -> Text:
            speed = task.finished_speed or task.speed
            return Text("-- archives/min" if speed is None else f"{speed * 60:.1f} archives/min")

    return Progress(TextColumn("[bold]batch"), BarColumn(), MofNCompleteColumn(), RateColumn(),
                    TextColumn("[red]{task.fields[failed]} failed"), TimeElapsedColumn(),
                    TextColumn("ETA"), TimeRemainingColumn(), disable=not enabled, transient=False)


def run_batch(inputs: Iterable[str | os.PathLike[str]], *, calibration: str | os.PathLike[str] | None,
              cad: str | os.PathLike[str], out_dir: str | os.PathLike[str],
              workers: int | None = None, scheduler: Any = None,
              params: Mapping[str, Any] | None = None,
              task: Callable[[str, BatchSettings], ArchiveResult] | None = None,
              rust_threads: int | None = None, max_attempts: int = 3,
              retry_failed: bool = False, progress: bool = False,
              table_interval_s: float = 60.0, replace: bool = False,
              scheduler_timeout_s: float = 30.0, allow_nominal: bool = False) -> pa.Table:
    """Process every archive of ``inputs``; return the result table (one row per archive).

    ``calibration`` is a ``calibration.json``, ``cad`` the part's CAD mesh (STL/OBJ/PLY, mm,
    part frame); with the default task both are checked before anything runs.
    ``calibration=None`` needs ``allow_nominal=True`` (each archive's nominal poses; see
    :func:`make_settings`). Results go to
    ``out_dir``: per archive ``archives/<name>/`` with ``defects.json`` (or
    ``calibration.json``) and ``record.json``; the table as ``results.parquet`` and
    ``results.csv`` (:data:`RESULT_SCHEMA`).

    The table covers every archive the folder holds a result for: first this run's inputs, in
    input order, then the archives of earlier runs into the same folder that are not among the
    inputs, by path and by content (their latest record each, sorted by path). ``replace=True`` writes a table of this
    run's inputs only (the earlier records stay in ``archives/``; a later run without
    ``replace`` brings them back). The table's schema metadata ``cvrepair.batch.inputs`` holds
    the number of rows that are this run's inputs.

    Execution: ``scheduler`` (``tcp://host:port`` or a ``distributed.Client``) runs the tasks on
    a Dask cluster (an address is refused when malformed, and when no scheduler answers within
    ``scheduler_timeout_s`` s); otherwise a local pool of ``workers`` processes (default: one
    per core; ``0`` runs in this process), each with a Rust pool of ``rust_threads`` threads
    (default: cores // workers), so the two levels never oversubscribe the machine. Local
    workers ignore SIGINT (the batch's own process handles it) and end themselves when the
    batch's process dies.

    Nothing is lost: a bad archive gives a failed row and the batch goes on; every finished
    archive is recorded atomically at once; the table is written at the end of every run,
    interrupted (KeyboardInterrupt, re-raised after the table is written) or not; archives
    already recorded under the same content and settings hash are skipped (failed ones too,
    unless ``retry_failed``, except failures of the machinery such as a lost worker, which are
    always retried); a job whose worker process died is retried up to ``max_attempts``
    attempts in all.

    ``task`` replaces the per-archive function (default :func:`process_archive`, the real
    pipeline); it is called as ``task(path, settings)`` (plus ``companions=`` for the
    non-cross-section scans of a calibration set) in a worker and must return an
    :class:`ArchiveResult`. ``params`` maps ``identify`` / ``calibration`` to those stages'
    parameters (validated before anything runs). While the batch runs, the table of the
    archives done so far is rewritten at most every ``table_interval_s`` seconds.
    """
    task = task or process_archive
    if max_attempts < 1:
        raise InputError(f"--max-attempts: max_attempts must be >= 1, got {max_attempts}")
    if workers is not None and workers < 0:
        raise InputError(f"--workers: workers must be >= 0, got {workers}")
    if rust_threads is not None and rust_threads < 1:
        raise InputError(f"--rust-threads: rust_threads must be >= 1, got {rust_threads}")
    out = Path(out_dir).resolve()
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: --out must be a folder, and this is an existing file")
    paths = expand_inputs(inputs)
    settings = make_settings(calibration, cad, params, task, allow_nominal=allow_nominal)
    n_workers = _cores() if workers is None else workers
    if scheduler is None:
        threads = rust_threads or max(1, _cores() // max(1, n_workers))
    else:
        threads = rust_threads
    settings = dataclasses.replace(settings, rust_threads=threads)
    run_id = f"{_dt.datetime.now(_dt.UTC):%Y%m%dT%H%M%S}-{uuid.uuid4().hex[:8]}"

    # connect before the hashing and planning of thousands of archives, not after
    client, own_client = (None, False) if scheduler is None else connect_scheduler(
        scheduler, scheduler_timeout_s)
    try:
        with _exclusive(out):
            return _run_batch_locked(paths, settings, task, out, run_id, client=client,
                                     n_workers=n_workers, threads=threads,
                                     rust_threads=rust_threads, max_attempts=max_attempts,
                                     retry_failed=retry_failed, progress=progress,
                                     table_interval_s=table_interval_s, replace=replace)
    finally:
        if own_client:
            with contextlib.suppress(Exception):
                client.close()


def _run_batch_locked(paths: Sequence[Path], settings: BatchSettings, task: Callable[..., Any],
                      out: Path, run_id: str, *, client: Any, n_workers: int, threads: int | None,
                      rust_threads: int | None, max_attempts: int, retry_failed: bool,
                      progress: bool, table_interval_s: float, replace: bool) -> pa.Table:
    row_names, todo = _plan(paths, settings, task, out, run_id, retry_failed)
    _write_manifest(out, settings, run_id, len(paths), len(todo))
    # records by result folder: those done before, then each one as it is written
    known = read_records(out)
    last_table = time.monotonic()
    interrupted = False
    with _progress(len(todo), progress) as bar:
        bar_task = bar.add_task("batch", total=len(todo), failed=0)
        failed = 0

        def on_output(job: ArchiveJob, output: dict[str, Any]) -> None:
            nonlocal failed, last_table
            record = _write_output(out, output)
            known[record["result_dir"]] = record
            failed += record["status"] != "ok"
            bar.update(bar_task, advance=1, failed=failed)
            if time.monotonic() - last_table > table_interval_s:
                # a table of what is done so far, for whoever watches a long batch
                write_table(_table_of(paths, row_names, known, replace), out)
                last_table = time.monotonic()

        try:
            if not todo:
                pass
            elif client is not None:
                _run_dask(todo, settings, run_id, on_output, client=client,
                          max_attempts=max_attempts)
            elif n_workers == 0:
                bound_rust_threads(rust_threads)
                _run_inline(todo, settings, run_id, on_output)
            else:
                _run_local(todo, settings, run_id, on_output, workers=min(n_workers, len(todo)),
                           rust_threads=threads or 1, max_attempts=max_attempts)
        except KeyboardInterrupt:
            interrupted = True

    # the final table comes from the records on disk, the ground truth; it is written whatever
    # happened above, so every finished archive is in it
    table = _table_of(paths, row_names, read_records(out), replace)
    write_table(table, out)
    missing = sum(1 for name in row_names if not (out / "archives" / name / "record.json").is_file())
    _write_manifest(out, settings, run_id, len(paths), len(todo),
                    finished=not interrupted and not missing, interrupted=interrupted)
    if interrupted:
        raise KeyboardInterrupt
    if missing:
        raise CvRepairError(f"{out}: {missing} archives have no record after the batch; rerun "
                            "it to finish them")
    return table


def _table_of(paths: Sequence[Path], row_names: Sequence[str],
              records: Mapping[str, Mapping[str, Any]], replace: bool = False) -> pa.Table:
    """The table: the inputs that have a record, in input order, each with its own path
    (identical bytes under two names share one record); then, unless ``replace``, the latest
    record of every other archive path in the folder (earlier runs' inputs), sorted by path.
    Schema metadata ``cvrepair.batch.inputs``: the number of rows that are inputs."""
    rows = [{**records[name], "path": str(p)}
            for p, name in zip(paths, row_names, strict=True) if name in records]
    n_inputs = len(rows)
    if not replace:
        # an archive is known by its content: an earlier record of bytes that are among the
        # inputs (renamed, or redone under new settings) is superseded by the input's row
        used = set(row_names)
        inputs = {str(p) for p in paths}
        contents = {records[name].get("content_sha256") for name in row_names if name in records}
        contents.discard("")
        latest: dict[str, Mapping[str, Any]] = {}
        for name, rec in records.items():
            path = str(rec.get("path", ""))
            if name in used or path in inputs or rec.get("content_sha256") in contents:
                continue
            if path not in latest or str(rec.get("finished_utc", "")) > str(
                    latest[path].get("finished_utc", "")):
                latest[path] = rec
        rows += [latest[p] for p in sorted(latest)]
    table = records_table(rows)
    return table.replace_schema_metadata({**(table.schema.metadata or {}),
                                          b"cvrepair.batch.inputs": str(n_inputs).encode()})


def input_rows(table: pa.Table) -> int:
    """How many leading rows of a table returned (or written) by :func:`run_batch` are the
    inputs of that run; the rest come from earlier runs into the same folder."""
    meta = table.schema.metadata or {}
    return int(meta.get(b"cvrepair.batch.inputs", table.num_rows))


def _plan(paths: Sequence[Path], settings: BatchSettings, task: Callable[..., ArchiveResult],
          out: Path, run_id: str, retry_failed: bool) -> tuple[list[str], list[ArchiveJob]]:
    """The result folder of every input (in input order) and the jobs still to do: inputs whose
    key (content + settings [+ companions]) has a finished record are skipped, identical bytes
    under two names are processed once, and unreadable inputs get their failed record now."""
    existing = read_records(out)
    by_key = {r["key"]: (name, r) for name, r in existing.items()
              if r.get("key") and r.get("settings_sha256") == settings.settings_sha256}
    row_names: list[str] = []
    todo: list[ArchiveJob] = []
    queued: set[str] = set()
    hashes = dict(zip(paths, _hash_all(paths), strict=True))
    companions_of = _calibration_sets(paths, settings.calibration)
    for p, content in hashes.items():
        stem = _safe_name(p.stem)
        if isinstance(content, OSError):
            # Unreadable: a failed row now, and retried on every rerun (no content key).
            name = f"{stem}-unreadable-{hashlib.sha256(str(p).encode()).hexdigest()[:12]}"
            job = ArchiveJob(str(p), "", "", name, task)
            _write_output(out, _failed_output(job, settings, run_id, type(content).__name__,
                                              f"{p}: cannot read the archive ({content})"))
            row_names.append(name)
            continue
        companions = companions_of.get(p, ())
        key = f"{content[:32]}-{settings.settings_sha256[:16]}"
        if companions:
            extra = "".join(h for c in companions if isinstance(h := hashes[c], str))
            key += "-" + hashlib.sha256(extra.encode()).hexdigest()[:8]
        hit = by_key.get(key)
        if hit is not None and _counts_as_done(hit[1], retry_failed):
            row_names.append(hit[0])
            continue
        name = hit[0] if hit is not None else f"{stem}-{hashlib.sha256(key.encode()).hexdigest()[:16]}"
        row_names.append(name)
        if key not in queued:
            queued.add(key)
            todo.append(ArchiveJob(str(p), content, key, name, task,
                                   companions=tuple(str(c) for c in companions)))
            by_key[key] = (name, {})
    return row_names, todo


def _peek(path: Path) -> tuple[str, str] | None:
    """(kind, part name) of an archive from its attributes alone; None when unreadable (the
    task will then report why)."""
    import h5py

    try:
        with h5py.File(path, "r") as f:
            kind = f.attrs.get("kind", "")
            part = f["part"].attrs.get("name", "") if "part" in f else ""
    except Exception:  # corrupt or truncated: not our business here
        return None
    as_text = (lambda v: v.decode() if isinstance(v, bytes) else str(v))
    return as_text(kind), as_text(part)


def _calibration_sets(paths: Sequence[Path], calibration: Mapping[str, Any]
                      ) -> dict[Path, tuple[Path, ...]]:
    """For each scan of the standard part that is not a cross-section scan, the cross-section
    scan of the standard part in the same folder (a calibration set is calibrated together: the
    stage axis and the mounting come from the cross-section scan). Scans without exactly one
    such companion get none, and their calibration fails with a message saying why."""
    standard = calibration.get("standard_part")
    if not standard:
        return {}
    peeks = {p: _peek(p) for p in paths}
    cross: dict[Path, list[Path]] = {}
    for p, pk in peeks.items():
        if pk is not None and pk[0] == "cross_section" and pk[1] == standard:
            cross.setdefault(p.parent, []).append(p)
    out: dict[Path, tuple[Path, ...]] = {}
    for p, pk in peeks.items():
        if pk is not None and pk[1] == standard and pk[0] != "cross_section":
            found = cross.get(p.parent, [])
            if len(found) == 1:
                out[p] = (found[0],)
    return out


def _hash_all(paths: Sequence[Path]) -> list[str | OSError]:
    """Content hashes of all inputs (or the error reading each); hashlib releases the GIL on
    large blocks, so a few threads overlap the reads of many archives."""
    def one(p: Path) -> str | OSError:
        try:
            return file_sha256(p)
        except OSError as exc:
            return exc

    with cf.ThreadPoolExecutor(max_workers=4) as pool:
        return list(pool.map(one, paths))


def _counts_as_done(record: Mapping[str, Any], retry_failed: bool) -> bool:
    if record.get("status") == "ok":
        return True
    return not retry_failed and record.get("error_type") not in TRANSIENT_ERRORS


def _write_manifest(out: Path, settings: BatchSettings, run_id: str, n_inputs: int, n_todo: int,
                    finished: bool = False, interrupted: bool = False) -> None:
    path = out / "batch.json"
    try:
        manifest = read_json(path, "batch manifest")
    except CvRepairError:
        manifest = {}
    runs = [r for r in manifest.get("runs", []) if r.get("run_id") != run_id]
    runs.append({"run_id": run_id, "archives": n_inputs, "processed": n_todo,
                 "finished": finished, "interrupted": interrupted, "at_utc": _utc_now()})
    manifest = {
        "format": "cvrepair.batch", "version": 1,
        "calibration": settings.calibration_path, "calibration_sha256": settings.calibration_sha256,
        "cad": settings.cad_name, "cad_sha256": settings.cad_sha256, "params": settings.params,
        "task": settings.task_name, "settings_sha256": settings.settings_sha256, "runs": runs,
    }
    write_json(path, manifest)
