"""One well-formed example of every message type (for the smoke demo and tests)."""

from __future__ import annotations

import numpy as np

from protocol import keys
from protocol.keys import Stream
from protocol.schemas import (
    AgentMessage,
    BatchReply,
    BatchRequest,
    CommandMessage,
    ImageMessage,
    ObservationMessage,
    OutcomeMessage,
    QGradient,
    StateMessage,
    WireMessage,
)


def example_messages(run: str, step: int, rng: np.random.Generator) -> list[tuple[Stream, WireMessage]]:
    """Each stream with a plausible message for it, at the task's default sizes."""
    head = {"run": run, "episode": step // 300, "step": step}
    batch = 64

    def floats(*shape: int) -> np.ndarray:
        return rng.uniform(-1, 1, shape).astype(np.float32)

    return [
        (keys.STATE, StateMessage(sender="sim", vector=floats(12), **head)),
        (keys.IMAGE, ImageMessage(sender="sim", image=rng.integers(0, 256, (3, 48, 96), np.uint8), **head)),
        (keys.OUTCOME, OutcomeMessage(sender="sim", reward=-0.05, terminated=False, truncated=False,
                                      distance=12.5, success=False, collision=None, reason=None, **head)),
        (keys.COMMAND, CommandMessage(sender="uav1", command=floats(2), **head)),
        (keys.MESSAGE, AgentMessage(sender="uav2", message=floats(4), **head)),
        (keys.OBSERVATION, ObservationMessage(sender="uav1", observation=floats(36 + 32 + 4),
                                              action=floats(6), **head)),
        (keys.BATCH_REQUEST, BatchRequest(sender="critic", batch_id=step,
                                          indices=rng.integers(0, 10**6, batch, np.int64),
                                          observations=floats(batch, 72),
                                          next_observations=floats(batch, 72), **head)),
        (keys.BATCH_REPLY, BatchReply(sender="uav1", batch_id=step, actions=floats(batch, 6),
                                      target_actions=floats(batch, 6), **head)),
        (keys.Q_GRADIENT, QGradient(sender="critic", batch_id=step, dq_da=floats(batch, 6), **head)),
    ]
