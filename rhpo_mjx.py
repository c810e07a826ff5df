"""RHPO on MJX with frozen SelMo snapshots as auxiliary skills (paper "Utilisation of Emergent
Behaviour", Fig 5; Wulfmeier et al. 2019, "Regularized Hierarchical Policy Optimization").

    python rhpo_mjx.py --bank runs/jaco__selmo__1__1700000000 --phase mid      # 5 mid snapshots
    python rhpo_mjx.py --bank runs/jaco__selmo__1__1700000000 --phase auto     # 5 distinct behaviours
    python rhpo_mjx.py --phase none --num-seeds 5                              # no skills, seeds 1-5

The policy is a mixture pi(a|s) = sum_c w_c(s) N(a; mu_c(s), sigma_c(s)) under a high-level
categorical w(s). Component 0 is trained (SelMo's policy architecture); components 1..K are K =
--num-skills frozen bank snapshots (`load_skills`: drawn from a phase's interval, or with --phase
auto the K that cover the behaviour map), outside every gradient. --phase none: plain MPO.

One jitted `iteration` (state donated, vmapped over --num-seeds) collects T steps in all envs with
the mixture into one FIFO replay and runs K learner steps (`make_learner_step`): Retrace targets,
the E-step on target-mixture actions, and acme's decoupled M-step over the mixture with a KL bound
on the categorical (`rhpo_policy_loss`). The MPO, Retrace and Gaussian pieces copy selmo_mjx.py's
(tests/test_mpo_copies.py). Evaluations write the learning-curve CSV that Fig 5 plots.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from typing import Any, Literal, NamedTuple, Optional, Sequence

import common
from common.skills import phase_interval, stack_skills


# ==== Config ====
@dataclasses.dataclass
class Args(common.RunArgs):  # the run, checkpoint and evaluation flags the three scripts share, then RHPO's
    exp_name: Optional[str] = None
    """Name of the experiment, part of the run directory; None = f"rhpo_{phase}"."""
    checkpoint_every: int = 25
    """Iterations between full-state checkpoints (0: only at the end)."""
    num_seeds: int = 1
    """Train seeds seed .. seed+num_seeds-1 side by side in one process, one run directory each (README, "seeds")."""
    # -- skills --
    bank: Optional[str] = None
    """SelMo snapshot bank: a selmo_mjx.py run directory, its bank/ folder or manifest.json (not with --phase none)."""
    phase: Literal["early", "mid", "late", "auto", "none"] = "mid"
    """Interval of the bank the K skills are drawn from; auto = its K most distinct behaviours; none = no skills (plain MPO)."""
    early: tuple[int, int] = (0, 10_000)
    """Episode interval [lo, hi) of the early phase (paper: up to 10K episodes)."""
    mid: tuple[int, int] = (10_000, 20_000)
    """Episode interval [lo, hi) of the mid phase (paper: 10K-20K)."""
    late: tuple[int, int] = (20_000, 30_000)
    """Episode interval [lo, hi) of the late phase (paper: 20K-30K)."""
    num_skills: int = 5
    """K frozen snapshots, drawn uniformly without replacement from the interval (paper: 5)."""
    skill_seed: Optional[int] = None
    """Seed of the snapshot draw; None = --seed (each seed of a study gets its own 5 skills; auto draws nothing)."""
    allow_partial_interval: bool = False
    """Accept a bank whose last snapshot lies before the interval's end (draw from what exists)."""
    # -- environment --
    env: str = "jaco"
    """Environment name for envs.make; must match the bank's env."""
    task: str = "lift_red"
    """Task reward (a key of state.metrics) that is learned and evaluated."""
    episode_length: Optional[int] = None
    """Override of the env's episode length in control steps (None: env default, JACO 400)."""
    num_envs: int = 1024
    """Parallel actors (the same as sacx_mjx.py's default, so curves share an x axis)."""
    total_env_steps: int = 20_000_000
    """Env steps (all actors together) to collect; 2e7 = 5e4 JACO episodes (as sacx_mjx.py)."""
    # -- replay --
    traj_len: int = 50
    """T: transitions per stored trajectory (paper: 50)."""
    replay_size: int = 50_000
    """Trajectories in the FIFO replay (paper: 5e4)."""
    batch_size: int = 64
    """Trajectories per learner step (paper: 64)."""
    max_samples_per_traj: int = 32
    """A trajectory is sampled at most this many times (paper: m_max = 32)."""
    samples_per_insert: float = 32.0
    """Each inserted trajectory is drawn about this many times (`learner_steps`)."""
    learning_starts: int = 1000
    """Trajectories in the replay before the learner runs (never learn on a starved replay)."""
    # -- networks --
    policy_hidden: tuple[int, ...] = (256, 256, 128)
    """Trainable component's torso, SelMo's policy architecture [256, elu, 256, elu, 128, elu]."""
    high_level_hidden: tuple[int, ...] = (256, 256)
    """Categorical high level's own MLP (elu) on the normalised observation."""
    critic_hidden: tuple[int, ...] = (512, 512, 256)
    """Critic [tanh(input), 512, elu, 512, elu, 256, elu, 1], SelMo's (README, "last hidden layer")."""
    policy_init_scale: float = 0.7
    """Initial stddev of the trainable component (acme: 0.7)."""
    policy_min_scale: float = 1e-6
    """Floor of its stddev (acme: 1e-6)."""
    # -- MPO / RHPO (acme defaults unless noted) --
    policy_lr: float = 3e-4
    """Adam step size of high level + trainable component (paper: 3e-4)."""
    critic_lr: float = 3e-4
    """Adam step size of the critic (paper: 3e-4)."""
    dual_lr: float = 1e-2
    """Adam step size of the Lagrange multipliers (acme: 1e-2)."""
    grad_norm_clip: float = 40.0
    """Global gradient-norm clip of each optimiser (acme: 40)."""
    discount: float = 0.99
    """Discount gamma (acme: 0.99)."""
    retrace_lambda: float = 0.95
    """Retrace lambda (acme: 0.95)."""
    num_action_samples: int = 20
    """Actions per state from the target mixture for the E-step and for V(s') (acme: 20)."""
    epsilon: float = 0.1
    """KL bound of the non-parametric E-step policy (acme: 0.1)."""
    epsilon_mean: float = 0.0025
    """KL bound on the trainable component's mean, per action dimension (acme: 0.0025)."""
    epsilon_stddev: float = 1e-5
    """KL bound on the trainable component's stddev, per action dimension (acme: 1e-6; README, "MPO stddev dual")."""
    epsilon_categorical: float = 1e-4
    """KL bound on the categorical high level, KL(w_target(s) || w(s)); small on purpose (`rhpo_policy_loss`)."""
    init_log_temperature: float = 10.0
    """Initial temperature dual, softplus space (acme: 10)."""
    init_log_alpha_mean: float = 10.0
    """Initial mean-KL dual, softplus space (acme: 10)."""
    init_log_alpha_stddev: float = 10.0
    """Initial stddev-KL dual, softplus space (acme: 1000, which Adam at dual_lr needs ~1e5 steps to move)."""
    init_log_alpha_categorical: float = 10.0
    """Initial categorical-KL dual, softplus space (as the mean dual)."""
    action_penalization: bool = True
    """MO-MPO penalty on sampled actions outside [-1, 1] (acme default)."""
    epsilon_penalty: float = 0.001
    """KL bound of the action-penalty objective (acme: 0.001)."""
    target_update_period: int = 100
    """Learner steps between hard target-network copies (acme: 100)."""
    # -- evaluation --
    eval_every: int = 200_000
    """Env steps between evaluations, at each multiple (SAC-X's spacing; about 4 iterations at 1024 envs x 50 steps); also after the first and the last iteration."""
    eval_policy: Literal["argmax_component", "mixture_mean"] = "argmax_component"
    """Evaluation action: the mean of the most likely component, or the mixture mean (`deterministic_action`)."""


# What --resume takes from the command line; every other flag keeps the run's value.
RESUMABLE = ("total_env_steps", *common.RUN_FLAGS)
# Fields that change nothing a jitted function computes (run bookkeeping, skill choice).
NOT_COMPUTATION = (
    *common.NOT_COMPUTATION,
    *"total_env_steps bank phase early mid late skill_seed allow_partial_interval eval_every eval_rollouts".split(),
)


def parse_args(argv: Optional[Sequence[str]] = None) -> Args:
    """The Args of `argv` (default sys.argv); with --resume RUN, RUN's config but the RESUMABLE flags given."""
    return common.parse_args(Args, argv, "rhpo_mjx.py", RESUMABLE)


if __name__ == "__main__" and {"-h", "--help"} & set(sys.argv[1:]):
    parse_args()  # prints the help and exits before JAX and MJX load, which takes seconds

# envs goes first: it turns off XLA's CPU fusion emitters, which slow MJX hundreds of times, before JAX loads.
import envs  # noqa: E402
import flax.linen as nn  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402


# ==== Networks and the mixture ====
def normalize_obs(obs: jax.Array, low: jax.Array, high: jax.Array) -> jax.Array:
    """Fixed-bounds map of observations into [-1, 1], clipped (SelMo's normaliser)."""
    low, high = jnp.asarray(low), jnp.asarray(high)
    return jnp.clip(2.0 * (obs - low) / (high - low) - 1.0, -1.0, 1.0)


_small_init = nn.initializers.variance_scaling(1e-4, "fan_in", "truncated_normal")


def elu_torso(x, hidden: Sequence[int]):
    """Dense layers `hidden_i` of widths `hidden`, each followed by elu (inside a compact module)."""
    for i, h in enumerate(hidden):
        x = nn.elu(nn.Dense(h, name=f"hidden_{i}")(x))
    return x


class Policy(nn.Module):
    """SelMo's Gaussian policy: [256, elu, 256, elu, 128, elu] torso, mean and softplus-stddev heads.
    The trainable component, and the network of every frozen snapshot (same layer names)."""

    action_size: int
    hidden: Sequence[int] = (256, 256, 128)
    init_scale: float = 0.7
    min_scale: float = 1e-6

    @nn.compact
    def __call__(self, obs):
        x = elu_torso(obs, self.hidden)
        mean = nn.Dense(self.action_size, kernel_init=_small_init, name="mean")(x)
        raw = nn.Dense(self.action_size, kernel_init=_small_init, name="stddev")(x)
        std = jax.nn.softplus(raw) * (self.init_scale / jax.nn.softplus(0.0)) + self.min_scale
        return mean, std


def snapshot_apply(params, obs, obs_bounds, init_scale: float, min_scale: float):
    """(mean, stddev) of one SelMo snapshot at RAW observations, normalised with its bank's bounds;
    the layer sizes are read from `params`."""
    p = params["params"]
    hidden = tuple(int(p[f"hidden_{i}"]["kernel"].shape[-1]) for i in range(len(p) - 2))
    module = Policy(int(p["mean"]["kernel"].shape[-1]), hidden, init_scale, min_scale)
    return module.apply(params, normalize_obs(obs, *obs_bounds))


class HighLevel(nn.Module):
    """Categorical over the K + 1 components: MLP (elu) -> logits, near-uniform at init."""

    num_components: int
    hidden: Sequence[int] = (256, 256)

    @nn.compact
    def __call__(self, obs_n):
        x = elu_torso(obs_n, self.hidden)
        return nn.Dense(self.num_components, kernel_init=_small_init, name="logits")(x)


class Critic(nn.Module):
    """Q: [tanh(input), 512, elu, 512, elu, 256, elu, 1] on (normalised obs, clipped action), as selmo_mjx's."""

    hidden: Sequence[int] = (512, 512, 256)

    @nn.compact
    def __call__(self, obs_n, action):
        x = elu_torso(jnp.tanh(jnp.concatenate([obs_n, jnp.clip(action, -1.0, 1.0)], axis=-1)), self.hidden)
        return nn.Dense(1, kernel_init=nn.initializers.truncated_normal(0.01), name="q")(x)[..., 0]


def mixture_log_prob(action, logits, means, stds):
    """log sum_c softmax(logits)_c N(action; means_c, stds_c).

    action [..., D], logits [..., C], means/stds [..., C, D] -> [...]."""
    comp = gaussian_log_prob(action[..., None, :], means, stds)  # [..., C]
    return jax.scipy.special.logsumexp(jax.nn.log_softmax(logits, axis=-1) + comp, axis=-1)


def mixture_sample(key, logits, means, stds):
    """(action [..., D], component [...]): c ~ Cat(softmax(logits)), then a ~ N(means_c, stds_c)."""
    k_c, k_a = jax.random.split(key)
    c = jax.random.categorical(k_c, logits, axis=-1)
    pick = lambda x: jnp.take_along_axis(x, c[..., None, None], axis=-2)[..., 0, :]  # noqa: E731
    mean, std = pick(means), pick(stds)
    return mean + std * jax.random.normal(k_a, mean.shape), c


class Spec(NamedTuple):
    """What the compiled functions depend on besides Args: sizes and the skills' run constants."""

    obs_size: int
    act_size: int
    obs_low: tuple
    obs_high: tuple
    num_skills: int
    skill_obs_low: tuple
    skill_obs_high: tuple
    skill_init_scale: float
    skill_min_scale: float
    skill_shapes: tuple  # param shapes of one snapshot (flattened), for the cache key
    episode_length: int  # >= traj_len: V(s') can share the E-step's rows (value_rows)


class Nets(NamedTuple):
    high: HighLevel
    comp: Policy
    critic: Critic
    norm: Any  # raw obs -> [-1, 1]
    skills: Any  # (frozen params, raw obs [..., obs]) -> (means, stds) [..., K, D], or None


def make_nets(args: Args, spec: Spec) -> Nets:
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    low, high = f32(spec.obs_low), f32(spec.obs_high)
    skill_bounds = (f32(spec.skill_obs_low), f32(spec.skill_obs_high))

    def skills(frozen, obs):
        one = lambda p: snapshot_apply(p, obs, skill_bounds, spec.skill_init_scale, spec.skill_min_scale)  # noqa: E731
        means, stds = jax.vmap(one)(jax.lax.stop_gradient(frozen))  # [K, ..., D]
        return jax.lax.stop_gradient((jnp.moveaxis(means, 0, -2), jnp.moveaxis(stds, 0, -2)))

    high_level = HighLevel(spec.num_skills + 1, tuple(args.high_level_hidden))
    comp = Policy(spec.act_size, tuple(args.policy_hidden), args.policy_init_scale, args.policy_min_scale)
    norm = lambda o: normalize_obs(o, low, high)  # noqa: E731
    return Nets(high_level, comp, Critic(tuple(args.critic_hidden)), norm, skills if spec.num_skills else None)


def mixture(nets: Nets, params, frozen, obs):
    """(logits [..., C], means [..., C, D], stds [..., C, D]) at raw obs; component 0 is trainable."""
    x = nets.norm(obs)
    logits = nets.high.apply(params["high"], x)
    mean0, std0 = nets.comp.apply(params["comp"], x)
    means, stds = mean0[..., None, :], std0[..., None, :]
    if nets.skills is not None:
        f_mean, f_std = nets.skills(frozen, obs)
        means, stds = jnp.concatenate([means, f_mean], -2), jnp.concatenate([stds, f_std], -2)
    return logits, means, stds


def deterministic_action(logits, means, stds, how: str):
    """The evaluation action of a mixture, clipped to [-1, 1]: the mean of the component the high
    level rates most likely (argmax_component: a skill's mean stays a skill's action), or the
    mixture mean sum_c w_c mu_c (mixture_mean: blends skills into actions none of them takes)."""
    if how == "mixture_mean":
        a = jnp.sum(jax.nn.softmax(logits, -1)[..., None] * means, axis=-2)
    else:
        c = jnp.argmax(logits, axis=-1)
        a = jnp.take_along_axis(means, c[..., None, None], axis=-2)[..., 0, :]
    return jnp.clip(a, -1.0, 1.0)


# ==== Losses: Gaussian math, Retrace, MPO (copies of selmo_mjx.py's: tests/test_mpo_copies.py), RHPO M-step ====
def gaussian_log_prob(x, mean, std):
    """Log density of a diagonal Gaussian: the per-dimension terms summed over the last axis."""
    return jnp.sum(-0.5 * jnp.square((x - mean) / std) - jnp.log(std) - 0.5 * jnp.log(2.0 * jnp.pi), axis=-1)


def gaussian_kl(mean_p, std_p, mean_q, std_q):
    """Per-dimension KL(N(mean_p, std_p) || N(mean_q, std_q))."""
    return jnp.log(std_q / std_p) + (jnp.square(std_p) + jnp.square(mean_p - mean_q)) / (2.0 * jnp.square(std_q)) - 0.5


def retrace_targets(reward, terminal, episode_end, q_taken, v_next, c, discount):
    """Retrace Q targets of one trajectory (all inputs [T]), as a parallel scan (see selmo_mjx.py):
    G_t = r_t + g (1 - term_t) [V(s'_t) + (1 - end_t) c_{t+1} (G_{t+1} - Q(s_{t+1}, a_{t+1}))]."""
    shift = lambda x: jnp.concatenate([x[1:], jnp.zeros_like(x[:1])])  # noqa: E731  (x_{t+1}, 0 at T)
    keep = discount * (1.0 - terminal)
    b = keep * (1.0 - episode_end) * shift(c)
    a = reward + keep * v_next - b * shift(q_taken)

    def compose(later, earlier):  # (f_t o f_{t+1} o ...)(x) = a + b x
        return earlier[0] + earlier[1] * later[0], earlier[1] * later[1]

    return jax.lax.associative_scan(compose, (a, b), reverse=True)[0]


def trace_coefficients(log_rho, retrace_lambda: float):
    """Retrace's truncated importance weights c = lambda * min(1, pi(a|s) / mu(a|s))."""
    return retrace_lambda * jnp.minimum(1.0, jnp.exp(log_rho))


def value_rows(obs, next_obs, truncation, one_truncation_per_trajectory: bool):
    """The states ([B, R, O]) where the target mixture and critic are evaluated, and the row of
    each s'_t ([B, T]): s_0..s_{T-1}, then s'_{T-1} and the true last observation of a truncation
    (R = T + 2, enough when at most one time limit falls in a trajectory), else every s'_t (R = 2T)."""
    B, T = truncation.shape
    if not one_truncation_per_trajectory:
        return jnp.concatenate([obs, next_obs], axis=1), jnp.broadcast_to(T + jnp.arange(T), (B, T))
    tau = jnp.argmax(truncation, axis=1)  # the truncated step (0 if none: then its row is unused)
    extra = jnp.stack([next_obs[:, T - 1], next_obs[jnp.arange(B), tau]], axis=1)
    shifted = jnp.minimum(jnp.arange(T) + 1, T)  # s'_t = s_{t+1}; s'_{T-1} in row T
    rows = jnp.where(truncation > 0, T + 1, shifted[None, :])
    return jnp.concatenate([obs, extra], axis=1), rows


_MPO_EPS = 1e-8
_MIN_LOG_DUAL = -18.0


def dual_value(x):
    """A dual variable (temperature or KL multiplier) from its unconstrained parameter."""
    return jax.nn.softplus(x) + _MPO_EPS


def clip_duals(duals):
    return jax.tree.map(lambda x: jnp.maximum(x, _MIN_LOG_DUAL), duals)


def e_step_weights_and_temperature_loss(q_values, epsilon: float, temperature):
    """Non-parametric E-step: weights softmax(Q / eta) over the M samples ([M, X]) and the
    temperature dual eta * (epsilon + mean_S log mean_N exp(Q / eta))."""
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


class Duals(NamedTuple):
    """Lagrange multipliers, softplus space."""

    log_temperature: jax.Array  # [1]  E-step
    log_alpha_mean: jax.Array  # [D]  trainable component's mean KL, per dimension
    log_alpha_stddev: jax.Array  # [D]  trainable component's stddev KL, per dimension
    log_alpha_categorical: jax.Array  # [1]  categorical KL
    log_penalty_temperature: jax.Array  # [1]  MO-MPO action penalty


def init_duals(args: Args, act_size: int) -> Duals:
    f = lambda v, n: jnp.full((n,), v, jnp.float32)  # noqa: E731
    return Duals(
        f(args.init_log_temperature, 1),
        f(args.init_log_alpha_mean, act_size),
        f(args.init_log_alpha_stddev, act_size),
        f(args.init_log_alpha_categorical, 1),
        f(args.init_log_temperature, 1),
    )


def rhpo_policy_loss(
    duals, online_logits, target_logits, o_mean, o_std, t_mean, t_std, skill_means, skill_stds, actions, q_values, args
):
    """RHPO M-step + duals on X states.

    The categorical's bound epsilon_categorical (1e-4) is small on purpose: before the critic is
    informative the E-step weights are noise, and a categorical that moves fast collapses onto
    whichever component the noise favoured; a component whose weight is ~0 is never sampled in the
    E-step again and cannot win weight back. The bound is relative to the target policy (copied
    every 100 learner steps), so one period moves w by a Fisher-Rao length of about sqrt(2 * 1e-4)
    = 0.014, while uniform-over-6 to one-hot is 2 arccos(6^-1/2) = 2.3 long: >= ~160 periods = 16K
    learner steps = ~1.6M env steps at 1024 envs (8% of the default run). (A choice; the SelMo
    paper gives no RHPO bounds.)

    logits [X, C]; o_*/t_* the trainable component online/target [X, D]; skill_* the frozen
    components [X, K, D] or None; actions from the target mixture [M, X, D]; q_values [M, X] (M action samples per state).
    """
    temperature = dual_value(duals.log_temperature)
    weights, loss_temperature = e_step_weights_and_temperature_loss(q_values, args.epsilon, temperature)
    kl_nonparam = jnp.sum(weights * jnp.log(q_values.shape[0] * weights + 1e-8), axis=0)
    if args.action_penalization:
        cost = -jnp.linalg.norm(actions - jnp.clip(actions, -1.0, 1.0), axis=-1)
        pen_w, pen_loss = e_step_weights_and_temperature_loss(
            cost, args.epsilon_penalty, dual_value(duals.log_penalty_temperature)
        )
        weights, loss_temperature = weights + pen_w, loss_temperature + pen_loss

    skill_lp = None
    if skill_means is not None:  # [M, X, K], the same in all three decoupled terms
        skill_lp = gaussian_log_prob(actions[:, :, None, :], skill_means[None], skill_stds[None])

    def mix_log_prob(logits, mean0, std0):
        lp = gaussian_log_prob(actions, mean0[None], std0[None])[..., None]  # [M, X, 1]
        if skill_lp is not None:
            lp = jnp.concatenate([lp, skill_lp], axis=-1)
        return jax.scipy.special.logsumexp(jax.nn.log_softmax(logits, -1)[None] + lp, axis=-1)  # [M, X]

    def cross_entropy(log_prob):
        return jnp.mean(-jnp.sum(weights * log_prob, axis=0))

    loss_cat = cross_entropy(mix_log_prob(online_logits, t_mean, t_std))
    loss_mean = cross_entropy(mix_log_prob(target_logits, o_mean, t_std))
    loss_std = cross_entropy(mix_log_prob(target_logits, t_mean, o_std))

    log_w_t, log_w_o = jax.nn.log_softmax(target_logits, -1), jax.nn.log_softmax(online_logits, -1)
    kl_cat = jnp.sum(jnp.exp(log_w_t) * (log_w_t - log_w_o), axis=-1, keepdims=True)  # [X, 1]
    kl_mean = gaussian_kl(t_mean, t_std, o_mean, t_std)  # [X, D]
    kl_std = gaussian_kl(t_mean, t_std, t_mean, o_std)
    alpha_cat = dual_value(duals.log_alpha_categorical)
    alpha_mean, alpha_std = dual_value(duals.log_alpha_mean), dual_value(duals.log_alpha_stddev)
    l_kl_cat, l_alpha_cat = kl_penalty_and_dual_loss(kl_cat, alpha_cat, args.epsilon_categorical)
    l_kl_mean, l_alpha_mean = kl_penalty_and_dual_loss(kl_mean, alpha_mean, args.epsilon_mean)
    l_kl_std, l_alpha_std = kl_penalty_and_dual_loss(kl_std, alpha_std, args.epsilon_stddev)
    loss_policy = loss_cat + loss_mean + loss_std
    loss = loss_policy + l_kl_cat + l_kl_mean + l_kl_std + l_alpha_cat + l_alpha_mean + l_alpha_std + loss_temperature
    w = jnp.exp(log_w_o)
    stats = {
        "mpo/temperature": jnp.mean(temperature),
        "mpo/alpha_mean": jnp.mean(alpha_mean),
        "mpo/alpha_stddev": jnp.mean(alpha_std),
        "mpo/alpha_categorical": jnp.mean(alpha_cat),
        "mpo/kl_nonparametric_rel": jnp.mean(kl_nonparam) / args.epsilon,
        "mpo/kl_mean_rel": jnp.mean(kl_mean) / args.epsilon_mean,
        "mpo/kl_stddev_rel": jnp.mean(kl_std) / args.epsilon_stddev,
        "mpo/kl_categorical_rel": jnp.mean(kl_cat) / args.epsilon_categorical,
        "mpo/task_component_stddev": jnp.mean(o_std),
        "mpo/q_min": jnp.mean(jnp.min(q_values, axis=0)),
        "mpo/q_max": jnp.mean(jnp.max(q_values, axis=0)),
        "losses/policy_loss": loss_policy,
        "mixture/entropy": -jnp.mean(jnp.sum(w * log_w_o, -1)),
    }
    for c in range(w.shape[-1]):
        stats[f"mixture/weight_{'task' if c == 0 else f'skill{c}'}"] = jnp.mean(w[:, c])
    return loss, stats


# ==== Replay: FIFO ring of whole trajectories with per-item sample counters ====
class Replay(NamedTuple):
    data: dict  # name -> [capacity, T, ...]
    count: jax.Array  # [capacity] times sampled
    size: jax.Array  # () items held
    ptr: jax.Array  # () next write slot


def replay_init(capacity: int, example: dict) -> Replay:
    data = {k: jnp.zeros((capacity,) + v.shape, v.dtype) for k, v in example.items()}
    z = jnp.zeros((), jnp.int32)
    return Replay(data, jnp.zeros((capacity,), jnp.int32), z, z)


def replay_insert(replay: Replay, items: dict) -> Replay:
    """Write N trajectories at the ring pointer; the oldest are evicted first; counters reset."""
    cap, n = replay.count.shape[0], next(iter(items.values())).shape[0]
    slots = (replay.ptr + jnp.arange(n)) % cap
    data = {k: replay.data[k].at[slots].set(items[k]) for k in replay.data}
    return Replay(data, replay.count.at[slots].set(0), jnp.minimum(replay.size + n, cap), (replay.ptr + n) % cap)


def replay_eligible(replay: Replay, max_samples: int):
    return (jnp.arange(replay.count.shape[0]) < replay.size) & (replay.count < max_samples)


def replay_sample(replay: Replay, key, batch_size: int, max_samples: int):
    """B distinct slots uniform among eligible items (Gumbel top-k) and whether B eligible exist."""
    eligible = replay_eligible(replay, max_samples)
    scores = jnp.where(eligible, jax.random.gumbel(key, eligible.shape), -jnp.inf)
    return jax.lax.top_k(scores, batch_size)[1], jnp.sum(eligible) >= batch_size


# ==== Training state, learner step, the jitted iteration ====
class TrainState(NamedTuple):
    """Every seed's state: leaves lead with the seed axis [S], except `env_state`, whose leaves lead
    with [S * N] (all seeds' envs are one batch, so the auto-reset's skip stays a lax.cond)."""

    env_state: Any
    ep_return: jax.Array  # [S, N] running task return
    params: Any  # {"high", "comp"}: the trainable parts
    target_params: Any
    critic_params: Any
    target_critic_params: Any
    frozen: Any  # stacked snapshot params [K, ...] (never updated), or None
    policy_opt: Any
    critic_opt: Any
    duals: Duals
    dual_opt: Any
    replay: Replay
    learner_steps: jax.Array
    key: jax.Array


def learner_steps(args: Args) -> int:
    """Learner steps per iteration K = round(num_envs * samples_per_insert / batch_size): each of the
    num_envs trajectories an iteration inserts is drawn ~samples_per_insert times, up to its cap."""
    return max(1, round(args.num_envs * args.samples_per_insert / args.batch_size))


def optimizer_step(tx, grads, opt_state, params):
    """(params, opt_state) after one step of the optax transformation `tx`."""
    updates, opt_state = tx.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state


def make_optimizers(args: Args):
    """(policy, critic, dual) optimisers: Adam after global-norm clipping, as in selmo_mjx."""
    clip = optax.clip_by_global_norm(args.grad_norm_clip)
    return (
        optax.chain(clip, optax.adam(args.policy_lr)),
        optax.chain(clip, optax.adam(args.critic_lr)),
        optax.chain(clip, optax.adam(args.dual_lr)),
    )


def init_learner_params(args: Args, spec: Spec, nets: Nets, key):
    """(trainable policy params, critic params, duals) with optimiser states."""
    k_h, k_c, k_q = jax.random.split(key, 3)
    o, a = jnp.zeros((spec.obs_size,)), jnp.zeros((spec.act_size,))
    params = {"high": nets.high.init(k_h, o), "comp": nets.comp.init(k_c, o)}
    return params, nets.critic.init(k_q, o, a), init_duals(args, spec.act_size)


def make_learner_step(args: Args, spec: Spec, nets: Nets):
    """(TrainState, key) -> (TrainState, (ok, stats)): one RHPO + Retrace update on a replay batch,
    skipped (state unchanged) while the replay holds too few eligible trajectories."""
    B, T, M = args.batch_size, args.traj_len, args.num_action_samples  # M action samples per state
    policy_tx, critic_tx, dual_tx = make_optimizers(args)
    one_truncation = spec.episode_length >= T  # two time limits are >= episode_length steps apart
    samples = lambda x: jnp.broadcast_to(x, (M,) + x.shape)  # noqa: E731  (one row per action sample)
    retrace = jax.vmap(retrace_targets, in_axes=(0, 0, 0, 0, 0, 0, None))  # over the B trajectories

    def losses(params, critic_params, duals, ts: TrainState, batch, key):  # ts: the targets and the skills
        BT = B * T
        action = batch["action"].reshape(BT, -1)
        # Target mixture and critic at the E-step's states s_t plus the few next states that
        # are not some s_{t+1} (value_rows): R = T + 2 rows per trajectory, not 2T.
        truncation = batch["done"] * (1.0 - batch["terminal"])
        states, next_rows = value_rows(batch["obs"], batch["next_obs"], truncation, one_truncation)
        R = states.shape[1]
        rows = states.reshape(B * R, -1)
        t_logits, t_means, t_stds = mixture(nets, ts.target_params, ts.frozen, rows)  # [B R, C(, D)]
        sampled = mixture_sample(key, samples(t_logits), samples(t_means), samples(t_stds))[0]  # [M, B R, D]
        rows_n = nets.norm(rows)
        q_sampled = nets.critic.apply(ts.target_critic_params, samples(rows_n), sampled)
        v_next = jnp.take_along_axis(jnp.mean(q_sampled, axis=0).reshape(B, R), next_rows, axis=1)  # [B, T]

        def at_s(x, axis=0):  # the rows of s_0..s_{T-1}: [.., B R, ..] -> [.., B T, ..] along `axis`
            x = x.reshape(x.shape[:axis] + (B, R) + x.shape[axis + 1 :])
            x = jax.lax.slice_in_dim(x, 0, T, axis=axis + 1)
            return x.reshape(x.shape[:axis] + (BT,) + x.shape[axis + 2 :])

        t_logits, t_means, t_stds = at_s(t_logits), at_s(t_means), at_s(t_stds)
        sampled, q_improve = at_s(sampled, axis=1), at_s(q_sampled, axis=1)

        # -- critic: Retrace with the target mixture against the stored behaviour mixture --
        obs_n = at_s(rows_n)
        log_pi = mixture_log_prob(action, t_logits, t_means, t_stds)
        c = trace_coefficients(log_pi - batch["logp"].reshape(-1), args.retrace_lambda)
        q_taken = nets.critic.apply(ts.target_critic_params, obs_n, action).reshape(B, T)
        g = retrace(batch["reward"], batch["terminal"], batch["done"], q_taken, v_next, c.reshape(B, T), args.discount)
        g = jax.lax.stop_gradient(g.reshape(-1))
        q = nets.critic.apply(critic_params, obs_n, action)
        critic_loss = 0.5 * jnp.mean(jnp.square(q - g))

        # -- policy: RHPO on the trainable parts --
        o_logits = nets.high.apply(params["high"], obs_n)
        o_mean, o_std = nets.comp.apply(params["comp"], obs_n)
        skills = (t_means[:, 1:], t_stds[:, 1:]) if spec.num_skills else (None, None)  # the frozen components
        loss, stats = rhpo_policy_loss(
            duals, o_logits, t_logits, o_mean, o_std, t_means[:, 0], t_stds[:, 0], *skills, sampled, q_improve, args
        )
        stats.update({"losses/critic_loss": critic_loss, "critic/q_mean": jnp.mean(q)})
        stats.update({"critic/target_mean": jnp.mean(g), "critic/retrace_c_mean": jnp.mean(c)})
        return loss + critic_loss, stats

    grad_fn = jax.grad(losses, argnums=(0, 1, 2), has_aux=True)

    def step(ts: TrainState, key):
        k_sample, k_loss = jax.random.split(key)
        idx, enough = replay_sample(ts.replay, k_sample, B, args.max_samples_per_traj)
        ok = enough & (ts.replay.size >= min(args.learning_starts, args.replay_size))

        def update(ts):
            batch = {k: v[idx] for k, v in ts.replay.data.items()}
            replay = ts.replay._replace(count=ts.replay.count.at[idx].add(1))
            (g_pi, g_q, g_dual), stats = grad_fn(ts.params, ts.critic_params, ts.duals, ts, batch, k_loss)
            params, policy_opt = optimizer_step(policy_tx, g_pi, ts.policy_opt, ts.params)
            critic_params, critic_opt = optimizer_step(critic_tx, g_q, ts.critic_opt, ts.critic_params)
            duals, dual_opt = optimizer_step(dual_tx, g_dual, ts.dual_opt, ts.duals)
            steps = ts.learner_steps + 1
            copy = lambda new, old: optax.periodic_update(new, old, steps, args.target_update_period)  # noqa: E731
            return ts._replace(
                params=params,
                critic_params=critic_params,
                duals=clip_duals(duals),
                policy_opt=policy_opt,
                critic_opt=critic_opt,
                dual_opt=dual_opt,
                replay=replay,
                learner_steps=steps,
                target_params=copy(params, ts.target_params),
                target_critic_params=copy(critic_params, ts.target_critic_params),
            ), stats

        def skip(ts):
            return ts, jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), jax.eval_shape(update, ts)[1])

        ts, stats = jax.lax.cond(ok, update, skip, ts)
        return ts, (ok, stats)

    return step


class Learner(NamedTuple):
    """The jitted functions of one configuration (`make_learner`)."""

    init: Any  # (keys [S, 2], the seeds' skills [S, K, ...] or None) -> TrainState
    iteration: Any  # TrainState -> (TrainState, metrics [S]) (state donated)
    eval_policy: Any  # ({"params", "frozen"}, one obs) -> action: one object, so the evaluator compiles once
    learner_steps: int  # K per seed and iteration


@common.cached_per_computation(NOT_COMPUTATION)
def get_learner(args: Args, spec: Spec):
    """(env, Learner) of `args` and the skills' `spec`, built once per process for each computation config."""
    env = common.make_env(args)
    if args.task not in env.task_names:
        raise ValueError(f"unknown task {args.task!r} for env {args.env!r}; its tasks: {env.task_names}")
    return env, make_learner(args, env, spec)


def make_learner(args: Args, env, spec: Spec) -> Learner:
    """The jitted functions of `args` with the skills of `spec` on `env` (`get_learner` caches them)."""
    train_env = envs.wrap_for_training(env)
    nets = make_nets(args, spec)
    policy_tx, critic_tx, dual_tx = make_optimizers(args)
    learner_step = make_learner_step(args, spec, nets)
    S, N, T, K = args.num_seeds, args.num_envs, args.traj_len, learner_steps(args)

    def per_seed(x):  # [S * N, ...] -> [S, N, ...]
        return x.reshape((S, N) + x.shape[1:])

    def init_seed(key, frozen) -> TrainState:
        k_env, k_net, key = jax.random.split(key, 3)
        env_state = train_env.reset(jax.random.split(k_env, N))
        params, critic_params, duals = init_learner_params(args, spec, nets, k_net)
        f32 = lambda *s: jnp.zeros((T,) + s, jnp.float32)  # noqa: E731
        traj = dict(obs=f32(spec.obs_size), next_obs=f32(spec.obs_size), action=f32(spec.act_size))  # as `collect`'s
        traj.update({k: f32() for k in ("logp", "reward", "terminal", "done")}, component=jnp.zeros((T,), jnp.int32))
        return TrainState(
            env_state,
            jnp.zeros((N,)),
            params,
            params,
            critic_params,
            critic_params,
            frozen,
            policy_tx.init(params),
            critic_tx.init(critic_params),
            duals,
            dual_tx.init(duals),
            replay_init(args.replay_size, traj),
            jnp.zeros((), jnp.int32),
            key,
        )

    def init(keys, frozen) -> TrainState:
        """keys [S, 2]: one PRNG key per seed; frozen: the seeds' skills stacked [S, K, ...] or None."""
        ts = jax.vmap(init_seed)(keys, frozen)
        return ts._replace(env_state=jax.tree.map(lambda x: x.reshape((S * N,) + x.shape[2:]), ts.env_state))

    def act(params, frozen, obs, key):  # one seed's behaviour mixture on its N observations
        logits, means, stds = mixture(nets, params, frozen, obs)
        action, comp = mixture_sample(key, logits, means, stds)
        return action, comp, mixture_log_prob(action, logits, means, stds)

    def collect(ts: TrainState):
        key, k_steps = jnp.moveaxis(jax.vmap(jax.random.split)(ts.key), 1, 0)  # each [S, 2]
        step_keys = jnp.swapaxes(jax.vmap(lambda k: jax.random.split(k, T))(k_steps), 0, 1)  # [T, S, 2]

        def step(carry, k):
            env_state, ep_ret, finished = carry
            obs = per_seed(env_state.obs)
            action, comp, logp = jax.vmap(act)(ts.params, ts.frozen, obs, k)
            nxt = train_env.step(env_state, jnp.clip(action.reshape((S * N, -1)), -1.0, 1.0))
            done = per_seed(nxt.done.astype(jnp.float32))
            trunc = per_seed(nxt.info["truncation"].astype(jnp.float32))
            reward = per_seed(nxt.metrics[args.task].astype(jnp.float32))
            ep_ret = ep_ret + reward
            finished = jax.tree.map(jnp.add, finished, (jnp.sum(done, axis=1), jnp.sum(ep_ret * done, axis=1)))
            next_obs, terminal = per_seed(nxt.info["obs_before_reset"]), done * (1.0 - trunc)
            tr = dict(obs=obs, action=action, logp=logp, next_obs=next_obs, reward=reward, terminal=terminal, done=done)
            tr["component"] = comp.astype(jnp.int32)
            return (nxt, ep_ret * (1.0 - done), finished), tr

        finished0 = (jnp.zeros((S,)), jnp.zeros((S,)))  # episodes ended, their task returns
        (env_state, ep_ret, finished), traj = jax.lax.scan(step, (ts.env_state, ts.ep_return, finished0), step_keys)
        traj = jax.tree.map(lambda x: jnp.moveaxis(x, 0, 2), traj)  # [T, S, N, ...] -> [S, N, T, ...]
        return ts._replace(env_state=env_state, ep_return=ep_ret, key=key), traj, finished

    def learn(ts: TrainState, traj, finished):
        """One seed: FIFO insert of its N trajectories, K learner steps, the iteration's metrics."""
        key, k_learn = jax.random.split(ts.key)
        ts = ts._replace(key=key, replay=replay_insert(ts.replay, traj))
        ts, (ok, stats) = jax.lax.scan(learner_step, ts, jax.random.split(k_learn, K))
        n = jnp.maximum(jnp.sum(ok), 1)
        metrics = {k: jnp.sum(jnp.where(ok, v, 0.0)) / n for k, v in stats.items()}  # over the steps that ran
        episodes, returns = finished
        metrics.update(
            {
                "perf/learner_updates": jnp.sum(ok),
                "charts/episodes_this_iter": episodes,
                "charts/train_return": returns / jnp.maximum(episodes, 1.0),
                "charts/step_reward": jnp.mean(traj["reward"]),
                "replay/size": ts.replay.size,
                "replay/eligible": jnp.sum(replay_eligible(ts.replay, args.max_samples_per_traj)),
            }
        )
        for c in range(spec.num_skills + 1):
            metrics[f"acting/fraction_{'task' if c == 0 else f'skill{c}'}"] = jnp.mean(traj["component"] == c)
        return ts, metrics

    def iteration(ts: TrainState):
        """Collection in all seeds' envs, then each seed's learner (vmapped); metrics lead with [S]."""
        ts, traj, finished = collect(ts)
        # The learners never read the envs: vmap them without the flat env batch.
        learners, metrics = jax.vmap(learn)(ts._replace(env_state=None), traj, finished)
        return learners._replace(env_state=ts.env_state), metrics

    def eval_policy(p, obs):
        """Deterministic action for ONE observation; p = {"params": trainable, "frozen": skills}."""
        logits, means, stds = mixture(nets, p["params"], p["frozen"], obs[None])
        return deterministic_action(logits, means, stds, args.eval_policy)[0]

    return Learner(jax.jit(init), jax.jit(iteration, donate_argnums=0), eval_policy, K)


# ==== Skills: K frozen snapshots from a SelMo bank (`common.load_skills`) ====
def load_skills(args: Args, obs_size: int, act_size: int) -> common.Skills:
    """The K frozen snapshots of `args` (none for --phase none), run by `snapshot_apply`."""
    return common.load_skills(args, obs_size, act_size, snapshot_apply)


# ==== Training loop ====
def validate_args(args: Args) -> None:
    """One-line ValueError for settings that cannot run."""
    common.check_flags(
        args,
        positive=(
            "num_seeds num_envs total_env_steps traj_len replay_size batch_size max_samples_per_traj num_action_samples "
            "target_update_period eval_every eval_rollouts samples_per_insert policy_lr critic_lr dual_lr epsilon "
            "epsilon_mean epsilon_stddev epsilon_categorical policy_init_scale episode_length"
        ).split(),
        non_negative=["checkpoint_every", "checkpoint_every_s"],
        unit_interval=["discount", "retrace_lambda"],
    )
    common.check_seeds_and_replay(args)
    if args.phase != "none" and args.num_skills <= 0:
        raise ValueError(f"--num-skills must be positive with --phase {args.phase}, got {args.num_skills}")
    for phase in ("early", "mid", "late"):
        lo, hi = getattr(args, phase)
        if not 0 <= lo < hi:
            raise ValueError(f"--{phase} interval must satisfy 0 <= lo < hi, got ({lo}, {hi})")


def make_spec(args: Args, env, skills: common.Skills) -> Spec:
    floats = lambda x: tuple(np.asarray(x, np.float64).tolist())  # noqa: E731  (hashable, for the cache key)
    shapes = tuple(tuple(np.shape(x)[1:]) for x in jax.tree.leaves(skills.params))  # () without skills
    env_part = (int(env.observation_size), int(env.action_size), *map(floats, env.observation_bounds))
    skill_part = (skills.num, floats(skills.obs_low), floats(skills.obs_high), skills.init_scale, skills.min_scale)
    return Spec(*env_part, *skill_part, shapes, int(env.episode_length))


def ignored(args: Args) -> list[str]:
    """One line for each flag given that this run does not read (`common.PHASE_IGNORES`), and for a
    learning start that the replay size caps."""
    return common.phase_ignored(args) + common.learning_starts_note(args)


def train(args: Args, progress: bool = True) -> str:
    """Run (or resume: `args.resume`, whose config.json gives all but the RESUMABLE fields) an RHPO
    experiment; returns its (first seed's) run directory. SIGINT or SIGTERM stops the run after the
    iteration in flight, with a checkpoint, and raises common.Stopped."""
    if args.exp_name is None:
        args = dataclasses.replace(args, exp_name=f"rhpo_{args.phase}")
    args, step, _ = common.start_run(args, "rhpo_mjx.py", RESUMABLE, validate_args, ignored)
    resuming = args.resume is not None
    env = common.make_env(args)  # unknown env / bad override -> ValueError
    # Each seed as a run of its own: its config (what a resume of its directory reads) and skills.
    seed_args = common.per_seed(args)
    if args.phase == "auto":  # the same skills for every seed: chosen (maybe evaluating the bank) once
        skills = [load_skills(args, env.observation_size, env.action_size)] * args.num_seeds
    else:
        skills = [load_skills(a, env.observation_size, env.action_size) for a in seed_args]
    if resuming:  # the bank changed or moved since the run started?
        common.check_skills_record(args.resume, skills[0].params, skills[0].indices)
    env, learner = get_learner(args, make_spec(args, env, skills[0]))
    run_dirs = [args.resume] if resuming else common.new_run_dirs(args, seed_args)
    if not resuming:
        for run_dir, sk in zip(run_dirs, skills):
            common.write_skills_record(
                run_dir,
                sk.params,
                sk.bank_path,
                sk.indices,
                sk.episodes,
                phase=args.phase,
                interval=phase_interval(args),
            )
    keys = jnp.stack([jax.random.PRNGKey(a.seed) for a in seed_args])
    ts, host = common.curve_state(args, learner.init(keys, stack_skills(skills)), "rhpo_mjx.py", step, eval_salt=7)

    with common.session(seed_args, run_dirs, "rhpo_mjx.py", resuming, progress) as run:
        if not resuming:
            for w, sk in zip(run.writers, skills):
                w.add_text(
                    "skills", f"phase {args.phase}, bank positions {list(sk.indices)}, episodes {list(sk.episodes)}"
                )
        iteration_fn = run.compiled(learner.iteration, ts, step=host["iteration"], what="one iteration")
        for run_dir, sk in zip(run_dirs, skills):
            print(f"run {run_dir}: phase {args.phase}, skills at episodes {list(sk.episodes)}", file=sys.stderr)
        steps, total, bar = common.env_step_progress(run, host, f"{learner.learner_steps} learner steps")
        start_iteration = host["iteration"]
        last_return = host["rows"][0][-1]["eval_return_mean"] if host["rows"][0] else None
        run.started = True
        while host["iteration"] < total and not run.stop_signal():
            t_start = time.time()
            ts, metrics = iteration_fn(ts)
            metrics = jax.device_get(metrics)  # the one host round trip of an iteration
            dt = time.time() - t_start
            it, x = common.count_iteration(host, steps, dt)
            for i in range(len(run.writers)):
                host["episodes"][i] += int(round(float(metrics["charts/episodes_this_iter"][i])))
                run.add_scalars(i, {**{k: v[i] for k, v in metrics.items()}, "charts/episodes": host["episodes"][i]}, x)
            if common.eval_due(x, steps, args.eval_every, it, total):
                policies = {"params": ts.params, "frozen": ts.frozen}
                last_return = common.evaluate_seeds(
                    run, host, env, learner.eval_policy, policies, args.task, env.task_names
                )
            updates = float(np.sum(metrics["perf/learner_updates"]))  # all seeds'
            ret = "-" if last_return is None else f"{last_return:.1f}"
            common.show_progress(run, bar, host, steps, dt, updates, ret=ret)
            if run.checkpoint_due(it) and it < total and not run.stop_signal():
                run.checkpoint(it, common.seed_checkpoints(ts, host, args.num_envs))
        if host["iteration"] != start_iteration or not resuming:
            run.checkpoint(host["iteration"], common.seed_checkpoints(ts, host, args.num_envs))
    run.raise_if_stopped(host["iteration"])
    return run_dirs[0]


def main(argv: Optional[Sequence[str]] = None) -> None:
    """The command line (`parse_args`): a run or its resume; bad input, a full disk or a stop
    signal end it with one line (`common.run_command`)."""
    run_dir = common.run_command("rhpo_mjx.py", lambda: train(parse_args(argv)))
    print(f"run directory: {run_dir}")


if __name__ == "__main__":
    import warnings

    warnings.filterwarnings("ignore", message="Some donated buffers were not usable")
    main()
