//! One Gauss-Newton step with degeneracy detection ("solution remapping").
//!
//! The normal equations `H delta = -g` are solved only in the subspace the data constrain. The
//! information matrix `I` (point-to-plane, in the scaled parametrisation of [`super::factor`], so
//! all six directions share one unit) is eigen-decomposed, `I = sum lambda_i e_i e_i^T`. A
//! direction is *weak* when `lambda_i < ratio * lambda_max`: moving along it changes the cost by a
//! negligible amount compared with the best-constrained direction, so the data cannot say where
//! the part is along it (a surface of revolution turning about its axis, a cylinder sliding along
//! it, a plane sliding in itself). Following Zhang, Kaess and Singh (ICRA 2016), the step is
//! restricted to the span `B` of the strong eigenvectors:
//!
//! ```text
//!   delta = B (B^T H B)^-1 (-B^T g)
//! ```
//!
//! so the weak directions keep the value of the initial guess (the *prior*, e.g. the stage
//! mounting from calibration) instead of drifting with noise and with the defect region.

use nalgebra::{DMatrix, DVector, Matrix6, SymmetricEigen, Vector6};

use crate::error::{Error, Result};

/// A weak direction of the normal equations, in the scaled twist coordinates `(w_s, v)`.
#[derive(Debug, Clone, Copy)]
pub struct WeakDirection {
    /// Unit eigenvector (6) in scaled twist coordinates.
    pub vector: Vector6<f64>,
    /// `lambda / lambda_max` of this direction.
    pub ratio: f64,
}

/// The outcome of one step.
#[derive(Debug, Clone)]
pub struct Step {
    /// Scaled twist increment `(w_s, v)`.
    pub delta: Vector6<f64>,
    /// Weak directions (empty when all six are constrained).
    pub weak: Vec<WeakDirection>,
    /// All eigenvalue ratios `lambda_i / lambda_max`, ascending.
    pub ratios: [f64; 6],
}

/// Solve one step. `degeneracy_ratio` is the weak threshold; with `hold = false` weak directions
/// are reported but the full system is solved (with a tiny Levenberg damping).
pub fn solve(h: &Matrix6<f64>, g: &Vector6<f64>, info: &Matrix6<f64>, degeneracy_ratio: f64, hold: bool) -> Result<Step> {
    if h.iter().chain(g.iter()).chain(info.iter()).any(|v| !v.is_finite()) {
        return Err(Error::Registration("ICP normal equations are not finite; the input is numerically unusable".into()));
    }
    let eig = SymmetricEigen::new((info + info.transpose()) * 0.5);
    let lmax = eig.eigenvalues.max();
    if !(lmax > 0.0) {
        return Err(Error::Registration(
            "ICP normal equations are empty (no weighted correspondences); the clouds do not overlap".into(),
        ));
    }
    let mut order: Vec<usize> = (0..6).collect();
    order.sort_by(|&a, &b| eig.eigenvalues[a].total_cmp(&eig.eigenvalues[b]));
    let mut ratios = [0.0; 6];
    for (k, &i) in order.iter().enumerate() {
        ratios[k] = (eig.eigenvalues[i] / lmax).max(0.0);
    }
    let mut weak = Vec::new();
    let mut strong = Vec::new();
    for &i in &order {
        let ratio = (eig.eigenvalues[i] / lmax).max(0.0);
        let v: Vector6<f64> = eig.eigenvectors.column(i).into_owned();
        if ratio < degeneracy_ratio {
            weak.push(WeakDirection { vector: v, ratio });
        } else {
            strong.push(v);
        }
    }
    let delta = if hold && !weak.is_empty() {
        let k = strong.len();
        let b = DMatrix::from_fn(6, k, |r, c| strong[c][r]);
        let hd = DMatrix::from_fn(6, 6, |r, c| h[(r, c)]);
        let gd = DVector::from_fn(6, |r, _| g[r]);
        let reduced = b.transpose() * &hd * &b;
        let rhs = -(b.transpose() * gd);
        let y = reduced
            .clone()
            .cholesky()
            .map(|ch| ch.solve(&rhs))
            .or_else(|| reduced.lu().solve(&rhs))
            .ok_or_else(|| Error::Registration("ICP reduced normal equations are singular".into()))?;
        let x = b * y;
        Vector6::from_fn(|r, _| x[r])
    } else {
        let damped = h + Matrix6::identity() * (1e-12 * h.trace().abs().max(1e-300));
        damped
            .cholesky()
            .map(|ch| ch.solve(&(-g)))
            .or_else(|| damped.lu().solve(&(-g)))
            .ok_or_else(|| Error::Registration("ICP normal equations are singular".into()))?
    };
    if delta.iter().any(|v| !v.is_finite()) {
        return Err(Error::Registration("ICP step is not finite".into()));
    }
    Ok(Step { delta, weak, ratios })
}

/// Re-express normal equations written for twists about `c` as twists about `a`, with
/// `shift = (a - c) / L` in the scaled parametrisation: `delta_c = P delta_a` with
/// `P = [[I, 0], [[shift]x, I]]` (because `v_c = v_a - w x (a - c)`), so `H_a = P^T H_c P`,
/// `g_a = P^T g_c`.
///
/// Why: splitting weak from strong directions by orthogonality of twist coordinates is only
/// geometric when the centre lies *on* the weak rotation axis. About a centre off the axis (the
/// centroid of a partial arc of a pipe), a plain translation across the axis is not orthogonal
/// to the axial rotation, so holding the rotation would silently turn the part about its axis.
pub fn recentre(h: &Matrix6<f64>, g: &Vector6<f64>, info: &Matrix6<f64>, shift: &nalgebra::Vector3<f64>) -> (Matrix6<f64>, Vector6<f64>, Matrix6<f64>) {
    let mut p = Matrix6::identity();
    let s = shift;
    // [s]x in the lower-left block.
    let m = nalgebra::Matrix3::new(0.0, -s.z, s.y, s.z, 0.0, -s.x, -s.y, s.x, 0.0);
    p.fixed_view_mut::<3, 3>(3, 0).copy_from(&m);
    let pt = p.transpose();
    (pt * h * p, pt * g, pt * info * p)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weak_direction_is_held_and_the_rest_solved() {
        // Information only in the first five coordinates; the sixth is unobservable.
        let mut h = Matrix6::identity();
        h[(5, 5)] = 1e-9;
        let g = Vector6::new(1.0, 2.0, 3.0, 4.0, 5.0, 6.0);
        let s = solve(&h, &g, &h, 1e-3, true).unwrap();
        assert_eq!(s.weak.len(), 1);
        assert!((s.weak[0].vector[5].abs() - 1.0).abs() < 1e-12);
        for i in 0..5 {
            assert!((s.delta[i] + g[i]).abs() < 1e-12);
        }
        assert!(s.delta[5].abs() < 1e-12, "the weak direction must not move");
        let free = solve(&h, &g, &h, 1e-3, false).unwrap();
        assert!(free.delta[5].abs() > 1e6, "without holding, the unobservable direction runs away");
    }
}
