//! Geometry bindings: k-d tree, ray casting, the laser-to-part frame chain, and scan filters.
//!
//! Frames and units follow CONVENTIONS.md (mm, rad, `T_a_b` maps b to a). Every heavy call
//! borrows its numpy inputs (no copy for C-contiguous arrays of the right dtype), releases the GIL
//! through [`run_detached`], and moves its outputs into numpy without a second copy.

use std::borrow::Cow;

use nalgebra::Matrix4;
use numpy::{Element, PyArray1, PyArray2, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::prelude::*;

use crate::convert::{array2, points_out, row_major};
use crate::errors::{run_detached, InputError};
use crate::mesh::PyMesh;

/// A new 1-D numpy array handed to Python.
type Arr1<'py, T> = Bound<'py, PyArray1<T>>;
/// A new 2-D numpy array handed to Python.
type Arr2<'py, T> = Bound<'py, PyArray2<T>>;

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
        match row_major(&self.arr) {
            Cow::Borrowed(s) => Cow::Borrowed(s.as_chunks::<3>().0),
            Cow::Owned(v) => Cow::Owned(v.as_chunks::<3>().0.to_vec()),
        }
    }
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
    ) -> PyResult<(Arr2<'py, f64>, Arr2<'py, i64>)> {
        let q = Points3::new(queries, "KdTree.query queries")?;
        let rows = q.rows();
        let (idx, dist) = run_detached(py, "KdTree.query", || self.inner.knn_batch(&rows, k))?;
        let n = q.len();
        Ok((array2(py, dist, (n, k))?, array2(py, indices_i64(idx), (n, k))?))
    }

    /// The nearest point of each query: `(dist (Q,) float64 mm, idx (Q,) int64)`.
    fn nearest<'py>(
        &self,
        py: Python<'py>,
        queries: &Bound<'py, PyAny>,
    ) -> PyResult<(Arr1<'py, f64>, Arr1<'py, i64>)> {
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
    ) -> PyResult<(Arr1<'py, i64>, Arr1<'py, i64>, Arr1<'py, f64>)> {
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
) -> PyResult<(Arr1<'py, f64>, Arr1<'py, i64>, Arr2<'py, f64>)> {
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
) -> PyResult<Arr1<'py, bool>> {
    let s = Points3::new(starts, "segments_occluded starts")?;
    let e = Points3::new(ends, "segments_occluded ends")?;
    let (s, e) = (s.rows(), e.rows());
    let mesh = &mesh.get().inner;
    let occ = run_detached(py, "segments_occluded", || cvrepair::raycast::segments_occluded(mesh, &s, &e, eps_mm))?;
    Ok(PyArray1::from_vec(py, occ))
}

// ---------------------------------------------------------------------------------------------
// frame chain

/// Read one 4x4 float64 rigid transform; errors name `what`.
fn transform4(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<Matrix4<f64>> {
    let arr = obj.extract::<numpy::PyReadonlyArray2<'_, f64>>().map_err(|_| {
        InputError::new_err(format!("{what}: expected a (4, 4) float64 homogeneous rigid transform, got {}", describe(obj)))
    })?;
    crate::convert::transform(&arr, what)
}

/// Read a (K, 4, 4) stack of rigid transforms (a single (4, 4) counts as K = 1).
fn transforms4(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<Vec<Matrix4<f64>>> {
    let expect = "a (K, 4, 4) float64 array of rigid transforms";
    let arr = obj
        .extract::<PyReadonlyArrayDyn<'_, f64>>()
        .map_err(|_| InputError::new_err(format!("{what}: expected {expect}, got {}", describe(obj))))?;
    let shape = arr.shape().to_vec();
    if shape.len() == 2 {
        return Ok(vec![transform4(obj, what)?]);
    }
    if shape.len() != 3 || shape[1] != 4 || shape[2] != 4 {
        return Err(InputError::new_err(format!("{what}: expected {expect}, got shape {shape:?}")));
    }
    let v = arr.as_array();
    Ok((0..shape[0]).map(|k| Matrix4::from_fn(|r, c| v[[k, r, c]])).collect())
}

/// A 1-D float64 array of exactly `n` values.
fn vector_f64<'py>(obj: &Bound<'py, PyAny>, n: usize, what: &str) -> PyResult<PyReadonlyArrayDyn<'py, f64>> {
    let expect = format!("a ({n},) float64 array (one per profile)");
    let arr = array::<f64>(obj, 1, what, &expect)?;
    if arr.shape()[0] != n {
        return Err(InputError::new_err(format!("{what}: expected {expect}, got shape {:?}", arr.shape())));
    }
    Ok(arr)
}

/// A 1-D integer array of exactly `n` values as i32 (int32 borrowed; int64 converted with a
/// range check).
fn vector_i32(obj: &Bound<'_, PyAny>, n: usize, what: &str) -> PyResult<Vec<i32>> {
    let expect = format!("a ({n},) int32 array (one per profile)");
    let values: Vec<i32> = if let Ok(a) = obj.extract::<PyReadonlyArrayDyn<'_, i32>>() {
        if a.ndim() != 1 {
            return Err(InputError::new_err(format!("{what}: expected {expect}, got shape {:?}", a.shape())));
        }
        row_major(&a).into_owned()
    } else if let Ok(a) = obj.extract::<PyReadonlyArrayDyn<'_, i64>>() {
        if a.ndim() != 1 {
            return Err(InputError::new_err(format!("{what}: expected {expect}, got shape {:?}", a.shape())));
        }
        let mut out = Vec::with_capacity(a.len());
        for (i, &v) in a.as_array().iter().enumerate() {
            out.push(i32::try_from(v).map_err(|_| InputError::new_err(format!("{what}[{i}] = {v} does not fit in int32")))?);
        }
        out
    } else {
        return Err(InputError::new_err(format!("{what}: expected {expect}, got {}", describe(obj))));
    };
    if values.len() != n {
        return Err(InputError::new_err(format!("{what}: expected {expect}, got {} values", values.len())));
    }
    Ok(values)
}

/// Reconstructed points with provenance: (points, profile, index, station).
type Provenanced<'py> = (Arr2<'py, f64>, Arr1<'py, i32>, Arr1<'py, i32>, Arr1<'py, i32>);

/// Profile grids x, z as float32 or float64 (M, P) arrays (both the same dtype).
enum Grid<'py> {
    F32(PyReadonlyArrayDyn<'py, f32>, PyReadonlyArrayDyn<'py, f32>),
    F64(PyReadonlyArrayDyn<'py, f64>, PyReadonlyArrayDyn<'py, f64>),
}

impl<'py> Grid<'py> {
    fn new(x: &Bound<'py, PyAny>, z: &Bound<'py, PyAny>) -> PyResult<Self> {
        let expect = "an (M, P) float32 (or float64) array of laser coordinates in mm, NaN = invalid";
        let grid = if x.extract::<PyReadonlyArrayDyn<'py, f32>>().is_ok() {
            Grid::F32(array::<f32>(x, 2, "x", expect)?, array::<f32>(z, 2, "z (same dtype as x)", expect)?)
        } else {
            Grid::F64(array::<f64>(x, 2, "x", expect)?, array::<f64>(z, 2, "z (same dtype as x)", expect)?)
        };
        let (sx, sz) = match &grid {
            Grid::F32(a, b) => (a.shape().to_vec(), b.shape().to_vec()),
            Grid::F64(a, b) => (a.shape().to_vec(), b.shape().to_vec()),
        };
        if sx != sz {
            return Err(InputError::new_err(format!("x has shape {sx:?} but z has shape {sz:?}; expected the same (M, P)")));
        }
        Ok(grid)
    }

    fn shape(&self) -> (usize, usize) {
        let s = match self {
            Grid::F32(a, _) => a.shape(),
            Grid::F64(a, _) => a.shape(),
        };
        (s[0], s[1])
    }
}

/// Laser profile points to `frame` ("laser" | "table" | "stage" | "part"), per CONVENTIONS:
/// `p_P = inv(T_stage_part0) Rx(-theta) inv(T_table_stage) T_table_laser[station] (x, 0, z)`.
///
/// `x`, `z`: (M, P) float32/float64 laser coordinates, mm, NaN = invalid (dropped); `theta`:
/// (M,) float64 stage angle, rad; `station`: (M,) int32 index into `T_table_laser` (K, 4, 4).
/// Returns `(points (N, 3) float64 mm, profile (N,) int32, index (N,) int32, station (N,)
/// int32)` in profile order. `keep` ((M, P) bool, optional, e.g. from `spike_filter`) drops
/// the points where it is False. Parallel, GIL released.
#[pyfunction]
#[allow(non_snake_case)]
#[allow(clippy::too_many_arguments)]
#[pyo3(signature = (x, z, theta, station, T_table_laser, T_table_stage, T_stage_part0, frame = "part", keep = None))]
fn laser_to_frame<'py>(
    py: Python<'py>,
    x: &Bound<'py, PyAny>,
    z: &Bound<'py, PyAny>,
    theta: &Bound<'py, PyAny>,
    station: &Bound<'py, PyAny>,
    T_table_laser: &Bound<'py, PyAny>,
    T_table_stage: &Bound<'py, PyAny>,
    T_stage_part0: &Bound<'py, PyAny>,
    frame: &str,
    keep: Option<&Bound<'py, PyAny>>,
) -> PyResult<Provenanced<'py>> {
    let frame: cvrepair::frames::Frame = frame.parse().map_err(crate::errors::to_py)?;
    let grid = Grid::new(x, z)?;
    let (m, p) = grid.shape();
    let theta = vector_f64(theta, m, "theta")?;
    let theta = row_major(&theta);
    let station = vector_i32(station, m, "station")?;
    let keep = keep
        .map(|k| {
            let expect = format!("an ({m}, {p}) bool keep mask like the one spike_filter returns");
            let a = array::<bool>(k, 2, "keep", &expect)?;
            if a.shape() != [m, p] {
                return Err(InputError::new_err(format!("keep: expected {expect}, got shape {:?}", a.shape())));
            }
            Ok(a)
        })
        .transpose()?;
    let keep = keep.as_ref().map(|k| row_major(k));
    let chain = cvrepair::frames::FrameChain::new(
        transforms4(T_table_laser, "T_table_laser")?,
        transform4(T_table_stage, "T_table_stage")?,
        transform4(T_stage_part0, "T_stage_part0")?,
    )
    .map_err(crate::errors::to_py)?;
    let rec = match &grid {
        Grid::F32(xa, za) => {
            let (xs, zs) = (row_major(xa), row_major(za));
            run_detached(py, "laser_to_frame", || {
                let mut g = cvrepair::frames::ProfileGrid::new(&xs, &zs, m, p, &theta, &station)?;
                if let Some(k) = &keep {
                    g = g.with_keep(k)?;
                }
                cvrepair::frames::laser_to_frame(&g, &chain, frame)
            })?
        }
        Grid::F64(xa, za) => {
            let (xs, zs) = (row_major(xa), row_major(za));
            run_detached(py, "laser_to_frame", || {
                let mut g = cvrepair::frames::ProfileGrid::new(&xs, &zs, m, p, &theta, &station)?;
                if let Some(k) = &keep {
                    g = g.with_keep(k)?;
                }
                cvrepair::frames::laser_to_frame(&g, &chain, frame)
            })?
        }
    };
    Ok((
        points_out(py, rec.points)?,
        PyArray1::from_vec(py, rec.profile),
        PyArray1::from_vec(py, rec.index),
        PyArray1::from_vec(py, rec.station),
    ))
}

/// `p_a = T_a_b @ p_b` for (N, 3) float64 points (mm); `T_a_b` a finite 4x4 with last row
/// 0 0 0 1. Parallel, GIL released.
#[pyfunction]
#[allow(non_snake_case)]
fn transform_points<'py>(
    py: Python<'py>,
    T_a_b: &Bound<'py, PyAny>,
    points: &Bound<'py, PyAny>,
) -> PyResult<Arr2<'py, f64>> {
    let expect = "a (4, 4) float64 homogeneous transform";
    let arr = array::<f64>(T_a_b, 2, "T_a_b", expect)?;
    if arr.shape() != [4, 4] {
        return Err(InputError::new_err(format!("T_a_b: expected {expect}, got shape {:?}", arr.shape())));
    }
    let v = arr.as_array();
    let t = Matrix4::from_fn(|r, c| v[[r, c]]);
    let pts = Points3::new(points, "transform_points points")?;
    let rows = pts.rows();
    let out = run_detached(py, "transform_points", || cvrepair::frames::transform_points(&t, &rows))?;
    points_out(py, out)
}

// ---------------------------------------------------------------------------------------------
// filters

/// Keep mask of the spike / mixed-pixel filter along each profile (laser frame, mm).
///
/// `x`, `z`: (M, P) float32/float64, NaN = invalid (never kept). Each point is predicted from its
/// valid neighbours (up to `window` per side within `max_index_span` columns) by lines or
/// parabolas in their principal frame, with standard errors from the depth noise `noise_mm`
/// (sigma, include quantization). Inside a smooth surface a two-sided fit decides (`k_sigma`);
/// near steps a point between two disagreeing sides, far from both (`k_mixed`), is a mixed
/// pixel, and any other point needs one side's support (`k_sigma`, plus the curvature bias of
/// a surface of radius >= `min_radius_mm`); `floor_mm` is always accepted. See the
/// `cvrepair::filters` docs for the math. Returns keep (M, P) bool. Parallel, GIL released.
#[pyfunction]
#[allow(clippy::too_many_arguments)]
#[pyo3(signature = (x, z, noise_mm, k_sigma = 4.5, floor_mm = 0.02, window = 10, max_index_span = 16, k_mixed = 2.5, min_radius_mm = 10.0))]
fn spike_filter<'py>(
    py: Python<'py>,
    x: &Bound<'py, PyAny>,
    z: &Bound<'py, PyAny>,
    noise_mm: f64,
    k_sigma: f64,
    floor_mm: f64,
    window: usize,
    max_index_span: usize,
    k_mixed: f64,
    min_radius_mm: f64,
) -> PyResult<Arr2<'py, bool>> {
    let params =
        cvrepair::filters::SpikeParams { window, noise_mm, k_sigma, k_mixed, floor_mm, min_radius_mm, max_index_span };
    let grid = Grid::new(x, z)?;
    let (m, p) = grid.shape();
    let keep = match &grid {
        Grid::F32(xa, za) => {
            let (xs, zs) = (row_major(xa), row_major(za));
            run_detached(py, "spike_filter", || cvrepair::filters::spike_mask(&xs, &zs, m, p, &params))?
        }
        Grid::F64(xa, za) => {
            let (xs, zs) = (row_major(xa), row_major(za));
            run_detached(py, "spike_filter", || cvrepair::filters::spike_mask(&xs, &zs, m, p, &params))?
        }
    };
    array2(py, keep, (m, p))
}

/// Keep mask (N,) bool of statistical outlier removal: point i is an outlier when the mean
/// distance to its `k` nearest other points exceeds mean + std_ratio * std over the cloud.
#[pyfunction]
#[pyo3(signature = (points, k = 16, std_ratio = 2.0))]
fn statistical_outliers<'py>(
    py: Python<'py>,
    points: &Bound<'py, PyAny>,
    k: usize,
    std_ratio: f64,
) -> PyResult<Arr1<'py, bool>> {
    let pts = Points3::new(points, "statistical_outliers points")?;
    let rows = pts.rows();
    let keep = run_detached(py, "statistical_outliers", || cvrepair::filters::statistical_outliers(&rows, k, std_ratio))?;
    Ok(PyArray1::from_vec(py, keep))
}

/// Indices (increasing, int64) of one point per occupied voxel of edge `voxel_mm` (voxels
/// aligned to the frame's origin; the point nearest the voxel's centroid represents it).
#[pyfunction]
fn voxel_downsample<'py>(py: Python<'py>, points: &Bound<'py, PyAny>, voxel_mm: f64) -> PyResult<Arr1<'py, i64>> {
    let pts = Points3::new(points, "voxel_downsample points")?;
    let rows = pts.rows();
    let idx = run_detached(py, "voxel_downsample", || cvrepair::filters::voxel_downsample(&rows, voxel_mm))?;
    Ok(PyArray1::from_vec(py, indices_i64(idx)))
}

/// Normals by PCA of each point's `k` nearest points, oriented toward `viewpoints` ((3,) for
/// one scanner position, or (N, 3) one per point; mm, the cloud's frame). Returns
/// `(normals (N, 3) unit, variation (N,) = l_min / trace, 0 on a plane)`.
#[pyfunction]
#[pyo3(signature = (points, viewpoints, k = 16))]
fn estimate_normals<'py>(
    py: Python<'py>,
    points: &Bound<'py, PyAny>,
    viewpoints: &Bound<'py, PyAny>,
    k: usize,
) -> PyResult<(Arr2<'py, f64>, Arr1<'py, f64>)> {
    let pts = Points3::new(points, "estimate_normals points")?;
    let rows = pts.rows();
    let expect = "a (3,) float64 viewpoint or an (N, 3) float64 array of viewpoints in mm";
    let single: Option<[f64; 3]> = match viewpoints.extract::<PyReadonlyArrayDyn<'_, f64>>() {
        Ok(a) if a.ndim() == 1 && a.shape()[0] == 3 => {
            let v = row_major(&a);
            Some([v[0], v[1], v[2]])
        }
        Ok(a) if a.ndim() == 2 => None,
        Ok(a) => {
            return Err(InputError::new_err(format!("viewpoints: expected {expect}, got shape {:?}", a.shape())));
        }
        Err(_) => return Err(InputError::new_err(format!("viewpoints: expected {expect}, got {}", describe(viewpoints)))),
    };
    let (normals, variation) = match single {
        Some(v) => run_detached(py, "estimate_normals", || {
            cvrepair::filters::estimate_normals(&rows, k, cvrepair::filters::Viewpoints::Single(v))
        })?,
        None => {
            let views = Points3::new(viewpoints, "viewpoints")?;
            let vrows = views.rows();
            run_detached(py, "estimate_normals", || {
                cvrepair::filters::estimate_normals(&rows, k, cvrepair::filters::Viewpoints::PerPoint(&vrows))
            })?
        }
    };
    Ok((points_out(py, normals)?, PyArray1::from_vec(py, variation)))
}

/// Register this domain's functions on the module.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyKdTree>()?;
    m.add_function(wrap_pyfunction!(cast_rays, m)?)?;
    m.add_function(wrap_pyfunction!(segments_occluded, m)?)?;
    m.add_function(wrap_pyfunction!(laser_to_frame, m)?)?;
    m.add_function(wrap_pyfunction!(transform_points, m)?)?;
    m.add_function(wrap_pyfunction!(spike_filter, m)?)?;
    m.add_function(wrap_pyfunction!(statistical_outliers, m)?)?;
    m.add_function(wrap_pyfunction!(voxel_downsample, m)?)?;
    m.add_function(wrap_pyfunction!(estimate_normals, m)?)?;
    Ok(())
}
