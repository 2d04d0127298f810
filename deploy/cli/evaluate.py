"""``l2c eval RUN_DIR_OR_CHECKPOINT``: evaluate a trained team, deterministically, without learning.

Runs the decentralised actors and encoders only (no critic, no exploration noise) on a fixed set of
evaluation episodes whose seeds are disjoint from every training episode's
(``deploy.build.seeds.evaluation_episode_seed``). Reads an ``l2c up`` run folder (config.toml and
checkpoints/agent-<id>.pt) or an ``l2c train`` run folder / checkpoint.pt.

Prints the success rate with its 95% Wilson interval, mean return, final distance, collisions by
kind and episode length, and, as its last line, one JSON object with the same figures.

The task is the one the team trained on, with every ``--sim-*`` flag given replacing its setting
(``deploy.report.evaluation.task_env``): ``--sim-layout-seed N`` evaluates every episode in city N, and
``--cities 0-9`` every city of a list in turn (the same episode seeds in each), with the figures of each city
and pooled over all (one Wilson interval over every episode).

``--message-loss P --message-outage S`` put a lossy link under every messages mode (``agents.link``): each received
message lost with probability P, and all of them for S consecutive steps of each episode, drawn from the episode's
seed (the same episodes lose the same messages in every run); a lost message is zeros, as a live node hears it (or,
for a team trained with ``AgentConfig.message_hold``, the last message heard from that peer). The JSON carries them
as ``link``.
"""

from __future__ import annotations

import json
import logging
import sys
import time
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, ClassVar

import torch

from agents.link import Link
from common.device import DEVICE_NAMES, DeviceName, DeviceUnavailable, resolve_device
from deploy.build.policies import load_team
from deploy.build.team import env_horizon
from deploy.cli.command import Command
from deploy.report import evaluation
from deploy.report.evaluation import MESSAGE_MODES
from simulator.config import SimConfig

log = logging.getLogger("l2c.eval")

POSITIONALS = (("checkpoint", "an l2c up run folder, or an l2c train run folder or checkpoint.pt"),)
"""Positional arguments of this command (cli.py adds them), each also a field of EvalConfig."""


@dataclass
class EvalConfig:
    """Evaluate a trained team: decentralised actors and encoders only."""

    checkpoint: str = ""
    """An l2c up run folder (config.toml + checkpoints/agent-*.pt) or an l2c train run folder / checkpoint.pt."""
    episodes: int = 100
    """Evaluation episodes (>= 1)."""
    seed: int = 1_000_000
    """First index of the evaluation set (the set training's own evaluations use by default)."""
    messages: str = "live"
    """live | zero | shuffle, or several separated by commas (e.g. live,zero): how received messages are treated."""
    video: str = ""
    """Folder for H.264 MP4s of the first --record episodes of each messages mode (empty: no video)."""
    record: int = 1
    """How many episodes to film with --video (>= 1)."""
    analyse_messages: bool = False
    """Also plot each message component against the person's bearing and distance, and probe the messages."""
    out: str = ""
    """Folder for the message analysis PNG (empty: <run folder>/eval)."""
    json_out: str = ""
    """Also write the final JSON object to this file."""
    torch_threads: int = 1
    """torch.set_num_threads for this process (>= 1)."""
    device: DeviceName = "cpu"
    """Where the actors and encoders run: cpu, cuda, or auto (cuda where there is one); any device reads any
    run's checkpoints, whatever device trained it."""
    message_loss: float = 0.0
    """Each received message is lost with this probability, independently per listener, sender and step, on top of
    --messages (0..1; 0: none): the listener hears zeros, as a live node does for a lost message (a team trained with
    message_hold: the last message heard from that peer)."""
    message_outage: int = 0
    """All messages are lost for this many consecutive steps of each episode, from a start step drawn per episode in
    1 .. min(10, the time limit - S) (>= 0; 0: none)."""
    cities: str = ""
    """Evaluate in each of these cities (layout seeds) in turn, --episodes in each on the same episode seeds, and
    report each city and all pooled: e.g. 0-9 or 0,3,7 (0-999 are the held-out cities that training with
    --sim-random-cities never draws). Empty: the policy's own city, or --sim-layout-seed's."""
    sim: SimConfig = field(default_factory=SimConfig)
    """The task: each --sim-* flag given replaces the setting the team was trained with (e.g. --sim-layout-seed N:
    every episode in city N); the others stay the team's own."""
    sim_flags: ClassVar[tuple[str, ...]] = ()
    """The SimConfig fields whose --sim-* flag was given (set on the instance from the command line; not a field,
    so not a flag or a TOML key)."""

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {self.episodes}")
        if self.record < 1:
            raise ValueError(f"record must be >= 1, got {self.record}")
        if self.torch_threads < 1:
            raise ValueError(f"torch_threads must be >= 1, got {self.torch_threads}")
        if self.device not in DEVICE_NAMES:
            raise ValueError(f"device must be one of {', '.join(DEVICE_NAMES)}, got {self.device!r}")
        for mode in self.modes:
            if mode not in MESSAGE_MODES:
                raise ValueError(f"messages={self.messages!r}: each must be one of {', '.join(MESSAGE_MODES)}")
        if self.cities:
            evaluation.parse_cities(self.cities)
        if not 0.0 <= self.message_loss <= 1.0:
            raise ValueError(f"message_loss must be in [0, 1], got {self.message_loss}")
        if self.message_outage < 0:
            raise ValueError(f"message_outage must be >= 0 steps, got {self.message_outage}")

    @property
    def link(self) -> dict[str, float | int]:
        """The link every episode is evaluated through, as the JSON reports it."""
        return {"message_loss": self.message_loss, "message_outage_steps": self.message_outage}

    def links(self, env: Any) -> list[Link]:
        """The link of --message-loss / --message-outage in ``env``'s task (its outages within its time limit)."""
        if self.message_loss == 0 and self.message_outage == 0:
            return []
        return [Link(loss=self.message_loss, outage=self.message_outage, horizon=env_horizon(env))]

    @property
    def modes(self) -> list[str]:
        return [m.strip() for m in self.messages.split(",") if m.strip()]

    @property
    def city_list(self) -> list[int | None]:
        """The cities to evaluate in, one after another ([None]: the task's own)."""
        return list(evaluation.parse_cities(self.cities)) if self.cities else [None]

    def sim_overrides(self) -> dict[str, Any]:
        """The SimConfig fields to replace in the team's task: those whose flag was given, and any other that
        differs from the default (a --config file's). A fixed city (--sim-layout-seed or --cities) turns the
        team's --sim-random-cities off; both together are refused."""
        plain = SimConfig()
        chosen = {f.name: getattr(self.sim, f.name) for f in fields(SimConfig)
                  if f.name in self.sim_flags or getattr(self.sim, f.name) != getattr(plain, f.name)}
        for name in ("message_loss", "message_outage"):
            if name in chosen:
                flag = name.replace("_", "-")
                raise ValueError(f"--sim-{flag} is the link a run trains through; l2c eval measures a link with "
                                 f"--{flag}")
        fixed_city = "layout_seed" in chosen or bool(self.cities)
        if self.cities and "layout_seed" in chosen:
            raise ValueError("--cities and --sim-layout-seed both choose the city: give one")
        if fixed_city and chosen.get("random_cities"):
            raise ValueError("--sim-random-cities draws every episode's city: it cannot go with --sim-layout-seed "
                             "or --cities")
        if fixed_city:
            chosen["random_cities"] = False
        return chosen


def _resolve(config: EvalConfig, given: set[str], from_file_or_preset: bool) -> EvalConfig:
    """Keeps which --sim-* flags were given: only they (and a --config file's) replace the team's settings."""
    config.sim_flags = tuple(sorted(k.split(".", 1)[1] for k in given if k.startswith("sim.")))
    config.sim_overrides()  # refuses a contradiction before anything loads
    return config


def _pct(x: float) -> str:
    return f"{100 * x:.1f}%"


def describe(summary: dict[str, Any], mode: str) -> list[str]:
    lines = [f"messages {mode}: {summary['episodes']} episodes"]
    if "success_rate" in summary:
        lines.append(f"  success        {summary['successes']}/{summary['episodes']} = {_pct(summary['success_rate'])}"
                     f"  (95% Wilson interval {_pct(summary['success_rate_ci95_low'])}"
                     f" - {_pct(summary['success_rate_ci95_high'])})")
    lines.append(f"  return         mean {summary['mean_return']:.2f}  (std {summary['std_return']:.2f})")
    if "mean_final_distance" in summary:
        lines.append(f"  final distance mean {summary['mean_final_distance']:.2f} m, "
                     f"median {summary['median_final_distance']:.2f} m")
    collisions = summary.get("collisions", {})
    kinds = ", ".join(f"{k} {v}" for k, v in collisions.items()) or "none"
    lines.append(f"  collisions     {kinds}  ({_pct(summary['collision_rate'])} of episodes)")
    lines.append(f"  length         mean {summary['mean_length']:.1f} steps")
    if "reasons" in summary:
        lines.append("  outcomes       " + ", ".join(f"{k} {v}" for k, v in summary["reasons"].items()))
    if "messages_lost" in summary:
        lines.append(f"  link           {summary['messages_lost']} messages lost "
                     f"({_pct(summary['messages_lost_share'])} of those sent to a listener)")
    return lines


def _describe_city(city: int, by_mode: dict[str, dict[str, Any]]) -> str:
    parts = []
    for mode, summary in by_mode.items():
        if "success_rate" in summary:
            parts.append(f"{mode} {summary['successes']}/{summary['episodes']} = {_pct(summary['success_rate'])} "
                         f"({_pct(summary['success_rate_ci95_low'])} - {_pct(summary['success_rate_ci95_high'])})")
        else:
            parts.append(f"{mode} return {summary['mean_return']:.2f} over {summary['episodes']} episodes")
    return f"city {city}: " + ", ".join(parts)


def run(config: EvalConfig) -> int:
    torch.set_num_threads(config.torch_threads)
    if not config.checkpoint:
        print("l2c eval: error: a run folder or checkpoint is required: l2c eval RUN_DIR_OR_CHECKPOINT",
              file=sys.stderr)
        return 2
    try:
        overrides = config.sim_overrides()
        device = resolve_device(config.device, "--device")
        team = load_team(config.checkpoint, device=device)
        if overrides and team.source == "train" and not str(team.details.get("env", "")).startswith("simulator"):
            raise ValueError(f"--sim-* flags and --cities set the urban task's settings; this team was trained "
                             f"on {team.details.get('env')}")
        evaluation.check_team_shape(team, overrides)
    except (DeviceUnavailable, FileNotFoundError, ImportError, RuntimeError, ValueError, KeyError) as err:
        print(f"l2c eval: error: {err}", file=sys.stderr)
        return 2
    seeds = evaluation.evaluation_seeds(config.seed, config.episodes)
    # The shuffle pool comes from live episodes right after the evaluation set: disjoint from it and from training.
    pool_seeds = evaluation.evaluation_seeds(config.seed + config.episodes, min(config.episodes, 20))
    cities = config.city_list
    where = f" in each of {len(cities)} cities ({config.cities})" if config.cities else ""
    print(f"l2c eval {config.checkpoint}: l2c {team.source} checkpoint after {team.env_steps:,} env steps; "
          f"{config.episodes} episodes{where}, seeds {seeds[0]}, {seeds[1] if len(seeds) > 1 else ''}..."
          + (f"; task settings {overrides}" if overrides else ""))
    if config.message_loss or config.message_outage:
        print(f"link: each message lost with probability {config.message_loss:g}"
              + (f", all of them for {config.message_outage} steps of each episode" if config.message_outage else "")
              + " (zeros, as a live node hears a lost message)")
    film = bool(config.video)
    out_dir = Path(config.out) if config.out else team.run_dir / "eval"
    results: dict[str, list[evaluation.EpisodeResult]] = {mode: [] for mode in config.modes}
    videos: list[str] = []
    recorder = None
    if config.analyse_messages and "live" in config.modes:
        from deploy.report.messages import MessageRecorder

        recorder = MessageRecorder()
    started = time.monotonic()
    for c, city in enumerate(cities):
        city_overrides = overrides if city is None else {**overrides, "layout_seed": city}
        env = evaluation.task_env(team, city_overrides, render=film or config.analyse_messages)
        try:
            for mode in config.modes:
                pool = evaluation.record_pool(env, team.policy, pool_seeds) if mode == "shuffle" else None
                filmed = config.record if film and c == 0 else 0
                for k, seed in enumerate(seeds):
                    observers = []
                    if k < filmed:
                        from deploy.report.video import EpisodeFilm

                        name = f"eval-{mode}-{k:03d}-seed{seed}" + ("" if city is None else f"-city{city}")
                        path = Path(config.video) / f"{name}.mp4"
                        film_k = EpisodeFilm(path, team.policy.names, [s.message_dim for s in team.policy.specs],
                                             mode)
                        observers.append(film_k)
                    if recorder is not None and mode == "live":
                        observers.append(recorder)
                    observer = (lambda env_, rec, obs=observers: [o(env_, rec) for o in obs]) if observers else None
                    results[mode] += evaluation.evaluate(env, team.policy, [seed], mode, observer=observer, pool=pool,
                                                         links=config.links(env))
                    if k < filmed:
                        film_k.close()
                        videos.append(str(path))
        finally:
            if hasattr(env, "close"):
                env.close()
        if city is not None:
            print(_describe_city(city, {m: evaluation.summarize([r for r in rs if r.layout_seed == city])
                                        for m, rs in results.items()}))
    by_mode: dict[str, dict[str, Any]] = {}
    for mode in config.modes:
        summary = evaluation.summarize_by_city(results[mode]) if config.cities else evaluation.summarize(results[mode])
        if recorder is not None and mode == "live":
            from deploy.report.messages import analyse

            labels = [f"{n} m{c}" for n, s in zip(team.policy.names, team.policy.specs, strict=True)
                      for c in range(s.message_dim)]
            summary.update(analyse(recorder, labels, out_dir / "messages.png"))
        by_mode[mode] = summary
        for line in describe(summary, mode if not config.cities else f"{mode}, pooled over {len(cities)} cities"):
            print(line)
        if "message_analysis_png" in summary:
            from deploy.report.messages import probe_lines

            for text in probe_lines(summary):
                print(f"  {text}")
    first = by_mode[config.modes[0]]
    layouts = sorted({r.layout_seed for rs in results.values() for r in rs if r.layout_seed is not None})
    line = {"command": "eval", "checkpoint": config.checkpoint, "source": team.source, "env_steps": team.env_steps,
            "messages": config.modes[0], "seed": config.seed, "seconds": round(time.monotonic() - started, 2),
            **first, "by_messages": by_mode, "link": config.link, "videos": videos, "sim_overrides": overrides,
            "cities": [c for c in cities if c is not None], "layout_seeds": layouts}
    if config.json_out:
        Path(config.json_out).parent.mkdir(parents=True, exist_ok=True)
        Path(config.json_out).write_text(json.dumps(line, indent=2) + "\n")
    print(json.dumps(line))
    return 0


COMMAND = Command(config=EvalConfig, run=run, positionals=POSITIONALS, resolve=_resolve)
"""What `l2c eval` is to the CLI."""
