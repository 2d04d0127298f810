"""The fault rules every node follows (protocol.faults): one timeout, gradient counts, strict continuity."""

from __future__ import annotations

import pytest

from protocol.faults import GradientCount, Timeouts, peer_message_lost, transition_continues


def test_every_wait_derives_from_one_timeout_and_nests_inside_the_simulators() -> None:
    t = Timeouts(30.0)
    assert t.command_s == 30.0
    # An agent waits for a message, then for the critic (whose rounds wait for replies): all within the sim's wait.
    assert t.message_s + t.critic_s < t.command_s and t.reply_s < t.critic_s
    assert t.resend_s < t.message_s and Timeouts(2.0).resend_s == 0.5 and Timeouts(600).resend_s == 5.0
    with pytest.raises(ValueError, match="timeout_s"):
        Timeouts(0)


def test_a_peer_message_overtaken_by_a_later_one_of_the_same_peer_is_lost() -> None:
    # Back from a 40 s SIGSTOP, an agent found the states of the steps sent before its transport closed but not
    # its peer's messages of them, and waited message_s for each: 10 s before it caught up (bench/faults.py).
    assert peer_message_lost(4404, [4419, 4420])  # the peer's resend of its latest came: 4404 never will
    assert not peer_message_lost(4404, [])  # nothing later: it may still come (wait, up to message_s)
    assert not peer_message_lost(4404, [4403, 4404])  # only earlier ones (or this one, held elsewhere)


def test_gradient_count_adopts_the_critics_count_after_a_loss_or_a_restart() -> None:
    count = GradientCount()
    assert not count.ready(1)
    count.on_count(5)  # first contact: adopted
    assert count.applied == 5 and count.ready(5) and not count.ready(6)
    count.on_gradient()
    assert count.ready(6)
    count.give_up(8)  # two gradients never came
    assert (count.applied, count.lost) == (8, 2)
    count.on_request(3)  # the critic restarted from an older checkpoint: its count wins
    assert (count.applied, count.resyncs) == (3, 1)
    count.give_up(2)  # never backwards
    assert count.applied == 3


def test_a_transition_is_stored_only_when_it_happened_as_reported() -> None:
    base = dict(episode_start=False, open_episode=True, step=8, previous_step=7, episode=2, previous_episode=2,
                actions_complete=True, commands_executed=True)
    assert transition_continues(**base)
    for change in (dict(episode_start=True), dict(open_episode=False), dict(previous_step=6),
                   dict(previous_step=None), dict(previous_step=8), dict(episode=3), dict(actions_complete=False),
                   dict(commands_executed=False)):
        assert not transition_continues(**{**base, **change}), change


def test_the_supervisor_counts_a_republished_step_once(tmp_path) -> None:
    from deploy.orchestrate.watcher import RunWatcher
    from protocol.schemas import OutcomeMessage

    def outcome(step: int, episode: int = 0, start: bool = False, end: bool = False) -> OutcomeMessage:
        return OutcomeMessage(run="r", sender="sim", episode=episode, step=step, episode_start=start, reward=1.0,
                              terminated=end, truncated=False, distance=1.0, success=end, collision=None,
                              reason="success" if end else None)

    watcher = RunWatcher(tmp_path, "r")
    for message in (outcome(0, start=True), outcome(0, start=True), outcome(1), outcome(1), outcome(2, end=True),
                    outcome(2, end=True), outcome(3, 1, start=True), outcome(4, 1)):
        watcher.on_outcome(message)
    assert (watcher.env_steps, watcher.episodes) == (3, 1)
    watcher.on_outcome(outcome(0, 0, start=True))  # a simulator restarted without its counters file
    watcher.on_outcome(outcome(1, 0))
    assert watcher.env_steps == 4
    watcher.close()


def test_resume_keeps_the_saved_config_and_refuses_conflicting_flags_by_name(tmp_path, capsys) -> None:
    from deploy.cli import main
    from deploy.config import save
    from deploy.orchestrate.up_config import UpConfig, resolve
    from protocol.bus import BusConfig
    from simulator.config import SimConfig

    save(UpConfig(run="r", runs_dir=str(tmp_path), sim=SimConfig(observation="ground_truth"), checkpoint_every=7),
         tmp_path / "r" / "config.toml")
    given = {"run", "runs_dir", "resume", "steps"}
    resumed = resolve(UpConfig(run="r", runs_dir=str(tmp_path), resume=True, steps=99), given)
    assert (resumed.sim.observation, resumed.checkpoint_every, resumed.steps) == ("ground_truth", 7, 99)
    router = BusConfig(connect=["tcp/10.0.0.2:7447"])  # the run moved behind a router: how roles meet, not what
    moved = resolve(UpConfig(run="r", runs_dir=str(tmp_path), resume=True, bus=router), given | {"bus.connect"})
    assert moved.bus.connect == ["tcp/10.0.0.2:7447"] and moved.sim.observation == "ground_truth"
    with pytest.raises(ValueError, match=r"--sim-observation 'camera' \(the run has 'ground_truth'\)"):
        resolve(UpConfig(run="r", runs_dir=str(tmp_path), resume=True, sim=SimConfig(observation="camera")),
                given | {"sim.observation"})
    for argv, message in ((["--run", "nothing-here"], "no run to continue"), ([], "needs --run"),
                          (["--run", "r", "--checkpoint-every", "9"], "--checkpoint-every 9")):
        with pytest.raises(SystemExit) as exit_:
            main(["up", "--runs-dir", str(tmp_path), "--resume", *argv])
        assert exit_.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "nothing-here").exists()


def test_a_corrupt_or_foreign_checkpoint_is_one_error_that_names_the_file(tmp_path) -> None:
    import torch

    from common.checkpoint import CheckpointError, load_checkpoint, restore, save_checkpoint

    path = save_checkpoint(tmp_path / "agent-uav1.pt", {"learner": {"w": torch.zeros(3)}})
    path.write_bytes(path.read_bytes()[:40])  # truncated
    with pytest.raises(CheckpointError, match="agent-uav1.pt cannot be read"):
        load_checkpoint(path)
    save_checkpoint(path, {"learner": {"w": torch.zeros(3)}})
    target = torch.nn.Linear(2, 2)
    with pytest.raises(CheckpointError, match="agent-uav1.pt does not fit this run"):
        restore(path, lambda state: target.load_state_dict(state["learner"]))
    assert restore(tmp_path / "none.pt", lambda state: None) is None


def test_up_refuses_a_team_that_is_not_the_simulators() -> None:
    from deploy.orchestrate.up_config import UpConfig

    with pytest.raises(ValueError, match=r"team \['uav1', 'uav3'\] must list the simulator's agents"):
        UpConfig(run="r", team=["uav1", "uav3"])


def test_a_role_busy_when_told_to_stop_exits_after_the_grace_period() -> None:
    # An agent in its encoder pre-training burst sees the stop flag only minutes later; when its supervisor
    # has died, nobody would SIGKILL it (the faults bench found one running six minutes after SIGTERM).
    import subprocess
    import sys
    import time

    code = (
        "import os, signal, time\n"
        "import protocol.node as node\n"
        "from protocol.ports import free_port\n"
        "from protocol.bus import BusConfig\n"
        "from protocol.keys import Role\n"
        "node.STOP_GRACE_S = 1.0\n"
        "with node.NodeRuntime('grace', Role.AGENT, 'uav1', BusConfig(listen=[f'tcp/127.0.0.1:{free_port()}'],"
        " connect=[])):\n"
        "    os.kill(os.getpid(), signal.SIGTERM)\n"
        "    time.sleep(60)  # busy: never looks at the flag\n"
    )
    started = time.monotonic()
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 75, done.stderr[-2000:]
    assert time.monotonic() - started < 30 and "still running 1 s after the stop signal" in done.stderr


def test_a_session_retries_a_lost_hub_within_a_second_unless_its_config_file_says_otherwise(tmp_path) -> None:
    # Every role connects to the simulator's hub: after a restart of the simulator, Zenoh's own back-off (1 s
    # growing to 4 s) let the roles hear it again only 1.5-3 s after it was back.
    import json

    from protocol.bus import BusConfig, zenoh_config
    from protocol.faults import RECONNECT_RETRY_MS

    retry = json.loads(zenoh_config(BusConfig()).get_json("connect/retry"))
    assert retry["period_max_ms"] <= 1_000 and retry == {**RECONNECT_RETRY_MS, "period_increase_factor": 2.0}
    own = tmp_path / "zenoh.json5"
    own.write_text('{connect: {retry: {period_init_ms: 2000, period_max_ms: 8000, period_increase_factor: 2}}}')
    assert json.loads(zenoh_config(BusConfig(zenoh_config_file=str(own))).get_json("connect/retry"))[
        "period_max_ms"] == 8000
