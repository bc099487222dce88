"""The Rust example program `identify` (rust/cvrepair/examples/identify.rs, cargo feature `hdf5`)
writes the same defects.json as `cvrepair identify` on a simulated clay-lump scan, and refuses
bad input the way the CLI does.

The binary is the one `scripts/test.sh` builds (`cargo test --release --workspace --features
cvrepair/hdf5` compiles the examples); when it is missing it is built here.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from cvrepair_rs import archive, io
from cvrepair_rs.cli import app

ROOT = Path(__file__).resolve().parents[1]

#: Numbers of the two defects.json must agree to this (absolute mm / mm^2 / mm^3 plus relative):
#: both run the same crate on the same float32 profiles; ICP's parallel reductions differ in the
#: last bits between runs (registration entries differ by ~1e-11 relative), nothing else.
ABS_TOL = 1e-9
REL_TOL = 1e-7

#: Keys whose values differ by design: the files each program writes beside defects.json (the
#: example writes the defect point clouds only, not the PNG maps, deviation.ply or the npz grid).
DIFFERENT_BY_DESIGN = {"files"}


def example_binary() -> Path:
    target = Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target"))
    exe = target / "release" / "examples" / "identify"
    # cargo is asked even when the binary exists: an example built from older sources would be
    # compared against the current Python package (a no-op when it is up to date)
    if shutil.which("cargo") is not None:
        subprocess.run(["cargo", "build", "--release", "-p", "cvrepair", "--features", "hdf5", "--example", "identify"],
                       cwd=ROOT, check=True, timeout=3000)
    elif not exe.exists():
        pytest.skip("cargo is not installed: the Rust example cannot be built")
    return exe


def compare(py, rs, path="", out=None):
    """Every difference between two JSON documents beyond the tolerances, as readable lines."""
    out = [] if out is None else out
    if isinstance(py, dict) and isinstance(rs, dict):
        if set(py) != set(rs):
            out.append(f"{path}: keys only in Python {sorted(set(py) - set(rs))}, only in Rust {sorted(set(rs) - set(py))}")
        for k in sorted(set(py) & set(rs)):
            if not (path == "" and k in DIFFERENT_BY_DESIGN):
                compare(py[k], rs[k], f"{path}.{k}", out)
    elif isinstance(py, list) and isinstance(rs, list):
        if len(py) != len(rs):
            out.append(f"{path}: {len(py)} items in Python, {len(rs)} in Rust")
        for i, (a, b) in enumerate(zip(py, rs)):
            compare(a, b, f"{path}[{i}]", out)
    elif isinstance(py, (int, float)) and isinstance(rs, (int, float)) and not isinstance(py, bool):
        if not math.isclose(py, rs, rel_tol=REL_TOL, abs_tol=ABS_TOL):
            out.append(f"{path}: {py!r} (Python) vs {rs!r} (Rust)")
    elif py != rs:
        out.append(f"{path}: {str(py)[:80]!r} (Python) vs {str(rs)[:80]!r} (Rust)")
    return out


@pytest.fixture(scope="module")
def clay_lump(simulated, tmp_path_factory):
    folder = simulated("clay_lump", seed=0)
    scan = archive.read_scan(folder / "clay_lump.h5", load_truth=True)
    work = tmp_path_factory.mktemp("rust_example")
    calib = work / "calibration.json"
    io.write_json(calib, {"T_table_stage": scan.truth["T_table_stage"],
                          "mounts": {scan.mount: {"T_table_laser": scan.truth["T_table_laser"]}}})
    return folder, scan, calib, work


def test_the_rust_example_writes_the_defects_json_of_cvrepair_identify(clay_lump):
    folder, scan, calib, work = clay_lump
    archive_path, cad = folder / "clay_lump.h5", folder / "pipe.stl"
    r = CliRunner().invoke(app, ["identify", str(archive_path), "--calibration", str(calib), "--cad", str(cad),
                                 "--out", str(work / "py")])
    assert r.exit_code == 0, r.output
    run = subprocess.run([str(example_binary()), str(archive_path), "--calibration", str(calib), "--cad", str(cad),
                          "--out", str(work / "rs")], capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr
    py = json.loads((work / "py" / "defects.json").read_text())
    rs = json.loads((work / "rs" / "defects.json").read_text())
    assert compare(py, rs) == []
    # against the simulator's truth: one excess lump where it was put, with its volume
    (d,) = rs["defects"]
    assert d["kind"] == "excess"
    assert np.linalg.norm(np.array(d["centroid_mm"]) - scan.truth["defect_centroid_P"][0]) < 0.3
    assert abs(d["volume_mm3"] - scan.truth["defect_volume_mm3"][0]) < 0.05 * scan.truth["defect_volume_mm3"][0]
    assert rs["registration"]["poses"]["T_table_laser"] == f"calibration (mount '{scan.mount}')"
    # each defect's points are written beside it, as its point_cloud names them
    ply = (work / "rs" / d["point_cloud"]).read_bytes()
    assert ply.startswith(b"ply\nformat binary_little_endian 1.0\n")
    header, _, body = ply.partition(b"end_header\n")
    assert f"element vertex {d['n_points']}".encode() in header and len(body) == d["n_points"] * 28
    assert rs["files"] == [d["point_cloud"]]


def test_the_rust_example_reads_the_params_file_of_cvrepair_identify(clay_lump, tmp_path):
    """The same --params file (the [identify] section with [identify.icp], as JSON) gives the same
    defects.json from both programs, and it takes effect: a seed threshold above the lump's
    height leaves no defect."""
    folder, scan, calib, work = clay_lump
    archive_path, cad = folder / "clay_lump.h5", folder / "pipe.stl"
    params = tmp_path / "params.json"
    params.write_text(json.dumps({"identify": {"k_sigma": 6.0, "grow_k_sigma": 2.5,
                                               "icp": {"max_iterations": 40, "normal_compatibility_deg": 40.0,
                                                       "max_points": 20000, "per_point_distances": False}}}))
    r = CliRunner().invoke(app, ["identify", str(archive_path), "--calibration", str(calib), "--cad", str(cad),
                                 "--params", str(params), "--out", str(tmp_path / "py")])
    assert r.exit_code == 0, r.output
    run = subprocess.run([str(example_binary()), str(archive_path), "--calibration", str(calib), "--cad", str(cad),
                          "--params", str(params), "--out", str(tmp_path / "rs")], capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr
    py = json.loads((tmp_path / "py" / "defects.json").read_text())
    rs = json.loads((tmp_path / "rs" / "defects.json").read_text())
    assert compare(py, rs) == []
    high = tmp_path / "high.json"
    high.write_text(json.dumps({"identify": {"k_sigma": 1e4}}))
    run = subprocess.run([str(example_binary()), str(archive_path), "--calibration", str(calib), "--cad", str(cad),
                          "--params", str(high), "--out", str(tmp_path / "rs_high")], capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr
    assert json.loads((tmp_path / "rs_high" / "defects.json").read_text())["defects"] == []


def test_the_rust_example_refuses_bad_input_as_the_cli_does(clay_lump, tmp_path):
    folder, scan, calib, work = clay_lump
    exe = example_binary()

    def run(*args):
        return subprocess.run([str(exe), *map(str, args)], capture_output=True, text=True, timeout=120)

    r = run(folder / "clay_lump.h5", "--out", tmp_path / "o")
    assert r.returncode == 2 and r.stderr.startswith("error: InputError: --calibration: missing"), r.stderr
    io.write_json(tmp_path / "c.json", {"T_table_stage": np.eye(4), "mounts": {"other mount": {"T_table_laser": np.eye(4)[None]}}})
    r = run(folder / "clay_lump.h5", "--calibration", tmp_path / "c.json", "--out", tmp_path / "o")
    assert r.returncode == 2 and "error: CalibrationError:" in r.stderr and "no entry for mount 'longitudinal'" in r.stderr, r.stderr
    (tmp_path / "c2.json").write_text(json.dumps({"format": "cvrepair.handeye", "T_table_stage": np.eye(4).tolist(), "mounts": {}}))
    r = run(folder / "clay_lump.h5", "--calibration", tmp_path / "c2.json", "--out", tmp_path / "o")
    assert r.returncode == 2 and "error: ArchiveError:" in r.stderr and "that is a handeye.json" in r.stderr, r.stderr
    (tmp_path / "trunc.h5").write_bytes((folder / "clay_lump.h5").read_bytes()[:5000])
    r = run(tmp_path / "trunc.h5", "--calibration", calib, "--out", tmp_path / "o")
    assert r.returncode == 2 and "error: ArchiveError:" in r.stderr and "trunc.h5" in r.stderr, r.stderr
    (tmp_path / "typo.json").write_text(json.dumps({"identify": {"icp": {"rotation_tolerance": 1e-5}}}))
    r = run(folder / "clay_lump.h5", "--calibration", calib, "--params", tmp_path / "typo.json", "--out", tmp_path / "o")
    assert r.returncode == 2 and "typo.json" in r.stderr and "unknown field `rotation_tolerance`" in r.stderr, r.stderr
    (tmp_path / "p.toml").write_text("[identify]\nk_sigma = 5.0\n")
    r = run(folder / "clay_lump.h5", "--calibration", calib, "--params", tmp_path / "p.toml", "--out", tmp_path / "o")
    assert r.returncode == 2 and "p.toml" in r.stderr and "as JSON" in r.stderr, r.stderr
    assert not (tmp_path / "o").exists()


def _big_endian_copy(src: Path, dst: Path) -> None:
    """``src`` rewritten with every multi-byte numeric dataset stored big-endian (as a tool on a
    big-endian host, or one that asks for it, writes them); groups, attributes and values kept."""
    import h5py

    with h5py.File(src, "r") as fin, h5py.File(dst, "w") as fout:
        fout.attrs.update(dict(fin.attrs))

        def copy(name, obj):
            if isinstance(obj, h5py.Group):
                g = fout.require_group(name)
                g.attrs.update(dict(obj.attrs))
                return
            data = obj[()]
            dt = obj.dtype
            if dt.kind in "iuf" and dt.itemsize > 1:
                dt = dt.newbyteorder(">")
            ds = fout.create_dataset(name, data=np.asarray(data, dtype=dt), dtype=dt)
            ds.attrs.update(dict(obj.attrs))

        fin.visititems(copy)


def test_a_big_endian_archive_reads_the_same_in_python_and_rust(clay_lump, tmp_path):
    """The contract names each dataset's type (float32 profiles, float64 poses...), not its byte
    order; HDF5 records the order, so both readers take either and convert."""
    import h5py

    folder, scan, calib, work = clay_lump
    src, cad = folder / "clay_lump.h5", folder / "pipe.stl"
    big = tmp_path / "clay_lump_be.h5"
    _big_endian_copy(src, big)
    with h5py.File(big, "r") as f:
        assert f["profiles/z"].dtype.byteorder == ">" and f["scanner/T_table_laser"].dtype.byteorder == ">"
    a, b = archive.read_scan(src), archive.read_scan(big)
    for name in ("x", "z", "theta", "t", "station"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
        assert getattr(b, name).dtype.isnative, name
    outs = {}
    for tag, path in (("le", src), ("be", big)):
        run = subprocess.run([str(example_binary()), str(path), "--calibration", str(calib), "--cad", str(cad),
                              "--out", str(tmp_path / tag)], capture_output=True, text=True, timeout=600)
        assert run.returncode == 0, run.stderr
        outs[tag] = json.loads((tmp_path / tag / "defects.json").read_text())
    outs["be"]["source"]["archive"] = outs["le"]["source"]["archive"] = None  # the file names differ by design
    assert compare(outs["le"], outs["be"]) == []
