"""Defect identification (the paper's O.3): register the scan to the CAD model, measure the signed
deviation of every point, and segment excess / missing material into defects.

Pipeline (frames per CONVENTIONS; lengths mm, angles rad); steps 2-6 are one call of the Rust
stage ``cvrepair::identify`` (``_native.identify_stage``), this module prepares its inputs and
builds the :class:`Inspection`:

1. **Reconstruct** the archive into the *prior* part frame P' with the calibrated scanner and
   stage poses and the prior mounting ``T_stage_part0`` (from a mounting file, the calibration or
   the archive's nominal), spike filter on.
2. **Register** P' to the CAD frame P by robust point-to-mesh ICP (``cvrepair::icp``):
   ``T_P_P'``. A turned part cannot show its rotation about, or its position along, its own axis;
   those directions are detected from the normal equations and *held at the prior*, and reported.
   The refined mounting is ``T_stage_part0 = T_stage_part0_prior @ inv(T_P_P')``.
3. **Signed deviation** of every point to the CAD surface (Rust, parry3d, sign from pseudo-normals;
   positive = excess material outside the nominal surface).
4. **Segment** on the unwrapped surface of the turned part (+x_P is its centre line): every point
   whose closest CAD point lies on the lateral surface is binned on a (phi, x) grid of cell
   ``grid_mm`` (default :func:`grid_cell_from_sampling`: twice the scan's spacing, never finer
   than the scan's sample steps along phi and x, so no cell has to be empty). The per-cell mean deviation is smoothed by a
   normalised Gaussian (periodic in phi); its robust noise ``sigma_map`` (1.4826 MAD over the
   part) sets the thresholds. A defect is a connected region (8-neighbour, periodic in phi) of
   cells beyond ``grow_k_sigma * sigma_map`` of one sign that contains at least one cell beyond
   ``k_sigma * sigma_map`` (hysteresis), dilated by ``dilate_cells`` so the thin fringe of a smooth
   defect is integrated too. ``area_mm2`` is the footprint beyond the grow threshold (before
   dilation; a smooth defect's zero-height rim is not counted), ``integration_area_mm2`` the
   dilated region its volume is integrated over. Regions with ``area_mm2 < min_area_mm2`` are
   dropped (by default at least ``MIN_AREA_CELLS`` cells).
5. **Measure** each defect from *unsmoothed* cell heights, each the value at the cell centre of a
   local plane fitted to the raw points of its 3 x 3 neighbourhood where they span both grid
   axes, else the cell mean; a defect with more than ``MAX_FALLBACK_FRACTION`` of its cells
   without a plane is refused (noise is zero-mean, so sums
   are unbiased; a plain cell mean aliases with the scan's sampling phase): volume ``V = sum ((r + h)^2 - r^2) / 2 dphi dx`` between the nominal radius ``r``
   and the measured surface (the exact volume element of a radial height field), the volume
   centroid (the same cylindrical moments), the footprint area ``sum r dphi dx``, and the maximum
   height/depth from a quadratic fit of the raw points within ``peak_fit_radius_mm`` of the
   smoothed peak (a raw maximum would be biased upward by the noise, a smoothed one downward).
6. **False features at sharp geometry** (a line scanner's "small cavities mistaken as tiny bumps"
   at edges): a region is suppressed only when most of its points lie within
   ``sharp_edge_margin_mm`` of a sharp CAD edge (dihedral angle above ``sharp_edge_angle_deg``)
   *and* its height stays below ``false_feature_max_height_mm``. A real defect away from edges,
   however small, is never suppressed by this test, nor one at an edge that is higher than an
   optical artefact can be.

``max_height_mm`` is the magnitude (height for excess, depth for missing material).
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
import time
import warnings
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from cvrepair_rs import _native, frames
from cvrepair_rs.cad import check_prepared
from cvrepair_rs.errors import InputError
from cvrepair_rs.figures import agg_figure, save_png
from cvrepair_rs.grid import CylGrid
from cvrepair_rs.register import ICPParams


#: Source points per ICP level in :func:`identify` (normal-space sample of a stratified pool).
#: The noise part of the registration error falls as sigma / sqrt(N): 10^4 points bring it to
#: about 1 % of the per-point noise whatever the unit, noise or part size, so the count is a
#: statistical choice, not a data-dependent threshold. Measured on the industrial clay-lump pipe
#: (3.6 M points, 4 um noise, benchmarks/results/identify_industrial.md): the axis position at
#: either end differs from the all-points solution by 0.1-0.3 um (2-7 % of the noise) for 2 000
#: to 20 000 points and 0.02-0.07 um for 50 000, a floor set by the stopping tolerances rather
#: than by N; 20 000 leaves a margin for noisier scans and costs well under a second.
REGISTRATION_POINTS = 20_000


#: A defect footprint must cover at least this many grid cells when ``min_area_mm2`` is not given:
#: with a 1-cell Gaussian smoothing a single-cell region is one noisy sample of the smoothed map,
#: not a resolved feature. On the presets 2 mm2 is already above two cells, so they are unchanged.
MIN_AREA_CELLS = 2.0

#: A defect whose integration cells are more than this fraction filled by fallbacks (no usable
#: local plane: too few points or all of them on one line of the grid) is refused: its volume
#: would then be a guess over most of its footprint.
MAX_FALLBACK_FRACTION = 0.25


def scan_sampling(points_P: np.ndarray, profile: np.ndarray, index: np.ndarray, station: np.ndarray) -> dict[str, float]:
    """The sample steps of a line scan on the unwrapped surface of a turned part (axis +x_P):
    from the median displacement between consecutive points of a profile and between the same
    point of consecutive profiles (same station), each split into its arc component
    ``s = r dphi`` and its axial component ``x`` (mm); computed by the core
    (``cvrepair::identify::sampling``).

    ``step_phi_mm`` / ``step_x_mm`` are the extents along each grid axis of one cell of that
    sampling lattice (sum of the two steps' components): any axis-aligned rectangle at least that
    large holds a sample wherever it lies, so a grid cell no smaller never has to be empty.
    ``step_profile_mm`` / ``step_index_mm`` are the 3D lengths of the two steps."""
    return _native.scan_sampling(np.ascontiguousarray(points_P, dtype=np.float64),
                                 *(np.ascontiguousarray(a, dtype=np.int32) for a in (profile, index, station)))


def grid_cell_from_sampling(spacing_mm: float, sampling: dict[str, float]) -> float:
    """Default cell (mm) of the unwrapped deviation grid: twice the scan's point spacing
    ``spacing_mm`` (median nearest-neighbour distance), so a cell holds about four samples, but
    never finer than the sampling lattice's extent along either grid axis (``scan_sampling``):
    with an anisotropic scan (0.17 mm of arc between profiles, 1 mm between points) the
    nearest-neighbour spacing follows the fine axis and a 2 x spacing cell would leave most cells
    empty along the coarse one."""
    return float(max(2.0 * spacing_mm, sampling.get("step_phi_mm", 0.0), sampling.get("step_x_mm", 0.0)))


def pca_neighbours_for_sampling(sampling: dict[str, float], default: int = 10) -> int:
    """Neighbours for the scan's PCA normals so the neighbourhood spans about 1.5 steps of the
    coarse sampling axis: a disc of radius 1.5 b holds pi (1.5 b)^2 / (a b) = 7 b / a samples on
    an a x b lattice. With the default 10 and a strongly anisotropic scan, the neighbours lie on
    one line and the normal is undetermined."""
    a, b = sorted((sampling.get("step_index_mm", 0.0), sampling.get("step_profile_mm", 0.0)))
    if not (a > 0 and b > 0):
        return default
    return int(min(200, max(default, np.ceil(7.07 * b / a))))


class IdentifyParams(BaseModel):
    """Settings of :func:`identify` (lengths mm, angles in the unit their name says)."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    icp: ICPParams = Field(
        default_factory=lambda: ICPParams(normal_compatibility_deg=45.0, max_points=REGISTRATION_POINTS,
                                          per_point_distances=False),
        description="registration of the scan to the CAD model (normal compatibility on, so scan points beside an "
                    "edge of the CAD are not matched to the face across it; at most REGISTRATION_POINTS points per "
                    "level by normal-space sampling; rmse and fitness are then measured on every point from the "
                    "signed distance)")
    k_sigma: float = Field(5.0, gt=0, description="seed threshold: a defect must reach k_sigma * sigma_map somewhere")
    grow_k_sigma: float = Field(3.0, gt=0, description="a defect extends over cells beyond grow_k_sigma * sigma_map")
    noise_mm: float | None = Field(None, gt=0, description="per-point noise sigma; None = measured (1.4826 MAD)")
    min_area_mm2: float = Field(
        2.0, ge=0, description="smaller regions are not reported; when not given, at least MIN_AREA_CELLS grid cells "
                               "(a region smaller than that is not resolved by the grid)")
    grid_mm: float | None = Field(
        None, gt=0, description="cell of the unwrapped (phi, x) grid; None = from the scan's sampling "
                                "(grid_cell_from_sampling: 2 x scan spacing, never finer than the sample steps along phi or x)")
    smoothing_cells: float = Field(1.0, ge=0, description="Gaussian sigma of the map smoothing, in cells")
    dilate_cells: int = Field(2, ge=0, le=10, description="cells added around each region to integrate its fringe")
    peak_fit_radius_mm: float = Field(
        3.0, gt=0, description="radius of the quadratic peak fit (at most 0.4 x the footprint's equivalent radius)")
    sharp_edge_angle_deg: float = Field(30.0, gt=0, lt=180, description="CAD edges with a larger dihedral turn are sharp")
    sharp_edge_margin_mm: float | None = Field(None, gt=0, description="'near a sharp edge' distance; None = 3 cells")
    false_feature_max_height_mm: float = Field(
        0.5, ge=0, description="regions at sharp edges below this height are optical false features")
    lateral_normal_max: float = Field(0.5, gt=0, le=1, description="points whose CAD normal has |n_x| above this are not on the lateral surface")


@dataclass
class DeviationMap:
    """The unwrapped deviation map of a turned part on its full-turn ``grid``
    (:class:`cvrepair_rs.grid.CylGrid`, part frame P): cell ``(j, i)`` is centred at azimuth
    ``grid.phi[j]`` (rad) and axial position ``grid.x[i]`` (mm). Per cell, (n_phi, n_x): ``count``,
    raw mean ``deviation_mm`` (NaN where empty), ``smoothed_mm``, nominal radius ``radius_mm`` and
    defect ``label`` (0 = none, i = the i-th defect); ``covered`` marks cells the smoothed map is
    defined on (data nearby). Written as ``deviation_grid.npz`` (:meth:`npz_arrays`), read back by
    :meth:`load`."""

    grid: CylGrid
    count: np.ndarray
    deviation_mm: np.ndarray
    smoothed_mm: np.ndarray
    radius_mm: np.ndarray
    label: np.ndarray
    covered: np.ndarray | None = None

    @property
    def phi_rad(self) -> np.ndarray:
        """Row centres, azimuth about +x_P (rad), (n_phi,)."""
        return self.grid.phi

    @property
    def x_mm(self) -> np.ndarray:
        """Column centres along +x_P (mm), (n_x,)."""
        return self.grid.x

    def npz_arrays(self) -> dict[str, np.ndarray]:
        """The arrays of ``deviation_grid.npz``: ``phi_rad`` and ``x_mm`` (cell centres, rad and
        mm), ``dphi_rad`` and ``dx_mm`` (cell sizes) and the per-cell fields."""
        return {"phi_rad": self.phi_rad, "x_mm": self.x_mm, "dphi_rad": np.float64(self.grid.dphi),
                "dx_mm": np.float64(self.grid.dx), "count": self.count, "deviation_mm": self.deviation_mm,
                "smoothed_mm": self.smoothed_mm, "radius_mm": self.radius_mm, "label": self.label,
                "covered": self.covered if self.covered is not None else self.count > 0}

    @staticmethod
    def load(path: str | os.PathLike[str]) -> DeviationMap:
        """Read a ``deviation_grid.npz``. Files written before the azimuth was named ``phi`` carry
        the row centres as ``theta_rad`` and no cell sizes; both are accepted (the sizes then
        follow from the centres). Refuses (InputError naming the file) a missing field, a shape
        that does not match the grid, or rows that are not a regular full turn."""
        p = Path(path)
        try:
            with np.load(p) as z:
                arrays = {k: z[k] for k in z.files}
        except (OSError, ValueError) as e:
            raise InputError(f"{p}: not a readable deviation map (.npz): {e}") from None
        if "phi_rad" not in arrays and "theta_rad" in arrays:
            arrays["phi_rad"] = arrays.pop("theta_rad")
        missing = [k for k in ("phi_rad", "x_mm", "count", "deviation_mm", "smoothed_mm", "radius_mm", "label")
                   if k not in arrays]
        if missing:
            raise InputError(f"{p}: deviation map without {', '.join(missing)}; expected the arrays identify writes")
        phi, x = np.asarray(arrays["phi_rad"], np.float64), np.asarray(arrays["x_mm"], np.float64)
        n_phi, n_x = phi.shape[0], x.shape[0]
        if n_phi < 2 or not np.all(np.isfinite(phi)) or not np.all(np.isfinite(x)):
            raise InputError(f"{p}: phi_rad has {n_phi} finite row centres; expected at least 2")
        dphi = 2 * np.pi / n_phi
        if np.max(np.abs(phi - (phi[0] + np.arange(n_phi) * dphi))) > 1e-6 * dphi:
            raise InputError(f"{p}: phi_rad is not a regular full turn of {n_phi} rows (spacing 2 pi / {n_phi} "
                             f"rad expected to 1e-6 of a cell)")
        if "dx_mm" in arrays:
            dx = float(arrays["dx_mm"])
        elif n_x > 1:
            dx = float(x[1] - x[0])
        else:
            raise InputError(f"{p}: one column and no dx_mm: the axial cell size is unknown")
        if not (dx > 0) or (n_x > 1 and np.max(np.abs(np.diff(x) - dx)) > 1e-6 * dx):
            raise InputError(f"{p}: x_mm is not a regular increasing axis (cell {dx} mm)")
        grid = CylGrid(float(phi[0]), dphi, n_phi, float(x[0]), dx, n_x)
        for k in ("count", "deviation_mm", "smoothed_mm", "radius_mm", "label", "covered"):
            if k in arrays and np.shape(arrays[k]) != grid.shape:
                raise InputError(f"{p}: {k} has shape {np.shape(arrays[k])}; expected the grid's {grid.shape}")
        return DeviationMap(grid, arrays["count"], arrays["deviation_mm"], arrays["smoothed_mm"], arrays["radius_mm"],
                            arrays["label"], arrays.get("covered"))


@dataclass
class Inspection:
    """The result of :func:`identify`: ``defects`` (dicts as in ``defects.json``), ``cloud`` (the
    scan in the part frame with ``scalars["deviation"]`` mm), ``registration`` (dict),
    ``thresholds`` (dict), ``deviation_map`` (:class:`DeviationMap`), ``defect_points`` (one index array
    into ``cloud`` per defect), ``suppressed`` (regions rejected and why), ``warnings``,
    ``timings`` (s per phase)."""

    defects: list[dict[str, Any]]
    cloud: Any
    registration: dict[str, Any]
    thresholds: dict[str, Any]
    deviation_map: DeviationMap
    defect_points: list[np.ndarray]
    suppressed: list[dict[str, Any]] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    source: dict[str, Any] = field(default_factory=dict)
    #: wall time (s) per phase of :func:`identify`: ``read`` (when given a path), ``prepare_cad``
    #: (native mesh and sharp edges; near zero with a prepared :class:`PreparedCad`),
    #: ``reconstruct``, then the native stage's ``sampling``, ``register``, ``deviation`` and
    #: ``segment`` (figures included). Not part of ``defects.json``.
    timings: dict[str, float] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        """The ``defects.json`` content (CONVENTIONS): frame, defects, registration, thresholds."""
        return {
            "format": "cvrepair.defects",
            "version": 1,
            "frame": "part",
            "units": "mm",
            "defects": self.defects,
            "registration": self.registration,
            "thresholds": self.thresholds,
            "suppressed": self.suppressed,
            "warnings": self.warnings,
            "source": self.source,
        }

    def write(self, out_dir: str | os.PathLike[str]) -> dict[str, Path]:
        """Write ``defects.json``, ``deviation.ply`` (cloud coloured by deviation),
        ``defect_NN.ply`` (each defect's points), ``deviation_grid.npz`` (the height field for
        path planning), ``deviation_map.png`` and ``deviation_3d.png``, atomically.

        The point clouds and the grid are written by a worker thread while the figures are
        drawn (NumPy and the file writes release the GIL; matplotlib holds it), and
        ``defects.json``, which names the other files, is written last, after both."""
        import importlib
        from concurrent.futures import ThreadPoolExecutor

        from cvrepair_rs import io

        importlib.import_module("matplotlib")  # here, before the worker's colour lookup needs it
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        written: dict[str, Path] = {}
        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="cvrepair-write") as pool:
            data_files = pool.submit(self._write_data_files, out)
            try:
                for name, fn in (("deviation_map.png", plot_deviation_map), ("deviation_3d.png", plot_deviation_3d)):
                    with io.atomic_path(out / name) as tmp:
                        fn(self, tmp)
                    written[name] = out / name
            finally:
                # the worker's files are complete (or its error raised) before anything else
                written.update(data_files.result())
        doc = self.to_json()
        doc["files"] = sorted(written)
        io.write_json(out / "defects.json", doc)
        written["defects.json"] = out / "defects.json"
        return written

    def _write_data_files(self, out: Path) -> dict[str, Path]:
        """``deviation.ply``, the ``defect_NN.ply`` and ``deviation_grid.npz`` into ``out``."""
        from cvrepair_rs import io

        written: dict[str, Path] = {}
        dev = self.cloud.scalars["deviation"]
        rgb = deviation_colours(dev, self.colour_limit_mm())
        io.write_ply(out / "deviation.ply", self.cloud.points, scalars={
            "deviation": dev, "red": rgb[:, 0], "green": rgb[:, 1], "blue": rgb[:, 2]},
            comment="frame part\nunits mm\ndeviation = signed distance to the CAD surface, + outside")
        written["deviation.ply"] = out / "deviation.ply"
        del rgb
        for d, idx in zip(self.defects, self.defect_points):
            name = d["point_cloud"]
            io.write_ply(out / name, self.cloud.points[idx], scalars={"deviation": dev[idx]},
                         comment=f"frame part\nunits mm\ndefect {d['id']} ({d['kind']})")
            written[name] = out / name
        with io.atomic_path(out / "deviation_grid.npz") as tmp:
            _write_npz(tmp, **self.deviation_map.npz_arrays())
        written["deviation_grid.npz"] = out / "deviation_grid.npz"
        return written

    def colour_limit_mm(self) -> float:
        """Symmetric colour-scale limit: the largest defect height, at least 6 sigma of the map."""
        peaks = [d["max_height_mm"] for d in self.defects]
        return float(max([6 * self.thresholds["map_sigma_mm"], *peaks, 1e-3]))


def _write_npz(path: str | os.PathLike[str], **arrays: np.ndarray) -> None:
    """A ``.npz`` (read by ``numpy.load``): integer and boolean maps deflated (level 1, they
    shrink 20-200x), float maps stored. Measured on an industrial grid (2.9 M cells): deflate
    shrinks the smoothed map by 4 % in 1.0 s and the raw map by 35 % in 0.6 s, while
    ``savez_compressed``'s default level took several times that."""
    import zipfile

    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
        for name, arr in arrays.items():
            a = np.asanyarray(arr)
            info = zipfile.ZipInfo(name + ".npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_STORED if a.dtype.kind == "f" else zipfile.ZIP_DEFLATED
            # the level of a member given as a ZipInfo: `_compresslevel` up to Python 3.12,
            # `compress_level` from 3.13
            setattr(info, "compress_level" if "compress_level" in zipfile.ZipInfo.__slots__ else "_compresslevel", 1)
            with zf.open(info, "w", force_zip64=True) as fh:
                np.lib.format.write_array(fh, a, allow_pickle=False)


def deviation_colours(deviation: np.ndarray, limit: float) -> np.ndarray:
    """(N, 3) uint8 RGB on a diverging blue-white-red scale, -limit..+limit mm."""
    import matplotlib

    cmap = matplotlib.colormaps["RdBu_r"]
    dev = np.asarray(deviation)
    # The colormap's own lookup (u * N truncated, the top value in the last entry) through its N
    # entries as a uint8 table: the same colours as cmap(u), without an (N, 4) float64 array.
    # Block by block, so the float temporaries stay in cache and a few MB whatever N.
    lut = (cmap(np.arange(cmap.N))[:, :3] * 255 + 0.5).astype(np.uint8)
    out = np.empty((dev.shape[0], 3), dtype=np.uint8)
    for start in range(0, dev.shape[0], _COLOUR_BLOCK):
        u = np.clip((dev[start:start + _COLOUR_BLOCK] + limit) / (2 * limit), 0, 1)
        out[start:start + _COLOUR_BLOCK] = lut[np.minimum((u * cmap.N).astype(np.intp), cmap.N - 1)]
    return out


#: points per block of :func:`deviation_colours`
_COLOUR_BLOCK = 1 << 16


# --------------------------------------------------------------------------------------------
# figures
# --------------------------------------------------------------------------------------------


def plot_deviation_map(insp: Inspection, path: str | os.PathLike[str]) -> None:
    """PNG of the unwrapped (phi, x) deviation map (part frame): diverging colours centred on
    zero, a colour bar in mm, each defect outlined and numbered."""
    g = insp.deviation_map
    lim = insp.colour_limit_mm()
    fig = agg_figure(figsize=(10, 5.5), dpi=110)
    # the margins tight_layout finds for this figure (its labels' sizes do not depend on the
    # data), set directly: tight_layout draws the figure once more to measure them
    fig.subplots_adjust(**_MAP_MARGINS)
    ax = fig.subplots()
    shown = np.where(g.covered if g.covered is not None else g.count > 0, g.smoothed_mm, np.nan)
    extent = (g.x_mm[0] - g.grid.dx / 2, g.x_mm[-1] + g.grid.dx / 2, 0.0, 360.0)
    # The figure has about 1000 x 600 pixels: a finer grid (an industrial scan's has millions of
    # cells) is block-averaged to that first, which looks the same and draws many times faster.
    f0, f1 = max(1, -(-shown.shape[0] // 600)), max(1, -(-shown.shape[1] // 1000))
    im = ax.imshow(_block_mean(shown, f0, f1), origin="lower", aspect="auto", extent=extent, cmap="RdBu_r",
                   vmin=-lim, vmax=lim, interpolation="nearest")
    cb = fig.colorbar(im, ax=ax)
    cb.set_label("signed deviation from CAD, mm  (+ excess, - missing)")
    if insp.defects:
        inside = _block_mean((g.label > 0).astype(float), f0, f1)
        ax.contour(_block_mean(g.x_mm[None, :], 1, f1)[0], np.degrees(_block_mean(g.phi_rad[:, None], f0, 1)[:, 0]),
                   inside, levels=[0.5], colors="k", linewidths=0.8)
    for d in insp.defects:
        x, y, z = d["peak_mm"]
        ax.annotate(f"#{d['id']} {d['kind']}\n{d['volume_mm3']:.1f} mm³, {d['max_height_mm']:.2f} mm",
                    (x, np.degrees(np.arctan2(z, y)) % 360), fontsize=8, ha="left", va="bottom",
                    bbox={"boxstyle": "round", "fc": "white", "alpha": 0.8})
    ax.set_xlabel("x along the part axis, mm (part frame)")
    ax.set_ylabel("phi (part azimuth) about +x, deg")
    t = insp.thresholds
    ax.set_title(f"deviation map: {len(insp.defects)} defect(s); noise {t['noise_sigma_mm']:.3f} mm, "
                 f"threshold {t['seed_threshold_mm']:.3f} mm (map), min area {t['min_area_mm2']} mm²", fontsize=9)
    save_png(fig, path)


#: subplot margins of :func:`plot_deviation_map` (figure fractions)
_MAP_MARGINS = {"left": 0.0714, "right": 0.985, "bottom": 0.1056, "top": 0.9361, "wspace": 0.2}


def _block_mean(a: np.ndarray, f0: int, f1: int) -> np.ndarray:
    """Mean over (f0, f1) blocks of a 2-D array, ignoring NaN (NaN where a block is all NaN);
    the last blocks may be partial."""
    if f0 == 1 and f1 == 1:
        return a
    n0, n1 = -(-a.shape[0] // f0), -(-a.shape[1] // f1)
    padded = np.full((n0 * f0, n1 * f1), np.nan)
    padded[:a.shape[0], :a.shape[1]] = a
    blocks = padded.reshape(n0, f0, n1, f1)
    finite = np.isfinite(blocks)
    total = np.where(finite, blocks, 0.0).sum(axis=(1, 3))
    n = finite.sum(axis=(1, 3))
    return np.where(n > 0, total / np.maximum(n, 1), np.nan)


def plot_deviation_3d(insp: Inspection, path: str | os.PathLike[str], max_points: int = 25_000) -> None:
    """PNG of a 3-D view of the registered scan coloured by deviation (part frame), defects
    boxed and numbered (in the manner of the paper's Fig. 10)."""
    pts = insp.cloud.points
    dev = insp.cloud.scalars["deviation"]
    step = max(1, pts.shape[0] // max_points)
    p, d = pts[::step], dev[::step]
    lim = insp.colour_limit_mm()
    fig = agg_figure(figsize=(9, 6), dpi=110)
    ax = fig.add_subplot(projection="3d")
    # coolwarm's neutral centre is grey, so the nominal surface stays visible against the panes
    sc = ax.scatter(p[:, 0], p[:, 1], p[:, 2], c=d, cmap="coolwarm", vmin=-lim, vmax=lim, s=1.2, linewidths=0)
    for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
        axis.set_pane_color((0.25, 0.25, 0.28, 1.0))
    for dd in insp.defects:
        lo, hi = np.asarray(dd["bbox_min_mm"]), np.asarray(dd["bbox_max_mm"])
        corners = np.array([[a, b, c] for a in (lo[0], hi[0]) for b in (lo[1], hi[1]) for c in (lo[2], hi[2])])
        for i in range(8):
            for j in range(i + 1, 8):
                if np.sum(corners[i] != corners[j]) == 1:
                    ax.plot(*zip(corners[i], corners[j]), color="k", lw=0.6)
        ax.text(*hi, f"#{dd['id']} {dd['kind']} {dd['volume_mm3']:.0f} mm³", fontsize=8)
    # column by column: numpy reduces an (N, 3) array along axis 0 several times slower
    p_min = np.array([pts[:, k].min() for k in range(3)])
    p_max = np.array([pts[:, k].max() for k in range(3)])
    span = (p_max - p_min).max() / 2
    mid = (p_max + p_min) / 2
    ax.set_xlim(mid[0] - span, mid[0] + span)
    ax.set_ylim(mid[1] - span, mid[1] + span)
    ax.set_zlim(mid[2] - span, mid[2] + span)
    ax.set_xlabel("x, mm")
    ax.set_ylabel("y, mm")
    ax.set_zlabel("z, mm")
    cb = fig.colorbar(sc, ax=ax, shrink=0.7)
    cb.set_label("signed deviation, mm")
    ax.set_title("registered scan vs CAD (part frame)", fontsize=10)
    save_png(fig, path)


# --------------------------------------------------------------------------------------------
# segmentation on the unwrapped surface
# --------------------------------------------------------------------------------------------


def _sharp_edge_segments(vertices: np.ndarray, faces: np.ndarray, angle_deg: float) -> np.ndarray:
    """(E, 2, 3) end points of the CAD edges whose dihedral turn exceeds ``angle_deg`` (mesh
    frame, mm). Coincident vertices are merged first: an STL stores every triangle with its own
    corners, and without merging no two faces would share an edge."""
    import trimesh

    m = trimesh.Trimesh(np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64), process=False)
    m.merge_vertices()
    sharp = m.face_adjacency_angles > np.radians(angle_deg)
    edges = m.face_adjacency_edges[sharp]
    return np.ascontiguousarray(np.stack([m.vertices[edges[:, 0]], m.vertices[edges[:, 1]]], axis=1)
                                if edges.shape[0] else np.empty((0, 2, 3)))


def _sample_segments(segments: np.ndarray, step: float) -> np.ndarray:
    """Points every ``step`` mm (at most) along each segment of ``segments`` (E, 2, 3), ends included."""
    if segments.shape[0] == 0:
        return np.empty((0, 3))
    a, b = segments[:, 0], segments[:, 1]
    n = np.maximum(1, np.ceil(np.linalg.norm(b - a, axis=1) / step)).astype(int)
    t = np.concatenate([np.arange(k + 1) / k for k in n])
    rep = np.repeat(np.arange(segments.shape[0]), n + 1)
    return np.ascontiguousarray(a[rep] + t[:, None] * (b[rep] - a[rep]))


def _sharp_edge_samples(vertices: np.ndarray, faces: np.ndarray, angle_deg: float, step: float) -> np.ndarray:
    """Points every ``step`` mm along the CAD edges whose dihedral turn exceeds ``angle_deg``."""
    return _sample_segments(_sharp_edge_segments(vertices, faces, angle_deg), step)


def segment_turned(points_P: np.ndarray, deviation: np.ndarray, closest: np.ndarray, normal: np.ndarray,
                   usable: np.ndarray, params: IdentifyParams, spacing: float,
                   sharp_edges: np.ndarray, *, cell_mm: float | None = None,
                   ) -> tuple[list[dict], list[np.ndarray], list[dict], DeviationMap, dict]:
    """Segment the deviation of a turned part (axis +x_P) into defects on the unwrapped grid.

    Inputs are per point in P (mm): scan points, signed deviation, closest CAD point and CAD
    normal there, and a mask of points to use; ``sharp_edges`` are points along the CAD's sharp
    edges. Returns ``(defects, point indices per defect, suppressed regions, grid, thresholds)``;
    see the module docs for the method. The work is the core's (``cvrepair::identify::segment``,
    the same code :func:`identify` runs; its NumPy reference is ``tests/identify_reference.py``).

    ``cell_mm`` is the grid cell (mm) when ``params.grid_mm`` is not given; without either it is
    ``2 * spacing``. A defect with more than ``MAX_FALLBACK_FRACTION`` of its integration cells
    without a local plane is refused (GeometryError).
    """
    lateral = np.flatnonzero(usable & (np.abs(normal[:, 0]) < params.lateral_normal_max))
    c = closest[lateral]
    out = _native.identify_segment(
        np.ascontiguousarray(points_P, dtype=np.float64), lateral.astype(np.int64),
        np.ascontiguousarray(np.arctan2(c[:, 2], c[:, 1]) % (2 * np.pi)), np.ascontiguousarray(c[:, 0]),
        np.ascontiguousarray(np.hypot(c[:, 1], c[:, 2])), np.ascontiguousarray(deviation[lateral], dtype=np.float64),
        int(np.count_nonzero(usable)), _params_json(params), float(spacing), cell_mm,
        np.ascontiguousarray(np.asarray(sharp_edges, dtype=np.float64).reshape(-1, 3)))
    doc = json.loads(out["json"])
    return doc["defects"], list(out["defect_points"]), doc["suppressed"], _deviation_map(out["deviation_map"]), doc["thresholds"]


def _params_json(params: IdentifyParams) -> str:
    """``params`` as the core's ``IdentifyParams`` JSON: ``icp`` and ``min_area_mm2`` are null
    when left at their defaults (the core then adapts them to the scan, as documented there)."""
    doc = params.model_dump(mode="json")
    for key in ("icp", "min_area_mm2"):
        if key not in params.model_fields_set:
            doc[key] = None
    return json.dumps(doc)


def _deviation_map(m: dict[str, Any]) -> DeviationMap:
    return DeviationMap(CylGrid.from_native(m["grid"]), count=m["count"], deviation_mm=m["deviation_mm"],
                        smoothed_mm=m["smoothed_mm"], radius_mm=m["radius_mm"], label=m["label"], covered=m["covered"])


def _load_cad(cad_mesh: Any) -> tuple[np.ndarray, np.ndarray]:
    from cvrepair_rs import io

    if isinstance(cad_mesh, (str, os.PathLike)):
        return io.load_mesh(cad_mesh)
    if isinstance(cad_mesh, tuple):
        return np.asarray(cad_mesh[0], dtype=np.float64), np.asarray(cad_mesh[1], dtype=np.int64)
    if hasattr(cad_mesh, "vertices") and hasattr(cad_mesh, "faces"):
        return np.asarray(cad_mesh.vertices, dtype=np.float64), np.asarray(cad_mesh.faces, dtype=np.int64)
    raise InputError(f"cad_mesh: expected a mesh path, a trimesh.Trimesh or (vertices, faces), got {type(cad_mesh).__name__}")


class PreparedCad:
    """A CAD model (part frame P, mm) prepared once for any number of :func:`identify` calls.

    Holds the mesh arrays, their content hash ``sha256`` and, built lazily on first use and then
    kept: the native mesh (parry3d BVH and pseudo-normals, the target of point-to-mesh ICP and
    of the signed distance) and the sharp CAD edges per dihedral-angle threshold. ``identify``
    rebuilds all of these for every call when given a path or a trimesh; a batch builds them
    once per process.

    Pickling keeps the arrays, the hash and the edge segments and drops the native mesh, which
    the receiving process rebuilds on first use (so it can go to a process pool or a Dask
    worker). ``native_builds`` counts the native mesh builds of this object (in this process).
    Thread-safe: concurrent first uses build once.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, *, name: str = "") -> None:
        v = np.ascontiguousarray(vertices, dtype=np.float64)
        f = np.ascontiguousarray(faces, dtype=np.int64)
        if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] == 0:
            raise InputError(f"CAD mesh {name!r}: vertices must be (V, 3) float64 mm, got shape {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] == 0:
            raise InputError(f"CAD mesh {name!r}: faces must be (F, 3) vertex indices, got shape {f.shape}")
        v.flags.writeable = False
        f.flags.writeable = False
        self.vertices, self.faces, self.name = v, f, name
        h = hashlib.sha256()
        for arr in (v, f):
            h.update(repr(arr.shape).encode())
            h.update(arr.tobytes())
        self.sha256 = h.hexdigest()
        self._segments: dict[float, np.ndarray] = {}
        self._init_native()

    def _init_native(self) -> None:
        self._mesh: Any = None
        self._lock = threading.Lock()
        self.native_builds = 0

    @classmethod
    def from_mesh(cls, cad_mesh: Any) -> PreparedCad:
        """Prepare ``cad_mesh``: a mesh file path (STL/OBJ/PLY), a ``trimesh.Trimesh`` or a
        ``(vertices, faces)`` pair in the part frame, mm. A ``PreparedCad`` is returned as is."""
        if isinstance(cad_mesh, PreparedCad):
            return cad_mesh
        verts, faces = _load_cad(cad_mesh)
        name = os.fspath(cad_mesh) if isinstance(cad_mesh, (str, os.PathLike)) else type(cad_mesh).__name__
        return cls(verts, faces, name=name)

    @property
    def mesh(self) -> Any:
        """The native mesh (``_native.Mesh``, BVH built once), built on first use."""
        if self._mesh is None:
            with self._lock:
                if self._mesh is None:
                    self._mesh = _native.Mesh(self.vertices, self.faces)
                    self.native_builds += 1
        return self._mesh

    def sharp_edge_segments(self, angle_deg: float) -> np.ndarray:
        """(E, 2, 3) end points (P, mm) of the edges whose dihedral turn exceeds ``angle_deg``."""
        key = float(angle_deg)
        seg = self._segments.get(key)
        if seg is None:
            # The mesh first: its property takes the same (non-reentrant) lock when it builds.
            mesh = self.mesh
            with self._lock:
                seg = self._segments.get(key)
                if seg is None:
                    # the core's (cvrepair::identify::edges): the same edges as the trimesh
                    # reference without importing trimesh (~75 MB resident in the CLI)
                    seg = np.asarray(_native.sharp_edge_segments(mesh, key), dtype=np.float64).reshape(-1, 2, 3)
                    seg.flags.writeable = False
                    self._segments[key] = seg
        return seg

    def sharp_edge_samples(self, angle_deg: float, step_mm: float) -> np.ndarray:
        """Points (P, mm) at most ``step_mm`` apart along the edges sharper than ``angle_deg``."""
        return _sample_segments(self.sharp_edge_segments(angle_deg), step_mm)

    def prepare(self, params: IdentifyParams | None = None) -> PreparedCad:
        """Build now what :func:`identify` with ``params`` will use (the native mesh and the
        sharp edges at ``params.sharp_edge_angle_deg``); returns ``self``."""
        _ = self.mesh
        self.sharp_edge_segments((params or IdentifyParams()).sharp_edge_angle_deg)
        return self

    def prepare_in_background(self, params: IdentifyParams | None = None) -> Future[PreparedCad]:
        """:meth:`prepare` in a worker thread; its future (``result()`` returns ``self`` or
        raises the build's error). The native build releases the GIL, so the caller's work
        meanwhile (checking the mesh, reconstructing the scan) runs beside it. Nothing to do
        (the future is done at once) when both are built already."""
        if self._mesh is not None and (params or IdentifyParams()).sharp_edge_angle_deg in self._segments:
            done: Future[PreparedCad] = Future()
            done.set_result(self)
            return done
        pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="cvrepair-prepare-cad")
        try:
            return pool.submit(self.prepare, params)
        finally:
            pool.shutdown(wait=False)  # the thread ends with its one job

    @property
    def axis_radius_range_mm(self) -> tuple[float, float]:
        """(min, max) distance of the vertices from the part axis (+x_P through the origin), mm:
        the nominal radii of a turned part."""
        r = np.hypot(self.vertices[:, 1], self.vertices[:, 2])
        return float(r.min()), float(r.max())

    def __getstate__(self) -> dict[str, Any]:
        return {"vertices": self.vertices, "faces": self.faces, "name": self.name, "sha256": self.sha256,
                "segments": dict(self._segments)}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.vertices, self.faces = state["vertices"], state["faces"]
        self.name, self.sha256, self._segments = state["name"], state["sha256"], dict(state["segments"])
        self._init_native()

    def __repr__(self) -> str:
        return (f"PreparedCad({self.name!r}, {self.vertices.shape[0]} vertices, {self.faces.shape[0]} faces, "
                f"sha256={self.sha256[:12]}, native={'built' if self._mesh is not None else 'lazy'})")


def identify(
    scan: Any,
    calibration: dict | None,
    cad_mesh: Any,
    *,
    params: IdentifyParams | None = None,
    mounting: Any = None,
    T_table_laser: np.ndarray | None = None,
    T_table_stage: np.ndarray | None = None,
    allow_nominal: bool = False,
) -> Inspection:
    """Find the defects of the part in ``scan`` (a :class:`~cvrepair_rs.archive.Scan` or an
    archive path) against its CAD model ``cad_mesh`` (a :class:`PreparedCad`, or a path, trimesh
    or ``(vertices, faces)`` in the part frame P, mm). Pass a :class:`PreparedCad` when inspecting
    many scans of one part: its search structures are then built once, not per call; the result
    is the same.

    Poses come from ``calibration`` (``calibration.json`` content, see
    :func:`cvrepair_rs.reconstruct.poses_for`); ``T_table_laser`` (K, 4, 4) and ``T_table_stage``
    override them explicitly (e.g. when no calibration exists yet), and ``mounting`` gives the
    prior ``T_stage_part0`` (array, text or JSON file). ``allow_nominal`` lets a calibration
    without this mount fall back to the nominal scanner pose (with a warning).

    Returns an :class:`Inspection`; every defect is in P; ``Inspection.timings`` holds the wall
    time (s) of each phase. Raises :class:`InputError` for bad
    input, :class:`GeometryError` for a CAD that is not a closed, consistently oriented solid
    (:func:`cvrepair_rs.cad.check_solid`) or a defect figure that cannot be computed, and
    :class:`RegistrationError` when the scan cannot be registered to the CAD model.
    """
    from cvrepair_rs import archive, axial_datum
    from cvrepair_rs.noise import estimate_scan_noise
    from cvrepair_rs.reconstruct import FilterParams, poses_for, reconstruct

    params = params or IdentifyParams()
    timings: dict[str, float] = {}
    clock = time.perf_counter()

    def lap(phase: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        timings[phase] = timings.get(phase, 0.0) + now - clock
        clock = now

    read_here = isinstance(scan, (str, os.PathLike))
    if read_here:
        scan = archive.read_scan(scan, load_intensity=False)  # the stage does not use it
        lap("read")
    cad = PreparedCad.from_mesh(cad_mesh)
    # the native mesh and its sharp edges are built while the mesh is checked and the scan
    # reconstructed (the wait for them, if any, is counted in prepare_cad too)
    cad_built = cad.prepare_in_background(params)
    check_prepared(cad)
    lap("prepare_cad")
    notes: list[str] = []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        poses = poses_for(scan, calibration, mounting, allow_nominal=allow_nominal or T_table_laser is not None)
    if T_table_laser is not None:
        poses.T_table_laser = np.asarray(T_table_laser, dtype=np.float64).reshape(-1, 4, 4)
        poses.sources["T_table_laser"] = "given explicitly"
    else:
        notes += [str(w.message) for w in caught]
    if T_table_stage is not None:
        poses.T_table_stage = frames.check_transform(T_table_stage, "T_table_stage")
        poses.sources["T_table_stage"] = "given explicitly"
    T_prior = poses.T_stage_part0
    noise = estimate_scan_noise(scan)
    cloud = reconstruct(scan, frame="part", **poses.kwargs(), filters=FilterParams(), noise=noise)
    source = {"archive": str(scan.path) if scan.path else None, "part": scan.part_name, "mount": scan.mount,
              "cad_sha256": cad.sha256}
    mount = scan.mount
    if read_here:
        del scan  # the profiles are in the cloud now; the archive's arrays need not stay resident
    lap("reconstruct")
    mesh = cad_built.result().mesh
    lap("prepare_cad")
    scan_noise = noise.to_dict() | {"spike_filter_noise_mm": cloud.filter_noise_mm,
                                    "spike_filter_floor_mm": cloud.filter_floor_mm}
    # registration, signed deviation, segmentation and figures: cvrepair::identify (moves the
    # cloud into P in place)
    out = _native.identify_stage(
        cloud.points, *(np.ascontiguousarray(a, dtype=np.int32) for a in (cloud.profile, cloud.index, cloud.station)),
        mesh, cad.sharp_edge_segments(params.sharp_edge_angle_deg), cad.name, _params_json(params),
        np.ascontiguousarray(T_prior, dtype=np.float64), json.dumps(scan_noise))
    cloud.frame = "part"
    for phase, seconds in out["timings"].items():
        timings[phase] = timings.get(phase, 0.0) + seconds
    doc = json.loads(out["json"])
    if T_table_laser is None:   # the calibration's axial std of this mount passes whole into each centroid's x
        axial_datum.annotate_defects(doc["defects"], calibration, mount, notes)
    cloud.scalars["deviation"] = out["deviation"]
    registration = doc["registration"]
    for key in ("T_stage_part0", "T_stage_part0_prior", "T_part_priorpart"):
        registration[key] = np.asarray(registration[key])
    registration["poses"] = poses.sources
    return Inspection(defects=doc["defects"], cloud=cloud, registration=registration, thresholds=doc["thresholds"],
                      deviation_map=_deviation_map(out["deviation_map"]), defect_points=list(out["defect_points"]), suppressed=doc["suppressed"],
                      warnings=notes + doc["warnings"], source=source, timings=timings)
