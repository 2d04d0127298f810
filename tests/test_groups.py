"""Rollout groups: two simulators feed one critic through agents that serve both, on real loopback Zenoh.

Both topologies a user has: peers meeting at group 0's simulator (what ``l2c up --groups`` does on
one machine) and roles that reach each other only through a router (``l2c router``, the recipe for
several hosts; client mode, multicast scouting off). Either way the one replay must hold both
groups' transitions, each o' its own group's next observation, with no transition across an
episode end of its group; and the agents must find every sampled frame by its frame key.
"""

from __future__ import annotations

import json
import threading
import time
from collections import defaultdict

import numpy as np
import pytest
from fakes import RUN, NodeThread

from agents.config import AgentConfig
from agents.node import AgentNode, AgentNodeSettings
from critic.config import CriticConfig
from critic.node import CriticNode, CriticNodeSettings
from critic.replay_journal import read_replay_folder
from deploy.build.learn_config import LearnConfig
from deploy.build.roles import make_agent_learner, make_critic, make_sent_store
from deploy.build.seeds import episode_seed
from deploy.cli import router as router_command
from protocol import keys
from protocol.bus import BadInputLog, BusConfig, Inbox, open_session
from protocol.keys import Role
from protocol.ports import free_port
from simulator.config import SimConfig
from simulator.node import SimNode, SimNodeConfig

TEAM = ["uav1", "uav2"]
GROUPS = 2
K = 70
EPISODES = {"max_episode_steps": 12, "success_radius_m": 9.0, "min_start_distance_m": 9.5}
"""Short episodes: each group crosses a few episode ends within K transitions."""


def training() -> LearnConfig:
    return LearnConfig(
        learning_starts=10, seed=5,
        agent=AgentConfig(hidden=16, hidden_layers=1),
        critic=CriticConfig(hidden=16, hidden_layers=1, batch_size=16, replay_capacity=1000))


@pytest.mark.parametrize("topology", ["peers", "router"])
def test_two_groups_fill_one_replay_each_separated_at_its_episode_ends(topology: str) -> None:
    config = training()
    hub = free_port()
    stop = threading.Event()
    router = None
    if topology == "router":
        router = threading.Thread(target=router_command.run, daemon=True, args=(
            router_command.RouterConfig(bus=BusConfig(mode="router", listen=[f"tcp/127.0.0.1:{hub}"])), stop))
        router.start()

    def bus(listen: bool = False) -> BusConfig:
        if topology == "router":  # nothing but the router: every role a client of it
            return BusConfig(mode="client", listen=[], connect=[f"tcp/127.0.0.1:{hub}"])
        if listen:
            return BusConfig(listen=[f"tcp/127.0.0.1:{hub}"])
        return BusConfig(listen=[f"tcp/127.0.0.1:{free_port()}"], connect=[f"tcp/127.0.0.1:{hub}"])

    build_lock = threading.Lock()

    def agent(agent_id: str) -> NodeThread:
        settings = AgentNodeSettings(agent_id=agent_id, team=TEAM, learning_starts=config.learning_starts,
                                     encoder_every=config.encoder_every, groups=GROUPS)

        def make(spaces):
            with build_lock:
                return make_agent_learner(config, TEAM, agent_id, spaces)

        return NodeThread(Role.AGENT, agent_id,
                          lambda rt: AgentNode(rt, settings, make, lambda lr: make_sent_store(config, lr, GROUPS)),
                          bus=bus())

    def locked_critic(layouts):
        with build_lock:
            return make_critic(config, layouts)

    sims = []
    for group in range(GROUPS):
        sim = SimNode(SimNodeConfig(run=RUN, group=group, bus=bus(listen=group == 0), timeout_s=60,
                                    sim=SimConfig(observation="ground_truth", seed=config.seed, **EPISODES)),
                      stop=stop, episode_seed=lambda s, e, g=group: episode_seed(s, e, g))
        sims.append(threading.Thread(target=sim.run, daemon=True))
    sims[0].start()
    critic = NodeThread(Role.CRITIC, "main", lambda rt: CriticNode(rt, CriticNodeSettings(
        team=TEAM, seed=config.seed, learning_starts=config.learning_starts, max_transitions=K, groups=GROUPS),
        locked_critic), bus=bus())
    agents = {a: agent(a) for a in TEAM}
    outcomes: dict[int, dict[int, object]] = defaultdict(dict)
    with open_session(bus()) as watcher:
        box = Inbox(watcher, keys.data_key(RUN, keys.OUTCOME, keys.ENV_ID), keys.OUTCOME.schema, BadInputLog("w"),
                    RUN)
        box.also(keys.data_key(RUN, keys.OUTCOME, keys.ENV_ID, 1), keys.OUTCOME.schema)
        progress = Inbox(watcher, keys.data_key(RUN, keys.CRITIC_PROGRESS, "main"), keys.CRITIC_PROGRESS.schema,
                         BadInputLog("w"), RUN)
        progress.also(keys.data_key(RUN, keys.CRITIC_PROGRESS, "main", 1), keys.CRITIC_PROGRESS.schema)
        sims[1].start()
        critic.start()
        for node in agents.values():
            node.start()
        reported = {0: 0, 1: 0}
        deadline = time.monotonic() + 300
        while not critic.result and not critic.error:
            assert time.monotonic() < deadline, f"the run stalled (progress per group {reported})"
            got = progress.get(timeout=0.5)
            if got is not None:
                reported[got.group] = max(reported[got.group], got.message.transitions)
            for received in box.drain():
                outcomes[received.group][received.message.step] = received.message
        for received in box.drain():
            outcomes[received.group][received.message.step] = received.message
        box.undeclare()
        progress.undeclare()
    stop.set()
    for node in (critic, *agents.values()):
        node.stop()
    for thread in sims:
        thread.join(timeout=30)
    if router is not None:
        router.join(timeout=10)

    node = critic.node
    replay = node.replay
    assert node.transitions == K and node.critic.updates > 0
    valid = np.flatnonzero(replay.valid)
    assert len(valid) == K  # every transition of both groups in the one replay (no overwrite at this size)
    groups = node.protocol.frames.groups[valid]
    per_group = {g: int((groups == g).sum()) for g in range(GROUPS)}
    assert min(per_group.values()) >= 10, per_group  # both groups fed it
    nxt = replay.next[valid]
    assert (node.protocol.frames.groups[nxt] == groups).all()  # o' is always its own group's ...
    assert (node.protocol.frames.steps[nxt] == node.protocol.frames.steps[valid] + 1).all()  # ... next step
    ends = 0
    for k, n, g in zip(valid, nxt, groups, strict=True):
        before, after = outcomes[g][int(node.protocol.frames.steps[k])], outcomes[g][int(node.protocol.frames.steps[n])]
        assert before.episode == after.episode and not after.episode_start  # never across an episode end
        assert not (before.terminated or before.truncated)  # nothing is stored out of a last observation
        assert np.isclose(replay.reward[k], after.reward)
        ends += after.terminated or after.truncated
    assert ends >= GROUPS  # each group's episodes ended inside the replay (12-step episodes)
    assert {g for g in range(GROUPS) if any(o.terminated or o.truncated for o in outcomes[g].values())} == {0, 1}
    # The groups ran different episodes (seeded apart) and the agents found every frame by its key.
    first = [outcomes[g][min(outcomes[g])].distance for g in range(GROUPS)]
    assert first[0] != first[1]
    for a in agents.values():
        assert a.node.counters["store_misses"] == 0 and a.node.gradients_applied == node.gradients_sent
        assert a.node.counters["critic_timeouts"] == a.node.counters["message_timeouts"] == 0  # at full speed
    assert node.counters["slices_sent"] == 0


def test_up_runs_two_groups_as_processes(tmp_path) -> None:
    """``l2c up --groups 2``: two simulator processes with their own counters files, one critic fed by both."""
    import subprocess
    import sys

    import torch

    command = [sys.executable, "-m", "deploy.cli", "up", "--run", "g2", "--runs-dir", str(tmp_path), "--port",
               str(free_port()), "--groups", "2", "--steps", "40", "--sim-observation", "ground_truth",
               "--train-learning-starts", "20", "--train-critic-batch-size", "16", "--train-critic-replay-capacity",
               "2000", "--train-agent-hidden", "32", "--train-critic-hidden", "32", "--eval-every", "0",
               "--status-every-s", "5"]
    done = subprocess.run(command, capture_output=True, text=True, timeout=240)
    assert done.returncode == 0, done.stderr[-3000:]
    folder = tmp_path / "g2"
    for name in ("logs/sim.log", "logs/sim-g1.log", "roles/sim-g1.toml", "checkpoints/sim.json",
                 "checkpoints/sim-g1.json"):
        assert (folder / name).exists(), name
    critic = torch.load(folder / "checkpoints" / "critic.pt", weights_only=False)
    assert critic["transitions"] == 40
    frames, counters = read_replay_folder(folder / "checkpoints" / "critic.replay")
    assert counters["transitions"] == 40
    assert set(np.unique(frames["frame_group"][:counters["written"]])) == {0, 1}  # both groups' frames, one replay
    summary = json.loads([line for line in done.stdout.splitlines() if line.startswith('{"bench": "up"')][-1])
    assert summary["env_steps"] >= 40 and set(summary["restarts"]) == {"sim", "sim-g1", "critic", "agent-uav1",
                                                                        "agent-uav2"}


def test_episodes_of_interleaved_groups_are_tallied_apart() -> None:
    """One tally (the critic's, l2c up's episodes.csv) for every group: each group's episode in flight is its own."""
    from common.tally import EpisodeTally

    tally = EpisodeTally()
    tally.start(0)
    tally.start(1)  # group 1's reset must not drop group 0's episode in flight
    finished = []
    for t in range(6):
        for g in (0, 1):
            episode = tally.step(1.0 + g, ended=t == 2 + g, success=g == 0, stream=g)
            if episode is not None:
                finished.append((g, episode.ret, episode.length, episode.success))
    assert finished == [(0, 3.0, 3, True), (1, 8.0, 4, False)]
    assert tally.episodes == 2 and tally.means()["episode_length"] == 3.5
