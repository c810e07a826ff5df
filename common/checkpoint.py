"""THE checkpoint format of all three scripts: the full train state (any pytree of arrays: params,
optimisers, replays, envs, RNG keys) with orbax, plus a JSON dict of the host's counters (`meta`).

    save_checkpoint(run_dir, step, state, meta)      run_dir/checkpoints/STEP, the two newest kept
    checkpoint_to_resume(run_dir, script) -> (step, meta)   checked in seconds, before a compile
    restore_checkpoint(run_dir, template, script, step) -> (state, meta)

A save checks the disk has room for the state's bytes, stores each leaf's checksum (a wrapping
uint32 sum of its bits) in the meta, lets orbax write into a temporary folder that it renames
when complete, and then records every file's sha256 next to it (`common.io`). A restore checks
those digests first (orbax reading a damaged file leaves thousands of lines of tracebacks), the
shapes against the template's, then the leaf checksums; each refusal is one CheckpointError line.
Zero-size leaves (unused mjx.Data fields) are not stored; a restore rebuilds them from the template.
"""

from __future__ import annotations

import errno
import os
import shutil
from typing import Any, Iterator

import numpy as np

from common._lazy import jax, jit_at_first_call, jnp
from common.cli import write_run_config
from common.io import file_digest_problem, write_file_digests
from common.logs import THIRD_PARTY_LOG, closed_loop_reports_to, quiet_third_party


CHECKPOINTS = "checkpoints"


class CheckpointError(ValueError):
    """A checkpoint that cannot be restored."""


def _ckpt_manager(run_dir: str, create: bool):
    import orbax.checkpoint as ocp

    return ocp.CheckpointManager(
        os.path.abspath(os.path.join(run_dir, CHECKPOINTS)),
        options=ocp.CheckpointManagerOptions(max_to_keep=2, create=create),
        item_handlers={"state": ocp.StandardCheckpointHandler(), "meta": ocp.JsonCheckpointHandler()},
    )


@jit_at_first_call()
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
        raise OSError(
            errno.ENOSPC,
            f"No space left on device for a checkpoint of {_size_text(need)} ({_size_text(free)} free)",
            where,
        )
    meta = {**meta, "checksums": [int(c) for c in jax.device_get(_checksums(list(leaves.values())))]}
    log = os.path.join(run_dir, THIRD_PARTY_LOG)
    restore_logs = quiet_third_party(log, errors_too=True)
    try:
        with _ckpt_manager(run_dir, create=True) as mgr:
            mgr.save(
                step,
                args=ocp.args.Composite(state=ocp.args.StandardSave(leaves), meta=ocp.args.JsonSave(meta)),
                force=True,
            )
            mgr.wait_until_finished()
    except Exception as e:  # orbax/tensorstore raise many types
        closed_loop_reports_to(log)
        if "No space left on device" in str(e):
            raise OSError(errno.ENOSPC, "No space left on device", where) from None
        raise CheckpointError(
            f"checkpoint {where} could not be written ({type(e).__name__}: "
            f"{(str(e).splitlines() or [''])[0][:120]}); details in {log}"
        ) from None
    finally:
        restore_logs()
    write_file_digests(where)


def latest_checkpoint(run_dir: str, script: str) -> int:
    """The newest complete checkpoint step of `run_dir`; a one-line CheckpointError if none."""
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
    abstract = {
        f"{i:05d}": jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=getattr(x, "sharding", None) or default)
        for i, x in enumerate(t_leaves)
        if x.size
    }
    log = os.path.join(run_dir, THIRD_PARTY_LOG)
    restore_logs = quiet_third_party(log, errors_too=True)
    try:
        with _ckpt_manager(run_dir, create=False) as mgr:
            # Shapes first: orbax reading arrays of other shapes fails only after TensorStore has
            # printed its errors (an unraisable traceback per array).
            stored = mgr.item_metadata(step)["state"]
            if set(stored) != set(abstract) or any(
                tuple(stored[k].shape) != a.shape or stored[k].dtype != a.dtype for k, a in abstract.items()
            ):
                raise CheckpointError(
                    f"{where} does not match this config (the state's shapes differ): resume it "
                    "with the flags it was written with"
                )
            out = mgr.restore(
                step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore())
            )
    except CheckpointError:
        raise
    except Exception as e:  # orbax/tensorstore raise many types; all mean the same to a user
        closed_loop_reports_to(log)
        msg = (str(e).splitlines() or [""])[0][:80]
        raise CheckpointError(
            f"{where} is damaged or from another config ({type(e).__name__}: {msg}); "
            "delete that folder to fall back to the previous one"
        ) from None
    finally:
        restore_logs()
    stored = [out["state"][k] for k in abstract]
    meta = dict(out["meta"])
    checksums = meta.pop("checksums", None)
    if checksums is None:
        raise CheckpointError(
            f"{where} was written by an older version of selmo-mjx (without leaf checksums), which "
            "this one does not continue: start a new run"
        )
    if [int(c) for c in jax.device_get(_checksums(stored))] != checksums:
        raise _damaged(where, "checksum mismatch")
    # Zero-size leaves: the template's own, or new ones placed like the rest (all committed to a
    # device, so that a jitted function called with the restored state does not compile anew).
    leaves = [
        out["state"][f"{i:05d}"]
        if x.size
        else x
        if isinstance(x, jax.Array)
        else jax.device_put(jnp.zeros(x.shape, x.dtype), getattr(x, "sharding", None) or default)
        for i, x in enumerate(t_leaves)
    ]
    return jax.tree.unflatten(treedef, leaves), meta


def no_checkpoint_message(run_dir: str, script: str) -> str:
    """The one line for `--resume` of a run directory that holds no complete checkpoint."""
    return (
        f"{run_dir} holds no complete checkpoint: the run stopped before it wrote its first one "
        f"(--checkpoint-every / --checkpoint-every-s), so there is nothing to continue from; run the "
        f"{script} command again without --resume (it starts a new run directory; {run_dir} can be deleted)"
    )


def seed_state(state: Any, i: int, num_seeds: int, num_envs: int) -> Any:
    """Seed i of the state of `num_seeds` seeds side by side, shaped as a one-seed state (what its
    checkpoint holds): its leaves lead with the seed axis [S], but those of the envs, all seeds' one
    flat batch, with [S * num_envs] (rhpo_mjx, sacx_mjx)."""

    def one(x):
        n = num_envs if x.shape[0] == num_seeds * num_envs else 1  # where num_envs is 1, either reads alike
        return x[i * n : (i + 1) * n]

    return jax.tree.map(one, state)


def curve_state(args: Any, state: Any, script: str, step: int | None, eval_salt: int) -> tuple[Any, dict]:
    """(state, host counters) of a run whose evaluations write learning curves (rhpo_mjx, sacx_mjx):
    iteration, env_steps, wall_time, each seed's episodes and learning-curve rows, and the evaluation
    key (the seed's folded with `eval_salt`, split at each evaluation so that a resume goes on with
    it). A resume (`args.resume`) restores checkpoint `step` into `state` (its template) and then
    rewrites the run's config.json with the flags this resume changed, for the next one."""
    n = args.num_seeds
    key = np.asarray(jax.random.fold_in(jax.random.PRNGKey(args.seed), eval_salt)).tolist()
    host = dict(iteration=0, env_steps=0, wall_time=0.0, episodes=[0] * n, rows=[[] for _ in range(n)], eval_key=key)
    if args.resume is not None:
        state, saved = restore_checkpoint(args.resume, state, script, step)
        host.update(saved, episodes=[saved["episodes"]], rows=[saved["rows"]])
        write_run_config(args.resume, args)
    return state, host


def count_iteration(host: dict, steps: int, seconds: float) -> tuple[int, int]:
    """Counts in a run's `host` counters an iteration of `steps` env steps per seed that took
    `seconds`; returns the iteration and env steps it reached."""
    host["iteration"] += 1
    host["env_steps"] += steps
    host["wall_time"] += seconds
    return host["iteration"], host["env_steps"]


def seed_checkpoints(state: Any, host: dict, num_envs: int) -> Iterator[tuple[Any, dict]]:
    """The (state, meta) of each seed's checkpoint (`Run.checkpoint`), one seed at a time, of a
    learning-curve run's `state` and `host` (`curve_state`): each seed's with its own episodes and rows."""
    seeds = len(host["rows"])
    for i in range(seeds):
        yield seed_state(state, i, seeds, num_envs), dict(host, episodes=host["episodes"][i], rows=host["rows"][i])
