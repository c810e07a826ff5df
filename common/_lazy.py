"""JAX, imported at first use: `import common` stays fast, so that the scripts' `--help` and
their flag, run-directory and resume checks answer before JAX loads (it takes seconds)."""

from __future__ import annotations

import functools
import importlib
from typing import Callable


class ImportedAtFirstUse:
    """A module that is imported when one of its attributes is first read. JAX takes seconds to
    import: the scripts' `--help` and their flag, run-directory and resume checks answer before it."""

    def __init__(self, name: str):
        self._name = name

    def __getattr__(self, attr: str):
        return getattr(importlib.import_module(self._name), attr)


jax = ImportedAtFirstUse("jax")
jnp = ImportedAtFirstUse("jax.numpy")


def jit_at_first_call(**jit_kw) -> Callable:
    """`jax.jit(fn, **jit_kw)`, made at the first call rather than at import (`ImportedAtFirstUse`)."""

    def wrap(fn: Callable) -> Callable:
        jitted = functools.cache(lambda: jax.jit(fn, **jit_kw))
        return functools.wraps(fn)(lambda *args, **kw: jitted()(*args, **kw))

    return wrap
