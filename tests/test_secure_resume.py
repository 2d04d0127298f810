"""Certificates end with the start of the run that issued them (issue 31, finding 6): ``l2c up --resume`` makes
a new CA, so a certificate taken from the run before the resume cannot join the resumed run."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from deploy.orchestrate.role_plan import role_buses
from deploy.orchestrate.up_config import UpConfig
from protocol.bus import BusConfig, Liveliness, declare_alive, open_session
from protocol.keys import Role
from protocol.ports import free_port

RUN = "resumetest"
pytestmark = pytest.mark.timeout(60)


def stolen_copy(secure: Path, identity: str, into: Path) -> Path:
    """What an attacker keeps of ``identity``'s files: its certificate, key and Zenoh config, pointed at copies."""
    into.mkdir()
    config = json.loads((secure / f"{identity}.json5").read_text())
    tls = config["transport"]["link"]["tls"]
    for name in ("listen_private_key", "listen_certificate", "connect_private_key", "connect_certificate"):
        tls[name] = str(shutil.copy(tls[name], into / Path(tls[name]).name))
    path = into / f"{identity}.json5"
    path.write_text(json.dumps(config))
    return path


def test_a_certificate_from_before_a_resume_cannot_join_the_resumed_run(tmp_path: Path) -> None:
    config = UpConfig(run=RUN, secure=True, port=free_port())
    role_buses(config, tmp_path)  # the run's first start writes runs/<run>/secure/
    secure = tmp_path / "secure"
    first_ca = (secure / "ca.pem").read_bytes()
    stolen = stolen_copy(secure, "uav1", tmp_path / "stolen")
    buses = role_buses(UpConfig(run=RUN, secure=True, port=config.port, resume=True), tmp_path)  # the resume
    assert (secure / "ca.pem").read_bytes() != first_ca, "a resumed run must have a new CA"
    assert not (secure / "ca.key").exists(), "nothing may issue certificates under the run's CA afterwards"
    # The stale certificate gets the resumed run's own CA to check the hub with: only the hub's check of it counts.
    config_of_stale = json.loads(stolen.read_text())
    config_of_stale["transport"]["link"]["tls"]["root_ca_certificate"] = str(secure / "ca.pem")
    stolen.write_text(json.dumps(config_of_stale))
    hub = buses["sim"].listen[0]
    with open_session(buses["sim"]) as sim, \
            open_session(BusConfig(listen=[], connect=[hub], zenoh_config_file=str(stolen))) as stale, \
            open_session(BusConfig(listen=[], connect=[hub],
                                   zenoh_config_file=buses["agent-uav2"].zenoh_config_file)) as uav2:
        watch = Liveliness(sim, RUN)
        tokens = [declare_alive(stale, RUN, Role.AGENT, "uav1"), declare_alive(uav2, RUN, Role.AGENT, "uav2")]
        try:
            assert watch.wait_for({(Role.AGENT, "uav2")}, timeout=20), "a certificate of the resumed run must join"
            assert not watch.wait_for({(Role.AGENT, "uav1")}, timeout=2.0), \
                "a certificate issued before the resume joined the resumed run"
        finally:
            for token in tokens:
                token.undeclare()
            watch.undeclare()
