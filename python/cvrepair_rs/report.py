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
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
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
        "cut_achieved_width_mm": "one-line cut: achieved width, mm",
        "cut_achieved_depth_mm": "one-line cut: achieved depth, mm",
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
