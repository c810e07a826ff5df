"""The MPO, Retrace and Gaussian math that selmo_mjx.py, rhpo_mjx.py and sacx_mjx.py each hold a
copy of (so that each file is a whole algorithm) compute the same on one fixed batch: an ablation
of one copy must be a deliberate change of that file, never a silent one of the others.

Pure functions only, no env: this file runs in seconds.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rhpo_mjx
import sacx_mjx
import selmo_mjx

COPIES = {"rhpo": rhpo_mjx, "sacx": sacx_mjx}
S, N, D, T, B = 6, 5, 3, 7, 2  # states, action samples, action dims, steps, trajectories


@pytest.fixture(scope="module")
def batch():
    rng = np.random.default_rng(0)
    f = lambda *shape, scale=1.0: jnp.asarray(scale * rng.normal(size=shape), jnp.float32)  # noqa: E731
    b = dict(
        t_mean=f(S, D),
        t_std=0.3 + jnp.abs(f(S, D, scale=0.5)),
        o_mean=f(S, D),
        o_std=0.3 + jnp.abs(f(S, D, scale=0.5)),
        q=f(N, S, scale=3.0),
        kl=jnp.abs(f(S, D)),
        alpha=jnp.abs(f(D)) + 0.1,
        temperature=jnp.float32(0.7),
        reward=f(T),
        q_taken=f(T),
        v_next=f(T),
        log_rho=f(T, scale=0.5),
        terminal=jnp.asarray([0, 0, 1, 0, 0, 0, 0], jnp.float32),
        end=jnp.asarray([0, 0, 1, 0, 1, 0, 0], jnp.float32),
        obs=f(B, T, 4),
        next_obs=f(B, T, 4),
        truncation=jnp.asarray(np.eye(T)[[2, 6]], jnp.float32),
    )
    b["actions"] = b["t_mean"] + b["t_std"] * f(N, S, D) * 1.5  # some outside [-1, 1]: the penalty acts
    return b


def _same(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("name", sorted(COPIES))
def test_gaussian_math_e_step_kl_penalty_and_retrace_are_selmos(name, batch):
    m, b = COPIES[name], batch
    _same(
        m.gaussian_log_prob(b["actions"], b["t_mean"], b["t_std"]),
        selmo_mjx.gaussian_log_prob(b["actions"], b["t_mean"], b["t_std"]),
    )
    _same(
        m.gaussian_kl(b["t_mean"], b["t_std"], b["o_mean"], b["o_std"]),
        selmo_mjx.gaussian_kl(b["t_mean"], b["t_std"], b["o_mean"], b["o_std"]),
    )
    _same(m.dual_value(b["kl"]), selmo_mjx.dual_value(b["kl"]))
    _same(m.clip_duals({"a": jnp.asarray([-30.0, 0.5])}), selmo_mjx.clip_duals({"a": jnp.asarray([-30.0, 0.5])}))
    e_step = lambda mod, t: mod.e_step_weights_and_temperature_loss(b["q"], 0.1, t)  # noqa: E731
    _same(e_step(m, b["temperature"]), e_step(selmo_mjx, b["temperature"]))
    _same(
        jax.grad(lambda t: e_step(m, t)[1])(b["temperature"]),
        jax.grad(lambda t: e_step(selmo_mjx, t)[1])(b["temperature"]),
    )
    kl = lambda mod, alpha: mod.kl_penalty_and_dual_loss(b["kl"], alpha, 0.01)  # noqa: E731
    _same(kl(m, b["alpha"]), kl(selmo_mjx, b["alpha"]))
    _same(jax.grad(lambda a: kl(m, a)[1])(b["alpha"]), jax.grad(lambda a: kl(selmo_mjx, a)[1])(b["alpha"]))
    _same(m.trace_coefficients(b["log_rho"], 0.95), selmo_mjx.trace_coefficients(b["log_rho"], 0.95))
    c = selmo_mjx.trace_coefficients(b["log_rho"], 0.95)
    args = (b["reward"], b["terminal"], b["end"], b["q_taken"], b["v_next"], c, 0.99)
    _same(m.retrace_targets(*args), selmo_mjx.retrace_targets(*args))


def test_rhpo_value_rows_normaliser_and_snapshot_network_are_selmos(batch):
    b = batch
    for one in (True, False):
        _same(
            rhpo_mjx.value_rows(b["obs"], b["next_obs"], b["truncation"], one),
            selmo_mjx.value_rows(b["obs"], b["next_obs"], b["truncation"], one),
        )
    low, high = -jnp.ones(4), 2 * jnp.ones(4)
    _same(rhpo_mjx.normalize_obs(b["obs"], low, high), selmo_mjx.normalize_obs(b["obs"], low, high))
    _same(sacx_mjx.normaliser((low, high))(b["obs"]), selmo_mjx.normalize_obs(b["obs"], low, high))
    # rhpo runs SelMo's snapshots through its own copy of the network: same params, same Gaussian
    params = selmo_mjx.Policy(D, (8, 8)).init(jax.random.PRNGKey(0), jnp.zeros(4))
    params = jax.tree.map(lambda x: x + 0.1, params)
    _same(
        rhpo_mjx.snapshot_apply(params, b["obs"], (low, high), 0.7, 1e-6),
        selmo_mjx.policy_apply(params, b["obs"], (low, high), 0.7, 1e-6),
    )
    _same(
        rhpo_mjx.Policy(D, (8, 8)).init(jax.random.PRNGKey(0), jnp.zeros(4)),
        selmo_mjx.Policy(D, (8, 8)).init(jax.random.PRNGKey(0), jnp.zeros(4)),
    )


@pytest.mark.parametrize("penalise", [True, False])
@pytest.mark.parametrize("per_dim", [True, False])
def test_sacx_mpo_loss_is_selmos(batch, penalise, per_dim):
    b = batch
    kw = dict(
        action_penalization=penalise, per_dim_constraining=per_dim, epsilon_stddev=1e-5, init_log_alpha_stddev=3.0
    )
    sel_args, sx_args = selmo_mjx.Args(**kw), sacx_mjx.Args(**kw)

    def run(mod, args):
        duals = jax.tree.map(lambda x: x - 9.0, mod.init_duals(args, D))  # duals of order 1: every term counts
        f = lambda du, om, os_: mod.mpo_loss(du, om, os_, b["t_mean"], b["t_std"], b["actions"], b["q"], args)  # noqa: E731
        loss, stats = f(duals, b["o_mean"], b["o_std"])
        grads = jax.grad(lambda *x: f(*x)[0], argnums=(0, 1, 2))(duals, b["o_mean"], b["o_std"])
        return loss, stats, tuple(grads[0]), grads[1:]

    _same(run(sacx_mjx, sx_args), run(selmo_mjx, sel_args))


def test_rhpo_loss_without_skills_is_selmos_mpo(batch):
    """With no frozen skills RHPO's M-step is decoupled MPO: the same gradients for the trainable
    Gaussian and for the shared duals, and the same loss once the terms of the one-component
    categorical (constant here) are taken out."""
    b = batch
    kw = dict(epsilon_stddev=1e-5, init_log_alpha_stddev=3.0)
    sel_args = selmo_mjx.Args(**kw, per_dim_constraining=True, action_penalization=True)
    rh_args = rhpo_mjx.Args(**kw, action_penalization=True)
    logits = jnp.zeros((S, 1))
    rh_duals = jax.tree.map(lambda x: x - 9.0, rhpo_mjx.init_duals(rh_args, D))
    sel_duals = selmo_mjx.Duals(
        rh_duals.log_temperature, rh_duals.log_alpha_mean, rh_duals.log_alpha_stddev, rh_duals.log_penalty_temperature
    )

    def rh(du, om, os_):
        loss, stats = rhpo_mjx.rhpo_policy_loss(
            du, logits, logits, om, os_, b["t_mean"], b["t_std"], None, None, b["actions"], b["q"], rh_args
        )
        return loss, stats

    def sel(du, om, os_):
        return selmo_mjx.mpo_loss(du, om, os_, b["t_mean"], b["t_std"], b["actions"], b["q"], sel_args)

    g_rh = jax.grad(lambda *x: rh(*x)[0], argnums=(0, 1, 2))(rh_duals, b["o_mean"], b["o_std"])
    g_sel = jax.grad(lambda *x: sel(*x)[0], argnums=(0, 1, 2))(sel_duals, b["o_mean"], b["o_std"])
    _same(g_rh[1:], g_sel[1:])
    for field in selmo_mjx.Duals._fields:
        _same(getattr(g_rh[0], field), getattr(g_sel[0], field))
    (loss_rh, st_rh), (loss_sel, st_sel) = (
        rh(rh_duals, b["o_mean"], b["o_std"]),
        sel(sel_duals, b["o_mean"], b["o_std"]),
    )
    # loss_cat: the weighted log-likelihood of the target Gaussian; the categorical dual's loss: alpha * eps_cat
    weights = selmo_mjx.e_step_weights_and_temperature_loss(
        b["q"], 0.1, selmo_mjx.dual_value(sel_duals.log_temperature)
    )[0]
    cost = -jnp.linalg.norm(b["actions"] - jnp.clip(b["actions"], -1.0, 1.0), axis=-1)
    weights = (
        weights
        + selmo_mjx.e_step_weights_and_temperature_loss(
            cost, 0.001, selmo_mjx.dual_value(sel_duals.log_penalty_temperature)
        )[0]
    )
    loss_cat = jnp.mean(-jnp.sum(weights * selmo_mjx.gaussian_log_prob(b["actions"], b["t_mean"], b["t_std"]), axis=0))
    alpha_cat = rhpo_mjx.dual_value(rh_duals.log_alpha_categorical)[0] * rh_args.epsilon_categorical
    np.testing.assert_allclose(float(loss_rh - loss_cat - alpha_cat), float(loss_sel), rtol=1e-5)
    for tag in (
        "mpo/temperature",
        "mpo/alpha_mean",
        "mpo/alpha_stddev",
        "mpo/kl_mean_rel",
        "mpo/kl_stddev_rel",
        "mpo/q_min",
        "mpo/q_max",
    ):
        _same(st_rh[tag], st_sel[tag])
    _same(st_rh["mpo/kl_nonparametric_rel"], st_sel["mpo/kl_q_rel"])


def test_the_args_the_copies_read_default_alike():
    """The MPO settings the copies share start from the same acme defaults, except where a file
    says why not (SelMo's stddev bound and dual, README "Choices and deviations")."""
    shared = (
        "discount",
        "num_action_samples",
        "epsilon",
        "epsilon_mean",
        "init_log_temperature",
        "init_log_alpha_mean",
        "grad_norm_clip",
        "eval_rollouts",
        "action_penalization",
        "epsilon_penalty",
        "target_update_period",
        "policy_lr",
        "critic_lr",
        "dual_lr",
    )
    sel = dataclasses.asdict(selmo_mjx.Args())
    for mod in (rhpo_mjx, sacx_mjx):
        other = dataclasses.asdict(mod.Args())
        assert {k: other[k] for k in shared} == {k: sel[k] for k in shared}, mod.__name__


def _dense(p):
    return {"kernel": p["kernel"], "bias": p["bias"]}


def test_networks_are_selmos():
    """rhpo's critic is selmo's; sacx's policy and critic with one intention are selmo's, layer
    for layer (sacx's per-intention layers are MultiDense with a leading heads axis)."""
    key = jax.random.PRNGKey(1)
    obs, act = (
        jax.random.uniform(key, (5, 4), minval=-1, maxval=1),
        jax.random.uniform(key, (5, D), minval=-2, maxval=2),
    )
    c = selmo_mjx.Critic((8, 8, 6))
    c_params = jax.tree.map(lambda x: x + 0.05, c.init(key, obs[0], act[0]))
    _same(rhpo_mjx.Critic((8, 8, 6)).apply(c_params, obs, act), c.apply(c_params, obs, act))

    p = selmo_mjx.Policy(D, (8, 8, 6))
    p_params = jax.tree.map(lambda x: x + 0.05, p.init(key, obs[0]))["params"]
    sp = sacx_mjx.Policy(D, 1, (8, 8), 6, 0.7, 1e-6)
    heads = lambda d: {"kernel": d["kernel"][None], "bias": d["bias"][None]}  # noqa: E731
    sp_params = {
        "params": {
            "Dense_0": _dense(p_params["hidden_0"]),
            "Dense_1": _dense(p_params["hidden_1"]),
            "MultiDense_0": heads(p_params["hidden_2"]),
            "MultiDense_1": heads(p_params["mean"]),
            "MultiDense_2": heads(p_params["stddev"]),
        }
    }
    jax.tree.map(lambda a, b: np.testing.assert_equal(a.shape, b.shape), sp_params, sp.init(key, obs[0]))
    mean, std = sp.apply(sp_params, obs)
    s_mean, s_std = p.apply({"params": p_params}, obs)
    _same((mean[:, 0], std[:, 0]), (s_mean, s_std))

    cp = c_params["params"]
    sc = sacx_mjx.Critic(1, (8, 8), 6)
    sc_params = {
        "params": {
            "Dense_0": _dense(cp["hidden_0"]),
            "Dense_1": _dense(cp["hidden_1"]),
            "MultiDense_0": heads(cp["hidden_2"]),
            "MultiDense_1": heads(cp["q"]),
        }
    }
    jax.tree.map(lambda a, b: np.testing.assert_equal(a.shape, b.shape), sc_params, sc.init(key, obs[0], act[:1]))
    clipped = jnp.clip(act, -1.0, 1.0)  # selmo's critic clips the action itself; sacx's takes it clipped
    _same(sc.apply(sc_params, obs, clipped[:, None])[:, 0], c.apply(c_params, obs, act))


def test_optimisers_and_stddev_dual_defaults_are_selmos():
    """The policy, critic and dual optimisers of rhpo and sacx take selmo's steps on the same
    gradients (clipping included: the gradients exceed the clip), and the stddev dual starts alike."""
    sel = selmo_mjx.make_optimizers(selmo_mjx.Args())[1:]
    params = {"w": jnp.ones((3, 2)), "b": jnp.zeros(2)}
    grads = [jax.tree.map(lambda x, i=i: 30.0 * (i + 1) * jnp.cos(x + i), params) for i in range(3)]

    def steps(tx):
        p, state, out = params, tx.init(params), []
        for g in grads:
            up, state = tx.update(g, state, p)
            p = jax.tree.map(lambda a, b: a + b, p, up)
            out.append(p)
        return out

    for name, m in COPIES.items():
        for tx, ref in zip(m.make_optimizers(m.Args()), sel, strict=True):
            _same(steps(tx), steps(ref))
        for field in ("epsilon_stddev", "init_log_alpha_stddev", "dual_lr", "epsilon", "epsilon_mean"):
            assert getattr(m.Args(), field) == getattr(selmo_mjx.Args(), field), (name, field)
