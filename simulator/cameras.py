"""Offscreen cameras of the world (MuJoCo's Renderer over EGL).

One `mujoco.Renderer` per image size, created on first use and reused:
creating one costs a GL context, rendering costs ~5-10 ms per call here.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported anywhere

import cv2  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from simulator.scene import CHASE_CAMERA, down_camera, front_camera  # noqa: E402
from simulator.world import World  # noqa: E402


class Cameras:
    def __init__(self, world: World) -> None:
        self.world = world
        self._renderers: dict[tuple[int, int], mujoco.Renderer] = {}

    def _render(self, camera: str, height: int, width: int) -> np.ndarray:
        renderer = self._renderers.get((height, width))
        if renderer is None:
            renderer = mujoco.Renderer(self.world.model, height=height, width=width)
            self._renderers[(height, width)] = renderer
        renderer.update_scene(self.world.data, camera=camera)
        return renderer.render()  # a fresh (H, W, 3) uint8 array

    def front_gray(self, seeker: int = 0) -> np.ndarray:
        """Seeker ``seeker``'s front camera as (H, W) uint8 grayscale (0: UAV 1)."""
        c = self.world.config
        rgb = self._render(front_camera(c.seeker_names[seeker]), c.front_height, c.front_width)
        return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)

    def top_rgb(self, observer: int = 0) -> np.ndarray:
        """Observer ``observer``'s down-facing camera as (H, W, 3) uint8 RGB; image up is world +y (0: UAV 2 of the
        two-agent task)."""
        c = self.world.config
        return self._render(down_camera(c.observer_names[observer]), c.top_height, c.top_width)

    def third_person(self) -> np.ndarray:
        """A fixed camera that keeps UAV 1 (the first seeker) in view, (H, W, 3) uint8 RGB."""
        c = self.world.config
        return self._render(CHASE_CAMERA, c.render_height, c.render_width)

    def close(self) -> None:
        for renderer in self._renderers.values():
            renderer.close()
        self._renderers.clear()
