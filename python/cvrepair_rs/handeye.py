"""Eye-to-hand calibration (O.4): marker holes in a scan -> ``T_robot_table``.

The robot drilled each marker hole at a known stage reading ``theta_i`` with its tool centre at
the commanded robot-frame position ``c_R_i`` (``markers.csv``, CONVENTIONS). A point fixed in
the part that lies at ``c_T`` in the table frame at stage reading ``theta_i`` is
``c_T = T_table_stage @ Rx(theta_i) @ c_S0``, where ``c_S0`` is its position in the part-fixed
frame that coincides with the stage frame at theta = 0 (the part's own mounting ``T_stage_part0``
cancels, so it need not be known). We therefore

1. reconstruct the scan into S0 (``T_stage_part0 = I``) with the calibrated laser and stage poses;
2. fit the part's cylinder robustly and unwrap the cloud to (axial s, arc, height h);
3. find each hole as a connected cavity (h below the surface) and locate its rim: along each
   profile and between neighbouring profiles, the surface-to-floor transitions are interpolated
   to half the hole depth, which places the rim to a fraction of the scanner's x pitch; the rim
   is an exact circle in the tangent coordinates (s, R sin(dphi)), fitted geometrically with
   Tukey weights; the centre is then refined as the posterior mean given every sample near the
   rim labelled inside (floor depth, or a ray that returned nothing between two surface samples
   of its profile: the triangulation shadow) or outside (surface level);
4. reject partial (rim seen over less than ``min_rim_coverage_deg``), occluded (too few rim
   points) and spiky (rim residual or radius off) holes, saying which and why;
5. match holes to CSV markers by RANSAC on rigid-distance consistency, then solve ``T_robot_table``
   by generalised least squares (each marker weighted by the inverse of its hole centre's
   posterior covariance, mapped into the robot frame, plus ``drill_error_mm``^2 per axis; equal
   weights with ``weighted_fit=False``: Umeyama/Kabsch) with iteratively reweighted (Huber)
   residuals and outlier rejection;
6. report per-marker residuals, RMS, max and leave-one-out prediction errors, and the covariance
   of ``T_robot_table`` (:func:`rigid_fit_covariance`, :func:`transform_uncertainty`); refuse
   when its largest rotation std exceeds ``max_rotation_std_deg`` (the markers do not determine
   the rotation: a narrow drilling arc, too few markers).

Steps 2 to 6 run in the core crate (``cvrepair::handeye``; detection in ``cvrepair::handeye::holes``,
docs/planning.md): this module reads the marker file, reconstructs, measures the noise, calls
``_native.handeye_detect_holes`` and ``_native.handeye_solve`` and writes the result.

Lengths mm, angles rad (``_deg`` names in degrees).
"""

from __future__ import annotations

import csv
import json
import math
import os
from pathlib import Path
from typing import Any, Literal, NamedTuple

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from cvrepair_rs import _native
from cvrepair_rs.errors import CalibrationError, InputError
from cvrepair_rs.frames import check_transform

MARKER_COLUMNS = ("marker_id", "x_mm", "y_mm", "z_mm", "theta_rad")


class HandEyeParams(BaseModel):
    """Parameters of marker detection and the robust rigid fit (mm, deg where named)."""

    model_config = ConfigDict(extra="forbid")

    depth_noise_mm: float | None = Field(None, gt=0, description="depth noise (std) of the scan; None = measured from the scan "
                                         "itself (scan_noise); every depth test scales with it")
    lateral_jitter_mm: float | None = Field(None, ge=0, description="lateral (x) jitter (std) of the scan; None = measured")
    depth_sigma: float = Field(10.0, gt=0, description="points deeper than this many depth-noise std below the surface are "
                               "inside a hole")
    surface_sigma: float = Field(5.0, gt=0, description="points within this many depth-noise std of the surface (or floor) "
                                 "are on it")
    hole_depth_threshold_mm: float = Field(0.3, gt=0, description="floor of the hole depth test: never shallower than this "
                                           "(the part's form error and small surface features are not noise)")
    surface_tol_mm: float = Field(0.15, gt=0, description="floor of the surface test")
    min_hole_area_mm2: float = Field(2.0, gt=0, description="smallest cavity (area, converted to samples at the scan's "
                                     "spacing) considered a hole: a third of the smallest hole the radius search considers")
    cluster_cell_mm: float = Field(1.2, gt=0, description="cell of the cavity clustering grid")
    min_hole_points: int = Field(6, ge=3, description="smallest cavity (points) considered a hole")
    min_rim_points: int = Field(10, ge=5, description="fewer rim crossings: occluded")
    min_rim_coverage_deg: float = Field(240.0, gt=0, le=360, description="surface around the rim must be seen over this much of the circle")
    hole_diameter_mm: float | None = Field(None, gt=0, description="drill diameter (known: it drilled the holes); None = estimate "
                                           "the common rim radius by maximum evidence (slower, less accurate)")
    match_tol_mm: float = Field(2.5, gt=0, description="hole-marker distance accepted as a match")
    huber_k: float = Field(1.345, gt=0, description="Huber constant in robust standard deviations")
    outlier_k: float = Field(3.5, gt=0, description="reject residuals beyond this many robust standard deviations")
    outlier_floor_mm: float = Field(0.5, ge=0, description="never reject a residual below this")
    collinear_ratio: float = Field(0.02, gt=0, description="second/first singular value below this: collinear markers "
                                   "(the degenerate case, refused before detection)")
    max_rotation_std_deg: float = Field(0.05, gt=0, description="refuse when the largest std of T_robot_table's rotation "
                                        "(from the fit's covariance, or the leave-one-out spread when twice that) exceeds this: "
                                        "the markers do not determine the rotation to the 0.05 deg goal (a narrow drilling "
                                        "arc, too few markers)")
    hole_walls: Literal["parallel", "radial"] = Field(
        "parallel", description="hole wall geometry: 'parallel' to the hole axis (a drilled hole) or 'radial' planes "
        "through the part axis (a hole cut as a radial height field, as the simulator makes them)")
    max_mislabelled_fraction: float = Field(0.08, gt=0, lt=1, description="more samples off a round rim: spiky")
    max_centre_std_mm: float = Field(0.5, gt=0, description="posterior centre std above this: ill-constrained hole")
    shadow_labels: bool = Field(True, description="count rays that returned nothing between two surface samples of a "
                                "profile as inside the hole (the triangulation shadow); off reproduces the biased labels")
    weighted_fit: bool = Field(True, description="weight each marker in the rigid fit by the inverse of its covariance "
                               "(the hole centre's posterior covariance plus drill_error_mm^2 per axis) instead of equally")
    drill_error_mm: float = Field(0.02, ge=0, description="std per axis of the robot's drilling position (commanded vs "
                                  "drilled), for weighting the fit; 0 = trust the detection covariance alone")
    fast_paths: bool = Field(True, description="False: the reference implementations the fast paths are tested against "
                             "(the per-sample rim-crossing loop, the full label budgets and full candidate grids of the "
                             "posterior stages)")
    entry_labels: bool = Field(False, description="also label inside the point where each floor sample's laser ray "
                               "enters the hole (crosses the surface level); measured: slightly smaller centre scatter "
                               "(0.044 / 0.049 against 0.047 / 0.052 mm axial / tangential over 16 paper seeds) but a "
                               "larger mean tangential offset on some seeds (+0.020 mm on seed 0), so off by default")


# ----------------------------------------------------------------------------------- markers CSV
def read_markers_csv(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """Read ``markers.csv`` (CONVENTIONS): ``marker_id,x_mm,y_mm,z_mm,theta_rad``. Returns ``ids``
    (n,) int, ``c_R`` (n, 3) mm (robot frame), ``theta`` (n,) rad. Errors name the file, the
    row and the column."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8-sig")  # a leading byte-order mark (spreadsheet exports) is not part of the header
    except FileNotFoundError:
        raise InputError(f"{p}: marker file not found") from None
    except UnicodeDecodeError as exc:
        raise InputError(f"{p}: marker file is not UTF-8 text ({exc})") from None
    rows = list(csv.reader(line for line in text.splitlines() if line.strip() and not line.lstrip().startswith("#")))
    if not rows:
        raise InputError(f"{p}: marker file is empty; expected the header {','.join(MARKER_COLUMNS)}")
    header = [h.strip() for h in rows[0]]
    missing = [c for c in MARKER_COLUMNS if c not in header]
    if missing:
        raise InputError(f"{p}: missing column(s) {missing}; expected the header {','.join(MARKER_COLUMNS)} (got {header})")
    col = {c: header.index(c) for c in MARKER_COLUMNS}
    ids, pts, th = [], [], []
    for r, row in enumerate(rows[1:], start=2):
        try:
            ids.append(int(row[col["marker_id"]]))
            vals = [float(row[col[c]]) for c in ("x_mm", "y_mm", "z_mm", "theta_rad")]
        except (ValueError, IndexError):
            raise InputError(f"{p}: line {r}: expected an integer marker_id and numbers in x_mm,y_mm,z_mm,theta_rad, got {row}") from None
        if not all(math.isfinite(v) for v in vals):
            raise InputError(f"{p}: line {r}: non-finite value in {row}")
        pts.append(vals[:3])
        th.append(vals[3])
    ids_a = np.array(ids, dtype=np.int64)
    uniq, counts = np.unique(ids_a, return_counts=True)
    if np.any(counts > 1):
        raise InputError(f"{p}: duplicated marker_id(s) {uniq[counts > 1].tolist()}; each marker must appear once")
    return {"ids": ids_a, "c_R": np.array(pts, dtype=np.float64).reshape(-1, 3), "theta": np.array(th, dtype=np.float64)}


def check_marker_geometry(c: np.ndarray, what: str, collinear_ratio: float = 0.02) -> None:
    """Refuse fewer than 3 markers or (nearly) collinear ones (robot-frame mm): the rotation
    about their line would be undetermined (``cvrepair::handeye::check_marker_geometry``)."""
    _native.handeye_check_markers(np.ascontiguousarray(np.asarray(c, float).reshape(-1, 3)), what, float(collinear_ratio))


# ----------------------------------------------------------------------------------- rigid fit
# The fits, covariance and matching run in the core crate (``cvrepair::handeye``); these wrappers
# keep the Python API of the stage.
def _pts(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(a, dtype=np.float64))


def umeyama(src: np.ndarray, dst: np.ndarray, w: np.ndarray | None = None) -> np.ndarray:
    """Weighted least-squares rigid transform (no scale) with ``dst ~ R src + t`` (Kabsch /
    Umeyama 1991, with the reflection guard); points (n, 3) mm. Returns 4x4 ``T_dst_src``."""
    return _native.handeye_umeyama(_pts(src), _pts(dst), None if w is None else _pts(w).ravel())


def _apply(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ T[:3, :3].T + T[:3, 3]


def weighted_rigid(src: np.ndarray, dst: np.ndarray, W: np.ndarray, T0: np.ndarray | None = None) -> np.ndarray:
    """Rigid ``dst ~ R src + t`` minimising ``sum_i r_i^T W_i r_i`` with ``r_i = R src_i + t -
    dst_i`` and per-point 3x3 information matrices ``W`` (n, 3, 3) (inverse covariances of the
    residuals, ``dst``'s frame): Gauss-Newton on a rotation vector about ``T0`` (default
    Umeyama). Returns 4x4 ``T_dst_src``."""
    src, dst, W = _pts(src), _pts(dst), _pts(W)
    n = len(src)
    if src.shape != (n, 3) or dst.shape != (n, 3) or W.shape != (n, 3, 3):
        raise InputError(f"weighted_rigid: src {src.shape}, dst {dst.shape}, W {W.shape}; expected (n, 3), (n, 3), (n, 3, 3)")
    return _native.handeye_weighted_rigid(src, dst, W, None if T0 is None else _pts(T0))


def robust_rigid_fit(src: np.ndarray, dst: np.ndarray, params: HandEyeParams | None = None,
                     cov: np.ndarray | None = None) -> dict[str, Any]:
    """Rigid ``dst ~ T src`` (points (n, 3) mm) by IRLS (Huber weights on residual norms, robust
    sigma from the MAD) with outlier rejection; returns ``T``, ``inliers`` (bool mask),
    ``residuals`` (all, mm), ``weights``, ``sigma``. ``cov`` (n, 3, 3): covariance of each
    residual (mm^2, ``dst``'s frame); the fit then weights each residual by its inverse times the
    Huber weight (generalised least squares), else every residual has equal weight (Umeyama)."""
    p = params or HandEyeParams()
    return _native.handeye_robust_rigid_fit(_pts(src), _pts(dst), p.model_dump_json(), None if cov is None else _pts(cov))


def rigid_fit_covariance(src: np.ndarray, dst: np.ndarray, T: np.ndarray, cov: np.ndarray,
                         fit_info: np.ndarray | None = None) -> dict[str, Any]:
    """Covariance of a rigid fit ``dst ~ T src`` at its solution ``T`` (4x4, ``T_dst_src``).

    ``cov`` (n, 3, 3): each residual's covariance (mm^2, ``dst``'s frame); ``fit_info`` (n, 3, 3):
    the weights the fit used (any scale; default ``inv(cov)``; identity blocks for Umeyama).
    Parameters: a rotation vector ``omega`` in ``dst``'s frame (rad, ``R = exp([omega]x) R_hat``),
    then the translation (mm). Sandwich ``A^-1 B A^-1`` scaled up by the reduced chi-square when
    the residuals are larger than ``cov`` predicts (never down). Returns ``cov`` (6x6),
    ``cov_predicted`` (unscaled), ``chi2_reduced`` (NaN when ``3 n - 6 <= 0``) and ``dof``."""
    out = _native.handeye_rigid_fit_covariance(_pts(src), _pts(dst), _pts(T), _pts(cov),
                                               None if fit_info is None else _pts(fit_info))
    if out["chi2_reduced"] is None:
        out["chi2_reduced"] = float("nan")
    return out


def _rotation_vector(R: np.ndarray) -> np.ndarray:
    """Rotation vector (rad) of a 3x3 rotation (log map; small angles, as between two fits)."""
    return _native.handeye_rotation_vector(_pts(R))


def transform_uncertainty(T_robot_table: np.ndarray, cov_6: np.ndarray, loo_T: list[np.ndarray]) -> dict[str, Any]:
    """handeye.json's uncertainty of ``T_robot_table`` from the fit's 6x6 covariance ``cov_6``
    (rotation vector in the robot frame, rad; translation, mm) and the leave-one-out refits
    ``loo_T`` (jackknife cross-check, ignored below 4). Rotation stds are about the table frame's
    axes (``R_robot_table exp([w_T]x)``), deg; translation stds along the robot frame's, mm."""
    loo = _pts(np.asarray(loo_T, float).reshape(-1, 4, 4))
    return _arrays(json.loads(_native.handeye_transform_uncertainty(_pts(T_robot_table), _pts(cov_6), loo)))


#: handeye.json keys whose values were numpy arrays before the stage moved to the core crate.
_ARRAY_KEYS = ("T_robot_table", "T_robot_table_cov", "rotation_std_deg", "rotation_weakest_axis_T", "translation_std_mm",
               "loo_rotation_std_deg", "loo_translation_std_mm", "commanded_R_mm", "detected_centre_T_mm", "predicted_R_mm")


def _arrays(d: dict[str, Any]) -> dict[str, Any]:
    """The native result's lists as numpy arrays where the stage returned arrays (None stays None)."""
    for k in _ARRAY_KEYS:
        if d.get(k) is not None:
            d[k] = np.asarray(d[k], dtype=np.float64)
    for m in d.get("markers", ()):
        _arrays(m)
    return d



# ----------------------------------------------------------------------------------- detection
def detect_holes(cloud: Any, params: HandEyeParams | None = None, *, rays: np.ndarray | None = None,
                 noise: dict[str, float] | None = None) -> dict[str, Any]:
    """Find drilled holes in a reconstructed cloud (S0 frame, mm; needs ``profile`` and ``index``
    provenance), in the core crate (``cvrepair::handeye::detect_holes``, docs there). ``rays``
    (N, 3): unit direction of each point's laser ray toward the scanner in the cloud's frame
    (:func:`laser_ray_directions`), used with ``entry_labels``. ``noise``: ``depth_noise_mm``
    and ``lateral_jitter_mm`` of the scan (:func:`scan_noise`); the depth, surface and mislabel
    tests scale with them (None: the paper cell's 0.08 mm and no jitter). Returns ``holes``
    (dicts: ``centre_S0`` (3,), ``centre_cov_S0`` (3, 3), ``status`` "ok" or "rejected",
    ``reason``, ``n_rim``, ``rim_rms_mm``, ``radius_mm``, ``coverage_deg``, ``axial_mm``,
    ``arc_mm``, ...), the fitted ``cylinder`` and ``thresholds`` (what the tests used)."""
    p = params or HandEyeParams()
    pts = np.ascontiguousarray(np.asarray(cloud.points, dtype=np.float64))
    prof = np.ascontiguousarray(np.asarray(cloud.profile), dtype=np.int64)
    pix = np.ascontiguousarray(np.asarray(cloud.index), dtype=np.int64)
    ray_arr = np.ascontiguousarray(np.asarray(rays, dtype=np.float64)) if rays is not None and p.entry_labels else None
    if pts.ndim != 2 or (ray_arr is not None and ray_arr.ndim != 2):
        raise InputError(f"detect_holes: points {pts.shape}, rays {None if ray_arr is None else ray_arr.shape}; expected (N, 3) S0 mm")
    det = json.loads(_native.handeye_detect_holes(pts, prof.ravel(), pix.ravel(), p.model_dump_json(),
                                                  float((noise or {}).get("depth_noise_mm", 0.08)),
                                                  float((noise or {}).get("lateral_jitter_mm", 0.0)), ray_arr))
    for h in det["holes"]:
        for k in ("centre_S0", "centre_cov_S0"):
            if k in h:
                h[k] = np.asarray(h[k], dtype=np.float64)
    det["cylinder"]["point"] = np.asarray(det["cylinder"]["point"], dtype=np.float64)
    det["cylinder"]["axis"] = np.asarray(det["cylinder"]["axis"], dtype=np.float64)
    return det


def scan_noise(scan: Any) -> dict[str, Any]:
    """Depth noise and lateral jitter (std, mm) of a scan, measured from the scan itself.

    Uses :func:`cvrepair_rs.noise.estimate_scan_noise` when the package has it; otherwise the
    third differences along each profile, ``z[i+3] - 3 z[i+2] + 3 z[i+1] - z[i]``: they cancel
    any quadratic (a profile across a cylinder, a tilted line), their variance is 20 sigma^2 for
    independent noise, and a MAD ignores the steps and spikes they meet (the same for ``x``:
    lateral jitter). Returns ``depth_noise_mm``, ``lateral_jitter_mm``, ``source``."""
    try:
        from cvrepair_rs.noise import estimate_scan_noise  # type: ignore[import-not-found]
    except ImportError:
        estimate_scan_noise = None
    if estimate_scan_noise is not None:
        est = estimate_scan_noise(scan)
        return {"depth_noise_mm": float(est.depth_noise_mm), "lateral_jitter_mm": float(est.lateral_jitter_mm),
                "source": "measured (cvrepair_rs.noise.estimate_scan_noise)"}
    out = {}
    for name, a in (("depth_noise_mm", scan.z), ("lateral_jitter_mm", scan.x)):
        a = np.asarray(a, np.float64)
        a = a[:: max(1, a.shape[0] // 400)]  # ~400 profiles are plenty for one number
        d3 = (a[:, 3:] - 3 * a[:, 2:-1] + 3 * a[:, 1:-2] - a[:, :-3]).ravel()
        d3 = d3[np.isfinite(d3)]
        if len(d3) < 50:
            raise CalibrationError(f"handeye: only {len(d3)} runs of 4 valid samples in the scan; cannot measure its noise "
                                   "(give --depth-noise-mm, HandEyeParams.depth_noise_mm)")
        out[name] = float(1.4826 * np.median(np.abs(d3 - np.median(d3))) / math.sqrt(20.0))
    out["source"] = "measured (third differences along the profiles, MAD)"
    return out


def fan_slopes(scan: Any) -> tuple[np.ndarray, float]:
    """Slope ``dx_L/dz_L`` of each pixel's laser ray (P,) in the laser plane, fitted to the scan
    itself, and the fit's RMS residual in x (mm).

    A line scanner's rays fan out from one emitter, so ray i is ``x = a_i + b_i z`` with ``a_i``
    and ``b_i`` both linear in the pixel index i (for an emitter at height S above the reference
    plane, ``b_i = -a_i / S``). Every valid sample of pixel i lies on its ray (depth noise moves
    it along the ray), so four linear parameters are fitted to all samples; the holes' floors and
    the part's run-out give the depth spread that fixes the slopes. No standoff is needed (the
    archive does not store one)."""
    x, z = np.asarray(scan.x, float), np.asarray(scan.z, float)
    i = np.broadcast_to(np.arange(x.shape[1], dtype=float), x.shape)
    ok = np.isfinite(x) & np.isfinite(z)
    xi, zi, ii = x[ok], z[ok], i[ok]
    if len(xi) < 8 or np.ptp(ii) < 2 or np.ptp(zi) <= 0:
        raise CalibrationError(f"fan_slopes: {len(xi)} valid samples over {int(np.ptp(ii)) + 1 if len(ii) else 0} pixels; "
                               "expected samples at several pixels and depths to fit the laser's ray fan")
    A = np.stack([np.ones_like(ii), ii, zi, ii * zi], 1)
    w = np.ones(len(xi))
    sol = np.zeros(4)
    for _ in range(3):  # two Tukey reweightings drop the rare off-ray sample
        sol, *_ = np.linalg.lstsq(A * w[:, None], xi * w, rcond=None)
        res = xi - A @ sol
        s = max(1.4826 * float(np.median(np.abs(res))), 1e-4)
        tt = res / (4.685 * s)
        w = np.where(np.abs(tt) < 1, (1 - tt * tt) ** 2, 0.0)
    res = xi - A @ sol
    rms = float(np.sqrt(np.mean(res[w > 0] ** 2))) if (w > 0).any() else math.inf
    return sol[2] + sol[3] * np.arange(x.shape[1], dtype=float), rms


def laser_ray_directions(scan: Any, cloud: Any, reconstruct_kw: dict[str, Any], step_mm: float = 1.0) -> np.ndarray:
    """Unit direction (N, 3) of each point's laser ray toward the scanner, in ``cloud``'s frame.

    Each profile sample is moved ``step_mm`` toward the scanner along its pixel's ray
    (:func:`fan_slopes`) and reconstructed with the same poses (``reconstruct_kw``), so the
    direction is mapped by exactly the transforms that placed the point."""
    from dataclasses import replace

    from cvrepair_rs.reconstruct import reconstruct

    slope, _ = fan_slopes(scan)
    moved = replace(scan, x=(np.asarray(scan.x, float) + slope[None, :] * step_mm).astype(scan.x.dtype),
                    z=(np.asarray(scan.z, float) + step_mm).astype(scan.z.dtype))
    c2 = reconstruct(moved, **reconstruct_kw)
    if len(c2.points) != len(cloud.points) or not (np.array_equal(c2.profile, cloud.profile) and np.array_equal(c2.index, cloud.index)):
        raise CalibrationError("handeye: moving the samples along their rays changed which are valid (out of range?)")
    d = np.asarray(c2.points, float) - np.asarray(cloud.points, float)
    return d / np.maximum(np.linalg.norm(d, axis=1), 1e-12)[:, None]


# ----------------------------------------------------------------------------------- top level
def _poses(scan: Any, calibration: dict[str, Any] | None) -> tuple[np.ndarray, np.ndarray, str]:
    if calibration is None:
        raise InputError("handeye: calibration.json content is required (T_table_stage and the scan mount's T_table_laser)")
    if "T_table_stage" not in calibration:
        raise InputError("calibration.json: missing \"T_table_stage\"")
    T_ts = check_transform(np.asarray(calibration["T_table_stage"], float), "calibration.json:T_table_stage")
    mounts = calibration.get("mounts", {})
    if scan.mount not in mounts:
        raise CalibrationError(f"calibration.json has no entry for the scan's mount {scan.mount!r} "
                               f"(mounts: {sorted(mounts)}); calibrate that mount first")
    T_tl = np.asarray(mounts[scan.mount]["T_table_laser"], float).reshape(-1, 4, 4)
    return T_tl, T_ts, f"calibration mount {scan.mount!r}"


def _pose_stds(scan: Any, calibration: dict[str, Any], n_stations: int) -> tuple[np.ndarray, np.ndarray] | None:
    """calibration.json's entry-wise stds of ``T_table_stage`` (4, 4) and of the scan mount's
    ``T_table_laser`` (K, 4, 4), mm / dimensionless as the entries; None when calibrate did not
    write them (a nominal or hand-made calibration), or they are not finite non-negative."""
    try:
        ts = np.asarray(calibration["T_table_stage_std"], dtype=np.float64).reshape(4, 4)
        tl = np.asarray(calibration["mounts"][scan.mount]["T_table_laser_std"], dtype=np.float64).reshape(n_stations, 4, 4)
    except (KeyError, TypeError, ValueError):
        return None
    if not (np.isfinite(ts).all() and np.isfinite(tl).all() and (ts >= 0).all() and (tl >= 0).all()):
        return None
    return ts, tl


def _hole_views(cloud: Any, centres: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Stage reading (rad) and station of the cloud point nearest each hole centre (S0, mm):
    where the scanner saw the hole, for the pose-error propagation."""
    theta, station = np.empty(len(centres)), np.empty(len(centres), dtype=np.int64)
    for k, c in enumerate(centres):
        j = int(np.argmin(np.einsum("ij,ij->i", cloud.points - c, cloud.points - c)))
        theta[k], station[k] = float(cloud.theta[j]), int(cloud.station[j])
    return theta, station


class _Prepared(NamedTuple):
    """What the stage has before the fit: markers, poses, the reconstructed cloud, detection."""

    mk: dict[str, np.ndarray]
    where: str
    T_tl: np.ndarray
    T_ts: np.ndarray
    pose_src: str
    cloud: Any
    noise: dict[str, Any]
    det: dict[str, Any]
    ok: list[dict[str, Any]]
    pose_stds: tuple[np.ndarray, np.ndarray] | None


def _prepare(scan: Any, markers_csv: str | os.PathLike[str] | dict[str, np.ndarray], calibration: dict[str, Any] | None,
             p: HandEyeParams) -> _Prepared:
    """Read and check the markers, resolve the poses, reconstruct the scan into S0 and detect the
    holes; refuses fewer than 3 usable holes."""
    from cvrepair_rs.reconstruct import reconstruct

    mk = read_markers_csv(markers_csv) if not isinstance(markers_csv, dict) else markers_csv
    where = str(markers_csv) if not isinstance(markers_csv, dict) else "markers"
    check_marker_geometry(mk["c_R"], where, p.collinear_ratio)
    T_tl, T_ts, pose_src = _poses(scan, calibration)
    kw = {"frame": "part", "T_table_laser": T_tl, "T_table_stage": T_ts, "T_stage_part0": np.eye(4)}
    cloud = reconstruct(scan, **kw)
    noise = scan_noise(scan) if p.depth_noise_mm is None or p.lateral_jitter_mm is None else {"source": "given"}
    if p.depth_noise_mm is not None:
        noise.update(depth_noise_mm=p.depth_noise_mm, source="given" if p.lateral_jitter_mm is not None else "depth given, jitter measured")
    if p.lateral_jitter_mm is not None:
        noise["lateral_jitter_mm"] = p.lateral_jitter_mm
        if p.depth_noise_mm is None:
            noise["source"] = "depth measured, jitter given"
    det = detect_holes(cloud, p, rays=laser_ray_directions(scan, cloud, kw) if p.entry_labels else None, noise=noise)
    ok = [h for h in det["holes"] if h["status"] == "ok"]
    if len(ok) < 3:
        raise CalibrationError(f"handeye: only {len(ok)} usable marker hole(s) found in the scan (of {len(det['holes'])} "
                               f"cavities: {[h['reason'] for h in det['holes'] if h['status'] != 'ok']}); need >= 3")
    assert calibration is not None  # _poses refused None
    return _Prepared(mk, where, T_tl, T_ts, pose_src, cloud, noise, det, ok, _pose_stds(scan, calibration, len(T_tl)))


def _solve(prep: _Prepared, p: HandEyeParams) -> dict[str, Any]:
    """The native stage (``cvrepair::handeye::solve``) on the accepted holes: matching, the
    robust weighted fit, leave-one-out, covariance (with the calibration's pose errors when
    calibration.json gives their stds), and every refusal after detection."""
    centres = _pts(np.stack([h["centre_S0"] for h in prep.ok]))
    covs = _pts(np.stack([np.asarray(h["centre_cov_S0"], float) for h in prep.ok]))
    mk = prep.mk
    pose_kw: dict[str, Any] = {}
    if prep.pose_stds is not None:
        theta_scan, station = _hole_views(prep.cloud, centres)
        pose_kw = {"T_table_stage_std": _pts(prep.pose_stds[0]), "T_table_laser": _pts(prep.T_tl),
                   "T_table_laser_std": _pts(prep.pose_stds[1]), "hole_theta_scan": theta_scan, "hole_station": station}
    out = _native.handeye_solve(centres, covs, np.ascontiguousarray(mk["ids"], dtype=np.int64), _pts(mk["c_R"]),
                                _pts(mk["theta"]), _pts(prep.T_ts), p.model_dump_json(), prep.where, **pose_kw)
    return _arrays(json.loads(out))


def _assemble(fit: dict[str, Any], prep: _Prepared, scan: Any, p: HandEyeParams) -> dict[str, Any]:
    """handeye.json: the fit, then the detection (``holes``, ``cylinder_S0``, ``noise``) and the
    provenance, with a rejected cavity's undefined diagnostics as null."""
    loo_note = fit.pop("loo_note", None)
    result = {
        **fit,
        "holes": [{k: v for k, v in h.items()} for h in prep.det["holes"]],
        "cylinder_S0": prep.det["cylinder"],
        "noise": {**prep.det["thresholds"], "source": prep.noise["source"]},
        "poses": prep.pose_src,
        "scanner": {"model": scan.scanner.get("model"), "x_pitch_mm": scan.scanner.get("x_pitch_mm")},
        "params": p.model_dump(),
    }
    if loo_note is not None:
        result["loo_note"] = loo_note
    return _finite_result(result)


def handeye(scan: Any, markers_csv: str | os.PathLike[str] | dict[str, np.ndarray], calibration: dict[str, Any] | None,
            *, params: HandEyeParams | None = None) -> dict[str, Any]:
    """Eye-to-hand calibration from a scan of the marker part (see the module docs).

    ``scan``: a :class:`cvrepair_rs.archive.Scan` of the marker part; ``markers_csv``: path of
    ``markers.csv`` (or the dict :func:`read_markers_csv` returns); ``calibration``: the
    ``calibration.json`` content. Returns the ``handeye.json`` content: ``T_robot_table``,
    per-marker residuals and leave-one-out errors, RMS and max, each marker's detected centre in
    the table frame at its drilling angle, and every detected hole with its status.
    The result also holds the covariance of ``T_robot_table`` (``T_robot_table_cov``,
    ``rotation_std_deg`` about the table axes, ``rotation_std_max_deg`` and its axis,
    ``translation_std_mm``, and the leave-one-out spread as a cross-check); when calibration.json
    gives the stds of the poses (``T_table_stage_std``, ``T_table_laser_std``), what their errors
    add and the totals are in ``calibration_pose_std`` (the refusal uses the markers' part).
    Raises :class:`CalibrationError` when fewer than 3 markers match, they are collinear, the
    assignment is ambiguous, or the rotation's std exceeds ``params.max_rotation_std_deg``
    (``cvrepair_rs.errors.refusal_reason`` gives the reason code).
    """
    p = params or HandEyeParams()
    prep = _prepare(scan, markers_csv, calibration, p)
    return _assemble(_solve(prep, p), prep, scan, p)


def _nonfinite(obj: Any, path: str) -> list[str]:
    """Paths (``a.b[2]``) of the NaN / infinite numbers in a nested result."""
    if isinstance(obj, dict):
        return [q for k, v in obj.items() for q in _nonfinite(v, f"{path}.{k}" if path else str(k))]
    if isinstance(obj, (list, tuple)):
        return [q for i, v in enumerate(obj) for q in _nonfinite(v, f"{path}[{i}]")]
    if isinstance(obj, np.ndarray) and obj.dtype.kind in "fc":
        return [path] if not np.isfinite(obj).all() else []
    if isinstance(obj, (float, np.floating)):
        return [] if math.isfinite(float(obj)) else [path]
    return []


def _finite_result(result: dict[str, Any]) -> dict[str, Any]:
    """The result with no NaN / infinite number (handeye.json must be strict JSON): a rejected
    cavity's undefined diagnostic becomes ``None`` and is named in its ``undefined_fields``;
    anything non-finite elsewhere (the transform, the residuals of used markers) is refused."""
    for hole in result["holes"]:
        if hole.get("status") == "ok":
            continue
        bad = sorted({q.split(".")[0].split("[")[0] for q in _nonfinite(hole, "")})
        for k in bad:
            hole[k] = None
        if bad:
            hole["undefined_fields"] = bad
    bad = _nonfinite(result, "")
    if bad:
        raise CalibrationError(f"handeye: the result holds non-finite numbers at {bad[:5]}{' ...' if len(bad) > 5 else ''}; "
                               "refusing to report a transform built on them")
    return result
