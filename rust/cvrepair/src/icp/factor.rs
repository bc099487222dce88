//! Per-correspondence factors: residuals, Jacobians and robust weights.
//!
//! ## Parametrisation
//! An update is a small rigid motion applied on the left, in the target frame, *about the
//! centroid `c` of the current source points* and with the rotation scaled by the RMS radius `L`
//! of those points about `c`:
//!
//! ```text
//!   p' = exp([w]x) (p - c) + c + v,     w = w_s / L,    delta = (w_s, v)   (6-vector)
//! ```
//!
//! Rotating about `c` instead of the origin decouples rotation and translation (a part hundreds of
//! mm from the origin otherwise turns every small rotation into a large translation), and scaling by
//! `L` gives all six columns of the Jacobian the same unit (length), so the eigenvalues of the
//! normal equations can be compared with one another: that comparison is the degeneracy test
//! (see [`super::solver`]).
//!
//! With `a = (p - c) / L` and the target point `q` (normal `n`):
//! - point-to-point: `r = p - q` (3 rows), `J = [ -[a]x  I ]`;
//! - point-to-plane: `r = n . (p - q)` (1 row), `J = [ (a x n)^T  n^T ]`.
//!
//! ## Robust kernels (iteratively reweighted least squares)
//! Each factor gets the weight `w(|r|) = rho'(|r|) / |r|` of an M-estimator with threshold
//! `k = c * sigma`, `sigma` the residual scale (given, or 1.4826 * median |r| each iteration):
//! Huber `w = min(1, k/|r|)` (c = 1.345), Tukey's biweight `w = (1 - (r/k)^2)^2` for `|r| < k`
//! else 0 (c = 4.685), Cauchy `w = 1 / (1 + (r/k)^2)` (c = 2.385): the classic 95 %-efficiency
//! constants under Gaussian noise. Tukey gives exactly zero weight to far residuals, which is what
//! keeps a defect region from dragging the alignment.

use nalgebra::{Matrix6, Vector3, Vector6};

/// The residual used per correspondence (serde: `"point_to_point"` / `"point_to_plane"`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    /// Euclidean distance to the closest target point.
    PointToPoint,
    /// Distance to the tangent plane of the target at the closest point.
    PointToPlane,
}

impl Method {
    /// Parse `"point_to_point"` / `"point_to_plane"`.
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "point_to_point" => Some(Method::PointToPoint),
            "point_to_plane" => Some(Method::PointToPlane),
            _ => None,
        }
    }

    /// The name used in parameters and result files.
    pub fn as_str(&self) -> &'static str {
        match self {
            Method::PointToPoint => "point_to_point",
            Method::PointToPlane => "point_to_plane",
        }
    }
}

/// Robust M-estimator kernel (serde: `"none"`, `"huber"`, `"tukey"`, `"cauchy"`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Kernel {
    /// Plain least squares (weight 1).
    None,
    /// Huber: quadratic within the scale, linear beyond (bounded influence, never zero).
    Huber,
    /// Tukey's biweight: residuals beyond the scale get weight 0 (hard redescending).
    Tukey,
    /// Cauchy: weight 1 / (1 + (r / scale)^2) (soft redescending).
    Cauchy,
}

impl Kernel {
    /// Parse `"none"`, `"huber"`, `"tukey"`, `"cauchy"`.
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "none" => Some(Kernel::None),
            "huber" => Some(Kernel::Huber),
            "tukey" => Some(Kernel::Tukey),
            "cauchy" => Some(Kernel::Cauchy),
            _ => None,
        }
    }

    /// The name used in parameters and result files.
    pub fn as_str(&self) -> &'static str {
        match self {
            Kernel::None => "none",
            Kernel::Huber => "huber",
            Kernel::Tukey => "tukey",
            Kernel::Cauchy => "cauchy",
        }
    }

    /// Threshold in units of the residual scale sigma (95 % Gaussian efficiency).
    pub fn tuning_constant(&self) -> f64 {
        match self {
            Kernel::None => f64::INFINITY,
            Kernel::Huber => 1.345,
            Kernel::Tukey => 4.685,
            Kernel::Cauchy => 2.385,
        }
    }

    /// IRLS weight of a residual of magnitude `r` for threshold `k` (same units as `r`).
    #[inline]
    pub fn weight(&self, r: f64, k: f64) -> f64 {
        let r = r.abs();
        match self {
            Kernel::None => 1.0,
            Kernel::Huber => {
                if r <= k { 1.0 } else { k / r }
            }
            Kernel::Tukey => {
                if r >= k {
                    0.0
                } else {
                    let u = r / k;
                    (1.0 - u * u).powi(2)
                }
            }
            Kernel::Cauchy => {
                let u = r / k;
                1.0 / (1.0 + u * u)
            }
        }
    }
}

/// Normal equations accumulated over factors: `H = sum w J^T J`, `g = sum w J^T r`, and the
/// point-to-plane information matrix used for the degeneracy test.
#[derive(Debug, Clone, Copy)]
pub struct Normals {
    /// Gauss-Newton matrix `sum w J^T J` over the twist (rotation rad, translation data units).
    pub h: Matrix6<f64>,
    /// Gradient `sum w J^T r`.
    pub g: Vector6<f64>,
    /// Point-to-plane information matrix, used to find weakly constrained directions.
    pub info: Matrix6<f64>,
    /// Sum of the factors' robust weights.
    pub weight_sum: f64,
}

impl Normals {
    /// All zeros.
    pub fn zero() -> Self {
        Normals { h: Matrix6::zeros(), g: Vector6::zeros(), info: Matrix6::zeros(), weight_sum: 0.0 }
    }

    /// Sum of two partial accumulations (rayon reduce).
    pub fn merge(mut self, o: Normals) -> Self {
        self.h += o.h;
        self.g += o.g;
        self.info += o.info;
        self.weight_sum += o.weight_sum;
        self
    }

    /// Add one correspondence: transformed source point `p`, target point `q`, target normal `n`
    /// (if any), IRLS weight `w`; `c`, `inv_l` are the linearisation centre and 1/L.
    #[inline]
    pub fn add(&mut self, method: Method, p: &Vector3<f64>, q: &Vector3<f64>, n: Option<&Vector3<f64>>, w: f64, c: &Vector3<f64>, inv_l: f64) {
        if w <= 0.0 {
            return;
        }
        let a = (p - c) * inv_l;
        let plane_row = n.map(|n| {
            let an = a.cross(n);
            Vector6::new(an.x, an.y, an.z, n.x, n.y, n.z)
        });
        match (method, plane_row) {
            (Method::PointToPlane, Some(j)) => {
                let r = n.map(|n| n.dot(&(p - q))).unwrap_or(0.0);
                let wj = j * w;
                let jjt = wj * j.transpose();
                self.h += jjt;
                self.info += jjt;
                self.g += wj * r;
            }
            _ => {
                let r = p - q;
                // Rows of J = [-[a]x I] for x, y, z: d(p)/d(w_s) = -[a]x.
                let rows = [
                    Vector6::new(0.0, a.z, -a.y, 1.0, 0.0, 0.0),
                    Vector6::new(-a.z, 0.0, a.x, 0.0, 1.0, 0.0),
                    Vector6::new(a.y, -a.x, 0.0, 0.0, 0.0, 1.0),
                ];
                for (k, j) in rows.iter().enumerate() {
                    let wj = j * w;
                    self.h += wj * j.transpose();
                    self.g += wj * r[k];
                }
                if let Some(j) = plane_row {
                    self.info += (j * w) * j.transpose();
                } else {
                    // Without normals the point-to-point matrix is the only information we have.
                    for j in rows.iter() {
                        self.info += (j * w) * j.transpose();
                    }
                }
            }
        }
        self.weight_sum += w;
    }
}

/// Scalar residual of one correspondence for weighting and statistics: the plane distance for
/// point-to-plane (when a normal exists), the Euclidean distance otherwise.
#[inline]
pub fn residual(method: Method, p: &Vector3<f64>, q: &Vector3<f64>, n: Option<&Vector3<f64>>) -> f64 {
    match (method, n) {
        (Method::PointToPlane, Some(n)) => n.dot(&(p - q)),
        _ => (p - q).norm(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kernels_weigh_inliers_fully_and_outliers_down() {
        for k in [Kernel::Huber, Kernel::Tukey, Kernel::Cauchy] {
            assert!(k.weight(0.0, 1.0) == 1.0, "{k:?}");
            assert!(k.weight(10.0, 1.0) < 0.11, "{k:?}");
        }
        assert_eq!(Kernel::Tukey.weight(1.0, 1.0), 0.0);
        assert!((Kernel::Huber.weight(2.0, 1.0) - 0.5).abs() < 1e-15);
        assert!((Kernel::Cauchy.weight(1.0, 1.0) - 0.5).abs() < 1e-15);
    }

    #[test]
    fn point_to_plane_jacobian_matches_finite_differences() {
        let c = Vector3::new(0.3, -0.2, 0.1);
        let inv_l = 0.5;
        let p = Vector3::new(1.0, 2.0, -0.5);
        let q = Vector3::new(0.9, 2.1, -0.4);
        let n = Vector3::new(1.0, 2.0, 2.0).normalize();
        let mut acc = Normals::zero();
        acc.add(Method::PointToPlane, &p, &q, Some(&n), 1.0, &c, inv_l);
        // g = J^T r with r = n.(p-q): recover J from g / r and compare with numeric derivatives.
        let r0 = residual(Method::PointToPlane, &p, &q, Some(&n));
        let eps = 1e-7;
        for i in 0..6 {
            let mut d = Vector6::zeros();
            d[i] = eps;
            let w = Vector3::new(d[0], d[1], d[2]) * inv_l;
            let rot = nalgebra::Rotation3::new(w);
            let p2 = rot * (p - c) + c + Vector3::new(d[3], d[4], d[5]);
            let numeric = (residual(Method::PointToPlane, &p2, &q, Some(&n)) - r0) / eps;
            assert!((acc.g[i] / r0 - numeric).abs() < 1e-5, "column {i}");
        }
    }
}
