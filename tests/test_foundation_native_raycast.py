"""cast_rays / segments_occluded bindings against brute-force ray-triangle truth and a box."""

import numpy as np
import pytest
import trimesh

from cvrepair_rs import GeometryError, InputError
from cvrepair_rs._native import Mesh, cast_rays, segments_occluded


def brute_force(vertices, faces, origins, directions):
    """Nearest ray-triangle hit of every ray over every face (Moller-Trumbore, both sides)."""
    u = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    e1, e2 = b - a, c - a
    p = np.cross(u[:, None, :], e2[None, :, :])
    det = np.einsum("fk,rfk->rf", e1, p)
    ok = np.abs(det) > 1e-14
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = origins[:, None, :] - a[None, :, :]
    bu = np.einsum("rfk,rfk->rf", s, p) * inv
    q = np.cross(s, e1[None, :, :])
    bv = np.einsum("rk,rfk->rf", u, q) * inv
    t = np.einsum("fk,rfk->rf", e2, q) * inv
    hit = ok & (bu >= 0) & (bv >= 0) & (bu + bv <= 1) & (t >= 0)
    t = np.where(hit, t, np.inf)
    face = t.argmin(axis=1)
    toi = t[np.arange(len(t)), face]
    return np.where(np.isfinite(toi), toi, np.nan), np.where(np.isfinite(toi), face, -1)


@pytest.fixture(scope="module")
def sphere():
    m = trimesh.creation.icosphere(subdivisions=3, radius=10.0)
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)


def test_rays_match_brute_force_and_the_sphere(sphere):
    vertices, faces = sphere
    rng = np.random.default_rng(3)
    origins = rng.normal(size=(400, 3)) * 5 + rng.choice([-30, 30], size=(400, 3))
    origins[:50] = rng.uniform(-3, 3, size=(50, 3))  # inside: the ray finds the wall it leaves by
    targets = rng.uniform(-12, 12, size=(400, 3))
    directions = (targets - origins) * rng.uniform(0.01, 50, size=(400, 1))  # not unit length
    toi, face, normal = cast_rays(Mesh(vertices, faces), origins, directions, np.inf)
    assert toi.dtype == np.float64 and face.dtype == np.int64 and normal.shape == (400, 3)
    truth_toi, truth_face = brute_force(vertices, faces, origins, directions)
    np.testing.assert_array_equal(np.isnan(toi), np.isnan(truth_toi))
    assert 0.3 < np.mean(np.isfinite(toi)) < 1.0  # the test has both hits and misses
    np.testing.assert_allclose(toi, truth_toi, rtol=0, atol=1e-9)
    hit = face >= 0
    np.testing.assert_array_equal(face[hit], truth_face[hit])
    # the hit point lies on the (faceted) sphere: within the chordal error of radius 10
    u = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    points = origins[hit] + toi[hit, None] * u[hit]
    r = np.linalg.norm(points, axis=1)
    assert np.all((r <= 10.0 + 1e-9) & (r > 9.9))
    # the normal is the triangle's outward unit normal
    fn = np.cross(vertices[faces[face[hit], 1]] - vertices[faces[face[hit], 0]],
                  vertices[faces[face[hit], 2]] - vertices[faces[face[hit], 0]])
    fn /= np.linalg.norm(fn, axis=1, keepdims=True)
    np.testing.assert_allclose(normal[hit], fn, atol=1e-12)
    assert np.all(np.einsum("ij,ij->i", normal[hit], points) > 0)
    assert np.all(np.isnan(normal[~hit]))


def test_max_toi_limits_hits_and_face_numbering_survives_dropped_faces():
    box = trimesh.creation.box(extents=(2.0, 2.0, 2.0))
    vertices = np.asarray(box.vertices, dtype=np.float64)
    faces = np.asarray(box.faces, dtype=np.int64)
    # a degenerate face first: the Mesh drops it, faces must still be reported in our numbering
    faces_with_junk = np.vstack([[[0, 0, 1]], faces])
    mesh = Mesh(vertices, faces_with_junk)
    assert mesh.dropped_triangles == 1
    origins = np.array([[0.1, 0.2, 5.0], [0.1, 0.2, 5.0]])
    directions = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, -1.0]])
    toi, face, normal = cast_rays(mesh, origins, directions, 3.99)
    assert np.isnan(toi).all() and (face == -1).all()
    toi, face, normal = cast_rays(mesh, origins, directions)
    np.testing.assert_allclose(toi, 4.0, atol=1e-12)
    top = faces_with_junk[face[0]]
    np.testing.assert_allclose(vertices[top][:, 2], 1.0)
    np.testing.assert_allclose(normal[0], [0, 0, 1], atol=1e-12)


def test_segments_occluded_against_a_box():
    box = trimesh.creation.box(extents=(2.0, 2.0, 2.0))
    mesh = Mesh(np.asarray(box.vertices, dtype=np.float64), np.asarray(box.faces, dtype=np.int64))
    starts = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [3.0, 0.0, 0.0], [0.5, 0.5, 1.0], [0.0, 0.0, 3.0]])
    ends = np.array([[0.0, 0.0, 9.0], [0.0, 0.0, -9.0], [3.0, 9.0, 0.0], [0.5, 0.5, 1.0], [0.0, 0.0, -3.0]])
    np.testing.assert_array_equal(
        segments_occluded(mesh, starts, ends, 1e-6), [False, True, False, False, True]
    )
    # a point on the lit surface, looking sideways past the rim of the box: not occluded
    assert not segments_occluded(mesh, np.array([[0.9, 0.0, 1.0]]), np.array([[50.0, 0.0, 1.0 + 1e-3]]))[0]


@pytest.mark.parametrize(
    "origins, directions, max_toi, needle",
    [
        (np.zeros((3, 3)), np.ones((2, 3)), 1.0, "3 rows"),
        (np.zeros((3, 2)), np.ones((3, 2)), 1.0, "(N, 3)"),
        (np.zeros((3, 3), dtype=np.float32), np.ones((3, 3)), 1.0, "float32"),
        (np.array([[0.0, np.nan, 0.0]]), np.ones((1, 3)), 1.0, "origins: row 0"),
        (np.zeros((1, 3)), np.zeros((1, 3)), 1.0, "zero vector"),
        (np.zeros((1, 3)), np.ones((1, 3)), -2.0, "max_toi"),
    ],
)
def test_bad_rays_raise_input_error(origins, directions, max_toi, needle):
    box = trimesh.creation.box()
    mesh = Mesh(np.asarray(box.vertices, dtype=np.float64), np.asarray(box.faces, dtype=np.int64))
    with pytest.raises(InputError) as info:
        cast_rays(mesh, origins, directions, max_toi)
    assert needle in str(info.value)


def test_bad_mesh_raises_geometry_error():
    with pytest.raises(GeometryError, match="no faces"):
        Mesh(np.zeros((3, 3)), np.zeros((0, 3), dtype=np.int64))
    with pytest.raises(TypeError):
        cast_rays("not a mesh", np.zeros((1, 3)), np.ones((1, 3)), 1.0)
