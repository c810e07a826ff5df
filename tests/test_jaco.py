"""JACO env: observation layout, velocity actuation, reset, rewards, MJX vs C MuJoCo, batching.

MJX compiles this scene slowly on CPU (~1 min per physics function), so every physics test runs
through ONE batched training env (4 envs, episode_length 3) whose reset and step are compiled
once and shared; set states are evaluated with the cheap `observe` on C MuJoCo data.
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

import envs
from envs.jaco import OBS_SLICES

N_ENVS = 4
EPISODE = 3
# Arm joints that put the pinch site 5 cm above the bin floor at (0.05, -0.05), hand down.
LOW_ARM = np.array([0.0264, 2.2663, 4.8318, 0.1719, -0.6684, 0.1005])


@pytest.fixture(scope="module")
def env():
    return envs.make("jaco", episode_length=EPISODE)


@pytest.fixture(scope="module")
def train(env):
    train_env = envs.wrap_for_training(env)
    return train_env, jax.jit(train_env.reset), jax.jit(train_env.step)


@pytest.fixture(scope="module")
def first_state(train):
    _, reset, _ = train
    return reset(jax.random.split(jax.random.PRNGKey(0), N_ENVS))


@pytest.fixture(scope="module")
def observe(env):
    return jax.jit(env.observe)


def _index(tree, i):
    return jax.tree.map(lambda x: x[i], tree)


def _no_reset(state):
    """Zero the episode step counters so that the wrapper keeps stepping the same episode."""
    info = dict(state.info)
    info["steps"] = jnp.zeros_like(info["steps"])
    return state.replace(done=jnp.zeros_like(state.done), info=info)


def _with_qpos(state, qpos, qvel=None):
    """The batched state with every env's physics moved to `qpos` (`qvel`), same dtypes."""
    d = state.pipeline_state
    qpos = jnp.broadcast_to(jnp.asarray(qpos, d.qpos.dtype), d.qpos.shape)
    qvel = jnp.zeros_like(d.qvel) if qvel is None else jnp.broadcast_to(jnp.asarray(qvel, d.qvel.dtype), d.qvel.shape)
    return _no_reset(state.replace(pipeline_state=d.replace(qpos=qpos, qvel=qvel)))


def _c_data(env, qpos, qvel=None):
    d = mujoco.MjData(env.mj_model)
    d.qpos[:] = qpos
    if qvel is not None:
        d.qvel[:] = qvel
    mujoco.mj_forward(env.mj_model, d)
    return d


def _home(env):
    return env.mj_model.keyframe("home").qpos.copy()


def test_config_errors():
    with pytest.raises(ValueError, match="bogus"):
        envs.make("jaco", bogus=1)
    with pytest.raises(ValueError, match="whole multiple"):
        envs.make("jaco", sim_dt=0.03)
    with pytest.raises(ValueError, match="does not fit"):
        envs.make("jaco", cube_spawn_half=0.01)


def test_observation_layout_and_bounds(env, first_state):
    obs, d = np.asarray(first_state.obs), first_state.pipeline_state
    assert obs.shape == (N_ENVS, 72) and env.observation_size == 72 and obs.dtype == np.float32
    assert np.all(np.isfinite(obs))
    sizes = [s.stop - s.start for s in OBS_SLICES.values()]
    assert sum(sizes) == 72 and list(OBS_SLICES)[:6] == [
        "arm_joints_pos",
        "arm_joints_vel",
        "finger_joints_pos",
        "finger_joints_vel",
        "fingertip_sensors",
        "pinch_site_pos",
    ]
    assert OBS_SLICES["red_rel_pos"].start == 24 and OBS_SLICES["blue_rel_pos"].start == 48
    qpos, qvel = np.asarray(d.qpos), np.asarray(d.qvel)
    o = {k: obs[:, s] for k, s in OBS_SLICES.items()}
    np.testing.assert_array_equal(o["arm_joints_pos"], qpos[:, :6])
    np.testing.assert_array_equal(o["arm_joints_vel"], qvel[:, :6])
    np.testing.assert_array_equal(o["finger_joints_pos"], qpos[:, 6:9])
    np.testing.assert_array_equal(o["finger_joints_vel"], qvel[:, 6:9])
    np.testing.assert_array_equal(o["fingertip_sensors"], np.asarray(d.sensordata)[:, :3])
    pinch = np.asarray(d.site_xpos)[:, env.mj_model.site("pinchsite").id]
    np.testing.assert_array_equal(o["pinch_site_pos"], pinch)
    for name, q0 in (("red", 9), ("blue", 16)):
        body = np.asarray(d.xpos)[:, env.mj_model.body(f"{name}_cube").id]
        np.testing.assert_allclose(o[f"{name}_pos"], body, atol=1e-6)
        np.testing.assert_array_equal(o[f"{name}_pos"], qpos[:, q0 : q0 + 3])
        np.testing.assert_array_equal(o[f"{name}_quat"], qpos[:, q0 + 3 : q0 + 7])
        np.testing.assert_allclose(o[f"{name}_rel_pos"], body - pinch, atol=1e-6)
        np.testing.assert_array_equal(o[f"{name}_proptype"], np.tile([1, 0, 0, 0, 0], (N_ENVS, 1)))
        np.testing.assert_allclose(o[f"{name}_dimensions"], 0.05, atol=1e-6)
    low, high = env.observation_bounds
    assert low.shape == high.shape == (72,) and np.all(low < high)
    assert np.all((obs >= low) & (obs <= high))
    # The cube boxes are the bin region: a 5 cm lift is a large step in normalised height (the
    # curiosity reward sees it), where the arm's whole reach sphere made it 0.077.
    for name in ("red", "blue"):
        z = OBS_SLICES[f"{name}_pos"].start + 2
        assert 2 * 0.05 / (high[z] - low[z]) >= 0.2
    wide_low, wide_high = envs.make("jaco", wide_observation_bounds=True).observation_bounds
    assert 2 * 0.05 / (wide_high[z] - wide_low[z]) < 0.08


def _outside(obs, bounds):
    low, high = bounds
    return (obs < low) | (obs > high)


def test_random_actions_stay_inside_the_observation_bounds(env, train, first_state):
    """From resets, 200 steps of Gaussian (the initial policy's std 0.7) and of uniform actions:
    no observation leaves the bounds (benchmarks/jaco_probe.py: with scripted presses too, only
    1.15% of the touch readings did, which clip)."""
    _, _, step = train
    rng = np.random.default_rng(3)
    obs = []
    for sample in (lambda: rng.normal(0.0, 0.7, (N_ENVS, 9)), lambda: rng.uniform(-1.0, 1.0, (N_ENVS, 9))):
        state = first_state
        for _ in range(200):
            state = step(_no_reset(state), jnp.asarray(sample(), jnp.float32))
            obs.append(np.asarray(state.obs))
    obs = np.concatenate(obs)
    assert np.mean(_outside(obs, env.observation_bounds)) <= 1e-3
    pinch = obs[:, OBS_SLICES["pinch_site_pos"]]
    assert np.ptp(pinch, axis=0).max() > 0.1  # the hand did move around


def test_behaviour_features_for_the_reset_states(env, first_state):
    f = np.asarray(jax.vmap(env.behaviour_features)(first_state))
    assert f.shape == (N_ENVS, len(env.behaviour_feature_names)) == (N_ENVS, 15)
    feat = {n: f[:, i] for i, n in enumerate(env.behaviour_feature_names)}
    obs = np.asarray(first_state.obs)
    np.testing.assert_array_equal(
        np.stack([feat["pinch_x"], feat["pinch_y"], feat["pinch_z"]], 1), obs[:, OBS_SLICES["pinch_site_pos"]]
    )
    for c in ("red", "blue"):
        np.testing.assert_array_equal(
            np.stack([feat[f"{c}_x"], feat[f"{c}_y"], feat[f"{c}_z"]], 1), obs[:, OBS_SLICES[f"{c}_pos"]]
        )
        np.testing.assert_allclose(
            feat[f"{c}_hand_distance"], np.linalg.norm(obs[:, OBS_SLICES[f"{c}_rel_pos"]], axis=1), rtol=1e-6
        )
        np.testing.assert_allclose(feat[f"{c}_speed"], 0.0, atol=1e-6)  # at rest after a reset
    np.testing.assert_allclose(feat["finger_closure"], obs[:, OBS_SLICES["finger_joints_pos"]].mean(1), rtol=1e-6)
    np.testing.assert_allclose(feat["touch_total"], 0.0)


def test_reset_is_random_and_cubes_spawn_apart_in_the_bin(env, first_state):
    obs = np.asarray(first_state.obs)
    assert np.min(np.abs(obs[0] - obs[1:]).max(axis=1)) > 1e-3, "two keys gave the same start"
    qpos = np.asarray(first_state.pipeline_state.qpos)
    home = _home(env)
    assert np.all(np.abs(qpos[:, :6] - home[:6]) <= env.config.joint_noise + 1e-6)
    assert np.all((qpos[:, 6:9] >= home[6:9] - 1e-6) & (qpos[:, 6:9] <= home[6:9] + env.config.finger_noise + 1e-6))
    # The spawn rule over many keys: inside the square, on the floor, flat, apart.
    red, blue = jax.jit(jax.vmap(env.spawn_cubes))(jax.random.split(jax.random.PRNGKey(7), 2000))
    red, blue = np.asarray(red), np.asarray(blue)
    h = env.config.cube_spawn_half
    for cube in (red, blue):
        assert np.all(np.abs(cube[:, :2]) <= h + 1e-6)
        np.testing.assert_allclose(cube[:, 2], 0.025, atol=1e-6)
        np.testing.assert_allclose(np.linalg.norm(cube[:, 3:], axis=1), 1.0, atol=1e-5)
        np.testing.assert_allclose(cube[:, 4:6], 0.0, atol=1e-6)  # yaw only
    sep = np.linalg.norm(red[:, :2] - blue[:, :2], axis=1)
    assert sep.min() >= env.config.cube_min_separation - 1e-6
    assert red[:, 0].std() > 0.04 and blue[:, 1].std() > 0.04  # spread over the square
    # The cubes of the reset states follow the same rule, and settle without moving much.
    np.testing.assert_allclose(qpos[:, [11, 18]], 0.025, atol=1e-3)
    assert np.all(np.linalg.norm(qpos[:, 9:11] - qpos[:, 16:18], axis=1) >= env.config.cube_min_separation - 1e-6)


def test_actions_are_clipped_velocity_targets(env, train, first_state):
    _, _, step = train
    state = _with_qpos(first_state, _home(env))
    action = np.zeros((N_ENVS, 9), np.float32)
    action[:, 0] = 1.0  # joint 1 at full speed
    action[1, 3] = -1.0  # env 1 also turns joint 4 backwards
    big = action * 5.0
    a = step(state, jnp.asarray(action))
    b = step(state, jnp.asarray(big))
    np.testing.assert_array_equal(np.asarray(b.pipeline_state.ctrl), action)
    np.testing.assert_allclose(np.asarray(a.pipeline_state.qpos), np.asarray(b.pipeline_state.qpos), atol=1e-6)
    for _ in range(2):
        a = step(_no_reset(a), jnp.asarray(action))
    qvel = np.asarray(a.pipeline_state.qvel)
    vmax = env._vmax
    # After 0.15 s the servos run near their speed limits, the others hold still.
    assert np.all((qvel[:, 0] > 0.8 * vmax[0]) & (qvel[:, 0] < 1.05 * vmax[0])), qvel[:, 0]
    assert -1.05 * vmax[3] < qvel[1, 3] < -0.8 * vmax[3]
    assert np.all(np.abs(qvel[:, 1:3]) < 0.1) and np.all(np.abs(qvel[[0, 2, 3], 3]) < 0.1)
    # Zero action holds the pose (gravity compensated): no drift over 3 steps.
    held = state
    for _ in range(3):
        held = step(_no_reset(held), jnp.zeros((N_ENVS, 9)))
    np.testing.assert_allclose(
        np.asarray(held.pipeline_state.qpos)[:, :9], np.asarray(state.pipeline_state.qpos)[:, :9], atol=2e-3
    )


def test_rewards_for_set_states(env, observe):
    home = _home(env)
    pinch_id = env.mj_model.site("pinchsite").id
    th, lift = env.config.reach_threshold, env.config.lift_height

    def rewards(qpos, qvel=None):
        _, r = observe(mjx.put_data(env.mj_model, _c_data(env, qpos, qvel)))
        return {k: float(v) for k, v in r.items()}

    # Arm at home, both cubes at rest on the bin floor: nothing.
    assert rewards(home) == dict.fromkeys(env.task_names, 0.0)
    # Red cube at the pinch site, lifted above the bin (held in the hand): reach and lift red.
    pinch = _c_data(env, home).site_xpos[pinch_id].copy()
    assert pinch[2] > 0.025 + lift + 0.1
    for offset, expected in ((0.0, 1.0), (0.8 * th, 1.0), (1.2 * th, 0.0)):
        q = home.copy()
        q[9:12] = pinch + np.array([offset, 0, 0])
        r = rewards(q)
        assert r["reach_red"] == r["lift_red"] == expected, (offset, r)
        assert r["reach_blue"] == r["lift_blue"] == r["move_red"] == 0.0
    q = home.copy()
    q[16:19] = pinch  # the blue one instead
    r = rewards(q)
    assert r["reach_blue"] == r["lift_blue"] == 1.0 and r["reach_red"] == r["lift_red"] == 0.0
    # A cube high in the air but away from the hand is not lifted.
    q = home.copy()
    q[9:12] = [0.0, -0.1, 0.3]
    assert rewards(q)["lift_red"] == 0.0
    # Hand low at a cube resting on the floor: reach 1, lift 0.
    q = home.copy()
    q[:6] = LOW_ARM
    low_pinch = _c_data(env, q).site_xpos[pinch_id].copy()
    assert low_pinch[2] < 0.06
    q[9:11] = low_pinch[:2]
    r = rewards(q)
    assert r["reach_red"] == 1.0 and r["lift_red"] == 0.0
    # move_red: the red cube's linear speed above move_speed; blue moving or spinning is not it.
    speed = env.config.move_speed
    for i, v, expected in (
        (9, 2 * speed, 1.0),
        (10, -2 * speed, 1.0),
        (9, 0.5 * speed, 0.0),
        (15, 2 * speed, 0.0),
        (12, 5.0, 0.0),
    ):
        qvel = np.zeros(env.mj_model.nv)
        qvel[i] = v
        assert rewards(home, qvel)["move_red"] == expected, (i, v)


def test_mjx_rollout_matches_c_mujoco_without_contact(env, train, first_state):
    """Two control steps (10 physics steps) with the cubes in free fall above the bin.

    Without contacts MJX (float32) and C MuJoCo (float64) agree to 1e-4 in qpos, 1e-3 in qvel.
    """
    _, _, step = train
    m = env.mj_model
    qpos = _home(env)
    qpos[9:12] = [-0.1, -0.1, 0.6]
    qpos[16:19] = [0.1, -0.1, 0.6]
    state = _with_qpos(first_state, qpos)
    rng = np.random.default_rng(0)
    d = _c_data(env, qpos)
    for t in range(2):
        action = rng.uniform(-1, 1, (N_ENVS, 9)).astype(np.float32)
        state = step(_no_reset(state), jnp.asarray(action))
        d.ctrl[:] = action[0]
        for _ in range(env.n_substeps):
            mujoco.mj_step(m, d)
        assert d.ncon == 0
        np.testing.assert_allclose(np.asarray(state.pipeline_state.qpos[0]), d.qpos, atol=1e-4)
        np.testing.assert_allclose(np.asarray(state.pipeline_state.qvel[0]), d.qvel, atol=1e-3)
    assert np.all(np.asarray(state.pipeline_state.qpos[:, 11]) < 0.6 - 0.01)  # the cubes fell


def test_cube_on_a_slanted_wall_slides_back_into_the_bin(env, train, first_state):
    _, _, step = train
    qpos = _home(env)
    # Red on the +x wall's inner face, about 6 cm up the slope; blue on the floor.
    slope = np.deg2rad(55)
    qpos[9:12] = [0.15 + 0.06 * np.cos(slope) - 0.03, 0.0, 0.06 * np.sin(slope) + 0.03]
    qpos[16:19] = [-0.08, -0.08, 0.025]
    state = _with_qpos(first_state, qpos)
    for _ in range(20):
        state = step(_no_reset(state), jnp.zeros((N_ENVS, 9)))
    red = np.asarray(state.pipeline_state.qpos)[:, 9:12]
    assert np.all(red[:, 0] < 0.15) and np.all(red[:, 2] < 0.04), red  # back down on the floor
    assert np.all(np.abs(red[:, 1]) < 0.05)
    blue = np.asarray(state.pipeline_state.qpos)[:, 16:19]
    np.testing.assert_allclose(blue, np.tile([-0.08, -0.08, 0.025], (N_ENVS, 1)), atol=2e-3)


def test_a_scripted_grasp_lifts_the_red_cube(env, train, first_state):
    """The hand can hold and raise a cube in MJX, and lift_red then fires: SelMo's JACO run found no
    lift (RESULTS.md), so the physics must allow one. A Jacobian controller (from C MuJoCo, on env
    0's state) lowers the open hand onto the red cube, closes the fingers, and raises it 0.2 m."""
    _, _, step = train
    m = env.mj_model
    site, red = m.site("pinchsite").id, slice(9, 12)
    half = env._cube_half
    above = _c_data(env, _home(env)).site_xpos[site].copy()
    qpos = _home(env)
    qpos[9:16] = [above[0], above[1], half, 1, 0, 0, 0]  # red right under the pinch site
    qpos[16:23] = [above[0] + 0.12, above[1] + 0.12, half, 1, 0, 0, 0]
    state = _with_qpos(first_state, qpos)
    hand_down = _c_data(env, qpos).site_xmat[site].reshape(3, 3).copy()
    jac_pos, jac_rot = np.zeros((3, m.nv)), np.zeros((3, m.nv))

    def action(target, fingers):  # pinch site to `target` at <= 0.1 m/s, hand kept pointing down
        d = _c_data(env, np.asarray(state.pipeline_state.qpos[0]), np.asarray(state.pipeline_state.qvel[0]))
        mujoco.mj_jacSite(m, d, jac_pos, jac_rot, site)
        rot = d.site_xmat[site].reshape(3, 3)
        twist = np.concatenate(
            [
                np.clip(2.0 * (target - d.site_xpos[site]), -0.1, 0.1),
                sum(np.cross(rot[:, i], hand_down[:, i]) for i in range(3)),
            ]
        )
        dq = np.linalg.lstsq(np.vstack([jac_pos[:, :6], jac_rot[:, :6]]), twist, rcond=None)[0]
        a = np.concatenate([np.clip(dq / env._vmax[:6], -1, 1), np.full(3, fingers)])
        return jnp.asarray(np.tile(a, (N_ENVS, 1)), jnp.float32)

    lifted, obs = [], []
    for target, fingers, steps in [
        (qpos[9:12], -1.0, 60),  # descend, fingers open
        (None, 1.0, 20),  # close where the hand is
        (np.array([above[0], above[1], half + 0.2]), 1.0, 60),
    ]:  # raise
        hold = target is None
        for _ in range(steps):
            goal = np.asarray(state.pipeline_state.site_xpos[0, site]) if hold else target
            state = step(_no_reset(state), action(goal, fingers))
            lifted.append(np.asarray(state.metrics["lift_red"]))
            obs.append(np.asarray(state.obs))
    lifted = np.array(lifted)
    # A real grasp stays inside the observation bounds, its touch readings included.
    assert not _outside(np.concatenate(obs), env.observation_bounds).any()
    assert not lifted[:80].any()  # not before the hand closes and rises
    assert lifted[-20:].all(), lifted[-20:]  # held 0.2 m up for the last second, in every env
    cubes = np.asarray(state.pipeline_state.qpos)
    assert np.all(cubes[:, red][:, 2] > half + 0.15) and np.all(np.abs(cubes[:, 18] - half) < 2e-3)


@pytest.fixture(scope="module")
def firm(env):
    """The firm-grip hand (`Config.firm_grip`), a whole episode long: its own compiled step."""
    firm_env = envs.make("jaco", firm_grip=True)
    train_env = envs.wrap_for_training(firm_env)
    return firm_env, jax.jit(train_env.reset), jax.jit(train_env.step)


def test_the_firm_grip_holds_a_lifted_cube_for_a_whole_episode(firm):
    """With `firm_grip` a scripted grasp lifts the red cube and holds it to the episode's end, at
    finger commands 0.3 and 1 and under Gaussian arm noise (stddev 0.3) once the hand has closed:
    envs 0-3 are (f, sigma) = (0.3, 0), (1, 0), (0.3, 0.3), (1, 0.3). The default hand drops it
    (`benchmarks/jaco_grip_probe.py`). Physics changes outside the hand x cube contacts: none."""
    firm_env, reset, step = firm
    m, base = firm_env.mj_model, envs.make("jaco").mj_model
    changed = set(envs.jaco.hand_cube_pairs(m))
    assert len(changed) == 14
    same = [i for i in range(m.npair) if i not in changed]
    np.testing.assert_array_equal(m.pair_friction[same], base.pair_friction[same])
    np.testing.assert_array_equal(m.pair_solimp[same], base.pair_solimp[same])
    np.testing.assert_array_equal(m.actuator_gainprm[:6], base.actuator_gainprm[:6])

    site, half = m.site("pinchsite").id, firm_env._cube_half
    episode = firm_env.episode_length
    above = _c_data(firm_env, _home(firm_env)).site_xpos[site].copy()
    qpos = _home(firm_env)
    qpos[9:16] = [above[0], above[1], half, 1, 0, 0, 0]  # red right under the pinch site
    qpos[16:23] = [above[0] + 0.12, above[1] + 0.12, half, 1, 0, 0, 0]
    state = _with_qpos(reset(jax.random.split(jax.random.PRNGKey(0), N_ENVS)), qpos)
    hand_down = _c_data(firm_env, qpos).site_xmat[site].reshape(3, 3).copy()
    fingers, sigma = np.array([0.3, 1.0, 0.3, 1.0]), np.array([0.0, 0.0, 0.3, 0.3])
    rng = np.random.default_rng(0)
    jac_pos, jac_rot = np.zeros((3, m.nv)), np.zeros((3, m.nv))

    def arm(i, target):  # env i's pinch site to `target` at <= 0.1 m/s, hand kept pointing down
        d = _c_data(firm_env, np.asarray(state.pipeline_state.qpos[i]), np.asarray(state.pipeline_state.qvel[i]))
        mujoco.mj_jacSite(m, d, jac_pos, jac_rot, site)
        rot = d.site_xmat[site].reshape(3, 3)
        target = d.site_xpos[site] if target is None else target
        twist = np.concatenate(
            [
                np.clip(2.0 * (target - d.site_xpos[site]), -0.1, 0.1),
                sum(np.cross(rot[:, k], hand_down[:, k]) for k in range(3)),
            ]
        )
        dq = np.linalg.lstsq(np.vstack([jac_pos[:, :6], jac_rot[:, :6]]), twist, rcond=None)[0]
        return np.clip(dq / firm_env._vmax[:6], -1, 1)

    lifted = []
    up = np.array([above[0], above[1], half + 0.2])
    for t in range(episode):  # descend with the hand open, close where the hand is, raise and hold
        target, f = (qpos[9:12], -np.ones(N_ENVS)) if t < 60 else ((None, fingers) if t < 80 else (up, fingers))
        a = np.stack([arm(i, target) for i in range(N_ENVS)])
        if t >= 80:
            a += sigma[:, None] * rng.normal(size=a.shape)
        state = step(state, jnp.asarray(np.concatenate([a, f[:, None].repeat(3, 1)], 1), jnp.float32))
        assert not np.asarray(state.done).any() or t == episode - 1
        lifted.append(np.asarray(state.metrics["lift_red"]))
    lifted = np.array(lifted)
    assert not lifted[:80].any()  # not before the hand closes and rises
    assert lifted.any(axis=0).all(), lifted.sum(axis=0)  # lifted in every env
    first = lifted.argmax(axis=0)
    assert np.all(first < 100), first
    # Held from its first lifted step to the episode's end, in every env: it never drops.
    for i in range(N_ENVS):
        assert lifted[first[i] :, i].all(), (i, np.nonzero(~lifted[first[i] :, i].astype(bool))[0][:5] + first[i])


def test_no_early_termination_and_fresh_auto_reset(env, train, first_state):
    _, reset, step = train
    first_obs = np.asarray(first_state.obs)
    rng = np.random.default_rng(1)
    state = first_state
    for t in range(1, 2 * EPISODE + 1):
        state = step(state, jnp.asarray(rng.uniform(-1, 1, (N_ENVS, 9)).astype(np.float32)))
        done, trunc = np.asarray(state.done), np.asarray(state.info["truncation"])
        # Episodes end only by the time limit, as truncations.
        np.testing.assert_array_equal(done, float(t % EPISODE == 0))
        np.testing.assert_array_equal(trunc, done)
        for k in env.task_names:
            assert state.metrics[k].shape == (N_ENVS,)
        if t == EPISODE:
            new_obs, last_obs = np.asarray(state.obs), np.asarray(state.info["obs_before_reset"])
            assert np.min(np.abs(new_obs - first_obs).max(axis=1)) > 1e-3, "auto-reset replayed the first state"
            assert np.min(np.abs(new_obs - last_obs).max(axis=1)) > 1e-3
            np.testing.assert_array_equal(
                new_obs[:, OBS_SLICES["arm_joints_pos"]], np.asarray(state.pipeline_state.qpos[:, :6])
            )
            assert np.all(np.asarray(state.info["episode_metrics"]["length"]) == EPISODE)
            assert set(env.task_names) <= set(state.info["episode_metrics"])
        if t == EPISODE + 1:
            assert np.all(np.asarray(state.info["steps"]) == 1)
    assert step._cache_size() == 1 and reset._cache_size() == 1


def test_render_frame(env, first_state, offscreen_gl):
    frame = env.render(_index(first_state.pipeline_state, 0), height=48, width=64, camera="front")[0]
    assert frame.shape == (48, 64, 3) and frame.dtype == np.uint8
    assert frame.std() > 5.0, "the frame is blank"
