//! Bindings of `cvrepair::noise`: a scan's depth noise, lateral jitter and pitch from its data.


use numpy::{Element, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

use crate::convert::row_major;
use crate::errors::{run_detached, InputError};

fn grid<'py, T: Element>(
    obj: &Bound<'py, PyAny>,
    what: &str,
) -> PyResult<Option<PyReadonlyArrayDyn<'py, T>>> {
    match obj.extract::<PyReadonlyArrayDyn<'py, T>>() {
        Ok(a) if a.ndim() == 2 => Ok(Some(a)),
        Ok(a) => Err(InputError::new_err(format!(
            "{what}: expected an (M, P) array, got shape {:?}",
            a.shape()
        ))),
        Err(_) => Ok(None),
    }
}

/// The estimate for one element type of the profile arrays (float32 as archives store them, or
/// float64), with the GIL released.
fn estimate_typed<T: Element + Copy + Into<f64> + Send + Sync>(
    py: Python<'_>,
    xa: &PyReadonlyArrayDyn<'_, T>,
    za: &PyReadonlyArrayDyn<'_, T>,
    station: &[u32],
    n_stations: usize,
    quantum_mm: f64,
) -> PyResult<cvrepair::noise::ScanNoise> {
    let (m, p) = (xa.shape()[0], xa.shape()[1]);
    if za.shape() != xa.shape() {
        return Err(InputError::new_err(format!("x has shape {:?} but z has {:?}", xa.shape(), za.shape())));
    }
    let (xs, zs) = (row_major(xa), row_major(za));
    run_detached(py, "estimate_noise", || {
        cvrepair::noise::estimate_noise(&xs, &zs, m, p, station, n_stations, quantum_mm)
    })
}

fn estimate_dict<'py>(
    py: Python<'py>,
    e: &cvrepair::noise::NoiseEstimate,
) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("depth_noise_mm", e.depth_noise_mm)?;
    d.set_item("depth_measured_mm", e.depth_measured_mm)?;
    d.set_item("lateral_jitter_mm", e.lateral_jitter_mm)?;
    d.set_item("pitch_mm", e.pitch_mm)?;
    d.set_item("n_depth", e.n_depth)?;
    d.set_item("n_lateral", e.n_lateral)?;
    d.set_item("excluded_fraction", e.excluded_fraction)?;
    Ok(d)
}

/// Depth noise, lateral jitter and pitch (mm, laser frame) of profiles `x`, `z` ((M, P)
/// float32 or float64, NaN = invalid), for the whole scan and per station (`station` (M,)
/// int32 in `0..n_stations`), from fourth-difference residuals along each profile with a
/// robust (MAD, exclusion, trimmed variance) scale. `quantum_mm`: the depth quantisation step
/// (the scan's `z_resolution_mm`; 0 = none): the depth noise is at least `quantum / sqrt(12)`.
/// Returns `{"scan": {...}, "per_station": [{...} | None, ...]}` with keys `depth_noise_mm`,
/// `depth_measured_mm`, `lateral_jitter_mm`, `pitch_mm`, `n_depth`, `n_lateral`,
/// `excluded_fraction`. Parallel, GIL released.
#[pyfunction]
#[pyo3(signature = (x, z, station, n_stations, quantum_mm = 0.0))]
fn estimate_noise<'py>(
    py: Python<'py>,
    x: &Bound<'py, PyAny>,
    z: &Bound<'py, PyAny>,
    station: &Bound<'py, PyAny>,
    n_stations: usize,
    quantum_mm: f64,
) -> PyResult<Bound<'py, PyDict>> {
    let st = station
        .extract::<PyReadonlyArrayDyn<'py, i32>>()
        .map_err(|_| {
            InputError::new_err("station: expected an (M,) int32 array (one per profile)")
        })?;
    let st: Vec<u32> = row_major(&st)
        .iter()
        .enumerate()
        .map(|(i, &s)| {
            u32::try_from(s)
                .map_err(|_| InputError::new_err(format!("station[{i}] = {s}; expected >= 0")))
        })
        .collect::<PyResult<_>>()?;
    let expect =
        "an (M, P) float32 or float64 array of laser coordinates in mm (x and z the same dtype)";
    let result = if let (Some(xa), Some(za)) = (grid::<f32>(x, "x")?, grid::<f32>(z, "z")?) {
        estimate_typed(py, &xa, &za, &st, n_stations, quantum_mm)?
    } else if let (Some(xa), Some(za)) = (grid::<f64>(x, "x")?, grid::<f64>(z, "z")?) {
        estimate_typed(py, &xa, &za, &st, n_stations, quantum_mm)?
    } else {
        return Err(InputError::new_err(format!("x, z: expected {expect}")));
    };
    let out = PyDict::new(py);
    out.set_item("scan", estimate_dict(py, &result.scan)?)?;
    let per = PyList::empty(py);
    for g in &result.per_group {
        match g {
            Some(e) => per.append(estimate_dict(py, e)?)?,
            None => per.append(py.None())?,
        }
    }
    out.set_item("per_station", per)?;
    Ok(out)
}

/// Register the noise functions on the module.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(estimate_noise, m)?)?;
    Ok(())
}
