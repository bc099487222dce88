//! Identify-stage bindings (`cvrepair::identify`): the whole stage, its segmentation on given
//! samples, the scan's sampling and the CAD's sharp edges.
//!
//! Parameters go in and results come out as JSON strings (the `[identify]` section's keys in,
//! `defects.json`'s keys out); per-point and per-cell arrays as numpy. Frames and units as in
//! the core: part frame P, mm, rad. Heavy calls release the GIL.

use numpy::ndarray::{Array2, Array3};
use numpy::{IntoPyArray, PyArray1, PyReadonlyArray1, PyReadonlyArray2, PyReadonlyArray3, PyReadwriteArray2, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use cvrepair::identify::{self as stage, segment::LateralSamples, Cad, DeviationMap, IdentifyParams, ScanCloud};

use crate::convert::{points_slice, transform};
use crate::errors::{run_detached, CvRepairError, InputError};
use crate::mesh::PyMesh;

fn params_from(json: &str) -> PyResult<IdentifyParams> {
    serde_json::from_str(json).map_err(|e| InputError::new_err(format!("identify parameters: {e}")))
}

fn slice1<'a, T: numpy::Element>(a: &'a PyReadonlyArray1<'_, T>, what: &str) -> PyResult<&'a [T]> {
    a.as_slice().map_err(|_| InputError::new_err(format!("{what}: expected a C-contiguous 1-D array")))
}

fn segments_from(a: &PyReadonlyArray3<'_, f64>) -> PyResult<Vec<[[f64; 3]; 2]>> {
    let s = a.shape();
    if s[1] != 2 || s[2] != 3 {
        return Err(InputError::new_err(format!("sharp_edges: expected (E, 2, 3) end points in mm, got shape {s:?}")));
    }
    let v = a.as_array();
    Ok((0..s[0]).map(|e| [[v[[e, 0, 0]], v[[e, 0, 1]], v[[e, 0, 2]]], [v[[e, 1, 0]], v[[e, 1, 1]], v[[e, 1, 2]]]]).collect())
}

/// The deviation map as a dict: `grid` the `(phi0, dphi, n_phi, x0, dx, n_x)` of its CylGrid
/// (`cvrepair_rs.grid.CylGrid.from_native`), the per-cell fields as (n_phi, n_x) arrays.
fn deviation_map_dict<'py>(py: Python<'py>, m: DeviationMap) -> PyResult<Bound<'py, PyDict>> {
    let g = m.grid;
    let shape = (g.n_phi, g.n_x);
    let err = |e: numpy::ndarray::ShapeError| CvRepairError::new_err(format!("internal shape error: {e}"));
    let d = PyDict::new(py);
    d.set_item("grid", (g.phi0, g.dphi, g.n_phi, g.x0, g.dx, g.n_x))?;
    d.set_item("count", Array2::from_shape_vec(shape, m.count).map_err(err)?.into_pyarray(py))?;
    d.set_item("deviation_mm", Array2::from_shape_vec(shape, m.deviation_mm).map_err(err)?.into_pyarray(py))?;
    d.set_item("smoothed_mm", Array2::from_shape_vec(shape, m.smoothed_mm).map_err(err)?.into_pyarray(py))?;
    d.set_item("radius_mm", Array2::from_shape_vec(shape, m.radius_mm).map_err(err)?.into_pyarray(py))?;
    d.set_item("label", Array2::from_shape_vec(shape, m.label).map_err(err)?.into_pyarray(py))?;
    d.set_item("covered", Array2::from_shape_vec(shape, m.covered).map_err(err)?.into_pyarray(py))?;
    Ok(d)
}

fn members_out<'py>(py: Python<'py>, members: Vec<Vec<u32>>) -> Vec<Bound<'py, PyArray1<i64>>> {
    members.into_iter().map(|m| m.into_iter().map(i64::from).collect::<Vec<i64>>().into_pyarray(py)).collect()
}

/// The identify stage on a reconstructed scan (see `cvrepair::identify::identify`).
///
/// `points` (N, 3) float64 C-contiguous, in the prior part frame P' (mm), is moved **in place**
/// into the part frame P; `profile`, `index`, `station` (N,) int32 its provenance; `mesh` the CAD
/// (P, mm); `sharp_edges` (E, 2, 3) the CAD's sharp edges (None: found by the core at the
/// parameters' angle); `cad_name` for messages; `params_json` the `[identify]` section as JSON
/// (`icp` / `min_area_mm2` null = left at the default); `prior` the T_stage_part0 the cloud was
/// built with; `scan_noise_json` copied into `thresholds.scan_noise`.
///
/// Returns a dict: `json` (defects, registration, thresholds, suppressed, warnings as in
/// defects.json), `deviation` (N,) mm, `defect_points` (list of int64 index arrays),
/// `deviation_map` (its CylGrid `grid` tuple; count, deviation_mm, smoothed_mm, radius_mm, label,
/// covered per cell),
/// `n_sign_unreliable`, `timings` (s per phase).
#[pyfunction]
#[pyo3(signature = (points, profile, index, station, mesh, sharp_edges, cad_name, params_json, prior, scan_noise_json=None))]
#[allow(clippy::too_many_arguments)]
fn identify_stage<'py>(
    py: Python<'py>,
    mut points: PyReadwriteArray2<'py, f64>,
    profile: PyReadonlyArray1<'py, i32>,
    index: PyReadonlyArray1<'py, i32>,
    station: PyReadonlyArray1<'py, i32>,
    mesh: &Bound<'py, PyMesh>,
    sharp_edges: Option<PyReadonlyArray3<'py, f64>>,
    cad_name: &str,
    params_json: &str,
    prior: PyReadonlyArray2<'py, f64>,
    scan_noise_json: Option<&str>,
) -> PyResult<Bound<'py, PyDict>> {
    let params = params_from(params_json)?;
    let prior = transform(&prior, "T_stage_part0_prior")?;
    let scan_noise = match scan_noise_json {
        Some(s) => Some(serde_json::from_str(s).map_err(|e| InputError::new_err(format!("scan_noise_json: {e}")))?),
        None => None,
    };
    if points.shape()[1] != 3 || !points.is_c_contiguous() {
        return Err(InputError::new_err(format!(
            "points: expected a writable C-contiguous (N, 3) float64 array in mm, got shape {:?}",
            points.shape()
        )));
    }
    let m = &mesh.get().inner;
    let cad = match &sharp_edges {
        Some(e) => Cad::with_sharp_edges(m, cad_name, segments_from(e)?),
        None => Cad::new(m, cad_name, params.sharp_edge_angle_deg),
    };
    let (prof, idx, sta) = (slice1(&profile, "profile")?, slice1(&index, "index")?, slice1(&station, "station")?);
    let flat = points.as_slice_mut().map_err(|_| InputError::new_err("points: expected a C-contiguous array"))?;
    let rows: &mut [[f64; 3]] = flat.as_chunks_mut::<3>().0;
    let out = run_detached(py, "identify", || {
        stage::identify(ScanCloud { points: rows, profile: prof, index: idx, station: sta }, &cad, &params, &prior, scan_noise)
            .map_err(cvrepair::Error::from)
    })?;
    let json = serde_json::to_string(&out).map_err(|e| CvRepairError::new_err(format!("internal: result not serialisable: {e}")))?;
    let d = PyDict::new(py);
    d.set_item("json", json)?;
    d.set_item("n_sign_unreliable", out.n_sign_unreliable)?;
    let timings = PyDict::new(py);
    for (phase, seconds) in &out.timings_s {
        timings.set_item(*phase, *seconds)?;
    }
    d.set_item("timings", timings)?;
    d.set_item("deviation", out.deviation.into_pyarray(py))?;
    d.set_item("defect_points", members_out(py, out.defect_points))?;
    d.set_item("deviation_map", deviation_map_dict(py, out.deviation_map)?)?;
    Ok(d)
}

/// The stage's segmentation on given lateral samples (`cvrepair::identify::segment`):
/// `points` (N, 3) the registered cloud (P, mm); per lateral sample `lateral_index` (M,) int64
/// into `points`, the closest CAD point's azimuth `phi` (rad, [0, 2 pi)), `x` (mm), `r` (mm) and the
/// point's deviation `dev` (mm); `n_usable` the points with a reliable sign; `spacing_mm`;
/// `cell_mm` (None: 2 spacing unless the parameters give grid_mm); `sharp_edge_samples` (K, 3).
/// Returns `json` (defects, suppressed, thresholds), `defect_points`, `deviation_map` as `identify_stage`.
#[pyfunction]
#[pyo3(signature = (points, lateral_index, phi, x, r, dev, n_usable, params_json, spacing_mm, cell_mm, sharp_edge_samples))]
#[allow(clippy::too_many_arguments)]
fn identify_segment<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<'py, f64>,
    lateral_index: PyReadonlyArray1<'py, i64>,
    phi: PyReadonlyArray1<'py, f64>,
    x: PyReadonlyArray1<'py, f64>,
    r: PyReadonlyArray1<'py, f64>,
    dev: PyReadonlyArray1<'py, f64>,
    n_usable: usize,
    params_json: &str,
    spacing_mm: f64,
    cell_mm: Option<f64>,
    sharp_edge_samples: PyReadonlyArray2<'py, f64>,
) -> PyResult<Bound<'py, PyDict>> {
    let params = params_from(params_json)?;
    let pts = points_slice(&points, "points")?.as_chunks::<3>().0;
    let edges: &[[f64; 3]] = if sharp_edge_samples.shape()[0] == 0 {
        &[]
    } else {
        points_slice(&sharp_edge_samples, "sharp_edge_samples")?.as_chunks::<3>().0
    };
    let li = slice1(&lateral_index, "lateral_index")?;
    if let Some(bad) = li.iter().find(|v| **v < 0 || **v as usize >= pts.len()) {
        return Err(InputError::new_err(format!("lateral_index: {bad} outside the {} points", pts.len())));
    }
    let lateral = LateralSamples {
        index: li.iter().map(|&v| v as u32).collect(),
        phi: slice1(&phi, "phi")?.to_vec(),
        x: slice1(&x, "x")?.to_vec(),
        r: slice1(&r, "r")?.to_vec(),
        dev: slice1(&dev, "dev")?.to_vec(),
    };
    let n = lateral.index.len();
    if lateral.phi.len() != n || lateral.x.len() != n || lateral.r.len() != n || lateral.dev.len() != n {
        return Err(InputError::new_err("identify_segment: lateral_index, phi, x, r and dev must have one value per sample"));
    }
    let mut seg = run_detached(py, "identify_segment", || {
        stage::segment::segment_turned(pts, lateral, n_usable, &params, spacing_mm, cell_mm, edges).map_err(cvrepair::Error::from)
    })?;
    let doc = serde_json::json!({"defects": seg.defects, "suppressed": seg.suppressed, "thresholds": seg.thresholds});
    let d = PyDict::new(py);
    d.set_item("json", doc.to_string())?;
    d.set_item("defect_points", members_out(py, std::mem::take(&mut seg.defect_points)))?;
    d.set_item("deviation_map", deviation_map_dict(py, seg.deviation_map)?)?;
    Ok(d)
}

/// The sample steps of a line scan (`cvrepair::identify::sampling::scan_sampling`): `points`
/// (N, 3) in P (mm), `profile`, `index`, `station` (N,) int32. Returns a dict of the four steps, mm.
#[pyfunction]
fn scan_sampling<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<'py, f64>,
    profile: PyReadonlyArray1<'py, i32>,
    index: PyReadonlyArray1<'py, i32>,
    station: PyReadonlyArray1<'py, i32>,
) -> PyResult<Bound<'py, PyDict>> {
    let pts = points_slice(&points, "points")?.as_chunks::<3>().0;
    let (p, i, s) = (slice1(&profile, "profile")?, slice1(&index, "index")?, slice1(&station, "station")?);
    if p.len() != pts.len() || i.len() != pts.len() || s.len() != pts.len() {
        return Err(InputError::new_err("scan_sampling: profile, index and station need one value per point"));
    }
    let out = run_detached(py, "scan_sampling", || Ok(stage::sampling::scan_sampling(pts, p, i, s)))?;
    let d = PyDict::new(py);
    d.set_item("step_phi_mm", out.step_phi_mm)?;
    d.set_item("step_x_mm", out.step_x_mm)?;
    d.set_item("step_index_mm", out.step_index_mm)?;
    d.set_item("step_profile_mm", out.step_profile_mm)?;
    Ok(d)
}

/// (E, 2, 3) end points (mesh frame, mm) of the edges of `mesh` whose faces turn by more than
/// `angle_deg` (`cvrepair::identify::edges::sharp_edge_segments`).
#[pyfunction]
fn sharp_edge_segments<'py>(py: Python<'py>, mesh: &Bound<'py, PyMesh>, angle_deg: f64) -> PyResult<Bound<'py, numpy::PyArray3<f64>>> {
    let m = &mesh.get().inner;
    let seg = run_detached(py, "sharp_edge_segments", || Ok(stage::edges::sharp_edge_segments(m, angle_deg)))?;
    let n = seg.len();
    let flat: Vec<f64> = seg.into_iter().flat_map(|s| s.into_iter().flatten()).collect();
    Array3::from_shape_vec((n, 2, 3), flat)
        .map(|a| a.into_pyarray(py))
        .map_err(|e| CvRepairError::new_err(format!("internal shape error: {e}")))
}

/// Register this domain's functions on the module.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(identify_stage, m)?)?;
    m.add_function(wrap_pyfunction!(identify_segment, m)?)?;
    m.add_function(wrap_pyfunction!(scan_sampling, m)?)?;
    m.add_function(wrap_pyfunction!(sharp_edge_segments, m)?)?;
    Ok(())
}
