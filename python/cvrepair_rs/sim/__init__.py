"""The simulated scanning cell: laser line scanner, rotary stage, parts, scenes.

``simulate(scene, out_dir, seed=0, preset="paper")`` writes a scene's archives, CAD and marker
CSV; :class:`Cell` scans meshes (e.g. machined stock) with the same true cell. See
docs/simulator.md.
"""

from cvrepair_rs.sim.cell import CROSS_SECTION, LONGITUDINAL, Cell
from cvrepair_rs.sim.config import SimConfig
from cvrepair_rs.sim.scenes import SCENES, simulate

__all__ = ["simulate", "Cell", "SimConfig", "SCENES", "CROSS_SECTION", "LONGITUDINAL"]
