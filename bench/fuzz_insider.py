"""The certified insider of ``bench/fuzz.py``: a session holding uav1's real certificate and Zenoh config from
the run folder's ``secure/`` (what ``l2c up --secure`` made: an agent whose onboard computer was taken over), and
its scenarios, each on its own live run so that one scenario's damage does not hide another's (the list and the
figures: ``bench/fuzz.py``'s docstring)."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import re
import shutil
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import zenoh  # noqa: E402

from bench.fuzz_common import (  # noqa: E402
    FAKE_ACTION_DIM,
    FAKE_VECTOR_DIM,
    INSIDER,
    MARK_BYTES,
    MARK_METRIC,
    MARK_OBS,
    TEAM,
    LiveRun,
    agent_ready,
    critic_dims,
    forged_metric_rows,
    forged_traffic_topics,
    marked_rows,
    run_figures,
    saved_replay,
    stalled,
    with_nan,
)
from protocol import keys  # noqa: E402
from protocol.bus import BusConfig, ask, zenoh_config  # noqa: E402
from protocol.codec import decode, encode  # noqa: E402
from protocol.errors import DecodeError  # noqa: E402
from protocol.schemas import (  # noqa: E402
    AgentMessage,
    AgentSpecMessage,
    CommandMessage,
    MetricsMessage,
    ObservationMessage,
    OutcomeMessage,
    SpacesMessage,
    TrafficMessage,
)
from protocol.trust import BadInputLog  # noqa: E402

VICTIM = "uav2"
"""Whom the insider impersonates."""
MARK_DENIED = 0.555
"""Marked values the insider sends on other roles' exact keys (the access control must drop them)."""
HUGE = (1e30, 7e4, -1e30)
"""Finite float32 values far outside [-1, 1]; 7e4 (and 1e30) is Inf as float16, the replay's compact dtype."""
FAR_EPOCH = 2**61
WILDCARDS = ("**", "*", "o$*", "m$*", "t$*", "$*y", "*/**")
"""Key expressions inside uav1's grant ``agent/uav1/**`` that no protocol key parser knows."""
SCENARIOS = ("values", "wildcards", "epoch_observation", "epoch_spec", "query_spec", "query_spaces_open",
             "connection_flood", "stale_certificate")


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
        return max(2 * self.clean_wall_s + 30.0, 120.0) if self.clean_wall_s else 900.0

    def left_s(self, run: LiveRun) -> float:
        """Seconds ``run`` has left before it counts as not finishing."""
        return max(self.run_timeout_s - (time.monotonic() - run.started), 1.0)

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
    return dataclasses.replace(spec, **{"epoch": spaces.epoch, **changes})  # a change may name the epoch too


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
                encode(MetricsMessage(values={f"agent/{VICTIM}/actor_loss": MARK_METRIC},
                                      **insider.head(step, sender=VICTIM))),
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
                values={"critic/critic_loss": MARK_METRIC, "critic/bad_input": 0.0, "env/success_rate": MARK_METRIC,
                        f"agent/{VICTIM}/actor_loss": MARK_METRIC},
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
    run.wait_ready(timeout=bench.left_s(run))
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
        run.wait_ready(timeout=bench.left_s(run))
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
    certificate, and, at the same time, uav2 killed (the supervisor restarts it) until it has joined again and is
    ready (its spaces from the simulator, its spec served)."""
    config_file = run.folder / "secure" / f"{INSIDER}.json5"
    before = sees_the_run(_tls_config(run, config_file), run.name, bench.join_timeout_s)
    flood = ConnectionFlood(run.port, bench.connections)
    run.after_finish.append(flood.close)  # held for the rest of the run
    time.sleep(12.0)  # the issue saw joins fail once the connections had been held ~10 s
    established = flood.connected()
    fresh: list[float | None] = [None]
    joiner = threading.Thread(target=lambda: fresh.__setitem__(
        0, sees_the_run(_tls_config(run, config_file), run.name, bench.join_timeout_s)), daemon=True)
    joiner.start()
    victim = f"agent-{VICTIM}"
    joined_lines, ready_lines = run.log(victim).count(" joined run "), run.log(victim).count(": ready (")
    pid = run.role_pid(victim)
    joined = ready = None
    if pid is not None:
        killed_at = time.monotonic()
        os.kill(pid, signal.SIGKILL)
        if run.wait_for(lambda: run.log(victim).count(" joined run ") > joined_lines, bench.join_timeout_s):
            joined = round(time.monotonic() - killed_at, 2)
        if run.wait_for(lambda: run.log(victim).count(": ready (") > ready_lines,
                        max(bench.join_timeout_s - (time.monotonic() - killed_at), 0.0)):
            ready = round(time.monotonic() - killed_at, 2)
    joiner.join()
    joins = [fresh[0], ready]
    timed_out = any(j is None for j in joins)
    worst = bench.join_timeout_s if timed_out else max(j for j in joins if j is not None)
    return {"attack": f"{bench.connections} idle TCP connections to the hub held to the end of the run; after "
                      f"12 s a fresh TLS session with {INSIDER}'s certificate joins, and {VICTIM} is killed "
                      "(the supervisor restarts it)",
            "connections_established": established, "fresh_session_join_s_without_flood": before,
            "fresh_session_join_s": fresh[0], "killed_role_joined_again_s": joined,
            "killed_role_ready_again_s": ready, "join_timed_out": timed_out,
            "joins_under_connection_flood_s": worst,
            "deliberate_restarts": int(pid is not None)}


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
    if second.wait_ready(timeout=bench.left_s(second)):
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
            elif not run.wait_ready(timeout=bench.left_s(run)):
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
    if name in ("epoch_observation", "epoch_spec"):
        details["critic_saw_simulator_restarts"] = run.log("critic").count("restarted (epoch")
        details["critic_refused_old_epoch"] = figures["refused_by_role"].get("critic", {}).get("old_epoch", 0)
    return _judged(name, details, figures, bench)


def _judged(name: str, details: dict, figures: dict, bench: Bench) -> dict:
    return {"scenario": name, **details, **figures,
            "stalled": stalled(figures, bench.steps, bench.clean_steps_per_s)}
