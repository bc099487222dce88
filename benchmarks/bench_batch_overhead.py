"""Cost of the batch machinery itself: archives per minute on tiny archives with a trivial task
(read one dataset), so that hashing, records, the table, the pool and Dask dominate.

    python benchmarks/bench_batch_overhead.py [--archives 200]

Compared with a plain loop calling the same task; the difference per archive is what the batch
adds to every real archive (which takes seconds), and should stay in the milliseconds.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np

from cvrepair_rs.batch import ArchiveResult, BatchSettings, make_settings, run_batch


def tiny_task(path: str, settings: BatchSettings) -> ArchiveResult:
    """Count the valid points of one small archive."""
    with h5py.File(path, "r") as f:
        n = int(np.isfinite(f["profiles/x"][...]).sum())
    return ArchiveResult(n_points=n, files={"defects.json": {"frame": "part", "defects": []}})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--archives", type=int, default=200)
    args = ap.parse_args()
    root = Path(tempfile.mkdtemp(prefix="bench_batch_overhead_"))
    scans = root / "scans"
    scans.mkdir()
    rng = np.random.default_rng(0)
    for i in range(args.archives):
        with h5py.File(scans / f"a{i:05d}.h5", "w") as f:
            f.create_dataset("profiles/x", data=rng.normal(size=(100, 64)).astype(np.float32))
    eye = np.eye(4).tolist()  # the least calibration.json that load_calibration accepts
    (root / "calibration.json").write_text(json.dumps(
        {"format": "cvrepair.calibration", "version": 1, "T_table_stage": eye,
         "T_stage_part0": eye, "mounts": {"longitudinal": {"T_table_laser": [eye]}}}))
    (root / "part.stl").write_text("solid p\nendsolid p\n")
    cell = {"calibration": root / "calibration.json", "cad": root / "part.stl"}

    settings = make_settings(**cell, task=tiny_task)
    t0 = time.perf_counter()
    for p in sorted(scans.glob("*.h5")):
        tiny_task(str(p), settings)
    loop = time.perf_counter() - t0
    print(f"{args.archives} tiny archives; plain loop {loop:6.2f} s "
          f"({args.archives / loop * 60:8.0f} archives/min)")
    runs = [("in process (--workers 0)", {"workers": 0}), ("--workers 1", {"workers": 1}),
            ("--workers 2", {"workers": 2})]
    try:
        from distributed import LocalCluster
    except ImportError:
        LocalCluster = None
    for label, kw in runs:
        t0 = time.perf_counter()
        run_batch([scans], **cell, out_dir=root / label.replace(" ", "_"), task=tiny_task, **kw)
        wall = time.perf_counter() - t0
        t0 = time.perf_counter()
        run_batch([scans], **cell, out_dir=root / label.replace(" ", "_"), task=tiny_task, **kw)
        rerun = time.perf_counter() - t0
        print(f"batch {label:26s} {wall:6.2f} s ({args.archives / wall * 60:8.0f} archives/min, "
              f"+{(wall - loop) / args.archives * 1e3:5.1f} ms/archive over the loop); "
              f"rerun with all done {rerun:5.2f} s")
    if LocalCluster is not None:
        with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                          dashboard_address=None, silence_logs=50) as lc:
            t0 = time.perf_counter()
            run_batch([scans], **cell, out_dir=root / "dask", task=tiny_task,
                      scheduler=lc.scheduler_address)
            wall = time.perf_counter() - t0
        print(f"batch on a Dask LocalCluster (2 procs) {wall:6.2f} s "
              f"({args.archives / wall * 60:8.0f} archives/min, "
              f"+{(wall - loop) / args.archives * 1e3:5.1f} ms/archive)")
    else:
        print("distributed not installed: Dask run skipped")
    shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
