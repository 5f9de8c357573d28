"""Every code block of README.md and docs/*.md runs.

- ```python blocks: each runs on its own (a fresh namespace, in a temporary
  directory), so each must be self-contained;
- ```bash blocks: the ``ftdo ...`` commands of a page run in order in one
  temporary directory (through ``ftdo_jax.cli.main``, in this process), so a
  later block may plot what an earlier one wrote; each must exit 0. Any other
  command in a runnable block fails the test;
- a block right after a line ``<!-- not-run: REASON -->`` (long runs, set-up
  commands, cluster jobs, commands that need files from elsewhere) is not run,
  but its ``ftdo`` commands must parse: every page must mark such blocks;
- ```toml blocks must parse; ```text blocks and blocks without a language are
  output listings and are not run.
"""

from __future__ import annotations

import doctest
import re
import shlex
import tomllib
from pathlib import Path

import jax
import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
NOT_RUN = re.compile(r"^<!--\s*not-run:.*-->\s*$")
FENCE = re.compile(r"^```(\w*)\s*$")


def blocks(path: Path):
    """(language, first line number, code, runnable) of each fenced block."""
    out, lines = [], path.read_text().splitlines()
    i, prev = 0, ""
    while i < len(lines):
        m = FENCE.match(lines[i])
        if m:
            start, body = i + 1, []
            i += 1
            while i < len(lines) and not lines[i].startswith("```"):
                body.append(lines[i])
                i += 1
            out.append((m.group(1), start + 1, "\n".join(body), not NOT_RUN.match(prev)))
            prev = ""
        elif lines[i].strip():
            prev = lines[i].strip()
        i += 1
    return out


def commands(code: str):
    """Shell command lines of a bash block: continuations joined, comments dropped."""
    joined = code.replace("\\\n", " ")
    for line in joined.splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        yield from (part.strip() for part in line.split("&&"))


def _argv(cmd: str):
    argv = shlex.split(cmd, comments=True)
    assert argv and argv[0] == "ftdo", cmd
    return argv[1:]


def _rel(path: Path) -> str:
    return str(path.relative_to(ROOT))


PY = [pytest.param(p, ln, code, id=f"{_rel(p)}:{ln}")
      for p in PAGES for lang, ln, code, run in blocks(p) if lang == "python" and run]
BASH_PAGES = [pytest.param(p, id=_rel(p)) for p in PAGES
              if any(lang == "bash" for lang, *_ in blocks(p))]


@pytest.fixture
def keep_x64():
    x64 = jax.config.jax_enable_x64
    yield
    jax.config.update("jax_enable_x64", x64)


@pytest.mark.parametrize("path, line, code", PY)
def test_python_block_runs(path, line, code, tmp_path, monkeypatch, keep_x64):
    import sys
    import types

    monkeypatch.chdir(tmp_path)
    from ftdo_jax.controllers import CONTROLLERS

    mod = types.ModuleType("docs_block")  # a real module, so dataclasses can resolve it
    monkeypatch.setitem(sys.modules, mod.__name__, mod)
    registered = dict(CONTROLLERS)
    try:
        exec(compile(code, f"{_rel(path)}:{line}", "exec"), mod.__dict__)
    finally:  # a block may register a controller: keep it out of the other tests
        CONTROLLERS.clear()
        CONTROLLERS.update(registered)


@pytest.mark.parametrize("path", BASH_PAGES)
def test_bash_blocks_run(path, tmp_path, monkeypatch, keep_x64):
    from ftdo_jax.cli import build_parser, main

    monkeypatch.chdir(tmp_path)
    for lang, line, code, run in blocks(path):
        if lang != "bash":
            continue
        for cmd in commands(code):
            where = f"{_rel(path)}:{line}: {cmd}"
            if not cmd.startswith("ftdo"):
                assert not run, f"{where}: only ftdo commands run; mark the block not-run"
                continue
            if not run:
                try:
                    build_parser().parse_args(_argv(cmd))
                except SystemExit as exc:
                    assert exc.code == 0, where
                continue
            try:
                rc = main(_argv(cmd))
            except SystemExit as exc:  # --help, --version
                rc = exc.code
            assert rc == 0, where


def test_toml_blocks_parse():
    for p in PAGES:
        for lang, line, code, _ in blocks(p):
            if lang == "toml":
                try:
                    tomllib.loads(code)
                except tomllib.TOMLDecodeError as exc:
                    raise AssertionError(f"{_rel(p)}:{line}: {exc}") from exc


def test_every_python_and_bash_block_is_seen():
    # a fence with a typo in its language would silently not run
    langs = {lang for p in PAGES for lang, *_ in blocks(p)}
    assert langs <= {"python", "bash", "toml", "text", ""}, langs
    assert len(PY) >= 8


def test_readme_is_short_and_starts_with_the_two_setup_commands():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 200
    first = next(code for lang, _, code, _ in blocks(ROOT / "README.md"))
    assert list(commands(first)) == ["pip install .", "ftdo reproduce",
                                     "pip install '.[test]'", "pytest"]


def test_no_reference_to_missing_notes():
    for base in ("ftdo_jax", "tune", "experiments", "tests", "docs"):
        for f in (ROOT / base).rglob("*"):
            if f.suffix in (".py", ".md") and f.name != "test_docs.py":
                text = f.read_text()
                assert "NOTES.md" not in text and "docs/sections" not in text, f
    assert "NOTES.md" not in (ROOT / "README.md").read_text()


def test_version_everywhere():
    import ftdo_jax
    from ftdo_jax.cli import main

    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert meta["version"] == ftdo_jax.__version__
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0


def test_default_tune_config_is_package_data():
    from ftdo_jax.tune.cli import DEFAULTS, default_config_file, load_config

    assert default_config_file().is_file()
    assert load_config() == DEFAULTS


def test_docstring_examples():
    import ftdo_jax.gains
    import ftdo_jax.metrics

    for mod in (ftdo_jax.gains, ftdo_jax.metrics):
        res = doctest.testmod(mod, optionflags=doctest.NORMALIZE_WHITESPACE)
        assert res.failed == 0 and res.attempted > 0, mod.__name__
