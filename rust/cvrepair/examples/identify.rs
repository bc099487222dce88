//! Defect identification from files, in Rust only: the same `defects.json` as
//! `cvrepair identify ARCHIVE --calibration calibration.json --cad part.stl --out DIR`.
//!
//! ```text
//! cargo run --release -p cvrepair --features hdf5 --example identify -- \
//!     ARCHIVE --calibration calibration.json --cad part.stl --out DIR \
//!     [--allow-nominal] [--params params.json] [--k-sigma 5] [--min-area-mm2 2]
//! ```
//!
//! Steps (frames and units per `docs/conventions.md`: mm, rad, `T_a_b` maps b to a):
//! 1. read and validate the scan archive ([`cvrepair::archive::read_scan`]) and
//!    `calibration.json` ([`cvrepair::results::read_calibration`]);
//! 2. choose the poses of the archive's mount ([`cvrepair::results::poses_for`]);
//! 3. measure the scan's noise and reconstruct it into the prior part frame with the spike filter
//!    ([`cvrepair::reconstruct`]);
//! 4. read the CAD (STL, part frame), refuse one that is not a closed, outward-oriented solid,
//!    and run the identify stage ([`cvrepair::identify::identify`]): registration, signed
//!    deviation, segmentation, figures;
//! 5. write `DIR/defects.json` (atomic, no NaN) and one `defect_NN.ply` per defect.
//!
//! `--params FILE` takes the `[identify]` section (with `[identify.icp]`) that
//! `cvrepair config --dump` prints, as JSON (`{"identify": {...}}`; other sections are ignored);
//! `--k-sigma` and `--min-area-mm2` override it. A TOML file is refused by name: this example links
//! no TOML parser.
//!
//! Bad input prints `error: <Class>: <message>` and exits with status 2, as the CLI does.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use cvrepair::archive::read_scan;
use cvrepair::frames::Frame;
use cvrepair::identify::{identify, Cad, IdentifyParams, ScanCloud};
use cvrepair::mesh::{read_stl, Mesh, MeshData};
use cvrepair::reconstruct::{reconstruct, scan_noise, FilterParams, Profiles};
use cvrepair::results::{first_non_finite, poses_for, read_calibration, write_json, ArchivePoses, DefectsDocument};
use cvrepair::{Category, Error};
use serde_json::{json, Value};

/// The command line.
struct Args {
    archive: PathBuf,
    calibration: Option<PathBuf>,
    cad: Option<PathBuf>,
    out: PathBuf,
    allow_nominal: bool,
    params: Option<PathBuf>,
    k_sigma: Option<f64>,
    min_area_mm2: Option<f64>,
}

const USAGE: &str = "usage: identify ARCHIVE --calibration calibration.json [--cad part.stl] --out DIR \
[--allow-nominal] [--params FILE.json] [--k-sigma K] [--min-area-mm2 A]";

fn parse_args() -> Result<Args, Error> {
    let mut it = std::env::args().skip(1);
    let (mut archive, mut calibration, mut cad, mut out) = (None, None, None, None);
    let (mut allow_nominal, mut params, mut k_sigma, mut min_area_mm2) = (false, None, None, None);
    let number = |flag: &str, v: Option<String>| -> Result<f64, Error> {
        let text = v.ok_or_else(|| Error::input(format!("{flag}: expected a number after it; {USAGE}")))?;
        text.parse::<f64>()
            .ok()
            .filter(|x| x.is_finite() && *x > 0.0)
            .ok_or_else(|| Error::input(format!("{flag} = {text:?}; expected a finite number > 0")))
    };
    while let Some(a) = it.next() {
        match a.as_str() {
            "--calibration" => calibration = it.next().map(PathBuf::from),
            "--cad" => cad = it.next().map(PathBuf::from),
            "--out" => out = it.next().map(PathBuf::from),
            "--allow-nominal" => allow_nominal = true,
            "--params" => params = it.next().map(PathBuf::from),
            "--k-sigma" => k_sigma = Some(number("--k-sigma", it.next())?),
            "--min-area-mm2" => min_area_mm2 = Some(number("--min-area-mm2", it.next())?),
            "-h" | "--help" => return Err(Error::input(USAGE)),
            s if s.starts_with("--") => return Err(Error::input(format!("unknown option {s}; {USAGE}"))),
            s if archive.is_none() => archive = Some(PathBuf::from(s)),
            s => return Err(Error::input(format!("unexpected argument {s:?}; {USAGE}"))),
        }
    }
    let archive = archive.ok_or_else(|| Error::input(format!("ARCHIVE: missing; {USAGE}")))?;
    let out = out.ok_or_else(|| Error::input(format!("--out: missing; {USAGE}")))?;
    if calibration.is_none() && !allow_nominal {
        return Err(Error::input(
            "--calibration: missing; the scanner and stage poses come from calibration.json (pass --allow-nominal to accept the archive's nominal poses)",
        ));
    }
    Ok(Args { archive, calibration, cad, out, allow_nominal, params, k_sigma, min_area_mm2 })
}

/// The Python class a core error is raised as (the CLI prints it).
fn class_of(e: &Error) -> &'static str {
    let category = match e {
        Error::Input(_) => Category::Input,
        Error::Calibration(_) => Category::Calibration,
        Error::Registration(_) => Category::Registration,
        Error::Planning(_) => Category::Planning,
        Error::Geometry(_) => Category::Geometry,
        Error::Refused(r) => r.category,
    };
    match category {
        Category::Input => "InputError",
        Category::Calibration => "CalibrationError",
        Category::Registration => "RegistrationError",
        Category::Planning => "PlanningError",
        Category::Geometry => "GeometryError",
        Category::Archive => "ArchiveError",
    }
}

/// Refuse a CAD that is not a closed, consistently wound solid with outward normals: the sign
/// of the deviation (excess vs missing) is undefined on it.
fn check_solid(mesh: &Mesh, data: &MeshData, name: &str) -> Result<(), Error> {
    let volume: f64 = data
        .faces
        .iter()
        .map(|f| {
            let [a, b, c] = f.map(|k| nalgebra::Vector3::from(data.vertices[k as usize]));
            a.dot(&b.cross(&c)) / 6.0
        })
        .sum();
    if !mesh.is_oriented() || !(volume > 0.0) {
        let why = if mesh.is_oriented() {
            format!("its normals point inward (enclosed volume {volume:.6} mm^3 < 0)")
        } else {
            "it has open, non-manifold or inconsistently wound edges".to_string()
        };
        return Err(Error::Geometry(format!(
            "{name}: the CAD mesh is not a closed, consistently oriented solid: {why} (of {} triangles); the inside/outside sign of the deviation is undefined there, so defects cannot be measured",
            data.faces.len()
        )));
    }
    Ok(())
}

/// Write a defect's points (part frame, mm) with their deviation as binary PLY, the layout the
/// Python writer uses (x y z double, deviation float).
fn write_ply(path: &Path, points: &[[f64; 3]], deviation: &[f64], comment: &str) -> Result<(), Error> {
    let mut bytes = Vec::with_capacity(200 + points.len() * 28);
    let mut header = String::from("ply\nformat binary_little_endian 1.0\n");
    for line in comment.lines() {
        header.push_str(&format!("comment {line}\n"));
    }
    header.push_str(&format!(
        "element vertex {}\nproperty double x\nproperty double y\nproperty double z\nproperty float deviation\nend_header\n",
        points.len()
    ));
    bytes.extend_from_slice(header.as_bytes());
    for (p, d) in points.iter().zip(deviation) {
        for c in p {
            bytes.extend_from_slice(&c.to_le_bytes());
        }
        bytes.extend_from_slice(&(*d as f32).to_le_bytes());
    }
    let tmp = path.with_extension("ply.partial");
    std::fs::write(&tmp, &bytes)
        .and_then(|_| std::fs::rename(&tmp, path))
        .map_err(|e| Error::input(format!("{}: cannot write ({e})", path.display())))
}

fn run(args: Args) -> Result<usize, Error> {
    if args.out.exists() && !args.out.is_dir() {
        return Err(Error::input(format!("--out: {} exists and is not a folder; expected a folder", args.out.display())));
    }
    let scan = read_scan(&args.archive)?;
    let calibration = args.calibration.as_deref().map(read_calibration).transpose()?;
    let cad_path = match &args.cad {
        Some(p) => p.clone(),
        None if scan.cad.is_empty() => {
            return Err(Error::input(format!("{}: the archive names no CAD file (part/cad is empty); pass --cad", args.archive.display())))
        }
        None => args.archive.parent().unwrap_or(Path::new(".")).join(&scan.cad),
    };
    let shown = scan.path.display().to_string();
    let poses = poses_for(
        ArchivePoses {
            path: &shown,
            mount: scan.mount(),
            part_name: &scan.part_name,
            T_table_laser_nominal: &scan.T_table_laser_nominal,
            T_stage_part0_nominal: &scan.T_stage_part0_nominal,
            corrections: &scan.transform_corrections,
        },
        calibration.as_ref(),
        args.allow_nominal,
    )?;

    let mut params = match &args.params {
        Some(path) => read_identify_params(path)?,
        None => IdentifyParams::default(),
    };
    if let Some(k) = args.k_sigma {
        params.k_sigma = k;
    }
    if args.min_area_mm2.is_some() {
        params.min_area_mm2 = args.min_area_mm2;
    }
    let cad_data = read_stl(&cad_path)?;
    let mesh = Mesh::new(&cad_data.vertices, &cad_data.faces)?;
    let cad_name = cad_path.display().to_string();
    check_solid(&mesh, &cad_data, &cad_name)?;

    let profiles = Profiles {
        x: &scan.x,
        z: &scan.z,
        profiles: scan.profiles,
        points_per_profile: scan.points_per_profile,
        theta: &scan.theta,
        station: &scan.station,
        stations: scan.stations(),
        z_resolution_mm: scan.scanner.z_resolution_mm,
    };
    let noise = scan_noise(&profiles)
        .map_err(|e| Error::input(format!("{shown}: cannot measure the scan's noise: {e}; give the depth noise explicitly (spike_noise_mm)")))?;
    let filters = FilterParams::default();
    let mut cloud = reconstruct(
        &profiles,
        &poses.T_table_laser,
        &poses.T_table_stage,
        &poses.T_stage_part0,
        Frame::Part,
        Some(&filters),
        Some(&noise),
    )?;
    refuse_non_finite(&noise, "thresholds.scan_noise", &args.out)?;
    let mut noise_record = serde_json::to_value(&noise).map_err(|e| Error::input(e.to_string()))?;
    if let (Value::Object(m), Some(f)) = (&mut noise_record, &cloud.filter) {
        m.insert("spike_filter_noise_mm".into(), json!(f.noise_mm));
        m.insert("spike_filter_floor_mm".into(), json!(f.floor_mm));
    }
    let cad = Cad::new(&mesh, &cad_name, params.sharp_edge_angle_deg);
    let found = identify(
        ScanCloud { points: &mut cloud.points, profile: &cloud.profile, index: &cloud.index, station: &cloud.station },
        &cad,
        &params,
        &poses.T_stage_part0,
        Some(noise_record),
    )?;

    refuse_non_finite(&found, "", &args.out)?;
    std::fs::create_dir_all(&args.out).map_err(|e| Error::input(format!("--out: cannot create {} ({e})", args.out.display())))?;
    let mut files = Vec::new();
    for (d, idx) in found.defects.iter().zip(&found.defect_points) {
        let pts: Vec<[f64; 3]> = idx.iter().map(|&i| cloud.points[i as usize]).collect();
        let dev: Vec<f64> = idx.iter().map(|&i| found.deviation[i as usize]).collect();
        let comment = format!("frame part\nunits mm\ndefect {} ({})", d.id, d.kind);
        write_ply(&args.out.join(&d.point_cloud), &pts, &dev, &comment)?;
        files.push(d.point_cloud.clone());
    }
    files.sort();

    let as_value = |v: &dyn erased::Ser| v.value();
    let mut registration = as_value(&found.registration);
    if let Value::Object(m) = &mut registration {
        let sources: BTreeMap<&str, &str> = poses.sources.iter().map(|(k, v)| (k.as_str(), v.as_str())).collect();
        m.insert("poses".into(), json!(sources));
    }
    // the mesh's notes first, then where the poses came from, then the registration's (as Python orders them)
    let (mesh_notes, other): (Vec<String>, Vec<String>) = found.warnings.iter().cloned().partition(|w| w.starts_with("CAD mesh"));
    let warnings = mesh_notes.into_iter().chain(poses.warnings.iter().cloned()).chain(other).collect();
    let doc = DefectsDocument {
        defects: as_value(&found.defects),
        registration,
        thresholds: as_value(&found.thresholds),
        suppressed: as_value(&found.suppressed),
        warnings,
        source: json!({
            "archive": args.archive.display().to_string(),
            "part": scan.part_name,
            "mount": scan.mount(),
            "cad_sha256": cad_data.sha256(),
        }),
        files,
        ..DefectsDocument::new()
    };
    write_json(args.out.join("defects.json"), &doc)?;
    let reg = &found.registration;
    println!(
        "registration: rmse {:.4} mm, fitness {:.3}, {}; held: {}",
        reg.rmse,
        reg.fitness,
        if reg.converged { "converged" } else { "NOT converged" },
        if reg.held_directions.is_empty() {
            "none".to_string()
        } else {
            reg.held_directions.iter().map(|h| h.kind.as_str()).collect::<Vec<_>>().join(", ")
        }
    );
    for d in &found.defects {
        println!(
            "defect {}: {}, volume {:.2} mm^3, max height {:.3} mm, area {:.1} mm^2 at ({:.2}, {:.2}, {:.2}) mm",
            d.id, d.kind, d.volume_mm3, d.max_height_mm, d.area_mm2, d.centroid_mm[0], d.centroid_mm[1], d.centroid_mm[2]
        );
    }
    Ok(found.defects.len())
}

/// Refuse a NaN or infinite number in a part of `defects.json` before it becomes a JSON value
/// (where it would turn into `null`), naming its key path.
fn refuse_non_finite<T: serde::Serialize>(part: &T, prefix: &str, out: &Path) -> Result<(), Error> {
    match first_non_finite(part) {
        None => Ok(()),
        Some((key, value)) => {
            let key = if prefix.is_empty() { key } else { format!("{prefix}.{key}") };
            Err(cvrepair::results::ResultFileError::NonFiniteOutput { path: out.join("defects.json").display().to_string(), key, value }.into())
        }
    }
}

/// Serialisable stage parts as JSON values (checked finite by [`refuse_non_finite`] first).
mod erased {
    pub trait Ser {
        fn value(&self) -> serde_json::Value;
    }
    impl<T: serde::Serialize> Ser for T {
        fn value(&self) -> serde_json::Value {
            serde_json::to_value(self).unwrap_or(serde_json::Value::Null)
        }
    }
}

fn main() -> ExitCode {
    let result = parse_args().and_then(|args| {
        let out = args.out.clone();
        run(args).map(|n| (n, out))
    });
    match result {
        Ok((n, out)) => {
            println!("{n} defect(s); wrote {}/defects.json", out.display());
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: {}: {e}", class_of(&e));
            ExitCode::from(2)
        }
    }
}

/// The `[identify]` section of a `--params` file (JSON with the sections `cvrepair config --dump`
/// prints); a missing section is the defaults. Unknown keys, wrong types and NaN are refused
/// naming the file (serde_json reads no NaN; the section denies unknown fields).
fn read_identify_params(path: &Path) -> Result<IdentifyParams, Error> {
    let shown = path.display();
    if path.extension().is_some_and(|e| e.eq_ignore_ascii_case("toml")) {
        return Err(Error::input(format!(
            "--params {shown}: TOML is not read by this example (it links no TOML parser); give the same sections as JSON, e.g. {{\"identify\": {{\"k_sigma\": 5.0}}}}"
        )));
    }
    let text = std::fs::read_to_string(path).map_err(|e| Error::input(format!("--params {shown}: cannot read the parameter file ({e})")))?;
    let doc: Value = serde_json::from_str(&text).map_err(|e| Error::input(format!("--params {shown}: not valid JSON ({e})")))?;
    let Value::Object(sections) = doc else {
        return Err(Error::input(format!("--params {shown}: expected an object of sections at the top level")));
    };
    match sections.get("identify") {
        None => Ok(IdentifyParams::default()),
        Some(section) => {
            let params: IdentifyParams = serde_json::from_value(section.clone())
                .map_err(|e| Error::input(format!("--params {shown}: [identify]: {e}")))?;
            params.validate().map_err(|e| Error::input(format!("--params {shown}: [identify]: {e}")))?;
            Ok(params)
        }
    }
}

