//! The part's cylinder and the rim circle: robust Gauss-Newton fits with Tukey weights.

use nalgebra::{Matrix3, SMatrix, SVector, Vector3};

use super::numeric::median;

/// A cylinder about an axis near +x: the point of the axis at x = 0, its unit direction, the
/// radius (mm, the cloud's frame).
#[derive(Debug, Clone, Copy)]
pub(crate) struct AxisCylinder {
    pub point: Vector3<f64>,
    pub axis: Vector3<f64>,
    pub radius: f64,
}

/// Tukey's biweight of residual `res` at robust scale `scale` (c = 4.685).
#[inline]
fn tukey(res: f64, scale: f64) -> f64 {
    let t = res / (4.685 * scale);
    if t.abs() < 1.0 { (1.0 - t * t).powi(2) } else { 0.0 }
}

/// Robust cylinder about an axis near +x (points mm): Gauss-Newton on (y0, z0, tilt y, tilt z,
/// radius) with Tukey weights, so holes and spikes get weight 0. The robust scale never drops
/// below 0.02 mm.
pub(crate) fn fit_cylinder(p: &[[f64; 3]], iters: usize) -> AxisCylinder {
    let (mut y0, mut z0, mut ay, mut az) = (0.0_f64, 0.0_f64, 0.0_f64, 0.0_f64);
    let radial: Vec<f64> = p.iter().map(|q| q[1].hypot(q[2])).collect();
    let mut r = median(&radial);
    let mut res = vec![0.0; p.len()];
    let mut nrm = vec![[0.0; 2]; p.len()];
    for _ in 0..iters {
        let c = Vector3::new(0.0, y0, z0);
        let u = Vector3::new(1.0, ay, az) / (1.0 + ay * ay + az * az).sqrt();
        for (i, q) in p.iter().enumerate() {
            let d = Vector3::new(q[0], q[1], q[2]) - c;
            let perp = d - u * d.dot(&u);
            let rad = perp.norm();
            res[i] = rad - r;
            let m = rad.max(1e-12);
            nrm[i] = [perp[1] / m, perp[2] / m];
        }
        let abs: Vec<f64> = res.iter().map(|x| x.abs()).collect();
        let scale = (1.4826 * median(&abs)).max(0.02);
        let mut a = SMatrix::<f64, 5, 5>::zeros();
        let mut g = SVector::<f64, 5>::zeros();
        for (i, q) in p.iter().enumerate() {
            let w = tukey(res[i], scale);
            if w == 0.0 {
                continue;
            }
            // d(rad)/d(params): moving the axis point by (0, dy, dz) changes rad by -n.(0,dy,dz);
            // tilting by (day, daz) at height x moves the axis point there by x (0, day, daz).
            let j = SVector::<f64, 5>::from([-nrm[i][0], -nrm[i][1], -nrm[i][0] * q[0], -nrm[i][1] * q[0], -1.0]);
            a += j * j.transpose() * w;
            g += j * (w * res[i]);
        }
        a += SMatrix::<f64, 5, 5>::identity() * 1e-9;
        let Some(step) = a.lu().solve(&(-g)) else { break };
        y0 += step[0];
        z0 += step[1];
        ay += step[2];
        az += step[3];
        r += step[4];
        if step.amax() < 1e-9 {
            break;
        }
    }
    AxisCylinder { point: Vector3::new(0.0, y0, z0), axis: Vector3::new(1.0, ay, az) / (1.0 + ay * ay + az * az).sqrt(), radius: r }
}

/// Rotation whose columns are (u, e1, e2): u the cylinder axis, e1 the part of +y across it,
/// e2 = u x e1.
pub(crate) fn cylinder_frame(u: &Vector3<f64>) -> Matrix3<f64> {
    let e1 = (Vector3::new(0.0, 1.0, 0.0) - u * u[1]).normalize();
    Matrix3::from_columns(&[*u, e1, u.cross(&e1)])
}

/// Geometric circle through 2-D points (mm): the algebraic (Kasa) circle as the start, then
/// Gauss-Newton with Tukey weights (robust scale at least 0.03 mm). Returns the centre, the
/// radius and each point's residual (distance to the centre minus the radius).
pub(crate) fn circle_fit(pts: &[[f64; 2]]) -> ([f64; 2], f64, Vec<f64>) {
    let n = pts.len();
    let a = nalgebra::DMatrix::from_fn(n, 3, |i, k| [pts[i][0], pts[i][1], 1.0][k]);
    let b = nalgebra::DVector::from_fn(n, |i, _| pts[i][0] * pts[i][0] + pts[i][1] * pts[i][1]);
    let sol = a.svd(true, true).solve(&b, 1e-15).unwrap_or_else(|_| nalgebra::DVector::from_element(3, f64::NAN));
    let mut c = [sol[0] / 2.0, sol[1] / 2.0];
    let mut r = (sol[2] + c[0] * c[0] + c[1] * c[1]).max(1e-12).sqrt();
    let mut res = vec![0.0; n];
    for _ in 0..30 {
        let mut dist = vec![0.0; n];
        for (i, p) in pts.iter().enumerate() {
            dist[i] = ((p[0] - c[0]).powi(2) + (p[1] - c[1]).powi(2)).sqrt();
            res[i] = dist[i] - r;
        }
        let abs: Vec<f64> = res.iter().map(|x| x.abs()).collect();
        let s = (1.4826 * median(&abs)).max(0.03);
        let mut h = Matrix3::<f64>::zeros();
        let mut g = Vector3::<f64>::zeros();
        for (i, p) in pts.iter().enumerate() {
            let w = tukey(res[i], s);
            if w == 0.0 {
                continue;
            }
            let m = dist[i].max(1e-12);
            let j = Vector3::new(-(p[0] - c[0]) / m, -(p[1] - c[1]) / m, -1.0);
            h += j * j.transpose() * w;
            g += j * (w * res[i]);
        }
        h += Matrix3::identity() * 1e-12;
        let Some(step) = h.lu().solve(&(-g)) else { break };
        c = [c[0] + step[0], c[1] + step[1]];
        r += step[2];
        if step.amax() < 1e-10 {
            break;
        }
    }
    let res = pts.iter().map(|p| ((p[0] - c[0]).powi(2) + (p[1] - c[1]).powi(2)).sqrt() - r).collect();
    (c, r, res)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn circle_through_exact_points_and_one_outlier() {
        let mut pts: Vec<[f64; 2]> = (0..40).map(|k| {
            let a = k as f64 * 0.157;
            [1.0 + 2.5 * a.cos(), -0.5 + 2.5 * a.sin()]
        }).collect();
        pts.push([5.0, 5.0]);
        let (c, r, res) = circle_fit(&pts);
        assert!((c[0] - 1.0).abs() < 1e-9 && (c[1] + 0.5).abs() < 1e-9 && (r - 2.5).abs() < 1e-9, "{c:?} {r}");
        assert!(res[40] > 1.0);
    }
}
