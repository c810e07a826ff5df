"""selmo_mjx.py: losses against hand computations, replays, learner gating, bank, checkpoints, resume.

Every test that runs the env uses the ONE tiny config `TINY` so that the iteration compiles once
(the OP3 step alone takes 1-2 min to compile on a small CPU); `selmo_mjx.get_learner` reuses it.
"""

import contextlib
import dataclasses
import glob
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import time
import types

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import common
from benchmarks.tb_scalars import read_scalars
import selmo_mjx as S
from envs import MjxEnv
from same_seed import assert_same_seed
from stop_signal import signal_in_iteration_3

TINY = dict(
    env="op3",
    episode_length=20,
    num_envs=4,
    traj_len=10,
    model_replay_size=64,
    policy_replay_size=64,
    batch_size=8,
    samples_per_insert=4.0,
    snapshot_every_episodes=5,
    checkpoint_every=2,
    evaluate_at_end=False,
    eval_every_snapshots=0,
    eval_rollouts=2,
)


def tiny_args(tmp_path, **kw):
    return S.Args(**{**TINY, "run_root": str(tmp_path), **kw})


def tiny_argv(tmp_path, **kw):
    """The command line of `tiny_args(tmp_path, **kw)`."""
    return [
        word for k, v in {**TINY, "run_root": str(tmp_path), **kw}.items() for word in common.flag_text(k, v).split()
    ]


# ---------------------------------------------------------------------------------------------
# MPO
# ---------------------------------------------------------------------------------------------
def test_e_step_weights_and_temperature_dual_by_hand():
    q = np.array([[1.0, 2.0], [3.0, 0.0], [0.0, 1.0]], np.float32)  # [N=3 samples, S=2 states]
    eps, log_temp = 0.1, np.float32(0.5)
    temp = np.log1p(np.exp(log_temp)) + 1e-8  # softplus
    w_hand = np.exp(q / temp) / np.exp(q / temp).sum(0)
    loss_hand = temp * (eps + np.mean(np.log(np.mean(np.exp(q / temp), axis=0))))

    w, loss = S.e_step_weights_and_temperature_loss(jnp.asarray(q), eps, jnp.asarray(temp))
    np.testing.assert_allclose(w, w_hand, rtol=1e-5)
    np.testing.assert_allclose(w.sum(0), 1.0, rtol=1e-6)
    np.testing.assert_allclose(loss, loss_hand, rtol=1e-5)

    # d loss / d temperature = eps - KL(weights || uniform): the dual rises while the E-step moves
    # further than eps from the sampling policy, and falls otherwise.
    kl = np.sum(w_hand * np.log(3 * w_hand), axis=0).mean()
    grad = jax.grad(lambda t: S.e_step_weights_and_temperature_loss(jnp.asarray(q), eps, t)[1])(jnp.float32(temp))
    np.testing.assert_allclose(grad, eps - kl, rtol=1e-4)
    assert kl > 0.1  # so a small epsilon must raise the temperature ...
    for epsilon, direction in [(0.01, +1), (2.0, -1)]:  # ... and a large one lower it
        params = S.Duals(jnp.array([log_temp]), jnp.zeros(2), jnp.zeros(2), jnp.zeros(1))
        g = jax.grad(
            lambda d: S.e_step_weights_and_temperature_loss(jnp.asarray(q), epsilon, S.dual_value(d.log_temperature))[1]
        )(params)
        new = params.log_temperature - 0.1 * g.log_temperature
        assert np.sign(float(new[0] - log_temp)) == direction


def test_mpo_loss_kl_duals_and_policy_gradient():
    args = S.Args(action_penalization=False)
    rng = np.random.default_rng(0)
    s, d, n = 5, 3, 20
    t_mean, t_std = jnp.asarray(rng.normal(size=(s, d)), jnp.float32), jnp.full((s, d), 0.5)
    actions = t_mean + t_std * jnp.asarray(rng.normal(size=(n, s, d)), jnp.float32)
    q = -jnp.sum(jnp.square(actions - 1.0), -1)  # best action: all ones
    duals = S.init_duals(args, d)
    # Online == target: zero KL, so the alpha duals fall (their gradient is +epsilon > 0) ...
    loss, stats = S.mpo_loss(duals, t_mean, t_std, t_mean, t_std, actions, q, args)
    assert abs(float(stats["mpo/kl_mean_rel"])) < 1e-6 and abs(float(stats["mpo/kl_stddev_rel"])) < 1e-6
    g = jax.grad(lambda du: S.mpo_loss(du, t_mean, t_std, t_mean, t_std, actions, q, args)[0])(duals)
    assert np.all(np.asarray(g.log_alpha_mean) > 0) and np.all(np.asarray(g.log_alpha_stddev) > 0)
    # ... and a KL above the bound makes them rise.
    g = jax.grad(lambda du: S.mpo_loss(du, t_mean + 1.0, t_std, t_mean, t_std, actions, q, args)[0])(duals)
    assert np.all(np.asarray(g.log_alpha_mean) < 0)
    # The M-step moves the mean towards the high-Q actions.
    g_mean = jax.grad(
        lambda m: S.mpo_loss(
            duals._replace(log_alpha_mean=jnp.full((d,), -18.0)), m, t_std, t_mean, t_std, actions, q, args
        )[0]
    )(t_mean)
    assert float(jnp.sum(-g_mean * (1.0 - t_mean))) > 0


# ---------------------------------------------------------------------------------------------
# Retrace
# ---------------------------------------------------------------------------------------------
def test_retrace_by_hand():
    g = 0.9
    r = np.array([1.0, 2.0, 3.0], np.float32)
    q = np.array([0.5, 1.5, -1.0], np.float32)  # Q_target(s_t, a_t)
    v = np.array([2.0, -0.5, 4.0], np.float32)  # V(s'_t)
    c = np.array([0.3, 0.8, 0.6], np.float32)
    zeros = np.zeros(3, np.float32)

    def ret(term, end, c=c):
        return np.asarray(S.retrace_targets(*(jnp.asarray(x) for x in (r, term, end, q, v, c)), g))

    # No episode end: the full trace.
    g2 = r[2] + g * v[2]
    g1 = r[1] + g * (v[1] + c[2] * (g2 - q[2]))
    g0 = r[0] + g * (v[0] + c[1] * (g1 - q[1]))
    np.testing.assert_allclose(ret(zeros, zeros), [g0, g1, g2], rtol=1e-6)

    # Termination at t=1: no bootstrap there, and the trace does not cross into the new episode.
    term = np.array([0, 1, 0], np.float32)
    g1t = r[1]
    np.testing.assert_allclose(ret(term, term), [r[0] + g * (v[0] + c[1] * (g1t - q[1])), g1t, g2], rtol=1e-6)

    # Truncation (time limit) at t=1: bootstrap from V of the true last observation, cut the trace.
    end = np.array([0, 1, 0], np.float32)
    g1u = r[1] + g * v[1]
    np.testing.assert_allclose(ret(zeros, end), [r[0] + g * (v[0] + c[1] * (g1u - q[1])), g1u, g2], rtol=1e-6)

    # A fully truncated trace (pi far from mu: c = 0) is one-step TD with the expected value.
    np.testing.assert_allclose(ret(zeros, zeros, zeros), r + g * v, rtol=1e-6)

    # c = lambda * min(1, pi/mu).
    np.testing.assert_allclose(S.trace_coefficients(jnp.log(jnp.array([2.0, 0.5])), 0.95), [0.95, 0.475], rtol=1e-6)


def test_retrace_parallel_scan_equals_the_backward_loop():
    """At the paper's T = 50, with episodes ending (terminations and truncations) mid-trajectory:
    the parallel scan gives the recursion's values, computed here step by step in float64."""
    rng = np.random.default_rng(0)
    T, g = 50, 0.99
    r, q, v = (rng.normal(size=(4, T)) for _ in range(3))
    c = 0.95 * np.minimum(1.0, rng.lognormal(size=(4, T)))
    end = (rng.random((4, T)) < 0.1).astype(float)
    term = end * (rng.random((4, T)) < 0.5)
    expected = np.zeros((4, T))
    for i in range(4):
        nxt = 0.0
        for t in reversed(range(T)):
            trace = 0.0 if t == T - 1 else (1 - end[i, t]) * c[i, t + 1] * (nxt - q[i, t + 1])
            nxt = expected[i, t] = r[i, t] + g * (1 - term[i, t]) * (v[i, t] + trace)
    args = (jnp.asarray(x, jnp.float32) for x in (r, term, end, q, v, c))
    got = jax.vmap(S.retrace_targets, in_axes=(0, 0, 0, 0, 0, 0, None))(*args, g)
    assert 0 < end.sum() and 0 < term.sum() < end.sum()
    np.testing.assert_allclose(np.asarray(got), expected, rtol=1e-5, atol=1e-5)


# ---------------------------------------------------------------------------------------------
# World model and curiosity reward
# ---------------------------------------------------------------------------------------------
def test_value_rows_hold_every_bootstrapped_next_state():
    """V(s'_t) is read from the row value_rows names; it must hold the TRUE s'_t wherever Retrace
    bootstraps (no termination): after a truncation that is obs_before_reset, not s_{t+1}."""
    T, O = 6, 3
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(3, T, O)).astype(np.float32)
    next_obs = np.concatenate([obs[:, 1:], rng.normal(size=(3, 1, O))], axis=1).astype(np.float32)
    truncation, terminal = np.zeros((3, T), np.float32), np.zeros((3, T), np.float32)
    truncation[0, 2] = 1.0  # item 0: time limit at t=2, a new episode starts at t=3
    next_obs[0, 2] = rng.normal(size=O)
    terminal[1, 3] = 1.0  # item 1: a fall at t=3 (its s' is never used)
    next_obs[1, 3] = rng.normal(size=O)
    truncation[2, T - 1] = 1.0  # item 2: time limit on the last step
    for one_truncation, rows_per_item in [(True, T + 2), (False, 2 * T)]:
        states, rows = S.value_rows(jnp.asarray(obs), jnp.asarray(next_obs), jnp.asarray(truncation), one_truncation)
        assert states.shape == (3, rows_per_item, O) and rows.shape == (3, T)
        np.testing.assert_array_equal(states[:, :T], obs)  # the E-step's states come first
        picked = np.take_along_axis(np.asarray(states), np.asarray(rows)[..., None], axis=1)
        used = terminal == 0
        np.testing.assert_array_equal(picked[used], next_obs[used])
    # The reuse path really shares rows: s'_0 is read from row 1 (= s_1), not a row of its own.
    _, rows = S.value_rows(jnp.asarray(obs), jnp.asarray(next_obs), jnp.asarray(truncation), True)
    assert int(rows[1, 0]) == 1 and int(rows[0, 2]) == T + 1 and int(rows[1, T - 1]) == T


def _world_model_loss_curve(model, seed: int, steps: int = 200, every: int = 20) -> np.ndarray:
    """The world-model loss on one fixed batch, before and after every `every` of `steps` Adam steps."""
    rng = np.random.default_rng(0)
    obs = jnp.asarray(rng.uniform(-1, 1, (64, 7)), jnp.float32)
    act = jnp.asarray(rng.uniform(-1, 1, (64, 3)), jnp.float32)
    nxt = jnp.clip(obs + 0.3 * jnp.tanh(act @ jnp.ones((3, 7))) - 0.1 * obs, -1, 1)
    params = model.init(jax.random.PRNGKey(seed), obs[0], act[0])
    tx = optax.adam(3e-4)
    opt = tx.init(params)
    loss_fn = jax.jit(lambda p: jnp.mean(S.world_model_errors(p, model, obs, act, nxt, True)))

    @jax.jit
    def step(p, o):
        grads = jax.grad(loss_fn)(p)
        up, o = tx.update(grads, o, p)
        return optax.apply_updates(p, up), o

    curve = [float(loss_fn(params))]
    for i in range(steps):
        params, opt = step(params, opt)
        if (i + 1) % every == 0:
            curve.append(float(loss_fn(params)))
    return np.asarray(curve)


def test_world_model_loss_decreases_on_a_fixed_batch():
    curve = _world_model_loss_curve(S.WorldModel(7), seed=0)
    assert curve[-1] < 0.5 * curve[0]


def test_bfloat16_matmuls_keep_the_loss_curve_within_seed_noise():
    """--matmul-dtype bfloat16 reaches all three networks, which then compute in bfloat16 (their
    outputs differ from float32's) but return float32, and the world model's loss curve from one
    init stays within the spread that the init seed alone gives in float32."""
    networks = S.make_networks(S.Args(matmul_dtype="bfloat16"), 7, 3)
    assert [n.dtype for n in networks] == [jnp.bfloat16] * 3
    assert [n.dtype for n in S.make_networks(S.Args(), 7, 3)] == [jnp.float32] * 3
    model, f32_model = networks[2], S.WorldModel(7)
    obs, act = jnp.full((7,), 0.3), jnp.full((3,), -0.2)
    params = f32_model.init(jax.random.PRNGKey(0), obs, act)
    out, f32_out = model.apply(params, obs, act), f32_model.apply(params, obs, act)
    assert out.dtype == jnp.float32 and 0 < float(jnp.max(jnp.abs(out - f32_out))) < 0.05

    f32 = np.stack([_world_model_loss_curve(f32_model, seed) for seed in (0, 1, 2)])
    bf16 = _world_model_loss_curve(model, seed=0)
    spread = f32.max(0) - f32.min(0)
    assert bf16[-1] < 0.5 * bf16[0]
    np.testing.assert_array_less(np.abs(bf16 - f32[0]), spread + 1e-6)


def test_curiosity_reward_by_hand():
    sq = np.array([[0.01, 0.04, 0.0], [0.5, 0.1, 0.3]], np.float32)
    np.testing.assert_allclose(S.curiosity_reward(jnp.asarray(sq), 10.0), np.tanh(10 * sq.mean(-1)), rtol=1e-6)
    np.testing.assert_allclose(S.curiosity_reward(jnp.asarray(sq), 10.0, False), np.tanh(10 * sq.sum(-1)), rtol=1e-6)
    # On normalised states: bounds (0, 4) map 3 -> 0.5.
    np.testing.assert_allclose(
        S.normalize_obs(jnp.array([3.0, -9.0, 9.0]), jnp.zeros(3), jnp.full(3, 4.0)), [0.5, -1, 1]
    )
    # --reward-exclude: the mean runs over the kept dimensions only.
    w = jnp.array([1.0, 0.0, 1.0])
    np.testing.assert_allclose(
        S.curiosity_reward(jnp.asarray(sq), 10.0, True, w), np.tanh(10 * sq[:, [0, 2]].mean(-1)), rtol=1e-6
    )


def test_curiosity_group_shares_sum_to_one_and_follow_a_planted_error():
    # An env of three observation groups: the group matrix and --reward-exclude's mask of its contract.
    env = types.SimpleNamespace(obs_slices={"a": slice(0, 2), "b": slice(2, 5), "c": slice(5, 6)}, observation_size=6)
    groups = jnp.asarray(MjxEnv.obs_group_matrix(env))
    np.testing.assert_array_equal(groups.sum(0), [2, 3, 1])
    np.testing.assert_array_equal(MjxEnv.obs_group_mask(env, ["b"], "--x"), [1, 1, 0, 0, 0, 1])
    with pytest.raises(ValueError, match="--x leaves no observation dimension"):
        MjxEnv.obs_group_mask(env, ["a", "b", "c"], "--x")
    rng = np.random.default_rng(0)
    base = rng.uniform(0, 0.01, (4, 10, 6)).astype(np.float32)  # [B, T, D] squared errors
    ones = jnp.ones(6)

    def shares(sq, w=ones):
        err, r_without = S.curiosity_group_stats(jnp.asarray(sq), groups, 10.0, True, w)
        return np.asarray(err / err.sum()), np.asarray(r_without)

    share, _ = shares(base)
    np.testing.assert_allclose(share.sum(), 1.0, rtol=1e-6)
    planted = base.copy()
    planted[..., 2:5] += 0.5  # group b becomes unpredictable
    share_b, r_without = shares(planted)
    np.testing.assert_allclose(share_b.sum(), 1.0, rtol=1e-6)
    assert share_b[1] > 0.95 and share_b[1] > share[1] + 0.4  # from about its 3 of 6 dimensions
    # The reward without b is the reward of a and c alone; without a it still holds b's error.
    np.testing.assert_allclose(r_without[1], np.mean(np.tanh(10 * planted[..., [0, 1, 5]].mean(-1))), rtol=1e-5)
    np.testing.assert_allclose(r_without[0], np.mean(np.tanh(10 * planted[..., 2:].mean(-1))), rtol=1e-5)
    assert r_without[1] < 0.2 < r_without[0]
    # With b already left out of the reward, removing b again changes nothing.
    w = jnp.asarray([1, 1, 0, 0, 0, 1], jnp.float32)
    _, r_w = shares(planted, w)
    np.testing.assert_allclose(r_w[1], np.mean(S.curiosity_reward(jnp.asarray(planted), 10.0, True, w)), rtol=1e-6)


def test_running_error_mean_is_exact_then_exponential():
    rng = np.random.default_rng(0)
    batches = rng.uniform(0, 1, (5, 4, 3, 2)).astype(np.float32)  # 5 batches of [B, T, D]
    m = jnp.zeros(2)
    for i, b in enumerate(batches[:3]):
        m = S.update_err_mean(m, jnp.asarray(b), i, 0.25)  # 1/rate = 4: an exact mean so far
    np.testing.assert_allclose(m, batches[:3].reshape(-1, 2).mean(0), rtol=1e-6)
    m4 = S.update_err_mean(m, jnp.asarray(batches[3]), 3, 0.25)
    m5 = S.update_err_mean(m4, jnp.asarray(batches[4]), 4, 0.25)  # now exponential at rate 0.25
    np.testing.assert_allclose(m5, m4 + 0.25 * (batches[4].reshape(-1, 2).mean(0) - m4), rtol=1e-6)


def test_normalized_reward_caps_a_noisy_dimension_and_lifts_a_quiet_one():
    """--normalize-reward-dims: a dimension the model never predicts (touch) cannot hold the
    reward, a usually well-predicted one (a resting cube's height) pays when it is suddenly wrong,
    and the reward's level on typical data stays that of the paper's labels."""
    rng = np.random.default_rng(0)
    D = 8
    typical = rng.uniform(0, 0.2, (256, D)).astype(np.float32)
    typical[:, 0] *= 0.01  # dimension 0: usually predicted ~100x better
    typical[:, 7] += rng.uniform(0.5, 1.5, 256)  # dimension 7: noise that never goes away
    w = jnp.ones(D)
    err_mean = jnp.asarray(typical.mean(0))
    scale = np.asarray(S.reward_dim_scale(err_mean, w, 0.1))
    plain_share = typical[:, 7].sum() / typical.sum()
    norm_share = (typical * scale)[:, 7].sum() / (typical * scale).sum()
    assert plain_share > 0.5 and norm_share < 1.5 / D, (plain_share, norm_share)
    # The same surprise (0.05) in dimension 0 pays more than in dimension 1, and 1/floor at most.
    surprise = np.zeros((2, D), np.float32)
    surprise[0, 0] = surprise[1, 1] = 0.05
    r = np.asarray(S.curiosity_reward(jnp.asarray(surprise * scale), 10.0, True, w))
    r_plain = np.asarray(S.curiosity_reward(jnp.asarray(surprise), 10.0, True, w))
    assert r[0] > 2 * r[1] and r_plain[0] == r_plain[1]
    np.testing.assert_allclose(scale[0], 10.0, rtol=1e-6)  # floored: 0.1 of the mean over dimensions
    # Typical data: sum_d m_d * scale_d <= D * m_bar (the floor only lowers it).
    m_bar = float(np.mean(typical.mean(0)))
    assert np.sum(typical.mean(0) * scale) <= D * m_bar * (1 + 1e-5)
    assert np.sum(typical.mean(0) * scale) > 0.5 * D * m_bar
    # Excluded dimensions are left out of m_bar.
    w7 = jnp.asarray([1.0] * 7 + [0.0])
    s7 = np.asarray(S.reward_dim_scale(err_mean, w7, 0.1))
    np.testing.assert_allclose(s7[1], typical[:, :7].mean() / typical[:, 1].mean(), rtol=1e-5)


def _stddev_after_updates(args, steps, obs_dim=8, act_dim=4):
    """Mean policy stddev after `steps` MPO updates (policy, duals, targets) against a fixed critic
    Q(s, a) = -100 |a - 0.3|^2 that prefers one precise action."""
    key = jax.random.PRNGKey(0)
    policy = S.Policy(act_dim, init_scale=args.policy_init_scale, min_scale=args.policy_min_scale)
    obs = jax.random.uniform(key, (64, obs_dim), minval=-1, maxval=1)
    params = policy.init(key, obs[0])
    duals = S.init_duals(args, act_dim)
    clip = optax.clip_by_global_norm(args.grad_norm_clip)
    policy_tx, dual_tx = optax.chain(clip, optax.adam(args.policy_lr)), optax.chain(clip, optax.adam(args.dual_lr))

    def loss(p, d, target, k):
        t_mean, t_std = policy.apply(target, obs)
        o_mean, o_std = policy.apply(p, obs)
        a = t_mean + t_std * jax.random.normal(k, (args.num_action_samples,) + t_mean.shape)
        q = -100.0 * jnp.sum(jnp.square(a - 0.3), -1)
        return S.mpo_loss(d, o_mean, o_std, t_mean, t_std, a, q, args)[0]

    @jax.jit
    def update(carry, k):
        p, d, target, p_opt, d_opt, i = carry
        g_p, g_d = jax.grad(loss, argnums=(0, 1))(p, d, target, k)
        up, p_opt = policy_tx.update(g_p, p_opt, p)
        ud, d_opt = dual_tx.update(g_d, d_opt, d)
        p, d = optax.apply_updates(p, up), S.clip_duals(optax.apply_updates(d, ud))
        target = optax.periodic_update(p, target, i + 1, args.target_update_period)
        return (p, d, target, p_opt, d_opt, i + 1), None

    carry = (params, duals, params, policy_tx.init(params), dual_tx.init(duals), jnp.zeros((), jnp.int32))
    carry, _ = jax.lax.scan(update, carry, jax.random.split(key, steps))
    return float(jnp.mean(policy.apply(carry[0], obs)[1]))


def test_the_policy_stddev_adapts_within_a_few_hundred_updates():
    """acme's stddev dual starts at softplus(1000) and moves ~dual_lr per step, so its KL bound
    holds the stddev for ~1e5 steps; the defaults let it fall when the critic asks for precision."""
    default, acme = S.Args(), S.Args(epsilon_stddev=1e-6, init_log_alpha_stddev=1000.0)
    init = default.policy_init_scale
    assert _stddev_after_updates(default, 300) < 0.95 * init  # measured 0.648 from 0.70
    assert _stddev_after_updates(acme, 300) > 0.99 * init  # measured 0.699


# ---------------------------------------------------------------------------------------------
# Replays
# ---------------------------------------------------------------------------------------------
def _items(ids):
    return {"x": jnp.asarray(ids, jnp.float32)[:, None]}  # one item = a length-1 "trajectory"


def test_random_replacement_keeps_size_and_new_items():
    rep = S.replay_init(10, {"x": jnp.zeros((1,))})
    rep = S.replay_insert_random(rep, _items(range(6)), jax.random.PRNGKey(0))
    rep = rep._replace(count=rep.count.at[:6].set(5))
    rep = S.replay_insert_random(rep, _items(range(100, 106)), jax.random.PRNGKey(1))
    held = np.asarray(rep.data["x"][:, 0])
    assert int(rep.size) == 10
    assert sorted(held[6:]) == [100, 101, 102, 103]  # free slots filled first
    assert set(range(100, 106)) <= set(held.tolist()) and len(set(held.tolist())) == 10  # 2 old ones replaced
    np.testing.assert_array_equal(np.asarray(rep.count)[held >= 100], 0)  # new items start unsampled
    np.testing.assert_array_equal(np.asarray(rep.count)[held < 100], 5)
    for k in range(5):  # full: the size stays, every insert lands
        rep = S.replay_insert_random(rep, _items(range(200 + 10 * k, 204 + 10 * k)), jax.random.PRNGKey(2 + k))
        assert int(rep.size) == 10 and set(range(200 + 10 * k, 204 + 10 * k)) <= set(
            np.asarray(rep.data["x"][:, 0]).tolist()
        )


def test_fifo_evicts_the_oldest():
    rep = S.replay_init(10, {"x": jnp.zeros((1,))})
    for start in (0, 4, 8):
        rep = S.replay_insert_fifo(rep, _items(range(start, start + 4)))
    held = np.asarray(rep.data["x"][:, 0])
    assert int(rep.size) == 10 and sorted(held.tolist()) == list(range(2, 12))  # 0 and 1 evicted


def test_sampling_respects_caps_and_starvation():
    cap, batch, max_samples = 16, 4, 3
    rep = S.replay_init(cap, {"x": jnp.zeros((1,))})
    rep = S.replay_insert_fifo(rep, _items(range(12)))  # 4 slots stay empty
    take = jax.jit(lambda r, k: S.replay_sample(r, k, batch, max_samples))
    key, draws = jax.random.PRNGKey(0), 0
    while True:
        key, k = jax.random.split(key)
        idx, ok = take(rep, k)
        if not ok:
            break
        idx = np.asarray(idx)
        assert len(set(idx.tolist())) == batch and np.all(idx < 12)  # distinct, only held items
        assert np.all(np.asarray(rep.count)[idx] < max_samples)  # never an item at its cap
        rep, _ = S.replay_take(rep, idx)
        draws += 1
    counts = np.asarray(rep.count)
    assert counts.max() <= max_samples and np.all(counts[12:] == 0)
    assert np.sum(counts[:12] < max_samples) < batch  # stops only when fewer than B are eligible
    assert draws * batch == counts.sum() >= 12 * max_samples - batch


# ---------------------------------------------------------------------------------------------
# Learner on the tiny env (compiled once for the module)
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    args = tiny_args(tmp_path_factory.mktemp("tiny"))
    env, learner = S.get_learner(args)
    return args, env, learner


def test_learner_waits_when_starved_and_labels_with_the_current_model(tiny):
    args, env, learner = tiny
    ts = jax.device_put(learner.init(jax.random.PRNGKey(0)), jax.devices()[0])  # as train() does
    # staggered time limits: each actor's first episode starts at a random multiple of T = 10
    # steps into the 20, so time limits fall only at trajectory ends
    first = np.asarray(ts.env_state.info["steps"])
    assert np.all((0 <= first) & (first < args.episode_length) & (first % args.traj_len == 0)), first
    assert len(set(first.tolist())) > 1, first
    run = learner.iteration.lower(ts).compile()
    ts, m1 = run(ts)  # 4 trajectories < batch 8: collect only
    assert float(m1["perf/model_updates"]) == 0 and float(m1["perf/policy_updates"]) == 0
    assert int(ts.model_replay.size) == 4 and int(ts.policy_replay.size) == 0 and int(ts.model_steps) == 0
    ts, m2 = run(ts)  # 8 eligible: K = 4 * 4 / 8 = 2 model steps, then 2 policy steps
    assert float(m2["perf/model_updates"]) == 2 and float(m2["perf/policy_updates"]) == 2
    assert int(ts.policy_replay.size) == 16 and int(ts.model_steps) == 2 and int(ts.policy_steps) == 2
    assert np.all(np.asarray(ts.model_replay.count)[:8] == 2)  # each of the 8 drawn twice
    t = ts.model_replay.data
    assert np.all(np.asarray(t["terminal"] * t["truncation"]) == 0)  # a step ends one way
    assert float(jnp.sum(t["truncation"])) > 0 or float(jnp.sum(t["terminal"])) > 0
    for k in ("losses/model_loss", "losses/critic_loss", "mpo/temperature", "curiosity/reward_mean"):
        assert np.isfinite(float(m2[k]))
    shares = [float(m2[f"curiosity_share/{g}"]) for g in env.obs_slices]  # per-group diagnostics
    assert abs(sum(shares) - 1.0) < 1e-4 and min(shares) >= 0.0, shares
    assert all(0.0 <= float(m2[f"curiosity_without/{g}"]) <= 1.0 for g in env.obs_slices)

    # One model step labels with the model BEFORE its update and pushes the batch into D_pi.
    step = jax.jit(learner.model_step)
    before = ts.model_params
    ts2, (ok, _) = step(ts, jax.random.PRNGKey(5))
    assert bool(ok)
    ptr = int(ts.policy_replay.ptr)
    new = {k: v[ptr : ptr + args.batch_size] for k, v in ts2.policy_replay.data.items()}
    low, high = env.observation_bounds
    sq = S.world_model_errors(
        before,
        S.WorldModel(env.observation_size),
        S.normalize_obs(new["obs"], low, high),
        new["action"],
        S.normalize_obs(new["next_obs"], low, high),
        True,
    )
    np.testing.assert_allclose(new["reward"], np.tanh(10.0 * np.asarray(sq).mean(-1)), rtol=1e-5, atol=1e-6)
    assert not np.allclose(jax.tree.leaves(ts2.model_params)[0], jax.tree.leaves(before)[0])
    # The running error mean: two model steps so far, so this batch enters the exact mean with 1/3.
    sq_batch = np.asarray(sq).reshape(-1, env.observation_size).mean(0)
    np.testing.assert_allclose(ts2.err_mean, ts.err_mean + (sq_batch - ts.err_mean) / 3, rtol=1e-5, atol=1e-8)
    # --normalize-reward-dims labels the same batch with each dimension weighed by reward_dim_scale.
    norm_learner = S.make_learner(dataclasses.replace(args, normalize_reward_dims=True), env)
    ts3, _ = jax.jit(norm_learner.model_step)(ts, jax.random.PRNGKey(5))
    labels = ts3.policy_replay.data["reward"][ptr : ptr + args.batch_size]
    scale = S.reward_dim_scale(ts2.err_mean, jnp.ones(env.observation_size), args.reward_norm_floor)
    np.testing.assert_allclose(labels, np.tanh(10.0 * np.asarray(sq * scale).mean(-1)), rtol=1e-5, atol=1e-6)
    assert not np.allclose(labels, new["reward"])

    # The target networks are a hard copy of the online ones at every target_update_period-th
    # policy step, and stay frozen in between. One iteration takes 2 policy steps; it reuses the
    # compiled `run` (which donates its input, hence the copies).
    period = args.target_update_period
    for start in (period - 3, period - 2):
        before = jax.tree.map(jnp.copy, ts._replace(policy_steps=jnp.asarray(start, ts.policy_steps.dtype)))
        after, m = run(jax.tree.map(jnp.copy, before))
        assert float(m["perf/policy_updates"]) == 2 and int(after.policy_steps) == start + 2
        for online, target, old_target in (
            (after.policy_params, after.target_policy_params, before.target_policy_params),
            (after.critic_params, after.target_critic_params, before.target_critic_params),
        ):
            expected = online if start + 2 == period else old_target
            jax.tree.map(np.testing.assert_array_equal, target, expected)
            assert not np.array_equal(jax.tree.leaves(online)[0], jax.tree.leaves(old_target)[0])


def _final_state(run_dir, learner):
    return common.restore_checkpoint(run_dir, learner.init(jax.random.PRNGKey(0)), "selmo_mjx.py")


@pytest.fixture(scope="module")
def runs(tiny, tmp_path_factory):
    """(full, part, printed): 4 iterations uninterrupted, 2 then resumed to 4 (the tests below
    read them), and what the full run printed to the terminal."""
    tmp_path = tmp_path_factory.mktemp("runs")
    # The full run also evaluates every 2nd snapshot during training (one compiled evaluator).
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        full = S.train(tiny_args(tmp_path, exp_name="full", max_iterations=4, eval_every_snapshots=2))
    # The part checkpoints by wall time only (every iteration here): 1, then 2 at its end.
    part = S.train(
        tiny_args(tmp_path, exp_name="part", max_iterations=2, checkpoint_every=0, checkpoint_every_s=1e-9),
        progress=False,
    )
    assert sorted(os.listdir(os.path.join(part, "checkpoints"))) == ["1", "2"]
    S.train(S.parse_args(["--resume", part, "--max-iterations", "4"]), progress=False)
    return full, part, out.getvalue() + err.getvalue()


def test_smoke_run_resume_equivalence_and_bad_checkpoint(tiny, runs):
    args, env, learner = tiny
    full, part, _ = runs

    # Smoke: checkpoint, TensorBoard scalars, a bank whose snapshots run under vmap.
    tags = set(read_scalars(full))
    for tag in (
        "losses/model_loss",
        "losses/critic_loss",
        "curiosity/reward_mean",
        "mpo/temperature",
        "charts/episodes",
        "charts/episode_length",
        "perf/env_steps_per_s",
        "perf/model_updates_per_s",
        "perf/policy_updates_per_s",
        "task/walk_forward_return",
        "task/walk_backward_return",
        "timeline/walk_forward_return",
    ):
        assert tag in tags, tag
    bank = common.load_bank(os.path.join(full, "bank"), expected_env="op3")
    assert len(bank) >= 2 and bank.episodes[0] == 0 and np.all(np.diff(bank.episodes) > 0)
    obs = jnp.zeros((3, env.observation_size))
    acts = jax.vmap(S.policy_mean, in_axes=(0, None, None))(bank.params, obs, bank.obs_bounds)
    assert acts.shape == (len(bank), 3, env.action_size) and np.all(np.abs(np.asarray(acts)) <= 1)

    # Resume: 2 + resume 2 == 4 uninterrupted (all params, optimiser states, replays, env, RNG).
    ts_full, meta_full = _final_state(full, learner)
    ts_part, meta_part = _final_state(part, learner)
    assert meta_full["iteration"] == meta_part["iteration"] == 4
    assert meta_full["episodes"] == meta_part["episodes"] and meta_full["bank_count"] == meta_part["bank_count"]
    for a, b in zip(jax.tree.leaves(ts_full), jax.tree.leaves(ts_part)):
        np.testing.assert_allclose(np.asarray(a, np.float64), np.asarray(b, np.float64), rtol=1e-6, atol=1e-6)
    bank_part = common.load_bank(os.path.join(part, "bank"))
    np.testing.assert_array_equal(bank_part.episodes, bank.episodes)
    for a, b in zip(jax.tree.leaves(bank_part.params), jax.tree.leaves(bank.params)):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6)

    # --evaluate: every snapshot on every task into timeline.csv/png.
    S.main(["--evaluate", full, "--eval-rollouts", "2", "--eval-snapshot-chunk", "1"])
    episodes, results = common.read_timeline_csv(os.path.join(full, common.TIMELINE_CSV))
    np.testing.assert_array_equal(episodes, bank.episodes)
    second = jax.tree.map(lambda x: x[1:2], bank.params)  # snapshot 1 alone, same protocol
    policy_fn = common.mean_policy_fn(S.policy_mean, bank.obs_bounds)
    alone = common.evaluate_policies(env, policy_fn, second, jax.random.PRNGKey(args.seed), 2, snapshot_chunk=1)
    for t in env.task_names:
        assert results[f"{t}_mean"].shape == (len(bank),)
        np.testing.assert_allclose(results[f"{t}_mean"][1], alone[f"{t}_mean"][0], rtol=1e-5, atol=1e-6)
    assert np.all((results["length_mean"] >= 1) & (results["length_mean"] <= args.episode_length))
    assert os.path.getsize(os.path.join(full, common.TIMELINE_PNG)) > 0
    behaviour = common.read_behaviour_csv(os.path.join(full, common.BEHAVIOUR_CSV))  # from the same rollouts
    np.testing.assert_array_equal(behaviour.episodes, bank.episodes)
    assert (
        behaviour.descriptors.shape == (len(bank), 60)
        and os.path.getsize(os.path.join(full, common.BEHAVIOUR_MAP_PNG)) > 0
    )

    # A damaged checkpoint is refused with one clear line (and through the CLI as SystemExit).
    data_files = sorted(
        glob.glob(os.path.join(part, "checkpoints", "4", "state", "**", "d", "*"), recursive=True), key=os.path.getsize
    )
    with open(data_files[-1], "r+b") as f:
        f.truncate(os.path.getsize(data_files[-1]) // 2)
    with pytest.raises(common.CheckpointError, match="is damaged"):
        _final_state(part, learner)
    with pytest.raises(SystemExit, match="damaged"):
        S.main(["--resume", part])


def test_seed_one_of_two_learns_as_it_alone_and_each_seed_resumes_alone(tiny, runs, tmp_path):
    """--num-seeds 2: one run directory and bank per seed, each a one-seed config. Seed 1 of the
    pair collects and learns what seed 1 alone does (`runs`' full run; to rounding, see
    assert_same_seed), seed 2 something else; a pair stopped at iteration 2 and resumed seed by
    seed ends where seed 1 alone does."""
    args, env, learner = tiny
    full, _, _ = runs
    pair = S.train(tiny_args(tmp_path, exp_name="pair", num_seeds=2, max_iterations=4), progress=False)
    second = pair.replace("__pair__1__", "__pair__2__")
    assert S.parse_args(["--resume", second]).seed == 2 and S.parse_args(["--resume", pair]).num_seeds == 1
    # The learner's floats, the labels the model gives, and MJX's solver quantities (accelerations,
    # constraint forces: they amplify rounding in the actions to ~1e-3 relative) may differ; the
    # observations, positions and velocities stay close.
    learner_floats = ("_params", "_opt", ".duals", "err_mean", "policy_replay", "pipeline_state")
    (a, host_a), (c, host_c), (d, host_d) = (_final_state(r, learner) for r in (full, pair, second))
    drop = lambda h: {k: v for k, v in h.items() if k != "wall_time"}  # noqa: E731
    assert drop(host_c) == drop(host_a) and host_c["iteration"] == 4
    assert_same_seed(a, c, skip_floats_under=learner_floats, rtol=1e-3)
    for field in ("qpos", "qvel"):
        np.testing.assert_allclose(
            getattr(c.env_state.pipeline_state, field),
            getattr(a.env_state.pipeline_state, field),
            rtol=1e-3,
            atol=1e-5,
            err_msg=field,
        )
    assert not np.allclose(np.asarray(d.model_replay.data["action"]), np.asarray(c.model_replay.data["action"]))
    bank_a, bank_c = (common.load_bank(os.path.join(r, "bank")) for r in (full, pair))
    np.testing.assert_array_equal(bank_c.episodes, bank_a.episodes)
    assert len(common.load_bank(os.path.join(second, "bank"))) == host_d["bank_count"]

    half = S.train(tiny_args(tmp_path, exp_name="half", num_seeds=2, max_iterations=2), progress=False)
    for run_dir in (half, half.replace("__half__1__", "__half__2__")):
        S.train(S.parse_args(["--resume", run_dir, "--max-iterations", "4"]), progress=False)
    b, host_b = _final_state(half, learner)
    assert drop(host_b) == drop(host_a)
    assert_same_seed(a, b, skip_floats_under=learner_floats, rtol=1e-3)


def test_evaluate_films_a_snapshot(tiny, runs, offscreen_gl):
    import imageio.v3 as iio

    args, _, _ = tiny
    full, _, _ = runs
    S.main(
        [
            "--evaluate",
            full,
            "--eval-rollouts",
            "2",
            "--eval-snapshot-chunk",
            "1",
            "--capture-video",
            "--video-at-episodes",
            "0",
        ]
    )
    frames = iio.imread(os.path.join(full, "videos", "snapshot_0000_episode_0.mp4"))
    assert frames.ndim == 4 and 2 <= frames.shape[0] <= args.episode_length + 1


def test_a_cpu_run_says_what_to_expect_at_once(runs):
    _, _, printed = runs
    if jax.default_backend() == "cpu":
        assert "CPU (" in printed and "an iteration of this size takes about" in printed
        assert "For a quick look on a CPU: python selmo_mjx.py --env op3 --num-envs 64 --total-episodes 2000" in printed
    assert "iteration 1 running" in printed  # the bar says so before the first iteration reports
    # The default size is the measured one: 15 min 40 s per iteration on 2 cores.
    line = S.cpu_expectation(S.Args(), 200)
    assert "about 15 min 40 s on 2 cores" in line and "up to 391 iterations" in line and len(line.splitlines()) == 2
    assert "hung on 2 cores" in S.cpu_expectation(S.Args(env="jaco"), 400)
    assert "hung" not in S.cpu_expectation(S.Args(env="jaco", num_envs=64), 400)  # 64 envs ran
    # The quick looks' estimates lie within 1.5x of what they took (BENCHMARKS.md, On a CPU).
    for env, measured_s in [("op3", 25.3), ("jaco", 14.0)]:
        quick = S.Args(env=env, **common.quick_look(env))
        assert measured_s / 1.5 < S.cpu_iteration_s(quick) < measured_s * 1.5


def test_resume_checks_the_bank_and_removes_what_a_kill_left(runs, tmp_path):
    full, _, _ = runs
    run = str(tmp_path / "run")
    shutil.copytree(full, run)
    bank = os.path.join(run, "bank")
    files = [c["file"] for c in json.load(open(os.path.join(bank, "manifest.json")))["chunks"]]
    assert len(files) >= 3
    # A kill leaves a chunk written just before it that never reached the manifest, and temporaries.
    leftovers = ["chunk_999999_1_1.msgpack", ".chunk_999999_1_1.msgpack.x1.tmp.msgpack", ".manifest.json.x2.tmp.json"]
    for name in leftovers:
        with open(os.path.join(bank, name), "wb") as f:
            f.write(b"partial")
    with open(os.path.join(bank, "notes.txt"), "w") as f:
        f.write("not the bank's: kept")
    common.bank_truncate(bank, len(files) - 1)  # as a resume from a checkpoint before the last snapshot does
    assert sorted(os.listdir(bank)) == sorted(files[:-1] + ["manifest.json", "notes.txt"])
    assert len(common.load_bank(bank)) == len(files) - 1

    # A damaged chunk that the resume keeps: one line, before any training, nothing changed.
    run = str(tmp_path / "damaged")
    shutil.copytree(full, run)
    bank = os.path.join(run, "bank")
    chunk = os.path.join(bank, files[1])
    os.truncate(chunk, os.path.getsize(chunk) - 10)
    before = {p: os.path.getmtime(p) for p in glob.glob(os.path.join(run, "**"), recursive=True)}
    with pytest.raises(SystemExit, match=r"snapshot bank .* is damaged \(chunk .* fails its checksum\)") as e:
        S.main(["--resume", run, "--max-iterations", "6"])
    assert "\n" not in str(e.value)
    assert {p: os.path.getmtime(p) for p in glob.glob(os.path.join(run, "**"), recursive=True)} == before


def test_resume_of_a_run_without_a_checkpoint_says_what_happened(runs, tmp_path):
    full, _, _ = runs
    run = tmp_path / "stopped_early"
    run.mkdir()
    shutil.copy(os.path.join(full, "config.json"), run)  # what a run killed before its first checkpoint has
    for stage in ("no folder", "an unfinished save"):
        with pytest.raises(
            SystemExit,
            match="holds no complete checkpoint: the run stopped before it wrote its first "
            "one .* run the selmo_mjx.py command again without --resume",
        ):
            S.main(["--resume", str(run)])
        (run / "checkpoints" / "2.orbax-checkpoint-tmp-1").mkdir(parents=True, exist_ok=True)


def test_damaged_checkpoint_is_one_line_and_nothing_else(runs, tmp_path):
    """Through the command line, as a user sees it: orbax's failed reads used to add thousands of
    lines of asyncio and TensorStore tracebacks after the error."""
    full, _, _ = runs
    run = str(tmp_path / "run")
    shutil.copytree(full, run)
    data = max(
        glob.glob(os.path.join(run, "checkpoints", "4", "state", "**", "d", "*"), recursive=True), key=os.path.getsize
    )
    os.truncate(data, 0)
    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    r = subprocess.run(
        [sys.executable, os.path.join(repo, "selmo_mjx.py"), "--resume", run],
        cwd=repo,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert r.returncode == 1 and r.stdout == "", (r.stdout, r.stderr[-3000:])
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(
        f"selmo_mjx.py: error: checkpoint {run}/checkpoints/4 is damaged ("
    ), r.stderr[-3000:]


def test_a_signal_during_the_compile_stops_before_the_initial_policy_is_saved(
    tiny, runs, tmp_path, monkeypatch, capsys
):
    """SIGINT while the iteration compiles (minutes on a CPU): the run stops once the compile ends,
    without evaluating or saving the initial policy, with checkpoint 0; resumed, it saves that policy
    and ends bit-exactly where the run without a stop ends."""
    _, _, learner = tiny
    full, _, _ = runs
    compiled = common.run.Run.compiled

    def compiled_then_signal(self, *a, **kw):
        fn = compiled(self, *a, **kw)
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.5)  # for the thread that watches for signals
        return fn

    monkeypatch.setattr(common.run.Run, "compiled", compiled_then_signal)
    with pytest.raises(SystemExit) as e:
        S.main(tiny_argv(tmp_path, exp_name="early", max_iterations=4))
    monkeypatch.undo()
    assert e.value.code == 130
    (run,) = glob.glob(os.path.join(tmp_path, "op3__early__1__*"))
    err = [line.split("\r")[-1] for line in capsys.readouterr().err.splitlines()]
    assert [line for line in err if line.startswith("SIGINT")] == [
        "SIGINT: the run stops once the compile or evaluation in flight ends (about a minute on a GPU, minutes on "
        "a CPU) and writes a checkpoint; Ctrl-C again exits now, without one"
    ]
    assert err[-1] == (
        f"selmo_mjx.py: stopped by SIGINT at iteration 0, with its checkpoint; continue with: "
        f"python selmo_mjx.py --resume {run}"
    )
    assert os.listdir(os.path.join(run, "checkpoints")) == ["0"]
    assert json.load(open(os.path.join(run, "bank", "manifest.json")))["chunks"] == []
    S.train(S.parse_args(["--resume", run]), progress=False)
    (ts_full, meta_full), (ts, meta) = _final_state(full, learner), _final_state(run, learner)
    assert meta["iteration"] == 4 and meta["episodes"] == meta_full["episodes"]
    for a, b in zip(jax.tree.leaves(ts_full), jax.tree.leaves(ts)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(
        common.load_bank(os.path.join(run, "bank")).episodes, common.load_bank(os.path.join(full, "bank")).episodes
    )


def test_flags_a_new_run_does_not_read_are_named(tmp_path, capsys):
    why = "--no-evaluate-at-end skips the end-of-run evaluation"
    assert S.ignored(S.Args(evaluate_at_end=False, capture_video=True, video_best_on=("walk_forward",))) == [
        f"--capture-video is ignored: {why}",
        f"--video-best-on walk_forward is ignored: {why}",
    ]
    assert S.ignored(S.Args(video_at_episodes=(0, 100))) == [
        "--video-at-episodes 0 100 is ignored: they choose what --capture-video films"
    ]
    assert S.ignored(S.Args(capture_video=True, video_at_episodes=(0, 100))) == []
    with pytest.raises(SystemExit, match="no snapshot bank"):  # --evaluate names training flags too, defaults given
        S.main(["--evaluate", str(tmp_path / "none"), "--num-envs", "1024", "--eval-rollouts", "2"])
    assert capsys.readouterr().err.splitlines()[0] == (
        "selmo_mjx.py: --num-envs 1024 is ignored: --evaluate evaluates the bank with the run's own config"
    )


def test_a_signal_stops_with_a_checkpoint_and_a_kill_after_one_leaves_no_hole(
    tiny, runs, tmp_path, monkeypatch, capsys
):
    """SIGTERM in iteration 3 (a cluster's preemption): the run finishes that iteration, writes its
    checkpoint, prints one line and exits with 143; resumed, it ends bit-exactly where the run
    without a stop ends. A copy of the run directory taken right after the checkpoint of iteration
    2 is what a kill -9 there leaves: resumed, its curves have no hole and no step twice."""
    _, _, learner = tiny
    full, _, _ = runs
    killed = str(tmp_path / "killed")
    signal_in_iteration_3(monkeypatch, signal.SIGTERM, killed)
    with pytest.raises(SystemExit) as e:
        S.main(tiny_argv(tmp_path, exp_name="signalled", max_iterations=4))
    monkeypatch.undo()
    assert e.value.code == 143
    (run,) = glob.glob(os.path.join(tmp_path, "op3__signalled__1__*"))
    err = [line.split("\r")[-1] for line in capsys.readouterr().err.splitlines()]  # what the progress bar left
    notices = [line for line in err if line.startswith("SIGTERM")]
    assert len(notices) == 1 and notices[0].startswith(
        "SIGTERM: the run stops after the iteration in flight (one takes "
    )
    assert notices[0].endswith(" here) and writes a checkpoint; Ctrl-C again exits now, without one"), notices
    assert err[-1] == (
        f"selmo_mjx.py: stopped by SIGTERM at iteration 3, with its checkpoint; continue with: "
        f"python selmo_mjx.py --resume {run}"
    )
    assert sorted(os.listdir(os.path.join(run, "checkpoints"))) == ["2", "3"]

    ts_full, meta_full = _final_state(full, learner)
    steps_full = {t: v["steps"] for t, v in read_scalars(full).items()}
    every_iteration = [t for t, steps in steps_full.items() if steps == [1, 2, 3, 4]]
    assert "charts/episodes" in every_iteration and "losses/model_loss" in every_iteration
    for d in (run, killed):
        S.train(S.parse_args(["--resume", d]), progress=False)  # --max-iterations 4 from its config
        ts, meta = _final_state(d, learner)
        assert meta["iteration"] == 4 and meta["episodes"] == meta_full["episodes"]
        for a, b in zip(jax.tree.leaves(ts_full), jax.tree.leaves(ts)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        np.testing.assert_array_equal(
            common.load_bank(os.path.join(d, "bank")).episodes, common.load_bank(os.path.join(full, "bank")).episodes
        )
        curves = read_scalars(d)
        assert {t: curves[t]["steps"] for t in every_iteration} == {t: [1, 2, 3, 4] for t in every_iteration}, d
    # --max-iterations 4, given to neither resume, held: a resume at it has nothing to do
    S.train(S.parse_args(["--resume", run]), progress=False)
    assert (
        sorted(os.listdir(os.path.join(run, "checkpoints"))) == ["3", "4"]
        and _final_state(run, learner)[1]["iteration"] == 4
    )


def test_resume_keeps_the_flags_not_given_and_takes_those_given(runs, capsys):
    """`part` started with --max-iterations 2 and was resumed with --max-iterations 4."""
    _, part, _ = runs
    args = S.parse_args(["--resume", part])
    assert (args.max_iterations, args.total_episodes, args.checkpoint_every, args.evaluate_at_end) == (
        4,
        100_000,
        0,
        False,
    )
    args = S.parse_args(["--resume", part, "--max-iterations", "0", "--evaluate-at-end", "--total-episodes", "600"])
    assert (args.max_iterations, args.evaluate_at_end, args.total_episodes) == (0, True, 600)  # defaults, given
    assert capsys.readouterr().err == ""
    args = S.parse_args(["--resume", part, "--num-envs", "8", "--no-stagger-episodes"])
    assert args.num_envs == 4 and args.stagger_episodes and args.resume == part
    assert capsys.readouterr().err.splitlines() == [
        f"selmo_mjx.py: --num-envs 8 is ignored: {part} continues with its own --num-envs 4 (--resume in --help lists "
        "the flags a resume may change)",
        f"selmo_mjx.py: --no-stagger-episodes is ignored: {part} continues with its own --stagger-episodes (--resume in "
        "--help lists the flags a resume may change)",
    ]
    line = S.cpu_expectation(S.Args(max_iterations=3), 200)
    assert "this run needs up to 3 iterations" in line, line
    assert "needs up to 1 iterations" in S.cpu_expectation(S.Args(max_iterations=3), 200, iterations_done=2)


def test_a_full_disk_is_one_line_and_keeps_what_was_written(tiny, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(shutil, "disk_usage", lambda path: types.SimpleNamespace(total=100, used=100, free=0))
    with pytest.raises(SystemExit) as e:
        S.main(tiny_argv(tmp_path, max_iterations=1))
    (run,) = glob.glob(os.path.join(tmp_path, "op3__selmo__1__*"))
    msg = str(e.value)
    assert msg.startswith("selmo_mjx.py: error: No space left on device for a checkpoint of ") and "\n" not in msg, msg
    assert msg.endswith(
        f"({run}/checkpoints/1): free space on that disk; a run with a checkpoint continues from its last "
        "one with --resume RUN (the checkpoints written so far are intact)"
    ), msg
    assert (
        not os.path.exists(os.path.join(run, "checkpoints")) and len(common.load_bank(os.path.join(run, "bank"))) == 1
    )
    assert "Traceback" not in capsys.readouterr().err


def test_resume_checks_answer_before_anything_is_built(runs, tmp_path, monkeypatch):
    full, _, _ = runs
    monkeypatch.setattr(S, "get_learner", lambda args: pytest.fail("built before the resume checks"))
    run = tmp_path / "no_checkpoint"
    run.mkdir()
    shutil.copy(os.path.join(full, "config.json"), run)
    with pytest.raises(SystemExit, match="holds no complete checkpoint"):
        S.main(["--resume", str(run)])
    stamp = f'"written_by": "selmo_mjx.py", "config_version": {common.CONFIG_VERSION}'
    rhpo = "{" + stamp.replace("selmo", "rhpo") + ', "phase": "mid"}'  # another script's config
    for name, text, match in [
        ("list", "[]", r"config.json is damaged \(a JSON list, not the run's flags\)"),
        ("cut", '{"env": "op3", "num_en', r"config.json is damaged \(JSONDecodeError: "),
        (
            "type",
            f'{{{stamp}, "num_envs": "four"}}',
            r"config.json is damaged: num_envs is 'four', "
            r"not of type int",
        ),
        (
            "old",
            '{"env": "op3", "num_envs": 4}',
            r"config.json was written by an older version of "
            r"selmo-mjx, which this one does not continue: "
            r"start a new run",
        ),
        ("rhpo", rhpo, r"config.json was written by rhpo_mjx.py, not selmo_mjx.py"),
    ]:
        run = tmp_path / name
        run.mkdir()
        (run / "config.json").write_text(text)
        with pytest.raises(SystemExit, match=f"^selmo_mjx.py: error: {run}/{match}") as e:
            S.main(["--resume", str(run)])
        assert "\n" not in str(e.value) and os.listdir(run) == ["config.json"]
    # a bank that a kill damaged: its manifest gone, or shorter than the checkpoint's count
    for damage, match in [
        ("missing", r"\(manifest.json missing\)"),
        (
            "short",
            r"\(manifest.json lists 2 snapshots, "
            r"the checkpoint \d+\)",
        ),
    ]:
        run = str(tmp_path / damage)
        shutil.copytree(full, run)
        manifest = os.path.join(run, "bank", "manifest.json")
        if damage == "missing":
            os.remove(manifest)
        else:
            m = json.load(open(manifest))
            json.dump({**m, "chunks": m["chunks"][:2]}, open(manifest, "w"))
        with pytest.raises(SystemExit, match=f"snapshot bank {run}/bank is damaged {match}; restore"):
            S.main(["--resume", run])


# ---------------------------------------------------------------------------------------------
# Bank
# ---------------------------------------------------------------------------------------------
def _policy_params(seed, obs=5, act=2):
    return S.Policy(act).init(jax.random.PRNGKey(seed), jnp.zeros((obs,)))


def _stack(ps):
    return jax.tree.map(lambda *x: np.stack([np.asarray(a) for a in x]), *ps)


def test_bank_round_trip_refusals_and_export(tmp_path):
    path = str(tmp_path / "bank")
    bounds = (np.full(5, -2.0, np.float32), np.full(5, 2.0, np.float32))
    common.bank_create(path, "op3", bounds, {"seed": 1})
    snaps = [_policy_params(i) for i in range(7)]
    common.bank_append(path, _stack(snaps[:1]), [0], [0.0])
    common.bank_append(path, _stack(snaps[1:4]), [100, 200, 300], [1.0, 2.0, 3.0])
    assert common.bank_append(path, _stack(snaps[4:]), [400, 500, 600], [4.0, 5.0, 6.0]) == 7
    bank = common.load_bank(path, expected_env="op3")
    assert len(bank) == 7 and bank.env == "op3" and bank.config == {"seed": 1}
    np.testing.assert_array_equal(bank.episodes, [0, 100, 200, 300, 400, 500, 600])
    np.testing.assert_array_equal(bank.obs_low, bounds[0])
    for a, b in zip(jax.tree.leaves(bank.params), jax.tree.leaves(_stack(snaps))):
        np.testing.assert_array_equal(a, b)
    obs = jnp.ones((4, 5))
    acts = jax.vmap(S.policy_mean, in_axes=(0, None, None))(bank.params, obs, bank.obs_bounds)
    np.testing.assert_allclose(acts[3], S.policy_mean(snaps[3], obs, bounds), rtol=1e-5, atol=1e-7)

    with pytest.raises(common.BankError, match="holds 'op3' policies, not 'jaco'"):
        common.load_bank(path, expected_env="jaco")
    with pytest.raises(common.BankError, match="no snapshot bank"):
        common.load_bank(str(tmp_path / "nowhere"))
    with pytest.raises(common.BankError, match="already exists"):
        common.bank_create(path, "op3", bounds, {})

    # Exports: a stride, an episode range, chosen indices.
    ex = common.export_bank(path, str(tmp_path / "every3"), stride=3)
    np.testing.assert_array_equal(ex.episodes, [0, 300, 600])
    for a, b in zip(jax.tree.leaves(ex.params), jax.tree.leaves(bank.params)):
        np.testing.assert_array_equal(a, b[::3])
    np.testing.assert_array_equal(
        common.export_bank(path, str(tmp_path / "mid"), episode_range=(150, 450)).episodes, [200, 300, 400]
    )
    np.testing.assert_array_equal(common.export_bank(path, str(tmp_path / "pick"), indices=[6, 1]).episodes, [600, 100])
    assert common.load_bank(str(tmp_path / "pick")).meta["source_indices"] == [6, 1]
    with pytest.raises(common.BankError, match="empty"):
        common.export_bank(path, str(tmp_path / "none"), episode_range=(10_000, None))

    # Damage: a truncated chunk, then a truncated manifest.
    chunk = os.path.join(path, json.load(open(os.path.join(path, "manifest.json")))["chunks"][1]["file"])
    with open(chunk, "r+b") as f:
        f.truncate(os.path.getsize(chunk) - 10)
    with pytest.raises(common.BankError, match="damaged"):
        common.load_bank(path)
    mpath = os.path.join(path, "manifest.json")
    with open(mpath, "r+b") as f:
        f.truncate(os.path.getsize(mpath) // 2)
    with pytest.raises(common.BankError, match="damaged"):
        common.load_bank(path)


# ---------------------------------------------------------------------------------------------
# Bad input
# ---------------------------------------------------------------------------------------------
def test_seeds_side_by_side_are_refused_on_several_devices(monkeypatch):
    from common import parallel

    monkeypatch.setattr(parallel.jax, "device_count", lambda: 4)  # as on a host of 4 GPUs
    with pytest.raises(ValueError, match="^--num-seeds 2 runs its seeds on one device; pass --num-devices 1"):
        S.validate_args(S.Args(num_seeds=2, num_devices=2))
    S.validate_args(S.Args(num_seeds=2, num_devices=1))
    S.validate_args(S.Args(num_seeds=1, num_devices=2))


def test_bad_input_is_one_clear_line(tmp_path):
    with pytest.raises(ValueError, match="--num-envs must be positive"):
        S.validate_args(S.Args(num_envs=-4))
    with pytest.raises(ValueError, match="exceeds --model-replay-size"):
        S.validate_args(S.Args(num_envs=128, model_replay_size=64))
    with pytest.raises(ValueError, match="^--batch-size 128 exceeds --policy-replay-size 64: lower the one or raise"):
        S.validate_args(S.Args(batch_size=128, policy_replay_size=64))
    with pytest.raises(ValueError, match="--episode-length must be positive, got -1"):
        S.validate_args(S.Args(episode_length=-1))
    S.validate_args(S.Args(episode_length=None))  # unset: the env's own
    with pytest.raises(ValueError, match="--num-envs 6 is not divisible by --num-devices 4"):
        S.validate_args(S.Args(num_envs=6, num_devices=4))
    with pytest.raises(ValueError, match="--batch-size 6 is not divisible by --num-devices 4"):
        S.validate_args(S.Args(batch_size=6, num_devices=4))
    with pytest.raises(SystemExit, match=f"--num-devices 8 but only {jax.device_count()} device"):
        S.main(["--num-devices", "8", "--run-root", str(tmp_path)])
    with pytest.raises(SystemExit, match="--batch-size must be positive"):
        S.main(["--batch-size", "0", "--run-root", str(tmp_path)])
    with pytest.raises(SystemExit, match="unknown env 'op4'"):
        S.main(["--env", "op4", "--run-root", str(tmp_path)])
    with pytest.raises(SystemExit, match="--checkpoint-every-s must be >= 0"):
        S.main(["--checkpoint-every-s", "-1", "--run-root", str(tmp_path)])
    with pytest.raises(SystemExit, match="no config.json"):
        S.main(["--resume", str(tmp_path)])
    with pytest.raises(SystemExit, match="--env-config 'wide' is not KEY=VALUE"):
        S.main(["--env-config", "wide", "--run-root", str(tmp_path)])
    with pytest.raises(SystemExit, match=r"unknown override\(s\) \['bogus'\]"):
        S.main(["--env-config", "bogus=1", "--run-root", str(tmp_path)])
    with pytest.raises(SystemExit, match="--reward-exclude touch: not an observation group of op3; groups: joints_pos"):
        S.main(["--reward-exclude", "touch", "--run-root", str(tmp_path)])
    assert os.listdir(tmp_path) == []  # every refusal came before a run directory was made
    assert common.parse_env_config(["wide_observation_bounds=true", "sim_dt=0.005", "name=x"]) == dict(
        wide_observation_bounds=True, sim_dt=0.005, name="x"
    )
    assert S.learner_steps(S.Args()) == (512, 512)  # default ratio: 1024 envs * 32 / 64


def test_capture_video_without_the_mp4_writer_fails_before_training(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)  # as if not installed: import raises
    with pytest.raises(SystemExit, match="--capture-video needs the imageio-ffmpeg package"):
        S.main(["--capture-video", "--run-root", str(tmp_path)])
    assert os.listdir(tmp_path) == []  # refused before a run directory was made


def test_capture_video_without_offscreen_gl_fails_before_training(tmp_path, monkeypatch):
    monkeypatch.setattr(
        common.video, "offscreen_gl_problem", lambda backend=None: "offscreen rendering is unavailable: X"
    )
    with pytest.raises(SystemExit, match="--capture-video: offscreen rendering is unavailable"):
        S.main(["--capture-video", "--run-root", str(tmp_path)])
    assert os.listdir(tmp_path) == []


def test_jaco_smoke_run(tmp_path):
    """The whole loop on JACO (72 obs, 9 actions, sparse tasks): bank for jaco, refused as op3.
    With K = 2 model steps and 3 policy steps (--policy-steps-ratio 1.5): iteration 1 only
    collects (4 trajectories < batch 8); in iteration 2 the 2 model steps label 16 items into D_pi,
    which the 3 policy steps then draw from. Checkpoint 2 is read from a copy that holds only it."""
    args = tiny_args(tmp_path, env="jaco", max_iterations=3, policy_steps_ratio=1.5)
    run = S.train(args, progress=False)
    bank = common.load_bank(os.path.join(run, "bank"), expected_env="jaco")
    assert bank.obs_low.shape == (72,) and len(bank) >= 1
    acts = jax.vmap(S.policy_mean, in_axes=(0, None, None))(bank.params, jnp.zeros((2, 72)), bank.obs_bounds)
    assert acts.shape == (len(bank), 2, 9)
    with pytest.raises(common.BankError, match="not 'op3'"):
        common.load_bank(os.path.join(run, "bank"), expected_env="op3")
    scalars = read_scalars(run)
    assert "task/lift_red_return" in scalars
    assert scalars["perf/model_updates"]["values"] == [0, 2, 2] and scalars["perf/policy_updates"]["values"] == [
        0,
        3,
        3,
    ]
    assert sorted(os.listdir(os.path.join(run, "checkpoints"))) == ["2", "3"]  # every 2 + the end
    at_2 = tmp_path / "at_iteration_2"
    shutil.copytree(os.path.join(run, "checkpoints", "2"), at_2 / "checkpoints" / "2")
    ts, _ = _final_state(str(at_2), S.get_learner(args)[1])
    count = np.asarray(ts.policy_replay.count)
    assert int(ts.policy_replay.size) == 16 and count.sum() == 3 * args.batch_size


# ---------------------------------------------------------------------------------------------
# Data parallel on 2 devices: fake CPU devices, in a subprocess (the count is fixed when jax starts)
# ---------------------------------------------------------------------------------------------
def test_two_devices_run_and_match_the_single_device_update(tmp_path):
    here = os.path.dirname(os.path.abspath(__file__))
    flags = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
    code = (
        f"import sys; sys.path[:0] = [{os.path.dirname(here)!r}, {here!r}]; import test_selmo; "
        f"test_selmo._two_device_checks({str(tmp_path)!r})"
    )
    r = subprocess.run(
        [sys.executable, "-c", code],
        env={**os.environ, "XLA_FLAGS": flags},
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-6000:]
    assert "two-device checks passed" in r.stdout


def _close(a, b, **kw):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_allclose(
            np.asarray(x, np.float64), np.asarray(y, np.float64), **{"rtol": 1e-4, "atol": 1e-6, **kw}
        )


def _two_device_checks(tmp):
    """Body of the test above, run in a process that sees 2 CPU devices."""
    from jax.sharding import PartitionSpec as P

    assert jax.device_count() == 2
    with pytest.raises(SystemExit, match="--num-envs 5 is not divisible by --num-devices 2"):
        S.main(["--num-envs", "5", "--run-root", tmp])

    # End to end: 2 iterations with --num-devices 0 (= both), checkpoint and bank.
    args = tiny_args(tmp, max_iterations=2)
    run = S.train(args, progress=False)
    with open(os.path.join(run, "config.json")) as f:
        assert json.load(f)["num_devices"] == 2
    bank = common.load_bank(os.path.join(run, "bank"), expected_env="op3")
    assert len(bank) >= 1 and bank.params["params"]["mean"]["kernel"].shape[0] == len(bank)  # one copy each
    env, learner = S.get_learner(args)
    assert learner.num_devices == 2
    ts, meta = common.restore_checkpoint(run, learner.init(jax.random.PRNGKey(0)), "selmo_mjx.py")
    assert meta["iteration"] == 2 and int(ts.model_steps) == 2 and int(ts.policy_steps) == 2
    # Per device: 2 actors x 2 iterations in D_M; 2 model steps of B/D = 4 items each into D_pi.
    np.testing.assert_array_equal(ts.model_replay.size, [4, 4])
    np.testing.assert_array_equal(ts.policy_replay.size, [8, 8])
    assert (
        ts.model_replay.data["obs"].sharding.spec == P("data")
        and ts.policy_params["params"]["mean"]["kernel"].sharding.is_fully_replicated
    )
    assert ts.env_state.obs.shape[0] == 4 and len(ts.env_state.obs.addressable_shards) == 2

    # One model step and one policy step on 2 devices == the single-device update on the
    # concatenated global batch (device 0's B/D items, then device 1's).
    one = S.get_learner(dataclasses.replace(args, num_devices=1))[1]
    on_one = lambda tree: jax.device_put(jax.device_get(tree), jax.devices()[0])
    m_cap, p_cap, b = args.model_replay_size // 2, args.policy_replay_size // 2, args.batch_size // 2
    key = jax.random.PRNGKey(7)

    sample = lambda fn: learner.distribute(lambda ts, k: (ts, fn(ts, k)), (P("data"), P()))  # the steps' own draws
    _, (idx, ok) = sample(learner.model_sample)(ts, key)
    ts1, (ok1, _) = learner.distribute(learner.model_step, (P(), P()))(ts, key)
    idx = np.asarray(idx).reshape(2, b)
    assert bool(ok) and bool(ok1) and all(sorted(i.tolist()) == [0, 1, 2, 3] for i in idx)  # each its own 4 held items
    gidx = (idx + m_cap * np.arange(2)[:, None]).ravel()
    drawn = np.asarray(ts1.model_replay.count) - np.asarray(ts.model_replay.count)
    np.testing.assert_array_equal(np.flatnonzero(drawn), np.sort(gidx))
    batch = {k: np.asarray(v)[gidx] for k, v in ts.model_replay.data.items()}
    ref, reward, _ = jax.jit(one.model_update)(on_one(ts), on_one(batch))
    _close(ts1.model_params, ref.model_params)
    _close(ts1.model_opt, ref.model_opt)
    slots = (np.arange(8, 8 + b) + p_cap * np.arange(2)[:, None]).ravel()  # each device's D_pi FIFO
    _close(np.asarray(ts1.policy_replay.data["reward"])[slots], reward)
    np.testing.assert_array_equal(np.asarray(ts1.policy_replay.data["obs"])[slots], batch["obs"])
    # The comparison can fail: one device's half alone (no gradient averaging) gives another update.
    half, _, _ = jax.jit(one.model_update)(on_one(ts), on_one({k: v[:b] for k, v in batch.items()}))
    with pytest.raises(AssertionError):
        _close(ts1.model_params, half.model_params)

    _, (idx, ok) = sample(learner.policy_sample)(ts1, key)
    ts2, (ok2, _) = learner.distribute(learner.policy_step, (P(), P()))(ts1, key)
    idx = np.asarray(idx).reshape(2, b)
    assert bool(ok) and bool(ok2) and np.all(idx < 12) and all(len(set(i.tolist())) == b for i in idx)
    gidx = (idx + p_cap * np.arange(2)[:, None]).ravel()
    drawn = np.asarray(ts2.policy_replay.count) - np.asarray(ts1.policy_replay.count)
    np.testing.assert_array_equal(np.flatnonzero(drawn), np.sort(gidx))  # the step drew these items
    batch = {k: np.asarray(v)[gidx] for k, v in ts1.policy_replay.data.items()}
    ref, _ = jax.jit(one.policy_update)(on_one(ts1), on_one(batch), jax.random.split(key)[1])
    for name in ("policy_params", "critic_params", "duals", "policy_opt", "critic_opt", "dual_opt"):
        _close(getattr(ts2, name), getattr(ref, name))
    assert not np.allclose(jax.tree.leaves(ts2.critic_params)[0], jax.tree.leaves(ts1.critic_params)[0])
    print("two-device checks passed")
