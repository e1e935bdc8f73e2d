"""The Python API (#35 item 5): docs/python-api.md's example runs as written; the best policy by
evaluation is the one that scored; save/load are what load_policy and export read."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

DOC = Path(__file__).resolve().parent.parent / "docs" / "python-api.md"


@pytest.fixture(scope="module")
def example(tmp_path_factory):
    """docs/python-api.md's Python block, run as written in a fresh directory: its namespace."""
    import os

    blocks = re.findall(r"```python\n(.*?)```", DOC.read_text(), re.S)
    assert len(blocks) == 1
    cwd = os.getcwd()
    os.chdir(tmp_path_factory.mktemp("example"))
    try:
        namespace = {}
        exec(compile(blocks[0], str(DOC), "exec"), namespace)
        namespace["cwd"] = Path.cwd()
    finally:
        os.chdir(cwd)
    return namespace


def test_the_documented_example_runs(example):
    trained = example["trained"]
    assert trained.seeds == 2 and trained.steps_per_run == 8192 and list(trained.eval_steps) == [2048, 4096, 6144, 8192]
    assert (example["cwd"] / "runs" / "mine" / "policies.json").is_file()
    assert (example["cwd"] / "runs" / "mine" / "best" / "policies.json").is_file()


def test_the_best_policy_is_the_one_its_evaluation_scored(example):
    """Independently of the runner: each seed's best deviation is the minimum of its in-training
    evaluations, and its kept parameters, evaluated again on the profile, score that deviation."""
    import jax

    from aero_jax.learner import ppo
    from aero_jax.task import evaluation

    trained = example["trained"]
    # evaluation.evaluate of a deterministic policy, compiled once for the 4 (seed, policy) pairs
    deviation = jax.jit(lambda p, ep: evaluation.evaluate(ppo.deterministic_policy(p), ep)[0].deviation_deg)
    for s in range(trained.seeds):
        devs = trained.eval_deviation_deg[s]
        k = int(np.nanargmin(devs))
        assert trained.best_deviation_deg[s] == devs[k] and trained.best_step[s] == trained.eval_steps[k]
        best = trained.policy(seed=s, best=True)
        assert float(deviation(best.params, best.env_params)) == pytest.approx(devs[k], abs=1e-3)
        # And the final policy is the final one (the study's final evaluation).
        final = trained.policy(seed=s)
        assert float(deviation(final.params, final.env_params)) == pytest.approx(
            trained.final_deviation_deg[s], abs=1e-3
        )


def test_evaluate_is_the_studys_evaluation_on_the_profile(example):
    """Episode 0 is the fixed profile: the final evaluation's deviation; the others differ; the
    reward of the evaluation env (Baseline task) is minus the summed deviation [rad]."""
    trained, result = example["trained"], example["result"]
    assert len(result.episode_rewards) == 3 and list(result.episode_lengths) == [800, 800, 800]
    assert result.episode_deviation_deg[0] == pytest.approx(trained.final_deviation_deg[0], abs=1e-3)
    assert len(set(np.round(result.episode_deviation_deg, 6))) == 3
    assert result.mean_reward == pytest.approx(np.mean(result.episode_rewards))
    assert result.std_reward == pytest.approx(np.std(result.episode_rewards))
    assert "3 episodes: mean reward" in str(result)


def test_save_and_load_are_what_load_policy_and_export_read(example, tmp_path):
    import aero_jax
    from aero_jax.export import cli as export_cli
    from aero_jax.learner.policy_files import load_policy

    trained, mine = example["trained"], example["cwd"] / "runs" / "mine"
    for seed in (0, 1):
        for best, tree in ((False, trained.params), (True, trained.best_params)):
            loaded = aero_jax.load(mine, seed=seed, best=best)
            np.testing.assert_array_equal(
                loaded.params["actor"]["Dense_0"]["kernel"], tree["actor"]["Dense_0"]["kernel"][seed]
            )
    via = load_policy(mine, "new_setting+action_penalty", 1)
    np.testing.assert_array_equal(via.params["log_std"], trained.params["log_std"][1])
    assert export_cli.main([str(mine), "--seed", "1", "--format", "npz", "--out", str(tmp_path / "p")]) == 0
    with pytest.raises(ValueError, match="valid seeds: 0..1"):
        aero_jax.load(mine, seed=2)
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="holds other files"):
        aero_jax.save(trained, tmp_path / "other")


@pytest.mark.parametrize(
    "kwargs, needle",
    [
        ({"preset": "nope"}, "valid presets"),
        ({"no_such_field": 1}, "unknown field 'no_such_field'"),
        ({"seeds": 0}, "seeds = 0"),
        ({"total_timesteps": 5}, "total_timesteps is an argument (steps=)"),
        ({"learning_rate": -1.0}, "learning_rate"),
    ],
)
def test_bad_arguments_are_refused_before_anything_compiles(kwargs, needle):
    import aero_jax
    from aero_jax.config import ConfigError

    with pytest.raises(ConfigError, match=re.escape(needle)):
        aero_jax.train(**{"steps": 2048, "eval_freq": 2048, **kwargs})


def test_import_aero_jax_loads_no_api_until_used():
    import subprocess
    import sys

    code = (
        "import sys, aero_jax; assert 'aero_jax.api' not in sys.modules and 'jax' not in sys.modules; "
        "aero_jax.train; assert 'aero_jax.api' in sys.modules"
    )
    assert subprocess.run([sys.executable, "-c", code], capture_output=True).returncode == 0
