//! The centre posterior's stages (`crate::rim::centre_posterior` on lattices of candidate
//! centres, tangent-frame mm): the wide stage, the two fine stages and the radius evidence, each
//! with its fast path (a coarser lattice first, then a window of the same lattice about its
//! mode) and the full-lattice reference (`fast_paths = false`).

use crate::rim::{centre_posterior, CandidateGrid, RimModel, RimPosterior};

use super::super::HandEyeError;
use super::COARSE_LABELS_FAST;

/// Width of the rim's transition (mm) and mislabel probability of the label model.
const TAU_MM: f64 = 0.03;
const EPS: f64 = 0.01;

fn post(inside: &[[f64; 2]], outside: &[[f64; 2]], radius: f64, guess: [f64; 2], half: f64, step: f64) -> Result<RimPosterior, HandEyeError> {
    centre_posterior(inside, outside, &RimModel { radius, tau: TAU_MM, eps: EPS }, &CandidateGrid { guess, half, step })
        .map_err(|e| HandEyeError::CentrePosterior { message: e.to_string() })
}

/// `guess + unit * clip(round((mean - guess) / unit), -kmax, kmax)` per axis: the lattice point
/// nearest `mean`, kept `kmax` steps from `guess` at most.
fn snap(mean: [f64; 2], guess: [f64; 2], unit: f64, kmax: f64) -> [f64; 2] {
    let k = |i: usize| ((mean[i] - guess[i]) / unit).round_ties_even().clamp(-kmax, kmax);
    [guess[0] + unit * k(0), guess[1] + unit * k(1)]
}

fn dense(inside: &[[f64; 2]], outside: &[[f64; 2]], fast: bool) -> bool {
    fast && inside.len().min(outside.len()) >= COARSE_LABELS_FAST
}

/// Wide stage: mean and covariance over +-1.2 mm at 0.04 mm about `guess`. Fast (a dense
/// scan's hole: both kinds of labels at the fast budget): every third candidate first, then the
/// candidates within 0.36 mm of its mean.
pub(crate) fn wide(inside: &[[f64; 2]], outside: &[[f64; 2]], radius: f64, guess: [f64; 2], fast: bool) -> Result<RimPosterior, HandEyeError> {
    if !dense(inside, outside, fast) {
        return post(inside, outside, radius, guess, 1.2, 0.04);
    }
    let coarse = post(inside, outside, radius, guess, 1.2, 0.12)?;
    post(inside, outside, radius, snap(coarse.mean, guess, 0.04, 21.0), 0.36, 0.04)
}

/// A fine stage over +-`half` at `step` (mm) about `guess`. Fast: every third candidate first;
/// when that posterior's largest std is below a sixth of the window (0.6 `half`), only the
/// window's candidates (the mass left out is below 1e-8).
pub(crate) fn fine(inside: &[[f64; 2]], outside: &[[f64; 2]], radius: f64, guess: [f64; 2], half: f64, step: f64, fast: bool) -> Result<RimPosterior, HandEyeError> {
    if fast {
        let c = post(inside, outside, radius, guess, half, 3.0 * step)?;
        let w = (0.6 * half / step).round_ties_even();
        let [[a, b], [_, d]] = c.cov;
        let lmax = 0.5 * (a + d) + (0.25 * (a - d) * (a - d) + b * b).sqrt();
        if lmax.max(0.0).sqrt() <= w * step / 6.0 {
            let n_half = (half / step).round_ties_even();
            return post(inside, outside, radius, snap(c.mean, guess, step, n_half - w), w * step, step);
        }
    }
    post(inside, outside, radius, guess, half, step)
}

/// Log evidence of rim `radius` over +-1 mm at 0.1 mm about `guess`; fast (a dense scan's
/// hole): every third candidate first, then the candidates within 0.3 mm of its mean.
pub(crate) fn radius_evidence(inside: &[[f64; 2]], outside: &[[f64; 2]], radius: f64, guess: [f64; 2], fast: bool) -> Result<f64, HandEyeError> {
    if !dense(inside, outside, fast) {
        return Ok(post(inside, outside, radius, guess, 1.0, 0.1)?.log_evidence);
    }
    let coarse = post(inside, outside, radius, guess, 1.0, 0.3)?;
    Ok(post(inside, outside, radius, snap(coarse.mean, guess, 0.1, 7.0), 0.3, 0.1)?.log_evidence)
}
