"""Several objectives (issue 33, item 2): the file's checks, and a tiny multi-objective search end
to end (2 trials x 1 seed x 2,048 steps, NSGA-II), its told values against numbers computed
here from the batch's own files, the front against a non-dominated sort by hand, the robust
deviation against a direct evaluation of each final policy on each declared plant."""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path

import numpy as np
import pytest

optuna = pytest.importorskip("optuna")

from test_tune import tiny_text, write  # noqa: E402

from aero_jax.config import ConfigError  # noqa: E402
from aero_jax.sweep import spec as sweep_spec  # noqa: E402
from aero_jax.tune import cli, search  # noqa: E402
from aero_jax.tune import spec as tune_spec  # noqa: E402

REFERENCE = Path(__file__).resolve().parent.parent / "results" / "reference" / "ablations"
OBJECTIVES = '["final_deviation", "voltage", "steps_to_4", "robust_deviation", "generalization"]'
PLANTS = "[{ thrust_scale = 0.7 }, { dead_zone = 1.0 }, { thrust_scale = 1.3, dead_zone = 2.0 }]"


def multi_text(extra: str = "") -> str:
    return tiny_text(
        search=f"objective = DROP\nobjectives = {OBJECTIVES}\nrobust_plants = {PLANTS}\n"
        f'sampler = "nsga2"\ntrials_per_batch = 2\ntrials = 2\ntotal_timesteps = 2048\n'
        f'pareto_reference = "{REFERENCE}"\nbest = 2\nbest_seeds = 1\n' + extra
    )


BAD = {
    "objective and objectives": ('objective = "auc"', "give objective = NAME or objectives = [NAMES], not both"),
    "an unknown objective": ('objectives = ["final_deviation", "reward"]', "objectives 'reward' unknown"),
    "an objective twice": ('objectives = ["voltage", "voltage"]', "names an objective twice"),
    "no plants": ("robust_plants = DROP", "robust_deviation needs robust_plants"),
    "plants without their objective": (
        'objectives = ["voltage", "final_deviation"]',
        "robust_plants is robust_deviation's",
    ),
    "a plant field that is not one": (
        "robust_plants = [{ thrust = 0.7 }]",
        "robust_plants[0]: unknown plant field 'thrust'",
    ),
    "a plant value out of range": (
        "robust_plants = [{ dead_zone = -1.0 }]",
        "dead_zone = -1.0 is outside its valid range",
    ),
    "a population without NSGA-II": ('sampler = "tpe"\npopulation = 4', "population is NSGA-II's"),
    "a reference that is not a study": ('pareto_reference = "/nonexistent"', "not a finished study"),
    "a reference arm that is not one": ('pareto_reference_arms = ["baseline", "nope"]', "'nope' is not an arm of"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_a_bad_objectives_table_is_one_line_naming_the_file_and_key(tmp_path, case):
    extra, expected = BAD[case]
    path = write(tmp_path, multi_text(extra))
    with pytest.raises(ConfigError) as err:
        tune_spec.load(str(path))
    message = str(err.value)
    assert "\n" not in message and str(path) in message and expected in message, message


def _csv(path) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _front(points: np.ndarray) -> set[int]:
    """The rows of ``points [N, M]`` that no other row dominates (all <=, one <), by hand."""
    return {
        i
        for i in range(len(points))
        if not any(np.all(points[j] <= points[i]) and np.any(points[j] < points[i]) for j in range(len(points)))
    }


def test_the_formulation_examples_find_their_reference_study_from_any_directory(tmp_path, monkeypatch, capsys):
    """``pareto_reference = "results/reference/ablations"`` is the checkout's path: from another
    directory it was refused as "not a finished study" and ``--list`` showed both formulation
    examples INVALID; it is now found as the hardware eval's ``--policy`` is."""
    monkeypatch.chdir(tmp_path)
    for name, study in (("formulation_nominal", "ablations"), ("formulation_dead_zone_1V", "ablations_dead_zone_1V")):
        s = tune_spec.load(name)
        assert Path(s.pareto_reference) == REFERENCE.parent / study and len(s.pareto_reference_arms) == 6
        assert s.record["search"]["pareto_reference"] == f"results/reference/{study}"  # recorded as written
    assert cli.main(["--list"]) == 0
    listing = capsys.readouterr().out
    assert "formulation_nominal: " in listing and "INVALID" not in listing, listing
    # a relative path that is nowhere is still refused, naming the file and the key
    with pytest.raises(ConfigError, match=r"\[search\] pareto_reference 'results/reference/nothing': not a finished"):
        tune_spec.load(write(tmp_path, multi_text().replace(str(REFERENCE), "results/reference/nothing")))


def test_a_tiny_multi_objective_search_tells_and_draws_its_front(tmp_path, monkeypatch):
    import jax

    from aero_jax.learner import policy_files, ppo
    from aero_jax.task import env as env_lib
    from aero_jax.task import evaluation

    monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", ""))
    out = tmp_path / "out"
    assert cli.main([write(tmp_path, multi_text()).as_posix(), "--out", str(out), "--no-plots"]) == 0
    rows = _csv(out / "trials.csv")
    assert [c for c in rows[0] if c.startswith("objective_")] == [
        "objective_final_deviation",
        "objective_voltage",
        "objective_steps_to_4",
        "objective_robust_deviation",
        "objective_generalization",
    ]
    run = out / "batch_000" / "p0"
    record = search.read_batch(out / "batch_000")
    steps_per_run = json.loads((run / "manifest.json").read_text())["steps_per_run"]
    with np.load(run / "metrics.npz") as z:  # independently of aero_jax.tune.objective
        arms, dev, volt, at = list(z["arms"]), z["deviation"].astype(np.float64), z["voltage"], z["eval_steps"]
        gen = z["generalization"].astype(np.float64)  # [arms, seeds, 20 random profiles]
    params, index = policy_files.load_all_policies(run)
    plants = [{"thrust_scale": 0.7}, {"dead_zone": 1.0}, {"thrust_scale": 1.3, "dead_zone": 2.0}]
    # evaluation.evaluate of the deterministic policy, compiled once for every (trial, plant)
    # (called eagerly, its 800-step scan compiled again at each of the 6 calls)
    deviation = jax.jit(lambda p, ep: evaluation.evaluate(ppo.deterministic_policy(p), ep)[0].deviation_deg)
    told = {}
    for e in record["trials"]:
        i = arms.index(e["arm"])
        reached = np.flatnonzero(dev[i, 0] <= 4.0)
        steps = float(at[reached[0]]) if reached.size else steps_per_run + 1.0
        nominal = evaluation.eval_params(env_lib.make_params("new_setting+action_penalty"))
        policy_params = jax_tree_index(params, i, 0)
        robust = np.median(
            [float(deviation(policy_params, nominal.replace(plant=nominal.plant.replace(**p)))) for p in plants]
        )
        row = rows[e["number"]]
        values = [
            float(row[f"objective_{k}"])
            for k in ("final_deviation", "voltage", "steps_to_4", "robust_deviation", "generalization")
        ]
        assert values[:3] == [dev[i, 0, -1], float(volt[i, 0, -1]), steps]
        assert values[3] == pytest.approx(robust, rel=1e-4)
        assert values[4] == gen[i, 0].mean() and float(row["generalization"]) == values[4]
        assert row["steps_to_4_seed_0"] == ("never" if not reached.size else str(steps))
        told[e["number"]] = values
    numbers = sorted(told)
    front = {numbers[i] for i in _front(np.array([told[n] for n in numbers]))}
    assert {int(r["number"]) for r in rows if r["pareto"] == "1"} == front
    assert {int(r["number"]) for r in _csv(out / "pareto.csv")} == front
    assert {t.number for t in search.load_study(out, study_name=search.STUDY_NAME).best_trials} == front
    assert (out / "pareto.png").stat().st_size > 5000 and (out / "importances.json").is_file()
    placed = _csv(out / "pareto_reference.csv")  # the reference study's arms against the front
    unknown = {r["arm"] for r in _csv(REFERENCE / "table.csv") if not r["successes"]}  # LQI, the twin's row
    assert unknown and {r["arm"] for r in placed if r["on_front"] == ""} == unknown
    assert all(r["on_front"] in ("0", "1") for r in placed if r["arm"] not in unknown)
    best = sweep_spec.build(str(out / "best.toml"))
    assert best.arm_names == ["new_setting+action_penalty"] + [
        f"new_setting+action_penalty.trial_{n:04d}" for n in sorted(front, key=lambda n: (told[n][0], n))
    ]


TWO_BATCHES = 'objectives = ["final_deviation", "voltage"]\nrobust_plants = DROP\ntrials = 4\n'
"""Two batches of the tiny search, two objectives, no robust plants (quicker)."""


def test_a_running_search_draws_its_front_after_each_batch(tmp_path, monkeypatch, capsys):
    """The front's figure, the reference placement and the importances are written after each
    told batch, so a search of hours shows its front while it trains; Optuna's plots at the end.
    The progress line after a batch gives the search's ETA."""
    monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", ""))
    text = multi_text(TWO_BATCHES)
    out = tmp_path / "out"
    # Batch 1 is 4 chunks (4 iterations of 1): the fifth chunk is batch 2's first.
    monkeypatch.setenv("AERO_JAX_STOP_AFTER_CHUNKS", "5")
    assert cli.main([write(tmp_path, text).as_posix(), "--out", str(out)]) == cli.EXIT_STOPPED
    assert (out / "batch_001" / "trials.json").is_file() and not (out / "batch_001" / "p0" / "manifest.json").exists()
    assert (out / "pareto.png").stat().st_size > 5000
    front = {int(r["number"]) for r in _csv(out / "pareto.csv")}
    assert front and front <= {0, 1}  # batch 1's trials only
    assert {r["arm"] for r in _csv(out / "pareto_reference.csv")} >= {"baseline", "new_setting"}
    assert (out / "importances.json").is_file()
    assert not list(out.glob("optimization_history*.png"))
    err = capsys.readouterr().err
    assert "1 of 2 batches told; 1 left, about 0:0" in err and "per batch (ETA " in err

    # --rerun: chosen trials as a sweep file, nothing trained; a trial still training is refused.
    monkeypatch.delenv("AERO_JAX_STOP_AFTER_CHUNKS")
    spec_path = (tmp_path / "s.toml").as_posix()
    assert cli.main([spec_path, "--out", str(out), "--rerun", "1,0"]) == 0
    rerun = sweep_spec.build(str(out / "rerun.toml"))
    assert rerun.arm_names == ["new_setting+action_penalty"] + [
        f"new_setting+action_penalty.trial_{n:04d}" for n in (1, 0)
    ]
    assert rerun.seeds == 1 and rerun.spec.seed_offset == 1  # best_seeds from best_seed_offset: seeds not searched
    assert "chosen trials (2) of 4 trials" in (out / "rerun.toml").read_text()
    capsys.readouterr()
    for bad, said in (("2", "--rerun 2: running, not complete"), ("9", "--rerun 9: not a trial"), ("x", "--rerun 'x'")):
        assert cli.main([spec_path, "--out", str(out), "--rerun", bad]) == 2
        assert said in capsys.readouterr().err
    assert not (out / "batch_001" / "p0" / "manifest.json").exists()  # nothing trained


def jax_tree_index(tree, i: int, s: int):
    import jax

    return jax.tree.map(lambda x: x[i, s], tree)


def test_the_reference_formulations_are_placed_against_the_front_by_dominance():
    """``pareto_reference.csv``'s verdicts for hand-made trials against the committed Table 2's
    means (read here from its table.csv): a trial dominates an arm when it is no worse in each of
    deviation, voltage and steps and better in one; equal is not better; a failed trial counts
    for nothing; an arm with a failed seed counts it at the steps per run + 1, as a trial does."""
    from aero_jax.tune import outputs

    spec = tune_spec.load("formulation_nominal")
    means = {r["arm"]: r for r in _csv(REFERENCE / "table.csv")}
    steps_per_run = json.loads((REFERENCE / "manifest.json").read_text())["steps_per_run"]
    assert steps_per_run == 1_001_472 and means["baseline+long_episodes"]["successes"] == "9"
    long_told = (9 * float(means["baseline+long_episodes"]["steps_to_4_mean"]) + 1_001_473) / 10  # 531,147.4
    penalty = means["new_setting+action_penalty"]
    values = {
        0: (2.97, 3.25, 480_000.0),  # worse deviation than the Baseline's 2.96; beats long episodes
        1: (2.5, 2.95, 20_000.0),  # all but the penalized arm (2.92 V)
        2: (float(penalty["deviation_mean"]), float(penalty["voltage_mean"]), 25_000.0),  # the penalized arm
        3: (0.1, 0.1, 1.0),  # failed: ignored
    }
    table = [
        {
            "number": n,
            "state": "FAIL" if n == 3 else "COMPLETE",
            **{f"objective_{k}": v for k, v in zip(("final_deviation", "voltage", "steps_to_4"), told)},
        }
        for n, told in values.items()
    ]
    rows = {r["arm"]: r for r in outputs.reference_dominance(spec, table)}
    assert sorted(rows) == sorted(spec.pareto_reference_arms)
    assert rows["baseline+long_episodes"]["steps_to_4"] == pytest.approx(long_told)
    assert rows["baseline"]["steps_to_4"] == 531_000
    assert {r["seeds"] for r in rows.values()} == {10}  # n of the reference study, beside its means
    expected = {  # trial 2 is the penalized arm: it dominates what that arm dominates, not the arm
        "baseline": "1 2",
        "baseline+norm": "1",  # 24,000 steps against trial 2's 25,000
        "baseline+random_targets": "1",  # 2.63 deg against 2.82
        "baseline+long_episodes": "0 1 2",
        "new_setting": "1 2",
        "new_setting+action_penalty": "",
    }
    assert {a: r["dominated_by"] for a, r in rows.items()} == expected
    assert {a: r["on_front"] for a, r in rows.items()} == {a: int(not d) for a, d in expected.items()}


def test_importances_rank_the_knob_each_objective_depends_on():
    """Objective 0 depends on x only, objective 1 on y only (z is filler): PED-ANOVA
    must rank x first for the one, y for the other, and give the front's importance too."""
    from types import SimpleNamespace

    from aero_jax.tune import outputs

    study = optuna.create_study(directions=["minimize", "minimize"], sampler=optuna.samplers.RandomSampler(seed=0))
    for _ in range(60):
        t = study.ask({k: optuna.distributions.FloatDistribution(0, 1) for k in ("x", "y", "z")})
        study.tell(t, [(t.params["x"] - 0.3) ** 2, abs(t.params["y"] - 0.8)])
    spec = SimpleNamespace(objectives=["final_deviation", "voltage"], multi=True)
    found = outputs.importances(spec, study)
    assert max(found["final_deviation"], key=found["final_deviation"].get) == "x"
    assert max(found["voltage"], key=found["voltage"].get) == "y"
    assert set(found["pareto_front"]) == {"x", "y", "z"}


def test_the_rerun_keeps_the_fronts_knee_among_its_spread_members():
    """A front of 7 (deviation, voltage) by hand. Scaled to [0, 1] over the front (deviation
    (x - 1) / 6, voltage (v - 1.8) / 8.2), the distances to the ideal point are 1, 0.539, 0.337,
    0.501, 0.667, 0.834, 1.0: trial 12 (the third) is the knee. Spread alone, 3 members would be
    the first, the fourth and the last: the inner one gives way to the knee."""
    from types import SimpleNamespace

    from aero_jax.tune import outputs

    points = [(1, 10), (2, 6), (3, 2.2), (4, 2.1), (5, 2.0), (6, 1.9), (7, 1.8)]
    table = [
        {"number": 10 + i, "state": "COMPLETE", "pareto": 1, "objective_final_deviation": d, "objective_voltage": v}
        for i, (d, v) in enumerate(points)
    ]
    behind = {"number": 99, "state": "COMPLETE", "pareto": 0, "objective_final_deviation": 9, "objective_voltage": 9}
    table.append(behind)  # not on the front: never rerun
    spec = SimpleNamespace(objectives=["final_deviation", "voltage"], multi=True, best=3)
    assert outputs.knee(spec, outputs.ranked(table, spec)) == 2
    assert [r["number"] for r in outputs._front_members(spec, table)] == [10, 12, 16]
    spec.best = 4  # spread: the first, third, fifth and last; the knee is among them already
    assert [r["number"] for r in outputs._front_members(spec, table)] == [10, 12, 14, 16]
    spec.best = 7
    assert [r["number"] for r in outputs._front_members(spec, table)] == list(range(10, 17))


@pytest.mark.slow
def test_a_search_committed_mid_batch_continues_from_a_clone(tmp_path, monkeypatch):
    """A session that ends mid-search commits the search's directory; git's own reading of the
    repository's .gitignore leaves the batches' checkpoints, policies and locks out. A clone of
    that commit continues (the batch that was training is trained again from its start, with the
    same trials) and tells what an uninterrupted search tells."""
    import shutil
    import subprocess

    if shutil.which("git") is None:
        pytest.skip("git is not installed")
    monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", ""))
    path = write(tmp_path, multi_text(TWO_BATCHES))
    whole = tmp_path / "whole"
    assert cli.main([str(path), "--out", str(whole), "--no-plots"]) == 0

    repo, where = tmp_path / "repo", "results/reference/tuning/x"
    repo.mkdir()
    shutil.copy(Path(__file__).resolve().parent.parent / ".gitignore", repo / ".gitignore")
    monkeypatch.setenv("AERO_JAX_STOP_AFTER_CHUNKS", "5")  # batch 1 told, batch 2 one chunk in
    assert cli.main([str(path), "--out", str(repo / where), "--no-plots"]) == cli.EXIT_STOPPED
    monkeypatch.delenv("AERO_JAX_STOP_AFTER_CHUNKS")
    assert (repo / where / "batch_001" / "p0" / "checkpoint").is_dir()

    def git(*args, cwd=repo):
        env = {**os.environ, "GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@t", "GIT_COMMITTER_NAME": "t"}
        env["GIT_COMMITTER_EMAIL"] = "t@t"
        subprocess.run(["git", *args], cwd=cwd, env=env, check=True, capture_output=True)

    git("init", "-q")
    git("add", "-A")
    git("commit", "-q", "-m", "the search so far")
    clone = tmp_path / "clone"
    git("clone", "-q", str(repo), str(clone), cwd=tmp_path)
    kept = {p.relative_to(clone / where).as_posix() for p in (clone / where).rglob("*") if p.is_file()}
    assert "optuna.db" in kept and "batch_001/trials.json" in kept and "batch_000/p0/metrics.npz" in kept
    assert not [p for p in kept if "checkpoint" in p or "policies" in p or p.endswith(".lock")]

    assert cli.main([str(path), "--out", str(clone / where), "--worker", "--no-plots"]) == 0
    got, want = _csv(clone / where / "trials.csv"), _csv(whole / "trials.csv")
    told = [c for c in want[0] if c.startswith(("number", "objective_", "param_"))]
    assert [[r[c] for c in told] for r in got] == [[r[c] for c in told] for r in want]
