//! The joint fit run coarse to fine, shared by the cross-section and the other mounts.

use nalgebra::Matrix4;

use crate::calibrate::{CalibrateParams, Grid};
use crate::cylinder::{self, CylinderModel, Freedom, JointFit, JointOptions, Profiles};
use crate::error::Result;

/// Which parameters a joint fit estimates and the prior std of each (0 = none).
#[derive(Debug, Clone)]
pub(crate) struct JointSetup {
    pub free_rot: [bool; 3],
    pub free_tr: Vec<[bool; 3]>,
    pub free_centre: [bool; 4],
    pub free_radius: bool,
    pub prior: Vec<f64>,
}

impl JointSetup {
    fn freedom(&self) -> Freedom {
        Freedom {
            rotation: self.free_rot,
            translation: self.free_tr.clone(),
            centre: self.free_centre,
            radius: self.free_radius,
            prior_std: self.prior.clone(),
        }
    }
}

/// Every `row_step`-th profile and every `col_step`-th point of `grid` (copies).
pub(crate) fn subsample(grid: &Grid, row_step: usize, col_step: usize) -> (Vec<f64>, Vec<f64>, Vec<f64>, Vec<usize>, usize, usize) {
    let rows: Vec<usize> = (0..grid.m).step_by(row_step).collect();
    let cols: Vec<usize> = (0..grid.p).step_by(col_step).collect();
    let (mut x, mut z) = (Vec::with_capacity(rows.len() * cols.len()), Vec::with_capacity(rows.len() * cols.len()));
    for &r in &rows {
        for &c in &cols {
            x.push(grid.x[r * grid.p + c]);
            z.push(grid.z[r * grid.p + c]);
        }
    }
    let th = rows.iter().map(|&r| grid.theta[r]).collect();
    let st = rows.iter().map(|&r| grid.station[r]).collect();
    (x, z, th, st, rows.len(), cols.len())
}

/// One call of the joint estimator on arrays.
#[allow(clippy::too_many_arguments)]
pub(crate) fn fit_on(
    x: &[f64],
    z: &[f64],
    m: usize,
    p: usize,
    theta: &[f64],
    station: &[usize],
    init: &CylinderModel,
    setup: &JointSetup,
    params: &CalibrateParams,
    max_iter: usize,
) -> Result<JointFit> {
    let profiles = Profiles { x, z, m, p, theta, station };
    let opts = JointOptions { robust: params.robust, max_iter, min_points: 50 };
    cylinder::fit_joint(&profiles, init, &setup.freedom(), &opts)
}

/// The joint fit, coarse to fine: on scans of many profiles the iterations from the initial
/// guess run on every `M / 300`-th profile (every `P / 250`-th point), and the full data only
/// polish the result (one iteration) and give the covariance.
pub(crate) fn joint(
    grid: &Grid,
    poses: &[Matrix4<f64>],
    centre: [f64; 4],
    radius: f64,
    setup: &JointSetup,
    params: &CalibrateParams,
) -> Result<JointFit> {
    joint_with_start(grid, poses, centre, radius, setup, params).map(|(fit, _)| fit)
}

/// [`joint`], also returning the laser poses `T_S_Lk` the full-data fit started from: its
/// priors are centred there (the coarse solution, or `poses` when there is no coarse pass).
pub(crate) fn joint_with_start(
    grid: &Grid,
    poses: &[Matrix4<f64>],
    centre: [f64; 4],
    radius: f64,
    setup: &JointSetup,
    params: &CalibrateParams,
) -> Result<(JointFit, Vec<Matrix4<f64>>)> {
    let stride = (grid.m / 300).max(1);
    let mut init = CylinderModel { t_stage_laser: poses.to_vec(), centre, radius };
    if stride > 1 {
        // The coarse solution only has to land inside the full data's quadratic basin, where one
        // Gauss-Newton step polishes it.
        let (x, z, th, st, m, p) = subsample(grid, stride, (grid.p / 250).max(1));
        let coarse = fit_on(&x, &z, m, p, &th, &st, &init, setup, params, params.max_iter)?;
        init = coarse.model;
    }
    let iters = if stride == 1 { params.max_iter } else { 1 };
    let fit = fit_on(&grid.x, &grid.z, grid.m, grid.p, &grid.theta, &grid.station, &init, setup, params, iters)?;
    Ok((fit, init.t_stage_laser))
}
