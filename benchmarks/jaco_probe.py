"""What JACO's observation bounds and touch readings do to SelMo's curiosity reward, on a CPU.

    python benchmarks/jaco_probe.py [--wm-steps 3000]

1. Rolls out the JACO scene in C MuJoCo (the same model and control as envs/jaco.py) from resets
   under four behaviours: Gaussian actions (std 0.7, the initial policy's), uniform actions held
   for 20 steps, scripted grasps of the red cube (a Jacobian controller descends, closes the hand,
   lifts 0.2 m) and scripted presses of the closed and open hand onto the floor.
2. Reports, per observation group, how many values fall outside the reach bounds
   (`Jaco.observation_bounds`) and the earlier wide ones, and the touch forces of grasps and presses.
3. Fits SelMo's world model (selmo_mjx.WorldModel, Adam 3e-4, batch 3200) to those transitions
   under each set of bounds and prints each group's share of its held-out squared error (on all
   steps, on steps with contact, on steps with the red cube lifted) and what a 0.2 m error in
   the red cube's height alone adds to the reward r = tanh(10 * mean err^2).
"""

import argparse
import os
import sys

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import optax

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import envs  # noqa: E402
import selmo_mjx as S  # noqa: E402
from envs.jaco import CUBES, OBS_SLICES  # noqa: E402


class Scene:
    """C MuJoCo twin of envs/jaco.py: reset, step and observation."""

    def __init__(self, **env_config):
        self.env = envs.make("jaco", **env_config)
        self.m = self.env.mj_model
        self.site = self.m.site("pinchsite").id
        self.home = self.m.keyframe("home").qpos.copy()
        self.spawn = jax.jit(self.env.spawn_cubes)
        d = mujoco.MjData(self.m)
        d.qpos[:] = self.home
        mujoco.mj_forward(self.m, d)
        self.hand_down = d.site_xmat[self.site].reshape(3, 3).copy()

    def reset(self, rng, key):
        c = self.env.config
        d = mujoco.MjData(self.m)
        q = self.home.copy()
        q[:6] += rng.uniform(-c.joint_noise, c.joint_noise, 6)
        q[6:9] += rng.uniform(0, c.finger_noise, 3)
        for i, pose in enumerate(self.spawn(key)):
            a = self.env._cube_qpos[i]
            q[a : a + 7] = np.asarray(pose)
        d.qpos[:] = q
        mujoco.mj_forward(self.m, d)
        return d

    def step(self, d, action):
        d.ctrl[:] = np.clip(action, -1, 1)
        for _ in range(self.env.n_substeps):
            mujoco.mj_step(self.m, d)

    def obs(self, d):
        e = self.env
        pinch = d.site_xpos[self.site].copy()
        parts = [d.qpos[0:6], d.qvel[0:6], d.qpos[6:9], d.qvel[6:9], d.sensordata[e._touch_adr], pinch]
        for i in range(len(CUBES)):
            qa, va = e._cube_qpos[i], e._cube_qvel[i]
            pos = d.qpos[qa : qa + 3]
            angvel = d.xmat[e._cube_body[i]].reshape(3, 3) @ d.qvel[va + 3 : va + 6]
            parts += [
                pos - pinch,
                pos,
                d.qpos[qa + 3 : qa + 7],
                d.qvel[va : va + 3],
                angvel,
                np.eye(5)[0],
                np.full(3, 2 * e._cube_half),
            ]
        return np.concatenate(parts)

    def hand_to(self, d, target, fingers):
        """Arm velocity targets that move the pinch site to `target` (<= 0.1 m/s), hand down."""
        jp, jr = np.zeros((3, self.m.nv)), np.zeros((3, self.m.nv))
        mujoco.mj_jacSite(self.m, d, jp, jr, self.site)
        rot = d.site_xmat[self.site].reshape(3, 3)
        twist = np.concatenate(
            [
                np.clip(2.0 * (target - d.site_xpos[self.site]), -0.1, 0.1),
                sum(np.cross(rot[:, i], self.hand_down[:, i]) for i in range(3)),
            ]
        )
        dq = np.linalg.lstsq(np.vstack([jp[:, :6], jr[:, :6]]), twist, rcond=None)[0]
        return np.concatenate([np.clip(dq / self.env._vmax[:6], -1, 1), np.full(3, fingers)])


def behaviours(scene):
    """name -> (episodes, steps, policy(rng) -> act(d, t))."""
    half = scene.env._cube_half

    def gaussian(rng):
        return lambda d, t: rng.normal(0.0, 0.7, 9)

    def held_uniform(rng):
        held = {}

        def act(d, t):
            if t % 20 == 0:
                held["a"] = rng.uniform(-1, 1, 9)
            return held["a"]

        return act

    def grasp(rng):
        goal = {}

        def act(d, t):
            red = d.qpos[scene.env._cube_qpos[0] : scene.env._cube_qpos[0] + 3]
            if t == 0:
                goal["xy"] = red[:2].copy()
            if t < 80:  # descend onto the cube, hand open
                return scene.hand_to(d, np.array([*goal["xy"], half]), -1.0)
            if t < 110:  # close where the hand is
                return scene.hand_to(d, d.site_xpos[scene.site].copy(), 1.0)
            return scene.hand_to(d, np.array([*goal["xy"], half + 0.25]), 1.0)  # lift

        return act

    def press(rng):
        return lambda d, t: scene.hand_to(
            d, np.array([0.1 * (t >= 200), 0.1 * (t >= 200), -0.1]), 1.0 if (t // 50) % 2 else -1.0
        )

    return {
        "gaussian": (10, 400, gaussian),
        "held_uniform": (10, 400, held_uniform),
        "grasp": (20, 200, grasp),
        "press": (10, 400, press),
    }


def collect(scene, seed=0):
    """name -> [N, 72 + 9 + 72] transitions (obs, action, next obs)."""
    out = {}
    for b, (name, (episodes, steps, policy)) in enumerate(behaviours(scene).items()):
        rows, rng = [], np.random.default_rng(seed + b)
        for e in range(episodes):
            d = scene.reset(rng, jax.random.PRNGKey(1000 * (seed + b) + e))
            act, o = policy(rng), scene.obs(d)
            for t in range(steps):
                a = np.clip(act(d, t), -1, 1)
                scene.step(d, a)
                o2 = scene.obs(d)
                rows.append(np.concatenate([o, a, o2]))
                o = o2
        out[name] = np.asarray(rows, np.float32)
    return out


def groups():
    """Observation groups with red and blue merged (cube_pos, cube_rel_pos, ...)."""
    g = {}
    for k, s in OBS_SLICES.items():
        g.setdefault(k.replace("red_", "cube_").replace("blue_", "cube_"), []).extend(range(s.start, s.stop))
    return g


def shares(sq, rows):
    sq = sq[rows]
    total = sq.sum()
    return {g: float(sq[:, ix].sum() / total) for g, ix in groups().items()}


def fmt(d, floor=0.01):
    return ", ".join(f"{k} {v:.2f}" for k, v in sorted(d.items(), key=lambda kv: -kv[1]) if v >= floor)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--wm-steps", type=int, default=3000, help="world-model Adam steps per set of bounds")
    a = p.parse_args()
    scene = Scene()
    data = collect(scene)
    allt = np.concatenate(list(data.values()))
    obs, act, nxt = allt[:, :72], allt[:, 72:81], allt[:, 81:]
    print(f"transitions: {len(allt)} ({', '.join(f'{k} {len(v)}' for k, v in data.items())})")
    touch = OBS_SLICES["fingertip_sensors"]
    for name in ("grasp", "press"):
        t = data[name][:, 81:][:, touch]
        print(
            f"touch per finger, {name} steps with contact (N): median {np.median(t[t > 0]):.1f}, "
            f"p99 {np.percentile(t[t > 0], 99):.1f}, max {t.max():.1f}"
        )
    bounds = {
        "reach": envs.make("jaco").observation_bounds,
        "wide": envs.make("jaco", wide_observation_bounds=True).observation_bounds,
    }
    for name, (lo, hi) in bounds.items():
        out = (nxt < lo) | (nxt > hi)
        per = {g: float(out[:, ix].mean()) for g, ix in groups().items()}
        print(
            f"{name} bounds: outside {100 * out.mean():.3f}% of all values; by group (%): "
            f"{', '.join(f'{g} {100 * v:.2f}' for g, v in per.items() if v > 0) or 'none'}"
        )

    rng = np.random.default_rng(0)
    test = rng.permutation(len(allt))[:4000]
    train = np.setdiff1d(np.arange(len(allt)), test)
    contact = (obs[test][:, touch].sum(1) + nxt[test][:, touch].sum(1)) > 0
    red_z = OBS_SLICES["red_pos"].start + 2
    lifted = nxt[test][:, red_z] > scene.env._cube_half + scene.env.config.lift_height
    for name, (lo, hi) in bounds.items():
        o, n = S.normalize_obs(jnp.asarray(obs), lo, hi), S.normalize_obs(jnp.asarray(nxt), lo, hi)
        aj = jnp.asarray(act)
        model = S.WorldModel(72)
        params = model.init(jax.random.PRNGKey(0), o[0], aj[0])
        tx = optax.adam(3e-4)
        opt = tx.init(params)

        @jax.jit
        def step(params, opt, i):
            grads = jax.grad(lambda p: jnp.mean(S.world_model_errors(p, model, o[i], aj[i], n[i], True)))(params)
            up, opt = tx.update(grads, opt, params)
            return optax.apply_updates(params, up), opt

        for _ in range(a.wm_steps):
            params, opt = step(params, opt, jnp.asarray(rng.choice(train, 3200)))
        sq = np.asarray(S.world_model_errors(params, model, o[test], aj[test], n[test], True))
        rel_z = OBS_SLICES["red_rel_pos"].start + 2
        e2 = (0.4 / (hi[red_z] - lo[red_z])) ** 2 + (0.4 / (hi[rel_z] - lo[rel_z])) ** 2
        print(
            f"{name} bounds, world model after {a.wm_steps} steps: held-out mse {sq.mean():.4f}, "
            f"reward {np.mean(np.tanh(10 * sq.mean(-1))):.3f}; a 0.2 m height error alone adds "
            f"{np.tanh(10 * e2 / 72):.3f} to r"
        )
        print(f"  share of the squared error, all steps: {fmt(shares(sq, slice(None)))}")
        print(f"  steps with contact ({contact.sum()}): {fmt(shares(sq, contact))}")
        print(f"  steps with the red cube lifted ({lifted.sum()}): {fmt(shares(sq, lifted))}")


if __name__ == "__main__":
    main()
