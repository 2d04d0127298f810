"""What the messages say: each component against the person's bearing and distance from each seeker,
and how much of the person's position relative to each seeker a small probe recovers from them.

The recorder is an evaluation observer: the message an agent sends at step t was computed from the
observation of step t-1, so it is paired with the geometry of step t-1. The probe is a ridge
regression (on the messages and their squares) from every agent's message to the person's offset
from a seeker in that seeker's frame (forward, left; metres), fitted on 80% of the episodes and scored on the
other 20%; "shuffled" refits it with the messages permuted across samples (the level of no
information), "mean" is always guessing the training mean. A team of K seekers gets one probe per seeker
(``probe_per_seeker``); the top-level figures are the first seeker's (UAV 1's), as for the two-agent task.
``probe_person_in_world`` fits the person's position on the map instead: what an observer, whose camera does not
move, can say directly, where the offset from a seeker also depends on the seeker's pose; and
``probe_seekers_in_world`` each seeker's, which an observer's camera also sees (a code of the seekers' positions
says nothing of where the person is).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

Geometry = tuple[float, float, float, float]
"""The person from one seeker: forward and left offset in the seeker's frame (m), bearing (deg, + left), distance
(m)."""


def _geometry(env: Any) -> list[Geometry] | None:
    """The person from each seeker, in team order (None off the urban task)."""
    world = getattr(env, "world", None)
    if world is None:
        return None
    geometry = []
    for seeker in range(len(world.seekers)):
        state = world.uav_state(seeker).vector()
        dx, dy = np.asarray(world.person_xy, float) - np.asarray(world.uav_xy(seeker), float)
        yaw = float(state[8])
        forward = math.cos(yaw) * dx + math.sin(yaw) * dy
        left = -math.sin(yaw) * dx + math.cos(yaw) * dy
        geometry.append((forward, left, math.degrees(math.atan2(left, forward)), math.hypot(dx, dy)))
    return geometry


class MessageRecorder:
    """Collects (messages, geometry) pairs across evaluation episodes (urban task only)."""

    def __init__(self) -> None:
        self.messages: list[np.ndarray] = []
        self.geometry: list[list[Geometry]] = []
        """Per sample, the person from each seeker."""
        self.seekers: list[str] = []
        self.person_xy: list[np.ndarray] = []
        """Per sample, the person's position on the map (m)."""
        self.seekers_xy: list[np.ndarray] = []
        """Per sample, each seeker's position on the map (seekers x 2, m)."""
        self.episode: list[int] = []
        self._last: list[Geometry] | None = None
        self._last_person: np.ndarray | None = None
        self._last_seekers: np.ndarray | None = None
        self._episodes = -1

    def __call__(self, env: Any, record: Any) -> None:
        if record.step == 0:
            self._episodes += 1
            self.seekers = list(getattr(env, "seekers", [])) or self.seekers
        elif self._last is not None:
            self.messages.append(np.concatenate([np.asarray(m, np.float32).reshape(-1) for m in record.messages]))
            self.geometry.append(self._last)
            self.person_xy.append(self._last_person)
            self.seekers_xy.append(self._last_seekers)
            self.episode.append(self._episodes)
        self._last = _geometry(env)
        world = getattr(env, "world", None)
        if world is not None:
            self._last_person = np.asarray(world.person_xy, float).copy()
            self._last_seekers = np.array([world.uav_xy(s) for s in range(len(world.seekers))], float)


def _ridge_fit_predict(x_train: np.ndarray, y_train: np.ndarray, x_test: np.ndarray, alpha: float = 1e-2
                       ) -> np.ndarray:
    def features(x: np.ndarray) -> np.ndarray:
        return np.hstack([x, x**2])

    f_train, f_test = features(x_train), features(x_test)
    mu, sd = f_train.mean(0), f_train.std(0)
    sd = np.where(sd > 1e-3, sd, 1.0)  # a component (near) constant in training, e.g. a saturated message, must not
    # blow up the held-out samples where it moves
    a, b = (f_train - mu) / sd, (f_test - mu) / sd
    a1 = np.hstack([a, np.ones((len(a), 1))])
    reg = alpha * len(a) * np.eye(a1.shape[1])
    reg[-1, -1] = 0.0
    w = np.linalg.solve(a1.T @ a1 + reg, a1.T @ y_train)
    return np.hstack([b, np.ones((len(b), 1))]) @ w


def probe(messages: np.ndarray, target: np.ndarray, episode: np.ndarray, seed: int = 0) -> dict[str, float]:
    """R^2 and mean error (metres) of the probe, live and with messages shuffled, and the mean guess."""
    rng = np.random.default_rng(seed)
    episodes = np.unique(episode)
    test_eps = set(rng.permutation(episodes)[: max(1, len(episodes) // 5)].tolist())
    test = np.array([e in test_eps for e in episode])
    train = ~test
    if train.sum() < 4 or test.sum() < 1:
        return {}

    def score(pred: np.ndarray) -> tuple[float, float]:
        y = target[test]
        ss_res = float(((y - pred) ** 2).sum())
        ss_tot = float(((y - target[train].mean(0)) ** 2).sum())
        return 1.0 - ss_res / max(ss_tot, 1e-12), float(np.linalg.norm(y - pred, axis=1).mean())

    r2, err = score(_ridge_fit_predict(messages[train], target[train], messages[test]))
    shuffled = messages[rng.permutation(len(messages))]
    r2_s, err_s = score(_ridge_fit_predict(shuffled[train], target[train], shuffled[test]))
    _, err_mean = score(np.repeat(target[train].mean(0, keepdims=True), test.sum(), axis=0))
    return {"probe_r2_live": r2, "probe_error_m_live": err, "probe_r2_shuffled": r2_s,
            "probe_error_m_shuffled": err_s, "probe_error_m_mean_guess": err_mean,
            "probe_train_samples": int(train.sum()), "probe_test_samples": int(test.sum())}


def analyse(recorder: MessageRecorder, labels: list[str], out_png: Path) -> dict[str, Any]:
    """Write the PNG and return the probe's figures (empty without messages or geometry)."""
    if not recorder.messages:
        return {"message_analysis": "no messages or no urban-task geometry recorded"}
    m = np.stack(recorder.messages)
    g = np.array(recorder.geometry, float)  # samples x seekers x (forward, left, bearing, distance)
    ep = np.array(recorder.episode)
    names = recorder.seekers if len(recorder.seekers) == g.shape[1] else [f"uav{i + 1}" for i in range(g.shape[1])]
    per_seeker = {name: probe(m, g[:, s, :2], ep) for s, name in enumerate(names)}
    result: dict[str, Any] = dict(per_seeker[names[0]])
    result["probe_per_seeker"] = per_seeker
    result["probe_person_in_world"] = probe(m, np.array(recorder.person_xy, float), ep)
    seekers_xy = np.array(recorder.seekers_xy, float)
    result["probe_seekers_in_world"] = {name: probe(m, seekers_xy[:, s], ep) for s, name in enumerate(names)}
    _plot(m, g, labels, names, out_png)
    result["message_analysis_png"] = str(out_png)
    return result


def probe_lines(summary: dict[str, Any]) -> list[str]:
    """The probe's figures in ``summary`` (``analyse``'s), one line per target, for the console."""
    fits = [(f"person's offset from {seeker}", fit) for seeker, fit in summary.get("probe_per_seeker", {}).items()]
    fits.append(("person's position on the map", summary.get("probe_person_in_world", {})))
    fits += [(f"{seeker}'s position on the map", fit)
             for seeker, fit in summary.get("probe_seekers_in_world", {}).items()]
    lines = [f"message probe  {what}: R^2 {fit['probe_r2_live']:.2f}, error {fit['probe_error_m_live']:.2f} m live; "
             f"shuffled R^2 {fit['probe_r2_shuffled']:.2f}; mean guess {fit['probe_error_m_mean_guess']:.2f} m"
             for what, fit in fits if "probe_r2_live" in fit]
    return [*lines, f"message analysis: {summary['message_analysis_png']}"]


def _plot(m: np.ndarray, g: np.ndarray, labels: list[str], seekers: list[str], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    k = m.shape[1]
    columns = [(s, axis) for s in range(len(seekers)) for axis in (2, 3)]  # bearing, then distance, per seeker
    fig, axes = plt.subplots(k, len(columns), figsize=(4 * len(columns), 1.9 * k + 0.6), squeeze=False,
                             sharey="row")
    for c in range(k):
        for col, (s, axis) in enumerate(columns):
            name = (f"bearing of the person from {seekers[s]} (deg, + left)" if axis == 2
                    else f"distance from {seekers[s]} to the person (m)")
            ax = axes[c][col]
            ax.scatter(g[:, s, axis], m[:, c], s=3, alpha=0.35, c=g[:, s, 5 - axis], cmap="viridis")
            ax.set_ylim(-1.05, 1.05)
            if col == 0:
                ax.set_ylabel(labels[c] if c < len(labels) else f"m{c}", fontsize=8)
            if c == k - 1:
                ax.set_xlabel(name, fontsize=8)
    fig.suptitle("message components against where the person is (colour: the other axis)", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
