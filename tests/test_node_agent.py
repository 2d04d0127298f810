"""The agent node alone on real loopback Zenoh, against a fake simulator, a fake peer and a fake critic."""

from __future__ import annotations

import copy
import time

import numpy as np
import pytest
import torch
from fakes import RUN, FakePeers, NodeThread, expect

from agents.config import AgentConfig
from agents.link import EpisodeLink, dropout
from agents.link import Link as RadioLink
from agents.node import AgentNode, AgentNodeSettings
from common.nn import flat_weights, load_flat_weights
from deploy.build.learn_config import LearnConfig
from deploy.build.roles import make_agent_learner
from deploy.build.seeds import episode_seed
from protocol import keys
from protocol.keys import Link, Role
from protocol.schemas import (
    ActorWeights,
    AgentMessage,
    BatchRequest,
    CriticProgress,
    ImageMessage,
    OutcomeMessage,
    QGradient,
    SpacesMessage,
    StateMessage,
    WeightsWanted,
)
from protocol.weights_delta import encode_weights, weights_checksum

TEAM = ["uav1", "uav2"]
IMAGE_SHAPE = (3, 16, 16)


def small_training() -> LearnConfig:
    agent = AgentConfig(
        message_size=4,
        feature_dim=8,
        conv_channels=4,
        conv_layers=2,
        hidden=16,
        hidden_layers=1,
        image_buffer_size=64,
        encoder_batch=4,
    )
    return LearnConfig(learning_starts=1, encoder_every=1, agent=agent)


def head(step: int, episode: int = 0, sender: str = "sim") -> dict:
    return {"run": RUN, "sender": sender, "episode": episode, "step": step}


def outcome(
    step: int, start: bool = False, reward: float = 0.0, terminated: bool = False, episode: int = 0
) -> OutcomeMessage:
    return OutcomeMessage(
        episode_start=start,
        reward=reward,
        terminated=terminated,
        truncated=False,
        distance=5.0,
        success=False,
        collision=None,
        reason="success" if terminated else None,
        **head(step, episode),
    )


@pytest.fixture
def system(request):
    timeout_s = getattr(request, "param", 120.0)
    settings = AgentNodeSettings(
        agent_id="uav1", team=TEAM, lockstep=True, learning_starts=1, encoder_every=1, timeout_s=timeout_s
    )
    yield from _agent_against_fakes(small_training(), settings)


def _agent_against_fakes(config: LearnConfig, settings: AgentNodeSettings, **link):
    """Agent uav1's node against a fake simulator, peer and critic: yields (agent, fakes, what it sent). ``link``: the
    simulator's link fields of its spaces (message_loss, message_outage, episode_steps, seed)."""
    spaces = SpacesMessage(vector_dim=36, image_shape=np.array(IMAGE_SHAPE), action_dim=2, **link, **head(0))
    agent = NodeThread(
        Role.AGENT,
        "uav1",
        lambda runtime: AgentNode(runtime, settings, lambda s: make_agent_learner(config, TEAM, "uav1", s),
                                  reset_seed=episode_seed),
    )
    fakes = FakePeers(agent.port)
    fakes.serve(keys.SPACES, "uav1", lambda: spaces)
    sent = {
        "observation": fakes.listen(keys.OBSERVATION, "uav1"),
        "command": fakes.listen(keys.COMMAND, "uav1"),
        "message": fakes.listen(keys.MESSAGE, "uav1"),
        "reply": fakes.listen(keys.BATCH_REPLY, "uav1"),
    }
    sent["keys"] = fakes.record_keys()
    fakes.alive(Role.SIM, keys.ENV_ID)
    fakes.alive(Role.CRITIC, "main")
    agent.start()
    assert fakes.liveliness.wait_for({(Role.AGENT, "uav1")}, timeout=60), "agent never announced itself"
    yield agent, fakes, sent
    agent.stop()
    fakes.close()


def publish_step(fakes: FakePeers, step: int, rng: np.random.Generator, **outcome_kw) -> None:
    at = head(step, outcome_kw.get("episode", 0))
    fakes.publish(keys.STATE, "uav1", StateMessage(vector=rng.standard_normal(36).astype(np.float32), **at))
    fakes.publish(keys.IMAGE, "uav1", ImageMessage(image=rng.integers(0, 256, IMAGE_SHAPE, np.uint8), **at))
    fakes.publish(keys.OUTCOME, keys.ENV_ID, outcome(step, **outcome_kw))


def progress(fakes: FakePeers, step: int, gradients: int = 0) -> None:
    fakes.publish(
        keys.CRITIC_PROGRESS,
        "main",
        CriticProgress(transitions=step, updates=0, gradients=gradients, **head(step, 0, "critic")),
    )


def test_agent_node_follows_the_lockstep_contract(system) -> None:
    agent, fakes, sent = system
    rng = np.random.default_rng(0)
    spec = fakes.ask(keys.AGENT_SPEC, "uav1")
    assert (spec.vector_dim, spec.feature_dim, spec.received_dim, spec.action_dim, spec.message_dim) == (36, 8, 4, 2, 4)

    # Step 0 starts an episode: the observation has no previous action and zero received messages.
    publish_step(fakes, 0, rng, start=True)
    obs0 = expect(sent["observation"], 0)
    assert obs0.observation.shape == (36 + 8 + 4,) and obs0.previous_action.shape == (0,)
    assert np.all(obs0.observation[-4:] == 0)
    assert sent["command"].get(timeout=0) is None, "acted before the critic's progress (lockstep)"
    progress(fakes, 0)
    command0, message0 = expect(sent["command"], 0), expect(sent["message"], 0)
    assert command0.command.shape == (2,) and message0.message.shape == (4,)
    assert np.all(np.abs(command0.command) <= 1) and np.all(np.abs(message0.message) <= 1)

    # Step 1: the peer's message of step 0 is part of the observation of step 1 (one-step delay).
    peer_message = np.array([0.1, -0.2, 0.3, -0.4], np.float32)
    fakes.publish(keys.MESSAGE, "uav2", AgentMessage(message=peer_message, **head(0, 0, "uav2")))
    publish_step(fakes, 1, rng, reward=1.0)
    obs1 = expect(sent["observation"], 1)
    # Sent to the critic rounded to float16, as its replay stores heard messages (AgentLayout.as_stored).
    np.testing.assert_array_equal(obs1.observation[-4:], peer_message.astype(np.float16))
    np.testing.assert_array_equal(obs1.previous_action, np.concatenate([command0.command, message0.message]))

    # The critic's update round: a batch request is answered with mu(o) and mu'(o'), a Q-gradient moves the actor.
    batch = rng.standard_normal((8, 48)).astype(np.float32)
    fakes.publish(
        keys.BATCH_REQUEST,
        "uav1",
        BatchRequest(
            batch_id=1,
            gradients_before=0,
            steps=np.arange(8),
            next_steps=np.arange(8) + 1,
            want_policy_actions=True,
            observations=batch,
            next_observations=batch,
            **head(1, 0, "critic"),
        ),
    )
    reply = expect(sent["reply"])
    assert reply.batch_id == 1 and reply.actions.shape == (8, 6) and reply.target_actions.shape == (8, 6)
    learner = agent.node.learner
    np.testing.assert_allclose(reply.actions, learner.policy_actions(torch.from_numpy(batch)).numpy(), atol=1e-6)
    before = [p.detach().clone() for p in learner.actor.parameters()]
    fakes.publish(
        keys.Q_GRADIENT, "uav1", QGradient(batch_id=1, dq_da=np.ones((8, 6), np.float32), **head(1, 0, "critic"))
    )
    progress(fakes, 1, gradients=1)  # may overtake the Q-gradient: the count makes the agent wait for it
    expect(sent["command"], 1)
    assert any(not torch.equal(b, p) for b, p in zip(before, learner.actor.parameters(), strict=True))

    # A request that says one more gradient was sent waits for it: answered only after that gradient.
    fakes.publish(
        keys.BATCH_REQUEST,
        "uav1",
        BatchRequest(
            batch_id=3,
            gradients_before=2,
            steps=np.arange(8),
            next_steps=np.arange(8) + 1,
            want_policy_actions=True,
            observations=batch,
            next_observations=batch,
            **head(1, 0, "critic"),
        ),
    )
    fakes.publish(
        keys.BATCH_REQUEST,
        "uav1",
        BatchRequest(
            batch_id=2,
            gradients_before=1,
            steps=np.arange(8),
            next_steps=np.arange(8) + 1,
            want_policy_actions=True,
            observations=batch,
            next_observations=batch,
            **head(1, 0, "critic"),
        ),
    )
    assert expect(sent["reply"]).batch_id == 2
    assert sent["reply"].get(timeout=0.5) is None
    fakes.publish(
        keys.Q_GRADIENT, "uav1", QGradient(batch_id=2, dq_da=np.ones((8, 6), np.float32), **head(1, 0, "critic"))
    )
    assert expect(sent["reply"]).batch_id == 3
    fakes.publish(
        keys.Q_GRADIENT, "uav1", QGradient(batch_id=3, dq_da=np.ones((8, 6), np.float32), **head(1, 0, "critic"))
    )

    # Step 2 ends the episode: observed and reported, never acted on; step 3 starts the next one.
    fakes.publish(keys.MESSAGE, "uav2", AgentMessage(message=peer_message, **head(1, 0, "uav2")))
    publish_step(fakes, 2, rng, reward=100.0, terminated=True)
    expect(sent["observation"], 2)
    progress(fakes, 2, gradients=3)
    publish_step(fakes, 3, rng, start=True, episode=1)
    obs3 = expect(sent["observation"], 3)
    assert obs3.previous_action.shape == (0,) and np.all(obs3.observation[-4:] == 0)
    assert all(c.message.step != 2 for c in sent["command"].drain()), "acted on an episode's final step"

    # Nothing the agent sends is a raw image, and only its onboard command stays on the onboard link.
    published = {key for key in sent["keys"] if key.startswith(f"l2c/{RUN}/agent/uav1/")}
    streams = {keys.parse_data_key(key).stream for key in published}
    assert keys.IMAGE not in streams
    assert {s for s in streams if s.link is Link.ONBOARD} == {keys.COMMAND}


def test_agent_node_counts_and_drops_hostile_messages_on_every_key(system) -> None:
    agent, fakes, sent = system
    rng = np.random.default_rng(1)
    hostile_keys = [
        (keys.STATE, "uav1"),
        (keys.IMAGE, "uav1"),
        (keys.OUTCOME, keys.ENV_ID),
        (keys.MESSAGE, "uav2"),
        (keys.BATCH_REQUEST, "uav1"),
        (keys.Q_GRADIENT, "uav1"),
        (keys.CRITIC_PROGRESS, "main"),
    ]
    for stream, entity in hostile_keys:
        fakes.publish_raw(stream, entity, b"\x93junk")
        fakes.publish_raw(stream, entity, rng.bytes(64))
    # Well-formed but wrong: another run's state, and a Q-gradient for a batch the agent never saw.
    fakes.publish(
        keys.STATE,
        "uav1",
        StateMessage(vector=np.zeros(36, np.float32), run="other-run", sender="sim", episode=0, step=0),
    )
    fakes.publish(
        keys.Q_GRADIENT, "uav1", QGradient(batch_id=99, dq_da=np.ones((8, 6), np.float32), **head(0, 0, "critic"))
    )
    publish_step(fakes, 0, rng, start=True)
    expect(sent["observation"], 0)
    progress(fakes, 0)
    expect(sent["command"], 0)  # still working
    assert agent.runtime.bad.total >= 2 * len(hostile_keys) + 1
    assert agent.node.counters["unknown_batches"] == 1


def request_batch(fakes: FakePeers, batch_id: int, gradients_before: int, batch: np.ndarray) -> None:
    fakes.publish(keys.BATCH_REQUEST, "uav1", BatchRequest(
        batch_id=batch_id, gradients_before=gradients_before, steps=np.arange(len(batch)),
        next_steps=np.arange(len(batch)) + 1, want_policy_actions=True, observations=batch,
        next_observations=batch, **head(1, 0, "critic")))


@pytest.mark.parametrize("system", [10.0], indirect=True, ids=["timeout-10s"])
def test_agent_node_resynchronises_after_lost_messages(system) -> None:
    # timeout 10 s: resend every 0.5 s, a peer's message given up after 2.5 s, the critic's progress after 5 s.
    agent, fakes, sent = system
    rng = np.random.default_rng(1)
    publish_step(fakes, 0, rng, start=True)
    expect(sent["observation"], 0)
    progress(fakes, 0)
    expect(sent["command"], 0)
    fakes.publish(keys.MESSAGE, "uav2", AgentMessage(message=np.zeros(4, np.float32), **head(0, 0, "uav2")))
    publish_step(fakes, 1, rng, reward=1.0)
    assert expect(sent["observation"], 1).heard_all

    # The Q-gradient of batch 1 is lost: the critic's progress counts it, the agent gives it up and acts.
    batch = rng.standard_normal((8, 48)).astype(np.float32)
    request_batch(fakes, 1, 0, batch)
    assert expect(sent["reply"]).batch_id == 1
    progress(fakes, 1, gradients=1)
    expect(sent["command"], 1, timeout=2.5)  # before the 5 s critic timeout
    assert agent.node.counters["critic_timeouts"] == 0 and agent.node.protocol.rounds.gradients.lost == 1
    # The next request counts that gradient: answered at once, and its reply again when asked again.
    request_batch(fakes, 2, 1, batch)
    first = expect(sent["reply"], timeout=2.0)
    request_batch(fakes, 2, 1, batch)
    second = expect(sent["reply"], timeout=2.0)
    assert first.batch_id == second.batch_id == 2 and np.array_equal(first.actions, second.actions)
    assert agent.node.counters["replies_resent"] == 1

    # The simulator republishes step 1 (its command was lost): the agent sends its command again.
    publish_step(fakes, 1, rng, reward=1.0)
    assert expect(sent["command"], 1, timeout=2.0).step == 1

    # uav2's message of step 1 never comes: o2 is marked unheard, so the critic stores nothing through it.
    publish_step(fakes, 2, rng, reward=1.0)
    obs2 = expect(sent["observation"], 2, timeout=5.0)
    assert not obs2.heard_all and agent.node.counters["message_timeouts"] == 1


LOSS = {"message_loss": 0.5, "message_outage": 2, "episode_steps": 12, "seed": 7}
"""The simulator's link in ``lossy_system``."""


@pytest.fixture
def lossy_system():
    """uav1 behind a lossy link (``LOSS``), with message dropout, observing the age of what it heard (4 steps)."""
    config = small_training()
    config.agent.message_age_steps = 4
    settings = AgentNodeSettings(agent_id="uav1", team=TEAM, lockstep=True, learning_starts=1, encoder_every=1,
                                 message_dropout=0.25)
    yield from _agent_against_fakes(config, settings, **LOSS)


def test_agent_node_loses_what_the_link_model_loses_and_still_marks_it_heard(lossy_system) -> None:
    """The node hears through the link the serial trainer and l2c eval use (agents.link, from the episode's reset
    seed): the lost messages are zeros, yet the observation is marked heard, so the critic stores it (a peer that
    timed out is marked unheard instead); the ages count the steps since each peer was last heard."""
    agent, fakes, sent = lossy_system
    assert fakes.ask(keys.AGENT_SPEC, "uav1").age_dim == 1
    horizon = LOSS["episode_steps"]
    link = EpisodeLink([RadioLink(loss=0.5, outage=2, horizon=horizon), dropout(0.25, horizon)],
                       episode_seed(LOSS["seed"], 3, 0))
    rng = np.random.default_rng(2)
    first, last_heard, lost = 0, None, 0
    for k in range(10):
        publish_step(fakes, first + k, rng, start=k == 0, episode=3)
        obs = expect(sent["observation"], first + k)
        heard, age = obs.observation[-5:-1], obs.observation[-1]
        assert obs.heard_all and agent.node.counters["message_timeouts"] == 0
        if k > 0 and not link.lost("uav1", "uav2", k):
            last_heard = k
            np.testing.assert_allclose(heard, np.full(4, 0.5), rtol=1e-3)
        else:
            lost += k > 0
            assert np.all(heard == 0), k
        assert age == pytest.approx(1.0 if last_heard is None else min(k - last_heard, 4) / 4, abs=1e-3), k
        progress(fakes, first + k)
        expect(sent["command"], first + k)
        fakes.publish(keys.MESSAGE, "uav2", AgentMessage(message=np.full(4, 0.5, np.float32),
                                                           **head(first + k, 3, "uav2")))
    assert 0 < lost < 9 and agent.node.counters["link_lost"] == lost


@pytest.fixture
def weights_system():
    """The agent of a run whose actors learn at the critic."""
    config = small_training()
    config.actors_learn_at = "critic"
    settings = AgentNodeSettings(agent_id="uav1", team=TEAM, lockstep=True, learning_starts=1, encoder_every=1,
                                 actors_learn_at="critic", actor_sync_every=1)
    yield from _agent_against_fakes(config, settings)


def sending(version: int, values: np.ndarray, base: tuple[int, np.ndarray] | None = None, step: int = 1
            ) -> ActorWeights:
    """Sending ``version`` of ``values`` as the critic makes it: whole, or a delta on ``base`` (version, values)."""
    return ActorWeights(version=version, base=base[0] if base else -1, count=values.size,
                        checksum=weights_checksum(values),
                        payload=np.frombuffer(encode_weights(base[1] if base else None, values), np.uint8),
                        **head(step, 0, "critic"))


def parameters(module: torch.nn.Module) -> np.ndarray:
    return np.concatenate([p.detach().numpy().reshape(-1) for p in module.parameters()])


def test_agent_node_acts_with_the_critics_weights_and_refuses_bad_ones(weights_system) -> None:
    agent, fakes, sent = weights_system
    rng = np.random.default_rng(3)
    publish_step(fakes, 0, rng, start=True)
    expect(sent["observation"], 0)
    assert sent["command"].get(timeout=1.0) is None, "stepped on before the critic had reported anything"
    progress(fakes, 0)
    expect(sent["command"], 0)
    learner = agent.node.learner
    size = learner.actor_weights_size()

    def weights(version: int, values: np.ndarray) -> ActorWeights:
        return sending(version, values)

    def peer_said(step: int) -> None:
        fakes.publish(keys.MESSAGE, "uav2", AgentMessage(message=np.zeros(4, np.float32), **head(step, 0, "uav2")))

    # The progress of step 1 counts one sending of weights: the agent acts on step 1 only once it has them.
    # (Steps for which no weights are due it acts on without waiting, up to FREE_RUN_LEAD steps ahead of the
    # critic: tests/test_distributed_equivalence.py, K = 7.)
    peer_said(0)
    publish_step(fakes, 1, rng)
    expect(sent["observation"], 1)
    progress(fakes, 1, gradients=1)
    assert sent["command"].get(timeout=1.0) is None, "acted before the weights the critic's progress counts"
    trained = copy.deepcopy(learner.actor)  # an actor as the critic's copy could be: other parameters
    with torch.no_grad():
        for p in trained.parameters():
            p.add_(0.01 * torch.randn_like(p))
    first = flat_weights(trained)
    # The first sending is a delta on sending 0, the actor as the agent built it (the critic's copy is built alike).
    built = make_agent_learner(small_training(), TEAM, "uav1", SpacesMessage(
        vector_dim=36, image_shape=np.array(IMAGE_SHAPE), action_dim=2, **head(0))).actor_weights()
    fakes.publish(keys.ACTOR_WEIGHTS, "uav1", sending(1, first, base=(0, built)))
    expect(sent["command"], 1)
    # It acts with the sent parameters, and its own running statistics (the critic's copy takes in the same steps).
    np.testing.assert_array_equal(parameters(learner.actor), parameters(trained))
    assert learner.actor.norm.count > 1

    # Refused and counted, changing nothing: the wrong size, an older version, update-round traffic.
    fakes.publish(keys.ACTOR_WEIGHTS, "uav1", weights(2, np.zeros(size + 1, np.float32)))
    fakes.publish(keys.ACTOR_WEIGHTS, "uav1", weights(1, np.zeros(size, np.float32)))
    fakes.publish(keys.ACTOR_WEIGHTS, "uav1", weights(3, np.full(size, -1.0, np.float32)))  # variance < 0
    fakes.publish(keys.ACTOR_WEIGHTS, "uav1", weights(3, np.full(size, 1e5, np.float32)))
    fakes.publish(keys.ACTOR_WEIGHTS, "uav1", weights(1, first))  # the same sending again: no refusal
    request_batch(fakes, 1, 0, rng.standard_normal((8, 48)).astype(np.float32))
    fakes.publish(keys.Q_GRADIENT, "uav1",
                  QGradient(batch_id=1, dq_da=np.ones((8, 6), np.float32), **head(1, 0, "critic")))
    with torch.no_grad():
        next(trained.parameters()).add_(0.5)
    # After the hostile ones, a delta on the sending held: heard.
    fakes.publish(keys.ACTOR_WEIGHTS, "uav1", sending(2, flat_weights(trained), base=(1, first)))
    peer_said(1)
    publish_step(fakes, 2, rng)
    progress(fakes, 2, gradients=2)
    expect(sent["command"], 2)
    np.testing.assert_array_equal(parameters(learner.actor), parameters(trained))
    counts = agent.runtime.bad.counts
    # The request and the Q-gradient come on keys of their own, each through its own Zenoh callback thread: under
    # load the second may be counted after the agent has acted on step 2. Wait for it (a bounded wait: it must come).
    deadline = time.monotonic() + 10.0
    while counts["update_round_unexpected"] < 2 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert (counts["weights_bad_size"], counts["weights_old"], counts["weights_bad_values"],
            counts["update_round_unexpected"]) == (1, 1, 2, 2), counts
    assert sent["reply"].get(timeout=0) is None and learner.actor_updates == 0


def _as_actor(learner, values: np.ndarray) -> np.ndarray:
    """The parameters an actor has with flat weights ``values``."""
    actor = copy.deepcopy(learner.actor)
    load_flat_weights(actor, values.astype(np.float32))
    return parameters(actor)


def test_agent_node_asks_for_a_sending_whole_when_it_lacks_a_deltas_base_and_refuses_bad_payloads(
        weights_system) -> None:
    agent, fakes, sent = weights_system
    wanted = fakes.listen(keys.WEIGHTS_WANTED, "uav1")
    rng = np.random.default_rng(4)
    publish_step(fakes, 0, rng, start=True)
    expect(sent["observation"], 0)
    progress(fakes, 0)
    expect(sent["command"], 0)
    learner = agent.node.learner
    before = parameters(learner.actor)
    held_by_critic = flat_weights(learner.actor).astype(np.float16)  # float16, as the default wire carries them
    # Each moved by about 1% (a variance of the running statistics stays positive).
    versions = [(held_by_critic * (1 + 0.01 * k * rng.standard_normal(held_by_critic.size))).astype(np.float16)
                for k in range(1, 5)]

    # Sending 3 is a delta on sending 2, which this agent never had (it restarted, or missed it): it acts on with
    # its weights and asks for sending 3 whole, saying what it holds (nothing).
    fakes.publish(keys.ACTOR_WEIGHTS, "uav1", sending(3, versions[1], base=(2, versions[0])))
    ask = expect(wanted)
    assert isinstance(ask, WeightsWanted) and (ask.held, ask.wanted, ask.sender) == (0, 3, "uav1")
    np.testing.assert_array_equal(parameters(learner.actor), before)
    # In lockstep it waits for sending 3 (the progress counts it), and acts once it has it whole.
    fakes.publish(keys.MESSAGE, "uav2", AgentMessage(message=np.zeros(4, np.float32), **head(0, 0, "uav2")))
    publish_step(fakes, 1, rng)
    expect(sent["observation"], 1)
    progress(fakes, 1, gradients=3)
    assert sent["command"].get(timeout=1.0) is None, "acted before the weights the critic's progress counts"
    fakes.publish(keys.ACTOR_WEIGHTS, "uav1", sending(3, versions[1]))
    expect(sent["command"], 1)
    np.testing.assert_array_equal(parameters(learner.actor), _as_actor(learner, versions[1]))
    # The next delta decodes against it.
    fakes.publish(keys.ACTOR_WEIGHTS, "uav1", sending(4, versions[2], base=(3, versions[1])))
    fakes.publish(keys.MESSAGE, "uav2", AgentMessage(message=np.zeros(4, np.float32), **head(1, 0, "uav2")))
    publish_step(fakes, 2, rng)
    progress(fakes, 2, gradients=4)
    expect(sent["command"], 2)
    np.testing.assert_array_equal(parameters(learner.actor), _as_actor(learner, versions[2]))

    # A delta made on other values than the agent holds for its base: the checksum tells, it asks again.
    fakes.publish(keys.ACTOR_WEIGHTS, "uav1", sending(5, versions[3], base=(4, versions[0])))
    ask = expect(wanted)
    assert (ask.held, ask.wanted) == (4, 5)
    np.testing.assert_array_equal(parameters(learner.actor), _as_actor(learner, versions[2]))
    # Unanswered (the request or its answer lost), it asks again a resend interval later.
    again = expect(wanted, timeout=2 * agent.node.protocol.timeouts.resend_s + 2.0)
    assert (again.held, again.wanted) == (4, 5)
    # Payloads that cannot be decoded (cut short, a byte after the stream, no stream) are refused and counted as
    # bad input, and not asked for: the critic's real sending is not one of them.
    good = sending(5, versions[3], base=(4, versions[2]))
    for payload in (good.payload[:-10], np.concatenate([good.payload, good.payload[:1]]), good.payload[:1]):
        fakes.publish(keys.ACTOR_WEIGHTS, "uav1", ActorWeights(
            version=5, base=4, count=good.count, checksum=good.checksum, payload=payload, **head(1, 0, "critic")))
    counts = agent.runtime.bad.counts
    deadline = time.monotonic() + 10.0
    while counts["weights_bad_payload"] < 3 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert counts["weights_bad_payload"] == 3, counts
    assert {(a.message.held, a.message.wanted) for a in wanted.drain()} <= {(4, 5)}  # asked again, for no other
    assert agent.node.counters["weights_undecodable"] == 2
    fakes.publish(keys.ACTOR_WEIGHTS, "uav1", good)  # the real one: applied
    deadline = time.monotonic() + 10.0
    while agent.node.protocol.rounds.weights.held_version < 5 and time.monotonic() < deadline:
        time.sleep(0.01)
    np.testing.assert_array_equal(parameters(learner.actor), _as_actor(learner, versions[3]))
