"""The message code of ``AgentConfig.message_reconstruction``: a linear decoder from a speaker's message back to
what the speaker observes, its optimiser, and its loss.

With ``AgentConfig.message_code_given_listeners`` the decoder also reads what the listeners already know (each
listener's own part of its observation, normalised as its actor sees it, with no gradient into it): the part of
the speaker's observation that is linearly predictable from those costs the message nothing, so its capacity goes
to the rest. Nothing of this crosses the wire: the decoder lives where the speaker's actor is trained.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from agents.config import AgentConfig
from common.optim import Adam
from protocol.layout import AgentLayout


def codes_messages(spec: AgentLayout, config: AgentConfig) -> bool:
    """Whether this agent's message is trained as a code of its own observation (it speaks and observes)."""
    return config.message_reconstruction > 0 and bool(spec.message_dim) and bool(spec.own_obs_dim)


class MessageCode:
    """Linear decoder (message[, listeners' own observations]) -> the speaker's own observation, with its Adam."""

    def __init__(self, spec: AgentLayout, config: AgentConfig, given_dim: int, device: torch.device) -> None:
        """``given_dim``: the size of the listeners' own observations the decoder reads beside the message (0: the
        message alone, as without ``message_code_given_listeners``)."""
        self.message_start = spec.action_dim
        self.given_dim = given_dim
        self.decoder = torch.nn.Linear(spec.message_dim + given_dim, spec.own_obs_dim).to(device)
        self.opt = Adam(self.decoder.parameters(), lr=config.actor_lr)

    def losses(self, own: torch.Tensor, actions: torch.Tensor, given: torch.Tensor | None = None
               ) -> tuple[torch.Tensor, torch.Tensor]:
        """(error, loss): the mean squared error of the decoder's reading of the messages in ``actions``
        (M, ext_action_dim), and of ``given`` (M, given_dim), against ``own`` (M, own_obs_dim, detached), and what the
        step minimises, differentiable in the messages and the decoder, never in ``given``. Without ``given`` the two
        are one: the decoder's error.

        With ``given`` the decoder's columns for it and its bias are fitted to ``own`` from ``given`` alone, and its
        columns for the message to what that leaves (the rest). Fitted jointly, a message could go on saying what the
        listeners know, mixed with the rest, and the decoder cancel it with what they know: the message still
        spends itself on it (measured in tests/test_message_code_given.py)."""
        messages = actions[:, self.message_start:]
        if not self.given_dim:
            if given is not None:
                raise ValueError("listeners' observations given to a message decoder that reads none (it was built "
                                 "without AgentConfig.message_code_given_listeners)")
            error = ((self.decoder(messages) - own) ** 2).mean()
            return error, error
        if given is None or given.shape != (len(messages), self.given_dim):
            shape = None if given is None else tuple(given.shape)
            raise ValueError(f"AgentConfig.message_code_given_listeners: the message decoder reads "
                             f"{self.given_dim} numbers of the listeners' observations per row, got {shape}")
        width = messages.shape[1]
        known = F.linear(given.to(messages.device).float().detach(), self.decoder.weight[:, width:], self.decoder.bias)
        known_error = ((known - own) ** 2).mean()
        error = ((F.linear(messages, self.decoder.weight[:, :width]) + known.detach() - own) ** 2).mean()
        return error, error + known_error

    def state_dict(self) -> dict:
        s = {"message_decoder": self.decoder.state_dict(), "message_decoder_opt": self.opt.state_dict()}
        if self.given_dim:  # left out without it, so that the checkpoints made before it are the same
            s["message_decoder_given"] = self.given_dim
        return s

    def load_state_dict(self, s: dict) -> None:
        """From a learner's state (``AgentLearner.state_dict``); ValueError for one made without a message decoder,
        or with a decoder that reads another number of the listeners' observations."""
        if "message_decoder" not in s:
            raise ValueError("the checkpoint has no message decoder: it was made without "
                             "AgentConfig.message_reconstruction")
        given = int(s.get("message_decoder_given", 0))
        if given != self.given_dim:
            made = "with" if given else "without"
            raise ValueError(f"the checkpoint's message decoder reads {given} numbers of the listeners' "
                             f"observations, this one {self.given_dim}: it was made {made} "
                             "AgentConfig.message_code_given_listeners (or with another team)")
        self.decoder.load_state_dict(s["message_decoder"])
        self.opt.load_state_dict(s["message_decoder_opt"])


def check_code_trained(spec: AgentLayout, config: AgentConfig, code: MessageCode | None) -> None:
    """ValueError for an actor step that should train the message code but has no decoder to train: a learner
    built with ``message_code_given_listeners`` and without its listeners' sizes (``AgentLearner``'s
    ``listener_obs_dims``), which only the critic's copies of the actors know."""
    if code is None and config.message_code_given_listeners and codes_messages(spec, config):
        raise ValueError("AgentConfig.message_code_given_listeners: this learner was built without its listeners' "
                         "sizes (listener_obs_dims), so it has no message decoder; only the critic's copies of the "
                         "actors train with it (LearnConfig.actors_learn_at = critic)")
