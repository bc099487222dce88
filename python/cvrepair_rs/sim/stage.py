"""The rotary stage and the part's mounting: true axis, speed, encoder, eccentric misalignment.

Frames per CONVENTIONS: the stage frame S has +x_S on the true rotation axis, its origin where
that axis crosses the chuck face x_T = 0, y_S = unit(z_T x x_S), z_S = x_S x y_S. A part point
is at ``p_S = Rx(theta) @ T_stage_part0 @ p_P`` for encoder reading theta.
"""

from __future__ import annotations

import numpy as np

from cvrepair_rs.frames import axis_angle, translation
from cvrepair_rs.sim.config import MountingConfig, StageConfig


def table_stage(cfg: StageConfig) -> np.ndarray:
    """True ``T_table_stage`` from the axis offset (y_T, z_T at x_T = 0) and tilt (about y_T,
    then z_T), built exactly by the stage-frame definition."""
    ty, tz = np.radians(cfg.axis_tilt_deg)
    x_s = axis_angle(np.array([0.0, 0.0, 1.0]), tz)[:3, :3] @ axis_angle(np.array([0.0, 1.0, 0.0]), ty)[:3, :3] @ np.array([1.0, 0.0, 0.0])
    x_s /= np.linalg.norm(x_s)
    y_s = np.cross([0.0, 0.0, 1.0], x_s)
    y_s /= np.linalg.norm(y_s)
    z_s = np.cross(x_s, y_s)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2] = x_s, y_s, z_s
    T[:3, 3] = (0.0, cfg.axis_offset_mm[0], cfg.axis_offset_mm[1])
    return T


def part_mounting(cfg: MountingConfig, encoder_offset_rad: float = 0.0) -> np.ndarray:
    """True ``T_stage_part0`` (mounting at encoder reading 0): the part's centre line (+x_P)
    tilted by ``alpha_rc_deg`` toward ``tilt_phase_deg`` and its chuck-face point offset by
    ``eccentricity_mm`` toward ``eccentric_phase_deg`` (angles about x_S from +y_S).

    With an encoder offset e (reading minus physical angle), the mounting at reading 0 is the
    home mounting turned by -e, so the CONVENTIONS chain stays exact in encoder angles."""
    phi = np.radians(cfg.eccentric_phase_deg)
    psi = np.radians(cfg.tilt_phase_deg)
    tilt_axis = np.array([0.0, -np.sin(psi), np.cos(psi)])  # rotating +x toward (0, cos psi, sin psi)
    R = axis_angle(tilt_axis, np.radians(cfg.alpha_rc_deg))
    T_home = translation(0.0, cfg.eccentricity_mm * np.cos(phi), cfg.eccentricity_mm * np.sin(phi)) @ R
    return axis_angle(np.array([1.0, 0.0, 0.0]), -encoder_offset_rad) @ T_home


def misalignment_figures(T_stage_part0: np.ndarray) -> dict[str, float]:
    """alpha_rc (deg) and the skew-line distance d_rc (mm) between the rotation axis x_S and
    the part centre line at theta = 0 (CONVENTIONS "Misalignment figures")."""
    c0, u = T_stage_part0[:3, 3], T_stage_part0[:3, 0]
    ax = np.array([1.0, 0.0, 0.0])
    cr = np.cross(ax, u)
    alpha = float(np.degrees(np.arctan2(np.linalg.norm(cr), abs(u @ ax))))
    if np.linalg.norm(cr) < 1e-12:
        d = float(np.linalg.norm(c0[1:]))
    else:
        d = float(abs(c0 @ cr) / np.linalg.norm(cr))
    return {"alpha_rc_deg": alpha, "d_rc_mm": d}


def eccentricity_at(T_stage_part0: np.ndarray, s: float) -> float:
    """Distance from the rotation axis to the centre line in the plane x_S = s, mm."""
    c0, u = T_stage_part0[:3, 3], T_stage_part0[:3, 0]
    p = c0 + u * (s - c0[0]) / u[0]
    return float(np.hypot(p[1], p[2]))


def stage_angles(
    cfg: StageConfig, n: int, line_rate_hz: float, t0: float, phi0: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Times, true continuous encoder-frame angles and encoder readings of ``n`` profiles.

    The stage turns at nominal * (1 + speed_error) with a smooth relative speed fluctuation of
    std ``speed_jitter_frac`` (two sinusoids, 0.7 and 2.3 Hz, random phases); its integral gives
    the angle, so the profiles are unevenly spaced in angle like a real stage's. The reading is
    angle + encoder offset, quantized to the encoder resolution. Returns (t s, angle rad,
    reading rad), all (n,)."""
    t = t0 + np.arange(n) / line_rate_hz
    w = cfg.nominal_speed_rad_s * (1.0 + cfg.speed_error_frac)
    phase = np.zeros(2) if cfg.speed_jitter_frac == 0 else rng.uniform(0, 2 * np.pi, 2)
    wobble = np.zeros(n)
    for f, p in zip((0.7, 2.3), phase):
        wobble += (np.cos(2 * np.pi * f * t0 + p) - np.cos(2 * np.pi * f * t + p)) / (2 * np.pi * f)
    phys = phi0 + w * ((t - t0) + cfg.speed_jitter_frac * wobble)
    angle = phys + cfg.encoder_offset_rad
    reading = angle if cfg.encoder_resolution_rad == 0 else np.round(angle / cfg.encoder_resolution_rad) * cfg.encoder_resolution_rad
    return t, angle, reading
