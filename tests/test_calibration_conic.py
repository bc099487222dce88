"""Conic fits of the native core against analytic truth: bias on short arcs, the KCR bound,
robustness to spikes, the constrained ellipse and the batched call (CONVENTIONS units: mm, rad)."""

from __future__ import annotations

import numpy as np
import pytest

from cvrepair_rs import _native
from cvrepair_rs.errors import CalibrationError, InputError


def arc(rng, n, arc_deg, r=25.0, c=(0.0, 0.0), sigma=0.0):
    t = np.pi / 2 + np.radians(arc_deg) * (np.linspace(0, 1, n) - 0.5)
    x = c[0] + r * np.cos(t) + rng.normal(0, sigma, n) if sigma else c[0] + r * np.cos(t)
    y = c[1] + r * np.sin(t) + rng.normal(0, sigma, n) if sigma else c[1] + r * np.sin(t)
    return np.ascontiguousarray(x), np.ascontiguousarray(y), t


@pytest.mark.parametrize("method", ["kasa", "pratt", "taubin", "hyper", "geometric"])
def test_exact_circle_is_recovered_by_every_method(method):
    x, y, _ = arc(np.random.default_rng(0), 40, 100.0, r=31.5, c=(4.0, -2.0))
    f = _native.fit_circle(x, y, method)
    assert f["radius"] == pytest.approx(31.5, abs=1e-8)
    np.testing.assert_allclose(f["center"], [4.0, -2.0], atol=1e-8)


def test_sixty_degree_arc_bias_and_kcr_efficiency():
    """On a 60 degree arc at 0.05 mm noise the geometric and Hyper fits are unbiased (<= 0.01 mm)
    and their spread is within 10% of the KCR bound; Kasa is biased short by far more."""
    rng = np.random.default_rng(1)
    trials, n, sigma = 200, 500, 0.05
    err = {m: [] for m in ("kasa", "hyper", "geometric")}
    for _ in range(trials):
        x, y, t = arc(rng, n, 60.0, sigma=sigma)
        for m in err:
            err[m].append(_native.fit_circle(x, y, m)["radius"] - 25.0)
    kcr = _native.circle_kcr_std(t, sigma)[2]
    for m in ("hyper", "geometric"):
        e = np.array(err[m])
        assert abs(e.mean()) <= 0.01 + 3 * e.std() / np.sqrt(trials), m
        assert np.sqrt(np.mean(e ** 2)) / kcr == pytest.approx(1.0, abs=0.12), m
    assert np.mean(err["kasa"]) < -0.05  # the algebraic bias the issue warns about


def test_reported_std_matches_kcr_and_robust_fit_rejects_spikes():
    rng = np.random.default_rng(2)
    x, y, t = arc(rng, 600, 120.0, sigma=0.05)
    f = _native.fit_circle(x, y, "geometric")
    np.testing.assert_allclose(f["std"], _native.circle_kcr_std(t, 0.05), rtol=0.1)
    spikes = np.arange(0, 600, 25)
    y2 = y.copy()
    y2[spikes] += rng.uniform(1.0, 5.0, spikes.size)
    plain = _native.fit_circle(x, y2, "geometric")
    rob = _native.fit_circle(x, y2, "geometric", robust="tukey")
    assert abs(plain["radius"] - 25.0) > 0.05
    assert abs(rob["radius"] - 25.0) < 3 * rob["std"][2] + 0.005
    assert not rob["inliers"][spikes].any()
    assert rob["n_inliers"] >= 600 - spikes.size - 10


def test_constrained_ellipse_measures_a_tilted_section():
    """A laser plane tilted by gamma against a cylinder of radius r cuts an ellipse with
    semi-minor r and semi-major r / cos(gamma); with b fixed the fit finds a on a 140 degree arc."""
    rng = np.random.default_rng(3)
    gamma = np.radians(6.0)
    a_true = 25.0 / np.cos(gamma)
    t = np.pi / 2 + np.radians(140) * (np.linspace(0, 1, 1500) - 0.5)
    x = 25.0 * np.cos(t) + rng.normal(0, 0.02, t.size)
    y = a_true * np.sin(t) + rng.normal(0, 0.02, t.size)
    f = _native.fit_ellipse(x, y, fixed_minor=25.0)
    assert f["semi_minor"] == 25.0
    assert abs(f["semi_major"] - a_true) < 4 * f["std"][2] and f["std"][2] < 0.02
    assert abs(abs(f["angle"]) - np.pi / 2) < 4 * f["std"][4] + 1e-3  # major axis along y
    free = _native.fit_ellipse(np.ascontiguousarray(x), np.ascontiguousarray(y))
    assert free["rms"] == pytest.approx(0.02, rel=0.1)


def test_batched_circles_skip_invalid_points_and_report_bad_rows():
    rng = np.random.default_rng(4)
    M, P = 5, 300
    X = np.full((M, P), np.nan)
    Z = np.full((M, P), np.nan)
    for i in range(M - 1):
        x, y, _ = arc(rng, P, 110.0, c=(i * 0.5, 1.0), sigma=0.01)
        keep = rng.random(P) > 0.3
        X[i, keep], Z[i, keep] = x[keep], y[keep]
    X[M - 1, :3] = [0, 1, 2]
    Z[M - 1, :3] = [0, 1, 0]
    out = _native.fit_circles_batch(X, Z, "geometric")
    assert out["ok"].tolist() == [True] * (M - 1) + [False]
    np.testing.assert_allclose(out["params"][: M - 1, 0], np.arange(M - 1) * 0.5, atol=0.01)
    np.testing.assert_allclose(out["params"][: M - 1, 2], 25.0, atol=0.01)
    assert np.all(np.isfinite(out["params"])) and np.all(out["params"][M - 1] == 0)
    assert out["errors"][0][0] == M - 1 and "valid points" in out["errors"][0][1]
    assert not out["inliers"][np.isnan(X)].any()
    single = _native.fit_circle(np.ascontiguousarray(X[1][np.isfinite(X[1])]), np.ascontiguousarray(Z[1][np.isfinite(Z[1])]))
    assert single["radius"] == pytest.approx(out["params"][1, 2], abs=1e-12)


def test_bad_inputs_raise_named_errors():
    with pytest.raises(InputError, match="method"):
        _native.fit_circle(np.zeros(10), np.zeros(10), "magic")
    with pytest.raises(CalibrationError, match="valid points"):
        _native.fit_circle(np.array([0.0, 1.0]), np.array([0.0, 1.0]))
    with pytest.raises(InputError, match="not finite"):
        _native.fit_circle(np.array([0.0, 1.0, np.nan, 3, 4, 5]), np.arange(6.0))
    with pytest.raises(InputError, match="shape"):
        _native.fit_circles_batch(np.zeros((3, 4)), np.zeros((3, 5)))
    with pytest.raises(CalibrationError):
        _native.fit_circle(np.ones(10), np.ones(10))  # all points coincide
