"""End to end: ``l2c up`` runs every role as its own process, survives a killed critic, and resumes a run."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from critic.replay_journal import read_replay_folder
from protocol import keys
from protocol.bus import BadInputLog, BusConfig, Inbox, Liveliness, open_session
from protocol.keys import Role
from protocol.ports import free_port
from protocol.schemas import CriticProgress

SMALL = [
    "--sim-observation", "ground_truth", "--train-learning-starts", "20", "--train-critic-batch-size", "16",
    "--train-critic-replay-capacity", "2000", "--train-agent-hidden", "32", "--train-critic-hidden", "32",
    "--checkpoint-every", "20", "--status-every-s", "5",
]


def l2c_up(runs: Path, run: str, *extra: str) -> list[str]:
    return [sys.executable, "-m", "deploy.cli", "up", "--run", run, "--runs-dir", str(runs), "--port",
            str(free_port()), *SMALL, *extra]


def summary_of(stdout: str) -> dict:
    return json.loads([line for line in stdout.splitlines() if line.startswith('{"bench": "up"')][-1])


def test_up_runs_a_budget_then_resumes_it(tmp_path: Path) -> None:
    short = ("--sim-max-episode-steps", "15")  # episodes end in both parts of the run
    first = subprocess.run(l2c_up(tmp_path, "e2e", "--steps", "40", *short), capture_output=True, text=True,
                           timeout=240)
    assert first.returncode == 0, first.stderr[-3000:]
    folder = tmp_path / "e2e"
    for name in ("config.toml", "roles/critic.toml", "logs/sim.log", "logs/agent-uav1.log", "episodes.csv",
                 "metrics.csv", "report/bandwidth.json", "report/bandwidth.png", "report/summary.json"):
        assert (folder / name).exists(), name
    assert torch.load(folder / "checkpoints" / "critic.pt", weights_only=False)["transitions"] == 40
    # The bandwidth report comes from every role's count of what it sent, final counts included.
    report = json.loads((folder / "report" / "bandwidth.json").read_text())
    observations = report["topics"]["l2c/e2e/agent/uav1/observation"]
    assert observations["link"] == "network" and observations["messages"] >= 41  # 40 transitions + a start
    assert report["topics"]["l2c/e2e/sim/uav1/state"]["link"] == "onboard"
    assert report["env_steps"] >= 40 and report["network_bytes"] > 0
    # Typed traffic reports (TrafficMessage), not byte counts dressed up as metrics. A report's own bytes
    # are in its sender's next report: roles that reported more than once (at step 0 and on exit) show them.
    assert {"l2c/e2e/critic/main/traffic", "l2c/e2e/agent/uav1/traffic", "l2c/e2e/agent/uav2/traffic"} <= set(
        report["topics"])
    assert "sent_bytes" not in (folder / "metrics.csv").read_text()
    again = subprocess.run(l2c_up(tmp_path, "e2e", "--steps", "40"), capture_output=True, text=True, timeout=60)
    assert again.returncode == 2 and "--resume" in again.stderr  # an existing run is never overwritten
    episodes = (folder / "episodes.csv").read_text().splitlines()[1:]

    resumed = subprocess.run(l2c_up(tmp_path, "e2e", "--steps", "80", "--resume", *short), capture_output=True,
                             text=True, timeout=240)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    critic = torch.load(folder / "checkpoints" / "critic.pt", weights_only=False)
    assert critic["transitions"] == 80
    _, counters = read_replay_folder(folder / "checkpoints" / "critic.replay")
    assert counters["num_valid"] >= 79  # the first 40 transitions were kept across the restart
    assert "resumed from" in (folder / "logs" / "critic.log").read_text()
    # Counters continue: env steps and episode ids of the resumed part follow those of the first.
    rows = [line.split(",") for line in (folder / "episodes.csv").read_text().splitlines()[1:]]
    first, later = rows[:len(episodes)], rows[len(episodes):]
    # The report covers the whole run, the earlier part's episodes too (a resumed run once reported only its own).
    summary = summary_of(resumed.stdout)
    assert first and later and summary["episodes"] == len(rows)
    # ... and its bytes: the earlier part's traffic totals are carried, not lost when the roles' meters restart.
    again_report = json.loads((folder / "report" / "bandwidth.json").read_text())
    assert again_report["topics"]["l2c/e2e/agent/uav1/observation"]["messages"] >= observations["messages"] + 40
    assert json.loads((folder / "report" / "summary.json").read_text())["episodes"] == len(rows)
    assert int(later[0][0]) > int(first[-1][0]) and int(later[0][1]) > int(first[-1][1])


class WatchedRun:
    """An ``l2c up`` process and a session on its hub that follows the critic's progress; on leaving the
    ``with`` block the run gets ``stop_signal`` and its output is kept (``stdout``, ``stderr``, ``returncode``)."""

    def __init__(self, runs: Path, run: str, *extra: str, stop_signal: int = signal.SIGTERM) -> None:
        self.run, self.stop_signal, self.port = run, stop_signal, free_port()
        command = l2c_up(runs, run, *extra)
        command[command.index("--port") + 1] = str(self.port)
        self.command = command

    def __enter__(self) -> WatchedRun:
        self.process = subprocess.Popen(self.command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        # Closed in reverse on leaving: the subscriptions are undeclared, the session closed, then the run stopped.
        self._held = contextlib.ExitStack()
        self._held.callback(self._stop)
        try:
            session = self._held.enter_context(
                open_session(BusConfig(listen=[], connect=[f"tcp/127.0.0.1:{self.port}"])))
            self.live = Liveliness(session, self.run)
            self._held.callback(self.live.undeclare)
            self.progress = Inbox(session, keys.data_key(self.run, keys.CRITIC_PROGRESS, "main"), CriticProgress,
                                  BadInputLog("test"), self.run)
            self._held.callback(self.progress.undeclare)
        except BaseException:
            self._held.close()
            raise
        return self

    def transitions_reach(self, n: int, within_s: float | None = None) -> int:
        """The critic's count once it is >= n; fails after 120 s without progress, or after ``within_s``."""
        deadline = None if within_s is None else time.monotonic() + within_s
        while True:
            got = self.progress.get(timeout=120 if deadline is None else max(0.1, deadline - time.monotonic()))
            assert got is not None, "no progress from the critic"
            assert deadline is None or time.monotonic() < deadline, f"fewer than {n} transitions in time"
            if got.message.transitions >= n:
                return got.message.transitions

    def _stop(self) -> None:
        self.process.send_signal(self.stop_signal)
        self.stdout, self.stderr = self.process.communicate(timeout=120)
        self.returncode = self.process.returncode

    def __exit__(self, *exc: object) -> None:
        self._held.close()


def test_up_restarts_a_killed_critic_and_stops_everything_on_sighup(tmp_path: Path) -> None:
    # SIGHUP: the terminal closed; everything stops and the report is written.
    with WatchedRun(tmp_path, "crash", stop_signal=signal.SIGHUP) as up:
        assert up.live.wait_for({(Role.CRITIC, "main")}, timeout=120)
        up.transitions_reach(45)  # past learning_starts and two checkpoints
        critic_pid = _pid_of_role(tmp_path / "crash", "critic")
        os.kill(critic_pid, signal.SIGKILL)
        assert up.live.wait_gone(Role.CRITIC, "main", timeout=60)
        assert up.live.wait_for({(Role.CRITIC, "main")}, timeout=120), "the critic was not restarted"
        up.progress.drain()
        resumed = up.transitions_reach(1)
        assert resumed >= 40  # it resumed from its checkpoint, replay and all
        up.transitions_reach(resumed + 20)  # and the run goes on
    assert up.returncode == 0, up.stderr[-3000:]
    summary = summary_of(up.stdout)
    assert summary["restarts"]["critic"] == 1 and summary["status"] == "interrupted"
    assert json.loads((tmp_path / "crash" / "report" / "summary.json").read_text())["status"] == "interrupted"
    for name in ("sim", "critic", "agent-uav1", "agent-uav2"):
        with pytest.raises(AssertionError, match="no process runs"):
            _pid_of_role(tmp_path / "crash", name)
    assert "resumed from" in (tmp_path / "crash" / "logs" / "critic.log").read_text()


def _pid_of_role(folder: Path, name: str) -> int:
    """The pid the supervisor logged for a role (its own log line, in its stderr, is not reachable here)."""
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit():
            try:
                cmdline = (proc / "cmdline").read_bytes().split(b"\0")
            except OSError:
                continue
            if str(folder / "roles" / f"{name}.toml").encode() in cmdline:
                return int(proc.name)
    raise AssertionError(f"no process runs {name}")


def test_up_returns_to_full_speed_after_an_agent_is_paused_past_every_timeout(tmp_path: Path) -> None:
    # The first wave's run never recovered from SIGSTOP + SIGCONT of uav2 (894 -> 897 steps in 100 s). With a
    # 4 s timeout, a 6 s pause outlasts every wait on a peer; the run must then go on at lockstep speed, not
    # at one step per timeout (40 steps would take 160 s at that pace).
    with WatchedRun(tmp_path, "pause", "--timeout-s", "4") as up:
        assert up.live.wait_for({(Role.CRITIC, "main")}, timeout=120)
        before = up.transitions_reach(45, within_s=120)  # learning, past two checkpoints
        uav2 = _pid_of_role(tmp_path / "pause", "agent-uav2")
        os.kill(uav2, signal.SIGSTOP)
        time.sleep(6.0)
        os.kill(uav2, signal.SIGCONT)
        up.progress.drain()
        up.transitions_reach(before + 40, within_s=60)
    assert up.returncode == 0, up.stderr[-3000:]
    assert summary_of(up.stdout)["restarts"]["agent-uav2"] == 0  # paused, not restarted
