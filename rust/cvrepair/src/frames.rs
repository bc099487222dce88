//! Rigid transforms and the laser-to-part frame chain (reconstruction).
//!
//! ## Conventions
//! Lengths in mm, angles in rad. `T_a_b` is a 4x4 homogeneous rigid transform mapping frame-b
//! coordinates to frame a, `p_a = T_a_b p_b`, so `T_a_c = T_a_b T_b_c` and
//! `inv(T_a_b) = T_b_a = [R^T, -R^T t; 0, 1]`.
//!
//! ## The chain (CONVENTIONS.md; the paper's Eq. 11 with the misalignment compensated)
//! A profile point `(x, z)` of the line scanner is `p_L = (x, 0, z)` in the laser frame L (the
//! laser plane is `y_L = 0`). With the scanner mounted at `T_T_L[k]` at axial station `k`, the
//! true rotation axis at `T_T_S` in the table frame, the stage at encoder angle `theta` and the
//! part mounted at `T_S_P0` at `theta = 0` (a part point is at `p_S = Rx(theta) T_S_P0 p_P`):
//!
//! ```text
//! p_T = T_T_L[k] p_L                      (table frame: fixed to the cell)
//! p_S = inv(T_T_S) p_T                    (stage frame: the true axis, does not rotate)
//! p_P = inv(T_S_P0) Rx(-theta) p_S        (part frame: turns with the part)
//! ```
//!
//! `Rx(a)` is the right-handed rotation by `a` about +x. Undoing the stage rotation with
//! `Rx(-theta)` is what removes the motion of the part between profiles; undoing `T_S_P0`
//! removes the eccentric misalignment (offset and tilt of the part's centre line against the
//! axis), so a perfectly turned part reconstructs onto its CAD surface.
//!
//! ## Evaluation
//! For each profile `i` the whole chain collapses to one 3x4 affine map `M_i = [A | t]` computed
//! once in `f64`. Because `y_L = 0`, only columns 0 and 2 of `A` are needed:
//! `p = M_i[:, 0] x + M_i[:, 2] z + t`: 6 multiply-adds per point. Profiles are processed in
//! parallel in two passes (count the valid points of each profile, prefix-sum the counts into
//! output offsets, then write every profile's points into its own disjoint slice of the output),
//! so the output is allocated once and is in profile order (row-major over the (M, P) grid),
//! independent of the number of threads.
//!
//! ## Example
//! ```
//! use cvrepair::frames::{laser_to_frame, rx, Frame, FrameChain, ProfileGrid};
//! use nalgebra::Matrix4;
//!
//! // One profile of two points, the second invalid (NaN); scanner at the table origin.
//! let (x, z) = ([10.0f32, f32::NAN], [5.0f32, 1.0]);
//! let grid = ProfileGrid::new(&x, &z, 1, 2, &[std::f64::consts::FRAC_PI_2], &[0]).unwrap();
//! let chain = FrameChain::new(vec![Matrix4::identity()], Matrix4::identity(), Matrix4::identity()).unwrap();
//! let cloud = laser_to_frame(&grid, &chain, Frame::Part).unwrap();
//! assert_eq!(cloud.points.len(), 1);
//! // p_P = Rx(-pi/2) (10, 0, 5) = (10, 5, 0)
//! let p = cloud.points[0];
//! assert!((p[0] - 10.0).abs() < 1e-12 && (p[1] - 5.0).abs() < 1e-12 && p[2].abs() < 1e-12);
//! assert_eq!((cloud.profile[0], cloud.index[0], cloud.station[0]), (0, 0, 0));
//! # let _ = rx(0.0);
//! ```

use nalgebra::{Matrix3x4, Matrix4};
use rayon::prelude::*;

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

/// `Rx(angle)`: right-handed rotation by `angle` (rad) about +x, as a 4x4 transform.
pub fn rx(angle: f64) -> Matrix4<f64> {
    let (s, c) = angle.sin_cos();
    Matrix4::new(
        1.0, 0.0, 0.0, 0.0, //
        0.0, c, -s, 0.0, //
        0.0, s, c, 0.0, //
        0.0, 0.0, 0.0, 1.0,
    )
}

/// Inverse of a rigid transform, `[R^T, -R^T t; 0, 1]` (exact up to rounding, unlike a general
/// inverse; the caller has validated rigidity).
pub fn invert_rigid(m: &Matrix4<f64>) -> Matrix4<f64> {
    let rt = m.fixed_view::<3, 3>(0, 0).transpose();
    let t = -(rt * m.fixed_view::<3, 1>(0, 3));
    let mut out = Matrix4::identity();
    out.fixed_view_mut::<3, 3>(0, 0).copy_from(&rt);
    out.fixed_view_mut::<3, 1>(0, 3).copy_from(&t);
    out
}

/// `p_a = T_a_b p_b` for every point (mm), in parallel. `T_a_b` may be any finite affine 4x4
/// with last row `0 0 0 1` (rigidity is not required here); errors name a bad entry or point.
pub fn transform_points(t_a_b: &Matrix4<f64>, points_b: &[[f64; 3]]) -> Result<Vec<[f64; 3]>> {
    if t_a_b.iter().any(|v| !v.is_finite()) {
        return Err(Error::input("transform_points: T has non-finite entries; expected a finite 4x4"));
    }
    let last = t_a_b.fixed_view::<1, 4>(3, 0);
    if (last[0].abs() + last[1].abs() + last[2].abs() + (last[3] - 1.0).abs()) > 1e-9 {
        return Err(Error::input(format!(
            "transform_points: T's last row must be [0, 0, 0, 1], got {:?}",
            [last[0], last[1], last[2], last[3]]
        )));
    }
    if let Some(i) = points_b.iter().position(|p| p.iter().any(|c| !c.is_finite())) {
        return Err(Error::input(format!(
            "transform_points: point {i} = {:?} is not finite; expected finite mm",
            points_b[i]
        )));
    }
    let m = t_a_b.fixed_view::<3, 4>(0, 0).into_owned();
    Ok(points_b
        .par_iter()
        .with_min_len(4096)
        .map(|p| {
            let mut o = [0.0; 3];
            for (r, out) in o.iter_mut().enumerate() {
                *out = m[(r, 0)] * p[0] + m[(r, 1)] * p[1] + m[(r, 2)] * p[2] + m[(r, 3)];
            }
            o
        })
        .collect())
}

/// The frame reconstructed points are expressed in (see the module docs for the chain).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Frame {
    /// L: the scanner's own frame, `(x, 0, z)`.
    Laser,
    /// T: the work cell, via the scanner's mounting at the profile's station.
    Table,
    /// S: the true rotation axis (does not rotate with the stage).
    Stage,
    /// P: the part's CAD frame (stage rotation and mounting undone).
    Part,
}

impl std::str::FromStr for Frame {
    type Err = Error;

    /// Parse `"laser" | "table" | "stage" | "part"` (case-insensitive).
    fn from_str(s: &str) -> Result<Frame> {
        match s.to_ascii_lowercase().as_str() {
            "laser" => Ok(Frame::Laser),
            "table" => Ok(Frame::Table),
            "stage" => Ok(Frame::Stage),
            "part" => Ok(Frame::Part),
            _ => Err(Error::input(format!(
                "frame = {s:?}; expected one of \"laser\", \"table\", \"stage\", \"part\""
            ))),
        }
    }
}

/// The transforms of the chain: scanner mountings per station, true axis, part mounting.
#[derive(Debug, Clone)]
pub struct FrameChain {
    t_table_laser: Vec<Matrix4<f64>>,
    t_table_stage: Matrix4<f64>,
    t_stage_part0: Matrix4<f64>,
}

impl FrameChain {
    /// Validate and keep the transforms: `T_table_laser[k]` for each of `K >= 1` stations,
    /// `T_table_stage`, `T_stage_part0` (all rigid; errors name the argument, e.g.
    /// `T_table_laser[2]`).
    #[allow(non_snake_case)]
    pub fn new(
        T_table_laser: Vec<Matrix4<f64>>,
        T_table_stage: Matrix4<f64>,
        T_stage_part0: Matrix4<f64>,
    ) -> Result<Self> {
        if T_table_laser.is_empty() {
            return Err(Error::input("T_table_laser: no stations given; expected a (K, 4, 4) array with K >= 1"));
        }
        for (k, t) in T_table_laser.iter().enumerate() {
            validate_rigid(t, &format!("T_table_laser[{k}]"))?;
        }
        validate_rigid(&T_table_stage, "T_table_stage")?;
        validate_rigid(&T_stage_part0, "T_stage_part0")?;
        Ok(FrameChain { t_table_laser: T_table_laser, t_table_stage: T_table_stage, t_stage_part0: T_stage_part0 })
    }

    /// Number of stations K.
    pub fn stations(&self) -> usize {
        self.t_table_laser.len()
    }

    /// `T_frame_L` for a profile at `station` and stage angle `theta` (rad): the 4x4 map from
    /// laser coordinates to `frame`. Panics if `station` is out of range (callers validate).
    pub fn to_frame_from_laser(&self, frame: Frame, station: usize, theta: f64) -> Matrix4<f64> {
        let t_t_l = self.t_table_laser[station];
        match frame {
            Frame::Laser => Matrix4::identity(),
            Frame::Table => t_t_l,
            Frame::Stage => invert_rigid(&self.t_table_stage) * t_t_l,
            Frame::Part => {
                invert_rigid(&self.t_stage_part0) * rx(-theta) * invert_rigid(&self.t_table_stage) * t_t_l
            }
        }
    }
}

/// A scan's profiles as borrowed row-major (M, P) grids of `x_L`, `z_L` (mm, NaN = invalid)
/// plus each profile's stage angle `theta` (rad) and station index.
#[derive(Debug, Clone, Copy)]
pub struct ProfileGrid<'a, F> {
    x: &'a [F],
    z: &'a [F],
    profiles: usize,
    points_per_profile: usize,
    theta: &'a [f64],
    station: &'a [i32],
    keep: Option<&'a [bool]>,
}

impl<'a, F> ProfileGrid<'a, F> {
    /// Also drop the points where `keep` (row-major (M, P), e.g. from
    /// [`crate::filters::spike_mask`]) is false, without copying the grid.
    pub fn with_keep(mut self, keep: &'a [bool]) -> Result<Self> {
        if keep.len() != self.x.len() {
            return Err(Error::input(format!(
                "keep has {} values; expected one per grid point ({} x {} = {})",
                keep.len(),
                self.profiles,
                self.points_per_profile,
                self.x.len()
            )));
        }
        self.keep = Some(keep);
        Ok(self)
    }

    /// Is point `flat` (row-major index) kept by the mask (true when there is none)?
    #[inline]
    fn kept(&self, flat: usize) -> bool {
        self.keep.is_none_or(|k| k[flat])
    }

    /// Check the lengths: `x`, `z` hold `profiles * points_per_profile` values, `theta` and
    /// `station` one per profile; every theta is finite.
    pub fn new(
        x: &'a [F],
        z: &'a [F],
        profiles: usize,
        points_per_profile: usize,
        theta: &'a [f64],
        station: &'a [i32],
    ) -> Result<Self> {
        let n = profiles
            .checked_mul(points_per_profile)
            .ok_or_else(|| Error::input("profile grid too large"))?;
        if x.len() != n || z.len() != n {
            return Err(Error::input(format!(
                "x has {} values and z has {}; expected {profiles} profiles x {points_per_profile} points = {n} each",
                x.len(),
                z.len()
            )));
        }
        if theta.len() != profiles || station.len() != profiles {
            return Err(Error::input(format!(
                "theta has {} values and station has {}; expected one per profile ({profiles})",
                theta.len(),
                station.len()
            )));
        }
        if profiles > i32::MAX as usize || points_per_profile > i32::MAX as usize {
            return Err(Error::input("profile grid exceeds 2^31 profiles or points per profile"));
        }
        if let Some(i) = theta.iter().position(|t| !t.is_finite()) {
            return Err(Error::input(format!("theta[{i}] = {}; expected a finite angle in rad", theta[i])));
        }
        Ok(ProfileGrid { x, z, profiles, points_per_profile, theta, station, keep: None })
    }
}

/// Reconstructed points with their provenance, in profile order.
#[derive(Debug, Clone, Default)]
pub struct Reconstruction {
    /// Points in the requested frame, mm.
    pub points: Vec<[f64; 3]>,
    /// Profile (row of the grid) each point came from.
    pub profile: Vec<i32>,
    /// Index of the point within its profile (column of the grid).
    pub index: Vec<i32>,
    /// Station of the profile (index into `T_table_laser`).
    pub station: Vec<i32>,
}

/// Profiles per parallel task: a few hundred thousand points, enough to amortise scheduling.
const PROFILES_PER_TASK: usize = 64;

/// Map every valid laser point of `grid` to `frame` (module docs), dropping invalid (NaN)
/// points and keeping each point's provenance (profile, index in profile, station).
///
/// A point is valid when both `x` and `z` are finite (and the grid's keep mask, if any, is
/// true); a point with either NaN is dropped. An
/// infinite coordinate is refused (CONVENTIONS: invalid points are NaN, never a sentinel), as is
/// a station outside `0..K`.
pub fn laser_to_frame<F>(grid: &ProfileGrid<'_, F>, chain: &FrameChain, frame: Frame) -> Result<Reconstruction>
where
    F: Copy + Into<f64> + Send + Sync,
{
    let k = chain.stations();
    if let Some(i) = grid.station.iter().position(|&s| s < 0 || s as usize >= k) {
        return Err(Error::input(format!(
            "station[{i}] = {}; expected an index into the {k} scanner poses of T_table_laser (0..{})",
            grid.station[i],
            k - 1
        )));
    }
    let p = grid.points_per_profile;
    let m = grid.profiles;
    if m == 0 || p == 0 {
        return Ok(Reconstruction::default());
    }

    // Pass 1: valid points per task (a block of profiles), refusing infinities.
    let tasks = m.div_ceil(PROFILES_PER_TASK);
    let counts: Vec<usize> = (0..tasks)
        .into_par_iter()
        .map(|t| {
            let rows = t * PROFILES_PER_TASK..((t + 1) * PROFILES_PER_TASK).min(m);
            let (x, z) = (&grid.x[rows.start * p..rows.end * p], &grid.z[rows.start * p..rows.end * p]);
            let mut n = 0usize;
            for (j, (&xv, &zv)) in x.iter().zip(z).enumerate() {
                let (xv, zv): (f64, f64) = (xv.into(), zv.into());
                if xv.is_infinite() || zv.is_infinite() {
                    let flat = rows.start * p + j;
                    return Err(Error::input(format!(
                        "x/z[{}, {}] = ({xv}, {zv}) is infinite; invalid points must be NaN",
                        flat / p,
                        flat % p
                    )));
                }
                n += usize::from(!xv.is_nan() && !zv.is_nan() && grid.kept(rows.start * p + j));
            }
            Ok(n)
        })
        .collect::<Result<_>>()?;
    let total: usize = counts.iter().sum();

    // Pass 2: each task writes into its own disjoint output slices.
    let mut out = Reconstruction {
        points: vec![[0.0; 3]; total],
        profile: vec![0; total],
        index: vec![0; total],
        station: vec![0; total],
    };
    let mut slices = Vec::with_capacity(tasks);
    {
        let (mut pts, mut prof, mut idx, mut sta) =
            (&mut out.points[..], &mut out.profile[..], &mut out.index[..], &mut out.station[..]);
        for (t, &n) in counts.iter().enumerate() {
            let (a, rest_p) = pts.split_at_mut(n);
            let (b, rest_f) = prof.split_at_mut(n);
            let (c, rest_i) = idx.split_at_mut(n);
            let (d, rest_s) = sta.split_at_mut(n);
            slices.push((t, a, b, c, d));
            (pts, prof, idx, sta) = (rest_p, rest_f, rest_i, rest_s);
        }
    }
    slices.into_par_iter().for_each(|(t, pts, prof, idx, sta)| {
        let mut o = 0usize;
        for row in t * PROFILES_PER_TASK..((t + 1) * PROFILES_PER_TASK).min(m) {
            let station = grid.station[row];
            let t_f_l = chain.to_frame_from_laser(frame, station as usize, grid.theta[row]);
            let m34: Matrix3x4<f64> = t_f_l.fixed_view::<3, 4>(0, 0).into_owned();
            let (cx, cz, c0) = (m34.column(0), m34.column(2), m34.column(3));
            let (cx, cz, c0) = ([cx[0], cx[1], cx[2]], [cz[0], cz[1], cz[2]], [c0[0], c0[1], c0[2]]);
            let (xs, zs) = (&grid.x[row * p..(row + 1) * p], &grid.z[row * p..(row + 1) * p]);
            for (j, (&xv, &zv)) in xs.iter().zip(zs).enumerate() {
                let (xv, zv): (f64, f64) = (xv.into(), zv.into());
                if xv.is_nan() || zv.is_nan() || !grid.kept(row * p + j) {
                    continue;
                }
                pts[o] = [
                    cx[0] * xv + cz[0] * zv + c0[0],
                    cx[1] * xv + cz[1] * zv + c0[1],
                    cx[2] * xv + cz[2] * zv + c0[2],
                ];
                prof[o] = row as i32;
                idx[o] = j as i32;
                sta[o] = station;
                o += 1;
            }
        }
    });
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Rotation3, Translation3, Unit, Vector3};

    fn pose(axis: [f64; 3], angle: f64, t: [f64; 3]) -> Matrix4<f64> {
        let r = Rotation3::from_axis_angle(&Unit::new_normalize(Vector3::from(axis)), angle);
        Translation3::from(Vector3::from(t)).to_homogeneous() * r.to_homogeneous()
    }

    #[test]
    fn rigid_inverse_and_composition_identities() {
        let a = pose([0.3, -1.0, 0.2], 0.7, [10.0, -4.0, 250.0]);
        let b = pose([1.0, 0.1, 0.0], -2.1, [-3.0, 0.5, 7.0]);
        assert!((invert_rigid(&a) * a - Matrix4::identity()).norm() < 1e-14);
        assert!((invert_rigid(&(a * b)) - invert_rigid(&b) * invert_rigid(&a)).norm() < 1e-13);
        assert!((rx(0.4) * rx(-0.4) - Matrix4::identity()).norm() < 1e-15);
        assert!((rx(0.3) * rx(0.5) - rx(0.8)).norm() < 1e-15);
        // Rx is right-handed: +y goes to +z for +90 degrees
        let y = rx(std::f64::consts::FRAC_PI_2) * nalgebra::Vector4::new(0.0, 1.0, 0.0, 1.0);
        assert!((y - nalgebra::Vector4::new(0.0, 0.0, 1.0, 1.0)).norm() < 1e-15);
        // transform_points agrees with the matrix product
        let pts = transform_points(&a, &[[1.0, 2.0, 3.0]]).unwrap();
        let v = a * nalgebra::Vector4::new(1.0, 2.0, 3.0, 1.0);
        assert!((pts[0][0] - v[0]).abs() + (pts[0][1] - v[1]).abs() + (pts[0][2] - v[2]).abs() < 1e-12);
        assert!(transform_points(&a, &[[f64::NAN, 0.0, 0.0]]).is_err());
        // the chain to the part is the composition of the chain to the stage
        let chain = FrameChain::new(vec![a], b, pose([0.0, 1.0, 0.3], 0.01, [0.2, 0.3, -0.1])).unwrap();
        let theta = 1.234;
        let lhs = chain.to_frame_from_laser(Frame::Part, 0, theta);
        let rhs = invert_rigid(&chain.t_stage_part0) * rx(-theta) * chain.to_frame_from_laser(Frame::Stage, 0, theta);
        assert!((lhs - rhs).norm() < 1e-12);
        assert!((chain.to_frame_from_laser(Frame::Table, 0, theta) - a).norm() == 0.0);
    }

    /// Scan a cylinder of radius 25 mm about x_P with a misaligned stage, mounting and scanner,
    /// generating exact laser points (on y_L = 0) in f64, and reconstruct them in P.
    #[test]
    fn cylinder_points_reconstruct_onto_the_cylinder() {
        let r = 25.0;
        // cross-section mount: laser plane y_L = 0 perpendicular to the axis (y_L along x_T)
        let laser_to_table_nominal = Matrix4::new(
            0.0, 1.0, 0.0, 0.0, //
            0.0, 0.0, 1.0, 0.0, //
            1.0, 0.0, 0.0, 0.0, //
            0.0, 0.0, 0.0, 1.0,
        );
        let t_t_l: Vec<Matrix4<f64>> = [40.0, 80.0]
            .iter()
            .map(|&s| pose([0.2, 0.1, 1.0], 0.02, [s, 1.5, 120.0]) * laser_to_table_nominal)
            .collect();
        let t_t_s = pose([0.0, 0.3, 1.0], 0.004, [0.0, 0.3, -0.2]);
        let t_s_p0 = pose([0.0, 1.0, 0.2], 0.01, [0.5, 0.6, -0.3]);
        let chain = FrameChain::new(t_t_l.clone(), t_t_s, t_s_p0).unwrap();
        let (m, p) = (24usize, 50usize);
        let mut x = vec![f64::NAN; m * p];
        let mut z = vec![f64::NAN; m * p];
        let theta: Vec<f64> = (0..m).map(|i| i as f64 * 0.27).collect();
        let station: Vec<i32> = (0..m).map(|i| (i % 2) as i32).collect();
        for i in 0..m {
            // L <- P at this profile: inv(T_T_L) T_T_S Rx(theta) T_S_P0
            let a = invert_rigid(&t_t_l[station[i] as usize]) * t_t_s * rx(theta[i]) * t_s_p0;
            for j in 0..p {
                if j % 7 == 3 {
                    continue; // leave some invalid points
                }
                let phi = j as f64 * 0.12;
                let (c, s) = (r * phi.cos(), r * phi.sin());
                // y_L(s_axial) = a[1,0] s + a[1,1] c + a[1,2] s + a[1,3] = 0
                let s_axial = -(a[(1, 1)] * c + a[(1, 2)] * s + a[(1, 3)]) / a[(1, 0)];
                let pl = a * nalgebra::Vector4::new(s_axial, c, s, 1.0);
                assert!(pl[1].abs() < 1e-9);
                x[i * p + j] = pl[0];
                z[i * p + j] = pl[2];
            }
        }
        let grid = ProfileGrid::new(&x, &z, m, p, &theta, &station).unwrap();
        let rec = laser_to_frame(&grid, &chain, Frame::Part).unwrap();
        let expected = x.iter().filter(|v| !v.is_nan()).count();
        assert_eq!(rec.points.len(), expected);
        let mut worst: f64 = 0.0;
        for (k, q) in rec.points.iter().enumerate() {
            worst = worst.max(((q[1] * q[1] + q[2] * q[2]).sqrt() - r).abs());
            let (i, j) = (rec.profile[k] as usize, rec.index[k] as usize);
            assert_eq!(rec.station[k], station[i]);
            // the point is the one generated for (profile i, index j): its angle about x_P
            let phi = j as f64 * 0.12;
            assert!((q[1] - r * phi.cos()).abs() < 1e-9 && (q[2] - r * phi.sin()).abs() < 1e-9);
        }
        assert!(worst < 1e-9, "worst radial error {worst:e} mm");
        // provenance is in profile order
        assert!(rec.profile.windows(2).all(|w| w[0] <= w[1]));
        // a keep mask drops exactly the masked points
        let keep: Vec<bool> = (0..m * p).map(|f| f % 5 != 0).collect();
        let masked = laser_to_frame(&grid.with_keep(&keep).unwrap(), &chain, Frame::Part).unwrap();
        let expected_masked = (0..m * p).filter(|&f| keep[f] && !x[f].is_nan()).count();
        assert_eq!(masked.points.len(), expected_masked);
        assert!(masked.profile.iter().zip(&masked.index).all(|(&i, &j)| (i as usize * p + j as usize) % 5 != 0));
        assert!(grid.with_keep(&keep[1..]).is_err());
        // the laser frame is (x, 0, z) itself
        let lf = laser_to_frame(&grid, &chain, Frame::Laser).unwrap();
        assert!(lf.points.iter().all(|q| q[1] == 0.0));
        assert_eq!(lf.points[0], [x[0], 0.0, z[0]]);
    }

    #[test]
    fn bad_inputs_are_refused_with_names() {
        let id = Matrix4::identity();
        let chain = FrameChain::new(vec![id, id], id, id).unwrap();
        let (x, z) = ([1.0f32, 2.0], [3.0f32, 4.0]);
        let grid = ProfileGrid::new(&x, &z, 2, 1, &[0.0, 0.0], &[0, 2]).unwrap();
        let e = laser_to_frame(&grid, &chain, Frame::Part).unwrap_err().to_string();
        assert!(e.contains("station[1] = 2") && e.contains("2 scanner poses"), "{e}");
        let mut bad = id;
        bad[(0, 0)] = 2.0;
        let e = FrameChain::new(vec![id, id, bad], id, id).unwrap_err().to_string();
        assert!(e.contains("T_table_laser[2]"), "{e}");
        assert!(FrameChain::new(vec![id], id, bad).unwrap_err().to_string().contains("T_stage_part0"));
        assert!(ProfileGrid::new(&x, &z, 3, 1, &[0.0; 3], &[0; 3]).is_err());
        assert!(ProfileGrid::new(&x, &z, 2, 1, &[0.0, f64::NAN], &[0; 2]).unwrap_err().to_string().contains("theta[1]"));
        let xi = [1.0f32, f32::INFINITY];
        let grid = ProfileGrid::new(&xi, &z, 1, 2, &[0.0], &[0]).unwrap();
        assert!(laser_to_frame(&grid, &chain, Frame::Table).unwrap_err().to_string().contains("[0, 1]"));
        assert!("Part".parse::<Frame>().is_ok() && "robot".parse::<Frame>().is_err());
    }
}
