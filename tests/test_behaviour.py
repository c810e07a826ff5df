"""Behaviour descriptors (common.py), on a toy env whose descriptors can be written down by hand.
No MJX here: everything runs in seconds."""

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import State

import common


class LineEnv:
    """x_0 ~ U(0, 0.4); x_t = x_{t-1} + action; done once x >= threshold. Behaviour features
    (x, x^2) of every state, the one task reward 1 at every step."""

    task_names = ("one",)
    behaviour_feature_names = ("x", "x_sq")
    episode_length = 5

    def __init__(self, threshold=2.5):
        self.threshold = threshold

    def reset(self, rng):
        return self._state(jax.random.uniform(rng, (), minval=0.0, maxval=0.4))

    def step(self, state, action):
        return self._state(state.pipeline_state + action[0])

    def behaviour_features(self, state):
        x = state.pipeline_state
        return jnp.stack([x, x * x])

    def _state(self, x):
        return State(x, jnp.stack([x, jnp.ones(())]), x, (x >= self.threshold).astype(jnp.float32), {"one": jnp.ones(())}, {})


def constant_policy(params, obs):
    return params["v"] + 0.0 * obs[:1]


def counted_states(v, x0, horizon=5, threshold=2.5):
    """The x of the steps the evaluator counts: 1..length, up to and including the first done."""
    xs, x = [], x0
    for _ in range(horizon):
        x += v
        xs.append(x)
        if x >= threshold:
            break
    return xs


def test_descriptor_by_hand_pooled_over_rollouts_and_masked():
    env, key = LineEnv(), jax.random.PRNGKey(5)
    vs = np.array([1.0, 0.0, 0.6], np.float32)  # ends at step 3; never moves; ends at step 4 or 5
    res = common.evaluate_policies(env, constant_policy, {"v": vs[:, None]}, key, num_rollouts=3)
    assert res["behaviour"].shape == (3, 4)
    np.testing.assert_array_equal(res["lengths"][2], [4, 5, 4])  # pooled over rollouts of unequal length
    for j, v in enumerate(vs):
        xs = np.concatenate([counted_states(float(v), float(env.reset(jax.random.fold_in(key, i)).pipeline_state))
                             for i in range(3)])
        want = [xs.mean(), (xs**2).mean(), xs.std(), (xs**2).std()]
        np.testing.assert_allclose(res["behaviour"][j], want, rtol=1e-5, atol=1e-6)
    assert res["behaviour"][1, 2] > 0  # v = 0: spread over rollouts' starts only, pooled
    # chunked and padded: the same numbers
    chunked = common.evaluate_policies(env, constant_policy, {"v": vs[:, None]}, key, num_rollouts=3, snapshot_chunk=2)
    np.testing.assert_array_equal(chunked["behaviour"], res["behaviour"])
    # an episode done at reset counts no step: zeros, not NaN
    none = common.evaluate_policies(LineEnv(threshold=-1.0), constant_policy, {"v": np.ones((1, 1))}, key, 2)
    np.testing.assert_array_equal(none["behaviour"], np.zeros((1, 4)))
