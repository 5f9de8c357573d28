"""Figures of Monte Carlo studies and initial-state sweeps (matplotlib, Agg).

Every function takes per-controller NumPy arrays and a path, draws one figure
and returns the path. Several controllers share each figure.
"""

from __future__ import annotations

import numpy as np

COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown")


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def distribution_figure(values: dict, path, *, quantity: str, unit: str, t5: float | None = None,
                        t_final: float | None = None, log: bool = False, title: str = ""):
    """Histogram and empirical CDF of one metric for each controller.

    ``values[controller]`` holds the non-diverged samples; +inf entries (not
    converged by ``t_final``) are counted in the legend and put in the ECDF at
    its right end, so the curve ends below 1 by their share.
    """
    plt = _plt()
    fig, (ax_h, ax_c) = plt.subplots(1, 2, figsize=(11, 4))
    finite_all = np.concatenate([v[np.isfinite(v)] for v in values.values()] or [np.zeros(1)])
    if finite_all.size == 0:
        finite_all = np.zeros(1)
    lo, hi = float(finite_all.min()), float(finite_all.max())
    if log and lo > 0:
        bins = np.geomspace(lo, hi if hi > lo else lo * 10, 60)
    else:
        bins = np.linspace(lo, hi if hi > lo else lo + 1, 60)
    for (name, v), color in zip(values.items(), COLORS, strict=False):
        fin = v[np.isfinite(v)]
        n_inf = int(v.size - fin.size)
        label = f"{name} (n = {v.size}" + (f", {n_inf} not converged" if n_inf else "") + ")"
        ax_h.hist(fin, bins=bins, histtype="step", color=color, label=label, linewidth=1.4)
        ecdf_v = np.where(np.isfinite(v), v, np.inf)
        srt = np.sort(ecdf_v)
        y = np.arange(1, srt.size + 1) / max(srt.size, 1)
        ok = np.isfinite(srt)
        ax_c.step(srt[ok], y[ok], where="post", color=color, label=name)
    for ax in (ax_h, ax_c):
        if t5 is not None:
            ax.axvline(t5, color="k", linestyle="--", linewidth=1, label=f"T5 = {t5:.3g} s")
        if log:
            ax.set_xscale("log")
        ax.set_xlabel(f"{quantity} [{unit}]")
        ax.grid(alpha=0.3)
    ax_h.set_ylabel("samples")
    ax_c.set_ylabel("fraction of samples ≤ x")
    ax_c.set_ylim(0, 1.02)
    ax_h.legend(fontsize=8)
    ax_c.legend(fontsize=8, loc="lower right")
    fig.suptitle(title or quantity)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)


def scatter_figure(x: dict, y: dict, path, *, xlabel: str, ylabel: str, t5: float | None = None,
                   title: str = ""):
    """Scatter of ``y[c]`` against ``x[c]`` for each controller (+inf y drawn at the top)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4.5))
    fin_all = np.concatenate([v[np.isfinite(v)] for v in y.values()] or [np.zeros(1)])
    top = float(fin_all.max()) * 1.05 if fin_all.size else 1.0
    for (name, xv), color in zip(x.items(), COLORS, strict=False):
        yv = y[name]
        inf = ~np.isfinite(yv)
        ax.scatter(xv[~inf], yv[~inf], s=4, alpha=0.4, color=color, label=name)
        if inf.any():
            ax.scatter(xv[inf], np.full(inf.sum(), top), s=8, marker="^", color=color,
                       label=f"{name}: not converged ({int(inf.sum())})")
    if t5 is not None:
        ax.axhline(t5, color="k", linestyle="--", linewidth=1, label=f"T5 = {t5:.3g} s")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, markerscale=3)
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)


def heatmap_figure(q1, q2, grids: dict, path, *, t5: float | None = None, t_final: float,
                   title: str = ""):
    """Convergence time over a grid of initial angles, one panel per controller.

    ``grids[c]`` has shape (len(q2), len(q1)). The colour scale spans the
    finite values of all panels (so that small differences show); +inf (not
    converged) and diverged cells are drawn in the colour map's "over" colour
    (red). Where the grid crosses T5, the level T5 is drawn as a white
    contour; otherwise each panel's title says on which side of T5 all its
    cells lie.
    """
    plt = _plt()
    k = len(grids)
    fig, axes = plt.subplots(1, k, figsize=(5.2 * k + 1, 4.4), squeeze=False)
    finite = np.concatenate([g[np.isfinite(g)].ravel() for g in grids.values()] or [np.zeros(1)])
    if finite.size == 0:
        finite = np.array([0.0, float(t_final)])
    vmin, vmax = float(finite.min()), float(finite.max())
    if vmax - vmin < 1e-12:
        vmin, vmax = vmin - 0.5e-3, vmax + 0.5e-3
    cmap = plt.get_cmap("viridis").with_extremes(over="tab:red")
    im = None
    for ax, (name, g) in zip(axes[0], grids.items(), strict=False):
        fin = np.isfinite(g)
        shown = np.where(fin, g, vmax * 10 + 1)
        im = ax.pcolormesh(q1, q2, shown, cmap=cmap, vmin=vmin, vmax=vmax, shading="nearest")
        note = ""
        if t5 is not None:
            if (shown > t5).any() and (shown < t5).any() and min(g.shape) > 1:
                cs = ax.contour(q1, q2, np.minimum(shown, 10 * max(t5, vmax)), levels=[t5],
                                colors="w", linewidths=1.8)
                ax.clabel(cs, fmt={t5: "T5"}, fontsize=8)
                note = f", white: T5 = {t5:.3g} s"
            elif (shown <= t5).all():
                note = f", all < T5 = {t5:.3g} s"
            else:
                note = f", all > T5 = {t5:.3g} s"
        ax.set_xlabel("q1(0) [rad]")
        ax.set_ylabel("q2(0) [rad]")
        ax.set_title(f"{name}: {np.min(g[fin]) if fin.any() else float('nan'):.3g} … "
                     f"{np.max(g[fin]) if fin.any() else float('nan'):.3g} s"
                     + (f", {int((~fin).sum())} not converged" if (~fin).any() else "") + note,
                     fontsize=9)
    cb = fig.colorbar(im, ax=axes[0].tolist(), extend="max")
    label = "convergence time [s]; red: not converged or diverged"
    if t5 is not None and vmin <= t5 <= vmax:
        cb.ax.axhline(t5, color="k", linewidth=2.5)
        cb.ax.axhline(t5, color="w", linewidth=1)
        label += f"\nblack/white line: the bound T5 = {t5:.3g} s"
    cb.set_label(label, fontsize=8)
    fig.suptitle(title)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return str(path)


def metric_heatmap(x, y, grids: dict, path, *, xlabel: str, ylabel: str, label: str,
                   title: str = ""):
    """A metric over a two-dimensional grid, one panel per controller.

    ``grids[c]`` has shape (len(y), len(x)). ``x`` and ``y`` are numbers (a
    grid of values) or strings (one labelled column or row per entry, e.g.
    controller periods and delays); small grids print each cell's value. The
    colour scale spans the finite values of all panels, logarithmic when they
    are positive and span more than two decades; +inf (diverged, or not
    converged) is drawn in the colour map's "over" colour (red).
    """
    from matplotlib.colors import LogNorm, Normalize

    plt = _plt()
    k = len(grids)
    categorical = isinstance(x[0], str)
    xs = np.arange(len(x)) if categorical else np.asarray(x, float)
    ys = np.arange(len(y)) if categorical else np.asarray(y, float)
    fig, axes = plt.subplots(1, k, figsize=(5.2 * k + 1, 4.4), squeeze=False)
    finite = np.concatenate([g[np.isfinite(g)].ravel() for g in grids.values()])
    if finite.size == 0:
        finite = np.array([0.0, 1.0])
    vmin, vmax = float(finite.min()), float(finite.max())
    if vmax - vmin < 1e-12 * max(1.0, abs(vmax)):
        vmin, vmax = vmin - 0.5e-3 * max(1.0, abs(vmin)), vmax + 0.5e-3 * max(1.0, abs(vmax))
    log = vmin > 0 and vmax / vmin > 100
    norm = LogNorm(vmin, vmax) if log else Normalize(vmin, vmax)
    cmap = plt.get_cmap("viridis").with_extremes(over="tab:red")
    im = None
    for ax, (name, g) in zip(axes[0], grids.items(), strict=False):
        fin = np.isfinite(g)
        shown = np.where(fin, g, vmax * 10 + 1)
        im = ax.pcolormesh(xs, ys, shown, cmap=cmap, norm=norm, shading="nearest")
        if categorical:
            ax.set_xticks(xs, list(x))
            ax.set_yticks(ys, list(y))
        if g.size <= 150:
            for (i, j), v in np.ndenumerate(g):
                dark = np.isfinite(v) and norm(v) < 0.6  # white text on the dark colours
                ax.text(xs[j], ys[i], f"{v:.3g}" if np.isfinite(v) else "inf", ha="center",
                        va="center", fontsize=7, color="w" if dark else "k")
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.set_title(f"{name}: {np.min(g[fin]) if fin.any() else float('nan'):.3g} … "
                     f"{np.max(g[fin]) if fin.any() else float('nan'):.3g}"
                     + (f", {int((~fin).sum())} inf" if (~fin).any() else ""), fontsize=9)
    cb = fig.colorbar(im, ax=axes[0].tolist(), extend="max")
    cb.set_label(f"{label}; red: diverged (or not converged)", fontsize=8)
    fig.suptitle(title)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return str(path)
