"""SelMo on MJX: curiosity-only off-policy exploration (paper Method + appendix B), one file.

    python selmo_mjx.py --env op3                      # the paper-size run (1e5 episodes)
    python selmo_mjx.py --resume runs/op3__selmo__1__1700000000     # continue a run exactly
    python selmo_mjx.py --evaluate runs/op3__selmo__1__1700000000   # its emergence timeline

One jitted function per iteration (`make_learner`): N actors collect T-step trajectories into D_M;
K model steps each label a batch from D_M with r = tanh(eta_r * mean err^2) under the CURRENT world
model, take one Adam step on it and push the labelled batch into D_pi; K policy steps train the
Retrace critic and the MPO policy on batches from D_pi. The bank, checkpoints, evaluation, plots and
videos are common/'s. Choices the paper leaves open: README.md, "Choices and deviations".
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import sys
import time
from typing import Any, Literal, NamedTuple, Optional, Sequence

import common
from common import parallel


# ==== Config (paper values unless noted; README "Choices and deviations" says why where they differ) ====
@dataclasses.dataclass
class Args(common.BankEvalArgs, common.RunArgs):  # the shared run flags, the bank-evaluation flags, then SelMo's
    exp_name: str = "selmo"
    """Name of the experiment (part of the run directory name)."""
    num_seeds: int = 1
    """Train seeds seed .. seed+num_seeds-1 side by side in one process, one run directory and bank each (README, "seeds")."""
    env: str = "op3"
    """Environment name for `envs.make` (op3, jaco)."""
    episode_length: Optional[int] = None
    """Override of the env's episode length in control steps (None: the env's default)."""
    env_config: tuple[str, ...] = ()
    """Overrides of the env's Config as KEY=VALUE, values in JSON (e.g. wide_observation_bounds=true)."""

    # -- run length --
    total_episodes: int = 100_000
    """Stop after this many completed episodes (paper: 1e5)."""
    max_iterations: int = 0
    """Also stop when this many iterations (counted over resumes) are done; 0 = no limit."""
    stop_after_s: float = 0.0
    """Also stop (with a checkpoint) after this many seconds of this invocation, to go on with --resume; 0 = no limit."""

    # -- actors --
    num_envs: int = 1024
    """Parallel actors N (the paper had one; README, "actors")."""
    traj_len: int = 50
    """Transitions per trajectory T (paper: 50)."""
    stagger_episodes: bool = True
    """Start each actor's first episode a random multiple of traj_len steps into its time limit (README, "first episodes")."""
    num_devices: int = 0
    """Devices to run data parallel on (0: all visible; 1: one device); see `data_parallel`."""

    # -- replays --
    model_replay_size: int = 50_000
    """|D_M| in trajectories, random replacement when full (paper: 5e4)."""
    policy_replay_size: int = 50_000
    """|D_pi| in labelled trajectories, FIFO (paper: 5e4)."""
    n_max: int = 32
    """A D_M trajectory is sampled at most n_max times (paper: 32)."""
    m_max: int = 32
    """A D_pi trajectory is sampled at most m_max times (paper: 32)."""
    batch_size: int = 64
    """Trajectories per model and per policy batch B (paper: 64)."""
    samples_per_insert: float = 32.0
    """Each inserted trajectory is drawn about this many times; sets the learner steps (`learner_steps`)."""
    policy_steps_ratio: float = 1.0
    """Policy steps per model step."""

    # -- world model and curiosity reward --
    model_lr: float = 3e-4
    """Adam learning rate of f_dyn (paper: 3e-4)."""
    predict_delta: bool = True
    """World model predicts s' as s + f(s, a) (True) or as f(s, a) (False); normalised space."""
    eta_r: float = 10.0
    """Curiosity reward scale: r = tanh(eta_r * err^2) (paper: 10)."""
    reward_mean_over_dims: bool = True
    """err^2 is the mean over state dimensions (True) or their sum (False)."""
    reward_exclude: tuple[str, ...] = ()
    """Observation groups (names in env.obs_slices) left out of the reward's err^2; the model still predicts them."""
    normalize_reward_dims: bool = False
    """Weigh each dimension's squared error by (mean over dimensions) / (its own running mean) before err^2."""
    reward_norm_rate: float = 1e-3
    """Rate of each dimension's running mean squared error, per model step (an exact mean for the first 1/rate)."""
    reward_norm_floor: float = 0.1
    """A dimension's running mean counts as at least this fraction of the mean over dimensions (weight <= 1/floor)."""

    # -- MPO and Retrace (acme defaults unless the paper says otherwise) --
    policy_lr: float = 3e-4
    """Adam learning rate of the policy (paper: 3e-4)."""
    critic_lr: float = 3e-4
    """Adam learning rate of the critic (paper: 3e-4)."""
    dual_lr: float = 1e-2
    """Adam learning rate of the MPO dual variables (acme: 1e-2)."""
    grad_norm_clip: float = 40.0
    """Global gradient-norm clip of each network (acme: 40)."""
    matmul_dtype: Literal["float32", "bfloat16"] = "float32"
    """The networks' layers compute in this type; params, losses, optimisers and evaluation stay float32."""
    gpu_command_buffers: Literal["default", "loops"] = "default"
    """loops: XLA also records the learner's scan loops as CUDA graphs (fewer launches, same math; GPU only)."""
    discount: float = 0.99
    """Discount gamma (acme: 0.99)."""
    retrace_lambda: float = 0.95
    """Retrace lambda in c_t = lambda * min(1, pi/mu) (acme: 0.95)."""
    num_action_samples: int = 20
    """Actions sampled per state for the E-step and for V(s') (acme: 20)."""
    epsilon: float = 0.1
    """KL bound of the non-parametric E-step policy (acme: 0.1)."""
    epsilon_mean: float = 0.0025
    """KL bound on the policy mean (acme: 0.0025)."""
    epsilon_stddev: float = 1e-5
    """KL bound on the policy stddev per target period (acme: 1e-6; README, Choices and deviations)."""
    init_log_temperature: float = 10.0
    """Initial temperature dual, softplus space (acme: 10)."""
    init_log_alpha_mean: float = 10.0
    """Initial mean-KL dual, softplus space (acme: 10)."""
    init_log_alpha_stddev: float = 10.0
    """Initial stddev-KL dual, softplus space (acme: 1000, which Adam at dual_lr needs ~1e5 steps to move)."""
    per_dim_constraining: bool = True
    """Constrain the KL per action dimension (acme default)."""
    action_penalization: bool = True
    """MO-MPO penalty on sampled actions outside [-1, 1] (acme default)."""
    epsilon_penalty: float = 0.001
    """KL bound of the action-penalty objective (acme: 0.001)."""
    policy_init_scale: float = 0.7
    """Initial policy stddev (acme control networks: 0.7)."""
    policy_min_scale: float = 1e-6
    """Floor of the policy stddev (acme: 1e-6)."""
    target_update_period: int = 100
    """Policy steps between target-network copies (acme: 100)."""

    # -- saving --
    snapshot_every_episodes: int = 100
    """Append the policy to the snapshot bank every this many episodes (at most once per iteration; plus the initial one)."""


# Flags of `Args` a resumed run may change without changing the computation.
RUN_LENGTH_FLAGS = ("total_episodes", "max_iterations", "stop_after_s", *common.RUN_FLAGS)
EVAL_FLAGS = (*common.BANK_EVAL_FLAGS, "eval_rollouts")  # what is evaluated or filmed, never trained
# What --resume takes from the command line; every other flag keeps the run's value.
RESUMABLE = RUN_LENGTH_FLAGS + EVAL_FLAGS


def parse_args(argv: Optional[Sequence[str]] = None) -> Args:
    """The Args of `argv` (default sys.argv); with --resume RUN, RUN's config but the RESUMABLE flags given."""
    return common.parse_args(Args, argv, "selmo_mjx.py", RESUMABLE)


if __name__ == "__main__" and {"-h", "--help"} & set(sys.argv[1:]):
    parse_args()  # prints the help and exits before JAX and MJX load, which takes seconds

# envs goes first: it turns off XLA's CPU fusion emitters, which slow MJX hundreds of times, before JAX loads.
import envs  # noqa: E402
import flax.linen as nn  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402


# ==== Networks (a bank snapshot is a `Policy`'s params: `policy_apply` and `policy_mean` run them) ====
def normalize_obs(obs: jax.Array, low: jax.Array, high: jax.Array) -> jax.Array:
    """Fixed-bounds map of observations into [-1, 1], clipped (excursions saturate)."""
    low, high = jnp.asarray(low), jnp.asarray(high)
    return jnp.clip(2.0 * (obs - low) / (high - low) - 1.0, -1.0, 1.0)


_small_init = nn.initializers.variance_scaling(1e-4, "fan_in", "truncated_normal")  # acme's heads


def elu_torso(x, hidden: Sequence[int], dtype):
    """Dense layers `hidden_i` of widths `hidden`, each followed by elu (inside a compact module)."""
    for i, h in enumerate(hidden):
        x = nn.elu(nn.Dense(h, dtype=dtype, name=f"hidden_{i}")(x))
    return x


class Policy(nn.Module):
    """pi: [256, elu, 256, elu, 128, elu] torso, Gaussian head (mean, softplus stddev)."""

    action_size: int
    hidden: Sequence[int] = (256, 256, 128)
    init_scale: float = 0.7
    min_scale: float = 1e-6
    dtype: Any = jnp.float32  # of the layers' computation (--matmul-dtype); outputs are float32

    @nn.compact
    def __call__(self, obs):
        x = elu_torso(obs, self.hidden, self.dtype)
        head = functools.partial(nn.Dense, self.action_size, kernel_init=_small_init, dtype=self.dtype)
        mean, raw = (head(name=name)(x).astype(jnp.float32) for name in ("mean", "stddev"))
        # acme's MultivariateNormalDiagHead: stddev starts at init_scale, never below min_scale.
        std = jax.nn.softplus(raw) * (self.init_scale / jax.nn.softplus(0.0)) + self.min_scale
        return mean, std


class Critic(nn.Module):
    """Q: [tanh(input), 512, elu, 512, elu, 256, elu, 1] on (normalised obs, clipped action)."""

    hidden: Sequence[int] = (512, 512, 256)
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, obs, action):
        x = elu_torso(jnp.tanh(jnp.concatenate([obs, jnp.clip(action, -1.0, 1.0)], axis=-1)), self.hidden, self.dtype)
        q = nn.Dense(1, kernel_init=nn.initializers.truncated_normal(0.01), dtype=self.dtype, name="q")(x)
        return q[..., 0].astype(jnp.float32)


class WorldModel(nn.Module):
    """f_dyn: [256, elu, 256, elu, state_dim] on (normalised obs, clipped action)."""

    state_dim: int
    hidden: Sequence[int] = (256, 256)
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, obs, action):
        x = elu_torso(jnp.concatenate([obs, jnp.clip(action, -1.0, 1.0)], axis=-1), self.hidden, self.dtype)
        return nn.Dense(self.state_dim, dtype=self.dtype, name="out")(x).astype(jnp.float32)


def make_networks(args: Args, obs_size: int, act_size: int) -> tuple[Policy, Critic, WorldModel]:
    """(policy, critic, world model) at the paper's sizes, computing in --matmul-dtype."""
    dtype = jnp.dtype(args.matmul_dtype)
    return (
        Policy(act_size, init_scale=args.policy_init_scale, min_scale=args.policy_min_scale, dtype=dtype),
        Critic(dtype=dtype),
        WorldModel(obs_size, dtype=dtype),
    )


def policy_apply(params, obs, obs_bounds, init_scale: float = 0.7, min_scale: float = 1e-6):
    """(mean, stddev) of a `Policy` (layer sizes read from `params`) at RAW observations `obs`,
    normalised with `obs_bounds` = (low, high), e.g. `bank.obs_bounds`; the scales are in `bank.config`."""
    p = params["params"]
    hidden = tuple(int(p[f"hidden_{i}"]["kernel"].shape[-1]) for i in range(len(p) - 2))
    module = Policy(int(p["mean"]["kernel"].shape[-1]), hidden, init_scale, min_scale)
    return module.apply(params, normalize_obs(obs, *obs_bounds))


def policy_mean(params, obs, obs_bounds):
    """Deterministic action (policy mean, clipped to [-1, 1]) at RAW observations; a bank's at once:
    jax.vmap(policy_mean, in_axes=(0, None, None))(bank.params, obs, bank.obs_bounds)."""
    return jnp.clip(policy_apply(params, obs, obs_bounds)[0], -1.0, 1.0)


# ==== Losses: the world model and the curiosity reward ====
def world_model_errors(model_params, model: WorldModel, obs_n, action, next_obs_n, predict_delta: bool):
    """Squared prediction error per dimension, all in normalised space: [..., state_dim]."""
    out = model.apply(model_params, obs_n, action)
    pred = obs_n + out if predict_delta else out
    return jnp.square(pred - next_obs_n)


def curiosity_reward(sq_err, eta_r: float, mean_over_dims: bool = True, dim_weights=None):
    """r = tanh(eta_r * err^2), err^2 averaged (or summed) over the state dimensions that
    `dim_weights` ([state_dim] of 0/1, default all ones) keeps."""
    w = jnp.ones(sq_err.shape[-1]) if dim_weights is None else dim_weights
    err = jnp.sum(sq_err * w, axis=-1)
    return jnp.tanh(eta_r * (err / jnp.maximum(jnp.sum(w), 1.0) if mean_over_dims else err))


def update_err_mean(err_mean, sq_err, count, rate: float):
    """Running mean of each dimension's squared error: the exact mean of the first 1/rate batches,
    then an exponential one. sq_err [..., D]; count = batches seen before this one."""
    step = jnp.maximum(rate, 1.0 / (count + 1.0))
    return err_mean + step * (jnp.mean(sq_err.reshape(-1, sq_err.shape[-1]), axis=0) - err_mean)


def reward_dim_scale(err_mean, dim_weights, floor: float):
    """[D] weights of the squared errors under --normalize-reward-dims: m_bar / max(m_d, floor * m_bar),
    m_bar the mean running error over the reward's dimensions (docs/choices.md, "curiosity reward per dimension")."""
    m_bar = jnp.sum(err_mean * dim_weights) / jnp.maximum(jnp.sum(dim_weights), 1.0)
    return m_bar / jnp.maximum(jnp.maximum(err_mean, floor * m_bar), 1e-12)


def curiosity_group_stats(sq_err, groups, eta_r: float, mean_over_dims: bool, dim_weights):
    """Diagnostics: (err [G], reward_without [G]) of sq_err [..., D] and groups [D, G] (`obs_group_matrix`),
    each group's summed squared error averaged over the batch, and the mean reward without that group."""
    err = jnp.mean(sq_err.reshape(-1, sq_err.shape[-1]), axis=0) @ groups
    without = dim_weights[:, None] * (1.0 - groups)  # [D, G]: the reward's dimensions minus group g
    r_without = jax.vmap(lambda w: jnp.mean(curiosity_reward(sq_err, eta_r, mean_over_dims, w)), in_axes=1)(without)
    return err, r_without


# ==== Losses: MPO ====
def gaussian_log_prob(x, mean, std):
    """Log density of a diagonal Gaussian: the per-dimension terms summed over the last axis."""
    return jnp.sum(-0.5 * jnp.square((x - mean) / std) - jnp.log(std) - 0.5 * jnp.log(2.0 * jnp.pi), axis=-1)


def gaussian_kl(mean_p, std_p, mean_q, std_q):
    """Per-dimension KL(N(mean_p, std_p) || N(mean_q, std_q))."""
    return jnp.log(std_q / std_p) + (jnp.square(std_p) + jnp.square(mean_p - mean_q)) / (2.0 * jnp.square(std_q)) - 0.5


class Duals(NamedTuple):
    """MPO Lagrange multipliers in softplus space (acme's MPOParams)."""

    log_temperature: jax.Array  # [1]
    log_alpha_mean: jax.Array  # [D] per-dim, else [1]
    log_alpha_stddev: jax.Array  # [D] per-dim, else [1]
    log_penalty_temperature: jax.Array  # [1] (unused without action penalisation)


def init_duals(args: Args, action_size: int) -> Duals:
    d = action_size if args.per_dim_constraining else 1
    return Duals(
        jnp.full((1,), args.init_log_temperature, jnp.float32),
        jnp.full((d,), args.init_log_alpha_mean, jnp.float32),
        jnp.full((d,), args.init_log_alpha_stddev, jnp.float32),
        jnp.full((1,), args.init_log_temperature, jnp.float32),
    )


_MPO_EPS = 1e-8
_MIN_LOG_DUAL = -18.0


def dual_value(x):
    """A dual variable (temperature or KL multiplier) from its unconstrained parameter."""
    return jax.nn.softplus(x) + _MPO_EPS


def e_step_weights_and_temperature_loss(q_values, epsilon: float, temperature):
    """Non-parametric E-step: weights softmax(Q / eta) over the N samples ([N, S]) and the
    temperature dual eta * (epsilon + mean_S log mean_N exp(Q / eta)); its gradient in eta is
    epsilon - KL(weights || uniform), so eta rises while the E-step moves too far."""
    tempered = jax.lax.stop_gradient(q_values) / temperature
    weights = jax.lax.stop_gradient(jax.nn.softmax(tempered, axis=0))
    log_mean_exp = jax.scipy.special.logsumexp(tempered, axis=0) - jnp.log(q_values.shape[0])
    loss = temperature * (epsilon + jnp.mean(log_mean_exp))
    return weights, jnp.squeeze(loss)


def kl_penalty_and_dual_loss(kl, alpha, epsilon: float):
    """alpha-weighted KL for the policy (alpha fixed) and the dual loss for alpha (KL fixed)."""
    mean_kl = jnp.mean(kl, axis=0)
    loss_kl = jnp.sum(jax.lax.stop_gradient(alpha) * mean_kl)
    loss_alpha = jnp.sum(alpha * (epsilon - jax.lax.stop_gradient(mean_kl)))
    return loss_kl, loss_alpha


def mpo_loss(duals: Duals, online_mean, online_std, target_mean, target_std, actions, q_values, args: Args):
    """Decoupled Gaussian MPO (Abdolmaleki et al. 2018, acme's layout), non-distributional critic.
    online_*/target_*: [S, D]; actions sampled from the target policy [N, S, D]; q_values [N, S]. The
    online policy is split into N(online_mean, target_std) and N(target_mean, online_std), each fitted
    to the E-step weights under its own KL bound (per dimension), with MO-MPO's action penalisation."""
    temperature = dual_value(duals.log_temperature)
    alpha_mean, alpha_std = dual_value(duals.log_alpha_mean), dual_value(duals.log_alpha_stddev)
    weights, loss_temperature = e_step_weights_and_temperature_loss(q_values, args.epsilon, temperature)
    kl_q = jnp.sum(weights * jnp.log(q_values.shape[0] * weights + 1e-8), axis=0)  # diagnostics
    if args.action_penalization:
        # MO-MPO: a second objective, -|a - clip(a)|, with its own temperature, weights added.
        cost = -jnp.linalg.norm(actions - jnp.clip(actions, -1.0, 1.0), axis=-1)
        pen_w, pen_loss = e_step_weights_and_temperature_loss(
            cost, args.epsilon_penalty, dual_value(duals.log_penalty_temperature)
        )
        weights = weights + pen_w
        loss_temperature = loss_temperature + pen_loss

    def cross_entropy(mean, std):
        log_prob = gaussian_log_prob(actions, mean, std)  # [N, S]
        return jnp.mean(-jnp.sum(weights * log_prob, axis=0))

    loss_policy = cross_entropy(online_mean, target_std) + cross_entropy(target_mean, online_std)
    kl_mean = gaussian_kl(target_mean, target_std, online_mean, target_std)  # [S, D]
    kl_std = gaussian_kl(target_mean, target_std, target_mean, online_std)
    if not args.per_dim_constraining:
        kl_mean, kl_std = kl_mean.sum(-1, keepdims=True), kl_std.sum(-1, keepdims=True)
    loss_kl_mean, loss_alpha_mean = kl_penalty_and_dual_loss(kl_mean, alpha_mean, args.epsilon_mean)
    loss_kl_std, loss_alpha_std = kl_penalty_and_dual_loss(kl_std, alpha_std, args.epsilon_stddev)
    loss = loss_policy + loss_kl_mean + loss_kl_std + loss_alpha_mean + loss_alpha_std + loss_temperature
    stats = {
        "mpo/temperature": jnp.mean(temperature),
        "mpo/alpha_mean": jnp.mean(alpha_mean),
        "mpo/alpha_stddev": jnp.mean(alpha_std),
        "mpo/kl_q_rel": jnp.mean(kl_q) / args.epsilon,
        "mpo/kl_mean_rel": jnp.mean(kl_mean) / args.epsilon_mean,
        "mpo/kl_stddev_rel": jnp.mean(kl_std) / args.epsilon_stddev,
        "mpo/pi_stddev": jnp.mean(online_std),
        "mpo/q_min": jnp.mean(jnp.min(q_values, axis=0)),
        "mpo/q_max": jnp.mean(jnp.max(q_values, axis=0)),
        "losses/policy_loss": loss_policy,
    }
    return loss, stats


def clip_duals(duals: Duals) -> Duals:
    return jax.tree.map(lambda x: jnp.maximum(x, _MIN_LOG_DUAL), duals)


# ==== Losses: Retrace ====
def trace_coefficients(log_rho, retrace_lambda: float):
    """Retrace's truncated importance weights c = lambda * min(1, pi(a|s) / mu(a|s))."""
    return retrace_lambda * jnp.minimum(1.0, jnp.exp(log_rho))


def retrace_targets(reward, terminal, episode_end, q_taken, v_next, c, discount):
    """Retrace Q targets of one trajectory (all inputs [T]; Munos et al. 2016), with target networks:
    G_t = r_t + g (1 - term_t) [V(s'_t) + (1 - end_t) c_{t+1} (G_{t+1} - Q(s_{t+1}, a_{t+1}))], c_T = 0.
    v_next[t] = E_pi Q_target(s'_t, .) at the TRUE next observation, q_taken[t] = Q_target(s_t, a_t),
    c[t] = lambda min(1, pi/mu); terminal steps never bootstrap, truncated ones do. G_t = a_t + b_t G_{t+1}
    is affine: a parallel scan in log2(T) rounds, not T rounds of tiny kernels."""
    shift = lambda x: jnp.concatenate([x[1:], jnp.zeros_like(x[:1])])  # noqa: E731  (x_{t+1}, 0 at T)
    keep = discount * (1.0 - terminal)
    b = keep * (1.0 - episode_end) * shift(c)
    a = reward + keep * v_next - b * shift(q_taken)

    def compose(later, earlier):  # (f_t o f_{t+1} o ...)(x) = a + b x
        return earlier[0] + earlier[1] * later[0], earlier[1] * later[1]

    return jax.lax.associative_scan(compose, (a, b), reverse=True)[0]


def value_rows(obs, next_obs, truncation, one_truncation_per_trajectory: bool):
    """The states [B, R, O] at which the target policy and critic run, and the row of each s'_t
    ([B, T] int): V(s'_t) = V[rows[t]]. Rows 0..T-1 are s_0..s_{T-1}; as s'_t = s_{t+1} inside an
    episode, two more rows suffice where at most one time limit falls in a trajectory: s'_{T-1} and the
    truncated step's true s' (a termination never bootstraps). R = T + 2, not 2T, halves the critic's pass."""
    B, T = truncation.shape
    if not one_truncation_per_trajectory:
        return jnp.concatenate([obs, next_obs], axis=1), jnp.broadcast_to(T + jnp.arange(T), (B, T))
    tau = jnp.argmax(truncation, axis=1)  # the truncated step (0 if none: then its row is unused)
    extra = jnp.stack([next_obs[:, T - 1], next_obs[jnp.arange(B), tau]], axis=1)
    shifted = jnp.minimum(jnp.arange(T) + 1, T)  # s'_t = s_{t+1}; s'_{T-1} in row T
    rows = jnp.where(truncation > 0, T + 1, shifted[None, :])
    return jnp.concatenate([obs, extra], axis=1), rows


# ==== Replay: fixed-size device arrays of whole trajectories, with per-item sample counters ====
# D_M (model replay) takes every collected trajectory, random replacement when full; D_pi (policy
# replay) takes each model batch with its curiosity labels, FIFO. A trajectory is drawn at most
# n_max (D_M) or m_max (D_pi) times: `replay_sample` draws only among items under the cap.
class Replay(NamedTuple):
    data: dict  # name -> [capacity, T, ...]
    count: jax.Array  # [capacity] int32, times each item was sampled
    size: jax.Array  # () int32, items held
    ptr: jax.Array  # () int32, next FIFO write position


def replay_init(capacity: int, example: dict) -> Replay:
    """An empty replay shaped like one trajectory `example` (name -> [T, ...])."""
    data = {k: jnp.zeros((capacity,) + v.shape, v.dtype) for k, v in example.items()}
    z = jnp.zeros((), jnp.int32)
    return Replay(data, jnp.zeros((capacity,), jnp.int32), z, z)


def _write(replay: Replay, slots, items: dict) -> Replay:
    """`items` written into `slots` (their counters reset), the size grown by their number."""
    data = {k: replay.data[k].at[slots].set(items[k]) for k in replay.data}
    size = jnp.minimum(replay.size + slots.shape[0], replay.count.shape[0])
    return replay._replace(data=data, count=replay.count.at[slots].set(0), size=size)


def replay_insert_random(replay: Replay, items: dict, key) -> Replay:
    """Append N items; once full, each overflowing item replaces a distinct random old item."""
    cap, n = replay.count.shape[0], next(iter(items.values())).shape[0]
    i = jnp.arange(n)
    # Occupied slots in random order (free slots score -1 and sort last).
    scores = jnp.where(jnp.arange(cap) < replay.size, jax.random.uniform(key, (cap,)), -1.0)
    random_old = jax.lax.top_k(scores, n)[1]
    free = cap - replay.size
    slots = jnp.where(i < free, replay.size + i, random_old[jnp.clip(i - free, 0, n - 1)])
    return _write(replay, slots, items)


def replay_insert_fifo(replay: Replay, items: dict) -> Replay:
    """Append B items in a ring: the oldest items are evicted first."""
    cap, n = replay.count.shape[0], next(iter(items.values())).shape[0]
    return _write(replay, (replay.ptr + jnp.arange(n)) % cap, items)._replace(ptr=(replay.ptr + n) % cap)


def replay_eligible(replay: Replay, max_samples: int):
    return (jnp.arange(replay.count.shape[0]) < replay.size) & (replay.count < max_samples)


def replay_sample(replay: Replay, key, batch_size: int, max_samples: int):
    """B distinct indices uniformly among items sampled fewer than max_samples times (Gumbel
    top-k), and whether enough eligible items exist; the caller counts the draw if it uses it."""
    eligible = replay_eligible(replay, max_samples)
    scores = jnp.where(eligible, jax.random.gumbel(key, eligible.shape), -jnp.inf)
    idx = jax.lax.top_k(scores, batch_size)[1]
    return idx, jnp.sum(eligible) >= batch_size


def replay_take(replay: Replay, idx) -> tuple[Replay, dict]:
    batch = {k: v[idx] for k, v in replay.data.items()}
    return replay._replace(count=replay.count.at[idx].add(1)), batch


# ==== Training state and the jitted iteration ====
class TrainState(NamedTuple):
    env_state: Any  # brax State of the N actors (episodes continue across iterations)
    ep_return: jax.Array  # [N, tasks] running task returns of the current episodes
    ep_length: jax.Array  # [N]
    model_params: Any
    model_opt: Any
    policy_params: Any
    critic_params: Any
    target_policy_params: Any
    target_critic_params: Any
    policy_opt: Any
    critic_opt: Any
    duals: Duals
    dual_opt: Any
    model_replay: Replay
    policy_replay: Replay
    model_steps: jax.Array
    policy_steps: jax.Array
    err_mean: jax.Array  # [obs] running mean squared error per dimension (update_err_mean)
    key: jax.Array


class Learner(NamedTuple):
    """The functions of one configuration (`make_learner`); the steps and updates are per device (`distribute`)."""

    init: Any  # key -> TrainState (jitted; placed with `sharding` when D > 1)
    iteration: Any  # TrainState -> (TrainState, metrics) (jitted, state donated)
    model_step: Any  # (TrainState, key) -> (TrainState, (ok, stats)) (pure): model_sample + model_update
    policy_step: Any  # (TrainState, key) -> (TrainState, (ok, stats)) (pure): policy_sample + policy_update
    model_sample: Any  # (TrainState, key) -> (this device's indices, ok) (pure)
    policy_sample: Any  # (TrainState, key) -> (this device's indices, ok) (pure)
    model_update: Any  # (TrainState, batch) -> (TrainState, curiosity labels, stats) (pure)
    policy_update: Any  # (TrainState, batch, key) -> (TrainState, stats) (pure)
    num_devices: int
    sharding: Any  # where the TrainState lives: one device, or a tree of NamedShardings
    distribute: Any  # (per-device fn(ts, *replicated), out_specs) -> jitted global fn (D > 1)


def learner_steps(args: Args) -> tuple[int, int]:
    """(model steps, policy steps) per iteration: K = N * samples_per_insert / B, so each inserted
    trajectory is drawn ~32 times, the cap n_max (the paper's ratio with one actor)."""
    k = max(1, round(args.num_envs * args.samples_per_insert / args.batch_size))
    return k, int(round(k * args.policy_steps_ratio))


def if_ready(ok, update, ts):
    """(update(ts), ok) where ok, else (ts with zero stats, ok): the learner waits for data."""
    skip = lambda ts: (ts, jax.tree.map(jnp.zeros_like, jax.eval_shape(lambda: update(ts)[1])))  # noqa: E731
    ts, stats = jax.lax.cond(ok, update, skip, ts)
    return ts, (ok, stats)


def _masked_mean(stats: dict, ok):
    n = jnp.maximum(jnp.sum(ok), 1)
    return {k: jnp.sum(jnp.where(ok, v, 0.0)) / n for k, v in stats.items()}


def make_optimizers(args: Args):
    """(world model, policy, critic, dual) optimisers: the paper's plain Adam for f_dyn; Adam after
    global-norm clipping for the MPO learner (the same chains in rhpo_mjx and sacx_mjx)."""
    clip = optax.clip_by_global_norm(args.grad_norm_clip)
    return (
        optax.adam(args.model_lr),
        optax.chain(clip, optax.adam(args.policy_lr)),
        optax.chain(clip, optax.adam(args.critic_lr)),
        optax.chain(clip, optax.adam(args.dual_lr)),
    )


def optimizer_step(tx, grads, opt_state, params):
    """(params, opt_state) after one step of the optax transformation `tx`."""
    updates, opt_state = tx.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state


def make_learner(args: Args, env) -> Learner:
    """Build init and the one-iteration function for `env` (already episode-limited)."""
    train_env = envs.wrap_for_training(env)
    obs_size, act_size = env.observation_size, env.action_size
    low, high = (jnp.asarray(b, jnp.float32) for b in env.observation_bounds)
    tasks = tuple(env.task_names)
    N, T = args.num_envs, args.traj_len
    k_model, k_policy = learner_steps(args)
    D = parallel.check_devices(args.num_devices)
    dev = parallel.devices(D)
    B = args.batch_size // D  # this device's share of the batch (all of it on one device)

    policy, critic, world_model = make_networks(args, obs_size, act_size)
    model_tx, policy_tx, critic_tx, dual_tx = make_optimizers(args)
    norm = lambda o: normalize_obs(o, low, high)  # noqa: E731
    reward_weights = jnp.asarray(env.obs_group_mask(args.reward_exclude, "--reward-exclude"))
    groups = jnp.asarray(env.obs_group_matrix())

    def init(key) -> TrainState:
        k_env, k_m, k_p, k_c, key = jax.random.split(key, 5)
        env_state = train_env.reset(jax.random.split(k_env, N))
        if args.stagger_episodes:
            steps = jax.random.randint(jax.random.fold_in(k_env, 1), (N,), 0, max(env.episode_length // T, 1)) * T
            env_state = env_state.replace(info={**env_state.info, "steps": steps.astype(env_state.info["steps"].dtype)})
        o, a = jnp.zeros((obs_size,)), jnp.zeros((act_size,))
        model_params = world_model.init(k_m, o, a)
        policy_params = policy.init(k_p, o)
        critic_params = critic.init(k_c, o, a)
        duals = init_duals(args, act_size)
        shapes = dict(obs=(obs_size,), action=(act_size,), logp=(), next_obs=(obs_size,), terminal=(), truncation=())
        traj = {k: jnp.zeros((T, *shape), jnp.float32) for k, shape in shapes.items()}
        z = jnp.zeros((), jnp.int32)
        return TrainState(
            env_state,
            jnp.zeros((N, len(tasks))),
            jnp.zeros((N,), jnp.int32),
            model_params,
            model_tx.init(model_params),
            policy_params,
            critic_params,
            policy_params,
            critic_params,
            policy_tx.init(policy_params),
            critic_tx.init(critic_params),
            duals,
            dual_tx.init(duals),
            replay_init(args.model_replay_size, traj),
            replay_init(args.policy_replay_size, {**traj, "reward": jnp.zeros((T,), jnp.float32)}),
            z,
            z,
            jnp.zeros((obs_size,), jnp.float32),
            key,
        )

    # -- acting: N actors, T steps of the current policy with sampled actions --------------------
    def collect(ts: TrainState):
        key, k_steps = jax.random.split(ts.key)

        def step(carry, k):
            env_state, ep_ret, ep_len, finished = carry
            obs = env_state.obs
            mean, std = policy.apply(ts.policy_params, norm(obs))
            action = mean + std * jax.random.normal(k, mean.shape)
            logp = gaussian_log_prob(action, mean, std)
            nxt = train_env.step(env_state, jnp.clip(action, -1.0, 1.0))
            done = nxt.done.astype(jnp.float32)
            trunc = nxt.info["truncation"].astype(jnp.float32)
            task_r = jnp.stack([nxt.metrics[t] for t in tasks], axis=-1)
            ep_ret, ep_len = ep_ret + task_r, ep_len + 1
            ended = (jnp.sum(done), jnp.sum(ep_ret * done[:, None], axis=0), jnp.sum(ep_len * done))
            finished = jax.tree.map(jnp.add, finished, (*ended, jnp.sum(task_r, axis=0)))
            next_obs, terminal = nxt.info["obs_before_reset"], done * (1.0 - trunc)
            transition = dict(obs=obs, action=action, logp=logp, next_obs=next_obs, terminal=terminal, truncation=trunc)
            ep_ret, ep_len = ep_ret * (1.0 - done[:, None]), jnp.where(done > 0, 0, ep_len)
            return (nxt, ep_ret, ep_len, finished), transition

        # Of the episodes that ended: count, task returns, lengths; and the task rewards of all steps.
        finished0 = (jnp.zeros(()), jnp.zeros((len(tasks),)), jnp.zeros(()), jnp.zeros((len(tasks),)))
        (env_state, ep_ret, ep_len, finished), traj = jax.lax.scan(
            step, (ts.env_state, ts.ep_return, ts.ep_length, finished0), jax.random.split(dev.own_key(k_steps), T)
        )
        traj = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), traj)  # [T, N, ...] -> [N, T, ...]
        ts = ts._replace(env_state=env_state, ep_return=ep_ret, ep_length=ep_len, key=key)
        return ts, traj, finished

    # -- world model: one Adam step, and the curiosity labels of its batch -----------------------
    def model_loss(params, batch):
        sq = world_model_errors(
            params, world_model, norm(batch["obs"]), batch["action"], norm(batch["next_obs"]), args.predict_delta
        )
        return jnp.mean(sq), sq

    def model_update(ts: TrainState, batch):
        """One Adam step of f_dyn on `batch`; returns the batch's curiosity labels from the model
        BEFORE the step (paper)."""
        (loss, sq), grads = jax.value_and_grad(model_loss, has_aux=True)(ts.model_params, batch)
        err_mean = dev.mean(update_err_mean(ts.err_mean, sq, ts.model_steps, args.reward_norm_rate))
        if args.normalize_reward_dims:
            sq = sq * reward_dim_scale(err_mean, reward_weights, args.reward_norm_floor)
        reward = curiosity_reward(sq, args.eta_r, args.reward_mean_over_dims, reward_weights)
        model_params, model_opt = optimizer_step(model_tx, dev.mean(grads), ts.model_opt, ts.model_params)
        ts = ts._replace(
            model_params=model_params, model_opt=model_opt, model_steps=ts.model_steps + 1, err_mean=err_mean
        )
        # Which observation groups the reward comes from: each group's share of the squared error,
        # and the reward without it (a group the model cannot predict dominates the reward).
        group_err, r_without = dev.mean(
            curiosity_group_stats(sq, groups, args.eta_r, args.reward_mean_over_dims, reward_weights)
        )
        share = group_err / jnp.maximum(jnp.sum(group_err), 1e-12)
        stats = {
            "losses/model_loss": dev.mean(loss),
            "curiosity/reward_mean": dev.mean(jnp.mean(reward)),
            "curiosity/reward_max": dev.max(jnp.max(reward)),
        }
        for j, name in enumerate(env.obs_slices):
            stats[f"curiosity_share/{name}"] = share[j]
            stats[f"curiosity_without/{name}"] = r_without[j]
        return ts, reward, stats

    def model_sample(ts: TrainState, key):
        """B indices of D_M items drawn fewer than n_max times, and whether (every device) has B."""
        idx, ok = replay_sample(ts.model_replay, dev.own_key(key), B, args.n_max)
        return idx, dev.all(ok)

    def model_step(ts: TrainState, key):
        idx, ok = model_sample(ts, key)

        def update(ts):
            model_replay, batch = replay_take(ts.model_replay, idx)
            ts, reward, stats = model_update(ts, batch)
            # Labelled once, never relabelled afterwards.
            policy_replay = replay_insert_fifo(ts.policy_replay, {**batch, "reward": reward})
            return ts._replace(model_replay=model_replay, policy_replay=policy_replay), stats

        return if_ready(ok, update, ts)

    # -- policy and critic: Retrace targets, MPO E- and M-step -----------------------------------
    one_truncation = env.episode_length >= T  # two time limits are >= episode_length steps apart
    R = T + 2 if one_truncation else 2 * T  # evaluation rows per trajectory, see value_rows

    def policy_losses(policy_params, critic_params, duals, target_policy_params, target_critic_params, batch, noise):
        B = batch["reward"].shape[0]
        states, next_rows = value_rows(norm(batch["obs"]), norm(batch["next_obs"]), batch["truncation"], one_truncation)
        s = states[:, :T].reshape(B * T, obs_size)
        action = batch["action"].reshape(B * T, act_size)
        # Target policy and critic at every row: E-step samples at s, V(s') for the bootstrap.
        flat = states.reshape(B * R, obs_size)
        t_mean_all, t_std_all = policy.apply(target_policy_params, flat)
        sampled_all = t_mean_all + t_std_all * noise  # noise: [num_action_samples, B R, act_size]
        q_all = critic.apply(
            target_critic_params, jnp.broadcast_to(flat, sampled_all.shape[:-1] + (obs_size,)), sampled_all
        )

        def at_s(x):  # rows 0..T-1 of every item, the states s_t: [..., B R, k] -> [..., B T, k]
            lead, k = x.shape[:-2], x.shape[-1]
            return x.reshape(lead + (B, R, k))[..., :T, :].reshape(lead + (B * T, k))

        t_mean, t_std, sampled = at_s(t_mean_all), at_s(t_std_all), at_s(sampled_all)
        q_improve = at_s(q_all[..., None])[..., 0]
        v_next = jnp.take_along_axis(jnp.mean(q_all, axis=0).reshape(B, R), next_rows, axis=1)

        # Retrace critic target (target networks, stored behaviour log-probs).
        log_rho = gaussian_log_prob(action, t_mean, t_std) - batch["logp"].reshape(-1)
        c = trace_coefficients(log_rho, args.retrace_lambda)
        q_taken_target = critic.apply(target_critic_params, s, action)
        end = jnp.maximum(batch["terminal"], batch["truncation"])
        per_step = [x.reshape(B, T) for x in (q_taken_target, v_next, c)]
        g = jax.vmap(retrace_targets, in_axes=(0, 0, 0, 0, 0, 0, None))(
            batch["reward"], batch["terminal"], end, *per_step, args.discount
        )
        q = critic.apply(critic_params, s, action)
        critic_loss = 0.5 * jnp.mean(jnp.square(q - jax.lax.stop_gradient(g.reshape(-1))))

        o_mean, o_std = policy.apply(policy_params, s)
        mpo, stats = mpo_loss(duals, o_mean, o_std, t_mean, t_std, sampled, q_improve, args)
        stats.update({"losses/critic_loss": critic_loss, "critic/q_mean": jnp.mean(q)})
        stats.update({"critic/target_mean": jnp.mean(g), "critic/retrace_c_mean": jnp.mean(c)})
        return mpo + critic_loss, stats

    grad_fn = jax.grad(policy_losses, argnums=(0, 1, 2), has_aux=True)

    def policy_update(ts: TrainState, batch, key):
        """One Retrace critic + MPO policy/dual step on `batch`."""
        # The action samples of the whole batch (R rows per item, item-major); with D devices each
        # uses its own items' rows, so the averaged update is the one on the concatenated batch.
        noise = jax.random.normal(key, (args.num_action_samples, dev.count * B * R, act_size))
        noise = jnp.take(noise.reshape(args.num_action_samples, dev.count, B * R, act_size), dev.index(), axis=1)
        (g_pi, g_q, g_dual), stats = grad_fn(
            ts.policy_params, ts.critic_params, ts.duals, ts.target_policy_params, ts.target_critic_params, batch, noise
        )
        g_pi, g_q, g_dual, stats = dev.mean((g_pi, g_q, g_dual, stats))
        policy_params, policy_opt = optimizer_step(policy_tx, g_pi, ts.policy_opt, ts.policy_params)
        critic_params, critic_opt = optimizer_step(critic_tx, g_q, ts.critic_opt, ts.critic_params)
        duals, dual_opt = optimizer_step(dual_tx, g_dual, ts.dual_opt, ts.duals)
        steps, period = ts.policy_steps + 1, args.target_update_period
        ts = ts._replace(
            policy_params=policy_params,
            critic_params=critic_params,
            duals=clip_duals(duals),
            policy_opt=policy_opt,
            critic_opt=critic_opt,
            dual_opt=dual_opt,
            target_policy_params=optax.periodic_update(policy_params, ts.target_policy_params, steps, period),
            target_critic_params=optax.periodic_update(critic_params, ts.target_critic_params, steps, period),
            policy_steps=steps,
        )
        return ts, stats

    def policy_sample(ts: TrainState, key):
        """B indices of D_pi items drawn fewer than m_max times, and whether (every device) has B."""
        idx, ok = replay_sample(ts.policy_replay, dev.own_key(jax.random.split(key)[0]), B, args.m_max)
        return idx, dev.all(ok)

    def policy_step(ts: TrainState, key):
        idx, ok = policy_sample(ts, key)
        k_loss = jax.random.split(key)[1]

        def update(ts):
            policy_replay, batch = replay_take(ts.policy_replay, idx)
            return policy_update(ts._replace(policy_replay=policy_replay), batch, k_loss)

        return if_ready(ok, update, ts)

    # -- one iteration ----------------------------------------------------------------------------
    def iteration(ts: TrainState):
        ts, traj, finished = collect(ts)
        key, key_insert, key_model, key_policy = jax.random.split(ts.key, 4)
        ts = ts._replace(key=key, model_replay=replay_insert_random(ts.model_replay, traj, dev.own_key(key_insert)))
        # K model steps, then the policy steps: the learner's updates, in one scan each.
        ts, (m_ok, m_stats) = jax.lax.scan(model_step, ts, jax.random.split(key_model, k_model))
        ts, (p_ok, p_stats) = jax.lax.scan(policy_step, ts, jax.random.split(key_policy, k_policy))
        metrics = {**_masked_mean(m_stats, m_ok), **_masked_mean(p_stats, p_ok)}
        episodes, returns, lengths, step_rewards = dev.sum(finished)  # all devices' actors
        metrics.update(
            {
                "perf/model_updates": jnp.sum(m_ok),
                "perf/policy_updates": jnp.sum(p_ok),
                "charts/episodes_this_iter": episodes,
                "charts/episode_length": lengths / jnp.maximum(episodes, 1),
                "charts/terminations": dev.sum(jnp.sum(traj["terminal"])),
                "replay/model_size": dev.sum(ts.model_replay.size),
                "replay/model_eligible": dev.sum(jnp.sum(replay_eligible(ts.model_replay, args.n_max))),
                "replay/policy_size": dev.sum(ts.policy_replay.size),
                "replay/policy_eligible": dev.sum(jnp.sum(replay_eligible(ts.policy_replay, args.m_max))),
            }
        )
        for i, t in enumerate(tasks):
            metrics[f"task/{t}_return"] = returns[i] / jnp.maximum(episodes, 1)
            metrics[f"task/{t}_step_reward"] = step_rewards[i] / (N * T)
        return ts, metrics

    if args.num_seeds > 1:  # S independent learners: every leaf gains a leading seed axis
        init, iteration = jax.vmap(init), jax.vmap(iteration)  # init then takes the seeds' keys [S, 2]
    layer = parallel.data_parallel(init, iteration, SHARDED_FIELDS, D)
    fns = (model_step, policy_step, model_sample, policy_sample, model_update, policy_update)
    return Learner(layer.init, layer.iteration, *fns, D, layer.sharding, layer.distribute)


# Split over devices along their leading axis (`common.parallel`); the other fields are replicated.
# Each device runs N/D actors, holds 1/D of each replay and samples B/D items per step; the averaged
# gradients are one step on the concatenated batch (every loss is a mean over it). An update runs
# only when every shard holds >= B/D eligible items.
SHARDED_FIELDS = ("env_state", "ep_return", "ep_length", "model_replay", "policy_replay")


# ==== Training loop ====
def validate_args(args: Args) -> None:
    """Raise a one-line ValueError for settings that cannot run."""
    common.check_flags(
        args,
        positive="num_envs traj_len model_replay_size policy_replay_size n_max m_max batch_size total_episodes "
        "num_action_samples target_update_period snapshot_every_episodes eval_rollouts samples_per_insert model_lr "
        "policy_lr critic_lr dual_lr eta_r epsilon epsilon_mean epsilon_stddev policy_init_scale num_seeds "
        "episode_length".split(),
        non_negative="max_iterations checkpoint_every checkpoint_every_s stop_after_s eval_snapshot_chunk "
        "eval_every_snapshots policy_steps_ratio behaviour_novelty_threshold num_devices".split(),
        unit_interval=["discount", "retrace_lambda"],
    )
    common.check_fits(args, "model_replay_size", "batch_size", "num_envs")
    common.check_fits(args, "policy_replay_size", "batch_size")
    split = ("num_envs", "batch_size", "model_replay_size", "policy_replay_size")
    parallel.check_devices(args.num_devices, {common.flag(name): getattr(args, name) for name in split}, args.num_seeds)
    common.check_track(args)


# Fields of `Args` that do not change the compiled computation (logging, saving, run length).
NOT_COMPUTATION = (*common.NOT_COMPUTATION, *RUN_LENGTH_FLAGS, *EVAL_FLAGS, "snapshot_every_episodes")


@common.cached_per_computation(NOT_COMPUTATION)
def _get_learner(args: Args):
    env = common.make_env(args)
    return env, make_learner(args, env)


def get_learner(args: Args):
    """(env, Learner) for `args`, reused across runs of one process with the same computation."""
    return _get_learner(dataclasses.replace(args, num_devices=parallel.num_devices(args.num_devices)))


def evaluate_run(run_dir: str, args: Args) -> dict:
    """Evaluate a run's whole bank into run_dir: timeline.csv/png, behaviour.csv, behaviour_map.png, videos."""
    bank = common.load_bank(os.path.join(run_dir, "bank"))
    saved = common.config_args(Args, bank.config, os.path.join(run_dir, "bank"), "selmo_mjx.py")
    env, _ = get_learner(dataclasses.replace(saved, num_devices=0))  # the training run's env: its evaluator is reused
    policy_fn, key = common.mean_policy_fn(policy_mean, bank.obs_bounds), jax.random.PRNGKey(saved.seed)
    return common.evaluate_and_film(run_dir, env, bank, policy_fn, key, args, f"SelMo {bank.env}")


def iterations_left(args: Args, episode_length: int, episodes: int, iterations: int) -> int:
    """Iterations to --total-episodes (or --max-iterations) at full-length episodes (tqdm's ETA assumes this one's)."""
    left = math.ceil(max(args.total_episodes - episodes, 0) * episode_length / (args.num_envs * args.traj_len))
    return min(left, max(args.max_iterations - iterations, 0)) if args.max_iterations else left


def ignored(args: Args) -> list[str]:
    """One line for each evaluation or video flag given that this run does not read."""
    video = ("video_at_episodes", "video_best_on")
    if not args.evaluate_at_end:
        unread = ("eval_snapshot_chunk", "capture_video", *video, "behaviour_novelty_threshold")
        return common.ignored_flags(args, unread, "--no-evaluate-at-end skips the end-of-run evaluation")
    return [] if args.capture_video else common.ignored_flags(args, video, "they choose what --capture-video films")


def train(args: Args, progress: bool = True) -> str:
    """Run (or resume) a SelMo experiment; returns the (first seed's) run directory. --num-seeds S runs
    side by side, one run directory, bank and checkpoint each, until every seed reaches --total-episodes;
    each resumes as a one-seed run. A stop signal checkpoints after this iteration and raises common.Stopped."""
    args, step, meta = common.start_run(args, "selmo_mjx.py", RESUMABLE, validate_args, ignored)
    resuming = step is not None
    if resuming:
        common.bank_check(os.path.join(args.resume, "bank"), meta["bank_count"])
    # The resolved device count goes into config.json: the replay shards fix it for resumes.
    args = dataclasses.replace(args, num_devices=parallel.num_devices(args.num_devices))
    env, learner = get_learner(args)  # unknown env / bad override -> ValueError from envs
    S, seed_args = args.num_seeds, common.per_seed(args)  # each seed as a run of its own: config, bank
    run_dirs = [args.resume] if resuming else common.new_run_dirs(args, seed_args)
    banks = [os.path.join(d, "bank") for d in run_dirs]
    # Seed i's TrainState as a one-seed run of that seed holds it (what its checkpoint and bank take).
    one_seed = (lambda ts, i: ts) if S == 1 else (lambda ts, i: jax.tree.map(lambda x: x[i], ts))  # noqa: E731
    # Committed to the device(s) like a restored state, so a resumed run hits the same compiled code.
    keys = [jax.random.PRNGKey(a.seed) for a in seed_args]
    ts = jax.device_put(learner.init(keys[0] if S == 1 else jnp.stack(keys)), learner.sharding)
    host = dict(iteration=0, episodes=0, env_steps=0, wall_time=0.0, bank_count=0, last_snapshot_episodes=-1)
    hosts = [dict(host) for _ in run_dirs]
    if resuming:
        ts, hosts[0] = common.restore_checkpoint(args.resume, ts, "selmo_mjx.py", step)
        common.bank_truncate(banks[0], hosts[0]["bank_count"])  # drop snapshots taken after that checkpoint
        common.write_run_config(args.resume, args)  # with the flags this resume changed, for the next one
    else:
        version = common.code_version(__file__)
        for path, a in zip(banks, seed_args):
            common.bank_create(path, args.env, env.observation_bounds, common.run_config(a), version)

    with common.session(seed_args, run_dirs, "selmo_mjx.py", resuming, progress) as run:
        # What an iteration takes, for eta_max and a stop signal's line: on a CPU the estimate until an
        # iteration that ran the learner reports (a small run's first ones wait for data).
        cpu = jax.default_backend() == "cpu"
        estimate = run.iteration_s = S * cpu_iteration_s(args) if cpu else None
        if progress:  # on a CPU an iteration is minutes: say how many before the first
            print(f"run director{'y' if S == 1 else 'ies'}: {', '.join(run_dirs)}", flush=True)
            if cpu:
                print(cpu_expectation(args, env.episode_length, hosts[0]["iteration"], hosts[0]["episodes"]))
        k_model, k_policy = learner_steps(args)
        size = f"{args.num_envs} actors x {args.traj_len} steps, {k_model} model + {k_policy} policy steps"
        what = f"one iteration ({size if S == 1 else f'{S} seeds, each {size}'})"
        iteration_fn = run.compiled(learner.iteration, ts, step=hosts[0]["iteration"], what=what)

        policy_fn = common.mean_policy_fn(policy_mean, env.observation_bounds)

        def snapshot(ts, i):
            host = hosts[i]
            params = jax.tree.map(lambda x: np.asarray(x)[None], jax.device_get(one_seed(ts, i).policy_params))
            host["bank_count"] = common.bank_append(banks[i], params, [host["episodes"]], [host["wall_time"]])
            host["last_snapshot_episodes"] = host["episodes"]
            if args.eval_every_snapshots and (host["bank_count"] - 1) % args.eval_every_snapshots == 0:
                scalars = common.timeline_scalars(env, policy_fn, params, keys[i], args.eval_rollouts)
                run.add_scalars(i, scalars, host["episodes"])

        def episodes_done() -> int:  # the bar's count: every seed's episodes, each up to --total-episodes
            return sum(min(h["episodes"], args.total_episodes) for h in hosts)

        def finished() -> bool:
            return min(h["episodes"] for h in hosts) >= args.total_episodes or 0 < args.max_iterations <= it

        def done() -> bool:
            return finished() or 0 < args.stop_after_s <= time.time() - t_invocation or bool(run.stop_signal())

        # The bar shows at once what runs until the first iteration reports (minutes on a CPU).
        bar = run.progress_bar(S * args.total_episodes, episodes_done(), unit="ep")
        if hosts[0]["last_snapshot_episodes"] < 0 and not run.stop_signal():  # a resume takes it
            bar.set_postfix_str(f"{'evaluating' if args.eval_every_snapshots else 'saving'} the initial policy")
            for i in range(S):
                snapshot(ts, i)  # the initial policy: episode 0 of every emergence timeline
        t_invocation, start_iteration = time.time(), hosts[0]["iteration"]
        it, learned_s = start_iteration, []  # the seconds of the iterations that ran the learner
        bar.set_postfix_str(f"iteration {it + 1} running")
        run.started = True
        while not done():
            t_start = time.time()
            ts, all_metrics = iteration_fn(ts)
            all_metrics = jax.device_get(all_metrics)  # the one host round trip of an iteration
            dt = time.time() - t_start
            for i, host in enumerate(hosts):
                metrics = all_metrics if S == 1 else {k: v[i] for k, v in all_metrics.items()}
                it, _ = common.count_iteration(host, args.num_envs * args.traj_len, dt)
                host["episodes"] += int(round(float(metrics["charts/episodes_this_iter"])))
                metrics.update({"charts/episodes": host["episodes"], "charts/env_steps": host["env_steps"]})
                run.add_scalars(i, metrics, it)
                every = args.snapshot_every_episodes
                if host["episodes"] // every > max(host["last_snapshot_episodes"], 0) // every:
                    snapshot(ts, i)
            # Each learner's own rate (their sum is neither one's), of the whole process (all seeds).
            updates = {k: float(np.sum(all_metrics[f"perf/{k}"])) for k in ("model_updates", "policy_updates")}
            run.log_perf(it, dt, S * args.num_envs * args.traj_len, **updates)
            if run.checkpoint_due(it) and not done():
                run.checkpoint(it, ((one_seed(ts, i), hosts[i]) for i in range(S)))
            bar.update(episodes_done() - bar.n)
            learned_s += [dt] if updates["model_updates"] else []
            run.iteration_s = sum(learned_s) / len(learned_s) if learned_s else estimate or dt
            left = iterations_left(args, env.episode_length, min(h["episodes"] for h in hosts), it)
            seed0 = {k: float(np.ravel(v)[0]) for k, v in all_metrics.items()}  # the bar's metrics are seed 0's
            ups = f"{updates['model_updates'] / dt:.0f}+{updates['policy_updates'] / dt:.0f}"
            sps, eta = S * args.num_envs * args.traj_len / dt, bar.format_interval(left * run.iteration_s)
            bar.set_postfix_str(
                f"it={it}, ep_len={seed0['charts/episode_length']:.0f}, r_cur={seed0['curiosity/reward_mean']:.3f}, "
                f"sps={sps:.0f}, ups={ups}, eta_max={eta}"
            )
        if it != start_iteration or not resuming:
            run.checkpoint(it, ((one_seed(ts, i), hosts[i]) for i in range(S)))
    run.raise_if_stopped(it)
    if args.evaluate_at_end and finished():  # a --stop-after-s chunk of a longer run is not the end
        for run_dir, a in zip(run_dirs, seed_args):
            evaluate_run(run_dir, a)
    return run_dirs[0]


def cpu_iteration_s(args: Args) -> float:
    """What an iteration of `args` takes on 2 CPU cores (`common.cpu_iteration_s`)."""
    k_model, k_policy = learner_steps(args)
    replays = [(k_model, args.model_replay_size), (k_policy, args.policy_replay_size)]
    return common.cpu_iteration_s(args.env, args.num_envs, args.traj_len, args.batch_size, replays)


def cpu_expectation(args: Args, episode_length: int, iterations_done: int = 0, episodes_done: int = 0) -> str:
    """The two lines printed before compiling on a CPU (`common.cpu_expectation`)."""
    left = iterations_left(args, episode_length, episodes_done, iterations_done)
    quick_s = cpu_iteration_s(Args(env=args.env, **common.quick_look(args.env)))
    return common.cpu_expectation("selmo_mjx.py", args.env, args.num_envs, left, cpu_iteration_s(args), quick_s)


def main(argv: Optional[Sequence[str]] = None) -> None:
    """The command line (`parse_args`): a run, its resume, or --evaluate; bad input, a full disk or a
    stop signal end it with one line (`common.run_command`)."""

    def run() -> Optional[str]:
        args = parse_args(argv)
        if args.gpu_command_buffers == "loops":  # read when JAX makes its GPU client, after this
            envs.add_xla_flag("--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL")
        common.prepare_capture(args.capture_video)
        if args.evaluate is None:
            return train(args)
        unused = [f.name for f in dataclasses.fields(Args) if f.name not in EVAL_FLAGS]
        why = "--evaluate evaluates the bank with the run's own config"
        common.print_ignored("selmo_mjx.py", lambda: common.ignored_flags(args, unused, why))
        validate_args(args)
        evaluate_run(args.evaluate, args)

    run_dir = common.run_command("selmo_mjx.py", run)
    if run_dir is not None:
        print(f"run directory: {run_dir}")


if __name__ == "__main__":
    main()
