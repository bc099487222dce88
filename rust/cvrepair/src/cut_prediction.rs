//! The repair loop's prediction of a planned layer: the ideal cut of its passes, segment by
//! segment, into the loop's own height-field model of the measured stock, with the segment
//! that shaped each ray last.
//!
//! # Model
//! Passes are polylines of tool tips in the part frame P (mm) with one unit tool axis each
//! (+z_F, holder -> tip). Segment `i` of a pass (points `i -> i+1`) is cut with
//! [`Stock::cut_engaged`] after lifting it along the axis by
//! `min(lift_per_mm2 * A_prev, max_lift_mm)`, `A_prev` the chip section (removed volume over
//! segment length, mm^2) of the segment cut just before it in the same pass. The lift is a small
//! stand-in for a compliant robot's deflection: where a big-chip line and an overlapping
//! small-chip line reach the same planned depth, the ray is credited to the small chip, which
//! really cuts deeper there. A ray belongs to the last segment that lowered it by more than
//! `min_depth_mm`, and its depth is the total it lost up to that segment.
//!
//! This is `cvrepair_rs.repair_loop.predict_cut`'s algorithm; the Python reference is kept
//! there (`_predict_cut_reference`) and the two agree to rounding (tests/test_demo_fast.py).

use crate::dexel::{Move, Stock};
use crate::grid::Cutter;
use crate::error::{Error, Result};

type V3 = [f64; 3];

/// One planned pass: tool tips (part frame, mm) and its tool axis (any non-zero length).
#[derive(Debug, Clone)]
pub struct PlannedPass {
    /// Tool-tip points, mm, in cutting order.
    pub points: Vec<V3>,
    /// Tool axis (+z_F), normalised here.
    pub axis: V3,
}

/// Parameters of the prediction (see the module docs).
#[derive(Debug, Clone, Copy)]
pub struct PredictionParams {
    /// Sweep tolerance handed to the height field, mm.
    pub tolerance_mm: f64,
    /// A ray is owned by a segment only when it lowers it by more than this, mm.
    pub min_depth_mm: f64,
    /// Lift per mm^2 of the previous segment's chip, mm / mm^2.
    pub lift_per_mm2: f64,
    /// Largest lift, mm.
    pub max_lift_mm: f64,
}

/// The predicted cut (module docs). Ray arrays are row-major like the height field's radii.
#[derive(Debug, Clone, Default)]
pub struct PredictedCut {
    /// Radius of every ray after the cut, mm.
    pub radii_after: Vec<f64>,
    /// Global index of the segment that shaped each ray last; -1 none.
    pub owner: Vec<i64>,
    /// Radial depth removed from each ray up to its owner, mm.
    pub depth: Vec<f64>,
    /// Pass index of each segment.
    pub segment_pass: Vec<i64>,
    /// Chip section of each segment, mm^2.
    pub chip_mm2: Vec<f64>,
    /// Axial position of each segment's midpoint, mm.
    pub segment_x_mm: Vec<f64>,
    /// Segment start and end (unlifted), part frame, mm.
    pub segment_start: Vec<V3>,
    /// See `segment_start`.
    pub segment_end: Vec<V3>,
    /// Unit tool axis of each segment.
    pub segment_axis: Vec<V3>,
    /// Per pass, the chip at each point (mean of its one or two segments), mm^2.
    pub point_chip_mm2: Vec<Vec<f64>>,
    /// The lift each segment was cut with, mm.
    pub lift_mm: Vec<f64>,
}

/// Cut `passes` into `stock` (consumed and returned cut in `radii_after`); see the module docs.
pub fn predict_cut(mut stock: Stock, passes: &[PlannedPass], cutter: &Cutter, p: PredictionParams) -> Result<PredictedCut> {
    for (name, v) in [("tolerance_mm", p.tolerance_mm), ("min_depth_mm", p.min_depth_mm), ("lift_per_mm2", p.lift_per_mm2), ("max_lift_mm", p.max_lift_mm)] {
        if !(v.is_finite() && v >= 0.0) {
            return Err(Error::input(format!("predict_cut: {name} = {v}; expected a finite value >= 0")));
        }
    }
    let before = stock.radii().to_vec();
    let mut prev = before.clone();
    let n = before.len();
    let mut out = PredictedCut { owner: vec![-1; n], depth: vec![0.0; n], ..Default::default() };
    for (k, ps) in passes.iter().enumerate() {
        let a = ps.axis;
        let len_a = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
        if !(len_a.is_finite() && len_a > 0.0) {
            return Err(Error::input(format!("predict_cut: pass {k} has tool axis {a:?}; expected a finite non-zero vector")));
        }
        let ax = [a[0] / len_a, a[1] / len_a, a[2] / len_a];
        if let Some(i) = ps.points.iter().position(|q| q.iter().any(|c| !c.is_finite())) {
            return Err(Error::input(format!("predict_cut: pass {k} point {i} = {:?} is not finite", ps.points[i])));
        }
        let m = ps.points.len();
        let mut c_seg = vec![0.0; m.saturating_sub(1)];
        let mut last_chip = 0.0;
        for i in 0..m.saturating_sub(1) {
            let (s, e) = (ps.points[i], ps.points[i + 1]);
            let lift = (p.lift_per_mm2 * last_chip).min(p.max_lift_mm);
            let shift = [-ax[0] * lift, -ax[1] * lift, -ax[2] * lift];
            let mv = Move {
                start: [s[0] + shift[0], s[1] + shift[1], s[2] + shift[2]],
                end: [e[0] + shift[0], e[1] + shift[1], e[2] + shift[2]],
                axis_start: ax,
                axis_end: ax,
            };
            let eng = stock.cut_engaged(&mv, cutter, p.tolerance_mm).map_err(|err| Error::input(format!("predict_cut: pass {k} segment {i}: {err}")))?;
            let d = [e[0] - s[0], e[1] - s[1], e[2] - s[2]];
            let length = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
            c_seg[i] = if length > 1e-9 { eng.volume_mm3 / length } else { 0.0 };
            last_chip = c_seg[i];
            let id = out.chip_mm2.len() as i64;
            if eng.rays_cut > 0 {
                let now = stock.radii();
                for q in 0..n {
                    let r = now[q];
                    if r != prev[q] {
                        if prev[q] - r > p.min_depth_mm {
                            out.owner[q] = id;
                            out.depth[q] = before[q] - r;
                        }
                        prev[q] = r;
                    }
                }
            }
            out.segment_pass.push(k as i64);
            out.chip_mm2.push(c_seg[i]);
            out.segment_x_mm.push(0.5 * (s[0] + e[0]));
            out.lift_mm.push(lift);
            out.segment_start.push(s);
            out.segment_end.push(e);
            out.segment_axis.push(ax);
        }
        let mut pc = vec![0.0; m];
        if !c_seg.is_empty() {
            for (i, c) in c_seg.iter().enumerate() {
                pc[i] += c;
                pc[i + 1] += c;
            }
            for v in pc.iter_mut().take(m - 1).skip(1) {
                *v *= 0.5;
            }
        }
        out.point_chip_mm2.push(pc);
    }
    out.radii_after = prev;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grid::CutterKind;

    #[test]
    fn a_slot_is_owned_by_its_line_and_overlaps_by_the_later_one() {
        let stock = Stock::new(-20.0, 20.0, 720, 161, 30.0).unwrap();
        let cutter = Cutter::new(CutterKind::Flat, 3.0, 20.0).unwrap();
        let line = |y: f64, depth: f64| PlannedPass {
            points: (0..6).map(|i| [-10.0 + 4.0 * i as f64, y, 30.0 - depth]).collect(),
            axis: [0.0, 0.0, -2.0],
        };
        let params = PredictionParams { tolerance_mm: 0.02, min_depth_mm: 0.001, lift_per_mm2: 0.0, max_lift_mm: 0.05 };
        let out = predict_cut(stock.clone(), &[line(0.0, 1.0), line(2.0, 1.2)], &cutter, params).unwrap();
        assert_eq!(out.chip_mm2.len(), 10);
        assert_eq!(out.segment_pass, vec![0, 0, 0, 0, 0, 1, 1, 1, 1, 1]);
        // The chip section of a flat bottom at z = z0 under the cylinder r = 30 over a lateral
        // band [a, b]: the integral of sqrt(900 - y^2) - z0. The first line cuts |y| <= 3 at
        // z0 = 29 (5.70 mm^2); the second, 2 mm over and 0.2 mm deeper, the strip 3 <= y <= 5
        // at z0 = 28.8 and 0.2 mm more over -1 <= y <= 3.
        let section = |a: f64, b: f64, z0: f64| (0..2000).map(|k| {
            let y = a + (b - a) * (k as f64 + 0.5) / 2000.0;
            ((900.0 - y * y).sqrt() - z0) * (b - a) / 2000.0
        }).sum::<f64>();
        let (first, second) = (section(-3.0, 3.0, 29.0), section(3.0, 5.0, 28.8) + 4.0 * 0.2);
        assert!((out.chip_mm2[2] - first).abs() < 0.1, "{} vs {first}", out.chip_mm2[2]);
        assert!((out.chip_mm2[7] - second).abs() < 0.1, "{} vs {second}", out.chip_mm2[7]);
        let nx = 161;
        let ray = |phi: f64, x: f64| ((phi / (std::f64::consts::TAU / 720.0)).round() as usize) * nx + ((x + 20.0) / 0.25).round() as usize;
        // phi = atan2(z, y). Under the first line only (y = -2 mm): owned by pass 0; under both
        // (y = +1): pass 1.
        let under_first = ray(29.0f64.atan2(-2.0), 0.0);
        let under_both = ray(29.0f64.atan2(1.0), 0.0);
        assert_eq!(out.segment_pass[out.owner[under_first] as usize], 0);
        assert_eq!(out.segment_pass[out.owner[under_both] as usize], 1);
        assert!(out.depth[under_both] > 1.1 && out.depth[under_both] < 1.25, "{}", out.depth[under_both]);
        assert_eq!(out.owner[ray(3.0, 0.0)], -1);
        // The predicted surface is what cutting the same moves directly leaves.
        let mut direct = stock.clone();
        for ps in [line(0.0, 1.0), line(2.0, 1.2)] {
            for w in ps.points.windows(2) {
                direct.cut_engaged(&Move { start: w[0], end: w[1], axis_start: [0.0, 0.0, -1.0], axis_end: [0.0, 0.0, -1.0] }, &cutter, 0.02).unwrap();
            }
        }
        assert_eq!(direct.radii(), &out.radii_after[..]);
        assert_eq!(out.point_chip_mm2[0].len(), 6);
        assert!((out.point_chip_mm2[0][1] - 0.5 * (out.chip_mm2[0] + out.chip_mm2[1])).abs() < 1e-12);
    }

    #[test]
    fn bad_axis_is_refused() {
        let stock = Stock::new(-5.0, 5.0, 36, 11, 10.0).unwrap();
        let cutter = Cutter::new(CutterKind::Flat, 1.0, 5.0).unwrap();
        let bad = PlannedPass { points: vec![[0.0, 0.0, 9.0], [1.0, 0.0, 9.0]], axis: [0.0; 3] };
        let params = PredictionParams { tolerance_mm: 0.02, min_depth_mm: 0.001, lift_per_mm2: 0.004, max_lift_mm: 0.05 };
        assert!(predict_cut(stock, &[bad], &cutter, params).unwrap_err().to_string().contains("tool axis"));
    }
}
