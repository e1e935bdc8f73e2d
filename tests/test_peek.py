"""``python -m aero_jax.analysis.peek`` on the progress.csv of a live study (#37 item 7): a last
row cut mid-line, a header with no row yet (the study compiles), an ``--out`` it cannot write;
each one line, never a traceback."""

from __future__ import annotations

import csv
import io

import pytest

from aero_jax.analysis import peek
from aero_jax.sweep import live_log


def _progress(tmp_path, rows):
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(live_log.COLUMNS)
    for arm, seed, step, dev in rows:
        cells = {"arm": arm, "seed": seed, "iteration": 1, "env_steps": step, peek.DEV: dev, peek.VOLT: 2.0}
        w.writerow([cells.get(c, "") for c in live_log.COLUMNS])
    return buf.getvalue()


ROWS = [("a", 0, 100, 3.0), ("a", 1, 100, 5.0)]


def test_a_last_row_cut_mid_line_is_left_out_with_a_warning(tmp_path, capsys):
    text = _progress(tmp_path, ROWS + [("a", 0, 200, 1.0)])
    (tmp_path / live_log.PROGRESS).write_text(text[:-9])  # the last row cut mid-line (was a TypeError)
    assert peek.main([str(tmp_path)]) == 0
    out, err = capsys.readouterr()
    assert "| a | 100 | 4.00 ± 1.00 | 4.00 | 2.00 | 1/2 |" in out  # by hand: mean 4, std 1, one of 3 and 5 < 4
    assert "last row was cut mid-line" in err and "Traceback" not in err


def test_a_header_only_log_says_the_study_is_compiling(tmp_path, capsys):
    (tmp_path / live_log.PROGRESS).write_text(_progress(tmp_path, []))  # was "max() arg is an empty sequence"
    assert peek.main([str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "no rows yet (the study is compiling" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "live").exists()


def test_a_malformed_row_names_its_line(tmp_path, capsys):
    (tmp_path / live_log.PROGRESS).write_text(_progress(tmp_path, ROWS) + "a,0\n")
    assert peek.main([str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "line 4 has 2 cells" in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("out", ["/proc/x", "FILE/sub"])
def test_an_out_it_cannot_write_is_one_line(tmp_path, capsys, out):
    (tmp_path / live_log.PROGRESS).write_text(_progress(tmp_path, ROWS))
    (tmp_path / "FILE").write_text("")
    out = out.replace("FILE", str(tmp_path / "FILE"))
    assert peek.main([str(tmp_path), "--out", out]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: --out {out}: cannot write there") and len(err.strip().splitlines()) == 1


def test_agreement_out_it_cannot_write_is_one_line(tmp_path, capsys):
    """#37 item 7 for ``agreement --out`` (the table is read, then the write fails)."""
    from test_agreement import paper_rows, write

    from aero_jax.analysis import agreement

    path = write(tmp_path / "t.csv", paper_rows())
    assert agreement.main([str(path), "--out", "/proc/x/agreement.md"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --out /proc/x/agreement.md: cannot write there")
    assert len(err.strip().splitlines()) == 1


def test_an_arm_with_a_bar_keeps_the_tables_columns(tmp_path, capsys):
    """Probe: ``baseline+norm|dead_zone=1V`` (the project's own arm names) gave its row a column more."""
    (tmp_path / live_log.PROGRESS).write_text(_progress(tmp_path, [("b|x", 0, 100, 3.0)]))
    assert peek.main([str(tmp_path)]) == 0
    row = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("| b")][0]
    assert row.startswith("| b\\|x | 100 |") and row.replace("\\|", "").count("|") == 7
