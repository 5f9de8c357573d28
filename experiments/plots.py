"""Small plotting helpers shared by the experiments (matplotlib, Agg, PNG).

A figure is described as rows of lines; each row is drawn twice, over the
whole horizon (left) and over the first ``zoom`` seconds (right), so the
transient and the steady state are both readable.
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import numpy as np


class Line(NamedTuple):
    """One curve: y over the figure's time axis, its legend label and style."""

    y: np.ndarray
    label: str
    style: dict = {}


class Row(NamedTuple):
    """One row of panels: its y-axis label and its lines; ``log`` plots |y| on a log axis."""

    ylabel: str
    lines: Sequence[Line]
    log: bool = False


def pyplot():
    """matplotlib.pyplot on the Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def draw_row(ax, t, row: Row, t_max: float | None = None) -> None:
    """Draw ``row`` on ``ax`` for t ≤ ``t_max`` (all samples when None)."""
    t = np.asarray(t)
    sel = slice(None) if t_max is None else t <= t_max
    for line in row.lines:
        y = np.asarray(line.y)[sel]
        if row.log:
            y = np.maximum(np.abs(y), 1e-12)
        ax.plot(t[sel], y, label=line.label, **dict(line.style))
    if row.log:
        ax.set_yscale("log")
    ax.set_ylabel(row.ylabel)
    ax.grid(alpha=0.3)


def full_and_zoom(t, rows: Sequence[Row], *, zoom: float, title: str = "",
                  marks: Sequence[tuple[float, str]] = ()):
    """A figure with one row per ``rows``: full horizon left, first ``zoom`` s right.

    ``marks`` are (time, label) pairs drawn as dotted vertical lines (e.g. T5).
    """
    plt = pyplot()
    n = len(rows)
    fig, axes = plt.subplots(n, 2, figsize=(12, 3.1 * n + 0.6), squeeze=False,
                             gridspec_kw={"width_ratios": (1.6, 1.0)})
    for i, row in enumerate(rows):
        draw_row(axes[i, 0], t, row)
        draw_row(axes[i, 1], t, row, t_max=zoom)
        axes[i, 1].set_xlim(0.0, zoom)
        for k, (t_mark, label) in enumerate(marks):
            for ax in axes[i]:
                ax.axvline(t_mark, color="k", ls=(0, (1, 1 + k)), lw=1, label=label)
        axes[i, 0].legend(fontsize=8, ncol=2, loc="best")
    axes[0, 0].set_title("whole run")
    axes[0, 1].set_title(f"first {zoom:g} s")
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def save(fig, path, dpi: int = 110) -> str:
    """Write ``fig`` as a PNG at ``path`` and close it."""
    fig.savefig(path, dpi=dpi)
    pyplot().close(fig)
    return str(path)
