"""The recorder as an ISP-HIL service: every sample under ``isp/v1/**`` into one MCAP file.

``isp-hil service recorder --config run.toml [--out FILE.mcap]`` (default
``<run_dir>/recording.mcap``). The Zenoh callback only stamps the sample with
its arrival time (``time.time_ns()``) and enqueues it; the service's loop
puts each control cycle in the bus's order (``CycleOrder``: SYNC, then the
cycle's frames by CAN identifier, then its other samples) and writes it
(``isp_hil.runtime.recording.McapRecorder``: raw, decoded and rejected channels), so a
slow disk never stalls the Zenoh session, whose routers block their publishers
when a subscriber falls behind. Log times are made non-decreasing, so file order
and log-time order agree. A CAN frame, on the key of its identifier, is recorded
under its channel's (``keys.gathered``); a burst of frames (``keys.can_burst``) as
its frames, each as if it had come on its own key, with the burst's arrival time
(``CycleOrder``, ``McapRecorder.write``): the recording, its per-cycle order and
its counts are those of the same frames sent one by one. A malformed burst is
recorded as a rejected sample of the channel (counted in "rejected", logged). Its
own health samples are not recorded (the subscription takes other sessions'
samples only).

Health "ready" once subscribed, then every second with counters (samples,
rejected, queued). On SIGINT/SIGTERM it stops listening, writes what is still
queued, finishes the file and writes ``<out>.counts.json`` (MCAP messages per
topic). After a SIGKILL, ``isp-hil recover`` rebuilds the file; about half a
second of samples is lost, plus whatever was still queued (health: "queued").
The decoded channels are a large part of what writing a CAN frame costs;
``--no-decoded`` leaves them out (bench/README.md has the figures).
"""

from __future__ import annotations

import json
import queue
import sys
import time
from pathlib import Path

from bus_schemas import keys
from isp_hil.runtime.recording import DEFAULT_CHUNK_SECONDS, CycleOrder, McapRecorder
from isp_hil.runtime.service import Runtime, ServiceError, service_main
from isp_hil.runtime.transport.zenoh_session import on_zenoh_thread

SAMPLE = "sample"
#: A cycle held for its order is written once nothing has come for this long.
QUIET_FLUSH_S = 1.0


def counts_path(out: Path) -> Path:
    return out.with_name(out.name + ".counts.json")


def extra_args(parser) -> None:
    parser.add_argument(
        "--out", metavar="FILE.mcap", help="output file (default <run_dir>/recording.mcap)"
    )
    parser.add_argument(
        "--chunk-seconds",
        type=float,
        default=DEFAULT_CHUNK_SECONDS,
        metavar="S",
        help="close a chunk at least this often: what a crash may cost (default %(default)s)",
    )
    parser.add_argument(
        "--compression", choices=("zstd", "lz4", "none"), default="zstd", help="chunk compression"
    )
    parser.add_argument(
        "--no-decoded",
        action="store_true",
        help="raw and rejected channels only (no DBC / MAVLink decoding: cheaper)",
    )


def run(runtime: Runtime) -> int:
    args = runtime.args
    out = Path(args.out) if args.out else runtime.config.run_dir / "recording.mcap"
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        recorder = McapRecorder(
            out,
            chunk_seconds=args.chunk_seconds,
            compression=args.compression,
            decoded=not args.no_decoded,
            metadata={"service": runtime.name, "key_expr": keys.ALL},
        )
    except (OSError, ValueError) as exc:
        raise ServiceError(f"cannot record to {out}: {exc}") from exc
    events = runtime.events

    def on_sample(sample) -> None:
        events.put(
            (
                SAMPLE,
                keys.gathered(str(sample.key_expr)),
                (time.time_ns(), sample.payload.to_bytes()),
            )
        )

    import zenoh

    # Other sessions' samples only: the recorder's own health stays out of the file.
    subscriber = runtime.session.declare_subscriber(
        keys.ALL, on_zenoh_thread(on_sample), allowed_origin=zenoh.Locality.REMOTE
    )
    runtime.info("recording", out=str(out), key_expr=keys.ALL)
    last_ns = 0
    order = CycleOrder()

    def write_items(items) -> None:
        nonlocal last_ns
        for key, payload, t_ns in items:
            last_ns = max(last_ns, t_ns)  # log times non-decreasing in file order
            recorder.write(key, payload, last_ns)

    def write(key: str, stamped: tuple[int, bytes]) -> None:
        t_ns, payload = stamped
        write_items(order.push(key, payload, t_ns))

    def update_counters() -> None:
        runtime.counters = {
            "samples": recorder.samples,
            "rejected": recorder.rejected,
            "queued": events.qsize(),
            "chunks": recorder.chunks_closed,
        }

    try:
        update_counters()
        runtime.ready()
        last_sample = time.monotonic()
        while not runtime.stop.is_set():
            event = runtime.next_event(0.25)
            update_counters()
            if event is None:
                if time.monotonic() - last_sample >= QUIET_FLUSH_S:
                    write_items(order.flush())  # the bus is quiet: the cycle is over
                continue
            kind, key, payload = event
            if kind == "stop":
                break
            if kind == SAMPLE:
                last_sample = time.monotonic()
                write(key, payload)
    finally:
        subscriber.undeclare()
        while True:  # what arrived before the subscriber went
            try:
                kind, key, payload = events.get_nowait()
            except queue.Empty:
                break
            if kind == SAMPLE:
                write(key, payload)
        write_items(order.flush())
        counts = recorder.finish()
        counts_path(out).write_text(json.dumps(dict(sorted(counts.items())), indent=2) + "\n")
        update_counters()
        runtime.info(
            "recording finished",
            out=str(out),
            samples=recorder.samples,
            rejected=recorder.rejected,
            messages=sum(counts.values()),
        )
    return 0


def main(argv=None) -> int:
    return service_main("recorder", run, argv, extra_args=extra_args, description=__doc__)


if __name__ == "__main__":
    sys.exit(main())
