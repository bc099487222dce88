//! Material removal on a cylindrical height field (radial dexels) of a turned part.
//!
//! # Model
//! The stock is stored in the part frame P (mm), whose +x axis is the part's centre line, as a
//! radius on a regular grid of radial rays:
//!
//! ```text
//! phi_j = j * 2 pi / n_phi                (j = 0 .. n_phi-1, periodic)
//! x_i     = x_min + i * (x_max - x_min) / (n_x - 1)      (i = 0 .. n_x-1)
//! ray(j, i, rho) = (x_i, rho cos phi_j, rho sin phi_j)
//! material on ray (j, i) = { rho : 0 <= rho <= r[j, i] }
//! ```
//!
//! phi is the part's azimuth, right-handed about +x_P from +y_P toward +z_P; the rays are the
//! cells of a full-turn [`CylGrid`] (crate::grid), the grid every cylindrical field of the crate
//! uses.
//!
//! # Cutters and swept volumes
//! A cutter is a body of revolution about its axis. `axis` is +z_F of CONVENTIONS (from the
//! holder out through the tip, i.e. pointing into the work); `a_up = -axis` points from the tip
//! toward the holder. With `u = (p - tip) . a_up` and `q` the part of `p - tip` normal to the
//! axis:
//! - flat end mill of radius R and length L: `0 <= u <= L`, `|q| <= R`;
//! - ball end mill: the sphere of radius R about `tip + R a_up`, union the cylinder
//!   `R <= u <= L`, `|q| <= R` above it.
//!
//! A linear move of the tip from A to B with a fixed axis sweeps the Minkowski sum of the body
//! with the segment. When the move is normal to the axis (the usual case: a line along the part,
//! or a step between lines) the flat end mill's swept volume is exactly the prism
//! `0 <= u <= L` over the 2-D stadium `dist(q, [0, B - A]) <= R`; the ball's sphere sweeps
//! exactly the capsule about the segment of centres for any move. A move along the axis (a
//! plunge) lengthens the prism. A move with both components (a ramp) sweeps the convex set
//! `{p : exists t in [0, 1], t du <= u(p) <= t du + L, |q(p) - t dq| <= R}`; a ray meets it where
//! the convex region of `(s, t)` (four half-planes and one ellipse) is not empty, and the ends of
//! that interval are found among the region's candidate extreme points (polygon vertices, edge
//! and ellipse crossings, the ellipse's own extremes). Each radial ray meets every such convex
//! body in one interval, computed in closed form. Only a move whose tool axis turns is split into
//! pieces of a fixed axis, so that no point of the tool moves more than `tolerance_mm` off the
//! true sweep.
//!
//! # Height-field semantics
//! A height field keeps one interval of material per ray. A cut removes `[a, b]` from the ray
//! when the interval reaches the surface (`b >= r`): then `r <- a`. An interval wholly below the
//! surface (a ray that enters the cutter through its side under an overhang, possible at the
//! walls of a cut because the cutter's walls are parallel to its axis while the rays diverge) is
//! not representable and the material there is kept: the model may leave slightly more material
//! than a true solid model at the very wall of a cut, never less, so it never reports a gouge
//! that did not happen and never hides one at the surface. All intervals of one batch of moves are
//! resolved together, so the order of moves inside a batch does not matter.
//!
//! # Parallelism
//! A batch is resolved row by row (one phi per row) with rayon; each row only visits the moves
//! whose bounding box covers it, and each move only its own columns.

use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::grid::CylGrid;
use crate::grid::{Cutter, CutterKind};
use crate::mesh::Mesh;

type V3 = [f64; 3];

#[inline]
fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
#[inline]
fn add(a: V3, b: V3) -> V3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
#[inline]
fn scale(a: V3, s: f64) -> V3 {
    [a[0] * s, a[1] * s, a[2] * s]
}
#[inline]
fn dot(a: V3, b: V3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
#[inline]
fn cross(a: V3, b: V3) -> V3 {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}
#[inline]
fn norm(a: V3) -> f64 {
    dot(a, a).sqrt()
}
/// Component of `v` normal to the unit vector `n`.
#[inline]
fn reject(v: V3, n: V3) -> V3 {
    sub(v, scale(n, dot(v, n)))
}

/// One linear move of the tool tip in the part frame (mm), with the unit tool axis (+z_F, from
/// the holder through the tip) at its start and end.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Move {
    /// Tip position at the start of the move, part frame, mm.
    pub start: V3,
    /// Tip position at the end of the move, part frame, mm.
    pub end: V3,
    /// Tool axis at the start (unit; normalised on input).
    pub axis_start: V3,
    /// Tool axis at the end (unit; normalised on input).
    pub axis_end: V3,
}

/// How much of the stock one move removes, measured before removing it (see
/// [`Stock::engagement`]).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Engagement {
    /// Volume the move removes, mm^3.
    pub volume_mm3: f64,
    /// Largest radial depth removed on any ray, mm (the axial depth of cut a_p for a radial
    /// tool axis).
    pub depth_max_mm: f64,
    /// Extent of the removed material across the feed, normal to the axis and the feed
    /// direction, mm: `lateral_max - lateral_min` is the radial engagement a_e.
    pub lateral_min_mm: f64,
    /// See `lateral_min_mm`.
    pub lateral_max_mm: f64,
    /// Volume-weighted mean lateral coordinate of the removed material, mm (its sign says on
    /// which side of the path the material is; the lateral unit vector is `axis x feed`).
    pub lateral_centroid_mm: f64,
    /// Number of rays the move shortens.
    pub rays_cut: usize,
}

/// A convex piece of a swept volume with a closed-form ray intersection.
#[derive(Debug, Clone, Copy)]
enum Piece {
    /// Prism `u_lo <= u <= u_hi` over the stadium `dist(q, [0, d]) <= radius`, with
    /// `u = (p - origin) . a_up`, `q` the part of `p - origin` normal to `a_up`, and `d` normal
    /// to `a_up`.
    Prism { origin: V3, a_up: V3, d: V3, u_lo: f64, u_hi: f64, radius: f64 },
    /// The exact sweep of the cylinder `u_lo <= u <= u_hi`, `|q| <= radius` (coordinates of
    /// `Prism`) along a move with lateral part `dq` (normal to `a_up`) and axial part `du`:
    /// the union over `t in [0, 1]` of the cylinder shifted by `t (dq + du a_up)` (a ramp).
    Sweep { origin: V3, a_up: V3, dq: V3, du: f64, u_lo: f64, u_hi: f64, radius: f64 },
    /// Capsule: points within `radius` of the segment `[c0, c1]`.
    Capsule { c0: V3, c1: V3, radius: f64 },
}

/// Interval of `s` where `|q0 + s qw|^2 <= r^2` (a disc or ball about the origin).
#[inline]
fn ball_interval(q0: V3, qw: V3, r: f64) -> Option<(f64, f64)> {
    let a = dot(qw, qw);
    let b = dot(q0, qw);
    let c = dot(q0, q0) - r * r;
    if a <= 1e-300 {
        return if c <= 0.0 { Some((f64::NEG_INFINITY, f64::INFINITY)) } else { None };
    }
    let disc = b * b - a * c;
    if disc < 0.0 {
        return None;
    }
    let sq = disc.sqrt();
    Some(((-b - sq) / a, (-b + sq) / a))
}

/// Interval of `s` where `lo <= v0 + s vw <= hi`.
#[inline]
fn slab_interval(v0: f64, vw: f64, lo: f64, hi: f64) -> Option<(f64, f64)> {
    if vw.abs() <= 1e-300 {
        return if v0 >= lo && v0 <= hi { Some((f64::NEG_INFINITY, f64::INFINITY)) } else { None };
    }
    let (t0, t1) = ((lo - v0) / vw, (hi - v0) / vw);
    Some(if t0 <= t1 { (t0, t1) } else { (t1, t0) })
}

#[inline]
fn intersect(a: Option<(f64, f64)>, b: Option<(f64, f64)>) -> Option<(f64, f64)> {
    match (a, b) {
        (Some((a0, a1)), Some((b0, b1))) => {
            let (lo, hi) = (a0.max(b0), a1.min(b1));
            (lo <= hi).then_some((lo, hi))
        }
        _ => None,
    }
}

#[inline]
fn hull(a: Option<(f64, f64)>, b: Option<(f64, f64)>) -> Option<(f64, f64)> {
    match (a, b) {
        (Some((a0, a1)), Some((b0, b1))) => Some((a0.min(b0), a1.max(b1))),
        (x, None) | (None, x) => x,
    }
}

/// Interval of a line `o + s w` inside the convex set "distance to segment [c0, c0 + e len] <=
/// r", restricted to the directions normal to nothing: the 3-D capsule when `planar` is None,
/// or, when `planar = Some(n)`, the infinite prism along unit `n` over the 2-D stadium (points
/// and vectors are then already projected normal to `n`).
fn stadium_interval(q0: V3, qw: V3, d: V3, r: f64, planar_up: Option<V3>) -> Option<(f64, f64)> {
    let mut out = ball_interval(q0, qw, r);
    let len = norm(d);
    if len > 1e-12 {
        out = hull(out, ball_interval(sub(q0, d), qw, r));
        let e = scale(d, 1.0 / len);
        let along = slab_interval(dot(q0, e), dot(qw, e), 0.0, len);
        let across = match planar_up {
            // 2-D stadium: the rectangle's other side is a slab in the in-plane normal.
            Some(up) => {
                let n = cross(up, e);
                slab_interval(dot(q0, n), dot(qw, n), -r, r)
            }
            // 3-D capsule: the finite cylinder about the segment.
            None => ball_interval(reject(q0, e), reject(qw, e), r),
        };
        out = hull(out, intersect(along, across));
    }
    out
}

/// Interval of `s` over the convex set of `(s, t)`, `t in [0, 1]`, with
/// `t du + u_lo <= u0 + s uw <= t du + u_hi` and `|c + s b - t e| <= r` (`c`, `b`, `e` normal to
/// the axis): the ray `o + s w` inside the sweep of a cylinder along a ramp. The extremes of a
/// convex set of the plane lie at a vertex of the linear constraints' polygon, where a polygon
/// edge meets the ellipse `|c + s b - t e| = r`, or at the ellipse's own extreme in s; every
/// candidate is tested against all constraints.
#[allow(clippy::too_many_arguments)]
fn sweep_interval(u0: f64, uw: f64, c: V3, b: V3, e: V3, du: f64, u_lo: f64, u_hi: f64, r: f64) -> Option<(f64, f64)> {
    // Half-planes alpha s + beta t <= gamma.
    let hp = [(0.0, -1.0, 0.0), (0.0, 1.0, 1.0), (-uw, du, u0 - u_lo), (uw, -du, u_hi - u0)];
    // Q(s, t) = A s^2 + 2 B s t + C t^2 + 2 D s + 2 E t + F.
    let (qa, qb, qc) = (dot(b, b), -dot(b, e), dot(e, e));
    let (qd, qe, qf) = (dot(c, b), -dot(c, e), dot(c, c) - r * r);
    let q = |s: f64, t: f64| qa * s * s + 2.0 * qb * s * t + qc * t * t + 2.0 * qd * s + 2.0 * qe * t + qf;
    let scale = 1.0 + u0.abs() + u_hi.abs() + u_lo.abs() + du.abs() + r;
    let tol = 1e-9 * scale;
    let inside = |s: f64, t: f64| hp.iter().all(|&(a, bb, g)| a * s + bb * t <= g + tol) && q(s, t) <= tol * r.max(1.0) * 4.0;
    let mut lo = f64::INFINITY;
    let mut hi = f64::NEG_INFINITY;
    let mut take = |s: f64, t: f64| {
        if s.is_finite() && t.is_finite() && inside(s, t) {
            lo = lo.min(s);
            hi = hi.max(s);
        }
    };
    // 1. Vertices of the polygon.
    for i in 0..4 {
        for j in (i + 1)..4 {
            let (a1, b1, g1) = hp[i];
            let (a2, b2, g2) = hp[j];
            let det = a1 * b2 - a2 * b1;
            if det.abs() > 1e-14 {
                take((g1 * b2 - g2 * b1) / det, (a1 * g2 - a2 * g1) / det);
            }
        }
    }
    // 2. Polygon edges against the ellipse: parametrise each boundary line and solve Q = 0.
    for &(a, bb, g) in &hp {
        let (p0, dir) = if bb.abs() >= a.abs() {
            if bb.abs() < 1e-300 {
                continue;
            }
            ((0.0, g / bb), (1.0, -a / bb))
        } else {
            ((g / a, 0.0), (-bb / a, 1.0))
        };
        // Q(p0 + l dir) = k2 l^2 + 2 k1 l + k0
        let (s0, t0, ds, dt) = (p0.0, p0.1, dir.0, dir.1);
        let k2 = qa * ds * ds + 2.0 * qb * ds * dt + qc * dt * dt;
        let k1 = qa * s0 * ds + qb * (s0 * dt + t0 * ds) + qc * t0 * dt + qd * ds + qe * dt;
        let k0 = q(s0, t0);
        if k2.abs() > 1e-300 {
            let disc = k1 * k1 - k2 * k0;
            if disc >= 0.0 {
                let sq = disc.sqrt();
                for l in [(-k1 - sq) / k2, (-k1 + sq) / k2] {
                    take(s0 + l * ds, t0 + l * dt);
                }
            }
        } else if k1.abs() > 1e-300 {
            let l = -k0 / (2.0 * k1);
            take(s0 + l * ds, t0 + l * dt);
        }
    }
    // 3. The ellipse's own extremes in s: dQ/dt = 0 gives t = -(B s + E) / C.
    if qc > 1e-300 {
        let m2 = qa - qb * qb / qc;
        let m1 = qd - qb * qe / qc;
        let m0 = qf - qe * qe / qc;
        if m2 > 1e-300 {
            let disc = m1 * m1 - m2 * m0;
            if disc >= 0.0 {
                let sq = disc.sqrt();
                for sv in [(-m1 - sq) / m2, (-m1 + sq) / m2] {
                    take(sv, -(qb * sv + qe) / qc);
                }
            }
        }
    }
    (lo <= hi).then_some((lo, hi))
}

impl Piece {
    /// Interval `(s0, s1)` of the ray `o + s w` inside this piece, if any.
    #[inline]
    fn ray_interval(&self, o: V3, w: V3) -> Option<(f64, f64)> {
        match *self {
            Piece::Prism { origin, a_up, d, u_lo, u_hi, radius } => {
                let rel = sub(o, origin);
                let iu = slab_interval(dot(rel, a_up), dot(w, a_up), u_lo, u_hi);
                iu?;
                let ist = stadium_interval(reject(rel, a_up), reject(w, a_up), d, radius, Some(a_up));
                intersect(iu, ist)
            }
            Piece::Capsule { c0, c1, radius } => stadium_interval(sub(o, c0), w, sub(c1, c0), radius, None),
            Piece::Sweep { origin, a_up, dq, du, u_lo, u_hi, radius } => {
                let rel = sub(o, origin);
                sweep_interval(dot(rel, a_up), dot(w, a_up), reject(rel, a_up), reject(w, a_up), dq, du, u_lo, u_hi, radius)
            }
        }
    }

    /// Eight points whose convex hull contains the piece (an oriented box, mm): a tighter
    /// bound than [`Piece::aabb`] on the rows a tilted tool can reach.
    fn hull_points(&self) -> [V3; 8] {
        // Box spanned by `o + a e + b n + c up` with a in [a0, a1], b, c in [-r, r] (c in
        // [c0, c1] for prisms): `e`, `n`, `up` orthonormal.
        let boxed = |o: V3, e: V3, n: V3, up: V3, a: (f64, f64), b: f64, c: (f64, f64)| {
            let mut out = [[0.0; 3]; 8];
            for (k, p) in out.iter_mut().enumerate() {
                let aa = if k & 1 == 0 { a.0 } else { a.1 };
                let bb = if k & 2 == 0 { -b } else { b };
                let cc = if k & 4 == 0 { c.0 } else { c.1 };
                *p = add(o, add(scale(e, aa), add(scale(n, bb), scale(up, cc))));
            }
            out
        };
        match *self {
            Piece::Prism { origin, a_up, d, u_lo, u_hi, radius } => {
                let (e, len) = in_plane_dir(d, a_up);
                boxed(origin, e, cross(a_up, e), a_up, (-radius, len + radius), radius, (u_lo, u_hi))
            }
            Piece::Sweep { origin, a_up, dq, du, u_lo, u_hi, radius } => {
                // The ramp stays in the prism over the stadium of `dq`, lengthened by `du`.
                let (e, len) = in_plane_dir(dq, a_up);
                boxed(origin, e, cross(a_up, e), a_up, (-radius, len + radius), radius, (u_lo + du.min(0.0), u_hi + du.max(0.0)))
            }
            Piece::Capsule { c0, c1, radius } => {
                let d = sub(c1, c0);
                let len = norm(d);
                let e = if len > 1e-12 { scale(d, 1.0 / len) } else { [1.0, 0.0, 0.0] };
                let (n, _) = in_plane_dir(any_normal(e), e);
                boxed(c0, e, n, cross(e, n), (-radius, len + radius), radius, (-radius, radius))
            }
        }
    }

    /// True when the point `p` lies farther than `margin` (mm) outside a convex superset of
    /// the piece, so no ray interval of the piece passes within `margin` of it.
    #[inline]
    fn clearly_outside(&self, p: V3, margin: f64) -> bool {
        let beyond_stadium = |q: V3, d: V3, r: f64| {
            let dd = dot(d, d);
            let t = if dd > 0.0 { (dot(q, d) / dd).clamp(0.0, 1.0) } else { 0.0 };
            let off = sub(q, scale(d, t));
            let lim = r + margin;
            dot(off, off) > lim * lim
        };
        match *self {
            Piece::Prism { origin, a_up, d, u_lo, u_hi, radius } => {
                let rel = sub(p, origin);
                let u = dot(rel, a_up);
                u < u_lo - margin || u > u_hi + margin || beyond_stadium(sub(rel, scale(a_up, u)), d, radius)
            }
            Piece::Sweep { origin, a_up, dq, du, u_lo, u_hi, radius } => {
                let rel = sub(p, origin);
                let u = dot(rel, a_up);
                u < u_lo + du.min(0.0) - margin || u > u_hi + du.max(0.0) + margin || beyond_stadium(sub(rel, scale(a_up, u)), dq, radius)
            }
            Piece::Capsule { c0, c1, radius } => beyond_stadium(sub(p, c0), sub(c1, c0), radius),
        }
    }

    /// Axis-aligned bounding box (min, max), mm.
    fn aabb(&self) -> (V3, V3) {
        match *self {
            Piece::Prism { origin, a_up, d, u_lo, u_hi, radius } => {
                let mut lo = [f64::INFINITY; 3];
                let mut hi = [f64::NEG_INFINITY; 3];
                for base in [origin, add(origin, d)] {
                    for u in [u_lo, u_hi] {
                        let c = add(base, scale(a_up, u));
                        for k in 0..3 {
                            let ext = radius * (1.0 - a_up[k] * a_up[k]).max(0.0).sqrt();
                            lo[k] = lo[k].min(c[k] - ext);
                            hi[k] = hi[k].max(c[k] + ext);
                        }
                    }
                }
                (lo, hi)
            }
            Piece::Sweep { origin, a_up, dq, du, u_lo, u_hi, radius } => {
                let end = add(origin, add(dq, scale(a_up, du)));
                Piece::Prism { origin, a_up, d: sub(end, origin), u_lo, u_hi, radius }.aabb()
            }
            Piece::Capsule { c0, c1, radius } => {
                let mut lo = [0.0; 3];
                let mut hi = [0.0; 3];
                for k in 0..3 {
                    lo[k] = c0[k].min(c1[k]) - radius;
                    hi[k] = c0[k].max(c1[k]) + radius;
                }
                (lo, hi)
            }
        }
    }
}

/// Unit direction of `d` normal to the unit `up` and its length; an arbitrary unit normal to
/// `up` when `d` has no such part.
fn in_plane_dir(d: V3, up: V3) -> (V3, f64) {
    let dp = reject(d, up);
    let len = norm(dp);
    if len > 1e-12 {
        (scale(dp, 1.0 / len), len)
    } else {
        let n = reject(any_normal(up), up);
        (scale(n, 1.0 / norm(n)), 0.0)
    }
}

/// A vector not parallel to the unit `v` (its smallest component's axis).
fn any_normal(v: V3) -> V3 {
    let k = (0..3).min_by(|&a, &b| v[a].abs().total_cmp(&v[b].abs())).unwrap_or(0);
    let mut e = [0.0; 3];
    e[k] = 1.0;
    e
}

fn unit(v: V3, what: &str) -> Result<V3> {
    let n = norm(v);
    if !(n.is_finite() && n > 1e-12) {
        return Err(Error::input(format!("{what} = {v:?}; expected a finite non-zero vector")));
    }
    Ok(scale(v, 1.0 / n))
}

/// Split one move into convex pieces whose union contains its swept volume and exceeds it by at
/// most `tol` (see the module docs).
fn move_pieces(mv: &Move, cutter: &Cutter, tol: f64, out: &mut Vec<Piece>) -> Result<()> {
    const MAX_PIECES: usize = 200_000;
    let a0 = unit(mv.axis_start, "move axis_start")?;
    let a1 = unit(mv.axis_end, "move axis_end")?;
    if mv.start.iter().chain(mv.end.iter()).any(|v| !v.is_finite()) {
        return Err(Error::input(format!("move {:?} -> {:?} is not finite", mv.start, mv.end)));
    }
    let turn = dot(a0, a1).clamp(-1.0, 1.0).acos();
    let reach = cutter.length + cutter.radius;
    let n_turn = if turn > 1e-12 { ((turn * reach) / tol).ceil() as usize } else { 1 };
    let d_total = sub(mv.end, mv.start);
    // Axial travel of the whole move, measured on the mean axis, bounds every piece's axial part.
    unit(add(a0, a1), "mean tool axis")
        .map_err(|_| Error::input("move turns the tool axis by 180 degrees; split it".to_string()))?;
    let n = n_turn.max(1);
    if n > MAX_PIECES {
        return Err(Error::input(format!(
            "move {:?} -> {:?} needs {n} pieces at tolerance {tol} mm (more than {MAX_PIECES}); split it or raise the tolerance",
            mv.start, mv.end
        )));
    }
    for k in 0..n {
        let (t0, t1) = (k as f64 / n as f64, (k + 1) as f64 / n as f64);
        let p0 = add(mv.start, scale(d_total, t0));
        let p1 = add(mv.start, scale(d_total, t1));
        let tm = 0.5 * (t0 + t1);
        let axis = unit(add(scale(a0, 1.0 - tm), scale(a1, tm)), "interpolated tool axis")?;
        let a_up = scale(axis, -1.0);
        let d = sub(p1, p0);
        let du = dot(d, a_up);
        let d_perp = reject(d, a_up);
        let (r, l) = (cutter.radius, cutter.length);
        let ramp = du.abs() > 1e-9 && norm(d_perp) > 1e-9;
        // The cylindrical body (the whole flat end mill; the shank above a ball's centre).
        let u_body = if cutter.kind == CutterKind::Ball { r } else { 0.0 };
        if ramp {
            out.push(Piece::Sweep { origin: p0, a_up, dq: d_perp, du, u_lo: u_body, u_hi: l, radius: r });
        } else {
            // Normal to the axis (du = 0) or along it (d_perp = 0): a prism, lengthened by du.
            out.push(Piece::Prism { origin: p0, a_up, d: d_perp, u_lo: u_body + du.min(0.0), u_hi: l + du.max(0.0), radius: r });
        }
        if cutter.kind == CutterKind::Ball {
            out.push(Piece::Capsule { c0: add(p0, scale(a_up, r)), c1: add(p1, scale(a_up, r)), radius: r });
        }
    }
    Ok(())
}

/// Tolerance of [`Stock::resolve`] (mm), so that an interval ending exactly at the surface (a
/// tangent cut) counts.
const RESOLVE_EPS: f64 = 1e-9;

/// Distance (mm) beyond which a ray's surface point is taken as clear of a piece: far above
/// [`RESOLVE_EPS`] plus the rounding of the interval arithmetic (~1e-12 mm at these sizes), so
/// the pruning skips only rays the exact test would leave unchanged.
const PRUNE_MARGIN_MM: f64 = 1e-6;

/// A piece with the grid window its bounding box covers.
#[derive(Debug, Clone, Copy)]
struct Placed {
    piece: Piece,
    /// First row and number of rows (rows wrap around modulo n_phi).
    row0: usize,
    nrows: usize,
    col0: usize,
    col1: usize,
}

/// Running sums of a chip over rays (see [`Engagement`]).
#[derive(Debug, Clone, Copy)]
struct ChipStats {
    volume: f64,
    lat_min: f64,
    lat_max: f64,
    lat_moment: f64,
    depth_max: f64,
    rays: usize,
}

impl Default for ChipStats {
    fn default() -> Self {
        ChipStats { volume: 0.0, lat_min: f64::INFINITY, lat_max: f64::NEG_INFINITY, lat_moment: 0.0, depth_max: 0.0, rays: 0 }
    }
}

impl ChipStats {
    fn merge(a: Self, b: Self) -> Self {
        ChipStats {
            volume: a.volume + b.volume,
            lat_min: a.lat_min.min(b.lat_min),
            lat_max: a.lat_max.max(b.lat_max),
            lat_moment: a.lat_moment + b.lat_moment,
            depth_max: a.depth_max.max(b.depth_max),
            rays: a.rays + b.rays,
        }
    }

    fn finish(self) -> Engagement {
        if self.rays == 0 {
            return Engagement::default();
        }
        Engagement {
            volume_mm3: self.volume,
            depth_max_mm: self.depth_max,
            lateral_min_mm: self.lat_min,
            lateral_max_mm: self.lat_max,
            lateral_centroid_mm: if self.volume > 0.0 { self.lat_moment / self.volume } else { 0.0 },
            rays_cut: self.rays,
        }
    }
}

/// The stock of a turned part as a radius on a (phi, x) grid, part frame, mm. See the module
/// documentation for the grid and the removal semantics.
#[derive(Debug, Clone)]
pub struct Stock {
    /// The full-turn grid of rays (`phi0 = 0`, `dphi = 2 pi / n_phi`).
    grid: CylGrid,
    /// Row-major radii: `r[j * n_x + i]` on ray (phi_j, x_i), mm.
    r: Vec<f64>,
    /// Upper bound of every radius (cuts only lower radii).
    r_bound: f64,
    /// Visit every ray of every piece's bounding box (the reference the pruned search is
    /// tested against) instead of skipping the rays the pieces provably miss.
    exhaustive: bool,
}

impl Stock {
    /// A stock of constant radius `radius_mm` on `n_phi` x `n_x` rays over `[x_min, x_max]`.
    pub fn new(x_min: f64, x_max: f64, n_phi: usize, n_x: usize, radius_mm: f64) -> Result<Self> {
        Self::check_grid(x_min, x_max, n_phi, n_x)?;
        if !(radius_mm.is_finite() && radius_mm >= 0.0) {
            return Err(Error::input(format!("height field radius_mm = {radius_mm}; expected a finite value >= 0")));
        }
        Ok(Stock { grid: CylGrid::full_turn(x_min, x_max, n_phi, n_x), r: vec![radius_mm; n_phi * n_x], r_bound: radius_mm, exhaustive: false })
    }

    /// A stock from explicit radii (row-major, `n_phi` rows of `n_x`), mm.
    pub fn from_radii(x_min: f64, x_max: f64, n_phi: usize, n_x: usize, radii: Vec<f64>) -> Result<Self> {
        Self::check_grid(x_min, x_max, n_phi, n_x)?;
        if radii.len() != n_phi * n_x {
            return Err(Error::input(format!(
                "height field radii: {} values given; expected n_phi * n_x = {}",
                radii.len(),
                n_phi * n_x
            )));
        }
        if let Some(k) = radii.iter().position(|v| !(v.is_finite() && *v >= 0.0)) {
            return Err(Error::input(format!(
                "height field radii: value {} at (phi row {}, x column {}) is not a finite radius >= 0",
                radii[k],
                k / n_x,
                k % n_x
            )));
        }
        let r_bound = radii.iter().cloned().fold(0.0, f64::max);
        Ok(Stock { grid: CylGrid::full_turn(x_min, x_max, n_phi, n_x), r: radii, r_bound, exhaustive: false })
    }

    /// Sample the outer surface of a mesh given in the part frame: each ray is cast inward from
    /// radius `r_max_mm` toward the axis and its first hit is the stock radius; a ray that meets
    /// nothing gets radius 0 (no material there). `r_max_mm` must exceed the mesh's largest
    /// radius, which is checked (a hit at the start would mean the mesh reaches past it).
    pub fn from_mesh(mesh: &Mesh, x_min: f64, x_max: f64, n_phi: usize, n_x: usize, r_max_mm: f64) -> Result<Self> {
        use nalgebra::{Point3, Vector3};
        use parry3d_f64::query::{Ray, RayCast};
        Self::check_grid(x_min, x_max, n_phi, n_x)?;
        if !(r_max_mm.is_finite() && r_max_mm > 0.0) {
            return Err(Error::input(format!("from_mesh: r_max_mm = {r_max_mm}; expected a finite value > 0")));
        }
        let grid = Stock { grid: CylGrid::full_turn(x_min, x_max, n_phi, n_x), r: Vec::new(), r_bound: 0.0, exhaustive: false };
        let radii: Vec<f64> = (0..n_phi * n_x)
            .into_par_iter()
            .map(|k| {
                let (th, x) = (grid.phi(k / n_x), grid.x(k % n_x));
                // A ray through a vertex or along an edge can slip between triangles; retry a
                // few nanoradian/nanometre nudges before calling it a miss (a nudge moves the
                // hit by ~1e-7 mm).
                const NUDGE: [(f64, f64); 5] = [(0.0, 0.0), (1e-9, 1e-7), (-1e-9, -1e-7), (1e-9, -1e-7), (-1e-9, 1e-7)];
                NUDGE
                    .iter()
                    .find_map(|&(dth, dxn)| {
                        let (c, s) = ((th + dth).cos(), (th + dth).sin());
                        let ray = Ray::new(Point3::new(x + dxn, r_max_mm * c, r_max_mm * s), Vector3::new(0.0, -c, -s));
                        mesh.trimesh.cast_local_ray(&ray, r_max_mm, false).map(|toi| r_max_mm - toi)
                    })
                    .unwrap_or(0.0)
            })
            .collect();
        if let Some(k) = radii.iter().position(|&v| v >= r_max_mm * (1.0 - 1e-12)) {
            return Err(Error::input(format!(
                "from_mesh: the mesh reaches radius r_max_mm = {r_max_mm} at (phi row {}, x column {}); expected r_max_mm beyond the mesh",
                k / n_x,
                k % n_x
            )));
        }
        Self::from_radii(x_min, x_max, n_phi, n_x, radii)
    }

    fn check_grid(x_min: f64, x_max: f64, n_phi: usize, n_x: usize) -> Result<()> {
        if !(x_min.is_finite() && x_max.is_finite() && x_max > x_min) {
            return Err(Error::input(format!(
                "height field x range [{x_min}, {x_max}] mm; expected finite x_min < x_max"
            )));
        }
        if n_phi < 3 || n_x < 2 {
            return Err(Error::input(format!(
                "height field grid {n_phi} x {n_x}; expected n_phi >= 3 and n_x >= 2"
            )));
        }
        if n_phi.checked_mul(n_x).is_none_or(|n| n > 400_000_000) {
            return Err(Error::input(format!("height field grid {n_phi} x {n_x} is too large (> 4e8 rays)")));
        }
        Ok(())
    }

    /// Number of phi rows.
    pub fn n_phi(&self) -> usize {
        self.grid.n_phi
    }
    /// Number of x columns.
    pub fn n_x(&self) -> usize {
        self.grid.n_x
    }
    /// The grid of rays.
    pub fn grid(&self) -> &CylGrid {
        &self.grid
    }
    /// x range `(x_min, x_max)`, mm.
    pub fn x_range(&self) -> (f64, f64) {
        (self.grid.x0, self.grid.x_max())
    }
    /// Angular pitch, rad.
    pub fn d_phi(&self) -> f64 {
        self.grid.dphi
    }
    /// Axial pitch, mm.
    pub fn dx(&self) -> f64 {
        self.grid.dx
    }
    /// Azimuth phi of row `j`, rad.
    pub fn phi(&self, j: usize) -> f64 {
        self.grid.phi(j)
    }
    /// x of column `i`, mm.
    pub fn x(&self, i: usize) -> f64 {
        self.grid.x(i)
    }
    /// The radii, row-major (`n_phi` rows of `n_x`), mm.
    pub fn radii(&self) -> &[f64] {
        &self.r
    }

    /// The same stock searching every ray of every piece's bounding box when `on` (the slow
    /// reference path; results are identical, see the tests), or only the rays the pieces can
    /// reach (the default).
    pub fn with_exhaustive_search(mut self, on: bool) -> Self {
        self.exhaustive = on;
        self
    }

    /// Volume of material between radius 0 and the surface, mm^3 (trapezoidal in x, exact
    /// `r^2 / 2 dphi` in phi per ray).
    pub fn volume(&self) -> f64 {
        let (dth, dx) = (self.d_phi(), self.dx());
        // rows in parallel, then added in row order: a parallel sum's order (and its last bits)
        // would vary from run to run
        let rows: Vec<f64> = self
            .r
            .par_chunks(self.grid.n_x)
            .map(|row| {
                row.iter()
                    .enumerate()
                    .map(|(i, &r)| {
                        let w = if i == 0 || i + 1 == self.grid.n_x { 0.5 } else { 1.0 };
                        w * 0.5 * r * r
                    })
                    .sum::<f64>()
            })
            .collect();
        rows.iter().sum::<f64>() * dth * dx
    }

    /// Place each piece on the grid (rows and columns its bounding box covers); pieces that lie
    /// wholly outside the stock are dropped.
    fn place(&self, pieces: &[Piece]) -> Vec<Placed> {
        let (dth, dx) = (self.d_phi(), self.dx());
        pieces
            .iter()
            .filter_map(|piece| {
                let (lo, hi) = piece.aabb();
                if hi[0] < self.grid.x0 - 0.5 * dx || lo[0] > self.grid.x_max() + 0.5 * dx {
                    return None;
                }
                // Nearest distance of the y-z box to the axis: beyond every radius, no contact.
                let dy = if lo[1] > 0.0 { lo[1] } else if hi[1] < 0.0 { -hi[1] } else { 0.0 };
                let dz = if lo[2] > 0.0 { lo[2] } else if hi[2] < 0.0 { -hi[2] } else { 0.0 };
                if (dy * dy + dz * dz).sqrt() > self.r_bound {
                    return None;
                }
                let col0 = (((lo[0] - self.grid.x0) / dx).floor().max(0.0)) as usize;
                let col1 = ((((hi[0] - self.grid.x0) / dx).ceil()) as isize).min(self.grid.n_x as isize - 1).max(0) as usize;
                let (row0, nrows) = if dy == 0.0 && dz == 0.0 {
                    (0, self.grid.n_phi)
                } else {
                    let cy = 0.5 * (lo[1] + hi[1]);
                    let cz = 0.5 * (lo[2] + hi[2]);
                    let c_ang = cz.atan2(cy);
                    let (mut amin, mut amax) = (f64::INFINITY, f64::NEG_INFINITY);
                    for y in [lo[1], hi[1]] {
                        for z in [lo[2], hi[2]] {
                            let mut rel = z.atan2(y) - c_ang;
                            rel = (rel + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
                            amin = amin.min(rel);
                            amax = amax.max(rel);
                        }
                    }
                    if !self.exhaustive {
                        // The oriented box's corners give a tighter range for a tilted tool, when
                        // they all lie on the box's side of the axis (angles within pi/2 of it).
                        let dir = [0.0, c_ang.cos(), c_ang.sin()];
                        let pts = piece.hull_points();
                        if pts.iter().all(|q| q[1] * dir[1] + q[2] * dir[2] > 0.0) {
                            let (mut bmin, mut bmax) = (f64::INFINITY, f64::NEG_INFINITY);
                            for q in &pts {
                                let mut rel = q[2].atan2(q[1]) - c_ang;
                                rel = (rel + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
                                bmin = bmin.min(rel);
                                bmax = bmax.max(rel);
                            }
                            amin = amin.max(bmin);
                            amax = amax.min(bmax);
                        }
                    }
                    let j0 = ((c_ang + amin) / dth).floor() as i64 - 1;
                    let j1 = ((c_ang + amax) / dth).ceil() as i64 + 1;
                    let n = ((j1 - j0 + 1) as usize).min(self.grid.n_phi);
                    (j0.rem_euclid(self.grid.n_phi as i64) as usize, n)
                };
                Some(Placed { piece: *piece, row0, nrows, col0, col1 })
            })
            .collect()
    }

    fn covers_row(p: &Placed, j: usize, n_phi: usize) -> bool {
        (j + n_phi - p.row0) % n_phi < p.nrows
    }

    /// Lower `r` through every interval that reaches the surface, until none does.
    #[inline]
    fn resolve(mut r: f64, intervals: &[(f64, f64)]) -> f64 {
        const EPS: f64 = RESOLVE_EPS;
        loop {
            let mut lowered = false;
            for &(a, b) in intervals {
                if a < r && b >= r - EPS {
                    r = a.max(0.0);
                    lowered = true;
                }
            }
            if !lowered {
                return r;
            }
        }
    }

    fn pieces_of(moves: &[Move], cutter: &Cutter, tolerance_mm: f64) -> Result<Vec<Piece>> {
        if !(tolerance_mm.is_finite() && tolerance_mm > 0.0) {
            return Err(Error::input(format!("tolerance_mm = {tolerance_mm}; expected a finite value > 0")));
        }
        let mut pieces = Vec::new();
        for (k, mv) in moves.iter().enumerate() {
            move_pieces(mv, cutter, tolerance_mm, &mut pieces).map_err(|e| Error::input(format!("move {k}: {e}")))?;
        }
        Ok(pieces)
    }

    /// New radius of every ray of row `j` that the placed pieces shorten, as (column, old, new).
    fn row_updates(&self, j: usize, row: &[f64], placed: &[&Placed], out: &mut Vec<(usize, f64, f64)>) {
        let th = self.phi(j);
        let w = [0.0, th.cos(), th.sin()];
        let (c0, c1) = placed.iter().fold((usize::MAX, 0), |(a, b), p| (a.min(p.col0), b.max(p.col1)));
        let mut buf: Vec<(f64, f64)> = Vec::with_capacity(8);
        for i in c0..=c1 {
            let o = [self.x(i), 0.0, 0.0];
            // A ray is lowered only by an interval within RESOLVE_EPS of its surface point:
            // skip the rays whose surface point is clearly outside every piece here.
            if !self.exhaustive {
                let surf = [o[0], row[i] * w[1], row[i] * w[2]];
                if placed.iter().all(|p| i < p.col0 || i > p.col1 || p.piece.clearly_outside(surf, PRUNE_MARGIN_MM)) {
                    continue;
                }
            }
            buf.clear();
            for p in placed {
                if i >= p.col0 && i <= p.col1 {
                    if let Some(iv) = p.piece.ray_interval(o, w) {
                        if iv.1 > 0.0 {
                            buf.push(iv);
                        }
                    }
                }
            }
            if buf.is_empty() {
                continue;
            }
            let r_new = Self::resolve(row[i], &buf);
            if r_new < row[i] {
                out.push((i, row[i], r_new));
            }
        }
    }

    /// Remove the volume swept by `moves` (resolved together, see the module docs). Returns the
    /// volume removed, mm^3. `tolerance_mm` bounds the over-cut of ramps and axis turns.
    pub fn cut(&mut self, moves: &[Move], cutter: &Cutter, tolerance_mm: f64) -> Result<f64> {
        let pieces = Self::pieces_of(moves, cutter, tolerance_mm)?;
        let placed = self.place(&pieces);
        if placed.is_empty() {
            return Ok(0.0);
        }
        let (nt, nx) = (self.grid.n_phi, self.grid.n_x);
        let (dth, dx) = (self.d_phi(), self.dx());
        let this = Stock { r: Vec::new(), ..*self };
        let removed: f64 = self
            .r
            .par_chunks_mut(nx)
            .enumerate()
            .map(|(j, row)| {
                let here: Vec<&Placed> = placed.iter().filter(|p| Self::covers_row(p, j, nt)).collect();
                if here.is_empty() {
                    return 0.0;
                }
                let mut upd = Vec::new();
                this.row_updates(j, row, &here, &mut upd);
                let mut vol = 0.0;
                for (i, old, new) in upd {
                    let wgt = if i == 0 || i + 1 == nx { 0.5 } else { 1.0 };
                    vol += wgt * 0.5 * (old * old - new * new);
                    row[i] = new;
                }
                vol
            })
            .sum();
        Ok(removed * dth * dx)
    }

    /// What one move would remove from the current stock, without removing it: the chip a
    /// compliance model needs. The lateral unit vector is `unit(axis x feed)` at the move's
    /// start; lateral coordinates are measured from the tool axis through the start point, at the
    /// surface point of each shortened ray.
    pub fn engagement(&self, mv: &Move, cutter: &Cutter, tolerance_mm: f64) -> Result<Engagement> {
        let (placed, lat_dir) = self.prepare_engagement(mv, cutter, tolerance_mm)?;
        let stats = self
            .r
            .par_chunks(self.grid.n_x)
            .enumerate()
            .map(|(j, row)| self.row_chip(j, row, &placed, mv, lat_dir, &mut Vec::new()))
            .collect::<Vec<_>>();
        Ok(merge_in_row_order(stats).finish())
    }

    /// Remove what one move sweeps and return the chip it removed (exactly what
    /// [`engagement`] reports before the cut), in one pass over the rays.
    ///
    /// [`engagement`]: Stock::engagement
    pub fn cut_engaged(&mut self, mv: &Move, cutter: &Cutter, tolerance_mm: f64) -> Result<Engagement> {
        let (placed, lat_dir) = self.prepare_engagement(mv, cutter, tolerance_mm)?;
        let grid = Stock { r: Vec::new(), ..*self };
        let stats = self
            .r
            .par_chunks_mut(self.grid.n_x)
            .enumerate()
            .map(|(j, row)| {
                let mut upd = Vec::new();
                let acc = grid.row_chip(j, row, &placed, mv, lat_dir, &mut upd);
                for (i, _, new) in upd {
                    row[i] = new;
                }
                acc
            })
            .collect::<Vec<_>>();
        Ok(merge_in_row_order(stats).finish())
    }

    fn prepare_engagement(&self, mv: &Move, cutter: &Cutter, tolerance_mm: f64) -> Result<(Vec<Placed>, V3)> {
        let pieces = Self::pieces_of(std::slice::from_ref(mv), cutter, tolerance_mm)?;
        let axis = unit(mv.axis_start, "move axis_start")?;
        let feed = reject(sub(mv.end, mv.start), axis);
        let lat_dir = if norm(feed) > 1e-12 { unit(cross(axis, feed), "lateral direction")? } else { [0.0; 3] };
        Ok((self.place(&pieces), lat_dir))
    }

    /// The chip one row gives up to the placed pieces (and the updates, in `upd`).
    fn row_chip(&self, j: usize, row: &[f64], placed: &[Placed], mv: &Move, lat_dir: V3,
                upd: &mut Vec<(usize, f64, f64)>) -> ChipStats {
        let here: Vec<&Placed> = placed.iter().filter(|p| Self::covers_row(p, j, self.grid.n_phi)).collect();
        let mut acc = ChipStats::default();
        if here.is_empty() {
            return acc;
        }
        self.row_updates(j, row, &here, upd);
        let th = self.phi(j);
        let (c, s) = (th.cos(), th.sin());
        let (dth, dx, nx) = (self.d_phi(), self.dx(), self.grid.n_x);
        for &(i, old, new) in upd.iter() {
            let wgt = if i == 0 || i + 1 == nx { 0.5 } else { 1.0 };
            let vol = wgt * 0.5 * (old * old - new * new) * dth * dx;
            let lat = dot(sub([self.x(i), old * c, old * s], mv.start), lat_dir);
            acc.volume += vol;
            acc.lat_min = acc.lat_min.min(lat);
            acc.lat_max = acc.lat_max.max(lat);
            acc.lat_moment += vol * lat;
            acc.depth_max = acc.depth_max.max(old - new);
            acc.rays += 1;
        }
        acc
    }

    /// The stock's outer surface as a closed, outward-oriented triangle mesh in the part frame
    /// (mm), for rescanning: every `stride_phi`-th row and `stride_x`-th column (the last
    /// column always), closed by flat discs at both ends fanned about points on the axis.
    /// Returns (vertices, triangles).
    pub fn to_mesh(&self, stride_phi: usize, stride_x: usize) -> Result<(Vec<[f64; 3]>, Vec<[u32; 3]>)> {
        if stride_phi == 0 || stride_x == 0 {
            return Err(Error::input("to_mesh: strides must be >= 1"));
        }
        let rows: Vec<usize> = (0..self.grid.n_phi).step_by(stride_phi).collect();
        let mut cols: Vec<usize> = (0..self.grid.n_x).step_by(stride_x).collect();
        if *cols.last().unwrap_or(&0) != self.grid.n_x - 1 {
            cols.push(self.grid.n_x - 1);
        }
        if rows.len() < 3 {
            return Err(Error::input(format!(
                "to_mesh: stride_phi = {stride_phi} leaves {} rows; expected >= 3",
                rows.len()
            )));
        }
        let (nr, nc) = (rows.len(), cols.len());
        if (nr * nc + 2) > u32::MAX as usize {
            return Err(Error::input("to_mesh: too many vertices for 32-bit indices; raise the strides"));
        }
        let mut v = Vec::with_capacity(nr * nc + 2);
        for &j in &rows {
            let th = self.phi(j);
            let (c, s) = (th.cos(), th.sin());
            for &i in &cols {
                let r = self.r[j * self.grid.n_x + i];
                v.push([self.x(i), r * c, r * s]);
            }
        }
        let c_lo = v.len() as u32;
        v.push([self.grid.x0, 0.0, 0.0]);
        let c_hi = v.len() as u32;
        v.push([self.grid.x_max(), 0.0, 0.0]);
        let id = |a: usize, b: usize| (a * nc + b) as u32;
        let mut f = Vec::with_capacity(2 * nr * nc + 2 * nr);
        for a in 0..nr {
            let a1 = (a + 1) % nr;
            for b in 0..nc - 1 {
                f.push([id(a, b), id(a1, b), id(a, b + 1)]);
                f.push([id(a1, b), id(a1, b + 1), id(a, b + 1)]);
            }
            f.push([c_lo, id(a1, 0), id(a, 0)]);
            f.push([c_hi, id(a, nc - 1), id(a1, nc - 1)]);
        }
        Ok((v, f))
    }
}

/// The rows' chips added in row order: a rayon `reduce` adds them in an order that follows work
/// stealing, so the chip's float sums (and the compliance model's deflection) would differ in
/// their last bits between runs of the same cut.
fn merge_in_row_order(rows: Vec<ChipStats>) -> ChipStats {
    rows.into_iter().fold(ChipStats::default(), ChipStats::merge)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    const R0: f64 = 40.0;

    fn field(nt: usize, nx: usize) -> Stock {
        Stock::new(-20.0, 20.0, nt, nx, R0).unwrap()
    }

    /// A line along +x at phi = pi/2 (tool pointing down -z... i.e. toward the axis from +z).
    fn line_at(depth: f64, x0: f64, x1: f64) -> Move {
        let tip_r = R0 - depth;
        Move { start: [x0, 0.0, tip_r], end: [x1, 0.0, tip_r], axis_start: [0.0, 0.0, -1.0], axis_end: [0.0, 0.0, -1.0] }
    }

    fn row_of(f: &Stock, phi: f64) -> usize {
        ((phi / f.d_phi()).round() as usize) % f.n_phi()
    }

    #[test]
    fn flat_end_mill_leaves_a_slot_of_width_2r_and_depth_d() {
        let (rad, depth) = (3.175, 2.0);
        let mut f = field(7200, 401);
        let cutter = Cutter::new(CutterKind::Flat, rad, 30.0).unwrap();
        let vol = f.cut(&[line_at(depth, -30.0, 30.0)], &cutter, 0.01).unwrap();
        let mid = 200; // x = 0
        let tip = R0 - depth;
        let mut max_err: f64 = 0.0;
        let mut edge_lo = f64::INFINITY;
        let mut edge_hi = f64::NEG_INFINITY;
        for j in 0..f.n_phi() {
            let phi = f.phi(j) - PI / 2.0;
            let r = f.radii()[j * f.n_x() + mid];
            // Analytic: the flat bottom at radius tip under the axis, walls |y| = R, only where
            // the walls reach the surface (|sin phi| <= R / R0).
            let expect = if phi.cos() > 0.0 && (R0 * phi.sin()).abs() <= rad { (tip / phi.cos()).min(R0) } else { R0 };
            max_err = max_err.max((r - expect).abs());
            if r < R0 - 1e-9 {
                let y = R0 * phi.sin();
                edge_lo = edge_lo.min(y);
                edge_hi = edge_hi.max(y);
            }
        }
        assert!(max_err < 1e-9, "profile error {max_err}");
        // Slot depth at the centre, width at the surface 2R within one angular pitch.
        let centre = f.radii()[row_of(&f, PI / 2.0) * f.n_x() + mid];
        assert!((R0 - centre - depth).abs() < 1e-12, "depth {}", R0 - centre);
        let pitch = R0 * f.d_phi();
        assert!(((edge_hi - edge_lo) - 2.0 * rad).abs() < 2.0 * pitch, "width {}", edge_hi - edge_lo);
        // Volume: 40 mm of slot of the analytic cross-section (numerical check against the grid).
        let (dth, n) = (f.d_phi(), f.n_phi());
        let area: f64 = (0..n)
            .map(|j| {
                let r = f.radii()[j * f.n_x() + mid];
                0.5 * (R0 * R0 - r * r) * dth
            })
            .sum();
        assert!((vol - area * 40.0).abs() < 1e-6 * vol, "volume {vol} vs {}", area * 40.0);
    }

    #[test]
    fn ball_end_mill_leaves_the_circular_profile() {
        let (rad, depth) = (3.0, 1.5);
        let mut f = field(7200, 81);
        let cutter = Cutter::new(CutterKind::Ball, rad, 30.0).unwrap();
        f.cut(&[line_at(depth, -30.0, 30.0)], &cutter, 0.01).unwrap();
        let mid = 40;
        let centre_z = R0 - depth + rad;
        let mut max_err: f64 = 0.0;
        for j in 0..f.n_phi() {
            let th = f.phi(j);
            let s = th.sin(); // z component of the ray rho (cos, sin)
            // Analytic: the ray rho (c, s) enters the circle |(y, z) - (0, centre_z)| = R.
            let b = s * centre_z;
            let disc = b * b - (centre_z * centre_z - rad * rad);
            let expect = if disc >= 0.0 && b > 0.0 { (b - disc.sqrt()).min(R0) } else { R0 };
            let r = f.radii()[j * f.n_x() + mid];
            max_err = max_err.max((r - expect).abs());
        }
        assert!(max_err < 1e-9, "ball profile error {max_err}");
        let bottom = f.radii()[row_of(&f, PI / 2.0) * f.n_x() + mid];
        assert!((R0 - bottom - depth).abs() < 1e-12);
    }

    #[test]
    fn slot_ends_follow_the_cutter_and_batches_are_order_free() {
        let cutter = Cutter::new(CutterKind::Flat, 3.0, 30.0).unwrap();
        let moves = [line_at(1.0, -5.0, 0.0), line_at(1.0, 0.0, 5.0), line_at(3.0, -2.0, -2.0)];
        let mut a = field(720, 201);
        a.cut(&moves, &cutter, 0.01).unwrap();
        let mut rev = moves;
        rev.reverse();
        let mut b = field(720, 201);
        b.cut(&rev, &cutter, 0.01).unwrap();
        assert_eq!(a.radii(), b.radii());
        // The slot ends in a half disc of radius R about the end point: at x = 5 + 2.9 the ray
        // under the tool is cut, at 5 + 3.1 it is not.
        let j = row_of(&a, PI / 2.0);
        let col = |x: f64| ((x + 20.0) / a.dx()).round() as usize;
        assert!((a.radii()[j * a.n_x() + col(7.8)] - 39.0).abs() < 1e-9);
        assert!((a.radii()[j * a.n_x() + col(8.2)] - R0).abs() < 1e-12);
        // The deeper plunge at x = -2 (a zero-length move: the tool itself).
        assert!((a.radii()[j * a.n_x() + col(-2.0)] - 37.0).abs() < 1e-9);
    }

    #[test]
    fn ramps_are_swept_exactly() {
        let cutter = Cutter::new(CutterKind::Flat, 3.0, 30.0).unwrap();
        // Ramp from depth 0 at x=-10 to depth 2 at x=+10: the floor under the centre is the line.
        let mv = Move { start: [-10.0, 0.0, R0], end: [10.0, 0.0, R0 - 2.0], axis_start: [0.0, 0.0, -1.0], axis_end: [0.0, 0.0, -1.0] };
        let mut f = field(720, 401);
        f.cut(&[mv], &cutter, 0.01).unwrap();
        let j = row_of(&f, PI / 2.0);
        for i in 0..f.n_x() {
            let x = f.x(i);
            if !(-9.0..=9.0).contains(&x) {
                continue;
            }
            // The flat bottom trailing behind the tip stays at the tip height of the latest
            // point whose disc covers x: the floor is the ramp height at x + R.
            let floor_exact = R0 - 2.0 * ((x + 3.0).min(10.0) + 10.0) / 20.0;
            let r = f.radii()[j * f.n_x() + i];
            assert!((r - floor_exact).abs() < 1e-9, "x={x}: {r} vs {floor_exact}");
        }
    }

    #[test]
    fn oblique_sweeps_match_dense_sampling_of_the_tool() {
        // A tilted tool on a 3-D ramp: the closed-form sweep against the union of 4000 static
        // tool instances along the move (which it must contain, and exceed only by the
        // sampling gap).
        for kind in [CutterKind::Flat, CutterKind::Ball] {
            let cutter = Cutter::new(kind, 2.5, 20.0).unwrap();
            let ax = { let a = [0.0, 0.25, -1.0]; let n = norm(a); scale(a, 1.0 / n) };
            let mv = Move { start: [-6.0, -1.0, R0 + 0.5], end: [7.0, 2.0, R0 - 1.5], axis_start: ax, axis_end: ax };
            let mut exact = field(1440, 161);
            exact.cut(&[mv], &cutter, 0.01).unwrap();
            let n = 4000;
            let samples: Vec<Move> = (0..=n)
                .map(|k| {
                    let t = k as f64 / n as f64;
                    let p = add(mv.start, scale(sub(mv.end, mv.start), t));
                    Move { start: p, end: p, axis_start: ax, axis_end: ax }
                })
                .collect();
            let mut dense = field(1440, 161);
            dense.cut(&samples, &cutter, 0.01).unwrap();
            let step = norm(sub(mv.end, mv.start)) / n as f64;
            let mut worst: f64 = 0.0;
            for (a, b) in exact.radii().iter().zip(dense.radii()) {
                assert!(*a <= *b + 1e-9, "{kind:?}: sweep misses material the tool reaches ({a} > {b})");
                worst = worst.max(b - a);
            }
            // Sampling gap on a tilted flat bottom: the tool moves `step`, its bottom edge by at
            // most step over the slope.
            assert!(worst < step, "{kind:?}: sweep exceeds the sampled union by {worst}");
            assert!(exact.volume() < field(1440, 161).volume());
        }
    }

    #[test]
    fn engagement_is_the_same_bits_on_any_thread_count() {
        let (nt, nx) = (3600, 121);
        let f = Stock::new(-30.0, 30.0, nt, nx, R0).unwrap();
        let cutter = Cutter::new(CutterKind::Ball, 3.0, 40.0).unwrap();
        let mv = Move { start: [-8.0, 1.0, R0 - 0.7], end: [9.0, -2.0, R0 - 0.4], axis_start: [0.0, 0.1, -1.0], axis_end: [0.05, 0.0, -1.0] };
        let on = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            pool.install(|| {
                let mut g = f.clone();
                let cut = g.cut_engaged(&mv, &cutter, 0.01).unwrap();
                (f.engagement(&mv, &cutter, 0.01).unwrap(), cut, g.volume())
            })
        };
        let (one, one_cut, one_volume) = on(1);
        assert!(one.volume_mm3 > 1.0, "the move must cut: {one:?}");
        for threads in [2, 3, 5] {
            let (e, cut, volume) = on(threads);
            assert_eq!(e, one, "{threads} threads");
            assert_eq!(cut, one_cut, "{threads} threads");
            assert_eq!(volume.to_bits(), one_volume.to_bits(), "{threads} threads");
        }
    }

    #[test]
    fn engagement_measures_the_paper_edge_cut() {
        // A line at the edge of a raised block: material only on one side (y > 0) of the path.
        let (rad, depth, a_e) = (6.35, 5.0, 6.35);
        let (nt, nx) = (14400, 121);
        let mut radii = vec![R0 - 10.0; nt * nx];
        let probe = Stock::new(-30.0, 30.0, nt, nx, 0.0).unwrap();
        for j in 0..nt {
            // Block: full radius on the +y side of the plane y = 0 (upper half), lower elsewhere.
            let th = probe.phi(j);
            if th.cos() >= 0.0 && th.sin() > 0.5 {
                for i in 0..nx {
                    radii[j * nx + i] = R0;
                }
            }
        }
        let f = Stock::from_radii(-30.0, 30.0, nt, nx, radii).unwrap();
        let cutter = Cutter::new(CutterKind::Flat, rad, 40.0).unwrap();
        // The block starts at y = 0; the tool centre at y = a_e - R engages a_e of it.
        let yc = a_e - rad;
        let mv = Move { start: [-5.0, yc, R0 - depth], end: [5.0, yc, R0 - depth], axis_start: [0.0, 0.0, -1.0], axis_end: [0.0, 0.0, -1.0] };
        let e = f.engagement(&mv, &cutter, 0.01).unwrap();
        // Removed per unit feed (interior 10 mm): ~ a_p * a_e plus the two half-disc end caps,
        // and the curved surface; check a_e and a_p, and the side.
        let width = e.lateral_max_mm - e.lateral_min_mm;
        assert!((width - a_e).abs() < 0.15, "a_e {width}");
        assert!((e.depth_max_mm - depth).abs() < 0.4, "a_p {}", e.depth_max_mm);
        // Lateral = axis x feed = (0,0,-1) x (1,0,0) = (0,-1,0): material at +y is negative.
        assert!(e.lateral_centroid_mm < 0.0);
        // Engagement does not change the stock; cut_engaged reports the same chip and cuts it.
        assert_eq!(f.radii()[0], R0 - 10.0);
        let mut g = f.clone();
        let e2 = g.cut_engaged(&mv, &cutter, 0.01).unwrap();
        assert_eq!(e, e2);
        let mut h = f.clone();
        let vol = h.cut(&[mv], &cutter, 0.01).unwrap();
        assert!((vol - e.volume_mm3).abs() < 1e-9 * vol);
        assert_eq!(g.radii(), h.radii());
    }

    /// Same rays, radii and extremes exactly; sums (volume, moment) to the last bits, as rayon's
    /// reduction order varies between runs.
    fn same_chip(a: Engagement, b: Engagement) {
        assert_eq!((a.rays_cut, a.depth_max_mm, a.lateral_min_mm, a.lateral_max_mm), (b.rays_cut, b.depth_max_mm, b.lateral_min_mm, b.lateral_max_mm));
        assert!((a.volume_mm3 - b.volume_mm3).abs() <= 1e-12 * b.volume_mm3.abs(), "{a:?} vs {b:?}");
        assert!((a.lateral_centroid_mm - b.lateral_centroid_mm).abs() <= 1e-12, "{a:?} vs {b:?}");
    }

    #[test]
    fn pruned_search_equals_the_exhaustive_one() {
        // A bumpy stock (a lump on a pipe) cut by flat and ball mills along radial, tilted,
        // plunging, ramping and axis-turning moves around the part: every radius, volume and
        // chip of the pruned search (oriented-box rows, surface-point rejection) must equal the
        // exhaustive search's exactly.
        let (nt, nx) = (900, 241);
        let probe = Stock::new(-12.0, 12.0, nt, nx, 0.0).unwrap();
        let mut radii = vec![0.0; nt * nx];
        for j in 0..nt {
            for i in 0..nx {
                let (ph, x) = (probe.phi(j), probe.x(i));
                let lump = 3.0 * (-((x - 1.0).powi(2) + (25.0 * (ph - 1.0)).powi(2)) / 18.0).exp();
                radii[j * nx + i] = 25.0 + lump + 0.05 * (3.0 * x + 7.0 * ph).sin();
            }
        }
        let base = Stock::from_radii(-12.0, 12.0, nt, nx, radii).unwrap();
        let mut seed: u64 = 0x9e37_79b9_7f4a_7c15;
        let mut rnd = move || {
            seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (seed >> 11) as f64 / (1u64 << 53) as f64
        };
        let mut n_cut = 0;
        for kind in [CutterKind::Flat, CutterKind::Ball] {
            let cutter = Cutter::new(kind, 3.0, 15.0).unwrap();
            let mut fast = base.clone();
            let mut slow = base.clone().with_exhaustive_search(true);
            for _ in 0..40 {
                let ph = 0.4 + 1.2 * rnd();
                let radial = [0.0, -ph.cos(), -ph.sin()];
                let tilt = |a: V3, t: f64| unit(add(a, [t, 0.3 * t * ph.sin(), -0.3 * t * ph.cos()]), "").unwrap();
                let a0 = tilt(radial, 0.6 * (rnd() - 0.5));
                let a1 = if rnd() < 0.3 { tilt(radial, 0.6 * (rnd() - 0.5)) } else { a0 };
                let r_tip = 25.0 + 4.0 * rnd() - 1.0;
                let start = [-8.0 + 16.0 * rnd(), r_tip * ph.cos(), r_tip * ph.sin()];
                let (dph, r_end) = (0.2 * (rnd() - 0.5), r_tip + if rnd() < 0.4 { 2.0 * (rnd() - 0.5) } else { 0.0 });
                let end = [start[0] + 6.0 * (rnd() - 0.5), r_end * (ph + dph).cos(), r_end * (ph + dph).sin()];
                let mv = Move { start, end, axis_start: a0, axis_end: a1 };
                same_chip(fast.engagement(&mv, &cutter, 0.02).unwrap(), slow.engagement(&mv, &cutter, 0.02).unwrap());
                let e = fast.cut_engaged(&mv, &cutter, 0.02).unwrap();
                same_chip(e, slow.cut_engaged(&mv, &cutter, 0.02).unwrap());
                n_cut += usize::from(e.rays_cut > 0);
                assert_eq!(fast.radii(), slow.radii());
            }
            let batch = [line_at(0.0, -5.0, 5.0), line_at(0.0, -6.0, 6.0)].map(|mut m| {
                m.start[2] = 26.0;
                m.end[2] = 26.5;
                m
            });
            let (v_fast, v_slow) = (fast.cut(&batch, &cutter, 0.02).unwrap(), slow.cut(&batch, &cutter, 0.02).unwrap());
            assert!((v_fast - v_slow).abs() <= 1e-12 * v_slow.abs(), "{v_fast} vs {v_slow}");
            assert_eq!(fast.radii(), slow.radii());
        }
        assert!(n_cut > 30, "only {n_cut} of 80 moves cut material");
    }

    #[test]
    fn mesh_export_is_closed_and_oriented_and_round_trips() {
        let mut f = field(360, 81);
        let cutter = Cutter::new(CutterKind::Flat, 3.0, 30.0).unwrap();
        f.cut(&[line_at(2.0, -5.0, 5.0)], &cutter, 0.01).unwrap();
        let (v, t) = f.to_mesh(1, 1).unwrap();
        let mesh = Mesh::new(&v, &t).unwrap();
        assert!(mesh.is_oriented());
        // Sampling the exported mesh reproduces the field at the grid nodes.
        let g = Stock::from_mesh(&mesh, -20.0, 20.0, 360, 81, 60.0).unwrap();
        let err = f.radii().iter().zip(g.radii()).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
        assert!(err < 1e-6, "round trip error {err}");
        // Volume of the closed mesh (divergence theorem) equals the field's volume to the
        // discretisation of a polygonal cross-section.
        let vol_mesh: f64 = t
            .iter()
            .map(|tri| {
                let (a, b, c) = (v[tri[0] as usize], v[tri[1] as usize], v[tri[2] as usize]);
                dot(a, cross(b, c)) / 6.0
            })
            .sum();
        let poly = 0.5 * (f.d_phi()).sin() / f.d_phi(); // polygon vs circle sector ratio / 2
        assert!(vol_mesh > 0.0);
        assert!((vol_mesh - 2.0 * poly * f.volume()).abs() < 2e-3 * vol_mesh, "{vol_mesh} vs {}", f.volume());
    }

    #[test]
    fn bad_input_is_refused_with_a_reason() {
        assert!(Stock::new(1.0, 0.0, 10, 10, 5.0).unwrap_err().to_string().contains("x range"));
        assert!(Stock::new(0.0, 1.0, 2, 10, 5.0).unwrap_err().to_string().contains("n_phi"));
        assert!(Cutter::new(CutterKind::Flat, -1.0, 10.0).unwrap_err().to_string().contains("radius"));
        assert!(Cutter::new(CutterKind::Ball, 3.0, 2.0).unwrap_err().to_string().contains("length"));
        assert!(CutterKind::parse("bull").is_err());
        let mut f = field(36, 11);
        let c = Cutter::new(CutterKind::Flat, 3.0, 30.0).unwrap();
        let mut bad = line_at(1.0, 0.0, 1.0);
        bad.axis_start = [0.0, 0.0, 0.0];
        assert!(f.cut(&[bad], &c, 0.01).unwrap_err().to_string().contains("move 0"));
        bad.axis_start = [0.0, 0.0, -1.0];
        bad.end[0] = f64::NAN;
        assert!(f.cut(&[bad], &c, 0.01).is_err());
        assert!(f.cut(&[line_at(1.0, 0.0, 1.0)], &c, 0.0).is_err());
        let r = vec![1.0; 36 * 11 - 1];
        assert!(Stock::from_radii(0.0, 1.0, 36, 11, r).unwrap_err().to_string().contains("expected"));
    }
}
