"""Transforms compose and invert per CONVENTIONS (T_a_b maps b to a), property-tested."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from cvrepair_rs import _native
from cvrepair_rs.frames import Rx, Ry, Rz, apply, axis_angle, check_transform, inv, translation

angles = st.floats(-np.pi, np.pi, allow_nan=False)
coords = st.floats(-500, 500, allow_nan=False)


@st.composite
def rigid(draw) -> np.ndarray:
    axis = np.array([draw(st.floats(-1, 1)), draw(st.floats(-1, 1)), draw(st.floats(-1, 1))])
    if np.linalg.norm(axis) < 1e-3:
        axis = np.array([0.0, 0.0, 1.0])
    return translation(draw(coords), draw(coords), draw(coords)) @ axis_angle(axis, draw(angles))


@st.composite
def points(draw) -> np.ndarray:
    n = draw(st.integers(1, 20))
    return np.array([[draw(coords) for _ in range(3)] for _ in range(n)])


@settings(max_examples=60, deadline=None)
@given(rigid(), rigid(), points())
def test_compose_maps_like_the_chain(T_a_b: np.ndarray, T_b_c: np.ndarray, p_c: np.ndarray) -> None:
    T_a_c = T_a_b @ T_b_c
    np.testing.assert_allclose(apply(T_a_c, p_c), apply(T_a_b, apply(T_b_c, p_c)), atol=1e-9)
    np.testing.assert_allclose(_native.transform_points(T_a_c, p_c), apply(T_a_c, p_c), atol=1e-9)
    check_transform(T_a_c, "T_a_c")


@settings(max_examples=60, deadline=None)
@given(rigid(), rigid())
def test_inverse_swaps_frames(T_a_b: np.ndarray, T_b_c: np.ndarray) -> None:
    np.testing.assert_allclose(inv(T_a_b) @ T_a_b, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(T_a_b @ inv(T_a_b), np.eye(4), atol=1e-9)
    # inv(T_a_c) = T_c_a = T_c_b @ T_b_a
    np.testing.assert_allclose(inv(T_a_b @ T_b_c), inv(T_b_c) @ inv(T_a_b), atol=1e-9)


@settings(max_examples=40, deadline=None)
@given(angles, angles)
def test_rotations_are_right_handed_and_additive(a: float, b: float) -> None:
    np.testing.assert_allclose(Rx(a) @ Rx(b), Rx(a + b), atol=1e-12)
    np.testing.assert_allclose(inv(Rx(a)), Rx(-a), atol=1e-12)
    for R, axis in ((Rx, 0), (Ry, 1), (Rz, 2)):
        e = np.zeros(3)
        e[axis] = 1.0
        np.testing.assert_allclose(R(a), axis_angle(e, a), atol=1e-12)
    # right-handed: a quarter turn about x takes +y to +z, about y takes +z to +x, about z +x to +y
    np.testing.assert_allclose(apply(Rx(np.pi / 2), [[0, 1, 0]]), [[0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(apply(Ry(np.pi / 2), [[0, 0, 1]]), [[1, 0, 0]], atol=1e-12)
    np.testing.assert_allclose(apply(Rz(np.pi / 2), [[1, 0, 0]]), [[0, 1, 0]], atol=1e-12)


@settings(max_examples=30, deadline=None)
@given(rigid(), rigid(), rigid(), st.lists(angles, min_size=1, max_size=6))
def test_laser_to_part_chain_inverts(T_table_laser: np.ndarray, T_table_stage: np.ndarray, T_stage_part0: np.ndarray,
                                     thetas: list[float]) -> None:
    """p_P = inv(T_S_P0) Rx(-theta) inv(T_T_S) T_T_L p_L, and mapping back with
    T_T_S Rx(theta) T_S_P0 recovers the laser point in the table frame."""
    M = len(thetas)
    rng = np.random.default_rng(len(thetas))
    x = rng.uniform(-50, 50, (M, 5))
    z = rng.uniform(-20, 20, (M, 5))
    th = np.array(thetas)
    pts, prof, idx, _ = _native.laser_to_frame(x, z, th, np.zeros(M, np.int32), T_table_laser[None], T_table_stage,
                                               T_stage_part0, "part")
    p_L = np.stack([x[prof, idx], np.zeros(len(prof)), z[prof, idx]], -1)
    for m in range(M):
        sel = prof == m
        back = apply(T_table_stage @ Rx(th[m]) @ T_stage_part0, pts[sel])
        np.testing.assert_allclose(back, apply(T_table_laser, p_L[sel]), atol=1e-8)
