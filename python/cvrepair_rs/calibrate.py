"""Calibration from scans of the standard cylinder: eccentric misalignment (O.1), laser tilt and
the refined scanner poses of every mount (O.2). See docs/calibration.md for the math and gauge.

Frames per CONVENTIONS: laser L (plane y_L = 0), table T, stage S (+x_S on the true axis),
part P (``p_S = Rx(theta) @ T_stage_part0 @ p_P``). Lengths mm, angles rad (``*_deg`` in
degrees). The stage itself is the core crate's ``cvrepair::calibrate`` (``_native.calibrate_stage``);
this module reads and checks the archives, measures each scan's noise, calls it and writes
``calibration.json``. Two estimators run side by side:

* ``paper``: the paper's method (Sec. III.A/B) with its equations corrected: an ellipse
  E_s(theta) per profile (constrained: semi-minor = cylinder radius), its centre, the ellipse
  E_i through the centres per station, l_AB, beta_AB', beta_A'B, psi, then Eqs. (1)-(10) solved
  for x_A and x_ra, giving alpha_rc and d_rc per station; plus the three-station combination of
  the per-station E_i (axis point and eccentricity vector per station).
* ``joint``: robust nonlinear least squares over every valid point of every station at once
  (``cvrepair::cylinder``), initialised by the paper's per-profile centres; its
  covariance gives every figure a standard deviation. Its results are the calibration.

Gauge: a cylinder cannot tell the table frame from the scanner; the cross-section mount's
station 0 keeps its nominal ``T_table_laser`` and ``T_table_stage`` is the axis seen from it.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from cvrepair_rs import _native
from cvrepair_rs.archive import Scan, read_scan
from cvrepair_rs.axial_datum import standard_meridian
from cvrepair_rs.errors import InputError
from cvrepair_rs.io import write_json
from cvrepair_rs.noise import estimate_scan_noise

FORMAT = "cvrepair.calibration"
VERSION = 1


class CalibrationParams(BaseModel):
    """Parameters of :func:`calibrate` (lengths mm, angles deg where the name says so)."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    fit_radius: bool = Field(True, description="estimate the cylinder radius (False: hold it at radius_mm)")
    radius_tolerance_mm: float = Field(1.0, gt=0, description="largest |fitted - nominal| radius accepted, mm")
    require_alpha_rc: bool = Field(False, description="fail (CalibrationError) when alpha_rc is not observable (one station)")
    robust: Literal["none", "huber", "tukey"] = Field("huber", description="robust weight of the joint fit")
    profile_robust: Literal["none", "huber", "tukey"] = Field("tukey", description="robust weight of the per-profile fits")
    min_points_per_profile: int = Field(8, ge=5, description="profiles with fewer valid points are skipped")
    min_profiles_per_station: int = Field(20, ge=4, description="fewest usable profiles per station")
    min_revolution: float = Field(0.25, gt=0, le=1, description="fewest revolutions per station (0.25 = a quarter turn)")
    max_residual_mm: float = Field(0.5, gt=0, description="robust residual scale above which the surface is 'not a cylinder', mm")
    max_residual_to_noise: float = Field(1.5, gt=1, description=(
        "largest ratio of a fit's robust residual scale to the scan's measured depth noise: a clean scan of the "
        "standard fits to its noise (ratio 0.8-1.0 measured); a different part, a defect or a wrong mounting does not"))
    residual_floor_mm: float = Field(0.002, ge=0, description=(
        "the residual check's tolerance is never below this, mm: the form error of a certified standard cylinder and the "
        "faceting of its CAD are a few micrometres, so an almost noise-free scan does not fit better than that"))
    max_iter: int = Field(30, ge=1, le=500, description="joint Levenberg-Marquardt iterations")
    tilt_prior_deg: float = Field(0.5, ge=0, description=(
        "prior std of the cross-section laser's tilt about its nominal pose (the mount's tolerance), deg; 0 = none. "
        "A cross-section sees the tilt only to second order, where it trades off against the radius"))
    standard_tilt_prior_deg: float = Field(0.2, gt=0, description=(
        "tolerance (std) of the standard's tilt against the rotation axis (alpha_rc), deg, used only with a single "
        "cross-section station, which cannot observe it: the cylinder is then held parallel to the axis and this "
        "tolerance is carried into the other mounts' stds (a longitudinal line's tilt out of its plane moves by about "
        "10-20 deg per deg of alpha_rc)"))
    roll_prior_deg: float = Field(0.5, gt=0, description=(
        "prior std of a non-cross-section scanner's roll about the rotation axis, deg: a longitudinal line sees that "
        "roll (and its offset normal to the laser plane) only to second order, so it is kept near nominal"))
    axial_prior_mm: float = Field(1.0, ge=0, description=(
        "prior std of a non-cross-section mount's position along the rotation axis about nominal, mm (0 = held at "
        "nominal). A tilted standard (alpha_rc > 0) is not invariant along the axis: its eccentricity changes by "
        "alpha_rc per mm, so the position is seen to first order in alpha_rc and must not be held"))
    gauge_roll_deg: float = Field(0.5, ge=0, description=(
        "tolerance (std) of the cross-section mount's rotation about the stage axis, deg. A cylinder cannot see it (it "
        "is the gauge, like an encoder phase), yet it turns the stage frame the other mounts' nominal poses are seen "
        "through, so their roll prior is hypot(roll_prior_deg, gauge_roll_deg). With the axis yawed out of a "
        "longitudinal laser plane by psi, a roll error beta moves the trace angle by about beta * psi"))


# ------------------------------------------------------------------------- inputs of the stage

def _scan_label(scan: Scan) -> str:
    return str(scan.path) if scan.path is not None else f"scan of {scan.part_name!r} ({scan.mount})"


def _as_scans(scans: Sequence[Scan | str | os.PathLike[str]] | Scan | str | os.PathLike[str]) -> list[Scan]:
    if isinstance(scans, (Scan, str, os.PathLike)):
        scans = [scans]
    out = [s if isinstance(s, Scan) else read_scan(s, load_intensity=False) for s in scans]
    if not out:
        raise InputError("calibrate: no scans given; expected a cross-section archive (and a longitudinal one)")
    return out


def _cad_radii(items: list[Scan]) -> list[tuple[str, float | None]]:
    """Per scan, the standard's CAD file beside the archive and its outer radius about x_P (mm,
    largest vertex distance), once per file; ("", None) where there is none."""
    from cvrepair_rs.io import load_mesh

    seen: set[Path] = set()
    out: list[tuple[str, float | None]] = []
    for sc in items:
        f = Path(sc.path).parent / sc.cad if sc.path is not None and sc.cad else None
        if f is None or f in seen or not f.is_file():
            out.append(("", None))
            continue
        seen.add(f)
        v, _ = load_mesh(f)
        out.append((str(f), float(np.hypot(v[:, 1], v[:, 2]).max())))
    return out


def _scan_meta(scan: Scan, cad: tuple[str, float | None]) -> str:
    """The stage's metadata of ``scan`` (``cvrepair::calibrate::ScanMeta``) as JSON, with its
    measured depth noise (mm) and noise record, or why the noise could not be measured, and for
    a non-cross-section mount the standard's CAD meridian (x_P, r mm; its axial datum) and the
    scanner's point pitch (mm)."""
    try:
        est = estimate_scan_noise(scan)
        depth, why, record = float(est.depth_noise_mm), None, est.to_dict()
    except InputError as exc:
        depth, why, record = None, str(exc), {"measured": False, "reason": str(exc)}
    mer = None if scan.kind == "cross_section" else standard_meridian(scan)
    return json.dumps({
        "label": _scan_label(scan), "archive": str(scan.path) if scan.path else "", "kind": scan.kind,
        "mount": scan.mount, "part_name": scan.part_name, "cad": scan.cad, "depth_noise_mm": depth,
        "noise_error": why, "noise": record, "cad_path": cad[0], "cad_radius_mm": cad[1],
        "standard_meridian": None if mer is None else {"x_mm": list(mer[0]), "r_mm": list(mer[1])},
        "x_pitch_mm": float(scan.scanner.get("x_pitch_mm", 1.0)),
    }, default=lambda o: o.item() if isinstance(o, np.generic) else o.tolist())


def _arrays(scan: Scan) -> tuple[np.ndarray, ...]:
    return (np.ascontiguousarray(scan.x, dtype=np.float32), np.ascontiguousarray(scan.z, dtype=np.float32),
            np.ascontiguousarray(scan.theta, dtype=np.float64), np.ascontiguousarray(scan.station, dtype=np.int32),
            np.ascontiguousarray(scan.T_table_laser_nominal, dtype=np.float64),
            np.ascontiguousarray(scan.T_stage_part0_nominal, dtype=np.float64))


# ----------------------------------------------------------------------------------- public

def solve_paper_equations(l_ab: float, psi: float, beta_A: float, beta_B: float, *, x_A0: float | None = None,
                          x_ra0: float = 0.01) -> dict[str, Any]:
    """Solve the corrected Eqs. (6)-(10) for x_A (mm) and x_ra from x_A = ``x_A0`` (default
    l_AB / 2), x_ra = ``x_ra0``; then Eq. (2) for u_cl and Eq. (1) (with the normalisation of the
    skew-line distance) for alpha_rc (deg) and d_rc (mm). The system is even in x_ra and, for psi
    near pi, nearly degenerate, so the root found is the one the start leads to
    (docs/calibration.md). Returns the values and ``converged``; never NaN."""
    return json.loads(_native.solve_paper_equations(float(l_ab), float(psi), float(beta_A), float(beta_B),
                                                    None if x_A0 is None else float(x_A0), float(x_ra0)))


def _eq_residual(xA: float, s: float, l_ab: float, psi: float, sin_bA: float, sin_bB: float) -> np.ndarray:
    """Corrected Eqs. (4)-(10): residuals of the two beta equations for unknowns x_A (mm), x_ra."""
    return np.array(_native.paper_equation_residual(float(xA), float(s), float(l_ab), float(psi), float(sin_bA),
                                                    float(sin_bB)))


def _profile_subset(scan: Scan, stride: int) -> Scan:
    """Every ``stride``-th profile of ``scan`` (same poses and metadata)."""
    if stride <= 1:
        return scan
    sl = slice(None, None, stride)
    return dataclasses.replace(scan, x=scan.x[sl], z=scan.z[sl], t=scan.t[sl], theta=scan.theta[sl],
                               station=scan.station[sl], intensity=None if scan.intensity is None else scan.intensity[sl])


def radial_deviation(scan: Scan, T_table_laser: np.ndarray, T_table_stage: np.ndarray, T_stage_part0: np.ndarray,
                     radius_mm: float) -> dict[str, np.ndarray]:
    """Reconstruct ``scan`` in the part frame with the given poses and return each point's
    radial deviation from the nominal cylinder (distance to x_P minus ``radius_mm``, mm), the
    points (N, 3) and their profile index."""
    pts, prof, _, _ = _native.laser_to_frame(scan.x, scan.z, np.ascontiguousarray(scan.theta, dtype=np.float64),
                                             np.ascontiguousarray(scan.station, dtype=np.int32),
                                             np.ascontiguousarray(T_table_laser, dtype=np.float64),
                                             np.ascontiguousarray(T_table_stage, dtype=np.float64),
                                             np.ascontiguousarray(T_stage_part0, dtype=np.float64), "part")
    dev = np.hypot(pts[:, 1], pts[:, 2]) - radius_mm
    return {"points": pts, "profile": prof, "deviation": dev}


def compensation_summary(dev: np.ndarray, profile: np.ndarray, n_profiles: int) -> dict[str, float]:
    """Systematic radial deviation (mm): the RMS over profiles of each profile's median deviation
    (the scanner noise averages out; what remains is mis-calibration), plus the point RMS."""
    s, m, p = _native.compensation_summary(np.ascontiguousarray(dev, dtype=np.float64),
                                           np.ascontiguousarray(profile, dtype=np.int64), int(n_profiles))
    return {"systematic_rms_mm": s, "max_abs_profile_median_mm": m, "point_rms_mm": p}


def calibrate(scans: Sequence[Scan | str | os.PathLike[str]] | Scan | str | os.PathLike[str], *, radius_mm: float = 25.0,
              params: CalibrationParams | dict[str, Any] | None = None) -> dict[str, Any]:
    """Calibrate the cell from scans of the standard cylinder (radius ``radius_mm``, mm).

    ``scans``: archives (paths or :class:`Scan`): exactly one ``cross_section`` scan (one or
    more stations; the eccentric misalignment and the stage axis come from it) and any number
    of scans of other mounts (e.g. ``longitudinal``) of the same cylinder, each of which refines
    its mount's ``T_table_laser``. ``params``: :class:`CalibrationParams` or a dict of its fields
    (a bad one is a ``ConfigError``). Returns the ``calibration.json`` content (CONVENTIONS);
    raises :class:`CalibrationError` when the data cannot support the calibration."""
    if isinstance(params, dict):
        try:
            params = CalibrationParams.model_validate(params)
        except Exception as exc:
            from cvrepair_rs.errors import ConfigError

            raise ConfigError(f"calibration parameters: {exc}") from None
    p = params or CalibrationParams()
    if not (isinstance(radius_mm, (int, float)) and math.isfinite(radius_mm) and radius_mm > 0):
        raise InputError(f"calibrate: radius_mm = {radius_mm!r}; expected a positive length in mm")
    items = _as_scans(scans)
    metas = [_scan_meta(sc, cad) for sc, cad in zip(items, _cad_radii(items))]
    created = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
    calib = json.loads(_native.calibrate_stage([_arrays(sc) for sc in items], metas, float(radius_mm),
                                               p.model_dump_json(), created))
    return calib


def write_calibration(path: str | os.PathLike[str], calib: dict[str, Any]) -> Path:
    """Write ``calibration.json`` atomically (UTF-8, no NaN) and return its path."""
    if not isinstance(calib, dict) or calib.get("format") != FORMAT:
        raise InputError(f"write_calibration: expected a calibration dict (format {FORMAT!r})")
    write_json(path, calib)
    return Path(path)


def load_calibration(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read and validate ``calibration.json`` with the one reader every command uses
    (:func:`cvrepair_rs.results.read_calibration`): optional format/version/units tags checked
    when present, ``T_table_stage``, ``T_stage_part0`` (4x4 rigid) and every mount's
    ``T_table_laser`` (K, 4, 4) returned as float64 arrays; errors name the file and the field."""
    from cvrepair_rs.results import read_calibration

    return read_calibration(path)


__all__ = ["CalibrationParams", "calibrate", "load_calibration", "write_calibration", "solve_paper_equations",
           "radial_deviation", "compensation_summary"]
