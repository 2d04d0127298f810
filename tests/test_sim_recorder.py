"""The episode recorder writes a readable MP4 of third-person view + both cameras."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import cv2  # noqa: E402

from simulator import SimConfig, UrbanSearchEnv  # noqa: E402
from simulator.recorder import greedy_policy, record_episode  # noqa: E402


def test_recorder_writes_side_by_side_mp4(tmp_path):
    cfg = SimConfig(observation="ground_truth", max_episode_steps=6, render_height=120,
                    render_width=160)
    env = UrbanSearchEnv(cfg)
    path = tmp_path / "episode.mp4"
    info = record_episode(env, greedy_policy, path, seed=1)
    env.close()
    assert info["frames"] == info["step"] + 1  # the reset frame and one per step
    video = cv2.VideoCapture(str(path))
    assert video.isOpened()
    frames = []
    while True:
        ok, frame = video.read()
        if not ok:
            break
        frames.append(frame)
    assert len(frames) == info["frames"]
    # third person 160 + front 48x96 scaled to 120 high (240) + top 96x96 scaled (120).
    assert frames[0].shape == (120, 160 + 240 + 120, 3)
    assert frames[-1].std() > 5
