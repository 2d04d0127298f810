"""The simulator node over real loopback Zenoh, driven by a fake agent in the test.

Checks the lockstep (state/image/outcome per step id, advance on the command),
the reset at episode end, the spaces queryable, the counted fallback for a
missing command, bad input (garbage, wrong size, wrong sender, stale step)
counted and dropped while the node keeps running, and the real-time pace.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import json  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from contextlib import contextmanager  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from deploy.build.seeds import episode_seed  # noqa: E402
from protocol import keys  # noqa: E402
from protocol.bus import (  # noqa: E402
    BadInputLog,
    BusConfig,
    Inbox,
    MeteredPublisher,
    ask,
    declare_alive,
    open_session,
)
from protocol.keys import Role  # noqa: E402
from protocol.ports import free_port  # noqa: E402
from protocol.schemas import (  # noqa: E402
    CommandMessage,
    ImageMessage,
    MetricsMessage,
    OutcomeMessage,
    SpacesMessage,
    StateMessage,
)
from simulator import SimConfig  # noqa: E402
from simulator.counters import STEP_IDS_RESERVED  # noqa: E402
from simulator.node import SimNode, SimNodeConfig  # noqa: E402

RUN = "simtest"
pytestmark = pytest.mark.timeout(120)


class FakeAgents:
    """Both agents' bus side: tokens, inboxes for what the sim publishes, uav1's command key."""

    def __init__(self, session) -> None:
        self.session = session
        self.bad = BadInputLog("fake")
        self.outcomes = Inbox(session, keys.data_key(RUN, keys.OUTCOME, keys.ENV_ID),
                              OutcomeMessage, self.bad, RUN)
        self.states = Inbox(session, keys.stream_wildcard(RUN, keys.STATE), StateMessage,
                            self.bad, RUN)
        self.images = Inbox(session, keys.stream_wildcard(RUN, keys.IMAGE), ImageMessage,
                            self.bad, RUN)
        self.command_key = keys.data_key(RUN, keys.COMMAND, "uav1")
        self.commands = MeteredPublisher(session, self.command_key)
        self.tokens = [declare_alive(session, RUN, Role.AGENT, a) for a in ("uav1", "uav2")]
        self.epoch = 0

    def outcome(self, timeout: float = 20.0) -> OutcomeMessage:
        got = self.outcomes.get(timeout=timeout)
        assert got is not None, "no outcome from the sim"
        self.epoch = got.message.epoch  # agents copy the simulator's epoch into their commands
        return got.message

    def command(self, step: int, episode: int, value=(1.0, 0.0), sender: str = "uav1") -> None:
        self.commands.put(CommandMessage(run=RUN, sender=sender, episode=episode, step=step, epoch=self.epoch,
                                         command=np.asarray(value, np.float32)))

    def close(self) -> None:
        for token in self.tokens:
            token.undeclare()
        for thing in (self.outcomes, self.states, self.images, self.commands):
            thing.undeclare()


@contextmanager
def sim_and_agents(**overrides):
    port = free_port()
    sim_kwargs = overrides.pop("sim", {})
    config = SimNodeConfig(run=RUN, bus=BusConfig(listen=[f"tcp/127.0.0.1:{port}"]),
                           sim=SimConfig(**sim_kwargs), start_timeout_s=30.0, **overrides)
    stop = threading.Event()
    node = SimNode(config, stop, episode_seed=episode_seed)
    result: dict[str, int] = {}
    thread = threading.Thread(target=lambda: result.setdefault("rc", node.run()), daemon=True)
    with open_session(BusConfig(listen=[], connect=[f"tcp/127.0.0.1:{port}"])) as session:
        agents = FakeAgents(session)
        thread.start()
        try:
            yield node, agents, session
        finally:
            stop.set()
            thread.join(timeout=30)
            agents.close()
    assert not thread.is_alive()
    assert result.get("rc") == 0


def test_lockstep_observations_and_reset_at_episode_end():
    with sim_and_agents(sim={"max_episode_steps": 3}) as (node, agents, session):
        seen = []
        for _ in range(9):
            out = agents.outcome()
            seen.append((out.step, out.episode, out.episode_start, out.truncated, out.reward))
            vectors = {}
            for _ in range(2):
                got = agents.states.get(timeout=10)
                assert got is not None and got.message.step == out.step
                vectors[keys.parse_data_key(got.key).entity_id] = got.message.vector
            assert vectors["uav1"].shape == (36,) and vectors["uav2"].shape == (0,)
            images = {}
            for _ in range(2):
                got = agents.images.get(timeout=10)
                assert got is not None and got.message.step == out.step
                images[keys.parse_data_key(got.key).entity_id] = got.message.image
            assert images["uav1"].shape == (3, 48, 96) and images["uav2"].shape == (3, 96, 96)
            if not (out.terminated or out.truncated):
                agents.command(out.step, out.episode, (0.2, 0.0))
        spaces = ask(session, keys.data_key(RUN, keys.SPACES, "uav2"), SpacesMessage,
                     agents.bad, RUN)
    assert [s[:3] for s in seen] == [
        (0, 0, True), (1, 0, False), (2, 0, False), (3, 0, False),
        (4, 1, True), (5, 1, False), (6, 1, False), (7, 1, False), (8, 2, True),
    ]
    assert [s[3] for s in seen] == [False, False, False, True, False, False, False, True, False]
    assert seen[0][4] == 0.0 and seen[4][4] == 0.0  # no reward at a reset
    assert spaces is not None and spaces.vector_dim == 0 and spaces.action_dim == 0
    assert list(spaces.image_shape) == [3, 96, 96]
    assert node.stats.missing_commands == 0 and agents.bad.total == 0
    assert node.stats.episodes == 2


def test_bad_commands_are_counted_and_dropped_and_a_missing_one_falls_back():
    with sim_and_agents(timeout_s=0.5, sim={"observation": "ground_truth"}) as (
            node, agents, session):
        out = agents.outcome()
        assert out.step == 0
        session.put(agents.command_key, b"\x00garbage")  # undecodable
        agents.command(0, 0, (1.0, 0.0, 0.0))  # wrong size
        agents.command(0, 0, sender="uav2")  # someone else's key
        agents.command(0, 0, (1.0, 0.0))  # the good one
        out = agents.outcome()
        assert out.step == 1
        agents.command(0, 0)  # stale: step 0 is over
        # No command for step 1: the sim hovers after the timeout and goes on.
        start = time.monotonic()
        out = agents.outcome()
        assert out.step == 2 and time.monotonic() - start >= 0.4
        agents.command(2, 0)
        assert agents.outcome().step == 3
        state = agents.states.get(timeout=5)
        assert state is not None
    stats = node.stats
    assert stats.missing_commands == 1
    assert stats.dropped_commands["command_bad_size"] == 1
    assert stats.dropped_commands["command_stale"] == 1
    # The garbage and the wrong sender are the inbox's count (identity comes from the key).
    assert sum(stats.dropped_commands.values()) == 2


def test_garbage_is_counted_and_reported_in_metrics():
    with sim_and_agents(timeout_s=2.0, metrics_every=2,
                        sim={"observation": "ground_truth"}) as (node, agents, session):
        metrics = Inbox(session, keys.data_key(RUN, keys.SIM_METRICS, keys.ENV_ID),
                        MetricsMessage, agents.bad, RUN)
        agents.outcome()
        for _ in range(3):
            session.put(agents.command_key, b"not msgpack at all")
        for step in range(4):
            agents.command(step, 0, (0.0, 0.0))
            assert agents.outcome().step == step + 1
        got = metrics.get(timeout=10)
        metrics.undeclare()
    assert got is not None
    assert got.message.values["env/bad_inputs"] == 3
    assert got.message.values["env/missing_commands"] == 0


def test_real_time_mode_paces_steps_at_ten_hertz():
    with sim_and_agents(real_time=True, sim={"observation": "ground_truth"}) as (
            node, agents, session):
        times = []
        for _ in range(6):
            out = agents.outcome()
            times.append(time.monotonic())
            agents.command(out.step, out.episode)  # at once: the clock, not the agent, paces
    assert times[-1] - times[1] >= 4 * 0.1 * 0.9


def test_l2c_sim_runs_as_its_own_process():
    import subprocess
    import sys

    port = free_port()
    with open_session(BusConfig(listen=[], connect=[f"tcp/127.0.0.1:{port}"])) as session:
        agents = FakeAgents(session)
        proc = subprocess.Popen(
            [sys.executable, "-m", "deploy.cli", "sim", "--run", RUN, "--max-steps", "4",
             "--start-timeout-s", "30", "--bus-listen", f"tcp/127.0.0.1:{port}",
             "--sim-observation", "ground_truth"],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            steps = []
            for _ in range(4):
                out = agents.outcome(timeout=60)
                steps.append(out.step)
                agents.command(out.step, out.episode)
            output, _ = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
            agents.close()
    assert steps == [0, 1, 2, 3]
    assert proc.returncode == 0, output


def test_episodes_are_seeded_like_the_serial_trainer_and_recorded(tmp_path):
    import cv2

    from simulator import parallel_env

    with sim_and_agents(record_every=2, record_dir=str(tmp_path),
                        sim={"observation": "ground_truth", "max_episode_steps": 2}) as (
            node, agents, session):
        distances = []
        for _ in range(9):  # episodes 0, 1, 2 (3 step ids each)
            out = agents.outcome()
            if out.episode_start:
                distances.append(out.distance)
            if not (out.terminated or out.truncated):
                agents.command(out.step, out.episode)
    reference = parallel_env(observation="ground_truth")
    expected = [reference.reset(seed=episode_seed(0, e))[1]["uav1"]["distance"] for e in range(3)]
    assert distances == pytest.approx(expected, abs=1e-5)  # float32 on the wire
    videos = sorted(p.name for p in tmp_path.iterdir())
    assert videos == [f"{RUN}-episode000000.mp4", f"{RUN}-episode000002.mp4"]
    video = cv2.VideoCapture(str(tmp_path / videos[0]))
    assert int(video.get(cv2.CAP_PROP_FRAME_COUNT)) == 3  # reset + 2 steps


def test_a_step_is_republished_while_waiting_and_a_fallback_is_marked_in_the_outcome():
    # timeout 3 s: the step in flight is published again every 0.5 s for peers that missed it.
    with sim_and_agents(timeout_s=3.0, sim={"observation": "ground_truth"}) as (node, agents, session):
        first = agents.outcome()
        assert first.step == 0 and not first.commands_missing
        again = agents.outcome(timeout=2.0)  # nobody answered: step 0 comes again, well before the timeout
        assert (again.step, again.episode, again.episode_start) == (0, 0, True)
        out = agents.outcome()
        while out.step == 0:
            out = agents.outcome()
        # The fallback (hover) was executed, not uav1's action: the outcome says so.
        assert out.step == 1 and out.commands_missing
        agents.command(1, 0)
        out = agents.outcome()
        while out.step == 1:
            out = agents.outcome()
        assert out.step == 2 and not out.commands_missing
    assert node.stats.resends >= 1 and node.stats.missing_commands == 1


def test_a_restarted_simulator_continues_its_step_and_episode_ids(tmp_path):
    state = str(tmp_path / "sim.json")
    with sim_and_agents(timeout_s=5.0, state_path=state, sim={"observation": "ground_truth"}) as (_, agents, _s):
        assert agents.outcome().step == 0
        agents.command(0, 0)
        assert agents.outcome().step == 1
    with sim_and_agents(timeout_s=5.0, state_path=state, sim={"observation": "ground_truth"}) as (_, agents, _s):
        out = agents.outcome()
    # A fresh episode after the ids the first run reserved: no step id or episode id is reused.
    assert (out.step, out.episode, out.episode_start) == (STEP_IDS_RESERVED, 1, True)
    assert json.loads(Path(state).read_text()) == {"step": 2 * STEP_IDS_RESERVED - 1, "episode": 1}


def test_a_resumed_simulator_tells_its_peers_the_step_it_goes_on_from(tmp_path):
    """Resumed agents and critic anchor their step windows on the step the spaces name: a long first run's next step
    ids (here 5,000) would otherwise lie beyond the window of an anchor at 0 and be refused for ever."""
    state = tmp_path / "sim.json"
    state.write_text(json.dumps({"step": 4_999, "episode": 41}))
    with sim_and_agents(timeout_s=5.0, state_path=str(state), sim={"observation": "ground_truth"}) as (_, agents,
                                                                                                      session):
        spaces = ask(session, keys.data_key(RUN, keys.SPACES, "uav1"), SpacesMessage, agents.bad, RUN)
        out = agents.outcome()
    assert spaces is not None and spaces.step == 5_000
    assert (out.step, out.episode, out.episode_start) == (5_000, 42, True)
