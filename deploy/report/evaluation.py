"""Evaluation of a trained team: decentralised actors and encoders only.

No critic, no learning, no exploration noise: each agent encodes its own observation, reads the
messages the others sent one step earlier, and acts with its deterministic actor. The message
channel is the serial trainer's (zeros at an episode start), with three modes:

- ``live``: the messages as sent;
- ``zero``: every received message replaced by zeros;
- ``shuffle``: every received message replaced by one the same sender sent at a random step of
  another episode (a pool recorded from live episodes on other seeds), so the messages keep their
  distribution but lose their link to this episode.

``evaluate(env, policy, seeds)`` -> one ``EpisodeResult`` per seed; ``summarize`` turns them into the
reported figures (success rate with its 95% Wilson interval only where the env reports success).
``load_team(path)`` reads either checkpoint layout: an ``l2c up`` run folder (config.toml and
checkpoints/agent-<id>.pt) or an ``l2c train`` run folder / checkpoint.pt.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from agents.learner import AgentLearner
from agents.messages import peers_of, received_messages
from common.checkpoint import safe_load
from common.device import CPU
from deploy.build import roles
from deploy.build.learn_config import LearnConfig
from deploy.build.seeds import evaluation_episode_seed
from deploy.report.stats import wilson_interval

MESSAGE_MODES = ("live", "zero", "shuffle")


# ------------------------------------------------------------------------------ the team
class TeamPolicy:
    """The agents' actors and encoders with the message channel between them (deterministic)."""

    def __init__(self, io: Sequence[Any], learners: Sequence[AgentLearner]) -> None:
        self.io = list(io)                 # deploy.build.env_adapter.AgentIO per agent (split, scale)
        self.learners = list(learners)
        self.names = [x.name for x in self.io]
        self.specs = [ag.spec for ag in self.learners]

    def initial_messages(self) -> list[np.ndarray]:
        return [np.zeros(s.message_dim, np.float32) for s in self.specs]

    def received(self, messages: Sequence[np.ndarray], zero: bool = False) -> list[np.ndarray]:
        """What each agent hears: the others' messages in team order (all zeros with ``zero``)."""
        heard = {} if zero else dict(zip(self.names, messages, strict=True))
        return [received_messages(peers_of(self.names, s.name), heard, s.message_dim) for s in self.specs]

    def observe(self, raw: dict, received: Sequence[np.ndarray], prev: list[np.ndarray] | None = None,
                store_images: bool = False) -> list[np.ndarray]:
        """Each agent's abstract observation; ``store_images`` also keeps the images in the agents'
        local buffers (training does, evaluation does not)."""
        obs = []
        for i, (io, ag) in enumerate(zip(self.io, self.learners, strict=True)):
            if io.name not in raw:      # agent left the env: keep its last observation
                obs.append(prev[i] if prev is not None else np.zeros(ag.spec.obs_dim, np.float32))
                continue
            vec, img = io.split(raw[io.name])
            if store_images and img is not None:
                ag.observe_image(img)
            obs.append(ag.abstract_observation(vec, img, received[i]))
        return obs

    def act(self, obs: Sequence[np.ndarray]) -> list[np.ndarray]:
        return [ag.act(o, explore=False) for ag, o in zip(self.learners, obs, strict=True)]

    def split(self, actions: Sequence[np.ndarray], live_agents: Sequence[str]
              ) -> tuple[dict[str, np.ndarray], list[np.ndarray]]:
        """Extended actions -> (the env's actions for the agents still in it, each agent's message)."""
        env_actions, messages = {}, []
        for i, a in enumerate(actions):
            k = self.specs[i].action_dim
            if self.names[i] in live_agents:
                env_actions[self.names[i]] = self.io[i].scale(a[:k])
            messages.append(np.asarray(a[k:], np.float32))
        return env_actions, messages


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


# ------------------------------------------------------------------------------ loading
@dataclass
class LoadedTeam:
    """A trained team and how to make its task, from either checkpoint layout."""

    policy: TeamPolicy
    make_env: Callable[..., Any]
    """make_env(render=False) -> a fresh env of the run's task."""
    source: str
    """'up' or 'train'."""
    run_dir: Path
    train_config: LearnConfig
    """The learning settings the team was trained with."""
    env_steps: int
    """Transitions (up) or env steps (train) the checkpoint was trained for."""
    details: dict = field(default_factory=dict)


def _load_actor_encoder(learner: AgentLearner, state: dict) -> None:
    """Only what acting needs (actor and encoder); optimisers and buffers stay behind."""
    if learner.actor is not None:
        learner.actor.load_state_dict(state["actor"])
        learner.actor.eval()
    if learner.encoder is not None:  # what acts is the feature encoder (the encoder, or its moving average)
        learner.feature_encoder.load_state_dict(state.get("feature_encoder", state["encoder"]))
        learner.feature_encoder.eval()


def _team(env: Any, names: Sequence[str], train_config: LearnConfig, device: torch.device
          ) -> tuple[list[Any], list[AgentLearner]]:
    from deploy.build.env_adapter import describe_agent

    io = [describe_agent(n, env.observation_space(n), env.action_space(n)) for n in names]
    learners = [roles.agent_learner(train_config, names, roles.agent_layout(
        train_config, names, x.name, x.vector_dim, x.image_shape, x.action_dim), device) for x in io]
    return io, learners


def _run_dir_of(path: Path) -> Path:
    if path.is_file():
        return path.parent.parent if path.parent.name == "checkpoints" else path.parent
    if path.name == "checkpoints":
        return path.parent
    return path


def load_team(path: str | Path, require_consistent: bool = True, device: torch.device = CPU) -> LoadedTeam:
    """Read an ``l2c up`` run folder (or one of its agent checkpoints) or an ``l2c train`` run folder
    (or its checkpoint.pt). ``require_consistent``: refuse up checkpoints whose policies are from different update
    rounds (one agent saved, the other not yet): their Q-gradients (or weight sendings) applied differ. Their
    transition counts may differ by what one agent observed and the other not yet when the run stopped, which
    changes no policy. The actors and encoders run on ``device``, whatever device trained them (checkpoints are
    CPU tensors)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist")
    run_dir = _run_dir_of(path)
    if path.is_file() and path.parent.name != "checkpoints":
        return _load_train(path, run_dir, device)
    if (run_dir / "checkpoints").is_dir() and any((run_dir / "checkpoints").glob("agent-*.pt")):
        return _load_up(run_dir, require_consistent, device)
    if (run_dir / "checkpoint.pt").exists():
        return _load_train(run_dir / "checkpoint.pt", run_dir, device)
    raise FileNotFoundError(f"{path}: neither an l2c up run folder (checkpoints/agent-*.pt) nor an l2c train "
                            "checkpoint (checkpoint.pt)")


def _load_up(run_dir: Path, require_consistent: bool, device: torch.device) -> LoadedTeam:
    from deploy.build.learn_config import split_saved
    from deploy.config import build, load_toml
    from simulator.config import SimConfig
    from simulator.env import UrbanSearchEnv

    if not (run_dir / "config.toml").exists():
        raise FileNotFoundError(f"{run_dir}/config.toml is missing: not an l2c up run folder")
    saved = load_toml(run_dir / "config.toml")  # l2c up's UpConfig: only its team, task and learning are read here
    learning, _ = split_saved(saved.get("train", {}))  # runs written before the split kept serial fields there
    team = list(saved.get("team", ["uav1", "uav2"]))
    sim = build(SimConfig, saved.get("sim", {}), "sim.")
    train = build(LearnConfig, learning, "train.")
    states = {}
    for agent in team:
        p = run_dir / "checkpoints" / f"agent-{agent}.pt"
        if not p.exists():
            raise FileNotFoundError(f"{p} is missing (has agent {agent} saved a checkpoint yet?)")
        states[agent] = safe_load(p)
    transitions = {a: int(s["transitions"]) for a, s in states.items()}
    learned = {a: int(s.get("gradients_applied") or 0) for a, s in states.items()}
    if require_consistent and len(set(learned.values())) > 1:
        raise RuntimeError(f"agent checkpoints of {run_dir} are from different update rounds (updates applied "
                           f"{learned}, at transitions {transitions}); try again once every agent has saved")

    def make_env(render: bool = False) -> Any:
        return UrbanSearchEnv(dataclasses.replace(sim, render_mode="rgb_array" if render else None))

    with contextlib.closing(make_env()) as env:
        io, learners = _team(env, team, train, device)
    for ag, agent in zip(learners, team, strict=True):
        _load_actor_encoder(ag, states[agent]["learner"])
    return LoadedTeam(TeamPolicy(io, learners), make_env, "up", run_dir, train,
                      min(transitions.values()), {"transitions": transitions, "sim": dataclasses.asdict(sim)})


def _load_train(checkpoint: Path, run_dir: Path, device: torch.device) -> LoadedTeam:
    from deploy.build.env_adapter import make_env_factory
    from deploy.build.learn_config import split_saved
    from deploy.config import build

    state = safe_load(checkpoint)
    # l2c train's SerialConfig, or the flat TrainConfig of checkpoints and policies written before the split
    learning, run = split_saved(dict(state["config"]))
    config = build(LearnConfig, learning, "train.")
    env_spec, kwargs_json = str(run.get("env", "simulator:parallel_env")), str(run.get("env_kwargs", "{}"))
    factory = make_env_factory(env_spec, kwargs_json)
    kwargs = json.loads(kwargs_json)

    def make_env(render: bool = False) -> Any:
        if render and env_spec.startswith("simulator"):
            return make_env_factory(env_spec, json.dumps({**kwargs, "render_mode": "rgb_array"}))()
        return factory()

    env = make_env()
    try:
        names = list(env.possible_agents)
        io, learners = _team(env, names, config, device)
    finally:
        if hasattr(env, "close"):
            env.close()
    for ag, st in zip(learners, state["agents"], strict=True):
        _load_actor_encoder(ag, st)
    return LoadedTeam(TeamPolicy(io, learners), make_env, "train", run_dir, config, int(state["env_step"]),
                      {"env": env_spec, "env_kwargs": kwargs})


def export_policy(checkpoint: str | Path, out: str | Path) -> Path:
    """Write the acting part of an ``l2c train`` checkpoint (config, each agent's actor and encoder,
    the env step) to ``out``: a few MB that ``l2c eval out`` reads like the full checkpoint."""
    from common.checkpoint import save_checkpoint

    state = safe_load(Path(checkpoint))
    acting = ("actor", "encoder", "feature_encoder")
    agents = [{k: v for k, v in agent.items() if k in acting} for agent in state["agents"]]
    return save_checkpoint(Path(out), {"config": state["config"], "agents": agents,
                                       "env_step": state["env_step"]})
