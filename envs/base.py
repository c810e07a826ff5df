"""The environment contract shared by every robot: Brax's `Env` / `State` on raw MJX.

Each robot subclasses `MjxEnv`. It keeps Brax's reset/step/State contract (so Brax wrappers and
training code work unchanged) but steps `mjx.Data` directly instead of going through Brax's
`System` conversion, which adds per-step transform bookkeeping we never read.

What every env provides:
  - `reset(rng) -> State`, `step(state, action) -> State`: jit- and vmap-safe, one control step
    of `ctrl_dt` seconds made of `n_substeps` physics steps.
  - `state.metrics[task]` for every name in `task_names`: each task reward at every step.
  - `observation_bounds`: fixed (low, high) per observation dimension, used by the algorithms to
    normalise observations into [-1, 1]; `obs_slices` names the observation's parts (groups).
  - `episode_length` in control steps, and `render(...)` to RGB frames.
  - `behaviour_features(state) -> [F]`, named by `behaviour_feature_names`: what the robot is
    doing at one step, from the physics state alone (never the task rewards). Its mean and spread
    over an episode describe a behaviour (`common` builds a snapshot's descriptor from them).

`wrap_for_training` adds the episode limit, batching and an auto-reset that draws a FRESH random
initial state (Brax's stock `AutoResetWrapper` replays the first one, which starves curiosity).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax.envs.base import Env, State, Wrapper
from brax.envs.wrappers.training import EpisodeWrapper, VmapWrapper
from mujoco import mjx

# Keys of `State.info` owned by the wrappers; everything else belongs to the env and is reset.
_WRAPPER_INFO_KEYS = ("steps", "truncation", "episode_done", "episode_metrics", "reset_rng", "obs_before_reset")


def replace_config(config: Any, overrides: dict[str, Any]) -> Any:
    """`dataclasses.replace` with an error that lists the valid fields for an unknown name."""
    fields = {f.name for f in dataclasses.fields(config)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ValueError(f"unknown override(s) {unknown} for {type(config).__name__}; valid fields: {sorted(fields)}")
    return dataclasses.replace(config, **overrides)


class MjxEnv(Env):
    """A MuJoCo model stepped with MJX under Brax's `Env` contract."""

    task_names: tuple[str, ...] = ()
    obs_slices: dict[str, slice] = {}  # name -> slice of the observation, in order, covering it

    def __init__(self, mj_model: mujoco.MjModel, ctrl_dt: float, sim_dt: float, episode_length: int):
        n_substeps = round(ctrl_dt / sim_dt)
        if n_substeps < 1 or abs(n_substeps * sim_dt - ctrl_dt) > 1e-9:
            raise ValueError(f"ctrl_dt={ctrl_dt} must be a whole multiple of sim_dt={sim_dt}")
        if episode_length < 1:
            raise ValueError(f"episode_length must be positive, got {episode_length}")
        mj_model.opt.timestep = sim_dt
        self.mj_model = mj_model
        self.mjx_model = mjx.put_model(mj_model)
        self.ctrl_dt = ctrl_dt
        self.n_substeps = n_substeps
        self.episode_length = episode_length

    # -- physics -------------------------------------------------------------------------------
    def pipeline_init(self, qpos: jax.Array, qvel: jax.Array, ctrl: jax.Array) -> mjx.Data:
        data = mjx.make_data(self.mjx_model).replace(qpos=qpos, qvel=qvel, ctrl=ctrl)
        data = mjx.forward(self.mjx_model, data)
        # make_data leaves weakly typed leaves that mjx.step makes strong: match step's types so
        # a jitted step sees one input signature and compiles once.
        return jax.tree.map(lambda x: jnp.asarray(x, dtype=x.dtype) if isinstance(x, jax.Array) else x, data)

    def pipeline_step(self, data: mjx.Data, ctrl: jax.Array) -> mjx.Data:
        data = data.replace(ctrl=ctrl)

        def substep(d, _):
            return mjx.step(self.mjx_model, d), None

        return jax.lax.scan(substep, data, None, length=self.n_substeps)[0]

    # -- contract ------------------------------------------------------------------------------
    @property
    def dt(self) -> float:
        return self.ctrl_dt

    @property
    def backend(self) -> str:
        return "mjx"

    @property
    def observation_size(self) -> int:
        return int(self.observation_bounds[0].shape[0])

    @property
    def observation_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def obs_group_mask(self, exclude: Sequence[str], flag: str) -> np.ndarray:
        """[observation_size] 0/1: the dimensions outside the groups `exclude` (names in `obs_slices`);
        a one-line ValueError that names `flag` for an unknown group or when nothing is left."""
        unknown = sorted(set(exclude) - set(self.obs_slices))
        if unknown:
            name, groups = type(self).__name__.lower(), " ".join(self.obs_slices)
            raise ValueError(f"{flag} {' '.join(unknown)}: not an observation group of {name}; groups: {groups}")
        mask = np.ones(self.observation_size, np.float32)
        for name in exclude:
            mask[self.obs_slices[name]] = 0.0
        if not mask.any():
            raise ValueError(f"{flag} leaves no observation dimension")
        return mask

    def obs_group_matrix(self) -> np.ndarray:
        """[observation_size, groups] 0/1: which group of `obs_slices` (in order) holds each dimension."""
        g = np.zeros((self.observation_size, len(self.obs_slices)), np.float32)
        for j, sl in enumerate(self.obs_slices.values()):
            g[sl, j] = 1.0
        return g

    behaviour_feature_names: tuple[str, ...] = ()

    def behaviour_features(self, state: State) -> jax.Array:
        """[len(behaviour_feature_names)] float32 features of one (unbatched) state."""
        raise NotImplementedError

    def render(
        self,
        trajectory: mjx.Data | Sequence[mjx.Data],
        height: int = 240,
        width: int = 320,
        camera: str | int = -1,
    ) -> list[np.ndarray]:
        """RGB frames (H, W, 3) uint8 of unbatched MJX states, through MuJoCo's renderer.

        Set MUJOCO_GL=egl (GPU) or osmesa (CPU) before importing mujoco on a headless machine.
        """
        states = [trajectory] if isinstance(trajectory, mjx.Data) else list(trajectory)
        data = mujoco.MjData(self.mj_model)
        frames = []
        with mujoco.Renderer(self.mj_model, height=height, width=width) as renderer:
            for s in states:
                data.qpos, data.qvel = np.asarray(s.qpos), np.asarray(s.qvel)
                mujoco.mj_forward(self.mj_model, data)
                renderer.update_scene(data, camera=camera)
                frames.append(renderer.render().copy())
        return frames


class FreshAutoResetWrapper(Wrapper):
    """Resets finished episodes of a batched env to a newly drawn random initial state.

    `state.info['obs_before_reset']` keeps the true next observation of the step that ended the
    episode (the one a replay must store); `state.obs` is the first observation of the new one.
    """

    def reset(self, rng: jax.Array) -> State:
        rng, reset_rng = jax.vmap(jax.random.split, out_axes=1)(rng)
        state = self.env.reset(rng)
        state.info["reset_rng"] = reset_rng
        state.info["obs_before_reset"] = state.obs
        return state

    def step(self, state: State, action: jax.Array) -> State:
        if "steps" in state.info:  # a finished episode restarts its step count
            state.info["steps"] = jnp.where(state.done, 0, state.info["steps"])
        state = self.env.step(state.replace(done=jnp.zeros_like(state.done)), action)
        next_rng, reset_keys = jax.vmap(jax.random.split, out_axes=1)(state.info["reset_rng"])
        state.info["reset_rng"] = next_rng
        state.info["obs_before_reset"] = state.obs

        def reset_done(state: State) -> State:
            fresh = self.env.reset(reset_keys)

            def where_done(new, old):
                done = jnp.reshape(state.done, state.done.shape + (1,) * (old.ndim - state.done.ndim))
                return jnp.where(done > 0, new, old)

            env_info = {k: v for k, v in state.info.items() if k not in _WRAPPER_INFO_KEYS}
            info = dict(state.info)
            info.update(jax.tree.map(where_done, {k: fresh.info[k] for k in env_info}, env_info))
            return state.replace(
                pipeline_state=jax.tree.map(where_done, fresh.pipeline_state, state.pipeline_state),
                obs=where_done(fresh.obs, state.obs),
                info=info,
            )

        # A reset is a batched `mjx.forward`, and most steps end no episode (JACO never terminates,
        # so its time limits fall only at trajectory ends, or all together), so those skip it.
        # Every env still splits its reset key each step: the states do not depend on which skipped.
        return jax.lax.cond(jnp.any(state.done > 0), reset_done, lambda s: s, state)


def wrap_for_training(env: MjxEnv) -> Env:
    """Episode limit (`info['truncation']`, episode metric sums), batching, fresh auto-reset.

    The wrapped env takes a batch of keys `(num_envs, 2)` in `reset`.
    """
    return FreshAutoResetWrapper(VmapWrapper(EpisodeWrapper(env, env.episode_length, action_repeat=1)))
