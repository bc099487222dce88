//! Rigid transforms and the laser-to-part frame chain.
//!
//! `T_a_b` maps frame-b coordinates to frame a. The chain of CONVENTIONS.md:
//! `p_P = inv(T_S_P0) * Rx(-theta) * inv(T_T_S) * T_T_L * p_L`.

use nalgebra::Matrix4;

use crate::error::{Error, Result};

/// Check that `m` is a finite rigid transform (orthonormal rotation with det +1, last row
/// 0 0 0 1) to within 1e-6; `what` names it in the error.
pub fn validate_rigid(m: &Matrix4<f64>, what: &str) -> Result<()> {
    if m.iter().any(|v| !v.is_finite()) {
        return Err(Error::input(format!("{what}: transform has non-finite entries")));
    }
    let last = m.fixed_view::<1, 4>(3, 0);
    if (last[0].abs() + last[1].abs() + last[2].abs() + (last[3] - 1.0).abs()) > 1e-9 {
        return Err(Error::input(format!(
            "{what}: last row must be [0, 0, 0, 1], got {:?}",
            [last[0], last[1], last[2], last[3]]
        )));
    }
    let r = m.fixed_view::<3, 3>(0, 0).into_owned();
    let ortho = (r.transpose() * r - nalgebra::Matrix3::identity()).norm();
    let det = r.determinant();
    if ortho > 1e-6 || (det - 1.0).abs() > 1e-6 {
        return Err(Error::input(format!(
            "{what}: rotation block is not a proper rotation (|R^T R - I| = {ortho:.3e}, det = {det:.6}); expected an orthonormal matrix with det +1"
        )));
    }
    Ok(())
}
