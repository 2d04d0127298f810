"""The one configuration dataclass of the urban search simulator.

Every field has a docstring literal right below it: the CLI turns these into
``--help`` text, so they are written as help lines with units. ``__post_init__``
fills the preset-dependent image sizes and rejects bad values with a
``ValueError`` that names the field and the value.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Literal

# Image sizes (height, width) per preset. "paper": the paper's 3x100x200 front
# stack and 3x200x200 top view. "default": small sizes for CPU training; the
# render cost is per call, not per pixel, so these mostly help the learner. The
# top view is 96x96 so that the person stays ~3 px wide (see scene geometry).
PRESET_IMAGE_SIZES: dict[str, dict[str, int]] = {
    "default": {"front_height": 48, "front_width": 96, "top_height": 96, "top_width": 96},
    "paper": {"front_height": 100, "front_width": 200, "top_height": 200, "top_width": 200},
}
PRESETS = tuple(PRESET_IMAGE_SIZES)
REWARDS = ("shaped", "paper", "potential")
PROGRESS_DISTANCES = ("mean", "closest")
REWARD_SPLITS = ("team", "own")
OBSERVATIONS = ("camera", "ground_truth")
RENDER_MODES = (None, "rgb_array")
MAX_IMAGE_SIDE = 1024
MAX_SEEKERS = 8
"""Most seekers of a team (``SimConfig.seekers``)."""
MAX_OBSERVERS = 9
"""Most observers of a team (``SimConfig.observers``): their tiles are at most a 3 x 3 grid."""
TASK_FIELDS_ADDED_LATER: dict[str, object] = {"seekers_see_seekers": False, "progress_distance": "closest",
                                               "reward_split": "team"}
"""Task fields added after runs had saved their task (commit ef0bf78), each with the value that gives such a run the
task it trained on (``saved_task``); K = 1 is the same task either way. A field added from now on goes here too,
with the value that reproduces the runs saved before it."""
EVALUATION_CITIES = range(0, 1000)
"""Layout seeds kept for evaluation: no episode under ``random_cities`` is in one of these cities."""


def saved_task(values: dict[str, object]) -> dict[str, object]:
    """A task table (``[sim]``) read back from a run's file (its config.toml, its roles/sim.toml). A run writes every
    field, so a table that lacks only fields of ``TASK_FIELDS_ADDED_LATER`` was written before they existed: they get
    the values that run trained with, and its checkpoints load and resume on its own task. A table that leaves out
    other fields too (one a user wrote) keeps the defaults."""
    missing = {f.name for f in fields(SimConfig)} - set(values)
    if missing and missing <= set(TASK_FIELDS_ADDED_LATER):
        return {**{name: TASK_FIELDS_ADDED_LATER[name] for name in missing}, **values}
    return dict(values)


def drawn_city(reset_seed: int) -> int:
    """The city (layout seed) of an episode reset with ``reset_seed`` under ``random_cities``: deterministic, so a
    distributed run and the serial one see the same cities, and never an evaluation city."""
    if int(reset_seed) < 0:
        raise ValueError(f"reset seed {reset_seed} is negative: no city is drawn for it")
    return EVALUATION_CITIES.stop + int(reset_seed)


@dataclass(frozen=True)
class SimConfig:
    """Urban search task: seekers (today one, UAV 1) low over an intersection, observers (today one, UAV 2)
    hovering above it."""

    seed: int = 0
    """Seed of the episode generator used until reset(seed=...) is called (integer)."""
    preset: Literal["default", "paper"] = "default"
    """Image size preset: 'default' (front 48x96, top 96x96, for CPU) or 'paper' (100x200, 200x200)."""
    front_height: int | None = None
    """Seekers' (UAV 1's) front camera image height in pixels (None: from the preset)."""
    front_width: int | None = None
    """Seekers' (UAV 1's) front camera image width in pixels (None: from the preset)."""
    top_height: int | None = None
    """Observers' (UAV 2's) down-facing camera image height in pixels (None: from the preset)."""
    top_width: int | None = None
    """Observers' (UAV 2's) down-facing camera image width in pixels (None: from the preset)."""
    render_height: int = 240
    """Height in pixels of the third-person view returned by render()."""
    render_width: int = 320
    """Width in pixels of the third-person view returned by render()."""
    observation: Literal["camera", "ground_truth"] = "camera"
    """'camera' (images + the seekers' states) or 'ground_truth' (vectors only, no rendering at all)."""
    reward: Literal["shaped", "paper", "potential"] = "shaped"
    """'shaped' (k x decrease in distance, not farmable), 'paper' (+1 per closer step, as published) or
    'potential' (gamma*Phi(s')-Phi(s), Phi=-k*distance, 0 at terminal states: policy-invariant)."""
    render_mode: str | None = None
    """None or 'rgb_array' (render() returns the third-person view as HxWx3 uint8)."""
    max_episode_steps: int = 300
    """Time limit in decisions (truncation); 300 decisions = 30 s of game time at 10 Hz."""
    message_loss: float = 0.0
    """The link between the agents: each message an agent would hear is lost with this probability, independently
    per listener, sender and step (0..1; 0: every message arrives). The listeners apply it (``agents.link``), the
    serial trainer too; a lost message is zeros, and the transition is still stored."""
    message_outage: int = 0
    """The link between the agents: every message is lost for this many consecutive steps of each episode, from a
    start step drawn per episode in 1 .. min(10, max_episode_steps - message_outage) (>= 0; 0: no outage)."""
    physics_timestep_s: float = 1.0 / 60.0
    """Physics step in seconds (the paper's engine runs at 60 Hz)."""
    physics_steps_per_decision: int = 6
    """Physics steps per decision (6 at 60 Hz = decisions at 10 Hz game time)."""
    max_speed_mps: float = 3.0
    """Seekers' (UAV 1's) forward/backward speed bound in m/s (action +-1 maps to +-this)."""
    max_yaw_rate_rad_s: float = math.pi / 2
    """Seekers' (UAV 1's) yaw rate bound in rad/s (action +-1 maps to +-this; default 90 deg/s)."""
    uav1_altitude_m: float = 2.0
    """Altitude in metres that each seeker's (UAV 1's) controller holds (below the 2.4 m vehicle roofs)."""
    uav1_mass_kg: float = 1.0
    """Mass of each seeker (UAV 1) in kg (the controller scales its forces by it)."""
    front_fovy_deg: float = 60.0
    """Vertical field of view of each seeker's (UAV 1's) front camera in degrees."""
    uav2_altitude_m: float = 20.0
    """Altitude in metres of the observers (UAV 2, hovering above the centre of the intersection)."""
    top_view_half_extent_m: float = 13.0
    """Half-width in metres of the ground square that UAV 2's camera sees (sets its fov); several observers share
    this square out between them (``observer_views``)."""
    # -- the team: its size and shape (agent names, views and spaces follow from these two) --------------------
    seekers: int = 1
    """Seekers K: low UAVs with a front camera and a state vector, actuated (forward speed, yaw rate), named uav1 ..
    uavK. Success when any seeker reaches the person; failure when any touches an obstacle or another seeker."""
    observers: int = 1
    """Observers M: UAVs hovering at uav2_altitude_m with a down camera, message only (an empty action), named
    uav(K+1) .. uav(K+M). With M > 1 each sees its own tile of the top view's square (0: seekers alone)."""
    seekers_see_seekers: bool = True
    """With K > 1, each seeker's state vector ends with where the other seekers are: their x, y relative to it
    (metres, world frame, newest step; 2 (K - 1) numbers after its stacked states), as a team sharing positions
    has them; its camera sees another seeker only ahead. One seeker: nothing is added."""
    progress_distance: Literal["mean", "closest"] = "mean"
    """Whose approach the step reward pays: 'mean', the seekers' mean distance to the person, so each seeker is paid
    for its own approach and none is left to idle or wander; 'closest', the closest seeker's (the team distance that
    success and failure are judged on). One seeker: the same."""
    reward_split: Literal["team", "own"] = "team"
    """Who earns what: 'team', every agent the team reward; 'own', each seeker its own, as MADDPG pays agent i its
    r_i: the approach of its own distance to the person, the failure reward of a collision only when it touched
    something itself (another seeker's crash ends its episode all the same), the team's success and its other
    failures; each observer the team reward. One seeker: the same as 'team'. Needs a critic with one value per
    agent (``--train-critic-per-agent-rewards``)."""
    success_radius_m: float = 3.0
    """Success when a seeker (UAV 1) is within this horizontal distance of the person, metres."""
    failure_radius_m: float = 30.0
    """Failure when the closest seeker (UAV 1) is farther than this horizontal distance from the person, metres."""
    success_reward: float = 100.0
    """Reward on success (paper: +100)."""
    failure_reward: float = -100.0
    """Reward on failure: too far or collision (paper: -100)."""
    time_penalty: float = 0.05
    """Subtracted from the reward on every decision step (paper: 0.05)."""
    closer_reward: float = 1.0
    """reward='paper' only: reward for a step that shortens the distance progress_distance names (one seeker: UAV
    1's to the person) (paper: +1)."""
    shaped_reward_per_m: float = 3.0
    """reward='shaped' only: reward per metre of decrease in distance (3/m: ~+1 per step at full speed)."""
    shaping_discount: float = 0.95
    """reward='potential' only: the gamma of gamma*Phi(s')-Phi(s); set it to the learner's discount."""
    min_start_distance_m: float = 5.0
    """Smallest start distance in metres between each seeker (UAV 1) and the person (above the success radius)."""
    spawn_arm_length_m: float = 12.0
    """Start positions lie on the roads within this distance of the centre, metres."""
    spawn_clearance_m: float = 1.0
    """Smallest start distance in metres from each seeker (UAV 1) to any obstacle footprint (seekers start twice
    this apart)."""
    layout_seed: int = 0
    """Seed of the city layout (building sizes, car, sign and pole placement); fixed per env. Cities 0-999 are
    the evaluation cities: random_cities never draws them."""
    random_cities: bool = False
    """Draw each episode's city at random: layout seed 1000 + the episode's reset seed (never an evaluation city
    0-999), with its lighting and its ground, sidewalk and asphalt colours; the scene is repainted in place.
    False: every episode in city layout_seed, in the fixed city's light."""
    road_width_m: float = 10.0
    """Width of each of the two crossing roads, metres."""
    sidewalk_width_m: float = 2.0
    """Width of the sidewalks between road edge and buildings, metres."""
    block_extent_m: float = 40.0
    """Distance from the centre to the outer edge of the city blocks, metres."""
    buildings_per_block: int = 2
    """Buildings per corner block along each road (seeded sizes)."""
    building_min_height_m: float = 6.0
    """Lowest building height, metres."""
    building_max_height_m: float = 14.0
    """Highest building height, metres (keep below UAV 2's altitude)."""
    n_cars: int = 6
    """Parked vehicles along the curbs of the four road arms."""
    car_length_m: float = 4.5
    """Parked vehicle length, metres."""
    car_width_m: float = 1.9
    """Parked vehicle width, metres."""
    car_height_m: float = 2.4
    """Parked vehicle height, metres (vans: taller than UAV 1's altitude, so they are obstacles)."""
    n_signs: int = 4
    """Traffic signs (post + plate at UAV 1's altitude) on the sidewalks."""
    n_poles: int = 4
    """Street lamp poles on the sidewalks."""
    person_radius_m: float = 0.35
    """Radius of the person's body capsule, metres (0.7 m wide seen from above)."""
    person_height_m: float = 1.8
    """Height of the person, metres."""
    person_rgb: tuple[float, float, float] = (1.0, 0.0, 1.0)
    """Colour of the person, RGB in [0, 1] (magenta: unique in the scene, easy to see from above)."""

    def __post_init__(self) -> None:
        if self.preset not in PRESET_IMAGE_SIZES:
            _bad("preset", self.preset, f"one of {PRESETS}")
        for name, size in PRESET_IMAGE_SIZES[self.preset].items():
            if getattr(self, name) is None:
                object.__setattr__(self, name, size)
        for name in ("front_height", "front_width", "top_height", "top_width",
                     "render_height", "render_width"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or not (
                8 <= value <= MAX_IMAGE_SIDE
            ):
                _bad(name, value, f"an integer in [8, {MAX_IMAGE_SIDE}]")
        if self.observation not in OBSERVATIONS:
            _bad("observation", self.observation, f"one of {OBSERVATIONS}")
        if self.reward not in REWARDS:
            _bad("reward", self.reward, f"one of {REWARDS}")
        if self.render_mode not in RENDER_MODES:
            _bad("render_mode", self.render_mode, f"one of {RENDER_MODES}")
        if self.progress_distance not in PROGRESS_DISTANCES:
            _bad("progress_distance", self.progress_distance, f"one of {PROGRESS_DISTANCES}")
        if self.reward_split not in REWARD_SPLITS:
            _bad("reward_split", self.reward_split, f"one of {REWARD_SPLITS}")
        for name in ("random_cities", "seekers_see_seekers"):
            if not isinstance(getattr(self, name), bool):
                _bad(name, getattr(self, name), "true or false")
        for name in ("seed", "layout_seed"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 0:
                _bad(name, value, "a non-negative integer")
        for name in ("max_episode_steps", "physics_steps_per_decision", "buildings_per_block"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                _bad(name, value, "a positive integer")
        for name in ("n_cars", "n_signs", "n_poles"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or not 0 <= value <= 64:
                _bad(name, value, "an integer in [0, 64]")
        for name, most in (("seekers", MAX_SEEKERS), ("observers", MAX_OBSERVERS)):
            value, least = getattr(self, name), 1 if name == "seekers" else 0
            if not isinstance(value, int) or isinstance(value, bool) or not least <= value <= most:
                _bad(name, value, f"an integer in [{least}, {most}]")
        positive = [f.name for f in fields(self) if f.name.endswith(("_m", "_s", "_mps", "_kg"))]
        positive += ["shaped_reward_per_m", "success_reward", "front_fovy_deg"]
        for name in positive:
            value = getattr(self, name)
            if not isinstance(value, int | float) or not math.isfinite(value) or value <= 0:
                _bad(name, value, "a finite positive number")
        for name in ("failure_reward", "time_penalty", "closer_reward"):
            if not math.isfinite(getattr(self, name)):
                _bad(name, getattr(self, name), "a finite number")
        if not isinstance(self.message_loss, int | float) or not 0.0 <= self.message_loss <= 1.0:
            _bad("message_loss", self.message_loss, "a probability in [0, 1]")
        if not isinstance(self.message_outage, int) or isinstance(self.message_outage, bool) or self.message_outage < 0:
            _bad("message_outage", self.message_outage, "a non-negative integer (steps)")
        if not 0.0 < self.shaping_discount <= 1.0:
            _bad("shaping_discount", self.shaping_discount, "in (0, 1]")
        if self.failure_reward > 0:
            _bad("failure_reward", self.failure_reward, "<= 0")
        if self.time_penalty < 0:
            _bad("time_penalty", self.time_penalty, ">= 0 (it is subtracted)")
        if not 1.0 <= self.front_fovy_deg <= 170.0:
            _bad("front_fovy_deg", self.front_fovy_deg, "in [1, 170]")
        if self.physics_timestep_s > 0.05:
            _bad("physics_timestep_s", self.physics_timestep_s, "<= 0.05 s for a stable PID")
        # Flags and TOML give a list; keep the frozen config hashable.
        try:
            object.__setattr__(self, "person_rgb", tuple(float(c) for c in self.person_rgb))
        except (TypeError, ValueError):
            _bad("person_rgb", self.person_rgb, "three numbers in [0, 1]")
        if len(self.person_rgb) != 3 or not all(0.0 <= c <= 1.0 for c in self.person_rgb):
            _bad("person_rgb", self.person_rgb, "three numbers in [0, 1]")
        # Geometry that the episode logic relies on.
        if self.success_radius_m >= self.min_start_distance_m:
            _bad("min_start_distance_m", self.min_start_distance_m,
                 f"> success_radius_m={self.success_radius_m}")
        if self.building_min_height_m > self.building_max_height_m:
            _bad("building_min_height_m", self.building_min_height_m,
                 f"<= building_max_height_m={self.building_max_height_m}")
        if self.building_max_height_m >= self.uav2_altitude_m:
            _bad("building_max_height_m", self.building_max_height_m,
                 f"< uav2_altitude_m={self.uav2_altitude_m}")
        if self.spawn_clearance_m * 2 >= self.road_width_m:
            _bad("spawn_clearance_m", self.spawn_clearance_m,
                 f"< road_width_m / 2 = {self.road_width_m / 2}")
        if self.spawn_arm_length_m + self.sidewalk_width_m >= self.block_extent_m:
            _bad("spawn_arm_length_m", self.spawn_arm_length_m,
                 f"< block_extent_m - sidewalk_width_m = {self.block_extent_m - self.sidewalk_width_m}")
        if self.max_start_distance_m() >= self.failure_radius_m:
            _bad("failure_radius_m", self.failure_radius_m,
                 f"> the largest start distance {self.max_start_distance_m():.1f} m")
        if self.uav1_altitude_m >= self.building_min_height_m:
            _bad("uav1_altitude_m", self.uav1_altitude_m,
                 f"< building_min_height_m={self.building_min_height_m}")

    # Derived quantities, kept here so that scene, env and tests agree.
    @property
    def decision_dt_s(self) -> float:
        """Game time between decisions, seconds."""
        return self.physics_timestep_s * self.physics_steps_per_decision

    @property
    def road_half_width_m(self) -> float:
        return self.road_width_m / 2

    @property
    def building_setback_m(self) -> float:
        """Distance from a road's centre line to the building fronts."""
        return self.road_half_width_m + self.sidewalk_width_m

    @property
    def top_fovy_deg(self) -> float:
        """UAV 2's vertical field of view that shows the configured ground square."""
        return self.view_fovy_deg(self.top_view_half_extent_m)

    # The team: names and the observers' views, kept here so that scene, env and the supervisor agree.
    @property
    def agent_names(self) -> tuple[str, ...]:
        """Every agent, seekers first: uav1 .. uavK, then the observers uav(K+1) .. uav(K+M)."""
        return tuple(f"uav{i + 1}" for i in range(self.seekers + self.observers))

    @property
    def seeker_names(self) -> tuple[str, ...]:
        return self.agent_names[: self.seekers]

    @property
    def observer_names(self) -> tuple[str, ...]:
        return self.agent_names[self.seekers:]

    def observer_views(self) -> tuple[tuple[float, float, float], ...]:
        """(centre x, centre y, half-width) in metres of the ground square each observer's camera sees.

        One observer sees the whole square of half-width ``top_view_half_extent_m`` around the centre, as UAV 2
        always did. M observers split that square into a grid of ceil(sqrt(M)) columns and ceil(M / columns) rows,
        filled row by row from the south-west (west to east, south to north; the last row's tiles share its width
        when it is short); each observer hovers over its tile's centre and sees the smallest square that holds its
        tile (4 observers: one quadrant each; 2: the west and east halves, which overlap over the middle)."""
        h, m = self.top_view_half_extent_m, self.observers
        columns = math.ceil(math.sqrt(m)) if m else 0
        rows = math.ceil(m / columns) if m else 0
        views = []
        for k in range(m):
            row, column = divmod(k, columns) if columns else (0, 0)
            in_row = columns if row < rows - 1 else m - columns * (rows - 1)
            width, height = 2 * h / in_row, 2 * h / rows
            views.append((-h + width * (column + 0.5), -h + height * (row + 0.5), max(width, height) / 2))
        return tuple(views)

    def view_fovy_deg(self, half_width_m: float) -> float:
        """The vertical field of view of a down camera at ``uav2_altitude_m`` that sees a square of this
        half-width."""
        return math.degrees(2 * math.atan(half_width_m / self.uav2_altitude_m))

    def max_start_distance_m(self) -> float:
        """Upper bound on the distance between two start points on the road cross."""
        arm, half = self.spawn_arm_length_m, self.road_half_width_m
        # Two arm tips: either opposite (2*arm + lateral) or adjacent.
        return math.hypot(2 * arm, 2 * half)


def _bad(name: str, value: object, expected: str) -> None:
    raise ValueError(f"SimConfig.{name}={value!r} is invalid: expected {expected}")
