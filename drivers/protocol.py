"""The codec interface between the actuator driver / emulated devices and a CAN protocol.

Pure: no bus, no clock; time ``t`` (s) is an argument. One module per protocol implements it
(:mod:`drivers.proto_dbc` — the rig's own ``auv.dbc``, the default —,
:mod:`drivers.proto_dronecan`, :mod:`drivers.proto_vesc`). The driver's limiter, jitter path,
watchdog and Zenoh interface do not change with the protocol; only the frames and the devices'
addressing do.

A *profile* (:class:`Profile`, built by :func:`make_profile` from a :class:`ProtocolConfig`)
says which protocol each device speaks: the ESC (``dbc``, ``dronecan`` or ``vesc``) and the four
fin servos (``dbc`` or ``dronecan``). It offers one driver side (:class:`DriverCodec`) and one
device side (:class:`DeviceCodec`) that route to the per-protocol codecs.

Units on the interface: rev/min (mechanical), rad, A, V, degC. Devices are indexed 0 (ESC),
1..4 (FIN1..FIN4). Received frames are classified: a codec *claims* the frames of its protocol
(by id); a claimed frame is decoded into a status / command, or rejected and counted (bad
length, checksum, transfer CRC, toggle, repeated counter/transfer id), or ignored and counted
(foreign nodes, unknown VESC ids, messages of the protocol not addressed to us). A frame no
codec claims is *foreign* and counted. Nothing received raises.
"""

from __future__ import annotations

import abc
import importlib
import math
from dataclasses import dataclass, field
from typing import Any, Mapping, NamedTuple

from drivers.limits import table_kwargs

__all__ = [
    "PROTOCOLS",
    "ESC_PROTOCOLS",
    "FIN_PROTOCOLS",
    "ProtocolConfigError",
    "ProtocolConfig",
    "WireFrame",
    "Status",
    "RxEvent",
    "DeviceRx",
    "Wire",
    "DriverCodec",
    "DeviceCodec",
    "Profile",
    "make_profile",
    "quantize_toward_zero",
]


class ProtocolEntry(NamedTuple):
    """Where a protocol profile lives: its module and the names of its classes in it."""

    module: str
    driver_codec: str  # a DriverCodec subclass
    device_codec: str  # a DeviceCodec subclass
    config: str | None = None  # its settings dataclass (the ``[rig.driver.protocol.<name>]`` table)


# name -> implementation, imported on first use (dronecan is a large import): the one table
# that names the concrete protocol modules; they import this module, never the other way
PROTOCOLS: dict[str, ProtocolEntry] = {
    "dbc": ProtocolEntry("drivers.proto_dbc", "DbcDriverCodec", "DbcDeviceCodec"),
    "dronecan": ProtocolEntry("drivers.proto_dronecan", "DroneCanDriverCodec",
                              "DroneCanDeviceCodec", "DroneCanConfig"),
    "vesc": ProtocolEntry("drivers.proto_vesc", "VescDriverCodec", "VescDeviceCodec",
                          "VescConfig"),
}


def _protocol_attr(kind: str, name: str | None) -> Any:
    if name is None:
        raise ProtocolConfigError(f"protocol {kind!r} has no settings table")
    return getattr(importlib.import_module(PROTOCOLS[kind].module), name)


ESC_PROTOCOLS = ("dbc", "dronecan", "vesc")
FIN_PROTOCOLS = ("dbc", "dronecan")  # VESC is a motor controller: no servo commands


class ProtocolConfigError(ValueError):
    """A protocol configuration that cannot be used (the message names the field)."""


class WireFrame(NamedTuple):
    """One classic CAN frame to send: id, 0..8 data bytes, extended (29-bit) id or not."""

    arbitration_id: int
    data: bytes
    is_extended_id: bool = False


class Status(NamedTuple):
    """A device status as decoded, in rig units.

    ``device`` 0 (ESC): ``values`` = (n rev/min, current A, voltage V, temperature degC), any
    of them None if the protocol has not carried it yet; ``faults`` = (overtemp, overcurrent,
    undervoltage, stall, watchdog). ``device`` 1..4 (fin): ``values`` = (angle rad,);
    ``faults`` = (stuck, overload, watchdog). ``fault``: the device reports a fault, named in
    ``faults`` or not (e.g. a DroneCAN node whose health is not OK). ``counter`` (mod
    ``counter_modulo``): the status frame's rolling counter, for protocols that carry one
    (the DBC's 4 bits): the driver's plausibility check looks at how it advances."""

    device: int
    values: tuple[float | None, ...]
    faults: tuple[bool, ...]
    fault: bool
    counter: int | None = None  # the frame's rolling counter, where the protocol has one
    counter_modulo: int = 0


class RxEvent(NamedTuple):
    """What one received frame meant to the driver.

    ``outcome``: "accepted" (``status`` holds a device status), "rejected" (a frame of the
    protocol that failed its checks: length, checksum, transfer CRC, toggle, repeated
    counter), "ignored" (valid, but nothing for the driver: foreign nodes, other messages),
    "partial" (a frame inside a multi-frame transfer) or "node_status" (a device node's
    health, applied to the device statuses that follow). ``heard``: the device whose status
    message this frame completed, accepted or rejected (the lockstep shell waits for every
    device to be heard), else None. ``clash``: a rejected frame that repeated the last
    accepted counter of its id with other bytes (a second sender on the device's status id,
    its counter running with the device's)."""

    outcome: str
    status: Status | None = None
    heard: int | None = None
    clash: bool = False


class DeviceRx(NamedTuple):
    """What one received frame meant to the devices: ``commands`` = ((device, setpoint,
    enable), ...) with the setpoint in rev/min (ESC) or rad (fin); ``heartbeat``: the frame
    was the driver's heartbeat; ``partial``: it was inside an unfinished transfer;
    ``replies``: frames to send back at once (a service request answered, e.g. DroneCAN's
    GetNodeInfo), on behalf of the devices ``reply_for`` (not sent when all of them are
    silent)."""

    commands: tuple[tuple[int, float, bool], ...] = ()
    heartbeat: bool = False
    partial: bool = False  # a frame inside a multi-frame transfer (nothing yet)
    replies: tuple["WireFrame", ...] = ()
    reply_for: tuple[int, ...] = ()


_NO_RX = DeviceRx()


class Wire(NamedTuple):
    """Ceilings and resolutions of what a protocol can carry (None: the device is not its)."""

    n_max: float | None  # rev/min
    n_resolution: float | None  # rev/min, the largest step between two wire values
    delta_max: float | None  # rad
    delta_resolution: float | None  # rad, the largest step between two wire values


def quantize_toward_zero(v: float, res: float) -> float:
    """Nearest multiple of ``res`` not larger in magnitude than ``v`` (float noise aside)."""
    r = round(v / res)
    q = r * res
    if abs(q) > abs(v) + 1e-9 * res:
        q = (r - 1 if r > 0 else r + 1) * res
    return q


class DriverCodec(abc.ABC):
    """The driver side of one protocol, for the devices in ``devices`` (0 ESC, 1..4 fins).

    Abstract: a profile that leaves out a method fails when it is built, not on the bus.
    Stateful (counters, transfer ids, multi-frame reassembly), one per driver. Setpoints
    given to the encoders are already limited and put on the wire grid (:meth:`quantize_n`,
    :meth:`quantize_fin`, rounding toward zero so no value on the wire exceeds a limit)."""

    name = "?"
    has_heartbeat = True

    def __init__(self, devices: frozenset[int]) -> None:
        self.devices = devices
        self.counters: dict[str, int] = {}

    @abc.abstractmethod
    def wire(self) -> Wire:
        ...

    @abc.abstractmethod
    def quantize_n(self, n: float) -> float:
        ...

    @abc.abstractmethod
    def quantize_fin(self, angle: float) -> float:
        ...

    @abc.abstractmethod
    def encode_esc(self, t: float, n: float) -> list[WireFrame]:
        ...

    @abc.abstractmethod
    def encode_fins(self, t: float, angles: tuple[float, ...]) -> list[WireFrame]:
        """FIN1..FIN4 setpoints (rad) -> frames."""
        ...

    @abc.abstractmethod
    def encode_heartbeat(self, t: float, state: int, limit_flags: int,
                         limited_channels: int) -> list[WireFrame]:
        """The driver's heartbeat (DriverState value, OR of Limit bits, OR of CHANNEL_BITS)."""
        ...

    @abc.abstractmethod
    def claims(self, arbitration_id: int, is_extended_id: bool) -> bool:
        ...

    @abc.abstractmethod
    def is_own(self, arbitration_id: int, is_extended_id: bool) -> bool:
        """A frame only this driver may send (its commands, its heartbeat, its node id):
        heard from the bus, another transmitter is on it (never raises)."""
        ...

    @abc.abstractmethod
    def decode(self, t: float, arbitration_id: int, data: bytes,
               is_extended_id: bool) -> RxEvent:
        """One received frame at ``t`` (never raises on any id / payload)."""
        ...

    def rx_counters(self) -> dict[str, int]:
        """Counters to show as ``rx.<key>`` in the driver's counters."""
        return {f"{self.name}.{k}": v for k, v in self.counters.items()}


class DeviceCodec(abc.ABC):
    """The device side of one protocol: what emulated devices hear and answer (abstract, as
    :class:`DriverCodec`)."""

    name = "?"

    def __init__(self, devices: frozenset[int]) -> None:
        self.devices = devices
        self.counters: dict[str, int] = {}

    @abc.abstractmethod
    def claims(self, arbitration_id: int, is_extended_id: bool) -> bool:
        ...

    def peek_device(self, arbitration_id: int, is_extended_id: bool) -> int | None:
        """The one device a command frame with this id is for, known without decoding (None:
        not known from the id alone)."""
        return None

    @abc.abstractmethod
    def decode(self, t: float, arbitration_id: int, data: bytes,
               is_extended_id: bool) -> DeviceRx | None:
        """None = rejected or not a command (counted)."""
        ...

    def is_step_mark(self, arbitration_id: int, data: bytes, is_extended_id: bool) -> bool:
        """The frame is the driver's heartbeat (the lockstep end-of-step mark)."""
        return False

    def can_repeat(self, device: int) -> bool:
        """A ``counter`` corruption (a repeated counter / transfer id) is possible now."""
        return False

    @abc.abstractmethod
    def esc_status(self, t: float, n: float, current: float, voltage: float,
                   temperature: float, faults: tuple[bool, ...], corrupt: str | None,
                   rng: Any) -> list[WireFrame]:
        """The ESC's status frames; ``corrupt`` None, "checksum" or "counter"."""
        ...

    @abc.abstractmethod
    def fin_status(self, t: float, index: int, angle: float, faults: tuple[bool, ...],
                   corrupt: str | None, rng: Any) -> list[WireFrame]:
        ...

    def housekeeping(self, t: float, faults: Mapping[int, tuple[bool, ...]],
                     silent: frozenset[int]) -> list[WireFrame]:
        """Periodic frames not tied to one status (e.g. DroneCAN NodeStatus), sent before the
        statuses of a poll; ``faults`` per device, ``silent`` devices that send nothing."""
        return []

    def rx_counters(self) -> dict[str, int]:
        return {f"{self.name}.{k}": v for k, v in self.counters.items()}


# --------------------------------------------------------------------------- config


def _sub_config(kind: str, value: Any) -> Any:
    cls = _protocol_attr(kind, PROTOCOLS[kind].config)
    if isinstance(value, cls):
        return value
    if not isinstance(value, Mapping):
        raise ProtocolConfigError(f"protocol.{kind} must be a table, got {value!r}")
    kwargs = table_kwargs(cls, value, f"protocol.{kind}", ProtocolConfigError)
    try:
        return cls(**kwargs)
    except TypeError as e:
        raise ProtocolConfigError(f"protocol.{kind}: {e}") from None


@dataclass(frozen=True)
class ProtocolConfig:
    """Which protocol each device speaks, and the protocols' settings.

    ``esc``: dbc | dronecan | vesc; ``fins``: dbc | dronecan; ``dronecan`` / ``vesc``: tables
    of :class:`drivers.proto_dronecan.DroneCanConfig` / :class:`drivers.proto_vesc.VescConfig`
    fields (node ids, controller id, pole pairs, ...)."""

    esc: str = "dbc"
    fins: str = "dbc"
    dronecan: Any = field(default_factory=dict)
    vesc: Any = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.esc not in ESC_PROTOCOLS:
            raise ProtocolConfigError(f"protocol.esc must be one of {ESC_PROTOCOLS}, "
                                      f"got {self.esc!r}")
        if self.fins not in FIN_PROTOCOLS:
            raise ProtocolConfigError(f"protocol.fins must be one of {FIN_PROTOCOLS}, "
                                      f"got {self.fins!r}")
        # the sub-tables are validated only when their protocol is used (dronecan is imported
        # lazily), but unknown keys in them are always errors
        if "dronecan" in (self.esc, self.fins) or (self.dronecan and not
                                                  isinstance(self.dronecan, Mapping)):
            object.__setattr__(self, "dronecan", _sub_config("dronecan", self.dronecan))
        elif self.dronecan:
            _sub_config("dronecan", self.dronecan)
        if self.esc == "vesc" or (self.vesc and not isinstance(self.vesc, Mapping)):
            object.__setattr__(self, "vesc", _sub_config("vesc", self.vesc))
        elif self.vesc:
            _sub_config("vesc", self.vesc)

    @property
    def is_default(self) -> bool:
        return self.esc == "dbc" and self.fins == "dbc"

    @classmethod
    def from_dict(cls, d: Mapping[str, Any] | None) -> ProtocolConfig:
        """From plain data (the ``protocol`` table of ``[rig.driver]``); None = all DBC."""
        if d is None:
            return cls()
        if isinstance(d, ProtocolConfig):
            return d
        if isinstance(d, str):  # protocol = "dronecan": every device
            return cls(esc=d, fins=d if d in FIN_PROTOCOLS else "dbc")
        return cls(**table_kwargs(cls, d, "protocol", ProtocolConfigError))


# --------------------------------------------------------------------------- profile


def _codec_classes(kind: str) -> tuple[type, type]:
    entry = PROTOCOLS[kind]
    return _protocol_attr(kind, entry.driver_codec), _protocol_attr(kind, entry.device_codec)


# Claim order: the most specific first; DBC last, as the catch-all that counts unknown ids.
_ORDER = {"vesc": 0, "dronecan": 1, "dbc": 2}


class Profile:
    """The protocols of one rig: per device, and the codecs to speak them.

    :meth:`driver_codecs` / :meth:`device_codecs` return fresh codec instances (they hold
    counters and transfer state), ordered for claiming."""

    def __init__(self, config: ProtocolConfig | None = None) -> None:
        self.config = config if config is not None else ProtocolConfig()
        groups: dict[str, set[int]] = {}
        groups.setdefault(self.config.esc, set()).add(0)
        groups.setdefault(self.config.fins, set()).update((1, 2, 3, 4))
        self._groups = sorted(((k, frozenset(v)) for k, v in groups.items()),
                              key=lambda kv: _ORDER[kv[0]])

    @property
    def protocols(self) -> tuple[str, ...]:
        return tuple(k for k, _ in self._groups)

    def _settings(self, kind: str) -> tuple[Any, ...]:
        if kind == "dronecan":
            return (self.config.dronecan,)
        if kind == "vesc":
            return (self.config.vesc,)
        return ()

    def driver_codecs(self) -> list[DriverCodec]:
        return [_codec_classes(k)[0](devs, *self._settings(k)) for k, devs in self._groups]

    def device_codecs(self) -> list[DeviceCodec]:
        return [_codec_classes(k)[1](devs, *self._settings(k)) for k, devs in self._groups]

    def __repr__(self) -> str:
        return f"Profile(esc={self.config.esc!r}, fins={self.config.fins!r})"


def make_profile(protocol: Any = None) -> Profile:
    """A :class:`Profile` from a Profile, a ProtocolConfig, a table, a name or None (DBC)."""
    if isinstance(protocol, Profile):
        return protocol
    return Profile(ProtocolConfig.from_dict(protocol))


def f16_toward_zero(v: float) -> float:
    """The IEEE half-precision value nearest ``v`` not larger in magnitude (finite ``v``)."""
    import struct

    h = struct.unpack("<e", struct.pack("<e", v))[0]
    if abs(h) > abs(v):
        bits = struct.unpack("<H", struct.pack("<e", h))[0]
        h = struct.unpack("<e", struct.pack("<H", bits - 1))[0]  # one step toward zero
    return float(h)


def f16_spacing(x: float) -> float:
    """The largest gap between adjacent half-precision values in [-|x|, |x|] (normal range)."""
    x = abs(x)
    if x < 2.0 ** -14:
        return 2.0 ** -24
    return 2.0 ** (math.floor(math.log2(x)) - 10)
