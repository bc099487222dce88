"""Eye-to-hand calibration on the simulated marker part against the simulator's true
``T_robot_table``; robust rejection of a bad marker; bad marker files."""

from __future__ import annotations

import numpy as np
import pytest

from cvrepair_rs.archive import read_scan
from cvrepair_rs.errors import CalibrationError, InputError
from cvrepair_rs.frames import inv, rotation_angle_deg
from cvrepair_rs.handeye import HandEyeParams, handeye, read_markers_csv, robust_rigid_fit, umeyama, weighted_rigid
from cvrepair_rs.frames import Rx, Rz, translation

# Defaults: the detector works on the default simulated cell without being told the drill size
# or the simulator's wall geometry (docs/planning.md).
PARAMS = HandEyeParams()


def _truth_calibration(scan) -> dict:
    tr = scan.truth
    return {"T_table_stage": tr["T_table_stage"], "mounts": {scan.mount: {"T_table_laser": tr["T_table_laser"]}}}


def _errors(result: dict, truth: np.ndarray) -> tuple[float, float]:
    T = np.asarray(result["T_robot_table"])
    return float(np.linalg.norm(T[:3, 3] - truth[:3, 3])), rotation_angle_deg(inv(truth) @ T)


def _centre_errors(result: dict, scan) -> np.ndarray:
    """(n, 2) axial and tangential (along +theta) error of every accepted hole centre against the
    simulator's true centre, mm, in the part-fixed frame S0."""
    tr = scan.truth
    T_sp = tr["T_stage_part0"]
    c_S0 = tr["marker_centres_P"] @ T_sp[:3, :3].T + T_sp[:3, 3]
    ax = T_sp[:3, 0]
    out = []
    for h in result["holes"]:
        if h["status"] != "ok":
            continue
        c = np.asarray(h["centre_S0"])
        j = int(np.argmin(np.linalg.norm(c_S0 - c, axis=1)))
        radial = c_S0[j] - T_sp[:3, 3]
        radial -= (radial @ ax) * ax
        tangential = np.cross(ax, radial / np.linalg.norm(radial))
        out.append(((c - c_S0[j]) @ ax, (c - c_S0[j]) @ tangential))
    return np.array(out)


def _detection_only_rotation_deg(result: dict, scan) -> float:
    """Rotation error of T_robot_table fitted to the detected centres against the holes' TRUE
    robot positions (no drilling error): what the detection alone costs."""
    tr = scan.truth
    used = [m for m in result["markers"] if m["used"]]
    c_T = np.array([m["detected_centre_T_mm"] for m in used])
    T_true = tr["T_robot_table"]
    c_R = tr["marker_centres_T"][[m["marker_id"] for m in used]] @ T_true[:3, :3].T + T_true[:3, 3]
    return rotation_angle_deg(inv(T_true) @ umeyama(c_T, c_R))


def _drill_floor_deg(scan) -> float:
    """Rotation error with perfect detection: the true centres against the commanded (drilling
    error 0.02 mm per axis) positions. No detector can beat it."""
    tr = scan.truth
    return rotation_angle_deg(inv(tr["T_robot_table"]) @ umeyama(tr["marker_centres_T"], tr["marker_commanded_R"]))


@pytest.fixture(scope="module")
def paper(simulated):
    folder = simulated("markers")
    scan = read_scan(folder / "markers.h5", load_truth=True)
    return folder, scan, handeye(scan, folder / "markers.csv", _truth_calibration(scan), params=PARAMS)


def test_paper_cell_meets_every_goal(paper) -> None:
    folder, scan, res = paper
    dt, dr = _errors(res, scan.truth["T_robot_table"])
    assert res["rms_residual_mm"] <= 0.5 and res["max_residual_mm"] <= 0.5
    assert dt <= 0.3, dt
    assert dr <= 0.05, dr  # measured 0.048 deg (seed 0; drilling floor 0.013)
    assert res["n_markers_used"] == 16
    used = [m for m in res["markers"] if m["used"]]
    assert all(m["loo_error_mm"] is not None and m["loo_error_mm"] < 0.6 for m in used)
    assert res["loo_rms_mm"] >= res["rms_residual_mm"]  # predicting a left-out marker is harder
    # Detected centres against the true hole centres in the table frame at the drilling angles.
    truth_T = scan.truth["marker_centres_T"]
    err = [np.linalg.norm(np.asarray(m["detected_centre_T_mm"]) - truth_T[m["marker_id"]]) for m in used]
    assert np.median(err) < 0.1 and max(err) < 0.25, err
    # Every rejected cavity says why.
    assert all(h["reason"] for h in res["holes"] if h["status"] != "ok")


def test_the_triangulation_shadow_no_longer_biases_the_centres(simulated, paper) -> None:
    """The camera sits off the laser plane, so one tangential side of every hole floor is
    hidden. Ignoring the rays that returned nothing there shifts every centre the same way along
    the arc (a rotation about the stage axis that no rigid fit can remove). With the shadow
    labels the tangential error pooled over the 256 holes of seeds 0-15 is +0.0003 mm (its
    standard error 0.003 mm; one seed's mean of 16 holes scatters by 0.011 mm)."""
    folder, scan, res = paper
    # The biased labels' larger residuals (reduced chi-square) lift the rotation std to 0.060 deg:
    # refused by default, so the diagnostic run widens the tolerance.
    with pytest.raises(CalibrationError, match="rotation is not determined.*0.05 deg"):
        handeye(scan, folder / "markers.csv", _truth_calibration(scan), params=HandEyeParams(shadow_labels=False))
    biased = _centre_errors(handeye(scan, folder / "markers.csv", _truth_calibration(scan),
                                    params=HandEyeParams(shadow_labels=False, max_rotation_std_deg=1.0)), scan)
    assert biased[:, 1].mean() >= 0.04, biased[:, 1].mean()  # measured +0.056 mm without the shadow labels
    e = _centre_errors(res, scan)
    assert abs(e[:, 1].mean()) <= 0.03, e[:, 1].mean()  # measured +0.020 mm (seed 0)
    assert abs(e[:, 0].mean()) <= 0.02 and np.abs(e).max() <= 0.15
    pooled = np.concatenate([_centre_errors(r, s) for s, r in (_paper_seed(simulated, k) for k in range(16))])
    assert len(pooled) == 256 and abs(pooled[:, 1].mean()) <= 0.008, pooled[:, 1].mean()


_SEED_RESULTS: dict[int, tuple] = {}


def _paper_seed(simulated, seed: int):
    """(scan, handeye result) of the paper cell at ``seed``, computed once per session."""
    if seed not in _SEED_RESULTS:
        folder = simulated("markers", seed=seed)
        scan = read_scan(folder / "markers.h5", load_truth=True)
        _SEED_RESULTS[seed] = scan, handeye(scan, folder / "markers.csv", _truth_calibration(scan), params=PARAMS)
    return _SEED_RESULTS[seed]


@pytest.mark.parametrize("seed", list(range(1, 16)))
def test_paper_cell_over_seeds(simulated, seed) -> None:
    """Other seeds (noise, dropouts, artefacts, stage jitter, drilling error): every hole is
    found, none is far off, and the rotation is within 0.03 deg of what the drilling error
    alone allows (docs/planning.md)."""
    scan, res = _paper_seed(simulated, seed)
    dt, dr = _errors(res, scan.truth["T_robot_table"])
    assert res["rms_residual_mm"] <= 0.5 and dt <= 0.3, (res["rms_residual_mm"], dt)  # measured <= 0.088 / 0.038 mm
    # Every one of the 16 holes is detected and used: before the rough rim circle was checked
    # against the cavity's centroid, seeds 0, 5, 13 and 14 lost one or two as "occluded".
    assert sum(h["status"] == "ok" for h in res["holes"]) == 16 and res["n_markers_used"] == 16
    assert abs(_centre_errors(res, scan)[:, 1].mean()) <= 0.015
    assert np.abs(_centre_errors(res, scan)).max() <= 0.2  # no hole far off (seed 12 had one at 0.43 mm before relabelling)
    det = _detection_only_rotation_deg(res, scan)
    assert det <= 0.06, det  # measured 0.016-0.052 deg (equal weights; the centres scatter ~0.045 mm each at 1 mm pitch)
    assert dr <= _drill_floor_deg(scan) + 0.03, (dr, _drill_floor_deg(scan))


def test_paper_cell_rotation_goal_over_seeds(simulated) -> None:
    """The 0.05 deg goal over seeds 0-15: measured 0.014-0.060 deg, median 0.027, 15 of 16
    within 0.05 (seed 5, 0.060, has a drilling-error floor of 0.038 deg by itself)."""
    dr = np.array([_errors(r, s.truth["T_robot_table"])[1] for s, r in (_paper_seed(simulated, k) for k in range(16))])
    assert np.sum(dr <= 0.05) >= 15, dr
    assert np.median(dr) <= 0.03, dr


def test_weighted_rigid_fit_uses_the_covariances() -> None:
    """Residuals with anisotropic covariance: the generalised least-squares fit beats Umeyama's
    equal weights, and with isotropic equal covariances it is Umeyama."""
    rng = np.random.default_rng(5)
    T = translation(600, -100, -300) @ Rz(1.6) @ Rx(0.01)
    src = rng.uniform(-50, 50, (16, 3))
    # each point precise along its own direction n_i (0.005 mm) and poor across it (0.1 mm)
    errs_w, errs_u = [], []
    for _ in range(20):
        cov = []
        dst = src @ T[:3, :3].T + T[:3, 3]
        for i in range(len(src)):
            n = rng.normal(size=3)
            n /= np.linalg.norm(n)
            C = 0.1**2 * (np.eye(3) - np.outer(n, n)) + 0.005**2 * np.outer(n, n)
            dst[i] += rng.multivariate_normal(np.zeros(3), C)
            cov.append(C)
        fw = robust_rigid_fit(src, dst, cov=np.stack(cov))
        errs_w.append(rotation_angle_deg(inv(T) @ fw["T"]))
        errs_u.append(rotation_angle_deg(inv(T) @ umeyama(src, dst)))
    assert np.median(errs_w) < 0.6 * np.median(errs_u), (np.median(errs_w), np.median(errs_u))
    iso = np.broadcast_to(np.eye(3), (len(src), 3, 3))
    assert np.allclose(weighted_rigid(src, dst, iso), umeyama(src, dst), atol=1e-9)


def test_industrial_scanner_meets_every_goal(simulated) -> None:
    folder = simulated("markers", preset="industrial", quick=True)
    scan = read_scan(folder / "markers.h5", load_truth=True)
    res = handeye(scan, folder / "markers.csv", _truth_calibration(scan), params=PARAMS)
    dt, dr = _errors(res, scan.truth["T_robot_table"])
    assert res["rms_residual_mm"] <= 0.1 and dt <= 0.1 and dr <= 0.05, (res["rms_residual_mm"], dt, dr)


def test_a_mis_commanded_marker_is_rejected(paper, tmp_path) -> None:
    folder, scan, _ = paper
    text = (folder / "markers.csv").read_text().splitlines()
    cols = text[3].split(",")
    cols[1] = f"{float(cols[1]) + 1.5:.6f}"  # marker 2 commanded 1.5 mm off in x
    text[3] = ",".join(cols)
    bad = tmp_path / "markers.csv"
    bad.write_text("\n".join(text) + "\n")
    res = handeye(scan, bad, _truth_calibration(scan), params=PARAMS)
    m2 = next(m for m in res["markers"] if m["marker_id"] == 2)
    assert not m2["used"] and m2["status"] == "outlier" and m2["residual_mm"] > 1.0
    dt, dr = _errors(res, scan.truth["T_robot_table"])
    assert dt <= 0.3 and dr <= 0.1, dr


def test_robust_fit_recovers_a_transform_despite_outliers() -> None:
    rng = np.random.default_rng(3)
    T = translation(600, -100, -300) @ Rz(1.6) @ Rx(0.01)
    src = rng.uniform(-50, 50, (14, 3))
    dst = src @ T[:3, :3].T + T[:3, 3] + rng.normal(0, 0.05, (14, 3))
    dst[3] += [4.0, 0, 0]
    dst[9] += [0, -3.0, 1.0]
    fit = robust_rigid_fit(src, dst)
    assert not fit["inliers"][3] and not fit["inliers"][9] and fit["inliers"].sum() == 12
    assert np.linalg.norm(fit["T"][:3, 3] - T[:3, 3]) < 0.15
    assert rotation_angle_deg(inv(T) @ fit["T"]) < 0.05
    # Plain least squares on the same data is pulled off by the outliers.
    assert np.linalg.norm(umeyama(src, dst)[:3, 3] - T[:3, 3]) > np.linalg.norm(fit["T"][:3, 3] - T[:3, 3])


def _write(tmp_path, text: str):
    p = tmp_path / "m.csv"
    p.write_text(text)
    return p


def test_bad_marker_files_are_named(paper, tmp_path) -> None:
    folder, scan, _ = paper
    cal = _truth_calibration(scan)
    with pytest.raises(InputError, match="missing column"):
        read_markers_csv(_write(tmp_path, "marker_id,x_mm,y_mm,theta_rad\n0,1,2,0.1\n"))
    with pytest.raises(InputError, match="duplicated marker_id"):
        read_markers_csv(_write(tmp_path, "marker_id,x_mm,y_mm,z_mm,theta_rad\n0,1,2,3,0\n0,4,5,6,0\n1,7,8,9,0\n"))
    with pytest.raises(InputError, match="line 2"):
        read_markers_csv(_write(tmp_path, "marker_id,x_mm,y_mm,z_mm,theta_rad\n0,abc,2,3,0\n"))
    with pytest.raises(CalibrationError, match="at least 3"):
        handeye(scan, _write(tmp_path, "marker_id,x_mm,y_mm,z_mm,theta_rad\n0,1,2,3,0\n1,4,5,6,0\n"), cal)
    with pytest.raises(CalibrationError, match="collinear"):
        handeye(scan, _write(tmp_path, "marker_id,x_mm,y_mm,z_mm,theta_rad\n0,0,0,0,0\n1,10,0,0,0\n2,20,0,0,0\n3,30,0,0,0\n"), cal)
    with pytest.raises(CalibrationError, match="no entry for the scan's mount"):
        handeye(scan, folder / "markers.csv", {"T_table_stage": np.eye(4), "mounts": {}})


def test_fan_slopes_and_entry_labels(paper) -> None:
    """The optional ray-entry labels: the fan of laser rays fitted from the scan itself matches
    the simulated emitter (rays through (0, 0, standoff) in L, slope dx/dz = -x(z=0) / standoff)
    and the detection with them still meets the goals (measured on seed 0: 0.056 deg, RMS 0.058
    mm; off by default because over 16 seeds it is no better, docs/planning.md)."""
    from cvrepair_rs.handeye import fan_slopes
    from cvrepair_rs.sim import SimConfig

    folder, scan, _ = paper
    S = SimConfig.preset_config("paper").scanner.standoff_mm
    slope, rms = fan_slopes(scan)
    seen = np.isfinite(scan.z).any(axis=0)  # pixels that ever returned (the fan's outer ones never hit)
    x, z = np.nanmedian(scan.x[:, seen], axis=0), np.nanmedian(scan.z[:, seen], axis=0)
    expected = -(x / (1.0 - z / S)) / S
    assert rms < 0.02 and seen.sum() > 100
    assert np.max(np.abs(slope[seen] - expected)) < 0.05 * np.max(np.abs(expected)), np.max(np.abs(slope[seen] - expected))
    res = handeye(scan, folder / "markers.csv", _truth_calibration(scan), params=HandEyeParams(entry_labels=True))
    dt, dr = _errors(res, scan.truth["T_robot_table"])
    assert sum(h["n_entry_labels"] for h in res["holes"]) > 100
    assert res["rms_residual_mm"] <= 0.5 and dt <= 0.3 and dr <= 0.1, (res["rms_residual_mm"], dt, dr)


def test_bad_inputs_to_the_fits_are_named(paper) -> None:
    """The weighted fit, the covariance argument and the ray-fan fit refuse malformed input
    with an error naming it, never a NaN transform."""
    import dataclasses

    from cvrepair_rs.handeye import fan_slopes

    rng = np.random.default_rng(1)
    src = rng.uniform(-50, 50, (6, 3))
    W = np.broadcast_to(np.eye(3), (6, 3, 3)).copy()
    with pytest.raises(InputError, match="expected \\(n, 3\\), \\(n, 3\\), \\(n, 3, 3\\)"):
        weighted_rigid(src, src[:5], W)
    bad = src.copy()
    bad[2, 1] = np.nan
    with pytest.raises(InputError, match="at least 3 finite pairs"):
        weighted_rigid(bad, src, W)
    with pytest.raises(InputError, match="positive-definite"):
        robust_rigid_fit(src, src, PARAMS, cov=np.zeros((6, 3, 3)))
    with pytest.raises(InputError, match="one per point pair"):
        robust_rigid_fit(src, src, PARAMS, cov=W[:4])
    _, scan, _ = paper
    empty = dataclasses.replace(scan, z=np.full_like(scan.z, np.nan))
    with pytest.raises(CalibrationError, match="fan_slopes: 0 valid samples"):
        fan_slopes(empty)


def _posterior_numpy(inside, outside, radius, guess, half, step, tau=0.03, eps=0.01):
    """The posterior of ``_centre_posterior`` (tests/handeye_holes_reference.py) by brute force over every label and
    candidate (the implementation before it moved to Rust)."""
    g = np.arange(-half, half + 1e-12, step)
    CX, CY = np.meshgrid(guess[0] + g, guess[1] + g, indexing="ij")
    C = np.stack([CX.ravel(), CY.ravel()], 1)
    logp = np.zeros(len(C))
    for pts, sign in ((inside, 1.0), (outside, -1.0)):
        d = np.linalg.norm(C[:, None, :] - pts[None, :, :], axis=2)
        margin = np.clip(sign * (radius - d) / tau, -50, 50)
        logp += np.sum(np.log(eps + (1 - eps) / (1 + np.exp(-margin))), axis=1)
    mx = logp.max()
    w = np.exp(logp - mx)
    mean = (w @ C) / w.sum()
    dC = C - mean
    return mean, (dC * w[:, None]).T @ dC / w.sum(), float(mx + np.log(w.sum() * step * step))


def test_native_rim_posterior_matches_brute_force() -> None:
    """Rust's posterior (pruned labels, parallel) against numpy over every label: the same mean,
    covariance and evidence on a jittered lattice around a 2.5 mm hole, with mislabels."""
    from handeye_holes_reference import _centre_posterior

    rng = np.random.default_rng(4)
    pts = np.stack(np.meshgrid(np.arange(-4.5, 4.5, 0.3), np.arange(-4.5, 4.5, 0.2)), -1).reshape(-1, 2)
    pts += rng.normal(0, 0.01, pts.shape)
    d = np.linalg.norm(pts - [0.11, -0.05], axis=1)
    ring = np.abs(d - 2.5) < 1.6
    inside, outside = pts[ring & (d < 2.5)], pts[ring & (d >= 2.5)]
    outside = np.vstack([outside, [[0.1, 0.0]]])  # a mislabelled sample
    for radius, guess, half, step in ((2.5, (0.3, 0.2), 1.2, 0.04), (2.5, (0.12, -0.06), 0.3, 0.015), (2.2, (0.1, 0.0), 1.0, 0.1)):
        m1, c1, e1 = _centre_posterior(inside, outside, radius, np.array(guess), half, step)
        m0, c0, e0 = _posterior_numpy(inside, outside, radius, guess, half, step)
        assert np.abs(m1 - m0).max() < 1e-9 and np.abs(c1 - c0).max() < 1e-9 and abs(e1 - e0) < 1e-6 * max(1.0, abs(e0))
    with pytest.raises(InputError, match="expected \\(n, 2\\)"):
        _centre_posterior(np.zeros((4, 3)), outside, 2.5, np.zeros(2), 1.0, 0.1)
    with pytest.raises(InputError, match="radius"):
        _centre_posterior(inside, outside, -1.0, np.zeros(2), 1.0, 0.1)
    # the true radius has the larger evidence on the same grid
    right = _centre_posterior(inside, outside, 2.5, np.array((0.1, 0.0)), 1.0, 0.1)[2]
    assert right > e1 + 10.0, (right, e1)


def test_reported_rotation_std_matches_the_true_error_over_seeds(simulated) -> None:
    """T_robot_table's covariance (the weighted fit's normal matrix with the centres' posterior
    covariances and the drilling error) against the simulator's truth over seeds 0-7 of the paper
    cell: each seed's rotation error about the table axes within 3 reported std, and the reported
    std per axis within a factor 2 of the seeds' rms error (measured: 0.033 / 0.016 / 0.019 deg
    reported against 0.026 / 0.015 / 0.016 deg rms error about x / y / z). The largest std (about
    the stage axis) stays below the 0.05 deg tolerance, so the paper cell is accepted."""
    from cvrepair_rs.handeye import _rotation_vector

    errs, stds = [], []
    for k in range(8):
        scan, res = _paper_seed(simulated, k)
        T, T_true = np.asarray(res["T_robot_table"]), scan.truth["T_robot_table"]
        errs.append(np.degrees(_rotation_vector(T_true[:3, :3].T @ T[:3, :3])))
        stds.append(res["rotation_std_deg"])
        assert res["rotation_std_max_deg"] <= res["max_rotation_std_deg"] == 0.05
        assert np.asarray(res["T_robot_table_cov"]).shape == (6, 6) and len(res["translation_std_mm"]) == 3
        assert np.all(np.asarray(res["translation_std_mm"]) < 0.05)
    errs, stds = np.array(errs), np.array(stds)
    within = np.all(np.abs(errs) <= 3 * stds, axis=1)
    assert within.sum() >= 7, (errs, stds)
    ratio = np.sqrt(np.mean(stds**2, axis=0)) / np.sqrt(np.mean(errs**2, axis=0))
    assert np.all((ratio > 0.5) & (ratio < 2.0)), ratio


def test_rigid_fit_covariance_matches_monte_carlo() -> None:
    """The covariance of the fitted (rotation vector, translation) from ``rigid_fit_covariance``
    against the scatter of 400 weighted fits to anisotropic noise (markers near a line, as on a
    narrow arc, so one rotation is poorly determined): every diagonal within 20 %, and the
    equal-weight (Umeyama) sandwich likewise."""
    from cvrepair_rs.handeye import _rotation_vector, rigid_fit_covariance

    rng = np.random.default_rng(11)
    T = translation(600, -100, -300) @ Rz(1.6) @ Rx(0.01)
    src = np.column_stack([np.linspace(-60, 60, 12), rng.normal(0, 3, 12), rng.normal(0, 3, 12)])
    cov = []
    for _ in range(len(src)):
        n = rng.normal(size=3)
        n /= np.linalg.norm(n)
        cov.append(0.05**2 * (np.eye(3) - np.outer(n, n)) + 0.01**2 * np.outer(n, n))
    cov = np.stack(cov)
    L = np.linalg.cholesky(cov)
    dst0 = src @ T[:3, :3].T + T[:3, 3]
    iso = np.broadcast_to(np.eye(3), (len(src), 3, 3))
    for info, fit in ((None, lambda d: weighted_rigid(src, d, np.linalg.inv(cov))), (iso, lambda d: umeyama(src, d))):
        d_params = []
        for _ in range(400):
            dst = dst0 + np.einsum("nij,nj->ni", L, rng.normal(size=(len(src), 3)))
            Tf = fit(dst)
            d_params.append(np.concatenate([_rotation_vector(Tf[:3, :3] @ T[:3, :3].T), Tf[:3, 3] - T[:3, 3]]))
        d_params = np.array(d_params)
        predicted = rigid_fit_covariance(src, dst0, T, cov, info)["cov_predicted"]
        ratio = np.diag(np.cov(d_params.T)) / np.diag(predicted)
        assert np.all(np.abs(ratio - 1) < 0.2), ratio
