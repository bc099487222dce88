//! Small numeric helpers shared by the calibration submodules (numpy's semantics where the
//! Python implementation used numpy: median of an even count averages the middle pair, unwrap
//! removes jumps of at least pi).

use nalgebra::{DMatrix, DVector, Matrix4, Rotation3, Unit, Vector3};

pub(crate) use crate::numeric::median;

/// numpy.unwrap of angles (rad): consecutive jumps of pi or more are taken modulo 2 pi.
pub(crate) fn unwrap(theta: &[f64]) -> Vec<f64> {
    use std::f64::consts::PI;
    let mut out = Vec::with_capacity(theta.len());
    let mut correction = 0.0;
    for (i, &t) in theta.iter().enumerate() {
        if i > 0 {
            let d = t - theta[i - 1];
            let mut dd = (d + PI).rem_euclid(2.0 * PI) - PI;
            if dd == -PI && d > 0.0 {
                dd = PI;
            }
            if d.abs() >= PI {
                correction += dd - d;
            }
        }
        out.push(t + correction);
    }
    out
}

/// Linear least squares `min |A x - b|` by SVD (numpy.linalg.lstsq's method).
pub(crate) fn lstsq(a: &DMatrix<f64>, b: &DVector<f64>) -> DVector<f64> {
    let svd = a.clone().svd(true, true);
    let eps = f64::EPSILON * a.nrows().max(a.ncols()) as f64 * svd.singular_values.max();
    svd.solve(b, eps).unwrap_or_else(|_| DVector::zeros(a.ncols()))
}

/// Rotation block of a rigid transform.
pub(crate) fn rot(t: &Matrix4<f64>) -> nalgebra::Matrix3<f64> {
    t.fixed_view::<3, 3>(0, 0).into_owned()
}

/// Column `c` (0..3) of a rigid transform as a 3-vector.
pub(crate) fn col(t: &Matrix4<f64>, c: usize) -> Vector3<f64> {
    Vector3::new(t[(0, c)], t[(1, c)], t[(2, c)])
}

/// Rigid transform from a rotation matrix and a translation.
pub(crate) fn rigid(r: &nalgebra::Matrix3<f64>, t: &Vector3<f64>) -> Matrix4<f64> {
    let mut m = Matrix4::identity();
    m.fixed_view_mut::<3, 3>(0, 0).copy_from(r);
    m[(0, 3)] = t.x;
    m[(1, 3)] = t.y;
    m[(2, 3)] = t.z;
    m
}

/// Rotation of `angle` rad about the unit `axis` (Rodrigues), as a 4x4.
pub(crate) fn axis_angle(axis: &Vector3<f64>, angle: f64) -> Matrix4<f64> {
    let r = Rotation3::from_axis_angle(&Unit::new_unchecked(*axis), angle);
    rigid(r.matrix(), &Vector3::zeros())
}

/// Smallest rotation taking +x to the unit vector `u` (4x4).
pub(crate) fn rot_x_to(u: &Vector3<f64>) -> Matrix4<f64> {
    let x = Vector3::x();
    let axis = x.cross(u);
    let s = axis.norm();
    if s < 1e-15 {
        return Matrix4::identity();
    }
    axis_angle(&(axis / s), s.atan2(x.dot(u)))
}

/// A 4x4 as nested rows (the JSON layout of every transform).
pub(crate) fn rows4(t: &Matrix4<f64>) -> [[f64; 4]; 4] {
    let mut out = [[0.0; 4]; 4];
    for (r, row) in out.iter_mut().enumerate() {
        for (c, v) in row.iter_mut().enumerate() {
            *v = t[(r, c)];
        }
    }
    out
}

/// x_S where the laser plane y_L = 0 of pose `T_S_L` meets the rotation axis (mm).
pub(crate) fn plane_axis_crossing(t_s_l: &Matrix4<f64>) -> f64 {
    let (n, q) = (col(t_s_l, 1), col(t_s_l, 3));
    if n.x.abs() < 1e-9 {
        q.x
    } else {
        n.dot(&q) / n.x
    }
}
