"""Configuration of one agent's actor-encoder (networks, exploration, step sizes)."""

from __future__ import annotations

from dataclasses import dataclass


def _check(cond: bool, field: str, value: object, why: str) -> None:
    if not cond:
        raise ValueError(f"AgentConfig.{field}={value!r}: {why}")


@dataclass
class AgentConfig:
    """Hyper-parameters shared by every agent's actor-encoder (one copy per agent)."""

    message_size: int = 4
    """Size of the learned message each agent sends (floats in [-1,1]); 0 disables messages."""

    message_age_steps: int = 0
    """Append to the observation, for each speaking peer, the age of its last heard message: the steps since it was
    last heard (a lost or timed-out message is not heard), as min(age, A) / A in [0, 1], A this many steps (1 before
    anything was heard in the episode); >= 0, 0: off (the observation as before). A lost message stays zeros, so
    the policy can tell zeros that stand for a lost message from a message that says zero (unless message_hold)."""

    message_hold: bool = False
    """Hold the last heard message: a peer's slot in the observation keeps the last message heard from it in this
    episode (zeros before the first) instead of zeros while its messages are lost or time out. Needs
    message_age_steps > 0, so the policy can tell a held (stale) message from a fresh one. The memory is in the
    observation: the replay stores it as any observation, nothing more crosses the network."""

    feature_dim: int = 32
    """Dimension D of the encoded image features f(v) sent to the critic (unused w/o camera)."""

    conv_channels: int = 16
    """Channels of every convolution layer of the image encoder (>= 1; the paper's preset: 32)."""

    conv_layers: int = 4
    """Number of stride-2 3x3 convolution layers of the encoder (1-8; encoder_norm between them)."""

    hidden: int = 128
    """Width of the actor head's hidden layers, units (>= 1)."""

    hidden_layers: int = 2
    """Number of hidden layers of the actor head (>= 1)."""

    actor_lr: float = 5e-4
    """Initial actor step size epsilon_2(0) (Adam learning rate, > 0)."""

    actor_lr_power: float = 0.5
    """Decay exponent p of the actor step size eps(t)=eps(0)*(1+t/lr_decay_steps)^-p (>= 0)."""

    encoder_lr: float = 3e-4
    """Initial encoder+decoder step size epsilon_3(0) (slowest time scale, > 0)."""

    encoder_lr_power: float = 0.75
    """Decay exponent of the encoder step size (>= 0; larger = slower time scale)."""

    lr_decay_steps: int = 100_000
    """Time constant T (in updates) of the step-size decay (1+t/T)^-p (>= 1)."""

    tau: float = 0.01
    """Soft-update rate of the target actor: theta' <- tau*theta + (1-tau)*theta' (0 < tau <= 1)."""

    action_l2: float = 0.0
    """Weight of an L2 penalty on the actor's pre-tanh outputs (>= 0; MADDPG used 1e-3)."""

    pre_tanh_bound: float = 0.0
    """Where the actor's pre-tanh outputs stop (>= 0; 0: nowhere): a penalty (|pre| - bound)^2 beyond it, with
    weight 1, so strong that it is a bound, and nothing within it (3: |action| <= 0.995). It keeps an actor that the
    critic pushed one way from saturating, so it can turn back quickly when the push turns."""

    message_l2: float = 0.0
    """Weight of an L2 penalty on the message entries' pre-tanh outputs alone (>= 0), beside ``action_l2``: a message
    pinned at +-1 says one bit per entry and passes no gradient, while the actuators may well be best at their
    bounds."""

    message_reconstruction: float = 0.0
    """Weight of an auxiliary loss that makes each message a code of what its speaker observes (>= 0; 0: off): a
    linear decoder, trained with it, maps the message mu(o) back to the speaker's own part of o (the normalised
    vector observation and the image features, not the messages it received), and the mean squared error also steps
    the actor. The critic's dQ/dm rewards a message only once a listener acts on it, and a listener learns to act
    on a message only once it says something: this starts the code from the first update. Linear, so that the code
    is as easy for a listener's network to read as the observation itself. The decoder steps at actor_lr without
    decay, so that it keeps up with the code the actor makes."""

    message_q_weight: float = 1.0
    """Scale of the critic's dQ/dm on the message entries in the actor's step (>= 0; 1: the paper, the message
    learns what the critic credits it with). 0 with ``message_reconstruction``: the message learns only to code what
    its speaker observes, so the code settles once it is lossless instead of moving with every change of the
    critic's guess at what a listener makes of it; the listener then learns to read a code that stands still."""

    message_code_given_listeners: bool = False
    """With ``message_reconstruction``: the message decoder also reads what the listeners already know, each
    listener's own part of its observation (vector and image features, normalised as its actor sees it; no gradient
    goes into it), beside the message. Still linear, fitted in two parts (``agents.message_code``): from what the
    listeners know alone, then from the message to what that leaves; so the part of the speaker's observation that
    the listeners' own observations predict linearly (a listener's own position, which the speaker sees) costs the
    message nothing, and its capacity goes to the rest (the person). Nothing more crosses the wire: the decoder lives
    where the actor is trained, and needs the listeners' rows of the batch there, so LearnConfig.actors_learn_at =
    critic."""

    noise_std: float = 0.3
    """Initial std of the Gaussian exploration noise on the actuator command (units of [-1,1])."""

    noise_std_final: float = 0.05
    """Final std of the actuator exploration noise after noise_decay_steps env steps (>= 0)."""

    noise_decay_steps: int = 50_000
    """Env steps over which the exploration noise std decays linearly (>= 1)."""

    message_noise_std: float = 0.3
    """Initial std of exploration noise on the message (0 = plain paper algorithm, no noise)."""

    message_noise_std_final: float = 0.1
    """Final std of the message exploration noise after noise_decay_steps (>= 0)."""

    image_buffer_size: int = 10_000
    """Images kept in the agent's local image buffer D_image (FIFO, uint8, >= 1)."""

    encoder_batch: int = 32
    """Images per encoder (autoencoder) update, P in the paper (>= 1)."""

    encoder_micro_batch: int = 8
    """Images of an autoencoder update that go through the networks at once (>= 0): the update's gradient is
    summed over its parts, the same update up to float rounding in a quarter of the working memory at 8 of 32
    (the keypoint autoencoder: ~4.5 MB per 96x96 image; UAV 2's agent peaked 150 MB higher during its
    pre-training burst with the whole batch). 0: the whole batch at once, as with encoder_norm='batch' (its
    statistics are the whole batch's)."""

    encoder: str = "keypoints"
    """Image encoder: 'keypoints' (spatial softmax over the input minus its mean image: D/2 learned
    keypoints (x, y) that follow what moves; D must be even) or 'conv' (the paper's: stride-2
    convolutions, a linear layer to D features)."""

    decoder: str = "deconv"
    """Decoder of the 'conv' encoder: 'deconv' (transposed convolutions, the paper's) or
    'upsample' (nearest upsampling + convolution, cheaper). The keypoint encoder has its own."""

    subtract_mean_image: bool = True
    """encoder='keypoints' only: subtract the running mean image of the local buffer from every input,
    so static scenery cancels and the keypoints follow what moves."""

    encoder_norm: str = "group"
    """Normalisation between convolution layers: 'group' (no running statistics), 'batch' (the
    paper's; its running statistics move on every update, so features drift) or 'none'."""

    reconstruction: str = "foreground"
    """Autoencoder loss: 'foreground' (pixels that differ from the running mean image weigh
    1 + foreground_weight times more), 'rare' (pixels whose colour covers less than rare_share of their
    own image weigh 1 + foreground_weight times more: no mean image, so it means the same in any city)
    or 'mse' (the paper's plain mean squared error)."""

    foreground_weight: float = 20.0
    """Extra weight of foreground pixels with reconstruction='foreground' or 'rare' (>= 0)."""

    rare_share: float = 0.005
    """reconstruction='rare': a pixel is rare when the pixels of its colour (8 levels per channel) cover less
    than this share of its image (in (0, 1]; the person from above is ~0.1%, a roof several %)."""

    encoder_pretrain_updates: int = 300
    """Autoencoder updates done at once at env step encoder_pretrain_step on the warm-up images
    (0: none, as in the paper; the encoder then learns from the first step on, every encoder_every steps)."""

    encoder_pretrain_step: int = 1_000
    """Env step of the pre-training burst; no encoder updates before it (>= 1)."""

    encoder_pretrain_lag: int = 1_000
    """Env steps from the start of the pre-training burst to the step from which the agent encodes with its
    result (>= 0). The burst runs on a thread meanwhile, on the images seen up to its start, and the agent (and
    its peers, in a lockstep run) keeps stepping with the encoder it had, waiting at a step only while the thread
    is behind a steady pace (n/lag of the updates after n steps). 0: the burst is done at once, and the agent
    (with its peers) waits for the whole of it."""

    encoder_ema: float = 0.0
    """Rate of the feature encoder, what makes the features sent to the critic and read by the actor:
    0 = the trained encoder itself; in (0, 1], an exponential moving average of it,
    theta' <- rate*theta + (1-rate)*theta' after every autoencoder update (SAC-AE's 0.05), so the
    replay's features move more slowly than the encoder that learns."""

    augment_shift: int = 0
    """Random shift of the autoencoder's training images (DrQ), in pixels: each image is padded
    by this many pixels (edge pixels repeated) and cropped back at a random offset, and the
    mean images it is compared with are shifted with it. 0: none. Only the autoencoder's updates
    see shifted images; the features sent to the critic never do (the replay holds features)."""

    acting_statistics: str = "own"
    """With the actors trained at the critic (``LearnConfig.actors_learn_at``), the running input statistics the
    agent acts with: 'own' (its own, updated as it acts, with the parameters last sent: with weights every
    transition as float32 the paper's round bit for bit) or 'at_sending' (its own as they were when the
    parameters came, unchanged until the next sending: the parameters with the statistics they were trained with,
    both up to actor_sync_every transitions old, and exact, not rounded by the wire)."""

    def __post_init__(self) -> None:
        for name, allowed in (("encoder", ("conv", "keypoints")), ("decoder", ("deconv", "upsample")),
                              ("acting_statistics", ("own", "at_sending")),
                              ("encoder_norm", ("batch", "group", "none")),
                              ("reconstruction", ("mse", "foreground", "rare"))):
            v = getattr(self, name)
            _check(v in allowed, name, v, f"must be one of {allowed}")
        if self.encoder == "keypoints":
            _check(self.feature_dim % 2 == 0, "feature_dim", self.feature_dim,
                   "must be even with encoder='keypoints' (an x and a y per keypoint)")
        _check(self.foreground_weight >= 0, "foreground_weight", self.foreground_weight, "must be >= 0")
        _check(0 < self.rare_share <= 1, "rare_share", self.rare_share, "must be in (0, 1]")
        _check(self.encoder_pretrain_updates >= 0, "encoder_pretrain_updates",
               self.encoder_pretrain_updates, "must be >= 0")
        _check(self.encoder_pretrain_lag >= 0, "encoder_pretrain_lag", self.encoder_pretrain_lag, "must be >= 0")
        _check(self.encoder_pretrain_step >= 1, "encoder_pretrain_step", self.encoder_pretrain_step,
               "must be >= 1")
        _check(0 <= self.encoder_ema <= 1, "encoder_ema", self.encoder_ema, "must be in [0, 1]")
        _check(self.augment_shift >= 0, "augment_shift", self.augment_shift, "must be >= 0")
        _check(self.message_size >= 0, "message_size", self.message_size, "must be >= 0")
        _check(self.message_age_steps >= 0, "message_age_steps", self.message_age_steps, "must be >= 0")
        _check(not self.message_hold or self.message_age_steps > 0, "message_hold", self.message_hold,
               f"needs message_age_steps > 0 (is {self.message_age_steps}): the ages tell a held message from a "
               "fresh one")
        _check(self.feature_dim >= 1, "feature_dim", self.feature_dim, "must be >= 1")
        _check(self.conv_channels >= 1, "conv_channels", self.conv_channels, "must be >= 1")
        _check(1 <= self.conv_layers <= 8, "conv_layers", self.conv_layers, "must be in 1..8")
        _check(self.hidden >= 1, "hidden", self.hidden, "must be >= 1")
        _check(self.hidden_layers >= 1, "hidden_layers", self.hidden_layers, "must be >= 1")
        for name in ("actor_lr", "encoder_lr"):
            v = getattr(self, name)
            _check(v > 0, name, v, "must be > 0")
        for name in ("actor_lr_power", "encoder_lr_power", "action_l2", "message_l2", "pre_tanh_bound",
                     "message_reconstruction", "message_q_weight", "noise_std",
                     "noise_std_final", "message_noise_std", "message_noise_std_final"):
            v = getattr(self, name)
            _check(v >= 0, name, v, "must be >= 0")
        _check(self.message_q_weight > 0 or self.message_reconstruction > 0, "message_q_weight",
               self.message_q_weight, "0 needs message_reconstruction > 0 (else nothing trains the messages)")
        _check(not self.message_code_given_listeners or self.message_reconstruction > 0,
               "message_code_given_listeners", self.message_code_given_listeners,
               "needs message_reconstruction > 0 (it changes what the message decoder reads)")
        _check(self.lr_decay_steps >= 1, "lr_decay_steps", self.lr_decay_steps, "must be >= 1")
        _check(0 < self.tau <= 1, "tau", self.tau, "must be in (0, 1]")
        _check(self.noise_decay_steps >= 1, "noise_decay_steps", self.noise_decay_steps,
               "must be >= 1")
        _check(self.image_buffer_size >= 1, "image_buffer_size", self.image_buffer_size,
               "must be >= 1")
        _check(self.encoder_batch >= 1, "encoder_batch", self.encoder_batch, "must be >= 1")
        _check(self.encoder_micro_batch >= 0, "encoder_micro_batch", self.encoder_micro_batch,
               "must be >= 0 (0: the whole batch at once)")
