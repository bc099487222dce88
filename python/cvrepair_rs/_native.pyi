"""Type stubs for the native core (Rust). Frames and units as in CONVENTIONS: mm, rad, T_a_b."""

from typing import Any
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
    keep: npt.NDArray[np.bool_] | None = None,
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.int32], npt.NDArray[np.int32], npt.NDArray[np.int32]]:
    """Laser profile points (x, z (M, P) mm, NaN = invalid, dropped) to frame
    "laser" | "table" | "stage" | "part" per CONVENTIONS:
    p_P = inv(T_stage_part0) @ Rx(-theta) @ inv(T_table_stage) @ T_table_laser[station] @ (x, 0, z).
    theta (M,) rad; station (M,) index into T_table_laser (K, 4, 4). Returns (points (N, 3) mm,
    profile (N,), index in profile (N,), station (N,)) in profile order. keep (M, P) bool
    (e.g. from spike_filter) also drops the points where it is False.
    """

def transform_points(T_a_b: npt.NDArray[np.float64], points: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """p_a = T_a_b @ p_b for (N, 3) points in mm (parallel)."""

def estimate_noise(
    x: npt.NDArray[np.float32] | npt.NDArray[np.float64],
    z: npt.NDArray[np.float32] | npt.NDArray[np.float64],
    station: npt.NDArray[np.int32],
    n_stations: int,
    quantum_mm: float = 0.0,
) -> dict[str, Any]:
    """Depth noise, lateral jitter and pitch (mm, laser frame) of (M, P) profiles, for the scan
    and per station: {"scan": {...}, "per_station": [{...} | None]}, keys depth_noise_mm (at
    least quantum_mm / sqrt(12)), depth_measured_mm, lateral_jitter_mm, pitch_mm, n_depth,
    n_lateral, excluded_fraction. Fourth-difference residuals along profiles, robust scale
    (MAD, exclusion of steps and spikes, trimmed variance). Parallel."""

def spike_filter(
    x: npt.NDArray[np.float32] | npt.NDArray[np.float64],
    z: npt.NDArray[np.float32] | npt.NDArray[np.float64],
    noise_mm: float,
    k_sigma: float = 4.5,
    floor_mm: float = 0.02,
    window: int = 10,
    max_index_span: int = 16,
    k_mixed: float = 2.5,
    min_radius_mm: float = 10.0,
) -> npt.NDArray[np.bool_]:
    """Keep mask (M, P) of the spike / mixed-pixel filter along each profile (laser frame, mm).

    Each point is predicted from its valid neighbours (up to `window` per side within
    `max_index_span` columns) by lines or parabolas with standard errors from noise_mm (sigma
    of the depth noise, include quantization). Inside a smooth surface a two-sided fit decides
    (k_sigma); near steps a point between two disagreeing sides and far from both (k_mixed) is
    a mixed pixel, any other point needs one side's support (k_sigma plus the curvature bias of
    a surface of radius >= min_radius_mm); floor_mm is always accepted. NaN points are never
    kept; points with < 2 neighbours on both sides, and hole floors seen by 1-2 pixels, are
    removed.
    """

def statistical_outliers(
    points: npt.NDArray[np.float64], k: int = 16, std_ratio: float = 2.0
) -> npt.NDArray[np.bool_]:
    """Keep mask (N,): mean distance to k nearest others <= mean + std_ratio * std (mm)."""

def voxel_downsample(points: npt.NDArray[np.float64], voxel_mm: float) -> npt.NDArray[np.int64]:
    """Increasing indices of one point per occupied voxel (origin-aligned grid, edge voxel_mm);
    the point nearest its voxel's centroid."""

def estimate_normals(
    points: npt.NDArray[np.float64], viewpoints: npt.NDArray[np.float64], k: int = 16
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """k-NN PCA normals (N, 3), oriented toward viewpoints ((3,) or (N, 3), mm, same frame),
    and surface variation (N,) = l_min / trace (0 on a plane)."""

# --- calib: conic fits, cylinder estimator (owner: calibration) ---

def fit_circle(
    x: npt.NDArray[np.float64], y: npt.NDArray[np.float64], method: str = "geometric", robust: str = "none",
    max_iter: int = 50, min_points: int = 5,
) -> dict:
    """One circle through 2-D points (mm, any frame). method: kasa | pratt | taubin | hyper |
    geometric; robust: none | huber | tukey. Returns center (2,), radius, std (3,) of
    (x_c, y_c, r), rms, sigma, inliers (N,) bool, n_inliers. CalibrationError if degenerate."""
def fit_ellipse(
    x: npt.NDArray[np.float64], y: npt.NDArray[np.float64], fixed_minor: float | None = None, geometric: bool = True,
    robust: str = "none", max_iter: int = 50, min_points: int = 6,
) -> dict:
    """Halir-Flusser direct ellipse + geometric refinement (semi-minor fixed if given). Returns
    center, semi_major, semi_minor, angle (rad from +x), std (5,), rms, sigma, inliers, n_inliers."""
def fit_circles_batch(
    x: npt.NDArray[np.float64], z: npt.NDArray[np.float64], method: str = "geometric", robust: str = "none",
    max_iter: int = 50, min_points: int = 5,
) -> dict:
    """A circle per row of (M, P) profile grids (mm, NaN = invalid), parallel, GIL released.
    Returns params (M, 3) (x_c, z_c, r), std (M, 3), ok (M,), inliers (M, P), rms, sigma,
    n_inliers (M,), errors [(row, message)] (failed rows hold 0, never NaN)."""
def fit_ellipses_batch(
    x: npt.NDArray[np.float64], z: npt.NDArray[np.float64], fixed_minor: float | None = None, geometric: bool = True,
    robust: str = "none", max_iter: int = 50, min_points: int = 6,
) -> dict:
    """An ellipse per row of (M, P) profile grids; params (M, 5) = (x_c, z_c, a, b, angle)."""
def circle_kcr_std(phi: npt.NDArray[np.float64], sigma: float) -> npt.NDArray[np.float64]:
    """KCR bound on the std of (x_c, y_c, r) for points at polar angles phi (rad), noise sigma (mm)."""
def fit_cylinder_joint(
    x: npt.NDArray[np.float64], z: npt.NDArray[np.float64], theta: npt.NDArray[np.float64],
    station: npt.NDArray[np.int64], T_stage_laser: npt.NDArray[np.float64], centre: list[float], radius: float,
    free_rotation: list[bool], free_translation: list[list[bool]], free_centre: list[bool], free_radius: bool,
    robust: str = "huber", max_iter: int = 30, min_points: int = 50, prior_std: list[float] | None = None,
) -> dict:
    """Joint robust LM of the scanner poses T_stage_laser (K, 4, 4) and the eccentric cylinder
    (centre = c_y, c_z, w_y, w_z at theta = 0 in the stage frame; radius mm) over every valid
    point of (M, P) laser-frame grids. Returns T_stage_laser, centre, radius, pivots (K,), names,
    free, covariance (n, n) of the local parameters (docs/calibration.md), rms, sigma, n_points,
    n_inliers, iterations, profile_rms (M,)."""

def calibrate_stage(
    scans: list[tuple[npt.NDArray[np.float32], npt.NDArray[np.float32], npt.NDArray[np.float64], npt.NDArray[np.int32],
                      npt.NDArray[np.float64], npt.NDArray[np.float64]]],
    metas_json: list[str], radius_mm: float, params_json: str, created: str,
) -> str:
    """The calibration stage (cvrepair::calibrate) on in-memory scans: per scan (x, z (M, P)
    float32 laser-frame mm NaN = invalid, theta (M,) rad, station (M,) int32, T_table_laser_nominal
    (K, 4, 4), T_stage_part0_nominal (4, 4)) and its ScanMeta JSON (label, archive, kind, mount,
    part_name, cad, depth_noise_mm, noise_error, noise, cad_path, cad_radius_mm, and for a
    non-cross-section mount standard_meridian {"x_mm": [...], "r_mm": [...]} (the standard's CAD
    meridian, x_P increasing, mm: its sloped segments are the axial datum that measures the
    mount's position along the axis, written to mounts[m].axial_position) or null, x_pitch_mm);
    params_json the [calibration] section as JSON; radius_mm the nominal radius (mm). Returns
    calibration.json as a JSON string. Refusals: CalibrationError with .reason / .fields_json."""
def paper_equation_residual(x_a: float, x_ra: float, l_ab: float, psi: float, sin_beta_a: float,
                            sin_beta_b: float) -> tuple[float, float]:
    """Residuals of the paper's two corrected beta equations at x_A (mm), x_ra (l_AB mm, psi rad)."""
def solve_paper_equations(l_ab: float, psi: float, beta_a: float, beta_b: float, x_a0: float | None = None,
                          x_ra0: float = 0.01) -> str:
    """The paper's corrected Eqs. (1)-(10) solved for x_A, x_ra (lengths mm, angles rad in, deg
    out); JSON of x_A_mm, x_ra, alpha_rc_deg, d_rc_mm, converged, equation_residual."""
def compensation_summary(dev: npt.NDArray[np.float64], profile: npt.NDArray[np.int64],
                         n_profiles: int) -> tuple[float, float, float]:
    """(systematic_rms_mm, max_abs_profile_median_mm, point_rms_mm) of radial deviations (mm)."""

def hole_centre_posterior(
    inside: npt.NDArray[np.float64], outside: npt.NDArray[np.float64], radius: float, guess: tuple[float, float],
    half: float, step: float, tau: float = 0.03, eps: float = 0.01,
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], float]:
    """Posterior of a drilled hole's centre from inside (n, 2) / outside (m, 2) rim samples
    (tangent-frame mm) over the grid guess +- half in steps of step: (mean (2,), cov (2, 2),
    log evidence); labels soft with width tau (mm) and mislabel probability eps."""

# --- hand-eye stage (cvrepair::handeye; owner: handeye) ---

def handeye_solve(
    centres_s0: npt.NDArray[np.float64], centre_cov_s0: npt.NDArray[np.float64], ids: npt.NDArray[np.int64],
    c_robot: npt.NDArray[np.float64], theta: npt.NDArray[np.float64], T_table_stage: npt.NDArray[np.float64],
    params_json: str, marker_file: str, T_table_stage_std: npt.NDArray[np.float64] | None = None,
    T_table_laser: npt.NDArray[np.float64] | None = None, T_table_laser_std: npt.NDArray[np.float64] | None = None,
    hole_theta_scan: npt.NDArray[np.float64] | None = None, hole_station: npt.NDArray[np.int64] | None = None,
) -> str:
    """T_robot_table from accepted holes (S0 centres (k, 3) mm, covariances (k, 3, 3)) and the
    marker file's arrays (ids, robot-frame positions mm, theta rad); params as HandEyeParams JSON.
    With the pose-error arguments the calibration's pose stds enter the covariance. Returns
    handeye.json's transform part as JSON; refusals raise CalibrationError with .reason."""

def handeye_detect_holes(
    points: npt.NDArray[np.float64], profile: npt.NDArray[np.int64], index: npt.NDArray[np.int64], params_json: str,
    depth_noise_mm: float, lateral_jitter_mm: float, rays: npt.NDArray[np.float64] | None = None,
) -> str:
    """Marker holes in a reconstructed scan (cvrepair::handeye::detect_holes): points (N, 3) S0 mm
    with their profile / pixel provenance (N,), the scan's noise (std, mm), rays (N, 3) unit
    laser-ray directions toward the scanner for entry_labels. Returns {holes, cylinder,
    thresholds} as JSON; refusals raise InputError / CalibrationError with .reason."""

def handeye_check_markers(c_robot: npt.NDArray[np.float64], what: str, collinear_ratio: float) -> None:
    """Refuse fewer than 3 markers or collinear ones (CalibrationError)."""

def handeye_umeyama(src: npt.NDArray[np.float64], dst: npt.NDArray[np.float64],
                    w: npt.NDArray[np.float64] | None = None) -> npt.NDArray[np.float64]:
    """Weighted Kabsch / Umeyama dst ~ R src + t: 4x4 T_dst_src."""

def handeye_weighted_rigid(src: npt.NDArray[np.float64], dst: npt.NDArray[np.float64], info: npt.NDArray[np.float64],
                           t0: npt.NDArray[np.float64] | None = None) -> npt.NDArray[np.float64]:
    """Generalised least-squares rigid fit with (n, 3, 3) information matrices: 4x4 T_dst_src."""

def handeye_robust_rigid_fit(src: npt.NDArray[np.float64], dst: npt.NDArray[np.float64], params_json: str,
                             cov: npt.NDArray[np.float64] | None = None) -> dict[str, Any]:
    """Huber IRLS rigid fit with outlier rejection: T, inliers, residuals, weights, sigma."""

def handeye_rigid_fit_covariance(src: npt.NDArray[np.float64], dst: npt.NDArray[np.float64], T: npt.NDArray[np.float64],
                                 cov: npt.NDArray[np.float64], fit_info: npt.NDArray[np.float64] | None = None) -> dict[str, Any]:
    """Sandwich covariance of a rigid fit: cov, cov_predicted (6x6), chi2_reduced (None if dof <= 0), dof."""

def handeye_transform_uncertainty(T: npt.NDArray[np.float64], cov_6: npt.NDArray[np.float64],
                                  loo_T: npt.NDArray[np.float64]) -> str:
    """handeye.json's uncertainty figures of T_robot_table as JSON."""

def handeye_rotation_vector(R: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Rotation vector (rad) of a 3x3 rotation."""

# --- registration: ICP, signed distance (owner: registration) ---

class IcpCloudTarget:
    """Point-cloud ICP target (any consistent unit): k-d tree + unit normals, built once."""
    def __init__(self, points: npt.NDArray[np.float64], normals: npt.NDArray[np.float64] | None = None,
                 normal_neighbours: int = 10) -> None: ...
    def __len__(self) -> int: ...
    @property
    def normals(self) -> npt.NDArray[np.float64] | None: ...

def icp(source: npt.NDArray[np.float64], target: IcpCloudTarget | Mesh,
        init: npt.NDArray[np.float64] | None = None, *, method: str = "point_to_plane",
        kernel: str = "tukey", kernel_scale: float | None = None, trim_fraction: float = 1.0,
        voxel_sizes: list[float] = ..., max_correspondence_distances: list[float] = ...,
        max_iterations: int = 60, translation_tolerance: float | None = None,
        rotation_tolerance: float = 1e-5, relative_cost_tolerance: float = 1e-6,
        degeneracy_ratio: float = 1e-3, hold_weak_directions: bool = True,
        min_fitness: float = 0.3, normal_compatibility: float | None = None,
        normal_neighbours: int = 10, max_points: int | None = None,
        per_point_distances: bool = True) -> dict[str, object]:
    """Robust coarse-to-fine ICP; returns T_target_source (4, 4), rmse, fitness, iterations,
    iterations_per_level, converged, stop_reason, distances (N,), inlier (N,) (empty unless
    per_point_distances), held, eigenvalue_ratios, kernel_scale, final_max_distance, spacing,
    levels, points_per_level, method, kernel. max_points: at most that many source points per
    level (normal-space sampling from a uniform pool); None = all."""
    ...

def signed_distance(mesh: Mesh, points: npt.NDArray[np.float64]) -> dict[str, npt.NDArray[np.generic]]:
    """Signed distance (mesh frame, mm; > 0 outside): distance, closest, normal, face, sign_reliable."""
    ...

def identify_stage(points: npt.NDArray[np.float64], profile: npt.NDArray[np.int32], index: npt.NDArray[np.int32],
                   station: npt.NDArray[np.int32], mesh: Mesh, sharp_edges: npt.NDArray[np.float64] | None,
                   cad_name: str, params_json: str, prior: npt.NDArray[np.float64],
                   scan_noise_json: str | None = None) -> dict[str, Any]:
    """The identify stage (cvrepair::identify): moves ``points`` (N, 3, prior part frame) into P in
    place; returns json (defects.json's stage keys), deviation (N,), defect_points, deviation_map
    (its CylGrid ``grid`` tuple and the (n_phi, n_x) per-cell fields), timings."""
    ...

def identify_segment(points: npt.NDArray[np.float64], lateral_index: npt.NDArray[np.int64],
                     phi: npt.NDArray[np.float64], x: npt.NDArray[np.float64], r: npt.NDArray[np.float64],
                     dev: npt.NDArray[np.float64], n_usable: int, params_json: str, spacing_mm: float,
                     cell_mm: float | None, sharp_edge_samples: npt.NDArray[np.float64]) -> dict[str, Any]:
    """The stage's segmentation on given lateral samples: json (defects, suppressed, thresholds),
    defect_points, deviation_map."""
    ...

def scan_sampling(points: npt.NDArray[np.float64], profile: npt.NDArray[np.int32], index: npt.NDArray[np.int32],
                  station: npt.NDArray[np.int32]) -> dict[str, float]:
    """The sample steps of a line scan on the unwrapped surface (mm)."""
    ...

def sharp_edge_segments(mesh: Mesh, angle_deg: float) -> npt.NDArray[np.float64]:
    """(E, 2, 3) end points (mm) of the mesh edges whose faces turn by more than angle_deg."""
    ...

def cloud_spacing(points: npt.NDArray[np.float64]) -> float:
    """Median nearest-neighbour spacing of a surface cloud, in its own units."""
    ...

# --- segmentation: the unwrapped deviation map of a turned part (owner: registration) ---

class UnwrappedMap:
    """Points binned on the unwrapped (phi rad, x mm) grid of a turned part (periodic in phi):
    UnwrappedMap(phi (N,) in [0, 2 pi), x (N,) mm, dev (N,) mm, r (N,) mm, grid), ``grid`` a
    full-turn CylGrid's ``as_native()`` tuple of cell centres; each point goes to the cell whose
    extent holds it."""
    def __init__(self, phi: npt.NDArray[np.float64], x: npt.NDArray[np.float64], dev: npt.NDArray[np.float64],
                 r: npt.NDArray[np.float64], grid: tuple[float, float, int, float, float, int]) -> None: ...
    @property
    def shape(self) -> tuple[int, int]: ...
    @property
    def count(self) -> npt.NDArray[np.float64]: ...
    @property
    def sum_dev(self) -> npt.NDArray[np.float64]: ...
    @property
    def sum_r(self) -> npt.NDArray[np.float64]: ...
    @property
    def cell(self) -> npt.NDArray[np.uint32]: ...
    def smooth(self, values: npt.NDArray[np.float64], sigma_cells: float) -> npt.NDArray[np.float64]:
        """Gaussian smoothing in cells: periodic in phi, zero-padded in x."""
        ...
    def plane_heights(self, cells: npt.NDArray[np.int64], r_ref: float,
                      fallback: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        """Centre height (mm) of a plane fitted to each cell's 3 x 3 neighbourhood of raw points."""
        ...

def grid_components(mask: npt.NDArray[np.bool_]) -> list[npt.NDArray[np.int64]]:
    """8-connected components of a (n_phi, n_x) mask, periodic in phi: (n, 2) cell indices each."""
    ...

def grid_dilate(region: npt.NDArray[np.bool_], free: npt.NDArray[np.bool_], steps: int) -> npt.NDArray[np.bool_]:
    """Grow region by steps 8-neighbour rings (periodic in phi) into free cells."""
    ...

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

# --- plan stage (cvrepair::plan) ---

class PlannedPath:
    """A planned, checked and scheduled repair path (part frame P; robot frame R in the schedule)."""
    def passes(self) -> list[dict]: ...
    def links(self) -> list[dict]: ...
    def report(self) -> dict: ...
    def height_field(self) -> tuple[tuple[float, float, int, float, float, int], npt.NDArray[np.float64], npt.NDArray[np.float64]]: ...
    def checks_json(self) -> str: ...
    @property
    def cycle_time_s(self) -> float: ...
    def toolpath_json(self) -> str: ...
    def gcode(self) -> str: ...
    def tcp_csv(self) -> str: ...

def plan_height_field_from_points(points: npt.NDArray[np.float64], cad: Mesh, bbox_min_mm: list[float],
                                  bbox_max_mm: list[float], params_json: str
                                  ) -> tuple[tuple[float, float, int, float, float, int], npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Height field (grid, nominal_radius_mm, excess_mm) of the excess seen in part-frame points (mm)."""
def plan_height_field(grid: tuple[float, float, int, float, float, int], nominal_radius_mm: npt.NDArray[np.float64],
                      excess_mm: npt.NDArray[np.float64], cad: Mesh, T_robot_table: npt.NDArray[np.float64],
                      T_table_stage: npt.NDArray[np.float64], T_stage_part0: npt.NDArray[np.float64], params_json: str, *,
                      obstacles: list[dict] = ..., check_collisions: bool = True,
                      cad_x_range_mm: tuple[float, float] | None = None) -> PlannedPath:
    """The plan stage on a height field; refusals are PlanningError with .reason (nothing_to_cut, ...)."""
def plan_points(points: npt.NDArray[np.float64], bbox_min_mm: list[float], bbox_max_mm: list[float], cad: Mesh,
                cad_name: str, T_robot_table: npt.NDArray[np.float64], T_table_stage: npt.NDArray[np.float64],
                T_stage_part0: npt.NDArray[np.float64], params_json: str, *, obstacles: list[dict] = ...,
                cad_x_range_mm: tuple[float, float] | None = None) -> PlannedPath:
    """The plan stage from defect points (part frame, mm) and the defects' merged bbox."""

# --- milling: dexel material removal (owner: milling) ---

class Cutter:
    """Milling cutter: kind "flat" | "ball", radius and body length above the tip, mm."""
    def __init__(self, kind: str, radius_mm: float, length_mm: float) -> None: ...
    @property
    def kind(self) -> str: ...
    @property
    def radius_mm(self) -> float: ...
    @property
    def length_mm(self) -> float: ...

class Stock:
    """Stock of a turned part as radii r(phi, x) on the full-turn cylindrical grid, part frame
    (centre line +x_P), mm/rad.

    Row j is phi_j = j * 2 pi / n_phi (the part's azimuth, about +x_P from +y_P toward +z_P);
    column i is x_i = x_min + i * dx. A ray's material is 0 <= rho <= r.
    """
    def __init__(self, x_min_mm: float, x_max_mm: float, n_phi: int, n_x: int, radius_mm: float) -> None: ...
    @staticmethod
    def from_radii(x_min_mm: float, x_max_mm: float, radii: npt.NDArray[np.float64]) -> Stock: ...
    @staticmethod
    def from_mesh(mesh: Mesh, x_min_mm: float, x_max_mm: float, n_phi: int, n_x: int, r_max_mm: float) -> Stock: ...
    def copy(self) -> Stock: ...
    @property
    def n_phi(self) -> int: ...
    @property
    def n_x(self) -> int: ...
    @property
    def d_phi(self) -> float: ...
    @property
    def dx(self) -> float: ...
    @property
    def x_range(self) -> tuple[float, float]: ...
    @property
    def phi(self) -> npt.NDArray[np.float64]: ...
    @property
    def grid(self) -> tuple[float, float, int, float, float, int]:
        """(phi0, dphi, n_phi, x0, dx, n_x), as cvrepair_rs.grid.CylGrid.from_native takes it."""
    @property
    def x(self) -> npt.NDArray[np.float64]: ...
    @property
    def radii(self) -> npt.NDArray[np.float64]: ...
    def volume(self) -> float: ...
    def cut(self, starts: npt.NDArray[np.float64], ends: npt.NDArray[np.float64],
            axes_start: npt.NDArray[np.float64], cutter: Cutter,
            axes_end: npt.NDArray[np.float64] | None = None, tolerance_mm: float = 0.02) -> float: ...
    def engagement(self, start: npt.NDArray[np.float64], end: npt.NDArray[np.float64],
                   axis: npt.NDArray[np.float64], cutter: Cutter, tolerance_mm: float = 0.02) -> dict[str, float]: ...
    def cut_engaged(self, start: npt.NDArray[np.float64], end: npt.NDArray[np.float64],
                    axis: npt.NDArray[np.float64], cutter: Cutter, tolerance_mm: float = 0.02) -> dict[str, float]: ...
    def exhaustive_reference(self) -> Stock: ...
    def to_mesh(self, stride_phi: int = 1, stride_x: int = 1) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.int64]]: ...


def axial_meridian_from_vertices(
    x: npt.NDArray[np.float64], r: npt.NDArray[np.float64], tol_mm: float = 1e-4
) -> tuple[list[float], list[float]]:
    """Outer meridian (x_mm, r_mm; part frame, mm) of a turned mesh from its vertices' axial
    positions and radii: the largest radius per axial position, collinear points dropped."""

def axial_datum_default_params() -> dict[str, Any]:
    """Default parameters of locate_axial_datum (mm, deg)."""

def locate_axial_datum(
    x_mm: npt.NDArray[np.float64],
    r_mm: npt.NDArray[np.float64],
    profile: npt.NDArray[np.int64],
    meridian_x_mm: list[float],
    meridian_r_mm: list[float],
    radius_offset_mm: float,
    noise_mm: float,
    params: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Shift along the axis (mm, add to the points' x) that puts scan points (part frame: x along
    the axis, r from it) on the sloped segments (chamfer, flank) of the part's meridian, with its
    std from the points' noise: {shift_mm, shift_std_mm, coarse_shift_mm, n_points, n_profiles,
    residual_sigma_mm, residual_rms_mm, iterations, converged, flanks}. CalibrationError (with
    .reason: no_flank, too_few_points, residual_too_large, at_search_limit) when it cannot."""

class RayMesh:
    """Triangle mesh for ray queries only (mm, its own frame): the BVH without a Mesh's
    pseudo-normals; cast_rays / segments_occluded answer as the module functions on a Mesh."""
    def __init__(self, vertices: npt.NDArray[np.float64], faces: npt.NDArray[np.int64]) -> None: ...
    @property
    def num_triangles(self) -> int: ...
    def cast_rays(self, origins: npt.NDArray[np.float64], directions: npt.NDArray[np.float64],
                  max_toi: float = ...) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.int64], npt.NDArray[np.float64]]:
        """(distance mm NaN miss, face -1 miss, unit normal) per ray."""
    def segments_occluded(self, starts: npt.NDArray[np.float64], ends: npt.NDArray[np.float64],
                          eps_mm: float = ...) -> npt.NDArray[np.bool_]: ...

def predict_cut(x_min_mm: float, x_max_mm: float, radii: npt.NDArray[np.float64], passes: list[npt.NDArray[np.float64]],
                axes: npt.NDArray[np.float64], cutter_kind: str, cutter_radius_mm: float, cutter_length_mm: float,
                tolerance_mm: float = ..., min_depth_mm: float = ..., lift_per_mm2: float = ...,
                max_lift_mm: float = ...) -> dict[str, Any]:
    """The repair loop's predicted cut (part frame, mm): radii_after, owner, depth (n_phi, n_x);
    per segment segment_pass, chip_mm2, segment_x_mm, lift_mm, segment_start/end/axis; point_chip_mm2."""

def loop_measure_field(grid: tuple[float, float, int, float, float, int], points: npt.NDArray[np.float64],
                       deviation_mm: npt.NDArray[np.float64], region: npt.NDArray[np.bool_], cell_mm: float = ...,
                       tolerance_mm: float = ..., smooth_cells: bool = ...) -> dict[str, Any]:
    """The repair loop's measured field of a rescan on a full-turn planning grid (part frame, mm):
    excess_mm, smoothed_mm (n_phi, n_x); threshold_mm, noise_mm, bias_mm, residual_mm3,
    residual_std_mm3, region_area_mm2."""

def binned_cell_stats(grid: tuple[float, float, int, float, float, int], points: npt.NDArray[np.float64],
                      values: npt.NDArray[np.float64], k_sigma: float = ...) -> dict[str, Any]:
    """Per-cell median, trimmed mean, count (n_phi, n_x) and the pooled scatter of values at
    part-frame points on a full-turn grid."""

def fit_undercut(samples: npt.NDArray[np.float64], min_spread_mm2: float = ..., min_spread_x_mm: float = ...,
                 drift: bool = ...) -> dict[str, Any]:
    """Robust fit of u = b + g (x - x_ref) + c A to (M, 4) samples (chip mm^2, x mm, under-cut mm,
    points): b_mm, g_per_mm, c_mm_per_mm2, x_ref_mm, n_samples, rms_mm, x_span_mm."""
