//! # cvrepair: the metrology core
//!
//! Pure-Rust algorithms behind the `cvrepair` Python package, usable from any Rust program.
//! Conventions (frames, units, transforms) follow `CONVENTIONS.md` of the project: lengths in
//! millimetres, angles in radians, rigid transforms as 4x4 homogeneous `f64` matrices where
//! `T_a_b` maps coordinates in frame b to frame a (`p_a = T_a_b * p_b`).
//!
//! One module per job:
//! - [`mesh`]: the validated triangle mesh (parry3d BVH) every mesh query shares.
//! - [`grid`]: the one cylindrical `(phi, x)` grid of a turned part, its height field and the cutter.
//! - [`frames`]: rigid transforms and the laser-to-part frame chain (reconstruction).
//! - [`filters`]: spike / mixed-pixel removal, statistical outliers, voxel grid, normals.
//! - [`noise`]: depth noise, lateral jitter and point spacing measured from a scan's profiles.
//! - [`raycast`]: casting scanner rays against triangle meshes (parry3d BVH).
//! - [`knn`]: nearest-neighbour search (kiddo KD-tree) shared by filters and ICP.
//! - [`conic`]: circle and ellipse fits (algebraic, geometric, robust, batched).
//! - [`cylinder`]: joint rotation-axis / cylinder estimator for calibration.
//! - [`calibrate`]: the calibration stage (paper method, joint estimator, gauge, every std).
//! - [`icp`]: robust, degeneracy-aware ICP (correspondences, factors, solver).
//! - [`sdf`]: signed distance of points to a triangle mesh.
//! - [`segment`]: defect segmentation on the unwrapped grid of a turned part (binning, smoothing,
//!   components, dilation, local plane heights).
//! - [`identify`]: the identify stage (registration, signed deviation, segmentation, defect
//!   figures) on in-memory arrays.
//! - [`toolpath`], [`collision`], [`feed`]: repair tool paths, collision checks, feed scheduling.
//! - [`dexel`]: material removal on a cylindrical height field of a turned part.
//! - [`plan`]: the plan stage: height field from defect points, layered path, checks, feed,
//!   robot frame, G-code and TCP CSV.
//! - [`cut_prediction`]: the repair loop's predicted cut of a planned layer (segment owners).
//! - [`repair_loop`]: the loop's measurement of a rescan (excess, residual volume and its
//!   standard error) and its robust fit of the robot's under-cut.
//! - [`scan_mesh`]: a ray-casting-only mesh for surfaces rescanned once (the machined stock).
//! - [`rim`]: centre of a drilled hole from labelled samples around its rim (posterior mean).
//! - [`axial_datum`]: a scan's position along a turned part's axis from a sloped feature (chamfer, flank).
//! - [`reconstruct`]: profiles to a filtered cloud with the noise and spike settings measured
//!   from the scan (the Python `reconstruct` in Rust).
//! - [`rigid`]: the acceptance rule for transforms read from files (1e-4, projected onto SO(3)).
//! - [`results`]: result files (`calibration.json` read and validated, `defects.json` written).
//! - `archive` (feature `hdf5`): scan archives (HDF5) read and validated.
//! - [`handeye`]: the eye-to-hand stage: marker matching, robust weighted rigid fit, covariance,
//!   leave-one-out (`T_robot_table` from detected marker holes).

#![warn(missing_docs)]

pub mod error;
pub mod mesh;
pub(crate) mod numeric;
pub mod grid;
pub mod frames;
pub mod filters;
pub mod noise;
pub mod raycast;
pub mod knn;
pub mod conic;
pub mod cylinder;
pub mod calibrate;
pub mod icp;
pub mod sdf;
pub mod segment;
pub mod identify;
pub mod toolpath;
pub mod collision;
pub mod feed;
pub mod dexel;
pub mod plan;
pub mod cut_prediction;
pub mod repair_loop;
pub mod scan_mesh;
pub mod rim;
pub mod axial_datum;
pub mod rigid;
pub mod reconstruct;
pub mod results;
#[cfg(feature = "hdf5")]
pub mod archive;
pub mod handeye;

pub use error::{Category, Error, Refusal, Result};

// The crate README's example runs as a doctest so it can never go stale.
#[cfg(doctest)]
#[doc = include_str!("../README.md")]
pub struct ReadmeDoctests;
