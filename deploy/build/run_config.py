"""The run's learning settings: ``TrainConfig`` and its named presets.

Every role of a run (agents, critic) and the serial trainer read the same ``TrainConfig``;
this module imports only the learners' configs, so a role process loads no trainer code,
no environment and no gymnasium.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any

from agents.config import AgentConfig
from common.device import DEVICE_NAMES, DeviceName
from common.schedules import ACTOR_HOMES
from critic.config import CriticConfig
from deploy.build import presets
from protocol.codec import WIRE_FLOAT_DTYPES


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

    encoder_every: int = 0
    """Autoencoder update every k env steps (slowest time scale, >= 0; 0: frozen after the pre-training burst,
    so the features in the replay never drift; needs agent.encoder_pretrain_updates > 0)."""

    feature_gradient_weight: float = 0.0
    """Features shaped by the task: on every actor round the critic's dl_TD/df for the batch's image features
    is backpropagated through each camera agent's encoder, on the images it kept for those steps, scaled by
    this weight (>= 0; 0: off, the encoder learns by reconstruction only). Serial trainer only, so far."""

    seed: int = 0
    """Seed of networks, exploration, replay sampling and training episodes."""

    eval_every: int = 5_000
    """Evaluate the deterministic policy every this many env steps (0 disables)."""

    eval_episodes: int = 100
    """Evaluation episodes, the same fixed set each time (seeds from deploy.build.seeds.evaluation_episode_seed, >= 1)."""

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

    device: DeviceName = "cpu"
    """Where this process's learners compute (networks, replay batches, encoder updates): cpu, cuda, or auto
    (cuda where there is one, else cpu). Per process, like torch_threads: each role may pick its own; what
    crosses the bus and what is checkpointed is CPU either way."""

    feature_dtype: str = "float16"
    """Replay dtype of encoded image features and messages (bounded in [-1,1]): float16|float32."""

    update_wire_dtype: str = "float32"
    """How update traffic's floats travel between agents and critic: float32 (exact) | float16 (half the bytes
    of batch replies mu/mu', Q-gradients dQ/da and observation slices of batch requests; ~3 significant digits,
    values beyond 65504 go as float32). Receivers compute in float32; the serial trainer rounds the same way,
    so distributed = serial still holds (bench/results/bandwidth.md)."""

    actors_learn_at: str = "agents"
    """Where the actors learn. agents: the paper's update round, each agent steps its own actor down the
    Q-gradients the critic sends for every batch (update traffic grows with the batch size and the
    update-to-data ratio). critic: the critic trains a copy of every actor on its replay, so no round crosses the
    network, and sends each agent its actor's weights every actor_sync_every transitions (in update_wire_dtype);
    the agents act with them (decentralised acting, as before)."""

    actor_sync_every: int = 1_000
    """With actors_learn_at = critic: transitions between two sendings of the actors' weights to the agents
    (>= 1): their policy is up to this many transitions behind the critic's copy."""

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
        _check(self.encoder_every >= 0, "encoder_every", self.encoder_every, "must be >= 0")
        _check(self.eval_every >= 0, "eval_every", self.eval_every, "must be >= 0")
        _check(self.eval_episodes >= 1, "eval_episodes", self.eval_episodes, "must be >= 1")
        _check(self.log_every >= 1, "log_every", self.log_every, "must be >= 1")
        _check(self.checkpoint_every >= 0, "checkpoint_every", self.checkpoint_every,
               "must be >= 0")
        _check(self.torch_threads >= 1, "torch_threads", self.torch_threads, "must be >= 1")
        _check(self.feature_gradient_weight >= 0, "feature_gradient_weight", self.feature_gradient_weight,
               "must be >= 0")
        _check(self.device in DEVICE_NAMES, "device", self.device, f"must be one of {', '.join(DEVICE_NAMES)}")
        _check(self.feature_dtype in ("float16", "float32"), "feature_dtype", self.feature_dtype,
               "must be float16 or float32")
        _check(self.update_wire_dtype in WIRE_FLOAT_DTYPES, "update_wire_dtype", self.update_wire_dtype,
               f"must be one of {WIRE_FLOAT_DTYPES}")
        _check(self.actors_learn_at in ACTOR_HOMES, "actors_learn_at", self.actors_learn_at,
               f"must be one of {', '.join(ACTOR_HOMES)}")
        _check(self.actor_sync_every >= 1, "actor_sync_every", self.actor_sync_every, "must be >= 1")
        _check(self.actors_learn_at == "agents" or self.feature_gradient_weight == 0, "feature_gradient_weight",
               self.feature_gradient_weight, "needs actors_learn_at = agents (the encoders are at the agents)")
        if isinstance(self.agent, dict):
            self.agent = AgentConfig(**self.agent)
        if isinstance(self.critic, dict):
            self.critic = CriticConfig(**self.critic)
        _check(self.critic.message_gradient == "critic" or self.actors_learn_at == "critic", "critic.message_gradient",
               self.critic.message_gradient, "listeners needs actors_learn_at = critic (the listeners' actors there)")
        _check(not self.critic.relabel_messages or self.actors_learn_at == "critic", "critic.relabel_messages",
               self.critic.relabel_messages, "needs actors_learn_at = critic (the speakers' actors there); the lean "
               "preset, l2c train's and up's default, sets it: for the paper's round start from --preset default")
        _check(self.encoder_every > 0 or self.agent.encoder_pretrain_updates > 0, "encoder_every", self.encoder_every,
               "0 (frozen after the pre-training burst) needs agent.encoder_pretrain_updates > 0, or the encoder "
               "would never learn")


def preset(name: str = "default", **overrides: Any) -> TrainConfig:
    """Named configurations.

    - ``"paper"``: plain MADDPG/DDPG as in Algorithm 1: one Q network, no target smoothing,
      actor update every critic update, one-step TD, noise on the actuator only, gamma 0.99,
      encoder update every env step, decaying step sizes critic > actor > encoder. (Unlike
      the paper's listing, terminal transitions do not bootstrap: discount 0 at a termination.)
    - ``"default"``: the stabilised variant our measurements chose (see DESIGN.md and
      bench/results/learn_vector.md): TD3-style twin critics with target smoothing and delayed
      actor updates, exploration noise on messages, gamma 0.95.
    - ``"lean"``: the default with the actors trained at the critic (weights every 200 transitions as float16,
      105.4x fewer network bytes than the camera images) and the messages as codes of what their speakers see,
      relabelled in the replay (bench/results/learn_vector.md).
    The values are the files deploy/build/presets/<name>.toml. Keyword overrides go to TrainConfig;
    ``agent={...}`` / ``critic={...}`` update sub-configs.
    """
    base = presets.values(name)
    a = dict(base.pop("agent", {}))
    c = dict(base.pop("critic", {}))
    a.update(dict(overrides.pop("agent", {}) or {}))
    c.update(dict(overrides.pop("critic", {}) or {}))
    return TrainConfig(agent=AgentConfig(**a), critic=CriticConfig(**c), **{**base, **overrides})


PRESETS = tuple(presets.names())
"""The preset files there are (deploy/build/presets/*.toml)."""
