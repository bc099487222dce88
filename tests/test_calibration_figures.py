"""The calibration figures show what they are said to show: the scanned profiles with their
fitted circles, the profile centres with the ellipse E_i, and the radial-deviation maps before
and after compensation (binned means equal to numpy's histogram2d, one colour scale for all)."""

from __future__ import annotations

import numpy as np
import pytest

from cvrepair_rs.archive import read_scan
from cvrepair_rs.calibrate import calibrate
from cvrepair_rs.calibration_figures import (MAP_BINS, MAP_RANGE_MM, PROFILES_SHOWN, _deviation_map, centres_figure,
                                             compensation_figure, profiles_figure)
from cvrepair_rs.figures import agg_figure


@pytest.fixture(scope="module")
def calibrated(simulated):
    d = simulated("calibration", preset="paper", seed=0)
    scans = [read_scan(d / "calib_cross_section.h5"), read_scan(d / "calib_longitudinal.h5")]
    return scans, calibrate(scans)


def test_deviation_map_is_the_mean_per_bin_of_histogram2d() -> None:
    rng = np.random.default_rng(3)
    x = rng.uniform(20.0, 80.0, 50_000)
    ang = rng.uniform(-180.0, 180.0, 50_000)
    ang[:50] = 180.0  # the right edge belongs to the last bin, as in histogram2d
    x[50:60] = x.max()
    ang[60:90] = np.linspace(-180.0, 180.0, MAP_BINS[1] + 1)[[1, 7, 90]].repeat(10)  # on inner edges
    dev = 0.3 * np.sin(np.radians(ang)) + rng.normal(0.0, 0.02, x.size)
    ax = agg_figure().add_subplot()
    mesh = _deviation_map(ax, x, ang, dev)
    x_edges = np.linspace(x.min(), x.max() + 1e-9, MAP_BINS[0] + 1)
    a_edges = np.linspace(-180.0, 180.0, MAP_BINS[1] + 1)
    total, _, _ = np.histogram2d(x, ang, bins=(x_edges, a_edges), weights=dev)
    count, _, _ = np.histogram2d(x, ang, bins=(x_edges, a_edges))
    with np.errstate(invalid="ignore", divide="ignore"):
        want = np.where(count > 0, total / np.maximum(count, 1), np.nan).T
    got = np.ma.filled(mesh.get_array(), np.nan).reshape(want.shape)
    assert np.array_equal(np.isnan(got), np.isnan(want))
    np.testing.assert_allclose(got[~np.isnan(got)], want[~np.isnan(want)], rtol=0, atol=1e-12)
    assert mesh.get_clim() == (-MAP_RANGE_MM, MAP_RANGE_MM)


def test_profiles_figure_shows_scanned_points_and_their_circles(calibrated) -> None:
    scans, cal = calibrated
    xs = scans[0]
    fig = profiles_figure(xs, cal)
    axes = fig.get_axes()
    assert len(axes) == len(cal["stations"]) == xs.T_table_laser_nominal.shape[0]
    for ax, st in zip(axes, cal["stations"]):
        lines = ax.get_lines()
        points, circles = lines[0::2], lines[1::2]
        assert len(points) == len(circles) == min(PROFILES_SHOWN, st["n_profiles"])
        rows = set(np.asarray(st["profile_index"]).tolist())
        for pts, circ in zip(points, circles):
            px, pz = pts.get_xdata(), pts.get_ydata()
            fin = np.isfinite(px) & np.isfinite(pz)
            # every drawn point is a point of one usable profile of this station
            row = next(r for r in rows if np.isin(px[fin], xs.x[r]).all() and np.isin(pz[fin], xs.z[r]).all())
            i = st["profile_index"].index(row)
            cx, cz = circ.get_xdata(), circ.get_ydata()
            np.testing.assert_allclose(np.hypot(cx - st["centre_L_mm"][i][0], cz - st["centre_L_mm"][i][1]),
                                       st["radius_mm"][i], atol=1e-9)
            # the scanned points lie on the circle drawn with them, to the profile's fit residual
            # (the median |residual| of Gaussian noise is 0.67 of its RMS)
            r = np.hypot(px[fin] - st["centre_L_mm"][i][0], pz[fin] - st["centre_L_mm"][i][1])
            assert np.median(np.abs(r - st["radius_mm"][i])) < 1.2 * st["rms_mm"][i]
            assert fin.sum() >= 20
        assert f"r = {st['radius_mean_mm']:.3f} mm" in ax.get_title()


def test_centres_figure_shows_every_profile_centre_and_e_i(calibrated) -> None:
    _, cal = calibrated
    fig = centres_figure(cal)
    axes = fig.get_axes()
    assert len(axes) == len(cal["stations"])
    for k, (ax, st) in enumerate(zip(axes, cal["stations"])):
        centres, ellipse = ax.get_lines()[:2]
        np.testing.assert_array_equal(np.column_stack([centres.get_xdata(), centres.get_ydata()]),
                                      np.asarray(st["centre_L_mm"]))
        ei = cal["methods"]["paper"]["per_station"][k]["E_i"]
        ex, ez = ellipse.get_xdata(), ellipse.get_ydata()
        c = np.asarray(ei["center_L_mm"])
        rad = np.hypot(ex - c[0], ez - c[1])
        assert rad.max() == pytest.approx(ei["semi_major_mm"], abs=1e-6)
        assert rad.min() == pytest.approx(ei["semi_minor_mm"], abs=1e-6)
        assert f"{cal['eccentricity_mm'][k]:.4f} mm" in ax.get_title()


def test_compensation_figure_maps_each_scan_before_and_after(calibrated) -> None:
    scans, cal = calibrated
    fig = compensation_figure(scans, cal)
    axes = fig.get_axes()
    maps, bars = axes[:-1], axes[-1:]
    assert len(maps) == 2 * len(scans) and len(bars) == 1
    assert bars[0].get_ylim() == pytest.approx((-MAP_RANGE_MM, MAP_RANGE_MM))
    for i, sc in enumerate(scans):
        comp = cal["compensation"][sc.mount]
        before, after = (np.ma.filled(ax.collections[0].get_array(), np.nan) for ax in maps[2 * i:2 * i + 2])
        # the maps hold the mean deviation per bin: their spread is the systematic deviation
        # the calibration reports for that scan, large before and gone after
        rms_b, rms_a = (float(np.sqrt(np.nanmean(m ** 2))) for m in (before, after))
        assert rms_b > 0.5 * comp["before"]["systematic_rms_mm"] > 0.05, (sc.mount, rms_b, comp)
        assert rms_a < 0.2 * rms_b, (sc.mount, rms_a, rms_b)
        assert f"{comp['before']['systematic_rms_mm']:.3f} mm" in maps[2 * i].get_title()
        assert f"{comp['after']['systematic_rms_mm']:.3f} mm" in maps[2 * i + 1].get_title()
        assert maps[2 * i].get_xlabel() == "x_P (mm)" and maps[2 * i].get_ylabel() == "angle about x_P (deg)"
