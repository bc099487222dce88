"""Scan archives: the HDF5 file of one scan pass (format ``cvrepair.scan``, version 1).

The layout is fixed by the project's CONVENTIONS (``/scanner``, ``/stage``, ``/profiles``,
``/part``, optional ``/truth``). Profile points are laser-frame (L) coordinates in mm, NaN where
the scanner returned nothing; ``theta`` is the stage encoder angle in rad; every transform is a
4x4 float64 ``T_a_b`` mapping frame b to frame a.

The reader validates everything before it returns (format, version, each attribute and dataset,
shapes, dtypes, station indices, finite times and angles, rigid transforms, at least one valid
point) and raises :class:`~cvrepair_rs.errors.ArchiveError` naming the file, the dataset and what
was expected; it never returns half a scan. The writer is atomic and deterministic: the same
:class:`Scan` always produces the same bytes (no HDF5 timestamps, fixed file-format bounds, fixed
attribute order).
"""

from __future__ import annotations

import os
import stat
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from cvrepair_rs.errors import ArchiveError, InputError
from cvrepair_rs.frames import check_transform
from cvrepair_rs.io import atomic_path

FORMAT = "cvrepair.scan"
VERSION = 1

#: /scanner attributes and their types (CONVENTIONS).
SCANNER_ATTRS: dict[str, type] = {
    "model": str,
    "mount": str,
    "points_per_profile": int,
    "x_pitch_mm": float,
    "z_resolution_mm": float,
    "line_rate_hz": float,
}
STAGE_ATTRS: dict[str, type] = {"model": str, "nominal_speed_rad_s": float}
ROOT_ATTRS: dict[str, type] = {
    "format": str,
    "version": int,
    "units": str,
    "created": str,
    "description": str,
    "kind": str,
}
PART_ATTRS: dict[str, type] = {"name": str, "cad": str}

#: Largest stage angle magnitude accepted, rad (about 160 000 revolutions). float64 still resolves
#: 1e-10 rad there; beyond it an "angle" is corrupt data, whose sine and cosine mean nothing.
THETA_LIMIT_RAD = 1e6

#: A scan whose stage angles span less than this never turned (an encoder step is ~1e-5 rad).
MIN_ROTATION_RAD = 1e-6

# HDF5 file-format bounds are pinned so the bytes do not depend on the installed HDF5's default.
_LIBVER = ("v110", "v110")


@dataclass
class Scan:
    """One scan pass, as stored in an archive.

    ``x``, ``z``: (M, P) laser-frame profile coordinates in mm, NaN = invalid (float32 in the
    file; the simulator may hold float64 in memory, which the writer rounds to float32).
    ``t``: (M,) s; ``theta``: (M,) stage encoder angle, rad; ``station``: (M,) int32 index into
    ``T_table_laser_nominal`` (K, 4, 4), the nominal scanner poses ``T_table_laser`` per station.
    ``T_stage_part0_nominal``: nominal part mounting at theta = 0 (``T_stage_part0``).
    ``truth``: the simulator's ``/truth`` (datasets and attributes in one dict) or None.
    """

    x: np.ndarray
    z: np.ndarray
    t: np.ndarray
    theta: np.ndarray
    station: np.ndarray
    T_table_laser_nominal: np.ndarray
    scanner: dict[str, Any]
    stage: dict[str, Any]
    part_name: str
    cad: str
    T_stage_part0_nominal: np.ndarray
    kind: str = "other"
    description: str = ""
    created: str = "1970-01-01T00:00:00Z"
    intensity: np.ndarray | None = None
    truth: dict[str, Any] | None = None
    path: Path | None = field(default=None, compare=False)
    #: the archive's transforms :func:`read_scan` projected onto a rotation (records of
    #: :meth:`cvrepair_rs.frames.TransformCorrection.to_json`); reconstruction reports them.
    transform_corrections: list[dict[str, Any]] = field(default_factory=list, compare=False)

    @property
    def mount(self) -> str:
        """The scanner's physical mounting name (archives with one mount share a calibration)."""
        return str(self.scanner["mount"])

    @property
    def num_profiles(self) -> int:
        """M, the number of profiles."""
        return int(self.x.shape[0])

    @property
    def points_per_profile(self) -> int:
        """P, the number of points per profile."""
        return int(self.x.shape[1])

    @property
    def valid(self) -> np.ndarray:
        """(M, P) bool: points where both x and z are finite."""
        return np.isfinite(self.x) & np.isfinite(self.z)


def _text(value: Any) -> str:
    if isinstance(value, bytes):
        return value.decode("utf-8")
    if isinstance(value, np.ndarray) and value.shape == ():
        return _text(value.item())
    return str(value)


def _attrs(obj: h5py.HLObject, spec: dict[str, type], where: str, fail) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, typ in spec.items():
        if key not in obj.attrs:
            fail(f"{where}: missing attribute {key!r} (expected {typ.__name__})")
        raw = obj.attrs[key]
        try:
            if typ is str:
                if not isinstance(raw, (str, bytes, np.bytes_, np.str_)):
                    raise TypeError
                out[key] = _text(raw)
            elif typ is int:
                val = np.asarray(raw)
                if val.shape != () or val.dtype.kind not in "iu":
                    raise TypeError
                out[key] = int(val)
            else:
                val = np.asarray(raw)
                if val.shape != () or val.dtype.kind not in "iuf":
                    raise TypeError
                out[key] = float(val)
                if not np.isfinite(out[key]):
                    fail(f"{where}: attribute {key!r} = {out[key]} must be finite")
        except (TypeError, ValueError):
            fail(f"{where}: attribute {key!r} = {raw!r} is not a {typ.__name__}")
    return out


def _dataset(f: h5py.File, name: str, shape: tuple[int | None, ...], dtype: np.dtype, fail, *, read: bool = True
             ) -> np.ndarray | None:
    if name not in f:
        fail(f"missing dataset /{name} (expected {dtype} array of shape {_shape_text(shape)})")
    ds = f[name]
    if not isinstance(ds, h5py.Dataset):
        fail(f"/{name} is a group, expected a {dtype} dataset")
    # Either byte order: the contract names the type, not the order, and HDF5 records it; the
    # data are converted to native order on read (as the Rust core's reader does).
    if ds.dtype.kind != dtype.kind or ds.dtype.itemsize != dtype.itemsize:
        fail(f"dataset /{name} has dtype {ds.dtype}, expected {dtype}")
    if len(ds.shape) != len(shape) or any(e is not None and e != a for e, a in zip(shape, ds.shape)):
        fail(f"dataset /{name} has shape {ds.shape}, expected {_shape_text(shape)}")
    return np.ascontiguousarray(ds[()], dtype=dtype) if read else None


def _shape_text(shape: tuple[int | None, ...]) -> str:
    names = iter("MPK")
    text = ", ".join(str(s) if s is not None else next(names) for s in shape)
    return f"({text},)" if len(shape) == 1 else f"({text})"


def read_scan(path: str | os.PathLike[str], *, load_truth: bool = False, require_rotation: bool = True,
              load_intensity: bool = True) -> Scan:
    """Read and validate a scan archive; ``load_truth`` also loads ``/truth`` (tests only).
    ``load_intensity=False`` leaves ``Scan.intensity`` None for a stage that does not use it
    (the dataset is still checked, not read: an (M, P) uint16 array, 7 MB at 2880 x 1280, and
    the cloud's float32 copy of it, twice that, are then never made).

    Raises :class:`ArchiveError` naming the file, the dataset or attribute, and what was
    expected, for a path that is not a regular file (a folder, or a FIFO that would block),
    any deviation from the CONVENTIONS layout, an empty scan (no profiles or no points), one
    whose points are all invalid, and (``require_rotation``, the default) one whose stage never
    turned: every stage reconstructs the part through its rotation.
    """
    p = Path(path)

    def fail(msg: str) -> None:
        raise ArchiveError(f"{p}: {msg}")

    try:
        st = os.stat(p)
    except FileNotFoundError:
        fail("scan archive not found")
    except OSError as exc:
        fail(f"cannot read the scan archive ({exc.strerror or exc})")
    if not stat.S_ISREG(st.st_mode):
        fail(f"is {'a folder' if stat.S_ISDIR(st.st_mode) else 'not a regular file (a FIFO, device or socket)'}; "
             "expected an HDF5 scan archive")
    try:
        with h5py.File(p, "r") as f:
            scan = _read_open(f, p, fail, load_truth, load_intensity)
    except ArchiveError:
        raise
    except (OSError, KeyError, ValueError, RuntimeError, TypeError) as exc:
        # h5py reports truncation and corruption as OSError/KeyError; never let those leak.
        raise ArchiveError(
            f"{p}: not a readable cvrepair.scan HDF5 archive (truncated or corrupt?): {exc}"
        ) from None
    if require_rotation:
        check_rotation(scan)
    return scan


def check_rotation(scan: Scan) -> None:
    """Refuse a scan whose stage never turned (all ``theta`` within :data:`MIN_ROTATION_RAD`):
    its profiles all lie on one line of the part, so no stage can reconstruct, calibrate or
    inspect it. Raises :class:`ArchiveError` naming the scan's file."""
    theta = np.asarray(scan.theta, dtype=np.float64)
    span = float(theta.max() - theta.min())
    if span < MIN_ROTATION_RAD:
        msg = (f"profiles/theta: the stage never turned: all {theta.size} profile(s) at theta = {theta[0]:.6g} rad "
               f"(span {span:.3g} rad, expected at least {MIN_ROTATION_RAD:g}); every stage needs the part turning")
        where = f"{scan.path}: " if scan.path is not None else ""
        raise ArchiveError(where + msg)


def _read_open(f: h5py.File, p: Path, fail, load_truth: bool, load_intensity: bool = True) -> Scan:
    if "format" not in f.attrs:
        fail(f"missing root attribute 'format' (expected {FORMAT!r}); not a scan archive")
    fmt = _text(f.attrs["format"])
    if fmt != FORMAT:
        fail(f"root attribute format = {fmt!r}, expected {FORMAT!r}")
    root = _attrs(f, ROOT_ATTRS, "/", fail)
    if root["version"] != VERSION:
        fail(f"root attribute version = {root['version']}, expected {VERSION} (this reader reads version {VERSION} only)")
    if root["units"] != "mm":
        fail(f"root attribute units = {root['units']!r}, expected 'mm'")
    for grp in ("scanner", "stage", "profiles", "part"):
        if grp not in f or not isinstance(f[grp], h5py.Group):
            fail(f"missing group /{grp}")
    scanner = _attrs(f["scanner"], SCANNER_ATTRS, "/scanner", fail)
    stage = _attrs(f["stage"], STAGE_ATTRS, "/stage", fail)
    part = _attrs(f["part"], PART_ATTRS, "/part", fail)

    T_tl = _dataset(f, "scanner/T_table_laser", (None, 4, 4), np.dtype("float64"), fail)
    K = T_tl.shape[0]
    if K == 0:
        fail("dataset /scanner/T_table_laser is empty, expected at least one station (K >= 1)")
    x = _dataset(f, "profiles/x", (None, None), np.dtype("float32"), fail)
    M, P = x.shape
    if M == 0 or P == 0:
        fail(f"dataset /profiles/x has shape {x.shape}: the scan is empty (expected M >= 1 profiles of P >= 1 points)")
    z = _dataset(f, "profiles/z", (M, P), np.dtype("float32"), fail)
    t = _dataset(f, "profiles/t", (M,), np.dtype("float64"), fail)
    theta = _dataset(f, "profiles/theta", (M,), np.dtype("float64"), fail)
    station = _dataset(f, "profiles/station", (M,), np.dtype("int32"), fail)
    intensity = None
    if "profiles/intensity" in f:
        intensity = _dataset(f, "profiles/intensity", (M, P), np.dtype("uint16"), fail, read=load_intensity)
    T_sp0 = _dataset(f, "part/T_stage_part0_nominal", (4, 4), np.dtype("float64"), fail)

    truth = None
    if load_truth and "truth" in f:
        truth = {}
        g = f["truth"]
        for key, val in g.attrs.items():
            if isinstance(val, (str, bytes)):
                truth[key] = _text(val)
            else:
                arr = np.asarray(val)
                truth[key] = arr.item() if arr.shape == () else arr
        for key, ds in g.items():
            if isinstance(ds, h5py.Dataset):
                truth[key] = ds[()]
    corrections: list = []
    try:
        T_tl = np.stack([check_transform(T_tl[k], f"{p}:/scanner/T_table_laser[{k}]", corrections=corrections) for k in range(K)])
        T_sp0 = check_transform(T_sp0, f"{p}:/part/T_stage_part0_nominal", corrections=corrections)
    except InputError as exc:
        raise ArchiveError(str(exc)) from None
    scan = Scan(
        x=x, z=z, t=t, theta=theta, station=station, T_table_laser_nominal=T_tl, scanner=scanner,
        stage=stage, part_name=part["name"], cad=part["cad"], T_stage_part0_nominal=T_sp0,
        kind=root["kind"], description=root["description"], created=root["created"],
        intensity=intensity, truth=truth, path=p, transform_corrections=[c.to_json() for c in corrections],
    )
    try:
        validate_scan(scan)
    except InputError as exc:
        fail(str(exc))
    return scan


def validate_scan(scan: Scan) -> None:
    """Check a :class:`Scan`'s content (shapes, stations, finite t/theta, rigid transforms,
    attributes, at least one valid point); raise :class:`InputError` naming the field."""
    x, z = np.asarray(scan.x), np.asarray(scan.z)
    if x.ndim != 2 or x.shape[0] == 0 or x.shape[1] == 0:
        raise InputError(f"profiles/x: expected a non-empty (M, P) array, got shape {x.shape}")
    M, P = x.shape
    if z.shape != (M, P):
        raise InputError(f"profiles/z: shape {z.shape} differs from profiles/x {x.shape}")
    for name in ("t", "theta", "station"):
        arr = np.asarray(getattr(scan, name))
        if arr.shape != (M,):
            raise InputError(f"profiles/{name}: shape {arr.shape}, expected ({M},) (one per profile)")
    if scan.intensity is not None and np.asarray(scan.intensity).shape != (M, P):
        raise InputError(f"profiles/intensity: shape {np.asarray(scan.intensity).shape}, expected ({M}, {P})")
    for name in ("t", "theta"):
        arr = np.asarray(getattr(scan, name), dtype=np.float64)
        bad = np.flatnonzero(~np.isfinite(arr))
        if bad.size:
            raise InputError(f"profiles/{name}: {bad.size} non-finite value(s), first at profile {bad[0]}; expected finite values")
    theta = np.asarray(scan.theta, dtype=np.float64)
    big = np.flatnonzero(np.abs(theta) > THETA_LIMIT_RAD)
    if big.size:
        raise InputError(f"profiles/theta: {big.size} value(s) beyond +-{THETA_LIMIT_RAD:g} rad, first {theta[big[0]]:.6g} at "
                         f"profile {big[0]}; expected a stage encoder angle (corrupt or not in rad?)")
    T_tl = np.asarray(scan.T_table_laser_nominal, dtype=np.float64)
    if T_tl.ndim != 3 or T_tl.shape[1:] != (4, 4) or T_tl.shape[0] == 0:
        raise InputError(f"scanner/T_table_laser: shape {T_tl.shape}, expected (K, 4, 4) with K >= 1")
    for k in range(T_tl.shape[0]):
        check_transform(T_tl[k], f"scanner/T_table_laser[{k}]")
    check_transform(np.asarray(scan.T_stage_part0_nominal), "part/T_stage_part0_nominal")
    st = np.asarray(scan.station)
    if st.dtype.kind not in "iu":
        raise InputError(f"profiles/station: dtype {st.dtype}, expected int32")
    if st.min() < 0 or st.max() >= T_tl.shape[0]:
        raise InputError(
            f"profiles/station: values span [{st.min()}, {st.max()}], expected 0..{T_tl.shape[0] - 1} "
            f"(indices into scanner/T_table_laser with K = {T_tl.shape[0]})"
        )
    if int(scan.scanner.get("points_per_profile", P)) != P:
        raise InputError(f"scanner attribute points_per_profile = {scan.scanner['points_per_profile']} but profiles have P = {P} points")
    missing = [k for k in SCANNER_ATTRS if k not in scan.scanner]
    if missing:
        raise InputError(f"scanner: missing attribute(s) {missing}")
    missing = [k for k in STAGE_ATTRS if k not in scan.stage]
    if missing:
        raise InputError(f"stage: missing attribute(s) {missing}")
    if not (np.isfinite(x) & np.isfinite(z)).any():
        raise InputError(f"profiles/x, profiles/z: all {M * P} points are invalid (NaN); the scan holds no data")


def write_scan(path: str | os.PathLike[str], scan: Scan) -> Path:
    """Write ``scan`` as a CONVENTIONS archive, atomically; returns the path.

    ``x``/``z`` are stored as float32 (their resolution, ~4 um at 100 mm, is far below any
    scanner's noise). Deterministic: no HDF5 timestamps, pinned format bounds, sorted truth keys.
    Raises :class:`ArchiveError` if the scan is not valid.
    """
    p = Path(path)
    try:
        validate_scan(scan)
    except InputError as exc:
        raise ArchiveError(f"{p}: refusing to write an invalid scan: {exc}") from None
    ds_kw = {"track_times": False}
    with atomic_path(p) as tmp:
        with h5py.File(tmp, "w", libver=_LIBVER, track_order=False) as f:
            f.attrs["format"] = FORMAT
            f.attrs["version"] = np.int64(VERSION)
            f.attrs["units"] = "mm"
            f.attrs["created"] = str(scan.created)
            f.attrs["description"] = str(scan.description)
            f.attrs["kind"] = str(scan.kind)
            g = f.create_group("scanner")
            for key, typ in SCANNER_ATTRS.items():
                g.attrs[key] = _attr_value(scan.scanner[key], typ)
            g.create_dataset("T_table_laser", data=np.asarray(scan.T_table_laser_nominal, dtype=np.float64), **ds_kw)
            g = f.create_group("stage")
            for key, typ in STAGE_ATTRS.items():
                g.attrs[key] = _attr_value(scan.stage[key], typ)
            g = f.create_group("profiles")
            g.create_dataset("x", data=np.asarray(scan.x, dtype=np.float32), **ds_kw)
            g.create_dataset("z", data=np.asarray(scan.z, dtype=np.float32), **ds_kw)
            g.create_dataset("t", data=np.asarray(scan.t, dtype=np.float64), **ds_kw)
            g.create_dataset("theta", data=np.asarray(scan.theta, dtype=np.float64), **ds_kw)
            g.create_dataset("station", data=np.asarray(scan.station, dtype=np.int32), **ds_kw)
            if scan.intensity is not None:
                g.create_dataset("intensity", data=np.asarray(scan.intensity, dtype=np.uint16), **ds_kw)
            g = f.create_group("part")
            g.attrs["name"] = str(scan.part_name)
            g.attrs["cad"] = str(scan.cad)
            g.create_dataset("T_stage_part0_nominal", data=np.asarray(scan.T_stage_part0_nominal, dtype=np.float64), **ds_kw)
            if scan.truth is not None:
                g = f.create_group("truth")
                for key in sorted(scan.truth):
                    val = scan.truth[key]
                    if isinstance(val, str):
                        g.attrs[key] = val
                    elif np.isscalar(val) or (isinstance(val, np.ndarray) and val.shape == ()):
                        g.attrs[key] = np.asarray(val).item() if not isinstance(val, (bool, np.bool_)) else int(val)
                    else:
                        arr = np.asarray(val)
                        if arr.dtype.kind == "U":
                            arr = arr.astype("S")
                        g.create_dataset(key, data=arr, **ds_kw)
    return p


def _attr_value(value: Any, typ: type) -> Any:
    if typ is str:
        return str(value)
    if typ is int:
        return np.int64(int(value))
    return np.float64(float(value))
