"""Evaluation of a trained team: decentralised actors and encoders only.

No critic, no learning, no exploration noise: each agent encodes its own observation, reads the
messages the others sent one step earlier, and acts with its deterministic actor. The message
channel is the serial trainer's (``TeamPolicy``; zeros at an episode start), with three modes:

- ``live``: the messages as sent;
- ``zero``: every received message replaced by zeros;
- ``shuffle``: every received message replaced by one the same sender sent at a random step of
  another episode (a pool recorded from live episodes on other seeds), so the messages keep their
  distribution but lose their link to this episode.

``evaluate(env, policy, seeds)`` -> one ``EpisodeResult`` per seed; ``summarize`` turns them into the
reported figures (success rate with its 95% Wilson interval only where the env reports success). The team
(``deploy.build.team.TeamPolicy``) comes from the serial trainer or from disk (``deploy.build.policies.load_team``).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from deploy.build.seeds import evaluation_episode_seed
from deploy.build.team import TeamPolicy
from deploy.report.stats import wilson_interval

MESSAGE_MODES = ("live", "zero", "shuffle")


# ------------------------------------------------------------------------------ episodes
@dataclass
class StepRecord:
    """What an observer (video, message analysis) sees after each step; step 0 is the reset."""

    step: int
    messages: list[np.ndarray]
    """The message each agent sent at this step (zeros at the reset)."""
    received: list[np.ndarray]
    """What each agent heard for the observation it acted on (after the ablation)."""
    reward: float
    return_: float
    info: dict
    done: bool


@dataclass
class EpisodeResult:
    seed: int
    return_: float
    length: int
    success: bool | None
    """None where the env never reports ``success`` in its infos."""
    final_distance: float | None
    """The env's last ``distance`` info, where it has one."""
    collision: str | None
    reason: str | None


Observer = Callable[[Any, StepRecord], None]


def _first_info(infos: dict) -> dict:
    return next(iter(infos.values()), {}) if infos else {}


def run_episode(env: Any, policy: TeamPolicy, seed: int, messages: str = "live",
                pool: list[list[np.ndarray]] | None = None, rng: np.random.Generator | None = None,
                observer: Observer | None = None) -> tuple[EpisodeResult, list[list[np.ndarray]]]:
    """One deterministic episode. Returns its result and the messages each agent sent (per step)."""
    if messages not in MESSAGE_MODES:
        raise ValueError(f"messages={messages!r}: must be one of {MESSAGE_MODES}")
    rng = rng or np.random.default_rng(seed)
    sent: list[list[np.ndarray]] = [[] for _ in policy.names]

    def heard(msgs: list[np.ndarray]) -> list[np.ndarray]:
        if messages == "zero":
            msgs = [np.zeros_like(m) for m in msgs]
        elif messages == "shuffle":
            msgs = [pool[j][int(rng.integers(len(pool[j])))] if pool and pool[j] else np.zeros_like(m)
                    for j, m in enumerate(msgs)]
        return policy.received(msgs)

    raw, infos = env.reset(seed=int(seed))
    msgs = policy.initial_messages()
    received = policy.received(msgs)     # zeros at an episode start, in every mode
    obs = policy.observe(raw, received)
    info = _first_info(infos)
    if observer is not None:
        observer(env, StepRecord(0, msgs, received, 0.0, 0.0, info, False))
    ret, length, success, reports_success, collision = 0.0, 0, False, "success" in info, None
    while True:
        env_actions, msgs = policy.split(policy.act(obs), env.agents)
        for j, m in enumerate(msgs):
            sent[j].append(m)
        raw, rew, term, trunc, infos = env.step(env_actions)
        r = float(np.mean(list(rew.values()))) if rew else 0.0
        ret += r
        length += 1
        for inf in infos.values():
            reports_success = reports_success or "success" in inf
            success = success or bool(inf.get("success", False))
            collision = collision or inf.get("collision")
        info = _first_info(infos) or info
        done = any(bool(v) for v in term.values()) or any(bool(v) for v in trunc.values()) or not env.agents
        if observer is not None:
            observer(env, StepRecord(length, msgs, received, r, ret, info, done))
        if done:
            break
        received = heard(msgs)
        obs = policy.observe(raw, received, obs)
    distance = info.get("distance")
    result = EpisodeResult(seed=int(seed), return_=ret, length=length,
                           success=success if reports_success else None,
                           final_distance=float(distance) if distance is not None else None,
                           collision=collision, reason=info.get("reason"))
    return result, sent


def record_pool(env: Any, policy: TeamPolicy, seeds: Sequence[int]) -> list[list[np.ndarray]]:
    """The messages each agent sends in live episodes on ``seeds`` (the pool of ``shuffle``)."""
    pool: list[list[np.ndarray]] = [[] for _ in policy.names]
    for s in seeds:
        _, sent = run_episode(env, policy, s, "live")
        for j, ms in enumerate(sent):
            pool[j].extend(ms)
    return pool


def evaluate(env: Any, policy: TeamPolicy, seeds: Sequence[int], messages: str = "live",
             pool_seeds: Sequence[int] = (), observer: Observer | None = None,
             pool: list[list[np.ndarray]] | None = None) -> list[EpisodeResult]:
    """Deterministic episodes on ``seeds``. ``shuffle`` draws from ``pool``, or first records one from
    live episodes on ``pool_seeds`` (which should be disjoint from ``seeds``)."""
    if messages == "shuffle" and pool is None:
        if not pool_seeds:
            raise ValueError("messages='shuffle' needs pool_seeds for its pool of live messages")
        pool = record_pool(env, policy, pool_seeds)
    return [run_episode(env, policy, s, messages, pool, None, observer)[0] for s in seeds]


def evaluation_seeds(first: int, episodes: int) -> list[int]:
    """The fixed evaluation set: odd seeds, disjoint from every training episode's."""
    return [evaluation_episode_seed(first, k) for k in range(episodes)]


def summarize(results: Sequence[EpisodeResult]) -> dict[str, Any]:
    """The figures ``l2c eval`` reports; success only where the env reports it."""
    n = len(results)
    returns = np.array([r.return_ for r in results], float)
    lengths = np.array([r.length for r in results], float)
    out: dict[str, Any] = {"episodes": n, "mean_return": float(returns.mean()) if n else float("nan"),
                           "std_return": float(returns.std()) if n else float("nan"),
                           "mean_length": float(lengths.mean()) if n else float("nan")}
    if n and all(r.success is not None for r in results):
        k = sum(bool(r.success) for r in results)
        low, high = wilson_interval(k, n)
        out.update(successes=k, success_rate=k / n, success_rate_ci95_low=low, success_rate_ci95_high=high)
    distances = [r.final_distance for r in results if r.final_distance is not None]
    if distances:
        out.update(mean_final_distance=float(np.mean(distances)),
                   median_final_distance=float(np.median(distances)))
    collisions = Counter(r.collision for r in results if r.collision)
    out["collisions"] = dict(sorted(collisions.items()))
    out["collision_rate"] = sum(collisions.values()) / n if n else float("nan")
    reasons = Counter(r.reason for r in results if r.reason)
    if reasons:
        out["reasons"] = dict(sorted(reasons.items()))
    return out
