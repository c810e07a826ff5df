"""Test-wide settings that must be in place before jax creates its backends."""

import os
import sys

import pytest

os.environ.setdefault("MUJOCO_GL", "osmesa")
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

# Importing envs adds --xla_cpu_use_fusion_emitters=false where this jaxlib knows the flag: XLA's
# CPU fusion emitters blow up with kinematic-chain depth (an 8-hinge MJX chain steps hundreds of
# times slower), and the robots here are such chains. Neither import creates a JAX backend,
# so flags added here still apply.
import envs  # noqa: E402

# The tests are few-step smoke runs whose time is almost all XLA compiling the JACO/OP3 graphs;
# LLVM's optimisation level 0 compiles those about 30% faster (CPU, measured on the learner-gating
# test: 83 s -> 57 s) and runs them slower, which few steps do not notice. Tests only: training
# keeps XLA's default. Subprocess tests inherit it through the environment.
envs.add_xla_flag("--xla_backend_optimization_level=0")

# The slowest files first: pytest-xdist's `--dist loadfile` (pyproject addopts) hands whole files
# to its workers in collection order, so the file that compiles the most graphs must not start last.
SLOWEST_FIRST = ("test_selmo.py", "test_sacx.py", "test_rhpo.py")


def pytest_collection_modifyitems(items):
    rank = lambda item: SLOWEST_FIRST.index(item.path.name) if item.path.name in SLOWEST_FIRST else len(SLOWEST_FIRST)  # noqa: E731
    items.sort(key=rank)  # stable: each file keeps its own order


@pytest.fixture(scope="session")
def offscreen_gl():
    """Asked for by the tests that render. Where MuJoCo cannot open an offscreen GL context (a
    fresh machine without OSMesa) they skip with the one line that names the missing library and
    how to install it. `.ci/run` installs it and sets SELMO_REQUIRE_GL=1, so there they fail instead
    of skipping unseen."""
    import common

    problem = common.offscreen_gl_problem()
    if problem and os.environ.get("SELMO_REQUIRE_GL") == "1":
        pytest.fail(f"SELMO_REQUIRE_GL=1 but {problem}", pytrace=False)
    if problem:
        pytest.skip(problem)
