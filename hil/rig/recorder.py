"""One MCAP recording of a rig run: every Zenoh topic decoded to JSON (with a JSON schema per
message type, so Foxglove and the mcap tools read it) and the CAN frames. Written in chunks of
at most a second, each flushed as it closes, so a run that crashes is readable up to the crash
(``read_mcap`` falls back to streaming the records of a file without a footer).
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path
from typing import Any, Callable, Iterator

import orjson

from hil.transport.messages import MESSAGES, json_safe

__all__ = ["McapRecorder", "read_mcap", "message_schema", "CAN_TOPIC",
           "CAN_SCHEMA_NAME", "CAN_SCHEMA", "CanRecords", "to_json"]

# A chunk is closed (compressed, indexed, written and flushed to the OS) after CHUNK_S of
# recording or CHUNK bytes, whichever comes first: a crash loses at most the last CHUNK_S
# (or CHUNK), and a long run holds one chunk index entry a second in memory until its
# summary is written, not one per 32 KiB (measured: docs/benchmarks.md, soak)
CHUNK_S = 1.0
CHUNK = 1024 * 1024


CAN_TOPIC = "/can"  # the channel of the CAN frames, DBC-decoded (hil view serves the same)
CAN_SCHEMA_NAME = "hil.can_frame"
CAN_SCHEMA = {"title": CAN_SCHEMA_NAME, "type": "object", "properties": {
    "id": {"type": "integer"}, "extended": {"type": "boolean"},
    "dlc": {"type": "integer"}, "data": {"type": "string"},
    "name": {"type": ["string", "null"]}, "signals": {"type": "object"}},
    "required": ["id", "dlc", "data"]}


def message_schema(message_type: str) -> tuple[str, dict[str, Any]]:
    """(schema name, JSON schema) of a registry message type's channel: the one source for
    ``run.mcap`` and the live view (hil.rig.view), so a layout made on one works on the other."""
    mt = MESSAGES[message_type]
    return f"hil.{mt.name}.v{mt.version}", mt.json_schema()


def to_json(msg: dict[str, Any]) -> bytes:
    """JSON of a decoded message; NaN/inf (not JSON) become null. orjson (a tenth of the
    standard library's time: the recorder and the live view encode every message); what it
    does not take (numpy scalars, keys that are not strings, integers beyond 64 bits) goes
    through the standard library."""
    try:
        return orjson.dumps(msg)
    except TypeError:
        pass
    try:
        return json.dumps(msg, allow_nan=False).encode()
    except ValueError:
        return json.dumps(json_safe(msg)).encode()



class CanRecords:
    """CAN frames as the ``/can`` channel's records: decoded by the rig's DBC when one of its
    (standard-id) frames; other protocols' frames (DroneCAN, VESC: extended ids) stay raw."""

    def __init__(self) -> None:
        self._decoder: Any = None

    def __call__(self, arbitration_id: int, data: bytes,
                 is_extended_id: bool = False) -> dict[str, Any]:
        if self._decoder is None:
            from drivers.codec import FrameDecoder

            self._decoder = FrameDecoder()
        name, signals = None, {}
        try:
            got = self._decoder.dbc_signals(arbitration_id, data, is_extended_id)
            if got is not None:
                name = got[0]
                signals = {k: (float(v) if isinstance(v, (int, float)) else str(v))
                           for k, v in got[1].items()}
        except Exception:  # undecodable payload: record it raw
            pass
        return {"id": arbitration_id, "extended": bool(is_extended_id), "dlc": len(data),
                "data": data.hex(), "name": name, "signals": signals}


class McapRecorder:
    """Thread-safe: Zenoh callbacks and the CAN reader write concurrently."""

    def __init__(self, path: str | Path, clock: Callable[[], float] = time.monotonic):
        """``clock``: what a chunk's age (CHUNK_S) is measured on."""
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        self._f = open(self.path, "wb")
        self._w = Writer(self._f, chunk_size=CHUNK, compression=CompressionType.ZSTD)
        self._w.start(profile="", library="auv-hil")
        self._lock = threading.Lock()
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._closed = False
        self.messages = 0
        self._can = CanRecords()
        self._clock = clock
        self._chunk_t0 = clock()

    def _maybe_close_chunk(self) -> None:
        """Under the lock, after a message: close the chunk once it is CHUNK_S old."""
        now = self._clock()
        if now - self._chunk_t0 >= CHUNK_S:
            self._chunk_t0 = now
            self._w.flush()  # finishes the chunk and flushes the file

    def _channel(self, topic: str, schema_name: str, schema: dict[str, Any]) -> int:
        ch = self._channels.get(topic)
        if ch is None:
            sid = self._schemas.get(schema_name)
            if sid is None:
                sid = self._w.register_schema(schema_name, "jsonschema",
                                              json.dumps(schema).encode())
                self._schemas[schema_name] = sid
            ch = self._w.register_channel(topic, "json", sid)
            self._channels[topic] = ch
        return ch

    def write(self, topic: str, message_type: str, msg: dict[str, Any], t_ns: int) -> None:
        mt = MESSAGES[message_type]
        data = to_json(msg)
        with self._lock:
            if self._closed:
                return
            ch = self._channels.get(topic)
            if ch is None:  # the schema is built once per channel, not per message
                ch = self._channel(topic, *message_schema(mt.name))
            self._w.add_message(ch, t_ns, data, t_ns)
            self.messages += 1
            self._maybe_close_chunk()

    def write_can(self, arbitration_id: int, data: bytes, t_ns: int,
                  is_extended_id: bool = False) -> None:
        """One CAN frame, decoded by the rig's DBC when it is one of its (standard-id)
        frames; other protocols' frames (DroneCAN, VESC: extended ids) are recorded raw."""
        rec = self._can(arbitration_id, data, is_extended_id)
        with self._lock:
            if self._closed:
                return
            ch = self._channel(CAN_TOPIC, CAN_SCHEMA_NAME, CAN_SCHEMA)
            self._w.add_message(ch, t_ns, to_json(rec), t_ns)
            self.messages += 1
            self._maybe_close_chunk()

    def flush(self) -> None:
        with self._lock:
            if not self._closed:
                self._f.flush()

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._w.finish()
            self._f.close()


def read_mcap(path: str | Path) -> Iterator[tuple[str, int, dict[str, Any]]]:
    """(topic, log_time ns, decoded JSON) of every message; works on a file cut by a crash."""
    from mcap.reader import make_reader
    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader

    p = Path(path)
    try:
        with open(p, "rb") as f:
            reader = make_reader(f)
            out = [(ch.topic, m.log_time, json.loads(m.data))
                   for _, ch, m in reader.iter_messages(log_time_order=False)]
        yield from out
        return
    except Exception:
        pass
    channels: dict[int, str] = {}
    with open(p, "rb") as f:
        try:
            for rec in StreamReader(f, skip_magic=False).records:
                if isinstance(rec, Channel):
                    channels[rec.id] = rec.topic
                elif isinstance(rec, Message):
                    yield channels.get(rec.channel_id, "?"), rec.log_time, json.loads(rec.data)
        except Exception:  # the truncated tail
            return
