"""The native identify stage (``cvrepair::identify`` through ``identify()``) against the previous
Python path on the simulator's clay-lump scene: the same reconstruction, then Python-driven ICP
(``register``), the signed distance of every point (``signed_distance``) and the NumPy reference
segmentation (``tests/identify_reference.py``). Same defect count and kinds, volume within
1 %, centroid within 0.01 mm, the same keys in every section of ``defects.json``; and both
against the simulator's truth."""

from __future__ import annotations

import numpy as np
import pytest

from cvrepair_rs import archive, frames
from cvrepair_rs.identify import (IdentifyParams, PreparedCad, grid_cell_from_sampling, identify,
                                  pca_neighbours_for_sampling, scan_sampling)
from cvrepair_rs.noise import estimate_scan_noise

from identify_reference import segment_turned_reference
from cvrepair_rs.reconstruct import FilterParams, poses_for, reconstruct
from cvrepair_rs.register import register, signed_distance


@pytest.fixture(scope="module")
def lump(tmp_path_factory):
    from cvrepair_rs.sim import simulate

    folder = tmp_path_factory.mktemp("clay_lump")
    simulate("clay_lump", folder, seed=0)
    scan = archive.read_scan(folder / "clay_lump.h5", load_truth=True)
    return scan, PreparedCad.from_mesh(folder / "pipe.stl")


def _poses(scan):
    return {"T_table_laser": scan.truth["T_table_laser"], "T_table_stage": scan.truth["T_table_stage"]}


def _previous_path(scan, cad, params):
    """identify() as it was before the stage moved into the crate (Python driver, NumPy
    segmentation), on the same inputs."""
    poses = poses_for(scan, None, None, allow_nominal=True)
    poses.T_table_laser = np.asarray(scan.truth["T_table_laser"]).reshape(-1, 4, 4)
    poses.T_table_stage = np.asarray(scan.truth["T_table_stage"])
    noise = estimate_scan_noise(scan)
    cloud = reconstruct(scan, frame="part", **poses.kwargs(), filters=FilterParams(), noise=noise)
    sampling = scan_sampling(cloud.points, cloud.profile, cloud.index, cloud.station)
    icp = params.icp.model_copy(update={"normal_neighbours": pca_neighbours_for_sampling(sampling, params.icp.normal_neighbours)})
    reg = register(cloud.points, cad.mesh, np.eye(4), icp)
    pts = frames.apply(reg.T_target_source, cloud.points)
    sd = signed_distance(cad.mesh, pts)
    cell = grid_cell_from_sampling(float(reg.spacing), sampling)
    edges = cad.sharp_edge_samples(params.sharp_edge_angle_deg, cell / 2)
    defects, members, suppressed, grid, thresholds = segment_turned_reference(
        pts, sd["distance"], sd["closest"], sd["normal"], np.asarray(sd["sign_reliable"], bool), params,
        float(reg.spacing), edges, cell_mm=cell)
    return reg, defects, members, suppressed, grid, thresholds


def test_native_stage_equals_the_previous_python_path(lump):
    scan, cad = lump
    params = IdentifyParams()
    insp = identify(scan, None, cad, params=params, **_poses(scan))
    reg, defects, members, suppressed, grid, thresholds = _previous_path(scan, cad, params)

    assert [d["kind"] for d in insp.defects] == [d["kind"] for d in defects] == ["excess"]
    for new, old in zip(insp.defects, defects):
        assert set(new) == set(old)
        assert new["volume_mm3"] == pytest.approx(old["volume_mm3"], rel=0.01)
        assert np.max(np.abs(np.asarray(new["centroid_mm"]) - old["centroid_mm"])) < 0.01
        assert new["max_height_mm"] == pytest.approx(old["max_height_mm"], abs=0.01)
        assert new["area_mm2"] == pytest.approx(old["area_mm2"], rel=0.02)
        assert new["n_points"] == pytest.approx(old["n_points"], rel=0.02)
    assert len(insp.suppressed) == len(suppressed)
    assert set(insp.thresholds) == set(thresholds) | {"grid_source", "sampling_mm", "pca_normal_neighbours", "scan_noise"}
    assert insp.thresholds["grid_shape"] == thresholds["grid_shape"]
    assert insp.thresholds["noise_sigma_mm"] == pytest.approx(thresholds["noise_sigma_mm"], rel=0.01)
    assert set(insp.registration) == {"T_stage_part0", "T_stage_part0_prior", "T_part_priorpart", "rmse", "fitness",
                                      "iterations", "converged", "stop_reason", "method", "kernel", "held_directions",
                                      "eigenvalue_ratios", "final_max_distance_mm", "poses"}
    # the same registration to well below the noise
    moved = insp.registration["T_part_priorpart"] @ np.linalg.inv(reg.T_target_source)
    assert np.linalg.norm(moved[:3, 3]) < 1e-3 and np.abs(moved[:3, :3] - np.eye(3)).max() < 1e-5
    # the deviation grid the planner reads
    assert insp.deviation_map.label.shape == grid.label.shape and insp.deviation_map.count.dtype == np.int32
    assert (insp.deviation_map.label > 0).sum() == pytest.approx((grid.label > 0).sum(), rel=0.02)
    # and against the simulator's truth
    truth_v = float(np.asarray(scan.truth["defect_volume_mm3"])[0])
    truth_c = np.asarray(scan.truth["defect_centroid_P"])[0]
    assert insp.defects[0]["volume_mm3"] == pytest.approx(truth_v, rel=0.05)
    assert np.linalg.norm(np.asarray(insp.defects[0]["centroid_mm"]) - truth_c) < 0.1
    # the cloud is in P and carries the deviation of every point
    assert insp.cloud.frame == "part" and insp.cloud.scalars["deviation"].shape == (len(insp.cloud),)
    assert np.all(np.isfinite(insp.cloud.scalars["deviation"]))


def test_a_grid_too_fine_is_refused_with_the_stage_fields(lump):
    from cvrepair_rs.errors import GeometryError, refusal_fields, refusal_reason

    scan, cad = lump
    fine = identify(scan, None, cad, **_poses(scan)).thresholds["sampling_mm"]["step_x_mm"] / 3
    with pytest.raises(GeometryError, match="too few scan points for a local surface fit") as info:
        identify(scan, None, cad, params=IdentifyParams(grid_mm=fine), **_poses(scan))
    assert refusal_reason(info.value) == "too_many_plane_fit_fallbacks"
    fields = refusal_fields(info.value)
    assert fields["limit"] == 0.25 and fields["fraction"] > 0.25 and fields["grid_mm"] == pytest.approx(fine)
