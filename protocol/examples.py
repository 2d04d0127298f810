"""One well-formed example of every message type (for the smoke demo and tests)."""

from __future__ import annotations

import numpy as np

from protocol import keys
from protocol.keys import Stream
from protocol.schemas import (
    ActorWeights,
    AgentMessage,
    AgentSpecMessage,
    BatchReply,
    BatchRequest,
    CommandMessage,
    CriticProgress,
    ImageMessage,
    MetricsMessage,
    ObservationMessage,
    OutcomeMessage,
    QGradient,
    SpacesMessage,
    StateMessage,
    TrafficMessage,
    WeightsWanted,
    WireMessage,
)
from protocol.weights_delta import encode_weights, weights_checksum


def example_messages(run: str, step: int, rng: np.random.Generator) -> list[tuple[Stream, str, WireMessage]]:
    """Each stream with the id its key carries and a plausible message, at the task's default sizes."""
    head = {"run": run, "episode": step // 300, "step": step}
    batch = 64

    def floats(*shape: int) -> np.ndarray:
        return rng.uniform(-1, 1, shape).astype(np.float32)

    # A delta sending (a key, base -1, at step 0): an actor's float16 weights, moved a little since the one before.
    base = floats(4_000).astype(np.float16)
    weights = (base + floats(4_000) * 1e-3).astype(np.float16)
    if step == 0:
        base = None

    return [
        (keys.STATE, "uav1", StateMessage(sender="sim", vector=floats(12), **head)),
        (keys.IMAGE, "uav1", ImageMessage(sender="sim", image=rng.integers(0, 256, (3, 48, 96), np.uint8), **head)),
        (
            keys.OUTCOME,
            keys.ENV_ID,
            OutcomeMessage(
                sender="sim",
                episode_start=False,
                reward=-0.05,
                terminated=False,
                truncated=False,
                distance=12.5,
                success=False,
                collision=None,
                reason=None,
                **head,
            ),
        ),
        (keys.COMMAND, "uav1", CommandMessage(sender="uav1", command=floats(2), **head)),
        (keys.MESSAGE, "uav2", AgentMessage(sender="uav2", message=floats(4), **head)),
        (
            keys.OBSERVATION,
            "uav1",
            ObservationMessage(sender="uav1", observation=floats(36 + 32 + 4), previous_action=floats(6), **head),
        ),
        (
            keys.BATCH_REQUEST,
            "uav1",
            BatchRequest(
                sender="critic",
                batch_id=step,
                gradients_before=step,
                steps=rng.integers(0, 10**6, batch, np.int64),
                next_steps=rng.integers(0, 10**6, batch, np.int64),
                want_policy_actions=True,
                observations=floats(batch, 72),
                next_observations=floats(batch, 72),
                **head,
            ),
        ),
        (
            keys.BATCH_REPLY,
            "uav1",
            BatchReply(sender="uav1", batch_id=step, actions=floats(batch, 6), target_actions=floats(batch, 6), **head),
        ),
        (keys.Q_GRADIENT, "uav1", QGradient(sender="critic", batch_id=step, dq_da=floats(batch, 6), **head)),
        (keys.ACTOR_WEIGHTS, "uav1", ActorWeights(sender="critic", version=step + 1, base=step if step else -1,
                                                  count=weights.size,
                                                  checksum=weights_checksum(weights),
                                                  payload=np.frombuffer(encode_weights(base, weights), np.uint8),
                                                  **head)),
        (keys.WEIGHTS_WANTED, "uav1", WeightsWanted(sender="uav1", held=step, wanted=step + 1, **head)),
        (
            keys.CRITIC_PROGRESS,
            "main",
            CriticProgress(sender="critic", transitions=step, updates=step, gradients=step, **head),
        ),
        (keys.SIM_METRICS, keys.ENV_ID, MetricsMessage(sender="sim", values={"env/steps_per_s": 40.0}, **head)),
        (keys.AGENT_METRICS, "uav1", MetricsMessage(sender="uav1", values={"actor/loss": -1.5}, **head)),
        (keys.CRITIC_METRICS, "main", MetricsMessage(sender="critic", values={"critic/loss": 0.25}, **head)),
        (keys.SIM_TRAFFIC, keys.ENV_ID,
         TrafficMessage(sender="sim", sent={"sim/uav1/image": (60_073 * step, step), "sim/env/outcome": (154, 1)},
                        **head)),
        (keys.AGENT_TRAFFIC, "uav1",
         TrafficMessage(sender="uav1", sent={"agent/uav1/batch_reply": (9_342 * step, step)}, **head)),
        (keys.CRITIC_TRAFFIC, "main",
         TrafficMessage(sender="critic", sent={"critic/uav1/q_gradient": (3_100 * step, step),
                                               "critic/main/progress": (100 * step, step)}, **head)),
        (
            keys.SPACES,
            "uav1",
            SpacesMessage(sender="sim", vector_dim=36, image_shape=np.array([3, 48, 96]), action_dim=2, **head),
        ),
        (
            keys.AGENT_SPEC,
            "uav1",
            AgentSpecMessage(
                sender="uav1", vector_dim=36, image_shape=np.array([3, 48, 96]), feature_dim=32, received_dim=4,
                action_dim=2, message_dim=4, **head
            ),
        ),
    ]
