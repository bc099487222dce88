"""Scenes: which parts the simulated cell scans, on which mount, into which files.

File names are fixed by docs/interfaces.md. Every scene of one configuration shares one cell
(same stage, same scanner mounts, same robot), so a calibration from the ``calibration`` scene
applies to the others; each part is chucked with its own misalignment.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cvrepair_rs.archive import write_scan
from cvrepair_rs.errors import ConfigError
from cvrepair_rs.io import atomic_write, write_stl
from cvrepair_rs.sim.cell import CROSS_SECTION, LONGITUDINAL, Cell
from cvrepair_rs.sim.config import SimConfig


@dataclass(frozen=True)
class ArchiveSpec:
    """One archive of a scene: file name, part, scanner mount, archive ``kind``."""

    file: str
    part: str
    mount: str
    kind: str


SCENES: dict[str, tuple[ArchiveSpec, ...]] = {
    "calibration": (
        ArchiveSpec("calib_cross_section.h5", "standard_cylinder", CROSS_SECTION, "cross_section"),
        ArchiveSpec("calib_longitudinal.h5", "standard_cylinder", LONGITUDINAL, "longitudinal"),
    ),
    "clay_lump": (ArchiveSpec("clay_lump.h5", "pipe", LONGITUDINAL, "longitudinal"),),
    "dent": (ArchiveSpec("dent.h5", "dent_part", LONGITUDINAL, "longitudinal"),),
    "markers": (ArchiveSpec("markers.h5", "marker_part", LONGITUDINAL, "longitudinal"),),
}
SCENES["paper"] = SCENES["calibration"] + SCENES["clay_lump"] + SCENES["dent"] + SCENES["markers"]


def write_markers_csv(path: str | os.PathLike[str], marker_id: np.ndarray, centres_R: np.ndarray, theta: np.ndarray) -> None:
    """Marker CSV per CONVENTIONS: ``marker_id,x_mm,y_mm,z_mm,theta_rad`` (robot frame R)."""
    with atomic_write(path, "w") as fh:
        fh.write("marker_id,x_mm,y_mm,z_mm,theta_rad\n")
        for i, (c, th) in enumerate(zip(centres_R, theta)):
            fh.write(f"{int(marker_id[i])},{c[0]:.6f},{c[1]:.6f},{c[2]:.6f},{th:.9f}\n")


def simulate(
    scene: str,
    out_dir: str | os.PathLike[str],
    *,
    seed: int = 0,
    preset: str = "paper",
    config: SimConfig | None = None,
) -> dict[str, Path]:
    """Simulate ``scene`` into ``out_dir``: its archives (with /truth), the nominal CAD STL of
    each part and, for markers, ``markers.csv``. Same arguments, same bytes. Returns
    ``{file name: path}``. ``config`` (a :class:`SimConfig`) overrides ``preset``."""
    if scene not in SCENES:
        raise ConfigError(f"unknown scene {scene!r}; expected one of {sorted(SCENES)}")
    cfg = config if config is not None else SimConfig.preset_config(preset)
    cell = Cell(cfg, seed=seed)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written: dict[str, Path] = {}
    for spec in SCENES[scene]:
        part = cell.part(spec.part)
        scan = cell.scan_part(part, spec.mount, kind=spec.kind, label=spec.file,
                              description=f"simulated {scene} scene: {spec.part} on the {spec.mount} mount "
                                          f"({cfg.preset} preset{', ideal' if cfg.ideal else ''}, seed {seed})")
        scan.truth["scene"] = scene
        written[spec.file] = write_scan(out / spec.file, scan)
        if part.cad_file not in written:
            write_stl(out / part.cad_file, part.cad.vertices, part.cad.faces)
            written[part.cad_file] = out / part.cad_file
        if part.markers is not None:
            mt = cell.marker_truth(spec.part)
            ids = np.arange(mt["marker_commanded_R"].shape[0])
            write_markers_csv(out / "markers.csv", ids, mt["marker_commanded_R"], mt["marker_theta_rad"])
            written["markers.csv"] = out / "markers.csv"
    return written
