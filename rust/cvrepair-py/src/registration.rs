//! Registration bindings: ICP (cloud to cloud, cloud to mesh), signed distance, cloud spacing.
//!
//! Units are the caller's (mm in cvrepair; the ICP defaults are scale-free). Transforms are 4x4
//! float64 `T_target_source`. Every heavy call borrows its inputs, releases the GIL through
//! [`run_detached`] and moves its outputs into numpy.

use nalgebra::Matrix4;
use numpy::{IntoPyArray, PyArray2, PyReadonlyArray2};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use cvrepair::icp::{self as core_icp, IcpParams, Kernel, Method};

use crate::convert::{mat4_out, point_rows as rows, points_out, points_slice, transform};
use crate::errors::{run_detached, InputError};
use crate::mesh::PyMesh;
/// A point-cloud registration target: a k-d tree and per-point unit normals, built once and
/// reused by every `icp` call against it.
///
/// `IcpCloudTarget(points (M, 3) float64, normals=None (M, 3), normal_neighbours=10)`; without
/// normals they are estimated by k-NN PCA (needed by point-to-plane).
#[pyclass(name = "IcpCloudTarget", module = "cvrepair_rs._native", frozen)]
pub struct PyCloudTarget {
    inner: core_icp::CloudTarget,
}

#[pymethods]
impl PyCloudTarget {
    #[new]
    #[pyo3(signature = (points, normals=None, normal_neighbours=10))]
    fn new(py: Python<'_>, points: PyReadonlyArray2<'_, f64>, normals: Option<PyReadonlyArray2<'_, f64>>, normal_neighbours: usize) -> PyResult<Self> {
        let pts = rows(&points, "target points")?;
        let nrm: Option<Vec<[f64; 3]>> = match &normals {
            Some(n) => Some(rows(n, "target normals")?.to_vec()),
            None => None,
        };
        let inner = run_detached(py, "IcpCloudTarget()", || core_icp::CloudTarget::new(pts, nrm, normal_neighbours))?;
        Ok(PyCloudTarget { inner })
    }

    /// Number of target points.
    fn __len__(&self) -> usize {
        self.inner.len()
    }

    /// The unit normals (M, 3) used for point-to-plane (estimated or given), or None.
    #[getter]
    fn normals<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyArray2<f64>>>> {
        self.inner.normals().map(|n| points_out(py, n)).transpose()
    }
}

/// Robust coarse-to-fine ICP of `source` (N, 3) onto `target` (an `IcpCloudTarget` or a `Mesh`)
/// from `init` = T_target_source (identity when None). Returns a dict: `T_target_source` (4, 4),
/// `rmse`, `fitness`, `iterations`, `iterations_per_level`, `converged`, `stop_reason`,
/// `distances` (N,), `inlier` (N,) bool (both empty with `per_point_distances=False`), `held` (list of dicts: kind, axis, point, ratio),
/// `eigenvalue_ratios` (6,), `kernel_scale`, `final_max_distance`, `spacing`, `levels`
/// (list of (voxel, max distance)), `points_per_level`, `method`, `kernel`. `max_points` caps
/// the source points per level (normal-space sampling). See `cvrepair::icp` for definitions.
#[pyfunction]
#[pyo3(signature = (source, target, init=None, *, method="point_to_plane", kernel="tukey", kernel_scale=None,
    trim_fraction=1.0, voxel_sizes=Vec::new(), max_correspondence_distances=Vec::new(), max_iterations=60,
    translation_tolerance=None, rotation_tolerance=1e-5, relative_cost_tolerance=1e-6, degeneracy_ratio=1e-3,
    hold_weak_directions=true, min_fitness=0.3, normal_compatibility=None, normal_neighbours=10, max_points=None,
    per_point_distances=true))]
#[allow(clippy::too_many_arguments)]
fn icp<'py>(
    py: Python<'py>,
    source: PyReadonlyArray2<'py, f64>,
    target: &Bound<'py, PyAny>,
    init: Option<PyReadonlyArray2<'py, f64>>,
    method: &str,
    kernel: &str,
    kernel_scale: Option<f64>,
    trim_fraction: f64,
    voxel_sizes: Vec<f64>,
    max_correspondence_distances: Vec<f64>,
    max_iterations: usize,
    translation_tolerance: Option<f64>,
    rotation_tolerance: f64,
    relative_cost_tolerance: f64,
    degeneracy_ratio: f64,
    hold_weak_directions: bool,
    min_fitness: f64,
    normal_compatibility: Option<f64>,
    normal_neighbours: usize,
    max_points: Option<usize>,
    per_point_distances: bool,
) -> PyResult<Bound<'py, PyDict>> {
    let src = rows(&source, "source")?;
    let init = match &init {
        Some(a) => transform(a, "init (T_target_source)")?,
        None => Matrix4::identity(),
    };
    let params = IcpParams {
        method: Method::parse(method).ok_or_else(|| {
            InputError::new_err(format!("method = {method:?}; expected 'point_to_plane' or 'point_to_point'"))
        })?,
        kernel: Kernel::parse(kernel).ok_or_else(|| {
            InputError::new_err(format!("kernel = {kernel:?}; expected 'none', 'huber', 'tukey' or 'cauchy'"))
        })?,
        kernel_scale,
        trim_fraction,
        voxel_sizes,
        max_correspondence_distances,
        max_iterations,
        translation_tolerance,
        rotation_tolerance,
        relative_cost_tolerance,
        degeneracy_ratio,
        hold_weak_directions,
        min_fitness,
        normal_neighbours,
        normal_compatibility,
        max_points,
        per_point_distances,
    };
    let result = if let Ok(cloud) = target.cast::<PyCloudTarget>() {
        let t = &cloud.get().inner;
        run_detached(py, "icp", || core_icp::register(src, t, &init, &params))?
    } else if let Ok(mesh) = target.cast::<PyMesh>() {
        let m = &mesh.get().inner;
        run_detached(py, "icp", || core_icp::register(src, &core_icp::MeshTarget::new(m), &init, &params))?
    } else {
        return Err(InputError::new_err(format!(
            "icp target: expected an IcpCloudTarget or a Mesh, got {}",
            target.get_type().name()?
        )));
    };
    let d = PyDict::new(py);
    d.set_item("T_target_source", mat4_out(py, &result.transform))?;
    d.set_item("rmse", result.rmse)?;
    d.set_item("fitness", result.fitness)?;
    d.set_item("iterations", result.iterations)?;
    d.set_item("iterations_per_level", result.iterations_per_level)?;
    d.set_item("converged", result.converged)?;
    d.set_item("stop_reason", result.stop_reason.as_str())?;
    d.set_item("distances", result.distances.into_pyarray(py))?;
    d.set_item("inlier", result.inlier.into_pyarray(py))?;
    let held: Vec<Bound<'py, PyDict>> = result
        .held
        .iter()
        .map(|h| {
            let e = PyDict::new(py);
            e.set_item("kind", h.kind)?;
            e.set_item("axis", h.axis.to_vec())?;
            e.set_item("point", h.point.to_vec())?;
            e.set_item("ratio", h.ratio)?;
            Ok(e)
        })
        .collect::<PyResult<_>>()?;
    d.set_item("held", held)?;
    d.set_item("eigenvalue_ratios", result.eigenvalue_ratios.to_vec())?;
    d.set_item("kernel_scale", result.kernel_scale)?;
    d.set_item("final_max_distance", result.final_max_distance)?;
    d.set_item("spacing", result.spacing)?;
    d.set_item("levels", result.levels)?;
    d.set_item("points_per_level", result.points_per_level)?;
    d.set_item("method", params.method.as_str())?;
    d.set_item("kernel", params.kernel.as_str())?;
    Ok(d)
}

/// Signed distance of `points` (N, 3) to `mesh` (both in the mesh frame, mm), positive outside.
///
/// Returns a dict: `distance` (N,), `closest` (N, 3) closest surface points, `normal` (N, 3)
/// outward unit normals there, `face` (N,) index of the closest face in the caller's face
/// numbering, `sign_reliable` (N,) bool (False where the closest point lies on an open or
/// non-manifold edge, so inside/outside is undefined).
#[pyfunction]
fn signed_distance<'py>(py: Python<'py>, mesh: &Bound<'py, PyMesh>, points: PyReadonlyArray2<'py, f64>) -> PyResult<Bound<'py, PyDict>> {
    let flat = points_slice(&points, "points")?;
    let m = &mesh.get().inner;
    let r = run_detached(py, "signed_distance", || cvrepair::sdf::signed_distance(m, flat))?;
    let faces: Vec<i64> = r.triangle.iter().map(|&t| m.source_face(t as usize) as i64).collect();
    let d = PyDict::new(py);
    d.set_item("distance", r.distance.into_pyarray(py))?;
    d.set_item("closest", points_out(py, r.closest)?)?;
    d.set_item("normal", points_out(py, r.normal)?)?;
    d.set_item("face", faces.into_pyarray(py))?;
    d.set_item("sign_reliable", r.sign_reliable.into_pyarray(py))?;
    Ok(d)
}

/// Median nearest-neighbour spacing of a surface cloud (N, 3), in its own units.
#[pyfunction]
fn cloud_spacing(py: Python<'_>, points: PyReadonlyArray2<'_, f64>) -> PyResult<f64> {
    let pts = rows(&points, "points")?;
    run_detached(py, "cloud_spacing", || {
        cvrepair::error::ensure_finite(pts.as_flattened(), "points")?;
        core_icp::prep::spacing(pts)
    })
}

/// Register this domain's functions on the module.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyCloudTarget>()?;
    m.add_function(wrap_pyfunction!(icp, m)?)?;
    m.add_function(wrap_pyfunction!(signed_distance, m)?)?;
    m.add_function(wrap_pyfunction!(cloud_spacing, m)?)?;
    Ok(())
}
