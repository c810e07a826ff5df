"""Env throughput: control steps/s of our envs beside Brax's `humanoid` (MJX backend).

    python benchmarks/bench_envs.py --sizes 1024 4096 8192 --out-json runs/bench_envs.json

Each measurement jits one `lax.scan` of `--steps` control steps with uniform random actions over a
batch built inside jit (so the step compiles once), runs it once to compile, then times
`--repeats` calls and keeps the best. `wrapped` is the training env (episode limit, vmap, fresh
auto-reset: what selmo_mjx.py steps); `raw` is `vmap(env.step)` alone. Brax's humanoid runs under
Brax's own training wrappers at its own ctrl dt (0.015 s), so the ratio compares control steps,
not simulated seconds.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time

import jax
import tyro

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import envs  # noqa: E402


@dataclasses.dataclass
class Args:
    envs: tuple[str, ...] = ("op3", "jaco", "humanoid")
    """Env names: ours from `envs.names` with optional config overrides (`op3:sim_dt=0.01`), or
    `humanoid` for Brax's reference env."""
    sizes: tuple[int, ...] = (1024, 4096, 8192)
    """Batch sizes (parallel envs)."""
    steps: int = 20
    """Control steps per timed scan."""
    repeats: int = 3
    """Timed calls per measurement; the best is reported."""
    raw: bool = False
    """Also time `vmap(env.step)` without the training wrappers."""
    out_json: str = ""
    """Append one JSON line per measurement to this file (empty: print only)."""


def make_batched(name: str, raw: bool):
    """(reset(keys), step(state, action), action_size) of a batched env."""
    if name == "humanoid":
        from brax import envs as brax_envs

        env = brax_envs.get_environment("humanoid", backend="mjx")
        if raw:
            return jax.vmap(env.reset), jax.vmap(env.step), env.action_size
        env = brax_envs.training.wrap(env, episode_length=1000)
        return env.reset, env.step, env.action_size
    name, _, spec = name.partition(":")
    overrides = {k: float(v) if "." in v else int(v) for k, v in (kv.split("=") for kv in spec.split(",") if kv)}
    env = envs.make(name, **overrides)
    if raw:
        return jax.vmap(env.reset), jax.vmap(env.step), env.action_size
    env = envs.wrap_for_training(env)
    return env.reset, env.step, env.action_size


def measure(name: str, num_envs: int, steps: int, repeats: int, raw: bool) -> dict:
    reset, step, action_size = make_batched(name, raw)

    @jax.jit
    def run(key):
        key, reset_key = jax.random.split(key)
        state = reset(jax.random.split(reset_key, num_envs))

        def body(state, k):
            action = jax.random.uniform(k, (num_envs, action_size), minval=-1.0, maxval=1.0)
            return step(state, action), None

        state, _ = jax.lax.scan(body, state, jax.random.split(key, steps))
        return state.obs.sum()

    t0 = time.perf_counter()
    run(jax.random.PRNGKey(0)).block_until_ready()
    compile_s = time.perf_counter() - t0
    best = float("inf")
    for i in range(repeats):
        t0 = time.perf_counter()
        run(jax.random.PRNGKey(i + 1)).block_until_ready()
        best = min(best, time.perf_counter() - t0)
    # The timed call includes one batched reset; it is amortised over `steps` control steps.
    return {
        "env": name,
        "wrapped": not raw,
        "num_envs": num_envs,
        "steps_per_s": num_envs * steps / best,
        "compile_s": compile_s,
        "device": jax.devices()[0].device_kind,
    }


def main(args: Args) -> list[dict]:
    rows = []
    for name in args.envs:
        for raw in (False, True) if args.raw else (False,):
            for n in args.sizes:
                row = measure(name, n, args.steps, args.repeats, raw)
                rows.append(row)
                print(json.dumps(row), flush=True)
                if args.out_json:
                    with open(args.out_json, "a") as f:
                        f.write(json.dumps(row) + "\n")
    return rows


if __name__ == "__main__":
    main(tyro.cli(Args))
