"""Which JACO states SelMo's curiosity reward pays for, by world-model form, on a CPU.

    python benchmarks/jaco_novelty_probe.py [--wm-steps 3000]

1. Rolls out the JACO scene in C MuJoCo (`jaco_probe.Scene`) from resets under behaviours that
   never lift a cube: Gaussian actions (std 0.7), uniform actions held for 20 steps, presses of the
   hand onto the floor, and grasps that close on the red cube and stay down. Held-out episodes of
   the same behaviours, and scripted grasps that lift the red cube 0.25 m, give the test states:
   random motion (Gaussian), a press, a rising cube (lifted, rising faster than 2 cm/s) and a held
   cube (lifted 0.15 m or more, slower than 2 cm/s).
2. Fits SelMo's world model (selmo_mjx.WorldModel, Adam 3e-4, batch 3200) to the no-lift
   transitions twice: residual (s' = s + f(s, a), `--predict-delta`, the default) and literal
   (s' = f(s, a), the paper's Eq. 1, `--no-predict-delta`); then once more each on every behaviour,
   lifts included, for what stays rewarding once the model has seen it all.
3. Prints, per model and test state, the mean reward r = tanh(10 * mean err^2) and the observation
   groups' shares of err^2, under four labellings: all dimensions (the paper's), touch left out
   (`--reward-exclude fingertip_sensors`), and both with `--normalize-reward-dims` (each
   dimension's error weighed by the mean over dimensions over its own mean on the training data,
   which is where the running mean settles). Each line ends with the held-cube-to-press ratio.
"""

import argparse
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
import optax

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import selmo_mjx as S  # noqa: E402
from envs.jaco import OBS_SLICES, OBS_SIZE  # noqa: E402
from jaco_probe import Scene, behaviours, fmt, groups  # noqa: E402

ACT = 9


def rollouts(scene, policy, episodes, steps, seed):
    """[episodes * steps, obs + act + obs] transitions of `policy` from fresh resets."""
    rows, rng = [], np.random.default_rng(seed)
    for e in range(episodes):
        d = scene.reset(rng, jax.random.PRNGKey(seed * 1000 + e))
        act, o = policy(rng), scene.obs(d)
        for t in range(steps):
            a = np.clip(act(d, t), -1, 1)
            scene.step(d, a)
            o2 = scene.obs(d)
            rows.append(np.concatenate([o, a, o2]))
            o = o2
    return np.asarray(rows, np.float32)


def grasp_and_stay(scene):
    """The probe's scripted grasp with its lift cut off: the closed hand stays where it closed."""
    grasp = behaviours(scene)["grasp"][2]

    def policy(rng):
        act = grasp(rng)
        held = {}

        def step(d, t):
            if t < 110:
                return act(d, t)
            held.setdefault("at", d.site_xpos[scene.site].copy())
            return scene.hand_to(d, held["at"], 1.0)

        return step

    return policy


def fit(obs_n, act, nxt_n, predict_delta, steps, seed=0):
    model = S.WorldModel(OBS_SIZE)
    params = model.init(jax.random.PRNGKey(seed), obs_n[0], act[0])
    tx = optax.adam(3e-4)
    opt = tx.init(params)

    @jax.jit
    def step(params, opt, i):
        grads = jax.grad(lambda p: jnp.mean(S.world_model_errors(p, model, obs_n[i], act[i], nxt_n[i], predict_delta)))(
            params
        )
        up, opt = tx.update(grads, opt, params)
        return optax.apply_updates(params, up), opt

    rng = np.random.default_rng(seed)
    for _ in range(steps):
        params, opt = step(params, opt, jnp.asarray(rng.integers(0, len(obs_n), 3200)))
    return lambda o, a, n: np.asarray(S.world_model_errors(params, model, o, a, n, predict_delta))


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--wm-steps", type=int, default=3000, help="world-model Adam steps per fit")
    p.add_argument("--floor", type=float, default=S.Args.reward_norm_floor, help="--reward-norm-floor")
    a = p.parse_args()
    scene = Scene()
    b = behaviours(scene)
    stay = grasp_and_stay(scene)
    train_sets = {
        "gaussian": rollouts(scene, b["gaussian"][2], 10, 400, 1),
        "held_uniform": rollouts(scene, b["held_uniform"][2], 10, 400, 2),
        "press": rollouts(scene, b["press"][2], 10, 400, 3),
        "grasp_stay": rollouts(scene, stay, 20, 200, 4),
    }
    lifts = rollouts(scene, b["grasp"][2], 20, 200, 5)
    tests = {
        "random": rollouts(scene, b["gaussian"][2], 2, 400, 11),
        "press": rollouts(scene, b["press"][2], 2, 400, 13),
    }
    z, vz = OBS_SLICES["red_pos"].start + 2, OBS_SLICES["red_linvel"].start + 2
    half = scene.env._cube_half
    test_lifts = rollouts(scene, b["grasp"][2], 6, 200, 15)
    nz, nvz = test_lifts[:, ACT + OBS_SIZE + z], test_lifts[:, ACT + OBS_SIZE + vz]
    up = nz > half + scene.env.config.lift_height
    tests["rising cube"] = test_lifts[up & (nvz > 0.02)]
    tests["held cube"] = test_lifts[(nz > half + 0.15) & (np.abs(nvz) < 0.02)]
    print("test states: " + ", ".join(f"{k} {len(v)}" for k, v in tests.items()))

    lo, hi = scene.env.observation_bounds

    def split(x):
        return (
            S.normalize_obs(jnp.asarray(x[:, :OBS_SIZE]), lo, hi),
            jnp.asarray(x[:, OBS_SIZE : OBS_SIZE + ACT]),
            S.normalize_obs(jnp.asarray(x[:, OBS_SIZE + ACT :]), lo, hi),
        )

    no_lift = np.concatenate(list(train_sets.values()))
    everything = np.concatenate([no_lift, lifts])
    touch = np.ones(OBS_SIZE, np.float32)
    touch[OBS_SLICES["fingertip_sensors"]] = 0.0
    for data_name, data in (("behaviours without lifting", no_lift), ("every behaviour, lifts included", everything)):
        print(f"\n== world models fitted to {len(data)} transitions of {data_name}, {a.wm_steps} Adam steps")
        for form, delta in (("residual", True), ("literal", False)):
            errors = fit(*split(data), delta, a.wm_steps)
            err_mean = errors(*split(data)).mean(0)
            sq = {k: errors(*split(v)) for k, v in tests.items()}
            for label, w in (("all dims", np.ones(OBS_SIZE, np.float32)), ("no touch", touch)):
                for norm in (False, True):
                    scale = (
                        np.asarray(S.reward_dim_scale(jnp.asarray(err_mean), jnp.asarray(w), a.floor)) if norm else 1.0
                    )
                    r = {
                        k: float(np.mean(S.curiosity_reward(jnp.asarray(v * scale), 10.0, True, jnp.asarray(w))))
                        for k, v in sq.items()
                    }
                    name = f"{form}, {label}{', normalized' if norm else ''}"
                    print(
                        f"{name:36s} "
                        + "  ".join(f"{k} {v:.3f}" for k, v in r.items())
                        + f"   held/press {r['held cube'] / r['press']:.2f}"
                    )
                    if label == "all dims" or norm:
                        for k in ("held cube", "press"):
                            weighted = sq[k] * scale * w
                            total = weighted.sum()
                            shares = {g: float(weighted[:, ix].sum() / total) for g, ix in groups().items()}
                            print(f"    {k} shares: {fmt(shares, 0.05)}")


if __name__ == "__main__":
    main()
