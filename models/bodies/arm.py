"""An overactuated planar arm (DEP-RL's synthetic study): two hinge joints, each driven by k identical torque
actuators of gear 1/k, built from MJCF inside pitorch and registered with gymnasium as
``pitorch/OveractuatedArm-v0``.

k actuators at the same control u give the torque of one actuator at k = 1 (Σ u · gear / k = u · gear), so the
arm is equally strong for every k. What changes with k is what independent actuator noise can do: the torque of k
independent draws of variance σ² with gear 1/k has standard deviation σ · gear / √k, so i.i.d. random excitation
moves the arm less and less, while a controller whose actuators of one joint act together (DEP's drive through
the actuator-joint incidence, :meth:`models.bodies.JointSensors.incidence`) is not weakened.

The arm hangs from a fixed base 1 m above the origin and moves in the vertical x-z plane (hinge axes along y):

* two capsule links of ``length`` (0.3 m) and ``mass`` (0.5 kg) each, no self-collision, no floor;
* joint ranges ±2.5 rad, joint damping ``damping`` (N m s / rad), no armature;
* gravity ``gravity`` (m/s², along −z; 0: none, the arm's own pose holds);
* actuators: k per joint, ``<motor gear="gear / k" ctrlrange="-1 1">``, in joint order (shoulder 0..k−1, elbow
  k..2k−1); the hand is the site ``hand`` at the tip of the second link;
* MuJoCo's default time step 0.002 s, 5 substeps per control step (0.01 s).
"""

from __future__ import annotations

import os
import tempfile

import numpy as np
from gymnasium import utils
from gymnasium.envs.mujoco.mujoco_env import MujocoEnv
from gymnasium.spaces import Box

from pitorch.checks import check_int, check_number

__all__ = ["OveractuatedArmEnv", "overactuated_arm_xml", "ENV_ID"]

ENV_ID = "pitorch/OveractuatedArm-v0"
"""The gymnasium id of :class:`OveractuatedArmEnv` (registered when this module is imported)."""


def overactuated_arm_xml(actuators_per_joint: int = 1, *, mass: float = 0.5, damping: float = 0.05,
                         gravity: float = 0.0, gear: float = 1.0, length: float = 0.3) -> str:
    """The MJCF of the arm (module docstring) with ``actuators_per_joint`` = k actuators of gear ``gear / k`` on
    each of its two joints."""
    k = check_int(actuators_per_joint, "actuators_per_joint")
    mass, gear, length = (check_number(x, name, 0.0) for x, name in ((mass, "mass"), (gear, "gear"),
                                                                     (length, "length")))
    damping = check_number(damping, "damping", 0.0, low_open=False)
    gravity = check_number(gravity, "gravity", 0.0, low_open=False)
    g = f"{gear / k:.17g}"
    motors = "\n".join(f'    <motor name="{joint}_{i}" joint="{joint}" gear="{g}" ctrlrange="-1 1"/>'
                       for joint in ("shoulder", "elbow") for i in range(k))
    L = f"{length:.17g}"
    return f"""<mujoco model="overactuated_arm">
  <compiler angle="radian"/>
  <option timestep="0.002" gravity="0 0 {-gravity:.17g}"/>
  <default>
    <joint type="hinge" axis="0 1 0" limited="true" range="-2.5 2.5" damping="{damping:.17g}"/>
    <geom type="capsule" size="0.02" contype="0" conaffinity="0" rgba="0.8 0.6 0.4 1"/>
    <motor ctrllimited="true"/>
  </default>
  <worldbody>
    <light pos="0 -2 3" dir="0 1 -1"/>
    <body name="base" pos="0 0 1">
      <geom type="sphere" size="0.04" rgba="0.3 0.3 0.3 1"/>
      <body name="upper" pos="0 0 0">
        <joint name="shoulder"/>
        <geom fromto="0 0 0 {L} 0 0" mass="{mass:.17g}"/>
        <body name="fore" pos="{L} 0 0">
          <joint name="elbow"/>
          <geom fromto="0 0 0 {L} 0 0" mass="{mass:.17g}"/>
          <site name="hand" pos="{L} 0 0" size="0.025" rgba="0.2 0.4 0.9 1"/>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
{motors}
  </actuator>
</mujoco>
"""


class OveractuatedArmEnv(MujocoEnv, utils.EzPickle):
    """The overactuated arm as a gymnasium MuJoCo environment: observation (qpos, qvel), 4 values; action the 2k
    actuators' controls in [−1, 1]; reward 0; it never terminates. ``reset`` draws qpos and qvel uniformly within
    ±0.1 and ±0.005 of rest, as gymnasium's reacher does."""

    metadata = {"render_modes": ["human", "rgb_array", "depth_array"], "render_fps": 100}

    def __init__(self, actuators_per_joint: int = 1, mass: float = 0.5, damping: float = 0.05, gravity: float = 0.0,
                 gear: float = 1.0, frame_skip: int = 5, **kwargs):
        utils.EzPickle.__init__(self, actuators_per_joint, mass, damping, gravity, gear, frame_skip, **kwargs)
        self.actuators_per_joint = int(actuators_per_joint)
        xml = overactuated_arm_xml(actuators_per_joint, mass=mass, damping=damping, gravity=gravity, gear=gear)
        handle, path = tempfile.mkstemp(suffix=".xml", prefix="pitorch_arm_")
        try:
            with os.fdopen(handle, "w") as f:
                f.write(xml)
            MujocoEnv.__init__(self, path, frame_skip,
                               observation_space=Box(low=-np.inf, high=np.inf, shape=(4,), dtype=np.float64), **kwargs)
        finally:
            os.unlink(path)                  # the model is compiled: the file is no longer read
        self.metadata = {**self.metadata, "render_fps": int(np.round(1.0 / self.dt))}

    def step(self, action):
        self.do_simulation(action, self.frame_skip)
        if self.render_mode == "human":
            self.render()
        return self._get_obs(), 0.0, False, False, {}

    def reset_model(self):
        qpos = self.init_qpos + self.np_random.uniform(-0.1, 0.1, size=self.model.nq)
        qvel = self.init_qvel + self.np_random.uniform(-0.005, 0.005, size=self.model.nv)
        self.set_state(qpos, qvel)
        return self._get_obs()

    def _get_obs(self):
        return np.concatenate([self.data.qpos, self.data.qvel]).astype(np.float64)


def _register() -> None:
    import gymnasium

    if ENV_ID not in gymnasium.registry:
        gymnasium.register(ENV_ID, entry_point=f"{__name__}:OveractuatedArmEnv")


_register()
