"""The agent's store of what it sent: lookups by step id match the critic's replay bit for bit."""

from __future__ import annotations

import numpy as np

from agents.sent_observations import SentObservations
from critic.replay import ReplayBuffer
from protocol.layout import AgentLayout


def test_lookups_equal_the_replay_batches_and_forget_overwritten_steps() -> None:
    layout = AgentLayout("a", vector_dim=3, image_shape=(1, 8, 8), action_dim=1, received_dim=2, message_dim=0,
                         feature_dim=4)
    segments = layout.segments("float16")
    store = SentObservations(capacity=8, segments=segments)
    replay = ReplayBuffer(8, [segments], [1])
    rng = np.random.default_rng(0)
    observations = {t: rng.uniform(-1, 1, 9).astype(np.float32) for t in range(10, 16)}
    replay.start_episode([observations[10]])
    store.put(10, observations[10])
    for t in range(11, 16):
        replay.add([np.zeros(1, np.float32)], 0.0, False, [observations[t]])
        store.put(t, observations[t])
    batch = replay.gather(np.arange(5))
    steps = np.arange(10, 15)
    np.testing.assert_array_equal(store.get(steps), batch.obs[0])  # float16 parts rounded the same way
    np.testing.assert_array_equal(store.get(steps + 1), batch.next_obs[0])
    store.put(10 + 8, observations[10])  # step 18 takes step 10's slot
    assert store.get(np.array([10])) is None and store.get(np.array([18])) is not None
    store.clear()
    assert store.get(np.array([18])) is None
