"""One agent's learner: actor-encoder, target actor, image buffer, exploration, updates.

Everything here takes and returns plain tensors / ndarrays so that an agent node can run the
same calls with the tensors arriving from (and going to) the critic over the bus:

- ``abstract_observation(vector, image, received)`` -> o_i (what goes to the critic)
- ``act(o_i, env_step, explore)`` -> extended action a_i = (actuator, message) in [-1,1]
- ``policy_actions(o_batch)`` -> mu_i(o_i) and ``target_actions(o'_batch)`` -> mu'_i(o'_i)
- ``policy_gradient_step(o_batch, dq_da)`` applies the critic's dQ/da_i to the actor
- ``soft_update_target()``; ``round_actions`` and ``apply_q_gradient`` (the step plus the soft
  update) are this agent's part of the update round of ``critic.rounds``
- ``observe_image(v)`` and ``encoder_step()`` for the autoencoder;
- with the actors trained at the critic (``LearnConfig.actors_learn_at``): the critic's copy
  (``actor_only``) plays the update round's part at the critic and gives its ``actor_weights``;
  the agent acts with them (``load_actor_weights``).

Device: the networks, optimiser state and update tensors live on ``device`` (see
``common.device``); every call takes CPU tensors / ndarrays (or tensors on any device) and returns
CPU ones, and ``state_dict`` is all CPU, so nodes and checkpoints never see the device.

Design choice (docs/architecture.md): the replay holds the features f(v) computed at collection time, never
images, so the policy gradient trains the actor head on top of features; the encoder learns by reconstruction
on the local image buffer at the slowest time scale (or is frozen after a pre-training burst,
``agents.pretraining``), which keeps the stored features' lag behind the current encoder small.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence

import numpy as np
import torch

from agents.config import AgentConfig
from agents.image_buffer import ImageBuffer
from agents.message_code import MessageCode, check_code_trained, codes_messages
from agents.networks import ActorHead, as_float_image, make_autoencoder, random_shift
from agents.pretraining import PretrainingBurst
from agents.reconstruction import backward_in_parts, pixel_weights
from agents.schedules import linear_decay
from common.device import CPU, to_cpu
from common.nn import RunningNorm, flat_size, flat_weights, load_flat_weights, soft_update
from common.optim import Adam, LambdaSchedule
from common.schedules import step_size_factor
from protocol.layout import AgentLayout

AgentSpec = AgentLayout
"""The agent side's name for the layout contract ``protocol.layout.AgentLayout``."""


MAX_ACTOR_WEIGHT = 1e4
"""Largest parameter magnitude of an actor's weights the agent accepts from the critic (trained ones are below 10)."""


NORM_ROWS_MAX = 256
"""Observations the critic's copy of an actor queues at most before folding them into its statistics."""

SATURATED = 0.99
"""An action entry beyond this magnitude counts as saturated in ``actor_saturated_fraction`` (tanh' < 0.02)."""


class AgentLearner:
    """Actor-encoder of one agent with its optimisers, schedules and local image buffer."""

    def __init__(self, spec: AgentSpec, config: AgentConfig, seed: int = 0, device: torch.device = CPU,
                 actor_only: bool = False, keeps_images: bool = True,
                 listener_obs_dims: Sequence[int] | None = None) -> None:
        """``actor_only``: the critic's copy of the actor (``LearnConfig.actors_learn_at = "critic"``), without
        autoencoder or images (the autoencoder is built and dropped all the same, so that the copy starts from this
        agent's weights). ``keeps_images`` False: nothing reads the images after the pre-training burst (a frozen
        encoder), so the buffer is freed when it starts. ``listener_obs_dims``: with
        ``AgentConfig.message_code_given_listeners``, the ``own_obs_dim`` of each agent that hears this one, in team
        order, which the message decoder reads beside the message; None: this learner has no message decoder (it is
        not where the actor is trained: only the critic's copies, which know the team, train the code)."""
        self.spec, self.config = spec, config
        self.device = device
        self.rng = np.random.default_rng(seed)
        gen_state = torch.random.get_rng_state()
        torch.manual_seed(seed)
        self.encoder = self.decoder = self.feature_encoder = None
        self.image_buffer = None
        self.keeps_images = keeps_images
        self.pretraining: PretrainingBurst | None = None  # while its thread runs (agents.pretraining)
        if spec.image_shape is not None and actor_only:
            make_autoencoder(spec.image_shape, spec.feature_dim, config)  # the same draws before the actor's
        elif spec.image_shape is not None:
            # Built on the CPU from the seed, then moved: the same initial weights on every device.
            self.encoder, self.decoder = make_autoencoder(spec.image_shape, spec.feature_dim, config)
            self.encoder.to(device)
            self.decoder.to(device)
            self.encoder.eval()
            # What makes the features the critic and the actor see: the encoder itself, or its slow
            # moving average (``encoder_ema``), which no gradient touches.
            self.feature_encoder = self.encoder
            if config.encoder_ema > 0:
                self.feature_encoder = copy.deepcopy(self.encoder)
                for p in self.feature_encoder.parameters():
                    p.requires_grad_(False)
            self.ae_opt = Adam(list(self.encoder.parameters()) + list(self.decoder.parameters()), lr=config.encoder_lr)
            self.ae_sched = LambdaSchedule(
                self.ae_opt, lambda t: step_size_factor(t, config.lr_decay_steps, config.encoder_lr_power))
            self.image_buffer = ImageBuffer(config.image_buffer_size, spec.image_shape)
            # Running mean of the reconstruction targets: the "background" that the
            # foreground-weighted loss measures pixels against.
            self.target_mean = torch.zeros(0, device=device)
            self._drift: dict[str, np.ndarray] = {}  # feature_drift's fixed "images" and their last "features"
        self.actor = self.target_actor = None
        if spec.ext_action_dim > 0:
            self.actor = ActorHead(spec.obs_dim, spec.vector_dim, spec.ext_action_dim,
                                   config.hidden, config.hidden_layers).to(device)
            self.target_actor = copy.deepcopy(self.actor)
            for p in self.target_actor.parameters():
                p.requires_grad_(False)
            self.actor_opt = Adam(self.actor.parameters(), lr=config.actor_lr, foreach=True)
            self.actor_sched = LambdaSchedule(
                self.actor_opt, lambda t: step_size_factor(t, config.lr_decay_steps, config.actor_lr_power))
        self.message_code: MessageCode | None = None
        given = config.message_code_given_listeners
        if codes_messages(spec, config) and (not given or listener_obs_dims is not None):
            # Built after the actor, so the actor's initial weights do not depend on it; not part of the actor,
            # so nothing of it crosses the wire (actor_weights).
            self.message_code = MessageCode(spec, config, sum(listener_obs_dims) if given else 0, device)
        torch.random.set_rng_state(gen_state)
        self._scratch_actor: ActorHead | None = None  # where sent weights are checked before they are used
        self._norm_rows: list[np.ndarray] = []  # the critic's copy: observations not yet in its statistics
        self.own_norm: RunningNorm | None = None
        """With ``AgentConfig.acting_statistics = "at_sending"``, once weights came: the statistics of what the agent
        acts on, kept up to date beside the actor's own, which stay as they were at the last sending."""
        self.actor_updates = 0
        self.encoder_updates = 0

    # ----------------------------------------------------------------- acting
    def encode(self, images: np.ndarray) -> np.ndarray:
        """Images (B,C,H,W) uint8 -> features (B, D) float32 with the encoder in eval mode."""
        if self.encoder is None:
            return np.zeros((len(images), 0), dtype=np.float32)
        self.feature_encoder.eval()
        # Inference mode, not just no_grad: no tensor of it outlives the call, and the per-op bookkeeping it skips was
        # a fifth of an encoding (the same numbers).
        with torch.inference_mode():
            return self.feature_encoder(torch.as_tensor(np.asarray(images)).to(self.device)).cpu().numpy()

    def abstract_observation(self, vector: np.ndarray | None, image: np.ndarray | None,
                             received: np.ndarray | None) -> np.ndarray:
        """o_i = concat(vector obs, f(v), received), float32 of size spec.obs_dim; ``received``: the received
        messages, then their ages where the layout has them (``agents.messages.Hearing``)."""
        parts = []
        if self.spec.vector_dim:
            parts.append(np.asarray(vector, dtype=np.float32).reshape(-1))
        if self.spec.image_shape is not None:
            parts.append(self.encode(np.asarray(image)[None])[0])
        if self.spec.received_dim or self.spec.age_dim:
            parts.append(np.asarray(received, dtype=np.float32).reshape(-1))
        if not parts:
            return np.zeros(0, dtype=np.float32)
        return np.concatenate(parts).astype(np.float32)

    def noise_std(self, env_step: int) -> tuple[float, float]:
        """(actuator std, message std) of the exploration noise at this env step."""
        c = self.config
        return (linear_decay(env_step, c.noise_std, c.noise_std_final, c.noise_decay_steps),
                linear_decay(env_step, c.message_noise_std, c.message_noise_std_final,
                             c.noise_decay_steps))

    @torch.no_grad()
    def act(self, obs: np.ndarray, env_step: int = 0, explore: bool = True) -> np.ndarray:
        """Extended action for one abstract observation (obs_dim,) -> (ext_action_dim,).

        With ``explore`` the vector-obs statistics are updated and decaying Gaussian noise is
        added to the actuator part (and, if configured, to the message), then clipped to [-1,1].
        """
        if self.actor is None:
            return np.zeros(0, dtype=np.float32)
        return self.act_batch(np.asarray(obs, dtype=np.float32).reshape(1, -1), [env_step], explore)[0]

    @torch.no_grad()
    def act_batch(self, obs: np.ndarray, env_steps: list[int], explore: bool = True) -> np.ndarray:
        """``act`` for B observations at once (B, obs_dim) -> (B, ext_action_dim), one forward pass (rollout
        groups acting together); row b's noise follows ``env_steps[b]``, drawn in row order."""
        if self.actor is None:
            return np.zeros((len(obs), 0), dtype=np.float32)
        o = torch.as_tensor(np.asarray(obs, dtype=np.float32)).reshape(len(obs), -1).to(self.device)
        if explore and self.actor.norm is not None:  # also with the actors at the critic: see load_actor_weights
            (self.actor.norm if self.own_norm is None else self.own_norm).update(o[:, : self.spec.vector_dim])
        a = self.actor(o)[0].cpu().numpy().copy()
        if explore:
            k = self.spec.action_dim
            for row, env_step in zip(a, env_steps, strict=True):
                s_act, s_msg = self.noise_std(env_step)
                if k and s_act > 0:
                    row[:k] += s_act * self.rng.standard_normal(k)
                if self.spec.message_dim and s_msg > 0:
                    row[k:] += s_msg * self.rng.standard_normal(self.spec.message_dim)
            a = np.clip(a, -1.0, 1.0)
        return a.astype(np.float32)

    def random_action(self) -> np.ndarray:
        """Uniform random extended action in [-1,1] (warm-up before learning starts)."""
        return self.rng.uniform(-1, 1, self.spec.ext_action_dim).astype(np.float32)

    # ---------------------------------------------------------- actor update round
    @torch.no_grad()
    def policy_actions(self, obs: torch.Tensor) -> torch.Tensor:
        """mu_i(o_i) for a batch (M, obs_dim) -> (M, ext_action_dim)."""
        if self.actor is None:
            return torch.zeros(obs.shape[0], 0)
        return self.actor(obs.to(self.device).float())[0].cpu()

    def differentiable_actions(self, obs: torch.Tensor) -> torch.Tensor:
        """mu_i(o_i) for a batch (M, obs_dim) -> (M, ext_action_dim) on ``device``, differentiable in ``obs`` (the
        critic's copy: ``critic.rounds.listener_message_gradients`` follows a message through this listener)."""
        if self.actor is None:
            return torch.zeros(obs.shape[0], 0, device=self.device)
        self._fold_norm()
        return self.actor(obs.to(self.device).float())[0]

    @torch.no_grad()
    def target_actions(self, next_obs: torch.Tensor) -> torch.Tensor:
        """mu'_i(o'_i) of the target actor for a batch (M, obs_dim) -> (M, ext_action_dim)."""
        if self.target_actor is None:
            return torch.zeros(next_obs.shape[0], 0)
        return self.target_actor(next_obs.to(self.device).float())[0].cpu()

    @property
    def message_decoder(self) -> torch.nn.Linear | None:
        """The linear decoder of ``AgentConfig.message_reconstruction`` (``agents.message_code``), None without."""
        return None if self.message_code is None else self.message_code.decoder

    @property
    def message_code_given(self) -> bool:
        """Whether this actor's step needs its listeners' own observations (``message_code_given_listeners``)."""
        return self.message_code is not None and self.message_code.given_dim > 0

    def own_observation(self, obs: torch.Tensor) -> torch.Tensor:
        """The own part of o (M, obs_dim) -> (M, own_obs_dim) on ``device``, normalised as this agent's actor sees
        it, detached: what a speaker's message decoder reads of this listener (``message_code_given_listeners``)."""
        obs = obs.to(self.device).float()
        if self.actor is not None:
            self._fold_norm()
            obs = self.actor.normalize(obs)
        return obs[:, : self.spec.own_obs_dim].detach()

    def policy_gradient_step(self, obs: torch.Tensor, dq_da: torch.Tensor,
                             given: torch.Tensor | None = None) -> dict[str, float]:
        """One actor step from the critic's per-sample gradients dQ/da_i (M, ext_action_dim).

        Minimises the surrogate -(1/M) sum_m <dq_da_m, mu(o_m)>, whose gradient is exactly
        -(1/M) sum_m dQ/da_i * dmu/dtheta (the sampled deterministic policy gradient). ``given``: with
        ``message_code_given_listeners``, the listeners' ``own_observation`` of the same rows, side by side in
        team order (M, sum of their own_obs_dim).
        """
        if self.actor is None:
            return {}
        check_code_trained(self.spec, self.config, self.message_code)
        obs, dq_da = obs.to(self.device).float(), dq_da.detach().to(self.device).float()
        pushed = dq_da
        if self.config.message_q_weight != 1.0 and self.spec.message_dim:
            pushed = dq_da.clone()
            pushed[:, self.spec.action_dim:] *= self.config.message_q_weight
        act, pre = self.actor(obs)
        loss = -(act * pushed).sum(1).mean()
        if self.config.action_l2 > 0:
            loss = loss + self.config.action_l2 * (pre**2).mean()
        if self.config.pre_tanh_bound > 0:
            loss = loss + (torch.relu(pre.abs() - self.config.pre_tanh_bound) ** 2).mean()
        if self.config.message_l2 > 0 and self.spec.message_dim:
            loss = loss + self.config.message_l2 * (pre[:, self.spec.action_dim:] ** 2).mean()
        extra: dict[str, float] = {}
        if self.message_code is not None:
            own = self.actor.normalize(obs)[:, : self.spec.own_obs_dim].detach()  # as the actor sees it
            error, minimised = self.message_code.losses(own, act, given)
            loss = loss + self.config.message_reconstruction * minimised
            self.message_code.opt.zero_grad(set_to_none=True)
            extra["message_reconstruction_error"] = float(error.detach())
        self.actor_opt.zero_grad(set_to_none=True)
        loss.backward()
        gnorm = torch.sqrt(sum((p.grad**2).sum() for p in self.actor.parameters()))
        lr = self.actor_opt.param_groups[0]["lr"]
        self.actor_opt.step()
        self.actor_sched.step()
        if self.message_code is not None:
            self.message_code.opt.step()
        self.actor_updates += 1
        # A saturated tanh passes no gradient, so an actor pinned at its bounds stays there (action_l2 pulls it back)
        return {**extra, "actor_grad_norm": float(gnorm), "actor_lr": lr,
                "dq_da_abs_mean": float(dq_da.abs().mean()),
                "actor_pre_tanh_abs_mean": float(pre.detach().abs().mean()),
                "actor_saturated_fraction": float((act.detach().abs() > SATURATED).float().mean())}

    def soft_update_target(self) -> None:
        """theta' <- tau*theta + (1-tau)*theta' (running-norm buffers are copied)."""
        if self.actor is not None:
            soft_update(self.target_actor, self.actor, self.config.tau)

    def round_actions(self, next_obs: torch.Tensor, obs: torch.Tensor | None = None
                      ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """This agent's part of an update round: mu'_i(o'_i), and mu_i(o_i) when ``obs`` is given
        (an actor round follows)."""
        self._fold_norm()
        return self.target_actions(next_obs), (None if obs is None else self.policy_actions(obs))

    def apply_q_gradient(self, obs: torch.Tensor, dq_da: torch.Tensor,
                         given: torch.Tensor | None = None) -> dict[str, float]:
        """The end of an actor round: one actor step from dQ/da_i (``given``: see ``policy_gradient_step``), then
        the soft target update."""
        metrics = self.policy_gradient_step(obs, dq_da, given)
        self.soft_update_target()
        return metrics

    # ------------------------------------------- actors trained at the critic
    def observe_for_norm(self, obs: np.ndarray) -> None:
        """The critic's copy of this actor: its running statistics take in what the agent acts on, as the agent's
        own would (the critic calls this once the step's rounds are done). Queued and folded in before the actor is
        next used (``_fold_norm``), as the critic folds its own: a torch update per frame costs more than storing it."""
        if self.actor is not None and self.actor.norm is not None:
            self._norm_rows.append(np.asarray(obs, np.float32)[: self.spec.vector_dim])
            if len(self._norm_rows) >= NORM_ROWS_MAX:
                self._fold_norm()

    def _fold_norm(self) -> None:
        """The queued observations into the running statistics, bit for bit as one update each
        (``RunningNorm.update_rows``)."""
        if self._norm_rows:
            self.actor.norm.update_rows(np.stack(self._norm_rows))
            self._norm_rows = []

    def actor_weights(self) -> np.ndarray:
        """The actor's parameters and running statistics as one float32 vector (``common.nn.flat_weights``)."""
        if self.actor is None:
            return np.zeros(0, np.float32)
        self._fold_norm()
        return flat_weights(self.actor)

    def actor_weights_size(self) -> int:
        return flat_size(self.actor) if self.actor is not None else 0

    def load_actor_weights(self, flat: np.ndarray) -> None:
        """Act with the parameters of ``flat`` (``actor_weights`` of the critic's copy) from now on. ValueError, and
        the actor unchanged, for weights no actor could have: the wrong size, parameters beyond
        ``MAX_ACTOR_WEIGHT``, running statistics with a variance below zero, or actions that are not finite.

        The agent keeps its own running statistics, updated as it acts: the copy's take in the same observations
        (``observe_for_norm``: what this agent acts on), so the sent ones are the same, only older by the lag, and
        rounded by the wire. So the statistics never lag, and with weights every transition as float32 the agent acts
        as the paper's round would have it act, bit for bit.

        With ``AgentConfig.acting_statistics = "at_sending"`` it acts until the next sending with its own statistics
        as they are now, when the parameters come (``own_norm`` takes in what it acts on meanwhile): the parameters
        with the statistics they were trained with, exact, where the sent ones are rounded by the wire."""
        if self.actor is None:
            return
        if self._scratch_actor is None:
            self._scratch_actor = copy.deepcopy(self.actor)
        scratch = self._scratch_actor
        load_flat_weights(scratch, flat)
        with torch.no_grad():
            if any(float(p.abs().max()) > MAX_ACTOR_WEIGHT for p in scratch.parameters()):
                raise ValueError(f"a parameter beyond {MAX_ACTOR_WEIGHT:g}")
            if scratch.norm is not None:
                if float(scratch.norm.var.min()) < 0 or float(scratch.norm.count) <= 0:
                    raise ValueError("running statistics with a negative variance or count")
                scratch.norm.load_state_dict(self.actor.norm.state_dict())  # what the agent will act with
            # Zeros and a fixed spread in [-1, 1]: no draw from torch's generator, which the learners share.
            probe = torch.stack([torch.zeros(self.spec.obs_dim), torch.linspace(-1.0, 1.0, self.spec.obs_dim)])
            probe = probe.to(self.device)
            if not torch.isfinite(scratch(probe)[1]).all():
                raise ValueError("actions that are not finite")
            for mine, sent in zip(self.actor.parameters(), scratch.parameters(), strict=True):
                mine.copy_(sent)
            if self.actor.norm is not None and self.config.acting_statistics == "at_sending":
                if self.own_norm is None:
                    self.own_norm = copy.deepcopy(self.actor.norm)
                self.actor.norm.load_state_dict(self.own_norm.state_dict())

    # --------------------------------------------------------------- autoencoder
    def observe_image(self, image: np.ndarray) -> None:
        """Store a raw camera image (C,H,W) uint8 in the local image buffer."""
        if self.image_buffer is not None:
            self.image_buffer.add(image)

    def reconstruction_loss(self, images: torch.Tensor, track_background: bool = False,
                            shifts: torch.Tensor | None = None, micro_batch: int = 0) -> torch.Tensor:
        """Squared error between g(f(v)) and the decoder's target (the image, in [0,1]).

        ``reconstruction="mse"``: the plain mean. ``"foreground"``: pixels that differ from
        the running mean image (what is not background: the person, the other UAV) weigh
        ``1 + foreground_weight`` times more, so a few-pixel target is not ignored. ``"rare"``: the same for
        pixels of a rare colour in their own image (``rare_pixels``), with no mean image of one city.

        ``shifts`` (B, 2), with ``augment_shift`` > 0: the images are randomly shifted first
        (``agents.networks.random_shift``), and so are the mean images they are compared with,
        so what never moves still cancels; the running means follow the unshifted images.
        ``micro_batch`` M with 0 < M < B: back-propagated here, M images at a time, and returned detached
        (``agents.reconstruction.backward_in_parts``)."""
        pad = self.config.augment_shift if shifts is not None else 0
        inputs = random_shift(images, shifts, pad) if pad else images
        target = self.decoder.target(inputs)
        input_mean = getattr(self.encoder, "input_mean", None)
        # What the encoder subtracts, as it was before _track_background moves it.
        mean = None if input_mean is None else random_shift(input_mean, shifts, pad) if pad else input_mean.clone()

        def errors(part: slice = slice(None)) -> torch.Tensor:
            x = inputs[part]
            features = self.encoder(x) if mean is None else self.encoder(x, mean[part] if mean.dim() == 4 else mean)
            return (self.decoder(features) - target[part]) ** 2

        if track_background:
            self._track_background(images, self.decoder.target(images) if pad else target)
        c = self.config
        weight = pixel_weights(c.reconstruction, target, self.target_mean, c.foreground_weight, c.rare_share,
                               shifts, pad, inputs.shape[-1])  # None: a plain mean
        if 0 < micro_batch < len(images):
            return backward_in_parts(errors, len(images), micro_batch, target.numel(), weight)
        error = errors()
        return error.mean() if weight is None else (weight * error).mean() / weight.mean()

    @torch.no_grad()
    def _track_background(self, images: torch.Tensor, target: torch.Tensor) -> None:
        """Running means (rate 0.01 per batch) of the decoder's targets, for the foreground
        weights, and of the inputs, which the keypoint encoder subtracts."""
        batch_mean = target.mean(0)
        first = self.target_mean.shape != batch_mean.shape
        if first:
            self.target_mean = batch_mean.clone()
        else:
            self.target_mean.lerp_(batch_mean, 0.01)
        input_mean = getattr(self.encoder, "input_mean", None)
        if input_mean is not None and self.config.subtract_mean_image:
            batch_input = as_float_image(images).mean(0)
            if first:
                input_mean.copy_(batch_input)
            else:
                input_mean.lerp_(batch_input, 0.01)

    def scheduled_encoder_steps(self, step: int, every: int) -> dict[str, float]:
        """The autoencoder updates that env step ``step`` (1-based) calls for.

        Without pre-training: one update every ``every`` steps. With ``encoder_pretrain_updates`` N > 0: none
        before ``encoder_pretrain_step``; there, N updates on the images of the warm-up (random actions), at once
        with ``encoder_pretrain_lag`` 0, else on a thread, taken ``encoder_pretrain_lag`` steps later
        (``agents.pretraining``); then one every ``every`` steps, or none with ``every`` 0 (frozen)."""
        c = self.config
        if self.encoder is None or (c.encoder_pretrain_updates > 0 and step < c.encoder_pretrain_step):
            return {}
        if c.encoder_pretrain_updates > 0 and self.encoder_updates == 0:  # or passed, catching up after a restart
            return {f"pretrain_{k}": v for k, v in self._pretraining_steps(step).items()}
        if every == 0 or step % every:
            return {}
        return self.encoder_step()

    def _pretraining_steps(self, step: int) -> dict[str, float]:
        """The burst: at once (lag 0), or started on a thread and taken when due (``agents.pretraining``)."""
        c = self.config
        if c.encoder_pretrain_lag == 0:
            metrics: dict[str, float] = {}
            for _ in range(c.encoder_pretrain_updates):
                metrics = self.encoder_step()
            self._release_images()
            return metrics
        if self.pretraining is None:  # on the images seen so far, with a seed drawn now
            images = self.image_buffer.copy() if self.keeps_images else self.image_buffer  # else read by none after
            self.pretraining = PretrainingBurst(self, images, int(self.rng.integers(2**63)))
            self._release_images()
        if step < c.encoder_pretrain_step + c.encoder_pretrain_lag:
            self.pretraining.keep_pace((step - c.encoder_pretrain_step) / c.encoder_pretrain_lag)
            return {}
        metrics, self.pretraining = self.pretraining.finish(self), None
        return metrics

    def _release_images(self) -> None:  # keep the drift images; free the buffer if nothing reads it after the burst
        self._drift_images()
        if not self.keeps_images:
            self.image_buffer = ImageBuffer.closed_like(self.image_buffer)

    def feature_drift(self) -> dict[str, float]:
        """How far the features of a fixed image set moved since the last call.

        The set is the first 64 images of the local buffer, fixed at the first call; the
        figure is the mean L2 norm of f_now(v) - f_then(v), next to the mean feature norm."""
        images = self._drift_images() if self.encoder is not None else None
        if images is None:
            return {}
        features = self.encode(images)
        out = {"feature_norm": float(np.linalg.norm(features, axis=1).mean())}
        if "features" in self._drift:
            out["feature_drift"] = float(np.linalg.norm(features - self._drift["features"], axis=1).mean())
        self._drift["features"] = features
        return out

    def _drift_images(self) -> np.ndarray | None:
        """feature_drift's image set: the buffer's first 64 images, fixed once there are any."""
        if "images" not in self._drift and len(self.image_buffer):
            self._drift["images"] = self.image_buffer.images[: min(64, len(self.image_buffer))].copy()
        return self._drift.get("images")

    def encoder_step(self, images: np.ndarray | None = None) -> dict[str, float]:
        """One autoencoder step on a batch from the image buffer (or the given images)."""
        if self.encoder is None or (images is None and len(self.image_buffer) == 0):
            return {}
        if images is None:
            images = self.image_buffer.sample(self.config.encoder_batch, self.rng)
        shifts = None
        if self.config.augment_shift:
            shifts = torch.as_tensor(self.rng.integers(0, 2 * self.config.augment_shift + 1, (len(images), 2)))
        self.encoder.train()
        self.decoder.train()
        self.ae_opt.zero_grad(set_to_none=True)
        # Batch normalisation's statistics are the whole batch's: it goes through at once.
        micro_batch = self.config.encoder_micro_batch if self.config.encoder_norm != "batch" else 0
        loss = self.reconstruction_loss(torch.as_tensor(images).to(self.device), track_background=True,
                                        shifts=shifts, micro_batch=micro_batch)
        if not 0 < micro_batch < len(images):  # else back-propagated part by part already
            loss.backward()
        lr = self.ae_opt.param_groups[0]["lr"]
        self.ae_opt.step()
        self.ae_sched.step()
        self._encoder_stepped()
        self.encoder_updates += 1
        return {"ae_loss": float(loss.detach()), "encoder_lr": lr}

    def feature_gradient_step(self, images: np.ndarray, dl_df: torch.Tensor, weight: float) -> dict[str, float]:
        """One encoder step down the critic's TD loss: ``images`` (B,C,H,W) are the ones this agent kept onboard
        for B sampled steps, ``dl_df`` (B, D) the critic's dl/df for their features (the feature part of
        ``CentralCritic.update``'s observation gradients, which carry the loss's 1/M). Minimises
        ``weight`` * sum_b <dl_df_b, f(v_b)>, whose gradient is ``weight`` times the TD loss's own gradient
        through these samples' features (the chain rule), with the autoencoder's optimiser: the slowest time
        scale, beside reconstruction (SAC-AE's critic gradient into the encoder, the paper's future work). The
        decoder is untouched."""
        if self.encoder is None or len(images) == 0:
            return {}
        g = dl_df.detach().to(self.device).float()
        self.encoder.train()
        features = self.encoder(torch.as_tensor(np.asarray(images)).to(self.device))
        loss = weight * (features * g).sum()
        self.ae_opt.zero_grad(set_to_none=True)
        loss.backward()
        gnorm = torch.sqrt(sum((p.grad**2).sum() for p in self.encoder.parameters() if p.grad is not None))
        self.ae_opt.step()
        self._encoder_stepped()
        return {"feature_gradient_norm": float(gnorm), "dl_df_abs_mean": float(g.abs().mean())}

    def _encoder_stepped(self) -> None:
        """After any encoder step: back to eval mode, and the moving-average feature encoder follows."""
        self.encoder.eval()
        self.decoder.eval()
        if self.feature_encoder is not self.encoder:
            soft_update(self.feature_encoder, self.encoder, self.config.encoder_ema)

    # --------------------------------------------------------------- state
    def state_dict(self) -> dict:
        if self.actor is not None:
            self._fold_norm()
        s: dict = {"rng": self.rng.bit_generator.state, "actor_updates": self.actor_updates,
                   "encoder_updates": self.encoder_updates}
        # All CPU (common.device.to_cpu), so a checkpoint made on a GPU loads anywhere.
        if self.actor is not None:
            s.update(actor=self.actor.state_dict(), target_actor=self.target_actor.state_dict(),
                     actor_opt=self.actor_opt.state_dict(),
                     actor_sched=self.actor_sched.state_dict())
            if self.own_norm is not None:  # acting with the statistics at the last sending: the running ones too
                s["own_norm"] = self.own_norm.state_dict()
        if self.message_code is not None:
            s.update(self.message_code.state_dict())
        if self.encoder is not None:
            s.update(encoder=self.encoder.state_dict(), decoder=self.decoder.state_dict(),
                     ae_opt=self.ae_opt.state_dict(), ae_sched=self.ae_sched.state_dict(),
                     image_buffer=self.image_buffer.state_dict(), target_mean=self.target_mean)
            if self.feature_encoder is not self.encoder:
                s["feature_encoder"] = self.feature_encoder.state_dict()
            if self.pretraining is not None:
                s["pretraining"] = self.pretraining.state_dict()
        return to_cpu(s)

    def load_state_dict(self, s: dict) -> None:
        self._norm_rows = []
        self.rng.bit_generator.state = s["rng"]
        self.actor_updates, self.encoder_updates = s["actor_updates"], s["encoder_updates"]
        if self.actor is not None:
            self.actor.load_state_dict(s["actor"])
            self.target_actor.load_state_dict(s["target_actor"])
            self.actor_opt.load_state_dict(s["actor_opt"])
            self.actor_sched.load_state_dict(s["actor_sched"])
            self.own_norm = None
            if "own_norm" in s and self.actor.norm is not None:
                self.own_norm = copy.deepcopy(self.actor.norm)
                self.own_norm.load_state_dict(s["own_norm"])
        if self.message_code is not None:
            self.message_code.load_state_dict(s)
        if self.encoder is not None:
            self.encoder.load_state_dict(s["encoder"])
            if self.feature_encoder is not self.encoder:  # a checkpoint without one: start from the encoder
                self.feature_encoder.load_state_dict(s.get("feature_encoder", s["encoder"]))
            self.decoder.load_state_dict(s["decoder"])
            self.ae_opt.load_state_dict(s["ae_opt"])
            self.ae_sched.load_state_dict(s["ae_sched"])
            self.image_buffer.load_state_dict(s["image_buffer"])
            self.target_mean = s.get("target_mean", torch.zeros(0)).clone().to(self.device)
            # Last: the burst's thread starts from the autoencoder as loaded.
            self.pretraining = PretrainingBurst.resume(self, s["pretraining"]) if "pretraining" in s else None
