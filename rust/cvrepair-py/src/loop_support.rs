//! Bindings the repair loop and its simulated cell use to stay fast: a ray-casting-only mesh
//! for rescanning the machined stock (`RayMesh`) and the loop's cut prediction
//! (`predict_cut`). Part frame P, mm.

use numpy::ndarray::Array2;
use numpy::{IntoPyArray, PyArray1, PyArray2, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use cvrepair::cut_prediction::{predict_cut as core_predict_cut, PlannedPass, PredictionParams};
use cvrepair::dexel::Stock;
use cvrepair::grid::{Cutter, CutterKind};
use cvrepair::scan_mesh::RayMesh;

use crate::convert::{points_out, points_owned as rows3};
use crate::errors::{run_detached, InputError};
fn faces_of(faces: &PyReadonlyArray2<'_, i64>) -> PyResult<Vec<[u32; 3]>> {
    if faces.shape()[1] != 3 {
        return Err(InputError::new_err(format!("RayMesh: faces must be (F, 3) integer vertex indices, got shape {:?}", faces.shape())));
    }
    let mut f: Vec<[u32; 3]> = Vec::with_capacity(faces.shape()[0]);
    for (i, r) in faces.as_array().rows().into_iter().enumerate() {
        let mut tri = [0u32; 3];
        for k in 0..3 {
            tri[k] = u32::try_from(r[k]).map_err(|_| InputError::new_err(format!("RayMesh: face {i} has index {} outside 0..2^32", r[k])))?;
        }
        f.push(tri);
    }
    Ok(f)
}
/// A triangle mesh for ray queries only (vertices mm, in the mesh's own frame): the BVH without
/// the pseudo-normals a `Mesh` builds for signed distances, so several times cheaper to build.
/// `cast_rays` and `segments_occluded` answer exactly as the module functions do on a `Mesh`
/// of the same triangles. The simulated scanner rescans the machined stock through one.
#[pyclass(name = "RayMesh", module = "cvrepair_rs._native", frozen)]
pub struct PyRayMesh {
    inner: RayMesh,
}

#[pymethods]
impl PyRayMesh {
    #[new]
    fn new(py: Python<'_>, vertices: PyReadonlyArray2<'_, f64>, faces: PyReadonlyArray2<'_, i64>) -> PyResult<Self> {
        let v = rows3(&vertices, "RayMesh vertices")?;
        let f = faces_of(&faces)?;
        let inner = run_detached(py, "RayMesh()", move || RayMesh::new(&v, &f))?;
        Ok(PyRayMesh { inner })
    }

    /// Number of triangles kept (zero-area ones are dropped).
    #[getter]
    fn num_triangles(&self) -> usize {
        self.inner.num_triangles()
    }

    /// First hit of each ray: (distance mm (NaN miss), face in the caller's numbering (-1),
    /// unit winding-order normal (NaN)); directions need not be unit length.
    #[pyo3(signature = (origins, directions, max_toi = f64::INFINITY))]
    fn cast_rays<'py>(
        &self,
        py: Python<'py>,
        origins: PyReadonlyArray2<'_, f64>,
        directions: PyReadonlyArray2<'_, f64>,
        max_toi: f64,
    ) -> PyResult<(Bound<'py, PyArray1<f64>>, Bound<'py, PyArray1<i64>>, Bound<'py, PyArray2<f64>>)> {
        let o = rows3(&origins, "cast_rays origins")?;
        let d = rows3(&directions, "cast_rays directions")?;
        let m = &self.inner;
        let hits = run_detached(py, "RayMesh.cast_rays", || m.cast_rays(&o, &d, max_toi))?;
        Ok((PyArray1::from_vec(py, hits.distance_mm), PyArray1::from_vec(py, hits.face), points_out(py, hits.normal)?))
    }

    /// True where the mesh crosses start -> end strictly between start + eps and end - eps (mm).
    #[pyo3(signature = (starts, ends, eps_mm = 1e-6))]
    fn segments_occluded<'py>(
        &self,
        py: Python<'py>,
        starts: PyReadonlyArray2<'_, f64>,
        ends: PyReadonlyArray2<'_, f64>,
        eps_mm: f64,
    ) -> PyResult<Bound<'py, PyArray1<bool>>> {
        let s = rows3(&starts, "segments_occluded starts")?;
        let e = rows3(&ends, "segments_occluded ends")?;
        let m = &self.inner;
        let occ = run_detached(py, "RayMesh.segments_occluded", || m.segments_occluded(&s, &e, eps_mm))?;
        Ok(PyArray1::from_vec(py, occ))
    }

    fn __repr__(&self) -> String {
        format!("RayMesh({} triangles)", self.inner.num_triangles())
    }
}

/// The repair loop's predicted cut (`cvrepair::cut_prediction`): `passes` a list of (N, 3) tool
/// tips (part frame, mm), `axes` (P, 3) one tool axis per pass, cut in order into the height
/// field of `radii` ((n_phi, n_x) mm over [x_min_mm, x_max_mm]) with the cutter
/// (`kind`, `radius_mm`, `length_mm`). Returns a dict of numpy arrays: `radii_after`, `owner`
/// (int64, -1 none), `depth` (n_phi, n_x); per segment `segment_pass`, `chip_mm2`,
/// `segment_x_mm`, `lift_mm`, `segment_start`, `segment_end`, `segment_axis` (S, 3); and
/// `point_chip_mm2`, a list of (N,) arrays per pass.
#[pyfunction]
#[pyo3(signature = (x_min_mm, x_max_mm, radii, passes, axes, cutter_kind, cutter_radius_mm, cutter_length_mm,
                    tolerance_mm = 0.02, min_depth_mm = 0.001, lift_per_mm2 = 0.0, max_lift_mm = 0.0))]
#[allow(clippy::too_many_arguments)]
fn predict_cut<'py>(
    py: Python<'py>,
    x_min_mm: f64,
    x_max_mm: f64,
    radii: PyReadonlyArray2<'_, f64>,
    passes: Vec<PyReadonlyArray2<'_, f64>>,
    axes: PyReadonlyArray2<'_, f64>,
    cutter_kind: &str,
    cutter_radius_mm: f64,
    cutter_length_mm: f64,
    tolerance_mm: f64,
    min_depth_mm: f64,
    lift_per_mm2: f64,
    max_lift_mm: f64,
) -> PyResult<Bound<'py, PyDict>> {
    let shape = radii.shape().to_vec();
    let (nt, nx) = (shape[0], shape[1]);
    let r: Vec<f64> = radii.as_array().iter().cloned().collect();
    let ax = rows3(&axes, "predict_cut axes")?;
    if ax.len() != passes.len() {
        return Err(InputError::new_err(format!("predict_cut: {} passes but {} axes; expected one axis per pass", passes.len(), ax.len())));
    }
    let mut planned = Vec::with_capacity(passes.len());
    for (k, p) in passes.iter().enumerate() {
        planned.push(PlannedPass { points: rows3(p, &format!("predict_cut pass {k}"))?, axis: ax[k] });
    }
    let kind = CutterKind::parse(cutter_kind).map_err(crate::errors::to_py)?;
    let cutter = Cutter::new(kind, cutter_radius_mm, cutter_length_mm).map_err(crate::errors::to_py)?;
    let params = PredictionParams { tolerance_mm, min_depth_mm, lift_per_mm2, max_lift_mm };
    let out = run_detached(py, "predict_cut", move || {
        let stock = Stock::from_radii(x_min_mm, x_max_mm, nt, nx, r)?;
        core_predict_cut(stock, &planned, &cutter, params)
    })?;
    let grid = |v: Vec<f64>| -> PyResult<Bound<'py, PyArray2<f64>>> {
        Array2::from_shape_vec((nt, nx), v).map(|a| a.into_pyarray(py)).map_err(|e| InputError::new_err(format!("internal shape error: {e}")))
    };
    let d = PyDict::new(py);
    d.set_item("radii_after", grid(out.radii_after)?)?;
    d.set_item("depth", grid(out.depth)?)?;
    d.set_item(
        "owner",
        Array2::from_shape_vec((nt, nx), out.owner).map(|a| a.into_pyarray(py)).map_err(|e| InputError::new_err(format!("internal shape error: {e}")))?,
    )?;
    d.set_item("segment_pass", PyArray1::from_vec(py, out.segment_pass))?;
    d.set_item("chip_mm2", PyArray1::from_vec(py, out.chip_mm2))?;
    d.set_item("segment_x_mm", PyArray1::from_vec(py, out.segment_x_mm))?;
    d.set_item("lift_mm", PyArray1::from_vec(py, out.lift_mm))?;
    d.set_item("segment_start", points_out(py, out.segment_start)?)?;
    d.set_item("segment_end", points_out(py, out.segment_end)?)?;
    d.set_item("segment_axis", points_out(py, out.segment_axis)?)?;
    let pcs: Vec<Bound<'py, PyArray1<f64>>> = out.point_chip_mm2.into_iter().map(|v| PyArray1::from_vec(py, v)).collect();
    d.set_item("point_chip_mm2", pcs)?;
    Ok(d)
}

/// Register this file's class and function on the module.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyRayMesh>()?;
    m.add_function(wrap_pyfunction!(predict_cut, m)?)?;
    Ok(())
}
