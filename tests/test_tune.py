"""The hyperparameter search (``python -m aero_jax.tune``): its file's checks, the batches'
programs, the sampler's seeding, a tiny search end to end and its resume."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

optuna = pytest.importorskip("optuna")

from aero_jax.config import ConfigError  # noqa: E402
from aero_jax.sweep import spec as sweep_spec  # noqa: E402
from aero_jax.tune import cli, search  # noqa: E402
from aero_jax.tune import spec as tune_spec  # noqa: E402

TINY_PPO = "\n[ppo]\nn_steps = 512\nbatch_size = 128\nn_epochs = 2\nhidden = [8, 8]\n"
TINY_SPACE = """
[space.learning_rate]
low = 1e-4
high = 3e-3
log = true

[space.log_std_init]
choices = [-1.0, 0.0]
"""


def tiny_text(search: str = "", ppo: str = TINY_PPO, space: str = TINY_SPACE) -> str:
    """A search of 2 batches x 2 trials x 1 seed x 2 rollouts of 512 steps, random sampling;
    ``search`` lines are appended to ``[search]`` (a key given again there replaces this one's)."""
    base = {
        "preset": '"new_setting+action_penalty"',
        "objective": '"final_deviation"',
        "seeds": "1",
        "trials_per_batch": "2",
        "trials": "4",
        "sampler": '"random"',
        "sampler_seed": "7",
        "total_timesteps": "1024",
        "eval_freq": "512",
        "chunk_iterations": "1",
        "best": "2",
        "best_seeds": "2",
    }
    for line in filter(None, (s.strip() for s in search.splitlines())):
        key, _, value = line.partition("=")
        base.pop("trials" if key.strip() == "batches" else "", None)
        base[key.strip()] = value.strip()
    base = {k: v for k, v in base.items() if v != "DROP"}
    return "[search]\n" + "".join(f"{k} = {v}\n" for k, v in base.items()) + ppo + space


def write(tmp_path, text: str, name: str = "s.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.fixture
def keep_xla_flags(monkeypatch):
    """cli.main sets XLA's host device count in os.environ: restored after the test."""
    monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", ""))


# --------------------------------------------------------------------------------------
# The file's checks: one line naming the file and the key, before anything compiles
# --------------------------------------------------------------------------------------

BAD = {
    "unknown objective": (dict(search='objective = "reward"'), "objective 'reward' unknown"),
    "unknown sampler": (dict(search='sampler = "cmaes"'), "sampler 'cmaes' unknown"),
    "unknown preset": (dict(search='preset = "nope"'), "preset 'nope' unknown"),
    "unknown key": (dict(search="seed = 3"), "unknown key 'seed'"),
    "half a batch": (dict(search="trials = 5"), "trials = 5 does not fill the last batch"),
    "trials and batches": (dict(search="batches = 2\ntrials = 4"), "give trials"),
    "no seeds": (dict(search="seeds = 0"), "seeds = 0 must be >= 1"),
    "compare with itself": (dict(search='compare_with = "new_setting+action_penalty"'), "compare_with"),
    "unknown field": (dict(space="[space.lerning_rate]\nlow = 0.1\nhigh = 0.2\n"), "[space.lerning_rate]"),
    "budget in the space": (dict(space="[space.total_timesteps]\nchoices = [1024, 2048]\n"), "not searchable"),
    "outside the declared range": (
        dict(space="[space.learning_rate]\nlow = 0.0\nhigh = 0.1\n"),
        "learning_rate = 0.0 is outside its valid range (0, inf)",
    ),
    "above the declared range": (
        dict(space="[space.gamma]\nlow = 0.9\nhigh = 1.5\n"),
        "gamma = 1.5 is outside its valid range [0, 1]",
    ),
    "log from zero": (dict(space="[space.ent_coef]\nlow = 0.0\nhigh = 0.01\nlog = true\n"), "log = true needs low > 0"),
    "empty range": (dict(space="[space.clip_range]\nlow = 0.3\nhigh = 0.3\n"), "must be below high"),
    "missing high": (dict(space="[space.clip_range]\nlow = 0.3\n"), "missing key 'high'"),
    "range and choices": (dict(space="[space.clip_range]\nlow = 0.1\nhigh = 0.3\nchoices = [0.2]\n"), "not both"),
    "a choice out of range": (
        dict(space="[space.clip_range]\nchoices = [0.1, -1.0]\n"),
        "clip_range = -1.0 is outside its valid range",
    ),
    "a static range": (dict(space="[space.n_epochs]\nlow = 2\nhigh = 8\n"), "give choices"),
    "a static combination": (
        dict(ppo=TINY_PPO.replace("batch_size = 128\n", ""), space="[space.batch_size]\nchoices = [128, 100]\n"),
        "n_steps (512) must be a multiple of batch_size (100)",
    ),
    "fixed and searched": (dict(space="[space.hidden]\nchoices = [[8, 8], [16]]\n"), "[ppo] hidden is also in"),
    "no space": (dict(space=""), "needs at least one [space.FIELD]"),
    "unknown table": (dict(space=TINY_SPACE + "\n[spaces.gamma]\nlow = 0.9\n"), "unknown table [spaces]"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_a_bad_search_file_is_one_line_naming_the_file_and_key(tmp_path, case):
    parts, expected = BAD[case]
    path = write(tmp_path, tiny_text(**parts))
    with pytest.raises(ConfigError) as err:
        tune_spec.load(str(path))
    message = str(err.value)
    assert "\n" not in message and str(path) in message and expected in message, message


def test_the_cli_refuses_a_bad_file_with_exit_2_and_leaves_nothing(tmp_path, capsys, keep_xla_flags):
    out = tmp_path / "out"
    # An environment value the preset refuses: found when the formulation is built (after the
    # device count is set), still before anything compiles.
    path = write(tmp_path, tiny_text(search="overrides = { dead_zone = -1.0 }"))
    assert cli.main([str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err and "dead_zone" in err and str(path) in err, err
    assert not out.exists()
    assert cli.main([str(write(tmp_path, tiny_text(search="trials = 3"))), "--out", str(out)]) == 2
    assert "trials = 3 does not fill the last batch of trials_per_batch = 2: give 2 or 4" in capsys.readouterr().err
    assert cli.main([str(path), "--resume", "--out", str(out)]) == 2  # the file is checked first


def test_the_examples_are_valid():
    names = tune_spec.available_examples()
    assert {"baseline", "baseline_dead_zone_1V", "new_setting", "smoke"} <= set(names)
    for name in names:
        s = tune_spec.load(name)
        assert s.path == f"aero_jax/tune/examples/{name}.toml"  # no machine's paths in the outputs
        s.check_formulation()
    study = tune_spec.load("baseline_dead_zone_1V")
    assert study.overrides == {"dead_zone": 1.0} and study.n_trials == 64 and study.runs_per_batch == 48
    assert study.compare_with == "new_setting" and not study.static_params


# --------------------------------------------------------------------------------------
# Batches, programs, the sampler (no training)
# --------------------------------------------------------------------------------------


def _study(tmp_path, spec, name="db"):
    store = optuna.storages.RDBStorage(f"sqlite:///{tmp_path / name}.db")
    optuna.create_study(storage=store, study_name=search.STUDY_NAME, direction="minimize")
    return store


def test_trials_that_differ_in_a_static_field_train_in_separate_programs(tmp_path):
    space = TINY_SPACE + "\n[space.hidden]\nchoices = [[64, 64], [4]]\n"
    spec = tune_spec.load(
        str(
            write(
                tmp_path,
                tiny_text(
                    search="trials_per_batch = 6\ntrials = 6\nsampler_seed = 1",
                    ppo=TINY_PPO.replace("hidden = [8, 8]\n", ""),
                    space=space,
                ),
            )
        )
    )
    store = _study(tmp_path, spec)
    study = search.load_study(tmp_path, search.sampler_for(spec, 0), store)
    record = search.ask_batch(spec, study, 0)
    hidden = {e["number"]: e["params"]["hidden"] for e in record["trials"]}
    assert len(record["programs"]) == len(set(map(tuple, hidden.values()))) == 2  # (seeded: both appear)
    bdir = tmp_path / "batch_000"
    search.write_batch(spec, bdir, record)
    for program in record["programs"]:
        resolved = sweep_spec.build(str(bdir / program["sweep"]))  # the sweep's own checks pass
        assert list(resolved.config.hidden) == program["static"]["hidden"]
        assert resolved.arm_names == program["arms"]
        for arm, config in zip(resolved.arms, resolved.arm_configs):
            e = next(t for t in record["trials"] if t["arm"] == arm.name)
            assert hidden[e["number"]] == program["static"]["hidden"]
            assert config.learning_rate == e["params"]["learning_rate"]
            assert config.log_std_init == e["params"]["log_std_init"]
            assert set(arm.ppo) == {"learning_rate", "log_std_init"}  # the traced fields, per arm
    assert search.read_batch(bdir) == json.loads(json.dumps(record))


def test_a_batch_asks_the_same_trials_after_a_restart(tmp_path):
    # TPE past its startup trials, seeded per batch: two studies with the same history ask the
    # same trials, whatever sampler objects asked before (a resumed search makes new ones).
    spec = tune_spec.load(str(write(tmp_path, tiny_text(search='sampler = "tpe"\nstartup_trials = 2'))))
    asked = []
    for name in ("a", "b"):
        store = _study(tmp_path, spec, name)
        study = search.load_study(tmp_path, search.sampler_for(spec, 0), store)
        first = search.ask_batch(spec, study, 0)
        if name == "b":  # an extra sampler in between changes nothing
            search.sampler_for(spec, 1).reseed_rng()
        for i, e in enumerate(first["trials"]):
            study.tell(e["number"], float(i + 1))
        study = search.load_study(tmp_path, search.sampler_for(spec, 1), store)
        asked.append([e["params"] for e in search.ask_batch(spec, study, 1)["trials"]])
    assert asked[0] == asked[1]
    other = dataclasses.replace(spec, sampler_seed=8)
    store = _study(tmp_path, other, "c")
    first = search.ask_batch(other, search.load_study(tmp_path, search.sampler_for(other, 0), store), 0)
    store = _study(tmp_path, spec, "d")
    again = search.ask_batch(spec, search.load_study(tmp_path, search.sampler_for(spec, 0), store), 0)
    assert [e["params"] for e in first["trials"]] != [e["params"] for e in again["trials"]]


def test_a_diverged_trial_is_told_failed_and_an_unrecorded_ask_too(tmp_path):
    from aero_jax.tune import outputs

    spec = tune_spec.load(str(write(tmp_path, tiny_text(search="seeds = 2"))))
    store = _study(tmp_path, spec)
    study = search.load_study(tmp_path, search.sampler_for(spec, 0), store)
    record = search.ask_batch(spec, study, 0)
    bdir = search.batch_dir(tmp_path, 0)
    search.write_batch(spec, bdir, record)
    run = bdir / "p0"
    run.mkdir()
    dev = np.array([[[9.0, 3.0], [9.0, 5.0]], [[9.0, np.nan], [9.0, 2.0]]], np.float32)  # trial 1 diverged
    np.savez(
        run / "metrics.npz",
        arms=np.array([e["arm"] for e in record["trials"]]),
        eval_steps=np.array([512, 1024]),
        deviation=dev,
    )
    (run / "manifest.json").write_text(json.dumps({"steps_per_run": 1024}))
    study.ask()  # asked, never recorded in a batch (a kill before trials.json)
    search.tell_batch(spec, study, bdir, record)
    search.fail_orphans(study, {0, 1}, print)
    assert [(t.number, t.state.name, t.value) for t in study.get_trials()] == [
        (0, "COMPLETE", 4.0),
        (1, "FAIL", None),
        (2, "FAIL", None),
    ]
    table = outputs.rows(spec, tmp_path, study)
    # Steps to 4 deg: the mean over the seeds that got there (seed 1 of trial 0 never did: "never",
    # not the sentinel steps + 1 that Optuna is told for it).
    assert [r["state"] for r in table] == ["COMPLETE", "FAIL"] and table[0]["steps_to_4"] == 1024.0
    assert table[0]["success_rate"] == 0.5
    assert [r["number"] for r in outputs.ranked(table)] == [0]
    assert outputs.trials_csv(table).splitlines()[2].startswith("1,0,p0,FAIL,,")


def test_best_toml_reruns_the_best_beside_compare_with(tmp_path):
    # Hand-made rows: the best two have SB3's hidden [64, 64] and go in best.toml against the
    # New setting untuned (compare_with); the third, hidden [4], cannot share their program.
    from aero_jax.tune import outputs

    space = TINY_SPACE + "\n[space.hidden]\nchoices = [[64, 64], [4]]\n"
    spec = tune_spec.load(
        str(
            write(
                tmp_path,
                tiny_text(
                    search='preset = "baseline"\ncompare_with = "new_setting"\nbest = 3\nseeds = 3\nbest_seeds = 10\n'
                    "overrides = { dead_zone = 1.0 }",
                    ppo=TINY_PPO.replace("hidden = [8, 8]\n", ""),
                    space=space,
                ),
            )
        )
    )

    def row(n, value, hidden, state="COMPLETE"):
        return {
            "number": n,
            "batch": 0,
            "state": state,
            "objective": value,
            "_params": {"hidden": hidden, "learning_rate": 1e-3 + n * 1e-4, "log_std_init": -1.0},
        }

    table = [
        row(0, 5.0, [64, 64]),
        row(1, 2.0, [4]),
        row(2, 1.0, [64, 64]),
        row(3, 0.5, [64, 64], "FAIL"),
        row(4, 9.0, [64, 64]),
    ]
    texts = outputs.best_tomls(spec, tmp_path, table)
    assert sorted(texts) == ["best.toml", "best_2.toml"]
    for name, text in texts.items():
        (tmp_path / name).write_text(text)
    best = sweep_spec.build(str(tmp_path / "best.toml"))
    assert best.arm_names == ["new_setting", "baseline", "baseline.trial_0002", "baseline.trial_0000"]
    assert [a.reference for a in best.arms] == [None, "new_setting", "new_setting", "new_setting"]
    assert best.seeds == 10 and best.spec.seed_offset == 3 and best.config.hidden == (64, 64)
    assert all(a.overrides == {"dead_zone": 1.0} for a in best.arms)
    assert best.arm_configs[2].learning_rate == pytest.approx(1.2e-3)
    other = sweep_spec.build(str(tmp_path / "best_2.toml"))
    assert other.arm_names == ["baseline.trial_0001"] and other.config.hidden == (4,)
    assert other.arms[0].reference is None and "cannot train in this program" in texts["best_2.toml"]


# --------------------------------------------------------------------------------------
# A tiny search end to end, and its resume
# --------------------------------------------------------------------------------------


def _csv(path) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _tree(directory: Path) -> dict:
    """Every file under ``directory``: its modification time and bytes."""
    return {
        str(p.relative_to(directory)): (p.stat().st_mtime_ns, p.read_bytes())
        for p in sorted(directory.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def finished_search(tmp_path_factory):
    """The tiny search, uninterrupted, by the command line."""
    tmp = tmp_path_factory.mktemp("tune")
    path = write(tmp, tiny_text())
    out = tmp / "out"
    flags = os.environ.get("XLA_FLAGS")
    try:
        assert cli.main([str(path), "--out", str(out)]) == 0
    finally:
        os.environ.pop("XLA_FLAGS", None) if flags is None else os.environ.__setitem__("XLA_FLAGS", flags)
    return path, out


@pytest.mark.slow
def test_a_tiny_search_tells_optuna_the_reports_numbers(finished_search):
    path, out = finished_search
    rows = _csv(out / "trials.csv")
    assert [int(r["number"]) for r in rows] == [0, 1, 2, 3] and {r["state"] for r in rows} == {"COMPLETE"}
    study = search.load_study(out)
    told = {t.number: t.value for t in study.get_trials()}
    for b in (0, 1):
        run = out / f"batch_{b:03d}" / "p0"
        with np.load(run / "metrics.npz") as z:  # independently of aero_jax.tune.objective
            arms, last = list(z["arms"]), z["deviation"][:, :, -1].astype(np.float64).mean(axis=1)
        table = {r["arm"]: float(r["deviation_mean"]) for r in _csv(run / "table.csv")}  # the sweep's report
        record = search.read_batch(out / f"batch_{b:03d}")
        for e in record["trials"]:
            i = arms.index(e["arm"])
            assert told[e["number"]] == last[i]
            assert table[e["arm"]] == pytest.approx(told[e["number"]], rel=1e-5)
            row = rows[e["number"]]
            assert float(row["objective"]) == told[e["number"]] == float(row["final_deviation_seed_0"])
            assert float(row["param_learning_rate"]) == e["params"]["learning_rate"]
            assert study.trials[e["number"]].params == e["optuna_params"]
    best = sweep_spec.build(str(out / "best.toml"))
    ranked = sorted(told, key=lambda n: (told[n], n))[:2]
    assert best.arm_names == ["new_setting+action_penalty"] + [
        f"new_setting+action_penalty.trial_{n:04d}" for n in ranked
    ]
    assert best.seeds == 2 and best.spec.seed_offset == 1  # seeds the search did not train
    assert all(a.reference == "new_setting+action_penalty" for a in best.arms[1:])
    for plot in ("optimization_history.png", "param_importances.png", "parallel_coordinate.png"):
        assert (out / plot).stat().st_size > 1000, plot


@pytest.mark.slow
def test_an_interrupted_search_resumes_without_retraining(
    finished_search, tmp_path, monkeypatch, capsys, keep_xla_flags
):
    path, reference = finished_search
    out = tmp_path / "out"
    # Batch 1 is 2 chunks (2 iterations of 1): the third chunk is batch 2's first.
    monkeypatch.setenv("AERO_JAX_STOP_AFTER_CHUNKS", "3")
    assert cli.main([str(path), "--out", str(out)]) == cli.EXIT_STOPPED
    monkeypatch.delenv("AERO_JAX_STOP_AFTER_CHUNKS")
    first = _tree(out / "batch_000")
    assert (out / "batch_001" / "trials.json").is_file() and not (out / "batch_001" / "p0" / "manifest.json").exists()
    running = [t.number for t in search.load_study(out).get_trials() if t.state.name == "RUNNING"]
    assert running == [2, 3]
    assert cli.main([str(path), "--out", str(out)]) == 2  # a search is there: --resume or another --out
    assert "pass --resume" in capsys.readouterr().err
    changed = tiny_text(space=TINY_SPACE.replace("high = 3e-3", "high = 1e-2"))
    assert cli.main([str(write(tmp_path, changed, "changed.toml")), "--out", str(out), "--resume"]) == 2
    assert "other settings (space.learning_rate.high: 0.003 -> 0.01)" in capsys.readouterr().err
    capsys.readouterr()
    assert cli.main([str(path), "--out", str(out), "--resume"]) == 0
    err = capsys.readouterr().err
    assert "batch 1/2" not in err and "resuming at group 1/1, iteration 1/2" in err
    assert _tree(out / "batch_000") == first  # batch 1: not retrained, not rewritten
    assert (out / "trials.csv").read_bytes() == (reference / "trials.csv").read_bytes()  # same trials, same numbers
    assert (out / "best.toml").read_text().replace(str(out), "OUT") == (reference / "best.toml").read_text().replace(
        str(reference), "OUT"
    )
    states = {t.state.name for t in search.load_study(out).get_trials()}
    assert states == {"COMPLETE"}
    done = _tree(out / "batch_001")
    assert cli.main([str(path), "--out", str(out), "--resume"]) == 0  # finished: the outputs only
    assert _tree(out / "batch_001") == done and "batch 2/2" not in capsys.readouterr().err


def test_objective_values_from_a_finished_sweep(tmp_path):
    # run_values on a hand-made metrics.npz: the last evaluation, the first at <= 4 deg (a
    # failure counts the steps per run + 1), the mean over the curve.
    from aero_jax.tune import objective

    dev = np.array([[[9.0, 3.9, 3.0], [9.0, 8.0, 5.0]]], np.float32)  # [arms, seeds, evaluations]
    np.savez(tmp_path / "metrics.npz", arms=np.array(["a"]), eval_steps=np.array([512, 1024, 1536]), deviation=dev)
    (tmp_path / "manifest.json").write_text(json.dumps({"steps_per_run": 1536}))
    arms, v = objective.run_values(tmp_path)
    assert arms == ["a"]
    assert v["final_deviation"].tolist() == [[3.0, 5.0]]
    assert v["steps_to_4"].tolist() == [[1024.0, 1537.0]] and v["success"].tolist() == [[1.0, 0.0]]
    assert v["auc"][0] == pytest.approx([np.mean([9.0, 3.9, 3.0]), np.mean([9.0, 8.0, 5.0])])
    assert objective.trial_value([3.0, 5.0]) == 4.0 and math.isnan(objective.trial_value([3.0, np.nan]))
