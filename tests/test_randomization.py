"""Domain randomisation (aero_jax.task.randomization) and the robustness map.

Expected values are hand-worked (a uniform draw at u = 0.25 on [0.7, 1.3] is 0.85), come from
a fixed-plant environment built with the drawn values, or from the sweep's own final
evaluation of the same policies (an independent program)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from aero_jax.config import ConfigError
from aero_jax.task import env, evaluation
from aero_jax.task import randomization as rnd
from aero_jax.task.plant import Aero2Params

RANGES = {
    "thrust_scale": {"low": 0.7, "high": 1.3},
    "dead_zone": {"low": 0.0, "high": 1.5},
    "Dp": {"low": 0.7, "high": 1.5, "factor": True},
}


def _u(**values):
    """Uniforms [N_RANDOM] with the given fields' entries set (0.5 elsewhere)."""
    u = np.full((rnd.N_RANDOM,), 0.5, np.float32)
    for name, v in values.items():
        u[rnd.RANDOMIZABLE.index(name)] = v
    return jnp.asarray(u)


def test_draw_is_uniform_and_log_uniform_by_hand_and_keeps_other_fields():
    nominal = Aero2Params()
    ranges = rnd.resolve(
        {"thrust_scale": {"low": 0.7, "high": 1.3}, "kt_p": {"low": 1e-4, "high": 1e-2, "log": True}}, nominal, "t"
    )
    p = rnd.draw(ranges, nominal, _u(thrust_scale=0.25, kt_p=0.5))
    assert float(p.thrust_scale) == pytest.approx(0.85, rel=1e-6)
    assert float(p.kt_p) == pytest.approx(1e-3, rel=1e-5)  # sqrt(1e-4 * 1e-2)
    for name in ("Jp", "Dp", "Dm", "dead_zone", "end_stop"):  # not drawn: the nominal bit for bit
        assert np.float32(getattr(p, name)) == np.float32(getattr(nominal, name)), name
    assert p.substeps == nominal.substeps


def test_factor_ranges_multiply_the_nominal():
    ranges = rnd.resolve({"Dp": {"low": 0.7, "high": 1.5, "factor": True}}, Aero2Params(Dp=0.01), "t")
    table = ranges.table()
    assert table["Dp"]["low"] == pytest.approx(0.007, rel=1e-6)
    assert table["Dp"]["high"] == pytest.approx(0.015, rel=1e-6)


@pytest.mark.parametrize(
    "table, message",
    [
        ({"dt": {"low": 0.05, "high": 0.2}}, "'dt' cannot be randomised; valid fields: Jp"),
        ({"substeps": {"low": 5, "high": 20}}, "'substeps' cannot be randomised"),
        ({"thrust": {"low": 0.7, "high": 1.3}}, "valid fields:"),
        (
            {"dead_zone": {"low": -0.5, "high": 1.0}},
            "t.dead_zone.low: dead_zone = -0.5 is outside its valid range [0, 24)",
        ),
        ({"thrust_scale": {"low": 1.3, "high": 0.7}}, "t.thrust_scale: low = 1.3 is above high = 0.7"),
        ({"thrust_scale": {"low": 0.7}}, "t.thrust_scale: missing key 'high'"),
        ({"thrust_scale": {"low": 0.7, "high": float("nan")}}, "t.thrust_scale.high = nan must be a finite number"),
        ({"thrust_scale": {"low": 0.7, "high": 1.3, "spread": 1}}, "unknown key 'spread'"),
        ({"pitch_friction": {"low": 0.0, "high": 0.01, "log": True}}, "a log-uniform range needs low > 0"),
        ({"dead_zone": {"low": 0.5, "high": 2.0, "factor": True}}, "scales the nominal dead_zone = 0 to 0"),
        ({"thrust_scale": 1.0}, "t.thrust_scale: must be a table"),
    ],
)
def test_bad_ranges_are_refused_with_the_field_and_the_valid_choices(table, message):
    with pytest.raises(ConfigError) as err:
        rnd.resolve(table, Aero2Params(), "t")
    assert message in str(err.value)


def test_fixed_plant_environment_draws_what_it_always_drew():
    p = env.make_params("new_setting")
    key = jax.random.PRNGKey(3)
    assert p.randomization is None and env.noise_dim(p) == env.NOISE_DIM
    np.testing.assert_array_equal(env.draw_noise(key, p), jax.random.uniform(key, (env.NOISE_DIM,)))
    _, state = env.reset(key, p)
    assert state.plant_params is None
    assert evaluation.eval_params(env.make_params("new_setting", randomize=RANGES)).randomization is None


def test_each_episode_runs_on_its_drawn_plant():
    """A randomised episode equals, step for step, a fixed-plant episode on the drawn values."""
    p = env.make_params("new_setting", randomize=RANGES, episode_steps=1000)
    assert env.noise_dim(p) == env.NOISE_DIM + rnd.N_RANDOM
    _, state = env.reset(jax.random.PRNGKey(11), p)
    drawn = state.plant_params
    assert 0.7 <= float(drawn.thrust_scale) < 1.3 and 0.0 <= float(drawn.dead_zone) < 1.5
    assert 0.0056 <= float(drawn.Dp) < 0.012
    fixed = env.make_params(
        "new_setting",
        episode_steps=1000,
        thrust_scale=float(drawn.thrust_scale),
        dead_zone=float(drawn.dead_zone),
        Dp=float(drawn.Dp),
    )
    fixed_state = state.replace(plant_params=None)
    actions = jnp.asarray(np.sin(np.arange(30) / 3.0), jnp.float32)
    thetas, plants = [], []
    step = jax.jit(env.step_with_noise)
    for t, a in enumerate(actions):
        noise = jax.random.uniform(jax.random.PRNGKey(100 + t), (env.noise_dim(p),))
        _, state, _, _, _, info = step(noise, state, a, p)
        _, fixed_state, _, _, _, finfo = step(noise[: env.NOISE_DIM], fixed_state, a, fixed)
        thetas.append((float(info["theta"]), float(finfo["theta"])))
        plants.append(float(info["plant"].thrust_scale))
    got, want = np.asarray(thetas).T
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)
    assert np.ptp(got) > 0.01  # the beam moved: the comparison saw the plant
    assert plants == [float(drawn.thrust_scale)] * len(plants)  # one plant per episode


def test_a_new_episode_draws_a_new_plant_and_the_draws_fill_the_range():
    p = env.make_params("new_setting", randomize=RANGES, episode_steps=2)
    _, state = env.reset(jax.random.PRNGKey(0), p)
    first = float(state.plant_params.thrust_scale)
    for t in range(2):
        _, state, *_ = env.step(jax.random.PRNGKey(t + 1), state, 0.0, p)
    assert float(state.plant_params.thrust_scale) != first  # truncated at 2 steps: reset, redrawn
    keys = jax.random.split(jax.random.PRNGKey(5), 4000)
    draws = np.asarray(jax.vmap(lambda k: env.reset(k, p)[1].plant_params.thrust_scale)(keys))
    assert draws.min() >= 0.7 and draws.max() < 1.3
    # Uniform on [0.7, 1.3): its quartiles at 0.85, 1.0, 1.15 within sampling error (~0.01).
    np.testing.assert_allclose(np.quantile(draws, [0.25, 0.5, 0.75]), [0.85, 1.0, 1.15], atol=0.02)


def test_ranges_from_an_identification_are_value_plus_minus_k_std(tmp_path):
    f = tmp_path / "ident.toml"
    f.write_text("[plant]\nthrust_scale = 0.8\nDp = 0.012\n\n[identification.std]\nthrust_scale = 0.01\nDp = 0.001\n")
    table = rnd.ranges_from_identification(f, 3)
    assert table["thrust_scale"] == pytest.approx({"low": 0.77, "high": 0.83})
    assert table["Dp"] == pytest.approx({"low": 0.009, "high": 0.015})
    with pytest.raises(ConfigError, match="k = 0 must be a finite number > 0"):
        rnd.ranges_from_identification(f, 0)
    (tmp_path / "plain.toml").write_text("[plant]\nthrust_scale = 0.8\n")
    with pytest.raises(ConfigError, match=r"plain.toml: needs a \[plant\] table and an \[identification.std\]"):
        rnd.ranges_from_identification(tmp_path / "plain.toml", 2)
    # Beyond the field's valid range: refused, not clipped.
    f.write_text("[plant]\ndead_zone = 0.1\n\n[identification.std]\ndead_zone = 0.1\n")
    with pytest.raises(ConfigError, match="dead_zone = -0.2.* outside its valid range"):
        env.make_params("baseline", randomize=rnd.ranges_from_identification(f, 3))


# --------------------------------------------------------------------------------------
# In a sweep
# --------------------------------------------------------------------------------------

_RANDOM_ARM = """
[arms.c]
preset = "new_setting+action_penalty"
reference = "a"

[arms.c.randomize]
thrust_scale = { low = 0.7, high = 1.3 }
dead_zone = { low = 0.0, high = 1.5 }
Dp = { low = 0.7, high = 1.5, factor = true }
"""


def test_sweep_refuses_bad_ranges_and_lone_flags_before_compiling(tmp_path, sweep_toml):
    from aero_jax.sweep import spec

    bad = sweep_toml.write(tmp_path, extra=_RANDOM_ARM.replace("low = 0.7, high = 1.3", "low = 0.7, high = -1"))
    with pytest.raises(ConfigError, match=r"s.toml: arms.c.randomize.thrust_scale: low = 0.7 is above high = -1"):
        spec.build(str(bad))
    good = sweep_toml.write(tmp_path, name="g.toml", extra=_RANDOM_ARM)
    with pytest.raises(ConfigError, match="--randomize-from and --randomize-k go together"):
        spec.build(str(good), randomize_k=2.0)
    resolved = spec.build(str(good))
    assert [p.randomization is not None for p in resolved.arm_env_params] == [True, True, True]
    assert [bool(np.any(p.randomization.on)) for p in resolved.arm_env_params] == [False, False, True]
    # The fixed arms' hash parts are those of a sweep without ranges (their records are unchanged).
    plain = spec.build(str(sweep_toml.write(tmp_path, name="p.toml")))
    assert resolved.hash_parts["arms"]["a"] == plain.hash_parts["arms"]["a"]
    assert "randomize" in resolved.hash_parts["arms"]["c"]


@pytest.fixture(scope="module")
def mixed_sweep(tmp_path_factory, sweep_toml):
    """The tiny sweep's arm a and c, the tiny sweep's b on randomised plants, in one program of
    as many runs as the tiny sweep's (the runs at once change float summation order)."""
    from aero_jax.sweep import cli

    tmp = tmp_path_factory.mktemp("mixed")
    toml = sweep_toml.write(tmp, arms='[arms.a]\npreset = "baseline"\n' + _RANDOM_ARM)
    assert cli.main([str(toml), "--out", str(tmp / "out")]) == 0
    return tmp / "out"


def test_fixed_arms_compute_as_without_randomised_neighbours(mixed_sweep, tiny_sweep_run):
    """Arm a trains bit for bit as in the tiny sweep, which has no randomised arm; c does not
    train as the tiny sweep's b (the same arm on the nominal plant)."""
    with np.load(mixed_sweep / "metrics.npz") as mixed, np.load(tiny_sweep_run.out / "metrics.npz") as plain:
        assert list(mixed["arms"]) == ["a", "c"] and list(plain["arms"]) == ["a", "b"]
        for key in ("deviation", "final_deviation", "generalization", "train_policy_loss", "train_rollout_reward"):
            np.testing.assert_array_equal(mixed[key][0], plain[key][0], err_msg=key)
        assert not np.array_equal(mixed["train_rollout_reward"][1], plain["train_rollout_reward"][1])


def test_robustness_map_matches_the_sweeps_own_evaluation_and_a_direct_one(mixed_sweep):
    from aero_jax.analysis import robustness_map
    from aero_jax.learner.policy_files import load_policy

    rc = robustness_map.main(
        [str(mixed_sweep), "--grid", "thrust_scale=0.6:1.0:2", "--grid", "Dp*=1:2:2", "--random-profiles", "2"]
    )
    assert rc == 0
    out = mixed_sweep / "robustness_map"
    with np.load(out / "robustness_map.npz") as m, np.load(mixed_sweep / "metrics.npz") as metrics:
        assert m["deviation"].shape == (2, 2, 2, 2)
        # The nominal plant: the sweep's own final evaluation of the same policies.
        np.testing.assert_allclose(m["nominal_deviation"], metrics["final_deviation"], rtol=1e-5)
        # thrust_scale 1.0 x Dp 1 x nominal is the nominal plant again.
        np.testing.assert_allclose(m["deviation"][:, :, 1, 0], metrics["final_deviation"], rtol=1e-5)
        # A plant off the nominal, recomputed with the loaded policy of arm c, seed 1.
        pol = load_policy(mixed_sweep, "c", 1)
        ep = pol.env_params.replace(plant=pol.env_params.plant.replace(thrust_scale=0.6, Dp=0.016))
        params = jax.tree.map(jnp.asarray, pol.params)
        want = evaluation.evaluate(lambda o: _mean(params, o), ep)[0]
        assert float(m["deviation"][1, 1, 0, 1]) == pytest.approx(float(want.deviation_deg), rel=1e-5)
        assert m["nominal_point"].tolist() == [[1.0, 1.0]] * 2
    table = (out / "table.md").read_text()
    assert all(f"| {a} |" in table for a in "ac")
    for name in ("map.png", "a.png", "c.png", "table.csv", "manifest.json"):
        assert (out / name).stat().st_size > 0
    (out / "table.md").unlink()
    assert robustness_map.main([str(out), "--rerender"]) == 0  # from the map's own files
    assert (out / "table.md").read_text() == table


def _mean(params, obs):
    from aero_jax.learner import ppo

    return ppo.deterministic_policy(params)(obs)


@pytest.mark.parametrize(
    "grid, message",
    [
        ("thrust=0.6:1.4:9", "unknown plant field 'thrust'"),
        ("thrust_scale=0.6:1.4", "expected FIELD=LO:HI:N"),
        ("thrust_scale=1.4:0.6:9", "LO <= HI"),
        ("thrust_scale=0.6:1.4:2.5", "must be an integer from 1 to 101"),
        ("dead_zone=-1:2:4", "--grid dead_zone (arm a): dead_zone = -1.0 is outside its valid range"),
    ],
)
def test_robustness_map_refuses_a_bad_grid_in_one_line(mixed_sweep, capsys, grid, message):
    from aero_jax.analysis import robustness_map

    assert robustness_map.main([str(mixed_sweep), "--grid", grid, "--out", str(mixed_sweep / "bad")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert message in err[-1] and err[-1].startswith("error:")
    assert not (mixed_sweep / "bad").exists()


def test_robustness_map_refuses_an_unfinished_study(tmp_path, capsys):
    from aero_jax.analysis import robustness_map

    assert robustness_map.main([str(tmp_path)]) == 2
    assert "no manifest.json: not a finished study" in capsys.readouterr().err


def test_randomised_arms_keep_their_ranges_in_the_policy_files(mixed_sweep):
    from aero_jax.learner.policy_files import load_policy

    pol = load_policy(mixed_sweep, "c", 0)
    assert pol.env_params.randomization is None  # evaluated on the nominal plant
    table = pol.train_env_params.randomization.table()
    assert sorted(table) == ["Dp", "dead_zone", "thrust_scale"]
    assert table["Dp"]["high"] == pytest.approx(1.5 * 0.008, rel=1e-6)
    assert math.isclose(float(pol.train_env_params.plant.Dp), 0.008)


def test_randomize_from_gives_every_arm_the_identifications_ranges(tmp_path, sweep_toml):
    from aero_jax.sweep import spec

    ident = tmp_path / "ident.toml"
    ident.write_text("[plant]\nthrust_scale = 0.8\n\n[identification.std]\nthrust_scale = 0.02\n")
    resolved = spec.build(str(sweep_toml.write(tmp_path)), randomize_from=ident, randomize_k=2.5)
    for p in resolved.arm_env_params:
        assert p.randomization.table()["thrust_scale"] == pytest.approx(
            {"low": 0.75, "high": 0.85, "log": False}, rel=1e-6
        )
        assert float(p.plant.thrust_scale) == 1.0  # the ranges, not the nominal: evaluated as declared
    assert resolved.hash_parts["arms"]["a"]["randomize_from"] == {"file": "ident.toml", "k": 2.5}


def test_randomize_from_errors_name_the_identification_file(tmp_path, sweep_toml):
    """#37 item 10: a range off the field's valid range named the sweep file (where the value
    did not come from); a directory given as the file was "no such file"."""
    from aero_jax.sweep import spec

    ident = tmp_path / "ident.toml"
    ident.write_text("[plant]\ndead_zone = 0.1\n\n[identification.std]\ndead_zone = 0.1\n")
    sweep = str(sweep_toml.write(tmp_path))
    with pytest.raises(ConfigError) as err:
        spec.build(sweep, randomize_from=ident, randomize_k=3)
    msg = str(err.value)
    assert msg.startswith(f"{ident}: [plant] dead_zone = 0.1 - 3 x [identification.std] 0.1 (--randomize-k 3)")
    assert "outside its valid range" in msg and "s.toml" not in msg
    with pytest.raises(ConfigError, match=r"--randomize-from .*: a directory; give the identification's plant file"):
        spec.build(sweep, randomize_from=tmp_path, randomize_k=3)


def test_the_gymnax_and_gymnasium_adapters_carry_the_ranges():
    """Both adapters draw the episode's plant as the functional environment does."""
    from aero_jax import gym as aero_gym
    from aero_jax import gymnax as aero_gymnax

    g_env, g_params = aero_gymnax.make("new_setting", randomize=RANGES)
    key = jax.random.PRNGKey(4)
    _, state = g_env.reset(key, g_params)
    _, want = env.reset(key, env.make_params("new_setting", randomize=RANGES))
    assert float(state.plant_params.thrust_scale) == float(want.plant_params.thrust_scale)
    _, state, _, _, info = g_env.step(jax.random.PRNGKey(5), state, jnp.zeros((1,)), g_params)[:5]
    assert "plant" in info

    e = aero_gym.Aero2PitchEnv("new_setting", randomize=RANGES)
    e.reset(seed=0)
    assert 0.7 <= float(e.state.plant_params.thrust_scale) < 1.3
    e.step(np.zeros(1, np.float32))
