"""Data parallel over D devices of one host: a per-device iteration under `jax.shard_map` on a
one-axis mesh, generic over which fields of the train state are split (Brax's training/pmap.py
plays this part for Brax's agents). It imports no script.

    D = parallel.check_devices(requested)   D of --num-devices, refused in one line where it cannot run
    devices = parallel.devices(D)           the collectives the per-device code calls: `mean` of
                                            gradients and stats, `sum` of counts, `own_key`, ...
    layer = parallel.data_parallel(init, iteration, sharded_fields, D)
        layer.init(key) -> the global state, placed with `layer.sharding`
        layer.iteration(state) -> (state, metrics)    jitted, state donated
        layer.distribute(fn, out_specs)     any other per-device fn(state, *replicated) -> (state, out)

The fields named in `sharded_fields` (a NamedTuple state's: actors, replays) are split along
their leading axis, so each device holds 1/D of them; every other field (params, optimiser
states, RNG key) is replicated, and checkpoints and snapshots store one copy. A scalar inside a
split field (a replay's size, its FIFO pointer) is one per device: [D] globally, a scalar inside.
With D = 1 `devices` are identities and `data_parallel` is plain `jax.jit`: one code path.
"""

from __future__ import annotations

from typing import Any, Callable, Mapping, NamedTuple, Optional, Sequence

import numpy as np

from common._lazy import jax, jnp

AXIS = "data"


class Devices(NamedTuple):
    """What one device's iteration asks of the others; on one device each is the identity."""

    count: int = 1
    index: Callable = lambda: 0  # this device's position
    own_key: Callable = lambda key: key  # the key of this device's own draws (actions, replay samples)
    mean: Callable = lambda tree: tree  # average over devices (gradients, stats)
    sum: Callable = lambda tree: tree  # total over devices (episode counts, replay sizes)
    max: Callable = lambda x: x
    all: Callable = lambda ok: ok  # every device agrees (so that all take the same branch)


def num_devices(requested: int) -> int:
    """D: `requested`, or all visible devices for 0."""
    return requested or jax.device_count()


def check_devices(requested: int, shares: Optional[Mapping[str, int]] = None, num_seeds: int = 1) -> int:
    """D of `requested` (`num_devices`); a one-line ValueError unless each of `shares` (flag -> size
    of what every device holds an equal part of) divides by D, D devices are visible, and D is 1
    where `num_seeds` seeds run side by side (vmapped on one device)."""
    count = num_devices(requested)
    for flag, size in (shares or {}).items():
        if size % count:
            raise ValueError(
                f"{flag} {size} is not divisible by --num-devices {count}: every device holds an equal share"
            )
    if count > jax.device_count():
        raise ValueError(f"--num-devices {count} but only {jax.device_count()} device(s) visible")
    if num_seeds > 1 and count > 1:
        raise ValueError(
            f"--num-seeds {num_seeds} runs its seeds on one device; pass --num-devices 1 "
            "(or one seed per process with --num-devices)"
        )
    return count


def devices(count: int) -> Devices:
    """The collectives of `count` devices on the mesh axis AXIS (JAX's own, inside shard_map)."""
    if count == 1:
        return Devices()
    return Devices(
        count=count,
        index=lambda: jax.lax.axis_index(AXIS),
        own_key=lambda key: jax.random.fold_in(key, jax.lax.axis_index(AXIS)),
        mean=lambda tree: jax.lax.pmean(tree, AXIS),
        sum=lambda tree: jax.lax.psum(tree, AXIS),
        max=lambda x: jax.lax.pmax(x, AXIS),
        all=lambda ok: jax.lax.pmin(ok.astype(jnp.int32), AXIS) > 0,
    )


class Layer(NamedTuple):
    init: Callable  # key -> global state (jitted)
    iteration: Callable  # state -> (state, metrics) (jitted, state donated)
    sharding: Any  # where the state lives: one device, or a tree of NamedShardings
    distribute: Callable  # (per-device fn(state, *replicated) -> (state, out), out_specs) -> jitted global fn


def data_parallel(init: Callable, iteration: Callable, sharded_fields: Sequence[str], count: int) -> Layer:
    """The per-device `init` and `iteration` (built with `devices(count)`) on `count` devices."""
    if count == 1:
        one = jax.sharding.SingleDeviceSharding(jax.devices()[0])
        return Layer(
            jax.jit(init), jax.jit(iteration, donate_argnums=0), one, lambda fn, out_specs=None, **kw: jax.jit(fn, **kw)
        )
    P = jax.sharding.PartitionSpec
    mesh = jax.sharding.Mesh(np.asarray(jax.devices()[:count]), (AXIS,))
    local = jax.eval_shape(init, jax.random.PRNGKey(0))  # one device's state
    split = [name in sharded_fields for name in local._fields]
    specs = type(local)(*[jax.tree.map(lambda _, s=s: P(AXIS) if s else P(), v) for s, v in zip(split, local)])
    scalar = type(local)(*[jax.tree.map(lambda x, s=s: s and x.ndim == 0, v) for s, v in zip(split, local)])
    sharding = jax.tree.map(lambda p: jax.sharding.NamedSharding(mesh, p), specs)

    def per_device_scalars(state, f):
        return jax.tree.map(lambda x, is_scalar: f(x) if is_scalar else x, state, scalar)

    def global_init(key):
        return per_device_scalars(init(key), lambda x: jnp.broadcast_to(x, (count,)))

    def distribute(fn, out_specs, **jit_kw):
        """Jitted global version of a per-device fn(state, *replicated args) -> (state, out)."""

        def local_fn(state, *a):
            state, out = fn(per_device_scalars(state, lambda x: x[0]), *a)
            return per_device_scalars(state, lambda x: x[None]), out

        def run(state, *a):
            # check_vma=False: MJX's solver is not written for shard_map's replication types; the
            # replicated outputs are replicated by construction (pmean-ed gradients, shared key).
            return jax.shard_map(
                local_fn, mesh=mesh, in_specs=(specs,) + (P(),) * len(a), out_specs=(specs, out_specs), check_vma=False
            )(state, *a)

        # Explicit output shardings: left to jit, zero-size leaves (unused mjx.Data fields) come
        # back replicated and no longer match the compiled iteration's input shardings.
        out = jax.tree.map(lambda p: jax.sharding.NamedSharding(mesh, p), out_specs, is_leaf=lambda x: isinstance(x, P))
        return jax.jit(run, out_shardings=(sharding, out), **jit_kw)

    return Layer(
        jax.jit(global_init, out_shardings=sharding), distribute(iteration, P(), donate_argnums=0), sharding, distribute
    )
