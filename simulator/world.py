"""The MuJoCo world: each seeker's free body under its PID controller (UAV 1 alone by default), the person, contacts.

No episode logic and no rendering here: `World` places bodies, advances one
decision (several physics steps) and reports what the seekers touched (another seeker's hull is kind ``uav``). Under
``random_cities`` it also repaints its one compiled model as another city
(``set_city``): geom positions, sizes and colours, contact flags, bounding
volumes and lights are written in place, so nothing is recompiled and the
cameras keep their GL contexts.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported anywhere

import math  # noqa: E402
from collections.abc import Sequence  # noqa: E402
from dataclasses import dataclass  # noqa: E402

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from simulator.config import SimConfig  # noqa: E402
from simulator.pid import RigidBodyState, VelocityController, rpy_from_quaternion  # noqa: E402
from simulator.scene import (  # noqa: E402
    PARKED_POS,
    PARKED_SIZE,
    PERSON_BODY,
    SUN_LIGHT,
    UAV_KIND,
    City,
    Part,
    Scene,
    build_scene,
    draw_city,
    hull_geom,
)

# Contact priority when several kinds touch in one decision: the person last,
# because touching the person is not a failure (it is inside the success radius).
_PRIORITY = ("building", "car", "sign", "pole", UAV_KIND, "ground", "person")


@dataclass
class Seeker:
    """Where one seeker lives in the model, and its controller."""

    name: str
    body: int
    geom: int
    qpos: int
    """First of its free joint's 7 qpos entries (position, quaternion)."""
    qvel: int
    """First of its free joint's 6 dofs (linear velocity in the world frame, angular in the body frame)."""
    controller: VelocityController


class World:
    """Model, data and controller of one city; reused across episodes."""

    def __init__(self, config: SimConfig, scene: Scene | None = None) -> None:
        self.config = config
        self.scene = scene or build_scene(config)
        self.model = mujoco.MjModel.from_xml_string(self.scene.xml)
        self.data = mujoco.MjData(self.model)
        self.seekers = [self._seeker(name) for name in config.seeker_names]
        self.person_mocap = int(self.model.body_mocapid[self.model.body(PERSON_BODY).id])
        # geom id -> obstacle kind ("" for geoms that are not obstacles).
        self.geom_kind = [""] * self.model.ngeom
        for name, kind in self.scene.geom_kinds.items():
            self.geom_kind[self.model.geom(name).id] = kind
        self.geom_kind[self.model.geom("person_body").id] = "person"
        for seeker in self.seekers:  # what one seeker is to another
            self.geom_kind[seeker.geom] = UAV_KIND
        self._hulls = {seeker.geom: i for i, seeker in enumerate(self.seekers)}  # hull geom id -> seeker index
        self.touching_seekers: list[int] = []
        """The seekers (team order) that touched an obstacle or another seeker during the last decision."""
        self.person_xy = np.zeros(2)
        self.layout_seed = config.layout_seed
        """The city shown now (``set_city`` changes it)."""
        self._pool = CityPool(self.model, self.scene.pool) if self.scene.pool else None
        if self._pool is not None and self.scene.city is not None:
            self._pool.paint(self.scene.city)  # parks the empty slots out of contact

    def _seeker(self, name: str) -> Seeker:
        body = self.model.body(name).id
        joint = int(self.model.body_jntadr[body])
        controller = VelocityController(
            mass_kg=float(self.model.body_subtreemass[body]),
            inertia_kgm2=tuple(float(v) for v in self.model.body_inertia[body]),
            altitude_m=self.config.uav1_altitude_m,
        )
        return Seeker(name, body, self.model.geom(hull_geom(name)).id, int(self.model.jnt_qposadr[joint]),
                      int(self.model.jnt_dofadr[joint]), controller)

    @property
    def controller(self) -> VelocityController:
        """UAV 1's (the first seeker's) controller."""
        return self.seekers[0].controller

    @controller.setter
    def controller(self, controller: VelocityController) -> None:
        self.seekers[0].controller = controller

    # -- cities ---------------------------------------------------------------------
    def set_city(self, layout_seed: int, visuals: bool = True) -> None:
        """Repaint the model as city ``layout_seed`` (``random_cities`` only), with its drawn lighting and colours
        or (``visuals=False``) in the fixed city's, as a world built for that one city shows it; takes effect at
        the next ``reset``."""
        if self._pool is None:
            raise RuntimeError("set_city needs a world built with random_cities (a pool of geoms to repaint)")
        city = draw_city(self.config, layout_seed, visuals=visuals)
        self._pool.paint(city)
        self.scene.city, self.scene.footprints = city, list(city.footprints)
        self.layout_seed = layout_seed

    # -- placement ------------------------------------------------------------------
    def reset(self, uav_xy: np.ndarray, uav_yaw: float | Sequence[float], person_xy: np.ndarray,
              person_yaw: float) -> None:
        """Place the seekers (``uav_xy``: (2,) for one, (K, 2) for K; ``uav_yaw`` a number or K of them) and the
        person, at rest."""
        self.touching_seekers = []
        seekers_xy = np.asarray(uav_xy, dtype=np.float64).reshape(-1, 2)
        yaws = [float(y) for y in np.atleast_1d(np.asarray(uav_yaw, dtype=np.float64))]
        if len(seekers_xy) != len(self.seekers) or len(yaws) != len(self.seekers):
            raise ValueError(f"{len(self.seekers)} seekers need as many positions and yaws, got {len(seekers_xy)} "
                             f"and {len(yaws)}")
        mujoco.mj_resetData(self.model, self.data)
        qpos = self.data.qpos
        for seeker, xy, yaw in zip(self.seekers, seekers_xy, yaws, strict=True):
            a = seeker.qpos
            qpos[a:a + 3] = (xy[0], xy[1], self.config.uav1_altitude_m)
            qpos[a + 3:a + 7] = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
            seeker.controller.reset()
        self.data.mocap_pos[self.person_mocap] = (person_xy[0], person_xy[1], 0.0)
        self.data.mocap_quat[self.person_mocap] = (math.cos(person_yaw / 2), 0, 0,
                                                   math.sin(person_yaw / 2))
        self.person_xy = np.asarray(person_xy, dtype=np.float64).copy()
        mujoco.mj_forward(self.model, self.data)

    # -- dynamics -------------------------------------------------------------------
    def uav_state(self, seeker: int = 0) -> RigidBodyState:
        """Seeker ``seeker``'s state (0: UAV 1)."""
        qpos, qvel = self.data.qpos, self.data.qvel
        a, d = self.seekers[seeker].qpos, self.seekers[seeker].qvel
        return RigidBodyState(
            position=qpos[a:a + 3].copy(),
            velocity=qvel[d:d + 3].copy(),  # free joint: linear velocity in the world frame
            rpy=rpy_from_quaternion(qpos[a + 3:a + 7]),
            body_rates=qvel[d + 3:d + 6].copy(),  # free joint: angular velocity in the body frame
        )

    def step(self, forward_mps: float, yaw_rate_rad_s: float) -> str | None:
        """Advance one decision with UAV 1's command (any other seeker hovers); return the kind of obstacle a seeker
        touched, if any."""
        return self.step_team([(forward_mps, yaw_rate_rad_s)] + [(0.0, 0.0)] * (len(self.seekers) - 1))

    def step_team(self, commands: Sequence[tuple[float, float]]) -> str | None:
        """Advance one decision with each seeker's (forward m/s, yaw rate rad/s), in team order; return the kind of
        obstacle (or ``uav``: another seeker) a seeker touched, if any."""
        if len(commands) != len(self.seekers):
            raise ValueError(f"{len(self.seekers)} seekers need as many commands, got {len(commands)}")
        touched: set[str] = set()
        seekers: set[int] = set()
        dt = self.config.physics_timestep_s
        data = self.data
        wrenches = [data.xfrc_applied[s.body] for s in self.seekers]
        for _ in range(self.config.physics_steps_per_decision):
            for seeker, wrench, (forward_mps, yaw_rate_rad_s) in zip(self.seekers, wrenches, commands, strict=True):
                a, d = seeker.qpos, seeker.qvel
                force, moment = seeker.controller(data.qpos[a:a + 7].tolist(), data.qvel[d:d + 6].tolist(),
                                                  forward_mps, yaw_rate_rad_s, dt)
                wrench[0:3] = force
                wrench[3:6] = moment
            mujoco.mj_step(self.model, data)
            if data.ncon:
                touched |= self._touching(seekers)
        # mj_step leaves kinematics and contacts at the state before its
        # integration; one forward pass makes cameras and contacts current.
        mujoco.mj_forward(self.model, self.data)
        touched |= self._touching(seekers)
        self.touching_seekers = sorted(seekers)
        for kind in _PRIORITY:
            if kind in touched:
                return kind
        return None

    def _touching(self, seekers: set[int]) -> set[str]:
        """The kinds a seeker's hull touches now; the seekers that touch an obstacle or another seeker are added to
        ``seekers``."""
        kinds: set[str] = set()
        contact = self.data.contact
        hulls = self._hulls
        for i in range(self.data.ncon):
            g1, g2 = int(contact.geom1[i]), int(contact.geom2[i])
            if g1 in hulls:
                other = g2
            elif g2 in hulls:
                other = g1
            else:
                continue
            kind = self.geom_kind[other]
            if contact.dist[i] <= 0.0 and kind:
                kinds.add(kind)
                if kind != "person":
                    seekers.update(hulls[g] for g in (g1, g2) if g in hulls)
        return kinds

    def uav_xy(self, seeker: int = 0) -> np.ndarray:
        """Seeker ``seeker``'s horizontal position (0: UAV 1)."""
        a = self.seekers[seeker].qpos
        return self.data.qpos[a:a + 2].copy()

    def distances(self) -> list[float]:
        """Horizontal distance from each seeker to the person, metres, in team order."""
        qpos = self.data.qpos
        return [float(np.hypot(*(qpos[s.qpos:s.qpos + 2] - self.person_xy))) for s in self.seekers]

    def distance(self) -> float:
        """Horizontal distance from the closest seeker (UAV 1 alone by default) to the person, metres."""
        return min(self.distances())


class CityPool:
    """The static geoms of a ``random_cities`` model, one per slot, and how to repaint them as any city.

    What MuJoCo derives from a geom at compile time and reads again when it collides is rewritten with it: the
    bounding sphere and box (``geom_rbound``, ``geom_aabb``) and the world body's bounding volume hierarchy
    (``bvh_aabb``, refitted bottom-up over the compiled tree: any tree whose boxes hold their children's is
    correct). An empty slot is parked under the ground, transparent and out of contact."""

    def __init__(self, model: mujoco.MjModel, pool: tuple[Part, ...]) -> None:
        self.model = model
        self.slots = [p.slot for p in pool]
        self.types = [p.type for p in pool]
        self.kinds = [p.kind for p in pool]
        self.ids = np.array([model.geom(p.slot).id for p in pool])
        if not np.allclose(model.geom_quat[self.ids], (1, 0, 0, 0)) or model.geom_bodyid[self.ids].any():
            raise ValueError("a city's geoms must be axis-aligned geoms of the world body")
        self.solid = np.array([t != "plane" for t in self.types])
        self.cylinder = np.array([t == "cylinder" for t in self.types])
        self.sphere = np.array([t == "sphere" for t in self.types])
        self.sun = model.light(SUN_LIGHT).id
        first, count = int(model.body_bvhadr[0]), int(model.body_bvhnum[0])
        self.nodes = np.arange(first, first + count)
        children = model.bvh_child[self.nodes]
        self.leaf = (children < 0).all(axis=1)
        # Internal nodes deepest first: each level's boxes are their children's, computed the level before.
        depth = model.bvh_depth[self.nodes]
        self.levels = [self.nodes[(depth == d) & ~self.leaf] for d in sorted(set(depth[~self.leaf]), reverse=True)]

    def paint(self, city: City) -> None:
        """Write ``city`` into the model: every slot its part or parked, the lights, the bounding volumes."""
        m = self.model
        parts = {p.slot: p for p in city.parts}
        unknown = set(parts) - set(self.slots)
        if unknown:
            raise ValueError(f"city {city.layout_seed} has parts the pool has no slot for: {sorted(unknown)}")
        chosen = [parts.get(slot) or Part(slot, kind, type_, PARKED_POS, PARKED_SIZE[type_], (0.0, 0.0, 0.0),
                                          shown=False)
                  for slot, kind, type_ in zip(self.slots, self.kinds, self.types, strict=True)]
        ids, solid = self.ids, self.solid
        # Numbers as the MJCF writes them (4 significant digits), so a repainted city is the compiled one.
        m.geom_rgba[ids] = _as_written([(*p.rgb, 1.0 if p.shown else 0.0) for p in chosen])
        contact = [1 if p.kind and p.shown else 0 for p in chosen]
        m.geom_contype[ids] = contact
        m.geom_conaffinity[ids] = contact
        size = _as_written([(*p.size, 0.0, 0.0)[:3] for p in chosen])
        half = size.copy()  # half extents of each geom's box, in its own frame
        half[self.cylinder] = size[self.cylinder][:, [0, 0, 1]]
        half[self.sphere] = size[self.sphere][:, [0, 0, 0]]
        rbound = np.linalg.norm(half, axis=1)
        rbound[self.cylinder] = np.hypot(size[self.cylinder, 0], size[self.cylinder, 1])
        rbound[self.sphere] = size[self.sphere, 0]
        g = ids[solid]  # the ground plane keeps its infinite bounds; it is only recoloured
        m.geom_pos[g] = _as_written([p.pos for p in chosen])[solid]
        m.geom_size[g] = size[solid]
        m.geom_aabb[g, :3] = 0.0
        m.geom_aabb[g, 3:] = half[solid]
        m.geom_rbound[g] = rbound[solid]
        looks = city.visuals
        sun = _as_written([looks.sun_dir])[0]
        m.light_dir[self.sun] = sun / np.linalg.norm(sun)
        m.light_diffuse[self.sun] = _as_written([[looks.sun_diffuse]])[0, 0]
        m.vis.headlight.ambient[:] = _as_written([[looks.ambient]])[0, 0]
        m.vis.headlight.diffuse[:] = _as_written([[looks.headlight]])[0, 0]
        self._refit()

    def _refit(self) -> None:
        """Every node's box of the world body's tree from the geoms' boxes up (the world frame is the world
        body's inertial frame: no transform)."""
        m = self.model
        leaves = self.nodes[self.leaf]
        geoms = m.bvh_nodeid[leaves]
        m.bvh_aabb[leaves, :3] = m.geom_pos[geoms] + m.geom_aabb[geoms, :3]
        m.bvh_aabb[leaves, 3:] = m.geom_aabb[geoms, 3:]
        for nodes in self.levels:
            children = m.bvh_child[nodes]
            children = np.where(children < 0, children[:, ::-1], children) + self.nodes[0]  # a lone child twice
            a, b = m.bvh_aabb[children].transpose(1, 0, 2)
            low = np.minimum(a[:, :3] - a[:, 3:], b[:, :3] - b[:, 3:])
            high = np.maximum(a[:, :3] + a[:, 3:], b[:, :3] + b[:, 3:])
            m.bvh_aabb[nodes, :3] = (low + high) / 2
            m.bvh_aabb[nodes, 3:] = (high - low) / 2


def _as_written(rows: list) -> np.ndarray:
    """Numbers as the scene's MJCF writes them (``simulator.scene._f``: 4 significant digits)."""
    return np.array([[float(f"{v:.4g}") for v in row] for row in rows])
