"""The MCAP channels of a recording, the recorder's subject-to-schema table: one
Zenoh sample in, the MCAP messages to write out (JSON messages with JSON schemas,
which Foxglove plots).

Every sample gives, on topics named after its key:

- a **raw** record on ``topic = key``, from which replay rebuilds the exact payload:
  CAN frames as ``can_frame.to_json`` (data base64), MAVLink bytes as
  ``{"data": base64}``, the binary messages of ``bus_schemas.messages`` as their
  ``to_json()`` plus a ``payload`` field holding the sample's bytes in base64 (the
  JSON forms leave fields out: VesselChunk's rows, the telemetry's ``w_int`` and
  ``e``), health and fault events as the JSON object they are, any other key as
  ``{"data": base64}``;
- **decoded** records on ``f"{key}/decoded/{NAME}"``: CAN frames through the DBC
  (``bus_schemas/isp_can.dbc``, numeric signals in physical units) and MAVLink
  messages parsed from the byte stream of each link (``mavlink_ins.message_to_json``);
- a **rejected** record on ``f"{key}/rejected"`` for a payload that does not decode
  (base64 of the payload, the error text, and ``raw_recorded``: whether the payload
  is also on the raw channel, as MAVLink bytes and DBC-undecodable CAN frames are).

A CAN channel's bursts (``keys.can_burst``: several frames in one sample) have no
channel here: the recorder (``isp_hil.runtime.recording``) splits each into its
frames, recorded as samples of the channel's key, and records a malformed one as
a rejected sample of the channel's key (``{channel key}/rejected``).

Nothing here raises on bad input: a rejected record is written and counted.
Schema names carry the key version: ``isp_hil.v1.PlantTruth``. The table is
``SUBJECTS``; ``payload_of`` is its inverse for replay.
"""

from __future__ import annotations

import base64
import json
import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

from bus_schemas import can_frame, keys, messages
from bus_schemas.drive_profile import DBC_PATH

SCHEMA_PREFIX = f"isp_hil.{keys.VERSION}"

#: Channel kinds, stored in each MCAP channel's metadata under "kind".
RAW = "raw"
DECODED = "decoded"
REJECTED = "rejected"

_B64 = {"type": "string", "contentEncoding": "base64"}


class Record(NamedTuple):
    """One MCAP message to write: topic, schema name, JSON schema, JSON message."""

    topic: str
    schema_name: str
    schema: dict
    message: dict


def b64(data: bytes) -> str:
    return base64.b64encode(data).decode("ascii")


def unb64(text: str) -> bytes:
    return base64.b64decode(text, validate=True)


def rejected_topic(key: str) -> str:
    return f"{key}/rejected"


def decoded_topic(key: str, name: str) -> str:
    return f"{key}/decoded/{name}"


def channel_metadata(key: str, topic: str) -> dict[str, str]:
    """The metadata of the MCAP channel of ``topic`` (from a sample on ``key``)."""
    if topic == key:
        kind = RAW
    elif topic == rejected_topic(key):
        kind = REJECTED
    else:
        kind = DECODED
    return {"key": key, "kind": kind}


def to_json_bytes(message: dict) -> bytes:
    """Compact JSON; NaN and infinities (which JSON lacks) become null."""
    try:
        text = json.dumps(message, separators=(",", ":"), allow_nan=False, default=_plain)
    except ValueError:
        text = json.dumps(_finite(message), separators=(",", ":"), default=_plain)
    return text.encode()


def _plain(value):
    """numpy scalars and arrays, for json.dumps."""
    if hasattr(value, "tolist"):
        return _finite(value.tolist())
    raise TypeError(f"not JSON serializable: {type(value).__name__}")


def _finite(value):
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    return value


# --- the codecs of the raw channels --------------------------------------------------------


@dataclass(frozen=True)
class Codec:
    """How the payloads of one subject become raw records, and back."""

    schema_name: str
    schema: dict
    to_record: Callable[[bytes], dict]  # raises on a payload that does not decode
    to_payload: Callable[[dict], bytes]


def _name(title: str) -> str:
    return f"{SCHEMA_PREFIX}.{title}"


def _with_payload(schema: dict, name: str) -> dict:
    out = dict(schema)
    out["title"] = name
    out["properties"] = {
        **schema["properties"],
        "payload": {**_B64, "description": "the sample's bytes (bus_schemas.messages layout)"},
    }
    out["required"] = [*schema.get("required", []), "payload"]
    return out


def _binary(cls, title: str) -> Codec:
    name = _name(title)

    def to_record(payload: bytes) -> dict:
        record = cls.decode(payload).to_json()
        record["payload"] = b64(payload)
        return record

    return Codec(name, _with_payload(cls.SCHEMA, name), to_record, lambda r: unb64(r["payload"]))


def _bytes_codec(title: str, description: str) -> Codec:
    name = _name(title)
    schema = {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": name,
        "description": description,
        "type": "object",
        "properties": {"data": _B64},
        "required": ["data"],
        "additionalProperties": False,
    }
    return Codec(name, schema, lambda p: {"data": b64(p)}, lambda r: unb64(r["data"]))


def _json_object(payload: bytes) -> dict:
    try:
        obj = json.loads(payload)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"not JSON ({exc})") from exc
    if not isinstance(obj, dict):
        raise ValueError(f"not a JSON object: {type(obj).__name__}")
    return obj


def _mavlink_codec() -> Codec:
    from bus_schemas.mavlink_ins import MAVLINK_BYTES_SCHEMA

    name = _name("MavlinkBytes")
    return Codec(
        name,
        MAVLINK_BYTES_SCHEMA,
        lambda p: {"data": b64(p)},
        lambda r: unb64(r["data"]),
    )


CAN = Codec(
    _name("CanFrame"),
    can_frame.JSON_SCHEMA,
    can_frame.to_json,
    can_frame.from_json,
)
MAVLINK = _mavlink_codec()
HEALTH = Codec(
    _name("Health"),
    {**messages.HEALTH_SCHEMA, "title": _name("Health")},
    messages.decode_health,
    lambda r: json.dumps(r).encode(),
)
FAULT_EVENT = Codec(
    _name("FaultEvent"),
    {
        "title": _name("FaultEvent"),
        "description": "An injected fault, as its service announced it (JSON object).",
        "type": "object",
        "properties": {"service": {"type": "string"}},
    },
    _json_object,
    lambda r: json.dumps(r).encode(),
)
CLOCK_TICK = _binary(messages.ClockTick, "ClockTick")
RAW_BYTES = _bytes_codec("RawBytes", "The bytes of a sample on a key with no schema here.")

#: Subject pattern (``*`` one segment, ``**`` one or more) -> codec, first match wins.
SUBJECTS: tuple[tuple[str, Codec], ...] = (
    ("can/*", CAN),
    ("mavlink/*", MAVLINK),
    ("plant/truth", _binary(messages.PlantTruth, "PlantTruth")),
    ("controller/telemetry", _binary(messages.ControllerTelemetry, "ControllerTelemetry")),
    ("drive/*/torque", _binary(messages.DriveTorque, "DriveTorque")),
    ("rack/*/torque", _binary(messages.RackTorque, "RackTorque")),
    ("vessel/motion", _binary(messages.VesselChunk, "VesselChunk")),
    ("clock/tick", CLOCK_TICK),
    ("clock/open/*", CLOCK_TICK),
    ("clock/done/**", _binary(messages.StepDone, "StepDone")),
    ("health/*", HEALTH),
    ("fault/event", FAULT_EVENT),
)

_BY_NAME = {codec.schema_name: codec for _, codec in SUBJECTS} | {RAW_BYTES.schema_name: RAW_BYTES}

REJECTED_NAME = _name("Rejected")
REJECTED_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": REJECTED_NAME,
    "description": "A sample that did not decode as its key's schema.",
    "type": "object",
    "properties": {
        "key": {"type": "string"},
        "data": {**_B64, "description": "the sample's bytes"},
        "error": {"type": "string"},
        "raw_recorded": {
            "type": "boolean",
            "description": "the bytes are also on the raw channel (replay sends them from there)",
        },
    },
    "required": ["key", "data", "error", "raw_recorded"],
    "additionalProperties": False,
}


def _match(pattern: list[str], parts: list[str]) -> bool:
    if pattern and pattern[-1] == "**":
        head = pattern[:-1]
        return len(parts) > len(head) and _match(head, parts[: len(head)])
    if len(pattern) != len(parts):
        return False
    return all(p == "*" or p == s for p, s in zip(pattern, parts, strict=True))


def codec_for(key: str) -> Codec:
    """The codec of a key's raw channel: from SUBJECTS, else RAW_BYTES."""
    try:
        parts = keys.subject(key).split("/")
    except ValueError:
        return RAW_BYTES
    for pattern, codec in SUBJECTS:
        if _match(pattern.split("/"), parts):
            return codec
    return RAW_BYTES


def payload_of(schema_name: str, message: dict) -> bytes:
    """The sample's bytes back from a raw or rejected record (for replay).

    Exact for every raw record but health and fault events, which are re-encoded
    with ``json.dumps`` (the bytes their services send, unless they held a NaN).
    Raises ValueError for a schema this table does not know.
    """
    if schema_name == REJECTED_NAME:
        return unb64(message["data"])
    codec = _BY_NAME.get(schema_name)
    if codec is None:
        raise ValueError(f"no codec for schema {schema_name!r}")
    return codec.to_payload(message)


# --- decoded channels ------------------------------------------------------------------------


class SampleDecoder:
    """Zenoh samples -> MCAP records (``channel_for``), keeping the state a byte stream
    needs: one pymavlink parser per MAVLink link key, since packets split across
    samples. The DBC is loaded on the first CAN frame.

    ``decoded=False`` writes only the raw and rejected channels (cheaper).
    ``rejected`` counts rejected samples per key.
    """

    def __init__(self, decoded: bool = True, dbc_path=DBC_PATH):
        self.decoded = decoded
        self.dbc_path = dbc_path
        self.rejected: Counter[str] = Counter()
        self._codecs: dict[str, Codec] = {}
        self._db = None
        self._dbc_schemas: dict[int, tuple[str, dict] | None] = {}
        self._parsers: dict[str, Any] = {}
        self._mav_schemas: dict[str, tuple[str, dict]] = {}

    def channel_for(self, key: str, payload: bytes) -> list[Record]:
        """The records of one sample; never raises."""
        payload = bytes(payload)
        codec = self._codecs.get(key)
        if codec is None:
            codec = self._codecs[key] = codec_for(key)
        try:
            raw = codec.to_record(payload)
        except Exception as exc:  # any decode error: the sample is rejected, never lost
            return [self.reject(key, payload, f"{codec.schema_name}: {exc}", False)]
        out = [Record(key, codec.schema_name, codec.schema, raw)]
        if self.decoded:
            try:
                if codec is CAN:
                    out += self._can(key, payload)
                elif codec is MAVLINK:
                    out += self._mavlink(key, payload)
            except Exception as exc:  # a decoder bug must not lose the raw record
                out.append(self.reject(key, payload, f"decoding: {exc!r}", True))
        return out

    def reject(self, key: str, payload: bytes, error: str, raw_recorded: bool) -> Record:
        """The rejected record of a sample on ``key`` (counted in ``rejected``)."""
        self.rejected[key] += 1
        message = {"key": key, "data": b64(payload), "error": error, "raw_recorded": raw_recorded}
        return Record(rejected_topic(key), REJECTED_NAME, REJECTED_SCHEMA, message)

    # CAN through the DBC
    def _can(self, key: str, payload: bytes) -> list[Record]:
        flags, _, arbitration_id, _, _, data = can_frame.unpack(payload)
        if flags & (can_frame.FLAG_REMOTE | can_frame.FLAG_ERROR):
            return []
        extended = bool(flags & can_frame.FLAG_EXTENDED)
        entry = self._dbc_message(arbitration_id, extended)
        if entry is None:
            return []
        name, schema = entry
        try:
            values = self._db.decode_message(
                arbitration_id, data, decode_choices=False, allow_truncated=False
            )
        except Exception as exc:  # cantools.DecodeError: wrong length for this message
            return [self.reject(key, payload, f"DBC {name}: {exc}", True)]
        return [Record(decoded_topic(key, name), _name(f"can.{name}"), schema, dict(values))]

    def _dbc_message(self, arbitration_id: int, extended: bool) -> tuple[str, dict] | None:
        cache_key = arbitration_id | (1 << 31 if extended else 0)
        if cache_key in self._dbc_schemas:
            return self._dbc_schemas[cache_key]
        if self._db is None:
            import cantools

            self._db = cantools.database.load_file(str(self.dbc_path))
        try:
            msg = self._db.get_message_by_frame_id(arbitration_id)
        except KeyError:
            msg = None
        entry = None
        if msg is not None and msg.is_extended_frame == extended:
            entry = (msg.name, _dbc_schema(msg))
        self._dbc_schemas[cache_key] = entry
        return entry

    # MAVLink, one parser per link
    def _mavlink(self, key: str, payload: bytes) -> list[Record]:
        parser = self._parsers.get(key)
        if parser is None:
            from pymavlink.dialects.v20 import common as mavlink

            parser = self._parsers[key] = mavlink.MAVLink(None)
            parser.robust_parsing = True
        out: list[Record] = []
        errors: list[str] = []
        for msg in parser.parse_buffer(payload) or ():
            name = msg.get_type()
            if name == "BAD_DATA":
                errors.append(str(getattr(msg, "reason", "bad data")))
                continue
            if name.startswith("UNKNOWN"):
                errors.append(f"unknown message id ({name})")
                continue
            schema_name, schema = self._mavlink_schema(msg)
            out.append(Record(decoded_topic(key, name), schema_name, schema, _mav_json(msg)))
        if errors:
            reasons = "; ".join(dict.fromkeys(errors))
            out.append(self.reject(key, payload, f"MAVLink: {reasons}", True))
        return out

    def _mavlink_schema(self, msg) -> tuple[str, dict]:
        name = msg.get_type()
        entry = self._mav_schemas.get(name)
        if entry is None:
            from bus_schemas.mavlink_ins import SCHEMAS, _message_schema

            schema = SCHEMAS.get(name) or _message_schema(type(msg))
            entry = self._mav_schemas[name] = (_name(f"mavlink.{name}"), schema)
        return entry


def _mav_json(msg) -> dict:
    from bus_schemas.mavlink_ins import message_to_json

    return message_to_json(msg)


def _dbc_schema(msg) -> dict:
    props = {}
    for sig in msg.signals:
        integer = sig.scale == int(sig.scale) and sig.offset == int(sig.offset) and not sig.is_float
        desc = f"{sig.start}|{sig.length}@{'1' if sig.byte_order == 'little_endian' else '0'}"
        desc += f", raw x {sig.scale:g}" + (f" {sig.unit}" if sig.unit else "")
        props[sig.name] = {"type": "integer" if integer else "number", "description": desc}
    name = _name(f"can.{msg.name}")
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": name,
        "description": f"CAN frame 0x{msg.frame_id:03X} {msg.name} decoded with isp_can.dbc.",
        "type": "object",
        "properties": props,
        "required": list(props),
        "additionalProperties": False,
    }
