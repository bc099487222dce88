"""Figures of a calibration, after the paper's Fig. 9 (matplotlib, Agg backend, PNG).

* ``calibration_profiles.png``: scanned profiles (laser frame x_L, z_L, mm) of each
  cross-section station with their fitted circles;
* ``calibration_centres.png``: the profile centres per station (the paper's E_i), the ellipse
  fitted through them and the joint estimator's prediction, in the laser plane, mm;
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
from cvrepair_rs.io import atomic_path


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    _plt().close(fig)
    return path


def _deviation_map(ax, x_mm: np.ndarray, angle_deg: np.ndarray, dev_mm: np.ndarray):
    """Mean radial deviation (mm) per bin of the unrolled surface (x_P mm against angle about x_P
    deg), drawn as an image; empty bins stay blank."""
    if x_mm.size == 0:
        return ax.imshow(np.full((1, 1), np.nan), cmap="coolwarm", vmin=-0.8, vmax=0.8)
    x_edges = np.linspace(x_mm.min(), x_mm.max() + 1e-9, 241)
    a_edges = np.linspace(-180.0, 180.0, 181)
    total, _, _ = np.histogram2d(x_mm, angle_deg, bins=(x_edges, a_edges), weights=dev_mm)
    count, _, _ = np.histogram2d(x_mm, angle_deg, bins=(x_edges, a_edges))
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(count > 0, total / np.maximum(count, 1), np.nan)
    return ax.pcolormesh(x_edges, a_edges, mean.T, cmap="coolwarm", vmin=-0.8, vmax=0.8, shading="flat")


def write_figures(scans: list[Scan], calib: dict[str, Any], out_dir: str | os.PathLike[str]) -> list[Path]:
    """Write the calibration figures for ``scans`` (the archives ``calib`` came from) into
    ``out_dir``; returns the paths written."""
    from cvrepair_rs.calibrate import _profile_subset, radial_deviation

    plt = _plt()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    xs = next(s for s in scans if s.kind == "cross_section")
    stations = calib["stations"]
    K = len(stations)
    # (b) profiles with fitted circles
    fig, axes = plt.subplots(1, K, figsize=(4.2 * K, 4), squeeze=False)
    for k, st in enumerate(stations):
        ax = axes[0, k]
        idx = np.asarray(st["profile_index"], dtype=int)
        pick = idx[np.linspace(0, idx.size - 1, min(8, idx.size)).astype(int)]
        cen = np.asarray(st["centre_L_mm"])
        rad = np.asarray(st["radius_mm"])
        for j, row in enumerate(pick):
            ax.plot(xs.x[row], xs.z[row], "x", ms=2.5, color="tab:red", alpha=0.6, label="scanned" if j == 0 else None)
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
    fig.tight_layout()
    written.append(_save(fig, out / "calibration_profiles.png"))
    # (b, zoom) the centres of the profiles and the ellipse E_i through them
    fig, axes = plt.subplots(1, K, figsize=(4.2 * K, 4), squeeze=False)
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
    fig.tight_layout()
    written.append(_save(fig, out / "calibration_centres.png"))
    # (c) before / after compensation, unrolled, coloured by deviation
    T_ts, T_sp = np.asarray(calib["T_table_stage"]), np.asarray(calib["T_stage_part0"])
    r0 = float(calib["radius_nominal_mm"])
    fig, axes = plt.subplots(len(scans), 2, figsize=(11, 3.6 * len(scans)), squeeze=False)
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
            fig.colorbar(sca, ax=ax, label="radius - nominal (mm)")
    fig.tight_layout()
    written.append(_save(fig, out / "calibration_compensation.png"))
    return written
