"""Three-view figure of a needle shape (``needleshape sense --plot FILE.png``); needs matplotlib.

Views in the insertion frame (docs/conventions.md), all in mm: the yz plane (side view, the paper's
Fig. 9) and the xz plane (top view), whose lateral axes are stretched so that a bend of a few mm
over 100 mm shows (as in the paper's figures; the axis labels say so), and the xy plane (looking
along the insertion axis from the base) with equal scales. Ground truth, when given, is drawn as points: in-plane image truth
(z, y) in the yz view only, 3D truth in all three.
"""

from __future__ import annotations

import io
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ._io import atomic_write_bytes
from .errors import OutputError

__all__ = ["three_view_figure", "save_three_view"]

_VIEWS = (("z", "y", "side view (yz plane)"), ("z", "x", "top view (xz plane)"), ("x", "y", "end view (xy plane)"))
_AXIS = {"x": 0, "y": 1, "z": 2}


def _matplotlib():
    try:
        from matplotlib.figure import Figure
    except ImportError:
        raise OutputError("--plot needs matplotlib: pip install needleshape[plot]") from None
    return Figure


def three_view_figure(results: Sequence, truth=None, *, title: str | None = None, labels: Sequence[str] | None = None):
    """A matplotlib Figure with the three views of ``results`` (ShapeResult) and ``truth``.

    Parameters
    ----------
    results : sequence of ShapeResult
        Shapes to draw (several: e.g. one per sample; more than 8 are thinned to 8 evenly spaced).
    truth : needleshape.evaluate.Truth, optional
        Ground truth points (image (z, y) or 3D (x, y, z)), mm.
    title : str, optional
    labels : sequence of str, optional
        Legend label per shape (default ``shape``, or ``sample K``).
    """
    Figure = _matplotlib()
    results = list(results)
    pick = np.unique(np.linspace(0, len(results) - 1, min(len(results), 8)).round().astype(int))
    fig = Figure(figsize=(12, 4.2))
    axes = fig.subplots(1, 3)
    for ax, (h, v, name) in zip(axes, _VIEWS):
        for i in pick:
            r = results[i]
            p = r.positions_mm
            label = labels[i] if labels is not None else ("shape" if len(results) == 1 else f"sample {i}")
            ax.plot(p[:, _AXIS[h]], p[:, _AXIS[v]], lw=1.6, label=label)
            ax.plot(p[-1, _AXIS[h]], p[-1, _AXIS[v]], "o", ms=4, color=ax.lines[-1].get_color())
        if truth is not None:
            pts = truth.points_mm
            if truth.in_plane and (h, v) == ("z", "y"):
                ax.plot(pts[:, 0], pts[:, 1], ".", ms=4, color="tab:green", label="truth (image)")
            elif not truth.in_plane:
                ax.plot(pts[:, _AXIS[h]], pts[:, _AXIS[v]], ".", ms=4, color="tab:green", label="truth (3D)")
        ax.plot([0], [0], "k+", ms=8)  # the insertion point
        ax.set_xlabel(f"{h} [mm]")
        ax.set_ylabel(f"{v} [mm]" + (" (stretched)" if h == "z" else ""))
        ax.set_title(name, fontsize=9)
        if h != "z":
            ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, loc="best")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.subplots_adjust(left=0.06, right=0.98, bottom=0.13, top=0.86, wspace=0.3)
    return fig


def save_three_view(path: str | os.PathLike, results: Sequence, truth=None, **kwargs) -> Path:
    """Write :func:`three_view_figure` as PNG, atomically."""
    fig = three_view_figure(results, truth, **kwargs)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    return atomic_write_bytes(path, buf.getvalue())
