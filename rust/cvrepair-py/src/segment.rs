//! Segmentation bindings: the unwrapped deviation map of a turned part (`cvrepair::segment`).
//!
//! Fields are (n_phi, n_x) numpy arrays on a full-turn CylGrid (azimuth phi rad about +x of the
//! part frame, x mm); points are given by their unwrapped coordinates. Heavy calls release the GIL.

use numpy::{IntoPyArray, PyArray1, PyArray2, PyReadonlyArray1, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::prelude::*;

use cvrepair::grid::CylGrid;
use cvrepair::segment::{self as core, UnwrappedMap};

use crate::convert::{array2, contiguous};
use crate::errors::{run_detached, InputError};
fn grid_in<'a, T: numpy::Element>(a: &'a PyReadonlyArray2<'_, T>, shape: (usize, usize), what: &str) -> PyResult<&'a [T]> {
    let s = a.shape();
    if (s[0], s[1]) != shape {
        return Err(InputError::new_err(format!("{what}: shape ({}, {}); expected the grid's {:?}", s[0], s[1], shape)));
    }
    contiguous(a, what)
}

fn grid_out<'py, T: numpy::Element>(py: Python<'py>, v: Vec<T>, shape: (usize, usize)) -> PyResult<Bound<'py, PyArray2<T>>> {
    array2(py, v, shape)
}

/// Points binned on the unwrapped (phi, x) grid of a turned part.
///
/// `UnwrappedMap(phi (N,) rad in [0, 2 pi), x (N,) mm, dev (N,) mm, r (N,) mm, grid)`, `grid` the
/// `(phi0, dphi, n_phi, x0, dx, n_x)` of a full-turn CylGrid (cell centres; a point goes to the
/// cell whose extent holds it, x not below `x0 - dx / 2`). Attributes `count`, `sum_dev`, `sum_r`
/// ((n_phi, n_x) float64) and
/// `cell` ((N,) flat cell index per point); methods `smooth`, `plane_heights`.
#[pyclass(name = "UnwrappedMap", module = "cvrepair_rs._native", frozen)]
pub struct PyUnwrappedMap {
    inner: UnwrappedMap,
}

#[pymethods]
impl PyUnwrappedMap {
    #[new]
    fn new(
        py: Python<'_>,
        phi: PyReadonlyArray1<'_, f64>,
        x: PyReadonlyArray1<'_, f64>,
        dev: PyReadonlyArray1<'_, f64>,
        r: PyReadonlyArray1<'_, f64>,
        grid: (f64, f64, usize, f64, f64, usize),
    ) -> PyResult<Self> {
        let grid = CylGrid { phi0: grid.0, dphi: grid.1, n_phi: grid.2, x0: grid.3, dx: grid.4, n_x: grid.5 };
        let (t, xs, d, rr) = (contiguous(&phi, "phi")?, contiguous(&x, "x")?, contiguous(&dev, "dev")?, contiguous(&r, "r")?);
        let inner = run_detached(py, "UnwrappedMap", || UnwrappedMap::new(grid, t, xs, d, rr))?;
        Ok(PyUnwrappedMap { inner })
    }

    #[getter]
    fn shape(&self) -> (usize, usize) {
        (self.inner.grid.n_phi, self.inner.grid.n_x)
    }

    #[getter]
    fn count<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        grid_out(py, self.inner.count.clone(), self.shape())
    }

    #[getter]
    fn sum_dev<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        grid_out(py, self.inner.sum_dev.clone(), self.shape())
    }

    #[getter]
    fn sum_r<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        grid_out(py, self.inner.sum_r.clone(), self.shape())
    }

    #[getter]
    fn cell<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<u32>> {
        self.inner.cell.clone().into_pyarray(py)
    }

    /// Gaussian smoothing (sigma in cells; periodic in phi, zero-padded in x) of a
    /// (n_phi, n_x) float64 field.
    fn smooth<'py>(&self, py: Python<'py>, values: PyReadonlyArray2<'py, f64>, sigma_cells: f64) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let v = grid_in(&values, self.shape(), "values")?;
        let out = run_detached(py, "smooth", || self.inner.smooth(v, sigma_cells))?;
        grid_out(py, out, self.shape())
    }

    /// Height (mm) at the centre of each cell of `cells` ((n,) flat indices) from a plane fitted
    /// to the raw points of its 3 x 3 neighbourhood (`s = r_ref dphi`, `u = dx`); `fallback`
    /// (n,) where fewer than 4 points are there.
    fn plane_heights<'py>(
        &self,
        py: Python<'py>,
        cells: PyReadonlyArray1<'py, i64>,
        r_ref: f64,
        fallback: PyReadonlyArray1<'py, f64>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let c = cells.as_slice().map_err(|_| InputError::new_err("cells: expected a C-contiguous int64 array"))?;
        if let Some(bad) = c.iter().find(|v| **v < 0) {
            return Err(InputError::new_err(format!("cells: index {bad} is negative")));
        }
        let c: Vec<usize> = c.iter().map(|v| *v as usize).collect();
        let fb = contiguous(&fallback, "fallback")?;
        let out = run_detached(py, "plane_heights", || self.inner.plane_heights(&c, r_ref, fb))?;
        Ok(out.into_pyarray(py))
    }
}

/// 8-connected components of a (n_phi, n_x) bool mask, periodic in phi: a list of (n, 2)
/// int64 arrays of (i_phi, i_x) cell indices.
#[pyfunction]
fn grid_components<'py>(py: Python<'py>, mask: PyReadonlyArray2<'py, bool>) -> PyResult<Vec<Bound<'py, PyArray2<i64>>>> {
    let s = mask.shape();
    let (n0, n1) = (s[0], s[1]);
    let m = grid_in(&mask, (n0, n1), "mask")?;
    let comps = run_detached(py, "grid_components", || core::components(m, n0, n1))?;
    comps
        .into_iter()
        .map(|c| {
            let n = c.len();
            let flat: Vec<i64> = c.iter().flat_map(|&f| [(f / n1) as i64, (f % n1) as i64]).collect();
            grid_out(py, flat, (n, 2))
        })
        .collect()
}

/// Grow a (n_phi, n_x) bool `region` by `steps` 8-neighbour rings (periodic in phi) into
/// cells where `free` is True.
#[pyfunction]
fn grid_dilate<'py>(
    py: Python<'py>,
    region: PyReadonlyArray2<'py, bool>,
    free: PyReadonlyArray2<'py, bool>,
    steps: usize,
) -> PyResult<Bound<'py, PyArray2<bool>>> {
    let s = region.shape();
    let shape = (s[0], s[1]);
    let r = grid_in(&region, shape, "region")?;
    let f = grid_in(&free, shape, "free")?;
    let out = run_detached(py, "grid_dilate", || core::dilate(r, f, shape.0, shape.1, steps))?;
    grid_out(py, out, shape)
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyUnwrappedMap>()?;
    m.add_function(wrap_pyfunction!(grid_components, m)?)?;
    m.add_function(wrap_pyfunction!(grid_dilate, m)?)?;
    Ok(())
}
