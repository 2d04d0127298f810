"""Evaluation of a trained team: decentralised actors and encoders only.

No critic, no learning, no exploration noise: each agent encodes its own observation, reads the
messages the others sent one step earlier, and acts with its deterministic actor. The message
channel is the serial trainer's (``TeamPolicy``; zeros at an episode start), with three modes:

- ``live``: the messages as sent;
- ``zero``: every received message replaced by zeros;
- ``shuffle``: every received message replaced by one the same sender sent at a random step of
  another episode (a pool recorded from live episodes on other seeds), so the messages keep their
  distribution but lose their link to this episode.

On top of the mode, ``links`` (``agents.link``; ``l2c eval --message-loss P --message-outage S``) lose messages as a
radio link would, drawn from each episode's seed: a lost message is zeros, as a live node hears it.

``evaluate(env, policy, seeds)`` -> one ``EpisodeResult`` per seed; ``summarize`` turns them into the
reported figures (success rate with its 95% Wilson interval only where the env reports success), and
``summarize_by_city`` into the figures of each city (layout seed) beside the pooled ones (``parse_cities``
reads ``l2c eval --cities``). The team
(``deploy.build.team.TeamPolicy``) comes from the serial trainer or from disk (``deploy.build.policies.load_team``).
"""

from __future__ import annotations

import dataclasses
import json
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from agents.link import Link
from deploy.build.env_adapter import make_env_factory
from deploy.build.seeds import evaluation_episode_seed
from deploy.build.team import TeamPolicy
from deploy.report.stats import wilson_interval

if TYPE_CHECKING:
    from deploy.build.policies import LoadedTeam

MESSAGE_MODES = ("live", "zero", "shuffle")


# ------------------------------------------------------------------------------ the task
def task_env(team: LoadedTeam, sim: dict[str, Any], render: bool = False) -> Any:
    """The team's task with the ``SimConfig`` fields in ``sim`` replacing those it was trained with (``l2c eval
    --sim-*``: a city, an episode length, ...); with an empty ``sim`` it is ``team.make_env(render)``. Raises
    ValueError for a team trained on another env than the urban task, and for a task whose agents are not the
    team's (``--sim-seekers`` / ``--sim-observers`` of another team shape)."""
    if not sim:
        return team.make_env(render=render)
    settings = {**sim, "render_mode": "rgb_array" if render else None}
    if team.source == "up":
        from simulator.config import SimConfig  # the urban task's settings, from the run's config.toml
        from simulator.env import UrbanSearchEnv  # MuJoCo: only the urban task needs it

        env = UrbanSearchEnv(dataclasses.replace(SimConfig(**team.details["sim"]), **settings))
    else:
        spec = str(team.details.get("env", ""))
        if not spec.startswith("simulator"):
            raise ValueError(f"--sim-* flags set the urban task's settings; this team was trained on {spec}")
        env = make_env_factory(spec, json.dumps({**team.details["env_kwargs"], **settings}))()
    agents = sorted(getattr(env, "possible_agents", team.policy.names))
    if agents != sorted(team.policy.names):
        if hasattr(env, "close"):
            env.close()
        raise ValueError(f"the task's agents {agents} are not the team's {list(team.policy.names)}: a team is "
                         "evaluated on the team shape it was trained with (--sim-seekers, --sim-observers)")
    return env


def check_team_shape(team: LoadedTeam, sim: dict[str, Any]) -> None:
    """ValueError where ``sim`` (``l2c eval --sim-*``) would give the urban task another team than ``team``'s:
    its agents follow from ``seekers`` and ``observers``."""
    shape = {k: sim[k] for k in ("seekers", "observers") if k in sim}
    if not shape:
        return
    from simulator.config import SimConfig

    trained = team.details.get("sim") if team.source == "up" else team.details.get("env_kwargs")
    names = SimConfig(**{**{k: v for k, v in (trained or {}).items() if k in ("seekers", "observers")},
                         **shape}).agent_names
    if sorted(names) != sorted(team.policy.names):
        raise ValueError(f"--sim-seekers/--sim-observers {shape} make the agents {list(names)}, not the team's "
                         f"{list(team.policy.names)}: a team is evaluated on the team shape it was trained with")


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
    layout_seed: int | None = None
    """The city the episode ran in, where the env has one (``layout_seed``)."""
    messages_due: int = 0
    """Messages the listeners would have heard in the episode (one per listener, speaking peer and step)."""
    messages_lost: int = 0
    """Of them, those the link lost (0 without ``links``)."""


Observer = Callable[[Any, StepRecord], None]


def _first_info(infos: dict) -> dict:
    return next(iter(infos.values()), {}) if infos else {}


def run_episode(env: Any, policy: TeamPolicy, seed: int, messages: str = "live",
                pool: list[list[np.ndarray]] | None = None, rng: np.random.Generator | None = None,
                observer: Observer | None = None, city: int | None = None, links: Sequence[Link] = ()
                ) -> tuple[EpisodeResult, list[list[np.ndarray]]]:
    """One deterministic episode, in ``city`` where given (a layout seed: the env must draw its cities,
    ``random_cities``), its messages lost as ``links`` lose them (drawn from ``seed``). Returns its result and the
    messages each agent sent (per step)."""
    if messages not in MESSAGE_MODES:
        raise ValueError(f"messages={messages!r}: must be one of {MESSAGE_MODES}")
    rng = rng or np.random.default_rng(seed)
    sent: list[list[np.ndarray]] = [[] for _ in policy.names]
    channel = policy.channel(int(seed), links)

    def heard(msgs: list[np.ndarray]) -> list[np.ndarray]:
        if messages == "shuffle":
            msgs = [pool[j][int(rng.integers(len(pool[j])))] if pool and pool[j] else np.zeros_like(m)
                    for j, m in enumerate(msgs)]
        return channel.hear(msgs, zero=messages == "zero")

    raw, infos = env.reset(seed=int(seed)) if city is None else env.reset(seed=int(seed), options={"city": int(city)})
    city = getattr(env, "layout_seed", None)
    msgs = policy.initial_messages()
    received = channel.start()     # zeros at an episode start, in every mode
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
                           collision=collision, reason=info.get("reason"),
                           layout_seed=int(city) if city is not None else None,
                           messages_due=channel.messages_due, messages_lost=channel.messages_lost)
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
             pool: list[list[np.ndarray]] | None = None, cities: Sequence[int] = (),
             links: Sequence[Link] = ()) -> list[EpisodeResult]:
    """Deterministic episodes on ``seeds``, spread over ``cities`` where given (episode k in ``cities[k % n]``;
    the env must draw its cities, ``random_cities``), through ``links`` (none: every message arrives). ``shuffle``
    draws from ``pool``, or first records one from live episodes on ``pool_seeds`` (which should be disjoint from
    ``seeds``; the pool's episodes lose nothing)."""
    if messages == "shuffle" and pool is None:
        if not pool_seeds:
            raise ValueError("messages='shuffle' needs pool_seeds for its pool of live messages")
        pool = record_pool(env, policy, pool_seeds)
    return [run_episode(env, policy, s, messages, pool, None, observer,
                        city=cities[k % len(cities)] if cities else None, links=links)[0]
            for k, s in enumerate(seeds)]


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
    due = sum(r.messages_due for r in results)
    if any(r.messages_lost for r in results):
        out["messages_lost"] = sum(r.messages_lost for r in results)
        out["messages_lost_share"] = out["messages_lost"] / due if due else 0.0
    return out


def summarize_by_city(results: Sequence[EpisodeResult]) -> dict[str, Any]:
    """``summarize`` of all ``results`` (pooled: one Wilson interval over every episode of every city), with
    ``by_city``: ``summarize`` of each city's episodes, keyed by its layout seed (as text, for JSON)."""
    out = summarize(results)
    cities = sorted({r.layout_seed for r in results if r.layout_seed is not None})
    out["by_city"] = {str(c): summarize([r for r in results if r.layout_seed == c]) for c in cities}
    return out


def parse_cities(text: str) -> list[int]:
    """Layout seeds from ``l2c eval --cities``: numbers and ranges separated by commas ("0-9", "0,3,7",
    "0-4,10"), in the order given, each once."""
    cities: list[int] = []
    for chunk in (c.strip() for c in text.split(",")):
        if not chunk:
            continue
        low, dash, high = chunk.partition("-")
        try:
            span = range(int(low), int(high) + 1) if dash else range(int(low), int(low) + 1)
        except ValueError:
            raise ValueError(f"cities={text!r}: {chunk!r} is neither a layout seed nor a range like 0-9") from None
        if not span or span.start < 0:
            raise ValueError(f"cities={text!r}: {chunk!r} must be a non-negative seed or a range low-high")
        cities += [c for c in span if c not in cities]
    if not cities:
        raise ValueError(f"cities={text!r}: no layout seed in it (e.g. 0-9 or 0,3,7)")
    return cities
