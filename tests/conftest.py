"""Test-wide settings that must be in place before jax creates its backends."""

import os
import sys

os.environ.setdefault("MUJOCO_GL", "osmesa")
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

# Importing envs adds --xla_cpu_use_fusion_emitters=false where this jaxlib knows the flag: XLA's
# CPU fusion emitters blow up with kinematic-chain depth (an 8-hinge MJX chain: 826 ms vs 1.5 ms
# per step, DESIGN.md), and the robots here are such chains.
import envs  # noqa: E402,F401

# The slowest files first: pytest-xdist's `--dist loadfile` (pyproject addopts) hands whole files
# to its workers in collection order, so the file that compiles the most graphs must not start last.
SLOWEST_FIRST = ("test_selmo.py", "test_sacx.py", "test_rhpo.py")


def pytest_collection_modifyitems(items):
    rank = lambda item: SLOWEST_FIRST.index(item.path.name) if item.path.name in SLOWEST_FIRST else len(SLOWEST_FIRST)  # noqa: E731
    items.sort(key=rank)  # stable: each file keeps its own order
