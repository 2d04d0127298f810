"""The critic node alone on real loopback Zenoh, against fake agents and a fake simulator."""

from __future__ import annotations

import numpy as np
import pytest
from fakes import RUN, FakePeers, NodeThread, expect

from critic.config import CriticConfig
from critic.node import CriticNode, CriticNodeSettings
from deploy.build.learn_config import LearnConfig
from deploy.build.roles import actor_copies, make_critic
from protocol import keys
from protocol.keys import Role
from protocol.schemas import (
    AgentSpecMessage,
    BatchReply,
    ObservationMessage,
    OutcomeMessage,
    SpacesMessage,
    WeightsWanted,
)
from protocol.weights_delta import WeightsReceiver

TEAM = ["uav1", "uav2"]
SPECS = {
    "uav1": dict(vector_dim=4, image_shape=np.zeros(0, np.int64), feature_dim=0, received_dim=2, action_dim=2,
                 message_dim=2),
    "uav2": dict(vector_dim=3, image_shape=np.zeros(0, np.int64), feature_dim=0, received_dim=2, action_dim=0,
                 message_dim=2),
}
OBS = {"uav1": 6, "uav2": 5}
ACT = {"uav1": 4, "uav2": 2}


def head(step: int, sender: str, episode: int = 0) -> dict:
    return {"run": RUN, "sender": sender, "episode": episode, "step": step}


@pytest.fixture(params=[True], ids=["lockstep"])
def system(request):
    yield from _critic_against_fakes(request.param)


@pytest.fixture
def weights_system():
    """The critic of a run whose actors learn at the critic: its weights every 2 transitions, as float16."""
    yield from _critic_against_fakes(True, actors_at_critic=True)


def weights_config() -> LearnConfig:
    config = LearnConfig(critic=CriticConfig(hidden=16, hidden_layers=1, policy_delay=1, batch_size=4,
                                             replay_capacity=100))
    config.actors_learn_at, config.update_wire_dtype = "critic", "float16"
    return config


def _critic_against_fakes(lockstep: bool, actors_at_critic: bool = False):
    config = LearnConfig(critic=CriticConfig(hidden=16, hidden_layers=1, policy_delay=1, batch_size=4,
                                             replay_capacity=100))
    settings = CriticNodeSettings(team=TEAM, seed=0, learning_starts=2, updates_per_step=1.0,
                                  timeout_s=8.0, lockstep=lockstep)
    if actors_at_critic:
        config = weights_config()
        settings = CriticNodeSettings(team=TEAM, seed=0, learning_starts=2, updates_per_step=1.0, timeout_s=8.0,
                                      lockstep=lockstep, actors_learn_at="critic", actor_sync_every=2,
                                      update_wire_dtype="float16")
    critic = NodeThread(Role.CRITIC, "main", lambda runtime: CriticNode(
        runtime, settings, lambda layouts: make_critic(config, layouts),
        (lambda layouts: actor_copies(config, TEAM, layouts)) if actors_at_critic else None))
    fakes = FakePeers(critic.port)
    for agent in TEAM:
        spec = AgentSpecMessage(**SPECS[agent], **head(0, agent))
        fakes.serve(keys.AGENT_SPEC, agent, lambda spec=spec: spec)
        fakes.alive(Role.AGENT, agent)
    spaces = SpacesMessage(vector_dim=4, image_shape=np.zeros(0, np.int64), action_dim=2, **head(0, "sim"))
    fakes.serve(keys.SPACES, TEAM[0], lambda: spaces)  # where the run is: asked of the simulator
    fakes.alive(Role.SIM, keys.ENV_ID)
    inboxes = {
        "request": {a: fakes.listen(keys.BATCH_REQUEST, a) for a in TEAM},
        "gradient": {a: fakes.listen(keys.Q_GRADIENT, a) for a in TEAM},
        "progress": fakes.listen(keys.CRITIC_PROGRESS, "main"),
        "weights": {a: fakes.listen(keys.ACTOR_WEIGHTS, a) for a in TEAM},
    }
    critic.start()
    assert fakes.liveliness.wait_for({(Role.CRITIC, "main")}, timeout=60)
    yield critic, fakes, inboxes
    critic.stop()
    fakes.close()


class Episode:
    """What the fake agents and simulator sent, to check the replay against."""

    def __init__(self, fakes: FakePeers, rng: np.random.Generator) -> None:
        self.fakes, self.rng = fakes, rng
        self.observations: dict[int, dict[str, np.ndarray]] = {}
        self.actions: dict[int, dict[str, np.ndarray]] = {}
        self.rewards: dict[int, float] = {}

    def step(self, t: int, start: bool = False, reward: float = 0.0, commands_missing: bool = False,
             unheard: tuple[str, ...] = ()) -> None:
        self.fakes.publish(keys.OUTCOME, keys.ENV_ID, OutcomeMessage(
            episode_start=start, reward=reward, terminated=False, truncated=False, distance=1.0, success=False,
            collision=None, reason=None, commands_missing=commands_missing, **head(t, "sim")))
        self.observations[t], self.actions[t], self.rewards[t] = {}, {}, reward
        for agent in TEAM:
            obs = self.rng.uniform(-1, 1, OBS[agent]).astype(np.float32)
            previous = np.zeros(0, np.float32) if start else self.rng.uniform(-1, 1, ACT[agent]).astype(np.float32)
            self.observations[t][agent], self.actions[t][agent] = obs, previous
            self.fakes.publish(keys.OBSERVATION, agent, ObservationMessage(observation=obs, previous_action=previous,
                                                                           heard_all=agent not in unheard,
                                                                           **head(t, agent)))


def reply(fakes: FakePeers, agent: str, batch_id: int, rows: int, columns: int | None = None) -> None:
    columns = ACT[agent] if columns is None else columns
    fakes.publish(keys.BATCH_REPLY, agent, BatchReply(
        batch_id=batch_id, actions=np.full((rows, columns), 0.5, np.float32),
        target_actions=np.full((rows, columns), -0.5, np.float32), **head(0, agent)))


def test_critic_node_stores_transitions_and_runs_update_rounds(system) -> None:
    critic, fakes, inbox = system
    episode = Episode(fakes, np.random.default_rng(0))
    episode.step(0, start=True)
    assert expect(inbox["progress"], 0).transitions == 0
    for t in (1, 2):
        episode.step(t, reward=float(t))
        assert expect(inbox["progress"], t).transitions == t  # no update before learning_starts

    episode.step(3, reward=3.0)
    requests = {a: expect(inbox["request"][a]) for a in TEAM}
    for agent, request in requests.items():
        # By default the critic asks by step id (frame k holds o(k), its o' is o(k + 1)): no observations sent.
        assert request.observations.shape == (0, OBS[agent]) and request.gradients_before == 0
        assert request.want_policy_actions  # policy_delay 1: every update has an actor round
        np.testing.assert_array_equal(request.next_steps, request.steps + 1)
        assert set(request.steps) <= {0, 1, 2}
    # uav2 "restarted" and lost what it sent: its empty reply makes the critic send the observations themselves.
    fakes.publish(keys.BATCH_REPLY, "uav2", BatchReply(batch_id=requests["uav2"].batch_id,
                                                       actions=np.zeros((0, 2), np.float32),
                                                       target_actions=np.zeros((0, 2), np.float32), **head(0, "uav2")))
    resent = expect(inbox["request"]["uav2"])
    assert resent.batch_id == requests["uav2"].batch_id and resent.observations.shape == (4, OBS["uav2"])
    for row, step in enumerate(resent.steps):
        np.testing.assert_allclose(resent.observations[row], episode.observations[step]["uav2"], atol=1e-3)
        np.testing.assert_allclose(resent.next_observations[row], episode.observations[step + 1]["uav2"], atol=1e-3)
    for agent in TEAM:
        reply(fakes, agent, requests[agent].batch_id, 4)
    gradients = {a: expect(inbox["gradient"][a]) for a in TEAM}
    for agent, gradient in gradients.items():
        assert gradient.batch_id == requests[agent].batch_id and gradient.dq_da.shape == (4, ACT[agent])
    progress = expect(inbox["progress"], 3)
    assert (progress.transitions, progress.updates, progress.gradients) == (3, 1, 1)

    replay = critic.node.replay
    np.testing.assert_array_equal(replay.reward[:3], [1.0, 2.0, 3.0])
    for k in range(3):
        np.testing.assert_array_equal(replay.actions[0][k], episode.actions[k + 1]["uav1"])
        np.testing.assert_array_equal(replay.actions[1][k], episode.actions[k + 1]["uav2"])


def test_critic_node_drops_hostile_input_and_abandons_rounds_without_replies(system) -> None:
    critic, fakes, inbox = system
    episode = Episode(fakes, np.random.default_rng(1))
    for stream, entity in [(keys.OBSERVATION, "uav1"), (keys.OUTCOME, keys.ENV_ID), (keys.BATCH_REPLY, "uav2")]:
        fakes.publish_raw(stream, entity, b"\xc1\xc1")
        fakes.publish_raw(stream, entity, np.random.default_rng(2).bytes(40))
    for t in range(4):
        episode.step(t, start=t == 0, reward=1.0)
        if t < 3:
            expect(inbox["progress"], t)
    requests = {a: expect(inbox["request"][a]) for a in TEAM}
    reply(fakes, "uav1", requests["uav1"].batch_id, 4)
    reply(fakes, "uav2", requests["uav2"].batch_id, 4, columns=5)  # wrong width: refused, round dropped
    assert expect(inbox["progress"], 3).updates == 0
    episode.step(4, reward=1.0)
    requests = {a: expect(inbox["request"][a]) for a in TEAM}
    reply(fakes, "uav1", requests["uav1"].batch_id, 4)  # uav2 never answers: the round times out
    assert expect(inbox["progress"], 4).updates == 0
    assert critic.node.counters["rounds_abandoned"] == 2
    assert critic.runtime.bad.total >= 6 + 1


@pytest.mark.parametrize("system", [False], indirect=True, ids=["free-running"])
def test_without_lockstep_every_step_is_stored_while_rounds_wait(system) -> None:
    critic, fakes, inbox = system
    episode = Episode(fakes, np.random.default_rng(3))
    for t in range(8):
        episode.step(t, start=t == 0, reward=1.0)
    # No agent ever replies, yet every step is stored and reported: updates fit in, they do not gate.
    assert expect(inbox["progress"], 7).transitions == 7
    assert expect(inbox["request"]["uav1"]).batch_id == 1
    assert len(critic.node.replay) == 7


def test_critic_node_stores_only_transitions_that_happened(system) -> None:
    critic, fakes, inbox = system
    episode = Episode(fakes, np.random.default_rng(4))
    episode.step(0, start=True)
    expect(inbox["progress"], 0)
    episode.step(1, reward=1.0)
    assert expect(inbox["progress"], 1).transitions == 1  # (o0, a0, r1, o1)
    episode.step(3, reward=3.0)  # step 2 never completed (overtaken): no (o1, a2, r3, o3) stitched over the gap
    assert expect(inbox["progress"], 3).transitions == 1
    episode.step(4, reward=4.0, commands_missing=True)  # the simulator hovered: a3 never happened
    assert expect(inbox["progress"], 4).transitions == 1
    episode.step(5, reward=5.0, unheard=("uav2",))  # o5 holds zeros for a missing message
    assert expect(inbox["progress"], 5).transitions == 1
    episode.step(6, reward=6.0)  # nothing out of o5 either
    assert expect(inbox["progress"], 6).transitions == 1
    episode.step(7, reward=7.0)
    assert expect(inbox["progress"], 7).transitions == 2  # (o6, a6, r7, o7)
    replay = critic.node.replay
    assert len(replay) == 2
    stored = sorted(float(r) for r, v in zip(replay.reward, replay.valid, strict=True) if v)
    assert stored == [1.0, 7.0]
    k = int(np.flatnonzero(replay.valid & (replay.reward == 7.0))[0])
    np.testing.assert_array_equal(replay.actions[0][k], episode.actions[7]["uav1"])
    np.testing.assert_allclose(replay.obs[0][0][k], episode.observations[6]["uav1"][:4], atol=1e-3)
    c = critic.node.counters
    assert (c["unexecuted_skipped"], c["unheard_skipped"]) == (1, 1)


def test_critic_node_resends_a_lost_request_and_its_progress(system) -> None:
    critic, fakes, inbox = system
    episode = Episode(fakes, np.random.default_rng(5))
    for t in range(3):
        episode.step(t, start=t == 0, reward=1.0)
        expect(inbox["progress"], t)
    episode.step(3, reward=1.0)
    requests = {a: expect(inbox["request"][a]) for a in TEAM}
    reply(fakes, "uav1", requests["uav1"].batch_id, 4)
    # uav2 lost its request (or restarted): it is asked again well before the round would be abandoned (2 s).
    again = expect(inbox["request"]["uav2"], timeout=1.5)
    assert again.batch_id == requests["uav2"].batch_id
    reply(fakes, "uav2", again.batch_id, 4)
    progress = expect(inbox["progress"], 3)
    assert progress.updates == 1 and critic.node.counters["rounds_abandoned"] == 0
    # Waiting for step 4, the critic repeats its progress for agents that missed it.
    assert expect(inbox["progress"], timeout=1.5).step == 3


def test_critic_node_sends_weights_as_deltas_and_a_sending_whole_to_an_agent_that_asks(weights_system) -> None:
    critic, fakes, inbox = weights_system
    episode = Episode(fakes, np.random.default_rng(6))
    receivers = {a: WeightsReceiver() for a in TEAM}

    def take(agent: str, message) -> np.ndarray:
        values = receivers[agent].decode(message.version, message.base, message.count, message.checksum,
                                         message.payload.tobytes())
        receivers[agent].hold(message.version, values, message.checksum)
        return values

    sendings: dict[str, list] = {a: [] for a in TEAM}
    for t in range(5):  # weights go out once transitions 2 and 4 are stored, before their progress
        episode.step(t, start=t == 0, reward=1.0)
        progress = expect(inbox["progress"], t)
        for agent in TEAM:
            if t in (2, 4):
                sendings[agent].append(expect(inbox["weights"][agent], timeout=5.0))
                assert progress.gradients == len(sendings[agent])
    for agent in TEAM:
        first, second = sendings[agent]
        # The first on sending 0: the actor as the agent builds it from its seed, as the critic built its copy.
        assert (first.version, first.base, second.version, second.base) == (1, 0, 2, 1)
        assert first.payload[0] == 3  # float16, as the run's update_wire_dtype says
        layout = critic.node.protocol.layouts[TEAM.index(agent)]
        built = actor_copies(weights_config(), TEAM, [layout])[0].actor_weights().astype(np.float16)
        receivers[agent] = WeightsReceiver(built)
        take(agent, first)
        values = take(agent, second)
        assert values.dtype == np.float16 and values.size == critic.node.copies[TEAM.index(agent)].actor_weights_size()
    # uav2 restarted and cannot decode sending 2: it asks, and gets sending 2 whole, the same values; asked again
    # at once (its request sent twice), it is not sent again.
    for _ in range(2):
        fakes.publish(keys.WEIGHTS_WANTED, "uav2", WeightsWanted(held=0, wanted=2, **head(4, "uav2")))
    whole = expect(inbox["weights"]["uav2"], timeout=5.0)
    assert (whole.version, whole.base, whole.checksum) == (2, -1, sendings["uav2"][1].checksum)
    restarted = WeightsReceiver()
    np.testing.assert_array_equal(restarted.decode(whole.version, -1, whole.count, whole.checksum,
                                                   whole.payload.tobytes()).view(np.uint16),
                                  receivers["uav2"].held.values.view(np.uint16))
    assert inbox["weights"]["uav2"].get(timeout=1.0) is None and inbox["weights"]["uav1"].get(timeout=0) is None
    assert critic.node.counters["weights_keys_asked"] == 1
    # A request for a sending not made yet names nothing to send (a forgery): nothing goes out.
    fakes.publish(keys.WEIGHTS_WANTED, "uav1", WeightsWanted(held=2, wanted=9, **head(4, "uav1")))
    assert inbox["weights"]["uav1"].get(timeout=1.0) is None
