"""The whole repair on the simulated paper cell through the Python API: simulate the cell,
calibrate, identify the clay lump, calibrate the robot, and run the scan-mill-rescan loop.

    python examples/full_repair_loop.py OUT_DIR

Writes OUT_DIR/report.html and OUT_DIR/summary.json (the same as `cvrepair demo --out OUT_DIR`)
and prints the loop's record. Lengths mm, part frame P (see CONVENTIONS.md).
"""

import sys
from pathlib import Path

from cvrepair_rs.config import config_from_dict
from cvrepair_rs.demo import StageEvents, run_demo


def main(out: Path) -> None:
    # Any key of `cvrepair config --dump` can be set here; finer finishing scallops than the
    # planner's default make the loop's 99 % removal goal easier to reach.
    cfg = config_from_dict({"plan": {"coverage_tol_mm": 0.02}, "loop": {"finish_margin_mm": 0.01}})
    events = StageEvents(done=lambda stage, s, note: print(f"{stage:12s} {s:5.1f} s  {note}"))
    result = run_demo(out, scene="paper", seed=0, config=cfg, events=events)
    for it in result.summary["loop"]["iterations"]:
        print(f"iteration {it['iteration']}: {it['n_passes']:2d} passes, measured max excess "
              f"{it['measured_max_excess_mm']:.3f} mm, true {it['true_max_excess_mm']:.3f} mm, "
              f"gouge {it['true_max_gouge_mm']:.3f} mm, removed {100 * it['true_removed_fraction']:.2f} %")
    print(f"report: {result.report}")


if __name__ == "__main__":
    main(Path(sys.argv[1] if len(sys.argv) > 1 else "repair-out"))
