//! Marker-hole detection: drilled holes in a reconstructed scan of the marker part (points in
//! the part-fixed frame S0, mm) -> each hole's centre, its covariance and why a cavity was
//! rejected.
//!
//! ## Steps
//! 1. The part's cylinder, fitted robustly ([`fits`]) to at most ~200 k of the points, unwraps
//!    the cloud to (axial `s`, azimuth `phi`, height `h` above the cylinder).
//! 2. The thresholds come from the scan: a cavity sample lies deeper than `depth_sigma` depth-noise
//!    std (never less than `hole_depth_threshold_mm`), surface and floor samples within
//!    `surface_sigma` std (never less than `surface_tol_mm`); a label contradicts a round rim
//!    beyond 4 lateral-jitter std (never less than [`MISLABEL_TOL_MM`]); a cavity must cover
//!    `min_hole_area_mm2` at the scan's measured sample spacing, and its samples need 3 deep
//!    neighbours of 8 (a spike is not a cavity) ([`cavities`]).
//! 3. Cavities are 8-connected components of deep samples on a `cluster_cell_mm` grid of the
//!    unwrapped surface (clustered twice, the seam moved by pi, keeping the partition with fewer
//!    components). For each, in tangent coordinates (`s`, `rho sin(dphi)`) about its centroid:
//!    the rim crossings (surface-to-floor transitions interpolated to half the floor depth,
//!    [`crossings`]) give a rough circle (Tukey-weighted geometric fit), used when within
//!    [`ROUGH_CENTRE_TOL_MM`] of the centroid; then every sample within 1.6 mm of that circle is
//!    labelled inside (floor depth; a ray that returned nothing between two surface samples of
//!    its profile: the triangulation shadow; optionally where a floor sample's ray entered the
//!    hole) or outside (surface level).
//! 4. The common rim radius (one drill) maximises the summed log evidence of all holes (unless
//!    `hole_diameter_mm` is given), and each centre is the posterior mean of the label model of
//!    `crate::rim` over lattices of candidates, wide then fine ([`posterior`]); the labels are
//!    taken again about the posterior centre when the rough circle was off.
//! 5. A cavity is rejected as partial (touching the end of the scan, or the surface around its
//!    rim seen over less than `min_rim_coverage_deg`), occluded (too few labels), ill-constrained
//!    (posterior std above `max_centre_std_mm`) or spiky (more than `max_mislabelled_fraction` of
//!    its labels contradict a round rim), and says why ([`HoleRejection`]).
//!
//! The centre in S0 is the point of the fitted cylinder at the posterior (s, y); its covariance
//! maps the posterior's by d(centre)/d(s, y) and adds [`RADIAL_STD_MM`] along the surface
//! normal. Lengths mm, angles rad (`_deg` in degrees).

mod cavities;
mod crossings;
mod fits;
mod numeric;
mod posterior;

use nalgebra::{Matrix2, Matrix3, SMatrix, Vector2, Vector3};
use rayon::prelude::*;
use serde::Serialize;

use super::{HandEyeError, HandEyeParams, HoleWalls};
use cavities::{clusters, neighbour_count, sample_spacing, SampleGrid};
use crossings::{rim_crossings, shadowed_rays, RimContext};
use numeric::{mean, median, py_float, quantile, round9, thin, wrap};

/// Assumed std of a hole centre along the part's surface normal (the fitted cylinder's radius
/// error, common to all holes; thousands of points fix it to a few micrometres), mm.
pub const RADIAL_STD_MM: f64 = 0.005;
/// Labels of each kind per hole in the wide posterior stages and the radius evidence of the
/// reference path (`fast_paths = false`).
pub const COARSE_LABELS: usize = 1500;
/// Labels of each kind per hole in the fine stages of the reference path.
pub const FINE_LABELS: usize = 5000;
/// The fast path's budgets (wide stages and radius evidence; fine stages): a 0.1 mm scanner's
/// 2000 labels of each kind give a centre std of ~0.01 mm, half the robot's drilling error; a
/// scan with fewer labels (the paper cell) is not affected.
pub const COARSE_LABELS_FAST: usize = 500;
/// See [`COARSE_LABELS_FAST`].
pub const FINE_LABELS_FAST: usize = 2000;
/// Floor (mm) of the distance beyond which a label contradicts a round rim.
pub const MISLABEL_TOL_MM: f64 = 0.3;
/// Largest distance (mm) of the rim crossings' circle from the cavity centroid for it to seed
/// the labels (else the centroid and the nominal radius do).
pub const ROUGH_CENTRE_TOL_MM: f64 = 1.5;
/// Rim radius assumed before the common radius is known, when `hole_diameter_mm` is not given, mm.
const NOMINAL_RADIUS_MM: f64 = 2.5;
/// At most this many points fit the cylinder (5 parameters: far below the scanner noise).
const CYLINDER_POINTS: usize = 200_000;
/// Fewest points the detector accepts.
pub const MIN_CLOUD_POINTS: usize = 100;

/// The reconstructed marker scan: points in S0 (mm) with their provenance (profile, pixel
/// index in the profile) and, for `entry_labels`, each point's unit laser-ray direction toward
/// the scanner in the same frame.
#[derive(Debug, Clone, Copy)]
pub struct HoleCloud<'a> {
    /// Points, S0, mm.
    pub points: &'a [[f64; 3]],
    /// Profile of each point.
    pub profile: &'a [i64],
    /// Pixel of each point in its profile.
    pub index: &'a [i64],
    /// Unit ray direction toward the scanner per point (S0), or `None`.
    pub rays: Option<&'a [[f64; 3]]>,
}

/// The scan's noise (std, mm), measured from the scan or given: every depth, surface and
/// mislabel test scales with it. The default is the paper cell's.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ScanNoise {
    /// Depth noise, mm.
    pub depth_noise_mm: f64,
    /// Lateral (x) jitter, mm.
    pub lateral_jitter_mm: f64,
}

impl Default for ScanNoise {
    fn default() -> Self {
        ScanNoise { depth_noise_mm: 0.08, lateral_jitter_mm: 0.0 }
    }
}

/// Accepted or rejected.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum HoleStatus {
    /// Usable for the fit.
    Ok,
    /// Not used; [`Hole::rejection`] says why.
    Rejected,
}

/// Why a cavity was rejected, with the figures.
#[derive(Debug, Clone, PartialEq)]
pub enum HoleRejection {
    /// The cavity touches the end of the scanned surface.
    TouchesScanEnd,
    /// Too few floor or rim-surface labels.
    Occluded {
        /// Inside labels.
        n_inside: usize,
        /// Outside labels.
        n_outside: usize,
    },
    /// The surface around the rim is seen over less than `min_deg`.
    Coverage {
        /// Seen, deg.
        coverage_deg: f64,
        /// `min_rim_coverage_deg`.
        min_deg: f64,
    },
    /// The posterior centre std exceeds `max_mm`.
    IllConstrained {
        /// Root of the posterior covariance's trace, mm.
        std_mm: f64,
        /// `max_centre_std_mm`.
        max_mm: f64,
    },
    /// Too many labels contradict a round rim.
    Spiky {
        /// Fraction of the labels that do.
        fraction: f64,
        /// `max_mislabelled_fraction`.
        max_fraction: f64,
    },
}

impl std::fmt::Display for HoleRejection {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match *self {
            HoleRejection::TouchesScanEnd => write!(f, "partial: the hole touches the end of the scanned surface"),
            HoleRejection::Occluded { n_inside, n_outside } => write!(f, "occluded: {n_inside} floor and {n_outside} rim-surface samples"),
            HoleRejection::Coverage { coverage_deg, min_deg } => {
                write!(f, "partial/occluded: the surface around the rim is seen over {coverage_deg:.0} deg (< {min_deg:.0} deg)")
            }
            HoleRejection::IllConstrained { std_mm, max_mm } => {
                write!(f, "ill-constrained: centre std {std_mm:.3} mm (> {} mm)", py_float(max_mm))
            }
            HoleRejection::Spiky { fraction, max_fraction } => write!(
                f,
                "spiky: {:.0}% of the samples around the rim contradict a round hole (> {:.0}%)",
                100.0 * fraction,
                100.0 * max_fraction
            ),
        }
    }
}

/// One cavity of handeye.json's `holes` (keys as the Python stage wrote them; the fields only
/// defined once the posterior ran are left out of the JSON for a cavity rejected before it).
#[allow(non_snake_case)]
#[derive(Debug, Clone, Serialize)]
pub struct Hole {
    /// Axial position of the centre (the cavity's before the posterior), mm along the cylinder.
    pub axial_mm: f64,
    /// Arc position of the centre on the cylinder, mm (`phi * radius`).
    pub arc_mm: f64,
    /// Distinct rim crossings.
    pub n_rim: usize,
    /// Cavity samples.
    pub n_points: usize,
    /// Accepted or rejected.
    pub status: HoleStatus,
    /// Why rejected ("" when accepted).
    pub reason: String,
    /// Why rejected, typed (not in the JSON: `reason` is its text).
    #[serde(skip)]
    pub rejection: Option<HoleRejection>,
    /// Whether the rim crossings' circle seeded the labels, and why not.
    pub rim_fit: String,
    /// RMS of the rim circle's inlying residuals, mm; `None` when not fitted.
    pub rim_rms_mm: Option<f64>,
    /// Inside labels from the floor samples' ray entry points.
    pub n_entry_labels: usize,
    /// Inside labels from the triangulation shadow (with `shadow_labels`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub n_shadow_labels: Option<usize>,
    /// Centre, S0, mm.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub centre_S0: Option<[f64; 3]>,
    /// The common rim radius, mm.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub radius_mm: Option<f64>,
    /// Root of the posterior covariance's trace, mm.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub centre_std_mm: Option<f64>,
    /// Covariance of the centre, S0, mm^2.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub centre_cov_S0: Option<[[f64; 3]; 3]>,
    /// Distance of the posterior centre from the rough one, mm (tangent plane).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub crossing_centre_shift_mm: Option<f64>,
    /// How much of the rim's surrounding surface is seen, deg.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub coverage_deg: Option<f64>,
    /// Fraction of the labels that contradict a round rim (when the test ran).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mislabelled_fraction: Option<f64>,
}

/// The fitted cylinder of the part (S0): the axis point at x = 0, unit axis, radius.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct CylinderFit {
    /// Point of the axis, mm.
    pub point: [f64; 3],
    /// Unit axis direction.
    pub axis: [f64; 3],
    /// Radius, mm.
    pub radius_mm: f64,
}

/// The thresholds the tests used (handeye.json's `noise`, without its `source`).
#[derive(Debug, Clone, Serialize)]
pub struct HoleThresholds {
    /// Depth noise the tests scale with, mm.
    pub depth_noise_mm: f64,
    /// Lateral jitter, mm.
    pub lateral_jitter_mm: f64,
    /// Cavity samples lie deeper than this, mm.
    pub depth_threshold_mm: f64,
    /// Surface and floor samples lie within this, mm.
    pub surface_tol_mm: f64,
    /// A label farther than this on the wrong side of the rim contradicts it, mm.
    pub mislabel_tol_mm: f64,
    /// Smallest cavity, samples.
    pub min_cavity_points: usize,
    /// Median sample spacing along a profile and between profiles, mm.
    pub sample_spacing_mm: [f64; 2],
}

/// What [`detect_holes`] found.
#[derive(Debug, Clone, Serialize)]
pub struct HoleDetection {
    /// Every cavity, accepted or rejected.
    pub holes: Vec<Hole>,
    /// The part's fitted cylinder.
    pub cylinder: CylinderFit,
    /// The thresholds used.
    pub thresholds: HoleThresholds,
}

/// Tangent-frame positions, mm.
type Points2 = Vec<[f64; 2]>;

/// The samples near one cavity (within 8 mm of its centroid, point order) in its tangent frame.
struct Window {
    /// Point indices.
    j: Vec<usize>,
    s: Vec<f64>,
    h: Vec<f64>,
    y: Vec<f64>,
    lat: Vec<[f64; 2]>,
    lat_in: Vec<[f64; 2]>,
    prof: Vec<i64>,
    pix: Vec<i64>,
}

/// Labels about a rim circle.
struct Labels {
    inside: Vec<[f64; 2]>,
    outside: Vec<[f64; 2]>,
    n_shadow: usize,
    n_entry: usize,
}

/// A cavity between the rough circle and the posterior.
struct Candidate {
    hole: Hole,
    window: Window,
    phc: f64,
    floor: f64,
    rough_centre: [f64; 2],
    rough_radius: f64,
    labels: Labels,
}

/// Everything of the cloud the cavities share.
struct Unwrapped<'a> {
    s: Vec<f64>,
    phi: Vec<f64>,
    rho: Vec<f64>,
    h: Vec<f64>,
    /// Where each deep point's ray entered the hole (s, phi), NaN where unknown.
    entry: Option<Vec<[f64; 2]>>,
    prof: &'a [i64],
    pix: &'a [i64],
    grid: SampleGrid,
    radius: f64,
    surface_tol: f64,
}

impl Unwrapped<'_> {
    /// Inside and outside labels within 1.6 mm of the rim circle (`cc`, `rr`), thinned to the
    /// reference budget, with the counts of shadow and ray-entry labels among the inside ones.
    fn labels(&self, w: &Window, phc: f64, floor: f64, cc: [f64; 2], rr: f64, p: &HandEyeParams) -> Labels {
        let n = w.j.len();
        let (mut win, mut ring, mut is_floor, mut surface) = (vec![false; n], vec![false; n], vec![false; n], vec![false; n]);
        for k in 0..n {
            let dist = (w.s[k] - cc[0]).hypot(w.y[k] - cc[1]);
            win[k] = dist < rr + 1.8;
            ring[k] = win[k] && (dist - rr).abs() < 1.6;
            is_floor[k] = win[k] && (w.h[k] - floor).abs() < self.surface_tol;
            surface[k] = w.h[k].abs() < self.surface_tol;
        }
        let near_rim = |q: &[f64; 2]| ((q[0] - cc[0]).hypot(q[1] - cc[1]) - rr).abs() < 1.6;
        let mut inside: Vec<[f64; 2]> = (0..n).filter(|&k| ring[k] && is_floor[k]).map(|k| w.lat_in[k]).collect();
        let mut n_entry = 0;
        if let (Some(entry), true) = (&self.entry, p.entry_labels) {
            let e: Vec<[f64; 2]> = (0..n)
                .filter(|&k| is_floor[k] && entry[w.j[k]][0].is_finite())
                .map(|k| {
                    let [es, ephi] = entry[w.j[k]];
                    [es, self.radius * wrap(ephi - phc).sin()]
                })
                .filter(near_rim)
                .collect();
            n_entry = e.len();
            inside.extend(e);
        }
        let mut n_shadow = 0;
        if p.shadow_labels {
            let surf: Vec<usize> = (0..n).filter(|&k| win[k] && surface[k]).collect();
            let sh: Vec<[f64; 2]> = shadowed_rays(&surf, &w.prof, &w.pix, &w.lat, &self.grid, 2.0 * rr + 3.0).into_iter().filter(near_rim).collect();
            n_shadow = sh.len();
            inside.extend(sh);
        }
        let outside: Vec<[f64; 2]> = (0..n).filter(|&k| ring[k] && surface[k]).map(|k| w.lat[k]).collect();
        Labels { inside: thin(&inside, FINE_LABELS), outside: thin(&outside, FINE_LABELS), n_shadow, n_entry }
    }
}

fn check_cloud(cloud: &HoleCloud<'_>, noise: &ScanNoise) -> Result<(), HandEyeError> {
    let n = cloud.points.len();
    if cloud.profile.len() != n || cloud.index.len() != n || cloud.rays.is_some_and(|r| r.len() != n) {
        return Err(HandEyeError::CloudArrays {
            n_points: n,
            n_profile: cloud.profile.len(),
            n_index: cloud.index.len(),
            n_rays: cloud.rays.map(|r| r.len()),
        });
    }
    if n < MIN_CLOUD_POINTS {
        return Err(HandEyeError::TooFewPoints { n_points: n, needed: MIN_CLOUD_POINTS });
    }
    let bad: Vec<usize> = (0..n).filter(|&i| !cloud.points[i].iter().all(|v| v.is_finite())).collect();
    if let Some(&first) = bad.first() {
        return Err(HandEyeError::NonFinitePoints { n_non_finite: bad.len(), first_point: first });
    }
    // The sample grid is profiles x pixels: a scanner's 1e6 x 1e5 is far beyond any real one.
    if let Some(i) = (0..n).find(|&i| !(0..1_000_000).contains(&cloud.profile[i]) || !(0..100_000).contains(&cloud.index[i])) {
        return Err(HandEyeError::SampleIndex { point: i, profile: cloud.profile[i], index: cloud.index[i] });
    }
    for (field, value) in [("depth_noise_mm", noise.depth_noise_mm), ("lateral_jitter_mm", noise.lateral_jitter_mm)] {
        if !(value.is_finite() && value >= 0.0) || (field == "depth_noise_mm" && value <= 0.0) {
            return Err(HandEyeError::InvalidNoise { field: field.to_string(), value });
        }
    }
    Ok(())
}

/// Find the drilled holes in a reconstructed marker scan (module docs). `cloud`: points in S0
/// (mm) with their (profile, pixel) provenance, and the laser rays for `entry_labels`;
/// `params`: the `[handeye]` parameters; `noise`: the scan's depth noise and lateral jitter
/// (mm), measured from the scan or given. Refuses ([`HandEyeError`]) arrays of unequal length,
/// non-finite points, negative sample indices, fewer than [`MIN_CLOUD_POINTS`] points, a noise
/// that is not a positive finite number, and a scan whose sample spacing or cylinder cannot be
/// measured.
pub fn detect_holes(cloud: &HoleCloud<'_>, params: &HandEyeParams, noise: &ScanNoise) -> Result<HoleDetection, HandEyeError> {
    check_cloud(cloud, noise)?;
    let p = params;
    let (sig_z, sig_lat) = (noise.depth_noise_mm, noise.lateral_jitter_mm);
    let depth_thr = (p.depth_sigma * sig_z).max(p.hole_depth_threshold_mm);
    let surface_tol = (p.surface_sigma * sig_z).max(p.surface_tol_mm);
    let mislabel_tol = MISLABEL_TOL_MM.max(4.0 * sig_lat);
    let pts = cloud.points;
    let n = pts.len();
    let sub: Vec<[f64; 3]> = pts.iter().step_by((n / CYLINDER_POINTS).max(1)).copied().collect();
    let cyl = fits::fit_cylinder(&sub, 30);
    let (c0, u, r) = (cyl.point, cyl.axis, cyl.radius);
    if !(r.is_finite() && r > 0.0 && c0.iter().chain(u.iter()).all(|v| v.is_finite())) {
        return Err(HandEyeError::CylinderFit { radius_mm: r, axis: [u[0], u[1], u[2]] });
    }
    let rf = fits::cylinder_frame(&u);
    let local: Vec<[f64; 3]> = pts
        .par_iter()
        .map(|q| {
            let d = [q[0] - c0[0], q[1] - c0[1], q[2] - c0[2]];
            let col = |j: usize| d[0] * rf[(0, j)] + d[1] * rf[(1, j)] + d[2] * rf[(2, j)];
            [col(0), col(1), col(2)]
        })
        .collect();
    let s: Vec<f64> = local.iter().map(|l| l[0]).collect();
    let phi: Vec<f64> = local.iter().map(|l| l[2].atan2(l[1])).collect();
    let rho: Vec<f64> = local.iter().map(|l| l[1].hypot(l[2])).collect();
    let h: Vec<f64> = rho.iter().map(|v| v - r).collect();
    let deep: Vec<bool> = h.iter().map(|&v| v < -depth_thr).collect();
    // A ray that reached a hole floor travelled through air, so it entered the hole inside the
    // rim: where it crosses the fitted cylinder is an "inside" label at the surface level.
    let entry = match (cloud.rays, p.entry_labels) {
        (Some(rays), true) => Some(
            (0..n)
                .into_par_iter()
                .map(|i| {
                    if !deep[i] {
                        return [f64::NAN; 2];
                    }
                    let dv = Vector3::from(rays[i]);
                    let ld = rf.transpose() * dv;
                    let lp = local[i];
                    let a = ld[1] * ld[1] + ld[2] * ld[2];
                    let b = 2.0 * (lp[1] * ld[1] + lp[2] * ld[2]);
                    let c = lp[1] * lp[1] + lp[2] * lp[2] - r * r;
                    let disc = b * b - 4.0 * a * c;
                    if !(a > 1e-12 && disc >= 0.0 && c < 0.0) {
                        return [f64::NAN; 2];
                    }
                    let t = (-b + disc.sqrt()) / (2.0 * a);
                    [lp[0] + t * ld[0], (lp[2] + t * ld[2]).atan2(lp[1] + t * ld[1])]
                })
                .collect(),
        ),
        _ => None,
    };
    let grid = SampleGrid::new(cloud.profile, cloud.index);
    let spacing = sample_spacing(&s, &phi, r, &grid);
    let area = spacing[0] * spacing[1];
    if !(area.is_finite() && area > 0.0) {
        return Err(HandEyeError::SampleSpacing { spacing_mm: spacing });
    }
    let min_points = p.min_hole_points.max((p.min_hole_area_mm2 / area).ceil() as usize);
    let thresholds = HoleThresholds {
        depth_noise_mm: sig_z,
        lateral_jitter_mm: sig_lat,
        depth_threshold_mm: depth_thr,
        surface_tol_mm: surface_tol,
        mislabel_tol_mm: mislabel_tol,
        min_cavity_points: min_points,
        sample_spacing_mm: spacing,
    };
    let cylinder = CylinderFit { point: [c0[0], c0[1], c0[2]], axis: [u[0], u[1], u[2]], radius_mm: r };
    let (prof, pix) = (cloud.profile, cloud.index);
    let cell = |i: usize| prof[i] as usize * grid.cols + pix[i] as usize;
    let mut deep_grid = vec![false; grid.rows * grid.cols];
    for i in (0..n).filter(|&i| deep[i]) {
        deep_grid[cell(i)] = true;
    }
    let count1 = neighbour_count(&deep_grid, grid.rows, grid.cols, 1);
    let count2 = neighbour_count(&deep_grid, grid.rows, grid.cols, 2);
    drop(deep_grid);
    let idx: Vec<usize> = (0..n).filter(|&i| deep[i] && count1[cell(i)] >= 3).collect();
    let deep_near: Vec<bool> = (0..n).map(|i| count2[cell(i)] > 0).collect();
    drop((count1, count2));
    if idx.len() < min_points {
        return Ok(HoleDetection { holes: Vec::new(), cylinder, thresholds });
    }
    // Cluster on the unwrapped surface; the seam at phi = +-pi is handled by clustering twice
    // with the seam moved and keeping the partition that splits less.
    let mut labels: Vec<usize> = Vec::new();
    for shift in [0.0, std::f64::consts::PI] {
        let cells: Vec<(i64, i64)> = idx
            .iter()
            .map(|&i| {
                let ph = wrap(phi[i] + shift);
                ((s[i] / p.cluster_cell_mm).floor() as i64, (ph * r / p.cluster_cell_mm).floor() as i64)
            })
            .collect();
        let l = clusters(&cells);
        let (lm, bm) = (l.iter().max().copied().unwrap_or(0), labels.iter().max().copied().unwrap_or(0));
        if labels.is_empty() || lm < bm {
            labels = l;
        }
    }
    let n_labels = labels.iter().max().map_or(0, |m| m + 1);
    let mut members_of: Vec<Vec<usize>> = vec![Vec::new(); n_labels];
    for (k, &lab) in labels.iter().enumerate() {
        members_of[lab].push(idx[k]);
    }
    let (s_lo, s_hi) = (quantile(&s, 0.001), quantile(&s, 0.999));
    let uw = Unwrapped { s, phi, rho, h, entry, prof, pix, grid, radius: r, surface_tol };
    let mut cavity_of = vec![u32::MAX; n];
    for (lab, m) in members_of.iter().enumerate() {
        for &i in m {
            cavity_of[i] = lab as u32;
        }
    }
    let candidates: Vec<Candidate> = members_of
        .par_iter()
        .enumerate()
        .filter(|(_, m)| m.len() >= min_points)
        .map(|(lab, members)| cavity(&uw, lab as u32, members, &cavity_of, &deep_near, depth_thr, (s_lo, s_hi), p))
        .collect();
    drop(cavity_of);
    let holes = refine(&uw, candidates, c0, &rf, mislabel_tol, p)?;
    Ok(HoleDetection { holes, cylinder, thresholds })
}

/// Stage 1 for one cavity: its window, rim crossings, rough circle and first labels.
#[allow(clippy::too_many_arguments)]
fn cavity(
    uw: &Unwrapped<'_>,
    lab: u32,
    members: &[usize],
    cavity_of: &[u32],
    deep_near: &[bool],
    depth_thr: f64,
    (s_lo, s_hi): (f64, f64),
    p: &HandEyeParams,
) -> Candidate {
    let (s, phi, rho, h, r) = (&uw.s, &uw.phi, &uw.rho, &uw.h, uw.radius);
    let sins: Vec<f64> = members.iter().map(|&i| phi[i].sin()).collect();
    let coss: Vec<f64> = members.iter().map(|&i| phi[i].cos()).collect();
    let phc = mean(&sins).atan2(mean(&coss));
    let sm: Vec<f64> = members.iter().map(|&i| s[i]).collect();
    let sc = mean(&sm);
    let floor = median(&members.iter().map(|&i| h[i]).collect::<Vec<_>>());
    let level = 0.5 * floor;
    // The samples within 8 mm of the cavity, on the near side of the part, in point order.
    let j: Vec<usize> = (0..s.len())
        .filter(|&i| {
            let si = s[i];
            if !(si > sc - 8.0 && si < sc + 8.0 && (si - sc).abs() < 8.0) {
                return false;
            }
            let d = wrap(phi[i] - phc);
            d.abs() * r < 8.0 && d.cos() > 0.0
        })
        .collect();
    // Coordinates across the hole axis: (s, rho sin(dphi)), rho each point's own radius, so floor
    // points are not pushed outward by R / (R - depth).
    let y_of = |i: usize| rho[i] * wrap(phi[i] - phc).sin();
    let in_window: std::collections::HashSet<usize> = j.iter().copied().chain(members.iter().copied()).collect();
    let ctx = RimContext {
        grid: &uw.grid,
        prof: uw.prof,
        pix: uw.pix,
        h,
        s,
        y: |i: usize| if in_window.contains(&i) { y_of(i) } else { 0.0 },
        cavity: |i: usize| cavity_of[i] == lab,
        depth_thr,
        surface_tol: uw.surface_tol,
        level,
    };
    let cand: Vec<usize> = j.iter().copied().filter(|&i| h[i].abs() < uw.surface_tol && deep_near[i]).collect();
    let mut rim: Vec<[f64; 2]> = rim_crossings(&cand, &ctx).into_iter().map(|q| [round9(q[0]), round9(q[1])]).collect();
    rim.sort_by(|a, b| a[0].total_cmp(&b[0]).then(a[1].total_cmp(&b[1])));
    rim.dedup();
    let nominal = p.hole_diameter_mm.map_or(NOMINAL_RADIUS_MM, |d| d / 2.0);
    let centroid = [sc, mean(&members.iter().map(|&i| y_of(i)).collect::<Vec<_>>())];
    let (mut cc, mut rr) = (centroid, nominal);
    let mut rms = None;
    let mut rim_fit = format!(
        "not fitted: {} rim crossings (< {}); the cavity's centroid seeds the labels",
        rim.len(),
        p.min_rim_points
    );
    if rim.len() >= p.min_rim_points {
        let (cc_fit, rr_fit, res) = fits::circle_fit(&rim);
        let abs: Vec<f64> = res.iter().map(|v| v.abs()).collect();
        let cut = 3.0 * (median(&abs) * 1.4826).max(0.05);
        let sq: Vec<f64> = res.iter().filter(|v| v.abs() < cut).map(|v| v * v).collect();
        let v = mean(&sq).sqrt();
        rms = v.is_finite().then_some(v);
        rim_fit = format!(
            "not used: the rim circle is off the cavity's centroid by more than {} mm; the centroid seeds the labels",
            py_float(ROUGH_CENTRE_TOL_MM)
        );
        let off = ((cc_fit[0] - centroid[0]).powi(2) + (cc_fit[1] - centroid[1]).powi(2)).sqrt();
        if cc_fit.iter().all(|v| v.is_finite()) && off <= ROUGH_CENTRE_TOL_MM {
            (cc, rr) = (cc_fit, rr_fit);
            rim_fit = "used".to_string();
        }
    }
    if !(0.3 < rr && rr < 8.0) {
        rr = nominal;
    }
    let ys: Vec<f64> = j.iter().map(|&i| y_of(i)).collect();
    let window = Window {
        s: j.iter().map(|&i| s[i]).collect(),
        h: j.iter().map(|&i| h[i]).collect(),
        lat: j.iter().zip(&ys).map(|(&i, &y)| [s[i], y]).collect(),
        lat_in: j
            .iter()
            .zip(&ys)
            .map(|(&i, &y)| if p.hole_walls == HoleWalls::Radial { [s[i], r * wrap(phi[i] - phc).sin()] } else { [s[i], y] })
            .collect(),
        prof: j.iter().map(|&i| uw.prof[i]).collect(),
        pix: j.iter().map(|&i| uw.pix[i]).collect(),
        y: ys,
        j,
    };
    let labels = uw.labels(&window, phc, floor, cc, rr, p);
    let s_min = sm.iter().copied().fold(f64::INFINITY, f64::min);
    let s_max = sm.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let rejection = (s_min < s_lo + 1.0 || s_max > s_hi - 1.0).then_some(HoleRejection::TouchesScanEnd);
    let hole = Hole {
        axial_mm: cc[0],
        arc_mm: phc * r,
        n_rim: rim.len(),
        n_points: members.len(),
        status: if rejection.is_some() { HoleStatus::Rejected } else { HoleStatus::Ok },
        reason: rejection.as_ref().map(|e| e.to_string()).unwrap_or_default(),
        rejection,
        rim_fit,
        rim_rms_mm: rms,
        n_entry_labels: labels.n_entry,
        n_shadow_labels: p.shadow_labels.then_some(labels.n_shadow),
        centre_S0: None,
        radius_mm: None,
        centre_std_mm: None,
        centre_cov_S0: None,
        crossing_centre_shift_mm: None,
        coverage_deg: None,
        mislabelled_fraction: None,
    };
    Candidate { hole, window, phc, floor, rough_centre: cc, rough_radius: rr, labels }
}

/// Stage 2: the common rim radius by maximum evidence, then each accepted cavity's posterior
/// centre, covariance and acceptance tests.
fn refine(
    uw: &Unwrapped<'_>,
    mut cands: Vec<Candidate>,
    c0: Vector3<f64>,
    rf: &Matrix3<f64>,
    mislabel_tol: f64,
    p: &HandEyeParams,
) -> Result<Vec<Hole>, HandEyeError> {
    let fast = p.fast_paths;
    let (coarse_n, fine_n) = if fast { (COARSE_LABELS_FAST, FINE_LABELS_FAST) } else { (COARSE_LABELS, FINE_LABELS) };
    let ok: Vec<usize> = (0..cands.len()).filter(|&k| cands[k].hole.status == HoleStatus::Ok).collect();
    if ok.is_empty() {
        return Ok(cands.into_iter().map(|c| c.hole).collect());
    }
    let radii: Vec<f64> = match p.hole_diameter_mm {
        Some(d) => vec![d / 2.0],
        None => (0..((4.0 - 1.5) / 0.05_f64).ceil() as usize).map(|k| 1.5 + k as f64 * 0.05).collect(),
    };
    let coarse: Vec<(Points2, Points2)> =
        ok.iter().map(|&k| (thin(&cands[k].labels.inside, coarse_n), thin(&cands[k].labels.outside, coarse_n))).collect();
    let mut cache: Vec<Option<f64>> = vec![None; radii.len()];
    let mut evidence = |k: usize| -> Result<f64, HandEyeError> {
        if let Some(v) = cache[k] {
            return Ok(v);
        }
        let per: Vec<f64> = ok
            .par_iter()
            .zip(&coarse)
            .map(|(&c, (ins, outs))| posterior::radius_evidence(ins, outs, radii[k], cands[c].rough_centre, fast))
            .collect::<Result<_, _>>()?;
        let mut total = 0.0;
        for v in per {
            total += v;
        }
        cache[k] = Some(total);
        Ok(total)
    };
    // The evidence is unimodal in the radius: every 5th radius, then a climb on the 0.05 mm grid.
    let mut k = 0;
    if radii.len() > 1 {
        let mut best = f64::NEG_INFINITY;
        for j in (0..radii.len()).step_by(5) {
            let e = evidence(j)?;
            if e > best {
                (best, k) = (e, j);
            }
        }
    }
    loop {
        let ek = evidence(k)?;
        let mut up: Option<(usize, f64)> = None;
        for j in [k.wrapping_sub(1), k + 1] {
            if j < radii.len() {
                let e = evidence(j)?;
                if e > ek && up.is_none_or(|(_, b)| e > b) {
                    up = Some((j, e));
                }
            }
        }
        match up {
            Some((j, _)) => k = j,
            None => break,
        }
    }
    let mut r_hole = radii[k];
    if p.hole_diameter_mm.is_none() && 0 < k && k < radii.len() - 1 {
        let (a, b, c) = (evidence(k - 1)?, evidence(k)?, evidence(k + 1)?);
        let den = a - 2.0 * b + c;
        if den < 0.0 {
            r_hole += 0.05 * 0.5 * (a - c) / den;
        }
    }
    let ok_set: Vec<bool> = (0..cands.len()).map(|k| ok.contains(&k)).collect();
    cands
        .par_iter_mut()
        .zip(ok_set)
        .filter(|(_, is_ok)| *is_ok)
        .try_for_each(|(c, _)| posterior_centre(uw, c, r_hole, coarse_n, fine_n, c0, rf, mislabel_tol, p))?;
    Ok(cands.into_iter().map(|c| c.hole).collect())
}

/// One accepted cavity's posterior centre (relabelling about it when the rough circle was off),
/// its S0 centre and covariance, coverage and acceptance tests.
#[allow(clippy::too_many_arguments)]
fn posterior_centre(
    uw: &Unwrapped<'_>,
    c: &mut Candidate,
    r_hole: f64,
    coarse_n: usize,
    fine_n: usize,
    c0: Vector3<f64>,
    rf: &Matrix3<f64>,
    mislabel_tol: f64,
    p: &HandEyeParams,
) -> Result<(), HandEyeError> {
    let fast = p.fast_paths;
    let r = uw.radius;
    let dist2 = |a: [f64; 2], b: [f64; 2]| ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt();
    let wide = |l: &Labels, guess: [f64; 2]| posterior::wide(&thin(&l.inside, coarse_n), &thin(&l.outside, coarse_n), r_hole, guess, fast);
    let mut post = wide(&c.labels, c.rough_centre)?;
    // Labels taken about a rough circle that is off are one-sided: take them again about the
    // posterior centre and the common radius.
    let mut moved = dist2(post.mean, c.rough_centre) > 0.1 || (c.rough_radius - r_hole).abs() > 0.1;
    for _ in 0..3 {
        if !moved {
            break;
        }
        let centre_labels = post.mean;
        c.labels = uw.labels(&c.window, c.phc, c.floor, post.mean, r_hole, p);
        c.hole.n_entry_labels = c.labels.n_entry;
        if p.shadow_labels {
            c.hole.n_shadow_labels = Some(c.labels.n_shadow);
        }
        post = wide(&c.labels, post.mean)?;
        moved = dist2(post.mean, centre_labels) > 0.05;
    }
    let (fine_in, fine_out) = (thin(&c.labels.inside, fine_n), thin(&c.labels.outside, fine_n));
    post = posterior::fine(&fine_in, &fine_out, r_hole, post.mean, 0.3, 0.015, fast)?;
    post = posterior::fine(&fine_in, &fine_out, r_hole, post.mean, 0.12, 0.004, fast)?;
    let mean = post.mean;
    let cov = Matrix2::new(post.cov[0][0], post.cov[0][1], post.cov[1][0], post.cov[1][1]);
    let phi_c = c.phc + (mean[1] / r).clamp(-1.0, 1.0).asin();
    let centre_local = Vector3::new(mean[0], r * phi_c.cos(), r * phi_c.sin());
    let std = cov.trace().max(0.0).sqrt();
    // Covariance in S0: the posterior's (s, y) mapped by d(centre)/d(s, y); along the surface
    // normal the centre is the fitted cylinder's, shared by every hole (RADIAL_STD_MM).
    let col1 = rf * Vector3::new(0.0, -phi_c.sin(), phi_c.cos()) / (phi_c - c.phc).cos();
    let jac = SMatrix::<f64, 3, 2>::from_columns(&[rf.column(0).into_owned(), col1]);
    let n_out = rf * Vector3::new(0.0, phi_c.cos(), phi_c.sin());
    let cov3 = jac * cov * jac.transpose() + n_out * n_out.transpose() * RADIAL_STD_MM.powi(2);
    let centre = c0 + rf * centre_local;
    let h = &mut c.hole;
    h.centre_S0 = Some([centre[0], centre[1], centre[2]]);
    h.axial_mm = mean[0];
    h.arc_mm = phi_c * r;
    h.radius_mm = Some(r_hole);
    h.centre_std_mm = Some(std);
    h.centre_cov_S0 = Some(std::array::from_fn(|i| std::array::from_fn(|j| cov3[(i, j)])));
    h.crossing_centre_shift_mm = Some(dist2(mean, c.rough_centre));
    let (ins, outs) = (&c.labels.inside, &c.labels.outside);
    let mut ang: Vec<f64> = outs
        .iter()
        .map(|q| Vector2::new(q[0] - mean[0], q[1] - mean[1]))
        .filter(|d| (d.norm() - r_hole).abs() < 0.8)
        .map(|d| d[1].atan2(d[0]).to_degrees())
        .collect();
    ang.sort_by(f64::total_cmp);
    let coverage = if ang.len() > 1 {
        let wrap_gap = ang[0] + 360.0 - ang[ang.len() - 1];
        let max_gap = ang.windows(2).map(|w| w[1] - w[0]).fold(wrap_gap, f64::max);
        360.0 - max_gap
    } else {
        0.0
    };
    h.coverage_deg = Some(coverage);
    let rejection = if ins.len() < 4 || outs.len() < 8 {
        Some(HoleRejection::Occluded { n_inside: ins.len(), n_outside: outs.len() })
    } else if coverage < p.min_rim_coverage_deg {
        Some(HoleRejection::Coverage { coverage_deg: coverage, min_deg: p.min_rim_coverage_deg })
    } else if std > p.max_centre_std_mm {
        Some(HoleRejection::IllConstrained { std_mm: std, max_mm: p.max_centre_std_mm })
    } else {
        let bad_in = ins.iter().filter(|q| dist2(**q, mean) > r_hole + mislabel_tol).count();
        let bad_out = outs.iter().filter(|q| dist2(**q, mean) < r_hole - mislabel_tol).count();
        let frac = (bad_in + bad_out) as f64 / (ins.len() + outs.len()).max(1) as f64;
        h.mislabelled_fraction = Some(frac);
        (frac > p.max_mislabelled_fraction).then_some(HoleRejection::Spiky { fraction: frac, max_fraction: p.max_mislabelled_fraction })
    };
    if let Some(e) = rejection {
        h.status = HoleStatus::Rejected;
        h.reason = e.to_string();
        h.rejection = Some(e);
    }
    Ok(())
}
