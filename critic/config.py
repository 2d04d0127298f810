"""Configuration of the central critic, its TD learning, stabilisers and replay buffer."""

from __future__ import annotations

from dataclasses import dataclass

FORMS = ("joint", "sum", "joint_and_sum", "attention")
"""The values of ``CriticConfig.form`` (``critic.networks.q_network``)."""

MESSAGE_GRADIENTS = ("critic", "listeners")
"""The values of ``CriticConfig.message_gradient``."""


def _check(cond: bool, field: str, value: object, why: str) -> None:
    if not cond:
        raise ValueError(f"CriticConfig.{field}={value!r}: {why}")


@dataclass
class CriticConfig:
    """Hyper-parameters of the central critic Q(o, a_1..a_N) and its replay buffer."""

    hidden: int = 128
    """Width of the critic's hidden layers, units (>= 1)."""

    hidden_layers: int = 2
    """Number of hidden layers of the critic (>= 1)."""

    form: str = "joint"
    """How Q reads its input. joint: one MLP on every agent's observation and action (the paper). sum: one MLP per
    agent on its own observation and action, summed (value decomposition: each actor's dQ/da_i comes from its own
    term, so one agent's failure does not move another's; ``critic.networks.SummedQNetwork``). joint_and_sum: both,
    added. attention: each agent's value from its own observation and action and what it attends to of the others'
    (MAAC, Iqbal & Sha 2019; ``critic.networks.AttentionQNetwork``); on the team reward, their mean."""

    per_agent_rewards: bool = False
    """One Q value per agent, agent i's learned on its own reward, and each actor climbs its own (MADDPG's Q_i, Lowe
    et al. 2017): the replay keeps every agent's reward. Needs a task that pays each agent its own
    (``--sim-reward-split own``). Off: one Q on the team reward."""

    layer_norm: bool = False
    """A LayerNorm after each hidden layer of the Q networks, before its ReLU (keeps Q's features at one scale
    while the targets move; RLPD, Ball et al. 2023)."""

    critic_lr: float = 1e-3
    """Initial critic step size epsilon_1(0) (Adam learning rate; fastest time scale, > 0)."""

    critic_lr_power: float = 0.25
    """Decay exponent p of eps_1(t)=eps_1(0)*(1+t/lr_decay_steps)^-p (>= 0)."""

    lr_decay_steps: int = 100_000
    """Time constant T (in critic updates) of the step-size decay (>= 1)."""

    gamma: float = 0.95
    """Discount factor gamma in (0, 1)."""

    tau: float = 0.01
    """Soft-update rate of the target critic w' <- tau*w + (1-tau)*w' (0 < tau <= 1)."""

    max_grad_norm: float = 10.0
    """Clip the critic's gradient to this global L2 norm (0 disables clipping)."""

    twin_q: bool = True
    """TD3: learn two Q networks and bootstrap from the minimum of their targets."""

    target_noise_std: float = 0.2
    """TD3 target-policy smoothing: std of Gaussian noise on target actions (0 disables)."""

    target_noise_clip: float = 0.5
    """TD3 target-policy smoothing: clip of that noise (>= 0)."""

    policy_delay: int = 2
    """TD3 delayed updates: actor round and target soft updates every k critic updates (>= 1)."""

    n_step: int = 1
    """n-step returns: sum n rewards before bootstrapping (1 = the paper's one-step TD)."""

    batch_size: int = 128
    """Transitions M per critic update (>= 1)."""

    replay_capacity: int = 1_000_000
    """Observation frames kept in the replay buffer (transitions ~ frames minus episodes)."""

    normalize_obs: bool = True
    """Normalise the critic's vector-observation inputs by running mean/std (updated on add)."""

    message_gradient: str = "critic"
    """How a speaker's message learns. critic: dQ/dm at the step it was sent, as for the actuators (the paper).
    listeners: through the listeners, d/dm of Q(o', mu(o')) at the next step, where the message is in every
    listener's observation and moves its action (``critic.rounds.listener_message_gradients``): the message
    acts on nothing else, so this is the same derivative with the critic's guess at the channel replaced by the
    channel itself. Needs the actors at the critic (``LearnConfig.actors_learn_at``) and one-step TD."""

    relabel_messages: bool = False
    """Rewrite every message in a sampled batch as the speakers' current actors would send it: in the stored
    actions, in what each listener heard in o (from the speaker's observation one step before) and in o' (from the
    speaker's o). A replay of a million steps keeps the messages of every code the speakers have had, so a listener
    would learn from messages that meant something else when they were sent; relabelled, the replay speaks today's
    code. The messages' exploration noise is not in the relabelled ones (use it with message noise 0). Needs the
    actors at the critic (``LearnConfig.actors_learn_at``) and one-step TD."""

    def __post_init__(self) -> None:
        _check(self.hidden >= 1, "hidden", self.hidden, "must be >= 1")
        _check(self.hidden_layers >= 1, "hidden_layers", self.hidden_layers, "must be >= 1")
        _check(self.critic_lr > 0, "critic_lr", self.critic_lr, "must be > 0")
        _check(self.critic_lr_power >= 0, "critic_lr_power", self.critic_lr_power, "must be >= 0")
        _check(self.lr_decay_steps >= 1, "lr_decay_steps", self.lr_decay_steps, "must be >= 1")
        _check(0 < self.gamma < 1, "gamma", self.gamma, "must be in (0, 1)")
        _check(0 < self.tau <= 1, "tau", self.tau, "must be in (0, 1]")
        _check(self.max_grad_norm >= 0, "max_grad_norm", self.max_grad_norm, "must be >= 0")
        _check(self.target_noise_std >= 0, "target_noise_std", self.target_noise_std,
               "must be >= 0")
        _check(self.target_noise_clip >= 0, "target_noise_clip", self.target_noise_clip,
               "must be >= 0")
        _check(self.policy_delay >= 1, "policy_delay", self.policy_delay, "must be >= 1")
        _check(self.n_step >= 1, "n_step", self.n_step, "must be >= 1")
        _check(self.batch_size >= 1, "batch_size", self.batch_size, "must be >= 1")
        _check(self.form in FORMS, "form", self.form, f"must be one of {', '.join(FORMS)}")
        _check(self.message_gradient in MESSAGE_GRADIENTS, "message_gradient", self.message_gradient,
               f"must be one of {', '.join(MESSAGE_GRADIENTS)}")
        _check(self.message_gradient == "critic" or self.n_step == 1, "message_gradient", self.message_gradient,
               "listeners needs n_step = 1 (the message of o must be in o')")
        _check(not self.relabel_messages or self.n_step == 1, "relabel_messages", self.relabel_messages,
               "needs n_step = 1 (the message heard in o' is the one sent with o)")
        _check(self.replay_capacity >= 2, "replay_capacity", self.replay_capacity,
               "must be >= 2")
