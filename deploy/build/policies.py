"""Trained teams from disk, and the acting part of a checkpoint to keep.

``load_team(path)`` reads either checkpoint layout: an ``l2c up`` run folder (config.toml and
checkpoints/agent-<id>.pt, with the agents' kept saves agent-<id>@<transitions>.pt: the newest set of one step and
update round is the team) or an ``l2c train`` run folder / checkpoint.pt (or a policy ``export_policy`` wrote),
and gives a ``TeamPolicy`` with only what acting needs loaded, and how to make the run's task.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from agents.learner import AgentLearner
from common.checkpoint import KEPT_MARK, kept_checkpoints, safe_load, save_checkpoint
from common.device import CPU
from deploy.build import roles
from deploy.build.env_adapter import describe_agent, make_env_factory
from deploy.build.learn_config import LearnConfig, split_saved
from deploy.build.team import TeamPolicy
from deploy.config import build, load_toml
from simulator.config import SimConfig, saved_task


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
    (or its checkpoint.pt). An up run's team is the newest set of agent checkpoints of one step
    (``team_checkpoints``); a kept save (``checkpoints/agent-<id>@<transitions>.pt``) names the step whose set to
    read. ``require_consistent=False``: each agent's newest checkpoint, whatever its update round. The actors and
    encoders run on ``device``, whatever device trained them (checkpoints are CPU tensors)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist")
    run_dir = _run_dir_of(path)
    if path.is_file() and path.parent.name != "checkpoints":
        return _load_train(path, run_dir, device)
    if (run_dir / "checkpoints").is_dir() and any((run_dir / "checkpoints").glob("agent-*.pt")):
        return _load_up(run_dir, require_consistent, device, _kept_step(path))
    if (run_dir / "checkpoint.pt").exists():
        return _load_train(run_dir / "checkpoint.pt", run_dir, device)
    raise FileNotFoundError(f"{path}: neither an l2c up run folder (checkpoints/agent-*.pt) nor an l2c train "
                            "checkpoint (checkpoint.pt)")


def _kept_step(path: Path) -> int | None:
    """The transitions a kept save's name gives (``common.checkpoint.kept_path``), else None."""
    if not path.is_file():
        return None
    _, mark, tail = path.stem.rpartition(KEPT_MARK)
    return int(tail) if mark and tail.isdigit() else None


def _rounds(states: dict[str, dict]) -> dict[str, int]:
    return {a: int(s.get("gradients_applied") or 0) for a, s in states.items()}


def team_checkpoints(folder: Path, team: Sequence[str], step: int | None = None) -> dict[str, dict]:
    """The agents' checkpoint states (by agent) of the newest step at which every agent kept a save and all had
    applied the same update rounds (Q-gradients, or the critic's weight sendings): one team, its actors of one
    round. Agents save each at its own moment, so the newest files may be a round apart (one has saved step N, the
    other not yet): then the set of the step before is the team's. ``step``: that step's set or none.

    Where no kept set is of one round (a run written before saves were kept, or one saved only on exit, when the
    agents stopped a few steps apart), the newest files are the team if their update rounds agree: their transition
    counts may differ by what one agent observed and the other not yet when the run stopped. Otherwise
    ``RuntimeError`` says what each agent holds."""
    current = {a: _existing(folder / f"agent-{a}.pt", a) for a in team}
    kept = {a: kept_checkpoints(p) for a, p in current.items()}
    steps = sorted(set.intersection(*(set(k) for k in kept.values())), reverse=True)
    if step is not None:
        if step not in steps:
            raise FileNotFoundError(f"{folder} holds no checkpoint of step {step} for every agent (kept: "
                                    + ", ".join(f"{a} {sorted(k)}" for a, k in kept.items()) + ")")
        steps = [step]
    rejected = []
    for at in steps:
        states = {a: safe_load(kept[a][at]) for a in team}
        if len(set(_rounds(states).values())) == 1:
            return states
        rejected.append(f"at {at} transitions updates applied {_rounds(states)}")
    if step is None:
        states = {a: safe_load(p) for a, p in current.items()}
        if len(set(_rounds(states).values())) == 1:
            return states
        transitions = {a: int(s["transitions"]) for a, s in states.items()}
        rejected.append(f"the newest: updates applied {_rounds(states)} at transitions {transitions}")
    raise RuntimeError(f"agent checkpoints of {folder} hold no set from one update round ("
                       + "; ".join(rejected) + "); try again once every agent has saved")


def _load_up(run_dir: Path, require_consistent: bool, device: torch.device, step: int | None = None) -> LoadedTeam:
    from simulator.env import UrbanSearchEnv  # MuJoCo: only an l2c up run's task needs it

    if not (run_dir / "config.toml").exists():
        raise FileNotFoundError(f"{run_dir}/config.toml is missing: not an l2c up run folder")
    saved = load_toml(run_dir / "config.toml")  # l2c up's UpConfig: only its team, task and learning are read here
    learning, _ = split_saved(saved.get("train", {}))  # runs written before the split kept serial fields there
    sim = build(SimConfig, saved_task(saved.get("sim", {})), "sim.")
    team = list(saved.get("team") or sim.agent_names)
    train = build(LearnConfig, learning, "train.")
    folder = run_dir / "checkpoints"
    if require_consistent or step is not None:
        states = team_checkpoints(folder, team, step)
    else:
        states = {a: safe_load(_existing(folder / f"agent-{a}.pt", a)) for a in team}
    transitions = {a: int(s["transitions"]) for a, s in states.items()}

    def make_env(render: bool = False) -> Any:
        return UrbanSearchEnv(dataclasses.replace(sim, render_mode="rgb_array" if render else None))

    with contextlib.closing(make_env()) as env:
        io, learners = _team(env, team, train, device)
    for ag, agent in zip(learners, team, strict=True):
        _load_actor_encoder(ag, states[agent]["learner"])
    return LoadedTeam(TeamPolicy(io, learners), make_env, "up", run_dir, train,
                      min(transitions.values()), {"transitions": transitions, "sim": dataclasses.asdict(sim)})


def _existing(path: Path, agent: str) -> Path:
    if not path.exists():
        raise FileNotFoundError(f"{path} is missing (has agent {agent} saved a checkpoint yet?)")
    return path


def _load_train(checkpoint: Path, run_dir: Path, device: torch.device) -> LoadedTeam:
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
    state = safe_load(Path(checkpoint))
    acting = ("actor", "encoder", "feature_encoder")
    agents = [{k: v for k, v in agent.items() if k in acting} for agent in state["agents"]]
    return save_checkpoint(Path(out), {"config": state["config"], "agents": agents,
                                       "env_step": state["env_step"]})
