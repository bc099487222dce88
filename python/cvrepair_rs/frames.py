"""Rigid transforms in the conventions' form: 4x4 float64, ``T_a_b`` maps frame b to frame a.

Small numpy helpers used by configuration, simulation and reports; the heavy per-point chain is in
Rust (``_native``).
"""

from __future__ import annotations

import numpy as np

from cvrepair_rs.errors import InputError


def Rx(theta: float) -> np.ndarray:
    """Homogeneous rotation by ``theta`` rad, right-handed about +x."""
    c, s = np.cos(theta), np.sin(theta)
    T = np.eye(4)
    T[1:3, 1:3] = [[c, -s], [s, c]]
    return T


def Ry(theta: float) -> np.ndarray:
    """Homogeneous rotation by ``theta`` rad, right-handed about +y."""
    c, s = np.cos(theta), np.sin(theta)
    T = np.eye(4)
    T[0, 0], T[0, 2], T[2, 0], T[2, 2] = c, s, -s, c
    return T


def Rz(theta: float) -> np.ndarray:
    """Homogeneous rotation by ``theta`` rad, right-handed about +z."""
    c, s = np.cos(theta), np.sin(theta)
    T = np.eye(4)
    T[0:2, 0:2] = [[c, -s], [s, c]]
    return T


def translation(x: float, y: float, z: float) -> np.ndarray:
    """Homogeneous translation by (x, y, z) mm."""
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


def axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    """Homogeneous rotation by ``angle`` rad about the unit vector ``axis`` (Rodrigues)."""
    a = np.asarray(axis, dtype=np.float64)
    n = np.linalg.norm(a)
    if n == 0:
        return np.eye(4)
    k = a / n
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    T = np.eye(4)
    T[:3, :3] = np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K
    return T


def inv(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform (``inv(T_a_b) = T_b_a``), exact for rotations."""
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def apply(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Map (N, 3) points from frame b to frame a with ``T_a_b``."""
    p = np.asarray(points, dtype=np.float64)
    return p @ T[:3, :3].T + T[:3, 3]


def rotation_angle_deg(T: np.ndarray) -> float:
    """Angle of the rotation part of ``T`` in degrees (0 for identity)."""
    c = (np.trace(T[:3, :3]) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def check_transform(T: np.ndarray, what: str, tol: float = 1e-6) -> np.ndarray:
    """Return ``T`` as a C-contiguous float64 4x4 rigid transform, or raise :class:`InputError`
    naming ``what`` and what is wrong (shape, non-finite, not a rotation, bad last row)."""
    arr = np.ascontiguousarray(T, dtype=np.float64)
    if arr.shape != (4, 4):
        raise InputError(f"{what}: expected a 4x4 homogeneous transform, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{what}: transform has non-finite entries")
    if not np.allclose(arr[3], [0, 0, 0, 1], atol=1e-9):
        raise InputError(f"{what}: last row must be [0, 0, 0, 1], got {arr[3].tolist()}")
    R = arr[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > tol or abs(np.linalg.det(R) - 1) > tol:
        raise InputError(f"{what}: rotation block is not orthonormal with det +1")
    return arr
