//! The position of a non-cross-section mount along the rotation axis, measured on the standard's
//! axial datum (docs/calibration.md, "The position along the axis").
//!
//! A plain standard cylinder shows where along the axis a longitudinal scanner sits only through
//! the standard's tilt alpha_rc, so [`other_mount`](super::other_mount) holds it with the
//! `axial_prior_mm` prior. When the standard's CAD meridian has sloped segments (a chamfer, a
//! groove's flank), they are masked out of the cylinder fit (their extent along x_P plus
//! `MASK_PRIOR_STD` prior stds and one point pitch), the mount is fitted, the datum located with
//! that pose ([`crate::axial_datum`]) and the mount re-fitted with its nominal moved along x_S to
//! the datum's position and the datum's std as the axial prior (the Gaussian update of the
//! cylinder fit by the datum's measurement), at most `REFITS` times, until the datum moves by
//! less than `CONVERGED_STD` of its std. The datum's std adds to its noise std what the
//! calibrated chain puts on every datum point's radius (radius, trace height and trace angle
//! over the lever), divided by the flank's slope. Frames per CONVENTIONS (L, T, S, P); mm.

use nalgebra::{DMatrix, Matrix4, Vector4};
use serde::Serialize;

use crate::axial_datum::{locate_axial_datum, AxialDatumFit, AxialDatumParams, Meridian};
use crate::calibrate::error::{py, CalibrateError};
use crate::calibrate::other_mount::{calibrate_other_mount, OtherMount};
use crate::calibrate::propagate::Figures;
use crate::calibrate::{CalibrateParams, Grid, ScanMeta};
use crate::error::{Error, Result};
use crate::frames::{invert_rigid, laser_to_frame, Frame, FrameChain, ProfileGrid, Reconstruction};

/// Refits of the mount with the datum's position at most (the datum is re-measured with each).
const REFITS: usize = 4;
/// The refits stop once the datum moves by less than this fraction of its std.
const CONVERGED_STD: f64 = 0.1;
/// Axial extent added on each side of a sloped segment when masking it out of the cylinder fit,
/// in units of the mount's axial prior (its 3 std), plus one point pitch.
const MASK_PRIOR_STD: f64 = 3.0;

/// The datum's measurement (`mounts[m].axial_position.datum` of calibration.json), mm.
#[derive(Debug, Clone, Serialize)]
pub struct DatumRecord {
    /// x_S of the laser origin the datum puts the mount at, mm.
    pub x_S_mm: f64,
    /// Its std: the fit's noise std and the chain's systematic part, mm.
    pub x_S_mm_std: f64,
    /// The last located shift along the axis, mm.
    pub shift_mm: f64,
    /// Its std from the flank points' noise, mm.
    pub shift_std_noise_mm: f64,
    /// What the calibrated chain puts on every datum point's radius, mm.
    pub systematic_radial_mm: f64,
    /// That over the flank's slope, mm along the axis.
    pub systematic_shift_mm: f64,
    /// The datum fit.
    pub fit: AxialDatumFit,
    /// The sloped segments (x0, x1) along x_P, mm.
    pub zones_x_P_mm: Vec<(f64, f64)>,
    /// Axial margin masked on each side of them in the cylinder fit, mm.
    pub masked_margin_mm: f64,
}

/// `mounts[m].axial_position` of calibration.json: x_S of the laser origin (station 0, mm) with
/// its std, and whether it was measured (an axial datum) or only held by the prior.
#[derive(Debug, Clone, Serialize)]
pub struct AxialPosition {
    /// x_S of the laser origin, mm.
    pub x_S_mm: f64,
    /// Its std, mm.
    pub x_S_mm_std: f64,
    /// Measured on an axial datum.
    pub measured: bool,
    /// Where the position comes from, in words.
    pub source: String,
    /// The datum's measurement, when measured.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub datum: Option<DatumRecord>,
}

/// The sloped segments (x0, x1) of a meridian along x_P (mm) where it is not the cylinder of
/// its largest radius (the outer half only: the end faces are not datum), and that radius.
fn datum_zones(meridian: &Meridian) -> (Vec<(f64, f64)>, f64) {
    let (x, r) = (&meridian.x_mm, &meridian.r_mm);
    let big_r = r.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    let off: Vec<bool> = r.iter().map(|v| (v - big_r).abs() > 1e-3).collect();
    let zones = (1..x.len())
        .filter(|&i| (off[i] || off[i - 1]) && r[i - 1] > 0.5 * big_r && r[i] > 0.5 * big_r)
        .map(|i| (x[i - 1], x[i]))
        .collect();
    (zones, big_r)
}

/// x_S of a laser frame's origin, mm.
fn x_stage(t_table_stage: &Matrix4<f64>, t_table_laser: &Matrix4<f64>) -> f64 {
    (invert_rigid(t_table_stage) * t_table_laser)[(0, 3)]
}

/// Every valid point of `grid` (its f32 grids `x32`, `z32`) in the part frame with the chain.
fn reconstruct(
    grid: &Grid,
    x32: &[f32],
    poses: &[Matrix4<f64>],
    t_table_stage: &Matrix4<f64>,
    t_stage_part0: &Matrix4<f64>,
) -> Result<Reconstruction> {
    let station: Vec<i32> = grid.station.iter().map(|&s| s as i32).collect();
    let pg = ProfileGrid::new(x32, grid.z32, grid.m, grid.p, &grid.theta, &station)?;
    let chain = FrameChain::new(poses.to_vec(), *t_table_stage, *t_stage_part0)?;
    laser_to_frame(&pg, &chain, Frame::Part)
}

/// `grid` with other x values (`x32`, NaN = invalid) and nominal poses.
fn variant<'b>(grid: &Grid<'b>, x32: &'b [f32], poses: Vec<Matrix4<f64>>) -> Grid<'b> {
    Grid {
        label: grid.label.clone(),
        x: x32.iter().map(|&v| v as f64).collect(),
        z: grid.z.clone(),
        x32,
        z32: grid.z32,
        m: grid.m,
        p: grid.p,
        theta: grid.theta.clone(),
        station: grid.station.clone(),
        poses_nominal: poses,
    }
}

/// How messages name the scan: its archive, or its mount when in memory.
fn scan_label(meta: &ScanMeta) -> String {
    if meta.archive.is_empty() { format!("the '{}' scan", meta.mount) } else { meta.archive.clone() }
}

fn py_zones(zones: &[(f64, f64)]) -> String {
    let z: Vec<String> = zones.iter().map(|(a, b)| format!("({}, {})", py(*a), py(*b))).collect();
    format!("[{}]", z.join(", "))
}

fn reason_of<E: Serialize>(e: &E) -> String {
    serde_json::to_value(e).ok().and_then(|v| v.get("reason").and_then(|r| r.as_str().map(String::from))).unwrap_or_default()
}

/// The result of [`calibrate_mount_with_datum`]: the final mount fit, the datum's measurement
/// (None: not measured) and a note saying why a present datum was not located ("" otherwise).
pub(crate) struct MountWithDatum {
    pub mount: OtherMount,
    pub datum: Option<DatumRecord>,
    pub note: String,
}

/// Calibrate a non-cross-section mount (`grid`, `meta`) against the cylinder of the
/// cross-section (`t_table_stage`, `t_stage_part0`, calibrated radius `radius_mm` with std
/// `radius_std_mm`, covariance `cylinder_cov`), measuring its position along the axis on the
/// standard's axial datum when `meta.standard_meridian` has sloped segments (module docs). When
/// the datum cannot be located with the first fit, the mount keeps its prior and the note says
/// why; lost after a refit, it is a refusal.
#[allow(clippy::too_many_arguments)]
pub(crate) fn calibrate_mount_with_datum(
    grid: &Grid,
    meta: &ScanMeta,
    t_table_stage: &Matrix4<f64>,
    t_stage_part0: &Matrix4<f64>,
    radius_mm: f64,
    radius_std_mm: f64,
    params: &CalibrateParams,
    cylinder_cov: &DMatrix<f64>,
    alpha_rc_held: bool,
    noise_mm: impl Fn() -> Result<f64>,
) -> Result<MountWithDatum> {
    let fit_mount = |g: &Grid, axial_prior_mm: f64| {
        let p = CalibrateParams { axial_prior_mm, ..params.clone() };
        calibrate_other_mount(g, t_table_stage, t_stage_part0, radius_mm, &p, cylinder_cov, alpha_rc_held)
    };
    let meridian = match &meta.standard_meridian {
        Some(m) => m,
        None => return Ok(MountWithDatum { mount: fit_mount(grid, params.axial_prior_mm)?, datum: None, note: String::new() }),
    };
    let (mx, mr) = (&meridian.x_mm, &meridian.r_mm);
    if mx.len() < 2
        || mx.len() != mr.len()
        || mx.windows(2).any(|w| !(w[1] > w[0]))
        || mx.iter().chain(mr).any(|v| !v.is_finite())
        || mr.iter().any(|&v| v < 0.0)
    {
        return Err(Error::input(format!(
            "{}: standard_meridian has {} positions and {} radii; expected at least 2 strictly increasing finite x_P \
             positions (mm) with one finite radius >= 0 each",
            grid.label,
            mx.len(),
            mr.len()
        )));
    }
    if let Some(p) = meta.x_pitch_mm {
        if !(p.is_finite() && p > 0.0) {
            return Err(Error::input(format!("{}: x_pitch_mm = {p}; expected a positive point pitch in mm", grid.label)));
        }
    }
    let (zones, radius_cad_mm) = datum_zones(meridian);
    if zones.is_empty() {
        return Ok(MountWithDatum { mount: fit_mount(grid, params.axial_prior_mm)?, datum: None, note: String::new() });
    }
    let noise = noise_mm()?;
    let axial_prior = params.axial_prior_mm;
    let margin = MASK_PRIOR_STD * axial_prior.max(0.0) + meta.x_pitch_mm.unwrap_or(1.0);
    // The datum zone is masked with the nominal pose (the only one known before the fit).
    let rec = reconstruct(grid, grid.x32, &grid.poses_nominal, t_table_stage, t_stage_part0)?;
    let mut masked_x: Vec<f32> = grid.x32.iter().zip(grid.z32).map(|(&x, &z)| if x.is_finite() && z.is_finite() { x } else { f32::NAN }).collect();
    for (q, (&prof, &idx)) in rec.points.iter().zip(rec.profile.iter().zip(&rec.index)) {
        if zones.iter().any(|&(x0, x1)| q[0] >= x0 - margin && q[0] <= x1 + margin) {
            masked_x[prof as usize * grid.p + idx as usize] = f32::NAN;
        }
    }
    let fit_grid = variant(grid, &masked_x, grid.poses_nominal.clone());
    let mut out = fit_mount(&fit_grid, axial_prior)?;
    let dparams = AxialDatumParams { search_mm: (MASK_PRIOR_STD * axial_prior).max(2.0), ..AxialDatumParams::default() };
    let mut nominal = grid.poses_nominal.clone();
    let axis_t = t_table_stage.fixed_view::<3, 1>(0, 0).into_owned();
    let mut record: Option<DatumRecord> = None;
    for _ in 0..REFITS {
        let tl: Vec<Matrix4<f64>> = out.vals["T_table_laser"].chunks(16).map(Matrix4::from_row_slice).collect();
        let rec = reconstruct(grid, grid.x32, &tl, t_table_stage, t_stage_part0)?;
        let xs: Vec<f64> = rec.points.iter().map(|q| q[0]).collect();
        let rs: Vec<f64> = rec.points.iter().map(|q| q[1].hypot(q[2])).collect();
        let prof: Vec<i64> = rec.profile.iter().map(|&p| p as i64).collect();
        let loc = match locate_axial_datum(&xs, &rs, &prof, meridian, radius_mm - radius_cad_mm, noise, &dparams) {
            Ok(l) => l,
            Err(e) if record.is_none() => {
                let note = format!(
                    "{}: the standard's axial datum (its CAD's sloped segments {} mm along x_P) was not located ({}: {}); the \
                     mount's position along the axis stays at its prior (axial_prior_mm = {} mm)",
                    scan_label(meta),
                    py_zones(&zones),
                    reason_of(&e),
                    e,
                    py(axial_prior)
                );
                return Ok(MountWithDatum { mount: out, datum: None, note });
            }
            Err(e) => {
                return Err(CalibrateError::AxialDatumLost { label: scan_label(meta), datum_reason: reason_of(&e), detail: e.to_string() }
                    .into())
            }
        };
        let lever = invert_rigid(&tl[0]) * t_table_stage * Vector4::new(zones[0].1, 0.0, 0.0, 1.0);
        let (h, a) = (out.std["trace_height_mm"][0], out.std["trace_angle_deg"][0].to_radians() * lever.x.abs());
        let sys_r = (radius_std_mm.powi(2) + h * h + a * a).sqrt();
        let slope = loc
            .flanks
            .iter()
            .filter(|f| f.n_points > 0)
            .map(|f| (f.r1_mm - f.r0_mm).abs() / (f.x1_mm - f.x0_mm))
            .fold(f64::INFINITY, f64::min);
        let sys_x = sys_r / slope;
        let std_x = loc.shift_std_mm.hypot(sys_x);
        let x_target = x_stage(t_table_stage, &tl[0]) + loc.shift_mm;
        let first = record.is_none();
        let shift = loc.shift_mm;
        record = Some(DatumRecord {
            x_S_mm: x_target,
            x_S_mm_std: std_x,
            shift_mm: shift,
            shift_std_noise_mm: loc.shift_std_mm,
            systematic_radial_mm: sys_r,
            systematic_shift_mm: sys_x,
            fit: loc,
            zones_x_P_mm: zones.clone(),
            masked_margin_mm: margin,
        });
        if !first && shift.abs() < CONVERGED_STD * std_x {
            break;
        }
        // The fit's axial prior is about its start pose, and its rotations (about a pivot on the
        // axis) move the laser origin along the axis too (its height times the pitch), so the
        // start is put at the datum's position first, then moved by what the datum still measures.
        let step = if first { x_target - x_stage(t_table_stage, &nominal[0]) } else { shift };
        for t in nominal.iter_mut() {
            for r in 0..3 {
                t[(r, 3)] += step * axis_t[r];
            }
        }
        out = fit_mount(&variant(grid, &masked_x, nominal.clone()), std_x)?;
    }
    let d = record.as_ref().expect("the first datum location either returned or recorded");
    let text = format!(
        " (measured on the standard's axial datum: {:.4} +- {:.4} mm, the fit's prior about it)",
        d.x_S_mm, d.x_S_mm_std
    );
    for f in out.free.iter_mut() {
        if f.contains("along x_S") {
            let head = f.split(" (prior").next().unwrap_or("").to_string();
            *f = head + &text;
        }
    }
    Ok(MountWithDatum { mount: out, datum: record, note: String::new() })
}

/// The mount's `axial_position` from its final pose (`t_table_laser` station 0, element std
/// `x_std_mm` of its x_T translation, mm) and the datum's measurement (None: held by the prior).
pub(crate) fn axial_record(
    t_table_stage: &Matrix4<f64>,
    t_table_laser: &Matrix4<f64>,
    x_std_mm: f64,
    datum: Option<DatumRecord>,
    axial_prior_mm: f64,
) -> AxialPosition {
    let source = if datum.is_none() {
        format!(
            "prior axial_prior_mm = {} mm about nominal; a plain standard cylinder shows the position only through its tilt alpha_rc",
            py(axial_prior_mm)
        )
    } else {
        "axial datum on the standard (sloped segment of its CAD meridian), located in this scan".to_string()
    };
    AxialPosition {
        x_S_mm: x_stage(t_table_stage, t_table_laser),
        x_S_mm_std: x_std_mm,
        measured: datum.is_some(),
        source,
        datum,
    }
}

/// Std (mm) of the cross-section plane's crossing of the rotation axis along x_S, which the gauge
/// holds at nominal (`t_table_laser_nominal`, station 0): a cylinder shows no axial position, so a
/// mount rotation of the cross-section laser about its in-plane axis (tolerance `tilt_prior_deg`,
/// deg; the widened prior where the data put the tilt outside it) moves the crossing by the lever from the laser origin to the axis times that angle,
/// unseen. The fit's tilt turns the plane about a pivot on the axis and leaves the crossing where
/// it was. Every position along the axis that no datum measures is relative to that crossing.
/// The slide's translation along the axis is taken as given (the nominal station positions).
pub(crate) fn gauge_axial_std_mm(t_table_stage: &Matrix4<f64>, t_table_laser_nominal: &Matrix4<f64>, tilt_prior_deg: f64) -> f64 {
    let t_s_l = invert_rigid(t_table_stage) * t_table_laser_nominal;
    let lever = t_s_l[(1, 3)].hypot(t_s_l[(2, 3)]);
    lever * tilt_prior_deg.to_radians()
}

/// Add `gauge_mm` (std, mm) in quadrature to the x_T translation std of every station's
/// `T_table_laser` in `std` (element-wise 4x4 stds, row-major, stacked): the axis runs along x_T
/// to within the stage's tilt.
pub(crate) fn add_gauge_axial_std(std: &mut Figures, gauge_mm: f64) {
    if let Some(t) = std.get_mut("T_table_laser") {
        for k in 0..t.len() / 16 {
            t[16 * k + 3] = t[16 * k + 3].hypot(gauge_mm);
        }
    }
}

/// The calibration note when a mount's axial position is not measured.
pub(crate) fn axial_note(mount: &str, rec: &AxialPosition) -> String {
    format!(
        "{mount}: the position along the rotation axis is not measured (the standard has no axial datum in view): its std is \
         {:.2} mm, and every position along x_P reconstructed from this mount (identify's defect centroids) is uncertain by \
         that much; a standard with a chamfer or groove flank in its CAD measures it",
        rec.x_S_mm_std
    )
}
