"""The README's and the user guide's examples run as written: their python code blocks execute,
and each command they show names what exists. A ``python -m aero_jax.X ARGS`` command's module
runs (in-process, as ``python -m`` runs it) with ``ARGS --help``, which parses the values shown
and exits before any work starts, and lists every flag shown; a flag shown in prose is one of
those commands'; an ``aero-jax`` command names a command of the console script; pip's extras are
pyproject's, pytest's markers declared, and CI runs the README's test command. No sentence's
wording is checked.

The pages are ``README.md`` and every ``docs/**/*.md``. A python block right after a line
``<!-- test: slow (REASON) -->`` runs only in the full tier, one after ``<!-- test: skip
(REASON) -->`` never (a fragment, a device, a long run); the reason is shown. A block shown on
several pages runs once."""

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
GUIDE = sorted((REPO / "docs").rglob("*.md"))
PAGES = [README, *GUIDE]
PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())
FENCE = re.compile(r"^```(\w*)\n(.*?)^```", flags=re.S | re.M)
FLAG = re.compile(r"(?<![\w-])--[A-Za-z][\w-]*")
MARK = re.compile(r"<!--\s*test:\s*(slow|skip)\s*\((.+?)\)\s*-->\s*\Z", flags=re.S)
"""A test marker: the last thing before a fence, its kind and its reason."""


def _name(page: Path) -> str:
    return page.relative_to(REPO).as_posix()


def _all_text() -> str:
    return "\n".join(page.read_text(encoding="utf-8") for page in PAGES)


def python_blocks(text: str) -> list[str]:
    return [body for lang, body in FENCE.findall(text) if lang == "python"]


def marked_python_blocks(text: str) -> list[tuple[str, str | None, str]]:
    """(body, "slow" | "skip" | None, reason) of each python block, with the marker before it."""
    found = []
    for m in FENCE.finditer(text):
        if m.group(1) == "python":
            mark = MARK.search(text[max(0, m.start() - 300) : m.start()])
            found.append((m.group(2), *(mark.groups() if mark else (None, ""))))
    return found


def _block_params():
    seen, params = set(), []
    for page in PAGES:
        for i, (body, kind, reason) in enumerate(marked_python_blocks(page.read_text(encoding="utf-8"))):
            if body in seen:
                continue  # the same example on another page ran already
            seen.add(body)
            marks = {"slow": [pytest.mark.slow], "skip": [pytest.mark.skip(reason=reason)]}.get(kind, [])
            params.append(pytest.param(_name(page), body, id=f"{_name(page)}[{i}]", marks=marks))
    return params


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


PLACEHOLDER_WORD = re.compile(r"[A-Z][A-Z0-9_]*(?:[:=.][A-Za-z0-9_.]*)*")
"""An argument that stands for a value: DIR, N, HOST:PORT, FIELD=VALUE, DIR..."""


def _is_placeholder(arg: str) -> bool:
    # a usage line: NAME|PATH [--arms a,b] [--resume | --force]; or a value's name: --seed S
    return any(c in arg for c in "[]|") or bool(PLACEHOLDER_WORD.fullmatch(arg))


def help_of(module: str, args: tuple[str, ...], monkeypatch) -> str:
    """``python -m MODULE ARGS --help``'s output, run in this process; it must exit 0. A usage
    line's arguments are not values: only the words before its first placeholder or flag go."""
    if any(map(_is_placeholder, args)):
        args = tuple(a for a in args[: next(i for i, a in enumerate(args) if _is_placeholder(a) or a.startswith("-"))])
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


def test_the_pages_have_python_examples():
    assert python_blocks(README.read_text(encoding="utf-8")), "the README has no python example"
    assert len(_block_params()) >= 3, "the guide's python examples were not found"


@pytest.mark.parametrize(("page", "block"), _block_params())
def test_python_blocks_run(page, block, tmp_path, monkeypatch):
    # In a directory of its own, so that what an example writes (aero_jax.save(..., "runs/mine"))
    # lands there and not in the checkout; results/ is linked in for the examples that read the
    # committed references by their relative path.
    (tmp_path / "results").symlink_to(REPO / "results")
    monkeypatch.chdir(tmp_path)
    exec(compile(block, page, "exec"), {})  # noqa: S102 - our own documentation


def test_a_marker_marks_the_next_block_only():
    text = "a\n<!-- test: skip (a fragment) -->\n```python\nx\n```\n\n```python\ny\n```\n"
    assert marked_python_blocks(text) == [("x\n", "skip", "a fragment"), ("y\n", None, "")]


def test_commands_name_modules_and_flags_that_exist(monkeypatch):
    known, shown_prose = set(), {}
    helps: dict[tuple[str, tuple[str, ...]], set[str]] = {}
    for page in PAGES:
        text = page.read_text(encoding="utf-8")
        for module, args in aero_jax_commands(text):
            if (module, args) not in helps:
                helps[(module, args)] = set(FLAG.findall(help_of(module, args, monkeypatch)))
            missing = sorted(set(FLAG.findall(" ".join(args))) - helps[(module, args)])
            assert not missing, f"{_name(page)}: python -m {module} {' '.join(args)}: --help lists no {missing}"
            known |= helps[(module, args)]
        # Flags in prose (`--set FIELD=VALUE`, a usage line's continuation) are those of a command shown.
        for line in shell_lines(text):
            for s in segments(line):
                if not re.search(r"\bpip\b|\bpytest\b|\btensorboard\b|\bmkdocs\b|^aero-jax\b", s):
                    for flag in FLAG.findall(s):
                        shown_prose.setdefault(flag, _name(page))
    assert aero_jax_commands(README.read_text(encoding="utf-8")), "the README shows no python -m aero_jax command"
    unknown = {flag: page for flag, page in shown_prose.items() if flag not in known}
    assert not unknown, f"flags of no command shown (first seen on): {unknown}"


def test_console_script_commands_exist(capsys):
    """``aero-jax NAME ...`` names a command of :mod:`aero_jax.cli`; ``aero-jax --FLAG`` runs and exits 0."""
    from aero_jax import cli

    shown = [shlex.split(s) for line in shell_lines(_all_text()) for s in segments(line) if s.startswith("aero-jax ")]
    assert ["aero-jax", "--version"] in shown
    for words in shown:
        if words[1].startswith("-"):
            assert cli.main(words[1:2]) == 0, words
        elif words[1] != "COMMAND":
            assert words[1] in cli.COMMANDS, f"{' '.join(words)}: no command {words[1]!r}"
    capsys.readouterr()


def test_the_study_command_needs_no_force():
    """``python -m aero_jax.sweep NAME`` writes ./results/NAME by default, never a committed run
    (which would refuse it without --force)."""
    from aero_jax.sweep import cli

    committed = {p.parent.resolve() for p in (REPO / "results" / "reference").rglob("manifest.json")}
    assert committed
    names = [
        args[0]
        for module, args in aero_jax_commands(_all_text())
        if module == "aero_jax.sweep"
        and args
        and not args[0].startswith("-")
        and not _is_placeholder(args[0])
        and not {"--out", "--force", "--resume"} & set(args)
    ]
    assert "ablations" in names, "the README shows no study command"
    for name in names:
        assert (REPO / cli.DEFAULT_RESULTS / name).resolve() not in committed, name


def test_install_and_test_commands_name_what_exists_and_ci_runs_them():
    commands = [s for line in shell_lines(_all_text()) for s in segments(line)]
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
    # CI runs the README's line that installs and tests, and builds the site as the guide shows.
    ci = (REPO / ".ci" / "run").read_text()
    text = README.read_text(encoding="utf-8")
    test_lines = [
        line
        for line in shell_lines(text)
        if any(s.startswith("python -m pytest") for s in segments(line))
        and any(s.startswith("pip install") for s in segments(line))
    ]
    assert test_lines, "the README shows no install-and-test line"
    for line in test_lines:
        for s in segments(line):
            if s.startswith(("pip install", "python -m pytest")):
                assert s in ci, f"CI (.ci/run) does not run {s!r}"
    assert 'pip install -e ".[docs]"' in ci and "mkdocs build --strict" in ci


def test_links_point_at_files_that_exist():
    missing = []
    for page in PAGES:
        text = FENCE.sub("", page.read_text(encoding="utf-8"))
        targets = {t.split("#")[0] for t in re.findall(r"\]\(([^)\s]+)\)", text) if "://" not in t}
        missing += [f"{_name(page)} -> {t}" for t in sorted(targets) if t and not (page.parent / t).exists()]
    assert re.findall(r"\]\(([^)\s]+)\)", README.read_text(encoding="utf-8")), "the README links to no files"
    assert not missing, f"links to missing files: {missing}"
