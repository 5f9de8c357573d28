"""``ftdo plot``: redraw a saved run from its files, without rerunning it.

What it reads, by what it finds:

- ``FILE.npz`` with ``t, q, q_ref, tau, omega, omega_hat`` (``ftdo simulate
  --out``): the four-panel trajectory figure;
- ``DIR`` with ``summary.json`` and ``samples.npz`` (``ftdo montecarlo --out``):
  the distribution of the convergence time (one figure, every controller);
- ``DIR`` with ``sweep.json`` and ``sweep.npz`` (``ftdo sweep --out``): the
  convergence-time heatmap, with T5 as a contour;
- ``DIR`` with ``result.json`` (``ftdo tune --out``): held-out cost against
  rollouts for every tuner.

``--out`` picks the file and its format by extension (.png, .pdf, .svg);
the default is ``plot.png`` beside the input (``FILE.png`` for ``FILE.npz``).
"""

from __future__ import annotations

import json
from pathlib import Path

FORMATS = (".png", ".pdf", ".svg")


def register(sub, common) -> None:
    p = sub.add_parser(
        "plot", help="redraw a saved trajectory, study, sweep or tuning run",
        description="Redraw the figure of a saved run: FILE.npz of ftdo simulate --out, or the "
                    "--out DIR of ftdo montecarlo, ftdo sweep or ftdo tune.")
    p.add_argument("path", metavar="FILE.npz|DIR", help="what to plot")
    p.add_argument("--out", metavar="FILE", help="output file, .png, .pdf or .svg "
                   "(default: beside the input)")
    p.set_defaults(func=run)


def kind_of(path: Path) -> str:
    """"trajectory", "study", "sweep" or "tuning"; ConfigError otherwise."""
    from ftdo_jax.errors import ConfigError

    if path.is_file() and path.suffix == ".npz":
        return "trajectory"
    if path.is_dir():
        if (path / "sweep.npz").is_file():
            return "sweep"
        if (path / "samples.npz").is_file() and (path / "summary.json").is_file():
            return "study"
        if (path / "result.json").is_file():
            return "tuning"
        raise ConfigError("path", str(path), "a directory must hold samples.npz + summary.json "
                          "(ftdo montecarlo), sweep.npz (ftdo sweep) or result.json (ftdo tune)")
    if not path.exists():
        raise ConfigError("path", str(path), "does not exist")
    raise ConfigError("path", str(path), "must be a .npz file of ftdo simulate --out or a "
                      "directory written by ftdo montecarlo, ftdo sweep or ftdo tune")


def default_out(path: Path, kind: str) -> Path:
    return path.with_suffix(".png") if kind == "trajectory" else path / "plot.png"


def plot(path, out=None) -> str:
    """Redraw ``path`` (see the module docstring) into ``out``; returns the file written."""
    from ftdo_jax.errors import ConfigError

    path = Path(path)
    kind = kind_of(path)
    out = Path(out) if out else default_out(path, kind)
    if out.suffix.lower() not in FORMATS:
        raise ConfigError("out", str(out), f"must end in {', '.join(FORMATS)}")
    return {"trajectory": _trajectory, "study": _study, "sweep": _sweep,
            "tuning": _tuning}[kind](path, out)


def _trajectory(path: Path, out: Path) -> str:
    from types import SimpleNamespace

    import numpy as np

    from ftdo_jax.errors import ConfigError
    from ftdo_jax.plotting import plot_trajectory

    need = ("t", "q", "q_ref", "tau", "omega", "omega_hat")
    with np.load(path) as z:
        missing = [k for k in need if k not in z.files]
        if missing:
            raise ConfigError("path", str(path), f"lacks {', '.join(missing)}: not a trajectory "
                              "of ftdo simulate --out")
        traj = SimpleNamespace(**{k: z[k] for k in need})
    return plot_trajectory(traj, out, title=path.name)


def _study(path: Path, out: Path) -> str:
    import numpy as np
    from ftdo_jax.experiments.study_plots import distribution_figure

    summary = json.loads((path / "summary.json").read_text())
    t5 = (summary.get("bounds") or {}).get("T5")
    values = {}
    with np.load(path / "samples.npz") as z:
        for name in summary["controllers"]:
            conv = z[f"{name}__convergence_time"]
            div = z[f"{name}__diverged"].astype(bool)
            values[name] = conv[~div]
    n = summary["settings"]["n"]
    return distribution_figure(values, out, quantity="convergence time", unit="s", t5=t5,
                               t_final=summary["settings"]["t_final"],
                               title=f"Convergence time (|e1| ≤ tol), {n} scenarios")


def _sweep(path: Path, out: Path) -> str:
    import numpy as np
    from ftdo_jax.experiments.sweep import sweep_figure

    report = json.loads((path / "sweep.json").read_text())
    with np.load(path / "sweep.npz") as z:
        return sweep_figure(report, {k: z[k] for k in z.files}, out)


def _tuning(path: Path, out: Path) -> str:
    from ftdo_jax.tune.cli import plot_curves

    data = json.loads((path / "result.json").read_text())
    return plot_curves(data.get("curves", {}), out, data.get("results"))


def run(args) -> int:
    written = plot(args.path, args.out)
    print(f"wrote {written}")
    return 0
