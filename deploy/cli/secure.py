"""``l2c secure --run r1 --out certs/``: the certificates and Zenoh configs of a ``--secure`` run, for roles
started by hand (``l2c up --secure`` makes the same in its run folder).

Each role then joins with its own file and TLS endpoints, e.g.
``l2c sim --run r1 --bus-listen tls/127.0.0.1:7447 --bus-zenoh-config-file certs/sim.json5`` and
``l2c agent --run r1 --id uav1 --bus-connect tls/127.0.0.1:7447 --bus-listen tls/127.0.0.1:0
--bus-zenoh-config-file certs/uav1.json5``. Copy to each host only its own ``<identity>.{pem,key,json5}``
and ``ca.pem``. Every call makes a new CA (its private key is never written) and re-issues every certificate:
the files of an earlier call no longer join, so hand every host its new ones.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from deploy.cli.command import Command
from deploy.orchestrate.secure import identities, make_credentials
from protocol import keys


@dataclass
class SecureConfig:
    """Per-run certificates (mTLS) and access-control configs for every role."""

    run: str = "local"
    """Run id: the access-control rules cover this run's keys only."""
    team: list[str] = field(default_factory=lambda: ["uav1", "uav2"])
    """Agent ids (each gets its own certificate): uav1 .. uav(K+M) for a team of K seekers and M observers."""
    out: str = "secure"
    """Folder for ca.pem, <identity>.pem/.key/.json5 (what an earlier call wrote there is replaced, its CA too)."""

    def __post_init__(self) -> None:
        keys.check_name("run", self.run)
        for agent in self.team:
            keys.check_name("team agent id", agent)


def run(config: SecureConfig) -> int:
    folder = make_credentials(config.out, config.run, config.team)
    for identity in identities(config.team):
        print(f"{identity}: --bus-zenoh-config-file {folder / (identity + '.json5')}")
    return 0


COMMAND = Command(config=SecureConfig, run=run)
"""What `l2c secure` is to the CLI."""
