"""Vectorised MJX environments of selmo-mjx, created by name.

    env = envs.make("op3")                      # a Brax Env on MJX, one robot
    env = envs.make("jaco", sim_dt=0.005)       # overrides replace fields of the env's Config
    train_env = envs.wrap_for_training(env)     # episode limit + vmap + fresh auto-reset

See `envs.base` for the contract every env keeps.
"""

from __future__ import annotations

import contextlib
import importlib
import importlib.metadata
import io
import os


def add_xla_flag(flag: str) -> None:
    """Appends `--name=value` to XLA_FLAGS unless the user's XLA_FLAGS already set that name."""
    name = flag.lstrip("-").split("=")[0]
    if name not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + flag).strip()


# XLA's CPU fusion emitters make MJX kinematic chains hundreds of times slower to run (measured:
# an 8-hinge chain stepped in 826 ms vs 1.5 ms). The flag only touches the CPU backend, so it is
# harmless on a GPU; it must be set before JAX creates its CPU client, i.e. before first use.
# jaxlib 0.11 dropped the flag, and XLA aborts on an unknown flag: add it only where it exists.
_JAXLIB = tuple(int(x) for x in importlib.metadata.version("jaxlib").split(".")[:2])
if _JAXLIB < (0, 11):
    add_xla_flag("--xla_cpu_use_fusion_emitters=false")

# MJX imports its optional Warp backend (NVIDIA's GPU kernels, unused here) and, where Warp is not
# installed, prints "Failed to import warp: ..." and "Failed to import mujoco_warp: ..." to stdout
# on every run. Those two lines are dropped; anything else printed during the import is kept.
with contextlib.redirect_stdout(io.StringIO()) as _printed:
    from envs.base import MjxEnv, wrap_for_training  # noqa: E402
for _line in _printed.getvalue().splitlines():
    if not _line.startswith(("Failed to import warp:", "Failed to import mujoco_warp:")):
        print(_line)

# name -> (module, class); modules import lazily so that `envs.make("op3")` never pays for JACO.
_REGISTRY = {
    "op3": ("envs.op3", "OP3"),
    "jaco": ("envs.jaco", "Jaco"),
}

names = tuple(_REGISTRY)


def make(name: str, **overrides) -> MjxEnv:
    """The env called `name`, its Config fields replaced by `overrides`."""
    if name not in _REGISTRY:
        raise ValueError(f"unknown env {name!r}; known envs: {', '.join(names)}")
    module, cls = _REGISTRY[name]
    return getattr(importlib.import_module(module), cls)(**overrides)


__all__ = ["MjxEnv", "add_xla_flag", "make", "names", "wrap_for_training"]
