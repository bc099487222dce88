"""``cvrepair identify`` (the CLI, end to end) against a plain Open3D pipeline on an industrial-size
archive: 2880 profiles x 1280 points (3.6 M points) of a 220 mm pipe with one clay lump.

    python benchmarks/bench_identify_industrial.py [--root DIR] [--repeats 1] [--profile] [--phases]
        [--compare-pythonpath OTHER/python]

The archive is simulated (``industrial_config`` below, the ``clay_lump`` scene) and cached in
``--root``. In one process, on the same archive:

* ``cvrepair identify`` via a subprocess (``python -m cvrepair_rs.cli identify``, true scanner and
  stage poses from the archive's /truth written as a calibration file), so its wall time is the
  CLI's end to end (imports, read, reconstruct, register, deviation, segmentation, all output
  files) and its peak RSS can be read from ``wait4`` (through a launcher: ``_PEAK_RSS_LAUNCHER``);
* the Open3D script: numpy reconstruction of the same archive with the same poses, voxel-pyramid
  point-to-point ICP to a 300 k-point sampling of the CAD, then ``RaycastingScene`` signed
  distance of all points (no segmentation: Open3D has none, so the ratio favours Open3D).

``--profile`` also runs the CLI once under cProfile and prints its top entries by own time;
``--compare-pythonpath`` runs the CLI of another checkout's package (e.g. the previous commit,
exported with ``git archive``, its native module copied in) beside this one in every repeat, so a
before/after comparison is measured at the same load.

Printed: both times, the ratio, cvrepair's peak RSS against the decoded point data, and the
defect figures of cvrepair against the simulator's truth. The Open3D pipeline gives no defect
segmentation; its figures are the excess volume it implies under the lump's footprint from
its signed distances (a check that both registrations landed on the same place).

The scanner's stated ``z_resolution_mm`` is set to twice the simulated noise so that the spike
filter's default noise (``z_resolution_mm / 2``) equals the true noise.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

#: profiles per revolution and points per profile of the industrial archive
N_PROFILES, N_POINTS = 2880, 1280
PIPE_LENGTH_MM = 220.0
Z_NOISE_MM = 0.004


def industrial_config():
    """The simulator configuration of the benchmark archive: the industrial preset (4 kHz line
    rate) with 1280 points at 0.18 mm pitch (230 mm field of view) over a 220 mm pipe of radius
    25 mm, the stage turned so that one revolution takes exactly ``N_PROFILES`` profiles, the
    longitudinal scanner centred on the pipe and the lump in the middle."""
    from cvrepair_rs.sim import SimConfig

    rate = 4000.0
    speed_error = 0.002  # the preset's default; the profile count divides by (1 + it)
    speed = 2 * np.pi * rate / N_PROFILES / (1 + speed_error)
    return SimConfig.preset_config(
        "industrial",
        scanner__points_per_profile=N_POINTS, scanner__x_pitch_mm=0.18,
        scanner__z_noise_mm=Z_NOISE_MM, scanner__z_resolution_mm=2 * Z_NOISE_MM,
        stage__nominal_speed_rad_s=speed, stage__speed_error_frac=speed_error,
        parts__length_mm=PIPE_LENGTH_MM, parts__lump_centre=(PIPE_LENGTH_MM / 2, 0.6),
        mounts__longitudinal_x_mm=PIPE_LENGTH_MM / 2,
    )


def make_archive(root: Path, seed: int = 0) -> Path:
    """Simulate (once) the clay-lump pipe at industrial size into ``root``; returns the archive."""
    from cvrepair_rs.sim import simulate

    path = root / "clay_lump.h5"
    if not path.exists():
        t0 = time.perf_counter()
        simulate("clay_lump", root, seed=seed, config=industrial_config())
        print(f"simulated {path} in {time.perf_counter() - t0:.1f} s", flush=True)
    return path


def write_true_calibration(scan, path: Path) -> None:
    """A calibration.json holding the simulator's true poses (so both pipelines use the same)."""
    from cvrepair_rs import io

    doc = {"T_table_stage": scan.truth["T_table_stage"].tolist(),
           "mounts": {scan.mount: {"T_table_laser": scan.truth["T_table_laser"].tolist()}}}
    io.write_json(path, doc)


def open3d_pipeline(h5: Path, stl: Path, threads: int) -> dict:
    """The plain Open3D script: numpy reconstruction with the true poses (no filtering),
    voxel-pyramid point-to-point ICP to a 300 k-point sampling of the CAD, then RaycastingScene
    signed distance of every point. Returns its timings (s), the transform and the deviations."""
    import open3d as o3d

    from cvrepair_rs import archive

    t0 = time.perf_counter()
    scan = archive.read_scan(h5, load_truth=True)
    t_read = time.perf_counter() - t0
    t0 = time.perf_counter()
    T_tl = scan.truth["T_table_laser"][0]
    T_ts = scan.truth["T_table_stage"]
    c, s = np.cos(scan.theta), np.sin(scan.theta)
    Rx = np.zeros((scan.theta.shape[0], 4, 4))
    Rx[:, 0, 0] = 1.0
    Rx[:, 1, 1], Rx[:, 1, 2], Rx[:, 2, 1], Rx[:, 2, 2] = c, -s, s, c
    Rx[:, 3, 3] = 1.0
    # T_part_laser(theta) = inv(T_table_stage Rx(theta) T_stage_part0) T_table_laser; the prior
    # mounting is the archive's nominal (identity), as for cvrepair
    T_table_part = T_ts @ Rx @ scan.T_stage_part0_nominal
    R = np.transpose(T_table_part[:, :3, :3], (0, 2, 1))
    T_pt = np.zeros_like(T_table_part)
    T_pt[:, :3, :3] = R
    T_pt[:, :3, 3] = -np.einsum("mij,mj->mi", R, T_table_part[:, :3, 3])
    T_pt[:, 3, 3] = 1.0
    T_pl = T_pt @ T_tl
    x, z = scan.x.astype(np.float64), scan.z.astype(np.float64)
    pts = (T_pl[:, None, :3, 0] * x[..., None] + T_pl[:, None, :3, 2] * z[..., None] + T_pl[:, None, :3, 3])
    pts = pts.reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(axis=1)]
    t_recon = time.perf_counter() - t0

    t0 = time.perf_counter()
    mesh = o3d.io.read_triangle_mesh(str(stl))
    target = mesh.sample_points_uniformly(number_of_points=300_000)
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    T = np.eye(4)
    est = o3d.pipelines.registration.TransformationEstimationPointToPoint()
    for voxel, dist in ((2.0, 4.0), (1.0, 2.0), (0.5, 1.0)):
        s_down = src.voxel_down_sample(voxel)
        crit = o3d.pipelines.registration.ICPConvergenceCriteria(relative_fitness=1e-7, relative_rmse=1e-7, max_iteration=30)
        res = o3d.pipelines.registration.registration_icp(s_down, target, dist, T, est, crit)
        T = res.transformation
    t_icp = time.perf_counter() - t0

    t0 = time.perf_counter()
    scene = o3d.t.geometry.RaycastingScene(nthreads=threads)
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    moved = (pts @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
    sd = scene.compute_signed_distance(o3d.core.Tensor(moved), nthreads=threads).numpy().astype(np.float64)
    t_sdf = time.perf_counter() - t0
    return {"read": t_read, "reconstruct": t_recon, "icp": t_icp, "sdf": t_sdf,
            "total": t_read + t_recon + t_icp + t_sdf, "T": T, "fitness": res.fitness, "rmse": res.inlier_rmse,
            "points": moved.astype(np.float64), "deviation": sd}


def excess_figures(points: np.ndarray, dev: np.ndarray, noise: float, cell: float = 0.5) -> dict:
    """Crude defect figures from any registered cloud (P, mm) and its signed deviation, for
    comparing the Open3D pipeline with cvrepair: cells of ``cell`` mm on the unwrapped lateral
    surface whose mean deviation exceeds 5 standard errors form the excess; its volume is
    sum(mean * r dtheta dx), its centroid the volume-weighted cell centre."""
    r = np.hypot(points[:, 1], points[:, 2])
    lateral = (r > 22.5) & (points[:, 0] > 1.0) & (points[:, 0] < PIPE_LENGTH_MM - 1.0)
    p, d, r = points[lateral], dev[lateral], r[lateral]
    th = np.arctan2(p[:, 2], p[:, 1]) % (2 * np.pi)
    r0 = float(np.median(r))
    n_th = int(np.ceil(2 * np.pi * r0 / cell))
    n_x = int(np.ceil(PIPE_LENGTH_MM / cell))
    flat = np.minimum((th / (2 * np.pi) * n_th).astype(int), n_th - 1) * n_x + np.clip((p[:, 0] / cell).astype(int), 0, n_x - 1)
    cnt = np.bincount(flat, minlength=n_th * n_x)
    mean = np.bincount(flat, weights=d, minlength=n_th * n_x) / np.maximum(cnt, 1)
    sel = (cnt > 0) & (mean > 5 * noise / np.sqrt(np.maximum(cnt, 1)))
    k = np.nonzero(sel)[0]
    th_c = (k // n_x + 0.5) * 2 * np.pi / n_th
    x_c = (k % n_x + 0.5) * cell
    dV = ((r0 + mean[k]) ** 2 - r0**2) / 2 * (2 * np.pi / n_th) * cell
    m_r = ((r0 + mean[k]) ** 3 - r0**3) / 3 * (2 * np.pi / n_th) * cell
    V = float(dV.sum())
    return {"volume_mm3": V, "centroid_mm": [float((x_c * dV).sum() / V), float((np.cos(th_c) * m_r).sum() / V),
                                             float((np.sin(th_c) * m_r).sum() / V)]}


#: Runs the command in its argv[2:] and writes its peak RSS (kB, from ``wait4``) to the file
#: argv[1]. Linux carries the high-water RSS of the memory a process had when it called
#: ``execve`` into the new program's ``ru_maxrss``, and ``subprocess`` starts children with
#: ``vfork`` (the parent's memory, until the exec): a child started straight from this script
#: reports at least this script's own peak (the Open3D run's ~970 MB after the first repeat, a
#: 790 MB peak for ``/bin/true`` after an 800 MB array was freed). This small launcher starts
#: from a fresh exec, so only its ~10 MB carry over into the CLI's figure.
_PEAK_RSS_LAUNCHER = (
    "import os, subprocess, sys\n"
    "p = subprocess.Popen(sys.argv[2:])\n"
    "_, st, ru = os.wait4(p.pid, 0)\n"
    "open(sys.argv[1], 'w').write(str(ru.ru_maxrss))\n"
    "sys.exit(os.waitstatus_to_exitcode(st))\n"
)


def run_cvrepair(h5: Path, calib: Path, out: Path, env: dict, profile: Path | None = None) -> dict:
    """``cvrepair identify`` in a subprocess: wall time, peak RSS (bytes, of the CLI alone:
    see ``_PEAK_RSS_LAUNCHER``) and defects.json; under cProfile (written to ``profile``) when
    given."""
    prefix = [sys.executable] + (["-m", "cProfile", "-o", str(profile)] if profile is not None else [])
    cmd = prefix + ["-m", "cvrepair_rs.cli", "identify", str(h5), "--calibration", str(calib), "--out", str(out)]
    out.mkdir(parents=True, exist_ok=True)
    rss_file = out.parent / f".{out.name}.maxrss"
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-c", _PEAK_RSS_LAUNCHER, str(rss_file), *cmd], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    text = proc.communicate()[0].decode()
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"cvrepair identify failed:\n{text}")
    peak_kb = int(rss_file.read_text())
    rss_file.unlink()
    return {"wall": wall, "peak_rss": peak_kb * 1024, "doc": json.loads((out / "defects.json").read_text()),
            "stdout": text}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", type=Path, default=Path(tempfile.gettempdir()) / "cvrepair_bench_identify_industrial")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--only-make", action="store_true")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--phases", action="store_true", help="also run identify() in this process and print its phase times")
    ap.add_argument("--profile", action="store_true", help="also run the CLI under cProfile and print its top entries")
    ap.add_argument("--compare-pythonpath", type=Path, default=None,
                    help="also run the CLI of the package under this folder in every repeat (before/after)")
    args = ap.parse_args()
    args.root.mkdir(parents=True, exist_ok=True)
    h5 = make_archive(args.root, args.seed)
    if args.only_make:
        return
    from cvrepair_rs import archive

    scan = archive.read_scan(h5, load_truth=True)
    calib = args.root / "calibration.json"
    write_true_calibration(scan, calib)
    n_valid = int(np.isfinite(scan.z).sum())
    decoded = n_valid * 3 * 8
    truth = {k: np.asarray(scan.truth[k]).tolist() for k in ("defect_volume_mm3", "defect_centroid_P", "defect_max_height_mm")}
    del scan
    threads = 2
    # the CLI of this checkout's package (not whatever `cvrepair` is installed)
    env = dict(os.environ, RAYON_NUM_THREADS=str(threads), OMP_NUM_THREADS=str(threads),
               PYTHONPATH=str(Path(__file__).resolve().parents[1] / "python"))
    load = os.getloadavg()
    print(f"archive {h5}: {N_PROFILES} x {N_POINTS}, {n_valid} valid points ({decoded / 1e6:.0f} MB as float64 xyz); "
          f"{os.cpu_count()} cores, load average {load[0]:.1f} {load[1]:.1f} {load[2]:.1f}; {threads} threads each")
    print(f"truth: volume {truth['defect_volume_mm3'][0]:.2f} mm^3, centroid {np.round(truth['defect_centroid_P'][0], 4).tolist()} mm, "
          f"height {truth['defect_max_height_mm'][0]:.3f} mm")
    for rep in range(args.repeats):
        if args.compare_pythonpath is not None:
            other = run_cvrepair(h5, calib, args.root / f"out_other_{rep}", dict(env, PYTHONPATH=str(args.compare_pythonpath)))
            od = other["doc"]["defects"]
            print(f"run {rep}: {args.compare_pythonpath} CLI: {other['wall']:.2f} s, peak RSS {other['peak_rss'] / 1e6:.0f} MB "
                  f"= {other['peak_rss'] / decoded:.2f} x decoded points; load {os.getloadavg()[0]:.1f}; defect 1 volume "
                  f"{od[0]['volume_mm3'] if od else float('nan'):.6f} mm^3")
        cv = run_cvrepair(h5, calib, args.root / f"out_{rep}", env)
        import open3d as o3d

        o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
        o3 = open3d_pipeline(h5, args.root / "pipe.stl", threads)
        o3_fig = excess_figures(o3["points"], o3["deviation"], Z_NOISE_MM)
        del o3["points"], o3["deviation"]
        d = cv["doc"]["defects"]
        ratio = cv["wall"] / o3["total"]
        print(f"run {rep}: load {os.getloadavg()[0]:.1f}")
        print(f"  cvrepair identify (CLI, end to end): {cv['wall']:.2f} s, peak RSS {cv['peak_rss'] / 1e6:.0f} MB "
              f"= {cv['peak_rss'] / decoded:.2f} x decoded points")
        for k in d:
            print(f"    defect {k['id']} {k['kind']}: volume {k['volume_mm3']:.3f} mm^3, centroid "
                  f"{np.round(k['centroid_mm'], 4).tolist()} mm, height {k['max_height_mm']:.4f} mm, area {k['area_mm2']:.2f} mm^2")
        print(f"  Open3D: {o3['total']:.2f} s (read {o3['read']:.2f}, reconstruct {o3['reconstruct']:.2f}, "
              f"icp {o3['icp']:.2f}, sdf {o3['sdf']:.2f}); fitness {o3['fitness']:.3f}, rmse {o3['rmse']:.4f} mm; "
              f"excess {o3_fig['volume_mm3']:.2f} mm^3 at {np.round(o3_fig['centroid_mm'], 3).tolist()} mm")
        cv_fig = excess_figures(*_cv_cloud(args.root / f"out_{rep}"), Z_NOISE_MM)
        print(f"  same crude figures from cvrepair's deviation.ply: {cv_fig['volume_mm3']:.2f} mm^3 at "
              f"{np.round(cv_fig['centroid_mm'], 3).tolist()} mm")
        print(f"  ratio cvrepair / Open3D = {ratio:.3f}")
    if args.profile:
        import pstats

        prof = args.root / "identify_cli.prof"
        cv = run_cvrepair(h5, calib, args.root / "out_profile", env, profile=prof)
        print(f"cProfile of the CLI ({cv['wall']:.2f} s under the profiler, load {os.getloadavg()[0]:.1f}); top by own time:")
        stats = pstats.Stats(str(prof))
        rows = sorted(stats.stats.items(), key=lambda kv: kv[1][2], reverse=True)[:20]
        for (file, line, name), (_, ncalls, tottime, cumtime, _) in rows:
            where = name if file == "~" else f"{Path(file).name}:{line}({name})"
            print(f"  {tottime:7.2f} s own {cumtime:7.2f} s cum {ncalls:8d} calls  {where}")
    if args.phases:
        from cvrepair_rs import io
        from cvrepair_rs.identify import identify

        t0 = time.perf_counter()
        insp = identify(h5, io.read_json(calib, "calibration"), args.root / "pipe.stl")
        t_identify = time.perf_counter() - t0
        t0 = time.perf_counter()
        insp.write(args.root / "out_phases")
        t_write = time.perf_counter() - t0
        phases = ", ".join(f"{k} {v:.2f}" for k, v in insp.timings.items())
        print(f"identify() in process: {t_identify:.2f} s ({phases}); write {t_write:.2f} s; load {os.getloadavg()[0]:.1f}")


def _cv_cloud(out: Path) -> tuple[np.ndarray, np.ndarray]:
    from cvrepair_rs import io

    ply = io.read_ply(out / "deviation.ply")
    return ply["points"], np.asarray(ply["scalars"]["deviation"], dtype=np.float64)


if __name__ == "__main__":
    main()
