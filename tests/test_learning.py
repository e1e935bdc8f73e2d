"""The paper's central effect within a CI budget: with the New setting's formulation (and the
action penalty) PPO reaches the 4 degree threshold, with the Baseline's it does not.

Paper, Table 2: New setting with action penalty, 26,000 +- 9,165 steps to 4 deg (100 %);
Baseline, no run reaches 4 deg in 1M steps. Here: 2 seeds x 100,352 steps each.
"""

import jax
import numpy as np
import pytest

from aero_jax.learner import ppo
from aero_jax.task import env


@pytest.mark.slow
def test_new_setting_with_penalty_reaches_4_degrees_and_baseline_does_not():
    config = ppo.PPOConfig.from_defaults(total_timesteps=100_000)
    arms = env.stack([env.make_params("baseline"), env.make_params("new_setting+action_penalty")])
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    train = jax.jit(jax.vmap(jax.vmap(ppo.train, (None, None, 0)), (None, 0, None)))
    state, m = train(config, arms, keys)
    steps = np.asarray(ppo.steps_to_threshold(np.asarray(m.eval_step), np.asarray(m.eval_deviation)))
    dev = np.asarray(m.eval_deviation)
    has = np.asarray(m.eval_step)[0, 0] >= 0
    assert has.sum() == 10  # evaluations at 10k, 20k, ..., 100k
    assert np.all(steps[1] > 0), f"new_setting+action_penalty never reached 4 deg: {dev[1][:, has]}"
    assert np.all(steps[0] == -1), f"baseline reached 4 deg: {dev[0][:, has]}"
    assert np.all(np.asarray(state.diverged_at) == -1)
