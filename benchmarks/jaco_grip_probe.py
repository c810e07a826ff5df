"""How long JACO's hand holds a lifted cube, with the default hand and with `firm_grip`, on a CPU.

    python benchmarks/jaco_grip_probe.py

A scripted grasp in C MuJoCo (the model, control and step of envs/jaco.py): the red cube rests
under the pinch site (at a yaw and an offset), the open hand descends onto it for 60 steps, closes
for 20 at a finger command f, then raises the pinch site 0.2 m and holds it there to step 400.
Once the fingers have closed, Gaussian noise of stddev sigma may be added to the arm's actions. Prints the
steps with lift_red = 1 (at most ~310 of the 400) per case, and the largest touch reading.
"""

import argparse
import os
import sys

import mujoco
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from jaco_probe import Scene  # noqa: E402

EPISODE = 400


def scripted_grasp(scene, fingers=1.0, sigma=0.0, yaw=0.0, offset=(0.0, 0.0), seed=0):
    """(steps with lift_red, max touch in N) of one scripted grasp from the home pose."""
    env, m, site, half = scene.env, scene.m, scene.site, scene.env._cube_half
    rng = np.random.default_rng(seed)
    d = mujoco.MjData(m)
    d.qpos[:] = scene.home
    mujoco.mj_forward(m, d)
    above = d.site_xpos[site].copy()
    cube = np.array([above[0] + offset[0], above[1] + offset[1], half])
    d.qpos[9:16] = [*cube, np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]
    d.qpos[16:23] = [above[0] + 0.12, above[1] + 0.12, half, 1, 0, 0, 0]
    mujoco.mj_forward(m, d)
    held, touch = 0, 0.0
    for t in range(EPISODE):
        if t < 60:
            a = scene.hand_to(d, cube, -1.0)
        elif t < 80:
            a = scene.hand_to(d, d.site_xpos[site].copy(), fingers)
        else:
            a = scene.hand_to(d, np.array([above[0], above[1], half + 0.2]), fingers)
        if t >= 80 and sigma > 0:  # a perfect grasp, then a shaking arm
            a[:6] += rng.normal(0.0, sigma, 6)
        scene.step(d, a)
        c, p = d.qpos[9:12], d.site_xpos[site]
        held += bool(np.linalg.norm(c - p) < env.config.reach_threshold and c[2] > half + env.config.lift_height)
        touch = max(touch, float(d.sensordata[env._touch_adr].max()))
    return held, touch


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=4, help="noise seeds per sigma")
    a = p.parse_args()
    poses = [(yaw, off) for yaw in (0.0, 0.4, np.pi / 4) for off in ((0.0, 0.0), (0.01, 0.0), (-0.01, -0.01))]
    print("steps with lift_red = 1 of 400 (the cube is up from about step 90 on)")
    for name, cfg in (("default hand", {}), ("firm_grip", {"firm_grip": True})):
        scene = Scene(**cfg)
        by_f = {f: scripted_grasp(scene, f) for f in (0.1, 0.3, 0.5, 1.0)}
        by_pose = [scripted_grasp(scene, 1.0, yaw=y, offset=o) for y, o in poses]
        by_sigma = {s: [scripted_grasp(scene, 1.0, sigma=s, seed=k) for k in range(a.seeds)] for s in (0.3, 0.7)}
        touch = max(t for _, t in list(by_f.values()) + by_pose + sum(by_sigma.values(), []))
        print(f"{name}:")
        print("  finger command f: " + ", ".join(f"{f:g}: {h}" for f, (h, _) in by_f.items()))
        held = [h for h, _ in by_pose]
        print(f"  f = 1 at 3 yaws x 3 offsets: min {min(held)}, mean {np.mean(held):.0f}")
        for s, r in by_sigma.items():
            held = [h for h, _ in r]
            print(f"  f = 1, arm noise sigma {s:g} ({a.seeds} seeds): min {min(held)}, mean {np.mean(held):.0f}")
        print(f"  largest touch reading: {touch:.1f} N")


if __name__ == "__main__":
    main()
