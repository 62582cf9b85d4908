"""``ops/start_all.sh``: start a Zenoh router and every service, run a scenario,
print the metrics, stop everything.

One host by default (Zenoh on loopback). Across hosts, a hosts file says which
host runs which service and how to reach it::

    # host NAME ZENOH_ENDPOINT [COMMAND PREFIX...]
    host ship  tcp/10.0.0.1:7447  ssh ship.local
    host lab   tcp/10.0.0.2:7447
    # service NAME[,NAME...] HOST
    service vessel,plant,drive1,drive2,drive3,ins ship
    service controller lab

With ``--drives rack`` the three drives are one service, ``drives``.

Each host gets a router listening on its endpoint and connected to the other
hosts' routers; its services are clients of their host's router. The prefix
(``ssh HOST``, ``ip netns exec NS``, or nothing for this machine) runs a command
on the host; the run folder must be at the same path there (a shared folder).
"""

from __future__ import annotations

# Zenoh sessions come from isp_hil.runtime.transport.zenoh_session, which disables multicast
# scouting and sets every endpoint explicitly.
import argparse
import collections
import contextlib
import json
import os
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from bus_schemas import keys
from isp_hil.group import check_members, group_name
from isp_hil.runtime.faults import load_fault_plan
from isp_hil.runtime.runconfig import (
    CLOCKS,
    DRIVE_LAYOUTS,
    SERVICES,
    SYNC_PRODUCERS,
    CanSettings,
    RunConfig,
    RunSettings,
    ZenohSettings,
    drive_processes,
    service_names,
)
from isp_hil.runtime.scenario import PRESETS, ConfigError
from isp_hil.runtime.transport import shaft
from isp_hil.runtime.transport.security import (
    OBSERVER,
    ROUTER_PREFIX,
    Identity,
    make_certs,
    run_identities,
)
from isp_hil.runtime.transport.zenoh_session import (
    DEFAULT_ENDPOINT,
    ENV_CERTS,
    ENV_CONNECT,
    ENV_IDENTITY,
    SERVICE_PLACEHOLDER,
    UNIX_STREAM,
    ZenohSessionError,
    on_zenoh_thread,
    open_session,
)
from services.controller.config import KINDS


@dataclass
class Host:
    name: str
    endpoint: str
    prefix: list[str] = field(default_factory=list)
    services: list[str] = field(default_factory=list)


RECORDER_GRACE_S = 120.0


class LaunchError(RuntimeError):
    pass


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def parse_hosts(text: str, services: tuple[str, ...] = SERVICES) -> list[Host]:
    hosts: dict[str, Host] = {}
    placed: dict[str, str] = {}
    for lineno, raw in enumerate(text.splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        words = shlex.split(line)
        if words[0] == "host" and len(words) >= 3:
            hosts[words[1]] = Host(words[1], words[2], words[3:])
        elif words[0] == "service" and len(words) == 3:
            if words[2] not in hosts:
                raise LaunchError(f"hosts file line {lineno}: unknown host {words[2]!r}")
            for name in words[1].split(","):
                if name not in services:
                    raise LaunchError(
                        f"hosts file line {lineno}: unknown service {name!r} "
                        f"(services: {', '.join(services)})"
                    )
                if name in placed:
                    raise LaunchError(
                        f"hosts file line {lineno}: {name} is already on {placed[name]}"
                    )
                placed[name] = words[2]
                hosts[words[2]].services.append(name)
        else:
            raise LaunchError(f"hosts file line {lineno}: cannot read {raw.strip()!r}")
    missing = [s for s in services if s not in placed]
    if missing:
        raise LaunchError(f"hosts file places no host for: {', '.join(missing)}")
    return list(hosts.values())


class Launcher:
    def __init__(self, run_dir: Path, quiet_stream=sys.stderr):
        self.run_dir = run_dir
        self.procs: list[tuple[str, subprocess.Popen]] = []
        self.err = quiet_stream
        self.on_terminal = quiet_stream.isatty()
        self._progress_shown = False  # the terminal's last line is an unended progress line

    def say(self, text: str) -> None:
        """To the terminal, and to start_all.log in the run folder, which keeps why
        a run ended when nobody kept the terminal's output."""
        self.end_progress()  # the last progress line stays, above this one
        line = f"[start_all] {text}"
        print(line, file=self.err, flush=True)
        self._log(line)

    def show_progress(self, text: str, keep: bool) -> None:
        """A progress line: on a terminal it replaces the one before; one to ``keep``
        also goes to start_all.log, and to stderr when that is no terminal."""
        if not self.on_terminal:
            if keep:
                self.say(text)
            return
        print(f"\r[start_all] {text}\x1b[K", end="", file=self.err, flush=True)
        self._progress_shown = True
        if keep:
            self._log(f"[start_all] {text}")

    def end_progress(self) -> None:
        """End the terminal's progress line: what comes next goes below it."""
        if self._progress_shown:
            print(file=self.err, flush=True)
            self._progress_shown = False

    def _log(self, line: str) -> None:
        with open(self.run_dir / "start_all.log", "a") as log:
            log.write(line + "\n")

    def start(self, name: str, cmd: list[str], prefix: list[str]) -> subprocess.Popen:
        log = open(self.run_dir / f"{name}.log", "ab")  # noqa: SIM115 (owned by the child)
        proc = subprocess.Popen(
            prefix + cmd,
            stdout=log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            start_new_session=True,
        )
        log.close()
        self.procs.append((name, proc))
        with open(self.run_dir / "pids", "a") as f:
            f.write(f"{proc.pid} {name}\n")
        return proc

    def stop_all(self, grace_s: float = 5.0) -> None:
        """SIGTERM the services, then the recorder (with RECORDER_GRACE_S to write
        what it still holds and finish its file), then the routers; SIGKILL after
        the grace time."""

        def alive(which) -> list[tuple[str, subprocess.Popen]]:
            return [(n, p) for n, p in self.procs if p.poll() is None and which(n)]

        self._stop(alive(lambda n: n != "recorder" and not n.startswith("router")), grace_s)
        self._stop(alive(lambda n: n == "recorder"), RECORDER_GRACE_S)
        self._stop(alive(lambda n: n.startswith("router")), grace_s)

    def _stop(self, alive: list[tuple[str, subprocess.Popen]], grace_s: float) -> None:
        for _, p in alive:
            _signal_group(p, signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        for name, p in alive:
            try:
                p.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                self.say(f"{name} did not stop on SIGTERM: killing pid {p.pid}")
                _signal_group(p, signal.SIGKILL)
                p.wait(5)


#: How long the controller may go on once the plant has finished (it saves its report).
CONTROLLER_GRACE_S = 20.0


class Terminated(Exception):
    """start_all got SIGTERM: it stops its services before it exits."""


def _terminate(signum, frame) -> None:
    raise Terminated


def _signal_group(proc: subprocess.Popen, sig: int) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, sig)  # the child leads its own session: its group is ours


def wait_for_port(endpoint: str, prefix: list[str], timeout: float) -> None:
    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
    deadline = time.monotonic() + timeout
    if not prefix:  # this host: probe here, not in a Python started per try
        while time.monotonic() < deadline:
            try:
                socket.create_connection((host, int(port)), 1).close()
                return
            except OSError:
                time.sleep(0.05)
        raise LaunchError(f"the Zenoh router at {endpoint} did not come up in {timeout:g} s")
    probe = [
        sys.executable,
        "-c",
        f"import socket; socket.create_connection(({host!r}, {int(port)}), 1).close()",
    ]
    while time.monotonic() < deadline:
        if subprocess.run(prefix + probe, capture_output=True).returncode == 0:
            return
        time.sleep(0.2)
    raise LaunchError(f"the Zenoh router at {endpoint} did not come up in {timeout:g} s")


#: A peer's listen endpoint on one host: loopback, on a port the system picks (the
#: router's gossip tells the other peers which).
PEER_LISTEN = ["tcp/127.0.0.1:0"]
#: A socket address holds 107 bytes of path: a folder for the peers' Unix sockets
#: longer than this leaves them on loopback TCP.
MAX_SOCKET_DIR = 80


def peer_listen(socket_dir: Path | None) -> list[str]:
    """Where each peer of a one-host run listens: a Unix stream socket of its own in
    ``socket_dir``, named after its service (a sample over one costs both ends less
    CPU, and waits less, than over loopback TCP: bench/README.md); loopback TCP
    without a folder short enough for socket paths."""
    if socket_dir is None or len(str(socket_dir)) > MAX_SOCKET_DIR:
        return list(PEER_LISTEN)
    return [f"{UNIX_STREAM}{socket_dir}/{SERVICE_PLACEHOLDER}.sock"]


#: Where a shaft goes: memory (tmpfs), so no page of it ever waits for a disk.
SHAFT_DIR = Path("/dev/shm")


def one_host_realtime(args, socket_dir: Path | None) -> bool:
    """Real time on one host of peers (unrecorded, unsecured: those have a socket
    folder): where the shaft and the loopback CAN bus go."""
    return socket_dir is not None and args.clock == "realtime"


def wants_shaft(args, socket_dir: Path | None) -> bool:
    """Whether the run passes the truth and the torques through a shaft: in real
    time on one host of peers, unless ``--no-shaft``."""
    return one_host_realtime(args, socket_dir) and not args.no_shaft


#: The CAN carrier of a real-time run on one host of peers, when none is asked for.
ONE_HOST_CAN = "udp_loopback"


def choose_can_bus(args, socket_dir: Path | None, run_dir: Path) -> None:
    """Settle ``args.can_interface`` and ``args.can_channel``: with no interface asked
    for, ``udp_loopback`` in real time on one host of peers (a datagram reaches the
    other process sooner than a Zenoh sample: README, Known limits), Zenoh
    otherwise; a ``udp_loopback`` channel given as a name is a folder of the run's
    (the peers' socket folder, gone after the run; else the run folder)."""
    if args.can_interface is None:
        args.can_interface = ONE_HOST_CAN if one_host_realtime(args, socket_dir) else "zenoh"
    if args.can_interface == "udp_loopback" and not os.path.isabs(args.can_channel):
        args.can_channel = str((socket_dir or run_dir) / f"can-{args.can_channel}")


def make_shaft() -> Path:
    """A new shaft (isp_hil.runtime.transport.shaft): the file through which the
    plant and the drives of a real-time run on one host pass the truth and the
    torques. The caller removes it after the run."""
    where = SHAFT_DIR if SHAFT_DIR.is_dir() else None
    fd, name = tempfile.mkstemp(prefix="isp-hil-shaft-", dir=where)
    os.close(fd)
    try:
        shaft.create(Path(name))
    except OSError:
        os.unlink(name)
        raise
    return Path(name)


def run_config(
    args,
    run_dir: Path,
    connect: list[str],
    certs: Path | None = None,
    listen: list[str] | None = None,
    shaft_path: Path | None = None,
) -> RunConfig:
    """The run config of one host's services, from start_all's arguments; ``listen``,
    the peers' endpoints (default ``PEER_LISTEN``); ``shaft_path``, the plant's and
    the drives' shared file (real time on one host)."""

    def absolute(path: str | None) -> str:  # the services may run in another folder
        return str(Path(path).resolve()) if path else ""

    config = RunConfig(
        run=RunSettings(
            clock=args.clock,
            duration_s=args.duration,
            seed=args.seed,
            controller=args.controller,
            scenario=absolute(args.scenario),
            run_dir=str(run_dir),
            faults=absolute(args.faults),
            record=absolute(args.record),
            rpdo_timeout_ms=args.rpdo_timeout_ms,
            rate_hz=args.rate or 0.0,
            preset=args.preset or "",
            drives=args.drives,
            shaft=str(shaft_path) if shaft_path else "",
        ),
        zenoh=ZenohSettings(
            connect=connect,
            mode=args.zenoh_mode,
            listen=(listen or list(PEER_LISTEN)) if args.zenoh_mode == "peer" else [],
            certs=str(certs) if certs else "",
        ),
        can=CanSettings(interface=args.can_interface, channel=args.can_channel, sync=args.sync),
    )
    try:
        config.validate()
    except ConfigError as exc:
        raise LaunchError(f"bad run config: {exc}") from exc
    return config


def argument_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="ops/start_all.sh",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--duration", type=float, default=20.0, metavar="S")
    p.add_argument("--clock", choices=CLOCKS, default="lockstep")
    p.add_argument("--controller", choices=KINDS, default="stc")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--rate", type=float, metavar="HZ", help="control (SYNC) rate; default 1000")
    p.add_argument(
        "--preset",
        choices=PRESETS,
        help="paper: the paper's ideal sensors, INS at the control rate, torque on reception; "
        "hardware (default): realistic sensors, synchronous PDOs",
    )
    p.add_argument("--scenario", metavar="FILE")
    p.add_argument("--hosts", metavar="FILE", help="services to hosts (see above)")
    p.add_argument(
        "--drives",
        choices=DRIVE_LAYOUTS,
        default="separate",
        help="separate (default): a process per drive, drive1..3; rack: one process, "
        "drives, carrying the three CANopen nodes as a multi-axis drive does",
    )
    p.add_argument(
        "--group",
        metavar="SERVICES",
        help="run these services in one process (isp-hil group), sharing one Zenoh "
        "session: e.g. plant,drives,ins; its log is RUN_DIR/plant+drives+ins.log",
    )
    p.add_argument("--run-dir", metavar="DIR", help="default runs/<date-time>")
    p.add_argument("--json", action="store_true", help="the metrics as JSON, alone on stdout")
    p.add_argument(
        "--faults", metavar="FILE", help="fault plan (TOML, see isp_hil/runtime/faults.py)"
    )
    p.add_argument("--record", metavar="FILE.mcap", help="record every key of the run to MCAP")
    p.add_argument(
        "--secure",
        action="store_true",
        help="mutual TLS on every Zenoh link and per-service access control: a run CA "
        "and a certificate per service in RUN_DIR/certs (see ops/make_certs.sh)",
    )
    p.add_argument(
        "--zenoh",
        metavar="ENDPOINT",
        help=f"one host: the router endpoint (default {DEFAULT_ENDPOINT} if it is free, "
        "else a free loopback port)",
    )
    p.add_argument(
        "--no-router",
        action="store_true",
        help="one host: use the router already listening at --zenoh",
    )
    p.add_argument(
        "--no-shaft",
        action="store_true",
        help="real time on one host: the truth and the drives' torques over Zenoh, as "
        "across hosts, not through the shaft (a shared file)",
    )
    p.add_argument(
        "--zenoh-mode",
        choices=("peer", "client"),
        help="peer (the default on one host): the services meet through the router and "
        "then send to each other directly; client (across hosts, --secure, --no-router, "
        "--record): every sample goes through the routers",
    )
    p.add_argument(
        "--can-interface",
        help="python-can interface of the drives and the controller: zenoh, socketcan, "
        "udp_loopback (datagrams between the processes of one host); default "
        "udp_loopback in real time on one host of peers, else zenoh",
    )
    p.add_argument("--can-channel", default="can0", help="CAN channel (can0, vcan0, ...)")
    p.add_argument(
        "--sync",
        choices=SYNC_PRODUCERS,
        default="controller",
        help="real time: who times SYNC; cyclic: the bus's cyclic send task, on SocketCAN "
        "the kernel's broadcast manager (CAN_BCM); drive: drive node 1, the SYNC producer, "
        "which sends each SYNC with its TPDOs (default: the controller's schedule)",
    )
    p.add_argument(
        "--rpdo-timeout-ms",
        type=int,
        metavar="MS",
        help="the drives' RPDO watchdog (default: the EDS's 3 ms in lockstep, "
        "50 ms in real time on a host that is not real-time)",
    )
    p.add_argument(
        "--timeout",
        type=float,
        metavar="S",
        help="give up on a run that has not ended after S s of wall time, start-up "
        "included (default 600 + 60 x duration; an emulated VM needs more)",
    )
    return p


def main(argv=None) -> int:
    p = argument_parser()
    args = p.parse_args(argv)
    if not args.duration > 0:
        p.error("--duration must be > 0")
    if args.timeout is None:
        args.timeout = 600.0 + 60.0 * args.duration
    elif not args.timeout > 0:
        p.error("--timeout must be > 0")
    if args.no_router and (args.hosts or not args.zenoh):
        p.error("--no-router needs --zenoh and no --hosts")
    routed = args.hosts or args.secure or args.no_router or args.record
    if args.zenoh_mode is None:
        args.zenoh_mode = "client" if routed else "peer"
    elif args.zenoh_mode == "peer" and routed:
        p.error(
            "--zenoh-mode peer is for one host and its own router, unrecorded: across "
            "hosts the routers carry the samples, --secure needs them for the access "
            "control, a router of --no-router may not gossip, and --record needs the "
            "bus order of each cycle, which one router gives (peers send to each other "
            "directly, and the recorder hears their links in any order)"
        )
    try:
        plan = load_fault_plan(args.faults)
    except ValueError as exc:
        p.error(str(exc))
    absent = sorted({f.service for _, f in plan.of("kill")} - set(service_names(args.drives)))
    if absent:
        p.error(
            f"kill faults name {', '.join(absent)}, not a service of this run "
            f"(--drives {args.drives}: {', '.join(service_names(args.drives))})"
        )
    args.group = args.group.split(",") if args.group else []
    if args.group:
        try:
            check_members(args.group)
        except ValueError as exc:
            p.error(f"--group: {exc}")
        stray = [n for n in args.group if n not in service_names(args.drives)]
        if stray:
            p.error(
                f"--group: {', '.join(stray)}: not a service of this run (--drives {args.drives})"
            )
        if args.secure:
            p.error("--group cannot run --secure: each service presents its own certificate")
        grouped_kills = sorted({f.service for _, f in plan.of("kill")} & set(args.group))
        if grouped_kills:
            p.error(
                f"kill faults name {', '.join(grouped_kills)}, which --group runs in one process"
            )
    if plan.of("kill") and args.clock != "realtime":
        p.error(
            "kill faults need --clock realtime: in lockstep every step waits for every "
            "service, so a killed service stops the clock"
        )
    sync_faults = [
        f.kind for _, f in plan.of("can_drop", "can_duplicate", "can_delay") if "SYNC" in f.objects
    ]
    if sync_faults and args.clock != "realtime":
        p.error(
            f"{', '.join(sorted(set(sync_faults)))} of SYNC frames need --clock realtime: "
            "in lockstep SYNC is the clock of every step (give the fault objects without SYNC)"
        )
    if args.sync != "controller" and args.clock != "realtime":
        p.error(f"--sync {args.sync} needs --clock realtime: in lockstep SYNC is the step")
    if args.sync != "controller" and sync_faults:
        p.error(
            "CAN faults on SYNC need --sync controller, the one SYNC producer whose "
            "frames pass the fault injector (a cyclic SYNC is the bus's own, the "
            "kernel's on SocketCAN)"
        )
    if args.rpdo_timeout_ms is None:
        args.rpdo_timeout_ms = 50 if args.clock == "realtime" else 0
    root = Path(__file__).resolve().parents[1]
    run_dir = Path(args.run_dir or root / "runs" / time.strftime("%Y%m%d-%H%M%S")).resolve()
    run_dir.mkdir(parents=True, exist_ok=True)
    latest = root / "runs" / "latest"
    if run_dir.parent == latest.parent:
        latest.unlink(missing_ok=True)
        latest.symlink_to(run_dir.name)
    (run_dir / "pids").write_text("")
    launcher = Launcher(run_dir)
    signal.signal(signal.SIGTERM, _terminate)  # stop the services too, as on Ctrl-C
    # The peers' Unix sockets: short paths (the run folder's may be long), gone after.
    socket_dir = Path(tempfile.mkdtemp(prefix="isp-hil-")) if args.zenoh_mode == "peer" else None
    shaft_path = None
    try:
        choose_can_bus(args, socket_dir, run_dir)
        if args.can_interface == "udp_loopback" and (args.hosts or args.secure):
            raise LaunchError(
                "--can-interface udp_loopback is for one host, unsecured: across hosts "
                "its datagrams do not reach, and a secured run's frames must pass the "
                "routers' access control"
            )
        if wants_shaft(args, socket_dir):
            shaft_path = make_shaft()
        if args.hosts:
            hosts = parse_hosts(Path(args.hosts).read_text(), service_names(args.drives))
        else:
            services = list(service_names(args.drives))
            hosts = [Host("local", args.zenoh or default_endpoint(), [], services)]
        if args.secure:
            for host in hosts:  # the same address and port, over TLS
                host.endpoint = "tls/" + host.endpoint.split("/", 1)[1]
        return run(launcher, hosts, args, run_dir, peer_listen(socket_dir), shaft_path)
    except (LaunchError, OSError) as exc:
        launcher.say(f"error: {exc}")
        return 1
    except KeyboardInterrupt:
        launcher.say("interrupted")
        return 130
    except Terminated:
        launcher.say("terminated")
        return 143
    finally:
        launcher.stop_all()
        if socket_dir is not None:
            shutil.rmtree(socket_dir, ignore_errors=True)
        if shaft_path is not None:
            shaft_path.unlink(missing_ok=True)


def run(
    launcher: Launcher,
    hosts: list[Host],
    args,
    run_dir: Path,
    listen: list[str] | None = None,
    shaft_path: Path | None = None,
) -> int:
    launched_at = time.time()
    isp = [sys.executable, "-m", "isp_hil.cli"]
    say = launcher.say
    say(f"run folder {run_dir}")
    if args.group and not any(set(args.group) <= set(h.services) for h in hosts):
        raise LaunchError(f"--group {','.join(args.group)}: its services are on different hosts")
    certs = make_run_certs(hosts, run_dir) if args.secure else None
    configs = {host.name: run_dir / f"run-{host.name}.toml" for host in hosts}
    for host in hosts:  # all written before anything starts: a bad one stops the launch
        config = run_config(args, run_dir, [host.endpoint], certs, listen, shaft_path)
        config.save(configs[host.name])
    for host in [] if args.no_router else hosts:
        others = [h.endpoint for h in hosts if h is not host]
        cmd = isp + ["router", "--listen", host.endpoint]
        for ep in others:
            cmd += ["--connect", ep]
        if args.zenoh_mode == "peer":
            cmd.append("--gossip")
        if certs is not None:
            cmd += ["--certs", str(certs), "--name", f"{ROUTER_PREFIX}{host.name}"]
        launcher.start(f"router-{host.name}", cmd, host.prefix)
    # The services start beside their router (their Python start-up is the longer
    # wait): each retries its router for ROUTER_WAIT_S.
    for host in hosts:
        config = configs[host.name]
        if args.record and host is hosts[0]:  # subscribed before the plant starts the clock
            launcher.start(
                "recorder",
                isp
                + [
                    "service",
                    "recorder",
                    "--config",
                    str(config),
                    "--out",
                    str(Path(args.record).resolve()),
                ],
                host.prefix,
            )
        for name in host.services:
            if name not in args.group:
                launcher.start(name, service_command(isp, name, config), host.prefix)
        if args.group and args.group[0] in host.services:
            cmd = isp + ["group", "--config", str(config), *args.group]
            launcher.start(group_name(args.group), cmd, host.prefix)
    for host in hosts:
        wait_for_port(host.endpoint, host.prefix, 20.0)
    say(
        f"{sum(len(h.services) for h in hosts)} services on {len(hosts)} host(s), "
        f"{args.clock}, {args.duration:g} s, "
        f"{args.controller}, seed {args.seed}"
        + (", secured: mutual TLS and access control" if certs else "")
    )
    join = write_join_file(run_dir, hosts[0].endpoint, certs, args.can_interface, args.can_channel)
    say(f"outside tools join with: source {join}")
    procs = dict(launcher.procs)
    for name in {"plant", "controller"} & set(args.group):  # watched by name
        procs[name] = procs[group_name(args.group)]
    commands = {
        name: (cmd, host.prefix)
        for host in hosts
        for name in host.services
        for cmd in [service_command(isp, name, configs[host.name])]
    }
    session = join_run(launcher, hosts[0].endpoint, certs)
    try:
        kills = KillSchedule(load_fault_plan(args.faults), launcher, commands, run_dir, session)
        if kills.pending and session is None:
            raise LaunchError(
                "kill faults are timed by the plant's health, which start_all cannot hear"
            )
        expected = [*service_names(args.drives), *(["recorder"] if args.record else [])]
        progress = RunProgress(session, expected, args.duration) if session else None
        watch_run(launcher, procs, kills, progress, args)
    finally:
        if session is not None:
            session.close()
    codes = {n: procs[n].returncode for n in ("plant", "controller") if n not in kills.killed}
    if any(codes.values()):
        raise LaunchError(f"run failed: exit codes {codes}; see the logs in {run_dir}")
    save_cpu_of_running(launcher, run_dir)
    launcher.stop_all()
    from isp_hil.cli import format_table
    from isp_hil.summary import summarize

    metrics = summarize(run_dir)
    metrics["clock"] = args.clock
    metrics["hosts"] = len(hosts)
    metrics["startup_s"] = startup_s(run_dir, launched_at)
    metrics["cpu_s"] = cpu_by_process(run_dir)
    (run_dir / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    if args.json:
        print(json.dumps(metrics))
    else:
        print(format_table({metrics["controller"]: metrics}))
        for key in (
            "control_on_at_s",
            "deadline_misses",
            "deadline_miss_rate",
            "deadline_misses_by_cause",
            "sync_to_torque_p50_us",
            "sync_to_torque_p99_us",
        ):
            if key in metrics:
                print(f"{key:32s} {metrics[key]}")
    say(f"done: logs and series in {run_dir}")
    return 0


#: The progress line comes every second on a terminal (rewritten in place). In a pipe
#: and start_all.log a line comes every second for the first FIRST_SECONDS_S of the
#: run proper, otherwise every SPARSE_PROGRESS_PERIOD_S: long runs stay readable.
PROGRESS_PERIOD_S = 1.0
SPARSE_PROGRESS_PERIOD_S = 5.0
FIRST_SECONDS_S = 10.0


def watch_run(
    launcher: Launcher, procs: dict, kills: KillSchedule, progress: RunProgress | None, args
) -> None:
    """Until the plant and the controller have ended: fail on a service that failed
    or a run past its time, carry out the kills, show the progress (and at the end
    how the plant ended)."""
    deadline = time.monotonic() + args.timeout
    t0 = time.monotonic()
    next_progress, kept_at = t0 + PROGRESS_PERIOD_S, t0

    def show_progress(keep: bool) -> None:
        launcher.show_progress(f"{time.monotonic() - t0:5.0f} s: {progress.line()}", keep)

    plant_done_at = None
    while procs["plant"].poll() is None or (
        procs["controller"].poll() is None and "controller" not in kills.killed
    ):
        failed = [
            f"{n} ({exit_status(pr.returncode)})"
            for n, pr in procs.items()
            if not n.startswith("router") and pr.poll() not in (None, 0) and n not in kills.killed
        ]
        if failed:
            raise LaunchError(
                f"service(s) failed: {', '.join(failed)}; see their logs in {launcher.run_dir}"
            )
        if time.monotonic() > deadline:
            raise LaunchError(f"the run did not finish in time (--timeout {args.timeout:.0f} s)")
        if progress is not None:
            progress.update()
            kills.poll(procs, progress.simulated_now())
        if procs["plant"].poll() is not None:  # the run's time is over
            plant_done_at = plant_done_at or time.monotonic()
            if time.monotonic() - plant_done_at > CONTROLLER_GRACE_S:
                # A controller restarted too late to see the plant's clock waits for it.
                launcher.say("the plant has finished: stopping the controller")
                _signal_group(procs["controller"], signal.SIGTERM)
                procs["controller"].wait(30)
        now = time.monotonic()
        if progress is not None and now >= next_progress:
            next_progress = max(next_progress + PROGRESS_PERIOD_S, now)  # late: no burst
            keep = progress.in_first_seconds() or now - kept_at >= SPARSE_PROGRESS_PERIOD_S
            kept_at = now if keep else kept_at
            show_progress(keep)
        time.sleep(0.2)
    if progress is not None:
        progress.update()
        show_progress(keep=True)
        launcher.end_progress()  # before the metrics, on stdout


def default_endpoint() -> str:
    """The documented endpoint when nothing listens there, else a free loopback port."""
    host, port = DEFAULT_ENDPOINT.split("/", 1)[1].rsplit(":", 1)
    with socket.socket() as s:
        try:
            s.bind((host, int(port)))
        except OSError:
            return f"tcp/127.0.0.1:{free_port()}"
    return DEFAULT_ENDPOINT


def make_run_certs(hosts: list[Host], run_dir: Path) -> Path:
    """A run CA and every certificate of a secured run, in RUN_DIR/certs; each host's
    router certificate names the address it listens on."""
    certs = run_dir / "certs"
    addrs = {h.name: [h.endpoint.split("/", 1)[1].rsplit(":", 1)[0]] for h in hosts}
    make_certs(certs, run_identities(), addrs)
    return certs


def write_join_file(
    run_dir: Path, endpoint: str, certs: Path | None, can_interface: str, can_channel: str
) -> Path:
    """RUN_DIR/zenoh.env: what an outside tool (python -m can.logger, can.viewer, a
    canopen master) sources to join the run: the router, in a secured run the
    certificates, as the read-only observer, and the CAN bus in python-can's own
    variables (``CAN_INTERFACE``, ``CAN_CHANNEL``), which its tools and
    ``can.Bus()`` read when given no interface."""
    lines = [f"export {ENV_CONNECT}={endpoint}"]
    if certs is not None:
        lines += [f"export {ENV_CERTS}={certs}", f"export {ENV_IDENTITY}={OBSERVER}"]
    lines += [f"export CAN_INTERFACE={can_interface}", f"export CAN_CHANNEL={can_channel}"]
    path = run_dir / "zenoh.env"
    path.write_text("\n".join(lines) + "\n")
    return path


def service_command(isp: list[str], name: str, config: Path) -> list[str]:
    nodes = drive_processes("rack" if name == "drives" else "separate").get(name)
    if nodes is None:
        return isp + ["service", name, "--config", str(config)]
    return isp + ["service", "drive", "--config", str(config), "--node-id", *map(str, nodes)]


def save_cpu_of_running(launcher: Launcher, run_dir: Path) -> None:
    """CPU time so far of the processes still running on this host (the routers, and
    services that wait to be stopped), from /proc, into cpu/NAME.json; the services
    that have exited saved their own."""
    from isp_hil.runtime.service import process_cpu_s

    out = run_dir / "cpu"
    out.mkdir(exist_ok=True)
    for name, proc in launcher.procs:
        if proc.poll() is None and not (out / f"{name}.json").exists():
            with contextlib.suppress(OSError):  # gone meanwhile, or on another host
                (out / f"{name}.json").write_text(json.dumps({"cpu_s": process_cpu_s(proc.pid)}))


def cpu_by_process(run_dir: Path) -> dict[str, float]:
    """CPU seconds used by each process of the run (cpu/NAME.json)."""
    cpu = {}
    for path in sorted((run_dir / "cpu").glob("*.json")):
        with contextlib.suppress(OSError, ValueError, KeyError):
            cpu[path.stem] = round(json.loads(path.read_text())["cpu_s"], 3)
    return cpu


def startup_s(run_dir: Path, launched_at: float) -> float | None:
    """Wall seconds from the launch to the controller's "control on"."""
    try:
        for line in (run_dir / "controller.log").read_text().splitlines():
            if "control on" in line:
                return round(json.loads(line)["ts"] - launched_at, 3)
    except (OSError, json.JSONDecodeError, KeyError):
        return None
    return None


def join_run(launcher: Launcher, endpoint: str, certs: Path | None):
    """start_all's Zenoh session, a client of the router at ``endpoint`` (in a secured
    run as ``start_all``): it hears the services' health and announces the kills.
    None, said why, when it cannot reach the router (one in another network namespace)."""
    identity = Identity.load(certs, "start_all") if certs else None
    try:
        return open_session("client", [endpoint], wait=5.0, identity=identity)
    except ZenohSessionError as exc:
        launcher.say(f"no progress to show: {exc}")
        return None


class RunProgress:
    """The run as the services' health tells it (``keys.health_all``): each service's
    state, and the plant's simulated time, which is the run's. A sample is noted on
    zenoh's thread with the wall time it came, and read on the launcher's."""

    def __init__(self, session, services: list[str], duration_s: float):
        # Imported once the services have started: it imports numpy, a noticeable part of
        # the launcher's start-up (bench/README.md).
        from bus_schemas.messages import decode_health

        self._decode = decode_health
        self.services = services
        self.duration_s = duration_s
        self.states: dict[str, str] = {}
        self.t = 0.0
        #: Wall time (time.time()) of the plant's latest health, and of its "running".
        self.t_came_at: float | None = None
        self.running_since: float | None = None
        self._came: collections.deque = collections.deque()
        self._subscriber = session.declare_subscriber(
            keys.health_all(), on_zenoh_thread(self._note)
        )

    def _note(self, sample) -> None:
        self._came.append((time.time(), str(sample.key_expr), sample.payload.to_bytes()))

    def update(self) -> None:
        while self._came:
            came_at, key, payload = self._came.popleft()
            try:
                health = self._decode(payload)
                state, t = str(health["state"]), float(health["t"])
            except (ValueError, KeyError, TypeError):  # no service's health: not ours to judge
                continue
            name = key.rsplit("/", 1)[-1]
            self.states[name] = state
            if name == "plant":
                self.t, self.t_came_at = t, came_at
                if state == "running" and self.running_since is None:
                    self.running_since = came_at

    def simulated_now(self) -> float | None:
        """The plant's simulated time now, None before it runs: its last health's time
        and the wall time since (real time: the plant keeps the wall clock, and when a
        loaded machine makes it lag, this lags with it)."""
        if self.running_since is None:
            return None
        return self.t + (time.time() - self.t_came_at)

    def in_first_seconds(self) -> bool:
        """Within the first FIRST_SECONDS_S of the plant's run."""
        if self.running_since is None:
            return False
        return time.time() - self.running_since < FIRST_SECONDS_S

    def not_ready(self) -> list[str]:
        return [n for n in self.services if self.states.get(n) not in ("ready", "running")]

    def line(self) -> str:
        """``starting, not ready: ...`` until the plant runs, then its state and time:
        ``running, t = 2.0 of 3 s, 0.97x real time``."""
        if self.running_since is None:
            waiting = ", ".join(self.not_ready())
            return f"starting, not ready: {waiting}" if waiting else "starting"
        state = self.states["plant"]
        line = f"{state}, t = {self.t:.1f} of {self.duration_s:g} s"
        wall = self.t_came_at - self.running_since
        if wall > 0:
            line += f", {self.t / wall:.2f}x real time"
        if state == "running" and self.not_ready():
            line += f", not ready: {', '.join(self.not_ready())}"
        return line


class KillSchedule:
    """Carries out a fault plan's ``kill`` faults: SIGKILL a service at a simulated time
    (the plant's, from its health: :meth:`RunProgress.simulated_now`) and,
    if asked, start it again. Logs every kill and restart in fault_events.jsonl and
    on the fault-event key (so a recording has them, as it has the faults the
    services inject)."""

    def __init__(self, plan, launcher: Launcher, commands: dict, run_dir: Path, session):
        self.pending = [f for _, f in plan.of("kill")]
        self.launcher = launcher
        self.commands = commands
        self.run_dir = run_dir
        self.session = session
        self.killed: set[str] = set()
        self.restarts: list[tuple[float, str]] = []

    def _log(self, event: dict) -> None:
        with open(self.run_dir / "fault_events.jsonl", "a") as f:
            f.write(json.dumps(event) + "\n")
        from isp_hil.runtime.fault_injector import fault_event_payload

        announced = {k: v for k, v in event.items() if k != "service"}
        announced["target"] = event["service"]  # "service" names the announcer
        self.session.put(keys.fault_event(), fault_event_payload("start_all", announced))
        self.launcher.say(f"fault: {event['kind']} {event['service']} at t = {event['t']:.2f} s")

    def poll(self, procs: dict, t: float | None) -> None:
        """``t``: the plant's simulated time now, None before it runs."""
        if not (self.pending or self.restarts) or t is None:
            return
        for f in [f for f in self.pending if t >= f.start_s]:
            self.pending.remove(f)
            proc = procs[f.service]
            _signal_group(proc, signal.SIGKILL)
            proc.wait(5)
            self.killed.add(f.service)
            self._log({"kind": "kill", "service": f.service, "t": t, "wall": time.time()})
            if f.restart_after_s >= 0:
                self.restarts.append((f.start_s + f.restart_after_s, f.service))
        for due, name in [r for r in self.restarts if t >= r[0]]:
            self.restarts.remove((due, name))
            cmd, prefix = self.commands[name]
            procs[name] = self.launcher.start(name, cmd, prefix)
            self.killed.discard(name)
            self._log({"kind": "restart", "service": name, "t": t, "wall": time.time()})


def exit_status(code: int) -> str:
    """A child's return code as a person reads it: a signal by its name."""
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit code {code}"


if __name__ == "__main__":
    sys.exit(main())
