"""Robotis OP3 humanoid locomotion on MJX (paper appendix A, Table "OP3").

Observation (49, float32), in the paper's order; `OBS_SLICES` names the parts:
  joints_pos           20  joint angles (rad), actuator order below
  imu_linear_acc        3  accelerometer at the torso IMU, IMU frame (m/s^2; ~+9.81 on z at rest)
  imu_angular_vel       3  gyro at the torso IMU, IMU frame (rad/s)
  imu_gravity           3  unit gravity direction in the IMU frame ((0, 0, -1) when upright)
  action_filter_state  20  the exponential action filter's state, in action units [-1, 1]

Action (20) in [-1, 1], one per joint: head_pan, head_tilt, l_sho_pitch, l_sho_roll, l_el,
r_sho_pitch, r_sho_roll, r_el, l_hip_yaw, l_hip_roll, l_hip_pitch, l_knee, l_ank_pitch,
l_ank_roll, r_hip_yaw, r_hip_roll, r_hip_pitch, r_knee, r_ank_pitch, r_ank_roll.
Each step the clipped action a_t moves the filter, f_t = f_{t-1} + alpha * (a_t - f_{t-1}), and
f_t maps linearly onto the actuator's control range, target = mid + half * f_t, which a position
servo (kp 21.1, |torque| <= 5 Nm) tracks. The control ranges are the bent-knee standing pose
+- a per-joint half width (envs/assets/op3/op3.xml), so f = 0 holds the standing pose.

Episode: control step 0.05 s (`n_substeps` physics steps of `sim_dt`), 200 steps = 10 s. Reset:
the standing pose, joint angles + U(-joint_noise, joint_noise), the filter state set to match
them, zero velocity; every key gives a different start. Termination: the torso's z axis tilts
more than `max_tilt_deg` (15) degrees from the world vertical (`done` = 1).

Task rewards, in [0, 1], every step (`state.metrics`; `state.reward` is walk_forward):
  heading     = the torso x axis projected on the ground plane, normalised
  v           = (root linear velocity in the world frame) . heading
  walk_forward  = upright * clip(v / target_speed, 0, 1)
  walk_backward = upright * clip(-v / target_speed, 0, 1)
where upright = 1 while the tilt is within `max_tilt_deg`, else 0, and target_speed = 0.25 m/s
(dm_control's `tolerance(v, bounds=(target, inf), margin=target, sigmoid="linear")`).

Behaviour features (30 per step, `behaviour_features`; no task reward among them): torso height
(m); torso velocity along and across its heading (m/s) and yaw rate (rad/s); gravity in the IMU
frame (3, the posture); the IMU gyro (3); the 20 joint angles (rad, the pose).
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

XML_PATH = os.path.join(os.path.dirname(__file__), "assets", "op3", "op3.xml")

OBS_SLICES = {
    "joints_pos": slice(0, 20),
    "imu_linear_acc": slice(20, 23),
    "imu_angular_vel": slice(23, 26),
    "imu_gravity": slice(26, 29),
    "action_filter_state": slice(29, 49),
}


@dataclasses.dataclass(frozen=True)
class Config:
    ctrl_dt: float = 0.05
    """Control step (s), the paper's."""
    sim_dt: float = 0.01
    """Physics step (s); ctrl_dt must be a whole multiple of it. 0.01 (5 substeps) is the largest
    step at which MuJoCo keeps the default contact time constant (0.02 s >= 2 dt); standing and
    falling under random actions behave as at 0.005 in C MuJoCo, and MJX's cost is linear in the
    substep count."""
    episode_length: int = 200
    """Control steps per episode (10 s)."""
    solver_iterations: int = 2
    """Constraint solver iterations (MJX cost grows linearly)."""
    ls_iterations: int = 5
    """Line-search iterations of the solver."""
    action_filter_alpha: float = 0.5
    """Exponential filter gain: f_t = f_{t-1} + alpha (a_t - f_{t-1})."""
    joint_noise: float = 0.05
    """Half width (rad) of the uniform noise on the standing pose's joint angles at reset."""
    max_tilt_deg: float = 15.0
    """Torso tilt from upright that ends the episode."""
    target_speed: float = 0.25
    """Speed (m/s) at which the walking rewards saturate at 1."""
    acc_bound: float = 30.0
    """|IMU acceleration| bound (m/s^2) for observation normalisation."""
    gyro_bound: float = 10.0
    """|IMU angular velocity| bound (rad/s) for observation normalisation."""


class OP3(MjxEnv):
    task_names = ("walk_forward", "walk_backward")
    obs_slices = OBS_SLICES

    def __init__(self, **overrides):
        self.config = config = replace_config(Config(), overrides)
        if not 0.0 < config.action_filter_alpha <= 1.0:
            raise ValueError(f"action_filter_alpha must be in (0, 1], got {config.action_filter_alpha}")
        mj_model = mujoco.MjModel.from_xml_path(XML_PATH)
        mj_model.opt.iterations = config.solver_iterations
        mj_model.opt.ls_iterations = config.ls_iterations
        super().__init__(mj_model, config.ctrl_dt, config.sim_dt, config.episode_length)

        key = mj_model.keyframe("stand")
        self._stand_qpos = jnp.asarray(key.qpos, dtype=jnp.float32)
        ctrl_range = mj_model.actuator_ctrlrange.astype(np.float32)
        self._ctrl_mid = jnp.asarray(ctrl_range.mean(axis=1))
        self._ctrl_half = jnp.asarray((ctrl_range[:, 1] - ctrl_range[:, 0]) / 2)
        # Actuators drive the hinges in qpos order (after the 7 free-joint coordinates).
        joint_qpos = mj_model.jnt_qposadr[mj_model.actuator_trnid[:, 0]]
        if not np.array_equal(joint_qpos, np.arange(7, 7 + mj_model.nu)):
            raise ValueError("op3.xml: actuators must follow the joint order")
        self._imu_site = mj_model.site("imu").id
        self._torso_body = mj_model.body("body_link").id
        self._cos_max_tilt = float(np.cos(np.deg2rad(config.max_tilt_deg)))

    # -- contract ------------------------------------------------------------------------------
    @property
    def action_size(self) -> int:
        return self.mj_model.nu

    @property
    def observation_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        # Joint angles can leave the control range under impacts: allow 0.5 rad either side.
        ctrl_range = self.mj_model.actuator_ctrlrange
        c = self.config
        low = np.concatenate([ctrl_range[:, 0] - 0.5, [-c.acc_bound] * 3, [-c.gyro_bound] * 3, [-1.0] * 3, [-1.0] * 20])
        high = np.concatenate([ctrl_range[:, 1] + 0.5, [c.acc_bound] * 3, [c.gyro_bound] * 3, [1.0] * 3, [1.0] * 20])
        return low.astype(np.float32), high.astype(np.float32)

    def reset(self, rng: jax.Array) -> State:
        noise = jax.random.uniform(
            rng, (self.action_size,), minval=-self.config.joint_noise, maxval=self.config.joint_noise
        )
        joints = self._stand_qpos[7:] + noise
        qpos = self._stand_qpos.at[7:].set(joints)
        action_filter = (joints - self._ctrl_mid) / self._ctrl_half
        data = self.pipeline_init(qpos, jnp.zeros(self.mj_model.nv), joints)
        obs, rewards, fallen = self.observe(data, action_filter)
        # The filter lives in info so that the auto-reset wrapper resets it with the physics.
        return State(data, obs, rewards["walk_forward"], fallen, rewards, {"action_filter": action_filter})

    def step(self, state: State, action: jax.Array) -> State:
        action = jnp.clip(action, -1.0, 1.0)
        prev = state.info["action_filter"]
        action_filter = prev + self.config.action_filter_alpha * (action - prev)
        data = self.pipeline_step(state.pipeline_state, self._ctrl_mid + self._ctrl_half * action_filter)
        obs, rewards, fallen = self.observe(data, action_filter)
        info = {**state.info, "action_filter": action_filter}
        return state.replace(
            pipeline_state=data, obs=obs, reward=rewards["walk_forward"], done=fallen, metrics=rewards, info=info
        )

    # -- observation and rewards ---------------------------------------------------------------
    behaviour_feature_names = (
        "torso_height",
        "forward_speed",
        "lateral_speed",
        "yaw_rate",
        "gravity_x",
        "gravity_y",
        "gravity_z",
        "gyro_x",
        "gyro_y",
        "gyro_z",
    ) + tuple(f"joint_{i}" for i in range(20))

    def behaviour_features(self, state: State) -> jax.Array:
        data = state.pipeline_state
        torso_x = data.xmat[self._torso_body][:2, 0]
        heading = torso_x / jnp.maximum(jnp.linalg.norm(torso_x), 1e-6)
        across = jnp.array([-heading[1], heading[0]])
        v = data.qvel[:2]
        o = state.obs
        return jnp.concatenate(
            [
                data.qpos[2:3],
                jnp.stack([v @ heading, v @ across, data.qvel[5]]),
                o[OBS_SLICES["imu_gravity"]],
                o[OBS_SLICES["imu_angular_vel"]],
                o[OBS_SLICES["joints_pos"]],
            ]
        ).astype(jnp.float32)

    def observe(self, data: mjx.Data, action_filter: jax.Array):
        """Observation, task rewards and the termination flag of a physics state."""
        torso_rot = data.xmat[self._torso_body]  # columns are the torso axes in the world frame
        imu_rot = data.site_xmat[self._imu_site]
        gravity = -imu_rot[2, :]  # world (0, 0, -1) expressed in the IMU frame
        # sensordata: accelerometer (3) then gyro (3), as declared in op3.xml.
        obs = jnp.concatenate([data.qpos[7:], data.sensordata[0:3], data.sensordata[3:6], gravity, action_filter])

        upright = torso_rot[2, 2] >= self._cos_max_tilt
        heading = torso_rot[:2, 0] / jnp.maximum(jnp.linalg.norm(torso_rot[:2, 0]), 1e-6)
        speed = jnp.dot(data.qvel[:2], heading) / self.config.target_speed
        rewards = {
            "walk_forward": jnp.where(upright, jnp.clip(speed, 0.0, 1.0), 0.0),
            "walk_backward": jnp.where(upright, jnp.clip(-speed, 0.0, 1.0), 0.0),
        }
        return obs.astype(jnp.float32), rewards, 1.0 - upright.astype(jnp.float32)
