"""Calibrate the cell and identify a defect from scan archives on disk (no simulator needed
once the archives exist), through the Python API.

    python examples/calibrate_and_identify.py DATA_DIR OUT_DIR

DATA_DIR holds `calib_cross_section.h5`, `calib_longitudinal.h5` (the standard cylinder on both
scanner mounts), `clay_lump.h5` and its CAD `pipe.stl`; `cvrepair simulate paper --out DATA_DIR`
writes such a folder. Writes OUT_DIR/calibration.json and OUT_DIR/identify/ (defects.json,
deviation PLY and maps). Lengths mm, part frame P (see CONVENTIONS.md).
"""

import sys
from pathlib import Path

import trimesh

from cvrepair_rs.archive import read_scan
from cvrepair_rs.calibrate import calibrate, write_calibration
from cvrepair_rs.identify import identify
from cvrepair_rs.io import load_mesh


def main(data: Path, out: Path) -> None:
    scans = [read_scan(data / "calib_cross_section.h5"), read_scan(data / "calib_longitudinal.h5")]
    calib = calibrate(scans, radius_mm=25.0)
    write_calibration(out / "calibration.json", calib)
    print(f"d_rc {calib['d_rc_mm']:.4f} +- {calib['d_rc_mm_std']:.4f} mm, "
          f"alpha_rc {calib['alpha_rc_deg']:.4f} +- {calib['alpha_rc_deg_std']:.4f} deg, "
          f"eccentricity per station {[round(e, 4) for e in calib['eccentricity_mm']]} mm")

    v, f = load_mesh(data / "pipe.stl")
    inspection = identify(read_scan(data / "clay_lump.h5"), calib, trimesh.Trimesh(v, f, process=False))
    inspection.write(out / "identify")
    for d in inspection.defects:
        print(f"{d['kind']:7s} volume {d['volume_mm3']:7.1f} mm^3, max height {d['max_height_mm']:.3f} mm, "
              f"centroid {[round(float(c), 2) for c in d['centroid_mm']]} mm (part frame)")


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    main(Path(sys.argv[1]), Path(sys.argv[2]))
