"""Per-archive ``identify`` time with the CAD given as a path, as a trimesh (its search
structures rebuilt in every call) and as a ``PreparedCad`` (built once), with identify's own
phase timings.

    python benchmarks/bench_registration_prepared_cad.py [--preset paper] [--repeats 3]

A simulated clay-lump pipe (true scanner and stage poses) against the pipe CAD; best of
``--repeats`` calls each, in one process, Rust pool at its default size.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()

    import trimesh

    from cvrepair_rs import _native, archive
    from cvrepair_rs.identify import PreparedCad, identify
    from cvrepair_rs.sim import SimConfig, simulate

    root = Path(tempfile.mkdtemp(prefix="bench_prepared_cad_"))
    simulate("clay_lump", root, seed=0, config=SimConfig.preset_config(args.preset))
    scan = archive.read_scan(root / "clay_lump.h5", load_truth=True)
    poses = {"T_table_laser": scan.truth["T_table_laser"], "T_table_stage": scan.truth["T_table_stage"]}
    stl = root / "pipe.stl"
    t0 = time.perf_counter()
    prepared = PreparedCad.from_mesh(stl).prepare()
    t_prepare = time.perf_counter() - t0
    print(f"preset {args.preset}: {int(scan.truth['T_table_laser'].shape[0])} station(s), "
          f"CAD {prepared.faces.shape[0]} faces; Rust threads {_native.num_threads()}; "
          f"PreparedCad.from_mesh(path).prepare() {t_prepare:.3f} s (once)")
    cases = {"path": lambda: stl, "trimesh": lambda: trimesh.load(stl, force="mesh"), "PreparedCad": lambda: prepared}
    best: dict[str, tuple[float, dict[str, float]]] = {}
    for _ in range(args.repeats):
        for name, make in cases.items():
            cad = make()  # loading the trimesh is not counted: the batch caches it
            t0 = time.perf_counter()
            insp = identify(scan, None, cad, **poses)
            wall = time.perf_counter() - t0
            if name not in best or wall < best[name][0]:
                best[name] = (wall, dict(insp.timings))
    ref = best["PreparedCad"][0]
    for name, (wall, phases) in best.items():
        split = ", ".join(f"{k} {v:.3f}" for k, v in phases.items())
        print(f"identify(cad={name:11s}) {wall:6.3f} s  ({wall / ref:4.2f} x PreparedCad)   phases s: {split}")


if __name__ == "__main__":
    main()
