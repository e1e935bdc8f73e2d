"""``python -m aero_jax.analysis.agreement``: the paper's Table 2 arrows against a study's, by hand."""

import csv
import math
from pathlib import Path

import numpy as np
import pytest

from aero_jax.analysis import agreement
from aero_jax.sweep.report import EXTRA_COLUMNS, TABLE_COLUMNS, steps_z, z_score
from aero_jax.task.paper import TABLE2, TABLE2_ARROWS

REPO = Path(__file__).resolve().parent.parent
NOMINAL = REPO / "results/reference/ablations"
DEAD_BAND_1V = REPO / "results/reference/ablations_dead_zone_1V"
REFERENCE = dict(agreement.ROWS)

# The z values the paper prints in Table 2, row by row (steps, deviation, voltage; None: "n/a").
PAPER_Z = {
    "baseline+norm": (None, -2.03, 1.10),
    "baseline+random_targets": (None, -0.20, 0.06),
    "baseline+long_episodes": (None, -0.50, 0.39),
    "baseline+random_initial_pitch": (None, -0.91, 0.85),
    "new_setting-norm": (4.49, 0.53, -7.45),
    "new_setting-random_targets": (0.08, -0.63, -1.65),
    "new_setting-long_episodes": (-0.33, -0.24, -1.30),
    "new_setting-random_initial_pitch": (-0.31, 0.01, -0.05),
    "new_setting+action_penalty": (-0.94, 0.11, -7.51),
}


def paper_rows() -> dict[str, dict]:
    """Table 2 as ``table.csv`` rows (10 seeds, the z columns empty)."""
    rows = {}
    for arm, p in TABLE2.items():
        sm, ss, rate = p["steps"]
        rows[arm] = {
            "arm": arm,
            "reference": REFERENCE.get(arm, ""),
            "seeds": 10,
            "steps_to_4_mean": "" if sm is None else sm,
            "steps_to_4_std": "" if ss is None else ss,
            "success_rate": rate,
            "deviation_mean": p["deviation"][0],
            "deviation_std": p["deviation"][1],
            "voltage_mean": p["voltage"][0],
            "voltage_std": p["voltage"][1],
        }
    return rows


def write(path, rows, columns=TABLE_COLUMNS + EXTRA_COLUMNS) -> Path:
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=columns, extrasaction="ignore", lineterminator="\n")
        w.writeheader()
        for r in rows.values() if isinstance(rows, dict) else rows:
            w.writerow(r)
    return path


def cells(path) -> dict:
    return {(arm, m): (paper, ours) for arm, m, paper, ours, _ in agreement.agreement(path).cells}


def test_the_paper_arrows_are_the_nine_rows():
    assert list(TABLE2_ARROWS) == [arm for arm, _ in agreement.ROWS]
    assert all(set(v) == {"steps", "deviation", "voltage"} for v in TABLE2_ARROWS.values())
    assert {a for v in TABLE2_ARROWS.values() for a in v.values()} == {"up", "down", "neutral"}
    assert agreement.CELLS == 27


def test_the_papers_own_means_agree_in_all_27_cells(tmp_path, capsys):
    path = write(tmp_path / "paper.csv", paper_rows())
    result = agreement.agreement(path)
    assert result.count == 27 and not result.mismatched_z_columns
    # Our z from the paper's rounded means and stds is the z it prints, to rounding.
    z = {(arm, m): zz for arm, m, _, _, zz in result.cells}
    for arm, printed in PAPER_Z.items():
        for metric, pz in zip(("steps", "deviation", "voltage"), printed):
            if pz is None:
                assert math.isnan(z[arm, metric])
            else:
                assert z[arm, metric] == pytest.approx(pz, abs=0.011), (arm, metric)
    # n/a steps: Baseline never reached 4 deg, each one-factor row did (+ random targets once):
    # up, the paper's "n/a" arrow.
    assert all(cells(path)[arm, "steps"] == ("up", "up") for arm, ref in agreement.ROWS if ref == "baseline")
    assert agreement.main([str(path)]) == 0
    out = capsys.readouterr().out
    assert (
        "agree in 27 of 27 cells (steps to 4° 9 of 9, deviation 9 of 9, voltage 9 of 9), under the paper's rule" in out
    )
    assert "The same table: 27 of 27 under the strict rule" in out and "no resampling" in out
    assert out.count("| yes |") == 27 and "| no |" not in out
    assert "| baseline+norm | steps to 4° | ↑ better | ↑ better | n/a (100% vs 0% reached 4°) | yes |" in out


def test_a_flipped_cell_is_counted_and_named(tmp_path, capsys):
    rows = paper_rows()
    # (3.30 - 3.05) / sqrt(0.16^2 + 0.15^2) = 0.25 / 0.2193 = 1.14 > 1: worse; the paper: neither.
    rows["new_setting-random_initial_pitch"]["deviation_mean"] = 3.30
    # Voltage of Baseline + normalization equal to Baseline's: z 0, neither; the paper: worse.
    rows["baseline+norm"]["voltage_mean"] = 2.81
    path = write(tmp_path / "flip.csv", rows)
    c = cells(path)
    assert c["new_setting-random_initial_pitch", "deviation"] == ("neutral", "down")
    assert c["baseline+norm", "voltage"] == ("down", "neutral")
    assert sum(p == o for p, o in c.values()) == 25
    out_md = tmp_path / "flip.md"
    assert agreement.main([str(tmp_path), "--out", str(out_md)]) == 2  # tmp_path has no table.csv
    assert agreement.main([str(path), "--out", str(out_md)]) == 0
    out = capsys.readouterr().out
    assert (
        "agree in 25 of 27 cells (steps to 4° 9 of 9, deviation 8 of 9, voltage 8 of 9), under the paper's rule" in out
    )
    assert "| new_setting-random_initial_pitch | deviation | ∼ neither | ↓ worse | +1.14 | no |" in out
    assert "| baseline+norm | voltage | ↓ worse | ∼ neither | +0.00 | no |" in out
    assert out_md.read_text() in out


def test_na_steps_cells(tmp_path):
    rows = paper_rows()
    # Baseline reaching 4 deg once (as under the 1 V dead band), 930000 +- 0. The paper's rule
    # takes z from the single run: each Baseline row against it, e.g. + norm (63000 - 930000) /
    # sqrt(22825^2 + 0) = -37.98: better, as the paper's (Baseline at 0%: "n/a", better). The
    # strict rule has no z from one run: both sides reached 4 deg, neither. + random targets has
    # a single success itself (940000 +- 0): both spreads 0, no z under either rule, neither;
    # + long episodes (886667 - 930000) / 26247 = -1.65, better; + random initial pitch
    # (872500 - 930000) / 83179 = -0.69, neither.
    rows["baseline"].update(steps_to_4_mean=930000, steps_to_4_std=0, success_rate=0.1)
    # An arm that never reaches 4 deg against a reference that does: worse (the paper: worse).
    rows["new_setting-norm"].update(steps_to_4_mean="", steps_to_4_std="", success_rate=0.0)
    # One success (500000 +- 0) against ten at 40000 +- 11832: the paper's rule scores it,
    # (500000 - 40000) / 11832 = 38.88, worse (the paper, with ten successes: neither).
    rows["new_setting-random_targets"].update(steps_to_4_mean=500000, steps_to_4_std=0, success_rate=0.1)
    path = write(tmp_path / "na.csv", rows)
    c = cells(path)
    z = {(arm, m): zz for arm, m, _, _, zz in agreement.agreement(path).cells}
    strict = agreement.agreement(path, rule="strict")
    cs = {(arm, m): (p, o) for arm, m, p, o, _ in strict.cells}
    zs = {(arm, m): zz for arm, m, _, _, zz in strict.cells}
    assert z["baseline+norm", "steps"] == pytest.approx((63000 - 930000) / 22825)
    assert z["new_setting-random_targets", "steps"] == pytest.approx((500000 - 40000) / 11832)
    for arm, ref in agreement.ROWS:
        if ref == "baseline":
            ours = "up" if arm in ("baseline+norm", "baseline+long_episodes") else "neutral"
            assert c[arm, "steps"] == ("up", ours) and cs[arm, "steps"] == ("up", "neutral")
            assert math.isnan(zs[arm, "steps"])
    assert math.isnan(z["baseline+random_targets", "steps"])
    assert c["new_setting-norm", "steps"] == ("down", "down") and math.isnan(z["new_setting-norm", "steps"])
    assert c["new_setting-random_targets", "steps"] == ("neutral", "down")
    assert cs["new_setting-random_targets", "steps"] == ("neutral", "neutral")
    assert z["baseline+long_episodes", "steps"] == pytest.approx((886667 - 930000) / 26247)
    assert sum(p == o for p, o in c.values()) == 24  # + random targets, + random initial pitch, the one success
    assert sum(p == o for p, o in cs.values()) == 23  # the four Baseline rows' steps
    assert agreement.agreement(path).counts == {"paper": 24, "strict": 23} == strict.counts

    # Neither side reaching 4 deg: neither (the paper: better, for Baseline + long episodes).
    rows = paper_rows()
    rows["baseline+long_episodes"].update(steps_to_4_mean="", steps_to_4_std="", success_rate=0.0)
    c = cells(write(tmp_path / "none.csv", rows))
    assert c["baseline+long_episodes", "steps"] == ("up", "neutral")
    assert sum(p == o for p, o in c.values()) == 26


def test_the_rebuilt_steps_give_steps_z_of_the_row():
    # Nominal New setting: 85000 +- 191742 over 10 runs, a spread larger than the mean (one slow run).
    a = agreement.Arm("a", 10, 10, (85000.0, 191742.0), (1.0, 0.1), (1.0, 0.1), {})
    b = agreement.Arm("b", 10, 7, (315000.0, 70035.7), (1.0, 0.1), (1.0, 0.1), {})
    sa, sb = a.stats(), b.stats()
    assert np.all(sa.steps >= 0) and sa.success_rate == 1.0 and sb.success_rate == 0.7
    assert sa.steps_stats() == pytest.approx((85000.0, 191742.0))
    assert steps_z(sb, sa) == pytest.approx(z_score(315000.0, 70035.7, 85000.0, 191742.0))
    one = agreement.Arm("c", 10, 1, (930000.0, 0.0), (1.0, 0.1), (1.0, 0.1), {}).stats()
    assert steps_z(one, sa) == pytest.approx(z_score(930000.0, 0.0, 85000.0, 191742.0))  # the paper's rule
    assert math.isnan(steps_z(one, sa, min_successes=2)) and one.success_rate == pytest.approx(0.1)


@pytest.mark.parametrize("committed, count, strict", [(NOMINAL, 19, 19), (DEAD_BAND_1V, 19, 16)])
def test_committed_studies(committed, count, strict):
    # By hand from the z columns of the committed tables (|z| > 1: an arrow), against
    # TABLE2_ARROWS:
    # Nominal plant (results/reference/ablations), Baseline reaches 4 deg in 10 of 10:
    #   Baseline rows: + norm steps -2.94 up (yes), deviation +0.88 neither (paper up: no), voltage
    #   +1.77 down (yes); + random targets -1.20 up (yes), -0.56 (yes), +1.04 down (paper
    #   neither: no); + long episodes steps -0.20 neither (paper up: no), +0.02, +0.09 (yes, yes);
    #   + random initial pitch steps -0.65 (paper up: no), -0.25, +0.49 (yes, yes): 8 of 12.
    #   New-setting rows: - norm +1.13 down (yes), -1.35 up (paper neither: no), -1.27 up (yes);
    #   - random targets -0.31, +0.02 (yes, yes), voltage +0.18 (paper up: no); - long episodes
    #   -0.34, +0.24 (yes, yes), voltage +0.29 (paper up: no); - random initial pitch -0.33,
    #   +0.71, +0.60 (yes x3); + action penalty -0.31 (yes), deviation -1.09 up (paper neither:
    #   no), voltage -1.44 up (yes): 11 of 15. Total 19 of 27.
    # 1 V dead band: Baseline reaches 4 deg once (10%). The strict rule has no steps z against
    #   it, and every Baseline row reached 4 deg too: neither, where the paper (Baseline 0%) has
    #   up: 0 of 4. The paper's rule takes z from the single run (930000 +- 0): every Baseline
    #   row reached 4 deg sooner with a spread far below the difference, z << -1: up, 3 of 4
    #   (+ long episodes at 30% has its mean at 930000 too: z 0, neither).
    #   Deviation: + norm -0.89 (paper up: no), + random targets -1.02 up (paper neither: no),
    #   + long episodes +0.01 (yes), + random initial pitch -0.16 (yes): 2 of 4. Voltage: +1.68
    #   down (yes), +1.06 down (paper neither: no), +0.00 (yes), +0.17 (yes): 3 of 4.
    #   New-setting rows: - norm +6.33 down (yes), -1.64 up (paper neither: no), -2.18 up (yes);
    #   - random targets +0.47, -0.52 (yes, yes), voltage -0.48 (paper up: no); - long episodes
    #   +0.33, -0.03 (yes, yes), voltage -0.01 (paper up: no); - random initial pitch -0.14,
    #   -0.00, +0.04 (yes x3); + action penalty +0.19 (yes), deviation -1.68 up (paper
    #   neither: no), voltage -2.25 up (yes): 11 of 15. Total 5 + 11 = 16 of 27 (strict), 19 (paper).
    result = agreement.agreement(committed, resamples=50)
    assert result.count == count and result.counts == {"paper": count, "strict": strict}
    lo, hi = result.resample_range()
    assert 0 <= lo <= hi <= 27 and len(result.resampled) == 50
    # Our pattern from the means and stds is the one the table's own z columns give.
    table = result.table
    own = agreement.table_z_pattern(table)
    assert all(v is not None for v in own.values())
    assert own == {k: v[0] for k, v in agreement.pattern(table).items()}
    assert result.mismatched_z_columns == []


def test_committed_studies_on_the_command_line(capsys):
    assert agreement.main([str(NOMINAL), str(DEAD_BAND_1V / "table.csv"), "--resamples", "20"]) == 0
    out = capsys.readouterr().out
    assert out.count("agree in 19 of 27 cells") == 2 and "16 of 27 under the strict rule" in out
    assert "(90 % of resamples " in out
    assert "| baseline+random_targets | steps to 4° | ↑ better | ↑ better | -" in out
    assert agreement.main([str(DEAD_BAND_1V), "--rule", "strict", "--resamples", "0"]) == 0
    out = capsys.readouterr().out
    assert "agree in 16 of 27 cells" in out and "19 of 27 under the paper's rule" in out
    assert "| baseline+norm | steps to 4° | ↑ better | ∼ neither | n/a (100% vs 10% reached 4°) | no |" in out


def test_the_z_columns_note(tmp_path, capsys):
    rows = paper_rows()
    for arm, printed in PAPER_Z.items():  # the paper's printed z as the table's own: no note
        rows[arm].update({f"z_{m}": "" if z is None else z for m, z in zip(("steps", "deviation", "voltage"), printed)})
    path = write(tmp_path / "t.csv", rows)
    assert agreement.agreement(path).mismatched_z_columns == []
    rows["new_setting-norm"]["z_voltage"] = 0.5  # the table's own z: neither; the means: up
    write(path, rows)
    assert agreement.agreement(path).mismatched_z_columns == [("new_setting-norm", "voltage")]
    assert agreement.main([str(path)]) == 0
    assert "Note: the table's own z columns give another arrow in new_setting-norm voltage." in capsys.readouterr().out


def _bad(tmp_path, what):
    rows = paper_rows()
    columns = TABLE_COLUMNS + EXTRA_COLUMNS
    if what == "missing arm":
        del rows["new_setting+action_penalty"]
    elif what == "missing column":
        columns = [c for c in columns if c != "voltage_std"]
    elif what == "text":
        rows["baseline+norm"]["deviation_mean"] = "abc"
    elif what == "nan":
        rows["new_setting"]["voltage_std"] = "nan"
    elif what == "empty":
        rows["baseline"]["deviation_mean"] = ""
    elif what == "steps without success":
        rows["baseline"]["steps_to_4_mean"], rows["baseline"]["steps_to_4_std"] = 1000, 10
    elif what == "other reference":
        rows["new_setting-norm"]["reference"] = "baseline"
    return write(tmp_path / "bad.csv", rows, columns)


@pytest.mark.parametrize(
    "what, needle",
    [
        ("missing arm", "no row for arm new_setting+action_penalty"),
        ("missing column", "no column voltage_std"),
        ("text", "arm baseline+norm: column deviation_mean: 'abc' is not a number"),
        ("nan", "arm new_setting: column voltage_std: 'nan' is not a finite number"),
        ("empty", "arm baseline: column deviation_mean is empty"),
        ("steps without success", "arm baseline: steps to 4 deg given with a success rate of 0"),
        ("other reference", "arm new_setting-norm has reference baseline"),
    ],
)
def test_bad_tables_are_one_line_naming_the_file(tmp_path, capsys, what, needle):
    path = _bad(tmp_path, what)
    good = write(tmp_path / "good.csv", paper_rows())
    assert agreement.main([str(good), str(path)]) == 2
    out, err = capsys.readouterr()
    assert out == ""
    assert err.count("\n") == 1 and str(path) in err and needle in err, err


def test_a_missing_file_is_exit_2(tmp_path, capsys):
    assert agreement.main([str(tmp_path / "nope.csv")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{tmp_path / 'nope.csv'}: cannot read" in err


def _md_row(band, study):
    """The series' markdown row expected from a table.csv, formatted here from the CSV's text."""
    t = {r["arm"]: r for r in csv.DictReader(open(study / "table.csv"))}
    b, nn, ap = t["baseline"], t["new_setting-norm"], t["new_setting+action_penalty"]
    f = lambda r, k: f"{float(r[k + '_mean']):.2f} ± {float(r[k + '_std']):.2f}"
    k = lambda r: f"{round(float(r['success_rate']) * int(r['seeds']))} of {r['seeds']}"
    steps = f"{float(nn['steps_to_4_mean']):,.0f} ± {float(nn['steps_to_4_std']):,.0f}"
    return (
        f"| {band} | `{study / 'table.csv'}` | {{n}} | {{strict}} | {k(b)} | {f(b, 'deviation')} | "
        f"{steps} ({k(nn)}) | {f(ap, 'voltage')} |"
    )


def test_the_dead_band_series(tmp_path, capsys):
    out_dir = tmp_path / "series"
    assert (
        agreement.main(
            ["--series", f"1.0={DEAD_BAND_1V}", f"0={NOMINAL}", "--out-dir", str(out_dir), "--resamples", "0"]
        )
        == 0
    )
    png, md = out_dir / "dead_zone_series.png", out_dir / "dead_zone_series.md"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    lines = md.read_text().splitlines()
    rows = [line for line in lines if line.startswith("| 0 |") or line.startswith("| 1 |")]
    # Sorted by the dead band; the numbers as in the CSVs: nominal Baseline 10 of 10, 2.96 ± 0.59,
    # New setting - norm 315,000 ± 70,036 (10 of 10), penalized voltage 2.92 ± 0.13; 1 V: 1 of 10,
    # 7.70 ± 4.62, 617,000 ± 94,239 (10 of 10), 3.69 ± 0.16. Agreement 19 and 19 (paper's rule),
    # 19 and 16 (strict).
    assert rows == [_md_row("0", NOMINAL).format(n=19, strict=19), _md_row("1", DEAD_BAND_1V).format(n=19, strict=16)]
    assert rows[0].endswith("| 19 | 19 | 10 of 10 | 2.96 ± 0.59 | 315,000 ± 70,036 (10 of 10) | 2.92 ± 0.13 |")
    assert rows[1].endswith("| 19 | 16 | 1 of 10 | 7.70 ± 4.62 | 617,000 ± 94,239 (10 of 10) | 3.69 ± 0.16 |")
    assert "| paper | Table 2 | 27 | 27 | 0 of 10 | 6.88 ± 1.94 | 595,000 ± 123,119 (6 of 10) | 4.29 ± 0.19 |" in lines
    assert md.read_text() in capsys.readouterr().out


def test_resampled_counts_by_hand(tmp_path):
    # Each resample is the study's runs drawn with replacement: rebuilt here from the same draws
    # as a table.csv of means and population stds, and counted through the file reader.
    rng = np.random.default_rng(5)
    per_seed = {}
    for arm, p in TABLE2.items():
        sm, ss, rate = p["steps"]
        k = round(10 * rate)
        ok = rng.normal(sm, max(ss, 1.0), k) if sm is not None else np.zeros(0)
        steps = np.concatenate([np.maximum(ok, 0), -np.ones(10 - k)])
        per_seed[arm] = agreement.ArmStats(
            arm, arm, None, 10, steps, rng.normal(*p["deviation"], 10), rng.normal(*p["voltage"], 10)
        )
    counts = agreement.resample_counts(per_seed, resamples=6, seed=3)
    draw = np.random.default_rng(3)
    idx = {a: draw.integers(0, 10, size=(6, 10)) for a in agreement.ARMS}
    for b in range(6):
        rows = {}
        for a in agreement.ARMS:
            s, i = per_seed[a], idx[a][b]
            st, dv, vo = s.steps[i], s.deviation[i], s.voltage[i]
            ok = st[st >= 0]
            rows[a] = {
                "arm": a,
                "reference": REFERENCE.get(a, ""),
                "seeds": 10,
                "success_rate": ok.size / 10,
                "steps_to_4_mean": ok.mean() if ok.size else "",
                "steps_to_4_std": ok.std() if ok.size else "",
                "deviation_mean": dv.mean(),
                "deviation_std": dv.std(),
                "voltage_mean": vo.mean(),
                "voltage_std": vo.std(),
            }
        assert agreement.agreement(write(tmp_path / f"r{b}.csv", rows)).count == counts[b], b
    assert len(set(counts.tolist())) > 1  # the seeds move the count


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--series", "1.0"], "expected DEAD_BAND=DIR"),
        (["--series", "x=a"], "expected DEAD_BAND=DIR"),
        (["--series", f"1={NOMINAL}", f"1.0={DEAD_BAND_1V}"], "a dead band given twice"),
        (["--series", f"0={NOMINAL}"], "--series needs --out-dir"),
        (["--series", "0=/nonexistent/study"], "/nonexistent/study: cannot read"),
    ],
)
def test_series_bad_input(tmp_path, capsys, args, needle):
    if "--out-dir" not in args and needle != "--series needs --out-dir":
        args = args + ["--out-dir", str(tmp_path)]
    assert agreement.main(args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and needle in err, err
    assert not (tmp_path / "dead_zone_series.png").exists()
