"""What both attackers of ``bench/fuzz.py`` share: a live ``l2c up`` run started and ended by the bench
(``LiveRun``), the figures every run reports (``run_figures``), payloads in the positional wire layout of schema 6
that the decoder must refuse (``malformed_payloads``, ``with_nan``), and what the bench counts in what a run left
(poisoned and marked replay rows, the roles' sizes from their logs). The ``*_rows``, payload and parsing helpers are
pure (``tests/test_fuzz_helpers.py``)."""

from __future__ import annotations

import ast
import csv
import io
import json
import math
import os
import random
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MUJOCO_GL", "egl")

import msgpack  # noqa: E402
import numpy as np  # noqa: E402

from protocol import keys  # noqa: E402
from protocol.codec import DTYPE_CODES, SPLIT, decode  # noqa: E402
from protocol.ports import free_port  # noqa: E402
from protocol.schemas import (  # noqa: E402
    MESSAGE_CODES,
    ArrayField,
    FloatField,
)

TEAM = ["uav1", "uav2"]
INSIDER = "uav1"
"""Whose certificate the insider holds."""
MARK_METRIC = -999.0
"""A forged metric's value."""
MARK_BYTES = 10**12
"""A forged traffic report's byte count (a TB: no role of a short run sends that much)."""
OWN_METRIC_PREFIXES = {"sim": ("env/",), "critic": ("critic/", "train/"), "eval": ("eval/",)}
"""A role's metric names (an agent's: ``agent/<its id>/``)."""
MARK_OBS = 0.777
"""Marked values the insider sends under another identity (in range: only the identity is forged)."""
FAKE_VECTOR_DIM, FAKE_ACTION_DIM = 7, 3
"""The fake spaces an impostor answers (no real agent of the task has them)."""
VECTOR_LIMIT = 1e6
"""A state vector entry beyond this is no state of the task (positions and speeds are metres and m/s)."""
SMALL = ["--sim-observation", "ground_truth", "--train-learning-starts", "100", "--train-critic-batch-size", "32",
         "--train-critic-replay-capacity", "20000", "--train-agent-hidden", "32", "--train-critic-hidden", "32",
         "--checkpoint-every", "500", "--status-every-s", "5", "--eval-every", "0"]


def _pack(body: Any) -> bytes:
    return msgpack.packb(body, use_bin_type=True)


def _sized(shape: list[int]) -> list[int]:
    """``shape`` with at least one value (so an array of it can hold a NaN)."""
    return [max(d, 1) for d in shape]


def malformed_payloads(good: bytes, rng: random.Random) -> list[tuple[str | None, bytes]]:
    """Payloads the decoder must refuse, each with the ``DecodeErrorKind`` value it must raise when decoded as
    ``good``'s type (None: random bytes, any kind), built from ``good`` (a valid payload) in the positional layout
    of schema 6: ``[version, type code, run, sender, episode, step, epoch, fields...]``, arrays as
    ``[dtype code, *shape, bytes]`` or ``[SPLIT, *shape, head, bytes]``."""
    body = msgpack.unpackb(good, raw=False)
    cls = MESSAGE_CODES[body[1]]
    rules = list(cls.rules().items())
    at = {name: 2 + n for n, (name, _) in enumerate(rules)}

    def changed(index: int, value: Any) -> bytes:
        out = list(body)
        out[index] = value
        return _pack(out)

    other_code = next(code for code in MESSAGE_CODES if code != body[1])
    out: list[tuple[str | None, bytes]] = [
        (None, rng.randbytes(rng.randint(0, 200))),
        ("truncated", good[:-3]), ("truncated", good[:1]),
        ("malformed", good + b"\x00"), ("malformed", _pack(7)), ("malformed", b"\xc1"),
        ("malformed", _pack(["x" * 5000])), ("malformed", _pack(list(range(65)))),
        ("wrong_version", _pack({"v": 5, "t": cls.TYPE, "run": body[2], "sender": body[3]})),  # a schema-5 map
        ("wrong_version", changed(0, 99)), ("wrong_version", changed(0, "6")), ("wrong_version", _pack([])),
        ("wrong_type", changed(1, 99)), ("wrong_type", changed(1, other_code)), ("wrong_type", _pack(body[:1])),
        ("missing_field", _pack(body[:-1])), ("unknown_field", _pack([*body, 0])),
        ("bad_field", changed(at["step"], -1)), ("bad_field", changed(at["run"], "no/slash")),
        ("bad_field", changed(at["episode"], 1.5)), ("bad_field", changed(at["epoch"], 2**63)),
        ("bad_field", changed(at["sender"], None)),
    ]
    for name, spec in rules:
        index = at[name]
        if isinstance(spec, FloatField):
            out += [("non_finite", changed(index, math.nan)), ("non_finite", changed(index, math.inf)),
                    ("bad_field", changed(index, "1.0"))]
        if not isinstance(spec, ArrayField):
            continue
        if body[index] is None:  # an optional array left out: its faults are those of a one-value array
            code, shape = None, [1] * spec.ndim
        else:
            code, shape = body[index][0], _sized(list(np.shape(getattr(decode(good, cls), name))))
        plain = next(c for c, n in DTYPE_CODES.items() if n == spec.dtypes[0])
        size = int(np.prod(shape)) * np.dtype(spec.dtypes[0]).itemsize
        out += [("bad_dtype", changed(index, [9, *shape, bytes(size)])),
                ("bad_dtype", changed(index, [True, *shape, bytes(size)])),
                ("bad_shape", changed(index, [plain, *shape, bytes(size + 1)])),
                ("bad_shape", changed(index, [plain, *[-1] * len(shape), b""])),
                ("bad_shape", changed(index, [plain, *shape, 1, bytes(size)])),  # one dimension too many
                ("oversize", changed(index, [plain, *[10**7] * len(shape), b""])),
                ("bad_field", changed(index, "not an array"))]
        if "float32" in spec.dtypes:
            count = int(np.prod(shape))
            nan = np.full(count, np.nan, "<f4").tobytes()
            inf16 = np.full(count, np.inf, "<f2").tobytes()
            f32 = next(c for c, n in DTYPE_CODES.items() if n == "float32")
            out += [("non_finite", changed(index, [f32, *shape, nan])),
                    ("non_finite", changed(index, [SPLIT, *shape, 0, inf16])),
                    ("bad_shape", changed(index, [SPLIT, *shape, count + 1, inf16])),
                    ("bad_shape", changed(index, [SPLIT, *shape, 0, inf16 + b"\0"]))]
        elif code != SPLIT and "uint8" in spec.dtypes:
            out.append(("bad_dtype", changed(index, [SPLIT, *shape, 0, bytes(2 * int(np.prod(shape)))])))
    return out


def with_nan(payload: bytes, field_name: str) -> bytes:
    """``payload`` (a valid float32 array field ``field_name``) with NaN in place of its values: what a sender that
    skips the encoder's checks can send (every receiver must refuse it, ``non_finite``)."""
    body = msgpack.unpackb(payload, raw=False)
    cls = MESSAGE_CODES[body[1]]
    index = 2 + list(cls.rules()).index(field_name)
    shape = _sized(list(np.shape(getattr(decode(payload, cls), field_name))))
    f32 = next(c for c, n in DTYPE_CODES.items() if n == "float32")
    body[index] = [f32, *shape, np.full(int(np.prod(shape)), np.nan, "<f4").tobytes()]
    return _pack(body)


def poisoned_rows(replay: dict[str, np.ndarray], vector_limit: float = VECTOR_LIMIT) -> int:
    """Replay rows holding a value no real step has: non-finite anywhere, beyond [-1, 1] in a part stored in a
    compact float dtype (image features, heard messages) or in an action, beyond ``vector_limit`` in a state
    vector (float32 observation parts)."""
    rows = max((len(a) for a in replay.values()), default=0)
    bad = np.zeros(rows, bool)
    for name, array in replay.items():
        array = np.asarray(array)
        if array.dtype.kind != "f" or array.ndim == 0 or len(array) == 0:
            continue
        wide = np.abs(array.reshape(len(array), -1).astype(np.float64))
        limit = vector_limit if (name.startswith("obs_") and array.dtype == np.float32) else 1.0 + 1e-3
        if name == "reward":
            limit = math.inf
        bad[:len(array)] |= ~np.isfinite(wide).all(axis=1) | (wide > limit).any(axis=1)
    return int(bad.sum())


def marked_rows(replay: dict[str, np.ndarray], mark: float, tolerance: float = 2e-3) -> dict[str, int]:
    """Per observation part / action array, rows whose every value is ``mark`` (within float16 rounding)."""
    out = {}
    for name, array in replay.items():
        array = np.asarray(array)
        if not (name.startswith(("obs_", "act_")) and array.ndim == 2 and array.shape[1]):
            continue
        count = int((np.abs(array.astype(np.float64) - mark) <= tolerance).all(axis=1).sum())
        if count:
            out[name] = count
    return out


def stalled(figures: dict, steps: int, clean_steps_per_s: float | None) -> bool:
    """A run that did not finish its budget, or ran more than 2x slower than the clean run."""
    if figures.get("status") != "finished" or (figures.get("env_steps") or 0) < steps:
        return True
    return clean_steps_per_s is not None and (figures.get("env_steps_per_s") or 0.0) < clean_steps_per_s / 2


def forged_metric_rows(metrics_csv: str, mark: float = MARK_METRIC, insider: str = INSIDER) -> dict[str, int]:
    """Marked rows of ``metrics.csv`` (step, source, name, value, wall time) that the supervisor took in: credited to
    a role other than ``insider``, or under a name of another role (``OWN_METRIC_PREFIXES``; an agent's:
    ``agent/<its id>/``)."""
    credited, names = 0, 0
    for row in csv.DictReader(io.StringIO(metrics_csv)):
        try:
            value = float(row.get("value") or "nan")
        except ValueError:
            continue
        if value != mark:
            continue
        source, name = row.get("source", ""), row.get("name", "")
        if source != insider:
            credited += 1
        elif not name.startswith(OWN_METRIC_PREFIXES.get(source, (f"agent/{source}/",))):
            names += 1
    return {"credited_to_other_roles": credited, "in_other_roles_names": names}


def forged_traffic_topics(bandwidth: dict, run: str, mark_bytes: int = MARK_BYTES, insider: str = INSIDER) -> list[str]:
    """Topics of the run's bandwidth report (``report/bandwidth.json``) not the insider's, with a forged byte count."""
    own = f"{keys.PREFIX}/{run}/agent/{insider}/"
    return sorted(topic for topic, figures in (bandwidth.get("topics") or {}).items()
                  if not topic.startswith(own) and figures.get("total_bytes", 0) >= mark_bytes)


_CRITIC_READY = re.compile(r"critic: ready \(team \[[^]]*\], obs \[([0-9, ]*)\], actions \[([0-9, ]*)\]")


_AGENT_READY = re.compile(r"(\w+): ready \(obs (\d+), action (\d+), message (\d+)")


def critic_dims(log_text: str) -> tuple[list[int], list[int]] | None:
    """(obs dims, extended action dims) per agent from the critic's ``ready`` line (its last one)."""
    found = _CRITIC_READY.findall(log_text)
    if not found:
        return None
    obs, actions = found[-1]
    return [int(x) for x in obs.split(",")], [int(x) for x in actions.split(",")]


def agent_ready(log_text: str) -> dict[str, int] | None:
    """An agent's sizes from its last ``ready`` line: obs, action (actuator command), message."""
    found = _AGENT_READY.findall(log_text)
    if not found:
        return None
    _, obs, action, message = found[-1]
    return {"obs": int(obs), "action": int(action), "message": int(message)}


def _non_finite_arrays(state: Any) -> int:
    """Float tensors / arrays with a NaN or Inf anywhere in a loaded checkpoint."""
    if isinstance(state, dict):
        return sum(_non_finite_arrays(v) for v in state.values())
    if isinstance(state, list | tuple):
        return sum(_non_finite_arrays(v) for v in state)
    if hasattr(state, "is_floating_point") and state.is_floating_point():
        return int(not bool(state.isfinite().all()))
    if isinstance(state, np.ndarray) and state.dtype.kind == "f":
        return int(not np.isfinite(state).all())
    return 0


def child_pids(pid: int) -> list[int]:
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                out.append(int(entry.name))
    return out


def role_of(pid: int) -> str:
    try:
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return "?"
    return Path(cmd[-2].decode()).stem if len(cmd) >= 2 and cmd[-2].endswith(b".toml") else "?"


def saved_replay(checkpoints: Path) -> dict[str, np.ndarray]:
    """The critic's replay as it left it on disk (``critic.replay_journal``: increments and journal)."""
    from critic.replay_journal import read_replay_folder

    folder = checkpoints / "critic.replay"
    try:
        return read_replay_folder(folder)[0] if folder.is_dir() else {}
    except Exception as err:  # a replay the bench cannot read is reported, not fatal
        print(f"fuzz: cannot read {folder}: {err}", file=sys.stderr)
        return {}


@dataclass
class LiveRun:
    """One ``l2c up`` started by the bench (its stdout and stderr go to files beside the run folder)."""

    name: str
    folder: Path
    port: int
    secure: bool
    steps: int
    process: subprocess.Popen
    part: str = "up"
    """``up`` or ``resume``: names the files its stdout and stderr go to."""
    log_offsets: dict[str, int] = field(default_factory=dict)
    """Where each role's log (appended across parts) stood when this part started: ``log`` reads on from there."""
    started: float = field(default_factory=time.monotonic)
    after_finish: list[Callable[[], None]] = field(default_factory=list)
    """What the bench holds for the whole run (a connection flood) and lets go once it ended."""

    @classmethod
    def start(cls, out_dir: Path, name: str, steps: int, secure: bool, port: int | None = None,
              resume: bool = False) -> LiveRun:
        port = port or free_port()
        # The commands' default preset; a resumed run keeps its saved config, so it takes only the run's flags.
        command = [sys.executable, "-m", "deploy.cli", "up", "--run", name, "--runs-dir", str(out_dir),
                   "--port", str(port), "--steps", str(steps), *([] if resume else SMALL),
                   *(["--secure"] if secure else []), *(["--resume"] if resume else [])]
        part = "resume" if resume else "up"
        logs = out_dir / name / "logs"
        offsets = {log.stem: log.stat().st_size for log in logs.glob("*.log")} if logs.is_dir() else {}
        stdout = open(out_dir / f"{name}.{part}.stdout", "w")  # noqa: SIM115 (closed by the child's exit)
        stderr = open(out_dir / f"{name}.{part}.stderr", "w")  # noqa: SIM115
        process = subprocess.Popen(command, stdout=stdout, stderr=stderr, text=True, cwd=ROOT)
        stdout.close()
        stderr.close()
        return cls(name, out_dir / name, port, secure, steps, process, part, offsets)

    @property
    def stdout_path(self) -> Path:
        return self.folder.parent / f"{self.name}.{self.part}.stdout"

    def log(self, role: str) -> str:
        """What ``role`` logged in this part of the run."""
        try:
            with open(self.folder / "logs" / f"{role}.log", "rb") as f:
                f.seek(self.log_offsets.get(role, 0))
                return f.read().decode(errors="replace")
        except OSError:
            return ""

    def wait_for(self, condition: Callable[[], bool], timeout: float) -> bool:
        """Poll ``condition`` every 0.1 s until it holds (True), ``l2c up`` exits or ``timeout`` passes (False)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if condition():
                return True
            if self.process.poll() is not None:
                return condition()
            time.sleep(0.1)
        return False

    def wait_hub(self, timeout: float = 120.0) -> bool:
        """The simulator listens on the hub (its session is open; its certificates are written)."""
        return self.wait_for(lambda: "joined run" in self.log("sim"), timeout)

    def wait_ready(self, timeout: float = 300.0) -> bool:
        return self.wait_for(lambda: "critic: ready (" in self.log("critic"), timeout)

    def role_pid(self, role: str) -> int | None:
        return next((p for p in child_pids(self.process.pid) if role_of(p) == role), None)

    def finish(self, timeout: float) -> dict:
        """Wait for ``l2c up`` to end (after ``timeout`` s: stop it as Ctrl-C would, then kill it); its summary."""
        timed_out = False
        try:
            self.process.wait(timeout=max(timeout - (time.monotonic() - self.started), 1.0))
        except subprocess.TimeoutExpired:
            timed_out = True
            self.process.send_signal(signal.SIGINT)
            try:
                self.process.wait(timeout=90)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        wall = time.monotonic() - self.started
        for release in self.after_finish:
            release()
        try:
            text = self.stdout_path.read_text(errors="replace")
        except OSError:
            text = ""
        lines = [line for line in text.splitlines() if line.startswith('{"bench": "up"')]
        summary = json.loads(lines[-1]) if lines else {"status": "no summary", "restarts": {}}
        summary["timed_out"] = timed_out
        summary["wall_s"] = round(wall, 1)
        return summary


def refusals(log_text: str) -> dict[str, int]:
    """What a role counted and dropped, by kind, from the last ``dropped N bad messages: {...}`` line of its log
    (written as it leaves the run)."""
    lines = [line for line in log_text.splitlines() if "bad messages:" in line]
    if not lines:
        return {}
    try:
        counts = ast.literal_eval(lines[-1].split("bad messages:", 1)[1].strip())
    except (ValueError, SyntaxError):
        return {}
    return {str(k): int(v) for k, v in counts.items()} if isinstance(counts, dict) else {}


def run_figures(run: LiveRun, summary: dict, deliberate_restarts: int = 0) -> dict:
    """What every run reports: how it ended, its speed, crashes (restarts the bench did not cause, a failed run),
    poisoned replay rows, checkpoints with NaN or Inf, and what each role refused."""
    from common.checkpoint import load_checkpoint

    restarts = summary.get("restarts") or {}
    replay = saved_replay(run.folder / "checkpoints")
    broken = []
    for path in sorted((run.folder / "checkpoints").glob("*.pt")):
        try:
            if _non_finite_arrays(load_checkpoint(path)):
                broken.append(path.name)
        except Exception as err:  # a checkpoint the bench cannot read is a finding, not a bench failure
            broken.append(f"{path.name} ({type(err).__name__})")
    bad, tracebacks = {}, {}
    for log in sorted((run.folder / "logs").glob("*.log")):
        text = run.log(log.stem)
        if counts := refusals(text):
            bad[log.stem] = counts
        if text.count("Traceback"):
            tracebacks[log.stem] = text.count("Traceback")
    return {
        "status": summary.get("status"), "env_steps": summary.get("env_steps"),
        "env_steps_per_s": summary.get("env_steps_per_s"), "wall_s": summary.get("wall_s"),
        "timed_out": summary.get("timed_out"), "restarts": restarts, "failure": summary.get("failure"),
        "crashes": max(sum(restarts.values()) - deliberate_restarts, 0) + int(summary.get("status") == "failed"),
        "tracebacks_in_logs": tracebacks, "poisoned_rows": poisoned_rows(replay),
        "replay_rows": max((len(a) for a in replay.values()), default=0),
        "checkpoints_with_non_finite": broken, "refused_by_role": bad,
        "network_bytes_per_step": summary.get("network_bytes_per_step")}
