"""The MuJoCo model of the reach task: a planar two-link arm and a pool of mocap obstacles, as MJCF.

One model serves every context: the obstacles are mocap bodies whose positions travel with the
controls (mujoco.rollout's control_spec includes mjSTATE_MOCAP_POS), so no XML is rebuilt per
rollout. Unused obstacles are parked far outside the workspace.

Collision filtering (contype/conaffinity): robot geoms are type 1 and collide only with type 2, the
obstacles; so the only contacts MuJoCo can make are robot-obstacle contacts, and the contact sensor
counts exactly those. Margins are 0: a contact is a touch or a penetration, never a near miss.

Actuators per joint: a motor (the controller's torque, updated every control period) and a damper
(force = -ctrl * qvel, evaluated by MuJoCo at every physics step and integrated implicitly by the
implicitfast integrator, so a stiff damping gain cannot destabilise the zero-order-hold loop). The
joint's actuatorfrcrange limits the sum of both to the joint's torque limit.
"""
from __future__ import annotations

from typing import NamedTuple

import mujoco
import numpy as np

PLANE_Z = 0.1  # height of the arm's plane above the world origin [m] (cosmetic: nothing else is at z)
PARK = np.array([50.0, 0.0, PLANE_Z])  # where an unused obstacle waits (+ 1 m per index)
DAMPER_MAX = 50.0  # the damper's ctrlrange upper limit [N m s/rad], also the controller's cap on kd


class Layout(NamedTuple):
    """Where things are in the model's vectors (mj_stateSize order)."""

    nstate: int  # mjSTATE_FULLPHYSICS: time, qpos (2), qvel (2)
    ncontrol: int  # CONTROL_SPEC: ctrl (4: motor shoulder, motor elbow, damper shoulder, damper elbow), mocap_pos (3 K)
    nsensor: int  # framepos of the end effector (3), contacts found (1)
    n_obstacles: int  # K mocap obstacles


CONTROL_SPEC = int(mujoco.mjtState.mjSTATE_CTRL) | int(mujoco.mjtState.mjSTATE_MOCAP_POS)
STATE_SPEC = int(mujoco.mjtState.mjSTATE_FULLPHYSICS)
S_TIME, S_QPOS, S_QVEL = 0, 1, 3  # offsets in a FULLPHYSICS state
SENSOR_EE, SENSOR_CONTACT = 0, 3  # offsets in sensordata
NU = 4


def mjcf(p) -> str:
    """The MJCF text for params p (a ReachParams): the arm and p.obstacles_max parked obstacles."""
    (l1, l2), (r1, r2), (m1, m2), (t1, t2) = p.link_length, p.link_radius, p.link_mass, p.torque_max
    obstacles = "\n".join(
        f'    <body name="obstacle{k}" mocap="true" pos="{PARK[0] + k} {PARK[1]} {PARK[2]}">'
        f'<geom name="obstacle{k}" type="sphere" size="{p.obstacle_radius}" contype="2" conaffinity="1" rgba=".5 .5 .5 1"/></body>'
        for k in range(p.obstacles_max))
    return f"""<mujoco model="props-mujoco-reach">
  <option timestep="{p.dt}" integrator="implicitfast">
    <flag autoreset="disable"/>
  </option>
  <default>
    <geom contype="1" conaffinity="2" margin="0" gap="0"/>
    <joint type="hinge" axis="0 0 1" armature="{p.armature}" damping="{p.joint_damping}" actuatorfrclimited="true"/>
  </default>
  <worldbody>
    <body name="upper" pos="0 0 {PLANE_Z}">
      <joint name="shoulder" actuatorfrcrange="{-t1} {t1}"/>
      <geom name="upper" type="capsule" fromto="0 0 0 {l1} 0 0" size="{r1}" mass="{m1}"/>
      <body name="fore" pos="{l1} 0 0">
        <joint name="elbow" actuatorfrcrange="{-t2} {t2}"/>
        <geom name="fore" type="capsule" fromto="0 0 0 {l2} 0 0" size="{r2}" mass="{m2}"/>
        <site name="ee" pos="{l2} 0 0"/>
      </body>
    </body>
{obstacles}
  </worldbody>
  <actuator>
    <motor name="torque_shoulder" joint="shoulder" ctrllimited="true" ctrlrange="{-t1} {t1}"/>
    <motor name="torque_elbow" joint="elbow" ctrllimited="true" ctrlrange="{-t2} {t2}"/>
    <damper name="damping_shoulder" joint="shoulder" kv="1" ctrlrange="0 {DAMPER_MAX}"/>
    <damper name="damping_elbow" joint="elbow" kv="1" ctrlrange="0 {DAMPER_MAX}"/>
  </actuator>
  <sensor>
    <framepos name="ee" objtype="site" objname="ee"/>
    <contact name="hits" subtree1="upper" data="found"/>
  </sensor>
</mujoco>
"""


def build(p) -> tuple[mujoco.MjModel, Layout]:
    """The compiled model for params p and where its state, controls and sensors are."""
    model = mujoco.MjModel.from_xml_string(mjcf(p))
    layout = Layout(
        nstate=mujoco.mj_stateSize(model, STATE_SPEC),
        ncontrol=mujoco.mj_stateSize(model, CONTROL_SPEC),
        nsensor=model.nsensordata,
        n_obstacles=model.nmocap,
    )
    # The vectors this module's offsets assume; a MuJoCo that lays them out otherwise is refused here.
    expected = Layout(1 + 2 + 2, NU + 3 * p.obstacles_max, 3 + 1, p.obstacles_max)
    if layout != expected or model.nu != NU or model.nq != 2 or model.nv != 2:
        raise RuntimeError(f"mujoco {mujoco.__version__} compiled the reach model as {layout}, nu={model.nu}; expected {expected}")
    return model, layout
