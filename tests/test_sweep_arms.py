"""Per-arm PPO settings and overrides for every arm: one compiled program, the numbers of
separate runs; static fields refused; --set and --plant."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from aero_jax.config import ConfigError
from aero_jax.learner import ppo
from aero_jax.sweep import runner
from aero_jax.sweep import spec as sweep_spec
from aero_jax.task import env

TINY = dict(n_steps=64, batch_size=32, n_epochs=2, hidden=(8, 8), total_timesteps=128, eval_freq=64)


def _train(config, ppo_runs, presets, seeds):
    """Two iterations of the chunk program for ``presets`` (one run each, seeded ``seeds``)."""
    params = env.stack([env.make_params(p) for p in presets])
    keys = jnp.stack([jax.random.PRNGKey(i) for i in seeds])
    init = jax.jit(jax.vmap(lambda e, k, o: ppo.init_train_state(config.replace(**o), e, k)))
    state = init(params, keys, ppo_runs)
    state, metrics = runner.make_chunk_fn(config, 2)(params, state, jnp.int32(0), ppo_runs)
    return state.params, metrics


@pytest.mark.slow
def test_per_arm_settings_in_one_program_equal_separate_runs():
    config = ppo.PPOConfig.from_defaults(**TINY)
    per_run = {
        "learning_rate": jnp.asarray([3e-4, 1e-3], jnp.float32),
        "log_std_init": jnp.asarray([0.0, math.log(24.0)], jnp.float32),
    }
    together, _ = _train(config, per_run, ["baseline", "baseline"], [0, 1])
    for i, (lr, ls) in enumerate([(3e-4, 0.0), (1e-3, math.log(24.0))]):
        alone, _ = _train(config.replace(learning_rate=lr, log_std_init=ls), {}, ["baseline"], [i])
        for a, b in zip(jax.tree.leaves(together), jax.tree.leaves(alone)):
            np.testing.assert_allclose(np.asarray(a)[i], np.asarray(b)[0], rtol=2e-6, atol=1e-7)
    # And the two settings really differ (the per-run values reached the program).
    assert float(together["log_std"][1, 0]) != float(together["log_std"][0, 0])


# conftest's tiny sweep (sweep_toml) without chunk_iterations and [ppo], with these arms: b has
# its own learning rate.
ARMS = """
[arms.a]
preset = "baseline"

[arms.b]
preset = "baseline"
reference = "a"
ppo = { learning_rate = 1e-3 }
"""
SHAPE = dict(chunk_iterations=None, hidden=None)


def test_arm_ppo_values_become_per_run_inputs(tmp_path, sweep_toml):
    path = sweep_toml.write(tmp_path, arms=ARMS, **SHAPE)
    spec = sweep_spec.build(str(path))
    runs = spec.per_run_ppo
    assert list(runs) == ["learning_rate"]
    np.testing.assert_allclose(runs["learning_rate"], np.float32([3e-4, 3e-4, 1e-3, 1e-3]))
    assert spec.config_hash() != sweep_spec.build(str(path), sets=["learning_rate=1e-4"]).config_hash()


def test_a_sweep_without_arm_settings_has_no_per_run_inputs(tmp_path):
    assert sweep_spec.build("smoke").per_run_ppo == {}


@pytest.mark.parametrize(
    "arm_ppo, needles",
    [
        ("{ n_steps = 1024 }", ["arms.b.ppo", "n_steps", "static"]),
        ("{ hidden = [32] }", ["arms.b.ppo", "hidden", "static"]),
        ("{ learnin_rate = 1e-3 }", ["arms.b.ppo", "learnin_rate", "learning_rate"]),
        ("{ learning_rate = -1e-3 }", ["arms.b.ppo", "learning_rate", "(0, inf)"]),
    ],
)
def test_arm_ppo_errors_name_the_arm_and_the_field(tmp_path, sweep_toml, arm_ppo, needles):
    path = sweep_toml.write(tmp_path, arms=ARMS.replace("{ learning_rate = 1e-3 }", arm_ppo), **SHAPE)
    with pytest.raises(ConfigError) as err:
        sweep_spec.build(str(path))
    for n in needles:
        assert n in str(err.value)


def test_set_and_plant_apply_to_every_arm(tmp_path):
    plant_file = tmp_path / "unit.toml"
    plant_file.write_text("[plant]\nthrust_scale = 0.8\nDp = 0.012\n\n[identification]\nnote = 'x'\n")
    spec = sweep_spec.build("robustness", sets=["dead_zone=0.5", "learning_rate=1e-4"], plant_file=plant_file)
    for p in spec.arm_env_params:
        assert float(p.plant.dead_zone) == 0.5 and float(p.plant.thrust_scale) == 0.8
        assert float(p.plant.Dp) == 0.012
    assert {c.learning_rate for c in spec.arm_configs} == {1e-4}
    assert spec.spec.global_overrides["dead_zone"] == 0.5 and spec.spec.global_overrides["plant_file"] == "unit.toml"


def test_set_takes_a_bare_word_as_a_string():
    assert sweep_spec.build("smoke", sets=["precision=bf16"]).config.precision == "bf16"
    assert sweep_spec.build("smoke", sets=['precision="bf16"']).config.precision == "bf16"


@pytest.mark.parametrize(
    "item, needles",
    [
        ("dead_zon=1", ["dead_zon", "valid fields", "dead_zone"]),
        ("dead_zone", ["FIELD=VALUE"]),
        ("dead_zone=1 V", ["not a TOML value"]),
        ("dead_zone=abc", ["dead_zone", "abc"]),
        ("precision=fp8", ["precision", "f32", "bf16"]),
        ("dead_zone=-1", ["dead_zone", "[0, 24)"]),
        ("n_steps=100", ["multiple of batch_size"]),
    ],
)
def test_set_errors(item, needles):
    with pytest.raises(ConfigError) as err:
        sweep_spec.build("smoke", sets=[item])
    for n in needles:
        assert n in str(err.value)


def test_plant_file_errors(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[plant]\nthrust = 0.8\n")
    with pytest.raises(ConfigError, match="thrust.*valid fields"):
        sweep_spec.build("smoke", plant_file=bad)
    empty = tmp_path / "empty.toml"
    empty.write_text("[identification]\n")
    with pytest.raises(ConfigError, match=r"\[plant\] table"):
        env.make_params("baseline", plant_file=empty)
