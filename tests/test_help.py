"""Every command's help states the defaults the code uses, lists what the code
accepts, and shows no reStructuredText markup."""

import argparse
import re

import pytest

from ftdo_jax.cli import build_parser

#: Options with no default by nature: resuming, and the multi-process settings
#: (given together or not at all).
NO_DEFAULT = {"--resume", "--coordinator", "--num-processes", "--process-id"}
MARKUP = ("``", ":class:", ":func:", ":mod:", ":data:", ":meth:", ":attr:")


def _commands():
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return parser, sub


def _options(sp):
    for a in sp._actions:
        if a.option_strings and not isinstance(a, (argparse._HelpAction,
                                                   argparse._VersionAction)):
            yield a


def _help(sp, action) -> str:
    return sp._get_formatter()._expand_help(action) if action.help else ""


def _forms(value) -> set:
    """Ways a help text may write ``value``."""
    if isinstance(value, (list, tuple)):
        return {" ".join(sorted(_forms(v), key=len)[0] for v in value), str(list(value))}
    if isinstance(value, bool):
        return {str(value).lower(), str(value)}
    if isinstance(value, (int, float)):
        return {str(value), f"{value:g}"}
    return {str(value)}


def test_every_option_with_a_default_states_it():
    _, sub = _commands()
    missing = []
    for name, sp in sub.choices.items():
        for a in _options(sp):
            if isinstance(a, (argparse._StoreTrueAction, argparse._StoreFalseAction)):
                continue  # a flag: off unless given
            text = _help(sp, a)
            if a.default is not None and a.default is not argparse.SUPPRESS:
                if not any(f in text for f in _forms(a.default)):
                    missing.append(f"{name} {a.option_strings[0]}: {a.default!r} not in {text!r}")
            elif a.option_strings[0] not in NO_DEFAULT and "default" not in text \
                    and "required" not in text:
                missing.append(f"{name} {a.option_strings[0]}: no default stated in {text!r}")
    assert not missing, "\n".join(missing)


def test_no_help_page_shows_restructuredtext():
    parser, sub = _commands()
    pages = {"ftdo": parser.format_help()}
    pages.update({name: sp.format_help() for name, sp in sub.choices.items()})
    bad = {name: [m for m in MARKUP if m in text] for name, text in pages.items()}
    assert not {k: v for k, v in bad.items() if v}, bad


def test_plain_text_of_docstring_markup():
    from ftdo_jax.commands import plain_text

    assert plain_text("writes ``summary.json`` (:class:`~ftdo_jax.scenarios.ScenarioConfig`, "
                      ":func:`ftdo_jax.study.run_chunks`, :ref:`the docs <docs>`)") == (
        "writes summary.json (ScenarioConfig, ftdo_jax.study.run_chunks, the docs)")


def _option(command, flag):
    _, sub = _commands()
    sp = sub.choices[command]
    return _help(sp, next(a for a in _options(sp) if flag in a.option_strings))


def test_help_states_the_defaults_the_code_uses():
    from ftdo_jax.experiments import montecarlo, sweep
    from ftdo_jax.tune.cli import DEFAULTS as TUNE

    from ftdo_jax.controllers import CONTROLLERS

    tune = TUNE["tune"]
    assert f"default {','.join(tune['baselines'])};" in _option("tune", "--baseline")
    assert f"budget_seconds = {tune['budget_seconds']:g}" in _option("tune", "--budget-seconds")
    assert f"default {tune['steps']}" in _option("tune", "--steps")
    assert f"default {tune['seed']}" in _option("tune", "--seed")
    for command in ("simulate", "planar-example"):
        text = _option(command, "--controller")
        assert all(re.search(rf"\b{c}\b", text) for c in CONTROLLERS), (command, text)
    d = montecarlo.DEFAULTS
    for flag, want in (("--t-final", f"{d['t_final']:g}"), ("--out", d["out"]),
                       ("--seed", d["seed"]), ("--n", d["n"]), ("--chunk", d["chunk"])):
        assert f"default {want}" in _option("montecarlo", flag), flag
    assert float(re.search(r"default ([0-9.e-]+)", _option("montecarlo", "--tol"))[1]) == d["tol"]
    assert f"default {sweep.T_FINAL:g}" in _option("sweep", "--t-final")
    assert f"default {sweep.OUT}" in _option("sweep", "--out")
    assert f"default {sweep.CHUNK}" in _option("sweep", "--chunk")
    assert "default planar:3" in _option("planar-example", "--arm")


@pytest.mark.parametrize("command", ["montecarlo", "sweep", "worst-case", "tune", "simulate"])
def test_help_pages_print(command, capsys):
    from ftdo_jax.cli import main

    with pytest.raises(SystemExit) as exc:
        main([command, "--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    assert text.startswith("usage: ftdo " + command) and not any(m in text for m in MARKUP)
