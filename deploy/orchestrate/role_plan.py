"""Who runs in an ``l2c up`` run and how each joins the bus: the roles' configs (saved under roles/) and their
child processes."""

from __future__ import annotations

import dataclasses
import logging
import sys
from dataclasses import dataclass
from pathlib import Path

from deploy.build.role_config import AgentRunConfig, CriticRunConfig, RoleConfig
from deploy.config import save
from deploy.orchestrate.secure import SUPERVISOR, config_path, make_credentials
from deploy.orchestrate.supervisor import RoleProcess
from deploy.orchestrate.up_config import UpConfig
from protocol.bus import BusConfig
from simulator.node_config import SimNodeConfig

log = logging.getLogger("l2c.up")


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


@dataclass
class RolePlan:
    """Every role's config, and the bus the supervisor itself joins."""

    roles: dict[str, RoleConfig | SimNodeConfig]
    """Role name (sim, sim-g1, critic, agent-<id>) -> its config, in start order."""
    supervisor_bus: BusConfig


def role_configs(config: UpConfig, folder: Path) -> RolePlan:
    """What every role of the run gets: its bus, the run's learning settings, the simulators' task."""
    buses = role_buses(config, folder)
    if config.sim.seed != config.train.seed:
        log.warning("sim.seed %d replaced by train.seed %d: the simulator's episodes follow the run's seed",
                    config.sim.seed, config.train.seed)
    sim = dataclasses.replace(config.sim, seed=config.train.seed)  # episodes seeded as l2c train seeds them
    common = dict(run=config.run, team=config.team, lockstep=config.lockstep, run_dir=str(folder),
                  checkpoint_every=config.checkpoint_every, train=config.train, timeout_s=config.timeout_s,
                  groups=config.groups)
    roles: dict[str, RoleConfig | SimNodeConfig] = {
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
    return RolePlan(roles, buses["supervisor"])


def role_processes(plan: RolePlan, folder: Path) -> list[RoleProcess]:
    """Each role as a child process: its config saved under roles/, started as ``l2c <command> --config`` with its
    own log under logs/."""
    processes = []
    for name, role_config in plan.roles.items():
        path = save(role_config, folder / "roles" / f"{name}.toml")
        command = name.split("-")[0]
        processes.append(RoleProcess(name, [sys.executable, "-m", "deploy.cli", command, "--config", str(path)],
                                     folder / "logs" / f"{name}.log"))
    return processes
