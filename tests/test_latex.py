"""table.tex is a LaTeX document of its own: the packages and the paper's macros it uses are
declared, labels are escaped; it compiles where a LaTeX engine is installed."""

from __future__ import annotations

import re
import shutil
import subprocess

import numpy as np
import pytest

from aero_jax.sweep import report


def _stats():
    rng = np.random.default_rng(0)
    return [
        report.ArmStats(
            "baseline",
            "Baseline",
            None,
            3,
            np.array([100.0, 200.0, -1]),
            rng.random(3) + 3,
            rng.random(3) + 2,
            rng.random(3),
        ),
        report.ArmStats(
            "new_setting+x",
            "New_setting | 50% & more",
            "baseline",
            3,
            np.array([10.0, 20.0, 30.0]),
            rng.random(3) + 1,
            rng.random(3) + 9,
            rng.random(3),
        ),
    ]


def _table():
    return report.table_texts(
        _stats(),
        [
            {
                "arm": "new_setting+action_penalty (hardware twin)",
                "deviation_mean": 2.9,
                "voltage_mean": 2.8,
                "steps_to_4_mean": 30000,
            }
        ],
    )["table.tex"]


def test_every_macro_and_environment_it_uses_is_declared():
    tex = _table()
    body = tex.split("\\begin{document}")[1]
    used = set(re.findall(r"\\([A-Za-z]+)", body))
    from_packages = {
        "begin",
        "end",
        "toprule",
        "midrule",
        "bottomrule",
        "textbf",
        "boldsymbol",
        "ang",
        "unit",
        "degree",
        "pm",
        "hfill",
        "bigskip",
        "textbackslash",
        "textbar",
        "textasciitilde",
        "textasciicircum",
    }
    declared = set(re.findall(r"\\providecommand\{\\([A-Za-z]+)\}", tex))
    assert used - from_packages <= declared, used - from_packages - declared
    assert {"improve", "decline", "neutral"} <= declared
    for pkg in ("booktabs", "siunitx", "xcolor", "amsmath"):
        assert re.search(r"\\usepackage(\[[^]]*\])?\{[^}]*" + pkg, tex), pkg
    assert tex.startswith("%") and tex.rstrip().endswith("\\end{document}")


def test_labels_are_escaped():
    tex = _table()
    assert r"New\_setting \textbar{} 50\% \& more" in tex
    assert r"new\_setting+action\_penalty (hardware twin)" in tex


@pytest.mark.skipif(not shutil.which("pdflatex"), reason="no LaTeX engine on this machine")
def test_it_compiles(tmp_path):
    (tmp_path / "table.tex").write_text(_table())
    out = subprocess.run(
        ["pdflatex", "-interaction=nonstopmode", "-halt-on-error", "table.tex"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stdout[-3000:]
    assert (tmp_path / "table.pdf").stat().st_size > 1000
