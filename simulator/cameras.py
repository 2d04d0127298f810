"""Offscreen cameras of the world (MuJoCo's OpenGL rendering over EGL).

Every camera and image size renders through one GL context, one MuJoCo render context and one scene
(``OneContextRenderer``), created on first use and reused: rendering costs ~5-10 ms per call here.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported anywhere

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from simulator.scene import CHASE_CAMERA, down_camera, front_camera  # noqa: E402
from simulator.world import World  # noqa: E402

GRAY_WEIGHTS = np.array([9798, 19235, 3735], np.uint32)
"""R, G, B weights of the grey level in 1/2^15 (0.299, 0.587, 0.114): OpenCV's ``COLOR_RGB2GRAY`` for uint8, bit
for bit on all 2^24 colours, without importing OpenCV (~17 MB of every simulator's memory)."""


def rgb_to_gray(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 RGB -> (H, W) uint8 grey, rounded to nearest as OpenCV does."""
    return ((rgb.astype(np.uint32) @ GRAY_WEIGHTS + (1 << 14)) >> 15).astype(np.uint8)


class OneContextRenderer:
    """RGB images of any size up to the model's offscreen buffer, from any of its cameras, through one GL context,
    one ``mujoco.MjrContext`` and one scene. ``mujoco.Renderer`` holds all three for its one image size, ~22 MB
    of memory each here (llvmpipe), so one per camera size made the simulator ~22 MB larger per size. The pixels
    are ``mujoco.Renderer``'s: the same calls, the image drawn into the buffer's corner of its own size and read
    back from there. Its scene holds room for ``max_geom`` geoms (None: 4x the model's geoms and sites;
    ``mujoco.Renderer``: 10,000, 9.3 MB), and twice as much again whenever a scene fills it, so no geom is ever left
    out."""

    def __init__(self, model: mujoco.MjModel, max_geom: int | None = None) -> None:
        self.model = model
        self._context: mujoco.MjrContext | None = None  # so that close() is safe if __init__ fails below
        self._gl = mujoco.GLContext(model.vis.global_.offwidth, model.vis.global_.offheight)
        self._gl.make_current()
        self._context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150.value)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self._context)
        self._scene = mujoco.MjvScene(model=model, maxgeom=max_geom or 4 * (model.ngeom + model.nsite) + 100)
        self._option = mujoco.MjvOption()
        self._cameras: dict[str, mujoco.MjvCamera] = {}

    def _camera(self, name: str) -> mujoco.MjvCamera:
        camera = self._cameras.get(name)
        if camera is None:
            index = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA.value, name)
            if index == -1:
                raise ValueError(f"the camera {name!r} does not exist")
            camera = self._cameras[name] = mujoco.MjvCamera()
            camera.fixedcamid = index
            camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        return camera

    def render(self, data: mujoco.MjData, camera: str, height: int, width: int) -> np.ndarray:
        """A fresh (height, width, 3) uint8 image of ``camera`` in ``data``'s state, top row first."""
        if self._context is None:
            raise RuntimeError("render after close")
        buffer = self.model.vis.global_
        if width > buffer.offwidth or height > buffer.offheight:
            raise ValueError(f"image {height}x{width} larger than the offscreen buffer "
                             f"{buffer.offheight}x{buffer.offwidth} (<visual><global offwidth offheight>)")
        self._gl.make_current()
        mujoco.mjv_updateScene(self.model, data, self._option, None, self._camera(camera),
                               mujoco.mjtCatBit.mjCAT_ALL.value, self._scene)
        while self._scene.ngeom >= self._scene.maxgeom:  # full: geoms may have been left out
            self._scene = mujoco.MjvScene(model=self.model, maxgeom=2 * self._scene.maxgeom)
            mujoco.mjv_updateScene(self.model, data, self._option, None, self._camera(camera),
                                   mujoco.mjtCatBit.mjCAT_ALL.value, self._scene)
        rect = mujoco.MjrRect(0, 0, width, height)
        mujoco.mjr_render(rect, self._scene, self._context)
        image = np.empty((height, width, 3), np.uint8)
        mujoco.mjr_readPixels(image, None, rect, self._context)
        image[:] = np.flipud(image)  # OpenGL's rows run bottom up
        return image

    def close(self) -> None:
        """Free the render context with its own GL context current, then the GL context. Freed any other way (in
        whichever context is current), it would delete that context's objects of the same GL names: another
        renderer's offscreen buffer, whose images then come out wrong."""
        if self._context is not None:
            with self._gl.as_current():
                self._context.free()
            self._context = None
            self._gl.free()

    def __del__(self) -> None:
        self.close()


class Cameras:
    def __init__(self, world: World) -> None:
        self.world = world
        self._renderer: OneContextRenderer | None = None

    def _render(self, camera: str, height: int, width: int) -> np.ndarray:
        if self._renderer is None:
            self._renderer = OneContextRenderer(self.world.model)
        return self._renderer.render(self.world.data, camera, height, width)  # a fresh (H, W, 3) uint8 array

    def front_gray(self, seeker: int = 0) -> np.ndarray:
        """Seeker ``seeker``'s front camera as (H, W) uint8 grayscale (0: UAV 1)."""
        c = self.world.config
        rgb = self._render(front_camera(c.seeker_names[seeker]), c.front_height, c.front_width)
        return rgb_to_gray(rgb)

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
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
