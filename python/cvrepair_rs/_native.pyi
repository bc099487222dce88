"""Type stubs for the native core (Rust). Frames and units as in CONVENTIONS: mm, rad, T_a_b."""

import numpy as np
import numpy.typing as npt

__version__: str

class CvRepairError(Exception): ...
class InputError(CvRepairError): ...
class ArchiveError(CvRepairError): ...
class CalibrationError(CvRepairError): ...
class RegistrationError(CvRepairError): ...
class PlanningError(CvRepairError): ...
class GeometryError(CvRepairError): ...
class ConfigError(CvRepairError): ...
class SimulationError(CvRepairError): ...

def set_num_threads(n: int) -> bool: ...
def num_threads() -> int: ...

class Mesh:
    """Triangle mesh (mm, in its own frame) with a BVH built once; shared by all mesh queries."""
    def __init__(self, vertices: npt.NDArray[np.float64], faces: npt.NDArray[np.int64]) -> None: ...
    @property
    def num_triangles(self) -> int: ...
    @property
    def is_oriented(self) -> bool: ...
    @property
    def dropped_triangles(self) -> int: ...

# --- geometry: frame chain, filters, ray casting, knn (owner: foundation) ---

class KdTree:
    """3-D k-d tree over (N, 3) float64 points (mm, any frame); built once, queried in parallel.

    Distances are Euclidean in mm; indices are rows of the points the tree was built on.
    """
    def __init__(self, points: npt.NDArray[np.float64]) -> None: ...
    def __len__(self) -> int: ...
    def query(
        self, queries: npt.NDArray[np.float64], k: int
    ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.int64]]:
        """k nearest points of each query, nearest first: (dist (Q, k) mm, idx (Q, k))."""
    def nearest(
        self, queries: npt.NDArray[np.float64]
    ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.int64]]:
        """Nearest point of each query: (dist (Q,) mm, idx (Q,))."""
    def query_radius(
        self, queries: npt.NDArray[np.float64], radius: float
    ) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64], npt.NDArray[np.float64]]:
        """Points within radius mm (inclusive), compressed rows: (offsets (Q+1,), idx, dist)."""

def cast_rays(
    mesh: Mesh,
    origins: npt.NDArray[np.float64],
    directions: npt.NDArray[np.float64],
    max_toi: float = ...,
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.int64], npt.NDArray[np.float64]]:
    """First hit of each ray (mesh frame, mm), parallel, GIL released.

    Directions (R, 3) need not be unit; they are normalised and toi is the distance in mm
    (<= max_toi, default inf). Both triangle sides are hit. Returns (toi (R,) NaN = miss,
    face (R,) int64 index into the faces given to Mesh, -1 = miss, normal (R, 3) unit
    winding-order normal of the triangle hit, NaN = miss).
    """

def segments_occluded(
    mesh: Mesh,
    starts: npt.NDArray[np.float64],
    ends: npt.NDArray[np.float64],
    eps_mm: float = ...,
) -> npt.NDArray[np.bool_]:
    """(R,) True where the mesh crosses start->end strictly between start+eps and end-eps (mm)."""

def laser_to_frame(
    x: npt.NDArray[np.float32] | npt.NDArray[np.float64],
    z: npt.NDArray[np.float32] | npt.NDArray[np.float64],
    theta: npt.NDArray[np.float64],
    station: npt.NDArray[np.int32] | npt.NDArray[np.int64],
    T_table_laser: npt.NDArray[np.float64],
    T_table_stage: npt.NDArray[np.float64],
    T_stage_part0: npt.NDArray[np.float64],
    frame: str = "part",
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.int32], npt.NDArray[np.int32], npt.NDArray[np.int32]]:
    """Laser profile points (x, z (M, P) mm, NaN = invalid, dropped) to frame
    "laser" | "table" | "stage" | "part" per CONVENTIONS:
    p_P = inv(T_stage_part0) @ Rx(-theta) @ inv(T_table_stage) @ T_table_laser[station] @ (x, 0, z).
    theta (M,) rad; station (M,) index into T_table_laser (K, 4, 4). Returns (points (N, 3) mm,
    profile (N,), index in profile (N,), station (N,)) in profile order.
    """

def transform_points(T_a_b: npt.NDArray[np.float64], points: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """p_a = T_a_b @ p_b for (N, 3) points in mm (parallel)."""

# --- calib: conic fits, cylinder estimator (owner: calibration) ---

# --- registration: ICP, signed distance (owner: registration) ---

# --- planning: tool path, collision, feed (owner: planning) ---

def feed_schedule(points: npt.NDArray[np.float64], v_max: list[float], a_max: list[float], feed_max: float, *,
                  n_grid: int = 1000, v_start: float = 0.0, v_end: float = 0.0) -> dict:
    """Time-optimal feed along a polyline (mm, robot frame): per-axis v_max (mm/s), a_max
    (mm/s^2), path-speed feed_max (mm/s). Returns s_mm, speed_mm_s, accel_mm_s2, time_s,
    total_time_s, iterations, status. PlanningError when infeasible."""
def feed_schedule_samples(s: npt.NDArray[np.float64], dq: npt.NDArray[np.float64], ddq: npt.NDArray[np.float64],
                          v_max: list[float], a_max: list[float], feed_max: float, *, v_start: float = 0.0,
                          v_end: float = 0.0) -> dict: ...
def constant_feed_time(points: npt.NDArray[np.float64], v_max: list[float], a_max: list[float], feed_max: float, *,
                       n_grid: int = 1000) -> float: ...
def sample_path(points: npt.NDArray[np.float64], n_grid: int = 1000) -> dict: ...
def nominal_radius_grid(mesh: Mesh, grid: tuple[float, float, int, float, float, int], r_max: float) -> npt.NDArray[np.float64]:
    """Nominal radius (mm) of a turned CAD (part frame) on grid (phi0, dphi, n_phi, x0, dx, n_x)."""

class ToolPathCore:
    """A generated repair path (part frame) with its height field, for collision checks."""
    def passes(self) -> list[dict]: ...
    def links(self) -> list[dict]: ...
    def report(self) -> dict: ...
    def cutter(self) -> tuple[str, float, float]: ...

def generate_toolpath(grid: tuple[float, float, int, float, float, int], nominal_radius_mm: npt.NDArray[np.float64],
                      excess_mm: npt.NDArray[np.float64], *, cutter_kind: str = "flat", cutter_radius_mm: float = 6.35,
                      flute_length_mm: float = 20.0, layer_depth_mm: float = 5.0, stepover_mm: float = 6.35,
                      finishing_allowance_mm: float = 0.5, coverage_tol_mm: float = 0.05, lead_radius_mm: float = 3.0,
                      clearance_mm: float = 5.0, x_tip_range_mm: tuple[float, float] = ..., work_azimuth_rad: float = ...,
                      T_stage_part0: npt.NDArray[np.float64] | None = None,
                      robot_base_stage_mm: list[float] | None = None) -> ToolPathCore: ...
def check_collisions(path: ToolPathCore, cad: Mesh | None, obstacles: list[dict], T_table_stage: npt.NDArray[np.float64],
                     T_stage_part0: npt.NDArray[np.float64], tool: tuple[float, float, float, float], *,
                     gouge_tol_mm: float = 0.01, sampling_step_mm: float = 0.5, cutter_part_gap_mm: float = 0.5) -> dict:
    """parry3d checks of every move; obstacles: dicts with name, frame (part|stage|table), pose
    (4x4) and box_half_extents_mm | cylinder (half height, radius) | vertices + faces."""

# --- milling: dexel material removal (owner: milling) ---
