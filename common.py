"""Shared infrastructure of selmo_mjx.py, rhpo_mjx.py and sacx_mjx.py, none of it the algorithms: the
snapshot bank, checkpoints, evaluation, plots, videos, atomic I/O, and the plumbing of a long
command-line run (flag checks, checkpoint timing, progress, quiet logs).

DESIGN.md allows one small helpers module because three scripts need the same checkpoint I/O,
evaluation protocol and plots; everything here is a function of its arguments and the files it is
pointed at (no state, no side effects at import; matplotlib is used through its object API and the Agg canvas, never pyplot, so importing
this module does not touch the global backend). The exceptions are the run plumbing's
`keep_redrawing` and `quiet_third_party`, which act on a progress bar and on loggers until undone.

Contents, top to bottom:
  - atomic file writes (`atomic_replace`, `atomic_write_bytes`, `atomic_write_text`) and file
    digests that find a damaged folder before a reader trips on it (`write_file_digests`,
    `file_digest_problem`)
  - command-line runs: flag checks (`check_flags`), checkpoints by iterations or wall time
    (`checkpoint_due`), the resume of a run without a checkpoint (`no_checkpoint_message`), a
    progress bar that moves during a long iteration (`keep_redrawing`), third-party warnings off
    the terminal (`quiet_third_party`)
  - the snapshot bank, THE bank format: a manifest and sha256-checked msgpack chunks of stacked
    policy params (`bank_create`, `bank_append`, `bank_truncate`, `load_bank`, `export_bank`)
  - checkpoints, THE checkpoint format of all three scripts: orbax, atomic, with leaf checksums
    and file digests (`save_checkpoint`, `restore_checkpoint`, `latest_checkpoint`)
  - offscreen rendering: is it there, and what to install if not (`offscreen_gl_problem`)
  - batched policy evaluation of a whole snapshot bank (`evaluate_policies`, `rollout`,
    `evaluate_bank`, which writes a run's emergence timeline and behaviour map)
  - smoothing (`exponential_smooth`), the one filter every plot uses
  - emergence timelines, paper Figs 3/4 (`write_timeline_csv`, `read_timeline_csv`, `plot_timeline`)
  - behaviour maps: each snapshot's behaviour descriptor, their distances, novelty and phases
    along training, a covering choice of snapshots, a PCA map (`behaviour_distances`, `novelty`,
    `segment_phases`, `farthest_point_sampling`, `pca_2d`, `write_behaviour_csv`,
    `read_behaviour_csv`, `plot_behaviour_map`)
  - learning curves, paper Fig 5 (`write_learning_curve_csv`, `log_learning_curves`,
    `read_learning_curve_csv`, `plot_learning_curves`)
  - videos (`rollout_frames`, `write_video`, `montage`, `select_snapshots`, `write_snapshot_videos`)
  - a CLI: `python common.py plot-curves --out fig5.png early=runs/a,runs/b none=runs/c`
           `python common.py plot-timeline runs/x/timeline.csv --out runs/x/timeline.png`

Smoothing (used for every plot): `exponential_smooth(y, sigma)` is a two-sided exponential
(Laplace) kernel in index units, s_i = sum_j w_ij y_j / sum_j w_ij with w_ij = exp(-|i - j| / sigma),
the sums running over the valid (non-NaN) points only, so edges are not pulled towards zero. It is
computed exactly in O(N) as a forward plus a backward exponential moving average. Being symmetric,
it does not shift the curve in time as a causal EMA would.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import errno
import functools
import hashlib
import importlib
import io
import json
import logging
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable, Iterable, Literal, Mapping, NamedTuple, Sequence

import numpy as np
import tyro


class _ImportedAtFirstUse:
    """A module that is imported when one of its attributes is first read. JAX takes seconds to
    import: the scripts' `--help` and their flag, run-directory and resume checks answer before it."""

    def __init__(self, name: str):
        self._name = name

    def __getattr__(self, attr: str):
        return getattr(importlib.import_module(self._name), attr)


jax = _ImportedAtFirstUse("jax")
jnp = _ImportedAtFirstUse("jax.numpy")


def _jit(**jit_kw) -> Callable:
    """`jax.jit(fn, **jit_kw)`, made at the first call rather than at import (`_ImportedAtFirstUse`)."""

    def wrap(fn: Callable) -> Callable:
        jitted = functools.cache(lambda: jax.jit(fn, **jit_kw))
        return functools.wraps(fn)(lambda *args, **kw: jitted()(*args, **kw))

    return wrap

# File names the scripts write into a run directory (so that plot commands can take run dirs).
TIMELINE_CSV = "timeline.csv"
TIMELINE_PNG = "timeline.png"
LEARNING_CURVE_CSV = "learning_curve.csv"
LEARNING_CURVE_COLUMNS = ("env_steps", "episodes", "eval_return_mean", "eval_return_std", "wall_time")

SMOOTHING_SIGMA = 1.5
"""Default smoothing scale (index units) of every plot, the paper's sigma."""

PLOT_DPI = 100
TIMELINE_PANEL_INCHES = (4.0, 3.2)
"""Size of one task panel of a timeline; the figure is `ncols x nrows` panels (`timeline_png_size`)."""
TIMELINE_MAX_COLS = 3
LEARNING_CURVE_INCHES = (7.0, 4.5)
"""Fixed size of the learning-curve figure: 700 x 450 pixels at PLOT_DPI."""


# ---------------------------------------------------------------------------------------------
# Atomic file writes, file digests
# ---------------------------------------------------------------------------------------------
@contextlib.contextmanager
def atomic_replace(path: str | os.PathLike, suffix: str | None = None):
    """Yields a temporary file path next to `path`; on a clean exit it replaces `path` atomically.

    The temporary file lives in the same directory (so `os.replace` is a rename on one file
    system), keeps `path`'s suffix unless `suffix` is given (tools like ffmpeg pick the format from
    it), is fsynced before the rename, and is removed if the block raises. Readers therefore see
    either the old file or the complete new one, never a partial write. Parent directories are
    created. Use it for writers that want a file name (imageio, np.save, pickle.dump to a path):

        with atomic_replace("runs/x/bank.npz") as tmp:
            np.savez(tmp, **arrays)
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # The temporary name ends with the final suffix: writers that pick the format from it work.
    final_suffix = path.suffix if suffix is None else suffix
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp" + final_suffix)
    os.close(fd)
    try:
        yield tmp
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
        with contextlib.suppress(OSError):  # make the rename itself durable where the OS allows
            dir_fd = os.open(path.parent, os.O_RDONLY)
            try:
                os.fsync(dir_fd)
            finally:
                os.close(dir_fd)
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.remove(tmp)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Writes `data` to `path` through a temporary file in the same directory and `os.replace`."""
    with atomic_replace(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """`atomic_write_bytes` of UTF-8 text."""
    atomic_write_bytes(path, text.encode("utf-8"))


FILE_DIGESTS = "files.sha256.json"


def _sha256_file(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            h.update(block)
    return h.hexdigest()


def write_file_digests(folder: str | os.PathLike) -> None:
    """Records the size and sha256 of every file below `folder` in `folder/FILE_DIGESTS` (atomic)."""
    folder = str(folder)
    files = {}
    for root, _, names in os.walk(folder):
        for name in names:
            rel = os.path.relpath(os.path.join(root, name), folder)
            if rel != FILE_DIGESTS:
                files[rel] = [os.path.getsize(os.path.join(folder, rel)), _sha256_file(os.path.join(folder, rel))]
    atomic_write_text(os.path.join(folder, FILE_DIGESTS), json.dumps(dict(sorted(files.items()))))


def file_digest_problem(folder: str | os.PathLike) -> str | None:
    """None if every file that `folder/FILE_DIGESTS` lists has its recorded size and sha256 (or
    there is no such list, as in folders written before it existed); else what is wrong, briefly."""
    path = os.path.join(str(folder), FILE_DIGESTS)
    if not os.path.exists(path):
        return None
    try:
        with open(path) as f:
            files = json.load(f)
    except (OSError, ValueError):
        return f"{FILE_DIGESTS} unreadable"
    for rel, (size, sha) in files.items():
        full = os.path.join(str(folder), rel)
        if not os.path.exists(full):
            return f"{rel} missing"
        if os.path.getsize(full) != size:
            return f"{rel} has {os.path.getsize(full)} of its {size} bytes"
        if _sha256_file(full) != sha:
            return f"{rel} fails its checksum"
    return None


# ---------------------------------------------------------------------------------------------
# Command-line runs
# ---------------------------------------------------------------------------------------------
def check_flags(args: Any, positive: Sequence[str] = (), non_negative: Sequence[str] = (),
                unit_interval: Sequence[str] = ()) -> None:
    """A one-line ValueError naming the first flag of `args` outside its range."""
    for names, ok, what in ((positive, lambda v: v > 0, "be positive"), (non_negative, lambda v: v >= 0, "be >= 0"),
                            (unit_interval, lambda v: 0 <= v <= 1, "lie in [0, 1]")):
        for name in names:
            if not ok(getattr(args, name)):
                raise ValueError(f"--{name.replace('_', '-')} must {what}, got {getattr(args, name)}")


def flag(field: str) -> str:
    """The command-line flag of an Args field: `num_envs` -> `--num-envs`."""
    return "--" + field.replace("_", "-")


def flag_text(field: str, value: Any) -> str:
    """How the flag of `field` set to `value` is written on a command line."""
    if isinstance(value, bool):
        return flag(field if value else f"no_{field}")
    if isinstance(value, (tuple, list)):
        return f"{flag(field)} {' '.join(map(str, value))}".rstrip()
    return f"{flag(field)} {value}"


def ignored_flags(args: Any, fields: Iterable[str], why: str) -> list[str]:
    """One line for each of `fields` that `args` sets away from its default, which the run ignores
    (`why` says why): a flag the user gave that changes nothing must not look as if it did."""
    default = type(args)()
    return [f"{flag_text(f, getattr(args, f))} is ignored: {why}" for f in fields if getattr(args, f) != getattr(default, f)]


def check_run_root(run_root: str) -> None:
    """A one-line ValueError unless run directories can be made in `run_root` (made if missing):
    checked before anything is built, so that an unusable folder is not found minutes later."""
    path = os.path.abspath(run_root)
    while not os.path.exists(path):
        path = os.path.dirname(path)
    if not os.path.isdir(path):
        raise ValueError(f"--run-root {run_root} cannot hold run directories: {path} is not a folder; "
                         "pass a folder (one that does not exist yet is made)")
    if not os.access(path, os.W_OK | os.X_OK):
        raise ValueError(f"--run-root {run_root} cannot hold run directories: {path} is not writable; "
                         "pass a folder you can write to")


CONFIG_JSON = "config.json"
"""The flags a run was started with, in its run directory; what --resume continues with."""


def _type_name(hint: Any) -> str:
    return hint.__name__ if isinstance(hint, type) else str(hint).replace("typing.", "")


def _typed(value: Any, hint: Any) -> Any:
    """`value` (read from JSON) as a value of the type `hint`, JSON lists as tuples; a TypeError if
    it is not one. Covers the types Args fields use: bool, int, float, str, Optional, Literal, tuples."""
    import types
    import typing

    origin, params = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in params:
            return None
        for p in params:
            with contextlib.suppress(TypeError):
                if p is not type(None):
                    return _typed(value, p)
    elif origin is Literal:
        if value in params:
            return value
    elif origin is tuple and isinstance(value, (list, tuple)):
        if len(params) == 2 and params[1] is Ellipsis:
            return tuple(_typed(v, params[0]) for v in value)
        if len(value) == len(params):
            return tuple(_typed(v, p) for v, p in zip(value, params))
    elif hint is float and isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    elif hint in (bool, int, str) and type(value) is hint:
        return value
    raise TypeError(f"not {_type_name(hint)}")


def config_args(cls: type, config: Mapping[str, Any], where: str, script: str) -> Any:
    """`cls(**config)`, each value checked against its field's type; a one-line ValueError naming
    `where` (the file it came from) for a key that `cls` lacks or a value of the wrong type."""
    import typing

    types_of = typing.get_type_hints(cls)
    hints = {f.name: types_of[f.name] for f in dataclasses.fields(cls)}
    unknown = sorted(set(config) - set(hints))
    if unknown:
        raise ValueError(f"{where} was not written by {script}: it sets {', '.join(unknown[:4])}"
                         f"{' and more' if len(unknown) > 4 else ''}, which {script} does not know; "
                         "use the script that wrote it")
    values = {}
    for name, value in config.items():
        try:
            values[name] = _typed(value, hints[name])
        except TypeError:
            raise ValueError(f"{where} is damaged: {name} is {value!r}, not of type {_type_name(hints[name])}; correct it "
                             "(the run logged its flags to TensorBoard as text) or start a new run") from None
    return cls(**values)


def read_run_config(run_dir: str, cls: type, script: str, upgrade: Callable[[dict], dict] = dict) -> Any:
    """The `cls` that `run_dir`/CONFIG_JSON holds (`config_args`), after `upgrade` has filled in
    what older runs lack; one-line ValueErrors that name the file and what to do."""
    path = os.path.join(run_dir, CONFIG_JSON)
    if not os.path.isfile(path):
        raise ValueError(f"{run_dir} has no {CONFIG_JSON}: pass a run directory that {script} wrote")
    try:
        with open(path) as f:
            config = json.load(f)
    except (OSError, ValueError) as e:
        raise ValueError(f"{path} is damaged ({type(e).__name__}: {e}); restore it from a copy (the run logged its "
                         "flags to TensorBoard as text) or start a new run") from None
    if not isinstance(config, dict):
        raise ValueError(f"{path} is damaged (a JSON {type(config).__name__}, not the run's flags); restore it from a "
                         "copy (the run logged its flags to TensorBoard as text) or start a new run")
    return config_args(cls, upgrade(config), path, script)


def write_run_config(run_dir: str, args: Any) -> None:
    """`args` as `run_dir`/CONFIG_JSON (atomic; `resume` left out): what the run is, and what a
    later resume continues with, the flags that an earlier resume changed included."""
    config = dataclasses.asdict(dataclasses.replace(args, resume=None))
    atomic_write_text(os.path.join(run_dir, CONFIG_JSON), json.dumps(config, indent=2))


def resumed_args(args: Any, script: str, resumable: Sequence[str], upgrade: Callable[[dict], dict] = dict) -> Any:
    """What a resume of `args.resume` runs: its CONFIG_JSON (`read_run_config`), with the
    `resumable` fields of `args`."""
    saved = read_run_config(args.resume, type(args), script, upgrade)
    return dataclasses.replace(saved, resume=args.resume, **{k: getattr(args, k) for k in resumable})


def parse_args(cls: type, argv: Sequence[str] | None, script: str, resumable: Sequence[str],
               upgrade: Callable[[dict], dict] = dict) -> Any:
    """The `cls` of a command line (tyro; `argv` None: sys.argv). With `--resume RUN` the run's
    CONFIG_JSON gives the defaults: a flag not given keeps the run's value, and a flag given, even
    at its default value, replaces it where it is in `resumable`; any other flag given is ignored,
    with one line on stderr that says so."""
    args = tyro.cli(cls, args=argv)
    if args.resume is None:
        return args
    saved = read_run_config(args.resume, cls, script, upgrade)
    given = tyro.cli(cls, args=argv, default=dataclasses.replace(saved, resume=args.resume))
    kept = {}
    for f in dataclasses.fields(cls):
        value, old = getattr(given, f.name), getattr(saved, f.name)
        if f.name not in (*resumable, "resume") and value != old:
            print(f"{script}: {flag_text(f.name, value)} is ignored: {args.resume} continues with its own "
                  f"{flag_text(f.name, old)} ({flag('resume')} in --help lists the flags a resume may change)",
                  file=sys.stderr)
            kept[f.name] = old
    return dataclasses.replace(given, **kept)


def check_seeds_and_replay(args: Any) -> None:
    """The checks rhpo_mjx and sacx_mjx share (their Args name these fields alike)."""
    if args.batch_size > args.replay_size or args.num_envs > args.replay_size:
        raise ValueError(f"--batch-size {args.batch_size} and --num-envs {args.num_envs} must not exceed "
                         f"--replay-size {args.replay_size}")
    if args.track and args.num_seeds > 1:  # W&B's TensorBoard sync follows one run per process
        raise ValueError("--track logs one W&B run per process: use --num-seeds 1 with --track "
                         "(TensorBoard gets every seed's logs either way)")
    if args.track:
        require_wandb()


def require_wandb() -> None:
    """Refuse --track before a run directory exists where W&B is not installed (an optional extra)."""
    try:
        import wandb  # noqa: F401
    except ImportError:
        raise ValueError("--track needs the wandb package: pip install -e \".[track]\" (or leave --track off; "
                         "TensorBoard logs are written either way)") from None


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


def no_checkpoint_message(run_dir: str, script: str) -> str:
    """The one line for `--resume` of a run directory that holds no complete checkpoint."""
    return (f"{run_dir} holds no complete checkpoint: the run stopped before it wrote its first one "
            f"(--checkpoint-every / --checkpoint-every-s), so there is nothing to continue from; run the "
            f"{script} command again without --resume (it starts a new run directory; {run_dir} can be deleted)")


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


# Python loggers of libraries these scripts drive whose warnings a user can do nothing about:
# orbax logs through absl (e.g. "Removing existing directory since it is not finalized" when a save
# was cut off by a kill), and such lines used to land inside the progress bar.
QUIET_LOGGERS = ("absl",)


THIRD_PARTY_LOG = "third_party.log"
"""Where in a run directory the warnings of `QUIET_LOGGERS` go (`quiet_third_party`)."""
_LOG_FORMAT = logging.Formatter("%(levelname)s %(name)s %(message)s")


class _ToFile(logging.Filter):
    """Lets records at level `through` and above pass; writes the others to a file (or drops them)."""

    def __init__(self, path: str | None, through: int):
        super().__init__()
        self.path, self.through = path, through

    def filter(self, record: logging.LogRecord) -> bool:
        if record.levelno >= self.through:
            return True
        if self.path:
            with contextlib.suppress(OSError), open(self.path, "a") as f:
                f.write(_LOG_FORMAT.format(record) + "\n")
        return False


def quiet_third_party(log_path: str | None = None, errors_too: bool = False) -> Callable[[], None]:
    """Keeps warnings of `QUIET_LOGGERS` off the terminal (the progress bar) from now on: they go
    to `log_path` (or nowhere); their errors still print unless `errors_too`. Returns the function
    that undoes it."""
    flt = _ToFile(log_path, logging.CRITICAL + 1 if errors_too else logging.ERROR)
    loggers = [logging.getLogger(name) for name in QUIET_LOGGERS]
    for lg in loggers:
        lg.addFilter(flt)

    def undo() -> None:
        for lg in loggers:
            lg.removeFilter(flt)

    return undo


def _closed_loop_reports_to(log_path: str) -> None:
    """From now on, the unraisable "Event loop is closed" errors go to `log_path`: after a failed
    orbax read or write, the TensorStore operations still in flight report into orbax's closed
    event loop, one traceback each (about 300 when a disk filled during a SelMo checkpoint)."""
    previous = sys.unraisablehook

    def hook(report) -> None:
        if isinstance(report.exc_value, RuntimeError) and "Event loop is closed" in str(report.exc_value):
            with contextlib.suppress(OSError), open(log_path, "a") as f:
                f.write(f"unraisable {report.exc_value!r}\n")
        else:
            previous(report)

    sys.unraisablehook = hook


class Stopped(Exception):
    """A run stopped by SIGINT or SIGTERM once its checkpoint was written (`stop_on_signals`); the
    command exits with 128 + `signum` (130, 143), as a shell reports a process the signal killed."""

    def __init__(self, signum: int, iteration: int, resume_command: str):
        import signal

        super().__init__(f"stopped by {signal.Signals(signum).name} at iteration {iteration}, with its checkpoint; "
                         f"continue with: {resume_command}")
        self.signum = signum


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


def os_error_text(e: OSError) -> str:
    """One line for a failed write or read: what, where, and what to do."""
    where = f" ({e.filename})" if e.filename else ""
    if e.errno == errno.ENOSPC:
        return (f"{e.strerror}{where}: free space on that disk; a run continues from its last checkpoint with "
                "--resume RUN (the checkpoints written so far are intact)")
    return f"{e.strerror or e}{where}"


def run_command(script: str, run: Callable[[], Any]) -> Any:
    """`run()` (a training or evaluation), ending the way a command line should: bad input and
    damaged files (ValueError, KeyError) and failed writes (OSError: a full disk) as one line
    `SCRIPT: error: ...` and exit status 1; a signal's stop (`Stopped`) as its one line and exit
    status 128 + signal; a Ctrl-C outside training as one line and exit status 130, at once (the
    computation in flight would otherwise hold the exit for minutes on a CPU)."""
    try:
        return run()
    except Stopped as e:
        print(f"{script}: {e}", file=sys.stderr)
        raise SystemExit(128 + e.signum) from None
    except (ValueError, KeyError) as e:
        raise SystemExit(f"{script}: error: {e}") from None
    except OSError as e:
        raise SystemExit(f"{script}: error: {os_error_text(e)}") from None
    except KeyboardInterrupt:
        print(f"{script}: interrupted (Ctrl-C); the checkpoints written so far are intact", file=sys.stderr, flush=True)
        os._exit(130)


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


# What an iteration of selmo_mjx.py costs on a 2-core CPU (jaxlib 0.10.2), measured:
#  - OP3 at the default size (1024 envs x 50 steps, 512 + 512 updates of B = 64 x T = 50), the
#    README's 2026-12-17 run: 15 min 40 s for the first iteration (940 s), after a 79 s compile.
#  - OP3's collect alone, 2026-12-18: 64 envs x 50 steps with 1 + 1 updates (--samples-per-insert 1)
#    took 8.0-10.1 s per iteration, ~400 env steps/s, with another test run on the same 2 cores.
#  - JACO's env alone (BENCHMARKS.md, bench_envs at 32 envs, 2026-12-17): ~480 control steps/s.
# The learner's share is the rest of the 940 s: (940 - 51,200 / 400) / 1024 = 0.793 s per update
# of 64 x 50 transitions. A size is scaled from these by its env steps and by its updates x B x T;
# JACO's learner takes OP3's update cost (its networks differ only in input and output widths).
# Check, 2026-12-18: selmo's OP3 quick look (`selmo_mjx.QUICK_LOOK`) scales to 59 s per iteration
# and measured 81-86 s per iteration while another test run shared the 2 cores (load average 3.4).
CPU_ENV_STEPS_PER_S = {"op3": 400.0, "jaco": 480.0}
CPU_UPDATE_S = 0.793  # one model or policy update of 64 trajectories x 50 steps
CPU_MEASURED_CORES = 2


def cpu_iteration_s(env_name: str, num_envs: int, traj_len: int, updates: int, batch_size: int) -> float:
    """Seconds per iteration on 2 CPU cores, scaled from the measurements above."""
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


# ---------------------------------------------------------------------------------------------
# Snapshot bank: a directory of stacked-parameter chunks and one atomically replaced manifest
# ---------------------------------------------------------------------------------------------
BANK_FORMAT = "selmo-mjx-snapshot-bank"
BANK_VERSION = 1
_MANIFEST = "manifest.json"


class BankError(ValueError):
    """A snapshot bank that cannot be used (missing, damaged, wrong env)."""


class Bank(NamedTuple):
    """A whole bank in memory: `params` is the policy param tree with a leading snapshot axis."""

    params: Any
    episodes: np.ndarray  # [S] completed episodes when each snapshot was taken
    wall_times: np.ndarray  # [S] seconds of training (over resumes) at each snapshot
    env: str
    obs_low: np.ndarray
    obs_high: np.ndarray
    config: dict
    code_version: str
    meta: dict  # the full manifest minus the chunk list

    @property
    def obs_bounds(self):
        return self.obs_low, self.obs_high

    def __len__(self):
        return len(self.episodes)


def code_version(script: str | None = None) -> str:
    """Git commit of the repository of `script` (default: this file) + '-dirty' if `script` has
    uncommitted changes, or a hash of the file outside git."""
    script = os.path.abspath(script or __file__)
    here = os.path.dirname(script)
    try:
        sha = subprocess.run(["git", "-C", here, "rev-parse", "HEAD"], capture_output=True, text=True,
                             timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", here, "status", "--porcelain", "--", os.path.basename(script)],
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return sha + ("-dirty" if dirty else "")
    except Exception:
        with open(script, "rb") as f:
            return "file-sha256:" + hashlib.sha256(f.read()).hexdigest()[:16]


def _read_manifest(path: str) -> dict:
    mpath = os.path.join(path, _MANIFEST)
    if os.path.isdir(path) and not os.path.exists(mpath) and any(n.startswith("chunk_") for n in os.listdir(path)):
        raise BankError(f"snapshot bank {path} is damaged ({_MANIFEST} missing, its chunks are there); "
                        "restore it from an intact copy")
    if not os.path.isdir(path) or not os.path.exists(mpath):
        raise BankError(f"no snapshot bank at {path}: pass the bank folder a selmo_mjx.py run wrote (runs/<run>/bank)")
    try:
        with open(mpath) as f:
            manifest = json.load(f)
    except (OSError, ValueError) as e:
        raise BankError(f"snapshot bank {path} is damaged ({_MANIFEST} unreadable: {e}); restore it from an intact copy") from None
    if manifest.get("format") != BANK_FORMAT or manifest.get("format_version") != BANK_VERSION:
        raise BankError(f"{path} is not a version-{BANK_VERSION} {BANK_FORMAT} (got format "
                        f"{manifest.get('format')!r} v{manifest.get('format_version')!r})")
    return manifest


def bank_create(path: str, env: str, obs_bounds, config: dict, version: str | None = None,
                extra: dict | None = None) -> None:
    """Start an empty bank at `path` (refuses to overwrite one)."""
    if os.path.exists(os.path.join(path, _MANIFEST)):
        raise BankError(f"a snapshot bank already exists at {path}; pick another path or delete it")
    os.makedirs(path, exist_ok=True)
    manifest = dict(format=BANK_FORMAT, format_version=BANK_VERSION, env=env,
                    obs_low=np.asarray(obs_bounds[0], np.float64).tolist(),
                    obs_high=np.asarray(obs_bounds[1], np.float64).tolist(),
                    obs_normaliser="fixed env bounds -> [-1, 1], clipped", config=config,
                    code_version=version or code_version(), created=time.time(), chunks=[], **(extra or {}))
    atomic_write_bytes(os.path.join(path, _MANIFEST), json.dumps(manifest).encode())


def bank_append(path: str, stacked_params, episodes: Sequence[int], wall_times: Sequence[float]) -> int:
    """Append snapshots (params with a leading axis of len(episodes)); returns the bank size.

    The chunk is written first (atomically), then the manifest that lists it (atomically): a crash
    leaves at worst an unlisted chunk file, never a bank that loads wrong.
    """
    from flax import serialization

    manifest = _read_manifest(path)
    n = len(episodes)
    leaves = jax.tree.leaves(stacked_params)
    if not leaves or any(np.shape(x)[0] != n for x in leaves) or len(wall_times) != n:
        raise ValueError("bank_append: every param leaf needs a leading axis of len(episodes) == len(wall_times)")
    data = serialization.msgpack_serialize(jax.tree.map(np.asarray, stacked_params))
    name = f"chunk_{len(manifest['chunks']):06d}_{os.getpid()}_{time.time_ns()}.msgpack"
    atomic_write_bytes(os.path.join(path, name), data)
    manifest["chunks"].append(dict(file=name, sha256=hashlib.sha256(data).hexdigest(), bytes=len(data),
                                   episodes=[int(e) for e in episodes], wall_times=[float(w) for w in wall_times]))
    atomic_write_bytes(os.path.join(path, _MANIFEST), json.dumps(manifest).encode())
    return sum(len(c["episodes"]) for c in manifest["chunks"])


def _kept_chunks(path: str, num_snapshots: int) -> tuple[dict, list]:
    """(manifest, the chunks that hold its first `num_snapshots` snapshots), each chunk checked
    against its checksum; a one-line BankError if the bank is missing, damaged or shorter."""
    if not os.path.exists(os.path.join(path, _MANIFEST)):
        raise BankError(f"snapshot bank {path} is damaged ({_MANIFEST} missing); restore it from an intact copy")
    manifest = _read_manifest(path)
    kept, total = [], 0
    for c in manifest["chunks"]:
        if total + len(c["episodes"]) > num_snapshots:
            break
        kept.append(c)
        total += len(c["episodes"])
    listed = sum(len(c["episodes"]) for c in manifest["chunks"])
    if listed < num_snapshots:
        raise BankError(f"snapshot bank {path} is damaged ({_MANIFEST} lists {listed} snapshots, the checkpoint "
                        f"{num_snapshots}); restore the bank from an intact copy")
    if total != num_snapshots:
        raise BankError(f"snapshot bank {path} is damaged (no chunk of {_MANIFEST} ends at snapshot {num_snapshots}, "
                        "where the checkpoint does); restore the bank from an intact copy")
    for c in kept:
        _chunk_bytes(path, c)
    return manifest, kept


def bank_check(path: str, num_snapshots: int) -> None:
    """Refuses (one-line BankError) a bank whose first `num_snapshots` snapshots, those a resumed
    checkpoint counts, are not all there and intact; changes nothing (`bank_truncate` cuts it)."""
    _kept_chunks(path, num_snapshots)


def bank_truncate(path: str, num_snapshots: int) -> None:
    """Keep only the first `num_snapshots` snapshots (chunk granularity; used on resume).

    The kept chunks are checked against their checksums first (a damaged bank is refused before
    any training would append to it), and afterwards the chunk and temporary files the manifest
    no longer lists are deleted: the snapshots taken after the checkpoint, and a chunk written
    just before a kill that never got into the manifest.
    """
    manifest, kept = _kept_chunks(path, num_snapshots)
    manifest["chunks"] = kept
    atomic_write_bytes(os.path.join(path, _MANIFEST), json.dumps(manifest).encode())
    listed = {c["file"] for c in kept}
    for name in os.listdir(path):  # only names this module writes: chunk_*.msgpack and their temporaries
        ours = (name.startswith("chunk_") and name.endswith(".msgpack")) or name.startswith((".chunk_", f".{_MANIFEST}."))
        if ours and name not in listed:
            os.remove(os.path.join(path, name))


def _chunk_bytes(path: str, c: dict) -> bytes:
    """The bytes of the manifest's chunk entry `c`; a one-line BankError if missing or damaged."""
    try:
        with open(os.path.join(path, c["file"]), "rb") as f:
            data = f.read()
    except OSError:
        raise BankError(f"snapshot bank {path} is damaged (chunk {c['file']} missing); "
                        "restore it from an intact copy or re-export") from None
    if len(data) != c["bytes"] or hashlib.sha256(data).hexdigest() != c["sha256"]:
        raise BankError(f"snapshot bank {path} is damaged (chunk {c['file']} fails its checksum); "
                        "restore it from an intact copy or re-export")
    return data


def load_bank(path: str, expected_env: str | None = None) -> Bank:
    """The whole bank with stacked params (numpy); refuses a damaged bank or the wrong env."""
    from flax import serialization

    manifest = _read_manifest(path)
    if expected_env is not None and manifest["env"] != expected_env:
        raise BankError(f"snapshot bank {path} holds {manifest['env']!r} policies, not {expected_env!r}: "
                        f"pass a bank trained on {expected_env}")
    chunks, structure = [], None
    for c in manifest["chunks"]:
        tree = serialization.msgpack_restore(_chunk_bytes(path, c))
        shapes = jax.tree.map(lambda x: x.shape[1:], tree)
        if structure is None:
            structure = shapes
        elif jax.tree.structure(shapes) != jax.tree.structure(structure) or jax.tree.leaves(shapes) != jax.tree.leaves(structure):
            raise BankError(f"snapshot bank {path} is damaged (chunk {c['file']} has other parameter shapes)")
        chunks.append(tree)
    params = None
    if chunks:
        params = jax.tree.map(lambda *xs: np.concatenate(xs, axis=0), *chunks)
    episodes = np.asarray([e for c in manifest["chunks"] for e in c["episodes"]], np.int64)
    wall = np.asarray([w for c in manifest["chunks"] for w in c["wall_times"]], np.float64)
    meta = {k: v for k, v in manifest.items() if k != "chunks"}
    return Bank(params, episodes, wall, manifest["env"], np.asarray(manifest["obs_low"], np.float32),
                np.asarray(manifest["obs_high"], np.float32), manifest["config"], manifest["code_version"], meta)


def export_bank(src: str, dst: str, stride: int | None = None, episode_range: tuple | None = None,
                indices: Sequence[int] | None = None) -> Bank:
    """Write a smaller bank at `dst` (one chunk) holding chosen snapshots of `src`.

    Selection, applied in this order: `indices` (snapshot positions), `episode_range` = (lo, hi)
    inclusive on episode counts (None for an open end), then every `stride`-th of what is left.
    """
    bank = load_bank(src)
    sel = np.arange(len(bank))
    if indices is not None:
        indices = np.asarray(indices, np.int64)
        if indices.size and (indices.min() < -len(bank) or indices.max() >= len(bank)):
            raise BankError(f"export_bank: indices out of range for a bank of {len(bank)} snapshots")
        sel = sel[indices]
    if episode_range is not None:
        lo, hi = episode_range
        ep = bank.episodes[sel]
        keep = np.ones(sel.shape, bool)
        if lo is not None:
            keep &= ep >= lo
        if hi is not None:
            keep &= ep <= hi
        sel = sel[keep]
    if stride is not None:
        if stride <= 0:
            raise BankError(f"export_bank: stride must be positive, got {stride}")
        sel = sel[::stride]
    if sel.size == 0:
        raise BankError("export_bank: the selection is empty")
    extra = {k: v for k, v in bank.meta.items() if k not in ("format", "format_version", "env", "obs_low", "obs_high",
                                                               "obs_normaliser", "config", "code_version", "created")}
    extra.update(exported_from=os.path.abspath(src), source_indices=sel.tolist())
    bank_create(dst, bank.env, bank.obs_bounds, bank.config, bank.code_version, extra)
    bank_append(dst, jax.tree.map(lambda x: x[sel], bank.params), bank.episodes[sel], bank.wall_times[sel])
    return load_bank(dst)


# ---------------------------------------------------------------------------------------------
# Checkpoints: orbax, the full train state of any script (a pytree) + a JSON dict of host state
# ---------------------------------------------------------------------------------------------
CHECKPOINTS = "checkpoints"
OLD_SACX_CHECKPOINT = "checkpoint.msgpack"  # sacx_mjx.py's format before the orbax one


class CheckpointError(ValueError):
    """A checkpoint that cannot be restored."""


def _ckpt_manager(run_dir: str, create: bool):
    import orbax.checkpoint as ocp

    return ocp.CheckpointManager(os.path.abspath(os.path.join(run_dir, CHECKPOINTS)),
                                 options=ocp.CheckpointManagerOptions(max_to_keep=2, create=create),
                                 item_handlers={"state": ocp.StandardCheckpointHandler(), "meta": ocp.JsonCheckpointHandler()})


@_jit()
def _checksums(leaves):
    """A wrapping uint32 sum of every leaf's bits: orbax stores no checksum, and a flipped bit in
    a replay or in params would otherwise restore silently."""

    def one(x):
        if x.dtype == jnp.bool_:
            u = x.astype(jnp.uint32)
        elif x.dtype.itemsize == 4:
            u = jax.lax.bitcast_convert_type(x, jnp.uint32)
        else:
            u = jax.lax.bitcast_convert_type(x, jnp.dtype(f"uint{8 * x.dtype.itemsize}")).astype(jnp.uint32)
        return jnp.sum(u, dtype=jnp.uint32)

    return [one(x) for x in leaves]


def _size_text(num_bytes: float) -> str:
    for unit, size in (("GB", 2**30), ("MB", 2**20)):
        if num_bytes >= size:
            return f"{num_bytes / size:.1f} {unit}"
    return f"{num_bytes / 2**10:.1f} KB"


def save_checkpoint(run_dir: str, step: int, state: Any, meta: dict) -> None:
    """Write `state` (any pytree of arrays) and `meta` (JSON) as checkpoint `step` of `run_dir`.

    Orbax writes into a temp folder and renames it when complete, so a crash never leaves a half
    checkpoint that restores; the two newest are kept. Each leaf's checksum goes into the meta,
    and every file's sha256 next to it, so that restore refuses a damaged checkpoint before orbax
    reads it: a failed orbax read raises one error but leaves thousands of lines of
    asyncio/TensorStore tracebacks on the terminal as the rest of its reads fail after it.

    A disk without room for the state's bytes is refused before orbax writes (an OSError ENOSPC
    whose one line says so): a write that fails halfway leaves hundreds of lines of orbax thread
    tracebacks. Those of a failure that still happens go to the run's THIRD_PARTY_LOG.
    """
    import orbax.checkpoint as ocp

    # Zero-size leaves (unused mjx.Data fields) cannot be saved; restore rebuilds them.
    leaves = {f"{i:05d}": x for i, x in enumerate(jax.tree.leaves(state)) if x.size}
    where = os.path.join(run_dir, CHECKPOINTS, str(step))
    os.makedirs(run_dir, exist_ok=True)
    need, free = sum(x.nbytes for x in leaves.values()), shutil.disk_usage(run_dir).free
    if free < need:
        raise OSError(errno.ENOSPC, f"No space left on device for a checkpoint of {_size_text(need)} "
                                    f"({_size_text(free)} free)", where)
    meta = {**meta, "checksums": [int(c) for c in jax.device_get(_checksums(list(leaves.values())))]}
    log = os.path.join(run_dir, THIRD_PARTY_LOG)
    restore_logs = quiet_third_party(log, errors_too=True)
    try:
        with _ckpt_manager(run_dir, create=True) as mgr:
            mgr.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(leaves), meta=ocp.args.JsonSave(meta)),
                     force=True)
            mgr.wait_until_finished()
    except Exception as e:  # orbax/tensorstore raise many types
        _closed_loop_reports_to(log)
        if "No space left on device" in str(e):
            raise OSError(errno.ENOSPC, "No space left on device", where) from None
        raise CheckpointError(f"checkpoint {where} could not be written ({type(e).__name__}: "
                              f"{(str(e).splitlines() or [''])[0][:120]}); details in {log}") from None
    finally:
        restore_logs()
    write_file_digests(where)


def latest_checkpoint(run_dir: str, script: str) -> int:
    """The newest complete checkpoint step of `run_dir`; a one-line CheckpointError if none."""
    if os.path.exists(os.path.join(run_dir, OLD_SACX_CHECKPOINT)) and not os.path.isdir(os.path.join(run_dir, CHECKPOINTS)):
        raise CheckpointError(f"{run_dir}/{OLD_SACX_CHECKPOINT} was written by the old checkpoint format of "
                              f"{script}, which this version no longer reads; start the run again without --resume")
    if not os.path.isdir(os.path.join(run_dir, CHECKPOINTS)):
        raise CheckpointError(no_checkpoint_message(run_dir, script))
    with _ckpt_manager(run_dir, create=False) as mgr:
        step = mgr.latest_step()
    if step is None:
        raise CheckpointError(no_checkpoint_message(run_dir, script))
    return step


def _damaged(where: str, problem: str) -> CheckpointError:
    return CheckpointError(f"{where} is damaged ({problem}); delete that folder to fall back to the previous one")


def checkpoint_to_resume(run_dir: str, script: str) -> tuple[int, dict]:
    """(step, meta) of the checkpoint a resume of `run_dir` continues from, its files checked
    against their sha256: what a resume checks before it builds anything, so that a run without a
    checkpoint or with a damaged one is refused with one line in seconds, not after a compile.
    `script` names the command to rerun in the message for a run without a checkpoint."""
    import orbax.checkpoint as ocp

    step = latest_checkpoint(run_dir, script)
    where = f"checkpoint {run_dir}/{CHECKPOINTS}/{step}"
    problem = file_digest_problem(os.path.join(run_dir, CHECKPOINTS, str(step)))
    if problem:
        raise _damaged(where, problem)
    restore_logs = quiet_third_party(os.path.join(run_dir, THIRD_PARTY_LOG), errors_too=True)
    try:
        with _ckpt_manager(run_dir, create=False) as mgr:
            meta = dict(mgr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"])
    except Exception as e:  # orbax raises many types; all mean the same to a user
        raise _damaged(where, f"its meta is unreadable: {type(e).__name__}") from None
    finally:
        restore_logs()
    return step, meta


def restore_checkpoint(run_dir: str, template: Any, script: str, step: int | None = None) -> tuple[Any, dict]:
    """Checkpoint `step` of `run_dir` (one that `checkpoint_to_resume` checked; None: the latest,
    checked here) shaped like `template` (arrays, or shapes from jax.eval_shape), and its meta; a
    one-line CheckpointError if missing, damaged or of another config. `script` names the command
    to rerun in the message for a run without a checkpoint."""
    import orbax.checkpoint as ocp

    if step is None:
        step = checkpoint_to_resume(run_dir, script)[0]
    where = f"checkpoint {run_dir}/{CHECKPOINTS}/{step}"
    t_leaves, treedef = jax.tree.flatten(template)
    default = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    abstract = {f"{i:05d}": jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=getattr(x, "sharding", None) or default)
                for i, x in enumerate(t_leaves) if x.size}
    log = os.path.join(run_dir, THIRD_PARTY_LOG)
    restore_logs = quiet_third_party(log, errors_too=True)
    try:
        with _ckpt_manager(run_dir, create=False) as mgr:
            # Shapes first: orbax reading arrays of other shapes fails only after TensorStore has
            # printed its errors (an unraisable traceback per array).
            stored = mgr.item_metadata(step)["state"]
            if set(stored) != set(abstract) or any(tuple(stored[k].shape) != a.shape or stored[k].dtype != a.dtype
                                                   for k, a in abstract.items()):
                raise CheckpointError(f"{where} does not match this config (the state's shapes differ): resume it "
                                      "with the flags it was written with")
            out = mgr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract),
                                                            meta=ocp.args.JsonRestore()))
    except CheckpointError:
        raise
    except Exception as e:  # orbax/tensorstore raise many types; all mean the same to a user
        _closed_loop_reports_to(log)
        msg = (str(e).splitlines() or [""])[0][:80]
        raise CheckpointError(f"{where} is damaged or from another config ({type(e).__name__}: {msg}); "
                              "delete that folder to fall back to the previous one") from None
    finally:
        restore_logs()
    stored = [out["state"][k] for k in abstract]
    meta = dict(out["meta"])
    checksums = meta.pop("checksums", None)  # None: an rhpo_mjx.py checkpoint from before they were stored
    if checksums is not None and [int(c) for c in jax.device_get(_checksums(stored))] != checksums:
        raise _damaged(where, "checksum mismatch")
    # Zero-size leaves: the template's own, or new ones placed like the rest (all committed to a
    # device, so that a jitted function called with the restored state does not compile anew).
    leaves = [out["state"][f"{i:05d}"] if x.size else x if isinstance(x, jax.Array)
              else jax.device_put(jnp.zeros(x.shape, x.dtype), getattr(x, "sharding", None) or default)
              for i, x in enumerate(t_leaves)]
    return jax.tree.unflatten(treedef, leaves), meta


# ---------------------------------------------------------------------------------------------
# Offscreen rendering
# ---------------------------------------------------------------------------------------------
# What each MUJOCO_GL backend loads, and how a user gets it (the library is what a fresh machine lacks).
_GL_NEEDS = {
    "osmesa": "libOSMesa (Debian/Ubuntu: apt-get install libosmesa6)",
    "egl": "libEGL and a GL driver (Debian/Ubuntu: apt-get install libegl1; NVIDIA: the driver's libEGL_nvidia)",
    "glfw": "a display and libglfw (on a headless machine set MUJOCO_GL=osmesa or MUJOCO_GL=egl)",
}


@functools.lru_cache(maxsize=None)
def offscreen_gl_problem(backend: str | None = None) -> str | None:
    """None if MuJoCo can open a GL context with `backend` (default: $MUJOCO_GL, else glfw), else
    one line naming the missing library and how to install it.

    The context is made in a child process: a missing library fails there without the noise of a
    half-built context's destructor, and a broken driver cannot take this process down with it.
    """
    backend = (backend or os.environ.get("MUJOCO_GL") or "glfw").lower()
    code = ("import os, sys\ntry:\n    import mujoco; c = mujoco.GLContext(8, 8); c.make_current(); c.free()\n"
            "except Exception as e:\n    print(f'{type(e).__name__}: {e}', flush=True); os._exit(1)")
    env = {**os.environ, "MUJOCO_GL": backend}
    try:
        r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    except subprocess.TimeoutExpired:
        r = None
    if r is not None and r.returncode == 0:
        return None
    lines = [] if r is None else [ln.strip() for ln in (r.stdout + r.stderr).splitlines() if ln.strip()]
    # "NullFunctionError: Attempt to call an undefined function OSMesaCreateContextExt: the library ..."
    why = ": ".join(lines[0].split(": ")[:2])[:160] if lines else (
        "timed out after 120 s" if r is None else f"exit status {r.returncode}")
    needs = _GL_NEEDS.get(backend, f"a GL library for MUJOCO_GL={backend}")
    return f"offscreen rendering is unavailable: MUJOCO_GL={backend} needs {needs} ({why})"


def require_offscreen_gl() -> None:
    """Fail before training, not after it, when the renderer that --capture-video needs is missing."""
    problem = offscreen_gl_problem()
    if problem:
        raise ValueError(f"--capture-video: {problem}")


# ---------------------------------------------------------------------------------------------
# Evaluation
# ---------------------------------------------------------------------------------------------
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


@_jit(static_argnums=(0, 1, 4))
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
    state = jax.tree.map(lambda x: jnp.broadcast_to(x, (num_snapshots, *x.shape)).reshape(batch, *x.shape[1:]),
                         jax.vmap(env.reset)(keys))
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
    init = (state, ~(state.done > 0), jnp.zeros((batch, len(env.task_names)), jnp.float32), jnp.zeros(batch, jnp.int32),
            zeros_f, zeros_f)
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
                    part = jnp.concatenate([jnp.asarray(part), jnp.repeat(jnp.asarray(x[stop - 1 : stop]), pad, axis=0)])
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


@_jit(static_argnums=(0, 1))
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


# ---------------------------------------------------------------------------------------------
# Smoothing
# ---------------------------------------------------------------------------------------------
def exponential_smooth(values: Sequence[float] | np.ndarray, sigma: float = SMOOTHING_SIGMA) -> np.ndarray:
    """Two-sided exponential-kernel smoothing of a 1-D series, in index units.

        s_i = sum_j exp(-|i - j| / sigma) y_j  /  sum_j exp(-|i - j| / sigma)

    where both sums run over the finite entries of `values` only (NaNs get weight 0 and are
    filled by their neighbours; the normalisation keeps the edges unbiased). sigma <= 0 returns
    a copy. Computed exactly in O(N): with a = exp(-1/sigma), the forward sum F_i = y_i + a F_{i-1}
    and the backward sum B_i = y_i + a B_{i+1} give sum_j a^|i-j| y_j = F_i + B_i - y_i.
    """
    y = np.asarray(values, dtype=np.float64)
    if y.ndim != 1:
        raise ValueError(f"exponential_smooth takes a 1-D series, got shape {y.shape}")
    if sigma <= 0 or y.size == 0:
        return y.copy()
    a = math.exp(-1.0 / sigma)
    valid = np.isfinite(y)
    w = valid.astype(np.float64)
    x = np.where(valid, y, 0.0)

    def two_sided(v):
        fwd, bwd = np.empty_like(v), np.empty_like(v)
        acc = 0.0
        for i in range(v.size):
            acc = v[i] + a * acc
            fwd[i] = acc
        acc = 0.0
        for i in range(v.size - 1, -1, -1):
            acc = v[i] + a * acc
            bwd[i] = acc
        return fwd + bwd - v

    num, den = two_sided(x), two_sided(w)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, num / np.where(den > 0, den, 1.0), np.nan)


def smoothing_label(sigma: float, unit: str = "points") -> str:
    """The caption text that states the smoothing of a plot (`unit`: what one index step is)."""
    if sigma <= 0:
        return "unsmoothed"
    return f"smoothed with a two-sided exponential kernel exp(-|i-j|/σ), σ = {sigma:g} {unit}"


# ---------------------------------------------------------------------------------------------
# Emergence timelines (paper Figs 3, 4)
# ---------------------------------------------------------------------------------------------
def _timeline_tasks(results: Mapping[str, Any]) -> list[str]:
    return [k[: -len("_mean")] for k in results if k.endswith("_mean") and k != "length_mean"]


def _csv_text(header: Sequence[str], columns: Sequence[np.ndarray]) -> str:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(header)
    for row in zip(*columns):
        writer.writerow([_fmt(v) for v in row])
    return buf.getvalue()


def _fmt(v) -> str:
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    v = float(v)
    return str(int(v)) if v.is_integer() and abs(v) < 2**53 else repr(v)


def write_timeline_csv(path: str | os.PathLike, episodes: Sequence[int], results: Mapping[str, np.ndarray]) -> None:
    """One row per snapshot: episodes, then every per-snapshot (1-D) column of `results`.

    With `evaluate_policies` output the columns are `episodes, {task}_mean, {task}_std, ...,
    length_mean`; per-rollout (2-D) arrays are not written. Atomic.
    """
    episodes = np.asarray(episodes)
    names = [k for k, v in results.items() if np.ndim(v) == 1]
    for k in names:
        if len(results[k]) != len(episodes):
            raise ValueError(f"results[{k!r}] has {len(results[k])} entries for {len(episodes)} snapshots")
    atomic_write_text(path, _csv_text(["episodes", *names], [episodes, *(np.asarray(results[k]) for k in names)]))


def _read_csv_columns(path: str | os.PathLike) -> dict[str, np.ndarray]:
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        raise ValueError(f"{path}: empty CSV")
    header, body = rows[0], rows[1:]
    if any(len(r) != len(header) for r in body):
        raise ValueError(f"{path}: rows do not match the header's {len(header)} columns")
    data = np.asarray(body, dtype=np.float64).reshape(len(body), len(header))
    return {name: data[:, i] for i, name in enumerate(header)}


def read_timeline_csv(path: str | os.PathLike) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """(episodes, results) from a `write_timeline_csv` file."""
    columns = _read_csv_columns(path)
    if "episodes" not in columns:
        raise ValueError(f"{path}: no 'episodes' column; is it a timeline CSV?")
    return columns.pop("episodes"), columns


def timeline_png_size(num_tasks: int) -> tuple[int, int]:
    """(width, height) in pixels of `plot_timeline`'s PNG for `num_tasks` panels."""
    ncols = min(num_tasks, TIMELINE_MAX_COLS)
    nrows = math.ceil(num_tasks / TIMELINE_MAX_COLS)
    return (round(TIMELINE_PANEL_INCHES[0] * ncols * PLOT_DPI), round(TIMELINE_PANEL_INCHES[1] * nrows * PLOT_DPI))


def _new_figure(width_in: float, height_in: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), dpi=PLOT_DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save_png(fig, path: str | os.PathLike) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=PLOT_DPI)  # no bbox_inches="tight": the size stays fixed
    atomic_write_bytes(path, buf.getvalue())


def plot_timeline(
    path: str | os.PathLike,
    episodes: Sequence[int],
    results: Mapping[str, np.ndarray],
    tasks: Sequence[str] | None = None,
    title: str = "",
    sigma: float = SMOOTHING_SIGMA,
    phases: Sequence[int] | None = None,
) -> None:
    """PNG of task return vs. training episodes, one panel per task (paper Figs 3/4).

    Each panel: the raw per-snapshot mean (thin, faint), the smoothed mean (line) and a band of
    +- the smoothed std over rollouts, smoothed with `exponential_smooth(., sigma)` over snapshot
    indices; the smoothing is stated in the caption. `tasks` defaults to every task in `results`.
    `phases` (one id per snapshot, `segment_phases`) shades the behaviour phases behind the curves,
    alternately light and darker grey and numbered, each band reaching halfway to the neighbouring
    snapshots. Size: `timeline_png_size(len(tasks))` pixels, at most 3 panels per row. Atomic.
    """
    tasks = list(_timeline_tasks(results) if tasks is None else tasks)
    if not tasks:
        raise ValueError("no tasks to plot")
    episodes = np.asarray(episodes, dtype=np.float64)
    order = np.argsort(episodes, kind="stable")
    episodes = episodes[order]
    num_rollouts = next((np.shape(results[f"{t}_returns"])[1] for t in tasks if f"{t}_returns" in results), None)
    bands = []  # (first episode, last episode, phase id) of each behaviour phase
    if phases is not None:
        phases = np.asarray(phases)[order]
        edges = np.concatenate([episodes[:1], (episodes[1:] + episodes[:-1]) / 2, episodes[-1:]])
        starts = np.flatnonzero(np.concatenate([[True], phases[1:] != phases[:-1]]))
        bands = [(edges[a], edges[b], phases[a]) for a, b in zip(starts, [*starts[1:], len(phases)])]
    ncols = min(len(tasks), TIMELINE_MAX_COLS)
    nrows = math.ceil(len(tasks) / TIMELINE_MAX_COLS)
    fig = _new_figure(TIMELINE_PANEL_INCHES[0] * ncols, TIMELINE_PANEL_INCHES[1] * nrows)
    axes = fig.subplots(nrows, ncols, squeeze=False)
    for ax, task in zip(axes.flat, tasks):
        mean = np.asarray(results[f"{task}_mean"], dtype=np.float64)[order]
        std = np.asarray(results.get(f"{task}_std", np.zeros_like(mean)), dtype=np.float64)[order]
        smooth_mean, smooth_std = exponential_smooth(mean, sigma), exponential_smooth(std, sigma)
        ax.plot(episodes, mean, color="C0", alpha=0.25, linewidth=0.8, label="mean (raw)")
        ax.plot(episodes, smooth_mean, color="C0", linewidth=1.8, label="mean (smoothed)")
        ax.fill_between(episodes, smooth_mean - smooth_std, smooth_mean + smooth_std, color="C0", alpha=0.2, label="± std")
        for b, (lo, hi, phase) in enumerate(bands):
            ax.axvspan(lo, hi, color="0.5", alpha=0.08 if b % 2 == 0 else 0.2, linewidth=0, zorder=0)
            ax.text((lo + hi) / 2, 0.98, str(phase), transform=ax.get_xaxis_transform(), ha="center", va="top",
                    fontsize="x-small", color="0.35")
        ax.set_title(task)
        ax.set_xlabel("training episodes")
        ax.set_ylabel("episode return")
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(tasks):]:
        ax.set_visible(False)
    axes.flat[0].legend(loc="best", fontsize="small")
    rollouts = f"{num_rollouts} rollouts" if num_rollouts else "rollouts"
    fig.suptitle(
        (title + "\n" if title else "")
        + f"mean ± std over {rollouts} (policy mean); {smoothing_label(sigma, 'snapshots')}"
        + ("\ngrey bands: behaviour phases, numbered (behaviour.csv)" if bands else ""),
        fontsize="small",
    )
    _save_png(fig, path)


# ---------------------------------------------------------------------------------------------
# Behaviour map: what each snapshot did (`evaluate_policies`' "behaviour" descriptors)
# ---------------------------------------------------------------------------------------------
BEHAVIOUR_CSV = "behaviour.csv"
BEHAVIOUR_MAP_PNG = "behaviour_map.png"
BEHAVIOUR_MAP_INCHES = (6.0, 5.0)
"""Fixed size of the behaviour map: 600 x 500 pixels at PLOT_DPI."""
NOVELTY_THRESHOLD = 0.5
"""Default novelty (`behaviour_distances` units) above which a snapshot starts a behaviour phase."""
MIN_PHASE_SNAPSHOTS = 3
"""Default shortest behaviour phase, in snapshots (`segment_phases`)."""


class BehaviourTable(NamedTuple):
    """A `BEHAVIOUR_CSV` file: one row per snapshot, in bank order."""

    episodes: np.ndarray  # [S] int
    phases: np.ndarray  # [S] int, `segment_phases`
    novelty: np.ndarray  # [S] `novelty`, inf for the first snapshot
    descriptors: np.ndarray  # [S, D]
    names: list[str]  # [D]


def behaviour_descriptor_names(feature_names: Sequence[str]) -> list[str]:
    """The columns of `evaluate_policies`' "behaviour": every feature's mean, then every one's std."""
    return [f"{n}_mean" for n in feature_names] + [f"{n}_std" for n in feature_names]


def standardise(x: np.ndarray) -> np.ndarray:
    """(S, D) z-scores of each column over the S rows (ddof 0). A column that does not vary (std at
    most 1e-6 of its largest magnitude: float32 noise of a constant) becomes 0 instead of noise."""
    x = np.asarray(x, np.float64)
    mean, std = x.mean(axis=0), x.std(axis=0)
    varies = std > 1e-6 * np.abs(x).max(axis=0)
    return np.where(varies, (x - mean) / np.where(varies, std, 1.0), 0.0)


def _standardised(descriptors) -> tuple[np.ndarray, int]:
    """`standardise`d descriptors and the number of columns that vary (at least 1)."""
    z = standardise(descriptors)
    return z, max(1, int(np.any(z != 0, axis=0).sum()))


def behaviour_distances(descriptors: np.ndarray) -> np.ndarray:
    """(S, S) distances between the snapshots' behaviours: Euclidean between `standardise`d
    descriptors, divided by sqrt(D'), D' the number of columns that vary. So 1 is a difference of
    one bank-wide std on every dimension (RMS), whatever the number of features (OP3's 60 and
    JACO's 30 alike), and two snapshots drawn at random from a bank lie about sqrt(2) apart."""
    z, dims = _standardised(descriptors)
    sq = np.sum(z * z, axis=1)
    d2 = np.maximum(sq[:, None] + sq[None, :] - 2.0 * z @ z.T, 0.0)
    np.fill_diagonal(d2, 0.0)
    return np.sqrt(d2 / dims)


def novelty(descriptors: np.ndarray) -> np.ndarray:
    """(S,) each snapshot's `behaviour_distances` to the nearest EARLIER one (bank order: training
    episodes); inf for the first, which has none. The standardisation is over the whole bank."""
    d = behaviour_distances(descriptors)
    earlier = np.tril(np.ones(d.shape, bool), k=-1)
    return np.where(earlier, d, np.inf).min(axis=1, initial=np.inf)


def segment_phases(descriptors: np.ndarray, threshold: float = NOVELTY_THRESHOLD,
                   min_length: int = MIN_PHASE_SNAPSHOTS) -> np.ndarray:
    """(S,) behaviour phase of each snapshot, 0, 1, ... along training (bank order).

    Criterion: snapshot i shows a NEW behaviour iff `novelty`(i) > `threshold`, i.e. it lies
    farther than `threshold` (`behaviour_distances` units) from every earlier snapshot. A new phase
    starts at such a snapshot once the current phase holds at least `min_length` snapshots; novel
    snapshots among a phase's first `min_length` belong to it. So a jump in behaviour gives one
    boundary where it happens, a drift faster than the threshold gives phases of `min_length`
    snapshots (not one per snapshot), and a slow drift, each snapshot near one before it, starts
    none, however far it goes in the end.
    """
    if not threshold >= 0:  # NaN too
        raise ValueError(f"the novelty threshold must be >= 0, got {threshold}")
    if min_length < 1:
        raise ValueError(f"min_length must be positive, got {min_length}")
    phases = np.zeros(len(descriptors), np.int64)
    phase = start = 0
    for i, nov in enumerate(novelty(descriptors)):  # the first's is inf, but its phase is 0
        if nov > threshold and i - start >= min_length:
            phase, start = phase + 1, i
        phases[i] = phase
    return phases


def farthest_point_sampling(descriptors: np.ndarray, k: int, exclude: Sequence[int] = (0,)) -> np.ndarray:
    """(k,) snapshot indices that cover the behaviour space, in the order picked.

    Greedy: each pick is the snapshot farthest (`behaviour_distances`) from its nearest among the
    excluded and the already picked ones, so the first is the one farthest from the excluded (by
    default index 0, a bank's initial policy), or with none excluded, from the centre of the
    descriptors. Excluded snapshots are never picked; ties go to the lower index (deterministic).
    """
    z, dims = _standardised(descriptors)
    exclude = np.asarray(exclude, np.int64)
    candidates = len(z) - len(np.unique(exclude))
    if not 0 < k <= candidates:
        raise ValueError(f"{k} snapshots asked of the {candidates} that can be picked "
                         f"({len(z)} in the bank, {len(np.unique(exclude))} excluded)")
    d = behaviour_distances(descriptors)
    nearest = d[exclude].min(axis=0) if exclude.size else np.sqrt(np.sum(z * z, axis=1) / dims)
    nearest[exclude] = -np.inf
    picks = []
    for _ in range(k):
        i = int(np.argmax(nearest))
        picks.append(i)
        nearest = np.minimum(nearest, d[i])
        nearest[picks] = -np.inf
    return np.asarray(picks, np.int64)


def pca_2d(descriptors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """((S, 2) coordinates, (2,) explained variance fractions) of the `standardise`d descriptors on
    their first two principal axes (numpy SVD). Each axis's sign puts its largest loading positive,
    so reruns do not mirror the map; an axis beyond the data's rank is 0."""
    z = standardise(descriptors)
    coords, explained = np.zeros((len(z), 2)), np.zeros(2)
    if z.size == 0 or not z.any():
        return coords, explained
    _, sv, vt = np.linalg.svd(z - z.mean(axis=0), full_matrices=False)
    for a in range(min(2, len(sv))):
        axis = vt[a] * np.sign(vt[a][np.argmax(np.abs(vt[a]))])
        coords[:, a] = z @ axis
        explained[a] = sv[a] ** 2 / np.sum(sv**2)
    return coords, explained


def write_behaviour_csv(path: str | os.PathLike, episodes: Sequence[int], descriptors: np.ndarray,
                        names: Sequence[str], phases: Sequence[int], novelty_values: Sequence[float]) -> None:
    """One row per snapshot: episodes, phase, novelty, then the descriptor columns `names`. Atomic."""
    descriptors = np.asarray(descriptors)
    if descriptors.shape != (len(episodes), len(names)) or not len(phases) == len(novelty_values) == len(episodes):
        raise ValueError(f"a behaviour table of {len(episodes)} snapshots x {len(names)} names got descriptors "
                         f"{descriptors.shape}, {len(phases)} phases and {len(novelty_values)} novelties")
    atomic_write_text(path, _csv_text(["episodes", "phase", "novelty", *names],
                                      [np.asarray(episodes), np.asarray(phases), np.asarray(novelty_values, np.float64),
                                       *descriptors.T]))


def read_behaviour_csv(path: str | os.PathLike) -> BehaviourTable:
    """The `write_behaviour_csv` file at `path`."""
    columns = _read_csv_columns(path)
    if list(columns)[:3] != ["episodes", "phase", "novelty"]:
        raise ValueError(f"{path}: not a behaviour table (its first columns must be episodes, phase, novelty)")
    names = list(columns)[3:]
    rows = len(columns["episodes"])
    return BehaviourTable(columns["episodes"].astype(np.int64), columns["phase"].astype(np.int64), columns["novelty"],
                          np.stack([columns[n] for n in names], axis=1) if names else np.zeros((rows, 0)), names)


def plot_behaviour_map(path: str | os.PathLike, episodes: Sequence[int], descriptors: np.ndarray,
                       results: Mapping[str, np.ndarray] | None = None, tasks: Sequence[str] = (),
                       title: str = "") -> None:
    """PNG of every snapshot's behaviour descriptor on the first two principal axes (`pca_2d`),
    coloured by training episode and joined in training order, with a star on the snapshot of the
    highest `{task}_mean` of `results` for each of `tasks`. `BEHAVIOUR_MAP_INCHES` x PLOT_DPI. Atomic."""
    coords, explained = pca_2d(descriptors)
    episodes = np.asarray(episodes, np.float64)
    fig = _new_figure(*BEHAVIOUR_MAP_INCHES)
    ax = fig.subplots()
    ax.plot(coords[:, 0], coords[:, 1], color="0.6", linewidth=0.6, zorder=1)
    points = ax.scatter(coords[:, 0], coords[:, 1], c=episodes, cmap="viridis", s=18, zorder=2)
    fig.colorbar(points, ax=ax, label="training episodes")
    for n, task in enumerate(tasks):  # each star smaller than the last: stars on one snapshot nest
        i = int(np.nanargmax(results[f"{task}_mean"]))
        ax.scatter(coords[i, 0], coords[i, 1], marker="*", s=320 * 0.7**n, color=f"C{(n + 1) % 10}", edgecolor="black",
                   zorder=3 + n, label=f"best {task}: episode {int(episodes[i])}")
    if tasks:
        ax.legend(loc="best", fontsize="small")
    ax.set_xlabel(f"PC 1 ({100 * explained[0]:.0f}% of the variance)")
    ax.set_ylabel(f"PC 2 ({100 * explained[1]:.0f}% of the variance)")
    ax.grid(alpha=0.3)
    ax.set_title((title + "\n" if title else "") + f"behaviour descriptors of {len(episodes)} snapshots "
                 "(z-scored, PCA); the line joins them in training order", fontsize="small")
    _save_png(fig, path)


# ---------------------------------------------------------------------------------------------
# Learning curves (paper Fig 5)
# ---------------------------------------------------------------------------------------------
def write_learning_curve_csv(path: str | os.PathLike, rows: Iterable[Mapping[str, float] | Sequence[float]]) -> None:
    """(Re)writes a learning-curve CSV atomically, columns `LEARNING_CURVE_COLUMNS`:

    env_steps, episodes, eval_return_mean, eval_return_std, wall_time (seconds since the start).
    `rows` are mappings with exactly these keys or sequences in this order. Scripts keep their
    rows in memory and rewrite the file after every evaluation (small, and never half-written).
    """
    columns: list[list[float]] = [[] for _ in LEARNING_CURVE_COLUMNS]
    for row in rows:
        if isinstance(row, Mapping):
            if set(row) != set(LEARNING_CURVE_COLUMNS):
                raise ValueError(f"learning-curve row keys {sorted(row)} != {list(LEARNING_CURVE_COLUMNS)}")
            values = [row[c] for c in LEARNING_CURVE_COLUMNS]
        else:
            values = list(row)
            if len(values) != len(LEARNING_CURVE_COLUMNS):
                raise ValueError(f"learning-curve row {values} must have {len(LEARNING_CURVE_COLUMNS)} values")
        for col, v in zip(columns, values):
            col.append(v)
    atomic_write_text(path, _csv_text(LEARNING_CURVE_COLUMNS, [np.asarray(c) for c in columns]))


def log_learning_curves(run_dirs: Sequence[str], writers: Sequence[Any], rows: list[list[dict]],
                        results: Mapping[str, np.ndarray], task: str, tasks: Sequence[str], env_steps: int,
                        episodes: Sequence[int], wall_time: float) -> None:
    """One evaluation of several seeds' policies (`evaluate_policies` results, seed i at index i):
    each seed's learning-curve row (appended to rows[i], rewritten to its run's LEARNING_CURVE_CSV)
    and its TensorBoard scalars eval/{t}_return_mean for each of `tasks` and eval/{task}_return_std."""
    for i, (run_dir, w) in enumerate(zip(run_dirs, writers)):
        row = dict(env_steps=env_steps, episodes=episodes[i], eval_return_mean=float(results[f"{task}_mean"][i]),
                   eval_return_std=float(results[f"{task}_std"][i]), wall_time=round(wall_time, 3))
        rows[i].append(row)
        write_learning_curve_csv(os.path.join(run_dir, LEARNING_CURVE_CSV), rows[i])
        for t in tasks:
            w.add_scalar(f"eval/{t}_return_mean", float(results[f"{t}_mean"][i]), env_steps)
        w.add_scalar(f"eval/{task}_return_std", row["eval_return_std"], env_steps)


def learning_curve_path(run: str | os.PathLike) -> Path:
    """A run directory's `LEARNING_CURVE_CSV`, or `run` itself if it is a file."""
    run = Path(run)
    return run / LEARNING_CURVE_CSV if run.is_dir() else run


def read_learning_curve_csv(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """{column: array} of a learning-curve CSV (or of a run directory's `learning_curve.csv`)."""
    path = learning_curve_path(path)
    columns = _read_csv_columns(path)
    missing = [c for c in LEARNING_CURVE_COLUMNS if c not in columns]
    if missing:
        raise ValueError(f"{path}: missing learning-curve columns {missing}")
    return columns


def aggregate_runs(
    curves: Sequence[Mapping[str, np.ndarray]], x: str = "env_steps", sigma: float = SMOOTHING_SIGMA
) -> dict[str, np.ndarray]:
    """Mean and std over seeds of `eval_return_mean` on a common x grid, then smoothed.

    Grid: if every run has the same x values, those; otherwise 200 evenly spaced points over the
    x range that ALL runs cover (runs are linearly interpolated onto it; no extrapolation). Then
    mean and population std across runs at each grid point, and both smoothed with
    `exponential_smooth(., sigma)` over grid indices. With a single run the band is that run's own
    `eval_return_std` (spread over evaluation episodes) instead, and "band" says which.
    Returns {"x", "mean", "std", "raw_mean", "num_runs", "band"}.
    """
    if not curves:
        raise ValueError("no runs to aggregate")
    xs = [np.asarray(c[x], dtype=np.float64) for c in curves]
    for xi in xs:
        if xi.size == 0:
            raise ValueError("a run has no evaluation rows")
        if np.any(np.diff(xi) < 0):
            raise ValueError(f"{x} must be non-decreasing within a run")
    if all(xi.shape == xs[0].shape and np.array_equal(xi, xs[0]) for xi in xs):
        grid = xs[0]
        ys = np.stack([np.asarray(c["eval_return_mean"], dtype=np.float64) for c in curves])
        stds = np.stack([np.asarray(c["eval_return_std"], dtype=np.float64) for c in curves])
    else:
        lo, hi = max(xi[0] for xi in xs), min(xi[-1] for xi in xs)
        if lo > hi:
            raise ValueError(f"the runs' {x} ranges do not overlap")
        grid = np.linspace(lo, hi, 200) if hi > lo else np.array([lo])
        ys = np.stack([np.interp(grid, xi, c["eval_return_mean"]) for xi, c in zip(xs, curves)])
        stds = np.stack([np.interp(grid, xi, c["eval_return_std"]) for xi, c in zip(xs, curves)])
    raw_mean = ys.mean(axis=0)
    spread, band = (ys.std(axis=0), "std over seeds") if len(curves) > 1 else (stds[0], "std over eval episodes")
    return {
        "x": grid,
        "mean": exponential_smooth(raw_mean, sigma),
        "std": exponential_smooth(spread, sigma),
        "raw_mean": raw_mean,
        "num_runs": np.asarray(len(curves)),
        "band": np.asarray(band),
    }


def plot_learning_curves(
    path: str | os.PathLike,
    runs_by_label: Mapping[str, Sequence[str | os.PathLike]],
    x: str = "env_steps",
    sigma: float = SMOOTHING_SIGMA,
    title: str = "",
    table_path: str | os.PathLike | None = None,
) -> dict[str, dict[str, np.ndarray]]:
    """One figure, one line per label (e.g. RHPO early/mid/late/none and SAC-X), paper Fig 5.

    `runs_by_label` maps a label to its runs (seeds): learning-curve CSVs or run directories
    holding `learning_curve.csv`. Each label is `aggregate_runs(..., x, sigma)`: smoothed mean
    line and +- std band. `x` is "env_steps" or "episodes". The PNG is `LEARNING_CURVE_INCHES` x
    `PLOT_DPI` = 700 x 450 pixels; `table_path` also writes the plotted numbers as CSV (label, x,
    mean, std, raw_mean, num_runs). Both atomic. Returns {label: aggregate}.
    """
    if x not in ("env_steps", "episodes"):
        raise ValueError(f"x must be 'env_steps' or 'episodes', got {x!r}")
    if not runs_by_label:
        raise ValueError("no labels to plot")
    aggregates = {}
    for label, runs in runs_by_label.items():
        if not runs:
            raise ValueError(f"label {label!r} has no runs")
        aggregates[label] = aggregate_runs([read_learning_curve_csv(r) for r in runs], x, sigma)

    fig = _new_figure(*LEARNING_CURVE_INCHES)
    ax = fig.subplots()
    for i, (label, agg) in enumerate(aggregates.items()):
        color = f"C{i % 10}"
        n = int(agg["num_runs"])
        ax.plot(agg["x"], agg["mean"], color=color, linewidth=1.8, label=f"{label} (n={n}, band: {agg['band']})")
        ax.fill_between(agg["x"], agg["mean"] - agg["std"], agg["mean"] + agg["std"], color=color, alpha=0.18)
    ax.set_xlabel("environment steps" if x == "env_steps" else "episodes")
    ax.set_ylabel("evaluation return")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize="small")
    ax.set_title((title + "\n" if title else "") + f"mean ± std; {smoothing_label(sigma, 'evaluation points')}", fontsize="small")
    _save_png(fig, path)

    if table_path is not None:
        header = ["label", "x", "mean", "std", "raw_mean", "num_runs"]
        buf = io.StringIO()
        writer = csv.writer(buf, lineterminator="\n")
        writer.writerow(header)
        for label, agg in aggregates.items():
            for xv, m, s, r in zip(agg["x"], agg["mean"], agg["std"], agg["raw_mean"]):
                writer.writerow([label, _fmt(xv), _fmt(m), _fmt(s), _fmt(r), int(agg["num_runs"])])
        atomic_write_text(table_path, buf.getvalue())
    return aggregates


# ---------------------------------------------------------------------------------------------
# Videos
# ---------------------------------------------------------------------------------------------
def _default_camera(env) -> str | int:
    """The model's first named camera (OP3: "track", which follows the robot), else the free one."""
    model = env.mj_model
    for i in range(model.ncam):
        name = model.camera(i).name
        if name:
            return name
    return -1


def rollout_frames(
    env,
    policy_fn,
    params,
    key: jax.Array,
    camera: str | int | None = None,
    height: int = 240,
    width: int = 320,
    until_done: bool = True,
) -> list[np.ndarray]:
    """RGB frames (H, W, 3) uint8 of one episode of the policy mean of one (unstacked) snapshot.

    Frame 0 is `env.reset(key)`, then one frame per control step, up to and including the step
    that ended the episode (`until_done`; else all `env.episode_length` steps). `camera` None picks
    the model's first named camera, else the free camera. Rendering goes through `env.render`
    (MuJoCo's renderer: set MUJOCO_GL=egl or osmesa on a headless machine).
    """
    traj = rollout(env, policy_fn, params, key)
    n = episode_end(traj["done"]) + 1 if until_done else len(traj["done"])
    template = traj["initial_data"]
    states = [template.replace(qpos=traj["qpos"][t], qvel=traj["qvel"][t]) for t in range(n)]
    camera = _default_camera(env) if camera is None else camera
    return env.render(states, height=height, width=width, camera=camera)


def _even(frame: np.ndarray) -> np.ndarray:
    """Edge-pads a frame to even height and width (H.264 with yuv420p needs them)."""
    h, w = frame.shape[:2]
    return np.pad(frame, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge") if (h % 2 or w % 2) else frame


def write_video(path: str | os.PathLike, frames: Sequence[np.ndarray], fps: float = 20.0) -> None:
    """Writes RGB uint8 frames as an H.264 mp4 (imageio's ffmpeg plugin), or a GIF if path ends in .gif.

    fps 20 = 1 / ctrl_dt of both envs (0.05 s), i.e. real time; pass `1 / env.ctrl_dt` to be
    explicit. Odd frame sizes are edge-padded to even ones (never rescaled). Atomic.
    """
    import imageio.v2 as imageio

    # imageio-ffmpeg starts ffmpeg in its own process group through a Python preexec_fn, which makes
    # the child run Python code between fork and exec: JAX then warns that fork() may deadlock.
    # Without it ffmpeg shares the process group, so a Ctrl-C reaches it too, as it does this process.
    os.environ.setdefault("IMAGEIO_FFMPEG_NO_PREVENT_SIGINT", "1")
    frames = [np.asarray(f, dtype=np.uint8) for f in frames]
    if not frames:
        raise ValueError("no frames to write")
    if any(f.shape != frames[0].shape or f.ndim != 3 or f.shape[2] != 3 for f in frames):
        raise ValueError("frames must all be (H, W, 3) of one size")
    path = Path(path)
    with atomic_replace(path) as tmp:
        if path.suffix.lower() == ".gif":
            imageio.mimwrite(tmp, frames, format="GIF", duration=1000.0 / fps, loop=0)
        else:
            writer = imageio.get_writer(
                tmp, format="FFMPEG", mode="I", fps=fps, codec="libx264", pixelformat="yuv420p",
                macro_block_size=1, ffmpeg_log_level="error",
            )
            try:
                for f in frames:
                    writer.append_data(_even(f))
            finally:
                writer.close()


def require_video_writer() -> None:
    """Fail before training, not after it, when the mp4 writer that --capture-video needs is missing."""
    try:
        import imageio_ffmpeg  # noqa: F401  (imageio's FFMPEG plugin)
    except ImportError:
        raise ValueError("--capture-video needs the imageio-ffmpeg package: pip install imageio-ffmpeg "
                         "(a dependency in pyproject.toml), or leave --capture-video off") from None


def montage(
    frame_lists: Sequence[Sequence[np.ndarray]],
    labels: Sequence[str] | None = None,
    ncols: int | None = None,
) -> list[np.ndarray]:
    """Tiles several videos (e.g. snapshots) side by side into one, each tile labelled on top.

    All frames must have one size. The montage lasts as long as the longest list; a shorter one
    (an episode that ended early) holds its last frame. `ncols` defaults to all in one row; empty
    grid cells are black. Labels are drawn in white on a dark strip across the tile's top.
    """
    from PIL import Image, ImageDraw, ImageFont

    if not frame_lists or any(len(fl) == 0 for fl in frame_lists):
        raise ValueError("montage needs at least one non-empty frame list")
    if labels is not None and len(labels) != len(frame_lists):
        raise ValueError(f"{len(labels)} labels for {len(frame_lists)} frame lists")
    h, w = np.shape(frame_lists[0][0])[:2]
    if any(np.shape(f)[:2] != (h, w) for fl in frame_lists for f in fl):
        raise ValueError("all frames of a montage must have one size")
    count = len(frame_lists)
    ncols = count if ncols is None else max(1, min(ncols, count))
    nrows = math.ceil(count / ncols)
    length = max(len(fl) for fl in frame_lists)
    font = ImageFont.load_default(size=max(10, h // 16))
    strip = max(12, h // 16) + 6

    def labelled(frame, label):
        if not label:
            return np.asarray(frame, dtype=np.uint8)
        image = Image.fromarray(np.asarray(frame, dtype=np.uint8))
        draw = ImageDraw.Draw(image, "RGBA")
        draw.rectangle([0, 0, w, strip], fill=(0, 0, 0, 150))
        draw.text((4, 2), label, fill=(255, 255, 255, 255), font=font)
        return np.asarray(image)

    out = []
    for t in range(length):
        canvas = np.zeros((nrows * h, ncols * w, 3), dtype=np.uint8)
        for i, fl in enumerate(frame_lists):
            r, c = divmod(i, ncols)
            canvas[r * h : (r + 1) * h, c * w : (c + 1) * w] = labelled(
                fl[min(t, len(fl) - 1)], labels[i] if labels is not None else ""
            )
        out.append(canvas)
    return out


def select_snapshots(
    episodes: Sequence[int],
    results: Mapping[str, np.ndarray] | None = None,
    at_episodes: Sequence[int] = (),
    best_on: Sequence[str] = (),
) -> list[tuple[int, str]]:
    """(snapshot index, label) pairs for videos: the snapshot nearest each of `at_episodes`, and
    the one with the highest `{task}_mean` for each task in `best_on` (needs `results`).
    Duplicates are kept once, in request order."""
    episodes = np.asarray(episodes)
    chosen: list[tuple[int, str]] = []
    for e in at_episodes:
        i = int(np.argmin(np.abs(episodes - e)))
        chosen.append((i, f"episode {int(episodes[i])}"))
    for task in best_on:
        if results is None or f"{task}_mean" not in results:
            raise ValueError(f"best_on={task!r} needs results with a {task}_mean column")
        i = int(np.nanargmax(results[f"{task}_mean"]))
        chosen.append((i, f"best {task}: episode {int(episodes[i])}"))
    seen, unique = set(), []
    for i, label in chosen:
        if i not in seen:
            seen.add(i)
            unique.append((i, label))
    return unique


def evaluate_bank(run_dir: str, env, bank: Bank, policy_fn: Callable, key: jax.Array, num_rollouts: int,
                  snapshot_chunk: int = 0, title: str = "", novelty_threshold: float = NOVELTY_THRESHOLD
                  ) -> dict[str, np.ndarray]:
    """Every snapshot of `bank` on every task of `env` (`evaluate_policies`), written to the run's
    emergence timeline, `run_dir`/TIMELINE_CSV and TIMELINE_PNG, and from the same rollouts its
    behaviour map: BEHAVIOUR_CSV (descriptors, `novelty`, `segment_phases` at `novelty_threshold`)
    and BEHAVIOUR_MAP_PNG; the phases are shaded on the timeline. Returns the results."""
    t0 = time.time()
    results = evaluate_policies(env, policy_fn, bank.params, key, num_rollouts=num_rollouts,
                                snapshot_chunk=snapshot_chunk or None)
    descriptors = results["behaviour"]
    phases = segment_phases(descriptors, novelty_threshold)
    write_timeline_csv(os.path.join(run_dir, TIMELINE_CSV), bank.episodes, results)
    write_behaviour_csv(os.path.join(run_dir, BEHAVIOUR_CSV), bank.episodes, descriptors,
                        behaviour_descriptor_names(env.behaviour_feature_names), phases, novelty(descriptors))
    caption = f"{title}: {len(bank)} snapshots x {num_rollouts} rollouts"
    plot_timeline(os.path.join(run_dir, TIMELINE_PNG), bank.episodes, results, tasks=env.task_names, title=caption,
                  phases=phases)
    plot_behaviour_map(os.path.join(run_dir, BEHAVIOUR_MAP_PNG), bank.episodes, descriptors, results, env.task_names,
                       title=caption)
    print(f"evaluated {len(bank)} snapshots x {num_rollouts} rollouts in {time.time() - t0:.1f} s: "
          f"{os.path.join(run_dir, TIMELINE_CSV)}, {TIMELINE_PNG}, {BEHAVIOUR_CSV} ({phases[-1] + 1} behaviour "
          f"phases at novelty > {novelty_threshold:g}), {BEHAVIOUR_MAP_PNG}")
    return results


def write_snapshot_videos(run_dir: str, env, bank: Bank, results: Mapping[str, np.ndarray] | None, policy_fn: Callable,
                          at_episodes: Sequence[int] = (), best_on: Sequence[str] = ()) -> list[str]:
    """mp4 of each chosen snapshot (`select_snapshots`; policy mean, one episode) and a labelled
    side-by-side montage, in `run_dir`/videos. Nothing chosen: the first, middle and last snapshot."""
    chosen = select_snapshots(bank.episodes, results, at_episodes, best_on)
    if not chosen:
        n = len(bank)
        chosen = select_snapshots(bank.episodes, None, [int(bank.episodes[i]) for i in sorted({0, n // 2, n - 1})])
    os.makedirs(os.path.join(run_dir, "videos"), exist_ok=True)
    fps = 1.0 / env.ctrl_dt
    clips, paths = [], []
    for i, label in chosen:
        frames = rollout_frames(env, policy_fn, take_snapshot(bank.params, i), jax.random.PRNGKey(i))
        path = os.path.join(run_dir, "videos", f"snapshot_{i:04d}_episode_{int(bank.episodes[i])}.mp4")
        write_video(path, frames, fps=fps)
        clips.append(frames)
        paths.append(path)
        print(f"video: {path} ({label})")
    if len(clips) > 1:
        path = os.path.join(run_dir, "videos", "montage.mp4")
        write_video(path, montage(clips, [label for _, label in chosen]), fps=fps)
        paths.append(path)
        print(f"video: {path}")
    return paths


# ---------------------------------------------------------------------------------------------
# TensorBoard scalars, read back without TensorBoard
# ---------------------------------------------------------------------------------------------
def read_scalars(run_dir: str | os.PathLike, prefixes: Sequence[str] = ()) -> dict[str, dict[str, list]]:
    """{tag: {"steps": [...], "values": [...]}} of the scalars in a run's event files, in write
    order, for tags starting with one of `prefixes` (all if empty). Reads the TFRecord framing with
    tensorboardX's protos, so it needs no TensorBoard install."""
    import glob
    import struct

    from tensorboardX.proto import event_pb2

    out: dict[str, dict[str, list]] = {}
    for path in sorted(glob.glob(os.path.join(run_dir, "events.out.tfevents.*"))):
        data = Path(path).read_bytes()
        pos = 0
        while pos + 12 <= len(data):  # record: u64 length, u32 crc, payload, u32 crc
            (n,) = struct.unpack("<Q", data[pos:pos + 8])
            if pos + 12 + n + 4 > len(data):  # the last record, cut off by a kill: TensorBoard skips it too
                break
            event = event_pb2.Event.FromString(data[pos + 12:pos + 12 + n])
            for v in event.summary.value:
                if v.HasField("simple_value") and (not prefixes or v.tag.startswith(tuple(prefixes))):
                    series = out.setdefault(v.tag, {"steps": [], "values": []})
                    series["steps"].append(int(event.step))
                    series["values"].append(float(v.simple_value))
            pos += 12 + n + 4
    return out


# ---------------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------------
@dataclasses.dataclass
class PlotCurves:
    """Plot learning curves of several labelled groups of runs into one figure (paper Fig 5)."""

    runs: tyro.conf.Positional[tuple[str, ...]]
    """LABEL=RUN[,RUN...] groups; a RUN is a run directory (with learning_curve.csv) or a CSV."""
    out: str = "learning_curves.png"
    """Output PNG; the plotted numbers go to the same name with .csv."""
    x: Literal["env_steps", "episodes"] = "env_steps"
    """x axis: env_steps or episodes."""
    sigma: float = SMOOTHING_SIGMA
    """Smoothing scale in evaluation points (0 = none)."""
    title: str = ""


@dataclasses.dataclass
class PlotTimeline:
    """Re-plot an emergence timeline from its CSV (paper Figs 3/4), with the behaviour phases of a
    behaviour.csv beside it (of the same snapshots) as bands."""

    csv: tyro.conf.Positional[str]
    """A timeline CSV, or a run directory holding timeline.csv."""
    out: str = ""
    """Output PNG; default: timeline.png next to the CSV."""
    tasks: tuple[str, ...] = ()
    """Tasks to plot; default: all in the CSV."""
    sigma: float = SMOOTHING_SIGMA
    title: str = ""


def parse_run_groups(specs: Sequence[str]) -> dict[str, list[str]]:
    """{"early": ["runs/a", "runs/b"]} from ["early=runs/a,runs/b"]; a label may repeat to add runs."""
    groups: dict[str, list[str]] = {}
    for spec in specs:
        label, sep, runs = spec.partition("=")
        if not sep or not label or not runs:
            raise ValueError(f"run group {spec!r} must look like LABEL=RUN[,RUN...]")
        groups.setdefault(label, []).extend(r for r in runs.split(",") if r)
    return groups


def main(argv: Sequence[str] | None = None) -> None:
    """`python common.py plot-curves ...` / `python common.py plot-timeline ...` (see --help)."""
    args = tyro.extras.subcommand_cli_from_dict(
        {"plot-curves": PlotCurves, "plot-timeline": PlotTimeline},
        args=argv,
        description="Plots of selmo-mjx runs.",
    )
    if isinstance(args, PlotCurves):
        groups = parse_run_groups(args.runs)
        table = str(Path(args.out).with_suffix(".csv"))
        plot_learning_curves(args.out, groups, x=args.x, sigma=args.sigma, title=args.title, table_path=table)
        print(f"wrote {args.out} and {table}")
    else:
        src = Path(args.csv)
        src = src / TIMELINE_CSV if src.is_dir() else src
        out = args.out or str(src.with_name(TIMELINE_PNG))
        episodes, results = read_timeline_csv(src)
        behaviour = src.with_name(BEHAVIOUR_CSV)
        table = read_behaviour_csv(behaviour) if behaviour.exists() else None
        phases = table.phases if table is not None and np.array_equal(table.episodes, episodes) else None
        plot_timeline(out, episodes, results, tasks=list(args.tasks) or None, title=args.title, sigma=args.sigma,
                      phases=phases)
        print(f"wrote {out}")


if __name__ == "__main__":
    main()
