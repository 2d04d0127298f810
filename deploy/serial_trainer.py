"""One-process trainer: the pure agent and critic pieces run in the order a bus would run them.

``SerialTrainer`` wraps any PettingZoo ``ParallelEnv`` whose agents have Box observations
(uint8 image (C,H,W) and/or float vector, or a Dict {"image": ..., "state": ...}) and Box
actions (possibly of shape (0,)), and adds the message channel on top of it: the message part
of agent j's extended action at step t is part of every other agent's observation at t+1
(zeros at the start of an episode).

One update round (the same calls a critic node and agent nodes will make over the bus):
    batch = replay.sample(M)                                  # critic
    a'_i = agent_i.target_actions(o'_i); mu_i = agent_i.policy_actions(o_i)   # agents
    critic.update(o, a, r, discount, o', a')                 # critic: TD step
    if critic.wants_actor_update():
        dq_da = critic.action_gradients(o, a, mu)             # critic
        agent_i.policy_gradient_step(o_i, dq_da_i); agent_i.soft_update_target()
        critic.soft_update_target()

Checkpoints hold all networks, optimisers, schedules, replay, image buffers, counters and RNG
states; the environment itself is not checkpointed, so a resumed run starts a new episode.
"""

from __future__ import annotations

import csv
import dataclasses
import importlib
import json
import math
import os
import random
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from gymnasium import spaces

from agents.config import AgentConfig
from agents.learner import AgentLearner, AgentSpec
from critic.config import CriticConfig
from critic.learner import CentralCritic
from critic.replay import ReplayBuffer
from deploy import evaluation
from deploy.roles import agent_seed, critic_seed, replay_layout, training_episode_seed


def _check(cond: bool, name: str, value: object, why: str) -> None:
    if not cond:
        raise ValueError(f"TrainConfig.{name}={value!r}: {why}")


@dataclass
class TrainConfig:
    """Serial training run: environment, loop cadences, evaluation, logging, checkpoints."""

    env: str = "simulator:parallel_env"
    """Environment factory as 'module:function' returning a PettingZoo ParallelEnv."""

    env_kwargs: str = "{}"
    """Keyword arguments of the environment factory, as a JSON object string ({} for the bundled task: the
    camera task with the shaped reward, as l2c up; '{"observation": "ground_truth"}' is the vector stand-in)."""

    total_steps: int = 100_000
    """Environment steps to train for (>= 1)."""

    learning_starts: int = 2_000
    """Env steps of uniformly random actions before the first update (>= 0)."""

    updates_per_step: float = 1.0
    """Update-to-data ratio: critic update rounds per env step (> 0; 0.25 = one every 4)."""

    encoder_every: int = 4
    """Autoencoder update every k env steps (slowest time scale, >= 1)."""

    seed: int = 0
    """Seed of networks, exploration, replay sampling and training episodes."""

    eval_every: int = 5_000
    """Evaluate the deterministic policy every this many env steps (0 disables)."""

    eval_episodes: int = 100
    """Evaluation episodes, the same fixed set each time (seeds from deploy.roles.evaluation_episode_seed, >= 1)."""

    eval_seed: int = 1_000_000
    """First index of the evaluation set (odd reset seeds, disjoint from every training episode's)."""

    eval_zero_messages: bool = True
    """Also evaluate with every received message replaced by zeros (does the message matter?)."""

    log_every: int = 1_000
    """Write averaged update metrics every this many env steps (>= 1)."""

    run_dir: str = "runs/train"
    """Directory for metrics.csv, TensorBoard events and checkpoint.pt."""

    checkpoint_every: int = 25_000
    """Save a checkpoint every this many env steps, and at the end (0: only at the end)."""

    resume: bool = False
    """Resume from run_dir/checkpoint.pt if it exists."""

    progress: bool = True
    """Show a rich progress display."""

    torch_threads: int = 1
    """torch.set_num_threads for this process (>= 1)."""

    feature_dtype: str = "float16"
    """Replay dtype of encoded image features and messages (bounded in [-1,1]): float16|float32."""

    agent: AgentConfig = field(default_factory=AgentConfig)
    """Actor-encoder hyper-parameters (same for every agent)."""

    critic: CriticConfig = field(default_factory=CriticConfig)
    """Central critic, stabilisers and replay hyper-parameters."""

    def __post_init__(self) -> None:
        _check(":" in self.env, "env", self.env, "must be 'module:function'")
        try:
            kw = json.loads(self.env_kwargs)
        except json.JSONDecodeError as e:
            raise ValueError(f"TrainConfig.env_kwargs={self.env_kwargs!r}: not JSON ({e})") from e
        _check(isinstance(kw, dict), "env_kwargs", self.env_kwargs, "must be a JSON object")
        _check(self.total_steps >= 1, "total_steps", self.total_steps, "must be >= 1")
        _check(self.learning_starts >= 0, "learning_starts", self.learning_starts, "must be >= 0")
        _check(self.updates_per_step > 0, "updates_per_step", self.updates_per_step,
               "must be > 0")
        _check(self.encoder_every >= 1, "encoder_every", self.encoder_every, "must be >= 1")
        _check(self.eval_every >= 0, "eval_every", self.eval_every, "must be >= 0")
        _check(self.eval_episodes >= 1, "eval_episodes", self.eval_episodes, "must be >= 1")
        _check(self.log_every >= 1, "log_every", self.log_every, "must be >= 1")
        _check(self.checkpoint_every >= 0, "checkpoint_every", self.checkpoint_every,
               "must be >= 0")
        _check(self.torch_threads >= 1, "torch_threads", self.torch_threads, "must be >= 1")
        _check(self.feature_dtype in ("float16", "float32"), "feature_dtype", self.feature_dtype,
               "must be float16 or float32")
        if isinstance(self.agent, dict):
            self.agent = AgentConfig(**self.agent)
        if isinstance(self.critic, dict):
            self.critic = CriticConfig(**self.critic)


def preset(name: str = "default", **overrides: Any) -> TrainConfig:
    """Named configurations.

    - ``"paper"``: plain MADDPG/DDPG as in Algorithm 1: one Q network, no target smoothing,
      actor update every critic update, one-step TD, noise on the actuator only, gamma 0.99,
      encoder update every env step, decaying step sizes critic > actor > encoder. (Unlike
      the paper's listing, terminal transitions do not bootstrap: discount 0 at a termination.)
    - ``"default"``: the stabilised variant our measurements chose (see DESIGN.md and
      bench/results/learn_vector.md): TD3-style twin critics with target smoothing and delayed
      actor updates, exploration noise on messages, gamma 0.95.
    The values are the files deploy/presets/<name>.toml. Keyword overrides go to TrainConfig;
    ``agent={...}`` / ``critic={...}`` update sub-configs.
    """
    from deploy import presets

    base = presets.values(name)
    a = dict(base.pop("agent", {}))
    c = dict(base.pop("critic", {}))
    a.update(dict(overrides.pop("agent", {}) or {}))
    c.update(dict(overrides.pop("critic", {}) or {}))
    return TrainConfig(agent=AgentConfig(**a), critic=CriticConfig(**c), **{**base, **overrides})


PRESETS = ("default", "paper")


# ------------------------------------------------------------------------ env adapter
@dataclass
class _AgentIO:
    name: str
    vector_key: str | None      # None: no vector; "": the whole (Box) observation
    image_key: str | None
    vector_dim: int
    image_shape: tuple[int, int, int] | None
    action_low: np.ndarray
    action_high: np.ndarray

    def split(self, obs: Any) -> tuple[np.ndarray | None, np.ndarray | None]:
        vec = img = None
        if self.vector_key is not None:
            v = obs if self.vector_key == "" else obs[self.vector_key]
            vec = np.asarray(v, dtype=np.float32).reshape(-1)
        if self.image_key is not None:
            img = np.asarray(obs if self.image_key == "" else obs[self.image_key], np.uint8)
        return vec, img

    def scale(self, a: np.ndarray) -> np.ndarray:
        """[-1,1] -> the env's Box bounds (identity where a bound is infinite)."""
        lo, hi = self.action_low, self.action_high
        fin = np.isfinite(lo) & np.isfinite(hi)
        out = a.astype(np.float64).copy()
        out[fin] = lo[fin] + (a[fin] + 1.0) * 0.5 * (hi[fin] - lo[fin])
        return out.astype(np.float32)


def _is_image(space: spaces.Space) -> bool:
    return isinstance(space, spaces.Box) and space.dtype == np.uint8 and len(space.shape) == 3


def describe_agent(name: str, obs_space: spaces.Space, act_space: spaces.Space) -> _AgentIO:
    """Parse one agent's spaces into vector/image parts and action bounds."""
    vkey = ikey = None
    vdim, ishape = 0, None
    if isinstance(obs_space, spaces.Dict):
        for k, sp in obs_space.spaces.items():
            if _is_image(sp) and ikey is None:
                ikey, ishape = k, tuple(int(s) for s in sp.shape)
            elif isinstance(sp, spaces.Box) and vkey is None:
                vkey, vdim = k, int(np.prod(sp.shape))
            else:
                raise ValueError(f"agent {name}: unsupported observation entry {k!r}: {sp}")
    elif _is_image(obs_space):
        ikey, ishape = "", tuple(int(s) for s in obs_space.shape)
    elif isinstance(obs_space, spaces.Box):
        vkey, vdim = "", int(np.prod(obs_space.shape))
    else:
        raise ValueError(f"agent {name}: unsupported observation space {obs_space}")
    if not isinstance(act_space, spaces.Box):
        raise ValueError(f"agent {name}: action space must be a Box (MADDPG here needs continuous actions), "
                         f"got {act_space}")
    lo = np.asarray(act_space.low, np.float64).reshape(-1)
    hi = np.asarray(act_space.high, np.float64).reshape(-1)
    return _AgentIO(name, vkey, ikey, vdim, ishape, lo, hi)  # type: ignore[arg-type]


def make_env_factory(spec: str, kwargs_json: str) -> Callable[[], Any]:
    mod_name, fn_name = spec.split(":", 1)
    fn = getattr(importlib.import_module(mod_name), fn_name)
    kwargs = json.loads(kwargs_json)
    return lambda: fn(**kwargs)


# ------------------------------------------------------------------------ metrics
class MetricsWriter:
    """Scalars under fixed names, as long-format CSV (step,name,value) and TensorBoard."""

    def __init__(self, run_dir: Path, tensorboard: bool = True) -> None:
        run_dir.mkdir(parents=True, exist_ok=True)
        self.path = run_dir / "metrics.csv"
        new = not self.path.exists()
        self.file = open(self.path, "a", newline="")  # noqa: SIM115
        self.csv = csv.writer(self.file)
        if new:
            self.csv.writerow(["step", "name", "value", "wall_time"])
        self.tb = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self.tb = SummaryWriter(str(run_dir / "tb"))
            except ImportError:
                self.tb = None

    def write(self, step: int, values: dict[str, float]) -> None:
        t = time.time()
        for k, v in values.items():
            self.csv.writerow([step, k, f"{float(v):.6g}", f"{t:.3f}"])
            if self.tb is not None:
                self.tb.add_scalar(k, float(v), step)
        self.file.flush()

    def close(self) -> None:
        self.file.close()
        if self.tb is not None:
            self.tb.close()


class _Mean:
    def __init__(self) -> None:
        self.sums: dict[str, float] = {}
        self.counts: dict[str, int] = {}

    def add(self, prefix: str, d: dict[str, float]) -> None:
        for k, v in d.items():
            key = f"{prefix}{k}"
            self.sums[key] = self.sums.get(key, 0.0) + float(v)
            self.counts[key] = self.counts.get(key, 0) + 1

    def pop(self) -> dict[str, float]:
        out = {k: s / self.counts[k] for k, s in self.sums.items()}
        self.sums, self.counts = {}, {}
        return out


# ------------------------------------------------------------------------ trainer
class SerialTrainer:
    """Runs environment, agents and critic in one process (see module docstring)."""

    def __init__(self, config: TrainConfig, env_fn: Callable[[], Any] | None = None) -> None:
        self.config = c = config
        torch.set_num_threads(c.torch_threads)
        self.env_fn = env_fn or make_env_factory(c.env, c.env_kwargs)
        self.env = self.env_fn()
        self.eval_env = None
        self.names = list(self.env.possible_agents)
        self.io = [describe_agent(n, self.env.observation_space(n), self.env.action_space(n))
                   for n in self.names]
        msg = c.agent.message_size
        n = len(self.names)
        self.specs = [
            AgentSpec(name=io.name, vector_dim=io.vector_dim, image_shape=io.image_shape,
                      action_dim=int(io.action_low.size), received_dim=msg * (n - 1),
                      message_dim=msg, feature_dim=c.agent.feature_dim)
            for io in self.io]
        # Seeds and replay layout follow deploy.roles, exactly as the distributed roles build them.
        self.agents = [AgentLearner(s, c.agent, seed=agent_seed(c.seed, i))
                       for i, s in enumerate(self.specs)]
        segs, mask = replay_layout(c.feature_dtype, [(s.vector_dim, s.image_feature_dim, s.received_dim)
                                                     for s in self.specs])
        self.replay = ReplayBuffer(c.critic.replay_capacity, segs,
                                   [s.ext_action_dim for s in self.specs])
        self.critic = CentralCritic([s.obs_dim for s in self.specs],
                                    [s.ext_action_dim for s in self.specs], c.critic,
                                    seed=critic_seed(c.seed), norm_mask=mask)
        self.rng = np.random.default_rng(c.seed)
        torch.manual_seed(c.seed)
        random.seed(c.seed)
        self.env_step = 0
        self.episode = 0
        self.update_credit = 0.0
        self.run_dir = Path(c.run_dir)
        self.history: list[dict[str, float]] = []   # evaluation results
        self._obs: list[np.ndarray] | None = None
        self._raw = None
        self._messages: list[np.ndarray] = []
        self._ep_return = 0.0
        self._ep_len = 0

    # ------------------------------------------------------------ env helpers
    def _received(self, messages: list[np.ndarray], zero: bool = False) -> list[np.ndarray]:
        out = []
        for i in range(len(self.names)):
            parts = [m for j, m in enumerate(messages) if j != i]
            r = np.concatenate(parts) if parts else np.zeros(0, np.float32)
            out.append(np.zeros_like(r) if zero else r)
        return out

    def _abstract(self, raw: dict, received: list[np.ndarray], store_images: bool,
                  prev: list[np.ndarray] | None = None) -> list[np.ndarray]:
        obs = []
        for i, (io, ag) in enumerate(zip(self.io, self.agents, strict=True)):
            if io.name not in raw:          # agent left the env: keep its last observation
                obs.append(prev[i] if prev is not None else np.zeros(ag.spec.obs_dim, np.float32))
                continue
            vec, img = io.split(raw[io.name])
            if store_images and img is not None:
                ag.observe_image(img)
            obs.append(ag.abstract_observation(vec, img, received[i]))
        return obs

    def _split_action(self, i: int, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        k = self.specs[i].action_dim
        return self.io[i].scale(a[:k]), a[k:].astype(np.float32)

    def _env_step(self, env: Any, actions: list[np.ndarray]):
        env_actions = {}
        messages = []
        for i, a in enumerate(actions):
            act, m = self._split_action(i, a)
            if self.names[i] in env.agents:
                env_actions[self.names[i]] = act
            messages.append(m)
        raw, rew, term, trunc, infos = env.step(env_actions)
        reward = float(np.mean(list(rew.values()))) if rew else 0.0
        terminated = any(bool(v) for v in term.values())
        truncated = any(bool(v) for v in trunc.values()) or not env.agents
        success = any(bool(inf.get("success", False)) for inf in infos.values())
        return raw, messages, reward, terminated, truncated, success

    def _reset(self) -> None:
        raw, _ = self.env.reset(seed=training_episode_seed(self.config.seed, self.episode))
        self._messages = [np.zeros(s.message_dim, np.float32) for s in self.specs]
        self._obs = self._abstract(raw, self._received(self._messages), store_images=True)
        self.replay.start_episode(self._obs)
        self.critic.observe([o[None] for o in self._obs])
        self._ep_return, self._ep_len = 0.0, 0

    # ------------------------------------------------------------------ steps
    def collect_step(self) -> dict[str, float] | None:
        """One env step with exploration; stores the transition. Returns episode stats at end."""
        if self._obs is None:
            self._reset()
        c = self.config
        if self.env_step < c.learning_starts:
            actions = [ag.random_action() for ag in self.agents]
        else:
            actions = [ag.act(o, self.env_step, explore=True)
                       for ag, o in zip(self.agents, self._obs, strict=True)]
        raw, messages, reward, terminated, truncated, success = self._env_step(self.env, actions)
        self._messages = messages
        next_obs = self._abstract(raw, self._received(messages), store_images=True,
                                  prev=self._obs)
        self.replay.add(actions, reward, terminated, next_obs)
        self.critic.observe([o[None] for o in next_obs])
        self._obs = next_obs
        self.env_step += 1
        self._ep_return += reward
        self._ep_len += 1
        if terminated or truncated:
            stats = {"train/episode_return": self._ep_return,
                     "train/episode_length": float(self._ep_len), "train/success": float(success)}
            self.episode += 1
            self._obs = None
            return stats
        return None

    def update_round(self) -> dict[str, float]:
        """One critic update and, on its cadence, the actor round (see module docstring)."""
        c = self.config
        b = self.replay.sample(c.critic.batch_size, self.rng, c.critic.n_step, c.critic.gamma)
        obs = [torch.from_numpy(x) for x in b.obs]
        nxt = [torch.from_numpy(x) for x in b.next_obs]
        acts = [torch.from_numpy(x) for x in b.actions]
        # agents: target actions at o' and (when an actor round follows) policy actions at o
        target_actions = [ag.target_actions(nxt[i]) for i, ag in enumerate(self.agents)]
        if self.critic.next_update_has_actor_round():
            policy_actions = [ag.policy_actions(obs[i]) for i, ag in enumerate(self.agents)]
        # critic: TD step
        m = {f"critic/{k}": v for k, v in self.critic.update(
            obs, acts, torch.from_numpy(b.reward), torch.from_numpy(b.discount), nxt,
            target_actions).items()}
        if self.critic.wants_actor_update():
            grads, qm = self.critic.action_gradients(obs, acts, policy_actions)
            m.update({f"critic/{k}": v for k, v in qm.items()})
            for i, ag in enumerate(self.agents):
                am = ag.policy_gradient_step(obs[i], grads[i])
                ag.soft_update_target()
                m.update({f"agent/{ag.spec.name}/{k}": v for k, v in am.items()})
            self.critic.soft_update_target()
        return m

    def encoder_round(self) -> dict[str, float]:
        m = {}
        for ag in self.agents:
            for k, v in ag.encoder_step().items():
                m[f"agent/{ag.spec.name}/{k}"] = v
        return m

    # --------------------------------------------------------------- evaluation
    def evaluate(self, episodes: int | None = None, seed: int | None = None,
                 zero_messages: bool = False) -> dict[str, float]:
        """Deterministic policy on the fixed evaluation set (deploy.evaluation); messages optionally
        zeroed. success_rate (with its 95% Wilson interval) only where the env reports success."""
        c = self.config
        episodes = episodes or c.eval_episodes
        seed = c.eval_seed if seed is None else seed
        if self.eval_env is None:
            self.eval_env = self.env_fn()
        results = evaluation.evaluate(self.eval_env, evaluation.TeamPolicy(self.io, self.agents),
                                      evaluation.evaluation_seeds(seed, episodes),
                                      "zero" if zero_messages else "live")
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
        return {"config": dataclasses.asdict(self.config),
                "agents": [ag.state_dict() for ag in self.agents],
                "critic": self.critic.state_dict(), "replay": self.replay.state_dict(),
                "rng": self.rng.bit_generator.state, "torch_rng": torch.get_rng_state(),
                "py_rng": random.getstate(), "env_step": self.env_step, "episode": self.episode,
                "update_credit": self.update_credit, "history": self.history}

    def load_state_dict(self, s: dict) -> None:
        for ag, st in zip(self.agents, s["agents"], strict=True):
            ag.load_state_dict(st)
        self.critic.load_state_dict(s["critic"])
        self.replay.load_state_dict(s["replay"])
        self.rng.bit_generator.state = s["rng"]
        torch.set_rng_state(s["torch_rng"])
        random.setstate(s["py_rng"])
        self.env_step, self.episode = int(s["env_step"]), int(s["episode"])
        self.update_credit = float(s["update_credit"])
        self.history = list(s["history"])
        self._obs = None

    def save_checkpoint(self, path: Path | None = None) -> Path:
        path = Path(path or self.checkpoint_path())
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        torch.save(self.state_dict(), tmp)
        os.replace(tmp, path)
        return path

    def load_checkpoint(self, path: Path | None = None) -> None:
        path = Path(path or self.checkpoint_path())
        self.load_state_dict(torch.load(path, weights_only=False))

    # --------------------------------------------------------------------- loop
    def train(self, callback: Callable[[SerialTrainer, dict], None] | None = None
              ) -> list[dict[str, float]]:
        """Run until config.total_steps env steps; returns the evaluation history."""
        c = self.config
        if c.resume and self.checkpoint_path().exists():
            self.load_checkpoint()
        writer = MetricsWriter(self.run_dir)
        means = _Mean()
        progress = _Progress(c.total_steps, self.env_step) if c.progress else None
        recent: list[dict[str, float]] = []
        try:
            while self.env_step < c.total_steps:
                ep = self.collect_step()
                step = self.env_step
                if ep is not None:
                    writer.write(step, ep)
                    recent = (recent + [ep])[-20:]
                if step > c.learning_starts:
                    self.update_credit += c.updates_per_step
                    while self.update_credit >= 1.0:
                        self.update_credit -= 1.0
                        means.add("", self.update_round())
                if step % c.encoder_every == 0:
                    means.add("", self.encoder_round())
                if step % c.log_every == 0:
                    logged = means.pop()
                    for ag in self.agents:
                        s_act, s_msg = ag.noise_std(step)
                        logged[f"agent/{ag.spec.name}/noise_std"] = s_act
                        logged[f"agent/{ag.spec.name}/message_noise_std"] = s_msg
                    writer.write(step, logged)
                ev = None
                if c.eval_every and step % c.eval_every == 0:
                    ev = self._eval_metrics()
                    writer.write(step, ev)
                    if callback is not None:
                        callback(self, ev)
                if c.checkpoint_every and step % c.checkpoint_every == 0:
                    self.save_checkpoint()
                if progress is not None:
                    progress.update(step, recent, ev)
            self.save_checkpoint()
        finally:
            writer.close()
            if progress is not None:
                progress.close()
        return self.history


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

    def update(self, step: int, recent: list[dict[str, float]], ev: dict | None) -> None:
        if ev is not None:
            self.last_eval = (f"eval success {ev['eval/success_rate']:.0%}" if "eval/success_rate" in ev
                              else f"eval return {ev['eval/mean_return']:.2f}")
        if step % 100 and ev is None:
            return
        info = self.last_eval
        if recent:
            sr = np.mean([r["train/success"] for r in recent])
            ret = np.mean([r["train/episode_return"] for r in recent])
            info = f"return {ret:7.2f} success {sr:4.0%}  {self.last_eval}"
        self.p.update(self.task, completed=step, info=info)

    def close(self) -> None:
        self.p.stop()


def first_step_reaching(history: list[dict[str, float]], key: str, level: float) -> float:
    """The env step of the first evaluation where ``key`` >= level (nan if never)."""
    for h in history:
        if h.get(key, -math.inf) >= level:
            return h["env_step"]
    return math.nan
