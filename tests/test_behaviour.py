"""Behaviour descriptors, novelty, phases, farthest-point sampling and the behaviour map
(common/behaviour.py, common/plots.py), on a toy env whose descriptors can be written down by hand
and on planted synthetic descriptors. No MJX here: everything runs in seconds (the OP3 check of the descriptors is in test_common.py,
which shares its compiled evaluator)."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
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
        return State(
            x, jnp.stack([x, jnp.ones(())]), x, (x >= self.threshold).astype(jnp.float32), {"one": jnp.ones(())}, {}
        )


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
    assert common.behaviour_descriptor_names(env.behaviour_feature_names) == [
        "x_mean",
        "x_sq_mean",
        "x_std",
        "x_sq_std",
    ]
    for j, v in enumerate(vs):
        xs = np.concatenate(
            [counted_states(float(v), float(env.reset(jax.random.fold_in(key, i)).pipeline_state)) for i in range(3)]
        )
        want = [xs.mean(), (xs**2).mean(), xs.std(), (xs**2).std()]
        np.testing.assert_allclose(res["behaviour"][j], want, rtol=1e-5, atol=1e-6)
    assert res["behaviour"][1, 2] > 0  # v = 0: spread over rollouts' starts only, pooled
    # chunked and padded: the same numbers
    chunked = common.evaluate_policies(env, constant_policy, {"v": vs[:, None]}, key, num_rollouts=3, snapshot_chunk=2)
    np.testing.assert_array_equal(chunked["behaviour"], res["behaviour"])
    # an episode done at reset counts no step: zeros, not NaN
    none = common.evaluate_policies(LineEnv(threshold=-1.0), constant_policy, {"v": np.ones((1, 1))}, key, 2)
    np.testing.assert_array_equal(none["behaviour"], np.zeros((1, 4)))


def test_constant_action_policies_separate():
    """Snapshots holding two distinct constant actions (two each, slightly apart) lie far apart in
    behaviour space between the groups and close within them."""
    vs = np.array([0.10, 0.11, 0.60, 0.61], np.float32)[:, None]
    res = common.evaluate_policies(LineEnv(threshold=10.0), constant_policy, {"v": vs}, jax.random.PRNGKey(0), 4)
    d = common.behaviour_distances(res["behaviour"])
    within, between = max(d[0, 1], d[2, 3]), d[:2, 2:].min()
    assert between > 10 * within


# -- novelty, phases, farthest-point sampling on planted descriptors ------------------------------
def _jump(n=30, j=12, dims=8, noise=0.03, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.normal(0.0, noise, (n, dims))
    x[j:] += rng.choice([-1.0, 1.0], dims)  # every dimension moves at the change
    return x


def test_distances_are_rms_z_scores_and_ignore_constant_columns():
    x = np.array([[0.0, 5.0, 1.0], [2.0, 5.0, 1.0]])  # columns 1 and 2 do not vary
    np.testing.assert_allclose(common.standardise(x), [[-1, 0, 0], [1, 0, 0]])
    np.testing.assert_allclose(common.behaviour_distances(x), [[0, 2], [2, 0]])  # one varying dim: sqrt(4 / 1)
    np.testing.assert_allclose(common.behaviour_distances(np.c_[x[:, :1], x[:, :1]]), [[0, 2], [2, 0]])  # RMS
    noisy = np.array([[1.0, 0.3], [1.0 + 1e-9, 0.7]])  # float noise on a constant is not blown up to one std
    np.testing.assert_array_equal(common.standardise(noisy)[:, 0], 0)


def test_novelty_and_segmentation_find_a_planted_change():
    x = _jump(j=12)
    nov = common.novelty(x)
    assert np.isinf(nov[0]) and nov[12] > 1.5 and np.all(nov[1:12] < 0.3) and np.all(nov[13:] < 0.3)
    phases = common.segment_phases(x, threshold=0.5)
    np.testing.assert_array_equal(phases, (np.arange(30) >= 12).astype(int))
    # two changes, the second back to the first behaviour: not new, so no second boundary
    back = np.concatenate([x[:20], x[:10]])
    np.testing.assert_array_equal(common.segment_phases(back, 0.5), (np.arange(30) >= 12).astype(int))


def test_a_fast_drift_gives_phases_of_the_minimum_length_and_a_slow_one_none():
    fast = np.linspace(0.0, 10.0, 12)[:, None] * np.ones((1, 4))  # every snapshot farther than 0.05 from all before
    np.testing.assert_array_equal(common.segment_phases(fast, 0.05, min_length=3), np.arange(12) // 3)
    np.testing.assert_array_equal(common.segment_phases(fast, 0.05, min_length=1), np.arange(12))
    slow = np.linspace(0.0, 10.0, 200)[:, None] * np.ones((1, 4))  # steps of 0.017 RMS z-scores
    np.testing.assert_array_equal(common.segment_phases(slow, 0.05), 0)


def test_segmentation_refuses_a_negative_threshold():
    for bad in (-0.1, float("nan")):
        with pytest.raises(ValueError, match="the novelty threshold must be >= 0, got"):
            common.segment_phases(_jump(), bad)


def test_farthest_point_sampling_picks_one_per_cluster_and_never_the_excluded():
    rng = np.random.default_rng(1)
    centres = np.array([[0, 0, 0], [4, 0, 0], [0, 4, 0], [0, 0, 4]], float)
    labels = np.r_[0, rng.permutation(np.repeat([1, 2, 3], [5, 6, 7]))]  # index 0 alone in cluster 0
    x = centres[labels] + rng.normal(0, 0.1, (len(labels), 3))
    picks = common.farthest_point_sampling(x, 3)  # exclude (0,): its cluster 0 is covered already
    assert 0 not in picks and sorted(labels[picks]) == [1, 2, 3]
    np.testing.assert_array_equal(picks, common.farthest_point_sampling(x, 3))  # deterministic
    four = common.farthest_point_sampling(x, 4, exclude=())
    assert sorted(labels[four]) == [0, 1, 2, 3]
    with pytest.raises(ValueError, match="19 snapshots asked of the 18 that can be picked"):
        common.farthest_point_sampling(x, 19)


# -- files and plots ------------------------------------------------------------------------------
def _png_size(path):
    with open(path, "rb") as f:
        header = f.read(24)
    assert header[:8] == b"\x89PNG\r\n\x1a\n"
    return int.from_bytes(header[16:20], "big"), int.from_bytes(header[20:24], "big")


def test_behaviour_csv_round_trip_map_and_timeline_bands(tmp_path):
    x, episodes = _jump(), np.arange(30) * 100
    names = [f"f{i}_mean" for i in range(8)]
    phases, nov = common.segment_phases(x, 0.5), common.novelty(x)
    path = tmp_path / common.BEHAVIOUR_CSV
    common.write_behaviour_csv(path, episodes, x, names, phases, nov)
    back = common.read_behaviour_csv(path)
    np.testing.assert_array_equal(back.episodes, episodes)
    np.testing.assert_array_equal(back.phases, phases)
    np.testing.assert_array_equal(back.novelty, nov)  # inf included
    np.testing.assert_array_equal(back.descriptors, x)
    assert back.names == names and path.read_text().splitlines()[0].startswith("episodes,phase,novelty,f0_mean")
    common.write_timeline_csv(tmp_path / "t.csv", episodes, {"a_mean": x[:, 0]})
    with pytest.raises(ValueError, match="not a behaviour table"):
        common.read_behaviour_csv(tmp_path / "t.csv")

    coords, explained = common.pca_2d(x)
    assert coords.shape == (30, 2) and explained[0] > 0.9  # the jump is the first axis
    assert np.ptp(coords[:12, 0]) < 0.2 * abs(coords[:12, 0].mean() - coords[12:, 0].mean())
    results = {"a_mean": x[:, 0], "b_mean": -x[:, 0]}
    common.plot_behaviour_map(tmp_path / common.BEHAVIOUR_MAP_PNG, episodes, x, results, ["a", "b"], title="test")
    assert _png_size(tmp_path / common.BEHAVIOUR_MAP_PNG) == (600, 500)

    # the timeline with phase bands keeps its size; the CLI re-plot finds behaviour.csv beside it
    timeline = {"a_mean": x[:, 0], "a_std": np.abs(x[:, 1]), "b_mean": x[:, 2], "b_std": np.abs(x[:, 3])}
    common.write_timeline_csv(tmp_path / common.TIMELINE_CSV, episodes, timeline)
    common.plot_timeline(tmp_path / "bands.png", episodes, timeline, phases=phases)
    assert _png_size(tmp_path / "bands.png") == common.timeline_png_size(2)
    common.main(["plot-timeline", str(tmp_path)])
    assert _png_size(tmp_path / common.TIMELINE_PNG) == common.timeline_png_size(2)


def test_evaluate_bank_writes_the_behaviour_map_beside_the_timeline(tmp_path, capsys):
    env = LineEnv(threshold=10.0)
    vs = np.repeat([0.1, 0.6], 4).astype(np.float32)[:, None]  # a new behaviour from snapshot 4 on
    bank_dir = str(tmp_path / "bank")
    common.bank_create(bank_dir, "line", (np.zeros(2), np.ones(2)), {}, version="test")
    common.bank_append(bank_dir, {"v": vs}, list(range(0, 800, 100)), [0.0] * 8)
    bank = common.load_bank(bank_dir)
    common.evaluate_bank(
        str(tmp_path),
        env,
        bank,
        constant_policy,
        jax.random.PRNGKey(0),
        3,
        snapshot_chunk=3,
        title="line",
        novelty_threshold=0.5,
    )
    table = common.read_behaviour_csv(tmp_path / common.BEHAVIOUR_CSV)
    np.testing.assert_array_equal(table.episodes, bank.episodes)
    np.testing.assert_array_equal(table.phases, [0, 0, 0, 0, 1, 1, 1, 1])
    assert table.names == ["x_mean", "x_sq_mean", "x_std", "x_sq_std"]
    for name in (common.TIMELINE_CSV, common.TIMELINE_PNG, common.BEHAVIOUR_MAP_PNG):
        assert os.path.getsize(tmp_path / name) > 0
    assert "2 behaviour phases at novelty > 0.5" in capsys.readouterr().out


def test_a_negative_novelty_threshold_is_one_line_before_a_run_dir_is_made(tmp_path):
    import selmo_mjx

    with pytest.raises(SystemExit, match="--behaviour-novelty-threshold must be >= 0, got -1.0") as e:
        selmo_mjx.main(["--behaviour-novelty-threshold", "-1", "--run-root", str(tmp_path)])
    assert "\n" not in str(e.value) and os.listdir(tmp_path) == []
