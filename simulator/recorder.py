"""Episode recorder: MP4 (OpenCV) of the third-person view beside both cameras.

Each video frame is [third-person | each seeker's front camera (newest frame, grayscale) |
each observer's top view] (one of each: UAV 1 and UAV 2), all scaled to the third-person view's height, with a caption
line (step, distance, reward, outcome). Works in either observation mode: the
recorder renders what it needs itself.

    python -m simulator.recorder --out runs/episode.mp4 --policy greedy --seed 3
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from simulator.config import SimConfig
from simulator.env import UrbanSearchEnv
from simulator.oracle import greedy_action

Policy = Callable[[UrbanSearchEnv], np.ndarray]


class EpisodeRecorder:
    def __init__(self, env: UrbanSearchEnv, path: str | Path, fps: float | None = None) -> None:
        self.env = env
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.fps = fps or 1.0 / env.config.decision_dt_s  # real time: 10 Hz game time
        self._writer: cv2.VideoWriter | None = None
        self.frames = 0

    def _panel(self, image: np.ndarray, height: int) -> np.ndarray:
        width = max(1, round(image.shape[1] * height / image.shape[0]))
        return cv2.resize(image, (width, height), interpolation=cv2.INTER_NEAREST)

    def compose(self, caption: str = "") -> np.ndarray:
        """One BGR video frame of the current world state."""
        cameras = self.env.cameras
        third = cameras.third_person()
        height = third.shape[0]
        fronts = [cv2.cvtColor(cameras.front_gray(i), cv2.COLOR_GRAY2RGB) for i in range(self.env.config.seekers)]
        tops = [cameras.top_rgb(j) for j in range(self.env.config.observers)]
        frame = np.hstack([third, *(self._panel(view, height) for view in fronts + tops)])
        frame = cv2.cvtColor(frame, cv2.COLOR_RGB2BGR)
        if caption:
            cv2.putText(frame, caption, (6, height - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                        (255, 255, 255), 1, cv2.LINE_AA)
        return frame

    def capture(self, caption: str = "") -> None:
        frame = self.compose(caption)
        if self._writer is None:
            h, w = frame.shape[:2]
            fourcc = cv2.VideoWriter.fourcc(*"mp4v")
            self._writer = cv2.VideoWriter(str(self.path), fourcc, self.fps, (w, h))
            if not self._writer.isOpened():
                raise RuntimeError(f"OpenCV cannot write MP4 to {self.path}")
        self._writer.write(frame)
        self.frames += 1

    def close(self) -> None:
        if self._writer is not None:
            self._writer.release()
            self._writer = None


def record_episode(env: UrbanSearchEnv, policy: Policy, path: str | Path,
                   seed: int | None = None) -> dict:
    """Run one episode with `policy(env) -> uav1 action` (any other seeker hovers), write the MP4, return the last
    info."""
    recorder = EpisodeRecorder(env, path)
    _, infos = env.reset(seed=seed)
    info, total = infos["uav1"], 0.0
    recorder.capture(f"step 0  d={info['distance']:.1f} m")
    try:
        while env.agents:
            _, rewards, _, _, infos = env.step({"uav1": policy(env)})
            info = infos["uav1"]
            total += rewards["uav1"]
            outcome = info["reason"] or ""
            if info["collision"]:
                outcome += f" ({info['collision']})"
            recorder.capture(f"step {info['step']}  d={info['distance']:.1f} m  "
                             f"return={total:.1f}  {outcome}")
    finally:
        recorder.close()
    return {**info, "return": total, "frames": recorder.frames}


def greedy_policy(env: UrbanSearchEnv) -> np.ndarray:
    return greedy_action(env.world.uav_state().vector(), env.world.person_xy)


def random_policy(env: UrbanSearchEnv) -> np.ndarray:
    return env.action_space("uav1").sample()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Record one urban search episode as MP4.")
    parser.add_argument("--out", type=Path, default=Path("runs/episode.mp4"))
    parser.add_argument("--policy", choices=("greedy", "random"), default="greedy")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--preset", choices=("default", "paper"), default="default")
    args = parser.parse_args(argv)
    env = UrbanSearchEnv(SimConfig(preset=args.preset, seed=args.seed))
    policy = greedy_policy if args.policy == "greedy" else random_policy
    info = record_episode(env, policy, args.out, seed=args.seed)
    env.close()
    print(f"wrote {args.out}: {info['frames']} frames, {info['reason']}, return {info['return']:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
