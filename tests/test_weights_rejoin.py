"""A restarted agent gets its actor's weights though they travel as deltas it has no base for: simulator, critic and
both agents as nodes on real loopback Zenoh, the actors trained at the critic; uav2 is stopped mid-run and a fresh
uav2 (no checkpoint) joins in its place."""

from __future__ import annotations

import copy
import threading
import time

import numpy as np
from fakes import RUN, NodeThread

from agents.config import AgentConfig
from agents.node import AgentNode, AgentNodeSettings
from common.nn import load_flat_weights
from critic.config import CriticConfig
from critic.node import CriticNode, CriticNodeSettings
from deploy.build.learn_config import LearnConfig
from deploy.build.roles import actor_copies, make_agent_learner, make_critic
from deploy.build.seeds import episode_seed
from protocol import keys
from protocol.bus import BadInputLog, BusConfig, Inbox, open_session
from protocol.keys import Role
from protocol.ports import free_port
from simulator.config import SimConfig
from simulator.node import SimNode, SimNodeConfig

TEAM = ["uav1", "uav2"]
K = 45
SYNC_EVERY = 5
RESTART_AT = 20
"""uav2 is replaced once the critic has stored this many transitions (weights sent at 10, 15, 20, ...)."""


def test_a_restarted_agent_asks_for_the_weights_whole_and_acts_with_the_critics_last_sending() -> None:
    config = LearnConfig(learning_starts=10, seed=4, actors_learn_at="critic", actor_sync_every=SYNC_EVERY,
                         update_wire_dtype="float16", agent=AgentConfig(hidden=16, hidden_layers=1),
                         critic=CriticConfig(hidden=16, hidden_layers=1, batch_size=8, replay_capacity=500))
    hub = free_port()
    build_lock = threading.Lock()  # learners seed torch's global generator while they build

    def agent(agent_id: str) -> NodeThread:
        settings = AgentNodeSettings(agent_id=agent_id, team=TEAM, learning_starts=config.learning_starts,
                                     encoder_every=config.encoder_every, update_wire_dtype="float16",
                                     actors_learn_at="critic", actor_sync_every=SYNC_EVERY, timeout_s=10.0)

        def make(spaces):
            with build_lock:
                return make_agent_learner(config, TEAM, agent_id, spaces)

        return NodeThread(Role.AGENT, agent_id, lambda rt: AgentNode(rt, settings, make),
                          connect=[f"tcp/127.0.0.1:{hub}"])

    def locked(build):
        def make(layouts):
            with build_lock:
                return build(layouts)
        return make

    stop = threading.Event()
    sim = SimNode(SimNodeConfig(run=RUN, bus=BusConfig(listen=[f"tcp/127.0.0.1:{hub}"]), timeout_s=10.0,
                                sim=SimConfig(observation="ground_truth", seed=config.seed, max_episode_steps=30)),
                  stop=stop, episode_seed=episode_seed)
    sim_thread = threading.Thread(target=sim.run, daemon=True)
    sim_thread.start()
    critic = NodeThread(Role.CRITIC, "main", lambda rt: CriticNode(rt, CriticNodeSettings(
        team=TEAM, seed=config.seed, learning_starts=config.learning_starts, max_transitions=K, timeout_s=10.0,
        update_wire_dtype="float16", actors_learn_at="critic", actor_sync_every=SYNC_EVERY),
        locked(lambda layouts: make_critic(config, layouts)),
        locked(lambda layouts: actor_copies(config, TEAM, layouts))), connect=[f"tcp/127.0.0.1:{hub}"])
    agents = {a: agent(a) for a in TEAM}
    with open_session(BusConfig(listen=[], connect=[f"tcp/127.0.0.1:{hub}"])) as watcher:
        progress = Inbox(watcher, keys.data_key(RUN, keys.CRITIC_PROGRESS, "main"), keys.CRITIC_PROGRESS.schema,
                         BadInputLog("watcher"), RUN)
        critic.start()
        for node in agents.values():
            node.start()
        restarted = False
        final = None
        deadline = time.monotonic() + 240
        while final is None:
            got = progress.get(timeout=max(0.0, deadline - time.monotonic()))
            assert got is not None, "the run stalled"
            if got.message.transitions >= RESTART_AT and not restarted:
                restarted = True
                agents["uav2"].stop()  # its weights (and everything else) gone with it
                agents["uav2"] = agent("uav2").start()
            if got.message.transitions == K:
                final = got.message
        # The last sending may still be on its way to the agents.
        held = {}
        while time.monotonic() < deadline:
            held = {a: n.node.protocol.rounds.weights.held_version for a, n in agents.items()}
            if all(v == final.gradients for v in held.values()):
                break
            time.sleep(0.05)
        progress.undeclare()
    stop.set()
    for node in (critic, *agents.values()):
        node.stop()
    sim_thread.join(timeout=30)

    assert held == {a: final.gradients for a in TEAM} and final.gradients == (K - config.learning_starts) // 5 + 1
    sent = critic.node.protocol.rounds.weights
    assert sent.keys_asked >= 1 and critic.node.counters["weights_keys_asked"] == sent.keys_asked
    assert agents["uav2"].node.counters["weights_undecodable"] >= 1  # its first sending was a delta on nothing
    assert agents["uav1"].node.counters["weights_undecodable"] == 0
    for name, node in agents.items():
        mine = node.node.protocol.rounds.weights.held
        last = sent.last[name]
        assert mine.checksum == last.checksum and mine.values.tobytes() == last.values.tobytes()
        # ... and it acts with them: its actor's parameters are those of the critic's last sending.
        learner = node.node.learner
        expected = copy.deepcopy(learner.actor)
        load_flat_weights(expected, last.values.astype(np.float32))
        for a, b in zip(learner.actor.parameters(), expected.parameters(), strict=True):
            assert a.detach().numpy().tobytes() == b.detach().numpy().tobytes()
