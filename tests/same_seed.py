"""A check shared by the RHPO and SAC-X tests: seed i of a --num-seeds run against seed i alone."""

import jax
import numpy as np


def assert_same_seed(alone, batched, skip_floats_under: tuple[str, ...], rtol: float = 1e-4):
    """Integer leaves equal; float leaves equal to rounding (a batched matmul sums in another
    order), except those whose path names one of `skip_floats_under`: the learner's. Adam moves a
    weight whose gradient is ~0 by ~lr either way, so rounding noise in such gradients becomes
    lr-sized differences with no bug; what the actors collected (replay, envs) stays close, within
    `rtol` (a falling humanoid's contacts amplify the rounding more than an arm's)."""
    for (path, x), z in zip(jax.tree_util.tree_leaves_with_path(alone), jax.tree.leaves(batched)):
        name, x, z = jax.tree_util.keystr(path), np.asarray(x), np.asarray(z)
        if not np.issubdtype(x.dtype, np.floating):
            np.testing.assert_array_equal(z, x, err_msg=name)
        elif not any(part in name for part in skip_floats_under):
            np.testing.assert_allclose(z, x, rtol=rtol, atol=1e-5, err_msg=name)
