"""The GPU benchmark behind BENCHMARKS.md, in ONE process (not part of the tests).

    python benchmarks/benchmark.py                       # all three parts, writes BENCHMARKS.md
    python benchmarks/benchmark.py --parts learner loop  # a subset

(a) env control steps/s of OP3 and JACO at 1024/4096/8192 envs beside Brax's `humanoid` (MJX);
(b) SelMo learner updates/s at the paper's sizes (one update = one world-model step + one
    MPO policy/critic step, B = 64 trajectories of T = 50), the XLA FLOP count per update and the
    fraction of the card's dense matmul rate that it reaches;
(c) wall time per 1K episodes of the real selmo_mjx.py iteration (collect + insert + K model + K
    policy steps) for OP3 and JACO at the default ratio, and the projected full 1e5-episode run.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
import shlex
import sys
import time

import jax
import jax.numpy as jnp
import tyro

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import bench_envs  # noqa: E402
import envs  # noqa: E402
import selmo_mjx  # noqa: E402

# Dense matmul peaks (FLOP/s) from NVIDIA's datasheets (SXM, without sparsity).
PEAK_FLOPS = {
    "H100": {"tf32": 494.7e12, "bf16": 989.4e12, "fp32": 66.9e12},
    "H200": {"tf32": 494.7e12, "bf16": 989.4e12, "fp32": 66.9e12},
}


@dataclasses.dataclass
class Args:
    parts: tuple[str, ...] = ("envs", "learner", "loop")
    """Which parts to run: envs, learner, loop."""
    env_names: tuple[str, ...] = ("op3", "jaco", "humanoid")
    """Envs of part (a)."""
    sizes: tuple[int, ...] = (1024, 4096, 8192)
    """Batch sizes of part (a)."""
    learner_envs: tuple[str, ...] = ("op3", "jaco")
    """Envs whose learner (b) and loop (c) are timed."""
    learner_updates: int = 200
    """Updates per timed learner call (b)."""
    loop_iterations: int = 6
    """Timed selmo iterations per env (c), after one compile."""
    matmul_precision: str = "default"
    """jax_default_matmul_precision for (b) and (c): default (TF32 on Hopper), float32, bfloat16."""
    out_json: str = "runs/benchmark.jsonl"
    """Raw measurements, one JSON line each."""
    out_md: str = "BENCHMARKS.md"
    """The markdown table is written between the markers of this file (created if missing)."""
    render_only: bool = False
    """Measure nothing: render the table from the rows already in --out-json (e.g. several runs
    of this script, one part each, merged into one table)."""
    selmo_args: str = ""
    """Extra selmo_mjx.py flags for (b) and (c), one string, e.g. "--selmo-args=--num-envs 2048"
    (with the `=`: a separate value that starts with -- is read as a flag)."""
    profile_dir: str = ""
    """Also trace one more learner call (b) with jax.profiler into this folder (a Perfetto
    trace.json.gz per env; summarise with benchmarks/trace_summary.py); empty = no trace."""


def card() -> str:
    return jax.devices()[0].device_kind


def peak(precision: str) -> float | None:
    for name, peaks in PEAK_FLOPS.items():
        if name in card():
            return peaks["bf16" if precision == "bfloat16" else "fp32" if precision == "float32" else "tf32"]
    return None


def selmo_args_for(env: str, extra: str) -> selmo_mjx.Args:
    return tyro.cli(selmo_mjx.Args, args=["--env", env, *shlex.split(extra)])


def mlp_flops(rows: int, sizes: tuple[int, ...], passes: int) -> float:
    """Matmul FLOPs of an MLP with layer widths `sizes` on `rows` inputs; passes = 1 forward,
    3 forward + backward (the backward pass costs two matmuls per layer)."""
    return passes * sum(2.0 * rows * i * o for i, o in zip(sizes[:-1], sizes[1:]))


def update_matmul_flops(args: selmo_mjx.Args, obs: int, act: int, episode_length: int) -> float:
    """Analytic matmul FLOPs of one update (XLA's cost analysis does not count inside lax.cond).

    World model: forward + backward on the B*T transitions (the labels reuse that forward).
    Policy step: target policy on the R rows per trajectory (R = T + 2 when episodes last at
    least T steps, else 2T: see selmo_mjx.value_rows), target critic on the N sampled actions
    at those rows and at the taken actions (BT), online critic and policy with backward.
    """
    b, t, n = args.batch_size, args.traj_len, args.num_action_samples
    rows = b * (t + 2 if episode_length >= t else 2 * t)
    model = (obs + act, 256, 256, obs)
    policy = (obs, 256, 256, 128, 2 * act)
    critic = (obs + act, 512, 512, 256, 1)
    return (
        mlp_flops(b * t, model, 3)
        + mlp_flops(rows, policy, 1)
        + mlp_flops(n * rows + b * t, critic, 1)
        + mlp_flops(b * t, critic, 3)
        + mlp_flops(b * t, policy, 3)
    )


def filled_state(args: selmo_mjx.Args):
    """A TrainState whose replays are full of random trajectories, none sampled yet."""
    env, learner = selmo_mjx.get_learner(args)
    ts = learner.init(jax.random.PRNGKey(0))

    def fill(replay, key):
        data = {
            k: jax.random.uniform(jax.random.fold_in(key, i), v.shape, v.dtype, -1.0, 1.0)
            for i, (k, v) in enumerate(replay.data.items())
        }
        data = {**data, **{k: jnp.zeros_like(data[k]) for k in ("terminal", "truncation") if k in data}}
        return replay._replace(
            data=data, count=jnp.zeros_like(replay.count), size=jnp.asarray(replay.count.shape[0], replay.size.dtype)
        )

    ts = ts._replace(
        model_replay=fill(ts.model_replay, jax.random.PRNGKey(1)),
        policy_replay=fill(ts.policy_replay, jax.random.PRNGKey(2)),
    )
    return env, learner, ts


def bench_learner(env_name: str, a: Args) -> dict:
    args = selmo_args_for(env_name, a.selmo_args)
    env, learner, ts = filled_state(args)
    n = a.learner_updates

    def updates(ts):
        def one(ts, key):
            k1, k2 = jax.random.split(key)
            ts, (m_ok, _) = learner.model_step(ts, k1)
            ts, (p_ok, _) = learner.policy_step(ts, k2)
            return ts, m_ok & p_ok

        ts, ok = jax.lax.scan(one, ts, jax.random.split(ts.key, n))
        return ts, jnp.sum(ok)

    flops = update_matmul_flops(args, env.observation_size, env.action_size, env.episode_length)
    fn = jax.jit(updates, donate_argnums=0).lower(ts).compile()
    ts, ok = fn(ts)
    jax.block_until_ready(ok)
    t0 = time.perf_counter()
    ts, ok = fn(ts)
    ok = int(ok)
    dt = time.perf_counter() - t0
    if ok != n:
        raise RuntimeError(f"only {ok}/{n} updates ran: the replay starved")
    if a.profile_dir:  # after the timed call, so the trace does not perturb the number
        with jax.profiler.trace(os.path.join(a.profile_dir, env_name), create_perfetto_trace=True):
            ts, ok = fn(ts)
            jax.block_until_ready(ok)
    rate = n / dt
    p = peak(a.matmul_precision)
    return {
        "part": "learner",
        "env": env_name,
        "updates_per_s": rate,
        "flops_per_update": flops,
        "matmul_fraction": (flops * rate / p) if (flops and p) else None,
        "precision": a.matmul_precision,
        "batch": args.batch_size,
        "traj_len": args.traj_len,
        "device": card(),
    }


def bench_loop(env_name: str, a: Args) -> dict:
    args = selmo_args_for(env_name, a.selmo_args)
    _, learner, ts = filled_state(args)  # full replays: the steady state of a long run
    fn = learner.iteration.lower(ts).compile()
    ts, m = fn(ts)
    jax.block_until_ready(m)
    episodes, t0 = 0.0, time.perf_counter()
    for _ in range(a.loop_iterations):
        ts, m = fn(ts)
        episodes += float(m["charts/episodes_this_iter"])
    dt = time.perf_counter() - t0
    k_model, k_policy = selmo_mjx.learner_steps(args)
    per_1k = 1000 * dt / max(episodes, 1.0)
    return {
        "part": "loop",
        "env": env_name,
        "num_envs": args.num_envs,
        "k_model": k_model,
        "k_policy": k_policy,
        "iteration_s": dt / a.loop_iterations,
        "episodes_per_iteration": episodes / a.loop_iterations,
        "s_per_1k_episodes": per_1k,
        "projected_1e5_min": per_1k * 100 / 60,
        "env_steps_per_s": args.num_envs * args.traj_len * a.loop_iterations / dt,
        "updates_per_s": k_policy * a.loop_iterations / dt,
        "episode_length": args.episode_length or envs.make(env_name).episode_length,
        "traj_len": args.traj_len,
        "device": card(),
    }


def markdown(rows: list[dict], a: Args) -> str:
    devices = sorted({f"{r['device']} (jax {r.get('jax', '?')})" for r in rows})
    commands = sorted({r.get("command", "?") for r in rows})
    lines = [
        f"Measured {datetime.date.today()} on {', '.join(devices)} with " + ", ".join(f"`{c}`" for c in commands) + ".",
        "",
    ]
    env_rows = [r for r in rows if r.get("part") == "envs"]
    if env_rows:
        ref = {r["num_envs"]: r["steps_per_s"] for r in env_rows if r["env"] == "humanoid"}
        lines += [
            "(a) env control steps/s (training wrappers, random actions, 20-step scans)",
            "",
            "| env | " + " | ".join(str(s) for s in a.sizes) + " | ratio to humanoid at the largest |",
            "| --- |" + " --- |" * (len(a.sizes) + 1),
        ]
        for name in dict.fromkeys(r["env"] for r in env_rows):
            by = {r["num_envs"]: r["steps_per_s"] for r in env_rows if r["env"] == name}
            big = max(by)
            ratio = f"{by[big] / ref[big]:.2f}" if big in ref else "-"
            lines.append(
                f"| {name} | "
                + " | ".join(f"{by[s] / 1e3:.0f}K" if s in by else "-" for s in a.sizes)
                + f" | {ratio} |"
            )
        lines.append("")
    learn = [r for r in rows if r.get("part") == "learner"]
    if learn:
        lines += [
            "(b) SelMo learner, one update = one world-model step + one MPO policy/critic step (B = 64 x T = 50)",
            "",
            "| env | updates/s | matmul GFLOP/update (analytic) | fraction of dense matmul peak |",
            "| --- | --- | --- | --- |",
        ]
        for r in learn:
            fl = f"{r['flops_per_update'] / 1e9:.1f}" if r["flops_per_update"] else "-"
            fr = f"{100 * r['matmul_fraction']:.0f}% ({r['precision']})" if r["matmul_fraction"] else "-"
            lines.append(f"| {r['env']} | {r['updates_per_s']:.0f} | {fl} | {fr} |")
        lines.append("")
    loop = [r for r in rows if r.get("part") == "loop"]
    if loop:
        lines += [
            "(c) the real selmo_mjx.py iteration at the default ratio (full replays)",
            "",
            "| env | num_envs | K model = K policy | s / iteration | episodes / iteration (measured) | "
            "projected 1e5 episodes at the measured length | at full-length episodes |",
            "| --- | --- | --- | --- | --- | --- | --- |",
        ]
        for r in loop:
            # The measured episodes come from the untrained policy (OP3 falls within ~7 steps);
            # a run that has learned to stand finishes num_envs * T / episode_length per iteration.
            ep_len = r.get("episode_length") or envs.make(r["env"]).episode_length
            full = r["iteration_s"] * 1e5 * ep_len / (r["num_envs"] * r.get("traj_len", 50)) / 60
            lines.append(
                f"| {r['env']} | {r['num_envs']} | {r['k_model']} | {r['iteration_s']:.2f} | "
                f"{r['episodes_per_iteration']:.0f} | {r['projected_1e5_min']:.1f} min | {full:.1f} min |"
            )
        lines.append("")
    return "\n".join(lines)


def write_md(path: str, table: str) -> None:
    begin, end = "<!-- benchmark:begin -->", "<!-- benchmark:end -->"
    text = open(path).read() if os.path.exists(path) else f"# Benchmarks\n\n{begin}\n{end}\n"
    if begin not in text:
        text += f"\n{begin}\n{end}\n"
    head, rest = text.split(begin, 1)
    tail = rest.split(end, 1)[1]
    with open(path + ".tmp", "w") as f:
        f.write(f"{head}{begin}\n{table}\n{end}{tail}")
    os.replace(path + ".tmp", path)


def main(a: Args) -> None:
    if a.matmul_precision != "default":
        jax.config.update("jax_default_matmul_precision", a.matmul_precision)
    os.makedirs(os.path.dirname(a.out_json) or ".", exist_ok=True)
    rows = []
    if a.render_only:
        with open(a.out_json) as f:
            rows = [json.loads(line) for line in f if line.strip()]
        a.parts = ()

    def record(row):
        row = {**row, "jax": jax.__version__, "command": "python benchmarks/benchmark.py " + " ".join(sys.argv[1:])}
        rows.append(row)
        print(json.dumps(row), flush=True)
        with open(a.out_json, "a") as f:
            f.write(json.dumps(row) + "\n")

    if "envs" in a.parts:
        for name in a.env_names:
            for n in a.sizes:
                record({"part": "envs", **bench_envs.measure(name, n, 20, 3, raw=False)})
    for name in a.learner_envs:
        if "learner" in a.parts:
            record(bench_learner(name, a))
        if "loop" in a.parts:
            record(bench_loop(name, a))
    table = markdown(rows, a)
    print(table)
    write_md(a.out_md, table)


if __name__ == "__main__":
    main(tyro.cli(Args))
