//! The repair loop's own estimators: what a rescan says is left of the defect, and how far the
//! robot falls short of its commands.
//!
//! The loop (scan, identify, plan, mill, rescan; driven from Python, which owns the devices)
//! needs two estimates from each rescan, both in the part frame P on the one cylindrical grid
//! ([`crate::grid::CylGrid`], azimuth `phi`, axis `x`, mm):
//!
//! - [`measure`]: the measured excess above the CAD over the repair region (per-cell medians
//!   of the points' signed deviation, gaps filled, less the level of the untouched ring about
//!   the region, smoothed), the threshold it is judged against (three times the smoothed cells'
//!   noise), and the residual volume with its standard error, from per-cell trimmed means.
//! - [`undercut`]: the robust fit of the robot's under-cut `u = b + g (x - x_ref) + c A`
//!   (systematic offset, drift along the part, compliance per mm^2 of chip) to the per-segment
//!   samples the loop gathers.
//!
//! docs/repair_loop.md gives the reasons behind each rule and the measured results.

pub mod measure;
pub mod undercut;

pub use measure::{binned_median, binned_trimmed_mean, fill_gaps, measure_field, MeasureParams, MeasuredField, TrimmedMeans};
pub use undercut::{fit_undercut, UndercutFitParams, UndercutModel, UndercutSample};
