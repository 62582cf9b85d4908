"""MCAP recordings of a run: the recorder, the recovery of a file cut short, and a reader.

``McapRecorder(path).write(key, payload, log_time_ns)`` turns each Zenoh sample
into MCAP messages through ``bus_schemas.mcap_channels.SampleDecoder`` (raw,
decoded and rejected channels; JSON messages with JSON schemas) and writes them
in compressed chunks. A CAN burst (``keys.can_burst``: several frames in one
sample) is recorded as its frames, each as if it had come alone (under the
channel's key, with the burst's log time), here and in ``CycleOrder``: a
recording of a run with bursts is the one without, and has no burst channel.

What a crash costs: the open chunk lives in memory only. A chunk is closed, and
the file object flushed to the operating system, before a message whose log
time is ``chunk_seconds`` or more after the chunk's first message, and by a
watchdog thread once a chunk has been open ``chunk_seconds`` of wall time; so a
SIGKILL loses at most about ``1.25 * chunk_seconds`` of messages (0.6 s at the
default 0.5 s). The file is not fsync'ed: a power cut may lose what the
operating system had not yet written. Smaller chunks compress less well.

A file cut short (no footer) cannot be opened by mcap's seeking reader;
``recover(src, dst)`` rewrites every complete chunk of it into a valid file.
"""

from __future__ import annotations

import logging
import math
import threading
import time
import warnings
from collections import Counter
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import NamedTuple

from mcap import writer as mcap_writer
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Chunk, DataEnd, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from bus_schemas import can_frame, keys, mcap_channels
from bus_schemas.drive_profile import SYNC_ID
from isp_hil.runtime.ratelimit import RateLimit

log = logging.getLogger(__name__)
_bad_burst_log = RateLimit(5.0)

DEFAULT_CHUNK_SECONDS = 0.5
#: mcap's own size limit of a chunk, bytes (uncompressed); the time limit usually comes first.
CHUNK_BYTES = 1 << 20
#: Name of the metadata record that says which recorder wrote a file.
METADATA_NAME = "isp_hil"


_CAN_KEYS = keys.can_frames("")  # the channels' keys, as the recorder gathers frames


class _Cycle:
    """One bus cycle being gathered: its SYNC (None before the first) and the
    sender's stamp of it, its CAN frames as (id, arrival, stamp, item), its other samples."""

    __slots__ = ("sync", "stamp", "frames", "others")

    def __init__(self, sync: tuple | None, stamp: float) -> None:
        self.sync, self.stamp = sync, stamp
        self.frames: list[tuple[int, int, float, tuple]] = []
        self.others: list[tuple] = []

    def items(self) -> list[tuple]:
        self.frames.sort(key=lambda f: f[:2])
        out = [] if self.sync is None else [self.sync]
        return out + [f[3] for f in self.frames] + self.others


class CycleOrder:
    """The samples of a run in the order a real bus defines it, whatever order they
    arrived in: cycle by cycle (a SYNC frame opens a cycle and stays its first
    frame), the cycle's other CAN frames by arbitration identifier, lowest first
    (frames of one identifier in arrival order), then its other samples in arrival
    order. Items are (key, payload, log_time_ns).

    A frame belongs to the cycle of the last SYNC sent before it, by the senders'
    stamps (``bus_schemas.can_frame``): a router that forwards SYNC k to a drive
    before it forwards it here (it was preempted in between, or a queue was full)
    lets that drive's answer arrive first, and a frame of cycle k may arrive after
    SYNC k+1 the same way. So a cycle is held until the SYNC after next, and
    arrival order decides only between equal stamps. The stamps are the hosts'
    clocks: across hosts they must agree to within a cycle. ``push`` returns what
    is complete; ``flush`` returns the rest.

    A CAN burst (``keys.can_burst``) is pushed as its frames, in order, each as a
    frame on the channel's key with the burst's log time, so the order is the one
    the frames would have had one by one. A malformed burst stays one sample (an
    other sample of the cycle), which ``McapRecorder.write`` rejects."""

    def __init__(self, sync_id: int = SYNC_ID):
        self._sync_id = sync_id
        self._cycles = [_Cycle(None, -math.inf)]  # oldest first; at most two held
        self._arrivals = 0

    def push(self, key: str, payload: bytes, log_time_ns: int) -> list[tuple]:
        if keys.is_can_burst(key):
            try:
                frames = can_frame.split_burst(payload)
            except can_frame.CanFrameError:
                self._cycles[-1].others.append((key, payload, log_time_ns))
                return []
            channel = keys.can_channel_key(key)
            out: list[tuple] = []
            for frame in frames:
                out += self._push(channel, frame, log_time_ns)
            return out
        return self._push(key, payload, log_time_ns)

    def _push(self, key: str, payload: bytes, log_time_ns: int) -> list[tuple]:
        item = (key, payload, log_time_ns)
        frame = self._frame(key, payload)
        cycles = self._cycles
        if frame is None:
            cycles[-1].others.append(item)
            return []
        can_id, stamp = frame
        if can_id == self._sync_id:
            cycle, last = _Cycle(item, stamp), cycles[-1]
            cycle.frames = [f for f in last.frames if f[2] > stamp]  # sent after this SYNC
            if cycle.frames:
                last.frames = [f for f in last.frames if f[2] <= stamp]
            cycles.append(cycle)
            return cycles.pop(0).items() if len(cycles) > 2 else []
        self._arrivals += 1
        i = len(cycles) - 1
        while i and stamp < cycles[i].stamp:  # sent before that SYNC: in a cycle before
            i -= 1
        cycles[i].frames.append((can_id, self._arrivals, stamp, item))
        return []

    def flush(self) -> list[tuple]:
        out = [item for cycle in self._cycles for item in cycle.items()]
        self._cycles = [_Cycle(None, -math.inf)]
        return out

    @staticmethod
    def _frame(key: str, payload: bytes) -> tuple[int, float] | None:
        """(identifier, sender's stamp) of a CAN frame sample (bus_schemas.can_frame), else None."""
        if (
            not key.startswith(_CAN_KEYS)
            or len(payload) < can_frame.HEADER_SIZE
            or payload[0] != can_frame.VERSION
        ):
            return None
        header = can_frame.HEADER.unpack_from(payload)
        return header[3], header[4]


class RecordingError(RuntimeError):
    """A file that is not an MCAP recording, or one that cannot be read as asked."""


def compression_type(name: str) -> CompressionType:
    """mcap's compression for "zstd", "lz4" or "none"; falls back (with a warning) to
    lz4, then none, when the library for the one asked for is missing."""
    name = name.lower()
    if name not in ("zstd", "lz4", "none"):
        raise ValueError(f"compression must be zstd, lz4 or none, got {name!r}")
    have = {
        "zstd": mcap_writer.zstandard is not None,
        "lz4": mcap_writer.lz4 is not None,
        "none": True,
    }
    order = {"zstd": ["zstd", "lz4", "none"], "lz4": ["lz4", "none"], "none": ["none"]}[name]
    chosen = next(c for c in order if have[c])
    if chosen != name:
        warnings.warn(
            f"MCAP compression {name} unavailable (install "
            f"{'zstandard' if name == 'zstd' else 'lz4'}): using {chosen}",
            RuntimeWarning,
            stacklevel=3,
        )
    return {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4}.get(
        chosen, CompressionType.NONE
    )


class McapRecorder:
    """Write Zenoh samples to an MCAP file; ``write`` is thread-safe.

    ``decoded=False`` leaves out the decoded channels; ``watchdog=False`` closes
    chunks on log time only (for writers that are not live).
    """

    def __init__(
        self,
        path: str | Path,
        chunk_seconds: float = DEFAULT_CHUNK_SECONDS,
        compression: str = "zstd",
        *,
        decoded: bool = True,
        watchdog: bool = True,
        metadata: dict[str, str] | None = None,
    ):
        if not chunk_seconds > 0:
            raise ValueError(f"chunk_seconds must be > 0, got {chunk_seconds}")
        self.path = Path(path)
        self.chunk_seconds = float(chunk_seconds)
        self._chunk_ns = int(chunk_seconds * 1e9)
        self._compression = compression_type(compression)
        self._file = open(self.path, "wb")  # noqa: SIM115 (closed by finish)
        self._writer = Writer(self._file, chunk_size=CHUNK_BYTES, compression=self._compression)
        self._writer.start(library=f"isp-hil recorder ({mcap_writer.LIBRARY_IDENTIFIER})")
        info = {
            "recorder": "isp_hil.runtime.recording.McapRecorder",
            "keys": mcap_channels.SCHEMA_PREFIX,
        }
        info.update(metadata or {})
        self._writer.add_metadata(METADATA_NAME, {k: str(v) for k, v in info.items()})
        self._file.flush()
        self.decoder = mcap_channels.SampleDecoder(decoded=decoded)
        self._lock = threading.Lock()
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._counts: Counter[str] = Counter()
        self.samples = 0
        self.chunks_closed = 0
        self._chunk_first_log: int | None = None  # log time of the open chunk's first message
        self._chunk_opened_at = 0.0  # monotonic time the open chunk got its first message
        self._finished = False
        self._stop = threading.Event()
        self._watchdog = None
        if watchdog:
            self._watchdog = threading.Thread(
                target=self._watch, name="mcap-chunk-watchdog", daemon=True
            )
            self._watchdog.start()

    # --- writing ------------------------------------------------------------------------------

    def write(self, key: str, payload: bytes, log_time_ns: int) -> int:
        """Record one sample; returns how many MCAP messages it gave.

        A CAN burst (``keys.can_burst``) is recorded as its frames, each one sample
        on the channel's key (``keys.can_frames``) with this log time; a malformed
        burst as one rejected sample of the channel (logged, rate-limited)."""
        if keys.is_can_burst(key):
            return self._write_burst(key, payload, log_time_ns)
        with self._lock:  # the decoder too: a MAVLink stream must be parsed in write order
            if self._finished:
                raise ValueError(f"recording {self.path} is finished")
            records = self.decoder.channel_for(key, payload)
            self._add(key, records, log_time_ns)
        return len(records)

    def _write_burst(self, key: str, payload: bytes, log_time_ns: int) -> int:
        channel = keys.can_channel_key(key)
        try:
            frames = can_frame.split_burst(payload)
        except can_frame.CanFrameError as exc:
            _bad_burst_log.warning(
                log, "%s: malformed CAN burst on %s, recorded as rejected: %s", self.path, key, exc
            )
            with self._lock:
                if self._finished:
                    raise ValueError(f"recording {self.path} is finished") from None
                record = self.decoder.reject(channel, bytes(payload), f"CAN burst: {exc}", False)
                self._add(channel, [record], log_time_ns)
            return 1
        return sum(self.write(channel, frame, log_time_ns) for frame in frames)

    def _add(self, key: str, records: list[mcap_channels.Record], log_time_ns: int) -> None:
        """Write one sample's records (lock held)."""
        first = self._chunk_first_log
        if first is not None and log_time_ns - first >= self._chunk_ns:
            self._close_chunk()
        if self._chunk_first_log is None:
            self._chunk_first_log = log_time_ns
            self._chunk_opened_at = time.monotonic()
        for rec in records:
            channel_id = self._channel(key, rec)
            self._writer.add_message(
                channel_id,
                log_time=log_time_ns,
                data=mcap_channels.to_json_bytes(rec.message),
                publish_time=log_time_ns,
                sequence=self._counts[rec.topic] & 0xFFFFFFFF,
            )
            self._counts[rec.topic] += 1
        self.samples += 1

    def _channel(self, key: str, rec: mcap_channels.Record) -> int:
        channel_id = self._channels.get(rec.topic)
        if channel_id is None:
            schema_id = self._schemas.get(rec.schema_name)
            if schema_id is None:
                schema_id = self._writer.register_schema(
                    rec.schema_name, "jsonschema", mcap_channels.to_json_bytes(rec.schema)
                )
                self._schemas[rec.schema_name] = schema_id
            channel_id = self._writer.register_channel(
                rec.topic, "json", schema_id, mcap_channels.channel_metadata(key, rec.topic)
            )
            self._channels[rec.topic] = channel_id
        return channel_id

    def _close_chunk(self) -> None:
        """Write the open chunk and hand the bytes to the OS (lock held)."""
        flush = getattr(self._writer, "flush", None)
        if flush is not None:
            flush()  # mcap >= 1.6: finishes the chunk in progress, flushes the file object
        else:  # older mcap: the same, through the private method flush() calls
            self._writer._Writer__finalize_chunk()
            self._file.flush()
        self._chunk_first_log = None
        self.chunks_closed += 1

    def _watch(self) -> None:
        period = self.chunk_seconds / 4
        while not self._stop.wait(period):
            with self._lock:
                if (
                    not self._finished
                    and self._chunk_first_log is not None
                    and time.monotonic() - self._chunk_opened_at >= self.chunk_seconds
                ):
                    self._close_chunk()

    def flush(self) -> None:
        """Close the open chunk now."""
        with self._lock:
            if not self._finished and self._chunk_first_log is not None:
                self._close_chunk()

    def counts(self) -> dict[str, int]:
        """MCAP messages written, per topic."""
        with self._lock:
            return dict(self._counts)

    @property
    def rejected(self) -> int:
        return sum(self.decoder.rejected.values())

    def finish(self) -> dict[str, int]:
        """Write the summary and footer and close the file (again: no-op); returns counts()."""
        self._stop.set()
        if self._watchdog is not None and self._watchdog is not threading.current_thread():
            self._watchdog.join()
        with self._lock:
            if not self._finished:
                self._finished = True
                self._writer.finish()
                self._file.close()
            return dict(self._counts)

    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(self, *exc) -> None:
        self.finish()


# --- recovery --------------------------------------------------------------------------------


def recover(src: str | Path, dst: str | Path) -> dict:
    """Rewrite a recording cut short (no footer, a torn last chunk) into a valid file.

    Keeps every complete chunk (its CRC checked), the schemas, channels and
    messages in them, unchunked messages, metadata and attachments; stops at the
    first record that is cut or corrupt. A complete file is rewritten as it is.
    Returns counts: messages, chunks, chunks_dropped, schemas, channels,
    metadata, per-topic messages, whether the source was complete, the error it
    stopped at, the log time range.
    """
    src, dst = Path(src), Path(dst)
    if src.resolve() == dst.resolve():
        raise ValueError("recover needs a destination other than its source")
    report: dict = {
        "source": str(src),
        "output": str(dst),
        "complete": False,
        "stopped_at": None,
        "messages": 0,
        "chunks": 0,
        "chunks_dropped": 0,
        "schemas": 0,
        "channels": 0,
        "metadata": 0,
        "attachments": 0,
        "topics": {},
        "start_ns": None,
        "end_ns": None,
    }
    topics: Counter[str] = Counter()
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    channel_topic: dict[int, str] = {}
    pending_channels: dict[int, Channel] = {}  # channels whose schema has not come yet
    with open(src, "rb") as fin, open(dst, "wb") as fout:
        try:
            records = StreamReader(fin, emit_chunks=True, record_size_limit=1 << 30).records
            first = next(records)
        except Exception as exc:  # bad magic, empty file, a cut header
            raise RecordingError(f"{src} is not an MCAP file: {exc}") from exc
        writer = Writer(fout, compression=_compression_of(src))
        profile = getattr(first, "profile", "")
        writer.start(profile=profile, library=f"isp-hil recover ({mcap_writer.LIBRARY_IDENTIFIER})")

        def add_schema(s: Schema) -> None:
            if s.id not in schema_ids:
                schema_ids[s.id] = writer.register_schema(s.name, s.encoding, s.data)
                report["schemas"] += 1

        def add_channel(c: Channel) -> None:
            if c.id in channel_ids:
                return
            if c.schema_id != 0 and c.schema_id not in schema_ids:
                pending_channels[c.id] = c
                return
            schema_id = schema_ids.get(c.schema_id, 0)
            channel_ids[c.id] = writer.register_channel(
                c.topic, c.message_encoding, schema_id, dict(c.metadata)
            )
            channel_topic[c.id] = c.topic
            report["channels"] += 1

        def add_message(m: Message) -> bool:
            if m.channel_id not in channel_ids and m.channel_id in pending_channels:
                add_channel(pending_channels.pop(m.channel_id))
            channel_id = channel_ids.get(m.channel_id)
            if channel_id is None:
                return False  # a message of a channel never declared: not recoverable
            writer.add_message(channel_id, m.log_time, m.data, m.publish_time, m.sequence)
            topics[channel_topic[m.channel_id]] += 1
            report["messages"] += 1
            lo, hi = report["start_ns"], report["end_ns"]
            report["start_ns"] = m.log_time if lo is None else min(lo, m.log_time)
            report["end_ns"] = m.log_time if hi is None else max(hi, m.log_time)
            return True

        def take(record) -> None:
            if isinstance(record, Schema):
                add_schema(record)
            elif isinstance(record, Channel):
                add_channel(record)
            elif isinstance(record, Message):
                add_message(record)

        while True:
            try:
                record = next(records)
            except StopIteration:
                break
            except Exception as exc:  # the cut: a record read short (EndOfFile, struct.error)
                report["stopped_at"] = f"{type(exc).__name__}: {exc}".rstrip(": ")
                break
            if isinstance(record, Chunk):
                try:
                    inner = breakup_chunk(record, validate_crc=True)
                    if not record.compression and len(record.data) != record.uncompressed_size:
                        raise McapError("chunk shorter than its declared size")
                except Exception as exc:  # a torn chunk: CRC, decompression, short data
                    report["chunks_dropped"] += 1
                    report["stopped_at"] = f"incomplete chunk ({exc})"
                    break
                for r in inner:
                    take(r)
                report["chunks"] += 1
            elif isinstance(record, (Schema, Channel, Message)):
                take(record)
            elif isinstance(record, Metadata):
                writer.add_metadata(record.name, dict(record.metadata))
                report["metadata"] += 1
            elif isinstance(record, Attachment):
                writer.add_attachment(
                    record.create_time, record.log_time, record.name, record.media_type, record.data
                )
                report["attachments"] += 1
            elif isinstance(record, (DataEnd, Footer)):
                report["complete"] = True
                break
        writer.finish()
    report["topics"] = dict(topics)
    return report


def _compression_of(path: Path) -> CompressionType:
    """The compression of a file's first chunk (zstd when there is none)."""
    try:
        with open(path, "rb") as f:
            for record in StreamReader(f, emit_chunks=True).records:
                if isinstance(record, Chunk):
                    return {"lz4": CompressionType.LZ4, "": CompressionType.NONE}.get(
                        record.compression, CompressionType.ZSTD
                    )
    except Exception:  # noqa: BLE001 (a cut file ends in an error: the default will do)
        pass
    return compression_type("zstd")


# --- reading ---------------------------------------------------------------------------------


class RecordedMessage(NamedTuple):
    topic: str
    log_time_ns: int
    message: dict


class RecordedSample(NamedTuple):
    """A sample as it was on the bus, rebuilt from a raw (or rejected) record."""

    key: str
    log_time_ns: int
    payload: bytes


def _open_reader(f):
    try:
        reader = make_reader(f)
        reader.get_summary()
    except (McapError, OSError, ValueError) as exc:
        raise RecordingError(
            f"cannot read {getattr(f, 'name', 'the file')} as a finished MCAP file ({exc}); "
            "if the recorder was killed, run `isp-hil recover` on it first"
        ) from exc
    return reader


def iter_channel_messages(
    path: str | Path, topics: Iterable[str] | None = None
) -> Iterator[tuple[object, Channel, Message]]:
    """(schema, channel, message) of a finished file, in file (= arrival) order."""
    with open(path, "rb") as f:
        reader = _open_reader(f)
        yield from reader.iter_messages(
            topics=list(topics) if topics is not None else None, log_time_order=False
        )


def read_messages(
    path: str | Path, topics: Iterable[str] | None = None
) -> Iterator[RecordedMessage]:
    """(topic, log_time_ns, message dict) of a finished recording, in file order."""
    import json

    for _, channel, message in iter_channel_messages(path, topics):
        yield RecordedMessage(channel.topic, message.log_time, json.loads(message.data))


def read_samples(path: str | Path, include_rejected: bool = True) -> Iterator[RecordedSample]:
    """The samples of a finished recording as they were on the bus, in file order: every
    raw record, and the rejected samples whose bytes are on no raw channel."""
    import json

    for schema, channel, message in iter_channel_messages(path):
        meta = channel.metadata
        kind = meta.get("kind")
        if kind == mcap_channels.RAW or (kind == mcap_channels.REJECTED and include_rejected):
            record = json.loads(message.data)
            if kind == mcap_channels.REJECTED and record.get("raw_recorded"):
                continue
            name = schema.name if schema is not None else ""
            try:
                payload = mcap_channels.payload_of(name, record)
            except (ValueError, KeyError, TypeError) as exc:
                log.warning("cannot rebuild a sample of %s: %s", channel.topic, exc)
                continue
            yield RecordedSample(meta.get("key", channel.topic), message.log_time, payload)


def summary_counts(path: str | Path) -> dict[str, int]:
    """Messages per topic, from a finished file's statistics."""
    with open(path, "rb") as f:
        summary = _open_reader(f).get_summary()
    if summary is None or summary.statistics is None:
        return {}
    out: Counter[str] = Counter()
    for channel_id, n in summary.statistics.channel_message_counts.items():
        out[summary.channels[channel_id].topic] += n
    return dict(out)


__all__ = [
    "McapRecorder",
    "RecordedMessage",
    "RecordedSample",
    "RecordingError",
    "compression_type",
    "read_messages",
    "read_samples",
    "recover",
    "summary_counts",
]
