"""OP3 env: observation layout, action filter, termination, rewards, MJX vs C MuJoCo, batching."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs
from brax.envs.base import State

from envs.op3 import OBS_SLICES


@pytest.fixture(scope="module")
def env():
    return envs.make("op3")


@pytest.fixture(scope="module")
def jitted(env):
    return jax.jit(env.reset), jax.jit(env.step), jax.jit(env.observe)


@pytest.fixture(scope="module")
def pipeline_init(env):
    return jax.jit(env.pipeline_init)  # one compiled function for every set state below


def _rotation_quat(axis, angle_deg):
    half = np.deg2rad(angle_deg) / 2
    return np.concatenate([[np.cos(half)], np.sin(half) * np.asarray(axis, dtype=np.float64)])


def _data_at(pipeline_init, qpos, qvel=None):
    qvel = np.zeros(len(qpos) - 1) if qvel is None else qvel
    f32 = lambda x: jnp.asarray(x, dtype=jnp.float32)  # noqa: E731
    return pipeline_init(f32(qpos), f32(qvel), f32(qpos[7:]))


def test_registry_errors():
    with pytest.raises(ValueError, match="known envs: op3, jaco"):
        envs.make("op4")
    with pytest.raises(ValueError, match="bogus"):
        envs.make("op3", bogus=1)
    with pytest.raises(ValueError, match="episode_length must be positive"):
        envs.make("op3", episode_length=-1)
    with pytest.raises(ValueError, match="whole multiple"):
        envs.make("op3", sim_dt=0.003)


def test_observation_layout(env, jitted):
    reset, _, _ = jitted
    state = reset(jax.random.PRNGKey(0))
    obs, data = np.asarray(state.obs), state.pipeline_state
    assert obs.shape == (49,) == (env.observation_size,) and obs.dtype == np.float32
    assert np.all(np.isfinite(obs))
    assert sum(s.stop - s.start for s in OBS_SLICES.values()) == 49
    np.testing.assert_array_equal(obs[OBS_SLICES["joints_pos"]], np.asarray(data.qpos[7:]))
    np.testing.assert_array_equal(obs[OBS_SLICES["action_filter_state"]], np.asarray(state.info["action_filter"]))
    # Spawned upright: gravity points down the IMU z axis, the accelerometer feels +g on z.
    gravity = obs[OBS_SLICES["imu_gravity"]]
    np.testing.assert_allclose(np.linalg.norm(gravity), 1.0, atol=1e-5)
    assert gravity[2] < -np.cos(np.deg2rad(5))
    assert obs[OBS_SLICES["imu_linear_acc"]][2] > 5.0
    low, high = env.observation_bounds
    assert low.shape == high.shape == (49,) and np.all(low < high)
    assert np.all((obs >= low) & (obs <= high))
    # The filter starts where the noisy joints are, so the first targets hold the spawn pose.
    np.testing.assert_allclose(env._ctrl_mid + env._ctrl_half * state.info["action_filter"], data.qpos[7:], atol=1e-6)


def test_action_filter_math(env, jitted):
    reset, step, _ = jitted
    state = reset(jax.random.PRNGKey(1))
    f0 = np.asarray(state.info["action_filter"])
    action = np.linspace(-1.5, 1.5, 20).astype(np.float32)  # out-of-range entries are clipped
    nxt = step(state, jnp.asarray(action))
    alpha = env.config.action_filter_alpha
    expected = f0 + alpha * (np.clip(action, -1, 1) - f0)
    np.testing.assert_allclose(np.asarray(nxt.info["action_filter"]), expected, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(nxt.obs[OBS_SLICES["action_filter_state"]], expected, rtol=1e-6, atol=1e-6)
    targets = np.asarray(env._ctrl_mid + env._ctrl_half * expected)
    np.testing.assert_allclose(np.asarray(nxt.pipeline_state.ctrl), targets, rtol=1e-6, atol=1e-6)
    ctrl_range = env.mj_model.actuator_ctrlrange
    assert np.all(targets >= ctrl_range[:, 0] - 1e-6) and np.all(targets <= ctrl_range[:, 1] + 1e-6)


def test_termination_when_tilted(env, jitted, pipeline_init):
    _, _, observe = jitted
    stand = env.mj_model.keyframe("stand").qpos.copy()
    zero_filter = jnp.zeros(20)
    for angle, fallen in [(20.0, 1.0), (10.0, 0.0)]:
        for axis in ([1, 0, 0], [0, 1, 0]):
            qpos = stand.copy()
            qpos[2] += 0.1  # in the air: the tilt alone decides
            qpos[3:7] = _rotation_quat(axis, angle)
            _, rewards, done = observe(_data_at(pipeline_init, qpos), zero_filter)
            assert float(done) == fallen, (angle, axis)
            if fallen:
                assert float(rewards["walk_forward"]) == 0.0 and float(rewards["walk_backward"]) == 0.0


def test_standing_with_zero_action_lasts_the_episode(env, jitted):
    reset, step, _ = jitted
    final, dones = reset(jax.random.PRNGKey(2)), []
    for _ in range(env.episode_length):  # reuses the compiled step; a scan would compile anew
        final = step(final, jnp.zeros(20))
        dones.append(final.done)
    assert not np.any(np.asarray(dones)), "an upright robot holding its pose must not terminate"
    assert float(final.pipeline_state.qpos[2]) > 0.2  # still standing, not collapsed


def test_walk_rewards_for_set_velocities(env, jitted, pipeline_init):
    _, _, observe = jitted
    stand = env.mj_model.keyframe("stand").qpos.copy()
    zero_filter = jnp.zeros(20)
    speed = env.config.target_speed
    for yaw in (0.0, 90.0):  # the heading follows the torso, not the world x axis
        qpos = stand.copy()
        qpos[3:7] = _rotation_quat([0, 0, 1], yaw)
        heading = np.array([np.cos(np.deg2rad(yaw)), np.sin(np.deg2rad(yaw))])
        for v, forward, backward in [
            (0.0, 0.0, 0.0),
            (0.5 * speed, 0.5, 0.0),
            (2 * speed, 1.0, 0.0),
            (-0.5 * speed, 0.0, 0.5),
        ]:
            qvel = np.zeros(env.mj_model.nv)
            qvel[:2] = v * heading
            _, rewards, done = observe(_data_at(pipeline_init, qpos, qvel), zero_filter)
            assert float(done) == 0.0
            np.testing.assert_allclose(float(rewards["walk_forward"]), forward, atol=1e-5)
            np.testing.assert_allclose(float(rewards["walk_backward"]), backward, atol=1e-5)
        # Sideways motion is not walking forward or backward.
        qvel = np.zeros(env.mj_model.nv)
        qvel[:2] = speed * np.array([-heading[1], heading[0]])
        _, rewards, _ = observe(_data_at(pipeline_init, qpos, qvel), zero_filter)
        assert float(rewards["walk_forward"]) < 1e-5 and float(rewards["walk_backward"]) < 1e-5


def test_behaviour_features_for_a_set_state(env, jitted, pipeline_init):
    """Speed along / across the heading and the yaw rate follow the torso, not the world axes."""
    _, _, observe = jitted
    qpos = env.mj_model.keyframe("stand").qpos.copy()
    qpos[3:7] = _rotation_quat([0, 0, 1], 90.0)  # heading = world +y
    qvel = np.zeros(env.mj_model.nv)
    qvel[:2], qvel[5] = [0.3, 0.2], 0.7  # 0.2 m/s forward, 0.3 m/s to the robot's right
    data = _data_at(pipeline_init, qpos, qvel)
    obs, _, _ = observe(data, jnp.zeros(20))
    f = np.asarray(env.behaviour_features(State(data, obs, jnp.zeros(()), jnp.zeros(()), {}, {})))
    names = env.behaviour_feature_names
    assert f.shape == (len(names),) == (30,) and f.dtype == np.float32
    feat = dict(zip(names, f))
    np.testing.assert_allclose(
        [feat["torso_height"], feat["forward_speed"], feat["lateral_speed"], feat["yaw_rate"]],
        [qpos[2], 0.2, -0.3, 0.7],
        atol=1e-5,
    )
    np.testing.assert_allclose(f[-20:], qpos[7:], atol=1e-6)  # the pose


def test_mjx_step_matches_c_mujoco(env, jitted, pipeline_init):
    """One control step (n_substeps physics steps) of MJX against C MuJoCo on the same model.

    In the air the two agree to float32 rounding (1e-5). Standing on the floor they differ by
    up to ~1e-2 rad: MJX builds a fixed set of box-plane contacts and runs its solver in float32
    for 2 iterations, C MuJoCo its own contact set in float64, so the contact impulses differ.
    """
    reset, step, _ = jitted
    m = env.mj_model
    stand = m.keyframe("stand").qpos.copy()
    rng = np.random.default_rng(0)
    action = rng.uniform(-1, 1, 20).astype(np.float32)
    for height, tol in [(1.0, 1e-5), (0.0, 1e-2)]:
        qpos = stand.copy()
        qpos[2] += height
        data = _data_at(pipeline_init, qpos)
        state = reset(jax.random.PRNGKey(0)).replace(pipeline_state=data)
        state.info["action_filter"] = jnp.zeros(20)
        nxt = step(state, jnp.asarray(action))

        d = mujoco.MjData(m)
        d.qpos[:] = qpos
        d.ctrl[:] = np.asarray(nxt.pipeline_state.ctrl)
        for _ in range(env.n_substeps):
            mujoco.mj_step(m, d)
        np.testing.assert_allclose(np.asarray(nxt.pipeline_state.qpos), d.qpos, atol=tol)


def test_batched_training_env_and_fresh_auto_reset():
    env = envs.make("op3", episode_length=3)
    train_env = envs.wrap_for_training(env)
    reset, step = jax.jit(train_env.reset), jax.jit(train_env.step)
    state = reset(jax.random.split(jax.random.PRNGKey(3), 4))
    assert state.obs.shape == (4, 49)
    first_obs = np.asarray(state.obs)
    # Different keys give different initial states.
    assert np.min(np.abs(first_obs[0] - first_obs[1:]).max(axis=1)) > 1e-4

    action = jnp.zeros((4, 20))
    for t in range(3):
        state = step(state, action)
    assert step._cache_size() == 1 and reset._cache_size() == 1
    assert np.all(np.asarray(state.done) == 1.0)
    assert np.all(np.asarray(state.info["truncation"]) == 1.0)
    # After the time limit: obs is a NEW random start, obs_before_reset the true last one.
    new_obs, last_obs = np.asarray(state.obs), np.asarray(state.info["obs_before_reset"])
    assert np.min(np.abs(new_obs - first_obs).max(axis=1)) > 1e-4, "auto-reset replayed the first state"
    assert np.min(np.abs(new_obs - last_obs).max(axis=1)) > 1e-4
    np.testing.assert_array_equal(new_obs[:, OBS_SLICES["joints_pos"]], np.asarray(state.pipeline_state.qpos[:, 7:]))
    np.testing.assert_array_equal(
        new_obs[:, OBS_SLICES["action_filter_state"]], np.asarray(state.info["action_filter"])
    )
    assert np.all(np.asarray(state.info["episode_metrics"]["length"]) == 3)
    state = step(state, action)
    assert np.all(np.asarray(state.done) == 0.0) and np.all(np.asarray(state.info["steps"]) == 1)

    # Staggered episodes: steps that end one, none and three of them. Exactly the done envs
    # restart, each from the key it split off for this step; the others keep their stepped state.
    state.info["steps"] = jnp.asarray([2, 0, 0, 0], state.info["steps"].dtype)
    fresh_reset = jax.jit(train_env.env.reset)
    for expected_done in ([1, 0, 0, 0], [0, 0, 0, 0], [0, 1, 1, 1]):
        reset_keys = jax.vmap(jax.random.split)(state.info["reset_rng"])[:, 1]
        state = step(state, action)
        done = np.asarray(state.done) == 1.0
        np.testing.assert_array_equal(done, np.asarray(expected_done, bool))
        obs, stepped_obs = np.asarray(state.obs), np.asarray(state.info["obs_before_reset"])
        np.testing.assert_array_equal(obs[~done], stepped_obs[~done])
        np.testing.assert_array_equal(obs[done], np.asarray(fresh_reset(reset_keys).obs)[done])
    assert step._cache_size() == 1


def test_render_frame(env, jitted, offscreen_gl):
    reset, _, _ = jitted
    frame = env.render(reset(jax.random.PRNGKey(0)).pipeline_state, height=48, width=64, camera="track")[0]
    assert frame.shape == (48, 64, 3) and frame.dtype == np.uint8
    assert frame.std() > 5.0, "the frame is blank"
