"""Third-party log lines off the terminal: the warnings of the libraries the scripts drive (orbax
logs through absl) go to a run's THIRD_PARTY_LOG instead of into its progress bar, and so do the
unraisable "Event loop is closed" reports a failed orbax read or write leaves behind."""

from __future__ import annotations

import contextlib
import logging
import sys
from typing import Callable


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


def closed_loop_reports_to(log_path: str) -> None:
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
