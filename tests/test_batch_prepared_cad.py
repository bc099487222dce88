"""The batch prepares the CAD model once per process (cache keyed by the CAD's content hash) and
its rows carry identify's own phase timings; results equal a direct identify call."""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from cvrepair_rs import batch
from cvrepair_rs.archive import read_scan
from cvrepair_rs.batch import ArchiveResult, BatchSettings, make_settings, process_archive, run_batch
from cvrepair_rs.calibrate import FORMAT, VERSION
from cvrepair_rs.identify import identify
from cvrepair_rs.io import write_json


@pytest.fixture(scope="module")
def pipes(simulated, tmp_path_factory) -> dict[str, Path]:
    """Two clay-lump archives and a calibration.json holding the simulator's true poses (so no
    calibration has to run here), and the pipe CAD."""
    root = tmp_path_factory.mktemp("prepared_cad")
    (root / "scans").mkdir()
    for seed in (0, 1):
        shutil.copy(simulated("clay_lump", seed=seed) / "clay_lump.h5", root / "scans" / f"pipe_{seed}.h5")
    scan = read_scan(root / "scans" / "pipe_0.h5", load_truth=True)
    write_json(root / "calibration.json", {
        "format": FORMAT, "version": VERSION,
        "T_table_stage": np.asarray(scan.truth["T_table_stage"]).tolist(),
        "T_stage_part0": np.asarray(scan.T_stage_part0_nominal).tolist(),
        "mounts": {scan.mount: {"T_table_laser": np.asarray(scan.truth["T_table_laser"]).reshape(-1, 4, 4).tolist()}},
    })
    return {"root": root, "scans": root / "scans", "calibration": root / "calibration.json",
            "cad": simulated("clay_lump", seed=0) / "pipe.stl"}


def test_process_archive_builds_the_cad_once_and_matches_identify(pipes, monkeypatch):
    monkeypatch.setattr(batch, "_PREPARED_CAD", {})
    monkeypatch.setattr(batch, "PREPARED_CAD_STATS", {"builds": 0, "hits": 0})
    settings = make_settings(pipes["calibration"], pipes["cad"])
    results = [process_archive(str(pipes["scans"] / f"pipe_{s}.h5"), settings) for s in (0, 1)]
    assert batch.PREPARED_CAD_STATS == {"builds": 1, "hits": 1}
    cad = batch.prepared_cad(settings)
    assert cad.native_builds == 1 and batch.PREPARED_CAD_STATS["hits"] == 2
    # other CAD content: another key, a fresh build (and the old one is let go)
    other = dataclasses.replace(settings, cad_sha256="0" * 64)
    assert batch.prepared_cad(other) is not cad and batch.PREPARED_CAD_STATS["builds"] == 2

    calib = settings.calibration
    for seed, res in zip((0, 1), results, strict=True):
        direct = identify(read_scan(pipes["scans"] / f"pipe_{seed}.h5"), calib, pipes["cad"])
        assert res.n_defects == len(direct.defects) == 1
        assert math.isclose(res.largest_volume_mm3, direct.defects[0]["volume_mm3"], rel_tol=1e-9)
        assert math.isclose(res.registration_rmse_mm, direct.registration["rmse"], rel_tol=1e-9)
        # identify's own phases, not wrappers around other modules' functions
        t = res.timings
        assert t["reconstruct"] > 0 and t["register"] > 0 and t["identify"] > 0
        assert res.files["defects.json"]["source"]["cad_sha256"] == cad.sha256


def cache_stats_task(path: str, settings: BatchSettings) -> ArchiveResult:
    """The real pipeline, plus this worker process's prepared-CAD counters after the archive."""
    result = process_archive(path, settings)
    result.files["cad_cache.json"] = dict(batch.PREPARED_CAD_STATS)
    return result


def test_a_pool_worker_prepares_the_cad_once_for_all_its_archives(pipes):
    out = pipes["root"] / "pool"
    table = run_batch([pipes["scans"]], calibration=pipes["calibration"], cad=pipes["cad"], out_dir=out,
                      workers=1, task=cache_stats_task)
    rows = sorted(table.to_pylist(), key=lambda r: r["finished_utc"])
    assert [r["status"] for r in rows] == ["ok", "ok"], [r["error"] for r in rows]
    assert len({r["worker"] for r in rows}) == 1
    stats = [json.loads((out / "archives" / r["result_dir"] / "cad_cache.json").read_text()) for r in rows]
    assert stats == [{"builds": 1, "hits": 0}, {"builds": 1, "hits": 1}], stats
    for r in rows:
        assert r["n_defects"] == 1 and r["t_register_s"] > 0 and r["t_reconstruct_s"] > 0
