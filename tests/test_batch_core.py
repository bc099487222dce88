"""The batch machinery (expansion, hashing, skipping, atomic records, pools, Dask, retries, table),
exercised with small stand-in tasks defined here so that every property is checked on its own,
independent of the pipeline stages. The real pipeline is tested in test_batch_pipeline.py."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import h5py
import numpy as np
import pyarrow.parquet as pq
import pytest

from cvrepair_rs import InputError
from cvrepair_rs.batch import (RESULT_SCHEMA, RUN_COLUMNS, ArchiveResult, BatchSettings,
                               expand_inputs, file_sha256, read_records, run_batch)

# ---------------------------------------------------------------------------------------------
# Stand-in archives and tasks (module level so worker processes can import them)
# ---------------------------------------------------------------------------------------------


def write_standin(path: Path, seed: int, kind: str = "longitudinal", part: str = "pipe") -> None:
    """A small HDF5 file shaped like a scan archive: profiles with NaN dropouts."""
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(40, 32)).astype(np.float32)
    z = rng.normal(size=(40, 32)).astype(np.float32)
    x[rng.random(x.shape) < 0.1 + 0.01 * seed] = np.nan
    with h5py.File(path, "w") as f:
        f.attrs["kind"] = kind
        f.create_dataset("profiles/x", data=x)
        f.create_dataset("profiles/z", data=z)
        f.create_group("part").attrs["name"] = part


def expected_points(path: Path) -> int:
    with h5py.File(path, "r") as f:
        return int(np.isfinite(f["profiles/x"][...]).sum())


def count_points(path: str, settings: BatchSettings) -> ArchiveResult:
    """Stand-in task: count valid points; 'defects' are profiles with more than 4 dropouts."""
    delay = float(settings.params.get("identify", {}).get("delay_s", 0.0))
    t0 = time.perf_counter()
    with h5py.File(path, "r") as f:  # corrupt / truncated files raise OSError here
        x = f["profiles/x"][...]
        z = f["profiles/z"][...]
        kind = str(f.attrs["kind"])
        part = str(f["part"].attrs["name"])
    t_read = time.perf_counter() - t0
    time.sleep(delay)
    valid = np.isfinite(x)
    bad_profiles = np.flatnonzero((~valid).sum(axis=1) > 4)
    volumes = [float(np.nansum(np.abs(z[i]))) for i in bad_profiles]
    defects = [{"kind": "excess", "profile": int(i), "volume_mm3": v} for i, v in
               zip(bad_profiles, volumes, strict=True)]
    return ArchiveResult(
        part_name=part, kind=kind, action="calibrate" if kind == "cross_section" else "identify",
        n_defects=len(defects), n_excess=len(defects), n_missing=0,
        total_volume_mm3=float(sum(volumes)), largest_volume_mm3=max(volumes, default=0.0),
        max_height_mm=float(np.nanmax(z)), n_points=int(valid.sum()),
        registration_rmse_mm=float(np.nanstd(z)),
        timings={"read": t_read, "identify": delay},
        files={"defects.json": {"frame": "part", "defects": defects}})


def report_threads(path: str, settings: BatchSettings) -> ArchiveResult:
    """Stand-in task recording the size of its process's Rust thread pool."""
    from cvrepair_rs import _native

    time.sleep(0.05)  # long enough for both workers to take a share of the archives
    return ArchiveResult(files={"threads.json": {"rust_threads": _native.num_threads(),
                                                 "pid": os.getpid()}})


def kill_once(path: str, settings: BatchSettings) -> ArchiveResult:
    """Stand-in task whose worker process is SIGKILLed the first time it meets a 'victim'."""
    marker = Path(path + ".killed")
    if "victim" in Path(path).name and not marker.exists():
        marker.write_text("x")
        os.kill(os.getpid(), signal.SIGKILL)
    return count_points(path, settings)


def kill_always(path: str, settings: BatchSettings) -> ArchiveResult:
    """Stand-in task whose worker always dies on a 'victim' (e.g. a crash on one file)."""
    if "victim" in Path(path).name:
        time.sleep(0.2)  # let a neighbour start, so the pool breaks under two jobs at first
        os.kill(os.getpid(), signal.SIGKILL)
    return count_points(path, settings)


# ---------------------------------------------------------------------------------------------
# Fixtures
# ---------------------------------------------------------------------------------------------


@pytest.fixture()
def cell(tmp_path: Path) -> dict[str, Path]:
    """Calibration and CAD files (their bytes only enter the settings hash here)."""
    calib = tmp_path / "calibration.json"
    calib.write_text(json.dumps(minimal_calibration(25.0)))
    cad = tmp_path / "part.stl"
    cad.write_text("solid p\nendsolid p\n")
    return {"calibration": calib, "cad": cad}


@pytest.fixture()
def archives(tmp_path: Path) -> Path:
    """Six good stand-in archives, two corrupt ones and a truncated one, in one folder."""
    folder = tmp_path / "scans"
    folder.mkdir()
    for i in range(6):
        write_standin(folder / f"part_{i:02d}.h5", seed=i,
                      kind="cross_section" if i == 0 else "longitudinal",
                      part="standard_cylinder" if i == 0 else "pipe")
    (folder / "corrupt_a.h5").write_bytes(b"this is not an HDF5 file\n" * 40)
    (folder / "corrupt_b.h5").write_bytes(b"")
    good = (folder / "part_01.h5").read_bytes()
    (folder / "truncated.h5").write_bytes(good[: len(good) // 2])
    (folder / "notes.txt").write_text("not an archive")
    (folder / ".part_09.h5.tmp.h5").write_bytes(b"half written by an atomic writer")
    return folder


def minimal_calibration(radius_mm: float) -> dict:
    """The least calibration.json that load_calibration accepts (identity poses)."""
    eye = np.eye(4).tolist()
    return {"format": "cvrepair.calibration", "version": 1, "T_table_stage": eye,
            "T_stage_part0": eye, "standard_part": "standard_cylinder", "radius_mm": radius_mm,
            "mounts": {"longitudinal": {"T_table_laser": [eye]}}}


def comparable(table, same_task: bool = True) -> list[dict]:
    """Rows without the columns that describe the run (timings, run id, worker, attempts), and
    without those derived from the task's name when two different stand-ins are compared."""
    drop = set(RUN_COLUMNS) | (set() if same_task else {"settings_sha256", "result_dir"})
    keep = [c for c in table.column_names if c not in drop]
    return table.select(keep).to_pylist()


# ---------------------------------------------------------------------------------------------
# Tests
# ---------------------------------------------------------------------------------------------


def test_expand_inputs_is_deterministic_and_deduplicated(archives: Path, tmp_path: Path) -> None:
    sub = archives / "line2"
    sub.mkdir()
    write_standin(sub / "a.hdf5", seed=7)
    got = expand_inputs([archives / "part_03.h5", str(archives / "part_0[12].h5"), archives])
    names = [p.relative_to(archives).as_posix() for p in got]
    # explicit file first, then the glob (sorted), then the folder (sorted, recursive, no
    # duplicates, no hidden temp files, no non-archives)
    assert names == ["part_03.h5", "part_01.h5", "part_02.h5", "corrupt_a.h5", "corrupt_b.h5",
                     "line2/a.hdf5", "part_00.h5", "part_04.h5", "part_05.h5", "truncated.h5"]
    assert all(p.is_absolute() for p in got)
    with pytest.raises(InputError, match="no such file"):
        expand_inputs([tmp_path / "missing.h5"])
    with pytest.raises(InputError, match="matches no files"):
        expand_inputs([str(tmp_path / "*.nothing")])
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(InputError, match="holds no scan archives"):
        expand_inputs([empty])


def test_bad_archives_become_failed_rows_and_the_batch_goes_on(archives, cell, tmp_path) -> None:
    out = tmp_path / "out"
    table = run_batch([archives], **cell, out_dir=out, workers=2, task=count_points)
    rows = {Path(r["path"]).name: r for r in table.to_pylist()}
    assert list(rows) == ["corrupt_a.h5", "corrupt_b.h5", "part_00.h5", "part_01.h5", "part_02.h5",
                          "part_03.h5", "part_04.h5", "part_05.h5", "truncated.h5"]
    assert table.schema == RESULT_SCHEMA
    for bad in ("corrupt_a.h5", "corrupt_b.h5", "truncated.h5"):
        assert rows[bad]["status"] == "failed"
        assert rows[bad]["error_type"] == "OSError"
        assert "file signature not found" in rows[bad]["error"] or "truncated" in rows[bad]["error"]
        assert rows[bad]["n_defects"] is None
        assert rows[bad]["content_sha256"] == file_sha256(archives / bad)
    for i in range(6):
        row = rows[f"part_{i:02d}.h5"]
        assert row["status"] == "ok" and row["error"] == ""
        assert row["n_points"] == expected_points(archives / f"part_{i:02d}.h5")
        assert row["action"] == ("calibrate" if i == 0 else "identify")
        assert row["content_sha256"] == file_sha256(archives / f"part_{i:02d}.h5")
        defects = json.loads((out / "archives" / row["result_dir"] / "defects.json").read_text())
        assert len(defects["defects"]) == row["n_defects"]
        assert row["t_read_s"] > 0 and row["t_write_s"] > 0 and row["t_total_s"] >= row["t_read_s"]
    # the same table on disk, in both formats, and rebuilt from the records
    assert pq.read_table(out / "results.parquet").equals(table)
    csv_lines = (out / "results.csv").read_text().splitlines()
    assert len(csv_lines) == 1 + 9 and csv_lines[0].startswith('"path","content_sha256"')
    assert len(read_records(out)) == 9
    # worker processes, not this one, did the work
    assert {r["worker"].split(":")[1] for r in rows.values()} - {str(os.getpid())}


@pytest.mark.parametrize("workers", [1, 2])
def test_workers_times_rust_threads_never_exceeds_the_cores(archives, cell, tmp_path,
                                                            workers) -> None:
    out = tmp_path / "out"
    table = run_batch([archives], **cell, out_dir=out, workers=workers, task=report_threads)
    reports = [json.loads((out / "archives" / d / "threads.json").read_text())
               for d in table.column("result_dir").to_pylist()]
    cores = len(os.sched_getaffinity(0))
    assert {r["rust_threads"] for r in reports} == {max(1, cores // workers)}
    assert len({r["pid"] for r in reports}) == workers
    assert os.getpid() not in {r["pid"] for r in reports}


def test_rerun_skips_done_and_settings_change_redoes(archives, cell, tmp_path) -> None:
    out = tmp_path / "out"
    first = run_batch([archives], **cell, out_dir=out, workers=0, task=count_points)
    second = run_batch([archives], **cell, out_dir=out, workers=0, task=count_points)
    assert second.equals(first)  # nothing redone: every column, run ids and timings included
    # a renamed copy is matched by content, so it is not processed again either
    (archives / "part_01.h5").rename(archives / "renamed.h5")
    third = run_batch([archives], **cell, out_dir=out, workers=0, task=count_points)
    renamed = [r for r in third.to_pylist() if r["path"].endswith("renamed.h5")][0]
    assert renamed["run_id"] == first.column("run_id")[0].as_py()
    # changing the calibration content changes the settings hash: everything is redone
    cell["calibration"].write_text(json.dumps(minimal_calibration(25.001)))
    fourth = run_batch([archives], **cell, out_dir=out, workers=0, task=count_points)
    assert set(fourth.column("run_id").to_pylist()).isdisjoint(first.column("run_id").to_pylist())
    assert len(set(fourth.column("settings_sha256").to_pylist())) == 1
    assert fourth.column("settings_sha256")[0] != first.column("settings_sha256")[0]


def test_killed_worker_task_is_retried(archives, cell, tmp_path) -> None:
    (archives / "part_02.h5").rename(archives / "part_02_victim.h5")
    table = run_batch([archives], **cell, out_dir=tmp_path / "out", workers=2, task=kill_once)
    rows = {Path(r["path"]).name: r for r in table.to_pylist()}
    assert (archives / "part_02_victim.h5.killed").exists()  # the worker really was killed
    victim = rows["part_02_victim.h5"]
    assert victim["status"] == "ok" and victim["attempts"] == 2
    assert victim["n_points"] == expected_points(archives / "part_02_victim.h5")
    assert sum(r["status"] == "ok" for r in rows.values()) == 6
    reference = run_batch([archives], **cell, out_dir=tmp_path / "ref", workers=0,
                          task=count_points)
    assert comparable(table, same_task=False) == comparable(reference, same_task=False)


def test_worker_that_always_dies_fails_only_its_own_archive(archives, cell, tmp_path) -> None:
    for bad in ("corrupt_a.h5", "corrupt_b.h5", "truncated.h5"):
        (archives / bad).unlink()
    (archives / "part_02.h5").rename(archives / "part_02_victim.h5")
    table = run_batch([archives], **cell, out_dir=tmp_path / "out", workers=2, task=kill_always,
                      max_attempts=2)
    rows = {Path(r["path"]).name: r for r in table.to_pylist()}
    victim = rows.pop("part_02_victim.h5")
    assert victim["status"] == "failed" and victim["error_type"] == "WorkerLost"
    assert "died 2 times" in victim["error"]
    # its neighbours, broken with it at first, were rerun alone and succeeded
    assert all(r["status"] == "ok" for r in rows.values()) and len(rows) == 5
    # a lost worker says nothing about the archive: a rerun tries it again (and only it)
    again = run_batch([archives], **cell, out_dir=tmp_path / "out", workers=2, task=kill_always,
                      max_attempts=1)
    again_rows = {Path(r["path"]).name: r for r in again.to_pylist()}
    assert again_rows["part_02_victim.h5"]["run_id"] != victim["run_id"]
    assert again_rows["part_02_victim.h5"]["attempts"] == 1
    assert all(again_rows[name]["run_id"] == victim["run_id"] for name in rows)


KILL_SCRIPT = textwrap.dedent("""
    import sys
    sys.path.insert(0, {tests!r})
    from test_batch_core import count_points
    from cvrepair_rs.batch import run_batch

    if __name__ == "__main__":
        run_batch([{scans!r}], calibration={calib!r}, cad={cad!r}, out_dir={out!r}, workers=2,
                  task=count_points, params={{"identify": {{"delay_s": 0.3}}}})
""")


def test_batch_killed_midway_and_rerun_matches_an_uninterrupted_run(archives, cell,
                                                                    tmp_path) -> None:
    for i in range(6, 12):
        write_standin(archives / f"part_{i:02d}.h5", seed=i)
    out = tmp_path / "out"
    args = {"tests": str(Path(__file__).parent), "scans": str(archives),
            "calib": str(cell["calibration"]), "cad": str(cell["cad"]), "out": str(out)}
    script = tmp_path / "run.py"
    script.write_text(KILL_SCRIPT.format(**args))
    proc = subprocess.Popen([sys.executable, str(script)], start_new_session=True,
                            stderr=subprocess.PIPE)
    deadline = time.monotonic() + 60
    while len(read_records(out)) < 5:
        assert proc.poll() is None, proc.stderr.read().decode()
        assert time.monotonic() < deadline, "batch made no progress"
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)  # the batch and its workers die at once
    proc.wait()
    proc.stderr.close()
    done_before = {name: (rec["run_id"], rec["finished_utc"])
                   for name, rec in read_records(out).items()}
    assert 5 <= len(done_before) < 15, "the kill came too late to leave work undone"
    assert not (out / "results.parquet").exists()

    params = {"identify": {"delay_s": 0.3}}
    resumed = run_batch([archives], **cell, out_dir=out, workers=2, task=count_points,
                        params=params)
    after = read_records(out)
    assert len(after) == 15
    for name, stamp in done_before.items():  # none of the finished archives was redone
        assert (after[name]["run_id"], after[name]["finished_utc"]) == stamp
    resumed_run = {rec["run_id"] for name, rec in after.items() if name not in done_before}
    assert len(resumed_run) == 1 and resumed_run.isdisjoint(r for r, _ in done_before.values())

    reference = run_batch([archives], **cell, out_dir=tmp_path / "ref", workers=2,
                          task=count_points, params=params)
    assert comparable(resumed) == comparable(reference)


def test_dask_local_cluster_gives_the_local_table(archives, cell, tmp_path) -> None:
    distributed = pytest.importorskip("distributed")
    local = run_batch([archives], **cell, out_dir=tmp_path / "local", workers=2, task=count_points)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False,
                                  protocol="tcp", host="127.0.0.1", dashboard_address=None) as lc:
        assert lc.scheduler_address.startswith("tcp://127.0.0.1:")
        remote = run_batch([archives], **cell, out_dir=tmp_path / "dask", task=count_points,
                           scheduler=lc.scheduler_address)
    assert comparable(remote) == comparable(local)
    assert sum(r["status"] == "failed" for r in remote.to_pylist()) == 3
    for row in remote.to_pylist():  # results streamed back into DIR
        assert (tmp_path / "dask" / "archives" / row["result_dir"] / "record.json").is_file()


def test_concurrent_batch_on_the_same_folder_is_refused(archives, cell, tmp_path) -> None:
    from cvrepair_rs.batch import _exclusive

    out = tmp_path / "out"
    with _exclusive(out), pytest.raises(InputError, match="another cvrepair batch"):
        run_batch([archives], **cell, out_dir=out, workers=0, task=count_points)


def test_bad_arguments_are_refused(archives, cell, tmp_path) -> None:
    with pytest.raises(InputError, match="CAD mesh file not found"):
        run_batch([archives], calibration=cell["calibration"], cad=tmp_path / "nope.stl",
                  out_dir=tmp_path / "o", task=count_points)
    with pytest.raises(InputError, match="unknown section"):
        run_batch([archives], **cell, out_dir=tmp_path / "o", task=count_points,
                  params={"idenitfy": {}})
    with pytest.raises(InputError, match="workers must be >= 0"):
        run_batch([archives], **cell, out_dir=tmp_path / "o", task=count_points, workers=-1)


@pytest.mark.slow
def test_dask_worker_killed_midtask_is_rescheduled(archives, cell, tmp_path) -> None:
    distributed = pytest.importorskip("distributed")
    (archives / "part_02.h5").rename(archives / "part_02_victim.h5")
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                                  protocol="tcp", host="127.0.0.1", dashboard_address=None,
                                  silence_logs=50) as lc:
        table = run_batch([archives], **cell, out_dir=tmp_path / "dask", task=kill_once,
                          scheduler=lc.scheduler_address)
    rows = {Path(r["path"]).name: r for r in table.to_pylist()}
    assert (archives / "part_02_victim.h5.killed").exists()  # the worker process really died
    victim = rows["part_02_victim.h5"]
    assert victim["status"] == "ok"
    assert victim["n_points"] == expected_points(archives / "part_02_victim.h5")
    assert sum(r["status"] == "ok" for r in rows.values()) == 6
    pids = {r["worker"] for r in rows.values()}
    assert len(pids) >= 2, "the nanny should have restarted the worker in a new process"


def test_unreadable_archive_is_a_failed_row_retried_on_rerun(archives, cell, tmp_path,
                                                           monkeypatch) -> None:
    import cvrepair_rs.batch as batch

    real_hash = batch.file_sha256

    def flaky_hash(path):
        if Path(path).name == "part_03.h5":
            raise PermissionError(13, "Permission denied", str(path))
        return real_hash(path)

    monkeypatch.setattr(batch, "file_sha256", flaky_hash)
    out = tmp_path / "out"
    first = run_batch([archives], **cell, out_dir=out, workers=0, task=count_points)
    row = [r for r in first.to_pylist() if r["path"].endswith("part_03.h5")][0]
    assert row["status"] == "failed" and row["error_type"] == "PermissionError"
    assert "part_03.h5: cannot read the archive" in row["error"] and row["content_sha256"] == ""
    monkeypatch.setattr(batch, "file_sha256", real_hash)  # the file became readable
    second = run_batch([archives], **cell, out_dir=out, workers=0, task=count_points)
    row = [r for r in second.to_pylist() if r["path"].endswith("part_03.h5")][0]
    assert row["status"] == "ok" and row["n_points"] == expected_points(archives / "part_03.h5")
    assert len(second) == len(first) == 9
