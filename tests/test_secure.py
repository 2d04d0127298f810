"""``--secure`` on real loopback Zenoh: without the run's certificate a session cannot join, and a role
that publishes on another role's key (or declares its liveliness token) is not heard."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from deploy.orchestrate.role_plan import role_buses
from deploy.orchestrate.secure import config_path, make_credentials
from deploy.orchestrate.up_config import UpConfig
from protocol import keys
from protocol.bus import BadInputLog, BusConfig, Inbox, Liveliness, MeteredPublisher, declare_alive, open_session
from protocol.keys import Role
from protocol.ports import free_port
from protocol.schemas import CommandMessage

RUN = "sectest"
TEAM = ["uav1", "uav2"]
pytestmark = pytest.mark.timeout(120)


def command(sender: str, value: float) -> CommandMessage:
    return CommandMessage(run=RUN, sender=sender, episode=0, step=0, command=np.full(2, value, np.float32))


def role_bus(folder: Path, identity: str, hub: str, listen: bool = True) -> BusConfig:
    return BusConfig(listen=["tls/127.0.0.1:0"] if listen else [], connect=[hub],
                     zenoh_config_file=config_path(folder, identity))


def stranger(connect: str, **tls: str) -> zenoh.Session:
    config = zenoh.Config()
    config.insert_json5("listen/endpoints", "[]")
    config.insert_json5("connect/endpoints", json.dumps([connect]))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("connect/timeout_ms", "1000")
    for name, value in tls.items():
        config.insert_json5(f"transport/link/tls/{name}", json.dumps(value))
    return zenoh.open(config)


def test_secure_run_refuses_strangers_and_impersonation(tmp_path: Path) -> None:
    folder = make_credentials(tmp_path / "secure", RUN, TEAM)
    other_run = make_credentials(tmp_path / "other", "other", TEAM)  # a real certificate, of another run's CA
    port = free_port()
    hub = f"tls/127.0.0.1:{port}"
    bad = BadInputLog("sim")
    with open_session(BusConfig(listen=[hub], zenoh_config_file=config_path(folder, "sim"))) as sim, \
            open_session(role_bus(folder, "uav1", hub)) as uav1, open_session(role_bus(folder, "uav2", hub)) as uav2:
        commands = Inbox(sim, keys.stream_wildcard(RUN, keys.COMMAND), CommandMessage, bad, RUN)
        sim_token = declare_alive(sim, RUN, Role.SIM, keys.ENV_ID)
        watcher = Liveliness(uav1, RUN)
        assert watcher.wait_for({(Role.SIM, keys.ENV_ID)}, timeout=20), "a role with its certificate must join"
        own = MeteredPublisher(uav1, keys.data_key(RUN, keys.COMMAND, "uav1"))
        assert own.wait_matched(20)
        # uav2 publishes on uav1's key (with uav1 in the sender field) and declares the simulator's token.
        forged = MeteredPublisher(uav2, keys.data_key(RUN, keys.COMMAND, "uav1"))
        impostor_token = declare_alive(uav2, RUN, Role.SIM, "impostor")
        sessions = [stranger(f"tcp/127.0.0.1:{port}"),  # no TLS at all
                    stranger(hub, root_ca_certificate=str(folder / "ca.pem"), verify_name_on_connect=False),  # no cert
                    stranger(hub, root_ca_certificate=str(other_run / "ca.pem"), verify_name_on_connect=False,
                             connect_certificate=str(other_run / "uav1.pem"),
                             connect_private_key=str(other_run / "uav1.key"))]  # another run's certificate
        try:
            for session in sessions:
                session.put(keys.data_key(RUN, keys.COMMAND, "uav1"), b"stranger")
                watch = Liveliness(session, RUN)
                assert not watch.wait_for({(Role.SIM, keys.ENV_ID)}, timeout=1.0), "a stranger saw the run's roles"
                watch.undeclare()
            forged.put(command("uav1", -1.0))
            own_uav2 = MeteredPublisher(uav2, keys.data_key(RUN, keys.COMMAND, "uav2"))
            own_uav2.wait_matched(20)
            own_uav2.put(command("uav2", 0.5))
            own.put(command("uav1", 1.0))
            heard = []
            deadline = time.monotonic() + 20
            while len(heard) < 2 and time.monotonic() < deadline:
                got = commands.get(timeout=0.5)
                if got is not None:
                    heard.append((got.key.split("/")[3], float(got.message.command[0])))
            heard += [(g.key.split("/")[3], float(g.message.command[0])) for g in commands.wait_quiet(1.0)]
            assert sorted(heard) == [("uav1", 1.0), ("uav2", 0.5)]  # neither the forgery nor the strangers
            assert bad.total == 0  # denied by the access control, before any node sees it
            assert (Role.SIM, "impostor") not in watcher.alive()
        finally:
            for session in sessions:
                session.close()
            for thing in (commands, watcher, own, forged):
                thing.undeclare()
            impostor_token.undeclare()
            sim_token.undeclare()


def test_up_secure_gives_every_role_tls_and_its_own_certificate(tmp_path: Path) -> None:
    buses = role_buses(UpConfig(run=RUN, secure=True, port=7555), tmp_path)
    assert buses["sim"].listen == ["tls/127.0.0.1:7555"]
    assert buses["agent-uav1"].connect == ["tls/127.0.0.1:7555"] and buses["agent-uav1"].listen == ["tls/127.0.0.1:0"]
    config = json.loads(Path(buses["agent-uav1"].zenoh_config_file).read_text())
    assert config["transport"]["link"]["protocols"] == ["tls"]
    assert config["transport"]["link"]["tls"]["connect_certificate"].endswith("uav1.pem")
    assert (tmp_path / "secure" / "uav1.key").stat().st_mode & 0o077 == 0  # private keys are private
    with pytest.raises(ValueError, match="exclude each other"):
        UpConfig(run=RUN, secure=True, bus=BusConfig(zenoh_config_file=str(tmp_path / "secure" / "sim.json5")))


def test_up_secure_gives_every_group_simulator_the_simulators_certificate(tmp_path: Path) -> None:
    """Group simulators are the role ``sim`` (one identity: the access control lets it publish every group's
    keys); they connect to the hub like every other role. Checked end to end by hand: ``l2c up --groups 2
    --secure`` stores both groups' transitions and refuses nothing."""
    buses = role_buses(UpConfig(run=RUN, secure=True, port=7555, groups=2), tmp_path)
    assert buses["sim-g1"].zenoh_config_file == buses["sim"].zenoh_config_file
    assert buses["sim-g1"].connect == ["tls/127.0.0.1:7555"] and buses["sim-g1"].listen == ["tls/127.0.0.1:0"]
