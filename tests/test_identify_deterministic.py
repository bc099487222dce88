"""The same archive gives the same answer on any machine: `cvrepair identify` run with 1 and with
3 Rust threads writes the same defects.json (every figure, to the bit, except the phase timings)
and the same per-point deviations. The registration's and the calibration's sums are added in a
fixed order (`cvrepair::numeric::ordered_par_fold`), so the thread count and the scheduling
cannot move a defect's last digits between two runs or two machines."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from cvrepair_rs import archive, io


def _identify(folder: Path, calibration: Path, out: Path, threads: int) -> dict:
    env = dict(os.environ, RAYON_NUM_THREADS=str(threads))
    r = subprocess.run([sys.executable, "-m", "cvrepair_rs.cli", "identify", str(folder / "clay_lump.h5"),
                        "--calibration", str(calibration), "--cad", str(folder / "pipe.stl"), "--out", str(out),
                        ], env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    doc = json.loads((out / "defects.json").read_text())
    doc.pop("timings_s", None)
    return doc


def _ply_deviation(path: Path) -> np.ndarray:
    from cvrepair_rs.io import read_ply

    return np.asarray(read_ply(path)["scalars"]["deviation"])


def test_identify_is_the_same_bits_on_1_and_3_threads(simulated, tmp_path):
    folder = simulated("clay_lump", seed=3)
    scan = archive.read_scan(folder / "clay_lump.h5", load_truth=True)
    calib = {"T_table_stage": scan.truth["T_table_stage"],
             "mounts": {scan.mount: {"T_table_laser": scan.truth["T_table_laser"]}}}
    io.write_json(tmp_path / "calibration.json", calib)
    one = _identify(folder, tmp_path / "calibration.json", tmp_path / "one", 1)
    three = _identify(folder, tmp_path / "calibration.json", tmp_path / "three", 3)
    assert one["defects"], "the lump must be found"
    assert one == three
    assert np.array_equal(_ply_deviation(tmp_path / "one" / "deviation.ply"),
                          _ply_deviation(tmp_path / "three" / "deviation.ply"))
