"""The plumbing of a training run that the three scripts share, as a toolbox: each script's loop
body (its iteration, metrics, snapshots and evaluation cadence) stays in the script.

    start_wandb(args, run_dir, config)       W&B (--track), before the TensorBoard writers it mirrors
    summary_writer(run_dir) / flush_writer(w)   TensorBoard writers that a checkpoint flushes
    keep_redrawing(bar)                      the progress bar moves while an iteration runs for minutes
    stop_on_signals(notice)                  SIGINT/SIGTERM ask the run to stop after its iteration
    checkpoint_due(iteration, ...)           checkpoints by iterations and by wall time
    cpu_expectation(...)                     what a run will take on a CPU, said before it compiles
"""

from __future__ import annotations

import os
import sys
import time
from typing import Any, Callable


def start_wandb(args: Any, run_dir: str, config: dict) -> Callable[[], None]:
    """Starts the W&B run of --track (before the first TensorBoard writer, whose event files it
    mirrors: CleanRL's order); returns the function that ends it. Its id is the run directory's
    name, so that a resume continues the same W&B run instead of starting one without the past."""
    import wandb

    name = os.path.basename(os.path.normpath(run_dir))
    wandb.init(project=args.wandb_project_name, entity=args.wandb_entity, sync_tensorboard=True, config=config,
               name=name, id=name, resume="allow", save_code=True)
    return wandb.finish


CHECKPOINT_EVERY_S = 600.0
"""Default of every script's --checkpoint-every-s: a crash loses at most ~10 minutes (or one
iteration, where an iteration is longer), whatever the machine's speed."""


def checkpoint_due(iteration: int, every_iterations: int, seconds_since_last: float, every_seconds: float) -> bool:
    """Whether to checkpoint after `iteration`: every `every_iterations` iterations, and also once
    `every_seconds` of wall time have passed since the last checkpoint (0 turns either off)."""
    return bool((every_iterations and iteration % every_iterations == 0)
                or (every_seconds and seconds_since_last >= every_seconds))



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



def stop_notice(signal_name: str, started: bool, iteration_s: float | None) -> str:
    """The line printed as soon as a stop signal arrives: when the run will stop, and how to stop it now."""
    if not started:
        when = "once the compile ends (no iteration starts)"
    else:
        took = "under a second" if iteration_s and iteration_s < 1 else f"about {duration_text(iteration_s or 0)}"
        when = "after the iteration in flight" + (f" (one takes {took} here)" if iteration_s else "")
    return f"{signal_name}: the run stops {when} and writes a checkpoint; Ctrl-C again exits now, without one"


def stop_on_signals(notice: Callable[[str], str]) -> tuple[Callable[[], int], Callable[[], None]]:
    """From now on the first SIGINT or SIGTERM only asks the run to stop; returns (`received`,
    `undo`): `received()` is that signal's number, or 0. The line `notice(signal name)` is printed
    at once, and a second SIGINT ends the process at once (exit status 130), without a checkpoint.

    Python runs signal handlers in the main thread only between bytecodes, so not while a compiled
    iteration holds it for minutes (a CPU). The C-level handler also writes the signal's number to
    a pipe (`signal.set_wakeup_fd`), and a thread that waits on that pipe prints and exits."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():  # signals reach the main thread only
        return (lambda: 0), (lambda: None)
    received: list[int] = []
    read_fd, write_fd = os.pipe()
    os.set_blocking(write_fd, False)
    previous_fd = signal.set_wakeup_fd(write_fd, warn_on_full_buffer=False)
    previous = {s: signal.signal(s, lambda *_: None) for s in (signal.SIGINT, signal.SIGTERM)}

    def say(line: str) -> None:
        from tqdm import tqdm

        tqdm.write(line, file=sys.stderr)  # above the progress bar, not inside it

    def watch() -> None:
        while (byte := os.read(read_fd, 1)) != b"\0":
            signum = byte[0]
            if signum not in previous:
                continue
            if not received:
                received.append(signum)
                say(notice(signal.Signals(signum).name))
            elif signum == signal.SIGINT:
                say("SIGINT again: exiting now, without a checkpoint")
                sys.stderr.flush()
                os._exit(128 + signum)

    thread = threading.Thread(target=watch, name="stop-on-signals", daemon=True)
    thread.start()

    def undo() -> None:
        signal.set_wakeup_fd(previous_fd)
        for s, handler in previous.items():
            signal.signal(s, handler)
        os.write(write_fd, b"\0")
        thread.join()
        os.close(read_fd)
        os.close(write_fd)

    return (lambda: received[0] if received else 0), undo



def summary_writer(run_dir: str):
    """A TensorBoard writer of `run_dir`, in an event file no other writer shares: tensorboardX
    names event files by the second and opens them with "wb", so a second writer of the same folder
    in the same second (a resume right after a stop) would empty the first one's file."""
    from tensorboardX import SummaryWriter

    return SummaryWriter(run_dir, filename_suffix=f".{os.getpid()}.{time.time_ns()}")


def flush_writer(writer):
    """Everything `writer` was given, on disk, before a checkpoint says the run got that far (else
    a kill after the checkpoint leaves a hole in the curves that no resume fills); returns the
    writer to log to from now on. tensorboardX's flush() misses what still waits in its queue for
    the writer thread; close() drains it, so this closes `writer` and opens a new event file.
    W&B (--track) mirrors the event files."""
    writer.close()
    return summary_writer(writer.logdir)


# What an iteration costs on a 2-core CPU (jaxlib 0.10.2); measured: BENCHMARKS.md, On a CPU.
CPU_ENV_STEPS_PER_S = {"op3": 400.0, "jaco": 480.0}
CPU_UPDATE_S = 0.793  # one model or policy update of 64 trajectories x 50 steps
CPU_MEASURED_CORES = 2


def cpu_iteration_s(env_name: str, num_envs: int, traj_len: int, updates: int, batch_size: int) -> float:
    """Seconds per iteration on 2 CPU cores: env steps at the env's rate, plus updates scaled by B x T."""
    env_s = num_envs * traj_len / CPU_ENV_STEPS_PER_S.get(env_name, CPU_ENV_STEPS_PER_S["op3"])
    return env_s + updates * (batch_size / 64) * (traj_len / 50) * CPU_UPDATE_S


def duration_text(s: float) -> str:
    s = round(s)
    if s < 90:
        return f"{s:.0f} s"
    if s < 5400:
        return f"{s // 60:.0f} min {s % 60:.0f} s"
    return f"{s / 3600:.1f} h" if s < 172800 else f"{s / 86400:.1f} days"


def cpu_expectation(command: str, iterations: int, quick_flags: dict, warning: str, iteration_s: float,
                    quick_iteration_s: float) -> str:
    """Two lines for a run about to compile on a CPU: an iteration's time (`iteration_s`) and the
    run's (`iterations` of them, once episodes are full length), then `python COMMAND QUICK_FLAGS`,
    a run small enough to watch. `warning` is appended to the first line."""
    flags = " ".join(f"--{k.replace('_', '-')} {v}" for k, v in quick_flags.items())
    return (f"CPU ({os.cpu_count()} cores): an iteration of this size takes about {duration_text(iteration_s)} on "
            f"{CPU_MEASURED_CORES} cores (measured at the default size, scaled), the episode count moves when one "
            f"ends, and this run needs up to {iterations} iterations ({duration_text(iterations * iteration_s)}) once "
            f"episodes are full length{warning}.\n"
            f"For a quick look on a CPU: python {command} {flags} (about {duration_text(quick_iteration_s)} per iteration)")
