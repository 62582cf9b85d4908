"""A secured bus: a run's certificate authority, one certificate per service and
per router, Zenoh TLS with mutual authentication, and per-service access control.

A real CAN bus lets any node send any identifier; the emulated one need not.
Each process proves who it is with a certificate whose common name is its
service name (``drive1``, ``controller``, ...), signed by the run's CA. The
routers refuse a link without such a certificate, and their access-control
rules, keyed on that name, let a service put only its own keys and subscribe
only to what it reads (:func:`service_access`). ``observer`` may subscribe to
everything and put nothing, for ``can.logger``, ``can.viewer`` and other tools.

Peer-to-peer links bypass the routers, hence their rules: a secured run uses
client sessions behind routers only.
"""

from __future__ import annotations

import argparse
import datetime
import ipaddress
import json
import os
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from bus_schemas import drive_profile, keys

CA_NAME = "ca"
OBSERVER = "observer"
#: A router's certificate is named ``router-<host>``; routers may forward everything.
ROUTER_PREFIX = "router-"
CERT_VALID_DAYS = 365
#: The identifiers a drive sends: EMCY, TPDO1, TPDO2, SDO response, heartbeat.
DRIVE_SENDS = (
    drive_profile.emcy_id,
    drive_profile.tpdo_id,
    lambda n: drive_profile.tpdo_id(n, 2),
    drive_profile.sdo_tx_id,
    drive_profile.heartbeat_id,
)


class SecurityError(ValueError):
    """Certificates that cannot be made or used."""


@dataclass(frozen=True)
class Identity:
    """The files a process presents on a TLS link: the run CA, its certificate, its key."""

    ca: Path
    certificate: Path
    key: Path

    @classmethod
    def load(cls, cert_dir: str | Path, name: str) -> Identity:
        d = Path(cert_dir)
        ident = cls(d / f"{CA_NAME}.pem", d / f"{name}.pem", d / f"{name}.key")
        missing = [str(p) for p in (ident.ca, ident.certificate, ident.key) if not p.is_file()]
        if missing:
            raise SecurityError(
                f"no certificate for {name!r} in {d}: missing {', '.join(missing)} "
                "(make them with ops/make_certs.sh DIR)"
            )
        return ident

    def tls_link(self, listening: bool) -> dict:
        """The ``transport/link/tls`` section of a Zenoh config: mutual TLS, this
        identity on the links it opens and, for a router, on those it accepts."""
        tls = {
            "root_ca_certificate": str(self.ca),
            "enable_mtls": True,
            "connect_private_key": str(self.key),
            "connect_certificate": str(self.certificate),
        }
        if listening:
            tls["listen_private_key"] = str(self.key)
            tls["listen_certificate"] = str(self.certificate)
        return tls


@dataclass(frozen=True)
class Access:
    """What one service may do on the bus, as key expressions."""

    put: tuple[str, ...] = ()
    subscribe: tuple[str, ...] = ()
    query: tuple[str, ...] = ()  # sends queries and gets their replies
    answer: tuple[str, ...] = ()  # declares a queryable and replies


def service_access(channel: str = "can0") -> dict[str, Access]:
    """The access of every service of a run, from the keys it puts and reads."""

    def can(*ids: int) -> tuple[str, ...]:
        return tuple(keys.can_frame(channel, i) for i in ids)

    def own(name: str) -> tuple[str, ...]:
        return (keys.health(name), keys.clock_done(name), f"{keys.clock_done(name)}/**")

    nodes = drive_profile.DRIVE_NODE_IDS
    master_heartbeat = drive_profile.heartbeat_id(drive_profile.MASTER_NODE_ID)
    table = {
        "vessel": Access(put=own("vessel"), answer=(keys.vessel_motion(),)),
        "plant": Access(
            put=(*own("plant"), keys.plant_truth(), keys.clock_tick()),
            subscribe=(keys.drive_torque_all(), keys.rack_torque_all()),
            query=(keys.vessel_motion(),),
        ),
        "ins": Access(
            put=(*own("ins"), keys.mavlink_bytes("ins"), keys.fault_event()),
            # A MAVLink link is two-way: the INS end listens on it too. Its clock:
            # the controller's opened steps in lockstep, the plant's ticks in real
            # time. It is on no CAN bus.
            subscribe=(keys.clock_open("ins"), keys.clock_tick(), keys.mavlink_bytes("ins")),
            query=(keys.vessel_motion(),),
        ),
        "controller": Access(
            put=(
                *own("controller"),
                *can(drive_profile.NMT_ID, drive_profile.SYNC_ID, master_heartbeat),
                *can(*(drive_profile.rpdo_id(n) for n in nodes)),
                *can(*(drive_profile.sdo_rx_id(n) for n in nodes)),
                keys.controller_telemetry(),
                keys.clock_open("ins"),
                keys.fault_event(),
            ),
            subscribe=(
                *can(*(f(n) for n in nodes for f in DRIVE_SENDS)),
                keys.mavlink_bytes("ins"),
                keys.clock_tick(),
                keys.clock_done_all(),
                f"{keys.clock_done_all()}/**",
                keys.drive_torque_all(),
                keys.rack_torque_all(),
            ),
        ),
        "recorder": Access(put=(keys.health("recorder"),), subscribe=(keys.ALL,)),
        "start_all": Access(put=(keys.fault_event(),), subscribe=(keys.health_all(),)),
        OBSERVER: Access(subscribe=(keys.ALL,)),
    }
    for n in nodes:
        table[f"drive{n}"] = Access(
            # This node's own identifiers only: a real CAN bus cannot enforce that.
            put=(
                *own(f"drive{n}"),
                *can(*(f(n) for f in DRIVE_SENDS)),
                keys.drive_torque(n),
                keys.fault_event(),
            ),
            subscribe=(
                *can(
                    drive_profile.NMT_ID,
                    drive_profile.SYNC_ID,
                    drive_profile.rpdo_id(n),
                    drive_profile.sdo_rx_id(n),
                    master_heartbeat,
                ),
                keys.plant_truth(),
                keys.clock_done_all(),
                f"{keys.clock_done_all()}/**",
            ),
        )
    # A rack of the three drives in one process (--drives rack) may do what each may.
    drives = [table[f"drive{n}"] for n in nodes]
    table["drives"] = Access(
        put=tuple(
            dict.fromkeys(
                (*own("drives"), keys.rack_torque("drives"), *(k for a in drives for k in a.put))
            )
        ),
        subscribe=tuple(dict.fromkeys(k for a in drives for k in a.subscribe)),
    )
    return table


def access_control(access: dict[str, Access], routers: Iterable[str]) -> dict:
    """The ``access_control`` section of a router's config: deny by default, then per
    service the rules of :func:`service_access`, keyed on certificate common names.

    Flows are as the router sees them: a client's put or subscription comes in
    (ingress); the samples it receives go out (egress)."""
    rules, subjects, policies = [], [], []

    def rule(rule_id: str, messages: list[str], flows: list[str], key_exprs) -> str:
        rules.append(
            {
                "id": rule_id,
                "messages": messages,
                "flows": flows,
                "permission": "allow",
                "key_exprs": list(key_exprs),
            }
        )
        return rule_id

    # Every client learns which subscriptions and queryables exist (a declared
    # publisher sends only where it knows of a subscriber): they are declared under
    # wildcards (isp/v1/health/*, isp/v1/**), which no narrower rule would cover.
    discovery = rule(
        "discovery", ["declare_subscriber", "declare_queryable"], ["egress"], [keys.ALL]
    )
    # Who is alive and ready is no secret: anyone may watch the liveliness tokens;
    # each service declares its own only.
    liveliness = rule(
        "liveliness-out",
        ["liveliness_token", "declare_liveliness_subscriber", "liveliness_query"],
        ["egress"],
        [keys.alive_all(), keys.ready_all()],
    )
    watch = rule(
        "liveliness-watch",
        ["declare_liveliness_subscriber", "liveliness_query"],
        ["ingress"],
        [keys.alive_all(), keys.ready_all()],
    )
    for name, a in sorted(access.items()):
        alive = rule(
            f"{name}-alive",
            ["liveliness_token"],
            ["ingress"],
            [keys.alive(name), keys.ready(name)],
        )
        ids = [discovery, liveliness, watch, alive]
        if a.put:
            ids.append(rule(f"{name}-put", ["put", "delete"], ["ingress"], a.put))
        if a.subscribe:
            ids.append(rule(f"{name}-sub", ["declare_subscriber"], ["ingress"], a.subscribe))
            ids.append(rule(f"{name}-recv", ["put", "delete"], ["egress"], a.subscribe))
        if a.query:
            ids.append(rule(f"{name}-query", ["query"], ["ingress"], a.query))
            ids.append(rule(f"{name}-replies", ["reply"], ["egress"], a.query))
        if a.answer:
            ids.append(rule(f"{name}-queryable", ["declare_queryable"], ["ingress"], a.answer))
            ids.append(rule(f"{name}-queries", ["query"], ["egress"], a.answer))
            ids.append(rule(f"{name}-reply", ["reply"], ["ingress"], a.answer))
        subjects.append({"id": name, "cert_common_names": [name]})
        policies.append({"rules": ids, "subjects": [name]})
    router_names = sorted(routers)
    if router_names:  # routers forward every message between hosts, both ways
        everything = [
            "put",
            "delete",
            "declare_subscriber",
            "query",
            "reply",
            "declare_queryable",
            "liveliness_token",
            "declare_liveliness_subscriber",
            "liveliness_query",
        ]
        rid = rule("router-forward", everything, ["ingress", "egress"], [keys.ALL])
        subjects.append({"id": "routers", "cert_common_names": router_names})
        policies.append({"rules": [rid], "subjects": ["routers"]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def make_certs(
    out_dir: str | Path,
    names: Iterable[str],
    router_hosts: dict[str, Iterable[str]] | None = None,
    valid_days: int = CERT_VALID_DAYS,
) -> list[Path]:
    """A run CA (``ca.pem``, ``ca.key``) and a certificate and key per name and per
    router, in ``out_dir``; returns the certificate files made.

    ``router_hosts`` maps a host name to the addresses its router listens on: its
    certificate ``router-<host>`` names them (and localhost), so clients can
    verify the router they connect to. Keys are written readable by the owner only.
    """
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    now = datetime.datetime.now(datetime.timezone.utc)
    start, end = now - datetime.timedelta(minutes=5), now + datetime.timedelta(days=valid_days)

    def write_key(key, path: Path) -> None:
        pem = key.private_bytes(
            serialization.Encoding.PEM,
            serialization.PrivateFormat.PKCS8,
            serialization.NoEncryption(),
        )
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "wb") as f:
            f.write(pem)

    def subject(cn: str):
        return x509.Name(
            [
                x509.NameAttribute(NameOID.ORGANIZATION_NAME, "isp-hil run"),
                x509.NameAttribute(NameOID.COMMON_NAME, cn),
            ]
        )

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_subject = subject("isp-hil run CA")
    ca = (
        x509.CertificateBuilder()
        .subject_name(ca_subject)
        .issuer_name(ca_subject)
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(end)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                key_cert_sign=True,
                crl_sign=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), False)
        .sign(ca_key, hashes.SHA256())
    )
    (out / f"{CA_NAME}.pem").write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    write_key(ca_key, out / f"{CA_NAME}.key")

    wanted: dict[str, list[str]] = {n: [] for n in names}
    for host, addrs in (router_hosts or {}).items():
        wanted[f"{ROUTER_PREFIX}{host}"] = list(addrs)
    made = []
    for cn, addrs in wanted.items():
        if not cn or "/" in cn or cn.startswith("."):
            raise SecurityError(f"bad certificate name {cn!r}")
        alt: list[x509.GeneralName] = [x509.DNSName("localhost")]
        for a in ["127.0.0.1", *addrs]:
            try:
                alt.append(x509.IPAddress(ipaddress.ip_address(a)))
            except ValueError:
                alt.append(x509.DNSName(a))
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (
            x509.CertificateBuilder()
            .subject_name(subject(cn))
            .issuer_name(ca_subject)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(start)
            .not_valid_after(end)
            .add_extension(x509.SubjectAlternativeName(alt), critical=False)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(
                x509.ExtendedKeyUsage(
                    [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
                ),
                critical=False,
            )
            .add_extension(
                x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), False
            )
            .sign(ca_key, hashes.SHA256())
        )
        path = out / f"{cn}.pem"
        path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        write_key(key, out / f"{cn}.key")
        made.append(path)
    return made


def router_names(cert_dir: str | Path) -> list[str]:
    """The routers of a run: the ``router-*`` certificates in its folder."""
    return sorted(p.stem for p in Path(cert_dir).glob(f"{ROUTER_PREFIX}*.pem"))


def run_identities() -> list[str]:
    """Every service name of a run that gets a certificate, the observer included."""
    return sorted(service_access())


def secure_config(conf, identity: Identity, *, listening: bool, access: dict | None = None):
    """Put mutual TLS with ``identity`` (and, on a router, ``access`` rules) into a
    Zenoh config made by :func:`isp_hil.runtime.transport.zenoh_session.zenoh_config`."""
    conf.insert_json5("transport/link/tls", json.dumps(identity.tls_link(listening)))
    if access is not None:
        conf.insert_json5("access_control", json.dumps(access))
    return conf


def certs_main(argv: Sequence[str] | None = None) -> int:
    """``isp-hil certs DIR [--host NAME=ADDR[,ADDR]]...``: a run CA and the certificates
    of every service, the observer and each host's router."""
    parser = argparse.ArgumentParser(
        prog="isp-hil certs",
        description="Make a run CA and one certificate per service, observer and router "
        "(for ops/start_all.sh --secure).",
    )
    parser.add_argument("dir", help="where to write ca.pem and NAME.pem / NAME.key")
    parser.add_argument(
        "--host",
        action="append",
        default=[],
        metavar="NAME=ADDR[,ADDR]",
        help="a host whose router gets a certificate naming these addresses (repeatable; "
        "default: one host, 'local', on 127.0.0.1)",
    )
    args = parser.parse_args(argv)
    hosts: dict[str, list[str]] = {}
    for item in args.host or ["local=127.0.0.1"]:
        name, sep, addrs = item.partition("=")
        if not sep or not name or not addrs:
            parser.error(f"--host wants NAME=ADDR[,ADDR], got {item!r}")
        hosts[name] = [a for a in addrs.split(",") if a]
    try:
        made = make_certs(args.dir, run_identities(), hosts)
    except (SecurityError, OSError) as exc:
        print(f"isp-hil certs: {exc}", file=sys.stderr)
        return 2
    print(f"isp-hil certs: CA and {len(made)} certificates in {args.dir}")
    return 0
