"""Batched evaluation of policy snapshots, the protocol of every number the project reports.

    evaluate_policies(env, policy_fn, stacked_params, key, num_rollouts) -> results
    evaluate_bank(run_dir, env, bank, policy_fn, key, num_rollouts)     a bank's timeline and map
    timeline_scalars(env, policy_fn, params, key, num_rollouts)        one snapshot in training
    log_learning_curves(run_dirs, writers, rows, results, ...)          one evaluation in training

Every snapshot runs `num_rollouts` episodes of its policy mean from the same reset states (rollout
i of every snapshot resets from `fold_in(key, i)`), S snapshots x R rollouts stepping as one batch
inside one jitted scan over time; a step after the one that ended an episode is masked out. Out
come numpy arrays: each task's mean and std return, the episode lengths, and each snapshot's
behaviour descriptor (`common.behaviour`). `evaluate_bank` writes them as the run's emergence
timeline (TIMELINE_CSV, TIMELINE_PNG) and behaviour map (BEHAVIOUR_CSV, BEHAVIOUR_MAP_PNG);
`log_learning_curves` as the seeds' learning-curve rows and TensorBoard scalars. `rollout`
replays one episode of one snapshot (for videos).
"""

from __future__ import annotations

import dataclasses
import functools
import os
import sys
import time
from typing import Any, Callable, Mapping, Optional, Sequence

import numpy as np

from common._lazy import jax, jit_at_first_call, jnp
from common.bank import Bank
from common.behaviour import NOVELTY_THRESHOLD, behaviour_descriptor_names, novelty, segment_phases
from common.io import (
    BEHAVIOUR_CSV,
    BEHAVIOUR_MAP_PNG,
    LEARNING_CURVE_CSV,
    TIMELINE_CSV,
    TIMELINE_PNG,
    read_behaviour_csv,
    write_behaviour_csv,
    write_learning_curve_csv,
    write_timeline_csv,
)
from common.plots import plot_behaviour_map, plot_timeline


@dataclasses.dataclass
class BankEvalArgs:
    """The flags of a bank's evaluation (paper Figs 3, 4), for a script's Args (tyro keeps them flat)."""

    evaluate: Optional[str] = None
    """Evaluate the bank of this run directory (timeline.csv/png, behaviour map, videos) instead of training."""
    evaluate_at_end: bool = True
    """Evaluate the whole bank when training ends (as --evaluate does)."""
    eval_snapshot_chunk: int = 0
    """Snapshots evaluated per batched job; 0 = the whole bank in one job (set e.g. 8 on a CPU)."""
    eval_every_snapshots: int = 10
    """During training, evaluate every this-many-th snapshot into TensorBoard's `timeline/`; 0 = off."""
    capture_video: bool = False
    """Write mp4s of chosen snapshots and a montage into the run's `videos/` (headless: MUJOCO_GL=egl or osmesa)."""
    video_at_episodes: tuple[int, ...] = ()
    """Snapshots to film by episode count (nearest); with --video-best-on empty too: first, middle, last."""
    video_best_on: tuple[str, ...] = ()
    """Also film the snapshot with the best mean return on each of these tasks."""
    behaviour_novelty_threshold: float = NOVELTY_THRESHOLD
    """A snapshot whose behaviour lies farther than this from every earlier one starts a phase (RMS z-score; `common.segment_phases`)."""


BANK_EVAL_FLAGS = tuple(f.name for f in dataclasses.fields(BankEvalArgs))
"""They change what is evaluated or filmed, never the training computation."""


@functools.lru_cache(maxsize=None)
def _mean_policy_fn(policy_mean: Callable, low: tuple, high: tuple) -> Callable:
    bounds = (jnp.asarray(low, jnp.float32), jnp.asarray(high, jnp.float32))
    return lambda params, obs: policy_mean(params, obs, bounds)


def mean_policy_fn(policy_mean: Callable, obs_bounds: Any) -> Callable:
    """policy_fn(params, obs) of `evaluate_policies` for snapshots that `policy_mean(params, obs,
    bounds)` runs, normalised with `obs_bounds`: one function per bounds, so that its compiled
    evaluator (a static jit argument) is reused."""
    return _mean_policy_fn(policy_mean, *(tuple(map(float, b)) for b in obs_bounds))


def take_snapshot(stacked_params: Any, index: int) -> Any:
    """The parameters of one snapshot of a stacked bank (leading axis = snapshot), unstacked."""
    return jax.tree.map(lambda x: x[index], stacked_params)


def _num_snapshots(stacked_params: Any) -> int:
    sizes = {int(np.shape(x)[0]) for x in jax.tree.leaves(stacked_params)}
    if len(sizes) != 1:
        raise ValueError(f"stacked params must share one leading (snapshot) axis, got sizes {sorted(sizes)}")
    return sizes.pop()


def _rollout_key(key: jax.Array, i: int | jax.Array) -> jax.Array:
    """The reset key of rollout `i`: the same for every snapshot and for any number of rollouts."""
    return jax.random.fold_in(key, i)


def _behaviour_features_fn(env) -> Callable:
    """`env.behaviour_features`, or a function of no features for an env that names none."""
    if getattr(env, "behaviour_feature_names", ()):
        return env.behaviour_features
    return lambda state: jnp.zeros((0,), jnp.float32)


@jit_at_first_call(static_argnums=(0, 1, 4))
def _evaluate_chunk(env, policy_fn, stacked_params, key, num_rollouts):
    """(returns (S, R, tasks), lengths (S, R), features0, feature_sum, feature_sq (S, R, F)) of S
    stacked snapshots x R rollouts, one XLA job.

    Each episode runs the policy mean from `env.reset(key_i)` without auto-reset. Step t
    (1..episode_length) counts, its task rewards added and the length increased, iff the episode
    had not terminated before it: the step whose `done` is set still counts, every later step is
    masked out (with `where`, so NaNs of a diverged, already-finished episode cannot leak). An
    episode whose reset state is already `done` has length 0 and returns 0.

    The behaviour features f_t = `env.behaviour_features` of the states of the counted steps are
    summed the same way, as f_t - f_0 and (f_t - f_0)^2 with f_0 those of the reset state: shifted
    sums keep float32's cancellation out of the spread that `_behaviour_descriptors` makes of them.

    The scan over time is outermost and the S x R envs step as ONE flat batch inside it. Vmapping a
    whole-episode scan instead makes jax batch the MJX step twice per vmap level (the scan's carry
    fixpoint): tracing the OP3 evaluator took 46 s that way and takes 24 s this way (2-core CPU).
    """
    num_snapshots = _num_snapshots(stacked_params)
    batch = num_snapshots * num_rollouts
    keys = jax.vmap(lambda i: _rollout_key(key, i))(jnp.arange(num_rollouts))
    # Rollout i starts from the same state for every snapshot: reset R envs, tile them S times.
    state = jax.tree.map(
        lambda x: jnp.broadcast_to(x, (num_snapshots, *x.shape)).reshape(batch, *x.shape[1:]), jax.vmap(env.reset)(keys)
    )
    act = jax.vmap(jax.vmap(policy_fn, in_axes=(None, 0)))  # snapshot s acts on its own R observations
    features = jax.vmap(_behaviour_features_fn(env))
    features0 = features(state)

    def body(carry, _):
        state, alive, returns, length, f_sum, f_sq = carry
        obs = state.obs.reshape(num_snapshots, num_rollouts, *state.obs.shape[1:])
        state = jax.vmap(env.step)(state, act(stacked_params, obs).reshape(batch, -1))
        rewards = jnp.stack([jnp.asarray(state.metrics[t], jnp.float32) for t in env.task_names], axis=-1)
        returns = returns + jnp.where(alive[:, None], rewards, 0.0)
        length = length + alive.astype(jnp.int32)
        df = jnp.where(alive[:, None], features(state) - features0, 0.0)
        f_sum, f_sq = f_sum + df, f_sq + df * df
        alive = alive & ~(state.done > 0)
        return (state, alive, returns, length, f_sum, f_sq), None

    zeros_f = jnp.zeros_like(features0)
    init = (
        state,
        ~(state.done > 0),
        jnp.zeros((batch, len(env.task_names)), jnp.float32),
        jnp.zeros(batch, jnp.int32),
        zeros_f,
        zeros_f,
    )
    _, _, returns, length, f_sum, f_sq = jax.lax.scan(body, init, None, length=env.episode_length)[0]
    per_rollout = lambda x: x.reshape(num_snapshots, num_rollouts, *x.shape[1:])  # noqa: E731
    return tuple(per_rollout(x) for x in (returns, length, features0, f_sum, f_sq))


def _behaviour_descriptors(features0, f_sum, f_sq, lengths) -> np.ndarray:
    """(S, 2F) float64: per feature, its mean over every counted step of all R rollouts of a
    snapshot, then its std (ddof 0) over the same steps, pooled (Chan et al.'s combination of the
    rollouts' own means and squared deviations). A snapshot without a counted step gets zeros."""
    n = np.asarray(lengths, np.float64)[..., None]  # (S, R, 1)
    s1, s2 = np.asarray(f_sum, np.float64), np.asarray(f_sq, np.float64)
    mean_r = np.asarray(features0, np.float64) + s1 / np.maximum(n, 1)
    m2_r = np.maximum(s2 - s1 * s1 / np.maximum(n, 1), 0.0)
    total = np.maximum(n.sum(axis=1), 1)  # (S, 1)
    mean = (n * mean_r).sum(axis=1) / total
    m2 = m2_r.sum(axis=1) + (n * (mean_r - mean[:, None]) ** 2).sum(axis=1)
    return np.concatenate([mean, np.sqrt(m2 / total)], axis=1)


def evaluate_policies(
    env,
    policy_fn: Callable[[Any, jax.Array], jax.Array],
    stacked_params: Any,
    key: jax.Array,
    num_rollouts: int = 20,
    snapshot_chunk: int | None = None,
) -> dict[str, np.ndarray]:
    """Evaluates every snapshot of a stacked bank on every task reward of `env` (paper Figs 3/4).

    Args:
      env: an unwrapped `envs.MjxEnv` (reset/step of ONE env; no episode or auto-reset wrapper).
      policy_fn: `policy_fn(params, obs) -> action` for one unbatched observation; it must be the
        deterministic policy mean and include any observation normalisation. It is a static jit
        argument, as is `env`: pass the same function object (not a fresh lambda or partial) on
        every call to reuse the compiled evaluator.
      stacked_params: a pytree whose leaves all have a leading snapshot axis of size S.
      key: PRNG key. Rollout i of EVERY snapshot resets from `fold_in(key, i)` (common random
        starts), so a snapshot's numbers do not depend on its position in the stack, on S, or on
        the chunking, and the first n rollouts are the same whatever `num_rollouts` is.
      num_rollouts: episodes per snapshot (the paper: 20).
      snapshot_chunk: None evaluates all S snapshots in one batched jitted job (S x num_rollouts
        envs in lockstep; 1000 x 20 is fine on one GPU; it compiles once per distinct S). An int
        always runs chunks of exactly that many snapshots, the last (or only) one padded with
        copies of the last snapshot, so ONE compiled function serves every bank size: use it to
        bound memory, on CPU, and for banks that grow during training.

    Each episode runs `env.episode_length` control steps from `env.reset`; steps after the one
    that set `state.done` are masked out (see `_evaluate_chunk`).

    Returns numpy arrays, S = number of snapshots, R = num_rollouts:
      f"{task}_mean", f"{task}_std": (S,) mean and population std (ddof 0) of the episode return
        over the R rollouts, for every task in `env.task_names`;
      "length_mean": (S,) mean episode length in control steps;
      f"{task}_returns": (S, R) and "lengths": (S, R), the per-rollout values;
      "behaviour": (S, 2F) the snapshot's behaviour descriptor, from the states alone (never a task
        reward): the mean of each of the env's F `behaviour_features` over the counted steps of
        all R rollouts, then each one's std over the same steps: `{name}_mean` for each name in
        `env.behaviour_feature_names`, then `{name}_std` (F = 0 for an env that names none).
    """
    num_snapshots = _num_snapshots(stacked_params)
    if num_rollouts < 1:
        raise ValueError(f"num_rollouts must be positive, got {num_rollouts}")
    if snapshot_chunk is None:
        parts = [jax.device_get(_evaluate_chunk(env, policy_fn, stacked_params, key, num_rollouts))]
    else:
        if snapshot_chunk < 1:
            raise ValueError(f"snapshot_chunk must be positive, got {snapshot_chunk}")
        parts = []
        for start in range(0, num_snapshots, snapshot_chunk):
            stop = min(start + snapshot_chunk, num_snapshots)
            pad = snapshot_chunk - (stop - start)

            def chunk_of(x, start=start, stop=stop, pad=pad):
                part = x[start:stop]
                if pad:
                    part = jnp.concatenate(
                        [jnp.asarray(part), jnp.repeat(jnp.asarray(x[stop - 1 : stop]), pad, axis=0)]
                    )
                return part

            out = _evaluate_chunk(env, policy_fn, jax.tree.map(chunk_of, stacked_params), key, num_rollouts)
            parts.append([np.asarray(x)[: stop - start] for x in out])
    returns, lengths, features0, f_sum, f_sq = (np.concatenate(xs) for xs in zip(*parts))

    results: dict[str, np.ndarray] = {}
    for k, task in enumerate(env.task_names):
        results[f"{task}_mean"] = returns[:, :, k].mean(axis=1)
        results[f"{task}_std"] = returns[:, :, k].std(axis=1)
    results["length_mean"] = lengths.mean(axis=1)
    for k, task in enumerate(env.task_names):
        results[f"{task}_returns"] = returns[:, :, k]
    results["lengths"] = lengths
    results["behaviour"] = _behaviour_descriptors(features0, f_sum, f_sq, lengths)
    return results


def timeline_scalars(env, policy_fn: Callable, params: Any, key: jax.Array, num_rollouts: int) -> dict[str, float]:
    """TensorBoard's `timeline/` scalars of one snapshot (`params` stacked, of size 1) during training:
    each task's mean return and the mean episode length. One snapshot a job: one compiled evaluator."""
    res = evaluate_policies(env, policy_fn, params, key, num_rollouts, snapshot_chunk=1)
    scalars = {f"timeline/{t}_return": float(res[f"{t}_mean"][0]) for t in env.task_names}
    return {**scalars, "timeline/episode_length": float(res["length_mean"][0])}


@jit_at_first_call(static_argnums=(0, 1))
def _rollout_jit(env, policy_fn, params, key):
    state = env.reset(key)

    def record(s):
        return {
            "obs": s.obs,
            "qpos": s.pipeline_state.qpos,
            "qvel": s.pipeline_state.qvel,
            "done": jnp.asarray(s.done, jnp.float32),
            "rewards": {t: jnp.asarray(s.metrics[t], jnp.float32) for t in env.task_names},
        }

    def body(s, _):
        s = env.step(s, policy_fn(params, s.obs))
        return s, record(s)

    _, traj = jax.lax.scan(body, state, None, length=env.episode_length)
    first = record(state)
    traj = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), first, traj)
    return state.pipeline_state, traj


def rollout(env, policy_fn, params, key: jax.Array) -> dict[str, Any]:
    """One unmasked episode of one snapshot (unstacked params) from `env.reset(key)`, as numpy.

    Runs all `env.episode_length` steps (no early stop, no auto-reset) and returns arrays with
    T + 1 entries on the first axis, index 0 being the reset state: "obs", "qpos", "qvel", "done",
    "rewards" ({task: (T + 1,)}), plus "initial_data" (the reset `mjx.Data`, numpy leaves) as a
    template for rendering. `rollout(env, f, take_snapshot(bank, j), jax.random.fold_in(key, i))`
    replays rollout i of snapshot j of `evaluate_policies(env, f, bank, key)`.
    """
    data0, traj = jax.device_get(_rollout_jit(env, policy_fn, params, key))
    traj["initial_data"] = data0
    return traj


def episode_end(done: np.ndarray) -> int:
    """Number of steps of a recorded episode (index 0 = reset): up to and including the first done."""
    hits = np.flatnonzero(np.asarray(done)[1:] > 0)
    return int(hits[0]) + 1 if hits.size else len(done) - 1


def log_learning_curves(
    run_dirs: Sequence[str],
    writers: Sequence[Any],
    rows: list[list[dict]],
    results: Mapping[str, np.ndarray],
    task: str,
    tasks: Sequence[str],
    env_steps: int,
    episodes: Sequence[int],
    wall_time: float,
) -> None:
    """One evaluation of several seeds' policies (`evaluate_policies` results, seed i at index i):
    each seed's learning-curve row (appended to rows[i], rewritten to its run's LEARNING_CURVE_CSV)
    and its TensorBoard scalars eval/{t}_return_mean for each of `tasks` and eval/{task}_return_std."""
    for i, (run_dir, w) in enumerate(zip(run_dirs, writers)):
        row = dict(
            env_steps=env_steps,
            episodes=episodes[i],
            eval_return_mean=float(results[f"{task}_mean"][i]),
            eval_return_std=float(results[f"{task}_std"][i]),
            wall_time=round(wall_time, 3),
        )
        rows[i].append(row)
        write_learning_curve_csv(os.path.join(run_dir, LEARNING_CURVE_CSV), rows[i])
        for t in tasks:
            w.add_scalar(f"eval/{t}_return_mean", float(results[f"{t}_mean"][i]), env_steps)
        w.add_scalar(f"eval/{task}_return_std", row["eval_return_std"], env_steps)


def evaluate_bank(
    run_dir: str,
    env,
    bank: Bank,
    policy_fn: Callable,
    key: jax.Array,
    num_rollouts: int,
    snapshot_chunk: int = 0,
    title: str = "",
    novelty_threshold: float = NOVELTY_THRESHOLD,
) -> dict[str, np.ndarray]:
    """Every snapshot of `bank` on every task of `env` (`evaluate_policies`), written to the run's
    emergence timeline, `run_dir`/TIMELINE_CSV and TIMELINE_PNG, and from the same rollouts its
    behaviour map: BEHAVIOUR_CSV (descriptors, `novelty`, `segment_phases` at `novelty_threshold`)
    and BEHAVIOUR_MAP_PNG; the phases are shaded on the timeline. Returns the results."""
    t0 = time.time()
    results = evaluate_policies(
        env, policy_fn, bank.params, key, num_rollouts=num_rollouts, snapshot_chunk=snapshot_chunk or None
    )
    descriptors = results["behaviour"]
    phases = segment_phases(descriptors, novelty_threshold)
    write_timeline_csv(os.path.join(run_dir, TIMELINE_CSV), bank.episodes, results)
    write_behaviour_csv(
        os.path.join(run_dir, BEHAVIOUR_CSV),
        bank.episodes,
        descriptors,
        behaviour_descriptor_names(env.behaviour_feature_names),
        phases,
        novelty(descriptors),
    )
    caption = f"{title}: {len(bank)} snapshots x {num_rollouts} rollouts"
    plot_timeline(
        os.path.join(run_dir, TIMELINE_PNG), bank.episodes, results, tasks=env.task_names, title=caption, phases=phases
    )
    plot_behaviour_map(
        os.path.join(run_dir, BEHAVIOUR_MAP_PNG), bank.episodes, descriptors, results, env.task_names, title=caption
    )
    print(
        f"evaluated {len(bank)} snapshots x {num_rollouts} rollouts in {time.time() - t0:.1f} s: "
        f"{os.path.join(run_dir, TIMELINE_CSV)}, {TIMELINE_PNG}, {BEHAVIOUR_CSV} ({phases[-1] + 1} behaviour "
        f"phases at novelty > {novelty_threshold:g}), {BEHAVIOUR_MAP_PNG}"
    )
    return results


def evaluate_seeds(
    run: Any, host: dict, env, policy_fn: Callable, params: Any, task: str, tasks: Sequence[str]
) -> float:
    """One evaluation in a learning-curve run (rhpo_mjx, sacx_mjx) of every seed's policy (`params`
    stacked, seed i at index i), --eval-rollouts episodes each from the next of host["eval_key"]:
    the seeds' learning-curve rows and scalars (`log_learning_curves`). Returns the seeds' mean
    `task` return."""
    key, k_eval = jax.random.split(jnp.asarray(host["eval_key"], jnp.uint32))
    host["eval_key"] = np.asarray(key).tolist()
    res = evaluate_policies(env, policy_fn, params, k_eval, run.args.eval_rollouts)
    log_learning_curves(
        run.run_dirs,
        run.writers,
        host["rows"],
        res,
        task,
        tasks,
        host["env_steps"],
        host["episodes"],
        host["wall_time"],
    )
    return float(np.mean(res[f"{task}_mean"]))


def bank_behaviour(path: str, bank: Bank, env, policy_fn: Callable) -> np.ndarray:
    """(S, 2F) behaviour descriptors of the bank in folder `path`: those of the BEHAVIOUR_CSV that
    selmo_mjx.py's evaluation wrote beside it, if it holds these snapshots; else evaluated here on
    `env` (`evaluate_policies`, with the SelMo run's seed, rollouts and chunk), which says so in one line."""
    csv_path = os.path.join(os.path.dirname(os.path.abspath(path)), BEHAVIOUR_CSV)
    found = os.path.exists(csv_path)
    if found:
        table = read_behaviour_csv(csv_path)
        if np.array_equal(table.episodes, bank.episodes):
            return table.descriptors
    cfg = bank.config or {}
    rollouts = int(cfg.get("eval_rollouts", 20))
    print(
        f"{csv_path} {'holds other snapshots' if found else 'not found'}: evaluating {len(bank)} snapshots x "
        f"{rollouts} rollouts for their behaviour (selmo_mjx.py --evaluate RUN writes it for reuse)",
        file=sys.stderr,
    )
    key, chunk = jax.random.PRNGKey(int(cfg.get("seed", 1))), cfg.get("eval_snapshot_chunk") or None
    return evaluate_policies(env, policy_fn, bank.params, key, rollouts, snapshot_chunk=chunk)["behaviour"]
