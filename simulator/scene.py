"""MJCF of the urban intersection, generated from a SimConfig (pure: no MuJoCo import).

World frame: x east, y north, z up, origin at the centre of the crossing. One
road runs along x, one along y. Buildings fill the four corner blocks, vans
are parked at the curbs of the four arms, signs and lamp poles stand on the
sidewalks. Every obstacle geom is named ``<kind>_<index>[_part]`` and is listed
in ``Scene.geom_kinds`` so that contacts can be told apart (building, car,
sign, pole, ground, person; a seeker's hull is of kind ``uav`` to the other seekers). The layout is drawn from
``config.layout_seed``.

The team: seeker ``<name>`` (``config.seeker_names``) is a free body ``<name>`` with hull ``<name>_hull`` and front
camera ``<name>_front``; observer ``<name>`` (``config.observer_names``) a static body with down camera
``<name>_down`` over its view's centre (``config.observer_views``). One seeker and one observer are uav1 and uav2,
the MJCF as it always was.

A city is a list of ``Part`` (one static geom each, named by its slot) with its footprints and lighting:
``draw_city(config, layout_seed)``. With ``config.random_cities`` the MJCF is a pool: every slot the config
can fill is a named geom (those a city leaves empty are parked out of sight), so that ``simulator.world``
repaints one compiled model per episode instead of compiling a new one; each drawn city also draws its
lighting and the colours of the ground, sidewalks and asphalt (``draw_city(..., visuals=True)``). Without it
the MJCF is the one city of ``layout_seed`` in today's light, as it always was.

Rendering cost is dominated by shadows here: the scene disables them (light
castshadow, shadowsize=0), uses no reflections and offsamples=0.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from simulator.config import SimConfig

OBSTACLE_KINDS = ("building", "car", "sign", "pole", "uav", "ground", "person")

# Vehicle colours: none of them is close to the person's magenta.
CAR_COLOURS = (
    (0.9, 0.9, 0.9), (0.1, 0.1, 0.12), (0.55, 0.57, 0.6), (0.15, 0.25, 0.6),
    (0.5, 0.08, 0.08), (0.1, 0.4, 0.2), (0.85, 0.7, 0.1),
)
BUILDING_COLOURS = (
    (0.76, 0.68, 0.55), (0.62, 0.5, 0.42), (0.7, 0.72, 0.74), (0.55, 0.6, 0.66),
    (0.8, 0.76, 0.7),
)
SEEKER_COLOURS = (
    (0.1, 0.55, 0.95), (0.95, 0.55, 0.1), (0.2, 0.8, 0.3), (0.95, 0.9, 0.2),
    (0.3, 0.9, 0.9), (0.9, 0.3, 0.2), (0.5, 0.5, 0.5), (1.0, 1.0, 1.0),
)
"""Hull colours of seekers 1, 2, ... (UAV 1's blue first); none is close to the person's magenta."""
PERSON_BODY = "person"
CHASE_CAMERA = "chase"
UAV_KIND = "uav"
"""Contact kind of a seeker's hull, as another seeker touches it."""


def hull_geom(seeker: str) -> str:
    return f"{seeker}_hull"


def front_camera(seeker: str) -> str:
    return f"{seeker}_front"


def down_camera(observer: str) -> str:
    return f"{observer}_down"


FRONT_CAMERA = front_camera("uav1")
"""UAV 1's front camera (the first seeker's)."""
TOP_CAMERA = down_camera("uav2")
"""UAV 2's down camera (the observer of the two-agent task)."""
SUN_LIGHT = "sun"


@dataclass(frozen=True)
class Footprint:
    """Axis-aligned ground footprint of an obstacle (centre and half sizes, metres)."""

    kind: str
    cx: float
    cy: float
    hx: float
    hy: float

    def distance_to(self, x: float, y: float) -> float:
        """Horizontal distance from (x, y) to this footprint (0 inside)."""
        dx = max(abs(x - self.cx) - self.hx, 0.0)
        dy = max(abs(y - self.cy) - self.hy, 0.0)
        return float(np.hypot(dx, dy))


@dataclass(frozen=True)
class Part:
    """One static geom of a city, named by its slot (``building_3``, ``car_1_cabin``, ``pole_0_lamp``, ...)."""

    slot: str
    kind: str
    """Obstacle kind (``OBSTACLE_KINDS``), or "" for a painted surface that is never in contact."""
    type: str
    """MJCF geom type: plane, box, cylinder or sphere."""
    pos: tuple[float, ...]
    size: tuple[float, ...]
    """MJCF size: half sizes of a box, (radius, half height) of a cylinder, (radius,) of a sphere."""
    rgb: tuple[float, ...]
    shown: bool = True
    """False: a slot of the pool that this city leaves empty (parked out of sight, never in contact)."""


@dataclass(frozen=True)
class Visuals:
    """Lighting and surface colours of a city; the defaults are the fixed city's (today's scene)."""

    sun_dir: tuple[float, float, float] = (0.3, 0.2, -1.0)
    """Direction of the directional light (not normalised; it casts no shadows)."""
    sun_diffuse: float = 0.5
    """Grey level of the sun's diffuse light."""
    ambient: float = 0.45
    """Grey level of the headlight's ambient light."""
    headlight: float = 0.35
    """Grey level of the headlight's diffuse light."""
    ground: tuple[float, float, float] = (0.42, 0.45, 0.38)
    sidewalk: tuple[float, float, float] = (0.62, 0.62, 0.6)
    asphalt: tuple[float, float, float] = (0.22, 0.22, 0.24)


@dataclass
class City:
    """One city: its static geoms, obstacle footprints and visuals, all drawn from ``layout_seed``."""

    layout_seed: int
    parts: list[Part]
    footprints: list[Footprint]
    visuals: Visuals


@dataclass
class Scene:
    xml: str
    geom_kinds: dict[str, str]
    footprints: list[Footprint] = field(default_factory=list)
    city: City | None = None
    """The city the MJCF shows (``layout_seed``'s)."""
    pool: tuple[Part, ...] = ()
    """``random_cities`` only: every slot of the compiled model in order, empty ones parked."""


VISUALS_STREAM = 1
"""Second word of the seed of a city's visuals (``draw_visuals``): its own stream, so that drawing them leaves
the layout of the same seed unchanged."""
PARKED_POS = (0.0, 0.0, -100.0)
"""Where an empty slot of the pool waits: under the ground, far from anything."""
PARKED_SIZE = {"box": (0.01, 0.01, 0.01), "cylinder": (0.01, 0.01), "sphere": (0.01,)}


def build_scene(config: SimConfig) -> Scene:
    """Build the MJCF text, the geom-name-to-kind map and obstacle footprints: the city of
    ``config.layout_seed``, as a pool of every slot under ``config.random_cities``."""
    city = draw_city(config, config.layout_seed, visuals=config.random_cities)
    pool = tuple(pool_parts(config, city)) if config.random_cities else ()
    parts = list(pool) if pool else city.parts
    geom_kinds = {p.slot: p.kind for p in parts if p.kind}
    return Scene(xml=_to_xml(config, parts, city.visuals, named=bool(pool)), geom_kinds=geom_kinds,
                 footprints=list(city.footprints), city=city, pool=pool)


def draw_city(config: SimConfig, layout_seed: int, visuals: bool = False) -> City:
    """The city of ``layout_seed``: buildings, cars, signs and poles as ever; with ``visuals`` also its lighting
    and surface colours (``draw_visuals``), else the fixed city's."""
    rng = np.random.default_rng(layout_seed)
    looks = draw_visuals(layout_seed) if visuals else Visuals()
    builder = _Builder(config)
    builder.ground_and_roads(looks)
    builder.buildings(rng)
    builder.cars(rng)
    builder.signs_and_poles(rng)
    return City(layout_seed, builder.parts, builder.footprints, looks)


def draw_visuals(layout_seed: int) -> Visuals:
    """Lighting and surface colours drawn around the fixed city's, which lies inside every range: the sun from any
    azimuth at 35-90 degrees elevation with diffuse 0.3-0.65 (fixed: 0.5), ambient 0.3-0.55 (0.45), headlight
    0.2-0.45 (0.35); the ground, sidewalk and asphalt colours each scaled by a brightness of 0.8-1.2 and a tint
    of +-10% (+-5% for the sidewalks) per channel. None comes near the person's magenta."""
    rng = np.random.default_rng([layout_seed, VISUALS_STREAM])
    azimuth = rng.uniform(-np.pi, np.pi)
    elevation = np.radians(rng.uniform(35.0, 90.0))
    sun_dir = (float(np.cos(elevation) * np.cos(azimuth)), float(np.cos(elevation) * np.sin(azimuth)),
               -float(np.sin(elevation)))
    base = Visuals()

    def tint(rgb: tuple[float, ...], spread: float) -> tuple[float, float, float]:
        factors = rng.uniform(1 - spread, 1 + spread, size=3) * rng.uniform(0.8, 1.2)
        return tuple(float(np.clip(c * f, 0.0, 1.0)) for c, f in zip(rgb, factors, strict=True))  # type: ignore

    return Visuals(sun_dir=sun_dir, sun_diffuse=float(rng.uniform(0.3, 0.65)),
                   ambient=float(rng.uniform(0.3, 0.55)), headlight=float(rng.uniform(0.2, 0.45)),
                   ground=tint(base.ground, 0.1), sidewalk=tint(base.sidewalk, 0.05), asphalt=tint(base.asphalt, 0.1))


def pool_parts(config: SimConfig, city: City) -> list[Part]:
    """Every slot ``config`` can fill, in MJCF order: ``city``'s part where it has one, else a parked one."""
    by_slot = {p.slot: p for p in city.parts}
    variable = {slot for slot, _, _ in _variable_slots(config)}
    fixed = [p for p in city.parts if p.slot not in variable]
    return fixed + [by_slot.get(slot) or Part(slot, kind, type_, PARKED_POS, PARKED_SIZE[type_], (0.0, 0.0, 0.0),
                                               shown=False)
                    for slot, kind, type_ in _variable_slots(config)]


def _variable_slots(config: SimConfig) -> list[tuple[str, str, str]]:
    """(slot, kind, type) of the parts whose number a city may leave short: cars, signs, poles."""
    slots = []
    for i in range(config.n_cars):
        slots += [(f"car_{i}_body", "car", "box"), (f"car_{i}_cabin", "car", "box")]
    for i in range(config.n_signs):
        slots += [(f"sign_{i}_post", "sign", "cylinder"), (f"sign_{i}_plate", "sign", "box")]
    for i in range(config.n_poles):
        slots += [(f"pole_{i}", "pole", "cylinder"), (f"pole_{i}_lamp", "", "sphere")]
    return slots


def _f(*values: float) -> str:
    return " ".join(f"{v:.4g}" for v in values)


def _geom_xml(part: Part, named: bool) -> str:
    """One MJCF geom; ``named``: painted surfaces are named too (the pool), else only obstacles are."""
    name = f'name="{part.slot}" ' if part.kind or named else ""
    pos = "" if part.type == "plane" else f'pos="{_f(*part.pos)}" '
    rgba = _f(*part.rgb, 1 if part.shown else 0)
    painted = "" if part.kind else ' contype="0" conaffinity="0"'
    return f'<geom {name}type="{part.type}" {pos}size="{_f(*part.size)}" rgba="{rgba}"{painted}/>'


class _Builder:
    def __init__(self, config: SimConfig) -> None:
        self.c = config
        self.parts: list[Part] = []
        self.footprints: list[Footprint] = []

    # -- helpers -----------------------------------------------------------------
    def _part(self, slot: str, kind: str, type_: str, pos: tuple[float, ...], size: tuple[float, ...],
              rgb: tuple[float, ...]) -> None:
        self.parts.append(Part(slot, kind, type_, tuple(float(v) for v in pos), tuple(float(v) for v in size),
                               tuple(float(v) for v in rgb)))

    def _obstacle_cylinder(self, name: str, kind: str, x: float, y: float, radius: float,
                           height: float, rgb: tuple[float, float, float]) -> None:
        self._part(name, kind, "cylinder", (x, y, height / 2), (radius, height / 2), rgb)

    # -- parts -------------------------------------------------------------------
    def ground_and_roads(self, looks: Visuals) -> None:
        c = self.c
        extent = c.block_extent_m
        self._part("ground", "ground", "plane", (0, 0, 0), (extent + 20, extent + 20, 1), looks.ground)
        half, side = c.road_half_width_m, c.sidewalk_width_m
        # Sidewalk slabs, then asphalt on top of them (a little higher), then markings.
        for k, (half_x, half_y) in enumerate(((extent, half + side), (half + side, extent))):
            self._part(f"sidewalk_{k}", "", "box", (0, 0, 0.01), (half_x, half_y, 0.01), looks.sidewalk)
        for k, (half_x, half_y) in enumerate(((extent, half), (half, extent))):
            self._part(f"road_{k}", "", "box", (0, 0, 0.015), (half_x, half_y, 0.015), looks.asphalt)
        dash_len, spacing = 1.5, 4.0
        along, dash = half + 1.5, 0
        while along < c.spawn_arm_length_m + 8:
            for sign in (1, -1):
                for pos, size in (((sign * along, 0, 0.032), (dash_len / 2, 0.08, 0.002)),
                                  ((0, sign * along, 0.032), (0.08, dash_len / 2, 0.002))):
                    self._part(f"marking_{dash}", "", "box", pos, size, (0.95, 0.95, 0.9))
                    dash += 1
            along += spacing

    def buildings(self, rng: np.random.Generator) -> None:
        c = self.c
        near, far = c.building_setback_m, c.block_extent_m
        n = c.buildings_per_block
        index = 0
        for sx in (1, -1):
            for sy in (1, -1):
                # Split the block into n x n lots with seeded split points.
                xs = _splits(rng, near, far, n)
                ys = _splits(rng, near, far, n)
                for i in range(n):
                    for j in range(n):
                        x0, x1 = xs[i], xs[i + 1]
                        y0, y1 = ys[j], ys[j + 1]
                        # Small seeded gaps between neighbours; the street fronts stay straight.
                        x0 += 0.0 if i == 0 else rng.uniform(0.3, 1.0)
                        y0 += 0.0 if j == 0 else rng.uniform(0.3, 1.0)
                        height = rng.uniform(c.building_min_height_m, c.building_max_height_m)
                        cx, cy = sx * (x0 + x1) / 2, sy * (y0 + y1) / 2
                        hx, hy = (x1 - x0) / 2, (y1 - y0) / 2
                        colour = BUILDING_COLOURS[int(rng.integers(len(BUILDING_COLOURS)))]
                        self._part(f"building_{index}", "building", "box", (cx, cy, height / 2),
                                   (hx, hy, height / 2), colour)
                        self.footprints.append(Footprint("building", cx, cy, hx, hy))
                        index += 1

    def cars(self, rng: np.random.Generator) -> None:
        c = self.c
        lateral = c.road_half_width_m - 0.3 - c.car_width_m / 2
        lo, hi = c.building_setback_m + 1.0, c.block_extent_m - c.car_length_m
        placed: list[Footprint] = []
        attempts = 0
        while len(placed) < c.n_cars and attempts < 1000:
            attempts += 1
            along_x = bool(rng.integers(2))  # arm along the x road or the y road
            direction = 1 if rng.integers(2) else -1
            curb = 1 if rng.integers(2) else -1
            along = direction * rng.uniform(lo, hi)
            if along_x:
                fp = Footprint("car", along, curb * lateral, c.car_length_m / 2, c.car_width_m / 2)
            else:
                fp = Footprint("car", curb * lateral, along, c.car_width_m / 2, c.car_length_m / 2)
            if any(_overlap(fp, other, gap=1.0) for other in placed):
                continue
            placed.append(fp)
        for index, fp in enumerate(placed):
            colour = CAR_COLOURS[int(rng.integers(len(CAR_COLOURS)))]
            body_h = 0.6 * c.car_height_m
            self._part(f"car_{index}_body", "car", "box", (fp.cx, fp.cy, body_h / 2 + 0.15),
                       (fp.hx, fp.hy, body_h / 2), colour)
            cab_h = c.car_height_m - body_h - 0.15
            self._part(f"car_{index}_cabin", "car", "box", (fp.cx, fp.cy, 0.15 + body_h + cab_h / 2),
                       (fp.hx * (0.8 if fp.hx > fp.hy else 0.95),
                        fp.hy * (0.8 if fp.hy > fp.hx else 0.95), cab_h / 2),
                       (0.3, 0.35, 0.4))
            self.footprints.append(fp)

    def signs_and_poles(self, rng: np.random.Generator) -> None:
        c = self.c
        lateral = c.road_half_width_m + 0.5
        lo, hi = c.building_setback_m - c.sidewalk_width_m, c.spawn_arm_length_m + 6
        spots: list[tuple[float, float, bool]] = []
        attempts = 0
        while len(spots) < c.n_signs + c.n_poles and attempts < 1000:
            attempts += 1
            along_x = bool(rng.integers(2))
            along = (1 if rng.integers(2) else -1) * rng.uniform(lo, hi)
            side = (1 if rng.integers(2) else -1) * lateral
            x, y = (along, side) if along_x else (side, along)
            if any(np.hypot(x - sx, y - sy) < 3.0 for sx, sy, _ in spots):
                continue
            spots.append((x, y, along_x))
        for index, (x, y, along_x) in enumerate(spots[: c.n_signs]):
            post_h = c.uav1_altitude_m + 0.4
            self._obstacle_cylinder(f"sign_{index}_post", "sign", x, y, 0.04, post_h,
                                    (0.6, 0.6, 0.62))
            plate = (0.03, 0.35, 0.35) if along_x else (0.35, 0.03, 0.35)
            self._part(f"sign_{index}_plate", "sign", "box", (x, y, c.uav1_altitude_m + 0.05),
                       plate, (0.85, 0.1, 0.1))
            self.footprints.append(Footprint("sign", x, y, plate[0], plate[1]))
        for index, (x, y, _) in enumerate(spots[c.n_signs:]):
            self._obstacle_cylinder(f"pole_{index}", "pole", x, y, 0.1, 5.0, (0.25, 0.25, 0.28))
            self._part(f"pole_{index}_lamp", "", "sphere", (x, y, 5.0), (0.25,), (1, 0.95, 0.7))
            self.footprints.append(Footprint("pole", x, y, 0.1, 0.1))


def _to_xml(c: SimConfig, parts: list[Part], looks: Visuals, named: bool) -> str:
    offwidth = max(c.front_width, c.top_width, c.render_width)
    offheight = max(c.front_height, c.top_height, c.render_height)
    r, h = c.person_radius_m, c.person_height_m
    hull = (0.3, 0.3, 0.06)
    # Inertia of the hull as a solid box of the configured mass.
    m = c.uav1_mass_kg
    inertia = (m / 12 * (4 * hull[1] ** 2 + 4 * hull[2] ** 2),
               m / 12 * (4 * hull[0] ** 2 + 4 * hull[2] ** 2),
               m / 12 * (4 * hull[0] ** 2 + 4 * hull[1] ** 2))
    rotors = "\n".join(
        f'      <geom type="cylinder" pos="{_f(sx * 0.22, sy * 0.22, 0.07)}" size="0.09 0.01" '
        f'rgba="0.1 0.1 0.1 1" contype="0" conaffinity="0" mass="0"/>'
        for sx in (1, -1) for sy in (1, -1)
    )
    static = "\n    ".join(_geom_xml(p, named) for p in parts)
    # Observers before the person and the seekers after it, in team order: one of each is the MJCF as it was.
    observers = "".join(f"""    <body name="{name}" pos="{_f(x, y)} {c.uav2_altitude_m:.4g}">
      <geom type="box" size="0.35 0.35 0.06" pos="0 0 0.3" rgba="0.2 0.2 0.25 1"
            contype="0" conaffinity="0"/>
      <camera name="{down_camera(name)}" pos="0 0 0" xyaxes="1 0 0 0 1 0"
              fovy="{c.view_fovy_deg(half):.6g}"/>
    </body>
""" for name, (x, y, half) in zip(c.observer_names, c.observer_views(), strict=True))
    seekers = "".join(f"""    <body name="{name}" pos="0 0 {c.uav1_altitude_m:.4g}">
      <freejoint name="{name}_free"/>
      <inertial pos="0 0 0" mass="{m:.6g}" diaginertia="{_f(*inertia)}"/>
      <geom name="{hull_geom(name)}" type="box" size="{_f(*hull)}" rgba="{_f(*colour, 1)}" mass="0"/>
{rotors}
      <camera name="{front_camera(name)}" pos="{hull[0] + 0.01:.4g} 0 0" xyaxes="0 -1 0 0 0 1"
              fovy="{c.front_fovy_deg:.6g}"/>
    </body>
""" for name, colour in zip(c.seeker_names, SEEKER_COLOURS, strict=False))
    # Down the open south road, above the roofs: nothing stands between it and UAV 1.
    chase = (0.0, -(c.spawn_arm_length_m + 12), c.building_max_height_m + 4)
    return f"""<mujoco model="urban_intersection">
  <compiler angle="degree"/>
  <option timestep="{c.physics_timestep_s:.10g}" gravity="0 0 -9.81" integrator="Euler"/>
  <visual>
    <global offwidth="{offwidth}" offheight="{offheight}"/>
    <quality shadowsize="0" offsamples="0"/>
    <map znear="0.002" zfar="4"/>
    <headlight ambient="{_f(*[looks.ambient] * 3)}" diffuse="{_f(*[looks.headlight] * 3)}" specular="0 0 0"/>
  </visual>
  <statistic extent="60" center="0 0 2"/>
  <default>
    <geom solref="0.04 1"/>
  </default>
  <worldbody>
    <light name="{SUN_LIGHT}" directional="true" castshadow="false" pos="0 0 50" dir="{_f(*looks.sun_dir)}"
           diffuse="{_f(*[looks.sun_diffuse] * 3)}" specular="0 0 0"/>
    {static}
    <camera name="{CHASE_CAMERA}" mode="targetbody" target="{c.seeker_names[0]}" pos="{_f(*chase)}"
            fovy="50"/>
{observers}    <body name="{PERSON_BODY}" mocap="true" pos="0 0 0">
      <geom name="person_body" type="capsule" fromto="0 0 {r:.4g} 0 0 {max(h - r, r + 0.01):.4g}"
            size="{r:.4g}" rgba="{_f(*c.person_rgb, 1)}" material="glow"/>
    </body>
{seekers}  </worldbody>
  <asset>
    <texture type="skybox" builtin="gradient" rgb1="0.55 0.7 0.9" rgb2="0.9 0.93 0.97"
             width="32" height="32"/>
    <material name="glow" emission="0.8" specular="0" reflectance="0"/>
  </asset>
</mujoco>
"""


def _splits(rng: np.random.Generator, near: float, far: float, n: int) -> list[float]:
    """n lots between near and far, each at least 40% of the even split."""
    weights = rng.uniform(0.4, 1.0, size=n)
    edges = np.concatenate([[0.0], np.cumsum(weights) / weights.sum()])
    return [near + (far - near) * float(e) for e in edges]


def _overlap(a: Footprint, b: Footprint, gap: float) -> bool:
    return (abs(a.cx - b.cx) < a.hx + b.hx + gap) and (abs(a.cy - b.cy) < a.hy + b.hy + gap)
