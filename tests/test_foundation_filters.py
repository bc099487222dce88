"""Spike / mixed-pixel filter against the simulator's truth: recall and precision, true edges kept.

Truth masks (docs/simulator.md): ``spike_mask`` = points an artefact moved more than
max(5 sigma, 0.1 mm) off the real surface; ``support_mask`` = untouched points in a smooth run
of >= 3 untouched points (verifiable by neighbours); ``edge_mask`` = supported points next to a
true step.
Precision counts removals among spikes and supported points: points that are neither (a lone
return on a wall, a mixed pixel still on the surface) may go either way.
"""

from __future__ import annotations

import numpy as np

from cvrepair_rs.archive import read_scan
from cvrepair_rs.reconstruct import FilterParams, reconstruct, spike_keep_mask
from cvrepair_rs.sim import LONGITUDINAL, Cell, SimConfig


def score(scan, params: FilterParams | None = None) -> dict[str, float]:
    tr = scan.truth
    valid = np.isfinite(scan.z)
    spike, support, edge = (tr[k].astype(bool) for k in ("spike_mask", "support_mask", "edge_mask"))
    keep = spike_keep_mask(scan, params)
    removed = valid & ~keep
    tp = (removed & spike).sum()
    fp = (removed & support).sum()
    return {"spikes": int(spike.sum()), "recall": tp / max(1, spike.sum()), "precision": tp / max(1, tp + fp),
            "edges": int(edge.sum()), "edges_kept": (keep & edge).sum() / edge.sum() if edge.any() else 1.0,
            "supported_kept": (keep & support).sum() / max(1, support.sum())}


def assert_meets_targets(s: dict[str, float], min_spikes: int) -> None:
    """The issue's targets: recall and precision >= 0.95, >= 99 % of true edges kept."""
    assert s["spikes"] >= min_spikes  # the scene really has artefacts
    assert s["recall"] >= 0.95, s
    assert s["precision"] >= 0.95, s
    assert s["edges_kept"] >= 0.99, s
    assert s["supported_kept"] >= 0.999, s


def test_mixed_pixels_at_steps_industrial() -> None:
    cell = Cell(SimConfig.preset_config("industrial", quick=True), seed=1)
    scan = cell.scan_part(cell.part("stepped_shaft"), LONGITUDINAL)
    s = score(scan)
    assert s["edges"] > 500  # the scene really has steps
    assert_meets_targets(s, 200)


def test_mixed_pixels_at_steps_paper() -> None:
    """Paper scanner: 1 mm pitch, 0.08 mm noise, a mixed pixel may sit 0.4 mm (5 sigma) off
    a level; the explicit mixed-pixel test (far from two disagreeing sides) finds it."""
    for seed in (0, 1):
        cell = Cell(SimConfig.preset_config("paper"), seed=seed)
        scan = cell.scan_part(cell.part("stepped_shaft"), LONGITUDINAL)
        s = score(scan)
        assert s["edges"] > 1000
        assert_meets_targets(s, 300)


def test_marker_holes_industrial(simulated) -> None:
    scan = read_scan(simulated("markers", preset="industrial", quick=True) / "markers.h5", load_truth=True)
    assert_meets_targets(score(scan), 30)


def test_calibration_cross_section_and_clay_lump_paper(simulated) -> None:
    """Curved flanks up to the silhouette (cross-section of the 25 mm cylinder) and the smooth
    lump: no true point is removed at the silhouettes, the spikes go."""
    for seed in (0, 1):
        folder = simulated("paper", preset="paper", seed=seed)
        xs = score(read_scan(folder / "calib_cross_section.h5", load_truth=True))
        assert_meets_targets(xs, 5)
        assert xs["supported_kept"] == 1.0
        lump = score(read_scan(folder / "clay_lump.h5", load_truth=True))
        assert_meets_targets(lump, 3)


def test_marker_holes_paper(simulated) -> None:
    """5 mm holes seen at 1 mm pitch: hole floors of 2-4 pixels next to mixed pixels at the
    rims. A short floor is judged parallel to the surface around the hole (filters.rs), so the
    mixed pixels beside 2-pixel floors go and the floor pixels beside them stay. Measured on
    the archived scenes, seeds 0-5 (docs/geometry-core.md): recall 0.957-1.000, precision
    0.973-0.986, rim edges kept 0.994-1.000."""
    for seed in (0, 1, 2):
        s = score(read_scan(simulated("markers", preset="paper", seed=seed) / "markers.h5", load_truth=True))
        assert s["spikes"] > 50 and s["edges"] > 100
        assert_meets_targets(s, 50)


def test_marker_holes_paper_in_memory() -> None:
    """The same part scanned in memory (float64 depths), seeds 0 and 1: measured recall
    0.962 / 0.983, precision 1.000 / 0.966, every rim edge kept."""
    for seed in (0, 1):
        cell = Cell(SimConfig.preset_config("paper"), seed=seed)
        s = score(cell.scan_part(cell.part("marker_part"), LONGITUDINAL))
        assert_meets_targets(s, 50)


def test_filtered_reconstruction_drops_spikes_from_the_cloud() -> None:
    cell = Cell(SimConfig.preset_config("industrial", quick=True), seed=2)
    scan = cell.scan_part(cell.part("stepped_shaft"), LONGITUDINAL)
    tr = scan.truth
    kw = dict(T_table_laser=tr["T_table_laser"], T_table_stage=tr["T_table_stage"], T_stage_part0=tr["T_stage_part0"])
    raw = reconstruct(scan, **kw)
    filt = reconstruct(scan, filters=FilterParams(normals=True), **kw)
    spikes_raw = tr["spike_mask"][raw.profile, raw.index].sum()
    spikes_left = tr["spike_mask"][filt.profile, filt.index].sum()
    assert spikes_raw > 200 and spikes_left <= 0.05 * spikes_raw
    assert 0.97 * len(raw) < len(filt) < len(raw)
    # normals point outward on the shaft's cylindrical faces (toward the scanner side)
    r = np.hypot(filt.points[:, 1], filt.points[:, 2])
    radial = np.zeros_like(filt.points)
    radial[:, 1:] = filt.points[:, 1:] / r[:, None]
    dots = np.einsum("ij,ij->i", filt.normals, radial)
    assert np.median(dots) > 0.99
