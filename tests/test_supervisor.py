"""The supervisor restarts a crashed child, leaves a finished one alone, and stops the rest."""

from __future__ import annotations

import sys
from pathlib import Path

from deploy.orchestrate.supervisor import RoleProcess, Supervisor


def child(tmp_path: Path, name: str, code: str) -> RoleProcess:
    return RoleProcess(name, [sys.executable, "-c", code], tmp_path / f"{name}.log")


def wait_until(supervisor: Supervisor, condition, rounds: int = 600) -> list[str]:
    finished: list[str] = []
    for _ in range(rounds):
        finished += supervisor.check()
        if condition():
            return finished
        for role in supervisor.roles:
            if role.running:
                try:
                    role.process.wait(timeout=0.05)  # wait on the child, not on the clock
                except Exception:
                    pass
    raise AssertionError("condition never held")


def test_crashed_child_is_restarted_and_finished_child_is_not(tmp_path: Path) -> None:
    marker = tmp_path / "crashed-once"
    # Crashes the first time (exit 3), then runs until stopped.
    flaky = child(tmp_path, "flaky", f"""
import pathlib, signal, sys, time
m = pathlib.Path({str(marker)!r})
if not m.exists():
    m.write_text("x"); print("crashing"); sys.exit(3)
signal.signal(signal.SIGTERM, lambda *a: sys.exit(0))
print("up", flush=True)
while True: time.sleep(1)
""")
    done = child(tmp_path, "done", "print('job done')")
    supervisor = Supervisor([flaky, done], max_restarts=2)
    supervisor.start_all()
    finished = wait_until(supervisor, lambda: flaky.restarts == 1 and done.finished
                          and "up" in flaky.log_path.read_text())
    assert "done" in finished and supervisor.failed is None
    supervisor.stop_all()
    assert flaky.process.returncode == 0  # stopped by SIGTERM, cleanly
    log = flaky.log_path.read_text()
    assert "crashing" in log and "up" in log  # one log across restarts


def test_a_child_that_keeps_crashing_fails_the_run(tmp_path: Path) -> None:
    broken = child(tmp_path, "broken", "import sys; sys.exit(1)")
    supervisor = Supervisor([broken], max_restarts=2)
    supervisor.start_all()
    wait_until(supervisor, lambda: supervisor.failed is not None)
    assert broken.restarts == 2 and "broken exited with code 1" in supervisor.failed
    supervisor.stop_all()


def test_a_child_that_ignores_sigterm_is_killed(tmp_path: Path) -> None:
    stubborn = child(tmp_path, "stubborn", """
import signal, time
signal.signal(signal.SIGTERM, signal.SIG_IGN)
print("ready", flush=True)
while True: time.sleep(1)
""")
    supervisor = Supervisor([stubborn], stop_timeout_s=1.0)
    supervisor.start_all()
    for _ in range(200):
        if "ready" in stubborn.log_path.read_text():
            break
        try:
            stubborn.process.wait(timeout=0.05)
        except Exception:
            pass
    supervisor.stop_all()
    assert stubborn.process.returncode == -9


def test_a_child_that_fails_the_same_way_at_start_up_fails_the_run_at_once_with_its_log(tmp_path: Path) -> None:
    port_taken = child(tmp_path, "sim", "print('starting'); print('OSError: [Errno 98] Address already in use')"
                       "; raise SystemExit(1)")
    supervisor = Supervisor([port_taken], max_restarts=3)
    supervisor.start_all()
    wait_until(supervisor, lambda: supervisor.failed is not None)
    assert port_taken.restarts == 0 and "Address already in use" in supervisor.failed and "--port" in supervisor.failed
    fatal = child(tmp_path, "critic", "print('checkpoint /x/critic.pt cannot be read'); raise SystemExit(78)")
    supervisor = Supervisor([fatal], max_restarts=3)  # one child per supervisor: which fails first is no race
    supervisor.start_all()
    wait_until(supervisor, lambda: fatal.process.poll() is not None and supervisor.failed is not None)
    assert fatal.restarts == 0 and "critic.pt" in supervisor.failed
    same = child(tmp_path, "agent", "print('ValueError: size mismatch for actor'); raise SystemExit(1)")
    supervisor = Supervisor([same], max_restarts=3)
    supervisor.start_all()
    wait_until(supervisor, lambda: supervisor.failed is not None)
    assert same.restarts == 1 and "the same way twice" in supervisor.failed and "size mismatch" in supervisor.failed


def test_children_die_with_a_killed_supervisor(tmp_path: Path) -> None:
    import os
    import signal
    import subprocess
    import time

    pid_file = tmp_path / "child.pid"
    code = f"""
import sys, time
from pathlib import Path
from deploy.orchestrate.supervisor import RoleProcess, Supervisor
sleeper = "import os, time; open({str(pid_file)!r}, 'w').write(str(os.getpid())); time.sleep(120)"
role = RoleProcess("sleeper", [sys.executable, "-c", sleeper], Path({str(tmp_path / 'sleeper.log')!r}))
Supervisor([role]).start_all()
time.sleep(120)
"""
    parent = subprocess.Popen([sys.executable, "-c", code], cwd=Path(__file__).resolve().parents[1])
    for _ in range(400):
        if pid_file.exists() and pid_file.read_text():
            break
        time.sleep(0.05)
    pid = int(pid_file.read_text())
    parent.send_signal(signal.SIGKILL)
    parent.wait()
    for _ in range(200):
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return
        try:
            os.waitpid(pid, os.WNOHANG)
        except ChildProcessError:
            pass
        time.sleep(0.05)
    os.kill(pid, signal.SIGKILL)
    raise AssertionError("the child outlived its supervisor")
