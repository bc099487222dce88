//! The hand-eye stage's refusals, with the values at fault as fields.

use serde::Serialize;

use crate::error::{Category, Error, Refusal};

/// Python's `%.4g`: 4 significant digits, trailing zeros dropped.
fn g4(x: f64) -> String {
    if x == 0.0 || !x.is_finite() {
        return format!("{x}");
    }
    let e = x.abs().log10().floor() as i32;
    if !(-5..4).contains(&e) {
        let s = format!("{:.3e}", x);
        return s;
    }
    let decimals = (3 - e).max(0) as usize;
    let s = format!("{x:.decimals$}");
    if s.contains('.') { s.trim_end_matches('0').trim_end_matches('.').to_string() } else { s }
}

/// Several marker-to-hole assignments fit about equally well (the hole pattern repeats).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Ambiguity {
    /// Assignments within the margin of the best, the best included.
    pub n_fitting: usize,
    /// The margin a rival must exceed, sigma^2.
    pub margin_sigma2: f64,
    /// The measured residual noise, the cost's unit, mm.
    pub sigma_mm: f64,
    /// How much worse the runner-up is, sigma^2.
    pub runner_up_excess_sigma2: f64,
    /// Markers the runner-up matches.
    pub runner_up_n_matched: usize,
    /// Largest distance between the fitting assignments' translations, mm.
    pub max_translation_apart_mm: f64,
    /// Largest angle between their rotations, deg.
    pub max_rotation_apart_deg: f64,
    /// Largest displacement of the markers' tool positions between them, mm.
    pub max_moved_mm: f64,
}

impl std::fmt::Display for Ambiguity {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "the marker-to-hole assignment is ambiguous: {} assignments fit within {:.0} sigma^2 of each other (sigma = {:.3} mm, \
             the measured residual noise; runner-up {:.1} sigma^2 worse, {} markers matched); their T_robot_table differ by up to \
             {:.1} mm and {:.1} deg (tool positions moved by up to {:.1} mm): the holes repeat, so list more markers (all holes, or \
             ones that break the pattern) in the marker file",
            self.n_fitting,
            self.margin_sigma2,
            self.sigma_mm,
            self.runner_up_excess_sigma2,
            self.runner_up_n_matched,
            self.max_translation_apart_mm,
            self.max_rotation_apart_deg,
            self.max_moved_mm
        )
    }
}

/// Why the hand-eye stage refused. Serialises as `{"reason": "<variant>", ...fields}`.
#[derive(Debug, Clone, PartialEq, thiserror::Error, Serialize)]
#[serde(tag = "reason", rename_all = "snake_case")]
#[allow(non_snake_case)]
pub enum HandEyeError {
    /// Fewer than 3 markers: the transform has 6 degrees of freedom.
    #[error("{marker_file}: {n_markers} marker(s); at least {needed} non-collinear markers are needed for T_robot_table")]
    TooFewMarkers {
        /// The marker file (or what the markers are).
        marker_file: String,
        /// Markers given.
        n_markers: usize,
        /// Markers needed.
        needed: usize,
    },
    /// The markers lie (nearly) on a line: the rotation about it is undetermined.
    #[error(
        "{marker_file}: the markers are (nearly) collinear (singular values [{}] mm); the rotation about their line is \
         undetermined; spread them over the part",
        singular_values_mm.iter().map(|v| format!("{}", (v * 1e4).round() / 1e4)).collect::<Vec<_>>().join(", ")
    )]
    CollinearMarkers {
        /// The marker file, and which markers.
        marker_file: String,
        /// Singular values of the centred marker positions, mm.
        singular_values_mm: [f64; 3],
        /// Second / first singular value.
        ratio: f64,
        /// The limit (`collinear_ratio`).
        limit: f64,
    },
    /// Fewer than 3 usable holes in the scan.
    #[error("handeye: only {n_usable} usable marker hole(s) found in the scan (of {n_cavities} cavities: {reasons:?}); need >= 3")]
    TooFewHoles {
        /// Holes accepted.
        n_usable: usize,
        /// Cavities found.
        n_cavities: usize,
        /// Why each rejected cavity was rejected.
        reasons: Vec<String>,
    },
    /// Few markers match and the angles exceed 2 pi: degrees given as radians.
    #[error(
        "{marker_file}: theta_rad reaches {}, beyond 2 pi, and only {n_matched} marker(s) match a hole: are the angles in \
         degrees? theta_rad must be radians", g4(*theta_max_abs)
    )]
    AnglesBeyondTwoPi {
        /// The marker file.
        marker_file: String,
        /// Largest |theta_rad| in the file.
        theta_max_abs: f64,
        /// Markers matched.
        n_matched: usize,
    },
    /// The markers fit clearly better read as degrees.
    #[error(
        "{marker_file}: theta_rad looks like degrees: read as radians {n_matched_as_radians} of {n_markers} markers match a \
         hole, read as degrees {n_matched_as_degrees} do (cost {cost_as_radians_sigma2:.0} against {cost_as_degrees_sigma2:.0} \
         sigma^2, sigma = {sigma_mm:.3} mm{}); theta_rad must be radians",
        if *beyond_two_pi { format!("; values reach {}, beyond 2 pi", g4(*theta_max_abs)) } else { String::new() }
    )]
    AnglesLookLikeDegrees {
        /// The marker file.
        marker_file: String,
        /// Markers in the file.
        n_markers: usize,
        /// Markers matched reading theta_rad as radians.
        n_matched_as_radians: usize,
        /// Markers matched reading it as degrees.
        n_matched_as_degrees: usize,
        /// Assignment cost as radians, sigma^2.
        cost_as_radians_sigma2: f64,
        /// Assignment cost as degrees, sigma^2.
        cost_as_degrees_sigma2: f64,
        /// The cost's unit, mm.
        sigma_mm: f64,
        /// Largest |theta_rad|.
        theta_max_abs: f64,
        /// Whether it exceeds 2 pi.
        beyond_two_pi: bool,
    },
    /// Fewer than 3 markers matched a detected hole.
    #[error(
        "handeye: only {n_matched} marker(s) of {marker_file} matched a detected hole within {match_tol_mm} mm; need >= 3 \
         (check the stage angles and the calibration)"
    )]
    TooFewMatched {
        /// The marker file.
        marker_file: String,
        /// Markers matched.
        n_matched: usize,
        /// The match tolerance, mm.
        match_tol_mm: f64,
    },
    /// Outlier rejection left fewer than 3 markers.
    #[error("handeye: fewer than 3 markers survive outlier rejection ({n_inliers} of {n_matched})")]
    TooFewInliers {
        /// Markers kept.
        n_inliers: usize,
        /// Markers matched.
        n_matched: usize,
    },
    /// Several assignments fit about equally well.
    #[error("{marker_file}: {ambiguity}")]
    AmbiguousAssignment {
        /// The marker file.
        marker_file: String,
        /// The figures.
        #[serde(flatten)]
        ambiguity: Box<Ambiguity>,
    },
    /// The markers do not determine T_robot_table's rotation to `limit_deg`.
    #[error(
        "{marker_file}: T_robot_table's rotation is not determined by the markers: about {} its std is {std_deg:.3} deg \
         ({}; {n_used} markers), beyond the tolerance max_rotation_std_deg (--max-rotation-std-deg) = {limit_deg} deg; \
         drill the markers over a wider arc of the part (and along more of its length), or add more markers{}",
        super::covariance::axis_name(axis_T), std_basis_text(std_basis, *covariance_std_deg),
        ambiguity.as_ref().map(|a| format!("; and {a}")).unwrap_or_default()
    )]
    RotationUndetermined {
        /// The marker file.
        marker_file: String,
        /// The weakest rotation axis in the table frame.
        axis_T: [f64; 3],
        /// The std about it, deg.
        std_deg: f64,
        /// `max_rotation_std_deg`.
        limit_deg: f64,
        /// Where `std_deg` comes from: `predicted`, `covariance` or `leave_one_out`.
        std_basis: String,
        /// The covariance's std about the same axis, deg.
        covariance_std_deg: f64,
        /// Markers used.
        n_used: usize,
        /// Rival assignments found as well (a symptom of the same weakness).
        ambiguity: Option<Box<Ambiguity>>,
    },
    /// A number of the result is not finite.
    #[error("handeye: the result holds non-finite numbers at {paths:?}; refusing to report a transform built on them")]
    NonFiniteResult {
        /// Key paths of the non-finite numbers.
        paths: Vec<String>,
    },
    /// Point pairs given to a rigid fit are too few, unequal in number, or not finite.
    #[error("{what}: {n_src} source and {n_dst} target points (finite: {finite}); expected at least 3 finite pairs")]
    InvalidPointPairs {
        /// The function.
        what: &'static str,
        /// Source points.
        n_src: usize,
        /// Target points.
        n_dst: usize,
        /// Whether all were finite.
        finite: bool,
    },
    /// Information matrices given to a weighted fit do not match the pairs or are not finite.
    #[error("{what}: {n_weights} weight matrices for {n_pairs} point pairs; expected one finite 3x3 per pair")]
    InvalidWeights {
        /// The function.
        what: &'static str,
        /// Point pairs.
        n_pairs: usize,
        /// Weight matrices.
        n_weights: usize,
    },
    /// Residual covariances are not one finite positive-definite 3x3 per pair.
    #[error(
        "robust_rigid_fit: {n_covariances} covariances for {n_pairs} point pairs; expected ({n_pairs}, 3, 3) finite, \
         positive-definite covariances, one per point pair"
    )]
    InvalidCovariances {
        /// Point pairs.
        n_pairs: usize,
        /// Covariances given.
        n_covariances: usize,
    },
    /// The detector's arrays differ in length.
    #[error(
        "detect_holes: {n_points} points but {n_profile} profile and {n_index} pixel indices{}; expected one of each per point",
        n_rays.map(|n| format!(" and {n} ray directions")).unwrap_or_default()
    )]
    CloudArrays {
        /// Points.
        n_points: usize,
        /// Profile indices.
        n_profile: usize,
        /// Pixel indices.
        n_index: usize,
        /// Ray directions, when given.
        n_rays: Option<usize>,
    },
    /// Too few points to fit the part's cylinder and find holes.
    #[error("detect_holes: the cloud has {n_points} points; expected at least {needed} (is the scan of the marker part empty?)")]
    TooFewPoints {
        /// Points given.
        n_points: usize,
        /// The least accepted.
        needed: usize,
    },
    /// Points that are NaN or infinite.
    #[error("detect_holes: {n_non_finite} point(s) are not finite (the first at row {first_point}); expected finite S0 mm")]
    NonFinitePoints {
        /// How many.
        n_non_finite: usize,
        /// Row of the first.
        first_point: usize,
    },
    /// A sample's (profile, pixel) provenance is negative or beyond any scanner's.
    #[error("detect_holes: point {point} has profile {profile}, pixel {index}; expected 0 <= profile < 1e6 and 0 <= pixel < 1e5")]
    SampleIndex {
        /// Row of the point.
        point: usize,
        /// Its profile.
        profile: i64,
        /// Its pixel.
        index: i64,
    },
    /// The scan noise the thresholds scale with is not usable.
    #[error("detect_holes: noise {field} = {value}; expected a finite value > 0 (>= 0 for the jitter), in mm")]
    InvalidNoise {
        /// `depth_noise_mm` or `lateral_jitter_mm`.
        field: String,
        /// The value.
        value: f64,
    },
    /// The part's cylinder fit did not converge to a finite cylinder.
    #[error("detect_holes: the part's cylinder fit gave radius {radius_mm} mm, axis {axis:?}; expected a finite cylinder about an axis near +x (is the cloud in S0?)")]
    CylinderFit {
        /// Fitted radius, mm.
        radius_mm: f64,
        /// Fitted axis.
        axis: [f64; 3],
    },
    /// The scan's sample spacing is zero or not finite (repeated points).
    #[error("detect_holes: sample spacing {spacing_mm:?} mm along and across the profiles; expected positive spacings (repeated points?)")]
    SampleSpacing {
        /// Median spacing along a profile and between profiles, mm.
        spacing_mm: [f64; 2],
    },
    /// The centre posterior refused its input (a bug: the detector validates it first).
    #[error("detect_holes: the hole centre posterior refused: {message}")]
    CentrePosterior {
        /// Its message.
        message: String,
    },
}

fn std_basis_text(basis: &str, covariance_std_deg: f64) -> String {
    match basis {
        "predicted" => "predicted from the markers' layout and their centre and drilling covariances".to_string(),
        "leave_one_out" => format!("from the leave-one-out spread; the fit's covariance says {covariance_std_deg:.3} deg"),
        _ => "from the fit's covariance".to_string(),
    }
}

impl From<HandEyeError> for Error {
    fn from(e: HandEyeError) -> Self {
        let category = match e {
            HandEyeError::InvalidPointPairs { .. }
            | HandEyeError::InvalidWeights { .. }
            | HandEyeError::InvalidCovariances { .. }
            | HandEyeError::CloudArrays { .. }
            | HandEyeError::NonFinitePoints { .. }
            | HandEyeError::SampleIndex { .. }
            | HandEyeError::InvalidNoise { .. } => {
                Category::Input
            }
            _ => Category::Calibration,
        };
        Error::Refused(Refusal::from_stage(category, &e))
    }
}

#[cfg(test)]
mod tests {
    use super::g4;

    #[test]
    fn g4_formats_like_python() {
        assert_eq!(g4(57.2958), "57.3");
        assert_eq!(g4(359.9), "359.9");
        assert_eq!(g4(1234.4), "1234");
        assert_eq!(g4(6.5), "6.5");
    }
}
