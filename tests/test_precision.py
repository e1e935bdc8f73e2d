"""The opt-in bf16 matmuls: the same layer to bf16 rounding, f32 gradients and state, and the
default precision unchanged."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from aero_jax.config import ConfigError
from aero_jax.learner import networks, ppo


def _bf16(x):
    return np.asarray(jnp.asarray(x, jnp.float32).astype(jnp.bfloat16).astype(jnp.float32), np.float64)


def test_bf16_dense_is_the_f32_dense_of_rounded_operands():
    k = jax.random.split(jax.random.PRNGKey(0), 3)
    x, w, b = (jax.random.normal(k[0], (5, 64)), jax.random.normal(k[1], (64, 64)) / 8, jax.random.normal(k[2], (64,)))
    # numpy reference: operands rounded to bf16, products summed in float64
    want = _bf16(x) @ _bf16(w) + np.asarray(b, np.float64)
    got = np.asarray(networks.dense_bf16(x, w, b), np.float64)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    assert networks.dense_bf16(x, w, b).dtype == jnp.float32


def test_bf16_gradients_are_f32_and_close_to_f32_ones():
    k = jax.random.split(jax.random.PRNGKey(1), 3)
    x, w, b = (jax.random.normal(k[0], (7, 64)), jax.random.normal(k[1], (64, 64)) / 8, jax.random.normal(k[2], (64,)))
    loss = lambda f: lambda x, w, b: jnp.sum(jnp.tanh(f(x, w, b)) ** 2)
    g16 = jax.grad(loss(networks.dense_bf16), argnums=(0, 1, 2))(x, w, b)
    g32 = jax.grad(loss(networks.dense), argnums=(0, 1, 2))(x, w, b)
    for a, c in zip(g16, g32):
        assert a.dtype == jnp.float32
        np.testing.assert_allclose(np.asarray(a), np.asarray(c), rtol=0.05, atol=0.05 * float(jnp.abs(c).max()))


def test_precision_is_validated_and_f32_by_default():
    assert ppo.PPOConfig.from_defaults().precision == "f32"
    with pytest.raises(ConfigError, match="valid choices: f32, bf16"):
        ppo.PPOConfig.from_defaults(precision="fp8")


def test_a_bf16_iteration_trains_and_keeps_f32_state():
    config = ppo.PPOConfig.from_defaults(
        n_steps=64, batch_size=32, n_epochs=2, hidden=(16, 16), total_timesteps=128, eval_freq=64, precision="bf16"
    )
    from aero_jax.task import env

    p = env.make_params("new_setting+action_penalty")
    state = ppo.init_train_state(config, p, jax.random.PRNGKey(0))
    new, m = jax.jit(lambda s: ppo.ppo_iteration(config, p, s, jnp.int32(0)))(state)
    assert bool(m.finite)
    for leaf in jax.tree.leaves((new.params, new.opt_state)):
        if jnp.issubdtype(leaf.dtype, jnp.floating):
            assert leaf.dtype == jnp.float32
    moved = jax.tree.map(lambda a, b: float(jnp.abs(a - b).max()), new.params, state.params)
    assert max(jax.tree.leaves(moved)) > 0
