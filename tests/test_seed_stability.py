"""``python -m aero_jax.analysis.seed_stability``: subsets of a many-seed study, against a
brute-force enumeration of every subset."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pytest

from aero_jax.analysis import agreement as ag
from aero_jax.analysis import seed_stability as stab
from aero_jax.sweep.report import ArmStats

REPO = Path(__file__).resolve().parent.parent


def _per_seed(rng, n=4):
    out = {}
    for arm in ag.ARMS:
        steps = np.where(rng.random(n) < 0.8, rng.integers(10, 60, n) * 1000, -1)
        out[arm] = ArmStats(arm, arm, None, n, steps, rng.normal(3.0, 0.4, n), rng.normal(4.0, 1.0, n))
    return out


def _arrow(z):
    return "neutral" if not math.isfinite(z) else "up" if z < -1 else "down" if z > 1 else "neutral"


def test_shares_match_the_enumeration_of_every_subset():
    per_seed = _per_seed(np.random.default_rng(4))
    arrows, counts = stab.subset_arrows(per_seed, size=3, draws=2500, seed=1)
    arm, ref = "new_setting-norm", "new_setting"
    # Every pair of 3-of-4 subsets of the two arms (4 x 4 = 16 equally likely), the deviation's
    # z by hand: population stds.
    hits = []
    for ia in itertools.combinations(range(4), 3):
        for ir in itertools.combinations(range(4), 3):
            a, r = per_seed[arm].deviation[list(ia)], per_seed[ref].deviation[list(ir)]
            z = (a.mean() - r.mean()) / math.sqrt(a.std() ** 2 + r.std() ** 2)
            hits.append(_arrow(z))
    for word in ("up", "down", "neutral"):
        exact = hits.count(word) / len(hits)
        assert np.mean(arrows[arm, "deviation"] == word) == pytest.approx(exact, abs=0.04), word
    assert counts.shape == (2500,) and counts.min() >= 0 and counts.max() <= ag.CELLS


def test_the_whole_study_as_its_only_subset_gives_its_own_arrows(tmp_path):
    # size = seeds: every subset is the study itself, so every share of its own arrow is 1
    # and the count is the study's agreement under the paper's rule.
    s = stab.stability(REPO / "results/reference/ablations", size=10, draws=3)
    assert all(s.full_share(arm, m) == 1.0 for arm, _ in ag.ROWS for m, _ in ag.METRICS)
    assert set(s.counts.tolist()) == {ag.agreement(REPO / "results/reference/ablations", resamples=0).count}


def test_cli_writes_its_files_and_refuses_bad_input(tmp_path, capsys):
    out = tmp_path / "stab"
    assert (
        stab.main([str(REPO / "results/reference/ablations"), "--size", "5", "--draws", "20", "--out", str(out)]) == 0
    )
    text = (out / "seed_stability.md").read_text()
    assert "20 studies of 5 seeds per arm" in text and text in capsys.readouterr().out
    assert (out / "seed_stability.png").read_bytes()[:4] == b"\x89PNG"
    assert len((out / "seed_stability.csv").read_text().splitlines()) == 1 + ag.CELLS
    assert stab.main([str(REPO / "results/reference/ablations"), "--size", "11"]) == 2
    assert "--size 11: must be from 2 to the study's 10 seeds" in capsys.readouterr().err
    assert stab.main([str(tmp_path)]) == 2
    assert "not a finished Table 2 study" in capsys.readouterr().err


def test_curve_over_sizes_ends_at_the_study_itself(tmp_path, capsys):
    # At n = the study's seeds every draw is the study: each cell's share of its own arrow is 1,
    # the count is the study's; the curve's rows are the single-size results, size by size.
    study = REPO / "results/reference/ablations"
    out = tmp_path / "curve"
    assert stab.main([str(study), "--size", "5", "--draws", "30", "--sizes", "10,3,5", "--out", str(out)]) == 0
    rows = (out / "seed_curve.csv").read_text().splitlines()
    header, *body = [r.split(",") for r in rows]
    assert [int(r[0]) for r in body] == [3, 5, 10] and len(header) == 7 + ag.CELLS
    full = body[-1]
    assert all(float(v) == 1.0 for v in full[7:]) and int(full[6]) == ag.CELLS
    count = ag.agreement(study, resamples=0).count
    assert int(full[3]) == int(full[4]) == int(full[5]) == count
    three = stab.stability(study, 3, 30)
    cells = [(arm, m) for arm, _ in ag.ROWS for m, _ in ag.METRICS]
    assert [float(v) for v in body[0][7:]] == pytest.approx([three.full_share(a, m) for a, m in cells], abs=1e-4)
    assert (out / "seed_curve.png").read_bytes()[:4] == b"\x89PNG"
    capsys.readouterr()
    assert stab.main([str(study), "--sizes", "3,x"]) == 2
    assert "--sizes '3,x': give whole numbers" in capsys.readouterr().err
    assert stab.main([str(study), "--sizes", "3,11", "--out", str(tmp_path / "no")]) == 2
    assert not (tmp_path / "no").exists()
