"""pytest prints its summary line ("N passed in S s") with -q too: pyproject's addopts must not
add a -q of its own (-q -q hides it)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def test_quiet_pytest_prints_the_passed_line():
    done = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "tests/test_layout.py"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
    )
    # "12 passed in 3.1s", or "1 failed, 11 passed in 3.1s": test_layout's own failures are its own.
    summary = re.findall(r"^\d+ \w+(?:, \d+ \w+)* in [\d.]+s\b", done.stdout, flags=re.M)
    assert summary and re.search(r"\b\d+ passed\b", summary[-1]), done.stdout[-3000:] + done.stderr[-3000:]
