"""`experiments.study.random_reference` against a Python loop over the same env and keys."""

import jax
import numpy as np
import pytest

import envs
from experiments.study import random_reference

TASK, OVERRIDES = "reacher-easy", {"episode_env_steps": 40}  # 10 decisions of 4 env steps


def loop_returns(episodes, seed, holds):
    """One episode at a time, one decision at a time: the random draws the docstring describes."""
    env = envs.make(TASK, **OVERRIDES)
    reset, step = jax.jit(env.reset), jax.jit(env.step)
    returns = {hold: [] for hold in holds}
    for hold in holds:
        for key in jax.random.split(jax.random.PRNGKey(seed), episodes):
            k_reset, k_act = jax.random.split(key)
            state, total = reset(k_reset), 0.0
            for k in jax.random.split(k_act, env.episode_length):
                a = np.array(jax.random.uniform(k, (env.action_size,), minval=-1.0, maxval=1.0))
                if hold is not None:
                    a[hold[0]] = hold[1]
                state = step(state, a)
                total += float(state.reward)
            returns[hold].append(total)
    return returns


def test_random_reference_matches_a_python_loop_with_and_without_a_held_dimension():
    holds = (None, (1, -1.0))
    loop = loop_returns(3, 7, holds)
    for hold in holds:
        ref = random_reference(TASK, 3, 7, hold=hold, **OVERRIDES)
        np.testing.assert_allclose(ref["returns"], loop[hold], rtol=1e-5, atol=1e-6)
        assert len(ref["successes"]) == 3
    assert not np.allclose(loop[None], loop[holds[1]])  # the held dimension reached the physics


@pytest.mark.parametrize("hold", [(2, 0.0), (-1, 0.0), (0, 1.5), (0.0, 0.0), (True, 0.0),
                                  (0, "1"), (0, float("nan")), (0,), 3])
def test_bad_hold_names_the_field_and_the_accepted_values(hold):
    with pytest.raises(ValueError, match=r"hold=.*dim in 0\.\.1 and value in \[-1, 1\]"):
        random_reference(TASK, 1, hold=hold, **OVERRIDES)
