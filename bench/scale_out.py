"""Scale-out figures: how fast one critic takes in transitions, and env steps/s with N rollout groups.

(a) **Critic ingest**, transitions/s, with updates off and on. Two ways:
    - ``in_process``: the critic's own code path (``critic.protocol.CriticProtocol.handle`` / ``advance``, every message
      decoded by the codec first, as the inbox does), with no bus: what the node's Python costs;
    - ``bus``: a real critic node on loopback Zenoh, fed by a fake publisher of outcome and observation messages
      (48 steps ahead of the critic's progress at most, so nothing is dropped): what a real critic takes in. The
      feed is encoded before the clock starts (the publisher stands in for senders on other hosts); each repeat
      also feeds it encoded as sent, as the earlier runs did.
    Updates on: one update round per transition (update-to-data 1, the default critic and its batch), the agents'
    replies made up on the spot (zeros: the critic's side of a round costs the same).
(b) **env steps/s for N = 1, 2, 4 groups**: ``l2c up --groups N`` on the ground-truth task (lockstep), timed off
    the critic's progress messages from 20% of the budget to its end, as a ratio to N = 1 in the same run.

    nice -n 10 .venv/bin/python bench/scale_out.py --out bench/results

Target (a): >= 5,000 transitions/s with updates off: the median of ``--ingest-repeats`` feeds of a fresh critic.
The last line of output is the JSON of all figures.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from critic.config import CriticConfig  # noqa: E402
from critic.node import CriticNodeSettings  # noqa: E402
from critic.protocol import CriticProtocol  # noqa: E402
from deploy.build.learn_config import LearnConfig  # noqa: E402
from deploy.build.roles import make_critic  # noqa: E402
from protocol import keys  # noqa: E402
from protocol.bus import BadInputLog, BusConfig, Inbox, MeteredPublisher, declare_alive, open_session, serve  # noqa: E402
from protocol.codec import decode, encode  # noqa: E402
from protocol.keys import Role  # noqa: E402
from protocol.layout import AgentLayout  # noqa: E402
from protocol.ports import free_port  # noqa: E402
from protocol.schemas import (  # noqa: E402
    BatchReply,
    CriticProgress,
    MetricsMessage,
    ObservationMessage,
    OutcomeMessage,
    SpacesMessage,
)

RUN = "scale"
TEAM = ["uav1", "uav2"]
LAYOUTS = [AgentLayout(name="uav1", vector_dim=36, image_shape=None, action_dim=2, received_dim=4, message_dim=4,
                       feature_dim=0),
           AgentLayout(name="uav2", vector_dim=4, image_shape=None, action_dim=0, received_dim=4, message_dim=4,
                       feature_dim=0)]
"""The ground-truth task's sizes (o: 40 and 8 floats; extended actions 6 and 4)."""
EPISODE = 300
WINDOW = 48
"""Steps the fake publisher runs ahead of the critic's progress: below the critic's bound on steps it assembles at
once (``protocol.trust.MAX_PENDING_STEPS``), since the three streams of a burst need not arrive interleaved."""


def _training() -> LearnConfig:
    return LearnConfig(critic=CriticConfig(replay_capacity=200_000))


def _step_messages(t: int, rng: np.random.Generator, epoch: int) -> list[object]:
    """Outcome and every agent's observation of step ``t`` (episodes of ``EPISODE`` steps)."""
    start, last = t % EPISODE == 0, t % EPISODE == EPISODE - 1
    head = {"run": RUN, "episode": t // EPISODE, "step": t, "epoch": epoch}
    out: list[object] = [OutcomeMessage(episode_start=start, reward=float(rng.normal()), terminated=False,
                                        truncated=last, distance=10.0, success=False, collision=None, reason=None,
                                        sender="sim", **head)]
    for layout in LAYOUTS:
        action = np.zeros(0, np.float32) if start else rng.uniform(-1, 1, layout.ext_action_dim).astype(np.float32)
        # The state part anything finite; the heard messages tanh outputs, in [-1, 1] as the critic requires.
        observation = np.concatenate([rng.normal(size=layout.vector_dim),
                                      rng.uniform(-1, 1, layout.obs_dim - layout.vector_dim)]).astype(np.float32)
        out.append(ObservationMessage(observation=observation, previous_action=action, sender=layout.name, **head))
    return out


def _reply_all(node: CriticProtocol) -> None:
    """Answer the round in flight as the agents would (zeros of the right shapes), through the codec."""
    r = node.rounds.round
    m = len(r.batch.index)
    for layout in LAYOUTS:
        k = layout.ext_action_dim
        reply = BatchReply(run=RUN, sender=layout.name, episode=0, step=0, epoch=node.lines[0].epochs.epoch or 0,
                           batch_id=r.batch_id, actions=np.zeros((m if r.want_policy_actions else 0, k), np.float32),
                           target_actions=np.zeros((m, k), np.float32))
        node.handle(decode(encode(reply), BatchReply))


def ingest_in_process(transitions: int, updates: bool) -> tuple[float, float]:
    """Transitions/s (of wall time, and per CPU second) through the critic node's code path (decode, dispatch,
    store, rounds), no bus."""
    config = _training()
    warm = 1_000 if updates else 0  # updates need something to sample: filled first, not timed
    settings = CriticNodeSettings(team=TEAM, learning_starts=warm if updates else 10**9)
    critic, replay = make_critic(config, LAYOUTS)
    node = CriticProtocol(settings, RUN, BadInputLog("critic"), LAYOUTS, critic, replay, [], [(None, None)])
    rng = np.random.default_rng(0)
    steps = int((warm + transitions) * EPISODE / (EPISODE - 1)) + 2
    payloads = [[(encode(m), type(m)) for m in _step_messages(t, rng, 1)] for t in range(steps)]
    began, cpu, first = 0.0, 0.0, -1
    for parts in payloads:
        if first < 0 and node.transitions >= warm:
            began, cpu, first = time.perf_counter(), time.process_time(), node.transitions
        for payload, schema in parts:
            node.handle(decode(payload, schema))
        node.advance()
        while node.rounds.round is not None:
            _reply_all(node)
            node.advance()
        if first >= 0 and node.transitions - first >= transitions:
            break
    done = node.transitions - first
    return done / (time.perf_counter() - began), done / (time.process_time() - cpu)


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` so far (all its threads: Zenoh's decode callbacks too)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def ingest_bus(transitions: int, runs: Path, encode_live: bool = False) -> dict:
    """A real critic process (``l2c critic``, updates off, free-running) on loopback Zenoh, fed by this process:
    transitions/s of wall time and per CPU second of the critic process, and the messages it refused.

    The feed's messages are encoded before the clock starts, so that on these 2 cores the fake publisher (which
    stands in for senders on other hosts) takes as little of the critic's CPU as it can; ``encode_live``: encoded
    as they are sent, as the runs before 2026-12-15's last one did."""
    port = free_port()
    command = [sys.executable, "-m", "deploy.cli", "critic", "--run", RUN, "--team", *TEAM, "--no-lockstep",
               "--run-dir", str(runs / "ingest"), "--checkpoint-every", "0", "--train-learning-starts", "1000000000",
               "--train-critic-replay-capacity", "200000", "--bus-listen", "tcp/127.0.0.1:0",
               "--bus-connect", f"tcp/127.0.0.1:{port}"]
    (runs / "ingest").mkdir(parents=True, exist_ok=True)
    with open_session(BusConfig(listen=[f"tcp/127.0.0.1:{port}"])) as fake, \
            open(runs / "ingest" / "critic.log", "w") as log:  # the critic's own account, when a feed stalls
        epoch = time.time_ns()
        queryables = [serve(fake, keys.data_key(RUN, keys.AGENT_SPEC, layout.name),
                            lambda layout=layout: _spec(layout, epoch)) for layout in LAYOUTS]
        # Where the run is (epoch, step 0): the critic asks the simulator, never the agents (critic.node._starts).
        queryables += [serve(fake, keys.data_key(RUN, keys.SPACES, layout.name),
                             lambda layout=layout: _spaces(layout, epoch)) for layout in LAYOUTS]
        tokens = [declare_alive(fake, RUN, Role.AGENT, a) for a in TEAM]
        tokens.append(declare_alive(fake, RUN, Role.SIM, keys.ENV_ID))
        progress = Inbox(fake, keys.data_key(RUN, keys.CRITIC_PROGRESS, "main"), CriticProgress, BadInputLog("f"),
                         RUN)
        metrics = Inbox(fake, keys.data_key(RUN, keys.CRITIC_METRICS, "main"), MetricsMessage, BadInputLog("f"), RUN)
        pubs = {"sim": MeteredPublisher(fake, keys.data_key(RUN, keys.OUTCOME, keys.ENV_ID))}
        pubs.update({a: MeteredPublisher(fake, keys.data_key(RUN, keys.OBSERVATION, a)) for a in TEAM})
        critic = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT)
        try:
            for pub in pubs.values():
                if not pub.wait_matched(timeout=120):
                    raise RuntimeError("the critic process did not subscribe")
            rng = np.random.default_rng(0)
            steps = int(transitions * EPISODE / (EPISODE - 1)) + 2
            made = [_step_messages(t, rng, epoch) for t in range(steps)]  # before the clock starts
            messages = [[(pubs[m.sender].put, m) if encode_live else (pubs[m.sender].put_encoded, encode(m))
                         for m in step] for step in made]
            acked, t, stored, refused = -1, 0, 0, 0
            began = cpu_began = None  # timed from the first progress: the critic's start-up is not ingest
            while t < steps:
                if began is None and acked >= 0:
                    began, cpu_began, first = time.perf_counter(), _cpu_s(critic.pid), stored
                while t < steps and t - acked <= WINDOW:
                    for send, message in messages[t]:
                        send(message)
                    t += 1
                got = progress.get(timeout=60)
                if got is None:
                    raise RuntimeError(f"the critic stalled at step {acked}; its log: {log.name}")
                heard = [got, *progress.drain()]
                refused = _refused(metrics, refused)
                acked = max([acked, *(g.message.step for g in heard)])
                stored = max([stored, *(g.message.transitions for g in heard)])
            while acked < steps - 1 and (got := progress.get(timeout=60)) is not None:
                acked, stored = max(acked, got.message.step), max(stored, got.message.transitions)
            elapsed, cpu = time.perf_counter() - began, _cpu_s(critic.pid) - cpu_began
            stored -= first
        finally:
            critic.terminate()
            critic.wait(timeout=60)
        refused = _refused(metrics, refused)  # its final metrics count what it refused
        for closer in [*queryables, *tokens, progress, metrics, *pubs.values()]:
            closer.undeclare()
    return {"wall": stored / elapsed, "per_cpu_s": stored / cpu, "stored": stored, "refused": refused}


def _refused(metrics: Inbox, refused: int) -> int:
    """The most messages the critic's metrics (drained: they would fill the inbox in a long feed) say it refused."""
    for got in metrics.drain():
        refused = max(refused, int(got.message.values.get("critic/bad_input", 0.0)))
    return refused


def _spec(layout: AgentLayout, epoch: int) -> object:
    import dataclasses

    return dataclasses.replace(layout.spec_message(RUN), epoch=epoch, step=0)


def _spaces(layout: AgentLayout, epoch: int) -> SpacesMessage:
    """What the simulator would answer of ``layout``'s spaces: the run at step 0 of ``epoch``."""
    shape = np.array(layout.image_shape or (), np.int64)
    return SpacesMessage(run=RUN, sender="sim", episode=0, step=0, epoch=epoch, vector_dim=layout.vector_dim,
                         image_shape=shape, action_dim=layout.action_dim)


def scale(groups: int, steps: int, learning_starts: int, runs: Path) -> dict:
    """env steps/s of ``l2c up --groups N`` (ground truth, lockstep) from 20% of ``steps`` to its end."""
    port = free_port()
    run = f"scale{groups}-{learning_starts}"
    command = [sys.executable, "-m", "deploy.cli", "up", "--preset", "paper_td3",
               "--run", run, "--runs-dir", str(runs), "--port", str(port),
               "--groups", str(groups), "--steps", str(steps), "--train-learning-starts", str(learning_starts),
               "--sim-observation", "ground_truth", "--status-every-s", "10", "--checkpoint-every", "0",
               "--eval-every", "0"]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    start = steps // 5
    times: dict[int, float] = {}
    with open_session(BusConfig(listen=[], connect=[f"tcp/127.0.0.1:{port}"])) as session:
        progress = Inbox(session, keys.data_key(run, keys.CRITIC_PROGRESS, "main"), CriticProgress,
                         BadInputLog("bench"), run)
        for g in range(1, groups):
            progress.also(keys.data_key(run, keys.CRITIC_PROGRESS, "main", g), CriticProgress)
        while steps not in times:
            got = progress.get(timeout=300)
            if got is None:
                raise RuntimeError(f"the run with {groups} groups stalled")
            times.setdefault(got.message.transitions, time.perf_counter())
        progress.undeclare()
    stdout, _ = process.communicate(timeout=300)
    summary = json.loads([line for line in stdout.splitlines() if line.startswith('{"bench": "up"')][-1])
    first = min(n for n in times if n >= start)
    return {"groups": groups, "env_steps_per_s": round((steps - first) / (times[steps] - times[first]), 2),
            "timed_from_transition": first, "status": summary["status"], "restarts": sum(summary["restarts"].values())}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--ingest-transitions", type=int, default=100_000,
                        help="transitions fed with updates off, per feed (100,000: ~20 s, so start-up weighs little)")
    parser.add_argument("--ingest-repeats", type=int, default=3,
                        help="feeds of a fresh critic process; the figure is their median (this machine drifts)")
    parser.add_argument("--update-transitions", type=int, default=300, help="transitions fed with updates on")
    parser.add_argument("--groups", type=int, nargs="+", default=[1, 2, 4], help="rollout groups to time")
    parser.add_argument("--steps", type=int, default=1_000, help="env steps (transitions) of each l2c up run")
    parser.add_argument("--learning-starts", type=int, nargs="+", default=[10**6, 200],
                        help="l2c up runs with these warm-ups: beyond --steps is updates off; 200: on from step 200")
    parser.add_argument("--out", type=Path, default=None, help="write <out>/<--name>.json")
    parser.add_argument("--name", default="scale_out", help="file name of the JSON under --out")
    args = parser.parse_args()
    torch.set_num_threads(LearnConfig().torch_threads)
    figures: dict = {"bench": "scale_out", "command": " ".join(["python", "bench/scale_out.py", *sys.argv[1:]]),
                     "cpu_count": os.cpu_count(), "load_average_1min_at_start":
                     round(os.getloadavg()[0], 2)}
    off, off_cpu = ingest_in_process(args.ingest_transitions, updates=False)
    print(f"critic ingest, in process, updates off: {off:,.0f} transitions/s ({off_cpu:,.0f} per CPU s)")
    on, on_cpu = ingest_in_process(args.update_transitions, updates=True)
    print(f"critic ingest, in process, updates on (1 round per transition, batch {_training().critic.batch_size}): "
          f"{on:,.1f} transitions/s "
          f"({on_cpu:,.1f} per CPU s)")
    feeds, live_feeds = [], []
    for repeat in range(args.ingest_repeats):  # the two kinds of feed in turn, so that both meet the same drift
        for encode_live, kind in ((False, "encoded beforehand"), (True, "encoded as sent")):
            with tempfile.TemporaryDirectory() as tmp:
                bus = ingest_bus(args.ingest_transitions, Path(tmp), encode_live)
            (live_feeds if encode_live else feeds).append(bus)
            print(f"critic process over loopback Zenoh, updates off, feed {repeat} ({kind}): {bus['wall']:,.0f} "
                  f"transitions/s ({bus['per_cpu_s']:,.0f} per CPU s of the critic; {bus['stored']} stored, "
                  f"{bus['refused']} refused)", flush=True)
    wall = statistics.median(feed["wall"] for feed in feeds)
    per_cpu = statistics.median(feed["per_cpu_s"] for feed in feeds)
    live_wall = statistics.median(feed["wall"] for feed in live_feeds)
    print(f"critic process over loopback Zenoh, updates off, median of {len(feeds)} feeds: {wall:,.0f} transitions/s "
          f"({per_cpu:,.0f} per CPU s); with the feeder encoding as it sends: {live_wall:,.0f} transitions/s")
    figures.update({"ingest_live_encoding_transitions_per_s": round(live_wall),
                    "ingest_live_encoding_transitions_per_critic_cpu_s": round(
                        statistics.median(feed["per_cpu_s"] for feed in live_feeds)),
                    "ingest_live_encoding_transitions_per_s_per_feed": [round(feed["wall"]) for feed in live_feeds],
                    "ingest_transitions_per_s": round(wall),
                    "ingest_transitions_per_critic_cpu_s": round(per_cpu),
                    "ingest_transitions_per_s_per_feed": [round(feed["wall"]) for feed in feeds],
                    "ingest_transitions_per_critic_cpu_s_per_feed": [round(feed["per_cpu_s"]) for feed in feeds],
                    "ingest_bus_transitions_stored": [feed["stored"] for feed in feeds],
                    "ingest_bus_refused_messages": sum(feed["refused"] for feed in feeds + live_feeds),
                    "ingest_in_process_updates_off_transitions_per_s": round(off),
                    "ingest_in_process_updates_off_transitions_per_cpu_s": round(off_cpu),
                    "ingest_in_process_updates_on_transitions_per_s": round(on, 1),
                    "ingest_in_process_updates_on_transitions_per_cpu_s": round(on_cpu, 1),
                    "ingest_target_transitions_per_s": 5000})
    with tempfile.TemporaryDirectory() as tmp:
        for learning_starts in args.learning_starts:
            label = "updates_off" if learning_starts >= args.steps else f"updates_from_{learning_starts}"
            rows = [scale(n, args.steps, learning_starts, Path(tmp)) for n in args.groups]
            base = rows[0]["env_steps_per_s"]
            for row in rows:
                row["ratio_to_first"] = round(row["env_steps_per_s"] / base, 3)
                print(f"{label}: groups {row['groups']}: {row['env_steps_per_s']:.1f} env steps/s "
                      f"(x{row['ratio_to_first']:.2f} of groups {rows[0]['groups']})")
            figures[f"scale_{label}"] = rows
            for row in rows:
                figures[f"{label}_groups{row['groups']}_env_steps_per_s"] = row["env_steps_per_s"]
                figures[f"{label}_groups{row['groups']}_ratio_to_groups{rows[0]['groups']}"] = row["ratio_to_first"]
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / f"{args.name}.json").write_text(json.dumps(figures, indent=2) + "\n")
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
