"""A stranger's Zenoh session attacks a live learning ``l2c up`` run: open mode, then ``--secure``.

For each mode it starts ``l2c up`` (small ground-truth task, lockstep, learning on), waits until the
roles are up, then joins the bus as a stranger (open mode: plain peer on the hub; secure mode: the
same, plus a TLS attempt without the run's certificate) and publishes on every key any role subscribes
to: malformed payloads of every kind, schema-valid forgeries of every message type (outcomes,
states, images, commands, peer messages, observations, batch requests and replies, Q-gradients,
progress, metrics) with hostile values the trust rules can detect (far-future step ids, an older
epoch, a sender field that is not the key's owner, wrong shapes, gradients of norm 1e6, actions
outside [-1, 1]), replayed captures of the run's own messages, future step ids, a forged liveliness
token with a queryable answering fake spaces, then a flood of all of it for ``--flood-s`` seconds.

Forged items are marked (reward 12345, observation values 0.777): afterwards the critic's replay is
searched for them, the agents' checkpoints for fake spaces, and each role's RSS was sampled during the
flood. A clean run (no stranger) gives the reference speed.

    .venv/bin/python bench/fuzz.py --steps 1500 --flood-s 20

Last line, JSON: crashes, budget_reached, open_forged_accepted, secure_forged_accepted, rss_growth_mb_max.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MUJOCO_GL", "egl")

import msgpack  # noqa: E402
import numpy as np  # noqa: E402
import zenoh  # noqa: E402

from common.checkpoint import load_checkpoint  # noqa: E402
from critic.replay_journal import read_replay_folder  # noqa: E402
from protocol import keys  # noqa: E402
from protocol.codec import decode, encode  # noqa: E402
from protocol.errors import DecodeError  # noqa: E402
from protocol.ports import free_port  # noqa: E402
from protocol.schemas import (  # noqa: E402
    AgentMessage,
    BatchReply,
    BatchRequest,
    CommandMessage,
    CriticProgress,
    ImageMessage,
    MetricsMessage,
    ObservationMessage,
    OutcomeMessage,
    QGradient,
    SpacesMessage,
    StateMessage,
)

TEAM = ["uav1", "uav2"]
MARK_REWARD = 12345.0
MARK_OBS = 0.777
FAR = 2**40
SMALL = ["--sim-observation", "ground_truth", "--train-learning-starts", "100", "--train-critic-batch-size", "32",
         "--train-critic-replay-capacity", "20000", "--train-agent-hidden", "32", "--train-critic-hidden", "32",
         "--checkpoint-every", "500", "--status-every-s", "5", "--eval-every", "0"]


# ----------------------------------------------------------------------------- payloads
def _subscribed_keys(run: str) -> list[tuple[keys.Stream, str]]:
    """Every data key some role subscribes to (and the supervisor's metrics)."""
    out = [(keys.OUTCOME, keys.ENV_ID), (keys.CRITIC_PROGRESS, "main"), (keys.SIM_METRICS, keys.ENV_ID),
           (keys.CRITIC_METRICS, "main")]
    for a in TEAM:
        out += [(keys.STATE, a), (keys.IMAGE, a), (keys.COMMAND, a), (keys.MESSAGE, a), (keys.OBSERVATION, a),
                (keys.BATCH_REPLY, a), (keys.BATCH_REQUEST, a), (keys.Q_GRADIENT, a), (keys.AGENT_METRICS, a)]
    return out


def _malformed(rng: random.Random) -> list[bytes]:
    good = encode(StateMessage(run="x", sender="sim", episode=0, step=0, vector=np.zeros(3, np.float32)))
    return [rng.randbytes(rng.randint(0, 200)), b"\x93junk", good[:-3], good + b"\x00",
            msgpack.packb({"v": 99, "t": "state"}), msgpack.packb({"v": 3, "t": "nope"}), msgpack.packb([1, 2, 3]),
            msgpack.packb({"v": 3, "t": "state", "run": "x", "sender": "sim", "episode": 0, "step": -1})]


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


# ----------------------------------------------------------------------------- the stranger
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
        fake = encode(SpacesMessage(run=self.run, sender="sim", episode=0, step=0, vector_dim=7,
                                    image_shape=np.zeros(0, np.int64), action_dim=3))
        for a in TEAM:
            key = keys.data_key(self.run, keys.SPACES, a)
            held.append(self.session.declare_queryable(key, lambda q, key=key: q.reply(key, fake)))
        return held

    def payloads(self, rng: random.Random) -> list[tuple[str, bytes]]:
        out = []
        for stream, entity in _subscribed_keys(self.run):
            key = keys.data_key(self.run, stream, entity)
            out += [(key, p) for p in _malformed(rng)]
            out += [(key, p) for p in _forgeries(self.run, stream, entity, self.epoch, self.step)]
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


# ----------------------------------------------------------------------------- the run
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
    folder = checkpoints / "critic.replay"
    return read_replay_folder(folder)[0] if folder.is_dir() else {}


def one_run(mode: str, steps: int, flood_s: float, out_dir: Path, rng: random.Random) -> dict:
    run = f"fuzz-{mode}"
    port = free_port()
    command = [sys.executable, "-m", "deploy.cli", "up", "--preset", "paper_td3",
               "--run", run, "--runs-dir", str(out_dir), "--port",
               str(port), "--steps", str(steps), *SMALL] + (["--secure"] if mode == "secure" else [])
    started = time.monotonic()
    up = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    folder = out_dir / run
    while not (folder / "logs" / "critic.log").exists() or "ready" not in (folder / "logs" / "critic.log").read_text():
        if up.poll() is not None or time.monotonic() - started > 300:
            break
        time.sleep(0.5)
    attack = mode != "clean"
    result: dict = {"mode": mode}
    rss: dict[str, list[float]] = {}
    stranger = None
    if attack and up.poll() is None:
        time.sleep(3.0)  # learning under way
        if mode == "secure":  # the TLS door without a certificate first: it must not open
            try:
                Stranger(f"tls/127.0.0.1:{port}", run, tls_ca=str(folder / "secure" / "ca.pem")).close()
            except Exception:
                pass
        stranger = Stranger(f"tcp/127.0.0.1:{port}", run)
        time.sleep(1.0)
        result["stranger_saw_messages"] = len(stranger.captured)
        held = stranger.impersonate()
        roles = {_role_of(p): p for p in _children(up.pid)}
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
    try:
        stdout, stderr = up.communicate(timeout=900)
    except subprocess.TimeoutExpired:
        up.kill()
        stdout, stderr = up.communicate()
    if stranger is not None:
        stranger.close()
    lines = [line for line in stdout.splitlines() if line.startswith('{"bench": "up"')]
    summary = json.loads(lines[-1]) if lines else {"status": "no summary", "restarts": {}}
    replay = saved_replay(folder / "checkpoints")
    rewards = np.asarray(replay.get("reward", np.zeros(0)))
    obs_marks = sum(int(np.isclose(np.asarray(v, np.float32), MARK_OBS).all(axis=1).sum())
                    for k, v in replay.items() if k.startswith("obs_") and np.asarray(v).ndim == 2 and v.shape[1])
    fake_spaces = 0
    for a in TEAM:
        state = load_checkpoint(folder / "checkpoints" / f"agent-{a}.pt") or {}
        fake_spaces += int(state.get("layout", {}).get("vector_dim") == 7)
    bad = {}
    for log in (folder / "logs").glob("*.log"):
        for line in log.read_text().splitlines():
            if "bad messages:" in line:
                bad[log.stem] = line.split("bad messages:", 1)[1].strip()
    result.update({
        "status": summary.get("status"), "env_steps": summary.get("env_steps"),
        "env_steps_per_s": summary.get("env_steps_per_s"), "restarts": summary.get("restarts"),
        "crashes": sum((summary.get("restarts") or {}).values()) + int(summary.get("status") == "failed"),
        "budget_reached": summary.get("status") == "finished" and (summary.get("env_steps") or 0) >= steps,
        "forged_rewards_in_replay": int(np.isclose(rewards, MARK_REWARD).sum()),
        "forged_observations_in_replay": obs_marks, "agents_on_fake_spaces": fake_spaces,
        "rss_growth_mb": {k: round(max(v) - v[0], 1) for k, v in rss.items() if v},
        "refused_by_role": bad, "up_stderr_tail": stderr[-300:] if up.returncode else ""})
    result["forged_accepted"] = (result["forged_rewards_in_replay"] + obs_marks + fake_spaces)
    return result


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=1500)
    parser.add_argument("--flood-s", type=float, default=20.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--skip-clean", action="store_true", help="no reference run without a stranger")
    parser.add_argument("--out", default="", help="write fuzz.md / fuzz.json here (e.g. bench/results)")
    args = parser.parse_args()
    rng = random.Random(args.seed)
    runs = {}
    with tempfile.TemporaryDirectory() as tmp:
        for mode in (["open", "secure"] if args.skip_clean else ["clean", "open", "secure"]):
            runs[mode] = one_run(mode, args.steps, args.flood_s, Path(tmp), rng)
            print(json.dumps(runs[mode]), flush=True)
    attacked = [runs["open"], runs["secure"]]
    final = {"bench": "fuzz", "steps": args.steps, "flood_s": args.flood_s,
             "messages_sent": {m: runs[m].get("messages_sent", 0) for m in ("open", "secure")},
             "crashes": sum(r["crashes"] for r in attacked),
             "budget_reached": all(r["budget_reached"] for r in attacked),
             "env_steps_per_s": {m: r["env_steps_per_s"] for m, r in runs.items()},
             "open_forged_accepted": runs["open"]["forged_accepted"],
             "secure_forged_accepted": runs["secure"]["forged_accepted"],
             "secure_stranger_saw_messages": runs["secure"].get("stranger_saw_messages"),
             "rss_growth_mb_max": max([g for r in attacked for g in r["rss_growth_mb"].values()] or [0.0])}
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "fuzz.json").write_text(json.dumps({"summary": final, "runs": runs}, indent=2) + "\n")
        cmd = "python bench/fuzz.py " + " ".join(sys.argv[1:])
        rows = "\n".join(f"| {m} | {r.get('messages_sent', 0):,} | {r['status']} | {r['env_steps']} | "
                         f"{r['env_steps_per_s']} | {r['crashes']} | {r['forged_accepted']} | "
                         f"{max(r['rss_growth_mb'].values() or [0.0])} |" for m, r in runs.items())
        (out / "fuzz.md").write_text(
            f"# Hostile stranger on a live run\n\n`{cmd}` (2-core CPU, shared)\n\n"
            "| mode | hostile messages | status | env steps | steps/s | crashes | forged accepted | "
            "max RSS growth MB |\n|---|---|---|---|---|---|---|---|\n" + rows +
            "\n\nRefusals counted by each role (open mode):\n\n" +
            "\n".join(f"- {k}: {v}" for k, v in runs["open"]["refused_by_role"].items()) + "\n\n```json\n" +
            json.dumps(final) + "\n```\n")
    print(json.dumps(final))
    return 0


if __name__ == "__main__":
    sys.exit(main())
