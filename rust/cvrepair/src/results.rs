//! Result files (JSON): `calibration.json` read and validated, `defects.json` written, per the
//! project's contract (`docs/conventions.md`, "Result files").
//!
//! ## Reading `calibration.json`
//! The same rule as the Python reader (`cvrepair_rs.results.read_calibration`), so a file is
//! accepted or refused the same way by both:
//! - **Header tags are optional and checked when present.** A file without `format` /
//!   `version` / `units` (written by another tool) is accepted when its content validates; when
//!   present, `format` must be `cvrepair.calibration` (a handeye or defects file is named as
//!   such), `version` 1 and `units` (or `units.length`) `"mm"`.
//! - **Content is validated and named.** `T_table_stage` and `mounts` are required (by default;
//!   see [`read_calibration_with`]); `T_stage_part0`, `standard_part`, `radius_mm`,
//!   `radius_nominal_mm`, `alpha_rc_deg`, `d_rc_mm`, `eccentricity_mm` and each mount's
//!   `T_table_laser_nominal` and `rotation_axis_L` {point, direction} are checked when present.
//! - **Every transform** goes through [`crate::rigid::project_rigid`] (1e-4; projected
//!   transforms are listed in [`Calibration::transform_corrections`]).
//!
//! JSON has no NaN or Infinity; a file holding such a literal is not valid JSON and is refused
//! by the parser (naming line and column). Lengths are mm, angles rad (`*_deg`: degrees).
//!
//! ## Writing `defects.json`
//! [`DefectsDocument`] is the file's top level with the keys `cvrepair identify` writes (format,
//! version, frame, units, defects, registration, thresholds, suppressed, warnings, source,
//! files); [`write_json`] writes any result atomically (temporary name in the same folder, then
//! rename) and refuses a non-finite number naming its key path, writing nothing.

use std::collections::BTreeMap;
use std::path::Path;

use nalgebra::{Matrix4, Vector3};
use serde_json::Value;

use crate::error::{Category, Error, Refusal};
use crate::rigid::{project_rigid, TransformCorrection, TransformRefusal, ORTHONORMAL_TOL};

/// `format` tag, readable versions and the user's name of each result file this project writes.
pub const FORMATS: [(&str, &str, &[i64], &str); 4] = [
    ("calibration", "cvrepair.calibration", &[1], "calibration.json"),
    ("defects", "cvrepair.defects", &[1], "defects.json"),
    ("handeye", "cvrepair.handeye", &[1], "handeye.json"),
    ("toolpath", "cvrepair.toolpath", &[1], "toolpath.json"),
];

/// Keys `calibration.json` must hold for reconstruction, identification and hand-eye (planning
/// needs only `T_table_stage`).
pub const CALIBRATION_REQUIRED: &[&str] = &["T_table_stage", "mounts"];

/// Why a result file was refused or could not be written. Every variant names the file and,
/// where one is at fault, the key path, the value found and what was expected.
#[derive(Debug, Clone, PartialEq, thiserror::Error, serde::Serialize)]
#[serde(tag = "reason", rename_all = "snake_case")]
pub enum ResultFileError {
    /// The file does not exist.
    #[error("{path}: {what} not found")]
    NotFound {
        /// The file.
        path: String,
        /// What the file is ("calibration file").
        what: String,
    },
    /// A folder where a file was expected.
    #[error("{path}: {what} is a directory; expected a JSON file")]
    IsADirectory {
        /// The path.
        path: String,
        /// What the file is.
        what: String,
    },
    /// The operating system could not read or write the file.
    #[error("{path}: {what} cannot be {action} ({detail})")]
    Io {
        /// The file.
        path: String,
        /// What the file is.
        what: String,
        /// "read" or "written".
        action: String,
        /// The operating system's reason.
        detail: String,
    },
    /// Not UTF-8 JSON (NaN and Infinity literals included).
    #[error("{path}: {what} is not valid UTF-8 JSON ({detail})")]
    NotJson {
        /// The file.
        path: String,
        /// What the file is.
        what: String,
        /// The parser's reason (line and column).
        detail: String,
    },
    /// The top level is not an object.
    #[error("{path}: {what} must hold a JSON object at the top level, got a JSON {found}")]
    NotAnObject {
        /// The file.
        path: String,
        /// What the file is.
        what: String,
        /// The JSON type found.
        found: String,
    },
    /// `format` names another file type.
    #[error("{path}: field 'format' is {found}{hint}; expected '{expected}' for a {name}, or no 'format' field (a file written by another tool)")]
    WrongFormat {
        /// The file.
        path: String,
        /// The tag found (JSON).
        found: String,
        /// " (that is a handeye.json, not a calibration.json)" when the tag is another file's.
        hint: String,
        /// The tag expected.
        expected: String,
        /// The file's usual name.
        name: String,
    },
    /// A version this reader does not read.
    #[error("{path}: field 'version' is {found}; this reader reads {name} version(s) {versions} (or a file without 'version')")]
    WrongVersion {
        /// The file.
        path: String,
        /// The version found (JSON).
        found: String,
        /// The file's usual name.
        name: String,
        /// The versions read.
        versions: String,
    },
    /// Lengths not in mm.
    #[error("{path}: field '{key}' is {found}; expected \"mm\" (every length in a result file is in mm, CONVENTIONS); convert the file's lengths to mm")]
    WrongUnits {
        /// The file.
        path: String,
        /// "units" or "units.length".
        key: String,
        /// The units found (JSON).
        found: String,
    },
    /// A required key is absent.
    #[error("{path}: missing required key '{key}' of a {name} (CONVENTIONS, \"Result files\"); keys present: {present:?}")]
    MissingKey {
        /// The file.
        path: String,
        /// The key (path).
        key: String,
        /// The file's usual name.
        name: String,
        /// The keys present (first 12, sorted).
        present: Vec<String>,
    },
    /// A value of the wrong type, shape or range.
    #[error("{path}:{key}: expected {expected}, got {found}")]
    BadValue {
        /// The file.
        path: String,
        /// The key path (`mounts['longitudinal'].T_table_laser`).
        key: String,
        /// What was expected.
        expected: String,
        /// What was found (JSON, shortened).
        found: String,
    },
    /// A transform refused by the file rule.
    #[error("{detail}")]
    Transform {
        /// The file.
        path: String,
        /// The refusal, naming `file:key`.
        detail: TransformRefusal,
    },
    /// A value to be written is NaN or infinite (nothing is written).
    #[error("{path}: {key} is {value}; result files never hold NaN or Infinity (nothing was written)")]
    NonFiniteOutput {
        /// The file.
        path: String,
        /// The key path (`defects[1].max_height_mm`).
        key: String,
        /// The value.
        value: f64,
    },
    /// No entry for the archive's mount.
    #[error("{path}: calibration has no entry for mount '{mount}' (it has {mounts:?}); calibrate that mount, or allow the nominal pose")]
    NoMount {
        /// The calibration file.
        path: String,
        /// The archive's mount.
        mount: String,
        /// The mounts the calibration has.
        mounts: Vec<String>,
    },
    /// The mount entry has another number of stations than the archive.
    #[error("{path}: calibration mounts['{mount}'].T_table_laser has {found} station pose(s), expected {expected} for the archive's {expected} station(s)")]
    StationCount {
        /// The calibration file.
        path: String,
        /// The mount.
        mount: String,
        /// Poses in the calibration.
        found: usize,
        /// Stations of the archive.
        expected: usize,
    },
}

impl From<ResultFileError> for Error {
    fn from(e: ResultFileError) -> Self {
        // a calibration that lacks the archive's mount is a calibration problem, as in Python
        let category = match e {
            ResultFileError::NoMount { .. } | ResultFileError::StationCount { .. } => Category::Calibration,
            _ => Category::Archive,
        };
        Error::Refused(Refusal::from_stage(category, &e))
    }
}

type Res<T> = std::result::Result<T, ResultFileError>;

/// A JSON value shortened for a message (at most 60 characters), as the Python reader does.
fn describe(v: &Value) -> String {
    let text = v.to_string();
    if text.chars().count() <= 60 {
        text
    } else {
        format!("{}...", text.chars().take(57).collect::<String>())
    }
}

/// Read a JSON result file whose top level is an object (`what` names it in errors).
pub fn read_json(path: &Path, what: &str) -> Res<serde_json::Map<String, Value>> {
    let shown = path.display().to_string();
    let bytes = match std::fs::read(path) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(ResultFileError::NotFound { path: shown, what: what.into() })
        }
        Err(_) if path.is_dir() => return Err(ResultFileError::IsADirectory { path: shown, what: what.into() }),
        Err(e) => {
            return Err(ResultFileError::Io { path: shown, what: what.into(), action: "read".into(), detail: e.to_string() })
        }
    };
    let text = std::str::from_utf8(&bytes)
        .map_err(|e| ResultFileError::NotJson { path: shown.clone(), what: what.into(), detail: e.to_string() })?;
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let value: Value = serde_json::from_str(text)
        .map_err(|e| ResultFileError::NotJson { path: shown.clone(), what: what.into(), detail: e.to_string() })?;
    match value {
        Value::Object(map) => Ok(map),
        other => Err(ResultFileError::NotAnObject { path: shown, what: what.into(), found: json_type(&other).into() }),
    }
}

fn json_type(v: &Value) -> &'static str {
    match v {
        Value::Null => "null",
        Value::Bool(_) => "bool",
        Value::Number(_) => "number",
        Value::String(_) => "string",
        Value::Array(_) => "array",
        Value::Object(_) => "object",
    }
}

/// Check the optional `format`, `version` and `units` tags of a result file of `kind` (a key of
/// [`FORMATS`]); absent tags are accepted.
pub fn check_header(data: &serde_json::Map<String, Value>, path: &Path, kind: &str) -> Res<()> {
    let shown = path.display().to_string();
    let (_, fmt, versions, name) = FORMATS.iter().find(|f| f.0 == kind).copied().expect("a known result file kind");
    if let Some(got) = data.get("format") {
        if got.as_str() != Some(fmt) {
            let other = FORMATS.iter().find(|f| Some(f.1) == got.as_str() && f.0 != kind);
            let hint = other.map(|o| format!(" (that is a {}, not a {name})", o.3)).unwrap_or_default();
            return Err(ResultFileError::WrongFormat {
                path: shown,
                found: describe(got),
                hint,
                expected: fmt.into(),
                name: name.into(),
            });
        }
    }
    if let Some(got) = data.get("version") {
        if !got.as_i64().is_some_and(|v| got.is_i64() && versions.contains(&v)) {
            return Err(ResultFileError::WrongVersion {
                path: shown,
                found: describe(got),
                name: name.into(),
                versions: versions.iter().map(i64::to_string).collect::<Vec<_>>().join(", "),
            });
        }
    }
    if let Some(got) = data.get("units") {
        let (key, length) = match got {
            Value::Object(m) => ("units.length", m.get("length").cloned().unwrap_or(Value::Null)),
            other => ("units", other.clone()),
        };
        if length.as_str() != Some("mm") {
            return Err(ResultFileError::WrongUnits { path: shown, key: key.into(), found: describe(&length) });
        }
    }
    Ok(())
}

/// One rigid transform under the file rule; `where_` is `file:key`.
fn transform(v: &Value, path: &str, where_: &str, corrections: &mut Vec<TransformCorrection>) -> Res<Matrix4<f64>> {
    let bad = || ResultFileError::BadValue {
        path: path.into(),
        key: where_.strip_prefix(&format!("{path}:")).unwrap_or(where_).into(),
        expected: "a 4x4 matrix of numbers".into(),
        found: describe(v),
    };
    let rows = v.as_array().filter(|r| r.len() == 4).ok_or_else(bad)?;
    let mut m = Matrix4::zeros();
    for (i, row) in rows.iter().enumerate() {
        let row = row.as_array().filter(|r| r.len() == 4).ok_or_else(bad)?;
        for (j, x) in row.iter().enumerate() {
            m[(i, j)] = x.as_f64().ok_or_else(bad)?;
        }
    }
    let (m, corr) =
        project_rigid(&m, where_, ORTHONORMAL_TOL).map_err(|detail| ResultFileError::Transform { path: path.into(), detail })?;
    corrections.extend(corr);
    Ok(m)
}

/// A (K, 4, 4) stack of transforms (a single 4x4 is K = 1), each under the file rule.
fn transform_stack(v: &Value, path: &str, where_: &str, corrections: &mut Vec<TransformCorrection>) -> Res<Vec<Matrix4<f64>>> {
    let key = where_.strip_prefix(&format!("{path}:")).unwrap_or(where_).to_string();
    let bad = |expected: &str| ResultFileError::BadValue {
        path: path.into(),
        key: key.clone(),
        expected: expected.into(),
        found: describe(v),
    };
    let items = v.as_array().ok_or_else(|| bad("a (K, 4, 4) list of 4x4 matrices of numbers"))?;
    // a single 4x4: its first element is a row of numbers
    let single = items.first().and_then(Value::as_array).and_then(|r| r.first()).is_some_and(Value::is_number);
    if single {
        return Ok(vec![transform(v, path, where_, corrections)?]);
    }
    if items.is_empty() {
        return Err(bad("(K, 4, 4) with K >= 1 (one pose per station)"));
    }
    items.iter().enumerate().map(|(k, t)| transform(t, path, &format!("{where_}[{k}]"), corrections)).collect()
}

fn number(v: &Value, path: &str, key: &str, rule: Rule) -> Res<Option<f64>> {
    if v.is_null() && matches!(rule, Rule::Optional) {
        return Ok(None);
    }
    let bad = |expected: &str| ResultFileError::BadValue {
        path: path.into(),
        key: key.into(),
        expected: expected.into(),
        found: describe(v),
    };
    let x = v.as_f64().filter(|x| x.is_finite()).ok_or_else(|| bad("a finite number"))?;
    match rule {
        Rule::Positive if x <= 0.0 => Err(bad("a positive number")),
        Rule::NonNegative if x < 0.0 => Err(bad("a number >= 0")),
        _ => Ok(Some(x)),
    }
}

#[derive(Clone, Copy)]
enum Rule {
    Any,
    Optional,
    Positive,
    NonNegative,
}

fn vector3(v: &Value, path: &str, key: &str) -> Res<Vector3<f64>> {
    let bad = |expected: &str| ResultFileError::BadValue {
        path: path.into(),
        key: key.into(),
        expected: expected.into(),
        found: describe(v),
    };
    let items = v.as_array().filter(|a| a.len() == 3).ok_or_else(|| bad("3 numbers"))?;
    let mut out = Vector3::zeros();
    for (i, x) in items.iter().enumerate() {
        out[i] = x.as_f64().filter(|x| x.is_finite()).ok_or_else(|| bad("3 finite numbers"))?;
    }
    Ok(out)
}

/// The rotation axis of a mount in its laser frame at station 0 (mm; `direction` non-zero).
#[derive(Debug, Clone, PartialEq)]
pub struct AxisLine {
    /// A point on the axis, mm (laser frame).
    pub point: Option<Vector3<f64>>,
    /// The axis direction (laser frame).
    pub direction: Option<Vector3<f64>>,
}

/// One scanner mount's entry of `calibration.json`.
#[allow(non_snake_case)]
#[derive(Debug, Clone, PartialEq)]
pub struct MountCalibration {
    /// The refined scanner pose at each station, `T_table_laser` (K).
    pub T_table_laser: Vec<Matrix4<f64>>,
    /// The nominal poses the calibration started from, when recorded.
    pub T_table_laser_nominal: Option<Vec<Matrix4<f64>>>,
    /// The rotation axis in this mount's laser frame at station 0, when recorded.
    pub rotation_axis_L: Option<AxisLine>,
    /// The entry as read (every other key: `laser_tilt_deg`, `*_std`, fits...).
    pub raw: serde_json::Map<String, Value>,
}

/// A validated `calibration.json` (module docs). Transforms are exact rotations (projected where
/// the file's were rounded); `raw` keeps the whole document as read.
#[allow(non_snake_case)]
#[derive(Debug, Clone, PartialEq)]
pub struct Calibration {
    /// The true rotation axis in the table frame, `T_table_stage` (None only when not required).
    pub T_table_stage: Option<Matrix4<f64>>,
    /// The standard part's mounting at theta = 0, `T_stage_part0`, when present.
    pub T_stage_part0: Option<Matrix4<f64>>,
    /// The standard part's name (its archive's part name), when present.
    pub standard_part: Option<String>,
    /// One entry per scanner mount.
    pub mounts: BTreeMap<String, MountCalibration>,
    /// Radius of the standard cylinder, mm.
    pub radius_mm: Option<f64>,
    /// Angle between the standard part's centre line and the rotation axis, degrees.
    pub alpha_rc_deg: Option<f64>,
    /// Skew-line distance between centre line and axis, mm.
    pub d_rc_mm: Option<f64>,
    /// Eccentricity at each cross-section station, mm.
    pub eccentricity_mm: Option<Vec<f64>>,
    /// Transforms projected onto a rotation while reading.
    pub transform_corrections: Vec<TransformCorrection>,
    /// The file, for messages.
    pub path: String,
    /// The document as read.
    pub raw: serde_json::Map<String, Value>,
}

/// Validate `calibration.json` content (module docs); `require` lists the keys that must be
/// present ([`CALIBRATION_REQUIRED`] for every stage that reconstructs).
pub fn validate_calibration(data: serde_json::Map<String, Value>, path: &Path, require: &[&str]) -> Res<Calibration> {
    let shown = path.display().to_string();
    let p = shown.as_str();
    check_header(&data, path, "calibration")?;
    for key in require {
        if !data.contains_key(*key) {
            let mut present: Vec<String> = data.keys().cloned().collect();
            present.sort();
            present.truncate(12);
            return Err(ResultFileError::MissingKey { path: p.into(), key: (*key).into(), name: "calibration.json".into(), present });
        }
    }
    let mut corrections = Vec::new();
    let t_table_stage = data.get("T_table_stage").map(|v| transform(v, p, &format!("{p}:T_table_stage"), &mut corrections)).transpose()?;
    let t_stage_part0 = data.get("T_stage_part0").map(|v| transform(v, p, &format!("{p}:T_stage_part0"), &mut corrections)).transpose()?;
    let mut mounts = BTreeMap::new();
    match data.get("mounts") {
        None => {}
        Some(Value::Object(entries)) => {
            for (mount, entry) in entries {
                let where_ = format!("mounts['{mount}']");
                let Value::Object(entry) = entry else {
                    return Err(ResultFileError::BadValue {
                        path: p.into(),
                        key: where_,
                        expected: "a JSON object".into(),
                        found: format!("{} {}", json_type(entry), describe(entry)),
                    });
                };
                let Some(tl) = entry.get("T_table_laser") else {
                    let mut present: Vec<String> = entry.keys().cloned().collect();
                    present.sort();
                    present.truncate(12);
                    return Err(ResultFileError::MissingKey {
                        path: p.into(),
                        key: format!("{where_}.T_table_laser"),
                        name: "calibration.json".into(),
                        present,
                    });
                };
                let t_table_laser = transform_stack(tl, p, &format!("{p}:{where_}.T_table_laser"), &mut corrections)?;
                let nominal = entry
                    .get("T_table_laser_nominal")
                    .map(|v| transform_stack(v, p, &format!("{p}:{where_}.T_table_laser_nominal"), &mut corrections))
                    .transpose()?;
                let axis = match entry.get("rotation_axis_L") {
                    None => None,
                    Some(Value::Object(a)) => {
                        let point = a.get("point").map(|v| vector3(v, p, &format!("{where_}.rotation_axis_L.point"))).transpose()?;
                        let direction =
                            a.get("direction").map(|v| vector3(v, p, &format!("{where_}.rotation_axis_L.direction"))).transpose()?;
                        if direction.is_some_and(|d| !(d.norm() > 0.0)) {
                            return Err(ResultFileError::BadValue {
                                path: p.into(),
                                key: format!("{where_}.rotation_axis_L.direction"),
                                expected: "a direction".into(),
                                found: "a zero vector".into(),
                            });
                        }
                        Some(AxisLine { point, direction })
                    }
                    Some(other) => {
                        return Err(ResultFileError::BadValue {
                            path: p.into(),
                            key: format!("{where_}.rotation_axis_L"),
                            expected: "a JSON object".into(),
                            found: format!("{} {}", json_type(other), describe(other)),
                        })
                    }
                };
                mounts.insert(
                    mount.clone(),
                    MountCalibration { T_table_laser: t_table_laser, T_table_laser_nominal: nominal, rotation_axis_L: axis, raw: entry.clone() },
                );
            }
        }
        Some(other) => {
            return Err(ResultFileError::BadValue {
                path: p.into(),
                key: "mounts".into(),
                expected: "an object with one entry per scanner mount, each holding T_table_laser".into(),
                found: format!("a JSON {} ({})", json_type(other), describe(other)),
            })
        }
    }
    let standard_part = match data.get("standard_part") {
        None => None,
        Some(Value::String(s)) => Some(s.clone()),
        Some(other) => {
            return Err(ResultFileError::BadValue {
                path: p.into(),
                key: "standard_part".into(),
                expected: "the standard part's name (a string)".into(),
                found: describe(other),
            })
        }
    };
    let mut radius_mm = None;
    for key in ["radius_mm", "radius_nominal_mm"] {
        if let Some(v) = data.get(key) {
            let r = number(v, p, key, Rule::Positive)?;
            if key == "radius_mm" {
                radius_mm = r;
            }
        }
    }
    let alpha_rc_deg = data.get("alpha_rc_deg").map(|v| number(v, p, "alpha_rc_deg", Rule::Optional)).transpose()?.flatten();
    let d_rc_mm = data.get("d_rc_mm").map(|v| number(v, p, "d_rc_mm", Rule::Optional)).transpose()?.flatten();
    let eccentricity_mm = match data.get("eccentricity_mm") {
        None => None,
        Some(Value::Array(items)) => Some(
            items
                .iter()
                .enumerate()
                .map(|(k, v)| number(v, p, &format!("eccentricity_mm[{k}]"), Rule::NonNegative).map(|x| x.unwrap_or(0.0)))
                .collect::<Res<Vec<f64>>>()?,
        ),
        Some(other) => {
            return Err(ResultFileError::BadValue {
                path: p.into(),
                key: "eccentricity_mm".into(),
                expected: "a list (one per cross-section station)".into(),
                found: describe(other),
            })
        }
    };
    let _ = Rule::Any;
    Ok(Calibration {
        T_table_stage: t_table_stage,
        T_stage_part0: t_stage_part0,
        standard_part,
        mounts,
        radius_mm,
        alpha_rc_deg,
        d_rc_mm,
        eccentricity_mm,
        transform_corrections: corrections,
        path: shown,
        raw: data,
    })
}

/// Read and validate `calibration.json` with the keys every reconstructing stage needs.
pub fn read_calibration(path: impl AsRef<Path>) -> Res<Calibration> {
    read_calibration_with(path, CALIBRATION_REQUIRED)
}

/// Read and validate `calibration.json`, requiring the keys in `require`.
pub fn read_calibration_with(path: impl AsRef<Path>, require: &[&str]) -> Res<Calibration> {
    let path = path.as_ref();
    validate_calibration(read_json(path, "calibration file")?, path, require)
}

/// The poses a reconstruction of one archive uses, and where each came from (human-readable, the
/// same wording as the Python `poses_for`, recorded in `defects.json` under
/// `registration.poses`).
#[allow(non_snake_case)]
#[derive(Debug, Clone, PartialEq)]
pub struct Poses {
    /// Scanner pose per station, `T_table_laser` (K).
    pub T_table_laser: Vec<Matrix4<f64>>,
    /// The true rotation axis, `T_table_stage`.
    pub T_table_stage: Matrix4<f64>,
    /// The part's prior mounting at theta = 0, `T_stage_part0`.
    pub T_stage_part0: Matrix4<f64>,
    /// Pose name -> its source.
    pub sources: BTreeMap<String, String>,
    /// What the user should know (nominal poses used, transforms projected).
    pub warnings: Vec<String>,
}

/// What [`poses_for`] needs to know about the archive.
#[allow(non_snake_case)]
#[derive(Debug, Clone, Copy)]
pub struct ArchivePoses<'a> {
    /// The archive (for messages).
    pub path: &'a str,
    /// Its scanner mount.
    pub mount: &'a str,
    /// Its part name.
    pub part_name: &'a str,
    /// Its nominal scanner poses (K).
    pub T_table_laser_nominal: &'a [Matrix4<f64>],
    /// Its nominal part mounting.
    pub T_stage_part0_nominal: &'a Matrix4<f64>,
    /// Messages of the archive's transforms projected on reading.
    pub corrections: &'a [TransformCorrection],
}

/// Resolve the poses for reconstructing an archive (CONVENTIONS, "Result files"; the Python
/// `cvrepair_rs.reconstruct.poses_for` without a mounting file):
/// - `T_table_laser`: the calibration's entry for the archive's mount; when it has none, a
///   [`ResultFileError::NoMount`] unless `allow_nominal` (then the nominal pose, with a warning);
///   without a calibration, nominal with a warning.
/// - `T_table_stage`: the calibration's, else identity.
/// - `T_stage_part0`: the calibration's when the archive's part is its `standard_part`, else the
///   archive's nominal mounting.
pub fn poses_for(scan: ArchivePoses<'_>, calibration: Option<&Calibration>, allow_nominal: bool) -> Res<Poses> {
    let mut sources = BTreeMap::new();
    let mut warnings: Vec<String> = scan.corrections.iter().map(|c| c.message.clone()).collect();
    if let Some(c) = calibration {
        warnings.extend(c.transform_corrections.iter().map(|c| c.message.clone()));
    }
    let k = scan.T_table_laser_nominal.len();
    let mut t_tl = scan.T_table_laser_nominal.to_vec();
    match calibration {
        None => {
            sources.insert("T_table_laser".into(), "nominal (archive; no calibration given)".into());
            warnings.push(format!(
                "{}: no calibration given; using the archive's nominal scanner pose for mount '{}'",
                scan.path, scan.mount
            ));
        }
        Some(c) => match c.mounts.get(scan.mount) {
            None => {
                let err = ResultFileError::NoMount { path: scan.path.into(), mount: scan.mount.into(), mounts: c.mounts.keys().cloned().collect() };
                if !allow_nominal {
                    return Err(err);
                }
                sources.insert("T_table_laser".into(), format!("nominal (archive; calibration lacks mount '{}')", scan.mount));
                warnings.push(format!("{err}; using the archive's nominal pose"));
            }
            Some(entry) => {
                if entry.T_table_laser.len() != k {
                    return Err(ResultFileError::StationCount {
                        path: c.path.clone(),
                        mount: scan.mount.into(),
                        found: entry.T_table_laser.len(),
                        expected: k,
                    });
                }
                t_tl = entry.T_table_laser.clone();
                sources.insert("T_table_laser".into(), format!("calibration (mount '{}')", scan.mount));
            }
        },
    }
    let t_ts = match calibration.and_then(|c| c.T_table_stage) {
        Some(t) => {
            sources.insert("T_table_stage".into(), "calibration".into());
            t
        }
        None => {
            sources.insert("T_table_stage".into(), "nominal (identity)".into());
            Matrix4::identity()
        }
    };
    let standard = calibration.filter(|c| c.standard_part.as_deref() == Some(scan.part_name)).and_then(|c| c.T_stage_part0);
    let t_sp = match standard {
        Some(t) => {
            sources.insert("T_stage_part0".into(), format!("calibration (standard part '{}')", scan.part_name));
            t
        }
        None => {
            sources.insert("T_stage_part0".into(), "nominal (archive)".into());
            *scan.T_stage_part0_nominal
        }
    };
    Ok(Poses { T_table_laser: t_tl, T_table_stage: t_ts, T_stage_part0: t_sp, sources, warnings })
}

// ------------------------------------------------------------------------------------ writing

/// The top level of `defects.json`, with the keys `cvrepair identify` writes. The stage's
/// parts (`defects`, `registration`, `thresholds`, `suppressed`, `source`) are JSON values, so
/// any serialisable stage result fits; every length in mm, the frame is the part's.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct DefectsDocument {
    /// "cvrepair.defects".
    pub format: String,
    /// 1.
    pub version: i64,
    /// "part": every defect is in the CAD frame.
    pub frame: String,
    /// "mm".
    pub units: String,
    /// One object per defect (`kind`, `centroid_mm`, `bbox_min_mm`, `bbox_max_mm`,
    /// `volume_mm3`, `max_height_mm`, `area_mm2`, `n_points`, ...).
    pub defects: Value,
    /// The registration used (`T_stage_part0`, rmse, fitness, poses, ...).
    pub registration: Value,
    /// The thresholds and grid the segmentation used.
    pub thresholds: Value,
    /// Regions rejected and why.
    pub suppressed: Value,
    /// What the user should know.
    pub warnings: Vec<String>,
    /// The archive, part, mount and CAD hash.
    pub source: Value,
    /// Files written beside it (sorted).
    pub files: Vec<String>,
}

impl DefectsDocument {
    /// A document with the header tags set and empty parts.
    pub fn new() -> Self {
        DefectsDocument {
            format: "cvrepair.defects".into(),
            version: 1,
            frame: "part".into(),
            units: "mm".into(),
            defects: Value::Array(vec![]),
            registration: Value::Object(Default::default()),
            thresholds: Value::Object(Default::default()),
            suppressed: Value::Array(vec![]),
            warnings: vec![],
            source: Value::Object(Default::default()),
            files: vec![],
        }
    }
}

impl Default for DefectsDocument {
    fn default() -> Self {
        Self::new()
    }
}

/// Write `value` as pretty JSON to `path` atomically (a temporary file in the same folder,
/// flushed, then renamed over `path`), refusing any NaN or infinite number with its key path
/// before anything is written.
pub fn write_json<T: serde::Serialize>(path: impl AsRef<Path>, value: &T) -> Res<()> {
    let path = path.as_ref();
    let shown = path.display().to_string();
    if let Some((key, v)) = finite::first_non_finite(value) {
        return Err(ResultFileError::NonFiniteOutput { path: shown, key, value: v });
    }
    let io_err = |e: std::io::Error| ResultFileError::Io {
        path: shown.clone(),
        what: "result file".into(),
        action: "written".into(),
        detail: e.to_string(),
    };
    let text = serde_json::to_string_pretty(value).map_err(|e| io_err(std::io::Error::other(e)))?;
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let tmp = dir.join(format!(".{name}.tmp-{}", std::process::id()));
    let result = (|| {
        use std::io::Write;
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(text.as_bytes())?;
        f.write_all(b"\n")?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if let Err(e) = result {
        let _ = std::fs::remove_file(&tmp);
        return Err(io_err(e));
    }
    Ok(())
}

pub use finite::first_non_finite;

/// Finding the first non-finite number of any serialisable value, with its key path: serde_json
/// would write it as `null`, silently.
mod finite {
    use serde::ser::{self, Serialize};

    /// `Some((key path, value))` of the first NaN or infinite f32/f64 in `value` (serde_json
    /// writes those as `null`; convert to a `serde_json::Value` only after this check).
    pub fn first_non_finite<T: Serialize + ?Sized>(value: &T) -> Option<(String, f64)> {
        let mut finder = Finder { path: Vec::new(), found: None };
        let _ = value.serialize(&mut finder);
        finder.found
    }

    struct Finder {
        path: Vec<String>,
        found: Option<(String, f64)>,
    }

    impl Finder {
        fn here(&self) -> String {
            let mut out = String::new();
            for part in &self.path {
                if part.starts_with('[') || out.is_empty() {
                    out.push_str(part);
                } else {
                    out.push('.');
                    out.push_str(part);
                }
            }
            if out.is_empty() {
                "the value".into()
            } else {
                out
            }
        }

        fn float(&mut self, v: f64) -> Result<(), Stop> {
            if !v.is_finite() && self.found.is_none() {
                self.found = Some((self.here(), v));
                return Err(Stop);
            }
            Ok(())
        }
    }

    /// Ends the walk at the first finding.
    #[derive(Debug)]
    struct Stop;

    impl std::fmt::Display for Stop {
        fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
            f.write_str("stop")
        }
    }
    impl std::error::Error for Stop {}
    impl ser::Error for Stop {
        fn custom<T: std::fmt::Display>(_: T) -> Self {
            Stop
        }
    }

    /// Sequences, maps and structs: each element pushes its key or index on the path.
    struct Compound<'a> {
        finder: &'a mut Finder,
        index: usize,
    }

    impl Compound<'_> {
        fn element<T: Serialize + ?Sized>(&mut self, key: String, value: &T) -> Result<(), Stop> {
            self.finder.path.push(key);
            let r = value.serialize(&mut *self.finder);
            self.finder.path.pop();
            r
        }
    }

    /// Sequence-like compounds: each element is keyed by its index.
    macro_rules! indexed_compound {
        ($($kind:ident :: $method:ident),*) => {$(
            impl ser::$kind for Compound<'_> {
                type Ok = ();
                type Error = Stop;
                fn $method<T: Serialize + ?Sized>(&mut self, value: &T) -> Result<(), Stop> {
                    let key = format!("[{}]", self.index);
                    self.index += 1;
                    self.element(key, value)
                }
                fn end(self) -> Result<(), Stop> {
                    Ok(())
                }
            }
        )*};
    }
    indexed_compound!(
        SerializeSeq::serialize_element,
        SerializeTuple::serialize_element,
        SerializeTupleStruct::serialize_field,
        SerializeTupleVariant::serialize_field
    );

    /// Struct-like compounds: each field is keyed by its name.
    macro_rules! named_compound {
        ($($kind:ident),*) => {$(
            impl ser::$kind for Compound<'_> {
                type Ok = ();
                type Error = Stop;
                fn serialize_field<T: Serialize + ?Sized>(&mut self, key: &'static str, value: &T) -> Result<(), Stop> {
                    self.element(key.to_string(), value)
                }
                fn end(self) -> Result<(), Stop> {
                    Ok(())
                }
            }
        )*};
    }
    named_compound!(SerializeStruct, SerializeStructVariant);

    impl ser::SerializeMap for Compound<'_> {
        type Ok = ();
        type Error = Stop;
        fn serialize_key<T: Serialize + ?Sized>(&mut self, key: &T) -> Result<(), Stop> {
            // the key's text, for the path (JSON keys are strings or numbers)
            let text = serde_json::to_value(key).ok().map(|k| match k {
                serde_json::Value::String(s) => s,
                other => other.to_string(),
            });
            self.finder.path.push(text.unwrap_or_else(|| "?".into()));
            Ok(())
        }
        fn serialize_value<T: Serialize + ?Sized>(&mut self, value: &T) -> Result<(), Stop> {
            let r = value.serialize(&mut *self.finder);
            self.finder.path.pop();
            r
        }
        fn end(self) -> Result<(), Stop> {
            Ok(())
        }
    }
    /// Values that hold no float.
    macro_rules! nothing_to_check {
        ($($method:ident($($arg:ty),*)),*) => {$(
            fn $method(self, $(_: $arg),*) -> Result<(), Stop> {
                Ok(())
            }
        )*};
    }

    /// Every compound starts the same walk.
    macro_rules! compound {
        ($a:lifetime; $($method:ident($($arg:ty),*)),*) => {$(
            fn $method(self, $(_: $arg),*) -> Result<Compound<$a>, Stop> {
                Ok(Compound { finder: self, index: 0 })
            }
        )*};
    }

    impl<'a> ser::Serializer for &'a mut Finder {
        type Ok = ();
        type Error = Stop;
        type SerializeSeq = Compound<'a>;
        type SerializeTuple = Compound<'a>;
        type SerializeTupleStruct = Compound<'a>;
        type SerializeTupleVariant = Compound<'a>;
        type SerializeMap = Compound<'a>;
        type SerializeStruct = Compound<'a>;
        type SerializeStructVariant = Compound<'a>;

        nothing_to_check!(
            serialize_bool(bool), serialize_i8(i8), serialize_i16(i16), serialize_i32(i32), serialize_i64(i64),
            serialize_u8(u8), serialize_u16(u16), serialize_u32(u32), serialize_u64(u64), serialize_char(char),
            serialize_str(&str), serialize_bytes(&[u8]), serialize_none(), serialize_unit(),
            serialize_unit_struct(&'static str), serialize_unit_variant(&'static str, u32, &'static str)
        );
        fn serialize_f32(self, v: f32) -> Result<(), Stop> {
            self.float(f64::from(v))
        }
        fn serialize_f64(self, v: f64) -> Result<(), Stop> {
            self.float(v)
        }
        fn serialize_some<T: Serialize + ?Sized>(self, value: &T) -> Result<(), Stop> {
            value.serialize(self)
        }
        fn serialize_newtype_struct<T: Serialize + ?Sized>(self, _: &'static str, value: &T) -> Result<(), Stop> {
            value.serialize(self)
        }
        fn serialize_newtype_variant<T: Serialize + ?Sized>(
            self,
            _: &'static str,
            _: u32,
            variant: &'static str,
            value: &T,
        ) -> Result<(), Stop> {
            self.path.push(variant.to_string());
            let r = value.serialize(&mut *self);
            self.path.pop();
            r
        }
        compound!(
            'a;
            serialize_seq(Option<usize>), serialize_tuple(usize), serialize_tuple_struct(&'static str, usize),
            serialize_tuple_variant(&'static str, u32, &'static str, usize), serialize_map(Option<usize>),
            serialize_struct(&'static str, usize), serialize_struct_variant(&'static str, u32, &'static str, usize)
        );
    }
}

/// A 4x4 transform as JSON rows (row-major, as every result file stores it).
pub fn matrix_json(m: &Matrix4<f64>) -> Value {
    Value::Array((0..4).map(|r| Value::Array((0..4).map(|c| serde_json::json!(m[(r, c)])).collect())).collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn write(dir: &Path, name: &str, v: &Value) -> std::path::PathBuf {
        let p = dir.join(name);
        std::fs::write(&p, v.to_string()).unwrap();
        p
    }

    fn tmpdir(tag: &str) -> std::path::PathBuf {
        let d = std::env::temp_dir().join(format!("cvrepair-results-{tag}-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    fn eye() -> Value {
        matrix_json(&Matrix4::identity())
    }

    #[test]
    fn untagged_and_tagged_calibrations_are_read() {
        let d = tmpdir("ok");
        let untagged = json!({"T_table_stage": eye(), "mounts": {"longitudinal": {"T_table_laser": [eye()]}}});
        let c = read_calibration(write(&d, "a.json", &untagged)).unwrap();
        assert_eq!(c.mounts["longitudinal"].T_table_laser.len(), 1);
        assert!(c.transform_corrections.is_empty());
        let mut tagged = untagged.clone();
        tagged["format"] = json!("cvrepair.calibration");
        tagged["version"] = json!(1);
        tagged["units"] = json!({"length": "mm", "angle": "rad"});
        // a single 4x4 is one station
        tagged["mounts"]["longitudinal"]["T_table_laser"] = eye();
        let c = read_calibration(write(&d, "b.json", &tagged)).unwrap();
        assert_eq!(c.mounts["longitudinal"].T_table_laser, vec![Matrix4::identity()]);
    }

    #[test]
    fn wrong_tags_and_missing_keys_are_refused_by_name() {
        let d = tmpdir("bad");
        let base = json!({"T_table_stage": eye(), "mounts": {"m": {"T_table_laser": [eye()]}}});
        let mut v = base.clone();
        v["format"] = json!("cvrepair.handeye");
        let e = read_calibration(write(&d, "f.json", &v)).unwrap_err();
        assert!(e.to_string().contains("that is a handeye.json, not a calibration.json"), "{e}");
        let mut v = base.clone();
        v["version"] = json!(2);
        assert!(matches!(read_calibration(write(&d, "v.json", &v)), Err(ResultFileError::WrongVersion { .. })));
        let mut v = base.clone();
        v["units"] = json!("m");
        let e = read_calibration(write(&d, "u.json", &v)).unwrap_err();
        assert!(matches!(&e, ResultFileError::WrongUnits { key, .. } if key == "units"), "{e}");
        let v = json!({"mounts": {}});
        let e = read_calibration(write(&d, "k.json", &v)).unwrap_err();
        assert!(matches!(&e, ResultFileError::MissingKey { key, .. } if key == "T_table_stage"), "{e}");
        let v = json!({"T_table_stage": eye(), "mounts": {"m": {"T_table_laser": [[[1, 2]]]}}});
        let e = read_calibration(write(&d, "s.json", &v)).unwrap_err();
        assert!(e.to_string().contains("mounts['m'].T_table_laser[0]"), "{e}");
        let v = json!({"T_table_stage": eye(), "mounts": {}, "eccentricity_mm": [0.1, -0.2]});
        let e = read_calibration(write(&d, "e.json", &v)).unwrap_err();
        assert!(e.to_string().contains("eccentricity_mm[1]: expected a number >= 0, got -0.2"), "{e}");
        std::fs::write(d.join("nan.json"), r#"{"T_table_stage": NaN, "mounts": {}}"#).unwrap();
        assert!(matches!(read_calibration(d.join("nan.json")), Err(ResultFileError::NotJson { .. })));
    }

    #[test]
    fn rounded_rotations_are_projected_and_sheared_ones_refused() {
        let d = tmpdir("rot");
        let (s, c) = 0.4f64.sin_cos();
        let rounded = |x: f64| (x * 1e5).round() / 1e5;
        let rot = json!([[rounded(c), rounded(-s), 0, 5], [rounded(s), rounded(c), 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]);
        let v = json!({"T_table_stage": rot, "mounts": {}});
        let cal = read_calibration(write(&d, "r.json", &v)).unwrap();
        assert_eq!(cal.transform_corrections.len(), 1);
        assert!(cal.transform_corrections[0].what.ends_with(":T_table_stage"));
        let r = cal.T_table_stage.unwrap().fixed_view::<3, 3>(0, 0).into_owned();
        assert!((r.transpose() * r - nalgebra::Matrix3::identity()).abs().max() < 1e-14);
        let sheared = json!([[1, 1e-3, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]);
        let v = json!({"T_table_stage": sheared, "mounts": {}});
        let e = read_calibration(write(&d, "x.json", &v)).unwrap_err();
        assert!(matches!(&e, ResultFileError::Transform { detail: TransformRefusal::NotOrthonormal { .. }, .. }), "{e}");
    }

    #[test]
    fn poses_come_from_the_archives_mount() {
        let mut t = Matrix4::identity();
        t[(0, 3)] = 7.0;
        let data = json!({"T_table_stage": matrix_json(&t), "mounts": {"longitudinal": {"T_table_laser": [matrix_json(&t)]}}});
        let Value::Object(map) = data else { unreachable!() };
        let cal = validate_calibration(map, Path::new("c.json"), CALIBRATION_REQUIRED).unwrap();
        let nominal = [Matrix4::identity()];
        let sp = Matrix4::identity();
        let scan = |mount: &'static str| ArchivePoses {
            path: "a.h5",
            mount,
            part_name: "pipe",
            T_table_laser_nominal: &nominal,
            T_stage_part0_nominal: &sp,
            corrections: &[],
        };
        let p = poses_for(scan("longitudinal"), Some(&cal), false).unwrap();
        assert_eq!(p.T_table_laser[0][(0, 3)], 7.0);
        assert_eq!(p.sources["T_table_laser"], "calibration (mount 'longitudinal')");
        let e = poses_for(scan("other"), Some(&cal), false).unwrap_err();
        assert!(e.to_string().contains("no entry for mount 'other'"), "{e}");
        let p = poses_for(scan("other"), Some(&cal), true).unwrap();
        assert_eq!(p.T_table_laser[0], Matrix4::identity());
        assert_eq!(p.warnings.len(), 1);
    }

    #[test]
    fn non_finite_output_is_refused_with_its_key_path_and_nothing_written() {
        let d = tmpdir("w");
        let mut doc = DefectsDocument::new();
        doc.defects = json!([{"kind": "excess", "volume_mm3": 1.0}]);
        write_json(d.join("defects.json"), &doc).unwrap();
        let back: Value = serde_json::from_str(&std::fs::read_to_string(d.join("defects.json")).unwrap()).unwrap();
        assert_eq!(back["format"], "cvrepair.defects");

        #[derive(serde::Serialize)]
        struct Defect {
            max_height_mm: f64,
        }
        #[derive(serde::Serialize)]
        struct Doc {
            defects: Vec<Defect>,
        }
        let bad = Doc { defects: vec![Defect { max_height_mm: 1.0 }, Defect { max_height_mm: f64::NAN }] };
        let e = write_json(d.join("bad.json"), &bad).unwrap_err();
        assert!(matches!(&e, ResultFileError::NonFiniteOutput { key, .. } if key == "defects[1].max_height_mm"), "{e}");
        assert!(!d.join("bad.json").exists());
    }
}
