"""File formats: profile CSV import (sentinels -> NaN), PLY/XYZ/CSV/PCD clouds, meshes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from cvrepair_rs import io
from cvrepair_rs.errors import ArchiveError, InputError


def test_profile_csv_import(tmp_path: Path) -> None:
    path = tmp_path / "export.csv"
    path.write_text(
        "# vendor export\n"
        "profile,x_mm,z_mm,theta_rad,t_s\n"
        "0,-1.0,2.5,0.0,0.0\n"
        "0,0.0,-99999.9999,0.0,0.0\n"
        "0,1.0,2.7,0.0,0.0\n"
        "1,-1.0,2.6,0.1,0.01\n"
        "1,0.0,,0.1,0.01\n"
        "2,-1.0,-32768,0.2,0.02\n"
        "2,0.5,2.9,0.2,0.02\n",
        encoding="utf-8",
    )
    scan = io.read_profile_csv(path, mount="longitudinal")
    assert scan.x.shape == (3, 3)
    np.testing.assert_array_equal(scan.theta, [0.0, 0.1, 0.2])
    np.testing.assert_array_equal(scan.t, [0.0, 0.01, 0.02])
    assert np.isnan(scan.z[0, 1]) and np.isnan(scan.z[1, 1]) and np.isnan(scan.z[2, 0])
    assert np.isnan(scan.x[1, 2]) and np.isnan(scan.x[2, 2])  # padding
    assert scan.z[0, 2] == np.float32(2.7) and scan.x[2, 1] == np.float32(0.5)
    assert scan.mount == "longitudinal" and scan.scanner["line_rate_hz"] == pytest.approx(100.0)
    assert scan.stage["nominal_speed_rad_s"] == pytest.approx(10.0)


def test_profile_csv_round_trip_and_errors(tmp_path: Path) -> None:
    from test_foundation_archive import make_scan

    scan = make_scan()
    io.write_profile_csv(tmp_path / "p.csv", scan)
    back = io.read_profile_csv(tmp_path / "p.csv", mount=scan.mount, T_table_laser_nominal=scan.T_table_laser_nominal)
    np.testing.assert_array_equal(back.x, scan.x)
    np.testing.assert_array_equal(back.z, scan.z)
    np.testing.assert_array_equal(back.theta, scan.theta)
    np.testing.assert_array_equal(back.station, scan.station)
    bad = tmp_path / "bad.csv"
    bad.write_text("profile,x_mm,z_mm,theta_rad,t_s\n0,1,2,0.0,0\n0,1,2,0.5,0\n")
    with pytest.raises(ArchiveError, match=r"line 3, column 'theta_rad'.*one value per profile"):
        io.read_profile_csv(bad, mount="m")
    bad.write_text("profile,x_mm,z_mm\n0,1,2\n")
    with pytest.raises(ArchiveError, match=r"header lacks column\(s\) \['theta_rad', 't_s'\]"):
        io.read_profile_csv(bad, mount="m")
    bad.write_text("profile,x_mm,z_mm,theta_rad,t_s\n0,1,abc,0.0,0\n")
    with pytest.raises(ArchiveError, match=r"line 2, column 'z_mm': 'abc' is not a number"):
        io.read_profile_csv(bad, mount="m")
    bad.write_text("profile,x_mm,z_mm,theta_rad,t_s\n0,-99999,-99999,0.0,0\n")
    with pytest.raises(ArchiveError, match="all 1 points are invalid"):
        io.read_profile_csv(bad, mount="m")


def test_ply_binary_round_trip_with_normals_and_scalars(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    pts = rng.normal(0, 300, (500, 3))
    nrm = rng.normal(size=(500, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    dev = rng.normal(size=500)
    idx = np.arange(500, dtype=np.int32)
    io.write_ply(tmp_path / "c.ply", pts, normals=nrm, scalars={"deviation": dev, "index": idx})
    back = io.read_ply(tmp_path / "c.ply")
    np.testing.assert_array_equal(back["points"], pts)  # double: exact
    np.testing.assert_allclose(back["normals"], nrm, atol=1e-7)
    np.testing.assert_allclose(back["scalars"]["deviation"], dev, rtol=1e-7)
    np.testing.assert_array_equal(back["scalars"]["index"], idx)
    assert (tmp_path / "c.ply").read_bytes().startswith(b"ply\nformat binary_little_endian 1.0\n")
    # an independent reader agrees
    tm = trimesh.load(tmp_path / "c.ply", process=False)
    np.testing.assert_allclose(np.asarray(tm.vertices), pts)
    raw = (tmp_path / "c.ply").read_bytes()
    (tmp_path / "t.ply").write_bytes(raw[: len(raw) - 100])
    with pytest.raises(InputError, match="truncated"):
        io.read_ply(tmp_path / "t.ply")


def test_xyz_csv_pcd_readers(tmp_path: Path) -> None:
    pts = np.array([[1.0, 2.0, 3.0], [4.5, -5.25, 6.125]])
    nrm = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    io.write_xyz(tmp_path / "c.xyz", pts, normals=nrm)
    back = io.read_points(tmp_path / "c.xyz")
    np.testing.assert_allclose(back["points"], pts)
    np.testing.assert_allclose(back["normals"], nrm)
    io.write_csv_cloud(tmp_path / "c.csv", pts, scalars={"deviation": np.array([0.1, -0.2])})
    back = io.read_points(tmp_path / "c.csv")
    np.testing.assert_allclose(back["points"], pts)
    np.testing.assert_allclose(back["scalars"]["deviation"], [0.1, -0.2])
    (tmp_path / "c.pcd").write_text(
        "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\n"
        "WIDTH 2\nHEIGHT 1\nPOINTS 2\nDATA ascii\n1 2 3 10\n4.5 -5.25 6.125 20\n")
    back = io.read_points(tmp_path / "c.pcd")
    np.testing.assert_allclose(back["points"], pts)
    np.testing.assert_allclose(back["scalars"]["intensity"], [10, 20])
    with pytest.raises(InputError, match="unknown point-cloud format"):
        io.read_points(tmp_path / "c.las")


def test_load_mesh_and_stl_writer(tmp_path: Path) -> None:
    box = trimesh.creation.box(extents=(10, 20, 30))
    io.write_stl(tmp_path / "box.stl", box.vertices, box.faces)
    v, f = io.load_mesh(tmp_path / "box.stl")
    loaded = trimesh.Trimesh(v, f)
    assert loaded.volume == pytest.approx(6000.0, rel=1e-6)
    mesh = io.native_mesh(tmp_path / "box.stl")
    assert mesh.num_triangles == 12
    with pytest.raises(InputError, match="not found"):
        io.load_mesh(tmp_path / "none.stl")
    (tmp_path / "junk.stl").write_bytes(b"solid junk\nthis is not an stl\n")
    with pytest.raises(InputError, match="junk.stl"):
        io.load_mesh(tmp_path / "junk.stl")
