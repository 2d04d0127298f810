"""``l2c up``: start every role of a run on this machine, watch them, stop them cleanly.

The simulator listens on the run's hub port on loopback; the agents, the
critic and this supervisor connect to it (Zenoh peer mode, no router; gossip
lets the peers find each other directly). With ``--groups N`` there are N
simulators (rollout groups, each its own copy of the task with its own episodes,
``sim``, ``sim-g1``, ...): group 0's listens on the hub port and is started
first, the others connect to it like every other role. ``--secure`` makes per-run
certificates and gives every role TLS links with mutual authentication and the
run's access-control rules (``deploy.orchestrate.secure``); ``--bus-*`` reach every role. The run folder collects the
effective configs, one log per role, checkpoints, metrics and the
end-of-run report (bandwidth per topic, learning curve).
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import json
import logging
import signal
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from rich.console import Console, Group
from rich.live import Live
from rich.table import Table

from common.device import DeviceUnavailable, resolve_device
from common.tally import EpisodeTally
from deploy.build.role_config import RoleConfig, refuse_serial_only
from deploy.build.run_config import TrainConfig
from deploy.cli.agent import AgentRunConfig
from deploy.cli.command import Command
from deploy.cli.critic import CriticRunConfig
from deploy.cli.sim import Config as SimNodeConfig
from deploy.config import build, load_toml, save
from deploy.orchestrate.in_run_eval import UpEvaluator
from deploy.orchestrate.secure import SUPERVISOR, config_path, make_credentials
from deploy.orchestrate.supervisor import RoleProcess, Supervisor
from deploy.report.bandwidth import write_report
from deploy.report.metrics import EpisodeLog, MetricsWriter
from protocol import keys
from protocol.bus import BadInputLog, BusConfig, Received
from protocol.meter import BandwidthMeter, TrafficTotals
from protocol.node import NodeRuntime
from protocol.schemas import MetricsMessage, OutcomeMessage, TrafficMessage
from protocol.trust import Refusal
from simulator.config import SimConfig

log = logging.getLogger("l2c.up")


def _up_bus() -> BusConfig:
    return BusConfig(listen=["tcp/127.0.0.1:0"], connect=[])


def _camera_training() -> TrainConfig:
    # The camera task: the env's default observations (images + state), not the ground-truth stand-in.
    return TrainConfig(env_kwargs="{}")


@dataclass
class UpConfig:
    """A whole run on this machine: simulator, one process per agent, critic."""

    run: str = ""
    """Run id, also the run folder's name under --runs-dir (empty: run-<date>-<time>, a fresh run)."""
    steps: int = 0
    """Stop everything once the critic has stored and learned from this many env steps (0: run until Ctrl-C)."""
    runs_dir: str = "runs"
    """Parent folder of run folders."""
    resume: bool = False
    """Continue the run in an existing run folder from its checkpoints (otherwise an existing folder is refused)."""
    port: int = 7447
    """Loopback TCP port of the run's hub (group 0's simulator listens on it)."""
    groups: int = 1
    """Rollout groups: simulator processes, each an independent copy of the task with its own episodes (seeded
    apart), all feeding the one critic; each agent process serves every group (one actor per agent)."""
    team: list[str] = field(default_factory=lambda: ["uav1", "uav2"])
    """Agent ids, in the critic's order; must be the simulator's agents."""
    lockstep: bool = True
    """Deterministic lockstep (agents wait for the critic's update round before acting); otherwise free-running:
    agents act at once, waiting only to stay within 32 steps of what the critic has stored."""
    max_restarts: int = 3
    """Restart a crashed role at most this many times."""
    checkpoint_every: int = 5_000
    """Roles checkpoint every this many transitions, and on exit."""
    status_every_s: float = 1.0
    """Refresh period of the live status, seconds."""
    timeout_s: float = 30.0
    """The run's one timeout: the simulator's wait for each command before its fallback (hover, never stored);
    every other wait on a peer is a fraction of it, and lost messages are sent again every timeout/20 s."""
    eval_every: int = 10_000
    """Evaluate the latest agent checkpoints every this many env steps, messages live and zeroed, and at the end
    (0: never; evaluations happen at checkpoint steps, so let --checkpoint-every divide it)."""
    eval_episodes: int = 20
    """Episodes of each evaluation (fixed seeds, disjoint from training's; --train-eval-seed picks the set)."""
    record_every: int = 0
    """Film the first episode of every N-th evaluation as H.264 MP4 under videos/ (0: never)."""
    secure: bool = False
    """Per-run certificates (in <run folder>/secure/): TLS with mutual authentication between the roles, and an
    access-control config that lets each role publish only its own keys and subscribe only to what it needs."""
    bus: BusConfig = field(default_factory=_up_bus)
    """How the roles join the bus: listen (every role but the simulator, which listens on the hub port), connect
    (extra endpoints for every role, e.g. a router), mode, a Zenoh config file for every role (not with --secure)."""
    sim: SimConfig = field(default_factory=SimConfig)
    """The simulated task (its episodes are seeded from train.seed, as l2c train seeds them)."""
    train: TrainConfig = field(default_factory=_camera_training)
    """Learning hyper-parameters shared by the agents and the critic."""
    critic_torch_threads: int = 0
    """torch threads of the critic process alone (0: train.torch_threads, as every role). With the actors trained at
    the critic (train.actors_learn_at = critic) nearly all the learning is the critic's: it may use a core the other
    roles leave idle (on 2 cores it did not help: bench/results/bus_overhead.md)."""

    def __post_init__(self) -> None:
        if not self.run:
            self.run = time.strftime("run-%Y%m%d-%H%M%S")
        keys.check_name("run", self.run)
        if self.steps < 0:
            raise ValueError(f"steps must be >= 0, got {self.steps}")
        if not 1 <= self.port <= 65535:
            raise ValueError(f"port must be in 1..65535, got {self.port}")
        if not 1 <= self.groups <= keys.MAX_GROUPS:
            raise ValueError(f"groups must be in 1..{keys.MAX_GROUPS}, got {self.groups}")
        if self.max_restarts < 0:
            raise ValueError(f"max_restarts must be >= 0, got {self.max_restarts}")
        if self.status_every_s <= 0:
            raise ValueError(f"status_every_s must be > 0, got {self.status_every_s}")
        if self.critic_torch_threads < 0:
            raise ValueError(f"critic_torch_threads must be >= 0, got {self.critic_torch_threads}")
        refuse_serial_only(self.train)
        for name in ("eval_every", "record_every"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.eval_episodes < 1:
            raise ValueError(f"eval_episodes must be >= 1, got {self.eval_episodes}")
        RoleConfig(run=self.run, team=self.team)  # same checks as the roles will make
        from simulator.env import AGENTS

        if sorted(self.team) != sorted(AGENTS):  # otherwise the roles would wait for each other for ever
            raise ValueError(f"team {self.team} must list the simulator's agents {list(AGENTS)} (in any order)")
        if self.secure and self.bus.zenoh_config_file:
            raise ValueError("secure and bus.zenoh_config_file exclude each other: --secure writes each role's "
                             "Zenoh config itself")


Config = UpConfig

NOT_USED: dict[str, str] = {
    "train.env": "l2c up always runs the bundled simulator (its --sim-* flags)",
    "train.env_kwargs": "use --sim-observation, --sim-reward and the other --sim-* flags",
    "train.total_steps": "use --steps",
    "train.eval_every": "use --eval-every",
    "train.eval_episodes": "use --eval-episodes",
    "train.eval_zero_messages": "l2c up always evaluates with messages live and zeroed",
    "train.log_every": "the roles publish their metrics every update round; --status-every-s paces the display",
    "train.run_dir": "use --runs-dir and --run",
    "train.checkpoint_every": "use --checkpoint-every",
    "train.resume": "use --resume",
    "train.progress": "l2c up shows its own live status",
}
"""TrainConfig fields that only ``l2c train`` reads: given to ``l2c up`` (flag or --config file) they are
refused with what to use instead, rather than silently ignored, and hidden from ``--help``."""

WATCH_PERIOD_S = 0.25
"""How often the supervisor wakes to read outcomes and metrics and check its children. Waking once per
outcome put a fifth process into every lockstep step, competing for the cores at the moment the
agents take their states (bench/results/bus_overhead.md); a batch every 0.25 s costs next to nothing."""

RESUME_MAY_CHANGE = frozenset({"steps", "resume", "run", "runs_dir", "port", "max_restarts", "status_every_s",
                               "timeout_s", "eval_every", "eval_episodes", "record_every", "bus",
                               "critic_torch_threads"})
"""What a resumed run may change (its budget, how it is watched, how its roles reach each other: a run
moved to other hosts or behind a router, the critic's threads); everything else is the saved config's."""

RESUME_MAY_CHANGE_HARDWARE = frozenset({"train.device", "train.torch_threads"})
"""Per-process hardware a resumed run may change too: checkpoints are CPU tensors, whatever device wrote them."""


def resolve(config: UpConfig, given: set[str], from_file_or_preset: bool = False) -> UpConfig:
    """With --resume: the run's saved ``config.toml``, where the flags ``given`` may change only
    ``RESUME_MAY_CHANGE``; a flag that conflicts with the saved run is refused, by name."""
    if not config.resume:
        return config
    if "run" not in given:
        raise ValueError("--resume needs --run <the run to continue>")
    folder = Path(config.runs_dir) / config.run
    saved_path = folder / "config.toml"
    if not saved_path.exists():
        raise ValueError(f"--resume: there is no run to continue in {folder} (no {saved_path.name}); "
                         "leave out --resume to start it")
    if from_file_or_preset:
        raise ValueError(f"--resume continues the run with its saved {saved_path}: leave out --preset and --config")
    saved = build(UpConfig, load_toml(saved_path))
    conflicts = []
    for name in sorted(given):
        if name.split(".")[0] in RESUME_MAY_CHANGE or name in RESUME_MAY_CHANGE_HARDWARE:
            continue
        mine, theirs = _get(config, name), _get(saved, name)
        if mine != theirs:
            conflicts.append(f"--{name.replace('.', '-').replace('_', '-')} {mine!r} (the run has {theirs!r})")
    if conflicts:
        raise ValueError("--resume: these flags differ from the run's saved config, which the resumed run keeps: "
                         + "; ".join(conflicts) + " (leave them out, or start a new --run)")
    changed = ({name.split(".")[0] for name in given} & RESUME_MAY_CHANGE) | {"resume", "run", "runs_dir"}
    resumed = dataclasses.replace(saved, **{name: getattr(config, name) for name in changed})
    hardware = {name.split(".")[1]: _get(config, name) for name in given & RESUME_MAY_CHANGE_HARDWARE}
    return dataclasses.replace(resumed, train=dataclasses.replace(resumed.train, **hardware)) if hardware else resumed


def _get(config: object, dotted: str) -> object:
    for part in dotted.split("."):
        config = getattr(config, part)
    return config


class RunWatcher:
    """The supervisor's view of the run: env steps and episodes from outcomes, roles' metrics and traffic."""

    def __init__(self, folder: Path, run: str) -> None:
        self.traffic = TrafficTotals(run)
        """Key -> (bytes, messages), as each key's sender reported them (``TrafficMessage``)."""
        self.env_steps = 0
        self.started_steps = 0
        self._last_outcome: dict[int, tuple[int, int]] = {}  # per rollout group: its last (step, episode)
        self.tally = EpisodeTally(window=50)
        self.metrics: dict[str, float] = {}
        self.last_eval: dict | None = None
        self.started = time.monotonic()
        self._lock = threading.Lock()
        self._episodes = EpisodeLog(folder)
        self._metrics = MetricsWriter(folder)

    @property
    def episodes(self) -> int:
        return self.tally.episodes

    def on_outcome(self, outcome: OutcomeMessage, group: int = 0) -> None:
        """An outcome of rollout ``group`` (env steps count every group's)."""
        with self._lock:
            last = self._last_outcome.get(group)
            if last is not None and outcome.step <= last[0] \
                    and not (outcome.episode_start and outcome.episode != last[1]):
                return  # republished by the simulator while it waits for commands: seen already
            self._last_outcome[group] = (outcome.step, outcome.episode)
            if outcome.episode_start:
                self.tally.start(group)
                return
            self.env_steps += 1
            finished = self.tally.step(outcome.reward, outcome.terminated or outcome.truncated, outcome.success,
                                       stream=group)
            if finished is not None:
                self._episodes.write(self.env_steps, outcome.episode, finished, outcome.reason, group)

    def on_metrics(self, message: MetricsMessage) -> None:
        with self._lock:
            self.metrics.update(message.values)
            if message.values:  # step: the env steps seen so far, as in l2c train's rows
                self._metrics.write(self.env_steps, message.sender, message.values)

    def on_traffic(self, message: TrafficMessage) -> Refusal | None:
        """A role's byte counts per topic; refused (and returned) if it names topics of another role."""
        with self._lock:
            return self.traffic.add(message.sender, message.sent)

    def on_report(self, received: Received, bad: BadInputLog) -> None:
        """A message of the roles' metrics-and-traffic inbox."""
        if isinstance(received.message, TrafficMessage):
            if (refusal := self.on_traffic(received.message)) is not None:
                bad.refuse(received.key, refusal.reason, refusal.detail)
        else:
            self.on_metrics(received.message)

    def on_eval(self, entry: dict) -> None:
        """An evaluation of the agents' checkpoints (deploy.orchestrate.in_run_eval) into metrics.csv and the status."""
        with self._lock:
            self.last_eval = entry
            self._metrics.write(int(entry["env_step"]), "eval",
                                {name: value for name, value in entry.items() if "/" in name})

    def meter(self) -> BandwidthMeter:
        with self._lock:
            return self.traffic.meter(self.env_steps)

    def steps_per_s(self) -> float:
        return (self.env_steps - self.started_steps) / max(time.monotonic() - self.started, 1e-9)

    def status(self, roles: list[RoleProcess]) -> Group:
        with self._lock:
            recent = self.tally.means()
            success, returns = recent.get("success_rate", 0.0), recent.get("episode_return", 0.0)
            metrics = dict(self.metrics)
        summary = Table(title="l2c up", show_header=False)
        summary.add_row("env steps", f"{self.env_steps:,}  ({self.steps_per_s():.1f}/s)")
        summary.add_row("episodes", f"{self.episodes:,}  success {success:.0%} / return {returns:.1f} "
                        f"(last {len(self.tally.recent)})")
        if self.last_eval is not None:
            summary.add_row(f"eval at {self.last_eval['env_step']:,}", _eval_text(self.last_eval))
        for name in ("critic/critic_loss", "critic/q_mean", "critic/replay_size"):
            if name in metrics:
                summary.add_row(name, f"{metrics[name]:.4g}")
        figures = self.meter().summary()
        summary.add_row("network", f"{figures['network_bytes_per_step']:,.0f} B/step")
        summary.add_row("onboard", f"{figures['onboard_bytes_per_step']:,.0f} B/step")
        processes = Table(title="roles")
        for column in ("role", "pid", "state", "restarts"):
            processes.add_column(column)
        for role in roles:
            state = "running" if role.running else ("finished" if role.finished else "stopped")
            processes.add_row(role.name, str(role.process.pid if role.process else "-"), state, str(role.restarts))
        return Group(summary, processes)

    def close(self) -> None:
        self._episodes.close()
        self._metrics.close()


def env_steps_so_far(folder: Path) -> int:
    """Env steps of a run's earlier parts: its last summary's count, or its last finished episode's."""
    steps = 0
    summary = folder / "report" / "summary.json"
    if summary.exists():
        with contextlib.suppress(ValueError, KeyError, TypeError):
            steps = int(json.loads(summary.read_text())["env_steps"])
    episodes = folder / "episodes.csv"
    if episodes.exists():
        with open(episodes) as f:
            rows = list(csv.DictReader(f))
        if rows:
            steps = max(steps, int(rows[-1]["env_step"]))
    return steps


def _eval_text(entry: dict) -> str:
    if "eval/success_rate" not in entry:
        return f"return {entry.get('eval/mean_return', float('nan')):.1f}"
    text = (f"success {entry['eval/success_rate']:.0%} [{entry['eval/success_rate_ci95_low']:.0%}-"
            f"{entry['eval/success_rate_ci95_high']:.0%}] ({entry['episodes']} episodes)")
    if "eval_zero_messages/success_rate" in entry:
        text += f", messages zeroed {entry['eval_zero_messages/success_rate']:.0%}"
    return text


def _secure_endpoint(endpoint: str) -> str:
    return "tls/" + endpoint.split("/", 1)[1] if endpoint.startswith("tcp/") else endpoint


def role_buses(config: UpConfig, folder: Path) -> dict[str, BusConfig]:
    """Each role's (and the supervisor's) bus: the simulator listens on the hub, the others connect to it;
    under --secure every endpoint is TLS and every role gets its own certificate and the run's ACL."""
    b = config.bus
    scheme = "tls" if config.secure else "tcp"
    hub = f"{scheme}/127.0.0.1:{config.port}"
    listen = [_secure_endpoint(e) for e in b.listen] if config.secure else list(b.listen)
    connect = [_secure_endpoint(e) for e in b.connect] if config.secure else list(b.connect)
    credentials = make_credentials(folder / "secure", config.run, config.team) if config.secure else None

    def bus(identity: str, listen: list[str], connect: list[str]) -> BusConfig:
        file = config_path(credentials, identity) if credentials else b.zenoh_config_file
        return BusConfig(mode=b.mode, listen=listen, connect=connect, multicast_scouting=b.multicast_scouting,
                         zenoh_config_file=file)

    buses = {"sim": bus("sim", [hub], connect), "critic": bus("critic", listen, [hub, *connect]),
             "supervisor": bus(SUPERVISOR, [], [hub, *connect])}
    for group in range(1, config.groups):  # the other groups' simulators join through group 0's hub
        buses[sim_role(group)] = bus("sim", listen, [hub, *connect])
    for agent in config.team:
        buses[f"agent-{agent}"] = bus(agent, listen, [hub, *connect])
    return buses


def sim_role(group: int) -> str:
    """The role name (log, TOML, status row) of group ``group``'s simulator: ``sim``, ``sim-g1``, ..."""
    return "sim" if group == 0 else f"sim-g{group}"


def _role_configs(config: UpConfig, folder: Path) -> dict[str, object]:
    buses = role_buses(config, folder)
    if config.sim.seed != config.train.seed:
        log.warning("sim.seed %d replaced by train.seed %d: the simulator's episodes follow the run's seed",
                    config.sim.seed, config.train.seed)
    sim = dataclasses.replace(config.sim, seed=config.train.seed)  # episodes seeded as l2c train seeds them
    common = dict(run=config.run, team=config.team, lockstep=config.lockstep, run_dir=str(folder),
                  checkpoint_every=config.checkpoint_every, train=config.train, timeout_s=config.timeout_s,
                  groups=config.groups)
    roles: dict[str, object] = {
        sim_role(g): SimNodeConfig(run=config.run, group=g, bus=buses[sim_role(g)], sim=sim,
                                   timeout_s=config.timeout_s,
                                   state_path=str(folder / "checkpoints" / f"{sim_role(g)}.json"))
        for g in range(config.groups)
    }
    critic_train = (dataclasses.replace(config.train, torch_threads=config.critic_torch_threads)
                    if config.critic_torch_threads else config.train)
    roles["critic"] = CriticRunConfig(bus=buses["critic"], max_transitions=config.steps,
                                      **{**common, "train": critic_train})
    for agent in config.team:
        roles[f"agent-{agent}"] = AgentRunConfig(id=agent, bus=buses[f"agent-{agent}"], **common)
    roles["supervisor"] = buses["supervisor"]
    return roles


def run(config: UpConfig) -> int:
    folder = Path(config.runs_dir) / config.run
    if folder.exists() and any(folder.iterdir()) and not config.resume:
        log.error("run folder %s exists: add --resume to continue it from its checkpoints, or choose another --run",
                  folder)
        return 2
    if config.resume and not (folder / "config.toml").exists():
        log.error("--resume: there is no run to continue in %s; leave out --resume to start it", folder)
        return 2
    try:  # here, not in each role: one clear line rather than roles that fail one by one
        resolve_device(config.train.device, "--train-device")
    except DeviceUnavailable as err:
        log.error("%s", err)
        return 2
    (folder / "roles").mkdir(parents=True, exist_ok=True)
    log.info("run %s: folder %s%s", config.run, folder, " (resuming)" if config.resume else "")
    save(config, folder / "config.toml")
    roles = []
    role_configs = _role_configs(config, folder)
    bus = role_configs.pop("supervisor")
    for name, role_config in role_configs.items():
        path = save(role_config, folder / "roles" / f"{name}.toml")
        command = name.split("-")[0]
        roles.append(RoleProcess(name, [sys.executable, "-m", "deploy.cli", command, "--config", str(path)],
                                 folder / "logs" / f"{name}.log"))
    supervisor = Supervisor(roles, max_restarts=config.max_restarts,
                            env={"MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"})
    watcher = RunWatcher(folder, config.run)
    if config.resume:  # env steps count on from the run's earlier parts
        watcher.env_steps = watcher.started_steps = env_steps_so_far(folder)
    evaluator = (UpEvaluator(folder, config.team, config.eval_every, config.eval_episodes, config.train.eval_seed,
                             config.record_every) if config.eval_every else None)
    status = "interrupted"
    code = 0
    with NodeRuntime(config.run, keys.Role.SUPERVISOR, "main", bus) as node:
        groups = range(config.groups)
        outcomes = node.inbox(keys.OUTCOME, keys.ENV_ID, groups=groups)
        metrics = node.inbox(keys.SIM_METRICS, keys.ENV_ID, (keys.AGENT_METRICS, "*"), (keys.CRITIC_METRICS, "main"),
                             (keys.SIM_TRAFFIC, keys.ENV_ID), (keys.AGENT_TRAFFIC, "*"), (keys.CRITIC_TRAFFIC, "main"),
                             groups=groups)
        # The supervisor connects to the simulator's hub, which exists only once the simulator
        # runs: start it first and the others once the supervisor hears it, so that no outcome
        # is published before the supervisor is connected (Zenoh retries a failed connect with
        # a growing back-off, seconds, in which a short run could pass unseen). With rollout groups, group 0's
        # simulator is the hub and the other groups' simulators start with the other roles.
        # Whatever ends the loop (Ctrl-C, SIGTERM/SIGHUP, a failed role, an error here, the stdout of a closed
        # terminal or pipe), the roles are stopped: none is left behind.
        try:
            sim = next(role for role in roles if role.name == "sim")
            others = [role for role in roles if role is not sim]
            supervisor.start(sim)
            while not (node.stopping or supervisor.failed or supervisor.check()) \
                    and not node.liveliness.wait_for({(keys.Role.SIM, keys.ENV_ID)}, timeout=0.2):
                pass
            for role in others:
                supervisor.start(role)
            console = Console()
            last_status = 0.0
            with Live(watcher.status(roles), console=console, refresh_per_second=2) as live, _logs_above(live):
                while not node.stop_event.wait(WATCH_PERIOD_S):
                    for received in outcomes.drain():
                        watcher.on_outcome(received.message, received.group)
                    for received in metrics.drain():
                        watcher.on_report(received, node.bad)
                    if evaluator is not None and (entry := evaluator.poll(watcher.env_steps)) is not None:
                        watcher.on_eval(entry)
                    finished = supervisor.check()
                    if supervisor.failed:
                        code = 1
                        status = "failed"
                        break
                    if finished:
                        log.info("%s finished; stopping the run", ", ".join(finished))
                        status = "finished"
                        break
                    if time.monotonic() - last_status >= config.status_every_s:
                        live.update(watcher.status(roles))
                        last_status = time.monotonic()
                live.update(watcher.status(roles))
            with contextlib.suppress(OSError):  # the terminal may be gone (SIGHUP): the report is still written
                console.print()  # the live table ends without a newline
        except OSError as err:  # the display's terminal or pipe is gone: stop, and still write the report
            log.warning("the status display failed (%s); stopping the run", err)
        finally:
            # Ignore a second Ctrl-C while the roles save their checkpoints.
            signal.signal(signal.SIGINT, signal.SIG_IGN)
            supervisor.stop_all()
        for received in outcomes.drain():
            watcher.on_outcome(received.message, received.group)
        for received in metrics.wait_quiet(timeout=2.0):  # the roles' final byte counts
            watcher.on_report(received, node.bad)
    if evaluator is not None:
        if status != "failed" and watcher.env_steps >= config.eval_every:
            log.info("evaluating the final checkpoints (%d episodes)", config.eval_episodes)
            for entry in evaluator.final():
                watcher.on_eval(entry)
        evaluator.stop()
    watcher.close()
    figures = write_report(watcher.meter(), folder / "report")
    history = evaluator.history if evaluator is not None else []
    summary = {"bench": "up", "status": status, "env_steps": watcher.env_steps, "episodes": watcher.episodes,
               "env_steps_per_s": round(watcher.steps_per_s(), 2),
               "network_bytes_per_step": round(figures["network_bytes_per_step"], 1),
               "raw_images_to_network_ratio": round(figures["raw_images_to_network_ratio"], 2),
               "restarts": {r.name: r.restarts for r in roles}, "run_dir": str(folder),
               "final_eval": history[-1] if history else None, "eval": history}
    if supervisor.failed:
        summary["failure"] = supervisor.failed
    (folder / "report" / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    plot_learning_curve(folder / "episodes.csv", folder / "report" / "learning_curve.png", evaluations=history)
    with contextlib.suppress(OSError):
        print(json.dumps(summary))
    return code


@contextlib.contextmanager
def _logs_above(_live: Live) -> Iterator[None]:
    """Log lines go through the live display's console (printed above it), never across it."""
    handlers = [h for h in logging.getLogger().handlers
                if isinstance(h, logging.StreamHandler) and h.stream in (sys.__stderr__, sys.__stdout__)]
    previous = [h.stream for h in handlers]
    for handler in handlers:
        handler.setStream(sys.stderr)  # while the display is live, sys.stderr prints above it
    try:
        yield
    finally:
        for handler, stream in zip(handlers, previous, strict=True):
            handler.setStream(stream)


def plot_learning_curve(episodes_csv: Path, path: Path, window: int = 20,
                        evaluations: list[dict] | None = None) -> None:
    """Success rate and return per episode (moving average) against env steps, with the evaluations
    (deterministic policy, fixed seeds; 95% Wilson intervals) where there are any."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(episodes_csv) as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return
    steps = [int(r["env_step"]) for r in rows]
    returns = [float(r["return"]) for r in rows]
    success = [float(r["success"]) for r in rows]

    def moving(xs: list[float]) -> list[float]:
        return [sum(xs[max(0, i - window + 1): i + 1]) / (i + 1 - max(0, i - window + 1)) for i in range(len(xs))]

    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    ax1.plot(steps, moving(success), label=f"training episodes (last {window})")
    ax1.set_ylabel("success")
    ax1.set_ylim(-0.05, 1.05)
    ax2.plot(steps, moving(returns), label=f"training episodes (last {window})")
    _plot_evaluations(ax1, ax2, evaluations or [])
    ax2.set_ylabel("episode return")
    ax2.set_xlabel("env steps")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_evaluations(ax1: object, ax2: object, evaluations: list[dict]) -> None:
    if not evaluations:
        return
    x = [e["env_step"] for e in evaluations]
    for prefix, colour, label in (("eval", "C1", "evaluation"),
                                  ("eval_zero_messages", "C2", "evaluation, messages zeroed")):
        rate = [e.get(f"{prefix}/success_rate") for e in evaluations]
        if all(r is not None for r in rate):
            low = [r - e[f"{prefix}/success_rate_ci95_low"] for r, e in zip(rate, evaluations, strict=True)]
            high = [e[f"{prefix}/success_rate_ci95_high"] - r for r, e in zip(rate, evaluations, strict=True)]
            ax1.errorbar(x, rate, yerr=[low, high], fmt="o-", color=colour, ms=4, capsize=3, label=label)
        ret = [e.get(f"{prefix}/mean_return") for e in evaluations]
        if all(r is not None for r in ret):
            ax2.plot(x, ret, "o-", color=colour, ms=4, label=label)
    ax1.legend(fontsize=8)
    ax2.legend(fontsize=8)


COMMAND = Command(config=Config, run=run, preset_section=("train",), resolve=resolve, not_used=NOT_USED)
"""What `l2c up` is to the CLI."""
