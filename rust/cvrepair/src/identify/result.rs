//! What the stage returns. The serialised structs have the keys `defects.json` holds (units in
//! the key names); per-point and per-cell arrays are plain fields, not serialised.

use serde::Serialize;

use super::sampling::Sampling;
use crate::grid::CylGrid;

/// One defect (part frame P, mm), as in `defects.json`'s `defects` list.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Defect {
    /// 1-based number, in order of detection (excess first).
    pub id: usize,
    /// `"excess"` (material outside the nominal surface) or `"missing"`.
    pub kind: String,
    /// Volume centroid, mm.
    pub centroid_mm: [f64; 3],
    /// Lower corner of the bounding box of the defect's points, mm.
    pub bbox_min_mm: [f64; 3],
    /// Upper corner of that box, mm.
    pub bbox_max_mm: [f64; 3],
    /// Volume between the nominal and the measured surface, mm^3 (a magnitude).
    pub volume_mm3: f64,
    /// Height (excess) or depth (missing) from the quadratic peak fit, mm (a magnitude).
    pub max_height_mm: f64,
    /// Footprint beyond the grow threshold, mm^2.
    pub area_mm2: f64,
    /// The dilated region the volume is integrated over, mm^2.
    pub integration_area_mm2: f64,
    /// Scan points in the integration region.
    pub n_points: usize,
    /// The peak on the measured surface, mm.
    pub peak_mm: [f64; 3],
    /// `[start, end]` rad of the shortest arc holding the region (end may exceed 2 pi).
    pub phi_range_rad: [f64; 2],
    /// `[start, end]` mm along the axis.
    pub x_range_mm: [f64; 2],
    /// Fraction of the footprint's points within the sharp-edge margin.
    pub near_sharp_edge_fraction: f64,
    /// The PLY file of its points (`defect_NN.ply`).
    pub point_cloud: String,
}

/// A region found and not reported, and why (`defects.json`'s `suppressed` list). A figure that
/// could not be computed is `None`, with a `note`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Suppressed {
    /// `"excess"` or `"missing"`.
    pub kind: String,
    /// Footprint, mm^2.
    pub area_mm2: Option<f64>,
    /// Height or depth, mm.
    pub max_height_mm: Option<f64>,
    /// Scan points in its integration region.
    pub n_points: usize,
    /// Volume centroid, mm.
    pub centroid_mm: Option<[f64; 3]>,
    /// Fraction of its footprint's points near a sharp edge.
    pub near_sharp_edge_fraction: Option<f64>,
    /// Why it is not reported.
    pub reason: String,
    /// Which figures could not be computed.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub note: Option<String>,
}

/// The thresholds and grid the segmentation used (`defects.json`'s `thresholds`, the part the
/// segmentation sets).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SegmentThresholds {
    /// Per-point noise sigma, mm.
    pub noise_sigma_mm: f64,
    /// `"given"` or how it was measured.
    pub noise_source: String,
    /// Robust sigma of the smoothed map, mm.
    pub map_sigma_mm: f64,
    /// Seed threshold in map sigmas.
    pub k_sigma: f64,
    /// Seed threshold, mm.
    pub seed_threshold_mm: f64,
    /// Grow threshold in map sigmas.
    pub grow_k_sigma: f64,
    /// Grow threshold, mm.
    pub grow_threshold_mm: f64,
    /// Smallest reported footprint, mm^2.
    pub min_area_mm2: f64,
    /// `"given"` or the default's rule.
    pub min_area_source: String,
    /// Largest fallback fraction of a reported defect.
    pub plane_fit_fallback_fraction_max: f64,
    /// Grid cell, mm.
    pub grid_mm: f64,
    /// `[n_phi, n_x]`.
    pub grid_shape: [usize; 2],
    /// Smoothing sigma, cells.
    pub smoothing_cells: f64,
    /// Dilation, cells.
    pub dilate_cells: usize,
    /// Peak fit radius, mm.
    pub peak_fit_radius_mm: f64,
    /// Sharp-edge dihedral angle, deg.
    pub sharp_edge_angle_deg: f64,
    /// Sharp-edge margin, mm.
    pub sharp_edge_margin_mm: f64,
    /// Height below which a region at an edge is a false feature, mm.
    pub false_feature_max_height_mm: f64,
    /// Points on the lateral surface (binned).
    pub n_points_segmented: usize,
    /// Usable points not on the lateral surface.
    pub n_points_not_lateral: usize,
}

/// The scan's sampling as recorded in `thresholds.sampling_mm`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SamplingRecord {
    /// The lattice steps.
    #[serde(flatten)]
    pub steps: Sampling,
    /// Median nearest-neighbour spacing of the scan, mm.
    pub nearest_neighbour_spacing_mm: f64,
}

/// `defects.json`'s `thresholds`: the segmentation's, and how the grid and normals were chosen.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Thresholds {
    /// The segmentation's thresholds.
    #[serde(flatten)]
    pub segment: SegmentThresholds,
    /// `"given"` or `"from the scan's sampling (grid_cell_from_sampling)"`.
    pub grid_source: String,
    /// The scan's sampling.
    pub sampling_mm: SamplingRecord,
    /// Neighbours of the scan's PCA normals in the registration.
    pub pca_normal_neighbours: usize,
    /// The caller's record of the scan's noise (copied as given; absent when none is given).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub scan_noise: Option<serde_json::Value>,
}

/// A direction the registration held at the prior, in the part frame.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct HeldDirection {
    /// `"rotation"` or `"translation"`.
    pub kind: String,
    /// Unit axis.
    pub axis: [f64; 3],
    /// A point on the rotation axis, mm.
    pub point: [f64; 3],
    /// Eigenvalue ratio that made it weak.
    pub ratio: f64,
}

/// `defects.json`'s `registration` (the caller adds where the poses came from).
#[derive(Debug, Clone, PartialEq, Serialize)]
#[allow(non_snake_case)]
pub struct RegistrationSummary {
    /// The refined mounting `T_stage_part0 = T_stage_part0_prior inv(T_part_priorpart)`.
    pub T_stage_part0: [[f64; 4]; 4],
    /// The prior mounting the cloud was reconstructed with.
    pub T_stage_part0_prior: [[f64; 4]; 4],
    /// The registration: maps the prior part frame P' into the CAD's part frame P.
    pub T_part_priorpart: [[f64; 4]; 4],
    /// RMS distance of the inliers to the CAD surface, mm.
    pub rmse: f64,
    /// Inlier fraction.
    pub fitness: f64,
    /// Gauss-Newton iterations over all levels.
    pub iterations: usize,
    /// Whether the last level met a tolerance with enough overlap.
    pub converged: bool,
    /// Why the last level stopped.
    pub stop_reason: String,
    /// Residual (`"point_to_plane"` / `"point_to_point"`).
    pub method: String,
    /// Robust kernel.
    pub kernel: String,
    /// Weak directions held at the prior.
    pub held_directions: Vec<HeldDirection>,
    /// Eigenvalues of the normal equations over the largest, ascending.
    pub eigenvalue_ratios: [f64; 6],
    /// Final maximum correspondence distance, mm.
    pub final_max_distance_mm: f64,
}

/// The unwrapped deviation map of a turned part on its [`CylGrid`] (part frame P): cell
/// `(j, i)` is centred at azimuth `grid.phi(j)` (rad) and axial position `grid.x(i)` (mm); the
/// per-cell fields are row-major `(n_phi, n_x)` (`k = j n_x + i`).
#[derive(Debug, Clone, PartialEq)]
pub struct DeviationMap {
    /// The full-turn grid of cell centres.
    pub grid: CylGrid,
    /// Points per cell.
    pub count: Vec<i32>,
    /// Raw mean deviation, mm (NaN where empty).
    pub deviation_mm: Vec<f64>,
    /// Smoothed deviation, mm (0 where not covered).
    pub smoothed_mm: Vec<f64>,
    /// Mean nominal radius, mm (the median radius where empty).
    pub radius_mm: Vec<f64>,
    /// 0 = no defect, i = the i-th defect.
    pub label: Vec<i32>,
    /// Cells the smoothed map is defined on (data nearby).
    pub covered: Vec<bool>,
}

/// The segmentation of one deviation field.
#[derive(Debug, Clone)]
pub struct Segmentation {
    /// Reported defects.
    pub defects: Vec<Defect>,
    /// Per defect, the indices (into the cloud) of its points, ascending.
    pub defect_points: Vec<Vec<u32>>,
    /// Regions not reported.
    pub suppressed: Vec<Suppressed>,
    /// The deviation map.
    pub deviation_map: DeviationMap,
    /// Thresholds and grid.
    pub thresholds: SegmentThresholds,
}

/// The result of [`super::identify`]. Serialises to the `defects.json` keys the stage sets
/// (`defects`, `registration`, `thresholds`, `suppressed`, `warnings`).
#[derive(Debug, Clone, Serialize)]
pub struct Identification {
    /// Reported defects.
    pub defects: Vec<Defect>,
    /// The registration.
    pub registration: RegistrationSummary,
    /// Thresholds, grid and sampling.
    pub thresholds: Thresholds,
    /// Regions not reported.
    pub suppressed: Vec<Suppressed>,
    /// Notes for the user (mesh, registration).
    pub warnings: Vec<String>,
    /// Signed deviation of every point (input order), mm, + outside the CAD solid.
    #[serde(skip)]
    pub deviation: Vec<f64>,
    /// Points whose sign is unreliable (closest point on an open or non-manifold edge).
    #[serde(skip)]
    pub n_sign_unreliable: usize,
    /// Per defect, the indices of its points, ascending.
    #[serde(skip)]
    pub defect_points: Vec<Vec<u32>>,
    /// The deviation map.
    #[serde(skip)]
    pub deviation_map: DeviationMap,
    /// Wall time of each phase, s: `sampling`, `register`, `deviation`, `segment`.
    #[serde(skip)]
    pub timings_s: Vec<(&'static str, f64)>,
}
