"""What a run costs on a CPU, said before it compiles: an iteration's seconds from rates measured on
2 cores (BENCHMARKS.md, "On a CPU"), and the two lines a script prints with them.
"""

from __future__ import annotations

import os
from typing import Sequence

# What an iteration costs on a 2-core CPU (jaxlib 0.10.2); measured: BENCHMARKS.md, On a CPU. An
# update of 64 trajectories x 50 steps costs a fixed part per robot plus a part that grows with the
# capacity of the replay it samples (the default 50,000 costs three times the quick look's 4,096).
CPU_ENV_STEPS_PER_S = {"op3": 400.0, "jaco": 670.0}
CPU_UPDATE_S = {"op3": 0.223, "jaco": 0.313}
CPU_UPDATE_S_PER_SLOT = 0.114e-4  # per replay slot of one trajectory
CPU_MEASURED_CORES = 2
# A SelMo run small enough to watch on a CPU; JACO at 32 envs, below the size that hangs (docs/troubleshooting.md).
QUICK_LOOK = dict(num_envs=64, total_episodes=2000, model_replay_size=4096, policy_replay_size=4096)
QUICK_LOOK_ENVS = {"jaco": 32}


def quick_look(env_name: str) -> dict:
    """The selmo_mjx.py flags of a quick look at `env_name` on a CPU: QUICK_LOOK at the env's actor count."""
    return {**QUICK_LOOK, "num_envs": QUICK_LOOK_ENVS.get(env_name, QUICK_LOOK["num_envs"])}


def cpu_iteration_s(
    env_name: str, num_envs: int, traj_len: int, batch_size: int, updates: Sequence[tuple[int, int]]
) -> float:
    """Seconds per iteration on 2 CPU cores: env steps at the env's rate, plus each (count, replay
    capacity) of `updates` at its update cost, the fixed part scaled by B x T."""
    env_s = num_envs * traj_len / CPU_ENV_STEPS_PER_S.get(env_name, CPU_ENV_STEPS_PER_S["op3"])
    fixed = CPU_UPDATE_S.get(env_name, CPU_UPDATE_S["op3"]) * (batch_size / 64)
    return env_s + sum(n * (fixed + CPU_UPDATE_S_PER_SLOT * capacity) * (traj_len / 50) for n, capacity in updates)


def duration_text(s: float) -> str:
    s = round(s)
    if s < 90:
        return f"{s:.0f} s"
    if s < 5400:
        return f"{s // 60:.0f} min {s % 60:.0f} s"
    return f"{s / 3600:.1f} h" if s < 172800 else f"{s / 86400:.1f} days"


def cpu_expectation(
    script: str, env_name: str, num_envs: int, iterations: int, iteration_s: float, quick_iteration_s: float
) -> str:
    """Two lines for a run about to compile on a CPU: an iteration's time (`iteration_s`) and the
    run's (`iterations` of them, once episodes are full length), then `python SCRIPT --env ENV_NAME`
    with the flags of a quick look (`quick_look`), a run small enough to watch."""
    flags = " ".join(f"--{k.replace('_', '-')} {v}" for k, v in quick_look(env_name).items())
    hang = env_name == "jaco" and num_envs > 64
    warning = "; JACO above 64 envs has hung on 2 cores (docs/troubleshooting.md)" if hang else ""
    return (
        f"CPU ({os.cpu_count()} cores): an iteration of this size takes about {duration_text(iteration_s)} on "
        f"{CPU_MEASURED_CORES} cores (measured at the default and the quick-look size, scaled), the episode count moves when one "
        f"ends, and this run needs up to {iterations} iterations ({duration_text(iterations * iteration_s)}) once "
        f"episodes are full length{warning}.\n"
        f"For a quick look on a CPU: python {script} --env {env_name} {flags} (about {duration_text(quick_iteration_s)} per iteration)"
    )
