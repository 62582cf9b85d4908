"""The secured bus: run certificates, mutual TLS and per-service access control,
on a real Zenoh router (a Python session in router mode) and real client sessions."""

from __future__ import annotations

import json
import threading
import time

import pytest
import zenoh
from e2e import free_port

from bus_schemas import can_frame, drive_profile, keys, messages
from isp_hil.cli import main as cli_main
from isp_hil.runtime.transport.security import (
    Identity,
    SecurityError,
    access_control,
    make_certs,
    run_identities,
    secure_config,
    service_access,
)

# zenoh_config disables multicast scouting and sets every endpoint explicitly.
from isp_hil.runtime.transport.zenoh_session import zenoh_config


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    d = tmp_path_factory.mktemp("certs")
    assert cli_main(["certs", str(d), "--host", "local=127.0.0.1"]) == 0
    return d


@pytest.fixture(scope="module")
def router(certs):
    """A TLS router on a free loopback port, with the run's access-control rules."""
    endpoint = f"tls/127.0.0.1:{free_port()}"
    conf = zenoh_config("router", listen=[endpoint])
    rules = access_control(service_access(), ["router-local"])
    session = zenoh.open(
        secure_config(conf, Identity.load(certs, "router-local"), listening=True, access=rules)
    )
    yield endpoint
    session.close()


def client(certs, endpoint: str, name: str | None) -> zenoh.Session:
    conf = zenoh_config("client", connect=[endpoint])
    if name is not None:
        secure_config(conf, Identity.load(certs, name), listening=False)
    return zenoh.open(conf)


class Seen:
    """The keys a subscriber received."""

    def __init__(self, session: zenoh.Session, key: str):
        self.keys: list[str] = []
        self._cond = threading.Condition()
        self._sub = session.declare_subscriber(key, self._on)

    def _on(self, sample) -> None:
        with self._cond:
            self.keys.append(str(sample.key_expr))
            self._cond.notify_all()

    def wait_for(self, key: str, timeout: float = 5.0) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: key in self.keys, timeout)


def can_key(cob_id: int) -> str:
    return keys.can_frame("can0", cob_id)


def test_certificates_are_signed_by_the_run_ca_and_keys_are_private(certs):
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    ca = x509.load_pem_x509_certificate((certs / "ca.pem").read_bytes())
    for name in [*run_identities(), "router-local"]:
        cert = x509.load_pem_x509_certificate((certs / f"{name}.pem").read_bytes())
        cert.verify_directly_issued_by(ca)
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == name
        assert (certs / f"{name}.key").stat().st_mode & 0o077 == 0
    assert "observer" in run_identities() and "drive1" in run_identities()


def test_a_missing_certificate_is_a_clear_error(tmp_path):
    with pytest.raises(SecurityError, match="no certificate for 'drive1'"):
        Identity.load(tmp_path, "drive1")
    with pytest.raises(SystemExit):
        cli_main(["certs", str(tmp_path), "--host", "noequals"])


def test_a_client_without_a_certificate_cannot_connect(router):
    conf = zenoh_config("client", connect=[router])
    with pytest.raises(zenoh.ZError):
        zenoh.open(conf)


def test_a_certificate_of_another_ca_cannot_connect(router, tmp_path):
    make_certs(tmp_path, ["drive1"])  # a CA of its own, same names
    with pytest.raises(zenoh.ZError):
        client(tmp_path, router, "drive1")


def test_drive1_may_put_only_its_own_identifiers(certs, router):
    observer = client(certs, router, "observer")
    drive1 = client(certs, router, "drive1")
    try:
        seen = Seen(observer, keys.ALL)
        time.sleep(0.3)  # the subscription reaches the router
        for cob_id in (
            drive_profile.NMT_ID,
            drive_profile.rpdo_id(1),
            drive_profile.tpdo_id(2),
            drive_profile.SYNC_ID,
        ):
            drive1.put(can_key(cob_id), b"refused")
        drive1.put(keys.plant_truth(), b"refused")
        drive1.put(keys.can_burst("can0"), b"refused")  # no rule: a secured run has no bursts
        # As the services publish: a declared publisher, which sends only where it
        # knows of a subscriber (here, the observer's isp/v1/**).
        tpdo1 = drive1.declare_publisher(can_key(drive_profile.tpdo_id(1)))
        time.sleep(0.3)
        tpdo1.put(b"allowed")  # the last one
        assert seen.wait_for(can_key(drive_profile.tpdo_id(1)))
        time.sleep(0.3)
        assert seen.keys == [can_key(drive_profile.tpdo_id(1))]
    finally:
        drive1.close()
        observer.close()


def test_the_controller_may_command_the_drives_and_the_observer_may_put_nothing(certs, router):
    drive2 = client(certs, router, "drive2")
    controller = client(certs, router, "controller")
    observer = client(certs, router, "observer")
    try:
        at_drive = Seen(drive2, can_key(drive_profile.rpdo_id(2)))
        nmt = Seen(drive2, can_key(drive_profile.NMT_ID))
        time.sleep(0.3)
        observer.put(can_key(drive_profile.NMT_ID), b"\x02\x00")  # NMT stop: refused
        controller.put(can_key(drive_profile.rpdo_id(2)), b"\x0f\x00\x10\x00")
        controller.put(can_key(drive_profile.NMT_ID), b"\x01\x00")
        assert at_drive.wait_for(can_key(drive_profile.rpdo_id(2)))
        assert nmt.wait_for(can_key(drive_profile.NMT_ID))
        time.sleep(0.3)
        assert nmt.keys == [can_key(drive_profile.NMT_ID)]  # the controller's only
    finally:
        for s in (drive2, controller, observer):
            s.close()


def test_only_the_controller_opens_the_ins_steps_and_the_ins_hears_no_can_frame(certs, router):
    """The INS is on no CAN bus: its router refuses it every frame, SYNC too; its
    lockstep clock is the controller's word that a step is open, which no drive
    may give."""
    ins = client(certs, router, "ins")
    controller = client(certs, router, "controller")
    drive1 = client(certs, router, "drive1")
    try:
        opened = Seen(ins, keys.clock_open("ins"))
        frames = Seen(ins, keys.can_frames_all("can0"))
        time.sleep(0.3)  # the subscriptions reach the router
        drive1.put(keys.clock_open("ins"), b"refused")
        controller.put(can_key(drive_profile.SYNC_ID), b"")
        controller.put(keys.clock_open("ins"), messages.ClockTick(0, 0.0).encode())
        assert opened.wait_for(keys.clock_open("ins"))
        time.sleep(0.3)
        assert opened.keys == [keys.clock_open("ins")] and frames.keys == []
    finally:
        for s in (ins, controller, drive1):
            s.close()


# -- end to end: a secured run of every service -------------------------------------


def wait_for(predicate, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.1)


def plant_running(run_dir) -> bool:
    log = run_dir / "plant.log"
    return log.exists() and '"running"' in log.read_text()


@pytest.mark.slow
def test_a_secured_run_refuses_an_intruder_with_a_drive_certificate_and_is_recorded(tmp_path):
    """start_all --secure: a client holding drive 1's certificate puts NMT stop and a
    full-scale RPDO for the whole run; the router refuses both, so neither the drives
    nor the recorder ever see them, and the loop closes as usual."""
    import subprocess

    from e2e import START_ALL, log_tails

    from isp_hil.runtime.recording import read_samples

    run_dir, mcap = tmp_path / "run", tmp_path / "run.mcap"
    args = ["--secure", "--duration", "2", "--record", str(mcap), "--run-dir", str(run_dir)]
    proc = subprocess.Popen(
        ["bash", str(START_ALL), "--json", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    nmt_stop, rpdo_full = b"\x02\x00", b"\x0f\x00\xff\x7f"
    intruder = None
    try:
        wait_for(lambda: plant_running(run_dir), 600, "the plant to run")
        env = dict(
            line.removeprefix("export ").split("=", 1)
            for line in (run_dir / "zenoh.env").read_text().splitlines()
        )
        intruder = client(run_dir / "certs", env["ISP_HIL_ZENOH"], "drive1")
        nmt = intruder.declare_publisher(can_key(drive_profile.NMT_ID))
        rpdo = intruder.declare_publisher(can_key(drive_profile.rpdo_id(2)))

        def frame(cob_id, data):
            import can

            return can_frame.encode(
                can.Message(arbitration_id=cob_id, data=data, is_extended_id=False)
            )

        while proc.poll() is None:
            nmt.put(frame(drive_profile.NMT_ID, nmt_stop))
            rpdo.put(frame(drive_profile.rpdo_id(2), rpdo_full))
            time.sleep(0.01)
        out, err = proc.communicate(timeout=60)
    finally:
        if intruder is not None:
            intruder.close()
        if proc.poll() is None:
            proc.terminate()
            proc.communicate(timeout=60)
    assert proc.returncode == 0, err[-3000:] + log_tails(args)
    metrics = json.loads(out)
    assert metrics["control_on_at_s"] is not None
    seen = [s.payload for s in read_samples(mcap) if s.key == keys.can_frames("can0")]
    assert len(seen) > 5000
    decoded = [can_frame.decode(p) for p in seen]
    assert not [
        m for m in decoded if m.arbitration_id == drive_profile.NMT_ID and bytes(m.data) == nmt_stop
    ]
    assert not [m for m in decoded if bytes(m.data) == rpdo_full]
