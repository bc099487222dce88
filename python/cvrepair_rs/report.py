"""``report.html``: one self-contained file (no network, no external files) with the paper's
figures reproduced from a run and a table of the paper's reported numbers beside the run's.

Figures are matplotlib figures embedded as inline base64 PNG; styles are inline; a few lines of
inline script only mark, on load, how many figures decoded (``data-figures-loaded`` on
``<body>``), which the headless-browser test reads.
"""

from __future__ import annotations

import base64
import html
import io
import math
import os
from dataclasses import dataclass, field
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from cvrepair_rs.errors import InputError  # noqa: E402
from cvrepair_rs.io import atomic_write  # noqa: E402

#: The paper's reported figures (Sec. V), mm unless stated; None where it reports nothing.
PAPER = {
    "E_s_radius_mm": (25.1, 0.8),
    "E_i_radius_mm": (0.6, 0.08),
    "d_rc_mm": (0.6, None),
    "deviation_before_mm": (0.6, None),  # "> 0.6 mm"
    "deviation_after_mm": (0.3, None),  # "mostly at 0.3 mm"
    "marker_residual_mm": (1.25, None),
    "cut_designed_width_mm": (6.35, None),
    "cut_designed_depth_mm": (5.0, None),
    "cut_achieved_width_mm": (5.56, None),
    "cut_achieved_depth_mm": (3.48, None),
}


def figure_png_base64(fig: Figure, dpi: int = 96) -> str:
    """Render a matplotlib figure to PNG and return it base64-encoded (ASCII); closes it."""
    buf = io.BytesIO()
    # The layout is fitted once here; bbox_inches="tight" would draw every artist twice.
    fig.set_layout_engine("tight")
    fig.savefig(buf, format="png", dpi=dpi)
    plt.close(fig)
    data = buf.getvalue()
    if len(data) < 100:
        raise InputError("figure rendered to an empty PNG")
    return base64.b64encode(data).decode("ascii")


@dataclass
class _Figure:
    key: str
    title: str
    png_b64: str
    caption: str


@dataclass
class _Table:
    title: str
    header: list[str]
    rows: list[list[str]]
    note: str = ""


@dataclass
class Report:
    """An HTML report assembled from sections of figures, tables and text."""

    title: str
    subtitle: str = ""
    blocks: list[tuple[str, Any]] = field(default_factory=list)

    def heading(self, text: str) -> None:
        """Start a new section."""
        self.blocks.append(("h2", text))

    def text(self, text: str) -> None:
        """A paragraph (plain text; escaped)."""
        self.blocks.append(("p", text))

    def figure(self, key: str, title: str, fig: Figure, caption: str = "") -> None:
        """Embed a matplotlib figure (closed after rendering). ``key`` becomes the element id
        ``fig-<key>`` and must be unique."""
        if any(kind == "figure" and b.key == key for kind, b in self.blocks):
            raise InputError(f"report figure key {key!r} is used twice")
        self.blocks.append(("figure", _Figure(key, title, figure_png_base64(fig), caption)))

    def table(self, title: str, header: list[str], rows: list[list[Any]], note: str = "") -> None:
        """A table; cells are formatted with :func:`fmt`."""
        self.blocks.append(("table", _Table(title, header, [[fmt(c) for c in r] for r in rows], note)))

    @property
    def figure_keys(self) -> list[str]:
        """Keys of the embedded figures, in order."""
        return [b.key for kind, b in self.blocks if kind == "figure"]

    def render(self) -> str:
        """The whole report as one HTML string."""
        e = html.escape
        out = [
            "<!DOCTYPE html>",
            '<html lang="en"><head><meta charset="utf-8">',
            '<meta name="viewport" content="width=device-width, initial-scale=1">',
            f"<title>{e(self.title)}</title>",
            f"<style>{_CSS}</style></head>",
            f'<body data-figures="{len(self.figure_keys)}">',
            f"<header><h1>{e(self.title)}</h1><p class=sub>{e(self.subtitle)}</p></header><main>",
        ]
        for kind, b in self.blocks:
            if kind == "h2":
                out.append(f"<h2>{e(b)}</h2>")
            elif kind == "p":
                out.append(f"<p>{e(b)}</p>")
            elif kind == "figure":
                out.append(
                    f'<figure id="fig-{e(b.key)}"><img alt="{e(b.title)}" src="data:image/png;base64,{b.png_b64}">'
                    f"<figcaption><b>{e(b.title)}.</b> {e(b.caption)}</figcaption></figure>"
                )
            elif kind == "table":
                out.append(f"<table><caption>{e(b.title)}</caption><thead><tr>")
                out.extend(f"<th>{e(h)}</th>" for h in b.header)
                out.append("</tr></thead><tbody>")
                for row in b.rows:
                    out.append("<tr>" + "".join(f"<td>{e(c)}</td>" for c in row) + "</tr>")
                out.append("</tbody></table>")
                if b.note:
                    out.append(f'<p class="note">{e(b.note)}</p>')
        out.append("</main>")
        out.append(f"<script>{_SCRIPT}</script>")
        out.append("</body></html>")
        return "\n".join(out)

    def write(self, path: str | os.PathLike[str]) -> None:
        """Write the report atomically (UTF-8)."""
        with atomic_write(path, "w") as fh:
            fh.write(self.render())


_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:0;color:#1b1f24;background:#fafbfc}
header{background:#1f3b57;color:#fff;padding:18px 32px}header h1{margin:0;font-size:24px}
.sub{margin:4px 0 0;opacity:.85}main{max-width:1100px;margin:0 auto;padding:8px 32px 48px}
h2{border-bottom:2px solid #d0d7de;padding-bottom:4px;margin-top:36px}
figure{margin:18px 0;background:#fff;border:1px solid #d0d7de;border-radius:6px;padding:10px}
figure img{max-width:100%;display:block;margin:0 auto}figcaption{font-size:14px;color:#444;margin-top:6px}
table{border-collapse:collapse;margin:14px 0;background:#fff;font-size:14px;min-width:60%}
caption{text-align:left;font-weight:600;padding:4px 0}
th,td{border:1px solid #d0d7de;padding:5px 10px;text-align:left}th{background:#eef2f6}
td:not(:first-child){font-variant-numeric:tabular-nums}.note{font-size:13px;color:#555}
"""

_SCRIPT = """
window.addEventListener('load', function () {
  var imgs = Array.prototype.slice.call(document.images);
  var ok = imgs.filter(function (i) { return i.complete && i.naturalWidth > 0 && i.naturalHeight > 0; });
  document.body.setAttribute('data-figures-loaded', String(ok.length));
});
"""


def fmt(value: Any, digits: int = 4) -> str:
    """Format a table cell: numbers to ``digits`` significant figures, None as an em dash."""
    if value is None:
        return "\u2014"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            return str(value)
        if value == 0.0:
            return "0"
        return f"{value:.{digits}g}"
    return str(value)


def _pm(value: float | None, std: float | None) -> str:
    if value is None:
        return fmt(None)
    return fmt(value) if std is None else f"{fmt(value)} \u00b1 {fmt(std, 2)}"


def paper_comparison_rows(run: dict[str, Any]) -> list[list[str]]:
    """Rows (quantity, paper, this run, truth) for the figures the paper reports. ``run`` maps
    each key of :data:`PAPER` to ``{"value": float, "std": float | None, "truth": float | None}``;
    a missing key is an error (a stage that did not run must not look like a result)."""
    labels = {
        "E_s_radius_mm": "E_s radius (standard cylinder), mm",
        "E_i_radius_mm": "E_i radius (eccentricity), mm",
        "d_rc_mm": "d_rc (axis to centre line), mm",
        "deviation_before_mm": "deviation from nominal before compensation, mm",
        "deviation_after_mm": "deviation from nominal after compensation, mm",
        "marker_residual_mm": "marker-transform residual (RMS), mm",
        "cut_designed_width_mm": "one-line cut: designed width, mm",
        "cut_designed_depth_mm": "one-line cut: designed depth, mm",
        "cut_achieved_width_mm": "one-line cut: achieved width, mm (fitted: the stiffness is derived from it)",
        "cut_achieved_depth_mm": "one-line cut: achieved depth, mm (fitted: the stiffness is derived from it)",
    }
    rows = []
    for key, (pv, ps) in PAPER.items():
        if key not in run:
            raise InputError(f"report: the run has no value for {key!r}; every paper figure must be measured")
        r = run[key]
        rows.append([labels[key], _pm(pv, ps), _pm(r.get("value"), r.get("std")), fmt(r.get("truth"))])
    return rows


def loop_residual_figure(iterations: list[dict[str, Any]], tolerance_mm: float) -> Figure:
    """Max and 99th-percentile excess above nominal, measured (rescan) and true (stock), per
    iteration, with the tolerance line."""
    fig, ax = plt.subplots(figsize=(7, 3.6))
    it = [d["iteration"] for d in iterations]
    for key, label, style in (
        ("true_max_excess_mm", "true max excess (stock)", "o-"),
        ("measured_max_excess_mm", "measured max excess (rescan)", "s--"),
        ("true_max_gouge_mm", "true max gouge", "v:"),
    ):
        vals = [d.get(key) for d in iterations]
        if any(v is not None for v in vals):
            ax.plot(it, [math.nan if v is None else v for v in vals], style, label=label)
    ax.axhline(tolerance_mm, color="k", lw=1, ls="--", label=f"tolerance {tolerance_mm} mm")
    ax.set_yscale("symlog", linthresh=0.01)
    ax.set_ylim(bottom=0.0)
    ax.set_xlabel("iteration (0 = before milling)")
    ax.set_ylabel("mm")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("Repair loop residual per iteration")
    return fig


__all__ = ["Report", "PAPER", "figure_png_base64", "paper_comparison_rows", "loop_residual_figure", "fmt"]


def find_chromium() -> str | None:
    """Path of a Chromium/Chrome executable for headless checks, or None."""
    import shutil

    for name in ("chromium", "chromium-browser", "google-chrome", "chrome"):
        path = shutil.which(name)
        if path:
            return path
    return None


def browser_check(report_path: str | os.PathLike[str], screenshot_path: str | os.PathLike[str] | None = None,
                  timeout_s: float = 60.0) -> dict[str, Any]:
    """Open ``report_path`` in headless Chromium (offline, file://) and return what it saw:
    ``figures`` (declared), ``figures_loaded`` (images that decoded with a non-zero size, as
    the page's load handler counted them), ``console`` (console / JS error lines from the
    browser log) and ``screenshot`` (path, when asked). Raises :class:`InputError` when no
    Chromium is installed or it fails to run."""
    import re
    import subprocess
    import tempfile
    from pathlib import Path

    exe = find_chromium()
    if exe is None:
        raise InputError("no chromium/chrome executable found (Debian: apt-get install -y chromium)")
    url = Path(report_path).resolve().as_uri()
    with tempfile.TemporaryDirectory(prefix="cvrepair-chromium-") as profile:
        base = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-extensions",
                "--disable-dev-shm-usage", f"--user-data-dir={profile}", "--enable-logging=stderr", "--v=0",
                "--virtual-time-budget=15000"]
        try:
            dom = subprocess.run(base + ["--dump-dom", url], capture_output=True, text=True, timeout=timeout_s)
        except (OSError, subprocess.TimeoutExpired) as exc:
            raise InputError(f"chromium failed to load {report_path}: {exc}") from None
        if dom.returncode != 0 or "<body" not in dom.stdout:
            raise InputError(f"chromium failed to load {report_path} (exit {dom.returncode}): {dom.stderr[-2000:]}")
        shot = None
        if screenshot_path is not None:
            shot = Path(screenshot_path).resolve()
            subprocess.run(base + [f"--screenshot={shot}", "--window-size=1200,2400", "--hide-scrollbars", url],
                           capture_output=True, text=True, timeout=timeout_s)
            if not shot.exists() or shot.stat().st_size == 0:
                raise InputError(f"chromium did not write the screenshot {shot}")
    body = re.search(r"<body([^>]*)>", dom.stdout)
    attrs = dict(re.findall(r'([\w-]+)="([^"]*)"', body.group(1))) if body else {}
    console = [ln for ln in dom.stderr.splitlines()
               if "CONSOLE" in ln or "Uncaught" in ln or "Refused to" in ln or "net::ERR" in ln]
    return {
        "figures": int(attrs.get("data-figures", "-1")),
        "figures_loaded": int(attrs.get("data-figures-loaded", "-1")),
        "console": console,
        "dom": dom.stdout,
        "screenshot": shot,
    }


# ----------------------------------------------------------------------------- a run's figures

#: Pixels (x, arc) of an unwrapped deviation map: about the figure's rendered size.
_UNWRAPPED_PIXELS = (640, 300)


def _unwrapped(ax: Any, points_P: Any, values: Any, radius_mm: float, label: str, cmap: str = "RdBu_r",
               vmax: float | None = None) -> Any:
    import numpy as np

    points_P = np.asarray(points_P, dtype=np.float64)
    values = np.asarray(values, dtype=np.float64)
    arc = radius_mm * np.arctan2(points_P[:, 2], points_P[:, 1])
    lim = float(vmax if vmax is not None else max(np.percentile(np.abs(values), 99.5), 1e-3))
    # The points drawn as an image of per-pixel means (about the figure's own resolution):
    # the same map as a scatter of every point, at a fraction of the drawing time.
    x0, x1 = float(points_P[:, 0].min()), float(points_P[:, 0].max())
    a0, a1 = float(arc.min()), float(arc.max())
    nx, na = _UNWRAPPED_PIXELS
    ix = np.clip(((points_P[:, 0] - x0) / max(x1 - x0, 1e-9) * nx).astype(np.int64), 0, nx - 1)
    ia = np.clip(((arc - a0) / max(a1 - a0, 1e-9) * na).astype(np.int64), 0, na - 1)
    cell = ia * nx + ix
    total = np.bincount(cell, weights=values, minlength=na * nx)
    count = np.bincount(cell, minlength=na * nx)
    img = np.full(na * nx, np.nan)
    img[count > 0] = total[count > 0] / count[count > 0]
    sc = ax.imshow(img.reshape(na, nx), origin="lower", extent=(x0, x1, a0, a1), aspect="auto", cmap=cmap,
                   vmin=-lim, vmax=lim, interpolation="nearest")
    ax.set_xlabel("x_P, mm")
    ax.set_ylabel("arc R\u00b7phi, mm")
    ax.figure.colorbar(sc, ax=ax, label=label)
    return sc


def fig_calibration_profile(scan: Any, calibration: dict[str, Any]) -> Figure:
    """One cross-section profile (laser frame) with its fitted circle E_s, per station."""
    import numpy as np

    stations = calibration["stations"]
    fig, axes = plt.subplots(1, len(stations), figsize=(4 * len(stations), 3.6), squeeze=False)
    for ax, st in zip(axes[0], stations):
        k = len(st["profile_index"]) // 3
        prof = int(st["profile_index"][k])
        x, z = np.asarray(scan.x[prof], float), np.asarray(scan.z[prof], float)
        ok = np.isfinite(x) & np.isfinite(z)
        c, r = np.asarray(st["centre_L_mm"][k], float), float(st["radius_mm"][k])
        t = np.linspace(0, 2 * np.pi, 400)
        ax.plot(x[ok], z[ok], ".", ms=3, label="profile points")
        ax.plot(c[0] + r * np.cos(t), c[1] + r * np.sin(t), "-", lw=1, label=f"fit r = {r:.3f} mm")
        ax.set_aspect("equal")
        ax.set_xlim(x[ok].min() - 5, x[ok].max() + 5)
        ax.set_ylim(z[ok].min() - 5, z[ok].max() + 3)
        ax.set_title(f"station {st['station']}, profile {prof}")
        ax.set_xlabel("x_L, mm")
        ax.set_ylabel("z_L, mm")
        ax.legend(fontsize=7)
    return fig


def fig_centre_ellipse(calibration: dict[str, Any]) -> Figure:
    """The centres of the per-profile fits over a revolution (the ellipse E_i), per station."""
    import numpy as np

    fig, ax = plt.subplots(figsize=(5.2, 4.4))
    for st in calibration["stations"]:
        c = np.asarray(st["centre_L_mm"], float)
        ax.plot(c[:, 0] - c[:, 0].mean(), c[:, 1] - c[:, 1].mean(), ".", ms=3, label=f"station {st['station']}")
    ax.set_aspect("equal")
    ax.set_xlabel("x_L - mean, mm")
    ax.set_ylabel("z_L - mean, mm")
    ax.set_title("Circle centres over one revolution (E_i)")
    ax.legend(fontsize=8)
    ax.grid(True, alpha=0.3)
    return fig


def fig_compensation(scan: Any, calibration: dict[str, Any], radial_deviation: Any) -> Figure:
    """Radial deviation of the standard cylinder from its nominal radius, before (nominal
    chain) and after compensation (calibrated chain), against the stage angle."""
    import numpy as np

    mount = calibration["mounts"][scan.mount]
    r = float(calibration["radius_nominal_mm"])
    before = radial_deviation(scan, scan.T_table_laser_nominal, np.eye(4), scan.T_stage_part0_nominal, r)
    after = radial_deviation(scan, np.asarray(mount["T_table_laser"]), np.asarray(calibration["T_table_stage"]),
                             np.asarray(calibration["T_stage_part0"]), r)
    fig, ax = plt.subplots(figsize=(8, 3.6))
    for d, label in ((before, "before compensation"), (after, "after compensation")):
        th = np.asarray(scan.theta)[d["profile"]]
        sel = slice(None, None, max(1, len(th) // 20000))
        ax.plot(np.degrees(th[sel]), d["deviation"][sel], ".", ms=1.5, label=label)
    ax.set_xlabel("stage angle theta, deg")
    ax.set_ylabel("radial deviation, mm")
    ax.set_title("Standard cylinder: deviation from nominal (cross-section scan)")
    ax.legend(fontsize=8, markerscale=6)
    ax.grid(True, alpha=0.3)
    return fig


def fig_defect(points_P: Any, deviation: Any, radius_mm: float, defects: list[dict[str, Any]]) -> Figure:
    """The clay-lump pipe's signed deviation from the CAD, unwrapped, with the defects' boxes."""
    import numpy as np

    fig, ax = plt.subplots(figsize=(8, 4))
    _unwrapped(ax, points_P, deviation, radius_mm, "deviation from CAD, mm")
    for d in defects:
        c = np.asarray(d["centroid_mm"], float)
        ax.plot(c[0], radius_mm * math.atan2(c[2], c[1]), "k+", ms=12)
        ax.annotate(f"{d['kind']} {d['volume_mm3']:.0f} mm\u00b3", (c[0], radius_mm * math.atan2(c[2], c[1])), fontsize=8,
                    xytext=(6, 6), textcoords="offset points")
    ax.set_title("Defect against CAD (signed deviation, + = excess)")
    return fig


def fig_markers(handeye: dict[str, Any]) -> Figure:
    """Per-marker residual of the eye-to-hand transform."""
    import numpy as np

    res = None
    for key in ("residuals_mm", "per_marker_residual_mm", "marker_residuals_mm"):
        if key in handeye:
            res = handeye[key]
            break
    if res is None and "markers" in handeye:
        res = [m.get("residual_mm") for m in handeye["markers"]]
    if res is None:
        raise InputError(f"handeye result has no per-marker residuals (keys: {sorted(handeye)})")
    vals = np.array([np.nan if v is None else (np.linalg.norm(v) if np.ndim(v) else v) for v in res], dtype=float)
    fig, ax = plt.subplots(figsize=(7, 3.2))
    ax.bar(np.arange(len(vals)), np.nan_to_num(vals), color=["C0" if np.isfinite(v) else "C3" for v in vals])
    ax.set_xlabel("marker")
    ax.set_ylabel("residual, mm")
    ax.set_title("Eye-to-hand calibration: marker residuals")
    ax.grid(True, axis="y", alpha=0.3)
    return fig


def fig_path(points_P: Any, deviation: Any, radius_mm: float, passes: list[Any]) -> Figure:
    """The first iteration's planned passes over the unwrapped deviation map."""
    import numpy as np

    fig, ax = plt.subplots(figsize=(8, 4))
    _unwrapped(ax, points_P, deviation, radius_mm, "deviation from CAD, mm")
    layers = sorted({p.layer for p in passes})
    for ps in passes:
        pts = np.asarray(ps.points_P)
        phi = np.unwrap(np.arctan2(pts[:, 2], pts[:, 1]))
        ax.plot(pts[:, 0], radius_mm * phi, "-", lw=0.8, color=plt.cm.viridis(layers.index(ps.layer) / max(1, len(layers) - 1)))
    ax.set_title(f"Planned path, first iteration: {len(passes)} passes in {len(layers)} layer(s)")
    return fig


def fig_cut_section(truth: Any, loop: Any, x_mm: float, before_radii: Any) -> Figure:
    """Cross-section through the defect: stock before, the predicted and the true surface after
    the loop, the last rescan's points near the section, and the nominal surface."""
    import numpy as np

    st = truth.stock
    i = int(round((x_mm - st.x_range[0]) / st.dx))
    phi = st.phi
    fig, ax = plt.subplots(figsize=(8, 3.8))
    centre = np.argmax(before_radii[:, i] - truth.nominal[:, i])
    rel = (phi - phi[centre] + np.pi) % (2 * np.pi) - np.pi
    sel = np.abs(rel) < 0.8
    order = np.argsort(rel[sel])
    r0 = truth.nominal[sel, i][order]
    ax.plot(np.degrees(rel[sel][order]), before_radii[sel, i][order] - r0, "-", label="stock before")
    ax.plot(np.degrees(rel[sel][order]), st.radii[sel, i][order] - r0, "-", label="true stock after")
    pred = loop.last_prediction
    if pred is not None:
        ip = int(round((x_mm - pred.grid.x0) / pred.grid.dx))
        pr = (pred.grid.phi - phi[centre] + np.pi) % (2 * np.pi) - np.pi
        ps = np.abs(pr) < 0.8
        o = np.argsort(pr[ps])
        rn = np.interp(pr[ps][o], rel[sel][order], r0)
        ax.plot(np.degrees(pr[ps][o]), pred.radii_after[ps, ip][o] - rn, "--", label="predicted after last plan")
    if loop.last_rescan_points_P is not None:
        p = loop.last_rescan_points_P
        near = np.abs(p[:, 0] - x_mm) < 0.6
        pr = (np.arctan2(p[near, 2], p[near, 1]) - phi[centre] + np.pi) % (2 * np.pi) - np.pi
        keep = np.abs(pr) < 0.8
        ax.plot(np.degrees(pr[keep]), loop.last_rescan_deviation[near][keep], ".", ms=3, label="last rescan")
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_xlabel("angle from the defect peak, deg")
    ax.set_ylabel("height above nominal, mm")
    ax.set_title(f"The cut and the rescan: section at x = {x_mm:.1f} mm")
    ax.legend(fontsize=8)
    ax.grid(True, alpha=0.3)
    return fig


def fig_prediction_vs_rescan(loop: Any, pnominal: Any, radius_mm: float) -> Figure:
    """Paper's Fig. 12(c): rescanned minus predicted surface over the cells the last plan cut."""
    import numpy as np

    pred = loop.last_prediction
    p, dev = loop.last_rescan_points_P, loop.last_rescan_deviation
    j, i, ok = pred.grid.cells_of(p)
    sel = ok & (pred.owner[j, i] >= 0)
    diff = (pnominal[j, i] + dev - pred.radii_after[j, i])[sel]
    fig, ax = plt.subplots(figsize=(8, 4))
    if sel.any():
        _unwrapped(ax, p[sel], diff, radius_mm, "rescan - predicted, mm", vmax=0.3)
    ax.set_title("Rescanned against predicted surface, last milling iteration")
    return fig


def fig_paper_cut(cut: Any) -> Figure:
    """The reproduced one-line cut: groove profile designed against achieved."""
    import numpy as np

    fig, ax = plt.subplots(figsize=(6, 3.2))
    lat, d = np.asarray(cut.profile_lateral_mm), np.asarray(cut.profile_depth_mm)
    o = np.argsort(lat)
    ax.fill_between(lat[o], -d[o], 0, alpha=0.4, label=f"achieved {cut.achieved_width_mm:.2f} x {cut.achieved_depth_mm:.2f} mm")
    ax.plot([0, cut.designed_width_mm, cut.designed_width_mm, 0], [-cut.designed_depth_mm] * 2 + [0, 0], "k--",
            label=f"designed {cut.designed_width_mm} x {cut.designed_depth_mm} mm")
    ax.set_xlabel("across the feed, mm")
    ax.set_ylabel("depth, mm")
    ax.set_title("The paper's one-line cut, simulated (stiffness derived from this cut)")
    ax.legend(fontsize=8)
    ax.grid(True, alpha=0.3)
    return fig


def add_run_figures(r: Report, ctx: dict[str, Any], summary: dict[str, Any]) -> None:
    """Every figure of a demo run, in the paper's order (the demo's context dict)."""
    import importlib

    cal = importlib.import_module("cvrepair_rs.calibrate")
    calib = ctx["calibration"]
    cross = ctx["calib_scans"][0]
    radius = float(calib["radius_nominal_mm"])
    r.heading("Calibration (O.1, O.2)")
    r.figure("calibration-fits", "Cross-section profiles and their fitted circles", fig_calibration_profile(cross, calib),
             "one profile per station, laser frame (the paper's Fig. 9 a)")
    r.figure("centre-ellipse", "The centre ellipse E_i", fig_centre_ellipse(calib), "circle centres over a revolution")
    r.figure("compensation", "Cloud before and after compensation", fig_compensation(cross, calib, cal.radial_deviation),
             "radial deviation of the standard cylinder from its nominal radius (the paper's Fig. 9 c)")
    insp = ctx["inspection"]
    pts, dev = insp.cloud.points, insp.cloud.scalars["deviation"]
    r.heading("Defect identification (O.3)")
    r.figure("defect", "Defect against CAD", fig_defect(pts, dev, radius, insp.defects), "the paper's Fig. 10")
    r.heading("Eye-to-hand calibration and planning (O.4)")
    r.figure("markers", "Marker residuals", fig_markers(ctx["handeye"]), "the paper's Fig. 11")
    first = ctx["loop"].first_passes
    if first:
        r.figure("path", "Planned path", fig_path(pts, dev, radius, first), "first milling iteration, part frame")
    r.heading("Milling and the repair loop")
    r.figure("paper-cut", "One-line cut", fig_paper_cut(ctx["paper_cut"]), "designed against achieved (the paper's Fig. 12 a)")
    truth = ctx["stock_truth"]
    xc = float(insp.defects[0]["centroid_mm"][0]) if insp.defects else float(truth.stock.x_range[1] / 2)
    r.figure("cut-rescan", "The cut and the rescan", fig_cut_section(truth, ctx["loop"], xc, ctx["stock_before"]),
             "section through the defect (the paper's Fig. 12 b)")
    if ctx["loop"].last_prediction is not None and ctx["loop"].last_rescan_points_P is not None:
        g = ctx["loop"].last_prediction.grid
        r.figure("prediction", "Predicted against rescanned", fig_prediction_vs_rescan(ctx["loop"], ctx["nominal"](g), radius),
                 "the paper's Fig. 12 c")
    r.figure("loop-residual", "Loop residual per iteration",
             loop_residual_figure([it.to_json() for it in ctx["loop"].iterations], summary["tolerance_mm"]), "")
