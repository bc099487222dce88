//! Before generating: where the seam of a full-turn field goes, and how many passes the
//! generator will make (refused above `max_passes`).

use crate::grid::{CutterKind, HeightField};
use crate::error::Result;

use super::{PlanError, PlanParams};

/// The same field with its rows rolled (`phi0` moved by whole rows) so that, on a field covering
/// the full turn, the first/last row falls in the middle of the widest band of rows without
/// excess. The generator treats rows as a linear range of angles: excess straddling the seam
/// would read as two patches a whole turn apart (links the long way round). Other fields are
/// returned unchanged.
pub fn seam_outside_excess(hf: &HeightField) -> HeightField {
    let g = hf.grid;
    let n_phi = g.n_phi;
    let full_turn = (n_phi as f64 * g.dphi - std::f64::consts::TAU).abs() < 0.5 * g.dphi.abs();
    if !full_turn || hf.excess.len() != g.len() || n_phi == 0 {
        return hf.clone();
    }
    let rows: Vec<bool> = (0..n_phi).map(|j| (0..g.n_x).any(|i| hf.excess[g.idx(j, i)] > 0.0)).collect();
    let any = rows.iter().any(|&r| r);
    let all = rows.iter().all(|&r| r);
    if !any || all || !(rows[0] && rows[n_phi - 1]) {
        return hf.clone();
    }
    let (mut best_len, mut best_end, mut run) = (0usize, 0usize, 0usize);
    for k in 0..2 * n_phi {
        run = if !rows[k % n_phi] { run + 1 } else { 0 };
        if run > best_len {
            best_len = run;
            best_end = k;
        }
    }
    let start = (best_end as i64 - (best_len.min(n_phi) / 2) as i64).rem_euclid(n_phi as i64) as usize;
    let roll = |v: &[f64]| -> Vec<f64> { (0..v.len()).map(|k| v[(k + start * g.n_x) % v.len()]).collect() };
    HeightField {
        grid: crate::grid::CylGrid { phi0: g.phi0 + start as f64 * g.dphi, ..g },
        nominal_radius: roll(&hf.nominal_radius),
        excess: roll(&hf.excess),
    }
}

/// Angular spacing (rad) of the finishing lines on radius `r` (mm), as the generator picks it:
/// the largest spacing up to `stepover / r` whose cusp, the cutter's lowest point half way
/// between two lines (exact flat/ball envelope), rises at most half the coverage tolerance;
/// found by bisection.
pub fn finishing_dphi(p: &PlanParams, r: f64) -> f64 {
    let (rc, cusp) = (p.cutter_radius_mm, 0.5 * p.coverage_tol_mm);
    let rise = |dphi: f64| -> f64 {
        let a = 0.5 * dphi;
        match p.cutter_kind {
            CutterKind::Flat => {
                if r * a.tan() <= rc {
                    r / a.cos() - r
                } else {
                    f64::INFINITY
                }
            }
            CutterKind::Ball => {
                let c = r + rc;
                let disc = rc * rc - (c * a.sin()).powi(2);
                if disc >= 0.0 {
                    c * a.cos() - disc.sqrt() - r
                } else {
                    f64::INFINITY
                }
            }
        }
    };
    crate::numeric::largest_within(rise, p.stepover_mm / r, cusp)
}

/// Refuse, before generating anything, a path that would need more than `p.max_passes` passes.
/// Counts the generator's layers (`ceil((h_max - allowance) / layer_depth)` roughing layers and
/// the finishing one) and, per layer, its lines: the rows whose excess lies above the layer's
/// level, `stepover` apart at the tool tip, on the finishing layer the cusp-limited spacing
/// ([`finishing_dphi`]). Stops counting at the cap; returns the count.
pub fn check_pass_count(hf: &HeightField, h_max: f64, p: &PlanParams) -> Result<usize> {
    let g = hf.grid;
    let row_max: Vec<f64> =
        (0..g.n_phi).map(|j| (0..g.n_x).map(|i| hf.excess[g.idx(j, i)]).fold(f64::NEG_INFINITY, f64::max)).collect();
    let mean_nom = hf.nominal_radius.iter().sum::<f64>() / hf.nominal_radius.len() as f64;
    let depth = (h_max - p.finishing_allowance_mm).max(0.0);
    let n_rough = (depth / p.layer_depth_mm).ceil() as usize;
    let delta = if n_rough > 0 { depth / n_rough as f64 } else { 0.0 };
    let thresh = 0.5 * p.coverage_tol_mm;
    let mut total = 0usize;
    for k in 0..=n_rough {
        let level = if k == n_rough {
            0.0
        } else if k + 1 == n_rough {
            p.finishing_allowance_mm
        } else {
            h_max - (k + 1) as f64 * delta
        };
        let rows: Vec<usize> = (0..g.n_phi).filter(|&j| row_max[j] - level > thresh).collect();
        if let (Some(&first), Some(&last)) = (rows.first(), rows.last()) {
            let span = (last - first) as f64 * g.dphi;
            let dphi_line = if k == n_rough { finishing_dphi(p, mean_nom) } else { p.stepover_mm / (mean_nom + level) };
            total += (span / dphi_line).ceil() as usize + 1;
        }
        if total > p.max_passes {
            return Err(PlanError::TooManyPasses {
                max_passes: p.max_passes,
                n_roughing_layers: n_rough,
                layer_depth_mm: p.layer_depth_mm,
                max_excess_mm: h_max,
                finishing_allowance_mm: p.finishing_allowance_mm,
                stepover_mm: p.stepover_mm,
                passes_counted: total,
                layers_counted: k + 1,
            }
            .into());
        }
    }
    Ok(total)
}
