//! The one cylindrical grid of a turned part, its height field and the cutter shape.
//!
//! # Frame and coordinates
//! Part frame P (docs/conventions.md): +x_P is the part's turned axis. A point is
//! `(x, rho cos phi, rho sin phi)`: `phi` is the part's azimuth (rad), right-handed about +x_P
//! from +y_P toward +z_P; `x` is axial (mm); `rho` the radius (mm). `phi` is a part-fixed angle;
//! the stage angle `theta` (the encoder) is a different quantity and never stored here.
//!
//! # Grid
//! [`CylGrid`]: cell `(j, i)` is centred at `phi = phi0 + j dphi`, `x = x0 + i dx`, stored
//! row-major (angle first, `k = j n_x + i`). A grid whose rows span the full turn
//! (`n_phi dphi = 2 pi`) is periodic in `phi`. The identification map, the planner's height field,
//! the repair loop's fields and the dexel stock (material removal) all live on this grid.
//!
//! # Height field
//! [`HeightField`]: the excess material of a defect above the nominal (CAD) surface, per cell the
//! nominal radius `R_nom(phi, x)` and the height `h(phi, x) >= 0`; the stock reaches radius
//! `R_nom + h`.
//!
//! # Cutter
//! [`Cutter`]: a flat or ball end mill of radius `radius`, cutting length `length` above the tip,
//! axis +z_F (holder -> tip). [`Cutter::rho_low`] is its exact lower envelope over a column at
//! `(dphi, dx)` from a radial tool (drop-cutter on a cylinder, see [`crate::toolpath`]).

use crate::error::{ensure_finite, Error, Result};

use std::f64::consts::TAU;

/// A regular grid over the part's azimuth and axis: cell `(j, i)` is centred at
/// `phi0 + j dphi` (rad), `x0 + i dx` (mm), part frame P.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CylGrid {
    /// Azimuth of the first row (rad, about +x_P from +y_P).
    pub phi0: f64,
    /// Angular spacing (rad), > 0.
    pub dphi: f64,
    /// Number of angular rows.
    pub n_phi: usize,
    /// Axial position of the first column (mm, part frame).
    pub x0: f64,
    /// Axial spacing (mm), > 0.
    pub dx: f64,
    /// Number of axial columns.
    pub n_x: usize,
}

impl CylGrid {
    /// The periodic grid of `n_phi` rows over the full turn from `phi = 0` and `n_x` columns
    /// from `x_min` to `x_max` (mm, both ends included).
    pub fn full_turn(x_min: f64, x_max: f64, n_phi: usize, n_x: usize) -> Self {
        let dx = if n_x > 1 { (x_max - x_min) / (n_x - 1) as f64 } else { 1.0 };
        CylGrid { phi0: 0.0, dphi: TAU / n_phi.max(1) as f64, n_phi, x0: x_min, dx, n_x }
    }

    /// Flat index of cell `(j, i)` (row-major, angle first).
    #[inline]
    pub fn idx(&self, j: usize, i: usize) -> usize {
        j * self.n_x + i
    }
    /// Azimuth of row `j` (rad).
    #[inline]
    pub fn phi(&self, j: usize) -> f64 {
        self.phi0 + j as f64 * self.dphi
    }
    /// Axial position of column `i` (mm).
    #[inline]
    pub fn x(&self, i: usize) -> f64 {
        self.x0 + i as f64 * self.dx
    }
    /// Axial position of the last column (mm).
    pub fn x_max(&self) -> f64 {
        self.x(self.n_x.saturating_sub(1))
    }
    /// Number of cells.
    pub fn len(&self) -> usize {
        self.n_phi * self.n_x
    }
    /// True when the grid has no cells.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Whether the rows wrap around the full circle.
    pub fn periodic(&self) -> bool {
        (self.n_phi as f64 * self.dphi - TAU).abs() < 1e-9 * TAU
    }
    /// The same grid starting `shift` rows later (`phi0` moved by whole rows); the rows of a
    /// field on it are those of the original rotated by `shift`.
    pub fn rolled(&self, shift: usize) -> Self {
        CylGrid { phi0: self.phi0 + shift as f64 * self.dphi, ..*self }
    }

    /// The full-turn grid of `n_phi` rows whose cells start at `phi = 0` (centres at
    /// `(j + 1/2) 2 pi / n_phi`) and `n_x` columns of `dx` mm whose first cell starts at
    /// `x_start` (centres at `x_start + (i + 1/2) dx`): cells binned from their lower edges.
    pub fn full_turn_cells(n_phi: usize, x_start: f64, dx: f64, n_x: usize) -> Self {
        let dphi = TAU / n_phi.max(1) as f64;
        CylGrid { phi0: 0.5 * dphi, dphi, n_phi, x0: x_start + 0.5 * dx, dx, n_x }
    }

    /// Flat index of the cell whose extent (centre +- half a spacing) holds `(phi, x)` (rad, mm);
    /// values beyond the first or last row or column go to that row or column.
    #[inline]
    pub fn cell_containing(&self, phi: f64, x: f64) -> usize {
        let j = ((phi - (self.phi0 - 0.5 * self.dphi)) / self.dphi).floor().clamp(0.0, (self.n_phi - 1) as f64);
        let i = ((x - (self.x0 - 0.5 * self.dx)) / self.dx).floor().clamp(0.0, (self.n_x - 1) as f64);
        self.idx(j as usize, i as usize)
    }

    /// Check the grid: at least 2 x 2 cells, finite positive spacings, at most a full turn.
    pub fn validate(&self) -> Result<()> {
        if self.n_phi < 2 || self.n_x < 2 {
            return Err(Error::input(format!(
                "height field grid: expected at least 2 x 2 cells, got n_phi = {}, n_x = {}",
                self.n_phi, self.n_x
            )));
        }
        if !(self.dphi.is_finite() && self.dphi > 0.0 && self.dx.is_finite() && self.dx > 0.0) {
            return Err(Error::input(format!(
                "height field grid: dphi = {} rad and dx = {} mm must be finite and > 0",
                self.dphi, self.dx
            )));
        }
        if self.n_phi as f64 * self.dphi > TAU * (1.0 + 1e-9) {
            return Err(Error::input("height field grid: n_phi * dphi exceeds a full turn (2 pi)"));
        }
        ensure_finite(&[self.phi0, self.x0], "height field grid origin")
    }

    /// Bilinear value of the per-cell `values` at `(phi, x)`, clamped to the grid (rows are
    /// treated as a linear range of angles).
    pub fn bilinear(&self, values: &[f64], phi: f64, x: f64) -> f64 {
        let fj = ((phi - self.phi0) / self.dphi).clamp(0.0, (self.n_phi - 1) as f64);
        let fi = ((x - self.x0) / self.dx).clamp(0.0, (self.n_x - 1) as f64);
        let (j0, i0) = ((fj.floor() as usize).min(self.n_phi - 2), (fi.floor() as usize).min(self.n_x - 2));
        let (tj, ti) = (fj - j0 as f64, fi - i0 as f64);
        let a = values[self.idx(j0, i0)] * (1.0 - ti) + values[self.idx(j0, i0 + 1)] * ti;
        let b = values[self.idx(j0 + 1, i0)] * (1.0 - ti) + values[self.idx(j0 + 1, i0 + 1)] * ti;
        a * (1.0 - tj) + b * tj
    }
}

/// Excess material over a turned part's nominal surface on a [`CylGrid`], part frame (mm).
#[derive(Debug, Clone, PartialEq)]
pub struct HeightField {
    /// The `(phi, x)` grid.
    pub grid: CylGrid,
    /// Nominal (CAD) radius of each cell (mm), > 0.
    pub nominal_radius: Vec<f64>,
    /// Height of the stock above the nominal surface (mm), >= 0 (0 where there is no defect).
    pub excess: Vec<f64>,
}

impl HeightField {
    /// Validate shapes and values; errors name the field and the first bad cell.
    pub fn validate(&self) -> Result<()> {
        self.grid.validate()?;
        let n = self.grid.len();
        for (name, v) in [("nominal_radius", &self.nominal_radius), ("excess", &self.excess)] {
            if v.len() != n {
                return Err(Error::input(format!(
                    "height field: {name} has {} values, expected n_phi * n_x = {n}",
                    v.len()
                )));
            }
            ensure_finite(v, &format!("height field {name}"))?;
        }
        if let Some(k) = self.nominal_radius.iter().position(|&r| r <= 0.0) {
            return Err(Error::input(format!(
                "height field: nominal_radius at cell {k} is {} mm; expected > 0",
                self.nominal_radius[k]
            )));
        }
        if let Some(k) = self.excess.iter().position(|&h| h < 0.0) {
            return Err(Error::input(format!(
                "height field: excess at cell {k} is {} mm; expected >= 0 (material above nominal only)",
                self.excess[k]
            )));
        }
        Ok(())
    }

    /// Bilinear nominal radius at `(phi, x)` (clamped to the grid), mm.
    pub fn nominal_at(&self, phi: f64, x: f64) -> f64 {
        self.grid.bilinear(&self.nominal_radius, phi, x)
    }

    /// Stock radius `R_nom + h` per cell (mm), grid order.
    pub fn stock_radius(&self) -> Vec<f64> {
        self.nominal_radius.iter().zip(&self.excess).map(|(r, h)| r + h).collect()
    }

    /// Largest excess (mm), 0 for a field without material.
    pub fn max_excess(&self) -> f64 {
        self.excess.iter().cloned().fold(0.0, f64::max)
    }
}

/// End mill shape.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CutterKind {
    /// Flat end mill (square end).
    Flat,
    /// Ball end mill (hemispherical end of the cutter radius).
    Ball,
}

impl CutterKind {
    /// Parse `"flat"` or `"ball"` (case-insensitive; `flat_end`, `ball_end_mill` ... too).
    pub fn parse(name: &str) -> Result<Self> {
        match name.to_ascii_lowercase().as_str() {
            "flat" | "flat_end" | "flat_end_mill" => Ok(CutterKind::Flat),
            "ball" | "ball_end" | "ball_end_mill" => Ok(CutterKind::Ball),
            other => Err(Error::input(format!("cutter kind {other:?} is not known; expected \"flat\" or \"ball\""))),
        }
    }
    /// `"flat"` or `"ball"`.
    pub fn name(&self) -> &'static str {
        match self {
            CutterKind::Flat => "flat",
            CutterKind::Ball => "ball",
        }
    }
}

/// A cutter: shape, radius and the length of the cutting body above the tip (flutes, plus what
/// of the holder can touch the stock), all in mm; axis +z_F from the holder through the tip.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Cutter {
    /// Flat or ball end.
    pub kind: CutterKind,
    /// Cutter radius (mm), > 0.
    pub radius: f64,
    /// Cutting length above the tip (mm), > 0 (> radius for a ball end mill).
    pub length: f64,
}

impl Cutter {
    /// Build and validate a cutter.
    pub fn new(kind: CutterKind, radius: f64, length: f64) -> Result<Self> {
        if !(radius.is_finite() && radius > 0.0) {
            return Err(Error::input(format!("cutter radius_mm = {radius}; expected a finite value > 0")));
        }
        let min_len = if kind == CutterKind::Ball { radius } else { 0.0 };
        if !(length.is_finite() && length > min_len) {
            return Err(Error::input(format!(
                "cutter length_mm = {length}; expected a finite value > {min_len} (the radius for a ball end mill)"
            )));
        }
        Ok(Cutter { kind, radius, length })
    }

    /// Lowest radius of the cutter over a material column at `(dphi, dx)` (rad, mm) from a
    /// radial tool whose tip is at radius `r_tip`; `None` when the column misses the cutter.
    #[inline]
    pub fn rho_low(&self, r_tip: f64, dphi: f64, dx: f64) -> Option<f64> {
        let rc = self.radius;
        let (s, c) = dphi.sin_cos();
        if c <= 0.0 {
            return None;
        }
        match self.kind {
            CutterKind::Flat => {
                let rho = r_tip / c;
                let lat2 = dx * dx + rho * rho * s * s;
                (lat2 <= rc * rc).then_some(rho)
            }
            CutterKind::Ball => {
                let cc = r_tip + rc;
                let disc = rc * rc - dx * dx - cc * cc * s * s;
                (disc >= 0.0).then(|| cc * c - disc.sqrt())
            }
        }
    }

    /// Smallest tip radius at which the cutter does not cut below a surface point at radius
    /// `target` offset `(dphi, dx)` from the tool axis; `None` when the point is out of reach.
    #[inline]
    pub fn min_tip_for(&self, target: f64, dphi: f64, dx: f64) -> Option<f64> {
        let rc = self.radius;
        let (s, c) = dphi.sin_cos();
        if c <= 0.0 {
            return None;
        }
        let lat2 = dx * dx + target * target * s * s;
        if lat2 > rc * rc {
            return None;
        }
        let g = match self.kind {
            CutterKind::Flat => 0.0,
            CutterKind::Ball => rc - (rc * rc - lat2).sqrt(),
        };
        Some(target * c - g)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn full_turn_grid_is_periodic_and_rolls_by_rows() {
        let g = CylGrid::full_turn(-10.0, 10.0, 360, 21);
        assert!(g.periodic());
        assert!((g.dx - 1.0).abs() < 1e-15 && (g.x_max() - 10.0).abs() < 1e-12);
        let r = g.rolled(90);
        assert!((r.phi(0) - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        let partial = CylGrid { n_phi: 10, ..g };
        assert!(!partial.periodic());
        assert!(CylGrid { dphi: -1.0, ..g }.validate().is_err());
    }

    #[test]
    fn cells_binned_from_their_edges_hold_their_centres() {
        let g = CylGrid::full_turn_cells(8, -2.0, 0.5, 4);
        assert!(g.periodic() && (g.phi(0) - TAU / 16.0).abs() < 1e-15 && (g.x(0) + 1.75).abs() < 1e-15);
        for k in 0..g.len() {
            let (j, i) = (k / g.n_x, k % g.n_x);
            assert_eq!(g.cell_containing(g.phi(j), g.x(i)), k);
            // just inside the lower edges still belongs to the cell
            assert_eq!(g.cell_containing(j as f64 * g.dphi + 1e-12, -2.0 + i as f64 * 0.5 + 1e-12), k);
        }
        // beyond the first or last row or column: that row or column
        assert_eq!(g.cell_containing(TAU, 100.0), g.len() - 1);
        assert_eq!(g.cell_containing(-0.1, -5.0), 0);
    }

    #[test]
    fn bilinear_is_exact_on_a_plane() {
        let g = CylGrid { phi0: 0.5, dphi: 0.01, n_phi: 20, x0: -3.0, dx: 0.5, n_x: 13 };
        let v: Vec<f64> = (0..g.len()).map(|k| 2.0 * g.phi(k / g.n_x) - 0.3 * g.x(k % g.n_x)).collect();
        let (phi, x) = (0.5 + 0.0737, -1.21);
        assert!((g.bilinear(&v, phi, x) - (2.0 * phi - 0.3 * x)).abs() < 1e-12);
    }

    #[test]
    fn cutter_validation_names_the_field() {
        assert!(Cutter::new(CutterKind::Flat, -1.0, 10.0).unwrap_err().to_string().contains("radius"));
        assert!(Cutter::new(CutterKind::Ball, 3.0, 2.0).unwrap_err().to_string().contains("length"));
        assert!(CutterKind::parse("bull").is_err());
        assert_eq!(CutterKind::parse("Ball_End").unwrap(), CutterKind::Ball);
    }
}
