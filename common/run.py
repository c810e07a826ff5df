"""The plumbing of a training run that the three scripts share, as a toolbox, not a trainer: each
script's loop body (its iteration, metrics, snapshots and evaluation cadence) stays in the script.

    class Args(RunArgs)                     the shared run, checkpoint and evaluation flags (flat)
    args, step, meta = start_run(args, script, RESUMABLE, validate)   every check before a build
    new_run_dirs(args, seed_args)           one run directory per seed, each with its config.json
    @cached_per_computation(NOT_COMPUTATION)   one build of a script's learner per config and process
    with session(seed_args, run_dirs, script, resuming) as run:
        step = run.compiled(learner.iteration, ts, step=..., what=...)   compiled once per process, timed
        bar = run.progress_bar(total, initial, unit="ep")
        run.started = True; while ...: ts, metrics = step(ts); run.add_scalars(i, metrics, it); run.log_perf(...)
            if run.checkpoint_due(it): run.checkpoint(it, [(state, meta), ...])
    run.raise_if_stopped(iteration)

`session` opens, in this order, and closes however the run ends (`finally`): the W&B run of
--track (before the TensorBoard writers whose event files it mirrors, CleanRL's order), one
writer per run directory, the stop signals (SIGINT or SIGTERM finish the iteration in flight and
checkpoint), third-party warnings to the run's log file, and the progress bar with the thread
that redraws it while an iteration runs for minutes. A checkpoint flushes the writers first, so
that a kill after it leaves no hole in the curves.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import functools
import json
import math
import os
import sys
import time
from typing import Any, Callable, Iterable, Optional, Sequence

from common.checkpoint import checkpoint_to_resume, save_checkpoint
from common.cli import check_run_root, parse_env_config, print_ignored, resumed_args, write_run_config
from common.logs import THIRD_PARTY_LOG, quiet_third_party
from common.stop import MADE_RUN_DIRS, Stopped, stop_notice, stop_on_signals

CHECKPOINT_EVERY_S = 600.0
"""Default of every script's --checkpoint-every-s: a crash loses at most ~10 minutes (or one
iteration, where an iteration is longer), whatever the machine's speed."""


@dataclasses.dataclass
class RunArgs:
    """The flags every script's Args has (its subclass adds its own and may change a default)."""

    exp_name: Optional[str] = None
    """Name of the experiment, part of the run directory name."""
    seed: int = 1
    """Seed of the run (env resets, network init, sampling)."""
    run_root: str = "runs"
    """Folder that holds the run directories {env}__{exp_name}__{seed}__{time}."""
    track: bool = False
    """Also log to Weights & Biases (CleanRL convention; TensorBoard is always written)."""
    wandb_project_name: str = "selmo-mjx"
    """W&B project."""
    wandb_entity: Optional[str] = None
    """W&B entity (team)."""
    resume: Optional[str] = None
    """Run directory to continue exactly, with its own config; of the flags given, only the run length (--total-*, --max-iterations, --stop-after-s), --checkpoint-every(-s), --track, --wandb-* and the evaluation and video flags change it."""
    checkpoint_every: int = 50
    """Iterations between full-state checkpoints (0: only at the end); the two newest are kept."""
    checkpoint_every_s: float = CHECKPOINT_EVERY_S
    """Also checkpoint once this many seconds have passed since the last one (0: by iterations only)."""
    eval_rollouts: int = 20
    """Episodes per evaluation of a policy (policy mean, fresh random starts; paper: 20)."""


RUN_FLAGS = ("checkpoint_every", "checkpoint_every_s", "track", "wandb_project_name", "wandb_entity")
"""The shared flags a resume may change (with each script's run length)."""
NOT_COMPUTATION = ("exp_name", "seed", "run_root", "resume", *RUN_FLAGS)
"""The shared flags that change nothing a compiled function computes."""


def per_seed(args: Any) -> list:
    """Seed i of a --num-seeds run as a run of its own: seed + i, one seed (what its run directory records)."""
    return [dataclasses.replace(args, seed=args.seed + i, num_seeds=1) for i in range(args.num_seeds)]


def new_run_dirs(args: Any, seed_args: Sequence[Any]) -> list[str]:
    """The run directories `{run_root}/{env}__{exp_name}__{seed}__{time}` of `seed_args`, made, each
    with its config.json; refuses (one line) to reuse one."""
    stamp = int(time.time())
    dirs = [os.path.join(args.run_root, f"{args.env}__{args.exp_name}__{a.seed}__{stamp}") for a in seed_args]
    for d in dirs:
        if os.path.exists(d):
            raise ValueError(f"run directory {d} exists; wait a second or change --exp-name")
    for d, a in zip(dirs, seed_args):
        try:
            os.makedirs(d)
        except OSError as e:  # what check_run_root cannot see (e.g. /proc, where root may write)
            if e.errno == errno.ENOSPC:
                raise
            raise ValueError(f"--run-root {args.run_root} cannot hold run directories ({e.strerror}: {d})") from None
        MADE_RUN_DIRS.append(d)  # removed again if the command fails before its session starts
        write_run_config(d, a)
    return dirs


def cached_per_computation(not_computation: Iterable[str]) -> Callable:
    """Decorator of a script's `get_learner(args, *more)`: built once per process for each config of
    the fields that change the computation (all but `not_computation`) and `more`, so that the runs
    of one process (a resume, the tests) share its compiled functions."""
    skip = set(not_computation)

    def wrap(build: Callable) -> Callable:
        built: dict = {}

        @functools.wraps(build)
        def get(args, *more):
            key = json.dumps({k: v for k, v in dataclasses.asdict(args).items() if k not in skip}, sort_keys=True)
            key += repr(more)
            if key not in built:
                built[key] = build(args, *more)
            return built[key]

        return get

    return wrap


_COMPILED: dict = {}  # (jitted function, its arguments' shapes and placement) -> executable


def compiled(jitted: Any, *example: Any) -> Callable:
    """`jitted` compiled ahead of time for the shapes, dtypes and placement of `example`, once per
    process (a second call for the same arguments returns the same executable)."""
    import jax

    leaves, treedef = jax.tree.flatten(example)
    key = (id(jitted), treedef, tuple((x.shape, x.dtype, getattr(x, "sharding", None)) for x in leaves))
    if key not in _COMPILED:
        _COMPILED[key] = (jitted, jitted.lower(*example).compile())  # jitted kept: its id stays its own
    return _COMPILED[key][1]


def compiled_count(jitted: Any) -> int:
    """How many argument signatures of `jitted` this process compiled."""
    return sum(fn is jitted for fn, _ in _COMPILED.values())


def checkpoint_due(iteration: int, every_iterations: int, seconds_since_last: float, every_seconds: float) -> bool:
    """Whether to checkpoint after `iteration`: every `every_iterations` iterations, and also once
    `every_seconds` of wall time have passed since the last checkpoint (0 turns either off)."""
    return bool(
        (every_iterations and iteration % every_iterations == 0)
        or (every_seconds and seconds_since_last >= every_seconds)
    )


def eval_due(env_steps: int, steps_per_iteration: int, every: int, iteration: int, last: int) -> bool:
    """Whether to evaluate after `iteration` (from 1), which took the run to `env_steps`: at the first
    and the `last` iteration, and at each that passes a multiple of `every` env steps."""
    return iteration in (1, last) or env_steps // every > (env_steps - steps_per_iteration) // every


class Run:
    """What a training loop logs to and asks, made by `session` (see the module docstring)."""

    def __init__(self, args: Any, run_dirs: Sequence[str], script: str, progress: bool, cleanup):
        self.args, self.run_dirs, self.progress, self._cleanup = args, list(run_dirs), progress, cleanup
        self.resume_command = f"python {script} --resume {run_dirs[0]}" + (
            f" (and each of {', '.join(run_dirs[1:])})" if len(run_dirs) > 1 else ""
        )
        self.writers: list = []
        self.started = False  # set before the first iteration: what a stop signal's notice says
        self.iteration_s: float | None = None  # what an iteration takes here (the notice says it)
        self.compile_s = 0.0
        self.stop_signal: Callable[[], int] = lambda: 0  # the signal that asked the run to stop, or 0
        self._last_checkpoint = time.time()
        self._checkpointed: int | None = None  # the step last written: a stop right after it writes none

    def compiled(self, jitted: Any, *example: Any, step: int, what: str = "") -> Callable:
        """`compiled(jitted, *example)`, its seconds logged as perf/compile_s at `step`; with
        `progress`, "compiling WHAT on DEVICE ..." and its time printed around it when `what` is given."""
        import jax

        say = bool(what) and self.progress
        if say:  # compiling takes ~1 min on a GPU and several on a CPU: say so before the wait
            print(f"compiling {what} on {jax.devices()[0].device_kind} ...", flush=True)
        t0 = time.time()
        fn = compiled(jitted, *example)
        self.compile_s = time.time() - t0
        if say:
            print(f"compiled in {self.compile_s:.0f} s", flush=True)
        for w in self.writers:
            w.add_scalar("perf/compile_s", self.compile_s, step)
        return fn

    def add_scalars(self, i: int, scalars: dict, step: int) -> None:
        """Every scalar of `scalars` at `step` in run directory i's TensorBoard log."""
        for k, v in scalars.items():
            self.writers[i].add_scalar(k, float(v), step)

    def progress_bar(self, total: int, initial: int, **tqdm_kw):
        """The progress bar (none without `progress`), redrawn every 10 s while the run lasts."""
        from tqdm import tqdm

        bar = tqdm(total=total, initial=initial, disable=not self.progress, dynamic_ncols=True, **tqdm_kw)
        self._cleanup.callback(bar.close)
        if self.progress:
            self._cleanup.callback(keep_redrawing(bar))
        return bar

    def log_perf(self, step: int, seconds: float, env_steps: int, **updates: float) -> None:
        """perf/env_steps_per_s, perf/{name}_per_s of each of `updates`, perf/iteration_s, of the whole
        process (all seeds), in every run directory."""
        for w in self.writers:
            w.add_scalar("perf/env_steps_per_s", env_steps / seconds, step)
            for name, n in updates.items():
                w.add_scalar(f"perf/{name}_per_s", n / seconds, step)
            w.add_scalar("perf/iteration_s", seconds, step)

    def checkpoint_due(self, iteration: int) -> bool:
        """--checkpoint-every and --checkpoint-every-s (since the last checkpoint or the start)."""
        return checkpoint_due(
            iteration, self.args.checkpoint_every, time.time() - self._last_checkpoint, self.args.checkpoint_every_s
        )

    def checkpoint(self, step: int, states_and_metas: Iterable[tuple[Any, dict]]) -> None:
        """Checkpoint `step` of each run directory (its (state, meta), in order; a generator keeps one
        seed's state at a time), its writer flushed first: the curves reach as far as the checkpoint.
        A step already written is skipped: a signal during a periodic checkpoint ends the loop at
        that same step, and orbax refuses to write a step twice."""
        if step == self._checkpointed:
            return
        for i, (state, meta) in enumerate(states_and_metas):
            try:
                self.writers[i] = flush_writer(self.writers[i])
            except OSError as e:  # a full disk: tensorboardX's error names no file
                raise OSError(e.errno, e.strerror, e.filename or self.writers[i].logdir) from None
            save_checkpoint(self.run_dirs[i], step, state, meta)
        self._last_checkpoint, self._checkpointed = time.time(), step

    def raise_if_stopped(self, iteration: int) -> None:
        """`Stopped` (one line, exit status 128 + signal) if a signal stopped the run."""
        if self.stop_signal():
            raise Stopped(self.stop_signal(), iteration, self.resume_command)


@contextlib.contextmanager
def session(seed_args: Sequence[Any], run_dirs: Sequence[str], script: str, resuming: bool, progress: bool = True):
    """The `Run` of `run_dirs` (seed_args[i]'s in run_dirs[i]), all it opened closed on the way out."""
    args = seed_args[0]
    MADE_RUN_DIRS[:] = [d for d in MADE_RUN_DIRS if d not in run_dirs]  # started: kept whatever happens
    with contextlib.ExitStack() as cleanup:
        run = Run(args, run_dirs, script, progress, cleanup)
        configs = [{k: v for k, v in dataclasses.asdict(a).items() if k != "resume"} for a in seed_args]
        if args.track:
            cleanup.callback(start_wandb(args, run_dirs[0], configs[0]))
        run.writers = [summary_writer(d) for d in run_dirs]
        cleanup.push(lambda failing, *_: close_writers(run.writers, failing is not None))  # those of the moment
        if not resuming:
            together = f" (trained in one process with seeds {[a.seed for a in seed_args]})" if len(configs) > 1 else ""
            for w, c in zip(run.writers, configs):
                table = "\n".join(f"|{k}|{v}|" for k, v in c.items())
                w.add_text("hyperparameters", "|param|value|\n|-|-|\n" + table + together)
        run.stop_signal, undo_signals = stop_on_signals(lambda name: stop_notice(name, run.started, run.iteration_s))
        cleanup.callback(undo_signals)
        cleanup.callback(quiet_third_party(os.path.join(run_dirs[0], THIRD_PARTY_LOG)))
        yield run


def start_wandb(args: Any, run_dir: str, config: dict) -> Callable[[], None]:
    """Starts the W&B run of --track; returns the function that ends it. Its id is the run
    directory's name, so that a resume continues the same W&B run instead of starting one anew."""
    import wandb

    name = os.path.basename(os.path.normpath(run_dir))
    wandb.init(
        project=args.wandb_project_name,
        entity=args.wandb_entity,
        sync_tensorboard=True,
        config=config,
        name=name,
        id=name,
        resume="allow",
        save_code=True,
    )
    return wandb.finish


def summary_writer(run_dir: str):
    """A TensorBoard writer of `run_dir`, in an event file no other writer shares: tensorboardX
    names event files by the second and opens them with "wb", so a second writer of the same folder
    in the same second (a resume right after a stop) would empty the first one's file."""
    from tensorboardX import SummaryWriter

    return SummaryWriter(run_dir, filename_suffix=f".{os.getpid()}.{time.time_ns()}")


def flush_writer(writer):
    """Everything `writer` was given, on disk; returns the writer to log to from now on.
    tensorboardX's flush() misses what still waits in its queue for the writer thread; close()
    drains it, so this closes `writer` and opens a new event file. W&B mirrors the event files."""
    writer.close()
    return summary_writer(writer.logdir)


def close_writers(writers: Sequence[Any], failing: bool) -> None:
    """Closes every writer. A close that fails (a full disk) is raised unless the run already fails,
    whose error is the one to show. A writer that failed is marked closed and its thread stopped:
    else tensorboardX's exit hook closes it again and its thread dies at exit, each with a traceback."""
    errors = []
    for w in writers:
        try:
            w.close()
        except OSError as e:
            errors.append(e)
            for file_writer in (getattr(w, "all_writers", None) or {}).values():
                events = file_writer.event_writer
                events._closed = True
                if events._worker is not None and events._worker.is_alive():
                    events._worker.stop()
    if errors and not failing:
        raise errors[0]


def keep_redrawing(bar, every_s: float = 10.0) -> Callable[[], None]:
    """Redraws the tqdm `bar` every `every_s` seconds from a daemon thread, so that its elapsed time
    moves while an iteration runs for minutes (a CPU) instead of looking hung; returns the function
    that stops it. The compiled iteration releases the GIL, so the thread gets to run."""
    import threading

    stop = threading.Event()

    def run() -> None:
        while not stop.wait(every_s):
            bar.refresh()

    thread = threading.Thread(target=run, name="redraw-progress", daemon=True)
    thread.start()

    def halt() -> None:
        stop.set()
        thread.join()

    return halt


def start_run(
    args: Any, script: str, resumable: Sequence[str], validate: Callable, ignored: Callable = lambda args: []
) -> tuple[Any, Optional[int], Optional[dict]]:
    """(args, step, meta) of a run or resume once every check it can fail has passed, before anything
    is built (seconds, not a compile): a resume's config (`resumed_args`, with the `resumable` flags
    given) and the step and meta of its checkpoint, else a usable --run-root (None, None); then
    `validate(args)`. A new run first names on stderr the flags that it ignores (`ignored(args)`)."""
    step = meta = None
    if args.resume is not None:
        args = resumed_args(args, script, resumable)
        step, meta = checkpoint_to_resume(args.resume, script)
    else:
        check_run_root(args.run_root)
    validate(args)
    print_ignored(script, lambda: ignored(args) if step is None else [])  # a resume's are parse_args's
    return args, step, meta


def env_step_progress(run: Run, host: dict, learner_steps: str) -> tuple[int, int, Any]:
    """(env steps per seed and iteration, iterations, progress bar of all seeds' env steps) of a run
    (rhpo_mjx, sacx_mjx) of --num-envs x --traj-len steps an iteration up to --total-env-steps, after
    the line on stderr that says so (`learner_steps`: how many an iteration runs)."""
    args, seeds = run.args, len(run.run_dirs)
    steps = args.num_envs * args.traj_len
    total = math.ceil(args.total_env_steps / steps)
    size = f"{seeds} seed(s) x {args.num_envs} envs x T={args.traj_len}, {learner_steps} per seed and iteration"
    print(f"{size}, {total} iterations", file=sys.stderr)
    done = min(host["iteration"], total) * steps * seeds
    return steps, total, run.progress_bar(total * steps * seeds, done, unit="step", unit_scale=True)


def show_progress(run: Run, bar: Any, host: dict, steps: int, seconds: float, updates: float, **postfix: str) -> None:
    """The perf scalars (`Run.log_perf`) and the progress bar of the iteration just counted: `steps`
    env steps per seed in `seconds` (also what a stop signal's notice says an iteration takes),
    `updates` learner updates of all seeds."""
    run.iteration_s, steps = seconds, steps * len(run.run_dirs)
    run.log_perf(host["env_steps"], seconds, steps, updates=updates)
    bar.update(steps)
    bar.set_postfix(sps=f"{steps / seconds:.0f}", ups=f"{updates / seconds:.1f}", ep=host["episodes"][0], **postfix)


def make_env(args: Any):
    """The env of --env (`envs.make`), with --episode-length where it is set (None or 0: the env's own)
    and the overrides of --env-config where the script has it (`parse_env_config`)."""
    import envs

    overrides = parse_env_config(getattr(args, "env_config", ()))
    if args.episode_length:
        overrides["episode_length"] = args.episode_length
    return envs.make(args.env, **overrides)
