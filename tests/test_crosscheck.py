"""The SB3 cross-check: its statistics, its evaluation (the same definition as the JAX side),
and an end-to-end run on a tiny budget. Needs the [sb3] extra for the runs."""

import csv
import json

import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("gymnasium")

from aero_jax.gym import Aero2PitchEnv  # noqa: E402
from aero_jax.sweep import report  # noqa: E402
from aero_jax.task import env as env_lib  # noqa: E402
from aero_jax.task import evaluation, formulation
from aero_jax.tools import crosscheck


def test_statistics_reproduce_the_papers_table_conventions():
    # Three of ten runs reach 4 deg at 850k, 900k, 910k: the paper's "886667 +- 26247 (30 %)"
    # (Baseline with long episodes), which needs the population std.
    step = np.arange(1, 101) * 10_000
    dev = np.full((10, 100), 5.0)
    for run, hit in enumerate([850_000, 900_000, 910_000]):
        dev[run, step >= hit] = 3.0
    c = crosscheck.Curves(
        step=step, deviation=dev, voltage=np.ones_like(dev), crashed=np.zeros(dev.shape, bool), seconds=1.0
    )
    s = crosscheck.summarize(c)
    assert s["steps_to_4_mean"] == pytest.approx(886_667, abs=1)
    assert s["steps_to_4_std"] == pytest.approx(26_247, abs=1)
    assert s["success_rate"] == pytest.approx(0.3)
    assert s["deviation_mean"] == pytest.approx(0.3 * 3.0 + 0.7 * 5.0) and s["seeds"] == 10
    # The sweep report's z: the paper's Baseline with normalisation against Baseline, deviation: -2.03.
    assert report.z_score(2.91, 0.23, 6.88, 1.94) == pytest.approx(-2.03, abs=0.005)
    assert np.isnan(report.z_score(float("nan"), 0.0, 1.0, 1.0))
    # One zero-spread behaviour: two constants have no z, equal or not.
    assert np.isnan(report.z_score(1.0, 0.0, 1.0, 0.0)) and np.isnan(report.z_score(2.0, 0.0, 1.0, 0.0))


def test_no_success_is_nan():
    c = crosscheck.Curves(
        step=np.array([10, 20]),
        deviation=np.full((2, 2), 5.0),
        voltage=np.ones((2, 2)),
        crashed=np.zeros((2, 2), bool),
        seconds=1.0,
    )
    s = crosscheck.summarize(c)
    assert np.isnan(s["steps_to_4_mean"]) and np.isnan(s["steps_to_4_std"]) and s["success_rate"] == 0.0


def test_arms_are_those_of_the_ablations_sweep():
    import jax

    from aero_jax.sweep import spec

    def same(a, b):
        la, ta = jax.tree.flatten(a)
        lb, tb = jax.tree.flatten(b)
        return ta == tb and all(np.array_equal(x, y, equal_nan=True) for x, y in zip(la, lb))

    sweep = spec.load("ablations")
    for arm in crosscheck.ARMS:
        assert same(crosscheck.arm_params(arm), sweep.arm(arm).env_params())
    # the preset the cross-check named before gives the same parameters
    assert same(crosscheck.arm_params("new_setting+action_penalty"), env_lib.make_params("new_setting+action_penalty"))
    with pytest.raises(ValueError, match="valid arms"):
        crosscheck.arm_params("no_such_arm")


@pytest.mark.parametrize("arm", ["baseline", "baseline+norm"])
def test_gym_side_evaluation_equals_the_jax_evaluation(arm):
    """The SB3 callback's profile run on the gym env scores a policy exactly as
    evaluation.evaluate does in JAX (same env, same trace, same metrics)."""
    params = crosscheck.arm_params(arm)
    gain = 30.0 if arm == "baseline" else 30.0 / 24.0  # volts per rad, in the arm's action units
    scale = float(params.formulation.pitch_scale) if arm == "baseline+norm" else 1.0

    def policy_np(obs):
        return np.array([gain * scale * (obs[2] - obs[0])], np.float32)

    def policy_jax(obs):
        return gain * scale * (obs[2] - obs[0])

    eval_env = Aero2PitchEnv(params=evaluation.eval_params(params))
    m_gym = crosscheck.profile_evaluation(policy_np, eval_env, params)
    m_jax, _ = evaluation.evaluate(policy_jax, params)
    assert float(m_gym.deviation_deg) == pytest.approx(float(m_jax.deviation_deg), rel=1e-5)
    assert float(m_gym.voltage) == pytest.approx(float(m_jax.voltage), rel=1e-5)
    assert bool(m_gym.crashed) == bool(m_jax.crashed)


def test_a_crash_is_scored_as_the_jax_evaluation_scores_it():
    params = env_lib.make_params("baseline", end_stop=float("inf"))
    eval_env = Aero2PitchEnv(params=evaluation.eval_params(params))
    m_gym = crosscheck.profile_evaluation(lambda obs: np.array([24.0], np.float32), eval_env, params)
    m_jax, _ = evaluation.evaluate(lambda obs: jnp.float32(24.0), params)
    assert bool(m_gym.crashed) and bool(m_jax.crashed)
    assert float(m_gym.deviation_deg) == pytest.approx(float(m_jax.deviation_deg), rel=1e-5)
    assert float(m_gym.voltage) == pytest.approx(float(m_jax.voltage), rel=1e-5)


def _read(path):
    with open(path) as fh:
        return list(csv.DictReader(fh))


def _args(out, steps: int, seeds: int, trainers: str | None = None, jobs: int | None = None) -> list[str]:
    """The cross-check's arguments for the ``baseline`` arm with an evaluation every 2,048 steps."""
    return [
        *("--steps", str(steps), "--seeds", str(seeds), "--arms", "baseline"),
        *(("--trainers", trainers) if trainers else ()),
        *("--eval-freq", "2048"),
        *(("--jobs", str(jobs)) if jobs else ()),
        *("--out", str(out)),
    ]


def test_sb3_side_tiny_run(tmp_path):
    pytest.importorskip("stable_baselines3")
    # eval_freq >= n_steps: the aero_jax side records at most one evaluation per rollout, and
    # the config is validated for both trainers alike.
    crosscheck.main(_args(tmp_path, 4096, 1, trainers="sb3"))
    rows = _read(tmp_path / "curves.csv")
    assert [int(r["step"]) for r in rows] == [2048, 4096]  # EvalCallback's timing
    # The first evaluation runs the untrained policy (mean ~ 0 V): about the profile's mean |r|.
    assert float(rows[0]["deviation"]) == pytest.approx(np.mean(np.abs(evaluation_profile_deg())), abs=2.0)
    assert _read(tmp_path / "z.csv") == []  # one trainer: nothing to compare


def evaluation_profile_deg():
    return np.repeat(np.asarray(formulation.EVAL_PROFILE_DEG), 100)


@pytest.mark.slow
def test_end_to_end_tiny(tmp_path):
    """Both trainers, 4096 steps, 1 seed (most of the time is the compilation of ppo.train)."""
    pytest.importorskip("stable_baselines3")
    crosscheck.main(_args(tmp_path, 4096, 1))
    table = _read(tmp_path / "table.csv")
    assert list(table[0]) == crosscheck.TABLE_COLUMNS
    assert {r["trainer"] for r in table} == {"sb3", "aero_jax"}
    z = _read(tmp_path / "z.csv")
    assert list(z[0]) == crosscheck.Z_COLUMNS and z[0]["arm"] == "baseline"
    curves = _read(tmp_path / "curves.csv")
    for trainer in ("sb3", "aero_jax"):
        assert [int(r["step"]) for r in curves if r["trainer"] == trainer] == [2048, 4096]
    # Both evaluate the untrained policy at 2048 (SB3 fires inside the first rollout): two
    # near-zero policies on the same profile.
    first = {r["trainer"]: float(r["deviation"]) for r in curves if r["step"] == "2048"}
    assert first["sb3"] == pytest.approx(first["aero_jax"], abs=1.5)
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert manifest["steps_per_run"] == 4096 and manifest["versions"]["jax"]
    assert (tmp_path / "curves.png").stat().st_size > 10_000


def test_stored_runs_are_reused(tmp_path, monkeypatch):
    """A second call with the same budget trains nothing: an interrupted cross-check resumes.
    With another budget the stored runs do not match and are trained again."""
    pytest.importorskip("stable_baselines3")
    args = _args(tmp_path, 2048, 2, trainers="sb3", jobs=2)
    crosscheck.main(args)
    first = _read(tmp_path / "curves.csv")
    assert sorted(p.name for p in (tmp_path / "runs").iterdir()) == [
        "baseline__sb3__seed0.json",
        "baseline__sb3__seed1.json",
    ]

    def no_training(*a, **k):
        raise AssertionError("a stored run was trained again")

    monkeypatch.setattr(crosscheck, "run_sb3", no_training)
    crosscheck.main(args)
    assert _read(tmp_path / "curves.csv") == first
    other_budget = _args(tmp_path, 4096, 1, trainers="sb3")  # in-process (--jobs 1): patched
    with pytest.raises(AssertionError, match="trained again"):
        crosscheck.main(other_budget)


def test_main_from_stored_runs_writes_every_output(tmp_path, monkeypatch):
    """Parse, take the stored runs (nothing trained, no SB3 needed), tabulate, write: the table,
    the z scores, the curves and the manifest with the floor's versions and machine."""
    monkeypatch.setattr(crosscheck, "_require_sb3", lambda torch_threads: None)
    monkeypatch.setattr(crosscheck, "run_sb3", lambda *a, **k: pytest.fail("a stored SB3 run was trained"))
    monkeypatch.setattr(crosscheck, "run_aero_jax", lambda *a, **k: pytest.fail("a stored run was trained"))
    args = _args(tmp_path, 4096, 2)
    config = crosscheck.ppo_config(crosscheck.parse_args(args))
    key = {"steps": config.steps_per_run, "eval_freq": config.eval_freq}
    run = lambda dev: {
        "step": [2048, 4096],
        "deviation": dev,
        "voltage": [2.0, 1.0],  # noqa: E731
        "crashed": [False, False],
        "seconds": 10.0,
    }
    runs = tmp_path / "runs"
    runs.mkdir()
    (runs / "baseline__aero_jax.json").write_text(json.dumps({"key": key, "seeds": [run([9.0, 3.0]), run([9.0, 5.0])]}))
    for seed, dev in enumerate([[10.0, 3.5], [10.0, 4.5]]):
        (runs / f"baseline__sb3__seed{seed}.json").write_text(json.dumps({"key": key, **run(dev)}))
    out = crosscheck.main(args)
    table = _read(tmp_path / "table.csv")
    assert [(r["arm"], r["trainer"]) for r in table] == [("baseline", "aero_jax"), ("baseline", "sb3")]
    assert float(table[0]["deviation_mean"]) == pytest.approx(4.0) and float(table[1]["success_rate"]) == 0.5
    z = _read(tmp_path / "z.csv")
    assert float(z[0]["z_deviation"]) == pytest.approx(report.z_score(4.0, 0.5, 4.0, 1.0))
    assert len(_read(tmp_path / "curves.csv")) == 2 * 2 * 2  # trainers x seeds x evaluations
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert manifest == json.loads(json.dumps(out["manifest"], default=float))
    assert manifest["seconds"] == {"baseline": {"aero_jax": 20.0, "sb3": 20.0}}
    assert manifest["versions"]["jax"] and "stable_baselines3" in manifest["versions"]
    assert set(manifest["machine"]) == {"platform", "processor"}
    assert (tmp_path / "curves.png").read_bytes()[:4] == b"\x89PNG"
