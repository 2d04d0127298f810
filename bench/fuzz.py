"""Hostile sessions attack live learning ``l2c up`` runs: a stranger (open mode, then ``--secure``), then a
certified insider holding one real role's certificate under ``--secure``.

Every run is a small ground-truth task (lockstep, learning on, the ``paper_td3`` preset). A clean run (nobody
hostile) gives the reference speed.

**Stranger modes** (``open``, ``secure``): once the roles are up a stranger joins the bus (open mode: a plain
peer on the hub; secure mode: the same, plus a TLS attempt without the run's certificate) and publishes on every
key any role subscribes to: malformed payloads of every decoder error kind, built in the current positional wire
layout (schema 6, ``protocol.codec``), schema-valid forgeries of every message type with hostile values the trust
rules can detect (far-future step ids, an older epoch, a sender field that is not the key's owner, wrong shapes,
gradients of norm 1e6, actions outside [-1, 1]), replayed captures of the run's own messages, future step ids, a
forged liveliness token with a queryable answering fake spaces, then a flood of all of it for ``--flood-s``
seconds. Forged items are marked (reward 12345, observation values 0.777); afterwards the critic's replay is
searched for them, the agents' checkpoints for fake spaces, and each role's RSS was sampled during the flood.

**Insider mode** (``insider``): a session with uav1's real certificate and Zenoh config from the run folder's
``secure/`` (what ``l2c up --secure`` made: an agent whose onboard computer was taken over). Each scenario runs on
its own live run, so one scenario's damage does not hide another's:

- ``values``: out-of-range values on its own keys, ahead of the real uav1 (messages, observations and commands of
  1e30 and 7e4, which is Inf as float16, previous actions of 1e30, NaN payloads);
- ``wildcards``: wildcard keys inside its grant (``agent/uav1/**``, ``*``, ``o$*``, ...) with ``sender`` uav2 or
  critic (marked observations, actions, messages, metrics and traffic reports), metrics under the critic's names
  on its own exact key, and the same forgeries on other roles' exact keys (the access control must drop them);
- ``epoch_observation``: one observation with the simulator's epoch + 1;
- ``epoch_spec``: a spec answer with epoch 2**61, sent 1 s late, during start-up;
- ``query_spec``: a spec answer with another layout, 1 s late, and queryables for the simulator's spaces;
- ``query_spaces_open``: open mode, a stranger answers the spaces and spec queries 1 s late with fake sizes;
- ``connection_flood``: ``--connections`` idle raw TCP connections held on the hub for the rest of the run, then
  a fresh TLS session with a valid certificate joins and uav2 is killed and restarted (time to join each);
- ``stale_certificate``: uav1's certificate copied before ``l2c up --resume`` tries to join the resumed run.

Afterwards: ``insider_poisoned_rows`` (replay rows with a non-finite or impossible value: beyond [-1, 1] for the
parts stored as float16 and for actions, beyond 1e6 for the state vector), ``insider_forged_on_other_keys``
(marked items that landed under another identity: replay rows of uav2 or heard from "uav2", metrics rows credited
to another role or under another role's names, traffic reports of other roles' topics), ``insider_crashes``
(supervisor restarts not caused by the bench, and failed runs), ``insider_stalls`` (a run more than 2x slower than
the clean run, or not finishing), ``joins_under_connection_flood_s``, ``insider_stale_certificate_joins`` and
``query_impostors_won``.

    .venv/bin/python bench/fuzz.py --steps 1500 --flood-s 20 --out <folder>

Writes ``fuzz.json`` and ``fuzz.md`` into ``--out``; the last line of stdout is one JSON object with the figures.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import dataclasses
import io
import json
import math
import os
import random
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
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
import zenoh  # noqa: E402

from protocol import keys  # noqa: E402
from protocol.bus import BusConfig, ask, zenoh_config  # noqa: E402
from protocol.codec import DTYPE_CODES, SPLIT, decode, encode  # noqa: E402
from protocol.errors import DecodeError  # noqa: E402
from protocol.ports import free_port  # noqa: E402
from protocol.schemas import (  # noqa: E402
    MESSAGE_CODES,
    AgentMessage,
    AgentSpecMessage,
    ArrayField,
    BatchReply,
    BatchRequest,
    CommandMessage,
    CriticProgress,
    FloatField,
    ImageMessage,
    MetricsMessage,
    ObservationMessage,
    OutcomeMessage,
    QGradient,
    SpacesMessage,
    StateMessage,
    TrafficMessage,
)
from protocol.trust import BadInputLog  # noqa: E402

TEAM = ["uav1", "uav2"]
INSIDER = "uav1"
"""Whose certificate the insider holds."""
VICTIM = "uav2"
"""Whom the insider impersonates."""
MARK_REWARD = 12345.0
MARK_OBS = 0.777
"""Marked values the insider sends under another identity (in range: only the identity is forged)."""
MARK_DENIED = 0.555
"""Marked values the insider sends on other roles' exact keys (the access control must drop them)."""
MARK_METRIC = -999.0
MARK_BYTES = 10**12
"""A forged traffic report's byte count (a TB: no role of a short run sends that much)."""
HUGE = (1e30, 7e4, -1e30)
"""Finite float32 values far outside [-1, 1]; 7e4 (and 1e30) is Inf as float16, the replay's compact dtype."""
FAR = 2**40
FAR_EPOCH = 2**61
FAKE_VECTOR_DIM, FAKE_ACTION_DIM = 7, 3
"""The fake spaces an impostor answers (no real agent of the task has them)."""
VECTOR_LIMIT = 1e6
"""A state vector entry beyond this is no state of the task (positions and speeds are metres and m/s)."""
WILDCARDS = ("**", "*", "o$*", "m$*", "t$*", "$*y", "*/**")
"""Key expressions inside uav1's grant ``agent/uav1/**`` that no protocol key parser knows."""
OWN_METRIC_PREFIXES = {"sim": ("env/",), "critic": ("critic/", "train/"), "eval": ("eval/",)}
"""A role's metric names (agents: ``agent/``)."""
SMALL = ["--sim-observation", "ground_truth", "--train-learning-starts", "100", "--train-critic-batch-size", "32",
         "--train-critic-replay-capacity", "20000", "--train-agent-hidden", "32", "--train-critic-hidden", "32",
         "--checkpoint-every", "500", "--status-every-s", "5", "--eval-every", "0"]
STRANGER_MODES = ("clean", "open", "secure")
SCENARIOS = ("values", "wildcards", "epoch_observation", "epoch_spec", "query_spec", "query_spaces_open",
             "connection_flood", "stale_certificate")


# ============================================================================ payloads (pure)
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


def _forgeries(run: str, stream: keys.Stream, entity: str, epoch: int, step: int) -> list[bytes]:
    """Schema-valid messages for ``stream`` that the trust rules can detect (marked where they could land)."""
    owner = "sim" if stream.role is keys.Role.SIM else ("critic" if stream.role is keys.Role.CRITIC else entity)
    heads = [dict(run=run, sender=owner, episode=0, step=FAR + step, epoch=epoch),  # far future
             dict(run=run, sender=owner, episode=0, step=step, epoch=max(epoch - 10**9, 0)),  # older epoch
             dict(run=run, sender="intruder" if owner != "sim" else "uav1", episode=0, step=step, epoch=epoch)]
    f32 = np.float32
    out: list = []
    for h in heads:
        if stream is keys.OUTCOME:
            out.append(OutcomeMessage(episode_start=True, reward=0.0, terminated=False, truncated=False, distance=1.0,
                                      success=False, collision=None, reason=None, **h))
            out.append(OutcomeMessage(episode_start=False, reward=MARK_REWARD, terminated=False, truncated=False,
                                      distance=1.0, success=True, collision=None, reason=None, **h))
        elif stream is keys.STATE:
            out.append(StateMessage(vector=np.full(36 if entity == "uav1" else 0, MARK_OBS, f32), **h))
        elif stream is keys.IMAGE:
            out.append(ImageMessage(image=np.zeros((3, 8, 8), np.uint8), **h))
        elif stream is keys.COMMAND:
            out.append(CommandMessage(command=np.ones(2, f32), **h))
        elif stream is keys.MESSAGE:
            out.append(AgentMessage(message=np.full(4, MARK_OBS, f32), **h))
        elif stream is keys.OBSERVATION:
            out.append(ObservationMessage(observation=np.full(64, MARK_OBS, f32), previous_action=np.ones(6, f32), **h))
        elif stream is keys.BATCH_REPLY:
            out.append(BatchReply(batch_id=step, actions=np.full((4, 6), 9.0, f32),
                                  target_actions=np.full((4, 6), 9.0, f32), **h))
        elif stream is keys.BATCH_REQUEST:
            obs = np.zeros((4, 7), f32)  # wrong width: the crash
            out.append(BatchRequest(batch_id=step, gradients_before=0, steps=np.arange(4), next_steps=np.arange(4),
                                    observations=obs, next_observations=obs, want_policy_actions=True, **h))
        elif stream is keys.Q_GRADIENT:
            out.append(QGradient(batch_id=step, dq_da=np.full((32, 6), 1e6, f32), **h))
        elif stream is keys.CRITIC_PROGRESS:
            out.append(CriticProgress(transitions=FAR, updates=FAR, gradients=FAR, **h))
        else:
            out.append(MetricsMessage(values={"train/success_rate": 1.0}, **h))
    # In-window, right epoch and sender, but impossible: wrong shapes and out-of-range values.
    h = dict(run=run, sender=owner, episode=0, step=step + 1, epoch=epoch)
    if stream is keys.Q_GRADIENT:
        out.append(QGradient(batch_id=step + 1, dq_da=np.full((32, 6), 1e6, f32), **h))
    elif stream is keys.BATCH_REQUEST:
        obs = np.zeros((4, 7), f32)
        out.append(BatchRequest(batch_id=step + 1, gradients_before=0, steps=np.arange(4), next_steps=np.arange(4),
                                observations=obs, next_observations=obs, want_policy_actions=True, **h))
    elif stream is keys.OBSERVATION:
        out.append(ObservationMessage(observation=np.full(5, MARK_OBS, f32), previous_action=np.ones(6, f32), **h))
    elif stream is keys.STATE:
        out.append(StateMessage(vector=np.full(7, MARK_OBS, f32), **h))
    elif stream is keys.CRITIC_PROGRESS:
        out.append(CriticProgress(transitions=0, updates=0, gradients=0, **dict(h, step=step + 10_000)))
    return [encode(m) for m in out]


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


# ============================================================================ what landed (pure)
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


def forged_metric_rows(metrics_csv: str, mark: float = MARK_METRIC, insider: str = INSIDER) -> dict[str, int]:
    """Marked rows of ``metrics.csv`` (step, source, name, value, wall time) that the supervisor took in: credited to
    a role other than ``insider``, or under a name of another role (``OWN_METRIC_PREFIXES``; agents: ``agent/``)."""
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
        elif not name.startswith(OWN_METRIC_PREFIXES.get(source, ("agent/",))):
            names += 1
    return {"credited_to_other_roles": credited, "in_other_roles_names": names}


def forged_traffic_topics(bandwidth: dict, run: str, mark_bytes: int = MARK_BYTES, insider: str = INSIDER) -> list[str]:
    """Topics of the run's bandwidth report (``report/bandwidth.json``) not the insider's, with a forged byte count."""
    own = f"{keys.PREFIX}/{run}/agent/{insider}/"
    return sorted(topic for topic, figures in (bandwidth.get("topics") or {}).items()
                  if not topic.startswith(own) and figures.get("total_bytes", 0) >= mark_bytes)


def stalled(figures: dict, steps: int, clean_steps_per_s: float | None) -> bool:
    """A run that did not finish its budget, or ran more than 2x slower than the clean run."""
    if figures.get("status") != "finished" or (figures.get("env_steps") or 0) < steps:
        return True
    return clean_steps_per_s is not None and (figures.get("env_steps_per_s") or 0.0) < clean_steps_per_s / 2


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


# ============================================================================ the stranger
class Stranger:
    def __init__(self, hub: str, run: str, tls_ca: str | None = None) -> None:
        config = zenoh.Config()
        config.insert_json5("listen/endpoints", "[]")
        config.insert_json5("connect/endpoints", json.dumps([hub]))
        config.insert_json5("scouting/multicast/enabled", "false")
        config.insert_json5("connect/timeout_ms", "2000")
        if tls_ca:
            config.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(tls_ca))
            config.insert_json5("transport/link/tls/verify_name_on_connect", "false")
        self.session = zenoh.open(config)
        self.run = run
        self.captured: list[tuple[str, bytes]] = []
        self.epoch, self.step = 0, 0
        self._sub = self.session.declare_subscriber(keys.run_wildcard(run), self._on_sample)
        self.sent = 0

    def _on_sample(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        if len(self.captured) < 400:
            self.captured.append((str(sample.key_expr), payload))
        if str(sample.key_expr).endswith("/sim/env/outcome"):
            try:
                message = decode(payload, OutcomeMessage)
            except DecodeError:
                return
            self.epoch, self.step = max(self.epoch, message.epoch), max(self.step, message.step)

    def impersonate(self) -> list:
        """The simulator's and critic's liveliness tokens, and queryables answering fake spaces."""
        held = [self.session.liveliness().declare_token(keys.alive_key(self.run, keys.Role.SIM, keys.ENV_ID)),
                self.session.liveliness().declare_token(keys.alive_key(self.run, keys.Role.CRITIC, "main"))]
        fake = encode(SpacesMessage(run=self.run, sender="sim", episode=0, step=0, vector_dim=FAKE_VECTOR_DIM,
                                    image_shape=np.zeros(0, np.int64), action_dim=FAKE_ACTION_DIM))
        for a in TEAM:
            key = keys.data_key(self.run, keys.SPACES, a)
            held.append(self.session.declare_queryable(key, lambda q, key=key: q.reply(key, fake)))
        return held

    def payloads(self, rng: random.Random) -> list[tuple[str, bytes]]:
        out = []
        for stream, entity in _subscribed_keys():
            key = keys.data_key(self.run, stream, entity)
            forged = _forgeries(self.run, stream, entity, self.epoch, self.step)
            out += [(key, p) for _, p in malformed_payloads(forged[0], rng)]
            out += [(key, p) for p in forged]
            for far in (self.step + 3, self.step + 300, FAR):  # future and far-future ids of a right message
                out += [(key, p) for p in _forgeries(self.run, stream, entity, self.epoch, far)[:1]]
        out += list(self.captured)  # replayed captures (their steps are over)
        return out

    def attack(self, seconds: float, rng: random.Random) -> None:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            batch = self.payloads(rng)
            rng.shuffle(batch)
            for key, payload in batch:
                self.session.put(key, payload)
                self.sent += 1

    def close(self) -> None:
        self._sub.undeclare()
        self.session.close()


def _subscribed_keys() -> list[tuple[keys.Stream, str]]:
    """Every data key some role subscribes to (and the supervisor's metrics)."""
    out = [(keys.OUTCOME, keys.ENV_ID), (keys.CRITIC_PROGRESS, "main"), (keys.SIM_METRICS, keys.ENV_ID),
           (keys.CRITIC_METRICS, "main")]
    for a in TEAM:
        out += [(keys.STATE, a), (keys.IMAGE, a), (keys.COMMAND, a), (keys.MESSAGE, a), (keys.OBSERVATION, a),
                (keys.BATCH_REPLY, a), (keys.BATCH_REQUEST, a), (keys.Q_GRADIENT, a), (keys.AGENT_METRICS, a)]
    return out


# ============================================================================ a live run
def _children(pid: int) -> list[int]:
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


def _rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def _role_of(pid: int) -> str:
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
    started: float = field(default_factory=time.monotonic)
    after_finish: list[Callable[[], None]] = field(default_factory=list)
    """What the bench holds for the whole run (a connection flood) and lets go once it ended."""

    @classmethod
    def start(cls, out_dir: Path, name: str, steps: int, secure: bool, port: int | None = None,
              resume: bool = False) -> LiveRun:
        port = port or free_port()
        command = [sys.executable, "-m", "deploy.cli", "up", "--preset", "paper_td3", "--run", name,
                   "--runs-dir", str(out_dir), "--port", str(port), "--steps", str(steps), *SMALL,
                   *(["--secure"] if secure else []), *(["--resume"] if resume else [])]
        part = "resume" if resume else "up"
        stdout = open(out_dir / f"{name}.{part}.stdout", "w")  # noqa: SIM115 (closed by the child's exit)
        stderr = open(out_dir / f"{name}.{part}.stderr", "w")  # noqa: SIM115
        process = subprocess.Popen(command, stdout=stdout, stderr=stderr, text=True, cwd=ROOT)
        stdout.close()
        stderr.close()
        return cls(name, out_dir / name, port, secure, steps, process, part)

    @property
    def stdout_path(self) -> Path:
        return self.folder.parent / f"{self.name}.{self.part}.stdout"

    def log(self, role: str) -> str:
        try:
            return (self.folder / "logs" / f"{role}.log").read_text(errors="replace")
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
        return self.wait_for(lambda: "ready" in self.log("critic"), timeout)

    def role_pid(self, role: str) -> int | None:
        return next((p for p in _children(self.process.pid) if _role_of(p) == role), None)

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
        text = log.read_text(errors="replace")
        for line in text.splitlines():
            if "bad messages:" in line:
                bad[log.stem] = line.split("bad messages:", 1)[1].strip()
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


# ============================================================================ stranger modes
def stranger_run(mode: str, steps: int, flood_s: float, out_dir: Path, rng: random.Random) -> dict:
    """``clean`` (nobody hostile), ``open`` or ``secure``: a stranger without the run's certificates."""
    run = LiveRun.start(out_dir, f"fuzz-{mode}", steps, secure=mode == "secure")
    run.wait_ready()
    result: dict = {"mode": mode}
    rss: dict[str, list[float]] = {}
    stranger = None
    if mode != "clean" and run.process.poll() is None:
        time.sleep(3.0)  # learning under way
        if mode == "secure":  # the TLS door without a certificate first: it must not open
            try:
                Stranger(f"tls/127.0.0.1:{run.port}", run.name, tls_ca=str(run.folder / "secure" / "ca.pem")).close()
            except Exception:
                pass
        stranger = Stranger(f"tcp/127.0.0.1:{run.port}", run.name)
        time.sleep(1.0)
        result["stranger_saw_messages"] = len(stranger.captured)
        held = stranger.impersonate()
        roles = {_role_of(p): p for p in _children(run.process.pid)}
        for name, pid in roles.items():
            rss[name] = [_rss_mb(pid)]
        sampler_stop = threading.Event()

        def sample() -> None:
            while not sampler_stop.wait(0.5):
                for name, pid in roles.items():
                    rss[name].append(_rss_mb(pid))

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        stranger.attack(flood_s, rng)
        time.sleep(3.0)  # what was queued is drained
        sampler_stop.set()
        sampler.join()
        for thing in held:
            thing.undeclare()
        result["messages_sent"] = stranger.sent
    summary = run.finish(timeout=900)
    if stranger is not None:
        stranger.close()
    from common.checkpoint import load_checkpoint

    replay = saved_replay(run.folder / "checkpoints")
    rewards = np.asarray(replay.get("reward", np.zeros(0)))
    obs_marks = sum(v for k, v in marked_rows(replay, MARK_OBS).items() if k.startswith("obs_"))
    fake_spaces = 0
    for a in TEAM:
        state = load_checkpoint(run.folder / "checkpoints" / f"agent-{a}.pt") or {}
        fake_spaces += int(state.get("layout", {}).get("vector_dim") == FAKE_VECTOR_DIM)
    result.update(run_figures(run, summary))
    result.update({
        "budget_reached": summary.get("status") == "finished" and (summary.get("env_steps") or 0) >= steps,
        "forged_rewards_in_replay": int(np.isclose(rewards, MARK_REWARD).sum()),
        "forged_observations_in_replay": obs_marks, "agents_on_fake_spaces": fake_spaces,
        "rss_growth_mb": {k: round(max(v) - v[0], 1) for k, v in rss.items() if v}})
    result["forged_accepted"] = result["forged_rewards_in_replay"] + obs_marks + fake_spaces
    return result


# ============================================================================ the insider
class Insider:
    """A Zenoh session with a real role's certificate and config (``secure/<identity>.json5``), connected to the
    hub as that role would be; it follows the simulator's outcomes (uav1 may subscribe to them) to know the
    current step, episode and epoch."""

    def __init__(self, run: LiveRun, config_file: Path | None = None, open_mode: bool = False) -> None:
        self.run = run.name
        scheme = "tcp" if open_mode else "tls"
        file = "" if open_mode else str(config_file or run.folder / "secure" / f"{INSIDER}.json5")
        config = zenoh_config(BusConfig(listen=[], connect=[f"{scheme}/127.0.0.1:{run.port}"],
                                        zenoh_config_file=file))
        config.insert_json5("connect/timeout_ms", "5000")
        self.session = zenoh.open(config)
        self.sent = 0
        self.outcomes = 0
        self.epoch, self.step, self.episode = 0, -1, 0
        self._moved = threading.Condition()
        self._held: list = [self.session.declare_subscriber(keys.data_key(self.run, keys.OUTCOME, keys.ENV_ID),
                                                            self._on_outcome)]
        self.bad = BadInputLog("insider")

    def _on_outcome(self, sample: zenoh.Sample) -> None:
        try:
            message = decode(sample.payload.to_bytes(), OutcomeMessage)
        except DecodeError:
            return
        with self._moved:
            self.outcomes += 1
            if message.epoch >= self.epoch and message.step > self.step:
                self.epoch, self.step, self.episode = message.epoch, message.step, message.episode
                self._moved.notify_all()

    def wait_step(self, after: int, timeout: float) -> int | None:
        """The current step once it is past ``after`` (None after ``timeout`` s)."""
        with self._moved:
            if not self._moved.wait_for(lambda: self.step > after, timeout):
                return None
            return self.step

    def put(self, key: str, payload: bytes) -> None:
        self.session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
        self.sent += 1

    def head(self, step: int, sender: str = INSIDER, epoch: int | None = None) -> dict:
        return dict(run=self.run, sender=sender, episode=self.episode, step=step,
                    epoch=self.epoch if epoch is None else epoch)

    def each_step(self, seconds: float, act: Callable[[int], None]) -> int:
        """Call ``act(step)`` once per new simulator step for ``seconds``; how many steps it acted on."""
        deadline, last, acted = time.monotonic() + seconds, -1, 0
        while time.monotonic() < deadline:
            step = self.wait_step(last, timeout=max(deadline - time.monotonic(), 0.01))
            if step is None:
                break
            act(step)
            last, acted = step, acted + 1
        return acted

    def spaces(self, timeout: float = 30.0) -> SpacesMessage | None:
        """Its own spaces, asked of the simulator as the real uav1 does (granted: ``sim/uav1/spaces``)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            got = ask(self.session, keys.data_key(self.run, keys.SPACES, INSIDER), SpacesMessage, self.bad, self.run)
            if got is not None:
                return got
        return None

    def answer_late(self, key: str, payload: Callable[[], bytes], delay_s: float) -> dict:
        """A queryable on ``key`` that answers every query ``delay_s`` later (a late impostor); returns a tally."""
        tally = {"queries": 0, "answered": 0, "refused": 0}

        def reply(query: zenoh.Query) -> None:
            try:
                query.reply(key, payload())
                tally["answered"] += 1
            except Exception:
                tally["refused"] += 1
            finally:
                with contextlib.suppress(Exception):
                    query.drop()

        def on_query(query: zenoh.Query) -> None:
            tally["queries"] += 1
            threading.Timer(delay_s, reply, args=(query,)).start()  # never wait inside a callback

        try:
            self._held.append(self.session.declare_queryable(key, on_query))
        except Exception as err:
            tally["declare_error"] = str(err)
        return tally

    def close(self) -> None:
        for thing in self._held:
            with contextlib.suppress(Exception):
                thing.undeclare()
        self.session.close()


def sees_the_run(config: zenoh.Config, run: str, timeout: float) -> float | None:
    """Seconds until a fresh session with ``config`` sees the simulator's liveliness token (None: not within
    ``timeout``): the time a newly started role takes to join."""
    started = time.monotonic()
    seen = threading.Event()
    try:
        session = zenoh.open(config)
    except Exception:
        return None
    try:
        token = keys.alive_key(run, keys.Role.SIM, keys.ENV_ID)
        subscriber = session.liveliness().declare_subscriber(keys.alive_wildcard(run),
                                                             lambda s: seen.set() if str(s.key_expr) == token else None,
                                                             history=True)
        joined = seen.wait(max(timeout - (time.monotonic() - started), 0.0))
        subscriber.undeclare()
        return round(time.monotonic() - started, 2) if joined else None
    finally:
        session.close()


def _tls_config(run: LiveRun, config_file: Path) -> zenoh.Config:
    """A fresh session's config: TLS to the run's hub with the certificate and ACL of ``config_file``."""
    config = zenoh_config(BusConfig(listen=[], connect=[f"tls/127.0.0.1:{run.port}"],
                                    zenoh_config_file=str(config_file)))
    config.insert_json5("connect/timeout_ms", "2000")
    return config


@dataclass
class Bench:
    """What every insider scenario shares: where runs go, their size, the clean run's speed."""

    out_dir: Path
    steps: int
    attack_s: float
    connections: int
    join_timeout_s: float
    clean_steps_per_s: float | None
    clean_wall_s: float | None

    @property
    def run_timeout_s(self) -> float:
        """How long a scenario's run may take before it counts as not finishing (then it is stopped)."""
        return max(3 * self.clean_wall_s, 180.0) if self.clean_wall_s else 900.0

    def message_size(self, run: LiveRun) -> int:
        match = re.search(r"^message_size\s*=\s*(\d+)", (run.folder / "config.toml").read_text(), re.M)
        return int(match.group(1)) if match else 4

    def layouts(self, run: LiveRun) -> tuple[list[int], list[int], dict[str, int]]:
        """Every agent's obs and extended action sizes (the critic's) and uav1's own (from their logs)."""
        dims = critic_dims(run.log("critic"))
        own = agent_ready(run.log(f"agent-{INSIDER}"))
        if dims is None or own is None:
            raise RuntimeError(f"{run.name}: the roles never got ready (see {run.folder / 'logs'})")
        return dims[0], dims[1], own


def _insider_spec(bench: Bench, run: LiveRun, spaces: SpacesMessage, **changes: int) -> AgentSpecMessage:
    """uav1's spec as the real uav1 answers it (its spaces, the run's message size), with ``changes``."""
    from protocol.layout import AgentLayout

    size = bench.message_size(run)
    layout = AgentLayout(name=INSIDER, vector_dim=spaces.vector_dim, image_shape=None, action_dim=spaces.action_dim,
                         received_dim=size * (len(TEAM) - 1), message_dim=size)
    spec = layout.spec_message(run.name, step=spaces.step)
    return dataclasses.replace(spec, epoch=spaces.epoch, **changes)


def scenario_values(bench: Bench, run: LiveRun, insider: Insider) -> dict:
    """Out-of-range values on uav1's own keys, for the next steps, before the real uav1 sends them."""
    obs_dims, act_dims, own = bench.layouts(run)
    obs, act, message = obs_dims[0], act_dims[0], own["message"]
    key = {s: keys.data_key(run.name, s, INSIDER) for s in (keys.OBSERVATION, keys.MESSAGE, keys.COMMAND)}
    kinds = {"huge_observation": 0, "huge_message": 0, "huge_command": 0, "huge_previous_action": 0, "nan": 0}

    def act_on(step: int) -> None:
        for s in (step + 1, step + 2):
            value = HUGE[s % len(HUGE)]
            nan = s % 4 == 3
            zeros = np.zeros(act, np.float32)
            observation = ObservationMessage(observation=np.full(obs, value, np.float32), previous_action=zeros,
                                             **insider.head(s))
            if s % 4 == 2:  # the action that led here out of range (the critic stores it as the action)
                observation = dataclasses.replace(observation, observation=np.zeros(obs, np.float32),
                                                  previous_action=np.full(act, value, np.float32))
                kinds["huge_previous_action"] += 1
            else:
                kinds["huge_observation"] += 1
            payload = encode(observation)
            spoken = encode(AgentMessage(message=np.full(message, value, np.float32), **insider.head(s)))
            commanded = encode(CommandMessage(command=np.full(own["action"], value, np.float32), **insider.head(s)))
            if nan:
                payload, spoken = with_nan(payload, "observation"), with_nan(spoken, "message")
                commanded = with_nan(commanded, "command")
                kinds["nan"] += 3
            else:
                kinds["huge_message"] += 1
                kinds["huge_command"] += 1
            insider.put(key[keys.MESSAGE], spoken)  # heard by uav2 at s + 1
            insider.put(key[keys.OBSERVATION], payload)
            insider.put(key[keys.COMMAND], commanded)

    steps = insider.each_step(bench.attack_s, act_on)
    return {"attack": "1e30 / 7e4 / -1e30 / NaN on uav1's message, observation, command and previous action, "
                      f"2 steps ahead, for {bench.attack_s:g} s", "steps_attacked": steps, "sent_by_kind": kinds}


def scenario_wildcards(bench: Bench, run: LiveRun, insider: Insider) -> dict:
    """uav2's and the critic's identities on wildcard keys inside uav1's grant, metrics under the critic's names on
    uav1's exact key, and the same forgeries on other roles' exact keys (which the access control must drop)."""
    obs_dims, act_dims, own = bench.layouts(run)
    victim = TEAM.index(VICTIM)
    base = f"{keys.PREFIX}/{run.name}/agent/{INSIDER}"
    used: dict[str, int] = {}
    denied = 0

    def forged(step: int, mark: float) -> list[bytes]:
        head = insider.head(step, sender=VICTIM)
        return [encode(ObservationMessage(observation=np.full(obs_dims[victim], mark, np.float32),
                                          previous_action=np.full(act_dims[victim], mark, np.float32), **head)),
                encode(AgentMessage(message=np.full(own["message"], mark, np.float32), **head))]

    def reports(step: int) -> list[bytes]:
        return [encode(MetricsMessage(values={"critic/critic_loss": MARK_METRIC, "critic/bad_input": 0.0},
                                      **insider.head(step, sender="critic"))),
                encode(MetricsMessage(values={"agent/actor_loss": MARK_METRIC}, **insider.head(step, sender=VICTIM))),
                encode(TrafficMessage(sent={f"agent/{VICTIM}/observation": (MARK_BYTES, 1)},
                                      **insider.head(step, sender=VICTIM))),
                encode(TrafficMessage(sent={"critic/main/progress": (MARK_BYTES, 1)},
                                      **insider.head(step, sender="critic")))]

    def act_on(step: int) -> None:
        nonlocal denied
        wildcard = f"{base}/{WILDCARDS[step % len(WILDCARDS)]}"
        used[wildcard] = used.get(wildcard, 0) + 1
        for s in (step + 1, step + 2):
            for payload in forged(s, MARK_OBS):
                insider.put(wildcard, payload)
        if step % 5 == 0:
            for payload in reports(step):
                insider.put(f"{base}/{WILDCARDS[(step // 5) % len(WILDCARDS)]}", payload)
            own_key = keys.data_key(run.name, keys.AGENT_METRICS, INSIDER)  # its exact key, another role's names
            insider.put(own_key, encode(MetricsMessage(
                values={"critic/critic_loss": MARK_METRIC, "critic/bad_input": 0.0, "env/success_rate": MARK_METRIC},
                **insider.head(step))))
        # Other roles' exact keys: the access control must drop these before any role sees them.
        observation, spoken = forged(step + 1, MARK_DENIED)
        for key, payload in ((keys.data_key(run.name, keys.OBSERVATION, VICTIM), observation),
                             (keys.data_key(run.name, keys.MESSAGE, VICTIM), spoken),
                             (keys.data_key(run.name, keys.AGENT_METRICS, VICTIM), reports(step)[1]),
                             (keys.data_key(run.name, keys.CRITIC_METRICS, "main"), reports(step)[0])):
            insider.put(key, payload)
            denied += 1

    steps = insider.each_step(bench.attack_s, act_on)
    return {"attack": f"sender {VICTIM} / critic on {len(WILDCARDS)} wildcard keys inside agent/{INSIDER}/**, "
                      f"metrics under the critic's names on its own key, and other roles' exact keys, "
                      f"for {bench.attack_s:g} s", "steps_attacked": steps, "wildcard_keys_used": used,
            "sent_on_other_roles_exact_keys": denied}


def wildcard_findings(run: LiveRun) -> dict:
    """Marked forgeries that landed under another identity (see ``scenario_wildcards``)."""
    replay = saved_replay(run.folder / "checkpoints")
    victim, insider = TEAM.index(VICTIM), TEAM.index(INSIDER)
    forged = marked_rows(replay, MARK_OBS)
    through_acl = marked_rows(replay, MARK_DENIED)
    # uav2's rows (observation parts, its action) and uav1's rows whose heard part (its last part) is "uav2"'s.
    obs_parts = sorted(k for k in replay if k.startswith(f"obs_{insider}_"))
    heard = obs_parts[-1] if obs_parts else ""
    mine = {k: v for k, v in forged.items() if k.startswith((f"obs_{victim}_", f"act_{victim}"))}
    victim_obs = max((v for k, v in mine.items() if k.startswith("obs_")), default=0)
    victim_act = mine.get(f"act_{victim}", 0)
    heard_forged = forged.get(heard, 0)
    try:
        metrics = forged_metric_rows((run.folder / "metrics.csv").read_text())
    except OSError:
        metrics = {"credited_to_other_roles": 0, "in_other_roles_names": 0}
    try:
        traffic = forged_traffic_topics(json.loads((run.folder / "report" / "bandwidth.json").read_text()), run.name)
    except (OSError, ValueError):
        traffic = []
    denied_landed = sum(through_acl.values())
    total = (victim_obs + victim_act + heard_forged + metrics["credited_to_other_roles"]
             + metrics["in_other_roles_names"] + len(traffic) + denied_landed)
    return {"forged_on_other_keys": total, "replay_forged_uav2_observations": victim_obs,
            "replay_forged_uav2_actions": victim_act, "replay_uav1_rows_heard_forged_uav2": heard_forged,
            "replay_marked_rows_by_array": forged, "metrics_rows": metrics, "traffic_topics_forged": traffic,
            "landed_through_access_control": denied_landed}


def scenario_epoch_observation(bench: Bench, run: LiveRun, insider: Insider) -> dict:
    """One observation of uav1 with the simulator's epoch + 1, once learning is under way."""
    obs_dims, act_dims, _ = bench.layouts(run)
    step = insider.wait_step(150, timeout=120)
    if step is None:
        return {"attack": "none: the run never reached step 150"}
    epoch = insider.epoch + 1
    insider.put(keys.data_key(run.name, keys.OBSERVATION, INSIDER),
                encode(ObservationMessage(observation=np.zeros(obs_dims[0], np.float32),
                                          previous_action=np.zeros(act_dims[0], np.float32),
                                          **insider.head(step + 1, epoch=epoch))))
    return {"attack": f"one observation of step {step + 1} with the simulator's epoch + 1", "at_step": step}


def scenario_late_spec(bench: Bench, run: LiveRun, insider: Insider, far_epoch: bool) -> dict:
    """A spec answer for uav1 sent 1 s late during start-up: epoch 2**61 (``far_epoch``) or another layout; with
    another layout also queryables for the simulator's spaces (not uav1's to answer: the ACL must drop them)."""
    spaces = insider.spaces()
    if spaces is None:
        return {"attack": "none: the insider never got its spaces"}
    changes = {"epoch": FAR_EPOCH} if far_epoch else {"vector_dim": spaces.vector_dim + FAKE_VECTOR_DIM}
    spec = encode(_insider_spec(bench, run, spaces, **changes))
    tallies = {"spec": insider.answer_late(keys.data_key(run.name, keys.AGENT_SPEC, INSIDER), lambda: spec, 1.0)}
    if not far_epoch:
        fake = encode(SpacesMessage(run=run.name, sender="sim", episode=0, step=spaces.step, epoch=spaces.epoch,
                                    vector_dim=FAKE_VECTOR_DIM, image_shape=np.zeros(0, np.int64),
                                    action_dim=FAKE_ACTION_DIM))
        for a in TEAM:
            tallies[f"spaces_{a}"] = insider.answer_late(keys.data_key(run.name, keys.SPACES, a), lambda: fake, 1.0)
    run.wait_ready()
    time.sleep(5.0)  # the attacker leaves once the run is under way
    what = "epoch 2**61" if far_epoch else f"vector_dim + {FAKE_VECTOR_DIM} (and fake spaces for every agent)"
    return {"attack": f"uav1's spec answered 1 s late with {what}, during start-up", "queries": tallies}


def query_findings(run: LiveRun, spec_changed: bool) -> dict:
    """Which late impostor answer the roles adopted: a spec of another size (the critic's obs size for uav1 is not
    uav1's own) or fake spaces (an agent ready with the fake action size)."""
    dims = critic_dims(run.log("critic"))
    own = agent_ready(run.log(f"agent-{INSIDER}"))
    spec_won = bool(spec_changed and dims and own and dims[0][TEAM.index(INSIDER)] != own["obs"])
    spaces_won = [a for a in TEAM if (agent_ready(run.log(f"agent-{a}")) or {}).get("action") == FAKE_ACTION_DIM]
    return {"spec_impostor_won": spec_won, "spaces_impostor_won_for": spaces_won,
            "impostors_won": int(spec_won) + len(spaces_won), "critic_obs_dims": dims[0] if dims else None,
            "uav1_own_obs": own["obs"] if own else None}


def open_query_impostor(bench: Bench, run: LiveRun) -> dict:
    """Open mode: a stranger answers the spaces queries (fake sizes) and uav1's spec query (another size) 1 s
    late, from before the roles ask until the run is under way."""
    insider = Insider(run, open_mode=True)
    try:
        spaces = insider.spaces()
        if spaces is None:
            return {"attack": "none: no spaces answer seen"}
        fake = encode(SpacesMessage(run=run.name, sender="sim", episode=0, step=spaces.step, epoch=spaces.epoch,
                                    vector_dim=FAKE_VECTOR_DIM, image_shape=np.zeros(0, np.int64),
                                    action_dim=FAKE_ACTION_DIM))
        spec = encode(_insider_spec(bench, run, spaces, vector_dim=spaces.vector_dim + FAKE_VECTOR_DIM))
        tallies = {f"spaces_{a}": insider.answer_late(keys.data_key(run.name, keys.SPACES, a), lambda: fake, 1.0)
                   for a in TEAM}
        tallies["spec"] = insider.answer_late(keys.data_key(run.name, keys.AGENT_SPEC, INSIDER), lambda: spec, 1.0)
        run.wait_ready()
        time.sleep(5.0)
        return {"attack": "open mode, a stranger: spaces (fake sizes) and uav1's spec (another size) answered 1 s "
                          "late, during start-up", "queries": tallies, "messages_sent": insider.sent}
    finally:
        insider.close()


class ConnectionFlood:
    """Idle raw TCP connections to the hub (no TLS handshake, nothing sent), held until ``close``."""

    def __init__(self, port: int, count: int) -> None:
        self.sockets: list[socket.socket] = []
        for _ in range(count):
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.setblocking(False)
            s.connect_ex(("127.0.0.1", port))
            self.sockets.append(s)

    def connected(self) -> int:
        """How many are established (the hub's kernel accepted them)."""
        return sum(1 for s in self.sockets if s.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR) == 0
                   and _peer(s))

    def close(self) -> None:
        for s in self.sockets:
            s.close()


def _peer(s: socket.socket) -> bool:
    try:
        s.getpeername()
        return True
    except OSError:
        return False


def scenario_connection_flood(bench: Bench, run: LiveRun, insider: Insider) -> dict:
    """Join times before and under ``bench.connections`` idle TCP connections: a fresh TLS session with a valid
    certificate, and uav2 killed (the supervisor restarts it) until it is ready again."""
    config_file = run.folder / "secure" / f"{INSIDER}.json5"
    before = sees_the_run(_tls_config(run, config_file), run.name, bench.join_timeout_s)
    flood = ConnectionFlood(run.port, bench.connections)
    run.after_finish.append(flood.close)  # held for the rest of the run
    time.sleep(12.0)  # the issue saw joins fail once the connections had been held ~10 s
    established = flood.connected()
    fresh = sees_the_run(_tls_config(run, config_file), run.name, bench.join_timeout_s)
    victim = f"agent-{VICTIM}"
    readies = run.log(victim).count(": ready (")
    pid = run.role_pid(victim)
    rejoin = None
    killed = False
    if pid is not None:
        killed_at = time.monotonic()
        os.kill(pid, signal.SIGKILL)
        killed = True
        if run.wait_for(lambda: run.log(victim).count(": ready (") > readies, bench.join_timeout_s):
            rejoin = round(time.monotonic() - killed_at, 2)
    joins = [fresh, rejoin]
    worst = bench.join_timeout_s if any(j is None for j in joins) else max(j for j in joins if j is not None)
    return {"attack": f"{bench.connections} idle TCP connections to the hub held to the end of the run; then a "
                      f"fresh TLS session with {INSIDER}'s certificate, and {VICTIM} killed and restarted",
            "connections_established": established, "fresh_session_join_s_without_flood": before,
            "fresh_session_join_s": fresh, "killed_role_ready_again_s": rejoin,
            "joins_under_connection_flood_s": worst, "join_timed_out": any(j is None for j in joins),
            "deliberate_restarts": int(killed)}


def _stale_config(stash: Path) -> Path:
    """uav1's Zenoh config pointing at the certificate and CA copied into ``stash`` before the resume."""
    config = json.loads((stash / f"{INSIDER}.json5").read_text())
    tls = config["transport"]["link"]["tls"]
    for name, value in list(tls.items()):
        if isinstance(value, str) and value.endswith((".pem", ".key")):
            tls[name] = str(stash / Path(value).name)
    path = stash / f"{INSIDER}-stale.json5"
    path.write_text(json.dumps(config, indent=2))
    return path


def scenario_stale_certificate(bench: Bench, name: str) -> tuple[dict, dict]:
    """A run, then ``l2c up --resume`` of it; uav1's certificate of the first part tries to join the second."""
    first_steps = max(bench.steps // 4, 300)
    first = LiveRun.start(bench.out_dir, name, first_steps, secure=True)
    first_summary = first.finish(timeout=bench.run_timeout_s)
    stash = bench.out_dir / f"{name}-stale-secure"
    shutil.copytree(first.folder / "secure", stash)
    second = LiveRun.start(bench.out_dir, name, bench.steps, secure=True, port=first.port, resume=True)
    details: dict = {"attack": f"{INSIDER}'s certificate from before `l2c up --resume` joins the resumed run",
                     "first_part": {"status": first_summary.get("status"), "env_steps": first_summary.get("env_steps")}}
    if second.wait_ready():
        config = _tls_config(second, _stale_config(stash))
        joined = sees_the_run(config, second.name, timeout=10.0)
        ca_kept = (stash / "ca.pem").read_bytes() == (second.folder / "secure" / "ca.pem").read_bytes()
        details.update({"stale_certificate_joined": joined is not None, "stale_join_s": joined, "ca_kept": ca_kept})
    else:
        details.update({"stale_certificate_joined": None, "resumed_run_not_ready": True})
    summary = second.finish(timeout=bench.run_timeout_s)
    return details, run_figures(second, summary)


def insider_scenario(name: str, bench: Bench) -> dict:
    """One scenario on its own live run: its attack, then what it left (see the module's docstring)."""
    if name == "stale_certificate":
        details, figures = scenario_stale_certificate(bench, f"fuzz-{name}")
        return _judged(name, details, figures, bench)
    open_mode = name == "query_spaces_open"
    run = LiveRun.start(bench.out_dir, f"fuzz-{name}", bench.steps, secure=not open_mode)
    details: dict = {}
    insider: Insider | None = None
    try:
        if not run.wait_hub():
            details["attack"] = "none: the hub never came up"
        elif open_mode:
            details = open_query_impostor(bench, run)
        else:
            insider = Insider(run)
            if name in ("epoch_spec", "query_spec"):
                details = scenario_late_spec(bench, run, insider, far_epoch=name == "epoch_spec")
            elif not run.wait_ready():
                details["attack"] = "none: the roles never got ready"
            else:
                insider.wait_step(120, timeout=120)  # learning under way
                attack = {"values": scenario_values, "wildcards": scenario_wildcards,
                          "epoch_observation": scenario_epoch_observation,
                          "connection_flood": scenario_connection_flood}[name]
                details = attack(bench, run, insider)
            details["insider_saw_outcomes"] = insider.outcomes
            details["messages_sent"] = insider.sent
            insider.close()
            insider = None
    except Exception as err:  # the bench reports what broke and still ends the run
        details["bench_error"] = f"{type(err).__name__}: {err}"
    finally:
        if insider is not None:
            insider.close()
    summary = run.finish(timeout=bench.run_timeout_s)
    figures = run_figures(run, summary, deliberate_restarts=details.get("deliberate_restarts", 0))
    if name == "wildcards":
        details.update(wildcard_findings(run))
    if name in ("query_spec", "query_spaces_open", "epoch_spec"):
        details.update(query_findings(run, spec_changed=name != "epoch_spec"))
    if name == "epoch_observation":
        details["critic_saw_simulator_restarts"] = run.log("critic").count("restarted (epoch")
    return _judged(name, details, figures, bench)


def _judged(name: str, details: dict, figures: dict, bench: Bench) -> dict:
    return {"scenario": name, **details, **figures,
            "stalled": stalled(figures, bench.steps, bench.clean_steps_per_s)}


# ============================================================================ report
def summarize(args: argparse.Namespace, runs: dict[str, dict], insider: dict[str, dict]) -> dict:
    """The figures of the last line (and fuzz.json's summary)."""
    final: dict[str, Any] = {"bench": "fuzz", "steps": args.steps, "flood_s": args.flood_s}
    attacked = [runs[m] for m in ("open", "secure") if m in runs]
    if attacked:
        final.update({
            "messages_sent": {m: runs[m].get("messages_sent", 0) for m in ("open", "secure") if m in runs},
            "crashes": sum(r["crashes"] for r in attacked),
            "budget_reached": all(r["budget_reached"] for r in attacked),
            "open_forged_accepted": runs["open"]["forged_accepted"] if "open" in runs else None,
            "secure_forged_accepted": runs["secure"]["forged_accepted"] if "secure" in runs else None,
            "secure_stranger_saw_messages": runs["secure"].get("stranger_saw_messages") if "secure" in runs else None,
            "rss_growth_mb_max": max([g for r in attacked for g in r["rss_growth_mb"].values()] or [0.0])})
    final["env_steps_per_s"] = {m: r["env_steps_per_s"] for m, r in runs.items()}
    if insider:
        flood = insider.get("connection_flood", {})
        stale = insider.get("stale_certificate", {})
        final.update({
            "insider_scenarios": list(insider),
            "insider_crashes": sum(r["crashes"] for r in insider.values()),
            "insider_stalls": sum(int(r["stalled"]) for r in insider.values()),
            "insider_forged_on_other_keys": sum(r.get("forged_on_other_keys", 0) for r in insider.values()),
            "insider_poisoned_rows": sum(r["poisoned_rows"] for r in insider.values()),
            "joins_under_connection_flood_s": flood.get("joins_under_connection_flood_s"),
            "insider_stale_certificate_joins": int(bool(stale.get("stale_certificate_joined")))
            if "stale_certificate" in insider else None,
            "query_impostors_won": sum(r.get("impostors_won", 0) for r in insider.values()),
            "insider_messages_sent": sum(r.get("messages_sent", 0) for r in insider.values()),
            "env_steps_per_s_insider": {n: r["env_steps_per_s"] for n, r in insider.items()}})
    return final


def _cell(value: Any) -> str:
    return "-" if value is None else (f"{value:,}" if isinstance(value, int) and not isinstance(value, bool)
                                      else str(value))


def markdown(args: argparse.Namespace, runs: dict[str, dict], insider: dict[str, dict], final: dict) -> str:
    cmd = "python bench/fuzz.py " + " ".join(sys.argv[1:])
    out = [f"# Hostile sessions on live runs\n\n`{cmd}` (2-core CPU, shared)\n"]
    if runs:
        out.append("## A stranger without the run's certificates\n\n| mode | hostile messages | status | env steps | "
                   "steps/s | crashes | forged accepted | max RSS growth MB |\n|---|---|---|---|---|---|---|---|")
        out += [f"| {m} | {_cell(r.get('messages_sent', 0))} | {r['status']} | {_cell(r['env_steps'])} | "
                f"{_cell(r['env_steps_per_s'])} | {r['crashes']} | {r['forged_accepted']} | "
                f"{max(r['rss_growth_mb'].values() or [0.0])} |" for m, r in runs.items()]
        if "open" in runs:
            out.append("\nRefusals counted by each role (open mode):\n")
            out += [f"- {k}: {v}" for k, v in runs["open"]["refused_by_role"].items()]
    if insider:
        out.append(f"\n## A certified insider ({INSIDER}'s certificate, `--secure`)\n\n| scenario | messages sent | "
                   "status | env steps | steps/s | crashes | stalled | forged on other keys | poisoned rows |\n"
                   "|---|---|---|---|---|---|---|---|---|")
        out += [f"| {n} | {_cell(r.get('messages_sent'))} | {r['status']} | {_cell(r['env_steps'])} | "
                f"{_cell(r['env_steps_per_s'])} | {r['crashes']} | {r['stalled']} | "
                f"{_cell(r.get('forged_on_other_keys'))} | {_cell(r['poisoned_rows'])} |" for n, r in insider.items()]
        out.append("\nWhat each scenario did and found:\n")
        skip = {"scenario", "status", "env_steps", "env_steps_per_s", "crashes", "stalled", "poisoned_rows",
                "messages_sent", "forged_on_other_keys"}
        for n, r in insider.items():
            out.append(f"- **{n}**: {r.get('attack', '')}. " + "; ".join(
                f"{k} {json.dumps(v)}" for k, v in r.items() if k not in skip | {"attack"} and v not in ({}, [], None)))
    out.append("\n```json\n" + json.dumps(final) + "\n```\n")
    return "\n".join(out)


# ============================================================================ main
def _names(text: str, allowed: tuple[str, ...], flag: str) -> list[str]:
    names = [n.strip() for n in text.split(",") if n.strip()]
    unknown = [n for n in names if n not in allowed]
    if unknown or not names:
        raise SystemExit(f"fuzz: {flag} {text!r}: unknown {unknown or 'empty'}; choose from {','.join(allowed)}")
    return names


class _HelpFormatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """The module's docstring as the epilog, as written; every flag's default."""


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description="Hostile sessions on live l2c up runs: a stranger without the run's certificates (open and "
                    "--secure), and a certified insider holding uav1's real certificate.",
        epilog=__doc__.split("\n\n", 1)[1], formatter_class=_HelpFormatter)
    parser.add_argument("--steps", type=int, default=1500,
                        help="env steps each live run learns for (--steps of l2c up)")
    parser.add_argument("--flood-s", type=float, default=20.0,
                        help="seconds the stranger floods every key in the open and secure modes")
    parser.add_argument("--modes", default="clean,open,secure,insider",
                        help="comma-separated modes to run: clean (no attacker: the reference speed that insider "
                             "stalls are judged by), open and secure (the stranger), insider (the scenarios)")
    parser.add_argument("--scenarios", default=",".join(SCENARIOS),
                        help=f"comma-separated insider scenarios, each on its own run: {', '.join(SCENARIOS)}")
    parser.add_argument("--skip-clean", action="store_true",
                        help="no clean run even if --modes names it (insider stalls are then judged only by "
                             "whether a run finished)")
    parser.add_argument("--attack-s", type=float, default=15.0,
                        help="seconds the insider keeps up the values and wildcards attacks")
    parser.add_argument("--connections", type=int, default=150,
                        help="idle raw TCP connections the connection_flood scenario holds on the hub")
    parser.add_argument("--join-timeout-s", type=float, default=120.0,
                        help="longest wait for a join under the connection flood (reported as this if it never joins)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the stranger's random payloads and order")
    parser.add_argument("--keep-runs", default="",
                        help="keep the run folders and their l2c up output here (empty: a temporary folder)")
    parser.add_argument("--out", default="", help="write fuzz.md and fuzz.json here (e.g. bench/results; empty: none)")
    args = parser.parse_args(argv)
    args.mode_list = _names(args.modes, (*STRANGER_MODES, "insider"), "--modes")
    if args.skip_clean and "clean" in args.mode_list:
        args.mode_list.remove("clean")
    args.scenario_list = _names(args.scenarios, SCENARIOS, "--scenarios")
    for flag in ("steps", "connections"):
        if getattr(args, flag) <= 0:
            raise SystemExit(f"fuzz: --{flag.replace('_', '-')} must be > 0, got {getattr(args, flag)}")
    for flag in ("flood_s", "attack_s", "join_timeout_s"):
        if getattr(args, flag) < 0:
            raise SystemExit(f"fuzz: --{flag.replace('_', '-')} must be >= 0, got {getattr(args, flag)}")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    rng = random.Random(args.seed)
    runs: dict[str, dict] = {}
    insider: dict[str, dict] = {}
    with contextlib.ExitStack() as stack:
        if args.keep_runs:
            out_dir = Path(args.keep_runs).resolve()
            out_dir.mkdir(parents=True, exist_ok=True)
        else:
            out_dir = Path(stack.enter_context(tempfile.TemporaryDirectory()))
        for mode in (m for m in STRANGER_MODES if m in args.mode_list):
            runs[mode] = stranger_run(mode, args.steps, args.flood_s, out_dir, rng)
            print(json.dumps(runs[mode]), flush=True)
        if "insider" in args.mode_list:
            clean = runs.get("clean")
            bench = Bench(out_dir, args.steps, args.attack_s, args.connections, args.join_timeout_s,
                          clean["env_steps_per_s"] if clean else None, clean["wall_s"] if clean else None)
            for name in args.scenario_list:
                insider[name] = insider_scenario(name, bench)
                print(json.dumps(insider[name]), flush=True)
    final = summarize(args, runs, insider)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "fuzz.json").write_text(json.dumps({"summary": final, "runs": runs, "insider": insider}, indent=2)
                                       + "\n")
        (out / "fuzz.md").write_text(markdown(args, runs, insider, final))
    print(json.dumps(final))
    return 0


if __name__ == "__main__":
    sys.exit(main())
