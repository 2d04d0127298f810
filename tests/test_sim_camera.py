"""The cameras see what they should: the person in UAV 2's top view, at the projected pixel."""

import math
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from simulator import SimConfig, parallel_env  # noqa: E402


def _person_mask(image_chw: np.ndarray) -> np.ndarray:
    r, g, b = (image_chw[i].astype(int) for i in range(3))
    return (r > 150) & (b > 150) & (g < 90)  # magenta, unique in the scene


def _projected_pixel(cfg: SimConfig, x: float, y: float, z: float) -> tuple[float, float]:
    """Pinhole projection of a world point into the top view (row, col), pixel centres."""
    focal = (cfg.top_height / 2) / math.tan(math.radians(cfg.top_fovy_deg) / 2)
    depth = cfg.uav2_altitude_m - z
    col = cfg.top_width / 2 + focal * x / depth - 0.5
    row = cfg.top_height / 2 - focal * y / depth - 0.5
    return row, col


@pytest.mark.parametrize("preset", ["default", "paper"])
@pytest.mark.parametrize("person_xy", [(0.0, 0.0), (11.0, 1.5), (-2.0, -11.5), (4.0, 4.0)])
def test_top_view_shows_the_person(preset, person_xy):
    cfg = SimConfig(preset=preset)
    env = parallel_env(cfg)
    uav_xy = (-person_xy[0] / 2 - 3.0, 0.0)
    obs, _ = env.reset(seed=0, options={"person_xy": person_xy, "uav_xy": uav_xy})
    mask = _person_mask(obs["uav2"]["image"])
    min_pixels = 4 if preset == "default" else 16
    assert mask.sum() >= min_pixels, f"only {mask.sum()} person pixels"
    rows, cols = np.nonzero(mask)
    # The camera sees the top and, off-centre, a side of the capsule: aim at mid-height.
    row, col = _projected_pixel(cfg, *person_xy, cfg.person_height_m / 2)
    tolerance = 0.02 * cfg.top_width
    assert abs(rows.mean() - row) < tolerance and abs(cols.mean() - col) < tolerance
    env.close()


def test_top_view_has_no_person_colour_without_the_person():
    env = parallel_env()
    obs, _ = env.reset(seed=0, options={"person_xy": (60.0, 60.0), "uav_xy": (0.0, 0.0)})
    assert _person_mask(obs["uav2"]["image"]).sum() == 0
    env.close()


def test_front_camera_sees_the_person_ahead_not_behind():
    env = parallel_env()
    ahead, _ = env.reset(seed=0, options={"uav_xy": (-8.0, 0.0), "uav_yaw": 0.0,
                                          "person_xy": (0.0, 0.0)})
    behind, _ = env.reset(seed=0, options={"uav_xy": (-8.0, 0.0), "uav_yaw": math.pi,
                                           "person_xy": (0.0, 0.0)})
    empty, _ = env.reset(seed=0, options={"uav_xy": (-8.0, 0.0), "uav_yaw": 0.0,
                                          "person_xy": (60.0, 60.0)})
    with_person = ahead["uav1"]["image"][-1].astype(int)
    without = empty["uav1"]["image"][-1].astype(int)
    changed = np.abs(with_person - without) > 10
    assert changed.sum() >= 10  # the person covers some pixels of the front view
    assert not np.array_equal(behind["uav1"]["image"][-1], ahead["uav1"]["image"][-1])
    env.close()


def test_grey_front_view_is_opencvs_bit_for_bit_and_the_simulator_loads_no_opencv():
    """UAV 1's grey frames are OpenCV's COLOR_RGB2GRAY, computed without it: a simulator process (its node, the
    env, a camera step) never imports cv2; recording a video does."""
    import subprocess
    import sys

    import cv2

    from simulator.cameras import rgb_to_gray

    rng = np.random.default_rng(0)
    colours = rng.integers(0, 256, (512, 512, 3), dtype=np.uint8)
    colours[0, :8] = [[0, 0, 0], [255, 255, 255], [255, 0, 0], [0, 255, 0], [0, 0, 255], [1, 1, 1], [128, 127, 129],
                      [254, 255, 253]]
    assert np.array_equal(rgb_to_gray(colours), cv2.cvtColor(colours, cv2.COLOR_RGB2GRAY))
    code = ("import sys\n"
            "import deploy.cli.sim\n"
            "from simulator import parallel_env\n"
            "env = parallel_env(observation='camera')\n"
            "obs, _ = env.reset(seed=0)\n"
            "env.step({a: env.action_space(a).sample() for a in env.agents})\n"
            "print('cv2' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False", out.stderr[-2000:]


@pytest.mark.parametrize("preset", ["default", "paper"])
def test_one_context_renders_mujocos_pixels_for_every_camera_and_size(preset, tmp_path, monkeypatch):
    """Every camera through the one shared context gives mujoco.Renderer's image of its size, bit for bit, step
    after step, from a scene that had to grow; a renderer dropped while it is not current does not disturb it."""
    import mujoco

    from simulator.cameras import OneContextRenderer
    from simulator.scene import CHASE_CAMERA, FRONT_CAMERA, TOP_CAMERA

    monkeypatch.chdir(tmp_path)  # MuJoCo writes its warning that the small scene was full to MUJOCO_LOG.TXT here
    cfg = SimConfig(preset=preset)
    env = parallel_env(cfg)
    env.reset(seed=3)
    world = env.unwrapped.world if hasattr(env, "unwrapped") else env.world
    sizes = {FRONT_CAMERA: (cfg.front_height, cfg.front_width), TOP_CAMERA: (cfg.top_height, cfg.top_width),
             CHASE_CAMERA: (cfg.render_height, cfg.render_width)}
    first = OneContextRenderer(world.model)
    first.render(world.data, TOP_CAMERA, *sizes[TOP_CAMERA])
    shared = OneContextRenderer(world.model, max_geom=8)  # fewer than the scene's geoms: it grows to hold them all
    del first  # dropped while another context is current: it must free its own objects, not the other's
    references = {camera: mujoco.Renderer(world.model, h, w) for camera, (h, w) in sizes.items()}
    for _ in range(5):
        env.step({a: env.action_space(a).sample() for a in env.agents})
        for camera, (h, w) in sizes.items():
            references[camera].update_scene(world.data, camera=camera)
            expected = references[camera].render()
            assert np.array_equal(shared.render(world.data, camera, h, w), expected), camera
    assert shared._scene.maxgeom > shared._scene.ngeom > 8  # grown, and not full
    with pytest.raises(ValueError, match="offscreen buffer"):
        shared.render(world.data, TOP_CAMERA, cfg.top_height, 10_000)
    shared.close()
    for renderer in references.values():
        renderer.close()
    env.close()
