"""The one cylindrical grid of a turned part, its height field, and the grid operations.

Part frame P (docs/conventions.md): +x_P is the turned axis; a point is
``(x, rho cos phi, rho sin phi)``, ``phi`` the part's azimuth (rad, about +x_P from +y_P toward
+z_P), ``x`` axial (mm), ``rho`` the radius (mm). ``phi`` is fixed in the part; the stage angle
``theta`` is a different quantity. Cell ``(j, i)`` is centred at ``phi0 + j dphi``, ``x0 + i dx``;
arrays on the grid are ``(n_phi, n_x)``. The same grid is the Rust core's
``cvrepair::grid::CylGrid`` (``as_native()`` is the tuple the bindings take); the planner's height
field, the identification's deviation map, the repair loop's fields and the dexel stock
(``_native.Stock.grid``) use it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class CylGrid:
    """A regular ``(phi, x)`` grid of the part frame (rad, mm); periodic in ``phi`` when its rows
    span the full turn (``n_phi * dphi = 2 pi``)."""

    phi0: float
    dphi: float
    n_phi: int
    x0: float
    dx: float
    n_x: int

    @staticmethod
    def full_turn(x_min: float, x_max: float, n_phi: int, n_x: int, shift: int = 0) -> CylGrid:
        """``n_phi`` rows over the full turn from ``phi = shift * 2 pi / n_phi`` and ``n_x`` columns
        from ``x_min`` to ``x_max`` (mm, both included)."""
        dphi = 2 * math.pi / n_phi
        return CylGrid(shift * dphi, dphi, n_phi, float(x_min), (x_max - x_min) / (n_x - 1), n_x)

    @staticmethod
    def of_cells(n_phi: int, x_start: float, dx: float, n_x: int) -> CylGrid:
        """The full-turn grid whose ``n_phi`` cells start at ``phi = 0`` (centres at
        ``(j + 1/2) 2 pi / n_phi``) and whose ``n_x`` cells of ``dx`` mm start at ``x_start`` (centres
        at ``x_start + (i + 1/2) dx``): the identification's map (``CylGrid::full_turn_cells``)."""
        dphi = 2 * math.pi / n_phi
        return CylGrid(0.5 * dphi, dphi, int(n_phi), float(x_start) + 0.5 * dx, float(dx), int(n_x))

    @staticmethod
    def covering(x_min: float, x_max: float, r_max: float, pitch: float) -> CylGrid:
        """The full-turn grid over [x_min, x_max] whose arc pitch at ``r_max`` and axial pitch are
        at most ``pitch`` (mm)."""
        n_phi = int(math.ceil(2 * math.pi * r_max / pitch))
        n_x = int(math.ceil((x_max - x_min) / pitch)) + 1
        return CylGrid.full_turn(x_min, x_max, n_phi, n_x)

    @staticmethod
    def from_native(t: tuple[float, float, int, float, float, int]) -> CylGrid:
        """From the bindings' ``(phi0, dphi, n_phi, x0, dx, n_x)``."""
        return CylGrid(float(t[0]), float(t[1]), int(t[2]), float(t[3]), float(t[4]), int(t[5]))

    def as_native(self) -> tuple[float, float, int, float, float, int]:
        """``(phi0, dphi, n_phi, x0, dx, n_x)`` as the native functions take it."""
        return (float(self.phi0), float(self.dphi), int(self.n_phi), float(self.x0), float(self.dx), int(self.n_x))

    @property
    def shape(self) -> tuple[int, int]:
        """``(n_phi, n_x)``."""
        return (self.n_phi, self.n_x)

    @property
    def phi(self) -> np.ndarray:
        """Row azimuths (rad), (n_phi,)."""
        return self.phi0 + np.arange(self.n_phi) * self.dphi

    @property
    def x(self) -> np.ndarray:
        """Column positions (mm), (n_x,)."""
        return self.x0 + np.arange(self.n_x) * self.dx

    @property
    def periodic(self) -> bool:
        """Whether the rows span the full turn."""
        return abs(self.n_phi * self.dphi - 2 * math.pi) < 0.5 * abs(self.dphi)

    @property
    def shift(self) -> int:
        """``phi0`` in whole rows."""
        return int(round(self.phi0 / self.dphi))

    def rolled(self, shift: int) -> CylGrid:
        """The full-turn grid starting ``shift`` rows after ``phi = 0`` (rows of arrays:
        ``np.roll(a, -shift, 0)`` of those on the unrolled grid)."""
        return CylGrid((shift % self.n_phi) * self.dphi, self.dphi, self.n_phi, self.x0, self.dx, self.n_x)

    def cells_of(self, points_P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Row, column and validity of the cell nearest each part-frame point (periodic rows)."""
        phi = np.mod(np.arctan2(points_P[:, 2], points_P[:, 1]) - self.phi0, 2 * math.pi)
        j = np.rint(phi / self.dphi).astype(np.int64) % self.n_phi
        i = np.rint((points_P[:, 0] - self.x0) / self.dx).astype(np.int64)
        ok = (i >= 0) & (i < self.n_x)
        return j, np.clip(i, 0, self.n_x - 1), ok


@dataclass
class HeightField:
    """Excess material over the nominal surface of a turned part on ``grid`` (part frame):
    ``nominal_radius_mm`` (> 0) and ``excess_mm`` (>= 0), both (n_phi, n_x) mm; the stock reaches
    ``nominal + excess``. The planner's input (``cvrepair::grid::HeightField`` in the core)."""

    grid: CylGrid
    nominal_radius_mm: np.ndarray
    excess_mm: np.ndarray

    @staticmethod
    def from_arrays(phi0: float, dphi: float, x0: float, dx: float, nominal_radius_mm: np.ndarray,
                    excess_mm: np.ndarray) -> HeightField:
        """From the grid's origin and spacings (rad, mm) and the two (n_phi, n_x) arrays."""
        n_phi, n_x = np.shape(excess_mm)[:2] if np.ndim(excess_mm) >= 2 else (0, 0)
        return HeightField(CylGrid(float(phi0), float(dphi), int(n_phi), float(x0), float(dx), int(n_x)),
                           np.asarray(nominal_radius_mm), np.asarray(excess_mm))

    @property
    def phi0(self) -> float:
        return self.grid.phi0

    @property
    def dphi(self) -> float:
        return self.grid.dphi

    @property
    def x0(self) -> float:
        return self.grid.x0

    @property
    def dx(self) -> float:
        return self.grid.dx

    def phis(self) -> np.ndarray:
        """Row azimuths (rad)."""
        return self.grid.phi

    def xs(self) -> np.ndarray:
        """Column positions (mm)."""
        return self.grid.x


__all__ = ["CylGrid", "HeightField"]
