"""The whole repair loop on the simulated paper cell, against the simulator's truth: at least
99 % of the defect volume removed, no more than 0.1 mm of excess left anywhere, no gouge deeper
than 0.02 mm; plus the report it writes, checked in a real headless browser."""

import json
import math

import numpy as np
import pytest

from cvrepair_rs import repair_loop as rl
from cvrepair_rs.config import config_from_dict

@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    from cvrepair_rs.demo import run_demo

    out = tmp_path_factory.mktemp("demo")
    # The DEFAULT configuration: what a user runs first must meet the goals.
    return run_demo(out, scene="paper", seed=0, config=config_from_dict({}))


def test_loop_removes_the_defect_without_gouging(demo_run) -> None:
    loop = demo_run.summary["loop"]
    fin = loop["final"]
    assert loop["converged"], loop["reason"]
    assert fin["true_removed_fraction"] >= 0.99, fin
    assert fin["true_max_excess_mm"] <= 0.1, fin
    assert fin["true_max_gouge_mm"] <= 0.02, fin
    # Every iteration is recorded, with what the loop measured beside the truth; the measured
    # residual tracks the true one.
    its = loop["iterations"]
    assert its[0]["iteration"] == 0 and its[0]["true_removed_fraction"] == 0.0
    assert all(it["true_max_gouge_mm"] <= 0.02 for it in its)
    last = its[-1]
    assert last["measured_max_excess_mm"] <= demo_run.summary["tolerance_mm"]
    assert abs(last["measured_max_excess_mm"] - last["true_max_excess_mm"]) < 0.05
    # The loop's allowance for the eye-to-hand rotation error (lifting lead-outs over the
    # finished surface) bounds the true error of the estimate it was given.
    he = demo_run.summary["handeye"]
    assert he["loop_rotation_allowance_deg"] >= he["T_robot_table_error"]["rotation_deg"], he
    assert he["rotation_uncertainty_deg"] > 0


def test_loop_says_whether_its_rescan_confirms_the_removal_goal(demo_run) -> None:
    """The stop follows the measured residual; whether that residual, with two of its standard
    errors, is inside the volume the removal goal allows is said in the result and the reason."""
    loop = demo_run.summary["loop"]
    its = loop["iterations"]
    goal = loop["removal_goal_mm3"]
    assert goal == pytest.approx(0.01 * its[0]["measured_residual_mm3"], rel=1e-9)
    last = its[-1]
    confirmed = last["measured_residual_mm3"] + 2 * last["measured_residual_std_mm3"] <= goal
    assert loop["removal_goal_confirmed"] is confirmed
    assert ("cannot confirm the removal goal" in loop["reason"]) is (not confirmed), loop["reason"]
    # The measured residual is within three of its standard errors of the truth at every
    # iteration after the first cut (the first inspection's lump is steep-sided; the signed
    # distance along the normal reads its flanks a few per cent low).
    for it in its[1:]:
        err = it["measured_residual_mm3"] - it["true_remaining_excess_mm3"]
        assert abs(err) < 3 * it["measured_residual_std_mm3"] + 0.06 * it["true_remaining_excess_mm3"], it


def test_handeye_rotation_uncertainty_takes_the_larger_bound() -> None:
    """The loop's hand-eye allowance: the covariance's 3-std bound when it is the larger, the
    leave-one-out bound (loo_max / RMS lever of the markers) otherwise."""
    from cvrepair_rs.demo import handeye_rotation_uncertainty_deg

    markers = [{"commanded_R_mm": p, "used": True} for p in ([10.0, 0, 0], [-10.0, 0, 0], [0, 10.0, 0], [0, -10.0, 0])]
    loo_bound = math.degrees(0.1 / 10.0)  # 0.573 deg
    assert handeye_rotation_uncertainty_deg({"markers": markers, "loo_max_mm": 0.1}) == pytest.approx(loo_bound)
    he = {"markers": markers, "loo_max_mm": 0.1, "rotation_bound_3std_deg": 0.9}
    assert handeye_rotation_uncertainty_deg(he) == pytest.approx(0.9)
    assert handeye_rotation_uncertainty_deg({**he, "rotation_bound_3std_deg": 0.2}) == pytest.approx(loo_bound)
    assert handeye_rotation_uncertainty_deg({"rotation_bound_3std_deg": 0.2}) == pytest.approx(0.2)
    assert handeye_rotation_uncertainty_deg({}) is None


def test_rotation_allowance_lifts_only_beyond_the_measured_span() -> None:
    x = np.array([10.0, 20.0, 35.0, 50.0, 62.0])
    np.testing.assert_allclose(rl._beyond_span(x, (20.0, 50.0)), [10.0, 0.0, 0.0, 0.0, 12.0])
    np.testing.assert_allclose(rl._beyond_span(x, (-math.inf, math.inf)), 0.0)


def test_summary_holds_the_papers_figures(demo_run) -> None:
    s = json.loads(demo_run.summary_path.read_text())
    pc = s["paper_comparison"]
    assert pc["cut_achieved_width_mm"]["value"] == pytest.approx(5.56, abs=0.06)
    assert pc["cut_achieved_depth_mm"]["value"] == pytest.approx(3.48, abs=0.03)
    truth = s["calibration_truth"]
    assert pc["d_rc_mm"]["value"] == pytest.approx(truth["d_rc_mm"], abs=0.01)
    assert pc["E_s_radius_mm"]["value"] == pytest.approx(truth["radius_mm"], abs=0.02)
    assert pc["deviation_after_mm"]["value"] < 0.25 * pc["deviation_before_mm"]["value"]
    assert s["timings_s"]["total"] > 0 and math.isfinite(s["loop"]["cycle_time_s"])


def test_report_loads_in_a_browser_with_every_figure(demo_run, tmp_path) -> None:
    from cvrepair_rs import report as rep

    if rep.find_chromium() is None:
        pytest.skip("chromium is not installed (Debian: apt-get install -y chromium); browser check skipped")
    seen = rep.browser_check(demo_run.report, screenshot_path=tmp_path / "report.png")
    assert seen["console"] == [], seen["console"]
    assert seen["figures"] >= 10 and seen["figures_loaded"] == seen["figures"]
    for key in ("calibration-fits", "centre-ellipse", "compensation", "defect", "markers", "path", "paper-cut",
                "cut-rescan", "prediction", "loop-residual"):
        assert f'id="fig-{key}"' in seen["dom"], key


def test_undercut_fit_recovers_a_known_model() -> None:
    rng = np.random.default_rng(3)
    A = rng.uniform(0.0, 8.0, 300)
    x = rng.uniform(30.0, 70.0, 300)
    u = 0.12 + 0.001 * (x - 50.0) + 0.05 * A + rng.normal(0.0, 0.01, 300)
    u[:10] += 0.5  # a few wild segments (a spike in the rescan) must not drag the fit
    m = rl.fit_undercut([(a, xx, uu, 20) for a, xx, uu in zip(A, x, u)])
    assert m.c_mm_per_mm2 == pytest.approx(0.05, abs=0.003)
    assert m.predict(0.0, 50.0) == pytest.approx(0.12, abs=0.005)
    assert m.g_per_mm == pytest.approx(0.001, abs=0.0003)


def test_summary_and_report_say_which_figures_are_fitted_and_which_predicted(demo_run) -> None:
    s = json.loads(demo_run.summary_path.read_text())
    prov = s["figure_provenance"]
    assert "paper_comparison.cut_achieved_width_mm" in prov["fitted_to_paper"]
    assert "paper_comparison.cut_achieved_depth_mm" in prov["fitted_to_paper"]
    assert any("validation_cut.predicted" in k for k in prov["predicted"])
    assert s["paper_comparison"]["cut_achieved_width_mm"]["basis"] == "fitted to the paper"
    assert "by construction" in s["paper_cut"]["basis"]
    v = s["validation_cut"]
    assert (v["designed_width_mm"], v["designed_depth_mm"]) != (6.35, 5.0)  # not the fitted cut
    # the model's prediction against the simulator's cut, both well away from the command
    assert abs(v["simulated_width_mm"] - v["predicted_width_mm"]) < 0.05
    assert abs(v["simulated_depth_mm"] - v["predicted_depth_mm"]) < 0.02
    assert v["designed_depth_mm"] - v["simulated_depth_mm"] > 0.3
    assert v["paper_cut_predicted_width_mm"] == pytest.approx(5.56, abs=2e-3)
    # the loop's grid came from the CAD and the inspection
    geo = s["loop_geometry"]
    excess = max(d["max_height_mm"] for d in s["defects"] if d["kind"] == "excess")
    assert geo["radius_mm"] == pytest.approx(25.0, abs=1e-3)
    assert geo["r_max_mm"] == pytest.approx(geo["radius_mm"] + excess + 1.0, abs=1e-9)
    html = demo_run.report.read_text()
    assert "reproduces the paper by" in html and "construction" in html
    assert "The milling model on a cut it was not fitted to" in html
