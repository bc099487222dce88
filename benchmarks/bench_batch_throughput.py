"""Batch throughput: archives per minute with 1 and 2 local workers against a plain Python loop
calling the same functions, and the share of time spent in I/O, Rust and Python.

    python benchmarks/bench_batch_throughput.py [--archives 8] [--preset paper|industrial]
        [--quick] [--dask] [--no-profile] [--no-rebuild]

The archives are simulated clay-lump pipes (different seeds), inspected against the pipe CAD
with a calibration computed from the simulated calibration scans. The plain loop runs in this
process with the Rust pool at its default size (all cores); the batch runs with
``workers`` processes and ``cores // workers`` Rust threads each, and with ``--dask`` on a
``distributed.LocalCluster`` of 2 worker processes with 1 thread each (1 Rust thread each).
``--quick`` simulates the preset's coarser scans (industrial: a quarter of the points per
profile, <= 400 profiles per revolution). The time split comes from
cProfile over the plain loop: "Rust" is the time inside calls into ``cvrepair_rs._native``
(self time of those built-ins), "I/O" the time in ``read_scan`` and in writing ``defects.json``,
"Python" the rest (cProfile's own overhead lands there, so it is an upper bound), with the
share of numpy's compiled loops inside it shown apart.
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import shutil
import tempfile
import time
from pathlib import Path


def make_archives(root: Path, n: int, preset: str, quick: bool = False) -> tuple[list[Path], Path, Path]:
    """n clay-lump archives (seeds 0..n-1), a calibration.json and the pipe CAD; reused from
    ``root`` when a previous run with ``--keep root`` left them there."""
    cached = [root / "scans" / f"clay_lump_{seed:03d}.h5" for seed in range(n)]
    cads = sorted(root.glob("sim0/*.stl"))
    if (root / "calibration.json").exists() and cads and all(p.exists() for p in cached):
        return cached, root / "calibration.json", cads[0]
    from cvrepair_rs.archive import read_scan
    from cvrepair_rs.calibrate import calibrate, write_calibration
    from cvrepair_rs.sim import SimConfig, simulate

    config = SimConfig.preset_config(preset, quick=quick)
    cal_files = simulate("calibration", root / "cal", seed=0, config=config)
    scans = [read_scan(cal_files[k]) for k in sorted(cal_files) if str(cal_files[k]).endswith(".h5")]
    calib = calibrate(scans)
    write_calibration(root / "calibration.json", calib)
    archives = []
    cad = None
    for seed in range(n):
        files = simulate("clay_lump", root / f"sim{seed}", seed=seed, config=config)
        h5 = next(Path(p) for p in files.values() if str(p).endswith(".h5"))
        dst = root / "scans" / f"clay_lump_{seed:03d}.h5"
        dst.parent.mkdir(exist_ok=True)
        shutil.copy(h5, dst)
        archives.append(dst)
        cad = cad or next(Path(p) for p in files.values() if str(p).endswith(".stl"))
    assert cad is not None
    return archives, root / "calibration.json", cad


def plain_loop(archives: list[Path], calibration: Path, cad: Path, out: Path, prepared: bool = True) -> float:
    """The same functions, called one archive after another in this process; seconds. With
    ``prepared`` the CAD is prepared once (``PreparedCad``, as the batch's workers do), else
    identify rebuilds its search structures from the trimesh for every archive."""
    import trimesh

    from cvrepair_rs.archive import read_scan
    from cvrepair_rs.calibrate import load_calibration
    from cvrepair_rs.identify import PreparedCad, identify
    from cvrepair_rs.io import write_json

    t0 = time.perf_counter()
    calib = load_calibration(calibration)
    mesh = trimesh.load(cad, force="mesh")
    if prepared:
        mesh = PreparedCad.from_mesh(mesh)
    for p in archives:
        inspection = identify(read_scan(p), calib, mesh)
        write_json(out / p.stem / "defects.json", inspection.to_json())
    return time.perf_counter() - t0


def time_split(archives: list[Path], calibration: Path, cad: Path, out: Path) -> dict[str, float]:
    profiler = cProfile.Profile()
    profiler.enable()
    total = plain_loop(archives, calibration, cad, out)
    profiler.disable()
    stats = pstats.Stats(profiler).stats  # {(file, line, name): (cc, nc, tottime, cumtime, callers)}
    rust = sum(tt for (_f, _l, name), (_cc, _nc, tt, _ct, _) in stats.items() if "_native" in name)
    # numpy's C loops (ufuncs, array methods, numpy built-ins): part of "Python" below, shown
    # apart because it is compiled code driven from Python
    numpy_c = sum(tt for (f, _l, name), (_cc, _nc, tt, _ct, _) in stats.items()
                  if f == "~" and "_native" not in name
                  and ("numpy" in name or "ndarray" in name or "ufunc" in name))
    io = sum(ct for (f, _l, name), (_cc, _nc, _tt, ct, _) in stats.items()
             if (name == "read_scan" and f.endswith("archive.py"))
             or (name == "write_json" and f.endswith("io.py")))
    # cProfile does not see a native class being constructed (the loop's PreparedCad builds the
    # CAD's BVH, cvrepair_rs._native.Mesh, once): time that build apart and move it to Rust.
    import numpy as np
    import trimesh

    from cvrepair_rs import _native

    m = trimesh.load(cad, force="mesh")
    v = np.ascontiguousarray(m.vertices, dtype=np.float64)
    f = np.ascontiguousarray(m.faces, dtype=np.int64)
    t0 = time.perf_counter()
    _native.Mesh(v, f)
    mesh_build = time.perf_counter() - t0
    rust += mesh_build
    return {"total": total, "io": io, "rust": rust, "numpy": numpy_c, "mesh_build": mesh_build,
            "python": max(0.0, total - io - rust)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--archives", type=int, default=8)
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--keep", type=Path, default=None, help="keep the data in this folder (and reuse it next time)")
    ap.add_argument("--quick", action="store_true", help="the preset's coarser (quick) scans")
    ap.add_argument("--dask", action="store_true", help="also run on a Dask LocalCluster (2 processes x 1 thread)")
    ap.add_argument("--no-profile", action="store_true", help="skip the cProfile time split")
    ap.add_argument("--no-rebuild", action="store_true", help="skip the loop that rebuilds the CAD per archive")
    args = ap.parse_args()

    from cvrepair_rs.batch import run_batch

    root = args.keep or Path(tempfile.mkdtemp(prefix="bench_batch_"))
    root.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    archives, calibration, cad = make_archives(root, args.archives, args.preset, args.quick)
    size_mb = sum(p.stat().st_size for p in archives) / len(archives) / 1e6
    import h5py

    with h5py.File(archives[0], "r") as fh:
        shape = fh["profiles/z"].shape
    print(f"{len(archives)} archives ({size_mb:.1f} MB each, {shape[0]} x {shape[1]} points, preset "
          f"{args.preset}{' quick' if args.quick else ''}) made in "
          f"{time.perf_counter() - t0:.1f} s; {os.cpu_count()} cores, load average "
          f"{os.getloadavg()[0]:.1f} (other jobs on the machine slow every figure below)")

    if not args.no_rebuild:
        rebuild_s = plain_loop(archives, calibration, cad, root / "loop_rebuild", prepared=False)
        print(f"plain Python loop, CAD structures rebuilt per archive: {rebuild_s:6.2f} s  "
              f"{len(archives) / rebuild_s * 60:6.1f} archives/min")
    loop_s = plain_loop(archives, calibration, cad, root / "loop")
    rate_loop = len(archives) / loop_s * 60
    print(f"plain Python loop (in process, Rust pool on all cores, CAD prepared once): {loop_s:6.2f} s  "
          f"{rate_loop:6.1f} archives/min")
    runs: list[tuple[str, int, dict]] = [(f"batch --workers {w} (Rust threads "
                                         f"{max(1, (os.cpu_count() or 1) // w)} each)", w, {"workers": w})
                                        for w in (1, 2)]
    cluster = None
    if args.dask:
        from distributed import LocalCluster

        cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                               silence_logs=40, env={"RAYON_NUM_THREADS": "1"})
        runs.append(("batch on a Dask LocalCluster (2 processes x 1 thread, 1 Rust thread each)", 2,
                     {"scheduler": cluster.scheduler_address}))
    for label, workers, how in runs:
        out = root / f"batch_{len(how)}_{workers}_{'dask' if 'scheduler' in how else 'local'}"
        load = os.getloadavg()[0]
        t0 = time.perf_counter()
        table = run_batch([root / "scans"], calibration=calibration, cad=cad, out_dir=out, **how)
        wall = time.perf_counter() - t0
        ok = sum(s == "ok" for s in table.column("status").to_pylist())
        rate = len(archives) / wall * 60
        phases = {c: sum(v for v in table.column(c).to_pylist() if v is not None)
                  for c in table.column_names if c.startswith("t_") and c != "t_total_s"}
        busy = sum(phases.values()) or 1.0
        split = ", ".join(f"{c[2:-2]} {v / busy:4.0%}" for c, v in phases.items() if v > 0)
        # steady state: the pool's start and each worker's first archive left out
        rows = sorted(table.to_pylist(), key=lambda r: r["finished_utc"])
        firsts = {r["worker"]: r for r in reversed(rows)}
        per_archive = [r["t_total_s"] for r in rows if firsts[r["worker"]] is not r] or [
            r["t_total_s"] for r in rows]
        steady = workers * 60 / (sum(per_archive) / len(per_archive))
        print(f"{label}: {wall:6.2f} s  {rate:6.1f} archives/min  ratio to loop "
              f"{rate / rate_loop:4.2f}; steady state {steady:6.1f} archives/min "
              f"({ok}/{len(archives)} ok; load average at start {load:.1f}; phases: {split})")
    if cluster is not None:
        cluster.close()

    if args.no_profile:
        if args.keep is None:
            shutil.rmtree(root, ignore_errors=True)
        return
    split = time_split(archives, calibration, cad, root / "profiled")
    total = split["total"]
    print(f"time split of the plain loop under cProfile ({total:.2f} s): I/O "
          f"{split['io'] / total:4.0%}, Rust {split['rust'] / total:4.0%}, Python "
          f"{split['python'] / total:4.0%} (of which numpy's C loops {split['numpy'] / total:4.0%}); "
          f"the CAD's BVH, built once, takes {split['mesh_build']:.2f} s")
    if args.keep is None:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
