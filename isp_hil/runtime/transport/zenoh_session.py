"""The one place that builds a Zenoh config and opens a Zenoh session.

Every config made here disables multicast scouting (and gossip scouting unless
asked for) and lists its endpoints explicitly: the project's rule for every
Zenoh session it opens (README, "Buses and tools"). Defaults come from the
environment:

- ``ISP_HIL_ZENOH``: comma-separated connect endpoints, default
  ``tcp/127.0.0.1:7447``.
- ``ISP_HIL_ZENOH_MODE``: ``client`` (default), ``peer`` or ``router``.
- ``ISP_HIL_ZENOH_CERTS``: a secured run's certificate folder
  (``ops/start_all.sh --secure``); with it, links are mutual TLS and the session
  presents the certificate ``ISP_HIL_ZENOH_IDENTITY`` (default ``observer``, the
  read-only identity for outside tools). See isp_hil.runtime.transport.security.
- ``ZENOH_RUNTIME`` (zenoh's own): the thread layout of zenoh's runtime. Unless
  it is set, a client or peer session opened here sets :data:`RUNTIME`, which
  hands the network work over to one application thread: where a few cores are
  shared by many processes, fewer thread switches per sample cut both the CPU
  time and the round-trip time of a Zenoh ping-pong between two clients. A
  router keeps zenoh's default: with RUNTIME, one thread for all its links, it
  forwarded samples many times slower. bench/README.md has the figures.

Behaviour of eclipse-zenoh 1.10 that shapes these defaults (seen on this
machine):

- Behind a router, use ``client`` mode: clients reach each other through the
  router with multicast and gossip scouting both off. Two ``peer`` sessions
  that only connect to a router exchanged no data unless gossip was enabled on
  the router *and* on both peers, and then they opened a direct link to each
  other on their own listen endpoints, bypassing the router.
- In ``client`` mode ``zenoh.open`` fails at once (``ZError``) when no router
  answers; a ``peer`` with the library defaults opens anyway and keeps
  retrying in the background, so here a peer's connect fails after
  ``connect_timeout_ms`` instead. Both become :class:`ZenohUnreachableError`.
- A client whose router restarts reconnects by itself (about 1-2 s) and its
  subscriptions carry on.
- A ``peer`` listens on ``tcp/[::]:0`` (every interface) and a ``router`` on
  ``tcp/[::]:7447`` unless told otherwise: listen endpoints are always set
  explicitly here.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import re
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable, Sequence

import zenoh

from isp_hil.runtime.transport.security import (
    OBSERVER,
    ROUTER_PREFIX,
    Identity,
    SecurityError,
    access_control,
    router_names,
    secure_config,
    service_access,
)

ENV_CONNECT = "ISP_HIL_ZENOH"
ENV_MODE = "ISP_HIL_ZENOH_MODE"
ENV_CERTS = "ISP_HIL_ZENOH_CERTS"
ENV_IDENTITY = "ISP_HIL_ZENOH_IDENTITY"
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
DEFAULT_MODE = "client"
MODES = ("client", "peer", "router")

#: A peer waits this long for its connect endpoints before failing.
PEER_CONNECT_TIMEOUT_MS = 2000

#: The zenoh runtime layout of clients and peers unless ``ZENOH_RUNTIME`` is set (zenoh
#: reads it when a process opens its first session): one worker thread, to which the
#: rx, tx, accept and net pools hand over.
RUNTIME = (
    "(rx: (handover: app), acc: (handover: app), tx: (handover: app), "
    "net: (handover: app), app: (worker_threads: 1))"
)

_IP_PROTOCOLS = {"tcp", "udp", "tls", "quic", "ws"}
_ENDPOINT_RE = re.compile(r"^(?P<proto>[a-z][a-z0-9+-]*)/(?P<addr>[^?#]+)(?:\?[^#]*)?(?:#.*)?$")

EndpointsLike = str | Iterable[str] | None


class ZenohSessionError(Exception):
    """Base class of the errors of this module."""


class ZenohConfigError(ZenohSessionError, ValueError):
    """A mode or an endpoint that this helper will not put in a config."""


class ZenohUnreachableError(ZenohSessionError, ConnectionError):
    """No Zenoh router (or peer) answered on any of the connect endpoints."""

    def __init__(self, endpoints: Sequence[str], mode: str, cause: object = None) -> None:
        self.endpoints = list(endpoints)
        self.mode = mode
        self.cause = _short_zenoh_error(cause)
        where = ", ".join(self.endpoints) or "(no endpoint)"
        msg = f"cannot reach a Zenoh router at {where} (session mode {mode}"
        msg += f"; zenoh: {self.cause})" if self.cause else ")"
        first = self.endpoints[0] if self.endpoints else DEFAULT_ENDPOINT
        msg += (
            f". Is a router running? Start one with `isp-hil router --listen {first}`, "
            f"or point {ENV_CONNECT} at the right endpoint."
        )
        super().__init__(msg)


def _short_zenoh_error(cause: object) -> str:
    """A ZError's text without the Rust source location it ends with."""
    if cause is None:
        return ""
    text = re.sub(r"\s*at /\S+\.rs:\d+\.?", "", str(cause))
    return text.strip().rstrip(".!").strip()


_keep_thread_states = False
_kept_thread_states: set[int] = set()


def keep_thread_states() -> None:
    """From now on, give zenoh's threads that run :func:`on_zenoh_thread` callbacks a
    Python thread state for good, made on their first callback.

    zenoh-python enters Python through ``PyGILState_Ensure``; on a thread Python
    did not start, that creates a thread state on every call and deletes it on
    return. Keeping one spares that per sample (bench/bench_controller_floor.py
    measures with and without; bench/README.md has the figures it was chosen on).
    Only for processes that end with ``os._exit`` once their sessions are closed
    (the services): a kept thread state must not outlive the interpreter's
    finalization.
    """
    global _keep_thread_states
    _keep_thread_states = True


def _keeping_thread_state(callback: Callable) -> Callable:
    kept, get_ident = _kept_thread_states, threading.get_ident
    ensure = ctypes.pythonapi.PyGILState_Ensure

    def call(sample) -> None:
        if get_ident() not in kept:
            kept.add(get_ident())
            ensure()  # never released: the count stays above zero, the state lives on
        callback(sample)

    return call


def on_zenoh_thread(callback: Callable) -> zenoh.handlers.Callback:
    """A subscriber handler that runs ``callback`` on zenoh's receiving thread.

    zenoh-python otherwise runs a Python callback on a thread of its own, one more
    thread switch per sample; fine for callbacks that only decode and enqueue,
    which must not block or call back into zenoh.
    """
    if _keep_thread_states:
        callback = _keeping_thread_state(callback)
    return zenoh.handlers.Callback(callback, indirect=False)


#: In a listen endpoint, the name of the service that opens the session: one run
#: config serves every service of a host, each on a Unix socket of its own.
SERVICE_PLACEHOLDER = "{service}"
UNIX_STREAM = "unixsock-stream/"


def service_listen(endpoints: Sequence[str], service: str) -> list[str]:
    """A service's own listen endpoints: ``{service}`` replaced by its name. (A Unix
    socket that an earlier process of the service left behind, one that was killed,
    say, zenoh replaces itself: its lock file beside the socket says nobody holds it.)"""
    return [endpoint.replace(SERVICE_PLACEHOLDER, service) for endpoint in endpoints]


def parse_endpoints(value: EndpointsLike) -> list[str]:
    """Endpoints from a comma-separated string or a sequence of (comma-separated) strings.

    Each is checked for the form ``<protocol>/<address>``; IP protocols need a
    port (``tcp/127.0.0.1:7447``).
    """
    if value is None:
        return []
    items = [value] if isinstance(value, str) else list(value)
    out: list[str] = []
    for item in items:
        if not isinstance(item, str):
            raise ZenohConfigError(f"Zenoh endpoint must be a string, got {item!r}")
        for part in item.split(","):
            part = part.strip()
            if part:
                out.append(_check_endpoint(part))
    return out


def _check_endpoint(endpoint: str) -> str:
    m = _ENDPOINT_RE.match(endpoint)
    if not m:
        raise ZenohConfigError(
            f"bad Zenoh endpoint {endpoint!r}: expected <protocol>/<address>, "
            f"for instance {DEFAULT_ENDPOINT}"
        )
    if m["proto"] in _IP_PROTOCOLS:
        host, sep, port = m["addr"].rpartition(":")
        if not sep or not host or not port.isdigit() or int(port) > 65535:
            raise ZenohConfigError(
                f"bad Zenoh endpoint {endpoint!r}: expected {m['proto']}/<host>:<port>, "
                f"for instance {DEFAULT_ENDPOINT}"
            )
    return endpoint


def default_connect() -> list[str]:
    """Connect endpoints from ``ISP_HIL_ZENOH``, else ``tcp/127.0.0.1:7447``."""
    return parse_endpoints(os.environ.get(ENV_CONNECT) or DEFAULT_ENDPOINT)


def default_mode() -> str:
    """Session mode from ``ISP_HIL_ZENOH_MODE``, else ``client``."""
    return _check_mode(os.environ.get(ENV_MODE) or DEFAULT_MODE)


def _check_mode(mode: str) -> str:
    mode = str(mode).strip().lower()
    if mode not in MODES:
        raise ZenohConfigError(f"bad Zenoh mode {mode!r}: expected one of {', '.join(MODES)}")
    return mode


def zenoh_config(
    mode: str | None = None,
    connect: EndpointsLike = None,
    listen: EndpointsLike = None,
    *,
    gossip: bool = False,
    connect_timeout_ms: int | None = None,
    identity: Identity | None = None,
    access: dict | None = None,
) -> zenoh.Config:
    """A Zenoh config with multicast scouting off and explicit endpoints.

    - ``client`` (default): connects to ``connect`` (default from
      ``ISP_HIL_ZENOH``), listens nowhere.
    - ``peer``: connects to ``connect`` (same default), listens on ``listen``
      (default: nowhere); fails after ``connect_timeout_ms`` if no connect
      endpoint answers.
    - ``router``: listens on ``listen`` (default ``tcp/127.0.0.1:7447``),
      connects to ``connect`` (other routers; default: none, the environment
      is not read).

    ``gossip`` enables gossip scouting; only a mesh of peers behind a router
    needs it (on the router and on every peer), client sessions never do.

    ``identity`` (default: from ``ISP_HIL_ZENOH_CERTS``, if set) makes every link
    mutual TLS with that certificate; ``access``, on a router, its access-control
    rules (:func:`isp_hil.runtime.transport.security.access_control`).
    """
    mode = _check_mode(mode) if mode is not None else default_mode()
    if connect is None:
        connect_eps = [] if mode == "router" else default_connect()
    else:
        connect_eps = parse_endpoints(connect)
    if listen is None:
        listen_eps = [DEFAULT_ENDPOINT] if mode == "router" else []
    else:
        listen_eps = parse_endpoints(listen)
    if mode == "client":
        if listen_eps:
            raise ZenohConfigError("a Zenoh client does not listen; use mode peer or router")
        if not connect_eps:
            raise ZenohConfigError("a Zenoh client needs at least one connect endpoint")
    if mode == "router" and not listen_eps:
        raise ZenohConfigError("a Zenoh router needs at least one listen endpoint")

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", json.dumps(bool(gossip)))
    conf.insert_json5("connect/endpoints", json.dumps(connect_eps))
    conf.insert_json5("listen/endpoints", json.dumps(listen_eps))
    if mode == "peer" and connect_eps:
        timeout = PEER_CONNECT_TIMEOUT_MS if connect_timeout_ms is None else connect_timeout_ms
        conf.insert_json5("connect/timeout_ms", json.dumps(int(timeout)))
        conf.insert_json5("connect/exit_on_failure", "true")
    elif connect_timeout_ms is not None:
        conf.insert_json5("connect/timeout_ms", json.dumps(int(connect_timeout_ms)))
    if identity is None and mode != "router":
        identity = identity_from_env()
    if identity is not None:
        secure_config(conf, identity, listening=bool(listen_eps), access=access)
    return conf


def identity_from_env() -> Identity | None:
    """The certificate ``ISP_HIL_ZENOH_IDENTITY`` (default observer) of the folder
    ``ISP_HIL_ZENOH_CERTS``, or None when that is not set."""
    cert_dir = os.environ.get(ENV_CERTS)
    if not cert_dir:
        return None
    try:
        return Identity.load(cert_dir, os.environ.get(ENV_IDENTITY) or OBSERVER)
    except SecurityError as exc:
        raise ZenohConfigError(str(exc)) from exc


def open_session(
    mode: str | None = None,
    connect: EndpointsLike = None,
    listen: EndpointsLike = None,
    *,
    gossip: bool = False,
    wait: float = 0.0,
    identity: Identity | None = None,
    access: dict | None = None,
) -> zenoh.Session:
    """Open a Zenoh session with :func:`zenoh_config`.

    ``wait`` (s) keeps retrying while no router answers, for services started
    before their router. Raises :class:`ZenohUnreachableError` when nothing
    answered, with the endpoints in its message.
    """
    mode = _check_mode(mode) if mode is not None else default_mode()
    conf = zenoh_config(mode, connect, listen, gossip=gossip, identity=identity, access=access)
    if mode != "router":
        os.environ.setdefault("ZENOH_RUNTIME", RUNTIME)
    endpoints = json.loads(conf.get_json("connect/endpoints"))
    deadline = time.monotonic() + max(0.0, wait)
    delay = 0.05
    while True:
        try:
            return zenoh.open(conf)
        except zenoh.ZError as exc:
            text = str(exc)
            if mode == "router" and "listener" in text.lower():
                listen_eps = json.loads(conf.get_json("listen/endpoints"))
                raise ZenohSessionError(
                    f"Zenoh router cannot listen on {', '.join(listen_eps)}: "
                    f"{_short_zenoh_error(exc)}"
                ) from exc
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                if "connect" in text.lower():
                    raise ZenohUnreachableError(endpoints, mode, exc) from exc
                raise ZenohSessionError(
                    f"cannot open a Zenoh session (mode {mode}, connect "
                    f"{', '.join(endpoints) or '-'}): {_short_zenoh_error(exc)}"
                ) from exc
        time.sleep(min(delay, remaining))
        delay = min(delay * 2, 0.5)
        # a config is consumed by zenoh.open: rebuild it for the next try
        conf = zenoh_config(mode, connect, listen, gossip=gossip, identity=identity, access=access)


def run_router(
    listen_endpoints: EndpointsLike = None,
    connect: EndpointsLike = (),
    *,
    stop: threading.Event | None = None,
    on_ready: Callable[[zenoh.Session, list[str]], None] | None = None,
    identity: Identity | None = None,
    access: dict | None = None,
    gossip: bool = False,
) -> None:
    """Run a Zenoh router in this process (a Python session in router mode) until ``stop``.

    Without ``stop``, runs until SIGINT or SIGTERM (main thread only). ``gossip``: the
    router tells the peers connected to it where the others listen, so they link
    to each other directly.
    """
    listen_eps = parse_endpoints(listen_endpoints) if listen_endpoints else [DEFAULT_ENDPOINT]
    own_stop = stop is None
    stop = stop or threading.Event()
    previous = {}
    if own_stop and threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *_: stop.set())
    try:
        session = open_session(
            "router",
            connect=connect or [],
            listen=listen_eps,
            gossip=gossip,
            identity=identity,
            access=access,
        )
        try:
            if on_ready is not None:
                on_ready(session, listen_eps)
            while not stop.wait(0.5):
                pass
        finally:
            session.close()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def router_main(argv: Sequence[str] | None = None) -> int:
    """``isp-hil router [--listen EP] [--connect EP]``: a Zenoh router until SIGINT/SIGTERM."""
    parser = argparse.ArgumentParser(
        prog="isp-hil router",
        description="Zenoh router for ISP-HIL (a Python session in router mode, no zenohd).",
    )
    parser.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help=f"listen endpoint(s), repeatable or comma-separated (default {DEFAULT_ENDPOINT})",
    )
    parser.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="other routers to connect to, repeatable or comma-separated (default none)",
    )
    parser.add_argument(
        "--certs",
        metavar="DIR",
        help="a secured run's certificates (isp-hil certs): mutual TLS on every link and "
        "the run's per-service access control",
    )
    parser.add_argument(
        "--name",
        default=f"{ROUTER_PREFIX}local",
        help="this router's certificate, with --certs (default %(default)s)",
    )
    parser.add_argument(
        "--gossip",
        action="store_true",
        help="tell the peers connected here where the others listen, so that they link "
        "to each other directly (a mesh of peers on one host)",
    )
    args = parser.parse_args(argv)
    if args.gossip and args.certs:
        parser.error("--gossip with --certs: a peer link would bypass the access control")
    identity = access = None
    try:
        listen_eps = parse_endpoints(args.listen) or [DEFAULT_ENDPOINT]
        connect_eps = parse_endpoints(args.connect)
        if args.certs:
            identity = Identity.load(args.certs, args.name)
            # Any channel name: the rules are on the CAN identifiers.
            access = access_control(service_access("*"), router_names(args.certs))
    except (ZenohConfigError, SecurityError) as exc:
        parser.error(str(exc))
    zenoh.try_init_log_from_env()

    def ready(session: zenoh.Session, eps: list[str]) -> None:
        print(f"isp-hil router: listening on {', '.join(eps)} (zid {session.zid()})", flush=True)

    try:
        run_router(
            listen_eps,
            connect_eps,
            on_ready=ready,
            identity=identity,
            access=access,
            gossip=args.gossip,
        )
    except ZenohSessionError as exc:
        print(f"isp-hil router: {exc}", file=sys.stderr, flush=True)
        return 1
    print("isp-hil router: stopped", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(router_main())
