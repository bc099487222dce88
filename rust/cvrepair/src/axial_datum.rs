//! Axial datum: where a scan lies along a turned part's axis, measured on a sloped feature of the
//! part's meridian (a chamfer, a groove's flank, a tapered shoulder).
//!
//! A cylinder is invariant along its axis, so a scan of a plain standard cannot say where along
//! the axis the scanner sits (calibration then holds that position with a prior). A flank of the
//! meridian `r = f(x)` with slope `s = df/dx` is not: a point measured at `(x_m, r_m)` in the part
//! frame, whose scanner is really `delta` further along +x than assumed, lies on the surface at
//! `x_m + delta`, so
//!
//! ```text
//! r_m = f(x_m + delta) + r_offset + noise,       d r_m / d delta = s
//! ```
//!
//! Every point on a flank measures `delta` with noise `sigma / |s|`: the flank turns depth, which
//! the scanner measures continuously, into axial position, so the result is not limited by the
//! point pitch along the line (an edge located as "the last valid point" is, to within a pitch).
//! `r_offset` is the calibrated radius minus the CAD's (a radius error would otherwise read as a
//! shift of `dr / s`).
//!
//! The estimate: a coarse search of `delta` over `+- search_mm` minimising a truncated quadratic
//! cost of every point near a flank against the whole meridian (points mapped beyond the
//! meridian's ends, where there is no surface, pay the full truncation, so the search cannot push
//! points off the part), then Gauss-Newton with Tukey weights on the points inside the flanks
//! (`edge_margin_mm` from each end: corner rounding, false features at the kinks and the
//! silhouette at a free end stay out). Its standard deviation is the robust sandwich
//! `sigma_hat * sqrt(sum (w s)^2) / sum w s^2` with `sigma_hat` the MAD scale of the flank
//! residuals; the caller adds what is common to all points (the calibration's radial errors
//! divided by the slope), which no number of points averages out.
//!
//! Units: mm; the points are in the part frame (x along the axis, r the distance from it).

use serde::{Deserialize, Serialize};

use crate::numeric::median_in_place;

/// Parameters of [`locate_axial_datum`] (mm, degrees where the name says so).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct AxialDatumParams {
    /// Flattest meridian segment used as a datum, deg against the axis: its noise on the shift
    /// grows as `1 / tan(angle)`.
    pub min_flank_deg: f64,
    /// Steepest, deg: steeper faces are walls a line scanner sees at grazing incidence or as
    /// mixed pixels.
    pub max_flank_deg: f64,
    /// Points closer than this to a flank's ends along the axis are not used, mm.
    pub edge_margin_mm: f64,
    /// Half-width of the search for the shift, mm (the axial uncertainty before the datum).
    pub search_mm: f64,
    /// Step of the coarse search, mm.
    pub search_step_mm: f64,
    /// Tukey's constant in units of the robust residual scale.
    pub tukey_c: f64,
    /// Gauss-Newton iterations at most.
    pub max_iter: usize,
    /// Fewest flank points for a result.
    pub min_points: usize,
    /// Fewest profiles contributing flank points.
    pub min_profiles: usize,
    /// Largest ratio of the flank residuals' robust scale to the scan's depth noise: a flank
    /// that does not fit its CAD to the noise is not the datum the CAD describes.
    pub max_residual_to_noise: f64,
}

impl Default for AxialDatumParams {
    fn default() -> Self {
        AxialDatumParams {
            min_flank_deg: 5.0,
            max_flank_deg: 60.0,
            edge_margin_mm: 0.3,
            search_mm: 5.0,
            search_step_mm: 0.02,
            tukey_c: 4.685,
            max_iter: 50,
            min_points: 30,
            min_profiles: 10,
            max_residual_to_noise: 2.0,
        }
    }
}

/// The outer meridian of a turned part: radius `r_mm[i]` at axial position `x_mm[i]` (part
/// frame, mm), `x_mm` strictly increasing, linear in between.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Meridian {
    /// Axial positions, mm, strictly increasing.
    pub x_mm: Vec<f64>,
    /// Outer radius at each position, mm.
    pub r_mm: Vec<f64>,
}

/// One sloped segment of a meridian usable as an axial datum (part frame, mm).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Flank {
    /// Start along the axis, mm.
    pub x0_mm: f64,
    /// End along the axis, mm.
    pub x1_mm: f64,
    /// Radius at the start, mm.
    pub r0_mm: f64,
    /// Radius at the end, mm.
    pub r1_mm: f64,
    /// Angle against the axis, deg (positive: the radius grows with x).
    pub angle_deg: f64,
    /// Points of the scan used on it.
    pub n_points: usize,
}

/// The located datum: the scan's shift along the axis and how well it is known.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AxialDatumFit {
    /// Add this to the scan's axial positions (and to its scanner's position along the axis) to
    /// put the flanks where the CAD has them, mm.
    pub shift_mm: f64,
    /// Standard deviation of `shift_mm` from the flank points' noise alone, mm.
    pub shift_std_mm: f64,
    /// The coarse search's best shift, mm.
    pub coarse_shift_mm: f64,
    /// Flank points used (weight > 0).
    pub n_points: usize,
    /// Profiles contributing flank points.
    pub n_profiles: usize,
    /// Robust (MAD) scale of the flank residuals, mm.
    pub residual_sigma_mm: f64,
    /// RMS of the inlier flank residuals, mm.
    pub residual_rms_mm: f64,
    /// Gauss-Newton iterations run.
    pub iterations: usize,
    /// Whether the last step was below 1e-7 mm.
    pub converged: bool,
    /// The flanks used, with their point counts.
    pub flanks: Vec<Flank>,
}

/// Why an axial datum could not be located.
#[derive(Debug, Clone, PartialEq, thiserror::Error, Serialize)]
#[serde(tag = "reason", rename_all = "snake_case")]
pub enum AxialDatumError {
    /// An argument is malformed.
    #[error("axial datum: {field} = {value}; expected {expected}")]
    InvalidInput {
        /// The argument.
        field: String,
        /// Its value (as text).
        value: String,
        /// What was expected.
        expected: String,
    },
    /// The meridian has no segment sloped between the limits: a plain cylinder has no datum.
    #[error("axial datum: the part's meridian has no segment sloped between {min_flank_deg} and {max_flank_deg} deg against the axis (a plain cylinder has no axial datum)")]
    NoFlank {
        /// Flattest angle accepted, deg.
        min_flank_deg: f64,
        /// Steepest angle accepted, deg.
        max_flank_deg: f64,
    },
    /// Too few points on the flanks (the datum is out of view or hidden).
    #[error("axial datum: {n_points} points on {n_profiles} profiles lie on the datum's flanks; need at least {min_points} points on {min_profiles} profiles (is the datum in the scanner's field of view?)")]
    TooFewPoints {
        /// Flank points found.
        n_points: usize,
        /// Profiles with flank points.
        n_profiles: usize,
        /// Fewest points accepted.
        min_points: usize,
        /// Fewest profiles accepted.
        min_profiles: usize,
    },
    /// The flank points do not fit the CAD's flank to the noise.
    #[error("axial datum: the flank points leave a robust residual scale of {residual_sigma_mm:.4} mm against the CAD's flank, but the scan's depth noise is {noise_mm:.4} mm (tolerance {tolerance_mm:.4} mm); the scanned feature is not the datum the CAD describes")]
    ResidualTooLarge {
        /// Robust scale of the flank residuals, mm.
        residual_sigma_mm: f64,
        /// The scan's depth noise, mm.
        noise_mm: f64,
        /// The tolerance, mm.
        tolerance_mm: f64,
    },
    /// The best shift lies at the edge of the search: the datum is farther off than searched.
    #[error("axial datum: the best shift {shift_mm:.3} mm lies at the edge of the search (+-{search_mm} mm); the scanner is farther off along the axis than searched, or the feature is not the CAD's")]
    AtSearchLimit {
        /// The shift found, mm.
        shift_mm: f64,
        /// The search half-width, mm.
        search_mm: f64,
    },
}

impl From<AxialDatumError> for crate::Error {
    fn from(e: AxialDatumError) -> Self {
        let category = match e {
            AxialDatumError::InvalidInput { .. } => crate::Category::Input,
            _ => crate::Category::Calibration,
        };
        crate::Error::Refused(crate::Refusal::from_stage(category, &e))
    }
}

fn invalid(field: &str, value: impl std::fmt::Display, expected: &str) -> AxialDatumError {
    AxialDatumError::InvalidInput { field: field.into(), value: value.to_string(), expected: expected.into() }
}

/// The outer meridian of a turned mesh from its vertices' axial positions `x` and radii `r`
/// (part frame, mm): the largest radius at each distinct axial position (positions closer than
/// `tol_mm` are one), with collinear interior points dropped (to `tol_mm` in radius).
pub fn meridian_from_vertices(x: &[f64], r: &[f64], tol_mm: f64) -> Result<Meridian, AxialDatumError> {
    if x.len() != r.len() {
        return Err(invalid("r", format!("{} values", r.len()), &format!("one per vertex ({})", x.len())));
    }
    if !(tol_mm.is_finite() && tol_mm > 0.0) {
        return Err(invalid("tol_mm", tol_mm, "a positive length in mm"));
    }
    let mut pts: Vec<(f64, f64)> = x.iter().zip(r).filter(|(a, b)| a.is_finite() && b.is_finite()).map(|(a, b)| (*a, *b)).collect();
    if pts.len() < 2 {
        return Err(invalid("x", format!("{} finite vertices", pts.len()), "at least 2"));
    }
    pts.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut env: Vec<(f64, f64)> = Vec::new();
    for (px, pr) in pts {
        match env.last_mut() {
            Some(last) if px - last.0 <= tol_mm => last.1 = last.1.max(pr),
            _ => env.push((px, pr)),
        }
    }
    if env.len() < 2 {
        return Err(invalid("x", "a single axial position", "a turned part with an extent along x"));
    }
    let mut keep: Vec<(f64, f64)> = vec![env[0]];
    for i in 1..env.len() - 1 {
        let a = *keep.last().unwrap();
        let (b, c) = (env[i], env[i + 1]);
        let on_line = a.1 + (c.1 - a.1) * (b.0 - a.0) / (c.0 - a.0);
        if (b.1 - on_line).abs() > tol_mm {
            keep.push(b);
        }
    }
    keep.push(*env.last().unwrap());
    Ok(Meridian { x_mm: keep.iter().map(|p| p.0).collect(), r_mm: keep.iter().map(|p| p.1).collect() })
}

/// The meridian's segments sloped between `min_flank_deg` and `max_flank_deg` against the axis.
pub fn datum_flanks(meridian: &Meridian, params: &AxialDatumParams) -> Vec<Flank> {
    let (x, r) = (&meridian.x_mm, &meridian.r_mm);
    (1..x.len())
        .filter_map(|i| {
            let dx = x[i] - x[i - 1];
            let angle = (r[i] - r[i - 1]).atan2(dx).to_degrees();
            let inside = dx > 2.0 * params.edge_margin_mm && angle.abs() >= params.min_flank_deg && angle.abs() <= params.max_flank_deg;
            inside.then(|| Flank { x0_mm: x[i - 1], x1_mm: x[i], r0_mm: r[i - 1], r1_mm: r[i], angle_deg: angle, n_points: 0 })
        })
        .collect()
}

/// The meridian's radius at `x` (mm), `None` beyond its ends (no surface there).
fn radius_at(m: &Meridian, x: f64) -> Option<f64> {
    let xs = &m.x_mm;
    if !(x >= xs[0] && x <= xs[xs.len() - 1]) {
        return None;
    }
    let i = xs.partition_point(|&v| v <= x).clamp(1, xs.len() - 1);
    let t = (x - xs[i - 1]) / (xs[i] - xs[i - 1]);
    Some(m.r_mm[i - 1] + t * (m.r_mm[i] - m.r_mm[i - 1]))
}

fn mad_scale(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    let med = median_in_place(v);
    let mut dev: Vec<f64> = v.iter().map(|a| (a - med).abs()).collect();
    1.4826 * median_in_place(&mut dev)
}

/// Locate the axial datum in scan points given in the part frame: `x_mm` along the axis,
/// `r_mm` the distance from it, `profile` the profile each point came from (mm; all three of
/// one length). `meridian`: the part's outer meridian (CAD); `radius_offset_mm`: calibrated
/// minus CAD radius of the cylinder the meridian's radii refer to; `noise_mm`: the scan's
/// depth noise (starts the robust scale and bounds the residual check). Returns the shift to add
/// to the scan's axial positions and its noise std, or why the datum cannot be located.
pub fn locate_axial_datum(
    x_mm: &[f64],
    r_mm: &[f64],
    profile: &[i64],
    meridian: &Meridian,
    radius_offset_mm: f64,
    noise_mm: f64,
    params: &AxialDatumParams,
) -> Result<AxialDatumFit, AxialDatumError> {
    let n = x_mm.len();
    if r_mm.len() != n || profile.len() != n {
        return Err(invalid("r_mm / profile", format!("{} / {} values", r_mm.len(), profile.len()), &format!("one per point ({n})")));
    }
    if meridian.x_mm.len() < 2 || meridian.x_mm.len() != meridian.r_mm.len() || meridian.x_mm.windows(2).any(|w| !(w[1] > w[0])) {
        return Err(invalid("meridian", format!("{} positions", meridian.x_mm.len()), "at least 2 strictly increasing positions with one radius each"));
    }
    for (name, v) in [("noise_mm", noise_mm), ("search_mm", params.search_mm), ("search_step_mm", params.search_step_mm), ("tukey_c", params.tukey_c)] {
        if !(v.is_finite() && v > 0.0) {
            return Err(invalid(name, v, "a positive finite number"));
        }
    }
    if !radius_offset_mm.is_finite() {
        return Err(invalid("radius_offset_mm", radius_offset_mm, "a finite length in mm"));
    }
    let mut flanks = datum_flanks(meridian, params);
    if flanks.is_empty() {
        return Err(AxialDatumError::NoFlank { min_flank_deg: params.min_flank_deg, max_flank_deg: params.max_flank_deg });
    }
    // Candidates: points that could lie on a flank for some shift in the search range.
    let reach = params.search_mm + params.edge_margin_mm;
    let cand: Vec<usize> = (0..n)
        .filter(|&i| {
            x_mm[i].is_finite() && r_mm[i].is_finite() && flanks.iter().any(|f| x_mm[i] >= f.x0_mm - reach && x_mm[i] <= f.x1_mm + reach)
        })
        .collect();
    let trunc = (3.0 * noise_mm).powi(2);
    let cost = |delta: f64| -> f64 {
        cand.iter()
            .map(|&i| match radius_at(meridian, x_mm[i] + delta) {
                Some(f) => (r_mm[i] - radius_offset_mm - f).powi(2).min(trunc),
                None => trunc,
            })
            .sum()
    };
    let steps = (params.search_mm / params.search_step_mm).ceil() as i64;
    let mut best = (f64::INFINITY, 0.0);
    for k in -steps..=steps {
        let d = k as f64 * params.search_step_mm;
        let c = cost(d);
        if c < best.0 {
            best = (c, d);
        }
    }
    let coarse = best.1;
    let on_flank = |xs: f64| flanks.iter().position(|f| xs >= f.x0_mm + params.edge_margin_mm && xs <= f.x1_mm - params.edge_margin_mm);
    let slope = |k: usize| (flanks[k].r1_mm - flanks[k].r0_mm) / (flanks[k].x1_mm - flanks[k].x0_mm);
    let mut delta = coarse;
    let mut sigma = noise_mm;
    let mut iterations = 0;
    let mut converged = false;
    let mut last: (Vec<usize>, Vec<f64>, Vec<f64>, Vec<f64>, Vec<usize>) = Default::default();
    for it in 0..params.max_iter.max(1) {
        iterations = it + 1;
        let (mut idx, mut res, mut s, mut kk) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for &i in &cand {
            if let Some(k) = on_flank(x_mm[i] + delta) {
                let f = radius_at(meridian, x_mm[i] + delta).unwrap_or(f64::NAN);
                idx.push(i);
                kk.push(k);
                res.push(r_mm[i] - radius_offset_mm - f);
                s.push(slope(k));
            }
        }
        if idx.is_empty() {
            break;
        }
        let mut tmp = res.clone();
        let mad = mad_scale(&mut tmp);
        sigma = if mad > 0.0 { mad } else { noise_mm };
        let c = params.tukey_c * sigma;
        let w: Vec<f64> = res.iter().map(|r| if r.abs() < c { (1.0 - (r / c).powi(2)).powi(2) } else { 0.0 }).collect();
        let (num, den) = (0..idx.len()).fold((0.0, 0.0), |(a, b), j| (a + w[j] * s[j] * res[j], b + w[j] * s[j] * s[j]));
        last = (idx, res, s, w, kk);
        if den <= 0.0 {
            break;
        }
        // r_m - f(x + delta) has derivative -s in delta: the Gauss-Newton step is num / den.
        let step = (num / den).clamp(-params.edge_margin_mm, params.edge_margin_mm);
        delta += step;
        if step.abs() < 1e-7 {
            converged = true;
            break;
        }
    }
    let (idx, res, s, w, kk) = last;
    let used: Vec<usize> = (0..idx.len()).filter(|&j| w[j] > 0.0).collect();
    let mut profiles: Vec<i64> = used.iter().map(|&j| profile[idx[j]]).collect();
    profiles.sort_unstable();
    profiles.dedup();
    if used.len() < params.min_points || profiles.len() < params.min_profiles {
        return Err(AxialDatumError::TooFewPoints {
            n_points: used.len(),
            n_profiles: profiles.len(),
            min_points: params.min_points,
            min_profiles: params.min_profiles,
        });
    }
    let tol = params.max_residual_to_noise * noise_mm;
    if !(sigma <= tol) {
        return Err(AxialDatumError::ResidualTooLarge { residual_sigma_mm: sigma, noise_mm, tolerance_mm: tol });
    }
    if delta.abs() > params.search_mm - params.search_step_mm {
        return Err(AxialDatumError::AtSearchLimit { shift_mm: delta, search_mm: params.search_mm });
    }
    let den: f64 = used.iter().map(|&j| w[j] * s[j] * s[j]).sum();
    let num2: f64 = used.iter().map(|&j| (w[j] * s[j]).powi(2)).sum();
    let std = sigma * num2.sqrt() / den;
    let rms = (used.iter().map(|&j| res[j] * res[j]).sum::<f64>() / used.len() as f64).sqrt();
    for &j in &used {
        flanks[kk[j]].n_points += 1;
    }
    Ok(AxialDatumFit {
        shift_mm: delta,
        shift_std_mm: std,
        coarse_shift_mm: coarse,
        n_points: used.len(),
        n_profiles: profiles.len(),
        residual_sigma_mm: sigma,
        residual_rms_mm: rms,
        iterations,
        converged,
        flanks,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn meridian_of_a_chamfered_cylinder() {
        // vertices of a turned mesh: end-face centres, both rims, the chamfer's start
        let x = [0.0, 0.0, 0.0, 97.0, 97.0, 100.0, 100.0, 100.0];
        let r = [0.0, 25.0, 25.0, 25.0, 25.0, 24.0, 24.0, 0.0];
        let m = meridian_from_vertices(&x, &r, 1e-4).unwrap();
        assert_eq!(m.x_mm, vec![0.0, 97.0, 100.0]);
        assert_eq!(m.r_mm, vec![25.0, 25.0, 24.0]);
        let f = datum_flanks(&m, &AxialDatumParams::default());
        assert_eq!(f.len(), 1);
        assert!((f[0].angle_deg + (1.0f64 / 3.0).atan().to_degrees()).abs() < 1e-12);
        assert_eq!(radius_at(&m, 98.5), Some(24.5));
        assert_eq!(radius_at(&m, 100.5), None);
    }

    #[test]
    fn a_plain_cylinder_has_no_datum() {
        let m = Meridian { x_mm: vec![0.0, 100.0], r_mm: vec![25.0, 25.0] };
        let e = locate_axial_datum(&[50.0], &[25.0], &[0], &m, 0.0, 0.01, &AxialDatumParams::default()).unwrap_err();
        assert!(matches!(e, AxialDatumError::NoFlank { .. }));
    }
}
