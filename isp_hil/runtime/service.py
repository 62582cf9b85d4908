"""What every ISP-HIL service shares: command line, structured logging, signals,
the Zenoh session, health, and one event queue fed by every input.

A service's ``main()`` is config -> session -> wire the model -> loop; what the
model is wired to is the process's :class:`Runtime`: its session, event queue,
health and counters. Every input enters through :meth:`Runtime.post` (or
:meth:`Runtime.post_many`, several read at once from a kernel socket): it is
queued for a loop that pulls ``next_event`` (as keelson's connectors do), or,
once the service runs :meth:`Runtime.run_inline`, handled at once on the thread
it arrived on, under the runtime's lock. The second saves a thread switch per
message (bench/bench_controller_floor.py measures both ways; bench/README.md has
the figures it was chosen on).
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import json
import logging
import os
import queue
import signal
import sys
import threading
import time
from collections.abc import Callable

import zenoh

from bus_schemas import keys, messages
from bus_schemas.drive_profile import DRIVE_NODE_IDS
from isp_hil.runtime.ratelimit import RateLimit
from isp_hil.runtime.runconfig import DRIVE_LAYOUTS, RunConfig, drive_processes, load_run_config
from isp_hil.runtime.scenario import ConfigError
from isp_hil.runtime.startup import startup_done
from isp_hil.runtime.transport.security import Identity, SecurityError
from isp_hil.runtime.transport.zenoh_session import (
    ZenohSessionError,
    keep_thread_states,
    on_zenoh_thread,
    open_session,
    service_listen,
)

#: Health at most this often, and at least as a service steps or waits: twice a second,
#: so that a reader showing it every second (start_all's progress) always has a new one.
HEALTH_PERIOD_S = 0.5
STARTUP_GRACE_S = 300.0
#: Steps that get the start-up grace: the first, and those in which the drives come on.
STARTUP_STEPS = 10
SWITCH_INTERVAL_S = 2e-4
#: How long a service retries its router: started beside it, not after it.
ROUTER_WAIT_S = 30.0


class JsonLogFormatter(logging.Formatter):
    """One JSON object a line. ``members``: the services of a group (``group_main``),
    whose own loggers' lines name them; every other line names ``service``."""

    def __init__(self, service: str, members: tuple[str, ...] = ()):
        super().__init__()
        self.service = service
        self.members = frozenset(members)

    def format(self, record: logging.LogRecord) -> str:
        entry = {
            "ts": round(record.created, 6),
            "service": record.name if record.name in self.members else self.service,
            "level": record.levelname,
            "msg": record.getMessage(),
        }
        entry.update(getattr(record, "fields", {}))
        if record.exc_info:
            entry["exc"] = self.formatException(record.exc_info)
        return json.dumps(entry, default=str)


def setup_logging(
    service: str, level: str = "INFO", members: tuple[str, ...] = ()
) -> logging.Logger:
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(JsonLogFormatter(service, members))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level)
    return logging.getLogger(service)


class ServiceError(RuntimeError):
    """A service cannot go on: the message says why."""


class Dispatch:
    """Inline handling's one-at-a-time: the lock, whether a handler runs, and the
    events that came meanwhile, for one runtime or for the runtimes of a group
    (``group_main``), which share one. A handler's publish reaches a group's other
    services at once, on its own thread (a local delivery): their events wait here
    until it has finished, so a handler never runs inside another's publish (the
    rack's frames go out before the plant's step runs), and one lock means no two
    threads take locks in two orders."""

    def __init__(self) -> None:
        self.lock = threading.RLock()
        self.busy = False
        self.pending: collections.deque[tuple[Runtime, tuple]] = collections.deque()

    def drain(self) -> None:
        pending = self.pending
        while pending:
            runtime, event = pending.popleft()
            runtime._handle(event)


class Runtime:
    """What one service (one process of a run) runs on: its session, its event queue,
    its health, its counters."""

    def __init__(
        self,
        name: str,
        config: RunConfig,
        session,
        log: logging.Logger | None = None,
        dispatch: Dispatch | None = None,
        shares_session: bool = False,
    ):
        self.name = name
        self.config = config
        self.session = session
        #: Other services of this process use the session too (a group).
        self.shares_session = shares_session
        self.log = log or logging.getLogger(name)
        self.events: queue.SimpleQueue = queue.SimpleQueue()
        self.stop = threading.Event()
        self.counters: dict[str, int] = {}
        self._count_lock = threading.Lock()
        self._reject_log = RateLimit(1.0)
        self.state = "starting"
        self.step = 0
        self.t = 0.0
        self._subscribers = []
        self._publishers: dict[str, object] = {}
        #: Samples this service put on each key (for the recorder's nothing-lost check).
        self.published: dict[str, int] = {}
        self._last_health = 0.0
        self._ready_token = None
        #: Inline handling (run_inline): the handler, its dispatch (lock and events that
        #: came while a handler ran; a group's services share one), what it raised, and
        #: the event that wakes the waiting thread.
        self._dispatch = dispatch if dispatch is not None else Dispatch()
        self._handler: Callable[[str, str, object], None] | None = None
        self.failure: BaseException | None = None
        self.wake = threading.Event()

    def info(self, msg: str, **fields) -> None:
        self.log.info(msg, extra={"fields": fields})

    def warn(self, msg: str, **fields) -> None:
        self.log.warning(msg, extra={"fields": fields})

    def count(self, name: str, n: int = 1) -> None:
        with self._count_lock:  # Zenoh callbacks count rejections on their own thread
            self.counters[name] = self.counters.get(name, 0) + n

    def reject(self, what: str, error: str, **fields) -> None:
        """Count a rejected input as ``rejected_<what>`` and log it, at most once a
        second per kind (a flood of garbage must not flood the log)."""
        self.count(f"rejected_{what}")
        if self._reject_log.admit(what) is not None:
            self.warn(
                f"rejected {what}",
                error=error,
                rejected_so_far=self.counters[f"rejected_{what}"],
                **fields,
            )

    def subscribe(
        self, key: str, kind: str, decode: Callable[[bytes], object] | None = None
    ) -> None:
        """Enqueue (kind, key, payload) for every sample on key: the bytes, or what
        ``decode`` makes of them. A payload ``decode`` refuses (``ValueError``) is
        counted and logged as ``rejected_<kind>`` and never reaches the loop."""
        post = self.post

        def on_sample(sample) -> None:
            key_expr, payload = str(sample.key_expr), sample.payload.to_bytes()
            if decode is None:
                post((kind, key_expr, payload))
                return
            try:
                value = decode(payload)
            except ValueError as exc:
                self.reject(kind, str(exc), key=key_expr, payload=payload[:32].hex())
                return
            post((kind, key_expr, value))

        self._subscribers.append(self.session.declare_subscriber(key, on_zenoh_thread(on_sample)))

    def watch_liveliness(self, key: str, kind: str, history: bool = False) -> None:
        """Enqueue (kind, key, alive) when a liveliness token on key appears (True)
        or goes (False): a process that died, a session that closed. ``history``:
        the tokens already there come first."""
        post = self.post

        def on_sample(sample) -> None:
            post((kind, str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT))

        sub = self.session.liveliness().declare_subscriber(
            key, on_zenoh_thread(on_sample), history=history
        )
        self._subscribers.append(sub)

    def post(self, event: tuple[str, str, object]) -> None:
        """Take one input (kind, key, payload): queue it, or hand it to the inline
        handler. A handler's exception stops the inline handling and is raised in
        the thread that runs :meth:`run_inline`."""
        d = self._dispatch
        with d.lock:
            if self._handler is None:
                self.events.put(event)
            elif d.busy:  # a local delivery of what a handler publishes: after it
                d.pending.append((self, event))
            else:
                d.busy = True
                try:
                    self._handle(event)
                    d.drain()
                finally:
                    d.busy = False

    def post_many(self, events: list[tuple[str, str, object]]) -> None:
        """Take several inputs, in order, as :meth:`post` would one by one, under one
        hold of the lock (what a socket reader read in one wake)."""
        d = self._dispatch
        with d.lock:
            if self._handler is None:
                put = self.events.put
                for event in events:
                    put(event)
            elif d.busy:
                d.pending.extend((self, event) for event in events)
            else:
                d.busy = True
                try:
                    for event in events:
                        self._handle(event)
                        d.drain()
                finally:
                    d.busy = False

    def _handle(self, event: tuple[str, str, object]) -> None:
        """One event through the handler; what it raises stops the inline handling
        (what comes after is dropped) and is raised by run_inline."""
        if self.failure is not None:
            return
        try:
            self._handler(*event)
        except BaseException as exc:  # noqa: BLE001 - re-raised by run_inline
            self.failure = exc
            self.wake.set()

    @contextlib.contextmanager
    def exclusive(self):
        """Hold off the inline handler, for work on its state from another thread.
        What this thread publishes meanwhile and receives itself (Zenoh delivers
        local samples at once, on the publishing thread) is handled after it."""
        d = self._dispatch
        with d.lock:
            if d.busy:
                yield
                return
            d.busy = True
            try:
                yield
                d.drain()
            finally:
                d.busy = False

    def handle_inline(self, handler: Callable[[str, str, object], None]) -> None:
        """From now on handle every event with ``handler(kind, key, payload)`` on the
        thread it arrives on (Zenoh's, a reader's), one at a time, instead of
        queueing it. Events queued so far go first."""
        with self.exclusive():
            self._handler = handler
            while True:
                try:
                    event = self.events.get_nowait()
                except queue.Empty:
                    break
                if event[0] != "stop":
                    self._dispatch.pending.append((self, event))

    def run_inline(
        self,
        handler: Callable[[str, str, object], None],
        finished: Callable[[], bool],
        *,
        period_s: float = HEALTH_PERIOD_S,
        on_wake: Callable[[], None] | None = None,
        stall_timeout: Callable[[], float] | None = None,
        describe: Callable[[], str] = str,
    ) -> None:
        """:meth:`handle_inline` until ``finished()`` (checked :meth:`exclusive`) or a
        stop signal, while the calling thread waits.

        At least every ``period_s``, or when a handler sets :attr:`wake`, the
        waiting thread calls ``on_wake()`` (without the lock, so it may block, e.g.
        for the vessel's motion) and publishes health. It raises what a handler
        raised, and, with ``stall_timeout``, a ServiceError once :attr:`step` has
        not moved for ``stall_timeout()`` seconds (``describe()`` says where it stood).
        """
        self.handle_inline(handler)
        last_step, since = self.step, time.monotonic()
        try:
            while True:
                self.wake.wait(period_s)
                self.wake.clear()
                if on_wake is not None and self.failure is None and not self.stop.is_set():
                    on_wake()
                with self.exclusive():
                    if self.failure is not None:
                        raise self.failure
                    if self.stop.is_set() or finished():
                        return
                    self.health()
                    step = self.step
                now = time.monotonic()
                if step != last_step:
                    last_step, since = step, now
                elif stall_timeout is not None and now - since >= stall_timeout():
                    raise ServiceError(f"lockstep stalled in cycle {step} ({describe()})")
        finally:
            self.end_inline()

    def end_inline(self) -> None:
        """Stop handling events inline: what comes from now on is dropped (the run is
        over; what it saves must not change meanwhile)."""
        d = self._dispatch
        with d.lock:
            others = [entry for entry in d.pending if entry[0] is not self]
            d.pending.clear()
            d.pending.extend(others)
            self._handler = _ignore

    def run_lockstep(
        self,
        handler: Callable[[str, str, object], None],
        barrier,
        *,
        on_wake: Callable[[], None] | None = None,
        describe: Callable[[], str] = str,
        after: Callable[[], bool] | None = None,
    ) -> None:
        """:meth:`run_inline` until ``barrier`` (an :class:`isp_hil.runtime.clock.StepBarrier`)
        has run its last step (and ``after()`` holds, for what comes after it). A
        step that waits longer than the step timeout is a stall, reported with the
        parties it waits for."""

        def where() -> str:
            extra = describe()
            waiting = ", ".join(barrier.missing()) or "its own inputs"
            return f"waiting for {waiting}" + (f"; {extra}" if extra else "")

        self.run_inline(
            handler,
            lambda: barrier.finished and (after is None or after()),
            on_wake=on_wake,
            stall_timeout=self.step_timeout,
            describe=where,
        )

    def publish(self, key: str, payload: bytes) -> None:
        pub = self._publishers.get(key)
        if pub is None:
            # Blocking congestion control: lockstep must never drop a message.
            pub = self.session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK
            )
            self._publishers[key] = pub
        pub.put(payload)
        self.published[key] = self.published.get(key, 0) + 1

    def health(self, state: str | None = None, force: bool = False) -> None:
        if state is not None and state != self.state:
            self.state = state
            force = True
        now = time.monotonic()
        if force or now - self._last_health >= HEALTH_PERIOD_S:
            self._last_health = now
            self.publish(
                keys.health(self.name),
                messages.encode_health(self.name, self.state, self.step, self.t, self.counters),
            )

    def ready(self) -> None:
        """Health "ready", and a ``keys.ready`` liveliness token held from now on:
        the plant waits for the others' tokens, which it gets as it subscribes, not
        at their next health a second later."""
        self.health("ready")
        if self._ready_token is None:
            self._ready_token = self.session.liveliness().declare_token(keys.ready(self.name))

    def next_event(self, timeout: float | None):
        """The next event, or None after timeout; publishes health meanwhile, so a
        service blocked waiting still shows it is alive."""
        self.health()  # rate-limited: at most once a HEALTH_PERIOD_S
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            wait = (
                HEALTH_PERIOD_S
                if deadline is None
                else min(HEALTH_PERIOD_S, deadline - time.monotonic())
            )
            try:
                return self.events.get(timeout=max(0.0, wait))
            except queue.Empty:
                self.health()
                if deadline is not None and time.monotonic() >= deadline:
                    return None

    def step_timeout(self) -> float:
        """How long a lockstep service waits for the next event: longer in the first
        steps, while the other services start and the drives come on."""
        extra = STARTUP_GRACE_S if self.step < STARTUP_STEPS else 0.0
        return self.config.run.step_timeout_s + extra

    def close(self) -> None:
        for sub in self._subscribers:
            sub.undeclare()
        for pub in self._publishers.values():
            pub.undeclare()
        if self._ready_token is not None:
            self._ready_token.undeclare()


def torque_key_node(runtime: Runtime, key: str) -> int | None:
    """The drive of a torque key, or None (counted, logged) for a key of no drive."""
    try:
        node = keys.node_of_drive_key(key)
    except ValueError as exc:
        runtime.reject("torque", str(exc), key=key)
        return None
    if node not in DRIVE_NODE_IDS:
        runtime.reject("torque", f"no drive {node}", key=key)
        return None
    return node


#: Each drive layout's processes and the nodes each carries.
_DRIVE_PROCESSES = {layout: drive_processes(layout) for layout in DRIVE_LAYOUTS}


def drive_torques(runtime: Runtime, kind: str, key: str, msg) -> list:
    """The drives' torques an event brings, as ``(node id, DriveTorque)``: a drive's
    own (``"torque"``, ``keys.drive_torque``) or each of a rack's (``"rack_torque"``,
    ``keys.rack_torque``, whose nodes must be those the run gives that process).
    Nothing for another event, or for one rejected (counted, logged)."""
    if kind == "torque":
        node = torque_key_node(runtime, key)
        return [] if node is None else [(node, msg)]
    if kind != "rack_torque":
        return []
    try:
        process = keys.process_of_rack_key(key)
    except ValueError as exc:
        runtime.reject("torque", str(exc), key=key)
        return []
    nodes = _DRIVE_PROCESSES[runtime.config.run.drives].get(process, ())
    torques = msg.torques()
    if not all(n in nodes for n, _ in torques):
        runtime.reject(
            "torque", f"drives {[n for n, _ in torques]} are not all {process}'s", key=key
        )
        return []
    return torques


def _ignore(kind: str, key: str, payload: object) -> None:
    """The inline handler once a service has finished: late inputs are dropped."""


def process_cpu_s(pid: int | str = "self") -> float:
    """CPU time (user + system, s) a process has used, from /proc."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rpartition(")")[2].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _save_published(runtime: Runtime, cpu_name: str | None = None) -> None:
    """The samples published per key (published/NAME.json), the counters, rejections
    included (counters/NAME.json), and the process's CPU time (cpu/NAME.json; a
    group's under its own name, once, ``cpu_name=""`` for its members)."""
    cpu_name = runtime.name if cpu_name is None else cpu_name
    saved = [
        ("published", runtime.name, runtime.published),
        ("counters", runtime.name, runtime.counters),
    ]
    if cpu_name:
        saved.append(("cpu", cpu_name, {"cpu_s": process_cpu_s()}))
    try:
        for folder, name, data in saved:
            out = runtime.config.run_dir / folder
            out.mkdir(parents=True, exist_ok=True)
            (out / f"{name}.json").write_text(json.dumps(data, indent=1))
    except OSError as exc:
        runtime.warn("cannot save published counts", error=str(exc))


def service_main(
    name: str,
    run: Callable[[Runtime], int],
    argv=None,
    extra_args: Callable[[argparse.ArgumentParser], None] | None = None,
    description: str = "",
    name_of: Callable[[argparse.Namespace], str] | None = None,
) -> int:
    """Parse the command line, load the run config, open Zenoh, run, shut down cleanly.
    ``name_of`` names the service from its arguments (default: ``name``).

    Exit codes: 0 done, 1 failed while running, 2 bad config, 3 bus unreachable.
    Once the session is open it ends the process itself (``os._exit``).
    """
    parser = argparse.ArgumentParser(prog=f"isp-hil service {name}", description=description)
    parser.add_argument("--config", required=True, metavar="FILE", help="run config (TOML)")
    parser.add_argument("--log-level", default="INFO")
    if extra_args:
        extra_args(parser)
    args = parser.parse_args(argv)
    full_name = name_of(args) if name_of else name
    log = _setup_process(full_name, args.log_level)
    opened = _open_run(args.config, full_name, log)
    if isinstance(opened, int):
        return opened
    config, session = opened
    runtime = Runtime(full_name, config, session, log)
    runtime.args = args
    # Held while the process lives: its death is seen by liveliness subscribers at once.
    alive = session.liveliness().declare_token(keys.alive(full_name))
    previous = _stop_on_signals([runtime])
    startup_done()  # the imports are in (isp_hil.cli held collection off for them)
    try:
        code = _run_service(runtime, run)
    finally:
        alive.undeclare()
        session.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    _leave(code)


def group_main(
    group: str,
    members: list[tuple[str, Callable[[Runtime], int], argparse.Namespace]],
    config_path: str,
    log_level: str = "INFO",
) -> int:
    """Several services in one process: each ``(name, run, args)`` runs as
    :func:`service_main` would run it, on a thread of its own, with a runtime of its
    own (its name, health, tokens, counters, published/NAME.json), and all share one
    Zenoh session and one :class:`Dispatch`. What one publishes reaches the others as
    a local delivery, on the publishing thread: no socket, no other process to wake;
    it is handled once the handler that published it has finished. A member that
    fails stops the others. The process's CPU time is saved once, as
    cpu/GROUP.json. Secured runs cannot group: each service presents its own
    certificate to the routers' access control. Exit codes as service_main's (the
    highest of the members')."""
    names = tuple(name for name, _, _ in members)
    log = _setup_process(group, log_level, names)
    opened = _open_run(config_path, group, log, secured_ok=False)
    if isinstance(opened, int):
        return opened
    config, session = opened
    dispatch = Dispatch()
    runtimes = []
    for name, _, args in members:
        runtime = Runtime(
            name, config, session, logging.getLogger(name), dispatch=dispatch, shares_session=True
        )
        runtime.args = args
        runtimes.append(runtime)
    alive = [session.liveliness().declare_token(keys.alive(name)) for name in names]
    previous = _stop_on_signals(runtimes)
    codes: dict[str, int] = {}

    def run_member(runtime: Runtime, run: Callable[[Runtime], int]) -> None:
        codes[runtime.name] = code = _run_service(runtime, run, cpu_name="")
        if code:  # the others would wait for it until their step timeout
            for other in runtimes:
                other.stop.set()
                other.events.put(("stop", "", b""))
                other.wake.set()

    threads = [
        threading.Thread(target=run_member, args=(runtime, run), name=runtime.name)
        for runtime, (_, run, _) in zip(runtimes, members, strict=True)
    ]
    startup_done()
    try:
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
        try:
            out = config.run_dir / "cpu"
            out.mkdir(parents=True, exist_ok=True)
            (out / f"{group}.json").write_text(json.dumps({"cpu_s": process_cpu_s()}))
        except OSError as exc:
            log.warning(f"cannot save the CPU time: {exc}")
    finally:
        for token in alive:
            token.undeclare()
        session.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    _leave(max(codes.values(), default=1))


def _setup_process(name: str, log_level: str, members: tuple[str, ...] = ()) -> logging.Logger:
    # Zenoh delivers on its own threads: hand the GIL over quickly, so a frame never
    # waits the default 5 ms for a busy main thread.
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    keep_thread_states()  # this process ends with os._exit, after its session closed
    return setup_logging(name, log_level, members)


def _open_run(config_path: str, name: str, log: logging.Logger, secured_ok: bool = True):
    """(config, session), or the exit code: 2 for a bad config, 3 for no bus."""
    try:
        config = load_run_config(config_path)
    except ConfigError as exc:
        log.error(f"bad config: {exc}")
        return 2
    if config.zenoh.certs and not secured_ok:
        log.error("bad config: a group of services cannot run secured (one certificate each)")
        return 2
    try:
        identity = Identity.load(config.zenoh.certs, name) if config.zenoh.certs else None
        # open_session disables multicast scouting; the endpoints are the run config's.
        session = open_session(
            config.zenoh.mode,
            config.zenoh.connect,
            service_listen(config.zenoh.listen, name) or None,
            gossip=config.zenoh.mode == "peer",  # a mesh of peers meets through gossip
            wait=ROUTER_WAIT_S,
            identity=identity,
        )
    except SecurityError as exc:
        log.error(f"bad config: {exc}")
        return 2
    except ZenohSessionError as exc:
        log.error(f"bus unreachable: {exc}")
        return 3
    return config, session


def _stop_on_signals(runtimes: list[Runtime]) -> dict:
    """SIGINT and SIGTERM stop every runtime; returns the handlers they replaced."""

    def stop(_sig, _frame) -> None:
        for runtime in runtimes:
            runtime.stop.set()
            runtime.events.put(("stop", "", b""))
            runtime.wake.set()

    return {sig: signal.signal(sig, stop) for sig in (signal.SIGINT, signal.SIGTERM)}


def _run_service(
    runtime: Runtime, run: Callable[[Runtime], int], cpu_name: str | None = None
) -> int:
    """run(runtime), its failure logged; then its last health, and what it saves."""
    code = 1
    try:
        code = run(runtime)
    except ServiceError as exc:
        runtime.log.error(str(exc))
        runtime.health("failed", force=True)
        code = 1
    except Exception:
        runtime.log.exception("unexpected error")
        code = 1
    finally:
        if runtime.stop.is_set():
            runtime.info("stopped by signal")
        runtime.health("stopped" if code == 0 else "failed", force=True)
        runtime.close()
        _save_published(runtime, cpu_name)
    return code


def _leave(code: int):
    # Everything is saved and the session closed. Leave without the interpreter's
    # finalization: a Zenoh thread still about to call into Python would be unwound
    # through Rust frames there, and the process abort ("exception not rethrown").
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
