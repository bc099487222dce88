"""Segmentation on the unwrapped surface with analytic defects: a real small defect survives, a
low false feature at a sharp edge is suppressed (and only by the edge test), a real defect at the
edge is kept; volumes integrate the radial height field exactly."""

from __future__ import annotations

import numpy as np
import pytest

from cvrepair_rs import _native
from cvrepair_rs.identify import IdentifyParams, _sharp_edge_samples, segment_turned
from cvrepair_rs.sim.parts import turned_mesh

R, L = 25.0, 100.0


def _blob(theta, x, centre, radius, height):
    """height * (1 - q)^2 with q = (d / radius)^2 on the unwrapped surface (s = R dtheta)."""
    ds = R * ((theta - centre[1] + np.pi) % (2 * np.pi) - np.pi)
    q = ((x - centre[0]) ** 2 + ds**2) / radius**2
    return np.where(q < 1, height * (1 - np.minimum(q, 1)) ** 2, 0.0)


def _scene(noise=0.01, seed=0):
    rng = np.random.default_rng(seed)
    verts_faces, _ = turned_mesh(R, np.arange(1440) * (2 * np.pi / 1440), np.array([0.0, L]))
    th, x = np.meshgrid(np.arange(0, 2 * np.pi, 0.35 / R), np.arange(0.15, L - 0.1, 0.35), indexing="ij")
    th, x = th.ravel(), x.ravel()
    small = _blob(th, x, (50.0, 1.0), 2.5, 0.3)            # real, small, away from edges
    false = np.where((x > L - 1.2) & (th > 2.0) & (th < 2.5), 0.12, 0.0)  # low, on the edge ring
    edge = _blob(th, x, (1.5, 4.0), 3.0, 1.0)               # real, at the edge, high
    r = R + small + false + edge + noise * rng.normal(size=th.shape)
    pts = np.column_stack([x, r * np.cos(th), r * np.sin(th)])
    mesh = _native.Mesh(np.ascontiguousarray(verts_faces.vertices), np.ascontiguousarray(verts_faces.faces))
    sd = _native.signed_distance(mesh, pts)
    return pts, sd, verts_faces


def _segment(params=None, noise=0.01):
    params = params or IdentifyParams()
    pts, sd, m = _scene(noise)
    edges = _sharp_edge_samples(np.asarray(m.vertices), np.asarray(m.faces), params.sharp_edge_angle_deg, 0.3)
    return segment_turned(pts, sd["distance"], sd["closest"], sd["normal"], np.ones(len(pts), bool), params, 0.35, edges)


def test_small_real_defect_kept_false_edge_feature_suppressed():
    defects, members, suppressed, grid, thr = _segment()
    found = sorted((round(d["centroid_mm"][0]), d["kind"]) for d in defects)
    assert [c for c, _ in found] == [2, 50], f"defects at x = {found}"
    small = next(d for d in defects if abs(d["centroid_mm"][0] - 50) < 2)
    # volume of the (1 - q)^2 blob: pi r^2 H / 3 (+ the small radial term)
    v_true = np.pi * 2.5**2 * 0.3 / 3 * (1 + 0.3 / (10 * R) * 3)
    assert small["volume_mm3"] == pytest.approx(v_true, rel=0.05)
    assert small["max_height_mm"] == pytest.approx(0.3, abs=0.02)
    assert len(suppressed) == 1 and suppressed[0]["centroid_mm"][0] > L - 2
    assert "sharp CAD edge" in suppressed[0]["reason"]
    edge = next(d for d in defects if d["centroid_mm"][0] < 10)
    assert edge["max_height_mm"] > 0.5 and edge["near_sharp_edge_fraction"] > 0.0


def test_without_the_edge_test_the_false_feature_is_reported():
    defects, *_ = _segment(IdentifyParams(false_feature_max_height_mm=0.0))
    assert any(d["centroid_mm"][0] > L - 2 for d in defects)


def test_no_defect_on_a_clean_noisy_part():
    pts, sd, m = _scene(noise=0.02)
    clean = np.abs(pts[:, 0] - 50) > 6
    clean &= pts[:, 0] > 8
    clean &= pts[:, 0] < L - 3
    params = IdentifyParams()
    edges = _sharp_edge_samples(np.asarray(m.vertices), np.asarray(m.faces), 30.0, 0.3)
    sub = {k: np.ascontiguousarray(v[clean]) for k, v in sd.items()}
    defects, _, _, _, thr = segment_turned(pts[clean], sub["distance"], sub["closest"], sub["normal"],
                                           np.ones(clean.sum(), bool), params, 0.35, edges)
    assert defects == [], [(d["centroid_mm"], d["area_mm2"]) for d in defects]
    assert thr["noise_sigma_mm"] == pytest.approx(0.02, rel=0.1)
