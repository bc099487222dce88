"""3-D reconstruction: laser profiles to a point cloud in any frame of the chain, with filters.

The chain is CONVENTIONS' (the paper's Eq. 11 with the misalignment compensated):
``p_P = inv(T_stage_part0) @ Rx(-theta) @ inv(T_table_stage) @ T_table_laser[station] @ (x, 0, z)``,
evaluated in Rust (``_native.laser_to_frame``) over all profiles at once; the artefact filters
(spike / mixed-pixel removal along profiles, statistical outliers, voxel grid, k-NN PCA normals)
are Rust too. Every output point keeps its provenance: profile, index in the profile, station and
the profile's theta.

Noise and scale come from the data: unless the caller gives ``spike_noise_mm``, the spike filter
uses the scan's depth noise measured by :func:`cvrepair_rs.noise.estimate_scan_noise` (the
archive's ``z_resolution_mm`` is only the quantisation step), and its model-error floor scales
with the measured point spacing (:func:`model_floor_mm`). The cloud records both
(``Cloud.noise``, ``Cloud.filter_noise_mm``, ``Cloud.filter_noise_source``).

Which poses to use comes from :func:`poses_for`: the calibration's entry for the archive's mount
(else the archive's nominal pose, with a warning), the part's mounting from a mounting file, else
from the calibration when the archive's part is the calibration's standard part, else nominal.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from cvrepair_rs import _native
from cvrepair_rs.archive import Scan
from cvrepair_rs.errors import CalibrationError, InputError
from cvrepair_rs.frames import check_transform
from cvrepair_rs.noise import NoiseEstimate, estimate_scan_noise

FRAMES = ("laser", "table", "stage", "part")

#: Largest residual of the least-squares parabola through 4 + 4 points at unit pitch around a
#: point where the profile's curvature jumps from 0 to 1 (a C1 blend, the rim of a lump or a
#: fillet): the spike filter's two-sided fit has to accept this much model error, in units of
#: ``pitch^2 / min_radius``.
CURVATURE_JUMP_RESIDUAL = 2.0 / 3.0
#: Smallest model-error floor, mm. Not data-dependent: it is the size of the small artefacts a
#: triangulation scanner makes on any surface at concave corners, rims and acute turns (light
#: scattered off a wall into the camera: bumps of up to 0.03 mm on the industrial preset; with a
#: floor of 0.01 mm the true points beside them went, 8 % false removals beside the stepped
#: shaft's steps, and 0.02 mm still lost a hole-rim edge point) and of float32 storage (3e-5 mm
#: at 1 m); no scan measures it, since it is neither noise nor a spike.
FLOOR_MIN_MM = 0.03


#: The spike filter runs on x stretched so that its 4 + 4 point window spans at least this many
#: depth-noise sigmas along x (module docs of :func:`filter_settings`).
STRETCH_NOISE_SPANS = 4.0


def model_floor_mm(pitch_mm: float, min_radius_mm: float) -> float:
    """The spike filter's model-error floor (mm): what a correct point may miss the filter's
    local parabola by on a surface whose curvature stays below ``1 / min_radius_mm`` but may
    jump (``CURVATURE_JUMP_RESIDUAL * pitch^2 / min_radius``, e.g. 0.067 mm at 1 mm pitch and
    R 10 mm, 1.7e-4 mm at 0.05 mm pitch), at least ``FLOOR_MIN_MM``. ``pitch_mm`` is the
    measured point spacing along profiles (laser frame)."""
    if not (min_radius_mm > 0 and np.isfinite(pitch_mm) and pitch_mm > 0):
        return FLOOR_MIN_MM
    return max(FLOOR_MIN_MM, CURVATURE_JUMP_RESIDUAL * pitch_mm**2 / min_radius_mm)


class FilterParams(BaseModel):
    """Artefact filters applied by :func:`reconstruct` (lengths mm).

    Data-dependent values default to None and are measured from the scan: ``spike_noise_mm``
    (the depth noise, :func:`cvrepair_rs.noise.estimate_scan_noise`) and ``spike_floor_mm``
    (:func:`model_floor_mm` of the measured pitch). The others are not data-dependent:
    ``spike_k_sigma`` / ``spike_k_mixed`` are multiples of the noise (false-removal rates of a
    Gaussian), ``spike_window`` / ``spike_max_index_span`` count points and columns,
    ``spike_min_radius_mm`` is a property of the parts (their tightest curvature in a profile),
    ``outlier_std_ratio`` is relative to the cloud's own spread, ``outlier_k`` / ``normal_k``
    count neighbours and ``voxel_mm`` is the user's choice of output density.

    ``spike_noise_margin`` (1.25) multiplies a *measured* noise (a given ``spike_noise_mm`` is
    used as is). The filter's own bounds are maxima over sets of points (a side of up to 10
    points is one surface when every residual is within 3 noise sigmas, the 4 + 4 two-sided fit
    within 2.5): at the true sigma a clean 10-point side fails that 2.7 % of the time and a
    two-sided set 9 %, and the point is then judged by the one-sided tests, which remove true
    points beside mixed pixels. The filter's targets (tests/test_foundation_filters.py: spike
    recall and precision >= 0.95, >= 99 % of true edges kept) were validated with the noise
    1.25x the true scatter on both presets; measured on the simulator, 1.0-1.15x fails them
    (paper marker part precision 0.85-0.95, a 25 mm cylinder's cross-section 0.90) and 1.2x is
    the smallest that passes. It is a property of the filter's tests, not of any scan.
    """

    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    spikes: bool = Field(True, description="remove spikes and mixed pixels along each profile")
    spike_window: int = Field(10, ge=2, le=32, description="valid neighbours fitted on each side")
    spike_noise_mm: float | None = Field(None, gt=0, description="depth noise std, mm; None = measured from the scan (noise.estimate_scan_noise)")
    spike_noise_margin: float = Field(1.25, ge=1, description="the measured noise is multiplied by this before the filter uses it (FilterParams docs)")
    spike_k_sigma: float = Field(4.5, gt=0, description="isolated-spike support threshold in standard errors")
    spike_k_mixed: float = Field(2.5, gt=0, description="mixed-pixel threshold (a point between two disagreeing sides), standard errors")
    spike_floor_mm: float | None = Field(None, ge=0, description="smallest support threshold (model error), mm; None = model_floor_mm(measured pitch, spike_min_radius_mm)")
    spike_min_radius_mm: float = Field(10.0, ge=0, description="smallest radius of curvature of real surfaces in a profile, mm (0 = no bound)")
    spike_max_index_span: int = Field(16, ge=2, description="neighbours searched within this many columns")
    outliers: bool = Field(False, description="statistical outlier removal on the 3-D cloud")
    outlier_k: int = Field(16, ge=2)
    outlier_std_ratio: float = Field(3.0, gt=0)
    voxel_mm: float | None = Field(None, gt=0, description="voxel-grid downsampling edge, mm; None = off")
    normals: bool = Field(False, description="estimate normals (k-NN PCA, oriented toward the scanner)")
    normal_k: int = Field(16, ge=3)


@dataclass
class Cloud:
    """A reconstructed point cloud: ``points`` (N, 3) float64 mm in ``frame``; provenance
    ``profile``, ``index`` (in the profile), ``station`` (N,) int32 and ``theta`` (N,) rad;
    ``normals`` (N, 3) unit or None; ``scalars`` per-point (N,) arrays (e.g. deviation).

    ``theta`` may be given per profile instead (``profile_theta`` (K,) rad, the archive's
    stage angles): the per-point array is then built from ``profile`` on first use and kept.
    A cloud that is only registered and measured (``identify``) never needs it, and it is as
    large as a third of the points."""

    points: np.ndarray
    frame: str
    profile: np.ndarray
    index: np.ndarray
    station: np.ndarray
    theta: np.ndarray | None = None
    normals: np.ndarray | None = None
    scalars: dict[str, np.ndarray] = field(default_factory=dict)
    noise: NoiseEstimate | None = None
    filter_noise_mm: float | None = None
    filter_noise_source: str = ""
    filter_floor_mm: float | None = None
    profile_theta: np.ndarray | None = field(default=None, repr=False)

    def __len__(self) -> int:
        return int(self.points.shape[0])

    def select(self, keep: np.ndarray) -> "Cloud":
        """The sub-cloud at ``keep`` (bool mask or indices), provenance and scalars included."""
        return Cloud(
            points=np.ascontiguousarray(self.points[keep]), frame=self.frame, profile=self.profile[keep],
            index=self.index[keep], station=self.station[keep],
            theta=None if self.__dict__.get("_theta") is None else self.theta[keep], profile_theta=self.profile_theta,
            normals=None if self.normals is None else np.ascontiguousarray(self.normals[keep]),
            scalars={k: v[keep] for k, v in self.scalars.items()},
            noise=self.noise, filter_noise_mm=self.filter_noise_mm, filter_noise_source=self.filter_noise_source,
            filter_floor_mm=self.filter_floor_mm,
        )

    def write(self, path: str | os.PathLike[str]) -> Path:
        """Write as .ply (binary, normals, scalars, provenance), .xyz or .csv; atomic."""
        from cvrepair_rs.io import write_cloud

        write_cloud(path, self)
        return Path(path)


def _cloud_theta(self: Cloud) -> np.ndarray:
    """Per-point stage angle (rad): given, or ``profile_theta[profile]`` built on first use."""
    theta = self.__dict__.get("_theta")
    if theta is None:
        if self.profile_theta is None:
            raise AttributeError("Cloud.theta: neither theta nor profile_theta was given")
        theta = self.__dict__["_theta"] = np.asarray(self.profile_theta, dtype=np.float64)[self.profile]
    return theta


def _set_cloud_theta(self: Cloud, value: np.ndarray | None) -> None:
    self.__dict__["_theta"] = value


# A property over the dataclass field: the generated __init__ (theta=...) and
# dataclasses.replace go through it, so ``Cloud(..., theta=t)`` keeps working.
Cloud.theta = property(_cloud_theta, _set_cloud_theta)  # type: ignore[assignment]


def _stack(T: np.ndarray | None, default: np.ndarray, what: str) -> np.ndarray:
    arr = np.asarray(default if T is None else T, dtype=np.float64)
    if arr.shape == (4, 4):
        arr = arr[None]
    if arr.ndim != 3 or arr.shape[1:] != (4, 4):
        raise InputError(f"{what}: expected (K, 4, 4) or (4, 4), got shape {arr.shape}")
    return np.ascontiguousarray(np.stack([check_transform(arr[k], f"{what}[{k}]") for k in range(arr.shape[0])]))


def reconstruct(
    scan: Scan,
    *,
    frame: str = "part",
    T_table_laser: np.ndarray | None = None,
    T_table_stage: np.ndarray | None = None,
    T_stage_part0: np.ndarray | None = None,
    filters: FilterParams | None = None,
    noise: NoiseEstimate | None = None,
) -> Cloud:
    """Reconstruct ``scan`` into ``frame`` ("laser" | "table" | "stage" | "part").

    ``T_table_laser`` (K, 4, 4) (one per station), ``T_table_stage`` and ``T_stage_part0``
    (4, 4) default to the archive's nominal values (identity for ``T_table_stage``).
    ``filters`` None means no filtering (the raw valid points); pass ``FilterParams()`` for the
    defaults. Invalid (NaN) points are dropped; provenance is kept. ``noise``: the scan's
    :class:`NoiseEstimate` if already measured (else measured here when the spike filter needs
    it); the cloud records it and the noise and floor the filter used.
    """
    if frame not in FRAMES:
        raise InputError(f"reconstruct: frame {frame!r} unknown; expected one of {FRAMES}")
    T_tl = _stack(T_table_laser, scan.T_table_laser_nominal, "T_table_laser")
    K = scan.T_table_laser_nominal.shape[0]
    if T_tl.shape[0] != K:
        raise InputError(f"T_table_laser: {T_tl.shape[0]} station pose(s) given, the archive has K = {K} stations")
    T_ts = check_transform(np.eye(4) if T_table_stage is None else T_table_stage, "T_table_stage")
    T_sp = check_transform(scan.T_stage_part0_nominal if T_stage_part0 is None else T_stage_part0, "T_stage_part0")
    x, z = scan.x, scan.z
    if x.dtype != z.dtype:
        z = z.astype(x.dtype)
    keep, used = (None, None)
    if filters is not None and filters.spikes:
        keep, used = _spike_keep_mask(scan, filters, noise)
        noise = used["noise"]
    theta = np.ascontiguousarray(scan.theta, dtype=np.float64)
    station = np.ascontiguousarray(scan.station, dtype=np.int32)
    pts, prof, idx, st = _native.laser_to_frame(np.ascontiguousarray(x), np.ascontiguousarray(z), theta, station,
                                                T_tl, T_ts, T_sp, frame, keep)
    cloud = Cloud(points=pts, frame=frame, profile=prof, index=idx, station=st, profile_theta=theta, noise=noise)
    if used is not None:
        cloud.filter_noise_mm, cloud.filter_noise_source, cloud.filter_floor_mm = used["noise_mm"], used["source"], used["floor_mm"]
    if scan.intensity is not None:
        cloud.scalars["intensity"] = scan.intensity[prof, idx].astype(np.float32)
    if filters is None or len(cloud) == 0:
        return cloud
    if filters.outliers and len(cloud) > filters.outlier_k:
        keep = np.asarray(_native.statistical_outliers(cloud.points, filters.outlier_k, filters.outlier_std_ratio))
        cloud = cloud.select(keep)
    if filters.voxel_mm is not None:
        cloud = cloud.select(np.asarray(_native.voxel_downsample(cloud.points, filters.voxel_mm)))
    if filters.normals and len(cloud) >= filters.normal_k:
        views = _viewpoints(scan, T_tl, T_ts, T_sp, frame)
        normals, variation = _native.estimate_normals(cloud.points, np.ascontiguousarray(views[cloud.profile]), filters.normal_k)
        cloud.normals = normals
        cloud.scalars["surface_variation"] = variation
    return cloud


def spike_keep_mask(scan: Scan, filters: FilterParams | None = None, noise: NoiseEstimate | None = None) -> np.ndarray:
    """(M, P) bool: points the spike / mixed-pixel filter keeps (invalid points are False).

    The noise is ``filters.spike_noise_mm`` when given, else ``noise`` (a :class:`NoiseEstimate`
    of this scan), else measured here; the floor likewise (module docs)."""
    return _spike_keep_mask(scan, filters or FilterParams(), noise)[0]


def filter_settings(scan: Scan, filters: FilterParams, noise: NoiseEstimate | None = None) -> dict[str, Any]:
    """The spike filter's noise and floor for ``scan`` (mm) and where they came from:
    ``{"noise_mm", "source", "floor_mm", "stretch", "noise"}`` (``noise`` the estimate, or None
    when both values were given and nothing had to be measured).

    ``stretch``: the filter's fits are total least squares in (x, z), right on a steep flank;
    when the depth noise is comparable to the point spacing (0.2 mm noise at 0.04 mm pitch: a
    4 + 4 point window spans +-0.16 mm along x) the fitted lines turn toward the noise and spikes
    pass (recall 0.7 % measured, and the filter slows 6x). The filter therefore sees x scaled by
    ``stretch = max(1, STRETCH_NOISE_SPANS * noise / pitch)`` (measured noise and pitch) and
    ``spike_min_radius_mm`` by ``stretch^2`` (its curvature bound in those coordinates), with
    the column index as abscissa (:func:`_column_abscissa`); depths and every depth threshold
    are unchanged. 1 on both presets (noise below a quarter pitch): the filter then sees x."""
    if noise is None and (filters.spike_noise_mm is None or filters.spike_floor_mm is None):
        noise = estimate_scan_noise(scan)
    if filters.spike_noise_mm is not None:
        value, source = float(filters.spike_noise_mm), "given (spike_noise_mm)"
    else:
        assert noise is not None
        value = noise.depth_noise_mm * filters.spike_noise_margin
        source = f"measured from the scan ({noise.depth_noise_mm:.4g} mm x margin {filters.spike_noise_margin:g})"
    if filters.spike_floor_mm is not None:
        floor = float(filters.spike_floor_mm)
    else:
        assert noise is not None
        floor = model_floor_mm(noise.pitch_mm, filters.spike_min_radius_mm)
    stretch = 1.0
    if noise is not None and noise.pitch_mm > 0:
        stretch = max(1.0, STRETCH_NOISE_SPANS * noise.depth_noise_mm / noise.pitch_mm)
    # a noise-free, unquantised scan measures 0: the floor alone then sets the threshold
    return {"noise_mm": max(value, 0.0), "source": source, "floor_mm": floor, "stretch": stretch, "noise": noise}


def _column_abscissa(x: np.ndarray, z: np.ndarray, spacing_mm: float) -> np.ndarray:
    """(M, P) the filter's abscissa when the noise is comparable to the pitch: the column index
    times ``spacing_mm`` (signed like x along the profile), NaN where the point is invalid.

    Depth noise, lateral jitter and a spike's displacement along its ray all move the measured
    x; the ray itself (the column) does not. A 3 mm spike at x = 20 mm moves 0.3 mm along x, 15
    pitches at 0.02 mm, and a line extrapolated that far has so much leverage that the spike
    passed (recall 0.66). The surface is as smooth in the column index as in x (the fan's rays
    are evenly spaced), so the fits lose nothing."""
    step = np.nanmedian(np.diff(x[:: max(1, x.shape[0] // 64)], axis=1))
    sign = -1.0 if np.isfinite(step) and step < 0 else 1.0
    cols = (np.arange(x.shape[1], dtype=np.float64) - (x.shape[1] - 1) / 2.0) * (sign * spacing_mm)
    out = np.broadcast_to(cols.astype(x.dtype), x.shape).copy()
    out[~(np.isfinite(x) & np.isfinite(z))] = np.nan
    return out


def _spike_keep_mask(scan: Scan, f: FilterParams, noise: NoiseEstimate | None) -> tuple[np.ndarray, dict[str, Any]]:
    used = filter_settings(scan, f, noise)
    x, z = scan.x, scan.z
    if x.dtype != z.dtype:
        z = z.astype(x.dtype)
    st = used["stretch"]
    xs = np.ascontiguousarray(x) if st == 1.0 else _column_abscissa(x, z, used["noise"].pitch_mm * st)
    keep = _native.spike_filter(xs, np.ascontiguousarray(z), used["noise_mm"], f.spike_k_sigma,
                                used["floor_mm"], f.spike_window, f.spike_max_index_span, f.spike_k_mixed,
                                f.spike_min_radius_mm * st * st)
    return np.asarray(keep, dtype=bool).reshape(x.shape), used


def _viewpoints(scan: Scan, T_tl: np.ndarray, T_ts: np.ndarray, T_sp: np.ndarray, frame: str) -> np.ndarray:
    """(M, 3) a point far along +z_L of each profile (toward the scanner), in ``frame``. Only
    the direction matters (normals are flipped toward it), so the 1 m distance is not a
    data-dependent threshold."""
    M = scan.num_profiles
    far = np.full((M, 1), 1000.0)
    pts, prof, _, _ = _native.laser_to_frame(np.zeros((M, 1)), far, np.ascontiguousarray(scan.theta, dtype=np.float64),
                                             np.ascontiguousarray(scan.station, dtype=np.int32), T_tl, T_ts, T_sp, frame)
    out = np.empty((M, 3))
    out[prof] = pts
    return out


# ------------------------------------------------------------------------------------------
# Which poses to use


@dataclass
class Poses:
    """Poses for :func:`reconstruct` and where each came from (``sources``, human-readable)."""

    T_table_laser: np.ndarray
    T_table_stage: np.ndarray
    T_stage_part0: np.ndarray
    sources: dict[str, str]
    warnings: list[str] = field(default_factory=list)

    def kwargs(self) -> dict[str, Any]:
        """Keyword arguments for :func:`reconstruct`."""
        return {"T_table_laser": self.T_table_laser, "T_table_stage": self.T_table_stage, "T_stage_part0": self.T_stage_part0}

    def describe(self) -> str:
        """One line per pose naming its source."""
        return "\n".join(f"{k}: {v}" for k, v in self.sources.items())


def poses_for(
    scan: Scan,
    calibration: dict | None,
    mounting: str | os.PathLike[str] | np.ndarray | None = None,
    allow_nominal: bool = False,
) -> Poses:
    """Resolve the poses for reconstructing ``scan`` (CONVENTIONS, "Result files").

    - ``T_table_laser``: ``calibration["mounts"][scan.mount]["T_table_laser"]`` (K, 4, 4); if the
      calibration has no entry for this mount, :class:`CalibrationError` unless
      ``allow_nominal`` (then the archive's nominal pose, with a warning). Without a
      calibration: nominal, with a warning.
    - ``T_table_stage``: the calibration's, else identity (nominal).
    - ``T_stage_part0``: ``mounting`` (a 4x4 array, a 4x4 text file or a JSON holding
      ``T_stage_part0``); else the calibration's when ``scan.part_name`` is its
      ``standard_part``; else the archive's nominal mounting.
    """
    from cvrepair_rs.results import correction_messages

    sources: dict[str, str] = {}
    # transforms the archive and result-file readers projected onto a rotation are said here, so
    # that every stage's output records them
    notes: list[str] = [c["message"] for c in scan.transform_corrections] + correction_messages(calibration)
    K = scan.T_table_laser_nominal.shape[0]
    where = f"{scan.path}" if scan.path is not None else "scan"
    T_tl = scan.T_table_laser_nominal
    if calibration is None:
        sources["T_table_laser"] = "nominal (archive; no calibration given)"
        notes.append(f"{where}: no calibration given; using the archive's nominal scanner pose for mount {scan.mount!r}")
    else:
        mounts = calibration.get("mounts", {}) or {}
        entry = mounts.get(scan.mount)
        if entry is None or "T_table_laser" not in entry:
            msg = (f"{where}: calibration has no entry for mount {scan.mount!r} "
                   f"(it has {sorted(mounts)}); calibrate that mount, or allow the nominal pose")
            if not allow_nominal:
                raise CalibrationError(msg)
            sources["T_table_laser"] = f"nominal (archive; calibration lacks mount {scan.mount!r})"
            notes.append(msg + "; using the archive's nominal pose")
        else:
            T_tl = np.asarray(entry["T_table_laser"], dtype=np.float64)
            if T_tl.shape == (4, 4):
                T_tl = T_tl[None]
            if T_tl.shape != (K, 4, 4):
                raise CalibrationError(f"calibration mounts[{scan.mount!r}].T_table_laser has shape {T_tl.shape}, "
                                       f"expected ({K}, 4, 4) for the archive's {K} station(s)")
            sources["T_table_laser"] = f"calibration (mount {scan.mount!r})"
    T_ts = np.eye(4)
    if calibration is not None and "T_table_stage" in calibration:
        T_ts = np.asarray(calibration["T_table_stage"], dtype=np.float64)
        sources["T_table_stage"] = "calibration"
    else:
        sources["T_table_stage"] = "nominal (identity)"
    if mounting is not None:
        if isinstance(mounting, np.ndarray):
            T_sp = mounting
            sources["T_stage_part0"] = "given mounting"
        else:
            from cvrepair_rs.io import read_transform

            corrections: list = []
            T_sp = read_transform(mounting, "T_stage_part0", corrections=corrections)
            notes += [c.message() for c in corrections]
            sources["T_stage_part0"] = f"mounting file {mounting}"
    elif calibration is not None and calibration.get("standard_part") == scan.part_name and "T_stage_part0" in calibration:
        T_sp = np.asarray(calibration["T_stage_part0"], dtype=np.float64)
        sources["T_stage_part0"] = f"calibration (standard part {scan.part_name!r})"
    else:
        T_sp = scan.T_stage_part0_nominal
        sources["T_stage_part0"] = "nominal (archive)"
    for msg in notes:
        warnings.warn(msg, stacklevel=2)
    return Poses(
        T_table_laser=_stack(T_tl, T_tl, "T_table_laser"),
        T_table_stage=check_transform(T_ts, "T_table_stage"),
        T_stage_part0=check_transform(T_sp, "T_stage_part0"),
        sources=sources, warnings=notes,
    )
