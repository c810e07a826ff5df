"""SAC-X baseline on MJX (Riedmiller et al. 2018, "Learning by Playing"), CleanRL style.

    python sacx_mjx.py --env jaco --task lift_red --aux reach_red move_red       # SAC-U
    python sacx_mjx.py --env jaco --schedule sacq --num-seeds 5                  # SAC-Q, seeds 1-5

Intentions are the main task (index 0) followed by the auxiliaries; each has a policy head and a Q
head on shared torsos of SelMo's sizes. Every actor follows the intention its scheduler picked,
anew every `schedule_period` steps of its episode: SAC-U uniformly, SAC-Q by a Boltzmann draw over
a table of the main-task return after each slot (`schedule_choose`, simpler than the paper's
history-indexed table), into one FIFO replay of T-step segments with every intention's reward.

One jitted `iteration` (state donated, vmapped over --num-seeds) collects T steps and, once the
replay holds `learning_starts` segments, runs K learner steps in a lax.scan: every intention learns
off-policy on its own reward, Retrace for the critic and MPO with decoupled mean and stddev KL duals
for the policy. MPO rather than SAC's entropy step, so that Fig 5 compares hand-designed auxiliaries
with SelMo skills, not two optimisers; the MPO, Retrace and Gaussian pieces copy selmo_mjx.py's
(tests/test_mpo_copies.py).
"""

from __future__ import annotations

import dataclasses
import sys
import time
import warnings
from typing import Any, Literal, NamedTuple, Optional, Sequence

import common


# ==== Config ====
@dataclasses.dataclass
class Args(common.RunArgs):  # the run, checkpoint and evaluation flags the three scripts share, then SAC-X's
    exp_name: str = "sacx"
    """Name of the experiment, part of the run directory."""
    checkpoint_every: int = 100
    """Iterations between checkpoints (full state incl. replay; 0: only at the end)."""
    num_seeds: int = 1
    """Train seeds seed .. seed+num_seeds-1 side by side in one process, one run directory each (README, "seeds")."""
    # -- environment and intentions --------------------------------------------------------------
    env: str = "jaco"
    """Env name for envs.make."""
    task: str = "lift_red"
    """Main task (intention 0): the one evaluated and the one SAC-Q maximises."""
    aux: tuple[str, ...] = ("reach_red", "move_red")
    """Auxiliary tasks (intentions 1..), rewards read from state.metrics."""
    episode_length: int = 0
    """Control steps per episode; 0 keeps the env's own (JACO 400, OP3 200)."""
    num_envs: int = 1024
    """Parallel actors."""
    total_env_steps: int = 20_000_000
    """Env steps (all actors together) to collect; 2e7 = 5e4 JACO episodes."""
    # -- scheduler -------------------------------------------------------------------------------
    schedule: Literal["sacu", "sacq"] = "sacu"
    """SAC-U: uniform random intention; SAC-Q: Boltzmann over the learned main-task return table."""
    schedule_period: int = 100
    """Steps between scheduling decisions from the episode start (SAC-X: 150 at 20 Hz; see `schedule_choose`)."""
    sacq_temperature: float = 1.0
    """SAC-Q Boltzmann temperature, in units of summed main-task reward."""
    sacq_epsilon: float = 0.1
    """SAC-Q: probability of a uniform choice instead of the Boltzmann one."""
    sacq_lr: float = 0.1
    """SAC-Q: step size of the running average of main-task returns in the table."""
    # -- replay and learner ratio ----------------------------------------------------------------
    traj_len: int = 50
    """T: transitions per stored trajectory segment."""
    replay_size: int = 50_000
    """Trajectories held by the FIFO replay."""
    batch_size: int = 64
    """Trajectories per learner step."""
    samples_per_insert: float = 32.0
    """Each inserted trajectory is drawn about this many times (`learner_steps_per_iteration`)."""
    learner_steps: int = 0
    """K learner steps per iteration; 0 derives it from samples_per_insert."""
    learning_starts: int = 1000
    """Trajectories in the replay before the learner runs (never learn on a starved replay)."""
    # -- MPO + Retrace (acme's defaults unless noted) --------------------------------------------
    discount: float = 0.99
    """Discount gamma."""
    retrace_lambda: float = 1.0
    """Retrace trace coefficient c = lambda * min(1, pi/mu) (Munos et al. 2016 use 1)."""
    target_update_period: int = 100
    """Learner steps between hard target-network copies."""
    num_action_samples: int = 20
    """Actions sampled per state for the MPO E-step and for E_pi Q in Retrace."""
    epsilon: float = 0.1
    """KL bound of the non-parametric E-step policy (temperature dual)."""
    epsilon_mean: float = 0.0025
    """KL bound on the policy mean, per action dimension."""
    epsilon_stddev: float = 1e-5
    """KL bound on the policy stddev, per action dimension (acme: 1e-6; README, "MPO stddev dual")."""
    per_dim_constraining: bool = True
    """Constrain the KL per action dimension (acme default); else on the sum over dimensions."""
    init_log_temperature: float = 10.0
    """Initial temperature dual (softplus-parametrised)."""
    init_log_alpha_mean: float = 10.0
    """Initial mean-KL dual (softplus-parametrised)."""
    init_log_alpha_stddev: float = 10.0
    """Initial stddev-KL dual (softplus-parametrised; acme: 1000, which Adam at dual_lr needs ~1e5 steps to move)."""
    action_penalization: bool = True
    """MO-MPO penalty on sampled actions outside [-1, 1] (acme's default)."""
    epsilon_penalty: float = 0.001
    """KL bound of the action-penalty objective."""
    policy_lr: float = 3e-4
    """Adam step size of the policy (paper: 3e-4)."""
    critic_lr: float = 3e-4
    """Adam step size of the critic."""
    dual_lr: float = 1e-2
    """Adam step size of the MPO dual variables (acme)."""
    grad_norm_clip: float = 40.0
    """Global gradient-norm clip of each optimiser (acme: 40)."""
    # -- networks --------------------------------------------------------------------------------
    policy_torso: tuple[int, ...] = (256, 256)
    """Shared policy layers (elu)."""
    policy_head: int = 128
    """Per-intention policy layer before the Gaussian head."""
    critic_torso: tuple[int, ...] = (512, 512)
    """Shared critic layers (elu) after tanh(input)."""
    critic_head: int = 256
    """Per-intention critic layer before the scalar output."""
    policy_init_scale: float = 0.5
    """Initial policy stddev."""
    policy_min_scale: float = 1e-4
    """Smallest policy stddev."""
    # -- evaluation ------------------------------------------------------------------------------
    eval_every: int = 200_000
    """Env steps between evaluations of the main-task policy (at each multiple; also after the first and last iteration)."""


# What --resume takes from the command line; every other flag keeps the run's value.
RESUMABLE = ("total_env_steps", *common.RUN_FLAGS)
# Fields that change nothing a jitted function computes.
NOT_COMPUTATION = (*common.NOT_COMPUTATION, "total_env_steps", "eval_every", "eval_rollouts")


def parse_args(argv: Optional[Sequence[str]] = None) -> Args:
    """The Args of `argv` (default sys.argv); with --resume RUN, RUN's config but the RESUMABLE flags given."""
    return common.parse_args(Args, argv, "sacx_mjx.py", RESUMABLE)


if __name__ == "__main__" and {"-h", "--help"} & set(sys.argv[1:]):
    parse_args()  # prints the help and exits before JAX and MJX load, which takes seconds

# envs goes first: it turns off XLA's CPU fusion emitters, which slow MJX hundreds of times, before JAX loads.
import envs  # noqa: E402
import flax.linen as nn  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import optax  # noqa: E402


# ==== Networks ====
class MultiDense(nn.Module):
    """One dense layer per intention: (..., heads, in) -> (..., heads, out)."""

    heads: int
    features: int
    scale: float = 1.0

    @nn.compact
    def __call__(self, x):
        init = nn.initializers.variance_scaling(self.scale, "fan_in", "truncated_normal", batch_axis=(0,))
        kernel = self.param("kernel", init, (self.heads, x.shape[-1], self.features))
        bias = self.param("bias", nn.initializers.zeros, (self.heads, self.features))
        return jnp.einsum("...hi,hio->...ho", x, kernel) + bias


class Policy(nn.Module):
    """obs (..., D) -> mean, stddev (..., heads, A): [torso, elu each] shared, then per intention
    [head, elu] and the Gaussian head; with one intention, selmo_mjx's Policy."""

    action_dim: int
    heads: int
    torso: tuple[int, ...]
    head: int
    init_scale: float
    min_scale: float

    @nn.compact
    def __call__(self, obs):
        x = obs
        for width in self.torso:
            x = nn.elu(nn.Dense(width)(x))
        x = jnp.broadcast_to(x[..., None, :], x.shape[:-1] + (self.heads, x.shape[-1]))
        x = nn.elu(MultiDense(self.heads, self.head)(x))
        mean = MultiDense(self.heads, self.action_dim, scale=1e-4)(x)
        raw = MultiDense(self.heads, self.action_dim)(x)
        std = self.init_scale * jax.nn.softplus(raw) / jax.nn.softplus(0.0) + self.min_scale
        return mean, std


class Critic(nn.Module):
    """obs (..., D), actions (..., heads, A) -> Q (..., heads): head i scores action i. tanh(input),
    [torso, elu each], then per intention [head, elu, 1]; with one intention, selmo_mjx's Critic."""

    heads: int
    torso: tuple[int, ...]
    head: int

    @nn.compact
    def __call__(self, obs, actions):
        obs = jnp.broadcast_to(obs[..., None, :], actions.shape[:-1] + obs.shape[-1:])
        x = jnp.tanh(jnp.concatenate([obs, actions], axis=-1))
        for width in self.torso:
            x = nn.elu(nn.Dense(width)(x))
        x = nn.elu(MultiDense(self.heads, self.head)(x))
        return MultiDense(self.heads, 1)(x)[..., 0]


@dataclasses.dataclass(frozen=True)
class Spec:
    obs_dim: int
    action_dim: int
    intentions: tuple[str, ...]
    episode_length: int

    @property
    def num_intentions(self) -> int:
        return len(self.intentions)


def make_networks(args: Args, spec: Spec):
    scales = (args.policy_init_scale, args.policy_min_scale)
    policy = Policy(spec.action_dim, spec.num_intentions, args.policy_torso, args.policy_head, *scales)
    return policy, Critic(spec.num_intentions, args.critic_torso, args.critic_head)


def normaliser(obs_bounds):
    """obs -> obs mapped from its bounds into [-1, 1], clipped (selmo_mjx's normaliser)."""
    low, high = (jnp.asarray(b, jnp.float32) for b in obs_bounds)
    return lambda obs: jnp.clip(2.0 * (obs - low) / (high - low) - 1.0, -1.0, 1.0)


# ==== Losses: Gaussian math, Retrace, decoupled MPO (a copy of selmo_mjx.py's; tests/test_mpo_copies.py) ====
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


class Duals(NamedTuple):
    """MPO Lagrange multipliers in softplus space (acme's MPOParams)."""

    log_temperature: jax.Array  # [1]
    log_alpha_mean: jax.Array  # [D] per-dim, else [1]
    log_alpha_stddev: jax.Array  # [D] per-dim, else [1]
    log_penalty_temperature: jax.Array  # [1] (unused without action penalisation)


def init_duals(args: Args, action_size: int) -> Duals:
    """One intention's duals (the learner tiles them over intentions)."""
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
    """Decoupled Gaussian MPO (Abdolmaleki et al. 2018, acme's layout).

    online_*/target_*: [S, D]; actions sampled from the target policy [N, S, D]; q_values [N, S].
    The online policy is split into N(online_mean, target_std) (trained by the mean-KL) and
    N(target_mean, online_std) (trained by the stddev-KL), each fitted to the E-step weights.
    """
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


# ==== Replay: FIFO of T-step segments, sampled uniformly ====
def init_replay(args: Args, spec: Spec):
    c, t = args.replay_size, args.traj_len
    z = lambda *shape, dtype=jnp.float32: jnp.zeros((c, t) + shape, dtype)  # noqa: E731
    data = {
        "obs": z(spec.obs_dim),
        "next_obs": z(spec.obs_dim),  # true next obs (obs_before_reset), differs from obs[t+1] at episode ends
        "action": z(spec.action_dim),
        "reward": z(spec.num_intentions),
        "terminal": z(),
        "done": z(),
        "logp_mu": z(),
        "intention": z(dtype=jnp.int32),
    }
    return {"data": data, "pos": jnp.zeros((), jnp.int32), "size": jnp.zeros((), jnp.int32)}


def replay_insert(replay, segments):
    """FIFO insert of segments (N, T, ...)."""
    n = jax.tree.leaves(segments)[0].shape[0]
    capacity = jax.tree.leaves(replay["data"])[0].shape[0]
    idx = (replay["pos"] + jnp.arange(n)) % capacity
    data = jax.tree.map(lambda buf, x: buf.at[idx].set(x), replay["data"], segments)
    return {"data": data, "pos": (replay["pos"] + n) % capacity, "size": jnp.minimum(replay["size"] + n, capacity)}


def replay_sample(replay, key, batch_size):
    idx = jax.random.randint(key, (batch_size,), 0, jnp.maximum(replay["size"], 1))
    return jax.tree.map(lambda buf: buf[idx], replay["data"])


# ==== Scheduler (per actor) ====
def init_scheduler(args: Args, spec: Spec, num_envs: int):
    slots = num_slots(args, spec)
    return {
        "intention": jnp.zeros((num_envs,), jnp.int32),
        "ep_step": jnp.zeros((num_envs,), jnp.int32),
        "choices": jnp.zeros((num_envs, slots), jnp.int32),  # intention chosen in each slot of the episode
        "slot_return": jnp.zeros((num_envs, slots)),  # main-task reward collected in each slot
        "q_table": jnp.zeros((slots, spec.num_intentions)),  # SAC-Q: main-task return-to-go per (slot, intention)
    }


def num_slots(args: Args, spec: Spec) -> int:
    return -(-spec.episode_length // args.schedule_period)


def schedule_choose(sched, key, args: Args, num_intentions: int):
    """Before acting: actors at a period boundary of their episode draw a new intention. SAC-X
    switched every 150 steps at 20 Hz (7.5 s); the default 100 (5 s) gives JACO's 400-step episode
    four whole slots and makes every 50-step segment the work of one intention."""
    slots = sched["choices"].shape[1]
    slot = jnp.minimum(sched["ep_step"] // args.schedule_period, slots - 1)
    boundary = sched["ep_step"] % args.schedule_period == 0
    k_u, k_b, k_e = jax.random.split(key, 3)
    n = slot.shape[0]
    uniform = jax.random.randint(k_u, (n,), 0, num_intentions)
    if args.schedule == "sacq":
        logits = sched["q_table"][slot] / args.sacq_temperature  # (n, I)
        boltzmann = jax.random.categorical(k_b, logits)
        explore = jax.random.uniform(k_e, (n,)) < args.sacq_epsilon
        choice = jnp.where(explore, uniform, boltzmann)
    else:
        choice = uniform
    intention = jnp.where(boundary, choice, sched["intention"])
    choices = sched["choices"].at[jnp.arange(n), slot].set(intention)
    return {**sched, "intention": intention, "choices": choices}, slot


def schedule_observe(sched, slot, main_reward, done, args: Args):
    """After the step: book the main-task reward; at episode ends update the SAC-Q table (the
    return-to-go from each visited slot, credited to the intention chosen there) and restart."""
    n, slots = sched["choices"].shape
    slot_return = sched["slot_return"].at[jnp.arange(n), slot].add(main_reward)
    return_to_go = jnp.flip(jnp.cumsum(jnp.flip(slot_return, 1), 1), 1)  # (n, slots)
    visited = (jnp.arange(slots)[None, :] <= slot[:, None]) & (done[:, None] > 0)
    onehot = jax.nn.one_hot(sched["choices"], sched["q_table"].shape[1]) * visited[..., None]  # (n, slots, I)
    counts = jnp.sum(onehot, axis=0)
    sums = jnp.sum(onehot * return_to_go[..., None], axis=0)
    q = sched["q_table"]
    q_table = jnp.where(counts > 0, q + args.sacq_lr * (sums / jnp.maximum(counts, 1.0) - q), q)
    ended = done > 0
    return {
        **sched,
        "ep_step": jnp.where(ended, 0, sched["ep_step"] + 1),
        "slot_return": jnp.where(ended[:, None], 0.0, slot_return),
        "q_table": q_table,
    }


# ==== Learner and the jitted iteration ====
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


def init_mpo(key, args: Args, spec: Spec):
    """The MPO learner's state of one seed: networks, targets, per-intention duals, optimisers, step count."""
    policy, critic = make_networks(args, spec)
    policy_opt, critic_opt, dual_opt = make_optimizers(args)
    k_pi, k_q = jax.random.split(key)
    obs = jnp.zeros((1, spec.obs_dim))
    act = jnp.zeros((1, spec.num_intentions, spec.action_dim))
    policy_params = policy.init(k_pi, obs)
    critic_params = critic.init(k_q, obs, act)
    duals = jax.tree.map(  # one set per intention: leading axis I
        lambda x: jnp.tile(x, (spec.num_intentions, 1)), init_duals(args, spec.action_dim)
    )
    return {
        "policy": policy_params,
        "critic": critic_params,
        "target_policy": policy_params,
        "target_critic": critic_params,
        "duals": duals,
        "opt_policy": policy_opt.init(policy_params),
        "opt_critic": critic_opt.init(critic_params),
        "opt_duals": dual_opt.init(duals),
        "steps": jnp.zeros((), jnp.int32),
    }


def bootstrap_states(obs, next_obs, done):
    """(B, T+1, D) states x with x_{t+1} = s'_t, the TRUE next state of step t, and x_0 = s_0.

    E_pi Q is needed at every s'_t (Retrace: x_1..x_T); s'_t = s_{t+1} unless the episode ended at
    t, so x_t = s_t except right after an episode boundary, where it is the previous episode's
    last state. The MPO E-step uses x_0..x_{T-1}, so one critic pass with sampled actions serves
    both: half the work of evaluating s_t and s'_t separately.
    """
    ended = done[:, :-1, None] > 0
    return jnp.concatenate([obs[:, :1], jnp.where(ended, next_obs[:, :-1], obs[:, 1:]), next_obs[:, -1:]], axis=1)


def make_learner_update(args: Args, spec: Spec, normalise):
    """One MPO + Retrace step on a batch of segments, for every intention at once."""
    policy, critic = make_networks(args, spec)
    policy_opt, critic_opt, dual_opt = make_optimizers(args)
    t_len = args.traj_len
    n_i = spec.num_intentions

    def loss_fn(params, mpo, batch, key):
        obs = normalise(batch["obs"])  # (B, T, D)
        next_obs = normalise(batch["next_obs"])
        states = bootstrap_states(obs, next_obs, batch["done"])  # (B, T+1, D)
        t_mean, t_std = policy.apply(mpo["target_policy"], states)  # (B, T+1, I, A)
        noise = jax.random.normal(key, (args.num_action_samples,) + t_mean.shape)
        sampled = t_mean + t_std * noise  # (N, B, T+1, I, A): intention i's samples for head i
        q_sampled = critic.apply(mpo["target_critic"], states, sampled)  # (N, B, T+1, I)

        # -- critic: Retrace targets per intention on its own reward -----------------------------
        actions_i = jnp.broadcast_to(batch["action"][..., None, :], batch["action"].shape[:-1] + (n_i, spec.action_dim))
        q_online = critic.apply(params["critic"], obs, actions_i)  # (B, T, I)
        q_target_taken = critic.apply(mpo["target_critic"], obs, actions_i)
        v_next = jnp.mean(q_sampled[:, :, 1:], axis=0)  # (B, T, I)
        pi_mean, pi_std = policy.apply(mpo["target_policy"], obs)
        log_pi = gaussian_log_prob(actions_i, pi_mean, pi_std)  # (B, T, I)
        log_rhos = log_pi - batch["logp_mu"][..., None]
        per_seq = jax.vmap(  # over intentions (axis -1), then batch (axis 0)
            jax.vmap(retrace_targets, in_axes=(-1, None, None, -1, -1, -1, None), out_axes=-1),
            in_axes=(0, 0, 0, 0, 0, 0, None),
        )
        c = trace_coefficients(log_rhos, args.retrace_lambda)
        targets = per_seq(batch["reward"], batch["terminal"], batch["done"], q_target_taken, v_next, c, args.discount)
        targets = jax.lax.stop_gradient(targets)
        critic_loss = 0.5 * jnp.mean((q_online - targets) ** 2)

        # -- policy: MPO per intention on the sampled actions at the segment's states -------------
        o_mean, o_std = policy.apply(params["policy"], states[:, :t_len])  # (B, T, I, A)

        def flat(x):  # (..., I, A) -> (I, S, A)
            return jnp.moveaxis(x.reshape((-1,) + x.shape[-2:]), -2, 0)

        def flat_n(x):  # (N, ..., I, A) -> (I, N, S, A)
            return jnp.moveaxis(x.reshape((x.shape[0], -1) + x.shape[-2:]), -2, 0)

        q_pol = jnp.moveaxis(q_sampled[:, :, :t_len].reshape(args.num_action_samples, -1, n_i), -1, 0)  # (I, N, S)
        losses, stats = jax.vmap(lambda d, om, os_, tm, ts, a, q: mpo_loss(d, om, os_, tm, ts, a, q, args))(
            params["duals"],
            flat(o_mean),
            flat(o_std),
            flat(t_mean[:, :t_len]),
            flat(t_std[:, :t_len]),
            flat_n(sampled[:, :, :t_len]),
            q_pol,
        )
        policy_loss = jnp.sum(losses)
        metrics = {f"{k}/{name}": v[i] for k, v in stats.items() for i, name in enumerate(spec.intentions)}
        for i, name in enumerate(spec.intentions):
            metrics[f"q/{name}"] = jnp.mean(q_online[..., i])
            metrics[f"retrace_target/{name}"] = jnp.mean(targets[..., i])
            metrics[f"rho/{name}"] = jnp.mean(jnp.minimum(1.0, jnp.exp(log_rhos[..., i])))
        metrics["critic_loss"] = critic_loss
        metrics["policy_loss"] = policy_loss
        return critic_loss + policy_loss, metrics

    def update(mpo, batch, key):
        params = {"policy": mpo["policy"], "critic": mpo["critic"], "duals": mpo["duals"]}
        grads, metrics = jax.grad(loss_fn, has_aux=True)(params, mpo, batch, key)
        policy_params, opt_policy = optimizer_step(policy_opt, grads["policy"], mpo["opt_policy"], mpo["policy"])
        critic_params, opt_critic = optimizer_step(critic_opt, grads["critic"], mpo["opt_critic"], mpo["critic"])
        duals, opt_duals = optimizer_step(dual_opt, grads["duals"], mpo["opt_duals"], mpo["duals"])
        duals = clip_duals(duals)  # acme's floor of -18
        steps = mpo["steps"] + 1
        copy = lambda new, old: optax.periodic_update(new, old, steps, args.target_update_period)  # noqa: E731
        new = {
            "policy": policy_params,
            "critic": critic_params,
            "duals": duals,
            "opt_policy": opt_policy,
            "opt_critic": opt_critic,
            "opt_duals": opt_duals,
            "steps": steps,
            "target_policy": copy(policy_params, mpo["target_policy"]),
            "target_critic": copy(critic_params, mpo["target_critic"]),
        }
        return new, metrics

    return update


def learner_steps_per_iteration(args: Args) -> int:
    """K: --learner-steps, else round(samples_per_insert * num_envs / batch_size) (num_envs new
    trajectories per iteration)."""
    return args.learner_steps or max(1, round(args.samples_per_insert * args.num_envs / args.batch_size))


class Learner(NamedTuple):
    """The jitted functions of one configuration (`make_learner`)."""

    init: Any  # keys [S, 2] -> the seeds' state (its leaves lead with [S], the envs' with [S * N])
    iteration: Any  # (state, learn) -> (state, metrics [S]) (state donated)
    eval_policy: Any  # (policy params, obs) -> the main-task policy's mean: one object, compiled once
    spec: Spec
    learner_steps: int  # K per seed and iteration


def make_learner(args: Args, env) -> Learner:
    """The jitted functions of `args` on `env` (`get_learner` caches them)."""
    spec = make_spec(args, env)
    train_env = envs.wrap_for_training(env)
    normalise = normaliser(env.observation_bounds)
    policy, _ = make_networks(args, spec)
    update = make_learner_update(args, spec, normalise)
    n_i, k = spec.num_intentions, learner_steps_per_iteration(args)
    S, N = args.num_seeds, args.num_envs

    def per_seed(x):  # [S * N, ...] -> [S, N, ...]
        return x.reshape((S, N) + x.shape[1:])

    def init_seed(key):
        k_l, k_e, k_s = jax.random.split(key, 3)
        env_state = train_env.reset(jax.random.split(k_e, N))
        return {
            "mpo": init_mpo(k_l, args, spec),
            "replay": init_replay(args, spec),
            "env": env_state,
            "sched": init_scheduler(args, spec, N),
            "ep_return": jnp.zeros((N, n_i)),
            "key": k_s,
        }

    def init_state(keys):
        """keys [S, 2], one per seed. Leaves lead with [S], except the envs' with [S * N]: all seeds'
        envs are one batch, so the auto-reset's skip stays a lax.cond (a vmap would make it a select)."""
        state = jax.vmap(init_seed)(keys)
        return {**state, "env": jax.tree.map(lambda x: x.reshape((S * N,) + x.shape[2:]), state["env"])}

    def act(policy_params, sched, obs, key):  # one seed: the scheduler's choice, then its Gaussian
        k_s, k_a = jax.random.split(key)
        sched, slot = schedule_choose(sched, k_s, args, n_i)
        mean, std = policy.apply(policy_params, normalise(obs))  # (N, I, A)
        sel = sched["intention"][:, None, None]
        mean = jnp.take_along_axis(mean, sel, axis=1)[:, 0]
        std = jnp.take_along_axis(std, sel, axis=1)[:, 0]
        action = mean + std * jax.random.normal(k_a, mean.shape)
        return sched, slot, action, gaussian_log_prob(action, mean, std)

    def collect(policy_params, carry, key):  # key [S, 2]
        env_state, sched, ep_return = carry
        obs = per_seed(env_state.obs)
        sched, slot, action, logp = jax.vmap(act)(policy_params, sched, obs, key)
        nstate = train_env.step(env_state, action.reshape((S * N, -1)))
        reward = per_seed(jnp.stack([nstate.metrics[t] for t in spec.intentions], axis=-1))  # (S, N, I)
        done = per_seed(nstate.done)
        terminal = done * (1.0 - per_seed(nstate.info["truncation"]))
        ep_return = ep_return + reward
        finished = {"returns": jnp.sum(ep_return * done[..., None], axis=1), "episodes": jnp.sum(done, axis=1)}
        ep_return = jnp.where(done[..., None] > 0, 0.0, ep_return)
        step = {
            "obs": obs,
            "next_obs": per_seed(nstate.info["obs_before_reset"]),
            "action": action,
            "reward": reward,
            "terminal": terminal,
            "done": done,
            "logp_mu": logp,
            "intention": sched["intention"],
        }
        sched = jax.vmap(lambda sc, sl, r, d: schedule_observe(sc, sl, r, d, args))(sched, slot, reward[..., 0], done)
        return (nstate, sched, ep_return), (step, finished)

    def learn(mpo, replay, key):
        def body(mpo, key):
            k_b, k_u = jax.random.split(key)
            return update(mpo, replay_sample(replay, k_b, args.batch_size), k_u)

        mpo, metrics = jax.lax.scan(body, mpo, jax.random.split(key, k))
        return mpo, jax.tree.map(jnp.mean, metrics)

    def iteration(state, do_learn):
        """Collection in all seeds' envs, then each seed's learner (vmapped); metrics lead with [S]."""
        key, k_c, k_l = jnp.moveaxis(jax.vmap(lambda kk: jax.random.split(kk, 3))(state["key"]), 1, 0)
        step_keys = jnp.swapaxes(jax.vmap(lambda kk: jax.random.split(kk, args.traj_len))(k_c), 0, 1)  # (T, S, 2)
        carry = (state["env"], state["sched"], state["ep_return"])
        policy_params = state["mpo"]["policy"]
        carry, (steps, finished) = jax.lax.scan(lambda c, kk: collect(policy_params, c, kk), carry, step_keys)
        segments = jax.tree.map(lambda x: jnp.moveaxis(x, 0, 2), steps)  # (T, S, N, ...) -> (S, N, T, ...)
        replay = jax.vmap(replay_insert)(state["replay"], segments)
        learn_seeds = jax.vmap(learn)
        learn_shape = jax.eval_shape(learn_seeds, state["mpo"], replay, k_l)[1]
        mpo, lmetrics = jax.lax.cond(
            do_learn,
            lambda: learn_seeds(state["mpo"], replay, k_l),
            lambda: (state["mpo"], jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), learn_shape)),
        )
        episodes = jnp.sum(finished["episodes"], axis=0)  # (S,)
        returns = jnp.sum(finished["returns"], axis=0)  # (S, I)
        metrics = dict(lmetrics)
        metrics["episodes"] = episodes
        for i, name in enumerate(spec.intentions):
            metrics[f"train_return/{name}"] = returns[:, i] / jnp.maximum(episodes, 1.0)
            metrics[f"schedule_fraction/{name}"] = jnp.mean(segments["intention"] == i, axis=(1, 2))
        env_state, sched, ep_return = carry
        for h in range(sched["q_table"].shape[1]):
            for i, name in enumerate(spec.intentions):
                metrics[f"sacq_table/slot{h}_{name}"] = sched["q_table"][:, h, i]
        return dict(mpo=mpo, replay=replay, env=env_state, sched=sched, ep_return=ep_return, key=key), metrics

    def eval_policy(policy_params, obs):
        """The deterministic main-task policy (intention 0's mean) for one observation."""
        return policy.apply(policy_params, normalise(obs))[0][0]

    return Learner(jax.jit(init_state), jax.jit(iteration, donate_argnums=(0,)), eval_policy, spec, k)


@common.cached_per_computation(NOT_COMPUTATION)
def get_learner(args: Args):
    """(env, Learner) of `args`, built once per process for each computation config."""
    env = common.make_env(args)
    return env, make_learner(args, env)


# ==== Training loop ====
def validate_args(args: Args) -> None:
    """One-line ValueError for settings that cannot run (before anything is built or written)."""
    common.check_flags(
        args,
        positive=(
            "num_seeds num_envs total_env_steps traj_len replay_size batch_size schedule_period samples_per_insert "
            "target_update_period num_action_samples epsilon epsilon_mean epsilon_stddev policy_lr critic_lr dual_lr "
            "sacq_lr sacq_temperature policy_init_scale eval_every eval_rollouts"
        ).split(),
        non_negative="episode_length learner_steps learning_starts checkpoint_every checkpoint_every_s policy_min_scale".split(),
        unit_interval=["discount", "retrace_lambda", "sacq_epsilon"],
    )
    common.check_seeds_and_replay(args)


def make_spec(args: Args, env) -> Spec:
    intentions = (args.task,) + tuple(args.aux)
    missing = [t for t in intentions if t not in env.task_names]
    if missing:
        raise ValueError(f"unknown task(s) {missing} for env {args.env!r}; its tasks: {env.task_names}")
    if len(set(intentions)) != len(intentions):
        raise ValueError(f"intentions must be distinct, got {intentions}")
    return Spec(env.observation_size, env.action_size, intentions, env.episode_length)


def ignored(args: Args) -> list[str]:
    """One line for each flag given that this run does not read, and for a learning start that the
    replay size caps."""
    notes = common.ignored_flags(
        args,
        ("sacq_temperature", "sacq_epsilon") if args.schedule == "sacu" else (),
        "--schedule sacu draws intentions uniformly",
    )
    notes += common.ignored_flags(
        args,
        ("samples_per_insert",) if args.learner_steps else (),
        f"--learner-steps {args.learner_steps} sets the learner steps",
    )
    return notes + common.learning_starts_note(args)


def learns(args: Args, iteration: int) -> bool:
    """Whether iteration `iteration` (from 0) runs the learner: once its collect leaves a batch and
    `learning_starts` trajectories in the replay, or a full replay where that is fewer."""
    replay_after = min((iteration + 1) * args.num_envs, args.replay_size)
    return replay_after >= max(min(args.learning_starts, args.replay_size), args.batch_size)


def train(args: Args, progress: bool = True) -> str:
    """Runs (or resumes: `args.resume`, whose config.json gives all but the RESUMABLE fields) an
    experiment; returns its (first seed's) run directory. SIGINT or SIGTERM stops the run after the
    iteration in flight, with a checkpoint, and raises common.Stopped."""
    args, step, _ = common.start_run(args, "sacx_mjx.py", RESUMABLE, validate_args, ignored)
    resuming = args.resume is not None
    env, learner = get_learner(args)  # unknown env or task -> ValueError, before a run directory is made
    spec, k = learner.spec, learner.learner_steps
    # Each seed as a run of its own: the config its directory records (and a resume of it reads).
    seed_args = common.per_seed(args)
    run_dirs = [args.resume] if resuming else common.new_run_dirs(args, seed_args)
    keys = jnp.stack([jax.random.PRNGKey(a.seed) for a in seed_args])
    # A resume's template is shapes only (no second replay on the device); a new state is committed to
    # the device like a restored one, so that a resumed run hits the same compiled code.
    state = jax.eval_shape(learner.init, keys) if resuming else jax.device_put(learner.init(keys), jax.devices()[0])
    state, host = common.curve_state(args, state, "sacx_mjx.py", step, eval_salt=12345)

    with common.session(seed_args, run_dirs, "sacx_mjx.py", resuming, progress) as run:
        what = "one iteration"
        iteration_fn = run.compiled(learner.iteration, state, jnp.asarray(True), step=host["iteration"], what=what)
        for run_dir in run_dirs:
            print(f"run {run_dir}: intentions {spec.intentions}", file=sys.stderr)
        steps, total, bar = common.env_step_progress(run, host, f"K={k} learner steps")
        start_iteration = host["iteration"]
        learner_names = ("q/", "retrace", "rho/", "critic", "policy", "mpo/", "losses/")
        run.started = True
        while host["iteration"] < total and not run.stop_signal():
            t0 = time.time()
            do_learn = learns(args, host["iteration"])
            state, metrics = iteration_fn(state, jnp.asarray(do_learn))
            metrics = jax.device_get(metrics)
            dt = time.time() - t0
            it, x = common.count_iteration(host, steps, dt)
            for i, w in enumerate(run.writers):
                host["episodes"][i] += int(metrics["episodes"][i])
                for name, value in metrics.items():
                    unlearned = not do_learn and name.startswith(learner_names)
                    if unlearned or (name.startswith("train_return") and not metrics["episodes"][i]):
                        continue  # nothing learned / no episode finished in this iteration
                    w.add_scalar(f"train/{name}" if "/" not in name else name, float(value[i]), x)
            if common.eval_due(x, steps, args.eval_every, it, total):
                common.evaluate_seeds(
                    run, host, env, learner.eval_policy, state["mpo"]["policy"], args.task, spec.intentions
                )
            common.show_progress(run, bar, host, steps, dt, k * args.num_seeds if do_learn else 0.0)
            if run.checkpoint_due(it) and it < total and not run.stop_signal():
                run.checkpoint(it, common.seed_checkpoints(state, host, args.num_envs))
        if host["iteration"] != start_iteration or not resuming:
            run.checkpoint(host["iteration"], common.seed_checkpoints(state, host, args.num_envs))
    run.raise_if_stopped(host["iteration"])
    return run_dirs[0]


def main(argv: Optional[Sequence[str]] = None) -> None:
    """The command line (`parse_args`): a run or its resume; bad input, a full disk or a stop
    signal end it with one line (`common.run_command`)."""
    warnings.filterwarnings("ignore", message="Some donated buffers were not usable")
    run_dir = common.run_command("sacx_mjx.py", lambda: train(parse_args(argv)))
    print(f"run directory: {run_dir}")


if __name__ == "__main__":
    main()
