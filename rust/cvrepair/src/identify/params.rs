//! The stage's parameters: the `[identify]` section of `cvrepair config --dump` (with its
//! `[identify.icp]` sub-section), field for field, with the same defaults as the Python models
//! `cvrepair_rs.identify.IdentifyParams` and `cvrepair_rs.register.ICPParams`.

use serde::de::Error as _;
use serde::{Deserialize, Deserializer, Serialize};

use super::IdentifyError;
use crate::icp::IcpParams;

/// Source points per ICP level in [`super::identify`] (normal-space sample of a stratified
/// pool). The noise part of the registration error falls as sigma / sqrt(N): 10^4 points bring
/// it to about 1 % of the per-point noise whatever the unit, noise or part size. Measured on the
/// industrial clay-lump pipe (3.6 M points, 4 um noise): the axis position differs from the
/// all-points solution by 0.1-0.3 um from 2 000 to 20 000 points, a floor set by the stopping
/// tolerances rather than by N.
pub const REGISTRATION_POINTS: usize = 20_000;

/// A defect footprint must cover at least this many grid cells when `min_area_mm2` is not given:
/// with a 1-cell Gaussian smoothing a single-cell region is one noisy sample of the smoothed map,
/// not a resolved feature.
pub const MIN_AREA_CELLS: f64 = 2.0;

/// A defect whose integration cells are more than this fraction filled by fallbacks (no usable
/// local plane: too few points or all of them on one line of the grid) is refused: its volume
/// would then be a guess over most of its footprint.
pub const MAX_FALLBACK_FRACTION: f64 = 0.25;

/// The default of `min_area_mm2` (mm^2) when it is not given (then also at least
/// [`MIN_AREA_CELLS`] cells).
pub const DEFAULT_MIN_AREA_MM2: f64 = 2.0;

/// ICP settings (`[identify.icp]`, the fields of `cvrepair_rs.register.ICPParams`; lengths in
/// the data's units, mm here; `None` / empty = derived from the data): the core
/// [`IcpParams`] with their keys at the same level, plus what identify does on failure.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct IcpSettings {
    /// The registration itself (`rotation_tolerance_rad`, `normal_compatibility_deg`, ...).
    #[serde(flatten)]
    pub icp: IcpParams,
    /// Refuse (`IdentifyError::RegistrationFailed`) on insufficient overlap instead of warning.
    pub raise_on_failure: bool,
}

impl Default for IcpSettings {
    fn default() -> Self {
        IcpSettings { icp: IcpParams::default(), raise_on_failure: true }
    }
}

/// The section is flat (as the Python model is), and a misspelt key is refused: serde's
/// `flatten` cannot deny unknown fields, so the one key of our own is taken off and
/// [`IcpParams`] (which denies unknown fields) reads the rest.
impl<'de> Deserialize<'de> for IcpSettings {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let mut section = serde_json::Map::<String, serde_json::Value>::deserialize(d)?;
        let raise_on_failure = match section.remove("raise_on_failure") {
            Some(v) => bool::deserialize(v).map_err(|e| D::Error::custom(format!("raise_on_failure: {e}")))?,
            None => IcpSettings::default().raise_on_failure,
        };
        let icp = IcpParams::deserialize(serde_json::Value::Object(section)).map_err(D::Error::custom)?;
        Ok(IcpSettings { icp, raise_on_failure })
    }
}

impl IcpSettings {
    /// What `identify` uses when `[identify.icp]` is not given: normal compatibility at 45 deg
    /// (scan points beside a CAD edge are not matched to the face across it), at most
    /// [`REGISTRATION_POINTS`] points per level, rmse and fitness from the signed distance.
    pub fn for_identify() -> Self {
        IcpSettings {
            icp: IcpParams {
                normal_compatibility: Some(45f64.to_radians()),
                max_points: Some(REGISTRATION_POINTS),
                per_point_distances: false,
                ..IcpParams::default()
            },
            ..IcpSettings::default()
        }
    }

    /// The ranges the Python model enforces that serde does not (names as in the section).
    pub fn validate(&self) -> Result<(), IdentifyError> {
        let bad = |name: &str, value: String, expected: &str| IdentifyError::InvalidParameter {
            name: format!("icp.{name}"),
            value,
            expected: expected.into(),
        };
        if let Some(a) = self.icp.normal_compatibility {
            if !(a > 0.0 && a <= 90f64.to_radians()) {
                return Err(bad("normal_compatibility_deg", a.to_degrees().to_string(), "0 < angle <= 90 deg, or None"));
            }
        }
        if self.icp.normal_neighbours < 3 {
            return Err(bad("normal_neighbours", self.icp.normal_neighbours.to_string(), "at least 3"));
        }
        Ok(())
    }
}

/// Settings of [`super::identify`] (`[identify]`; lengths mm, angles in the unit their name says).
///
/// Two fields are optional where the Python model distinguishes "left at its default" from
/// "given": `icp = None` is [`IcpSettings::for_identify`] with the PCA neighbours adapted to the
/// scan's sampling, and `min_area_mm2 = None` is [`DEFAULT_MIN_AREA_MM2`] raised to at least
/// [`MIN_AREA_CELLS`] grid cells. A value given is used as is.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct IdentifyParams {
    /// Registration of the scan to the CAD model; `None` = identify's default (see above).
    pub icp: Option<IcpSettings>,
    /// Seed threshold: a defect must reach `k_sigma * sigma_map` somewhere.
    pub k_sigma: f64,
    /// A defect extends over cells beyond `grow_k_sigma * sigma_map`.
    pub grow_k_sigma: f64,
    /// Per-point noise sigma, mm; `None` = measured (1.4826 MAD of the lateral deviations).
    pub noise_mm: Option<f64>,
    /// Smaller regions are not reported, mm^2; `None` = see above.
    pub min_area_mm2: Option<f64>,
    /// Cell of the unwrapped (theta, x) grid, mm; `None` = from the scan's sampling
    /// ([`super::sampling::grid_cell_from_sampling`]).
    pub grid_mm: Option<f64>,
    /// Gaussian sigma of the map smoothing, in cells.
    pub smoothing_cells: f64,
    /// Cells added around each region to integrate its fringe.
    pub dilate_cells: usize,
    /// Radius of the quadratic peak fit, mm (at most 0.4 x the footprint's equivalent radius).
    pub peak_fit_radius_mm: f64,
    /// CAD edges with a larger dihedral turn are sharp, deg.
    pub sharp_edge_angle_deg: f64,
    /// "Near a sharp edge" distance, mm; `None` = 3 cells.
    pub sharp_edge_margin_mm: Option<f64>,
    /// Regions at sharp edges below this height are optical false features, mm.
    pub false_feature_max_height_mm: f64,
    /// Points whose CAD normal has |n_x| above this are not on the lateral surface.
    pub lateral_normal_max: f64,
}

impl Default for IdentifyParams {
    fn default() -> Self {
        IdentifyParams {
            icp: None,
            k_sigma: 5.0,
            grow_k_sigma: 3.0,
            noise_mm: None,
            min_area_mm2: None,
            grid_mm: None,
            smoothing_cells: 1.0,
            dilate_cells: 2,
            peak_fit_radius_mm: 3.0,
            sharp_edge_angle_deg: 30.0,
            sharp_edge_margin_mm: None,
            false_feature_max_height_mm: 0.5,
            lateral_normal_max: 0.5,
        }
    }
}

impl IdentifyParams {
    /// The ranges the Python model enforces, checked before any work.
    pub fn validate(&self) -> Result<(), IdentifyError> {
        fn check(name: &str, v: f64, ok: bool, expected: &str) -> Result<(), IdentifyError> {
            if ok && v.is_finite() {
                Ok(())
            } else {
                Err(IdentifyError::InvalidParameter { name: name.into(), value: v.to_string(), expected: expected.into() })
            }
        }
        check("k_sigma", self.k_sigma, self.k_sigma > 0.0, "> 0")?;
        check("grow_k_sigma", self.grow_k_sigma, self.grow_k_sigma > 0.0, "> 0")?;
        if let Some(v) = self.noise_mm {
            check("noise_mm", v, v > 0.0, "> 0 mm or None")?;
        }
        if let Some(v) = self.min_area_mm2 {
            check("min_area_mm2", v, v >= 0.0, ">= 0 mm2 or None")?;
        }
        if let Some(v) = self.grid_mm {
            check("grid_mm", v, v > 0.0, "> 0 mm or None")?;
        }
        check("smoothing_cells", self.smoothing_cells, self.smoothing_cells >= 0.0, ">= 0")?;
        check("dilate_cells", self.dilate_cells as f64, self.dilate_cells <= 10, "0 ..= 10")?;
        check("peak_fit_radius_mm", self.peak_fit_radius_mm, self.peak_fit_radius_mm > 0.0, "> 0 mm")?;
        check("sharp_edge_angle_deg", self.sharp_edge_angle_deg, self.sharp_edge_angle_deg > 0.0 && self.sharp_edge_angle_deg < 180.0, "0 < angle < 180 deg")?;
        if let Some(v) = self.sharp_edge_margin_mm {
            check("sharp_edge_margin_mm", v, v > 0.0, "> 0 mm or None")?;
        }
        check("false_feature_max_height_mm", self.false_feature_max_height_mm, self.false_feature_max_height_mm >= 0.0, ">= 0 mm")?;
        check("lateral_normal_max", self.lateral_normal_max, self.lateral_normal_max > 0.0 && self.lateral_normal_max <= 1.0, "0 < value <= 1")?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::icp::{Kernel, Method};

    /// The keys of `cvrepair_rs.register.ICPParams` (`[identify.icp]` in `cvrepair config --dump`).
    const PYTHON_ICP_KEYS: [&str; 18] = [
        "method", "kernel", "kernel_scale", "trim_fraction", "voxel_sizes", "max_correspondence_distances",
        "max_iterations", "translation_tolerance", "rotation_tolerance_rad", "relative_cost_tolerance",
        "degeneracy_ratio", "hold_weak_directions", "min_fitness", "normal_neighbours", "normal_compatibility_deg",
        "max_points", "per_point_distances", "raise_on_failure",
    ];

    #[test]
    fn icp_section_keeps_the_python_keys_and_units() {
        let v = serde_json::to_value(IcpSettings::for_identify()).unwrap();
        let mut keys: Vec<&str> = v.as_object().unwrap().keys().map(String::as_str).collect();
        let mut want = PYTHON_ICP_KEYS.to_vec();
        keys.sort_unstable();
        want.sort_unstable();
        assert_eq!(keys, want);
        assert_eq!(v["method"], "point_to_plane");
        assert_eq!(v["kernel"], "tukey");
        assert!((v["normal_compatibility_deg"].as_f64().unwrap() - 45.0).abs() < 1e-12);

        let s: IcpSettings = serde_json::from_str(
            r#"{"method": "point_to_point", "kernel": "huber", "normal_compatibility_deg": 30,
                "rotation_tolerance_rad": 2e-5, "raise_on_failure": false, "max_iterations": 7}"#,
        )
        .unwrap();
        assert_eq!(s.icp.method, Method::PointToPoint);
        assert_eq!(s.icp.kernel, Kernel::Huber);
        assert_eq!(s.icp.normal_compatibility, Some(30f64.to_radians()));
        assert_eq!(s.icp.rotation_tolerance, 2e-5);
        assert_eq!(s.icp.max_iterations, 7);
        assert!(!s.raise_on_failure);
        assert_eq!(s.icp.min_fitness, IcpParams::default().min_fitness);
        let defaults: IcpSettings = serde_json::from_str("{}").unwrap();
        assert_eq!(defaults, IcpSettings::default());
    }

    #[test]
    fn icp_section_refuses_unknown_keys_and_values() {
        let e = serde_json::from_str::<IcpSettings>(r#"{"rotation_tolerance": 1e-5}"#).unwrap_err().to_string();
        assert!(e.contains("unknown field `rotation_tolerance`"), "{e}");
        let e = serde_json::from_str::<IcpSettings>(r#"{"kernel": "gauss"}"#).unwrap_err().to_string();
        assert!(e.contains("unknown variant `gauss`"), "{e}");
        let e = serde_json::from_str::<IdentifyParams>(r#"{"icp": {"raise_on_failure": 1}}"#).unwrap_err().to_string();
        assert!(e.contains("raise_on_failure"), "{e}");
        let s: IcpSettings = serde_json::from_str(r#"{"normal_compatibility_deg": 95}"#).unwrap();
        assert!(matches!(s.validate(), Err(IdentifyError::InvalidParameter { name, .. }) if name == "icp.normal_compatibility_deg"));
        let s: IcpSettings = serde_json::from_str(r#"{"normal_compatibility_deg": 90}"#).unwrap();
        assert!(s.validate().is_ok());
    }
}
