//! # The calibration stage: eccentric misalignment (O.1), laser tilt and scanner poses (O.2)
//!
//! From scans of the standard cylinder (one cross-section scan with one or more stations, plus
//! any number of scans of other mounts, e.g. longitudinal), [`calibrate`] estimates the rotation
//! axis `T_table_stage`, the standard's mounting `T_stage_part0`, every mount's
//! `T_table_laser`, and the paper's figures `alpha_rc` (tilt of the standard's centre line
//! against the axis) and `d_rc` (their skew-line distance), each with a standard deviation.
//! The result serialises to the `calibration.json` the CLI writes (docs/calibration.md,
//! section 5). Frames per CONVENTIONS: laser L (plane y_L = 0), table T, stage S (+x_S on the
//! true axis), part P (`p_S = Rx(theta) T_S_P0 p_P`); lengths mm, angles rad (`*_deg` deg).
//!
//! ## Steps
//! 1. `profiles`: a robust geometric circle per profile; every station of the cross-section
//!    must have enough fitted profiles over at least `min_revolution` of rotation.
//! 2. [`paper`]: the paper's method with its equations corrected: the ellipse E_i of each
//!    station's centres, constrained ellipses E_s near its ends A and B (semi-minor = radius,
//!    `beta = asin(r / a)`), Eqs. (1)-(10) for `x_A`, `x_ra`; and the stations' combination
//!    `e(s) = c0 + w s` of the centres' model `c(theta) = a + Rx(theta) e`.
//! 3. `cross_section`: the joint estimator (`crate::cylinder`) over every valid point,
//!    initialised from the centres' model, coarse to fine (`joint`), with a Gaussian prior of
//!    the mount's tolerance on the laser tilt that is widened when the data alone put the tilt
//!    outside it. **Gauge**: a cylinder cannot tell the table from the scanner, so station 0
//!    keeps its nominal `T_table_laser`; `T_table_stage` is the estimated axis seen from it
//!    (origin where it crosses x_T = 0, y_S = unit(z_T x x_S)); `T_stage_part0` puts the part
//!    origin on the centre line in x_S = 0 with the smallest rotation from x_S.
//! 4. `other_mount`: every other mount's pose against the calibrated cylinder (axial position
//!    and roll with priors), the cylinder's covariance added through refit sensitivities.
//! 5. `propagate`: every figure's std is first-order propagation of the joint fit's
//!    covariance (the robust sandwich `H^-1 B H^-1`, `crate::cylinder`) by central differences; the radius adds the
//!    second-order term of the tilt, `R s^2 sqrt(2)`.
//! 6. [`compensation`]: systematic radial deviation (RMS of per-profile medians) of each scan in
//!    the part frame with the nominal and the calibrated chain.
//!
//! Every fit must leave a robust residual scale of at most `max_residual_to_noise` times the
//! scan's measured depth noise (never below `residual_floor_mm`); refusals are
//! [`CalibrateError`] variants carrying the values at fault.

#![allow(non_snake_case)]

mod axial;
pub mod compensation;
mod cross_section;
pub mod error;
mod joint;
mod other_mount;
pub mod paper;
mod profiles;
mod propagate;
mod util;

use nalgebra::Matrix4;
use serde::{Deserialize, Serialize};

pub use axial::{AxialPosition, DatumRecord};
pub use compensation::{compensation_summary, DeviationSummary};
pub use error::CalibrateError;
pub use paper::{paper_equation_residual, solve_paper_equations, PaperMethod, PaperSolution};

use crate::conic::Robust;
use crate::error::{Error, Result};
use propagate::{stack_rows, Figures};
use util::rows4;

/// `format` tag of calibration.json.
pub const FORMAT: &str = "cvrepair.calibration";
/// `version` of calibration.json.
pub const VERSION: u32 = 1;

/// Parameters of the stage: the `[calibration]` section of `cvrepair config --dump` (lengths
/// mm, angles deg where the name says so). Defaults equal `cvrepair_rs.calibrate.CalibrationParams`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CalibrateParams {
    /// Estimate the cylinder radius (false: hold it at the nominal radius).
    pub fit_radius: bool,
    /// Largest |fitted - nominal| radius accepted, mm.
    pub radius_tolerance_mm: f64,
    /// Refuse when alpha_rc is not observable (one station).
    pub require_alpha_rc: bool,
    /// Robust weight of the joint fit.
    pub robust: Robust,
    /// Robust weight of the per-profile fits.
    pub profile_robust: Robust,
    /// Profiles with fewer valid points are skipped.
    pub min_points_per_profile: usize,
    /// Fewest usable profiles per station.
    pub min_profiles_per_station: usize,
    /// Fewest revolutions per station.
    pub min_revolution: f64,
    /// Robust residual scale above which the surface is not a cylinder, mm.
    pub max_residual_mm: f64,
    /// Largest ratio of a fit's robust residual scale to the scan's measured depth noise.
    pub max_residual_to_noise: f64,
    /// The residual check's tolerance is never below this, mm.
    pub residual_floor_mm: f64,
    /// Joint Levenberg-Marquardt iterations.
    pub max_iter: usize,
    /// Prior std of the cross-section laser's tilt about nominal, deg (0 = none).
    pub tilt_prior_deg: f64,
    /// Tolerance of the standard's tilt against the axis, deg (one station only).
    pub standard_tilt_prior_deg: f64,
    /// Prior std of a non-cross-section scanner's roll about the axis, deg.
    pub roll_prior_deg: f64,
    /// Prior std of a non-cross-section mount's position along the axis, mm (0 = held).
    pub axial_prior_mm: f64,
    /// Tolerance of the cross-section mount's rotation about the stage axis, deg.
    pub gauge_roll_deg: f64,
}

impl Default for CalibrateParams {
    fn default() -> Self {
        Self {
            fit_radius: true,
            radius_tolerance_mm: 1.0,
            require_alpha_rc: false,
            robust: Robust::Huber,
            profile_robust: Robust::Tukey,
            min_points_per_profile: 8,
            min_profiles_per_station: 20,
            min_revolution: 0.25,
            max_residual_mm: 0.5,
            max_residual_to_noise: 1.5,
            residual_floor_mm: 0.002,
            max_iter: 30,
            tilt_prior_deg: 0.5,
            standard_tilt_prior_deg: 0.2,
            roll_prior_deg: 0.5,
            axial_prior_mm: 1.0,
            gauge_roll_deg: 0.5,
        }
    }
}

impl CalibrateParams {
    /// Check the ranges the Python model enforces; an `Input` error names the field.
    pub fn validate(&self) -> Result<()> {
        let checks: [(&str, f64, bool); 13] = [
            ("radius_tolerance_mm", self.radius_tolerance_mm, self.radius_tolerance_mm > 0.0),
            ("min_points_per_profile", self.min_points_per_profile as f64, self.min_points_per_profile >= 5),
            ("min_profiles_per_station", self.min_profiles_per_station as f64, self.min_profiles_per_station >= 4),
            ("min_revolution", self.min_revolution, self.min_revolution > 0.0 && self.min_revolution <= 1.0),
            ("max_residual_mm", self.max_residual_mm, self.max_residual_mm > 0.0),
            ("max_residual_to_noise", self.max_residual_to_noise, self.max_residual_to_noise > 1.0),
            ("residual_floor_mm", self.residual_floor_mm, self.residual_floor_mm >= 0.0),
            ("max_iter", self.max_iter as f64, (1..=500).contains(&self.max_iter)),
            ("tilt_prior_deg", self.tilt_prior_deg, self.tilt_prior_deg >= 0.0),
            ("standard_tilt_prior_deg", self.standard_tilt_prior_deg, self.standard_tilt_prior_deg > 0.0),
            ("roll_prior_deg", self.roll_prior_deg, self.roll_prior_deg > 0.0),
            ("axial_prior_mm", self.axial_prior_mm, self.axial_prior_mm >= 0.0),
            ("gauge_roll_deg", self.gauge_roll_deg, self.gauge_roll_deg >= 0.0),
        ];
        for (name, v, ok) in checks {
            if !(ok && v.is_finite()) {
                return Err(Error::input(format!("calibration parameters: {name} = {v} is out of its range (docs/calibration.md)")));
            }
        }
        Ok(())
    }
}

/// What the stage needs to know about an archive besides its profiles.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ScanMeta {
    /// How messages name the archive (its path).
    pub label: String,
    /// The archive path recorded in calibration.json ("" for none).
    pub archive: String,
    /// `cross_section`, `longitudinal`, ...
    pub kind: String,
    /// The scanner mount (`/scanner` attribute `mount`).
    pub mount: String,
    /// `/part` name.
    pub part_name: String,
    /// `/part` CAD file.
    pub cad: String,
    /// The scan's measured depth noise, mm (None: could not be measured).
    pub depth_noise_mm: Option<f64>,
    /// Why the noise could not be measured.
    pub noise_error: Option<String>,
    /// The mount's noise record, copied verbatim into calibration.json (`mounts[*].noise`).
    pub noise: serde_json::Value,
    /// The standard's CAD file beside the archive, when there is one ("" for none).
    pub cad_path: String,
    /// Its outer radius about x_P (largest vertex distance), mm, checked against the nominal.
    pub cad_radius_mm: Option<f64>,
    /// The standard's outer meridian from its CAD (x_P increasing, radius; mm), for a
    /// non-cross-section mount: its sloped segments are the axial datum that measures the mount's
    /// position along the axis (None: held by `axial_prior_mm`).
    pub standard_meridian: Option<crate::axial_datum::Meridian>,
    /// The scanner's point pitch along its line, mm (`/scanner` attribute `x_pitch_mm`; None: 1).
    pub x_pitch_mm: Option<f64>,
}

/// One archive's profiles: (M, P) row-major grids of x_L, z_L (mm, NaN = invalid), each
/// profile's stage angle (rad) and station, the nominal poses and the metadata.
#[derive(Debug, Clone)]
pub struct ScanInput<'a> {
    /// x_L, M*P values.
    pub x: &'a [f32],
    /// z_L, M*P values.
    pub z: &'a [f32],
    /// Profiles M.
    pub profiles: usize,
    /// Points per profile P.
    pub points_per_profile: usize,
    /// Stage angle per profile, rad.
    pub theta: &'a [f64],
    /// Station per profile (0..K).
    pub station: &'a [i32],
    /// Nominal `T_table_laser` per station (K).
    pub t_table_laser_nominal: Vec<Matrix4<f64>>,
    /// Nominal `T_stage_part0`.
    pub t_stage_part0_nominal: Matrix4<f64>,
    /// Metadata.
    pub meta: ScanMeta,
}

/// A scan converted once for the fits (f64 grids, usize stations).
pub(crate) struct Grid<'a> {
    pub label: String,
    pub x: Vec<f64>,
    pub z: Vec<f64>,
    pub x32: &'a [f32],
    pub z32: &'a [f32],
    pub m: usize,
    pub p: usize,
    pub theta: Vec<f64>,
    pub station: Vec<usize>,
    pub poses_nominal: Vec<Matrix4<f64>>,
}

impl<'a> Grid<'a> {
    fn new(s: &ScanInput<'a>) -> Result<Self> {
        let label = s.meta.label.clone();
        crate::frames::ProfileGrid::new(s.x, s.z, s.profiles, s.points_per_profile, s.theta, s.station)
            .map_err(|e| Error::input(format!("{label}: {e}")))?;
        let k = s.t_table_laser_nominal.len();
        if k == 0 {
            return Err(Error::input(format!("{label}: no nominal T_table_laser given; expected one per station")));
        }
        if let Some(i) = s.station.iter().position(|&st| st < 0 || st as usize >= k) {
            return Err(Error::input(format!(
                "{label}: station[{i}] = {}; expected an index into the {k} nominal scanner poses",
                s.station[i]
            )));
        }
        for (i, t) in s.t_table_laser_nominal.iter().enumerate() {
            crate::frames::validate_rigid(t, &format!("{label}: T_table_laser_nominal[{i}]"))?;
        }
        crate::frames::validate_rigid(&s.t_stage_part0_nominal, &format!("{label}: T_stage_part0_nominal"))?;
        Ok(Grid {
            label,
            x: s.x.iter().map(|&v| v as f64).collect(),
            z: s.z.iter().map(|&v| v as f64).collect(),
            x32: s.x,
            z32: s.z,
            m: s.profiles,
            p: s.points_per_profile,
            theta: s.theta.to_vec(),
            station: s.station.iter().map(|&v| v as usize).collect(),
            poses_nominal: s.t_table_laser_nominal.clone(),
        })
    }

    /// Valid (finite x and z) points of profile i.
    pub(crate) fn row_valid(&self, i: usize) -> usize {
        (i * self.p..(i + 1) * self.p).filter(|&j| self.x[j].is_finite() && self.z[j].is_finite()).count()
    }

    /// Valid points of the whole scan.
    pub(crate) fn n_valid(&self) -> usize {
        (0..self.m).map(|i| self.row_valid(i)).sum()
    }
}

/// Held and free pose DOFs of a mount, in words.
pub(crate) fn mount_dofs(free_rot: &[bool; 3], free_tr: &[[bool; 3]]) -> (Vec<String>, Vec<String>) {
    let names_r = [
        "rotation about x_S (roll about the axis; same as an encoder phase)",
        "rotation about y_S",
        "rotation about z_S",
    ];
    let names_t = ["translation along x_S (along the axis)", "translation along y_S", "translation along z_S"];
    let (mut held, mut free) = (Vec::new(), Vec::new());
    for (n, &f) in names_r.iter().zip(free_rot) {
        if f { free.push(n.to_string()) } else { held.push(n.to_string()) }
    }
    for (k, tr) in free_tr.iter().enumerate() {
        for (n, &f) in names_t.iter().zip(tr) {
            let s = format!("station {k}: {n}");
            if f { free.push(s) } else { held.push(s) }
        }
    }
    (held, free)
}

/// A JSON object whose keys keep their insertion order.
#[derive(Debug, Clone)]
pub struct Ordered<T>(pub Vec<(String, T)>);

impl<T: Serialize> Serialize for Ordered<T> {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        use serde::ser::SerializeMap;
        let mut m = s.serialize_map(Some(self.0.len()))?;
        for (k, v) in &self.0 {
            m.serialize_entry(k, v)?;
        }
        m.end()
    }
}

impl<T> Ordered<T> {
    /// The value under `key`.
    pub fn get(&self, key: &str) -> Option<&T> {
        self.0.iter().find(|(k, _)| k == key).map(|(_, v)| v)
    }
}

/// The rotation axis in a mount's laser frame (station 0), mm and unit vector.
#[derive(Debug, Clone, Serialize)]
pub struct AxisInLaser {
    /// A point of the axis.
    pub point: Vec<f64>,
    /// Its unit direction.
    pub direction: Vec<f64>,
    /// Std of the point.
    pub point_std: Vec<f64>,
    /// Std of the direction.
    pub direction_std: Vec<f64>,
    /// Which point.
    pub note: String,
}

/// The axis projected into a non-cross-section laser plane.
#[derive(Debug, Clone, Serialize)]
pub struct AxisTrace {
    /// Direction from +x_L toward +z_L, deg.
    pub angle_deg: f64,
    /// Its std.
    pub angle_deg_std: f64,
    /// z_L at x_L = 0, mm.
    pub height_mm: f64,
    /// Its std.
    pub height_mm_std: f64,
    /// Offset along y_L, mm.
    pub normal_offset_mm: f64,
    /// Its std.
    pub normal_offset_mm_std: f64,
    /// What it is.
    pub note: String,
}

/// One mount's calibrated pose and fit record.
#[derive(Debug, Clone, Serialize)]
pub struct MountRecord {
    /// Archive path.
    pub archive: String,
    /// Scan kind.
    pub kind: String,
    /// Calibrated poses (K, 4, 4).
    pub T_table_laser: Vec<[[f64; 4]; 4]>,
    /// Element-wise std.
    pub T_table_laser_std: Vec<[[f64; 4]; 4]>,
    /// Nominal poses.
    pub T_table_laser_nominal: Vec<[[f64; 4]; 4]>,
    /// The axis in this laser frame.
    pub rotation_axis_L: AxisInLaser,
    /// The axis's trace (non-cross-section mounts).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub axis_trace: Option<AxisTrace>,
    /// Laser tilt, deg.
    pub laser_tilt_deg: f64,
    /// Its std.
    pub laser_tilt_deg_std: f64,
    /// Held DOFs, in words.
    pub held_dofs: Vec<String>,
    /// Free DOFs, in words.
    pub free_dofs: Vec<String>,
    /// RMS of the inliers' residuals, mm.
    pub residual_rms_mm: f64,
    /// Robust residual scale, mm.
    pub residual_sigma_mm: f64,
    /// Measured depth noise of the scan, mm.
    pub depth_noise_mm: f64,
    /// Valid points.
    pub n_points: usize,
    /// Inliers.
    pub n_inliers: usize,
    /// LM iterations of the final fit.
    pub iterations: usize,
    /// The scan's noise record.
    pub noise: serde_json::Value,
    /// Position along the rotation axis (non-cross-section mounts).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub axial_position: Option<AxialPosition>,
}

/// Per-profile circles of one cross-section station.
#[derive(Debug, Clone, Serialize)]
pub struct StationRecord {
    /// Station index.
    pub station: usize,
    /// Usable profiles.
    pub n_profiles: usize,
    /// All profiles of the station.
    pub n_profiles_total: usize,
    /// Mean profile radius, mm.
    pub radius_mean_mm: f64,
    /// Spread (std) of the profile radii, mm.
    pub radius_spread_mm: f64,
    /// Mean profile RMS, mm.
    pub residual_rms_mean_mm: f64,
    /// Profile rows used.
    pub profile_index: Vec<usize>,
    /// Their stage angles, rad.
    pub theta_rad: Vec<f64>,
    /// Their circle centres (x_L, z_L), mm.
    pub centre_L_mm: Vec<[f64; 2]>,
    /// Their radii, mm.
    pub radius_mm: Vec<f64>,
    /// Std of the radii, mm.
    pub radius_mm_std: Vec<f64>,
    /// Their RMS, mm.
    pub rms_mm: Vec<f64>,
}

/// The standard's cylinder axis against the rotation axis, as the joint estimator measures it
/// (docs/calibration.md): keys at the level of the record that holds them.
#[derive(Debug, Clone, Serialize)]
pub struct AxisFigures {
    /// alpha_rc, the angle between the two axes, deg (None with one station: not observable).
    pub alpha_rc_deg: Option<f64>,
    /// Its std.
    pub alpha_rc_deg_std: Option<f64>,
    /// d_rc, the distance between the two axes, mm (None with one station).
    pub d_rc_mm: Option<f64>,
    /// Its std.
    pub d_rc_mm_std: Option<f64>,
    /// Eccentricity at each station's laser plane, mm.
    pub eccentricity_mm: Vec<f64>,
    /// Its std.
    pub eccentricity_mm_std: Vec<f64>,
}

/// The joint estimator's cylinder figures.
#[derive(Debug, Clone, Serialize)]
pub struct JointRecord {
    /// Radius, mm.
    pub radius_mm: f64,
    /// Its std.
    pub radius_mm_std: f64,
    /// The standard's axis against the rotation axis.
    #[serde(flatten)]
    pub axis: AxisFigures,
    /// Eccentricity at x_S = 0, mm.
    pub eccentricity_at_s0_mm: f64,
    /// Its std.
    pub eccentricity_at_s0_mm_std: f64,
    /// Cross-section laser tilt, deg.
    pub laser_tilt_deg: f64,
    /// Its std.
    pub laser_tilt_deg_std: f64,
    /// RMS of the inliers' residuals, mm.
    pub residual_rms_mm: f64,
    /// Valid points.
    pub n_points: usize,
}

/// Both estimators.
#[derive(Debug, Clone, Serialize)]
pub struct Methods {
    /// The joint estimator (the calibration).
    pub joint: JointRecord,
    /// The paper's method.
    pub paper: PaperMethod,
}

/// Systematic deviation of one scan before and after calibration.
#[derive(Debug, Clone, Serialize)]
pub struct CompensationRecord {
    /// With the nominal chain.
    pub before: DeviationSummary,
    /// With the calibrated chain.
    pub after: DeviationSummary,
    /// 1 - after / before of the systematic RMS.
    pub reduction: f64,
}

/// The calibration (`calibration.json`; docs/calibration.md, section 5).
#[derive(Debug, Clone, Serialize)]
pub struct Calibration {
    /// "cvrepair.calibration".
    pub format: String,
    /// 1.
    pub version: u32,
    /// "mm".
    pub units: String,
    /// UTC time given by the caller.
    pub created: String,
    /// The gauge, in words.
    pub gauge: String,
    /// The rotation axis in the table frame.
    pub T_table_stage: [[f64; 4]; 4],
    /// Element-wise std.
    pub T_table_stage_std: [[f64; 4]; 4],
    /// `/part` name of the standard.
    pub standard_part: String,
    /// Nominal radius given, mm.
    pub radius_nominal_mm: f64,
    /// The standard's mounting.
    pub T_stage_part0: [[f64; 4]; 4],
    /// Element-wise std.
    pub T_stage_part0_std: [[f64; 4]; 4],
    /// Two or more stations.
    pub alpha_rc_observable: bool,
    /// The standard's axis against the rotation axis (the joint estimator's).
    #[serde(flatten)]
    pub axis: AxisFigures,
    /// x_S of each station's laser plane on the axis, mm.
    pub eccentricity_station_x_mm: Vec<f64>,
    /// Eccentricity at x_S = 0, mm.
    pub eccentricity_at_s0_mm: f64,
    /// Its std.
    pub eccentricity_at_s0_mm_std: f64,
    /// Radius, mm.
    pub radius_mm: f64,
    /// Its std.
    pub radius_mm_std: f64,
    /// What is held at a tolerance or widened, and why.
    pub notes: Vec<String>,
    /// Per mount, cross-section first.
    pub mounts: Ordered<MountRecord>,
    /// Per cross-section station.
    pub stations: Vec<StationRecord>,
    /// Both estimators.
    pub methods: Methods,
    /// Per mount.
    pub compensation: Ordered<CompensationRecord>,
}

const GAUGE: &str = "T_table_laser of the cross-section mount's station 0 is held at its nominal value; T_table_stage is the \
rotation axis seen from it (origin where it crosses x_T = 0, y_S = unit(z_T x x_S)). The part's position along and roll \
about its centre line, and the encoder phase, are not observable from a cylinder: T_stage_part0 puts the part origin on \
the centre line in the plane x_S = 0 with the smallest rotation from x_S to the centre line.";

fn finite(what: &str, values: &[f64]) -> Result<()> {
    if values.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(CalibrateError::NonFinite { what: what.to_string() }.into())
    }
}

fn check_figures(mount: &str, vals: &Figures, std: &Figures) -> Result<()> {
    for (k, v) in vals.iter().chain(std.iter()) {
        finite(&format!("{mount}: {k}"), v)?;
    }
    Ok(())
}

/// The scan's measured depth noise (mm), or why the fits of `label` cannot be checked.
fn depth_noise(label: &str, meta: &ScanMeta) -> Result<f64> {
    match meta.depth_noise_mm {
        Some(n) if n.is_finite() => Ok(n),
        _ => Err(CalibrateError::NoiseUnmeasured {
            label: label.to_string(),
            detail: meta.noise_error.clone().unwrap_or_else(|| "no depth noise measured".into()),
        }
        .into()),
    }
}

fn check_residual(label: &str, what: &str, sigma: f64, meta: &ScanMeta, p: &CalibrateParams) -> Result<f64> {
    let noise = depth_noise(label, meta)?;
    let limit = (p.max_residual_to_noise * noise).max(p.residual_floor_mm);
    if !(sigma <= limit) {
        return Err(CalibrateError::ResidualTooLarge {
            label: label.to_string(),
            what: what.to_string(),
            sigma_mm: sigma,
            noise_mm: noise,
            limit_mm: limit,
            max_residual_to_noise: p.max_residual_to_noise,
            residual_floor_mm: p.residual_floor_mm,
        }
        .into());
    }
    Ok(noise)
}

fn scalar(f: &Figures, k: &str) -> f64 {
    f[k][0]
}

fn mat(f: &Figures, k: &str) -> [[f64; 4]; 4] {
    stack_rows(&f[k])[0]
}

/// Calibrate the cell from scans of the standard cylinder of nominal radius `radius_mm` (mm):
/// exactly one `cross_section` scan and any number of scans of other mounts (one per mount).
/// `created` is recorded as is. Refusals are [`CalibrateError`]s (as [`Error::Refused`]);
/// malformed arrays are [`Error::Input`].
pub fn calibrate(scans: &[ScanInput<'_>], radius_mm: f64, params: &CalibrateParams, created: &str) -> Result<Calibration> {
    params.validate()?;
    if !(radius_mm.is_finite() && radius_mm > 0.0) {
        return Err(Error::input(format!("calibrate: radius_mm = {radius_mm}; expected a positive length in mm")));
    }
    if scans.is_empty() {
        return Err(Error::input("calibrate: no scans given; expected a cross-section archive (and a longitudinal one)"));
    }
    let cross: Vec<usize> = (0..scans.len()).filter(|&i| scans[i].meta.kind == "cross_section").collect();
    if cross.len() != 1 {
        return Err(CalibrateError::CrossSectionCount {
            count: cross.len(),
            labels: scans.iter().map(|s| s.meta.label.clone()).collect(),
        }
        .into());
    }
    let xs_i = cross[0];
    let mounts: Vec<String> = scans.iter().map(|s| s.meta.mount.clone()).collect();
    let distinct: std::collections::BTreeSet<&String> = mounts.iter().collect();
    if distinct.len() != mounts.len() {
        return Err(CalibrateError::DuplicateMount { mounts }.into());
    }
    let std_meta = &scans[xs_i].meta;
    for s in scans {
        if (s.meta.part_name.as_str(), s.meta.cad.as_str()) != (std_meta.part_name.as_str(), std_meta.cad.as_str()) {
            return Err(CalibrateError::NotTheStandardPart {
                label: s.meta.label.clone(),
                part_name: s.meta.part_name.clone(),
                cad: s.meta.cad.clone(),
                standard_part: std_meta.part_name.clone(),
                standard_cad: std_meta.cad.clone(),
                standard_label: std_meta.label.clone(),
            }
            .into());
        }
    }
    let grids: Vec<Grid> = scans.iter().map(Grid::new).collect::<Result<_>>()?;
    let gx = &grids[xs_i];
    let cs = cross_section::calibrate_cross_section(gx, radius_mm, params)?;
    let xs_noise = check_residual(&gx.label, "the cylinder fit", cs.fit.sigma, std_meta, params)?;
    check_figures(&std_meta.mount, &cs.vals, &cs.std)?;
    finite("the paper's method", &cs.paper.numbers())?;
    for s in scans {
        if let Some(r) = s.meta.cad_radius_mm {
            if !((r - radius_mm).abs() <= params.radius_tolerance_mm) {
                return Err(CalibrateError::CadRadiusMismatch {
                    cad_path: s.meta.cad_path.clone(),
                    part_name: s.meta.part_name.clone(),
                    cad_radius_mm: r,
                    radius_mm,
                    tolerance_mm: params.radius_tolerance_mm,
                }
                .into());
            }
        }
    }
    let k = cs.stations.len();
    let alpha_ok = k >= 2;
    let mut cyl_cov = cross_section::cylinder_covariance(&cs.fit);
    cyl_cov[(4, 4)] += cs.radius_second_order_std.unwrap_or(0.0).powi(2);
    let mut notes: Vec<String> = if cs.widened_note.is_empty() { vec![] } else { vec![cs.widened_note.clone()] };
    let others: Vec<usize> = (0..scans.len()).filter(|&i| i != xs_i).collect();
    if !alpha_ok {
        notes.push(
            "single cross-section station: alpha_rc and d_rc are not observable; only the eccentricity at the station is reported"
                .into(),
        );
        if !others.is_empty() {
            // The cylinder is held parallel to the axis (w = 0); the other mounts' figures depend
            // on that held direction, so its tolerance enters their covariance like a measured one.
            let t2 = params.standard_tilt_prior_deg.to_radians().tan().powi(2);
            cyl_cov[(2, 2)] += t2;
            cyl_cov[(3, 3)] += t2;
            let names: Vec<String> = others.iter().map(|&i| format!("'{}'", scans[i].meta.mount)).collect();
            notes.push(format!(
                "single cross-section station: the standard's tilt against the rotation axis (alpha_rc) is held at 0 and its \
                 tolerance standard_tilt_prior_deg = {} deg is carried into the stds of {}; their tilt out of the laser plane \
                 and axis direction depend on it strongly (scan two or more stations to measure it)",
                error::py(params.standard_tilt_prior_deg),
                names.join(", ")
            ));
        }
    }
    let (vals, sd) = (&cs.vals, &cs.std);
    let t_table_stage = util::rows4(&stack_matrix(&vals["T_table_stage"]));
    let t_table_stage_m = stack_matrix(&vals["T_table_stage"]);
    let t_stage_part0_m = stack_matrix(&vals["T_stage_part0"]);
    let gauge_axial_mm = axial::gauge_axial_std_mm(&t_table_stage_m, &gx.poses_nominal[0], cs.tilt_prior_used_deg.max(params.tilt_prior_deg));
    let mut held = cs.held.clone();
    held.push("station 0 pose in the table frame (gauge: nominal)".into());
    let mut mounts_out = vec![(
        std_meta.mount.clone(),
        MountRecord {
            archive: std_meta.archive.clone(),
            kind: std_meta.kind.clone(),
            T_table_laser: stack_rows(&vals["T_table_laser"]),
            T_table_laser_std: stack_rows(&sd["T_table_laser"]),
            T_table_laser_nominal: gx.poses_nominal.iter().map(rows4).collect(),
            rotation_axis_L: AxisInLaser {
                point: vals["axis_point_L"].clone(),
                direction: vals["axis_direction_L"].clone(),
                point_std: sd["axis_point_L"].clone(),
                direction_std: sd["axis_direction_L"].clone(),
                note: "the rotation axis in the laser frame of station 0; point = where it crosses the laser plane".into(),
            },
            axis_trace: None,
            laser_tilt_deg: scalar(vals, "laser_tilt_deg"),
            laser_tilt_deg_std: scalar(sd, "laser_tilt_deg"),
            held_dofs: held,
            free_dofs: cs.free.clone(),
            residual_rms_mm: cs.fit.rms,
            residual_sigma_mm: cs.fit.sigma,
            depth_noise_mm: xs_noise,
            n_points: cs.fit.n_points,
            n_inliers: cs.fit.n_inliers,
            iterations: cs.fit.iterations,
            noise: std_meta.noise.clone(),
            axial_position: None,
        },
    )];
    let mut t_laser_by_scan: Vec<Vec<Matrix4<f64>>> = vec![Vec::new(); scans.len()];
    t_laser_by_scan[xs_i] = stack_matrices(&vals["T_table_laser"]);
    for &i in &others {
        let (g, meta) = (&grids[i], &scans[i].meta);
        let with_datum = axial::calibrate_mount_with_datum(
            g,
            meta,
            &t_table_stage_m,
            &t_stage_part0_m,
            scalar(vals, "radius_mm"),
            scalar(sd, "radius_mm"),
            params,
            &cyl_cov,
            !alpha_ok,
            || depth_noise(&g.label, meta),
        )?;
        let om = &with_datum.mount;
        let mut oheld = om.held.clone();
        if !alpha_ok {
            oheld.push(format!(
                "the standard's tilt against the rotation axis (alpha_rc): held at 0 (one cross-section station cannot observe \
                 it); its tolerance {} deg (standard_tilt_prior_deg) is included in every std of this mount",
                error::py(params.standard_tilt_prior_deg)
            ));
        }
        let noise = check_residual(
            &g.label,
            "the fit to the cylinder calibrated from the cross-section",
            om.fit.sigma,
            meta,
            params,
        )?;
        check_figures(&meta.mount, &om.vals, &om.std)?;
        let ov = &om.vals;
        let mut os = om.std.clone();
        t_laser_by_scan[i] = stack_matrices(&ov["T_table_laser"]);
        if with_datum.datum.is_none() {
            // Without a datum the position is relative to the cross-section's plane, whose own
            // crossing of the axis is held at nominal (the gauge); its tolerance joins the std.
            axial::add_gauge_axial_std(&mut os, gauge_axial_mm);
        }
        let os = &os;
        let axial_position = axial::axial_record(
            &t_table_stage_m,
            &t_laser_by_scan[i][0],
            os["T_table_laser"][3],
            with_datum.datum.clone(),
            params.axial_prior_mm,
        );
        if !axial_position.measured {
            notes.push(if with_datum.note.is_empty() { axial::axial_note(&meta.mount, &axial_position) } else { with_datum.note.clone() });
        }
        mounts_out.push((
            meta.mount.clone(),
            MountRecord {
                archive: meta.archive.clone(),
                kind: meta.kind.clone(),
                T_table_laser: stack_rows(&ov["T_table_laser"]),
                T_table_laser_std: stack_rows(&os["T_table_laser"]),
                T_table_laser_nominal: g.poses_nominal.iter().map(rows4).collect(),
                rotation_axis_L: AxisInLaser {
                    point: ov["axis_point_L"].clone(),
                    direction: ov["axis_direction_L"].clone(),
                    point_std: os["axis_point_L"].clone(),
                    direction_std: os["axis_direction_L"].clone(),
                    note: "the rotation axis in the laser frame of station 0; point = nearest the laser origin".into(),
                },
                axis_trace: Some(AxisTrace {
                    angle_deg: scalar(ov, "trace_angle_deg"),
                    angle_deg_std: scalar(os, "trace_angle_deg"),
                    height_mm: scalar(ov, "trace_height_mm"),
                    height_mm_std: scalar(os, "trace_height_mm"),
                    normal_offset_mm: scalar(ov, "normal_offset_mm"),
                    normal_offset_mm_std: scalar(os, "normal_offset_mm"),
                    note: "the axis projected into the laser plane: angle from +x_L toward +z_L and z_L at x_L = 0 (first \
                           order); its offset along y_L shows only to second order"
                        .into(),
                }),
                laser_tilt_deg: scalar(ov, "laser_tilt_deg"),
                laser_tilt_deg_std: scalar(os, "laser_tilt_deg"),
                held_dofs: oheld,
                free_dofs: om.free.clone(),
                residual_rms_mm: om.fit.rms,
                residual_sigma_mm: om.fit.sigma,
                depth_noise_mm: noise,
                n_points: om.fit.n_points,
                n_inliers: om.fit.n_inliers,
                iterations: om.fit.iterations,
                noise: meta.noise.clone(),
                axial_position: Some(axial_position),
            },
        ));
    }
    // Compensation on every scan, nominal chain against calibrated chain; a summary statistic,
    // so at most ~600 evenly spaced profiles.
    let mut comp = Vec::new();
    for (i, (g, s)) in grids.iter().zip(scans).enumerate() {
        let stride = (g.m / 600).max(1);
        let summary = |poses: &[Matrix4<f64>], t_ts: &Matrix4<f64>, t_sp: &Matrix4<f64>| -> Result<DeviationSummary> {
            let (dev, prof, n) = compensation::radial_deviation(g, stride, poses, t_ts, t_sp, radius_mm)?;
            let r = compensation_summary(&dev, &prof, n);
            finite(&format!("{}: compensation", s.meta.mount), &[r.systematic_rms_mm, r.max_abs_profile_median_mm, r.point_rms_mm])?;
            Ok(r)
        };
        let before = summary(&g.poses_nominal, &Matrix4::identity(), &s.t_stage_part0_nominal)?;
        let after = summary(&t_laser_by_scan[i], &t_table_stage_m, &t_stage_part0_m)?;
        let reduction = if before.systematic_rms_mm > 0.0 { 1.0 - after.systematic_rms_mm / before.systematic_rms_mm } else { 0.0 };
        comp.push((s.meta.mount.clone(), CompensationRecord { before, after, reduction }));
    }
    let fits = &cs.fits;
    let stations: Vec<StationRecord> = cs
        .stations
        .iter()
        .enumerate()
        .map(|(k, rows)| {
            let r: Vec<f64> = rows.iter().map(|&i| fits.radius[i]).collect();
            let mean = r.iter().sum::<f64>() / r.len() as f64;
            let spread = (r.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / r.len() as f64).sqrt();
            StationRecord {
                station: k,
                n_profiles: rows.len(),
                n_profiles_total: gx.station.iter().filter(|&&s| s == k).count(),
                radius_mean_mm: mean,
                radius_spread_mm: spread,
                residual_rms_mean_mm: rows.iter().map(|&i| fits.rms[i]).sum::<f64>() / rows.len() as f64,
                profile_index: rows.clone(),
                theta_rad: rows.iter().map(|&i| gx.theta[i]).collect(),
                centre_L_mm: rows.iter().map(|&i| fits.centre[i]).collect(),
                radius_mm: r,
                radius_mm_std: rows.iter().map(|&i| fits.std[i][2]).collect(),
                rms_mm: rows.iter().map(|&i| fits.rms[i]).collect(),
            }
        })
        .collect();
    let opt = |b: bool, v: f64| if b { Some(v) } else { None };
    let joint = JointRecord {
        radius_mm: scalar(vals, "radius_mm"),
        radius_mm_std: scalar(sd, "radius_mm"),
        axis: AxisFigures {
            alpha_rc_deg: opt(alpha_ok, scalar(vals, "alpha_rc_deg")),
            alpha_rc_deg_std: opt(alpha_ok, scalar(sd, "alpha_rc_deg")),
            d_rc_mm: opt(alpha_ok, scalar(vals, "d_rc_mm")),
            d_rc_mm_std: opt(alpha_ok, scalar(sd, "d_rc_mm")),
            eccentricity_mm: vals["eccentricity_mm"].clone(),
            eccentricity_mm_std: sd["eccentricity_mm"].clone(),
        },
        eccentricity_at_s0_mm: scalar(vals, "eccentricity_at_s0_mm"),
        eccentricity_at_s0_mm_std: scalar(sd, "eccentricity_at_s0_mm"),
        laser_tilt_deg: scalar(vals, "laser_tilt_deg"),
        laser_tilt_deg_std: scalar(sd, "laser_tilt_deg"),
        residual_rms_mm: cs.fit.rms,
        n_points: cs.fit.n_points,
    };
    Ok(Calibration {
        format: FORMAT.into(),
        version: VERSION,
        units: "mm".into(),
        created: created.into(),
        gauge: GAUGE.into(),
        T_table_stage: t_table_stage,
        T_table_stage_std: mat(sd, "T_table_stage"),
        standard_part: std_meta.part_name.clone(),
        radius_nominal_mm: radius_mm,
        T_stage_part0: mat(vals, "T_stage_part0"),
        T_stage_part0_std: mat(sd, "T_stage_part0"),
        alpha_rc_observable: alpha_ok,
        axis: joint.axis.clone(),
        eccentricity_station_x_mm: vals["station_x_mm"].clone(),
        eccentricity_at_s0_mm: joint.eccentricity_at_s0_mm,
        eccentricity_at_s0_mm_std: joint.eccentricity_at_s0_mm_std,
        radius_mm: joint.radius_mm,
        radius_mm_std: joint.radius_mm_std,
        notes,
        mounts: Ordered(mounts_out),
        stations,
        methods: Methods { joint, paper: cs.paper },
        compensation: Ordered(comp),
    })
}

fn stack_matrix(v: &[f64]) -> Matrix4<f64> {
    Matrix4::from_row_slice(&v[..16])
}

fn stack_matrices(v: &[f64]) -> Vec<Matrix4<f64>> {
    v.chunks(16).map(Matrix4::from_row_slice).collect()
}
