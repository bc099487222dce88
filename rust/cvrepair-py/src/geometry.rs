//! Geometry bindings: k-d tree, ray casting, the laser-to-part frame chain, and scan filters.
//!
//! Frames and units follow CONVENTIONS.md (mm, rad, `T_a_b` maps b to a). Every heavy call
//! borrows its numpy inputs (no copy for C-contiguous arrays of the right dtype), releases the GIL
//! through [`run_detached`], and moves its outputs into numpy without a second copy.

use std::borrow::Cow;

use numpy::ndarray::Array2;
use numpy::{Element, IntoPyArray, PyArray1, PyArray2, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::prelude::*;

use crate::errors::{run_detached, InputError};
use crate::mesh::PyMesh;

// ---------------------------------------------------------------------------------------------
// input / output helpers

/// Describe a Python object for an error message: its numpy dtype and shape, or its type.
fn describe(obj: &Bound<'_, PyAny>) -> String {
    match (obj.getattr("dtype"), obj.getattr("shape")) {
        (Ok(d), Ok(s)) => format!("an array of dtype {d} and shape {s}"),
        _ => format!("a {}", obj.get_type().name().map(|n| n.to_string()).unwrap_or_default()),
    }
}

/// Borrow `obj` as a numpy array of element type `T` with `ndim` dimensions, or fail with an
/// `InputError` naming `what`, the expected dtype/shape (`expect`) and what was given.
fn array<'py, T: Element>(
    obj: &Bound<'py, PyAny>,
    ndim: usize,
    what: &str,
    expect: &str,
) -> PyResult<PyReadonlyArrayDyn<'py, T>> {
    let arr = obj
        .extract::<PyReadonlyArrayDyn<'py, T>>()
        .map_err(|_| InputError::new_err(format!("{what}: expected {expect}, got {}", describe(obj))))?;
    if arr.ndim() != ndim {
        return Err(InputError::new_err(format!(
            "{what}: expected {expect}, got shape {:?}",
            arr.shape()
        )));
    }
    Ok(arr)
}

/// Row-major data of a borrowed array: a view when C-contiguous, else one copy in logical order.
///
/// (`as_slice` alone also accepts Fortran-ordered arrays, whose memory order is not row-major.)
fn data<'a, T: Element + Copy>(arr: &'a PyReadonlyArrayDyn<'_, T>) -> Cow<'a, [T]> {
    if arr.is_c_contiguous() {
        if let Ok(s) = arr.as_slice() {
            return Cow::Borrowed(s);
        }
    }
    Cow::Owned(arr.as_array().iter().copied().collect())
}

/// (N, 3) float64 points as rows of `[f64; 3]`.
struct Points3<'py> {
    arr: PyReadonlyArrayDyn<'py, f64>,
}

impl<'py> Points3<'py> {
    fn new(obj: &Bound<'py, PyAny>, what: &str) -> PyResult<Self> {
        let expect = "an (N, 3) float64 array in mm";
        let arr = array::<f64>(obj, 2, what, expect)?;
        if arr.shape()[1] != 3 {
            return Err(InputError::new_err(format!("{what}: expected {expect}, got shape {:?}", arr.shape())));
        }
        Ok(Points3 { arr })
    }

    fn len(&self) -> usize {
        self.arr.shape()[0]
    }

    fn rows(&self) -> Cow<'_, [[f64; 3]]> {
        match data(&self.arr) {
            Cow::Borrowed(s) => Cow::Borrowed(s.as_chunks::<3>().0),
            Cow::Owned(v) => Cow::Owned(v.as_chunks::<3>().0.to_vec()),
        }
    }
}

/// Move a row-major vector into a new (rows, cols) numpy array.
fn matrix<'py, T: Element>(py: Python<'py>, v: Vec<T>, rows: usize, cols: usize) -> PyResult<Bound<'py, PyArray2<T>>> {
    Array2::from_shape_vec((rows, cols), v)
        .map(|a| a.into_pyarray(py))
        .map_err(|e| crate::errors::CvRepairError::new_err(format!("internal shape error: {e}")))
}

fn points_out<'py>(py: Python<'py>, v: Vec<[f64; 3]>) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let n = v.len();
    matrix(py, v.into_flattened(), n, 3)
}

fn indices_i64(v: Vec<usize>) -> Vec<i64> {
    v.into_iter().map(|i| i as i64).collect()
}

// ---------------------------------------------------------------------------------------------
// k-d tree

/// A 3-D k-d tree over (N, 3) float64 points (mm, any frame), built once, queried in parallel.
///
/// Distances returned are Euclidean, in mm; indices are rows of the points it was built on.
#[pyclass(name = "KdTree", module = "cvrepair_rs._native", frozen)]
pub struct PyKdTree {
    inner: cvrepair::knn::KdTree,
}

#[pymethods]
impl PyKdTree {
    #[new]
    fn new(py: Python<'_>, points: &Bound<'_, PyAny>) -> PyResult<Self> {
        let pts = Points3::new(points, "KdTree points")?;
        let rows = pts.rows();
        let inner = run_detached(py, "KdTree()", || cvrepair::knn::KdTree::new(&rows))?;
        Ok(PyKdTree { inner })
    }

    /// Number of points in the tree.
    fn __len__(&self) -> usize {
        self.inner.len()
    }

    /// The `k` nearest points of each query, nearest first: `(dist (Q, k) float64 mm,
    /// idx (Q, k) int64)`.
    fn query<'py>(
        &self,
        py: Python<'py>,
        queries: &Bound<'py, PyAny>,
        k: usize,
    ) -> PyResult<(Bound<'py, PyArray2<f64>>, Bound<'py, PyArray2<i64>>)> {
        let q = Points3::new(queries, "KdTree.query queries")?;
        let rows = q.rows();
        let (idx, dist) = run_detached(py, "KdTree.query", || self.inner.knn_batch(&rows, k))?;
        let n = q.len();
        Ok((matrix(py, dist, n, k)?, matrix(py, indices_i64(idx), n, k)?))
    }

    /// The nearest point of each query: `(dist (Q,) float64 mm, idx (Q,) int64)`.
    fn nearest<'py>(
        &self,
        py: Python<'py>,
        queries: &Bound<'py, PyAny>,
    ) -> PyResult<(Bound<'py, PyArray1<f64>>, Bound<'py, PyArray1<i64>>)> {
        let q = Points3::new(queries, "KdTree.nearest queries")?;
        let rows = q.rows();
        let (idx, dist) = run_detached(py, "KdTree.nearest", || self.inner.nearest_batch(&rows))?;
        Ok((PyArray1::from_vec(py, dist), PyArray1::from_vec(py, indices_i64(idx))))
    }

    /// Every point within `radius` mm (inclusive) of each query, in compressed rows:
    /// `(offsets (Q+1,) int64, idx (total,) int64, dist (total,) float64 mm)`; query i's
    /// neighbours, nearest first, are `idx[offsets[i]:offsets[i+1]]`.
    fn query_radius<'py>(
        &self,
        py: Python<'py>,
        queries: &Bound<'py, PyAny>,
        radius: f64,
    ) -> PyResult<(Bound<'py, PyArray1<i64>>, Bound<'py, PyArray1<i64>>, Bound<'py, PyArray1<f64>>)> {
        let q = Points3::new(queries, "KdTree.query_radius queries")?;
        let rows = q.rows();
        let (off, idx, dist) =
            run_detached(py, "KdTree.query_radius", || self.inner.within_batch(&rows, radius))?;
        Ok((
            PyArray1::from_vec(py, indices_i64(off)),
            PyArray1::from_vec(py, indices_i64(idx)),
            PyArray1::from_vec(py, dist),
        ))
    }
}

// ---------------------------------------------------------------------------------------------
// ray casting

/// Cast rays against a mesh, in parallel (GIL released).
///
/// `origins`, `directions`: (R, 3) float64 in the mesh's frame, mm. Directions need not be unit:
/// they are normalised, and `toi` is the Euclidean distance in mm from the origin to the first
/// surface crossed (either side of a triangle), up to `max_toi` mm (`inf` for no limit).
/// Returns `(toi (R,) float64, NaN = miss; face (R,) int64, the index in the faces the Mesh was
/// built from, -1 = miss; normal (R, 3) float64, the hit triangle's unit winding-order normal,
/// NaN = miss)`.
#[pyfunction]
#[pyo3(signature = (mesh, origins, directions, max_toi = f64::INFINITY))]
fn cast_rays<'py>(
    py: Python<'py>,
    mesh: &Bound<'py, PyMesh>,
    origins: &Bound<'py, PyAny>,
    directions: &Bound<'py, PyAny>,
    max_toi: f64,
) -> PyResult<(Bound<'py, PyArray1<f64>>, Bound<'py, PyArray1<i64>>, Bound<'py, PyArray2<f64>>)> {
    let o = Points3::new(origins, "cast_rays origins")?;
    let d = Points3::new(directions, "cast_rays directions")?;
    let (o, d) = (o.rows(), d.rows());
    let mesh = &mesh.get().inner;
    let hits = run_detached(py, "cast_rays", || cvrepair::raycast::cast_rays(mesh, &o, &d, max_toi))?;
    Ok((PyArray1::from_vec(py, hits.distance_mm), PyArray1::from_vec(py, hits.face), points_out(py, hits.normal)?))
}

/// For each segment `starts[i] -> ends[i]` ((R, 3) float64, mesh frame, mm): True when the mesh
/// crosses it strictly between `start + eps_mm` and `end - eps_mm` (along the segment).
/// The simulator's camera sees a lit point only if its segment to the camera is not occluded.
#[pyfunction]
#[pyo3(signature = (mesh, starts, ends, eps_mm = 1e-6))]
fn segments_occluded<'py>(
    py: Python<'py>,
    mesh: &Bound<'py, PyMesh>,
    starts: &Bound<'py, PyAny>,
    ends: &Bound<'py, PyAny>,
    eps_mm: f64,
) -> PyResult<Bound<'py, PyArray1<bool>>> {
    let s = Points3::new(starts, "segments_occluded starts")?;
    let e = Points3::new(ends, "segments_occluded ends")?;
    let (s, e) = (s.rows(), e.rows());
    let mesh = &mesh.get().inner;
    let occ = run_detached(py, "segments_occluded", || cvrepair::raycast::segments_occluded(mesh, &s, &e, eps_mm))?;
    Ok(PyArray1::from_vec(py, occ))
}

/// Register this domain's functions on the module.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyKdTree>()?;
    m.add_function(wrap_pyfunction!(cast_rays, m)?)?;
    m.add_function(wrap_pyfunction!(segments_occluded, m)?)?;
    Ok(())
}
