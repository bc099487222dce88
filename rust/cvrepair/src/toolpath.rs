//! Layered repair tool paths on a turned part, with computed gouge and coverage checks.
//!
//! # Geometry
//! A turned part's nominal surface is described in cylindrical coordinates of the part frame P:
//! a point is `(x, rho cos phi, rho sin phi)`, `phi` measured from +y_P toward +z_P. The excess
//! material of a defect is a height field over that surface on a regular `(phi, x)` grid
//! ([`CylGrid`]): the stock reaches radius `R_nom(phi, x) + h(phi, x)`.
//!
//! The cutter's axis is radial (`+z_F = -e_rho`, from the holder out through the tip toward the
//! part axis) and it feeds along +/-x_P: the stage indexes `theta` between lines so each line is
//! presented to the robot at the same working azimuth, as in the paper's experiment.
//!
//! # The cutter's lower envelope (drop-cutter on a cylinder)
//! For a tool with its tip at radius `r_t`, angle `phi_t`, axial position `x_t`, a material column
//! at `(phi, x)` with `dphi = phi - phi_t`, `dx = x - x_t` meets the tool first at
//! - flat end mill: `rho_low = r_t / cos(dphi)` if `dx^2 + r_t^2 tan^2(dphi) <= rc^2`;
//! - ball end mill (centre `c = r_t + rc` on the axis):
//!   `rho_low = c cos(dphi) - sqrt(rc^2 - dx^2 - c^2 sin^2(dphi))` when the root is real,
//!
//! exactly (not linearised), because a point at radius `rho` lies at axial distance
//! `rho cos(dphi)` and lateral distance `sqrt(dx^2 + rho^2 sin^2(dphi))` from the tool axis.
//! Inverting the same relations gives the drop-cutter bound: the tip must satisfy
//! `r_t >= target cos(dphi) - g(lat)` at every footprint point, `g = 0` (flat) or
//! `rc - sqrt(rc^2 - lat^2)` (ball), `lat^2 = dx^2 + target^2 sin^2(dphi)`.
//!
//! # Plan
//! Roughing layers cut to `h_k = h_max - k * delta` (`delta <= a_p`), never below the finishing
//! allowance; per layer, lines spaced by the roughing stepover (arc length at the tip, <= the cut
//! width). The finishing pass drops the cutter onto the nominal surface itself, with a stepover
//! chosen from the exact cusp height so the scallops stay below half the coverage tolerance. Each
//! pass is a quarter-arc lead-in in the (x, rho) plane, the cut, and a quarter-arc lead-out; links
//! retract radially to a safe radius, index the stage and traverse.
//!
//! # Checks (computed on the grid, reported)
//! Every pass is swept over the grid at half-cell steps with the envelope above: the remaining
//! stock after the whole path gives the coverage check (no cell within reach left more than the
//! tolerance above nominal) and `max(R_nom - rho_low)` over every sample gives the gouge check.

use nalgebra::{Matrix4, Vector3};
use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::grid::{Cutter, CylGrid, HeightField};
use crate::numeric::{largest_within, wrap_pi};

/// Parameters of the generator (mm, rad).
#[derive(Debug, Clone)]
pub struct PathParams {
    /// Maximum radial depth of cut per roughing layer, a_p (mm).
    pub layer_depth: f64,
    /// Roughing stepover between lines, as arc length at the tip (mm); <= 2 cutter radii.
    pub stepover: f64,
    /// Material left above nominal by the roughing layers (mm), >= 0.
    pub finishing_allowance: f64,
    /// Coverage tolerance: material left above nominal after the path (mm), > 0.
    pub coverage_tol: f64,
    /// Radius of the quarter-arc lead-in and lead-out (mm), > 0.
    pub lead_radius: f64,
    /// Safe clearance above the highest stock for links (mm), > 0.
    pub clearance: f64,
    /// Allowed axial range of the tool tip on cutting moves (mm, part frame); a defect with
    /// material outside `[x_tip_min - rc, x_tip_max + rc]` cannot be reached.
    pub x_tip_range: [f64; 2],
    /// Working azimuth in the stage frame, angle about +x_S from +y_S toward +z_S (rad).
    pub work_azimuth: f64,
    /// Part mounting at theta = 0 (`T_stage_part0`), used to present each line at the azimuth.
    pub t_stage_part0: Matrix4<f64>,
    /// Robot base origin in the stage frame (mm); the first line starts at the stock point
    /// furthest from it. `None` starts at the largest x.
    pub robot_base_stage: Option<[f64; 3]>,
}

impl Default for PathParams {
    fn default() -> Self {
        PathParams {
            layer_depth: 5.0,
            stepover: 6.35,
            finishing_allowance: 0.5,
            coverage_tol: 0.05,
            lead_radius: 3.0,
            clearance: 5.0,
            x_tip_range: [f64::NEG_INFINITY, f64::INFINITY],
            work_azimuth: std::f64::consts::FRAC_PI_2,
            t_stage_part0: Matrix4::identity(),
            robot_base_stage: None,
        }
    }
}

/// What a move does (the G-code and the collision checker treat them differently).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MoveKind {
    /// Quarter-arc entry into the cut.
    LeadIn,
    /// The cut itself.
    Cut,
    /// Quarter-arc exit.
    LeadOut,
    /// Link: radial retract, stage index with traverse, radial approach (rapid).
    Link,
}

/// One pass: a line at fixed stage angle (lead-in, cut, lead-out), in the part frame.
#[derive(Debug, Clone)]
pub struct Pass {
    /// Layer index (0-based; the finishing pass has the last index).
    pub layer: usize,
    /// True for the finishing pass onto the nominal surface.
    pub finishing: bool,
    /// Line index within its layer, in cutting order.
    pub line: usize,
    /// Part-frame angle of the line (rad).
    pub phi: f64,
    /// Stage angle that presents the line at the working azimuth (rad).
    pub theta: f64,
    /// Tool-tip points (mm, part frame).
    pub points: Vec<[f64; 3]>,
    /// Move kind of the segment ending at each point (the first point's is `LeadIn`).
    pub kinds: Vec<MoveKind>,
    /// Tool axis (unit, holder -> tip, part frame): `-e_rho(phi)`.
    pub axis: [f64; 3],
}

/// A link between two passes in the part frame: per point the stage angle changes, so the tool
/// axis (fixed in the table) changes in the part frame.
#[derive(Debug, Clone)]
pub struct Link {
    /// Index of the pass it leaves (`usize::MAX` for the approach before the first pass).
    pub from_pass: usize,
    /// Index of the pass it reaches (`usize::MAX` for the final retract).
    pub to_pass: usize,
    /// Tool-tip points (mm, part frame).
    pub points: Vec<[f64; 3]>,
    /// Stage angle at each point (rad).
    pub theta: Vec<f64>,
    /// Part-frame angle of the tool axis at each point (rad): axis = `-e_rho(phi)`.
    pub phi: Vec<f64>,
}

/// The generated path with its computed checks.
#[derive(Debug, Clone)]
pub struct ToolPath {
    /// Passes in cutting order.
    pub passes: Vec<Pass>,
    /// Links: approach, between consecutive passes, final retract (`passes.len() + 1`).
    pub links: Vec<Link>,
    /// Roughing levels above nominal (mm), one per roughing layer.
    pub layer_heights: Vec<f64>,
    /// Roughing stepover angle (rad) per roughing layer.
    pub roughing_dphi: Vec<f64>,
    /// Finishing stepover (rad).
    pub finishing_dphi: f64,
    /// Deepest penetration of the cutter below the nominal surface over every sample (mm;
    /// <= 0 means none).
    pub max_gouge: f64,
    /// Largest material left above nominal after the path, over reachable cells (mm).
    pub max_remaining: f64,
    /// Cells within reach left above the coverage tolerance.
    pub uncovered_cells: usize,
    /// Remaining stock height above nominal per cell after the path (mm), grid order.
    pub remaining: Vec<f64>,
    /// Stock top radius per cell at the start of each layer (mm), for collision checks.
    pub layer_stock_top: Vec<Vec<f64>>,
    /// Safe radius of the links (mm).
    pub safe_radius: f64,
}

/// Stage angle presenting the part-frame direction at angle `phi` at the working azimuth.
pub fn stage_angle_for(phi: f64, params: &PathParams) -> f64 {
    let d = params.t_stage_part0.fixed_view::<3, 3>(0, 0) * Vector3::new(0.0, phi.cos(), phi.sin());
    wrap_pi(params.work_azimuth - d.z.atan2(d.y))
}

fn point_at(phi: f64, x: f64, rho: f64) -> [f64; 3] {
    [x, rho * phi.cos(), rho * phi.sin()]
}

/// Sweep state shared by generation and checks.
struct Sweep<'a> {
    hf: &'a HeightField,
    cutter: Cutter,
    top: Vec<f64>,
    max_gouge: f64,
}

impl<'a> Sweep<'a> {
    /// Remove material along a straight tool move (tip at constant phi, x and radius linear),
    /// sampled at half a cell so the envelope error stays below the grid's own resolution.
    fn cut_segment(&mut self, phi: f64, a: (f64, f64), b: (f64, f64)) {
        let g = self.hf.grid;
        let len = (b.0 - a.0).abs().max((b.1 - a.1).abs());
        let steps = ((len / (0.5 * g.dx)).ceil() as usize).max(1);
        let samples: Vec<(f64, f64)> = (0..=steps)
            .map(|k| {
                let t = k as f64 / steps as f64;
                (a.0 + t * (b.0 - a.0), a.1 + t * (b.1 - a.1))
            })
            .collect();
        let rc = self.cutter.radius;
        let cutter = self.cutter;
        let nom = &self.hf.nominal_radius;
        let half_angle = (rc / samples.iter().map(|s| s.1).fold(f64::INFINITY, f64::min).max(rc * 1.01)).asin();
        let periodic = g.periodic();
        let gouge = self
            .top
            .par_chunks_mut(g.n_x)
            .enumerate()
            .map(|(j, row)| {
                let mut dphi = g.phi(j) - phi;
                if periodic {
                    dphi = wrap_pi(dphi);
                }
                if dphi.abs() > half_angle {
                    return f64::NEG_INFINITY;
                }
                let mut worst = f64::NEG_INFINITY;
                for &(xt, rt) in &samples {
                    let i_lo = (((xt - rc - g.x0) / g.dx).floor().max(0.0)) as usize;
                    let i_hi = ((((xt + rc - g.x0) / g.dx).ceil()).max(0.0) as usize).min(g.n_x - 1);
                    for i in i_lo..=i_hi {
                        if let Some(rho) = cutter.rho_low(rt, dphi, g.x(i) - xt) {
                            let cell = &mut row[i];
                            if rho < *cell {
                                *cell = rho;
                            }
                            worst = worst.max(nom[j * g.n_x + i] - rho);
                        }
                    }
                }
                worst
            })
            .reduce(|| f64::NEG_INFINITY, f64::max);
        self.max_gouge = self.max_gouge.max(gouge);
    }
}

/// Smallest tip radius along a line at `(phi, x)` such that the cutter stays on or above
/// `target(cell)` for every cell of its footprint (drop-cutter on the grid).
fn drop_tip(hf: &HeightField, cutter: &Cutter, target: &[f64], phi: f64, x: f64) -> f64 {
    let g = hf.grid;
    let rc = cutter.radius;
    let mut tip = f64::NEG_INFINITY;
    // The line's own column, interpolated, so the tip never dips between grid rows.
    tip = tip.max(g.bilinear(target, phi, x));
    let r_ref = g.bilinear(target, phi, x).max(rc * 1.01);
    let half = (rc / r_ref).asin() * 1.05;
    let periodic = g.periodic();
    let j_lo = (((phi - half - g.phi0) / g.dphi).floor()).max(0.0) as usize;
    let j_hi = ((((phi + half - g.phi0) / g.dphi).ceil()).max(0.0) as usize).min(g.n_phi - 1);
    let i_lo = (((x - rc - g.x0) / g.dx).floor()).max(0.0) as usize;
    let i_hi = ((((x + rc - g.x0) / g.dx).ceil()).max(0.0) as usize).min(g.n_x - 1);
    let rows: Box<dyn Iterator<Item = usize>> = if periodic { Box::new(0..g.n_phi) } else { Box::new(j_lo..=j_hi) };
    for j in rows {
        let mut dphi = g.phi(j) - phi;
        if periodic {
            dphi = wrap_pi(dphi);
        }
        if dphi.abs() > half {
            continue;
        }
        for i in i_lo..=i_hi {
            if let Some(t) = cutter.min_tip_for(target[g.idx(j, i)], dphi, g.x(i) - x) {
                tip = tip.max(t);
            }
        }
    }
    tip
}

/// Largest angular stepover whose cusp between two finishing lines on radius `r` stays below
/// `cusp` (mm), by bisection on the exact envelope.
fn stepover_for_cusp(cutter: &Cutter, r: f64, cusp: f64, cap: f64) -> f64 {
    let rise = |dphi: f64| match cutter.rho_low(r, 0.5 * dphi, 0.0) {
        Some(rho) => rho - r,
        None => f64::INFINITY,
    };
    largest_within(rise, cap, cusp)
}

fn check_params(hf: &HeightField, cutter: &Cutter, p: &PathParams) -> Result<()> {
    hf.validate()?;
    let pos = |v: f64, name: &str, unit: &str| -> Result<()> {
        if v.is_finite() && v > 0.0 {
            Ok(())
        } else {
            Err(Error::input(format!("{name} = {v} {unit} must be finite and > 0")))
        }
    };
    pos(cutter.radius, "cutter radius", "mm")?;
    pos(cutter.length, "cutter length (flute length)", "mm")?;
    pos(p.layer_depth, "layer_depth (a_p)", "mm")?;
    pos(p.stepover, "stepover", "mm")?;
    pos(p.coverage_tol, "coverage_tol", "mm")?;
    pos(p.lead_radius, "lead_radius", "mm")?;
    pos(p.clearance, "clearance", "mm")?;
    if p.stepover > 2.0 * cutter.radius {
        return Err(Error::input(format!(
            "stepover = {} mm exceeds the cut width 2 x cutter radius = {} mm; lines would leave ribs",
            p.stepover,
            2.0 * cutter.radius
        )));
    }
    if !(p.finishing_allowance.is_finite() && p.finishing_allowance >= 0.0) {
        return Err(Error::input(format!(
            "finishing_allowance = {} mm must be finite and >= 0",
            p.finishing_allowance
        )));
    }
    if p.layer_depth > cutter.length {
        return Err(Error::input(format!(
            "layer_depth = {} mm exceeds the flute length {} mm; the shank would rub",
            p.layer_depth, cutter.length
        )));
    }
    if !(p.x_tip_range[0] < p.x_tip_range[1]) {
        return Err(Error::input(format!(
            "x_tip_range = {:?} mm must be an increasing interval",
            p.x_tip_range
        )));
    }
    crate::frames::validate_rigid(&p.t_stage_part0, "T_stage_part0")
}

/// Generate the layered path for the excess material in `hf` with `cutter`.
///
/// Errors: [`Error::Input`] for invalid fields or parameters; [`Error::Planning`] when there is no
/// excess material above the tolerance, or material lies outside the reachable axial range
/// (naming its x extent).
pub fn generate(hf: &HeightField, cutter: &Cutter, p: &PathParams) -> Result<ToolPath> {
    check_params(hf, cutter, p)?;
    let g = hf.grid;
    let rc = cutter.radius;
    let tol = p.coverage_tol;
    let nom = &hf.nominal_radius;
    let top0: Vec<f64> = nom.iter().zip(&hf.excess).map(|(r, h)| r + h).collect();
    let h_max = hf.excess.iter().cloned().fold(0.0, f64::max);
    if h_max <= tol {
        return Err(Error::Planning(format!(
            "no excess material above the coverage tolerance {tol} mm (largest height {h_max:.4} mm): nothing to cut"
        )));
    }
    // Reachability along x.
    let (xr0, xr1) = (p.x_tip_range[0] - rc, p.x_tip_range[1] + rc);
    let mut unreachable = (f64::INFINITY, f64::NEG_INFINITY, 0usize);
    for j in 0..g.n_phi {
        for i in 0..g.n_x {
            if hf.excess[g.idx(j, i)] > tol && (g.x(i) < xr0 || g.x(i) > xr1) {
                unreachable.0 = unreachable.0.min(g.x(i));
                unreachable.1 = unreachable.1.max(g.x(i));
                unreachable.2 += 1;
            }
        }
    }
    if unreachable.2 > 0 {
        return Err(Error::Planning(format!(
            "the cutter cannot reach the defect: {} cells of excess material lie at x = {:.2}..{:.2} mm (part frame), outside the reachable range x = {:.2}..{:.2} mm (tool tip range {:?} widened by the cutter radius {rc} mm; the chuck or the part's end is in the way)",
            unreachable.2, unreachable.0, unreachable.1, xr0, xr1, p.x_tip_range
        )));
    }
    let safe_radius = top0.iter().cloned().fold(0.0, f64::max) + p.clearance + p.lead_radius;
    let mut sweep = Sweep { hf, cutter: *cutter, top: top0, max_gouge: f64::NEG_INFINITY };

    // Layers.
    let n_rough = (((h_max - p.finishing_allowance).max(0.0)) / p.layer_depth).ceil() as usize;
    let delta = if n_rough > 0 { (h_max - p.finishing_allowance) / n_rough as f64 } else { 0.0 };
    let mut layer_heights: Vec<f64> = (1..=n_rough).map(|k| h_max - k as f64 * delta).collect();
    if let Some(last) = layer_heights.last_mut() {
        *last = p.finishing_allowance;
    }
    let mut passes: Vec<Pass> = Vec::new();
    let mut layer_stock_top = Vec::new();
    let mut roughing_dphi = Vec::new();
    let mean_nom = nom.iter().sum::<f64>() / nom.len() as f64;
    let finishing_dphi = stepover_for_cusp(cutter, mean_nom, 0.5 * tol, p.stepover / mean_nom);
    let n_layers = n_rough + 1;
    for layer in 0..n_layers {
        let finishing = layer == n_rough;
        let h_k = if finishing { 0.0 } else { layer_heights[layer] };
        layer_stock_top.push(sweep.top.clone());
        // Target surface the tip follows and the surface it must not cut below.
        let level: Vec<f64> = nom.iter().map(|r| r + h_k).collect();
        let guard: Vec<f64> = if finishing {
            nom.clone()
        } else {
            nom.iter().map(|r| r + p.finishing_allowance).collect()
        };
        // Cells with stock above this layer's target.
        let thresh = 0.5 * tol;
        let mut rows_with: Vec<bool> = vec![false; g.n_phi];
        for (j, flag) in rows_with.iter_mut().enumerate() {
            *flag = (0..g.n_x).any(|i| sweep.top[g.idx(j, i)] - level[g.idx(j, i)] > thresh);
        }
        let Some(j_first) = rows_with.iter().position(|&b| b) else { continue };
        let j_last = rows_with.iter().rposition(|&b| b).unwrap_or(j_first);
        let (phi_lo, phi_hi) = (g.phi(j_first), g.phi(j_last));
        let r_tip = mean_nom + h_k;
        let dphi_line = if finishing { finishing_dphi } else { p.stepover / r_tip };
        if !finishing {
            roughing_dphi.push(dphi_line);
        }
        let n_lines = (((phi_hi - phi_lo) / dphi_line).ceil() as usize) + 1;
        let spacing = if n_lines > 1 { (phi_hi - phi_lo) / (n_lines - 1) as f64 } else { 0.0 };
        let line_phis: Vec<f64> = (0..n_lines).map(|l| phi_lo + l as f64 * spacing).collect();
        // Cutting order: the line holding the stock point furthest from the robot first.
        let half_sw = (rc / r_tip.max(rc * 1.01)).asin();
        let mut extents: Vec<Option<(f64, f64)>> = Vec::with_capacity(n_lines);
        for &phl in &line_phis {
            let mut ext: Option<(f64, f64)> = None;
            for j in 0..g.n_phi {
                let d = if g.periodic() { wrap_pi(g.phi(j) - phl) } else { g.phi(j) - phl };
                if d.abs() > half_sw + g.dphi {
                    continue;
                }
                for i in 0..g.n_x {
                    if sweep.top[g.idx(j, i)] - level[g.idx(j, i)] > thresh {
                        let x = g.x(i);
                        ext = Some(match ext {
                            None => (x, x),
                            Some((a, b)) => (a.min(x), b.max(x)),
                        });
                    }
                }
            }
            extents.push(ext);
        }
        let far = |phl: f64, x: f64, rho: f64| -> f64 {
            match p.robot_base_stage {
                None => x,
                Some(base) => {
                    let th = stage_angle_for(phl, p);
                    let pp = point_at(phl, x, rho);
                    let ps = p.t_stage_part0 * nalgebra::Vector4::new(pp[0], pp[1], pp[2], 1.0);
                    let (s, c) = th.sin_cos();
                    let q = [ps.x, c * ps.y - s * ps.z, s * ps.y + c * ps.z];
                    ((q[0] - base[0]).powi(2) + (q[1] - base[1]).powi(2) + (q[2] - base[2]).powi(2)).sqrt()
                }
            }
        };
        let mut best = (f64::NEG_INFINITY, 0usize, true);
        for (l, ext) in extents.iter().enumerate() {
            if let Some((a, b)) = ext {
                for (x, start_hi) in [(*a, false), (*b, true)] {
                    let d = far(line_phis[l], x, r_tip);
                    if d > best.0 {
                        best = (d, l, start_hi);
                    }
                }
            }
        }
        let first = best.1;
        let mut order: Vec<usize> = (first..n_lines).collect();
        order.extend((0..first).rev());
        let mut forward = !best.2; // start at the far end: from high x going down if start_hi
        let mut line_no = 0;
        for &l in &order {
            let Some((xa, xb)) = extents[l] else { continue };
            let phl = line_phis[l];
            let margin = rc + g.dx;
            let (mut x_s, mut x_e) = ((xa - margin).max(p.x_tip_range[0]), (xb + margin).min(p.x_tip_range[1]));
            if !forward {
                std::mem::swap(&mut x_s, &mut x_e);
            }
            let n_s = (((x_e - x_s).abs() / g.dx).ceil() as usize).max(1);
            let mut cut: Vec<(f64, f64)> = (0..=n_s)
                .map(|k| {
                    let x = x_s + (x_e - x_s) * k as f64 / n_s as f64;
                    let lv = g.bilinear(&level, phl, x);
                    let tip = drop_tip(hf, cutter, &guard, phl, x);
                    (x, if finishing { tip } else { lv.max(tip) })
                })
                .collect();
            simplify(&mut cut, 1e-4);
            let dir = if x_e >= x_s { 1.0 } else { -1.0 };
            let lr = p.lead_radius;
            let mut pts: Vec<[f64; 3]> = Vec::new();
            let mut kinds: Vec<MoveKind> = Vec::new();
            // Lead-in: quarter arc from (x_s - dir lr, r0 + lr) tangent into the cut direction.
            let (x0, r0) = cut[0];
            let n_arc = 12;
            for k in 0..=n_arc {
                let a = std::f64::consts::FRAC_PI_2 * k as f64 / n_arc as f64;
                let x = x0 - dir * lr * a.cos();
                let r = r0 + lr * (1.0 - a.sin());
                pts.push(point_at(phl, x, r));
                kinds.push(MoveKind::LeadIn);
            }
            for &(x, r) in &cut[1..] {
                pts.push(point_at(phl, x, r));
                kinds.push(MoveKind::Cut);
            }
            let (x1, r1) = *cut.last().unwrap_or(&cut[0]);
            for k in 1..=n_arc {
                let a = std::f64::consts::FRAC_PI_2 * k as f64 / n_arc as f64;
                let x = x1 + dir * lr * a.sin();
                let r = r1 + lr * (1.0 - a.cos());
                pts.push(point_at(phl, x, r));
                kinds.push(MoveKind::LeadOut);
            }
            // Remove material: lead arcs are in air above the start/end (outside the stock by
            // construction) but are swept too, so the checks cover every move.
            for w in pts.windows(2) {
                let (ra, rb) = ((w[0][1].powi(2) + w[0][2].powi(2)).sqrt(), (w[1][1].powi(2) + w[1][2].powi(2)).sqrt());
                sweep.cut_segment(phl, (w[0][0], ra), (w[1][0], rb));
            }
            passes.push(Pass {
                layer,
                finishing,
                line: line_no,
                phi: phl,
                theta: stage_angle_for(phl, p),
                points: pts,
                kinds,
                axis: [0.0, -phl.cos(), -phl.sin()],
            });
            line_no += 1;
            forward = !forward;
        }
    }
    if passes.is_empty() {
        return Err(Error::Planning("no pass could be generated for the excess material".into()));
    }
    // Coverage over reachable cells.
    let mut max_remaining: f64 = 0.0;
    let mut uncovered = 0usize;
    let remaining: Vec<f64> = sweep.top.iter().zip(nom).map(|(t, r)| (t - r).max(0.0)).collect();
    for j in 0..g.n_phi {
        for i in 0..g.n_x {
            let x = g.x(i);
            if x < xr0 || x > xr1 {
                continue;
            }
            let rem = remaining[g.idx(j, i)];
            max_remaining = max_remaining.max(rem);
            if rem > tol {
                uncovered += 1;
            }
        }
    }
    let links = make_links(&passes, safe_radius, p);
    Ok(ToolPath {
        passes,
        links,
        layer_heights,
        roughing_dphi,
        finishing_dphi,
        max_gouge: sweep.max_gouge,
        max_remaining,
        uncovered_cells: uncovered,
        remaining,
        layer_stock_top,
        safe_radius,
    })
}

/// Drop interior points of an (x, r) profile that lie within `eps` of the chord of their
/// neighbours (the cut is exact in between, so fewer segments lose nothing).
fn simplify(cut: &mut Vec<(f64, f64)>, eps: f64) {
    if cut.len() <= 2 {
        return;
    }
    let mut out = vec![cut[0]];
    let mut anchor = 0usize;
    for k in 1..cut.len() - 1 {
        let (a, c) = (cut[anchor], cut[k + 1]);
        let ok = (anchor + 1..=k).all(|m| {
            let t = (cut[m].0 - a.0) / (c.0 - a.0);
            (a.1 + t * (c.1 - a.1) - cut[m].1).abs() <= eps
        });
        if !ok {
            out.push(cut[k]);
            anchor = k;
        }
    }
    out.push(cut[cut.len() - 1]);
    *cut = out;
}

fn make_links(passes: &[Pass], safe: f64, p: &PathParams) -> Vec<Link> {
    let rad = |q: &[f64; 3]| (q[1] * q[1] + q[2] * q[2]).sqrt();
    let mut links = Vec::with_capacity(passes.len() + 1);
    // Approach: from the safe radius straight down to the first lead-in start.
    let f = &passes[0];
    let s0 = f.points[0];
    links.push(Link {
        from_pass: usize::MAX,
        to_pass: 0,
        points: vec![point_at(f.phi, s0[0], safe), s0],
        theta: vec![f.theta; 2],
        phi: vec![f.phi; 2],
    });
    for k in 0..passes.len().saturating_sub(1) {
        let (a, b) = (&passes[k], &passes[k + 1]);
        let (ea, sb) = (*a.points.last().unwrap_or(&a.points[0]), b.points[0]);
        let mut pts = vec![ea];
        let mut th = vec![a.theta];
        let mut ph = vec![a.phi];
        let r_up = safe.max(rad(&ea));
        pts.push(point_at(a.phi, ea[0], r_up));
        th.push(a.theta);
        ph.push(a.phi);
        // Index and traverse at the safe radius: sample so consecutive points are <= 2 mm apart.
        let dth = wrap_pi(b.theta - a.theta);
        let dphi = -dth; // a stage rotation by +dtheta moves the fixed tool by -dtheta over the part
        let span = (dphi.abs() * r_up).max((sb[0] - ea[0]).abs());
        let n = ((span / 2.0).ceil() as usize).max(1);
        for m in 1..=n {
            let t = m as f64 / n as f64;
            let phm = a.phi + t * dphi;
            pts.push(point_at(phm, ea[0] + t * (sb[0] - ea[0]), r_up));
            th.push(a.theta + t * dth);
            ph.push(phm);
        }
        pts.push(sb);
        th.push(b.theta);
        ph.push(b.phi);
        links.push(Link { from_pass: k, to_pass: k + 1, points: pts, theta: th, phi: ph });
    }
    let l = &passes[passes.len() - 1];
    let e = *l.points.last().unwrap_or(&l.points[0]);
    links.push(Link {
        from_pass: passes.len() - 1,
        to_pass: usize::MAX,
        points: vec![e, point_at(l.phi, e[0], safe.max(rad(&e)))],
        theta: vec![l.theta; 2],
        phi: vec![l.phi; 2],
    });
    let _ = p;
    links
}

/// Nominal radius of a turned CAD mesh (part frame) at every cell of `grid`: a ray from radius
/// `r_max` straight toward the axis, first surface hit. Errors name the first cell whose ray
/// misses the mesh (the grid extends beyond the part).
pub fn nominal_radius_grid(mesh: &crate::mesh::Mesh, grid: &CylGrid, r_max: f64) -> Result<Vec<f64>> {
    use parry3d_f64::query::{Ray, RayCast};
    grid.validate()?;
    if !(r_max.is_finite() && r_max > 0.0) {
        return Err(Error::input(format!("nominal_radius_grid: r_max = {r_max} mm must be > 0")));
    }
    let out: Vec<Option<f64>> = (0..grid.len())
        .into_par_iter()
        .map(|k| {
            let (j, i) = (k / grid.n_x, k % grid.n_x);
            let (phi, x) = (grid.phi(j), grid.x(i));
            let (s, c) = phi.sin_cos();
            let ray = Ray::new(nalgebra::Point3::new(x, r_max * c, r_max * s), Vector3::new(0.0, -c, -s));
            mesh.trimesh.cast_local_ray(&ray, r_max, false).map(|t| r_max - t)
        })
        .collect();
    out.iter()
        .enumerate()
        .map(|(k, v)| {
            v.ok_or_else(|| {
                Error::Geometry(format!(
                    "nominal_radius_grid: the radial ray at phi = {:.4} rad, x = {:.3} mm misses the CAD mesh; the defect grid extends beyond the part",
                    grid.phi(k / grid.n_x),
                    grid.x(k % grid.n_x)
                ))
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grid::CutterKind;

    /// Gaussian blob of height `h0` and sigma `sig` (mm) on a cylinder of radius `r`.
    fn blob(r: f64, h0: f64, sig: f64) -> HeightField {
        let dx = 0.4;
        let n_x = 151;
        let dphi = dx / r;
        let n_phi = 151;
        let grid = CylGrid { phi0: std::f64::consts::FRAC_PI_2 - 75.0 * dphi, dphi, n_phi, x0: 60.0 - 75.0 * dx, dx, n_x };
        let mut excess = vec![0.0; grid.len()];
        for j in 0..n_phi {
            for i in 0..n_x {
                let (u, v) = ((grid.phi(j) - std::f64::consts::FRAC_PI_2) * r, grid.x(i) - 60.0);
                let h = h0 * (-(u * u + v * v) / (2.0 * sig * sig)).exp();
                excess[grid.idx(j, i)] = if h > 0.01 { h } else { 0.0 };
            }
        }
        HeightField { grid, nominal_radius: vec![r; grid.len()], excess }
    }

    fn flat() -> Cutter {
        Cutter { kind: CutterKind::Flat, radius: 6.35, length: 20.0 }
    }

    #[test]
    fn envelope_and_drop_cutter_are_inverse() {
        for cutter in [flat(), Cutter { kind: CutterKind::Ball, ..flat() }] {
            for &(dphi, dx) in &[(0.0, 0.0), (0.1, 2.0), (-0.15, -3.0), (0.05, 5.0)] {
                let target = 27.0;
                let tip = cutter.min_tip_for(target, dphi, dx).unwrap();
                let rho = cutter.rho_low(tip, dphi, dx).unwrap();
                assert!((rho - target).abs() < 1e-9, "{:?} {dphi} {dx}: {rho} vs {target}", cutter.kind);
            }
        }
    }

    #[test]
    fn blob_is_covered_without_gouging() {
        let hf = blob(25.0, 12.0, 6.0);
        for cutter in [flat(), Cutter { kind: CutterKind::Ball, ..flat() }] {
            let tp = generate(&hf, &cutter, &PathParams::default()).unwrap();
            // 12 mm - 0.5 allowance in layers of <= 5 mm: 3 roughing layers + finishing.
            assert_eq!(tp.layer_heights.len(), 3);
            assert!(tp.layer_heights.windows(2).all(|w| w[0] - w[1] <= 5.0 + 1e-9));
            assert!(tp.max_gouge <= 1e-3, "{:?}: gouge {}", cutter.kind, tp.max_gouge);
            assert!(tp.max_remaining <= 0.05, "{:?}: remaining {}", cutter.kind, tp.max_remaining);
            assert_eq!(tp.uncovered_cells, 0);
            // The tool tip never goes below nominal (exact: the tip itself is a cutter point).
            for pass in &tp.passes {
                for q in &pass.points {
                    let rho = (q[1] * q[1] + q[2] * q[2]).sqrt();
                    assert!(rho >= 25.0 - 1e-6, "tip below nominal: {rho}");
                }
            }
            let fin = tp.passes.iter().filter(|p| p.finishing).count();
            assert!(fin >= 3, "finishing lines {fin}");
        }
    }

    #[test]
    fn first_line_starts_at_the_point_furthest_from_the_robot() {
        let hf = blob(25.0, 4.0, 5.0);
        // Robot base far toward -x, above the work azimuth: furthest stock is at high x.
        let p = PathParams { robot_base_stage: Some([-500.0, 0.0, 400.0]), ..PathParams::default() };
        let tp = generate(&hf, &flat(), &p).unwrap();
        let first = &tp.passes[0];
        assert!(first.points[0][0] > first.points[first.points.len() - 1][0], "first pass must run toward -x");
        let p2 = PathParams { robot_base_stage: Some([800.0, 0.0, 400.0]), ..PathParams::default() };
        let tp2 = generate(&hf, &flat(), &p2).unwrap();
        let f2 = &tp2.passes[0];
        assert!(f2.points[0][0] < f2.points[f2.points.len() - 1][0]);
    }

    #[test]
    fn unreachable_and_empty_defects_are_refused() {
        let hf = blob(25.0, 4.0, 5.0);
        let p = PathParams { x_tip_range: [70.0, 200.0], ..PathParams::default() };
        let err = generate(&hf, &flat(), &p).unwrap_err();
        assert!(err.to_string().contains("cannot reach"), "{err}");
        let mut flat_hf = hf.clone();
        flat_hf.excess.iter_mut().for_each(|h| *h = 0.0);
        let err = generate(&flat_hf, &flat(), &PathParams::default()).unwrap_err();
        assert!(err.to_string().contains("nothing to cut"), "{err}");
        let p = PathParams { stepover: 20.0, ..PathParams::default() };
        assert!(generate(&hf, &flat(), &p).unwrap_err().to_string().contains("cut width"));
    }

    #[test]
    fn finishing_stepover_bounds_the_cusp() {
        let c = flat();
        let d = stepover_for_cusp(&c, 25.0, 0.025, 0.5);
        // Flat radial cutter on a cylinder: cusp = r (1 / cos(d / 2) - 1).
        assert!((25.0 * (1.0 / (0.5 * d).cos() - 1.0) - 0.025).abs() < 1e-6);
    }
}
