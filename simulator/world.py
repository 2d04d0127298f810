"""The MuJoCo world: UAV 1's free body under the PID controller, the person, contacts.

No episode logic and no rendering here: `World` places bodies, advances one
decision (several physics steps) and reports what UAV 1 touched.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported anywhere

import math  # noqa: E402

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from simulator.config import SimConfig  # noqa: E402
from simulator.pid import RigidBodyState, VelocityController, rpy_from_quaternion  # noqa: E402
from simulator.scene import PERSON_BODY, UAV1_BODY, UAV1_GEOM, Scene, build_scene  # noqa: E402

# Contact priority when several kinds touch in one decision: the person last,
# because touching the person is not a failure (it is inside the success radius).
_PRIORITY = ("building", "car", "sign", "pole", "ground", "person")


class World:
    """Model, data and controller of one city; reused across episodes."""

    def __init__(self, config: SimConfig, scene: Scene | None = None) -> None:
        self.config = config
        self.scene = scene or build_scene(config)
        self.model = mujoco.MjModel.from_xml_string(self.scene.xml)
        self.data = mujoco.MjData(self.model)
        self.uav_body = self.model.body(UAV1_BODY).id
        self.uav_geom = self.model.geom(UAV1_GEOM).id
        self.person_mocap = int(self.model.body_mocapid[self.model.body(PERSON_BODY).id])
        # geom id -> obstacle kind ("" for geoms that are not obstacles).
        self.geom_kind = [""] * self.model.ngeom
        for name, kind in self.scene.geom_kinds.items():
            self.geom_kind[self.model.geom(name).id] = kind
        self.geom_kind[self.model.geom("person_body").id] = "person"
        self.controller = VelocityController(
            mass_kg=float(self.model.body_subtreemass[self.uav_body]),
            inertia_kgm2=tuple(float(v) for v in self.model.body_inertia[self.uav_body]),
            altitude_m=config.uav1_altitude_m,
        )
        self.person_xy = np.zeros(2)

    # -- placement ------------------------------------------------------------------
    def reset(self, uav_xy: np.ndarray, uav_yaw: float, person_xy: np.ndarray,
              person_yaw: float) -> None:
        mujoco.mj_resetData(self.model, self.data)
        qpos = self.data.qpos
        qpos[0:3] = (uav_xy[0], uav_xy[1], self.config.uav1_altitude_m)
        qpos[3:7] = (math.cos(uav_yaw / 2), 0.0, 0.0, math.sin(uav_yaw / 2))
        self.data.mocap_pos[self.person_mocap] = (person_xy[0], person_xy[1], 0.0)
        self.data.mocap_quat[self.person_mocap] = (math.cos(person_yaw / 2), 0, 0,
                                                   math.sin(person_yaw / 2))
        self.person_xy = np.asarray(person_xy, dtype=np.float64).copy()
        self.controller.reset()
        mujoco.mj_forward(self.model, self.data)

    # -- dynamics -------------------------------------------------------------------
    def uav_state(self) -> RigidBodyState:
        qpos, qvel = self.data.qpos, self.data.qvel
        return RigidBodyState(
            position=qpos[0:3].copy(),
            velocity=qvel[0:3].copy(),  # free joint: linear velocity in the world frame
            rpy=rpy_from_quaternion(qpos[3:7]),
            body_rates=qvel[3:6].copy(),  # free joint: angular velocity in the body frame
        )

    def step(self, forward_mps: float, yaw_rate_rad_s: float) -> str | None:
        """Advance one decision; return the kind of obstacle UAV 1 touched, if any."""
        touched: set[str] = set()
        dt = self.config.physics_timestep_s
        data, wrench = self.data, self.data.xfrc_applied[self.uav_body]
        for _ in range(self.config.physics_steps_per_decision):
            force, moment = self.controller(data.qpos[0:7].tolist(), data.qvel[0:6].tolist(),
                                            forward_mps, yaw_rate_rad_s, dt)
            wrench[0:3] = force
            wrench[3:6] = moment
            mujoco.mj_step(self.model, data)
            if data.ncon:
                touched |= self._touching()
        # mj_step leaves kinematics and contacts at the state before its
        # integration; one forward pass makes cameras and contacts current.
        mujoco.mj_forward(self.model, self.data)
        touched |= self._touching()
        for kind in _PRIORITY:
            if kind in touched:
                return kind
        return None

    def _touching(self) -> set[str]:
        kinds: set[str] = set()
        contact = self.data.contact
        for i in range(self.data.ncon):
            g1, g2 = int(contact.geom1[i]), int(contact.geom2[i])
            if g1 == self.uav_geom:
                other = g2
            elif g2 == self.uav_geom:
                other = g1
            else:
                continue
            if contact.dist[i] <= 0.0 and self.geom_kind[other]:
                kinds.add(self.geom_kind[other])
        return kinds

    def uav_xy(self) -> np.ndarray:
        return self.data.qpos[0:2].copy()

    def distance(self) -> float:
        """Horizontal distance from UAV 1 to the person, metres."""
        return float(np.hypot(*(self.data.qpos[0:2] - self.person_xy)))
