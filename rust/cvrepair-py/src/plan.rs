//! The plan stage (`cvrepair::plan`): height field from defect points, the planned path with its
//! checks, robot-frame passes and feed, and its files. Part frame P for points, the grid and the
//! CAD; robot frame R in the schedule; mm, rad, s. Parameters cross as the `[plan]` section's JSON.

use numpy::ndarray::Array1;
use numpy::{IntoPyArray, PyArray2, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

use cvrepair::grid::{CylGrid, HeightField};
use cvrepair::plan::{self, CellFrames, PlanParams, PlannedPath};

use crate::convert::{array2, parse_params, points_out, points_owned as rows3, transform};
use crate::errors::{run_detached, CvRepairError, InputError};
use crate::mesh::PyMesh;
use crate::planning::{obstacle_from, pass_dict, report_dict, PassKeys};

type GridTuple = (f64, f64, usize, f64, f64, usize);

fn grid_tuple(g: &CylGrid) -> GridTuple {
    (g.phi0, g.dphi, g.n_phi, g.x0, g.dx, g.n_x)
}

fn field_array<'py>(py: Python<'py>, g: &CylGrid, v: &[f64]) -> PyResult<Bound<'py, PyArray2<f64>>> {
    array2(py, v.to_vec(), (g.n_phi, g.n_x))
}

fn frames_from(
    t_robot_table: &PyReadonlyArray2<'_, f64>,
    t_table_stage: &PyReadonlyArray2<'_, f64>,
    t_stage_part0: &PyReadonlyArray2<'_, f64>,
) -> PyResult<CellFrames> {
    Ok(CellFrames {
        t_robot_table: transform(t_robot_table, "T_robot_table")?,
        t_table_stage: transform(t_table_stage, "T_table_stage")?,
        t_stage_part0: transform(t_stage_part0, "T_stage_part0")?,
    })
}

/// A planned, checked and scheduled path (`cvrepair::plan::PlannedPath`), kept native; its
/// passes, links and files are read through the methods.
#[pyclass(name = "PlannedPath", module = "cvrepair_rs._native", frozen)]
pub struct PyPlannedPath {
    inner: PlannedPath,
}

#[pymethods]
impl PyPlannedPath {
    /// Passes in cutting order: dicts with `layer`, `finishing`, `line`, `theta_rad` (stage),
    /// `phi_rad` (part azimuth), `points_mm` (N, 3, P), `axis` (3,, P), `kinds`, `points_R_mm`
    /// (N, 3, R), `axes_R` (N, 3), `feed_dir_R` (3,), `feed_mm_min` (N,), `time_s` (N,, from the
    /// pass start) and `schedule` (`total_time_s`, `iterations`, `status`).
    fn passes<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyList>> {
        let out = PyList::empty(py);
        for q in &self.inner.passes {
            let keys = PassKeys { layer: q.layer, finishing: q.finishing, line: q.line, theta: q.theta, phi: q.phi };
            let d = pass_dict(py, keys, &q.points_p, q.axis_p, &q.kinds)?;
            d.set_item("points_R_mm", points_out(py, q.points_r.clone())?)?;
            d.set_item("axes_R", points_out(py, vec![q.axis_r; q.points_r.len()])?)?;
            d.set_item("feed_dir_R", Array1::from_vec(q.feed_dir_r.to_vec()).into_pyarray(py))?;
            d.set_item("feed_mm_min", Array1::from_vec(q.feed_mm_min.clone()).into_pyarray(py))?;
            d.set_item("time_s", Array1::from_vec(q.time_s.clone()).into_pyarray(py))?;
            let s = PyDict::new(py);
            s.set_item("total_time_s", q.total_time_s)?;
            s.set_item("iterations", q.iterations)?;
            s.set_item("status", q.status.clone())?;
            d.set_item("schedule", s)?;
            out.append(d)?;
        }
        Ok(out)
    }

    /// Links (approach, between passes, final retract): dicts with `from_pass`, `to_pass` (-1 for
    /// none), `points_mm` (N, 3, P), `theta_rad` (N,), `points_R_mm`, `axes_R` (N, 3, R),
    /// `segment_time_s` (N - 1,), `time_s`, `feed_dir_R`.
    fn links<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyList>> {
        let out = PyList::empty(py);
        for l in &self.inner.links {
            let d = PyDict::new(py);
            d.set_item("from_pass", l.from_pass.map_or(-1, |v| v as i64))?;
            d.set_item("to_pass", l.to_pass.map_or(-1, |v| v as i64))?;
            d.set_item("points_mm", points_out(py, l.points_p.clone())?)?;
            d.set_item("theta_rad", Array1::from_vec(l.theta.clone()).into_pyarray(py))?;
            d.set_item("points_R_mm", points_out(py, l.points_r.clone())?)?;
            d.set_item("axes_R", points_out(py, l.axes_r.clone())?)?;
            d.set_item("segment_time_s", Array1::from_vec(l.segment_time_s.clone()).into_pyarray(py))?;
            d.set_item("time_s", l.time_s)?;
            d.set_item("feed_dir_R", Array1::from_vec(l.feed_dir_r.to_vec()).into_pyarray(py))?;
            out.append(d)?;
        }
        Ok(out)
    }

    /// The generator's figures: `max_gouge_mm`, `max_remaining_mm`, `uncovered_cells`,
    /// `layer_heights_mm`, `roughing_stepover_rad`, `finishing_stepover_rad`, `safe_radius_mm`,
    /// `remaining_mm` (n_phi, n_x).
    fn report<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        report_dict(py, &self.inner.path, &self.inner.height_field.grid)
    }

    /// The height field planned (after the seam roll): `(grid, nominal_radius_mm, excess_mm)`.
    #[allow(clippy::type_complexity)]
    fn height_field<'py>(&self, py: Python<'py>) -> PyResult<(GridTuple, Bound<'py, PyArray2<f64>>, Bound<'py, PyArray2<f64>>)> {
        let hf = &self.inner.height_field;
        Ok((grid_tuple(&hf.grid), field_array(py, &hf.grid, &hf.nominal_radius)?, field_array(py, &hf.grid, &hf.excess)?))
    }

    /// The checks as JSON (`gouge`, `coverage`, `collision`).
    fn checks_json(&self) -> PyResult<String> {
        serde_json::to_string(&self.inner.checks).map_err(|e| CvRepairError::new_err(format!("checks: {e}")))
    }

    /// Passes + links (s).
    #[getter]
    fn cycle_time_s(&self) -> f64 {
        self.inner.cycle_time_s
    }

    /// `toolpath.json` as a JSON string.
    fn toolpath_json(&self) -> PyResult<String> {
        serde_json::to_string(&plan::export::toolpath_json(&self.inner)).map_err(|e| CvRepairError::new_err(format!("toolpath.json: {e}")))
    }

    /// RS-274 program (LinuxCNC): robot-frame TCP, stage angle A in degrees.
    fn gcode(&self) -> String {
        plan::export::gcode(&self.inner)
    }

    /// CSV of robot TCP poses.
    fn tcp_csv(&self) -> String {
        plan::export::tcp_csv(&self.inner)
    }
}

/// Height field of the excess seen in `points` (N, 3, part frame, mm) over the nominal radius of
/// `cad` on a grid covering the bbox plus cutter, lead and margin. Returns
/// `(grid, nominal_radius_mm, excess_mm)`, `grid = (phi0, dphi, n_phi, x0, dx, n_x)`.
#[pyfunction]
#[allow(clippy::type_complexity)]
fn plan_height_field_from_points<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<'py, f64>,
    cad: &PyMesh,
    bbox_min_mm: [f64; 3],
    bbox_max_mm: [f64; 3],
    params_json: &str,
) -> PyResult<(GridTuple, Bound<'py, PyArray2<f64>>, Bound<'py, PyArray2<f64>>)> {
    let pts = rows3(&points, "defect points")?;
    let p = parse_params::<PlanParams>(params_json, "plan params")?;
    let m = &cad.inner;
    let hf = run_detached(py, "plan_height_field_from_points", || plan::height_field_from_points(&pts, m, bbox_min_mm, bbox_max_mm, &p))?;
    Ok((grid_tuple(&hf.grid), field_array(py, &hf.grid, &hf.nominal_radius)?, field_array(py, &hf.grid, &hf.excess)?))
}

/// Plan, check and schedule the repair of the excess in a height field (part frame): `grid`,
/// `nominal_radius_mm` and `excess_mm` (n_phi, n_x); `cad` the nominal part; the three cell
/// transforms (4x4); `params_json` the `[plan]` section as JSON; `obstacles` extra bodies (dicts:
/// `name`, `frame`, `pose`, a shape); `cad_x_range_mm` the CAD's axial extent (None: its
/// vertices'). Raises the stage's refusals (`PlanningError` with `.reason`, e.g.
/// `nothing_to_cut`), PlanningError, InputError.
#[pyfunction]
#[pyo3(signature = (grid, nominal_radius_mm, excess_mm, cad, T_robot_table, T_table_stage, T_stage_part0, params_json,
    *, obstacles=Vec::new(), check_collisions=true, cad_x_range_mm=None))]
#[allow(clippy::too_many_arguments, non_snake_case)]
fn plan_height_field<'py>(
    py: Python<'py>,
    grid: GridTuple,
    nominal_radius_mm: PyReadonlyArray2<'py, f64>,
    excess_mm: PyReadonlyArray2<'py, f64>,
    cad: &PyMesh,
    T_robot_table: PyReadonlyArray2<'py, f64>,
    T_table_stage: PyReadonlyArray2<'py, f64>,
    T_stage_part0: PyReadonlyArray2<'py, f64>,
    params_json: &str,
    obstacles: Vec<Bound<'py, PyDict>>,
    check_collisions: bool,
    cad_x_range_mm: Option<(f64, f64)>,
) -> PyResult<PyPlannedPath> {
    let g = CylGrid { phi0: grid.0, dphi: grid.1, n_phi: grid.2, x0: grid.3, dx: grid.4, n_x: grid.5 };
    for (name, a) in [("nominal_radius_mm", &nominal_radius_mm), ("excess_mm", &excess_mm)] {
        if a.shape() != [g.n_phi, g.n_x] {
            return Err(InputError::new_err(format!(
                "{name}: expected shape (n_phi, n_x) = ({}, {}), got {:?}",
                g.n_phi,
                g.n_x,
                a.shape()
            )));
        }
    }
    let hf = HeightField {
        grid: g,
        nominal_radius: nominal_radius_mm.as_array().iter().copied().collect(),
        excess: excess_mm.as_array().iter().copied().collect(),
    };
    let frames = frames_from(&T_robot_table, &T_table_stage, &T_stage_part0)?;
    let p = parse_params::<PlanParams>(params_json, "plan params")?;
    let obs = obstacles.iter().map(obstacle_from).collect::<PyResult<Vec<_>>>()?;
    let m = &cad.inner;
    let range = cad_x_range_mm.map(|r| [r.0, r.1]);
    let inner = run_detached(py, "plan_height_field", || plan::plan_height_field(&hf, m, range, &frames, &p, &obs, check_collisions))?;
    Ok(PyPlannedPath { inner })
}

/// Plan from defect points (N, 3, part frame, mm) and the defects' merged bbox: the points within
/// the bbox grown by 1 mm, the CAD's scale and frame checked (`cad_name` names it), the height
/// field built and planned. Arguments otherwise as `plan_height_field`.
#[pyfunction]
#[pyo3(signature = (points, bbox_min_mm, bbox_max_mm, cad, cad_name, T_robot_table, T_table_stage, T_stage_part0, params_json,
    *, obstacles=Vec::new(), cad_x_range_mm=None))]
#[allow(clippy::too_many_arguments, non_snake_case)]
fn plan_points<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<'py, f64>,
    bbox_min_mm: [f64; 3],
    bbox_max_mm: [f64; 3],
    cad: &PyMesh,
    cad_name: &str,
    T_robot_table: PyReadonlyArray2<'py, f64>,
    T_table_stage: PyReadonlyArray2<'py, f64>,
    T_stage_part0: PyReadonlyArray2<'py, f64>,
    params_json: &str,
    obstacles: Vec<Bound<'py, PyDict>>,
    cad_x_range_mm: Option<(f64, f64)>,
) -> PyResult<PyPlannedPath> {
    let pts = rows3(&points, "defect points")?;
    let frames = frames_from(&T_robot_table, &T_table_stage, &T_stage_part0)?;
    let p = parse_params::<PlanParams>(params_json, "plan params")?;
    let obs = obstacles.iter().map(obstacle_from).collect::<PyResult<Vec<_>>>()?;
    let m = &cad.inner;
    let range = cad_x_range_mm.map(|r| [r.0, r.1]);
    let inner = run_detached(py, "plan_points", || {
        plan::plan_points(&pts, bbox_min_mm, bbox_max_mm, m, cad_name, range, &frames, &p, &obs)
    })?;
    Ok(PyPlannedPath { inner })
}

/// Register the plan stage on the module.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyPlannedPath>()?;
    m.add_function(wrap_pyfunction!(plan_height_field_from_points, m)?)?;
    m.add_function(wrap_pyfunction!(plan_height_field, m)?)?;
    m.add_function(wrap_pyfunction!(plan_points, m)?)?;
    Ok(())
}
