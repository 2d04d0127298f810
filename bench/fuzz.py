"""Hostile sessions attack live learning ``l2c up`` runs: a stranger (open mode, then ``--secure``), then a
certified insider holding one real role's certificate under ``--secure``.

Every run is a small ground-truth task (lockstep, learning on, the commands' default preset). A clean run (nobody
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
import json
import os
import random
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import zenoh  # noqa: E402

from bench.fuzz_common import (  # noqa: E402
    FAKE_ACTION_DIM,
    FAKE_VECTOR_DIM,
    MARK_OBS,
    TEAM,
    LiveRun,
    child_pids,
    malformed_payloads,
    marked_rows,
    role_of,
    run_figures,
    saved_replay,
)
from bench.fuzz_insider import INSIDER, SCENARIOS, Bench, insider_scenario  # noqa: E402
from common.memory import rss_mb  # noqa: E402
from protocol import keys  # noqa: E402
from protocol.codec import decode, encode  # noqa: E402
from protocol.errors import DecodeError  # noqa: E402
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

MARK_REWARD = 12345.0
FAR = 2**40
STRANGER_MODES = ("clean", "open", "secure")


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
        roles = {role_of(p): p for p in child_pids(run.process.pid)}
        for name, pid in roles.items():
            rss[name] = [mb for mb in [rss_mb(pid)] if mb is not None]  # none for a process already gone
        sampler_stop = threading.Event()

        def sample() -> None:
            while not sampler_stop.wait(0.5):
                for name, pid in roles.items():
                    if (mb := rss_mb(pid)) is not None:
                        rss[name].append(mb)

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
            # query_spaces_open is a stranger in open mode (no certificate to tell it from the simulator): its stall
            # is counted on its own, not as an insider's.
            "insider_stalls": sum(int(r["stalled"]) for n, r in insider.items() if n != "query_spaces_open"),
            "open_stranger_query_stalls": int(insider["query_spaces_open"]["stalled"])
            if "query_spaces_open" in insider else None,
            "insider_forged_on_other_keys": sum(r.get("forged_on_other_keys", 0) for r in insider.values())
            if "wildcards" in insider else None,
            "insider_poisoned_rows": sum(r["poisoned_rows"] for r in insider.values()),
            "joins_under_connection_flood_s": flood.get("joins_under_connection_flood_s"),
            "insider_stale_certificate_joins": int(bool(stale.get("stale_certificate_joined")))
            if "stale_certificate" in insider else None,
            "query_impostors_won": sum(r.get("impostors_won", 0) for r in insider.values())
            if {"query_spec", "query_spaces_open"} & set(insider) else None,
            "insider_messages_sent": sum(r.get("messages_sent", 0) for r in insider.values()),
            "env_steps_per_s_insider": {n: r["env_steps_per_s"] for n, r in insider.items()}})
    return final


def _cell(value: Any) -> str:
    return "-" if value is None else (f"{value:,}" if isinstance(value, int) and not isinstance(value, bool)
                                      else str(value))


def _targets(final: dict) -> list[tuple[str, str, str]]:
    """(figure, target, met: yes / no / not measured) for each insider figure issue 31 sets a target for."""
    out = []
    for name, target, ok in (("insider_crashes", "0", lambda v: v == 0), ("insider_stalls", "0", lambda v: v == 0),
                             ("insider_forged_on_other_keys", "0", lambda v: v == 0),
                             ("insider_poisoned_rows", "0", lambda v: v == 0),
                             ("joins_under_connection_flood_s", "<= 10", lambda v: v <= 10),
                             ("insider_stale_certificate_joins", "0", lambda v: v == 0),
                             ("query_impostors_won", "0", lambda v: v == 0)):
        value = final.get(name)
        out.append((name, target, "not measured" if value is None else ("yes" if ok(value) else "no")))
    return out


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
    if insider:
        out.append("\nIssue 31's targets, as measured here:\n\n| figure | value | target | met |\n|---|---|---|---|")
        for name, target, met in _targets(final):
            out.append(f"| `{name}` | {_cell(final.get(name))} | {target} | {met} |")
    out.append("\n```json\n" + json.dumps(final) + "\n```\n")
    return "\n".join(out)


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
