"""The batch never stops for one archive and never ends in a traceback: an archive whose result
cannot be written (NaN, a Rust panic, a metric of the wrong type) is a failed row and the table is
still written; the CAD, the calibration and the scheduler are checked before anything runs; a
rerun into an existing folder keeps the earlier archives in the table (or replaces the table
with --replace); Ctrl-C ends a batch cleanly and a SIGKILLed batch leaves no worker behind."""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import trimesh

import cvrepair_rs
from cvrepair_rs import ArchiveError, CalibrationError, CvRepairError, InputError
from cvrepair_rs.batch import ArchiveResult, BatchSettings, read_records, run_batch

sys.path.insert(0, str(Path(__file__).parent))
from test_batch_core import (cell, count_points, expected_points,  # noqa: E402,F401
                             write_standin)

TESTS = Path(__file__).parent
# Subprocesses import the package this test imported (the installed one in a clean install,
# where the checkout's python/ folder has no native module), not the checkout's folder.
PYTHON_PATH = str(Path(cvrepair_rs.__file__).resolve().parents[1])


class FakePanic(BaseException):
    """Stands for pyo3's PanicException, which derives from BaseException, not Exception."""


def nan_or_panic(path: str, settings: BatchSettings) -> ArchiveResult:
    """Stand-in task: part_02 yields a NaN deep inside its defects.json (as identify does with a
    CAD that is not watertight), part_03 a 'panic', part_04 a metric that fits no column."""
    result = count_points(path, settings)
    name = Path(path).name
    if name == "part_02.h5":
        result.files["defects.json"]["defects"].append({"kind": "excess", "max_height_mm": math.nan})
    elif name == "part_03.h5":
        raise FakePanic("index out of bounds: the len is 3 but the index is 7")
    elif name == "part_04.h5":
        result.n_points = "many"  # type: ignore[assignment]
    return result



def make_scans(folder: Path, seeds: range) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for i in seeds:
        write_standin(folder / f"part_{i:02d}.h5", seed=i)
    return folder


# ---------------------------------------------------------------------------------------------
# One archive's failure never stops the others or the table
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("workers", [0, 2])
def test_unwritable_results_and_panics_are_failed_rows_and_the_table_is_written(
        cell, tmp_path, workers) -> None:
    scans = make_scans(tmp_path / "scans", range(6))
    out = tmp_path / "out"
    table = run_batch([scans], **cell, out_dir=out, workers=workers, task=nan_or_panic)
    rows = {Path(r["path"]).name: r for r in table.to_pylist()}
    assert len(rows) == 6
    nan_row, panic_row, type_row = rows["part_02.h5"], rows["part_03.h5"], rows["part_04.h5"]
    assert nan_row["status"] == "failed" and nan_row["error_type"] == "ResultFileError"
    assert "defects.json would hold NaN or Infinity at defects[" in nan_row["error"]
    assert "max_height_mm" in nan_row["error"] and "part_02.h5" in nan_row["error"]
    assert not (out / "archives" / nan_row["result_dir"] / "defects.json").exists()
    assert panic_row["status"] == "failed" and panic_row["error_type"] == "FakePanic"
    assert "index out of bounds" in panic_row["error"]
    assert type_row["status"] == "failed" and type_row["error_type"] == "TypeError"
    assert "n_points = 'many'" in type_row["error"]
    for name in ("part_00.h5", "part_01.h5", "part_05.h5"):
        assert rows[name]["status"] == "ok"
        assert rows[name]["n_points"] == expected_points(scans / name)
    assert pq.read_table(out / "results.parquet").num_rows == 6
    assert len((out / "results.csv").read_text().splitlines()) == 7


@pytest.fixture(scope="module")
def real_line(simulated, tmp_path_factory) -> dict[str, Path]:
    """Three clay-lump pipes, a calibration.json of the simulator's true poses, the pipe CAD and
    the same CAD with its first half of triangles removed (not watertight: on seed 2 the signed
    distance of a segment's points is NaN, so its max_height_mm is NaN)."""
    from cvrepair_rs.archive import read_scan
    from cvrepair_rs.calibrate import FORMAT, VERSION
    from cvrepair_rs.io import write_json

    root = tmp_path_factory.mktemp("robust_line")
    scans = root / "scans"
    scans.mkdir()
    for seed in range(3):
        shutil.copy(simulated("clay_lump", seed=seed) / "clay_lump.h5", scans / f"pipe_{seed}.h5")
    scan = read_scan(scans / "pipe_0.h5", load_truth=True)
    write_json(root / "calibration.json", {
        "format": FORMAT, "version": VERSION,
        "T_table_stage": np.asarray(scan.truth["T_table_stage"]).tolist(),
        "T_stage_part0": np.asarray(scan.T_stage_part0_nominal).tolist(),
        "mounts": {scan.mount: {"T_table_laser": np.asarray(scan.truth["T_table_laser"]).reshape(-1, 4, 4).tolist()}},
    })
    cad = simulated("clay_lump", seed=0) / "pipe.stl"
    mesh = trimesh.load(cad, force="mesh")
    half = trimesh.Trimesh(mesh.vertices, mesh.faces[len(mesh.faces) // 2:], process=False)
    half.export(root / "half.stl")
    return {"root": root, "scans": scans, "calibration": root / "calibration.json", "cad": cad,
            "half": root / "half.stl"}


def test_a_cad_that_fails_one_archive_never_stops_the_batch(real_line, tmp_path) -> None:
    """With the real pipeline. The CAD is either refused up front (when the CAD reader checks
    watertightness) or every archive gets its row, the failing one a failed row, and the table
    is written; never an abort with no table."""
    out = tmp_path / "out"
    try:
        table = run_batch([real_line["scans"]], calibration=real_line["calibration"],
                          cad=real_line["half"], out_dir=out, workers=1)
    except CvRepairError as exc:  # refused before any archive ran
        assert "half.stl" in str(exc)
        assert not (out / "archives").exists()
        return
    rows = {Path(r["path"]).name: r for r in table.to_pylist()}
    assert sorted(rows) == ["pipe_0.h5", "pipe_1.h5", "pipe_2.h5"]
    assert pq.read_table(out / "results.parquet").num_rows == 3
    for row in rows.values():
        if row["status"] == "ok":
            assert row["max_height_mm"] is not None and math.isfinite(row["max_height_mm"])
            assert (out / "archives" / row["result_dir"] / "defects.json").is_file()
        else:
            assert row["error_type"] and row["error"]
            assert not (out / "archives" / row["result_dir"] / "defects.json").exists()
    # Today identify gives seed 2 a NaN max_height_mm with this CAD: a failed row saying so, not
    # a crash of the runner. (Should identify learn to exclude the unreliable-sign regions, the
    # row may become ok, with finite figures, as checked above.)
    if rows["pipe_2.h5"]["status"] != "ok":
        assert "NaN" in rows["pipe_2.h5"]["error"], rows["pipe_2.h5"]


# ---------------------------------------------------------------------------------------------
# A rerun into an existing --out: the table keeps the earlier archives, --replace replaces it
# ---------------------------------------------------------------------------------------------


def test_rerun_with_other_inputs_keeps_the_earlier_archives_in_the_table(cell, tmp_path) -> None:
    from cvrepair_rs.batch import input_rows

    day1 = make_scans(tmp_path / "day1", range(0, 6))
    day2 = make_scans(tmp_path / "day2", range(6, 9))
    out = tmp_path / "out"
    first = run_batch([day1], **cell, out_dir=out, workers=0, task=count_points)
    assert first.num_rows == input_rows(first) == 6
    second = run_batch([day2], **cell, out_dir=out, workers=0, task=count_points)
    paths = second.column("path").to_pylist()
    # this run's inputs first, in input order, then the earlier run's archives, by path
    assert paths == [str(day2 / f"part_{i:02d}.h5") for i in range(6, 9)] + sorted(
        str(day1 / f"part_{i:02d}.h5") for i in range(6))
    assert input_rows(second) == 3
    on_disk = pq.read_table(out / "results.parquet")
    assert on_disk.equals(second) and input_rows(on_disk) == 3
    assert len((out / "results.csv").read_text().splitlines()) == 1 + 9
    earlier = {r["path"]: r for r in first.to_pylist()}
    for row in second.to_pylist()[3:]:  # the earlier rows are the earlier results, untouched
        assert row == earlier[row["path"]]
    # an archive of day 1 named again is this run's row (once), not an earlier one as well
    third = run_batch([day1 / "part_02.h5", day2], **cell, out_dir=out, workers=0,
                      task=count_points)
    paths = third.column("path").to_pylist()
    assert len(paths) == len(set(paths)) == 9 and paths[0] == str(day1 / "part_02.h5")
    assert input_rows(third) == 4

    # --replace: a table of these inputs only; the records stay and a later run brings them back
    replaced = run_batch([day2], **cell, out_dir=out, workers=0, task=count_points, replace=True)
    assert replaced.column("path").to_pylist() == [str(day2 / f"part_{i:02d}.h5") for i in range(6, 9)]
    assert pq.read_table(out / "results.parquet").num_rows == 3
    assert len(read_records(out)) == 9
    again = run_batch([day2], **cell, out_dir=out, workers=0, task=count_points)
    assert again.num_rows == 9


def test_cli_rerun_says_the_table_keeps_earlier_archives(real_line, tmp_path) -> None:
    from typer.testing import CliRunner

    from cvrepair_rs.cli import app

    out = tmp_path / "out"
    base = ["--calibration", str(real_line["calibration"]), "--cad", str(real_line["cad"]),
            "--out", str(out), "--workers", "0"]
    runner = CliRunner()
    first = runner.invoke(app, ["batch", str(real_line["scans"] / "pipe_0.h5"), *base])
    assert first.exit_code == 0, first.output
    second = runner.invoke(app, ["batch", str(real_line["scans"] / "pipe_1.h5"), *base])
    assert second.exit_code == 0, second.output
    text = " ".join(second.output.split())
    assert "1 archives: 1 ok, 0 failed" in text
    assert "the table also holds 1 archives of earlier runs" in text
    assert pq.read_table(out / "results.parquet").num_rows == 2
    third = runner.invoke(app, ["batch", str(real_line["scans"] / "pipe_1.h5"), *base, "--replace"])
    assert third.exit_code == 0, third.output
    assert "earlier runs" not in third.output
    assert pq.read_table(out / "results.parquet").column("path").to_pylist() == [
        str(real_line["scans"] / "pipe_1.h5")]


# ---------------------------------------------------------------------------------------------
# The CAD, the calibration and the scheduler are checked before anything runs
# ---------------------------------------------------------------------------------------------


def _cli(args: list[str], timeout: float = 120) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": PYTHON_PATH, "COLUMNS": "200"}
    return subprocess.run([sys.executable, "-m", "cvrepair_rs.cli", *args], capture_output=True,
                          text=True, timeout=timeout, env=env)


@pytest.mark.parametrize("case", ["garbage", "no_triangles", "nan_vertex", "flat"])
def test_a_bad_cad_is_one_error_before_any_archive(real_line, tmp_path, case) -> None:
    cad = tmp_path / "bad.stl"
    if case == "garbage":
        cad = tmp_path / "bad.obj"
        cad.write_text("this is not a mesh\n")
    elif case == "no_triangles":
        cad.write_text("solid p\nendsolid p\n")
    else:
        mesh = trimesh.load(real_line["cad"], force="mesh")
        vertices = np.array(mesh.vertices)
        if case == "nan_vertex":
            vertices[5] = np.nan
        else:
            vertices[:, 2] = 0.0
            vertices[:, 1] = 0.0  # every triangle on a line: zero area
        trimesh.Trimesh(vertices, mesh.faces, process=False).export(cad)
    out = tmp_path / "out"
    res = _cli(["batch", str(real_line["scans"]), "--calibration", str(real_line["calibration"]),
                "--cad", str(cad), "--out", str(out), "--workers", "0"])
    assert res.returncode == 2, res.stderr
    assert "Traceback" not in res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: InputError: ")
    assert str(cad) in lines[0] and "--cad" in lines[0]
    assert not (out / "archives").exists()


def test_a_calibration_batch_cannot_use_is_one_error_before_any_archive(real_line, tmp_path) -> None:
    calib = json.loads(real_line["calibration"].read_text())
    calib["radius_nominal_mm"] = "25 mm"
    bad = tmp_path / "calibration.json"
    bad.write_text(json.dumps(calib))
    # The shared calibration reader refuses the malformed field before batch's own checks run.
    with pytest.raises(ArchiveError, match=r"calibration.json:radius_nominal_mm: expected a finite number, got '25 mm'"):
        run_batch([real_line["scans"]], calibration=bad, cad=real_line["cad"],
                  out_dir=tmp_path / "out", workers=0)
    calib["radius_nominal_mm"], calib["standard_part"] = 25.0, ["standard_cylinder"]
    bad.write_text(json.dumps(calib))
    with pytest.raises(ArchiveError, match=r"standard_part: expected the standard part's name \(a string\)"):
        run_batch([real_line["scans"]], calibration=bad, cad=real_line["cad"],
                  out_dir=tmp_path / "out", workers=0)
    assert not (tmp_path / "out" / "archives").exists()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_malformed_or_unreachable_scheduler_is_a_clear_error(cell, tmp_path) -> None:
    scans = make_scans(tmp_path / "scans", range(2))
    for address, phrase in (("not a url", "not a Dask scheduler address"),
                            ("tcp://127.0.0.1", "missing port"),
                            ("foo://host:1", "unknown protocol 'foo'")):
        with pytest.raises(InputError, match=phrase):
            run_batch([scans], **cell, out_dir=tmp_path / "o", task=count_points,
                      scheduler=address)
    # nothing listens on that port: refused after the bounded wait, not hanging, no traceback
    address = f"tcp://127.0.0.1:{_free_port()}"
    t0 = time.monotonic()
    with pytest.raises(InputError, match=rf"--scheduler {address}: no Dask scheduler answered "
                                         r"within 2 s"):
        run_batch([scans], **cell, out_dir=tmp_path / "o", task=count_points, scheduler=address,
                  scheduler_timeout_s=2.0)
    assert time.monotonic() - t0 < 15
    assert not (tmp_path / "o").exists()  # refused before the output folder was touched


def test_cli_scheduler_errors_exit_2_without_traceback(real_line, tmp_path) -> None:
    base = ["batch", str(real_line["scans"]), "--calibration", str(real_line["calibration"]),
            "--cad", str(real_line["cad"]), "--out", str(tmp_path / "o")]
    res = _cli([*base, "--scheduler", "not a url"])
    assert res.returncode == 2 and "Traceback" not in res.stderr, res.stderr
    assert "error: InputError: --scheduler 'not a url': not a Dask scheduler address" in res.stderr
    port = _free_port()
    res = _cli([*base, "--scheduler", f"tcp://127.0.0.1:{port}", "--scheduler-timeout-s", "1"])
    assert res.returncode == 2 and "Traceback" not in res.stderr, res.stderr
    assert "no Dask scheduler answered within 1 s" in " ".join(res.stderr.split())


# ---------------------------------------------------------------------------------------------
# Ctrl-C and SIGKILL
# ---------------------------------------------------------------------------------------------


def _group_members(pgid: int) -> list[tuple[int, str]]:
    """Processes (pid, command line) whose process group is ``pgid``."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            cmd = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2:].split()
        if fields[0] != "Z" and int(fields[2]) == pgid:
            found.append((int(entry.name), cmd))
    return found


def _wait_gone(pgid: int, timeout: float) -> list[tuple[int, str]]:
    deadline = time.monotonic() + timeout
    while (left := _group_members(pgid)) and time.monotonic() < deadline:
        time.sleep(0.1)
    return left


def _kill_group(pgid: int) -> None:
    try:
        os.killpg(pgid, signal.SIGKILL)
    except ProcessLookupError:
        pass


@pytest.mark.parametrize("moment", ["forkserver_starting", "workers_starting"])
def test_ctrl_c_in_the_first_seconds_ends_cleanly_and_the_rerun_finishes(real_line, tmp_path,
                                                                         moment) -> None:
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "cvrepair_rs.cli", "batch", str(real_line["scans"]),
           "--calibration", str(real_line["calibration"]), "--cad", str(real_line["cad"]),
           "--out", str(out), "--workers", "2"]
    env = {**os.environ, "PYTHONPATH": PYTHON_PATH, "COLUMNS": "200"}
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env)
    try:
        deadline = time.monotonic() + 60

        def started() -> bool:
            members = _group_members(proc.pid)
            if moment == "forkserver_starting":  # it imports site, then the preload modules
                return any("multiprocessing.forkserver" in cmd for _, cmd in members)
            return len(members) >= 5  # batch, resource tracker, forkserver, two workers in init

        while not started():
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "batch did not start"
            time.sleep(0.005)
        members = _group_members(proc.pid)
        os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C in a terminal does: the whole group
        _, stderr = proc.communicate(timeout=60)
        assert proc.returncode == 130, stderr
        assert "Traceback" not in stderr and "KeyboardInterrupt" not in stderr, stderr
        text = " ".join(stderr.split())
        assert "interrupted" in text and "rerun the same command to finish the batch" in text
        assert _wait_gone(proc.pid, 5) == [], f"left running (of {members})"
    finally:
        _kill_group(proc.pid)
    manifest = json.loads((out / "batch.json").read_text())
    assert manifest["runs"][-1]["interrupted"] is True and manifest["runs"][-1]["finished"] is False
    table = pq.read_table(out / "results.parquet")  # written, with what had finished (if any)
    done = read_records(out)
    assert table.num_rows == len(done) < 3
    if moment != "workers_starting":
        return
    rerun = _cli(cmd[3:], timeout=300)
    assert rerun.returncode == 0, rerun.stderr
    assert pq.read_table(out / "results.parquet").num_rows == 3
    for name, rec in done.items():  # what finished before the Ctrl-C was not redone
        assert read_records(out)[name]["finished_utc"] == rec["finished_utc"]


KILL_SCRIPT = textwrap.dedent("""
    import sys
    sys.path.insert(0, {tests!r})
    from test_batch_core import count_points
    from cvrepair_rs.batch import run_batch

    if __name__ == "__main__":
        run_batch([{scans!r}], calibration={calib!r}, cad={cad!r}, out_dir={out!r}, workers=2,
                  task=count_points, params={{"identify": {{"delay_s": 3.0}}}})
""")


def test_sigkill_of_the_batch_leaves_no_forkserver_or_worker_running(cell, tmp_path) -> None:
    scans = make_scans(tmp_path / "scans", range(6))
    script = tmp_path / "run.py"
    script.write_text(KILL_SCRIPT.format(tests=str(TESTS), scans=str(scans),
                                         calib=str(cell["calibration"]), cad=str(cell["cad"]),
                                         out=str(tmp_path / "out")))
    env = {**os.environ, "PYTHONPATH": PYTHON_PATH}
    proc = subprocess.Popen([sys.executable, str(script)], start_new_session=True,
                            stderr=subprocess.PIPE, env=env)
    try:
        deadline = time.monotonic() + 60
        # the batch, the forkserver, the resource tracker and two workers busy on a slow task
        while len(_group_members(proc.pid)) < 5:
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() < deadline, _group_members(proc.pid)
            time.sleep(0.05)
        time.sleep(0.5)
        os.kill(proc.pid, signal.SIGKILL)  # the batch's main process only
        proc.wait(timeout=10)
        left = _wait_gone(proc.pid, 5)
        assert left == [], f"still running after the batch was killed: {left}"
    finally:
        _kill_group(proc.pid)
        proc.stderr.close()


def test_an_unusable_out_folder_is_refused_before_any_archive(cell, tmp_path) -> None:
    scans = make_scans(tmp_path / "scans", range(2))
    a_file = tmp_path / "results.txt"
    a_file.write_text("not a folder")
    with pytest.raises(InputError, match=r"results.txt: --out must be a folder"):
        run_batch([scans], **cell, out_dir=a_file, workers=0, task=count_points)
    with pytest.raises(InputError, match=r"--out cannot be written \(NotADirectoryError"):
        run_batch([scans], **cell, out_dir=a_file / "sub", workers=0, task=count_points)
    assert a_file.read_text() == "not a folder"


_FORKSERVER_PROBE = """
import socket, sys, time
import multiprocessing.forkserver as fs
if sys.argv[1] == "quiet":
    fs.set_forkserver_preload(["cvrepair_rs._forkserver_quiet"])
fs.ensure_running()
s = socket.socket(socket.AF_UNIX)
s.connect(fs._forkserver._forkserver_address)
s.close()  # what a batch interrupted while requesting a worker leaves the forkserver
time.sleep(1.5)
"""


def test_the_forkserver_ends_without_a_traceback_when_a_worker_request_is_cut_off():
    """A Ctrl-C while the batch is connecting to the forkserver for a worker closes the connection
    before the worker's file descriptors are sent: the stdlib forkserver then dies of EOFError
    and prints its traceback under the batch's message (seen once in the Ctrl-C test above, a
    narrow race). With the batch's preload it ends silently; without it the traceback appears
    (the control run)."""
    env = {**os.environ, "PYTHONPATH": PYTHON_PATH}
    runs = {mode: subprocess.run([sys.executable, "-c", _FORKSERVER_PROBE, mode], env=env, capture_output=True,
                                 text=True, timeout=60) for mode in ("quiet", "plain")}
    assert "EOFError" in runs["plain"].stderr, runs["plain"].stderr
    assert runs["quiet"].returncode == 0 and "Traceback" not in runs["quiet"].stderr, runs["quiet"].stderr
