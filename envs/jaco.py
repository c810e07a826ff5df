"""Kinova JACO arm + 3-finger hand over a bin with two cubes, on MJX (paper appendix A, "JACO").

Scene (envs/assets/jaco/scene.xml): dm_control's JACO arm and hand, standing behind a bin whose
four walls slope outward (55 deg), inner floor 0.3 x 0.3 m, 0.1 m high; two 5 cm cubes of 0.1 kg,
O1 red and O2 blue, with free joints. Collision uses primitives only (finger capsules, palm sphere,
boxes for the walls and cubes, the floor plane) and 29 explicit pairs; see the XML's header.

Observation (72, float32), in the paper's order (Table "JACO"); `OBS_SLICES` names the parts:
  arm_joints_pos        6  arm joint angles (rad), joints 1..6
  arm_joints_vel        6  arm joint velocities (rad/s)
  finger_joints_pos     3  finger joint angles (rad), 0.15 open .. 1.35 closed
  finger_joints_vel     3  finger joint velocities (rad/s)
  fingertip_sensors     3  touch sensors on the distal finger links (normal force, N)
  pinch_site_pos        3  the pinch site between the fingertips, world frame (m)
  then per cube, red ("red_*") then blue ("blue_*"), 24 each:
  *_rel_pos             3  cube position minus pinch-site position, world frame (m)
  *_pos                 3  cube centre, world frame (m)
  *_quat                4  cube orientation (w, x, y, z)
  *_linvel              3  cube linear velocity, world frame (m/s)
  *_angvel              3  cube angular velocity, world frame (rad/s)
  *_proptype            5  one-hot prop type; cubes are type 0, so (1, 0, 0, 0, 0)
  *_dimensions          3  cube edge lengths (m), (0.05, 0.05, 0.05)
`observation_bounds` are fixed boxes of what the robot reaches, so that a normalised dimension
uses most of [-1, 1] (SelMo's curiosity reward weighs each dimension by its normalised error):
joint ranges + 0.1 rad; 1.5x the servo speed limits; touch 0..30 N (a held scripted grasp presses
14 N per finger, 28.5 N at most); the pinch site's reach; cube centres in the bin region (x, y
within +-0.25 m, the rim is at +-0.22; z 0..0.45 m, so a 5 cm lift moves the normalised height by
0.22); rel_pos as cube box minus pinch-site box; cube speeds 1 m/s, spins 10 rad/s. Measured in
C MuJoCo by `benchmarks/jaco_probe.py` (16,000 steps from resets under Gaussian and held-uniform
random actions, scripted grasps and presses): outside the bounds fell 1.15% of the touch readings
(presses and impacts, which clip) and no other value. `wide_observation_bounds` restores the
earlier boxes (cubes +-1 m, rel_pos +-2 m, touch 20 N, 2x speed limits), for ablations.

Action (9) in [-1, 1] (clipped): joint VELOCITY targets, arm joints 1..6 then fingers 1..3,
scaled by each joint's speed limit (36 deg/s for joints 1-3, 48 deg/s for 4-6, the Kinova
firmware's limits that dm_control uses; 1 rad/s for the fingers). Velocity rather than position
targets because that is how dm_control's JACO and the SAC-X / SelMo line of work drive this arm:
a zero action holds the current pose (gravity is compensated), so a random or Gaussian policy
explores around where the hand is instead of jumping between random poses across the whole joint
range, and small actions give the fine motions grasping needs. Each joint is a velocity servo,
torque = D * (a * vmax - qdot), made of a motor and joint damping D so that MuJoCo's Euler
integrator treats the damping implicitly (stable at any dt); peak torques are the datasheet's
(30.5 / 6.8 / 1 Nm).

Episode: control step 0.05 s (`n_substeps` physics steps of `sim_dt`), 400 steps = 20 s, no early
termination (`done` is always 0; the training wrapper truncates at `episode_length`). Reset: the
home pose (hand pointing down, pinch site 0.3 m above the bin's centre, fingers open), arm joints
+ U(-joint_noise, joint_noise), fingers + U(0, finger_noise), zero velocity; each cube resting on
the bin floor at a uniform position in the square |x|, |y| <= cube_spawn_half with a uniform yaw,
the two at least `cube_min_separation` apart (centres), so they never overlap. Every key gives a
different start.

Task rewards, sparse 0 or 1, every step (`state.metrics`; `state.reward` is lift_red), with
p = pinch-site position, c = cube centre, z_rest = the cube's half size (resting on the floor):
  reach_<cube> = 1[ |p - c| < reach_threshold ]                                (0.05 m)
  lift_<cube>  = 1[ c_z > z_rest + lift_height  and  |p - c| < reach_threshold ] (0.05 m, 0.05 m)
  move_red     = 1[ |linear velocity of the red cube| > move_speed ]           (0.05 m/s)
lift asks for the cube clearly above its resting height AND at the pinch site, i.e. held in the
hand, so that a cube pushed up a slanted wall or tossed into the air does not count.

Behaviour features (15 per step, `behaviour_features`; no task reward among them): the pinch
site's position (3); the mean finger angle (rad, how closed the hand is); the summed fingertip
force (N); per cube, red then blue: its position (3), its speed (m/s) and its distance to the
pinch site (m).
"""

from __future__ import annotations

import dataclasses
import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax.envs.base import State
from mujoco import mjx

from envs.base import MjxEnv, replace_config

XML_PATH = os.path.join(os.path.dirname(__file__), "assets", "jaco", "scene.xml")

CUBES = ("red", "blue")
_PROPRIO = (
    ("arm_joints_pos", 6),
    ("arm_joints_vel", 6),
    ("finger_joints_pos", 3),
    ("finger_joints_vel", 3),
    ("fingertip_sensors", 3),
    ("pinch_site_pos", 3),
)
_PER_CUBE = (
    ("rel_pos", 3),
    ("pos", 3),
    ("quat", 4),
    ("linvel", 3),
    ("angvel", 3),
    ("proptype", 5),
    ("dimensions", 3),
)


def _obs_slices() -> dict[str, slice]:
    slices, start = {}, 0
    for name, size in _PROPRIO + tuple((f"{c}_{n}", s) for c in CUBES for n, s in _PER_CUBE):
        slices[name] = slice(start, start + size)
        start += size
    return slices


OBS_SLICES = _obs_slices()
OBS_SIZE = 72
assert max(s.stop for s in OBS_SLICES.values()) == OBS_SIZE


FIRM_GRIP_FINGER_GAIN = 10.0
FIRM_GRIP_FRICTION = 2.0
FIRM_GRIP_SOLIMP = (0.97, 0.995, 0.001)


def hand_cube_pairs(m: mujoco.MjModel) -> list[int]:
    """Indices of the explicit contact pairs between the hand (palm, finger links) and a cube."""
    cubes = {m.geom(f"{c}_cube").id for c in CUBES}
    hand = {i for i in range(m.ngeom) if m.geom(i).name.startswith(("palm", "finger"))}
    return [
        i
        for i in range(m.npair)
        if {m.pair_geom1[i], m.pair_geom2[i]} & cubes and {m.pair_geom1[i], m.pair_geom2[i]} & hand
    ]


def firm_grip(m: mujoco.MjModel) -> None:
    """`Config.firm_grip`, in place: finger torque clip(10 a, -1, 1) Nm (at a stall the servo's
    torque is its motor's), and hand x cube contacts with more friction and a harder solimp."""
    fingers = np.arange(6, 9)
    m.actuator_gainprm[fingers, 0] *= FIRM_GRIP_FINGER_GAIN
    m.actuator_forcelimited[fingers] = 1
    m.actuator_forcerange[fingers] = [-1.0, 1.0]
    for i in hand_cube_pairs(m):
        m.pair_friction[i, :2] = FIRM_GRIP_FRICTION
        m.pair_solimp[i, :3] = FIRM_GRIP_SOLIMP


@dataclasses.dataclass(frozen=True)
class Config:
    ctrl_dt: float = 0.05
    """Control step (s), the paper's."""
    sim_dt: float = 0.01
    """Physics step (s); ctrl_dt must be a whole multiple of it. 0.01 (5 substeps) rather than
    0.005: the servos' damping is implicit and the contacts (solref 0.02 = 2 sim_dt) stay stiff;
    C MuJoCo rollouts under random actions peaked at 0.43 mm cube penetration (0.27 mm at 0.005)
    with no instability, and MJX's cost is linear in the substeps."""
    episode_length: int = 400
    """Control steps per episode (20 s)."""
    solver_iterations: int = 4
    """Constraint solver (Newton) iterations; MJX cost grows linearly."""
    ls_iterations: int = 6
    """Line-search iterations of the solver."""
    joint_noise: float = 0.05
    """Half width (rad) of the uniform noise on the arm's home joint angles at reset."""
    finger_noise: float = 0.05
    """Width (rad) of the uniform noise added to the open finger angle (0.2) at reset."""
    cube_spawn_half: float = 0.1
    """Cube centres spawn uniformly in |x|, |y| <= this (m); the inner floor is +-0.15 and a
    yawed cube reaches 0.036 from its centre."""
    cube_min_separation: float = 0.08
    """Minimum distance (m) between the cubes' centres at reset (> 0.071, two half-diagonals)."""
    reach_threshold: float = 0.05
    """reach / lift: the pinch site within this distance (m) of the cube's centre."""
    lift_height: float = 0.05
    """lift: the cube's centre this far (m) above its resting height."""
    move_speed: float = 0.05
    """move_red: the red cube's linear speed above this (m/s)."""
    touch_bound: float = 30.0
    """Upper bound (N) of a fingertip touch reading for observation normalisation (a held grasp
    reads ~14 N per finger, at most 28 N; harder presses and impacts clip)."""
    cube_linvel_bound: float = 1.0
    """|cube linear velocity| bound (m/s) for observation normalisation."""
    cube_angvel_bound: float = 10.0
    """|cube angular velocity| bound (rad/s) for observation normalisation."""
    firm_grip: bool = False
    """A hand that holds what it grips, closer to dm_control's hand servo (full force for any
    positive command): the finger motors give clip(10 a, -1, 1) Nm instead of a Nm, and the
    palm/finger x cube contacts get friction 2 and solimp (0.97, 0.995, 0.001) instead of 1 and
    MuJoCo's (0.9, 0.95, 0.001). `benchmarks/jaco_grip_probe.py` measures both hands."""
    wide_observation_bounds: bool = False
    """Normalise with the earlier, wider boxes (cube x/y +-1 m, z -0.1..1.2 m, rel_pos +-2 m, touch
    20 N, cube speed 2 m/s, spin 20 rad/s, 2x the servo speed limits) instead of the reach boxes."""


class Jaco(MjxEnv):
    task_names = ("reach_red", "reach_blue", "lift_red", "lift_blue", "move_red")
    obs_slices = OBS_SLICES

    def __init__(self, **overrides):
        self.config = config = replace_config(Config(), overrides)
        if config.cube_min_separation > 2 * config.cube_spawn_half * np.sqrt(2):
            raise ValueError("cube_min_separation does not fit in the spawn square")
        mj_model = mujoco.MjModel.from_xml_path(XML_PATH)
        mj_model.opt.iterations = config.solver_iterations
        mj_model.opt.ls_iterations = config.ls_iterations
        if config.firm_grip:
            firm_grip(mj_model)
        super().__init__(mj_model, config.ctrl_dt, config.sim_dt, config.episode_length)

        m = mj_model
        if m.nu != 9 or not np.array_equal(m.actuator_trnid[:, 0], np.arange(9)) or m.nq != 23:
            raise ValueError("scene.xml: expected 9 actuated hinges (arm 1..6, fingers 1..3) then two free joints")
        self._home_qpos = jnp.asarray(m.keyframe("home").qpos, dtype=jnp.float32)
        self._pinch_site = m.site("pinchsite").id
        self._cube_body = [m.body(f"{c}_cube").id for c in CUBES]
        self._cube_qpos = [int(m.jnt_qposadr[m.joint(f"{c}_cube").id]) for c in CUBES]
        self._cube_qvel = [int(m.jnt_dofadr[m.joint(f"{c}_cube").id]) for c in CUBES]
        half = m.geom_size[m.geom("red_cube").id]
        if not np.allclose(half, m.geom_size[m.geom("blue_cube").id]) or not np.allclose(half, half[0]):
            raise ValueError("scene.xml: the two cubes must be same-sized cubes")
        self._cube_half = float(half[0])
        self._cube_dims = jnp.asarray(2 * half, dtype=jnp.float32)
        self._proptype = jnp.eye(5, dtype=jnp.float32)[0]
        self._touch_adr = np.asarray([m.sensor_adr[m.sensor(f"fingertip_{i}").id] for i in (1, 2, 3)])
        # Free-space speed limit of each servo: motor gear / joint damping.
        self._vmax = m.actuator_gear[:, 0] / m.dof_damping[:9]

    # -- contract ------------------------------------------------------------------------------
    @property
    def action_size(self) -> int:
        return self.mj_model.nu

    @property
    def observation_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        if self.config.wide_observation_bounds:
            return self._wide_observation_bounds()
        c, rng = self.config, self.mj_model.jnt_range[:9]
        vel = 1.5 * self._vmax  # servos hold their limit; impacts briefly exceed it (measured max 1.42x)
        # The pinch site's reach (measured -0.73..0.62, -0.43..0.99, -0.02..1.19 under random
        # actions), and the bin region that the cubes stay in unless thrown out.
        hand_lo, hand_hi = np.array([-0.8, -0.5, -0.05]), np.array([0.8, 1.1, 1.2])
        cube_lo, cube_hi = np.array([-0.25, -0.25, 0.0]), np.array([0.25, 0.25, 0.45])
        return self._bounds(
            rng, vel, c.touch_bound, hand_lo, hand_hi, cube_lo, cube_hi, c.cube_linvel_bound, c.cube_angvel_bound
        )

    def _wide_observation_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The boxes before the reach bounds: the arm's whole reach sphere for hand and cubes."""
        rng = self.mj_model.jnt_range[:9]
        work_lo, work_hi = np.array([-1.0, -0.6, -0.1]), np.array([1.0, 1.4, 1.2])
        cube_lo, cube_hi = np.array([-1.0, -1.0, -0.1]), np.array([1.0, 1.0, 1.2])
        return self._bounds(
            rng,
            2.0 * self._vmax,
            20.0,
            work_lo,
            work_hi,
            cube_lo,
            cube_hi,
            2.0,
            20.0,
            rel_lo=work_lo - work_hi,
            rel_hi=work_hi - work_lo,
        )

    @staticmethod
    def _bounds(rng, vel, touch, hand_lo, hand_hi, cube_lo, cube_hi, linvel, angvel, rel_lo=None, rel_hi=None):
        """(low, high) in observation order from the boxes of each part."""
        rel_lo = cube_lo - hand_hi if rel_lo is None else rel_lo
        rel_hi = cube_hi - hand_lo if rel_hi is None else rel_hi
        lo = [rng[:6, 0] - 0.1, -vel[:6], rng[6:, 0] - 0.1, -vel[6:], np.zeros(3), hand_lo]
        hi = [rng[:6, 1] + 0.1, vel[:6], rng[6:, 1] + 0.1, vel[6:], np.full(3, touch), hand_hi]
        for _ in CUBES:
            lo += [rel_lo, cube_lo, -np.ones(4), np.full(3, -linvel), np.full(3, -angvel), np.zeros(5), np.zeros(3)]
            hi += [rel_hi, cube_hi, np.ones(4), np.full(3, linvel), np.full(3, angvel), np.ones(5), np.full(3, 0.1)]
        return np.concatenate(lo).astype(np.float32), np.concatenate(hi).astype(np.float32)

    def reset(self, rng: jax.Array) -> State:
        c = self.config
        k_arm, k_finger, k_cubes = jax.random.split(rng, 3)
        qpos = self._home_qpos
        qpos = qpos.at[:6].add(jax.random.uniform(k_arm, (6,), minval=-c.joint_noise, maxval=c.joint_noise))
        qpos = qpos.at[6:9].add(jax.random.uniform(k_finger, (3,), maxval=c.finger_noise))

        red, blue = self.spawn_cubes(k_cubes)
        for i, pose in enumerate((red, blue)):
            a = self._cube_qpos[i]
            qpos = qpos.at[a : a + 7].set(pose)

        data = self.pipeline_init(qpos, jnp.zeros(self.mj_model.nv), jnp.zeros(self.mj_model.nu))
        obs, rewards = self.observe(data)
        return State(data, obs, rewards["lift_red"], jnp.zeros(()), rewards, {})

    def spawn_cubes(self, rng: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Resting poses (x, y, z, qw, qx, qy, qz) of the red and blue cubes for a reset.

        Red is uniform in the spawn square; blue is the first of 16 uniform candidates at least
        `cube_min_separation` from red, else the square's corner farthest from red (at least
        sqrt(2) * cube_spawn_half away), so the cubes never overlap. Each gets a uniform yaw.
        """
        c = self.config
        k_red, k_blue, k_yaw = jax.random.split(rng, 3)
        h = c.cube_spawn_half
        red = jax.random.uniform(k_red, (2,), minval=-h, maxval=h)
        candidates = jax.random.uniform(k_blue, (16, 2), minval=-h, maxval=h)
        candidates = jnp.concatenate([candidates, -h * jnp.where(red >= 0, 1.0, -1.0)[None]])
        ok = jnp.linalg.norm(candidates - red, axis=1) >= c.cube_min_separation
        blue = candidates[jnp.argmax(ok)]
        yaw = jax.random.uniform(k_yaw, (2,), minval=-jnp.pi, maxval=jnp.pi)
        poses = []
        for xy, angle in zip((red, blue), yaw):
            quat = jnp.array([jnp.cos(angle / 2), 0.0, 0.0, jnp.sin(angle / 2)])
            poses.append(jnp.concatenate([xy, jnp.array([self._cube_half]), quat]))
        return poses[0], poses[1]

    def step(self, state: State, action: jax.Array) -> State:
        data = self.pipeline_step(state.pipeline_state, jnp.clip(action, -1.0, 1.0))
        obs, rewards = self.observe(data)
        return state.replace(
            pipeline_state=data, obs=obs, reward=rewards["lift_red"], done=jnp.zeros_like(state.done), metrics=rewards
        )

    # -- observation and rewards ---------------------------------------------------------------
    behaviour_feature_names = ("pinch_x", "pinch_y", "pinch_z", "finger_closure", "touch_total") + tuple(
        f"{c}_{n}" for c in CUBES for n in ("x", "y", "z", "speed", "hand_distance")
    )

    def behaviour_features(self, state: State) -> jax.Array:
        o, S = state.obs, OBS_SLICES
        parts = [
            o[S["pinch_site_pos"]],
            jnp.mean(o[S["finger_joints_pos"]])[None],
            jnp.sum(o[S["fingertip_sensors"]])[None],
        ]
        for c in CUBES:
            parts += [
                o[S[f"{c}_pos"]],
                jnp.linalg.norm(o[S[f"{c}_linvel"]])[None],
                jnp.linalg.norm(o[S[f"{c}_rel_pos"]])[None],
            ]
        return jnp.concatenate(parts).astype(jnp.float32)

    def observe(self, data: mjx.Data):
        """Observation (72) and the task rewards of a physics state."""
        c = self.config
        pinch = data.site_xpos[self._pinch_site]
        parts = [
            data.qpos[0:6],
            data.qvel[0:6],
            data.qpos[6:9],
            data.qvel[6:9],
            data.sensordata[self._touch_adr],
            pinch,
        ]
        rewards = {}
        for i, name in enumerate(CUBES):
            qa, va = self._cube_qpos[i], self._cube_qvel[i]
            pos, quat = data.qpos[qa : qa + 3], data.qpos[qa + 3 : qa + 7]
            linvel = data.qvel[va : va + 3]
            # A free joint's angular velocity is in the body frame: rotate it to the world's.
            angvel = data.xmat[self._cube_body[i]] @ data.qvel[va + 3 : va + 6]
            parts += [pos - pinch, pos, quat, linvel, angvel, self._proptype, self._cube_dims]

            near = jnp.linalg.norm(pos - pinch) < c.reach_threshold
            lifted = pos[2] > self._cube_half + c.lift_height
            rewards[f"reach_{name}"] = near.astype(jnp.float32)
            rewards[f"lift_{name}"] = (near & lifted).astype(jnp.float32)
            if name == "red":
                rewards["move_red"] = (jnp.linalg.norm(linvel) > c.move_speed).astype(jnp.float32)
        obs = jnp.concatenate(parts).astype(jnp.float32)
        return obs, {k: rewards[k] for k in self.task_names}
