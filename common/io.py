"""The files of a run, written so that a reader never sees half of one: atomic writes, the sha256
digests that find a damaged folder before a reader trips on it, and the CSV tables of a run.

    atomic_replace(path) -> a temporary name next to `path`, renamed over it on a clean exit
    write_file_digests(folder) / file_digest_problem(folder): sizes and sha256 of every file
    csv_text / read_csv_columns: the one CSV dialect (a header, then numbers) of every table

The tables, each written whole and atomically (a writer keeps its rows and rewrites the file):
  - TIMELINE_CSV, one row per snapshot of a bank: episodes, then each task's mean and std return
    over the rollouts and the mean episode length (`evaluate_policies` -> `write_timeline_csv`);
  - BEHAVIOUR_CSV, one row per snapshot: episodes, behaviour phase, novelty, then the behaviour
    descriptor (`common.behaviour` makes them);
  - LEARNING_CURVE_CSV, one row per evaluation during training: LEARNING_CURVE_COLUMNS.
The plot commands (`python -m common`) read them back, from a CSV or from a run directory.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import io
import json
import os
import tempfile
from pathlib import Path
from typing import Iterable, Mapping, NamedTuple, Sequence

import numpy as np


# The files the scripts write into a run directory (so that the plot commands can take run directories).
TIMELINE_CSV = "timeline.csv"
TIMELINE_PNG = "timeline.png"
LEARNING_CURVE_CSV = "learning_curve.csv"
LEARNING_CURVE_COLUMNS = ("env_steps", "episodes", "eval_return_mean", "eval_return_std", "wall_time")


BEHAVIOUR_CSV = "behaviour.csv"
BEHAVIOUR_MAP_PNG = "behaviour_map.png"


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
    """None if every file that `folder/FILE_DIGESTS` lists has its recorded size and sha256; else
    what is wrong, briefly (the list itself missing too)."""
    path = os.path.join(str(folder), FILE_DIGESTS)
    if not os.path.exists(path):
        return f"{FILE_DIGESTS} missing"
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


def csv_text(header: Sequence[str], columns: Sequence[np.ndarray]) -> str:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(header)
    for row in zip(*columns):
        writer.writerow([csv_value(v) for v in row])
    return buf.getvalue()


def csv_value(v) -> str:
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    v = float(v)
    return str(int(v)) if v.is_integer() and abs(v) < 2**53 else repr(v)


def read_csv_columns(path: str | os.PathLike) -> dict[str, np.ndarray]:
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        raise ValueError(f"{path}: empty CSV")
    header, body = rows[0], rows[1:]
    if any(len(r) != len(header) for r in body):
        raise ValueError(f"{path}: rows do not match the header's {len(header)} columns")
    data = np.asarray(body, dtype=np.float64).reshape(len(body), len(header))
    return {name: data[:, i] for i, name in enumerate(header)}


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
    atomic_write_text(path, csv_text(["episodes", *names], [episodes, *(np.asarray(results[k]) for k in names)]))


def read_timeline_csv(path: str | os.PathLike) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """(episodes, results) from a `write_timeline_csv` file."""
    columns = read_csv_columns(path)
    if "episodes" not in columns:
        raise ValueError(f"{path}: no 'episodes' column; is it a timeline CSV?")
    return columns.pop("episodes"), columns


class BehaviourTable(NamedTuple):
    """A `BEHAVIOUR_CSV` file: one row per snapshot, in bank order."""

    episodes: np.ndarray  # [S] int
    phases: np.ndarray  # [S] int, `segment_phases`
    novelty: np.ndarray  # [S] `novelty`, inf for the first snapshot
    descriptors: np.ndarray  # [S, D]
    names: list[str]  # [D]


def write_behaviour_csv(
    path: str | os.PathLike,
    episodes: Sequence[int],
    descriptors: np.ndarray,
    names: Sequence[str],
    phases: Sequence[int],
    novelty_values: Sequence[float],
) -> None:
    """One row per snapshot: episodes, phase, novelty, then the descriptor columns `names`. Atomic."""
    descriptors = np.asarray(descriptors)
    if descriptors.shape != (len(episodes), len(names)) or not len(phases) == len(novelty_values) == len(episodes):
        raise ValueError(
            f"a behaviour table of {len(episodes)} snapshots x {len(names)} names got descriptors "
            f"{descriptors.shape}, {len(phases)} phases and {len(novelty_values)} novelties"
        )
    atomic_write_text(
        path,
        csv_text(
            ["episodes", "phase", "novelty", *names],
            [np.asarray(episodes), np.asarray(phases), np.asarray(novelty_values, np.float64), *descriptors.T],
        ),
    )


def read_behaviour_csv(path: str | os.PathLike) -> BehaviourTable:
    """The `write_behaviour_csv` file at `path`."""
    columns = read_csv_columns(path)
    if list(columns)[:3] != ["episodes", "phase", "novelty"]:
        raise ValueError(f"{path}: not a behaviour table (its first columns must be episodes, phase, novelty)")
    names = list(columns)[3:]
    rows = len(columns["episodes"])
    return BehaviourTable(
        columns["episodes"].astype(np.int64),
        columns["phase"].astype(np.int64),
        columns["novelty"],
        np.stack([columns[n] for n in names], axis=1) if names else np.zeros((rows, 0)),
        names,
    )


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
    atomic_write_text(path, csv_text(LEARNING_CURVE_COLUMNS, [np.asarray(c) for c in columns]))


def learning_curve_path(run: str | os.PathLike) -> Path:
    """A run directory's `LEARNING_CURVE_CSV`, or `run` itself if it is a file."""
    run = Path(run)
    return run / LEARNING_CURVE_CSV if run.is_dir() else run


def read_learning_curve_csv(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """{column: array} of a learning-curve CSV (or of a run directory's `learning_curve.csv`)."""
    path = learning_curve_path(path)
    columns = read_csv_columns(path)
    missing = [c for c in LEARNING_CURVE_COLUMNS if c not in columns]
    if missing:
        raise ValueError(f"{path}: missing learning-curve columns {missing}")
    return columns
