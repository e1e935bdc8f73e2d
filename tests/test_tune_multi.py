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
OBJECTIVES = '["final_deviation", "voltage", "steps_to_4", "robust_deviation"]'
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
    ]
    run = out / "batch_000" / "p0"
    record = search.read_batch(out / "batch_000")
    steps_per_run = json.loads((run / "manifest.json").read_text())["steps_per_run"]
    with np.load(run / "metrics.npz") as z:  # independently of aero_jax.tune.objective
        arms, dev, volt, at = list(z["arms"]), z["deviation"].astype(np.float64), z["voltage"], z["eval_steps"]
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
            float(row[f"objective_{k}"]) for k in ("final_deviation", "voltage", "steps_to_4", "robust_deviation")
        ]
        assert values[:3] == [dev[i, 0, -1], float(volt[i, 0, -1]), steps]
        assert values[3] == pytest.approx(robust, rel=1e-4)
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
