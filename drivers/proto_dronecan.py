"""DroneCAN (UAVCAN v0) behind the codec interface of :mod:`drivers.protocol`.

The message layouts (DSDL), the data type signatures, the multi-frame transfer encoding with
its tail byte (start/end of transfer, toggle bit, 5-bit transfer id) and the transfer CRC are
the ``dronecan`` package's (``dronecan.transport.Transfer.to_frames`` / ``from_frames``), not a
copy. What this module adds is the rig's mapping, the per-source reassembly of incoming frames
on the caller's time (the package's ``TransferManager`` reads the wall clock, a pure core must
not), duplicate-transfer rejection and the counting.

What goes on the bus (29-bit ids; node ids from :class:`DroneCanConfig`):

========================================  =====================  ==============================
message                                   from → to               carries
========================================  =====================  ==============================
``uavcan.equipment.esc.RPMCommand``       driver → ESC            rpm[esc_index] (int18, rev/min)
  (or ``esc.RawCommand``, ``esc_command   driver → ESC            cmd[esc_index] (int14, ±8191 =
  = "raw"``)                                                      ± raw_full_scale_rpm)
``uavcan.equipment.actuator.ArrayCommand``driver → servos         4 × (actuator_id, POSITION,
                                                                  angle rad as float16)
``uavcan.protocol.NodeStatus``            driver → all            the driver's heartbeat: health,
                                                                  mode, vendor code = state |
                                                                  limit flags << 2 | channels << 8
``uavcan.equipment.esc.Status``           ESC → driver            rpm, current, voltage,
                                                                  temperature (K), error_count
``uavcan.equipment.actuator.Status``      servos → driver         position (rad) per actuator_id
``uavcan.protocol.NodeStatus``            ESC, servos → driver    health; vendor code = fault
                                                                  bits (see ``vendor_fault_bits``)
========================================  =====================  ==============================

Fault bits in a device node's ``vendor_specific_status_code`` (the rig's emulated devices set
them; health is WARNING whenever one is set): ESC node bits 0..4 = overtemp, overcurrent,
undervoltage, stall, watchdog; servo node bits 3(k-1)..3(k-1)+2 = stuck, overload, watchdog of
FINk. For a real device whose vendor code means something else set ``vendor_fault_bits =
false``: a health other than OK then marks its devices faulted without naming a bit.

Rejected and counted (``rx.dronecan.*``): frames of an unfinished transfer that do not start
one (``orphan_frame``), transfers that fail the package's checks — toggle, transfer id, CRC —
(``bad_transfer``), a transfer id repeating the last accepted one of its source and type
(``repeated_transfer``), payloads the DSDL cannot unpack (``bad_payload``). Ignored and
counted: other nodes' traffic (``foreign_node``), other ESC indices / actuator ids
(``foreign_index``), messages of our nodes that are not for us (``ignored``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

import dronecan
from dronecan import uavcan
from dronecan.transport import Frame, Transfer, TransferError

from drivers.protocol import (
    DeviceCodec,
    DeviceRx,
    DriverCodec,
    ProtocolConfigError,
    RxEvent,
    Status,
    Wire,
    WireFrame,
    f16_spacing,
    f16_toward_zero,
    quantize_toward_zero,
)

__all__ = ["DroneCanConfig", "DroneCanDriverCodec", "DroneCanDeviceCodec", "DTID",
           "SERVICE_DTID", "PRIORITY", "KELVIN", "NodeInfoClient", "describe_id"]

KELVIN = 273.15
# Data type ids (the DSDL defaults) and the priorities the rig sends them with (0 = highest).
DTID = {
    "NodeStatus": uavcan.protocol.NodeStatus.default_dtid,  # 341
    "RawCommand": uavcan.equipment.esc.RawCommand.default_dtid,  # 1030
    "RPMCommand": uavcan.equipment.esc.RPMCommand.default_dtid,  # 1031
    "EscStatus": uavcan.equipment.esc.Status.default_dtid,  # 1034
    "ArrayCommand": uavcan.equipment.actuator.ArrayCommand.default_dtid,  # 1010
    "ActuatorStatus": uavcan.equipment.actuator.Status.default_dtid,  # 1011
}
# services (8-bit type ids)
SERVICE_DTID = {"GetNodeInfo": uavcan.protocol.GetNodeInfo.default_dtid}  # 1
_TYPE_NAMES = {v: k for k, v in DTID.items()}
_SERVICE_NAMES = {v: k for k, v in SERVICE_DTID.items()}
PRIORITY = {"command": 8, "status": 16, "node_status": 24, "service": 30}
NODE_NAMES = {"esc": "hil.emulated.esc", "servo": "hil.emulated.servos"}
_NS = uavcan.protocol.NodeStatus()
_POSITION = uavcan.equipment.actuator.Command().COMMAND_TYPE_POSITION
_RAW_MAX = 8191
_RPM_MAX = 2 ** 17 - 1  # int18
_MAX_PENDING = 32  # partial transfers kept at most (garbage must not grow memory)
_PENDING_TIMEOUT = 1.0  # s: a transfer not finished within this is dropped
_IGNORED = RxEvent("ignored")
_PARTIAL = RxEvent("partial")
_REJECTED = RxEvent("rejected")
_HEALTH = {0: _NS.HEALTH_OK, 1: _NS.HEALTH_OK, 2: _NS.HEALTH_WARNING, 3: _NS.HEALTH_ERROR}
_MODE = {0: _NS.MODE_INITIALIZATION}


def _node_id(name: str, v: Any) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 127:
        raise ProtocolConfigError(f"protocol.dronecan.{name} must be a node id 1..127, "
                                  f"got {v!r}")
    return v


@dataclass(frozen=True)
class DroneCanConfig:
    """DroneCAN addressing. Node ids 1..127, distinct; ``esc_index`` 0..19 (the ESC's slot in
    the RPMCommand/RawCommand array); ``actuator_ids`` of FIN1..FIN4 (0..255, distinct);
    ``esc_command`` "rpm" (esc.RPMCommand) or "raw" (esc.RawCommand, ±8191 =
    ±``raw_full_scale_rpm`` rev/min); ``node_status_period`` (s) of the emulated device nodes'
    NodeStatus; ``vendor_fault_bits``: read fault bits from the device nodes' vendor code."""

    driver_node_id: int = 10
    esc_node_id: int = 20
    servo_node_id: int = 21
    esc_index: int = 0
    actuator_ids: tuple[int, ...] = (1, 2, 3, 4)
    esc_command: str = "rpm"
    raw_full_scale_rpm: float = 2000.0
    node_status_period: float = 0.1
    vendor_fault_bits: bool = True

    def __post_init__(self) -> None:
        ids = [_node_id(n, getattr(self, n))
               for n in ("driver_node_id", "esc_node_id", "servo_node_id")]
        if len(set(ids)) != 3:
            raise ProtocolConfigError(f"protocol.dronecan node ids must differ, got {ids}")
        if isinstance(self.esc_index, bool) or not isinstance(self.esc_index, int) \
                or not 0 <= self.esc_index < 20:
            raise ProtocolConfigError(f"protocol.dronecan.esc_index must be 0..19, got "
                                      f"{self.esc_index!r}")
        try:
            act = tuple(self.actuator_ids)
        except TypeError:
            act = ()
        if len(act) != 4 or len(set(act)) != 4 or any(
                isinstance(a, bool) or not isinstance(a, int) or not 0 <= a <= 255 for a in act):
            raise ProtocolConfigError("protocol.dronecan.actuator_ids must be 4 distinct ints "
                                      f"0..255 (FIN1..FIN4), got {self.actuator_ids!r}")
        object.__setattr__(self, "actuator_ids", act)
        if self.esc_command not in ("rpm", "raw"):
            raise ProtocolConfigError(f"protocol.dronecan.esc_command must be rpm or raw, got "
                                      f"{self.esc_command!r}")
        for name in ("raw_full_scale_rpm", "node_status_period"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (
                    math.isfinite(v) and v > 0):
                raise ProtocolConfigError(f"protocol.dronecan.{name} must be > 0, got {v!r}")
            object.__setattr__(self, name, float(v))
        if not isinstance(self.vendor_fault_bits, bool):
            raise ProtocolConfigError("protocol.dronecan.vendor_fault_bits must be a bool, got "
                                      f"{self.vendor_fault_bits!r}")


def _frames(payload: Any, source: int, transfer_id: int, priority: int) -> list[WireFrame]:
    tr = Transfer(payload=payload, source_node_id=source, transfer_id=transfer_id & 0x1F,
                  transfer_priority=priority)
    return [WireFrame(f.message_id, bytes(f.bytes), True) for f in tr.to_frames()]


def split_id(arbitration_id: int) -> tuple[bool, int, int]:
    """(service, data type id, source node id) of a 29-bit DroneCAN id (message frames: the
    16-bit type id; anonymous frames: the 2 low bits; services: the 8-bit type id)."""
    service = bool(arbitration_id & 0x80)
    source = arbitration_id & 0x7F
    if service:
        return True, (arbitration_id >> 16) & 0xFF, source
    if source == 0:
        return False, (arbitration_id >> 8) & 0x3, 0
    return False, (arbitration_id >> 8) & 0xFFFF, source


class _Reassembly:
    """Frames -> complete transfers, per (id, transfer id), on the caller's time ``t``.
    Validation of a finished transfer (toggle, transfer id, CRC, DSDL) is the package's
    ``Transfer.from_frames``."""

    def __init__(self, counters: dict[str, int]) -> None:
        self._c = counters
        self._pending: dict[tuple[int, int], tuple[float, list[Frame]]] = {}
        self._last_tid: dict[tuple[int, int], int] = {}

    def feed(self, t: float, arbitration_id: int, data: bytes) -> Transfer | str | None:
        """A finished, valid transfer; "partial"; or None (rejected, counted)."""
        c = self._c
        if not data:
            c["bad_length"] += 1
            return None
        tail = data[-1]
        key = (arbitration_id, tail & 0x1F)
        frame = Frame(arbitration_id, data)
        pend = self._pending
        if tail & 0x80:  # start of transfer
            if pend.pop(key, None) is not None:
                c["incomplete"] += 1  # restarted before it ended
            if len(pend) >= _MAX_PENDING:
                self._expire(t, force=True)
            start = t
            frames = [frame]
        else:
            got = pend.pop(key, None)
            if got is None or t - got[0] > _PENDING_TIMEOUT:
                c["orphan_frame"] += 1
                return None
            start = got[0]
            frames = got[1]
            frames.append(frame)
            if len(frames) > 64:  # no message of ours needs that many: garbage
                c["bad_transfer"] += 1
                return None
        if not tail & 0x40:  # not the end yet
            pend[key] = (start, frames)
            return "partial"
        tr = Transfer()
        try:
            tr.from_frames(frames)
        except TransferError:
            c["bad_transfer"] += 1
            return None
        except Exception:  # a payload the DSDL cannot unpack (short, bad union tag, ...)
            c["bad_payload"] += 1
            return None
        tkey = (arbitration_id & 0xFFFFFF, tr.source_node_id)  # type and source, any priority
        if self._last_tid.get(tkey) == tr.transfer_id:
            c["repeated_transfer"] += 1
            return None
        self._last_tid[tkey] = tr.transfer_id
        return tr

    def pending(self, arbitration_id: int, transfer_id: int) -> bytes | None:
        """The first frame's data of an unfinished transfer, if one is pending."""
        got = self._pending.get((arbitration_id, transfer_id))
        return None if got is None else bytes(got[1][0].bytes)

    def _expire(self, t: float, force: bool = False) -> None:
        pend = self._pending
        old = [k for k, (t0, _) in pend.items() if t - t0 > _PENDING_TIMEOUT]
        if force and not old:
            old = [min(pend, key=lambda k: pend[k][0])]
        for k in old:
            del pend[k]
            self._c["incomplete"] += 1


_RX_COUNTERS = ("accepted", "bad_length", "orphan_frame", "bad_transfer", "bad_payload",
                "repeated_transfer", "incomplete", "foreign_node", "foreign_index", "ignored",
                "service", "node_info")


def describe_id(arbitration_id: int) -> str:
    """A 29-bit DroneCAN id in words: ``DroneCAN EscStatus from node 20``,
    ``DroneCAN GetNodeInfo request 10 -> 20``."""
    service, dtid, src = split_id(arbitration_id)
    if service:
        what = _SERVICE_NAMES.get(dtid, f"service {dtid}")
        kind = "request" if arbitration_id & 0x8000 else "response"
        return f"DroneCAN {what} {kind} {src} -> {(arbitration_id >> 8) & 0x7F}"
    if src == 0:
        return "DroneCAN anonymous frame"
    return f"DroneCAN {_TYPE_NAMES.get(dtid, f'type {dtid}')} from node {src}"


def _service_frames(payload: Any, source: int, dest: int, transfer_id: int,
                    request: bool) -> list[WireFrame]:
    tr = Transfer(payload=payload, source_node_id=source, dest_node_id=dest,
                  transfer_id=transfer_id & 0x1F, transfer_priority=PRIORITY["service"],
                  request_not_response=request, service_not_message=True)
    return [WireFrame(f.message_id, bytes(f.bytes), True) for f in tr.to_frames()]


def _version(s: str) -> tuple[int, int]:
    parts = (s.split(".") + ["0", "0"])[:2]
    try:
        return int(parts[0]) & 0xFF, int(parts[1]) & 0xFF
    except ValueError:
        return 0, 0


def _software_version() -> tuple[int, int]:
    from importlib import metadata

    try:
        return _version(metadata.version("auv-hil"))
    except metadata.PackageNotFoundError:
        return 0, 0


class NodeInfoClient:
    """``uavcan.protocol.GetNodeInfo`` of the ESC and servo nodes, asked as the driver node
    (``hil can check --probe``): :meth:`requests` once, :meth:`feed` every received frame,
    :meth:`result` per device (0 ESC, 1..4 the servo node) once answered or timed out."""

    def __init__(self, config: DroneCanConfig, timeout: float = 0.5) -> None:
        self.cfg = config
        self.timeout = timeout
        self.counters = dict.fromkeys(_RX_COUNTERS, 0)
        self._rx = _Reassembly(self.counters)
        self._nodes = (config.esc_node_id, config.servo_node_id)
        self._results: dict[int, dict[str, Any]] = {}
        self._deadline: float | None = None

    def requests(self, now: float) -> list[WireFrame]:
        self._deadline = now + self.timeout
        req = uavcan.protocol.GetNodeInfo.Request()
        return [wf for node in self._nodes
                for wf in _service_frames(req, self.cfg.driver_node_id, node, 0, True)]

    def feed(self, t: float, arbitration_id: int, data: bytes, is_extended_id: bool) -> None:
        if not is_extended_id:
            return
        service, dtid, src = split_id(int(arbitration_id))
        if not service or arbitration_id & 0x8000 or dtid != SERVICE_DTID["GetNodeInfo"] \
                or (arbitration_id >> 8) & 0x7F != self.cfg.driver_node_id \
                or src not in self._nodes:
            return
        got = self._rx.feed(t, arbitration_id, bytes(data))
        if got is None or got == "partial":
            return
        p = got.payload  # type: ignore[union-attr]
        name = p.name.decode() if hasattr(p.name, "decode") else bytes(p.name).decode()
        self._results[src] = {
            "node_id": src, "name": name,
            "software_version": f"{p.software_version.major}.{p.software_version.minor}",
            "hardware_version": f"{p.hardware_version.major}.{p.hardware_version.minor}",
            "uptime_s": int(p.status.uptime_sec), "health": int(p.status.health)}

    def pending(self, now: float) -> bool:
        return (self._deadline is not None and now < self._deadline
                and len(self._results) < len(set(self._nodes)))

    def result(self, device: int) -> dict[str, Any] | None:
        return self._results.get(self._nodes[0] if device == 0 else self._nodes[1])


class DroneCanDriverCodec(DriverCodec):
    """Driver side (node ``driver_node_id``): commands and NodeStatus out, statuses in."""

    name = "dronecan"

    def __init__(self, devices: frozenset[int], config: DroneCanConfig | None = None) -> None:
        super().__init__(devices)
        self.cfg = cfg = config if config is not None else DroneCanConfig()
        self.counters = dict.fromkeys(_RX_COUNTERS, 0)
        self._rx = _Reassembly(self.counters)
        self._tid: dict[str, int] = {}
        self._act = {a: k + 1 for k, a in enumerate(cfg.actuator_ids)}
        # device node health: node id -> (health, vendor code)
        self._node: dict[int, tuple[int, int]] = {}
        self.esc_error_count: int | None = None
        from drivers.codec import hardware_ceilings

        ceil = hardware_ceilings()
        n_cap = float(_RPM_MAX) if cfg.esc_command == "rpm" else cfg.raw_full_scale_rpm
        n_max = min(ceil.n_max, n_cap)
        self._n_res = 1.0 if cfg.esc_command == "rpm" else cfg.raw_full_scale_rpm / _RAW_MAX
        d_max = ceil.delta_max
        self._wire = Wire(n_max, self._n_res, d_max, f16_spacing(d_max))

    def _next_tid(self, what: str) -> int:
        tid = self._tid.get(what, 0)
        self._tid[what] = (tid + 1) & 0x1F
        return tid

    def wire(self) -> Wire:
        return self._wire

    def quantize_n(self, n: float) -> float:
        return quantize_toward_zero(n, self._n_res)

    def quantize_fin(self, angle: float) -> float:
        return f16_toward_zero(angle)

    def encode_esc(self, t: float, n: float) -> list[WireFrame]:
        cfg = self.cfg
        slots = [0] * (cfg.esc_index + 1)
        if cfg.esc_command == "rpm":
            slots[-1] = int(round(n))
            msg = uavcan.equipment.esc.RPMCommand(rpm=slots)
            what = "RPMCommand"
        else:
            slots[-1] = int(round(n / self._n_res))
            msg = uavcan.equipment.esc.RawCommand(cmd=slots)
            what = "RawCommand"
        return _frames(msg, cfg.driver_node_id, self._next_tid(what), PRIORITY["command"])

    def encode_fins(self, t: float, angles: tuple[float, ...]) -> list[WireFrame]:
        cmd = uavcan.equipment.actuator.Command
        msg = uavcan.equipment.actuator.ArrayCommand(commands=[
            cmd(actuator_id=a, command_type=_POSITION, command_value=v)
            for a, v in zip(self.cfg.actuator_ids, angles)])
        return _frames(msg, self.cfg.driver_node_id, self._next_tid("ArrayCommand"),
                       PRIORITY["command"])

    def encode_heartbeat(self, t: float, state: int, limit_flags: int,
                         limited_channels: int) -> list[WireFrame]:
        st = int(state)
        msg = uavcan.protocol.NodeStatus(
            uptime_sec=max(0, int(t)) & 0xFFFFFFFF, health=_HEALTH.get(st, _NS.HEALTH_ERROR),
            mode=_MODE.get(st, _NS.MODE_OPERATIONAL), sub_mode=0,
            vendor_specific_status_code=(st & 0x3) | ((int(limit_flags) & 0x3F) << 2)
            | ((int(limited_channels) & 0x1F) << 8))
        return _frames(msg, self.cfg.driver_node_id, self._next_tid("NodeStatus"),
                       PRIORITY["node_status"])

    def claims(self, arbitration_id: int, is_extended_id: bool) -> bool:
        return bool(is_extended_id)

    def is_own(self, arbitration_id: int, is_extended_id: bool) -> bool:
        """Any frame from this driver's node id (a node-id conflict, in DroneCAN's terms)."""
        try:
            return bool(is_extended_id) and split_id(int(arbitration_id))[2] == \
                self.cfg.driver_node_id
        except (TypeError, ValueError, OverflowError):
            return False

    def decode(self, t: float, arbitration_id: int, data: bytes,
               is_extended_id: bool) -> RxEvent:
        c = self.counters
        try:
            data = bytes(data)
            service, dtid, src = split_id(int(arbitration_id))
        except (TypeError, ValueError, OverflowError):
            c["bad_length"] += 1
            return _REJECTED
        cfg = self.cfg
        if src not in (cfg.esc_node_id, cfg.servo_node_id):
            c["foreign_node"] += 1  # other nodes, anonymous frames: not decoded at all
            return _IGNORED
        if service:
            c["service"] += 1
            return _IGNORED
        heard = None
        if not data or len(data) > 8:
            c["bad_length"] += 1
            return _REJECTED
        if data[-1] & 0x40:  # the last frame of a status transfer: that device is heard
            if src == cfg.esc_node_id and dtid == DTID["EscStatus"] and 0 in self.devices:
                heard = 0
            elif src == cfg.servo_node_id and dtid == DTID["ActuatorStatus"]:
                heard = self._heard_fin(arbitration_id, data)
        got = self._rx.feed(t, arbitration_id, data)
        if got is None:
            return RxEvent("rejected", None, heard)
        if got == "partial":
            return _PARTIAL
        tr: Transfer = got
        p = tr.payload
        if dtid == DTID["NodeStatus"]:
            self._node[src] = (int(p.health), int(p.vendor_specific_status_code))
            c["accepted"] += 1
            return RxEvent("node_status")
        if src == cfg.esc_node_id and dtid == DTID["EscStatus"] and 0 in self.devices:
            if int(p.esc_index) != cfg.esc_index:
                c["foreign_index"] += 1
                return RxEvent("ignored", None, None)
            c["accepted"] += 1
            self.esc_error_count = int(p.error_count)
            fault, bits = self._faults(cfg.esc_node_id, 0, 5)
            values = (float(p.rpm), float(p.current), float(p.voltage),
                      float(p.temperature) - KELVIN)
            return RxEvent("accepted", Status(0, values, bits, fault), 0)
        if src == cfg.servo_node_id and dtid == DTID["ActuatorStatus"]:
            k = self._act.get(int(p.actuator_id))
            if k is None or k not in self.devices:
                c["foreign_index"] += 1
                return _IGNORED
            c["accepted"] += 1
            fault, bits = self._faults(cfg.servo_node_id, 3 * (k - 1), 3)
            return RxEvent("accepted", Status(k, (float(p.position),), bits, fault), k)
        c["ignored"] += 1
        return _IGNORED

    def _heard_fin(self, arbitration_id: int, data: bytes) -> int | None:
        # The actuator id is the first payload byte of the transfer's first frame; the last
        # frame does not carry it, so take it from the pending first frame, if any.
        if data[-1] & 0x80:  # a single-frame transfer: no CRC in front
            return self._act.get(data[0]) if len(data) > 1 else None
        pend = self._rx.pending(arbitration_id, data[-1] & 0x1F)
        if pend is None or len(pend) < 4:  # CRC (2 bytes), actuator id, ..., tail
            return None
        return self._act.get(pend[2])

    def _faults(self, node: int, shift: int, nbits: int) -> tuple[bool, tuple[bool, ...]]:
        health, code = self._node.get(node, (_NS.HEALTH_OK, 0))
        if health == _NS.HEALTH_OK:
            return False, (False,) * nbits
        if not self.cfg.vendor_fault_bits:
            return True, (False,) * nbits
        return True, tuple(bool(code >> (shift + i) & 1) for i in range(nbits))

    def feedback_extra(self) -> dict[str, Any]:
        return {"esc_error_count": self.esc_error_count}


class DroneCanDeviceCodec(DeviceCodec):
    """Device side: an ESC node and a servo node answering the driver node."""

    name = "dronecan"

    def __init__(self, devices: frozenset[int], config: DroneCanConfig | None = None) -> None:
        super().__init__(devices)
        self.cfg = cfg = config if config is not None else DroneCanConfig()
        self.counters = dict.fromkeys(_RX_COUNTERS, 0)
        self._rx = _Reassembly(self.counters)
        self._tid: dict[tuple[int, str], int] = {}
        self._good: dict[tuple[int, str], int] = {}  # last transfer id sent uncorrupted
        self._act = {a: k + 1 for k, a in enumerate(cfg.actuator_ids)}
        self._next_ns = -math.inf
        self._boot: float | None = None
        self._ns_id = (DTID["NodeStatus"] << 8) | cfg.driver_node_id
        self.esc_error_count = 0

    def claims(self, arbitration_id: int, is_extended_id: bool) -> bool:
        return bool(is_extended_id)

    def is_step_mark(self, arbitration_id: int, data: bytes, is_extended_id: bool) -> bool:
        return bool(is_extended_id) and (arbitration_id & 0xFFFFFF) == self._ns_id

    def decode(self, t: float, arbitration_id: int, data: bytes,
               is_extended_id: bool) -> DeviceRx | None:
        c = self.counters
        try:
            data = bytes(data)
            service, dtid, src = split_id(int(arbitration_id))
        except (TypeError, ValueError, OverflowError):
            c["bad_length"] += 1
            return None
        cfg = self.cfg
        if src != cfg.driver_node_id:
            c["foreign_node"] += 1
            return DeviceRx()
        if service:
            dest = (int(arbitration_id) >> 8) & 0x7F
            if int(arbitration_id) & 0x8000 and dtid == SERVICE_DTID["GetNodeInfo"] and \
                    dest in (cfg.esc_node_id, cfg.servo_node_id) and data and len(data) <= 8:
                return self._node_info(t, int(arbitration_id), data, dest, src)
            c["service"] += 1
            return DeviceRx()
        if not data or len(data) > 8:
            c["bad_length"] += 1
            return None
        got = self._rx.feed(t, arbitration_id, data)
        if got is None:
            return None
        if got == "partial":
            return DeviceRx(partial=True)
        p = got.payload  # type: ignore[union-attr]
        if dtid == DTID["NodeStatus"]:
            c["accepted"] += 1
            return DeviceRx(heartbeat=True)
        if dtid in (DTID["RPMCommand"], DTID["RawCommand"]) and 0 in self.devices:
            arr = p.rpm if dtid == DTID["RPMCommand"] else p.cmd
            if len(arr) <= cfg.esc_index:
                c["foreign_index"] += 1
                return DeviceRx()
            v: float = int(arr[cfg.esc_index])
            if dtid == DTID["RawCommand"]:
                v = v / _RAW_MAX * cfg.raw_full_scale_rpm
            c["accepted"] += 1
            return DeviceRx(((0, float(v), True),))
        if dtid == DTID["ArrayCommand"]:
            cmds = []
            for cm in p.commands:
                k = self._act.get(int(cm.actuator_id))
                if k is None or k not in self.devices:
                    c["foreign_index"] += 1
                    continue
                if int(cm.command_type) != _POSITION:
                    c["ignored"] += 1
                    continue
                v = float(cm.command_value)
                if not math.isfinite(v):
                    c["bad_payload"] += 1
                    continue
                cmds.append((k, v, True))
            c["accepted"] += 1
            return DeviceRx(tuple(cmds))
        c["ignored"] += 1
        return DeviceRx()

    def _node_info(self, t: float, arbitration_id: int, data: bytes, node: int,
                   asker: int) -> DeviceRx | None:
        """A GetNodeInfo request to one of our nodes: its response, on behalf of the devices
        that node serves (a silent device's node does not answer)."""
        got = self._rx.feed(t, arbitration_id, data)
        if got is None or got == "partial":
            return None if got is None else DeviceRx(partial=True)
        cfg = self.cfg
        devs = tuple(sorted(d for d in self.devices if (d == 0) == (node == cfg.esc_node_id)))
        if not devs:
            self.counters["foreign_index"] += 1
            return DeviceRx()
        if self._boot is None:
            self._boot = t
        resp = uavcan.protocol.GetNodeInfo.Response()
        resp.name = NODE_NAMES["esc" if node == cfg.esc_node_id else "servo"]
        resp.software_version.major, resp.software_version.minor = _software_version()
        resp.hardware_version.major, resp.hardware_version.minor = 1, 0
        resp.status.uptime_sec = int(max(0.0, t - self._boot))
        resp.status.health = _NS.HEALTH_OK
        resp.status.mode = _NS.MODE_OPERATIONAL
        self.counters["node_info"] += 1
        return DeviceRx(replies=tuple(_service_frames(resp, node, asker,
                                                      got.transfer_id,  # type: ignore[union-attr]
                                                      False)),
                        reply_for=devs)

    def _next_tid(self, node: int, what: str, corrupt: str | None) -> int:
        """The transfer id to send; a ``counter`` corruption repeats the last good one."""
        key = (node, what)
        if corrupt == "counter" and key in self._good:
            return self._good[key]
        tid = self._tid.get(key, 0)
        self._tid[key] = (tid + 1) & 0x1F
        if corrupt is None:
            self._good[key] = tid
        return tid

    def can_repeat(self, device: int) -> bool:
        key = (self.cfg.esc_node_id, "EscStatus") if device == 0 else (
            self.cfg.servo_node_id, "ActuatorStatus")
        return key in self._good

    def _corrupt(self, frames: list[WireFrame], corrupt: str | None, rng: Any) -> list[WireFrame]:
        if corrupt == "checksum":  # the transfer CRC (first two bytes of a multi-frame transfer)
            f = frames[0]
            b = bytearray(f.data)
            b[0] ^= rng.randrange(1, 256)
            frames[0] = WireFrame(f.arbitration_id, bytes(b), True)
        return frames

    def esc_status(self, t: float, n: float, current: float, voltage: float,
                   temperature: float, faults: tuple[bool, ...], corrupt: str | None,
                   rng: Any) -> list[WireFrame]:
        cfg = self.cfg
        rpm = int(max(-_RPM_MAX - 1, min(_RPM_MAX, round(n))))
        msg = uavcan.equipment.esc.Status(
            error_count=self.esc_error_count, voltage=voltage, current=current,
            temperature=temperature + KELVIN, rpm=rpm, power_rating_pct=0,
            esc_index=cfg.esc_index)
        tid = self._next_tid(cfg.esc_node_id, "EscStatus", corrupt)
        frames = _frames(msg, cfg.esc_node_id, tid, PRIORITY["status"])
        return self._corrupt(frames, corrupt, rng)

    def fin_status(self, t: float, index: int, angle: float, faults: tuple[bool, ...],
                   corrupt: str | None, rng: Any) -> list[WireFrame]:
        cfg = self.cfg
        msg = uavcan.equipment.actuator.Status(
            actuator_id=cfg.actuator_ids[index - 1], position=angle, force=0.0, speed=0.0,
            power_rating_pct=0)
        tid = self._next_tid(cfg.servo_node_id, "ActuatorStatus", corrupt)
        frames = _frames(msg, cfg.servo_node_id, tid, PRIORITY["status"])
        return self._corrupt(frames, corrupt, rng)

    def housekeeping(self, t: float, faults: Mapping[int, tuple[bool, ...]],
                     silent: frozenset[int]) -> list[WireFrame]:
        if self._boot is None:
            self._boot = t
        if t + 1e-9 < self._next_ns:
            return []
        p = self.cfg.node_status_period
        self._next_ns = t + p if not math.isfinite(self._next_ns) else max(
            self._next_ns + p, t + 1e-9)
        out: list[WireFrame] = []
        cfg = self.cfg
        up = max(0, int(t - self._boot))
        nodes = []
        if 0 in self.devices:
            nodes.append((cfg.esc_node_id, [(0, 0)]))
        fins: list[tuple[int, int]] = [(k, 3 * (k - 1)) for k in (1, 2, 3, 4) if k in self.devices]
        if fins:
            nodes.append((cfg.servo_node_id, fins))
        for node, devs in nodes:
            if all(d in silent for d, _ in devs):
                continue
            code = 0
            for d, shift in devs:
                for i, b in enumerate(faults.get(d, ())):
                    code |= int(bool(b)) << (shift + i)
            msg = uavcan.protocol.NodeStatus(
                uptime_sec=up, health=_NS.HEALTH_WARNING if code else _NS.HEALTH_OK,
                mode=_NS.MODE_OPERATIONAL, sub_mode=0, vendor_specific_status_code=code)
            out += _frames(msg, node, self._next_tid(node, "NodeStatus", None),
                           PRIORITY["node_status"])
        return out


assert dronecan  # the package itself is the dependency (DSDL, transport)
