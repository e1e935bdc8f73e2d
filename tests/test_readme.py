"""The README's examples run as written: its python code blocks execute, and each command it
shows names what exists. A ``python -m aero_jax.X ARGS`` command's module runs (in-process, as
``python -m`` runs it) with ``ARGS --help``, which parses the values shown and exits before any
work starts, and lists every flag shown; a flag shown in prose is one of those commands'; pip's
extras are pyproject's, pytest's markers declared, and CI runs the README's test command. No
sentence's wording is checked."""

from __future__ import annotations

import contextlib
import io
import os
import re
import runpy
import shlex
import sys
import tomllib
import warnings
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
README = REPO / "README.md"
PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())
FENCE = re.compile(r"^```(\w*)\n(.*?)^```", flags=re.S | re.M)
FLAG = re.compile(r"(?<![\w-])--[A-Za-z][\w-]*")


def python_blocks(text: str) -> list[str]:
    return [body for lang, body in FENCE.findall(text) if lang == "python"]


def shell_lines(text: str) -> list[str]:
    """Each line of the bash and plain fenced blocks, then each inline code span (on one line)."""
    lines = [line for lang, body in FENCE.findall(text) if lang in ("", "bash", "sh") for line in body.splitlines()]
    return lines + [" ".join(span.split()) for span in re.findall(r"`([^`]+)`", FENCE.sub("", text))]


def segments(line: str) -> list[str]:
    """The commands of a shell line (split at ``&&`` and ``;``), its comment left out."""
    return [s.strip() for s in re.split(r"&&|;", line.partition(" #")[0]) if s.strip()]


def _modules(token: str) -> list[str]:
    """``aero_jax.bench|crosscheck|classical`` -> the three modules it stands for."""
    first, *others = token.split("|")
    return [first] + [f"{first.rsplit('.', 1)[0]}.{other}" for other in others]


def aero_jax_commands(text: str) -> list[tuple[str, tuple[str, ...]]]:
    """(module, arguments) of each ``python -m aero_jax.X ...`` shown; one named in a comment is
    prose, its module alone."""
    found = []
    for line in shell_lines(text):
        for segment in segments(line):
            if m := re.search(r"python -m (aero_jax[\w.|]*)(.*)", segment):
                found += [(module, tuple(m.group(2).split())) for module in _modules(m.group(1))]
        for token in re.findall(r"python -m (aero_jax[\w.|]*)", line.partition(" #")[2]):
            found += [(module, ()) for module in _modules(token)]
    return list(dict.fromkeys(found))


def _is_placeholder(arg: str) -> bool:
    return any(c in arg for c in "[]|")  # a usage line: NAME|PATH [--arms a,b] [--resume | --force]


def help_of(module: str, args: tuple[str, ...], monkeypatch) -> str:
    """``python -m MODULE ARGS --help``'s output, run in this process; it must exit 0. A usage
    line's arguments are not values: only the words before its first placeholder or flag go."""
    if any(map(_is_placeholder, args)):
        args = tuple(a for a in args[:next(i for i, a in enumerate(args) if _is_placeholder(a) or a.startswith("-"))])
    out, err, environ = io.StringIO(), io.StringIO(), dict(os.environ)
    monkeypatch.setattr(sys, "argv", [f"python -m {module}", *args, "--help"])
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # runpy: the module was imported already
            with pytest.raises(SystemExit) as exited:
                runpy.run_module(module, run_name="__main__")
    finally:
        os.environ.clear()
        os.environ.update(environ)
    shown = " ".join(["python -m", module, *args, "--help"])
    assert exited.value.code in (0, None), f"{shown}: exit {exited.value.code}\n{err.getvalue()}"
    return out.getvalue()


def test_readme_python_blocks_run():
    blocks = python_blocks(README.read_text())
    assert blocks, "the README has no python example"
    for block in blocks:
        exec(compile(block, str(README), "exec"), {})  # noqa: S102 - our own README


def test_readme_commands_name_modules_and_flags_that_exist(monkeypatch):
    text = README.read_text()
    commands = aero_jax_commands(text)
    assert commands, "the README shows no python -m aero_jax command"
    known = set()
    for module, args in commands:
        flags = set(FLAG.findall(help_of(module, args, monkeypatch)))
        missing = sorted(set(FLAG.findall(" ".join(args))) - flags)
        assert not missing, f"python -m {module} {' '.join(args)}: --help lists no {missing}"
        known |= flags
    # Flags in prose (`--set FIELD=VALUE`, a usage line's continuation) are those of a command shown.
    prose = {f for line in shell_lines(text) for s in segments(line)
             if not re.search(r"\bpip\b|\bpytest\b|\btensorboard\b", s) for f in FLAG.findall(s)}
    assert not sorted(prose - known), f"flags of no README command: {sorted(prose - known)}"


def test_the_study_command_needs_no_force():
    """``python -m aero_jax.sweep NAME`` writes ./results/NAME by default, never a committed run
    (which would refuse it without --force)."""
    from aero_jax.sweep import cli

    committed = {p.parent.resolve() for p in (REPO / "results" / "reference").rglob("manifest.json")}
    assert committed
    names = [args[0] for module, args in aero_jax_commands(README.read_text())
             if module == "aero_jax.sweep" and args and not args[0].startswith("-") and not _is_placeholder(args[0])
             and not {"--out", "--force", "--resume"} & set(args)]
    assert names, "the README shows no study command"
    for name in names:
        assert (REPO / cli.DEFAULT_RESULTS / name).resolve() not in committed, name


def test_install_and_test_commands_name_what_exists_and_ci_runs_them():
    text = README.read_text()
    commands = [s for line in shell_lines(text) for s in segments(line)]
    extras = set(PYPROJECT["project"]["optional-dependencies"])
    installs = [s for s in commands if s.startswith("pip install")]
    assert installs
    for s in installs:
        named = {e for group in re.findall(r"\.\[([^\]]*)\]", s) for e in group.split(",")}
        assert named <= extras, f"{s}: no extra {sorted(named - extras)} in pyproject.toml"
    markers = {m.split(":")[0].strip() for m in PYPROJECT["tool"]["pytest"]["ini_options"]["markers"]}
    for s in (s for s in commands if "pytest" in s):
        words = shlex.split(s)
        for i, word in enumerate(words[:-1]):
            if word == "-m" and words[i + 1] != "pytest":
                named = set(re.findall(r"\w+", words[i + 1])) - {"and", "or", "not"}
                assert named <= markers, f"{s}: no marker {sorted(named - markers)} declared"
    # CI runs the README's line that installs and tests.
    ci = (REPO / ".ci" / "run").read_text()
    test_lines = [line for line in shell_lines(text) if any(s.startswith("python -m pytest") for s in segments(line))
                  and any(s.startswith("pip install") for s in segments(line))]
    assert test_lines, "the README shows no install-and-test line"
    for line in test_lines:
        for s in segments(line):
            if s.startswith(("pip install", "python -m pytest")):
                assert s in ci, f"CI (.ci/run) does not run {s!r}"


def test_readme_links_point_at_files_that_exist():
    text = README.read_text()
    targets = {t.split("#")[0] for t in re.findall(r"\]\(([^)\s]+)\)", text) if "://" not in t}
    assert targets, "the README links to no files"
    missing = sorted(t for t in targets if t and not (README.parent / t).exists())
    assert not missing, f"README links to missing files: {missing}"
