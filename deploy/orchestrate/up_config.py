"""``l2c up``'s config: the whole run on this machine (simulators, one process per agent, critic, supervisor), and
its policy: what ``--resume`` reads from the run's saved config and what it lets the flags change (``resolve``), and
why a run cannot start (``refusal_to_start``)."""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path

from deploy.build.learn_config import LearnConfig, check_reward_split, split_saved
from deploy.build.role_config import RoleConfig, refuse_serial_only
from deploy.config import build, load_toml
from protocol import keys
from protocol.bus import BusConfig
from simulator.config import SimConfig, saved_task


def _up_bus() -> BusConfig:
    return BusConfig(listen=["tcp/127.0.0.1:0"], connect=[])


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
    team: list[str] = field(default_factory=list)
    """Agent ids, in the critic's order; must be the simulator's agents (empty: the simulator's, in its order:
    the --sim-seekers uav1 .. uavK, then the --sim-observers; uav1 uav2 by default)."""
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
    """Episodes of each evaluation (fixed seeds, disjoint from training's; --eval-seed picks the set, >= 1)."""
    eval_seed: int = 1_000_000
    """First index of the evaluation set (odd reset seeds, disjoint from every training episode's), as l2c train's
    --eval-seed."""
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
    train: LearnConfig = field(default_factory=LearnConfig)
    """Learning settings shared by the agents and the critic."""
    critic_torch_threads: int = 0
    """torch threads of the critic process alone (0: train.torch_threads, as every role). With the actors trained at
    the critic (train.actors_learn_at = critic) nearly all the learning is the critic's: it may use a core the other
    roles leave idle."""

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
        if not self.team:
            self.team = list(self.sim.agent_names)
        RoleConfig(run=self.run, team=self.team)  # same checks as the roles will make
        agents = list(self.sim.agent_names)
        if sorted(self.team) != sorted(agents):  # otherwise the roles would wait for each other for ever
            raise ValueError(f"team {self.team} must list the simulator's agents {agents} (in any order; "
                             f"--sim-seekers {self.sim.seekers} --sim-observers {self.sim.observers})")
        check_reward_split(self.train, self.sim.reward_split)
        if self.secure and self.bus.zenoh_config_file:
            raise ValueError("secure and bus.zenoh_config_file exclude each other: --secure writes each role's "
                             "Zenoh config itself")


def saved_up_config(path: Path) -> UpConfig:
    """A run folder's config.toml. Runs written before the learning settings were split from the serial run's kept
    l2c train's fields in [train] too: those are dropped (l2c up never read them), and its train.eval_seed is
    the run's eval_seed. A task field the run predates gets the value it trained with (``saved_task``)."""
    values = load_toml(path)
    learning, serial_only = split_saved(values.get("train", {}))
    if "eval_seed" in serial_only:
        values.setdefault("eval_seed", serial_only["eval_seed"])
    return build(UpConfig, {**values, "sim": saved_task(values.get("sim", {})), "train": learning})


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
    saved = saved_up_config(saved_path)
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


def refusal_to_start(config: UpConfig, folder: Path) -> str | None:
    """Why the run cannot start, in one line (rather than roles that fail one by one), or None."""
    if folder.exists() and any(folder.iterdir()) and not config.resume:
        return f"run folder {folder} exists: add --resume to continue it from its checkpoints, or choose another --run"
    if config.resume and not (folder / "config.toml").exists():
        return f"--resume: there is no run to continue in {folder}; leave out --resume to start it"
    if config.train.device != "cpu":  # only a GPU needs torch asked, which would cost the supervisor its import
        from common.device import DeviceUnavailable, resolve_device

        try:
            resolve_device(config.train.device, "--train-device")
        except DeviceUnavailable as err:
            return str(err)
    return None
