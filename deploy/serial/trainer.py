"""One-process trainer: the pure agent and critic pieces run in the order a bus would run them.

``SerialTrainer`` wraps any PettingZoo ``ParallelEnv`` whose agents have Box observations
(uint8 image (C,H,W) and/or float vector, or a Dict {"image": ..., "state": ...}) and Box
actions (possibly of shape (0,)), and adds the message channel on top of it: the message part
of agent j's extended action at step t is part of every other agent's observation at t+1
(zeros at the start of an episode; ``agents.messages``), through the task's link and, while training, the message
dropout (``agents.link``, drawn from each episode's reset seed as every agent node draws it).

Everything is built by ``deploy.build.roles`` and every update round is ``critic.rounds`` plus the
agents' ``round_actions`` / ``apply_q_gradient``, exactly as the critic and agent nodes run
them over the bus (``tests/test_distributed_equivalence.py``). Settings: ``deploy.serial.config`` (the run) and
``deploy.build.learn_config`` (the learning, in ``config.train``); env: ``deploy.build.env_adapter``; figures:
``deploy.report.metrics``. The trainer owns its training and evaluation envs: ``close()`` (or a ``with`` block)
closes both.

Checkpoints hold all networks, optimisers, schedules, replay, image buffers, counters and RNG
states; the environment itself is not checkpointed, so a resumed run starts a new episode.

Overlapped learning (``SerialRun.overlap_learning``, ``overlaps``): with the actors trained at the critic the agents
act with the weights last sent to them, so the next action does not wait for the update rounds just begun. On a task
whose agents observe images (their renders and encodings are what there is to hide) ``train`` then hands each step's
critic side (storing the transition in the replay and the input statistics, then the step's update rounds) to a
worker thread, in order, while this thread acts, steps and renders the env and encodes the images of the next steps
(MuJoCo's GL context stays on the thread that made it), up to ``OVERLAP_DEPTH`` steps ahead. The critic side sees the
same operations in the same order as in the plain loop, the acting side touches nothing of it, and the two draw from
generators of their own (the agents'; the trainer's and the critic's), so the run is the plain one, number for
number. Before a sending of weights, a log row, an evaluation, a checkpoint and the last step the loop waits for the
worker (``settle``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import random
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from agents.link import Link, dropout
from common.checkpoint import load_checkpoint, save_checkpoint
from common.device import resolve_device
from common.schedules import sync_due
from common.tally import EpisodeTally, MetricMeans
from critic.rounds import UpdateCredit, critic_round, local_round, sample_batch
from deploy.build import roles, seeds
from deploy.build.env_adapter import describe_agent, make_env_factory
from deploy.build.team import TeamChannel, TeamPolicy, env_horizon, task_link
from deploy.report import evaluation
from deploy.report.metrics import EpisodeLog, MetricsWriter
from deploy.serial.config import SerialConfig
from protocol.codec import wire_rounded

SOURCE = "train"
"""The ``source`` column of this trainer's rows in metrics.csv."""


OVERLAP_DEPTH = 8
"""Steps whose critic side may be queued or running on the worker thread at once: how far the env steps may run
ahead of the update rounds (a few absorb the jitter of a busy machine; a sending of weights drains them anyway)."""


@dataclass
class _QueuedStep:
    """A step whose critic side was handed to the worker thread: its job (the stores, then the update rounds, whose
    metrics it returns) and the metrics of the encoders' updates, which ran on the loop's thread."""

    job: Future
    encoder_metrics: dict[str, float]


class _Backlog:
    """What the critic side has not done yet: the steps handed to the worker thread (oldest first) and the stores of
    the step being collected."""

    def __init__(self) -> None:
        self.executor: ThreadPoolExecutor | None = None  # made on the first overlapped step; close() ends it
        self.steps: deque[_QueuedStep] = deque()
        self.unstored: list[Callable[[], None]] = []

    def submit(self, job: Callable[..., list[dict[str, float]]], *args: Any) -> _QueuedStep:
        if self.executor is None:
            self.executor = ThreadPoolExecutor(1, thread_name_prefix="l2c-update")
        queued = _QueuedStep(self.executor.submit(job, *args), {})
        self.steps.append(queued)
        return queued

    def close(self) -> None:
        """Wait for the steps still running (an error there is no reason not to close), then end the thread."""
        for queued in self.steps:
            queued.job.exception()
        self.steps.clear()
        if self.executor is not None:
            self.executor.shutdown(wait=True)
            self.executor = None


class SerialTrainer:
    """Runs environment, agents and critic in one process (see module docstring)."""

    def __init__(self, config: SerialConfig, env_fn: Callable[[], Any] | None = None) -> None:
        self.config = c = config
        torch.set_num_threads(c.train.torch_threads)
        self.device = resolve_device(c.train.device, "--train-device")  # before the env: a bad flag fails fast
        self.env_fn = env_fn or make_env_factory(c.env, c.env_kwargs)
        self._envs = contextlib.ExitStack()  # the training env, and the evaluation env once made: close() closes both
        self.env = self._open_env()
        self.eval_env: Any = None
        self._backlog = _Backlog()
        try:
            self._build(c)
        except BaseException:
            self.close()
            raise

    def _open_env(self) -> Any:
        env = self.env_fn()
        if hasattr(env, "close"):
            self._envs.enter_context(contextlib.closing(env))
        return env

    def close(self) -> None:
        """Wait for update rounds still running, end the worker thread, close the training and evaluation envs."""
        try:
            self._backlog.close()
        finally:
            self._envs.close()

    def __enter__(self) -> SerialTrainer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _build(self, config: SerialConfig) -> None:
        c = config.train
        self.names = list(self.env.possible_agents)
        self.io = [describe_agent(n, self.env.observation_space(n), self.env.action_space(n))
                   for n in self.names]
        self.specs = [roles.agent_layout(c, self.names, io.name, io.vector_dim, io.image_shape, io.action_dim)
                      for io in self.io]
        self.agents = [roles.agent_learner(c, self.names, s, self.device) for s in self.specs]
        self.team = TeamPolicy(self.io, self.agents)   # the message channel and env wiring
        self._channel: TeamChannel | None = None
        """The current training episode's message channel (``links``)."""
        self.critic, self.replay = roles.make_critic(c, self.specs, self.device)
        # Actors trained at the critic: its copies learn, the agents act with the weights last sent to them.
        self.copies = (roles.actor_copies(c, self.names, self.specs, self.device)
                       if c.actors_learn_at == "critic" else [])
        self.rng = np.random.default_rng(seeds.sampling_seed(c.seed))
        torch.manual_seed(c.seed)
        random.seed(c.seed)
        self.env_step = 0
        self.episode = 0
        self.credit = UpdateCredit(c.learning_starts, c.updates_per_step)
        self.run_dir = Path(config.run_dir)
        self.history: list[dict[str, float]] = []   # evaluation results
        self.tally = EpisodeTally()
        self._obs: list[np.ndarray] | None = None
        # With task-shaped features: the number (``ImageBuffer.added``) of the image each replay frame's features
        # were made from (every stored observation adds one image to each camera agent's buffer); else None.
        self.frame_images = (np.full(self.replay.capacity, -1, np.int64)
                             if c.feature_gradient_weight > 0 and self._camera_images else None)

    @property
    def _camera_images(self) -> list[Any]:
        """The camera agents' image buffers."""
        return [ag.image_buffer for ag in self.agents if ag.image_buffer is not None]

    @property
    def overlaps(self) -> bool:
        """Whether ``train`` runs update rounds beside the next env steps (see the module docstring): only where the
        acting agents' weights change at sendings alone (the actors trained at the critic), an agent observes images
        (the renders and encodings are what there is to hide: a vector env's step is too short to pay for the
        thread) and no update reads the images (``feature_gradient_weight`` 0, which LearnConfig allows only with the
        actors at the agents); else (or with ``overlap_learning`` off) one after the other."""
        return (self.config.overlap_learning and bool(self.copies) and bool(self._camera_images)
                and self.frame_images is None)

    @property
    def links(self) -> list[Link]:
        """What the training episodes' channel loses: the task's link and the training-only message dropout
        (``agents.link``), drawn from each episode's reset seed as the agent nodes draw them."""
        return [task_link(self.env), dropout(self.config.train.message_dropout, env_horizon(self.env))]

    # ------------------------------------------------------------ env helpers
    def _env_step(self, env: Any, actions: list[np.ndarray]):
        env_actions, messages = self.team.split(actions, env.agents)
        raw, rew, term, trunc, infos = env.step(env_actions)
        first = next(iter(infos.values()), {})  # "team_reward" where the task pays each agent its own (reward_split)
        own = [float(rew[a]) for a in self.names] if "team_reward" in first else None
        reward = float(first["team_reward"]) if own is not None else float(np.mean(list(rew.values()))) if rew else 0.0
        terminated = any(bool(v) for v in term.values())
        truncated = any(bool(v) for v in trunc.values()) or not env.agents
        success = any(bool(inf.get("success", False)) for inf in infos.values())
        reason = next((inf["reason"] for inf in infos.values() if inf.get("reason")), None)  # for episodes.csv
        return raw, messages, (reward, own), terminated, truncated, success, reason

    def _reset(self) -> None:
        reset_seed = seeds.episode_seed(self.config.train.seed, self.episode)
        raw, _ = self.env.reset(seed=reset_seed)
        self._channel = self.team.channel(reset_seed, self.links)
        self._obs = first = self.team.observe(raw, self._channel.start(), store_images=True)
        image = self._image_number()

        def store() -> None:
            self.replay.start_episode(first)
            self._frame_written(image)
            self._critic_observes(first)

        self._critic_side(store)
        self.tally.start()

    def _critic_side(self, store: Callable[[], None]) -> None:
        """``store``: what the critic's side keeps of the step being collected (replay frame, input statistics), kept
        until the step's critic side runs, here (``_store``) or on the worker thread."""
        self._backlog.unstored.append(store)

    def _store(self) -> None:
        stores, self._backlog.unstored = self._backlog.unstored, []
        for store in stores:
            store()

    # ------------------------------------------------------------------ steps
    def collect_step(self) -> dict[str, float] | None:
        """One env step with exploration; stores the transition. Returns episode stats at end."""
        self._check_settled("collect_step")
        episode = self._collect()
        self._store()
        return episode

    def _collect(self) -> dict[str, float] | None:
        """``collect_step`` but the stores, which wait in the backlog (``_Backlog.unstored``)."""
        if self._obs is None:
            self._reset()
        acted_on = None
        if self.env_step < self.config.train.learning_starts:
            actions = [ag.random_action() for ag in self.agents]
        else:
            actions = [ag.act(o, self.env_step, explore=True)
                       for ag, o in zip(self.agents, self._obs, strict=True)]
            acted_on = self._obs
        raw, messages, (reward, own), terminated, truncated, success, reason = self._env_step(self.env, actions)
        next_obs = self.team.observe(raw, self._channel.hear(messages), self._obs, store_images=True)
        image = self._image_number()

        def store() -> None:
            if acted_on is not None:
                for copy, o in zip(self.copies, acted_on, strict=False):
                    copy.observe_for_norm(o)  # what the agent's own actor would have taken into its statistics
            self.replay.add(actions, reward, terminated, next_obs, agent_rewards=own)
            self._frame_written(image)
            self._critic_observes(next_obs)

        self._critic_side(store)
        self._obs = next_obs
        self.env_step += 1
        finished = self.tally.step(reward, terminated or truncated, success, reason=reason)
        if finished is not None:
            stats = {"episode": float(self.episode), "return": finished.ret, "length": float(finished.length),
                     "success": float(finished.success)}
            self.episode += 1
            self._obs = None
            return stats
        return None

    def _critic_observes(self, observations: list[np.ndarray]) -> None:
        """What the critic does with every observation it stores: its input statistics, of the observations as
        the agents send them (``AgentLayout.as_stored``; the rounded parts' statistics go unused, the mask leaves
        them out, but a checkpoint holds them). (Its actor copies take in only what the agents act on, in
        ``collect_step``, as the agents' own actors do.)"""
        dtype = self.config.train.feature_dtype
        self.critic.observe([spec.as_stored(o, dtype)[None] for spec, o in zip(self.specs, observations, strict=True)])

    def _image_number(self) -> int:
        """The number of the newest image in the first camera agent's buffer (-1 without task-shaped features)."""
        return self._camera_images[0].added - 1 if self.frame_images is not None else -1

    def _frame_written(self, image: int) -> None:
        if self.frame_images is not None:
            self.frame_images[self.replay.open_frame(0)] = image

    def _feature_round(self, batch: Any, observation_gradients: list[torch.Tensor]) -> dict[str, float]:
        """Each camera agent's encoder step down the TD loss (``feature_gradient_weight``), on the images it still
        holds of the batch's steps (at most ``encoder_batch`` of them)."""
        m: dict[str, float] = {}
        numbers = self.frame_images[batch.index]
        for ag, grad in zip(self.agents, observation_gradients, strict=True):
            if ag.image_buffer is None:
                continue
            images, held = ag.image_buffer.by_number(numbers)
            n = min(len(images), ag.config.encoder_batch)
            start = ag.spec.vector_dim
            dl_df = self._wire(grad[torch.from_numpy(held)][:n, start:start + ag.spec.image_feature_dim])
            step = ag.feature_gradient_step(images[:n], dl_df, self.config.train.feature_gradient_weight)
            m.update({f"agent/{ag.spec.name}/{k}": v for k, v in step.items()})
            m[f"agent/{ag.spec.name}/feature_gradient_rows"] = float(n)
        return m

    def update_round(self) -> dict[str, float]:
        """One critic update and, on its cadence, the actor round (``critic.rounds``).

        Actions and Q-gradients are rounded as the wire would round them (``update_wire_dtype``),
        so that this trainer learns what the distributed roles learn."""
        batch = sample_batch(self.replay, self.config.train.critic, self.rng, [copy.spec for copy in self.copies])
        if self.copies:  # the whole round at the critic: nothing crosses a wire, nothing is rounded
            critic_metrics, actor_metrics = local_round(self.critic, batch, self.copies)
            m = {f"critic/{k}": v for k, v in critic_metrics.items()}
            for ag, metrics in zip(self.agents, actor_metrics, strict=True):
                m.update({f"agent/{ag.spec.name}/{k}": v for k, v in metrics.items()})
            return m
        want = self.critic.next_update_has_actor_round()
        obs = [torch.from_numpy(x) for x in batch.obs]
        replies = [ag.round_actions(torch.from_numpy(batch.next_obs[i]), obs[i] if want else None)
                   for i, ag in enumerate(self.agents)]
        shaped = self.frame_images is not None and want
        observation_gradients: list[torch.Tensor] | None = [] if shaped else None
        critic_metrics, grads = critic_round(self.critic, batch, [self._wire(t) for t, _ in replies],
                                             [self._wire(p) for _, p in replies] if want else None,
                                             observation_gradients)
        m = {f"critic/{k}": v for k, v in critic_metrics.items()}
        if grads is not None:
            for i, ag in enumerate(self.agents):
                m.update({f"agent/{ag.spec.name}/{k}": v
                          for k, v in ag.apply_q_gradient(obs[i], self._wire(grads[i])).items()})
            if observation_gradients:
                m.update(self._feature_round(batch, observation_gradients))
        return m

    def _wire(self, values: torch.Tensor) -> torch.Tensor:
        """``values`` as the receiving role decodes them (float32; rounded through float16 if the wire is)."""
        return torch.from_numpy(wire_rounded(values.detach().numpy(), self.config.train.update_wire_dtype))

    def encoder_round(self, step: int) -> dict[str, float]:
        """The autoencoder updates each agent's schedule calls for at env step ``step``."""
        m = {}
        for ag in self.agents:
            for k, v in ag.scheduled_encoder_steps(step, self.config.train.encoder_every).items():
                m[f"agent/{ag.spec.name}/{k}"] = v
        return m

    def learn_step(self, step: int) -> dict[str, float]:
        """Everything learned after env step ``step``: the update rounds its credit pays for
        (update-to-data ratio), then the encoders' scheduled updates. Returns their metrics."""
        self._check_settled("learn_step")
        return self._learn(step, self.credit.rounds_after(step))

    def _check_settled(self, what: str) -> None:
        if self._backlog.steps or self._backlog.unstored:
            raise RuntimeError(f"{what} while steps' critic side waits for the worker thread: settle() first")

    def _learn(self, step: int, rounds: int) -> dict[str, float]:
        means = MetricMeans()
        for _ in range(rounds):
            means.add(self.update_round())
        if self._sync_due(step):
            self.sync_actors()
        means.add(self.encoder_round(step))
        return means.pop()

    def _sync_due(self, step: int) -> bool:
        return bool(self.copies) and sync_due(step, self.config.train.learning_starts,
                                              self.config.train.actor_sync_every)

    def _critic_side_job(self, stores: list[Callable[[], None]], rounds: int) -> list[dict[str, float]]:
        """A step's critic side, on the worker thread: its stores, then its update rounds (their metrics)."""
        for store in stores:
            store()
        return [self.update_round() for _ in range(rounds)]

    def advance(self, leave_running: bool = False) -> tuple[dict[str, float] | None, list[dict[str, float]]]:
        """One env step (``collect_step``) and the learning after it (``learn_step``): (the episode's stats if it
        ended, the learning metrics of the steps finished since the last call, oldest first).

        With ``leave_running`` and ``overlaps``, unless the step sends the actors' weights, the step's critic side
        (its stores, then its update rounds) goes to the worker thread behind those of earlier steps, the encoders'
        scheduled updates run here meanwhile (they share nothing with it), and the call returns once at most
        ``OVERLAP_DEPTH`` steps are left there; the next calls collect beside them. Else it first waits for them
        (``settle``). The numbers are those of ``collect_step`` and ``learn_step`` one after the other."""
        episode = self._collect()
        step = self.env_step
        rounds = self.credit.rounds_after(step)
        if not (leave_running and self.overlaps and rounds and not self._sync_due(step)):
            finished = self.settle()
            self._store()
            finished.append(self._learn(step, rounds))
            return episode, finished
        stores, self._backlog.unstored = self._backlog.unstored, []
        queued = self._backlog.submit(self._critic_side_job, stores, rounds)
        queued.encoder_metrics = self.encoder_round(step)
        return episode, self._finished(depth=OVERLAP_DEPTH)

    def settle(self) -> list[dict[str, float]]:
        """Wait for the steps whose critic side ``advance`` left to the worker thread; their learning metrics, oldest
        first (empty if none was left)."""
        return self._finished(depth=0)

    def _finished(self, depth: int) -> list[dict[str, float]]:
        """The metrics of the queued steps that are done, oldest first, after waiting for the oldest until at most
        ``depth`` are left."""
        out = []
        steps = self._backlog.steps
        while steps and (steps[0].job.done() or len(steps) > depth):
            queued = steps[0]
            try:
                rounds = queued.job.result()
            finally:  # an interrupted wait leaves it queued: it still runs
                if queued.job.done():
                    steps.popleft()
            means = MetricMeans()
            for metrics in rounds:
                means.add(metrics)
            means.add(queued.encoder_metrics)
            out.append(means.pop())
        return out

    def _settle_after_an_error(self) -> None:
        """After an error or an interrupt on this thread: let the queued steps' critic side run, then store what was
        collected since (their metrics go), so that the state (the checkpoint l2c train saves next) is that of whole
        steps, as in the plain loop."""
        while self._backlog.steps:
            with contextlib.suppress(Exception):
                self.settle()
        self._store()

    def sync_actors(self) -> None:
        """The agents act from now on with their critic copies' weights, as the wire carries them."""
        for ag, copy in zip(self.agents, self.copies, strict=True):
            ag.load_actor_weights(wire_rounded(copy.actor_weights(), self.config.train.update_wire_dtype))

    # --------------------------------------------------------------- evaluation
    def evaluate(self, episodes: int | None = None, seed: int | None = None,
                 zero_messages: bool = False) -> dict[str, float]:
        """Deterministic policy on the fixed evaluation set (deploy.report.evaluation); messages optionally
        zeroed. success_rate (with its 95% Wilson interval) only where the env reports success."""
        c = self.config
        episodes = episodes or c.eval_episodes
        seed = c.eval_seed if seed is None else seed
        if self.eval_env is None:
            self.eval_env = self._open_env()
        cities = evaluation.parse_cities(c.eval_cities) if c.eval_cities else ()
        results = evaluation.evaluate(self.eval_env, self.team,
                                      evaluation.evaluation_seeds(seed, episodes),
                                      "zero" if zero_messages else "live", cities=cities)
        s = evaluation.summarize(results)
        keys = ("success_rate", "success_rate_ci95_low", "success_rate_ci95_high", "mean_return",
                "mean_length", "mean_final_distance", "collision_rate")
        return {k: float(s[k]) for k in keys if k in s}

    def _eval_metrics(self) -> dict[str, float]:
        e = self.evaluate()
        out = {f"eval/{k}": v for k, v in e.items()}
        if self.config.eval_zero_messages and self.specs[0].message_dim > 0:
            z = self.evaluate(zero_messages=True)
            out.update({f"eval_zero_messages/{k}": v for k, v in z.items()})
        out["env_step"] = float(self.env_step)
        self.history.append(out)
        return out

    # ------------------------------------------------------------------ state
    def checkpoint_path(self) -> Path:
        return self.run_dir / "checkpoint.pt"

    def state_dict(self) -> dict:
        self._check_settled("state_dict")
        return {"config": dataclasses.asdict(self.config),
                "agents": [ag.state_dict() for ag in self.agents],
                **({"actor_copies": [copy.state_dict() for copy in self.copies]} if self.copies else {}),
                "critic": self.critic.state_dict(), "replay": self.replay.state_dict(),
                "rng": self.rng.bit_generator.state, "torch_rng": torch.get_rng_state(),
                "py_rng": random.getstate(), "env_step": self.env_step, "episode": self.episode,
                "update_credit": self.credit.credit, "history": self.history,
                **({"frame_images": self.frame_images} if self.frame_images is not None else {})}

    def load_state_dict(self, s: dict) -> None:
        for ag, st in zip(self.agents, s["agents"], strict=True):
            ag.load_state_dict(st)
        for copy, st in zip(self.copies, s.get("actor_copies", []), strict=True):
            copy.load_state_dict(st)
        self.critic.load_state_dict(s["critic"])
        self.replay.load_state_dict(s["replay"])
        self.rng.bit_generator.state = s["rng"]
        torch.set_rng_state(s["torch_rng"])
        random.setstate(s["py_rng"])
        self.env_step, self.episode = int(s["env_step"]), int(s["episode"])
        self.credit.credit = float(s["update_credit"])
        self.history = list(s["history"])
        if self.frame_images is not None and "frame_images" in s:  # else no stored frame knows its image yet
            self.frame_images[:] = s["frame_images"]
        self._obs = None

    def save_checkpoint(self, path: Path | None = None) -> Path:
        return save_checkpoint(path or self.checkpoint_path(), self.state_dict())

    def load_checkpoint(self, path: Path | None = None) -> None:
        self.load_state_dict(load_checkpoint(path or self.checkpoint_path()))

    # --------------------------------------------------------------------- loop
    def train(self, callback: Callable[[SerialTrainer, dict], None] | None = None
              ) -> list[dict[str, float]]:
        """Run until config.total_steps env steps; returns the evaluation history."""
        c = self.config
        if c.resume and self.checkpoint_path().exists():
            self.load_checkpoint()
        writer = MetricsWriter(self.run_dir)
        episodes = EpisodeLog(self.run_dir)
        means = MetricMeans()
        progress = _Progress(c.total_steps, self.env_step) if c.progress else None
        started, started_step = time.monotonic(), self.env_step
        try:
            while self.env_step < c.total_steps:
                # What reads the step's learning (a log row, an evaluation, a checkpoint, the end) waits for it.
                ep, learned = self.advance(leave_running=not self._settles_at(self.env_step + 1))
                step = self.env_step
                if ep is not None and self.tally.last is not None:
                    episodes.write(step, int(ep["episode"]), self.tally.last)
                for metrics in learned:
                    means.add(metrics)
                if step % c.log_every == 0:
                    logged = means.pop()
                    for ag in self.agents:
                        logged.update({f"agent/{ag.spec.name}/{k}": v
                                       for k, v in ag.feature_drift().items()})
                        s_act, s_msg = ag.noise_std(step)
                        logged[f"agent/{ag.spec.name}/noise_std"] = s_act
                        logged[f"agent/{ag.spec.name}/message_noise_std"] = s_msg
                    logged.update({f"train/{k}": v for k, v in self.tally.means().items()})
                    logged["train/env_steps_per_s"] = (step - started_step) / max(time.monotonic() - started, 1e-9)
                    writer.write(step, SOURCE, logged)
                ev = None
                if c.eval_every and step % c.eval_every == 0:
                    ev = self._eval_metrics()
                    writer.write(step, SOURCE, ev)
                    if callback is not None:
                        callback(self, ev)
                if c.checkpoint_every and step % c.checkpoint_every == 0:
                    self.save_checkpoint()
                if progress is not None:
                    progress.update(step, self.tally, ev)
            self.save_checkpoint()
        finally:
            self._settle_after_an_error()
            writer.close()
            episodes.close()
            if progress is not None:
                progress.close()
        return self.history

    def _settles_at(self, step: int) -> bool:
        """Whether env step ``step``'s learning must be done before the next step (it is logged, evaluated,
        checkpointed or the last)."""
        c = self.config
        return (step % c.log_every == 0 or (c.eval_every > 0 and step % c.eval_every == 0)
                or (c.checkpoint_every > 0 and step % c.checkpoint_every == 0) or step >= c.total_steps)


class _Progress:
    """rich progress bar with recent success/return and the last evaluation."""

    def __init__(self, total: int, start: int) -> None:
        import rich.progress as rp

        self.p = rp.Progress(rp.TextColumn("[bold]train"), rp.BarColumn(),
                             rp.MofNCompleteColumn(), rp.TimeRemainingColumn(),
                             rp.TextColumn("{task.fields[info]}"))
        self.task = self.p.add_task("train", total=total, completed=start, info="")
        self.p.start()
        self.last_eval = ""

    def update(self, step: int, tally: EpisodeTally, ev: dict | None) -> None:
        if ev is not None:
            self.last_eval = (f"eval success {ev['eval/success_rate']:.0%}" if "eval/success_rate" in ev
                              else f"eval return {ev['eval/mean_return']:.2f}")
        if step % 100 and ev is None:
            return
        info = self.last_eval
        recent = tally.means()
        if recent:
            info = f"return {recent['episode_return']:7.2f} success {recent['success_rate']:4.0%}  {self.last_eval}"
        self.p.update(self.task, completed=step, info=info)

    def close(self) -> None:
        self.p.stop()


def first_step_reaching(history: list[dict[str, float]], key: str, level: float) -> float:
    """The env step of the first evaluation where ``key`` >= level (nan if never)."""
    for h in history:
        if h.get(key, -math.inf) >= level:
            return h["env_step"]
    return math.nan
