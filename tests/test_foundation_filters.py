"""Spike / mixed-pixel filter against the simulator's truth: recall and precision, true edges kept.

Truth masks (docs/simulator.md): ``spike_mask`` = points an artefact moved more than
max(5 sigma, 0.1 mm) off the real surface; ``support_mask`` = untouched points in a smooth run
of >= 3 (verifiable by neighbours); ``edge_mask`` = supported points next to a true step.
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
            "edges": int(edge.sum()), "edges_kept": (keep & edge).sum() / max(1, edge.sum()),
            "supported_kept": (keep & support).sum() / max(1, support.sum())}


def test_mixed_pixels_at_steps_industrial() -> None:
    cell = Cell(SimConfig.preset_config("industrial", quick=True), seed=1)
    scan = cell.scan_part(cell.part("stepped_shaft"), LONGITUDINAL)
    s = score(scan)
    assert s["spikes"] > 200 and s["edges"] > 500  # the scene really has steps and artefacts
    assert s["recall"] >= 0.95
    assert s["precision"] >= 0.95
    assert s["edges_kept"] >= 0.99  # true edges are not eroded
    assert s["supported_kept"] >= 0.999


def test_marker_holes_industrial(simulated) -> None:
    scan = read_scan(simulated("markers", preset="industrial", quick=True) / "markers.h5", load_truth=True)
    s = score(scan)
    assert s["spikes"] > 30
    assert s["recall"] >= 0.95 and s["precision"] >= 0.95 and s["edges_kept"] >= 0.95


def test_paper_preset_steps_with_a_wider_window() -> None:
    """At the paper scanner's 1 mm pitch and 0.08 mm noise a mixed pixel can sit only 5 sigma
    off a level: the default filter keeps its precision and edges but loses recall; a wider
    window and a 3 sigma threshold recover most of it (numbers in docs/simulator.md)."""
    cell = Cell(SimConfig.preset_config("paper"), seed=1)
    scan = cell.scan_part(cell.part("stepped_shaft"), LONGITUDINAL)
    default = score(scan)
    assert default["precision"] >= 0.95 and default["edges_kept"] >= 0.99
    wide = score(scan, FilterParams(spike_window=6, spike_k_sigma=3.0))
    assert wide["recall"] >= 0.85 and wide["precision"] >= 0.95 and wide["edges_kept"] >= 0.99
    assert wide["recall"] > default["recall"]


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
