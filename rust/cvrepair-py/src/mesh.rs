//! `Mesh`: a triangle mesh with its BVH, built once in Rust and shared by ray casting, signed
//! distance and collision bindings.

use numpy::{PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::prelude::*;

use crate::errors::{run_detached, InputError};

/// A triangle mesh (vertices in mm, in the mesh's own frame) with a BVH built once.
///
/// `Mesh(vertices (V, 3) float64, faces (F, 3) int)`. Degenerate and duplicate triangles are
/// dropped (see `dropped_triangles`); `is_oriented` is False for meshes whose signed distances
/// have unreliable signs (not a closed, consistently oriented surface).
#[pyclass(name = "Mesh", module = "cvrepair_rs._native", frozen)]
pub struct PyMesh {
    pub inner: cvrepair::mesh::Mesh,
}

#[pymethods]
impl PyMesh {
    #[new]
    fn new(py: Python<'_>, vertices: PyReadonlyArray2<'_, f64>, faces: PyReadonlyArray2<'_, i64>) -> PyResult<Self> {
        if vertices.shape()[1] != 3 {
            return Err(InputError::new_err(format!(
                "Mesh: vertices must be (V, 3) float64 in mm, got shape {:?}", vertices.shape()
            )));
        }
        if faces.shape()[1] != 3 {
            return Err(InputError::new_err(format!(
                "Mesh: faces must be (F, 3) integer vertex indices, got shape {:?}", faces.shape()
            )));
        }
        let v: Vec<[f64; 3]> = vertices.as_array().rows().into_iter().map(|r| [r[0], r[1], r[2]]).collect();
        let mut f: Vec<[u32; 3]> = Vec::with_capacity(faces.shape()[0]);
        for (i, r) in faces.as_array().rows().into_iter().enumerate() {
            let mut tri = [0u32; 3];
            for k in 0..3 {
                tri[k] = u32::try_from(r[k]).map_err(|_| {
                    InputError::new_err(format!("Mesh: face {i} has index {} outside 0..2^32", r[k]))
                })?;
            }
            f.push(tri);
        }
        let inner = run_detached(py, "Mesh()", move || cvrepair::mesh::Mesh::new(&v, &f))?;
        Ok(PyMesh { inner })
    }

    /// Number of triangles kept.
    #[getter]
    fn num_triangles(&self) -> usize {
        self.inner.num_triangles()
    }

    /// True when signed distances have reliable signs (closed, consistently oriented mesh).
    #[getter]
    fn is_oriented(&self) -> bool {
        self.inner.is_oriented()
    }

    /// Degenerate or duplicate triangles dropped at construction.
    #[getter]
    fn dropped_triangles(&self) -> usize {
        self.inner.dropped_triangles()
    }
}

/// Register the `Mesh` class.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyMesh>()
}
