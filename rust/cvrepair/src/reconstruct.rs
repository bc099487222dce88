//! Reconstruction: a scan's laser profiles to a filtered point cloud in any frame of the chain,
//! with the noise and scale measured from the data (the Rust side of the Python
//! `cvrepair_rs.reconstruct.reconstruct`, same parameters and the same numbers).
//!
//! ## Steps
//! 1. **Noise** ([`scan_noise`]): the scan's depth noise, lateral jitter and pitch per station
//!    ([`crate::noise::estimate_noise`]), with the quantisation floor `q / sqrt(12)` applied only
//!    when the depths lie on the grid of the archive's `z_resolution_mm` ([`data_quantum`]).
//! 2. **Spike filter settings** ([`filter_settings`]): noise = measured depth noise x
//!    `spike_noise_margin` (1.25, a property of the filter's tests, see the Python
//!    `FilterParams` docs) unless given; model-error floor [`model_floor_mm`] of the measured
//!    pitch; abscissa stretch `max(1, 4 noise / pitch)`: when the depth noise is comparable to
//!    the point spacing the filter's total-least-squares fits would turn toward the noise, so it
//!    sees the column index scaled to `pitch * stretch` instead of x ([`column_abscissa`]) and
//!    `spike_min_radius_mm * stretch^2` (its curvature bound in those coordinates).
//! 3. **Spike / mixed-pixel mask** ([`crate::filters::spike_mask`]) and the **frame chain**
//!    ([`crate::frames::laser_to_frame`]):
//!    `p_P = inv(T_stage_part0) Rx(-theta) inv(T_table_stage) T_table_laser[station] (x, 0, z)`.
//! 4. Optional statistical outliers, voxel grid and k-NN PCA normals (oriented toward the
//!    scanner: a point 1 m along +z_L of each profile).
//!
//! Lengths mm, angles rad, transforms `T_a_b` 4x4 `f64`.

use nalgebra::Matrix4;

use crate::error::{Error, Result};
use crate::filters::{self, SpikeParams, Viewpoints};
use crate::frames::{laser_to_frame, Frame, FrameChain, ProfileGrid};
use crate::noise;
use crate::numeric::median_in_place;
use crate::rigid::general;

/// Residual factor of a C1 curvature jump for the spike filter's two-sided parabola, in units of
/// `pitch^2 / min_radius` (Python `CURVATURE_JUMP_RESIDUAL`).
pub const CURVATURE_JUMP_RESIDUAL: f64 = 2.0 / 3.0;
/// Smallest model-error floor, mm: scanner artefacts at rims and corners (Python `FLOOR_MIN_MM`).
pub const FLOOR_MIN_MM: f64 = 0.03;
/// The spike filter's 4 + 4 window spans at least this many depth-noise sigmas along its abscissa.
pub const STRETCH_NOISE_SPANS: f64 = 4.0;
/// Depths within this fraction of a step count as quantised on the stated grid.
const GRID_TOL: f64 = 0.1;
/// Depths sampled for the quantisation check.
const GRID_SAMPLE: usize = 20_000;

/// How the noise was measured (the text of the Python `NoiseEstimate.method`).
pub const NOISE_METHOD: &str = "fourth differences along profiles (5 consecutive valid points, /sqrt(70)); MAD, exclusion of windows touching a |r| > 5 MAD window, 3-sigma trimmed variance; per station";

/// Artefact filters of [`reconstruct`] (lengths mm); defaults equal the Python `FilterParams`
/// (TOML section `[reconstruct]`). `None` for a data-dependent value means measured.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FilterParams {
    /// Remove spikes and mixed pixels along each profile.
    pub spikes: bool,
    /// Valid neighbours fitted on each side.
    pub spike_window: usize,
    /// Depth noise std, mm; None = measured from the scan.
    pub spike_noise_mm: Option<f64>,
    /// A measured noise is multiplied by this before the filter uses it.
    pub spike_noise_margin: f64,
    /// Isolated-spike support threshold, standard errors.
    pub spike_k_sigma: f64,
    /// Mixed-pixel threshold, standard errors.
    pub spike_k_mixed: f64,
    /// Smallest support threshold (model error), mm; None = [`model_floor_mm`] of the pitch.
    pub spike_floor_mm: Option<f64>,
    /// Smallest radius of curvature of real surfaces in a profile, mm (0 = no bound).
    pub spike_min_radius_mm: f64,
    /// Neighbours searched within this many columns.
    pub spike_max_index_span: usize,
    /// Statistical outlier removal on the 3-D cloud.
    pub outliers: bool,
    /// Neighbours of the outlier test.
    pub outlier_k: usize,
    /// Outlier threshold in standard deviations of the mean neighbour distance.
    pub outlier_std_ratio: f64,
    /// Voxel-grid edge, mm; None = off.
    pub voxel_mm: Option<f64>,
    /// Estimate normals (k-NN PCA, oriented toward the scanner).
    pub normals: bool,
    /// Neighbours of the normal fit.
    pub normal_k: usize,
}

impl Default for FilterParams {
    fn default() -> Self {
        FilterParams {
            spikes: true,
            spike_window: 10,
            spike_noise_mm: None,
            spike_noise_margin: 1.25,
            spike_k_sigma: 4.5,
            spike_k_mixed: 2.5,
            spike_floor_mm: None,
            spike_min_radius_mm: 10.0,
            spike_max_index_span: 16,
            outliers: false,
            outlier_k: 16,
            outlier_std_ratio: 3.0,
            voxel_mm: None,
            normals: false,
            normal_k: 16,
        }
    }
}

/// A scan's noise figures (mm, laser frame), with the keys of the Python
/// `NoiseEstimate.to_dict()` (written under `thresholds.scan_noise` of `defects.json`).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct ScanNoiseRecord {
    /// Single-point depth scatter incl. quantisation.
    pub depth_noise_mm: f64,
    /// Scatter of x about a smooth spacing.
    pub lateral_jitter_mm: f64,
    /// Per station; None where too few windows.
    pub depth_noise_per_station_mm: Vec<Option<f64>>,
    /// Per station; None where too few windows.
    pub lateral_jitter_per_station_mm: Vec<Option<f64>>,
    /// Windows the depth estimate used.
    pub n_used: usize,
    /// How it was measured.
    pub method: String,
    /// The depth scatter as measured (no quantisation floor).
    pub depth_measured_mm: f64,
    /// Median spacing of adjacent valid points.
    pub pitch_mm: f64,
    /// Per station.
    pub pitch_per_station_mm: Vec<Option<f64>>,
    /// The quantisation step applied (0 = none).
    pub quantisation_mm: f64,
    /// Share of windows excluded as steps, edges, mixed pixels or spikes.
    pub excluded_fraction: f64,
    /// Windows used per station.
    pub n_used_per_station: Vec<usize>,
}

/// A borrowed scan: (M, P) row-major profiles and per-profile angle and station.
#[derive(Debug, Clone, Copy)]
pub struct Profiles<'a> {
    /// x_L, mm, NaN = invalid.
    pub x: &'a [f32],
    /// z_L, mm, NaN = invalid.
    pub z: &'a [f32],
    /// M.
    pub profiles: usize,
    /// P.
    pub points_per_profile: usize,
    /// Stage angle per profile, rad.
    pub theta: &'a [f64],
    /// Station per profile, `0..stations`.
    pub station: &'a [i32],
    /// K.
    pub stations: usize,
    /// The archive's `z_resolution_mm` (quantisation step it states).
    pub z_resolution_mm: f64,
}

/// `stated_mm` if the valid depths lie on its grid (median offset below a tenth of a step, on an
/// evenly strided sample), else 0: the stated step is not the data's quantisation.
pub fn data_quantum(z: &[f32], stated_mm: f64) -> f64 {
    if !(stated_mm.is_finite() && stated_mm > 0.0) {
        return 0.0;
    }
    let stride = (z.len() / (4 * GRID_SAMPLE)).max(1);
    let mut off: Vec<f64> = z
        .iter()
        .step_by(stride)
        .map(|&v| f64::from(v))
        .filter(|v| v.is_finite())
        .take(GRID_SAMPLE)
        .map(|v| {
            let u = v / stated_mm;
            (u - u.round_ties_even()).abs()
        })
        .collect();
    if off.is_empty() {
        return 0.0;
    }
    if median_in_place(&mut off) < GRID_TOL {
        stated_mm
    } else {
        0.0
    }
}

/// Measure the scan's noise (module docs, step 1). Errors name why it cannot be measured.
pub fn scan_noise(scan: &Profiles<'_>) -> Result<ScanNoiseRecord> {
    let q = data_quantum(scan.z, scan.z_resolution_mm);
    let group: Vec<u32> = scan
        .station
        .iter()
        .map(|&s| u32::try_from(s).map_err(|_| Error::input(format!("station {s} is negative; expected 0..{}", scan.stations))))
        .collect::<Result<_>>()?;
    let res = noise::estimate_noise(scan.x, scan.z, scan.profiles, scan.points_per_profile, &group, scan.stations, q)?;
    let s = res.scan;
    let col = |f: fn(&noise::NoiseEstimate) -> f64| res.per_group.iter().map(|e| e.as_ref().map(f)).collect::<Vec<_>>();
    let method = if q > 0.0 {
        format!("{NOISE_METHOD}; quantisation floor q/sqrt(12), q = {q} mm (data on that grid)")
    } else {
        format!("{NOISE_METHOD}; no quantisation floor (depths not on the stated z_resolution_mm grid)")
    };
    Ok(ScanNoiseRecord {
        depth_noise_mm: s.depth_noise_mm,
        lateral_jitter_mm: s.lateral_jitter_mm,
        depth_noise_per_station_mm: col(|e| e.depth_noise_mm),
        lateral_jitter_per_station_mm: col(|e| e.lateral_jitter_mm),
        n_used: s.n_depth,
        method,
        depth_measured_mm: s.depth_measured_mm,
        pitch_mm: s.pitch_mm,
        pitch_per_station_mm: col(|e| e.pitch_mm),
        quantisation_mm: q,
        excluded_fraction: s.excluded_fraction,
        n_used_per_station: res.per_group.iter().map(|e| e.as_ref().map_or(0, |e| e.n_depth)).collect(),
    })
}

/// The spike filter's model-error floor, mm: what a correct point may miss the local parabola
/// by where the curvature (below `1 / min_radius_mm`) jumps, `2/3 pitch^2 / min_radius`, at
/// least [`FLOOR_MIN_MM`]. `pitch_mm` is the measured point spacing along profiles.
pub fn model_floor_mm(pitch_mm: f64, min_radius_mm: f64) -> f64 {
    if !(min_radius_mm > 0.0 && pitch_mm.is_finite() && pitch_mm > 0.0) {
        return FLOOR_MIN_MM;
    }
    FLOOR_MIN_MM.max(CURVATURE_JUMP_RESIDUAL * pitch_mm * pitch_mm / min_radius_mm)
}

/// What the spike filter uses for one scan (module docs, step 2).
#[derive(Debug, Clone, PartialEq)]
pub struct FilterSettings {
    /// Depth noise the filter uses, mm.
    pub noise_mm: f64,
    /// Where it came from.
    pub source: String,
    /// Model-error floor, mm.
    pub floor_mm: f64,
    /// Abscissa stretch (1 = the filter sees x).
    pub stretch: f64,
}

/// The spike filter's noise, floor and stretch for a scan of measured `noise` (module docs).
pub fn filter_settings(filters: &FilterParams, noise: &ScanNoiseRecord) -> FilterSettings {
    let (value, source) = match filters.spike_noise_mm {
        Some(v) => (v, "given (spike_noise_mm)".to_string()),
        None => (
            noise.depth_noise_mm * filters.spike_noise_margin,
            format!(
                "measured from the scan ({} mm x margin {})",
                general(noise.depth_noise_mm, 4),
                filters.spike_noise_margin
            ),
        ),
    };
    let floor_mm = filters.spike_floor_mm.unwrap_or_else(|| model_floor_mm(noise.pitch_mm, filters.spike_min_radius_mm));
    let stretch = if noise.pitch_mm > 0.0 { (STRETCH_NOISE_SPANS * noise.depth_noise_mm / noise.pitch_mm).max(1.0) } else { 1.0 };
    FilterSettings { noise_mm: value.max(0.0), source, floor_mm, stretch }
}

/// (M, P) the spike filter's abscissa when the noise is comparable to the pitch: the column
/// index times `spacing_mm`, signed like x along the profile, NaN where the point is invalid.
/// The ray (column) does not move with depth noise, jitter or a spike; x does.
pub fn column_abscissa(x: &[f32], z: &[f32], profiles: usize, points_per_profile: usize, spacing_mm: f64) -> Vec<f32> {
    let p = points_per_profile;
    let stride = (profiles / 64).max(1);
    let mut steps: Vec<f64> = (0..profiles)
        .step_by(stride)
        .flat_map(|m| (0..p.saturating_sub(1)).map(move |i| (m, i)))
        .map(|(m, i)| f64::from(x[m * p + i + 1]) - f64::from(x[m * p + i]))
        .filter(|d| d.is_finite())
        .collect();
    let step = median_in_place(&mut steps);
    let sign = if step.is_finite() && step < 0.0 { -1.0 } else { 1.0 };
    let cols: Vec<f32> = (0..p).map(|i| ((i as f64 - (p as f64 - 1.0) / 2.0) * (sign * spacing_mm)) as f32).collect();
    x.iter()
        .zip(z)
        .enumerate()
        .map(|(k, (xv, zv))| if xv.is_finite() && zv.is_finite() { cols[k % p] } else { f32::NAN })
        .collect()
}

/// A reconstructed cloud with its provenance and what the spike filter used.
#[derive(Debug, Clone)]
pub struct Cloud {
    /// Points in the requested frame, mm.
    pub points: Vec<[f64; 3]>,
    /// Profile of each point.
    pub profile: Vec<i32>,
    /// Index of each point in its profile.
    pub index: Vec<i32>,
    /// Station of each point.
    pub station: Vec<i32>,
    /// Stage angle of each point's profile, rad.
    pub theta: Vec<f64>,
    /// Unit normals, when asked for.
    pub normals: Option<Vec<[f64; 3]>>,
    /// The spike filter's settings, when it ran.
    pub filter: Option<FilterSettings>,
}

/// Reconstruct `scan` into `frame` with the poses `T_table_laser` (one per station),
/// `T_table_stage` and `T_stage_part0` (module docs). `noise` is the scan's measured noise
/// (needed when the spike filter measures its settings: [`scan_noise`]).
#[allow(non_snake_case)]
pub fn reconstruct(
    scan: &Profiles<'_>,
    T_table_laser: &[Matrix4<f64>],
    T_table_stage: &Matrix4<f64>,
    T_stage_part0: &Matrix4<f64>,
    frame: Frame,
    filters: Option<&FilterParams>,
    noise: Option<&ScanNoiseRecord>,
) -> Result<Cloud> {
    if T_table_laser.len() != scan.stations {
        return Err(Error::input(format!(
            "T_table_laser: {} station pose(s) given, the archive has K = {} stations",
            T_table_laser.len(),
            scan.stations
        )));
    }
    let chain = FrameChain::new(T_table_laser.to_vec(), *T_table_stage, *T_stage_part0)?;
    let mut settings = None;
    let keep = match filters {
        Some(f) if f.spikes => {
            let measured;
            let noise = match noise {
                Some(n) => n,
                None => {
                    measured = scan_noise(scan)?;
                    &measured
                }
            };
            let used = filter_settings(f, noise);
            let st = used.stretch;
            let abscissa;
            let xs: &[f32] = if st == 1.0 {
                scan.x
            } else {
                abscissa = column_abscissa(scan.x, scan.z, scan.profiles, scan.points_per_profile, noise.pitch_mm * st);
                &abscissa
            };
            let params = SpikeParams {
                window: f.spike_window,
                noise_mm: used.noise_mm,
                k_sigma: f.spike_k_sigma,
                k_mixed: f.spike_k_mixed,
                floor_mm: used.floor_mm,
                min_radius_mm: f.spike_min_radius_mm * st * st,
                max_index_span: f.spike_max_index_span,
            };
            let keep = filters::spike_mask(xs, scan.z, scan.profiles, scan.points_per_profile, &params)?;
            settings = Some(used);
            Some(keep)
        }
        _ => None,
    };
    let grid = ProfileGrid::new(scan.x, scan.z, scan.profiles, scan.points_per_profile, scan.theta, scan.station)?;
    let grid = match &keep {
        Some(k) => grid.with_keep(k)?,
        None => grid,
    };
    let rec = laser_to_frame(&grid, &chain, frame)?;
    let theta = rec.profile.iter().map(|&m| scan.theta[m as usize]).collect();
    let mut cloud = Cloud {
        points: rec.points,
        profile: rec.profile,
        index: rec.index,
        station: rec.station,
        theta,
        normals: None,
        filter: settings,
    };
    let Some(f) = filters else { return Ok(cloud) };
    if cloud.points.is_empty() {
        return Ok(cloud);
    }
    if f.outliers && cloud.points.len() > f.outlier_k {
        let keep = filters::statistical_outliers(&cloud.points, f.outlier_k, f.outlier_std_ratio)?;
        let idx: Vec<usize> = (0..keep.len()).filter(|&i| keep[i]).collect();
        select(&mut cloud, &idx);
    }
    if let Some(v) = f.voxel_mm {
        let idx = filters::voxel_downsample(&cloud.points, v)?;
        select(&mut cloud, &idx);
    }
    if f.normals && cloud.points.len() >= f.normal_k {
        // a point 1 m along +z_L of each point's profile: only the direction matters
        let views: Vec<[f64; 3]> = cloud
            .profile
            .iter()
            .map(|&m| {
                let m = m as usize;
                let t = chain.to_frame_from_laser(frame, scan.station[m] as usize, scan.theta[m]);
                let v = t * nalgebra::Vector4::new(0.0, 0.0, 1000.0, 1.0);
                [v.x, v.y, v.z]
            })
            .collect();
        let (normals, _) = filters::estimate_normals(&cloud.points, f.normal_k, Viewpoints::PerPoint(&views))?;
        cloud.normals = Some(normals);
    }
    Ok(cloud)
}

fn select(cloud: &mut Cloud, idx: &[usize]) {
    cloud.points = idx.iter().map(|&i| cloud.points[i]).collect();
    cloud.profile = idx.iter().map(|&i| cloud.profile[i]).collect();
    cloud.index = idx.iter().map(|&i| cloud.index[i]).collect();
    cloud.station = idx.iter().map(|&i| cloud.station[i]).collect();
    cloud.theta = idx.iter().map(|&i| cloud.theta[i]).collect();
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantum_is_detected_only_on_its_grid() {
        let on: Vec<f32> = (0..5000).map(|i| (i % 37) as f32 * 0.2).collect();
        assert_eq!(data_quantum(&on, 0.2), 0.2);
        let off: Vec<f32> = (0..5000).map(|i| (i as f32 * 0.0137).sin() * 3.0).collect();
        assert_eq!(data_quantum(&off, 0.2), 0.0);
        assert_eq!(data_quantum(&on, 0.0), 0.0);
    }

    #[test]
    fn floor_and_stretch_follow_pitch_and_noise() {
        assert_eq!(model_floor_mm(0.05, 10.0), FLOOR_MIN_MM);
        assert!((model_floor_mm(1.0, 10.0) - 2.0 / 30.0).abs() < 1e-15);
        let mut n = ScanNoiseRecord {
            depth_noise_mm: 0.02,
            lateral_jitter_mm: 0.0,
            depth_noise_per_station_mm: vec![],
            lateral_jitter_per_station_mm: vec![],
            n_used: 0,
            method: String::new(),
            depth_measured_mm: 0.02,
            pitch_mm: 1.0,
            pitch_per_station_mm: vec![],
            quantisation_mm: 0.0,
            excluded_fraction: 0.0,
            n_used_per_station: vec![],
        };
        let s = filter_settings(&FilterParams::default(), &n);
        assert!((s.noise_mm - 0.025).abs() < 1e-15 && s.stretch == 1.0);
        assert_eq!(s.source, "measured from the scan (0.02 mm x margin 1.25)");
        n.pitch_mm = 0.04;
        n.depth_noise_mm = 0.2;
        assert!((filter_settings(&FilterParams::default(), &n).stretch - 20.0).abs() < 1e-12);
    }

    #[test]
    fn column_abscissa_follows_the_sign_of_x() {
        let x = [3.0f32, 2.0, 1.0, f32::NAN];
        let z = [0.0f32; 4];
        let a = column_abscissa(&x, &z, 1, 4, 0.5);
        assert_eq!(&a[..3], &[0.75, 0.25, -0.25]);
        assert!(a[3].is_nan());
    }
}
