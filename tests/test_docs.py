"""The repository cites its own documents: no file points outside the checkout for a source,
and every ``docs/<name>.md`` that a file names exists (``docs/README.md`` is the index). The
guide's site (``mkdocs.yml``) lists every page and builds under ``--strict``; the release files
(LICENSE, CITATION.cff, CHANGELOG.md) and the version agree with ``pyproject.toml``."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"

# What a maintainer has in the checkout: the package, the tests, the user README, the data.
SCANNED = ("aero_jax", "tests", "configs", "sweeps", "README.md")
SKIPPED_DIRS = {"__pycache__", "_data"}  # aero_jax/_data mirrors configs/ and sweeps/ (symlinks)

# Spelled in pieces so that this file does not match itself.
OUTSIDE = ("../" + "shared", "shared/" + "reference")
"""Citations of notes outside the repository: they must cite ``docs/`` instead."""

DOC_PATH = re.compile(r"(?<![\w./-])docs/([\w.-]+\.md)\b")
MD_LINK = re.compile(r"\]\(([^)#\s]+\.md)(?:#[^)]*)?\)")


def _files():
    for name in SCANNED:
        top = ROOT / name
        if top.is_file():
            yield top
            continue
        for folder, dirs, files in os.walk(top):
            dirs[:] = sorted(d for d in dirs if d not in SKIPPED_DIRS)
            for f in sorted(files):
                yield Path(folder) / f


def _texts():
    for path in _files():
        try:
            yield path, path.read_text(encoding="utf-8")
        except (UnicodeDecodeError, OSError):
            continue  # binary files (none today) cite nothing


def test_the_scan_sees_the_package_and_the_tests():
    seen = {p.relative_to(ROOT).as_posix() for p, _ in _texts()}
    assert {"aero_jax/task/plant.py", "aero_jax/learner/ppo.py", "tests/test_docs.py", "README.md"} <= seen


def test_no_file_cites_notes_outside_the_repository():
    bad = [
        f"{path.relative_to(ROOT)}:{n}: {line.strip()}"
        for path, text in _texts()
        for n, line in enumerate(text.splitlines(), 1)
        if any(s in line for s in OUTSIDE)
    ]
    assert not bad, "cite docs/ instead of notes outside the repository:\n" + "\n".join(bad)


def test_every_cited_document_exists():
    cited = {}
    for path, text in _texts():
        for name in DOC_PATH.findall(text):
            cited.setdefault(name, path.relative_to(ROOT).as_posix())
    missing = {name: where for name, where in cited.items() if not (DOCS / name).is_file()}
    assert not missing, f"docs/ has no such document (first cited in): {missing}"
    assert {"plant.md", "ppo-semantics.md"} <= set(cited)  # the docstrings cite them


LINK = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")
FENCE = re.compile(r"^```.*?^```", flags=re.S | re.M)


def test_the_documents_links_resolve():
    """Every relative link of a page, into the site or into the checkout (``results/reference/``,
    which mkdocs reports only as info), names a file that exists."""
    assert (DOCS / "README.md").is_file()
    bad = []
    for doc in sorted(DOCS.rglob("*.md")):
        for target in LINK.findall(FENCE.sub("", doc.read_text(encoding="utf-8"))):
            if (
                "://" not in target
                and not target.startswith("mailto:")
                and not (doc.parent / target).resolve().exists()
            ):
                bad.append(f"{doc.relative_to(DOCS)} -> {target}")
    assert not bad, bad


def _mkdocs_config() -> dict:
    """mkdocs.yml's keys that a test reads, without a YAML parser (the site's own dependency)."""
    text = (ROOT / "mkdocs.yml").read_text(encoding="utf-8")
    nav = text[text.index("\nnav:\n") :]
    nav = nav[: re.search(r"\n\S", nav[1:]).start() + 1]
    return {"nav": re.findall(r"^\s*-\s*(?:[^:\n]+:\s*)?(\S+\.md)\s*$", nav, flags=re.M), "text": text}


def test_the_site_lists_every_page_and_only_pages_that_exist():
    nav = _mkdocs_config()["nav"]
    pages = {p.relative_to(DOCS).as_posix() for p in DOCS.rglob("*.md")}
    assert nav and len(nav) == len(set(nav)), nav
    assert sorted(set(nav) - pages) == [], "mkdocs.yml names pages that do not exist"
    assert sorted(pages - set(nav)) == [], "pages the site's navigation leaves out"
    assert {"README.md", "plant.md", "ppo-semantics.md", "architecture.md", "export.md", "hardware.md"} <= set(nav)


def test_the_api_pages_render_modules_that_exist():
    import importlib

    modules = [m for page in (DOCS / "api").glob("*.md") for m in re.findall(r"^::: (\S+)", page.read_text(), re.M)]
    assert "aero_jax.env" in modules and "aero_jax.learner.ppo" in modules
    for name in modules:
        importlib.import_module(name)


@pytest.mark.slow
@pytest.mark.skipif(
    shutil.which("mkdocs") is None and not (Path(sys.executable).parent / "mkdocs").exists(),
    reason='mkdocs is not installed (pip install -e ".[docs]")',
)
def test_the_site_builds_strict(tmp_path):
    mkdocs = shutil.which("mkdocs") or str(Path(sys.executable).parent / "mkdocs")
    done = subprocess.run(
        [mkdocs, "build", "--strict", "--site-dir", str(tmp_path / "site")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
        env={**os.environ, "NO_MKDOCS_2_WARNING": "1"},
    )
    assert done.returncode == 0, done.stderr[-4000:]
    assert (tmp_path / "site" / "api" / "learner" / "index.html").is_file()
    assert 'id="aero_jax.learner.ppo.train"' in (tmp_path / "site" / "api" / "learner" / "index.html").read_text()


PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))


def test_the_version_is_pyprojects_and_the_console_script_prints_it():
    import aero_jax
    from aero_jax import cli

    assert re.fullmatch(r"\d+\.\d+\.\d+\S*", aero_jax.__version__)
    assert aero_jax.__version__ == PYPROJECT["project"]["version"]
    done = subprocess.run(
        [sys.executable, "-m", "aero_jax.cli", "--version"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    assert done.returncode == 0 and done.stdout == f"aero-jax {aero_jax.__version__}\n", done
    assert cli.main(["--help"]) == 0


def test_the_version_falls_back_to_pyproject_in_a_source_checkout(monkeypatch):
    import aero_jax

    def _not_installed(name):
        raise aero_jax._metadata.PackageNotFoundError(name)

    monkeypatch.setattr(aero_jax._metadata, "version", _not_installed)
    assert aero_jax._version() == PYPROJECT["project"]["version"]


def test_license_citation_and_changelog_agree_with_pyproject():
    version = PYPROJECT["project"]["version"]
    assert PYPROJECT["project"]["license"] == {"text": "MIT"}
    license_text = (ROOT / "LICENSE").read_text(encoding="utf-8")
    assert license_text.startswith("MIT License") and "the aero_jax authors" in license_text
    cff = (ROOT / "CITATION.cff").read_text(encoding="utf-8")
    assert re.search(r"^cff-version: 1\.2\.0$", cff, re.M) and re.search(rf"^version: {re.escape(version)}$", cff, re.M)
    assert "preferred-citation:" in cff and "The Crucial Role of Problem Formulation" in cff
    for family in ("Schäfer", "Krau", "Rehrl", "Huber", "Hirlaender"):  # the paper's authors, in its order
        assert f"family-names: {family}" in cff
    changelog = (ROOT / "CHANGELOG.md").read_text(encoding="utf-8")
    assert "## [Unreleased]" in changelog and f"## [{version}]" in changelog
    for module in (
        "agreement",
        "compare",
        "paper",
        "peek",
        "rerender",
        "upgrade",
        "robustness_map",
        "robustness_render",
    ):
        assert module in changelog and (ROOT / "aero_jax" / "analysis" / f"{module}.py").is_file()


def test_the_api_reference_shows_roles_as_code_spans():
    pytest.importorskip("griffe", reason='griffe comes with the docs extra (pip install -e ".[docs]")')
    import importlib.util

    spec = importlib.util.spec_from_file_location("_rst_roles", DOCS / "_griffe" / "rst_roles.py")
    roles = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(roles)
    assert roles.roles_as_code("Used by :func:`collect_rollout` and ``x``.") == "Used by `collect_rollout` and ``x``."
    assert roles.roles_as_code(":class:`~aero_jax.env.EnvParams`, :py:mod:`.ppo`") == "`EnvParams`, `.ppo`"
    assert roles.roles_as_code("a :math:`x` stays") == "a :math:`x` stays"  # only cross-reference roles
