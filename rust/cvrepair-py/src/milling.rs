//! Milling bindings: the cylindrical height field (radial dexels) of a turned part's stock,
//! cutters, material removal along moves, engagement queries and mesh export.
//!
//! Everything is in the part frame P, mm and rad; the stock's centre line is +x_P.

use numpy::ndarray::Array2;
use numpy::{IntoPyArray, PyArray1, PyArray2, PyReadonlyArray1, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use cvrepair::dexel::{Move, Stock};
use cvrepair::grid::{Cutter, CutterKind};

use crate::convert::points_slice;
use crate::errors::{run_detached, InputError};
use crate::mesh::PyMesh;

/// A milling cutter: `Cutter(kind: "flat" | "ball", radius_mm, length_mm)`; `length_mm` is the
/// body above the tip that can touch the stock (flutes and holder), > radius for a ball end.
#[pyclass(name = "Cutter", module = "cvrepair_rs._native", frozen)]
#[derive(Clone)]
pub struct PyCutter {
    inner: Cutter,
}

#[pymethods]
impl PyCutter {
    #[new]
    fn new(kind: &str, radius_mm: f64, length_mm: f64) -> PyResult<Self> {
        let k = CutterKind::parse(kind).map_err(crate::errors::to_py)?;
        Ok(PyCutter { inner: Cutter::new(k, radius_mm, length_mm).map_err(crate::errors::to_py)? })
    }
    /// "flat" or "ball".
    #[getter]
    fn kind(&self) -> &'static str {
        match self.inner.kind {
            CutterKind::Flat => "flat",
            CutterKind::Ball => "ball",
        }
    }
    /// Cutter radius, mm.
    #[getter]
    fn radius_mm(&self) -> f64 {
        self.inner.radius
    }
    /// Body length above the tip, mm.
    #[getter]
    fn length_mm(&self) -> f64 {
        self.inner.length
    }
    fn __repr__(&self) -> String {
        format!("Cutter({:?}, radius_mm={}, length_mm={})", self.kind(), self.inner.radius, self.inner.length)
    }
}

/// The stock of a turned part as radii r(phi, x) on the full-turn cylindrical grid (part frame,
/// mm, rad): rows are `phi_j = j * 2 pi / n_phi` (the part's azimuth, about +x_P from +y_P
/// toward +z_P), columns `x_i = x_min + i * dx`. A ray's material is `0 <= rho <= r`.
#[pyclass(name = "Stock", module = "cvrepair_rs._native")]
pub struct PyStock {
    inner: Stock,
}

fn moves_from(
    starts: &PyReadonlyArray2<'_, f64>,
    ends: &PyReadonlyArray2<'_, f64>,
    axes_start: &PyReadonlyArray2<'_, f64>,
    axes_end: Option<&PyReadonlyArray2<'_, f64>>,
) -> PyResult<Vec<Move>> {
    let s = points_slice(starts, "starts")?;
    let e = points_slice(ends, "ends")?;
    let a0 = points_slice(axes_start, "axes_start")?;
    let a1 = match axes_end {
        Some(a) => points_slice(a, "axes_end")?,
        None => a0,
    };
    let n = s.len() / 3;
    if e.len() != s.len() || a0.len() != s.len() || a1.len() != s.len() {
        return Err(InputError::new_err(format!(
            "cut: starts, ends and axes must all be (N, 3) with the same N; got {}, {}, {}, {} rows",
            n,
            e.len() / 3,
            a0.len() / 3,
            a1.len() / 3
        )));
    }
    let v = |a: &[f64], k: usize| [a[3 * k], a[3 * k + 1], a[3 * k + 2]];
    Ok((0..n).map(|k| Move { start: v(s, k), end: v(e, k), axis_start: v(a0, k), axis_end: v(a1, k) }).collect())
}

fn vec3(a: &PyReadonlyArray1<'_, f64>, what: &str) -> PyResult<[f64; 3]> {
    crate::convert::vec3(&a.as_array().to_vec(), what)
}

fn one_move(start: &PyReadonlyArray1<'_, f64>, end: &PyReadonlyArray1<'_, f64>, axis: &PyReadonlyArray1<'_, f64>) -> PyResult<Move> {
    let a = vec3(axis, "axis")?;
    Ok(Move { start: vec3(start, "start")?, end: vec3(end, "end")?, axis_start: a, axis_end: a })
}

fn engagement_dict<'py>(py: Python<'py>, e: &cvrepair::dexel::Engagement) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("volume_mm3", e.volume_mm3)?;
    d.set_item("depth_max_mm", e.depth_max_mm)?;
    d.set_item("lateral_min_mm", e.lateral_min_mm)?;
    d.set_item("lateral_max_mm", e.lateral_max_mm)?;
    d.set_item("lateral_centroid_mm", e.lateral_centroid_mm)?;
    d.set_item("rays_cut", e.rays_cut)?;
    Ok(d)
}

#[pymethods]
impl PyStock {
    /// A stock of constant radius `radius_mm` over `[x_min_mm, x_max_mm]` on n_phi x n_x rays.
    #[new]
    fn new(x_min_mm: f64, x_max_mm: f64, n_phi: usize, n_x: usize, radius_mm: f64) -> PyResult<Self> {
        Ok(PyStock {
            inner: Stock::new(x_min_mm, x_max_mm, n_phi, n_x, radius_mm).map_err(crate::errors::to_py)?,
        })
    }

    /// A stock from explicit radii, an (n_phi, n_x) float64 array in mm.
    #[staticmethod]
    fn from_radii(x_min_mm: f64, x_max_mm: f64, radii: PyReadonlyArray2<'_, f64>) -> PyResult<Self> {
        let shape = radii.shape();
        let (nt, nx) = (shape[0], shape[1]);
        let v: Vec<f64> = radii.as_array().iter().cloned().collect();
        Ok(PyStock { inner: Stock::from_radii(x_min_mm, x_max_mm, nt, nx, v).map_err(crate::errors::to_py)? })
    }

    /// Sample a part-frame mesh's outer surface: rays cast inward from `r_max_mm` (beyond the
    /// mesh); a ray that meets nothing gets radius 0.
    #[staticmethod]
    fn from_mesh(
        py: Python<'_>,
        mesh: PyRef<'_, PyMesh>,
        x_min_mm: f64,
        x_max_mm: f64,
        n_phi: usize,
        n_x: usize,
        r_max_mm: f64,
    ) -> PyResult<Self> {
        let m = &mesh.inner;
        let inner = run_detached(py, "Stock.from_mesh", || {
            Stock::from_mesh(m, x_min_mm, x_max_mm, n_phi, n_x, r_max_mm)
        })?;
        Ok(PyStock { inner })
    }

    /// An independent copy.
    fn copy(&self) -> Self {
        PyStock { inner: self.inner.clone() }
    }

    /// Number of phi rows.
    #[getter]
    fn n_phi(&self) -> usize {
        self.inner.n_phi()
    }
    /// Number of x columns.
    #[getter]
    fn n_x(&self) -> usize {
        self.inner.n_x()
    }
    /// Angular pitch, rad.
    #[getter]
    fn d_phi(&self) -> f64 {
        self.inner.d_phi()
    }
    /// Axial pitch, mm.
    #[getter]
    fn dx(&self) -> f64 {
        self.inner.dx()
    }
    /// (x_min, x_max), mm.
    #[getter]
    fn x_range(&self) -> (f64, f64) {
        self.inner.x_range()
    }
    /// Azimuth phi of every row, rad, shape (n_phi,).
    #[getter]
    fn phi<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_vec(py, (0..self.inner.n_phi()).map(|j| self.inner.phi(j)).collect())
    }
    /// The grid of rays as `(phi0, dphi, n_phi, x0, dx, n_x)` (rad, mm), the form
    /// `cvrepair_rs.grid.CylGrid.from_native` takes.
    #[getter]
    fn grid(&self) -> (f64, f64, usize, f64, f64, usize) {
        let g = self.inner.grid();
        (g.phi0, g.dphi, g.n_phi, g.x0, g.dx, g.n_x)
    }
    /// x of every column, mm, shape (n_x,).
    #[getter]
    fn x<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_vec(py, (0..self.inner.n_x()).map(|i| self.inner.x(i)).collect())
    }
    /// A copy of the radii, (n_phi, n_x) float64, mm.
    #[getter]
    fn radii<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let arr = Array2::from_shape_vec((self.inner.n_phi(), self.inner.n_x()), self.inner.radii().to_vec())
            .map_err(|e| InputError::new_err(format!("radii: {e}")))?;
        Ok(arr.into_pyarray(py))
    }

    /// Material volume inside the surface, mm^3.
    fn volume(&self, py: Python<'_>) -> PyResult<f64> {
        let f = &self.inner;
        run_detached(py, "Stock.volume", || Ok(f.volume()))
    }

    /// Remove what the cutter sweeps along the moves (part frame, mm): tip `starts` -> `ends`,
    /// each (N, 3), with unit tool axes (+z_F, holder -> tip) `axes_start` and optionally
    /// `axes_end` (default: the same). Moves of one call are resolved together. Returns the
    /// volume removed, mm^3. `tolerance_mm` bounds the over-cut on ramps and axis turns.
    #[pyo3(signature = (starts, ends, axes_start, cutter, axes_end=None, tolerance_mm=0.02))]
    fn cut(
        &mut self,
        py: Python<'_>,
        starts: PyReadonlyArray2<'_, f64>,
        ends: PyReadonlyArray2<'_, f64>,
        axes_start: PyReadonlyArray2<'_, f64>,
        cutter: PyRef<'_, PyCutter>,
        axes_end: Option<PyReadonlyArray2<'_, f64>>,
        tolerance_mm: f64,
    ) -> PyResult<f64> {
        let moves = moves_from(&starts, &ends, &axes_start, axes_end.as_ref())?;
        let c = cutter.inner;
        let f = &mut self.inner;
        run_detached(py, "Stock.cut", move || f.cut(&moves, &c, tolerance_mm))
    }

    /// What one straight move (tip `start` -> `end`, mm, unit axis `axis`) would remove, without
    /// removing it. Returns a dict: `volume_mm3`, `depth_max_mm`, `lateral_min_mm`,
    /// `lateral_max_mm`, `lateral_centroid_mm` (lateral unit vector = axis x feed), `rays_cut`.
    #[pyo3(signature = (start, end, axis, cutter, tolerance_mm=0.02))]
    fn engagement<'py>(
        &self,
        py: Python<'py>,
        start: PyReadonlyArray1<'_, f64>,
        end: PyReadonlyArray1<'_, f64>,
        axis: PyReadonlyArray1<'_, f64>,
        cutter: PyRef<'_, PyCutter>,
        tolerance_mm: f64,
    ) -> PyResult<Bound<'py, PyDict>> {
        let mv = one_move(&start, &end, &axis)?;
        let c = cutter.inner;
        let f = &self.inner;
        let e = run_detached(py, "Stock.engagement", move || f.engagement(&mv, &c, tolerance_mm))?;
        engagement_dict(py, &e)
    }

    /// Cut one straight move and return the chip it removed (the same dict as `engagement`
    /// would have returned before the cut).
    #[pyo3(signature = (start, end, axis, cutter, tolerance_mm=0.02))]
    fn cut_engaged<'py>(
        &mut self,
        py: Python<'py>,
        start: PyReadonlyArray1<'_, f64>,
        end: PyReadonlyArray1<'_, f64>,
        axis: PyReadonlyArray1<'_, f64>,
        cutter: PyRef<'_, PyCutter>,
        tolerance_mm: f64,
    ) -> PyResult<Bound<'py, PyDict>> {
        let mv = one_move(&start, &end, &axis)?;
        let c = cutter.inner;
        let f = &mut self.inner;
        let e = run_detached(py, "Stock.cut_engaged", move || f.cut_engaged(&mv, &c, tolerance_mm))?;
        engagement_dict(py, &e)
    }

    /// A copy of this stock whose cuts and engagements visit every ray of each move's bounding
    /// box: the slow reference the default (pruned) search is tested against; same results.
    fn exhaustive_reference(&self) -> Self {
        PyStock { inner: self.inner.clone().with_exhaustive_search(true) }
    }

    /// The outer surface as a closed, outward-oriented mesh (part frame, mm): every
    /// `stride_phi`-th row and `stride_x`-th column, flat end discs. Returns
    /// (vertices (V, 3) float64, faces (F, 3) int64).
    #[pyo3(signature = (stride_phi=1, stride_x=1))]
    fn to_mesh<'py>(
        &self,
        py: Python<'py>,
        stride_phi: usize,
        stride_x: usize,
    ) -> PyResult<(Bound<'py, PyArray2<f64>>, Bound<'py, PyArray2<i64>>)> {
        let f = &self.inner;
        let (v, t) = run_detached(py, "Stock.to_mesh", || f.to_mesh(stride_phi, stride_x))?;
        let nv = v.len();
        let nf = t.len();
        let va = Array2::from_shape_vec((nv, 3), v.into_iter().flatten().collect())
            .map_err(|e| InputError::new_err(format!("to_mesh: {e}")))?;
        let fa = Array2::from_shape_vec((nf, 3), t.into_iter().flatten().map(i64::from).collect())
            .map_err(|e| InputError::new_err(format!("to_mesh: {e}")))?;
        Ok((va.into_pyarray(py), fa.into_pyarray(py)))
    }

    fn __repr__(&self) -> String {
        let (a, b) = self.inner.x_range();
        format!("Stock(x=[{a}, {b}] mm, {} x {} rays)", self.inner.n_phi(), self.inner.n_x())
    }
}

/// Register this domain's classes on the module.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyCutter>()?;
    m.add_class::<PyStock>()?;
    Ok(())
}
