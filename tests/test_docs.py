"""The repository cites its own documents: no file points outside the checkout for a source,
and every ``docs/<name>.md`` that a file names exists (``docs/README.md`` is the index)."""

from __future__ import annotations

import os
import re
from pathlib import Path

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
    bad = [f"{path.relative_to(ROOT)}:{n}: {line.strip()}"
           for path, text in _texts()
           for n, line in enumerate(text.splitlines(), 1)
           if any(s in line for s in OUTSIDE)]
    assert not bad, "cite docs/ instead of notes outside the repository:\n" + "\n".join(bad)


def test_every_cited_document_exists():
    cited = {}
    for path, text in _texts():
        for name in DOC_PATH.findall(text):
            cited.setdefault(name, path.relative_to(ROOT).as_posix())
    missing = {name: where for name, where in cited.items() if not (DOCS / name).is_file()}
    assert not missing, f"docs/ has no such document (first cited in): {missing}"
    assert {"plant.md", "ppo-semantics.md"} <= set(cited)  # the docstrings cite them


def test_the_documents_links_resolve():
    assert (DOCS / "README.md").is_file()
    bad = []
    for doc in sorted(DOCS.glob("*.md")):
        for target in MD_LINK.findall(doc.read_text(encoding="utf-8")):
            if "://" not in target and not (doc.parent / target).resolve().is_file():
                bad.append(f"{doc.name} -> {target}")
    assert not bad, bad
