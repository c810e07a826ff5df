"""THE snapshot bank: the policies a SelMo run took along training, in one folder that only grows.

    bank_create(path, env, obs_bounds, config)       an empty bank (manifest.json, no chunks)
    bank_append(path, stacked_params, episodes, wall_times) -> size
    load_bank(path, expected_env) -> Bank            params stacked on a leading snapshot axis
    load_policy_bank(path, env, obs_size, act_size)  a run's bank, checked against an env's sizes
    export_bank(src, dst, stride=..., episode_range=..., indices=...)  a smaller bank

A bank is a manifest (format, env, the observation bounds its policies normalise with, the run's
config, code version) listing msgpack chunks of stacked policy params, each with its episodes,
wall times, size and sha256. A chunk is written first, then the manifest that lists it, both
atomically: a crash leaves at worst an unlisted chunk, never a bank that loads wrong. A resume
cuts the bank back to the snapshots its checkpoint counts (`bank_truncate`, after `bank_check`);
every reader checks each chunk against its checksum and refuses a damaged bank in one line.
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import time
from typing import Any, NamedTuple, Sequence

import numpy as np

from common._lazy import jax
from common.io import atomic_write_bytes, atomic_write_text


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
        sha = subprocess.run(
            ["git", "-C", here, "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", here, "status", "--porcelain", "--", os.path.basename(script)],
            capture_output=True,
            text=True,
            timeout=10,
        ).stdout.strip()
        return sha + ("-dirty" if dirty else "")
    except Exception:
        with open(script, "rb") as f:
            return "file-sha256:" + hashlib.sha256(f.read()).hexdigest()[:16]


def _read_manifest(path: str) -> dict:
    mpath = os.path.join(path, _MANIFEST)
    if os.path.isdir(path) and not os.path.exists(mpath) and any(n.startswith("chunk_") for n in os.listdir(path)):
        raise BankError(
            f"snapshot bank {path} is damaged ({_MANIFEST} missing, its chunks are there); "
            "restore it from an intact copy"
        )
    if not os.path.isdir(path) or not os.path.exists(mpath):
        raise BankError(f"no snapshot bank at {path}: pass the bank folder a selmo_mjx.py run wrote (runs/<run>/bank)")
    try:
        with open(mpath) as f:
            manifest = json.load(f)
    except (OSError, ValueError) as e:
        raise BankError(
            f"snapshot bank {path} is damaged ({_MANIFEST} unreadable: {e}); restore it from an intact copy"
        ) from None
    if manifest.get("format") != BANK_FORMAT or manifest.get("format_version") != BANK_VERSION:
        raise BankError(
            f"{path} is not a version-{BANK_VERSION} {BANK_FORMAT} (got format "
            f"{manifest.get('format')!r} v{manifest.get('format_version')!r})"
        )
    return manifest


def bank_create(
    path: str, env: str, obs_bounds, config: dict, version: str | None = None, extra: dict | None = None
) -> None:
    """Start an empty bank at `path` (refuses to overwrite one)."""
    if os.path.exists(os.path.join(path, _MANIFEST)):
        raise BankError(f"a snapshot bank already exists at {path}; pick another path or delete it")
    os.makedirs(path, exist_ok=True)
    manifest = dict(
        format=BANK_FORMAT,
        format_version=BANK_VERSION,
        env=env,
        obs_low=np.asarray(obs_bounds[0], np.float64).tolist(),
        obs_high=np.asarray(obs_bounds[1], np.float64).tolist(),
        obs_normaliser="fixed env bounds -> [-1, 1], clipped",
        config=config,
        code_version=version or code_version(),
        created=time.time(),
        chunks=[],
        **(extra or {}),
    )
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
    manifest["chunks"].append(
        dict(
            file=name,
            sha256=hashlib.sha256(data).hexdigest(),
            bytes=len(data),
            episodes=[int(e) for e in episodes],
            wall_times=[float(w) for w in wall_times],
        )
    )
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
        raise BankError(
            f"snapshot bank {path} is damaged ({_MANIFEST} lists {listed} snapshots, the checkpoint "
            f"{num_snapshots}); restore the bank from an intact copy"
        )
    if total != num_snapshots:
        raise BankError(
            f"snapshot bank {path} is damaged (no chunk of {_MANIFEST} ends at snapshot {num_snapshots}, "
            "where the checkpoint does); restore the bank from an intact copy"
        )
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
        ours = (name.startswith("chunk_") and name.endswith(".msgpack")) or name.startswith(
            (".chunk_", f".{_MANIFEST}.")
        )
        if ours and name not in listed:
            os.remove(os.path.join(path, name))


def _chunk_bytes(path: str, c: dict) -> bytes:
    """The bytes of the manifest's chunk entry `c`; a one-line BankError if missing or damaged."""
    try:
        with open(os.path.join(path, c["file"]), "rb") as f:
            data = f.read()
    except OSError:
        raise BankError(
            f"snapshot bank {path} is damaged (chunk {c['file']} missing); restore it from an intact copy or re-export"
        ) from None
    if len(data) != c["bytes"] or hashlib.sha256(data).hexdigest() != c["sha256"]:
        raise BankError(
            f"snapshot bank {path} is damaged (chunk {c['file']} fails its checksum); "
            "restore it from an intact copy or re-export"
        )
    return data


def load_bank(path: str, expected_env: str | None = None) -> Bank:
    """The whole bank with stacked params (numpy); refuses a damaged bank or the wrong env."""
    from flax import serialization

    manifest = _read_manifest(path)
    if expected_env is not None and manifest["env"] != expected_env:
        raise BankError(
            f"snapshot bank {path} holds {manifest['env']!r} policies, not {expected_env!r}: "
            f"pass a bank trained on {expected_env}"
        )
    chunks, structure = [], None
    for c in manifest["chunks"]:
        tree = serialization.msgpack_restore(_chunk_bytes(path, c))
        shapes = jax.tree.map(lambda x: x.shape[1:], tree)
        if structure is None:
            structure = shapes
        elif jax.tree.structure(shapes) != jax.tree.structure(structure) or jax.tree.leaves(shapes) != jax.tree.leaves(
            structure
        ):
            raise BankError(f"snapshot bank {path} is damaged (chunk {c['file']} has other parameter shapes)")
        chunks.append(tree)
    params = None
    if chunks:
        params = jax.tree.map(lambda *xs: np.concatenate(xs, axis=0), *chunks)
    episodes = np.asarray([e for c in manifest["chunks"] for e in c["episodes"]], np.int64)
    wall = np.asarray([w for c in manifest["chunks"] for w in c["wall_times"]], np.float64)
    meta = {k: v for k, v in manifest.items() if k != "chunks"}
    return Bank(
        params,
        episodes,
        wall,
        manifest["env"],
        np.asarray(manifest["obs_low"], np.float32),
        np.asarray(manifest["obs_high"], np.float32),
        manifest["config"],
        manifest["code_version"],
        meta,
    )


def export_bank(
    src: str,
    dst: str,
    stride: int | None = None,
    episode_range: tuple | None = None,
    indices: Sequence[int] | None = None,
) -> Bank:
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
    extra = {
        k: v
        for k, v in bank.meta.items()
        if k
        not in (
            "format",
            "format_version",
            "env",
            "obs_low",
            "obs_high",
            "obs_normaliser",
            "config",
            "code_version",
            "created",
        )
    }
    extra.update(exported_from=os.path.abspath(src), source_indices=sel.tolist())
    bank_create(dst, bank.env, bank.obs_bounds, bank.config, bank.code_version, extra)
    bank_append(dst, jax.tree.map(lambda x: x[sel], bank.params), bank.episodes[sel], bank.wall_times[sel])
    return load_bank(dst)


def load_policy_bank(path: str, env: str, obs_size: int, act_size: int) -> tuple[str, Bank]:
    """(folder, bank) of `path`: a selmo_mjx.py run directory (its bank/), a bank folder or its
    manifest.json, whose policies must fit env `env` (observation and action sizes); a one-line
    BankError for a missing, damaged, empty, wrong-env or wrong-shape bank."""
    if os.path.isfile(path):
        path = os.path.dirname(os.path.abspath(path))
    elif os.path.isdir(os.path.join(path, "bank")):
        path = os.path.join(path, "bank")
    bank = load_bank(path, expected_env=env)
    if len(bank) == 0 or bank.params is None:
        raise BankError(f"snapshot bank {path} is empty")
    p = bank.params["params"]
    try:
        out_dim, in_dim = int(p["mean"]["kernel"].shape[-1]), int(p["hidden_0"]["kernel"].shape[-2])
    except (KeyError, TypeError, IndexError):
        raise BankError(f"snapshot bank {path} is damaged (its parameters are not a selmo_mjx Policy)") from None
    if out_dim != act_size or in_dim != obs_size:
        raise BankError(
            f"snapshot bank {path} holds policies for obs {in_dim} / actions {out_dim}, "
            f"env {env!r} has obs {obs_size} / actions {act_size}"
        )
    return path, bank


SKILLS_JSON = "skills.json"
"""The snapshots a run of frozen skills started with (bank, positions, episodes, digest), in its run directory."""


def tree_digest(tree: Any) -> str:
    """sha256 (16 hex digits) of the bytes of a pytree's leaves."""
    h = hashlib.sha256()
    for x in jax.tree.leaves(tree):
        h.update(np.ascontiguousarray(np.asarray(x)).tobytes())
    return h.hexdigest()[:16]


def write_skills_record(
    run_dir: str, params: Any, bank_path: str | None, indices: Sequence[int], episodes: Sequence[int], **more: Any
) -> None:
    """`run_dir`/SKILLS_JSON: the bank, `more` (e.g. the phase), the bank positions and episodes of
    the stacked snapshot `params`, and their digest."""
    record = dict(bank=bank_path and os.path.abspath(bank_path), **more, indices=list(indices))
    record.update(episodes=list(episodes), digest=tree_digest(params))
    atomic_write_text(os.path.join(run_dir, SKILLS_JSON), json.dumps(record, indent=2))


def check_skills_record(run_dir: str, params: Any, indices: Sequence[int]) -> None:
    """Refuses (one line) to resume `run_dir` with snapshots other than those its SKILLS_JSON
    records, before anything is built."""
    path = os.path.join(run_dir, SKILLS_JSON)
    try:
        with open(path) as f:
            digest = json.load(f)["digest"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{path} is damaged ({type(e).__name__}: {e}); restore it from a copy") from None
    if digest != tree_digest(params):
        raise ValueError(
            f"the bank's snapshots {list(indices)} differ from the skills {run_dir} was trained "
            f"with ({SKILLS_JSON}; bank changed or moved?)"
        )
