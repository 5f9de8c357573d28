"""What the ``ftdo`` commands share: the argument parser and its loop options,
the closed-loop settings they resolve from ``--config`` and the command line,
and the XLA settings per command.

The commands (:mod:`ftdo_jax.cli`, :mod:`ftdo_jax.experiments`,
:mod:`ftdo_jax.tune`) import this module; it imports none of them.
"""

from __future__ import annotations

import argparse
import os
import re
import sys

from ftdo_jax.runtime import configure_compile_cache, configure_xla


def tables(args) -> dict | None:
    """The config tables the commands add (``args.config_tables``, which
    :func:`ftdo_jax.cli.build_parser` sets), for ``load_toml``."""
    return getattr(args, "config_tables", None)


def setup_dtype(dtype: str) -> None:
    """float64 (the CLI's default) turns on jax_enable_x64; float32 leaves it off."""
    import jax

    jax.config.update("jax_enable_x64", dtype == "float64")


#: reStructuredText markup of the docstrings that serve as help pages.
_ROLE_TITLE = re.compile(r":[a-z]+:`([^`<]*?)\s*<[^`>]*>`")  # :role:`title <target>`
_ROLE = re.compile(r":[a-z]+:`(~?)([^`]+)`")                 # :role:`target`, :role:`~a.b.C`
_LITERAL = re.compile(r"``([^`]+)``")


def plain_text(text: str | None) -> str | None:
    """``text`` (a docstring used as a help page) with its reStructuredText as
    plain text: double-backquoted literals lose their backquotes, ``:class:``
    and the other roles give their target (``~a.b.C``: C), a role with a title
    (``title <target>``) its title."""
    if not text:
        return text
    text = _ROLE_TITLE.sub(r"\1", text)
    text = _ROLE.sub(lambda m: m.group(2).rsplit(".", 1)[-1] if m.group(1) else m.group(2), text)
    return _LITERAL.sub(r"\1", text)


def plain_help(parser: argparse.ArgumentParser) -> None:
    """:func:`plain_text` on a parser's description, epilog and option help,
    and on those of its subcommands (the ``ftdo`` parser calls it once)."""
    parser.description = plain_text(parser.description)
    parser.epilog = plain_text(parser.epilog)
    for action in parser._actions:
        if isinstance(action.help, str):
            action.help = plain_text(action.help)
        if isinstance(action, argparse._SubParsersAction):
            for choice in action._choices_actions:
                choice.help = plain_text(choice.help)
            for sub in dict.fromkeys(action.choices.values()):
                plain_help(sub)


def controller_help() -> str:
    """``--controller``'s help: the default and every registered controller."""
    from ftdo_jax.controllers import CONTROLLERS

    return f"controller (default bfttc_ftdo); one of {', '.join(CONTROLLERS)}"


class Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line on stderr (exit status 2)."""

    def error(self, message):
        print(f"ftdo: error: {' '.join(message.split())} (see {self.prog} --help)",
              file=sys.stderr)
        sys.exit(2)


def common_parser() -> argparse.ArgumentParser:
    """Options shared by the subcommands that run the closed loop."""
    p = Parser(add_help=False)
    p.add_argument("--dtype", choices=("float64", "float32"), default=None,
                   help="floating-point precision (default: [simulation] dtype of --config, "
                        "else float64)")
    return p


def add_loop_options(p: argparse.ArgumentParser, *, t_final: float | None = 5.0,
                     arm: str = "two_link") -> None:
    """Options that describe one closed loop (controller, arm, gains, steps);
    ``t_final`` and ``arm`` are the command's defaults (``arm`` is set with
    ``p.set_defaults(arm=...)`` when it is not two_link)."""
    p.add_argument("--config", metavar="FILE.toml", help="read settings from a TOML file; "
                   "command-line options override it (default: none)")
    p.add_argument("--controller", help=controller_help())
    p.add_argument("--arm", help=f"arm model (default {arm}): two_link, planar:N, ur5, panda "
                   "(pip install 'ftdo-jax[robots]'), FILE.urdf, FILE.xml (MJCF) or FILE.toml")
    p.add_argument("--gains", metavar="FILE", help="gains from a JSON (ftdo tune) or TOML file "
                   "(default: the controller's own defaults; a gain the file does not set "
                   "keeps its default, and a warning names it)")
    if t_final is not None:
        p.add_argument("--t-final", type=float, help=f"horizon in seconds (default {t_final})")
    p.add_argument("--dt", type=float, help="RK4 step in seconds (default 1e-3)")
    p.add_argument("--eps", type=float, help="signed-power regularisation; 0 = exact paper form "
                   "(default 1e-4)")
    add_control_options(p)


#: ``--flag`` -> :class:`~ftdo_jax.sampled.ControlConfig` field (the ``[control]`` keys).
CONTROL_FLAGS = {"control_period": "period", "delay_ticks": "delay_ticks",
                 "encoder_counts": "encoder_counts", "velocity": "velocity",
                 "velocity_cutoff_hz": "velocity_cutoff_hz", "torque_limit": "torque_limit",
                 "observer_torque": "observer_torque"}


def add_control_options(p: argparse.ArgumentParser) -> None:
    """The sampled controller's options (a ``[control]`` table in ``--config`` sets
    them too; options override it). Without ``--control-period`` the loop is the
    paper's continuous one."""
    from ftdo_jax.sampled import ControlConfig

    d = ControlConfig()  # the defaults, stated from the one place that defines them
    g = p.add_argument_group("sampled-data control (docs/sampled.md)")
    g.add_argument("--control-period", type=float, metavar="S",
                   help="the controller's tick [s], a whole multiple of the plant step dt (default: none, "
                        "the continuous loop)")
    g.add_argument("--delay-ticks", type=int, metavar="K",
                   help=f"torque computed at a tick is applied K ticks later (default {d.delay_ticks})")
    g.add_argument("--encoder-counts", type=int, metavar="N",
                   help="the law sees q rounded to 2π/N (default: exact angles)")
    g.add_argument("--velocity", choices=("true", "difference", "filtered"),
                   help="the law's q̇: the true one, the backward difference of the measured "
                        f"angles, or that difference low-passed (default {d.velocity})")
    g.add_argument("--velocity-cutoff-hz", type=float, metavar="HZ",
                   help=f"cut-off of --velocity filtered (default {d.velocity_cutoff_hz:g})")
    g.add_argument("--torque-limit", type=float, metavar="NM",
                   help="|τ| limit on the applied torque [N m] (default: none)")
    g.add_argument("--observer-torque", choices=("applied", "commanded"),
                   help="the torque the FTDO integrates: the applied one (anti-windup) or the "
                        f"law's own (default {d.observer_torque})")


def resolve_control(args, table: dict | None, dt: float):
    """The :class:`~ftdo_jax.sampled.ControlConfig` of ``[control]`` and the options
    (None: the continuous loop), checked against the plant step ``dt``."""
    from ftdo_jax.sampled import ControlConfig

    d = dict(table or {})
    for flag, key in CONTROL_FLAGS.items():
        v = getattr(args, flag, None)
        if v is not None:
            d[key] = v
    if not d:
        return None
    control = ControlConfig.from_dict(d)
    if not control.sampled:
        return None
    control.ticks(dt)
    return control


class LoopSettings(dict):
    """Resolved settings of one closed loop (a dict with attribute access)."""

    __getattr__ = dict.__getitem__


def resolve_loop(args, *, t_final_default: float = 5.0) -> LoopSettings:
    """Merge defaults, ``--config`` and command-line options into pytrees, checked.

    Everything is validated here, before anything runs: types and finiteness,
    per-joint shapes against the arm's joint count (defaults are put on the
    arm's joints; values the user gives must fit exactly), a whole number of
    RK4 steps within the step limit, and RK4 stability of the gains.
    """
    from ftdo_jax import validate
    from ftdo_jax.config import (
        arm_from_spec,
        controller_gains,
        disturbance_from_table,
        load_gains_file,
        load_toml,
        reference_from_table,
    )
    from ftdo_jax.controllers import get_controller
    from ftdo_jax.errors import ConfigError
    from ftdo_jax.gains import gains_from_dict
    from ftdo_jax.powers import DEFAULT_EPS
    from ftdo_jax.reference import check_reference, default_reference
    from ftdo_jax.stability import check_stable_dt

    cfg = load_toml(args.config, tables(args)) if getattr(args, "config", None) else {}
    sim = dict(cfg.get("simulation", {}))
    pick = lambda name, default: (  # noqa: E731
        getattr(args, name) if getattr(args, name, None) is not None else sim.get(name, default)
    )
    controller = get_controller(validate.string("controller", pick("controller", "bfttc_ftdo")))
    arm_spec = getattr(args, "arm", None)
    if arm_spec is not None and not str(arm_spec).strip():
        raise ConfigError("arm", arm_spec, "must name an arm: two_link, planar:N, ur5, panda, FILE.urdf, FILE.xml or FILE.toml")
    if arm_spec and arm_spec.endswith(".toml"):
        arm_table = load_toml_arm(arm_spec, tables(args))
        arm = arm_from_spec(arm_table.pop("kind", "two_link"), arm_table)
    else:
        arm = arm_from_spec(arm_spec or "two_link", cfg.get("arm"))
    n = arm.n_joints
    base = controller.gains_type()
    if n != 2 and hasattr(base, "for_joints"):
        base = base.for_joints(n)  # the defaults follow the arm; given values must fit it
    plain, per_controller = gains_sources(getattr(args, "gains", None))
    gains_file = per_controller.get(controller.name, plain)
    if gains_file:
        gains = load_gains_file(gains_file, base, controller.name)
    elif "gains" in cfg:
        if not cfg["gains"]:
            validate.warn("[gains] is empty: running the controller's default gains")
        gains = gains_from_dict(controller_gains(cfg["gains"], controller.name), base)
    else:
        gains = base
    gains = controller.gains_for(gains, n)
    if "reference" in cfg:
        reference = check_reference(reference_from_table(cfg["reference"]), n)
    else:
        own = default_reference(arm)  # an arm with a home pose has its own
        reference = None if n == 2 and own is None else check_reference(own, n)
    t_final = pick("t_final", t_final_default)
    dt = pick("dt", 1e-3)
    eps = validate.eps(pick("eps", DEFAULT_EPS))
    n_steps = validate.steps(t_final, dt)
    dtype = getattr(args, "dtype", None) or "float64"
    validate.check_float32_steps(n_steps, dtype, t_final)
    control = resolve_control(args, cfg.get("control"), float(dt))
    if control is None:  # a sampled loop's stability is what the run shows
        check_stable_dt(gains, float(dt), eps)
    return LoopSettings(
        controller=controller.name, arm=arm, gains=gains, t_final=float(t_final),
        dt=float(dt), eps=float(eps), n_steps=n_steps,
        reference=reference,
        disturbance=disturbance_from_table(cfg.get("disturbance")) if "disturbance" in cfg else None,
        sim=sim, control=control,
    )


def gains_sources(value) -> tuple[str | None, dict]:
    """``--gains`` as given: (FILE for every controller or None, {NAME: FILE}).

    ``value`` is None, one string or a list of them (``--gains`` repeated);
    each is ``FILE`` (every controller of the run) or ``NAME=FILE`` (controller
    NAME only, which wins over a plain FILE). A NAME that is no registered
    controller, a controller named twice and two plain files raise ConfigError.
    """
    from ftdo_jax.controllers import CONTROLLERS
    from ftdo_jax.errors import ConfigError

    values = [] if value is None else [value] if isinstance(value, str) else list(value)
    plain, per = None, {}
    for v in values:
        name, sep, path = str(v).partition("=")
        if sep and not os.path.exists(str(v)):
            if name not in CONTROLLERS:
                raise ConfigError("gains", v, f"names no controller ({name!r}); allowed: FILE "
                                  f"or NAME=FILE with NAME one of {', '.join(CONTROLLERS)}")
            if name in per:
                raise ConfigError("gains", v, f"gives {name} a second gains file "
                                  f"({per[name]}); allowed: one NAME=FILE per controller")
            if not path:
                raise ConfigError("gains", v, "names no file; allowed: NAME=FILE")
            per[name] = path
        elif plain is not None:
            raise ConfigError("gains", v, f"is a second plain gains file (after {plain}); "
                              "allowed: one FILE for every controller, and NAME=FILE per controller")
        else:
            plain = str(v)
    return plain, per


def load_toml_arm(path, tables_=None) -> dict:
    """The ``[arm]`` table of an arm file (``tables_``: the tools' tables it may hold)."""
    from ftdo_jax.config import load_toml

    data = load_toml(path, tables_)
    return dict(data.get("arm", {}))


#: The commands whose programs run on one device (single rollouts, small
#: batches, the tuner's sequential gradient steps): one host device whose
#: programs each run on one thread (``configure_xla(threads=1)``; the
#: ``ftdo_jax.runtime`` docstring says why). The others (studies, sweeps and
#: the benchmark) get one host device per CPU core.
ONE_THREAD_COMMANDS = frozenset({"simulate", "bounds", "reproduce", "planar-example", "tune",
                                 "worst-case", "plot"})


#: The commands that compile every program afresh: the benchmark times compiles.
#: The others keep their compiled programs in JAX's persistent compilation
#: cache (``ftdo_jax.runtime.configure_compile_cache``).
UNCACHED_COMMANDS = frozenset({"bench"})


def configure_runtime(command, environ=None, *, cache: bool = True) -> str:
    """XLA's settings for ``command`` (:data:`ONE_THREAD_COMMANDS` or one host
    device per core, and ``ftdo``'s CPU preset) and, with ``cache`` and unless
    it is one of :data:`UNCACHED_COMMANDS`, the persistent compilation cache,
    in ``environ`` (default ``os.environ``) before anything starts JAX's
    backend. Returns the new ``XLA_FLAGS``."""
    environ = os.environ if environ is None else environ
    if cache and command is not None and command not in UNCACHED_COMMANDS:
        configure_compile_cache(environ)
    if command in ONE_THREAD_COMMANDS:
        return configure_xla(host_devices=1, threads=1, environ=environ)
    return configure_xla(host_devices=0, environ=environ)
