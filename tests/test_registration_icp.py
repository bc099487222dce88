"""ICP through the Python API: known transforms with outliers, the degenerate cylinder, the
result's definitions, the signed distance, and every bad input giving a clear error."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from cvrepair_rs import GeometryError, InputError, RegistrationError, frames
from cvrepair_rs.register import ICPParams, register, signed_distance


def _surface(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """An asymmetric height field (mm): no rigid motion maps it onto itself."""
    return 6 * np.sin(x / 13) * np.cos(y / 9) + 0.004 * x * x - 0.003 * x * y + 8 * np.exp(-((x - 15) ** 2 + (y + 10) ** 2) / 120)


def _samples(rng: np.random.Generator, n: int, noise: float = 0.01) -> np.ndarray:
    x, y = rng.uniform(-40, 40, n), rng.uniform(-30, 30, n)
    return np.column_stack([x, y, _surface(x, y) + noise * rng.normal(size=n)])


def _pose(axis, deg, t) -> np.ndarray:
    T = frames.axis_angle(np.asarray(axis, float), np.radians(deg))
    T[:3, 3] = t
    return T


def _error(T: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    d = T @ frames.inv(T_true)
    return frames.rotation_angle_deg(d), float(np.linalg.norm(d[:3, 3]))


@pytest.fixture(scope="module")
def target() -> np.ndarray:
    return _samples(np.random.default_rng(1), 50_000)


@pytest.mark.parametrize("kernel", ["tukey", "huber", "cauchy"])
def test_known_transform_with_30_percent_outliers(target, kernel):
    rng = np.random.default_rng(2)
    part = _samples(rng, 10_000)
    outliers = np.column_stack([rng.uniform(-40, 40, 4300), rng.uniform(-30, 30, 4300), rng.uniform(-15, 25, 4300)])
    truth = _pose([0.3, -1, 0.5], 10.0, [10.0, -5.0, 4.0])  # T_target_source
    source = frames.apply(frames.inv(truth), np.vstack([part, outliers]))
    r = register(source, target, None, ICPParams(kernel=kernel))
    ang, tr = _error(r.T_target_source, truth)
    assert ang < 0.01 and tr < 0.01, f"{kernel}: {ang:.4f} deg {tr:.4f} mm"
    assert r.converged and r.iterations == sum(r.iterations_per_level) and r.iterations > 0
    # fitness: 70 % are surface points, plus the few outliers within the final distance.
    assert 0.69 < r.fitness < 0.8
    # distances are per input point; the surface points are within the final distance.
    assert r.distances.shape == (14_300,) and r.inlier[:10_000].mean() > 0.99
    assert r.held == []
    assert r.to_json()["n_points"] == 14_300


def test_trimming_alone_handles_outliers(target):
    rng = np.random.default_rng(3)
    part = _samples(rng, 8000)
    outliers = rng.uniform([-40, -30, -15], [40, 30, 25], size=(2000, 3))
    truth = _pose([1, 1, 0], 6.0, [3.0, 2.0, -4.0])
    source = frames.apply(frames.inv(truth), np.vstack([part, outliers]))
    r = register(source, target, None, ICPParams(kernel="none", trim_fraction=0.75))
    ang, tr = _error(r.T_target_source, truth)
    assert ang < 0.02 and tr < 0.02, f"{ang:.4f} deg {tr:.4f} mm"


def test_metres_work_like_millimetres(target):
    """Scale-free defaults: the same problem in metres converges to the same answer."""
    rng = np.random.default_rng(4)
    part = _samples(rng, 8000)
    truth = _pose([0, 0, 1], 8.0, [6.0, 3.0, -2.0])
    source = frames.apply(frames.inv(truth), part)
    r_mm = register(source, target, None)
    truth_m = truth.copy()
    truth_m[:3, 3] /= 1000
    r_m = register(source / 1000, target / 1000, None)
    ang, tr = _error(r_m.T_target_source, truth_m)
    assert ang < 0.01 and tr < 1e-5
    assert r_m.spacing == pytest.approx(r_mm.spacing / 1000, rel=1e-9)


def _cylinder_mesh(radius=25.0, length=120.0) -> trimesh.Trimesh:
    m = trimesh.creation.cylinder(radius=radius, height=length, sections=720)
    m.apply_transform(frames.Ry(np.pi / 2))  # axis along x
    m.apply_translation([length / 2, 0, 0])
    return m


def test_turned_part_holds_rotation_about_and_translation_along_its_axis():
    rng = np.random.default_rng(5)
    n = 30_000
    x, a = rng.uniform(10, 110, n), rng.uniform(-2.0, 2.0, n)
    r = 25 + 0.003 * rng.normal(size=n)
    part = np.column_stack([x, r * np.cos(a), r * np.sin(a)])
    axial = _pose([1, 0, 0], 3.0, [2.0, 0, 0])
    observable = _pose([0, 1, 0], 0.4, [0, 0.3, -0.2])
    res = register(part, _cylinder_mesh(), observable @ axial)
    ang, tr = _error(res.T_target_source, axial)
    assert ang < 0.002 and tr < 0.005, f"{ang:.5f} deg {tr:.5f} mm"
    kinds = sorted(h["kind"] for h in res.held)
    assert kinds == ["rotation", "translation"]
    assert all(abs(h["axis"][0]) > 0.999 for h in res.held)


def test_bad_inputs_are_clear_errors(target):
    with pytest.raises(InputError, match="empty"):
        register(np.empty((0, 3)), target)
    with pytest.raises(InputError, match="NaN"):
        register(np.full((100, 3), np.nan), target)
    with pytest.raises(InputError, match=r"\(N, 3\)"):
        register(np.zeros((10, 2)), target)
    with pytest.raises(InputError, match="units"):
        register(target[:5000] * 1000, target)
    with pytest.raises(RegistrationError, match="do not overlap"):
        register(target[:5000] + [1000, 0, 0], target)
    with pytest.raises(GeometryError, match="no faces"):
        register(target[:100], (np.eye(3), np.empty((0, 3), dtype=np.int64)))
    with pytest.raises(GeometryError, match="degenerate"):
        register(target[:100], (np.array([[0, 0, 0], [1, 1, 1], [2, 2, 2.0]]), np.array([[0, 1, 2]])))
    with pytest.raises(InputError, match="init"):
        register(target[:100], target, np.ones((4, 4)))
    with pytest.raises(Exception, match="extra"):
        ICPParams(max_iteration=3)


def test_small_overlap_raises_or_flags(target):
    rng = np.random.default_rng(6)
    src = np.vstack([_samples(rng, 300, 0.0), rng.uniform([45, -30, -5], [120, 30, 5], size=(1700, 3))])
    with pytest.raises(RegistrationError, match="overlap"):
        register(src, target)
    with pytest.warns(UserWarning, match="overlap"):
        r = register(src, target, None, ICPParams(raise_on_failure=False))
    assert not r.converged and r.stop_reason == "insufficient_overlap" and r.fitness < 0.3


def _box_sdf(p: np.ndarray, half: np.ndarray) -> np.ndarray:
    q = np.abs(p) - half
    return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0)


def test_signed_distance_matches_the_analytic_box():
    half = np.array([10.0, 20.0, 5.0])
    box = trimesh.creation.box(extents=2 * half)
    rng = np.random.default_rng(7)
    pts = rng.uniform(-2 * half, 2 * half, size=(20_000, 3))
    out = signed_distance(box, pts)
    np.testing.assert_allclose(out["distance"], _box_sdf(pts, half), atol=1e-9)
    assert out["sign_reliable"].all()
    # the closest point is on the surface: the box SDF there is zero
    np.testing.assert_allclose(_box_sdf(out["closest"], half), 0.0, atol=1e-9)


def test_open_mesh_warns_where_the_sign_is_unreliable():
    box = trimesh.creation.box(extents=[2, 2, 2])
    keep = box.face_normals[:, 2] < 0.5  # drop the two triangles of the +z side
    open_box = trimesh.Trimesh(box.vertices, box.faces[keep], process=False)
    pts = np.array([[3.0, 0.2, 0.1], [0.0, -0.3, 0.4], [0.0, 0.0, 3.0]])
    with pytest.warns(UserWarning, match="1 of 3 points is unreliable"):
        out = signed_distance(open_box, pts)
    assert out["distance"][0] == pytest.approx(2.0) and out["sign_reliable"][0]
    assert out["sign_reliable"][1], "inside, nearest to an intact side"
    assert out["distance"][1] == pytest.approx(-0.7)  # the -y side; the nearer +z side is gone
    # Above the missing side the closest point is on its open rim: inside/outside is undefined.
    assert not out["sign_reliable"][2]
