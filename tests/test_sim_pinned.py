"""The two-agent task (one seeker, one observer: ``SimConfig()``) is pinned bit for bit.

The digests below were recorded from the env as it was before teams of any size (main at 6efaabd): fixed reset
seeds and fixed actions (random, the greedy oracle, flying backwards into a building or out of range, a time
limit, random cities), every observation, reward, termination, truncation, info and ``state()`` of every step
hashed. The part before the colon hashes everything but the images, the part after it the images alone (so a
renderer that draws a pixel differently on another machine is told apart from a change of the task). The
scene's MJCF is pinned too.
"""

import hashlib
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from simulator.config import SimConfig  # noqa: E402
from simulator.env import UrbanSearchEnv  # noqa: E402
from simulator.oracle import greedy_action  # noqa: E402
from simulator.scene import build_scene  # noqa: E402

RECORDED = {
    "camera_random": ["9457c5e8c1e985e7:92272412", "01a1739213cfe137:d2a35ecb", "7f607517c34298db:b02c8ac6"],
    "camera_greedy": ["bc1d526db99377b5:f7eb199d"],
    "ground_truth_random": ["a6091b515c23b14c:e3b0c442", "fe58b81445e12279:e3b0c442", "069828b8ff5b292f:e3b0c442",
                            "c44b7ede312abf9a:e3b0c442"],
    "ground_truth_greedy": ["3c5fee563797fb65:e3b0c442", "ecf0cb97833e927b:e3b0c442", "7f244ac3f5ee4f6d:e3b0c442"],
    "ground_truth_backward": ["466817dd4f096763:e3b0c442", "1428272a75aa600c:e3b0c442",
                              "3d2eca7b9801089d:e3b0c442"],
    "camera_backward": ["c85bed509f0be75d:00196067", "1cab9ed912647f08:d271a566"],
    "time_limit": ["c67c7629b1ed6c92:e3b0c442"],
    "random_cities": ["157ccec7c225e22c:50fbc92d", "556e629d354c1bbb:d8281290"],
}
RECORDED_XML = {"fixed": "73c5bc18b7d1413b", "random_cities": "1545a741ee9090aa"}

# name -> (SimConfig fields, reset seeds, at most this many steps, policy)
CASES = {
    "camera_random": ({}, (0, 1, 2), 25, "random"),
    "camera_greedy": ({}, (3,), 60, "greedy"),  # a success
    "ground_truth_random": ({"observation": "ground_truth"}, (0, 1, 2, 3), 120, "random"),
    "ground_truth_greedy": ({"observation": "ground_truth", "reward": "potential"}, (4, 5, 6), 300, "greedy"),
    # too far, a car, a sign
    "ground_truth_backward": ({"observation": "ground_truth", "reward": "paper"}, (0, 21, 31), 300, "backward"),
    "camera_backward": ({}, (38, 11), 300, "backward"),  # a car, a building
    "time_limit": ({"observation": "ground_truth", "max_episode_steps": 40}, (9,), 300, "random"),
    "random_cities": ({"random_cities": True}, (7, 8), 20, "random"),
}


class _Digest:
    """Two hashes of a trace: everything but the images, and the images."""

    def __init__(self) -> None:
        self.rest, self.images = hashlib.sha256(), hashlib.sha256()

    def feed(self, value: object, into: "hashlib._Hash | None" = None) -> None:
        h = into or self.rest
        if isinstance(value, dict):
            for k in sorted(value):
                self.rest.update(repr(k).encode())
                self.feed(value[k], self.images if k == "image" else h)
        elif isinstance(value, np.ndarray):
            h.update(f"{value.dtype}{value.shape}".encode())
            h.update(np.ascontiguousarray(value).tobytes())
        else:
            h.update(repr(value).encode())

    def text(self) -> str:
        return self.rest.hexdigest()[:16] + ":" + self.images.hexdigest()[:8]


def _action(policy: str, env: UrbanSearchEnv, rng: np.random.Generator) -> np.ndarray:
    if policy == "greedy":
        return greedy_action(env.world.uav_state().vector(), env.world.person_xy)
    if policy == "backward":
        return np.array([-1.0, 0.05], np.float32)
    return rng.uniform(-1, 1, 2).astype(np.float32)


def trace(config: SimConfig, seeds: tuple[int, ...], steps: int, policy: str) -> list[str]:
    """One digest per episode: reset on each seed, then at most ``steps`` steps of ``policy``."""
    digests = []
    env = UrbanSearchEnv(config)
    try:
        for seed in seeds:
            d = _Digest()
            rng = np.random.default_rng(seed)
            obs, infos = env.reset(seed=seed)
            for value in (obs, infos, env.state()):
                d.feed(value)
            for _ in range(steps):
                if not env.agents:
                    break
                step = env.step({"uav1": _action(policy, env, rng), "uav2": np.zeros(0, np.float32)})
                for value in (*step, env.state()):
                    d.feed(value)
            digests.append(d.text())
    finally:
        env.close()
    return digests


@pytest.mark.parametrize("case", sorted(CASES))
def test_one_seeker_one_observer_is_the_recorded_task(case):
    fields, seeds, steps, policy = CASES[case]
    config = SimConfig(**fields)
    assert (config.seekers, config.observers) == (1, 1)
    assert trace(config, seeds, steps, policy) == RECORDED[case]


def test_the_scene_is_the_recorded_one():
    for name, config in (("fixed", SimConfig()), ("random_cities", SimConfig(random_cities=True))):
        assert hashlib.sha256(build_scene(config).xml.encode()).hexdigest()[:16] == RECORDED_XML[name], name
