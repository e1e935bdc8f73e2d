"""The sweep: configuration errors, the paper's z statistic, the smoke sweep end to end, resume."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

from aero_jax.config import ConfigError
from aero_jax.learner.policy_files import load_policy
from aero_jax.sweep import cli as sweep
from aero_jax.sweep import report
from aero_jax.sweep import spec as sweep_config

# The smoke sweep: conftest's tiny sweep (sweep_toml) with SB3's network, the arms baseline and
# baseline+norm, 3 rollouts.
SMOKE = dict(total_timesteps=6144, hidden=None, arms="norm")


# --------------------------------------------------------------------------------------
# The paper's statistic
# --------------------------------------------------------------------------------------


def test_z_score_matches_the_papers_table():
    # Table 2, "New setting without normalization" vs "New setting", deviation:
    # (3.72 - 3.05) / sqrt(1.27^2 + 0.15^2) = 0.67 / 1.27883 = 0.5239 -> 0.52, neutral.
    z = report.z_score(3.72, 1.27, 3.05, 0.15)
    assert z == pytest.approx(0.67 / math.sqrt(1.27**2 + 0.15**2))
    assert round(z, 2) == 0.52
    assert report.arrow(z) == "neutral"
    # Voltage of the same row: (3.84 - 21.47) / sqrt(0.63^2 + 2.28^2) = -7.45 (paper: -7.45, up).
    z = report.z_score(3.84, 0.63, 21.47, 2.28)
    assert round(z, 2) == -7.45 and report.arrow(z) == "up"
    # Baseline with normalization, voltage: (8.78 - 2.81) / sqrt(5.42^2 + 0.37^2) = 1.10, down.
    z = report.z_score(8.78, 5.42, 2.81, 0.37)
    assert round(z, 2) == 1.10 and report.arrow(z) == "down"
    # Steps where the reference never reached 4 degrees: n/a with an up arrow (paper's rows A-D).
    assert report.steps_arrow(math.nan, arm_success=1.0, ref_success=0.0) == "up"
    assert report.steps_arrow(math.nan, arm_success=0.0, ref_success=0.0) == "neutral"
    assert math.isnan(report.z_score(None, None, 1.0, 1.0))


def test_table_rows_statistics_by_hand():
    base = report.ArmStats(
        "baseline",
        "Baseline",
        None,
        2,
        steps=np.array([-1, -1]),
        deviation=np.array([6.0, 8.0]),
        voltage=np.array([2.0, 3.0]),
    )
    arm = report.ArmStats(
        "b+n",
        "B+N",
        "baseline",
        2,
        steps=np.array([40000, -1]),
        deviation=np.array([3.0, 3.0]),
        voltage=np.array([10.0, 12.0]),
    )
    rows = report.table_rows([base, arm])
    r = rows[1]
    assert r["success_rate"] == 0.5
    assert r["steps_to_4_mean"] == 40000 and r["steps_to_4_std"] == 0.0
    # deviation: (3 - 7) / sqrt(0^2 + 1^2) = -4 (population std of [6, 8] is 1).
    assert r["z_deviation"] == pytest.approx(-4.0)
    # voltage: (11 - 2.5) / sqrt(1^2 + 0.5^2) = 7.6026
    assert r["z_voltage"] == pytest.approx(8.5 / math.sqrt(1.25))
    assert r["z_steps"] is None and r["_steps_arrow"] == "up"
    text = report.to_csv(rows)
    header = text.splitlines()[0].split(",")
    assert header[: len(report.TABLE_COLUMNS)] == report.TABLE_COLUMNS
    md = report.to_markdown(rows)
    assert "never (0/2)" in md and "40000 ± 0 (1/2)" in md and "-4.00 ↑" in md
    assert "z steps" in md and "z deviation" in md and "z voltage" in md and "↑ better (z < −1)" in md
    # The uncertainty by hand: Wilson of 1 of 2 is [0.0945, 0.9055]; deviations [3, 3] against
    # [6, 8] by permutation (2 runs a side): of the C(4, 2) = 6 splits, the observed and its
    # mirror reach |difference| 4 -> p = 2/6; Fisher 1 of 2 against 0 of 2: p = 1.
    assert (r["success_ci_low"], r["success_ci_high"]) == (
        pytest.approx(0.0945, abs=1e-4),
        pytest.approx(0.9055, abs=1e-4),
    )
    assert r["p_deviation"] == pytest.approx(1 / 3) and r["p_deviation_test"] == "permutation"
    assert r["p_success"] == pytest.approx(1.0) and r["p_better_deviation"] == 1.0
    assert r["deviation_ci_low"] == r["deviation_ci_high"] == 3.0 and r["steps_to_4_ci_low"] is None
    assert "| B+N | 1/2 [9, 91 %] | 1.00 F | 40000 (one run) |" in md and "0.33 perm" in md


def test_steps_z_follows_the_papers_rule_and_the_strict_one_on_request():
    # The dead-band Baseline: one success (930k) has zero spread. The paper computes z from a
    # single success ("940000 +- 0"): (25000 - 930000) / sqrt(4082.48^2 + 0) = -221.68, up; the
    # strict rule (two successes a side) leaves it undefined.
    one = report.ArmStats(
        "baseline",
        "Baseline",
        None,
        3,
        steps=np.array([930000, -1, -1]),
        deviation=np.array([7.0, 8.0, 9.0]),
        voltage=np.array([2.5, 2.6, 2.7]),
    )
    arm = report.ArmStats(
        "b+n",
        "B+N",
        "baseline",
        3,
        steps=np.array([20000, 25000, 30000]),
        deviation=np.array([3.0, 3.5, 4.0]),
        voltage=np.array([10.0, 12.0, 14.0]),
    )
    assert report.steps_z(arm, one) == pytest.approx((25000 - 930000) / np.std([20000, 25000, 30000]))
    assert math.isnan(report.steps_z(arm, one, min_successes=report.STRICT_MIN_SUCCESSES))
    r = report.table_rows([one, arm])[1]
    assert r["z_steps"] == pytest.approx(-221.68, abs=0.01) and r["_steps_arrow"] == "up"
    single = report.ArmStats(
        "x",
        "X",
        "baseline",
        3,
        steps=np.array([20000, -1, -1]),
        deviation=np.array([3.0, 3.5, 4.0]),
        voltage=np.array([10.0, 12.0, 14.0]),
    )
    assert math.isnan(report.steps_z(single, one))  # one success each side: both spreads 0, no z


# --------------------------------------------------------------------------------------
# Configuration errors: named file, key and choices; raised before anything compiles
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "edit, needles",
    [
        (
            lambda t: t.replace('preset = "baseline"\nreference', 'preset = "basline"\nreference'),
            ["arms.baseline+norm", "basline", "valid presets", "new_setting"],
        ),
        (lambda t: t.replace("seeds = 2", "sedes = 2"), ["[sweep]", "sedes", "valid keys", "seeds"]),
        (lambda t: t.replace("seeds = 2", 'seeds = "two"'), ["seeds", "int", "two"]),
        (
            lambda t: t.replace('reference = "baseline"', 'reference = "baseline_x"'),
            ["reference", "baseline_x", "valid arms", "baseline"],
        ),
        (
            lambda t: t.replace("normalize_action = true", "normalise_action = true"),
            ["arms.baseline+norm.overrides", "normalise_action", "valid fields", "normalize_action"],
        ),
        (lambda t: t.replace("normalize_action = true", "normalize_action = 1"), ["normalize_action", "true or false"]),
        (lambda t: t + "\n[ppo]\nlerning_rate = 1e-3\n", ["[ppo]", "lerning_rate", "valid fields", "learning_rate"]),
        (lambda t: t + "\n[extra]\nx = 1\n", ["[extra]", "valid tables"]),
    ],
)
def test_config_errors_name_file_key_and_choices(tmp_path, sweep_toml, edit, needles):
    path = sweep_toml.write(tmp_path, edit(sweep_toml.text(**SMOKE)))
    with pytest.raises(ConfigError) as err:
        sweep_config.build(str(path))
    msg = str(err.value)
    assert str(path) in msg
    for needle in needles:
        assert needle in msg, (needle, msg)


def test_cli_errors_leave_nothing_behind(tmp_path, capsys, sweep_toml):
    path = sweep_toml.write(tmp_path, **SMOKE)
    out = tmp_path / "out"
    assert sweep.main([str(path), "--arms", "baseline,nope", "--out", str(out)]) == 2
    assert "nope" in capsys.readouterr().err and not out.exists()
    assert sweep.main(["no_such_sweep"]) == 2
    assert "valid sweeps" in capsys.readouterr().err
    out.mkdir()
    (out / "table.md").write_text("x")  # a file a sweep writes
    assert sweep.main([str(path), "--out", str(out)]) == 2  # exists: refused without --force
    assert "--resume" in capsys.readouterr().err and (out / "table.md").exists()


def test_shipped_sweeps_are_valid():
    spec = sweep_config.load("ablations")
    assert spec.arm_names == [
        "baseline",
        "baseline+norm",
        "baseline+norm_obs",
        "baseline+norm_action",
        "baseline+random_targets",
        "baseline+long_episodes",
        "baseline+random_initial_pitch",
        "new_setting",
        "new_setting-norm",
        "new_setting-norm_obs",
        "new_setting-norm_action",
        "new_setting-random_targets",
        "new_setting-long_episodes",
        "new_setting-random_initial_pitch",
        "new_setting+action_penalty",
    ]
    assert spec.seeds == 10 and spec.resolve().config.n_iterations == 489
    for a in spec.arms:
        assert a.reference == (
            None
            if a.name in ("baseline", "new_setting")
            else ("baseline" if a.name.startswith("baseline") else "new_setting")
        )
    assert sweep_config.load("smoke").seeds == 2
    # --steps rounds up to whole rollouts, as SB3 does.
    assert spec.select(steps=20000).resolve().config.steps_per_run == 10 * 2048


# --------------------------------------------------------------------------------------
# End to end, and resume
# --------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory, sweep_toml):
    tmp = tmp_path_factory.mktemp("smoke")
    path = sweep_toml.write(tmp, **SMOKE)
    out = tmp / "out"
    assert sweep.main([str(path), "--out", str(out)]) == 0
    return path, out


def test_smoke_sweep_outputs(smoke_run):
    _, out = smoke_run
    for name in (
        "metrics.npz",
        "table.csv",
        "table.md",
        "table.tex",
        "curves.png",
        "eval_trace.png",
        "manifest.json",
        "policies.json",
    ):
        assert (out / name).is_file(), name
    assert [p.name for p in (out / "checkpoint").iterdir() if p.name.startswith("step_")] == [
        "step_000003"
    ]  # the final one
    with open(out / "table.csv") as fh:
        rows = list(csv.DictReader(fh))
    arms = [r for r in rows if r["arm"] in ("baseline", "baseline+norm")]
    assert len(arms) == 2
    for r in arms:
        for k in ("deviation_mean", "deviation_std", "voltage_mean", "voltage_std", "success_rate"):
            assert np.isfinite(float(r[k])), k
        assert 0.0 <= float(r["success_rate"]) <= 1.0
    m = np.load(out / "metrics.npz")
    assert m["deviation"].shape == (2, 2, 3) and np.all(np.isfinite(m["deviation"]))
    assert list(m["eval_steps"]) == [2048, 4096, 6144]
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["seeds"] == 2 and manifest["steps_per_run"] == 6144
    assert 0.1 < manifest["peak_rss_gib"] < 24  # a real measurement: at least the JAX runtime, at most this machine
    assert set(manifest["arms"]) == {"baseline", "baseline+norm"}
    pol = load_policy(out, "baseline+norm", 1)
    assert bool(pol.env_params.formulation.normalize_action)
    assert pol.params["actor"]["Dense_0"]["kernel"].shape == (3, 64)
    with pytest.raises(ValueError, match="valid arms"):
        load_policy(out, "nope", 0)


@pytest.mark.slow
def test_resume_gives_the_same_numbers(smoke_run, tmp_path, monkeypatch):
    path, full_out = smoke_run
    out = tmp_path / "resumed"
    # "Interrupted" after 2 of 3 chunks through the command, as a user's run is: the command sets
    # the XLA flags the checkpoint records, and the resume checks them (an in-process
    # runner.run_sweep records the session's flags, which the command's resume refuses).
    monkeypatch.setenv(sweep.STOP_ENV, "2")
    assert sweep.main([str(path), "--out", str(out)]) == sweep.EXIT_STOPPED
    monkeypatch.delenv(sweep.STOP_ENV)
    assert (out / "checkpoint" / "latest.json").is_file()
    assert sweep.main([str(path), "--out", str(out), "--resume"]) == 0
    a, b = np.load(full_out / "metrics.npz"), np.load(out / "metrics.npz")
    for key in ("deviation", "voltage", "train_policy_loss", "train_value_loss", "final_deviation"):
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def test_runs_at_once_default_comes_from_parallel(tmp_path, monkeypatch, sweep_toml):
    from aero_jax.store.checkpointer import Checkpointer
    from aero_jax.sweep import parallel, runner

    seen = {}

    def two_at_once(n_runs, cores=None, processes=1, accelerator=False, memory_cap=None):
        seen.update(n_runs=n_runs, processes=processes, accelerator=accelerator)
        return 2

    monkeypatch.setattr(parallel, "default_runs_at_once", two_at_once)
    spec = sweep_config.build(str(sweep_toml.write(tmp_path, **SMOKE)))
    out = tmp_path / "grouped"
    runner.prepare_out_dir(out, resume=False, force=False)
    assert runner.run_sweep(spec, out, stop_after_chunks=1) is None
    assert seen == {"n_runs": 4, "processes": 1, "accelerator": False}  # a CPU host, one process
    meta = Checkpointer(out / "checkpoint").latest()
    assert meta["hash_parts"]["layout"]["runs_at_once"] == 2  # 4 runs as 2 groups of 2


@pytest.mark.slow
def test_a_resume_at_a_group_boundary_starts_the_next_group_fresh(tmp_path, sweep_toml):
    """Stopped right after group 0 ended (4 runs as 2 groups of 2, 3 chunks each), the resume
    trains group 1 from its own initial state (it once continued from group 0's): the numbers of
    the uninterrupted grouped run, bit for bit."""
    import jax

    from aero_jax.sweep import runner

    spec = sweep_config.build(str(sweep_toml.write(tmp_path, **SMOKE)))
    for name in ("full", "stopped"):
        runner.prepare_out_dir(tmp_path / name, resume=False, force=False)
    full = runner.run_sweep(spec, tmp_path / "full", max_parallel=2)
    assert runner.run_sweep(spec, tmp_path / "stopped", max_parallel=2, stop_after_chunks=3) is None
    resumed = runner.run_sweep(spec, tmp_path / "stopped", max_parallel=2, resume=True)
    for a, b in zip(
        jax.tree.leaves((full.metrics, full.final_params)), jax.tree.leaves((resumed.metrics, resumed.final_params))
    ):
        np.testing.assert_array_equal(a, b)


def test_a_finished_sweep_is_named_as_such(tmp_path):
    """The committed results/ablations/ is a finished sweep: the refusal says so and how on."""
    from aero_jax.config import ConfigError
    from aero_jax.sweep import runner

    out = tmp_path / "ablations"
    out.mkdir()
    (out / "manifest.json").write_text("{}")
    with pytest.raises(ConfigError, match="finished sweep.*--force.*--out DIR"):
        runner.prepare_out_dir(out, resume=False, force=False)
    runner.prepare_out_dir(out, resume=False, force=True)
    assert out.is_dir() and not any(out.iterdir())


# --------------------------------------------------------------------------------------
# The runner's callback seam, the early first iteration, SIGTERM (#35 item 2)
# --------------------------------------------------------------------------------------


def test_a_chunk_run_as_its_first_iteration_then_the_rest_gives_the_whole_chunks_numbers():
    """The session's first chunk runs as [first, first + 1) and then the rest, by the same
    program (make_chunk_fn's [first, stop]): state and metrics equal one call over the chunk."""
    import jax
    import jax.numpy as jnp

    from aero_jax.learner import ppo
    from aero_jax.sweep import runner
    from aero_jax.task import env

    config = ppo.PPOConfig.from_defaults(
        n_steps=64, batch_size=32, n_epochs=2, hidden=(8, 8), total_timesteps=192, eval_freq=64
    )
    params = env.stack([env.make_params("baseline"), env.make_params("new_setting")])
    keys = jnp.stack([jax.random.PRNGKey(i) for i in (0, 1)])
    init = jax.jit(jax.vmap(lambda e, k: ppo.init_train_state(config, e, k)))
    chunk = runner.make_chunk_fn(config, 3)
    whole_state, whole = chunk(params, init(params, keys), runner._span(0, 3), {})
    state, first = chunk(params, init(params, keys), runner._span(0, 1), {})
    state, rest = chunk(params, state, runner._span(1, 3), {})
    for a, b in zip(jax.tree.leaves(whole_state), jax.tree.leaves(state)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for name in ("eval_deviation", "policy_loss", "value_loss", "rollout_reward", "eval_step"):
        w, f, r = (np.asarray(getattr(m, name)) for m in (whole, first, rest))
        np.testing.assert_array_equal(w[:, :1], f[:, :1], err_msg=name)
        np.testing.assert_array_equal(w[:, 1:], r[:, :2], err_msg=name)
    # Past stop, iterations are skipped as those past the last one are: no evaluation, zero losses.
    assert (np.asarray(first.eval_step)[:, 1:] == -1).all() and (np.asarray(first.policy_loss)[:, 1:] == 0).all()


def test_callbacks_see_every_chunk_and_a_first_iteration_before_the_first_checkpoint(tmp_path, sweep_toml, capsys):
    from aero_jax.sweep import runner

    path = sweep_toml.write(tmp_path, seeds=1, total_timesteps=3 * 2048, chunk_iterations=2)
    spec = sweep_config.build(str(path))
    out = tmp_path / "out"
    runner.prepare_out_dir(out, resume=False, force=False)
    seen = []

    def callback(event):
        rows = (out / "progress.csv").read_text().count("\n") - 1  # the header is written at the start
        seen.append(
            (
                event.chunk,
                event.lo,
                event.hi,
                event.done,
                event.checkpointed,
                (out / "checkpoint" / "latest.json").is_file(),
                rows,
            )
        )
        assert np.isfinite(np.asarray(event.metrics.policy_loss)[event.runs.start, event.lo : event.hi]).all()
        assert event.params["log_std"].shape[0] == 1 * 2  # the group's rows: 2 arms x 1 seed

    result = runner.run_sweep(spec, out, callbacks=[callback])
    assert result is not None
    # The first iteration alone (no checkpoint, no logs yet), then the rest of chunk 0, then chunk 1.
    # (2 runs: 2 arms x 1 seed; a row per run and iteration in progress.csv)
    assert seen == [(0, 0, 1, 1, False, False, 0), (0, 0, 2, 2, True, True, 4), (1, 2, 3, 3, True, True, 6)]
    err = capsys.readouterr().err
    assert (
        "a first line after one iteration; the checkpoint, progress.csv and tb/ after the first chunk (2 iterations)"
        in err
    )
    lines = [x for x in err.splitlines() if "] iteration " in x]
    assert lines[0].startswith(f"[{spec.name}] iteration 1/3 ") and "from the first iteration" in lines[0]
    assert lines[1].startswith(f"[{spec.name}] iteration 2/3 ") and len(lines) == 3
    # A callback that returns True stops after that chunk, the checkpoint holding it.
    out2 = tmp_path / "stopped"
    runner.prepare_out_dir(out2, resume=False, force=False)
    assert runner.run_sweep(spec, out2, callbacks=[lambda e: e.checkpointed]) is None
    assert json.loads((out2 / "checkpoint" / "latest.json").read_text())["step"] == 1


def test_sigterm_is_handled_as_ctrl_c(tmp_path, capsys, monkeypatch, tiny_sweep_run):
    """A SIGTERM after the first checkpoint: one line, the lock released, exit 143, and a
    --resume from the checkpoint ends with the uninterrupted run's numbers, array by array."""
    import os
    import shutil
    import signal

    from aero_jax.sweep import runner

    real = runner.live_log_callback

    def terminated_after_the_first_chunk(log):
        inner = real(log)

        def on_chunk(event):
            inner(event)
            if event.checkpointed:
                os.kill(os.getpid(), signal.SIGTERM)  # a real signal, delivered to this process

        return on_chunk

    monkeypatch.setattr(runner, "live_log_callback", terminated_after_the_first_chunk)
    out = tmp_path / "out"
    before = signal.getsignal(signal.SIGTERM)
    assert sweep.main([str(tiny_sweep_run.toml), "--out", str(out)]) == 143
    assert signal.getsignal(signal.SIGTERM) is before  # the handler is the sweep's only while it runs
    err = capsys.readouterr().err
    lines = [x for x in err.splitlines() if "SIGTERM" in x]
    assert len(lines) == 1 and "terminated (SIGTERM); the last checkpoint in" in lines[0] and "intact" in lines[0]
    assert "Traceback" not in err and not (out / "manifest.json").exists()
    assert json.loads((out / "checkpoint" / "latest.json").read_text())["step"] == 1
    monkeypatch.setattr(runner, "live_log_callback", real)
    assert sweep.main([str(tiny_sweep_run.toml), "--out", str(out), "--resume"]) == 0  # the lock was released
    a, b = np.load(tiny_sweep_run.out / "metrics.npz"), np.load(out / "metrics.npz")
    assert sorted(a) == sorted(b)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    shutil.rmtree(out)
