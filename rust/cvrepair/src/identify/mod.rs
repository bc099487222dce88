//! # The identify stage (the paper's O.3): registration, signed deviation, segmentation, figures
//!
//! [`identify`] takes a scan already reconstructed into the *prior* part frame P' (the calibrated
//! scanner and stage poses with the prior mounting `T_stage_part0`, CONVENTIONS; lengths mm,
//! angles rad), with each point's provenance (profile, index in the profile, station), and the
//! CAD model in the part frame P. It returns the defects of the part in P:
//!
//! 1. **Sampling** ([`sampling`]): the scan's steps along and across profiles on the unwrapped
//!    surface, which set the default grid cell and the PCA neighbourhood of the scan's normals.
//! 2. **Registration** ([`crate::icp`]): robust point-to-mesh ICP of P' to P on a normal-space
//!    sample of at most [`params::REGISTRATION_POINTS`] points per level (a turned part cannot
//!    show its rotation about, or its position along, its axis: those directions are held at the
//!    prior and reported). The cloud is moved into P in place; the refined mounting is
//!    `T_stage_part0 = T_stage_part0_prior inv(T_P_P')`.
//! 3. **Signed deviation** ([`crate::sdf::for_each_signed_distance`]) of every point to the CAD
//!    surface (positive outside: excess material), in chunks written into preallocated outputs:
//!    of the closest CAD point only its triangle is kept (4 bytes a point), and only when it lies
//!    on the lateral surface, the only place the segmentation looks; the segmentation recomputes
//!    the point from it, bit for bit, where it needs it ([`segment::ClosestTriangles`]).
//! 4. **Segmentation** ([`segment`]) on the unwrapped (phi, x) grid of cell `grid_mm` (a
//!    full-turn [`crate::grid::CylGrid`], phi the part's azimuth about +x_P): the per-cell mean
//!    deviation smoothed by a normalised Gaussian (periodic in phi), its robust
//!    noise `sigma_map` (1.4826 MAD) setting the thresholds; a defect is an 8-connected region
//!    (periodic in phi) of cells beyond `grow_k_sigma sigma_map` of one sign containing a cell
//!    beyond `k_sigma sigma_map` (hysteresis), dilated by `dilate_cells` so the fringe of a smooth
//!    defect is integrated too.
//! 5. **Figures**: from *unsmoothed* cell heights (a plane fitted to the raw points of each
//!    cell's 3 x 3 neighbourhood, evaluated at the centre; a defect with more than
//!    [`params::MAX_FALLBACK_FRACTION`] of its cells without a plane is refused): the volume
//!    `V = sum ((r + h)^2 - r^2) / 2 dphi dx` between the nominal radius `r` and the measured
//!    surface (the exact volume element of a radial height field), its centroid from the same
//!    cylindrical moments, the footprint `sum r dphi dx`, and the height from a quadratic fit
//!    of the raw points around the smoothed peak ([`figures::peak_height`]).
//! 6. **False features at sharp edges**: a region is suppressed only when most of its points lie
//!    within `sharp_edge_margin_mm` of a sharp CAD edge ([`edges`]) *and* it is lower than
//!    `false_feature_max_height_mm`.
//!
//! No figure is NaN or infinite: a defect whose figure cannot be computed is refused
//! ([`IdentifyError::NonFiniteFigure`]).
//!
//! ## Calling it
//! ```no_run
//! use cvrepair::identify::{identify, Cad, IdentifyParams, ScanCloud};
//! use cvrepair::mesh::Mesh;
//! # fn demo(vertices: Vec<[f64; 3]>, faces: Vec<[u32; 3]>, mut points: Vec<[f64; 3]>,
//! #         profile: Vec<i32>, index: Vec<i32>, station: Vec<i32>) -> Result<(), cvrepair::Error> {
//! let mesh = Mesh::new(&vertices, &faces)?;                 // CAD in the part frame P, mm
//! let params = IdentifyParams::default();                   // the [identify] section's defaults
//! let cad = Cad::new(&mesh, "part.stl", params.sharp_edge_angle_deg);
//! let prior = nalgebra::Matrix4::identity();                 // T_stage_part0 the cloud was built with
//! let cloud = ScanCloud { points: &mut points, profile: &profile, index: &index, station: &station };
//! let found = identify(cloud, &cad, &params, &prior, None)?; // points are now in P
//! println!("{}", serde_json::to_string_pretty(&found).unwrap()); // defects.json's keys
//! # Ok(()) }
//! ```

pub mod edges;
pub mod error;
pub mod figures;
pub mod params;
pub mod result;
pub mod sampling;
pub mod segment;

use nalgebra::Matrix4;
use rayon::prelude::*;

pub use error::IdentifyError;
pub use params::{IcpSettings, IdentifyParams};
pub use result::{Defect, DeviationMap, HeldDirection, Identification, RegistrationSummary, Suppressed, Thresholds};
pub use sampling::Sampling;

use crate::icp::{self, MeshTarget, StopReason};
use crate::mesh::Mesh;

/// The least number of points [`identify`] works with.
pub const MIN_POINTS: usize = 100;

/// A reconstructed scan: points (in: the prior part frame P'; out: the part frame P, mm) and each
/// point's provenance (profile, index in its profile, station), as `cvrepair_rs.reconstruct`
/// writes them.
#[derive(Debug)]
pub struct ScanCloud<'a> {
    /// Points, moved into P by [`identify`].
    pub points: &'a mut [[f64; 3]],
    /// Profile of each point.
    pub profile: &'a [i32],
    /// Index of each point in its profile.
    pub index: &'a [i32],
    /// Station (scanner mount) of each point.
    pub station: &'a [i32],
}

/// The CAD model prepared for the stage: its mesh (part frame P, mm; BVH and pseudo-normals
/// built once by [`Mesh::new`]), a name for messages, and its sharp edges.
#[derive(Debug, Clone)]
pub struct Cad<'a> {
    /// The mesh.
    pub mesh: &'a Mesh,
    /// Name in messages (its file, usually).
    pub name: String,
    /// End points (P, mm) of the edges sharper than the segmentation's `sharp_edge_angle_deg`.
    pub sharp_edges: Vec<[[f64; 3]; 2]>,
}

impl<'a> Cad<'a> {
    /// Prepare `mesh` with the edges sharper than `sharp_edge_angle_deg`
    /// ([`edges::sharp_edge_segments`]).
    pub fn new(mesh: &'a Mesh, name: &str, sharp_edge_angle_deg: f64) -> Self {
        Cad { mesh, name: name.into(), sharp_edges: edges::sharp_edge_segments(mesh, sharp_edge_angle_deg) }
    }

    /// Use sharp edges found elsewhere (end points in P, mm).
    pub fn with_sharp_edges(mesh: &'a Mesh, name: &str, sharp_edges: Vec<[[f64; 3]; 2]>) -> Self {
        Cad { mesh, name: name.into(), sharp_edges }
    }
}

fn rows4(m: &Matrix4<f64>) -> [[f64; 4]; 4] {
    let mut out = [[0.0; 4]; 4];
    for (r, row) in out.iter_mut().enumerate() {
        for (c, v) in row.iter_mut().enumerate() {
            *v = m[(r, c)];
        }
    }
    out
}

/// Find the defects of the scanned part in `cloud` against `cad` (see the module docs).
///
/// `prior` is the mounting `T_stage_part0` the cloud was reconstructed with (for the refined
/// mounting in the result); `scan_noise` is copied into `thresholds.scan_noise` as given (the
/// caller's record of the scan's noise). On success the points of `cloud` are in the part
/// frame P and [`Identification::deviation`] holds each point's signed deviation (mm).
///
/// Errors: see [`IdentifyError`]; bad arrays or a registration that cannot start are
/// [`IdentifyError::Core`].
pub fn identify(
    cloud: ScanCloud<'_>,
    cad: &Cad<'_>,
    params: &IdentifyParams,
    prior: &Matrix4<f64>,
    scan_noise: Option<serde_json::Value>,
) -> Result<Identification, IdentifyError> {
    params.validate()?;
    let ScanCloud { points, profile, index, station } = cloud;
    let n = points.len();
    if profile.len() != n || index.len() != n || station.len() != n {
        return Err(IdentifyError::ProvenanceMismatch { points: n, profile: profile.len(), index: index.len(), station: station.len() });
    }
    if n < MIN_POINTS {
        return Err(IdentifyError::TooFewPoints { n_points: n, min_points: MIN_POINTS });
    }
    if n > u32::MAX as usize {
        return Err(crate::Error::input(format!("identify: {n} points; at most 2^32")).into());
    }
    crate::error::ensure_finite(points.as_flattened(), "identify points")?;
    crate::frames::validate_rigid(prior, "T_stage_part0_prior")?;
    let mesh = cad.mesh;
    let mut warnings = Vec::new();
    if !mesh.is_oriented() {
        warnings.push(
            "CAD mesh is not a closed, consistently oriented surface: deviation signs are unreliable near its open or non-manifold edges"
                .to_string(),
        );
    }
    if mesh.dropped_triangles() > 0 {
        warnings.push(format!("CAD mesh: {} degenerate or duplicate triangles ignored", mesh.dropped_triangles()));
    }

    let mut timings_s = Vec::new();
    let mut clock = std::time::Instant::now();
    let mut lap = |phase: &'static str| {
        timings_s.push((phase, clock.elapsed().as_secs_f64()));
        clock = std::time::Instant::now();
    };
    let steps = sampling::scan_sampling(points, profile, index, station);
    lap("sampling");
    let icp_settings = match &params.icp {
        Some(s) => s.clone(),
        None => {
            let mut s = IcpSettings::for_identify();
            s.icp.normal_neighbours = sampling::pca_neighbours_for_sampling(&steps, s.icp.normal_neighbours);
            s
        }
    };
    icp_settings.validate()?;
    let reg = icp::register(points, &MeshTarget::new(mesh), &Matrix4::identity(), &icp_settings.icp)?;
    if reg.stop_reason == StopReason::InsufficientOverlap {
        let e = IdentifyError::RegistrationFailed {
            fitness: reg.fitness,
            final_max_distance_mm: reg.final_max_distance,
            min_fitness: icp_settings.icp.min_fitness,
        };
        if icp_settings.raise_on_failure {
            return Err(e);
        }
        warnings.push(e.to_string());
    }
    let t = reg.transform;
    points.par_iter_mut().for_each(|p| {
        let q = t.transform_point(&nalgebra::Point3::new(p[0], p[1], p[2]));
        *p = [q.x, q.y, q.z];
    });
    lap("register");

    // Per point, the deviation and (4 bytes) the triangle of its closest CAD point when that
    // point is lateral; the lateral radii for the grid's reference radius and the x range.
    let mut deviation = vec![0.0f64; n];
    let mut triangle = vec![segment::NOT_LATERAL; n];
    let mut radii: Vec<f64> = Vec::with_capacity(n);
    let mut x_range = (f64::INFINITY, f64::NEG_INFINITY);
    let (mut n_usable, mut n_unreliable) = (0usize, 0usize);
    crate::sdf::for_each_signed_distance(mesh, points, |i, s| {
        deviation[i] = s.distance;
        if !s.sign_reliable {
            n_unreliable += 1;
            return;
        }
        n_usable += 1;
        if s.normal[0].abs() < params.lateral_normal_max {
            triangle[i] = s.triangle;
            let [_, x, r] = segment::unwrap(s.closest);
            radii.push(r);
            x_range = (x_range.0.min(x), x_range.1.max(x));
        }
    })?;

    let (mut rmse, mut fitness) = (reg.rmse, reg.fitness);
    if !icp_settings.icp.per_point_distances {
        // ICP measured rmse / fitness on its sample only; every point's distance to the surface
        // is |deviation|, so the figures over all points (same definitions) come for free here.
        let (inl, sq) = crate::numeric::ordered_par_fold(
            deviation.len(),
            1 << 16,
            || (0usize, 0.0),
            |(n, s), i| {
                let d = deviation[i];
                if d.abs() <= reg.final_max_distance {
                    (n + 1, s + d * d)
                } else {
                    (n, s)
                }
            },
            |a, b| (a.0 + b.0, a.1 + b.1),
        );
        fitness = inl as f64 / n as f64;
        rmse = if inl > 0 { (sq / inl as f64).sqrt() } else { 0.0 };
    }

    lap("deviation");
    let spacing = reg.spacing;
    let cell = params.grid_mm.unwrap_or_else(|| sampling::grid_cell_from_sampling(spacing, &steps));
    let edge_samples = edges::sample_segments(&cad.sharp_edges, cell / 2.0);
    let points: &[[f64; 3]] = points;
    let lateral = segment::ClosestTriangles { mesh, points, deviation: &deviation, triangle };
    let seg = segment::segment_samples(points, &lateral, radii, x_range, n_usable, params, spacing, Some(cell), &edge_samples)?;
    drop(lateral);
    let mut suppressed = seg.suppressed;
    segment::refuse_non_finite_figures(&seg.defects, &mut suppressed, &cad.name)?;

    lap("segment");
    let t_stage_part0 = prior * t.try_inverse().unwrap_or_else(Matrix4::identity);
    if !reg.converged {
        warnings.push(format!("registration did not converge ({}); deviations may be biased", reg.stop_reason.as_str()));
    }
    let registration = RegistrationSummary {
        T_stage_part0: rows4(&t_stage_part0),
        T_stage_part0_prior: rows4(prior),
        T_part_priorpart: rows4(&t),
        rmse,
        fitness,
        iterations: reg.iterations,
        converged: reg.converged,
        stop_reason: reg.stop_reason.as_str().into(),
        method: icp_settings.icp.method.as_str().into(),
        kernel: icp_settings.icp.kernel.as_str().into(),
        held_directions: reg
            .held
            .iter()
            .map(|h| HeldDirection { kind: h.kind.into(), axis: h.axis, point: h.point, ratio: h.ratio })
            .collect(),
        eigenvalue_ratios: reg.eigenvalue_ratios,
        final_max_distance_mm: reg.final_max_distance,
    };
    let thresholds = Thresholds {
        segment: seg.thresholds,
        grid_source: if params.grid_mm.is_some() { "given".into() } else { "from the scan's sampling (grid_cell_from_sampling)".into() },
        sampling_mm: result::SamplingRecord { steps, nearest_neighbour_spacing_mm: spacing },
        pca_normal_neighbours: icp_settings.icp.normal_neighbours,
        scan_noise,
    };
    Ok(Identification {
        defects: seg.defects,
        registration,
        thresholds,
        suppressed,
        warnings,
        deviation,
        n_sign_unreliable: n_unreliable,
        defect_points: seg.defect_points,
        deviation_map: seg.deviation_map,
        timings_s,
    })
}
