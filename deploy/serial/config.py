"""The serial run's settings (``l2c train``): its env, budget, evaluation, logging and run folder, with the
learning settings every role shares in ``train`` (``deploy.build.learn_config.LearnConfig``)."""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field, fields
from typing import Any

from deploy.build.learn_config import LearnConfig, check_reward_split, preset, split_saved, written_before_the_split


def _check(config: object, cond: bool, name: str, why: str) -> None:
    if not cond:
        raise ValueError(f"{type(config).__name__}.{name}={getattr(config, name)!r}: {why}")


@dataclass
class SerialRun:
    """What a serial run trains on and how it is measured (``l2c train``'s and every run of ``l2c sweep``)."""

    env: str = "simulator:parallel_env"
    """Environment factory as 'module:function' returning a PettingZoo ParallelEnv."""

    env_kwargs: str = "{}"
    """Keyword arguments of the environment factory, as a JSON object string ({} for the bundled task: the
    camera task with the shaped reward, as l2c up; '{"observation": "ground_truth"}' is the vector stand-in)."""

    total_steps: int = 100_000
    """Environment steps to train for (>= 1)."""

    eval_every: int = 5_000
    """Evaluate the deterministic policy every this many env steps (0 disables)."""

    eval_episodes: int = 100
    """Evaluation episodes, the same fixed set each time (seeds from deploy.build.seeds.evaluation_episode_seed,
    >= 1)."""

    eval_seed: int = 1_000_000
    """First index of the evaluation set (odd reset seeds, disjoint from every training episode's)."""

    eval_zero_messages: bool = True
    """Also evaluate with every received message replaced by zeros (does the message matter?)."""

    eval_cities: str = ""
    """Spread each evaluation's episodes over these cities (layout seeds), episode k in the k-th in turn: e.g.
    1-10, or 0,3,7 (0-999 are the held-out cities that random_cities never trains in; needs "random_cities":
    true in env_kwargs). Each is shown as l2c eval --sim-layout-seed N shows it. Empty: the task's own cities."""

    log_every: int = 1_000
    """Write averaged update metrics every this many env steps (>= 1)."""

    checkpoint_every: int = 25_000
    """Save a checkpoint every this many env steps, and at the end (0: only at the end)."""

    overlap_learning: bool = True
    """Run each step's update rounds on a second thread while the next env steps, their rendering and the encoding
    of their images run, where that changes no number and there are images to hide: with the actors trained at the
    critic (actors_learn_at = critic: the agents act with weights sent every actor_sync_every transitions), an agent
    observing images and no update reading them (feature_gradient_weight 0). Elsewhere, or off, the steps run one
    after the other. Off where only one core is free."""

    def __post_init__(self) -> None:
        _check(self, ":" in self.env, "env", "must be 'module:function'")
        try:
            kw = json.loads(self.env_kwargs)
        except json.JSONDecodeError as e:
            raise ValueError(f"{type(self).__name__}.env_kwargs={self.env_kwargs!r}: not JSON ({e})") from e
        _check(self, isinstance(kw, dict), "env_kwargs", "must be a JSON object")
        if self.eval_cities:
            from deploy.report.evaluation import parse_cities  # numpy only; refuses a bad list by name

            parse_cities(self.eval_cities)
            _check(self, kw.get("random_cities") is True, "eval_cities",
                   'needs "random_cities": true in env_kwargs (an env that shows one city cannot show another)')
        _check(self, self.total_steps >= 1, "total_steps", "must be >= 1")
        _check(self, self.eval_every >= 0, "eval_every", "must be >= 0")
        _check(self, self.eval_episodes >= 1, "eval_episodes", "must be >= 1")
        _check(self, self.log_every >= 1, "log_every", "must be >= 1")
        _check(self, self.checkpoint_every >= 0, "checkpoint_every", "must be >= 0")


@dataclass
class SerialConfig(SerialRun):
    """A serial training run: env, loop cadences, evaluation, logging, checkpoints, and the learning settings."""

    run_dir: str = "runs/train"
    """Directory for config.toml, metrics.csv, TensorBoard events, checkpoint.pt and report/."""

    resume: bool = False
    """Resume from run_dir/checkpoint.pt if it exists."""

    progress: bool = True
    """Show a rich progress display."""

    train: LearnConfig = field(default_factory=LearnConfig)
    """Learning settings (the same as l2c up's, agent's and critic's --train-*)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        check_reward_split(self.train, json.loads(self.env_kwargs).get("reward_split", "team"))


def read_serial_file(values: dict[str, Any]) -> dict[str, Any]:
    """``l2c train``'s ``--config`` file as it would be written now: a config.toml written before 2026-12-20 was the
    flat ``TrainConfig``, the learning settings beside the run's fields; they move under [train] (a key of neither
    kind goes there too, and is refused there by name)."""
    if "train" in values or not written_before_the_split(values):
        return values
    logging.getLogger("l2c").info("--config: a flat l2c train config written before 2026-12-20; read with its "
                                  "learning settings under [train]")
    learning, run = split_saved(values)
    return {**run, "train": learning}


def serial_preset(name: str, **overrides: Any) -> SerialConfig:
    """A serial run whose learning settings are preset ``name``'s (``deploy.build.learn_config.preset``). Each
    override names a field of the run (env, total_steps, run_dir, ...) or of the learning settings (seed,
    actors_learn_at, ...; ``agent={...}`` / ``critic={...}`` update the sub-configs key by key)."""
    run_fields = {f.name for f in fields(SerialConfig)} - {"train"}
    run = {k: v for k, v in overrides.items() if k in run_fields}
    learning = {k: v for k, v in overrides.items() if k not in run_fields}
    return SerialConfig(**run, train=preset(name, **learning))
