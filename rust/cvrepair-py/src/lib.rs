//! `cvrepair_rs._native`: thin PyO3 bindings over the `cvrepair` core crate.
//!
//! Every function converts its numpy inputs, releases the GIL, runs the core (parallel with
//! rayon), and maps errors through [`errors::run_detached`]. One file per domain.

use pyo3::prelude::*;

mod convert;
mod errors;
mod mesh;
mod geometry;
mod calib;
mod registration;
mod planning;
mod plan;
mod milling;
mod noise;
mod segment;
mod axial_datum;
mod identify;
mod handeye;
mod loop_support;
mod repair_loop;

/// Limit the size of the global rayon pool (call before any parallel work). Batch workers use
/// this so process-level and thread-level parallelism never oversubscribe the cores.
#[pyfunction]
fn set_num_threads(n: usize) -> PyResult<bool> {
    if n == 0 {
        return Err(errors::InputError::new_err("set_num_threads: n must be >= 1"));
    }
    Ok(rayon::ThreadPoolBuilder::new().num_threads(n).build_global().is_ok())
}

/// Number of threads in the rayon pool that core calls run on.
#[pyfunction]
fn num_threads() -> usize {
    rayon::current_num_threads()
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    errors::register(m)?;
    m.add_function(wrap_pyfunction!(set_num_threads, m)?)?;
    m.add_function(wrap_pyfunction!(num_threads, m)?)?;
    mesh::register(m)?;
    geometry::register(m)?;
    calib::register(m)?;
    registration::register(m)?;
    planning::register(m)?;
    plan::register(m)?;
    milling::register(m)?;
    noise::register(m)?;
    segment::register(m)?;
    axial_datum::register(m)?;
    identify::register(m)?;
    handeye::register(m)?;
    loop_support::register(m)?;
    repair_loop::register(m)?;
    Ok(())
}
