"""Checkpoints of ``ftdo tune`` and ``ftdo worst-case``, and ``--resume DIR``.

While a :func:`session` is open, every run of the tuners' budget loop
(:func:`ftdo_jax.tune.optimise.run_budget`) and the worst-case ascent save
their whole state, a few seconds apart and when they stop, to
``DIR/checkpoint/NN-name.pkl`` (pickled, written to a temporary file and
moved into place with ``os.replace``): the optimiser's state (optax's Adam
moments, the ``cma`` package's ``CMAEvolutionStrategy``, the random search's
generator), the incumbents, the step and rollout counters, the history, the
curve and the tuning seconds spent. The command's options are kept in
``DIR/checkpoint/args.json`` (and its ``--config`` file in
``DIR/checkpoint/config.toml``), so ``--resume DIR`` runs the same settings
and each loop continues from its saved state: a run that ended is not run
again, the one that was interrupted goes on where it stopped. A command that
completes removes its checkpoints. With a step
budget, the resumed run ends where an uninterrupted one ends: the same
gains and history (the ``seconds`` fields aside, which time the run).
"""

from __future__ import annotations

import contextlib
import json
import os
import pickle
import re
import shutil
from pathlib import Path

from ftdo_jax.errors import ConfigError

#: The folder of the checkpoints inside the output folder.
DIRNAME = "checkpoint"
#: Seconds between two saves of a running loop (it saves also when it stops).
EVERY_S = 2.0

#: The open session (None: nothing is saved).
_active: "Checkpoint | None" = None


class Checkpoint:
    """The checkpoints of one command's run: one file per loop, in the order the
    loops run (``00-gradient``, ``01-cma``, ...)."""

    def __init__(self, folder, resume: bool = False):
        self.dir = Path(folder) / DIRNAME
        self.resume = bool(resume)
        self._n = 0

    def key(self, name: str) -> str:
        """The next loop's key (its index and name)."""
        k = f"{self._n:02d}-{re.sub(r'[^A-Za-z0-9_.=-]+', '_', name)}"
        self._n += 1
        return k

    def load(self, key: str):
        """The saved state of loop ``key``, or None (a fresh run, or none saved)."""
        path = self.dir / f"{key}.pkl"
        if not self.resume or not path.is_file():
            return None
        try:
            return pickle.loads(path.read_bytes())
        except Exception as exc:  # a checkpoint this version cannot read
            raise ConfigError("resume", str(path), f"cannot be read ({type(exc).__name__}: "
                              f"{exc}); start a new run with --out") from None

    def save(self, key: str, state: dict) -> None:
        """Save ``state`` for loop ``key`` (atomically)."""
        from ftdo_jax.study import atomic_write

        self.dir.mkdir(parents=True, exist_ok=True)
        atomic_write(self.dir / f"{key}.pkl", pickle.dumps(state, protocol=4))


def current() -> Checkpoint | None:
    """The open session's :class:`Checkpoint` (None outside a session)."""
    return _active


@contextlib.contextmanager
def session(folder, resume: bool = False):
    """Within the block, the loops save their state to ``folder``/checkpoint
    (and, with ``resume``, start from what is saved there). A block that ends
    neither interrupted (SIGINT, SIGTERM) nor by an exception removes the
    checkpoints: the run is complete, there is nothing to resume."""
    from ftdo_jax import interrupt

    global _active
    old, _active = _active, Checkpoint(folder, resume)
    try:
        yield _active
        if not interrupt.requested():
            shutil.rmtree(_active.dir, ignore_errors=True)
    finally:
        _active = old


# --------------------------------------------------------------------------- the options

#: Options that are not settings of the run (not saved, not restored).
_NOT_SAVED = ("func", "config_tables", "resume", "out", "no_progress", "parser_defaults",
              "dtype_given")


def save_args(folder, args) -> None:
    """``folder``/checkpoint/args.json: the options of ``args`` (and a copy of its
    ``--config`` file), for ``--resume``."""
    from ftdo_jax.study import atomic_write

    d = Path(folder) / DIRNAME
    d.mkdir(parents=True, exist_ok=True)
    saved = {k: v for k, v in vars(args).items() if k not in _NOT_SAVED
             and isinstance(v, (str, int, float, bool, list, type(None)))}
    if getattr(args, "config", None):
        atomic_write(d / "config.toml", Path(args.config).read_bytes())
        saved["config"] = "config.toml"
    saved["command"] = getattr(args, "command", None)
    atomic_write(d / "args.json", (json.dumps(saved, indent=1) + "\n").encode())


def resumed_args(args):
    """``args`` with the options of the run in ``args.resume`` (its
    checkpoint/args.json), and ``args.out`` its folder; ``args`` itself
    without ``--resume``.

    An option given with ``--resume`` must equal the saved one (a resumed run
    keeps its settings); ``--no-progress`` is honoured.

    Raises:
      ConfigError: no checkpoint there, another command's, or a conflict.
      FolderBusy: the run is still going.
    """
    from ftdo_jax import outdir, validate

    if not getattr(args, "resume", None):
        return args
    folder = Path(args.resume)
    path = folder / DIRNAME / "args.json"
    if not path.is_file():
        raise ConfigError("resume", str(folder), f"has no {DIRNAME}/args.json (not the "
                          f"output folder of ftdo {args.command})")
    outdir.probe(folder)
    saved = validate.read_json("resume", path)
    if not isinstance(saved, dict) or saved.get("command") != args.command:
        raise ConfigError("resume", str(path), f"is not the checkpoint of ftdo {args.command}")
    defaults = getattr(args, "parser_defaults", {}) or {}
    for k, stored in saved.items():
        if k in ("command", "config") or not hasattr(args, k):
            continue
        given = getattr(args, k)
        if given is not None and given != defaults.get(k) and given != stored:
            raise ConfigError(k.replace("_", "-"), given, f"conflicts with --resume {folder}, "
                              f"whose run has {k} = {stored!r}; omit the option (a resumed "
                              "run keeps its settings)")
    if getattr(args, "config", None) is not None and saved.get("config") is None:
        raise ConfigError("config", args.config, f"conflicts with --resume {folder}, whose run "
                          "had no --config")
    if args.out is not None and os.path.realpath(args.out) != os.path.realpath(folder):
        raise ConfigError("out", args.out, f"conflicts with --resume {folder}: a resumed run "
                          "writes to its own folder; omit --out")
    for k, v in saved.items():
        if k != "command":
            setattr(args, k, v)
    if saved.get("config"):
        args.config = str(folder / DIRNAME / saved["config"])
    args.out = str(folder)
    return args


def report_interrupted(folder, command: str) -> int:
    """After a stop request: mark ``result.json`` (``"interrupted": true``) and
    ``result.md`` in ``folder``, print one line naming the command that
    continues the run, and return the exit status (130 SIGINT, 143 SIGTERM)."""
    import signal
    import sys

    from ftdo_jax import interrupt
    from ftdo_jax.study import atomic_write

    folder = Path(folder)
    signum = interrupt.received() or signal.SIGINT
    name = signal.Signals(signum).name
    again = f"ftdo {command} --resume {folder}"
    res = folder / "result.json"
    if res.is_file():
        data = json.loads(res.read_text())
        data.update(interrupted=True, interrupted_by=name)
        atomic_write(res, (json.dumps(data, indent=2, default=float) + "\n").encode())
    md = folder / "result.md"
    if md.is_file():
        atomic_write(md, (f"**Interrupted** ({name}): partial results, the incumbents so far; "
                          f"continue with `{again}`.\n\n" + md.read_text()).encode())
    print(f"ftdo: interrupted ({name}): wrote what the run has to {folder} (marked "
          f"interrupted); continue with: {again}", file=sys.stderr)
    return interrupt.exit_status(signum)
