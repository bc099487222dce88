"""Compliance model (force, deflection, equilibrium) and the simulated robot's cut against
analytic values and the paper's one-line cut."""

import math

import numpy as np
import pytest

from cvrepair_rs import InputError, _native
from cvrepair_rs import mill
from cvrepair_rs.frames import translation


def test_mean_chip_thickness_and_kienzle_pressure_are_analytic() -> None:
    fz, r = 0.1, 6.35
    # Half immersion (a_e = R): phi_e = pi/2, h_m = f_z / (pi/2); full slot: phi_e = pi, same.
    assert mill.mean_chip_thickness(r, r, fz) == pytest.approx(2 * fz / math.pi, rel=1e-12)
    assert mill.mean_chip_thickness(2 * r, r, fz) == pytest.approx(2 * fz / math.pi, rel=1e-12)
    # Small engagement: h_m ~ f_z sqrt(a_e / D) (classic approximation), within 5% at a_e = D/100.
    assert mill.mean_chip_thickness(0.127, r, fz) == pytest.approx(fz * math.sqrt(0.01), rel=0.05)
    assert mill.specific_cutting_pressure(1.0, 400.0, 0.25) == 400.0
    assert mill.specific_cutting_pressure(0.0625, 400.0, 0.25) == pytest.approx(800.0)


def test_force_scales_as_the_chip_section_and_the_kienzle_law() -> None:
    p = mill.MillParams()
    f1 = mill.tangential_force(1.0, 3.0, 6.35, p)
    assert mill.tangential_force(2.5, 3.0, 6.35, p) == pytest.approx(2.5 * f1, rel=1e-12)
    # F ~ f_z^(1 - m_c) at fixed engagement (h_m ~ f_z).
    f2 = mill.tangential_force(1.0, 3.0, 6.35, p, feed_per_tooth_mm=0.2)
    assert f2 / f1 == pytest.approx(2.0 ** (1 - p.mc), rel=1e-9)
    # Explicit formula at half immersion.
    h = 2 * p.feed_per_tooth_mm / math.pi
    expect = p.kc11_n_mm2 * h ** -p.mc * 1.0 * 6.35 * p.feed_per_tooth_mm * p.flutes / (math.pi * 12.7)
    assert mill.tangential_force(1.0, 6.35, 6.35, p) == pytest.approx(expect, rel=1e-12)


def test_equilibrium_balances_force_and_stiffness() -> None:
    p = mill.MillParams(stiffness_axial_n_mm=40.0, stiffness_lateral_n_mm=60.0)
    eq = mill.solve_equilibrium(2.0, 5.0, 1.0, 6.35, p)
    f = mill.tangential_force(eq.a_p_mm, eq.a_e_mm, 6.35, p)
    assert eq.force_tangential_n == pytest.approx(f, rel=1e-9)
    assert eq.deflection_axial_mm == pytest.approx(p.axial_force_ratio * f / 40.0, rel=1e-9)
    assert eq.deflection_lateral_mm == pytest.approx(p.lateral_force_ratio * f / 60.0, rel=1e-9)
    assert eq.a_p_mm + eq.deflection_axial_mm == pytest.approx(2.0, abs=1e-12)
    # A centred chip has no lateral deflection; a rigid robot none at all.
    assert mill.solve_equilibrium(2.0, 5.0, 0.0, 6.35, p).deflection_lateral_mm == pytest.approx(0.0, abs=1e-12)
    rigid = mill.solve_equilibrium(2.0, 5.0, 1.0, 6.35, mill.MillParams(compliance=False))
    assert (rigid.a_p_mm, rigid.a_e_mm, rigid.deflection_axial_mm) == (2.0, 5.0, 0.0)
    # Stiffer robot, smaller deflection.
    stiff = mill.solve_equilibrium(2.0, 5.0, 1.0, 6.35, mill.MillParams(stiffness_axial_n_mm=400.0, stiffness_lateral_n_mm=600.0))
    assert stiff.deflection_axial_mm < eq.deflection_axial_mm / 5


def test_defaults_reproduce_the_papers_one_line_cut() -> None:
    cut = mill.paper_one_line_cut(resolution_mm=0.1)
    assert (cut.designed_width_mm, cut.designed_depth_mm) == (6.35, 5.0)
    assert cut.achieved_width_mm == pytest.approx(5.56, abs=0.05)
    assert cut.achieved_depth_mm == pytest.approx(3.48, abs=0.03)
    rigid = mill.paper_one_line_cut(mill.MillParams(compliance=False), resolution_mm=0.1)
    assert rigid.achieved_width_mm == pytest.approx(6.35, abs=0.05)
    assert rigid.achieved_depth_mm == pytest.approx(5.0, abs=0.01)


def _slot_depth(truth: mill.MachineTruth, params: mill.MillParams, depth: float) -> float:
    r0 = 30.0
    stock = _native.Stock(-30.0, 30.0, 3600, 121, r0)
    pts = np.array([[-20.0, 0.0, r0 - depth], [20.0, 0.0, r0 - depth]])
    axes = np.array([[0.0, 0.0, -1.0]] * 2)
    mill.execute([mill.RobotPass(pts, axes, 0.0)], stock, _native.Cutter("flat", 3.0, 30.0), truth, params)
    return r0 - float(stock.radii[:, 60].min())


def test_the_robot_moves_through_the_true_transform() -> None:
    rigid = mill.MillParams(compliance=False)
    exact = mill.MachineTruth(np.eye(4), np.eye(4), np.eye(4))
    assert _slot_depth(exact, rigid, 1.0) == pytest.approx(1.0, abs=1e-9)
    # The true robot base sits 0.2 mm higher (+z_R = +z_P here) than the plan believed: a
    # point commanded in R is really 0.2 mm lower on the part, so the slot is 0.2 mm deeper.
    off = mill.MachineTruth(translation(0.0, 0.0, 0.2), np.eye(4), np.eye(4))
    assert _slot_depth(off, rigid, 1.0) == pytest.approx(1.2, abs=1e-9)
    # Compliance: under-cut, by the equilibrium deflection.
    compliant = _slot_depth(exact, mill.MillParams(), 1.0)
    assert 0.5 < compliant < 0.99


def test_bad_passes_are_refused() -> None:
    stock = _native.Stock(-30.0, 30.0, 36, 11, 30.0)
    c = _native.Cutter("flat", 3.0, 30.0)
    truth = mill.MachineTruth(np.eye(4), np.eye(4), np.eye(4))
    with pytest.raises(InputError, match="pass 0: points_R"):
        mill.execute([mill.RobotPass(np.zeros((1, 3)), np.zeros((1, 3)), 0.0)], stock, c, truth)
    with pytest.raises(InputError, match="differ in length"):
        mill.execute([mill.RobotPass(np.zeros((3, 3)), np.ones((2, 3)), 0.0)], stock, c, truth)
    with pytest.raises(InputError, match="zero length"):
        mill.execute([mill.RobotPass(np.zeros((2, 3)), np.zeros((2, 3)), 0.0)], stock, c, truth)


def test_the_model_predicts_cuts_it_was_not_fitted_to() -> None:
    """The stiffness is derived from the paper's cut, so reproducing that cut proves nothing
    about other cuts. On cuts of other widths and depths, the closed-form prediction of the
    compliance model (no simulation) must match the simulator's cut measured on the stock,
    and both must differ clearly from the commanded cut (the deflection is what is tested)."""
    p = mill.MillParams()
    paper = mill.predict_edge_cut(mill.PAPER_DESIGNED_WIDTH_MM, mill.PAPER_DESIGNED_DEPTH_MM, p)
    # fitted: the prediction returns the paper's achieved cut (the stiffness was derived there)
    assert paper.a_e_mm == pytest.approx(mill.PAPER_ACHIEVED_WIDTH_MM, abs=2e-3)
    assert paper.a_p_mm == pytest.approx(mill.PAPER_ACHIEVED_DEPTH_MM, abs=2e-3)
    for width, depth in ((mill.VALIDATION_CUT_WIDTH_MM, mill.VALIDATION_CUT_DEPTH_MM), (2.0, 4.0)):
        predicted = mill.predict_edge_cut(width, depth, p)
        simulated = mill.one_line_cut(width, depth, p, resolution_mm=0.1)
        assert width - predicted.a_e_mm > 0.15 and depth - predicted.a_p_mm > 0.35  # deflected
        # one ray pitch (0.1 mm) resolves the width; the depth is continuous along the ray
        assert simulated.achieved_width_mm == pytest.approx(predicted.a_e_mm, abs=0.05), (width, depth)
        assert simulated.achieved_depth_mm == pytest.approx(predicted.a_p_mm, abs=0.02), (width, depth)
        assert simulated.force_n == pytest.approx(predicted.force_tangential_n, rel=0.03)
    # a rigid robot cuts what it is told, in the prediction and in the simulation
    rigid = mill.MillParams(compliance=False)
    r = mill.predict_edge_cut(3.0, 2.0, rigid)
    assert (r.a_e_mm, r.a_p_mm) == (3.0, 2.0)
    sim_rigid = mill.one_line_cut(3.0, 2.0, rigid, resolution_mm=0.1)
    assert sim_rigid.achieved_depth_mm == pytest.approx(2.0, abs=0.01)
    assert sim_rigid.achieved_width_mm == pytest.approx(3.0, abs=0.1)
    # a stiffer robot: the prediction follows the simulator there too (not only at defaults)
    stiff = mill.MillParams(stiffness_axial_n_mm=80.0, stiffness_lateral_n_mm=90.0)
    ps, ss = mill.predict_edge_cut(3.0, 2.0, stiff), mill.one_line_cut(3.0, 2.0, stiff, resolution_mm=0.1)
    assert ss.achieved_depth_mm == pytest.approx(ps.a_p_mm, abs=0.02)
    assert ss.achieved_width_mm == pytest.approx(ps.a_e_mm, abs=0.05)
    with pytest.raises(InputError, match="designed width"):
        mill.predict_edge_cut(0.0, 2.0, p)
