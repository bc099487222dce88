"""The PNG figures the stages write: matplotlib figures drawn by Agg without pyplot.

No global figure registry to close, no GUI backend selected, and pyplot's import (about a second
on the test machine) is not paid for by a CLI run. Figures are laid out by matplotlib's
constrained layout, computed during the one draw that writes the file (``tight_layout`` would
draw the figure a second time to measure it).
"""

from __future__ import annotations

import os
from typing import Any


def agg_figure(**kwargs: Any) -> Any:
    """A ``matplotlib.figure.Figure`` with an Agg canvas (``kwargs`` go to ``Figure``, e.g.
    ``figsize`` in inches, ``layout="constrained"``)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(**kwargs)
    FigureCanvasAgg(fig)
    return fig


def save_png(fig: Any, path: str | os.PathLike[str], dpi: float | None = None) -> None:
    """Write ``fig`` as PNG with zlib level 1: the same pixels as the default level 6, encoded
    faster (identify's deviation map: 163 -> 223 kB, its 3-D view 192 -> 188 kB). ``path`` is
    written as given; wrap it in ``cvrepair_rs.io.atomic_path`` for an atomic write."""
    kwargs: dict[str, Any] = {"format": "png", "pil_kwargs": {"compress_level": 1}}
    if dpi is not None:
        kwargs["dpi"] = dpi
    fig.savefig(path, **kwargs)
