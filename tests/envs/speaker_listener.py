"""A speaker/listener task that the listener can only solve through the speaker's message.

The speaker sees the goal g in [-1,-0.3] U [0.3,1] on a line and cannot move (action Box of
shape (0,)); the listener sees only its position x (start 0) and the time, and moves by
``speed * a`` per step. Episodes last ``horizon`` steps; the team succeeds when the listener
ends within ``radius`` of g. Without the message the best blind policy ends at one fixed x,
which succeeds on at most 2*radius/1.4 of the goals (~21% with the defaults).

Reward (team, identical for both): decrease of |x - g| each step, +1 at the end on success.
With ``speaker_image=True`` the speaker observes a Dict {"image": uint8 (1,8,16) with the
goal drawn as a bright column, "state": (1,) time} instead (exercises the encoder path).
With ``speaker_image="blob"`` the image is the urban task in small: a (3,24,24) fixed
textured background with the goal as a 3x3 magenta square (column from the goal, row at
random), so only an encoder that keeps a few-pixel target can tell the goal.
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv


class SpeakerListenerEnv(ParallelEnv):
    metadata = {"name": "speaker_listener_v0", "render_modes": []}

    def __init__(self, horizon: int = 6, radius: float = 0.15, speed: float = 0.35,
                 speaker_image: bool | str = False) -> None:
        self.possible_agents = ["speaker", "listener"]
        self.agents: list[str] = []
        self.horizon, self.radius, self.speed = horizon, radius, speed
        self.speaker_image = speaker_image
        self.image_shape = (3, 24, 24) if speaker_image == "blob" else (1, 8, 16)
        self.background = np.random.default_rng(12345).integers(
            40, 140, self.image_shape).astype(np.uint8)
        if speaker_image:
            self._spk_obs = spaces.Dict({
                "image": spaces.Box(0, 255, self.image_shape, np.uint8),
                "state": spaces.Box(0.0, 1.0, (1,), np.float32)})
        else:
            self._spk_obs = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self._lst_obs = spaces.Box(-5.0, 5.0, (2,), np.float32)
        self._spk_act = spaces.Box(-1.0, 1.0, (0,), np.float32)
        self._lst_act = spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.rng = np.random.default_rng()

    def observation_space(self, agent: str) -> spaces.Space:
        return self._spk_obs if agent == "speaker" else self._lst_obs

    def action_space(self, agent: str) -> spaces.Space:
        return self._spk_act if agent == "speaker" else self._lst_act

    def _obs(self) -> dict:
        tau = np.float32(self.t / self.horizon)
        if self.speaker_image == "blob":
            img = self.background.copy()
            col = int(np.clip((self.goal + 1) / 2 * 21.999, 0, 21))
            img[:, self.row:self.row + 3, col:col + 3] = np.array([255, 0, 255], np.uint8)[:, None, None]
            spk = {"image": img, "state": np.array([tau], np.float32)}
        elif self.speaker_image:
            img = np.zeros((1, 8, 16), np.uint8)
            col = int(np.clip((self.goal + 1) / 2 * 15.999, 0, 15))
            img[0, :, col] = 255
            spk = {"image": img, "state": np.array([tau], np.float32)}
        else:
            spk = np.array([self.goal, tau], np.float32)
        return {"speaker": spk, "listener": np.array([self.x, tau], np.float32)}

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.agents = list(self.possible_agents)
        self.goal = float(self.rng.choice([-1, 1]) * self.rng.uniform(0.3, 1.0))
        self.x, self.t = 0.0, 0
        self.row = int(self.rng.integers(0, 22))
        return self._obs(), {a: {} for a in self.agents}

    def step(self, actions: dict):
        a = float(np.clip(np.asarray(actions.get("listener", [0.0])).reshape(-1)[0], -1, 1))
        d0 = abs(self.x - self.goal)
        self.x = float(np.clip(self.x + self.speed * a, -2.0, 2.0))
        self.t += 1
        d1 = abs(self.x - self.goal)
        done = self.t >= self.horizon
        success = done and d1 < self.radius
        r = (d0 - d1) + (1.0 if success else 0.0)
        obs = self._obs()
        rew = {ag: r for ag in self.agents}
        term = {ag: done for ag in self.agents}
        trunc = {ag: False for ag in self.agents}
        infos = {ag: {"success": success} for ag in self.agents}
        if done:
            self.agents = []
        return obs, rew, term, trunc, infos


def parallel_env(**kwargs) -> SpeakerListenerEnv:
    return SpeakerListenerEnv(**kwargs)
