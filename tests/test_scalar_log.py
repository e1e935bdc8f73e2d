"""The live-log writer the study and the device share (aero_jax.store.scalar_log): rows of
``{tag: value}`` per run and step into progress.csv and TensorBoard events, read back with
TensorBoard's own reader; a rebuild after a torn append equals the uninterrupted logs."""

from __future__ import annotations

import csv
import math

import pytest

from aero_jax.store import scalar_log
from aero_jax.store.scalar_log import Row, ScalarLog

pytest.importorskip("tensorboardX")
event_accumulator = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator")

TAGS = ["train/value_loss", "eval/mean_deviation_deg"]


def _scalars(run_dir) -> dict:
    acc = event_accumulator.EventAccumulator(str(run_dir), size_guidance={event_accumulator.SCALARS: 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def _rows(n: int, runs=(("a", "seed_0"), ("b/c", "seed_1"))):
    """Iteration by iteration, every run: a value loss, an evaluation at odd iterations."""
    for it in range(n):
        for k, run in enumerate(runs):
            yield Row(
                keys=(run[0], it, 10 * (it + 1)),
                run=run,
                step=10 * (it + 1),
                values={"train/value_loss": it + 0.25 * k, "eval/mean_deviation_deg": 5.0 + it if it % 2 else math.nan},
            )


def test_rows_reach_the_csv_and_each_runs_event_directory(tmp_path):
    log = ScalarLog(tmp_path, ["run", "iteration", "env_steps"], TAGS)
    log.rebuild([])
    log.append(list(_rows(3)))
    log.close()
    with open(tmp_path / scalar_log.PROGRESS, newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0]) == ["run", "iteration", "env_steps", *TAGS]
    assert len(rows) == 6 and rows[0]["eval/mean_deviation_deg"] == "" and rows[2]["eval/mean_deviation_deg"] == "6.0"
    a = _scalars(tmp_path / "tb" / "a" / "seed_0")
    assert a["train/value_loss"] == [(10, 0.0), (20, 1.0), (30, 2.0)]
    assert a["eval/mean_deviation_deg"] == [(20, 6.0)]  # NaN: no event
    b = _scalars(tmp_path / "tb" / "b%2Fc" / "seed_1")  # "/" in a name is not a directory (store.file_names)
    assert b["train/value_loss"] == [(10, 0.25), (20, 1.25), (30, 2.25)]
    back = scalar_log.read_rows(tmp_path, ["run"], ["env_steps", *TAGS])
    assert back[("a",)]["env_steps"] == [10.0, 20.0, 30.0] and math.isnan(back[("a",)][TAGS[1]][0])


def test_a_single_run_logs_into_tb_itself(tmp_path):
    log = ScalarLog(tmp_path, ["iteration"], ["x"])
    log.rebuild([Row(keys=(0,), run=(), step=5, values={"x": 1.5})])
    log.close()
    assert _scalars(tmp_path / "tb") == {"x": [(5, 1.5)]}


def test_a_rebuild_after_a_torn_append_equals_the_uninterrupted_logs(tmp_path):
    whole, torn = tmp_path / "whole", tmp_path / "torn"
    keys = ["run", "iteration", "env_steps"]
    for d in (whole, torn):
        d.mkdir()
    a = ScalarLog(whole, keys, TAGS)
    a.rebuild([])
    rows = list(_rows(4))
    for i in range(0, 8, 2):
        a.append(rows[i : i + 2])
    a.close()
    b = ScalarLog(torn, keys, TAGS)
    b.rebuild([])
    for i in range(0, 6, 2):
        b.append(rows[i : i + 2])
    b.close()
    with open(torn / scalar_log.PROGRESS, "a") as fh:
        fh.write("a,3,40,3.")  # a kill in the middle of the fourth append
    c = ScalarLog(torn, keys, TAGS)  # the resume: the record holds 4 iterations
    c.rebuild(rows)
    c.close()
    assert (torn / scalar_log.PROGRESS).read_text() == (whole / scalar_log.PROGRESS).read_text()
    for run in (("a", "seed_0"), ("b%2Fc", "seed_1")):
        assert _scalars(torn.joinpath("tb", *run)) == _scalars(whole.joinpath("tb", *run))


def test_sb3_values_follow_sb3s_conventions():
    fields = {
        "eval_deviation": 3.0,
        "eval_voltage": 2.0,
        "policy_loss": 0.1,
        "value_loss": 4.0,
        "entropy": 1.4,
        "approx_kl": 0.01,
        "clip_fraction": 0.2,
        "rollout_reward": -1.0,
        "rollout_voltage": 3.0,
        "episodes": 2,
    }
    v = scalar_log.sb3_values(fields, evaluated=True)
    assert set(v) == set(scalar_log.SCALARS)
    assert v["train/entropy_loss"] == -1.4 and v["eval/mean_deviation_deg"] == 3.0 and v["rollout/episodes"] == 2.0
    v = scalar_log.sb3_values({**fields, "value_loss": None}, evaluated=False)
    assert math.isnan(v["eval/mean_deviation_deg"]) and math.isnan(v["eval/mean_abs_voltage"])
    assert math.isnan(v["train/value_loss"])  # a non-finite loss, recorded as None


def test_a_studys_tensorboard_speaks_sb3(tiny_sweep_run):
    """SB3's tags in a study's events, each value against an independent computation: the
    evaluation's return and length by running the policy it scored (the initial one, PRNGKey(seed))
    through the gymnasium adapter step by step; time/fps from the chunk times of the manifest."""
    import json

    import numpy as np

    from aero_jax import api
    from aero_jax.learner import ppo
    from aero_jax.learner.policy_files import LoadedPolicy
    from aero_jax.sweep import spec as sweep_spec
    from aero_jax.task import evaluation

    out = tiny_sweep_run.out
    sweep = sweep_spec.build(str(tiny_sweep_run.toml))
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["layout"]["runs_at_once"] >= sweep.n_runs  # one group: the chunks are its
    chunk_s = np.cumsum(manifest["chunk_wall_s"])
    for r, (arm, seed) in enumerate([(a, s) for a in sweep.arm_names for s in range(sweep.seeds)]):
        events = _scalars(out / "tb" / arm / f"seed_{seed}")
        assert {
            "time/total_timesteps",
            "time/fps",
            "train/learning_rate",
            "eval/mean_reward",
            "eval/mean_ep_length",
            "train/value_loss",
            "eval/mean_deviation_deg",
        } <= set(events)
        assert events["time/total_timesteps"] == [(2048, 2048.0), (4096, 4096.0)]
        assert [v for _, v in events["train/learning_rate"]] == [pytest.approx(3e-4)] * 2
        assert events["time/fps"] == [(2048 * (k + 1), float(int(2048 * (k + 1) / chunk_s[k]))) for k in range(2)]
        # The first evaluation (step 2048, EvalCallback's step) scored the initial policy.
        env_params = sweep.arms[r // sweep.seeds].env_params()
        initial = ppo.init_train_state(sweep.config, env_params, _key(seed)).params
        policy = LoadedPolicy(
            params=_numpy_tree(initial),
            env_params=evaluation.eval_params(env_params),
            arm=arm,
            seed=seed,
            hidden=sweep.config.hidden,
        )
        episode = api.evaluate(policy)
        ((step, reward),) = events["eval/mean_reward"][:1]
        assert step == 2048 and reward == pytest.approx(float(episode.episode_rewards[0]), rel=1e-4)
        assert events["eval/mean_ep_length"][0] == (2048, float(episode.episode_lengths[0])) == (2048, 800.0)


def _key(seed: int):
    import jax

    return jax.random.PRNGKey(seed)


def _numpy_tree(tree):
    import jax
    import numpy as np

    return jax.tree.map(np.asarray, tree)


def test_a_log_written_before_the_sb3_columns_reads_with_them_as_nan(tmp_path):
    """A study still running under an older aero_jax (no SB3-derived columns): peek reads it."""
    from aero_jax.sweep import live_log

    (tmp_path / "progress.csv").write_text(
        "arm,seed,iteration,env_steps,train/value_loss,eval/mean_deviation_deg\na,0,0,2048,0.5,\na,0,1,4096,0.25,7.5\n"
    )
    runs = live_log.read_progress(tmp_path)
    assert runs[("a", 0)]["eval/mean_deviation_deg"][1] == 7.5
    assert all(math.isnan(v) for v in runs[("a", 0)]["eval/mean_reward"])
