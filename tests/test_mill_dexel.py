"""The native height field through its Python binding: analytic slot, mesh round trip, errors."""

import numpy as np
import pytest
import trimesh

from cvrepair_rs import InputError, _native

R0 = 30.0


def test_flat_slot_on_a_cylinder_matches_the_analytic_profile() -> None:
    f = _native.Stock(-20.0, 20.0, 3600, 201, R0)
    cutter = _native.Cutter("flat", 3.0, 30.0)
    depth = 1.5
    # A line along +x on top of the stock (phi = pi/2), tool pointing down (-z_P).
    removed = f.cut(np.array([[-30.0, 0.0, R0 - depth]]), np.array([[30.0, 0.0, R0 - depth]]),
                    np.array([[0.0, 0.0, -1.0]]), cutter)
    r = f.radii[:, 100]
    phi = f.phi - np.pi / 2
    inside = (np.cos(phi) > 0) & (np.abs(R0 * np.sin(phi)) <= 3.0)
    expect = np.where(inside, np.minimum((R0 - depth) / np.cos(phi), R0), R0)
    assert np.max(np.abs(r - expect)) < 1e-9
    assert removed == pytest.approx(40.0 * np.sum(0.5 * (R0**2 - r**2)) * f.d_phi, rel=1e-9)
    assert f.volume() == pytest.approx(np.pi * R0**2 * 40.0 - removed, rel=1e-9)


def test_mesh_from_trimesh_cylinder_and_export_round_trip() -> None:
    cyl = trimesh.creation.cylinder(radius=R0, height=60.0, sections=720)
    cyl.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))  # axis -> x
    mesh = _native.Mesh(np.ascontiguousarray(cyl.vertices), np.ascontiguousarray(cyl.faces, dtype=np.int64))
    f = _native.Stock.from_mesh(mesh, -25.0, 25.0, 360, 51, 50.0)
    # A 720-gon inscribed in r = 30: radii between 30 cos(pi/720) and 30.
    assert f.radii.min() >= R0 * np.cos(np.pi / 720) - 1e-9 and f.radii.max() <= R0 + 1e-9
    v, faces = f.to_mesh(2, 5)
    out = trimesh.Trimesh(v, faces, process=False)
    assert out.is_watertight and out.is_winding_consistent and out.volume > 0
    assert out.volume == pytest.approx(f.volume(), rel=1e-3)


def test_bad_input_names_the_problem() -> None:
    with pytest.raises(InputError, match="radius"):
        _native.Cutter("flat", -1.0, 10.0)
    with pytest.raises(InputError, match="cutter kind"):
        _native.Cutter("bullnose", 1.0, 10.0)
    f = _native.Stock(0.0, 10.0, 36, 11, 5.0)
    c = _native.Cutter("ball", 1.0, 10.0)
    with pytest.raises(InputError, match="same N"):
        f.cut(np.zeros((2, 3)), np.zeros((1, 3)), np.zeros((2, 3)), c)
    with pytest.raises(InputError, match="move 0"):
        f.cut(np.zeros((1, 3)), np.ones((1, 3)), np.zeros((1, 3)), c)
    with pytest.raises(InputError, match="not a finite radius"):
        _native.Stock.from_radii(0.0, 1.0, np.full((4, 4), -1.0))
