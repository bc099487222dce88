"""The paper's Eqs. (1)-(10), as corrected in docs/calibration.md, recover the misalignment of an
exactly constructed hyperboloid geometry (laser plane z = 0, rotation axis through the origin in
the xz-plane), and the corrected forms differ from the printed ones where the doc says."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cvrepair_rs.calibrate import solve_paper_equations
from cvrepair_rs.frames import axis_angle


def _geometry(x_ra: float, tilt_deg: float, offset: np.ndarray):
    u_ra = np.array([x_ra, 0.0, math.sqrt(1 - x_ra ** 2)])
    # Centre line at theta = 0: through `offset`, tilted from the axis by tilt_deg about y.
    v0 = axis_angle(np.array([0.3, 1.0, 0.2]), math.radians(tilt_deg))[:3, :3] @ u_ra
    theta = np.linspace(0, 2 * np.pi, 200001)[:, None]

    def rot(q):  # Rodrigues, vectorised over theta
        return np.cos(theta) * q + (1 - np.cos(theta)) * (q @ u_ra) * u_ra + np.sin(theta) * np.cross(u_ra, q)

    p, v = rot(offset), rot(v0)
    t = -p[:, 2] / v[:, 2]
    return u_ra, v0, theta[:, 0], p + t[:, None] * v, v


@pytest.mark.parametrize("x_ra,tilt_deg", [(0.25, 6.0), (0.15, 3.0)])
def test_corrected_equations_recover_axis_tilt_and_misalignment(x_ra, tilt_deg):
    offset = np.array([0.0, 0.8, 0.0])
    u_ra, v0, theta, c, v = _geometry(x_ra, tilt_deg, offset)
    iA, iB = int(np.argmax(c[:, 0])), int(np.argmin(c[:, 0]))
    assert abs(c[iA, 1]) < 1e-3 and abs(c[iB, 1]) < 1e-3  # the major axis lies on x (symmetry)
    l_ab = c[iA, 0] - c[iB, 0]
    beta = lambda i: math.asin(abs(v[i, 2]) / np.linalg.norm(v[i]))  # noqa: E731
    psi = float(np.mod(theta[iB] - theta[iA], 2 * np.pi))
    # The truth is a root; the system is even in x_ra and nearly degenerate (two equations almost
    # dependent at psi ~ pi), so a start far from it may land on another root (documented).
    from cvrepair_rs.calibrate import _eq_residual
    assert np.abs(_eq_residual(c[iA, 0], x_ra, l_ab, psi, math.sin(beta(iA)), math.sin(beta(iB)))).max() < 1e-5
    assert np.abs(_eq_residual(c[iA, 0], -x_ra, l_ab, psi, math.sin(beta(iA)), math.sin(beta(iB)))).max() < 1e-5
    sol = solve_paper_equations(l_ab, psi, beta(iA), beta(iB), x_ra0=0.8 * x_ra)
    assert sol["converged"]
    assert sol["x_A_mm"] == pytest.approx(c[iA, 0], abs=2e-3)
    assert sol["x_ra"] == pytest.approx(x_ra, abs=2e-3)
    # alpha_rc and the (normalised) skew-line distance of Eq. (1), from the construction:
    cr = np.cross(v0, u_ra)
    alpha = math.degrees(math.asin(np.linalg.norm(cr) / np.linalg.norm(v0)))
    d_true = abs(cr @ offset) / np.linalg.norm(cr)
    assert sol["alpha_rc_deg"] == pytest.approx(alpha, abs=0.05)
    assert sol["d_rc_mm"] == pytest.approx(d_true, abs=0.01)


def test_printed_equation_6_differs_from_rodrigues():
    """Printed Eq. (6) gives z_A' = (1 - cos psi) sqrt(1 - x_ra^2) and y_A' with sin(-psi); the
    Rodrigues rotation of Eq. (4) gives x_A x_ra (1 - cos psi) sqrt(1 - x_ra^2) and +sin(psi)."""
    x_a, s, psi = 0.7, 0.2, 2.5
    u = np.array([s, 0.0, math.sqrt(1 - s * s)])
    rod = axis_angle(u, psi)[:3, :3] @ np.array([x_a, 0.0, 0.0])
    corrected = np.array([x_a * (math.cos(psi) * (1 - s * s) + s * s), x_a * math.sin(psi) * math.sqrt(1 - s * s),
                          x_a * s * (1 - math.cos(psi)) * math.sqrt(1 - s * s)])
    printed = np.array([x_a * (math.cos(psi) * (1 - s * s) + s * s), x_a * math.sin(-psi) * math.sqrt(1 - s * s),
                        (1 - math.cos(psi)) * math.sqrt(1 - s * s)])
    np.testing.assert_allclose(rod, corrected, atol=1e-12)
    assert np.abs(rod - printed).max() > 0.1


def test_unsolvable_input_gives_finite_numbers_not_nan():
    sol = solve_paper_equations(1.2, math.pi, math.pi / 2, math.pi / 2)
    assert all(math.isfinite(sol[k]) for k in ("x_A_mm", "x_ra", "alpha_rc_deg", "d_rc_mm"))


def test_compensation_summary_is_the_rms_of_per_profile_medians() -> None:
    """Against np.median per profile, with points out of profile order and an empty profile."""
    from cvrepair_rs.calibrate import compensation_summary

    rng = np.random.default_rng(3)
    profile = rng.integers(0, 40, 4000)
    profile[profile == 5] = 6
    dev = rng.normal(0.0, 0.02, 4000) + 0.01 * np.sin(profile)
    med = np.array([np.median(dev[profile == k]) for k in range(40) if np.any(profile == k)])
    s = compensation_summary(dev, profile, 40)
    assert s["systematic_rms_mm"] == pytest.approx(np.sqrt(np.mean(med**2)), rel=1e-12)
    assert s["max_abs_profile_median_mm"] == pytest.approx(np.abs(med).max(), rel=1e-12)
