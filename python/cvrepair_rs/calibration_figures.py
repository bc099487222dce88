"""Figures of a calibration, after the paper's Fig. 9 (matplotlib, Agg backend, PNG).

* ``calibration_profiles.png``: scanned profiles (laser frame x_L, z_L, mm) of each
  cross-section station with their fitted circles;
* ``calibration_centres.png``: the profile centres per station and the ellipse the paper's
  method fits through them (E_i), in the laser plane, mm;
* ``calibration_compensation.png``: each scan reconstructed in the part frame without and with
  the calibration, unrolled (x_P mm against angle about x_P deg), coloured by radial deviation
  from the nominal radius (mm).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from cvrepair_rs.archive import Scan
from cvrepair_rs.figures import agg_figure, save_png
from cvrepair_rs.io import atomic_path

#: Resolution of the PNGs (dots per inch).
DPI = 110
#: Profiles drawn per station in the profiles figure, and points per drawn profile at most: the
#: circles are judged against the scatter, which a few hundred points show as well as a thousand.
PROFILES_SHOWN, POINTS_PER_PROFILE_SHOWN = 8, 256


def warm_up() -> None:
    """Import matplotlib's Agg figure machinery and draw one small labelled figure in memory: the
    imports, the font and the text caches then cost nothing to the figures drawn later in this
    process. The CLI runs this on a thread while the native stage computes (it releases the
    GIL), so the figures' fixed cost overlaps the calibration."""
    import io

    fig, axes = _panels(1, 1, 2.0, 1.5)
    axes[0, 0].plot([0.0, 1.0], [0.0, 1.0], "x-")
    axes[0, 0].pcolormesh(np.arange(3.0), np.arange(3.0), np.ones((2, 2)), cmap="coolwarm")
    axes[0, 0].set_title("station 0: r = 25.000 mm")
    axes[0, 0].set_xlabel("x_L (mm)")
    axes[0, 0].legend(["scanned"], fontsize=7)
    fig.colorbar(axes[0, 0].collections[0], ax=axes[0, 0], label="mm")
    save_png(fig, io.BytesIO(), dpi=DPI)


def _save(fig, path: Path) -> Path:
    with atomic_path(path) as tmp:
        save_png(fig, tmp, dpi=DPI)
    return path


def _panels(rows: int, cols: int, width_in: float, height_in: float, *, gap_in: float = 0.8, right_in: float = 0.2):
    """A figure of rows x cols axes at fixed margins and gaps between them (inches): the layout
    is not measured from the drawn text, which would draw each figure twice (``tight_layout``)
    or solve for it (constrained layout), the larger part of the figures' cost."""
    fig = agg_figure(figsize=(width_in, height_in), dpi=DPI)
    left, right, bottom, top, vgap = 0.75, right_in, 0.55, 0.35, 0.85
    w = (width_in - left - right - (cols - 1) * gap_in) / cols
    h = (height_in - bottom - top - (rows - 1) * vgap) / rows
    fig.subplots_adjust(left=left / width_in, right=1 - right / width_in, bottom=bottom / height_in,
                        top=1 - top / height_in, wspace=gap_in / w, hspace=vgap / h)
    return fig, fig.subplots(rows, cols, squeeze=False)


#: Bins of the compensation maps along x_P and around x_P (360 deg), and their colour range (mm).
MAP_BINS, MAP_RANGE_MM = (240, 180), 0.8


def _deviation_map(ax, x_mm: np.ndarray, angle_deg: np.ndarray, dev_mm: np.ndarray):
    """Mean radial deviation (mm) per bin of the unrolled surface (x_P mm against angle about x_P
    deg, :data:`MAP_BINS`), drawn as an image; empty bins stay blank."""
    kw = {"cmap": "coolwarm", "vmin": -MAP_RANGE_MM, "vmax": MAP_RANGE_MM}
    if x_mm.size == 0:
        return ax.imshow(np.full((1, 1), np.nan), **kw)
    nx, na = MAP_BINS
    x_edges = np.linspace(x_mm.min(), x_mm.max() + 1e-9, nx + 1)
    a_edges = np.linspace(-180.0, 180.0, na + 1)
    # Bin indices as np.histogram2d assigns them (the last bin holds its right edge), counted
    # with bincount: a tenth of histogram2d's time.
    ix = np.clip(np.searchsorted(x_edges, x_mm, side="right") - 1, 0, nx - 1)
    ia = np.clip(np.searchsorted(a_edges, angle_deg, side="right") - 1, 0, na - 1)
    flat = ix * na + ia
    total = np.bincount(flat, weights=dev_mm, minlength=nx * na).reshape(nx, na)
    count = np.bincount(flat, minlength=nx * na).reshape(nx, na)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(count > 0, total / np.maximum(count, 1), np.nan)
    return ax.pcolormesh(x_edges, a_edges, mean.T, shading="flat", **kw)


def profiles_figure(xs: Scan, calib: dict[str, Any]):
    """Scanned profiles of each cross-section station (``xs``; laser frame x_L, z_L, mm) with the
    circles fitted to them: :data:`PROFILES_SHOWN` profiles per station evenly spread over its
    usable ones, each drawn with at most :data:`POINTS_PER_PROFILE_SHOWN` evenly spaced points."""
    stations = calib["stations"]
    K = len(stations)
    fig, axes = _panels(1, K, 4.2 * K, 4)
    cols = np.unique(np.linspace(0, xs.points_per_profile - 1, POINTS_PER_PROFILE_SHOWN).astype(int))
    for k, st in enumerate(stations):
        ax = axes[0, k]
        idx = np.asarray(st["profile_index"], dtype=int)
        pick = idx[np.linspace(0, idx.size - 1, min(PROFILES_SHOWN, idx.size)).astype(int)]
        cen = np.asarray(st["centre_L_mm"])
        rad = np.asarray(st["radius_mm"])
        for j, row in enumerate(pick):
            ax.plot(xs.x[row, cols], xs.z[row, cols], "x", ms=2.5, color="tab:red", alpha=0.6, label="scanned" if j == 0 else None)
            i = int(np.searchsorted(idx, row))
            t = np.linspace(0, 2 * np.pi, 361)
            ax.plot(cen[i, 0] + rad[i] * np.cos(t), cen[i, 1] + rad[i] * np.sin(t), "-", lw=0.6, color="tab:blue",
                    alpha=0.5, label="fitted circle" if j == 0 else None)
        fin = np.isfinite(xs.z[pick])
        if fin.any():
            zz = xs.z[pick][fin]
            ax.set_ylim(zz.min() - 8, zz.max() + 3)
            xx = xs.x[pick][fin]
            ax.set_xlim(xx.min() - 5, xx.max() + 5)
        ax.set_aspect("equal")
        ax.set_title(f"station {k}: r = {st['radius_mean_mm']:.3f} mm")
        ax.set_xlabel("x_L (mm)")
        ax.set_ylabel("z_L (mm)")
        ax.legend(fontsize=7, loc="lower center")
    return fig


def centres_figure(calib: dict[str, Any]):
    """The profile centres of each station (laser plane x_L, z_L, mm) and the ellipse E_i the
    paper's method fits through them."""
    stations = calib["stations"]
    K = len(stations)
    fig, axes = _panels(1, K, 4.2 * K, 4)
    paper = calib["methods"]["paper"]["per_station"]
    for k, st in enumerate(stations):
        ax = axes[0, k]
        cen = np.asarray(st["centre_L_mm"])
        ax.plot(cen[:, 0], cen[:, 1], ".", ms=2, color="tab:red", label="profile centres")
        ei = paper[k]["E_i"]
        t = np.linspace(0, 2 * np.pi, 361)
        c, a, b, phi = np.asarray(ei["center_L_mm"]), ei["semi_major_mm"], ei["semi_minor_mm"], ei["angle_rad"]
        R = np.array([[np.cos(phi), -np.sin(phi)], [np.sin(phi), np.cos(phi)]])
        e = (R @ np.vstack([a * np.cos(t), b * np.sin(t)])).T + c
        ax.plot(e[:, 0], e[:, 1], "-", color="tab:blue", label=f"E_i (a={a:.3f}, b={b:.3f} mm)")
        ax.plot(*c, "+", color="k", ms=10)
        ax.set_aspect("equal")
        ax.set_title(f"station {k}: eccentricity {calib['eccentricity_mm'][k]:.4f} mm")
        ax.set_xlabel("x_L (mm)")
        ax.set_ylabel("z_L (mm)")
        ax.legend(fontsize=7)
    return fig


def compensation_figure(scans: list[Scan], calib: dict[str, Any]):
    """Each scan reconstructed in the part frame with the nominal and with the calibrated chain,
    unrolled (x_P mm against angle about x_P deg) and binned (:func:`_deviation_map`): a row per
    scan, one colour bar (radius - nominal, mm) for all."""
    from cvrepair_rs.calibrate import _profile_subset, radial_deviation

    T_ts, T_sp = np.asarray(calib["T_table_stage"]), np.asarray(calib["T_stage_part0"])
    r0 = float(calib["radius_nominal_mm"])
    fig, axes = _panels(len(scans), 2, 11, 3.6 * len(scans), gap_in=0.8, right_in=1.25)
    sca = None
    for i, sc in enumerate(scans):
        m = calib["mounts"][sc.mount]
        for j, (label, poses) in enumerate(((f"nominal ({sc.mount})", (sc.T_table_laser_nominal, np.eye(4), sc.T_stage_part0_nominal)),
                                            (f"calibrated ({sc.mount})", (np.asarray(m["T_table_laser"]), T_ts, T_sp)))):
            # A map of at most 400 profiles, binned: every profile of an industrial scan would cost
            # seconds of frame chain and of drawing for a picture with fewer pixels than points.
            sub = _profile_subset(sc, max(1, sc.num_profiles // 400))
            d = radial_deviation(sub, *poses, r0)
            p, dev = d["points"], d["deviation"]
            ang = np.degrees(np.arctan2(p[:, 2], p[:, 1]))
            ax = axes[i, j]
            sca = _deviation_map(ax, p[:, 0], ang, dev)
            rms = calib["compensation"][sc.mount]["before" if j == 0 else "after"]["systematic_rms_mm"]
            ax.set_title(f"{label}: systematic deviation {rms:.3f} mm", fontsize=9)
            ax.set_xlabel("x_P (mm)")
            ax.set_ylabel("angle about x_P (deg)")
    # Every map has the same colour scale: one colour bar beside them all.
    top, bottom = axes[0, -1].get_position(), axes[-1, -1].get_position()
    cax = fig.add_axes((top.x1 + 0.25 / 11, bottom.y0, 0.15 / 11, top.y1 - bottom.y0))
    fig.colorbar(sca, cax=cax, label="radius - nominal (mm)")
    return fig


def write_figures(scans: list[Scan], calib: dict[str, Any], out_dir: str | os.PathLike[str]) -> list[Path]:
    """Write the calibration figures for ``scans`` (the archives ``calib`` came from) into
    ``out_dir`` (PNG, atomically): ``calibration_profiles.png`` (:func:`profiles_figure`),
    ``calibration_centres.png`` (:func:`centres_figure`) and ``calibration_compensation.png``
    (:func:`compensation_figure`); returns the paths written."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    xs = next(s for s in scans if s.kind == "cross_section")
    return [_save(profiles_figure(xs, calib), out / "calibration_profiles.png"),
            _save(centres_figure(calib), out / "calibration_centres.png"),
            _save(compensation_figure(scans, calib), out / "calibration_compensation.png")]
