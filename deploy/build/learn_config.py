"""The learning settings every role of a run shares: ``LearnConfig`` and its named presets.

The agents, the critic and the serial trainer read the same ``LearnConfig`` (in each command's ``train`` field, so
its flags are ``--train-*`` everywhere); the serial run's own settings (env, steps, evaluation, run folder) are
``deploy.serial.config.SerialConfig``'s. This module imports only the learners' configs, so a role process loads no
trainer code, no environment and no gymnasium.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from agents.config import AgentConfig
from common.device_names import DEVICE_NAMES, DeviceName
from common.schedules import ACTOR_HOMES
from critic.config import CriticConfig
from deploy.build import presets
from protocol.codec import WIRE_FLOAT_DTYPES
from protocol.weights_delta import KEY_EVERY


def _check(cond: bool, name: str, value: object, why: str) -> None:
    if not cond:
        raise ValueError(f"LearnConfig.{name}={value!r}: {why}")


@dataclass
class LearnConfig:
    """Learning settings shared by the agents and the critic: cadences, seed, dtypes, where the actors learn."""

    learning_starts: int = 2_000
    """Env steps of uniformly random actions before the first update (>= 0)."""

    updates_per_step: float = 1.0
    """Update-to-data ratio: critic update rounds per env step (> 0; 0.25 = one every 4)."""

    encoder_every: int = 0
    """Autoencoder update every k env steps (the slowest time scale, >= 0; 0: frozen after the pre-training burst,
    so the features in the replay never drift; needs agent.encoder_pretrain_updates > 0)."""

    feature_gradient_weight: float = 0.0
    """Features shaped by the task: on every actor round the critic's dl_TD/df for the batch's image features is
    backpropagated through each camera agent's encoder, on the images it kept for those steps, scaled by this
    weight (>= 0; 0: off, the encoder learns by reconstruction only). Serial trainer only, so far."""

    message_dropout: float = 0.0
    """While training only, each message an agent would hear is dropped (zeros) with this probability, independently
    per listener, sender and step, by the same link model as the task's message loss (``agents.link``; its own
    draws, from each episode's reset seed) and on top of it; the transition is stored, as the listener acted on the
    zeros (0..1; 0: off). Evaluation never drops (``l2c eval --message-loss`` measures a link)."""

    seed: int = 0
    """Seed of networks, exploration, replay sampling and training episodes."""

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
    of batch replies mu/mu', Q-gradients dQ/da, observation slices of batch requests and actor weights; about 3
    significant digits, values beyond 65504 go as float32). Receivers compute in float32; the serial trainer
    rounds the same way, so distributed = serial still holds."""

    actors_learn_at: str = "agents"
    """Where the actors learn. agents: the paper's update round, each agent steps its own actor down the
    Q-gradients the critic sends for every batch (update traffic grows with the batch size and the
    update-to-data ratio). critic: the critic trains a copy of every actor on its replay, so no round crosses the
    network, and sends each agent its actor's weights every actor_sync_every transitions (in update_wire_dtype);
    the agents act with them (decentralised acting, as before)."""

    actor_sync_every: int = 1_000
    """With actors_learn_at = critic: transitions between two sendings of the actors' weights to the agents
    (>= 1): their policy is up to this many transitions behind the critic's copy."""

    actor_sync_key_every: int = KEY_EVERY
    """With actors_learn_at = critic: every this many-th sending of an actor's weights goes whole (a key); the
    others go as a lossless compressed delta against the sending before, the first against the initial weights both
    ends built (protocol.weights_delta: the same values, about 55% of a float16 sending's bytes). Beside these, the
    first sending after the critic resumed and one an agent asks for (it restarted, or missed the base) go whole.
    1: every sending whole; 0: only those (>= 0)."""

    agent: AgentConfig = field(default_factory=AgentConfig)
    """Actor-encoder hyper-parameters (same for every agent)."""

    critic: CriticConfig = field(default_factory=CriticConfig)
    """Central critic, stabilisers and replay hyper-parameters."""

    def __post_init__(self) -> None:
        _check(self.learning_starts >= 0, "learning_starts", self.learning_starts, "must be >= 0")
        _check(self.updates_per_step > 0, "updates_per_step", self.updates_per_step, "must be > 0")
        _check(self.encoder_every >= 0, "encoder_every", self.encoder_every, "must be >= 0")
        _check(self.torch_threads >= 1, "torch_threads", self.torch_threads, "must be >= 1")
        _check(0.0 <= self.message_dropout <= 1.0, "message_dropout", self.message_dropout, "must be in [0, 1]")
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
        _check(self.actor_sync_key_every >= 0, "actor_sync_key_every", self.actor_sync_key_every, "must be >= 0")
        _check(self.actors_learn_at == "agents" or self.feature_gradient_weight == 0, "feature_gradient_weight",
               self.feature_gradient_weight, "needs actors_learn_at = agents (the encoders are at the agents)")
        if isinstance(self.agent, dict):
            self.agent = AgentConfig(**self.agent)
        if isinstance(self.critic, dict):
            self.critic = CriticConfig(**self.critic)
        _check(self.critic.message_gradient == "critic" or self.actors_learn_at == "critic", "critic.message_gradient",
               self.critic.message_gradient, "listeners needs actors_learn_at = critic (the listeners' actors there)")
        _check(self.critic.message_gradient == "critic" or self.agent.message_q_weight > 0, "critic.message_gradient",
               self.critic.message_gradient, "listeners with agent.message_q_weight = 0 would change nothing: that "
               f"weight scales every Q-gradient on the messages to zero (the {presets.COMMANDS_DEFAULT!r} preset sets "
               "it); give --train-agent-message-q-weight > 0 too")
        _check(not self.critic.relabel_messages or self.actors_learn_at == "critic", "critic.relabel_messages",
               self.critic.relabel_messages, "needs actors_learn_at = critic (the speakers' actors there); the "
               f"{presets.COMMANDS_DEFAULT!r} preset, every command's default, sets it: for the paper's round start "
               "from --preset paper_td3")
        _check(not self.agent.message_code_given_listeners or self.actors_learn_at == "critic",
               "agent.message_code_given_listeners", self.agent.message_code_given_listeners,
               f"needs actors_learn_at = critic (is {self.actors_learn_at!r}): the message decoder reads the "
               "listeners' rows of the batch (TransitionBatch.obs), and an agent that learns its own actor receives "
               "only its own")
        _check(self.encoder_every > 0 or self.agent.encoder_pretrain_updates > 0, "encoder_every", self.encoder_every,
               "0 (frozen after the pre-training burst) needs agent.encoder_pretrain_updates > 0, or the encoder "
               "would never learn")


def check_reward_split(learning: LearnConfig, reward_split: str) -> None:
    """A critic with a value per agent needs a task that pays each agent its own reward, and such a task needs that
    critic (a single Q would learn on the team reward and leave the agents' own unused)."""
    if learning.critic.per_agent_rewards != (reward_split == "own"):
        raise ValueError(f"critic.per_agent_rewards={learning.critic.per_agent_rewards} with the task's reward_split="
                         f"{reward_split!r}: give --train-critic-per-agent-rewards and --sim-reward-split own "
                         '(l2c train: "reward_split": "own" in --env-kwargs) together, or neither')


def preset(name: str = presets.COMMANDS_DEFAULT, **overrides: Any) -> LearnConfig:
    """Preset ``name``'s LearnConfig (deploy/build/presets/<name>.toml; see ``presets`` for what each is).

    Keyword overrides go to LearnConfig; ``agent={...}`` / ``critic={...}`` update the sub-configs key by key."""
    base = presets.values(name)
    a = dict(base.pop("agent", {}))
    c = dict(base.pop("critic", {}))
    a.update(dict(overrides.pop("agent", {}) or {}))
    c.update(dict(overrides.pop("critic", {}) or {}))
    return LearnConfig(agent=AgentConfig(**a), critic=CriticConfig(**c), **{**base, **overrides})


PRESETS = tuple(presets.names())
"""The preset files there are (deploy/build/presets/*.toml)."""


PRE_SPLIT_RUN_FIELDS = frozenset({"env", "env_kwargs", "total_steps", "eval_every", "eval_episodes", "eval_seed",
                                  "eval_zero_messages", "log_every", "checkpoint_every", "run_dir", "resume",
                                  "progress"})
"""The serial run's fields that the flat ``TrainConfig`` of files written before 2026-12-20 held beside the learning
settings: ``SerialConfig``'s own fields then (tests/test_cli_config.py keeps them ``SerialConfig``'s fields but
``SERIAL_FIELDS_ADDED_SINCE_THE_SPLIT``)."""

SERIAL_FIELDS_ADDED_SINCE_THE_SPLIT = frozenset({"eval_cities", "overlap_learning"})
"""``SerialConfig``'s fields added after the split: no flat file has them, so the split needs no rule for them."""


def written_before_the_split(table: dict[str, Any]) -> bool:
    """Whether ``table`` is the flat ``TrainConfig`` of a file written before 2026-12-20: its writer saved every
    field, total_steps (no LearnConfig has one) and the agent table among them. A hand-written table is not taken
    for one, so a serial field in it is still refused by name."""
    return "total_steps" in table and isinstance(table.get("agent"), dict)


def split_saved(values: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """(LearnConfig values, the run's other values) of a saved config: the nested layout (the learning settings
    under "train") or the flat one of runs and policies written before the split, where one ``TrainConfig`` held
    the serial run's fields beside the learning ones."""
    if "train" in values and isinstance(values["train"], dict):
        run = {k: v for k, v in values.items() if k != "train"}
        return dict(values["train"]), run
    # The flat layout: the serial run's fields are PRE_SPLIT_RUN_FIELDS; everything else is learning (so a key of
    # neither kind is refused by name where LearnConfig is built).
    return ({k: v for k, v in values.items() if k not in PRE_SPLIT_RUN_FIELDS},
            {k: v for k, v in values.items() if k in PRE_SPLIT_RUN_FIELDS})
