"""laser_to_frame / transform_points bindings: the CONVENTIONS chain against numpy, errors."""

import numpy as np
import pytest

from cvrepair_rs import InputError
from cvrepair_rs._native import laser_to_frame, transform_points
from cvrepair_rs.frames import Rx, axis_angle, inv, translation


def pose(axis, angle, t):
    return translation(*t) @ axis_angle(np.asarray(axis, float), angle)


@pytest.fixture(scope="module")
def scan():
    rng = np.random.default_rng(11)
    m, p, k = 40, 64, 3
    x = rng.uniform(-30, 30, size=(m, p)).astype(np.float32)
    z = rng.uniform(80, 140, size=(m, p)).astype(np.float32)
    x[rng.random((m, p)) < 0.1] = np.nan
    z[rng.random((m, p)) < 0.1] = np.nan
    x[5] = np.nan  # a wholly invalid profile
    theta = np.linspace(0, 2 * np.pi, m, endpoint=False)
    station = (np.arange(m) % k).astype(np.int32)
    T_table_laser = np.stack([pose([0.1, 1, 0.3], 0.2 * i, [20.0 * i, 3.0, 150.0]) for i in range(k)])
    T_table_stage = pose([0, 0.2, 1], 0.003, [0.0, 0.2, -0.1])
    T_stage_part0 = pose([0, 1, 0.1], 0.01, [0.4, 0.5, -0.2])
    return x, z, theta, station, T_table_laser, T_table_stage, T_stage_part0


def numpy_chain(x, z, theta, station, T_table_laser, T_table_stage, T_stage_part0, frame):
    valid = ~(np.isnan(x) | np.isnan(z))
    rows, cols = np.nonzero(valid)
    p_L = np.stack([x[valid], np.zeros(valid.sum()), z[valid], np.ones(valid.sum())], axis=1).astype(np.float64)
    out = np.empty((len(rows), 3))
    for i, (r, pl) in enumerate(zip(rows, p_L)):
        T = {
            "laser": np.eye(4),
            "table": T_table_laser[station[r]],
            "stage": inv(T_table_stage) @ T_table_laser[station[r]],
            "part": inv(T_stage_part0) @ Rx(-theta[r]) @ inv(T_table_stage) @ T_table_laser[station[r]],
        }[frame]
        out[i] = (T @ pl)[:3]
    return out, rows, cols


@pytest.mark.parametrize("frame", ["laser", "table", "stage", "part"])
def test_chain_matches_numpy(scan, frame):
    points, profile, index, station = laser_to_frame(*scan, frame=frame)
    truth, rows, cols = numpy_chain(*scan, frame)
    assert points.shape == truth.shape and points.dtype == np.float64
    assert profile.dtype == index.dtype == station.dtype == np.int32
    np.testing.assert_allclose(points, truth, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(profile, rows)
    np.testing.assert_array_equal(index, cols)
    np.testing.assert_array_equal(station, scan[3][rows])
    assert 5 not in profile


def test_cylinder_scan_lies_on_the_cylinder():
    """Exact laser points of a 25 mm cylinder (misaligned cell) reconstruct onto it (1e-9 mm)."""
    r = 25.0
    nominal = np.array([[0, 1, 0, 0], [0, 0, 1, 0], [1, 0, 0, 0], [0, 0, 0, 1]], float)  # y_L along x_T
    T_table_laser = (pose([0.2, 0.1, 1], 0.02, [60.0, 1.5, 120.0]) @ nominal)[None]
    T_table_stage = pose([0, 0.3, 1], 0.004, [0, 0.3, -0.2])
    T_stage_part0 = pose([0, 1, 0.2], 0.0105, [0.5, 0.6, -0.3])  # ~0.6 deg tilt, ~0.8 mm offset
    m, p = 90, 200
    theta = np.linspace(0, 2 * np.pi, m, endpoint=False)
    phi = np.linspace(0, 2 * np.pi, p, endpoint=False)
    x = np.empty((m, p))
    z = np.empty((m, p))
    for i in range(m):
        A = inv(T_table_laser[0]) @ T_table_stage @ Rx(theta[i]) @ T_stage_part0
        c, s = r * np.cos(phi), r * np.sin(phi)
        axial = -(A[1, 1] * c + A[1, 2] * s + A[1, 3]) / A[1, 0]  # solve y_L = 0
        pl = A @ np.stack([axial, c, s, np.ones(p)])
        x[i], z[i] = pl[0], pl[2]
    pts, *_ = laser_to_frame(x, z, theta, np.zeros(m, np.int32), T_table_laser, T_table_stage, T_stage_part0, "part")
    radial = np.hypot(pts[:, 1], pts[:, 2])
    assert pts.shape == (m * p, 3)
    assert np.max(np.abs(radial - r)) < 1e-9
    # with the nominal (identity) mounting the eccentricity shows up as a radial error
    pts0, *_ = laser_to_frame(x, z, theta, np.zeros(m, np.int32), T_table_laser, T_table_stage, np.eye(4), "part")
    assert np.max(np.abs(np.hypot(pts0[:, 1], pts0[:, 2]) - r)) > 0.3


def test_transform_points_matches_numpy():
    rng = np.random.default_rng(2)
    T = pose([1, 2, 3], 0.9, [5, -6, 7])
    pts = rng.normal(size=(1000, 3)) * 100
    np.testing.assert_allclose(transform_points(T, pts), pts @ T[:3, :3].T + T[:3, 3], atol=1e-12)
    with pytest.raises(InputError, match="not finite"):
        transform_points(T, np.array([[0.0, np.nan, 1.0]]))
    with pytest.raises(InputError, match="T_a_b"):
        transform_points(np.eye(3), pts)


def _with(scan, **changes):
    names = ["x", "z", "theta", "station", "T_table_laser", "T_table_stage", "T_stage_part0"]
    args = dict(zip(names, scan))
    args.update(changes)
    return args


def test_errors_name_the_argument(scan):
    x, z, theta, station, T_tl, T_ts, T_sp = scan
    bad_station = station.copy()
    bad_station[7] = 3
    bad_pose = T_tl.copy()
    bad_pose[2, 0, 0] = 1.5
    shear = np.eye(4)
    shear[0, 1] = 0.1
    cases = [
        (dict(station=bad_station), "station[7] = 3"),
        (dict(T_table_laser=bad_pose), "T_table_laser[2]"),
        (dict(T_stage_part0=shear), "T_stage_part0"),
        (dict(T_table_stage=np.eye(3)), "T_table_stage"),
        (dict(theta=theta[:-1]), "theta"),
        (dict(theta=np.where(np.arange(len(theta)) == 4, np.nan, theta)), "theta[4]"),
        (dict(z=z[:, :-1]), "shape"),
        (dict(x=np.zeros(x.shape, np.int16)), "x: expected"),
        (dict(z=z.astype(np.float64)), "z (same dtype as x)"),
        (dict(station=station.astype(np.float64)), "station"),
        (dict(x=np.where(np.isnan(x), np.inf, x)), "infinite"),
        (dict(T_table_laser=np.zeros((0, 4, 4))), "no stations"),
    ]
    for change, needle in cases:
        with pytest.raises(InputError) as info:
            laser_to_frame(**_with(scan, **change), frame="part")
        assert needle in str(info.value), (needle, str(info.value))
    with pytest.raises(InputError, match="robot"):
        laser_to_frame(*scan, frame="robot")


def test_int64_station_and_float64_grid_are_accepted(scan):
    x, z, theta, station, *rest = scan
    a = laser_to_frame(x, z, theta, station, *rest)
    b = laser_to_frame(x.astype(np.float64), z.astype(np.float64), theta, station.astype(np.int64), *rest)
    for u, v in zip(a, b):
        np.testing.assert_array_equal(u, v)


def test_keep_mask_drops_points(scan):
    x = scan[0]
    keep = np.ones(x.shape, dtype=bool)
    keep[:, ::3] = False
    points, profile, index, _ = laser_to_frame(*scan, frame="table", keep=keep)
    full = laser_to_frame(*scan, frame="table")
    sel = keep[full[1], full[2]]
    np.testing.assert_array_equal(points, full[0][sel])
    assert np.all(index % 3 != 0)
    with pytest.raises(InputError, match="keep"):
        laser_to_frame(*scan, frame="table", keep=keep[:, 1:])
    with pytest.raises(InputError, match="keep"):
        laser_to_frame(*scan, frame="table", keep=keep.astype(np.uint8))
