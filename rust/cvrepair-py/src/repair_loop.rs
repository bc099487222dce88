//! Bindings of the repair loop's estimators (`cvrepair::repair_loop`): the measured field of a
//! rescan and the under-cut fit. Part frame P, mm; grids as `(phi0, dphi, n_phi, x0, dx, n_x)`.

use numpy::{PyReadonlyArray1, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use cvrepair::grid::CylGrid;
use cvrepair::repair_loop::{self as core_loop, MeasureParams, UndercutFitParams, UndercutSample};

use crate::convert::{array2, points_owned};
use crate::errors::{run_detached, InputError};

type GridTuple = (f64, f64, usize, f64, f64, usize);

fn grid_of(t: GridTuple) -> CylGrid {
    CylGrid { phi0: t.0, dphi: t.1, n_phi: t.2, x0: t.3, dx: t.4, n_x: t.5 }
}

/// The loop's measured field of a rescan on the planning `grid` (a full-turn grid tuple):
/// `points` (N, 3) part frame mm, `deviation_mm` (N,) signed distance from the CAD (mm, +
/// outward), `region` (n_phi, n_x) bool. Returns a dict: `excess_mm`, `smoothed_mm`
/// ((n_phi, n_x) mm) and the floats `threshold_mm`, `noise_mm`, `bias_mm`, `residual_mm3`,
/// `residual_std_mm3`, `region_area_mm2`. Raises InputError for mismatched or non-finite input.
#[pyfunction]
#[pyo3(signature = (grid, points, deviation_mm, region, cell_mm = 1.5, tolerance_mm = 0.1, smooth_cells = true))]
#[allow(clippy::too_many_arguments)]
fn loop_measure_field<'py>(
    py: Python<'py>,
    grid: GridTuple,
    points: PyReadonlyArray2<'_, f64>,
    deviation_mm: PyReadonlyArray1<'_, f64>,
    region: PyReadonlyArray2<'_, bool>,
    cell_mm: f64,
    tolerance_mm: f64,
    smooth_cells: bool,
) -> PyResult<Bound<'py, PyDict>> {
    let g = grid_of(grid);
    if region.shape() != [g.n_phi, g.n_x] {
        return Err(InputError::new_err(format!(
            "loop_measure_field: region has shape {:?}, expected ({}, {}) for the grid",
            region.shape(),
            g.n_phi,
            g.n_x
        )));
    }
    let pts = points_owned(&points, "loop_measure_field points")?;
    let dev: Vec<f64> = deviation_mm.as_array().iter().cloned().collect();
    let reg: Vec<bool> = region.as_array().iter().cloned().collect();
    let params = MeasureParams { cell_mm, tolerance_mm, smooth_cells };
    let f = run_detached(py, "loop_measure_field", move || core_loop::measure_field(&g, &pts, &dev, &reg, &params))?;
    let field = |v: Vec<f64>| array2(py, v, (g.n_phi, g.n_x));
    let d = PyDict::new(py);
    d.set_item("excess_mm", field(f.excess_mm)?)?;
    d.set_item("smoothed_mm", field(f.smoothed_mm)?)?;
    d.set_item("threshold_mm", f.threshold_mm)?;
    d.set_item("noise_mm", f.noise_mm)?;
    d.set_item("bias_mm", f.bias_mm)?;
    d.set_item("residual_mm3", f.residual_mm3)?;
    d.set_item("residual_std_mm3", f.residual_std_mm3)?;
    d.set_item("region_area_mm2", f.region_area_mm2)?;
    Ok(d)
}

/// Robust fit of the robot's under-cut `u = b + g (x - x_ref) + c A` to `samples`, an (M, 4)
/// array of (chip mm^2, axial x mm, under-cut mm, rescan points). Returns a dict with `b_mm`,
/// `g_per_mm`, `c_mm_per_mm2`, `x_ref_mm`, `n_samples`, `rms_mm`, `x_span_mm` (lo, hi).
#[pyfunction]
#[pyo3(signature = (samples, min_spread_mm2 = 0.5, min_spread_x_mm = 10.0, drift = true))]
fn fit_undercut<'py>(
    py: Python<'py>,
    samples: PyReadonlyArray2<'_, f64>,
    min_spread_mm2: f64,
    min_spread_x_mm: f64,
    drift: bool,
) -> PyResult<Bound<'py, PyDict>> {
    if samples.shape()[1] != 4 {
        return Err(InputError::new_err(format!(
            "fit_undercut: samples must be (M, 4) (chip mm^2, x mm, under-cut mm, points), got shape {:?}",
            samples.shape()
        )));
    }
    let mut rows = Vec::with_capacity(samples.shape()[0]);
    for r in samples.as_array().rows() {
        if !(r[3].is_finite() && r[3] >= 1.0 && r[3].fract() == 0.0) {
            return Err(InputError::new_err(format!("fit_undercut: a sample's point count is {}, expected a whole number >= 1", r[3])));
        }
        rows.push(UndercutSample { chip_mm2: r[0], x_mm: r[1], undercut_mm: r[2], n_points: r[3] as usize });
    }
    let params = UndercutFitParams { min_spread_mm2, min_spread_x_mm, drift };
    let m = run_detached(py, "fit_undercut", move || core_loop::fit_undercut(&rows, &params))?;
    let d = PyDict::new(py);
    d.set_item("b_mm", m.b_mm)?;
    d.set_item("g_per_mm", m.g_per_mm)?;
    d.set_item("c_mm_per_mm2", m.c_mm_per_mm2)?;
    d.set_item("x_ref_mm", m.x_ref_mm)?;
    d.set_item("n_samples", m.n_samples)?;
    d.set_item("rms_mm", m.rms_mm)?;
    d.set_item("x_span_mm", m.x_span_mm)?;
    Ok(d)
}

/// Per-cell statistics of `values` at part-frame `points` (N, 3) mm on a full-turn `grid`:
/// `median`, `mean` (trimmed at `k_sigma` robust sigma about each cell's median) as
/// (n_phi, n_x) arrays (NaN where no point falls), `count` (n_phi, n_x) int64 points kept, and
/// `scatter` (the kept points' pooled standard deviation about their cells' means).
#[pyfunction]
#[pyo3(signature = (grid, points, values, k_sigma = 3.5))]
fn binned_cell_stats<'py>(
    py: Python<'py>,
    grid: GridTuple,
    points: PyReadonlyArray2<'_, f64>,
    values: PyReadonlyArray1<'_, f64>,
    k_sigma: f64,
) -> PyResult<Bound<'py, PyDict>> {
    let g = grid_of(grid);
    g.validate().map_err(crate::errors::to_py)?;
    let pts = points_owned(&points, "binned_cell_stats points")?;
    let vals: Vec<f64> = values.as_array().iter().cloned().collect();
    if vals.len() != pts.len() {
        return Err(InputError::new_err(format!("binned_cell_stats: {} points but {} values", pts.len(), vals.len())));
    }
    let (med, trimmed) = run_detached(py, "binned_cell_stats", move || {
        Ok((core_loop::binned_median(&g, &pts, &vals), core_loop::binned_trimmed_mean(&g, &pts, &vals, k_sigma)))
    })?;
    let shape = |v: Vec<f64>| array2(py, v, (g.n_phi, g.n_x));
    let d = PyDict::new(py);
    d.set_item("median", shape(med)?)?;
    d.set_item("mean", shape(trimmed.mean)?)?;
    let count: Vec<i64> = trimmed.count.iter().map(|&n| n as i64).collect();
    d.set_item("count", array2(py, count, (g.n_phi, g.n_x))?)?;
    d.set_item("scatter", trimmed.scatter)?;
    Ok(d)
}

/// Register this file's functions on the module.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(loop_measure_field, m)?)?;
    m.add_function(wrap_pyfunction!(fit_undercut, m)?)?;
    m.add_function(wrap_pyfunction!(binned_cell_stats, m)?)?;
    Ok(())
}
