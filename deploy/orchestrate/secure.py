"""``--secure``: per-run certificates (mTLS between roles) and a Zenoh access-control config per role.

``make_credentials(folder, run, team)`` writes into ``folder``:

- ``ca.pem``: a certificate authority made for this start of the run only: every call makes a new one and
  re-issues every certificate from it, so ``l2c up --resume`` (which calls it again) leaves every earlier
  certificate, a stolen one too, unable to join. Its private key is never written: nothing can issue another
  certificate under it once the call returns (and an older run's ``ca.key`` is deleted);
- ``<identity>.pem`` / ``<identity>.key``: one certificate per role instance, whose common name
  is its identity (``sim``, ``critic``, ``supervisor``, ``monitor`` and each agent id);
- ``<identity>.json5``: that role's Zenoh config: TLS only, mutual authentication against the
  run's CA, and the run's access-control rules.

What the rules say (every role holds them, and a Zenoh ACL binds only the traffic through the
node that holds it, so each receiver checks what reaches it): a role may publish, answer
queries and declare liveliness tokens only on its own keys (the simulator on ``sim/**``, agent
``uav1`` on ``agent/uav1/**``, the critic on ``critic/**``), and subscribe and query only
what it needs. The sender is known from its certificate, so the key is the proof of identity
that ``protocol.trust`` takes it for. Rollout groups: every per-group key it may subscribe to or
query is granted for every group (``<key>/g<k>``, ``_grouped``); the groups' simulators share the
``sim`` certificate, so one simulator could publish another group's keys (each is as trusted as
the simulator of a one-group run).
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import os
from pathlib import Path
from typing import TYPE_CHECKING

from protocol import keys

if TYPE_CHECKING:  # imported where certificates are made: l2c up without --secure never loads it (~13 MB)
    from cryptography import x509
    from cryptography.hazmat.primitives.asymmetric import ec

SUPERVISOR = "supervisor"
MONITOR = "monitor"
"""``l2c bw``: may listen to every data key of the run, publish nothing."""

ALL_MESSAGES = ["put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
                "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"]


def identities(team: list[str]) -> list[str]:
    return ["sim", "critic", SUPERVISOR, MONITOR, *team]


def _grouped(key_exprs: list[str]) -> list[str]:
    """``key_exprs`` and their rollout groups' keys (``protocol.keys``: one more chunk, ``g<k>``)."""
    return [*key_exprs, *(f"{k}/*" for k in key_exprs if not k.endswith("**"))]  # ``**`` covers them already


def _grants(run: str, identity: str, team: list[str]) -> dict[str, list[str]]:
    """What ``identity`` may do, message kind -> key expressions (what others accept from it)."""
    grants = _grants_of_group_0(run, identity, team)
    for kind in ("declare_subscriber", "query"):
        if kind in grants:
            grants[kind] = _grouped(grants[kind])
    return grants


def _grants_of_group_0(run: str, identity: str, team: list[str]) -> dict[str, list[str]]:
    p, alive = f"{keys.PREFIX}/{run}", f"{keys.ALIVE_PREFIX}/{run}/alive"
    watch = {"declare_liveliness_subscriber": [f"{alive}/**"], "liveliness_query": [f"{alive}/**"]}
    if identity == "sim":
        return {"put": [f"{p}/sim/**"], "declare_queryable": [f"{p}/sim/**"], "reply": [f"{p}/sim/**"],
                "declare_subscriber": [f"{p}/agent/*/command"], "liveliness_token": [f"{alive}/sim/**"], **watch}
    if identity == "critic":
        return {"put": [f"{p}/critic/**"],
                "declare_subscriber": [f"{p}/agent/*/observation", f"{p}/sim/env/outcome", f"{p}/agent/*/batch_reply",
                                       f"{p}/agent/*/weights_wanted"],
                "query": [*(f"{p}/agent/{a}/spec" for a in team), f"{p}/sim/*/spaces"],
                "liveliness_token": [f"{alive}/critic/**"], **watch}
    if identity == SUPERVISOR:
        return {"declare_subscriber": [f"{p}/sim/env/outcome", f"{p}/sim/env/metrics", f"{p}/agent/*/metrics",
                                       f"{p}/critic/main/metrics", f"{p}/sim/env/traffic", f"{p}/agent/*/traffic",
                                       f"{p}/critic/main/traffic"],
                "liveliness_token": [f"{alive}/supervisor/**"], **watch}
    if identity == MONITOR:
        return {"declare_subscriber": [f"{p}/**"], **watch}
    a = identity  # an agent
    return {"put": [f"{p}/agent/{a}/**"], "declare_queryable": [f"{p}/agent/{a}/**"], "reply": [f"{p}/agent/{a}/**"],
            "declare_subscriber": [f"{p}/sim/{a}/state", f"{p}/sim/{a}/image", f"{p}/sim/env/outcome",
                                   f"{p}/agent/*/message", f"{p}/critic/{a}/batch_request",
                                   f"{p}/critic/{a}/q_gradient", f"{p}/critic/{a}/actor_weights",
                                   f"{p}/critic/main/progress"],
            "query": [f"{p}/sim/{a}/spaces"], "liveliness_token": [f"{alive}/agent/{a}"], **watch}


def access_control(run: str, team: list[str]) -> dict:
    """The run's ACL: ingress from each certificate only for what it is granted; egress of the run's keys to all."""
    everyone = identities(team)
    rules, policies = [], []
    egress = {"id": "egress", "messages": ALL_MESSAGES, "flows": ["egress"], "permission": "allow",
              "key_exprs": [f"{keys.PREFIX}/{run}/**", f"{keys.ALIVE_PREFIX}/{run}/**"]}
    rules.append(egress)
    for identity in everyone:
        ids = []
        for n, (message, key_exprs) in enumerate(_grants(run, identity, team).items()):
            rule_id = f"{identity}-{n}"
            rules.append({"id": rule_id, "messages": [message], "flows": ["ingress"], "permission": "allow",
                          "key_exprs": key_exprs})
            ids.append(rule_id)
        policies.append({"id": f"p-{identity}", "rules": [*ids, "egress"], "subjects": [identity]})
    subjects = [{"id": identity, "cert_common_names": [identity]} for identity in everyone]
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def _name(common_name: str) -> x509.Name:
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name),
                      x509.NameAttribute(NameOID.ORGANIZATION_NAME, "learn2comm run")])


def _write_private(path: Path, data: bytes) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def make_credentials(folder: str | Path, run: str, team: list[str], days: int = 365) -> Path:
    """A new CA and one certificate + Zenoh config per identity of the run, in ``folder``, replacing what an
    earlier call wrote there (the certificates of an earlier start no longer join)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    os.chmod(folder, 0o700)
    (folder / "ca.key").unlink(missing_ok=True)  # written by runs before the CA became one per start
    now = datetime.datetime.now(datetime.UTC)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_cert = (x509.CertificateBuilder().subject_name(_name(f"l2c-{run}-ca")).issuer_name(_name(f"l2c-{run}-ca"))
               .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
               .not_valid_before(now - datetime.timedelta(minutes=5))
               .not_valid_after(now + datetime.timedelta(days=days))
               .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
               .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                            content_commitment=False, key_encipherment=False,
                                            data_encipherment=False, key_agreement=False, encipher_only=False,
                                            decipher_only=False), critical=True)
               .sign(ca_key, hashes.SHA256()))
    (folder / "ca.pem").write_bytes(ca_cert.public_bytes(serialization.Encoding.PEM))
    acl = access_control(run, team)
    for identity in identities(team):
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (x509.CertificateBuilder().subject_name(_name(identity)).issuer_name(ca_cert.subject)
                .public_key(key.public_key()).serial_number(x509.random_serial_number())
                .not_valid_before(now - datetime.timedelta(minutes=5))
                .not_valid_after(now + datetime.timedelta(days=days))
                .add_extension(x509.SubjectAlternativeName([x509.DNSName("localhost"), x509.DNSName(identity),
                                                            x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]),
                               critical=False)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                      ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
                .sign(ca_key, hashes.SHA256()))
        _write_private(folder / f"{identity}.key", _key_pem(key))
        (folder / f"{identity}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        config = zenoh_config(folder, identity, acl)
        (folder / f"{identity}.json5").write_text(json.dumps(config, indent=2) + "\n")
    return folder


def zenoh_config(folder: Path, identity: str, acl: dict) -> dict:
    """One role's Zenoh config: TLS links only, mutual authentication against the run's CA, the run's ACL."""
    pem, key, ca = (str((folder / name).resolve()) for name in (f"{identity}.pem", f"{identity}.key", "ca.pem"))
    tls = {"root_ca_certificate": ca, "enable_mtls": True, "listen_private_key": key, "listen_certificate": pem,
           "connect_private_key": key, "connect_certificate": pem, "verify_name_on_connect": False}
    return {"transport": {"link": {"protocols": ["tls"], "tls": tls}}, "access_control": acl}


def config_path(folder: str | Path, identity: str) -> str:
    return str(Path(folder) / f"{identity}.json5")
