"""How a command of the three scripts ends: one line on stderr and an exit status for each way.

    run_command(script, run)                    bad input, a full disk, a signal -> one line, exit 1/130/143
    received, undo = stop_on_signals(notice)    during training (`common.session`): SIGINT or SIGTERM
                                                asks the run to stop after the iteration in flight
    raise Stopped(signum, iteration, resume)    the loop's end once that checkpoint is written

Before training starts (imports, the env and learner build) SIGTERM ends the command as Ctrl-C
does. A run directory this command made (`new_run_dirs` lists it in MADE_RUN_DIRS) whose session
has not started when the command fails or is interrupted is removed: it holds only its config.json
(and an empty bank), it could not be resumed, and bad input writes nothing.
"""

from __future__ import annotations

import errno
import os
import shutil
import signal
import sys
from typing import Any, Callable

from common.cpu import duration_text

MADE_RUN_DIRS: list[str] = []
"""The run directories the command in progress made (`common.new_run_dirs`)."""


class Stopped(Exception):
    """A run stopped by SIGINT or SIGTERM once its checkpoint was written (`stop_on_signals`); the
    command exits with 128 + `signum` (130, 143), as a shell reports a process the signal killed."""

    def __init__(self, signum: int, iteration: int, resume_command: str):
        super().__init__(
            f"stopped by {signal.Signals(signum).name} at iteration {iteration}, with its checkpoint; "
            f"continue with: {resume_command}"
        )
        self.signum = signum


class Interrupted(KeyboardInterrupt):
    """SIGTERM before training started, raised in the main thread as Ctrl-C raises KeyboardInterrupt."""

    signum = signal.SIGTERM


def remove_unstarted_run_dirs() -> list[str]:
    """Removes the run directories of MADE_RUN_DIRS, those whose session has not started; returns them."""
    removed = [d for d in MADE_RUN_DIRS if os.path.isdir(d)]
    for d in removed:
        shutil.rmtree(d, ignore_errors=True)
    MADE_RUN_DIRS.clear()
    return removed


def os_error_text(e: OSError, removed: list[str]) -> str:
    """One line for a failed write or read: what, where, and what to do (`removed`: the unstarted run
    directories taken away, after which there is nothing to resume)."""
    where = f" ({e.filename})" if e.filename else ""
    if e.errno != errno.ENOSPC:
        return f"{e.strerror or e}{where}"
    if removed:
        return f"{e.strerror}{where}: free space on that disk and start the run again ({', '.join(removed)} removed)"
    return (
        f"{e.strerror}{where}: free space on that disk; a run with a checkpoint continues from its last "
        "one with --resume RUN (the checkpoints written so far are intact)"
    )


def run_command(script: str, run: Callable[[], Any]) -> Any:
    """`run()` (a training or evaluation), ending the way a command line should: bad input and
    damaged files (ValueError, KeyError) and failed writes (OSError: a full disk) as one line
    `SCRIPT: error: ...` and exit status 1; a signal's stop (`Stopped`) as its one line and exit
    status 128 + signal; a Ctrl-C or SIGTERM outside training as one line and exit status 130 or
    143, at once (the computation in flight would otherwise hold the exit for minutes on a CPU)."""

    def on_sigterm(signum, frame):
        raise Interrupted()

    MADE_RUN_DIRS.clear()
    previous = signal.signal(signal.SIGTERM, on_sigterm) if _main_thread() else None
    try:
        return run()
    except Stopped as e:
        print(f"{script}: {e}", file=sys.stderr)
        raise SystemExit(128 + e.signum) from None
    except (ValueError, KeyError) as e:
        remove_unstarted_run_dirs()
        raise SystemExit(f"{script}: error: {e}") from None
    except OSError as e:
        raise SystemExit(f"{script}: error: {os_error_text(e, remove_unstarted_run_dirs())}") from None
    except KeyboardInterrupt as e:
        signum = getattr(e, "signum", signal.SIGINT)
        removed = remove_unstarted_run_dirs()
        what = "SIGTERM" if signum == signal.SIGTERM else "Ctrl-C"
        outcome = (
            f"{', '.join(removed)} removed (it had not started)"
            if removed
            else "the checkpoints written so far are intact"
        )
        print(f"{script}: interrupted ({what}); {outcome}", file=sys.stderr, flush=True)
        os._exit(128 + signum)
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


def stop_notice(signal_name: str, started: bool, iteration_s: float | None) -> str:
    """The line printed as soon as a stop signal arrives: when the run will stop, and how to stop it now."""
    if not started:
        when = "once the compile or evaluation in flight ends (about a minute on a GPU, minutes on a CPU)"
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
    import threading

    if not _main_thread():  # signals reach the main thread only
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
