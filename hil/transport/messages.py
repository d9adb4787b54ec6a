"""The rig's messages: versioned msgpack records with explicit fields and units.

On the wire a message is a msgpack array ``[name, version, field_1, ..., field_n]`` in the
declared field order (compact and fast; the schema is here, once). ``decode`` checks the name,
the version, the field count and every field's type, and raises ``MessageError`` on any
mismatch; shells use ``TopicDecoder``, which counts failures per topic and drops the message,
so bad input never reaches a loop.

Each message also has a JSON schema (``json_schema``) for the MCAP recording, so Foxglove and the
mcap tools can read a run.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Iterable, Mapping

import msgpack

__all__ = ["Field", "MessageType", "MessageError", "MESSAGES", "encode", "decode",
           "TopicDecoder", "MAX_PAYLOAD", "json_safe"]

MAX_PAYLOAD = 64 * 1024  # bytes; anything larger is refused unread


class MessageError(ValueError):
    """A payload that is not a valid message of the expected type."""


@dataclass(frozen=True)
class Field:
    name: str
    kind: str  # "f" float (NaN allowed = not available), "F" finite float, "i" int, "b" bool,
    #            "s" str, "m" map str -> number, "l" list of floats,
    #            "v" map str -> scalar (number, bool, str or nil: parameter values)
    unit: str = ""
    doc: str = ""


@dataclass(frozen=True)
class MessageType:
    name: str
    version: int
    fields: tuple[Field, ...]
    doc: str = ""

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(f.name for f in self.fields)

    def json_schema(self) -> dict[str, Any]:
        types = {"f": {"type": ["number", "null"]}, "F": {"type": "number"},
                 "i": {"type": "integer"}, "b": {"type": "boolean"}, "s": {"type": "string"},
                 "m": {"type": "object", "additionalProperties": {"type": "number"}},
                 "l": {"type": "array", "items": {"type": ["number", "null"]}},
                 "v": {"type": "object", "additionalProperties": {
                     "type": ["number", "string", "boolean", "null"]}}}
        props = {}
        for f in self.fields:
            p = dict(types[f.kind])
            desc = " ".join(x for x in (f.doc, f"[{f.unit}]" if f.unit else "") if x)
            if desc:
                p["description"] = desc
            props[f.name] = p
        return {"title": f"hil.{self.name}.v{self.version}", "description": self.doc,
                "type": "object", "properties": props, "required": list(self.names)}


def _f(name: str, unit: str = "", doc: str = "", kind: str = "f") -> Field:
    return Field(name, kind, unit, doc)


_STATE = [_f("x", "m", "north"), _f("y", "m", "east"), _f("z", "m", "down"),
          _f("phi", "rad"), _f("theta", "rad"), _f("psi", "rad"),
          _f("u", "m/s", "surge through water"), _f("v", "m/s"), _f("w", "m/s"),
          _f("p", "rad/s"), _f("q", "rad/s"), _f("r", "rad/s")]

MESSAGES: dict[str, MessageType] = {m.name: m for m in (
    MessageType("clock", 1, (
        _f("k", "", "control step index", "i"), _f("t", "s", "simulated time", "F"),
        _f("dt", "s", "control period", "F"), _f("stop", "", "last tick of the run", "b")),
        "Lockstep clock tick published by the plant; every node steps on it."),
    MessageType("nav", 1, (
        _f("k", "", "step index", "i"), _f("t", "s", "", "F"),
        _f("x", "m"), _f("y", "m"), _f("z", "m"),
        _f("phi", "rad"), _f("theta", "rad"), _f("psi", "rad"),
        _f("u", "m/s", "surge over ground (DVL); NaN during a dropout"),
        _f("q", "rad/s"), _f("r", "rad/s"),
        _f("vn", "m/s", "DVL ground velocity, NED"), _f("ve", "m/s"), _f("vd", "m/s"),
        _f("t_pub", "s", "wall clock (monotonic) at publication, for latency", "F")),
        "The vehicle's navigation solution / sensor samples handed to the controller."),
    MessageType("truth", 1, (
        _f("k", "", "", "i"), _f("t", "s", "", "F"), *_STATE,
        _f("cn", "m/s", "current north"), _f("ce", "m/s"), _f("cd", "m/s"),
        _f("act_n", "rpm", "actuator state used by the plant"), _f("act_delta_s", "rad"),
        _f("act_delta_r", "rad")),
        "True plant state (for recording and metrics only; no node controls on it)."),
    MessageType("command", 2, (
        _f("k", "", "step index of the nav sample it answers", "i"), _f("t", "s", "", "F"),
        _f("t_ref", "s", "the reference's time it tracked (controller.timing: t when fixed)",
           "F"),
        _f("n", "rpm", "propeller speed after the controller's limiter"),
        _f("delta_s", "rad", "stern plane"), _f("delta_r", "rad", "rudder"),
        _f("ex", "m", "along-track error in {D}"), _f("ey", "m", "lateral"),
        _f("ez", "m", "vertical"),
        _f("h_u", "rpm^2", "raw TDE"), _f("h_q", "rad"), _f("h_r", "rad"),
        _f("hf_u", "rpm^2", "filtered TDE"), _f("hf_q", "rad"), _f("hf_r", "rad"),
        _f("tau_u", "rpm^2", "request before the limiter"), _f("tau_q", "rad"), _f("tau_r", "rad"),
        _f("status", "", "controller.tde.Status flags", "i"),
        _f("t_nav_pub", "s", "t_pub of the nav sample it answers", "F")),
        "Controller output: actuator request and diagnostics."),
    MessageType("applied", 1, (
        _f("k", "", "", "i"), _f("t", "s", "", "F"),
        _f("n", "rpm", "sent to the ESC"), _f("delta_s", "rad"), _f("delta_r", "rad"),
        _f("lim_n", "", "drivers.limits.Limit flags", "i"), _f("lim_s", "", "", "i"),
        _f("lim_r", "", "", "i"), _f("accepted", "", "", "b"),
        _f("state", "", "driver state: init, active, neutral_watchdog, fault", "s")),
        "What the driver put on the bus for one command, with the limits that fired."),
    MessageType("feedback", 1, (
        _f("k", "", "lockstep: the step whose command the devices have run through; else -1",
           "i"),
        _f("t", "s", "", "F"), _f("n", "rpm", "measured by the ESC"),
        _f("delta_s", "rad", "unmixed from the four fins"), _f("delta_r", "rad"),
        _f("fins", "rad", "FIN1..FIN4 measured", "l"), _f("current", "A"), _f("voltage", "V"),
        _f("temperature", "degC"), _f("faults", "", "fault bits by device", "m"),
        _f("stale", "", "a device's status is older than its timeout", "b")),
        "Actuator state decoded from the CAN status frames."),
    MessageType("diag", 1, (
        _f("t", "s", "", "F"), _f("node", "", "", "s"), _f("state", "", "", "s"),
        _f("counters", "", "drop, limit and error counters", "m"),
        _f("stats", "", "rates, latencies, loads", "m")),
        "Node diagnostics, published about once a second."),
    MessageType("param_event", 1, (
        _f("t", "s", "simulated time from which the change acts", "F"),
        _f("k", "", "control step from which the change acts", "i"),
        _f("node", "", "", "s"), _f("who", "", "the client's name for itself", "s"),
        _f("source", "", "live | schedule | load", "s"),
        _f("outcome", "", "accepted | refused", "s"),
        _f("version", "", "parameter version after the set", "i"),
        _f("old", "", "values before, of the names set", "v"),
        _f("new", "", "values set", "v"),
        _f("refused", "", "reason per refused name", "v"),
        _f("values", "", "every parameter after the set", "v")),
        "A parameter set, accepted or refused (the audit trail)."),
    MessageType("rejected", 1, (
        _f("t", "s", "the node's clock when it was refused", "F"),
        _f("topic", "", "the input it came on: node/topic", "s"),
        _f("reason", "", "no_mac | bad_mac (not from the rig: hil.transport.auth) | replayed "
           "(a second copy of a rig message), or the "
           "core's reason (the driver's rejected.<reason>: stale_seq, stale_age, nonfinite...)",
           "s"),
        _f("k", "", "its step index if it decodes, else -1", "i"),
        _f("size", "bytes", "its payload's size", "i")),
        "A message a node refused on one of its inputs (a foreign or tampered publisher)."),
    MessageType("fault", 1, (
        _f("t", "s", "simulated time it was fired at", "F"),
        _f("kind", "", "kill | stop | cont | garbage | foreign_frames", "s"),
        _f("node", "", "the rig process it hit, or '' (a key, the bus)", "s"),
        _f("detail", "", "what exactly (hil.scenario.faults.FaultSpec.describe)", "s"),
        _f("t_unix", "s", "wall time it was fired at", "F")),
        "A fault the launcher injected (a scenario's [[fault]])."),
    MessageType("bus_event", 1, (
        _f("t", "s", "the node's time (simulated in lockstep, the rig's clock on wall)", "F"),
        _f("state", "", "down | up: the CAN link as the node's sends found it", "s"),
        _f("reason", "", "why it went down (errno and the interface's message)", "s"),
        _f("down_s", "s", "up: how long it was down (wall seconds); down: 0"),
        _f("interface", "", "[rig.can] interface", "s"),
        _f("channel", "", "[rig.can] channel", "s"),
        _f("t_unix", "s", "wall time of the event", "F")),
        "The CAN link of a node went down or came back (the node reopened its bus)."),
)}

_TYPES = {"f": (float, int), "F": (float, int), "i": (int,), "b": (bool,), "s": (str,),
          "m": (dict,), "l": (list, tuple), "v": (dict,)}


def encode(name: str, values: Mapping[str, Any] | None = None, /, **kw: Any) -> bytes:
    """Encode one message from a mapping and/or keywords; every declared field is required."""
    mt = MESSAGES[name]
    vals = dict(values or {}, **kw)
    missing = [f for f in mt.names if f not in vals]
    if missing:
        raise MessageError(f"{name}: missing field(s) {', '.join(missing)}")
    row = [mt.name, mt.version]
    for f in mt.fields:
        v = vals[f.name]
        if f.kind in "fF":
            v = float(v)
        elif f.kind == "i":
            v = int(v)
        elif f.kind == "l":
            v = [float(x) for x in v]
        row.append(v)
    return msgpack.packb(row, use_bin_type=True)


def _check(mt: MessageType, f: Field, v: Any) -> Any:
    if type(v) is int and f.kind == "i":
        return v  # the common case, decided at once (a float field: in decode itself)
    ok = _TYPES[f.kind]
    if f.kind in "fFi" and isinstance(v, bool):
        raise MessageError(f"{mt.name}.{f.name}: expected a number, got a bool")
    if not isinstance(v, ok):
        raise MessageError(f"{mt.name}.{f.name}: expected {f.kind!r}, got {type(v).__name__}")
    if f.kind == "F" and not math.isfinite(v):
        raise MessageError(f"{mt.name}.{f.name}: must be finite, got {v!r}")
    if f.kind in "fF":
        return float(v)
    if f.kind == "m":
        if not all(isinstance(k, str) and isinstance(x, (int, float)) and not isinstance(x, bool)
                   for k, x in v.items()):
            raise MessageError(f"{mt.name}.{f.name}: expected a map of str -> number")
    if f.kind == "v" and not all(isinstance(k, str) and (x is None or isinstance(
            x, (int, float, str, bool))) for k, x in v.items()):
        raise MessageError(f"{mt.name}.{f.name}: expected a map of str -> scalar")
    if f.kind == "l" and not all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                 for x in v):
        raise MessageError(f"{mt.name}.{f.name}: expected a list of numbers")
    return v


def decode(name: str, payload: bytes) -> dict[str, Any]:
    """Decode and validate one message of type ``name``; raise MessageError if it is not one."""
    if len(payload) > MAX_PAYLOAD:
        raise MessageError(f"{name}: payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}")
    mt = MESSAGES[name]
    try:
        row = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as e:  # msgpack raises several unrelated types on garbage
        raise MessageError(f"{name}: not msgpack ({type(e).__name__})") from None
    if not isinstance(row, list) or len(row) < 2:
        raise MessageError(f"{name}: not a message record")
    if row[0] != mt.name:
        raise MessageError(f"{name}: got a {str(row[0])[:40]!r} message")
    if row[1] != mt.version:
        raise MessageError(f"{name}: version {row[1]!r}, this node speaks {mt.version}")
    if len(row) != 2 + len(mt.fields):
        raise MessageError(f"{name}: {len(row) - 2} fields, expected {len(mt.fields)}")
    return {f.name: v if type(v) is float and f.kind == "f" else _check(mt, f, v)
            for f, v in zip(mt.fields, row[2:])}


class TopicDecoder:
    """Decodes per topic, counting successes and failures by reason; never raises."""

    def __init__(self) -> None:
        self.ok: dict[str, int] = {}
        self.errors: dict[str, int] = {}
        self.last_error: dict[str, str] = {}

    def __call__(self, topic: str, name: str, payload: bytes) -> dict[str, Any] | None:
        try:
            msg = decode(name, payload)
        except MessageError as e:
            self.errors[topic] = self.errors.get(topic, 0) + 1
            self.last_error[topic] = str(e)
            return None
        self.ok[topic] = self.ok.get(topic, 0) + 1
        return msg

    def counters(self) -> dict[str, int]:
        out = {f"rx.{k}": v for k, v in self.ok.items()}
        out.update({f"rx_errors.{k}": v for k, v in self.errors.items()})
        return out


def field_table(names: Iterable[str] | None = None) -> str:
    """Markdown table of the messages (for docs/architecture.md)."""
    rows = ["| message | v | fields (unit) |", "|---|---|---|"]
    for mt in MESSAGES.values():
        if names and mt.name not in names:
            continue
        fs = ", ".join(f"{f.name}" + (f" ({f.unit})" if f.unit else "") for f in mt.fields)
        rows.append(f"| `{mt.name}` | {mt.version} | {fs} |")
    return "\n".join(rows)


def json_safe(o: Any) -> Any:
    """JSON cannot hold inf/NaN: they become null; numpy scalars become Python numbers."""
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {k: json_safe(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [json_safe(v) for v in o]
    if hasattr(o, "item") and hasattr(o, "dtype"):  # a numpy scalar
        return json_safe(o.item())
    return o
