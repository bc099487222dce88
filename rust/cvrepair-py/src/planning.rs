//! Planning bindings: tool-path generation on a height field, parry3d collision checks, and the
//! clarabel feed scheduler. Frames: part frame P for paths and the CAD, stage/table frames for
//! obstacles as named; mm, rad, s.

use nalgebra::{Isometry3, Matrix4};
use numpy::ndarray::Array1;
use numpy::{IntoPyArray, PyReadonlyArray1, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

use cvrepair::collision::{self, CheckOptions, Obstacle, ObstacleFrame, ToolAssembly};
use cvrepair::feed::{self, FeedLimits, PathSamples};
use cvrepair::grid::{Cutter, CutterKind, CylGrid, HeightField};
use cvrepair::toolpath::{self, MoveKind, PathParams};

use crate::convert::{array2, points_out, points_owned as rows3, transform as mat4, vec3};
use crate::errors::{run_detached, InputError};
use crate::mesh::PyMesh;

fn limits(v_max: Vec<f64>, a_max: Vec<f64>, feed_max: f64, v_start: f64, v_end: f64) -> PyResult<FeedLimits> {
    Ok(FeedLimits { v_max: vec3(&v_max, "v_max")?, a_max: vec3(&a_max, "a_max")?, feed_max, v_start, v_end })
}

fn schedule_dict<'py>(py: Python<'py>, s: feed::FeedSchedule) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("total_time_s", s.total_time)?;
    d.set_item("iterations", s.iterations)?;
    d.set_item("status", s.status)?;
    d.set_item("s_mm", Array1::from_vec(s.s).into_pyarray(py))?;
    d.set_item("speed_mm_s", Array1::from_vec(s.speed).into_pyarray(py))?;
    d.set_item("accel_mm_s2", Array1::from_vec(s.accel).into_pyarray(py))?;
    d.set_item("time_s", Array1::from_vec(s.time).into_pyarray(py))?;
    Ok(d)
}

/// Time-optimal feed along a polyline (mm, robot frame) sampled uniformly with `n_grid` points.
///
/// Limits: per-axis `v_max` (mm/s) and `a_max` (mm/s^2), path-speed `feed_max` (mm/s), boundary
/// speeds. Returns a dict: `s_mm`, `speed_mm_s`, `accel_mm_s2` (per interval), `time_s`,
/// `total_time_s`, `iterations`, `status`. Raises PlanningError when infeasible.
#[pyfunction]
#[pyo3(signature = (points, v_max, a_max, feed_max, *, n_grid=1000, v_start=0.0, v_end=0.0))]
#[allow(clippy::too_many_arguments)]
fn feed_schedule<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<'py, f64>,
    v_max: Vec<f64>,
    a_max: Vec<f64>,
    feed_max: f64,
    n_grid: usize,
    v_start: f64,
    v_end: f64,
) -> PyResult<Bound<'py, PyDict>> {
    let pts = rows3(&points, "feed_schedule points")?;
    let lim = limits(v_max, a_max, feed_max, v_start, v_end)?;
    let out = run_detached(py, "feed_schedule", move || {
        let path = feed::sample_polyline(&pts, n_grid)?;
        feed::schedule(&path, &lim)
    })?;
    schedule_dict(py, out)
}

fn samples_from(
    s: &PyReadonlyArray1<'_, f64>,
    dq: &PyReadonlyArray2<'_, f64>,
    ddq: &PyReadonlyArray2<'_, f64>,
) -> PyResult<PathSamples> {
    let s: Vec<f64> = s.as_array().to_vec();
    let dq = rows3(dq, "dq")?;
    let ddq = rows3(ddq, "ddq")?;
    Ok(PathSamples { q: vec![[0.0; 3]; s.len()], s, dq, ddq })
}

/// Time-optimal feed on a path given by samples: uniform arc length `s` (K,), `dq` = q'(s)
/// (K, 3) and `ddq` = q''(s) (K, 3, 1/mm). Same limits and result as [`feed_schedule`].
#[pyfunction]
#[pyo3(signature = (s, dq, ddq, v_max, a_max, feed_max, *, v_start=0.0, v_end=0.0))]
#[allow(clippy::too_many_arguments)]
fn feed_schedule_samples<'py>(
    py: Python<'py>,
    s: PyReadonlyArray1<'py, f64>,
    dq: PyReadonlyArray2<'py, f64>,
    ddq: PyReadonlyArray2<'py, f64>,
    v_max: Vec<f64>,
    a_max: Vec<f64>,
    feed_max: f64,
    v_start: f64,
    v_end: f64,
) -> PyResult<Bound<'py, PyDict>> {
    let path = samples_from(&s, &dq, &ddq)?;
    let lim = limits(v_max, a_max, feed_max, v_start, v_end)?;
    let out = run_detached(py, "feed_schedule_samples", move || feed::schedule(&path, &lim))?;
    schedule_dict(py, out)
}

/// Traversal time (s) of the constant-feed baseline on a polyline: the largest speed allowed
/// everywhere (velocity, feed, centripetal limits), trapezoidal start/stop at the smallest axis
/// acceleration.
#[pyfunction]
#[pyo3(signature = (points, v_max, a_max, feed_max, *, n_grid=1000))]
fn constant_feed_time(
    py: Python<'_>,
    points: PyReadonlyArray2<'_, f64>,
    v_max: Vec<f64>,
    a_max: Vec<f64>,
    feed_max: f64,
    n_grid: usize,
) -> PyResult<f64> {
    let pts = rows3(&points, "constant_feed_time points")?;
    let lim = limits(v_max, a_max, feed_max, 0.0, 0.0)?;
    run_detached(py, "constant_feed_time", move || {
        let path = feed::sample_polyline(&pts, n_grid)?;
        feed::constant_feed_time(&path, &lim)
    })
}

/// Resampled polyline with its derivatives (for independent checks of a schedule): dict with
/// `s_mm`, `q_mm`, `dq`, `ddq`.
#[pyfunction]
#[pyo3(signature = (points, n_grid=1000))]
fn sample_path<'py>(py: Python<'py>, points: PyReadonlyArray2<'py, f64>, n_grid: usize) -> PyResult<Bound<'py, PyDict>> {
    let pts = rows3(&points, "sample_path points")?;
    let p = run_detached(py, "sample_path", move || feed::sample_polyline(&pts, n_grid))?;
    let d = PyDict::new(py);
    d.set_item("s_mm", Array1::from_vec(p.s).into_pyarray(py))?;
    d.set_item("q_mm", points_out(py, p.q.clone())?)?;
    d.set_item("dq", points_out(py, p.dq.clone())?)?;
    d.set_item("ddq", points_out(py, p.ddq.clone())?)?;
    Ok(d)
}

fn grid_from(g: (f64, f64, usize, f64, f64, usize)) -> CylGrid {
    CylGrid { phi0: g.0, dphi: g.1, n_phi: g.2, x0: g.3, dx: g.4, n_x: g.5 }
}

fn parse_cutter_kind(kind: &str) -> PyResult<CutterKind> {
    match kind {
        "flat" => Ok(CutterKind::Flat),
        "ball" => Ok(CutterKind::Ball),
        other => Err(InputError::new_err(format!("cutter kind {other:?} unknown; expected \"flat\" or \"ball\""))),
    }
}

/// Nominal radius (mm) of a turned CAD mesh (part frame) on a `(phi, x)` grid
/// `grid = (phi0, dphi, n_phi, x0, dx, n_x)`, by radial rays from `r_max`. Returns (n_phi, n_x).
#[pyfunction]
fn nominal_radius_grid<'py>(
    py: Python<'py>,
    mesh: &PyMesh,
    grid: (f64, f64, usize, f64, f64, usize),
    r_max: f64,
) -> PyResult<Bound<'py, numpy::PyArray2<f64>>> {
    let g = grid_from(grid);
    let m = &mesh.inner;
    let v = run_detached(py, "nominal_radius_grid", || toolpath::nominal_radius_grid(m, &g, r_max))?;
    array2(py, v, (g.n_phi, g.n_x))
}

/// Where a pass lies: layer, finishing flag, line, stage angle `theta` and part azimuth `phi` (rad).
pub(crate) struct PassKeys {
    pub layer: usize,
    pub finishing: bool,
    pub line: usize,
    pub theta: f64,
    pub phi: f64,
}

/// The part-frame keys of a pass dict: `layer`, `finishing`, `line`, `theta_rad` (stage),
/// `phi_rad` (part azimuth), `points_mm` (N, 3, P), `axis` (3,), `kinds` (the move kind of the
/// segment ending at each point).
pub(crate) fn pass_dict<'py>(py: Python<'py>, k: PassKeys, points: &[[f64; 3]], axis: [f64; 3], kinds: &[MoveKind]) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("layer", k.layer)?;
    d.set_item("finishing", k.finishing)?;
    d.set_item("line", k.line)?;
    d.set_item("theta_rad", k.theta)?;
    d.set_item("phi_rad", k.phi)?;
    d.set_item("points_mm", points_out(py, points.to_vec())?)?;
    d.set_item("axis", Array1::from_vec(axis.to_vec()).into_pyarray(py))?;
    d.set_item("kinds", kinds.iter().map(|k| cvrepair::plan::export::kind_name(*k)).collect::<Vec<_>>())?;
    Ok(d)
}

/// The generator's figures of `path` on `grid`: `max_gouge_mm`, `max_remaining_mm`,
/// `uncovered_cells`, `layer_heights_mm`, `roughing_stepover_rad`, `finishing_stepover_rad`,
/// `safe_radius_mm`, and `remaining_mm` (n_phi, n_x): stock left above nominal after the path.
pub(crate) fn report_dict<'py>(py: Python<'py>, path: &toolpath::ToolPath, grid: &CylGrid) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("max_gouge_mm", path.max_gouge.max(0.0))?;
    d.set_item("max_remaining_mm", path.max_remaining)?;
    d.set_item("uncovered_cells", path.uncovered_cells)?;
    d.set_item("layer_heights_mm", path.layer_heights.clone())?;
    d.set_item("roughing_stepover_rad", path.roughing_dphi.clone())?;
    d.set_item("finishing_stepover_rad", path.finishing_dphi)?;
    d.set_item("safe_radius_mm", path.safe_radius)?;
    d.set_item("remaining_mm", array2(py, path.remaining.clone(), (grid.n_phi, grid.n_x))?)?;
    Ok(d)
}

/// A generated tool path (part frame) with its height field, kept native for collision checks.
#[pyclass(name = "ToolPathCore", module = "cvrepair_rs._native", frozen)]
pub struct PyToolPath {
    path: toolpath::ToolPath,
    hf: HeightField,
    cutter: Cutter,
}

#[pymethods]
impl PyToolPath {
    /// Passes in cutting order: list of dicts with `layer`, `finishing`, `line`, `phi_rad`,
    /// `theta_rad` (stage), `points_mm` (N, 3, part frame), `axis` (3,), `kinds` (list of str:
    /// the move kind of the segment ending at each point).
    fn passes<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyList>> {
        let out = PyList::empty(py);
        for p in &self.path.passes {
            out.append(pass_dict(py, PassKeys { layer: p.layer, finishing: p.finishing, line: p.line, theta: p.theta, phi: p.phi }, &p.points, p.axis, &p.kinds)?)?;
        }
        Ok(out)
    }

    /// Links (approach, between passes, final retract): list of dicts with `from_pass`,
    /// `to_pass` (-1 for none), `points_mm` (N, 3, part frame), `theta_rad` (N,), `phi_rad` (N,).
    fn links<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyList>> {
        let out = PyList::empty(py);
        let idx = |v: usize| if v == usize::MAX { -1i64 } else { v as i64 };
        for l in &self.path.links {
            let d = PyDict::new(py);
            d.set_item("from_pass", idx(l.from_pass))?;
            d.set_item("to_pass", idx(l.to_pass))?;
            d.set_item("points_mm", points_out(py, l.points.clone())?)?;
            d.set_item("theta_rad", Array1::from_vec(l.theta.clone()).into_pyarray(py))?;
            d.set_item("phi_rad", Array1::from_vec(l.phi.clone()).into_pyarray(py))?;
            out.append(d)?;
        }
        Ok(out)
    }

    /// The computed checks: `max_gouge_mm`, `max_remaining_mm`, `uncovered_cells`,
    /// `layer_heights_mm`, `roughing_stepover_rad`, `finishing_stepover_rad`, `safe_radius_mm`,
    /// and `remaining_mm` (n_phi, n_x): stock left above nominal after the path.
    fn report<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        report_dict(py, &self.path, &self.hf.grid)
    }

    /// Cutter (kind, radius, flute length) used to generate the path.
    fn cutter(&self) -> (String, f64, f64) {
        let k = match self.cutter.kind {
            CutterKind::Flat => "flat",
            CutterKind::Ball => "ball",
        };
        (k.to_string(), self.cutter.radius, self.cutter.length)
    }
}

/// Generate a layered repair path (part frame) for the excess material of a height field.
///
/// `grid = (phi0, dphi, n_phi, x0, dx, n_x)` (rad, mm); `nominal_radius_mm` and `excess_mm`
/// are (n_phi, n_x). `T_stage_part0` presents each line at `work_azimuth_rad` (stage frame);
/// `robot_base_stage_mm` (3,) or None picks the start. Raises PlanningError for an empty or
/// unreachable defect, InputError for invalid parameters.
#[pyfunction]
#[pyo3(signature = (grid, nominal_radius_mm, excess_mm, *, cutter_kind="flat", cutter_radius_mm=6.35,
    flute_length_mm=20.0, layer_depth_mm=5.0, stepover_mm=6.35, finishing_allowance_mm=0.5,
    coverage_tol_mm=0.05, lead_radius_mm=3.0, clearance_mm=5.0, x_tip_range_mm=(f64::NEG_INFINITY, f64::INFINITY),
    work_azimuth_rad=std::f64::consts::FRAC_PI_2, T_stage_part0=None, robot_base_stage_mm=None))]
#[allow(clippy::too_many_arguments, non_snake_case)]
fn generate_toolpath(
    py: Python<'_>,
    grid: (f64, f64, usize, f64, f64, usize),
    nominal_radius_mm: PyReadonlyArray2<'_, f64>,
    excess_mm: PyReadonlyArray2<'_, f64>,
    cutter_kind: &str,
    cutter_radius_mm: f64,
    flute_length_mm: f64,
    layer_depth_mm: f64,
    stepover_mm: f64,
    finishing_allowance_mm: f64,
    coverage_tol_mm: f64,
    lead_radius_mm: f64,
    clearance_mm: f64,
    x_tip_range_mm: (f64, f64),
    work_azimuth_rad: f64,
    T_stage_part0: Option<PyReadonlyArray2<'_, f64>>,
    robot_base_stage_mm: Option<Vec<f64>>,
) -> PyResult<PyToolPath> {
    let g = grid_from(grid);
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
    let cutter = Cutter { kind: parse_cutter_kind(cutter_kind)?, radius: cutter_radius_mm, length: flute_length_mm };
    let t_sp0 = match &T_stage_part0 {
        Some(a) => mat4(a, "T_stage_part0")?,
        None => Matrix4::identity(),
    };
    let base = match robot_base_stage_mm {
        Some(v) => Some(vec3(&v, "robot_base_stage_mm")?),
        None => None,
    };
    let params = PathParams {
        layer_depth: layer_depth_mm,
        stepover: stepover_mm,
        finishing_allowance: finishing_allowance_mm,
        coverage_tol: coverage_tol_mm,
        lead_radius: lead_radius_mm,
        clearance: clearance_mm,
        x_tip_range: [x_tip_range_mm.0, x_tip_range_mm.1],
        work_azimuth: work_azimuth_rad,
        t_stage_part0: t_sp0,
        robot_base_stage: base,
    };
    let path = run_detached(py, "generate_toolpath", || toolpath::generate(&hf, &cutter, &params))?;
    Ok(PyToolPath { path, hf, cutter })
}

fn frame_of(name: &str) -> PyResult<ObstacleFrame> {
    match name {
        "part" => Ok(ObstacleFrame::Part),
        "stage" => Ok(ObstacleFrame::Stage),
        "table" => Ok(ObstacleFrame::Table),
        other => Err(InputError::new_err(format!("obstacle frame {other:?} unknown; expected \"part\", \"stage\" or \"table\""))),
    }
}

/// Parse one obstacle dict: `name`, `frame` ("part" | "stage" | "table"), `pose` (4x4, in that
/// frame), and one of `box_half_extents_mm` (3,), `cylinder` (half_height_mm, radius_mm, along
/// the local y axis) or `vertices` (V, 3) + `faces` (F, 3) for a mesh.
pub(crate) fn obstacle_from(d: &Bound<'_, PyDict>) -> PyResult<Obstacle> {
    let get = |k: &str| d.get_item(k);
    let name: String = get("name")?.ok_or_else(|| InputError::new_err("obstacle: missing key \"name\""))?.extract()?;
    let frame: String = get("frame")?.map(|v| v.extract()).transpose()?.unwrap_or_else(|| "table".to_string());
    let pose = match get("pose")? {
        Some(p) => {
            let a: PyReadonlyArray2<'_, f64> = p.extract()?;
            collision::isometry_from(&mat4(&a, &format!("obstacle {name:?} pose"))?, "pose").map_err(crate::errors::to_py)?
        }
        None => Isometry3::identity(),
    };
    let frame = frame_of(&frame)?;
    let core = |r: cvrepair::Result<Obstacle>| r.map_err(crate::errors::to_py);
    if let Some(h) = get("box_half_extents_mm")? {
        let h = vec3(&h.extract::<Vec<f64>>()?, &format!("obstacle {name:?} box_half_extents_mm"))?;
        core(Obstacle::cuboid(&name, h, frame, pose))
    } else if let Some(c) = get("cylinder")? {
        let (hh, r): (f64, f64) = c.extract()?;
        core(Obstacle::cylinder(&name, hh, r, frame, pose))
    } else if let (Some(v), Some(f)) = (get("vertices")?, get("faces")?) {
        let v: PyReadonlyArray2<'_, f64> = v.extract()?;
        let f: PyReadonlyArray2<'_, i64> = f.extract()?;
        let verts = rows3(&v, &format!("obstacle {name:?} vertices"))?;
        let mut tris = Vec::with_capacity(f.shape()[0]);
        for r in f.as_array().rows() {
            let mut t = [0u32; 3];
            for k in 0..3 {
                t[k] = u32::try_from(r[k])
                    .map_err(|_| InputError::new_err(format!("obstacle {name:?}: face index {} out of range", r[k])))?;
            }
            tris.push(t);
        }
        core(Obstacle::mesh(&name, &verts, &tris, frame, pose))
    } else {
        Err(InputError::new_err(format!(
            "obstacle {name:?}: expected one of box_half_extents_mm, cylinder or vertices+faces"
        )))
    }
}

/// Check every move of `path` for collisions (parry3d): cutter, holder and spindle against the
/// CAD `cad` (part frame), the remaining stock and `obstacles` (list of dicts, see
/// `obstacle_from` in the docs). `tool = (holder_radius, holder_length, spindle_radius,
/// spindle_length)` mm. Returns dict: `moves`, `queries`, `collision` (None or dict with
/// `move_index`, `move`, `body`, `obstacle`, `depth_mm`, `point_mm`, `message`).
#[pyfunction]
#[pyo3(signature = (path, cad, obstacles, T_table_stage, T_stage_part0, tool, *, gouge_tol_mm=0.01, sampling_step_mm=0.5, cutter_part_gap_mm=0.5))]
#[allow(clippy::too_many_arguments, non_snake_case)]
fn check_collisions<'py>(
    py: Python<'py>,
    path: &PyToolPath,
    cad: Option<&PyMesh>,
    obstacles: Vec<Bound<'py, PyDict>>,
    T_table_stage: PyReadonlyArray2<'py, f64>,
    T_stage_part0: PyReadonlyArray2<'py, f64>,
    tool: (f64, f64, f64, f64),
    gouge_tol_mm: f64,
    sampling_step_mm: f64,
    cutter_part_gap_mm: f64,
) -> PyResult<Bound<'py, PyDict>> {
    let obs: Vec<Obstacle> = obstacles.iter().map(obstacle_from).collect::<PyResult<_>>()?;
    let t_ts = mat4(&T_table_stage, "T_table_stage")?;
    let t_sp = mat4(&T_stage_part0, "T_stage_part0")?;
    let assembly = ToolAssembly {
        cutter: path.cutter,
        holder_radius: tool.0,
        holder_length: tool.1,
        spindle_radius: tool.2,
        spindle_length: tool.3,
    };
    let opts = CheckOptions { gouge_tol: gouge_tol_mm, sampling_step: sampling_step_mm, cutter_part_gap: cutter_part_gap_mm };
    let cad_mesh = cad.map(|m| &m.inner.trimesh);
    let rep = run_detached(py, "check_collisions", || {
        collision::check_path(&path.path, &path.hf, &assembly, cad_mesh, &obs, &t_ts, &t_sp, &opts)
    })?;
    let d = PyDict::new(py);
    d.set_item("moves", rep.moves)?;
    d.set_item("queries", rep.queries)?;
    match rep.first {
        None => d.set_item("collision", py.None())?,
        Some(c) => {
            let cd = PyDict::new(py);
            cd.set_item("message", c.describe())?;
            cd.set_item("move_index", c.move_index)?;
            cd.set_item("move", c.move_desc)?;
            cd.set_item("body", c.body)?;
            cd.set_item("obstacle", c.obstacle)?;
            cd.set_item("depth_mm", c.depth)?;
            cd.set_item("point_mm", c.point.to_vec())?;
            d.set_item("collision", cd)?;
        }
    }
    Ok(d)
}

/// Register this domain's functions on the module.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyToolPath>()?;
    m.add_function(wrap_pyfunction!(feed_schedule, m)?)?;
    m.add_function(wrap_pyfunction!(feed_schedule_samples, m)?)?;
    m.add_function(wrap_pyfunction!(constant_feed_time, m)?)?;
    m.add_function(wrap_pyfunction!(sample_path, m)?)?;
    m.add_function(wrap_pyfunction!(nominal_radius_grid, m)?)?;
    m.add_function(wrap_pyfunction!(generate_toolpath, m)?)?;
    m.add_function(wrap_pyfunction!(check_collisions, m)?)?;
    Ok(())
}
